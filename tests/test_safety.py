"""Flight safety on the real geometry: clearances against hand-computed distances, the planners'
inflation and standoff, the checks' messages and the check_route CLI."""

import math
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from taichi_city.city import EMPTY, city_from_dict
from taichi_city.planners import PlanInput, plan_route
from taichi_city.routes import write_route_csv
from taichi_city.safety import LimitError, Obstacles, SafetyLimits, check_path, check_route

ROOT = Path(__file__).resolve().parents[1]


def city(buildings, size=(40, 30, 12), **extra):
    return city_from_dict({"name": "safety", "size": list(size), "cell": [1, 2], "start": [0.5, 0.5, 0.5],
                           "buildings": buildings, **extra})


BOX = {"min": [10, 10, 0], "max": [20, 15, 6]}
COURTYARD = {"footprint": [[5.3, 5.3], [25.7, 5.3], [25.7, 22.2], [5.3, 22.2]],
             "holes": [[[11.4, 10.5], [19.6, 10.5], [19.6, 16.5], [11.4, 16.5]]], "height": 9, "bottom": 2}


def test_clearance_matches_hand_geometry():
    obs = Obstacles(city([BOX]))
    a = np.array([[10.0, 9.7, 1.0],  # along the south wall, 0.3 m from it
                  [15.0, 12.0, 8.0],  # across the roof, 2 m above it
                  [21.5, 12.0, 0.5],  # vertical, 1.5 m east of the east wall
                  [23.0, 16.0, 3.0]])  # diagonal past the north-east corner (20, 15), foot (22, 17)
    b = np.array([[20.0, 9.7, 1.0], [15.0, 14.0, 8.0], [21.5, 12.0, 9.0], [17.0, 22.0, 3.0]])
    d, near = obs.clearance(a, b)
    corner = abs(20 + 15 - 39) / math.sqrt(2)  # distance from the corner to the line x + y = 39
    assert d == pytest.approx([0.3, 2.0, 1.5, corner])
    assert near.tolist() == [0, 0, 0, 0]
    far, none = obs.clearance(np.array([[35.0, 25.0, 1.0]]), np.array([[36.0, 25.0, 1.0]]), within_m=5)
    assert far[0] == np.inf and none[0] == -1


def test_clearance_of_a_footprint_with_a_hole_and_a_bottom():
    obs = Obstacles(city([COURTYARD], size=(32, 28, 14)))
    inside = obs.clearance(np.array([[12.4, 13.0, 4.0]]), np.array([[18.6, 13.0, 4.0]]))[0][0]
    assert inside == pytest.approx(min(12.4 - 11.4, 19.6 - 18.6, 16.5 - 13.0, 13.0 - 10.5))
    under = obs.clearance(np.array([[15.0, 8.0, 0.5]]), np.array([[15.0, 9.0, 0.5]]))[0][0]
    assert under == pytest.approx(1.5)  # below the part that starts at 2 m


def test_free_voxels_keep_the_radius():
    c = city([BOX])
    free = Obstacles(c).free_voxels(c.size, 1.2)
    centres = np.argwhere(free) + 0.5
    d = np.hypot(np.maximum.reduce([10 - centres[:, 0], centres[:, 0] - 20, np.zeros(len(centres))]),
                 np.maximum.reduce([10 - centres[:, 1], centres[:, 1] - 15, np.zeros(len(centres))]))
    d = np.hypot(d, np.maximum(centres[:, 2] - 6, 0))
    assert d.min() >= 1.2
    blocked = np.argwhere(~free) + 0.5
    assert len(blocked) > (20 - 10) * (15 - 10) * 6  # more than the building itself
    assert free[9, 12, 3] == False and free[8, 12, 3] == True  # 0.5 m and 1.5 m west of the wall  # noqa: E712
    assert free[15, 12, 7] == True and free[15, 12, 6] == False  # 1.5 m and 0.5 m above the roof  # noqa: E712


def test_check_path_names_each_problem():
    c = city([BOX])
    limits = SafetyLimits(drone_radius_m=0.5, position_error_m=0.5, min_altitude_m=2.0, max_altitude_m=9.0)
    pts = np.array([[2.5, 2.5, 0.5], [2.5, 2.5, 3.5], [12.5, 9.5, 3.5], [12.5, 9.5, 10.5], [45.0, 9.5, 10.5],
                    [35.5, 25.5, 1.5]])
    labels = [f"leg {k}" for k in range(len(pts) - 1)]
    exempt = np.array([True, False, False, False, False])
    r = check_path(c, pts, labels, limits, 0.5, exempt)
    assert not r.ok
    text = "\n".join(r.problems)
    assert "leg 1" in text and "closer than the safety radius 1.00 m" in text
    assert "leg 3" in text and "leaves the field" in text
    assert "leg 2" in text and "above the maximum altitude 9 m" in text
    assert "leg 4" in text and "below the minimum altitude 2 m" in text
    assert "leg 0" not in text  # the take-off climb is exempt from the minimum altitude
    assert r.length_m == pytest.approx(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
    assert r.flight_time_s == pytest.approx(r.length_m / limits.speed_m_s)


@pytest.mark.parametrize("kw, option", [({"drone_radius_m": -1}, "--drone-radius"), ({"speed_m_s": 20}, "--speed"),
                                         ({"min_altitude_m": 5, "max_altitude_m": 4}, "--max-altitude"),
                                         ({"yaw_rate_deg_s": float("nan")}, "--yaw-rate")])
def test_limits_are_checked(kw, option):
    with pytest.raises(LimitError, match=option):
        SafetyLimits(**kw)


def test_altitude_limits_count_from_the_ground_under_take_off():
    """A route flown at voxel centre z = 1.5 m from take-off ground z = 0 is 1.5 m up: it passes a 1.5 m
    minimum altitude and fails a 1.6 m one, naming the altitude."""
    c = city([BOX])
    poses = np.array([(0, 0, 0, 0), (0, 0, 1, 0)] + [(i, 0, 1, 0) for i in range(1, 6)])
    assert check_route(c, poses, SafetyLimits(min_altitude_m=1.5)).ok
    low = check_route(c, poses, SafetyLimits(min_altitude_m=1.6))
    assert not low.ok and "flies at 1.50 m above take-off" in low.problems[0]
    high = check_route(c, poses, SafetyLimits(min_altitude_m=0, max_altitude_m=1.4))
    assert "climbs to 1.50 m above take-off" in high.problems[0]


def district():
    return city([BOX, {"footprint": [[26.3, 6.2], [33.6, 6.2], [33.6, 21.7], [26.3, 21.7]], "height": 9}],
                size=(42, 30, 14))


def test_paper_route_fails_and_pilot_route_passes():
    c = district()
    limits = SafetyLimits()  # 1 m safety radius, 1 m minimum altitude
    paper = check_route(c, plan_route(c, "2opt").poses, limits)
    assert not paper.ok and paper.min_clearance_m < 1.0
    assert any("closer than the safety radius" in p for p in paper.problems)
    inp = PlanInput.build(c, safety_radius_m=1.0, min_altitude_m=1.0)
    pilot = plan_route(c, "2opt", inp=inp)
    report = check_route(c, pilot.poses, limits)
    assert report.ok, report.problems[:3]
    assert report.min_clearance_m >= 1.0 and pilot.coverage == 1.0


def test_standoff_sweeps_from_that_far():
    from taichi_city.config import EnvConfig
    from taichi_city.mission import photo_rows

    c = city([BOX], size=(40, 30, 12))
    cfg = EnvConfig(inspect_distance=3.5)
    inp = PlanInput.build(c, cfg, standoff_m=3.0)
    assert inp.sweep_standoff == 4  # 3.5 m from the wall: the first lattice distance of at least 3 m
    plan = plan_route(c, "2opt", inp=inp)
    assert plan.coverage == 1.0
    rows = np.flatnonzero(photo_rows(c, plan.poses, cfg))
    p = plan.poses[rows, :3] + 0.5
    d, _ = Obstacles(c).clearance(p, p)
    assert np.mean(d >= 3.0) > 0.9, np.sort(d)[:10]
    with pytest.raises(ValueError, match="inspect distance"):
        PlanInput.build(c, EnvConfig(), standoff_m=5.0)


def test_inflated_plan_never_enters_the_radius():
    c = district()
    inp = PlanInput.build(c, safety_radius_m=1.5)
    poses = plan_route(c, "nn", inp=inp).poses
    assert (c.grid[poses[:, 0], poses[:, 1], poses[:, 2]] == EMPTY).all()
    assert check_route(c, poses, SafetyLimits(drone_radius_m=1.5, position_error_m=0, min_altitude_m=0)).ok


def tool(*args):
    return subprocess.run([sys.executable, str(ROOT / "tools" / "check_route.py"), *map(str, args)],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)


def test_check_route_cli(tmp_path):
    import json

    c = district()
    path = tmp_path / "city.json"
    path.write_text(json.dumps(c.to_json()))
    write_route_csv(tmp_path / "paper.csv", plan_route(c, "2opt").poses, city=c)
    write_route_csv(tmp_path / "pilot.csv", plan_route(c, "2opt", inp=PlanInput.build(
        c, safety_radius_m=1.0, min_altitude_m=1.0)).poses, city=c)
    bad = tool("--city", path, "--route", tmp_path / "paper.csv")
    assert bad.returncode == 1 and "Traceback" not in bad.stderr
    assert "route step" in bad.stdout and "UNSAFE" in bad.stdout.splitlines()[-1]
    good = tool("--city", path, "--route", tmp_path / "pilot.csv")
    assert good.returncode == 0, good.stdout + good.stderr
    assert "safe:" in good.stdout and "flight time" in good.stdout
    limits = tool("--city", path, "--route", tmp_path / "pilot.csv", "--speed", "30")
    assert limits.returncode == 2 and "--speed 30 m/s is above --max-speed" in limits.stderr.strip().splitlines()[-1]


TOWER = [[10.5, 10.5], [20.5, 10.5], [20.5, 20.5], [10.5, 20.5]]


def test_a_clipped_building_has_no_top():
    """A footprint cut at the ceiling (`"clipped": true`) stands to the field's top, and a leg over it, even
    above the field, fails the check in a line that names it; over an unclipped roof the same leg only
    leaves the field."""
    clipped = city([{"footprint": TOWER, "height": 12, "clipped": True}])
    assert (clipped.grid[15, 15, :] == 0).all() and clipped.to_json()["buildings"][0]["clipped"] is True
    plain = city([{"footprint": TOWER, "height": 11}])
    assert "clipped" not in plain.to_json()["buildings"][0]  # files without the key load and save unchanged
    limits = SafetyLimits(max_altitude_m=150)
    over = np.array([[2.5, 15.5, 30.0], [35.5, 15.5, 30.0]])  # a transit 18 m above the field's ceiling
    r = check_path(clipped, over, ["transit"], limits, 0.0)
    tower = [p for p in r.problems if "building 0" in p]
    assert len(tower) == 1 and "passes 0.00 m from building 0 (clipped at the field's ceiling 12 m" in tower[0]
    assert Obstacles(clipped).top[0] == math.inf
    r = check_path(plain, over, ["transit"], limits, 0.0)
    assert len(r.problems) == 1 and "leaves the field" in r.problems[0]


@pytest.mark.parametrize("building, message", [
    ({"height": 11, "clipped": True}, "a clipped building stands to the ceiling: its height must be the field's, 12"),
    ({"height": 12, "clipped": "yes"}, "clipped: must be true or false"),
    ({"height": 12}, "12 m is closer than 1 m to the ceiling 12"),
    ({"height": 14}, "14 m is above the ceiling 12"),
    ({"height": 9, "cut_height": 8}, "cut_height: is only for a clipped building"),
    ({"height": 12, "clipped": True, "cut_height": 13}, "cut_height: must be a whole number of metres from above"),
    ({"height": 12, "clipped": True, "cut_height": 7.5}, "cut_height: must be a whole number of metres"),
])
def test_clipped_buildings_are_validated(building, message):
    from taichi_city.city import CityError

    with pytest.raises(CityError, match=re.escape(message)):
        city([{"footprint": TOWER, **building}])


def test_transits_clear_the_roofs_but_not_a_clipped_building():
    from taichi_city.mission import TRANSIT_MARGIN_M, transit_height

    c = city([{"footprint": TOWER, "height": 12, "clipped": True}, {"min": [25, 5, 0], "max": [30, 10, 6]}])
    limits = SafetyLimits()
    z = transit_height(c, limits, 0.0)  # over the 6 m roof; the clipped tower has no roof to clear
    assert 6 + limits.safety_radius_m + TRANSIT_MARGIN_M <= z < 12
    leg = np.array([[2.5, 15.5, z], [35.5, 15.5, z]])
    r = check_path(c, leg, ["transit"], limits, 0.0)
    assert len(r.problems) == 1 and "building 0 (clipped" in r.problems[0]


# ------------------------------------------------------------------------------------------ 8 headings

FLATIRON = {"footprint": [[21, 11.2], [23.144, 19.2], [18.856, 19.2]], "height": 6}
"""A wedge with a 30 degree corner at (21, 11.2) pointing south: it reaches 0.14 m from the diagonal move
(20, 10) -> (21, 11) (centres (20.5, 10.5) -> (21.5, 11.5), midpoint (21, 11)), 0.41 m from its nearer end
and covers neither end nor the side voxels (21, 10) and (20, 11)."""


def test_a_diagonal_move_past_a_corner_is_checked_on_its_segment():
    from taichi_city.routes import poses_to_actions

    c = city([FLATIRON], start=[20.5, 10.5, 0.5])
    poses = np.array([(20, 10, 0, 0), (20, 10, 0, 1), (21, 11, 0, 1)])  # turn to 45 degrees, forward (1, 1)
    poses_to_actions(c, poses, headings=8)  # the env flies it: both ends and both side voxels are free
    limits = SafetyLimits(drone_radius_m=0.3, position_error_m=0.0, min_altitude_m=0.0)
    obs = Obstacles(c)
    ends, _ = obs.clearance(poses[1:, :3] + 0.5, poses[1:, :3] + 0.5)
    assert ends.min() == pytest.approx(0.405, abs=1e-3) and ends.min() > limits.safety_radius_m  # points: fine
    free = obs.free_voxels(c.size, 0.3)
    assert free[20, 10, 0] and free[21, 11, 0]  # the planners' inflation keeps both ends
    report = check_route(c, poses, limits, headings=8)
    assert not report.ok and len(report.problems) == 1
    assert report.problems[0].startswith("route steps 1-2 (CSV lines 3-4): (20.5, 10.5, 0.5) -> (21.5, 11.5, 0.5) "
                                         "passes 0.14 m from building 0, closer than the safety radius 0.30 m")
    assert report.min_clearance_m == pytest.approx(0.2 / math.sqrt(2), abs=1e-3)
    diagonal = obs.free_diagonals(c.size, 0.3)  # (1, 1) is DIAGONALS[0]
    assert not diagonal[20, 10, 0, 0] and diagonal[20, 10, 0, 1] and diagonal[20, 10, 7, 0]  # above the roof
    assert not diagonal[-1, :, :, 0].any() and not diagonal[:, -1, :, 0].any()  # no neighbour beyond the edge
    assert check_route(c, poses, replace(limits, drone_radius_m=0.1), headings=8).ok


def test_free_diagonals_match_the_segment_clearance():
    c = city([FLATIRON, {"min": [28, 5, 0], "max": [34, 12, 6]}])
    obs = Obstacles(c)
    from taichi_city.safety import DIAGONALS

    diagonal = obs.free_diagonals(c.size, 1.0)
    rng = np.random.default_rng(0)
    for i, j, k, d in zip(rng.integers(0, 39, 400), rng.integers(0, 29, 400), rng.integers(0, 12, 400),
                          rng.integers(0, 4, 400)):
        a = np.array([i + 0.5, j + 0.5, k + 0.5])
        b = a + [*DIAGONALS[d], 0]
        if not (0 <= b[0] < 40 and 0 <= b[1] < 30):
            assert not diagonal[i, j, k, d]
            continue
        clear = obs.clearance(a[None], b[None])[0][0]
        assert diagonal[i, j, k, d] == (clear >= 1.0), (i, j, k, d, clear)


def test_diagonal_runs_are_one_segment_and_45_degree_turns_take_their_time():
    from taichi_city.safety import route_segments

    c = city([BOX])
    poses = np.array([(2, 2, 1, 0), (2, 2, 1, 1)] + [(2 + n, 2 + n, 1, 1) for n in range(1, 5)]
                     + [(6, 6, 1, 2), (6, 7, 1, 2), (6, 8, 1, 2)])
    points, labels, turns = route_segments(poses, headings=8)
    assert points.tolist() == [[2.5, 2.5, 1.5], [6.5, 6.5, 1.5], [6.5, 8.5, 1.5]] and turns == 2
    assert labels == ["route steps 1-5 (CSV lines 3-7)", "route steps 6-8 (CSV lines 8-10)"]
    limits = SafetyLimits(min_altitude_m=0.0)
    report = check_route(c, poses, limits, headings=8)
    assert report.ok and report.length_m == pytest.approx(4 * math.sqrt(2) + 2)
    assert report.flight_time_s == pytest.approx(report.length_m / limits.speed_m_s + 2 * 45 / limits.yaw_rate_deg_s)
