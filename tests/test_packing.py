"""The packing bound (`planners.packing`): below the exact optimum on tiny cities at 4 and 8 headings,
never below the position count it generalises, and above it where a position sees several cells but a
move reveals few."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from taichi_city.planners import PlanInput, lower_bound
from taichi_city.planners.packing import packing_weight
from test_planners_headings import BOUND_CITIES, box, brute_force_optimum, config, env_actions, tiny

ROOT = Path(__file__).resolve().parents[1]
CITIES = {**BOUND_CITIES,
          "wall, 2 layers": lambda: tiny((7, 4, 4), [box((2, 2, 0), (4, 3, 2))], cell=(1, 1)),
          "wall, 3 rows": lambda: tiny((7, 4, 5), [box((2, 2, 0), (4, 3, 3))], cell=(2, 1)),
          "L step": lambda: tiny((7, 7, 3), [{"boxes": [box((2, 2, 0), (4, 3, 1)), box((2, 3, 0), (3, 4, 1))]}],
                                 cell=(1, 1)),
          "pillar, 3 layers": lambda: tiny((5, 5, 5), [box((2, 2, 0), (3, 3, 3))], cell=(1, 1))}


def packing_bound(inp) -> float:
    w, _ = packing_weight(inp)
    return (math.ceil(w - 1e-6) if inp.headings == 4 else w) + lower_bound(inp).transfer_term


SLOW_BRUTE_FORCE = {"wall, 2 layers", "wall, 3 rows", "pillar, 3 layers"}
"""Cities whose exact optimum takes 20-75 s: in the slow run (`-m slow`)."""


def cases(names, slow_names, slow_pairs=()):
    return [pytest.param(n, h, marks=pytest.mark.slow) if n in slow_names or (n, h) in slow_pairs else (n, h)
            for n in names for h in (4, 8)]


@pytest.mark.parametrize("name, headings", cases(CITIES, SLOW_BRUTE_FORCE, {("two apart", 8), ("long wall", 8)}))
def test_packing_bound_below_the_optimum(name, headings):
    city = CITIES[name]()
    assert city.cells.n <= 14
    inp = PlanInput.build(city, config(headings))
    best = brute_force_optimum(city, headings)
    assert packing_bound(inp) <= best + 1e-9, (packing_bound(inp), best)


def test_packing_is_above_the_position_count_at_8_headings():
    """Beside a wall at 8 headings a position sees 3 cells but a move along it reveals one."""
    from taichi_city.city import load_city

    city = load_city(ROOT / "cities" / "geojson" / "sample_district.json")
    inp = PlanInput.build(city, config(8))
    w, n = packing_weight(inp)
    assert n == city.cells.n
    assert w > 1.05 * lower_bound(inp).view_term


def brute_force_one_building(city, headings: int) -> float:
    """Exact shortest route under the env's one-building rule, over every building order: Dijkstra over
    (pose, inspected set), a seen cell counting only while its building is the first unfinished one of the
    order (the start pose's own view counted the same way)."""
    import heapq
    import itertools

    import numpy as np

    from taichi_city.city import EMPTY
    from taichi_city.planners import lattice
    from taichi_city.planners.lattice import heading_vectors

    inp = PlanInput.build(city, config(headings))
    table, grid = inp.table, inp.grid
    free = grid == EMPTY
    vec = heading_vectors(headings)
    cell_of = {tuple(p): c for p, c in zip(np.column_stack([table.positions(), table.yaw]).tolist(),
                                           table.cell.tolist())}
    reach = lattice.reachable_free(grid, inp.city.start_voxel)
    targets = {c for p, c in cell_of.items() if reach[p[:3]]}
    building = inp.cells.building
    best = math.inf
    for order in itertools.permutations(sorted({int(building[c]) for c in targets})):
        need = [sum(1 << c for c in targets if building[c] == b) for b in order]

        def seen(pose, mask):
            c = cell_of.get(pose)
            if c is None:
                return mask
            current = next(b for b, m in zip(order, need) if mask & m != m)
            return mask | (1 << c) if building[c] == current else mask

        full = sum(need)
        start = (inp.start_pose, seen(inp.start_pose, 0))
        dist, heap = {start: 0.0}, [(0.0, start)]
        while heap:
            d, (pose, mask) = heapq.heappop(heap)
            if d > dist[(pose, mask)] + 1e-12 or d >= best:
                continue
            if mask == full:
                best = d
                break
            for p, cost in env_actions(pose, free, vec, headings):
                state = (p, seen(p, mask))
                if d + cost < dist.get(state, math.inf) - 1e-12:
                    dist[state] = d + cost
                    heapq.heappush(heap, (d + cost, state))
    return best


TWO_BUILDING = {"two apart": CITIES["two apart"],
    "2 m street": lambda: tiny((7, 5, 3), [box((1, 2, 0), (2, 3, 1)), box((4, 2, 0), (5, 3, 1))], cell=(1, 1)),
    "street, 2 layers": lambda: tiny((7, 4, 4), [box((1, 1, 0), (2, 3, 2)), box((4, 1, 0), (5, 2, 2))], cell=(1, 2))}


@pytest.mark.parametrize("name, headings", cases(TWO_BUILDING, set(), {("two apart", 8), ("street, 2 layers", 8)}))
def test_one_building_packing_below_the_one_building_optimum(name, headings):
    city = TWO_BUILDING[name]()
    assert city.cells.n <= 14 and len(city.buildings) == 2
    inp = PlanInput.build(city, config(headings))
    w, _ = packing_weight(inp, one_building=True)
    bound = (math.ceil(w - 1e-6) if headings == 4 else w) + lower_bound(inp).transfer_term
    best = brute_force_one_building(city, headings)
    assert bound <= best + 1e-9
    assert lower_bound(inp).class_bound_m <= best + 1e-9  # the class changes count under the same rule
    assert packing_weight(inp, one_building=False)[0] <= brute_force_optimum(city, headings) + 1e-9
