"""agents/ppo_taichi.py: CLI smoke runs at tiny sizes (as a user runs it), GAE against a plain loop, the
zero-copy write into rollout views, checkpoint refusal and the NaN stop.

Every run here uses the same tiny city and 4 envs, so Taichi's offline cache compiles the env once.
"""

import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "agents" / "ppo_taichi.py"
_spec = importlib.util.spec_from_file_location("ppo_taichi", SCRIPT)
ppo = importlib.util.module_from_spec(_spec)
sys.modules["ppo_taichi"] = ppo  # dataclasses look the module up
_spec.loader.exec_module(ppo)

TINY_CITY = {
    "name": "tiny",
    "size": [12, 12, 6],
    "cell": [1, 2],
    "start": [0.5, 0.5, 0.5],
    "buildings": [{"min": [4, 4, 0], "max": [8, 8, 4]}],
}
N = 4
SMALL = ["--num-envs", str(N), "--num-steps", "16", "--num-minibatches", "2", "--hidden", "32",
         "--no-progress", "--checkpoint-every", "1", "--seed", "0"]  # seed 0 like conftest: one Taichi cache entry


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=900,
                          cwd=ROOT)


@pytest.fixture(scope="module")
def city_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("city") / "tiny.json"
    path.write_text(json.dumps(TINY_CITY))
    return path


@pytest.fixture(scope="module")
def trained(city_file, tmp_path_factory) -> Path:
    """A 3-iteration training run; returns its checkpoint."""
    runs = tmp_path_factory.mktemp("runs")
    r = run("--city", str(city_file), "--total-timesteps", str(3 * 16 * N), "--runs-dir", str(runs), *SMALL)
    assert r.returncode == 0, r.stdout + r.stderr
    (ckpt,) = runs.glob("*/checkpoint.pt")
    return ckpt


def test_help_lists_field_docstrings():
    r = run("--help")
    assert r.returncode == 0, r.stderr
    assert "advance to the next stage when the success rate" in r.stdout


def test_train_writes_checkpoint_and_tensorboard(trained):
    ckpt = torch.load(trained, weights_only=True)
    assert ckpt["global_step"] == 3 * 16 * N and ckpt["iteration"] == 3 and ckpt["stage"] == 0
    assert {"agent", "optimizer", "args", "env_config", "obs_layout"} <= ckpt.keys()
    assert not list(trained.parent.glob("*.tmp")), "atomic write left its temporary file"
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tags = set(EventAccumulator(str(trained.parent)).Reload().Tags()["scalars"])
    for tag in ("charts/episodic_return", "charts/success_rate", "charts/coverage", "charts/path_length_m",
                "charts/curriculum_stage", "charts/SPS", "losses/value_loss", "losses/policy_loss",
                "losses/entropy", "losses/approx_kl"):
        assert tag in tags, tag


def test_resume_goes_on(trained, city_file, tmp_path):
    r = run("--city", str(city_file), "--resume", str(trained), "--total-timesteps", str(5 * 16 * N),
            "--runs-dir", str(tmp_path), *SMALL)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "resumed" in r.stdout
    ckpt = torch.load(tmp_path / trained.parent.name / "checkpoint.pt", weights_only=True)
    assert ckpt["global_step"] == 5 * 16 * N and ckpt["iteration"] == 5


def test_eval_writes_routes_and_summary(trained, city_file, tmp_path):
    from taichi_city.routes import read_route_csv

    out = tmp_path / "eval"
    r = run("--eval", "--checkpoint", str(trained), "--city", str(city_file), "--episodes", str(N),
            "--out", str(out), "--stochastic", "--seed", "0", "--no-export-pictures")
    assert r.returncode == 0, r.stdout + r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["episodes"]) == N and summary["policy"] == "stochastic"
    assert set(summary["path_length_m"]) == {"mean", "shortest", "longest"}
    for ep in summary["episodes"]:
        poses = read_route_csv(out / ep["route"])
        assert len(poses) == ep["steps"] + 1  # the start pose, then one row per step
        assert tuple(poses[0]) == (0, 0, 0, 0)
        assert 0.0 <= ep["coverage"] <= 1.0
        # The export replays the route with the env's rules: it must see what the flight saw.
        assert ep["replay_coverage"] == pytest.approx(ep["coverage"], abs=1e-6)
        assert (out / ep["export"] / "coverage.ply").exists() and (out / ep["export"] / "route.ply").exists()


def test_mismatched_checkpoint_is_refused(trained, city_file, tmp_path):
    r = run("--city", str(city_file), "--resume", str(trained), "--ray-elevations-deg", "0",
            "--runs-dir", str(tmp_path), *SMALL)
    assert r.returncode != 0
    assert "refusing checkpoint" in r.stderr and "observation layout" in r.stderr


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(trained, city_file, tmp_path):
    ckpt = tmp_path / trained.parent.name / "checkpoint.pt"
    ckpt.parent.mkdir()
    shutil.copy(trained, ckpt)
    before = ckpt.read_bytes()
    r = run("--city", str(city_file), "--resume", str(ckpt), "--reward-scale", "nan",
            "--total-timesteps", str(10 * 16 * N), "--runs-dir", str(tmp_path), *SMALL)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "loss is not finite" in r.stderr
    assert ckpt.read_bytes() == before


def plain_gae(rewards, values, dones, next_value, gamma, lam):
    """Per env and per episode: advantage = sum over l of (gamma lam)^l delta_{t+l}, written out."""
    T, n = rewards.shape
    adv = torch.zeros(T, n, dtype=torch.float64)
    for e in range(n):
        for t in range(T):
            total, weight = 0.0, 1.0
            for u in range(t, T):
                ended = bool(dones[u, e])
                nv = 0.0 if ended else (float(next_value[e]) if u == T - 1 else float(values[u + 1, e]))
                delta = float(rewards[u, e]) + gamma * nv - float(values[u, e])
                total += weight * delta
                weight *= gamma * lam
                if ended:
                    break
            adv[t, e] = total
    return adv


def test_gae_matches_plain_loop():
    g = torch.Generator().manual_seed(0)
    T, n = 9, 5
    rewards, values = torch.randn(T, n, generator=g), torch.randn(T, n, generator=g)
    dones = (torch.rand(T, n, generator=g) < 0.25).float()
    next_value = torch.randn(n, generator=g)
    fast = ppo.compute_gae(rewards.double(), values.double(), dones.double(), next_value.double(), 0.99, 0.95)
    torch.testing.assert_close(fast, plain_gae(rewards, values, dones, next_value, 0.99, 0.95))


def test_env_writes_into_rollout_views(city_file):
    """The zero-copy contract the rollout relies on: stepping into buffer views equals the env's own."""
    from taichi_city.city import load_city
    from taichi_city.config import FINAL_STATS
    from taichi_city.env import InspectionEnv, StepOutputs

    city = load_city(city_file)
    a, b = InspectionEnv(city, N), InspectionEnv(city, N)
    T = 40
    obs = torch.zeros(T + 1, N, a.obs_dim)
    rew, term, trunc = torch.zeros(T, N), torch.zeros(T, N, dtype=torch.bool), torch.zeros(T, N, dtype=torch.bool)
    final = torch.zeros(T, N, len(FINAL_STATS))
    pose = torch.zeros(N, 4, dtype=torch.int32)
    a.reset(obs[0])
    b.reset()
    torch.testing.assert_close(obs[0], b.outputs.obs)
    g = torch.Generator().manual_seed(1)
    for t in range(T):
        act = torch.randint(0, 8, (N,), generator=g, dtype=torch.int32)
        a.step(act, StepOutputs(obs[t + 1], rew[t], term[t], trunc[t], final[t], pose,
                                torch.zeros(N, dtype=torch.int32), torch.zeros(N, a.obs_dim)))
        ref = b.step(act)
        torch.testing.assert_close(obs[t + 1], ref.obs)
        torch.testing.assert_close(rew[t], ref.reward)
        assert torch.equal(term[t], ref.terminated) and torch.equal(trunc[t], ref.truncated)
        done = ref.terminated | ref.truncated
        torch.testing.assert_close(final[t][done], ref.final[done])
    assert obs[0].abs().sum() > 0 and obs[1:].abs().sum() > 0


def test_stage_success_takes_each_envs_latest_episode():
    stage = ppo.StageSuccess(num_envs=3, min_episodes=3, device=torch.device("cpu"))
    dones = torch.tensor([[0, 1, 0], [0, 0, 0], [0, 1, 0]], dtype=torch.float32)  # (T=3, N=3)
    success = torch.tensor([[0, 1, 0], [0, 0, 0], [0, 0, 0]], dtype=torch.float32)
    stage.update(dones, success)  # env 1: a success, then a failure; envs 0 and 2 still on their first
    assert stage.rate() == (0.0, False)
    stage.update(torch.tensor([[1, 0, 1]], dtype=torch.float32), torch.tensor([[1, 0, 1]], dtype=torch.float32))
    assert stage.rate() == (pytest.approx(2 / 3), True)
    stage.clear()
    assert stage.rate() == (0.0, False)


def test_stage_success_does_not_trust_the_quick_first_episodes():
    """A stage's first finished episodes are the quick successes; the envs still flying (here the slow
    failures) must keep the rate at what they will make it, not 100%."""
    stage = ppo.StageSuccess(num_envs=10, min_episodes=5, device=torch.device("cpu"))
    dones = torch.zeros(32, 10)
    dones[20, :5] = 1  # five envs succeed after 21 steps
    stage.update(dones, dones.clone())
    assert stage.rate() == (0.5, True)


def test_curriculum_advances_to_the_next_stage(city_file, tmp_path):
    manifest = tmp_path / "curriculum.json"
    manifest.write_text(json.dumps({"stages": [{"name": "a", "city": str(city_file)},
                                               {"name": "b", "cities": [str(city_file)] * 2}]}))
    runs = tmp_path / "runs"
    r = run("--curriculum", str(manifest), "--curriculum-threshold", "0", "--curriculum-min-episodes", "1",
            "--steps-per-cell", "1", "--total-timesteps", str(4 * 16 * N), "--runs-dir", str(runs), *SMALL)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "-> stage 1 b" in r.stdout + r.stderr
    (run_dir,) = runs.iterdir()
    assert (run_dir / "stage0.pt").exists()
    assert ppo.load_checkpoint(str(run_dir / "checkpoint.pt"))["stage"] == 1
    # one step per cell: every episode is truncated, none succeeds, so a real threshold holds the stage
    runs = tmp_path / "runs_held"
    r = run("--curriculum", str(manifest), "--curriculum-threshold", "0.5", "--curriculum-min-episodes", "1",
            "--steps-per-cell", "1", "--total-timesteps", str(4 * 16 * N), "--runs-dir", str(runs), *SMALL)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "-> stage" not in r.stdout + r.stderr
    (run_dir,) = runs.iterdir()
    assert ppo.load_checkpoint(str(run_dir / "checkpoint.pt"))["stage"] == 0


def test_city_mix_steps_each_city_in_its_slice(city_file, tmp_path):
    """Two cities in one rollout: each slice of the env axis sees exactly what its own env would."""
    from taichi_city.city import load_city
    from taichi_city.config import FINAL_STATS, EnvConfig
    from taichi_city.env import InspectionEnv, StepOutputs

    other = tmp_path / "other.json"
    other.write_text(json.dumps(dict(TINY_CITY, buildings=[{"min": [2, 6, 0], "max": [5, 9, 3]}])))
    cfg = EnvConfig()
    mix = ppo.CityMix([str(city_file), str(other)], 2 * N, cfg, "cpu", None)
    alone = [InspectionEnv(load_city(c), N, cfg=cfg) for c in (city_file, other)]
    assert [(lo, hi) for _, lo, hi in mix.parts] == [(0, N), (N, 2 * N)]
    obs = torch.zeros(2 * N, mix.obs_dim)
    mix.reset(obs)
    for env in alone:
        env.reset()
    g = torch.Generator().manual_seed(3)
    out = StepOutputs(obs, torch.zeros(2 * N), torch.zeros(2 * N, dtype=torch.bool), torch.zeros(2 * N, dtype=torch.bool),
                      torch.zeros(2 * N, len(FINAL_STATS)), torch.zeros(2 * N, 4, dtype=torch.int32),
                      torch.zeros(2 * N, dtype=torch.int32), torch.zeros(2 * N, mix.obs_dim))
    for _ in range(60):
        act = torch.randint(0, 8, (2 * N,), generator=g, dtype=torch.int32)
        mix.step(act, out)
        for k, env in enumerate(alone):
            ref = env.step(act[k * N:(k + 1) * N].contiguous())
            for name in ("obs", "reward", "terminated", "truncated", "final", "pose"):
                torch.testing.assert_close(getattr(out, name)[k * N:(k + 1) * N], getattr(ref, name))
