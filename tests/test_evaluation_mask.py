"""Action masking in evaluation: a masked agent never picks a blocked move (hand-built observations and a
flight), `load_policy` masks exactly the checkpoints trained with `action_mask`, and `fly`'s per-env
greedy / sampled choice."""

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import random_city

from taichi_city.config import ACTIONS, MOVE_ACTIONS, EnvConfig, obs_dim
from taichi_city.env import InspectionEnv
from taichi_city.rl.agent import Agent, free_moves_slot
from taichi_city.rl.checkpoint import checkpoint_dict, save_checkpoint
from taichi_city.rl.evaluation import EvaluationError, LoopBreaker, fly, load_policy

ROOT = Path(__file__).resolve().parents[1]
NAV = EnvConfig(obs_preset="nav", max_steps=150)
FORWARD, BACKWARD = ACTIONS.index("forward"), ACTIONS.index("backward")


def biased_agent(cfg: EnvConfig, mask: bool, bias: dict[int, float]) -> Agent:
    """An agent whose logits ignore the observation: 0 except `bias` (action -> logit)."""
    torch.manual_seed(0)
    agent = Agent(obs_dim(cfg), len(ACTIONS), hidden=8, layers=1, mask_moves=free_moves_slot(cfg) if mask else None)
    head = agent.actor[-1]
    with torch.no_grad():
        head.weight.zero_()
        head.bias.zero_()
        for a, v in bias.items():
            head.bias[a] = v
    return agent.eval()


def test_masked_agent_never_picks_a_blocked_move_in_hand_built_observations():
    slot = free_moves_slot(NAV)
    agent = biased_agent(NAV, True, {FORWARD: 20.0, BACKWARD: 19.0})
    rng = np.random.default_rng(0)
    obs = torch.zeros(512, obs_dim(NAV))
    free = torch.from_numpy(rng.random((512, MOVE_ACTIONS)) < 0.5).float()
    free[:8] = 0.0  # every move blocked: only turns are left
    obs[:, slot] = free
    allowed = torch.cat([free > 0.5, torch.ones(512, len(ACTIONS) - MOVE_ACTIONS, dtype=torch.bool)], 1)
    greedy = agent.policy_action(obs, False)
    assert allowed[torch.arange(512), greedy].all()
    assert (greedy[free[:, FORWARD] > 0.5] == FORWARD).all()  # the favourite where it is free
    both_blocked = (free[:, FORWARD] < 0.5) & (free[:, BACKWARD] > 0.5)
    assert (greedy[both_blocked] == BACKWARD).all()
    for _ in range(20):
        assert allowed[torch.arange(512), agent.policy_action(obs, True)].all()
    # the unmasked agent with the same weights does pick blocked moves: the check above can fail
    plain = biased_agent(NAV, False, {FORWARD: 20.0, BACKWARD: 19.0})
    assert not allowed[torch.arange(512), plain.policy_action(obs, False)].all()


@pytest.fixture(scope="module")
def env():
    """One nav env for the flights below (one compilation)."""
    return InspectionEnv(random_city(5, n_buildings=4), 8, cfg=NAV)


@pytest.mark.parametrize("stochastic", [False, True])
def test_masked_flight_never_hits_a_building_or_leaves_the_field(env, stochastic):
    """Flown by `fly` in the env: with the mask no step repeats its pose (a blocked move keeps it) and no
    flight ends out of the field; unmasked, the same weights do both."""
    bias = {FORWARD: 3.0} if stochastic else {FORWARD: 20.0}
    torch.manual_seed(1)
    masked = fly(biased_agent(NAV, True, bias), env, stochastic)
    assert (masked.steps == NAV.max_steps).all()  # truncated, never out of range
    for e in range(env.num_envs):
        route = masked.route(e)
        assert (np.abs(np.diff(route, axis=0)).sum(1) > 0).all(), f"flight {e} made a blocked move"
    torch.manual_seed(1)
    plain = fly(biased_agent(NAV, False, bias), env, stochastic)
    repeated = [(np.abs(np.diff(plain.route(e), axis=0)).sum(1) == 0).any() for e in range(env.num_envs)]
    assert any(repeated) or (plain.steps < NAV.max_steps).any()


def test_fly_mixes_greedy_and_sampled_envs(env):
    """A bool tensor picks, per env, the most likely action or a sample: greedy envs fly identically."""
    agent = biased_agent(NAV, True, {FORWARD: 1.0, ACTIONS.index("turn_left"): 0.5})
    sampled = torch.tensor([False, True, True, False, True, True, False, True])
    got = fly(agent, env, sampled)
    greedy = fly(agent, env, False)
    for e in (0, 3, 6):
        np.testing.assert_array_equal(got.route(e), greedy.route(0))
    assert any(not np.array_equal(got.route(e), greedy.route(0)) for e in (1, 2, 4, 5, 7))


@dataclass
class FakeArgs:
    hidden: int = 8
    layers: int = 1
    action_mask: bool = True


def save(path: Path, cfg: EnvConfig, args: FakeArgs) -> Path:
    agent = Agent(obs_dim(cfg), len(ACTIONS), args.hidden, args.layers)
    state = checkpoint_dict(agent, torch.optim.Adam(agent.parameters()), args, cfg, 0, 0, 0)
    assert save_checkpoint(path, state)
    return path


def test_load_policy_masks_checkpoints_trained_with_the_mask(tmp_path):
    agent, cfg = load_policy(save(tmp_path / "masked.pt", NAV, FakeArgs()))
    assert agent.mask_moves == free_moves_slot(cfg) and cfg.obs_preset == "nav"
    agent, _ = load_policy(save(tmp_path / "unmasked.pt", NAV, FakeArgs(action_mask=False)))
    assert agent.mask_moves is None


def test_an_old_checkpoint_loads_unmasked():
    agent, cfg = load_policy(ROOT / "checkpoints" / "ppo_body_train_mix_wide.pt")
    assert agent.mask_moves is None and cfg.obs_preset == "body"


def test_a_mask_without_the_nav_observation_is_refused_in_one_line(tmp_path):
    body = dataclasses.replace(NAV, obs_preset="body")
    with pytest.raises(EvaluationError, match=r"args.action_mask is set, but action masking needs the nav observation"):
        load_policy(save(tmp_path / "odd.pt", body, FakeArgs()))


TURN_LEFT = ACTIONS.index("turn_left")


def test_loop_breaker_rules_out_the_actions_tried_at_a_pose_until_a_cell_is_inspected():
    breaker = LoopBreaker(torch.tensor([1]), len(ACTIONS))
    pose = torch.tensor([[0, 0, 0, 0], [3, 4, 2, 1]], dtype=torch.int32)
    logits = torch.zeros(2, len(ACTIONS))
    logits[1, TURN_LEFT], logits[1, FORWARD] = 2.0, 1.0
    none, going = torch.tensor([-1, -1]), torch.tensor([False, False])
    breaker.rule_out(logits, pose)  # first visit: nothing ruled out
    assert logits.argmax(-1)[1] == TURN_LEFT
    breaker.record(torch.tensor([0, TURN_LEFT]), none, going)
    again = logits.clone()
    breaker.rule_out(again, pose)  # back at the pose, no cell inspected since: turn_left is ruled out
    assert again[1, TURN_LEFT] == float("-inf") and again.argmax(-1)[1] == FORWARD and breaker.overrides[0] == 1
    assert torch.equal(again[0], logits[0])  # env 0 is not a greedy env of the breaker
    breaker.record(torch.tensor([0, FORWARD]), torch.tensor([-1, 17]), going)  # it inspected cell 17: forget
    fresh = logits.clone()
    breaker.rule_out(fresh, pose)
    assert torch.equal(fresh, logits)
    # every allowed action tried from a pose: its record starts again instead of ruling out all of them
    masked = logits.clone()
    masked[1, 1:6] = -1e9  # the action mask's blocked moves
    for a in (TURN_LEFT, FORWARD, ACTIONS.index("turn_right")):
        breaker.rule_out(masked.clone(), pose)
        breaker.record(torch.tensor([0, a]), none, going)
    last = masked.clone()
    breaker.rule_out(last, pose)
    assert torch.equal(last, masked)


def test_greedy_flight_breaks_a_cycle_that_the_plain_argmax_repeats_to_the_budget(env):
    """A policy that always turns left spins in place forever; with the no-repeat rule the greedy flight
    leaves the spot once its four yaws repeat, deterministically, and says how often the rule stepped in."""
    agent = biased_agent(NAV, True, {TURN_LEFT: 3.0, FORWARD: 2.0})
    plain = fly(agent, env, False, break_loops=False)
    start = plain.route(0)[0, :3]
    assert (plain.route(0)[:, :3] == start).all() and plain.steps[0] == NAV.max_steps and plain.loop_breaks is None
    ruled = fly(agent, env, False)
    assert (ruled.route(0)[:, :3] != start).any(axis=1).any() and (ruled.loop_breaks[: env.num_envs] >= 1).all()
    np.testing.assert_array_equal(ruled.poses, fly(agent, env, False).poses)  # deterministic
    mixed = fly(agent, env, False, break_loops=torch.arange(env.num_envs) % 2 == 0)  # per env
    np.testing.assert_array_equal(mixed.route(0), ruled.route(0))
    np.testing.assert_array_equal(mixed.route(1), plain.route(1))
