"""The env's contract: terminal/reset semantics, zero copy, layout, building order and route files."""

import numpy as np
import pytest
import torch

from taichi_city.city import city_from_dict
from taichi_city.config import FINAL_STATS, EnvConfig, obs_dim, observation_layout
from taichi_city.env import ACTIONS, InspectionEnv, StepOutputs
from taichi_city.routes import RouteError, read_route_csv, replay_route, write_route_csv

A = {name: i for i, name in enumerate(ACTIONS)}
S = {name: i for i, name in enumerate(FINAL_STATS)}

# One 2 x 1 x 2 m block (6 cells: 2 on each long face, 1 on each end) and a start facing it.
BLOCK = {"name": "block", "size": [8, 7, 4], "cell": [1, 2], "start": [1.5, 3.5, 0.5],
         "buildings": [{"min": [3, 3, 0], "max": [5, 4, 2]}]}


def make_env(n=2, **cfg):
    return InspectionEnv(city_from_dict(BLOCK), n, EnvConfig(**cfg))


def act(env, *names):
    return env.step(torch.tensor([A[n] for n in names], dtype=torch.int32))


def test_out_of_range_terminates_and_resets_in_the_same_step():
    env = make_env()
    out = act(env, "down", "turn_left")
    assert out.terminated.tolist() == [True, False] and out.truncated.tolist() == [False, False]
    assert out.reward[0] == pytest.approx(-1e-3 - 1e-6)
    assert out.final[0, S["success"]] == 0 and out.final[0, S["steps"]] == 1
    assert out.final[0, S["reward_out_of_range"]] == pytest.approx(-1e-3)
    # Auto-reset: the observation is already the next episode's first one (the start pose).
    start_obs = make_env(1).outputs.obs[0]
    assert torch.equal(out.obs[0], start_obs)
    assert out.pose[1].tolist() == [1, 3, 0, 1]


def test_collision_is_blocked_and_counted():
    env = make_env(1, max_steps=3)
    act(env, "forward")  # (1,3,0) -> (2,3,0), facing the block's west face at 0.5 m: inspected
    out = act(env, "forward")  # into the building: blocked
    assert out.pose[0].tolist() == [2, 3, 0, 0]
    out = act(env, "turn_left")
    assert out.truncated.tolist() == [True] and out.terminated.tolist() == [False]
    assert out.final[0, S["collisions"]] == 1 and out.final[0, S["path_length_m"]] == 1
    assert out.final[0, S["coverage"]] == pytest.approx(1 / 6)


def test_a_full_inspection_succeeds_with_the_papers_rewards():
    env = make_env(1)
    # Around the block anticlockwise from its west face, 0.5 m from the walls, facing them, sidestepping.
    route = ["forward", "right", "turn_left", "right", "right", "right", "turn_left", "right", "right",
             "turn_left", "right", "right"]
    rewards, flags = [], []
    for name in route:
        out = act(env, name)
        rewards.append(float(out.reward[0]))
        flags.append(bool(out.terminated[0]))
    assert flags[-1] and not any(flags[:-1])
    final = out.final[0]
    assert final[S["success"]] == 1 and final[S["coverage"]] == 1
    assert final[S["path_length_m"]] == 9 and final[S["steps"]] == 12
    # Cells 2..6 each follow one in the same row 1 m away: 1e-2; the first gets the "other" term.
    cells = 1e-3 + 5 * 1e-2
    assert final[S["reward_cells"]] == pytest.approx(cells, rel=1e-5)
    assert final[S["reward_all_done"]] == 1.0
    assert final[S["return"]] == pytest.approx(sum(rewards), rel=1e-5)
    terms = [k for k in FINAL_STATS if k.startswith("reward_")]
    assert sum(float(final[S[t]]) for t in terms) == pytest.approx(float(final[S["return"]]), rel=1e-5)


def test_steps_write_into_the_same_tensors_zero_copy():
    env = make_env(4)
    ptrs = {k: getattr(env.outputs, k).data_ptr() for k in StepOutputs.__dataclass_fields__}
    for t in range(50):
        out = env.step(torch.randint(0, 8, (4,), dtype=torch.int32))
        assert out is env.outputs
    assert {k: getattr(env.outputs, k).data_ptr() for k in ptrs} == ptrs
    # Writing into caller-provided views (a rollout buffer) works the same way.
    buf = torch.zeros(3, 4, env.obs_dim)
    views = StepOutputs(buf[1], torch.zeros(4), torch.zeros(4, dtype=torch.bool), torch.zeros(4, dtype=torch.bool),
                        torch.zeros(4, len(FINAL_STATS)), torch.zeros(4, 4, dtype=torch.int32),
                        torch.zeros(4, dtype=torch.int32), torch.zeros(4, env.obs_dim))
    env.step(torch.zeros(4, dtype=torch.int32), views)
    assert buf[1].abs().sum() > 0 and buf[0].abs().sum() == 0 and buf[2].abs().sum() == 0


def test_the_step_hands_out_the_inspected_cell_and_the_final_observation():
    env, replayed = make_env(2, max_steps=3), make_env(1, max_steps=3)
    out = act(env, "forward", "turn_left")  # env 0 inspects the west face's lower cell; env 1 sees nothing
    assert out.cell.tolist() == [int(replayed.replay(np.array([A["forward"]]))[0]), -1]
    assert out.cell[0] >= 0 and env.inspected_flags(0)[out.cell[0]]
    before = out.obs.clone()
    out.final_obs.fill_(7.0)
    out = act(env, "forward", "turn_left")  # env 0: blocked by the wall, nothing new; env 1: faces -x
    assert out.cell.tolist() == [-1, -1]
    assert (out.final_obs == 7.0).all(), "rows of envs that did not finish are left as they are"
    out = act(env, "turn_left", "down")  # env 0 truncated at step 3; env 1 leaves the field
    assert out.truncated.tolist() == [True, False] and out.terminated.tolist() == [False, True]
    # The final observation is the state the action reached: env 0 turned left at (2, 3, 0); env 1 did not move.
    assert out.final_obs[0, :3].tolist() == pytest.approx(before[0, :3].tolist())
    assert out.final_obs[0, 3] == pytest.approx(0.25)
    assert out.final_obs[1, :4].tolist() == pytest.approx([1.5 / 8, 3.5 / 7, 0.5 / 4, 0.5])
    start_obs = make_env(1).outputs.obs[0]
    assert torch.equal(out.obs[0], start_obs) and torch.equal(out.obs[1], start_obs)  # already reset


def test_observation_layout_is_derived_from_the_config():
    cfg = EnvConfig(ray_azimuths_deg=(-20.0, 20.0), ray_elevations_deg=(0.0,))
    layout = observation_layout(cfg)
    assert [name for name, _, _ in layout] == ["position", "yaw", "to_target", "rays"]
    assert obs_dim(cfg) == 7 + 2 == InspectionEnv(city_from_dict(BLOCK), 1, cfg).obs_dim
    obs = make_env(1).outputs.obs[0]
    assert obs[:3].tolist() == pytest.approx([1.5 / 8, 3.5 / 7, 0.5 / 4])
    assert 0 < obs[7 + 7] < 1  # the forward ray (elevation 0, azimuth 0) sees the block 1.5 m away
    assert obs[7 + 7] == pytest.approx(1.5 / 20)


def test_building_order_is_validated():
    city = city_from_dict({**BLOCK, "size": [12, 7, 4],
                           "buildings": BLOCK["buildings"] + [{"min": [7, 3, 0], "max": [9, 4, 2]}]})
    env = InspectionEnv(city, 1, building_order=[1, 0])
    assert int(env.current[0]) == 1
    with pytest.raises(ValueError, match="each of the 2 buildings"):
        env.set_building_order([0, 0])


def test_route_csv_round_trip_and_replay(tmp_path):
    env = make_env(1, one_building=False)
    poses = np.array([[1, 3, 0, 0], [2, 3, 0, 0], [2, 3, 0, 0], [2, 2, 0, 0], [2, 2, 0, 1]])
    path = tmp_path / "route.csv"
    write_route_csv(path, poses)
    assert path.read_text().splitlines()[:2] == ["step,x,y,z,yaw_deg", "0,1.5,3.5,0.5,0"]
    assert (read_route_csv(path) == poses).all()
    path.write_text(path.read_text() + "\n\n")  # trailing blank lines are fine
    assert (read_route_csv(path) == poses).all()
    replay = replay_route(env, poses)
    assert replay.inspected.sum() == 1 and replay.inspected_step.max() == 1
    assert replay.path_length_m == 2 and replay.turns == 1


@pytest.mark.parametrize("text, problem", [
    ("step,x,y\n0,1.5,3.5\n", "missing column(s) z, yaw_deg"),
    ("step,x,y,z,yaw_deg\n0,1.5,3.5,0.5,0\n1,a,3.5,0.5,0\n", "line 3: non-numeric"),
    ("step,x,y,z,yaw_deg\n0,1.5,3.5,0.5,0\n1,1.5,3.5,0.5,45\n", "line 3: pose"),
    ("step,x,y,z,yaw_deg\n0,1.5,3.5,0.5,0\n1,1.5,30.5,0.5,0\n", "line 3: pose (1.5, 30.5, 0.5) m, yaw 0 deg is outside"),
    ("step,x,y,z,yaw_deg\n0,1.5,3.5,0.5,0\n1,2.5,3.5,0.5,0\n2,3.5,3.5,0.5,0\n", "line 4: pose (3.5, 3.5, 0.5) m, yaw 0 deg is inside building 0"),
    ("step,x,y,z,yaw_deg\n0,1.5,3.5,0.5,0\n1,1.5,5.5,0.5,0\n", "line 3: from"),
    ("step,x,y,z,yaw_deg\n0,0.5,0.5,0.5,0\n", "line 2: the route starts"),
    ("step,x,y,z,yaw_deg\n0,1.5,3.5,0.5,0\n\n1,1.5,3.5,0.5,90\n", "line 3: empty row"),
])
def test_bad_routes_name_the_line(tmp_path, text, problem):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(RouteError) as err:
        replay_route(make_env(1), read_route_csv(path), source=str(path))
    assert problem in str(err.value)


def test_body_observation_is_relative_to_the_drone():
    env = make_env(1, obs_preset="body")
    obs = env.outputs.obs[0]
    # Target: the west face's cell, centre (3, 3.5, 1) m; the drone at (1.5, 3.5, 0.5) faces +x.
    assert obs[:3].tolist() == pytest.approx([1.5 / 1.5811, 0.0, 0.5 / 1.5811], abs=1e-4)
    assert obs[3] == pytest.approx(1.5811 / (1.5811 + 10), abs=1e-4)
    assert obs[4:6].tolist() == [-1.0, 0.0]  # the wall faces the drone
    out = act(env, "turn_left")  # facing +y: the target is on the right and its wall faces left (-x)
    assert out.obs[0, 1] < -0.9 and out.obs[0, 4:6].tolist() == [0.0, 1.0]
