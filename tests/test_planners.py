"""Classical planners: the view table against the reference env, the lower bound against brute force,
orders against exhaustive search, and full-coverage routes on generated cities (numpy rule, reference
env, and the Taichi env), plus CLI smoke runs."""

import itertools
import json
import subprocess
import sys
from collections import deque
from pathlib import Path

import numpy as np
import pytest

from taichi_city.city import EMPTY, city_from_dict
from taichi_city.citygen import LayoutParams, generate_city
from taichi_city.config import EnvConfig
from taichi_city.planners import ORDERS, PlanInput, lower_bound, plan_route, solve_order
from taichi_city.planners.order import path_cost
from taichi_city.reference import ReferenceEnv
from taichi_city.routes import poses_to_actions

ROOT = Path(__file__).resolve().parents[1]


def tiny(size, buildings, cell=(1, 2), start=(0.5, 0.5, 0.5)):
    return city_from_dict({"name": "tiny", "size": list(size), "cell": list(cell), "start": list(start),
                           "buildings": buildings})


def box(lo, hi):
    return {"min": list(lo), "max": list(hi)}


TINY = {
    "one box": tiny((6, 6, 3), [box((2, 2, 0), (3, 3, 2))]),
    "two rows of cells": tiny((5, 5, 3), [box((2, 2, 0), (3, 3, 2))], cell=(1, 1)),
    "2 m street": tiny((7, 5, 3), [box((1, 2, 0), (2, 3, 2)), box((4, 2, 0), (5, 3, 2))]),
    "L": tiny((7, 7, 3), [{"boxes": [box((2, 2, 0), (4, 3, 2)), box((2, 3, 0), (3, 4, 2))]}]),
}


def generated(**kw):
    return city_from_dict(generate_city(LayoutParams(**kw)))


CITIES = {
    "boxes": lambda: generated(n_buildings=5, size=(44, 44, 12), width=(3, 7), depth=(3, 7), height=(8, 8),
                               margin=3, seed=1),
    "mixed heights": lambda: generated(n_buildings=5, size=(44, 44, 16), width=(2, 7), depth=(2, 7),
                                       height=(1, 13), margin=3, seed=2),
    "L U courtyard": lambda: generated(n_buildings=4, size=(48, 48, 12), width=(5, 9), depth=(5, 9),
                                       height=(3, 9), shapes=("L", "U", "courtyard"), margin=3, seed=3),
    "3 m street grid": lambda: generated(n_buildings=8, size=(50, 50, 12), style="grid", block=10, street=3,
                                         width=(4, 10), depth=(4, 10), height=(2, 10), gap=1, margin=3, seed=4),
    "footprint with a hole": lambda: city_from_dict({
        "name": "courtyard", "size": [30, 30, 10], "cell": [1, 2], "start": [0.5, 0.5, 0.5],
        "buildings": [{"footprint": [[5, 5], [20, 5], [20, 18], [5, 18]], "holes": [[[9, 9], [15, 9], [15, 14], [9, 14]]],
                       "height": 7},
                      {"footprint": [[22, 5], [27, 5], [27, 12], [22, 12]], "height": 5}]}),
}


# ------------------------------------------------------------------------------------------ view rule


def reference_views(city):
    """(pose -> cell) for every free pose, from the reference env's own ray march."""
    ref = ReferenceEnv(city, 1, EnvConfig(one_building=False))
    views = {}
    for v in np.argwhere(ref.grid == EMPTY):
        for yaw in range(4):
            s = {"pos": v.copy(), "yaw": yaw, "inspected": np.zeros(ref.n_cells, bool), "current": -1}
            cell = ref._cell_in_view(s)
            if cell is not None:
                views[(*map(int, v), yaw)] = cell
    return ref, views


@pytest.mark.parametrize("name", ["2 m street", "L"])
def test_view_table_matches_reference_env(name):
    city = TINY[name]
    _, views = reference_views(city)
    inp = PlanInput.build(city)
    poses = np.array([(*v, yaw) for v in np.argwhere(inp.grid == EMPTY) for yaw in range(4)])
    seen = inp.table.cells_seen(poses)
    expected = np.array([views.get(tuple(map(int, p)), -1) for p in poses])
    np.testing.assert_array_equal(seen, expected)


# ------------------------------------------------------------------------------------------ lower bound


def brute_force_shortest(city) -> int:
    """Exact shortest path length (moves; turns free) inspecting every cell, by 0-1 BFS over
    (voxel, yaw, inspected set), without the one-building restriction (a relaxation)."""
    ref, views = reference_views(city)
    grid, full = ref.grid, (1 << ref.n_cells) - 1
    start = (*city.start_pose, 0)
    dist = {start: 0}
    queue = deque([start])
    moves = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]
    while queue:
        state = queue.popleft()
        x, y, z, yaw, mask = state
        d = dist[state]
        if mask == full:
            return d
        nexts = [((x, y, z, (yaw + t) % 4), 0) for t in (1, 3)]
        for dx, dy, dz in moves:
            v = (x + dx, y + dy, z + dz)
            if all(0 <= v[a] < grid.shape[a] for a in range(3)) and grid[v] == EMPTY:
                nexts.append(((*v, yaw), 1))
        for pose, cost in nexts:
            cell = views.get(pose)
            new = (*pose, mask | (1 << cell) if cell is not None else mask)
            if new not in dist or dist[new] > d + cost:
                dist[new] = d + cost
                (queue.appendleft if cost == 0 else queue.append)(new)
    raise AssertionError("some cell cannot be inspected")


@pytest.mark.parametrize("name", list(TINY))
def test_lower_bound_below_brute_force_optimum(name):
    city = TINY[name]
    inp = PlanInput.build(city)
    bound = lower_bound(inp)
    best = brute_force_shortest(city)
    plan = plan_route(city, "nn", inp=inp)
    assert plan.coverage == 1.0
    assert bound.total_m <= best <= plan.path_length_m
    assert bound.total_m >= 0.7 * best, (bound, best)  # and not vacuous


# ------------------------------------------------------------------------------------------ orders


def test_orders_against_exhaustive_search():
    rng = np.random.default_rng(0)
    pts = rng.integers(0, 60, (8, 2))
    D = np.abs(pts[:, None] - pts[None]).sum(axis=2)
    best = min(path_cost(D, [0, *p]) for p in itertools.permutations(range(1, 8)))
    costs = {}
    for method in ORDERS:
        order = solve_order(D, method, seed=0, time_limit_s=1.0)
        assert sorted(order) == list(range(7))
        costs[method] = path_cost(D, [0] + [b + 1 for b in order])
    assert costs["ortools"] == best
    assert costs["2opt"] <= costs["nn"] and costs["sa"] <= costs["nn"]


def test_best_orders_on_ring_and_centre_gaps():
    """Under "best" the order's distance is half the ring gap and half the centre gap (a sweep leaves a
    building where it entered, so a building's extent costs too), never below the ring gap; other sweeps
    keep the ring gaps. The route still covers every cell."""
    import dataclasses

    from taichi_city.planners.order import ring_rectangles
    from taichi_city.planners.plan import order_distances

    city = CITIES["boxes"]()
    inp = PlanInput.build(city, sweep="best")
    mixed = order_distances(inp)
    assert order_distances(dataclasses.replace(inp, sweep="loops")) is inp.distances
    lo, hi = ring_rectangles(inp.grid)
    centre = np.vstack([city.start_voxel[:2], (lo + hi) / 2.0])
    between = np.abs(centre[:, None] - centre[None]).sum(axis=2)
    assert np.array_equal(mixed, np.round((inp.distances + between) / 2).astype(np.int64))
    assert (mixed >= inp.distances).all() and (mixed == mixed.T).all() and not mixed.diagonal().any()
    assert plan_route(city, "2opt", inp=inp).coverage == 1.0


# ------------------------------------------------------------------------------------------ routes


@pytest.fixture(scope="module")
def plans():
    out = {}
    for name, make in CITIES.items():
        city = make()
        inp = PlanInput.build(city)
        out[name] = (city, inp, plan_route(city, "2opt", inp=inp), lower_bound(inp))
    return out


@pytest.mark.parametrize("name", list(CITIES))
def test_routes_inspect_every_cell(plans, name):
    city, inp, plan, bound = plans[name]
    assert plan.coverage == 1.0 and not plan.unreachable
    poses_to_actions(city, plan.poses, inp.grid)  # starts at the start, lattice steps, never in a building
    assert bound.total_m <= plan.path_length_m


@pytest.mark.parametrize("name", ["L U courtyard", "3 m street grid"])
def test_routes_replay_in_reference_env(plans, name):
    city, inp, plan, _ = plans[name]
    ref = ReferenceEnv(city, 1, building_order=plan.order)
    done = False
    for action in poses_to_actions(city, plan.poses, inp.grid):
        assert not done
        out = ref.step(np.array([action]))
        done = bool(out["terminated"][0])
    assert done and out["final"][0, 0] == 1.0  # success: every cell inspected


def test_route_replays_in_taichi_env(plans):
    from taichi_city.env import InspectionEnv
    from taichi_city.routes import replay_route

    city, inp, plan, _ = plans["3 m street grid"]
    env = InspectionEnv(city, 1, building_order=plan.order)
    replay = replay_route(env, plan.poses)
    assert replay.coverage == 1.0
    assert replay.path_length_m == plan.path_length_m
    np.testing.assert_array_equal(replay.inspected_step, plan.inspected_step)
    assert env.episode_stats(0)["collisions"] == 0


def test_travel_is_shortest_around_a_wall():
    from taichi_city.planners import shortest_path

    city = tiny((12, 12, 4), [box((5, 1, 0), (6, 11, 3))])
    free = city.voxelize() == EMPTY
    path = shortest_path(free, (3, 5, 0), (8, 5, 0))
    assert len(path) == 5 + 2 * 3  # over the 3 m wall beats 12 m around it
    assert all(free[v] for v in path)
    assert all(np.abs(np.subtract(a, b)).sum() == 1 for a, b in zip([(3, 5, 0)] + path[:-1], path))


def test_travel_is_exact_even_when_the_first_box_is_too_small(monkeypatch):
    """With a 1-voxel first box, the path found in it is often a detour; the result must still be exact."""
    from taichi_city.planners import lattice

    monkeypatch.setattr(lattice, "WAVEFRONT_MARGIN", 1)
    rng = np.random.default_rng(0)
    moves = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]
    for _ in range(60):
        free = rng.random((14, 14, 3)) > 0.35
        a, b = (tuple(int(v) for v in rng.integers(0, (14, 14, 3))) for _ in range(2))
        free[a] = free[b] = True
        dist, queue = {a: 0}, deque([a])
        while queue:
            v = queue.popleft()
            for m in moves:
                w = tuple(np.add(v, m))
                if all(0 <= w[i] < free.shape[i] for i in range(3)) and free[w] and w not in dist:
                    dist[w] = dist[v] + 1
                    queue.append(w)
        path = lattice.shortest_path(free, a, b)
        assert (None if path is None else len(path)) == dist.get(b), (a, b)


# ------------------------------------------------------------------------------------------ CLIs


def write_city(tmp_path, city):
    path = tmp_path / "city.json"
    path.write_text(json.dumps(city.to_json()))
    return path


def tool(name, *args):
    return subprocess.run([sys.executable, str(ROOT / "tools" / name), *map(str, args)], capture_output=True,
                          text=True, timeout=300, cwd=ROOT)


def test_plan_route_cli_with_env_replay_and_export(tmp_path):
    city = write_city(tmp_path, CITIES["boxes"]())
    out = tmp_path / "plan"
    run = tool("plan_route.py", "--city", city, "--order", "sa", "--out", out, "--renderer", "none")
    assert run.returncode == 0, run.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["coverage"] == 1.0
    assert summary["path_length_m"] >= summary["lower_bound_m"]
    replay = summary["env_replay"]
    assert replay["coverage"] == 1.0 and replay["collisions"] == 0
    assert (replay["path_length_m"], replay["turns"], replay["steps"]) == (
        summary["path_length_m"], summary["turns"], summary["steps"])
    order = json.loads((out / "order.json").read_text())["order"]
    assert sorted(order) == list(range(5))
    assert (out / "route.csv").read_text().startswith("step,x,y,z,yaw_deg")
    coverage = json.loads((out / "coverage.json").read_text())
    assert coverage["inspected"] == coverage["cells"] == summary["cells"]
    assert coverage["path_length_m"] == summary["path_length_m"] and (out / "coverage.ply").stat().st_size > 0


@pytest.fixture(scope="module")
def tiny_city_file(tmp_path_factory):
    return write_city(tmp_path_factory.mktemp("tiny"), TINY["one box"])


@pytest.mark.parametrize("script, args, message", [
    ("plan_route.py", ["--time-limit", "0"], "must be > 0"),
    ("plan_route.py", ["--turn-cost", "-1"], "--turn-cost -1.0: must be a number of metres >= 0"),
    ("plan_route.py", ["--turn-cost", "4"], "--turn-cost 4: only --sweep best compares sweeps (this is --sweep loops)"),
    ("plan_route.py", ["--out", "{file}/plan"], "Not a directory"),
    ("plan_route.py", ["--inspection", "camera", "--no-env-replay"], "plan_route: error: --no-env-replay: with"),
    ("plan_route.py", ["--city", "{tmp}/missing.json"], "plan_route: error: "),
    ("evaluate.py", ["--flights", "0"], "at least 1"),
    ("evaluate.py", ["--checkpoint", "{tmp}/missing.pt"], "no such file"),
    ("evaluate.py", ["--checkpoint", "{file}", "--flights", "1", "--time-limit", "0.1"], "is not a PyTorch checkpoint"),
])
def test_cli_refusals_are_one_line(tmp_path, tiny_city_file, script, args, message):
    (tmp_path / "file").write_text("not a checkpoint")
    args = [a.format(file=tmp_path / "file", tmp=tmp_path) for a in args]
    if "--out" not in args:
        args += ["--out", tmp_path / "out"]
    run = tool(script, "--city", tiny_city_file, *args)
    assert run.returncode != 0
    assert "Traceback" not in run.stderr
    assert message in run.stderr.strip().splitlines()[-1], run.stderr


def test_plan_route_parse_error_names_the_argument(tmp_path, tiny_city_file):
    """tyro's own parse errors print a box rather than one line: it must name the argument, with no traceback."""
    run = tool("plan_route.py", "--city", tiny_city_file, "--out", tmp_path / "out", "--renderer", "nope")
    assert run.returncode == 2
    assert "Traceback" not in run.stderr
    assert "'nope'" in run.stderr and "--renderer" in run.stderr, run.stderr


def read_figure12(out):
    import csv

    with (out / "figure12.csv").open() as f:
        rows = list(csv.reader(f))
    header = rows[0][1:]
    return header, {r[0]: [float(v) if v else None for v in r[1:]] for r in rows[1:]}


def check_figure12(out, ref):
    """The table's ratios are divisions of its own averages (ours by `ref`, the paper's by its RL only)."""
    header, rows = read_figure12(out)
    avg, shortest, longest = rows["Average (m)"], rows["Shortest distance (m)"], rows["Longest distance (m)"]
    a = header.index(ref)
    pa = header.index("paper: RL only (A)")
    for name, values in (("Average", avg), ("Shortest", shortest), ("Longest", longest)):
        ratios = rows[f"{name} ratio (÷ {ref})"]
        for k, col in enumerate(header):
            den = values[pa] if col.startswith("paper: ") else values[a]
            assert ratios[k] == pytest.approx(values[k] / den, rel=1e-12), (name, col)
    assert rows["Coverage"][pa] is None and rows["Success"][pa] is None
    assert all(lo <= m <= hi for lo, m, hi in zip(shortest, avg, longest))
    md = (out / "figure12.md").read_text()
    assert f"| {avg[header.index('paper: RL + SA (B)')] / avg[pa]:.6f} |" in md
    return header, rows


def test_evaluate_cli_classical_rows(tmp_path):
    city = CITIES["boxes"]()
    path = write_city(tmp_path, city)
    out = tmp_path / "eval"
    run = tool("evaluate.py", "--city", path, "--flights", "2", "--out", out)
    assert run.returncode == 0, run.stderr
    header, rows = check_figure12(out, "Sweep + NN")
    inp = PlanInput.build(city)
    nn = header.index("Sweep + NN")
    assert rows["Average (m)"][nn] == plan_route(city, "nn", inp=inp).path_length_m
    assert rows["Lower bound (m)"][nn] == lower_bound(inp).total_m
    assert rows["Flights (n)"][header.index("Sweep + SA")] == 2 and rows["Flights (n)"][nn] == 1
    assert (out / "figure12.png").stat().st_size > 0


@pytest.mark.slow  # tens of seconds on 2 cores: left out of the default run
def test_evaluate_cli_rl_rows(tmp_path, tiny_city_file):
    """The RL columns with the bundled one-building checkpoint on a one-building city (about 30 s), and the
    `--report` page of every route flown."""
    out = tmp_path / "eval"
    run = tool("evaluate.py", "--city", tiny_city_file, "--checkpoint", ROOT / "checkpoints" / "ppo_one_building.pt",
               "--flights", "2", "--time-limit", "0.1", "--out", out, "--report", tmp_path / "eval.html")
    assert run.returncode == 0, run.stderr
    check_eval_report(tmp_path / "eval.html", out)
    header, rows = check_figure12(out, "RL only (A)")
    for col, folder in (("RL only (A)", "rl_only"), ("RL + SA (B)", "rl_sa")):
        episodes = json.loads((out / folder / "summary.json").read_text())["episodes"]
        k = header.index(col)
        paths = [e["path_length_m"] for e in episodes]
        assert rows["Flights (n)"][k] == len(episodes) == 2
        assert rows["Average (m)"][k] == pytest.approx(np.mean(paths))
        assert (rows["Shortest distance (m)"][k], rows["Longest distance (m)"][k]) == (min(paths), max(paths))
        assert rows["Coverage"][k] == pytest.approx(np.mean([e["coverage"] for e in episodes]))


def check_eval_report(page, out):
    """The `--report` page names each RL flight (replayed from its route file) and each classical sweep."""
    import re

    m = re.search(r'<script type="application/json" id="report-data">(.*?)</script>', page.read_text(), re.S)
    routes = {r["name"]: r for r in json.loads(m.group(1))["routes"]}
    assert sorted(routes) == sorted([
        "RL only (A) flight 0", "RL only (A) flight 1", "RL + SA (B) flight 0", "RL + SA (B) flight 1",
        "Sweep + NN", "Sweep + SA seed 0", "Sweep + SA seed 1", "Sweep + 2-opt", "Sweep + OR-Tools"])
    header, rows = read_figure12(out)
    assert routes["Sweep + NN"]["path_length_m"] == rows["Average (m)"][header.index("Sweep + NN")]
    for folder, label in (("rl_only", "RL only (A)"), ("rl_sa", "RL + SA (B)")):
        for e in json.loads((out / folder / "summary.json").read_text())["episodes"]:
            r = routes[f"{label} flight {e['episode']}"]
            assert r["path_length_m"] == pytest.approx(e["path_length_m"])
            assert r["coverage"] == pytest.approx(e["coverage"])


def test_evaluate_report_refused_before_flying(tmp_path, tiny_city_file):
    run = tool("evaluate.py", "--city", tiny_city_file, "--flights", "1", "--out", tmp_path / "eval",
               "--report", tmp_path / "no" / "r.html")
    assert run.returncode == 2 and "Traceback" not in run.stderr
    assert "does not exist" in run.stderr.strip().splitlines()[-1], run.stderr
    assert not (tmp_path / "eval" / "figure12.md").exists()


def test_bench_plan_small():
    run = tool("bench_plan.py", "--small")
    assert run.returncode == 0, run.stderr
    rows = [ln for ln in run.stdout.splitlines() if ln.startswith("| small |")]
    assert [r.split(" | ")[3] for r in rows] == list(ORDERS)
    assert all("| 1.0000 |" in r and "(ok," in r for r in rows)


TURNED = {"name": "turned_rect", "size": [40, 56, 12], "cell": [1, 2], "start": [0.5, 0.5, 0.5],
          "buildings": [{"footprint": [[8.66, 6.94], [27.45, 13.78], [23.34, 25.06], [4.55, 18.22]], "height": 8},
                        {"footprint": [[8.66, 36.94], [27.45, 43.78], [23.34, 55.06 - 2], [4.55, 48.22 - 2]],
                         "height": 6}]}
"""Two rectangles turned about 20 degrees: a 1 m safety radius keeps the drone from some of their steps'
faces, so neither building completes."""


def test_safety_radius_counts_unseeable_cells_and_exports_cells_seen(tmp_path):
    """plan_route with --safety-radius on a turned wall: the cells no allowed pose sees are counted apart and
    named with a hint, the exit status says whether every other cell was seen, and coverage.json counts
    every cell in view, as tools/export_coverage.py does for the same route."""
    path = tmp_path / "city.json"
    path.write_text(json.dumps(TURNED))
    out = tmp_path / "plan"
    run = tool("plan_route.py", "--city", path, "--out", out, "--safety-radius", "1", "--renderer", "none",
               "--order", "nn")
    assert run.returncode == 0, run.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["unseeable_cells"] > 0 and s["missed_seeable_cells"] == 0 and s["coverage_of_seeable"] == 1.0
    assert s["cells_seen"] + s["unseeable_cells"] == s["cells"]
    assert f"{s['unseeable_cells']} of {s['cells']} cells cannot be seen" in run.stderr
    assert "--standoff 4 raises it far enough for every cell" in run.stderr  # 3.5 m (4 voxels) reaches them
    assert s["env_replay"]["coverage"] < s["coverage_cells_seen"]  # the building after the incomplete one
    ours = json.loads((out / "coverage.json").read_text())
    assert ours["inspected"] == s["cells_seen"] and "cells seen" in run.stdout
    again = tool("export_coverage.py", "--city", path, "--route", out / "route.csv", "--out", tmp_path / "ec",
                 "--renderer", "none")
    assert again.returncode == 0, again.stderr
    theirs = json.loads((tmp_path / "ec" / "coverage.json").read_text())
    assert [b["inspected"] for b in theirs["buildings"]] == [b["inspected"] for b in ours["buildings"]]


def test_plan_route_reports_progress_per_building():
    """`progress(done, total)` after each building's sweep (plan_route's bar): once per building with cells,
    in order, ending at the total; the route is the same as without it."""
    city = city_from_dict(generate_city(LayoutParams(n_buildings=4, seed=3)))
    calls = []
    plan = plan_route(city, "nn", progress=lambda done, total: calls.append((done, total)))
    with_cells = sum(1 for b in plan.order if city.cells.count[b] > 0)
    assert calls == [(n, with_cells) for n in range(1, with_cells + 1)] and with_cells >= 2
    assert np.array_equal(plan.poses, plan_route(city, "nn").poses)
