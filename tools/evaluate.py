"""The paper's Figure 12 on one city: RL only, RL following the SA order, and the classical sweeps.

    python tools/evaluate.py --city cities/paper60.json --flights 10 --out runs/eval_paper60
    python tools/evaluate.py --city cities/paper60.json --checkpoint runs/.../agent.pt --flights 10 --out DIR
    python tools/evaluate.py suite --checkpoint CKPT       # the judged suite (issue 10); see taichi_city/rl/suite.py

Flights per column:
- RL only / RL + SA (with `--checkpoint`): N sampled flights of the policy (`taichi_city.rl.evaluation`,
  as `agents/ppo_taichi.py --eval --stochastic`), without and with the SA order of seed 0; what varies is
  the policy's sampled actions.
- Sweep + SA: N flights with SA seeds 0..N-1 (the seed is what varies).
- Sweep + NN, + 2-opt, + OR-Tools: deterministic, so one route, flown once; its N flights would be
  identical, and the table says so (n = 1).
Every classical route is replayed in the Taichi env with its building order; path, coverage and success
come from that replay. Writes figure12.md, figure12.csv and figure12.png (bars: average, whiskers:
shortest..longest, the lower bound as a line, the paper's two columns hatched). The paper's ratios are
computed from its path lengths (`PAPER`); its coverage and success are not stated as numbers, so their
cells read "-". `--report FILE` writes one inspection report (`taichi_city.report`) with every route
flown: each RL flight (its route_XX.csv, replayed with the checkpoint's env config) and each classical
sweep (its planned poses and the env replay above). Errors (bad city, missing checkpoint, failed PPO
evaluation) print one line and exit 2.
"""

from __future__ import annotations

import csv
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

from taichi_city.city import CityError, load_city
from taichi_city.config import EnvConfig
from taichi_city.planners import PlanInput, lower_bound, plan_route

PAPER = {
    "RL only (A)": (18392.11, 17758.23, 18932.02),
    "RL + SA (B)": (18444.81, 17132.19, 19263.37),
}
"""The paper's Figure 12, metres: average, shortest, longest over 10 flights on its 60 buildings."""
PAPER_FLIGHTS = 10
"""Flights per column of the paper's Figure 12."""
PAPER_REF = "RL only (A)"
"""The paper column its ratios divide by."""

CLASSICAL = (("Sweep + NN", "nn"), ("Sweep + SA", "sa"), ("Sweep + 2-opt", "2opt"), ("Sweep + OR-Tools", "ortools"))


class EvalError(Exception):
    """A failed step of the evaluation, with a one-line message for the CLI."""


@dataclass
class EvalArgs:
    city: str
    """city file to fly"""
    out: str
    """folder for figure12.md / .csv / .png, the SA order and the RL flights (rl_only/, rl_sa/)"""
    checkpoint: str | None = None
    """PPO checkpoint; without it only the classical rows run"""
    flights: int = 10
    """flights per column, at least 1"""
    seed: int = 1
    """seed of the RL flights' sampled actions (each RL column starts from it, as `ppo_taichi.py --eval --seed`)"""
    device: Literal["cpu", "cuda"] = "cpu"
    """where Taichi and the policy run"""
    time_limit: float | None = None
    """OR-Tools search time in s, > 0 (default: the planner's)"""
    export: bool = True
    """write each RL flight's coverage export (coverage_XX/ beside its route)"""
    progress: bool = True
    """show the RL flights' progress"""
    report: str | None = None
    """also write one inspection report here (HTML, taichi_city.report) with every route flown"""


def check_args(args: EvalArgs) -> None:
    """One line naming the argument for each refusal, before any work."""
    if args.flights < 1:
        raise EvalError(f"--flights {args.flights}: must be at least 1")
    if not 0 <= args.seed < 2**63:
        raise EvalError(f"--seed {args.seed}: must be between 0 and 2**63 - 1")
    if args.time_limit is not None and not args.time_limit > 0:
        raise EvalError(f"--time-limit {args.time_limit}: must be > 0")
    if args.checkpoint is not None and not Path(args.checkpoint).is_file():
        raise EvalError(f"--checkpoint {args.checkpoint}: no such file")


def rl_flights(args: EvalArgs, out: Path, order: list[int] | None, name: str) -> list[dict]:
    """Fly the checkpoint's sampled policy `flights` times (in parallel); its summary lists the episodes,
    each with its route file (`out/name/route_XX.csv`)."""
    from taichi_city.rl.checkpoint import CheckpointError
    from taichi_city.rl.evaluation import EvaluationError, evaluate

    print(f"{name}: {args.flights} sampled flights of {args.checkpoint}", flush=True)
    try:
        summary = evaluate(args.checkpoint, args.city, args.flights, out / name, stochastic=True, device=args.device,
                           building_order=order, export=args.export, progress=args.progress, seed=args.seed)
    except (CheckpointError, EvaluationError, CityError, OSError) as e:
        raise EvalError(f"the PPO evaluation ({name}) failed: {e}") from None
    return [{"path_length_m": e["path_length_m"], "coverage": e["coverage"], "success": e["success"],
             "route_file": out / name / e["route"], "episode": e["episode"]} for e in summary["episodes"]]


def rl_report_routes(args: EvalArgs, city, label: str, flights: list[dict]) -> list:
    """The RL flights as report routes: their route files replayed in an env with the checkpoint's own
    config (its inspection rule), so the page shows what the policy's env counted."""
    from taichi_city.env import InspectionEnv
    from taichi_city.report import ReportRoute
    from taichi_city.rl.checkpoint import CheckpointError
    from taichi_city.rl.evaluation import EvaluationError, load_policy
    from taichi_city.routes import RouteError, read_route_csv, replay_route

    try:
        _, cfg = load_policy(args.checkpoint, "cpu")
        env = InspectionEnv(city, 1, cfg, device=args.device)
        routes = []
        for f in flights:
            poses = read_route_csv(f["route_file"], city=city, headings=cfg.headings)
            replay = replay_route(env, poses, source=str(f["route_file"]))
            routes.append(ReportRoute.from_replay(f"{label} flight {f['episode']}", poses, replay, env,
                                                  file=str(f["route_file"]), success=f["success"]))
    except (CheckpointError, EvaluationError, RouteError, ValueError) as e:
        raise EvalError(f"--report: the RL flights' routes could not be replayed: {e}") from None
    return routes


def policy_headings(checkpoint: str | None) -> int:
    """The checkpoint's heading count (4 without a checkpoint): the classical rows fly the same moves."""
    if checkpoint is None:
        return 4
    from taichi_city.rl.checkpoint import CheckpointError
    from taichi_city.rl.evaluation import EvaluationError, load_policy

    try:
        return load_policy(checkpoint, "cpu")[1].headings
    except (CheckpointError, EvaluationError) as e:
        raise EvalError(str(e)) from None


def classical_flights(city, inp, method: str, flights: int, env, time_limit, label: str = "",
                      report: bool = False) -> tuple[list[dict], list[int], str]:
    """Plan and replay one classical column (N SA seeds, else one route); with `report`, each flight also
    carries its `ReportRoute` (the planned poses and this replay), named `label` (+ the SA seed)."""
    from taichi_city.report import ReportRoute
    from taichi_city.routes import replay_route

    seeds = range(flights) if method == "sa" else range(1)
    out, first_order = [], None
    for seed in seeds:
        plan = plan_route(city, method, seed=seed, time_limit_s=time_limit, inp=inp)
        env.set_building_order(plan.order)
        replay = replay_route(env, plan.poses)
        out.append({"path_length_m": replay.path_length_m, "coverage": replay.coverage,
                    "success": replay.coverage == 1.0, "plan_s": plan.timings["total_s"]})
        if report:
            name = f"{label} seed {seed}" if method == "sa" else label
            out[-1]["report_route"] = ReportRoute.from_replay(name, plan.poses, replay, env,
                                                              planner=f"sweep + {method}", seed=seed)
        first_order = first_order or plan.order
    varies = "SA seed" if method == "sa" else "nothing (deterministic, flown once)"
    return out, first_order, varies


def column(flights: list[dict]) -> dict:
    p = np.array([f["path_length_m"] for f in flights], dtype=float)
    return {"n": len(p), "average": p.mean(), "shortest": p.min(), "longest": p.max(),
            "coverage": float(np.mean([f["coverage"] for f in flights])),
            "success": float(np.mean([f["success"] for f in flights]))}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["suite"]:  # the suite mode: a checkpoint over a folder of cities (taichi_city.rl.suite)
        from taichi_city.rl.suite import main as suite_main

        return suite_main(argv[1:])
    args = tyro.cli(EvalArgs, args=argv, description=__doc__.split("\n\n")[0] + " (`tools/evaluate.py suite --help`: "
                    "a checkpoint over a suite of cities, issue 10's judged table)")
    try:
        check_args(args)
        return run(args)
    except CityError as e:
        print(e, file=sys.stderr)
    except (EvalError, OSError) as e:
        print(f"evaluate: error: {e}", file=sys.stderr)
    return 2


def run(args: EvalArgs) -> int:
    from taichi_city.env import InspectionEnv
    from taichi_city.runtime import init_taichi

    city = load_city(args.city)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.report:
        from taichi_city.report import check_writable

        check_writable(args.report)  # before any flight: OSError with one line
    init_taichi(args.device)
    cfg = EnvConfig(headings=policy_headings(args.checkpoint))  # the sweep in the policy's world of moves
    inp = PlanInput.build(city, cfg)
    bound = lower_bound(inp)
    env = InspectionEnv(city, 1, cfg, device=args.device)
    cols: dict[str, dict] = {}
    varies: dict[str, str] = {}
    sa_order = None
    report_routes: list = []
    for label, method in CLASSICAL:
        flights, order, what = classical_flights(city, inp, method, args.flights, env, args.time_limit, label,
                                                 report=bool(args.report))
        report_routes += [f["report_route"] for f in flights if "report_route" in f]
        cols[label], varies[label] = column(flights), what
        if method == "sa":
            sa_order = order
        print(f"{label}: {cols[label]['average']:,.1f} m over {cols[label]['n']} flight(s)", flush=True)
    (out / "sa_order.json").write_text(json.dumps({"order": sa_order}))
    if args.checkpoint:
        rl = {"RL only (A)": rl_flights(args, out, None, "rl_only"),
              "RL + SA (B)": rl_flights(args, out, sa_order, "rl_sa")}
        cols = {**{label: column(flights) for label, flights in rl.items()}, **cols}
        varies["RL only (A)"] = varies["RL + SA (B)"] = "sampled actions (stochastic policy)"
        if args.report:
            report_routes = [r for label, flights in rl.items() for r in rl_report_routes(args, city, label, flights)
                             ] + report_routes
    write_table(out, city.name, cols, varies, bound.total_m, args.flights, cfg.headings)
    if args.report:
        from taichi_city.report import ReportError, write_report

        try:
            write_report(args.report, city, report_routes, cells=inp.cells, grid=inp.grid, lower_bound=bound,
                         title=f"Figure 12 evaluation: {city.name}")
        except ReportError as e:
            raise EvalError(f"--report {args.report}: {e}") from None
        print(f"report: {len(report_routes)} routes -> {args.report}", flush=True)
    return 0


def ratio(a: float, b: float) -> float | None:
    """a / b, or None (a "-" cell) when b is 0 (e.g. a flight that ended at the start)."""
    return a / b if b else None


def write_table(out: Path, city_name: str, cols: dict[str, dict], varies: dict[str, str], bound: int, flights: int,
                headings: int = 4):
    ref_name = "RL only (A)" if "RL only (A)" in cols else "Sweep + NN"
    ref = cols[ref_name]
    names = list(cols)
    paper_ref = PAPER[PAPER_REF]
    paper_ratio = [[p[k] / paper_ref[k] for p in PAPER.values()] for k in range(3)]
    rows = [
        ("Average (m)", [c["average"] for c in cols.values()], [p[0] for p in PAPER.values()]),
        ("Shortest distance (m)", [c["shortest"] for c in cols.values()], [p[1] for p in PAPER.values()]),
        ("Longest distance (m)", [c["longest"] for c in cols.values()], [p[2] for p in PAPER.values()]),
        (f"Average ratio (÷ {ref_name})", [ratio(c["average"], ref["average"]) for c in cols.values()],
         paper_ratio[0]),
        (f"Shortest ratio (÷ {ref_name})", [ratio(c["shortest"], ref["shortest"]) for c in cols.values()],
         paper_ratio[1]),
        (f"Longest ratio (÷ {ref_name})", [ratio(c["longest"], ref["longest"]) for c in cols.values()],
         paper_ratio[2]),
        ("Coverage", [c["coverage"] for c in cols.values()], [None] * len(PAPER)),
        ("Success", [c["success"] for c in cols.values()], [None] * len(PAPER)),
        ("Flights (n)", [c["n"] for c in cols.values()], [PAPER_FLIGHTS] * len(PAPER)),
        ("Lower bound (m)", [bound] * len(cols), [None] * len(PAPER)),
        ("Average / lower bound - 1", [c["average"] / bound - 1 if c["coverage"] == 1.0 else None  # complete only
                                       for c in cols.values()], [None] * len(PAPER)),
    ]

    def fmt(v, row):
        if v is None:
            return "-"
        if row.startswith(("Average ratio", "Shortest ratio", "Longest ratio")):
            return f"{v:.6f}"
        if row in ("Coverage", "Success"):
            return f"{v:.4f}"
        if row.startswith("Average / lower"):
            return f"{v:+.1%}"
        if row == "Flights (n)":
            return str(int(v))
        return f"{v:,.2f}"

    header = ["", *names, *[f"paper: {p}" for p in PAPER]]
    md = [f"# Figure 12 on `{city_name}`", "",
          f"{flights} flights requested per column; what varies between flights: " +
          "; ".join(f"{k}: {v}" for k, v in varies.items()) + ". Paper columns: Shibata & Yamada, Figure 12, "
          f"their own 60-building city (for reference, not the same city unless this is paper60); their ratios "
          f"divide by their {PAPER_REF} column; '-': not measured or not stated (the gap to the lower bound: only "
          f"for columns whose flights all inspect every cell). Our columns fly the world of {headings} headings"
          + (" (45 degree turns, diagonal moves of sqrt(2) m; the paper's has 4)." if headings == 8 else
             " (the paper's)."), "",
          "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    with (out / "figure12.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for row, vals, paper in rows:
            md.append("| " + " | ".join([row, *[fmt(v, row) for v in vals], *[fmt(v, row) for v in paper]]) + " |")
            w.writerow([row, *vals, *["" if v is None else v for v in paper]])
    text = "\n".join(md) + "\n"
    (out / "figure12.md").write_text(text)
    print(text)
    plot(out / "figure12.png", city_name, cols, bound)


def plot(path: Path, city_name: str, cols: dict[str, dict], bound: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(cols) + [f"paper: {p}" for p in PAPER]
    avg = [c["average"] for c in cols.values()] + [p[0] for p in PAPER.values()]
    lo = [c["average"] - c["shortest"] for c in cols.values()] + [p[0] - p[1] for p in PAPER.values()]
    hi = [c["longest"] - c["average"] for c in cols.values()] + [p[2] - p[0] for p in PAPER.values()]
    fig, ax = plt.subplots(figsize=(9, 4.5))
    x = np.arange(len(labels))
    bars = ax.bar(x, avg, yerr=[lo, hi], capsize=4, color=["#4c72b0"] * len(cols) + ["#cccccc"] * len(PAPER))
    for b in bars[len(cols):]:
        b.set_hatch("//")
    ax.axhline(bound, color="#c44e52", ls="--", label=f"lower bound {bound:,} m")
    ax.set_xticks(x, labels, rotation=20, ha="right")
    ax.set_ylabel("path length (m)")
    ax.set_title(f"Figure 12 on {city_name}: average, shortest..longest flight")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
