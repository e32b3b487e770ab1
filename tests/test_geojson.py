"""GeoJSON import: the bundled sample regenerates, lengths and areas match geodesics, holes and heights are kept,
and with --strict bad files are refused naming the feature."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from taichi_city.city import EMPTY, city_from_dict, load_city
from taichi_city.citygen import dumps_rows
from taichi_city.facades import build_facade_cells
from taichi_city.geo import LocalFrame
from taichi_city.geojson import GeoJSONError, city_from_geojson, load_geojson
from pyproj import Geod
from shapely.geometry import LineString, Polygon
from shapely.geometry.polygon import orient

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "cities" / "geojson" / "sample_district.geojson"
SAMPLE_CITY = ROOT / "cities" / "geojson" / "sample_district.json"


@pytest.fixture(scope="module")
def sample() -> dict:
    return load_geojson(SAMPLE)


def square(lon: float, lat: float, d: float = 1e-4) -> list[list[float]]:
    return [[lon, lat], [lon + d, lat], [lon + d, lat + d], [lon, lat + d], [lon, lat]]


def collection(*geometries: dict, props: dict | None = None) -> dict:
    return {"type": "FeatureCollection", "features": [
        {"type": "Feature", "id": f"f{n}", "properties": props or {}, "geometry": g} for n, g in enumerate(geometries)]}


WGS84 = Geod(ellps="WGS84")


def test_x_and_y_scales_match_geodesic_distances():
    """The local frame against pyproj.Geod (an independent geodesic computation), 100 m east and north."""
    frame = LocalFrame((139.7, 35.68))
    for dlon, dlat in ((0.0011, 0.0), (0.0, 0.0009), (0.0008, 0.0006)):
        x, y = frame.to_local(139.7 + dlon, 35.68 + dlat)
        _, _, metres = WGS84.inv(139.7, 35.68, 139.7 + dlon, 35.68 + dlat)
        assert abs(float(np.hypot(x, y)) - metres) < 1e-3  # a millimetre over about 100 m
    x, y = frame.to_local(139.7011, 35.68)
    assert abs(float(y)) < 0.01 and float(x) > 99  # east is +x


def test_sample_imports_to_the_bundled_city_and_round_trips(sample):
    data, notes = city_from_geojson(sample, "sample_district", str(SAMPLE))
    assert notes == []
    assert dumps_rows(data) == SAMPLE_CITY.read_text()
    city = load_city(SAMPLE_CITY)
    assert city_from_dict(city.to_json()) == city
    # 9 features, one a MultiPolygon of two parts; the hole, the heights and the origin are kept.
    assert len(city.buildings) == 10
    heights = [b.footprint.height for b in city.buildings]
    assert heights == [6, 9, 6, 9, 15, 13, 30, 8, 4, 4]  # levels x 3 m, "12.5" -> 13, default 8, "4 m"
    courtyard = city.buildings[4].footprint
    assert len(courtyard.holes) == 1
    # Each footprint's area and perimeter match the geodesic ones of the GeoJSON polygon (pyproj.Geod, not
    # our projection), within the centimetre rounding.
    geometries = [f["geometry"] for f in sample["features"]]
    polygons = [poly for g in geometries for poly in (g["coordinates"] if g["type"] == "MultiPolygon"
                                                       else [g["coordinates"]])]
    for b, rings in zip(city.buildings, polygons):
        local = Polygon(b.footprint.outer, b.footprint.holes)
        area, _ = WGS84.geometry_area_perimeter(orient(Polygon(rings[0], rings[1:])))
        assert abs(local.area - area) < 0.01 * local.length  # 1 cm along every wall at most
        outer = WGS84.geometry_length(LineString(rings[0]))
        assert abs(local.exterior.length - outer) < 0.015 * len(rings[0])
    # The field's corner sits `margin` metres below and left of the footprints.
    lo = np.min([np.min(b.footprint.outer, axis=0) for b in city.buildings], axis=0)
    assert (np.floor(lo) == 10).all()


def test_sample_hole_is_empty_and_terrace_walls_are_shared():
    city = load_city(SAMPLE_CITY)
    grid = city.voxelize()
    hole = np.array(city.buildings[4].footprint.holes[0])
    cx, cy = hole.mean(axis=0).astype(int)
    assert (grid[cx, cy, :] == EMPTY).all()
    outer = np.array(city.buildings[4].footprint.outer)
    assert grid[int(outer[:, 0].min()) + 1, cy, 0] == 4
    # The four terraced houses (6, 9, 6, 9 m) touch: a shared wall has no cells up to the lower roof;
    # above it the taller house's wall is open air and has cells.
    cells = build_facade_cells(grid, city.cell)
    heights = [b.footprint.height for b in city.buildings[:4]]
    for left in range(3):
        shared = min(heights[left], heights[left + 1])
        east = (cells.building == left) & (cells.direction == 0)
        west = (cells.building == left + 1) & (cells.direction == 2)
        for side in (east, west):
            assert (cells.row[side] * city.cell[1] >= shared).all()
        assert (east | west).any()  # the taller house's wall above the lower roof


@pytest.mark.parametrize("mutate, message, fatal", [
    (lambda d: d.update(type="Topology"), "top level must be a GeoJSON FeatureCollection, Feature or geometry", True),
    (lambda d: d.update(features=[]), "has no features", True),
    (lambda d: d["features"][2].update(geometry={"type": "Point", "coordinates": [139.7, 35.68]}),
     "features[2] (id 'terrace/3'): skipped: geometry type 'Point' is not a Polygon or MultiPolygon", False),
    (lambda d: d["features"][4]["geometry"].pop("coordinates"),
     "features[4] (id 'courtyard'): skipped: the Polygon has no coordinates", False),
    (lambda d: d["features"][1].update(geometry=None), "features[1] (id 'terrace/2'): skipped: it has no geometry",
     False),
    (lambda d: d["features"][5]["properties"].update(height="tall"),
     "features[5] (id 'l_block'): property height 'tall' is not a positive number; treated as missing", False),
    (lambda d: d["features"][0]["geometry"]["coordinates"][0].__setitem__(1, [139.7]),
     "features[0] (id 'terrace/1'): skipped: ring 0 has a position that is not [longitude, "
     "latitude]", False),
    (lambda d: d["features"][0]["geometry"]["coordinates"][0].__setitem__(1, [500.0, 35.68]),
     "not WGS84 longitude/latitude", False),
    (lambda d: d["features"][7]["geometry"].update(coordinates=d["features"][6]["geometry"]["coordinates"]),
     "features[7] (id 'shed'): merged into features[6] (id 'tower') (30 m)", False),
])
def test_bad_geojson_names_the_feature(sample, mutate, message, fatal):
    """--strict refuses at the problem; the forgiving import notes it and imports the rest."""
    bad = copy.deepcopy(sample)
    mutate(bad)
    with pytest.raises(GeoJSONError) as e:
        city_from_geojson(bad, "bad", "bad.geojson", strict=True)
    assert message in str(e.value) and str(e.value).startswith("bad.geojson")
    if fatal:
        with pytest.raises(GeoJSONError, match=message):
            city_from_geojson(bad, "bad", "bad.geojson")
        return
    city, notes = city_from_geojson(bad, "bad", "bad.geojson")
    assert len(notes) == 1 and message in str(notes[0])
    assert 8 <= len(city["buildings"]) <= 10


def test_tiny_polygons_are_dropped_with_a_note():
    data = collection({"type": "Polygon", "coordinates": [square(10.0, 50.0)]},
                      {"type": "Polygon", "coordinates": [square(10.0002, 50.0, 1e-6)]})
    city, notes = city_from_geojson(data, "two", "two.geojson")
    assert len(city["buildings"]) == 1 and len(notes) == 1 and notes[0].kind == "sliver"
    assert str(notes[0]).startswith("features[1] (id 'f1'): dropped: 0.01 m2, under 1 m2")
    assert city["buildings"][0]["height"] == 8 and city["size"][2] == 18


def test_cli_imports_and_rejects_a_bad_file(tmp_path):
    good, bad, out = tmp_path / "d.geojson", tmp_path / "bad.geojson", tmp_path / "d.json"
    holed = {"type": "Polygon", "coordinates": [square(2.35, 48.85), square(2.35003, 48.85003, 3e-5)]}
    good.write_text(json.dumps(collection(holed, props={"building:levels": "4"})))
    r = subprocess.run([sys.executable, "tools/city_gen.py", "--from-geojson", str(good), "-o", str(out)],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    city = load_city(out)
    assert city.buildings[0].footprint.height == 12 and len(city.buildings[0].footprint.holes) == 1
    assert out.with_suffix(".png").is_file() and len(city.extra["origin_lonlat"]) == 2
    bad.write_text('{"type": "FeatureCollection", "features": [')
    r = subprocess.run([sys.executable, "tools/city_gen.py", "--from-geojson", str(bad), "-o", str(out)],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "not valid JSON" in r.stderr
