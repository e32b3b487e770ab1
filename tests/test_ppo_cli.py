"""agents/ppo_taichi.py run as a user runs it, at tiny sizes: the SIGTERM checkpoint and an exact
resume, `--init-from` with `--start-stage` and a curriculum advance at a non-zero threshold, then the
scripts around it (agents/plot_curves.py, tools/bench_env.py, tools/bench_ppo.py).

Every training run uses the bundled one-building city, 8 envs and the body observation, so Taichi's
offline cache compiles the env once for all of them, and one torch thread (tiny networks on a shared
host: more threads only wait for each other).
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "agents" / "ppo_taichi.py"
CITY = str(ROOT / "cities" / "curriculum" / "01_1_building.json")
TRAINED = ROOT / "checkpoints" / "ppo_body_one_building.pt"  # learned this city (body preset, 2 x 256)
N, T = 8, 4
ITERATIONS = 30
TINY = ["--city", CITY, "--num-envs", str(N), "--num-steps", str(T), "--num-minibatches", "2", "--hidden", "32",
        "--no-progress", "--seed", "0", "--threads", "1", "--checkpoint-every", "1", "--total-timesteps", str(ITERATIONS * N * T)]


def run(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def scalars(run_dir: Path, tag: str) -> dict[int, float]:
    """A TensorBoard scalar by step, over every event file of the folder (a resumed run adds one)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out: dict[int, float] = {}
    for events in sorted(run_dir.glob("events.out.tfevents.*")):
        ea = EventAccumulator(str(events), size_guidance={"scalars": 0}).Reload()
        if tag in ea.Tags()["scalars"]:
            out.update({e.step: e.value for e in ea.Scalars(tag)})
    return out


def assert_same_training(a: dict, b: dict) -> None:
    """Bit-identical networks and Adam state, same step and iteration."""
    assert (a["global_step"], a["iteration"]) == (b["global_step"], b["iteration"])
    for k in a["agent"]:
        assert torch.equal(a["agent"][k], b["agent"][k]), k
    sa, sb = a["optimizer"]["state"], b["optimizer"]["state"]
    assert sa.keys() == sb.keys()
    for i in sa:
        for k in sa[i]:
            assert torch.equal(torch.as_tensor(sa[i][k]), torch.as_tensor(sb[i][k])), (i, k)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> Path:
    """The reference: the whole run in one go. Returns its run folder."""
    runs = tmp_path_factory.mktemp("uninterrupted")
    r = run(str(SCRIPT), *TINY, "--runs-dir", str(runs))
    assert r.returncode == 0, r.stdout + r.stderr
    (run_dir,) = runs.iterdir()
    return run_dir


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory) -> tuple[Path, Path, dict]:
    """The same command stopped by SIGTERM once training is under way, sent twice at once as `timeout`
    delivers it (to the process, then to its process group): still one stop, with its checkpoint. Returns
    the checkpoint, a copy of it taken before any resume, and the output."""
    runs = tmp_path_factory.mktemp("interrupted")
    proc = subprocess.Popen([sys.executable, str(SCRIPT), *TINY, "--runs-dir", str(runs)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT)
    deadline = time.monotonic() + 300
    while not list(runs.glob("*/checkpoint.pt")):  # the first iteration is done: training is under way
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=300)
    (ckpt_path,) = runs.glob("*/checkpoint.pt")
    copy = tmp_path_factory.mktemp("copy") / "checkpoint.pt"
    copy.write_bytes(ckpt_path.read_bytes())
    return ckpt_path, copy, {"rc": proc.returncode, "stdout": out, "stderr": err}


def test_sigterm_saves_and_the_resumed_run_is_exactly_the_uninterrupted_one(uninterrupted, interrupted):
    ckpt_path, _copy, r = interrupted
    assert r["rc"] == 0, r
    assert "interrupted: step" in r["stdout"] and "Traceback" not in r["stderr"]
    stopped = torch.load(ckpt_path, weights_only=True)
    assert 1 <= stopped["iteration"] < ITERATIONS, "the run ended before SIGTERM arrived: make it longer"
    assert stopped["global_step"] == stopped["iteration"] * N * T

    runs = ckpt_path.parent.parent
    r = run(str(SCRIPT), *TINY, "--runs-dir", str(runs), "--resume", str(ckpt_path))
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"resumed {ckpt_path}: step {stopped['global_step']:,}" in r.stdout
    assert "note:" not in r.stderr, r.stderr  # the env and generator state fitted
    assert list(runs.iterdir()) == [ckpt_path.parent], "the resumed run went to another folder"
    resumed = torch.load(ckpt_path, weights_only=True)
    reference = torch.load(uninterrupted / "checkpoint.pt", weights_only=True)
    assert_same_training(resumed, reference)
    # ... and logged the same statistics at every iteration, before and after the interruption
    for tag in ("losses/value_loss", "losses/approx_kl", "charts/learning_rate"):
        assert scalars(ckpt_path.parent, tag) == scalars(uninterrupted, tag), tag
    assert len(scalars(uninterrupted, "losses/value_loss")) == ITERATIONS


@pytest.mark.slow
def test_a_resume_without_the_saved_state_is_not_exact(uninterrupted, interrupted, tmp_path):
    """The exactness test above can fail: resumed without the envs' and generators' state (as from an
    older checkpoint), the same run ends with other weights."""
    _ckpt, copy, _r = interrupted
    state = torch.load(copy, weights_only=True)
    del state["resume"]
    path = tmp_path / "checkpoint.pt"
    torch.save(state, path)
    r = run(str(SCRIPT), *TINY, "--runs-dir", str(tmp_path / "runs"), "--resume", str(path))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "no env or generator state" in r.stderr
    (final,) = (tmp_path / "runs").glob("*/checkpoint.pt")
    resumed = torch.load(final, weights_only=True)
    reference = torch.load(uninterrupted / "checkpoint.pt", weights_only=True)
    assert resumed["global_step"] == reference["global_step"]
    assert not all(torch.equal(resumed["agent"][k], reference["agent"][k]) for k in reference["agent"])


def test_init_from_at_a_later_stage_then_advance_at_a_threshold(tmp_path):
    """`--init-from` a policy that learned the city, `--start-stage 1` of three, threshold 0.5: the run
    starts at stage 1 with those networks (a fresh network never inspects all 160 cells), a fresh
    optimiser and step count, and moves to stage 2 at the first iteration whose success rate is at
    least 0.5 (after at least 4 episodes), not before."""
    manifest = tmp_path / "three_stages.json"
    manifest.write_text(json.dumps({"stages": [{"name": n, "city": CITY} for n in ("a", "b", "c")]}))
    runs = tmp_path / "runs"
    steps = 64
    r = run(str(SCRIPT), "--curriculum", str(manifest), "--start-stage", "1", "--init-from", str(TRAINED),
            "--num-envs", str(N), "--num-steps", str(steps), "--num-minibatches", "2", "--no-progress", "--seed", "0",
            "--threads", "1", "--obs-preset", "body",
            "--curriculum-threshold", "0.5", "--curriculum-min-episodes", "4", "--learning-rate", "1e-9",
            "--total-timesteps", str(5 * N * steps), "--checkpoint-every", "100", "--runs-dir", str(runs))
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"networks from {TRAINED}" in r.stdout
    (run_dir,) = runs.iterdir()
    stage, rate = scalars(run_dir, "charts/curriculum_stage"), scalars(run_dir, "charts/success_rate_stage")
    episodes = scalars(run_dir, "charts/episodes")
    steps_logged = sorted(stage)
    assert stage[steps_logged[0]] == 1, "did not start at --start-stage 1"
    assert stage[steps_logged[-1]] == 2, f"never advanced: {r.stdout}"
    last_at_1 = max(s for s in steps_logged if stage[s] == 1)  # the iteration that decided to advance
    assert rate[last_at_1] >= 0.5
    seen = 0
    for s in steps_logged:
        if s == last_at_1:
            break
        seen += episodes.get(s, 0)
        assert rate[s] < 0.5 or seen < 4, f"should have advanced at step {s}"
    assert "-> stage 2 c" in r.stdout
    stage1 = torch.load(run_dir / "stage1.pt", weights_only=True)
    assert stage1["stage"] == 1 and stage1["global_step"] == last_at_1
    final = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert final["stage"] == 2 and final["global_step"] == 5 * N * steps  # counted from 0, not the source's
    adam_steps = {int(torch.as_tensor(s["step"])) for s in final["optimizer"]["state"].values()}
    assert adam_steps == {5 * 3 * 2}, adam_steps  # 5 iterations x 3 epochs x 2 minibatches: a fresh optimiser
    source = torch.load(TRAINED, weights_only=True)["agent"]
    for k in source:  # learning rate 1e-9: still the source's networks
        assert torch.allclose(final["agent"][k], source[k], atol=1e-5), k


def test_curriculum_threshold_rule():
    """The rule at a non-zero threshold, on synthetic episode ends: 3 of 8 envs' latest episodes
    succeeded (0.375) does not move at 0.5, 4 of 8 does, and not before `min_episodes` episodes."""
    from taichi_city.rl.curriculum import Curriculum, one_city

    stages = one_city(CITY) * 2
    cur = Curriculum(stages, 0, 8, threshold=0.5, min_episodes=6, device="cpu")
    dones = torch.zeros(2, 8)
    success = torch.zeros(2, 8)
    dones[1, :5] = 1  # five episodes end, four of them successes: 0.5, but fewer than 6 episodes
    success[1, :4] = 1
    rate, advance = cur.update(dones, success)
    assert rate == 0.5 and not advance
    dones = torch.zeros(2, 8)
    dones[0, 4] = 1  # env 4 ends again, a failure: still 4 of 8, now 6 episodes
    rate, advance = cur.update(dones, torch.zeros(2, 8))
    assert rate == 0.5 and advance
    cur = Curriculum(stages, 0, 8, threshold=0.5, min_episodes=0, device="cpu")
    dones, success = torch.zeros(1, 8), torch.zeros(1, 8)
    dones[0, :8] = 1
    success[0, :3] = 1
    assert cur.update(dones, success) == (0.375, False)
    success[0, 3] = 1
    assert cur.update(dones, success) == (0.5, True)


# ------------------------------------------------------------------------------------------ scripts


def test_plot_curves_on_a_tiny_run(uninterrupted, tmp_path):
    out = tmp_path / "curve.png"
    r = run(str(ROOT / "agents" / "plot_curves.py"), "--runs", str(uninterrupted), "--out", str(out), "--title", "tiny")
    assert r.returncode == 0, r.stdout + r.stderr
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    import struct

    width, height = struct.unpack(">II", data[16:24])
    assert (width, height) == (1430, 715)  # 13 x 6.5 inches at 110 dpi


def test_bench_env_tiny():
    r = run(str(ROOT / "tools" / "bench_env.py"), "--city", CITY, "--envs", "1", str(N), "--seconds", "0.1",
            "--repeats", "1", "--workloads", "random", "--profile-envs", "0", "--reference-envs", "2",
            "--pool", "0", "--camera-envs", "1")  # the pooled row: tests/test_env_bench.py (its default is 64 x 4,096)
    assert r.returncode == 0, r.stdout + r.stderr
    rows = {}
    for line in r.stdout.splitlines():
        cols = [c.strip() for c in line.split("|")]
        if len(cols) > 3 and cols[1] in ("1", str(N)):
            rows[cols[1]] = cols
    assert rows.keys() == {"1", str(N)}, r.stdout
    for cols in rows.values():  # a table row: steps/s figures, all positive
        figures = [float(c.replace(",", "")) for c in cols[2:] if c.replace(",", "").replace(".", "").isdigit()]
        assert figures and all(f > 0 for f in figures), cols


@pytest.mark.slow  # about 35 s even at this size: it starts PPO in a subprocess twice and times the update alone
def test_bench_ppo_tiny():
    r = run(str(ROOT / "tools" / "bench_ppo.py"), "--city", CITY, "--num-envs", str(N), "--num-steps", str(T),
            "--iterations", "1", "--repeats", "2", "--hidden", "32", "--threads", "1", "--no-compare-one-thread",
            "--no-variants")
    assert r.returncode == 0, r.stdout + r.stderr
    rows = [re.split(r"\s{2,}", line.strip()) for line in r.stdout.splitlines()]  # what, SPS, notes
    sps = {cols[0]: float(cols[1].replace(",", "")) for cols in rows
           if len(cols) >= 2 and re.fullmatch(r"[\d,]+(\.\d+)?", cols[1])}
    for prefix in ("env only", "rollout", "PPO"):  # the env, the env with the policy, PPO as a user runs it
        figures = [v for k, v in sps.items() if k.startswith(prefix)]
        assert figures and all(f > 0 for f in figures), (prefix, r.stdout)


def test_stop_request_takes_a_repeated_signal_for_one():
    """`StopRequest`: the first signal asks for a stop, the same signal again within a second changes nothing
    (`timeout` sends it to the process and to its group), a later one stops at once."""
    from taichi_city.rl.checkpoint import StopRequest

    now = [100.0]
    stop = StopRequest(repeat_s=1.0, clock=lambda: now[0])
    assert not stop.asked
    stop(signal.SIGTERM, None)
    assert stop.asked
    now[0] += 0.001
    stop(signal.SIGTERM, None)  # the same signal delivered twice
    now[0] += 2.0
    with pytest.raises(KeyboardInterrupt):
        stop(signal.SIGINT, None)
