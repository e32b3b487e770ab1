"""GeoJSON import on inputs written like real exports (overpass / osmtogeojson, QGIS, open-buildings files): each
case a reviewer found wrong, with what the import must do instead."""

from __future__ import annotations

import json
import re

import pytest
from shapely.geometry import Polygon

from taichi_city.geojson import GeoJSONError, city_from_geojson

from test_geojson_real import ROOT, TOOL, fc, feature, rect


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


def run_city_gen(*args: str, timeout: float = 60, limit_bytes: int = 3 * 2**30, stdin: bytes | None = None):
    """tools/city_gen.py as a user runs it, under a memory limit and a timeout."""
    import resource
    import subprocess
    import sys

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (limit_bytes, limit_bytes))

    return subprocess.run([sys.executable, str(TOOL), *args], capture_output=True, cwd=ROOT, timeout=timeout,
                          preexec_fn=limit, input=stdin)


def one_line(r) -> str:
    err = r.stderr.decode()
    assert r.returncode == 1, err
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def test_a_device_that_never_ends_is_refused_after_the_size_limit(tmp_path):
    """/dev/zero reports a size of 0 and never ends: the import used to read it until memory ran out (it hung
    under the 3 GB limit here); it now stops reading at the file limit, in one line."""
    line = one_line(run_city_gen("--from-geojson", "/dev/zero", "-o", str(tmp_path / "c.json"), timeout=60))
    assert "/dev/zero: over 268,435,456 bytes" in line


def test_a_pipe_is_still_read(tmp_path):
    """osmtogeojson x.osm | city_gen.py --from-geojson /dev/stdin: the bounded read keeps pipes working."""
    data = fc(feature(rect(0, 0, 10, 10), "way/1", building="yes", height=9))
    r = run_city_gen("--from-geojson", "/dev/stdin", "-o", str(tmp_path / "c.json"), "--no-png",
                     stdin=json.dumps(data).encode())
    assert r.returncode == 0, r.stderr.decode()
    assert json.loads((tmp_path / "c.json").read_text())["buildings"][0]["height"] == 9


def test_an_integer_of_thousands_of_digits_is_one_line(tmp_path):
    """Python's json refuses integers over 4,300 digits with a ValueError, which load_geojson did not catch: a
    traceback. Now one line, as city files have it."""
    data = json.dumps(fc(feature(rect(0, 0, 10, 10), "way/1", building="yes", height=12)))
    for name, text in (("height", data.replace('"height": 12', '"height": ' + "1" * 5000)),
                       ("coordinate", data.replace("[[[24.94,", "[[[" + "2" * 5000 + ",", 1))):
        src = tmp_path / f"{name}.geojson"
        src.write_text(text)
        assert text != data
        line = one_line(run_city_gen("--from-geojson", str(src), "-o", str(tmp_path / "c.json")))
        assert line.endswith("not usable JSON: exceeds the limit (4300 digits) for integer string conversion "
                             "(no coordinate or height has that many digits)"), line


@pytest.mark.parametrize("encoding, named", [("utf-16", "UTF-16"), ("utf-16-le", "UTF-16"), ("utf-16-be", "UTF-16"),
                                             ("utf-32", "UTF-32"), ("utf-32-le", "UTF-32")])
def test_utf16_and_utf32_files_are_named_with_the_right_iconv(tmp_path, encoding, named):
    """A UTF-16 file (what Windows PowerShell's '>' writes) used to be called 'binary data (byte 0xff at offset 0)'
    and told to re-encode with 'iconv -f latin1', which garbles it. Latin-1 and binary files keep their lines."""
    src = tmp_path / "w.geojson"
    src.write_bytes(json.dumps(fc(feature(rect(0, 0, 10, 10), "way/1", building="yes"))).encode(encoding))
    line = one_line(run_city_gen("--from-geojson", str(src), "-o", str(tmp_path / "c.json")))
    family = named.lower()
    assert line.endswith(f"w.geojson: {named} text, not UTF-8; GeoJSON must be UTF-8 (RFC 7946): re-encode it, e.g. "
                         f"iconv -f {family} -t utf-8"), line


def test_latin1_and_binary_keep_their_messages(tmp_path):
    from taichi_city.geojson import load_geojson

    cases = {"latin1.geojson": ('{"type": "FeatureCollection", "name": "Caf\u00e9"}'.encode("latin-1"),
                                "not UTF-8 text"),
             "png.geojson": (b"\x89PNG\r\n\x1a\n\0\0\0\rIHDR" + bytes(range(256)), "binary data")}
    for name, (raw, words) in cases.items():
        (tmp_path / name).write_bytes(raw)
        with pytest.raises(GeoJSONError, match=words):
            load_geojson(tmp_path / name)


def test_an_unclosed_ring_is_closed_with_a_note():
    """RFC 7946 rings repeat their first position last. An unclosed one (a hand-written or truncated export) was
    closed silently by shapely; now the note says so, and --strict refuses it. Closed rings get no note."""
    ring = rect(0, 0, 10, 10)
    holed = [rect(20, 0, 20, 20), rect(25, 5, 5, 5)[:-1]]  # an unclosed hole
    mp = {"type": "MultiPolygon", "coordinates": [[rect(50, 0, 10, 10)], [rect(70, 0, 10, 10)[:-1]]]}
    data = fc(feature(ring[:-1], "open", building="yes"), feature(rect(0, 20, 10, 10)[:3], "triangle", building="yes"),
              {"type": "Feature", "id": "hole", "properties": {"building": "yes"},
               "geometry": {"type": "Polygon", "coordinates": holed}},
              {"type": "Feature", "id": "mp", "properties": {"building": "yes"}, "geometry": mp},
              feature(rect(0, 40, 10, 10), "closed", building="yes"))
    city, notes = notes_of(data, align="none")
    assert notes == [
        "features[0] (id 'open'): ring 0 is not closed (RFC 7946: the last position repeats the first): closed",
        "features[1] (id 'triangle'): ring 0 is not closed (RFC 7946: the last position repeats the first): closed",
        "features[2] (id 'hole'): ring 1 is not closed (RFC 7946: the last position repeats the first): closed",
        "features[3] (id 'mp'): ring 0 of polygon 1 of the MultiPolygon is not closed (RFC 7946: the last position "
        "repeats the first): closed"]
    areas = sorted(round(Polygon(b["footprint"], b.get("holes", [])).area) for b in city["buildings"])
    assert areas == [50, 100, 100, 100, 100, 375]  # the triangle is half the square; the hole removes 25 m2
    with pytest.raises(GeoJSONError, match="'open'.*not closed"):
        city_from_geojson(data, "t", "t.geojson", strict=True)


def test_degenerate_rings_say_what_is_wrong():
    """A ring of 2 distinct positions was 'not a valid polygon (Too few points ...); repaired with make_valid' and
    then 'dropped: nothing is left of it on the centimetre grid'; a degenerate hole was 'hole 0 lies outside the
    outline'; positions on one line were 'nothing is left ... on the centimetre grid'. Each now says what it is."""
    a = rect(0, 0, 10, 10)
    line = [a[0], a[1], [2 * a[1][0] - a[0][0], a[1][1]], a[0]]
    holed = [rect(20, 0, 20, 20), [rect(25, 5, 3, 3)[0], rect(25, 5, 3, 3)[1], rect(25, 5, 3, 3)[0]]]
    data = fc(feature([a[0], a[1], a[0]], "two", building="yes"), feature([a[0]] * 4, "one", building="yes"),
              feature(line, "line", building="yes"),
              {"type": "Feature", "id": "hole", "properties": {"building": "yes"},
               "geometry": {"type": "Polygon", "coordinates": holed}},
              feature(rect(0, 40, 10, 10), "ok", building="yes"))
    city, notes = notes_of(data, align="none")
    assert notes[:2] == [
        "features[0] (id 'two'): skipped: its outline has only 2 distinct positions; a polygon needs at least 3",
        "features[1] (id 'one'): skipped: its outline has only 1 distinct position; a polygon needs at least 3"]
    assert notes[2] == "features[3] (id 'hole'): hole 0 has only 2 distinct positions, no area: dropped"
    assert notes[3].startswith("features[2] (id 'line'): dropped: its positions lie on one line, or within a "
                               "centimetre of it (")
    assert notes[3].endswith(" m2): nothing is left of it on the centimetre grid") and len(notes) == 4
    assert sorted(round(Polygon(b["footprint"], b.get("holes", [])).area) for b in city["buildings"]) == [100, 400]


def test_newline_delimited_and_rs_sequences_are_read(tmp_path):
    """Microsoft's building footprints ship as GeoJSONL (one Feature a line, height -1, confidence), as ogr2ogr -f
    GeoJSONSeq writes (RFC 8142 puts an RS, 0x1e, before each text). They were 'not valid JSON (line 2, column
    1: Extra data)' or '(line 1, column 1: Expecting value)'; now each line is a feature."""
    from taichi_city.geojson import load_geojson

    feats = [{"type": "Feature", "properties": {"height": -1, "confidence": 0.9},
              "geometry": {"type": "Polygon", "coordinates": [rect(20 * k, 0, 10, 10)]}} for k in range(3)]
    lines = [json.dumps(f) for f in feats]
    for name, text in (("nl.geojsonl", "\n".join(lines) + "\n"), ("crlf.geojsonl", "\r\n".join(lines)),
                       ("rs.geojsons", "".join("\x1e" + t + "\n" for t in lines)),
                       ("one_rs.geojsons", "\x1e" + lines[0] + "\n")):
        (tmp_path / name).write_text(text)
        data = load_geojson(tmp_path / name)
        assert data["type"] == "FeatureCollection" and data["features"] == feats[:1 if "one" in name else 3], name
    city, notes = notes_of(load_geojson(tmp_path / "nl.geojsonl"), align="none")
    assert len(city["buildings"]) == 3 and len(notes) == 3 and all("height -1" in n for n in notes)
    # a bare geometry a line is a feature; a later line that is no Feature is skipped with a note
    (tmp_path / "mixed.geojsonl").write_text(json.dumps(feats[0]["geometry"]) + "\n" + json.dumps([1, 2]) + "\n")
    city, notes = notes_of(load_geojson(tmp_path / "mixed.geojsonl"))
    assert len(city["buildings"]) == 1 and notes == ["features[1]: skipped: not a GeoJSON Feature"]


def test_a_broken_sequence_line_is_named_and_other_json_errors_stay(tmp_path):
    from taichi_city.geojson import load_geojson

    good = json.dumps({"type": "Feature", "properties": {}, "geometry": None})
    cases = {"broken_line.geojsonl": (good + "\n" + good + "\n" + '{"type": "Feature", "x": 1',
                                      "line 3, column 27: Expecting .,. delimiter"),
             "two_collections.geojson": ('{"type": "FeatureCollection", "features": []}\n{}',
                                         "line 2, column 1: Extra data"),
             "trailing_comma.geojson": ('{"type": "FeatureCollection", "features": [],}', "line 1, column 46")}
    for name, (text, where) in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(GeoJSONError, match=f"not valid JSON \\({where}"):
            load_geojson(tmp_path / name)


def test_the_roof_stands_on_building_levels():
    """OSM's building:levels counts no roof (roof:levels are apart) while height includes it: a house of 2 levels
    with roof:height=3 was a 6 m block whose real ridge is at 9 m, so routes and the safety check ran where the
    roof is. Now the roof is added (roof:height, else roof:levels x 3 m), with an info note --strict accepts; a
    height tag wins, a flat roof (0) adds nothing."""
    tags = [{"building:levels": 2, "roof:height": 3}, {"building:levels": "3", "roof:levels": "1"},
            {"height": 12, "roof:height": 4}, {"building:levels": 2, "roof:height": "0"},
            {"building:levels": 2, "roof:height": 2.4, "roof:levels": 1}, {"roof:height": 5},
            {"building:levels": 2, "roof:height": "10 ft"}]
    data = fc(*[feature(rect(20 * k, 0, 10, 10), f"r{k}", building="yes", **t) for k, t in enumerate(tags)])
    city, notes = notes_of(data, align="none", strict=True)
    assert [b["height"] for b in city["buildings"]] == [9, 12, 12, 6, 8, 8, 9]
    assert notes[:2] == ["features[0] (id 'r0'): top 6 m from building:levels (no roof) + 3 m of roof from "
                         "roof:height '3' = 9 m",
                         "features[1] (id 'r1'): top 9 m from building:levels (no roof) + 3 m of roof from "
                         "roof:levels '1' = 12 m"]
    assert len(notes) == 5  # r4 and r6 too, and r6's feet
    _, bad = notes_of(fc(feature(rect(0, 0, 10, 10), "x", building="yes", **{"building:levels": 2,
                                                                              "roof:height": "steep"})))
    assert bad == ["features[0] (id 'x'): property roof:height 'steep' is not a positive number; treated as missing"]


def test_gdal_other_tags_are_read():
    """ogr2ogr (and QGIS) reading a .osm / .osm.pbf file give each tag without a column of its own in one
    `other_tags` hstore string: height and building:levels were ignored, every building imported at the
    default 8 m without a note. Now they are read; a column wins over other_tags, a null column does not."""
    def gdal(ring, way, building, other):
        return {"type": "Feature", "properties": {"osm_id": None, "osm_way_id": way, "name": None, "type": None,
                                                  "building": building, "other_tags": other},
                "geometry": {"type": "MultiPolygon", "coordinates": [[ring]]}}

    data = fc(gdal(rect(0, 0, 10, 10), "101", "yes", '"building:levels"=>"4","roof:shape"=>"flat"'),
              gdal(rect(20, 0, 10, 10), "102", "yes", '"height"=>"21.5","name:de"=>"Haus \\"A\\""'),
              gdal(rect(40, 0, 10, 10), "103", None, '"building:part"=>"yes","min_height"=>"3","height"=>"9"'),
              gdal(rect(60, 0, 10, 10), "104", "yes", None),
              gdal(rect(80, 0, 10, 10), "105", None, '"landuse"=>"grass"'))
    city, notes = notes_of(data, align="none")
    assert [(b["height"], b.get("bottom", 0)) for b in city["buildings"]] == [(12, 0), (22, 0), (9, 3), (8, 0)]
    assert len(notes) == 1 and "skipped: not a building (no building tag, tagged landuse='grass')" in notes[0]


def test_notes_name_gdal_osm_ids():
    """GDAL's OSM driver writes osm_way_id (a closed way) or osm_id (a relation in its multipolygons layer) and no
    feature id: notes said only 'features[0]'. A null id no longer hides the properties' one either."""
    def f(ring, **props):
        return {"type": "Feature", "id": None, "properties": props,
                "geometry": {"type": "Polygon", "coordinates": [ring]}}

    data = fc(f(rect(0, 0, 10, 10), osm_id=None, osm_way_id="101", building="yes", height="-1"),
              f(rect(20, 0, 10, 10), osm_id="7", osm_way_id=None, building="yes", height="-1"),
              f(rect(40, 0, 10, 10), id=5, building="yes", height="-1"))
    _, notes = notes_of(data, align="none")
    assert [n.split(":")[0] for n in notes] == ["features[0] (id 'way/101')", "features[1] (id '7')",
                                                "features[2] (id 5)"]


def test_size_keeps_what_stands_in_the_field():
    """--size clipped the footprints to --margin (10 m) inside the field's sides, not to its edge: a building in
    that strip was 'dropped: outside the 100 x 60 m field' although it stands in the field, and one across the
    strip lost the part in it, so the route and the safety check flew through real walls there. Now what
    stands in the field is kept up to the format's 1 m from the sides, and the note says the cut is no wall."""
    from taichi_city.city import city_from_dict

    from test_geojson_real import LAT0, LON0, M_PER_DEG_LAT, M_PER_DEG_LON

    data = fc(feature(rect(10, 0, 10, 10), "mid", building="yes", height=9),
              feature(rect(-42, 0, 5, 10), "in_margin", building="yes", height=9),  # field x 3 to 8
              feature(rect(50, 0, 20, 10), "across", building="yes", height=9),  # field x 95 to 115
              feature(rect(60, 20, 10, 10), "outside", building="yes", height=9))  # field x 105 to 115
    start = (LON0 + 5 / M_PER_DEG_LON, LAT0 + 5 / M_PER_DEG_LAT)  # the field's centre: field x = local x + 45
    city, notes = notes_of(data, align="none", size=(100, 60, 30), start=start)
    assert len(city["buildings"]) == 3
    xs = [(min(x for x, _ in b["footprint"]), max(x for x, _ in b["footprint"])) for b in city["buildings"]]
    assert xs[0][0] == pytest.approx(55, abs=1) and xs[1] == pytest.approx((3, 8), abs=1)  # in_margin whole
    assert xs[2] == (pytest.approx(95, abs=1), 99)  # cut 1 m inside the side
    assert [n.split(":")[0] for n in notes] == ["features[2] (id 'across')", "features[3] (id 'outside')"]
    assert "cut 1 m inside the field's side (the cut is no real wall" in notes[0]
    assert "dropped: outside the 100 x 60 m field" in notes[1]
    city_from_dict(city)  # valid: 1 m from the side is the format's least gap


def test_coordinates_nested_too_shallow_or_deep_are_named():
    """A Polygon whose coordinates are one ring (a bracket level left out, a common hand-made slip) was
    'skipped: ring 0 needs at least 3 positions' although it has 5; it is now read as its outline, with a note.
    Other wrong depths say so instead of blaming ring 0's positions."""
    ring = rect(0, 0, 10, 10)

    def geo(fid, kind, coords):
        return {"type": "Feature", "id": fid, "properties": {"building": "yes"},
                "geometry": {"type": kind, "coordinates": coords}}

    data = fc(geo("flat", "Polygon", ring), geo("shallow_mp", "MultiPolygon", [rect(20, 0, 10, 10)]),
              geo("deep", "Polygon", [[rect(40, 0, 10, 10)]]),
              geo("mp_empty_part", "MultiPolygon", [[], [rect(60, 0, 10, 10)]]),
              {"type": "Feature", "id": "gc", "properties": {"building": "yes"}, "geometry": {
                  "type": "GeometryCollection",
                  "geometries": [{"type": "Polygon", "coordinates": [[]]},
                                 {"type": "Polygon", "coordinates": [rect(80, 0, 5, 5)]}]}})
    city, notes = notes_of(data, align="none")
    assert notes == [
        "features[0] (id 'flat'): its Polygon's coordinates are one ring, not a list of rings (a level of brackets "
        "missing): read as its outline",
        "features[1] (id 'shallow_mp'): skipped: its MultiPolygon's coordinates nest 3 levels of arrays deep, not 4 "
        "(a list of polygons, each a list of rings of [longitude, latitude] positions) (a Polygon's depth: is it one?)",
        "features[2] (id 'deep'): skipped: its Polygon's coordinates nest 4 levels of arrays deep, not 3 (a list of "
        "rings, each a list of [longitude, latitude] positions)",
        "features[3] (id 'mp_empty_part'): skipped polygon 0 of the MultiPolygon: it has no rings",
        "features[4] (id 'gc'): skipped polygon 0 of the MultiPolygon: ring 0 needs at least 3 positions"]
    assert sorted(round(Polygon(b["footprint"]).area) for b in city["buildings"]) == [25, 100, 100]


@pytest.mark.parametrize("data, words", [
    ({"version": 0.6, "generator": "Overpass API", "elements": [{"type": "way", "id": 1}]},
     "this is an Overpass API / OSM JSON response (an 'elements' array): convert it to GeoJSON"),
    ({"type": "Topology", "objects": {}}, "this is TopoJSON"),
    ([1, 2, 3], "got an array of 3 items: a file of features wraps them in"),
    ("a string", "got a string"),
    ({"features": []}, "got an object without 'type'"),
    ({"type": "FeatureCollection", "features": {"0": {"type": "Feature"}}},
     "the FeatureCollection's features must be an array of Features, got an object"),
])
def test_files_that_are_no_geojson_say_what_they_are(data, words):
    """An Overpass response, TopoJSON, an array or features that are an object were told only 'top level must be
    a GeoJSON FeatureCollection ...' or 'the FeatureCollection has no features' (which it had)."""
    with pytest.raises(GeoJSONError, match=re.escape(words)):
        city_from_geojson(data, "t", "t.geojson")


def test_a_json_array_of_features_is_their_collection(tmp_path):
    one = feature(rect(0, 0, 10, 10), "way/1", building="yes", height=7)
    src = tmp_path / "list.geojson"
    src.write_text(json.dumps([one, feature(rect(20, 0, 10, 10), "way/2", building="yes", height=9)]))
    r = run_city_gen("--from-geojson", str(src), "-o", str(tmp_path / "c.json"), "--no-png")
    assert r.returncode == 0 and "(2 buildings, field" in r.stdout.decode() and "; 2 features" in r.stdout.decode()


def test_projected_metres_without_a_crs_get_a_hint():
    """A QGIS / ogr2ogr export in UTM without its crs member: every feature 'not WGS84 longitude/latitude degrees',
    then only 'none of the 3 features is a usable building polygon'. The error now says what the numbers look like
    and how to fix it; a file with a few stray bad features does not get the hint."""
    def square(x, y):
        return [[x, y], [x + 10, y], [x + 10, y + 10], [x, y + 10], [x, y]]

    utm = fc(*[feature(square(500000 + 20 * k, 5200000), f"w{k}", building="yes") for k in range(3)])
    with pytest.raises(GeoJSONError, match=r"none of the 3 features .*nothing to import; their coordinates are no "
                                           r"longitude/latitude degrees .*ogr2ogr -t_srs EPSG:4326") as e:
        city_from_geojson(utm, "t", "t.geojson")
    assert len(e.value.notes) == 3
    mixed = fc(feature(square(500000, 5200000), "bad", building="yes"),
               feature(rect(0, 0, 10, 10), "ok", building="yes"))
    city, notes = notes_of(mixed)
    assert len(city["buildings"]) == 1 and "not WGS84 longitude/latitude degrees" in notes[0]
    with pytest.raises(GeoJSONError) as e:
        city_from_geojson(fc(feature(rect(0, 0, 10, 10), "p", building="no")), "t", "t.geojson")
    assert "crs" not in str(e.value)


def test_specks_dropped_as_slivers_do_not_size_the_field():
    """The field was sized about every feature, including those under 1 m2 dropped later as slivers: a 0.5 m2
    speck 600 m south of three houses made a 630 m deep field of empty metres, the default start at its corner
    600 m from any building. Now the field is sized about what can stand."""
    data = fc(feature(rect(0, 600, 10, 10), "a", building="yes"), feature(rect(30, 600, 10, 10), "b", building="yes"),
              feature(rect(5, 0, 0.7, 0.7), "speck", building="yes"))
    city, notes = notes_of(data, align="none")
    assert city["size"][:2] == [61, 31] or city["size"][:2] == [61, 30], city["size"]
    assert len(notes) == 1 and notes[0].startswith("features[2] (id 'speck'): dropped: 0.49 m2, under 1 m2")
    ys = [y for b in city["buildings"] for _, y in b["footprint"]]
    assert 10 <= min(ys) < 11


def test_a_start_inside_a_building_is_quoted_as_typed():
    """'start: [16.5, 17.5, 2.5] is inside building 0' named local voxel metres the user never typed; the line
    now quotes --start and says what to change (an altitude above the roof, unless the building is clipped)."""
    from test_geojson_real import LAT0, LON0, M_PER_DEG_LAT, M_PER_DEG_LON

    data = fc(feature(rect(0, 0, 10, 10), "way/7", building="yes", height=12),
              feature(rect(30, 0, 10, 10), "way/8", building="yes", height=200))
    inside = (LON0 + 5 / M_PER_DEG_LON, LAT0 + 5 / M_PER_DEG_LAT, 2)
    with pytest.raises(GeoJSONError, match=re.escape(f"t.geojson: --start {inside[0]:.10g} {inside[1]:.10g} 2 (the "
                                                     f"voxel at ") + r"[\d.]+, [\d.]+, 2\.5" + re.escape(
            " m in the field) is inside building 0 (features[0] (id 'way/7')); give a point in the open, or an "
            "altitude at or above its roof (12 m)")):
        city_from_geojson(data, "t", "t.geojson", start=inside)
    city, _ = notes_of(data, start=inside[:2] + (12,))
    assert city["start"][2] == 12.5
    tower = (LON0 + 35 / M_PER_DEG_LON, LAT0 + 5 / M_PER_DEG_LAT, 50)
    with pytest.raises(GeoJSONError, match=r"inside building 1 \(features\[1\] \(id 'way/8'\)\); give a point in the "
                                           r"open$"):
        city_from_geojson(data, "t", "t.geojson", start=tower, max_height=100)


def test_strict_accepts_what_size_and_max_height_were_given_for():
    """--strict with --max-height 12 refused any file with a building over 12 m ('20 m tall, cut at 12 m ... (--strict
    refuses at the first problem)'), and with --size any building across the field's side: the cut the options ask
    for is no problem of the file. A problem of the file is still refused."""
    from test_geojson_real import LAT0, LON0, M_PER_DEG_LAT, M_PER_DEG_LON

    data = fc(feature(rect(0, 0, 10, 10), "tall", building="yes", height=20),
              feature(rect(20, 0, 10, 10), "low", building="yes", height=9),
              feature(rect(200, 0, 10, 10), "far", building="yes", height=9))
    start = (LON0 + 15 / M_PER_DEG_LON, LAT0 + 30 / M_PER_DEG_LAT)
    city, notes = city_from_geojson(data, "t", "t.geojson", strict=True, max_height=12, size=(60, 60, 30),
                                    start=start)
    assert {n.kind for n in notes} == {"clipped", "outside"} and len(city["buildings"]) == 2
    assert any("(id 'tall'): 20 m tall, cut at 12 m" in str(n) for n in notes)
    data["features"][1]["properties"]["height"] = "tall"
    with pytest.raises(GeoJSONError, match="'low'.*height 'tall'.*--strict refuses"):
        city_from_geojson(data, "t", "t.geojson", strict=True, max_height=12, size=(60, 60, 30), start=start)


def test_a_speck_is_not_said_to_lie_on_a_line():
    """The note of a footprint that vanishes on the centimetre grid told a 0.1 mm square 'its positions lie on one
    line' (its width, 2 x area / perimeter, is under 1 cm too); a speck is 'under a centimetre across'."""
    from test_geojson_real import LAT0, LON0, M_PER_DEG_LAT, M_PER_DEG_LON

    side = 0.0001
    speck = [[LON0 + x * side / M_PER_DEG_LON, LAT0 + y * side / M_PER_DEG_LAT]
             for x, y in ((0, 0), (1, 0), (1, 1), (0, 1), (0, 0))]
    _, notes = notes_of(fc(feature(speck, "speck", building="yes"), feature(rect(10, 0, 10, 10), "ok", building="yes")))
    assert len(notes) == 1 and notes[0].startswith("features[0] (id 'speck'): dropped: it is under a centimetre "
                                                   "across (1e-08 m2)"), notes


def test_degrees_under_a_crs_of_metres_get_a_hint():
    """A file in longitude/latitude whose crs member names metres (EPSG:3857, a UTM zone: a mislabelled export)
    is reprojected into millimetre specks near (0, 0): every feature dropped, then only 'no building is left once
    the geometries are cleaned'. The error now says what the coordinates look like."""
    data = fc(feature(rect(0, 0, 10, 10), "a", building="yes"), feature(rect(20, 0, 10, 10), "b", building="yes"))
    for name in ("EPSG:3857", "EPSG:25832"):
        data["crs"] = {"type": "name", "properties": {"name": name}}
        with pytest.raises(GeoJSONError, match=re.escape(
                "no building is left once the geometries are cleaned (see the notes); nothing to import; every "
                f"coordinate lies within +-180 and +-90, as degrees do, but the crs member names metres ({name}): "
                "if they are longitude/latitude, leave the crs member out")):
            city_from_geojson(data, "t", "t.geojson")
    data["crs"] = {"type": "name", "properties": {"name": "urn:ogc:def:crs:OGC:1.3:CRS84"}}
    assert len(city_from_geojson(data, "t", "t.geojson")[0]["buildings"]) == 2


def test_the_city_file_gets_the_usual_permissions(tmp_path):
    """city_gen.py writes through a temporary file (mkstemp: mode 0600) and renamed it as it was: the city JSON was
    private to its owner (-rw-------) beside a -rw-r--r-- PNG, unlike any file the user writes. Now the umask
    decides, as for open()."""
    import os
    import stat
    import subprocess
    import sys

    src = tmp_path / "a.geojson"
    src.write_text(json.dumps(fc(feature(rect(0, 0, 10, 10), "way/1", building="yes"))))
    for umask, mode in ((0o022, 0o644), (0o077, 0o600)):
        out = tmp_path / f"c{umask:o}.json"
        r = subprocess.run([sys.executable, str(TOOL), "--from-geojson", str(src), "-o", str(out)], cwd=ROOT,
                           capture_output=True, timeout=120, preexec_fn=lambda u=umask: os.umask(u))
        assert r.returncode == 0, r.stderr.decode()
        assert stat.S_IMODE(out.stat().st_mode) == mode
        assert stat.S_IMODE(out.with_suffix(".png").stat().st_mode) == mode


def test_an_underground_building_is_skipped():
    """OSM maps underground structures (a car park, a bunker, a metro hall) as building=* with location=underground;
    they were imported as blocks standing on the ground, an obstacle and facades that are not there."""
    data = fc(feature(rect(0, 0, 30, 30), "way/1", building="yes", location="underground", height=6),
              feature(rect(40, 0, 10, 10), "way/2", building="yes", location="overground"),
              feature(rect(60, 0, 10, 10), "way/3", building="yes", **{"building:levels:underground": 2}))
    city, notes = notes_of(data, align="none")
    assert len(city["buildings"]) == 2
    assert notes == ["features[0] (id 'way/1'): skipped: not a building (tagged location=underground: it stands "
                     "below the ground, no obstacle and no facade)"]


def test_gzip_is_read_zip_and_binary_are_named(tmp_path):
    """A gzip-compressed file (Microsoft's footprints ship as .geojsonl.gz) was 'binary data (byte 0x8b at offset
    1) ... re-encode it, e.g. iconv -f latin1 -t utf-8', advice that turns nothing binary into GeoJSON; so were a
    zip archive and any binary file. A gzip file is now read (bounded once decompressed), the others are named."""
    import gzip

    from taichi_city.geojson import MAX_FILE_BYTES, load_geojson

    data = fc(feature(rect(0, 0, 10, 10), "way/1", building="yes"))
    (tmp_path / "a.geojson.gz").write_bytes(gzip.compress(json.dumps(data).encode()))
    assert load_geojson(tmp_path / "a.geojson.gz") == data
    lines = "\n".join(json.dumps(f) for f in data["features"] * 2)
    (tmp_path / "b.geojsonl.gz").write_bytes(gzip.compress(lines.encode()))
    assert len(load_geojson(tmp_path / "b.geojsonl.gz")["features"]) == 2
    (tmp_path / "cut.gz").write_bytes(gzip.compress(json.dumps(data).encode())[:30])
    with pytest.raises(GeoJSONError, match="gzip-compressed, but it cannot be decompressed"):
        load_geojson(tmp_path / "cut.gz")
    with gzip.open(tmp_path / "bomb.gz", "wb", compresslevel=1) as z:  # 257 MiB of spaces in a few hundred kB
        for _ in range(257):
            z.write(b" " * 2**20)
    with pytest.raises(GeoJSONError, match=f"over {MAX_FILE_BYTES:,} bytes once decompressed"):
        load_geojson(tmp_path / "bomb.gz")
    import zipfile

    with zipfile.ZipFile(tmp_path / "c.zip", "w") as z:
        z.writestr("c.geojson", json.dumps(data))
    with pytest.raises(GeoJSONError, match="a zip archive, not GeoJSON text: extract the GeoJSON file"):
        load_geojson(tmp_path / "c.zip")
    (tmp_path / "p.png").write_bytes(b"\x89PNG\r\n\x1a\n\0\0\0\rIHDR" + bytes(range(256)))
    with pytest.raises(GeoJSONError) as e:
        load_geojson(tmp_path / "p.png")
    assert "binary data (byte 0x89 at offset 0), not GeoJSON's UTF-8 text" in str(e.value)
    assert "iconv" not in str(e.value)


def test_coordinates_written_as_strings_are_read_as_numbers():
    """Some converters (CSV to GeoJSON, spreadsheets) write coordinates as strings: the feature was 'skipped: ring
    0 has a position that is not [longitude, latitude]: ['24.94', '60.17']'. A string that spells a number is now
    read as it, with a note; one that does not is still refused."""
    ring = [[str(lon), f"{lat}"] for lon, lat in rect(0, 0, 10, 10)]
    data = fc(feature(ring, "s", building="yes"), feature(rect(20, 0, 10, 10), "n", building="yes"),
              feature([["east", "north"]] + rect(40, 0, 10, 10)[1:], "w", building="yes"))
    city, notes = notes_of(data, align="none")
    assert len(city["buildings"]) == 2
    assert notes[0] == (f"features[0] (id 's'): 10 coordinates are strings of a number (such as \"{ring[0][0]}\"), "
                        f"not numbers: read as numbers")
    assert notes[1].startswith("features[2] (id 'w'): skipped: ring 0 has a position that is not [longitude, latitude]")
    a, b = city["buildings"]
    assert Polygon(a["footprint"]).area == pytest.approx(Polygon(b["footprint"]).area, abs=0.01)
    with pytest.raises(GeoJSONError, match="strings of a number"):
        city_from_geojson(data, "t", "t.geojson", strict=True)


def test_features_one_after_another_however_laid_out(tmp_path):
    """jq '.features[]' file.geojson writes each feature pretty-printed, one after another: c9e46cb's reading
    one text a line refused it ('not valid JSON (line 1, column 2 ...)'); any layout of texts is read now."""
    from taichi_city.geojson import load_geojson

    feats = [feature(rect(20 * k, 0, 10, 10), f"way/{k}", building="yes") for k in range(3)]
    (tmp_path / "jq.geojson").write_text("\n".join(json.dumps(f, indent=2) for f in feats) + "\n")
    assert load_geojson(tmp_path / "jq.geojson")["features"] == feats
    (tmp_path / "tight.geojson").write_text("".join(json.dumps(f) for f in feats))
    assert load_geojson(tmp_path / "tight.geojson")["features"] == feats


def test_holes_that_fill_the_outline_are_named():
    """A polygon whose hole is its outline (an export that wrote the courtyard ring twice) was 'dropped: nothing is
    left of it on the centimetre grid', and after 1263a2d 'its positions lie on one line': it spans 10 m. Now the
    note says the holes cover it."""
    ring = rect(0, 0, 10, 10)
    data = fc({"type": "Feature", "id": "donut", "properties": {"building": "yes"},
               "geometry": {"type": "Polygon", "coordinates": [ring, ring[::-1]]}},
              feature(rect(20, 0, 10, 10), "ok", building="yes"))
    city, notes = notes_of(data, align="none")
    assert len(city["buildings"]) == 1
    assert notes[-1] == "features[0] (id 'donut'): dropped: its holes cover all of its outline (100 m2)", notes


def test_a_polygon_drawn_across_the_antimeridian_is_read():
    """A building drawn across the antimeridian with longitudes past 180 (179.9998 to 180.0001, not cut there as RFC
    7946 asks) was skipped as 'not WGS84 longitude/latitude degrees', and with no other feature the error then
    suggested metres of a projected CRS. Now it is read, with a note, at its true size."""
    lat, m_lon = -16.5, 1 / 106_700.0  # degrees of longitude per metre at 16.5 S, roughly
    ring = [[179.9998 + x * m_lon, lat + y / 110_600.0] for x, y in ((0, 0), (30, 0), (30, 10), (0, 10), (0, 0))]
    assert ring[1][0] > 180
    city, notes = notes_of(fc(feature(ring, "way/1", building="yes")), align="none")
    (b,) = city["buildings"]
    assert Polygon(b["footprint"]).area == pytest.approx(300, rel=0.02)
    assert len(notes) == 1 and "a longitude beyond +-180 (180.00008" in notes[0] and "(-179.99991" in notes[0]
    with pytest.raises(GeoJSONError, match="nothing to import") as e:  # far beyond: still refused
        city_from_geojson(fc(feature([[p[0] + 5, p[1]] for p in ring], "w", building="yes")), "t", "t.geojson")
    assert "not WGS84 longitude/latitude degrees" in str(e.value.notes[0])


def test_keys_in_capitals_are_read():
    """Open data born as shapefiles (ogr2ogr of a city's building layer) spell columns in capitals: HEIGHT 23.5 was
    ignored and the building imported at the default 8 m without a note. An exact lowercase key still wins."""
    data = fc(feature(rect(0, 0, 10, 10), "a", HEIGHT=23.5), feature(rect(20, 0, 10, 10), "b", Height="12 m"),
              feature(rect(40, 0, 10, 10), "c", height=9, HEIGHT=30),
              feature(rect(60, 0, 10, 10), "d", **{"BUILDING:LEVELS": "4", "MIN_HEIGHT": 3}))
    city, notes = notes_of(data, align="none")
    assert [(b["height"], b.get("bottom", 0)) for b in city["buildings"]] == [(24, 0), (12, 0), (9, 0), (12, 3)]
    assert notes == []


def test_layout_options_with_an_import_are_refused(tmp_path):
    """city_gen.py --from-geojson ms.geojson --height 30 (meant for Microsoft's untagged footprints) wrote every
    building at the default 8 m without a word: the random layout's options were ignored. They are refused in
    one line now, pointing at --default-height; the import's own options still work."""
    src = tmp_path / "a.geojson"
    src.write_text(json.dumps(fc(feature(rect(0, 0, 10, 10), "w", confidence=0.9))))
    out = tmp_path / "c.json"
    line = one_line(run_city_gen("--from-geojson", str(src), "-o", str(out), "--height", "30"))
    assert line == ("city_gen.py: error: --height applies to a random layout, not to --from-geojson: an import takes "
                    "its footprints and heights from the file (--default-height sets the height of a feature "
                    "without one)")
    line = one_line(run_city_gen("--from-geojson", str(src), "-o", str(out), "-n", "5", "--style", "grid"))
    assert "--buildings, --style apply to a random layout" in line and not out.exists()
    r = run_city_gen("--from-geojson", str(src), "-o", str(out), "--default-height", "30", "--margin", "5",
                     "--no-png")
    assert r.returncode == 0 and json.loads(out.read_text())["buildings"][0]["height"] == 30


@pytest.mark.parametrize("text, metres, noted", [("12,5", 12.5, False), ("1,234", 1.234, True),
                                                 ("12,500 m", 12.5, True), ("12.5", 12.5, False)])
def test_a_comma_that_could_separate_thousands_is_noted(text, metres, noted):
    """'12,5' is a decimal comma; '1,234' reads the same way (1.234 m) but could be a thousands separator
    (1234 m, then over the plausible height): it is read as a decimal comma with a note, and --strict refuses."""
    data = fc(feature(rect(0, 0, 10, 10), "a", building="yes", height=text))
    city, notes = notes_of(data, align="none")
    assert city["buildings"][0]["height"] == pytest.approx(max(1.0, round(metres)), abs=1)
    assert any("decimal comma" in n for n in notes) == noted
    if noted:
        with pytest.raises(GeoJSONError, match="decimal comma"):
            city_from_geojson(data, "t", "t.geojson", strict=True)


def test_notes_of_one_kind_are_folded_after_fifty(tmp_path):
    """A file of many alike flaws (open-buildings exports write height -1 on every footprint) prints 50 notes of
    the kind, then one line with the count of the rest; --all-notes prints every one. The import is the same."""
    data = fc(*(feature(rect(20 * (i % 10), 20 * (i // 10), 8, 8), f"f{i}", building="yes", height=-1)
                for i in range(62)))
    src = tmp_path / "many.geojson"
    src.write_text(json.dumps(data))
    folded = run_city_gen("--from-geojson", str(src), "-o", str(tmp_path / "a.json"), "--no-png")
    every = run_city_gen("--from-geojson", str(src), "-o", str(tmp_path / "b.json"), "--no-png", "--all-notes")
    assert folded.returncode == every.returncode == 0, folded.stderr.decode()
    lines = folded.stderr.decode().splitlines()
    height = [ln for ln in lines if "is not a positive number" in ln]
    assert len(height) == 50
    assert any(ln.startswith("note: ... and 12 more 'height' notes") for ln in lines), lines[-3:]
    assert len([ln for ln in every.stderr.decode().splitlines() if "is not a positive number" in ln]) == 62
    a, b = (json.loads((tmp_path / f"{n}.json").read_text()) for n in "ab")
    assert {**a, "name": ""} == {**b, "name": ""}  # the name follows the file's


def test_untagged_footprints_beside_tagged_ones_are_kept_when_asked():
    """OSM buildings merged with an untagged footprint dataset: the untagged ones are skipped by default (no
    building tag, unlike the file's others: a park or parking lot looks the same), with a note naming
    --keep-untagged; with it they are buildings of the default height."""
    data = fc(feature(rect(0, 0, 10, 10), "osm", building="yes", height=12),
              feature(rect(30, 0, 10, 10), "ms", confidence=0.9))
    city, notes = notes_of(data, align="none")
    assert len(city["buildings"]) == 1 and any("--keep-untagged imports them" in n for n in notes)
    city, notes = notes_of(data, align="none", keep_untagged=True)
    assert sorted(b["height"] for b in city["buildings"]) == [8, 12] and notes == []
