"""agents/ppo_taichi.py and taichi_city.rl: CLI smoke runs at tiny sizes (as a user runs it), GAE against a
plain loop, the zero-copy write into rollout views, the curriculum and its manifest validator, evaluation
by import (its coverage from the rollout checked against an independent replay), the bundled checkpoints,
checkpoint refusal and the NaN stop.

Every run here uses the same tiny city and 4 envs, so Taichi's offline cache compiles the env once.
"""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from taichi_city.city import CityError, load_city
from taichi_city.config import FINAL_STATS, EnvConfig
from taichi_city.env import InspectionEnv, StepOutputs
from taichi_city.rl.agent import compute_gae
from taichi_city.rl.checkpoint import load_checkpoint
from taichi_city.rl.curriculum import CityMix, Curriculum, ManifestError, StageSuccess, load_manifest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "agents" / "ppo_taichi.py"

TINY_CITY = {
    "name": "tiny",
    "size": [12, 12, 6],
    "cell": [1, 2],
    "start": [0.5, 0.5, 0.5],
    "buildings": [{"min": [4, 4, 0], "max": [8, 8, 4]}],
}
N = 4
SMALL = ["--num-envs", str(N), "--num-steps", "16", "--num-minibatches", "2", "--hidden", "32",
         "--no-progress", "--checkpoint-every", "1", "--seed", "0",  # seed 0 like conftest: one Taichi cache entry
         "--obs-preset", "body"]  # unmasked: a fresh policy flies out of the field, so episodes end within 3 iterations


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=900,
                          cwd=ROOT)


def outputs(n: int, obs_dim: int, **views) -> StepOutputs:
    """Fresh step output tensors for `n` envs, or the given views."""
    fresh = dict(obs=torch.zeros(n, obs_dim), reward=torch.zeros(n), terminated=torch.zeros(n, dtype=torch.bool),
                 truncated=torch.zeros(n, dtype=torch.bool), final=torch.zeros(n, len(FINAL_STATS)),
                 pose=torch.zeros(n, 4, dtype=torch.int32), cell=torch.zeros(n, dtype=torch.int32),
                 final_obs=torch.zeros(n, obs_dim))
    return StepOutputs(**(fresh | views))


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
    text = " ".join(r.stdout.replace("│", " ").split())  # tyro wraps the help in a box of the terminal's width
    assert "advance to the next stage when the success rate" in text
    assert "split evenly over the processes" in text  # --num-envs is global
    assert "bf16 where the hardware has it" in text


def test_train_writes_checkpoint_and_tensorboard(trained):
    ckpt = torch.load(trained, weights_only=True)
    assert ckpt["global_step"] == 3 * 16 * N and ckpt["iteration"] == 3 and ckpt["stage"] == 0
    assert {"agent", "optimizer", "args", "env_config", "obs_layout"} <= ckpt.keys()
    assert ckpt["args"]["local_num_envs"] == N and ckpt["args"]["world_size"] == 1
    assert not list(trained.parent.glob("*.tmp")), "atomic write left its temporary file"
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tags = set(EventAccumulator(str(trained.parent)).Reload().Tags()["scalars"])
    for tag in ("charts/episodic_return", "charts/success_rate", "charts/coverage", "charts/path_length_m",
                "charts/curriculum_stage", "charts/SPS", "losses/value_loss", "losses/policy_loss",
                "losses/entropy", "losses/approx_kl", "perf/update_s"):
        assert tag in tags, tag


def test_resume_goes_on(trained, city_file, tmp_path):
    r = run("--city", str(city_file), "--resume", str(trained), "--total-timesteps", str(5 * 16 * N),
            "--runs-dir", str(tmp_path), *SMALL)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "resumed" in r.stdout
    ckpt = torch.load(tmp_path / trained.parent.name / "checkpoint.pt", weights_only=True)
    assert ckpt["global_step"] == 5 * 16 * N and ckpt["iteration"] == 5


def test_eval_coverage_from_the_rollout_matches_a_replay(trained, city_file, tmp_path):
    """Evaluation builds its coverage exports from the cells its own rollout inspected; an independent
    replay of each written route in a fresh env must find the same cells at the same steps."""
    from taichi_city.routes import read_route_csv, replay_route

    out = tmp_path / "eval"
    r = run("--eval", "--checkpoint", str(trained), "--city", str(city_file), "--episodes", str(N),
            "--out", str(out), "--stochastic", "--seed", "0", "--no-export-pictures", "--steps-per-cell", "2")
    assert r.returncode == 0, r.stdout + r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["episodes"]) == N and summary["policy"] == "stochastic"
    assert set(summary["path_length_m"]) == {"mean", "shortest", "longest"}
    replayer = InspectionEnv(load_city(city_file), 1, cfg=EnvConfig(max_steps=10_000))
    for ep in summary["episodes"]:
        poses = read_route_csv(out / ep["route"])
        assert len(poses) == ep["steps"] + 1  # the start pose, then one row per step
        assert tuple(poses[0]) == (0, 0, 0, 0)
        replay = replay_route(replayer, poses)
        cells = np.loadtxt(out / ep["export"] / "coverage_cells.csv", delimiter=",", skiprows=1, ndmin=2)
        export = json.loads((out / ep["export"] / "coverage.json").read_text())
        assert export["inspected"] == replay.inspected.sum() == ep["inspected_cells"]
        assert ep["coverage"] == pytest.approx(replay.coverage, abs=1e-6)
        assert ep["path_length_m"] == replay.path_length_m
        np.testing.assert_array_equal(cells[:, -1], replay.inspected_step)  # per cell, the step it was inspected
        assert (out / ep["export"] / "coverage.ply").exists() and (out / ep["export"] / "route.ply").exists()


def test_eval_by_import_steps_match_a_replay(trained, city_file, tmp_path):
    """The in-process API: per-cell inspection steps from the rollout equal the replay's."""
    from taichi_city.routes import replay_route
    from taichi_city.rl.evaluation import fly, load_policy

    agent, cfg = load_policy(trained, steps_per_cell=3)
    city = load_city(city_file)
    torch.manual_seed(2)
    env = InspectionEnv(city, 6, cfg=cfg)
    flights = fly(agent, env, stochastic=True)
    replayer = InspectionEnv(city, 1, cfg=EnvConfig(max_steps=10_000))
    assert (flights.steps > 0).all()
    for e in range(6):
        replay = replay_route(replayer, flights.route(e))
        np.testing.assert_array_equal(flights.inspected_step(e, env.n_cells), replay.inspected_step)


@pytest.mark.parametrize("name", ["ppo_body_one_building", "ppo_body_paper60", "ppo_one_building",
                                  "ppo_curriculum_stage5", "ppo_body_train_mix", "ppo_body_train_mix_wide"])
def test_bundled_checkpoints_load(name):
    from taichi_city.rl.evaluation import load_policy

    agent, cfg = load_policy(ROOT / "checkpoints" / f"{name}.pt")
    assert agent.obs_dim == 22 and cfg.obs_preset in ("paper", "body")


def test_bundled_one_building_policy_still_flies(tmp_path):
    """A checkpoint of the current format flies the building it learned, greedy, to 100% (README)."""
    from taichi_city.rl.evaluation import evaluate

    summary = evaluate(ROOT / "checkpoints" / "ppo_body_one_building.pt", ROOT / "cities/curriculum/01_1_building.json",
                       episodes=2, out=tmp_path, export=False, progress=False, log=lambda *a: None)
    assert summary["successes"] == 1 == len(summary["episodes"])  # greedy: one flight, the others would repeat it
    assert summary["mean_coverage"] == 1.0
    assert summary["path_length_m"]["mean"] < 300  # the README's 220 m; a sweep flies 216 m


def test_mismatched_checkpoint_is_refused(trained, city_file, tmp_path):
    r = run("--city", str(city_file), "--resume", str(trained), "--ray-elevations-deg", "0",
            "--runs-dir", str(tmp_path), *SMALL)
    assert r.returncode != 0 and "Traceback" not in r.stderr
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
    fast = compute_gae(rewards.double(), values.double(), dones.double(), next_value.double(), 0.99, 0.95)
    torch.testing.assert_close(fast, plain_gae(rewards, values, dones, next_value, 0.99, 0.95))


def test_env_writes_into_rollout_views(city_file):
    """The zero-copy contract the rollout relies on: stepping into buffer views equals the env's own."""
    city = load_city(city_file)
    a, b = InspectionEnv(city, N), InspectionEnv(city, N)
    T = 40
    obs, final_obs = torch.zeros(T + 1, N, a.obs_dim), torch.zeros(T, N, a.obs_dim)
    rew, term, trunc = torch.zeros(T, N), torch.zeros(T, N, dtype=torch.bool), torch.zeros(T, N, dtype=torch.bool)
    final = torch.zeros(T, N, len(FINAL_STATS))
    a.reset(obs[0])
    b.reset()
    torch.testing.assert_close(obs[0], b.outputs.obs)
    g = torch.Generator().manual_seed(1)
    for t in range(T):
        act = torch.randint(0, 8, (N,), generator=g, dtype=torch.int32)
        a.step(act, outputs(N, a.obs_dim, obs=obs[t + 1], reward=rew[t], terminated=term[t], truncated=trunc[t],
                            final=final[t], final_obs=final_obs[t]))
        ref = b.step(act)
        torch.testing.assert_close(obs[t + 1], ref.obs)
        torch.testing.assert_close(rew[t], ref.reward)
        assert torch.equal(term[t], ref.terminated) and torch.equal(trunc[t], ref.truncated)
        done = ref.terminated | ref.truncated
        torch.testing.assert_close(final[t][done], ref.final[done])
        torch.testing.assert_close(final_obs[t][done], ref.final_obs[done])
    assert obs[0].abs().sum() > 0 and obs[1:].abs().sum() > 0


def test_stage_success_takes_each_envs_latest_episode():
    stage = StageSuccess(num_envs=3, min_episodes=3, device="cpu")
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
    stage = StageSuccess(num_envs=10, min_episodes=5, device="cpu")
    dones = torch.zeros(32, 10)
    dones[20, :5] = 1  # five envs succeed after 21 steps
    stage.update(dones, dones.clone())
    assert stage.rate() == (0.5, True)


def test_curriculum_advances_only_past_a_real_threshold(city_file):
    stages = load_manifest("m.json", data={"stages": [{"name": "a", "city": str(city_file)},
                                                      {"name": "b", "cities": [str(city_file)] * 2}]})
    cur = Curriculum(stages, 0, num_envs=4, threshold=0.75, min_episodes=4, device="cpu")
    dones, success = torch.ones(1, 4), torch.tensor([[1.0, 1.0, 0.0, 0.0]])
    assert cur.update(dones, success) == (0.5, False)  # 2 of 4 below 0.75
    assert cur.update(dones, torch.tensor([[1.0, 1.0, 1.0, 0.0]])) == (0.75, True)
    assert cur.next_stage().name == "b" and cur.stage == 1
    assert cur.update(dones, torch.ones(1, 4)) == (1.0, False)  # the last stage stays
    with pytest.raises(ManifestError, match="outside the curriculum's 2 stages"):
        Curriculum(stages, 2, 4, 0.9, 1, "cpu")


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
    assert load_checkpoint(run_dir / "checkpoint.pt")["stage"] == 1  # (the rule at a real threshold: above)


@pytest.mark.parametrize("stage, message", [
    ({"name": "s", "city": "cities/paper60.json", "size": [340, 390, 41]},
     "stages[0].size: [340, 390, 41] but cities/paper60.json is [340, 390, 40]"),
    ({"name": "s", "city": "cities/paper60.json", "buildings": 59}, "stages[0].buildings: 59 but cities/paper60.json has 60"),
    ({"name": 7, "city": "cities/paper60.json"}, "stages[0].name: must be a non-empty string"),
    ({"name": "s", "cities": []}, "stages[0].cities: must be a non-empty list"),
    ({"name": "s", "city": "cities/paper60.json", "cities": ["cities/paper60.json"]}, "either a city or a list"),
    ({"name": "s", "cities": ["cities/nope.json"]}, "nope.json"),
])
def test_manifest_validator_refuses(tmp_path, stage, message):
    manifest = tmp_path / "m.json"
    manifest.write_text(json.dumps({"stages": [stage]}))
    with pytest.raises(CityError) as e:
        load_manifest(manifest, (ROOT,))
    assert message in str(e.value) and str(manifest) in str(e.value)


def test_training_and_check_share_the_manifest_validator(tmp_path):
    """One validator: training refuses the stage size that `python -m taichi_city check` refuses, with the
    same line, before any work."""
    manifest = tmp_path / "m.json"
    manifest.write_text(json.dumps({"stages": [{"name": "s", "city": "cities/paper60.json", "size": [340, 390, 41]}]}))
    message = f"{manifest}: stages[0].size: [340, 390, 41] but cities/paper60.json is [340, 390, 40]"
    r = run("--curriculum", str(manifest), "--runs-dir", str(tmp_path / "runs"), *SMALL)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert message in r.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "runs").exists()
    chk = subprocess.run([sys.executable, "-m", "taichi_city", "check", "--root", str(ROOT), str(manifest)],
                         capture_output=True, text=True, cwd=ROOT)
    assert chk.returncode == 1 and message in chk.stderr


def test_manifest_of_bad_bytes_is_one_line(tmp_path):
    manifest = tmp_path / "m.json"
    manifest.write_bytes(b"\xff\xfe{\"stages\": [\x00]}")
    with pytest.raises(ManifestError, match="not UTF-8"):
        load_manifest(manifest)
    manifest.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ManifestError, match="cannot parse"):
        load_manifest(manifest)


@pytest.mark.slow  # tens of seconds on 2 cores: left out of the default run
def test_city_mix_steps_each_city_in_its_slice(city_file, tmp_path):
    """Two cities in one rollout: each slice of the env axis sees exactly what its own env would."""
    other = tmp_path / "other.json"
    other.write_text(json.dumps(dict(TINY_CITY, buildings=[{"min": [2, 6, 0], "max": [5, 9, 3]}])))
    cfg = EnvConfig()
    cities = [load_city(city_file), load_city(other)]
    mix = CityMix(cities, 2 * N, cfg, "cpu")
    alone = [InspectionEnv(c, N, cfg=cfg) for c in cities]
    assert [(lo, hi) for _, lo, hi in mix.parts] == [(0, N), (N, 2 * N)]
    out = outputs(2 * N, mix.obs_dim)
    mix.reset(out.obs)
    for env in alone:
        env.reset()
    g = torch.Generator().manual_seed(3)
    for _ in range(60):
        act = torch.randint(0, 8, (2 * N,), generator=g, dtype=torch.int32)
        mix.step(act, out)
        for k, env in enumerate(alone):
            ref = env.step(act[k * N:(k + 1) * N].contiguous())
            for name in ("obs", "reward", "terminated", "truncated", "final", "pose", "cell"):
                torch.testing.assert_close(getattr(out, name)[k * N:(k + 1) * N], getattr(ref, name))


def test_plot_curves_of_a_run(trained, tmp_path):
    out = tmp_path / "curve.png"
    r = subprocess.run([sys.executable, str(ROOT / "agents" / "plot_curves.py"), "--runs", str(trained.parent),
                        "--out", str(out), "--x", "minutes"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert out.stat().st_size > 10_000
    r = subprocess.run([sys.executable, str(ROOT / "agents" / "plot_curves.py"), "--runs", str(tmp_path)],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode != 0 and "not a folder with TensorBoard event files" in r.stderr

