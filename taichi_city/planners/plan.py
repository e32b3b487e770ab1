"""A complete classical route: building order, then per building travel (shortest lattice path) and sweep.

Everything is planned from the voxel grid (`City.voxelize()`), so any building shape works. The route
is checked with the env's own rule replayed in numpy (`lattice.simulate_inspection`, one building at a
time in the planned order); `tools/plan_route.py` replays it in the Taichi env as well.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..city import EMPTY, City
from ..config import EnvConfig
from ..facades import FacadeCells, build_facade_cells
from .lattice import ViewTable, build_view_table, simulate_inspection
from .order import building_distances, path_cost, solve_order
from .sweep import BuildingSlots, RouteBuilder, choose_entries, sweep_building


@dataclass(frozen=True)
class PlanInput:
    """What every planner and the lower bound share for one city: grid, cells, view table, distances."""

    city: City
    grid: np.ndarray
    cells: FacadeCells
    table: ViewTable
    distances: np.ndarray
    seconds: float

    @classmethod
    def build(cls, city: City, cfg: EnvConfig | None = None, grid: np.ndarray | None = None) -> PlanInput:
        t0 = time.perf_counter()
        cfg = cfg or EnvConfig()
        grid = city.voxelize() if grid is None else grid
        cells = build_facade_cells(grid, city.cell)
        table = build_view_table(grid, cells, cfg.inspect_distance)
        distances = building_distances(grid, city.start_voxel)
        return cls(city, grid, cells, table, distances, time.perf_counter() - t0)

    @property
    def start_pose(self) -> tuple[int, int, int, int]:
        return self.city.start_pose


@dataclass
class Plan:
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

    @property
    def coverage(self) -> float:
        return float((self.inspected_step >= 0).mean()) if len(self.inspected_step) else 1.0

    @property
    def path_length_m(self) -> int:
        return int(np.abs(np.diff(self.poses[:, :3], axis=0)).sum())

    @property
    def turns(self) -> int:
        return int((np.diff(self.poses[:, 3]) % 4 != 0).sum())

    @property
    def steps(self) -> int:
        return len(self.poses) - 1


def plan_route(city: City, order: str = "2opt", seed: int = 0, time_limit_s: float | None = None,
               inp: PlanInput | None = None) -> Plan:
    """Plan a full inspection route of `city` with building order `order` (see `order.ORDERS`)."""
    t0 = time.perf_counter()
    inp = inp or PlanInput.build(city)
    t_input = inp.seconds  # counted even when `inp` was built before this call
    cells = inp.cells
    # Buildings with no cell (walled in by neighbours) go last: the env skips them only after the first.
    t1 = time.perf_counter()
    ids = solve_order(inp.distances, order, seed=seed, time_limit_s=time_limit_s)
    has_cells = cells.count[ids] > 0
    ids = [b for b, h in zip(ids, has_cells) if h] + [b for b, h in zip(ids, has_cells) if not h]
    t2 = time.perf_counter()
    route = fly_order(inp, ids)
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
    )


def fly_order(inp: PlanInput, ids: list[int]) -> RouteBuilder:
    """Travel to and sweep each building of `ids` in turn, from the start pose."""
    free = inp.grid == EMPTY
    slots = BuildingSlots(inp.table, inp.cells)
    rb = RouteBuilder(free, inp.start_pose)
    entries = choose_entries(slots, ids, inp.start_pose[:2])
    for b, entry in zip(ids, entries):
        n = int(inp.cells.count[b])
        if n == 0:
            continue
        rb.watch_building(slots.watch(b), n)
        sweep_building(rb, slots, b, entry)
    return rb
