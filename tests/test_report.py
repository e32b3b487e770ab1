"""Inspection report: geometry and data round trips, bad input through the CLI, and the page in headless Chromium."""

import base64
import gzip
import io
import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from taichi_city.city import city_from_dict
from taichi_city.export import CHECKER_SHADE, INSPECTED_RGB, MISSED_RGB, facade_quads
from taichi_city.facades import build_facade_cells
from taichi_city.report import (
    DIRECTION_SHADE,
    MOVES,
    ReportError,
    ReportRoute,
    encode_moves,
    replay_route_files,
    roof_instances,
    wall_instances,
    headless_chromium,
    missing_browser,
    open_report,
    write_report,
)
from taichi_city.routes import write_route_csv

ROOT = Path(__file__).resolve().parents[1]
CLI = ROOT / "tools" / "report.py"

CITY = {
    "name": "two_boxes", "size": [20, 20, 10], "cell": [1, 2], "start": [0.5, 0.5, 0.5],
    "buildings": [{"min": [5, 5, 0], "max": [9, 8, 4]}, {"min": [12, 11, 0], "max": [15, 14, 6]}],
}
OTHER_CITY = {**CITY, "name": "moved", "start": [19.5, 19.5, 0.5]}
ODD_CITY = {  # 2 x 2 m cells, an L-shape, odd heights and a step at x = 9: some cells do not fill their rectangle
    "name": "odd", "size": [24, 24, 12], "cell": [2, 2], "start": [0.5, 0.5, 0.5],
    "buildings": [{"boxes": [{"min": [4, 4, 0], "max": [9, 7, 5]}, {"min": [9, 4, 0], "max": [13, 7, 6]},
                             {"min": [4, 7, 0], "max": [7, 15, 5]}]},
                  {"min": [16, 15, 0], "max": [19, 20, 7]}],
}


def wall_poses():
    """Climb to k = 1, go 2.5 m south of building 0, face north and strafe along its south wall."""
    poses = [(0, 0, 0, 0), (0, 0, 1, 0), (0, 1, 1, 0), (0, 2, 1, 0)]
    poses += [(i, 2, 1, 0) for i in range(1, 5)]
    poses.append((4, 2, 1, 1))
    poses += [(i, 2, 1, 1) for i in range(5, 10)]
    return np.array(poses)


def unpack(p):
    raw = gzip.decompress(base64.b64decode(p["b64"]))
    return np.frombuffer(raw, dtype=np.dtype(p["dtype"]).newbyteorder("<"))


def page_data(path: Path) -> dict:
    text = path.read_text()
    m = re.search(r'<script type="application/json" id="report-data">(.*?)</script>', text, re.S)
    return json.loads(m.group(1))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("report")
    (d / "city.json").write_text(json.dumps(CITY))
    (d / "other.json").write_text(json.dumps(OTHER_CITY))
    write_route_csv(d / "wall.csv", wall_poses())
    write_route_csv(d / "tagged.csv", wall_poses(), city=city_from_dict(CITY))  # names its city
    (d / "empty.csv").write_text("step,x,y,z,yaw_deg\n")
    return d


# ------------------------------------------------------------------------------------------ geometry and data


@pytest.mark.parametrize("spec", [CITY, ODD_CITY], ids=["boxes", "odd_cells"])
def test_walls_and_roofs_cover_every_face_once(spec):
    city = city_from_dict(spec)
    grid = city.voxelize()
    cells = build_facade_cells(grid, city.cell)
    walls = wall_instances(grid, cells)
    # rasterise the instances back into 1 m faces (corner, along axis) with their cell
    got = []
    for (x, y, z), (w, h, d, _), c in zip(walls["base"].astype(int), walls["shape"].astype(int), walls["cell"]):
        along_y = d in (0, 2)
        for a in range(w):
            for b in range(h):
                got.append((x, y + a, z + b, 1, c) if along_y else (x + a, y, z + b, 0, c))
    tris, tri_cell = facade_quads(grid, cells)
    base = tris[0::2, 0].astype(int)
    along_y = (tris[0::2, 1] - tris[0::2, 0])[:, 1] > 0.5
    want = [(*b, int(a), c) for b, a, c in zip(base.tolist(), along_y, tri_cell[0::2].tolist())]
    assert sorted(got) == sorted(want)
    assert len(walls["cell"]) < len(want)  # most cells are merged into one quad
    if spec is ODD_CITY:
        assert len(np.unique(walls["cell"])) < len(walls["cell"])  # and some are not
    roofs = roof_instances(grid)
    top = (grid >= 0) & np.concatenate([grid[:, :, 1:] < 0, np.ones(grid.shape[:2] + (1,), bool)], axis=2)
    assert roofs["shape"][:, 0].sum() == top.sum()
    for (x, y, z), (w, _, _, _), b in zip(roofs["base"].astype(int), roofs["shape"].astype(int), roofs["building"]):
        assert (grid[x : x + w, y, z - 1] == b).all() and top[x : x + w, y, z - 1].all()


def test_moves_decode_to_the_poses():
    poses = wall_poses()
    moves = encode_moves(poses, "wall")
    decoded = [poses[0]]
    for m in moves:  # what the page does
        p = decoded[-1] + MOVES[m]
        p[3] %= 4
        decoded.append(p)
    assert np.array_equal(np.array(decoded), poses)
    jump = poses.copy()
    jump[5:, 0] += 3
    with pytest.raises(ReportError, match="row 5 .* not one lattice move"):
        encode_moves(jump, "jump")


def test_report_data_round_trip(files, tmp_path):
    city = city_from_dict(CITY)
    (route,) = replay_route_files(city, [files / "wall.csv"])
    assert 0 < route.inspected_step.max() < len(route.poses)
    # a rollout's cell per step gives the same route as the replay
    step_cells = np.full(len(route.poses) - 1, -1)
    hit = route.inspected_step >= 0
    step_cells[route.inspected_step[hit] - 1] = np.flatnonzero(hit)
    again = ReportRoute.from_step_cells("rollout", route.poses, step_cells, city.cells.n)
    assert np.array_equal(again.inspected_step, route.inspected_step)

    summary = write_report(tmp_path / "r.html", city, [route, again], lower_bound=None, speed_m_s=2.0)
    data = page_data(tmp_path / "r.html")
    assert summary.bytes == (tmp_path / "r.html").stat().st_size
    assert data["city"]["cells"] == city.cells.n and data["lower_bound_m"] is None
    r = data["routes"][0]
    assert np.array_equal(unpack(r["cell_step"]), route.inspected_step)
    assert np.array_equal(unpack(r["moves"]), encode_moves(route.poses, "wall"))
    assert r["path_length_m"] == float(np.abs(np.diff(route.poses[:, :3], axis=0)).sum())
    assert r["inspected"] == r["photos"] == int(hit.sum()) and r["gap"] is None
    assert r["flight_time_s"] == r["path_length_m"] / 2.0
    assert np.array_equal(unpack(data["cell_building"]), city.cells.building)
    assert data["routes"][0]["colour"] != data["routes"][1]["colour"]


def test_write_report_refuses_bad_routes(tmp_path):
    city = city_from_dict(CITY)
    n = city.cells.n
    good = ReportRoute("ok", wall_poses(), np.full(n, -1))
    with pytest.raises(ReportError, match="only 1 pose"):
        write_report(tmp_path / "r.html", city, [ReportRoute("short", wall_poses()[:1], np.full(n, -1))], lower_bound=None)
    with pytest.raises(ReportError, match="another city"):
        write_report(tmp_path / "r.html", city, [ReportRoute("big", wall_poses(), np.full(n + 3, -1))], lower_bound=None)
    with pytest.raises(ReportError, match="another city"):
        moved = wall_poses()
        moved[0] = (19, 19, 0, 0)
        write_report(tmp_path / "r.html", city, [ReportRoute("moved", moved, np.full(n, -1))], lower_bound=None)
    with pytest.raises(OSError, match="does not exist"):
        write_report(tmp_path / "nowhere" / "r.html", city, [good], lower_bound=None)
    assert not list(tmp_path.iterdir())  # nothing half-written


# ------------------------------------------------------------------------------------------ CLI, bad input


def run_cli(*args, timeout=120):
    return subprocess.run([sys.executable, str(CLI), *map(str, args)], capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("case", ["other_city", "tagged_other_city", "empty_route", "unwritable", "a_folder",
                                  "folder_missing"])
def test_cli_bad_input_one_line(files, case):
    city, route, out = files / "city.json", files / "wall.csv", files / "out.html"
    expect = {
        "other_city": ("starts at", dict(city=files / "other.json")),
        "tagged_other_city": ("was flown in city 'two_boxes'", dict(city=files / "other.json", route=files / "tagged.csv")),
        "empty_route": ("no poses after the header", dict(route=files / "empty.csv")),
        "unwritable": ("cannot write in /proc", dict(out=Path("/proc/report.html"))),  # no new files there, even for root
        "a_folder": ("is a folder", dict(out=files)),
        "folder_missing": ("does not exist", dict(out=files / "missing" / "r.html")),
    }[case]
    kw = {"city": city, "route": route, "out": out, **expect[1]}
    res = run_cli("--city", kw["city"], "--route", kw["route"], "--out", kw["out"])
    lines = [ln for ln in res.stderr.splitlines() if ln.strip() and not ln.startswith("[Taichi]")]
    assert res.returncode == 2, res.stderr
    assert len(lines) == 1 and lines[0].startswith("report: error: ") and expect[0] in lines[0], res.stderr
    assert "Traceback" not in res.stderr


def test_plan_route_writes_a_report(files, tmp_path):
    res = subprocess.run([sys.executable, str(ROOT / "tools" / "plan_route.py"), "--city", str(files / "city.json"),
                          "--out", str(tmp_path / "plan"), "--no-export", "--no-env-replay", "--report",
                          str(tmp_path / "plan" / "report.html")], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    data = page_data(tmp_path / "plan" / "report.html")
    (r,) = data["routes"]
    assert r["coverage"] == 1.0 and r["gap"] is not None and data["lower_bound_m"] > 0
    assert r["path_length_m"] == json.loads((tmp_path / "plan" / "summary.json").read_text())["path_length_m"]


def test_camera_routes_are_replayed_under_their_camera(files, tmp_path):
    """A camera sweep's route: `--inspection auto` reads the camera plan_route recorded beside it and counts
    what the camera saw (all of it), `--inspection paper` the forward ray's one cell per pose (a fraction)."""
    from taichi_city.config import EnvConfig
    from taichi_city.report import planned_rule

    out = tmp_path / "cam"
    plan = subprocess.run([sys.executable, str(ROOT / "tools" / "plan_route.py"), "--city", str(files / "city.json"),
                           "--out", str(out), "--inspection", "camera", "--camera.max-range-m", "12", "--no-export",
                           "--no-env-replay"], capture_output=True, text=True, timeout=120)
    assert plan.returncode == 0, plan.stderr
    rule = planned_rule(out / "route.csv")
    assert rule.inspection == "camera" and rule.camera.max_range_m == 12
    assert planned_rule(files / "wall.csv") is None  # no summary.json beside it
    city = city_from_dict(CITY)
    cam, paper = replay_route_files(city, [out / "route.csv"] * 2, rules=[rule, EnvConfig()])
    assert (cam.inspected_step >= 0).all() and (paper.inspected_step >= 0).mean() < 0.5
    assert cam.notes["inspection"].startswith("camera (84 deg") and paper.notes["inspection"].startswith("paper")
    res = run_cli("--city", files / "city.json", "--route", out / "route.csv", "--out", tmp_path / "r.html")
    assert res.returncode == 0, res.stderr
    assert f"coverage 100.0 % ({city.cells.n} / {city.cells.n} cells)" in res.stdout
    assert "inspection rule camera (84 deg, 4000 x 3000 px, 2-12 m" in res.stdout
    assert page_data(tmp_path / "r.html")["lower_bound_m"] is None  # the bound is the paper rule's
    res = run_cli("--city", files / "city.json", "--route", out / "route.csv", "--out", tmp_path / "p.html",
                  "--inspection", "camera", "--camera.pitch-deg", "95")
    assert res.returncode == 2 and res.stderr.strip().splitlines()[-1].startswith("report: error: camera pitch_deg")


# ------------------------------------------------------------------------------------------ the page in a browser


def palette(base):
    """The colours a wall of `base` can have on the page (unlit: checker x direction shade)."""
    return np.array([[round(c * s * d) for c in base] for s in (1.0, CHECKER_SHADE) for d in DIRECTION_SHADE])


def count_colour(img, colours, tol=3):
    near = np.zeros(img.shape[:2], bool)
    for c in colours:
        near |= (np.abs(img.astype(int) - c) <= tol).all(axis=2)
    return int(near.sum())


@pytest.fixture(scope="module")
def browser():
    reason = missing_browser()
    if reason:
        pytest.skip(reason)
    with headless_chromium(1200, 800) as driver:  # the flags tools/report.py --screenshot uses
        yield driver


def screenshot(driver):
    from PIL import Image

    time.sleep(0.3)  # let the compositor show the last frame
    return np.asarray(Image.open(io.BytesIO(driver.get_screenshot_as_png())).convert("RGB"))


@pytest.mark.browser
def test_report_in_headless_chromium(files, browser, tmp_path):
    out = tmp_path / "report.html"
    res = run_cli("--city", files / "city.json", "--route", files / "wall.csv", "--out", out)
    assert res.returncode == 0, res.stderr
    assert "coverage" in res.stdout and str(out) in res.stdout
    open_report(browser, out)  # fails on any console error

    img = screenshot(browser)
    canvas = browser.execute_script("const r = document.querySelector('canvas').getBoundingClientRect();"
                                    "return [r.left, r.top, r.width, r.height];")
    x, y, w, h = (int(round(v)) for v in canvas)
    view = img[y : y + h, x : x + w]
    not_white = (view < 245).any(axis=2).mean()
    assert not_white > 0.05, f"the 3D view is nearly blank ({not_white:.1%} of it drawn)"
    inspected, missed = count_colour(view, palette(INSPECTED_RGB)), count_colour(view, palette(MISSED_RGB))
    assert inspected > 200 and missed > 200, (inspected, missed)

    # the page's own figures match the CLI's; the building table has a row per building
    data = page_data(out)
    assert browser.execute_script("return document.querySelectorAll('#buildings tbody tr').length") == 2
    label = browser.execute_script("return document.getElementById('time-label').textContent")
    shown = float(re.search(r"coverage ([0-9.]+) %", label).group(1))
    assert abs(shown - 100 * data["routes"][0]["coverage"]) <= 0.051, label

    # the slider at the take-off: nothing inspected yet; a building picked in the table is highlighted
    browser.execute_script("window.report.setTime(0)")
    img0 = screenshot(browser)[y : y + h, x : x + w]
    assert count_colour(img0, palette(INSPECTED_RGB)) < 20 < count_colour(img0, palette(MISSED_RGB))
    browser.execute_script("window.report.setTime(1e9); document.querySelectorAll('#buildings tbody tr')[1].click()")
    img1 = screenshot(browser)[y : y + h, x : x + w]
    assert browser.execute_script("return window.report.state.selected") == 1
    assert count_colour(img1, palette(INSPECTED_RGB)) < inspected / 4  # building 0 (all the green) is faded
    # a click on building 1 in the view picks it (and again clears it)
    from selenium.webdriver.common.action_chains import ActionChains

    browser.execute_script("window.report.select(-1)")
    cx, cy = browser.execute_script("return window.report.screenOf(13.5, 12.5, 6)")  # building 1's roof centre
    canvas_el = browser.find_element("css selector", "canvas")
    ActionChains(browser).move_to_element_with_offset(canvas_el, cx - x - w / 2, cy - y - h / 2).click().perform()
    assert browser.execute_script("return window.report.state.selected") == 1
    browser.execute_script("window.report.view('top')")
    screenshot(browser)
    errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    assert not errors, errors


# ------------------------------------------------------------------------------------------ 8 headings


def diagonal_poses():
    """8 headings in CITY: climb, turn to 45 degrees, three diagonal moves, turn to 0 and one move along x,
    turn to -45 degrees and one diagonal move, a blocked move (the row repeated)."""
    poses = [(0, 0, 0, 0), (0, 0, 1, 0), (0, 0, 1, 1)] + [(n, n, 1, 1) for n in range(1, 4)]
    poses += [(3, 3, 1, 0), (4, 3, 1, 0), (4, 3, 1, 7), (5, 2, 1, 7), (5, 2, 1, 7)]
    return np.array(poses)


def test_eight_heading_routes_decode_with_their_move_table():
    from taichi_city.report import moves_table, report_data

    city = city_from_dict(CITY)
    poses = diagonal_poses()
    route = ReportRoute("diagonal", poses, np.full(city.cells.n, -1), headings=8)
    data, (fig,) = report_data(city, [route], lower_bound=10)
    r = data["routes"][0]
    assert r["headings"] == 8 and r["moves_table"] == moves_table(8).tolist() and len(r["moves_table"]) == 13
    decoded = [poses[0]]
    for m in unpack(r["moves"]):  # what the page does with a route's own table
        p = decoded[-1] + np.array(r["moves_table"][m])
        p[3] %= 8
        decoded.append(p)
    assert np.array_equal(np.array(decoded), poses)
    assert fig["path_length_m"] == pytest.approx(1 + 4 * np.sqrt(2) + 1) and fig["turns"] == 3
    with pytest.raises(ReportError, match=r"row 3 .* not one lattice move or one 90 degree turn"):
        encode_moves(poses, "diagonal")  # read as 4 headings: yaw index 1 -> 1 is no turn, (1, 1) no move
    four, _ = report_data(city, [ReportRoute("wall", wall_poses(), np.full(city.cells.n, -1))], lower_bound=None)
    assert four["routes"][0]["headings"] == 4 and "moves_table" not in four["routes"][0]
    assert four["moves_table"] == MOVES.tolist()


def test_the_lower_bound_is_of_the_routes_headings(tmp_path):
    from taichi_city.report import compute_lower_bound

    city = city_from_dict(CITY)
    four, eight = compute_lower_bound(city, 4), compute_lower_bound(city, 8)
    assert 0 < eight.total_m <= four.total_m  # diagonal moves shorten the travel; an H = 4 route flies at 8 too
    routes = [ReportRoute("wall", wall_poses(), np.full(city.cells.n, -1))]
    assert write_report(tmp_path / "four.html", city, routes).lower_bound_m == int(four.total_m)
    routes.append(ReportRoute("diagonal", diagonal_poses(), np.full(city.cells.n, -1), headings=8))
    assert write_report(tmp_path / "both.html", city, routes).lower_bound_m == int(eight.total_m)
    # each route's gap is to its own world's bound, whichever routes share the page
    assert routes[0].lower_bound_m == four.total_m and routes[1].lower_bound_m == eight.total_m
    from taichi_city.report import route_figures
    from taichi_city.routes import path_length_m

    done = ReportRoute("wall", wall_poses(), np.ones(city.cells.n, dtype=np.int64), lower_bound_m=four.total_m)
    fig = route_figures(done, city.cells.n, int(eight.total_m), 5.0, 0.0)
    assert fig["gap"] == pytest.approx(path_length_m(done.poses) / four.total_m - 1)
    # turning time per 90 degrees: an 8-heading route's 45-degree turns count half
    from taichi_city.routes import turn_count

    diag = ReportRoute("diagonal", diagonal_poses(), np.full(city.cells.n, -1), headings=8)
    fig8 = route_figures(diag, city.cells.n, None, 1.0, 2.0)
    assert fig8["flight_time_s"] == pytest.approx(path_length_m(diag.poses) + turn_count(diag.poses, 8) * 2.0 / 2)


@pytest.mark.browser
def test_eight_heading_route_in_headless_chromium(browser, tmp_path):
    city = city_from_dict(CITY)
    poses = diagonal_poses()
    out = tmp_path / "diagonal.html"
    write_report(out, city, [ReportRoute("diagonal", poses, np.full(city.cells.n, -1), headings=8)], lower_bound=None)
    open_report(browser, out)
    for t in (2, 5, 7, 9, len(poses) - 1):
        browser.execute_script(f"window.report.setTime({t})")
        time.sleep(0.2)  # the frame that turns the drone
        got = browser.execute_script(f"return window.report.pose(0, {t})")
        assert got["pose"] == poses[t].tolist()
        assert got["flown"] == pytest.approx(float(np.hypot(*np.diff(poses[: t + 1, :2], axis=0).T).sum()
                                                   + np.abs(np.diff(poses[: t + 1, 2])).sum()))
        assert got["drone_yaw"] == pytest.approx(poses[t, 3] * np.pi / 4)
    errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    assert not errors, errors


def test_cli_says_why_a_route_planned_under_safety_limits_is_short_of_100(files, tmp_path):
    """A route planned with --min-altitude 2 cannot see the lowest row of cells: the report's figures say
    coverage under 100 %, and a note beside them says how many cells no allowed pose sees (from the summary.json
    plan_route wrote), instead of leaving the user to wonder."""
    out = tmp_path / "high"
    plan = subprocess.run([sys.executable, str(ROOT / "tools" / "plan_route.py"), "--city", str(files / "city.json"),
                           "--out", str(out), "--min-altitude", "2", "--no-export", "--no-env-replay"],
                          capture_output=True, text=True, timeout=120)
    unseeable = json.loads((out / "summary.json").read_text())["unseeable_cells"]
    assert plan.returncode == 0 and unseeable > 0, plan.stderr
    res = run_cli("--city", files / "city.json", "--route", out / "route.csv", "--out", tmp_path / "r.html",
                  "--no-lower-bound")
    assert res.returncode == 0, res.stderr
    n = city_from_dict(CITY).cells.n
    assert (f"note: route: {unseeable:,} of the {n:,} cells cannot be seen from any pose plan_route allowed under "
            f"its minimum altitude 2 m") in res.stdout
    other = run_cli("--city", files / "city.json", "--route", files / "wall.csv", "--out", tmp_path / "w.html",
                    "--no-lower-bound")
    assert other.returncode == 0 and "note:" not in other.stdout  # no summary.json beside it
