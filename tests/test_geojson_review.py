"""GeoJSON import on inputs written like real exports (overpass / osmtogeojson, QGIS, open-buildings files): each
case a reviewer found wrong, with what the import must do instead."""

from __future__ import annotations

import pytest

from taichi_city.geojson import GeoJSONError, city_from_geojson

from test_geojson_real import fc, feature, rect


def notes_of(data: dict, **kw) -> tuple[dict, list[str]]:
    city, notes = city_from_geojson(data, "t", "t.geojson", **kw)
    return city, [str(n) for n in notes]


def test_a_zero_bottom_is_the_ground_not_a_problem():
    """min_height=0 and building:min_level=0 are valid OSM tags (the part stands on the ground): no note, and
    --strict accepts them. They used to be noted as 'not a positive number; treated as missing', which made
    --strict refuse a clean file."""
    data = fc(feature(rect(0, 0, 10, 10), "a", building="yes", height=10, min_height=0),
              feature(rect(20, 0, 10, 10), "b", building="yes", **{"building:levels": 3, "building:min_level": "0"}))
    city, notes = notes_of(data, align="none")
    assert notes == []
    assert [b.get("bottom", 0) for b in city["buildings"]] == [0, 0]
    assert [b["height"] for b in city["buildings"]] == [10, 9]
    city_from_geojson(data, "t", "t.geojson", strict=True)  # no GeoJSONError


def test_a_zero_min_height_wins_over_min_level():
    """min_height comes first: an explicit 0 is the bottom, building:min_level is not read after it."""
    data = fc(feature(rect(0, 0, 10, 10), "a", building="yes", height=12, min_height=0,
                      **{"building:min_level": 2}))
    city, notes = notes_of(data, align="none")
    assert city["buildings"][0].get("bottom", 0) == 0 and notes == []


def test_a_negative_bottom_is_still_noted():
    data = fc(feature(rect(0, 0, 10, 10), "a", building="yes", height=10, min_height=-2))
    _, notes = notes_of(data, align="none")
    assert len(notes) == 1 and "min_height -2 is not a positive number" in notes[0]
    with pytest.raises(GeoJSONError, match="min_height -2"):
        city_from_geojson(data, "t", "t.geojson", strict=True)
