"""Route files: the trajectory of one drone as CSV, and its replay with the environment's own rules.

Format: header `step,x,y,z,yaw_deg` (extra columns allowed after these), one row per step, the first
row the start pose; `step` counts rows from 0, positions in metres (voxel centres, index + 0.5), yaw in
degrees (0 faces +x, 90 faces +y; a multiple of 360 / H from -360 to 360, H = `EnvConfig.headings`, 4 or
8). Consecutive rows differ by one lattice move along a heading vector (1 m along one axis, or at H = 8
sqrt(2) m along a diagonal), one turn of 360 / H degrees, or nothing (a blocked move). The file does not
record H: readers and replays take it from the caller (the `EnvConfig` replayed with; 4 by default), and a
45-degree yaw or a diagonal step read with H = 4 is refused with one line naming the row. Files written
with a city carry two more columns, `city` and `city_hash` (`City.content_hash`), filled in the first row
only: readers that know only the five columns skip them, and a route read for another city is refused.
"""

from __future__ import annotations

import csv
import io
import math
import stat
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .city import EMPTY, City, open_for_writing, show
from .config import ACTIONS, HEADINGS, SQRT2, STAY, heading_vectors

ROUTE_COLUMNS = ("step", "x", "y", "z", "yaw_deg")
CITY_COLUMNS = ("city", "city_hash")
MAX_ROUTE_ROWS = 2_000_000
"""Longest route read (rows); far beyond any episode budget, and about 200 MB while parsed."""
MAX_ROUTE_BYTES = 128 * 2**20
MAX_YAW_DEG = 360


def headings_of(cfg=None) -> int:
    """H of an `EnvConfig` (4 for None or a config without the field, as old checkpoints read)."""
    h = getattr(cfg, "headings", 4) if cfg is not None else 4
    return check_headings(4 if h is None else h)


def check_headings(headings: int) -> int:
    """`headings` as an int, or `ValueError` naming the field when it is not one of `HEADINGS`."""
    if headings not in HEADINGS:
        raise ValueError(f"headings must be one of {HEADINGS}, got {headings!r}")
    return int(headings)


def with_headings(cfg, headings: int | None):
    """`cfg` (an `EnvConfig`) with `headings` (None keeps its own)."""
    return cfg if headings is None else replace(cfg, headings=check_headings(headings))


def yaw_step_deg(headings: int = 4) -> float:
    """Degrees between neighbouring yaw indices: 90 at H = 4, 45 at H = 8."""
    return 360.0 / check_headings(headings)


def start_pose(city: City, headings: int = 4) -> tuple[int, int, int, int]:
    """The city's start pose with its yaw as an index of `headings` (`city.start_pose` is the H = 4 one)."""
    return (*(int(v) for v in city.start_voxel), int(city.start_yaw_deg) % 360 * check_headings(headings) // 360)


def step_lengths_m(poses: np.ndarray) -> np.ndarray:
    """Metres of each step of lattice poses `(T, 3+)`: sqrt(2) for a horizontal diagonal move (one voxel
    along x and one along y), else the axis steps (1 per 1 m move, 0 for a turn or a blocked move)."""
    d = np.abs(np.diff(np.asarray(poses)[:, :3], axis=0))
    diagonal = (d[:, 0] == 1) & (d[:, 1] == 1) & (d[:, 2] == 0)
    return np.where(diagonal, SQRT2, d.sum(axis=1))


def path_length_m(poses: np.ndarray) -> float:
    """Metres flown along lattice poses `(T, 3+)`, a float: 1 per axis move, sqrt(2) per diagonal move
    (the env's path counter)."""
    if len(poses) < 2:
        return 0.0
    return float(step_lengths_m(poses).sum())


def turn_count(poses: np.ndarray, headings: int = 4) -> int:
    """Turns along poses `(T, 4)` (a row whose yaw index differs from the previous one's, modulo H); each
    is 360 / H degrees."""
    poses = np.asarray(poses)
    return int((np.diff(poses[:, 3]) % headings != 0).sum()) if poses.ndim == 2 and poses.shape[1] > 3 else 0


class RouteError(ValueError):
    """A route file that cannot be read or does not fit the city, naming the line at fault."""


class RouteCityWarning(UserWarning):
    """A route of another city read with `force=True`."""


def _pose(p: np.ndarray, headings: int = 4) -> str:
    """A voxel pose as people read it: metres and degrees."""
    return f"({p[0] + 0.5:g}, {p[1] + 0.5:g}, {p[2] + 0.5:g}) m, yaw {int(p[3]) * yaw_step_deg(headings):g} deg"


def poses_to_rows(poses: np.ndarray, headings: int = 4) -> np.ndarray:
    """Voxel poses `(T, 4)` (i, j, k, yaw index of `headings`) to route rows `(T, 5)`: step, x, y, z (m),
    yaw (deg)."""
    poses = np.asarray(poses)
    rows = np.zeros((len(poses), 5))
    rows[:, 0] = np.arange(len(poses))
    rows[:, 1:4] = poses[:, :3] + 0.5
    rows[:, 4] = (poses[:, 3] % headings) * yaw_step_deg(headings)
    return rows


def write_route_csv(path: str | Path, poses: np.ndarray, extra: dict[str, np.ndarray] | None = None,
                    city: City | None = None, headings: int = 4) -> None:
    """Write voxel poses `(T, 4)` (yaw indices of `headings`) as a route CSV; `extra` adds named columns
    after the standard ones, and `city` records the city's name and content hash (in the first row).
    Refuses to write through a symbolic link (`RouteError`)."""
    rows = poses_to_rows(poses, headings)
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
    """A route file's poses `(T, 4)` (yaw indices of `headings`) and the city it names (None for files
    written without one)."""

    poses: np.ndarray
    city_name: str | None = None
    city_hash: str | None = None
    headings: int = 4

    def check_city(self, city: City, source: str = "route", force: bool = False) -> str | None:
        """None if the route names `city` (or no city); else a RouteError, or with `force` the message."""
        if self.city_hash is None or self.city_hash == city.content_hash:
            return None
        message = (f"{source}: line 2: the route was flown in city {self.city_name!r} ({self.city_hash}), not in "
                   f"{city.name!r} ({city.content_hash})")
        if not force:
            raise RouteError(message + "; pass --force to use it anyway")
        return message


def read_route(path: str | Path, headings: int = 4) -> Route:
    """Read a route CSV with yaw indices of `headings` (4 or 8); `RouteError` naming the line on bad content
    (a yaw that is not a multiple of 360 / H among it; old files without a city as well)."""
    headings = check_headings(headings)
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
        return _parse_route(path, reader, headings)
    except csv.Error as e:
        raise RouteError(f"{path}: line {reader.line_num}: not a CSV row ({e})") from None


def _parse_route(path: Path, reader, headings: int = 4) -> Route:
    step_deg = yaw_step_deg(headings)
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
        if yaw % step_deg or abs(yaw) > MAX_YAW_DEG or any(c - math.floor(c) != 0.5 for c in (x, y, z)):
            eight = (headings == 4 and yaw % 45 == 0 and abs(yaw) <= MAX_YAW_DEG
                     and all(c - math.floor(c) == 0.5 for c in (x, y, z)))
            hint = ("; a 45-degree yaw is a route of 8 headings: read and replay it with EnvConfig(headings=8) "
                    "(--headings 8)") if eight else ""
            raise RouteError(
                f"{path}: line {line_no}: pose ({x:g}, {y:g}, {z:g}, {yaw:g} deg) is not on the lattice of "
                f"{headings} headings (voxel centres ending in .5, yaw a multiple of {step_deg:g} from -{MAX_YAW_DEG} "
                f"to {MAX_YAW_DEG}){hint}"
            )
        if line_no == 2:
            tag = [row[c].strip() or None if c is not None and c < len(row) else None for c in tag_col]
        poses.append((math.floor(x), math.floor(y), math.floor(z), int(yaw // step_deg) % headings))
    if not poses:
        raise RouteError(f"{path}: no poses after the header")
    return Route(np.array(poses, dtype=np.int64), tag[0], tag[1], headings)


def read_route_csv(path: str | Path, city: City | None = None, force: bool = False,
                   headings: int = 4) -> np.ndarray:
    """Read a route CSV into voxel poses `(T, 4)` (yaw indices of `headings`); `RouteError` naming the line
    on bad content.

    With `city`, a route that names another city is refused, or with `force` accepted with a
    `RouteCityWarning`.
    """
    route = read_route(path, headings)
    if city is not None:
        message = route.check_city(city, str(path), force)
        if message:
            warnings.warn(message, RouteCityWarning, stacklevel=2)
    return route.poses


def poses_to_actions(city: City, poses: np.ndarray, grid: np.ndarray | None = None, source: str = "route",
                     headings: int = 4) -> np.ndarray:
    """Actions that fly `poses` (from the city's start) in a world of `headings` (4 or 8), with STAY for
    repeated poses.

    Checks that the route starts at the city's start pose, stays in the field, never enters a building
    and moves one lattice step at a time as the env moves (along the pose's forward or left heading vector
    or up / down; a diagonal move only past free side voxels: the env does not cut corners), raising
    `RouteError` with the CSV line number otherwise; a diagonal step or a yaw index beyond H - 1 at H = 4
    is refused as a route of 8 headings.
    """
    headings = check_headings(headings)
    grid = city.grid if grid is None else grid
    poses = np.asarray(poses, dtype=np.int64)
    start = start_pose(city, headings)
    vectors = heading_vectors(headings)
    fmt = lambda p: _pose(p, headings)  # noqa: E731
    eight = "a route of 8 headings: replay it with EnvConfig(headings=8) (--headings 8)"
    bad_yaw = np.flatnonzero((poses[:, 3] < 0) | (poses[:, 3] >= headings))
    if len(bad_yaw):
        t = int(bad_yaw[0])
        hint = f"; {eight}" if headings == 4 and poses[t, 3] < 8 else ""
        raise RouteError(f"{source}: line {t + 2}: yaw index {int(poses[t, 3])} is not one of the {headings} "
                         f"headings (0 to {headings - 1}){hint}")
    if tuple(int(v) for v in poses[0]) != start:
        raise RouteError(f"{source}: line 2: the route starts at {fmt(poses[0])}, "
                         f"but the city {city.name!r} starts at {fmt(start)}")
    index = {name: i for i, name in enumerate(ACTIONS)}
    actions = np.empty(len(poses) - 1, dtype=np.int32)
    for t in range(1, len(poses)):
        line = t + 2
        (i, j, k, yaw), prev = poses[t], poses[t - 1]
        if not (0 <= i < city.size[0] and 0 <= j < city.size[1] and 0 <= k < city.size[2]):
            raise RouteError(f"{source}: line {line}: pose {fmt(poses[t])} is outside the field {city.size} m")
        if grid[i, j, k] != EMPTY:
            raise RouteError(f"{source}: line {line}: pose {fmt(poses[t])} is inside building {grid[i, j, k]}; "
                             f"is this route for another city than {city.name!r}?")
        move = poses[t, :3] - prev[:3]
        turn = (yaw - prev[3]) % headings
        diagonal = move[0] != 0 and move[1] != 0
        if not move.any() and turn == 0:
            actions[t - 1] = STAY
            continue
        if not move.any() and turn in (1, headings - 1):
            actions[t - 1] = index["turn_left"] if turn == 1 else index["turn_right"]
            continue
        if turn == 0 and np.abs(move).max() == 1 and (move[2] == 0 or not move[:2].any()):
            fwd, left = vectors[prev[3]], vectors[(prev[3] + headings // 4) % headings]
            name = None
            if move[2]:
                name = "up" if move[2] > 0 else "down"
            else:
                for option, v in (("forward", fwd), ("backward", -fwd), ("left", left), ("right", -left)):
                    if (move[:2] == v).all():
                        name = option
            if diagonal and headings == 4:
                raise RouteError(f"{source}: line {line}: from {fmt(prev)} to {fmt(poses[t])} is a diagonal move "
                                 f"(sqrt(2) m), {eight}")
            if name is not None and diagonal:
                for side in ((prev[0] + move[0], prev[1], prev[2]), (prev[0], prev[1] + move[1], prev[2])):
                    if grid[side] != EMPTY:
                        raise RouteError(
                            f"{source}: line {line}: the diagonal move from {fmt(prev)} to {fmt(poses[t])} cuts the "
                            f"corner of building {grid[side]} at voxel {tuple(int(v) for v in side)} (the env moves "
                            "diagonally only past free side voxels)")
            if name is not None:
                actions[t - 1] = index[name]
                continue
            raise RouteError(f"{source}: line {line}: from {fmt(prev)} to {fmt(poses[t])} is not a move along the "
                             f"heading's forward or left vector (yaw {int(prev[3]) * yaw_step_deg(headings):g} deg)")
        four = (headings == 8 and (prev[:3] == poses[t][:3]).all() and (int(poses[t][3]) - int(prev[3])) % 8 in (2, 6))
        hint = "; a 90 degree turn in one row is a route of 4 headings: read it with headings=4 (--headings 4)" if four else ""
        raise RouteError(f"{source}: line {line}: from {fmt(prev)} to {fmt(poses[t])} is not one lattice move or "
                         f"one {yaw_step_deg(headings):g} degree turn{hint}")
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
    """Replay voxel poses in env 0 of `env` (an `InspectionEnv`) with its own inspection rule and its own
    headings (`env.cfg`)."""
    headings = headings_of(getattr(env, "cfg", None))
    actions = poses_to_actions(env.city, poses, source=source, headings=headings)
    cells = env.replay(actions)
    inspected_step = np.full(env.n_cells, -1, dtype=np.int64)
    steps = np.flatnonzero(cells >= 0)
    inspected_step[cells[steps]] = steps + 1  # action t leads to route row t + 1
    return Replay(inspected_step, path_length_m(poses), len(poses) - 1, turn_count(poses, headings))
