"""Learning curves from TensorBoard scalars into a PNG.

    python agents/plot_curves.py --runs runs/RUN [runs/RUN2 ...] --out docs/ppo_one_building.png
    python agents/plot_curves.py --runs runs/A runs/B --labels "1 process" "2 processes" --x minutes
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import tyro  # noqa: E402
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # noqa: E402

PANELS = (  # (tags, the first one a run has is plotted; title)
    (("charts/coverage",), "coverage (mean of finished episodes)"),
    (("charts/success_rate_stage", "charts/success_rate_window"), "success rate (100% coverage), curriculum's estimate"),
    (("charts/path_length_m",), "path length (m)"),
    (("charts/episodic_return",), "return (paper reward units)"),
    (("charts/difficulty", "charts/curriculum_stage"), "curriculum: difficulty (drawn cities) or stage"),
    (("losses/entropy",), "policy entropy"),
)


@dataclass
class PlotArgs:
    runs: list[str]
    """TensorBoard run folders, plotted one after the other (e.g. a run and the run that went on from it)"""
    out: str = "docs/ppo_curve.png"
    """PNG to write"""
    title: str = ""
    """figure title"""
    labels: list[str] = field(default_factory=list)
    """legend label per run (default: folder names)"""
    x: Literal["steps", "minutes"] = "steps"
    """horizontal axis: env steps, or wall-clock minutes since each run's first logged iteration"""


def main() -> None:
    a = tyro.cli(PlotArgs)
    for run in a.runs:
        if not Path(run).is_dir() or not any(Path(run).glob("events.out.tfevents.*")):
            sys.exit(f"--runs {run}: not a folder with TensorBoard event files")
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5), sharex=True)
    for r, run in enumerate(a.runs):
        ea = EventAccumulator(run, size_guidance={"scalars": 0}).Reload()
        label = a.labels[r] if r < len(a.labels) else run.rstrip("/").split("/")[-1]
        for ax, (tags, name) in zip(axes.flat, PANELS):
            tag = next((t for t in tags if t in ea.Tags()["scalars"]), None)
            if tag:
                ev = ea.Scalars(tag)
                t0 = ea.Scalars("charts/SPS")[0].wall_time if "charts/SPS" in ea.Tags()["scalars"] else ev[0].wall_time
                xs = [e.step / 1e6 for e in ev] if a.x == "steps" else [(e.wall_time - t0) / 60 for e in ev]
                ax.plot(xs, [e.value for e in ev], lw=1, label=label)
            ax.set_title(name, fontsize=10)
            ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("env steps (millions)" if a.x == "steps" else "wall-clock minutes")
    if len(a.runs) > 1:
        axes[0, 0].legend(fontsize=8)
    fig.suptitle(a.title or "PPO on the Taichi inspection env")
    fig.tight_layout()
    fig.savefig(a.out, dpi=110)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
