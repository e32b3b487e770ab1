"""Column sweep (`planners.columns`) and the per-building choice `sweep="best"`: full coverage by the numpy
rule and by the Taichi env, legal steps, never longer than the loops, and shorter where columns see more."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from taichi_city.city import EMPTY, city_from_dict
from taichi_city.config import EnvConfig
from taichi_city.planners import PlanInput, plan_route
from taichi_city.planners.columns import column_estimate_m, ring_order, sweep_columns
from taichi_city.planners.lattice import first_bad_step
from taichi_city.planners.sweep import BuildingSlots, RouteBuilder, sweep_building

ROOT = Path(__file__).resolve().parents[1]


def city(name, size, buildings, start=(0.5, 0.5, 0.5)):
    return city_from_dict({"name": name, "size": list(size), "cell": [1, 2], "start": list(start),
                           "buildings": buildings})


def diamond(cx, cy, r, height):
    """A square footprint turned 45 degrees: its walls are staircases on the grid."""
    return {"footprint": [[cx + r, cy], [cx, cy + r], [cx - r, cy], [cx, cy - r]], "height": height}


CITIES = {
    "turned square": lambda: city("diamond", (16, 16, 6), [diamond(8, 8, 5, 4)]),
    "tall box": lambda: city("tall box", (20, 12, 20), [{"min": [3, 4, 0], "max": [15, 7, 16]}]),
    "L shape": lambda: city("L", (20, 20, 12), [{"footprint": [[3, 3], [15, 3], [15, 8], [8, 8], [8, 16], [3, 16]],
                                                  "height": 10}]),
    "two buildings": lambda: city("two", (30, 16, 10), [diamond(8, 8, 5, 6), {"min": [17, 4, 0], "max": [26, 9, 8]}]),
}


@pytest.fixture(scope="module")
def plans():
    out = {}
    for name, make in CITIES.items():
        c = make()
        for h in (4, 8):
            inp = PlanInput.build(c, EnvConfig(headings=h))
            out[name, h] = inp, {sw: plan_route(c, "2opt", inp=inp, sweep=sw) for sw in ("loops", "columns", "walls", "best")}
    return out


@pytest.mark.parametrize("headings", [4, 8])
@pytest.mark.parametrize("name", list(CITIES))
def test_columns_cover_every_cell_with_legal_steps(plans, name, headings):
    inp, by_sweep = plans[name, headings]
    for sweep in ("columns", "best"):
        plan = by_sweep[sweep]
        assert plan.coverage == 1.0 and not plan.unreachable, sweep  # numpy replay of the env's rule
        assert first_bad_step(inp.grid == EMPTY, plan.poses, headings) is None, sweep
        assert tuple(plan.poses[0]) == inp.start_pose


@pytest.mark.parametrize("headings", [4, 8])
@pytest.mark.parametrize("name", list(CITIES))
def test_best_is_never_longer_than_the_loops(plans, name, headings):
    inp, by_sweep = plans[name, headings]
    best, loops, columns, walls = (by_sweep[s].path_length_m for s in ("best", "loops", "columns", "walls"))
    assert best <= loops + 1e-9
    if inp.cells.n_buildings == 1:  # per building the shortest: on one building, the shortest of the three
        assert best == min(loops, columns, walls)


def test_columns_shorter_on_a_tall_turned_wall_at_4_headings():
    """A 16 m tall diamond at 4 headings: a column in a notch of the staircase sees its x and its y face, and
    climbs 2 R - 3 = 13 layers for 8 rows where the loops fly 2 moves per notch per row: columns are shorter,
    and best takes them."""
    c = city("tall diamond", (24, 24, 20), [diamond(12, 12, 8, 16)])
    inp = PlanInput.build(c, EnvConfig(headings=4))
    loops, columns, best = (plan_route(c, "2opt", inp=inp, sweep=s) for s in ("loops", "columns", "best"))
    assert columns.coverage == 1.0
    assert columns.path_length_m < loops.path_length_m
    assert best.path_length_m == columns.path_length_m


def test_columns_two_thirds_of_loops_on_a_tall_aligned_wall_at_8_headings():
    """A 12 x 3 m box, 16 m tall (8 rows), at 8 headings: a column sees 3 cells per row (ahead and both
    diagonals), so one every 3 m, 2 R - 3 = 13 moves up or down and 3 along: 30 m of perimeter take 10 columns
    of 16 m, 160 m, plus the flight in; the loops fly 8 loops of the ring."""
    c = city("tall box", (20, 12, 20), [{"min": [3, 4, 0], "max": [15, 7, 16]}])
    inp = PlanInput.build(c, EnvConfig(headings=8))
    loops, columns = (plan_route(c, "2opt", inp=inp, sweep=s) for s in ("loops", "columns"))
    assert columns.coverage == 1.0
    assert 160 <= columns.path_length_m <= 160 + 8  # the flight in from the corner is under 8 m
    assert columns.path_length_m < 0.7 * loops.path_length_m
    assert columns.turns < loops.turns


def test_columns_at_4_headings_lose_on_aligned_walls(plans):
    """Beside an aligned wall at 4 headings a column sees one cell per row: best keeps the loops or the walls."""
    _, by_sweep = plans["tall box", 4]
    assert by_sweep["columns"].path_length_m > by_sweep["loops"].path_length_m
    shorter = min(("loops", "walls"), key=lambda s: by_sweep[s].path_length_m)
    np.testing.assert_array_equal(by_sweep["best"].poses, by_sweep[shorter].poses)


@pytest.mark.parametrize("headings", [4, 8])
@pytest.mark.parametrize("name", ["turned square", "tall box", "L shape"])
def test_column_estimate_is_below_the_column_sweep(plans, name, headings):
    """`column_estimate_m` (what best uses to skip the columns) does not exceed the column sweep it stands for,
    and beside the aligned walls at 4 headings it exceeds the loops (so best does not fly the columns there)."""
    inp, by_sweep = plans[name, headings]
    slots = BuildingSlots(inp.table, inp.cells, None, 1, inp.grid)
    estimate = column_estimate_m(slots, 0, inp.start_pose)
    assert 0 < estimate <= by_sweep["columns"].path_length_m
    if name == "tall box" and headings == 4:
        assert estimate > by_sweep["loops"].path_length_m


def test_route_builder_branches_rewind_and_replay():
    """`mark` / `since` / `rewind` / `replay`: the choice of `best` puts back exactly the branch it keeps."""
    c = CITIES["turned square"]()
    inp = PlanInput.build(c, EnvConfig(headings=4))
    slots = BuildingSlots(inp.table, inp.cells, None, 1, inp.grid)
    rb = RouteBuilder(inp.grid == EMPTY, inp.start_pose, 4)
    rb.watch_building(slots.watch(0), int(inp.cells.count[0]))
    mark = rb.mark()
    sweep_building(rb, slots, 0)
    loops = rb.since(mark)
    loop_poses = list(rb.poses)
    rb.rewind(mark)
    assert rb.poses == [inp.start_pose] and rb.unseen == inp.cells.count[0] and not rb.seen.any()
    assert sweep_columns(rb, slots, 0) and rb.unseen == 0
    rb.replay(loops)
    assert rb.poses == loop_poses and rb.unseen == 0 and rb.seen.all()
    assert (rb.x, rb.y, rb.z, rb.yaw) == tuple(loop_poses[-1])


def test_columns_stop_over_budget():
    c = CITIES["tall box"]()
    inp = PlanInput.build(c, EnvConfig(headings=4))
    slots = BuildingSlots(inp.table, inp.cells, None, 1, inp.grid)
    rb = RouteBuilder(inp.grid == EMPTY, inp.start_pose, 4)
    rb.watch_building(slots.watch(0), int(inp.cells.count[0]))
    assert not sweep_columns(rb, slots, 0, budget_m=20.0) and rb.unseen > 0


def test_ring_order_walks_around_a_square_ring():
    ring = np.array([(x, 0) for x in range(5)] + [(4, y) for y in range(1, 5)] + [(x, 4) for x in range(3, -1, -1)]
                    + [(0, y) for y in range(3, 0, -1)])
    shuffled = ring[np.random.default_rng(0).permutation(len(ring))]
    walked = shuffled[ring_order(shuffled, (0, 0))]
    steps = np.abs(np.diff(walked, axis=0)).max(axis=1)
    assert tuple(walked[0]) == (0, 0) and (steps == 1).all()  # one step at a time, every column once
    assert len({tuple(p) for p in walked.tolist()}) == len(ring)


def test_unknown_sweep_refused():
    c = CITIES["turned square"]()
    with pytest.raises(ValueError, match="sweep must be one of"):
        PlanInput.build(c, sweep="spiral")


@pytest.mark.parametrize("headings", [4, 8])
def test_columns_replay_in_the_taichi_env_step_for_step(plans, headings):
    """The Taichi env inspects each cell at the very route row the numpy replay says, along a column route."""
    from taichi_city.env import InspectionEnv
    from taichi_city.routes import replay_route

    inp, by_sweep = plans["two buildings", headings]
    plan = by_sweep["columns"]
    env = InspectionEnv(inp.city, 1, EnvConfig(headings=headings), building_order=plan.order)
    replay = replay_route(env, plan.poses)
    np.testing.assert_array_equal(replay.inspected_step, plan.inspected_step)
    assert replay.coverage == 1.0 and env.episode_stats(0)["collisions"] == 0
    assert abs(replay.path_length_m - plan.path_length_m) < 1e-6


def test_plan_route_cli_sweep_best(tmp_path):
    """tools/plan_route.py --sweep best at 8 headings: the env replay inspects everything, summary.json names
    the sweep, and the route is shorter than --sweep loops."""
    path = tmp_path / "city.json"
    path.write_text(json.dumps(CITIES["tall box"]().to_json()))
    summaries = {}
    for sweep in ("loops", "best"):
        out = tmp_path / sweep
        run = subprocess.run([sys.executable, str(ROOT / "tools" / "plan_route.py"), "--city", str(path), "--out",
                              str(out), "--headings", "8", "--sweep", sweep, "--no-export"],
                             capture_output=True, text=True, timeout=300, cwd=ROOT)
        assert run.returncode == 0, run.stderr
        assert f"sweep ({sweep})" in run.stdout
        summaries[sweep] = json.loads((out / "summary.json").read_text())
    best = summaries["best"]
    assert best["sweep"] == "best" and best["env_replay"]["coverage"] == 1.0
    assert abs(best["env_replay"]["path_length_m"] - best["path_length_m"]) < 1e-6
    assert best["path_length_m"] < summaries["loops"]["path_length_m"]
