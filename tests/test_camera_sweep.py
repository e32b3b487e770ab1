"""The camera sweep (its geometry, full coverage replayed in the Taichi env under the camera rule), the
CLIs under the camera (plan_route, export, a few PPO iterations) and their one-line refusals."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from taichi_city.city import city_from_dict
from taichi_city.config import CameraConfig, EnvConfig
from taichi_city.env import InspectionEnv
from taichi_city.planners import plan_route
from taichi_city.planners.camera_sweep import SweepGeometry, loop_altitudes, plan_camera_sweep
from taichi_city.routes import poses_to_actions

ROOT = Path(__file__).resolve().parents[1]

DISTRICT = {"name": "district", "size": [40, 34, 16], "cell": [1, 2], "start": [1.5, 1.5, 0.5],
            "buildings": [{"min": [6, 6, 0], "max": [14, 12, 11]}, {"min": [22, 6, 0], "max": [30, 16, 6]},
                          {"boxes": [{"min": [8, 20, 0], "max": [18, 26, 9]}, {"min": [18, 20, 0], "max": [22, 29, 5]}]}]}
"""Three buildings (one an L of two boxes of different heights), 6 m or more apart."""


def test_geometry_of_the_issue_camera():
    geo = SweepGeometry.of(CameraConfig())
    # 2 mm/px within 4.44 m; from 3.5 m the 30-degree incidence bounds the patch to a 2.02 m radius
    assert (geo.standoff, geo.distance_m, geo.spacing_m) == (4, 3.5, 3)
    assert geo.half_height_m == pytest.approx(np.sqrt((3.5 * np.tan(np.radians(30))) ** 2 - 0.25))
    assert SweepGeometry.of(CameraConfig(), overlap=0.0).spacing_m == 3
    assert SweepGeometry.of(CameraConfig(), overlap=0.6).spacing_m == 1
    assert loop_altitudes(1.0, 9.0, geo, 15) == [2, 5, 8]  # layers: centres 2.5, 5.5, 8.5 m see rows 1..9
    with pytest.raises(ValueError, match="overlap"):
        SweepGeometry.of(CameraConfig(), overlap=1.0)


@pytest.mark.parametrize("pitch", [0.0, 20.0, -30.0, 45.0])
def test_geometry_band_follows_the_pitch_as_the_view_rule_does(pitch):
    """The band the sweep plans with is the one the camera rule sees from the standoff: cells 0.5 m to the side
    of the point in front of the drone are in view just inside it and out of view just outside it (a pitched
    camera sees an off-centre band; the sweep used to assume a level one)."""
    from taichi_city.camera import in_view

    cam = CameraConfig(pitch_deg=pitch)
    geo = SweepGeometry.of(cam)
    d, lo, hi = geo.distance_m, geo.band_lo_m, geo.band_hi_m
    normal = np.array([[-1.0, 0.0, 0.0]], np.float32)  # a wall facing the camera at yaw 0 (+x)

    def seen(a, b):
        return bool(in_view(cam, np.array([[d, a, b]], np.float32), normal, np.zeros(3, np.float32), 0)[0])

    for b in np.linspace(lo + 1e-3, hi - 1e-3, 7):
        assert seen(0.5, b) and seen(-0.5, b), (pitch, b)
    assert not seen(0.5, hi + 0.02) and not seen(0.5, lo - 0.02)
    if pitch == 0:
        assert lo == pytest.approx(-hi)
    else:  # pitched up the band moves up, down it moves down
        assert np.sign(lo + hi) == np.sign(pitch)
    assert geo.spacing_m == max(1, int(np.floor((hi - lo) * 0.8 + 1e-9)))


@pytest.mark.parametrize("pitch", [20.0, -30.0])
def test_pitched_camera_loops_see_their_band(pitch, monkeypatch):
    """With a pitched camera every cell is seen by the loops themselves (none left for a direct visit), as with a
    level one: the loops are spaced and placed for the band the pitched camera sees. Before, the sweep planned
    the level band and visited about 100 cells one by one afterwards (the route 1.3-2.2x longer)."""
    from taichi_city.planners import camera_sweep

    visits = []
    orig = camera_sweep._visit
    monkeypatch.setattr(camera_sweep, "_visit", lambda rb, free, c: (visits.append(c), orig(rb, free, c))[1])
    city = city_from_dict(DISTRICT)
    cfg = EnvConfig(inspection="camera", camera=CameraConfig(pitch_deg=pitch))
    plan = plan_camera_sweep(city, cfg)
    assert not plan.unreachable and visits == []
    assert replay_coverage(city, plan, cfg) == 1.0


def replay_coverage(city, plan, cfg) -> float:
    env = InspectionEnv(city, 1, cfg, building_order=plan.order)
    steps = env.replay_steps(poses_to_actions(city, plan.poses))
    return float((steps >= 0).mean())


def test_camera_sweep_inspects_everything_with_fewer_loops_than_the_paper_sweep():
    city = city_from_dict(DISTRICT)
    cfg = EnvConfig(inspection="camera")
    plan = plan_camera_sweep(city, cfg)
    assert not plan.unreachable and plan.photos > 0
    assert replay_coverage(city, plan, cfg) == 1.0  # the env's rule, one building at a time, in the order
    paper = plan_route(city, "2opt")
    assert plan.path_length_m < 0.9 * paper.path_length_m
    rows = len(np.unique(city.cells.row))
    assert plan.loops < 3 * rows  # three buildings, one paper loop per row each


@pytest.mark.slow
def test_plan_route_camera_cli_and_export(tmp_path):
    city = tmp_path / "district.json"
    city.write_text(json.dumps(DISTRICT))
    out = tmp_path / "plan"
    r = subprocess.run([sys.executable, "tools/plan_route.py", "--city", str(city), "--out", str(out),
                        "--inspection", "camera", "--renderer", "none"], capture_output=True, text=True, cwd=ROOT,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    assert "camera sweep + 2opt" in r.stdout and "coverage 1.0000" in r.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["env_replay"]["coverage"] == 1.0 and summary["photos"] == summary["env_replay"]["photos"]
    assert summary["flight_time_s"] == pytest.approx(summary["path_length_m"] / 5.0, abs=0.1)
    cov = json.loads((out / "coverage.json").read_text())
    assert cov["camera"]["share_at_required_gsd"] == 1.0 and cov["camera"]["worst_gsd_mm"] <= 2.0
    header = (out / "coverage.ply").read_bytes().split(b"end_header")[0].decode()
    assert "property float gsd_mm" in header and "property float incidence_deg" in header


PAIR = {"name": "pair", "size": [40, 30, 12], "cell": [1, 2], "start": [1.5, 1.5, 0.5],
        "buildings": [{"min": [6, 8, 0], "max": [14, 16, 8]}, {"min": [18, 4, 0], "max": [26, 12, 6]}]}
"""Two buildings 4 m apart, staggered: sweeping one, the camera also sees a cell of the other's wall."""


def test_plan_route_photos_are_the_missions(tmp_path, capsys):
    """summary.json's `photos` (and the printed line) count what the env replay and the mission count, every cell
    in view; the sweep's own one-building count is `planner_photos`. Before, the summary gave the planner's count
    and the mission a few photo points more or fewer (sample_district: 1,783 against 1,786; kirchberg_iller
    1,923 against 1,916)."""
    sys.path.insert(0, str(ROOT / "tools"))
    import plan_route

    city = tmp_path / "pair.json"
    city.write_text(json.dumps(PAIR))
    out = tmp_path / "plan"
    assert plan_route.main(["--city", str(city), "--out", str(out), "--inspection", "camera", "--no-export"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["photos"] == summary["env_replay"]["photos"] > summary["planner_photos"]
    assert f"{summary['photos']:,} photos," in capsys.readouterr().out
    from taichi_city.mission import CameraViews, photo_rows
    from taichi_city.routes import read_route_csv

    c = city_from_dict(PAIR)
    poses = read_route_csv(out / "route.csv", c)
    cfg = EnvConfig(inspection="camera")
    assert int(photo_rows(c, poses, table=CameraViews(c, cfg)).sum()) == summary["photos"]  # the mission's points


def test_plan_route_report_takes_the_summarys_speed_and_the_cameras_pitch(tmp_path):
    """plan_route --report gives the flight time at the --speed of summary.json (it used to take the report's
    own 3 m/s, so the page and the summary disagreed), and the page names a pitched camera's pitch."""
    sys.path.insert(0, str(ROOT / "tools"))
    import plan_route

    from taichi_city.report import rule_name

    city = tmp_path / "pair.json"
    city.write_text(json.dumps(PAIR))
    out = tmp_path / "plan"
    assert plan_route.main(["--city", str(city), "--out", str(out), "--inspection", "camera", "--no-export",
                            "--speed", "4", "--camera.pitch-deg", "-10", "--report", str(out / "r.html")]) == 0
    page = (out / "r.html").read_text()
    data = json.loads(page.split('<script type="application/json" id="report-data">')[1].split("</script>")[0])
    assert data["speed_m_s"] == 4.0
    assert "pitch -10 deg" in rule_name(EnvConfig(inspection="camera", camera=CameraConfig(pitch_deg=-10)))
    assert "pitch" not in rule_name(EnvConfig(inspection="camera"))
    assert "pitch -10 deg" in page


@pytest.mark.parametrize("flags, message", [
    (["--camera.hfov-deg", "0"], "camera hfov_deg 0.0: the field of view must be between 0 and 180"),
    (["--camera.required-gsd-mm", "0.5"], "camera required_gsd_mm 0.5: this camera"),
    (["--overlap", "1"], "--overlap 1.0: must be in [0, 1)"),
])
def test_plan_route_refuses_a_bad_camera_in_one_line(tmp_path, flags, message):
    r = subprocess.run([sys.executable, "tools/plan_route.py", "--city", "cities/paper60.json", "--out",
                        str(tmp_path / "x"), "--inspection", "camera", *flags], capture_output=True, text=True,
                       cwd=ROOT, timeout=300)
    assert r.returncode == 2 and message in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


@pytest.mark.slow
def test_ppo_trains_a_few_iterations_under_the_camera(tmp_path):
    city = tmp_path / "tiny.json"
    city.write_text(json.dumps({"name": "tiny", "size": [12, 12, 6], "cell": [1, 2], "start": [0.5, 0.5, 0.5],
                                "buildings": [{"min": [4, 4, 0], "max": [8, 8, 4]}]}))
    r = subprocess.run([sys.executable, "agents/ppo_taichi.py", "--city", str(city), "--total-timesteps", "128",
                        "--num-envs", "4", "--num-steps", "16", "--num-minibatches", "2", "--hidden", "32",
                        "--no-progress", "--seed", "0", "--runs-dir", str(tmp_path / "runs"), "--inspection", "camera",
                        "--camera.min-range-m", "1.0", "--camera.required-gsd-mm", "None"],
                       capture_output=True, text=True, cwd=ROOT, timeout=900)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    (ckpt,) = (tmp_path / "runs").glob("*/checkpoint.pt")
    stored = torch.load(ckpt, weights_only=False)["env_config"]
    assert stored["inspection"] == "camera" and stored["camera"]["min_range_m"] == 1.0


@pytest.mark.slow
def test_bench_env_prints_the_camera_rows():
    import re

    r = subprocess.run([sys.executable, "tools/bench_env.py", "--city", "cities/curriculum/01_1_building.json",
                        "--envs", "4", "--seconds", "0.05", "--repeats", "1", "--profile-envs", "0", "--pool", "0",
                        "--warmup-steps", "5", "--reference-envs", "2", "--no-headings"], capture_output=True, text=True, cwd=ROOT,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    for kind in ("random", "route"):
        row = re.search(rf"{kind} \|\s+4 \|\s+([\d,]+) \|\s+([\d,]+) \|\s+([\d.]+)x \|\s+[\d.]+ KB\s*$", r.stdout, re.M)
        assert row and all(float(g.replace(",", "")) > 0 for g in row.groups()), r.stdout
    assert "camera route: the camera sweep's" in r.stdout
