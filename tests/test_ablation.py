"""tools/ablation.py: the combined table from suite rows, and its one-line refusals."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from taichi_city.rl.suite import CityResult

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
import ablation  # noqa: E402


def row(city: str, greedy: float, full: int, passed: bool, ratio: float | None) -> CityResult:
    return CityResult(city=city, file=f"{city}.json", buildings=3, cells=500, greedy_coverage=greedy, greedy_path_m=700.0,
                      loop_breaks=0, argmax_coverage=greedy, argmax_path_m=700.0, sampled_full=full, flights=10, sampled_mean_coverage=0.9, sampled_full_mean_path_m=650.0,
                      sweep_path_m=640, sweep_coverage=1.0, lower_bound_m=600, greedy_over_sweep=None,
                      sampled_over_sweep=ratio, passed=passed, fly_s=1.0, plan_s=0.0)


def test_table_has_a_row_per_city_and_a_total_per_variant():
    results = {"body": [row("a", 0.5, 3, False, 1.2), row("b", 1.0, 10, True, 1.01)],
               "nav": [row("a", 1.0, 10, True, 1.0), row("b", 1.0, 9, True, 1.05)]}
    text = ablation.table(["body", "nav"], results)
    lines = text.strip().splitlines()
    assert len(lines) == 2 + 2 + 1
    assert "50% / 3/10 / 90% / 1.20x" in lines[2] and "100% / 10/10 / 90% / 1.00x" in lines[2]
    assert "1 passed, 13/20 full, greedy 100% on 1" in lines[-1] and "2 passed, 19/20 full, greedy 100% on 2" in lines[-1]


def test_bad_variants_are_refused_in_one_line(tmp_path):
    for variant, words in (("nonsense", "NAME=CHECKPOINT"), (f"x={tmp_path / 'none.pt'}", "no checkpoint file")):
        r = subprocess.run([sys.executable, "tools/ablation.py", "--variant", variant, "--out", str(tmp_path)],
                           capture_output=True, text=True, cwd=ROOT)
        assert r.returncode == 2 and words in r.stderr and "Traceback" not in r.stderr
