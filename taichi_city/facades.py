"""Facade cells: the units of inspection, cut along the buildings' walls.

An exposed face is a vertical face of an occupied voxel whose horizontal neighbour (inside the field) is
free. Every exposed face belongs to exactly one cell, and a cell is one of two kinds:

- A *voxel cell* groups exposed faces by the key `(building, direction, plane, u = along // cell_w,
  row = k // cell_h)`, where `plane` is the voxel index across the face and `along` the voxel index along
  it. Boxes, unions of boxes, and the footprint edges that are axis-aligned on integer coordinates have
  these cells only (a 10 x 10 x 8 m box with 1 x 2 m cells has 4 x 10 x 4 = 160), exactly as before true
  walls existed.
- A *wall cell* lies on one of the other edges of a footprint (turned, or off the integer grid): the edge
  of length `L` is split into `max(1, round(L / cell_w))` equal segments (halves rounded up; fewer when
  the voxel columns that show the edge overlap more segments than they number, as 2 columns under a
  2.5 m off-grid edge: then the most segments they can each fill), and each segment into the same rows
  as voxel cells (`row = k // cell_h`, clipped to the building's bottom and top), so the cells' area is
  the wall's area whatever its angle. Its centre is on the real wall (segment middle, row
  middle), its normal the edge's outward unit normal, `direction` the heading nearest to that normal
  (the lower index on a tie), `plane` -1, `u` the segment, `edge` the edge's index in the building
  (outer ring first, then each hole's), `span` the segment as a vector, `height` the row's height.

The face lookup (`column_base` / `slot_cell`) gives the cell of every exposed face, so the paper's rule
(the forward ray's first face) inspects wall cells through the voxel faces that show them. A face of a
footprint building that does not lie on one of its integer axis-aligned edges goes to the wall it shows:
among the edges whose outward normal has a positive dot product with the face's (a staircase face of a
45 degree wall agrees with it either way), the nearest to the face's centre measured along the face's
normal (segment distance over that dot product, so a face nearly across a wall does not take it); then
the segment its centre projects into. Then every segment that some face of its edge and row overlaps
(projected extent) gets at least one face: where the projection leaves one empty (a wall at 10 degrees
has faces every 1 / cos 10 m), the face columns of its group are handed along, in order, to fill it
(a voxel column's faces stay together, so one loop at any altitude of the row sees the cell). A segment no
face overlaps (a wall covered by a touching building, a part of a very short edge that the neighbouring
edge's faces are nearer to) has no cell, since no pose could inspect it under the paper's rule; a group
with fewer faces than overlapped segments keeps the cells its faces fall in. Concave corners and holes
need no rule of their own: a hole's edges have normals into the hole, and a face at a corner goes to
the nearer of the two agreeing walls. A face with no agreeing edge (rasterisation leaves none on a
straight wall) falls back to its voxel cell.

Cells are numbered by building; within a building, voxel cells first in key order, then wall cells by
(edge, segment, row), so the index of a cell is stable for a given city.

Directions are numbered like the drone's yaw: 0 = +x (east), 1 = +y (north), 2 = -x, 3 = -y.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import shapely
from shapely.geometry.polygon import orient

from .city import EMPTY

if TYPE_CHECKING:
    from .city import Building, Footprint

DIRECTIONS = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], dtype=np.int64)
"""Unit xy vector of each direction index (also the drone's forward vector for yaw index 0..3)."""

GEOMETRY_TOL_M = 1e-6
"""Distances and overlaps below this are zero when faces are matched to edges (coordinates are cm)."""
FACE_EDGE_CHUNK = 1 << 21
"""(face, edge) pairs compared at once when faces are matched to a building's edges."""


@dataclass(frozen=True)
class FacadeCells:
    """All facade cells of a city, sorted by building, plus lookup tables from voxel faces to cells.

    Per cell (arrays of length `n`): `building`, `direction` (outward normal index; for a wall cell the
    heading nearest to its normal), `plane` (-1 for a wall cell), `u`, `row`, `centre` (float32 metres:
    mean of its face centres, or the middle of a wall cell), `normal` (float32 unit xy0 vector), `edge`
    (-1 for a voxel cell, else the footprint edge), `span` (float32 xyz: a wall cell's bottom edge as a
    vector, zero for a voxel cell) and `height` (float32 metres, a wall cell's; zero for a voxel cell).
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
    edge: np.ndarray
    span: np.ndarray
    height: np.ndarray

    @property
    def n(self) -> int:
        return len(self.building)

    @property
    def n_buildings(self) -> int:
        return len(self.first)

    @property
    def is_wall(self) -> np.ndarray:
        """bool `(n,)`: the wall cells (on a footprint's turned or off-grid edge)."""
        return self.edge >= 0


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


# ------------------------------------------------------------------------------------------ true walls


@dataclass(frozen=True)
class FootprintEdges:
    """The edges of one footprint, outer ring first (counter-clockwise), then each hole (clockwise)."""

    p0: np.ndarray
    """float64 `(m, 2)` start of each edge (metres)."""
    p1: np.ndarray
    normal: np.ndarray
    """float64 `(m, 2)` outward unit normal (away from the solid: into a hole for a hole's edge)."""
    length: np.ndarray
    on_grid: np.ndarray
    """bool `(m,)`: axis-aligned with integer ends (its faces keep their voxel cells)."""

    @classmethod
    def of(cls, fp: Footprint) -> FootprintEdges:
        poly = orient(shapely.Polygon(fp.outer, list(fp.holes)), sign=1.0)
        rings = [np.asarray(poly.exterior.coords, np.float64)] + [np.asarray(h.coords, np.float64)
                                                                    for h in poly.interiors]
        p0 = np.concatenate([r[:-1] for r in rings])
        p1 = np.concatenate([r[1:] for r in rings])
        delta = p1 - p0
        length = np.hypot(delta[:, 0], delta[:, 1])
        keep = length > GEOMETRY_TOL_M
        p0, p1, delta, length = p0[keep], p1[keep], delta[keep], length[keep]
        normal = np.stack([delta[:, 1], -delta[:, 0]], axis=1) / length[:, None]
        whole = ((np.abs(p0 - np.round(p0)) < GEOMETRY_TOL_M)
                 & (np.abs(p1 - np.round(p1)) < GEOMETRY_TOL_M)).all(axis=1)
        axis = (np.abs(delta[:, 0]) < GEOMETRY_TOL_M) | (np.abs(delta[:, 1]) < GEOMETRY_TOL_M)
        return cls(p0, p1, normal, length, whole & axis)


def _nearest_agreeing_edge(centre: np.ndarray, normal: np.ndarray, edges: FootprintEdges
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Per face (centres `(f, 2)` and integer normals `(f, 2)`): whether it lies on an on-grid edge facing
    its way, and the nearest off-grid edge whose normal agrees with its own (-1: none)."""
    m = len(edges.length)
    on_grid = np.zeros(len(centre), bool)
    nearest = np.full(len(centre), -1, np.int64)
    along = (edges.p1 - edges.p0) / edges.length[:, None]
    chunk = max(1, FACE_EDGE_CHUNK // m)
    for s in range(0, len(centre), chunk):
        c, n = centre[s:s + chunk], normal[s:s + chunk].astype(np.float64)
        rel = c[:, None, :] - edges.p0[None]  # (f, m, 2)
        t = np.clip((rel * along[None]).sum(axis=2), 0.0, edges.length[None])
        off = rel - t[..., None] * along[None]
        dist = np.hypot(off[..., 0], off[..., 1])
        dot = n @ edges.normal.T
        agree = dot > GEOMETRY_TOL_M
        on_grid[s:s + chunk] = (agree & edges.on_grid[None] & (dist < GEOMETRY_TOL_M)).any(axis=1)
        # the distance along the face's normal: a face nearly across a wall does not show it
        dist = np.where(agree & ~edges.on_grid[None], dist / np.where(agree, dot, 1.0), np.inf)
        best = np.argmin(dist, axis=1)
        nearest[s:s + chunk] = np.where(np.isfinite(dist[np.arange(len(c)), best]), best, -1)
    return on_grid, nearest


@dataclass(frozen=True)
class _WallFaces:
    """The faces that go to wall cells, with their keys, and the edges of every footprint with walls."""

    face: np.ndarray
    """Indices into the face arrays."""
    edge: np.ndarray
    """The edge in its building (`FootprintEdges` order)."""
    segment: np.ndarray
    row: np.ndarray
    edges: dict[int, FootprintEdges]
    """Per building with wall faces."""
    segments: dict[int, np.ndarray]
    """Per building with wall faces, the segments of each edge."""


def _wall_faces(i: np.ndarray, j: np.ndarray, k: np.ndarray, d: np.ndarray, b: np.ndarray,
                buildings: Sequence[Building], cell: tuple[int, int]) -> _WallFaces | None:
    """Match the faces of footprint buildings to their walls (module docstring); None when no footprint
    has an off-grid edge. The geometry is done once per face column (voxel column and direction), which
    every layer shares."""
    cell_w, cell_h = cell
    order = np.argsort(b, kind="stable")
    bounds = np.searchsorted(b[order], np.arange(len(buildings) + 1))
    column = (i.astype(np.int64) * (int(j.max()) + 1) + j) * 4 + d
    parts: list[tuple[np.ndarray, ...]] = []
    edges_of: dict[int, FootprintEdges] = {}
    segments: dict[int, np.ndarray] = {}
    for bi, building in enumerate(buildings):
        fp = building.footprint
        lo, hi = int(bounds[bi]), int(bounds[bi + 1])
        if fp is None or lo == hi:
            continue
        edges = FootprintEdges.of(fp)
        if edges.on_grid.all():
            continue
        f = order[lo:hi]
        col, at, face_col = np.unique(column[f], return_index=True, return_inverse=True)
        dvec = DIRECTIONS[d[f[at]]]
        centre = np.stack([i[f[at]] + 0.5 + 0.5 * dvec[:, 0], j[f[at]] + 0.5 + 0.5 * dvec[:, 1]], axis=1)
        on_grid, e = _nearest_agreeing_edge(centre, dvec, edges)
        wall = ~on_grid & (e >= 0)
        if not wall.any():
            continue
        edges_of[bi] = edges
        length = edges.length[e[wall]]
        along = (edges.p1[e[wall]] - edges.p0[e[wall]]) / length[:, None]
        t = np.zeros(len(col))
        half = np.zeros(len(col))
        t[wall] = np.clip(((centre[wall] - edges.p0[e[wall]]) * along).sum(axis=1), 0.0, length)
        half[wall] = 0.5 * np.abs((dvec[wall] * edges.normal[e[wall]]).sum(axis=1))  # half width along the edge
        segments[bi] = _edge_segments(edges.length, cell_w, e[wall], t[wall], half[wall])
        # per face of the wall columns
        keep = wall[face_col]
        f, c = f[keep], face_col[keep]
        fe, ft, fh = e[c], t[c], half[c]
        n_seg = segments[bi][fe]
        width = edges.length[fe] / n_seg
        seg = np.clip(np.floor(ft / width), 0, n_seg - 1).astype(np.int64)
        first = np.clip(np.floor((ft - fh + GEOMETRY_TOL_M) / width), 0, n_seg - 1).astype(np.int64)
        last = np.clip(np.ceil((ft + fh - GEOMETRY_TOL_M) / width) - 1, first, n_seg - 1).astype(np.int64)
        parts.append((f, np.full(len(f), bi, np.int64), fe, seg, first, last, n_seg, ft,
                      (k[f] // cell_h).astype(np.int64)))
    if not parts:
        return None
    f, wb, e, seg, first, last, n_seg, t, row = (np.concatenate(c) for c in zip(*parts))
    # Groups (building, edge, row), each with its run of global segment slots.
    _, group = np.unique((wb * (int(e.max()) + 1) + e) * (int(row.max()) + 1) + row, return_inverse=True)
    group = group.reshape(-1)
    g_seg = np.zeros(int(group.max()) + 1, np.int64)
    g_seg[group] = n_seg
    g_off = np.cumsum(g_seg) - g_seg
    n_slots = int(g_seg.sum())
    cover = np.zeros(n_slots + 1, np.int64)
    np.add.at(cover, g_off[group] + first, 1)
    np.add.at(cover, g_off[group] + last + 1, -1)
    touched = np.cumsum(cover)[:n_slots] > 0
    seg = _fill_segments(group, g_off, g_seg, t, column[f], k[f], seg, touched)
    return _WallFaces(face=f, edge=e, segment=seg, row=row, edges=edges_of, segments=segments)


def _edge_segments(length: np.ndarray, cell_w: float, e: np.ndarray, t: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Segments of each edge of one footprint: `segments_of`, less where the face columns that show the
    edge (`e`, centre `t` along it, half width `half`, one entry per column) overlap more segments than
    there are columns (an edge under 1 m per column, off the grid): then the most segments that they
    overlap no more of than their number, so that every overlapped segment can get a column of its own."""
    n_seg = segments_of(length, cell_w)
    columns = np.bincount(e, minlength=len(length))
    for g in np.flatnonzero(n_seg > columns).tolist():
        te, he = t[e == g], half[e == g]
        if len(te) == 0:
            continue
        n = int(n_seg[g])
        while n > len(te):
            w = length[g] / n
            lo = np.clip(np.floor((te - he + GEOMETRY_TOL_M) / w), 0, n - 1)
            hi = np.clip(np.ceil((te + he - GEOMETRY_TOL_M) / w) - 1, lo, n - 1)
            hit = np.zeros(n + 1, np.int64)
            np.add.at(hit, lo.astype(np.int64), 1)
            np.add.at(hit, hi.astype(np.int64) + 1, -1)
            if (np.cumsum(hit)[:n] > 0).sum() <= len(te):
                break
            n -= 1
        n_seg[g] = n
    return n_seg


def segments_of(length: np.ndarray, cell_w: float) -> np.ndarray:
    """int64 segments of edges of `length` m: `max(1, round(length / cell_w))`, halves rounded up."""
    return np.maximum(1, np.floor(np.asarray(length) / cell_w + 0.5)).astype(np.int64)


def _fill_segments(group: np.ndarray, g_off: np.ndarray, g_seg: np.ndarray, t: np.ndarray, column: np.ndarray,
                   k: np.ndarray, segment: np.ndarray, touched: np.ndarray) -> np.ndarray:
    """Hand faces along within each group (edge, row) so that every touched segment gets one.

    `segment` is each face's natural segment (the one its centre projects into, always a touched one).
    In a group with a touched segment left empty, the face columns (the faces of one voxel column, which
    one loop at any altitude of the row sees together), in order along the edge, take the touched
    segments in order: each takes its natural one if that is at most one past the previous column's,
    else the one after it, and never falls so far behind that the columns left could not reach the last
    segment. With fewer columns than touched segments the single faces are handed along instead; with
    fewer faces, the group keeps its natural segments."""
    slot = g_off[group] + segment
    empty = touched & (np.bincount(slot, minlength=len(touched)) == 0)
    if not empty.any():
        return segment
    slot_group = np.repeat(np.arange(len(g_seg)), g_seg)
    bad = np.unique(slot_group[empty])
    segment = segment.copy()
    order = np.lexsort((k, column, t, group))
    g_sorted = group[order]
    for g, a, z in zip(bad.tolist(), np.searchsorted(g_sorted, bad).tolist(),
                       np.searchsorted(g_sorted, bad, side="right").tolist()):
        faces = order[a:z]
        segs = np.flatnonzero(touched[g_off[g]:g_off[g] + g_seg[g]])
        new_unit = np.r_[True, column[faces[1:]] != column[faces[:-1]]]
        if new_unit.sum() < len(segs):
            new_unit[:] = True  # too few columns: hand single faces along
        unit = np.cumsum(new_unit) - 1
        m, n = len(segs), int(unit[-1]) + 1
        if n < m:
            continue
        pos = np.minimum(np.searchsorted(segs, segment[faces][new_unit]), m - 1).tolist()
        take = np.empty(n, np.int64)
        prev = -1
        for x in range(n):
            prev = max(prev, min(pos[x], prev + 1), m - n + x)
            take[x] = segs[prev]
        segment[faces] = take[unit]
    return segment


# ------------------------------------------------------------------------------------------ cells


def build_facade_cells(grid: np.ndarray, cell: tuple[int, int], buildings: Sequence[Building] | None = None
                       ) -> FacadeCells:
    """Cut the exposed faces of a building-id grid into cells of `cell = (width, height)` metres.

    `buildings` (the city's, in grid id order) gives the footprints whose off-grid edges get wall cells;
    without it every cell is a voxel cell. Keys are packed into one int64 (mixed radix, same order as the
    key tuples) when they fit, so grouping millions of faces is one 1-D sort.
    """
    cell_w, cell_h = cell
    n_buildings = int(grid.max()) + 1
    faces = exposed_faces(grid)
    # Per face (int32: every index fits): voxel i, j, k and direction d.
    i, j, k = (np.concatenate([f[:, a] for f in faces]).astype(np.int32) for a in range(3))
    d = np.repeat(np.arange(4, dtype=np.int32), [len(f) for f in faces])
    del faces
    b = grid[i, j, k].astype(np.int32)
    # A clipped footprint's faces above its cut are no cells (what is inspected ends there) but keep their
    # lookup slots (-1), so that a ray hitting them finds no cell rather than another column's.
    every_face = None
    cuts = [(n, x.footprint.cut_height) for n, x in enumerate(buildings or ())
            if x.footprint is not None and x.footprint.cut_height is not None]
    if cuts:
        top = np.full(n_buildings, np.iinfo(np.int32).max, dtype=np.int64)
        for n, cut in cuts:
            top[n] = cut
        keep = k < top[b]
        every_face = (i, j, k, d, keep)
        i, j, k, d, b = i[keep], j[keep], k[keep], d[keep], b[keep]
    across_x = DIRECTIONS[d, 0] != 0
    plane, along = np.where(across_x, i, j), np.where(across_x, j, i)
    u, row = along // cell_w, k // cell_h
    del across_x, along
    walls = _wall_faces(i, j, k, d, b, buildings, cell) if buildings is not None and n_buildings > 0 else None
    # Key columns: (building, kind, d | edge, plane | segment, u | row, row | 0); kind 1 is a wall cell.
    columns = [b, np.zeros(len(b), np.int32), d, plane, u, row]
    if walls is not None:
        columns = [c.astype(np.int64) for c in columns]
        for c, v in zip(columns[1:], (1, walls.edge, walls.segment, walls.row, 0)):
            c[walls.face] = v
    radix = [int(c.max()) + 1 if len(c) else 1 for c in columns]
    if math.prod(radix) < 2**62:
        packed = columns[0].astype(np.int64)
        for c, r in zip(columns[1:], radix[1:]):
            packed *= r
            packed += c
        _, first_face, face_cell = np.unique(packed, return_index=True, return_inverse=True)
        del packed
        keys = np.stack([c[first_face] for c in columns], axis=1).astype(np.int64)
    else:
        keys, face_cell = np.unique(np.stack(columns, axis=1).astype(np.int64), axis=0, return_inverse=True)
    del columns, plane, u, row
    face_cell = face_cell.reshape(-1).astype(np.int32)
    n = len(keys)

    # Cell centre: the mean of the centres of its faces (metres), summed in face order.
    counts = np.bincount(face_cell, minlength=n)
    centre_axes = [i + 0.5 + 0.5 * DIRECTIONS[d, 0], j + 0.5 + 0.5 * DIRECTIONS[d, 1], k + 0.5]
    centre = np.stack([np.bincount(face_cell, weights=c, minlength=n) for c in centre_axes], axis=1)
    centre = (centre / counts[:, None]).astype(np.float32)
    wall = keys[:, 1] == 1
    direction = np.where(wall, 0, keys[:, 2])
    normal = np.concatenate([DIRECTIONS[direction], np.zeros((n, 1), np.int64)], axis=1).astype(np.float32)
    edge = np.full(n, -1, np.int32)
    span = np.zeros((n, 3), np.float32)
    height = np.zeros(n, np.float32)
    plane, u, row = keys[:, 3].copy(), keys[:, 4].copy(), keys[:, 5].copy()
    if walls is not None:
        direction, plane, u, row = direction.copy(), plane.copy(), u.copy(), row.copy()
        wall_cells = np.flatnonzero(wall)
        wb, we, ws, wr = (keys[wall_cells, c] for c in (0, 2, 3, 4))
        for bi, edges in walls.edges.items():
            at = wb == bi
            c, e, s, r = wall_cells[at], we[at], ws[at], wr[at]
            fp = buildings[bi].footprint
            width = edges.length[e] / walls.segments[bi][e]
            vec = (edges.p1[e] - edges.p0[e]) / edges.length[e][:, None]
            mid = edges.p0[e] + ((s + 0.5) * width)[:, None] * vec
            top = fp.height if fp.cut_height is None else fp.cut_height
            z0, z1 = np.maximum(r * cell_h, fp.bottom), np.minimum((r + 1) * cell_h, top)
            centre[c] = np.stack([mid[:, 0], mid[:, 1], 0.5 * (z0 + z1)], axis=1).astype(np.float32)
            normal[c, :2] = edges.normal[e]
            direction[c] = np.argmax(edges.normal[e] @ DIRECTIONS.T.astype(np.float64), axis=1)
            span[c, :2] = width[:, None] * vec
            height[c] = z1 - z0
            edge[c], plane[c], u[c], row[c] = e, -1, s, r

    building = keys[:, 0].astype(np.int32)
    count = np.bincount(building, minlength=n_buildings).astype(np.int32)
    first = (np.cumsum(count) - count).astype(np.int32)

    # Face lookup: each (column, direction) with exposed faces reserves slots for k = 0 .. top.
    if every_face is not None:
        i, j, k, d, keep = every_face
        cell_of = np.full(len(keep), -1, dtype=np.int32)
        cell_of[keep] = face_cell
        face_cell = cell_of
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
        direction=direction.astype(np.int32),
        plane=plane.astype(np.int32),
        u=u.astype(np.int32),
        row=row.astype(np.int32),
        centre=centre,
        normal=normal,
        first=first,
        count=count,
        column_base=column_base,
        slot_cell=slot_cell,
        edge=edge,
        span=span,
        height=height,
    )
