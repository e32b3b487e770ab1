"""The Taichi env against the numpy reference, step by step, on random cities with random actions."""

import numpy as np
import pytest
import torch
from helpers import random_city

from taichi_city.config import EnvConfig
from taichi_city.env import InspectionEnv
from taichi_city.reference import ReferenceEnv

N_ENVS, N_STEPS = 8, 1000


def assert_same(step: int, name: str, fast: np.ndarray, ref: np.ndarray) -> None:
    if fast.dtype.kind in "biu" or fast.dtype == bool:
        same = fast == ref
    else:  # float32 in both; allow the last bits of a differently ordered division
        same = np.isclose(fast, ref, rtol=2e-6, atol=1e-9)
    if not same.all():
        where = np.argwhere(~same)[0]
        raise AssertionError(f"step {step}: {name} differs at {tuple(where)}: taichi {fast[tuple(where)]} "
                             f"vs reference {ref[tuple(where)]}")


def assert_step_matches(step: int, out, want: dict) -> np.ndarray:
    """Every StepOutputs field against the reference's; `final` and `final_obs` on finished rows only.
    Returns the finished rows."""
    for key in ("obs", "reward", "terminated", "truncated", "pose", "cell"):
        assert_same(step, key, getattr(out, key).numpy(), want[key])
    done = want["terminated"] | want["truncated"]
    for key in ("final", "final_obs"):
        assert_same(step, key, getattr(out, key).numpy()[done], want[key][done])
    return done


CONFIGS = {
    "paper defaults (C, one building)": (EnvConfig(max_steps=150), None),
    "method A, one building, building order": (EnvConfig(target_method="A", max_steps=120), "reversed"),
    "method B, any building, body observation": (
        EnvConfig(target_method="B", one_building=False, obs_preset="body", max_steps=200), None),
}


@pytest.mark.parametrize("name, seed", [(name, seed) for seed, name in enumerate(CONFIGS)])
def test_taichi_env_matches_reference(name, seed):
    cfg, order = CONFIGS[name]
    city = random_city(seed, n_buildings=3 + seed)
    if order == "reversed":
        order = list(reversed(range(len(city.buildings))))
    fast = InspectionEnv(city, N_ENVS, cfg, building_order=order)
    ref = ReferenceEnv(city, N_ENVS, cfg, building_order=order)
    assert_same(0, "obs", fast.outputs.obs.numpy(), ref.reset())
    rng = np.random.default_rng(seed)
    # Biased towards turns and forward moves so drones keep near buildings and inspect.
    p = np.array([0.25, 0.1, 0.1, 0.1, 0.08, 0.07, 0.15, 0.15])
    n_inspections = n_done = 0
    for step in range(N_STEPS):
        actions = rng.choice(8, size=N_ENVS, p=p).astype(np.int32)
        out = fast.step(torch.from_numpy(actions))
        want = ref.step(actions)
        done = assert_step_matches(step, out, want)
        n_done += done.sum()
        n_inspections += sum(int(s["inspected"].sum()) for s in ref.state)
        for e in range(N_ENVS):
            assert (fast.inspected_flags(e) == ref.state[e]["inspected"]).all(), f"step {step}: env {e} cells"
    assert n_inspections > 100 and n_done > 10, "the random walk must exercise inspections and resets"


def test_success_and_reset_on_a_tiny_city():
    """A 1 x 1 x 2 m column (4 cells): a noisy orbit around it completes it often, exercising success."""
    from taichi_city.city import city_from_dict

    city = city_from_dict({"name": "tiny", "size": [11, 11, 4], "cell": [1, 2], "start": [3.5, 5.5, 1.5],
                           "buildings": [{"min": [5, 5, 0], "max": [6, 6, 2]}]})
    cfg = EnvConfig(max_steps=40)
    n = 16
    fast, ref = InspectionEnv(city, n, cfg), ReferenceEnv(city, n, cfg)
    ref.reset()
    rng = np.random.default_rng(3)
    orbit = np.array([3, 3, 0, 0, 6])  # right, right, forward, forward, turn left: one face per lap
    t_episode = np.zeros(n, dtype=int)
    successes = 0
    for step in range(1000):
        actions = np.where(rng.random(n) < 0.15, rng.integers(0, 8, n), orbit[t_episode % 5]).astype(np.int32)
        out, want = fast.step(torch.from_numpy(actions)), ref.step(actions)
        done = assert_step_matches(step, out, want)
        successes += int(want["final"][done, 0].sum())
        t_episode = np.where(done, 0, t_episode + 1)
    assert successes >= 20
