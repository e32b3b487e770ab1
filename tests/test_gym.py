"""The Gymnasium and Stable-Baselines3 adapters: creation by name, Gymnasium's checks, the same-step
final data, torch mode, SB3's info conventions, PPO through the adapter, the examples and `import taichi_city`."""

import re
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils import env_checker, passive_env_checker
from gymnasium.utils.env_checker import data_equivalence
from gymnasium.vector import AutoresetMode
from gymnasium.wrappers.vector import RecordEpisodeStatistics

import taichi_city
from taichi_city.config import ACTIONS, FINAL_STATS
from taichi_city.gym import ENV_ID, InspectionVectorEnv

ROOT = Path(__file__).resolve().parents[1]
ONE = str(ROOT / "cities/curriculum/01_1_building.json")  # 160 cells, start in the field's corner
A = {name: i for i, name in enumerate(ACTIONS)}
SAFE = [A[a] for a in ("up", "turn_left", "turn_right")]  # from the start, cannot leave the field in T steps
T = 24


def make(n, **kw):
    return gym.make_vec(ENV_ID, num_envs=n, city=ONE, **kw)


def safe_actions(n, steps, seed=0):
    return np.random.default_rng(seed).choice(SAFE, size=(steps, n))


# Each env compiles its own kernels (about a second of CPU), so the tests share a few.


@pytest.fixture(scope="module")
def truncating():
    """4 drones that are truncated after T steps (numpy mode)."""
    return make(4, max_steps=T)


@pytest.fixture(scope="module")
def single():
    """One drone, the body preset, 2 steps per cell."""
    return make(1, obs_preset="body", steps_per_cell=2, device="cpu")


@pytest.fixture(scope="module")
def sb3_env():
    from taichi_city.sb3 import InspectionVecEnv

    return InspectionVecEnv(16, ONE, obs_preset="body", max_steps=8)


def test_make_vec_by_name_with_env_config_options(single, truncating):
    assert isinstance(single, InspectionVectorEnv) and single.spec.id == ENV_ID
    assert single.num_envs == 1 and single.cfg.obs_preset == "body" and single.env.max_steps == 2 * 160
    assert single.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    assert single.single_observation_space.shape == (22,) and truncating.observation_space.shape == (4, 22)
    assert single.single_action_space == gym.spaces.Discrete(8)
    assert truncating.action_space == gym.spaces.MultiDiscrete([8] * 4)
    assert truncating.cfg.obs_preset == "paper" and truncating.env.max_steps == T
    obs, info = truncating.reset()
    assert obs.shape == (4, 22) and obs.dtype == np.float32 and info == {}


def test_bad_arguments_get_one_line_errors(truncating):
    with pytest.raises(TypeError, match="unknown option.*stepz_per_cell"):
        make(2, stepz_per_cell=3)
    with pytest.raises(TypeError, match="needs city=PATH"):
        gym.make_vec(ENV_ID, num_envs=2)
    with pytest.raises(taichi_city.CityError, match="nope.json"):
        gym.make_vec(ENV_ID, num_envs=2, city="nope.json")
    with pytest.raises(ValueError, match="array_type"):
        make(2, array_type="jax")
    with pytest.raises(ValueError, match="num_envs"):
        make(0)
    with pytest.raises(ValueError, match="device"):
        make(2, device="tpu")
    with pytest.raises(ValueError, match="already runs on x64"):  # the test session started Taichi on the CPU
        make(2, device="cuda")
    with pytest.raises(ValueError, match="obs_preset"):
        make(2, obs_preset="pixels")
    truncating.reset()
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        truncating.step(np.zeros(3, dtype=np.int64))
    with pytest.raises(ValueError, match=r"in \[0, 8\).*got 8"):
        truncating.step(np.array([0, 1, 8, 2]))
    with pytest.raises(ValueError, match="got -1"):
        truncating.step(torch.tensor([0, -1, 0, 0]))
    with pytest.raises(TypeError, match="integers"):
        truncating.step(np.zeros(4))
    with pytest.raises(ValueError, match="no options"):
        truncating.reset(options={"reset_mask": np.ones(4, bool)})


@pytest.mark.parametrize("which", ["single", "truncating"])
def test_gymnasium_checks(which, request):
    """Gymnasium's own checks that apply to a vector env, with every warning turned into a failure."""
    envs = request.getfixturevalue(which)
    n = envs.num_envs
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for obs_space, act_space in ((envs.single_observation_space, envs.single_action_space),
                                     (envs.observation_space, envs.action_space)):
            passive_env_checker.check_observation_space(obs_space)
            passive_env_checker.check_action_space(act_space)
            env_checker.check_space_limit(obs_space, "observation")
            env_checker.check_space_limit(act_space, "action")
        env_checker.check_reset_return_type(envs)
        env_checker.check_reset_seed_determinism(envs)
        env_checker.check_reset_options(envs)
        passive_env_checker.env_reset_passive_checker(envs)
        if n == 1:  # its `if terminated or truncated` needs one env
            env_checker.check_returned_data_not_reused(envs)

        # check_step_determinism asserts `truncated is False` (one env); its substance for a batch:
        envs.action_space.seed(5)
        actions = [envs.action_space.sample() for _ in range(12)]
        runs = []
        for _ in range(2):
            envs.reset(seed=123)
            runs.append([envs.step(a) for a in actions])
        assert data_equivalence(runs[0], runs[1], exact=True)

        # Over a rollout with finished episodes: observations in the space, no data shared between calls.
        calls, finished = [envs.reset(seed=1)], 0
        for a in actions * 10:
            obs, reward, terminated, truncated, info = envs.step(a)
            passive_env_checker.check_obs(obs, envs.observation_space, "step")
            assert reward.dtype == np.float32 and terminated.dtype == truncated.dtype == np.bool_
            assert not (terminated & truncated).any()
            if info:
                finished += int(info["_final_obs"].sum())
                for row in info["final_obs"][info["_final_obs"]]:
                    passive_env_checker.check_obs(row, envs.single_observation_space, "step")
            passive_env_checker.env_data_reuse_passive_checker(calls[-1], (obs, info), "step", "step")
            calls.append((obs, info))
        assert finished > 0
        for i, (obs_1, info_1) in enumerate(calls):
            for obs_2, info_2 in calls[i + 1:]:
                assert not passive_env_checker.data_shares_objects(obs_1, obs_2)
                assert not passive_env_checker.data_shares_objects(info_1, info_2)


def test_same_step_final_obs_and_info_against_an_env_that_did_not_reset(truncating):
    """Truncated at step T, the final observation is the one a longer-lived env returns at step T; the
    returned observation is the start's; final_info holds the episode's statistics."""
    longer = make(4, max_steps=T + 10)
    wrapped = RecordEpisodeStatistics(truncating)
    start, _ = wrapped.reset()
    longer.reset()
    acts = safe_actions(4, T)
    returns = np.zeros(4)
    for t, a in enumerate(acts):
        obs, reward, terminated, truncated, info = wrapped.step(a)
        ref_obs, ref_reward, *_ = longer.step(a)
        returns += reward
        np.testing.assert_array_equal(reward, ref_reward)
        assert not terminated.any()
        if t < T - 1:
            assert not truncated.any() and info == {}
            np.testing.assert_array_equal(obs, ref_obs)
    assert truncated.all()
    assert info["_final_obs"].all() and info["_final_info"].all()
    np.testing.assert_array_equal(info["final_obs"], ref_obs)
    # Already the next episode's first observation (to 1 ulp: Taichi compiles reset() and the auto-reset
    # inside step() into different kernels, and one of them rounds a division differently).
    np.testing.assert_allclose(obs, start, rtol=1e-6, atol=0)
    assert not np.array_equal(info["final_obs"], obs)
    stats = info["final_info"]
    assert set(stats) == set(FINAL_STATS) | {f"_{s}" for s in FINAL_STATS}
    assert all(stats[f"_{s}"].all() for s in FINAL_STATS)
    np.testing.assert_array_equal(stats["steps"], T)
    np.testing.assert_array_equal(stats["success"], 0)
    np.testing.assert_allclose(stats["return"], returns, rtol=1e-5)
    np.testing.assert_array_equal(stats["path_length_m"], (acts == A["up"]).sum(0))
    # Gymnasium's own episode statistics wrapper reads the same-step mode and agrees.
    assert info["_episode"].all()
    np.testing.assert_array_equal(info["episode"]["l"], T)
    np.testing.assert_allclose(info["episode"]["r"], stats["return"], rtol=1e-5)


def test_masks_mark_only_the_finished_rows(truncating):
    truncating.reset()
    a = np.full(4, A["turn_left"])
    a[2] = A["down"]  # from z = 0: out of range
    obs, _, terminated, truncated, info = truncating.step(a)
    assert terminated.tolist() == [False, False, True, False] and not truncated.any()
    for key in ("_final_obs", "_final_info"):
        assert info[key].tolist() == [False, False, True, False]
    assert info["final_info"]["_coverage"].tolist() == [False, False, True, False]
    assert (info["final_obs"][[0, 1, 3]] == 0).all() and info["final_info"]["steps"].tolist() == [0, 0, 1, 0]
    assert info["final_info"]["reward_out_of_range"][2] < 0


def test_torch_mode_returns_the_env_tensors_without_a_copy(truncating):
    envs = make(4, max_steps=T, array_type="torch")
    obs, _ = envs.reset()
    ref, _ = truncating.reset()
    assert isinstance(obs, torch.Tensor) and obs.data_ptr() == envs.env.outputs.obs.data_ptr()
    for a in safe_actions(4, T, seed=3):
        obs, reward, terminated, truncated, info = envs.step(torch.from_numpy(a))
        ref, ref_reward, ref_terminated, ref_truncated, ref_info = truncating.step(a)
        assert reward.data_ptr() == envs.env.outputs.reward.data_ptr()
        np.testing.assert_array_equal(obs.numpy(), ref)
        np.testing.assert_array_equal(reward.numpy(), ref_reward)
        np.testing.assert_array_equal(truncated.numpy(), ref_truncated)
    assert isinstance(info["final_obs"], torch.Tensor) and isinstance(info["_final_obs"], torch.Tensor)
    np.testing.assert_array_equal(info["final_obs"].numpy(), ref_info["final_obs"])
    for name in FINAL_STATS:
        np.testing.assert_array_equal(info["final_info"][name].numpy(), ref_info["final_info"][name])


# ------------------------------------------------------------------------------------ Stable-Baselines3


def test_sb3_infos_follow_dummy_vec_env_and_monitor(sb3_env):
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import VecNormalize

    venv = sb3_env
    assert venv.env_is_wrapped(Monitor) == [True] * 16 and venv.get_attr("num_envs", [0]) == [16]
    obs = venv.reset()
    assert obs.shape == (16, 22) and obs.dtype == np.float32
    rng = np.random.default_rng(0)
    returns, lengths = np.zeros(16), np.zeros(16, dtype=int)
    seen = {"terminated": 0, "truncated": 0}
    for _ in range(40):
        obs, rewards, dones, infos = venv.step(rng.integers(0, 8, 16))
        returns += rewards
        lengths += 1
        assert len(infos) == 16
        for i, info in enumerate(infos):
            if not dones[i]:
                assert info == {}
                continue
            assert info["terminal_observation"].shape == (22,) and info["episode"]["l"] == lengths[i]
            assert info["episode"]["r"] == pytest.approx(returns[i], rel=1e-5, abs=1e-9)
            out_of_range = info["episode"]["reward_out_of_range"] < 0
            assert info["TimeLimit.truncated"] == (lengths[i] == 8 and not out_of_range and not info["is_success"])
            seen["truncated" if info["TimeLimit.truncated"] else "terminated"] += 1
            returns[i], lengths[i] = 0, 0
    assert seen["terminated"] > 0 and seen["truncated"] > 0
    VecNormalize(venv, norm_obs=False).reset()  # SB3's own wrappers take it
    with pytest.raises(ValueError, match="all of them"):
        venv.set_attr("render_mode", None, indices=[0])


def test_sb3_ppo_trains_through_the_adapter(sb3_env, monkeypatch):
    """A few thousand steps of SB3's PPO on the one-building city: it runs to the step count, its
    rollouts hold the terminal observations, and it counts exactly the episodes the env finished."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    venv = sb3_env
    env_finished = []
    gym_step = venv.gym_env.step

    def counting_step(actions):  # the env's own count, below the adapter
        result = gym_step(actions)
        env_finished.append(int((result[2] | result[3]).sum()))
        return result

    monkeypatch.setattr(venv.gym_env, "step", counting_step)

    class Seen(BaseCallback):
        def __init__(self):
            super().__init__()
            self.steps = self.dones = self.terminal = self.episodes = self.truncated = self.changed = 0

        def _on_step(self) -> bool:
            dones, infos, new_obs = self.locals["dones"], self.locals["infos"], self.locals["new_obs"]
            self.steps += 1
            self.dones += int(dones.sum())
            for i in np.flatnonzero(dones):
                info = infos[i]
                self.terminal += "terminal_observation" in info
                self.episodes += "episode" in info
                self.truncated += info["TimeLimit.truncated"]
                self.changed += not np.array_equal(info["terminal_observation"], new_obs[i])
            return True

    seen = Seen()
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=256, n_epochs=2, seed=0, device="cpu")
    model.learn(total_timesteps=4096, callback=seen)
    assert model.num_timesteps == 4096 and seen.steps == 4096 // 16 == len(env_finished)
    assert seen.dones == sum(env_finished) > 0
    assert seen.terminal == seen.episodes == seen.dones
    assert seen.truncated > 0 and seen.changed > 0
    assert len(model.ep_info_buffer) == min(seen.dones, model._stats_window_size)
    assert all(ep["l"] <= 8 for ep in model.ep_info_buffer)


# ------------------------------------------------------------------------------------ examples, package


def run(*args, timeout=120):
    return subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def test_readme_gymnasium_snippet(capsys):
    """The README's random-action loop, as printed there."""
    readme = (ROOT / "README.md").read_text()
    section = readme[readme.index("### Gymnasium: `taichi_city/gym.py`"):]
    start = section.index("```python\n") + 10
    code = section[start:section.index("\n```", start)]
    exec(compile(code, "README.md", "exec"), {})
    out = capsys.readouterr().out
    assert re.fullmatch(r"\d+ episodes, mean coverage \d+\.\d+%\n", out), out


def test_example_gym_random_loop():
    r = run("examples/gym_random.py", "--city", ONE, "--num-envs", "8", "--steps", "200")
    assert r.returncode == 0, r.stderr
    assert "episodes finished" in r.stdout


@pytest.mark.slow  # about 6 s of CPU for three env compiles; the adapters themselves are tested above
def test_example_bench_adapters():
    r = run("examples/bench_adapters.py", "--city", ONE, "--num-envs", "8", "--steps", "5")
    assert r.returncode == 0, r.stderr
    rows = [line for line in r.stdout.splitlines() if line.startswith("| 8 |")]
    assert len(rows) == 4 and rows[0].endswith("| 1.00 |")


def test_example_sb3_ppo(tmp_path):
    r = run("examples/sb3_ppo.py", "--city", ONE, "--num-envs", "4", "--total-timesteps", "128",
            "--n-steps", "32", "--hidden", "16", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    assert "ep_rew_mean" in r.stdout and re.search(r"last \d+ episodes: success 0%, coverage", r.stdout)
    assert (tmp_path / "model.zip").is_file() and any((tmp_path / "tb").iterdir())


def test_import_taichi_city_is_cheap_and_exposes_the_api():
    code = ("import sys, taichi_city; assert 'taichi' not in sys.modules and 'torch' not in sys.modules, "
            "sorted(m for m in sys.modules if m.split('.')[0] in ('taichi', 'torch'))")
    r = run("-c", code)
    assert r.returncode == 0, r.stderr
    from taichi_city.env import InspectionEnv, StepOutputs
    from taichi_city.export import export_coverage
    from taichi_city.planners import lower_bound, plan_route

    assert taichi_city.InspectionEnv is InspectionEnv and taichi_city.StepOutputs is StepOutputs
    assert taichi_city.plan_route is plan_route and taichi_city.lower_bound is lower_bound
    assert taichi_city.export_coverage is export_coverage
    for name in taichi_city.__all__:
        assert getattr(taichi_city, name).__doc__, name
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        taichi_city.nothing  # noqa: B018
