"""The Taichi env against the numpy reference, step by step, on random cities with random actions and
with planner routes that complete buildings (the next-building rule and the building order)."""

import dataclasses

import numpy as np
import pytest
import torch
from helpers import random_city

from taichi_city.city import Box, Building, city_from_dict
from taichi_city.config import ACTIONS, EnvConfig
from taichi_city.env import InspectionEnv
from taichi_city.planners import plan_route
from taichi_city.reference import ReferenceEnv
from taichi_city.routes import poses_to_actions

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
    "45-degree rays (corner ties)": (
        EnvConfig(max_steps=150, ray_azimuths_deg=(-45.0, 0.0, 45.0), ray_elevations_deg=(-35.26438968975, 0.0, 45.0)),
        None),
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
        if step % 25 == 0:  # `cell` is compared every step; the whole sets now and then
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


A = {name: i for i, name in enumerate(ACTIONS)}
DETOURS = [[A["turn_left"], A["turn_right"]], [A["turn_right"], A["turn_left"]],
           [A["turn_left"]] * 2 + [A["turn_right"]] * 2]
"""Random looks around that return to the route's pose: they change which cells are seen and when."""


class RouteWithDetours:
    """Per env: the planner's actions from the start, with a random detour (`DETOURS`) inserted before
    each with probability `p_detour`; back to the route's start when the episode ends."""

    def __init__(self, route: np.ndarray, n: int, p_detour: float, seed: int):
        self.route, self.p, self.rng = route, p_detour, np.random.default_rng(seed)
        self.pos = np.zeros(n, int)
        self.queue: list[list[int]] = [[] for _ in range(n)]

    def actions(self) -> np.ndarray:
        out = np.empty(len(self.pos), np.int32)
        for e, q in enumerate(self.queue):
            if not q:
                if self.rng.random() < self.p:
                    q += DETOURS[self.rng.integers(len(DETOURS))]
                q.append(int(self.route[self.pos[e] % len(self.route)]))
                self.pos[e] += 1
            out[e] = q.pop(0)
        return out

    def restart(self, done: np.ndarray) -> None:
        for e in np.flatnonzero(done):
            self.pos[e], self.queue[e] = 0, []


def fly_routes(city, cfg: EnvConfig, orders: list, n_envs: int = 4, n_steps: int = 320, seed: int = 0) -> list[dict]:
    """Fly planner routes with detours in both envs for each building order in turn (the same env
    instances, reordered); returns per order the counts that show what the run exercised."""
    route = poses_to_actions(city, plan_route(city, "2opt").poses)
    fast = InspectionEnv(city, n_envs, cfg, building_order=orders[0])
    ref = ReferenceEnv(city, n_envs, cfg, building_order=orders[0])
    counts = []
    for k, order in enumerate(orders):
        fast.set_building_order(order)
        fast.reset()
        ref.order = order
        assert_same(0, "obs", fast.outputs.obs.numpy(), ref.reset())
        pilot = RouteWithDetours(route, n_envs, p_detour=0.1, seed=seed + k)
        c = {"successes": 0, "next_building": 0, "inspections": 0}
        for step in range(n_steps):
            current = [s["current"] for s in ref.state]
            actions = pilot.actions()
            out = fast.step(torch.from_numpy(actions))
            want = ref.step(actions)
            done = assert_step_matches(step, out, want)
            pilot.restart(done)
            c["successes"] += int(want["final"][done, 0].sum())
            c["inspections"] += int((want["cell"] >= 0).sum())
            c["next_building"] += sum(int(not done[e] and s["current"] != current[e]) for e, s in enumerate(ref.state))
            assert (fast.current.to_numpy() == [s["current"] for s in ref.state]).all(), f"step {step}: current"
            assert (fast.target.to_numpy() == [s["target"] for s in ref.state]).all(), f"step {step}: target"
            if step % 20 == 0:
                for e in range(n_envs):
                    assert (fast.inspected_flags(e) == ref.state[e]["inspected"]).all(), f"step {step}: env {e} cells"
        counts.append(c)
    return counts


ROUTE_RAYS = dict(ray_azimuths_deg=(-45.0, 0.0, 45.0), ray_elevations_deg=(0.0,))
"""Three rays: the routes test the building rules, and the reference's rays are most of its time."""


@pytest.mark.parametrize("method", ["A", "B", "C"])
@pytest.mark.parametrize("one_building", [True, False])
def test_planner_routes_complete_buildings_in_both_envs(method, one_building):
    """Whole buildings and whole cities get done, with no building order and with the planner's, so the
    rule that picks the next building, the order and the success reset are compared with the reference."""
    city = random_city(10 + "ABC".index(method), n_buildings=4)
    cfg = EnvConfig(target_method=method, one_building=one_building, max_steps=300, **ROUTE_RAYS)
    no_order, planned = fly_routes(city, cfg, [None, plan_route(city, "2opt").order])
    for c in (no_order, planned):
        assert c["inspections"] > 50 and c["next_building"] >= 8, c
    assert planned["successes"] >= 3 and planned["inspections"] > 200, planned
    if not one_building:  # every cell counts, so the route completes the city whatever the order
        assert no_order["successes"] >= 3, no_order


def test_building_order_skips_a_building_without_cells():
    """A building enclosed by another has no facade cells: the order must pass over it at the start and
    after the building before it is complete (the order-skip loop), in both envs."""
    base = {"name": "enclosed", "size": [20, 14, 6], "cell": [1, 2], "start": [1.5, 1.5, 0.5],
            "buildings": [{"min": [3, 4, 0], "max": [6, 7, 3]}, {"min": [10, 4, 0], "max": [13, 8, 4]},
                          {"min": [15, 9, 0], "max": [17, 11, 2]}]}
    valid = city_from_dict(base)
    inner = Building(boxes=(Box((4, 5, 0), (5, 6, 2)),))  # inside building 0: every side face is covered
    city = dataclasses.replace(valid, buildings=valid.buildings + (inner,))
    assert city.cells.count.tolist()[3] == 0 and city.cells.n == valid.cells.n
    order = plan_route(valid, "2opt").order
    counts = fly_routes(city, EnvConfig(max_steps=200, **ROUTE_RAYS), [[3, *order], [order[0], 3, *order[1:]]],
                        n_steps=250)
    for c in counts:
        assert c["successes"] >= 3 and c["next_building"] >= 2 * c["successes"], c
