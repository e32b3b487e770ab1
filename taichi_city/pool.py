"""Many cities packed into one set of fixed-capacity flat arrays, so one env can hold N distinct cities.

A pool has `slots`; each slot owns a fixed region of every flat array (its offsets, `slot * capacity`,
are stored per slot as well, and readers use the stored offsets). A city's arrays are position
independent (every index in them is relative to the city), so putting a city into a slot is a copy of
its arrays into the slot's regions and a few per-slot numbers: the array shapes never change, and a
Taichi env built over the pool's shapes swaps cities without compiling anything.

Per slot, what the env reads (flat, C order):
- `clearance` (u8): the Chebyshev clearance of `rays.clearance_grid`, voxel `(i, j, k)` at
  `voxel_offset + (i * sy + j) * sz + k`; 0 is a building voxel.
- `column_base` (i32): the face lookup of `facades.FacadeCells`, `(i, j, d)` at
  `column_offset + (i * sy + j) * 4 + d`, an index into the slot's part of `slot_cell` or -1.
- `slot_cell` (i32): the cell of each face slot (`face_offset + base + k`), a city cell index or -1.
- per cell (`cell_offset + c`): `cell_centre` (f32 x 3, metres), `cell_building`, `cell_row`,
  `cell_direction` (the outward normal as a yaw index), `cell_normal` (f32 x 3, the outward unit normal).
- per building (`building_offset + b`): `building_first`, `building_count` (its cells, city indices).
- per slot: `size` (sx, sy, sz), `start` (i, j, k, yaw index of 4, the city's: the env scales the yaw to its
  `headings`), `n_cells`, `n_buildings`, and the start's building and target cell when no building order is
  given (`start_choice`).

`CityArrays.from_city(city)` builds one city's arrays (numpy), `CityPool.put(slot, arrays)` copies them
in, `CityPool.city_arrays(slot)` reads them back.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from .city import City
from .rays import clearance_grid


class PoolError(ValueError):
    """A city that does not fit a pool's capacity, or a slot that does not exist; one line."""


@dataclass(frozen=True)
class CityArrays:
    """One city's flat arrays, every index relative to the city (see the module docstring)."""

    size: tuple[int, int, int]
    start: tuple[int, int, int, int]
    clearance: np.ndarray
    column_base: np.ndarray
    slot_cell: np.ndarray
    cell_centre: np.ndarray
    cell_building: np.ndarray
    cell_row: np.ndarray
    cell_direction: np.ndarray
    cell_normal: np.ndarray
    building_first: np.ndarray
    building_count: np.ndarray
    start_building: int
    start_target: int
    name: str = ""

    @property
    def n_cells(self) -> int:
        return len(self.cell_building)

    @property
    def n_buildings(self) -> int:
        return len(self.building_first)

    @classmethod
    def from_city(cls, city: City) -> CityArrays:
        """The arrays of `city` (its shared grid and cells; the clearance is computed here)."""
        cells = city.cells
        if cells.n == 0:
            raise PoolError(f"{city.name}: the city has no facade cell to inspect")
        building, target, _ = start_choice(cells.centre, cells.building, cells.first, cells.count, city.start_voxel)
        return cls(
            size=tuple(int(s) for s in city.size),  # type: ignore[arg-type]
            start=tuple(int(s) for s in city.start_pose),  # type: ignore[arg-type]
            clearance=clearance_grid(city.grid).ravel(),
            column_base=np.ascontiguousarray(cells.column_base, dtype=np.int32).ravel(),
            slot_cell=np.asarray(cells.slot_cell, dtype=np.int32),
            cell_centre=np.asarray(cells.centre, dtype=np.float32),
            cell_building=np.asarray(cells.building, dtype=np.int32),
            cell_row=np.asarray(cells.row, dtype=np.int32),
            cell_direction=np.asarray(cells.direction, dtype=np.int32),
            cell_normal=np.asarray(cells.normal, dtype=np.float32),
            building_first=np.asarray(cells.first, dtype=np.int32),
            building_count=np.asarray(cells.count, dtype=np.int32),
            start_building=building,
            start_target=target,
            name=city.name,
        )

    def need(self) -> dict[str, int]:
        """The capacity this city takes, named like `PoolCapacity`'s fields (less `slots`)."""
        sx, sy, sz = self.size
        return {"voxels": sx * sy * sz, "columns": sx * sy, "face_slots": len(self.slot_cell),
                "cells": self.n_cells, "buildings": self.n_buildings}


def start_choice(centre: np.ndarray, building: np.ndarray, first: np.ndarray, count: np.ndarray,
                 start_voxel: Sequence[int], order: Sequence[int] | None = None,
                 one_building: bool = True) -> tuple[int, int, int]:
    """(current building, target cell, position in the order) at an episode's start: the cell nearest
    to the start (squared metres in float32, ties to the lower index) and its building; with a building
    order and the one-building rule, the first building of the order that has cells and its cell nearest
    to the start. Nothing is inspected at a start, so this is the same for every episode. The arrays are
    a city's cells (`FacadeCells.centre`, `.building`, `.first`, `.count`, or a `CityArrays`' own)."""
    start = np.array(start_voxel, dtype=np.float32) + np.float32(0.5)
    q = centre - start
    d2 = q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2]
    nearest = int(np.argmin(d2))
    current, target, order_pos = int(building[nearest]), nearest, 0
    if one_building and order is not None:
        order_pos = next(k for k, b in enumerate(order) if count[b] > 0)
        current = int(order[order_pos])
        lo = int(first[current])
        target = lo + int(np.argmin(d2[lo:lo + int(count[current])]))
    return current, target, order_pos


@dataclass(frozen=True)
class PoolCapacity:
    """How much of each array one slot owns, and how many slots. Memory: about `voxels + 4 * columns * 4
    + 4 * face_slots + 36 * cells + 8 * buildings` bytes per slot."""

    slots: int
    voxels: int
    """Field voxels (sx * sy * sz) of the largest city a slot takes."""
    columns: int
    """Voxel columns (sx * sy)."""
    face_slots: int
    """Face lookup entries (`FacadeCells.slot_cell`)."""
    cells: int
    buildings: int

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, np.integer)) and v >= 1):
                raise PoolError(f"pool capacity {f.name} must be a whole number >= 1, got {v!r}")

    @classmethod
    def fitting(cls, cities: Sequence[CityArrays], slots: int | None = None, headroom: float = 1.0) -> PoolCapacity:
        """The smallest capacity holding every one of `cities` (times `headroom`, for cities to come)."""
        if not cities:
            raise PoolError("a pool needs at least one city")
        needs = [c.need() for c in cities]
        return cls(slots=slots or len(cities),
                   **{k: int(math.ceil(max(n[k] for n in needs) * headroom)) for k in needs[0]})

    @classmethod
    def for_distribution(cls, dist: Any, slots: int, sample: int = 32, headroom: float = 1.25) -> PoolCapacity:
        """Room in each slot for the cities `dist` (a `citydist.CityDistribution`) draws: its largest field
        exactly, and `headroom` times the most cells, face slots and buildings of `sample` draws (seeds
        from 2^40 on, so the sample is not the training stream's start). A rarer larger city is refused by
        `put` / `InspectionEnv.set_city` with a `PoolError`: draw another."""
        sx, sy, sz = dist.max_field
        needs = [CityArrays.from_city(dist.draw(2**40 + s)).need() for s in range(sample)]
        more = {k: int(math.ceil(max(n[k] for n in needs) * headroom)) for k in ("face_slots", "cells", "buildings")}
        return cls(slots=slots, voxels=sx * sy * sz, columns=sx * sy, **more)

    def check_fits(self, arrays: CityArrays) -> None:
        """`PoolError` naming the first capacity `arrays` exceeds."""
        for k, v in arrays.need().items():
            if v > getattr(self, k):
                raise PoolError(f"city {arrays.name or '?'} needs {v:,} {k.replace('_', ' ')}, more than the pool's "
                                f"{getattr(self, k):,} per slot")

    def bytes_per_slot(self) -> int:
        return self.voxels + 16 * self.columns + 4 * self.face_slots + 36 * self.cells + 8 * self.buildings


# The pool's flat arrays: (name, per-slot capacity field, dtype, trailing shape).
ARRAYS = (
    ("clearance", "voxels", np.uint8, ()),
    ("column_base", "columns4", np.int32, ()),
    ("slot_cell", "face_slots", np.int32, ()),
    ("cell_centre", "cells", np.float32, (3,)),
    ("cell_building", "cells", np.int32, ()),
    ("cell_row", "cells", np.int32, ()),
    ("cell_direction", "cells", np.int32, ()),
    ("cell_normal", "cells", np.float32, (3,)),
    ("building_first", "buildings", np.int32, ()),
    ("building_count", "buildings", np.int32, ()),
)
OFFSETS = {"voxels": "voxel_offset", "columns4": "column_offset", "face_slots": "face_offset",
           "cells": "cell_offset", "buildings": "building_offset"}
"""Per-slot offset array of each capacity."""
EMPTY_VALUE = {"clearance": 0, "column_base": -1, "slot_cell": -1}
"""What an unused entry holds (0 elsewhere): a slot's unused voxels read as buildings, unused faces as none."""


class CityPool:
    """Fixed-capacity flat numpy arrays holding up to `capacity.slots` cities (see the module docstring).

    Slots start empty (`n_cells` 0); `put` fills one. The per-slot numbers are int32 arrays of length
    `slots`: `size (slots, 3)`, `start (slots, 4)`, `n_cells`, `n_buildings`, `n_face_slots`, `start_building`,
    `start_target`, and the offsets `voxel_offset`, `column_offset`, `face_offset`, `cell_offset`,
    `building_offset`.
    """

    def __init__(self, capacity: PoolCapacity):
        self.capacity = capacity
        per = self._per_slot()
        s = capacity.slots
        for name, cap, dtype, tail in ARRAYS:
            setattr(self, name, np.full((s * per[cap], *tail), EMPTY_VALUE.get(name, 0), dtype=dtype))
        for cap, off in OFFSETS.items():
            setattr(self, off, (np.arange(s, dtype=np.int64) * per[cap]).astype(np.int32))
        if s * max(per.values()) >= 2**31:
            raise PoolError(f"a pool of {s} slots of {max(per.values()):,} entries does not fit int32 offsets")
        self.size = np.zeros((s, 3), np.int32)
        self.start = np.zeros((s, 4), np.int32)
        self.n_cells = np.zeros(s, np.int32)
        self.n_buildings = np.zeros(s, np.int32)
        self.n_face_slots = np.zeros(s, np.int32)
        self.start_building = np.zeros(s, np.int32)
        self.start_target = np.zeros(s, np.int32)
        self.names = [""] * s

    def _per_slot(self) -> dict[str, int]:
        c = self.capacity
        return {"voxels": c.voxels, "columns4": 4 * c.columns, "face_slots": c.face_slots, "cells": c.cells,
                "buildings": c.buildings}

    @classmethod
    def of(cls, cities: Sequence[City | CityArrays], slots: int | None = None, headroom: float = 1.0) -> CityPool:
        """A pool just large enough for `cities` (times `headroom`), holding them in slots 0, 1, ..."""
        arrays = [c if isinstance(c, CityArrays) else CityArrays.from_city(c) for c in cities]
        pool = cls(PoolCapacity.fitting(arrays, slots, headroom))
        for s, a in enumerate(arrays):
            pool.put(s, a)
        return pool

    def check_fits(self, arrays: CityArrays) -> None:
        """`PoolError` naming the first capacity `arrays` exceeds."""
        self.capacity.check_fits(arrays)

    def put(self, slot: int, city: City | CityArrays) -> CityArrays:
        """Copy a city into `slot` (replacing what it held) and return its arrays."""
        if not 0 <= slot < self.capacity.slots:
            raise PoolError(f"slot {slot} is outside the pool's {self.capacity.slots} slots")
        a = city if isinstance(city, CityArrays) else CityArrays.from_city(city)
        self.check_fits(a)
        per = self._per_slot()
        for name, cap, _dtype, _tail in ARRAYS:
            src = getattr(a, name)
            dst = getattr(self, name)
            lo = int(getattr(self, OFFSETS[cap])[slot])
            dst[lo:lo + len(src)] = src
            dst[lo + len(src):lo + per[cap]] = EMPTY_VALUE.get(name, 0)
        self.size[slot] = a.size
        self.start[slot] = a.start
        self.n_cells[slot], self.n_buildings[slot] = a.n_cells, a.n_buildings
        self.n_face_slots[slot] = len(a.slot_cell)
        self.start_building[slot], self.start_target[slot] = a.start_building, a.start_target
        self.names[slot] = a.name
        return a

    def city_arrays(self, slot: int) -> CityArrays:
        """What `slot` holds, read back from the flat arrays (copies)."""
        sx, sy, sz = (int(v) for v in self.size[slot])
        n, b = int(self.n_cells[slot]), int(self.n_buildings[slot])
        lengths = {"voxels": sx * sy * sz, "columns4": sx * sy * 4, "face_slots": int(self.n_face_slots[slot]),
                   "cells": n, "buildings": b}
        out = {}
        for name, cap, _dtype, _tail in ARRAYS:
            lo = int(getattr(self, OFFSETS[cap])[slot])
            out[name] = getattr(self, name)[lo:lo + lengths[cap]].copy()
        return CityArrays(size=(sx, sy, sz), start=tuple(int(v) for v in self.start[slot]),  # type: ignore[arg-type]
                          start_building=int(self.start_building[slot]), start_target=int(self.start_target[slot]),
                          name=self.names[slot], **out)
