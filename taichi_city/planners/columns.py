"""Column sweep of one building: climb or descend beside the wall, then move along it, instead of loops.

A column is the stack of slots (`BuildingSlots`) at one voxel column `(x, y)`; flying it through one layer
of each row band sees every cell that column sees, turning at each layer to the yaws that see a cell still
to inspect. Where one column sees several cells per band this beats the loops: at 8 headings beside an
aligned wall a column sees 3 cells per band (ahead and both diagonals), so a column every 3 m costs
`2R - 3` vertical and 3 horizontal moves per 3 m of an `R`-row wall where loops fly `3R`; at 4 headings a
column in the notch of a turned wall's staircase sees its x face and its y face. Beside an aligned wall
at 4 headings a column sees one cell per band and loops are shorter (`plan` keeps the shorter of the two
per building).

Which columns: a minimum-weight cover of the building's cells by columns (`column_cover`, integer
programming with HiGHS), a column weighing its climb (the span below), one metre along the wall, and one
per voxel it stands beyond the sweep standoff (the way out and back). Candidates stand from the sweep
standoff to 1 or 2 voxels beyond it (`COLUMN_REACHES`); the chosen columns are flown in ring order (the
building's slot columns walked around it: straight on first, then the smallest turn; a jump to the nearest
column left when none is adjacent), then 2-opt and Or-opt on their plane distances. A flown column goes from
the end nearest to the drone through the layers `[A, B]`, `A` the lowest top layer and `B` the highest
bottom layer of its unseen cells there (every cell has a layer in that span, and no shorter span has one
of each), so columns alternate up and down (boustrophedon). Moves are `RouteBuilder.travel` (shortest
legal lattice paths, no corner cutting), and every pose is recorded, so cells seen on the way are skipped.
The greedy walk over the slots is the third candidate and as the finish of a cover (`_deadline_walk`:
along the ring order, at the last column that sees some unseen cell, the column that sees the most of
them, as in interval stabbing); `sweep_columns` keeps the shortest of the three. Cells still unseen at the
end are left to the loop sweep (`sweep.sweep_building`).

`sweep_hybrid` flies the cover only for the turned walls (`turned_cells`: more than `TURNED_DEG` off every
heading, where a loop flies a staircase) and the loops for the rest.
"""

from __future__ import annotations

import math

import numpy as np

from ..routes import path_length_m
from .lattice import plane_m
from .order import local_search
from .sweep import BuildingSlots, RouteBuilder, _bfs_plane, sweep_building

NEIGHBOURS_8 = ((1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1))
"""The 8 horizontal neighbours in heading order (index = 8-heading yaw)."""


COLUMN_REACHES = {4: (1, 2, None), 8: (1, None)}
"""Per heading count, the column sweeps tried, the shortest kept: covers whose columns stand up to 1 or 2
voxels beyond the sweep standoff (at 4 headings a column out from the notch of a staircase sees faces the
notch does not; farther columns see more but zigzag), and None, the greedy walk over the slots alone. At 8
headings the cover 2 voxels out is hardly ever the shortest and costs a third of the planning time."""

TURNED_DEG = 10.0
"""A wall more than this many degrees off every heading is flown by columns in the hybrid sweep."""

OUT_WEIGHT = 1.0
"""Metres a column's cover weight adds per voxel it stands beyond the sweep standoff (the way out and back)."""

COVER_TIME_S = 5.0
"""Time limit of one building's column cover (HiGHS); past it, the best cover found so far, else the greedy walk."""


def sweep_columns(rb: RouteBuilder, slots: BuildingSlots, b: int, entry_xy: tuple[int, int] | None = None,
                  budget_m: float = math.inf, only: np.ndarray | None = None) -> bool:
    """Fly from the drone's pose until every cell of building `b` is seen, by columns (module docstring).

    Same contract as `sweep.sweep_building`: the caller has called `rb.watch_building` for `b`; `entry_xy`
    is the column to start the ring order at (None: the column nearest to the drone). Stops, returning
    False with cells left, once the sweep has flown more than `budget_m` metres (a shorter one is known).
    `only`: bool per local cell, cover just those by columns and return (the rest is the caller's)."""
    pos, _, _ = slots.slots(b)
    if rb.unseen == 0 or len(pos) == 0:
        return True
    before, mark = rb.poses[-1], rb.mark()
    kept = None
    for reach in COLUMN_REACHES[rb.headings]:  # each cover, then the greedy walk alone; the shortest is kept
        if reach is None and only is not None:
            continue
        rb.rewind(mark)
        if reach is None:
            done = _deadline_walk(rb, slots, b, entry_xy, budget_m)
        else:
            done = _fly_cover(rb, slots, b, entry_xy, budget_m, reach, only)
        branch = rb.since(mark)
        if done and branch.length_m(before) <= budget_m:
            kept, budget_m = branch, branch.length_m(before)
    if kept is None:
        return False
    rb.replay(kept)
    return True


def _fly_cover(rb: RouteBuilder, slots: BuildingSlots, b: int, entry_xy: tuple[int, int] | None, budget_m: float,
               reach: int, only: np.ndarray | None = None) -> bool:
    """Fly the columns of `column_cover` in order, then (unless `only`) finish with the greedy walk; False
    once over `budget_m` metres."""
    start = entry_xy if entry_xy is not None else (rb.x, rb.y)
    cover = column_cover(slots, b, start, only, reach)
    counted, flown = len(rb.poses) - 1, 0.0
    if cover is not None:
        xy, pos, yaw, local, column, chosen = cover
        for c in chosen.tolist():
            todo = (column == c) & ~rb.seen[local]
            if not todo.any():
                continue
            _fly_column(rb, tuple(int(v) for v in xy[c]), pos[todo, 2], yaw[todo], local[todo])
            flown += path_length_m(np.array(rb.poses[counted:], dtype=np.int64))
            counted = len(rb.poses) - 1
            if flown > budget_m:
                return False
            if rb.unseen == 0:
                return True
    if only is not None:
        return True
    return _deadline_walk(rb, slots, b, entry_xy, budget_m - flown)


def column_cover(slots: BuildingSlots, b: int, start: tuple[int, int], only: np.ndarray | None = None,
                 reach: int = 2):
    """The columns to fly for building `b`, in ring order from the column nearest to `start`: a minimum cover
    of its cells (of `only` ones) by columns, each weighing its climb plus one metre, by integer programming.

    Candidate columns are those of the poses from the sweep standoff to `reach` voxels beyond it (and the
    slots); a column's climb is its span `[A, B]` of `_fly_column` over the cells it covers. Returns
    `(xy, pos, yaw, local, column, chosen)` (candidate columns, their poses with each pose's column index,
    the chosen column indices in flying order), or None when there is nothing to cover or no cover was found."""
    from scipy.optimize import Bounds, LinearConstraint, milp
    from scipy.sparse import csr_matrix

    pos, yaw, local, standoff = column_poses(slots, b, reach)
    lo, hi = slots.bounds[b], slots.bounds[b + 1]
    spine = np.unique(slots.pos[lo:hi][slots.is_slot[lo:hi], :2], axis=0)
    if len(pos) == 0 or len(spine) == 0:
        return None
    n_cells = int(slots.cells.count[b])
    need = np.ones(n_cells, dtype=bool) if only is None else only
    xy, column = np.unique(pos[:, :2], axis=0, return_inverse=True)
    column = column.reshape(-1)
    pair, at = np.unique(column * n_cells + local, return_inverse=True)  # (column, cell), once each
    at = at.reshape(-1)
    top = np.full(len(pair), -1)
    bottom = np.full(len(pair), np.iinfo(np.int64).max)
    np.maximum.at(top, at, pos[:, 2])
    np.minimum.at(bottom, at, pos[:, 2])
    p_col, p_cell = pair // n_cells, pair % n_cells
    useful = need[p_cell]
    if not useful.any():
        return None
    low = np.full(len(xy), np.iinfo(np.int64).max)
    high = np.full(len(xy), -1)
    np.minimum.at(low, p_col[useful], top[useful])
    np.maximum.at(high, p_col[useful], bottom[useful])
    out = np.full(len(xy), np.iinfo(np.int64).max)
    np.minimum.at(out, column, standoff)
    # its climb, a metre along the wall, and a metre per voxel out from the sweep standoff (in and back)
    weight = np.where(high >= 0, np.maximum(high - low, 0) + 1.0 + OUT_WEIGHT * (out - slots.sweep_standoff), 1e6)
    rows = np.unique(p_cell[useful], return_inverse=True)[1].reshape(-1)
    a = csr_matrix((np.ones(int(useful.sum())), (rows, p_col[useful])), shape=(int(rows.max()) + 1, len(xy)))
    res = milp(weight, constraints=LinearConstraint(a, lb=1), integrality=np.ones(len(xy)), bounds=Bounds(0, 1),
               options={"time_limit": COVER_TIME_S})
    if res.x is None:
        return None
    chosen = np.flatnonzero(res.x > 0.5)
    rank = np.empty(len(spine), dtype=np.int64)
    rank[ring_order(spine, start)] = np.arange(len(spine))
    d = np.abs(xy[chosen][:, None, :] - spine[None, :, :]).sum(axis=2)
    near = np.argmin(d, axis=1)
    chosen = chosen[np.lexsort((d[np.arange(len(chosen)), near], rank[near]))]
    if len(chosen) > 2:  # shorten the zigzags between standoffs: 2-opt and Or-opt on the way along the ring
        pts = np.vstack([np.asarray(start)[None, :], xy[chosen]])
        gap = np.abs(pts[:, None, :] - pts[None, :, :])
        dist = plane_m(gap[..., 0], gap[..., 1], slots.headings).astype(np.float64)
        path = local_search(np.round(dist * 1000).astype(np.int64), list(range(len(pts))))
        chosen = chosen[np.asarray(path[1:]) - 1]
    return xy, pos, yaw, local, column, chosen


def column_poses(slots: BuildingSlots, b: int, reach: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The poses columns may use for `b`: its slots and the flyable poses from the sweep standoff to `reach`
    voxels beyond it; `(pos, yaw, local cell, standoff)`."""
    lo, hi = slots.bounds[b], slots.bounds[b + 1]
    standoff = slots.standoff[lo:hi]
    reach = slots.sweep_standoff + reach
    keep = slots.is_slot[lo:hi] | (slots.ok[lo:hi] & (standoff >= slots.sweep_standoff) & (standoff <= reach))
    return slots.pos[lo:hi][keep], slots.yaw[lo:hi][keep], slots.local[lo:hi][keep], standoff[keep]


def _deadline_walk(rb: RouteBuilder, slots: BuildingSlots, b: int, entry_xy: tuple[int, int] | None,
                   budget_m: float) -> bool:
    """The greedy column walk over the slots (module docstring, "leftovers"): along the ring order, at each
    cell's last column fly the column that sees most of the unseen cells; then the loops for what is left."""
    pos, yaw, local = slots.slots(b)
    if rb.unseen == 0 or len(pos) == 0:
        return True
    xy, column = np.unique(pos[:, :2], axis=0, return_inverse=True)
    column = column.reshape(-1)
    ring = ring_order(xy, entry_xy if entry_xy is not None else (rb.x, rb.y))
    rank = np.empty(len(xy), dtype=np.int64)
    rank[ring] = np.arange(len(ring))
    slot_rank = rank[column]
    last = np.full(int(local.max()) + 1, -1, dtype=np.int64)
    np.maximum.at(last, local, slot_rank)  # the deadline of each cell
    by_column = np.argsort(slot_rank, kind="stable")
    bounds = np.searchsorted(slot_rank[by_column], np.arange(len(ring) + 1))
    by_cell = np.argsort(local, kind="stable")
    cell_bounds = np.searchsorted(local[by_cell], np.arange(len(last) + 1))

    def unseen_at(q: int) -> np.ndarray:
        theirs = by_column[bounds[q]:bounds[q + 1]]
        return theirs[~rb.seen[local[theirs]]]

    flown, counted = 0.0, len(rb.poses) - 1
    for r in range(len(ring)):
        while rb.unseen:
            due = [c for c in local[unseen_at(r)].tolist() if last[c] == r]
            if not due:
                break
            sighted = np.unique(slot_rank[by_cell[cell_bounds[due[0]]:cell_bounds[due[0] + 1]]]).tolist()
            best = max(sighted, key=lambda q: (len(np.unique(local[unseen_at(q)])), -abs(r - q)))
            todo = unseen_at(best)
            before = rb.unseen
            _fly_column(rb, tuple(int(v) for v in xy[ring[best]]), pos[todo, 2], yaw[todo], local[todo])
            flown += path_length_m(np.array(rb.poses[counted:], dtype=np.int64))
            counted = len(rb.poses) - 1
            if flown > budget_m:
                return False
            if rb.unseen == before:  # nothing reachable there: left to the loops
                break
        if rb.unseen == 0:
            return True
    if rb.unseen:
        sweep_building(rb, slots, b)
    return True


def turned_cells(slots: BuildingSlots, b: int) -> np.ndarray:
    """Per local cell of `b`: a wall cell whose normal is more than `TURNED_DEG` off every heading."""
    cells = slots.cells
    c = slice(cells.first[b], cells.first[b] + cells.count[b])
    step = 360.0 / slots.headings
    angle = np.degrees(np.arctan2(cells.normal[c, 1], cells.normal[c, 0])) % step
    return cells.is_wall[c] & (np.minimum(angle, step - angle) > TURNED_DEG)


def sweep_hybrid(rb: RouteBuilder, slots: BuildingSlots, b: int, entry_xy: tuple[int, int] | None = None,
                 budget_m: float = math.inf) -> bool:
    """Columns for the turned walls (`turned_cells`: where a loop flies a staircase), then loops
    (`sweep.sweep_building`) for the rest; same contract as `sweep_columns`."""
    before = rb.poses[-1]
    mark = rb.mark()
    turned = turned_cells(slots, b)
    if turned.any() and not sweep_columns(rb, slots, b, entry_xy, budget_m, only=turned):
        return False
    if rb.since(mark).length_m(before) > budget_m:
        return False
    sweep_building(rb, slots, b, None if turned.any() else entry_xy)
    return rb.since(mark).length_m(before) <= budget_m


def column_estimate_m(slots: BuildingSlots, b: int, pose: tuple[int, ...] | None = None) -> float:
    """A quick estimate of the column sweep of `b` (metres), to skip it where the loops are clearly shorter;
    from `pose`, plus the way to the nearest slot (octile at 8 headings, else Manhattan, without obstacles).

    A column of `R` row bands costs about `2R - 3` moves up or down and one along; a cell whose best column
    (most cells of its band) sees `k` cells of each of its `R` bands takes `1 / (k R)` of that column. Summed
    over the cells: beside aligned walls at 4 headings (`k` = 1) about `2R - 2` per cell of a row, where a
    loop flies about one."""
    pos, _, local, _ = column_poses(slots, b, max(r for r in COLUMN_REACHES[slots.headings] if r is not None))
    if len(pos) == 0:
        return 0.0
    row = slots.cells.row[slots.cells.first[b] + local].astype(np.int64)
    xy = pos[:, 0].astype(np.int64) * (1 << 20) + pos[:, 1]
    col, cell_band, cell = np.unique(np.stack([xy, row, local]), axis=1)  # (column, band, cell), once each
    _, pair, per_band = np.unique(np.stack([col, cell_band]), axis=1, return_inverse=True, return_counts=True)
    k = per_band[pair.reshape(-1)]
    _, col_index = np.unique(col, return_inverse=True)
    col_index = col_index.reshape(-1)
    first_of_pair = np.unique(pair.reshape(-1), return_index=True)[1]
    bands = np.bincount(col_index[first_of_pair], minlength=col_index.max() + 1)[col_index]  # R of the column
    share = (np.maximum(0, 2 * bands - 3) + 1) / (k * bands)  # of this column, per cell it sees
    best = np.full(int(cell.max()) + 1, np.inf)
    np.minimum.at(best, cell, share)
    way_in = 0.0
    if pose is not None:
        plane = plane_m(np.abs(pos[:, 0] - pose[0]), np.abs(pos[:, 1] - pose[1]), slots.headings)
        way_in = float((plane + np.abs(pos[:, 2] - pose[2])).min())
    return float(best[np.isfinite(best)].sum()) + way_in


RING_BACKTRACK = 64
"""Columns `ring_order` looks back along its walk for one with an unvisited neighbour."""

RING_JUMP_FACTOR = 3.0
"""`ring_order`: a jump between columns the ring does not join counts this many times its octile distance (a
dead end's way back beside the wall is taken when no longer than this many times the jump)."""


def ring_order(xy: np.ndarray, start: tuple[int, int]) -> np.ndarray:
    """Indices of the columns `xy` `(n, 2)` in the order a walk around the building meets them: a greedy walk
    (`_ring_walk`) improved by 2-opt and Or-opt (`order.local_search`) with the distances through the ring
    (8-neighbour steps between its columns, so never across the building; a jump between parts of the ring
    counts `RING_JUMP_FACTOR` times its octile distance), from `start` to a free end."""
    index = {(int(x), int(y)): i for i, (x, y) in enumerate(xy.tolist())}
    order = _ring_walk(xy, start, index)
    n = len(xy)
    if n < 4:
        return order
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import shortest_path

    a, b = [], []
    for i, (x, y) in enumerate(xy.tolist()):
        for ux, uy in NEIGHBOURS_8:
            j = index.get((x + ux, y + uy))
            if j is not None:
                a.append(i)
                b.append(j)
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n)).tocsr()
    through = shortest_path(graph, method="D", directed=False, unweighted=True)
    d = np.abs(xy[:, None, :] - xy[None, :, :])
    jump = RING_JUMP_FACTOR * plane_m(d[..., 0], d[..., 1], 8)
    dist = np.zeros((n + 1, n + 1))
    dist[1:, 1:] = np.where(np.isfinite(through), through, jump)
    d0 = np.abs(xy - np.asarray(start))
    dist[0, 1:] = dist[1:, 0] = plane_m(d0[:, 0], d0[:, 1], 8)
    path = local_search(np.round(dist * 1000).astype(np.int64), [0] + (order + 1).tolist())
    return np.array(path[1:], dtype=np.int64) - 1


def _ring_walk(xy: np.ndarray, start: tuple[int, int], index: dict[tuple[int, int], int]) -> np.ndarray:
    """`ring_order`'s first walk (`index`: column -> its index in `xy`): from the column nearest to `start`, step
    to an unvisited 8-neighbour keeping the direction (else the smallest turn, left first). At a dead end (a
    spur of the ring, a step in the wall) go back along the walk to the latest column with an unvisited
    neighbour and on to that neighbour, unless the nearest unvisited column is nearer than that way back over
    `RING_JUMP_FACTOR` (octile distance): the nearest column is often across the building, which a sweep must
    fly around or over the roof, where the way back runs beside the wall."""
    d = np.abs(xy - np.asarray(start))
    dist = plane_m(d[:, 0], d[:, 1], 8)
    here = int(np.argmin(dist))
    visited = np.zeros(len(xy), dtype=bool)
    order = []
    turns = [0, 1, -1, 2, -2, 3, -3, 4]
    direction = None

    def unvisited_neighbour(i: int, candidates=range(8)) -> tuple[int, int] | None:
        x, y = (int(v) for v in xy[i])
        for h in candidates:
            ux, uy = NEIGHBOURS_8[h]
            j = index.get((x + ux, y + uy))
            if j is not None and not visited[j]:
                return j, h
        return None

    while True:
        visited[here] = True
        order.append(here)
        if len(order) == len(xy):
            break
        step = unvisited_neighbour(here, range(8) if direction is None else [(direction + t) % 8 for t in turns])
        if step is not None:
            here, direction = step
            continue
        left = np.flatnonzero(~visited)
        d = np.abs(xy[left] - xy[here])
        dist = plane_m(d[:, 0], d[:, 1], 8)
        nearest, nearest_m = int(left[np.argmin(dist)]), float(dist.min())
        here, direction = nearest, None
        for back in range(1, min(RING_BACKTRACK, len(order))):
            step = unvisited_neighbour(order[-1 - back])
            if step is not None:
                if back + 1 <= RING_JUMP_FACTOR * nearest_m:
                    here = step[0]
                break
    return np.array(order, dtype=np.int64)


def _fly_column(rb: RouteBuilder, xy: tuple[int, int], z: np.ndarray, yaw: np.ndarray, local: np.ndarray) -> None:
    """Fly the column `xy` through the layers `[A, B]` of the module docstring, from the end nearer to the
    drone, turning at each layer to every yaw that sees a cell still unseen (the nearest turn first)."""
    cells, inverse = np.unique(local, return_inverse=True)
    top = np.full(len(cells), -1, dtype=np.int64)
    bottom = np.full(len(cells), np.iinfo(np.int64).max)
    np.maximum.at(top, inverse, z)
    np.minimum.at(bottom, inverse, z)
    low, high = int(top.min()), int(bottom.max())
    if low > high:  # one layer sees them all: the one nearest to the drone
        low = high = min(max(rb.z, high), low)
    layers = range(low, high + 1) if abs(rb.z - low) <= abs(rb.z - high) else range(high, low - 1, -1)
    for k in layers:
        at = z == k
        if not at.any():
            continue
        here = list(zip(yaw[at].tolist(), local[at].tolist()))
        if all(rb.seen[c] for _, c in here):
            continue
        yaw_before = rb.yaw  # the turns are ordered from the yaw before the climb
        if (rb.x, rb.y) != xy and rb.z != k:  # to the layer first where the column is free, then along it
            _climb(rb, k)
        moved = _climb(rb, k) if (rb.x, rb.y) == xy else rb.z == k and _along(rb, xy)
        if not moved and (rb.x, rb.y, rb.z) != (xy[0], xy[1], k) and not rb.travel((xy[0], xy[1], k)):
            continue
        rb.look(here, yaw_before)


def _climb(rb: RouteBuilder, k: int) -> bool:
    """Climb or descend in the drone's column to layer `k` when every voxel on the way may be flown (a
    shortest path, found without a search); False, having moved nowhere, otherwise."""
    lo, hi = min(rb.z, k), max(rb.z, k)
    if not rb.free[rb.x, rb.y, lo:hi + 1].all():
        return False
    step = 1 if k > rb.z else -1
    for z in range(rb.z + step, k + step, step):
        rb.step_to((rb.x, rb.y, z))
    return True


def _along(rb: RouteBuilder, xy: tuple[int, int]) -> bool:
    """Fly in the drone's layer to the column `xy` by the in-plane search of the loops (`sweep._bfs_plane`,
    a few metres around a corner), quicker than the 3D search `travel` falls back on; False, having moved
    nowhere, when it is not within that radius."""
    path = _bfs_plane(rb.free, (rb.x, rb.y, rb.z), rb.z, lambda p: p == xy, rb.headings)
    if not path:
        return False
    rb.follow(path)
    return True
