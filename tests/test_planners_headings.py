"""Planners at 8 headings (issue 11, section 2): the view table against an independent ray march with the
contract's entry-face rule, 8-connected travel against Dijkstra, the lower bound against brute-force optima
at 4 and 8 headings, and the sweep on turned squares (legal steps, full coverage, diagonal legs)."""

import heapq
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import shapely
from shapely import affinity

from taichi_city.city import EMPTY, city_from_dict
from taichi_city.config import EnvConfig, inverse_directions
from taichi_city.planners import PlanInput, lower_bound, plan_route
from taichi_city.planners import lattice
from taichi_city.planners.lattice import first_bad_step, heading_vectors, route_length_m, shortest_path
from taichi_city.reference import march

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
from bench_walls import turned_square  # noqa: E402

F32 = np.float32


def config(headings: int, **kw) -> EnvConfig:
    return EnvConfig(headings=headings, **kw)


def tiny(size, buildings, cell=(1, 1), start=(0.5, 0.5, 0.5)):
    return city_from_dict({"name": "tiny", "size": list(size), "cell": list(cell), "start": list(start),
                           "buildings": buildings})


def box(lo, hi):
    return {"min": list(lo), "max": list(hi)}


def diamond(cx, cy, r, height):
    """A square footprint turned 45 degrees (its walls are 45 degree staircases on the grid)."""
    return {"footprint": [[cx + r, cy], [cx, cy + r], [cx - r, cy], [cx, cy - r]], "height": height}


VIEW_CITIES = {
    "staircase": lambda: tiny((9, 9, 3), [{"boxes": [box((3, 3, 0), (4, 4, 2)), box((4, 4, 0), (5, 5, 1)),
                                                     box((5, 5, 0), (6, 6, 2))]}, box((1, 6, 0), (2, 7, 1))]),
    "diamond": lambda: city_from_dict({"name": "d", "size": [16, 16, 4], "cell": [1, 2], "start": [0.5, 0.5, 0.5],
                                       "buildings": [diamond(8, 8, 5, 3)]}),
    "turned 30": lambda: city_from_dict({
        "name": "t", "size": [18, 18, 4], "cell": [1, 2], "start": [0.5, 0.5, 0.5],
        "buildings": [{"footprint": np.round(np.asarray(
            affinity.rotate(shapely.box(4, 5, 13, 11), 30).exterior.coords)[:-1], 4).tolist(), "height": 3}]}),
}


def marched_cell(grid, cells, p, d, inv, distance):
    """The contract's paper rule, independently: the reference's DDA, then the entry face (x then y) reached at
    the hit time by the plane-time formula whose neighbour is free and in the field."""
    t, v = march(grid, p, d, distance)
    if v is None or not F32(t) <= F32(distance):
        return -1
    o = [F32(c) + F32(0.5) for c in p]
    for a in (0, 1):
        if d[a] == 0:
            continue
        entry = v[a] if d[a] > 0 else v[a] + 1
        if (F32(entry) - o[a]) * inv[a] != F32(t):
            continue
        w = v.copy()
        w[a] -= 1 if d[a] > 0 else -1
        if 0 <= w[a] < grid.shape[a] and grid[tuple(w)] == EMPTY:
            face = a + (2 if d[a] > 0 else 0)
            base = cells.column_base[v[0], v[1], face]
            return int(cells.slot_cell[base + v[2]]) if base >= 0 else -1
    return -1


@pytest.mark.parametrize("name", list(VIEW_CITIES))
@pytest.mark.parametrize("headings", [4, 8])
def test_view_table_matches_a_ray_march(name, headings):
    city = VIEW_CITIES[name]()
    grid, cells = city.grid, city.cells
    table = lattice.build_view_table(grid, cells, EnvConfig().inspect_distance, headings)
    vec = heading_vectors(headings).astype(np.float64)
    d3 = np.concatenate([vec / np.linalg.norm(vec, axis=1, keepdims=True), np.zeros((headings, 1))], 1).astype(F32)
    inv = inverse_directions(d3)
    poses = np.array([(*v, y) for v in np.argwhere(grid == EMPTY) for y in range(headings)])
    want = np.array([marched_cell(grid, cells, p[:3], d3[p[3]], inv[p[3]], EnvConfig().inspect_distance)
                     for p in poses])
    got = table.cells_seen(poses)
    np.testing.assert_array_equal(got, want)
    if headings == 8:
        assert (want[poses[:, 3] % 2 == 1] >= 0).any()  # diagonal yaws do see cells


def test_view_table_matches_the_reference_env_at_8_headings():
    from taichi_city.reference import ReferenceEnv

    city = VIEW_CITIES["diamond"]()
    ref = ReferenceEnv(city, 1, config(8, one_building=False))
    table = PlanInput.build(city, config(8)).table
    for v in np.argwhere(ref.grid == EMPTY):
        for yaw in range(8):
            s = {"pos": v.copy(), "yaw": yaw, "inspected": np.zeros(ref.n_cells, bool), "current": -1}
            cell = ref._cell_in_view(s)
            assert table.cells_seen(np.array([(*v, yaw)]))[0] == (-1 if cell is None else cell), (v, yaw)


# ------------------------------------------------------------------------------------------ travel


def dijkstra_length(free, a, b):
    dist, heap = {a: 0.0}, [(0.0, a)]
    steps = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1),
             (1, 1, 0), (1, -1, 0), (-1, 1, 0), (-1, -1, 0)]
    while heap:
        d, v = heapq.heappop(heap)
        if v == b:
            return d
        if d > dist[v]:
            continue
        for dx, dy, dz in steps:
            w = (v[0] + dx, v[1] + dy, v[2] + dz)
            if not all(0 <= w[i] < free.shape[i] for i in range(3)) or not free[w]:
                continue
            if dx and dy and not (free[v[0] + dx, v[1], v[2]] and free[v[0], v[1] + dy, v[2]]):
                continue
            nd = d + (math.sqrt(2) if dx and dy else 1.0)
            if nd < dist.get(w, math.inf) - 1e-12:
                dist[w] = nd
                heapq.heappush(heap, (nd, w))
    return None


def test_8_connected_travel_is_exact(monkeypatch):
    monkeypatch.setattr(lattice, "WAVEFRONT_MARGIN", 1)  # force box growth
    rng = np.random.default_rng(0)
    for _ in range(60):
        free = rng.random((14, 14, 3)) > 0.35
        a, b = (tuple(int(v) for v in rng.integers(0, (14, 14, 3))) for _ in range(2))
        free[a] = free[b] = True
        path = shortest_path(free, a, b, 8)
        want = dijkstra_length(free, a, b)
        if path is None:
            assert want is None
            continue
        assert want is not None and abs(route_length_m(np.array([a, *path])) - want) < 1e-9, (a, b)
        steps = np.abs(np.diff(np.array([a, *path]), axis=0))
        assert (steps.max(axis=1) == 1).all() and not (steps[:, 2] & (steps[:, 0] | steps[:, 1])).any()
        assert all(free[v] for v in path)


# ------------------------------------------------------------------------------------------ lower bound


def brute_force_optimum(city, headings: int) -> float:
    """Exact shortest route length (m) that inspects every cell some reachable pose sees: Dijkstra over
    (pose, inspected set) with the env's actions at `headings` (body-frame moves, no corner cutting; turns
    free), the start pose's own view counted (a relaxation, like dropping the one-building rule)."""
    inp = PlanInput.build(city, config(headings))
    table, grid = inp.table, inp.grid
    free = grid == EMPTY
    vec = heading_vectors(headings)
    cell_of = {}
    for p, c in zip(np.column_stack([table.positions(), table.yaw]).tolist(), table.cell.tolist()):
        cell_of[tuple(p)] = c
    start_pose = inp.start_pose

    def seen(pose, mask):
        c = cell_of.get(pose)
        return mask | (1 << c) if c is not None else mask

    reach = lattice.reachable_free(grid, inp.city.start_voxel)
    targets = {c for p, c in cell_of.items() if reach[p[:3]]}
    full = sum(1 << c for c in targets)
    start = (start_pose, seen(start_pose, 0))
    dist, heap = {start: 0.0}, [(0.0, start)]
    while heap:
        d, (pose, mask) = heapq.heappop(heap)
        if d > dist[(pose, mask)] + 1e-12:
            continue
        if mask & full == full:
            return d
        for p, cost in env_actions(pose, free, vec, headings):
            state = (p, seen(p, mask))
            if d + cost < dist.get(state, math.inf) - 1e-12:
                dist[state] = d + cost
                heapq.heappush(heap, (d + cost, state))
    raise AssertionError("no route inspects every cell")


def env_actions(pose, free, vec, headings: int):
    """The poses one env action from `pose` with their path length: a turn either way (0 m), a body-frame
    move forward, back, left or right onto a free voxel without corner cutting (1 or sqrt(2) m), up or down."""
    x, y, z, w = pose
    out = [((x, y, z, (w + t) % headings), 0.0) for t in (1, -1)]
    fwd, left = vec[w], vec[(w + headings // 4) % headings]
    for dx, dy, dz in [(*fwd, 0), (*-fwd, 0), (*left, 0), (*-left, 0), (0, 0, 1), (0, 0, -1)]:
        q = (x + int(dx), y + int(dy), z + dz)
        if not all(0 <= q[i] < free.shape[i] for i in range(3)) or not free[q]:
            continue
        if dx and dy and not (free[x + dx, y, z] and free[x, y + dy, z]):
            continue
        out.append(((*q, w), math.sqrt(2) if dx and dy else 1.0))
    return out


BOUND_CITIES = {
    "one voxel": lambda: tiny((5, 5, 3), [box((2, 2, 0), (3, 3, 1))], start=(0.5, 2.5, 0.5)),
    "diagonal pair": lambda: tiny((6, 6, 3), [{"boxes": [box((2, 2, 0), (3, 3, 1)), box((3, 3, 0), (4, 4, 1))]}]),
    "two apart": lambda: tiny((8, 5, 3), [box((1, 2, 0), (2, 3, 1)), box((5, 2, 0), (7, 3, 1))],
                              cell=(2, 1), start=(0.5, 0.5, 0.5)),
    "two layers": lambda: tiny((5, 5, 3), [box((2, 2, 0), (3, 3, 2))], cell=(1, 2), start=(4.5, 4.5, 1.5)),
    "long wall": lambda: tiny((9, 4, 3), [box((1, 2, 0), (7, 3, 1))], cell=(2, 1), start=(0.5, 0.5, 0.5)),
}


@pytest.mark.parametrize("headings", [4, 8])
@pytest.mark.parametrize("name", list(BOUND_CITIES))
def test_lower_bound_below_brute_force_optimum(name, headings):
    city = BOUND_CITIES[name]()
    assert city.cells.n <= 14
    inp = PlanInput.build(city, config(headings))
    bound = lower_bound(inp)
    best = brute_force_optimum(city, headings)
    plan = plan_route(city, "nn", inp=inp)
    assert plan.coverage == 1.0
    assert bound.total_m <= best + 1e-9 <= plan.path_length_m + 2e-9, (bound, best, plan.path_length_m)
    assert bound.total_m > 0


# ------------------------------------------------------------------------------------------ sweep


@pytest.fixture(scope="module")
def squares():
    out = {}
    for angle in (0.0, 22.5, 45.0):
        city = turned_square(angle)
        for h in (4, 8):
            inp = PlanInput.build(city, config(h), grid=city.grid)
            out[angle, h] = (inp, plan_route(city, "2opt", inp=inp))
    return out


@pytest.mark.parametrize("angle", [0.0, 22.5, 45.0])
def test_sweep_at_8_headings_is_legal_and_complete(squares, angle):
    inp, plan = squares[angle, 8]
    assert plan.coverage == 1.0 and not plan.unreachable
    assert first_bad_step(inp.grid == EMPTY, plan.poses, 8) is None
    assert tuple(plan.poses[0]) == inp.start_pose
    assert isinstance(plan.path_length_m, float)
    assert lower_bound(inp).total_m <= plan.path_length_m


def test_turned_square_sweep_matches_the_aligned_one(squares):
    aligned, turned = squares[0.0, 8][1], squares[45.0, 8][1]
    assert abs(turned.path_length_m / aligned.path_length_m - 1) <= 0.05
    steps = np.abs(np.diff(turned.poses[:, :3], axis=0))
    diagonal = (steps[:, 0] == 1) & (steps[:, 1] == 1)
    assert diagonal.sum() > 0.5 * (steps[:, :2].max(axis=1) > 0).sum()  # legs along the 45 degree walls
    assert turned.path_length_m < 0.8 * squares[45.0, 4][1].path_length_m  # the H = 4 staircase


def test_four_headings_keep_todays_routes(squares):
    inp, plan = squares[0.0, 4]
    default = plan_route(inp.city, "2opt", inp=PlanInput.build(inp.city, grid=inp.city.grid))
    np.testing.assert_array_equal(plan.poses, default.poses)
    assert plan.path_length_m == 497.0 and plan.turns == 12  # the README's square_0deg row


def test_route_replays_in_the_reference_env_at_8_headings(squares):
    from taichi_city.reference import ReferenceEnv
    from taichi_city.routes import poses_to_actions

    inp, plan = squares[45.0, 8]
    ref = ReferenceEnv(inp.city, 1, config(8), building_order=plan.order)
    actions = poses_to_actions(inp.city, plan.poses, inp.grid, headings=8)
    done = False
    for action in actions:
        assert not done
        out = ref.step(np.array([action]))
        done = bool(out["terminated"][0])
    assert done and out["final"][0, 0] == 1.0


def test_plan_route_cli_at_8_headings_replays_in_the_env(tmp_path):
    """tools/plan_route.py --headings 8 on a diamond: the Taichi env's replay (its own view rule at 8
    headings) inspects every cell the numpy rule says, and the summary names the headings."""
    import json
    import subprocess

    city = VIEW_CITIES["diamond"]()
    path = tmp_path / "city.json"
    path.write_text(json.dumps(city.to_json()))
    out = tmp_path / "plan"
    run = subprocess.run([sys.executable, str(ROOT / "tools" / "plan_route.py"), "--city", str(path), "--out", str(out),
                          "--headings", "8", "--renderer", "none", "--report", str(out / "report.html")],
                         capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert run.returncode == 0, run.stderr
    assert (out / "report.html").stat().st_size > 0 and (out / "coverage.ply").exists()
    yaws = np.loadtxt(out / "route.csv", delimiter=",", skiprows=1, usecols=4)
    assert (yaws % 90 == 45).any()  # route.csv at 8 headings
    summary = json.loads((out / "summary.json").read_text())
    assert summary["headings"] == 8 and summary["coverage"] == 1.0
    assert summary["env_replay"]["coverage"] == 1.0 and summary["env_replay"]["collisions"] == 0
    assert abs(summary["env_replay"]["path_length_m"] - summary["path_length_m"]) < 1e-6
    assert summary["lower_bound_m"] <= summary["path_length_m"]


@pytest.mark.parametrize("angle", [22.5, 45.0])
def test_sweep_replays_in_the_taichi_env_step_for_step(squares, angle):
    """The Taichi env at 8 headings inspects each cell at the very route row the numpy replay says (the view
    table and `simulate_inspection` match the env)."""
    from taichi_city.env import InspectionEnv
    from taichi_city.routes import replay_route

    inp, plan = squares[angle, 8]
    env = InspectionEnv(inp.city, 1, config(8), building_order=plan.order)
    replay = replay_route(env, plan.poses)
    np.testing.assert_array_equal(replay.inspected_step, plan.inspected_step)
    assert replay.coverage == 1.0 and env.episode_stats(0)["collisions"] == 0
    assert abs(replay.path_length_m - plan.path_length_m) < 1e-6
    assert abs(env.episode_stats(0)["path_length_m"] - plan.path_length_m) < 1e-3
