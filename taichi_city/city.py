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
  ground when its `min` z is above 0. `"clipped": true` marks a footprint cut at the field's ceiling (the
  real building is taller, e.g. cut by the GeoJSON import's `--max-height`): its `height` must then be the
  field's height, so its voxels reach the ceiling and nothing flies over it, and the safety check
  (`safety.Obstacles`) treats it as unbounded upwards. `"cut_height"` (whole metres, optional, only with
  `clipped`) is where it was cut: what is inspected ends there (no facade cell above it), while the building
  stands to the ceiling as an obstacle; without it the cells go up to the ceiling.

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

import errno
import hashlib
import json
import math
import os
import re
import reprlib
from dataclasses import dataclass, field, fields
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

import numpy as np
import shapely

if TYPE_CHECKING:
    from .facades import FacadeCells

EMPTY = -1
"""Voxel value of free space in the building-id grid."""

MAX_VOXELS = 400_000_000
"""Largest field (in 1 m voxels) we agree to voxelise; what it costs is measured in the README (Reliability)."""
BASE_BYTES = 100 * 2**20
"""Memory of the interpreter with numpy and shapely, before any city (measured: README, Reliability)."""
ENV_BASE_BYTES = 350 * 2**20
"""The same with torch and Taichi started, as for training (measured)."""
CHECK_BYTES_PER_VOXEL = 2
"""`check` per voxel: the int16 id grid (the face scan works in slabs)."""
CHECK_BYTES_PER_FACE = 130
"""`check` per exposed voxel face, grouping faces into cells."""
ENV_BYTES_PER_VOXEL = 15
"""One `InspectionEnv` per voxel (id grid, clearance grid, Taichi fields)."""
MAX_COORDINATE = 1e9
"""Largest magnitude of any number in a city's vectors (metres); beyond it nothing can be in a field."""
MAX_FILE_BYTES = 64 * 2**20
"""Largest JSON file read (city or manifest); parsed JSON takes many times its size in memory."""
MAX_NAME_CHARS = 200
"""Longest city name (it is printed by `check` and written into every route of the city)."""
MAX_POINTS_PER_BUILDING = 100_000
"""Footprint points per building, outline and holes together."""
MAX_BOXES_PER_BUILDING = 100_000
"""Boxes of a `{"boxes": [...]}` building."""
MAX_BOXES = 1_000_000
"""Boxes of a city in all, footprints counting the boxes of their rasterised columns."""
PAIR_CHUNK = 1 << 18
"""Box pairs compared at once in the separation check."""

SMALL_RASTER_CELLS = 1 << 15
"""Footprints with at most this many (edge, voxel column) pairs in their bounding box take the small path."""
RASTER_CHUNK_CELLS = 1 << 22
"""Voxel columns a footprint is rasterised in at once (bounds the scanline's memory to tens of MB)."""

EDGE_MARGIN_M = 1
"""Minimum free space between a building and the field's sides and ceiling, in metres."""
MAX_COLUMNS = MAX_VOXELS // (2 * EDGE_MARGIN_M + 1)
"""Most voxel columns of any field (its smallest height is 3 m): a footprint spanning more fits in none."""

TOP_KEYS = {"name", "size", "cell", "start", "buildings"}
OPTIONAL_TOP_KEYS = {"start_yaw_deg", "origin_lonlat", "rotation_deg", "description"}
BOX_KEYS = {"min", "max"}
FOOTPRINT_KEYS = {"footprint"}
OPTIONAL_FOOTPRINT_KEYS = {"holes", "height", "bottom", "clipped", "cut_height"}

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

    Rings are stored without a repeated closing vertex; their orientation does not matter. `clipped`: the real
    building goes on above `height`, which is the field's ceiling (see the module docstring); `cut_height`: where
    it was cut, the top of its facade cells (None: the ceiling).
    """

    outer: Ring
    holes: tuple[Ring, ...] = ()
    height: int = DEFAULT_FOOTPRINT_HEIGHT_M
    bottom: int = 0
    clipped: bool = False
    cut_height: int | None = None

    def columns(self, max_columns: int = MAX_COLUMNS) -> np.ndarray:
        """`(m, 2)` int64 voxel columns `(i, j)` whose centre `(i + .5, j + .5)` is inside, sorted.

        A scanline per row of centres: each edge crossing the row (half-open in y, so a vertex counts once)
        flips every centre west of the crossing, and a centre is inside when it was flipped an odd number of
        times. Raises `CityError` before allocating when the bounding box spans more than `max_columns`.
        """
        rings = [np.asarray(r, dtype=np.float64) for r in (self.outer, *self.holes)]
        p0 = np.concatenate(rings)
        p1 = np.concatenate([np.concatenate([r[1:], r[:1]]) for r in rings])
        lo, hi = np.floor(p0.min(axis=0)), np.ceil(p0.max(axis=0))
        if not (hi - lo).prod() <= max_columns:
            raise CityError(f"spans {hi[0] - lo[0]:g} x {hi[1] - lo[1]:g} m, more than {max_columns:,} voxel columns")
        lo, hi = lo.astype(np.int64), hi.astype(np.int64)
        xc, ys = np.arange(lo[0], hi[0]) + 0.5, np.arange(lo[1], hi[1]) + 0.5
        if len(p0) * len(xc) * len(ys) <= SMALL_RASTER_CELLS:
            # The same rule over every (edge, row, column) at once: fewer numpy calls for small footprints.
            y0, y1 = np.minimum(p0[:, 1], p1[:, 1])[:, None], np.maximum(p0[:, 1], p1[:, 1])[:, None]
            crosses = (y0 <= ys) & (ys < y1)  # (edge, row)
            dy = np.where(p1[:, 1] == p0[:, 1], 1.0, p1[:, 1] - p0[:, 1])[:, None]
            x_cross = p0[:, :1] + (ys - p0[:, 1:]) * (p1[:, :1] - p0[:, :1]) / dy
            flips = crosses[:, :, None] & (xc < x_cross[:, :, None])  # (edge, row, column)
            c, r = np.nonzero((flips.sum(axis=0) % 2).T)
            return np.stack([c + lo[0], r + lo[1]], axis=1).astype(np.int64)
        # Rows each edge crosses: centres y with min(y0, y1) <= y < max(y0, y1).
        first = np.searchsorted(ys, np.minimum(p0[:, 1], p1[:, 1]), side="left")
        n_rows = np.maximum(np.searchsorted(ys, np.maximum(p0[:, 1], p1[:, 1]), side="left") - first, 0)
        edge = np.repeat(np.arange(len(p0)), n_rows)
        row = np.arange(n_rows.sum()) - np.repeat(np.cumsum(n_rows) - n_rows, n_rows) + np.repeat(first, n_rows)
        a, b, y = p0[edge], p1[edge], ys[row]
        x_cross = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
        # Even-odd rule on the ray towards +x: the centres strictly west of a crossing are flipped (a centre
        # on an edge is outside on the edge's -x side), as a difference array over each row.
        west = np.searchsorted(xc, x_cross, side="left")
        order = np.argsort(row, kind="stable")
        row, west = row[order], west[order]
        width, found = len(xc), []
        rows_per_chunk = max(1, RASTER_CHUNK_CELLS // (width + 1))
        for r0 in range(0, len(ys), rows_per_chunk):
            r1 = min(r0 + rows_per_chunk, len(ys))
            s0, s1 = np.searchsorted(row, (r0, r1))
            flips = np.zeros((r1 - r0, width + 1), np.int32)
            np.add.at(flips, (row[s0:s1] - r0, 0), 1)
            np.add.at(flips, (row[s0:s1] - r0, west[s0:s1]), -1)
            r, c = np.nonzero(np.cumsum(flips, axis=1)[:, :width] % 2)
            found.append(np.stack([c + lo[0], r + r0 + lo[1]], axis=1))
        cols = np.concatenate(found).astype(np.int64) if found else np.zeros((0, 2), np.int64)
        return cols[np.lexsort((cols[:, 1], cols[:, 0]))]

    def boxes(self) -> tuple[Box, ...]:
        """The voxel columns merged into boxes: runs along y, joined across x where they repeat."""
        cols = self.columns()
        if not len(cols):
            return ()
        i, j = cols[:, 0], cols[:, 1]
        # Runs along y within a column of x: a new run where i changes or j jumps.
        new_run = np.ones(len(cols), bool)
        new_run[1:] = (i[1:] != i[:-1]) | (j[1:] != j[:-1] + 1)
        run_start = np.flatnonzero(new_run)
        run_end = np.append(run_start[1:], len(cols)) - 1
        ri, r0, r1 = i[run_start], j[run_start], j[run_end] + 1
        # The same run (r0, r1) in consecutive columns of x grows one box.
        order = np.lexsort((ri, r1, r0))
        ri, r0, r1 = ri[order], r0[order], r1[order]
        new_box = np.ones(len(ri), bool)
        new_box[1:] = (r0[1:] != r0[:-1]) | (r1[1:] != r1[:-1]) | (ri[1:] != ri[:-1] + 1)
        box_start = np.flatnonzero(new_box)
        box_end = np.append(box_start[1:], len(ri)) - 1
        boxes = [Box((int(ri[s]), int(r0[s]), self.bottom), (int(ri[e]) + 1, int(r1[s]), self.height))
                 for s, e in zip(box_start, box_end)]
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

    @cached_property
    def content_hash(self) -> str:
        """First 12 hex digits of the SHA-256 of the city's geometry (size, cell, start, buildings) as
        canonical JSON: what a route or a summary records to say which city it flew (name and notes left out)."""
        data = self.to_json()
        geometry = {k: data[k] for k in ("size", "cell", "start", "start_yaw_deg", "buildings")}
        text = json.dumps(geometry, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:12]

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
        """The facade cells of `grid` (wall cells along the footprints' turned edges), built on first use and
        shared (read-only arrays)."""
        from .facades import build_facade_cells  # facades imports this module: import on use

        cells = build_facade_cells(self.grid, self.cell, self.buildings)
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
    if fp.clipped:
        out["clipped"] = True
    if fp.cut_height is not None:
        out["cut_height"] = fp.cut_height
    return out


# ------------------------------------------------------------------------------------------ loading


def show(value: Any) -> str:
    """A short repr of a value from a file, for one-line messages (long lists, strings and ints cut)."""
    return _SHORT.repr(value)


_SHORT = reprlib.Repr()
_SHORT.maxlevel, _SHORT.maxlist, _SHORT.maxdict, _SHORT.maxstring, _SHORT.maxlong, _SHORT.maxother = 2, 4, 4, 40, 24, 40


def read_json(path: str | Path, what: str = "city") -> Any:
    """Parse a UTF-8 JSON file of at most `MAX_FILE_BYTES` (a BOM is allowed); `CityError` in one line if not.

    Shared by every reader of the project's JSON files (cities, manifests), so each refuses a missing,
    huge, binary, Latin-1, truncated or too deeply nested file the same way.
    """
    path = Path(path)
    try:
        if path.exists() and not path.is_file() and not path.is_dir():  # a FIFO would block, a device never end
            raise CityError(f"{path}: not a regular file")
        with path.open("rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)
    except OSError as e:
        raise CityError(f"{path}: cannot read the {what} file ({e.strerror})") from None
    if len(raw) > MAX_FILE_BYTES:
        raise CityError(f"{path}: larger than {MAX_FILE_BYTES // 2**20} MiB, the limit for a {what} file")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise CityError(f"{path}: not UTF-8 text (byte 0x{raw[e.start]:02x} at offset {e.start}); "
                        f"{what} files are UTF-8 JSON") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise CityError(f"{path}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    except RecursionError:
        raise CityError(f"{path}: not usable JSON: nested too deeply") from None
    except ValueError as e:  # an integer of more than sys.get_int_max_str_digits() digits
        raise CityError(f"{path}: not usable JSON: {str(e).split(':')[0].lower()}") from None


def open_for_writing(path: str | Path, binary: bool = False):
    """Open `path` to write (created or truncated), refusing to follow a symbolic link onto another file.

    Raises `OSError` (ELOOP, "is a symbolic link ...") for a link, so callers word it like any write error.
    """
    path = Path(path)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o666)
    except OSError as e:
        if e.errno == errno.ELOOP or path.is_symlink():
            raise OSError(errno.ELOOP, "is a symbolic link; refusing to write through it", str(path)) from None
        raise
    return os.fdopen(fd, "wb" if binary else "w", **({} if binary else {"newline": "", "encoding": "utf-8"}))


def load_city(path: str | Path) -> City:
    """Read and validate a city file; raise `CityError` naming the file and field on any problem."""
    return city_from_dict(read_json(path, "city"), source=str(path))


def field_memory_bytes(size: tuple[int, ...], training: bool = False) -> int:
    """Peak memory (bytes) of a field `size` before its facades: `check`, or one training env if `training`.

    From the per-voxel figures measured at the limit (README, Reliability); a city's exposed faces add
    about `CHECK_BYTES_PER_FACE` each on top.
    """
    base, per_voxel = (ENV_BASE_BYTES, ENV_BYTES_PER_VOXEL) if training else (BASE_BYTES, CHECK_BYTES_PER_VOXEL)
    return int(base + per_voxel * math.prod(int(c) for c in size))


def check_field_size(size: tuple[int, ...], source: str = "<city>", where: str = "size",
                     max_bytes: int | None = None, training: bool = False) -> int:
    """The voxel count of a field `size`, or `CityError` naming `where` if it is over `MAX_VOXELS` (or, with
    `max_bytes`, if `field_memory_bytes(size, training)` is over it).

    Call it before allocating anything of the field's size (city files, the generator, the env); an empty
    `source` or `where` is left out of the message.
    """
    n_voxels = math.prod(int(c) for c in size)
    need = field_memory_bytes(size, training)
    at = ": ".join(p for p in (source, where) if p)
    if n_voxels > MAX_VOXELS:
        raise CityError(f"{at}: {list(size)} is {n_voxels:,} voxels, more than the limit {MAX_VOXELS:,} (it would "
                        f"take about {need / 2**30:,.1f} GiB{' to train on' if training else ''})")
    if max_bytes is not None and need > max_bytes:
        raise CityError(f"{at}: {list(size)} would take about {need / 2**30:.1f} GiB"
                        f"{' to train on' if training else ''}, more than the {max_bytes / 2**30:.1f} GiB allowed")
    return n_voxels


def city_from_dict(data: Any, source: str = "<city>") -> City:
    """Validate a parsed city dict (the JSON format) and build a `City`."""
    v = _Validator(source)
    if not isinstance(data, dict):
        v.fail("top level", "must be a JSON object")
    v.keys("top level", data, TOP_KEYS, OPTIONAL_TOP_KEYS)
    name = data["name"]
    if not isinstance(name, str) or not name or len(name) > MAX_NAME_CHARS:
        v.fail("name", f"must be a string of 1 to {MAX_NAME_CHARS} characters, got {show(name)}")
    size = v.int_vector("size", data["size"], 3)
    if min(size) < 2 * EDGE_MARGIN_M + 1:
        v.fail("size", f"every side must be at least {2 * EDGE_MARGIN_M + 1} m, got {list(size)}")
    check_field_size(size, source)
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
    if isinstance(yaw, bool) or not isinstance(yaw, (int, float)) or not (isinstance(yaw, int) or math.isfinite(yaw)) \
            or yaw % 90:
        v.fail("start_yaw_deg", f"must be a multiple of 90, got {show(yaw)}")
    raw_buildings = data["buildings"]
    if not isinstance(raw_buildings, list) or not raw_buildings:
        v.fail("buildings", "must be a non-empty list")
    if len(raw_buildings) > np.iinfo(np.int16).max:
        v.fail("buildings", f"{len(raw_buildings)} buildings; at most {np.iinfo(np.int16).max} are supported")
    buildings = []
    n_boxes = 0
    for i, raw in enumerate(raw_buildings):
        buildings.append(v.building(i, raw, size))
        n_boxes += len(buildings[-1].boxes)
        if n_boxes > MAX_BOXES:
            v.fail("buildings", f"more than {MAX_BOXES:,} boxes in all (footprints count their rasterised boxes) "
                   f"by building {i}")
    table = _BoxTable(tuple(buildings))
    table.check_separation(v)
    if "origin_lonlat" in data:  # two finite numbers inside WGS84 (geo.check_lonlat's rule)
        from .geo import GeoError, check_lonlat

        try:
            check_lonlat(*v.number_vector("origin_lonlat", data["origin_lonlat"], 2))
        except GeoError as e:
            v.fail("origin_lonlat", f"{e} (longitude, latitude of the field corner (0, 0))")
    if "rotation_deg" in data:  # the field's x axis, degrees counter-clockwise from east (geo.LocalFrame)
        (rotation,) = v.number_vector("rotation_deg", [data["rotation_deg"]], 1)
        if not -360.0 <= rotation <= 360.0:
            v.fail("rotation_deg", f"must be between -360 and 360 degrees, got {show(data['rotation_deg'])}")
    extra = {k: data[k] for k in OPTIONAL_TOP_KEYS - {"start_yaw_deg"} if k in data}
    city = City(name, size, cell, start, int(yaw) % 360, tuple(buildings), extra)
    owner = table.owner_of(city.start_voxel)
    if owner is not None:
        v.fail("start", f"{list(start)} is inside building {owner}")
    return city


class _Validator:
    """Checks one field at a time and raises `CityError` with the file, building and field named."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, where: str, problem: str, building: int | None = None) -> NoReturn:
        prefix = f"buildings[{building}]." if building is not None else ""
        raise CityError(f"{self.source}: {prefix}{where}: {problem}", building)

    def keys(self, where: str, obj: dict, required: set[str], optional: set[str] = frozenset(), building=None):
        missing = sorted(required - obj.keys())
        extra = sorted(obj.keys() - required - optional)
        if missing:
            self.fail(where, f"missing key(s) {', '.join(missing)}", building)
        if extra:
            names = ", ".join(k[:40] for k in extra[:8]) + (", ..." if len(extra) > 8 else "")
            self.fail(where, f"unknown key(s) {names}", building)

    def number_vector(self, where: str, value: Any, n: int, building=None) -> tuple[float, ...]:
        if not isinstance(value, list) or len(value) != n:
            self.fail(where, f"must be a list of {n} numbers, got {show(value)}", building)
        out = []
        for c in value:
            if isinstance(c, bool) or not isinstance(c, (int, float)):
                self.fail(where, f"must hold numbers, got {show(c)}", building)
            if isinstance(c, float) and not math.isfinite(c):
                self.fail(where, f"must hold finite numbers, got {c!r}", building)
            if not -MAX_COORDINATE <= c <= MAX_COORDINATE:  # also keeps huge integers out of float()
                self.fail(where, f"must hold numbers from -{MAX_COORDINATE:,.0f} to {MAX_COORDINATE:,.0f}, got "
                          f"{show(c)}", building)
            out.append(float(c))
        return tuple(out)

    def whole(self, where: str, value: Any, building: int | None, rule: str) -> int:
        """A whole number (an int, or a float with no fraction), else a failure saying `rule`."""
        if isinstance(value, bool) or not isinstance(value, (int, float)) or \
                (isinstance(value, float) and not (math.isfinite(value) and value.is_integer())):
            self.fail(where, f"must be a whole number {rule}, got {show(value)}", building)
        return int(value)

    def int_vector(self, where: str, value: Any, n: int, building=None) -> tuple[int, ...]:
        numbers = self.number_vector(where, value, n, building)
        if any(c != int(c) for c in numbers):
            self.fail(where, f"must hold whole metres, got {show(value)}", building)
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
            where = "above" if hi[2] > size[2] else f"closer than {EDGE_MARGIN_M} m to"
            self.fail(f"{prefix}max", f"top z = {hi[2]} is {where} the ceiling {size[2]}", building)
        return Box(lo, hi)  # type: ignore[arg-type]

    def building(self, i: int, raw: Any, size: tuple[int, ...]) -> Building:
        if not isinstance(raw, dict):
            self.fail("", "must be an object", i)
        if "boxes" in raw:
            self.keys("", raw, {"boxes"}, building=i)
            if not isinstance(raw["boxes"], list) or not raw["boxes"]:
                self.fail("boxes", "must be a non-empty list of boxes", i)
            if len(raw["boxes"]) > MAX_BOXES_PER_BUILDING:
                self.fail("boxes", f"{len(raw['boxes']):,} boxes, more than the {MAX_BOXES_PER_BUILDING:,} allowed "
                          "per building", i)
            return Building(tuple(self.box(f"boxes[{n}].", b, size, i) for n, b in enumerate(raw["boxes"])))
        if "footprint" in raw:
            return self.footprint_building(i, raw, size)
        self.keys("", raw, BOX_KEYS, building=i)
        return Building((self.box("", raw, size, i),))

    def ring(self, where: str, raw: Any, building: int) -> tuple[Ring, shapely.Polygon]:
        """A polygon ring of at least 3 distinct [x, y] points, not crossing itself, of non-zero area."""
        if not isinstance(raw, list) or len(raw) < 3:
            self.fail(where, "must be a list of at least 3 [x, y] points", building)
        points = [self.number_vector(f"{where}[{n}]", p, 2, building) for n, p in enumerate(raw)]
        if len(points) > 3 and points[0] == points[-1]:
            points.pop()  # a closed ring (GeoJSON style) repeats its first point
        if len(set(points)) != len(points):
            self.fail(where, "repeats a point", building)
        polygon = shapely.Polygon(points)
        if not shapely.is_valid(polygon):
            if shapely.convex_hull(polygon).area == 0:
                self.fail(where, "has zero area", building)
            self.fail(where, f"crosses or touches itself ({_reason(polygon)})", building)
        return tuple(points), polygon  # type: ignore[return-value]

    def footprint_building(self, i: int, raw: dict, size: tuple[int, ...]) -> Building:
        self.keys("", raw, FOOTPRINT_KEYS, OPTIONAL_FOOTPRINT_KEYS, building=i)
        raw_holes = raw.get("holes", [])
        if not isinstance(raw_holes, list):
            self.fail("holes", "must be a list of rings", i)
        n_points = sum(len(r) if isinstance(r, list) else 0 for r in (raw["footprint"], *raw_holes))
        if n_points > MAX_POINTS_PER_BUILDING:
            self.fail("footprint", f"{n_points:,} points with its holes, more than the {MAX_POINTS_PER_BUILDING:,} "
                      "allowed per building", i)
        outer, shell = self.ring("footprint", raw["footprint"], i)
        x0, y0, x1, y1 = shell.bounds
        for axis, lo, hi, side in (("x", x0, x1, size[0]), ("y", y0, y1, size[1])):
            if lo < 0 or hi > side:  # before rasterising: the raster never leaves the field
                self.fail("footprint", f"outside the field along {axis} (from {lo:g} to {hi:g} m, field "
                          f"{list(size)})", i)
        holes = []
        for n, h in enumerate(raw_holes):
            hole, polygon = self.ring(f"holes[{n}]", h, i)
            if not shell.covers(polygon):
                self.fail(f"holes[{n}]", "is not inside the footprint", i)
            holes.append(hole)
        if holes:
            whole = shapely.Polygon(outer, holes)
            if not shapely.is_valid(whole):
                self.fail("holes", f"overlap each other or the footprint's outline ({_reason(whole)})", i)
        height = self.whole("height", raw.get("height", DEFAULT_FOOTPRINT_HEIGHT_M), i, "of metres, at least 1")
        if height < 1:
            self.fail("height", f"must be a whole number of metres, at least 1, got {height!r}", i)
        clipped = raw.get("clipped", False)
        if not isinstance(clipped, bool):
            self.fail("clipped", f"must be true or false, got {show(clipped)}", i)
        if clipped and height != size[2]:
            self.fail("height", f"{show(height)} m, but a clipped building stands to the ceiling: its height must be "
                      f"the field's, {size[2]} m", i)
        if not clipped and height > size[2] - EDGE_MARGIN_M:
            where = "above" if height > size[2] else f"closer than {EDGE_MARGIN_M} m to"
            self.fail("height", f"{show(height)} m is {where} the ceiling {size[2]} (a building cut at the ceiling "
                      f"is marked \"clipped\": true)", i)
        bottom = self.whole("bottom", raw.get("bottom", 0), i, f"of metres from 0 to below the height {height}")
        if not 0 <= bottom < height:
            self.fail("bottom", f"must be a whole number of metres from 0 to below the height {height}, "
                      f"got {show(bottom)}", i)
        cut = raw.get("cut_height")
        if cut is not None:
            if not clipped:
                self.fail("cut_height", "is only for a clipped building (\"clipped\": true)", i)
            cut = self.whole("cut_height", cut, i, f"of metres from above the bottom {bottom} to the height {height}")
            if not bottom < cut <= height:
                self.fail("cut_height", f"must be a whole number of metres from above the bottom {bottom} to the "
                          f"height {height}, got {show(cut)}", i)
        building = Building.from_footprint(Footprint(outer, tuple(holes), height, bottom, clipped, cut))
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


def _reason(polygon: shapely.Polygon) -> str:
    """shapely's reason for an invalid polygon, as "self-intersection at (x, y)"."""
    reason = shapely.is_valid_reason(polygon)
    m = re.fullmatch(r"(.*)\[(\S+) (\S+)\]", reason)
    return f"{m[1].lower()} at ({float(m[2]):g}, {float(m[3]):g})" if m else reason.lower()


class _BoxTable:
    """Every box of a city as int64 rows `(x0, y0, z0, x1, y1, z1)`, grouped by building, duplicates dropped."""

    def __init__(self, buildings: tuple[Building, ...]):
        self.buildings = buildings
        counts = np.array([len(b.boxes) for b in buildings])
        rows = np.array([(*x.min, *x.max) for b in buildings for x in b.boxes], dtype=np.int64).reshape(-1, 6)
        owner = np.repeat(np.arange(len(buildings)), counts)
        table = np.unique(np.column_stack([owner, rows]), axis=0)  # sorted by building
        self.owner, self.rows = table[:, 0], table[:, 1:]
        self.first = np.searchsorted(self.owner, np.arange(len(buildings) + 1))
        self.lo = np.minimum.reduceat(self.rows[:, :3], self.first[:-1])
        self.hi = np.maximum.reduceat(self.rows[:, 3:], self.first[:-1])

    def boxes_of(self, b: int) -> np.ndarray:
        return self.rows[self.first[b]:self.first[b + 1]]

    def owner_of(self, voxel: tuple[int, int, int]) -> int | None:
        """The lowest building id with a box holding `voxel`, or None."""
        p = np.asarray(voxel)
        inside = np.all((self.rows[:, :3] <= p) & (p < self.rows[:, 3:]), axis=1)
        return int(self.owner[np.argmax(inside)]) if inside.any() else None

    def check_separation(self, v: _Validator) -> None:
        """Refuse buildings whose boxes overlap or touch (closed boxes intersect).

        Two footprint buildings may touch: for such a pair only sharing voxels (open boxes intersect) fails.
        Candidate pairs come from an R-tree (shapely's STRtree) over the buildings' bounding rectangles, and
        each pair's boxes from an R-tree over one of them, so the work grows with the boxes that are near
        each other, not with the square of their number. The pair reported is the one with the lowest
        later building, then the lowest earlier one.
        """
        lo, hi = self.lo, self.hi
        rects = shapely.box(lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1])
        a, b = shapely.STRtree(rects).query(rects, predicate="intersects")  # closed rectangles: touching counts
        keep = (a < b) & (lo[a, 2] <= hi[b, 2]) & (lo[b, 2] <= hi[a, 2])
        is_fp = np.array([x.footprint is not None for x in self.buildings])
        for x, y in sorted(zip(a[keep].tolist(), b[keep].tolist()), key=lambda p: (p[1], p[0])):
            both_fp = bool(is_fp[x] and is_fp[y])
            if _boxes_meet(self.boxes_of(x), self.boxes_of(y), strict=both_fp):
                if both_fp:
                    v.fail("footprint", f"shares voxels with building {x}; footprint buildings may touch but "
                           "not overlap", y)
                v.fail("min/max", f"overlaps or touches building {x}; buildings need a gap of at least 1 m", y)


def _meet(p: np.ndarray, q: np.ndarray, strict: bool) -> np.ndarray:
    """Per row pair: whether box `p` and box `q` share voxels (`strict`) or touch (closed boxes intersect)."""
    if strict:
        return np.all((p[:, :3] < q[:, 3:]) & (q[:, :3] < p[:, 3:]), axis=1)
    return np.all((p[:, :3] <= q[:, 3:]) & (q[:, :3] <= p[:, 3:]), axis=1)


def _boxes_meet(p: np.ndarray, q: np.ndarray, strict: bool) -> bool:
    """Whether any box of `p` meets any box of `q` (see `_meet`), in chunks of at most `PAIR_CHUNK` pairs."""
    if len(p) * len(q) <= PAIR_CHUNK:
        i, j = np.divmod(np.arange(len(p) * len(q)), len(q))
        return bool(_meet(p[i], q[j], strict).any())
    tree = shapely.STRtree(shapely.box(q[:, 0], q[:, 1], q[:, 3], q[:, 4]))
    step = max(64, PAIR_CHUNK // len(q))
    for s in range(0, len(p), step):
        c = p[s:s + step]
        i, j = tree.query(shapely.box(c[:, 0], c[:, 1], c[:, 3], c[:, 4]), predicate="intersects")
        if _meet(c[i], q[j], strict).any():
            return True
    return False
