"""The suite evaluation's CLI on two tiny cities with a bundled checkpoint: the table's figures against an
independent numpy replay of the written routes and the planners run here, and one-line refusals."""

import csv
import dataclasses
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import random_city

from taichi_city.citygen import dumps_rows
from taichi_city.city import city_from_dict, load_city
from taichi_city.config import EnvConfig
from taichi_city.planners import PlanInput, lower_bound, plan_route
from taichi_city.reference import ReferenceEnv
from taichi_city.citydist import split_of
from taichi_city.rl.suite import (FLIGHT_BYTES_PER_STEP, GROUP_CELL_RATIO, JUDGED, PASS_RATIO, city_files, groups,
                                  judge, main, plan_city)
from taichi_city.routes import poses_to_actions, read_route_csv

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINT = ROOT / "checkpoints" / "ppo_body_one_building.pt"
TOOL = [sys.executable, str(ROOT / "tools" / "evaluate.py"), "suite"]


def run_tool(*args, timeout=300):
    return subprocess.run([*TOOL, *map(str, args)], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def replay(city, route_csv: Path) -> tuple[float, int]:
    """Coverage and path of a route flown by the numpy reference (the one-building rule, no step budget)."""
    poses = read_route_csv(route_csv, city)
    env = ReferenceEnv(city, 1, EnvConfig(obs_preset="body", max_steps=10**9))
    seen = set()
    for a in poses_to_actions(city, poses):
        out = env.step(np.array([a]))
        seen.update(out["cell"][out["cell"] >= 0].tolist())
        if out["terminated"][0]:
            break
    return len(seen) / city.cells.n, int(np.abs(np.diff(poses[:, :3], axis=0)).sum())


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cities")
    (folder / "one.json").write_text((ROOT / "cities/curriculum/01_1_building.json").read_text())
    (folder / "tiny.json").write_text(dumps_rows(random_city(3, n_buildings=2).to_json()))
    out = tmp_path_factory.mktemp("suite")
    r = run_tool("--checkpoint", CHECKPOINT, "--cities", folder, "--out", out, "--flights", 2,
                 "--plan-cache", out / "plans")
    assert r.returncode == 0, r.stderr
    return folder, out, r.stdout, r.stderr


def test_progress_is_one_bar_over_the_suite_s_step_budget(suite):
    *_, stderr = suite
    lines = stderr.replace("\r", "\n").splitlines()
    bars = [line for line in lines if line.startswith("suite, group ")]
    assert bars and "100%" in bars[-1] and re.search(r" (\d+)/\1 flights done", bars[-1])  # the last group's
    total = bars[-1].split("| ")[1].split(" ")[0]
    assert total.split("/")[0] == total.split("/")[1]  # every step of the suite's budget, groups together
    assert "Traceback" not in stderr


def test_table_matches_an_independent_replay_and_the_planners(suite):
    folder, out, stdout, _ = suite
    rows = list(csv.DictReader((out / "suite.csv").open()))
    detail = json.loads((out / "suite.json").read_text())
    assert [r["file"] for r in rows] == [str(folder / "one.json"), str(folder / "tiny.json")]
    md = (out / "suite.md").read_text()
    assert md in stdout and md.count("\n| `") == 2
    for row, d in zip(rows, detail["cities"]):
        city = load_city(row["file"])
        assert int(row["cells"]) == city.cells.n and int(row["buildings"]) == len(city.buildings)
        inp = PlanInput.build(city)
        assert float(row["sweep_path_m"]) == plan_route(city, "2opt", inp=inp).path_length_m
        assert int(row["lower_bound_m"]) == lower_bound(inp).total_m
        routes = out / d["routes"]
        assert sorted(p.name for p in routes.iterdir()) == ["argmax.csv", "greedy.csv", "sampled_00.csv", "sampled_01.csv"]
        cov, path = replay(city, routes / "greedy.csv")
        assert float(row["greedy_coverage"]) == pytest.approx(cov) and float(row["greedy_path_m"]) == path
        cov, path = replay(city, routes / "argmax.csv")
        assert float(row["argmax_coverage"]) == pytest.approx(cov) and float(row["argmax_path_m"]) == path
        assert int(row["loop_breaks"]) >= 0 and d["flights"][1]["route"] == "argmax.csv"
        full = []
        for name, flight in zip(["sampled_00.csv", "sampled_01.csv"], d["flights"][2:]):
            cov, path = replay(city, routes / name)
            assert (flight["coverage"], flight["path_length_m"]) == (pytest.approx(cov), path)
            if cov == 1.0:
                full.append(path)
        assert int(row["sampled_full"]) == len(full)
        if full:
            mean = float(row["sampled_full_mean_path_m"])
            assert mean == pytest.approx(np.mean(full))
            assert float(row["sampled_over_sweep"]) == pytest.approx(mean / float(row["sweep_path_m"]))
        assert (row["passed"] == "True") == judge(float(row["greedy_coverage"]), len(full), 2,
                                                  np.mean(full) if full else None, float(row["sweep_path_m"]))
    assert not any(d["plan_cached"] for d in detail["cities"]) and len(list((out / "plans").glob("*.json"))) == 2
    # the one-building checkpoint flies its own city greedy to 100% (tests/test_ppo.py pins it too)
    assert float(rows[0]["greedy_coverage"]) == 1.0


def test_judge():
    assert judge(1.0, 9, 10, 110.0, 100)
    assert not judge(0.99, 10, 10, 100.0, 100)
    assert not judge(1.0, 8, 10, 100.0, 100)
    assert not judge(1.0, 10, 10, PASS_RATIO * 100 + 0.5, 100)
    assert not judge(1.0, 0, 1, None, 100)


@pytest.mark.parametrize("args, message", [
    (["--cities", "no/such/folder"], "no/such/folder: no such file or folder"),
    (["--cities", "cities/eval", "--flights", "0"], "--flights 0: must be at least 1"),
    (["--cities", "tests"], "tests: no city file (*.json) in the folder"),
    (["--cities", "cities/eval", "--checkpoint", "no.pt"], "--checkpoint no.pt: no such file"),
])
def test_bad_input_is_one_line(args, message, tmp_path, capsys):
    assert main(["--checkpoint", str(CHECKPOINT), "--out", str(tmp_path), *args]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [f"evaluate suite: error: {message}"]


def test_groups_keep_each_pool_within_the_budget():
    cities = [random_city(s, size=(18 + 4 * s, 16, 8), n_buildings=2) for s in range(5)]
    one = groups(cities, 11, 3, budget_bytes=1 << 40)
    cells = sorted(c.cells.n for c in cities)
    if cells[-1] <= GROUP_CELL_RATIO * cells[0]:
        assert one == [sorted(range(5), key=lambda i: (cities[i].cells.n, i))]
    assert [cities[i].cells.n for g in one for i in g] == cells  # fewest cells first
    budget = 60_000
    parts = groups(cities, 11, 3, budget_bytes=budget)
    assert sorted(i for g in parts for i in g) == list(range(5)) and len(parts) > 1
    for g in parts:
        assert max(cities[i].cells.n for i in g) <= GROUP_CELL_RATIO * min(cities[i].cells.n for i in g)
        voxels = max(np.prod(cities[i].size) for i in g)
        cells = max(cities[i].cells.n for i in g)
        need = len(g) * voxels + len(g) * 11 * cells * (1 + FLIGHT_BYTES_PER_STEP * 3)
        assert len(g) == 1 or need <= budget


def test_plans_are_cached_by_geometry_rule_and_code(tmp_path):
    city = random_city(4, n_buildings=2)
    cfg = EnvConfig(obs_preset="body")
    first = plan_city(city, cfg, tmp_path)
    again = plan_city(city, dataclasses.replace(cfg, steps_per_cell=7), tmp_path)  # the budget is not the rule
    assert not first["cached"] and again["cached"]
    assert {k: again[k] for k in ("sweep", "lower_bound")} == {k: first[k] for k in ("sweep", "lower_bound")}
    inp = PlanInput.build(city, cfg)
    assert first["sweep"]["path_length_m"] == plan_route(city, "2opt", inp=inp).path_length_m
    assert first["lower_bound"]["total_m"] == lower_bound(inp).total_m
    assert not plan_city(city, dataclasses.replace(cfg, inspect_distance=2.0), tmp_path)["cached"]  # another rule
    data = city.to_json()
    moved = city_from_dict({**data, "start_yaw_deg": (data["start_yaw_deg"] + 90) % 360})
    assert not plan_city(moved, cfg, tmp_path)["cached"]  # other geometry, same name
    for f in tmp_path.glob("*.json"):
        f.write_text("{not json")
    assert not plan_city(city, cfg, tmp_path)["cached"]  # a broken file is planned again
    assert plan_city(city, cfg, tmp_path)["cached"]


def test_the_default_suite_is_the_judged_set():
    files = city_files([ROOT / p for p in JUDGED])
    names = {f.relative_to(ROOT).as_posix() for f in files}
    held = sorted((ROOT / "cities/heldout").glob("*.json"))
    assert len(held) >= 9 and all(split_of(load_city(f)) == "heldout" for f in held)
    expected = {f.relative_to(ROOT).as_posix() for f in [*held, *(ROOT / "cities/eval").glob("*.json")]}
    assert names == expected | {"cities/paper60.json", "cities/geojson/sample_district.json"}
