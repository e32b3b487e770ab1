"""GeoJSON import: building polygons in WGS84 longitude/latitude to a city of extruded footprints.

The import is forgiving by default: it reads the whole file, imports what it can and returns one `Note`
per problem, each naming the feature by index and id. `strict=True` refuses the file at the first problem.
The rules, in the order they are applied (the README lists them with the figures of the bundled extracts):

1. Features that are not Polygon / MultiPolygon features are skipped (a GeometryCollection keeps its polygons; a
   closed LineString tagged as a building is its outline), and so are those that are not buildings
   by their OSM tags (`building=no`; no `building` / `building:part` tag but `landuse`, `amenity`, ...;
   no building tag in a file whose other features have one: see `NON_BUILDING_KEYS`); rings that are not valid polygons
   are repaired with shapely's `make_valid` (the reason is in the note), outline and holes apart: a hole
   only removes area (one outside its outline is dropped with a note) and zero-area spurs are left out. A
   geometry GEOS still cannot clean skips its feature with a note. Each Polygon, and each part of a
   MultiPolygon, is one building.
2. An exact duplicate (same geometry, heights and `building:part` as an earlier feature) is dropped.
3. Heights: the top is `height` (metres), else `building:levels` x `LEVEL_HEIGHT_M`, else the default; the
   bottom is `min_height`, else `building:min_level` x `LEVEL_HEIGHT_M`, else 0. A value that is zero,
   negative or not a number counts as missing (with a note). Both are rounded to whole metres; a part
   thinner than 1 m is kept 1 m thick, one with a bottom but no top is one storey thick.
4. Coordinates (reprojected first from the CRS a legacy `crs` member names, such as UTM: `_source_crs`) become
   local metres in the `LocalFrame` (transverse Mercator, pyproj) about the field's
   (0, 0) corner `origin_lonlat` (the field is sized about the footprints' mean vertex, its longitude a
   circular mean, so a city across the antimeridian is one field), turned by `rotation_deg` so that the
   grid's axes follow the walls: by default (`align="auto"`) the dominant wall direction, the peak of the
   walls' directions modulo 90 degrees weighted by facade area (`dominant_wall_angle`); `align="none"` keeps
   x east and y north. A wall along the grid is one flat row of voxel faces that 4 headings fly straight;
   a turned one is a staircase. Vertices under 1 cm apart are merged and every vertex is snapped to the
   centimetre (shapely `remove_repeated_points`, `set_precision`).
5. `size` clips the footprints to a field of that size centred on `start` (or on the footprints);
   `max_height` cuts every building at that altitude, and the ceiling of `size` cuts those that would come
   closer than 1 m to it. A cut building is marked `"clipped"` and stands to the field's ceiling (city.py's
   format), so no flight and no planner passes over its cut roof and the safety check gives it no top.
   The field's extent is checked against the voxel budget before anything is rasterised.
6. An outline (a feature without `building:part`) that holds `building:part` features is replaced by its
   parts, as in OSM's Simple 3D Buildings; what no part covers stays at the outline's height, and so does
   a walled-in space under a part that starts above the ground (a tower part on a podium the outline draws).
7. Overlaps, taken from the tallest building down: where two solids overlap in plan and in height, the
   taller keeps the overlap and the lower one loses it (the union of the two solids); a building inside
   a lower one that starts above it (a tower's part on a podium) is stacked on the lower one's roof instead,
   and one that fits under a higher one's bottom is cut there. A building left with nothing is merged into
   the other. Pieces under `SLIVER_M2` are dropped.
8. Polygons covering no 1 m voxel centre are dropped; pairs of buildings closer than 1 m (but not touching)
   are noted, as their voxels close the gap.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon, box
from tqdm import tqdm

from .city import DEFAULT_FOOTPRINT_HEIGHT_M, EDGE_MARGIN_M, EMPTY, MAX_VOXELS, CityError, Footprint, city_from_dict
from .citygen import DEFAULT_MARGIN_M, PROGRESS_MIN_BUILDINGS
from .geo import GeoError, LocalFrame, check_lonlat

LEVEL_HEIGHT_M = 3.0
"""Height of one storey for `building:levels` and `building:min_level`."""
COORD_GRID_M = 0.01
"""Local coordinates are snapped to centimetres (vertices made by resolving overlaps keep `NEW_DECIMALS`)."""
NEW_DECIMALS = 6
"""Decimals kept for vertices created by overlap resolution, so that shared walls match exactly."""
SLIVER_M2 = 1.0
"""Pieces of footprint (and overlaps) smaller than this are slivers."""
GAP_M = 1.0
"""Buildings closer than this (and not touching) are noted: one 1 m voxel closes the gap."""
DEFAULT_HEADROOM_M = 10
"""Free air above the tallest building, metres (at least the format's 1 m)."""
MAX_FILE_BYTES = 256 * 2**20
"""Largest GeoJSON file read."""
MAX_RING_POINTS = 5_000
"""Rings with more vertices are simplified, with a note: building outlines have a few hundred at most, and the
city format refuses buildings of over `city.MAX_POINTS_PER_BUILDING` points."""
ALIGN_BIN_DEG = 0.25
"""Bin of the wall-direction histogram of `dominant_wall_angle`, degrees."""
ALIGN_WINDOW_DEG = 1.5
"""Half-width of the triangular window that smooths that histogram, and of the peak's refinement, degrees."""
PART_SHARE = 0.5
ENCLOSED_TOL_M = 0.05
"""The space under a raised part is walled in when its outline is within this of the walls around it."""
FOOT_M = 0.3048
"""One international foot, metres: OSM allows `height` in feet ("40 ft", "40'", "12'6\"")."""
FEET = re.compile(r"(\d+(?:\.\d+)?)\s*(?:ft|feet|foot|')\s*(?:(\d+(?:\.\d+)?)\s*(?:in|inch|inches|\"))?")
MAX_PLAUSIBLE_M = 1000.0
"""A height or bottom above this (the tallest building is 828 m) is a data error and counts as missing."""
LENGTH_KEYS = frozenset({"height", "min_height", "roof:height"})
"""Properties that are lengths (feet are converted); the `building:*level` ones count storeys."""
"""A `building:part` belongs to the outline that holds at least this share of its area."""
BUILDING_KEYS = ("building", "building:part")
NON_BUILDING_KEYS = ("landuse", "landcover", "natural", "leisure", "highway", "area:highway", "amenity", "parking",
                     "waterway", "water", "railway", "boundary", "place", "barrier", "public_transport")
"""OSM keys of areas that are not buildings (a park, a parking lot, a pond): a feature with one of them and no
`building` / `building:part` tag is skipped. So is one without any building tag in a file whose other features
have one (an export of everything in an area), and one tagged `building=no`."""


class GeoJSONError(ValueError):
    """A GeoJSON file that cannot be imported; the message names the file and the feature.

    `notes` holds the problems found before the one that stopped the import (printed before the error)."""

    def __init__(self, message: str, notes: list[Note] | None = None):
        super().__init__(message)
        self.notes = notes or []


@dataclass(frozen=True)
class Note:
    """One thing the import did to a feature. `kind` groups notes for the summary (see `NOTE_KINDS`)."""

    kind: str
    text: str

    def __str__(self) -> str:
        return self.text


NOTE_KINDS = {
    "crs": "coordinates reprojected from the file's crs to WGS84",
    "skipped": "skipped: not a polygon, or unusable geometry",
    "duplicate": "dropped: exact duplicate of an earlier feature",
    "height": "height or bottom missing, zero or unparsable: fallback used",
    "feet": "height given in feet: converted to metres",
    "roof": "top from building:levels plus the roof (roof:height or roof:levels)",
    "repaired": "invalid polygon repaired (make_valid) or simplified",
    "parts": "outline replaced by its building:parts",
    "stacked": "stacked on the roof of the building it stands in",
    "overlap": "overlap resolved: the taller keeps it",
    "merged": "merged into a taller building that covers it",
    "sliver": f"dropped: a piece under {SLIVER_M2:g} m2",
    "tiny": "dropped: covers no 1 m voxel centre",
    "clipped": "clipped by --size or --max-height",
    "outside": "dropped: outside the --size field or above --max-height",
    "gap": f"closer than {GAP_M:g} m to another building: the voxels close the gap",
    "walled": "closes a walled-in space no drone reaches: its walls cannot be inspected",
}
"""Every note kind, with what it means (the README table's columns)."""
INFO_KINDS = frozenset({"crs", "parts", "stacked", "feet", "roof"})
ASKED_KINDS = frozenset({"clipped", "outside"})
"""Note kinds that only --size and --max-height cause, doing what they were given for: `strict` accepts them too."""
"""Note kinds that describe the data's own structure, not a problem: `strict` accepts them."""


# ------------------------------------------------------------------------------------------ reading


def load_geojson(path: str | Path) -> Any:
    """Parse a GeoJSON file, raising `GeoJSONError` in one line when it cannot be read or is not JSON."""
    path = Path(path)
    try:
        if path.is_dir():
            raise GeoJSONError(f"{path}: is a directory, not a GeoJSON file")
        if path.stat().st_size > MAX_FILE_BYTES:
            raise GeoJSONError(f"{path}: {path.stat().st_size:,} bytes; the import reads at most "
                               f"{MAX_FILE_BYTES:,} (cut the area first)")
        with path.open("rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)  # a pipe (/dev/stdin) is read too; a device like /dev/zero stops here
    except OSError as e:
        raise GeoJSONError(f"{path}: cannot read the GeoJSON file ({e.strerror})") from None
    if len(raw) > MAX_FILE_BYTES:
        raise GeoJSONError(f"{path}: over {MAX_FILE_BYTES:,} bytes; the import reads at most {MAX_FILE_BYTES:,} "
                           f"(cut the area first)")
    if raw[:2] == b"\x1f\x8b":  # gzip, as large extracts ship (Microsoft's footprints: .geojsonl.gz)
        import gzip
        import io
        import zlib

        try:
            with gzip.GzipFile(fileobj=io.BytesIO(raw)) as z:
                raw = z.read(MAX_FILE_BYTES + 1)
        except (OSError, EOFError, zlib.error) as e:
            raise GeoJSONError(f"{path}: gzip-compressed, but it cannot be decompressed ({e or 'truncated'})") from None
        if len(raw) > MAX_FILE_BYTES:
            raise GeoJSONError(f"{path}: over {MAX_FILE_BYTES:,} bytes once decompressed; the import reads at most "
                               f"{MAX_FILE_BYTES:,} (cut the area first)")
    if raw[:4] == b"PK\x03\x04":
        raise GeoJSONError(f"{path}: a zip archive, not GeoJSON text: extract the GeoJSON file from it first "
                           f"(e.g. unzip -l to list it)")
    wide = _wide_encoding(raw)  # before decoding: without a BOM, ASCII in UTF-16 is valid UTF-8 full of NULs
    if wide:
        raise GeoJSONError(f"{path}: {wide.upper()} text, not UTF-8; GeoJSON must be UTF-8 (RFC 7946): re-encode "
                           f"it, e.g. iconv -f {wide} -t utf-8")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        if b"\0" in raw[:4096]:  # no text at all: re-encoding would not help
            raise GeoJSONError(f"{path}: binary data (byte 0x{raw[e.start]:02x} at offset {e.start}), not GeoJSON's "
                               f"UTF-8 text (RFC 7946): is it the file meant?") from None
        raise GeoJSONError(f"{path}: not UTF-8 text (byte 0x{raw[e.start]:02x} at offset {e.start}); GeoJSON must be "
                           f"UTF-8 (RFC 7946): re-encode it, e.g. iconv -f latin1 -t utf-8") from None
    try:
        try:
            return json.loads(text)
        except json.JSONDecodeError:
            sequence = _feature_sequence(text)
            if sequence is None:
                raise
            return sequence
    except json.JSONDecodeError as e:
        raise GeoJSONError(f"{path}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    except RecursionError:
        raise GeoJSONError(f"{path}: JSON nested too deeply to parse (GeoJSON needs at most 5 levels of "
                           f"arrays)") from None
    except ValueError as e:  # an integer of more than sys.get_int_max_str_digits() digits
        raise GeoJSONError(f"{path}: not usable JSON: {str(e).split(':')[0].lower()} (no coordinate or height "
                           f"has that many digits)") from None


def _feature_sequence(text: str) -> dict | None:
    """The FeatureCollection of a sequence of GeoJSON texts, each a Feature (or geometry): newline-delimited
    GeoJSON (GeoJSONL, as Microsoft's building footprints ship; ogr2ogr -f GeoJSONSeq), RFC 8142's text sequence
    (each text after an RS character, 0x1e) or texts one after another however laid out (jq '.features[]').
    None when the first text is not a Feature or geometry (then the file is no sequence); a later text that is
    not JSON raises `json.JSONDecodeError` at its place in `text`, and one that is no Feature is kept, for the
    import to skip with a note."""
    decoder, gaps = json.JSONDecoder(), re.compile(r"[\s\x1e]*")
    features, pos = [], gaps.match(text).end()
    while pos < len(text):
        try:
            item, pos = decoder.raw_decode(text, pos)
        except json.JSONDecodeError:
            if not features:
                return None
            raise
        if isinstance(item, dict) and item.get("type") in GEOMETRY_TYPES:
            item = {"type": "Feature", "properties": {}, "geometry": item}
        elif not features and not (isinstance(item, dict) and item.get("type") == "Feature"):
            return None
        features.append(item)
        pos = gaps.match(text, pos).end()
    if len(features) < 2 and "\x1e" not in text:
        return None
    return {"type": "FeatureCollection", "features": features}


def _wide_encoding(raw: bytes) -> str | None:
    """"utf-16" / "utf-32" when `raw` is text in one of them (a byte order mark, as Windows tools write it, or
    an ASCII first character padded with NUL bytes), else None."""
    if raw.startswith((b"\xff\xfe\0\0", b"\0\0\xfe\xff")):
        return "utf-32"
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):
        return "utf-16"
    head = raw[:4]
    if len(head) == 4 and (head[1:] == b"\0\0\0" or head[:3] == b"\0\0\0") and any(head):
        return "utf-32"
    if len(head) == 4 and ((head[1] == head[3] == 0 and head[0] and head[2])
                           or (head[0] == head[2] == 0 and head[1] and head[3])):
        return "utf-16"
    return None


# ------------------------------------------------------------------------------------------ the import


@dataclass
class _Solid:
    """A building being imported: plan in degrees then local metres, z from `bottom` to `top` (metres)."""

    n: int  # feature index
    label: str
    geom: Any  # shapely Polygon / MultiPolygon
    top: int
    bottom: int
    part: bool
    notes: list[Note] = field(default_factory=list)
    clipped: bool = False  # cut by --max-height or the --size ceiling: the real building goes on above `top`


class _Report:
    """Collects notes; in strict mode the first problem raises."""

    def __init__(self, source: str, strict: bool):
        self.source, self.strict, self.notes = source, strict, []

    def note(self, kind: str, label: str, text: str) -> None:
        line = f"{label}: {text}"
        if self.strict and kind not in INFO_KINDS | ASKED_KINDS:
            raise GeoJSONError(f"{self.source}: {line} (--strict refuses at the first problem)", self.notes)
        self.notes.append(Note(kind, line))

    def fail(self, text: str, explained_by_notes: bool = False) -> None:
        """Stop the import; the notes so far go with the error only when they explain it."""
        raise GeoJSONError(f"{self.source}: {text}", self.notes if explained_by_notes else None)


def city_from_geojson(
    data: Any,
    name: str,
    source: str = "<geojson>",
    margin: int = DEFAULT_MARGIN_M,
    headroom: int = DEFAULT_HEADROOM_M,
    default_height: int = DEFAULT_FOOTPRINT_HEIGHT_M,
    cell: tuple[int, int] = (1, 2),
    *,
    strict: bool = False,
    size: tuple[int, int, int] | None = None,
    start: tuple[float, ...] | None = None,
    max_height: int | None = None,
    align: str | float = "auto",
    keep_untagged: bool = False,
) -> tuple[dict[str, Any], list[Note]]:
    """The city dict of a FeatureCollection (validated by `city_from_dict`) and the notes of the import.

    `size` (x, y, z metres) fixes the field, centred on `start` if given, else on the footprints, and clips what
    crosses its edge;
    `start` is the drone's start as (lon, lat) or (lon, lat, altitude metres), default the field's corner;
    `max_height` cuts buildings at that altitude (and sets the ceiling with `headroom` unless `size` does);
    `align`: "auto" turns the grid to the dominant wall direction, "none" keeps x east, a number of degrees
    turns the field's x axis that far counter-clockwise from east (the city's `rotation_deg`);
    `keep_untagged` imports footprints without tags in a file whose other features are tagged (OSM buildings
    merged with an untagged footprint dataset), which are skipped by default as no buildings.
    """
    rep = _Report(source, strict)
    rotation = _align_option(align, rep)
    if margin < 1 or headroom < 1 or default_height < 1:
        rep.fail("margin, headroom and default height must be at least 1 m")
    if max_height is not None and max_height < 1:
        rep.fail(f"--max-height must be at least 1 m, got {max_height}")
    if size is not None and min(size[:2]) < 2 * margin + 1:
        rep.fail(f"--size {list(size)}: X and Y must be at least {2 * margin + 1} m, to leave room inside the "
                 f"{margin} m margin (--margin) on each side")
    if size is not None and size[2] < 2 * EDGE_MARGIN_M + 1:
        rep.fail(f"--size {list(size)}: Z must be at least {2 * EDGE_MARGIN_M + 1} m (buildings taller than Z - "
                 f"{EDGE_MARGIN_M} m are cut at the ceiling, each with a note)")
    collection = as_feature_collection(data)
    if collection is None:
        rep.fail("top level must be a GeoJSON FeatureCollection, Feature or geometry (RFC 7946)"
                 + _top_level_hint(data))
    data = collection
    features = data.get("features")
    if features is not None and not isinstance(features, list):
        rep.fail(f"the FeatureCollection's features must be an array of Features, got {_json_kind(features)}")
    if not features:
        rep.fail("the FeatureCollection has no features")
    transformer = _source_crs(data.get("crs"), rep)
    degrees_as_metres = False  # a crs of metres over coordinates that all look like degrees: a mislabelled file?
    if transformer is not None:
        degrees_as_metres = transformer.source_crs.is_projected and _all_within_degrees(features)
        features = [_reprojected(f, transformer) for f in features]

    solids = _read_features(features, default_height, rep, keep_untagged)
    solids = _drop_duplicates(solids, rep)
    if not solids:
        what = "the feature is not" if len(features) == 1 else f"none of the {len(features):,} features is"
        projected = sum(NOT_DEGREES in n.text for n in rep.notes)
        hint = ("; their coordinates are no longitude/latitude degrees (metres of a projected CRS such as UTM?): "
                "name it in a crs member, or reproject the file, e.g. ogr2ogr -t_srs EPSG:4326 out.geojson in.geojson"
                if projected and projected * 2 >= len(features) else "")
        rep.fail(f"{what} a usable building polygon; nothing to import{hint}",
                 explained_by_notes=True)

    if max_height is not None:
        if all(s.top > max_height for s in solids):
            lowest = min(s.top for s in solids)
            rep.fail(f"--max-height {max_height} m is below every building (the lowest roof is {lowest} m); "
                     f"nothing would be imported whole")
        solids = _cap_height(solids, max_height, rep)

    # Project about the footprints' centre to size the field; then re-project about the field's corner.
    lonlat = np.concatenate([np.asarray(p.exterior.coords)[:-1] for s in solids for p in shapely.get_parts(s.geom)])
    centre_lonlat = (_mean_longitude(lonlat[:, 0]), float(lonlat[:, 1].mean()))  # mean outer-ring vertex
    centre = LocalFrame(centre_lonlat)
    plans = [_to_local(s.geom, centre) for s in solids]
    auto_aligned = rotation is None
    if auto_aligned:
        rotation = dominant_wall_angle(plans, [s.top - s.bottom for s in solids])
    if rotation:
        centre = LocalFrame(centre_lonlat, rotation)
        plans = [_to_local(s.geom, centre) for s in solids]
    # The field is sized about the footprints of at least SLIVER_M2 (what can stand): slivers and specks dropped
    # later would otherwise widen it, with empty metres to their side and the default start there. An invalid
    # one counts whatever its area (a bow-tie's two lobes cancel: its repair has area).
    can_stand = (shapely.area(plans) >= SLIVER_M2) | ~shapely.is_valid(plans)
    sized = [p for p, keep in zip(plans, can_stand) if keep] or plans
    lo = np.min([shapely.bounds(p)[:2] for p in sized], axis=0)
    hi = np.max([shapely.bounds(p)[2:] for p in sized], axis=0)
    tallest = max(s.top for s in solids)
    if size is not None:
        mid = (lo + hi) / 2
        if start is not None and len(start) in (2, 3):
            try:
                mid = np.array(centre.to_local(*check_lonlat(start[0], start[1], "--start")), dtype=float)
            except GeoError as e:
                rep.fail(str(e))
        corner = np.floor(mid - np.array(size[:2]) / 2)
        field_xy = np.array(size[:2], dtype=float)
    else:
        corner = np.floor(lo) - margin
        field_xy = np.ceil(hi - corner) + margin
    height_z = size[2] if size is not None else tallest + headroom
    _check_budget(field_xy, height_z, solids, plans, size is not None, rep)
    lon0, lat0 = centre.to_lonlat(corner[0], corner[1])
    origin = (round(float(lon0), 9), round(float(lat0), 9))
    frame = LocalFrame(origin, rotation)
    for s in solids:
        try:
            s.geom = _clean(_to_local(s.geom, frame), s, rep)
        except shapely.errors.GEOSException as e:  # a geometry GEOS cannot repair: that feature only is lost
            rep.note("skipped", s.label, f"skipped: its geometry cannot be cleaned ({e})")
            s.geom = Polygon()
    solids = [s for s in solids if not s.geom.is_empty]

    if size is not None:
        solids = _clip_to_field(solids, size, rep)
        ceiling_top = size[2] - EDGE_MARGIN_M
        if any(s.top > ceiling_top for s in solids):
            solids = _cap_height(solids, ceiling_top, rep, why=f"the --size ceiling {size[2]} m")
    if not solids:
        where = "inside the --size field" if size is not None else "once the geometries are cleaned (see the notes)"
        hint = (f"; every coordinate lies within +-180 and +-90, as degrees do, but the crs member names metres "
                f"({data['crs']['properties'].get('name', data['crs']['properties'].get('code'))}): if they are "
                f"longitude/latitude, leave the crs member out" if degrees_as_metres else "")
        rep.fail(f"no building is left {where}; nothing to import{hint}", explained_by_notes=True)

    solids = _replace_outlines_by_parts(solids, rep)
    solids = _resolve_overlaps(solids, rep)
    buildings, owners = _footprints(solids, rep)
    if not buildings:
        rep.fail("no polygon covers a 1 m voxel centre; nothing to import", explained_by_notes=True)
    buildings, owners = _drop_voxel_conflicts(buildings, owners, rep)
    _note_gaps(buildings, owners, rep)

    tallest = max(b["height"] for b in buildings)
    if size is not None:
        city_size = [int(size[0]), int(size[1]), int(size[2])]
    else:
        far = np.max([np.max(b["footprint"], axis=0) for b in buildings], axis=0)
        city_size = [int(math.ceil(far[0])) + margin, int(math.ceil(far[1])) + margin, tallest + headroom]
    for b, s in zip(buildings, owners):
        if s.clipped:  # it stands to the ceiling, so that nothing flies over its cut roof (city.py's format)
            if b["height"] < city_size[2]:
                b["cut_height"] = b["height"]  # what is inspected ends at the cut
            b["height"] = city_size[2]
            b["clipped"] = True
    city = {
        "name": name,
        "size": city_size,
        "cell": list(cell),
        "start": _start_voxel(start, frame, city_size, rep),
        "start_yaw_deg": 0,
        "origin_lonlat": list(origin),
        **({"rotation_deg": rotation} if rotation else {}),
        "description": f"{len(buildings)} footprint{'s' if len(buildings) != 1 else ''} imported from {Path(source).name} (tools/city_gen.py "
                       f"--from-geojson); local metres about origin_lonlat, "
                       + (f"x {rotation:g} degrees counter-clockwise from east"
                          + (" (along the walls)" if auto_aligned else "") if rotation else "x east, y north"),
        "buildings": buildings,
    }
    try:
        checked = city_from_dict(city, source=source)
    except CityError as e:
        inside = re.search(r"inside building (\d+)$", str(e))
        building = int(inside.group(1)) if inside else e.building
        where = f" ({owners[building].label})" if building is not None else ""
        if inside and start is not None and str(e).startswith(f"{source}: start: "):  # say it as it was typed
            voxel = ", ".join(f"{c:g}" for c in city["start"])
            b = buildings[building]
            above = ("" if b.get("clipped") else f", or an altitude at or above its roof ({b['height']} m)")
            raise GeoJSONError(f"{source}: --start {' '.join(f'{c:.10g}' for c in start)} (the voxel at {voxel} m in "
                               f"the field) is inside building {building}{where}; give a point in the open{above}") \
                from None
        raise GeoJSONError(f"{e}{where}") from None
    roofs = [b["height"] for b, s in zip(buildings, owners) if not s.clipped]
    _note_walled_in(checked.grid[:, :, :min(max(roofs, default=0) + 1, city_size[2])], owners, rep)
    return city, rep.notes


def _note_walled_in(grid: np.ndarray, owners: list[_Solid], rep: _Report) -> None:
    """Note each space of free voxels that no way connects to the field's sides or its top (a void the
    buildings close on every side): no drone gets in, so the walls around it cannot be inspected. `grid`:
    the field up to a layer above every roof but the clipped buildings' (the open air above joins there)."""
    from scipy import ndimage

    labels, n = ndimage.label(grid == EMPTY)
    if n <= 1:
        return
    faces = (labels[0], labels[-1], labels[:, 0], labels[:, -1], labels[:, :, -1])
    outside = set(np.unique(np.concatenate([f.ravel() for f in faces])).tolist())
    for k, sl in enumerate(ndimage.find_objects(labels), start=1):
        if k in outside or sl is None:
            continue
        grown = tuple(slice(max(a.start - 1, 0), a.stop + 1) for a in sl)
        pocket = labels[grown] == k
        around = ndimage.binary_dilation(pocket) & ~pocket
        ids = sorted(set(grid[grown][around].tolist()) - {EMPTY})
        names = [owners[b].label for b in ids if b < len(owners)]
        names = list(dict.fromkeys(names))  # pieces of one feature once
        first, rest = (names[0], names[1:]) if names else ("buildings", [])
        also = f" (with {', '.join(rest[:3])}{' ...' if len(rest) > 3 else ''})" if rest else ""
        z = sl[2]
        rep.note("walled", first, f"closes{also} a walled-in space of {int(pocket.sum()):,} m3 at {z.start}-{z.stop} m "
                 f"that no way reaches from outside: the walls around it cannot be inspected")


def dominant_wall_angle(plans: list[Any], heights: list[float]) -> float:
    """The direction (degrees in (-45, 45]) that most facade area runs along, modulo 90 degrees: the peak of
    the outer rings' edge directions weighted by edge length x building height, in `ALIGN_BIN_DEG` bins
    smoothed by a triangular window of `ALIGN_WINDOW_DEG`, refined to the weighted mean within that window and
    rounded to 0.1 degree.
    A peak, not a mean: a district of one street grid with a few turned buildings follows the grid."""
    angles, weights = [], []
    for geom, h in zip(plans, heights):
        for poly in shapely.get_parts(geom):
            xy = np.asarray(poly.exterior.coords)
            d = np.diff(xy, axis=0)
            angles.append(np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 90.0)
            weights.append(np.hypot(d[:, 0], d[:, 1]) * max(float(h), 1.0))
    if not angles:
        return 0.0
    a, w = np.concatenate(angles), np.concatenate(weights)
    n_bins = int(round(90.0 / ALIGN_BIN_DEG))
    hist = np.bincount((a / ALIGN_BIN_DEG).astype(np.int64) % n_bins, weights=w, minlength=n_bins)
    half = int(round(ALIGN_WINDOW_DEG / ALIGN_BIN_DEG))
    window = 1.0 - np.abs(np.arange(-half, half + 1)) / (half + 1)
    smooth = sum(window[k + half] * np.roll(hist, -k) for k in range(-half, half + 1))
    peak = (np.argmax(smooth) + 0.5) * ALIGN_BIN_DEG
    offset = (a - peak + 45.0) % 90.0 - 45.0  # signed distance to the peak, modulo 90
    near = np.abs(offset) <= ALIGN_WINDOW_DEG
    angle = peak + float(np.average(offset[near], weights=w[near]))
    angle = (angle + 45.0) % 90.0 - 45.0
    return round(angle, 1) + 0.0  # to 0.1 degree (9 cm over 50 m of wall); + 0.0: no -0.0


def _align_option(align: str | float, rep: "_Report") -> float | None:
    """The rotation asked for: None for "auto", 0 for "none", else a finite number of degrees."""
    if isinstance(align, str):
        word = align.strip().lower()
        if word == "auto":
            return None
        if word == "none":
            return 0.0
        try:
            align = float(word)
        except ValueError:
            rep.fail(f"--align must be auto, none or a number of degrees, got {align!r}")
    if isinstance(align, bool) or not isinstance(align, (int, float)) or not math.isfinite(align) \
            or not -360.0 <= align <= 360.0:
        rep.fail(f"--align must be auto, none or a number of degrees from -360 to 360, got {align!r}")
    return float(align)


GEOMETRY_TYPES = frozenset({"Point", "MultiPoint", "LineString", "MultiLineString", "Polygon", "MultiPolygon",
                            "GeometryCollection"})


def as_feature_collection(data: Any) -> dict | None:
    """The FeatureCollection of a GeoJSON text's top level: itself, a lone Feature in one, or a bare geometry as
    one feature without properties (a GeometryCollection as one feature per member), a JSON array of Features
    (what a script that dumps a list writes) as their collection; None for anything else."""
    if isinstance(data, list) and data and isinstance(data[0], dict) and data[0].get("type") == "Feature":
        return {"type": "FeatureCollection", "features": data}
    if not isinstance(data, dict):
        return None
    kind = data.get("type")
    if kind == "FeatureCollection":
        return data
    if kind == "Feature":
        return {"type": "FeatureCollection", "features": [data]}
    if kind == "GeometryCollection" and isinstance(data.get("geometries"), list):
        return {"type": "FeatureCollection",
                "features": [{"type": "Feature", "properties": {}, "geometry": g} for g in data["geometries"]]}
    if isinstance(kind, str) and kind in GEOMETRY_TYPES:
        return {"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {}, "geometry": data}]}
    return None


def _json_kind(value: Any) -> str:
    """What a JSON value is, in words: 'an object', 'a string', ..."""
    kinds = ((bool, "a boolean"), (dict, "an object"), (list, "an array"), (str, "a string"),
             ((int, float), "a number"))
    return next((word for t, word in kinds if isinstance(value, t)), "null")


def _top_level_hint(data: Any) -> str:
    """What the top level of a file that is no GeoJSON is, and what to do, for the error's end."""
    if isinstance(data, dict) and isinstance(data.get("elements"), list):
        return ("; this is an Overpass API / OSM JSON response (an 'elements' array): convert it to GeoJSON, e.g. "
                "with osmtogeojson or overpass turbo's Export > GeoJSON")
    if isinstance(data, dict) and data.get("type") == "Topology":
        return "; this is TopoJSON: convert it to GeoJSON, e.g. with topo2geo"
    if isinstance(data, list):
        return (f"; got an array of {len(data):,} item{'s' if len(data) != 1 else ''}: a file of features wraps them "
                f"in {{\"type\": \"FeatureCollection\", \"features\": [...]}}")
    if isinstance(data, dict):
        kind = data.get("type")
        return f"; got an object with type {repr(kind)[:40]}" if "type" in data else "; got an object without 'type'"
    return f"; got {_json_kind(data)}"


def _source_crs(crs: Any, rep: _Report) -> Any:
    """A pyproj `Transformer` to WGS84 longitude/latitude for the legacy `crs` member of GeoJSON 2008 (an
    export from QGIS or ogr2ogr in UTM, say), None where there is none or it is WGS84 already (CRS84, EPSG:4326,
    as RFC 7946 has it); a CRS pyproj cannot read ends the import in one line."""
    from pyproj import CRS, Transformer
    from pyproj.exceptions import CRSError

    if crs is None:
        return None
    name = None
    if isinstance(crs, dict) and isinstance(crs.get("properties"), dict):
        props = crs["properties"]
        if crs.get("type") == "name":
            name = props.get("name")
        elif crs.get("type") == "EPSG" and isinstance(props.get("code"), (int, str)):
            name = f"EPSG:{props['code']}"
    if not isinstance(name, str):
        rep.fail(f"the crs member {repr(crs)[:60]} names no coordinate reference system; GeoJSON (RFC 7946) is WGS84 "
                 f"longitude/latitude: leave it out, or name the CRS the coordinates are in")
    try:
        source = CRS.from_user_input(name)
    except CRSError:
        rep.fail(f"crs {name[:60]!r}: not a coordinate reference system pyproj knows; reproject the file to WGS84 "
                 f"longitude/latitude, e.g. ogr2ogr -t_srs EPSG:4326 out.geojson in.geojson")
    if source.equals(CRS("OGC:CRS84"), ignore_axis_order=True):
        return None
    rep.note("crs", "crs", f"the coordinates are in {name[:60]} ({source.name}): reprojected to WGS84 "
             f"longitude/latitude")
    return Transformer.from_crs(source, "OGC:CRS84", always_xy=True)


def _all_within_degrees(features: list) -> bool:
    """Whether every position of the features' geometries lies within longitude/latitude ranges (+-180, +-90)."""
    def ok(c: Any) -> bool:
        if isinstance(c, list) and len(c) >= 2 and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                       for v in c[:2]):
            return abs(c[0]) <= 180 and abs(c[1]) <= 90
        return all(ok(v) for v in c) if isinstance(c, list) else True

    def geometry(g: Any) -> bool:
        if not isinstance(g, dict):
            return True
        if isinstance(g.get("geometries"), list):
            return all(geometry(m) for m in g["geometries"])
        return ok(g.get("coordinates"))

    return all(geometry(f.get("geometry")) for f in features if isinstance(f, dict))


def _reprojected(feature: Any, transformer: Any) -> Any:
    """`feature` with the positions of its geometry (and a GeometryCollection's members) reprojected; what is
    not a list of numbers is left for the checks that follow."""

    def coords(c: Any) -> Any:
        if isinstance(c, list) and len(c) >= 2 and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                       for v in c[:2]):
            try:
                x, y = transformer.transform(float(c[0]), float(c[1]))
            except (OverflowError, ValueError):
                return c
            return [x, y, *c[2:]] if math.isfinite(x) and math.isfinite(y) else c
        return [coords(v) for v in c] if isinstance(c, list) else c

    def geometry(g: Any) -> Any:
        if not isinstance(g, dict):
            return g
        if isinstance(g.get("geometries"), list):
            return {**g, "geometries": [geometry(m) for m in g["geometries"]]}
        return {**g, "coordinates": coords(g.get("coordinates"))} if "coordinates" in g else g

    if not isinstance(feature, dict):
        return feature
    return {**feature, "geometry": geometry(feature.get("geometry"))}


def summarize(notes: list[Note]) -> dict[str, int]:
    """Number of notes of each kind (kinds without notes left out), in `NOTE_KINDS` order."""
    counts = {k: 0 for k in NOTE_KINDS}
    for n in notes:
        counts[n.kind] += 1
    return {k: v for k, v in counts.items() if v}


# ------------------------------------------------------------------------------------------ features


def _label(n: int, feature: Any) -> str:
    """`features[n]`, with the feature's id or name when it has one."""
    if isinstance(feature, dict):
        props = feature.get("properties") if isinstance(feature.get("properties"), dict) else {}
        ident = next((v for v in (feature.get("id"), props.get("id"), props.get("@id")) if v is not None), None)
        if ident is None and props.get("osm_way_id") is not None:  # GDAL's OSM driver: a closed way ...
            ident = f"way/{props['osm_way_id']}"
        if ident is None:  # ... or, in its multipolygons layer, a relation (a node or way in its other layers)
            ident = next((v for v in (props.get("osm_id"), props.get("name")) if v is not None), None)
        if isinstance(ident, (str, int, float)) and not isinstance(ident, bool):
            text = repr(ident)
            return f"features[{n}] (id {text[:60] + '...' if len(text) > 60 else text})"
    return f"features[{n}]"


THOUSANDS = re.compile(r"^\s*\d{1,3},\d{3}(\s|[a-z]|$)", re.IGNORECASE)
"""A number such as "1,234": the comma is read as a decimal one, which a thousands separator would also look like."""


def _number(value: Any) -> float | None:
    """A finite number from a number or a string like "12.5", "12.5 m" or "12.5 metres"; None if it is neither."""
    if isinstance(value, bool):
        return None
    if isinstance(value, str):
        text = re.sub(r"\s*(metres|meters|metre|meter|m)$", "", value.strip().lower()).replace(",", ".")
        try:
            value = float(text)
        except ValueError:
            return None
    if isinstance(value, (int, float)):
        try:
            value = float(value)
        except OverflowError:
            return None
        return value if math.isfinite(value) else None
    return None


def _measure(props: dict, keys: tuple[tuple[str, float], ...], label: str, rep: _Report,
             zero_ok: bool = False) -> float | None:
    """The first usable (positive, finite) value of `keys`, each scaled; notes the unusable ones. `zero_ok`: a
    zero is usable too (a bottom of 0 is the ground, as OSM's `min_height=0` says), not a problem noted."""
    for key, scale in keys:
        if props.get(key) is None:
            continue
        value = _number(props[key])
        if value is None and isinstance(props[key], str) and ";" in props[key]:  # OSM's list of values: "3;4"
            values = [_number(v) for v in props[key].split(";")]
            if values and all(v is not None for v in values):
                value = max(values)
                rep.note("height", label, f"property {key} {props[key][:40]!r} lists several values; the largest, "
                         f"{value:g}, is used")
        if value is None and key in LENGTH_KEYS and isinstance(props[key], str):
            feet = FEET.fullmatch(props[key].strip().replace(",", "."))
            if feet:
                value = (float(feet[1]) + float(feet[2] or 0) / 12) * FOOT_M
                rep.note("feet", label, f"property {key} {props[key][:40]!r} read as {value:.2f} m (feet)")
        if value is not None and value * scale > MAX_PLAUSIBLE_M:
            rep.note("height", label, f"property {key} {repr(props[key])[:40]} is {value * scale:.3g} m, over "
                     f"{MAX_PLAUSIBLE_M:g} m (no building is that tall); treated as missing")
            continue
        if value is not None and isinstance(props[key], str) and THOUSANDS.search(props[key]):
            rep.note("height", label, f"property {key} {props[key][:40]!r} read as {value:g} (a decimal comma); "
                     f"if the comma separates thousands, write the number without it")
        if value is not None and (value > 0 or (zero_ok and value == 0)):
            return value * scale + 0.0  # + 0.0: no -0.0
        shown = repr(props[key])
        rep.note("height", label, f"property {key} {shown[:40]} is not a positive number; treated as missing")
    return None


def _building_tags(props: dict) -> tuple[bool, bool]:
    """(has a `building` or `building:part` tag, every such tag is "no")."""
    values = [props[k] for k in BUILDING_KEYS if props.get(k) is not None]
    return bool(values), bool(values) and all(str(v).strip().lower() == "no" for v in values)


def _not_a_building(props: dict, tagged_file: bool) -> str | None:
    """Why a feature is not a building (OSM tags), or None: `building=no`; no building tag in a file whose other
    features have one; no building tag and an area tag such as `landuse` (a park, a parking lot)."""
    tagged, no = _building_tags(props)
    if no:
        return "tagged building=no"
    if str(props.get("location", "")).strip().lower() == "underground":
        return "tagged location=underground: it stands below the ground, no obstacle and no facade"
    if tagged:
        return None
    area = next((k for k in NON_BUILDING_KEYS if props.get(k) is not None), None)
    if area is not None:
        return f"no building tag, tagged {area}={str(props[area])[:30]!r}"
    if tagged_file:
        return "no building or building:part tag, unlike the file's other features; --keep-untagged imports them"
    return None


HSTORE_PAIR = re.compile(r'"((?:[^"\\]|\\.)*)"\s*=>\s*(?:"((?:[^"\\]|\\.)*)"|NULL)')
"""One `"key"=>"value"` pair of GDAL's `other_tags` (a PostgreSQL hstore string)."""


def _hstore(text: str) -> dict:
    """The tags of an hstore string such as GDAL's OSM driver writes in `other_tags`
    (`"building:levels"=>"3","height"=>"12"`), backslash escapes undone."""
    unescape = lambda t: re.sub(r"\\(.)", r"\1", t)  # noqa: E731
    return {unescape(m[1]): unescape(m[2]) for m in HSTORE_PAIR.finditer(text) if m[2] is not None}


def _osm_tags(props: dict) -> dict:
    """The properties with the OSM tags of an osmtogeojson export that nests them (`"tags": {...}` beside
    `"type": "way"` and `"id"`) read at the top level, the tags winning; and those of a GDAL export of OSM data
    (ogr2ogr or QGIS from a .osm / .osm.pbf file: the tags without a column of their own, such as `height` and
    `building:levels`, in one `other_tags` hstore string), the columns winning."""
    other = props.get("other_tags")
    if isinstance(other, str) and "=>" in other:
        props = {**_hstore(other), **{k: v for k, v in props.items() if k != "other_tags" and v is not None}}
    tags = props.get("tags")
    if isinstance(tags, dict):
        props = {**{k: v for k, v in props.items() if k != "tags"}, **tags}
    return _lowercase_keys(props)


READ_KEYS = frozenset({"height", "min_height", "building:levels", "building:min_level", "roof:height", "roof:levels",
                       "building", "building:part", "location"})
"""The keys the import reads; a shapefile-born export may spell them in capitals (HEIGHT, Height)."""


def _lowercase_keys(props: dict) -> dict:
    """`props` with each of `READ_KEYS` also under its own name where only another case has it (a municipal
    dataset's HEIGHT column, through ogr2ogr); an exact key wins."""
    extra = {k.lower(): v for k, v in props.items()
             if isinstance(k, str) and k.lower() in READ_KEYS and k.lower() not in props and v is not None}
    return {**props, **extra} if extra else props


def _read_features(features: list, default_height: int, rep: _Report, keep_untagged: bool = False) -> list[_Solid]:
    out = []
    tagged_file = not keep_untagged and any(isinstance(f, dict) and isinstance(f.get("properties"), dict)
                      and _building_tags(_osm_tags(f["properties"]))[0] for f in features)
    for n, feature in enumerate(features):
        label = _label(n, feature)
        if not isinstance(feature, dict) or feature.get("type") != "Feature":
            rep.note("skipped", label, "skipped: not a GeoJSON Feature")
            continue
        props = feature.get("properties")
        if props is None:
            props = {}
        if not isinstance(props, dict):
            rep.note("skipped", label, "properties is not an object; read as empty")
            props = {}
        props = _osm_tags(props)
        geom = _geometry(feature.get("geometry"), label, rep, _building_tags(props)[0])
        if geom is None:
            continue
        why = _not_a_building(props, tagged_file)
        if why is not None:
            rep.note("skipped", label, f"skipped: not a building ({why})")
            continue
        top = _measure(props, (("height", 1.0),), label, rep)
        if top is None:  # OSM's building:levels counts no roof; roof:height / roof:levels say how much stands above
            top = _measure(props, (("building:levels", LEVEL_HEIGHT_M),), label, rep)
            for key, scale in (("roof:height", 1.0), ("roof:levels", LEVEL_HEIGHT_M)) if top is not None else ():
                roof = _measure(props, ((key, scale),), label, rep, zero_ok=True)
                if roof is not None:
                    if roof:
                        rep.note("roof", label, f"top {top:.3g} m from building:levels (no roof) + {roof:.3g} m of "
                                 f"roof from {key} {str(props[key])[:20]!r} = {top + roof:.3g} m")
                        top += roof
                    break
        bottom = _measure(props, (("min_height", 1.0), ("building:min_level", LEVEL_HEIGHT_M)), label, rep,
                          zero_ok=True)
        top_m = max(1, math.floor(top + 0.5)) if top is not None else default_height
        bottom_m = math.floor(bottom + 0.5) if bottom is not None else 0
        if bottom_m >= top_m and top is None:
            top_m = bottom_m + int(LEVEL_HEIGHT_M)
            rep.note("height", label, f"no height above its bottom {bottom_m} m; one storey assumed (top {top_m} m)")
        elif bottom_m >= top_m and top is not None and bottom is not None and top >= bottom:
            top_m = bottom_m + 1
            rep.note("height", label, f"from {bottom:g} to {top:g} m, under 1 m once rounded; kept 1 m thick")
        if bottom_m >= top_m:
            rep.note("skipped", label, f"skipped: it starts at {bottom_m} m, not below its top {top_m} m")
            continue
        part = props.get("building:part") not in (None, "no", False)
        out.append(_Solid(n, label, geom, top_m, bottom_m, part))
    return out


def _geometry(geometry: Any, label: str, rep: _Report, building: bool = False) -> Any:
    """The (Multi)Polygon of a GeoJSON geometry in degrees, or None (with a note) when there is none.
    `building`: the feature is tagged as one, so a closed LineString (an OSM way exported as a line) is read
    as its outline."""
    if not isinstance(geometry, dict):
        rep.note("skipped", label, "skipped: it has no geometry")
        return None
    kind = geometry.get("type")
    line = geometry.get("coordinates")
    if (kind == "LineString" and building and isinstance(line, list) and len(line) >= 4
            and isinstance(line[0], list) and line[0] == line[-1]):
        rep.note("repaired", label, "a closed LineString tagged as a building: read as its outline (a Polygon)")
        geometry, kind = {"type": "Polygon", "coordinates": [line]}, "Polygon"
    collected = False  # a GeometryCollection's polygons: each member's depth is checked by its rings
    if kind == "GeometryCollection" and isinstance(geometry.get("geometries"), list):
        members = geometry["geometries"]
        polys = [g for g in members if isinstance(g, dict) and g.get("type") in ("Polygon", "MultiPolygon")
                 and isinstance(g.get("coordinates"), list)]
        if polys:
            if len(polys) < len(members):
                rep.note("skipped", label, f"{len(members) - len(polys)} of the {len(members)} members of its "
                         f"GeometryCollection are not polygons: skipped (its polygons are imported)")
            coords = [c for g in polys for c in (g["coordinates"] if g["type"] == "MultiPolygon"
                                                 else [g["coordinates"]])]
            geometry, kind, collected = {"type": "MultiPolygon", "coordinates": coords}, "MultiPolygon", True
    if kind not in ("Polygon", "MultiPolygon"):
        shown = repr(kind)[:40]
        rep.note("skipped", label, f"skipped: geometry type {shown} is not a Polygon or MultiPolygon")
        return None
    coords = geometry.get("coordinates")
    if not isinstance(coords, list) or not coords:
        rep.note("skipped", label, f"skipped: the {kind} has no coordinates")
        return None
    coords, texts = _numbers_in_text(coords)
    if texts:
        rep.note("repaired", label, f"{texts:,} coordinate{'s are' if texts != 1 else ' is'} strings of a number "
                 f"(such as \"{_first_text(geometry.get('coordinates'))[:20]}\"), not numbers: read as numbers")
    depth, want = _depth(coords), (3 if kind == "Polygon" else 4)
    if kind == "Polygon" and depth == 2 and isinstance(coords[0], list) and coords[0]:
        # one ring where a list of rings belongs: a level of brackets left out
        rep.note("repaired", label, "its Polygon's coordinates are one ring, not a list of rings (a level of "
                 "brackets missing): read as its outline")
        coords, depth = [coords], 3
    if depth is not None and depth != want and not collected:
        what = ("a list of rings, each a list of [longitude, latitude] positions" if kind == "Polygon"
                else "a list of polygons, each a list of rings of [longitude, latitude] positions")
        hint = " (a Polygon's depth: is it one?)" if kind == "MultiPolygon" and depth == 3 else ""
        rep.note("skipped", label, f"skipped: its {kind}'s coordinates nest {depth} levels of arrays deep, not "
                 f"{want} ({what}){hint}")
        return None
    polygons = []
    for p, polygon in enumerate(coords if kind == "MultiPolygon" else [coords]):
        where = f" polygon {p} of the MultiPolygon" if kind == "MultiPolygon" else ""
        problem = _rings_problem(polygon)
        if problem:
            rep.note("skipped", label, f"skipped{where}: {problem}")
            continue
        rings = [[(float(c[0]), float(c[1])) for c in ring] for ring in polygon]
        beyond = next((lon for ring in rings for lon, _ in ring if abs(lon) > 180), None)
        if beyond is not None:
            rep.note("repaired", label, f"{'a longitude' if where == '' else 'a longitude of' + where} beyond +-180 "
                     f"({beyond:.10g}: drawn across the antimeridian, not cut there as RFC 7946 asks): read as the "
                     f"meridian it names ({(beyond + 180) % 360 - 180:.10g})")
        distinct = [len(set(ring)) for ring in rings]
        if distinct[0] < 3:
            rep.note("skipped", label, f"skipped{where}: its outline has {_positions(distinct[0])}; a polygon needs "
                     f"at least 3")
            continue
        for h in [r for r in range(1, len(rings)) if distinct[r] < 3]:
            rep.note("repaired", label, f"hole {h - 1}{where and ' of' + where} has {_positions(distinct[h])}, no "
                     f"area: dropped")
        rings = [rings[0]] + [ring for r, ring in enumerate(rings) if r and distinct[r] >= 3]
        unclosed = [r for r, ring in enumerate(rings) if ring[0] != ring[-1]]
        if unclosed:
            rings_named = (f"ring {unclosed[0]}" if len(unclosed) == 1
                           else f"rings {', '.join(map(str, unclosed))}") + (f" of{where}" if where else "")
            rep.note("repaired", label, f"{rings_named} {'is' if len(unclosed) == 1 else 'are'} not closed (RFC 7946: "
                     f"the last position repeats the first): closed")
        polygons.append(Polygon(rings[0], rings[1:]))
    if not polygons:
        return None
    return polygons[0] if kind == "Polygon" else MultiPolygon(polygons)


def _numbers_in_text(coords: Any) -> tuple[Any, int]:
    """`coords` with each string that spells a finite number ("24.94", as some converters write coordinates) read
    as that number, and how many there were; other strings are left for the ring checks to refuse."""
    count = 0

    def walk(c: Any) -> Any:
        nonlocal count
        if isinstance(c, list):
            return [walk(v) for v in c]
        if isinstance(c, str) and re.fullmatch(r"\s*[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?\s*", c):
            value = float(c)
            if math.isfinite(value):
                count += 1
                return value
        return c

    out = walk(coords)
    return (out, count) if count else (coords, 0)


def _first_text(c: Any) -> str:
    """The first string in nested lists (for a note's example), or ''."""
    if isinstance(c, str):
        return c
    for v in c if isinstance(c, list) else ():
        t = _first_text(v)
        if t:
            return t
    return ""


def _depth(coords: Any) -> int | None:
    """How deep the arrays of GeoJSON coordinates nest, down their first non-empty members: a position is 1, a
    ring 2, a Polygon's coordinates 3, a MultiPolygon's 4 (an empty part is looked past); None when only empty
    arrays are found (the checks of each ring say what is missing)."""
    depth = 0
    while isinstance(coords, list) and depth < 10:
        depth += 1
        member = next((m for m in coords if not (isinstance(m, list) and not m)), None)
        if member is None:
            return None
        coords = member
    return depth


def _positions(n: int) -> str:
    return f"only {n} distinct position{'s' if n != 1 else ''}"


NOT_DEGREES = "not WGS84 longitude/latitude degrees"
ANTIMERIDIAN_SLACK_DEG = 1.0
"""A longitude up to this beyond +-180 is read (with a note): a polygon drawn across the antimeridian, not cut
there as RFC 7946 asks (179.9999 to 180.0002); the projection takes it as the meridian it names."""


def _rings_problem(polygon: Any) -> str | None:
    """Why a GeoJSON polygon's rings cannot be read, or None."""
    if not isinstance(polygon, list) or not polygon:
        return "it has no rings"
    for r, ring in enumerate(polygon):
        if not isinstance(ring, list) or len(ring) < 3:
            return f"ring {r} needs at least 3 positions"
        for pos in ring:
            if (not isinstance(pos, list) or len(pos) < 2
                    or any(isinstance(c, bool) or not isinstance(c, (int, float)) for c in pos[:2])):
                return f"ring {r} has a position that is not [longitude, latitude]: {repr(pos)[:40]}"
            try:
                lon, lat = float(pos[0]), float(pos[1])
            except OverflowError:
                return f"ring {r} has a coordinate too large for a number"
            if not (-180 - ANTIMERIDIAN_SLACK_DEG <= lon <= 180 + ANTIMERIDIAN_SLACK_DEG and -85 <= lat <= 85):
                return f"ring {r} has {repr(pos[:2])[:40]}, {NOT_DEGREES} (|lat| <= 85)"
    return None


def _drop_duplicates(solids: list[_Solid], rep: _Report) -> list[_Solid]:
    seen: dict[tuple, str] = {}
    out = []
    for s in solids:
        key = (shapely.to_wkb(shapely.normalize(s.geom)), s.top, s.bottom, s.part)
        if key in seen:
            rep.note("duplicate", s.label, f"dropped: an exact duplicate of {seen[key]}")
            continue
        seen[key] = s.label
        out.append(s)
    return out


def _cap_height(solids: list[_Solid], cap: int, rep: _Report, why: str | None = None) -> list[_Solid]:
    why = why or f"--max-height {cap} m"
    out = []
    for s in solids:
        if s.bottom >= cap:
            rep.note("outside", s.label, f"dropped: it starts at {s.bottom} m, at or above {why}")
            continue
        if s.top > cap:
            rep.note("clipped", s.label, f"{s.top} m tall, cut at {cap} m ({why}): it is marked clipped and stands "
                     f"to the field's ceiling, so nothing flies over it")
            s.top = cap
            s.clipped = True
        out.append(s)
    return out


# ------------------------------------------------------------------------------------------ geometry


def _to_local(geom: Any, frame: LocalFrame) -> Any:
    return shapely.transform(geom, lambda xy: np.column_stack(frame.to_local(xy[:, 0], xy[:, 1])))


def _mean_longitude(lon: np.ndarray) -> float:
    """The circular mean of longitudes (degrees in [-180, 180]), so that a city across the antimeridian is
    centred on it rather than on the other side of the globe."""
    rad = np.radians(lon)
    return float(np.degrees(np.arctan2(np.sin(rad).mean(), np.cos(rad).mean())))


def _polygonal(geom: Any, min_area: float = 0.0) -> Any:
    """The polygons of any geometry with an area above `min_area`, as one (Multi)Polygon (empty when none)."""
    parts = [g for g in shapely.get_parts(geom) if isinstance(g, (Polygon, MultiPolygon)) and not g.is_empty]
    polys = [p for g in parts for p in shapely.get_parts(g) if p.area > min_area]
    if not polys:
        return Polygon()
    return polys[0] if len(polys) == 1 else MultiPolygon(polys)


def _clean(geom: Any, s: _Solid, rep: _Report) -> Any:
    """Valid, without vertices under 1 cm apart, on the centimetre grid; notes any repair.

    An invalid polygon is repaired ring by ring: its outline with `make_valid`, less its holes (each repaired
    alike), so a hole only ever removes area (one outside its outline is dropped, with a note) and the
    zero-area spurs `make_valid` returns beside the polygon are left out."""
    given = geom
    if not geom.is_valid:
        reason = shapely.is_valid_reason(geom)
        pieces, stray = [], []
        for poly in shapely.get_parts(geom):
            outline = _valid_ring(poly.exterior)
            for h, ring in enumerate(poly.interiors):
                hole = _valid_ring(ring)
                if shapely.intersection(hole, outline).area <= COORD_GRID_M**2:
                    stray.append(h)
                outline = _polygonal(shapely.difference(outline, hole), COORD_GRID_M**2)
            pieces.append(outline)
        geom = _polygonal(shapely.union_all(pieces), COORD_GRID_M**2)
        rep.note("repaired", s.label, f"not a valid polygon ({reason}); repaired with make_valid")
        if stray:
            holes = f"hole {stray[0]} lies" if len(stray) == 1 else f"holes {', '.join(map(str, stray))} lie"
            rep.note("repaired", s.label, f"{holes} outside the outline: dropped (a hole only removes area)")
    geom = shapely.remove_repeated_points(_polygonal(geom, COORD_GRID_M**2), COORD_GRID_M)
    geom = _polygonal(shapely.set_precision(geom, COORD_GRID_M))
    n_points = max((len(r.coords) for p in shapely.get_parts(geom) for r in (p.exterior, *p.interiors)), default=0)
    if n_points > MAX_RING_POINTS:
        tol = COORD_GRID_M
        while n_points > MAX_RING_POINTS:
            tol *= 2
            simple = _polygonal(shapely.set_precision(shapely.simplify(geom, tol), COORD_GRID_M))
            n_points = max(len(r.coords) for p in shapely.get_parts(simple) for r in (p.exterior, *p.interiors))
        rep.note("repaired", s.label, f"a ring of over {MAX_RING_POINTS:,} vertices simplified (tolerance {tol:g} m)")
        geom = simple
    if geom.is_empty:
        x0, y0, x1, y1 = given.bounds  # it vanished on the centimetre grid: a speck, a strip under 1 cm wide, or
        outlines = sum(Polygon(p.exterior).area for p in shapely.get_parts(given))  # holes that fill its outline
        what = ("it is under a centimetre across" if max(x1 - x0, y1 - y0) < 2 * COORD_GRID_M
                else "its positions lie on one line, or within a centimetre of it")
        rep.note("tiny", s.label, f"dropped: its holes cover all of its outline ({outlines:,.0f} m2)"
                 if outlines >= SLIVER_M2 else f"dropped: {what} ({given.area:.2g} m2): nothing is left of it on the "
                 f"centimetre grid")
    return geom


def _valid_ring(ring: Any) -> Any:
    """The valid polygon a ring encloses (`make_valid`, zero-area spurs left out)."""
    return _polygonal(shapely.make_valid(Polygon(ring), method="structure", keep_collapsed=False), COORD_GRID_M**2)


def _check_budget(field_xy: np.ndarray, height_z: int, solids: list[_Solid], plans: list, sized: bool,
                  rep: _Report) -> None:
    """Refuse a field over the voxel budget before anything is rasterised, naming the largest feature."""
    n_voxels = float(field_xy[0]) * float(field_xy[1]) * height_z
    if n_voxels <= MAX_VOXELS:
        return
    if sized:
        rep.fail(f"--size {int(field_xy[0])} x {int(field_xy[1])} x {height_z} m is {n_voxels:,.0f} voxels, over "
                 f"the limit of {MAX_VOXELS:,}")
    spans = [max(b[2] - b[0], b[3] - b[1]) for b in shapely.bounds(plans)]
    k = int(np.argmax(spans))
    if spans[k] ** 2 * height_z > MAX_VOXELS:
        why = f"{solids[k].label} alone is {spans[k]:,.0f} m across"
    else:
        tall = max(solids, key=lambda s: s.top)
        why = f"the footprints span {float(np.max(field_xy)):,.0f} m; the tallest, {tall.label}, is {tall.top} m"
    rep.fail(f"the footprints need a {field_xy[0]:,.0f} x {field_xy[1]:,.0f} x {height_z} m field, "
             f"{n_voxels:,.0f} voxels, over the limit of {MAX_VOXELS:,} ({why}); pass --size X Y Z to clip a "
             f"field about their centre, --max-height to lower the ceiling, or cut the file")


def _clip_to_field(solids: list[_Solid], size: tuple[int, int, int], rep: _Report) -> list[_Solid]:
    """The solids cut to the `--size` field, `EDGE_MARGIN_M` (the city format's least gap) inside its sides, not
    `--margin`: what stands in the field is kept, as its space is no air a drone may fly through."""
    inner = box(EDGE_MARGIN_M, EDGE_MARGIN_M, size[0] - EDGE_MARGIN_M, size[1] - EDGE_MARGIN_M)
    out = []
    for s in solids:
        if inner.contains(s.geom):
            out.append(s)
            continue
        clipped = _polygonal(shapely.intersection(s.geom, inner, grid_size=COORD_GRID_M))
        if clipped.area < SLIVER_M2:
            rep.note("outside", s.label, f"dropped: outside the {size[0]} x {size[1]} m field (--size)")
            continue
        rep.note("clipped", s.label, f"clipped to the {size[0]} x {size[1]} m field (--size): "
                 f"{clipped.area:,.0f} of {s.geom.area:,.0f} m2 kept, cut {EDGE_MARGIN_M} m inside the field's side "
                 f"(the cut is no real wall: the building goes on outside the field)")
        s.geom = clipped
        out.append(s)
    return out


def _replace_outlines_by_parts(solids: list[_Solid], rep: _Report) -> list[_Solid]:
    parts = [s for s in solids if s.part]
    if not parts:
        return solids
    tree = shapely.STRtree([p.geom for p in parts])
    owner: dict[int, int] = {}  # part index -> outline position in solids
    for k, s in enumerate(solids):
        if s.part:
            continue
        for j in tree.query(s.geom, predicate="intersects"):
            p = parts[int(j)]
            share = shapely.intersection(p.geom, s.geom).area / max(p.geom.area, 1e-9)
            if share >= PART_SHARE and (int(j) not in owner or s.geom.area < solids[owner[int(j)]].geom.area):
                owner[int(j)] = k
    by_outline: dict[int, list[int]] = {}
    for j, k in owner.items():
        by_outline.setdefault(k, []).append(j)
    out = []
    for k, s in enumerate(solids):
        if k not in by_outline:
            out.append(s)
            continue
        covered = shapely.union_all([parts[j].geom for j in by_outline[k]])
        rest = _polygonal(shapely.difference(s.geom, covered, grid_size=10.0**-NEW_DECIMALS))
        pieces = [p for p in shapely.get_parts(rest) if p.area >= SLIVER_M2]
        kept = sum(p.area for p in pieces)
        what = (f"the {kept:,.0f} m2 no part covers stays at {s.top} m" if pieces
                else "the parts cover all of it")
        rep.note("parts", s.label, f"outline replaced by its {len(by_outline[k])} building:part(s); {what}")
        out += _fill_under_raised_parts(s, [parts[j] for j in by_outline[k]], pieces, rep)
        if pieces:
            s.geom = pieces[0] if len(pieces) == 1 else MultiPolygon(pieces)
            out.append(s)
    return out


def _fill_under_raised_parts(outline: _Solid, parts: list[_Solid], rest: list[Any], rep: _Report) -> list[_Solid]:
    """Where a part starts above the outline's bottom (a tower on a podium the outline draws, with no part for
    the podium) and the space under it is walled in by the outline's `rest` pieces and its parts that stand
    from the ground (a void the parts alone would leave, with walls no drone reaches), the outline stands
    under the part up to the part's bottom (at most its own top). A space under a part that opens to the
    outside (an arcade, a passage under a wing) stays empty, as Simple 3D Buildings has it."""
    fills = []
    for p in parts:
        if p.bottom <= outline.bottom:
            continue
        top = min(outline.top, p.bottom)
        lower = [q.geom for q in parts if q is not p and q.bottom < p.bottom]
        walls = [q.geom for q in parts if q is not p and q.bottom <= outline.bottom and q.top >= top] + rest
        under = shapely.intersection(p.geom, outline.geom, grid_size=10.0**-NEW_DECIMALS)
        if lower:
            under = shapely.difference(under, shapely.union_all(lower), grid_size=10.0**-NEW_DECIMALS)
        pieces = [g for g in shapely.get_parts(_polygonal(under)) if g.area >= SLIVER_M2]
        if not pieces or not walls:
            continue
        around = shapely.buffer(shapely.union_all(walls), ENCLOSED_TOL_M)
        pieces = [g for g in pieces if shapely.difference(g.exterior, around).length <= ENCLOSED_TOL_M]
        if not pieces:
            continue
        fills.append(_Solid(outline.n, outline.label, pieces[0] if len(pieces) == 1 else MultiPolygon(pieces), top,
                            outline.bottom, False, clipped=outline.clipped and top == outline.top))
        rep.note("parts", outline.label, f"under {p.label} (from {p.bottom} m) the outline stands to {top} m "
                 f"({sum(g.area for g in pieces):,.0f} m2): the parts alone leave a walled-in void there")
    return fills


def _resolve_overlaps(solids: list[_Solid], rep: _Report) -> list[_Solid]:
    """Make the solids disjoint, tallest first: the taller keeps an overlap (see the module's rule 7)."""
    order = sorted(range(len(solids)), key=lambda k: (-solids[k].top, -solids[k].geom.area, solids[k].n))
    if len(order) >= PROGRESS_MIN_BUILDINGS:
        order = tqdm(order, desc="overlaps", unit="building", leave=False)
    start_geoms = [s.geom for s in solids]  # plans only shrink from here, so these find every candidate
    tree = shapely.STRtree(start_geoms)
    placed = np.zeros(len(solids), dtype=bool)
    for k in order:
        s = solids[k]
        for j in sorted(int(j) for j in tree.query(start_geoms[k], predicate="intersects")):
            p = solids[j]
            if not placed[j] or p.geom.is_empty or s.geom.is_empty:
                continue
            if not (s.bottom < p.top and p.bottom < s.top):
                continue  # one above the other
            overlap = shapely.intersection(s.geom, p.geom).area
            if overlap <= 0:
                continue  # touching only
            inside = shapely.difference(p.geom, s.geom).area < SLIVER_M2
            if p.bottom > s.bottom and inside:
                p.bottom = s.top
                if p.bottom >= p.top:
                    p.geom = Polygon()
                    rep.note("merged", p.label, f"merged into {s.label}: it stands inside it and no higher")
                else:
                    rep.note("stacked", p.label, f"stands inside {s.label}: its bottom is raised to that roof, "
                             f"{s.top} m")
                continue
            if p.bottom > s.bottom and shapely.difference(s.geom, p.geom).area < SLIVER_M2:
                s.top = p.bottom
                s.clipped = False
                rep.note("stacked", s.label, f"stands under {p.label}: its top is lowered to that bottom, "
                         f"{p.bottom} m")
                continue
            s.geom = _polygonal(shapely.difference(s.geom, p.geom, grid_size=10.0**-NEW_DECIMALS))
            if s.geom.area < SLIVER_M2:
                rep.note("merged", s.label, f"merged into {p.label} ({p.top} m), which covers it and is at least "
                         f"as tall")
                s.geom = Polygon()
                break
            void = " (the space under it is left empty)" if p.bottom > s.bottom else ""
            small = f", a sliver under {SLIVER_M2:g} m2" if overlap < SLIVER_M2 else ""
            rep.note("overlap", s.label, f"overlaps {p.label} by {overlap:,.1f} m2{small}; {p.label} "
                     f"({p.top} m) keeps it{void}")
        placed[k] = True
    return [s for s in solids if not s.geom.is_empty]


def _coords(ring: Any) -> list[list[float]]:
    pts = np.asarray(ring.coords)[:-1]
    pts = np.round(pts, NEW_DECIMALS) + 0.0  # + 0.0: no -0.0
    return [[int(c) if float(c).is_integer() else float(c) for c in p] for p in pts.tolist()]


def _footprints(solids: list[_Solid], rep: _Report) -> tuple[list[dict], list[_Solid]]:
    buildings, owners = [], []
    for s in tqdm(solids, desc="rasterising", unit="building", leave=False,
                  disable=len(solids) < PROGRESS_MIN_BUILDINGS):
        pieces = list(shapely.get_parts(s.geom))
        for piece in pieces:
            if piece.area < SLIVER_M2:
                rest = " (a piece of it)" if len(pieces) > 1 else ""
                rep.note("sliver", s.label, f"dropped{rest}: {piece.area:.2f} m2, under {SLIVER_M2:g} m2")
                continue
            outer = _coords(piece.exterior)
            holes = [_coords(h) for h in piece.interiors]
            fp = Footprint(tuple(map(tuple, outer)), tuple(tuple(map(tuple, h)) for h in holes), s.top, s.bottom)
            if len(fp.columns()) == 0:
                rep.note("tiny", s.label, f"dropped{' (a piece of it)' if len(pieces) > 1 else ''}: it covers "
                         f"no 1 m voxel centre")
                continue
            entry: dict[str, Any] = {"footprint": outer}
            if holes:
                entry["holes"] = holes
            entry["height"] = s.top
            if s.bottom:
                entry["bottom"] = s.bottom
            buildings.append(entry)
            owners.append(s)
    return buildings, owners


def _drop_voxel_conflicts(buildings: list[dict], owners: list[_Solid], rep: _Report) -> tuple[list, list]:
    """Drop the smaller of two footprints that share a voxel once rasterised (walls that rounding moved)."""
    cols = [_entry_footprint(b).columns() for b in buildings]
    ids = np.concatenate([np.full(len(c), k) for k, c in enumerate(cols)])
    allc = np.concatenate(cols)
    key = allc[:, 0] * 1_000_003 + allc[:, 1]
    order = np.argsort(key, kind="stable")
    key, ids = key[order], ids[order]
    same = np.flatnonzero(key[1:] == key[:-1])
    dropped: set[int] = set()
    for a, b in {(int(ids[i]), int(ids[i + 1])) for i in same}:
        if a in dropped or b in dropped or a == b:
            continue
        ba, bb = buildings[a], buildings[b]
        if not (ba.get("bottom", 0) < bb["height"] and bb.get("bottom", 0) < ba["height"]):
            continue
        small, big = (a, b) if len(cols[a]) < len(cols[b]) else (b, a)
        dropped.add(small)
        rep.note("overlap", owners[small].label, f"dropped a piece that shares voxels with {owners[big].label} "
                 f"once rasterised")
    keep = [k for k in range(len(buildings)) if k not in dropped]
    return [buildings[k] for k in keep], [owners[k] for k in keep]


def _entry_footprint(b: dict) -> Footprint:
    return Footprint(tuple(map(tuple, b["footprint"])), tuple(tuple(map(tuple, h)) for h in b.get("holes", [])),
                     b["height"], b.get("bottom", 0))


def _note_gaps(buildings: list[dict], owners: list[_Solid], rep: _Report) -> None:
    geoms = [Polygon(b["footprint"], b.get("holes", [])) for b in buildings]
    tree = shapely.STRtree(geoms)
    left, right = tree.query(geoms, predicate="dwithin", distance=GAP_M)
    seen = set()
    for a, b in zip(left.tolist(), right.tolist()):
        sa, sb = owners[a], owners[b]
        if a >= b or sa is sb or (sa.n, sb.n) in seen:
            continue
        ba, bb = buildings[a], buildings[b]
        if not (ba.get("bottom", 0) < bb["height"] and bb.get("bottom", 0) < ba["height"]):
            continue
        d = geoms[a].distance(geoms[b])
        if d <= 0:
            continue
        seen.add((sa.n, sb.n))
        rep.note("gap", sa.label, f"{d:.2f} m from {sb.label}, under {GAP_M:g} m: their voxels close the gap "
                 f"(no way through)")


def _start_voxel(start: tuple[float, ...] | None, frame: LocalFrame, size: list[int], rep: _Report) -> list[float]:
    """The drone's start as a voxel centre: the field's corner, or `start` = (lon, lat[, altitude m])."""
    if start is None:
        return [0.5, 0.5, 0.5]
    if len(start) not in (2, 3):
        rep.fail(f"--start takes LON LAT [ALT] with --from-geojson, got {len(start)} values")
    try:
        lon, lat = check_lonlat(start[0], start[1], "--start")
    except GeoError as e:
        rep.fail(str(e))
    alt = float(start[2]) if len(start) == 3 else 0.0
    x, y = frame.to_local(lon, lat)
    p = [float(x), float(y), alt]
    for a, axis in enumerate("xyz"):
        if not (math.isfinite(p[a]) and 0 <= p[a] < size[a]):
            rep.fail(f"--start {' '.join(f'{c:.10g}' for c in start)} is {p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f} m in the "
                     f"field, outside it along {axis} (field {size} m"
                     + ("; --size X Y Z centres a field on --start" if axis != "z" else "") + ")")
    return [math.floor(c) + 0.5 for c in p]
