"""The lower bound's parts (planners/bound.py) against brute-force optima on tiny turned and multi-row
cities at 4 and 8 headings, its window ratios against an exact enumeration of windows, a turned square
where the window bound beats the others, and the distinct-cell position count against the old one."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from taichi_city.city import city_from_dict
from taichi_city.planners import PlanInput, lower_bound, plan_route
from taichi_city.planners import bound
from taichi_city.planners.lattice import SQRT2, reachable_free

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "tools"))
from bench_walls import turned_square  # noqa: E402
from test_planners_headings import box, brute_force_optimum, config, diamond, tiny  # noqa: E402

PARTS = ("position_bound_m", "packing_bound_m", "window_bound_m", "window_transfer_bound_m", "class_bound_m")

CASES = {
    "pillar, 2 rows, start above": lambda: tiny((3, 3, 5), [box((1, 1, 0), (2, 2, 4))], cell=(1, 2),
                                                start=(0.5, 0.5, 4.5)),
    "pillar, 2 rows, start in view": lambda: tiny((3, 3, 5), [box((1, 1, 0), (2, 2, 4))], cell=(1, 2),
                                                  start=(1.5, 0.5, 1.5)),
    "diamond, 2 rows": lambda: city_from_dict({"name": "d", "size": [7, 7, 5], "cell": [2, 2], "start": [0.5, 0.5, 0.5],
                                               "buildings": [diamond(3.5, 3.5, 2, 4)]}),
    "diamond, 1 row": lambda: city_from_dict({"name": "d", "size": [7, 7, 3], "cell": [1, 2], "start": [0.5, 0.5, 0.5],
                                              "buildings": [diamond(3.5, 3.5, 2, 2)]}),
    "staircase pair, 1 m rows": lambda: tiny((6, 6, 3), [{"boxes": [box((2, 2, 0), (3, 3, 1)),
                                                                    box((3, 3, 0), (4, 4, 1))]}],
                                             cell=(2, 1), start=(0.5, 0.5, 1.5)),
}


THREE_ROWS = {"pillar, 3 rows": lambda: tiny((3, 3, 7), [box((1, 1, 0), (2, 2, 6))], cell=(1, 2),
                                             start=(0.5, 0.5, 0.5))}
"""A pillar of 3 rows of 2 layers: the class changes lift the bound to within 1 m of the optimum at 4 headings
(35-50 s of brute force per heading count: in the slow run)."""


@pytest.mark.parametrize("headings", [4, 8])
@pytest.mark.parametrize("name", list(CASES) + [pytest.param(n, marks=pytest.mark.slow) for n in THREE_ROWS])
def test_every_part_below_brute_force_optimum(name, headings):
    city = {**CASES, **THREE_ROWS}[name]()
    inp = PlanInput.build(city, config(headings))
    assert inp.cells.n <= 14
    b = lower_bound(inp, bound.WINDOW_MOVES)
    best = brute_force_optimum(city, headings)
    for part in PARTS:
        assert getattr(b, part) <= best + 1e-9, (part, b, best)
    assert 0 < b.total_m <= max(getattr(b, p) for p in PARTS) + 1e-9
    assert isinstance(b.total_m, int)
    assert lower_bound(inp).total_m <= b.total_m  # without windows, never more


def exact_window_ratio(inp, moves: range) -> np.ndarray:
    """Per cell, the largest |New(w)| / length(w) over every window of `moves` moves (any start) that shows
    it newly, by enumeration (what `_Positions.window_ratio` must bound from above)."""
    grid, table = inp.grid, inp.table
    reach = reachable_free(grid, inp.city.start_voxel)
    pos = bound._Positions(table, reach, inp.city.cell[1])
    vecs = [(1, 0, 0), (0, 1, 0), (-1, 0, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]
    if inp.headings == 8:
        vecs += [(1, 1, 0), (-1, 1, 0), (-1, -1, 0), (1, -1, 0)]

    def free(v):
        return all(0 <= v[a] < grid.shape[a] for a in range(3)) and bool(reach[v])

    nu = np.zeros(inp.cells.n)
    for start in map(tuple, np.argwhere(reach)):
        base = set(pos._cells_at(start))
        frontier = [(start, frozenset(), 0.0)]
        for j in range(1, max(moves) + 1):
            grown = []
            for p, new, length in frontier:
                for d in vecs:
                    q = (p[0] + d[0], p[1] + d[1], p[2] + d[2])
                    if not free(q) or (d[0] and d[1] and not (free((q[0], p[1], p[2])) and free((p[0], q[1], p[2])))):
                        continue
                    grown.append((q, new | (set(pos._cells_at(q)) - base), length + (SQRT2 if d[0] and d[1] else 1.0)))
            frontier = grown
            if j in moves:
                for _, new, length in frontier:
                    for e in new:
                        nu[e] = max(nu[e], len(new) / length)
    return nu


@pytest.mark.parametrize("headings", [4, 8])
@pytest.mark.parametrize("name", ["pillar, 2 rows, start above", "diamond, 2 rows"])
def test_window_ratio_bounds_every_window(name, headings):
    inp = PlanInput.build(CASES[name](), config(headings))
    pos = bound._Positions(inp.table, reachable_free(inp.grid, inp.city.start_voxel), inp.city.cell[1])
    k = bound.WINDOW_MOVES
    exact = exact_window_ratio(inp, range(k, 2 * k))
    assert (pos.window_ratio(k, entry=False, cells_n=inp.cells.n) >= exact - 1e-9).all()
    assert exact.max() > 0


def test_patterns_name_returns_and_crossings():
    coef, length = bound._patterns(2, 2, False, False)
    kinds = {tuple(bound._GAINS[i] for i in np.flatnonzero(c) for _ in range(int(c[i]))) for c in coef}
    assert ("cross", "return0") in kinds  # up into the next band and straight back: the start's band again
    assert ("intra", "cross") in kinds and ("axis", "cross") in kinds
    assert ("cross", "cross") not in kinds  # bands of 2 layers: two crossings need a move between
    assert set(length) == {2.0}


def old_position_bound(inp) -> int:
    """The bound before distinct cells and windows: entries per position, `ceil(sum 1 / m) - s + W`."""
    h = inp.table.headings
    reach = reachable_free(inp.grid, inp.city.start_voxel).ravel()
    lin = inp.table.key // h
    keep = reach[lin]
    lin, cell = lin[keep], inp.table.cell[keep]
    uniq, inverse, counts = np.unique(lin, return_inverse=True, return_counts=True)
    m = np.zeros(inp.cells.n, dtype=np.int64)
    np.maximum.at(m, cell, counts[inverse.reshape(-1)])
    s = inp.city.start_voxel
    start_lin = (s[0] * inp.grid.shape[1] + s[1]) * inp.grid.shape[2] + s[2]
    return math.ceil(np.sum(1.0 / m[m > 0]) - 1e-9) - int(np.isin(start_lin, uniq)) + lower_bound(inp).transfer_term


def test_window_bound_beats_the_position_count_on_a_turned_square():
    """On the 45 degree square at 8 headings the windows beat the position counts; the packing with paired band
    crossings beats both, so the total is the packing's or the class changes', and windows add nothing there."""
    city = turned_square(45.0)
    inp = PlanInput.build(city, config(8))
    b = lower_bound(inp, bound.WINDOW_MOVES)
    assert b.window_transfer_bound_m > max(b.position_bound_m, old_position_bound(inp))
    assert b.packing_bound_m > b.window_transfer_bound_m
    best = max(b.packing_bound_m, b.class_bound_m)
    assert b.total_m == math.floor(best - 1e-9) == lower_bound(inp).total_m
    assert b.total_m <= plan_route(city, "nn", inp=inp).path_length_m


def test_class_changes_of_a_pillar_count_its_pairs_of_rows_per_wall():
    """A 1 m pillar of 3 rows at 4 headings: per wall the rows meet at layers 1-2 and 3-4, so two classes (one per
    pair of meeting layers) hold every cell of a wall; 4 walls need 8 classes, 7 changes, and from the start
    at the pillar's corner column (no view column, 1 move away) nothing more. The packing cannot see them."""
    inp = PlanInput.build(THREE_ROWS["pillar, 3 rows"](), config(4))
    b = lower_bound(inp)
    assert (b.class_term, b.building_transfer_term) == (7, 0)
    assert b.total_m == b.class_bound_m > b.packing_bound_m


def test_class_changes_charge_every_corner_of_a_city_per_pair_of_rows():
    """On the imported village (small houses of 4 rows) the class changes beat `W`, which charges each
    corner once, and lift the bound above the packing's; the route stays above it."""
    from taichi_city.city import load_city

    city = load_city(ROOT / "cities" / "geojson" / "kirchberg_iller.json")
    inp = PlanInput.build(city, config(4))
    b = lower_bound(inp)
    assert b.class_term + b.building_transfer_term > 1.5 * b.transfer_term
    assert b.total_m == b.class_bound_m > 1.03 * b.packing_bound_m
    assert b.total_m <= plan_route(city, "nn", inp=inp).path_length_m


def test_distinct_cells_and_start_cells_raise_the_position_count():
    """Two yaws that see one cell count once; at 8 headings that lifts the count on the bundled district."""
    from taichi_city.city import load_city

    inp = PlanInput.build(load_city(ROOT / "cities" / "geojson" / "sample_district.json"), config(8))
    assert lower_bound(inp).position_bound_m > old_position_bound(inp)


def test_bound_when_no_allowed_pose_sees_a_cell():
    """A safety radius wider than the inspect distance leaves no pose that sees a cell: the bound is 0, with
    every cell counted unreachable, not an error."""
    from taichi_city.city import load_city

    city = load_city(ROOT / "cities" / "geojson" / "sample_district.json")
    inp = PlanInput.build(city, safety_radius_m=3.0)
    b = lower_bound(inp)
    assert b.total_m == 0 and b.transfer_term == 0 and b.unreachable_cells == city.cells.n
