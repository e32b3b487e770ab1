"""The pooled env: several cities in one set of fields, each env against a numpy reference env of its own
city, a city swap that compiles nothing, and spread episode starts."""

import dataclasses

import numpy as np
import pytest
import torch
from helpers import random_city
from test_env_parity import assert_step_matches

from taichi_city.citydist import CityDistribution
from taichi_city.config import ACTIONS, EnvConfig
from taichi_city.env import FacadeIndex, InspectionEnv
from taichi_city.pool import CityArrays, PoolCapacity, PoolError
from taichi_city.rays import VoxelGrid
from taichi_city.reference import ReferenceEnv

CONFIGS = {
    "paper defaults": EnvConfig(max_steps=150),
    "method A, body": EnvConfig(target_method="A", obs_preset="body", max_steps=120),
    "method B, any building": EnvConfig(target_method="B", one_building=False, max_steps=200),
}


def compiled_kernels() -> int:
    """Kernels Taichi has compiled so far for the env, the facade index and the voxel grid."""
    total = 0
    for cls in (InspectionEnv, FacadeIndex, VoxelGrid):
        for name in dir(cls):
            primal = getattr(getattr(cls, name), "_primal", None)
            if primal is not None:
                total += len(primal.compiled_kernels)
    return total


class PooledReference:
    """One `ReferenceEnv` per slot, stepping the envs of that slot; outputs stitched in env order."""

    def __init__(self, cities, env_slots, cfg):
        self.env_slots = np.array(env_slots)  # a copy: the caller may move envs later
        self.refs = {s: ReferenceEnv(c, int((self.env_slots == s).sum()), cfg) for s, c in enumerate(cities)
                     if (self.env_slots == s).any()}

    def replace(self, slot, city, cfg):
        self.refs[slot] = ReferenceEnv(city, int((self.env_slots == slot).sum()), cfg)

    def step(self, actions):
        parts = {s: ref.step(actions[self.env_slots == s]) for s, ref in self.refs.items()}
        first = next(iter(parts.values()))
        out = {k: np.zeros((len(actions), *v.shape[1:]), v.dtype) for k, v in first.items()}
        for s, part in parts.items():
            for k, v in part.items():
                out[k][self.env_slots == s] = v
        return out


def pool_cities(seed):
    """Three cities of different sizes and starts (the largest first is not required)."""
    return [random_city(seed, size=(14, 12, 6), n_buildings=2), random_city(seed + 10, size=(20, 18, 9), n_buildings=4),
            random_city(seed + 20, size=(16, 22, 7), n_buildings=3)]


@pytest.mark.parametrize("name, seed", [(name, seed) for seed, name in enumerate(CONFIGS)])
def test_pooled_env_matches_a_reference_per_city(name, seed):
    cfg = CONFIGS[name]
    cities = pool_cities(seed)
    env_slots = np.array([2, 0, 1, 1, 0, 2, 2, 1, 0, 1])  # interleaved: no env relies on its neighbours' slot
    fast = InspectionEnv(cities, len(env_slots), cfg, env_slots=env_slots)
    ref = PooledReference(cities, env_slots, cfg)
    want_obs = np.stack([ReferenceEnv(cities[s], 1, cfg).reset()[0] for s in env_slots])
    np.testing.assert_allclose(fast.outputs.obs.numpy(), want_obs, rtol=2e-6, atol=1e-9)
    rng = np.random.default_rng(seed)
    finished = 0
    for t in range(400):
        actions = rng.integers(0, len(ACTIONS), len(env_slots)).astype(np.int32)
        out = fast.step(torch.from_numpy(actions))
        finished += assert_step_matches(t, out, ref.step(actions)).sum()
    assert finished >= len(env_slots)  # episodes ended (truncations at least) and the resets matched


def test_swap_compiles_nothing_and_matches_the_reference():
    cfg = CONFIGS["paper defaults"]
    cities = pool_cities(7)
    spare = [random_city(s, size=(20, 22, 9), n_buildings=3) for s in (31, 32)]
    capacity = PoolCapacity.fitting([CityArrays.from_city(c) for c in cities + spare], slots=3)
    env_slots = np.array([0, 1, 2, 0, 1, 2])
    env = InspectionEnv(cities, 6, cfg, capacity=capacity, env_slots=env_slots)
    ref = PooledReference(cities, env_slots, cfg)
    rng = np.random.default_rng(0)

    def fly(steps):
        for t in range(steps):
            actions = rng.integers(0, len(ACTIONS), 6).astype(np.int32)
            assert_step_matches(t, env.step(torch.from_numpy(actions)), ref.step(actions))

    fly(60)
    before = compiled_kernels()
    for n, city in enumerate(spare):
        slot = 1 + n
        obs = env.set_city(slot, city)
        ref.replace(slot, city, cfg)
        start = ReferenceEnv(city, 1, cfg).reset()[0]
        for e in env.envs_of(slot):
            np.testing.assert_allclose(obs[e].numpy(), start, rtol=2e-6, atol=1e-9)
        fly(150)  # the new city's envs from its start, the others going on with their episodes
    # drones moved between cities (env 0 to slot 2, env 5 to slot 0), the others going on
    obs = env.set_env_slots([0, 5], [2, 0])
    env_slots[[0, 5]] = [2, 0]
    cities_now = [cities[0], spare[0], spare[1]]
    fresh = PooledReference(cities_now, env_slots, cfg)
    for s, r in fresh.refs.items():  # the moved envs start over; the others keep their reference state
        states = dict(zip(np.flatnonzero(ref.env_slots == s).tolist(), ref.refs[s].state))
        r.state = [states[e] if e in states and e not in (0, 5) else r._fresh_state()
                   for e in np.flatnonzero(env_slots == s).tolist()]
    ref = fresh
    for e, s in ((0, 2), (5, 0)):
        np.testing.assert_allclose(obs[e].numpy(), ReferenceEnv(cities_now[s], 1, cfg).reset()[0], rtol=2e-6, atol=1e-9)
    fly(150)
    assert compiled_kernels() == before
    assert env.cities[1] is spare[0] and env.cities[2] is spare[1]


def test_a_city_larger_than_the_slot_is_refused():
    cities = pool_cities(3)
    env = InspectionEnv(cities, 3)
    big = random_city(5, size=(40, 40, 10), n_buildings=6)
    with pytest.raises(PoolError, match=r"needs [\d,]+ voxels, more than the pool's [\d,]+ per slot"):
        env.set_city(0, big)


def test_one_city_accessors_refused_on_a_pool():
    env = InspectionEnv(pool_cities(4), 3)
    with pytest.raises(ValueError, match="env.city is one city's; this env holds 3"):
        env.city  # noqa: B018
    assert env.max_steps == max(env.slot_max_steps(s) for s in range(3))


def test_spread_starts():
    """The first episodes end at budgets spread over 1..max_steps; later episodes have the full budget."""
    city = random_city(2, n_buildings=3)
    cfg = EnvConfig(max_steps=40)
    env = InspectionEnv(city, 64, cfg)
    env.spread_starts(seed=3)
    first_end = np.full(64, -1)
    second_len = np.full(64, -1)
    stay = torch.full((64,), ACTIONS.index("turn_left"), dtype=torch.int32)  # never inspects: truncations only
    for t in range(1, 90):
        out = env.step(stay)
        done = (out.truncated | out.terminated).numpy()
        ended_second = done & (first_end >= 0) & (second_len < 0)
        second_len[ended_second] = t - first_end[ended_second]
        first_end[done & (first_end < 0)] = t
    assert (first_end >= 1).all() and (first_end <= 40).all()
    assert len(set(first_end.tolist())) > 20  # spread, not all together
    assert (second_len == 40).all()
    # the same seed spreads the same way
    env.spread_starts(seed=3)
    again = np.full(64, -1)
    for t in range(1, 41):
        done = (env.step(stay).truncated).numpy()
        again[done & (again < 0)] = t
    np.testing.assert_array_equal(again, first_end)


def test_drawn_cities_in_one_env():
    """Cities of the distribution (footprints, turned polygons, free starts) flown together, against the
    reference, after a swap too."""
    dist = CityDistribution(0.25, max_buildings=4, max_field=(64, 64, 24))
    cities = dist.draw_many(range(3))
    cfg = EnvConfig(max_steps=60, obs_preset="body")
    arrays = [CityArrays.from_city(c) for c in dist.draw_many(range(6))]
    env_slots = np.array([0, 1, 2, 0, 1, 2])
    env = InspectionEnv(cities, 6, cfg, capacity=PoolCapacity.fitting(arrays, slots=3), env_slots=env_slots)
    ref = PooledReference(cities, env_slots, cfg)
    rng = np.random.default_rng(1)
    for t in range(120):
        if t == 60:
            new = dist.draw(4)
            env.set_city(0, new)
            ref.replace(0, new, cfg)
        actions = rng.integers(0, len(ACTIONS), 6).astype(np.int32)
        assert_step_matches(t, env.step(torch.from_numpy(actions)), ref.step(actions))
