"""City files: load, validate and voxelise a field of buildings.

A city file is JSON (see the README for the format). A building is one of
- a box `{"min": [x, y, z], "max": [x, y, z]}` with integer corners in metres,
- a union of boxes `{"boxes": [box, ...]}` (boxes of one building may overlap),
- an extruded polygon `{"footprint": [[x, y], ...], "holes": [[[x, y], ...], ...], "height": h, "bottom": b}`
  in local metres (`holes` optional, `height` optional with default `DEFAULT_FOOTPRINT_HEIGHT_M`, `bottom`
  optional with default 0). A voxel column belongs to it when the column's centre is inside the polygon
  and outside its holes (even-odd rule, a centre on an edge counts for the polygon on its +x / +y side, so
  two polygons sharing an edge never share a voxel); it is extruded from z = `bottom` to `height` (a part
  that starts above the ground, like a tower's `building:part` with `min_height`). A box starts above the
  ground when its `min` z is above 0.

Buildings made of boxes keep at least 1 m from every other building. Two footprint buildings may touch
(terraced rows) but not share voxels; a wall they share has no exposed face, hence no facade cells.
Loading refuses a bad file with one `CityError` whose message names the file, the building index and the
field at fault, so a CLI can print it and exit without a traceback.

A footprint building also carries the boxes of its rasterised voxel columns (`Building.boxes`), so code
that reads `boxes`, `bounds()` or `City.voxelize()` treats every kind of building alike.

Voxels are 1 m cubes: voxel `(i, j, k)` covers `[i, i+1) x [j, j+1) x [k, k+1)`. The grid holds the
building id of each voxel, or `EMPTY`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, fields
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from .facades import FacadeCells

EMPTY = -1
"""Voxel value of free space in the building-id grid."""

MAX_VOXELS = 400_000_000
"""Largest field (in 1 m voxels) we agree to voxelise: about 1.2 GB for the id and clearance grids."""

EDGE_MARGIN_M = 1
"""Minimum free space between a building and the field's sides and ceiling, in metres."""

TOP_KEYS = {"name", "size", "cell", "start", "buildings"}
OPTIONAL_TOP_KEYS = {"start_yaw_deg", "origin_lonlat", "description"}
BOX_KEYS = {"min", "max"}
FOOTPRINT_KEYS = {"footprint"}
OPTIONAL_FOOTPRINT_KEYS = {"holes", "height", "bottom"}

DEFAULT_FOOTPRINT_HEIGHT_M = 8
"""Height of a footprint building without `"height"`: the paper's 8 m."""

Point = tuple[float, float]
Ring = tuple[Point, ...]


class CityError(ValueError):
    """A city file that cannot be used, with a message naming the file and the field at fault.

    `building` is the index of the building at fault, or None when the problem is elsewhere.
    """

    def __init__(self, message: str, building: int | None = None):
        super().__init__(message)
        self.building = building


@dataclass(frozen=True)
class Box:
    """Axis-aligned box of voxels, `min` inclusive, `max` exclusive, integer metres."""

    min: tuple[int, int, int]
    max: tuple[int, int, int]


@dataclass(frozen=True)
class Footprint:
    """An extruded polygon: outer ring and holes in local metres (x east, y north), from z = `bottom` to `height`.

    Rings are stored without a repeated closing vertex; their orientation does not matter.
    """

    outer: Ring
    holes: tuple[Ring, ...] = ()
    height: int = DEFAULT_FOOTPRINT_HEIGHT_M
    bottom: int = 0

    def columns(self) -> np.ndarray:
        """`(m, 2)` int64 voxel columns `(i, j)` whose centre `(i + .5, j + .5)` is inside, sorted."""
        rings = [np.asarray(r, dtype=np.float64) for r in (self.outer, *self.holes)]
        p0 = np.concatenate(rings)
        p1 = np.concatenate([np.roll(r, -1, axis=0) for r in rings])
        lo, hi = np.floor(p0.min(axis=0)).astype(int), np.ceil(p0.max(axis=0)).astype(int)
        xc = np.arange(lo[0], hi[0]) + 0.5
        found = []
        for j in range(lo[1], hi[1]):
            y = j + 0.5
            # Edges crossing the row's centre line, half-open in y so a vertex is counted once.
            crosses = (p0[:, 1] <= y) != (p1[:, 1] <= y)
            a, b = p0[crosses], p1[crosses]
            x_cross = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
            # Even-odd rule on the ray towards +x; a centre on an edge is outside on the edge's -x side.
            inside = (x_cross[None, :] > xc[:, None]).sum(axis=1) % 2 == 1
            i = xc[inside] - 0.5
            found.append(np.stack([i, np.full_like(i, j)], axis=1))
        cols = np.concatenate(found).astype(np.int64) if found else np.zeros((0, 2), np.int64)
        return cols[np.lexsort((cols[:, 1], cols[:, 0]))]

    def boxes(self) -> tuple[Box, ...]:
        """The voxel columns merged into boxes: runs along y, joined across x where they repeat."""
        by_column: dict[int, list[tuple[int, int]]] = {}
        for i, j in self.columns().tolist():
            runs = by_column.setdefault(i, [])
            if runs and runs[-1][1] == j:
                runs[-1] = (runs[-1][0], j + 1)
            else:
                runs.append((j, j + 1))
        boxes: list[Box] = []
        open_runs: dict[tuple[int, int], int] = {}  # run -> first column of the box it grows
        prev = None
        for i in sorted(by_column):
            runs = set(by_column[i])
            for run, first in list(open_runs.items()):
                if i != prev + 1 or run not in runs:
                    boxes.append(Box((first, run[0], self.bottom), (prev + 1, run[1], self.height)))
                    del open_runs[run]
            for run in runs:
                open_runs.setdefault(run, i)
            prev = i
        boxes += [Box((first, run[0], self.bottom), (prev + 1, run[1], self.height)) for run, first in open_runs.items()]
        return tuple(sorted(boxes, key=lambda b: (b.min, b.max)))


@dataclass(frozen=True)
class Building:
    """A building: the union of its boxes (overlapping boxes of one building are allowed).

    A footprint building keeps its polygon in `footprint`; its `boxes` are the polygon rasterised.
    """

    boxes: tuple[Box, ...]
    footprint: Footprint | None = None

    @classmethod
    def from_footprint(cls, footprint: Footprint) -> Building:
        """The building of an extruded polygon (empty `boxes` when it covers no voxel centre)."""
        return cls(footprint.boxes(), footprint)

    def bounds(self) -> Box:
        lo = tuple(min(b.min[a] for b in self.boxes) for a in range(3))
        hi = tuple(max(b.max[a] for b in self.boxes) for a in range(3))
        return Box(lo, hi)  # type: ignore[arg-type]


@dataclass(frozen=True)
class City:
    """A validated city: field size (voxels = metres), facade cell size, start pose and buildings."""

    name: str
    size: tuple[int, int, int]
    cell: tuple[int, int]
    start: tuple[float, float, float]
    start_yaw_deg: int
    buildings: tuple[Building, ...]
    extra: dict[str, Any] = field(default_factory=dict, compare=False)

    @property
    def start_voxel(self) -> tuple[int, int, int]:
        return tuple(int(math.floor(c)) for c in self.start)  # type: ignore[return-value]

    @property
    def start_pose(self) -> tuple[int, int, int, int]:
        """The drone's start as a voxel pose: voxel i, j, k and yaw index (x 90 degrees)."""
        return (*self.start_voxel, self.start_yaw_deg // 90)

    @cached_property
    def grid(self) -> np.ndarray:
        """The building-id grid of `voxelize()`, built on first use and shared (read-only) by every reader."""
        grid = self.voxelize()
        grid.flags.writeable = False
        return grid

    @cached_property
    def cells(self) -> FacadeCells:
        """The facade cells of `grid`, built on first use and shared (read-only arrays)."""
        from .facades import build_facade_cells  # facades imports this module: import on use

        cells = build_facade_cells(self.grid, self.cell)
        for f in fields(cells):
            getattr(cells, f.name).flags.writeable = False
        return cells

    def voxelize(self) -> np.ndarray:
        """A new building-id grid, shape `size`, dtype int16, `EMPTY` where free (`grid` is the shared one)."""
        grid = np.full(self.size, EMPTY, dtype=np.int16)
        for b_id, building in enumerate(self.buildings):
            for box in building.boxes:
                (x0, y0, z0), (x1, y1, z1) = box.min, box.max
                grid[x0:x1, y0:y1, z0:z1] = b_id
        return grid

    def to_json(self) -> dict[str, Any]:
        """The city as a JSON-ready dict in the file format (a box, a union of boxes or a footprint)."""

        def box_json(b: Box) -> dict[str, list[int]]:
            return {"min": list(b.min), "max": list(b.max)}

        def building_json(b: Building) -> dict[str, Any]:
            if b.footprint is not None:
                return _footprint_json(b.footprint)
            return box_json(b.boxes[0]) if len(b.boxes) == 1 else {"boxes": [box_json(x) for x in b.boxes]}

        buildings = [building_json(b) for b in self.buildings]
        out: dict[str, Any] = {
            "name": self.name,
            "size": list(self.size),
            "cell": list(self.cell),
            "start": list(self.start),
            "start_yaw_deg": self.start_yaw_deg,
        }
        out.update(self.extra)
        out["buildings"] = buildings
        return out


def _footprint_json(fp: Footprint) -> dict[str, Any]:
    def ring(r: Ring) -> list[list[float | int]]:
        return [[int(c) if float(c).is_integer() else c for c in p] for p in r]

    out: dict[str, Any] = {"footprint": ring(fp.outer)}
    if fp.holes:
        out["holes"] = [ring(h) for h in fp.holes]
    out["height"] = fp.height
    if fp.bottom:
        out["bottom"] = fp.bottom
    return out


# ------------------------------------------------------------------------------------------ loading


def load_city(path: str | Path) -> City:
    """Read and validate a city file; raise `CityError` naming the file and field on any problem."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise CityError(f"{path}: cannot read the city file ({e.strerror})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise CityError(f"{path}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    return city_from_dict(data, source=str(path))


def city_from_dict(data: Any, source: str = "<city>") -> City:
    """Validate a parsed city dict (the JSON format) and build a `City`."""
    v = _Validator(source)
    if not isinstance(data, dict):
        v.fail("top level", "must be a JSON object")
    v.keys("top level", data, TOP_KEYS, OPTIONAL_TOP_KEYS)
    name = data["name"]
    if not isinstance(name, str) or not name:
        v.fail("name", "must be a non-empty string")
    size = v.int_vector("size", data["size"], 3)
    if min(size) < 2 * EDGE_MARGIN_M + 1:
        v.fail("size", f"every side must be at least {2 * EDGE_MARGIN_M + 1} m, got {list(size)}")
    n_voxels = size[0] * size[1] * size[2]
    if n_voxels > MAX_VOXELS:
        v.fail("size", f"{list(size)} is {n_voxels:,} voxels; the grid would not fit (limit {MAX_VOXELS:,})")
    cell = v.int_vector("cell", data["cell"], 2)
    if min(cell) < 1:
        v.fail("cell", f"cell width and height must be at least 1 m, got {list(cell)}")
    start = v.number_vector("start", data["start"], 3)
    for a, c in enumerate(start):
        if not (0 <= c < size[a]):
            v.fail("start", f"{list(start)} is outside the field {list(size)}")
        if c - math.floor(c) != 0.5:
            v.fail("start", f"{list(start)} is not a voxel centre (each coordinate must end in .5)")
    yaw = data.get("start_yaw_deg", 0)
    if isinstance(yaw, bool) or not isinstance(yaw, (int, float)) or not math.isfinite(yaw) or yaw % 90:
        v.fail("start_yaw_deg", f"must be a multiple of 90, got {yaw!r}")
    raw_buildings = data["buildings"]
    if not isinstance(raw_buildings, list) or not raw_buildings:
        v.fail("buildings", "must be a non-empty list")
    if len(raw_buildings) > np.iinfo(np.int16).max:
        v.fail("buildings", f"{len(raw_buildings)} buildings; at most {np.iinfo(np.int16).max} are supported")
    buildings = tuple(v.building(i, b, size) for i, b in enumerate(raw_buildings))
    _check_separation(v, buildings)
    extra = {k: data[k] for k in OPTIONAL_TOP_KEYS - {"start_yaw_deg"} if k in data}
    city = City(name, size, cell, start, int(yaw) % 360, buildings, extra)
    for b_id, b in enumerate(buildings):
        if any(all(box.min[a] <= city.start_voxel[a] < box.max[a] for a in range(3)) for box in b.boxes):
            v.fail("start", f"{list(start)} is inside building {b_id}")
    return city


class _Validator:
    """Checks one field at a time and raises `CityError` with the file, building and field named."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, where: str, problem: str, building: int | None = None) -> None:
        prefix = f"buildings[{building}]." if building is not None else ""
        raise CityError(f"{self.source}: {prefix}{where}: {problem}", building)

    def keys(self, where: str, obj: dict, required: set[str], optional: set[str] = frozenset(), building=None):
        missing = sorted(required - obj.keys())
        extra = sorted(obj.keys() - required - optional)
        if missing:
            self.fail(where, f"missing key(s) {', '.join(missing)}", building)
        if extra:
            self.fail(where, f"unknown key(s) {', '.join(extra)}", building)

    def number_vector(self, where: str, value: Any, n: int, building=None) -> tuple[float, ...]:
        if not isinstance(value, list) or len(value) != n:
            self.fail(where, f"must be a list of {n} numbers, got {value!r}", building)
        for c in value:
            if isinstance(c, bool) or not isinstance(c, (int, float)):
                self.fail(where, f"must hold numbers, got {c!r}", building)
            if not math.isfinite(c):
                self.fail(where, f"must hold finite numbers, got {c!r}", building)
        return tuple(float(c) for c in value)

    def whole(self, where: str, value: Any, building: int | None, rule: str) -> int:
        """A whole number (an int, or a float with no fraction), else a failure saying `rule`."""
        if isinstance(value, bool) or not isinstance(value, (int, float)) or \
                (isinstance(value, float) and not (math.isfinite(value) and value.is_integer())):
            self.fail(where, f"must be a whole number {rule}, got {value!r}", building)
        return int(value)

    def int_vector(self, where: str, value: Any, n: int, building=None) -> tuple[int, ...]:
        numbers = self.number_vector(where, value, n, building)
        if any(c != int(c) for c in numbers):
            self.fail(where, f"must hold whole metres, got {value!r}", building)
        return tuple(int(c) for c in numbers)

    def box(self, prefix: str, raw: Any, size: tuple[int, ...], building: int) -> Box:
        """One box; `prefix` is "" for a plain building or "boxes[n]." inside a union."""
        name = prefix.rstrip(".") or "box"
        if not isinstance(raw, dict):
            self.fail(name, "must be an object with min and max", building)
        self.keys(name, raw, BOX_KEYS, building=building)
        lo = self.int_vector(f"{prefix}min", raw["min"], 3, building)
        hi = self.int_vector(f"{prefix}max", raw["max"], 3, building)
        for a, axis in enumerate("xyz"):
            if hi[a] <= lo[a]:
                self.fail(name, f"empty or inverted along {axis}: min {list(lo)}, max {list(hi)}", building)
        if lo[2] < 0:
            self.fail(f"{prefix}min", f"starts below the ground (z = {lo[2]})", building)
        for a, axis in enumerate("xy"):
            if lo[a] < EDGE_MARGIN_M or hi[a] > size[a] - EDGE_MARGIN_M:
                self.fail(
                    name,
                    f"outside the field or closer than {EDGE_MARGIN_M} m to its edge along {axis} "
                    f"(min {list(lo)}, max {list(hi)}, field {list(size)})",
                    building,
                )
        if hi[2] > size[2] - EDGE_MARGIN_M:
            self.fail(f"{prefix}max", f"top z = {hi[2]} is closer than {EDGE_MARGIN_M} m to the ceiling "
                      f"{size[2]}", building)
        return Box(lo, hi)  # type: ignore[arg-type]

    def building(self, i: int, raw: Any, size: tuple[int, ...]) -> Building:
        if not isinstance(raw, dict):
            self.fail("", "must be an object", i)
        if "boxes" in raw:
            self.keys("", raw, {"boxes"}, building=i)
            if not isinstance(raw["boxes"], list) or not raw["boxes"]:
                self.fail("boxes", "must be a non-empty list of boxes", i)
            return Building(tuple(self.box(f"boxes[{n}].", b, size, i) for n, b in enumerate(raw["boxes"])))
        if "footprint" in raw:
            return self.footprint_building(i, raw, size)
        self.keys("", raw, BOX_KEYS, building=i)
        return Building((self.box("", raw, size, i),))


    def ring(self, where: str, raw: Any, building: int) -> Ring:
        """A polygon ring of at least 3 distinct [x, y] points, not crossing itself, of non-zero area."""
        if not isinstance(raw, list) or len(raw) < 3:
            self.fail(where, "must be a list of at least 3 [x, y] points", building)
        points = [self.number_vector(f"{where}[{n}]", p, 2, building) for n, p in enumerate(raw)]
        if len(points) > 3 and points[0] == points[-1]:
            points.pop()  # a closed ring (GeoJSON style) repeats its first point
        if len(set(points)) != len(points):
            self.fail(where, "repeats a point", building)
        ring = np.array(points)
        if _ring_self_intersects(ring):
            self.fail(where, "crosses or touches itself", building)
        if _signed_area(ring) == 0:
            self.fail(where, "has zero area", building)
        return tuple(points)  # type: ignore[return-value]

    def footprint_building(self, i: int, raw: dict, size: tuple[int, ...]) -> Building:
        self.keys("", raw, FOOTPRINT_KEYS, OPTIONAL_FOOTPRINT_KEYS, building=i)
        outer = self.ring("footprint", raw["footprint"], i)
        raw_holes = raw.get("holes", [])
        if not isinstance(raw_holes, list):
            self.fail("holes", "must be a list of rings", i)
        holes = tuple(self.ring(f"holes[{n}]", h, i) for n, h in enumerate(raw_holes))
        outer_a = np.array(outer)
        for n, h in enumerate(holes):
            if not all(_inside_or_on(outer_a, p) for p in h):
                self.fail(f"holes[{n}]", "is not inside the footprint", i)
        height = self.whole("height", raw.get("height", DEFAULT_FOOTPRINT_HEIGHT_M), i, "of metres, at least 1")
        if height < 1:
            self.fail("height", f"must be a whole number of metres, at least 1, got {height!r}", i)
        if height > size[2] - EDGE_MARGIN_M:
            self.fail("height", f"{height} m is closer than {EDGE_MARGIN_M} m to the ceiling {size[2]}", i)
        bottom = self.whole("bottom", raw.get("bottom", 0), i, f"of metres from 0 to below the height {height}")
        if not 0 <= bottom < height:
            self.fail("bottom", f"must be a whole number of metres from 0 to below the height {height}, "
                      f"got {bottom!r}", i)
        building = Building.from_footprint(Footprint(outer, holes, height, bottom))
        if not building.boxes:
            self.fail("footprint", "covers no voxel centre (a building needs at least one 1 m column)", i)
        b = building.bounds()
        for a, axis in enumerate("xy"):
            if b.min[a] < EDGE_MARGIN_M or b.max[a] > size[a] - EDGE_MARGIN_M:
                self.fail(
                    "footprint",
                    f"outside the field or closer than {EDGE_MARGIN_M} m to its edge along {axis} "
                    f"(voxels {b.min[a]}..{b.max[a] - 1}, field {list(size)})",
                    i,
                )
        return building


def _signed_area(ring: np.ndarray) -> float:
    x, y = ring[:, 0], ring[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _ring_self_intersects(ring: np.ndarray) -> bool:
    """Whether two non-adjacent edges of a closed ring cross or touch (O(n^2), fine for buildings)."""
    n = len(ring)
    a, b = ring, np.roll(ring, -1, axis=0)

    def orient(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
        (qx, qy), (rx, ry) = (q - p).transpose(2, 0, 1), (r - p).transpose(2, 0, 1)
        return np.sign(qx * ry - qy * rx)

    def on_segment(p: np.ndarray, q: np.ndarray, r: np.ndarray, o: np.ndarray) -> np.ndarray:
        within = (np.minimum(p, q) <= r) & (r <= np.maximum(p, q))
        return (o == 0) & within[..., 0] & within[..., 1]

    a1, b1, a2, b2 = a[:, None], b[:, None], a[None], b[None]
    a1, b1, a2, b2 = (np.broadcast_to(x, (n, n, 2)) for x in (a1, b1, a2, b2))
    o1, o2, o3, o4 = orient(a1, b1, a2), orient(a1, b1, b2), orient(a2, b2, a1), orient(a2, b2, b1)
    meet = ((o1 * o2 < 0) & (o3 * o4 < 0)) | on_segment(a1, b1, a2, o1) | on_segment(a1, b1, b2, o2) \
        | on_segment(a2, b2, a1, o3) | on_segment(a2, b2, b1, o4)
    i, j = np.triu_indices(n, k=1)
    adjacent = (j == i + 1) | ((i == 0) & (j == n - 1))
    return bool(np.any(meet[i, j] & ~adjacent))


def _inside_or_on(ring: np.ndarray, p: Point) -> bool:
    """Whether point `p` is inside the ring or on its boundary."""
    a, b = ring, np.roll(ring, -1, axis=0)
    d, w = b - a, np.asarray(p) - a
    cross = d[:, 0] * w[:, 1] - d[:, 1] * w[:, 0]
    t = np.einsum("ij,ij->i", w, d) / np.einsum("ij,ij->i", d, d)
    if np.any((cross == 0) & (t >= 0) & (t <= 1)):
        return True
    crosses = (a[:, 1] <= p[1]) != (b[:, 1] <= p[1])
    x_cross = a[crosses, 0] + (p[1] - a[crosses, 1]) * d[crosses, 0] / d[crosses, 1]
    return bool(np.sum(x_cross > p[0]) % 2)


def _check_separation(v: _Validator, buildings: tuple[Building, ...]) -> None:
    """Refuse buildings whose boxes overlap or touch (closed boxes intersect), sweeping along x.

    Two footprint buildings may touch: for such a pair only sharing voxels (open boxes intersect) fails.
    """
    owner, lo, hi = [], [], []
    for b_id, b in enumerate(buildings):
        for box in b.boxes:
            owner.append(b_id)
            lo.append(box.min)
            hi.append(box.max)
    owner_a, lo_a, hi_a = np.array(owner), np.array(lo), np.array(hi)
    is_fp = np.array([buildings[o].footprint is not None for o in owner])
    order = np.argsort(lo_a[:, 0], kind="stable")
    owner_a, lo_a, hi_a, is_fp = owner_a[order], lo_a[order], hi_a[order], is_fp[order]
    # Candidates for box n are the later boxes whose x-min is at most box n's x-max.
    last = np.searchsorted(lo_a[:, 0], hi_a[:, 0], side="right")
    for n in range(len(owner_a)):
        m = np.arange(n + 1, last[n])
        if m.size == 0:
            continue
        touch = np.all((lo_a[m] <= hi_a[n]) & (lo_a[n] <= hi_a[m]), axis=1)
        share = np.all((lo_a[m] < hi_a[n]) & (lo_a[n] < hi_a[m]), axis=1)
        both_fp = is_fp[m] & is_fp[n]
        meet = np.where(both_fp, share, touch) & (owner_a[m] != owner_a[n])
        if meet.any():
            first = int(np.argmax(meet))
            a, b = sorted((int(owner_a[n]), int(owner_a[m[first]])))
            if both_fp[first]:
                v.fail("footprint", f"shares voxels with building {a}; footprint buildings may touch but "
                       "not overlap", b)
            v.fail("min/max", f"overlaps or touches building {a}; buildings need a gap of at least 1 m", b)
