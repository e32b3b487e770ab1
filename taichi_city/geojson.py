"""GeoJSON import: building polygons in WGS84 longitude/latitude to a city of extruded footprints.

Coordinates become local metres, x east and y north, by an equirectangular projection about the
field's (0, 0) corner `origin_lonlat = (lon0, lat0)`, recorded in the city file:
`x = R cos(lat0) (lon - lon0)`, `y = R (lat - lat0)` (angles in radians, R = `EARTH_RADIUS_M`); see
`lonlat_to_local` and its inverse `local_to_lonlat`. The origin is placed `margin` metres below and left
of the footprints, measured in a projection about their centroid (the mean of the outer-ring vertices).
Over a district the projection errs by millimetres.

Height comes from the feature's `height` property (metres), else `building:levels` x `LEVEL_HEIGHT_M`,
else a default; it is rounded to whole metres. Each Polygon is one building, each part of a MultiPolygon
one building. Polygons covering no 1 m voxel centre are dropped with a note.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Callable, NoReturn

import numpy as np

from .city import DEFAULT_FOOTPRINT_HEIGHT_M, CityError, Footprint, city_from_dict
from .citygen import DEFAULT_MARGIN_M

EARTH_RADIUS_M = 6_371_008.8
"""Mean Earth radius (IUGG), metres."""
LEVEL_HEIGHT_M = 3.0
"""Height of one storey for `building:levels`."""
COORD_DECIMALS = 2
"""Local coordinates are written in centimetres."""
DEFAULT_HEADROOM_M = 10
"""Free air above the tallest building, metres (at least the format's 1 m)."""


class GeoJSONError(ValueError):
    """A GeoJSON file that cannot be imported; the message names the file and the feature."""


def lonlat_to_local(lon: np.ndarray, lat: np.ndarray, origin: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Local metres (x east, y north) of WGS84 degrees, about `origin = (lon0, lat0)`."""
    lon0, lat0 = origin
    x = EARTH_RADIUS_M * math.cos(math.radians(lat0)) * np.radians(np.asarray(lon, dtype=np.float64) - lon0)
    y = EARTH_RADIUS_M * np.radians(np.asarray(lat, dtype=np.float64) - lat0)
    return x, y


def local_to_lonlat(x: np.ndarray, y: np.ndarray, origin: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """WGS84 degrees of local metres about `origin = (lon0, lat0)`: the inverse of `lonlat_to_local`."""
    lon0, lat0 = origin
    lon = lon0 + np.degrees(np.asarray(x, dtype=np.float64) / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    lat = lat0 + np.degrees(np.asarray(y, dtype=np.float64) / EARTH_RADIUS_M)
    return lon, lat


def load_geojson(path: str | Path) -> Any:
    """Parse a GeoJSON file, raising `GeoJSONError` when it cannot be read or is not JSON."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except OSError as e:
        raise GeoJSONError(f"{path}: cannot read the GeoJSON file ({e.strerror})") from None
    except json.JSONDecodeError as e:
        raise GeoJSONError(f"{path}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None


def city_from_geojson(
    data: Any,
    name: str,
    source: str = "<geojson>",
    margin: int = DEFAULT_MARGIN_M,
    headroom: int = DEFAULT_HEADROOM_M,
    default_height: int = DEFAULT_FOOTPRINT_HEIGHT_M,
    cell: tuple[int, int] = (1, 2),
) -> tuple[dict[str, Any], list[str]]:
    """The city dict of a FeatureCollection (validated by `city_from_dict`) and notes on dropped features."""
    if margin < 1 or headroom < 1 or default_height < 1:
        raise GeoJSONError(f"{source}: margin, headroom and default height must be at least 1 m")
    if not isinstance(data, dict) or data.get("type") != "FeatureCollection":
        raise GeoJSONError(f"{source}: top level must be a GeoJSON FeatureCollection")
    features = data.get("features")
    if not isinstance(features, list) or not features:
        raise GeoJSONError(f"{source}: the FeatureCollection has no features")

    parts: list[tuple[str, list[np.ndarray], int]] = []  # label, rings in degrees, height
    for n, feature in enumerate(features):
        label = _label(n, feature)
        fail = _failer(source, label)
        if not isinstance(feature, dict) or feature.get("type") != "Feature":
            fail("is not a GeoJSON Feature")
        props = feature.get("properties") or {}
        if not isinstance(props, dict):
            fail("properties must be an object")
        height = _height(props, default_height, fail)
        for polygon in _polygons(feature.get("geometry"), fail):
            parts.append((label, polygon, height))

    outer = np.concatenate([rings[0] for _, rings, _ in parts])
    centroid = (float(outer[:, 0].mean()), float(outer[:, 1].mean()))
    all_pts = np.concatenate([r for _, rings, _ in parts for r in rings])
    x, y = lonlat_to_local(all_pts[:, 0], all_pts[:, 1], centroid)
    corner = (math.floor(float(x.min())) - margin, math.floor(float(y.min())) - margin)
    lon0, lat0 = local_to_lonlat(np.array(corner[0]), np.array(corner[1]), centroid)
    origin = (round(float(lon0), 9), round(float(lat0), 9))

    buildings, labels, notes = [], [], []
    far = np.zeros(2)
    for label, rings, height in parts:
        local = []
        for ring in rings:
            rx, ry = lonlat_to_local(ring[:, 0], ring[:, 1], origin)
            local.append(np.round(np.stack([rx, ry], axis=1), COORD_DECIMALS) + 0.0)  # + 0.0: no -0.0
        fp = Footprint(tuple(map(tuple, local[0].tolist())), tuple(tuple(map(tuple, h.tolist())) for h in local[1:]),
                       height)
        if len(fp.columns()) == 0:
            notes.append(f"{label}: dropped, it covers no 1 m voxel centre")
            continue
        far = np.maximum(far, local[0].max(axis=0))
        entry: dict[str, Any] = {"footprint": local[0].tolist()}
        if len(local) > 1:
            entry["holes"] = [h.tolist() for h in local[1:]]
        entry["height"] = height
        buildings.append(entry)
        labels.append(label)
    if not buildings:
        raise GeoJSONError(f"{source}: no polygon covers a 1 m voxel centre; nothing to import")

    tallest = max(b["height"] for b in buildings)
    city = {
        "name": name,
        "size": [int(math.ceil(far[0])) + margin, int(math.ceil(far[1])) + margin, tallest + headroom],
        "cell": list(cell),
        "start": [0.5, 0.5, 0.5],
        "start_yaw_deg": 0,
        "origin_lonlat": list(origin),
        "description": f"{len(buildings)} footprints imported from {Path(source).name} (tools/city_gen.py "
                       f"--from-geojson); local metres about origin_lonlat, x east, y north",
        "buildings": buildings,
    }
    try:
        city_from_dict(city, source=source)
    except CityError as e:
        where = f" ({labels[e.building]})" if e.building is not None else ""
        raise GeoJSONError(f"{e}{where}") from None
    return city, notes


def _label(n: int, feature: Any) -> str:
    """`features[n]`, with the feature's id or name when it has one."""
    if isinstance(feature, dict):
        props = feature.get("properties") if isinstance(feature.get("properties"), dict) else {}
        ident = feature.get("id", props.get("id", props.get("name")))
        if ident is not None:
            return f"features[{n}] (id {ident!r})"
    return f"features[{n}]"


Fail = Callable[[str], NoReturn]


def _failer(source: str, label: str) -> Fail:
    def fail(problem: str) -> NoReturn:
        raise GeoJSONError(f"{source}: {label}: {problem}")

    return fail


def _number(value: Any) -> float | None:
    """A finite number from a number or a string like "12.5" or "12.5 m"; None if it is neither."""
    if isinstance(value, bool):
        return None
    if isinstance(value, str):
        text = value.strip().removesuffix("m").strip()
        try:
            value = float(text)
        except ValueError:
            return None
    if isinstance(value, (int, float)) and math.isfinite(value):
        return float(value)
    return None


def _height(props: dict, default_height: int, fail: Fail) -> int:
    """Whole metres from `height`, else `building:levels` x `LEVEL_HEIGHT_M`, else the default."""
    for key, scale in (("height", 1.0), ("building:levels", LEVEL_HEIGHT_M)):
        if props.get(key) is not None:
            value = _number(props[key])
            if value is None or value <= 0:
                fail(f"property {key} must be a positive number, got {props[key]!r}")
            return max(1, math.floor(value * scale + 0.5))
    return default_height


def _polygons(geometry: Any, fail: Fail) -> list[list[np.ndarray]]:
    """The polygons of a Polygon or MultiPolygon geometry, each a list of rings of (lon, lat) degrees."""
    if not isinstance(geometry, dict):
        fail("has no geometry")
    kind = geometry.get("type")
    if kind not in ("Polygon", "MultiPolygon"):
        fail(f"geometry type {kind!r} is not a Polygon or MultiPolygon")
    coords = geometry.get("coordinates")
    if not isinstance(coords, list) or not coords:
        fail(f"{kind} has no coordinates")
    polygons = coords if kind == "MultiPolygon" else [coords]
    out = []
    for p, polygon in enumerate(polygons):
        where = f"polygon {p} " if kind == "MultiPolygon" else ""
        if not isinstance(polygon, list) or not polygon:
            fail(f"{where}has no rings")
        rings = []
        for r, ring in enumerate(polygon):
            if not isinstance(ring, list) or len(ring) < 3:
                fail(f"{where}ring {r} needs at least 3 positions")
            for pos in ring:
                if (not isinstance(pos, list) or len(pos) < 2
                        or any(isinstance(c, bool) or not isinstance(c, (int, float)) for c in pos[:2])):
                    fail(f"{where}ring {r} has a position that is not [longitude, latitude]: {pos!r}")
                if not (-180 <= pos[0] <= 180 and -90 <= pos[1] <= 90):
                    fail(f"{where}ring {r} has {pos[:2]!r}, not WGS84 longitude/latitude degrees")
            pts = np.array([pos[:2] for pos in ring], dtype=np.float64)
            if len(pts) > 3 and np.array_equal(pts[0], pts[-1]):
                pts = pts[:-1]
            rings.append(pts)
        out.append(rings)
    return out
