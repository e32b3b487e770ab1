"""Fly a checkpoint over a suite of cities and judge it against the classical sweep on each (issue 10, section 4).

Per city: one greedy flight (the most likely action with `evaluation.LoopBreaker`'s no-repeat rule, as
`ppo_taichi.py --eval` flies by default), one with the plain most likely action (the `argmax` columns: the
policy alone, shown beside it) and `flights` sampled ones; every city's flights are envs of one pooled env
(`InspectionEnv` over several cities: one kernel launch and one network call per step for all of them; a
suite too large for one pool flies in a few groups, `groups`); the facade sweep with the 2-opt building order
(`planners.plan_route`) and the lower bound (`planners.lower_bound`) on the same city; and the verdict:
the greedy flight inspects every cell, at least `PASS_SAMPLED` of the sampled flights do, and their mean
path is at most `PASS_RATIO` times the sweep's. Writes `suite.md`, `suite.csv`, `suite.json` (every
flight) and `routes/NN_CITY/*.csv` (every flight's route, for `tools/report.py`) into the output folder and
prints the table. The sweep and the bound of a city are planned once and cached (`plan_city`, under
`out/cache/suite_plans/`), so a rerun only flies.

    python tools/evaluate.py suite --checkpoint checkpoints/generalist.pt                 # the judged suite (JUDGED)
    python tools/evaluate.py suite --checkpoint CKPT --cities cities/heldout --out runs/suite_heldout
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from ..city import City, CityError, load_city, read_json
from .curriculum import is_manifest

PASS_RATIO = 1.10
"""The mean path of the sampled full flights may be at most this many times the sweep's."""
PASS_SAMPLED = 0.9
"""Share of the sampled flights that must inspect every cell."""
POOL_BUDGET_BYTES = 1 << 30
"""Most bytes of voxels and inspected-cell stamps one pooled env of the suite holds; larger suites fly in
several groups (one compilation each)."""
GROUP_CELL_RATIO = 4.0
"""A suite group holds cities of at most this many times the cells of its smallest."""
FLIGHT_BYTES_PER_STEP = 20
"""Bytes `evaluation.fly` records per env and step: the pose (4 x int32) and the inspected cell (int32)."""
ROOT = Path(__file__).resolve().parents[2]
"""The repository (the package is installed editable)."""
JUDGED = ("cities/heldout", "cities/eval", "cities/paper60.json", "cities/geojson/sample_district.json")
"""The judged suite of issue 10: the held-out draws, the bundled evaluation cities, paper60 and the GeoJSON sample."""
DEFAULT_STEPS_PER_CELL = 3
"""Episode budget per facade cell when flying the suite: a sweep needs under 2, and a flight that loops ends
sooner than with training's 5."""


class SuiteError(Exception):
    """Suite input that cannot be used (a missing folder, no city in it); one line."""


@dataclass
class CityResult:
    """One row of the table; paths in metres, coverage in [0, 1]."""

    city: str
    file: str
    buildings: int
    cells: int
    greedy_coverage: float
    greedy_path_m: float
    loop_breaks: int
    """Steps where the no-repeat rule changed the greedy flight's action."""
    argmax_coverage: float
    argmax_path_m: float
    sampled_full: int
    flights: int
    sampled_mean_coverage: float
    sampled_full_mean_path_m: float | None
    sweep_path_m: int
    sweep_coverage: float
    lower_bound_m: int
    greedy_over_sweep: float | None
    sampled_over_sweep: float | None
    passed: bool
    fly_s: float
    """Seconds of flying: this city's share of its group's (cities fly together, see `groups`)."""
    plan_s: float


def city_files(paths: Sequence[str | Path]) -> list[Path]:
    """The city files named, folders expanded to their `*.json` files (sorted; manifests left out)."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = [f for f in sorted(p.glob("*.json")) if not is_manifest(read_json(f))]
            if not found:
                raise SuiteError(f"{p}: no city file (*.json) in the folder")
            out += found
        elif p.is_file():
            out.append(p)
        else:
            raise SuiteError(f"{p}: no such file or folder")
    return list(dict.fromkeys(out))


def judge(greedy_coverage: float, sampled_full: int, flights: int, sampled_path: float | None, sweep: int) -> bool:
    """The issue's bar on one city (see the module docstring)."""
    return (greedy_coverage >= 1.0 and sampled_full >= math.ceil(PASS_SAMPLED * flights - 1e-9)
            and sampled_path is not None and sampled_path <= PASS_RATIO * sweep)


def groups(cities: Sequence[City], envs_per_city: int, steps_per_cell: int,
           budget_bytes: int = POOL_BUDGET_BYTES) -> list[list[int]]:
    """Cities in groups flown together in one pooled env, fewest cells first, each group within
    `budget_bytes` (its pool, every slot as large as its largest field; the drones' stamps, as wide as its
    most cells; the recorded poses and cells over its longest episode budget, `FLIGHT_BYTES_PER_STEP`) and
    of cities with at most `GROUP_CELL_RATIO` times the cells of its smallest, so that short flights do not
    wait long for the longest (finished drones keep stepping until the group's last flight ends)."""
    order = sorted(range(len(cities)), key=lambda i: (cities[i].cells.n, i))
    out: list[list[int]] = []
    for i in order:
        trial = (out[-1] if out else []) + [i]
        voxels = max(math.prod(cities[j].size) for j in trial)
        cells = max(cities[j].cells.n for j in trial)
        envs = len(trial) * envs_per_city
        need = len(trial) * voxels + envs * cells + envs * FLIGHT_BYTES_PER_STEP * steps_per_cell * cells
        first = cities[trial[0]].cells.n
        if out and len(trial) > 1 and (need > budget_bytes or cities[i].cells.n > GROUP_CELL_RATIO * first):
            out.append([i])
        elif out:
            out[-1] = trial
        else:
            out.append(trial)
    return out


PLAN_CACHE = Path("out/cache/suite_plans")
"""Default folder of the sweep / lower-bound cache (see `plan_city`)."""


def plan_key(city: City, cfg) -> str:
    """What a city's sweep and bound depend on: its geometry (`City.content_hash`), the env config's
    inspection rule (every field but the step budget) and the planners' source code, hashed."""
    import hashlib

    from .. import planners

    rule = {k: v for k, v in asdict(cfg).items() if k not in ("steps_per_cell", "max_steps")}
    h = hashlib.sha256(json.dumps([city.content_hash, rule], sort_keys=True, default=str).encode())
    for f in sorted(Path(planners.__file__).parent.glob("*.py")):
        h.update(f.read_bytes())
    return h.hexdigest()[:20]


def plan_city(city: City, cfg, cache_dir: str | Path | None = PLAN_CACHE) -> dict:
    """The facade sweep with the 2-opt order and the lower bound on `city` (the numbers the table shows),
    read from `cache_dir` when planned before with the same `plan_key`, else planned and stored there
    (None: no cache). A cache file that cannot be read or written is ignored (planned again)."""
    from ..planners import PlanInput, lower_bound, plan_route

    path = Path(cache_dir) / f"{city.name}-{plan_key(city, cfg)}.json" if cache_dir is not None else None
    if path is not None and path.is_file():
        try:
            got = json.loads(path.read_text())
            if set(got) == {"sweep", "lower_bound", "plan_s"}:
                return {**got, "cached": True}
        except (OSError, ValueError):
            pass
    t0 = time.perf_counter()
    inp = PlanInput.build(city, cfg)
    plan = plan_route(city, "2opt", inp=inp)
    bound = lower_bound(inp)
    got = {"sweep": {"order": "2opt", "path_length_m": plan.path_length_m, "coverage": plan.coverage,
                     "turns": plan.turns},
           "lower_bound": bound.as_dict(), "plan_s": time.perf_counter() - t0}
    if path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text(json.dumps(got))
            tmp.replace(path)  # whole or not at all, also with two suites at once
        except OSError:
            pass
    return {**got, "cached": False}


def city_row(city: City, path: Path, final: np.ndarray, flights: int, cfg, fly_s: float,
             plans: dict, loop_breaks: int = 0) -> tuple[CityResult, dict]:
    """One city's table row and details from its envs' final statistics (row 0 greedy with the no-repeat
    rule, row 1 the plain argmax, then the sampled flights), the greedy flight's `loop_breaks` and its
    `plan_city` result."""
    from ..config import STAT

    f = final
    coverage, path_m, success = f[:, STAT["coverage"]], f[:, STAT["path_length_m"]], f[:, STAT["success"]] > 0
    sampled_ok = success[2:]
    full_path = float(path_m[2:][sampled_ok].mean()) if sampled_ok.any() else None
    sweep = plans["sweep"]["path_length_m"]
    row = CityResult(
        city=city.name, file=str(path), buildings=len(city.buildings), cells=city.cells.n,
        greedy_coverage=float(coverage[0]), greedy_path_m=float(path_m[0]), loop_breaks=loop_breaks,
        argmax_coverage=float(coverage[1]), argmax_path_m=float(path_m[1]),
        sampled_full=int(sampled_ok.sum()), flights=flights, sampled_mean_coverage=float(coverage[2:].mean()),
        sampled_full_mean_path_m=full_path, sweep_path_m=sweep, sweep_coverage=plans["sweep"]["coverage"],
        lower_bound_m=plans["lower_bound"]["total_m"],
        greedy_over_sweep=float(path_m[0]) / sweep if success[0] and sweep else None,
        sampled_over_sweep=full_path / sweep if full_path is not None and sweep else None,
        passed=judge(float(coverage[0]), int(sampled_ok.sum()), flights, full_path, sweep),
        fly_s=fly_s, plan_s=plans["plan_s"] if not plans["cached"] else 0.0)
    names = ["greedy", "argmax"] + [f"sampled_{e:02d}" for e in range(flights)]
    detail = {"city": city.name, "file": str(path), "city_hash": city.content_hash,
              "max_steps": cfg.episode_steps(city.cells.n),
              "flights": [{"route": f"{name}.csv", "success": bool(success[e]), "coverage": float(coverage[e]),
                           "path_length_m": float(path_m[e]), "steps": int(f[e, STAT["steps"]]),
                           "collisions": int(f[e, STAT["collisions"]])} for e, name in enumerate(names)],
              "sweep": plans["sweep"], "lower_bound": plans["lower_bound"], "plan_cached": plans["cached"]}
    return row, detail


def run_suite(checkpoint: str | Path, paths: Sequence[str | Path], out: str | Path, flights: int = 10,
              steps_per_cell: int | None = DEFAULT_STEPS_PER_CELL, device: str = "cpu", seed: int = 0,
              progress: bool = True, log: Callable[[str], None] = print,
              plan_cache: str | Path | None = PLAN_CACHE) -> list[CityResult]:
    """Fly `checkpoint` over every city of `paths` (files or folders); write and print the table.
    `plan_cache`: the folder of `plan_city`'s cache (None: plan every city). Taichi must be started.
    Raises `SuiteError`, `CityError`, `CheckpointError` or `EvaluationError`."""
    from tqdm import tqdm

    start = time.perf_counter()

    from .evaluation import EvaluationError, fly, load_policy

    if flights < 1:
        raise SuiteError(f"flights must be at least 1, got {flights}")
    files = city_files(paths)
    cities = [load_city(p) for p in files]  # every file checked before the first flight
    agent, cfg = load_policy(checkpoint, device, steps_per_cell)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    from ..env import InspectionEnv
    from ..routes import write_route_csv

    per = 2 + flights  # greedy (no-repeat rule), argmax, sampled
    parts = groups(cities, per, cfg.steps_per_cell)
    results: dict[int, tuple[CityResult, dict]] = {}
    budgets = [cfg.episode_steps(max(cities[i].cells.n for i in m)) for m in parts]  # each group's steps at most
    # one bar over every group's step budget: its ETA is the worst case (every flight to its budget)
    bar = tqdm(total=sum(budgets), desc="suite", unit="step", disable=not progress, dynamic_ncols=True)
    for g, members in enumerate(parts):
        t0 = time.perf_counter()
        group = [cities[i] for i in members]
        env = InspectionEnv(group, per * len(group), cfg=cfg, device=device)
        if env.obs_dim != agent.obs_dim:
            raise EvaluationError(f"the checkpoint expects {agent.obs_dim} observation floats, the env gives {env.obs_dim}")
        role = np.arange(env.num_envs) % per  # each city's env 0 flies greedy, 1 argmax, the others sample
        torch.manual_seed(seed)
        bar.set_description(f"suite, group {g + 1}/{len(parts)} ({len(group)} cities x {per} flights)")
        got = fly(agent, env, torch.from_numpy(role >= 2), progress, bar=bar, break_loops=torch.from_numpy(role == 0))
        bar.update(env.max_steps - int(got.steps.max()))  # the steps its flights did not need
        fly_s = time.perf_counter() - t0
        for k, i in enumerate(members):
            envs = env.envs_of(k)
            routes = out / "routes" / f"{i:02d}_{cities[i].name}"
            for n, e in enumerate(envs):
                name = "greedy.csv" if n == 0 else "argmax.csv" if n == 1 else f"sampled_{n - 2:02d}.csv"
                write_route_csv(routes / name, got.route(e), city=cities[i], headings=cfg.headings)
            plans = plan_city(cities[i], cfg, plan_cache)
            breaks = int(got.loop_breaks[envs[0]]) if got.loop_breaks is not None else 0
            row, detail = city_row(cities[i], files[i], got.final[envs], flights, cfg, fly_s / len(members), plans,
                                   breaks)
            detail["routes"] = str(routes.relative_to(out))
            results[i] = row, detail
            planned = "cached" if plans["cached"] else f"{row.plan_s:.0f} s planning"
            bar.write(f"{row.city}: greedy {row.greedy_coverage:.1%} ({breaks} loop breaks), argmax "
                      f"{row.argmax_coverage:.1%}, sampled {row.sampled_full}/{flights} full, "
                      f"sweep {row.sweep_path_m:,} m ({planned})")
    bar.close()
    rows = [results[i][0] for i in range(len(cities))]
    details = [results[i][1] for i in range(len(cities))]
    meta = {"checkpoint": str(checkpoint), "flights": flights, "steps_per_cell": cfg.steps_per_cell,
            "obs_preset": cfg.obs_preset, "seed": seed, "device": device,
            "wall_s": round(time.perf_counter() - start, 1)}
    text = write_tables(out, rows, details, meta)
    log(text)
    return rows


def _fmt(v, kind: str) -> str:
    if v is None:
        return "-"
    if kind == "pct":
        return f"{v:.1%}"
    if kind == "m":
        return f"{v:,.0f}"
    if kind == "x":
        return f"{v:.3f}"
    return str(v)


def write_tables(out: Path, rows: list[CityResult], details: list[dict], meta: dict) -> str:
    """suite.md, suite.csv and suite.json in `out`; returns the markdown."""
    n = meta["flights"]
    header = ["city", "buildings", "cells", "greedy coverage", "greedy path (m)", "loop breaks", "argmax coverage",
              f"sampled at 100% (of {n})",
              "sampled mean coverage", "sampled full mean path (m)", "sweep 2-opt (m)", "lower bound (m)",
              "greedy / sweep", "sampled / sweep", "pass"]
    lines = [f"# Suite: `{meta['checkpoint']}`", "",
             f"{len(rows)} cities; per city 1 greedy flight (the most likely action with the no-repeat rule; loop breaks: "
             f"the steps where the rule changed it), 1 with the plain most likely action (argmax) and {n} sampled "
             f"flights ({meta['steps_per_cell']} steps per cell, "
             f"seed {meta['seed']}); the sweep with the 2-opt order and the lower bound on the same city. Pass: greedy "
             f"100%, at least {math.ceil(PASS_SAMPLED * n - 1e-9)}/{n} sampled at 100%, their mean path at most "
             f"{PASS_RATIO:.2f} x the sweep.", "",
             "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        cells = [f"`{r.city}`", str(r.buildings), f"{r.cells:,}", _fmt(r.greedy_coverage, "pct"), _fmt(r.greedy_path_m, "m"),
                 str(r.loop_breaks), _fmt(r.argmax_coverage, "pct"), f"{r.sampled_full}/{r.flights}", _fmt(r.sampled_mean_coverage, "pct"), _fmt(r.sampled_full_mean_path_m, "m"),
                 _fmt(r.sweep_path_m, "m"), _fmt(r.lower_bound_m, "m"), _fmt(r.greedy_over_sweep, "x"),
                 _fmt(r.sampled_over_sweep, "x"), "yes" if r.passed else "no"]
        lines.append("| " + " | ".join(cells) + " |")
    passed = sum(r.passed for r in rows)
    plain = sum(judge(r.argmax_coverage, r.sampled_full, r.flights, r.sampled_full_mean_path_m, r.sweep_path_m) for r in rows)
    lines += ["", f"**{passed} of {len(rows)} cities pass** ({plain} with the plain argmax as the greedy flight). Flying took {sum(r.fly_s for r in rows):,.0f} s, planning "
              f"{sum(r.plan_s for r in rows):,.0f} s (0 for a city whose sweep and bound came from the cache), "
              f"{meta['wall_s']:,.0f} s in all."]
    text = "\n".join(lines) + "\n"
    (out / "suite.md").write_text(text)
    with (out / "suite.csv").open("w", newline="") as f:
        w = csv.writer(f)
        names = list(asdict(rows[0])) if rows else []
        w.writerow(names)
        for r in rows:
            w.writerow(["" if v is None else v for v in asdict(r).values()])
    (out / "suite.json").write_text(json.dumps({**meta, "cities": details, "rows": [asdict(r) for r in rows]}, indent=1))
    return text


# ------------------------------------------------------------------------------------------ CLI


@dataclass
class SuiteArgs:
    """Fly a checkpoint over a suite of cities and compare each with the classical sweep."""

    checkpoint: str
    """PPO checkpoint to fly"""
    cities: tuple[str, ...] = JUDGED
    """city files and folders of city files (*.json); default: the judged suite (issue 10), paths from the
    repository root"""
    out: str = "runs/suite"
    """folder for suite.md, suite.csv and suite.json"""
    flights: int = 10
    """sampled flights per city (beside the one greedy flight)"""
    steps_per_cell: int = DEFAULT_STEPS_PER_CELL
    """episode budget per facade cell"""
    device: Literal["cpu", "cuda"] = "cpu"
    """where Taichi and the policy run"""
    seed: int = 0
    """seed of the sampled flights (the same for every city)"""
    progress: bool = True
    """progress bars"""
    plan_cache: str | None = str(PLAN_CACHE)
    """folder caching each city's sweep and lower bound (keyed by its geometry, the inspection rule and the
    planners' code); None: plan every city again"""


def main(argv: list[str] | None = None) -> int:
    """The CLI: one line on stderr and exit status 2 for any bad input."""
    import tyro

    from ..routes import RouteError
    from .checkpoint import CheckpointError
    from .evaluation import EvaluationError

    args = tyro.cli(SuiteArgs, args=argv, description=__doc__.split("\n\n")[0])
    try:
        if args.flights < 1:
            raise SuiteError(f"--flights {args.flights}: must be at least 1")
        if args.steps_per_cell < 1:
            raise SuiteError(f"--steps-per-cell {args.steps_per_cell}: must be at least 1")
        if not Path(args.checkpoint).is_file():
            raise SuiteError(f"--checkpoint {args.checkpoint}: no such file")
        cities = args.cities
        if cities == JUDGED and not Path(JUDGED[0]).exists():  # started elsewhere: the repository's own files
            cities = tuple(str(ROOT / p) for p in JUDGED)
        city_files(cities)  # before Taichi starts
        from ..runtime import init_taichi

        try:
            init_taichi(args.device)
        except RuntimeError as e:  # CUDA asked for but missing
            raise SuiteError(f"--device {args.device}: {e}") from None
        run_suite(args.checkpoint, cities, args.out, args.flights, args.steps_per_cell, args.device, args.seed,
                  args.progress, plan_cache=args.plan_cache)
        return 0
    except (CityError, SuiteError, CheckpointError, EvaluationError, RouteError, OSError) as e:
        print(f"evaluate suite: error: {e}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
