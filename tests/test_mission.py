"""Mission files: geo-referencing, legs and photo points, the four formats read back by independent readers
(json for .plan, pymavlink for WPL, fastkml for KML, csv for Litchi), re-expanded on the lattice to the
route's inspected cells (the Taichi env's replay), file splitting, the export and plan_route CLIs, and the
two judged cities."""

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from taichi_city.city import city_from_dict, load_city
from taichi_city.config import EnvConfig
from taichi_city.geo import LocalFrame
from taichi_city.mission import (CONDITION_YAW, DO_CHANGE_SPEED, DO_SET_CAM_TRIGG_DIST, FORMATS, IMAGE_START_CAPTURE, NAV_RETURN_TO_LAUNCH,
                                 NAV_DELAY, NAV_TAKEOFF, NAV_WAYPOINT, PARALLEL_TOL_DEG, SUFFIX, build_mission,
                                 city_frame, check_mission, expand_items, export_route_mission, line_cells,
                                 on_lattice, wall_angle, write_mission)
from taichi_city.planners import PlanInput, plan_route
from taichi_city.routes import write_route_csv
from taichi_city.safety import Obstacles, SafetyError, SafetyLimits

ROOT = Path(__file__).resolve().parents[1]


def turned_square(cx, cy, side, deg):
    a = math.radians(deg)
    return [[round(cx + x * math.cos(a) - y * math.sin(a), 2), round(cy + x * math.sin(a) + y * math.cos(a), 2)]
            for x, y in ((-side / 2, -side / 2), (side / 2, -side / 2), (side / 2, side / 2), (-side / 2, side / 2))]


TOWN = {"name": "mission_town", "size": [56, 44, 14], "cell": [1, 2], "start": [1.5, 1.5, 0.5],
        "origin_lonlat": [8.5417, 47.3769],
        "buildings": [{"min": [6, 6, 0], "max": [16, 14, 6]},
                      {"footprint": turned_square(36, 24, 11, 30), "height": 8},
                      {"footprint": [[8.4, 24.3], [20.6, 24.3], [20.6, 36.7], [15.2, 36.7], [15.2, 30.1], [8.4, 30.1]],
                       "height": 5}]}
"""A box, a tower turned 30 degrees and an L with a concave corner, geo-referenced in Zurich."""


@pytest.fixture(scope="module")
def town():
    c = city_from_dict(TOWN)
    plan = plan_route(c, "2opt", inp=PlanInput.build(c, safety_radius_m=1.0, min_altitude_m=1.0))
    return c, plan.poses


# ------------------------------------------------------------------------------------------ readers


def read_plan(path, frame, z0):
    plan = json.loads(Path(path).read_text())
    items = []
    for it in plan["mission"]["items"]:
        p = it["params"]
        xyz = None
        if it["command"] in (NAV_WAYPOINT, NAV_TAKEOFF):
            x, y = frame.to_local(p[5], p[4])
            xyz = (float(x), float(y), p[6] + z0)
        items.append((it["command"], xyz, tuple(p[:4])))
    return plan, items


def read_wpl(path, frame, z0):
    from pymavlink import mavwp

    loader = mavwp.MAVWPLoader()
    loader.load(str(path))
    items = []
    for k in range(1, loader.count()):  # item 0 is home
        w = loader.wp(k)
        xyz = None
        if w.command in (NAV_WAYPOINT, NAV_TAKEOFF):
            assert w.frame == 3
            x, y = frame.to_local(w.y, w.x)
            xyz = (float(x), float(y), w.z + z0)
        items.append((w.command, xyz, (w.param1, w.param2, w.param3, w.param4)))
    return loader, items


def read_kml(path, frame, z0):
    from fastkml import kml
    from fastkml.enums import AltitudeMode

    doc = list(kml.KML.parse(str(path)).features)[0]
    feats = {f.name: f for f in doc.features}
    line = next(f for f in doc.features if type(f).__name__ == "Placemark")
    assert line.kml_geometry.altitude_mode == AltitudeMode.relative_to_ground
    photos = list(feats["photo points"].features)
    items = []
    for pm in feats["mission items"].features:
        data = {d.name: d.value for d in pm.extended_data.elements}
        command, heading = int(data["command"]), float(data["heading_deg"])
        lon, lat, alt = pm.geometry.coords[0]
        x, y = frame.to_local(lon, lat)
        if command in (NAV_WAYPOINT, NAV_TAKEOFF):
            items.append((command, (float(x), float(y), alt + z0), (0, 0, 0, heading)))
        elif command == CONDITION_YAW:
            items.append((command, None, (heading, 0, int(data["direction"]), 0)))
        else:
            items.append((command, None, (0, 0, 0, 0)))
    return line.geometry.coords, photos, items


def read_litchi(path, frame, z0):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    items = []
    for r in rows:
        x, y = frame.to_local(float(r["longitude"]), float(r["latitude"]))
        xyz = (float(x), float(y), float(r["altitude(m)"]) + z0)
        items.append((NAV_WAYPOINT, xyz, (0, 0, 0, float(r["heading(deg)"]))))
        for n in range(1, 16):
            if int(r[f"actiontype{n}"]) == 4:  # rotate aircraft: the short way, one 90 degree step at a time
                items.append((CONDITION_YAW, None, (float(r[f"actionparam{n}"]), 0, 0, 0)))
    items.append((NAV_RETURN_TO_LAUNCH, None, (0, 0, 0, 0)))  # Litchi's finish action: fly home, land
    return rows, items


READERS = {"plan": read_plan, "wpl": read_wpl, "kml": read_kml, "litchi": read_litchi}


def read_back(fmt, paths, frame, z0):
    """All files of a mission read back in order by the format's own reader, as (command, xyz, params)."""
    items = []
    for p in paths:
        items += READERS[fmt](p, frame, z0)[-1]
    return items


_ENVS = {}


def inspected(city, poses):
    """The Taichi env's replay: every cell in view counts (what a camera records). One env per city."""
    from taichi_city.env import InspectionEnv
    from taichi_city.routes import replay_route

    if city.name not in _ENVS:
        _ENVS[city.name] = InspectionEnv(city, 1, EnvConfig(one_building=False))
    return set(np.flatnonzero(replay_route(_ENVS[city.name], poses).inspected).tolist())


# ------------------------------------------------------------------------------------------ tests


@pytest.mark.parametrize("lonlat, rotation", [((8.5417, 47.3769), 0.0), ((139.7001, 35.6800), 17.0),
                                              ((-70.6, -33.45), -40.0), ((24.94, 60.17), 90.0)])
def test_round_trip_within_a_centimetre_over_2_km(lonlat, rotation):
    frame = LocalFrame(lonlat, rotation)
    xy = np.random.default_rng(0).uniform(0, 2000, size=(2000, 2))
    lon, lat = frame.to_lonlat(xy[:, 0], xy[:, 1])
    x, y = frame.to_local(lon, lat)
    assert np.hypot(x - xy[:, 0], y - xy[:, 1]).max() < 0.01
    assert frame.compass_heading_deg([0, 90, 180, 270]).tolist() == pytest.approx(
        [(90 - rotation) % 360, (-rotation) % 360, (270 - rotation) % 360, (180 - rotation) % 360])


@pytest.mark.parametrize("lonlat", [(8.5417, 47.3769), (-70.6, -33.45)])
def test_turned_frame_against_geodesics(lonlat):
    """A round trip cannot see a wrong rotation sign or swapped axes: +100 m along the field's x axis turned
    30 degrees counter-clockwise from east is 100 m away on the ellipsoid at azimuth 90 - 30 = 60 degrees,
    and +100 m along its y axis at azimuth 330 (pyproj.Geod, independent of the projection)."""
    from pyproj import Geod

    frame = LocalFrame(lonlat, 30.0)
    geod = Geod(ellps="WGS84")
    for xy, azimuth in (((100.0, 0.0), 60.0), ((0.0, 100.0), 330.0)):
        lon, lat = frame.to_lonlat(*xy)
        az, _, dist = geod.inv(lonlat[0], lonlat[1], float(lon), float(lat))
        assert dist == pytest.approx(100.0, abs=0.01) and az % 360 == pytest.approx(azimuth, abs=0.01)
    assert float(frame.compass_heading_deg(0.0)) == pytest.approx(60.0)


def test_straight_moves_merge_into_legs():
    c = city_from_dict({"name": "open", "size": [30, 30, 10], "cell": [1, 2], "start": [0.5, 0.5, 0.5],
                        "origin_lonlat": [0, 0], "buildings": [{"min": [20, 20, 0], "max": [24, 24, 4]}]})
    poses = [(0, 0, 0, 0)] + [(0, 0, k, 0) for k in range(1, 3)] + [(i, 0, 2, 0) for i in range(1, 11)]
    poses += [(10, 0, 2, 1)] + [(10, j, 2, 1) for j in range(1, 6)]
    m = build_mission(c, np.array(poses), city_frame(c), facing_legs=False)
    items = m.files[0].items
    nav = [it for it in items if it.command in (NAV_TAKEOFF, NAV_WAYPOINT)]
    # take-off (the climb), a leg, a leg (the turn between them held by a NAV_DELAY), the climb to the transit
    # altitude and the return
    assert [it.command for it in nav] == [NAV_TAKEOFF] + [NAV_WAYPOINT] * 4
    assert nav[0].xyz == (0.5, 0.5, 2.5) and nav[1].xyz == (10.5, 0.5, 2.5) and nav[2].xyz == (10.5, 5.5, 2.5)
    assert sum(it.command == NAV_DELAY for it in items) == 1
    yaw = [it for it in items if it.command == CONDITION_YAW]
    assert len(yaw) == 1 and yaw[0].params[0] == pytest.approx(0.0) and yaw[0].params[2] == -1  # a left turn
    assert items[-1].command == NAV_RETURN_TO_LAUNCH
    expanded = expand_items([(i.command, i.xyz, i.params) for i in items], m.frame, c.start_pose)
    assert np.array_equal(expanded[:len(poses)], np.array(poses))


OPEN = {"name": "open", "size": [30, 30, 10], "cell": [1, 2], "start": [0.5, 0.5, 0.5], "origin_lonlat": [0, 0],
        "buildings": [{"min": [20, 20, 0], "max": [24, 24, 4]}]}


@pytest.mark.parametrize("fmt", FORMATS)
def test_altitudes_are_above_the_ground_under_take_off(tmp_path, fmt):
    """The drone zeroes its altitude on the ground where it arms (z = 0 under the first pose), so a leg at
    voxel centre z = 1.5 m is written as 1.5 m, in every format."""
    c = city_from_dict(OPEN)
    poses = np.array([(0, 0, 0, 0), (0, 0, 1, 0)] + [(i, 0, 1, 0) for i in range(1, 8)])
    done = export_route_mission(c, poses, tmp_path / f"low{SUFFIX[fmt]}", fmt, city_frame(c),
                                SafetyLimits(min_altitude_m=1.5))
    assert done.mission.ground_z == 0.0 and done.mission.altitude(1.5) == 1.5
    items = read_back(fmt, done.paths, city_frame(c), 0.0)  # altitudes as written, plus 0
    legs = [it for it in items if it[0] in (NAV_TAKEOFF, NAV_WAYPOINT) and abs(it[1][0] - 7.5) < 0.01]
    assert legs and all(it[1][2] == pytest.approx(1.5, abs=1e-3) for it in legs if it[1][2] < 5)


def test_no_waypoint_repeats_the_position_before_it(tmp_path):
    """A file whose part starts or ends in the take-off column or at the transit altitude (7.5 m here) used to fly
    legs of no length: the take-off, the transit and the arrival at one point (the same place up to four times in
    a row), or the last waypoint and the return above it. Each position is now written once, at every file size,
    and the files still fly the route's cells safely."""
    c = city_from_dict(OPEN)
    poses = [(0, 0, z, 0) for z in range(0, 8)]  # the take-off column up to the transit altitude
    for _ in range(4):  # back and forth at the transit altitude, through the take-off column
        poses += [(x, 0, 7, 0) for x in range(1, 4)] + [(3, 0, 7, 1), (3, 0, 7, 2)]
        poses += [(x, 0, 7, 2) for x in range(2, -1, -1)] + [(0, 0, 7, 3), (0, 0, 7, 0)]
    poses += [(0, 0, z, 0) for z in range(6, 0, -1)] + [(x, 0, 1, 0) for x in range(1, 4)]
    poses = np.array(poses)
    limits = SafetyLimits(min_altitude_m=1.0)
    for cap in range(8, 13):
        m = build_mission(c, poses, city_frame(c), limits, max_waypoints=cap, facing_legs=False)
        assert m.transit_z == 7.5 and len(m.files) > 1
        for f in m.files:
            where = [it.xyz for it in f.items if it.command in (NAV_TAKEOFF, NAV_WAYPOINT)]
            repeats = [a for a, b in zip(where, where[1:]) if np.allclose(a, b)]
            assert not repeats, (cap, repeats)
        for r in check_mission(c, m):
            assert r.ok, r.problems[:2]
        items = [(it.command, it.xyz, it.params) for f in m.files for it in f.items]
        assert inspected(c, expand_items(items, m.frame, c.start_pose)) == inspected(c, poses)


def test_exports_say_what_keeps_the_headings(tmp_path, files):
    """The legs along the walls are flown sideways, facing them; with the autopilots' default yaw modes the drone
    turns its nose (and camera) to the next waypoint. Each flyable format's export says what to set (ArduPilot's
    WP_YAW_BEHAVIOR, PX4's MIS_YAWMODE, Litchi's heading mode), and plan_route prints the export's notes (it
    dropped them)."""
    c = city_from_dict(OPEN)
    poses = np.array([(0, 0, 0, 0), (0, 0, 1, 0)] + [(i, 0, 1, 0) for i in range(1, 8)] + [(7, y, 1, 0) for y in (1, 2)])
    wanted = {("plan", "ardupilot"): "WP_YAW_BEHAVIOR to 0", ("wpl", "ardupilot"): "WP_YAW_BEHAVIOR to 0",
              ("plan", "px4"): "MIS_YAWMODE to 0", ("litchi", "ardupilot"): "heading mode to Custom",
              ("kml", "ardupilot"): None}
    for (fmt, firmware), text in wanted.items():
        done = export_route_mission(c, poses, tmp_path / f"h_{firmware}{SUFFIX[fmt]}", fmt, city_frame(c),
                                    SafetyLimits(min_altitude_m=1.0, drone_radius_m=0.4, position_error_m=0),
                                    firmware=firmware)
        said = [n for n in done.notes if "sideways" in n]
        assert (said and text in said[0]) if text else not said, (fmt, firmware, done.notes)
    run = tool("plan_route.py", "--city", files / "town.json", "--out", tmp_path / "p", "--mission", "wpl",
               "--no-export", "--no-env-replay")
    assert run.returncode == 0 and "plan_route: mission: before flying, set the ArduPilot parameter WP_YAW_BEHAVIOR" \
        in run.stderr, run.stderr


def test_mission_out_as_a_folder_or_without_a_suffix(tmp_path):
    """An existing folder as the output gets `mission.<suffix>` files inside it (they used to be written beside it
    as FOLDER_01, FOLDER_02, ... without a suffix, which no ground station opens), a name without a suffix gets the
    format's, and a folder that cannot be made is one message naming it."""
    c = city_from_dict(OPEN)
    poses = [(0, 0, 0, 0), (0, 0, 1, 0)]
    for _ in range(3):  # back and forth, turning at each end: a stop each
        poses += [(x, 0, 1, 0) for x in range(1, 4)] + [(3, 0, 1, 1), (3, 0, 1, 2)]
        poses += [(x, 0, 1, 2) for x in range(2, -1, -1)] + [(0, 0, 1, 3), (0, 0, 1, 0)]
    m = build_mission(c, np.array(poses), city_frame(c), SafetyLimits(min_altitude_m=1.0), max_waypoints=8,
                      facing_legs=False)
    assert len(m.files) > 1
    (tmp_path / "runs").mkdir()
    paths = write_mission(m, "plan", tmp_path / "runs")
    assert [p.name for p in paths] == [f"mission_{k + 1:02d}.plan" for k in range(len(m.files))]
    assert all(p.parent == tmp_path / "runs" and p.is_file() for p in paths)
    assert not list(tmp_path.glob("runs_*"))
    assert write_mission(m, "wpl", tmp_path / "named")[0].name == "named_01.waypoints"
    assert write_mission(m, "kml", tmp_path / "x.kml")[0].name == "x_01.kml"
    (tmp_path / "file").write_text("")
    with pytest.raises(OSError, match="cannot create its folder"):
        write_mission(m, "plan", tmp_path / "file" / "m.plan")


def test_turns_on_the_spot_hold_at_the_waypoint(tmp_path):
    """ArduPilot runs the commands after waypoint A during the next navigation command: a turn (and its photo)
    at A is followed by a NAV_DELAY (relative, params 2-4 = -1) of at least the turn at the yaw rate plus the
    photo stops, so the photo is taken at A facing the wall before the leg to B, with no extra waypoint; the
    WPL file keeps the order for pymavlink, the delay in the mission frame (2) without a position."""
    c = city_from_dict(OPEN)
    poses = [(0, 0, 0, 0), (0, 0, 1, 0)] + [(i, 0, 1, 0) for i in range(1, 6)] + [(5, 0, 1, 3), (5, 0, 1, 2)]
    poses += [(i, 0, 1, 2) for i in range(4, 1, -1)]
    limits = SafetyLimits(yaw_rate_deg_s=30.0, photo_stop_s=2.0)
    m = build_mission(c, np.array(poses), city_frame(c), limits, facing_legs=False)
    items = m.files[0].items
    k = next(n for n, it in enumerate(items) if it.command == CONDITION_YAW)
    a = items[k - 1]
    assert a.command == NAV_WAYPOINT and a.xyz == (5.5, 0.5, 1.5)
    after = items[k:]
    n = next(q for q, it in enumerate(after) if it.command not in (CONDITION_YAW, IMAGE_START_CAPTURE))
    assert [it.command for it in after[:n]] == [CONDITION_YAW]  # the about-turn (no wall here: no photo)
    delay = after[n]
    assert delay.command == NAV_DELAY and delay.xyz is None and delay.params[1:] == (-1, -1, -1)
    assert after[n + 1].command == NAV_WAYPOINT and after[n + 1].xyz == (2.5, 0.5, 1.5)
    turn = sum(it.turn_deg for it in after[:n] if it.command == CONDITION_YAW)
    assert turn == 180 and delay.params[0] >= turn / 30.0
    assert sum(it.command == NAV_WAYPOINT for it in items) == m.waypoints == len({it.xyz for it in items
                                                                                 if it.command == NAV_WAYPOINT})
    paths = write_mission(m, "wpl", tmp_path / "turn.waypoints")
    loader, read = read_wpl(paths[0], m.frame, m.ground_z)
    assert [it[0] for it in read] == [it.command for it in items]
    w = loader.wp(1 + items.index(delay))
    assert (w.command, w.frame, w.param1, w.param2, w.param3, w.param4) == (NAV_DELAY, 2, delay.params[0], -1, -1, -1)
    assert (w.x, w.y, w.z) == (0, 0, 0)
    for got in (expand_items([(i.command, i.xyz, i.params) for i in items], m.frame, c.start_pose),
                expand_items(read, m.frame, c.start_pose)):
        assert np.array_equal(got[:len(poses)], np.array(poses))


def shots(f):
    """Images a mission file takes: one per capture, and per distance trigger one every `d` metres from the
    leg's start (not at it: param 3 = 0) until it is switched off at the next waypoint."""
    n, here = 0, None
    for q, it in enumerate(f.items):
        if it.command in (NAV_WAYPOINT, NAV_TAKEOFF):
            here = np.array(it.xyz)
        elif it.command == IMAGE_START_CAPTURE:
            n += 1
        elif it.command == DO_SET_CAM_TRIGG_DIST and it.params[0] > 0:
            assert it.params[2] == 0  # no shot at the leg's start
            nxt = next(b for b in f.items[q + 1:] if b.command == NAV_WAYPOINT)
            n += int(math.floor(np.linalg.norm(np.array(nxt.xyz) - here) / it.params[0] + 1e-6))
    return n


def test_distance_triggers_shoot_exactly_the_photo_points(town):
    c, poses = town
    m = build_mission(c, poses, city_frame(c), max_waypoints=60)
    assert [shots(f) for f in m.files] == [f.images for f in m.files]
    assert m.photo_points == sum(len(f.photos) for f in m.files) <= m.images
    assert any(it.command == DO_SET_CAM_TRIGG_DIST for f in m.files for it in f.items)


@pytest.mark.parametrize("rows, end_photo, trigger, stops", [
    ([2, 4, 6, 8], False, 2.0, 0),  # even: a trigger
    ([2, 4, 6, 8], True, 2.0, 0),  # even, the next shot at the end takes the end's photo
    ([2, 3, 7], False, 0.0, 3),  # irregular: a stop and a capture per photo point
    ([4, 6], False, 0.0, 2)])  # gcd 2 but not from the start: a stop each
def test_irregular_photo_spacing_gets_a_capture_each(rows, end_photo, trigger, stops):
    from taichi_city.mission import _stops

    n = 10 if end_photo else 9
    poses = np.array([(i, 5, 2, 1) for i in range(n + 1)] + [(n, 5, 2, 0)])
    photo = np.zeros(len(poses), dtype=bool)
    photo[rows] = True
    photo[n] = end_photo
    out = _stops(poses, photo)
    assert out[0].trigger_m == trigger and len(out[0].leg_photos) == (len(rows) if trigger else 0)
    extra = [s for s in out if s.photo and 0 < s.row < n]
    assert len(extra) == stops and [s.row for s in extra] == (rows if stops else [])
    end = next(s for s in out if s.row == n)
    assert end.by_trigger == (end_photo and trigger > 0)


@pytest.mark.parametrize("turns", [2, 3, -3])
def test_litchi_keeps_the_direction_of_long_turns(tmp_path, turns):
    """A turn of 180 or 270 degrees on the spot is a rotate action per 90 degree step, so the short way of
    each step re-expands to the route's turn from the written CSV."""
    from taichi_city.mission import write_mission

    c = city_from_dict(OPEN)
    poses = [(5, 0, 0, 1), (5, 0, 1, 1)] + [(5, j, 1, 1) for j in range(1, 6)]
    yaw = 1
    for _ in range(abs(turns)):
        yaw = (yaw + (1 if turns > 0 else -1)) % 4
        poses.append((5, 5, 1, yaw))
    d = {0: (1, 0), 1: (0, 1), 2: (-1, 0), 3: (0, -1)}[yaw]
    poses += [(5 + d[0] * k, 5 + d[1] * k, 1, yaw) for k in range(1, 4)]
    m = build_mission(c, np.array(poses), city_frame(c), facing_legs=False)
    assert [it.turn_deg for it in m.files[0].items if it.command == CONDITION_YAW][:1] == [90.0 * abs(turns)]
    (path,) = write_mission(m, "litchi", tmp_path / "turn.csv")
    rows, items = read_litchi(path, m.frame, m.ground_z)
    assert sum(int(r[f"actiontype{n}"]) == 4 for r in rows for n in range(1, 16)) >= abs(turns)
    expanded = expand_items(items, m.frame, poses[0])
    assert np.array_equal(expanded[:len(poses)], np.array(poses))
    assert m.holds > 0 and "NAV_DELAY" in m.summary("plan") and "NAV_DELAY" not in m.summary("litchi")


@pytest.mark.parametrize("poses", [[(0, 0, 0, 0)], [(0, 0, 0, 0), (0, 0, 0, 1), (0, 0, 0, 2)]])
def test_routes_that_do_not_move_are_refused(tmp_path, poses):
    from taichi_city.mission import MissionError

    c = city_from_dict(OPEN)
    with pytest.raises(MissionError, match=r"the route does not move \(\d pose\(s\), all at \(0, 0, 0\)\)"):
        export_route_mission(c, np.array(poses), tmp_path / "x.plan", "plan", city_frame(c))
    assert not (tmp_path / "x.plan").exists()
    with pytest.raises(MissionError, match="does not move"):
        build_mission(c, np.array(poses), city_frame(c))


def test_export_cli_refuses_a_route_that_does_not_move(files):
    write_route_csv(files / "still.csv", np.array([(1, 1, 0, 0)]), city=city_from_dict(TOWN))
    run = tool("export_mission.py", "--city", files / "town.json", "--route", files / "still.csv", "--format", "plan",
               "--out", files / "still.plan")
    assert run.returncode == 2 and "Traceback" not in run.stderr
    assert run.stderr.strip().splitlines() == [
        "export_mission: error: the route does not move (1 pose(s), all at (1, 1, 0)): no mission to write"]


def test_line_cells_follow_the_line():
    cells = line_cells((0, 0), (7, 3))
    assert cells[-1] == (7, 3) and len(cells) == 10
    assert all(abs(a - b) + abs(c - d) == 1 for (a, c), (b, d) in zip([(0, 0)] + cells[:-1], cells))
    assert max(abs(3 * x - 7 * y) / math.hypot(7, 3) for x, y in cells) < 1.0


@pytest.mark.parametrize("fmt", FORMATS)
def test_formats_read_back_and_re_expand_to_the_same_cells(town, tmp_path, fmt):
    c, poses = town
    frame = city_frame(c)
    done = export_route_mission(c, poses, tmp_path / f"town{SUFFIX[fmt]}", fmt, frame, max_waypoints=40)
    m, paths = done.mission, done.paths
    assert len(paths) == len(m.files) > 1 and all(p.exists() for p in paths)
    z0 = m.ground_z
    lon0, lat0 = m.lonlat(m.home)
    items = []
    for path, f in zip(paths, m.files):
        read = READERS[fmt](path, frame, z0)
        its = read[-1]
        items += its
        if fmt == "plan":
            plan = read[0]
            assert (plan["fileType"], plan["version"], plan["mission"]["version"]) == ("Plan", 1, 2)
            assert (plan["mission"]["firmwareType"], plan["mission"]["vehicleType"]) == (3, 2)
            assert plan["mission"]["plannedHomePosition"][:2] == pytest.approx([lat0, lon0], abs=1e-9)
            raw = plan["mission"]["items"]
            assert all(it["type"] == "SimpleItem" for it in raw)
            assert [it["doJumpId"] for it in raw] == list(range(1, len(raw) + 1))
            assert all(it["frame"] == 3 for it in raw if it["command"] in (NAV_WAYPOINT, NAV_TAKEOFF))
            delays = [it for it in raw if it["command"] == NAV_DELAY]
            assert all(it["frame"] == 2 and it["params"][1:] == [-1, -1, -1, 0, 0, 0] and it["params"][0] >= 1
                       for it in delays) and (delays or path != paths[0])
            captures = [it["params"][:4] for it in raw if it["command"] == IMAGE_START_CAPTURE]
            assert captures == [[0, 0, 1, n] for n in range(1, len(captures) + 1)]  # sequence numbers from 1
            assert captures or path != paths[0]
            fence = plan["geoFence"]["polygons"][0]
            assert fence["inclusion"] and fence["polygon"][0] == pytest.approx([TOWN["origin_lonlat"][1],
                                                                               TOWN["origin_lonlat"][0]], abs=1e-9)
            far = frame.to_lonlat(*c.size[:2])
            assert fence["polygon"][2] == pytest.approx([float(far[1]), float(far[0])], abs=1e-9)
            assert {DO_CHANGE_SPEED, NAV_TAKEOFF, NAV_WAYPOINT, NAV_RETURN_TO_LAUNCH} <= {it["command"] for it in raw}
        elif fmt == "wpl":
            assert path.read_text().startswith("QGC WPL 110\n")
            loader = read[0]
            assert loader.count() == len(f.items) + 1
            assert (loader.wp(0).x, loader.wp(0).y) == pytest.approx((lat0, lon0), abs=1e-9)
        elif fmt == "kml":
            coords, photos = read[0], read[1]
            assert len(photos) == len(f.photos)
            nav = [it[1] for it in its if it[0] in (NAV_TAKEOFF, NAV_WAYPOINT)]
            moves = 1 + sum(not np.allclose(a, b, atol=1e-3) for a, b in zip(nav[:-1], nav[1:]))  # repeats: no point
            assert len(coords) == moves + 2  # + home, landing
        else:
            rows = read[0]
            assert list(rows[0])[:8] == ["latitude", "longitude", "altitude(m)", "heading(deg)", "curvesize(m)",
                                         "rotationdir", "gimbalmode", "gimbalpitchangle"]
            assert len(rows) <= 99 and all(0 <= float(r["heading(deg)"]) < 360 for r in rows)
        # every file starts and ends at the take-off point
        nav = [it for it in its if it[0] in (NAV_TAKEOFF, NAV_WAYPOINT)]
        assert np.allclose(nav[0][1][:2], m.home[:2], atol=1e-3) and np.allclose(nav[-1][1][:2], m.home[:2], atol=1e-3)
        assert f.waypoints <= 40
    assert inspected(c, expand_items(items, frame, c.start_pose)) == inspected(c, poses)


@pytest.mark.parametrize("fmt", ["plan", "litchi"])
def test_turned_frame_keeps_headings(town, tmp_path, fmt):
    """With the field's x axis turned 25 degrees from east, headings and positions still re-expand to the
    route's cells (the view table's rule, no env)."""
    from taichi_city.mission import view_table

    c, poses = town
    frame = city_frame(c, tuple(c.extra["origin_lonlat"]), rotation_deg=25.0)  # another placement: origin given
    done = export_route_mission(c, poses, tmp_path / f"turned{SUFFIX[fmt]}", fmt, frame)
    first = [it for it in done.mission.files[0].items if it.command == NAV_WAYPOINT][0]
    assert first.params[3] == pytest.approx(float(frame.compass_heading_deg(90.0 * c.start_pose[3])))
    items = read_back(fmt, done.paths, frame, done.mission.ground_z)
    table = view_table(c)
    seen = lambda p: set(table.cells_seen(p[1:]).tolist()) - {-1}  # noqa: E731
    assert seen(expand_items(items, frame, c.start_pose)) == seen(poses)


def test_mission_structure_and_limits(town):
    c, poses = town
    m = build_mission(c, poses, city_frame(c), max_waypoints=40)
    assert sum(len(f.photos) for f in m.files) == m.photo_points  # every first sighting has its photo
    one = build_mission(c, poses, city_frame(c), max_waypoints=400)  # one file: no transits between files
    # 4.5: the turned tower's wall cells (facades.py) are first seen at uneven steps along its staircase,
    # so a few more photos are single captures at waypoints (151 waypoints for 717 poses; voxel cells: 143, 777)
    assert len(one.files) == 1 and one.per_km(one.waypoints) * 4.5 <= one.per_km(one.lattice_poses)
    assert one.waypoints == sum(it.command == NAV_WAYPOINT for it in one.files[0].items)
    assert one.holds == sum(it.command == NAV_DELAY for it in one.files[0].items) > 0
    seq = [it.command for it in one.files[0].items]
    nav = (NAV_WAYPOINT, NAV_TAKEOFF, NAV_DELAY)
    for n in (q for q, cmd in enumerate(seq) if cmd == NAV_DELAY):  # waypoint A, turn(s), photo(s), delay, next
        start = max(q for q in range(n) if seq[q] in nav)  # the previous navigation command
        between = seq[start + 1:n]
        assert CONDITION_YAW in between and set(between) <= {CONDITION_YAW, IMAGE_START_CAPTURE, DO_SET_CAM_TRIGG_DIST}
        assert all(it.params[0] == 0 for it in one.files[0].items[start + 1:n] if it.command == DO_SET_CAM_TRIGG_DIST)
        assert next(cmd for cmd in seq[n + 1:] if cmd in nav) in (NAV_WAYPOINT, NAV_DELAY)  # (a turn to face a wall)
        delay = one.files[0].items[n]
        stops = one.limits.photo_stop_s * between.count(IMAGE_START_CAPTURE)
        turned = sum(it.turn_deg for it in one.files[0].items[start + 1:n])
        assert delay.params[0] >= max(1, turned / one.limits.yaw_rate_deg_s + stops)  # ArduPilot: <= 0 is UTC time
    pattern = [NAV_WAYPOINT, CONDITION_YAW, IMAGE_START_CAPTURE, NAV_DELAY, NAV_WAYPOINT]
    assert any(seq[q:q + 5] == pattern for q in range(len(seq))), "a turn to a wall, its photo, the delay"
    facing = [it for f in m.files for it in f.items
              if it.command == NAV_WAYPOINT and not on_lattice(m.frame, it.params[3])]
    assert facing, "the turned tower is flown with legs along its walls"
    walls = {round((90 - a) % 90) for a in (30, 120, 210, 300)}  # the tower's facing headings, modulo 90
    assert {round(it.params[3]) % 90 for it in facing} <= {(w + k) % 90 for w in walls for k in (-1, 0, 1)}
    obstacles = Obstacles(c)
    for f in m.files:  # every diagonal leg of the route runs along a wall, parallel to it
        prev = None
        for it in f.items:
            if it.command not in (NAV_WAYPOINT, NAV_TAKEOFF):
                continue
            if prev is not None and it.label.startswith("route") and it.xyz[2] == prev[2] and \
                    it.xyz[0] != prev[0] and it.xyz[1] != prev[1]:
                a, b = np.array(prev[:2]), np.array(it.xyz[:2])
                facing = wall_angle(obstacles, a, b)
                heading = math.degrees(math.atan2(b[1] - a[1], b[0] - a[0]))
                assert facing is not None and abs((heading - facing) % 180 - 90) <= PARALLEL_TOL_DEG
            prev = it.xyz
    for r in check_mission(c, m):
        assert r.ok, r.problems[:3]
        assert r.min_clearance_m >= 1.0
    limits = SafetyLimits(max_altitude_m=4.0)
    with pytest.raises(Exception, match="transit altitude"):
        build_mission(c, poses, city_frame(c), limits)


def test_unsafe_routes_are_refused_and_forced(town, tmp_path):
    c, _ = town
    paper = plan_route(c, "2opt").poses
    with pytest.raises(SafetyError, match=r"route step.*closer than the safety radius|below the minimum"):
        export_route_mission(c, paper, tmp_path / "x.plan", "plan", city_frame(c))
    done = export_route_mission(c, paper, tmp_path / "x.plan", "plan", city_frame(c), force=True)
    assert done.notes and "UNSAFE" in done.notes[0] and done.paths[0].exists()


def tool(name, *args):
    return subprocess.run([sys.executable, str(ROOT / "tools" / name), *map(str, args)], capture_output=True,
                          text=True, timeout=300, cwd=ROOT)


@pytest.fixture(scope="module")
def files(town, tmp_path_factory):
    c, poses = town
    d = tmp_path_factory.mktemp("cli")
    (d / "town.json").write_text(json.dumps(c.to_json()))
    bare = {k: v for k, v in c.to_json().items() if k != "origin_lonlat"}
    (d / "bare.json").write_text(json.dumps(bare))
    other = dict(c.to_json(), name="elsewhere", buildings=c.to_json()["buildings"][:1])
    (d / "other.json").write_text(json.dumps(other))
    write_route_csv(d / "route.csv", poses, city=c)
    write_route_csv(d / "paper.csv", plan_route(c, "2opt").poses, city=c)
    return d


@pytest.mark.parametrize("city, route, extra, status, message", [
    ("other.json", "route.csv", [], 2, "the route was flown in city 'mission_town'"),
    ("bare.json", "route.csv", ["--force"], 2, "has no origin_lonlat (a generated city): give --origin LON LAT"),
    ("bare.json", "route.csv", ["--force", "--origin", "200", "95"], 2, "is outside WGS84"),
    ("town.json", "paper.csv", [], 1, "fails the safety check: route step"),
    ("town.json", "route.csv", ["--speed", "12"], 2, "--speed 12 m/s is above --max-speed"),
    ("other.json", "route.csv", ["--force-unsafe"], 2, "; pass --force-city to use it anyway"),
    ("town.json", "paper.csv", ["--force-city"], 1, "; pass --force-unsafe to write it anyway"),
])
def test_export_cli_refusals_are_one_line(files, city, route, extra, status, message):
    run = tool("export_mission.py", "--city", files / city, "--route", files / route, "--format", "plan",
               "--out", files / "out.plan", *extra)
    assert run.returncode == status, run.stdout + run.stderr
    assert "Traceback" not in run.stderr
    assert message in run.stderr.strip().splitlines()[-1], run.stderr


@pytest.mark.parametrize("origin, message", [([1, 2, 3], "must be a list of 2 numbers, got [1, 2, 3]"),
                                             ({"a": 1}, "must be a list of 2 numbers"), ("abc", "got 'abc'"),
                                             ([200, 10], "is outside WGS84"), ([8.5, "47"], "must hold numbers")])
def test_city_origin_is_validated_on_loading(tmp_path, origin, message):
    from taichi_city.city import CityError

    path = tmp_path / "bad_origin.json"
    path.write_text(json.dumps(dict(TOWN, origin_lonlat=origin)))
    with pytest.raises(CityError, match=r"bad_origin\.json: origin_lonlat: ") as e:
        load_city(path)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_city_frame_unpacks_the_origin():
    from taichi_city.mission import MissionError

    c = city_from_dict(TOWN)
    assert city_frame(c).lon0 == TOWN["origin_lonlat"][0] and city_frame(c, (9.0, 47.0)).lat0 == 47.0
    with pytest.raises(MissionError, match=r"--origin must be two numbers \(longitude, latitude\), got \(1, 2, 3\)"):
        city_frame(c, (1, 2, 3))


def test_export_cli_says_which_city_field_is_bad(files):
    bad = dict(json.loads((files / "town.json").read_text()), origin_lonlat={"a": 1})
    (files / "bad_origin.json").write_text(json.dumps(bad))
    run = tool("export_mission.py", "--city", files / "bad_origin.json", "--route", files / "route.csv", "--format",
               "plan", "--out", files / "bad.plan")
    assert run.returncode == 2 and "Traceback" not in run.stderr
    last = run.stderr.strip().splitlines()
    assert len(last) == 1 and "bad_origin.json: origin_lonlat: must be a list of 2 numbers" in last[0]


@pytest.mark.parametrize("extra", [["--force-unsafe"], ["--force"]])
def test_export_cli_force_unsafe_writes_with_a_note(files, extra):
    out = files / "forced" / f"{extra[0][2:]}.plan"
    run = tool("export_mission.py", "--city", files / "town.json", "--route", files / "paper.csv", "--format", "plan",
               "--out", out, *extra)
    assert run.returncode == 0, run.stderr
    assert list(out.parent.glob(f"{out.stem}*.plan")) and "the route is UNSAFE, written because of --force-unsafe" \
        in run.stderr
    other = tool("export_mission.py", "--city", files / "other.json", "--route", files / "route.csv", "--format",
                 "plan", "--out", out.with_suffix(".other.plan"), *extra)
    assert (other.returncode == 0) == (extra == ["--force"]), other.stderr  # --force is both


def test_export_cli_writes_numbered_files(files):
    run = tool("export_mission.py", "--city", files / "town.json", "--route", files / "route.csv", "--format", "litchi",
               "--out", files / "litchi" / "town.csv", "--max-waypoints", "30")
    assert run.returncode == 0, run.stderr
    assert "waypoints" in run.stdout and "per km" in run.stdout
    written = sorted((files / "litchi").iterdir())
    assert len(written) > 1 and written[0].name == "town_01.csv"


def test_plan_route_writes_a_mission(files):
    out = files / "plan"
    run = tool("plan_route.py", "--city", files / "bare.json", "--out", out, "--safety-radius", "1",
               "--min-altitude", "1", "--mission", "kml", "--origin", "8.5417", "47.3769", "--no-export",
               "--no-env-replay")
    assert run.returncode == 0, run.stderr
    assert list(out.glob("mission*.kml")) and "mission:" in run.stdout  # numbered past 200 waypoints
    summary = json.loads((out / "summary.json").read_text())
    assert summary["safety_radius_m"] == 1.0 and summary["sweep_standoff_voxels"] == 1
    refused = tool("plan_route.py", "--city", files / "town.json", "--out", files / "plan_paper", "--mission", "plan",
                   "--safety-radius", "0", "--min-altitude", "0", "--no-export", "--no-env-replay")
    assert refused.returncode == 1 and "the mission was refused" in refused.stderr.strip().splitlines()[-1]
    # left out, the pilot options are the check's own (1 m each): the route planned is one it accepts
    default = tool("plan_route.py", "--city", files / "town.json", "--out", files / "plan_default", "--mission", "plan",
                   "--no-export", "--no-env-replay")
    assert default.returncode == 0, default.stderr
    assert "planning with the safety check's safety radius 1 m and minimum altitude 1 m" in default.stderr
    summary = json.loads((files / "plan_default" / "summary.json").read_text())
    assert summary["safety_radius_m"] == 1.0 and summary["min_altitude_m"] == 1.0
    # summary.json records the mission as flown beside the route's own figures (moves only, at --speed)
    flown = summary["mission"]
    assert flown["format"] == "plan" and flown["speed_m_s"] == 2.0 and flown["closest_approach_m"] >= 1.0
    assert [Path(p).name for p in flown["files"]] == sorted(p.name for p in (files / "plan_default").glob("mission*.plan"))
    assert flown["flown_length_m"] > 0 and flown["flight_time_s"] > summary["flight_time_s"]
    minutes = default.stdout.split(" min of flight in all")[0].rsplit(" ", 1)[-1]
    assert f"{flown['flight_time_s'] / 60:.1f}" == minutes
    assert flown["photo_points"] == int(default.stdout.split(" photo points")[0].rsplit(" ", 1)[-1].replace(",", ""))


# ------------------------------------------------------------------------------------------ judged cities


@pytest.mark.slow
@pytest.mark.parametrize("path, origin", [("cities/paper60.json", (139.7, 35.68)),
                                          ("cities/geojson/sample_district.json", None)])
def test_judged_cities(tmp_path, path, origin):
    """Planner routes (1 m safety radius, 1 m minimum altitude) exported to all four formats, read back,
    re-expanded to the same inspected cells and safe; the imported district at least 5x fewer waypoints."""
    c = load_city(ROOT / path)
    poses = plan_route(c, "2opt", inp=PlanInput.build(c, safety_radius_m=1.0, min_altitude_m=1.0)).poses
    frame = city_frame(c, origin)
    want = inspected(c, poses)
    for fmt in FORMATS:
        done = export_route_mission(c, poses, tmp_path / f"m{SUFFIX[fmt]}", fmt, frame)
        assert done.route_report.ok and all(r.ok for r in done.file_reports)
        assert done.route_report.safety_radius_m == 1.0
        items = read_back(fmt, done.paths, frame, done.mission.ground_z)
        assert inspected(c, expand_items(items, frame, c.start_pose)) == want, fmt
    m = done.mission
    if "geojson" in path:
        assert m.waypoints == sum(it.command == NAV_WAYPOINT for f in m.files for it in f.items)
        assert m.per_km(m.waypoints) * 5 <= m.per_km(m.lattice_poses)


def test_ppo_evaluation_writes_missions_or_says_why(tmp_path):
    """The PPO evaluation's --mission: the policy flies the paper's standoff, so the check refuses its
    flights (noted per episode), and with force the file is written and reads back as KML."""
    from taichi_city.rl.evaluation import evaluate

    root = Path(__file__).resolve().parents[1]
    kw = dict(episodes=1, export=False, progress=False, mission="kml", origin_lonlat=(139.7, 35.68), log=lambda *a: None)
    ckpt, city = root / "checkpoints/ppo_body_one_building.pt", root / "cities/curriculum/01_1_building.json"
    refused = evaluate(ckpt, city, out=tmp_path / "a", **kw)
    assert refused["episodes"][0]["success"]
    assert refused["episodes"][0]["mission"].startswith("not written: the route fails the safety check")
    assert not list((tmp_path / "a").glob("mission_*"))
    forced = evaluate(ckpt, city, out=tmp_path / "b", force_mission=True, **kw)
    (path,) = (tmp_path / "b").glob("mission_00*.kml")
    assert forced["episodes"][0]["mission"] == [path.name]
    assert "<LineString>" in path.read_text() or "LineString" in path.read_text()


def test_ppo_evaluation_refuses_a_city_without_origin_before_flying(tmp_path, monkeypatch):
    from taichi_city.rl import evaluation

    root = Path(__file__).resolve().parents[1]
    monkeypatch.setattr(evaluation, "fly", lambda *a, **k: pytest.fail("flew before checking the origin"))
    with pytest.raises(evaluation.EvaluationError, match="has no origin_lonlat"):
        evaluation.evaluate(root / "checkpoints/ppo_body_one_building.pt", root / "cities/curriculum/01_1_building.json",
                            episodes=1, out=tmp_path, export=False, progress=False, mission="plan", log=lambda *a: None)


def test_evaluation_missions_take_the_limits_and_note_write_errors(town, tmp_path):
    """write_missions (the PPO evaluation's --mission) checks with the limits it is given, and a file it cannot
    write is a one-line note, not a traceback; bad limits name the PPO option."""
    from types import SimpleNamespace

    from taichi_city.rl.evaluation import EvaluationError, mission_limits, write_missions

    c, poses = town
    flights = SimpleNamespace(route=lambda e: poses)
    eps = lambda: [{"success": True}]  # noqa: E731
    ok, strict, blocked = eps(), eps(), eps()
    write_missions(tmp_path / "a", c, flights, ok, "wpl", None, EnvConfig(), log=lambda *a: None,
                   limits=mission_limits(1.0, 1.0))
    assert ok[0]["mission"] == ["mission_00.waypoints"]  # one file: under 200 positional items
    write_missions(tmp_path / "b", c, flights, strict, "wpl", None, EnvConfig(), log=lambda *a: None,
                   limits=mission_limits(3.0, None))
    assert strict[0]["mission"].startswith("not written: the route fails the safety check") and \
        "safety radius 3.00 m" in strict[0]["mission"]
    (tmp_path / "file").write_text("not a folder")
    write_missions(tmp_path / "file", c, flights, blocked, "wpl", None, EnvConfig(), log=lambda *a: None)
    assert blocked[0]["mission"].startswith("not written: cannot write") and "\n" not in blocked[0]["mission"]
    with pytest.raises(EvaluationError, match="--safety-radius -1"):
        mission_limits(-1.0)


# ------------------------------------------------------------------------------------------ camera missions


@pytest.fixture(scope="module")
def camera_town():
    """The town's camera sweep planned for a 1 m safety radius and 1 m minimum altitude."""
    from taichi_city.planners.camera_sweep import plan_camera_sweep

    c = city_from_dict(TOWN)
    cfg = EnvConfig(inspection="camera")
    plan = plan_camera_sweep(c, cfg, inp=PlanInput.build(c, safety_radius_m=1.0, min_altitude_m=1.0))
    return c, cfg, plan


def camera_first_seen(city, cfg, poses):
    """An env replay of `poses` under the camera rule, every cell in view counting: route row per cell
    (one env per city)."""
    from dataclasses import replace

    from taichi_city.env import InspectionEnv
    from taichi_city.routes import poses_to_actions

    key = ("camera", city.name)
    if key not in _ENVS:
        _ENVS[key] = InspectionEnv(city, 1, replace(cfg, one_building=False), quality=True)
    return _ENVS[key].replay_steps(poses_to_actions(city, poses))


def test_camera_mission_takes_its_photos_where_the_camera_sees_new_cells(camera_town, tmp_path):
    c, cfg, plan = camera_town
    limits = SafetyLimits(drone_radius_m=1.0, position_error_m=0.0, min_altitude_m=1.0)
    done = export_route_mission(c, plan.poses, tmp_path / "cam.plan", "plan", city_frame(c), limits, cfg)
    step = camera_first_seen(c, cfg, plan.poses)
    rows = sorted(set(step[step >= 1].tolist()))
    photos = sorted(row for f in done.mission.files for _, _, row in f.photos)
    assert photos == rows and done.mission.photo_points == len(rows)
    assert step.min() >= 1 or set(np.flatnonzero(step < 0)) <= set(plan.unreachable)
    paper = build_mission(c, plan.poses, city_frame(c), limits, facing_legs=False)
    assert paper.photo_points < len(rows) / 3  # the paper's one cell per pose: far fewer photos
    # the file read back and re-expanded sees, under the camera, every cell the route sees
    items = read_back("plan", done.paths, city_frame(c), done.mission.ground_z)
    expanded = expand_items(items, city_frame(c), c.start_pose)
    again = camera_first_seen(c, cfg, expanded)
    assert set(np.flatnonzero(again >= 1)) == set(np.flatnonzero(step >= 1))


def test_camera_mission_clis_carry_the_camera(camera_town, tmp_path):
    c, _, _ = camera_town
    (tmp_path / "town.json").write_text(json.dumps(c.to_json()))
    out = tmp_path / "plan"
    run = tool("plan_route.py", "--city", tmp_path / "town.json", "--out", out, "--inspection", "camera",
               "--no-export", "--no-env-replay", "--mission", "wpl", "--safety-radius", "1", "--min-altitude", "1")
    assert run.returncode == 0, run.stderr
    planned = int(run.stdout.split("photo points")[0].rsplit(",", 1)[-1].replace(",", "").strip())
    assert planned > 50
    cmd = ["--city", tmp_path / "town.json", "--route", out / "route.csv", "--format", "wpl", "--drone-radius", "1",
           "--position-error", "0"]
    auto = tool("export_mission.py", *cmd, "--out", tmp_path / "auto.waypoints")  # the camera from summary.json
    assert auto.returncode == 0, auto.stderr
    assert f"{planned:,} photo points" in auto.stdout and "photo points by the camera (84 deg" in auto.stdout
    paper = tool("export_mission.py", *cmd, "--out", tmp_path / "paper.waypoints", "--inspection", "paper",
                 "--camera.hfov-deg", "0")  # the camera options are not read under the paper rule
    assert paper.returncode == 0 and "by the paper (forward ray within 3 m) rule" in paper.stdout, paper.stderr
    bad = tool("export_mission.py", *cmd, "--out", tmp_path / "bad.waypoints", "--inspection", "camera",
               "--camera.hfov-deg", "0")
    assert bad.returncode == 2 and bad.stderr.strip().splitlines()[-1].startswith("export_mission: error: camera hfov_deg")
    # the safety check of a camera route counts the camera's photo stops (it used to stop with a Taichi traceback:
    # the env replay of the camera rule needs Taichi started)
    check = tool("check_route.py", "--city", tmp_path / "town.json", "--route", out / "route.csv", "--drone-radius", "1",
                 "--position-error", "0")
    assert check.returncode == 0 and "Traceback" not in check.stderr, check.stderr
    assert f"with {planned:,} photo stops" in check.stdout, check.stdout


def test_flight_time_counts_the_waits_the_files_command(camera_town, tmp_path):
    """The flight time of a QGC plan is what an autopilot flying the file takes: its length at the mission's
    speed plus every waypoint hold and NAV_DELAY it commands, read back from the files. Before, it counted a
    photo stop per capture and the turns at the yaw rate, but not the 1 s hold at each turn or photo waypoint
    before the delay (the sample district's camera mission: 59.5 min said, 65.4 min written)."""
    c, cfg, plan = camera_town
    limits = SafetyLimits(drone_radius_m=1.0, position_error_m=0.0, min_altitude_m=1.0)
    done = export_route_mission(c, plan.poses, tmp_path / "t.plan", "plan", city_frame(c), limits, cfg,
                                max_waypoints=120)
    m, total = done.mission, 0.0
    for path in done.paths:
        _, items = read_plan(path, m.frame, m.ground_z)
        pts = [m.home] + [xyz for cmd, xyz, _ in items if cmd in (NAV_TAKEOFF, NAV_WAYPOINT)] + [m.home]
        total += float(np.linalg.norm(np.diff(np.array(pts), axis=0), axis=1).sum()) / limits.speed_m_s
        total += sum(params[0] for cmd, _, params in items if cmd in (NAV_WAYPOINT, NAV_DELAY))
    assert len(done.paths) > 1 and done.flight_time_s == pytest.approx(total, abs=0.05)
    assert f"{total / 60:.1f} min of flight in all at 2 m/s" in done.text()
    litchi = export_route_mission(c, plan.poses, tmp_path / "t.csv", "litchi", city_frame(c), limits, cfg)
    assert litchi.flight_time_s == pytest.approx(sum(r.flight_time_s for r in litchi.file_reports))


def test_missions_set_the_cameras_pitch(camera_town, tmp_path):
    """Every file sets the gimbal to the pitch of the camera the photo points were computed for (the QGC plan and
    WPL files with DO_GIMBAL_MANAGER_PITCHYAW after the speed, Litchi in every row's gimbal pitch); the paper rule
    flies a level camera; a gimbal pitch that contradicts the camera's is refused. Before, plan_route --mission of
    a camera pitched -20 degrees wrote Litchi rows at 0 and no gimbal command at all."""
    from taichi_city.mission import DO_GIMBAL_MANAGER_PITCHYAW, MissionError, gimbal_pitch

    from taichi_city.config import CameraConfig

    c, _, plan = camera_town
    cfg = EnvConfig(inspection="camera", camera=CameraConfig(pitch_deg=-20.0))
    assert gimbal_pitch(cfg) == -20.0 and gimbal_pitch(EnvConfig()) == 0.0 and gimbal_pitch(None, 10) == 10.0
    limits = SafetyLimits(drone_radius_m=1.0, position_error_m=0.0, min_altitude_m=1.0)
    m = build_mission(c, plan.poses, city_frame(c), limits, cfg, max_waypoints=90)
    assert len(m.files) > 1 and m.gimbal_pitch_deg == -20.0 and "gimbal pitch -20 deg" in m.summary()
    plan_files = write_mission(m, "plan", tmp_path / "p.plan")
    for path in plan_files:
        items = json.loads(path.read_text())["mission"]["items"]
        assert [it["command"] for it in items[:3]] == [NAV_TAKEOFF, DO_CHANGE_SPEED, DO_GIMBAL_MANAGER_PITCHYAW]
        assert items[2]["params"][:4] == [-20.0, 0.0, 0.0, 0.0] and items[2]["frame"] == 2
    loader, _ = read_wpl(write_mission(m, "wpl", tmp_path / "p.waypoints")[0], m.frame, m.ground_z)
    gimbals = [loader.wp(n) for n in range(loader.count()) if loader.wp(n).command == DO_GIMBAL_MANAGER_PITCHYAW]
    assert len(gimbals) == 1 and gimbals[0].param1 == -20.0
    for path in write_mission(m, "litchi", tmp_path / "p.csv"):
        rows = list(csv.DictReader(path.open()))
        assert rows and {r["gimbalpitchangle"] for r in rows} == {"-20"}
    # the re-expansion ignores the gimbal command: the same poses as without it
    items = read_back("plan", plan_files, m.frame, m.ground_z)
    assert DO_GIMBAL_MANAGER_PITCHYAW in [it[0] for it in items]
    level = build_mission(c, plan.poses, city_frame(c), limits, max_waypoints=90)
    assert level.gimbal_pitch_deg == 0.0
    assert {it.params[0] for f in level.files for it in f.items if it.command == DO_GIMBAL_MANAGER_PITCHYAW} == {0.0}
    with pytest.raises(MissionError, match="gimbal pitch 0 deg contradicts the camera's pitch -20 deg"):
        export_route_mission(c, plan.poses, tmp_path / "x.plan", "plan", city_frame(c), limits, cfg, gimbal_pitch_deg=0)


# ------------------------------------------------------------------------------------------ 8 headings

DIAMOND_TOWN = {"name": "diamond_town", "size": [40, 30, 10], "cell": [1, 2], "start": [22.5, 10.5, 0.5],
                "start_yaw_deg": 90, "origin_lonlat": [8.5417, 47.3769],
                "buildings": [{"footprint": [[25.25, 15], [20.25, 20], [15.25, 15], [20.25, 10]], "height": 2}]}
"""A square footprint turned 45 degrees, one row of cells high, the start 1.24 m off its south-east wall (as in
tests/test_routes_headings.py): a route at 1.5 m sees every cell it passes, the climb after it none."""


def diamond_poses() -> np.ndarray:
    """8 headings: climb to 1.5 m, turn to 135 degrees (facing the south-east wall) and strafe right along it
    (diagonal moves), turn to 180 and move along y round the east corner, turn to 225 (facing the north-east
    wall) and strafe along it."""
    p = [(22, 10, 0, 2), (22, 10, 1, 2), (22, 10, 1, 3)] + [(22 + n, 10 + n, 1, 3) for n in range(1, 5)]
    p += [(26, 14, 1, 4), (26, 15, 1, 4), (26, 15, 1, 5)] + [(26 - n, 15 + n, 1, 5) for n in range(1, 5)]
    return np.array(p)


@pytest.mark.parametrize("fmt", FORMATS)
def test_eight_heading_missions_fly_diagonal_legs_at_45_degree_yaws(tmp_path, fmt):
    from taichi_city.mission import cells_seen_by, view_table
    from taichi_city.routes import start_pose

    c, poses, cfg = city_from_dict(DIAMOND_TOWN), diamond_poses(), EnvConfig(headings=8)
    frame = city_frame(c)
    done = export_route_mission(c, poses, tmp_path / f"diamond{SUFFIX[fmt]}", fmt, frame, SafetyLimits(), cfg)
    assert done.route_report.ok and all(r.ok for r in done.file_reports)
    assert done.mission.route_length_m == pytest.approx(1 + 8 * math.sqrt(2) + 1)
    items = done.mission.files[0].items
    legs = [it for it in items if it.command == NAV_WAYPOINT and it.label.startswith("route")]
    # a straight run is one leg, diagonal or not: the first diagonal run with a photo at each of its moves (a
    # distance trigger every sqrt(2) m), the move along y, the second diagonal run with its photo points at
    # irregular spacing (the first cell it passes was seen from the corner): a waypoint and a capture each
    assert [it.xyz for it in legs] == [(26.5, 14.5, 1.5), (26.5, 15.5, 1.5), (24.5, 17.5, 1.5), (23.5, 18.5, 1.5),
                                       (22.5, 19.5, 1.5)]
    assert [it.params[3] for it in legs] == pytest.approx([315.0, 270.0, 225.0, 225.0, 225.0])  # local 135, 180, 225
    triggers = [it.params[0] for it in items if it.command == DO_SET_CAM_TRIGG_DIST and it.params[0] > 0]
    assert triggers == [pytest.approx(math.sqrt(2))]
    turns = [it for it in items if it.command == CONDITION_YAW and it.label.startswith("route")]
    assert [(it.params[0], it.params[2], it.turn_deg) for it in turns] == [(315.0, -1, 45.0), (270.0, -1, 45.0),
                                                                           (225.0, -1, 45.0)]
    photos = done.mission.files[0].photos
    assert len(photos) == done.mission.photo_points == 8 and {round(h, 6) % 45 for _, h, _ in photos} == {0}
    # read back by each format's own reader, re-expanded with 8 headings: the route itself, the same cells
    back = read_back(fmt, done.paths, frame, done.mission.ground_z)
    expanded = expand_items(back, frame, start_pose(c, 8), headings=8)
    assert np.array_equal(expanded[:len(poses)], poses)
    table = view_table(c, cfg)
    assert cells_seen_by(table, expanded) == cells_seen_by(table, poses) != set()


def test_litchi_turns_in_45_degree_steps(tmp_path):
    """A turn of 135 degrees on the spot (three 45 degree steps) is three rotate actions, so the short way of
    each re-expands to the route's direction; a 90 degree turn is one."""
    c = city_from_dict(DIAMOND_TOWN)
    poses = [(22, 10, 0, 2), (22, 10, 1, 2), (22, 10, 1, 1), (22, 10, 1, 0), (22, 10, 1, 7)]  # right 135 degrees
    poses += [(22 + n, 10 - n, 1, 7) for n in range(1, 4)]  # forward (1, -1)
    poses += [(25, 7, 1, 0), (25, 7, 1, 1)] + [(25 + n, 7 + n, 1, 1) for n in range(1, 3)]  # left 90, forward
    limits = SafetyLimits(min_altitude_m=0.0)
    m = build_mission(c, np.array(poses), city_frame(c), limits, cfg=EnvConfig(headings=8), table=_NoCells())
    turns = [it for it in m.files[0].items if it.command == CONDITION_YAW and it.label.startswith("route")]
    assert [(it.turn_deg, it.params[2]) for it in turns] == [(135.0, 1), (90.0, -1)]
    (path,) = write_mission(m, "litchi", tmp_path / "turns.csv")
    rows, items = read_litchi(path, m.frame, m.ground_z)
    rotations = [float(r[f"actionparam{n}"]) for r in rows for n in range(1, 16) if int(r[f"actiontype{n}"]) == 4]
    assert rotations[:4] == pytest.approx([45.0, 90.0, 135.0, 45.0])  # compass: 90 - local angle
    expanded = expand_items(items, m.frame, poses[0], headings=8)
    assert np.array_equal(expanded[:len(poses)], np.array(poses))


class _NoCells:
    """A view table in which no pose sees a cell (the legs and turns alone)."""

    def cells_seen(self, poses):
        return np.full(len(poses), -1)


def test_export_cli_takes_the_headings(tmp_path):
    c = city_from_dict(DIAMOND_TOWN)
    (tmp_path / "diamond.json").write_text(json.dumps(c.to_json()))
    write_route_csv(tmp_path / "diamond.csv", diamond_poses(), city=c, headings=8)
    args = ["--city", tmp_path / "diamond.json", "--route", tmp_path / "diamond.csv", "--format", "wpl"]
    four = tool("export_mission.py", *args, "--out", tmp_path / "four.waypoints")
    assert four.returncode == 2 and "Traceback" not in four.stderr
    last = four.stderr.strip().splitlines()
    assert len(last) == 1 and "line 4: pose (22.5, 10.5, 1.5, 135 deg) is not on the lattice of 4 headings" in last[0]
    assert "--headings 8" in last[0]
    eight = tool("export_mission.py", *args, "--out", tmp_path / "eight.waypoints", "--headings", "8")
    assert eight.returncode == 0, eight.stderr
    assert "route safe" in eight.stdout and (tmp_path / "eight.waypoints").exists()
    assert "by the paper (forward ray within 3 m, 8 headings) rule" in eight.stdout


class _GlanceCells:
    """A view table in which only the poses at y = 0, z = 1 facing -45 degrees (yaw 7 of 8) see a cell each."""

    def cells_seen(self, poses):
        poses = np.asarray(poses)
        return np.where((poses[:, 3] == 7) & (poses[:, 1] == 0) & (poses[:, 2] == 1), poses[:, 0], -1)


def glance_poses() -> np.ndarray:
    """8 headings: climb, then along +x looking 45 degrees right at every metre (turn to -45, photo, turn back
    to 0, forward: a drone facing a diagonal moves only diagonally), then two plain moves."""
    p = [(0, 0, 0, 0), (0, 0, 1, 0), (0, 0, 1, 7)]
    for i in range(1, 6):
        p += [(i - 1, 0, 1, 0), (i, 0, 1, 0), (i, 0, 1, 7)]
    return np.array(p + [(5, 0, 1, 0), (6, 0, 1, 0), (7, 0, 1, 0)])


@pytest.mark.parametrize("fmt", FORMATS)
def test_glance_legs_fly_along_the_axis_facing_the_diagonal(tmp_path, fmt):
    c, poses, cfg = city_from_dict(OPEN), glance_poses(), EnvConfig(headings=8)
    limits = SafetyLimits(min_altitude_m=0.0)
    m = build_mission(c, poses, city_frame(c), limits, cfg, table=_GlanceCells())
    lattice = build_mission(c, poses, city_frame(c), limits, cfg, table=_GlanceCells(), facing_legs=False)
    items = m.files[0].items
    legs = [it for it in items if it.command == NAV_WAYPOINT and it.label.startswith("route")]
    assert [(it.xyz, it.params[3]) for it in legs] == [((5.5, 0.5, 1.5), 135.0), ((7.5, 0.5, 1.5), 90.0)]
    assert [it.params[0] for it in items if it.command == DO_SET_CAM_TRIGG_DIST] == [1.0, 0.0]
    turns = [(it.params[0], it.turn_deg) for it in items if it.command == CONDITION_YAW and it.label.startswith("r")]
    assert turns == [(135.0, 45.0), (90.0, 45.0)]  # to the diagonal at the start, back at the end
    assert (m.holds, m.waypoints, m.photo_points, m.images) == (2, 4, 6, 6)
    assert (lattice.holds, lattice.waypoints, lattice.photo_points) == (6, 8, 6)  # a waypoint, turns, hold a photo
    (path,) = write_mission(m, fmt, tmp_path / f"glance{SUFFIX[fmt]}")
    back = read_back(fmt, [path], m.frame, m.ground_z)
    expanded = expand_items(back, m.frame, tuple(poses[0]), headings=8)
    assert np.array_equal(expanded[:len(poses)], poses)


@pytest.mark.parametrize("fmt", ["plan", "litchi"])
def test_planned_eight_heading_route_as_a_mission(tmp_path, fmt):
    """The planners' 8-heading route of the town (a box, a tower turned 30 degrees, an L) is safe, its mission
    as flown too, the files re-expand to the route's cells, and glance legs save holds and waypoints."""
    from taichi_city.mission import cells_seen_by, view_table
    from taichi_city.routes import start_pose

    c, cfg = city_from_dict(TOWN), EnvConfig(headings=8)
    poses = plan_route(c, "2opt", inp=PlanInput.build(c, cfg, safety_radius_m=1.0, min_altitude_m=1.0)).poses
    assert (poses[:, 3] % 2).any()  # 45-degree yaws
    done = export_route_mission(c, poses, tmp_path / f"town8{SUFFIX[fmt]}", fmt, city_frame(c), SafetyLimits(), cfg,
                                max_waypoints=99)
    assert done.route_report.ok and all(r.ok for r in done.file_reports)
    table = view_table(c, cfg)
    back = read_back(fmt, done.paths, city_frame(c), done.mission.ground_z)
    assert cells_seen_by(table, expand_items(back, city_frame(c), start_pose(c, 8), headings=8)) == \
        cells_seen_by(table, poses)
    lattice = build_mission(c, poses, city_frame(c), SafetyLimits(), cfg, max_waypoints=99, facing_legs=False)
    assert done.mission.holds < lattice.holds and done.mission.waypoints < lattice.waypoints
    assert done.mission.photo_points == lattice.photo_points


def test_an_incomplete_route_exports_with_a_note_on_the_cells_its_added_legs_pass(tmp_path):
    """A route cut off low, facing a wall (an incomplete flight): the climb the file adds at its end passes cells
    the route never saw; the mission is written with a note (it was refused as a bug before)."""
    from taichi_city.mission import cells_seen_by, view_table

    c = load_city(ROOT / "cities" / "curriculum" / "01_1_building.json")  # one box, x 26-36, y 17-27, 8 m
    poses = [(0, 0, 0, 0), (0, 0, 1, 0)] + [(0, j, 1, 0) for j in range(1, 28)] + [(i, 27, 1, 0) for i in range(1, 31)]
    poses = np.array(poses + [(30, 27, 1, 3)])  # the last: turned to face the box's +y wall, 0.5 m from it
    table = view_table(c, EnvConfig())
    assert 0 < len(cells_seen_by(table, poses)) < c.cells.n
    done = export_route_mission(c, poses, tmp_path / "cut.plan", "plan", city_frame(c, (139.7, 35.68)), SafetyLimits(),
                                EnvConfig(), max_waypoints=99, force=True)  # 0.5 m from the wall: unsafe, written
    assert any("the legs the mission adds (climbs, transits) pass" in n for n in done.notes), done.notes


def test_transits_go_around_a_building_clipped_at_the_ceiling(tmp_path):
    """A tower cut by --max-height stands to the ceiling with no roof to fly over: the transits between files
    and the returns home go around it (they used to cross it, and the safety check refused every such mission),
    and the files still re-expand to the route's cells."""
    city = city_from_dict({
        "name": "clipped_town", "size": [56, 34, 16], "cell": [1, 2], "start": [2.5, 16.5, 0.5],
        "origin_lonlat": [-0.0005, 51.4779],
        "buildings": [{"footprint": [[20, 6], [30, 6], [30, 28], [20, 28]], "height": 16, "clipped": True},
                      {"min": [42, 12, 0], "max": [48, 20, 6]}]})
    plan = plan_route(city, "2opt", inp=PlanInput.build(city, safety_radius_m=1.0, min_altitude_m=1.0))
    done = export_route_mission(city, plan.poses, tmp_path / "m.plan", "plan", city_frame(city), max_waypoints=30)
    m = done.mission
    assert len(m.files) > 2 and all(f.waypoints <= 30 for f in m.files)
    for r in check_mission(city, m):
        assert r.ok, r.problems[:3]
    around = [it.xyz for f in m.files for it in f.items if it.command == NAV_WAYPOINT and it.label == "return"
              and 17 <= it.xyz[0] <= 33 and not 6 - 1 < it.xyz[1] < 28 + 1]
    assert around and all(z == m.transit_z for _, _, z in around)  # past the tower's ends, at the transit altitude
    items = read_back("plan", done.paths, m.frame, m.ground_z)
    assert inspected(city, expand_items(items, m.frame, city.start_pose)) == inspected(city, plan.poses)


def test_plan_route_says_why_a_route_over_the_maximum_altitude_is_refused(tmp_path):
    """A tower cut by --max-height 120 stands to the 130 m ceiling with cells up to it, so the route climbs over
    the mission's 120 m: the refusal says that, and what to change (it used to suggest --safety-radius and
    --min-altitude, which change nothing here)."""
    city = {"name": "cut_tower", "size": [30, 30, 130], "cell": [1, 2], "start": [2.5, 2.5, 0.5],
            "origin_lonlat": [-0.0005, 51.4779],
            "buildings": [{"footprint": [[12, 12], [18, 12], [18, 18], [12, 18]], "height": 130, "clipped": True}]}
    (tmp_path / "c.json").write_text(json.dumps(city))
    run = tool("plan_route.py", "--city", tmp_path / "c.json", "--out", tmp_path / "p", "--safety-radius", "1",
               "--min-altitude", "1", "--mission", "plan", "--no-export", "--no-env-replay")
    last = run.stderr.strip().splitlines()[-1]
    assert run.returncode == 1 and "the mission was refused" in last, run.stderr
    assert "climbs to 128.5 m above take-off, over the mission's maximum altitude 120 m" in last
    assert "--max-height" in last and "--safety-radius" not in last.split("(the route climbs")[1]


def test_plan_route_refusal_names_an_option_that_exists(files):
    """plan_route has no --force-unsafe: its refusal points to tools/export_mission.py with the route it wrote."""
    out = files / "plan_force"
    run = tool("plan_route.py", "--city", files / "town.json", "--out", out, "--mission", "plan", "--no-export",
               "--no-env-replay", "--safety-radius", "0", "--min-altitude", "0")  # the paper's lattice: refused
    last = run.stderr.strip().splitlines()[-1]
    assert run.returncode == 1 and f"pass --force-unsafe to tools/export_mission.py --route {out / 'route.csv'}" in last
    forced = tool("export_mission.py", "--city", files / "town.json", "--route", out / "route.csv", "--format", "plan",
                  "--out", out / "m.plan", "--force-unsafe")
    assert forced.returncode == 0, forced.stderr


def test_plan_route_says_that_the_minimum_altitude_counts_from_a_roof_take_off(tmp_path):
    """Taking off from a 6 m roof with --min-altitude 1, no pose below 7 m is allowed and the walls under it
    cannot be seen: the note says that the altitude counts from the take-off, not from the ground."""
    city = dict(TOWN, start=[10.5, 10.5, 6.5])
    (tmp_path / "roof.json").write_text(json.dumps(city))
    run = tool("plan_route.py", "--city", tmp_path / "roof.json", "--out", tmp_path / "p", "--safety-radius", "1",
               "--min-altitude", "1", "--no-export", "--no-env-replay")
    assert "cells cannot be seen" in run.stderr, run.stderr
    assert ("--min-altitude counts from the take-off, 6 m above the ground: the route keeps above 7 m" in run.stderr)
