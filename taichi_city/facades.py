"""Facade cells: the units of inspection, cut from the exposed vertical faces of the voxel grid.

An exposed face is a vertical face of an occupied voxel whose horizontal neighbour (inside the field) is
free. Faces are grouped into cells of `cell_w x cell_h` metres by the key
`(building, direction, plane, u = along // cell_w, row = k // cell_h)`, where `plane` is the voxel index
across the face and `along` the voxel index along it. Cells are numbered in sorted key order, so the
index of a cell is stable for a given city. A 10 x 10 x 8 m box with 1 x 2 m cells has 4 x 10 x 4 = 160.

Directions are numbered like the drone's yaw: 0 = +x (east), 1 = +y (north), 2 = -x, 3 = -y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .city import EMPTY

DIRECTIONS = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], dtype=np.int64)
"""Unit xy vector of each direction index (also the drone's forward vector for yaw index 0..3)."""


@dataclass(frozen=True)
class FacadeCells:
    """All facade cells of a city, sorted by building, plus lookup tables from voxel faces to cells.

    Per cell (arrays of length `n`): `building`, `direction` (outward normal index), `plane`, `u`, `row`,
    `centre` (float32 metres, mean of its face centres), `normal` (float32 unit xy0 vector).
    Per building: cells `[first[b], first[b] + count[b])`.
    Face lookup: the cell of the face of voxel `(i, j, k)` with normal `d` is
    `slot_cell[column_base[i, j, d] + k]` (`-1` where there is none).
    """

    building: np.ndarray
    direction: np.ndarray
    plane: np.ndarray
    u: np.ndarray
    row: np.ndarray
    centre: np.ndarray
    normal: np.ndarray
    first: np.ndarray
    count: np.ndarray
    column_base: np.ndarray
    slot_cell: np.ndarray

    @property
    def n(self) -> int:
        return len(self.building)

    @property
    def n_buildings(self) -> int:
        return len(self.first)


FACE_CHUNK_VOXELS = 1 << 24
"""Voxels scanned at once for exposed faces: the scan's temporaries stay near 50 MB on any field."""


def exposed_faces(grid: np.ndarray) -> list[np.ndarray]:
    """Per direction, the `(m, 3)` voxel indices of occupied voxels whose neighbour that way is free.

    Scanned in slabs of x (one voxel of overlap each side) with occupancy packed 8 voxels of z to a byte,
    so the memory beyond the grid does not grow with the field and the scan reads an eighth of the
    voxels; the result is in `np.argwhere` order (sorted by i, j, k).
    """
    sx, sy = grid.shape[:2]
    step = max(1, FACE_CHUNK_VOXELS // max(1, grid[0].size))
    faces: list[list[np.ndarray]] = [[] for _ in DIRECTIONS]
    for x0 in range(0, sx, step):
        x1 = min(x0 + step, sx)
        lo, hi = max(x0 - 1, 0), min(x1 + 1, sx)
        packed = np.packbits(grid[lo:hi] != EMPTY, axis=2)  # bit 7 of byte b is voxel k = 8 b
        own = packed[x0 - lo:x0 - lo + (x1 - x0)]
        for d, (dx, dy) in enumerate(DIRECTIONS):
            free = np.zeros_like(own)  # neighbour inside the field and free, 8 voxels a byte
            nx = np.arange(x0, x1) + dx
            inside = (nx >= 0) & (nx < sx)
            ys, yt = slice(max(dy, 0), sy + min(dy, 0)), slice(max(-dy, 0), sy + min(-dy, 0))
            free[inside, yt] = ~packed[nx[inside] - lo][:, ys]
            hit = own & free
            fi, fj, fb = np.nonzero(hit)
            row, bit = np.nonzero(np.unpackbits(hit[fi, fj, fb][:, None], axis=1))
            faces[d].append(np.stack([fi[row] + x0, fj[row], fb[row] * 8 + bit], axis=1).astype(np.int64))
    return [np.concatenate(f) if f else np.zeros((0, 3), np.int64) for f in faces]


def build_facade_cells(grid: np.ndarray, cell: tuple[int, int]) -> FacadeCells:
    """Cut the exposed faces of a building-id grid into cells of `cell = (width, height)` metres.

    Keys are packed into one int64 (mixed radix, same order as the key tuples) when they fit, so grouping
    millions of faces is one 1-D sort.
    """
    cell_w, cell_h = cell
    n_buildings = int(grid.max()) + 1
    faces = exposed_faces(grid)
    # Per face (int32: every index fits): voxel i, j, k and direction d.
    i, j, k = (np.concatenate([f[:, a] for f in faces]).astype(np.int32) for a in range(3))
    d = np.repeat(np.arange(4, dtype=np.int32), [len(f) for f in faces])
    del faces
    b = grid[i, j, k].astype(np.int32)
    across_x = DIRECTIONS[d, 0] != 0
    plane, along = np.where(across_x, i, j), np.where(across_x, j, i)
    u, row = along // cell_w, k // cell_h
    del across_x, along
    radix = [n_buildings, 4, max(grid.shape[:2]), max(grid.shape[:2]) // cell_w + 1, grid.shape[2] // cell_h + 1]
    if math.prod(radix) < 2**62:
        packed = b.astype(np.int64)
        for c, r in zip((d, plane, u, row), radix[1:]):
            packed *= r
            packed += c
        _, first_face, face_cell = np.unique(packed, return_index=True, return_inverse=True)
        del packed
        keys = np.stack([c[first_face] for c in (b, d, plane, u, row)], axis=1).astype(np.int64)
    else:
        keys, face_cell = np.unique(np.stack([b, d, plane, u, row], axis=1).astype(np.int64), axis=0,
                                    return_inverse=True)
    del b, plane, u, row
    face_cell = face_cell.reshape(-1).astype(np.int32)
    n = len(keys)

    # Cell centre: the mean of the centres of its faces (metres), summed in face order.
    counts = np.bincount(face_cell, minlength=n)
    centre_axes = [i + 0.5 + 0.5 * DIRECTIONS[d, 0], j + 0.5 + 0.5 * DIRECTIONS[d, 1], k + 0.5]
    centre = np.stack([np.bincount(face_cell, weights=c, minlength=n) for c in centre_axes], axis=1)
    centre = (centre / counts[:, None]).astype(np.float32)
    normal = np.concatenate([DIRECTIONS[keys[:, 1]], np.zeros((n, 1), np.int64)], axis=1).astype(np.float32)

    building = keys[:, 0].astype(np.int32)
    count = np.bincount(building, minlength=n_buildings).astype(np.int32)
    first = (np.cumsum(count) - count).astype(np.int32)

    # Face lookup: each (column, direction) with exposed faces reserves slots for k = 0 .. top.
    column_base = np.full((grid.shape[0], grid.shape[1], 4), -1, dtype=np.int32)
    col_key = (i.astype(np.int64) * grid.shape[1] + j) * 4 + d
    order = np.lexsort((k, col_key))
    sorted_key = col_key[order]
    last = np.flatnonzero(np.append(sorted_key[1:] != sorted_key[:-1], True))  # the top face of each column
    uniq_cols, col_top = sorted_key[last], k[order][last]
    col_of_face = np.empty(len(col_key), np.int64)
    col_of_face[order] = np.repeat(np.arange(len(last)), np.diff(np.append(-1, last)))
    col_start = np.cumsum(col_top + 1) - (col_top + 1)
    ci, rest = np.divmod(uniq_cols, grid.shape[1] * 4)
    cj, cd = np.divmod(rest, 4)
    column_base[ci, cj, cd] = col_start
    slot_cell = np.full(int((col_top + 1).sum()), -1, dtype=np.int32)
    slot_cell[col_start[col_of_face] + k] = face_cell

    return FacadeCells(
        building=building,
        direction=keys[:, 1].astype(np.int32),
        plane=keys[:, 2].astype(np.int32),
        u=keys[:, 3].astype(np.int32),
        row=keys[:, 4].astype(np.int32),
        centre=centre,
        normal=normal,
        first=first,
        count=count,
        column_base=column_base,
        slot_cell=slot_cell,
    )
