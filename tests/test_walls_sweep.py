"""The wall-by-wall sweep (`planners.walls`): every cell seen with legal steps at 4 and 8 headings (numpy and
Taichi env replays), each wall one straight run, shorter than the loops on boxes of an odd number of rows,
and "best" never longer than the loops."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import assert_covers_with_legal_steps, plans_by_sweep

from taichi_city.city import city_from_dict
from taichi_city.config import EnvConfig
from taichi_city.planners import PlanInput
from taichi_city.planners.sweep import BuildingSlots
from taichi_city.planners.walls import wall_ids


def city(buildings, size=(40, 40, 12), cell=(1, 2)):
    return city_from_dict({"name": "w", "size": list(size), "cell": list(cell), "start": [0.5, 0.5, 0.5],
                           "buildings": buildings})


def plus(cx, cy, arm, half, height):
    """A plus-shaped footprint: 12 outside and inside corners."""
    a, h = arm, half
    return {"footprint": [[cx - h, cy - a], [cx + h, cy - a], [cx + h, cy - h], [cx + a, cy - h], [cx + a, cy + h],
                          [cx + h, cy + h], [cx + h, cy + a], [cx - h, cy + a], [cx - h, cy + h], [cx - a, cy + h],
                          [cx - a, cy - h], [cx - h, cy - h]], "height": height}


CITIES = {
    "plus, 3 rows": lambda: city([plus(20, 20, 9, 3, 6)]),
    "plus, 4 rows": lambda: city([plus(20, 20, 9, 3, 8)]),
    "two boxes, 5 rows": lambda: city([{"min": [5, 5, 0], "max": [15, 11, 10]}, {"min": [22, 20, 0], "max": [30, 34, 7]}]),
    "turned square": lambda: city([{"footprint": [[20, 8], [32, 20], [20, 32], [8, 20]], "height": 6}]),
}


@pytest.fixture(scope="module")
def plans():
    return plans_by_sweep(CITIES, ("loops", "walls", "best"))


@pytest.mark.parametrize("headings", [4, 8])
@pytest.mark.parametrize("name", list(CITIES))
def test_walls_cover_every_cell_with_legal_steps(plans, name, headings):
    c, inp, by_sweep = plans[name, headings]
    assert_covers_with_legal_steps(inp, by_sweep, headings)


@pytest.mark.parametrize("headings", [4, 8])
@pytest.mark.parametrize("name", list(CITIES))
def test_best_is_never_longer_than_the_loops(plans, name, headings):
    _, _, by_sweep = plans[name, headings]
    assert by_sweep["best"].path_length_m <= by_sweep["loops"].path_length_m + 1e-9


def test_walls_beat_the_loops_on_boxes_of_odd_rows_and_best_takes_them(plans):
    """Five rows: each wall's boustrophedon ends at its far end, next to the following wall (4 headings)."""
    _, _, by_sweep = plans["two boxes, 5 rows", 4]
    assert by_sweep["walls"].path_length_m < by_sweep["loops"].path_length_m
    assert by_sweep["best"].path_length_m <= by_sweep["walls"].path_length_m


def test_each_wall_is_one_straight_run():
    c = CITIES["plus, 3 rows"]()
    inp = PlanInput.build(c, EnvConfig())
    slots = BuildingSlots(inp.table, inp.cells, None, 1, inp.grid)
    _, _, local = slots.slots(0)
    wall = wall_ids(slots, 0, local)
    assert len(np.unique(wall)) == 12  # the plus's 12 edges
    for w in np.unique(wall):  # one normal per wall
        assert len(np.unique(inp.cells.normal[local[wall == w]].round(3), axis=0)) == 1


@pytest.mark.parametrize("headings", [4, 8])
def test_walls_replay_in_the_taichi_env(plans, headings):
    from taichi_city.env import InspectionEnv
    from taichi_city.routes import replay_route

    c, _, by_sweep = plans["plus, 3 rows", headings]
    plan = by_sweep["walls"]
    env = InspectionEnv(c, 1, EnvConfig(headings=headings), building_order=plan.order)
    replay = replay_route(env, plan.poses)
    np.testing.assert_array_equal(replay.inspected_step, plan.inspected_step)
    assert replay.coverage == 1.0 and env.episode_stats(0)["collisions"] == 0
