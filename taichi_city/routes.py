"""Route files: the trajectory of one drone as CSV, and its replay with the environment's own rules.

Format: header `step,x,y,z,yaw_deg` (extra columns allowed after these), one row per step, the first
row the start pose; positions in metres (voxel centres, index + 0.5), yaw in degrees (0 faces +x,
90 faces +y). Consecutive rows differ by one lattice move (1 m along one axis), one 90 degree turn, or
nothing (a blocked move).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .city import EMPTY, City
from .facades import DIRECTIONS

ROUTE_COLUMNS = ("step", "x", "y", "z", "yaw_deg")


class RouteError(ValueError):
    """A route file that cannot be read or does not fit the city, naming the line at fault."""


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


def write_route_csv(path: str | Path, poses: np.ndarray, extra: dict[str, np.ndarray] | None = None) -> None:
    """Write voxel poses `(T, 4)` as a route CSV; `extra` adds named columns after the standard ones."""
    rows = poses_to_rows(poses)
    extra = extra or {}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(list(ROUTE_COLUMNS) + list(extra))
        for t, row in enumerate(rows):
            step, x, y, z, yaw = row
            w.writerow([int(step), f"{x:g}", f"{y:g}", f"{z:g}", int(yaw)] + [extra[k][t] for k in extra])


def read_route_csv(path: str | Path) -> np.ndarray:
    """Read a route CSV into voxel poses `(T, 4)`; `RouteError` naming the line on bad content."""
    path = Path(path)
    try:
        f = path.open(newline="")
    except OSError as e:
        raise RouteError(f"{path}: cannot read the route ({e.strerror})") from None
    with f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            raise RouteError(f"{path}: empty file, expected the header {','.join(ROUTE_COLUMNS)}")
        header = [h.strip() for h in header]
        missing = [c for c in ROUTE_COLUMNS if c not in header]
        if missing:
            raise RouteError(f"{path}: line 1: missing column(s) {', '.join(missing)} (header: {','.join(header)})")
        col = [header.index(c) for c in ROUTE_COLUMNS]
        poses = []
        blank_line = None  # blank lines may only trail, so that row t is always on line t + 2
        for line_no, row in enumerate(reader, start=2):
            if not any(cell.strip() for cell in row):
                blank_line = blank_line or line_no
                continue
            if blank_line is not None:
                raise RouteError(f"{path}: line {blank_line}: empty row inside the route")
            try:
                values = [float(row[c]) for c in col]
            except (ValueError, IndexError):
                raise RouteError(f"{path}: line {line_no}: non-numeric or missing value in {row}") from None
            if not all(math.isfinite(v) for v in values):
                raise RouteError(f"{path}: line {line_no}: non-finite value in {row}")
            _, x, y, z, yaw = values
            if yaw % 90 or any(c - math.floor(c) != 0.5 for c in (x, y, z)):
                raise RouteError(
                    f"{path}: line {line_no}: pose ({x}, {y}, {z}, {yaw} deg) is not on the lattice "
                    "(voxel centres ending in .5, yaw a multiple of 90)"
                )
            poses.append((math.floor(x), math.floor(y), math.floor(z), int(yaw // 90) % 4))
    if not poses:
        raise RouteError(f"{path}: no poses after the header")
    return np.array(poses, dtype=np.int64)


def poses_to_actions(city: City, poses: np.ndarray, grid: np.ndarray | None = None, source: str = "route") -> np.ndarray:
    """Actions that fly `poses` (from the city's start), with STAY for repeated poses.

    Checks that the route starts at the city's start pose, stays in the field, never enters a building
    and moves one lattice step at a time, raising `RouteError` with the CSV line number otherwise.
    """
    from .env import ACTIONS, STAY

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
    moves = np.abs(np.diff(poses[:, :3], axis=0)).sum()
    turns = int((np.diff(poses[:, 3]) % 4 != 0).sum())
    return Replay(inspected_step, float(moves), len(poses) - 1, turns)
