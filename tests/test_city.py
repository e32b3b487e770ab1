"""City loader: every bad input is refused with a message naming the file, building and field."""

import copy
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from taichi_city.city import EMPTY, MAX_VOXELS, CityError, load_city
from taichi_city.facades import build_facade_cells

GOOD = {
    "name": "two",
    "size": [30, 20, 12],
    "cell": [1, 2],
    "start": [0.5, 0.5, 0.5],
    "buildings": [{"min": [2, 2, 0], "max": [12, 12, 8]}, {"min": [15, 3, 0], "max": [20, 9, 5]}],
}


def write(tmp_path: Path, data, name="city.json") -> Path:
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


def edited(**changes):
    data = copy.deepcopy(GOOD)
    for key, value in changes.items():
        if value is None:
            del data[key]
        else:
            data[key] = value
    return data


def building(i, **changes):
    data = copy.deepcopy(GOOD)
    data["buildings"][i].update(changes)
    return data


BAD = {
    "missing key": (edited(cell=None), "top level", "missing key(s) cell"),
    "extra key": (edited(colour="red"), "top level", "unknown key(s) colour"),
    "size wrong type": (edited(size="big"), "size", "list of 3 numbers"),
    "size non-integer": (edited(size=[30.5, 20, 12]), "size", "whole metres"),
    "start NaN": (edited(start=[float("nan"), 0.5, 0.5]), "start", "finite"),
    "start not a voxel centre": (edited(start=[1.0, 0.5, 0.5]), "start", "voxel centre"),
    "start outside": (edited(start=[40.5, 0.5, 0.5]), "start", "outside the field"),
    "start inside a building": (edited(start=[5.5, 5.5, 0.5]), "start", "inside building 0"),
    "yaw not a right angle": (edited(start_yaw_deg=45), "start_yaw_deg", "multiple of 90"),
    "no buildings": (edited(buildings=[]), "buildings", "non-empty"),
    "building extra key": (building(1, roof="flat"), "buildings[1]", "unknown key(s) roof"),
    "building missing max": ({**GOOD, "buildings": [GOOD["buildings"][0], {"min": [15, 3, 0]}]},
                             "buildings[1]", "missing key(s) max"),
    "corner non-integer": (building(1, max=[20.5, 9, 5]), "buildings[1].max", "whole metres"),
    "corner bool": (building(0, min=[True, 2, 0]), "buildings[0].min", "numbers"),
    "corner NaN": (building(1, min=[float("nan"), 3, 0]), "buildings[1].min", "finite"),
    "empty box": (building(1, max=[15, 9, 5]), "buildings[1]", "empty or inverted along x"),
    "inverted box": (building(1, min=[15, 9, 0], max=[20, 3, 5]), "buildings[1]", "inverted along y"),
    "outside the field": (building(1, max=[31, 9, 5]), "buildings[1]", "outside the field"),
    "at the field edge": (building(0, min=[0, 2, 0]), "buildings[0]", "closer than 1 m"),
    "under the ground": (building(1, min=[15, 3, -1]), "buildings[1].min", "below the ground"),
    "at the ceiling": (building(1, max=[20, 9, 12]), "buildings[1].max", "ceiling"),
    "overlap": (building(1, min=[10, 3, 0]), "buildings[1]", "overlaps or touches building 0"),
    "touching": (building(1, min=[12, 3, 0]), "buildings[1]", "overlaps or touches building 0"),
    "too large": (edited(size=[100000, 100000, 100]), "size", f"limit {MAX_VOXELS:,}"),
    "union box bad": ({**GOOD, "buildings": [{"boxes": [{"min": [2, 2, 0], "max": [2, 5, 3]}]}]},
                      "buildings[0].boxes[0]", "empty or inverted"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_city_is_refused_with_a_clear_message(tmp_path, case):
    data, where, problem = BAD[case]
    path = write(tmp_path, data)
    with pytest.raises(CityError) as err:
        load_city(path)
    message = str(err.value)
    assert message.startswith(str(path)), message
    assert f": {where}" in message and problem in message, message


def test_not_json_and_missing_file(tmp_path):
    with pytest.raises(CityError, match="not valid JSON"):
        load_city(write(tmp_path, "{oops"))
    with pytest.raises(CityError, match="cannot read"):
        load_city(tmp_path / "nope.json")


def test_good_city_voxelises_and_counts_cells(tmp_path):
    city = load_city(write(tmp_path, GOOD))
    grid = city.voxelize()
    assert grid.shape == (30, 20, 12)
    assert (grid == 0).sum() == 10 * 10 * 8 and (grid == 1).sum() == 5 * 6 * 5
    assert grid[2, 2, 0] == 0 and grid[1, 2, 0] == EMPTY and grid[12, 2, 0] == EMPTY
    cells = build_facade_cells(grid, city.cell)
    # 10 x 10 x 8 box: 4 faces x 10 columns x 4 rows; 5 x 6 x 5 box: (5 + 6) x 2 columns x 3 rows.
    assert list(cells.count) == [160, 66]
    assert cells.n == 226


def test_paper60_has_the_papers_160_cells_per_building():
    city = load_city("cities/paper60.json")
    cells = build_facade_cells(city.voxelize(), city.cell)
    assert len(city.buildings) == 60 and city.size == (340, 390, 40)
    assert (cells.count == 160).all()
    # 40 cells per wall of 1 m x 2 m: 10 columns x 4 rows per direction.
    for d in range(4):
        assert ((cells.direction == d) & (cells.building == 0)).sum() == 40


def test_cli_refuses_a_bad_file_without_traceback(tmp_path):
    path = write(tmp_path, building(1, min=[12, 3, 0]))
    res = subprocess.run([sys.executable, "-m", "taichi_city", "check", str(path)], capture_output=True, text=True)
    assert res.returncode == 1
    assert "Traceback" not in res.stderr and "buildings[1]" in res.stderr
    ok = subprocess.run([sys.executable, "-m", "taichi_city", "check", "cities/paper60.json"],
                        capture_output=True, text=True)
    assert ok.returncode == 0 and "9600 facade cells" in ok.stdout


def test_cli_checks_every_file_and_manifests(tmp_path):
    manifest = write(tmp_path, {"name": "m", "stages": [{"name": "s", "city": "cities/paper60.json",
                                                          "size": [340, 390, 41]}]}, "manifest.json")
    files = [str(manifest), "cities/curriculum_paper.json", "cities/paper60.json"]
    res = subprocess.run([sys.executable, "-m", "taichi_city", "check", *files], capture_output=True, text=True)
    assert res.returncode == 1 and "Traceback" not in res.stderr
    assert "stages[0].size: [340, 390, 41] but cities/paper60.json is [340, 390, 40]" in res.stderr
    assert "1 of 3 files refused" in res.stderr
    assert "8 stages" in res.stdout and "9600 facade cells" in res.stdout


def test_cli_checks_multi_city_stages(tmp_path):
    bad = write(tmp_path, {"stages": [{"name": "mix", "cities": ["cities/paper60.json", "cities/nope.json"]}]},
                "bad.json")
    files = [str(bad), "cities/train_mix.json"]
    res = subprocess.run([sys.executable, "-m", "taichi_city", "check", *files], capture_output=True, text=True)
    assert res.returncode == 1 and "Traceback" not in res.stderr
    assert "nope.json" in res.stderr and "1 of 2 files refused" in res.stderr
    assert "train_mix.json: curriculum manifest, 1 stages: mixed" in res.stdout


def test_content_hash_names_the_geometry_not_the_labels(tmp_path):
    city = load_city(write(tmp_path, GOOD))
    renamed = load_city(write(tmp_path, edited(name="other", description="notes"), "b.json"))
    moved = load_city(write(tmp_path, building(1, max=[21, 9, 5]), "c.json"))
    assert len(city.content_hash) == 12 and int(city.content_hash, 16) >= 0
    assert city.content_hash == renamed.content_hash != moved.content_hash


def test_route_names_its_city_and_old_readers_still_read_it(tmp_path):
    import csv

    from taichi_city.routes import RouteError, read_route, read_route_csv, write_route_csv

    city, other = load_city(write(tmp_path, GOOD)), load_city(write(tmp_path, building(1, max=[21, 9, 5]), "o.json"))
    poses = np.array([city.start_pose, (1, 0, 0, 0), (1, 0, 0, 1)])
    path = tmp_path / "route.csv"
    write_route_csv(path, poses, extra={"note": np.array(["a", "b", "c"])}, city=city)
    rows = list(csv.reader(path.open()))
    assert rows[0] == ["step", "x", "y", "z", "yaw_deg", "city", "city_hash", "note"]
    assert rows[1][5:] == ["two", city.content_hash, "a"] and rows[2][5:] == ["", "", "b"]
    route = read_route(path)
    assert (route.poses == poses).all() and (route.city_name, route.city_hash) == ("two", city.content_hash)
    assert (read_route_csv(path, city=city) == poses).all()
    with pytest.raises(RouteError, match=r"line 2: the route was flown in city 'two' \(.*pass --force"):
        read_route_csv(path, city=other)
    with pytest.warns(UserWarning, match="flown in city 'two'"):
        read_route_csv(path, city=other, force=True)
