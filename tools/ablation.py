"""The observation ablation: several checkpoints (one per observation variant, trained alike) flown over the
same unseen cities with the suite, in one table.

    python tools/ablation.py --variant body=runs/A/checkpoint.pt nav=runs/B/checkpoint.pt \
        --cities cities/heldout_easy --out runs/ablation

Per city and variant: greedy coverage, sampled flights at 100% (of `--flights`), mean sampled coverage, and
the mean path of the full sampled flights over the classical sweep (2-opt order). Each variant's own suite
table and routes stay under `OUT/VARIANT/`; the combined table is `OUT/ablation.md`. Errors print one line
and exit 2.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import tyro


@dataclass
class Args:
    variant: list[str] = field(default_factory=list)
    """NAME=CHECKPOINT per observation variant, all after one --variant"""
    cities: list[str] = field(default_factory=lambda: ["cities/heldout_easy"])
    """city files or folders, none of them trained on"""
    out: Path = Path("runs/ablation")
    """folder for the combined table and each variant's suite output"""
    flights: int = 10
    """sampled flights per city and variant (plus one greedy)"""
    steps_per_cell: int = 3
    """episode budget per facade cell"""


def table(names: list[str], results: dict[str, list]) -> str:
    """The combined markdown table: a row per city, a column group per variant."""
    head = ["city", "cells", "sweep (m)"] + [f"{n}: greedy / sampled full / mean cov / path vs sweep" for n in names]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    first = results[names[0]]
    for i, r in enumerate(first):
        cols = [f"`{r.city}`", f"{r.cells:,}", f"{r.sweep_path_m:,}"]
        for n in names:
            v = results[n][i]
            ratio = f"{v.sampled_over_sweep:.2f}x" if v.sampled_over_sweep else "-"
            cols.append(f"{v.greedy_coverage:.0%} / {v.sampled_full}/{v.flights} / {v.sampled_mean_coverage:.0%} / {ratio}")
        rows.append("| " + " | ".join(cols) + " |")
    totals = ["**cities passed, full sampled flights**", "", ""]
    for n in names:
        rs = results[n]
        totals.append(f"{sum(r.passed for r in rs)} passed, {sum(r.sampled_full for r in rs)}/"
                      f"{sum(r.flights for r in rs)} full, greedy 100% on {sum(r.greedy_coverage >= 1 for r in rs)}")
    rows.append("| " + " | ".join(totals) + " |")
    return "\n".join(rows) + "\n"


def main() -> int:
    args = tyro.cli(Args, description=__doc__.split("\n\n")[0])
    pairs = []
    for v in args.variant:
        name, sep, ckpt = v.partition("=")
        if not sep or not name or not ckpt:
            print(f"ablation: error: --variant {v!r}: give NAME=CHECKPOINT", file=sys.stderr)
            return 2
        if not Path(ckpt).is_file():
            print(f"ablation: error: --variant {name}: no checkpoint file {ckpt}", file=sys.stderr)
            return 2
        pairs.append((name, ckpt))
    if not pairs:
        print("ablation: error: give at least one --variant NAME=CHECKPOINT", file=sys.stderr)
        return 2
    from taichi_city.city import CityError
    from taichi_city.rl.checkpoint import CheckpointError
    from taichi_city.rl.evaluation import EvaluationError
    from taichi_city.rl.suite import SuiteError, run_suite
    from taichi_city.runtime import init_taichi

    init_taichi("cpu")
    results = {}
    try:
        for name, ckpt in pairs:
            print(f"--- {name}: {ckpt}")
            results[name] = run_suite(ckpt, args.cities, args.out / name, flights=args.flights,
                                      steps_per_cell=args.steps_per_cell)
    except (SuiteError, CityError, CheckpointError, EvaluationError) as e:
        print(f"ablation: error: {e}", file=sys.stderr)
        return 2
    names = [n for n, _ in pairs]
    text = table(names, results)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "ablation.md").write_text(
        "Variants: " + ", ".join(f"`{n}` = `{c}`" for n, c in pairs) + "\n\n" + text, encoding="utf-8")
    print(text)
    print(f"wrote {args.out / 'ablation.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
