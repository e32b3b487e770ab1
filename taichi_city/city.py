"""City files: load, validate and voxelise a field of buildings.

A city file is JSON (see the README for the format). Every building is a union of axis-aligned boxes
with integer corners in metres. Loading refuses a bad file with one `CityError` whose message names the
file, the building index and the field at fault, so a CLI can print it and exit without a traceback.

Voxels are 1 m cubes: voxel `(i, j, k)` covers `[i, i+1) x [j, j+1) x [k, k+1)`. The grid holds the
building id of each voxel, or `EMPTY`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

EMPTY = -1
"""Voxel value of free space in the building-id grid."""

MAX_VOXELS = 400_000_000
"""Largest field (in 1 m voxels) we agree to voxelise: about 1.2 GB for the id and clearance grids."""

EDGE_MARGIN_M = 1
"""Minimum free space between a building and the field's sides and ceiling, in metres."""

TOP_KEYS = {"name", "size", "cell", "start", "buildings"}
OPTIONAL_TOP_KEYS = {"start_yaw_deg", "origin_lonlat", "description"}
BOX_KEYS = {"min", "max"}


class CityError(ValueError):
    """A city file that cannot be used, with a message naming the file and the field at fault."""


@dataclass(frozen=True)
class Box:
    """Axis-aligned box of voxels, `min` inclusive, `max` exclusive, integer metres."""

    min: tuple[int, int, int]
    max: tuple[int, int, int]


@dataclass(frozen=True)
class Building:
    """A building: the union of its boxes (overlapping boxes of one building are allowed)."""

    boxes: tuple[Box, ...]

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

    def voxelize(self) -> np.ndarray:
        """Building-id grid, shape `size`, dtype int16, `EMPTY` where free."""
        grid = np.full(self.size, EMPTY, dtype=np.int16)
        for b_id, building in enumerate(self.buildings):
            for box in building.boxes:
                (x0, y0, z0), (x1, y1, z1) = box.min, box.max
                grid[x0:x1, y0:y1, z0:z1] = b_id
        return grid

    def to_json(self) -> dict[str, Any]:
        """The city as a JSON-ready dict in the file format (boxes written as min/max or boxes)."""

        def box_json(b: Box) -> dict[str, list[int]]:
            return {"min": list(b.min), "max": list(b.max)}

        buildings = [
            box_json(b.boxes[0]) if len(b.boxes) == 1 else {"boxes": [box_json(x) for x in b.boxes]}
            for b in self.buildings
        ]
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
        raise CityError(f"{self.source}: {prefix}{where}: {problem}")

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
        self.keys("", raw, BOX_KEYS, building=i)
        return Building((self.box("", raw, size, i),))


def _check_separation(v: _Validator, buildings: tuple[Building, ...]) -> None:
    """Refuse buildings whose boxes overlap or touch (closed boxes intersect), sweeping along x."""
    owner, lo, hi = [], [], []
    for b_id, b in enumerate(buildings):
        for box in b.boxes:
            owner.append(b_id)
            lo.append(box.min)
            hi.append(box.max)
    owner_a, lo_a, hi_a = np.array(owner), np.array(lo), np.array(hi)
    order = np.argsort(lo_a[:, 0], kind="stable")
    owner_a, lo_a, hi_a = owner_a[order], lo_a[order], hi_a[order]
    # Candidates for box n are the later boxes whose x-min is at most box n's x-max.
    last = np.searchsorted(lo_a[:, 0], hi_a[:, 0], side="right")
    for n in range(len(owner_a)):
        m = np.arange(n + 1, last[n])
        if m.size == 0:
            continue
        meet = np.all((lo_a[m] <= hi_a[n]) & (lo_a[n] <= hi_a[m]), axis=1) & (owner_a[m] != owner_a[n])
        if meet.any():
            a, b = sorted((int(owner_a[n]), int(owner_a[m[meet][0]])))
            v.fail("min/max", f"overlaps or touches building {a}; buildings need a gap of at least 1 m", b)
