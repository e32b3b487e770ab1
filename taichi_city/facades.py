"""Facade cells: the units of inspection, cut from the exposed vertical faces of the voxel grid.

An exposed face is a vertical face of an occupied voxel whose horizontal neighbour (inside the field) is
free. Faces are grouped into cells of `cell_w x cell_h` metres by the key
`(building, direction, plane, u = along // cell_w, row = k // cell_h)`, where `plane` is the voxel index
across the face and `along` the voxel index along it. Cells are numbered in sorted key order, so the
index of a cell is stable for a given city. A 10 x 10 x 8 m box with 1 x 2 m cells has 4 x 10 x 4 = 160.

Directions are numbered like the drone's yaw: 0 = +x (east), 1 = +y (north), 2 = -x, 3 = -y.
"""

from __future__ import annotations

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


def exposed_faces(grid: np.ndarray) -> list[np.ndarray]:
    """Per direction, the `(m, 3)` voxel indices of occupied voxels whose neighbour that way is free."""
    occupied = grid != EMPTY
    faces = []
    for dx, dy in DIRECTIONS:
        neighbour_free = np.zeros_like(occupied)
        sx = slice(max(dx, 0), grid.shape[0] + min(dx, 0))  # voxels whose neighbour is in the field
        sy = slice(max(dy, 0), grid.shape[1] + min(dy, 0))
        tx = slice(max(-dx, 0), grid.shape[0] + min(-dx, 0))
        ty = slice(max(-dy, 0), grid.shape[1] + min(-dy, 0))
        neighbour_free[tx, ty] = ~occupied[sx, sy]
        faces.append(np.argwhere(occupied & neighbour_free))
    return faces


def build_facade_cells(grid: np.ndarray, cell: tuple[int, int]) -> FacadeCells:
    """Cut the exposed faces of a building-id grid into cells of `cell = (width, height)` metres."""
    cell_w, cell_h = cell
    n_buildings = int(grid.max()) + 1
    rows = []  # per face: building, direction, plane, u, row, i, j, k
    for d, vox in enumerate(exposed_faces(grid)):
        i, j, k = vox.T
        b = grid[i, j, k].astype(np.int64)
        across_x = DIRECTIONS[d, 0] != 0
        plane, along = (i, j) if across_x else (j, i)
        rows.append(np.stack([b, np.full_like(b, d), plane, along // cell_w, k // cell_h, i, j, k], axis=1))
    faces = np.concatenate(rows)
    keys, face_cell = np.unique(faces[:, :5], axis=0, return_inverse=True)
    face_cell = face_cell.reshape(-1)
    n = len(keys)

    # Cell centre: the mean of the centres of its faces (metres).
    i, j, k, d = faces[:, 5], faces[:, 6], faces[:, 7], faces[:, 1]
    face_centre = np.stack([i + 0.5, j + 0.5, k + 0.5], axis=1) + 0.5 * np.concatenate(
        [DIRECTIONS[d], np.zeros((len(d), 1), np.int64)], axis=1
    )
    sums = np.zeros((n, 3))
    np.add.at(sums, face_cell, face_centre)
    counts = np.bincount(face_cell, minlength=n)
    centre = (sums / counts[:, None]).astype(np.float32)
    normal = np.concatenate([DIRECTIONS[keys[:, 1]], np.zeros((n, 1), np.int64)], axis=1).astype(np.float32)

    building = keys[:, 0].astype(np.int32)
    count = np.bincount(building, minlength=n_buildings).astype(np.int32)
    first = (np.cumsum(count) - count).astype(np.int32)

    # Face lookup: each (column, direction) with exposed faces reserves slots for k = 0 .. top.
    column_base = np.full((grid.shape[0], grid.shape[1], 4), -1, dtype=np.int32)
    col_key = (i * grid.shape[1] + j) * 4 + d
    uniq_cols, col_of_face = np.unique(col_key, return_inverse=True)
    col_top = np.zeros(len(uniq_cols), np.int64)
    np.maximum.at(col_top, col_of_face, k)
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
