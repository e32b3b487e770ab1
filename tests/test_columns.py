"""Column sweep (`planners.columns`) and the per-building choice `sweep="best"`: full coverage by the numpy
rule and by the Taichi env, legal steps, never longer than the loops, and shorter where columns see more."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from taichi_city.city import EMPTY, city_from_dict
from taichi_city.config import EnvConfig
from taichi_city.planners import PlanInput, plan_route
from taichi_city.planners import sweep as sweep_module
from taichi_city.planners.columns import (_deadline_walk, column_cover, column_estimate_m, ring_order, sweep_columns,
                                          turned_cells)
from taichi_city.planners.lattice import first_bad_step
from taichi_city.planners.sweep import Branch, BuildingSlots, RouteBuilder, rings, sweep_building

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
            out[name, h] = inp, {sw: plan_route(c, "2opt", inp=inp, sweep=sw)
                                 for sw in ("loops", "columns", "walls", "zigzag", "best")}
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
    best, loops, columns, walls, zigzag = (by_sweep[s].path_length_m
                                           for s in ("best", "loops", "columns", "walls", "zigzag"))
    assert best <= loops + 1e-9
    if inp.cells.n_buildings == 1:  # per building the shortest: on one building, the shortest of them
        assert best == min(loops, columns, walls, zigzag)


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
    """Beside an aligned wall at 4 headings a column sees one cell per row: best keeps the loops, the walls or the
    zigzag."""
    _, by_sweep = plans["tall box", 4]
    assert by_sweep["columns"].path_length_m > by_sweep["loops"].path_length_m
    shorter = min(("loops", "walls", "zigzag"), key=lambda s: by_sweep[s].path_length_m)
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
    assert best["sweep_per_building"] == {"0": "columns"} and best["sweeps_flown"] == {"columns": 1}
    assert summaries["loops"]["sweeps_flown"] == {"loops": 1}


def turned_square(angle_deg: float, headings: int):
    sys.path.insert(0, str(ROOT / "tools"))
    from bench_walls import turned_square as square

    c = square(angle_deg)
    return c, PlanInput.build(c, EnvConfig(headings=headings))


@pytest.mark.parametrize("headings", [4, 8])
@pytest.mark.parametrize("name", ["turned square", "tall box", "L shape"])
def test_column_cover_sees_every_cell(plans, name, headings):
    """The cover's chosen columns, each flown through its span, see every cell that some candidate column sees."""
    inp, _ = plans[name, headings]
    slots = BuildingSlots(inp.table, inp.cells, None, 1, inp.grid)
    for reach in (1, 2):
        xy, pos, yaw, local, column, chosen = column_cover(slots, 0, inp.start_pose[:2], reach=reach)
        assert len(np.unique(chosen)) == len(chosen)
        assert set(local[np.isin(column, chosen)].tolist()) == set(local.tolist())


def test_cover_columns_fly_the_turned_square_as_short_as_the_aligned_one_at_4_headings():
    """The issue's 28 m square turned 45 degrees at 4 headings: a column in a notch of the staircase sees an x and
    a y face per row, and a cover of such columns (HiGHS) flies it within 2% of the aligned square's best sweep,
    where the loops fly the staircase 1.35 times as long and the greedy column walk over the slots 1.2 times."""
    aligned, a_inp = turned_square(0, 4)
    turned, t_inp = turned_square(45, 4)
    best_aligned = plan_route(aligned, "2opt", inp=a_inp, sweep="best").path_length_m
    loops, columns = (plan_route(turned, "2opt", inp=t_inp, sweep=s) for s in ("loops", "columns"))
    assert columns.coverage == 1.0 and first_bad_step(t_inp.grid == EMPTY, columns.poses, 4) is None
    assert columns.path_length_m <= 1.02 * best_aligned
    assert loops.path_length_m > 1.3 * best_aligned
    slots = BuildingSlots(t_inp.table, t_inp.cells, None, 1, t_inp.grid)
    rb = RouteBuilder(t_inp.grid == EMPTY, t_inp.start_pose, 4)
    rb.watch_building(slots.watch(0), int(t_inp.cells.count[0]))
    assert _deadline_walk(rb, slots, 0, None, math.inf) and rb.unseen == 0
    assert rb.since(Branch(1, [], t_inp.start_pose, None, 0, 0, [])).length_m(t_inp.start_pose) > 1.1 * columns.path_length_m


def trapezoid():
    """Three aligned walls and one at 35 degrees (36.6 m long), 16 m tall."""
    return city("trapezoid", (36, 27, 18), [{"footprint": [[2, 2], [32, 2], [32, 8], [2, 23]], "height": 16}])


def test_hybrid_flies_columns_on_the_turned_wall_only():
    c = trapezoid()
    inp = PlanInput.build(c, EnvConfig(headings=4))
    slots = BuildingSlots(inp.table, inp.cells, None, 1, inp.grid)
    turned = turned_cells(slots, 0)
    edge = inp.cells.edge[inp.cells.first[0]:inp.cells.first[0] + inp.cells.count[0]]
    assert turned.any() and (edge[turned] == edge[turned][0]).all()  # one wall: the slanted one
    loops, hybrid, best = (plan_route(c, "2opt", inp=inp, sweep=s) for s in ("loops", "hybrid", "best"))
    assert hybrid.coverage == 1.0 and first_bad_step(inp.grid == EMPTY, hybrid.poses, 4) is None
    assert hybrid.path_length_m < loops.path_length_m
    assert best.path_length_m <= hybrid.path_length_m


def courtyard():
    """A 20 x 20 m block around an 8 x 8 m courtyard, 10 m tall (5 rows)."""
    return city("courtyard", (26, 26, 12), [{"footprint": [[3, 3], [23, 3], [23, 23], [3, 23]],
                                             "holes": [[[9, 9], [17, 9], [17, 17], [9, 17]]], "height": 10}])


@pytest.mark.parametrize("headings", [4, 8])
def test_loops_fly_a_courtyard_once_not_once_per_row(headings, monkeypatch):
    """The courtyard is a ring of its own: the loops fly all its rows in one visit, so the drone crosses the
    roof twice, where flying each row around both rings crosses it twice per row."""
    c = courtyard()
    inp = PlanInput.build(c, EnvConfig(headings=headings))
    slots = BuildingSlots(inp.table, inp.cells, None, 1, inp.grid)
    pos, _, _ = slots.slots(0)
    ring = rings(inp.grid == EMPTY, pos)
    inside = (pos[:, 0] > 8) & (pos[:, 0] < 17) & (pos[:, 1] > 8) & (pos[:, 1] < 17)
    assert ring.max() == 1 and len(np.unique(ring[inside])) == 1 and not np.isin(ring[~inside], ring[inside]).any()
    by_ring = plan_route(c, "2opt", inp=inp, sweep="loops")
    monkeypatch.setattr(sweep_module, "rings", lambda free, pos: np.zeros(len(pos), dtype=np.int64))
    by_row = plan_route(c, "2opt", inp=inp, sweep="loops")
    assert by_ring.coverage == by_row.coverage == 1.0
    over_roof = lambda plan: int((plan.poses[:, 2] >= 10).sum())  # poses above the roof
    assert over_roof(by_ring) < over_roof(by_row) / 2
    assert by_ring.path_length_m < by_row.path_length_m - 2 * 4 * 2  # 4 more crossings of at least 2 m up


@pytest.mark.parametrize("headings", [4, 8])
def test_plan_names_the_sweep_of_each_building(plans, headings):
    """`Plan.sweeps`: every building with cells, its sweep; under best the kept one, whose own run is as long."""
    inp, by_sweep = plans["two buildings", headings]
    assert by_sweep["walls"].sweeps == {0: "walls", 1: "walls"}
    best = by_sweep["best"].sweeps
    assert set(best) == {0, 1} and set(best.values()) <= {"loops", "columns", "walls", "hybrid", "zigzag"}
    if len(set(best.values())) == 1:  # one sweep for both: the same route as flying that sweep throughout
        np.testing.assert_array_equal(by_sweep["best"].poses, plan_route(CITIES["two buildings"](), "2opt", inp=inp,
                                                                         sweep=best[0]).poses)


def test_best_with_a_turn_cost_trades_metres_for_turns():
    """`PlanInput.turn_cost_m`: best counts each 90 degrees of turning as metres when it compares sweeps, so a
    high cost gives a route with no more turns (and no shorter path) than the path-length choice; a negative or
    NaN cost is refused."""
    c = CITIES["L shape"]()
    by_metres = plan_route(c, "2opt", inp=PlanInput.build(c, EnvConfig(headings=4), sweep="best"))
    by_turns = plan_route(c, "2opt", inp=PlanInput.build(c, EnvConfig(headings=4), sweep="best", turn_cost_m=50.0))
    assert by_turns.coverage == 1.0
    assert by_turns.turns < by_metres.turns and by_turns.path_length_m >= by_metres.path_length_m
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="turn cost"):
            PlanInput.build(c, sweep="best", turn_cost_m=bad)
