"""Wall-by-wall sweep of one building: every row of one wall before the next, instead of one loop per row.

A loop per row passes every outside corner once per row (at 4 headings the move through the corner voxel
sees nothing). Sweeping one wall at a time in a vertical boustrophedon (its lowest row along the wall, up,
back along the next row, ...) passes each corner once, but climbs between rows on every wall instead of
once per loop, and a climb between two-layer rows has an idle move too. So it wins on few long walls with
an odd number of rows (the drone then ends at the wall's far end, next to the following wall) and loses on
many short ones; with an even number of rows the first row (in the sweep's direction) is one loop around
the building and the other rows go wall by wall. `plan` keeps, per building, the shortest of the loops,
the columns and this sweep.

A wall is the cells of one footprint edge (wall cells) or one straight run of voxel cells (one normal,
one plane, consecutive `u`). The walls are taken greedily, each the one whose slots are nearest to the
drone; within a wall a row is flown at the layer whose slots see most of its unseen cells, with the loop
sweep's in-plane walk (`sweep._walk_plane`: nearest end first, every step legal, cells seen on the way
skipped). Cells left at the end (a row whose slots lie elsewhere) are finished by `sweep.sweep_building`.
"""

from __future__ import annotations

import math

import numpy as np

from .sweep import BuildingSlots, RouteBuilder, _walk_plane, sweep_building


def wall_ids(slots: BuildingSlots, b: int, local: np.ndarray) -> np.ndarray:
    """Per slot (its local cell `local`), the index of its wall in building `b` (module docstring)."""
    cells = slots.cells
    c = cells.first[b] + local
    edge, direction, plane, u = cells.edge[c], cells.direction[c], cells.plane[c], cells.u[c]
    key = np.where(edge >= 0, edge.astype(np.int64), -1 - (direction.astype(np.int64) * (1 << 20) + plane))
    # voxel cells: split one (normal, plane) into runs of consecutive u
    uniq_cells, first = np.unique(local, return_index=True)
    ck, cu = key[first], u[first].astype(np.int64)
    order = np.lexsort((cu, ck))
    ck, cu = ck[order], cu[order]
    new = np.r_[True, (ck[1:] != ck[:-1]) | ((ck[1:] < 0) & (cu[1:] - cu[:-1] > 1))]
    run = np.cumsum(new) - 1
    wall_of_cell = np.empty(len(uniq_cells), dtype=np.int64)
    wall_of_cell[order] = run
    return wall_of_cell[np.searchsorted(uniq_cells, local)]


def sweep_walls(rb: RouteBuilder, slots: BuildingSlots, b: int, entry_xy: tuple[int, int] | None = None,
                budget_m: float = math.inf) -> bool:
    """Fly from the drone's pose until every cell of building `b` is seen, wall by wall (module docstring).

    Same contract as `sweep.sweep_building`; stops, returning False with cells left, once it has flown more
    than `budget_m` metres (a shorter sweep is known)."""
    pos, yaw, local = slots.slots(b)
    if rb.unseen == 0 or len(pos) == 0:
        return True
    cells = slots.cells
    first = int(cells.first[b])
    row = cells.row[first + local]
    bands = np.unique(row)
    wall = wall_ids(slots, b, local)
    n_start = len(rb.poses)

    up = abs(rb.z - pos[:, 2].min()) <= abs(rb.z - pos[:, 2].max())
    band_seq = bands if up else bands[::-1]
    snake = band_seq
    if len(band_seq) % 2 == 0 and len(band_seq) > 1:  # the first band as one loop, then an odd number
        _fly_band(rb, pos, yaw, local, row == band_seq[0], first, len(band_seq), entry_xy)
        entry_xy, snake = None, band_seq[1:]
    while rb.unseen:
        todo = ~rb.seen[local] & np.isin(row, snake)
        if not todo.any() or rb.metres_since(n_start) > budget_m:
            break
        # the next wall: the one with a slot nearest to the drone (the entry column for the first)
        here = np.array(entry_xy if entry_xy is not None else (rb.x, rb.y))
        d = np.abs(pos[todo, 0] - here[0]) + np.abs(pos[todo, 1] - here[1]) + np.abs(pos[todo, 2] - rb.z)
        w = int(wall[todo][np.argmin(d)])
        entry_xy = None
        rows_here = np.unique(row[todo & (wall == w)])
        nearest_low = abs(rb.z - pos[wall == w, 2].min()) <= abs(rb.z - pos[wall == w, 2].max())
        for r in (rows_here if nearest_low else rows_here[::-1]):
            _fly_band(rb, pos, yaw, local, (row == r) & (wall == w), first, 1, None)
            if rb.metres_since(n_start) > budget_m:
                return False
    if rb.unseen and rb.metres_since(n_start) <= budget_m:
        sweep_building(rb, slots, b)
    return rb.unseen == 0 or rb.metres_since(n_start) <= budget_m


def _fly_band(rb: RouteBuilder, pos: np.ndarray, yaw: np.ndarray, local: np.ndarray, mask: np.ndarray, first: int,
              loops_left: int, entry_xy) -> None:
    """See the unseen cells of `mask` at the layer whose slots see most of them, then at the next, until
    none is left (as the loop sweep flies one row)."""
    while rb.unseen:
        todo = mask & ~rb.seen[local]
        if not todo.any():
            return
        zs, z_index = np.unique(pos[todo, 2], return_inverse=True)
        coverage = np.array([len(np.unique(local[todo][z_index == i])) for i in range(len(zs))])
        z = int(zs[np.lexsort((np.abs(zs - rb.z), -coverage))[0]])
        at_z = todo & (pos[:, 2] == z)
        before = int(rb.unseen)
        _walk_plane(rb, pos[at_z], yaw[at_z], local[at_z], first, loops_left, entry_xy)
        entry_xy = None
        if rb.unseen == before:  # nothing seen at that layer (cells no free path reaches were given up)
            return
