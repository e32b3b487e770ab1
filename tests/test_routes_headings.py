"""Routes of the 8-heading world (`EnvConfig.headings = 8`): 45-degree yaws and diagonal moves in the route
CSV, the replay's checks (the env's moves, no corner cutting), refusals at 4 headings naming the row, and
path lengths in metres with sqrt(2) per diagonal move."""

import math

import numpy as np
import pytest

from taichi_city.city import EMPTY, city_from_dict
from taichi_city.config import ACTIONS, STAY, EnvConfig, heading_vectors
from taichi_city.routes import (RouteError, path_length_m, poses_to_actions, read_route, read_route_csv, start_pose,
                                turn_count, with_headings, write_route_csv)

A = {name: i for i, name in enumerate(ACTIONS)}
DIAMOND = {"name": "diamond", "size": [40, 30, 8], "cell": [1, 2], "start": [22.5, 10.5, 0.5], "start_yaw_deg": 90,
           "buildings": [{"footprint": [[25.25, 15], [20.25, 20], [15.25, 15], [20.25, 10]], "height": 6}]}
"""A 7.1 m square footprint turned 45 degrees (|x - 20.25| + |y - 15| <= 5: no voxel centre on its walls), the
start 1.24 m off its south-east wall."""


def diamond_route() -> np.ndarray:
    """Along the south-east wall facing it (yaw 135 degrees, strafing right: diagonal moves), round the east
    corner (a turn to 180 degrees and a move along y), along the north-east wall facing it (225 degrees), then
    a blocked move (a repeated row). Every voxel is 1.24 m from the wall's line."""
    poses = [(22, 10, 0, 2), (22, 10, 0, 3)]
    poses += [(22 + n, 10 + n, 0, 3) for n in range(1, 5)]
    poses += [(26, 14, 0, 4), (26, 15, 0, 4), (26, 15, 0, 5)]
    poses += [(26 - n, 15 + n, 0, 5) for n in range(1, 5)]
    poses.append(poses[-1])
    return np.array(poses, dtype=np.int64)


def test_heading_vectors_follow_the_contract():
    assert heading_vectors(4).tolist() == [[1, 0], [0, 1], [-1, 0], [0, -1]]
    assert heading_vectors(8).tolist() == [[1, 0], [1, 1], [0, 1], [-1, 1], [-1, 0], [-1, -1], [0, -1], [1, -1]]
    with pytest.raises(ValueError, match=r"headings must be one of \(4, 8\), got 6"):
        read_route_csv("unused.csv", headings=6)


def test_diagonal_route_csv_round_trip_and_actions(tmp_path):
    city = city_from_dict(DIAMOND)
    poses = diamond_route()
    assert start_pose(city, 8) == (22, 10, 0, 2) and start_pose(city, 4) == city.start_pose
    path = tmp_path / "diamond.csv"
    write_route_csv(path, poses, city=city, headings=8)
    rows = path.read_text().splitlines()
    assert rows[1].startswith("0,22.5,10.5,0.5,90,diamond,") and rows[2] == "1,22.5,10.5,0.5,135,,"
    assert [int(r.split(",")[4]) for r in rows[1:]] == [90] + [135] * 5 + [180] * 2 + [225] * 6
    route = read_route(path, headings=8)
    assert route.headings == 8 and np.array_equal(route.poses, poses)
    assert np.array_equal(read_route_csv(path, city, headings=8), poses)
    actions = poses_to_actions(city, poses, headings=8).tolist()
    assert actions == ([A["turn_left"]] + [A["right"]] * 4 + [A["turn_left"], A["right"], A["turn_left"]]
                       + [A["right"]] * 4 + [STAY])
    assert path_length_m(poses) == pytest.approx(8 * math.sqrt(2) + 1)
    assert isinstance(path_length_m(poses), float) and turn_count(poses, 8) == 3


def test_a_45_degree_yaw_is_refused_at_4_headings(tmp_path):
    path = tmp_path / "diamond.csv"
    write_route_csv(path, diamond_route(), headings=8)
    with pytest.raises(RouteError) as err:
        read_route_csv(path)  # 4 headings by default
    message = str(err.value)
    assert "\n" not in message and f"{path}: line 3: pose (22.5, 10.5, 0.5, 135 deg)" in message
    assert "multiple of 90" in message and "EnvConfig(headings=8)" in message
    with pytest.raises(RouteError, match="line 3: yaw index 5 is not one of the 4 headings.*headings=8"):
        poses_to_actions(city_from_dict(DIAMOND), np.array([(22, 10, 0, 1), (22, 10, 0, 5)]))


def test_a_diagonal_step_is_refused_at_4_headings(tmp_path):
    city = city_from_dict(DIAMOND)
    path = tmp_path / "diagonal.csv"
    path.write_text("step,x,y,z,yaw_deg\n0,22.5,10.5,0.5,90\n1,23.5,11.5,0.5,90\n")
    poses = read_route_csv(path)  # every yaw is a multiple of 90
    with pytest.raises(RouteError) as err:
        poses_to_actions(city, poses, source=str(path))
    message = str(err.value)
    assert "\n" not in message and message.startswith(f"{path}: line 3: from (22.5, 10.5, 0.5) m, yaw 90 deg")
    assert "diagonal move" in message and "EnvConfig(headings=8)" in message
    # with 8 headings the same step is no move of the drone facing +y (yaw index 2): forward is (0, 1)
    with pytest.raises(RouteError, match="line 3: .* is not a move along the heading's forward or left vector"):
        poses_to_actions(city, read_route_csv(path, headings=8), source=str(path), headings=8)


def test_diagonal_moves_do_not_cut_corners():
    city = city_from_dict(DIAMOND)
    g = city.grid[:, :, 0]
    assert g[20, 10] != EMPTY and EMPTY == g[21, 10] == g[20, 9] == g[21, 9] == g[20, 8]  # the south corner
    # facing 45 degrees, backward twice (-1, -1): past free side voxels
    past = np.array([(22, 10, 0, 2), (22, 10, 0, 1), (21, 9, 0, 1), (20, 8, 0, 1)])
    assert poses_to_actions(city, past, headings=8).tolist() == [A["turn_right"], A["backward"], A["backward"]]
    # left to (21, 10), turn to 135 degrees, left (-1, -1) to (20, 9): both ends free, the side (20, 10) is not
    cut = np.array([(22, 10, 0, 2), (21, 10, 0, 2), (21, 10, 0, 3), (20, 9, 0, 3)])
    with pytest.raises(RouteError, match=r"line 5: the diagonal move .* cuts the corner of building 0 at voxel "
                                         r"\(20, 10, 0\)"):
        poses_to_actions(city, cut, headings=8)


def test_four_heading_routes_are_unchanged(tmp_path):
    poses = np.array([[1, 3, 0, 0], [2, 3, 0, 0], [2, 3, 0, 0], [2, 2, 0, 0], [2, 2, 0, 1], [2, 2, 1, 1]])
    path = tmp_path / "route.csv"
    write_route_csv(path, poses)
    write_route_csv(tmp_path / "four.csv", poses, headings=4)
    assert path.read_bytes() == (tmp_path / "four.csv").read_bytes()
    assert path.read_text().splitlines()[5] == "4,2.5,2.5,0.5,90"
    assert path_length_m(poses) == 3.0 and turn_count(poses) == 1
    assert with_headings(EnvConfig(), None) == EnvConfig() == with_headings(EnvConfig(headings=8), 4)


def test_replay_takes_the_headings_from_the_env_config():
    from taichi_city.env import InspectionEnv
    from taichi_city.routes import replay_route

    city = city_from_dict(DIAMOND)
    replay = replay_route(InspectionEnv(city, 1, EnvConfig(headings=8)), diamond_route())
    assert replay.path_length_m == pytest.approx(8 * math.sqrt(2) + 1) and replay.turns == 3
    assert replay.inspected.sum() > 0
    with pytest.raises(RouteError, match="line 8: yaw index 4 is not one of the 4 headings"):
        replay_route(InspectionEnv(city, 1, EnvConfig()), diamond_route())  # H = 8 poses in a 4-heading env
