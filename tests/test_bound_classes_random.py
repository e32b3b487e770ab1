"""Bound 4 (class changes, `planners.bound`) and the packing over single moves against exact optima on a
seeded random sample of tiny cities: 1 to 3 buildings of one or two boxes (some on the field's edge, some
raised on another), cells of 1 or 2 m either way, 4 and 8 headings, starts anywhere free (inside view too),
some with a safety radius or a minimum altitude (`PlanInput.build`'s `allowed`).

The exact optimum here is a Dijkstra over (voxel, inspected cells, current building) under the env's
one-building rule: turns are free, so at a voxel every cell it shows of the current building is inspected,
and where that building is finished the walk picks any unfinished one to be next (every order at once; a
bigger inspected set is never worse, so inspecting all a voxel shows is optimal). It is checked against
`test_packing.brute_force_one_building` (poses and env actions, one order at a time) on tiny cities first.
Only voxels the planner may fly (`allowed`, diagonal moves with both side voxels allowed) are used, the
same walks the bound is for."""

from __future__ import annotations

import functools
import heapq
import math

import numpy as np
import pytest

from taichi_city.city import EMPTY, city_from_dict
from taichi_city.planners import PlanInput, lower_bound
from taichi_city.planners.lattice import reachable_free
from taichi_city.planners.packing import packing_weights
from test_packing import TWO_BUILDING, brute_force_one_building
from test_planners_headings import BOUND_CITIES, box, brute_force_optimum, config, tiny

MAX_CELLS = 12


def exact_one_building(inp) -> float:
    """Shortest walk (m) from the start inspecting every cell some flyable reachable voxel sees, a cell
    counting only while its building is current (module docstring)."""
    grid, table, cells = inp.grid, inp.table, inp.cells
    free = grid == EMPTY if inp.allowed is None else inp.allowed & (grid == EMPTY)
    start = tuple(int(v) for v in inp.city.start_voxel)
    reach = reachable_free(grid, start, inp.allowed)
    voxels = [tuple(v) for v in np.argwhere(reach).tolist()]
    index = {v: i for i, v in enumerate(voxels)}
    n_b = int(cells.n_buildings)
    see = [[0] * n_b for _ in voxels]
    need = [0] * n_b
    for p, c in zip(map(tuple, table.positions().tolist()), table.cell.tolist()):
        if p in index:
            b = int(cells.building[c])
            see[index[p]][b] |= 1 << c
            need[b] |= 1 << c
    live = [b for b in range(n_b) if need[b]]
    if not live:
        return 0.0
    full = sum(need)
    steps = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]
    if inp.headings == 8:
        steps += [(1, 1, 0), (1, -1, 0), (-1, 1, 0), (-1, -1, 0)]
    moves = []
    for x, y, z in voxels:
        out = []
        for dx, dy, dz in steps:
            q = index.get((x + dx, y + dy, z + dz))
            if q is None or (dx and dy and not (free[x + dx, y, z] and free[x, y + dy, z])):
                continue
            out.append((q, math.sqrt(2) if dx and dy else 1.0))
        moves.append(out)

    def arrive(p, mask, cur):
        """The states after inspecting what voxel `p` shows: `(mask, current)`, -1 when all is done."""
        mask |= see[p][cur]
        if mask & need[cur] != need[cur]:
            return [(mask, cur)]
        rest = [b for b in live if mask & need[b] != need[b]]
        return [(mask, -1)] if not rest else [s for b in rest for s in arrive(p, mask, b)]

    s = index[start]
    dist, heap = {}, []
    for b in live:
        for m, c in arrive(s, 0, b):
            dist[(s, m, c)] = 0.0
            heap.append((0.0, s, m, c))
    heapq.heapify(heap)
    while heap:
        d, p, m, c = heapq.heappop(heap)
        if d > dist[(p, m, c)] + 1e-12:
            continue
        if m == full:
            return d
        for q, cost in moves[p]:
            for state in arrive(q, m, c):
                if d + cost < dist.get((q, *state), math.inf) - 1e-12:
                    dist[(q, *state)] = d + cost
                    heapq.heappush(heap, (d + cost, q, *state))
    raise AssertionError("no walk inspects every cell")


def random_city(rng, n_buildings: int) -> dict | None:
    """A city dict of `n_buildings` buildings (one or two boxes each, footprints apart; fewer where they
    meet) on a 5-7 x 5-7 x 3-6 field."""
    nx, ny = (int(v) for v in rng.integers(5, 8, 2))
    nz = int(rng.integers(3, 7))
    cell = [(1, 1), (1, 2), (2, 1), (2, 2)][int(rng.integers(4))]
    small = n_buildings == 3 or rng.random() < 0.5  # 1 m footprints: room for 3 buildings within the cells
    buildings, occupied = [], np.zeros((nx, ny), dtype=bool)
    for _ in range(n_buildings):
        boxes = []
        for _ in range(int(rng.choice([1, 1, 2]))):
            w, d = (int(v) for v in rng.integers(1, 2 if small else 3, 2))
            x0 = int(rng.integers(0 if rng.random() < 0.15 else 1, nx - w))
            y0 = int(rng.integers(0 if rng.random() < 0.15 else 1, ny - d))
            z0 = 0 if not boxes or rng.random() < 0.7 else int(rng.integers(1, 3))
            top = min(int(rng.integers(z0 + 1, z0 + 5)), nz if rng.random() < 0.2 else nz - 1)
            if top <= z0:
                continue
            boxes.append(box((x0, y0, z0), (x0 + w, y0 + d, top)))
        if not boxes:
            continue
        foot = np.zeros((nx, ny), dtype=bool)
        for b in boxes:
            foot[b["min"][0]:b["max"][0], b["min"][1]:b["max"][1]] = True
        if (foot & occupied).any():
            continue
        occupied |= foot
        buildings.append(boxes[0] if len(boxes) == 1 else {"boxes": boxes})
    if not buildings:
        return None
    data = {"name": "r", "size": [nx, ny, nz], "cell": list(cell), "start": [0.5, 0.5, 0.5], "buildings": buildings}
    try:
        city = city_from_dict(data)
    except ValueError:
        return None
    if not 1 <= city.cells.n <= MAX_CELLS:
        return None
    free = np.argwhere(city.voxelize() == EMPTY)
    data["start"] = [float(v) + 0.5 for v in free[int(rng.integers(len(free)))]]
    return data


@functools.lru_cache(maxsize=None)
def sample(seed: int, n: int, pilot: bool = False) -> tuple:
    """`n` cases `(city dict, headings, safety radius, minimum altitude)`, buildings with cells to inspect 1,
    2, 3, 2, 1, 2, 3, 2, ... (a cell some flyable voxel reachable from the start sees in every case);
    `pilot`: each with a safety radius or a minimum altitude (the `allowed` voxels), else 40 % of them."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        want = (1, 2, 3, 2)[len(out) % 4]
        data = random_city(rng, want)
        if data is None:
            continue
        headings = int(rng.choice([4, 8]))
        r = rng.random() * (0.4 if pilot else 1.0)
        radius = float(rng.choice([0.3, 0.6, 1.0])) if r < 0.25 else 0.0
        altitude = float(rng.choice([1.0, 2.0])) if 0.25 <= r < 0.4 else 0.0
        inp = PlanInput.build(city_from_dict(data), config(headings), safety_radius_m=radius,
                              min_altitude_m=altitude)
        reach = reachable_free(inp.grid, inp.city.start_voxel, inp.allowed)
        seen = inp.table.cell[reach.ravel()[inp.table.key // headings]]
        if len(np.unique(inp.cells.building[seen])) != want:
            continue
        out.append((data, headings, radius, altitude))
    return tuple(out)


def check(data, headings, radius, altitude):
    inp = PlanInput.build(city_from_dict(data), config(headings), safety_radius_m=radius, min_altitude_m=altitude)
    best = exact_one_building(inp)
    b = lower_bound(inp)
    single = packing_weights(inp, one_building=True, pairs=True)[1]
    x1 = math.ceil(single - 1e-6) if headings == 4 else single
    assert b.class_bound_m <= best + 1e-9, (data, headings, radius, altitude, b, best)
    assert x1 <= best + 1e-9, (data, headings, x1, best)
    assert b.total_m <= best + 1e-9, (data, headings, b, best)
    return b, best


@pytest.mark.parametrize("name, headings", [("one voxel", 4), ("one voxel", 8), ("diagonal pair", 8),
                                            ("two layers", 4), ("2 m street", 4), ("2 m street", 8)])
def test_exact_solver_matches_the_pose_brute_force(name, headings):
    """The voxel-level Dijkstra against the pose-level ones of the lead's tests (every order; one building:
    the rule changes nothing)."""
    city = {**BOUND_CITIES, **TWO_BUILDING}[name]()
    want = (brute_force_one_building if len(city.buildings) > 1 else brute_force_optimum)(city, headings)
    assert abs(exact_one_building(PlanInput.build(city, config(headings))) - want) < 1e-9


def test_the_rule_costs_metres_the_solver_sees():
    """Two 1 m pillars across a 1 m street, the start between them: without the rule one walk sees both
    facades at once; with it the street's view of the second pillar counts only after the first is done."""
    city = tiny((5, 3, 3), [box((1, 1, 0), (2, 2, 1)), box((3, 1, 0), (4, 2, 1))], start=(2.5, 1.5, 0.5))
    inp = PlanInput.build(city, config(4))
    assert exact_one_building(inp) > brute_force_optimum(city, 4)


TIGHT = [  # bound 4 meets the optimum exactly here (found by the search): a pillar of 2 rows of 1 m cells
    ({"name": "p", "size": [3, 3, 3], "cell": [1, 1], "start": [2.5, 1.5, 1.5],
      "buildings": [{"min": [1, 1, 0], "max": [2, 2, 2]}]}, 4, 0.0, 0.0, 10.0),
    ({"name": "p", "size": [5, 5, 3], "cell": [1, 1], "start": [1.5, 2.5, 0.5],
      "buildings": [{"min": [2, 2, 0], "max": [3, 3, 2]}]}, 4, 0.0, 1.0, 7.0),
    ({"name": "p", "size": [5, 3, 3], "cell": [1, 1], "start": [1.5, 2.5, 0.5],
      "buildings": [{"min": [1, 1, 0], "max": [2, 2, 2]}, {"min": [3, 1, 0], "max": [4, 2, 1]}]}, 4, 0.0, 0.0, 16.0),
]


@pytest.mark.parametrize("data, headings, radius, altitude, optimum", TIGHT)
def test_tight_cases(data, headings, radius, altitude, optimum):
    b, best = check(data, headings, radius, altitude)
    assert best == optimum and b.class_bound_m == optimum


FAST, SLOW = 40, 600
"""Random cities in the default run (about 10 s) and in the slow one: the default run is kept under 10 minutes."""


@pytest.mark.parametrize("i", range(FAST))
def test_class_bound_below_the_optimum(i):
    check(*sample(20261221, FAST)[i])


@pytest.mark.parametrize("i", range(FAST // 4))
def test_class_bound_below_the_optimum_with_allowed_voxels(i):
    data, headings, radius, altitude = sample(7, FAST // 4, pilot=True)[i]
    assert radius > 0 or altitude > 0
    check(data, headings, radius, altitude)


@pytest.mark.slow
@pytest.mark.parametrize("i", range(SLOW // 4))
def test_class_bound_below_the_optimum_with_allowed_voxels_more(i):
    check(*sample(8, SLOW // 4, pilot=True)[i])


@pytest.mark.slow
@pytest.mark.parametrize("i", range(SLOW))
def test_class_bound_below_the_optimum_more(i):
    check(*sample(4, SLOW)[i])
