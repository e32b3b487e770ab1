"""Route files: the trajectory of one drone as CSV, and its replay with the environment's own rules.

Format: header `step,x,y,z,yaw_deg` (extra columns allowed after these), one row per step, the first
row the start pose; `step` counts rows from 0, positions in metres (voxel centres, index + 0.5), yaw in
degrees (0 faces +x, 90 faces +y; a multiple of 90 from -360 to 360). Consecutive rows differ by one
lattice move (1 m along one axis), one 90 degree turn, or nothing (a blocked move). Files written with a
city carry two more columns, `city` and `city_hash` (`City.content_hash`), filled in the first row only:
readers that know only the five columns skip them, and a route read for another city is refused.
"""

from __future__ import annotations

import csv
import io
import math
import stat
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .city import EMPTY, City, open_for_writing, show
from .config import ACTIONS, STAY
from .facades import DIRECTIONS

ROUTE_COLUMNS = ("step", "x", "y", "z", "yaw_deg")
CITY_COLUMNS = ("city", "city_hash")
MAX_ROUTE_ROWS = 2_000_000
"""Longest route read (rows); far beyond any episode budget, and about 200 MB while parsed."""
MAX_ROUTE_BYTES = 128 * 2**20
MAX_YAW_DEG = 360


def path_length_m(poses: np.ndarray) -> float:
    """Metres flown along lattice poses `(T, 3+)`: one per 1 m move (the env's path counter)."""
    return float(np.abs(np.diff(np.asarray(poses)[:, :3], axis=0)).sum())


def turn_count(poses: np.ndarray) -> int:
    """90-degree turns along poses `(T, 4)` (a row whose yaw index differs from the previous one's)."""
    poses = np.asarray(poses)
    return int((np.diff(poses[:, 3]) % 4 != 0).sum()) if poses.ndim == 2 and poses.shape[1] > 3 else 0


class RouteError(ValueError):
    """A route file that cannot be read or does not fit the city, naming the line at fault."""


class RouteCityWarning(UserWarning):
    """A route of another city read with `force=True`."""


def _pose(p: np.ndarray) -> str:
    """A voxel pose as people read it: metres and degrees."""
    return f"({p[0] + 0.5:g}, {p[1] + 0.5:g}, {p[2] + 0.5:g}) m, yaw {int(p[3]) * 90} deg"


def poses_to_rows(poses: np.ndarray) -> np.ndarray:
    """Voxel poses `(T, 4)` (i, j, k, yaw index) to route rows `(T, 5)`: step, x, y, z (m), yaw (deg)."""
    poses = np.asarray(poses)
    rows = np.zeros((len(poses), 5))
    rows[:, 0] = np.arange(len(poses))
    rows[:, 1:4] = poses[:, :3] + 0.5
    rows[:, 4] = (poses[:, 3] % 4) * 90
    return rows


def write_route_csv(path: str | Path, poses: np.ndarray, extra: dict[str, np.ndarray] | None = None,
                    city: City | None = None) -> None:
    """Write voxel poses `(T, 4)` as a route CSV; `extra` adds named columns after the standard ones, and
    `city` records the city's name and content hash (in the first row). Refuses to write through a
    symbolic link (`RouteError`)."""
    rows = poses_to_rows(poses)
    extra = extra or {}
    path = Path(path)
    names = [*(CITY_COLUMNS if city is not None else ()), *extra]
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open_for_writing(path) as f:
            w = csv.writer(f)
            w.writerow(list(ROUTE_COLUMNS) + names)
            for t, row in enumerate(rows):
                step, x, y, z, yaw = row
                tag = ([city.name, city.content_hash] if t == 0 else ["", ""]) if city is not None else []
                w.writerow([int(step), f"{x:g}", f"{y:g}", f"{z:g}", int(yaw)] + tag + [extra[k][t] for k in extra])
    except OSError as e:
        raise RouteError(f"{path}: cannot write the route ({e.strerror or e})") from None


@dataclass(frozen=True)
class Route:
    """A route file's poses `(T, 4)` and the city it names (None for files written without one)."""

    poses: np.ndarray
    city_name: str | None = None
    city_hash: str | None = None

    def check_city(self, city: City, source: str = "route", force: bool = False) -> str | None:
        """None if the route names `city` (or no city); else a RouteError, or with `force` the message."""
        if self.city_hash is None or self.city_hash == city.content_hash:
            return None
        message = (f"{source}: line 2: the route was flown in city {self.city_name!r} ({self.city_hash}), not in "
                   f"{city.name!r} ({city.content_hash})")
        if not force:
            raise RouteError(message + "; pass --force to use it anyway")
        return message


def read_route(path: str | Path) -> Route:
    """Read a route CSV; `RouteError` naming the line on bad content (old files without a city as well)."""
    path = Path(path)
    try:
        info = path.stat()
        if not stat.S_ISREG(info.st_mode):
            raise RouteError(f"{path}: not a regular file")
        if info.st_size > MAX_ROUTE_BYTES:
            raise RouteError(f"{path}: {info.st_size:,} bytes, more than the {MAX_ROUTE_BYTES // 2**20} MiB a route "
                             "may have")
        raw = path.read_bytes()
    except OSError as e:
        raise RouteError(f"{path}: cannot read the route ({e.strerror})") from None
    try:
        text = raw.decode("utf-8-sig")  # a BOM (spreadsheet exports) is skipped
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        raise RouteError(f"{path}: line {line}: not UTF-8 text (byte 0x{raw[e.start]:02x}); a route is a UTF-8 "
                         "CSV file") from None
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        return _parse_route(path, reader)
    except csv.Error as e:
        raise RouteError(f"{path}: line {reader.line_num}: not a CSV row ({e})") from None


def _parse_route(path: Path, reader) -> Route:
    header = next(reader, None)
    if header is None:
        raise RouteError(f"{path}: empty file, expected the header {','.join(ROUTE_COLUMNS)}")
    header = [h.strip() for h in header]
    missing = [c for c in ROUTE_COLUMNS if c not in header]
    if missing:
        raise RouteError(f"{path}: line 1: missing column(s) {', '.join(missing)} (header: {show(','.join(header))})")
    col = [header.index(c) for c in ROUTE_COLUMNS]
    tag_col = [header.index(c) if c in header else None for c in CITY_COLUMNS]
    tag: list[str | None] = [None, None]
    poses = []
    blank_line = None  # blank lines may only trail, so that row t is always on line t + 2
    for line_no, row in enumerate(reader, start=2):
        if not any(cell.strip() for cell in row):
            blank_line = blank_line or line_no
            continue
        if blank_line is not None:
            raise RouteError(f"{path}: line {blank_line}: empty row inside the route")
        if len(poses) == MAX_ROUTE_ROWS:
            raise RouteError(f"{path}: line {line_no}: more than {MAX_ROUTE_ROWS:,} rows")
        try:
            values = [float(row[c]) for c in col]
        except (ValueError, IndexError):
            raise RouteError(f"{path}: line {line_no}: non-numeric or missing value in {show(row)}") from None
        if not all(math.isfinite(v) for v in values):
            raise RouteError(f"{path}: line {line_no}: non-finite value in {show(row)}")
        step, x, y, z, yaw = values
        if step != len(poses):
            raise RouteError(f"{path}: line {line_no}: step {step:g}, expected {len(poses)} (steps count rows from 0)")
        if yaw % 90 or abs(yaw) > MAX_YAW_DEG or any(c - math.floor(c) != 0.5 for c in (x, y, z)):
            raise RouteError(
                f"{path}: line {line_no}: pose ({x:g}, {y:g}, {z:g}, {yaw:g} deg) is not on the lattice "
                f"(voxel centres ending in .5, yaw a multiple of 90 from -{MAX_YAW_DEG} to {MAX_YAW_DEG})"
            )
        if line_no == 2:
            tag = [row[c].strip() or None if c is not None and c < len(row) else None for c in tag_col]
        poses.append((math.floor(x), math.floor(y), math.floor(z), int(yaw // 90) % 4))
    if not poses:
        raise RouteError(f"{path}: no poses after the header")
    return Route(np.array(poses, dtype=np.int64), tag[0], tag[1])


def read_route_csv(path: str | Path, city: City | None = None, force: bool = False) -> np.ndarray:
    """Read a route CSV into voxel poses `(T, 4)`; `RouteError` naming the line on bad content.

    With `city`, a route that names another city is refused, or with `force` accepted with a
    `RouteCityWarning`.
    """
    route = read_route(path)
    if city is not None:
        message = route.check_city(city, str(path), force)
        if message:
            warnings.warn(message, RouteCityWarning, stacklevel=2)
    return route.poses


def poses_to_actions(city: City, poses: np.ndarray, grid: np.ndarray | None = None, source: str = "route") -> np.ndarray:
    """Actions that fly `poses` (from the city's start), with STAY for repeated poses.

    Checks that the route starts at the city's start pose, stays in the field, never enters a building
    and moves one lattice step at a time, raising `RouteError` with the CSV line number otherwise.
    """
    grid = city.grid if grid is None else grid
    poses = np.asarray(poses, dtype=np.int64)
    start = city.start_pose
    if tuple(int(v) for v in poses[0]) != start:
        raise RouteError(f"{source}: line 2: the route starts at {_pose(poses[0])}, "
                         f"but the city {city.name!r} starts at {_pose(start)}")
    index = {name: i for i, name in enumerate(ACTIONS)}
    actions = np.empty(len(poses) - 1, dtype=np.int32)
    for t in range(1, len(poses)):
        line = t + 2
        (i, j, k, yaw), prev = poses[t], poses[t - 1]
        if not (0 <= i < city.size[0] and 0 <= j < city.size[1] and 0 <= k < city.size[2]):
            raise RouteError(f"{source}: line {line}: pose {_pose(poses[t])} is outside the field {city.size} m")
        if grid[i, j, k] != EMPTY:
            raise RouteError(f"{source}: line {line}: pose {_pose(poses[t])} is inside building {grid[i, j, k]}; "
                             f"is this route for another city than {city.name!r}?")
        move = poses[t, :3] - prev[:3]
        turn = (yaw - prev[3]) % 4
        if not move.any() and turn == 0:
            actions[t - 1] = STAY
        elif not move.any() and turn in (1, 3):
            actions[t - 1] = index["turn_left"] if turn == 1 else index["turn_right"]
        elif turn == 0 and np.abs(move).sum() == 1:
            fwd, left = DIRECTIONS[prev[3]], DIRECTIONS[(prev[3] + 1) % 4]
            if move[2]:
                actions[t - 1] = index["up"] if move[2] > 0 else index["down"]
            elif (move[:2] == fwd).all():
                actions[t - 1] = index["forward"]
            elif (move[:2] == -fwd).all():
                actions[t - 1] = index["backward"]
            elif (move[:2] == left).all():
                actions[t - 1] = index["left"]
            else:
                actions[t - 1] = index["right"]
        else:
            raise RouteError(f"{source}: line {line}: from {_pose(prev)} to {_pose(poses[t])} is not one lattice "
                             "move or one 90 degree turn")
    return actions


@dataclass(frozen=True)
class Replay:
    """What a route inspected under the env's rules."""

    inspected_step: np.ndarray
    """Per cell: the route row (step) at which it was inspected, -1 if never."""
    path_length_m: float
    steps: int
    turns: int

    @property
    def inspected(self) -> np.ndarray:
        return self.inspected_step >= 0

    @property
    def coverage(self) -> float:
        return float(self.inspected.mean())


def replay_route(env, poses: np.ndarray, source: str = "route") -> Replay:
    """Replay voxel poses in env 0 of `env` (an `InspectionEnv`) with its own inspection rule."""
    actions = poses_to_actions(env.city, poses, source=source)
    cells = env.replay(actions)
    inspected_step = np.full(env.n_cells, -1, dtype=np.int64)
    steps = np.flatnonzero(cells >= 0)
    inspected_step[cells[steps]] = steps + 1  # action t leads to route row t + 1
    return Replay(inspected_step, path_length_m(poses), len(poses) - 1, turn_count(poses))
