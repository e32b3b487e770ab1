"""The `nav` observation on hand-built cases (a wall between the drone and its target, a courtyard), its
action mask against the env's move rule, and its parity with the numpy reference."""

import numpy as np
import pytest
import torch
from helpers import random_city
from test_env_parity import assert_step_matches

from taichi_city.city import city_from_dict
from taichi_city.config import (
    ACTIONS,
    MOVE_ACTIONS,
    PATCH_HALF,
    EnvConfig,
    action_mask,
    obs_dim,
    observation_layout,
)
from taichi_city.env import InspectionEnv
from taichi_city.pool import CityArrays, PoolCapacity
from taichi_city.reference import ReferenceEnv

NAV = EnvConfig(obs_preset="nav", max_steps=500)
SLOT = {name: s for name, s, _ in observation_layout(NAV)}
HX, HY, HZ = PATCH_HALF
A = {name: i for i, name in enumerate(ACTIONS)}


def patch(obs: np.ndarray) -> np.ndarray:
    """The occupancy patch as `[forward, left, up]`, each index from -half to +half."""
    return obs[SLOT["patch"]].reshape(2 * HX + 1, 2 * HY + 1, 2 * HZ + 1)


def fly(env, actions):
    for a in actions:
        out = env.step(torch.tensor([A[a]], dtype=torch.int32))
    return out.obs[0].numpy().copy()


def test_action_mask_needs_the_nav_preset():
    with pytest.raises(ValueError, match="'body' observation has no free_moves slot"):
        action_mask(EnvConfig(obs_preset="body"), np.zeros((1, 22), np.float32))


def test_layout():
    assert obs_dim(NAV) == 7 + NAV.n_rays + MOVE_ACTIONS + len(ACTIONS) + 1 + 3 + MOVE_ACTIONS + 75
    assert [n for n, _, _ in observation_layout(NAV)][:5] == [n for n, _, _ in observation_layout(EnvConfig(obs_preset="body"))]


def wall_city():
    """A 1 m wall at x = 8 between the start (x = 5, facing +x) and a low block behind it."""
    return city_from_dict({"name": "wall", "size": [20, 12, 8], "cell": [1, 2], "start": [5.5, 6.5, 0.5],
                           "buildings": [{"min": [8, 1, 0], "max": [9, 11, 7]}, {"min": [12, 4, 0], "max": [15, 8, 4]}]})


def court_city():
    """A courtyard ring (2 m walls, 6 m tall), the start in the middle of the court."""
    ring = [([5, 5, 0], [15, 7, 6]), ([5, 13, 0], [15, 15, 6]), ([5, 5, 0], [7, 15, 6]), ([13, 5, 0], [15, 15, 6])]
    return city_from_dict({"name": "court", "size": [20, 20, 10], "cell": [1, 2], "start": [10.5, 10.5, 0.5],
                           "buildings": [{"boxes": [{"min": lo, "max": hi} for lo, hi in ring]}]})


@pytest.fixture(scope="module")
def hand_env():
    """One env for the hand-built cities (swapped in, so the kernels compile once)."""
    cities = [wall_city(), court_city()]
    capacity = PoolCapacity.fitting([CityArrays.from_city(c) for c in cities], slots=1)
    return InspectionEnv(cities[0], 1, NAV, capacity=capacity)


def test_a_wall_between_the_drone_and_its_target(hand_env):
    env = hand_env
    env.set_city(0, wall_city())
    env.set_building_order([1, 0])  # the block behind the wall first: the target is behind the wall
    obs = env.reset()[0].numpy()
    np.testing.assert_array_equal(obs[SLOT["last_action"]], 0)  # an episode's start
    assert obs[SLOT["free_moves"]][A["down"]] == 0  # z = 0: below is outside the field
    obs = fly(env, ["forward", "forward"])  # x = 7, the wall right ahead
    free = obs[SLOT["free_moves"]]
    assert free[A["forward"]] == 0 and free[A["backward"]] == free[A["left"]] == free[A["up"]] == 1
    p = patch(obs)
    assert (p[HX + 1, :, :] == 1).all()  # the wall fills the slice one voxel ahead (z -1 is outside)
    assert (p[HX, :, HZ - 1] == 1).all() and (p[HX, :, HZ:] == 0).all() and (p[: HX + 1, :, HZ:] == 0).all()
    assert obs[SLOT["to_target_dir"]][0] > 0.9  # the target: straight ahead, through the wall
    np.testing.assert_array_equal(obs[SLOT["view_cells"]], [0] * 9)  # the wall's cells do not count yet
    obs = fly(env, ["forward"])  # into the wall
    assert obs[SLOT["blocked"]] == 1 and env.episode_stats(0)["collisions"] == 1
    np.testing.assert_array_equal(obs[SLOT["last_action"]], np.eye(len(ACTIONS))[A["forward"]])
    obs = fly(env, ["turn_left"])
    assert obs[SLOT["blocked"]] == 0 and obs[SLOT["last_action"]][A["turn_left"]] == 1
    assert obs[SLOT["free_moves"]][A["right"]] == 0  # the wall is now on the right


def test_inside_a_courtyard(hand_env):
    env, city = hand_env, court_city()
    first = env.set_city(0, city)[0].numpy().copy()
    p = patch(first)
    assert (p[:, :, 0] == 1).all() and (p[:, :, 1:] == 0).all()  # open all round inside the court, z -1 outside
    obs = fly(env, ["forward", "forward"])  # x = 12: the east ring right ahead, the north one 2.5 m to the left
    # view_cells: turned left, behind, turned right; then forward, backward, left, right, up, down. The step
    # inspected the cell ahead; up keeps the same 2 m cell row; the cells beside it are in view from the side
    np.testing.assert_array_equal(obs[SLOT["view_cells"]], [1, 0, 0, 0, 0, 1, 1, 0, 0])
    p = patch(obs)
    assert (p[HX + 1, :, 1:] == 1).all() and (p[HX, :, 1:] == 0).all()
    want = ReferenceEnv(city, 1, NAV)
    np.testing.assert_allclose(first, want.reset()[0], rtol=2e-6, atol=1e-9)
    for a in ("forward", "forward"):
        ref = want.step(np.array([A[a]]))
    np.testing.assert_allclose(obs, ref["obs"][0], rtol=2e-6, atol=1e-9)


@pytest.fixture(scope="module")
def random_env():
    cities = [random_city(s + 40, n_buildings=3 + s) for s in range(2)]
    env_slots = np.array([0, 1, 1, 0, 1, 0])
    return cities, env_slots, InspectionEnv(cities, 6, EnvConfig(obs_preset="nav", max_steps=150, one_building=False),
                                            env_slots=env_slots)


def test_free_moves_is_the_move_rule(random_env):
    """A move whose flag is 1 never collides or leaves the field; one whose flag is 0 always does."""
    _, _, env = random_env
    env.reset()
    n = env.num_envs
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(300):
        obs = env.outputs.obs.numpy().copy()
        before = env.collisions.to_numpy().copy()
        actions = rng.integers(0, MOVE_ACTIONS, n).astype(np.int32)
        out = env.step(torch.from_numpy(actions))
        hit = (env.collisions.to_numpy() > before) | out.terminated.numpy()
        keep = ~out.truncated.numpy()  # a truncation resets the counter
        flag = obs[np.arange(n), SLOT["free_moves"].start + actions]
        np.testing.assert_array_equal(hit[keep], flag[keep] == 0)
        mask = action_mask(NAV, torch.from_numpy(obs))  # the mask a policy applies: the flags, turns allowed
        np.testing.assert_array_equal(mask.numpy()[np.arange(n), actions], flag == 1)
        assert mask[:, MOVE_ACTIONS:].all() and (action_mask(NAV, obs) == mask.numpy()).all()
        checked += keep.sum()
    assert checked > 1500


def test_parity_with_the_reference(random_env):
    cities, env_slots, fast = random_env
    fast.reset()
    refs = {s: ReferenceEnv(c, int((env_slots == s).sum()), fast.cfg) for s, c in enumerate(cities)}
    rng = np.random.default_rng(2)
    for t in range(300):
        actions = rng.integers(0, len(ACTIONS), 6).astype(np.int32)
        parts = {s: r.step(actions[env_slots == s]) for s, r in refs.items()}
        want = {k: np.zeros((6, *v.shape[1:]), v.dtype) for k, v in parts[0].items()}
        for s, part in parts.items():
            for k, v in part.items():
                want[k][env_slots == s] = v
        assert_step_matches(t, fast.step(torch.from_numpy(actions)), want)
