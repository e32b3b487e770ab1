"""A provable lower bound on the path length of any route that inspects every facade cell.

Setting. A route is a walk `p_0, p_1, ..., p_T` of poses on the env's lattice from the start pose, with
H = `EnvConfig.headings` yaws (4 or 8). Its path length `L` is the sum of its moves' lengths: 1 m per
axis move (and per vertical move), sqrt(2) m per diagonal move (H = 8 only); turns cost nothing. So
every move costs at least 1 m, and `L >=` the number of moves. A cell is inspected when some pose of
the walk sees it under the env's rule (`lattice` module docstring). The bound ignores the one-building
restriction of the paper's 3.4 (it only adds constraints, so a bound without it holds with it) and
counts only voxels reachable from the start (a diagonal move needs both side voxels free, so the
voxels it reaches are 6-connected as well: reachability is the same at H = 4 and 8).

Definitions. A *view position* is a voxel from which, at some yaw, a cell is seen. For a view position
`p` let `c(p)` (1..H) be the number of cells seen from `p` over its H yaws; for a cell `e` let
`m(e) = max c(p)` over the view positions of `e`. Project the view positions onto the ground plane;
take the connected components of the projected columns (4-connected at H = 4, 8-connected at H = 8),
then merge any two components that hold view positions of one cell (union-find). The results are the
*parts*: each view position belongs to the part of its column, and every cell has all its view
positions in one part. `d(A, B)` is the planar lattice distance between the columns of parts `A` and
`B` in moves, ignoring buildings: Manhattan at H = 4, Chebyshev at H = 8 (a horizontal move changes
each coordinate by at most 1; a vertical move changes none). It is `>= 2` for two parts, since
neighbouring columns are in one component.

Theorem. `L >= V - s + W`, where
- `V = ceil(sum_e 1 / m(e))` over all cells,
- `s = 1` if the start voxel is a view position, else 0,
- `W` is the weight of a minimum spanning tree over the parts and the start (the start is a node of
  its own when its column is in no part, else it joins that part), with edge weights `d(A, B) - 1`.

Proof. Split the moves of the walk into (V) moves that end at a view position visited for the first
time, and (N) moves that end at a voxel that is no view position. The two sets are disjoint and every
move costs at least 1 m, so `L >= |V| + |N|`.
(V) Let `S` be the set of view positions the walk visits. For each cell `e` pick a pose of the walk
that sees it and call its position `q(e)`. A position sees at most `c(p)` cells, so
`|S| >= sum_{p in S} |q^-1(p)| / c(p) = sum_e 1 / c(q(e)) >= sum_e 1 / m(e)`, and as `|S|` is an
integer, `|S| >= V`. Every position of `S` except the start is first reached by a move: `|V| >= V - s`.
(N) Every part holds all view positions of some cell, so the walk visits every part. List the parts of
the view positions the walk visits in time order, merging repeats, with the start's node in front:
`g_0, g_1, ..., g_r`. Between the last visit of `g_i` before `g_{i+1}` and that first visit of
`g_{i+1}`, the walk meets no view position (it would belong to `g_i`, contradicting "last", or to
another part, contradicting "first"). That stretch makes at least `d(g_i, g_{i+1})` moves (the 3D
lattice distance is at least the planar one without buildings), and all but its last end at non-view
voxels: at least `d(g_i, g_{i+1}) - 1` moves of (N), in disjoint stretches of time. The edges
`(g_i, g_{i+1})` connect all parts and the start, so their total weight is at least the minimum
spanning tree's: `|N| >= W`. Adding (V) and (N) proves the theorem.

The MST is computed exactly with Mehlhorn's construction: a multi-source distance transform of the
plane (taxicab at H = 4, chessboard at H = 8: the graph distance of the 4- or 8-neighbour grid) from the
groups' columns, then the graph of neighbouring pixels (4- or 8-neighbours) that fall in different
parts' Voronoi regions, weight `dist(u) + 1 + dist(v)`; its MST has the weight of the MST of the
complete graph of part distances (Mehlhorn 1988, "A faster approximation algorithm for the Steiner
problem in graphs").

Where it is loose: within a group it charges nothing for climbing between rows (the layers between
two rows' view layers are view positions of already-seen cells), for passing corners of the same wall
twice, or for revisiting positions when two buildings share a view position (one-building rule). At
H = 8 it is much looser: a voxel next to a straight wall sees three cells (ahead and both diagonals),
so `V` counts a third of the positions a sweep passes, and diagonal moves are charged 1 m.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import minimum_spanning_tree

from .lattice import reachable_free


@dataclass(frozen=True)
class LowerBound:
    """The bound and its parts (see the module docstring)."""

    total_m: int
    view_term: int
    """`V - s`: moves that must reach a new view position."""
    transfer_term: int
    """`W`: moves between parts of view positions (MST)."""
    parts: int
    start_in_view: bool
    unreachable_cells: int
    """Cells with no view position reachable from the start; the bound covers the others."""
    seconds: float

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def lower_bound(inp) -> LowerBound:
    """The bound for a `PlanInput` (city, grid, cells, view table)."""
    t0 = time.perf_counter()
    grid, table, cells = inp.grid, inp.table, inp.cells
    h = table.headings
    start = inp.city.start_voxel
    reach = reachable_free(grid, start).ravel()
    lin = table.key // h
    keep = reach[lin]
    lin, cell = lin[keep], table.cell[keep]
    # c(p): entries per position (each yaw sees at most one cell); m(e): max c over the cell's positions
    uniq, inverse, counts = np.unique(lin, return_inverse=True, return_counts=True)
    c_entry = counts[inverse.reshape(-1)]
    m = np.zeros(cells.n, dtype=np.int64)
    np.maximum.at(m, cell, c_entry)
    covered = m > 0
    denominator = 840 if h == 8 else 12  # a multiple of every m: 1..8 (1..4)
    parts_of = int((denominator // m[covered]).sum())  # sum of 1/m in 1/denominator
    view_count = -(-parts_of // denominator)
    start_lin = (start[0] * grid.shape[1] + start[1]) * grid.shape[2] + start[2]
    start_in_view = bool(np.isin(start_lin, uniq))

    # groups: 4-connected components of the view positions' columns
    nx, ny, nz = grid.shape
    cols = np.zeros((nx, ny), dtype=bool)
    cols[uniq // (ny * nz), (uniq // nz) % ny] = True
    labels, n_components = ndimage.label(cols, structure=np.ones((3, 3)) if h == 8 else None)
    part = _merge_split_cells(labels[lin // (ny * nz), (lin // nz) % ny] - 1, cell, cells.n, n_components)
    n_parts = int(part.max()) + 1 if len(part) else 0
    sources = np.where(cols, part[labels - 1] + 1, 0)
    if not cols[start[0], start[1]]:
        sources[start[0], start[1]] = n_parts + 1
    n_terminals = int(sources.max())
    transfer = 0
    if n_terminals > 1:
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
        n_edges = tree.nnz
        transfer = int(round(tree.sum())) - n_edges
    view_term = view_count - int(start_in_view)
    return LowerBound(
        total_m=view_term + transfer,
        view_term=view_term,
        transfer_term=transfer,
        parts=n_parts,
        start_in_view=start_in_view,
        unreachable_cells=int((~covered).sum()),
        seconds=time.perf_counter() - t0,
    )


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
