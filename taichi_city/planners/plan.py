"""A complete classical route: building order, then per building travel (shortest lattice path) and sweep.

Everything is planned from the voxel grid (`City.voxelize()`), so any building shape works. The route
is checked with the env's own rule replayed in numpy (`lattice.simulate_inspection`, one building at a
time in the planned order); `tools/plan_route.py` replays it in the Taichi env as well.

Pilot options (`PlanInput.build`): `standoff_m` sweeps the walls from at least that far (the paper's
lattice gives 0.5, 1.5 or 2.5 m; inspection pilots fly 3-10 m, which needs an inspect distance that
reaches); `safety_radius_m` keeps every planned move that far from the city's real polygons: only
voxels whose centre is `sqrt(r^2 + 0.25)` from them may be flown (`safety.Obstacles.free_voxels`, the
footprints inflated), which keeps every 1 m move between two such centres at least `r` from any wall,
edge or corner (the nearest point of an edge or corner to a move is within 0.5 m, along the move, of
one of its ends; a diagonal move of 8 headings is flown only when its two side voxels are allowed too, and a
point outside the four discs of radius `sqrt(r^2 + 0.25)` around a unit square's corners is at least that far
from its diagonal); `min_altitude_m` keeps the flight that high above the take-off point outside the
take-off column. Defaults are the paper's.

Sweeps (`PlanInput.sweep`, `SWEEPS`): "loops" (the default, one loop per row of cells, `sweep`), "columns"
(climb or descend beside the wall and move along it, `columns`), "walls" (every row of one wall before
the next, `walls`), "hybrid" (columns on the turned walls, loops elsewhere), "zigzag" (two rows per loop,
crossing between them where a cell is due, `zigzag`), or "best": per building each of them, from the drone's
pose, keeping the shortest (with
the straight-line distance on to the next building), so no building's sweep is longer than its loops from
there; its building order is solved on `order_distances` (ring gaps mixed with centre gaps).

`EnvConfig.headings` 8 plans in the world of 8 yaws: view table, sweep, travel and bound at 8 headings
(diagonal moves of sqrt(2) m); `path_length_m` is a float either way.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..city import EMPTY, City
from ..config import EnvConfig
from ..facades import FacadeCells, build_facade_cells
from ..routes import headings_of, turn_count
from .columns import column_estimate_m, sweep_columns, sweep_hybrid, turned_cells
from .walls import sweep_walls
from .zigzag import sweep_zigzag
from .lattice import ViewTable, build_view_table, plane_m, route_length_m, simulate_inspection
from .order import building_distances, path_cost, ring_rectangles, solve_order
from .sweep import BuildingSlots, RouteBuilder, choose_entries, sweep_building

SWEEPS = ("loops", "columns", "walls", "hybrid", "zigzag", "best")
"""Facade sweep of each building: loops (`sweep`), columns (`columns`), wall by wall (`walls`), columns on the
turned walls and loops elsewhere (`columns.sweep_hybrid`), two rows per loop (`zigzag`), or per building the
shortest of the five."""


@dataclass(frozen=True)
class PlanInput:
    """What every planner and the lower bound share for one city: grid, cells, view table, distances."""

    city: City
    grid: np.ndarray
    cells: FacadeCells
    table: ViewTable
    distances: np.ndarray
    seconds: float
    allowed: np.ndarray | None = None
    """Bool grid of the voxels the route may fly through (free, inflated, above the minimum altitude);
    None: every free voxel (the paper)."""
    sweep_standoff: int = 1
    """Voxels from the wall to the sweep's slots (1 = adjacent, 0.5 m from the face)."""
    headings: int = 4
    """`EnvConfig.headings`: the yaws of the view table and the route (8: diagonal moves too)."""
    sweep: str = "loops"
    """One of `SWEEPS`: loops, columns, walls, hybrid, zigzag, or per building the shortest of them from the drone's
    pose."""
    turn_cost_m: float = 0.0
    """Metres a 90 degree turn counts for when "best" compares sweeps: 0 compares path length only (the
    paper's objective); more leans towards sweeps with fewer turns (a crude proxy of a mission's flight time,
    which also counts photo stops: README, "Sweeps")."""

    def __post_init__(self) -> None:
        if self.sweep not in SWEEPS:
            raise ValueError(f"sweep must be one of {SWEEPS}, got {self.sweep!r}")
        if not (math.isfinite(self.turn_cost_m) and self.turn_cost_m >= 0):
            raise ValueError(f"turn cost must be a number of metres >= 0, got {self.turn_cost_m!r}")

    @classmethod
    def build(cls, city: City, cfg: EnvConfig | None = None, grid: np.ndarray | None = None,
              standoff_m: float | None = None, safety_radius_m: float = 0.0, min_altitude_m: float = 0.0,
              sweep: str = "loops", turn_cost_m: float = 0.0) -> PlanInput:
        """Grid, cells, the env's view table and the order distances of `city`, with the pilot options
        of the module docstring (a `ValueError` naming the option when the inspect distance is too short)."""
        t0 = time.perf_counter()
        cfg = cfg or EnvConfig()
        grid = city.voxelize() if grid is None else grid
        cells = build_facade_cells(grid, city.cell, city.buildings)
        headings = headings_of(cfg)
        table = build_view_table(grid, cells, cfg.inspect_distance, headings)
        distances = building_distances(grid, city.start_voxel)
        standoff = 1 if standoff_m is None else standoff_voxels(standoff_m)
        if standoff - 0.5 > cfg.inspect_distance:
            raise ValueError(f"standoff {standoff_m:g} m puts the drone {standoff - 0.5:g} m from the walls, beyond "
                             f"the inspect distance {cfg.inspect_distance:g} m; raise the inspect distance to at "
                             f"least {standoff - 0.5:g} m")
        allowed = None
        if safety_radius_m > 0 or min_altitude_m > 0:
            from ..safety import Obstacles

            inflate = math.hypot(safety_radius_m, 0.5) if safety_radius_m > 0 else 0.0
            allowed = (grid == EMPTY) & Obstacles(city).free_voxels(city.size, inflate)
            i, j, k = city.start_voxel
            layers = np.arange(city.size[2])
            low = layers - k < min_altitude_m - 1e-9  # altitude above the take-off voxel
            climb = allowed[i, j] & low & (layers >= k)  # the take-off column up to the minimum altitude
            allowed[:, :, low] = False
            allowed[i, j] |= climb
            allowed[i, j, k] = True  # the take-off point itself
        return cls(city, grid, cells, table, distances, time.perf_counter() - t0, allowed, standoff, headings, sweep,
                   turn_cost_m)

    @property
    def start_pose(self) -> tuple[int, int, int, int]:
        """The city's start pose, its yaw an index of `headings`."""
        i, j, k, yaw = self.city.start_pose
        return (i, j, k, yaw * (self.headings // 4))


class RouteFigures:
    """Path, turns and steps of a plan's `poses` (one computation for every planner's result)."""

    poses: np.ndarray
    headings: int = 4

    @property
    def path_length_m(self) -> float:
        """Metres: 1 per axis move, sqrt(2) per diagonal move (the env's path counter)."""
        return route_length_m(self.poses)

    @property
    def turns(self) -> int:
        """Turns of one yaw step (90 or 45 degrees)."""
        return turn_count(self.poses, self.headings)

    @property
    def steps(self) -> int:
        return len(self.poses) - 1


@dataclass
class Plan(RouteFigures):
    """A planned route and what the numpy replay of the env's rule says about it."""

    poses: np.ndarray
    """`(T, 4)` voxel i, j, k, yaw index; row 0 is the start pose."""
    order: list[int]
    """Building ids in the order they are inspected (what the env's `building_order` takes)."""
    inspected_step: np.ndarray
    unreachable: list[int]
    order_cost: int
    """Sum of the order's lattice distances (what the order solver minimised)."""
    timings: dict[str, float] = field(default_factory=dict)
    headings: int = 4
    sweeps: dict[int, str] = field(default_factory=dict)
    """Per building id with cells, the sweep it was flown with (under "best" the one kept)."""

    @property
    def coverage(self) -> float:
        return float((self.inspected_step >= 0).mean()) if len(self.inspected_step) else 1.0



def plan_route(city: City, order: str = "2opt", seed: int = 0, time_limit_s: float | None = None,
               inp: PlanInput | None = None, sweep: str | None = None,
               progress: Callable[[int, int], None] | None = None) -> Plan:
    """Plan a full inspection route of `city` with building order `order` (see `order.ORDERS`) and facade
    sweep `sweep` (see `SWEEPS`; None: `inp.sweep`). `progress(done, total)` is called after each building's
    sweep (a progress bar's hook: "best" at 8 headings takes minutes on a city of hundreds of buildings)."""
    t0 = time.perf_counter()
    inp = inp or PlanInput.build(city)
    if sweep is not None and sweep != inp.sweep:
        inp = dataclasses.replace(inp, sweep=sweep)
    t_input = inp.seconds  # counted even when `inp` was built before this call
    cells = inp.cells
    # Buildings with no cell (walled in by neighbours) go last: the env skips them only after the first.
    t1 = time.perf_counter()
    ids = solve_order(order_distances(inp), order, seed=seed, time_limit_s=time_limit_s)
    has_cells = cells.count[ids] > 0
    ids = [b for b, h in zip(ids, has_cells) if h] + [b for b, h in zip(ids, has_cells) if not h]
    slots = BuildingSlots(inp.table, cells, inp.allowed, inp.sweep_standoff, inp.grid)
    if inp.allowed is not None:  # buildings with cells no allowed pose sees never complete: take them last
        done = np.zeros(cells.n, dtype=bool)
        done[inp.table.cell[np.argsort(cells.building[inp.table.cell], kind="stable")][slots.is_slot]] = True
        whole = [bool(done[cells.first[b]:cells.first[b] + cells.count[b]].all()) for b in ids]
        ids = [b for b, w in zip(ids, whole) if w] + [b for b, w in zip(ids, whole) if not w]
    t2 = time.perf_counter()
    route = fly_order(inp, ids, slots, progress)
    t3 = time.perf_counter()
    poses = route.array()
    inspected_step = simulate_inspection(inp.table, cells, poses, ids)
    t4 = time.perf_counter()
    return Plan(
        poses=poses,
        order=ids,
        inspected_step=inspected_step,
        unreachable=route.unreachable,
        order_cost=path_cost(inp.distances, [0] + [b + 1 for b in ids]),
        timings={
            "input_s": t_input,
            "order_s": t2 - t1,
            "route_s": t3 - t2,
            "check_s": t4 - t3,
            "total_s": t_input + (t4 - t0),
        },
        headings=inp.headings,
        sweeps=route.sweeps,
    )


BEST_CENTRE_WEIGHT = 0.5
"""Under "best", the building order's distance is this share the gap between the buildings' centres (the
rest the gap between their rings, `order.building_distances`): a sweep leaves a building next to where it
entered, so the way on starts where the way in ended and crossing a building's extent costs too."""


def order_distances(inp: PlanInput) -> np.ndarray:
    """The distances the building order is solved on: `inp.distances` (ring to ring), mixed under "best" with
    the distance between the rings' centres (`BEST_CENTRE_WEIGHT`; an order heuristic's proxy, figures in the
    README)."""
    if inp.sweep != "best" or len(inp.distances) < 3:
        return inp.distances
    lo, hi = ring_rectangles(inp.grid)
    start = np.asarray(inp.city.start_voxel[:2], dtype=np.float64)
    centre = np.vstack([start, (lo + hi) / 2.0])
    between = np.abs(centre[:, None, :] - centre[None, :, :]).sum(axis=2)
    mixed = (1 - BEST_CENTRE_WEIGHT) * inp.distances + BEST_CENTRE_WEIGHT * between
    return np.round(mixed).astype(np.int64)


def standoff_voxels(standoff_m: float) -> int:
    """Lattice standoff (voxels from the wall) of a sweep at least `standoff_m` from it: the drone's
    centre is `n - 0.5` m from the face of the voxel it looks at."""
    if not (math.isfinite(standoff_m) and standoff_m > 0):
        raise ValueError(f"standoff must be a positive number of metres, got {standoff_m!r}")
    return max(1, math.ceil(standoff_m + 0.5 - 1e-9))


def fly_order(inp: PlanInput, ids: list[int], slots: BuildingSlots | None = None,
              progress: Callable[[int, int], None] | None = None) -> RouteBuilder:
    """Travel to and sweep each building of `ids` in turn, from the start pose, with `inp.sweep`.

    "best" flies the sweeps of each building from the drone's pose and keeps the one whose length plus the
    straight-line distance on to the next building's entry (`next_entry_m`) is shortest, loops on a tie."""
    free = inp.grid == EMPTY if inp.allowed is None else inp.allowed
    slots = slots or BuildingSlots(inp.table, inp.cells, inp.allowed, inp.sweep_standoff, inp.grid)
    rb = RouteBuilder(free, inp.start_pose, inp.headings)
    entries = choose_entries(slots, ids, inp.start_pose[:2])
    todo = [(b, entry) for b, entry in zip(ids, entries) if inp.cells.count[b] > 0]
    for n, (b, entry) in enumerate(todo):
        rb.watch_building(slots.watch(b), int(inp.cells.count[b]))
        if inp.sweep == "best":
            ahead = todo[n + 1] if n + 1 < len(todo) else None
            rb.sweeps[b] = _sweep_best(rb, slots, b, entry, ahead, inp.turn_cost_m)
        else:
            SWEEP_FUNCTIONS[inp.sweep](rb, slots, b, entry)
            rb.sweeps[b] = inp.sweep
        if progress is not None:
            progress(n + 1, len(todo))
    return rb


def _loops(rb: RouteBuilder, slots: BuildingSlots, b: int, entry, budget_m: float = math.inf) -> bool:
    """`sweep.sweep_building` with the contract of the other sweeps (never over budget: it is the reference)."""
    sweep_building(rb, slots, b, entry)
    return True


SWEEP_FUNCTIONS = {"loops": _loops, "columns": sweep_columns, "walls": sweep_walls, "hybrid": sweep_hybrid,
                   "zigzag": sweep_zigzag}


def _sweep_best(rb: RouteBuilder, slots: BuildingSlots, b: int, entry, ahead, turn_cost_m: float = 0.0) -> str:
    """The sweeps of `b` from the drone's pose; keep the shortest (`fly_order`; each 90 degrees of turning
    counted as `turn_cost_m` metres) and return its name. The columns are not flown where their estimate is
    already longer than the best so far, the hybrid not where no wall is turned; each sweep stops once its
    length is over that best."""
    before = rb.poses[-1]
    mark = rb.mark()

    def cost(branch) -> float:
        turning = 0.0
        if turn_cost_m and branch.poses:
            yaw = np.array([before[3]] + [p[3] for p in branch.poses])
            turning = turn_cost_m * 4 / rb.headings * float(np.count_nonzero(np.diff(yaw)))
        return branch.length_m(before) + next_entry_m(slots, branch.pose, ahead) + turning

    sweep_building(rb, slots, b, entry)
    best, name = rb.since(mark), "loops"
    best_m = cost(best)
    candidates = (["walls", "zigzag"] + (["hybrid"] if turned_cells(slots, b).any() else [])
                  + (["columns"] if column_estimate_m(slots, b, before) <= best_m else []))
    for sweep in candidates:
        rb.rewind(mark)
        if not SWEEP_FUNCTIONS[sweep](rb, slots, b, entry, budget_m=best_m):  # already longer than the best
            continue
        branch = rb.since(mark)
        branch_m = cost(branch)
        if branch_m < best_m - 1e-9:
            best, best_m, name = branch, branch_m, sweep
    rb.replay(best)
    return name


def next_entry_m(slots: BuildingSlots, pose, ahead) -> float:
    """Metres from `pose` to the next building `ahead = (b, entry column)` without obstacles: to its entry
    column (octile at 8 headings, else Manhattan) and to the nearer of its lowest and highest slot layers."""
    if ahead is None:
        return 0.0
    b, entry = ahead
    pos, _, _ = slots.slots(b)
    if len(pos) == 0:
        return 0.0
    if entry is None:
        entry = pos[0, :2]
    plane = plane_m(abs(int(pose[0]) - int(entry[0])), abs(int(pose[1]) - int(entry[1])), slots.headings)
    z = int(pose[2])
    return float(plane) + min(abs(z - int(pos[:, 2].min())), abs(z - int(pos[:, 2].max())))
