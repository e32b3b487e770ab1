"""Bad input files, run as a user would: `python -m taichi_city check FILE` (and the route readers).

Each case asserts the exit status, one line naming the file and the field or line, no traceback, and that
it stays within a memory limit (RLIMIT_AS in the child) and a time limit, so a regression fails here
instead of taking the machine down. `python tests/test_bad_input_files.py DIR` writes the scale cases
(the README's timings) into DIR.
"""

from __future__ import annotations

import json
import math
import resource
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MEMORY_LIMIT_BYTES = 3 * 2**30
"""Address space of a checked child (numpy, shapely, and torch for a manifest, fit inside)."""
TIME_LIMIT_S = 60
SCALE_TIME_LIMIT_S = 30
"""A valid city at the scale of issue 14 item 2 must check within this (README, Reliability: the timings)."""


def city(buildings: list, size=(60, 50, 40), **top) -> dict:
    return {"name": "bad", "size": list(size), "cell": [1, 2], "start": [0.5, 0.5, 0.5], "buildings": buildings} | top


SQUARE = {"footprint": [[10, 10], [20, 10], [20, 20], [10, 20]], "height": 8}


# ------------------------------------------------------------------------------------------ scale cases


def ring_points(n: int, cx: float = 500, cy: float = 500, r: float = 400) -> list[list[float]]:
    """A regular n-gon, valid and convex: the self-intersection test's worst case for an n x n method."""
    return [[round(cx + r * math.cos(2 * math.pi * k / n), 3), round(cy + r * math.sin(2 * math.pi * k / n), 3)]
            for k in range(n)]


def scale_cases() -> dict[str, dict]:
    """Valid cities that quadratic validation could not check in time (issue 14, item 2)."""
    n_boxes, n_row = 40_000, 20_000
    return {
        "ring_10000_points": city([{"footprint": ring_points(10_000), "height": 8}], size=(1000, 1000, 12)),
        # One building of 40,000 unit boxes in a north-south strip: all share their x range.
        "boxes_40000_one_building": city([{"boxes": [{"min": [2, 2 + k, 0], "max": [3, 3 + k, 2 + k % 5]}
                                                     for k in range(n_boxes)]}], size=(5, n_boxes + 4, 10)),
        "buildings_20000_north_south": city([{"min": [2, 2 + 3 * k, 0], "max": [4, 4 + 3 * k, 3]}
                                             for k in range(n_row)], size=(6, 3 * n_row + 4, 5)),
        "buildings_20000_east_west": city([{"min": [2 + 3 * k, 2, 0], "max": [4 + 3 * k, 4, 3]}
                                           for k in range(n_row)], size=(3 * n_row + 4, 6, 5)),
        # Terraced houses: footprints that touch their neighbours, rasterised one by one.
        "footprints_20000_terraced": city([{"footprint": [[2, y], [4, y], [4, y + 2], [2, y + 2]], "height": 3}
                                           for y in range(2, 2 + 2 * n_row, 2)], size=(6, 2 * n_row + 4, 5)),
    }


def write_cases(folder: Path, cases: dict[str, dict | str | bytes]) -> dict[str, Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, data in cases.items():
        path = folder / f"{name}.json"
        if isinstance(data, bytes):
            path.write_bytes(data)
        else:
            path.write_text(data if isinstance(data, str) else json.dumps(data))
        paths[name] = path
    return paths


def limit_memory() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT_BYTES, MEMORY_LIMIT_BYTES))


def run_cli(*args: str, timeout: float = TIME_LIMIT_S) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "taichi_city", *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=timeout, preexec_fn=limit_memory)


# ------------------------------------------------------------------------------------------ bad cities

GOOD = city([SQUARE])
DIGITS_300 = "7" * 300


def raw_city(building_json: str, size: str = "[60, 50, 40]") -> str:
    """A city file whose one building is the JSON text given (for literals json.dumps never writes)."""
    return ('{"name": "bad", "size": %s, "cell": [1, 2], "start": [0.5, 0.5, 0.5], "buildings": [%s]}'
            % (size, building_json))


def zigzag(n: int) -> list[list[float]]:
    """n points whose last edge crosses the others: a self-intersecting ring of n points."""
    top = [[10 + 900 * k / n, 10 + (k % 2) * 5] for k in range(n - 2)]
    return top + [[10, 900], [910, 5]]


BAD_CITIES: dict[str, tuple[dict | str | bytes, str]] = {
    # name: (file content, what the one error line must contain after the file name)
    "footprint_1e9": (city([{"footprint": [[10, 10], [1e9, 10], [10, 1e9]]}]),
                      "buildings[0].footprint: outside the field along x"),
    "footprint_negative": (city([{"footprint": [[-1e9, 10], [20, 10], [20, 20]]}]),
                           "buildings[0].footprint: outside the field along x"),
    "field_too_large": (city([SQUARE], size=(100_000, 100_000, 100)), "size: [100000, 100000, 100] is"),
    "field_hundreds_of_digits": (raw_city(json.dumps(SQUARE), f"[{DIGITS_300}, 50, 40]"),
                                 "size: must hold numbers from -1,000,000,000 to 1,000,000,000, got 7777"),
    "corner_hundreds_of_digits": (raw_city(f'{{"min": [2, 2, 0], "max": [{DIGITS_300}, 9, 5]}}'),
                                  "buildings[0].max: must hold numbers from -1,000,000,000 to"),
    "height_hundreds_of_digits": (raw_city(f'{{"footprint": [[10, 10], [20, 10], [20, 20]], "height": {DIGITS_300}}}'),
                                  "buildings[0].height: 7777"),
    "integer_of_5000_digits": (raw_city(f'{{"min": [2, 2, 0], "max": [{"9" * 5000}, 9, 5]}}'), "not usable JSON"),
    "height_nan": (raw_city('{"footprint": [[10, 10], [20, 10], [20, 20]], "height": NaN}'),
                   "buildings[0].height: must be a whole number of metres, at least 1, got nan"),
    "height_infinity": (raw_city('{"footprint": [[10, 10], [20, 10], [20, 20]], "height": Infinity}'),
                        "buildings[0].height: must be a whole number"),
    "height_minus_infinity": (raw_city('{"footprint": [[10, 10], [20, 10], [20, 20]], "height": -Infinity}'),
                              "buildings[0].height: must be a whole number"),
    "height_1e400": (raw_city('{"footprint": [[10, 10], [20, 10], [20, 20]], "height": 1e400}'),
                     "buildings[0].height: must be a whole number"),
    "bottom_nan": (raw_city('{"footprint": [[10, 10], [20, 10], [20, 20]], "height": 8, "bottom": NaN}'),
                   "buildings[0].bottom: must be a whole number"),
    "bottom_at_top": (city([{**SQUARE, "bottom": 8}]), "buildings[0].bottom: must be a whole number of metres "
                                                       "from 0 to below the height 8, got 8"),
    "point_nan": (raw_city('{"footprint": [[10, 10], [NaN, 10], [20, 20]]}'),
                  "buildings[0].footprint[1]: must hold finite numbers"),
    "point_of_three": (city([{"footprint": [[10, 10], [20, 10, 3], [20, 20]]}]),
                       "buildings[0].footprint[1]: must be a list of 2 numbers"),
    "ring_10000_points_crossing": (city([{"footprint": zigzag(10_000)}], size=(1000, 1000, 12)),
                                   "buildings[0].footprint: crosses or touches itself (self-intersection at"),
    "too_many_points": (city([{"footprint": ring_points(100_001)}], size=(1000, 1000, 12)),
                        "buildings[0].footprint: 100,001 points with its holes, more than the 100,000"),
    "too_many_boxes": (city([{"boxes": [{"min": [2, 2, 0], "max": [3, 3, 1]}] * 100_001}]),
                       "buildings[0].boxes: 100,001 boxes, more than the 100,000"),
    "too_many_buildings": (city([{"min": [2, 2, 0], "max": [3, 3, 1]}] * 32_768), "buildings: 32768 buildings"),
    "holes_overlap": (city([{"footprint": [[10, 10], [30, 10], [30, 30], [10, 30]],
                             "holes": [[[12, 12], [20, 12], [20, 20], [12, 20]],
                                       [[15, 15], [25, 15], [25, 25], [15, 25]]]}]),
                      "buildings[0].holes: overlap each other or the footprint's outline"),
    "hole_outside": (city([{"footprint": [[10, 10], [20, 10], [20, 20], [10, 20]],
                            "holes": [[[15, 15], [25, 15], [25, 18]]]}]), "buildings[0].holes[0]: is not inside"),
    "deeply_nested": ("[" * 100_000 + "]" * 100_000, "not usable JSON: nested too deeply"),
    "nested_in_a_field": (raw_city(json.dumps(SQUARE)).replace('"cell": [1, 2]', '"cell": ' + "[" * 500 + "]" * 500),
                          "cell: must be a list of 2 numbers, got [[[...]]]"),
    "binary": (bytes(range(256)) * 4, "not UTF-8 text (byte 0x80 at offset 128)"),
    "latin1": (json.dumps(city([SQUARE], name="Zürich"), ensure_ascii=False).encode("latin-1"),
               "not UTF-8 text (byte 0xfc at offset"),
    "utf16": (json.dumps(GOOD).encode("utf-16"), "not UTF-8 text (byte 0xff at offset 0)"),
    "empty": ("", "not valid JSON (line 1, column 1"),
    "truncated": (json.dumps(GOOD)[:57], "not valid JSON"),
    "top_level_list": ("[1, 2, 3]", "top level: must be a JSON object"),
    "name_a_number": (city([SQUARE], name=5), "name: must be a string of 1 to 200 characters, got 5"),
    "name_of_a_million_characters": (city([SQUARE], name="x" * 1_000_000), "name: must be a string of 1 to 200 "
                                                                           "characters, got 'xxxxxxxxxxxxxxxxx"),
}
"""Every case of issue 14 items 1 to 3 for city files, and our own."""

GOOD_CITIES: dict[str, dict | str | bytes] = {
    "utf8_bom": b"\xef\xbb\xbf" + json.dumps(GOOD).encode(),
    "unicode_name": json.dumps(city([SQUARE], name="Zürich"), ensure_ascii=False).encode("utf-8"),
    "tower_above_podium": city([{**SQUARE, "height": 6}, {"footprint": [[12, 12], [18, 12], [18, 18], [12, 18]],
                                                         "bottom": 6, "height": 30}]),
}


def error_lines(res: subprocess.CompletedProcess) -> dict[str, str]:
    """stderr's `error: FILE: ...` lines by file stem; asserts there is no traceback and nothing else."""
    assert "Traceback" not in res.stderr, res.stderr[-3000:]
    lines = res.stderr.strip().splitlines()
    assert lines and lines[-1].endswith("files refused"), res.stderr[-3000:]
    out = {}
    for line in lines[:-1]:
        assert line.startswith("error: "), line
        path = line[len("error: "):].split(": ")[0]
        out[Path(path).stem] = line
    return out


@pytest.fixture(scope="module")
def checked_bad_cities(tmp_path_factory) -> tuple[subprocess.CompletedProcess, dict[str, Path], float]:
    """One `check` over every bad and good city file (it must go on after each failure), timed."""
    folder = tmp_path_factory.mktemp("bad_cities")
    paths = write_cases(folder, {k: v for k, (v, _) in BAD_CITIES.items()} | GOOD_CITIES)
    (folder / "a_folder.json").mkdir()
    with (folder / "huge_file.json").open("wb") as f:  # sparse: 65 MiB of nothing on disk
        f.truncate(65 * 2**20)
    t0 = time.perf_counter()
    res = run_cli("check", *map(str, paths.values()), str(folder / "a_folder.json"), str(folder / "missing.json"),
                  "/dev/zero", str(folder / "huge_file.json"))
    return res, paths, time.perf_counter() - t0


@pytest.mark.parametrize("case", sorted(BAD_CITIES))
def test_bad_city_file_is_refused_in_one_line(checked_bad_cities, case):
    res, paths, _ = checked_bad_cities
    errors = error_lines(res)
    assert case in errors, f"{case} was not refused: {res.stdout[-2000:]}"
    assert errors[case].startswith(f"error: {paths[case]}: {BAD_CITIES[case][1]}"), errors[case]
    assert len(errors[case]) < 400


def test_check_reports_every_file_and_goes_on(checked_bad_cities):
    res, paths, seconds = checked_bad_cities
    errors = error_lines(res)
    assert res.returncode == 1
    n_bad = len(BAD_CITIES) + 4
    assert res.stderr.strip().splitlines()[-1] == f"{n_bad} of {n_bad + len(GOOD_CITIES)} files refused"
    assert "Is a directory" in errors["a_folder"] and "No such file" in errors["missing"]
    assert "not a regular file" in errors["zero"] and "larger than 64 MiB" in errors["huge_file"]
    for name in GOOD_CITIES:  # read after the failures, and accepted
        assert f"{paths[name]}: 'bad', " in res.stdout or f"{paths[name]}: 'Zürich', " in res.stdout
    assert "2 buildings, " in res.stdout  # the tower on its podium
    assert seconds < TIME_LIMIT_S


@pytest.mark.parametrize("case", list(scale_cases()))
def test_large_valid_cities_check_in_seconds(tmp_path, case):
    path = write_cases(tmp_path, {case: scale_cases()[case]})[case]
    t0 = time.perf_counter()
    res = run_cli("check", str(path), timeout=SCALE_TIME_LIMIT_S)
    assert res.returncode == 0 and "Traceback" not in res.stderr, res.stderr[-2000:]
    assert time.perf_counter() - t0 < SCALE_TIME_LIMIT_S


def test_manifest_with_a_number_for_a_name_and_a_latin1_manifest(tmp_path):
    bad_name = tmp_path / "name.json"
    bad_name.write_text(json.dumps({"stages": [{"name": 5, "city": "cities/paper60.json"}]}))
    latin1 = tmp_path / "latin1.json"
    latin1.write_bytes(json.dumps({"stages": [{"name": "é", "city": "cities/paper60.json"}]},
                                  ensure_ascii=False).encode("latin-1"))
    res = run_cli("check", str(bad_name), str(latin1), "cities/curriculum/01_1_building.json")
    errors = error_lines(res)
    assert res.returncode == 1 and "1 buildings" in res.stdout
    assert errors["name"] == f"error: {bad_name}: stages[0].name: must be a non-empty string, got 5"
    assert errors["latin1"].startswith(f"error: {latin1}: not UTF-8 text (byte 0xe9")


def test_check_stays_within_the_documented_memory_per_voxel(tmp_path):
    from taichi_city.city import field_memory_bytes

    size = (1000, 500, 100)  # 50 M voxels: the grid dominates the interpreter
    path = tmp_path / "wide.json"
    path.write_text(json.dumps(city([{"min": [10, 10, 0], "max": [20, 20, 8]}], size=size)))
    # VmHWM is this process's own peak: ru_maxrss would carry the forking pytest process's size over exec
    probe = ("import runpy, sys; sys.argv = ['taichi_city', 'check', sys.argv[1]]\n"
             "try:\n    runpy.run_module('taichi_city', run_name='__main__')\nexcept SystemExit as e:\n"
             "    hwm = next(l for l in open('/proc/self/status') if l.startswith('VmHWM'))\n"
             "    print(int(hwm.split()[1]) * 1024, e.code)")
    res = subprocess.run([sys.executable, "-c", probe, str(path)], capture_output=True, text=True, cwd=ROOT,
                         timeout=TIME_LIMIT_S, preexec_fn=limit_memory)
    peak, code = res.stdout.split()[-2:]
    assert code == "0", res.stderr[-2000:]
    assert int(peak) < 1.25 * field_memory_bytes(size), f"{int(peak) / 2**20:.0f} MiB"


# ------------------------------------------------------------------------------------------ routes

ONE = ROOT / "cities" / "curriculum" / "01_1_building.json"
TWO = ROOT / "cities" / "curriculum" / "02_2_buildings.json"


def route_text(rows: list[str], header: str = "step,x,y,z,yaw_deg") -> str:
    return "\n".join([header, *rows]) + "\n"


START_ROWS = ["0,0.5,0.5,0.5,0", "1,1.5,0.5,0.5,0", "2,1.5,0.5,0.5,90"]

BAD_ROUTES: dict[str, tuple[str | bytes, str]] = {
    "step_skips": (route_text(["0,0.5,0.5,0.5,0", "2,1.5,0.5,0.5,0"]), "line 3: step 2, expected 1"),
    "step_not_a_count": (route_text(["0,0.5,0.5,0.5,0", "1.5,1.5,0.5,0.5,0"]), "line 3: step 1.5, expected 1"),
    "yaw_1e300": (route_text(["0,0.5,0.5,0.5,0", "1,0.5,0.5,0.5,1e300"]), "line 3: pose (0.5, 0.5, 0.5, 1e+300 deg)"),
    "yaw_450": (route_text(["0,0.5,0.5,0.5,0", "1,0.5,0.5,0.5,450"]), "line 3: pose (0.5, 0.5, 0.5, 450 deg)"),
    "yaw_45": (route_text(["0,0.5,0.5,0.5,0", "1,0.5,0.5,0.5,45"]), "line 3: pose (0.5, 0.5, 0.5, 45 deg) is not on"),
    "latin1": (route_text(START_ROWS).encode() + "3,1.5,0.5,0.5,90,é\n".encode("latin-1"),
               "line 5: not UTF-8 text (byte 0xe9)"),
    "binary": (bytes(range(256)), "line 2: not UTF-8 text (byte 0x80)"),  # byte 10 ends line 1
    "nul_byte": (route_text(START_ROWS).replace("1,1.5", "1,1\0.5"), "line 3: non-numeric or missing value"),
    "empty": ("", "empty file, expected the header"),
    "header_only": (route_text([]), "no poses after the header"),
    "missing_column": (route_text(["0,0.5,0.5,0.5"], "step,x,y,z"), "line 1: missing column(s) yaw_deg"),
    "huge_field": (route_text(["0,0.5,0.5,0.5,0", "1," + "1" * 200_000 + ",0.5,0.5,0"]), "line 3: not a CSV row"),
    "jump": (route_text(["0,0.5,0.5,0.5,0", "1,5.5,0.5,0.5,0"]), "line 3: from (0.5, 0.5, 0.5) m, yaw 0 deg"),
}


@pytest.fixture(scope="module")
def route_files(tmp_path_factory) -> dict[str, Path]:
    from taichi_city.city import load_city
    from taichi_city.routes import read_route_csv, write_route_csv

    folder = tmp_path_factory.mktemp("routes")
    paths = {}
    for name, (text, _) in BAD_ROUTES.items():
        paths[name] = folder / f"{name}.csv"
        paths[name].write_bytes(text if isinstance(text, bytes) else text.encode())
    old = folder / "old.csv"
    old.write_text(route_text(START_ROWS))
    poses = read_route_csv(old)
    write_route_csv(folder / "tagged.csv", poses, city=load_city(ONE))
    write_route_csv(folder / "other_city.csv", poses, city=load_city(TWO))
    (folder / "bom.csv").write_bytes(b"\xef\xbb\xbf" + old.read_bytes())
    (folder / "a_folder.csv").mkdir()
    return paths | {p.stem: p for p in folder.iterdir() if p.stem not in paths}


def test_bad_routes_are_refused_with_the_line(route_files):
    names = sorted(BAD_ROUTES) + ["a_folder", "other_city"]
    res = run_cli("check", "--city", str(ONE), *(str(route_files[n]) for n in names), str(route_files["bom"]),
                  str(route_files["old"]), str(route_files["tagged"]))
    errors = error_lines(res)
    assert res.returncode == 1 and sorted(errors) == sorted(names)
    for name, (_, message) in BAD_ROUTES.items():
        assert errors[name].startswith(f"error: {route_files[name]}: {message}"), errors[name]
    assert "not a regular file" in errors["a_folder"]
    assert "line 2: the route was flown in city 'paper60_2_buildings' (" in errors["other_city"]
    assert "pass --force" in errors["other_city"]
    assert f"{route_files['bom']}: route of 2 steps, 1 m, for 'paper60_1_building' (checked: the file names no city)" \
        in res.stdout  # the BOM is skipped, not read as part of the column name
    assert f"{route_files['old']}: route of 2 steps" in res.stdout
    assert f"{route_files['tagged']}: route of 2 steps, 1 m, for 'paper60_1_building'\n" in res.stdout


def test_route_of_another_city_with_force_warns_and_passes(route_files):
    res = run_cli("check", "--force", "--city", str(ONE), str(route_files["other_city"]))
    assert res.returncode == 0 and "Traceback" not in res.stderr
    assert "warning: " in res.stdout and "flown in city 'paper60_2_buildings'" in res.stdout
    res = run_cli("check", str(route_files["old"]))
    assert res.returncode == 1 and "pass --city" in error_lines(res)["old"]


def test_export_refuses_a_route_of_another_city(route_files, tmp_path):
    res = subprocess.run([sys.executable, "tools/export_coverage.py", "--city", str(ONE), "--route",
                          str(route_files["other_city"]), "--out", str(tmp_path / "out"), "--renderer", "none"],
                         capture_output=True, text=True, cwd=ROOT, timeout=TIME_LIMIT_S, preexec_fn=limit_memory)
    assert res.returncode != 0 and "Traceback" not in res.stderr, res.stderr[-2000:]
    assert "flown in city 'paper60_2_buildings'" in res.stderr and len(res.stderr.strip().splitlines()) == 1


# ------------------------------------------------------------------------------------------ writers and generator


def test_writers_refuse_a_symbolic_link(tmp_path):
    import numpy as np

    from taichi_city.city import city_from_dict
    from taichi_city.citygen import plot_city
    from taichi_city.routes import RouteError, write_route_csv

    precious = tmp_path / "precious.txt"
    precious.write_text("keep me\n")
    link = tmp_path / "route.csv"
    link.symlink_to(precious)
    with pytest.raises(RouteError, match="is a symbolic link"):
        write_route_csv(link, np.array([[0, 0, 0, 0]]))
    png = tmp_path / "city.png"
    png.symlink_to(precious)
    with pytest.raises(OSError, match="is a symbolic link"):
        plot_city(city_from_dict(GOOD), png)
    assert precious.read_text() == "keep me\n"


@pytest.mark.parametrize("args, message", [
    (["--seed", "-1"], "seed must be at least 0, got -1"),
    (["--size", "100000", "100000", "100"], "the field: [100000, 100000, 100] is 1,000,000,000,000 voxels"),
    (["--style", "clustered", "--clusters", "1000000000"], "1 to 32767 clusters"),
    (["--style", "clustered", "--spread", "inf"], "a finite spread above 0"),
])
def test_generator_refuses_bad_parameters_before_any_work(tmp_path, args, message):
    res = subprocess.run([sys.executable, "tools/city_gen.py", *args, "-o", str(tmp_path / "c.json")],
                         capture_output=True, text=True, cwd=ROOT, timeout=TIME_LIMIT_S, preexec_fn=limit_memory)
    assert res.returncode != 0 and "Traceback" not in res.stderr, res.stderr[-2000:]
    assert message in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr


if __name__ == "__main__":
    for p in write_cases(Path(sys.argv[1]), scale_cases()).values():
        print(p)


def test_eight_heading_routes_are_checked_with_headings(tmp_path):
    """A route with a 45-degree turn and a diagonal move: `check --headings 8` and `check_route.py --headings 8`
    accept it (its length counts sqrt(2)); at the default 4 headings both refuse it in one line naming the row."""
    route = tmp_path / "diagonal.csv"
    route.write_text(route_text(["0,0.5,0.5,0.5,0", "1,0.5,0.5,0.5,45", "2,1.5,1.5,0.5,45", "3,1.5,1.5,0.5,0",
                                 "4,2.5,1.5,0.5,0"]))
    ok = run_cli("check", "--city", str(ONE), "--headings", "8", str(route))
    assert ok.returncode == 0, ok.stderr
    assert f"{route}: route of 4 steps, 2.4 m, for 'paper60_1_building'" in ok.stdout
    four = run_cli("check", "--city", str(ONE), str(route))
    assert four.returncode == 1 and "line 3" in error_lines(four)["diagonal"] and "--headings 8" in four.stderr
    tool = [sys.executable, str(ROOT / "tools" / "check_route.py"), "--city", str(ONE), "--route", str(route)]
    flown = subprocess.run(tool + ["--headings", "8"], capture_output=True, text=True, cwd=ROOT, timeout=TIME_LIMIT_S)
    assert flown.returncode in (0, 1) and "Traceback" not in flown.stderr, flown.stderr
    assert "paper60_1_building" in flown.stdout
    refused = subprocess.run(tool, capture_output=True, text=True, cwd=ROOT, timeout=TIME_LIMIT_S)
    assert refused.returncode == 2 and "check_route: error:" in refused.stderr and "--headings 8" in refused.stderr
