"""tools/bench_env.py run as a user would, at a tiny size: the table, the pooled row, the profile and its
argument checks."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CITY = "cities/curriculum/01_1_building.json"


def bench(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "tools/bench_env.py", "--city", CITY, *args], capture_output=True,
                          text=True, timeout=600, cwd=ROOT)


def test_bench_env_prints_both_steps_and_the_profile():
    r = bench("--envs", "4", "--seconds", "0.05", "--repeats", "1", "--profile-envs", "4", "--warmup-steps", "5",
              "--reference-envs", "2", "--workloads", "route", "--pool", "2", "--pool-envs", "4", "--no-camera",
              "--headings-envs", "4")
    assert r.returncode == 0, r.stdout + r.stderr
    eight = re.search(r"route \|\s+4 \|\s+([\d,]+) \|\s+([\d,]+) \|\s+([\d.]+)x\s*$", r.stdout.split("8 headings beside 4")[1], re.M)
    assert "8-heading route: the 8-heading sweep's" in r.stdout
    assert eight and all(float(g.replace(",", "")) > 0 for g in eight.groups()), r.stdout
    pooled = re.search(r"single city \|\s+([\d,]+) \|.*\n\s+pool of 2 \|\s+([\d,]+) \|", r.stdout)
    assert pooled and all(int(g.replace(",", "")) > 0 for g in pooled.groups()), r.stdout
    assert re.search(r"a city swap .*: [\d.]+ ms, no compilation", r.stdout), r.stdout
    row = re.search(r"route \|\s+4 \|\s+([\d,]+) \|\s+([\d,]+) \|\s+([\d.]+)x", r.stdout)
    assert row and all(float(g.replace(",", "")) > 0 for g in row.groups()), r.stdout
    profile = re.search(r"route: step ([\d.]+) ms = (.*)", r.stdout)
    assert profile, r.stdout
    for part in ("rays", "inspection", "target", "observation", "reset", "rest"):
        assert re.search(rf"{part} -?[\d.]+ \(-?\d+%\)", profile.group(2)), profile.group(2)


def test_bench_env_refuses_bad_arguments_in_one_line():
    for args, message in ((["--seconds", "0"], "--seconds must be positive"),
                          (["--envs", "0"], "--envs must list positive counts"),
                          (["--city", "no/such.json"], "no/such.json"),
                          (["--pool", "8", "--pool-envs", "4"], "--pool-envs at least --pool")):
        r = bench(*args)
        assert r.returncode != 0 and message in r.stderr and "Traceback" not in r.stderr, r.stderr
