"""Facade sweep of one building, for any voxel shape, built one lattice step at a time.

The sweep flies the ring of free voxels directly in front of the building's exposed faces (standoff 1:
the voxel next to the face; `BuildingSlots` takes another standoff and a mask of the voxels that may be
flown), one row of cells per loop, facing each face while passing it (sideways moves keep the yaw) and
turning at corners. Standoff 1 is the shortest ring: around a rectilinear
footprint the ring at standoff `s` is `8 (s - 1)` voxels longer than the one at standoff 1, and every
voxel of it is free because the face is exposed.

A building's slots fall into rings (`rings`): the connected parts of the flyable space around it below
its top, such as the street side and each courtyard, or stretches of facade between neighbours that touch
it. Where there are several, the sweep flies every row of one ring before the next (nearest first), so it
crosses a roof once per ring, not once per row, unless flying each row around all rings is shorter (counting
the way back to where the sweep began, near which the next building's entry was chosen).

For each row of cells (a band of `cell_h` voxel layers) the sweep picks the altitude whose slots see
the most cells still to inspect, then the one nearest to the next row, so consecutive loops are one
or two voxels apart; leftover cells of the row (faces that exist only at another layer, e.g. a
building whose height is odd) get a second, partial loop. Rows are taken bottom-up or top-down,
whichever starts nearer to where the drone arrives, so alternate buildings alternate.

Within a loop the drone steps to a neighbouring slot that still has a cell to see, preferring to keep
its direction; when none is adjacent (a corner, the end of a wall), a small breadth-first search in the
loop's plane finds the nearest one (around an outside corner that is 2 steps through the corner voxel);
failing that, the shortest 3D path (`lattice.shortest_path`). Because the sweep tracks every cell the
drone sees on the way (also from 2 or 3 voxels away, also while travelling in), it skips what is done.

At 8 headings (`EnvConfig.headings`) the same loop runs on the 8-connected lattice: slots are the poses
in the ring of voxels touching the building (Chebyshev distance 1 in their layer, `BuildingSlots`), the
walk steps to any of the 8 neighbours without corner cutting (straight on first, then the smallest
turn), and every position turns, for free, to each yaw that sees a cell still to inspect. Along a
45 degree wall the loop flies the diagonal line just outside the staircase's corners with diagonal
legs: from there the diagonal heading sees the x face of the corner ahead (its y face is covered) and
the two axis headings see the faces two voxels away, so the loop is as long as the wall, not the
staircase's 1.41 times; the notch voxels of the staircase (where the two axis headings each see a face
and the diagonal heading meets a corner) are not flown. A diagonal move needs an odd yaw and an axis
move an even one, so the builder turns 45 degrees first where they differ (no path length).
"""

from __future__ import annotations

import heapq
from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ..city import EMPTY
from ..facades import FacadeCells
from ..routes import path_length_m
from .lattice import SQRT2, ViewTable, connected_free, heading_vectors, plane_m, shortest_path

BFS_RADIUS = 8
"""Lattice steps (metres at 8 headings) the in-plane search for the next slot explores before falling back
to 3D travel."""


class RouteBuilder:
    """The route as it is built: poses, moves, turns, and the cells of the watched building seen so far.

    `headings` is the H of the yaw indices; at 8 a horizontal move is along a heading of the kept yaw's
    body frame (axis moves at even yaws, diagonal ones at odd yaws), so `step_to` first turns 45 degrees
    when the move's kind and the yaw's parity differ."""

    def __init__(self, free: np.ndarray, start_pose: tuple[int, int, int, int], headings: int = 4):
        self.free = free
        self.shape = free.shape
        self.headings = headings
        self.x, self.y, self.z, self.yaw = (int(v) for v in start_pose)
        self.poses: list[tuple[int, int, int, int]] = [(self.x, self.y, self.z, self.yaw)]
        self.watch: dict[int, int] = {}
        self.seen = np.zeros(0, dtype=bool)
        self.unseen = 0
        self.unreachable: list[int] = []
        self.sweeps: dict[int, str] = {}
        """per building flown, the name of its sweep (`plan.fly_order`)"""
        self._paths: dict[tuple[int, ...], list[tuple[int, int, int]] | None] = {}
        self._reach: np.ndarray | None = None

    # --------------------------------------------------------------------------------- recording

    def key(self, x: int, y: int, z: int, yaw: int) -> int:
        return ((x * self.shape[1] + y) * self.shape[2] + z) * self.headings + yaw

    def watch_building(self, watch: dict[int, int], n_cells: int) -> None:
        """From now on, mark the cells of this building (pose key -> local cell) seen along the route."""
        self.watch, self.seen, self.unseen = watch, np.zeros(n_cells, dtype=bool), n_cells

    def _record(self) -> None:
        self.poses.append((self.x, self.y, self.z, self.yaw))
        c = self.watch.get(self.key(self.x, self.y, self.z, self.yaw))
        if c is not None and not self.seen[c]:
            self.seen[c] = True
            self.unseen -= 1

    def step_to(self, v: tuple[int, int, int]) -> None:
        if self.headings == 8 and v[2] == self.z:
            diagonal = v[0] != self.x and v[1] != self.y
            if diagonal != bool(self.yaw % 2):  # turn towards the move's heading first
                h = heading_index(v[0] - self.x, v[1] - self.y, 8)
                diff = (h - self.yaw) % 8
                self.yaw = (self.yaw + (1 if diff <= 4 else -1)) % 8
                self._record()
        self.x, self.y, self.z = v
        self._record()

    def follow(self, path: list[tuple[int, int, int]]) -> None:
        for v in path:
            self.step_to(v)

    def face(self, yaw: int) -> None:
        """Turn in place to `yaw` the shorter way (to the left at half a turn), one yaw step a pose."""
        h = self.headings
        diff = (yaw - self.yaw) % h
        left = diff <= h // 2
        for _ in range(diff if left else h - diff):
            self.yaw = (self.yaw + (1 if left else -1)) % h
            self._record()

    def travel(self, target: tuple[int, int, int]) -> bool:
        """Fly the shortest legal path to `target`; False (staying put) when there is none. Paths are kept per
        (from, to): "best" flies several sweeps of a building from one pose, and they often start alike."""
        key = (self.x, self.y, self.z, *target)
        if key not in self._paths:
            if self._reach is None:  # the free voxels connected to the drone: a sealed void fails at once, not
                here = (self.x, self.y, self.z)  # after a search of the whole field
                self._reach = connected_free(self.free, here) if self.free[here] else self.free
            reachable = all(0 <= c < n for c, n in zip(target, self.shape)) and bool(self._reach[target])
            self._paths[key] = shortest_path(self.free, (self.x, self.y, self.z), target, self.headings) \
                if reachable else None
        path = self._paths[key]
        if path is None:
            return False
        self.follow(path)
        return True

    def look(self, views, from_yaw: int | None = None) -> None:
        """Turn in place to every yaw of `views` (`(yaw, local cell)` pairs seen from here) that sees a cell still
        unseen, the nearest turn (from `from_yaw`, default the drone's yaw) first."""
        views = list(views)
        h, ref = self.headings, self.yaw if from_yaw is None else from_yaw
        todo = sorted({w for w, c in views if not self.seen[c]}, key=lambda w: min((w - ref) % h, (ref - w) % h))
        for w in todo:
            if any(not self.seen[c] for v, c in views if v == w):
                self.face(w)

    def metres_since(self, n_poses: int) -> float:
        """Metres flown from pose `n_poses - 1` (where a sweep began) to the drone's pose."""
        return path_length_m(np.array(self.poses[n_poses - 1:], dtype=np.int64)) if len(self.poses) > n_poses else 0.0

    def array(self) -> np.ndarray:
        return np.array(self.poses, dtype=np.int64)

    # --------------------------------------------------------------------------------- branches

    def mark(self) -> Branch:
        """The builder's state now (a cheap clone: the poses so far are shared, not copied)."""
        return Branch(len(self.poses), [], (self.x, self.y, self.z, self.yaw), self.seen.copy(), self.unseen,
                      len(self.unreachable), [])

    def since(self, mark: Branch) -> Branch:
        """What was built after `mark`: the new poses and the state they end in (`replay` puts them back)."""
        return Branch(mark.n_poses, self.poses[mark.n_poses:], (self.x, self.y, self.z, self.yaw), self.seen.copy(),
                      self.unseen, mark.n_unreachable, self.unreachable[mark.n_unreachable:])

    def rewind(self, mark: Branch) -> None:
        """Back to the state of `mark`, dropping what was built since."""
        del self.poses[mark.n_poses:]
        del self.unreachable[mark.n_unreachable:]
        self.x, self.y, self.z, self.yaw = mark.pose
        self.seen, self.unseen = mark.seen.copy(), mark.unseen

    def replay(self, branch: Branch) -> None:
        """Drop what was built after `branch` started, then append it (its poses and end state)."""
        del self.poses[branch.n_poses:]
        del self.unreachable[branch.n_unreachable:]
        self.poses.extend(branch.poses)
        self.unreachable.extend(branch.unreachable)
        self.x, self.y, self.z, self.yaw = branch.pose
        self.seen, self.unseen = branch.seen.copy(), branch.unseen


@dataclass
class Branch:
    """A `RouteBuilder` state (`mark`) or a stretch of route with its end state (`since`)."""

    n_poses: int
    """poses before the branch"""
    poses: list[tuple[int, int, int, int]]
    pose: tuple[int, int, int, int]
    seen: np.ndarray
    unseen: int
    n_unreachable: int
    unreachable: list[int]

    def length_m(self, before: tuple[int, int, int, int]) -> float:
        """Metres flown from pose `before` through the branch's poses."""
        if not self.poses:
            return 0.0
        return path_length_m(np.array([before] + self.poses, dtype=np.int64))


class BuildingSlots:
    """The sweep's viewing poses (slots) of every building, grouped for the sweep, and the watch tables.

    A cell's slots are its poses at the sweep standoff (voxels from the wall; 1 in the paper), or, where
    none of those may be flown (`allowed`: inflated footprints, minimum altitude, a narrow street), at the
    nearest standoff above it, else the farthest below it that may be flown.

    At 8 headings a pose's standoff is its ring: the Chebyshev distance in its layer to the nearest
    building voxel (`plane_clearance`), whatever the yaw and the distance along the ray. So the ring of a
    45 degree staircase holds both the voxels in its notches (which see one face each way along the axes)
    and the diagonal line just outside its corners (which sees the x face ahead diagonally and the faces
    two voxels away along the axes); the notches (`pocket`: two perpendicular building neighbours) are
    dropped for every cell that has another slot, so the loop follows the diagonal line with diagonal
    moves instead of the staircase.
    """

    def __init__(self, table: ViewTable, cells: FacadeCells, allowed: np.ndarray | None = None, standoff: int = 1,
                 grid: np.ndarray | None = None):
        self.cells = cells
        self.headings = table.headings
        b_of_entry = cells.building[table.cell]
        order = np.argsort(b_of_entry, kind="stable")
        self.b_sorted = b_of_entry[order]
        self.key = table.key[order]
        self.local = (table.cell[order] - cells.first[self.b_sorted]).astype(np.int64)
        pos = table.positions()[order]
        self.pos = pos
        self.yaw = (table.key[order] % table.headings).astype(np.int64)
        self.bounds = np.searchsorted(self.b_sorted, np.arange(cells.n_buildings + 1))
        ok = np.ones(len(pos), dtype=bool) if allowed is None else allowed[pos[:, 0], pos[:, 1], pos[:, 2]]
        cell = table.cell[order]
        if self.headings == 8:
            if grid is None:
                raise ValueError("BuildingSlots at 8 headings needs the grid (the slots' ring distance)")
            self.standoff = plane_clearance(grid, pos, int(table.standoff.max()) if len(pos) else 1)
        else:
            self.standoff = table.standoff[order].astype(np.int64)
        big = np.iinfo(np.int64).max
        above = np.full(cells.n, big)
        np.minimum.at(above, cell[ok & (self.standoff >= standoff)], self.standoff[ok & (self.standoff >= standoff)])
        below = np.full(cells.n, -1)
        np.maximum.at(below, cell[ok & (self.standoff < standoff)], self.standoff[ok & (self.standoff < standoff)])
        chosen = np.where(above < big, above, below)
        self.is_slot = ok & (self.standoff == chosen[cell])
        if self.headings == 8:
            notch = pocket(grid, pos)
            self.is_slot &= ~notch | ~_has_other(cell, self.is_slot & ~notch, cells.n)
        self.ok = ok
        """per view pose: it may be flown (`allowed`)"""
        self.sweep_standoff = standoff

    def watch(self, b: int) -> dict[int, int]:
        lo, hi = self.bounds[b], self.bounds[b + 1]
        return dict(zip(self.key[lo:hi].tolist(), self.local[lo:hi].tolist()))

    def slots(self, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`(m, 3)` positions, `(m,)` yaws and `(m,)` local cells of the slots of `b` (class docstring)."""
        lo, hi = self.bounds[b], self.bounds[b + 1]
        one = self.is_slot[lo:hi]
        return self.pos[lo:hi][one], self.yaw[lo:hi][one], self.local[lo:hi][one]


def sweep_building(rb: RouteBuilder, slots: BuildingSlots, b: int, entry_xy: tuple[int, int] | None = None) -> None:
    """Fly from the drone's pose until every cell of building `b` is seen (see the module docstring).

    The caller has called `rb.watch_building` for `b`. `entry_xy`: the column to enter at (see
    `choose_entries`); None for the slot nearest to the drone. Cells that no free path reaches (a
    sealed cavity) are appended to `rb.unreachable` as global cell ids.
    """
    pos, yaw, local = slots.slots(b)
    if rb.unseen == 0 or len(pos) == 0:
        return
    ring = rings(rb.free, pos)
    if ring.max() == 0:
        _sweep_ring(rb, slots, b, pos, yaw, local, entry_xy)
        return
    before, mark = rb.poses[-1], rb.mark()
    _sweep_ring(rb, slots, b, pos, yaw, local, entry_xy)  # every ring in each row
    by_row = rb.since(mark)
    rb.rewind(mark)
    left = set(range(int(ring.max()) + 1))
    while rb.unseen:
        here = np.array([rb.x, rb.y, rb.z])
        todo = [r for r in sorted(left) if not rb.seen[local[ring == r]].all()]
        if not todo:
            break
        r = min(todo, key=lambda r: int(np.abs(pos[ring == r] - here).sum(axis=1).min()))
        at = ring == r
        _sweep_ring(rb, slots, b, pos[at], yaw[at], local[at], entry_xy if len(left) == ring.max() + 1 else None)
        left.discard(r)
    # compared with the way back to where the sweep began: `choose_entries` plans the next building from there
    if rb.unseen or _with_return(by_row, before) < _with_return(rb.since(mark), before):
        rb.replay(by_row)


def _with_return(branch: Branch, before: tuple[int, int, int, int]) -> float:
    """Metres of `branch` from pose `before`, plus the straight way from its end back to `before`."""
    back = np.abs(np.subtract(branch.pose[:3], before[:3]))
    return branch.length_m(before) + float(back.sum())


def rings(free: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """Per slot `(m, 3)`, the index of its ring: the connected part of the flyable voxels around the building
    below the slots' top layer (within their bounding box, 2 voxels wider), so a courtyard, or a stretch of
    facade between neighbours that touch it, is a ring of its own."""
    lo = np.maximum(pos.min(axis=0) - (2, 2, 0), 0)
    hi = np.minimum(pos.max(axis=0) + (3, 3, 1), free.shape)
    labels, _ = ndimage.label(free[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]])
    _, ring = np.unique(labels[tuple((pos - lo).T)], return_inverse=True)
    return ring.reshape(-1)


def _sweep_ring(rb: RouteBuilder, slots: BuildingSlots, b: int, pos: np.ndarray, yaw: np.ndarray, local: np.ndarray,
                entry_xy: tuple[int, int] | None) -> None:
    """The loops of one ring (`rings`), row by row (module docstring)."""
    cells = slots.cells
    row = cells.row[cells.first[b] + local]
    bands = np.unique(row)
    up = abs(rb.z - pos[:, 2].min()) <= abs(rb.z - pos[:, 2].max())
    band_seq = bands if up else bands[::-1]
    for n_band, band in enumerate(band_seq.tolist()):
        in_band = row == band
        while rb.unseen:
            todo = in_band & ~rb.seen[local]
            if not todo.any():
                break
            zs, z_index = np.unique(pos[todo, 2], return_inverse=True)
            coverage = np.array([len(np.unique(local[todo][z_index == i])) for i in range(len(zs))])
            # towards the next row: the first row of the sweep is flown at its far layer, the others at
            # their near layer
            toward = -zs if (up == (n_band == 0)) else zs
            z = int(zs[np.lexsort((toward, -coverage))[0]])
            at_z = todo & (pos[:, 2] == z)
            _walk_plane(rb, pos[at_z], yaw[at_z], local[at_z], cells.first[b], len(bands) - n_band,
                        entry_xy if n_band == 0 else None)
        if rb.unseen == 0:
            return


def plane_clearance(grid: np.ndarray, pos: np.ndarray, r_max: int) -> np.ndarray:
    """Per position `(m, 3)`: the smallest `r <= r_max` with a building voxel within Chebyshev distance `r`
    in its own layer, else `r_max + 1`."""
    out = np.full(len(pos), r_max + 1, dtype=np.int64)
    i, j, k = pos.T
    nx, ny = grid.shape[:2]
    for r in range(r_max, 0, -1):
        hit = np.zeros(len(pos), dtype=bool)
        for di in range(-r, r + 1):
            for dj in range(-r, r + 1):
                if max(abs(di), abs(dj)) != r:
                    continue
                a, b = i + di, j + dj
                inside = (a >= 0) & (a < nx) & (b >= 0) & (b < ny)
                hit[inside] |= grid[a[inside], b[inside], k[inside]] != EMPTY
        out[hit] = r  # scanned from the outside in: the nearest ring is written last
    return out


def pocket(grid: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """Per position: two perpendicular horizontal neighbours (inside the field) are building voxels (the
    notch of a staircase, an inside corner)."""
    i, j, k = pos.T
    nx, ny = grid.shape[:2]

    def solid(di, dj):
        a, b = i + di, j + dj
        inside = (a >= 0) & (a < nx) & (b >= 0) & (b < ny)
        out = np.zeros(len(pos), dtype=bool)
        out[inside] = grid[a[inside], b[inside], k[inside]] != EMPTY
        return out

    east, north, west, south = solid(1, 0), solid(0, 1), solid(-1, 0), solid(0, -1)
    return (east | west) & (north | south)


def _has_other(cell: np.ndarray, good: np.ndarray, n_cells: int) -> np.ndarray:
    """Per entry: its cell has some entry where `good` holds."""
    has = np.zeros(n_cells, dtype=bool)
    has[cell[good]] = True
    return has[cell]


def heading_index(dx: int, dy: int, headings: int) -> int:
    """The yaw index of the heading `(dx, dy)` (a vector of `heading_vectors(headings)`; 0 if none)."""
    for d, (ux, uy) in enumerate(heading_vectors(headings).tolist()):
        if (dx, dy) == (ux, uy):
            return d
    return 0


def _walk_plane(rb: RouteBuilder, pos: np.ndarray, yaw: np.ndarray, local: np.ndarray, first: int,
                loops_left: int = 1, entry_xy=None) -> None:
    """Visit every slot of one altitude whose cell is unseen, following the ring (module docstring).

    Arriving from elsewhere, the drone enters at the slot nearest by lattice distance, where a slot
    in the middle of a wall (two slot neighbours) counts `loops_left` steps farther than the end of a
    wall: a loop entered mid-wall must pass every corner to come back, one entered at an end passes
    one corner fewer, and the following loops start where it stops. With `entry_xy`, the slot nearest
    to that column is the entry instead. At 8 headings the neighbours are the 8 heading steps (no corner
    cutting) and distances are octile."""
    h = rb.headings
    vec = heading_vectors(h)
    z = int(pos[0, 2])
    targets: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for (x, y, _), w, c in zip(pos.tolist(), yaw.tolist(), local.tolist()):
        targets.setdefault((x, y), []).append((w, c))
    seen = rb.seen
    plane_cells = np.unique(local).tolist()

    def live(xy) -> bool:
        return any(not seen[c] for _, c in targets.get(xy, ()))

    # preferred order of the next step: straight on, then the smallest turns, left first
    turns = [0] + [s * t for t in range(1, h // 2) for s in (1, -1)] + [h // 2]
    last_dir = 0
    while rb.unseen:
        xy = (rb.x, rb.y)
        if rb.z == z and live(xy):
            todo = sorted({w for w, c in targets[xy] if not seen[c]},
                          key=lambda w: min((w - rb.yaw) % h, (rb.yaw - w) % h))
            for w in todo:
                rb.face(w)
            targets.pop(xy)
            continue
        nxt = None
        if rb.z == z:
            for t in turns:
                d = (last_dir + t) % h
                n = (xy[0] + int(vec[d, 0]), xy[1] + int(vec[d, 1]))
                if live(n) and _can_step(rb.free, xy, n, z):
                    nxt = d
                    break
        if nxt is not None:
            rb.step_to((xy[0] + int(vec[nxt, 0]), xy[1] + int(vec[nxt, 1]), z))
            last_dir = nxt
            continue
        if all(seen[c] for c in plane_cells):
            return
        path = _bfs_plane(rb.free, (rb.x, rb.y, rb.z), z, live, h) if rb.z == z else None
        if path:
            rb.follow(path)
            last_dir = _direction(path[-2] if len(path) > 1 else (xy[0], xy[1], z), path[-1], h)
            continue
        remaining = [p for p in targets if live(p)]
        if not remaining:
            return
        r = np.array(remaining)
        d1 = plane_m(np.abs(r[:, 0] - rb.x), np.abs(r[:, 1] - rb.y), h) + abs(z - rb.z)
        if rb.z != z or (rb.x, rb.y) not in targets:  # entering the plane from elsewhere
            live_set = set(remaining)
            steps = vec.tolist()
            mid = [sum((x + ux, y + uy) in live_set for ux, uy in steps) >= 2 for x, y in remaining]
            d1 = d1 + loops_left * np.array(mid, dtype=np.int64)
            if entry_xy is not None:
                d1 = d1 + (1 << 20) * (np.abs(r[:, 0] - entry_xy[0]) + np.abs(r[:, 1] - entry_xy[1]))
            entry_xy = None
        goal = tuple(int(v) for v in r[np.argmin(d1)])
        if not rb.travel((goal[0], goal[1], z)):
            for _, c in targets.pop(goal):
                if not seen[c]:
                    seen[c] = True
                    rb.unseen -= 1
                    rb.unreachable.append(first + c)


def _can_step(free: np.ndarray, a: tuple[int, int], b: tuple[int, int], z: int) -> bool:
    """A horizontal move from `a` to neighbour `b` at layer `z` moves: `b` free, and for a diagonal both
    side voxels free (no corner cutting)."""
    sx, sy = free.shape[0], free.shape[1]
    if not (0 <= b[0] < sx and 0 <= b[1] < sy) or not free[b[0], b[1], z]:
        return False
    if a[0] != b[0] and a[1] != b[1]:
        return bool(free[b[0], a[1], z] and free[a[0], b[1], z])
    return True


def _direction(a, b, headings: int = 4) -> int:
    return heading_index(b[0] - a[0], b[1] - a[1], headings)


def _bfs_plane(free: np.ndarray, start: tuple[int, int, int], z: int, goal, headings: int = 4,
               radius: int = BFS_RADIUS):
    """Shortest in-plane path (start excluded) to the nearest pixel where `goal(xy)` holds, within
    `radius` steps (at 8 headings: metres, by Dijkstra over moves of 1 and sqrt(2) m), or None."""
    if headings == 8:
        return _dijkstra_plane(free, start, z, goal, radius)
    sx, sy = free.shape[0], free.shape[1]
    parent = {(start[0], start[1]): None}
    frontier = deque([(start[0], start[1], 0)])
    while frontier:
        x, y, d = frontier.popleft()
        if d >= radius:
            continue
        for ux, uy in ((1, 0), (0, 1), (-1, 0), (0, -1)):
            n = (x + ux, y + uy)
            if n in parent or not (0 <= n[0] < sx and 0 <= n[1] < sy) or not free[n[0], n[1], z]:
                continue
            parent[n] = (x, y)
            if goal(n):
                path = []
                while n != (start[0], start[1]):
                    path.append((n[0], n[1], z))
                    n = parent[n]
                return path[::-1]
            frontier.append((n[0], n[1], d + 1))
    return None


def _dijkstra_plane(free: np.ndarray, start: tuple[int, int, int], z: int, goal, radius: float):
    s = (start[0], start[1])
    dist = {s: 0.0}
    parent: dict = {s: None}
    heap = [(0.0, s)]
    steps = [(ux, uy, SQRT2 if ux and uy else 1.0) for ux, uy in heading_vectors(8).tolist()]
    while heap:
        d, p = heapq.heappop(heap)
        if d > dist[p] + 1e-12:
            continue
        if p != s and goal(p):
            path = []
            while p != s:
                path.append((p[0], p[1], z))
                p = parent[p]
            return path[::-1]
        for ux, uy, w in steps:
            n = (p[0] + ux, p[1] + uy)
            nd = d + w
            if nd > radius + 1e-9 or nd >= dist.get(n, np.inf) - 1e-12 or not _can_step(free, p, n, z):
                continue
            dist[n], parent[n] = nd, p
            heapq.heappush(heap, (nd, n))
    return None


def choose_entries(slots: BuildingSlots, ids: list[int], start: tuple[int, int]) -> list[tuple[int, int] | None]:
    """Per building of `ids`, the column where its sweep should start, by dynamic programming over the
    sequence (Viterbi): candidates are the building's standoff-1 columns; a sweep ends next to where it
    started, so consecutive buildings cost the Manhattan distance between their entry columns (octile at
    8 headings), plus one step per loop for an entry in the middle of a wall (see `_walk_plane`)."""
    h = slots.headings
    out: list[tuple[int, int] | None] = []
    prev = np.array([start], dtype=np.int64)
    cost = np.zeros(1, dtype=np.int64 if h == 4 else np.float64)
    back: list[np.ndarray] = []
    cands: list[np.ndarray] = []
    for b in ids:
        pos, _, local = slots.slots(b)
        if len(pos) == 0:
            cands.append(np.zeros((0, 2), np.int64))
            back.append(np.zeros(0, np.int64))
            continue
        xy = np.unique(pos[:, :2], axis=0)
        n_loops = len(np.unique(slots.cells.row[slots.cells.first[b] + local]))
        key = xy[:, 0] * (1 << 20) + xy[:, 1]
        mid = np.zeros(len(xy), np.int64)
        for ux, uy in heading_vectors(h).tolist():
            mid += np.isin(key + ux * (1 << 20) + uy, key)
        gap = np.abs(prev[:, None, :] - xy[None, :, :])
        step = plane_m(gap[..., 0], gap[..., 1], h) + cost[:, None]
        arg = np.argmin(step, axis=0)
        cost = step[arg, np.arange(len(xy))] + n_loops * (mid >= 2)
        back.append(arg)
        cands.append(xy)
        prev = xy
    # walk back from the cheapest last entry
    choice = int(np.argmin(cost)) if len(cost) else 0
    for xy, arg in zip(reversed(cands), reversed(back)):
        if len(xy) == 0:
            out.append(None)
            continue
        out.append((int(xy[choice, 0]), int(xy[choice, 1])))
        choice = int(arg[choice])
    return out[::-1]
