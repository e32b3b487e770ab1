"""The packing bound (`planners.packing`): below the exact optimum on tiny cities at 4 and 8 headings,
never below the position count it generalises, and above it where a position sees several cells but a
move reveals few."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from taichi_city.planners import PlanInput, lower_bound
from taichi_city.planners.packing import packing_weight
from test_planners_headings import BOUND_CITIES, VIEW_CITIES, brute_force_optimum, config, box, tiny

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


@pytest.mark.parametrize("headings", [4, 8])
@pytest.mark.parametrize("name", list(CITIES))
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
