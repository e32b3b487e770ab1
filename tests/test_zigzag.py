"""The zigzag sweep (`planners.zigzag`): every cell seen with legal steps at 4 and 8 headings (numpy and Taichi
env replays, with a setback, an odd row and a courtyard), fewer metres than the loops where the rows meet,
and on turned squares about the aligned square's length."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import assert_covers_with_legal_steps, plans_by_sweep

from taichi_city.city import city_from_dict
from taichi_city.config import EnvConfig
from taichi_city.planners import PlanInput, plan_route

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from bench_walls import turned_square  # noqa: E402


def city(buildings, size=(40, 40, 14)):
    return city_from_dict({"name": "z", "size": list(size), "cell": [1, 2], "start": [0.5, 0.5, 0.5],
                           "buildings": buildings})


CITIES = {
    "box, 4 rows": lambda: city([{"min": [10, 10, 0], "max": [30, 20, 8]}]),
    "box, 5 rows": lambda: city([{"min": [10, 10, 0], "max": [30, 20, 10]}]),
    "tower on a podium (setback)": lambda: city([{"boxes": [{"min": [8, 8, 0], "max": [30, 26, 4]},
                                                            {"min": [12, 12, 4], "max": [22, 20, 12]}]}]),
    "courtyard": lambda: city([{"footprint": [[6, 6], [34, 6], [34, 34], [6, 34]],
                                "holes": [[[14, 14], [26, 14], [26, 26], [14, 26]]], "height": 6}]),
    "turned square": lambda: city([{"footprint": [[20, 6], [34, 20], [20, 34], [6, 20]], "height": 8}]),
}


@pytest.fixture(scope="module")
def plans():
    return plans_by_sweep(CITIES, ("loops", "zigzag", "best"))


@pytest.mark.parametrize("headings", [4, 8])
@pytest.mark.parametrize("name", list(CITIES))
def test_zigzag_covers_every_cell_with_legal_steps(plans, name, headings):
    c, inp, by_sweep = plans[name, headings]
    assert_covers_with_legal_steps(inp, by_sweep, headings)
    assert by_sweep["best"].path_length_m <= by_sweep["loops"].path_length_m + 1e-9


@pytest.mark.parametrize("headings", [4, 8])
def test_zigzag_beats_the_loops_where_rows_meet(plans, headings):
    """Two rows per loop: each outside corner passed once per pair of rows (4 rows of a box), and on a turned
    wall's staircase one crossing per notch for the faces of both rows."""
    for name in ("box, 4 rows", "turned square"):
        _, _, by_sweep = plans[name, headings]
        assert by_sweep["zigzag"].path_length_m < by_sweep["loops"].path_length_m, name
    _, _, by_sweep = plans["turned square", 4]
    assert by_sweep["zigzag"].path_length_m < 0.85 * by_sweep["loops"].path_length_m


@pytest.mark.parametrize("headings", [4, 8])
def test_zigzag_replays_in_the_taichi_env(plans, headings):
    from taichi_city.env import InspectionEnv
    from taichi_city.routes import replay_route

    c, _, by_sweep = plans["tower on a podium (setback)", headings]
    plan = by_sweep["zigzag"]
    env = InspectionEnv(c, 1, EnvConfig(headings=headings), building_order=plan.order)
    replay = replay_route(env, plan.poses)
    np.testing.assert_array_equal(replay.inspected_step, plan.inspected_step)
    assert replay.coverage == 1.0 and env.episode_stats(0)["collisions"] == 0


@pytest.mark.parametrize("angle", [10.0, 45.0])
def test_turned_squares_fly_about_the_aligned_length(angle):
    """The issue's 28 m square: with the zigzag, 8 headings fly the turned square within 6% of the aligned one
    (the loops: within 1% at 45 degrees, 3.5% at 10), and 4 headings the 10 degree square within 1%, where its
    loops fly 13% more (the staircase's Manhattan length, once per row)."""
    def path(a, h, sweep):
        c = turned_square(a)
        return plan_route(c, inp=PlanInput.build(c, EnvConfig(headings=h)), sweep=sweep).path_length_m

    assert path(angle, 8, "zigzag") <= 1.06 * path(0.0, 8, "zigzag")
    if angle == 10.0:
        assert path(angle, 4, "zigzag") <= 1.01 * path(0.0, 4, "zigzag")
        assert path(angle, 4, "loops") > 1.10 * path(0.0, 4, "loops")
