"""Building order: an open path from the start through every building, on Manhattan gaps.

Node 0 is the drone's start, nodes `1..n` the buildings; `D` is a symmetric integer matrix of Manhattan
gaps between the buildings' grown bounding rectangles (`building_distances`, a lower bound on the
lattice travel between them). A path `[0, b1, ..., bn]` costs `sum D[p[i], p[i+1]]`;
it ends anywhere. Solvers: nearest neighbour, simulated annealing (paper 4.3, schedule below), 2-opt
plus Or-opt local search, and OR-Tools' routing solver (guided local search) as the near-exact one.
"""

from __future__ import annotations

import math
import random

import numpy as np
from scipy import ndimage

from ..city import EMPTY

ORDERS = ("nn", "sa", "2opt", "ortools")

SA_ITERATIONS = 100_000
"""Simulated annealing: proposals tried at the base; `SA_ITERATIONS_PER_BUILDING` more per building."""
SA_ITERATIONS_PER_BUILDING = 100
SA_ACCEPT_START = 0.5
"""Probability of accepting the average uphill proposal at the first temperature."""
SA_FINAL_RATIO = 1e-3
"""Last temperature / first temperature; cooling is geometric in between."""
NEIGHBOURS = 12
"""Candidate list size of the 2-opt / Or-opt local search."""


def building_distances(grid: np.ndarray, start: tuple[int, int, int]) -> np.ndarray:
    """`(n + 1, n + 1)` int64 distances between the start and each building's standoff-1 ring.

    A building's ring is approximated by its footprint's bounding rectangle grown by one voxel, and the
    distance between two buildings is the gap between those rectangles (x gap + y gap; 0 when they
    overlap in both axes), from the start's voxel for the start (z ignored: rows are flown at both ends
    of a building, so the climb is part of the sweep). This is not the flown travel distance: it is the
    Manhattan distance between the rectangles' nearest points, which equals the lattice travel between
    the rings only when a straight (monotone) path between those points is free, and ignores where on
    the ring the sweep actually starts and ends. It never exceeds the lattice distance between the two
    rings (every ring voxel lies in its rectangle) and is cheap for thousands of buildings.
    """
    lo, hi = ring_rectangles(grid)
    lo = np.vstack([[start[0], start[1]], lo])
    hi = np.vstack([[start[0], start[1]], hi])
    gap = np.maximum(0, np.maximum(lo[:, None, :] - hi[None, :, :], lo[None, :, :] - hi[:, None, :]))
    return gap.sum(axis=2)


def ring_rectangles(grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per building, `(n, 2)` low and high xy corners (inclusive) of its footprint grown by one voxel."""
    n = int(grid.max()) + 1
    lo = np.zeros((n, 2), np.int64)
    hi = np.zeros((n, 2), np.int64)
    for b, sl in enumerate(ndimage.find_objects(grid.astype(np.int32) - EMPTY)):
        if sl is None:
            continue
        lo[b] = (sl[0].start - 1, sl[1].start - 1)
        hi[b] = (sl[0].stop, sl[1].stop)  # inclusive after growing by one
    return lo, hi


def path_cost(D: np.ndarray, path: list[int]) -> int:
    p = np.asarray(path)
    return int(D[p[:-1], p[1:]].sum())


def solve_order(D: np.ndarray, method: str, seed: int = 0, time_limit_s: float | None = None) -> list[int]:
    """Building ids (0-based) in visiting order, by `method` in `ORDERS`."""
    if method == "nn":
        path = nearest_neighbour(D)
    elif method == "sa":
        path = simulated_annealing(D, seed=seed)
    elif method == "2opt":
        path = local_search(D, nearest_neighbour(D))
    elif method == "ortools":
        path = ortools_path(D, time_limit_s=time_limit_s)
    else:
        raise ValueError(f"order must be one of {ORDERS}, got {method!r}")
    return [b - 1 for b in path[1:]]


def nearest_neighbour(D: np.ndarray) -> list[int]:
    """From the start, always the nearest unvisited building (lowest index on ties)."""
    n = len(D)
    left = np.ones(n, dtype=bool)
    left[0] = False
    path = [0]
    for _ in range(n - 1):
        row = np.where(left, D[path[-1]], np.iinfo(np.int64).max)
        nxt = int(np.argmin(row))
        path.append(nxt)
        left[nxt] = False
    return path


def simulated_annealing(D: np.ndarray, seed: int = 0, iterations: int | None = None,
                        neighbours: int = NEIGHBOURS) -> list[int]:
    """Simulated annealing over open paths (the paper's 4.3 names the method but no schedule; ours:).

    State: a path from the start, first the nearest-neighbour one. Proposal: a 2-opt move that joins a
    uniformly random node `a = p[i - 1]` to one of its `neighbours` nearest nodes `c` (uniform), by
    reversing the segment between them. Acceptance: Metropolis, `exp(-delta / T)`. Schedule: `T0` makes
    the mean uphill proposal from the initial path accepted with probability `SA_ACCEPT_START`; `T`
    falls geometrically, `T <- alpha T` after every proposal, to `SA_FINAL_RATIO * T0` after
    `SA_ITERATIONS + SA_ITERATIONS_PER_BUILDING * n` proposals. Returns the best path met;
    deterministic for a given seed.
    """
    rng = random.Random(seed)
    path = nearest_neighbour(D)
    n = len(path)
    if n < 4:
        return path
    iterations = iterations or SA_ITERATIONS + SA_ITERATIONS_PER_BUILDING * (n - 1)
    d = D.tolist()
    near = _candidates(D, neighbours)
    pos = [0] * n
    for q, v in enumerate(path):
        pos[v] = q

    def propose():
        """(delta, lo, hi) of reversing path[lo..hi], or None for a no-op."""
        i = rng.randrange(1, n)
        a, b = path[i - 1], path[i]
        c = near[a][rng.randrange(len(near[a]))]
        j = pos[c]
        if j > i:  # (a,b),(c,e) -> (a,c),(b,e)
            e = path[j + 1] if j + 1 < n else None
            dl = d[a][c] - d[a][b] + ((d[b][e] - d[c][e]) if e is not None else 0)
            return dl, i, j
        if j < i - 1:  # (c,f),(a,b) -> (c,a),(f,b)
            f = path[j + 1]
            return d[c][a] + d[f][b] - d[c][f] - d[a][b], j + 1, i - 1
        return None

    ups = []
    for _ in range(400):
        m = propose()
        if m is not None and m[0] > 0:
            ups.append(m[0])
    t0 = (sum(ups) / len(ups)) / -math.log(SA_ACCEPT_START) if ups else 1.0
    alpha = SA_FINAL_RATIO ** (1.0 / iterations)
    t = t0
    cost = path_cost(D, path)
    best, best_cost = path[:], cost
    for _ in range(iterations):
        t *= alpha
        m = propose()
        if m is None:
            continue
        dl, lo, hi = m
        if dl <= 0 or rng.random() < math.exp(-dl / t):
            path[lo:hi + 1] = path[lo:hi + 1][::-1]
            for q in range(lo, hi + 1):
                pos[path[q]] = q
            cost += dl
            if cost < best_cost:
                best, best_cost = path[:], cost
    return best


def _candidates(D: np.ndarray, k: int) -> list[list[int]]:
    """Each node's `k` nearest other nodes, nearest first (never node 0's own row for node 0)."""
    n = len(D)
    k = min(k, n - 1)
    return np.argsort(D + np.diag(np.full(n, np.iinfo(np.int32).max)), axis=1, kind="stable")[:, :k].tolist()


def local_search(D: np.ndarray, path: list[int], neighbours: int = NEIGHBOURS) -> list[int]:
    """2-opt and Or-opt (segments of 1 to 3 buildings moved, either way round) until neither improves.

    Moves are tried from candidate lists (each node's `neighbours` nearest nodes), first improvement.
    """
    path = list(path)
    n = len(path)
    if n < 3:
        return path
    d = D.tolist()
    near = _candidates(D, neighbours)
    pos = [0] * n
    for i, v in enumerate(path):
        pos[v] = i

    def cost_edge(i):  # cost of edge (path[i], path[i + 1]); 0 past the end
        return d[path[i]][path[i + 1]] if i + 1 < n else 0

    def reverse(i, j):
        path[i:j + 1] = path[i:j + 1][::-1]
        for q in range(i, j + 1):
            pos[path[q]] = q

    improved = True
    while improved:
        improved = False
        # --- 2-opt: new edge (path[i-1], c)
        for i in range(1, n):
            a, b = path[i - 1], path[i]
            dab = d[a][b]
            # reverse the whole tail: the path end is free
            if d[a][path[-1]] < dab and i < n - 1:
                reverse(i, n - 1)
                improved = True
                continue
            for c in near[a]:
                if d[a][c] >= dab:
                    break
                j = pos[c]
                if j > i:  # reverse i..j: edges (a,b),(c,e) -> (a,c),(b,e)
                    e_cost = cost_edge(j)
                    new = d[a][c] + (d[b][path[j + 1]] if j + 1 < n else 0)
                    if new < dab + e_cost:
                        reverse(i, j)
                        improved = True
                        break
                elif 0 < j < i - 1:  # reverse j+1..i-1: edges (c,f),(a,b) -> (c,a),(f,b)
                    f = path[j + 1]
                    if d[c][a] + d[f][b] < d[c][f] + dab:
                        reverse(j + 1, i - 1)
                        improved = True
                        break
                elif j == 0 and i > 1:  # c is the start: reverse 1..i-1
                    f = path[1]
                    if d[0][a] + d[f][b] < d[0][f] + dab:
                        reverse(1, i - 1)
                        improved = True
                        break
        # --- Or-opt: move path[i..i+L-1] into another edge, either way round
        for length in (1, 2, 3):
            i = 1
            while i + length - 1 < n:
                if _or_move(path, pos, d, near, i, length):
                    improved = True
                else:
                    i += 1
    return path


def _or_move(path: list[int], pos: list[int], d, near, i: int, length: int) -> bool:
    """Best Or-opt move of the segment `path[i:i + length]` into an edge next to a candidate of its
    ends (or onto the free end); apply it and return True when it shortens the path."""
    n = len(path)
    s, t = path[i], path[i + length - 1]
    prev = path[i - 1]
    nxt = path[i + length] if i + length < n else None
    gain = d[prev][s] + (d[t][nxt] - d[prev][nxt] if nxt is not None else 0)
    edges = set()
    for c in near[s] + near[t]:
        j = pos[c]
        for e in (j - 1, j):
            if e >= 0 and not (i - 1 <= e <= i + length - 1):
                edges.add(e)
    best, best_e, best_rev = 0, -1, False
    for e in edges:
        u = path[e]
        w = path[e + 1] if e + 1 < n else None
        base = d[u][w] if w is not None else 0
        for rev, (first, last) in ((False, (s, t)), (True, (t, s))):
            add = d[u][first] + (d[last][w] if w is not None else 0) - base
            if add - gain < best:
                best, best_e, best_rev = add - gain, e, rev
    if best_e < 0:
        return False
    seg = path[i:i + length]
    if best_rev:
        seg.reverse()
    del path[i:i + length]
    at = (best_e if best_e < i else best_e - length) + 1
    path[at:at] = seg
    for q, v in enumerate(path):
        pos[v] = q
    return True


def ortools_path(D: np.ndarray, time_limit_s: float | None = None) -> list[int]:
    """OR-Tools routing (Apache-2.0): a path from node 0 ending anywhere (a zero-cost dummy end node),
    started from our 2-opt/Or-opt path and improved by guided local search for `time_limit_s` seconds
    (default: 0.5 s plus 0.01 s per building, at most 30 s). Near-exact for a few hundred buildings;
    never worse than the path it starts from; our local search polishes its answer."""
    from ortools.constraint_solver import pywrapcp, routing_enums_pb2

    n = len(D)
    if n <= 2:
        return list(range(n))
    time_limit_s = time_limit_s if time_limit_s is not None else min(30.0, 0.5 + 0.01 * (n - 1))
    ext = np.zeros((n + 1, n + 1), dtype=np.int64)
    ext[:n, :n] = D
    manager = pywrapcp.RoutingIndexManager(n + 1, 1, [0], [n])
    routing = pywrapcp.RoutingModel(manager)
    transit = routing.RegisterTransitMatrix(ext.tolist())
    routing.SetArcCostEvaluatorOfAllVehicles(transit)
    params = pywrapcp.DefaultRoutingSearchParameters()
    params.first_solution_strategy = routing_enums_pb2.FirstSolutionStrategy.PATH_CHEAPEST_ARC
    params.local_search_metaheuristic = routing_enums_pb2.LocalSearchMetaheuristic.GUIDED_LOCAL_SEARCH
    params.time_limit.FromMilliseconds(int(time_limit_s * 1000))
    routing.CloseModelWithParameters(params)
    warm = local_search(D, nearest_neighbour(D))
    initial = routing.ReadAssignmentFromRoutes([warm[1:]], True)
    solution = routing.SolveFromAssignmentWithParameters(initial, params) if initial else None
    solution = solution or routing.SolveWithParameters(params)
    if solution is None:
        raise RuntimeError("OR-Tools found no building order")
    path, index = [], routing.Start(0)
    while not routing.IsEnd(index):
        path.append(manager.IndexToNode(index))
        index = solution.Value(routing.NextVar(index))
    return local_search(D, path)  # a final polish with our moves; usually a no-op
