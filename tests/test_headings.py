"""`EnvConfig(headings=8)`: 45 degree yaw steps and diagonal moves (issue 11, section 2). The Taichi env against
the numpy reference on random cities and on a 45-degree turned footprint, for every observation preset and
both inspections; the move rule (no corner cutting), the path length, the entry-face rule on a staircase, the
config's refusals, old checkpoints and a tiny training run. H = 4 is covered by the existing tests."""

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import shapely
import torch
from shapely import affinity
from helpers import random_city
from test_env_parity import assert_same, assert_step_matches

from taichi_city.city import EMPTY, city_from_dict
from taichi_city.config import (
    ACTIONS,
    HEADINGS,
    STAT,
    EnvConfig,
    heading_units,
    heading_vectors,
    observation_layout,
    ray_directions,
)
from taichi_city.env import InspectionEnv
from taichi_city.facades import DIRECTIONS
from taichi_city.reference import ReferenceEnv, entry_face, march

ROOT = Path(__file__).resolve().parents[1]
A = {name: i for i, name in enumerate(ACTIONS)}
N_ENVS, N_STEPS = 8, 250
F32 = np.float32


def turned_square_city():
    """A 12 m square footprint turned by 45 degrees about (16, 16) (staircase walls), 6 m tall, and a box;
    the start 4.6 m from the south-west wall."""
    square = affinity.translate(affinity.rotate(shapely.box(-6, -6, 6, 6), 45.0, origin=(0, 0)), 16, 16)
    ring = np.round(np.asarray(square.exterior.coords)[:-1], 4).tolist()
    return city_from_dict({"name": "turned", "size": [32, 32, 8], "cell": [1, 2], "start": [8.5, 8.5, 1.5],
                           "buildings": [{"footprint": ring, "height": 6}, {"min": [25, 3, 0], "max": [28, 6, 4]}]})


CASES = {
    "paper": dict(obs_preset="paper", target_method="C"),
    "body": dict(obs_preset="body", target_method="B", one_building=False),
    "nav": dict(obs_preset="nav", target_method="A"),
}


def fly_both(city, cfg: EnvConfig, seed: int) -> dict:
    """Random flights in both envs, compared step by step; counts of what they exercised."""
    fast, ref = InspectionEnv(city, N_ENVS, cfg), ReferenceEnv(city, N_ENVS, cfg)
    assert_same(0, "obs", fast.outputs.obs.numpy(), ref.reset())
    rng = np.random.default_rng(seed)
    p = np.array([0.3, 0.08, 0.1, 0.1, 0.06, 0.06, 0.15, 0.15])  # forward and turns: close to the walls
    c = {"inspections": 0, "diagonal_inspections": 0, "diagonal_moves": 0, "corner_blocks": 0, "done": 0}
    for step in range(N_STEPS):
        actions = rng.choice(8, size=N_ENVS, p=p).astype(np.int32)
        before = [(s["pos"].copy(), s["yaw"]) for s in ref.state]
        out, want = fast.step(torch.from_numpy(actions)), ref.step(actions)
        done = assert_step_matches(step, out, want)
        c["done"] += int(done.sum())
        c["inspections"] += int((want["cell"] >= 0).sum())
        c["diagonal_inspections"] += int(((want["cell"] >= 0) & (want["pose"][:, 3] % 2 == 1)).sum())
        for e, (pos, yaw) in enumerate(before):
            d = ref._delta(yaw, int(actions[e]))
            if d[0] and d[1]:
                new = pos + d
                c["diagonal_moves"] += int((want["pose"][e, :3] == new).all())
                inside = all(0 <= new[a] < city.size[a] for a in range(3))
                if inside and ref.grid[new[0], new[1], new[2]] == EMPTY and ref._move(pos, d) == "blocked":
                    c["corner_blocks"] += 1
        if step % 25 == 0:
            for e in range(N_ENVS):
                assert (fast.inspected_flags(e) == ref.state[e]["inspected"]).all(), f"step {step}: env {e} cells"
    return c


@pytest.mark.parametrize("inspection", ["paper", "camera"])
@pytest.mark.parametrize("preset", list(CASES))
def test_eight_headings_match_the_reference(preset, inspection):
    cfg = EnvConfig(headings=8, inspection=inspection, max_steps=120, **CASES[preset])
    seed = list(CASES).index(preset) + 3 * (inspection == "camera")
    boxes = fly_both(random_city(40 + seed, n_buildings=4), cfg, seed)
    wall = fly_both(turned_square_city(), cfg, seed)  # at odd yaws the paper ray inspects its staircase walls
    for c in (boxes, wall):
        assert c["inspections"] > 20 and c["diagonal_inspections"] > 5 and c["done"] > 8, c
        assert c["diagonal_moves"] > 200 and c["corner_blocks"] > 0, c


def test_heading_tables():
    np.testing.assert_array_equal(heading_vectors(4), DIRECTIONS)
    v = heading_vectors(8)
    np.testing.assert_array_equal(v[::2], DIRECTIONS)
    theta = 2 * np.pi * np.arange(8) / 8
    np.testing.assert_allclose(heading_units(8), np.stack([np.cos(theta), np.sin(theta)], 1), atol=1e-15)
    cfg = EnvConfig(headings=8)
    rays = ray_directions(cfg)
    assert rays.shape == (8, cfg.n_rays, 3)
    np.testing.assert_array_equal(rays[::2], ray_directions(EnvConfig()))  # the axis yaws are H = 4's
    forward = rays[1, cfg.ray_elevations_deg.index(0.0) * len(cfg.ray_azimuths_deg) + cfg.ray_azimuths_deg.index(0.0)]
    np.testing.assert_allclose(forward, [math.sqrt(0.5), math.sqrt(0.5), 0.0], rtol=1e-6)


CROSS = {"name": "cross", "size": [9, 9, 4], "cell": [1, 2], "start": [4.5, 4.5, 0.5], "start_yaw_deg": 90}


def one_step(city_dict: dict, actions: list[str], cfg: EnvConfig | None = None):
    """Both envs flown through `actions` (names); the last step's outputs of each."""
    cfg = cfg or EnvConfig(headings=8, obs_preset="nav", max_steps=50)
    city = city_from_dict(city_dict)
    fast, ref = InspectionEnv(city, 1, cfg), ReferenceEnv(city, 1, cfg)
    assert_same(0, "obs", fast.outputs.obs.numpy(), ref.reset())
    for step, name in enumerate(actions):
        act = np.array([A[name]], np.int32)
        out, want = fast.step(torch.from_numpy(act)), ref.step(act)
        assert_step_matches(step, out, want)
    return fast, out


@pytest.mark.parametrize("side", [(5, 4), (4, 5), None])
def test_diagonal_moves_do_not_cut_corners(side):
    """At yaw 45 degrees forward is (+1, +1): blocked (a collision, no move) when either side voxel is a
    building although the target (5, 5) is free; with no side voxel taken it moves."""
    city = dict(CROSS, buildings=[{"min": [side[0], side[1], 0], "max": [side[0] + 1, side[1] + 1, 2]}] if side
                else [{"min": [6, 1, 0], "max": [7, 2, 1]}])
    fast, out = one_step(city, ["turn_right", "forward"])  # the start faces +y (yaw 2 of 8): turn to 45 deg
    pose = out.pose.numpy()[0].tolist()
    slots = {name: s for name, s, _ in observation_layout(fast.cfg)}
    obs = out.obs.numpy()[0]
    if side:
        assert pose == [4, 4, 0, 1] and fast.collisions.to_numpy()[0] == 1
        assert obs[slots["blocked"]][0] == 1 and obs[slots["free_moves"]][A["forward"]] == 0
    else:
        assert pose == [5, 5, 0, 1] and fast.collisions.to_numpy()[0] == 0
        assert obs[slots["free_moves"]][A["forward"]] == 1


def test_path_length_is_sqrt2_per_diagonal_move():
    """Three diagonal moves and one vertical (axis) move: 3 sqrt(2) + 1 m, summed in float32 as the env does."""
    city = dict(CROSS, size=[12, 12, 3], start=[1.5, 1.5, 0.5], start_yaw_deg=0,
                buildings=[{"min": [10, 10, 0], "max": [11, 11, 1]}])
    cfg = EnvConfig(headings=8, max_steps=5)
    fast, out = one_step(city, ["turn_left", "forward", "forward", "forward", "up"], cfg)
    assert bool(out.truncated[0])
    want = F32(0)
    for length in (math.sqrt(2),) * 3 + (1.0,):
        want += F32(length)
    assert out.final.numpy()[0, STAT["path_length_m"]] == want
    assert out.final.numpy()[0, STAT["path_length_m"]] == pytest.approx(3 * math.sqrt(2) + 1, rel=1e-6)
    assert out.pose.numpy()[0].tolist() == [4, 4, 1, 1]
    assert fast.episode_stats(0)["path_length_m"] == 0.0  # the truncated episode was reset


STAIRS = {"name": "stairs", "size": [6, 6, 4], "cell": [1, 2], "start": [0.5, 0.5, 0.5], "start_yaw_deg": 0}


@pytest.mark.parametrize("boxes, face", [
    ([((1, 2), (3, 3))], 3),  # (1, 2) and (2, 2): the x face of (2, 2) is covered, the -y face exposed
    ([((2, 1), (3, 3))], 2),  # (2, 1) and (2, 2): the -x face is exposed (and first)
    ([((2, 2), (3, 4)), ((3, 2), (4, 3))], 2),  # both faces exposed: x first
    ([((1, 2), (3, 3)), ((2, 1), (3, 2))], -1),  # both covered: the ray slips between (1, 2) and (2, 1)
])
def test_entry_face_on_a_staircase(boxes, face):
    """The 45 degree ray from (0.5, 0.5) enters voxel (2, 2) through its corner (2, 2), 2.12 m away: the
    cell is the one of the first exposed entry face, in both envs."""
    stairs = dict(STAIRS, buildings=[{"boxes": [{"min": [a[0], a[1], 0], "max": [b[0], b[1], 2]} for a, b in boxes]}])
    city = city_from_dict(stairs)
    d = np.array([math.sqrt(0.5), math.sqrt(0.5), 0], F32)
    t, v = march(city.grid, np.array([0, 0, 0]), d, 3.0)
    assert v.tolist() == [2, 2, 0] and t == pytest.approx(1.5 * math.sqrt(2), rel=1e-6)
    assert entry_face(city.grid, np.array([0, 0, 0]), d, v, t) == face
    c = city.cells
    want = -1 if face < 0 else int(c.slot_cell[c.column_base[2, 2, face] + 0])
    assert face < 0 or want >= 0
    cfg = EnvConfig(headings=8, one_building=False, max_steps=20)
    _fast, out = one_step(stairs, ["turn_left"], cfg)
    assert int(out.cell[0]) == want


def test_entry_face_reduces_to_the_face_ahead_at_four_headings():
    """On axis rays the rule gives the face facing the drone, `(yaw + 2) % 4`, wherever the ray hits."""
    city = random_city(5, n_buildings=5)
    rng = np.random.default_rng(0)
    free = np.argwhere(city.grid == EMPTY)
    hits = 0
    for p in free[rng.choice(len(free), 1000, replace=False)]:
        for yaw in range(4):
            d = np.array([*DIRECTIONS[yaw], 0], F32)
            t, v = march(city.grid, p, d, 3.0)
            if v is not None:
                assert entry_face(city.grid, p, d, v, t) == (yaw + 2) % 4
                hits += 1
    assert hits > 100


@pytest.mark.parametrize("bad", [6, 0, True, "8", 8.0, 8.5])
def test_bad_headings_are_refused(bad):
    with pytest.raises(ValueError, match="headings must be one of"):
        EnvConfig(headings=bad)
    assert HEADINGS == (4, 8)


def test_old_checkpoint_config_reads_as_four_headings():
    from taichi_city.rl.checkpoint import env_config_from_dict

    d = dataclasses.asdict(EnvConfig(obs_preset="body"))
    del d["headings"]
    assert env_config_from_dict(d).headings == 4
    d["headings"] = 8
    assert env_config_from_dict(d).headings == 8
    d["headings"] = 5
    with pytest.raises(Exception, match="headings"):
        env_config_from_dict(d)
    bundled = ROOT / "checkpoints" / "ppo_body_one_building.pt"  # trained before headings existed
    if bundled.exists():
        stored = torch.load(bundled, weights_only=False)["env_config"]
        assert "headings" not in stored and env_config_from_dict(stored).headings == 4


def test_ppo_trains_at_eight_headings(tmp_path):
    """A tiny `agents/ppo_taichi.py --headings 8` run: the checkpoint stores the headings."""
    city = str(ROOT / "cities" / "curriculum" / "01_1_building.json")
    r = subprocess.run([sys.executable, str(ROOT / "agents" / "ppo_taichi.py"), "--city", city, "--num-envs", "8",
                        "--num-steps", "4", "--num-minibatches", "2", "--hidden", "32", "--no-progress", "--seed", "0",
                        "--threads", "1", "--total-timesteps", "64", "--headings", "8", "--runs-dir", str(tmp_path)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    (ckpt,) = tmp_path.glob("*/checkpoint.pt")
    saved = torch.load(ckpt, weights_only=False)
    assert saved["env_config"]["headings"] == 8 and saved["args"]["headings"] == 8


def test_pool_of_cities_at_eight_headings_swaps_without_compiling():
    """Three cities in one env at 8 headings (each start yaw scaled to the 8-heading index), against a reference
    per city; then a city swapped into a slot compiles nothing and flies on in parity."""
    from test_env_pool import PooledReference, compiled_kernels

    from taichi_city.pool import CityArrays, PoolCapacity

    cfg = EnvConfig(headings=8, obs_preset="nav", max_steps=100)
    cities = [random_city(s, size=(16, 14, 7), n_buildings=3) for s in (61, 62, 63)]
    spare = random_city(64, size=(16, 14, 7), n_buildings=3)
    capacity = PoolCapacity.fitting([CityArrays.from_city(c) for c in cities + [spare]], slots=3)
    env_slots = np.array([2, 0, 1, 1, 0, 2])
    fast = InspectionEnv(cities, len(env_slots), cfg, capacity=capacity, env_slots=env_slots)
    ref = PooledReference(cities, env_slots, cfg)
    want = np.array([[*c.start_pose[:3], 2 * c.start_pose[3]] for c in cities])[env_slots]
    np.testing.assert_array_equal(fast.start_poses, want)
    assert {c.start_pose[3] for c in cities} != {0}, "some start faces another way than +x"
    rng = np.random.default_rng(1)

    def fly(steps):
        for t in range(steps):
            actions = rng.integers(0, len(ACTIONS), len(env_slots)).astype(np.int32)
            assert_step_matches(t, fast.step(torch.from_numpy(actions)), ref.step(actions))

    fly(120)
    before = compiled_kernels()
    fast.set_city(1, spare)
    ref.replace(1, spare, cfg)
    fly(120)
    assert compiled_kernels() == before


def test_one_city_start_pose_and_gym_at_eight_headings():
    import gymnasium as gym

    import taichi_city.gym  # noqa: F401  (registers the env)

    city = random_city(3)
    env = InspectionEnv(city, 2, EnvConfig(headings=8))
    assert env.start_pose == (*city.start_pose[:3], 2 * city.start_pose[3])
    assert env.outputs.obs.numpy()[0, 3] == np.float32(2 * city.start_pose[3] / 8)  # the paper's yaw slot
    path = ROOT / "cities" / "curriculum" / "01_1_building.json"
    envs = gym.make_vec("taichi_city/Inspection-v0", num_envs=2, city=str(path), headings=8, max_steps=4)
    inner = envs.unwrapped.env
    assert inner.cfg.headings == 8
    ref = ReferenceEnv(inner.city, 2, inner.cfg)
    envs.reset()
    ref.reset()
    for a in ("turn_left", "forward", "forward", "forward"):
        _obs, _r, _term, trunc, infos = envs.step(np.full(2, A[a]))
        want = ref.step(np.full(2, A[a]))
    path = want["final"][:, STAT["path_length_m"]]
    assert trunc.all() and (infos["final_info"]["path_length_m"] == path).all() and path.min() > 1.4


def test_entry_face_kernel_matches_the_reference_on_random_cities():
    """`VoxelGrid.entry_face_in` after the skipping march against `reference.entry_face` after the unit-step
    DDA, from every free voxel of random cities along the four diagonal headings (ties at every corner)."""
    import taichi as ti

    from taichi_city.config import inverse_directions
    from taichi_city.rays import MISS, VoxelGrid

    @ti.kernel
    def faces(grid: ti.template(), starts: ti.types.ndarray(), d: ti.math.vec3, inv: ti.math.vec3, max_t: ti.f32,
              out: ti.types.ndarray()):
        for n in range(starts.shape[0]):
            v0 = ti.math.ivec3(starts[n, 0], starts[n, 1], starts[n, 2])
            t, v = grid.march(v0, d, inv, max_t)
            out[n] = -2
            if t < MISS:
                out[n] = grid.entry_face_in(0, v, ti.cast(v0, ti.f32) + 0.5, d, inv, t)

    seen = set()
    for seed in (1, 2):
        city = random_city(seed, size=(14, 12, 3), n_buildings=5)
        grid = VoxelGrid(city.grid)
        starts = np.argwhere(city.grid == EMPTY).astype(np.int32)
        for yaw in (1, 3, 5, 7):
            d = np.array([*heading_units(8)[yaw], 0.0], F32)
            got = np.zeros(len(starts), np.int32)
            faces(grid, starts, ti.math.vec3(*d), ti.math.vec3(*inverse_directions(d)), 6.0, got)
            for p, g in zip(starts, got):
                t, v = march(city.grid, p, d, 6.0)
                assert g == (-2 if v is None else entry_face(city.grid, p, d, v, t)), (seed, yaw, p)
            seen |= set(got.tolist())
    assert seen == {-2, -1, 0, 1, 2, 3}, "misses, covered corners and every face"
