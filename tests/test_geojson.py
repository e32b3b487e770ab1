"""GeoJSON import: the bundled sample round-trips, holes and heights are kept, bad files name the feature."""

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
from taichi_city.geojson import GeoJSONError, city_from_geojson, load_geojson, local_to_lonlat, lonlat_to_local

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


def test_projection_inverts():
    lon, lat = np.array([139.7, 139.7012, 139.6995]), np.array([35.68, 35.6809, 35.6791])
    x, y = lonlat_to_local(lon, lat, (139.7, 35.68))
    assert abs(y[1] - 0.0009 * np.pi / 180 * 6_371_008.8) < 1e-6
    back = local_to_lonlat(x, y, (139.7, 35.68))
    assert np.allclose(back, (lon, lat), atol=1e-12, rtol=0)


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
    # Every footprint vertex maps back to the GeoJSON's longitude/latitude within the 1 cm rounding.
    origin = tuple(city.extra["origin_lonlat"])
    geometries = [f["geometry"] for f in sample["features"]]
    rings = [poly[0] for g in geometries
             for poly in (g["coordinates"] if g["type"] == "MultiPolygon" else [g["coordinates"]])]
    for b, ring in zip(city.buildings, rings):
        lon, lat = local_to_lonlat(*np.array(b.footprint.outer).T, origin)
        assert np.allclose(np.stack([lon, lat], 1), np.array(ring)[:-1], atol=2e-7, rtol=0)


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


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.update(type="Feature"), "top level must be a GeoJSON FeatureCollection"),
    (lambda d: d.update(features=[]), "has no features"),
    (lambda d: d["features"][2].update(geometry={"type": "Point", "coordinates": [139.7, 35.68]}),
     "features[2] (id 'terrace/3'): geometry type 'Point' is not a Polygon or MultiPolygon"),
    (lambda d: d["features"][4]["geometry"].pop("coordinates"),
     "features[4] (id 'courtyard'): Polygon has no coordinates"),
    (lambda d: d["features"][1].update(geometry=None), "features[1] (id 'terrace/2'): has no geometry"),
    (lambda d: d["features"][5]["properties"].update(height="tall"),
     "features[5] (id 'l_block'): property height must be a positive number, got 'tall'"),
    (lambda d: d["features"][0]["geometry"]["coordinates"][0].__setitem__(1, [139.7]),
     "features[0] (id 'terrace/1'): ring 0 has a position that is not [longitude, latitude]"),
    (lambda d: d["features"][0]["geometry"]["coordinates"][0].__setitem__(1, [500.0, 35.68]),
     "not WGS84 longitude/latitude"),
    (lambda d: d["features"][7]["geometry"].update(coordinates=d["features"][6]["geometry"]["coordinates"]),
     "may touch but not overlap (features[7] (id 'shed'))"),
])
def test_bad_geojson_names_the_feature(sample, mutate, message):
    bad = copy.deepcopy(sample)
    mutate(bad)
    with pytest.raises(GeoJSONError) as e:
        city_from_geojson(bad, "bad", "bad.geojson")
    assert message in str(e.value) and str(e.value).startswith("bad.geojson")


def test_tiny_polygons_are_dropped_with_a_note():
    data = collection({"type": "Polygon", "coordinates": [square(10.0, 50.0)]},
                      {"type": "Polygon", "coordinates": [square(10.0002, 50.0, 1e-6)]})
    city, notes = city_from_geojson(data, "two", "two.geojson")
    assert len(city["buildings"]) == 1 and len(notes) == 1 and "features[1] (id 'f1')" in notes[0]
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
