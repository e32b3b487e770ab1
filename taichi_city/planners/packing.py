"""A lower bound from a packing of cell weights over single moves: each move's newly seen cells weigh at most
the move's length.

Setting as in `bound` (poses on the lattice, moves of 1 m or sqrt(2) m, turns free, a cell inspected when a
pose of the walk sees it). For a free voxel `p` let `S(p)` be the cells seen from `p` over its H yaws.

Claim. Let `w >= 0` be weights on the cells such that for every move `p -> q` of the lattice into a view
position `q` (from any free voxel `p`, a non-view one having `S(p)` empty), the cells of `S(q) \\ S(p)` weigh
at most the move's length. Then any walk from the start that inspects every cell has
`L >= sum of w over the cells not seen from the start + W`, `W` the transfer term of `bound` (moves that end
at voxels which are no view position).

Proof. For each cell `e` not seen from the start, the walk first sees it at a pose reached by a move
`p -> q` (turns keep the position, and `p` did not see it, else it was seen before): `e` is in
`S(q) \\ S(p)`. The cells first seen at one move are thus within that move's `S(q) \\ S(p)` and weigh at
most its length; summed over the moves that end at view positions, the weights of all cells not seen from
the start are at most those moves' total length. The moves that end at non-view voxels are at least `W`
(`bound`'s proof, part (N)), and the two sets of moves are disjoint.

The bound of `bound` (`V`) is the case `w(e) = 1 / m(e)`, and the per-move count `1 / max |S(q) \\ S(p)|`
is feasible too; the packing is better where a position sees several cells but a move reveals few: beside
a wall at 8 headings, at the steps of a wall a few degrees off the grid. Where one move can reveal several
cells (a climb into a new row beside a wall at 8 headings reveals the three cells a position sees), those
cells share that move's length.

With the env's one-building rule (only the current building's cells count; the next one becomes current
once it is finished) the constraint holds per move and building: at a move on which no building is finished,
the cells first inspected are the current building's cells of `S(q) \\ S(p)` (those of `S(p)` were inspected
at `p`, the same building being current). A building is finished at most once, so beyond those constraints
at most `buildings - 1` positions inspect the cells of further buildings as well; each such position adds at
most its view's weight beyond its lightest building's (`_transition_allowance`), which is taken off. Across
a street a position sees both facades, but only one of them counts at a time: the rule's bound is higher.

The weights are the packing's optimum by linear programming (HiGHS), shrunk by the largest constraint
violation the solver leaves (so they are exactly feasible); where the solver fails, a feasible point found by a few rounds of ascent, not the optimum of the packing (any
feasible point gives a valid bound): from `w(e) = min over the moves revealing e of length / |revealed|`,
each round every move's slack is split evenly among its cells that can still grow, and each cell grows by
its smallest share (so no move's constraint is broken) up to its cap (the shortest move revealing it).
"""

from __future__ import annotations

import numpy as np
from scipy import sparse

from .lattice import SQRT2, reachable_free

ROUNDS = 12
"""Rounds of ascent; the sum barely moves after ten on the bundled cities."""


def packing_weight(inp, one_building: bool = False, reach: np.ndarray | None = None) -> tuple[float, int]:
    """`(sum of w over the cells not seen from the start, cells the packing weighs)` for a `PlanInput`
    (module docstring). Cells no reachable pose sees weigh nothing. `one_building`: the env's rule that only
    the current building's cells count, with its allowance for the moves where a building is finished
    (`_transition_allowance`) already taken off. `reach`: the voxels reachable from the start, when the
    caller has them (`lattice.reachable_free` with the planner's flyable voxels)."""
    grid, table, cells = inp.grid, inp.table, inp.cells
    h = table.headings
    nx, ny, nz = grid.shape
    if reach is None:
        reach = reachable_free(grid, inp.city.start_voxel, inp.allowed)
    lin = table.key // h
    keep = reach.ravel()[lin]
    lin, cell = lin[keep], table.cell[keep].astype(np.int64)
    if not len(lin):
        return 0.0, 0
    # S(p) as a sparse positions x cells matrix (distinct cells per position)
    pos_lin, pos_index = np.unique(lin, return_inverse=True)
    pos_index = pos_index.reshape(-1)
    seen = sparse.csr_matrix((np.ones(len(cell), dtype=np.float64), (pos_index, cell)),
                             shape=(len(pos_lin), cells.n))
    seen.data[:] = 1.0  # duplicates (two yaws, one cell) summed to 2: back to a set
    xyz = np.stack([pos_lin // (ny * nz), (pos_lin // nz) % ny, pos_lin % nz], axis=1)
    steps = [(1, 0, 0, 1.0), (-1, 0, 0, 1.0), (0, 1, 0, 1.0), (0, -1, 0, 1.0), (0, 0, 1, 1.0), (0, 0, -1, 1.0)]
    if h == 8:
        steps += [(sx, sy, 0, SQRT2) for sx in (1, -1) for sy in (1, -1)]
    rows, lengths = [], []
    for dx, dy, dz, length in steps:  # the move p = q - step -> q
        p = xyz - (dx, dy, dz)
        inside = np.all((p >= 0) & (p < (nx, ny, nz)), axis=1)
        q_idx = np.flatnonzero(inside)
        p = p[inside]
        free = reach[p[:, 0], p[:, 1], p[:, 2]]
        q_idx, p = q_idx[free], p[free]
        p_lin = (p[:, 0] * ny + p[:, 1]) * nz + p[:, 2]
        j = np.searchsorted(pos_lin, p_lin)
        j = np.minimum(j, len(pos_lin) - 1)
        is_view = pos_lin[j] == p_lin
        a = seen[q_idx]
        b = _scatter_rows(seen[j[is_view]], np.flatnonzero(is_view), len(q_idx), cells.n)
        new = (a - a.multiply(b)).tocsr()
        new.eliminate_zeros()
        rows.append(new)
        lengths.append(np.full(new.shape[0], length))
    news = sparse.vstack(rows).tocsr()
    length = np.concatenate(lengths)
    if one_building:  # a move's constraint per building: only the current building's cells count
        news, length = _split_by_building(news, length, cells.building)
    size = np.diff(news.indptr)
    keep_rows = size > 0
    news, length, size = news[keep_rows], length[keep_rows], size[keep_rows]
    covered = np.zeros(cells.n, dtype=bool)
    covered[cell] = True
    w = _solve(news, length, size, cells.n)
    w[~covered] = 0.0
    start = inp.city.start_voxel
    start_lin = (start[0] * ny + start[1]) * nz + start[2]
    at = np.searchsorted(pos_lin, start_lin)
    if at < len(pos_lin) and pos_lin[at] == start_lin:
        w[seen[at].indices] = 0.0
    total = float(w.sum())
    if one_building:
        n_buildings = int(np.unique(cells.building[covered]).size)
        total = max(total - max(n_buildings - 1, 0) * _transition_allowance(seen, w, cells.building), 0.0)
    return total, int(covered.sum())


def _transition_allowance(seen: sparse.csr_matrix, w: np.ndarray, building: np.ndarray) -> float:
    """The most weight that counts at one position beyond its move's constraint when a building is finished
    there: the cells of the other buildings it shows (the finished one at least the lightest of them); 0
    where a position shows one building only."""
    coo = seen.tocoo()
    n_b = int(building.max()) + 1
    key = coo.row.astype(np.int64) * n_b + building[coo.col]
    uniq, inv = np.unique(key, return_inverse=True)
    part = np.bincount(inv.reshape(-1), weights=w[coo.col])  # weight per (position, building)
    pos = uniq // n_b
    total = np.bincount(pos, weights=part, minlength=seen.shape[0])
    lightest = np.full(seen.shape[0], np.inf)
    np.minimum.at(lightest, pos, part)
    several = np.bincount(pos, minlength=seen.shape[0]) > 1
    return float((total - lightest)[several].max(initial=0.0))


def _split_by_building(news: sparse.csr_matrix, length: np.ndarray, building: np.ndarray):
    """One row per (move, building) of the move's revealed cells, with the move's length."""
    coo = news.tocoo()
    n_b = int(building.max()) + 1 if len(building) else 1
    key = coo.row.astype(np.int64) * n_b + building[coo.col]
    uniq, row = np.unique(key, return_inverse=True)
    out = sparse.csr_matrix((coo.data, (row.reshape(-1), coo.col)), shape=(len(uniq), news.shape[1]))
    return out, length[uniq // n_b]


def _scatter_rows(m: sparse.csr_matrix, rows: np.ndarray, n_rows: int, n_cols: int) -> sparse.csr_matrix:
    """The `(n_rows, n_cols)` matrix whose row `rows[i]` is row `i` of `m`, others empty."""
    m = m.tocoo()
    return sparse.csr_matrix((m.data, (rows[m.row], m.col)), shape=(n_rows, n_cols))


def _solve(news: sparse.csr_matrix, length: np.ndarray, size: np.ndarray, n_cells: int) -> np.ndarray:
    """The packing's optimum by linear programming (HiGHS), shrunk to be exactly feasible; `_ascend`'s
    feasible point where the solver fails."""
    from scipy.optimize import linprog

    by_cell = news.T.tocsr()
    cap = np.minimum(_row_min(by_cell, length, n_cells), 1e9)
    multi = size > 1  # a move revealing one cell only caps it
    res = linprog(-np.ones(n_cells), A_ub=news[multi], b_ub=length[multi], bounds=np.c_[np.zeros(n_cells), cap],
                  method="highs")
    if res.status != 0 or res.x is None:
        return _ascend(news, length, size, n_cells)
    w = np.clip(res.x, 0.0, cap)
    load = news @ w
    worst = float(np.max(load / length, initial=0.0))
    return w / max(worst, 1.0) * (1 - 1e-9)


def _ascend(news: sparse.csr_matrix, length: np.ndarray, size: np.ndarray, n_cells: int) -> np.ndarray:
    """A feasible packing: `news @ w <= length`, `w >= 0` (module docstring)."""
    by_cell = news.T.tocsr()  # cells x moves
    # the cap of a cell: the shortest move revealing it (alone it may weigh that much)
    cap = _row_min(by_cell, length, n_cells)
    w = _row_min(by_cell, length / size, n_cells)
    w = np.minimum(w, cap)
    for _ in range(ROUNDS):
        load = news @ w
        slack = np.maximum(length - load, 0.0)
        growing = (w < cap - 1e-12).astype(np.float64)
        active = news @ growing
        share = np.where(active > 0, slack / np.maximum(active, 1.0), np.inf)
        raise_by = _row_min(by_cell, share, n_cells)
        raise_by = np.minimum(raise_by, cap - w)
        raise_by[~np.isfinite(raise_by)] = 0.0
        if raise_by.max(initial=0.0) <= 1e-9:
            break
        w = w + raise_by * 0.999999  # a hair under the share: rounding never breaks a constraint
    return w


def _row_min(by_cell: sparse.csr_matrix, values: np.ndarray, n_cells: int) -> np.ndarray:
    """Per cell, the minimum of `values` over its moves (inf for a cell no move reveals)."""
    out = np.full(n_cells, np.inf)
    counts = np.diff(by_cell.indptr)
    has = counts > 0
    if has.any():
        v = values[by_cell.indices]
        out[has] = np.minimum.reduceat(v, by_cell.indptr[:-1][has])
    return out
