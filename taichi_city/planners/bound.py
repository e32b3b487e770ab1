"""A provable lower bound on the path length of any route that inspects every facade cell.

Setting. A route is a walk `p_0, p_1, ..., p_T` of poses on the env's lattice from the start pose, with
H = `EnvConfig.headings` yaws (4 or 8). Its path length `L` is the sum of its moves' lengths: 1 m per
axis move (and per vertical move), sqrt(2) m per diagonal move (H = 8 only); turns cost nothing. So
every move costs at least 1 m, and `L >=` the number of moves. A cell is inspected when some pose of
the walk sees it under the env's rule (`lattice` module docstring). Turns are free, so a walk that
stands on a voxel may look along all H yaws: below, a position means a voxel and `cells(p)` the
distinct cells seen from voxel `p` over its H yaws (empty for a voxel that is no *view position*). The
bounds 1 and 3 ignore the one-building restriction of the paper's 3.4 (it only adds constraints, so a
bound without it holds with it), bound 2 uses it, and all count only voxels reachable from the start (a diagonal move needs both
side voxels free, so the voxels it reaches are 6-connected as well: reachability is the same at H = 4
and 8). `S_0 = cells(p_0)` is seen at the start; every bound below sums over the other reachable cells,
`E` ("the cells"). `F_t = cells(p_t) - (cells(p_0) | ... | cells(p_{t-1}))` are the cells first seen at
step `t >= 1`; they partition `E` for a walk that inspects every cell.

Parts and transfer moves (used by bounds 1, 2 and 3b). Project the view positions onto the ground
plane; take the connected components of the projected columns (4-connected at H = 4, 8-connected at
H = 8), then merge any two components that hold view positions of one cell (union-find). The results are
the *parts*: each view position belongs to the part of its column, and every cell has all its view
positions in one part. `d(A, B)` is the planar lattice distance between the columns of parts `A` and
`B` in moves, ignoring buildings: Manhattan at H = 4, Chebyshev at H = 8 (a horizontal move changes
each coordinate by at most 1; a vertical move changes none). It is `>= 2` for two parts, since
neighbouring columns are in one component. `W` is the weight of a minimum spanning tree over the parts
and the start (the start is a node of its own when its column is in no part, else it joins that part),
with edge weights `d(A, B) - 1`.
Lemma T. Every part holds all view positions of some cell, so the walk visits every part. List the
parts of the view positions the walk visits in time order, merging repeats, with the start's node in
front: `g_0, g_1, ..., g_r`. Between the last visit of `g_i` before `g_{i+1}` and that first visit of
`g_{i+1}` (the *stretch* `i`), the walk meets no view position (it would belong to `g_i`, contradicting
"last", or to another part, contradicting "first"). A stretch makes at least `d(g_i, g_{i+1})` moves
(the 3D lattice distance is at least the planar one without buildings), all but its last ending at
voxels that are no view position: at least `d(g_i, g_{i+1}) - 1` such *transfer moves*, in disjoint
stretches of time. The edges `(g_i, g_{i+1})` connect all parts and the start, so their total weight
is at least the minimum spanning tree's: the transfer moves number at least `W` and cost at least
`W` metres. They end at voxels that see nothing, so no cell is first seen at a transfer move.

1. Position count. For a view position `p` let `c(p) = |cells(p)|` (1..H); for a cell `e` let
`m(e) = max c(p)` over the view positions of `e`. Theorem: `L >= ceil(sum_{e in E} 1 / m(e)) + W`.
Proof. Split the moves into (V) moves that end at a view position visited for the first time and (N)
moves that end at a voxel that is no view position; disjoint, so `L >= |V| + |N|`, and `|N| >= W` by
Lemma T (transfer moves are moves of (N)). Let `S` be the view positions other than `p_0` the walk
visits; for each `e in E` pick a position `q(e) in S` that sees it (`p_0` does not). A position sees at
most `c(p)` cells, so `|S| >= sum_{p in S} |q^-1(p)| / c(p) = sum_e 1 / c(q(e)) >= sum_e 1 / m(e)`,
`|S|` is an integer, and each position of `S` is first reached by a move of (V).
(`view_term` is the first term, `position_bound_m` the sum.)

2. Packing over single moves. Let `w >= 0` be weights on the cells such that for every legal move
`p -> q`, the cells of `D(p -> q) = cells(q) - cells(p)` weigh at most the move's length. Theorem:
`L >= X_1 + W`, `X_1 = sum_{e in E} w(e)` (at H = 4 rounded up: every move is 1 m).
Proof. `F_t` is inside `D(p_{t-1} -> p_t)` (`p_{t-1}` was visited before `t`), so the cells first seen at
step `t` weigh at most `len_t`. Summed over the steps with `F_t` non-empty, which end at view
positions, those moves cost at least `X_1`; the transfer moves end at voxels that see nothing, so they
are other moves, of at least `W` metres (Lemma T). The weights are `planners.packing`'s (an LP over the
moves, solved by HiGHS, or its feasible ascent). `w(e) = 1 / m(e)` and `w(e) = 1 / nu_1(e)`, `nu_1(e)` the
largest `|D| / length` over the moves with `e in D`, are feasible, so the packing is never below them.
With the env's one-building rule (a cell counts only while its building is the first unfinished one of
the order) the constraint holds per move and building, less an allowance for the at most `buildings - 1`
positions where a building is finished (`planners.packing`, proof there; brute-force checked over every
order): `lower_bound` uses that form, so its `total_m` holds for routes under the env's rule (those the
planners and the env fly), and a route that counts every cell it sees in any order may fly less where a
street shows two facades at once (`position_bound_m` holds for it).
The packing also pairs a move into another row band with the move after it (two such moves cannot follow
each other when rows are 2 layers or more; constraints per pair, less one slack per building: `pairs=True`
of `planners.packing`, proof there), which `lower_bound` uses: a climb beside a staircase that shows two
new cells shares its metre with the next move.
(`packing_bound_m`.)

3. Windows (`k = window_moves`; off by default: on the bundled cities and the 45 degree square they do
not beat 2). A *window* is a stretch `p_u, ..., p_{u+j}` of a walk, `j >= 1` moves;
`New(w) = (cells(p_{u+1}) | ... | cells(p_{u+j})) - cells(p_u)`; its ratio is `|New(w)| / length(w)`.
Lemma P. Every integer `n >= k` is a sum of integers in `k .. 2k - 1` (take `k` while at least `2k`
remain). Lemma R. Let `omega(e)` be any number with `omega(e) >= ratio(w)` for every window `w` of a
family with `e in New(w)`. If the steps `1..T` of a walk are cut into windows of the family (each
window's steps in one piece), then `length of those windows >= sum_{e in E} 1 / omega(e)`. Proof: a
cell of `F_t` with `t` in window `w = (p_u .. p_{u+j})` is seen at `p_t` and not at `p_u` (`u < t`),
so `F_t` lies in `New(w)`; the cells first seen in `w` sum `1 / omega <= |New(w)| length(w) / |New(w)|`.
3a. Theorem: `L >= X_k = sum_{e in E} 1 / nu_k(e)` (rounded up at H = 4) with `nu_k(e)` any bound of
the ratios of the windows with `e in New` of `k .. 2k - 1` moves (anywhere) and of `1 .. k - 1` moves
from `p_0`. Proof: Lemma P cuts the whole walk into windows of `k .. 2k - 1` moves, or it is one window
of fewer moves from `p_0`; Lemma R. (`window_bound_m`; there is no `W`: the windows take every move.)
3b. Theorem: `L >= X'_k + W` with `nu'_k(e) >= nu_k(e)` that also bounds the windows of `1 .. k - 1`
moves that start at a free voxel that is no view position. Proof: remove the transfer moves (Lemma T);
the other moves form runs of consecutive steps, each starting at `p_0` or at a voxel of a stretch
before its last move (no view position). Lemma P cuts a run of at least `k` moves into windows of
`k .. 2k - 1` moves; a shorter run is one window of the second kind or from `p_0`. No cell is first
seen at a transfer move, so Lemma R applies to the windows, and the transfer moves add `W` metres.
(`window_transfer_bound_m`.)
How `nu_k` is bounded (`_Positions.window_ratio`). In a window let `pred(t)` be the latest earlier
index `s >= 0` of the window with `p_s` in the row band of `p_t` (band: layer // cell height, the rows
of `facades`), none when there is none. A cell of `New(w)` first seen in the window at `t` is not a cell
of `p_s` for any earlier `s`, so `|New(w)| <= sum_t |cells(p_t) - cells(p_pred(t))|` (`cells(p_t)` when
no pred). The move `t` is of one kind, each with a per-position maximum `gain[q]` over all moves into
`q = p_t` of that kind: horizontal along an axis or a diagonal (`pred = t - 1`: `|D(p_{t-1} -> q)|`;
legal moves only), vertical inside a band (`|D|`), vertical into another band with no pred (`c(q)`), or
with a pred reached by 0 or 1 horizontal moves since (then `p_pred` is a free voxel of `q`'s band in
`q`'s column or a planar neighbour: `max |cells(q) - cells(p)|` over those), more horizontal moves
(`c(q)`). For a window of `j` moves, every `p_t` lies within `j - 1` lattice moves of the position
`p_i` that sees `e`, so each kind's gain is at most its maximum over the positions within `j - 1`
moves of `p_i` (a dilation of the grid, buildings ignored: a superset). The kinds of a window's moves,
and so its bound `sum gains / length`, are set by its sequence of move kinds (axis, diagonal, up, down)
and the starting layer in the band; `_patterns` lists them all, and `nu_k(e)` is the largest over the
patterns of `j = k .. 2k - 1` moves and over the view positions `p_i` of `e`. The windows from `p_0`
are enumerated exactly (`start_walk_ratio`); a window of 3b that starts at a voxel seeing nothing has
a first move of gain `c(p_1)` and length at least 1 (kind `entry`, nonzero only where `p_1` has such a
neighbour).

4. Class changes (with the env's one-building rule). The moves of a walk are *credited* (some cell is first
inspected at the position they reach; the walk may turn there for free, so visiting a position inspects the
current building's cells it sees: at a position where a building is finished, the next one's as well) or
not. The packing over single moves bounds the credited moves (`X_1`, its allowance for the finishing
positions taken off); this bound counts the moves that are not credited instead of `W`. For a building
`b` let `S_b(p)` be the cells of `b` seen from voxel `p`, and the *classes* of `b` the connected parts of
its view positions (`S_b` not empty) under the legal moves `p -> q` with `S_b(p) != S_b(q)`: a move between
two classes never changes what of `b` is seen. `h_b` is the fewest classes of `b` that hold a view position
of every cell of `b` (that a reachable position sees), and `D(a, b)` the planar lattice distance between the view
columns of `a` and of `b` (Manhattan at H = 4, Chebyshev at H = 8; the start is a node with its own column).
Theorem: `L >= X_1 + sum_b (h_b - 1) + M`, `M` the weight of a minimum spanning tree over the buildings and
the start with edge weights `max(0, D - 1)`.
Proof. Let `I(b)` be the stretch of the walk from the position where the building before `b` in the walk's
order is finished (the start for the first) to the position where `b` is: within it `b` is current, and all
its cells are inspected at positions of `I(b)` (those seen from the start too: the start is in `I(b)` of the
first building, and a later one's cells are not inspected before it is current). The stretches share only their end
positions, so their moves are disjoint. In `I(b)` take the view positions of `b` in time order and their
classes: each class change between two consecutive ones costs at least one move that is not credited. If
the two are one move apart, that move does not change `S_b` (it would join the classes) and `S_b` of the
earlier one was inspected there (`b` current), so the move inspects nothing; if not, the moves in between
end at voxels that see nothing of `b`, while `b` alone is current. The walk meets at least `h_b` classes of
`b` in `I(b)`, so at least `h_b - 1` changes. Before the first view position of `b` in `I(b)`, the walk goes
from a view position of the building before (or the start) to it: at least `D - 1` moves that end at voxels
seeing nothing of `b`, none credited, and not among the changes. Summed along the walk's order, a path over
all buildings from the start, these are at least `M`.
`h_b` is the optimum of a small set cover (HiGHS's MILP, its dual bound rounded up, per building);
classes are compared exactly (the sorted cells of `b` per position). Where the packing is tight this is
the higher bound: beside the walls of a building, a wall's positions at one standoff along one pair of
rows meeting at their layers form a class, so a building needs about one class per wall and pair of rows
(every convex corner and every step of a wall costs a move per pair of rows), where `W` charges each corner
once. (`class_bound_m`.)

`total_m` is the best of those computed, in whole metres: at H = 4 all are integers; at H = 8 the
lengths of 2 and 3 are real and the best is rounded down (a lower bound stays one).

The MST is computed exactly with Mehlhorn's construction: a multi-source distance transform of the
plane (taxicab at H = 4, chessboard at H = 8: the graph distance of the 4- or 8-neighbour grid) from the
groups' columns, then the graph of neighbouring pixels (4- or 8-neighbours) that fall in different
parts' Voronoi regions, weight `dist(u) + 1 + dist(v)`; its MST has the weight of the MST of the
complete graph of part distances (Mehlhorn 1988, "A faster approximation algorithm for the Steiner
problem in graphs").

Where it is loose. Every bound here is local: it caps how many new cells a move or a short window can
show (the packing shares a move's length among its cells), and real windows show many: at H = 8 beside
an aligned wall, a voxel 2 out sees the cells 2 to each side and ahead (`x - 2, x, x + 2`), so a step
along the wall shows 3 cells its neighbour did not see, and a band crossing shows 3 (a real window of 3
moves shows 9 cells new to its start); climbing through bands of 2 layers really shows 1.5 cells per
metre. At H = 4 on a 45 degree staircase a position sees 2 faces and a zigzag between two bands really
shows 4 faces per 3 m. What the bound cannot see is that such windows leave work for later (revisits,
climbs between rows, corners), nor the moves within a part between its walls (only `W` counts moves
between parts).
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import minimum_spanning_tree

from .lattice import SQRT2, reachable_free

COVER_TIME_LIMIT_S = 2.0
"""HiGHS's time per building for bound 4's set cover; where it stops, its dual bound is used."""

WINDOW_MOVES = 2
"""`k` of the window bounds when asked for: windows of `k .. 2k - 1` moves (module docstring)."""

_GAINS = ("axis", "diagonal", "intra", "cross", "return0", "return1", "entry")
"""Gain kinds of a window's move (module docstring, "Window bound"); the columns of `_Positions.gain`."""


@dataclass(frozen=True)
class LowerBound:
    """The bound and its parts (see the module docstring)."""

    total_m: int
    """The best of the bounds below, in whole metres (rounded down at 8 headings, where it is a length)."""
    view_term: int
    """`ceil(sum 1 / m)` over the cells not seen at the start: moves that must reach a new view position."""
    transfer_term: int
    """`W`: moves between parts of view positions (MST)."""
    parts: int
    start_in_view: bool
    unreachable_cells: int
    """Cells with no view position reachable from the start; the bound covers the others."""
    seconds: float
    position_bound_m: float = 0.0
    """`view_term + W` (bound 1, the position count)."""
    packing_bound_m: float = 0.0
    """`X_1 + W` (the packing over single moves, with the env's one-building rule)."""
    window_bound_m: float = 0.0
    """`X_k` (the window bound over the whole walk; 0 when not computed)."""
    window_transfer_bound_m: float = 0.0
    """`X'_k + W` (the window bound beside the transfer moves; 0 when not computed)."""
    window_moves: int = 0
    """`k` of the window bounds, 0: not computed."""
    class_term: int = 0
    """`sum_b (h_b - 1)`: class changes within the buildings (bound 4)."""
    building_transfer_term: int = 0
    """`M`: moves between the buildings' view positions (bound 4, MST)."""
    class_bound_m: float = 0.0
    """`X_1 + sum_b (h_b - 1) + M` (bound 4: the packing over single moves and the moves it does not credit)."""

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def lower_bound(inp, window_moves: int = 0) -> LowerBound:
    """The bound for a `PlanInput` (city, grid, cells, view table): the best of the module docstring's
    bounds 1 and 2, and of 3 with windows of `window_moves .. 2 window_moves - 1` moves when that is not 0
    (`WINDOW_MOVES` is the tested choice; it costs 10 to 20 times bound 1's time)."""
    from .packing import packing_weights

    t0 = time.perf_counter()
    grid, table, cells = inp.grid, inp.table, inp.cells
    h = table.headings
    start = tuple(int(v) for v in inp.city.start_voxel)
    reach = reachable_free(grid, start, inp.allowed)  # a planner's flyable voxels only, when it has them
    pos = _Positions(table, reach, inp.city.cell[1])
    start_lin = (start[0] * grid.shape[1] + start[1]) * grid.shape[2] + start[2]
    start_index = pos.index(np.array([start_lin]))[0]
    start_in_view = bool(start_index >= 0)
    seen_at_start = np.zeros(cells.n, dtype=bool)
    if start_in_view:
        seen_at_start[pos.cells[start_index][pos.cells[start_index] >= 0]] = True

    # m(e): max distinct cells of one view position of e
    m = np.zeros(cells.n, dtype=np.int64)
    np.maximum.at(m, pos.entry_cell, pos.count[pos.entry_position])
    covered = m > 0
    todo = covered & ~seen_at_start
    view_term = _ceil(np.sum(1.0 / m[todo]))
    transfer, n_parts = _transfer(grid, table, pos, cells.n, start)
    packed, single, _ = packing_weights(inp, one_building=True, reach=reach, pairs=True)  # one flood fill for all
    class_term, building_transfer = _class_changes(pos, cells, start)
    bounds = {"position_bound_m": float(view_term + transfer),
              "packing_bound_m": float((_ceil(packed) if h == 4 else packed) + transfer),
              "class_bound_m": float((_ceil(single) if h == 4 else single) + class_term + building_transfer)}
    if window_moves > 0:
        nuk = np.maximum(pos.window_ratio(window_moves, entry=False, cells_n=cells.n),
                         pos.start_walk_ratio(start_lin, window_moves - 1, cells.n))
        nuk_entry = np.maximum(nuk, pos.window_ratio(window_moves, entry=True, cells_n=cells.n))
        xk, xk_entry = (float(np.sum(1.0 / nu[todo])) for nu in (nuk, nuk_entry))
        if h == 4:  # every move is 1 m: the moves counted are whole numbers
            xk, xk_entry = _ceil(xk), _ceil(xk_entry)
        bounds.update(window_bound_m=float(xk), window_transfer_bound_m=float(xk_entry + transfer))
    exact = {"position_bound_m"} if h == 8 else set(bounds)  # whole numbers of moves
    best = max(int(v) if k in exact else math.floor(v - 1e-9) for k, v in bounds.items())
    return LowerBound(
        total_m=int(best),
        view_term=view_term,
        transfer_term=transfer,
        parts=n_parts,
        start_in_view=start_in_view,
        unreachable_cells=int((~covered).sum()),
        seconds=time.perf_counter() - t0,
        window_moves=window_moves,
        class_term=class_term,
        building_transfer_term=building_transfer,
        **bounds,
    )


def _ceil(x: float) -> int:
    """Ceiling of a float sum of fractions, rounding errors of the sum forgiven towards the lower side."""
    return int(math.ceil(x - 1e-6)) if x > 0 else 0


class _Positions:
    """The reachable view positions, their distinct cells, and the gains of the moves into them."""

    def __init__(self, table, reach: np.ndarray, cell_h: int):
        self.shape = reach.shape
        self.headings = table.headings
        self.cell_h = int(cell_h)
        self.reach = reach
        lin = table.key // table.headings
        keep = reach.ravel()[lin]
        lin, cell = lin[keep], table.cell[keep].astype(np.int64)
        pairs = np.unique(np.stack([lin, cell], axis=1), axis=0)  # distinct (position, cell)
        self.lin, first, self.count = np.unique(pairs[:, 0], return_index=True, return_counts=True)
        width = int(self.count.max()) if len(self.count) else 1
        self.cells = np.full((len(self.lin), width), -1, dtype=np.int64)
        slot = np.arange(len(pairs)) - np.repeat(first, self.count)
        self.entry_position = np.repeat(np.arange(len(self.lin)), self.count)
        self.entry_cell = pairs[:, 1]
        self.cells[self.entry_position, slot] = self.entry_cell
        nx, ny, nz = self.shape
        self.xyz = np.stack([self.lin // (ny * nz), (self.lin // nz) % ny, self.lin % nz], axis=1)
        self._gain = None
        self._dilated: dict[int, np.ndarray] = {}

    def index(self, lin: np.ndarray) -> np.ndarray:
        """Index of each linear voxel among the view positions, -1 for a voxel that is none."""
        at = np.searchsorted(self.lin, lin)
        at_c = np.minimum(at, max(len(self.lin) - 1, 0))
        hit = (at < len(self.lin)) & (self.lin[at_c] == lin) if len(self.lin) else np.zeros(len(lin), bool)
        return np.where(hit, at_c, -1)

    def _shifted(self, offset) -> tuple[np.ndarray, np.ndarray]:
        """For every view position q: whether `q + offset` is a free reachable voxel, and its view index."""
        p = self.xyz + np.asarray(offset, dtype=np.int64)
        inside = ((p >= 0) & (p < np.asarray(self.shape))).all(axis=1)
        pc = np.where(inside[:, None], p, 0)
        free = inside & self.reach[pc[:, 0], pc[:, 1], pc[:, 2]]
        nx, ny, nz = self.shape
        idx = self.index((pc[:, 0] * ny + pc[:, 1]) * nz + pc[:, 2])
        return free, np.where(free, idx, -1)

    def _new(self, other: np.ndarray) -> np.ndarray:
        """Bool `(n, width)`: which cells of each view position are not cells of position `other` (-1: none)."""
        theirs = np.where((other >= 0)[:, None], self.cells[np.maximum(other, 0)], -1)
        mine = self.cells
        dup = (mine[:, :, None] == theirs[:, None, :]).any(axis=2)
        return (mine >= 0) & ~dup

    def moves(self):
        """Every legal move `p -> q` into a view position q: (offset q - p, length m, free p, view index of p)."""
        vecs = [(1, 0), (0, 1), (-1, 0), (0, -1)]
        if self.headings == 8:
            vecs += [(1, 1), (-1, 1), (-1, -1), (1, -1)]
        for dx, dy in vecs:
            free, other = self._shifted((-dx, -dy, 0))
            if dx and dy:  # both side voxels of p free (no corner cutting)
                free &= self._shifted((-dx, 0, 0))[0] & self._shifted((0, -dy, 0))[0]
                other = np.where(free, other, -1)
            yield (dx, dy, 0), (SQRT2 if dx and dy else 1.0), free, other
        for dz in (1, -1):
            free, other = self._shifted((0, 0, -dz))
            yield (0, 0, dz), 1.0, free, other

    @property
    def gain(self) -> np.ndarray:
        """`(n, 7)` per view position q, the most new cells of a window move into q, per `_GAINS` kind."""
        if self._gain is not None:
            return self._gain
        n = len(self.lin)
        g = np.zeros((n, len(_GAINS)), dtype=np.int64)
        ch = self.cell_h
        z = self.xyz[:, 2]
        for (dx, dy, dz), length, free, other in self.moves():
            new = (self._new(other) & free[:, None]).sum(axis=1)
            if dz:
                same_band = (z - dz) // ch == z // ch
                g[:, 2] = np.maximum(g[:, 2], np.where(same_band, new, 0))
            else:
                col = 1 if dx and dy else 0
                g[:, col] = np.maximum(g[:, col], new)
            g[:, 6] = np.maximum(g[:, 6], np.where(free & (other < 0), self.count, 0))  # from a non-view voxel
        g[:, 3] = self.count
        planar = [(0, 0), (1, 0), (0, 1), (-1, 0), (0, -1)]
        if self.headings == 8:
            planar += [(1, 1), (-1, 1), (-1, -1), (1, -1)]
        for dx, dy in planar:
            for dz in range(-(ch - 1), ch):
                if (dx, dy, dz) == (0, 0, 0):
                    continue
                free, other = self._shifted((dx, dy, dz))
                free &= (z + dz) // ch == z // ch
                new = (self._new(other) & free[:, None]).sum(axis=1)
                if dx == 0 and dy == 0:
                    g[:, 4] = np.maximum(g[:, 4], new)
                g[:, 5] = np.maximum(g[:, 5], new)
        self._gain = g
        return g

    def dilated_gain(self, radius: int) -> np.ndarray:
        """`gain`, each kind maximised over the view positions within `radius` lattice moves (ignoring
        buildings: a superset of where a walk can be). Grown one move at a time and kept per radius."""
        g = self.gain
        if radius == 0 or not len(g):
            return g
        if radius in self._dilated:
            return self._dilated[radius]
        lo = np.maximum(self.xyz.min(axis=0) - radius, 0)
        hi = np.minimum(self.xyz.max(axis=0) + radius + 1, self.shape)
        box = np.zeros((len(_GAINS), *(hi - lo)), dtype=np.uint8)
        local = self.xyz - lo
        box[:, local[:, 0], local[:, 1], local[:, 2]] = np.minimum(g, 255).T
        steps = [(1, 0, 0), (0, 1, 0), (0, 0, 1)]
        if self.headings == 8:
            steps += [(1, 1, 0), (1, -1, 0)]
        for r in range(1, radius + 1):
            grown = box.copy()
            for step in steps:
                for sign in (1, -1):
                    dst, src = _slices(tuple(sign * s for s in step), box.shape[1:])
                    np.maximum(grown[(slice(None), *dst)], box[(slice(None), *src)], out=grown[(slice(None), *dst)])
            box = grown
            self._dilated.setdefault(r, box[:, local[:, 0], local[:, 1], local[:, 2]].T.astype(np.int64))
        return self._dilated[radius]

    def window_ratio(self, k: int, entry: bool, cells_n: int) -> np.ndarray:
        """Per cell, an upper bound on |New(w)| / length(w) over the windows w that show it newly:
        windows of `k .. 2k - 1` moves (`entry` False), or of `1 .. k - 1` moves from a free voxel
        that is no view position (`entry` True)."""
        nu = np.zeros(cells_n)
        lengths = range(1, k) if entry else range(k, 2 * k)
        per_position = np.zeros(len(self.lin))
        for j in lengths:
            coef, length = _patterns(j, self.cell_h, self.headings == 8, entry)
            if not len(coef):
                continue
            g = self.dilated_gain(j - 1).astype(np.float64)
            for lo in range(0, len(g), 65536):
                best = ((g[lo:lo + 65536] @ coef.T) / length).max(axis=1)
                np.maximum(per_position[lo:lo + 65536], best, out=per_position[lo:lo + 65536])
        np.maximum.at(nu, self.entry_cell, per_position[self.entry_position])
        return nu

    def start_walk_ratio(self, start_lin: int, max_moves: int, cells_n: int) -> np.ndarray:
        """Per cell, the most |New(w)| / length(w) over the walks w of 1 .. `max_moves` moves from the start
        that show it newly (exact enumeration)."""
        nu = np.zeros(cells_n)
        if max_moves < 1:
            return nu
        nx, ny, nz = self.shape
        start = (start_lin // (ny * nz), (start_lin // nz) % ny, start_lin % nz)
        base = set(self._cells_at(start))
        vecs = [(1, 0, 0), (0, 1, 0), (-1, 0, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]
        if self.headings == 8:
            vecs += [(1, 1, 0), (-1, 1, 0), (-1, -1, 0), (1, -1, 0)]

        def free(v):
            return all(0 <= v[a] < self.shape[a] for a in range(3)) and bool(self.reach[v])

        frontier = [(start, frozenset(), 0.0)]
        for _ in range(max_moves):
            grown = []
            for p, seen, length in frontier:
                for d in vecs:
                    q = (p[0] + d[0], p[1] + d[1], p[2] + d[2])
                    if not free(q) or (d[0] and d[1] and not (free((q[0], p[1], p[2])) and free((p[0], q[1], p[2])))):
                        continue
                    new = seen | (set(self._cells_at(q)) - base)
                    total = length + (SQRT2 if d[0] and d[1] else 1.0)
                    for e in new:
                        nu[e] = max(nu[e], len(new) / total)
                    grown.append((q, frozenset(new), total))
            frontier = grown
        return nu

    def _cells_at(self, v) -> list[int]:
        nx, ny, nz = self.shape
        i = self.index(np.array([(v[0] * ny + v[1]) * nz + v[2]]))[0]
        return [int(c) for c in self.cells[i] if c >= 0] if i >= 0 else []


def _slices(shift, shape):
    """Slices `dst, src` with `dst = src + shift` inside `shape`."""
    dst = tuple(slice(max(s, 0), n + min(s, 0)) for s, n in zip(shift, shape))
    src = tuple(slice(max(-s, 0), n + min(-s, 0)) for s, n in zip(shift, shape))
    return dst, src


def _patterns(moves: int, cell_h: int, diagonal: bool, entry: bool) -> tuple[np.ndarray, np.ndarray]:
    """The gain kinds and length of every sequence of `moves` move kinds (axis, diagonal, up, down) from
    every layer of a row band (module docstring): `(coef (p, 7), length (p,))`, duplicates removed.
    `entry`: the walk starts at a voxel that sees nothing, and its first move is an `entry` of 1 m."""
    kinds = ("a", "d", "u", "n") if diagonal else ("a", "u", "n")
    out = set()
    for offset in range(cell_h):
        for seq in itertools.product(kinds, repeat=moves):
            coef = [0] * len(_GAINS)
            band, layer, horizontal, length = 0, offset, 0, 0.0
            last = {} if entry else {0: 0}
            for t, move in enumerate(seq):
                if move in "ad":
                    horizontal += 1
                    length += SQRT2 if move == "d" else 1.0
                    kind = "axis" if move == "a" else "diagonal"
                else:
                    length += 1.0
                    layer += 1 if move == "u" else -1
                    if 0 <= layer < cell_h:
                        kind = "intra"
                    else:
                        band += 1 if move == "u" else -1
                        layer %= cell_h
                        since = horizontal - last[band] if band in last else None
                        kind = "cross" if since is None or since > 1 else ("return0", "return1")[since]
                if entry and t == 0:
                    kind, length = "entry", 1.0
                coef[_GAINS.index(kind)] += 1
                last[band] = horizontal
            out.add((tuple(coef), round(length, 9)))
    if not out:
        return np.zeros((0, len(_GAINS))), np.zeros(0)
    coef = np.array([c for c, _ in sorted(out)], dtype=np.float64)
    length = np.array([ln for _, ln in sorted(out)], dtype=np.float64)
    return coef, length


def _transfer(grid, table, pos: _Positions, n_cells: int, start) -> tuple[int, int]:
    """`W` and the number of parts (module docstring)."""
    h = table.headings
    uniq = pos.lin
    if len(uniq) == 0:  # no reachable pose sees a cell (a safety radius wider than the inspect distance)
        return 0, 0
    lin, cell = uniq[pos.entry_position], pos.entry_cell
    nx, ny, nz = grid.shape
    cols = np.zeros((nx, ny), dtype=bool)
    cols[uniq // (ny * nz), (uniq // nz) % ny] = True
    labels, n_components = ndimage.label(cols, structure=np.ones((3, 3)) if h == 8 else None)
    part = _merge_split_cells(labels[lin // (ny * nz), (lin // nz) % ny] - 1, cell, n_cells, n_components)
    n_parts = int(part.max()) + 1 if len(part) else 0
    sources = np.where(cols, part[labels - 1] + 1, 0)
    if not cols[start[0], start[1]]:
        sources[start[0], start[1]] = n_parts + 1
    return _spanning_moves(sources, h), n_parts


def _spanning_moves(sources: np.ndarray, h: int) -> int:
    """Weight of a minimum spanning tree over the groups of columns `sources` (`(nx, ny)`, group id + 1, 0
    for none), edge weights the planar lattice distance less 1 (Mehlhorn's construction, module docstring)."""
    n_terminals = int(sources.max())
    if n_terminals <= 1:
        return 0
    metric = "chessboard" if h == 8 else "taxicab"
    dist, (ix, iy) = ndimage.distance_transform_cdt(sources == 0, metric=metric, return_indices=True)
    region = sources[ix, iy]
    pairs, weights = [], []
    neighbours = [(region[:-1], region[1:], dist[:-1], dist[1:]),
                  (region[:, :-1], region[:, 1:], dist[:, :-1], dist[:, 1:])]
    if h == 8:
        neighbours += [(region[:-1, :-1], region[1:, 1:], dist[:-1, :-1], dist[1:, 1:]),
                       (region[:-1, 1:], region[1:, :-1], dist[:-1, 1:], dist[1:, :-1])]
    for a, b, da, db in neighbours:
        diff = a != b
        pairs.append(np.stack([a[diff], b[diff]], axis=1))
        weights.append(da[diff] + db[diff] + 1)
    pairs, weights = np.concatenate(pairs) - 1, np.concatenate(weights).astype(np.int64)
    lo, hi = pairs.min(axis=1), pairs.max(axis=1)
    key = lo * n_terminals + hi
    order = np.lexsort((weights, key))
    key, weights = key[order], weights[order]
    first = np.r_[True, key[1:] != key[:-1]]
    key, weights = key[first], weights[first]
    graph = coo_matrix((weights.astype(np.float64), (key // n_terminals, key % n_terminals)),
                       shape=(n_terminals, n_terminals)).tocsr()
    tree = minimum_spanning_tree(graph)
    return int(round(tree.sum())) - tree.nnz


def _class_changes(pos: _Positions, cells, start) -> tuple[int, int]:
    """`(sum_b (h_b - 1), M)` of bound 4 (module docstring)."""
    from scipy.sparse.csgraph import connected_components

    if not len(pos.lin):
        return 0, 0
    n_b = cells.n_buildings
    building = cells.building[pos.entry_cell].astype(np.int64)
    # one node per (view position, building): its cells of that building, sorted, as a padded row
    order = np.lexsort((pos.entry_cell, building, pos.entry_position))
    entry_pos, entry_cell, entry_b = pos.entry_position[order], pos.entry_cell[order], building[order]
    node_key, first, node = np.unique(entry_pos * n_b + entry_b, return_index=True, return_inverse=True)
    node = node.reshape(-1)
    rank = np.arange(len(node)) - first[node]
    rows = np.full((len(node_key), int(rank.max()) + 1), -1, dtype=np.int64)
    rows[node, rank] = entry_cell
    node_pos, node_b = node_key // n_b, node_key % n_b
    # the moves that change what of its building a node sees join the node's class
    vecs = [(1, 0, 0), (0, 1, 0), (0, 0, 1)] + ([(1, 1, 0), (1, -1, 0)] if pos.headings == 8 else [])
    xyz = pos.xyz[node_pos]
    shape = np.asarray(pos.shape)
    nx, ny, nz = pos.shape
    a_all, b_all = [], []
    for v in vecs:
        q = xyz + np.asarray(v)
        inside = ((q >= 0) & (q < shape)).all(axis=1)
        qc = np.where(inside[:, None], q, 0)
        j = pos.index((qc[:, 0] * ny + qc[:, 1]) * nz + qc[:, 2])
        ok = inside & (j >= 0)
        if v[0] and v[1]:  # a diagonal move needs both side voxels free
            for side in ((v[0], 0, 0), (0, v[1], 0)):
                sv = np.clip(xyz + np.asarray(side), 0, shape - 1)
                ok &= pos.reach[sv[:, 0], sv[:, 1], sv[:, 2]]
        key = np.where(ok, j, 0) * n_b + node_b
        at = np.minimum(np.searchsorted(node_key, key), len(node_key) - 1)
        ok &= node_key[at] == key
        ok &= (rows != rows[at]).any(axis=1)
        a_all.append(np.flatnonzero(ok))
        b_all.append(at[ok])
    a, b = np.concatenate(a_all), np.concatenate(b_all)
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(len(node_key), len(node_key)))
    _, cls = connected_components(graph, directed=False)
    # per building, the classes holding a view position of each of its cells: a set cover
    pairs = np.unique(np.stack([entry_cell, cls[node]], axis=1), axis=0)
    by_b = cells.building[pairs[:, 0]]
    order = np.argsort(by_b, kind="stable")
    pairs, by_b = pairs[order], by_b[order]
    bounds = np.searchsorted(by_b, np.arange(n_b + 1))
    changes = 0
    for k in range(n_b):
        lo, hi = bounds[k], bounds[k + 1]
        if hi > lo:
            changes += _fewest_classes(pairs[lo:hi, 0], pairs[lo:hi, 1]) - 1
    # the buildings' view columns (buildings sharing a column are one group) and the start: M
    col = xyz[:, 0] * ny + xyz[:, 1]
    groups = _union(node_b, col, n_b)
    sources = np.zeros((nx, ny), dtype=np.int64)
    _, label = np.unique(groups[node_b], return_inverse=True)
    sources.ravel()[col] = label.reshape(-1) + 1
    if not sources[start[0], start[1]]:
        sources[start[0], start[1]] = int(sources.max()) + 1
    return changes, _spanning_moves(sources, pos.headings)


def _fewest_classes(cell: np.ndarray, cls: np.ndarray) -> int:
    """The fewest classes holding every cell (pairs `(cell, class)`, each cell with one at least): the
    set cover's MILP by HiGHS, its dual bound rounded up (a lower bound even when the time limit stops it)."""
    from scipy.optimize import Bounds, LinearConstraint, milp

    _, c = np.unique(cell, return_inverse=True)
    _, k = np.unique(cls, return_inverse=True)
    c, k = c.reshape(-1), k.reshape(-1)
    n_c, n_k = int(c.max()) + 1, int(k.max()) + 1
    if n_k == 1:
        return 1
    cover = coo_matrix((np.ones(len(c)), (c, k)), shape=(n_c, n_k)).tocsr()
    res = milp(np.ones(n_k), constraints=LinearConstraint(cover, lb=1.0), integrality=np.ones(n_k),
               bounds=Bounds(0, 1), options={"time_limit": COVER_TIME_LIMIT_S})
    dual = getattr(res, "mip_dual_bound", None)
    if dual is None or not np.isfinite(dual):
        return 1
    return max(1, _ceil(float(dual)))


def _union(node_b: np.ndarray, col: np.ndarray, n_b: int) -> np.ndarray:
    """Per building, a group id: buildings that share a view column are in one group."""
    from scipy.sparse.csgraph import connected_components

    order = np.lexsort((node_b, col))
    c, b = col[order], node_b[order]
    same = c[1:] == c[:-1]
    graph = coo_matrix((np.ones(int(same.sum())), (b[:-1][same], b[1:][same])), shape=(n_b, n_b))
    return connected_components(graph, directed=False)[1]


def _merge_split_cells(component: np.ndarray, cell: np.ndarray, n_cells: int, n_components: int) -> np.ndarray:
    """Per component, its part: components that hold view positions of one cell are merged."""
    from scipy.sparse.csgraph import connected_components

    lowest = np.full(n_cells, n_components, dtype=np.int64)
    np.minimum.at(lowest, cell, component)
    other = lowest[cell]
    split = other != component
    graph = coo_matrix((np.ones(int(split.sum())), (component[split], other[split])),
                       shape=(n_components, n_components))
    _, part = connected_components(graph, directed=False)
    return part
