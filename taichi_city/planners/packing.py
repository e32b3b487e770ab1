"""A lower bound from a packing of cell weights over single moves: each move's newly seen cells weigh at most
the move's length; a move into another row band and the move after it share their lengths ("Paired band
crossings").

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

Paired band crossings. Let `ch` be the cell height in layers (`city.cell[1]`) and the *band* of a layer `z`
be `z // ch`. A *crossing* is a vertical move `p -> q` between layers of two bands. Call step `t` of a walk
*credited* when `F_t` (`bound`: the cells first seen, under the rule first inspected, at `t`) is not empty.
Lemma C. If `ch >= 2`, the step after a crossing is no credited crossing. Proof: after a move up into the
bottom layer of a band, a move up stays in that band (it has `ch >= 2` layers, or there is no layer above),
and a move down returns to `p_{t-1}`, whose cells were all seen (under the rule: the same building being
current, inspected) at `t - 1`, so `F_{t+1}` is empty; the same for a move down into a band's top layer.
Claim. Let `w >= 0` and `0 <= s <= 1` satisfy, for every legal move pattern: (1) every move `p -> q` into a
view position that is no crossing: `w(S(q) \\ S(p)) <= len(p -> q)`; (2) every crossing `p -> q` and legal
move `q -> r` (to a free voxel, no corner cutting): `w(S(q) \\ S(p)) + w(S(r) \\ (S(p) | S(q))) <= 1 +
len(q -> r)` where `r` is a view position, `w(S(q) \\ S(p)) <= 1` where it is not; (3) every crossing:
`w(S(q) \\ S(p)) <= 1 + s`. Then `L >= sum of w over the cells not seen from the start - s + W`.
Proof. Take the credited crossings in time order and pair each, at step `t`, with step `t + 1` when the walk
has one: by Lemma C step `t + 1` is no credited crossing, so the pairs are disjoint, and only a crossing at
the last step `T` is unpaired. The credited steps fall in disjoint groups: pairs, the unpaired crossing, and
the other credited steps (no crossings, ending at view positions: (1) bounds each, as in the claim above).
A pair's cells lie in `S(q) \\ S(p)` (step `t`, `p` seen before) and `S(r) \\ (S(p) | S(q))` (step
`t + 1`: `p` and `q` seen before); if `r` is a view position, (2) bounds them by the pair's length; if not,
`F_{t+1}` is empty and (2) bounds `F_t` by step `t`'s length alone, step `t + 1` being left to `W` (it may
be a transfer move). The unpaired crossing's cells weigh at most `1 + s`. The steps charged all end at view
positions, so they are no transfer moves, and `L >= sum w - s + W`. With the one-building rule the rows are
per (move or pair, building) as above and the runs of the pairing are the buildings' intervals (from the
pose where the previous building is finished to the pose where this one is: within one the same building
is current, so Lemma C holds in it); each interval has at most one unpaired crossing, so `B s` is taken off,
`B` the buildings with cells, besides the transition allowance (unchanged: it bounds the further buildings'
cells at a finishing pose, whatever the move constraints). With `s = 0`, (2) follows from (1) and (3), and
(3) is today's row: the feasible set holds that of the packing over single moves, so the bound is never
below it. Rows left out as implied by (1), (3) and `s <= 1`, which the solution is checked against: (2)
for a (crossing, building) of at most one cell (kept as `w <= 1` with no `s`; the second part is at most
`len(q -> r)` by (1), the move `q -> r` being no crossing or a return to `p` with nothing new), (2) with an
empty second part (`s <= 1 <= len`), and every (2) and (3) of a crossing with some move `q -> r` to a voxel
that sees nothing (its (2) is `<= 1`).

The weights are the packing's optimum by linear programming (HiGHS), shrunk by the largest constraint
violation the solver leaves (rows (3) at `1 + 1`; then `s` is recomputed as the largest excess of a row (3)
over 1, so `(w, s)` is exactly feasible; with the pairs, the LP is solved at `s = 0` (the packing over single
moves) and with `s` free, or at `s = 1` where it is large (`SMALL_LP`), and the best total is kept); where
the solver fails, a feasible point found by a few rounds of ascent, not the optimum of the packing (any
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


def packing_weight(inp, one_building: bool = False, reach: np.ndarray | None = None,
                   pairs: bool = False) -> tuple[float, int]:
    """`packing_weights` without the packing over single moves alone."""
    best, _, covered = packing_weights(inp, one_building, reach, pairs)
    return best, covered


def packing_weights(inp, one_building: bool = False, reach: np.ndarray | None = None,
                    pairs: bool = False) -> tuple[float, float, int]:
    """`(sum of w over the cells not seen from the start, the same for the packing over single moves alone,
    cells the packing weighs)` for a `PlanInput`
    (module docstring). Cells no reachable pose sees weigh nothing. `one_building`: the env's rule that only
    the current building's cells count, with its allowance for the moves where a building is finished
    (`_transition_allowance`) already taken off. `reach`: the voxels reachable from the start, when the
    caller has them (`lattice.reachable_free` with the planner's flyable voxels). `pairs`: with the paired
    band crossings as well (module docstring, "Paired band crossings"; nothing changes where the cell height
    is 1 layer), the best of that packing less `B s` and the packing over single moves (`bound.lower_bound`
    asks for it)."""
    grid, table, cells = inp.grid, inp.table, inp.cells
    h = table.headings
    nx, ny, nz = grid.shape
    if reach is None:
        reach = reachable_free(grid, inp.city.start_voxel, inp.allowed)
    lin = table.key // h
    keep = reach.ravel()[lin]
    lin, cell = lin[keep], table.cell[keep].astype(np.int64)
    if not len(lin):
        return 0.0, 0.0, 0
    # S(p) as a sparse positions x cells matrix (distinct cells per position)
    pos_lin, pos_index = np.unique(lin, return_inverse=True)
    pos_index = pos_index.reshape(-1)
    seen = sparse.csr_matrix((np.ones(len(cell), dtype=np.float64), (pos_index, cell)),
                             shape=(len(pos_lin), cells.n))
    seen.data[:] = 1.0  # duplicates (two yaws, one cell) summed to 2: back to a set
    xyz = np.stack([pos_lin // (ny * nz), (pos_lin // nz) % ny, pos_lin % nz], axis=1)
    look = _Lookup(grid, reach, pos_lin)
    ch = int(inp.city.cell[1])
    with_pairs = pairs and ch >= 2
    steps = _steps(h)
    rows, lengths, crossing, cross_q, cross_p = [], [], [], [], []
    for dx, dy, dz, length in steps:  # the move p = q - step -> q
        p = xyz - (dx, dy, dz)
        free, j = look(p)
        q_idx, j = np.flatnonzero(free), j[free]
        new = _minus(seen[q_idx], _rows_of(seen, j))
        rows.append(new)
        lengths.append(np.full(new.shape[0], length))
        cross = np.zeros(len(q_idx), dtype=bool)
        if with_pairs and dz:
            zq = xyz[q_idx, 2]
            cross = zq // ch != (zq - dz) // ch
        crossing.append(cross)
        cross_q.append(q_idx[cross])
        cross_p.append(j[cross])
    news = sparse.vstack(rows).tocsr()
    length = np.concatenate(lengths)
    crossing = np.concatenate(crossing)
    building = cells.building if one_building else np.zeros(cells.n, dtype=np.int64)
    slack_rows = np.zeros(len(length), dtype=bool)
    pair_rows, pair_rhs = sparse.csr_matrix((0, cells.n)), np.zeros(0)
    if crossing.any():
        cross_rows = np.flatnonzero(crossing)
        pair_rows, pair_rhs, plain = _pairs(news[cross_rows], np.concatenate(cross_q), np.concatenate(cross_p),
                                            seen, xyz, look, grid, steps, building)
        slack_rows[cross_rows[~plain]] = True
    # one row per (move, building): only the current building's cells count (one building without the rule)
    news, length, slack_rows = _split_by_building(news, length, building, slack_rows)
    size = np.diff(news.indptr)
    slack_rows &= size > 1  # a crossing revealing one cell of a building: w <= 1 (no pair rows for it)
    covered = np.zeros(cells.n, dtype=bool)
    covered[cell] = True
    n_slack = int(np.unique(cells.building[covered]).size) if one_building else 1
    keep_rows = size > 0
    news, length, slack_rows = news[keep_rows], length[keep_rows], slack_rows[keep_rows]
    if slack_rows.any():
        news = sparse.vstack([news, pair_rows]).tocsr()
        length = np.concatenate([length, pair_rhs])
        slack_rows = np.concatenate([slack_rows, np.zeros(len(pair_rhs), dtype=bool)])
    else:  # no crossing needs the slack: the packing over single moves
        n_slack = 0
    weighed = covered.copy()  # the cells seen from the start weigh nothing
    start = inp.city.start_voxel
    start_lin = (start[0] * ny + start[1]) * nz + start[2]
    at = np.searchsorted(pos_lin, start_lin)
    if at < len(pos_lin) and pos_lin[at] == start_lin:
        weighed[seen[at].indices] = False
    n_buildings = int(np.unique(cells.building[covered]).size)
    n_pairs = len(pair_rhs) if n_slack else 0

    def total(w: np.ndarray, s: float) -> float:
        out = float(w.sum()) - n_slack * s
        if one_building:
            out -= max(n_buildings - 1, 0) * _transition_allowance(seen, w, cells.building)
        return out

    solved = _solve(news, length, slack_rows, n_pairs, cells.n, n_slack, weighed)
    best = max(total(w, s) for w, s in solved)
    # the first point solves the single moves' rows (slack rows at 1): scaled to meet each of them exactly
    single_rows = slice(0, len(length) - n_pairs)
    w = solved[0][0]
    worst = float(np.max((news[single_rows] @ w) / length[single_rows], initial=0.0))
    single = total(w / max(worst, 1.0) * (1 - 1e-9), 0.0)
    return best, single, int(covered.sum())


def _steps(h: int) -> list[tuple[int, int, int, float]]:
    """The lattice moves `(dx, dy, dz, length)` at `h` headings."""
    steps = [(1, 0, 0, 1.0), (-1, 0, 0, 1.0), (0, 1, 0, 1.0), (0, -1, 0, 1.0), (0, 0, 1, 1.0), (0, 0, -1, 1.0)]
    if h == 8:
        steps += [(sx, sy, 0, SQRT2) for sx in (1, -1) for sy in (1, -1)]
    return steps


class _Lookup:
    """Voxels `(n, 3)` -> (reachable, index of the view position or -1)."""

    def __init__(self, grid: np.ndarray, reach: np.ndarray, pos_lin: np.ndarray):
        self.shape, self.reach, self.pos_lin = grid.shape, reach, pos_lin

    def __call__(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        nx, ny, nz = self.shape
        inside = np.all((p >= 0) & (p < (nx, ny, nz)), axis=1)
        pc = np.where(inside[:, None], p, 0)
        free = inside & self.reach[pc[:, 0], pc[:, 1], pc[:, 2]]
        p_lin = (pc[:, 0] * ny + pc[:, 1]) * nz + pc[:, 2]
        j = np.minimum(np.searchsorted(self.pos_lin, p_lin), len(self.pos_lin) - 1)
        return free, np.where(free & (self.pos_lin[j] == p_lin), j, -1)


def _rows_of(seen: sparse.csr_matrix, j: np.ndarray) -> sparse.csr_matrix:
    """`S` of the view positions `j` (an empty row where `j` is -1)."""
    m = j >= 0
    return _scatter_rows(seen[j[m]], np.flatnonzero(m), len(j), seen.shape[1])


def _minus(a: sparse.csr_matrix, b: sparse.csr_matrix) -> sparse.csr_matrix:
    """Row-wise set difference of 0/1 matrices."""
    out = (a - a.multiply(b)).tocsr()
    out.eliminate_zeros()
    return out


def _pairs(d_q: sparse.csr_matrix, q: np.ndarray, p: np.ndarray, seen: sparse.csr_matrix, xyz: np.ndarray,
           look: _Lookup, grid: np.ndarray, steps, building: np.ndarray):
    """The pair rows of the band crossings `p -> q` (`d_q` their `S(q) \\ S(p)`, `q` view positions, `p`
    view positions or -1) and each crossing's `plain` flag (a move from `q` to a voxel that sees nothing:
    `w(S(q) \\ S(p)) <= 1`, no pair rows). A pair row per (crossing, next move `q -> r` into a view position,
    building) holds the building's cells of `S(q) \\ S(p)` and of `S(r) \\ (S(p) | S(q))` at most
    `1 + len(q -> r)`; kept only where both parts hold cells and the first at least two (else rows 1 and 3
    imply it)."""
    from ..city import EMPTY

    n = seen.shape[1]
    n_b = int(building.max()) + 1 if len(building) else 1
    free_grid = grid == EMPTY
    seen_pq = ((seen[q] + _rows_of(seen, p)) > 0).astype(np.float64).tocsr()
    qx = xyz[q]
    plain = np.zeros(len(q), dtype=bool)
    parts, rhs = [], []
    for dx, dy, dz, length in steps:
        free, r = look(qx + (dx, dy, dz))
        if dx and dy:  # no corner cutting: both side voxels free
            for side in ((dx, 0, 0), (0, dy, 0)):
                s = qx + side
                ok = np.all((s >= 0) & (s < grid.shape), axis=1)
                s = np.where(ok[:, None], s, 0)
                free &= ok & free_grid[s[:, 0], s[:, 1], s[:, 2]]
        plain |= free & (r < 0)
        at = np.flatnonzero(free & (r >= 0))
        second = _minus(seen[r[at]], seen_pq[at])
        nonempty = np.diff(second.indptr) > 0
        at, second = at[nonempty], second[nonempty]
        parts.append((at, second))
        rhs.append(np.full(len(at), 1.0 + length))
    at = np.concatenate([a for a, _ in parts])
    keep = ~plain[at]
    second = sparse.vstack([m for _, m in parts]).tocsr()[keep]
    at, rhs = at[keep], np.concatenate(rhs)[keep]
    if not len(at):
        return sparse.csr_matrix((0, n)), np.zeros(0), plain
    # both parts, each cell tagged by its part (1: the crossing's, 2: the next move's), split by building
    both = (d_q[at] + 2.0 * second).tocoo()
    key = both.row.astype(np.int64) * n_b + building[both.col]
    uniq, row = np.unique(key, return_inverse=True)
    row = row.reshape(-1)
    first_n = np.bincount(row, weights=(both.data == 1.0), minlength=len(uniq))
    second_n = np.bincount(row, weights=(both.data == 2.0), minlength=len(uniq))
    good = (first_n >= 2) & (second_n >= 1)
    m = sparse.csr_matrix((np.ones(len(row)), (row, both.col)), shape=(len(uniq), n))[good]
    return m, rhs[uniq[good] // n_b], plain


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


def _split_by_building(news: sparse.csr_matrix, length: np.ndarray, building: np.ndarray, flag: np.ndarray):
    """One row per (move, building) of the move's revealed cells, with the move's length and flag."""
    coo = news.tocoo()
    n_b = int(building.max()) + 1 if len(building) else 1
    key = coo.row.astype(np.int64) * n_b + building[coo.col]
    uniq, row = np.unique(key, return_inverse=True)
    out = sparse.csr_matrix((coo.data, (row.reshape(-1), coo.col)), shape=(len(uniq), news.shape[1]))
    return out, length[uniq // n_b], flag[uniq // n_b]


def _scatter_rows(m: sparse.csr_matrix, rows: np.ndarray, n_rows: int, n_cols: int) -> sparse.csr_matrix:
    """The `(n_rows, n_cols)` matrix whose row `rows[i]` is row `i` of `m`, others empty."""
    m = m.tocoo()
    return sparse.csr_matrix((m.data, (rows[m.row], m.col)), shape=(n_rows, n_cols))


SMALL_LP = 200_000
"""Rows up to which the slack `s` is a variable of one LP; above, its column (one entry per crossing row) slows
HiGHS's simplex tenfold, and the LP is solved at `s = 0` and `s = 1` instead (on kotka at 8 headings the free
`s` comes out at 1: its 1 less per building buys more than it costs)."""


def _solve(news: sparse.csr_matrix, length: np.ndarray, slack: np.ndarray, n_pairs: int, n_cells: int,
           n_slack: int, weighed: np.ndarray) -> list[tuple[np.ndarray, float]]:
    """Feasible `(w, s)` from which the caller keeps the best total: the packing over single moves (`s = 0`,
    the rows `slack` at 1, without the last `n_pairs` rows, the pair rows: they are implied there) and, where
    there are slack rows, the optimum of max `sum w - n_slack s` (the rows `slack` at `1 + s`, `0 <= s <= 1`;
    at `s = 1` for a large LP, `SMALL_LP`); `w = 0` off `weighed`. Each
    is an LP (HiGHS) over the distinct rows (`_distinct`), or `_ascend`'s point where the solver fails;
    then `w` is shrunk by its largest violation of all rows (`<= 2` on the slack rows, so `s <= 1`) and `s`
    recomputed from it, so every `(w, s)` is exactly feasible whatever the solver returned."""
    keep = _distinct(news, length, slack)
    single = keep[keep < len(length) - n_pairs]
    modes = [(0.0, single)]
    if n_slack and slack.any():
        modes.append((None if len(keep) <= SMALL_LP else 1.0, keep))
    rhs = np.where(slack, 2.0, length)
    out = []
    for mode, rows in modes:
        w = _lp(news[rows], length[rows], slack[rows], n_cells, n_slack, weighed, mode)
        worst = float(np.max((news @ w) / rhs, initial=0.0))
        w = w / max(worst, 1.0) * (1 - 1e-9)
        s = float(np.max((news @ w)[slack] - 1.0, initial=0.0)) if slack.any() else 0.0
        out.append((w, max(s, 0.0)))
    return out


def _lp(news: sparse.csr_matrix, length: np.ndarray, slack: np.ndarray, n_cells: int, n_slack: int,
        weighed: np.ndarray, s_fixed: float | None) -> np.ndarray:
    """The LP's `w` (not yet checked): rows `slack` at `1 + s_fixed`, or at `1 + s` with `s` a variable
    costing `n_slack` when `s_fixed` is None; rows of one cell that are not `slack` only cap it."""
    from scipy.optimize import linprog

    size = np.diff(news.indptr)
    s_cap = 1.0 if s_fixed is None else s_fixed
    b = np.where(slack, 1.0 + s_cap, length)
    cap = np.minimum(_row_min(news.T.tocsr(), b, n_cells), 1e9)
    cap[~weighed] = 0.0
    multi = (size > 1) | slack
    a_ub, b_ub = news[multi], b[multi]
    c, bounds = -np.ones(n_cells), np.c_[np.zeros(n_cells), cap]
    if s_fixed is None:
        a_ub = sparse.hstack([a_ub, sparse.csr_matrix(-slack[multi].astype(np.float64)[:, None])]).tocsr()
        b_ub = np.where(slack, 1.0, length)[multi]
        c, bounds = np.append(c, float(n_slack)), np.vstack([bounds, [0.0, 1.0]])
    res = linprog(c, A_ub=a_ub, b_ub=b_ub, bounds=bounds, method="highs")
    if res.status != 0 or res.x is None:
        return np.minimum(_ascend(news, np.where(slack, 1.0, length), size, n_cells), cap)
    return np.clip(res.x[:n_cells], 0.0, cap)


def _distinct(news: sparse.csr_matrix, length: np.ndarray, slack: np.ndarray) -> np.ndarray:
    """Indices of the rows that are not implied by another with the same cells: per set of cells the
    smallest length among the rows that are not `slack`, and a `slack` row (at most `1 + s`) only where no
    other row of its set is at most 1. Sets are compared by two random projections (a collision only drops a
    row, which `_solve` checks afterwards)."""
    if not len(length):
        return np.zeros(0, dtype=np.int64)
    news = news.copy()
    news.sort_indices()  # the same set, the same order of summation: equal projections
    rng = np.random.default_rng(0)
    k1, k2 = news @ rng.random(news.shape[1]), news @ rng.random(news.shape[1])
    order = np.lexsort((length, slack, k2, k1))
    k1, k2, sl, ln = k1[order], k2[order], slack[order], length[order]
    new_set = np.ones(len(order), dtype=bool)
    new_set[1:] = (k1[1:] != k1[:-1]) | (k2[1:] != k2[:-1])
    set_id = np.cumsum(new_set) - 1
    first = new_set.copy()
    first[1:] |= sl[1:] != sl[:-1]
    plain_min = np.full(set_id[-1] + 1, np.inf)
    np.minimum.at(plain_min, set_id[~sl], ln[~sl])
    first &= ~(sl & (plain_min[set_id] <= 1.0))
    return np.sort(order[first])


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
