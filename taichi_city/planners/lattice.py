"""The env's lattice in numpy: which pose inspects which cell, the inspection rule replayed, shortest travel.

Poses are voxel indices `(i, j, k)` and a yaw index `0..3` (0 faces +x, 1 faces +y, like `DIRECTIONS`).
A move is one voxel along one axis; a turn is 90 degrees in place and costs no path length.

The view rule (env `cell_in_view`): from voxel `p` facing yaw `y`, the forward ray meets the first
building voxel `v = p + n * DIRECTIONS[y]` at distance `n - 0.5` m from the drone's voxel centre; the
face hit is `v`'s face with normal `(y + 2) % 4`, and it counts when `n - 0.5 <= inspect_distance`.
So every exposed face `(v, d)` is seen from the poses `(v + n * d, (d + 2) % 4)` for
`n = 1 .. floor(inspect_distance + 0.5)`, as long as `v + 1 * d .. v + n * d` are free and in the field.
Each pose sees at most one face, hence at most one cell.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..city import EMPTY
from ..facades import DIRECTIONS, FacadeCells, exposed_faces

MOVES_3D = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.int64)
"""The six lattice moves; the first four in `DIRECTIONS` order."""


def max_standoff(inspect_distance: float) -> int:
    """Largest number of voxels between drone and face that still inspects: `n - 0.5 <= distance`."""
    return int(np.floor(np.float32(inspect_distance) + np.float32(0.5)))


@dataclass(frozen=True)
class ViewTable:
    """Every pose that inspects a cell, sorted by `key = linear voxel index * 4 + yaw`.

    `cell[e]` is the cell seen from pose `key[e]`, `standoff[e]` the number of voxels from the drone to
    the face (1 = adjacent). `shape` is the grid shape the linear index refers to.
    """

    key: np.ndarray
    cell: np.ndarray
    standoff: np.ndarray
    shape: tuple[int, int, int]

    def pose_keys(self, poses: np.ndarray) -> np.ndarray:
        poses = np.asarray(poses, dtype=np.int64)
        _, ny, nz = self.shape
        return ((poses[:, 0] * ny + poses[:, 1]) * nz + poses[:, 2]) * 4 + poses[:, 3] % 4

    def cells_seen(self, poses: np.ndarray) -> np.ndarray:
        """Per pose `(T, 4)`, the cell its forward ray inspects, or -1."""
        keys = self.pose_keys(poses)
        at = np.searchsorted(self.key, keys)
        at_c = np.minimum(at, len(self.key) - 1)
        hit = (at < len(self.key)) & (self.key[at_c] == keys)
        return np.where(hit, self.cell[at_c], -1)

    def positions(self) -> np.ndarray:
        """`(m, 3)` voxel of every entry, in table order."""
        _, ny, nz = self.shape
        lin = self.key // 4
        return np.stack([lin // (ny * nz), (lin // nz) % ny, lin % nz], axis=1)

    @property
    def yaw(self) -> np.ndarray:
        return self.key % 4


def build_view_table(grid: np.ndarray, cells: FacadeCells, inspect_distance: float) -> ViewTable:
    """All inspecting poses of a building-id grid (vectorised over faces; see the module docstring)."""
    free = grid == EMPTY
    shape = grid.shape
    n_max = max_standoff(inspect_distance)
    keys, found, offs = [], [], []
    for d, vox in enumerate(exposed_faces(grid)):
        i, j, k = vox.T
        face_cell = cells.slot_cell[cells.column_base[i, j, d] + k]
        dx, dy = DIRECTIONS[d]
        ok = np.ones(len(vox), dtype=bool)
        for n in range(1, n_max + 1):
            pi, pj = i + n * dx, j + n * dy
            inside = (pi >= 0) & (pi < shape[0]) & (pj >= 0) & (pj < shape[1])
            ok &= inside
            ok[ok] &= free[pi[ok], pj[ok], k[ok]]
            if not ok.any():
                break
            lin = (pi[ok] * shape[1] + pj[ok]) * shape[2] + k[ok]
            keys.append(lin * 4 + (d + 2) % 4)
            found.append(face_cell[ok])
            offs.append(np.full(int(ok.sum()), n, dtype=np.int8))
    key = np.concatenate(keys) if keys else np.zeros(0, np.int64)
    cell = np.concatenate(found).astype(np.int32) if found else np.zeros(0, np.int32)
    standoff = np.concatenate(offs) if offs else np.zeros(0, np.int8)
    order = np.argsort(key, kind="stable")
    return ViewTable(key[order], cell[order], standoff[order], shape)


def reachable_free(grid: np.ndarray, start: tuple[int, int, int]) -> np.ndarray:
    """Bool grid of the free voxels connected to `start` by lattice moves (6-connectivity)."""
    from scipy import ndimage

    free = grid == EMPTY
    labels, _ = ndimage.label(free)
    lab = labels[tuple(start)]
    return labels == lab if lab > 0 else np.zeros_like(free)


def simulate_inspection(table: ViewTable, cells: FacadeCells, poses: np.ndarray,
                        order: list[int] | None = None) -> np.ndarray:
    """The env's inspection with the one-building restriction (paper 3.4) replayed on `poses` in numpy.

    The first pose is the start (nothing is inspected there; the env inspects after each action). The
    current building is `order[0]`, then the next not-yet-complete building of `order` once it is done;
    without an order, the building of the uninspected cell nearest to the drone (the env's rule).
    Returns per cell the route row at which it was inspected, -1 if never (like `routes.Replay`).
    """
    poses = np.asarray(poses, dtype=np.int64)
    seen = table.cells_seen(poses)
    seen[0] = -1
    events = np.flatnonzero(seen >= 0)
    inspected_step = np.full(cells.n, -1, dtype=np.int64)
    remaining = cells.count.astype(np.int64).copy()
    total = int(cells.n)
    if total == 0:
        return inspected_step
    pos_in_order = 0
    if order is not None:
        order = [int(b) for b in order]
        current = order[0]
    else:
        start = poses[0, :3].astype(np.float32) + np.float32(0.5)
        current = int(cells.building[_nearest_cell(cells, inspected_step, start, None)])
    for t in events.tolist():
        c = int(seen[t])
        b = int(cells.building[c])
        if inspected_step[c] >= 0 or b != current:
            continue
        inspected_step[c] = t
        remaining[b] -= 1
        total -= 1
        if total == 0:
            break
        if remaining[b] == 0:
            if order is not None:
                pos_in_order += 1
                while remaining[order[pos_in_order]] == 0:
                    pos_in_order += 1
                current = order[pos_in_order]
            else:
                p = poses[t, :3].astype(np.float32) + np.float32(0.5)
                current = int(cells.building[_nearest_cell(cells, inspected_step, p, None)])
    return inspected_step


def _nearest_cell(cells: FacadeCells, inspected_step: np.ndarray, p: np.ndarray, building: int | None) -> int:
    idx = np.flatnonzero(inspected_step < 0)
    q = cells.centre[idx] - p
    d2 = q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2]
    return int(idx[np.argmin(d2)])


# ------------------------------------------------------------------------------------------ travel


def shortest_path(free: np.ndarray, a: tuple[int, int, int], b: tuple[int, int, int]) -> list[tuple[int, int, int]] | None:
    """A shortest lattice path of free voxels from `a` to `b` (both excluded / included: the list starts
    with the first voxel after `a` and ends with `b`), or None when `b` cannot be reached.

    First tries the Manhattan-length (monotone) paths: climb or descend at `a` then a monotone path in
    the plane at `b`'s altitude, or the plane at `a`'s altitude then the vertical at `b`. When both are
    blocked (a building in the way), a breadth-first wavefront over the free voxels of a box around `a`
    and `b`, grown until it reaches `b`. A path found in a box with margin `m` is a shortest one over
    the whole grid when its length is at most `|a - b|_1 + 2 (m + 1)` (any path leaving the box is at
    least that long); otherwise the box is grown once to the margin that makes it so and searched again.
    So the result is always an exact shortest path, over or around buildings, whichever is cheaper.
    """
    a, b = tuple(int(v) for v in a), tuple(int(v) for v in b)
    if a == b:
        return []
    for first_vertical in (True, False):
        path = _monotone_path(free, a, b, first_vertical)
        if path is not None:
            return path
    return _wavefront_path(free, a, b)


def _vertical(free: np.ndarray, x: int, y: int, z0: int, z1: int) -> list[tuple[int, int, int]] | None:
    step = 1 if z1 >= z0 else -1
    zs = list(range(z0 + step, z1 + step, step)) if z1 != z0 else []
    if zs and not free[x, y, min(zs):max(zs) + 1].all():
        return None
    return [(x, y, z) for z in zs]


def _monotone_path(free, a, b, first_vertical: bool):
    (x0, y0, z0), (x1, y1, z1) = a, b
    z_plane = z1 if first_vertical else z0
    if first_vertical:
        head = _vertical(free, x0, y0, z0, z1)
        if head is None:
            return None
    plane = _monotone_plane(free[:, :, z_plane], (x0, y0), (x1, y1))
    if plane is None:
        return None
    path = (head if first_vertical else []) + [(x, y, z_plane) for x, y in plane]
    if not first_vertical:
        tail = _vertical(free, x1, y1, z0, z1)
        if tail is None:
            return None
        path += tail
    return path


def _monotone_plane(free2: np.ndarray, a: tuple[int, int], b: tuple[int, int]) -> list[tuple[int, int]] | None:
    """A monotone 4-connected path of free pixels from `a` to `b` (a excluded), or None.

    Dynamic programme over the bounding rectangle, flipped so the path runs towards +x and +y:
    `reach[i, j] = free[i, j] and (reach[i - 1, j] or reach[i, j - 1])`, one numpy row at a time.
    """
    (x0, y0), (x1, y1) = a, b
    sx, sy = (1 if x1 >= x0 else -1), (1 if y1 >= y0 else -1)
    xs = np.arange(x0, x1 + sx, sx)
    ys = np.arange(y0, y1 + sy, sy)
    f = free2[np.ix_(xs, ys)]
    if not f[-1, -1]:
        return None
    nx, ny = f.shape
    reach = np.zeros_like(f)
    col = np.arange(ny)
    prev = np.zeros(ny, dtype=bool)
    prev_seed = np.zeros(ny, dtype=bool)
    prev_seed[0] = True  # the start pixel seeds row 0
    for i in range(nx):
        seed = f[i] & (prev if i else prev_seed)
        if not seed.any():
            return None
        last_seed = np.maximum.accumulate(np.where(seed, col, -1))
        last_block = np.maximum.accumulate(np.where(~f[i], col, -1))
        reach[i] = f[i] & (last_seed > last_block)
        prev = reach[i]
    if not reach[-1, -1]:
        return None
    i, j = nx - 1, ny - 1
    out = []
    while (i, j) != (0, 0):
        out.append((int(xs[i]), int(ys[j])))
        if j > 0 and reach[i, j - 1]:
            j -= 1
        else:
            i -= 1
    out.reverse()
    return out


WAVEFRONT_MARGIN = 8
"""Voxels around the bounding box of a blocked trip that the first wavefront search may use."""


def _wavefront_path(free: np.ndarray, a, b):
    shape = np.array(free.shape)
    lo0, hi0 = np.minimum(a, b), np.maximum(a, b)
    margin = WAVEFRONT_MARGIN
    manhattan = int((hi0 - lo0).sum())
    while True:
        lo = np.maximum(lo0 - margin, 0)
        hi = np.minimum(hi0 + margin + 1, shape)
        whole = (lo == 0).all() and (hi == shape).all()
        sub = free[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        la, lb = tuple(np.array(a) - lo), tuple(np.array(b) - lo)
        dist = _wavefront(sub, la, lb)
        if dist is not None:
            length = int(dist[lb])
            if whole or length <= manhattan + 2 * (margin + 1):
                return [tuple(int(c) for c in np.array(v) + lo) for v in _backtrack(dist, la, lb)]
            margin = -(-(length - manhattan) // 2) - 1  # paths leaving the new box are >= length
            continue
        if whole:
            return None
        margin *= 2


def _wavefront(sub: np.ndarray, a, b) -> np.ndarray | None:
    dist = np.full(sub.shape, -1, dtype=np.int32)
    dist[a] = 0
    front = np.zeros(sub.shape, dtype=bool)
    front[a] = True
    d = 0
    while front.any():
        d += 1
        grown = np.zeros_like(front)
        grown[1:] |= front[:-1]
        grown[:-1] |= front[1:]
        grown[:, 1:] |= front[:, :-1]
        grown[:, :-1] |= front[:, 1:]
        grown[:, :, 1:] |= front[:, :, :-1]
        grown[:, :, :-1] |= front[:, :, 1:]
        front = grown & sub & (dist < 0)
        dist[front] = d
        if dist[b] >= 0:
            return dist
    return None


def _backtrack(dist: np.ndarray, a, b) -> list[tuple[int, int, int]]:
    out = [b]
    v = np.array(b)
    while dist[tuple(v)] > 1:
        d = dist[tuple(v)]
        for m in MOVES_3D:
            w = v + m
            if (w >= 0).all() and (w < dist.shape).all() and dist[tuple(w)] == d - 1:
                v = w
                break
        out.append(tuple(int(c) for c in v))
    out.reverse()
    return out
