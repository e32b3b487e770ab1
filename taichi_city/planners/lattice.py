"""The env's lattice in numpy: which pose inspects which cell, the inspection rule replayed, shortest travel.

Poses are voxel indices `(i, j, k)` and a yaw index `0..H-1`, H = `EnvConfig.headings` (4 or 8); yaw `y`
faces `heading_vectors(H)[y]` (H = 4: the `DIRECTIONS`; H = 8: every 45 degrees, diagonal at odd yaws).
A move is one voxel step along a heading vector or up/down: 1 m along an axis, sqrt(2) m along a
diagonal, which moves only when the target and both side voxels are free (no corner cutting); a turn
is one yaw step in place and costs no path length.

The view rule (env `cell_in_view`): from voxel `p` facing yaw `y`, the forward ray from the voxel's centre
meets the first building voxel `v`; it counts when the float32 entry time `t <= inspect_distance`.
- Axis yaw: `v = p + n * DIRECTIONS[d']` at `t = n - 0.5`, and the face hit is `v`'s face that faces
  the drone. So every exposed face `(v, d)` is seen from the poses `(v + n * d, yaw of -d)` for
  `n = 1 .. floor(inspect_distance + 0.5)`, as long as `v + 1 * d .. v + n * d` are free and in the field.
- Diagonal yaw `(sx, sy)` (H = 8): the ray passes exactly through voxel corners (equal float32 plane
  times on x and y, the tie rule of `rays`), so it visits only `p + n * (sx, sy)` and enters
  `v = p + n * (sx, sy)` through both its x and y entry planes at `t = (n - 0.5) * (1 / cos 45)`; the face
  hit is `v`'s x face (normal `-sx`) when `v - (sx, 0)` is free, else its y face (normal `-sy`) when
  `v - (0, sy)` is free, else none (the ray slips into a corner between two covered faces).
Each pose sees at most one face, hence at most one cell.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..city import EMPTY
from ..config import heading_vectors
from ..facades import DIRECTIONS, FacadeCells, exposed_faces
from ..routes import path_length_m

SQRT2 = float(np.sqrt(2.0))
"""Metres of one diagonal move."""

MOVES_3D = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.int64)
"""The six lattice moves; the first four in `DIRECTIONS` order."""


def max_standoff(inspect_distance: float) -> int:
    """Largest number of voxels between drone and face that still inspects: `n - 0.5 <= distance`."""
    return int(np.floor(np.float32(inspect_distance) + np.float32(0.5)))


def max_diagonal_standoff(inspect_distance: float) -> int:
    """Largest `n` whose diagonal entry time `(n - 0.5) * (1 / cos 45)` (float32, as the march) is within
    `inspect_distance`."""
    inv = np.float32(1.0) / np.float32(1.0 / np.sqrt(2.0))
    limit = np.float32(inspect_distance)
    n = 0
    while (np.float32(n + 1) - np.float32(0.5)) * inv <= limit:
        n += 1
    return n


def route_length_m(poses: np.ndarray) -> float:
    """Metres flown along poses `(T, 3+)`: `routes.path_length_m` (1 per axis move, sqrt(2) per diagonal)."""
    return path_length_m(poses)


def first_bad_step(free: np.ndarray, poses: np.ndarray, headings: int = 4) -> int | None:
    """The first row `t` of `poses` that is not one legal step from row `t - 1` (a move along a heading
    of the kept yaw onto a free voxel, with no corner cutting, or up/down, or one yaw step, or nothing),
    or None when every step is legal."""
    poses = np.asarray(poses, dtype=np.int64)
    vec = heading_vectors(headings)
    for t in range(1, len(poses)):
        (x, y, z, w), (px, py, pz, pw) = poses[t], poses[t - 1]
        d = (x - px, y - py, z - pz)
        turn = (w - pw) % headings
        if d == (0, 0, 0):
            if turn not in (0, 1, headings - 1):
                return t
            continue
        inside = 0 <= x < free.shape[0] and 0 <= y < free.shape[1] and 0 <= z < free.shape[2]
        if turn or not inside or not free[x, y, z]:
            return t
        if d[2]:
            if d[0] or d[1] or abs(d[2]) != 1:
                return t
            continue
        body = {tuple(s * vec[(pw + r) % headings]) for r in (0, headings // 4) for s in (1, -1)}
        if (d[0], d[1]) not in body or (d[0] and d[1] and not (free[px + d[0], py, pz] and free[px, py + d[1], pz])):
            return t
    return None


@dataclass(frozen=True)
class ViewTable:
    """Every pose that inspects a cell, sorted by `key = linear voxel index * H + yaw`.

    `cell[e]` is the cell seen from pose `key[e]`, `standoff[e]` the number of steps along the heading
    from the drone to the voxel hit (1 = adjacent). `shape` is the grid shape the linear index refers
    to, `headings` the H of the yaw indices.
    """

    key: np.ndarray
    cell: np.ndarray
    standoff: np.ndarray
    shape: tuple[int, int, int]
    headings: int = 4

    def pose_keys(self, poses: np.ndarray) -> np.ndarray:
        poses = np.asarray(poses, dtype=np.int64)
        _, ny, nz = self.shape
        h = self.headings
        return ((poses[:, 0] * ny + poses[:, 1]) * nz + poses[:, 2]) * h + poses[:, 3] % h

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
        lin = self.key // self.headings
        return np.stack([lin // (ny * nz), (lin // nz) % ny, lin % nz], axis=1)

    @property
    def linear(self) -> np.ndarray:
        """Linear voxel index of every entry."""
        return self.key // self.headings

    @property
    def yaw(self) -> np.ndarray:
        return self.key % self.headings


def build_view_table(grid: np.ndarray, cells: FacadeCells, inspect_distance: float, headings: int = 4) -> ViewTable:
    """All inspecting poses of a building-id grid at `headings` yaws (vectorised over faces; see the
    module docstring)."""
    if headings not in (4, 8):
        raise ValueError(f"headings must be one of (4, 8), got {headings!r}")
    free = grid == EMPTY
    shape = grid.shape
    n_max = max_standoff(inspect_distance)
    keys, found, offs = [], [], []
    faces = exposed_faces(grid)
    per_axis = headings // 4  # yaw index of DIRECTIONS[d] is d * per_axis
    for d, vox in enumerate(faces):
        i, j, k = vox.T
        face_cell = cells.slot_cell[cells.column_base[i, j, d] + k]
        dx, dy = DIRECTIONS[d]
        for n, ok, lin in _free_runs(i, j, k, dx, dy, n_max, free, face_cell >= 0):  # -1: above a cut
            keys.append(lin * headings + ((d + 2) % 4) * per_axis)
            found.append(face_cell[ok])
            offs.append(np.full(int(ok.sum()), n, dtype=np.int8))
    if headings == 8:
        _diagonal_views(grid, free, cells, faces, inspect_distance, keys, found, offs)
    key = np.concatenate(keys) if keys else np.zeros(0, np.int64)
    cell = np.concatenate(found).astype(np.int32) if found else np.zeros(0, np.int32)
    standoff = np.concatenate(offs) if offs else np.zeros(0, np.int8)
    order = np.argsort(key, kind="stable")
    return ViewTable(key[order], cell[order], standoff[order], shape, headings)


def _free_runs(i, j, k, dx: int, dy: int, n_max: int, free: np.ndarray, ok: np.ndarray):
    """For n = 1 .. n_max: (n, mask, linear voxel index) of the faces at voxels `(i, j, k)` (where `ok`) whose
    first n voxels along `(dx, dy)` are all free and in the field: the poses `n` steps out that face them."""
    shape = free.shape
    for n in range(1, n_max + 1):
        pi, pj = i + n * dx, j + n * dy
        ok &= (pi >= 0) & (pi < shape[0]) & (pj >= 0) & (pj < shape[1])
        ok[ok] &= free[pi[ok], pj[ok], k[ok]]
        if not ok.any():
            return
        yield n, ok, (pi[ok] * shape[1] + pj[ok]) * shape[2] + k[ok]


def _diagonal_views(grid, free, cells: FacadeCells, faces: list[np.ndarray], inspect_distance: float,
                    keys: list, found: list, offs: list) -> None:
    """The entries of the four diagonal yaws (module docstring): a voxel whose x face towards the ray is
    exposed is hit on it; one whose x face is covered and y face exposed, on the y face."""
    shape = grid.shape
    n_max = max_diagonal_standoff(inspect_distance)
    vec = heading_vectors(8)
    lin_of = lambda v: (v[:, 0] * shape[1] + v[:, 1]) * shape[2] + v[:, 2]  # noqa: E731
    for yaw in (1, 3, 5, 7):
        sx, sy = (int(c) for c in vec[yaw])
        dx_face = 2 if sx > 0 else 0  # the face's outward normal points back along -sx
        dy_face = 3 if sy > 0 else 1
        xs = faces[dx_face]
        ys = faces[dy_face]
        ys = ys[~np.isin(lin_of(ys), lin_of(xs))]  # x face first (x, y order)
        vox = np.concatenate([xs, ys])
        d = np.repeat([dx_face, dy_face], [len(xs), len(ys)])
        if not len(vox):
            continue
        i, j, k = vox.T
        face_cell = cells.slot_cell[cells.column_base[i, j, d] + k]
        for n, ok, lin in _free_runs(i, j, k, -sx, -sy, n_max, free, face_cell >= 0):
            keys.append(lin * 8 + yaw)
            found.append(face_cell[ok])
            offs.append(np.full(int(ok.sum()), n, dtype=np.int8))


def reachable_free(grid: np.ndarray, start: tuple[int, int, int], allowed: np.ndarray | None = None) -> np.ndarray:
    """Bool grid of the free voxels connected to `start` by lattice moves (6-connectivity); with `allowed`
    (a planner's flyable voxels: safety radius, minimum altitude) only through those."""
    return connected_free(grid == EMPTY if allowed is None else allowed & (grid == EMPTY), start)


def connected_free(free: np.ndarray, start: tuple[int, int, int]) -> np.ndarray:
    """Bool grid of the voxels of `free` connected to `start` (6-connectivity; none when `start` is not free)."""
    from scipy import ndimage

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


def shortest_path(free: np.ndarray, a: tuple[int, int, int], b: tuple[int, int, int],
                  headings: int = 4) -> list[tuple[int, int, int]] | None:
    """A shortest lattice path of free voxels from `a` to `b` (both excluded / included: the list starts
    with the first voxel after `a` and ends with `b`), or None when `b` cannot be reached.

    At `headings` 8 the lattice is 8-connected in the plane (diagonal moves of sqrt(2) m without corner
    cutting, `shortest_path_8`); at 4 it is the 6-connected one below.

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
    if headings == 8:
        return shortest_path_8(free, a, b)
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


def _windowed_path(free: np.ndarray, a, b, lower: float, search):
    """The shortest path from `a` to `b` (a excluded) searched in a window around them that grows until no path
    leaving it can be shorter: one that leaves it `m + 1` voxels out along an axis is at least `lower + 2 (m + 1)`
    long (`lower` bounds the a-b distance along every axis). `search(sub, la, lb)` gives (length, path in `sub`)
    or None. None when no path exists."""
    shape = np.array(free.shape)
    lo0, hi0 = np.minimum(a, b), np.maximum(a, b)
    margin = WAVEFRONT_MARGIN
    while True:
        lo = np.maximum(lo0 - margin, 0)
        hi = np.minimum(hi0 + margin + 1, shape)
        whole = (lo == 0).all() and (hi == shape).all()
        sub = free[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        found = search(sub, tuple(np.array(a) - lo), tuple(np.array(b) - lo))
        if found is not None:
            length, path = found
            if whole or length <= lower + 2 * (margin + 1) + 1e-9:
                return [tuple(int(c) for c in np.array(v) + lo) for v in path]
            margin = int(np.ceil((length - lower) / 2)) - 1  # paths leaving the new box are >= length
            continue
        if whole:
            return None
        margin *= 2


def _wavefront_path(free: np.ndarray, a, b):
    def search(sub, la, lb):
        dist = _wavefront(sub, la, lb)
        return None if dist is None else (int(dist[lb]), _backtrack(dist, la, lb))

    return _windowed_path(free, a, b, int(np.abs(np.subtract(a, b)).sum()), search)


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


# ------------------------------------------------------------------------------------------ 8-connected travel


def plane_m(dx, dy, headings: int):
    """Metres of the shortest lattice path over plane offsets `dx`, `dy >= 0` (scalars or arrays) without
    obstacles: octile at 8 headings (diagonals, then straight), Manhattan at 4."""
    if headings == 8:
        return SQRT2 * np.minimum(dx, dy) + np.abs(dx - dy)
    return dx + dy


def octile_m(a, b) -> float:
    """Length of the shortest 8-connected path from `a` to `b` in free space: diagonals, then straight, then
    up or down (a lower bound on the travel with buildings)."""
    dx, dy, dz = (abs(int(p) - int(q)) for p, q in zip(a, b))
    return SQRT2 * min(dx, dy) + abs(dx - dy) + dz


def shortest_path_8(free: np.ndarray, a: tuple[int, int, int], b: tuple[int, int, int]
                    ) -> list[tuple[int, int, int]] | None:
    """`shortest_path` on the 8-connected lattice (moves of 1 m and sqrt(2) m, no corner cutting).

    First the paths of octile length (`octile_m`, a lower bound): climb or descend at `a` then an
    octile-monotone path in the plane at `b`'s altitude, or the plane at `a`'s altitude then the vertical
    at `b`. An octile-monotone path uses only the diagonal and the dominant axis step towards `b`; a
    dynamic programme over the bounding rectangle finds one when it exists. Otherwise Dijkstra over the
    free voxels of a box around `a` and `b`: a path that leaves a box with margin `m` has at least
    `min_axis |a - b| + 2 (m + 1)` moves of at least 1 m each, so a result no longer than that is exact;
    else the box grows to a margin that makes it so and is searched again."""
    for first_vertical in (True, False):
        (x0, y0, z0), (x1, y1, z1) = a, b
        z_plane = z1 if first_vertical else z0
        head = _vertical(free, x0, y0, z0, z1) if first_vertical else []
        if head is None:
            continue
        plane = _octile_plane(free[:, :, z_plane], (x0, y0), (x1, y1))
        if plane is None:
            continue
        tail = [] if first_vertical else _vertical(free, x1, y1, z0, z1)
        if tail is None:
            continue
        return head + [(x, y, z_plane) for x, y in plane] + tail
    return _dijkstra_path(free, a, b)


def _octile_plane(free2: np.ndarray, a: tuple[int, int], b: tuple[int, int]) -> list[tuple[int, int]] | None:
    """An octile-length path of free pixels from `a` to `b` (a excluded) using diagonal steps without corner
    cutting and dominant-axis steps, or None. `reach[u, w]`: pixel `u` steps along the dominant axis and
    `w` along the other is reached; row `u` from row `u - 1` in one numpy step."""
    (x0, y0), (x1, y1) = a, b
    sx, sy = (1 if x1 >= x0 else -1), (1 if y1 >= y0 else -1)
    xs = np.arange(x0, x1 + sx, sx)
    ys = np.arange(y0, y1 + sy, sy)
    f = free2[np.ix_(xs, ys)]
    swap = len(ys) > len(xs)
    if swap:
        f = f.T
    if not f[-1, -1]:
        return None
    nu, nw = f.shape
    reach = np.zeros_like(f)
    reach[0, 0] = True
    for u in range(1, nu):
        diag = np.zeros(nw, dtype=bool)
        diag[1:] = reach[u - 1, :-1] & f[u - 1, 1:] & f[u, :-1]
        reach[u] = f[u] & (reach[u - 1] | diag)
    if not reach[-1, -1]:
        return None
    u, w = nu - 1, nw - 1
    out = []
    while (u, w) != (0, 0):
        out.append((u, w))
        if reach[u - 1, w]:
            u -= 1
        else:
            u, w = u - 1, w - 1
    out.reverse()
    if swap:
        out = [(q, p) for p, q in out]
    return [(int(xs[i]), int(ys[j])) for i, j in out]


def _dijkstra_path(free: np.ndarray, a, b):
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    def search(sub, la, lb):
        idx = np.arange(sub.size).reshape(sub.shape)
        rows, cols, weights = [], [], []
        for (dx, dy, dz), w in (((1, 0, 0), 1.0), ((0, 1, 0), 1.0), ((0, 0, 1), 1.0),
                                ((1, 1, 0), SQRT2), ((1, -1, 0), SQRT2)):
            src = [slice(max(0, -c), s - max(0, c)) for c, s in zip((dx, dy, dz), sub.shape)]
            dst = [slice(max(0, c), s - max(0, -c)) for c, s in zip((dx, dy, dz), sub.shape)]
            ok = sub[tuple(src)] & sub[tuple(dst)]
            if dx and dy:  # both side voxels free
                side_x = [dst[0], src[1], src[2]]
                side_y = [src[0], dst[1], src[2]]
                ok &= sub[tuple(side_x)] & sub[tuple(side_y)]
            rows.append(idx[tuple(src)][ok])
            cols.append(idx[tuple(dst)][ok])
            weights.append(np.full(int(ok.sum()), w))
        graph = coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))),
                           shape=(sub.size, sub.size)).tocsr()
        ia, ib = int(idx[la]), int(idx[lb])
        dist, pred = dijkstra(graph, directed=False, indices=ia, return_predecessors=True)
        if not np.isfinite(dist[ib]):
            return None
        out, v = [], ib
        while v != ia:
            out.append(tuple(int(c) for c in np.unravel_index(v, sub.shape)))
            v = int(pred[v])
        return float(dist[ib]), out[::-1]

    return _windowed_path(free, a, b, int(np.abs(np.subtract(a, b)).min()), search)
