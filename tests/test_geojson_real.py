"""The forgiving GeoJSON import on real OSM extracts (cities/geojson/) and on hand-made flawed files: each
problem is a note naming the feature, file-level problems are one line without a traceback."""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import shapely
from pyproj import Geod
from shapely.geometry import Polygon

from taichi_city.city import EMPTY, city_from_dict, load_city
from taichi_city.citygen import dumps_rows
from taichi_city.facades import build_facade_cells
from taichi_city.geojson import GeoJSONError, city_from_geojson, load_geojson, summarize

ROOT = Path(__file__).resolve().parents[1]
GEOJSON = ROOT / "cities" / "geojson"
EXTRACTS = ("helsinki_centre", "kotka", "kirchberg_iller", "west_oakland")
TOOL = ROOT / "tools" / "city_gen.py"

LON0, LAT0 = 24.94, 60.17
# Metres per degree here, from geodesics, to place test squares (the import itself uses LocalFrame).
M_PER_DEG_LAT = Geod(ellps="WGS84").inv(LON0, LAT0, LON0, LAT0 + 1e-3)[2] * 1e3
M_PER_DEG_LON = Geod(ellps="WGS84").inv(LON0, LAT0, LON0 + 1e-3, LAT0)[2] * 1e3


def rect(x: float, y: float, w: float, d: float) -> list[list[float]]:
    """A closed lon/lat ring of a w x d metre rectangle whose south-west corner is x, y metres from LON0, LAT0."""
    pts = [(x, y), (x + w, y), (x + w, y + d), (x, y + d), (x, y)]
    return [[LON0 + px / M_PER_DEG_LON, LAT0 + py / M_PER_DEG_LAT] for px, py in pts]


def feature(ring: list, fid: str, **props) -> dict:
    return {"type": "Feature", "id": fid, "properties": props, "geometry": {"type": "Polygon", "coordinates": [ring]}}


def fc(*features: dict) -> dict:
    return {"type": "FeatureCollection", "features": list(features)}


def run_tool(*args: str, limit_bytes: int | None = None) -> subprocess.CompletedProcess:
    def limit():
        if limit_bytes:
            resource.setrlimit(resource.RLIMIT_AS, (limit_bytes, limit_bytes))
    return subprocess.run([sys.executable, str(TOOL), *args], capture_output=True, text=True, cwd=ROOT, timeout=120,
                          preexec_fn=limit)


def one_line_error(r: subprocess.CompletedProcess, *words: str) -> str:
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


def polygons(city: dict) -> list[Polygon]:
    return [Polygon(b["footprint"], b.get("holes", [])) for b in city["buildings"]]


# ------------------------------------------------------------------------------------------ real extracts


@pytest.fixture(scope="module")
def imported() -> dict[str, tuple[dict, list, dict]]:
    out = {}
    for name in EXTRACTS:
        data = load_geojson(GEOJSON / f"{name}.geojson")
        city, notes = city_from_geojson(data, name, str(GEOJSON / f"{name}.geojson"))
        out[name] = (data, city, notes)
    return out


@pytest.mark.parametrize("name", EXTRACTS)
def test_extract_imports_in_one_run_to_the_bundled_city(imported, name):
    data, city, notes = imported[name]
    assert data["license"].startswith("ODbL") and data["osm_data_as_of"][:2] == "20" and data["source"]
    assert dumps_rows(city) == (GEOJSON / f"{name}.json").read_text()
    assert (GEOJSON / f"{name}.png").is_file()
    assert (GEOJSON / f"{name}.notes.txt").read_text() == "".join(f"note: {n}\n" for n in notes)
    loaded = load_city(GEOJSON / f"{name}.json")
    assert len(loaded.buildings) == len(city["buildings"]) >= 20
    # Every note names its feature by index (and OSM id) and says what happened and why.
    for note in notes:
        assert str(note).startswith("features[") and ("(id 'way/" in str(note) or "(id 'relation/" in str(note))
        assert note.kind in summarize(notes)
    # The buildings written are disjoint in plan wherever their heights overlap.
    geoms = polygons(city)
    tree = shapely.STRtree(geoms)
    for a, b in zip(*tree.query(geoms, predicate="intersects")):
        if a < b:
            ba, bb = city["buildings"][a], city["buildings"][b]
            if ba.get("bottom", 0) < bb["height"] and bb.get("bottom", 0) < ba["height"]:
                # up to rounding: vertices are written to 1e-6 m, so a T-junction along a 100 m wall may overlap by
                # 100 x 1e-6 m (in a turned frame such junctions are not on round coordinates)
                assert geoms[a].intersection(geoms[b]).area < 1e-4


def test_readme_table_lists_each_extract_with_its_notes(imported):
    readme = (ROOT / "README.md").read_text()
    for name, (data, city, notes) in imported.items():
        row = next((line for line in readme.splitlines() if line.startswith(f"| `cities/geojson/{name}.geojson`")),
                   None)
        assert row is not None, name
        cells = [c.strip() for c in row.split("|")]
        assert cells[2].split()[0] == str(len(data["features"])) and cells[3] == str(len(city["buildings"]))
        counts = ", ".join(f"{kind} {n}" for kind, n in summarize(notes).items()) or "none"
        assert cells[4] == counts, (name, cells[4], counts)


def test_helsinki_parts_start_above_the_ground(imported):
    _, city, notes = imported["helsinki_centre"]
    assert sum(n.kind == "parts" for n in notes) >= 20
    raised = [b for b in city["buildings"] if b.get("bottom", 0) > 0]
    assert len(raised) >= 10
    c = city_from_dict(city)
    grid = c.voxelize()
    for b in raised:  # each raised part fills its columns from its bottom up, and nothing of it is below
        k = city["buildings"].index(b)
        fp = c.buildings[k].footprint
        i, j = fp.columns()[0]
        assert (grid[i, j, fp.bottom:fp.height] == k).all() and (grid[i, j, :fp.bottom] != k).all()


# ------------------------------------------------------------------------------------------ flawed files


def test_every_problem_is_noted_in_one_pass_and_the_rest_imported():
    point = {"type": "Feature", "id": "p", "properties": {}, "geometry": {"type": "Point", "coordinates": [LON0, LAT0]}}
    data = fc(
        feature(rect(0, 0, 10, 10), "ok", height=9),
        point,
        feature(rect(20, 0, 10, 10), "h0", height=0, **{"building:levels": 4}),
        feature(rect(40, 0, 10, 10), "l0", **{"building:levels": "0"}),
        feature(rect(60, 0, 10, 10), "dup", height=6),
        feature(rect(60, 0, 10, 10), "dup", height=6),
        feature(rect(0, 30, 10, 10), "huge", height=10 ** 400),
        feature(rect(20, 30, 10, 10), "nan", height=float("nan"), **{"building:levels": "x"}),
        feature(rect(40, 30, 10, 10), "floating", min_height=18),
        feature([[10 ** 400, LAT0]] + rect(60, 30, 10, 10)[1:], "bigint"),
    )
    city, notes = city_from_geojson(data, "t", "t.geojson", default_height=7)
    text = [str(n) for n in notes]
    assert "features[1] (id 'p'): skipped: geometry type 'Point' is not a Polygon or MultiPolygon" in text
    assert any(t.startswith("features[2] (id 'h0'): property height 0") for t in text)
    assert any(t.startswith("features[3] (id 'l0'): property building:levels '0'") for t in text)
    assert "features[5] (id 'dup'): dropped: an exact duplicate of features[4] (id 'dup')" in text
    assert any(t.startswith("features[6] (id 'huge'): property height") for t in text)
    assert sum(t.startswith("features[7] (id 'nan')") for t in text) == 2  # height and levels
    assert "features[8] (id 'floating'): no height above its bottom 18 m; one storey assumed (top 21 m)" in text
    assert "features[9] (id 'bigint'): skipped: ring 0 has a coordinate too large for a number" in text
    heights = [b["height"] for b in city["buildings"]]
    assert heights == [9, 12, 7, 6, 7, 7, 21]  # h0 falls back to 4 levels; l0, huge and nan to the default
    with pytest.raises(GeoJSONError, match=r"t.geojson: features\[1\] \(id 'p'\): .*--strict"):
        city_from_geojson(data, "t", "t.geojson", strict=True)


def test_overlaps_are_resolved_by_the_stated_rule():
    data = fc(
        feature(rect(0, 0, 20, 10), "low", height=6),
        feature(rect(15, 0, 20, 10), "high", height=20),  # overlaps low by 5 x 10 m
        feature(rect(50, 0, 30, 30), "block", height=10),
        feature(rect(60, 10, 8, 8), "inner_tall", height=30),  # inside block, taller: block gets a hole
        feature(rect(52, 2, 4, 4), "inner_low", height=5),  # inside block, lower: merged into it
        feature(rect(0, 40, 10, 10), "a", height=8),
        feature(rect(9.95, 40, 10, 10), "b", height=8),  # a 0.05 m x 10 m sliver of overlap
    )
    city, notes = city_from_geojson(data, "t", "t.geojson")
    kinds = {str(n).split(":")[0]: n.kind for n in notes}
    assert kinds["features[0] (id 'low')"] == "overlap" and kinds["features[4] (id 'inner_low')"] == "merged"
    assert kinds["features[2] (id 'block')"] == "overlap"
    assert "a sliver under 1 m2" in next(str(n) for n in notes if "(id 'a')" in str(n).split(":")[0]
                                          or "(id 'b')" in str(n).split(":")[0])
    geoms = polygons(city)
    assert len(geoms) == 6
    for i in range(len(geoms)):
        for j in range(i + 1, len(geoms)):
            assert geoms[i].intersection(geoms[j]).area < 1e-6
    by_height = {b["height"]: g for b, g in zip(city["buildings"], geoms) if b["height"] in (6, 20, 30)}
    assert abs(by_height[20].area - 200) < 1 and abs(by_height[6].area - 150) < 1
    block = next(b for b in city["buildings"] if b["height"] == 10)
    assert len(block["holes"]) == 1
    city_from_dict(city)  # no shared voxels
    with pytest.raises(GeoJSONError, match="overlaps"):
        city_from_geojson(data, "t", "t.geojson", strict=True)


def test_near_duplicate_vertices_are_cleaned_before_rounding():
    ring = rect(0, 0, 12, 12)
    close = [ring[1][0] + 0.004 / M_PER_DEG_LON, ring[1][1] + 0.003 / M_PER_DEG_LAT]  # 5 mm from a corner
    ring = ring[:2] + [close] + ring[2:]
    city, notes = city_from_geojson(fc(feature(ring, "v", height=5)), "t", "t.geojson")
    assert notes == [] and len(city["buildings"][0]["footprint"]) == 4


def test_tiny_gaps_are_noted():
    data = fc(feature(rect(0, 0, 10, 10), "w", height=8), feature(rect(10.4, 0, 10, 10), "e", height=8),
              feature(rect(0, 10, 9, 10), "touching", height=8))
    city, notes = city_from_geojson(data, "t", "t.geojson")
    assert [n.kind for n in notes] == ["gap"]
    assert str(notes[0]).startswith("features[0] (id 'w'): 0.40 m from features[1] (id 'e'), under 1 m")


def test_a_tower_part_stands_on_its_podium():
    data = fc(
        feature(rect(0, 0, 40, 30), "outline", building="yes", height=60),
        feature(rect(0, 0, 40, 30), "podium", **{"building:part": "yes", "height": 10}),
        feature(rect(10, 10, 12, 12), "tower", **{"building:part": "yes", "height": 60, "min_height": 10}),
        feature(rect(28, 5, 8, 8), "annex", **{"building:part": "yes", "height": 16, "building:min_level": 1}),
    )
    city, notes = city_from_geojson(data, "t", "t.geojson")
    text = [str(n) for n in notes]
    assert text[0] == ("features[0] (id 'outline'): outline replaced by its 3 building:part(s); the parts cover "
                       "all of it")
    assert any(t.startswith("features[3] (id 'annex'): stands inside features[1] (id 'podium'): its bottom is "
                            "raised to that roof, 10 m") for t in text)
    entries = sorted((b.get("bottom", 0), b["height"]) for b in city["buildings"])
    assert entries == [(0, 10), (10, 16), (10, 60)]
    c = city_from_dict(city)
    grid = c.voxelize()
    tower = next(k for k, b in enumerate(city["buildings"]) if b["height"] == 60)
    podium = next(k for k, b in enumerate(city["buildings"]) if b["height"] == 10)
    i, j = c.buildings[tower].footprint.columns()[0]
    assert grid[i, j, 9] == podium and grid[i, j, 10] == tower and grid[i, j, 60] == EMPTY
    cells = build_facade_cells(grid, c.cell)
    assert ((cells.building == tower) & (cells.row * c.cell[1] >= 10)).sum() > 0
    assert city_from_geojson(data, "t", "t.geojson", strict=True)[0] == city  # parts are no problem


def test_a_self_intersecting_ring_is_repaired_with_its_reason():
    bowtie = rect(0, 0, 10, 10)
    bowtie[1], bowtie[2] = bowtie[2], bowtie[1]
    city, notes = city_from_geojson(fc(feature(bowtie, "bow", height=5), feature(rect(30, 0, 8, 8), "ok")),
                                    "t", "t.geojson")
    assert notes[0].kind == "repaired" and "Self-intersection" in str(notes[0])
    assert len(city["buildings"]) >= 2


def test_max_height_cuts_and_sets_the_ceiling():
    data = fc(feature(rect(0, 0, 10, 10), "tower", height=320), feature(rect(30, 0, 10, 10), "house", height=9))
    city, notes = city_from_geojson(data, "t", "t.geojson", max_height=120, headroom=10)
    # The cut tower is marked clipped and stands to the ceiling: no voxel above its cut roof is free.
    assert [b["height"] for b in city["buildings"]] == [130, 9] and city["size"][2] == 130
    assert [b.get("clipped", False) for b in city["buildings"]] == [True, False]
    assert str(notes[0]).startswith("features[0] (id 'tower'): 320 m tall, cut at 120 m (--max-height 120 m): it is "
                                    "marked clipped")
    grid = city_from_dict(city).grid
    tower = grid[:, :, -1] == 0
    assert tower.sum() >= 81 and (grid[tower] == 0).all()  # its columns are solid from the ground to the top
    with pytest.raises(GeoJSONError, match=r"--max-height 5 m is below every building \(the lowest roof is 9 m\)"):
        city_from_geojson(data, "t", "t.geojson", max_height=5)


def test_max_height_clips_what_is_inspected():
    """The cut tower stands to the ceiling, but its facade cells end at the cap (`cut_height`): the route never
    climbs above the cap to inspect it, it sees every cell, and the file round-trips."""
    from taichi_city.city import load_city
    from taichi_city.planners import plan_route

    data = fc(feature(rect(0, 0, 10, 10), "tower", height=320), feature(rect(30, 0, 10, 10), "house", height=9))
    city, _ = city_from_geojson(data, "t", "t.geojson", max_height=20, headroom=10)
    assert city["buildings"][0]["cut_height"] == 20 and city["buildings"][0]["height"] == city["size"][2] == 30
    c = city_from_dict(city)
    tower = c.cells.building == 0
    assert c.cells.centre[tower, 2].max() < 20 and c.cells.centre[tower, 2].max() > 18  # rows up to the cap
    assert (c.grid[:, :, 25] == 0).any()  # still an obstacle above it
    plan = plan_route(c)
    assert plan.coverage == 1.0 and plan.poses[:, 2].max() < 20
    assert city_from_dict(json.loads(json.dumps(c.to_json()))).cells.n == c.cells.n


def test_size_and_start_place_the_field():
    data = fc(feature(rect(0, 0, 10, 10), "a", height=9), feature(rect(200, 0, 10, 10), "far", height=9))
    start = (LON0 + 20 / M_PER_DEG_LON, LAT0 + 5 / M_PER_DEG_LAT, 3.2)
    city, notes = city_from_geojson(data, "t", "t.geojson", size=(120, 60, 30), start=start)
    assert city["size"] == [120, 60, 30] and len(city["buildings"]) == 1
    assert [n.kind for n in notes] == ["outside"] and "(id 'far')" in str(notes[0])
    sx, sy, sz = city_from_dict(city).start_voxel
    assert abs(sx - 60) <= 1 and abs(sy - 30) <= 1 and sz == 3  # the field is centred on the start
    a = np.array(city["buildings"][0]["footprint"]).min(axis=0)
    assert np.allclose(a, (sx + 0.5 - 20, sy + 0.5 - 5), atol=0.6)  # 20 m west and 5 m south of the start
    with pytest.raises(GeoJSONError, match="--start .* outside it along x"):
        city_from_geojson(data, "t", "t.geojson", start=(LON0 + 0.01, LAT0))
    with pytest.raises(GeoJSONError, match="inside building 0 .*id 'a'"):
        city_from_geojson(data, "t", "t.geojson", start=(LON0 + 5 / M_PER_DEG_LON, LAT0 + 5 / M_PER_DEG_LAT))


def test_a_50_km_polygon_fails_fast_in_bounded_memory_or_is_clipped(tmp_path):
    big = tmp_path / "big.geojson"
    big.write_text(json.dumps(fc(feature(rect(0, 0, 50_000, 50_000), "huge", height=20),
                                 feature(rect(-100, -100, 10, 10), "small", height=5))))
    out = tmp_path / "big.json"
    t0 = time.monotonic()
    r = run_tool("--from-geojson", str(big), "-o", str(out), limit_bytes=3 * 2**30)
    line = one_line_error(r, str(big), "features[0] (id 'huge') alone is 50,", "--size")
    assert time.monotonic() - t0 < 60 and not out.exists(), line
    clipped, notes = city_from_geojson(load_geojson(big), "b", str(big), size=(300, 300, 40))
    assert clipped["size"] == [300, 300, 40] and {n.kind for n in notes} <= {"clipped", "outside"}
    assert any("features[0] (id 'huge'): clipped to the 300 x 300 m field" in str(n) for n in notes)


@pytest.mark.parametrize("content, words", [
    (b"\x89PNG\r\n\x1a\n\0\0\0\rIHDR" + bytes(range(256)), ("binary data", "UTF-8")),
    ('{"type": "FeatureCollection", "features": [], "name": "Caf\u00e9"}'.encode("latin-1"), ("not UTF-8 text",)),
    (b"[" * 200_000 + b"]" * 200_000, ("nested too deeply",)),
    (b"", ("not valid JSON",)),
])
def test_unreadable_files_give_one_line(tmp_path, content, words):
    bad = tmp_path / "bad.geojson"
    bad.write_bytes(content)
    with pytest.raises(GeoJSONError) as e:
        load_geojson(bad)
    message = str(e.value)
    assert message.startswith(f"{bad}: ") and "\n" not in message and all(w in message for w in words)
    if content.startswith(b"\x89PNG"):  # and through the tool, as a user sees it
        one_line_error(run_tool("--from-geojson", str(bad), "-o", str(tmp_path / "c.json")), str(bad), *words)


def test_cli_prints_notes_then_a_summary_and_refuses_bad_arguments(tmp_path):
    src = tmp_path / "d.geojson"
    src.write_text(json.dumps(fc(feature(rect(0, 0, 10, 10), "a", height=0),
                                 feature(rect(10.5, 0, 9, 9), "b", height=12))))
    out = tmp_path / "d.json"
    west = str(LON0 - 5 / M_PER_DEG_LON)
    r = run_tool("--from-geojson", str(src), "-o", str(out), "--max-height", "10", "--start", west, str(LAT0))
    assert r.returncode == 0, r.stderr
    assert "note: features[0] (id 'a'): property height 0" in r.stderr and "0.50 m from" in r.stderr
    assert "2 features, notes: height 1, clipped 1, gap 1" in r.stdout
    assert load_city(out).size[2] == 20
    one_line_error(run_tool("--from-geojson", str(src), "-o", str(out), "--max-height", "7"), "below every building")
    one_line_error(run_tool("--from-geojson", str(src), "-o", str(out), "--strict"), "--strict", "(id 'a')")
    one_line_error(run_tool("-o", str(out), "--seed", "-1"), "--seed must be at least 0")
    one_line_error(run_tool("--from-geojson", str(src), "-o", str(out), "--start", "1"), "LON LAT [ALT]")
    one_line_error(run_tool("--from-geojson", str(src), "-o", str(out), "--start", "500", "10"), "outside WGS84")
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    link = tmp_path / "link.json"
    link.symlink_to(victim)
    one_line_error(run_tool("--from-geojson", str(src), "-o", str(link)), "symbolic link")
    assert victim.read_text() == "keep me"


def test_a_ring_of_too_many_vertices_is_simplified_with_a_note():
    t = np.linspace(0, 2 * np.pi, 6001)[:-1]
    ring = [[LON0 + (30 + 20 * np.cos(a)) / M_PER_DEG_LON, LAT0 + (30 + 20 * np.sin(a)) / M_PER_DEG_LAT] for a in t]
    city, notes = city_from_geojson(fc(feature(ring + ring[:1], "round", height=12)), "t", "t.geojson")
    assert [n.kind for n in notes] == ["repaired"] and "simplified" in str(notes[0])
    disc = Polygon(city["buildings"][0]["footprint"])
    assert len(city["buildings"][0]["footprint"]) <= 5_000 and abs(disc.area - np.pi * 400) < 0.01 * np.pi * 400


def test_a_ring_with_millimetre_spurs_is_repaired_not_a_traceback():
    # OSM way with 5 mm spur vertices: make_valid leaves a zero-area part beside the polygon, which the
    # centimetre cleaning used to collapse into a 2-point ring (GEOSException).
    ring = [[11.576440526, 48.137759731], [11.576574886, 48.13775973], [11.576574954, 48.13775973],
            [11.576574888, 48.137831677], [11.576440527, 48.137831678], [11.576440581, 48.137831678],
            [11.576440526, 48.137759731]]
    city, notes = city_from_geojson(fc(feature(ring, "spur", height=5)), "t", "t.geojson")
    assert [n.kind for n in notes] == ["repaired"] and "(id 'spur')" in str(notes[0])
    (b,) = city["buildings"]
    assert len(b["footprint"]) == 4 and Polygon(b["footprint"]).area == pytest.approx(10 * 8, rel=0.01)


def test_a_hole_outside_its_outline_is_dropped_not_a_building():
    stray = {"type": "Feature", "id": "way/7", "properties": {"height": 6},
             "geometry": {"type": "Polygon", "coordinates": [rect(0, 0, 10, 10), rect(20, 0, 4, 4)]}}
    city, notes = city_from_geojson(fc(stray), "t", "t.geojson")
    (b,) = city["buildings"]
    assert Polygon(b["footprint"]).area == pytest.approx(100, rel=0.01) and "holes" not in b
    assert str(notes[-1]) == "features[0] (id 'way/7'): hole 0 lies outside the outline: dropped (a hole only " \
                             "removes area)"
    # A hole across the outline's edge still removes what it covers.
    across = {**stray, "geometry": {"type": "Polygon", "coordinates": [rect(0, 0, 10, 10), rect(8, 2, 4, 4)]}}
    (b,) = city_from_geojson(fc(across), "t", "t.geojson")[0]["buildings"]
    assert Polygon(b["footprint"], b.get("holes", [])).area == pytest.approx(100 - 8, rel=0.01)


def test_a_city_across_the_antimeridian_is_centred_on_it():
    lat = -16.8
    m_lon = Geod(ellps="WGS84").inv(180 - 1e-3, lat, 180, lat)[2] * 1e3

    def square(x: float) -> list[list[float]]:  # 15 x 10 m, x metres east of the antimeridian (wrapped)
        pts = [(x, 0), (x + 15, 0), (x + 15, 10), (x, 10), (x, 0)]
        return [[(180 + px / m_lon + 180) % 360 - 180, lat + py / 1.1e5] for px, py in pts]

    city, notes = city_from_geojson(fc(feature(square(-25), "west", height=6), feature(square(10), "east",
                                                                                       height=6)), "t", "t.geojson")
    assert not notes and city["size"][0] < 100
    a, b = polygons(city)
    assert a.area == pytest.approx(150, rel=0.02) and a.distance(b) == pytest.approx(20, abs=0.1)


def test_size_z_needs_only_room_above_the_buildings():
    data = fc(feature(rect(0, 0, 10, 10), "low", height=9), feature(rect(30, 0, 10, 10), "tall", height=40))
    city, notes = city_from_geojson(data, "t", "t.geojson", size=(100, 100, 20))
    assert city["size"] == [100, 100, 20]
    low, tall = city["buildings"]
    assert low["height"] == 9 and "clipped" not in low
    assert tall["height"] == 20 and tall["clipped"] is True  # cut at the ceiling: it stands to the top
    assert [n.kind for n in notes] == ["clipped"] and "the --size ceiling 20 m" in str(notes[0])
    with pytest.raises(GeoJSONError, match=r"Z must be at least 3 m"):
        city_from_geojson(data, "t", "t.geojson", size=(100, 100, 2))
    with pytest.raises(GeoJSONError, match=r"X and Y must be at least 21 m.*10 m margin"):
        city_from_geojson(data, "t", "t.geojson", size=(20, 100, 30))


@pytest.mark.parametrize("height, metres", [("40 ft", 12), ("40'", 12), ("12'6\"", 4), ("39.5 feet", 12)])
def test_heights_in_feet_are_converted(height, metres):
    city, notes = city_from_geojson(fc(feature(rect(0, 0, 10, 10), "us", height=height)), "t", "t.geojson",
                                    strict=True)  # a conversion is not a problem
    assert city["buildings"][0]["height"] == metres
    assert [n.kind for n in notes] == ["feet"] and f"property height {height!r} read as" in str(notes[0])


def test_a_lone_feature_or_geometry_is_a_collection_of_one(tmp_path):
    one = feature(rect(0, 0, 10, 10), "only", height=7)
    for data in (one, one["geometry"], {"type": "GeometryCollection", "geometries": [one["geometry"]]}):
        city, notes = city_from_geojson(data, "t", "t.geojson")
        assert len(city["buildings"]) == 1 and not notes
    src = tmp_path / "one.geojson"
    src.write_text(json.dumps(one))
    r = run_tool("--from-geojson", str(src), "-o", str(tmp_path / "one.json"), "--no-png")
    assert r.returncode == 0 and "(1 building, field" in r.stdout and "; 1 feature, notes" in r.stdout, r.stderr
    with pytest.raises(GeoJSONError, match="top level must be a GeoJSON FeatureCollection, Feature or geometry"):
        city_from_geojson({"type": "Topology"}, "t", "t.geojson")


# ------------------------------------------------------------------------------------------ grid along the walls


def turned_rect(cx: float, cy: float, w: float, d: float, angle_deg: float) -> list[list[float]]:
    """A closed lon/lat ring of a w x d metre rectangle centred cx, cy metres from LON0, LAT0, turned by angle."""
    a = np.radians(angle_deg)
    corners = np.array([(-w / 2, -d / 2), (w / 2, -d / 2), (w / 2, d / 2), (-w / 2, d / 2), (-w / 2, -d / 2)])
    xy = corners @ np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]]) + (cx, cy)
    return [[LON0 + px / M_PER_DEG_LON, LAT0 + py / M_PER_DEG_LAT] for px, py in xy]


def edge_angles_mod_90(city: dict) -> np.ndarray:
    out = []
    for b in city["buildings"]:
        ring = np.array(b["footprint"] + b["footprint"][:1])
        d = np.diff(ring, axis=0)
        out.append(np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 90.0)
    a = np.concatenate(out)
    return np.minimum(a, 90.0 - a)  # distance to the grid's axes


def street_grid(angle: float, odd_angle: float) -> dict:
    """Six 20 x 12 m blocks of one street grid turned by `angle`, and one small house turned by `odd_angle`."""
    a = np.radians(angle)
    blocks = [feature(turned_rect(40 * i * np.cos(a) - 30 * j * np.sin(a), 40 * i * np.sin(a) + 30 * j * np.cos(a),
                                  20, 12, angle), f"b{i}{j}", height=9) for i in range(3) for j in range(2)]
    return fc(*blocks, feature(turned_rect(150, 150, 8, 8, odd_angle), "odd", height=6))


def test_the_grid_follows_the_dominant_wall_direction():
    city, notes = city_from_geojson(street_grid(23.0, 61.0), "grid", "grid.geojson")
    assert city["rotation_deg"] == pytest.approx(23.0, abs=0.1)
    angles = edge_angles_mod_90({"buildings": city["buildings"][:6]})
    assert angles.max() < 0.15, angles  # the blocks' walls are on the grid (to the 0.1 degree turn)
    assert edge_angles_mod_90({"buildings": city["buildings"][6:]}).min() > 30  # the odd house keeps its angle
    # Kept: "none" is x east; a number is that turn; the walls are then 23 degrees off the grid.
    east, _ = city_from_geojson(street_grid(23.0, 61.0), "grid", "grid.geojson", align="none")
    assert "rotation_deg" not in east and edge_angles_mod_90(east).min() > 20
    fixed, _ = city_from_geojson(street_grid(23.0, 61.0), "grid", "grid.geojson", align=-67.0)
    assert fixed["rotation_deg"] == -67.0 and edge_angles_mod_90({"buildings": fixed["buildings"][:6]}).max() < 0.15


def test_an_aligned_grid_keeps_area_and_places_buildings_where_they_are():
    """The turn changes no area and the mission frame (city_frame, reading rotation_deg) maps each footprint
    back onto its lon/lat within a centimetre."""
    from taichi_city.mission import city_frame

    data = street_grid(-35.0, 10.0)
    city, _ = city_from_geojson(data, "grid", "grid.geojson")
    assert city["rotation_deg"] == pytest.approx(-35.0, abs=0.1)
    frame = city_frame(city_from_dict(city))
    assert frame.rotation_deg == city["rotation_deg"]
    geod = Geod(ellps="WGS84")
    for b, f in zip(city["buildings"], data["features"]):
        ring = np.array(f["geometry"]["coordinates"][0])
        area, _ = geod.polygon_area_perimeter(ring[:, 0], ring[:, 1])
        assert Polygon(b["footprint"]).area == pytest.approx(abs(area), rel=1e-3)
        lon, lat = frame.to_lonlat(*np.array(b["footprint"]).T)
        for x, y in zip(lon, lat):  # every written corner is within 1 cm of a corner of the feature
            assert geod.inv(np.full(len(ring), x), np.full(len(ring), y), ring[:, 0], ring[:, 1])[2].min() < 0.01


@pytest.mark.parametrize("align, words", [("sideways", "--align must be auto, none or a number"),
                                          ("nan", "--align must be auto, none or a number"),
                                          ("400", "from -360 to 360")])
def test_a_bad_align_is_one_line(align, words):
    with pytest.raises(GeoJSONError, match=words):
        city_from_geojson(street_grid(10.0, 40.0), "g", "g.geojson", align=align)


def test_rotation_deg_in_a_city_file_is_checked():
    from taichi_city.city import CityError

    city, _ = city_from_geojson(street_grid(10.0, 40.0), "g", "g.geojson")
    for bad, words in ((float("inf"), "finite"), ("ten", "must hold numbers"), (720, "between -360 and 360")):
        with pytest.raises(CityError, match=words):
            city_from_dict({**city, "rotation_deg": bad})
    no_origin = city_from_dict({k: v for k, v in city.items() if k != "origin_lonlat"})  # --origin gives it
    assert no_origin.extra["rotation_deg"] == city["rotation_deg"]


def test_cli_align(tmp_path):
    src = tmp_path / "grid.geojson"
    src.write_text(json.dumps(street_grid(23.0, 61.0)))
    r = run_tool("--from-geojson", str(src), "-o", str(tmp_path / "a.json"))
    assert r.returncode == 0, r.stderr
    assert "grid turned 23 degrees from east along the walls" in r.stdout
    assert load_city(tmp_path / "a.json").extra["rotation_deg"] == pytest.approx(23.0, abs=0.1)
    r = run_tool("--from-geojson", str(src), "-o", str(tmp_path / "b.json"), "--align", "none")
    assert r.returncode == 0 and "grid x east" in r.stdout
    one_line_error(run_tool("-o", str(tmp_path / "c.json"), "--align", "none"), "--align applies to --from-geojson")


def test_a_rotation_that_contradicts_the_city_is_refused():
    from taichi_city.mission import MissionError, city_frame

    c = city_from_dict(city_from_geojson(street_grid(20.0, 50.0), "g", "g.geojson")[0])
    assert city_frame(c).rotation_deg == c.extra["rotation_deg"]
    assert city_frame(c, rotation_deg=c.extra["rotation_deg"] - 360).rotation_deg == c.extra["rotation_deg"] - 360
    for bad, words in ((0.0, "contradicts"), (float("nan"), "from -360 to 360"), (1e9, "from -360 to 360")):
        with pytest.raises(MissionError, match=words):
            city_frame(c, rotation_deg=bad)


def test_areas_that_are_not_buildings_are_skipped_by_their_tags():
    """An OSM export of everything in an area: a park, a parking lot, `building=no` and an untagged polygon
    beside tagged buildings are skipped with a note, not imported as 8 m blocks; a file without any building
    tag (bare geometries) still imports every polygon."""
    data = fc(feature(rect(0, 0, 20, 20), "house", building="house", height=6),
              feature(rect(40, 0, 30, 30), "park", leisure="park"),
              feature(rect(0, 40, 30, 20), "lot", amenity="parking", surface="asphalt"),
              feature(rect(40, 40, 10, 10), "ruin", building="no", height=5),
              feature(rect(80, 0, 10, 10), "plain"))
    city, notes = city_from_geojson(data, "t")
    assert len(city["buildings"]) == 1 and city["buildings"][0]["height"] == 6
    skipped = {n.text.split(":")[0]: n.text for n in notes if n.kind == "skipped"}
    assert set(skipped) == {"features[1] (id 'park')", "features[2] (id 'lot')", "features[3] (id 'ruin')",
                            "features[4] (id 'plain')"}
    assert "leisure='park'" in skipped["features[1] (id 'park')"]
    assert "building=no" in skipped["features[3] (id 'ruin')"]
    bare, notes = city_from_geojson(fc(feature(rect(0, 0, 20, 20), "a", height=6), feature(rect(40, 0, 10, 10), "b")), "t")
    assert len(bare["buildings"]) == 2 and notes == []


def test_lists_of_values_units_and_impossible_heights():
    """OSM writes several values as "3;4" (the largest is taken) and metres spelt out; a height over 1000 m is
    a data error that falls back like a missing one (it used to end the import with a NaN grid turn)."""
    data = fc(feature(rect(0, 0, 10, 10), "list", **{"building:levels": "3;4"}),
              feature(rect(20, 0, 10, 10), "metres", height="10 metres"),
              feature(rect(40, 0, 10, 10), "absurd", height=1e308, **{"building:levels": 2}),
              feature(rect(60, 0, 10, 10), "bad_list", height="3;x"))
    city, notes = city_from_geojson(data, "t", default_height=7)
    assert [b["height"] for b in city["buildings"]] == [12, 10, 6, 7]
    text = "\n".join(map(str, notes))
    assert "features[0] (id 'list'): property building:levels '3;4' lists several values; the largest, 4" in text
    assert "features[2] (id 'absurd'): property height 1e+308 is 1e+308 m, over 1000 m" in text
    assert "features[1]" not in text


def test_a_feature_whose_geometry_is_a_geometry_collection_keeps_its_polygons():
    """A Feature may carry a GeometryCollection (RFC 7946 3.1.8): its Polygon members are the building, the
    others are skipped with a note (the whole feature used to be skipped)."""
    gc = {"type": "GeometryCollection", "geometries": [
        {"type": "Polygon", "coordinates": [rect(0, 0, 10, 10)]},
        {"type": "Point", "coordinates": rect(5, 5, 1, 1)[0]},
        {"type": "MultiPolygon", "coordinates": [[rect(20, 0, 10, 10)]]}]}
    data = fc({"type": "Feature", "id": "gc", "properties": {"building": "yes", "height": 9}, "geometry": gc})
    city, notes = city_from_geojson(data, "t")
    assert [b["height"] for b in city["buildings"]] == [9, 9]
    assert [str(n) for n in notes] == ["features[0] (id 'gc'): 1 of the 3 members of its GeometryCollection are not "
                                       "polygons: skipped (its polygons are imported)"]


def test_a_start_outside_the_field_is_named_as_typed():
    """The refusal quotes --start with the digits the user typed (it used to round 24.94123 to 24.9412), and
    says how to get a field about the start."""
    data = fc(feature(rect(0, 0, 10, 10), "a", height=9))
    with pytest.raises(GeoJSONError, match=r"--start 24\.95123 60\.17456 2 is .* outside it along x .*"
                                           r"--size X Y Z centres a field on --start"):
        city_from_geojson(data, "t", "t.geojson", start=(24.95123, 60.17456, 2))


def test_nothing_left_after_cleaning_does_not_blame_a_field_size():
    """A polygon whose hole is its whole outline leaves nothing: the error says so (it used to say "inside the
    field", which sent users looking for a --size they never gave), and the notes go with it."""
    ring = rect(0, 0, 20, 20)
    data = fc({"type": "Feature", "id": "donut", "properties": {"building": "yes"},
               "geometry": {"type": "Polygon", "coordinates": [ring, ring]}})
    with pytest.raises(GeoJSONError, match="no building is left once the geometries are cleaned") as e:
        city_from_geojson(data, "t", "t.geojson")
    assert "field" not in str(e.value) and any("(id 'donut')" in str(n) for n in e.value.notes)


def test_a_legacy_crs_member_is_reprojected_or_refused_in_one_line(tmp_path):
    """A QGIS / ogr2ogr export in UTM names its CRS in a `crs` member (GeoJSON 2008): its easting / northing
    metres are reprojected to WGS84 with a note (they used to be refused feature by feature as not lon/lat,
    and small Web Mercator metres were read as degrees: a field thousands of km wide); CRS84 and EPSG:4326
    change nothing; an unknown CRS is one line."""
    def utm_square(e, n):
        return [[e, n], [e + 20, n], [e + 20, n + 15], [e, n + 15], [e, n]]
    feats = [{"type": "Feature", "id": f"u{i}", "properties": {"building": "yes", "height": 9},
              "geometry": {"type": "Polygon", "coordinates": [utm_square(597000 + 30 * i, 6643000)]}} for i in range(2)]
    data = {"type": "FeatureCollection", "crs": {"type": "name", "properties": {"name": "urn:ogc:def:crs:EPSG::25832"}},
            "features": feats}
    city, notes = city_from_geojson(data, "t")
    assert [n.kind for n in notes] == ["crs"] and "ETRS89 / UTM zone 32N" in str(notes[0])
    a, b = polygons(city)
    # UTM's scale factor 97 km east of its central meridian is 0.99971: 300 m2 of grid are 300.2 m2 of ground
    assert a.area == pytest.approx(300.0, abs=0.5) and a.centroid.distance(b.centroid) == pytest.approx(30.0, abs=0.05)
    lon, lat = city["origin_lonlat"]
    assert 10.6 < lon < 10.8 and 59.9 < lat < 60.0  # near Oslo, where these UTM 32N coordinates are
    city_from_geojson(data, "t", strict=True)  # the data's own declaration, not a problem
    wgs = fc(feature(rect(0, 0, 10, 10), "a", height=9))
    plain, _ = city_from_geojson(wgs, "t")
    for name in ("urn:ogc:def:crs:OGC:1.3:CRS84", "EPSG:4326"):
        same, notes = city_from_geojson({**wgs, "crs": {"type": "name", "properties": {"name": name}}}, "t")
        assert same == plain and notes == []
    with pytest.raises(GeoJSONError, match=r"crs 'EPSG:999999': not a coordinate reference system pyproj knows"):
        city_from_geojson({**wgs, "crs": {"type": "name", "properties": {"name": "EPSG:999999"}}}, "t")


def test_a_tower_part_on_an_outline_without_a_podium_part_leaves_no_walled_in_void():
    """A podium drawn only as the outline (12 m) and a tower part from min_height 12: the outline used to lose
    the tower's plan all the way down, a void 0-12 m walled in by the podium, whose 1 m x 2 m cells no drone
    reaches (and the sweep spent minutes looking for a way in). The outline now stands under the tower; a
    part over an opening to the street (an arcade) still has air under it."""
    data = fc(feature(rect(0, 0, 50, 40), "podium", building="office", height=12),
              feature(rect(10, 10, 15, 15), "tower", **{"building:part": "yes", "height": 60, "min_height": 12}),
              feature(rect(60, 0, 30, 20), "block", building="yes", height=15),
              feature(rect(60, 0, 10, 20), "wing", **{"building:part": "yes", "height": 15, "min_height": 4}))
    city, notes = city_from_geojson(data, "t")
    c = city_from_dict(city)
    grid = c.voxelize()
    tower = next(b for b in c.buildings if b.footprint.bottom == 12).footprint
    for i, j in tower.columns():  # under the tower, inside the podium: solid to the tower's top
        assert (grid[i, j, :60] != EMPTY).all()
    assert any("under features[1] (id 'tower') (from 12 m) the outline stands to 12 m" in str(n) for n in notes)
    k = next(b for b in c.buildings if b.footprint.bottom == 4).footprint.columns()[0]  # the arcade under the wing
    assert (grid[k[0], k[1], :4] == EMPTY).all()


@pytest.mark.parametrize("kind", [{}, [], 7, None])
def test_a_top_level_type_that_is_not_a_string_is_one_line(kind):
    """`{"type": {}}` used to end in "TypeError: unhashable type" (found by mutating the review's files)."""
    with pytest.raises(GeoJSONError, match="top level must be a GeoJSON FeatureCollection, Feature or geometry"):
        city_from_geojson({"type": kind, "features": []}, "t", "t.geojson")


def test_osm_tags_nested_under_tags_are_read():
    """osmtogeojson without flat properties nests the OSM tags (`{"type": "way", "id": 1, "tags": {...}}`): the
    heights and building:part in there used to be ignored (every building at the default height)."""
    def nested(ring, fid, **tags):
        return {"type": "Feature", "id": fid, "properties": {"type": "way", "id": fid, "tags": tags},
                "geometry": {"type": "Polygon", "coordinates": [ring]}}
    data = fc(nested(rect(0, 0, 20, 20), "way/1", building="yes", height="21"),
              nested(rect(40, 0, 20, 20), "way/2", building="yes", **{"building:levels": "4"}),
              nested(rect(80, 0, 20, 20), "way/3", landuse="grass"))
    city, notes = city_from_geojson(data, "t", default_height=7)
    assert [b["height"] for b in city["buildings"]] == [21, 12]
    assert [n.kind for n in notes] == ["skipped"] and "landuse='grass'" in str(notes[0])


def test_a_walled_in_space_is_noted():
    """A courtyard roofed over by a building that starts at the block's eaves (a glass roof mapped with
    min_height) is air no drone reaches: the import says so, naming the buildings, instead of leaving the
    planner to find cells it cannot see."""
    block = {"type": "Feature", "id": "block", "properties": {"building": "yes", "height": 12},
             "geometry": {"type": "Polygon", "coordinates": [rect(0, 0, 40, 40), rect(10, 10, 20, 20)]}}
    data = fc(block, feature(rect(9, 9, 22, 22), "glass_roof", building="roof", height=14, min_height=12),
              feature(rect(60, 0, 10, 10), "house", building="house", height=6))
    city, notes = city_from_geojson(data, "t")
    walled = [str(n) for n in notes if n.kind == "walled"]
    assert walled == ["features[0] (id 'block'): closes (with features[1] (id 'glass_roof')) a walled-in space of "
                      "4,800 m3 at 0-12 m that no way reaches from outside: the walls around it cannot be inspected"]
    with pytest.raises(GeoJSONError, match="walled-in space"):
        city_from_geojson(data, "t", strict=True)
    _, open_notes = city_from_geojson(fc(block, feature(rect(60, 0, 10, 10), "house", height=6)), "t")
    assert not [n for n in open_notes if n.kind == "walled"]  # an open courtyard is reachable from above


def test_a_closed_line_tagged_as_a_building_is_its_outline():
    """Some exports write an OSM way as a LineString even when it is closed: tagged as a building, it is read as
    its outline with a note (it used to be skipped); an open line, or an untagged closed one, is still skipped."""
    ring = rect(0, 0, 20, 10)
    line = lambda fid, coords, **p: {"type": "Feature", "id": fid, "properties": p,  # noqa: E731
                                     "geometry": {"type": "LineString", "coordinates": coords}}
    data = fc(line("closed", ring, building="yes", height=9), line("open", rect(40, 0, 10, 10)[:-1], building="yes"),
              line("fence", rect(0, 30, 10, 10), barrier="fence"))
    city, notes = city_from_geojson(data, "t")
    assert [b["height"] for b in city["buildings"]] == [9]
    assert polygons(city)[0].area == pytest.approx(200.0, abs=0.5)
    kinds = {str(n).split(":")[0]: n.kind for n in notes}
    assert kinds == {"features[0] (id 'closed')": "repaired", "features[1] (id 'open')": "skipped",
                     "features[2] (id 'fence')": "skipped"}
