"""The packing with paired band crossings (`planners.packing`, "Paired band crossings"): below the exact
optimum on tiny cities of two row bands (cell height 2) at 4 and 8 headings, with and without the env's
one-building rule; above the packing over single moves where a crossing reveals two cells of a staircase;
the same as it where the cell height is one layer (Lemma C needs two)."""

from __future__ import annotations

import math

import pytest

from taichi_city.planners import PlanInput, lower_bound
from taichi_city.planners.packing import packing_weight, packing_weights
from test_packing import brute_force_one_building, cases
from test_planners_headings import box, brute_force_optimum, config, tiny, turned_square


def steps(cell=(1, 2)):
    """A two-step 45 degree staircase of one building: a pillar 3 m tall (bands of layers 0-1 and 2) and one
    2 m tall touching it at a corner; beside the step a position sees a face of each."""
    return tiny((4, 4, 4), [{"boxes": [box((1, 1, 0), (2, 2, 3)), box((2, 2, 0), (3, 3, 2))]}], cell=cell)


PAIR_CITIES = {
    "steps": steps,
    "steps, taller": lambda: tiny((4, 4, 5), [{"boxes": [box((1, 1, 0), (2, 2, 4)), box((2, 2, 0), (3, 3, 2))]}],
                                  cell=(1, 2)),
    "two pillars": lambda: tiny((5, 3, 4), [box((1, 1, 0), (2, 2, 3)), box((3, 1, 0), (4, 2, 1))], cell=(1, 2)),
}

SLOW = {("steps", 4), ("steps", 8), ("steps, taller", 4), ("steps, taller", 8)}
"""Brute-force optima of 20-40 s: in the slow run (`-m slow`); the default run keeps the two pillars."""


def bound_m(inp, one_building: bool, pairs: bool = True) -> float:
    """The packing bound as `lower_bound` forms its packing part: `X` (rounded up at 4 headings) + `W`."""
    x, _ = packing_weight(inp, one_building=one_building, pairs=pairs)
    return (math.ceil(x - 1e-6) if inp.headings == 4 else x) + lower_bound(inp).transfer_term


@pytest.mark.parametrize("name, headings", cases(PAIR_CITIES, set(), SLOW))
def test_pairs_below_the_one_building_optimum(name, headings):
    """With the env's rule (the form `lower_bound` takes) against the exact optimum under the rule (for one
    building, the exact optimum)."""
    city = PAIR_CITIES[name]()
    assert city.cells.n <= 14 and city.cell[1] == 2
    inp = PlanInput.build(city, config(headings))
    best = brute_force_one_building(city, headings)
    assert bound_m(inp, one_building=True) <= best + 1e-9, (bound_m(inp, one_building=True), best)


@pytest.mark.slow
@pytest.mark.parametrize("headings", [4, 8])
def test_pairs_without_the_rule_below_the_optimum(headings):
    city = PAIR_CITIES["two pillars"]()
    inp = PlanInput.build(city, config(headings))
    assert bound_m(inp, one_building=False) <= brute_force_optimum(city, headings) + 1e-9


@pytest.mark.parametrize("one_building", [False, True])
def test_pairs_lift_the_packing_on_a_staircase(one_building):
    """Beside the step a crossing reveals two cells; alone they share 1 m, with the move after it 2 m."""
    inp = PlanInput.build(steps(), config(4))
    assert bound_m(inp, one_building) > bound_m(inp, one_building, pairs=False)


@pytest.mark.parametrize("headings", [4, 8])
def test_pairs_lift_the_packing_on_the_turned_square(headings):
    inp = PlanInput.build(turned_square(45.0), config(headings))
    new, n = packing_weight(inp, one_building=True, pairs=True)
    old, _ = packing_weight(inp, one_building=True, pairs=False)
    assert n == inp.cells.n and new > 1.1 * old


@pytest.mark.parametrize("headings", [4, 8])
@pytest.mark.parametrize("one_building", [False, True])
def test_no_pairs_with_bands_of_one_layer(headings, one_building):
    """With a cell height of 1 every vertical move crosses bands and two crossings can follow each other:
    the packing is the one over single moves."""
    for city in (steps(cell=(1, 1)), tiny((5, 3, 4), [box((1, 1, 0), (2, 2, 3))], cell=(1, 1))):
        inp = PlanInput.build(city, config(headings))
        assert packing_weight(inp, one_building, pairs=True) == packing_weight(inp, one_building, pairs=False)


@pytest.mark.parametrize("headings", [4, 8])
def test_single_moves_alone_come_with_the_pairs(headings):
    """`packing_weights` hands out the packing over single moves beside the one with pairs (bound 4 of
    `bound` adds the moves it does not credit to it): the same as asking for it alone, never above."""
    inp = PlanInput.build(turned_square(45.0), config(headings))
    best, single, n = packing_weights(inp, one_building=True, pairs=True)
    alone, _ = packing_weight(inp, one_building=True, pairs=False)
    assert single == pytest.approx(alone, rel=1e-6) and single <= best and n == inp.cells.n
