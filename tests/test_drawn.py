"""Training on drawn cities (`taichi_city.rl.drawn`): the pool, its refresh rule, the difficulty curriculum,
masked actions in the rollout, and the main job at tiny sizes (a run, a resume that draws the same pool)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from taichi_city.citydist import split_of
from taichi_city.config import ACTIONS, EnvConfig, obs_dim
from taichi_city.env import StepOutputs
from taichi_city.pool import CityArrays
from taichi_city.rl.agent import Agent, free_moves_slot
from taichi_city.rl.drawn import DifficultyCurriculum, DrawnCities, DrawSettings

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = DrawSettings(pool_slots=4, refresh_every=1, replace_per_refresh=4, difficulty_step=0.1, difficulty_max=0.2)
CFG = EnvConfig(obs_preset="nav")


def make(num_envs: int = 8, level: int = 0, seed_base: int = 1000, settings: DrawSettings = SETTINGS) -> DrawnCities:
    cur = DifficultyCurriculum(settings.levels(), level, num_envs, 0.9, 4, "cpu")
    return DrawnCities(num_envs, CFG, "cpu", settings, seed_base, cur, np.random.default_rng(0))


def test_levels_and_settings():
    assert np.allclose(SETTINGS.levels(), [0.0, 0.1, 0.2])
    assert np.allclose(DrawSettings(difficulty_step=0.3, difficulty_max=1.0).levels(), [0.0, 0.3, 0.6, 0.9])


def test_pool_holds_the_drawn_cities_of_its_seeds():
    d = make(level=1)
    assert d.env.capacity.slots == 4
    for slot in range(4):
        level = int(d.slot_level[slot])
        city = SETTINGS.distribution(SETTINGS.levels()[level]).draw(int(d.slot_seed[slot]))
        assert split_of(city) == "train"
        want, got = CityArrays.from_city(city), d.env.pool.city_arrays(slot)
        assert got.size == want.size and got.start == want.start
        assert np.array_equal(got.cell_centre, want.cell_centre) and np.array_equal(got.clearance, want.clearance)
    assert sorted(d.slot_seed.tolist()) == list(range(1000, 1004))  # seeds in draw order from the base


def test_refresh_replaces_only_slots_whose_drones_all_finished():
    d = make()
    obs = torch.zeros(8, d.obs_dim)
    d.reset(obs)
    before = d.slot_seed.copy()
    slots = d.env.env_slots
    dones = torch.zeros(3, 8)
    dones[1, np.flatnonzero(slots == 2)] = 1  # every drone of slot 2 finished; one drone of slot 0
    dones[0, np.flatnonzero(slots == 0)[0]] = 1
    d.record(dones)
    assert d.refresh(1, obs) == 1
    changed = np.flatnonzero(d.slot_seed != before)
    assert changed.tolist() == [2] and d.slot_seed[2] == 1004
    assert not d.finished[slots == 2].any() and d.finished[np.flatnonzero(slots == 0)[0]]
    assert d.refresh(1, obs) == 0  # nothing else ready


def test_refresh_swaps_without_recompiling():
    import time

    d = make()
    obs = torch.zeros(8, d.obs_dim)
    d.reset(obs)
    d.finished[:] = True
    t = time.perf_counter()
    assert d.refresh(2, obs) == 4
    assert time.perf_counter() - t < 2.0  # four cities swapped in; a kernel compile alone takes seconds


def test_difficulty_curriculum_counts_only_the_current_level():
    cur = DifficultyCurriculum(np.array([0.0, 0.5, 1.0]), 0, 4, 0.75, 3, "cpu")
    dones = torch.zeros(2, 4)
    dones[1] = 1
    success = torch.tensor([[0, 0, 0, 0], [1, 1, 1, 0]], dtype=torch.float32)
    rate, go = cur.update(dones, success, torch.tensor([True, True, True, False]))
    assert rate == pytest.approx(1.0) and go  # the failure was in a city of another level
    rate, go = cur.update(dones, success, torch.tensor([True, True, False, False]))
    cur.next_level()
    assert cur.difficulty == 0.5 and cur.episodes == 0
    rate, go = cur.update(dones, success * 0, None)
    assert rate == 0.0 and not go


@pytest.mark.slow  # tens of seconds on 2 cores: left out of the default run
def test_masked_policy_never_moves_into_a_building():
    d = make(num_envs=16, level=2)
    agent = Agent(obs_dim(CFG), len(ACTIONS), 16, 1, mask_moves=free_moves_slot(CFG))
    torch.nn.init.normal_(agent.actor[-1].weight, std=3.0)  # a confident random policy, walls or not
    out = StepOutputs(**{k: v.clone() for k, v in vars(d.env.outputs).items()})
    obs = d.env.reset()
    collisions = 0
    for _ in range(300):
        with torch.no_grad():
            action, _, _ = agent.act(obs)
        d.step(action.int(), out)
        obs = out.obs
        collisions += int(d.env.blocked.to_numpy().sum())
    assert collisions == 0
    unmasked = Agent(obs_dim(CFG), len(ACTIONS), 16, 1)
    with pytest.raises(ValueError, match="nav"):
        free_moves_slot(EnvConfig(obs_preset="body"))
    assert unmasked.mask_moves is None


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "agents/ppo_taichi.py", *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=600)


TINY = ["--num-envs", "16", "--num-steps", "8", "--num-minibatches", "2", "--hidden", "16", "--pool-slots", "4",
        "--difficulty-max", "0.2", "--refresh-every", "1", "--no-progress", "--threads", "1", "--seed", "3"]


def test_main_job_trains_on_drawn_cities_and_resumes(tmp_path):
    first = run(*TINY, "--total-timesteps", "640", "--runs-dir", str(tmp_path))
    assert first.returncode == 0, first.stderr[-2000:]
    (run_dir,) = tmp_path.iterdir()
    assert run_dir.name.startswith("drawn__")
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert ckpt["args"]["curriculum"] == "drawn" and ckpt["args"]["action_mask"] is True
    assert ckpt["args"]["obs_preset"] == "nav" and "resume" not in ckpt  # no per-drone state: it is re-drawn
    drawn = ckpt["drawn"]
    assert len(drawn["slot_seed"]) == 4 and drawn["next_seed"] >= 4
    again = run(*TINY, "--total-timesteps", "1280", "--runs-dir", str(tmp_path), "--resume", str(run_dir / "checkpoint.pt"))
    assert again.returncode == 0, again.stderr[-2000:]
    after = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert after["global_step"] == 1280 and after["drawn"]["next_seed"] >= drawn["next_seed"]
    # a resume keeps its kind of curriculum and its pool (refused in one line before any work)
    ckpt_path = str(run_dir / "checkpoint.pt")
    other = run(*TINY, "--total-timesteps", "2560", "--runs-dir", str(tmp_path), "--resume", ckpt_path,
                "--curriculum", "cities/curriculum_paper.json")
    assert other.returncode != 0 and "drawn" in other.stderr and "Traceback" not in other.stderr
    slots = run(*TINY, "--total-timesteps", "2560", "--runs-dir", str(tmp_path), "--resume", ckpt_path, "--pool-slots", "8")
    assert slots.returncode != 0 and "--pool-slots 4" in slots.stderr and "Traceback" not in slots.stderr


def test_drawn_options_are_checked_in_one_line(tmp_path):
    bad = run(*TINY, "--pool-slots", "99", "--total-timesteps", "640", "--runs-dir", str(tmp_path))
    assert bad.returncode != 0 and "--pool-slots 99" in bad.stderr and "Traceback" not in bad.stderr
    bad = run(*TINY, "--recipes", "boxes", "castles", "--total-timesteps", "640", "--runs-dir", str(tmp_path))
    assert bad.returncode != 0 and "castles" in bad.stderr and "Traceback" not in bad.stderr
    bad = run(*TINY, "--difficulty-review", "1", "--total-timesteps", "640", "--runs-dir", str(tmp_path))
    assert bad.returncode != 0 and "--difficulty-review" in bad.stderr and "Traceback" not in bad.stderr


def test_restore_puts_back_the_pool_and_the_draws_to_come():
    a = make(level=1)
    obs = torch.zeros(8, a.obs_dim)
    a.reset(obs)
    a.finished[:] = True
    a.refresh(1, obs)
    saved = a.state()
    b = make(level=1, seed_base=1000)
    b.restore(saved, obs)
    assert b.slot_seed.tolist() == a.slot_seed.tolist() and b.next_seed == a.next_seed
    assert np.array_equal(b.env.pool.clearance, a.env.pool.clearance)
    a.finished[:] = True
    b.finished[:] = True
    a.refresh(2, obs)
    b.refresh(2, obs)
    assert b.slot_seed.tolist() == a.slot_seed.tolist() and b.slot_level.tolist() == a.slot_level.tolist()
