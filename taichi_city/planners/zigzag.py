"""Zigzag sweep of one building: two rows of cells per loop, crossing between them only where a cell is due.

A loop per row flies the ring of slots once per row. Two neighbouring rows (bands of `cell_h` layers) meet at
a pair of adjacent layers: the top layer of the lower band and the bottom layer of the upper one, one move
apart. The zigzag flies the ring once for both, at one of those layers at a time, and crosses to the other
where a cell of the other row is due: the last column of the ring (in the walk's order) that sees it from
there, as interval stabbing takes the last point. So a cell that only one column sees is stabbed at that
column, and a crossing sees every cell of the other row that column sees.

Along an aligned wall at 4 headings each slot sees one cell per row, so the zigzag crosses at every column,
one move per cell as the loops fly, but passes each outside corner once for two rows (the move through the
corner voxel sees nothing) and climbs between rows half as often. Along a turned wall's staircase the ring's
columns are its notches, two moves apart, each seeing an x and a y face per row: the zigzag crosses once per
notch, 3 moves for the 4 faces of two rows where two loops fly 4. An odd row out, and cells that no slot of
the two layers sees, are left to the loop sweep (`sweep.sweep_building`). A building whose flyable
surroundings fall apart below its roof (`sweep.rings`: a courtyard, ...) is flown ring by ring, nearest first,
every pair of rows of one before the next, so the roof is crossed once per ring.
"""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np

from .columns import _along, ring_order
from .sweep import BuildingSlots, RouteBuilder, rings, sweep_building


def sweep_zigzag(rb: RouteBuilder, slots: BuildingSlots, b: int, entry_xy: tuple[int, int] | None = None,
                 budget_m: float = math.inf) -> bool:
    """Fly from the drone's pose until every cell of building `b` is seen, two rows per loop (module
    docstring). Same contract as `sweep.sweep_building`; stops, returning False with cells left, once it has
    flown more than `budget_m` metres (a shorter sweep is known)."""
    pos, yaw, local = slots.slots(b)
    if rb.unseen == 0 or len(pos) == 0:
        return True
    row = slots.cells.row[slots.cells.first[b] + local]
    n_start = len(rb.poses)

    views: dict[tuple[int, int, int], list[tuple[int, int]]] = defaultdict(list)  # position -> (yaw, cell)
    for p, w, c in zip(map(tuple, pos.tolist()), yaw.tolist(), local.tolist()):
        views[p].append((w, c))
    ring = rings(rb.free, pos)
    left = set(range(int(ring.max()) + 1))
    # each ring (a courtyard, ...) through all its rows, nearest first
    while left and rb.unseen and rb.metres_since(n_start) <= budget_m:
        here = np.array([rb.x, rb.y, rb.z])
        r = min(left, key=lambda r: int(np.abs(pos[ring == r] - here).sum(axis=1).min()))
        left.discard(r)
        at = ring == r
        p_r, row_r = pos[at], row[at]
        up = abs(rb.z - p_r[:, 2].min()) <= abs(rb.z - p_r[:, 2].max())
        order = np.unique(row_r) if up else np.unique(row_r)[::-1]
        for lower, upper in zip(order[0::2], order[1::2]):
            if rb.unseen == 0 or rb.metres_since(n_start) > budget_m:
                break
            lo, hi = (lower, upper) if lower < upper else (upper, lower)
            z_lo = int(p_r[row_r == lo, 2].max())  # the top layer of the lower row, the bottom one of the upper
            z_hi = int(p_r[row_r == hi, 2].min())
            if z_hi != z_lo + 1:
                continue  # the rows do not meet (a gap between them): left to the loops
            _zigzag(rb, p_r, yaw[at], local[at], row_r, (lo, hi), (z_lo, z_hi), views, entry_xy)
            entry_xy = None
    if rb.unseen and rb.metres_since(n_start) <= budget_m:
        sweep_building(rb, slots, b)
    return rb.unseen == 0 or rb.metres_since(n_start) <= budget_m


def _zigzag(rb: RouteBuilder, pos: np.ndarray, yaw: np.ndarray, local: np.ndarray, row: np.ndarray,
            rows: tuple[int, int], layers: tuple[int, int], views, entry_xy) -> None:
    """One loop for the two `rows` at their meeting `layers` (module docstring)."""
    use = [(row == r) & (pos[:, 2] == z) for r, z in zip(rows, layers)]
    either = use[0] | use[1]
    xy, column = np.unique(pos[either, :2], axis=0, return_inverse=True)
    ring = ring_order(xy, entry_xy if entry_xy is not None else (rb.x, rb.y))
    rank = np.empty(len(ring), dtype=np.int64)
    rank[ring] = np.arange(len(ring))
    at = np.full(len(pos), -1, dtype=np.int64)
    at[either] = rank[column.reshape(-1)]
    # per row: each cell's last ring position that sees it (its deadline), and the cells due at each position
    due: list[dict[int, list[int]]] = []
    for side in (0, 1):
        last: dict[int, int] = {}
        for c, i in zip(local[use[side]].tolist(), at[use[side]].tolist()):
            last[c] = max(last.get(c, -1), i)
        by_position: dict[int, list[int]] = defaultdict(list)
        for c, i in last.items():
            by_position[i].append(c)
        due.append(by_position)
    side = 0 if abs(rb.z - layers[0]) <= abs(rb.z - layers[1]) else 1
    for i, col in enumerate(ring.tolist()):
        target = (int(xy[col, 0]), int(xy[col, 1]), layers[side])
        if not rb.free[target]:  # a column of the other row only (a setback): fly it at that row's layer
            if not rb.free[target[0], target[1], layers[1 - side]]:
                continue
            side = 1 - side
            target = (target[0], target[1], layers[side])
        if (rb.x, rb.y, rb.z) != target and not (rb.z == target[2] and _along(rb, target[:2])) \
                and not rb.travel(target):  # in the layer first (a few metres around a corner), else in 3D
            continue
        rb.look(views.get((rb.x, rb.y, rb.z), ()))
        other = 1 - side
        if any(not rb.seen[c] for c in due[other].get(i, ())) and rb.free[target[0], target[1], layers[other]]:
            rb.step_to((target[0], target[1], layers[other]))
            side = other
            rb.look(views.get((rb.x, rb.y, rb.z), ()))
        if rb.unseen == 0:
            return
