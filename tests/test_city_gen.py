"""The city generator, the footprint extension of the city format and the bundled cities."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from taichi_city.city import EDGE_MARGIN_M, EMPTY, Building, CityError, Footprint, city_from_dict, load_city
from taichi_city.citygen import (
    CURRICULUM_COUNTS,
    CityGenError,
    LayoutParams,
    curriculum_stages,
    dumps_rows,
    generate_city,
)
from taichi_city.facades import build_facade_cells

ROOT = Path(__file__).resolve().parents[1]
TOOL = ROOT / "tools" / "city_gen.py"
MANIFESTS = ("curriculum_paper.json", "train_mix.json", "train_mix_wide.json")
CITY_FILES = sorted(p for p in (ROOT / "cities").rglob("*.json") if p.name not in MANIFESTS)


def run_tool(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(TOOL), *args], capture_output=True, text=True, cwd=ROOT, timeout=120)


def footprint_rects(data: dict) -> np.ndarray:
    """(n, 4) x0, y0, x1, y1 of each building's boxes together."""
    city = city_from_dict(data)
    return np.array([[*b.bounds().min[:2], *b.bounds().max[:2]] for b in city.buildings])


def small_city(buildings: list[dict], size=(40, 30, 20)) -> dict:
    return {"name": "t", "size": list(size), "cell": [1, 2], "start": [0.5, 0.5, 0.5], "buildings": buildings}


# ------------------------------------------------------------------------------------------ generator


def test_cli_same_seed_same_bytes_and_png(tmp_path):
    args = ["-n", "20", "--size", "120", "100", "20", "--name", "x", "--shapes", "box", "L"]
    a, b, c = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "c.json"
    for out, seed in ((a, "7"), (b, "7"), (c, "8")):
        r = run_tool(*args, "--seed", seed, "-o", str(out))
        assert r.returncode == 0, r.stderr
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()
    assert a.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(load_city(a).buildings) == 20


@pytest.mark.parametrize("style", ["uniform", "grid", "clustered"])
def test_gap_and_margin_hold(style):
    params = LayoutParams(n_buildings=40, size=(160, 150, 30), seed=3, style=style, gap=4, margin=6,
                          width=(3, 12), depth=(3, 9), height=(2, 25), shapes=("box", "L", "U", "courtyard"),
                          block=20, street=5, clusters=3, spread=20.0)
    data = generate_city(params)
    r = footprint_rects(data)
    assert len(r) == 40
    assert r[:, :2].min() >= 6 and (r[:, 2] <= 160 - 6).all() and (r[:, 3] <= 150 - 6).all()
    for i, j in itertools.combinations(range(len(r)), 2):
        gap_x = max(r[j, 0] - r[i, 2], r[i, 0] - r[j, 2])
        gap_y = max(r[j, 1] - r[i, 3], r[i, 1] - r[j, 3])
        assert max(gap_x, gap_y) >= 4, (i, j)
    heights = [b.bounds().max[2] for b in city_from_dict(data).buildings]
    assert 2 <= min(heights) and max(heights) <= 25


def test_grid_style_leaves_streets_empty():
    params = LayoutParams(n_buildings=16, size=(70, 70, 12), style="grid", gap=2, margin=5, width=(4, 8),
                          depth=(4, 8), block=12, street=3)
    grid = city_from_dict(generate_city(params)).voxelize()
    occupied = (grid != EMPTY).any(axis=2)
    street = (np.arange(70) - 5) % 15 >= 12
    assert not occupied[street, :].any() and not occupied[:, street].any()


def test_dense_grid_fills_every_block_exactly():
    params = LayoutParams(n_buildings=9, size=(49, 49, 10), style="grid", gap=3, margin=5, width=(11, 11),
                          depth=(11, 11), block=11, street=3)
    r = footprint_rects(generate_city(params))
    assert sorted(map(tuple, r[:, :2])) == [(x, y) for x in (5, 19, 33) for y in (5, 19, 33)]


def test_shapes_are_unions_of_boxes():
    for shape, inside_free in (("courtyard", True), ("U", None), ("L", None)):
        params = LayoutParams(n_buildings=1, size=(40, 40, 10), width=(12, 12), depth=(12, 12), shapes=(shape,))
        data = generate_city(params)
        assert "boxes" in data["buildings"][0]
        city = city_from_dict(data)
        cols = (city.voxelize() != EMPTY).any(axis=2)
        x0, y0, _ = city.buildings[0].bounds().min
        assert 0 < cols.sum() < 144
        if inside_free:
            assert not cols[x0 + 6, y0 + 6]


def test_impossible_request_fails_with_count_and_no_traceback(tmp_path):
    out = tmp_path / "full.json"
    r = run_tool("-n", "500", "--size", "60", "60", "20", "-o", str(out))
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr
    assert "only " in lines[0] and " of 500 buildings fitted" in lines[0]
    assert not out.exists()
    fitted = int(lines[0].split("only ")[1].split()[0])
    assert 0 < fitted < 500
    with pytest.raises(CityGenError, match=f"only {fitted} of 500"):
        generate_city(LayoutParams(n_buildings=500, size=(60, 60, 20)))


@pytest.mark.parametrize("args, message", [
    (["--height", "30", "--size", "50", "50", "30"], "at least 31 m tall"),
    (["--gap", "0"], "gap must be at least 1"),
    (["--shapes", "U", "--width", "2", "3"], "at least 3 m"),
    (["--style", "grid", "--block", "8"], "do not fit in 8 m blocks"),
    (["--width", "1", "2", "3"], "one value or MIN MAX"),
])
def test_bad_options_fail_cleanly(tmp_path, args, message):
    r = run_tool(*args, "-o", str(tmp_path / "x.json"))
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert message in r.stderr


def test_help_explains_every_option():
    r = run_tool("--help")
    assert r.returncode == 0
    for opt in ("--from-geojson", "--curriculum-from", "--plot", "--out", "--buildings", "--size", "--seed",
                "--style", "--gap", "--margin", "--width", "--depth", "--height", "--shapes", "--block",
                "--street", "--clusters", "--spread", "--start", "--cell", "--default-height", "--headroom",
                "--stage-dir", "--no-png", "--name"):
        assert opt in r.stdout
    assert "(default: None)" not in r.stdout
    assert "the output file's stem)" in r.stdout


def test_unwritable_output_fails_in_one_line(tmp_path):
    (tmp_path / "file").write_text("")
    r = run_tool("-n", "3", "-o", str(tmp_path / "file" / "city.json"))
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "file" in r.stderr


def test_large_request_shows_progress(capsys):
    params = LayoutParams(n_buildings=1000, size=(700, 700, 12), width=(4, 4), depth=(4, 4), gap=2)
    assert len(generate_city(params, progress=True)["buildings"]) == 1000
    assert "placing" in capsys.readouterr().err


def test_start_is_never_built_on():
    params = LayoutParams(n_buildings=30, size=(40, 40, 10), width=(3, 3), depth=(3, 3), gap=1, margin=1,
                          start=(20.5, 20.5, 0.5))
    grid = city_from_dict(generate_city(params)).voxelize()
    assert grid[20, 20, 0] == EMPTY


# ------------------------------------------------------------------------------------------ footprints


def test_footprint_voxels_are_the_centres_inside_minus_holes():
    fp = Footprint(((2, 2), (12, 2), (12, 12), (2, 12)), (((5, 5), (8, 5), (8, 8), (5, 8)),), 6)
    city = city_from_dict(small_city([{"footprint": [list(p) for p in fp.outer],
                                       "holes": [[list(p) for p in fp.holes[0]]], "height": 6}]))
    grid = city.voxelize()
    cols = grid[:, :, 0] == 0
    assert cols.sum() == 100 - 9 and not cols[6, 6] and cols[2, 2] and not cols[12, 2]
    assert (grid[cols][:, :6] == 0).all() and (grid[:, :, 6] == EMPTY).all() and (grid[2, 2, :6] == 0).all()
    # A turned square: every voxel centre inside the polygon, none outside.
    c, s = np.cos(0.5), np.sin(0.5)
    ring = [(20 + c * u - s * v, 15 + s * u + c * v) for u, v in ((-5, -5), (5, -5), (5, 5), (-5, 5))]
    cols = Footprint(tuple(ring)).columns()
    centres = cols + 0.5 - np.array([20, 15])
    u, v = (centres @ np.array([[c, -s], [s, c]])).T
    assert (np.abs(u) <= 5).all() and (np.abs(v) <= 5).all() and abs(len(cols) - 100) <= 12


def test_footprint_round_trips_through_json():
    data = small_city([
        {"footprint": [[2, 2], [12.5, 2], [12.5, 12], [2, 12]], "holes": [[[5, 5], [8, 5], [8, 8]]], "height": 5},
        {"boxes": [{"min": [20, 2, 0], "max": [30, 4, 3]}, {"min": [20, 2, 0], "max": [22, 10, 3]}]},
    ])
    city = city_from_dict(data)
    again = city_from_dict(json.loads(json.dumps(city.to_json())))
    assert again == city
    assert city.buildings[0].footprint is not None and city.buildings[1].footprint is None
    assert city.to_json()["buildings"][0]["footprint"][1] == [12.5, 2]


def test_touching_footprints_share_a_wall_without_facade_cells():
    left = {"footprint": [[2, 2], [12, 2], [12, 12], [2, 12]], "height": 8}
    right = {"footprint": [[12, 2], [22, 2], [22, 12], [12, 12]], "height": 8}
    apart = {"footprint": [[14, 2], [24, 2], [24, 12], [14, 12]], "height": 8}
    touching = city_from_dict(small_city([left, right]))
    separate = city_from_dict(small_city([left, apart]))
    grid = touching.voxelize()
    assert grid[11, 5, 0] == 0 and grid[12, 5, 0] == 1
    cells_t = build_facade_cells(grid, touching.cell)
    cells_s = build_facade_cells(separate.voxelize(), separate.cell)
    assert cells_s.n == 2 * 160
    # The shared wall is 10 m wide and 8 m tall: 2 x 10 x 4 cells fewer, and none faces the other building.
    assert cells_t.n == 2 * 160 - 2 * 40
    east_of_left = (cells_t.building == 0) & (cells_t.direction == 0)
    west_of_right = (cells_t.building == 1) & (cells_t.direction == 2)
    assert not east_of_left.any() and not west_of_right.any()


@pytest.mark.parametrize("building, message", [
    ({"footprint": [[11, 2], [20, 2], [20, 12], [11, 12]]}, "shares voxels with building 0"),
    ({"min": [12, 2, 0], "max": [20, 12, 5]}, "overlaps or touches building 0"),
    ({"footprint": [[14, 2], [20, 12], [20, 2], [14, 12]]}, "crosses or touches itself"),
    ({"footprint": [[14, 2], [20, 2]]}, "at least 3"),
    ({"footprint": [[14, 2], [20, 2], [20, 12], [14, 12]], "holes": [[[1, 1], [16, 4], [16, 6]]]}, "not inside"),
    ({"footprint": [[14, 2], [20, 2], [20, 12], [14, 12]], "height": 19.5}, "whole number"),
    ({"footprint": [[14, 2], [20, 2], [20, 12], [14, 12]], "height": 20.0}, "ceiling"),
    ({"footprint": [[14.1, 2.1], [14.2, 2.1], [14.2, 2.2]]}, "covers no voxel centre"),
    ({"footprint": [[14, 0], [20, 0], [20, 12], [14, 12]]}, "closer than 1 m to its edge along y"),
    ({"footprint": [[14, 2], [20, 2], [20, "a"]]}, "must hold numbers"),
    ({"footprint": [[14, 2], [20, 2], [20, 12]], "roof": "flat"}, "unknown key(s) roof"),
])
def test_bad_footprints_are_refused(building, message):
    first = {"footprint": [[2, 2], [12, 2], [12, 12], [2, 12]]}
    with pytest.raises(CityError, match=message.replace("(", r"\(").replace(")", r"\)")) as e:
        city_from_dict(small_city([first, building]))
    assert e.value.building == 1
    assert str(e.value).startswith("<city>: buildings[1].")


def test_parts_above_the_ground_voxelise_and_their_vertical_faces_are_cells():
    podium = {"footprint": [[2, 2], [12, 2], [12, 12], [2, 12]], "height": 6}
    tower = {"footprint": [[4, 4], [8, 4], [8, 8], [4, 8]], "bottom": 6, "height": 14}  # on the podium
    floating = {"min": [20, 2, 4], "max": [24, 6, 8]}  # a box starting 4 m up
    city = city_from_dict(small_city([podium, tower, floating]))
    grid = city.grid
    assert (grid[4:8, 4:8, 6:14] == 1).all() and (grid[4:8, 4:8, :6] == 0).all() and (grid[:, :, 14:] == EMPTY).all()
    assert (grid[20:24, 2:6, :4] == EMPTY).all() and (grid[20:24, 2:6, 4:8] == 2).all()
    cells = city.cells
    # Podium 10 x 10 x 6: 4 x 10 x 3 rows; tower 4 x 4 from 6 to 14 m: 4 x 4 x 4 rows (rows 3..6);
    # floating box 4 x 4 from 4 to 8 m: 4 x 4 x 2 rows. No cell for an underside or a roof.
    assert list(cells.count) == [120, 64, 32]
    assert set(cells.row[cells.building == 1].tolist()) == {3, 4, 5, 6}
    assert set(cells.row[cells.building == 2].tolist()) == {2, 3}
    assert (cells.normal[:, 2] == 0).all()
    again = city_from_dict(json.loads(json.dumps(city.to_json())))
    assert again == city and city.to_json()["buildings"][1]["bottom"] == 6
    assert "bottom" not in city.to_json()["buildings"][0]  # default 0 left out: older files stay byte for byte


@pytest.mark.parametrize("bottom, message", [
    (8, "below the height 8"), (9, "below the height 8"), (-1, "from 0"), (1.5, "whole number"),
    (float("nan"), "whole number"), (True, "whole number"), ("2", "whole number"),
])
def test_bad_bottom_is_refused_in_one_message(bottom, message):
    first = {"footprint": [[2, 2], [12, 2], [12, 12], [2, 12]]}
    bad = {"footprint": [[14, 2], [20, 2], [20, 12], [14, 12]], "bottom": bottom, "height": 8}
    with pytest.raises(CityError, match=message) as e:
        city_from_dict(small_city([first, bad]))
    assert str(e.value).startswith("<city>: buildings[1].bottom: ") and e.value.building == 1


def test_grid_and_cells_are_built_once_and_read_only():
    city = city_from_dict(small_city([{"min": [3, 3, 0], "max": [8, 8, 4]}]))
    assert city.grid is city.grid and city.cells is city.cells
    assert (city.grid == city.voxelize()).all()
    assert city.cells.n == build_facade_cells(city.voxelize(), city.cell).n
    with pytest.raises(ValueError):
        city.grid[0, 0, 0] = 0
    with pytest.raises(ValueError):
        city.cells.centre[0] = 0


def test_footprint_buildings_keep_the_building_api():
    b = Building.from_footprint(Footprint(((2, 2), (10, 2), (10, 4), (4, 4), (4, 10), (2, 10)), height=7))
    assert b.bounds().min == (2, 2, 0) and b.bounds().max == (10, 10, 7)
    assert sum((x.max[0] - x.min[0]) * (x.max[1] - x.min[1]) for x in b.boxes) == 8 * 2 + 2 * 6


# ------------------------------------------------------------------------------------------ bundled cities


@pytest.mark.parametrize("path", CITY_FILES, ids=lambda p: str(p.relative_to(ROOT)))
def test_bundled_city_loads_with_headroom_and_png(path):
    city = load_city(path)
    tallest = max(b.bounds().max[2] for b in city.buildings)
    assert city.size[2] >= tallest + EDGE_MARGIN_M
    assert path.with_suffix(".png").is_file()


def test_evaluation_cities_are_demanding():
    ev = ROOT / "cities" / "eval"
    heights = [b.bounds().max[2] for b in load_city(ev / "mixed_heights.json").buildings]
    assert min(heights) <= 6 and max(heights) >= 36 and min(heights) >= 4 and max(heights) <= 40
    assert len(load_city(ev / "district300.json").buildings) == 300
    shapes = load_city(ev / "shapes.json")
    assert all(len(b.boxes) > 1 for b in shapes.buildings)
    downtown = load_city(ev / "downtown_grid.json")
    r = np.array([[*b.bounds().min[:2], *b.bounds().max[:2]] for b in downtown.buildings])
    gaps = {int(g) for g in np.diff(np.unique(r[:, 0])) - 12}
    assert len(downtown.buildings) == 100 and gaps == {3}


def test_curriculum_manifest_grows_to_paper60():
    manifest = json.loads((ROOT / "cities" / "curriculum_paper.json").read_text())
    stages = manifest["stages"]
    assert [s["name"] for s in stages] == ["three_walls"] + [
        f"{n}_building" + ("s" if n > 1 else "") for n in CURRICULUM_COUNTS]
    assert stages[-1]["city"] == "cities/paper60.json"
    cities = [load_city(ROOT / s["city"]) for s in stages]
    for s, city in zip(stages, cities):
        assert list(city.size) == s["size"] and len(city.buildings) == s["buildings"]
    assert [len(c.buildings) for c in cities[1:]] == list(CURRICULUM_COUNTS)
    for small, big in zip(cities[1:], cities[2:]):
        assert set(small.buildings) <= set(big.buildings)
        assert all(a <= b for a, b in zip(small.size, big.size))
    # Three walls: inside stage 1's building, three of its four outer walls exposed.
    walls, house = cities[0].voxelize(), cities[1].voxelize()
    assert ((walls != EMPTY) <= (house != EMPTY)).all()
    cells = build_facade_cells(walls, cities[0].cell)
    b = cities[1].buildings[0].bounds()
    outer = {0: cells.plane == b.max[0] - 1, 1: cells.plane == b.max[1] - 1, 2: cells.plane == b.min[0],
             3: cells.plane == b.min[1]}
    per_dir = [int(((cells.direction == d) & outer[d]).sum()) for d in range(4)]
    assert per_dir[0] == per_dir[1] == per_dir[3] == 40 and per_dir[2] == 2 * 4  # west: two 1 m wall ends


def test_bundled_curriculum_is_what_the_generator_writes():
    paper = load_city(ROOT / "cities" / "paper60.json")
    for k, (name, city) in enumerate(curriculum_stages(paper)[:-1]):
        path = ROOT / "cities" / "curriculum" / f"{k:02d}_{name}.json"
        assert path.read_text() == dumps_rows(city.to_json())


EVAL_CITY_COMMANDS = {
    "boxes60": "-n 60 --seed 7",
    "downtown_grid": "-n 100 --size 187 187 48 --style grid --block 12 --street 3 --gap 3 --width 12 --depth 12 "
                     "--height 10 40 --margin 20 --seed 1",
    "mixed_heights": "-n 80 --size 340 390 48 --width 8 20 --depth 8 20 --height 4 40 --gap 3 --margin 10 --seed 1",
    "district300": "-n 300 --size 600 600 32 --style clustered --clusters 8 --spread 40 --width 8 16 --depth 8 16 "
                   "--height 6 24 --gap 4 --margin 10 --seed 2",
    "shapes": "-n 40 --size 340 390 32 --shapes L U courtyard --width 12 24 --depth 12 24 --height 8 20 --gap 3 "
              "--margin 10 --seed 3",
}
"""The `tools/city_gen.py` options of each bundled evaluation city (the name is the output file's stem)."""

TRAIN_MIX_COMMANDS = {
    "heights10": "-n 10 --size 140 140 48 --width 8 20 --depth 8 20 --height 4 40 --seed 11",
    "grid16": "-n 16 --size 100 100 48 --style grid --block 12 --street 6 --width 12 --depth 12 --height 10 40 "
              "--margin 15 --seed 12",
    "shapes10": "-n 10 --size 160 160 32 --shapes box L U courtyard --width 10 24 --depth 10 24 --height 6 24 --seed 13",
    "boxes20": "-n 20 --size 220 220 40 --seed 14",
    "clustered10": "-n 10 --size 160 160 40 --style clustered --clusters 2 --spread 20 --width 8 16 --depth 8 16 "
                   "--height 4 30 --seed 15",
    "towers6": "-n 6 --size 120 120 48 --width 8 14 --depth 8 14 --height 20 40 --seed 16",
    "heights20a": "-n 20 --size 200 200 48 --width 8 20 --depth 8 20 --height 4 40 --gap 3 --seed 21",
    "heights20b": "-n 20 --size 200 200 48 --width 8 20 --depth 8 20 --height 4 40 --gap 3 --seed 22",
    "heights30": "-n 30 --size 240 240 48 --width 8 20 --depth 8 20 --height 4 40 --gap 3 --seed 23",
    "shapes15": "-n 15 --size 200 200 32 --shapes L U courtyard --width 12 24 --depth 12 24 --height 8 20 --gap 3 "
                "--seed 24",
    "grid25": "-n 25 --size 100 100 48 --style grid --block 12 --street 3 --gap 3 --width 12 --depth 12 --height 10 40 "
              "--margin 10 --seed 25",
}
"""The same for the generalisation training cities in cities/train_mix/ (the first six: train_mix.json;
all of them: train_mix_wide.json)."""

REGENERATED = {f"eval/{k}": v for k, v in EVAL_CITY_COMMANDS.items()} | {
    f"train_mix/{k}": v for k, v in TRAIN_MIX_COMMANDS.items()}


@pytest.mark.parametrize("name", list(REGENERATED))
def test_bundled_generated_cities_regenerate_byte_for_byte(tmp_path, name):
    out = tmp_path / f"{name.split('/')[-1]}.json"  # the file name is the city's name
    r = run_tool(*REGENERATED[name].split(), "--no-png", "-o", str(out))
    assert r.returncode == 0, r.stderr
    assert out.read_bytes() == (ROOT / "cities" / f"{name}.json").read_bytes()


@pytest.mark.parametrize("manifest, count", [("train_mix.json", 6), ("train_mix_wide.json", 11)])
def test_train_mix_manifests_list_their_cities_and_no_evaluation_city(manifest, count):
    stages = json.loads((ROOT / "cities" / manifest).read_text())["stages"]
    assert len(stages) == 1 and len(set(stages[0]["cities"])) == count
    assert set(stages[0]["cities"]) <= {f"cities/train_mix/{k}.json" for k in TRAIN_MIX_COMMANDS}
    def layout(path):
        city = load_city(path)
        return city.size, frozenset(city.buildings)

    eval_layouts = {layout(p) for p in (ROOT / "cities" / "eval").glob("*.json")}
    assert not any(layout(ROOT / c) in eval_layouts for c in stages[0]["cities"])
    assert list(TRAIN_MIX_COMMANDS)[:6] == [Path(c).stem for c in json.loads(
        (ROOT / "cities" / "train_mix.json").read_text())["stages"][0]["cities"]]


def test_plot_only_mode(tmp_path):
    src = tmp_path / "one.json"
    src.write_text(json.dumps(small_city([{"min": [3, 3, 0], "max": [8, 8, 4]}])))
    r = run_tool("--plot", str(src))
    assert r.returncode == 0, r.stderr
    assert src.with_suffix(".png").is_file()
