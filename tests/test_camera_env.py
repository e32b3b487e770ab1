"""The camera model of inspection: the Taichi env against the numpy reference step by step (random walks
and planner routes), the per-cell GSD record, hand cases (frustum, range, incidence, occlusion) and the
configuration's refusals."""

import numpy as np
import pytest
import torch
from helpers import random_city
from test_env_parity import assert_same, assert_step_matches, fly_routes

from taichi_city.city import city_from_dict
from taichi_city.config import ACTIONS, CameraConfig, EnvConfig
from taichi_city.env import InspectionEnv
from taichi_city.planners import plan_route
from taichi_city.reference import ReferenceEnv

A = {name: i for i, name in enumerate(ACTIONS)}

CAMERAS = {  # config, city seed, steps, steps seeing several new cells at least
    "issue camera (GSD-bound reach 4.4 m), one building": (EnvConfig(inspection="camera", max_steps=150), 0, 300, 5),
    "wide camera, pitched, any building, method B": (
        EnvConfig(inspection="camera", one_building=False, target_method="B", max_steps=200,
                  camera=CameraConfig(hfov_deg=100.0, min_range_m=1.0, max_range_m=9.0, max_incidence_deg=70.0,
                                      required_gsd_mm=None, pitch_deg=-20.0)), 1, 200, 10),
    "narrow camera given both FOVs, method A, nav observation": (
        EnvConfig(inspection="camera", target_method="A", obs_preset="nav", max_steps=120,
                  camera=CameraConfig(hfov_deg=40.0, vfov_deg=60.0, min_range_m=0.5, max_range_m=6.0,
                                      max_incidence_deg=60.0, required_gsd_mm=None)), 2, 60, 0),
}


@pytest.mark.parametrize("name", list(CAMERAS))
def test_camera_env_matches_reference(name):
    cfg, seed, n_steps, min_several = CAMERAS[name]
    city = random_city(20 + seed, n_buildings=3 + seed)
    n = 4
    fast, ref = InspectionEnv(city, n, cfg), ReferenceEnv(city, n, cfg)
    assert fast.quality
    assert_same(0, "obs", fast.outputs.obs.numpy(), ref.reset())
    rng = np.random.default_rng(seed)
    p = np.array([0.25, 0.1, 0.1, 0.1, 0.08, 0.07, 0.15, 0.15])
    several = n_done = 0
    for step in range(n_steps):
        actions = rng.choice(8, size=n, p=p).astype(np.int32)
        before = [int(s["inspected"].sum()) for s in ref.state]
        out, want = fast.step(torch.from_numpy(actions)), ref.step(actions)
        done = assert_step_matches(step, out, want)
        n_done += int(done.sum())
        several += sum(int(s["inspected"].sum()) - b >= 2 for s, b, d in zip(ref.state, before, done) if not d)
        if step % 20 == 0 or step == n_steps - 1:
            for e in range(n):
                s = ref.state[e]
                assert (fast.inspected_flags(e) == s["inspected"]).all(), f"step {step}: env {e} cells"
                q = fast.cell_quality(e)
                seen = np.isfinite(s["gsd"])
                assert (np.isfinite(q["gsd_mm"]) == seen).all() and (q["step"] == s["step"]).all()
                np.testing.assert_allclose(q["gsd_mm"][seen], s["gsd"][seen], rtol=1e-6)
                np.testing.assert_allclose(q["incidence_deg"][seen], s["incidence"][seen], atol=1e-3)
    assert several >= min_several and n_done >= min(5, min_several), "the walk must see several cells at once"


@pytest.mark.parametrize("one_building", [True, False])
def test_camera_planner_routes_in_both_envs(one_building):
    """The paper sweep's routes with detours: whole buildings done, the next-building rule and resets."""
    city = random_city(31, n_buildings=4)
    cfg = EnvConfig(inspection="camera", one_building=one_building, max_steps=300,
                    camera=CameraConfig(hfov_deg=150.0, vfov_deg=150.0, min_range_m=0.0, max_range_m=6.0,
                                        max_incidence_deg=75.0, required_gsd_mm=None),
                    ray_azimuths_deg=(0.0,), ray_elevations_deg=(0.0,))
    (c,) = fly_routes(city, cfg, [plan_route(city, "2opt").order], n_envs=3, n_steps=250)
    assert c["inspections"] > 30 and c["successes"] >= 1 and c["next_building"] >= 3, c


WALL = {"name": "wall", "size": [14, 12, 8], "cell": [1, 2], "start": [2.5, 6.5, 2.5],
        "buildings": [{"min": [6, 2, 0], "max": [8, 10, 6]}]}
"""An 8 m wide, 6 m tall wall (x = 6 face towards -x) and the drone 3.5 m in front of it, facing it."""


def first_view(cfg: EnvConfig, city_dict=WALL, action="turn_left", back="turn_right") -> tuple[set, float]:
    """Cells inspected by turning away and back (the pose's view), and the step's cell reward."""
    env = InspectionEnv(city_from_dict(city_dict), 1, cfg)
    env.step(torch.tensor([A[action]], dtype=torch.int32))
    out = env.step(torch.tensor([A[back]], dtype=torch.int32))
    return set(np.flatnonzero(env.inspected_flags(0)).tolist()), float(out.reward[0])


def test_one_pose_inspects_a_patch_bounded_by_incidence_and_gsd():
    city = city_from_dict(WALL)
    cells = city.cells
    cam = CameraConfig()
    seen, reward = first_view(EnvConfig(inspection="camera"))
    front = cells.direction == 2
    p = np.array([2.5, 6.5, 2.5])
    q = cells.centre - p
    d = np.linalg.norm(q, axis=1)
    want = front & (d <= cam.reach_m) & (3.5 / d >= np.cos(np.radians(30)))  # facing the wall: -q.n = 3.5
    assert seen == set(np.flatnonzero(want).tolist()) and len(seen) >= 6
    assert reward > 1.2e-3, "each new cell adds its term (the first 1e-3, the others chained by distance)"
    # Here incidence binds (a 2.02 m radius on the wall); a finer GSD target (1.7 mm/px: within 3.78 m, a
    # 1.41 m radius) binds instead; with incidence up to 90 degrees and no GSD the frustum bounds the patch.
    fine, _ = first_view(EnvConfig(inspection="camera", camera=CameraConfig(required_gsd_mm=1.7)))
    assert fine < seen and all(np.linalg.norm(q[c]) <= 1.7 / cam.gsd_mm_per_m for c in fine)
    wide = seen
    frustum, _ = first_view(EnvConfig(inspection="camera", camera=CameraConfig(required_gsd_mm=None,
                                                                               max_incidence_deg=90.0)))
    in_frustum = front & (np.abs(q[:, 1]) <= 3.5 * np.tan(np.radians(42))) & \
        (np.abs(q[:, 2]) <= 3.5 * np.tan(np.radians(cam.vfov / 2)))
    assert wide < frustum and frustum == set(np.flatnonzero(in_frustum).tolist())


def test_occlusion_and_min_range():
    blocked = dict(WALL, buildings=WALL["buildings"] + [{"min": [4, 6, 0], "max": [5, 7, 6]}])
    cfg = EnvConfig(inspection="camera", one_building=False, camera=CameraConfig(required_gsd_mm=None))
    open_view, _ = first_view(cfg)
    behind, _ = first_view(cfg, blocked)
    city = city_from_dict(blocked)
    pillar = set(np.flatnonzero(city.cells.building == 1).tolist())
    wall_seen = behind - pillar
    assert wall_seen < open_view and len(open_view - wall_seen) >= 4, "the pillar hides part of the wall"
    near, _ = first_view(EnvConfig(inspection="camera", camera=CameraConfig(min_range_m=4.0, max_incidence_deg=60.0,
                                                                         required_gsd_mm=None)))
    assert near and all(np.linalg.norm(city_from_dict(WALL).cells.centre[c] - [2.5, 6.5, 2.5]) >= 4.0 for c in near)


def test_paper_rule_unchanged_and_no_camera_fields():
    env = InspectionEnv(city_from_dict(WALL), 2, EnvConfig())
    assert not env.camera and not env.quality and env.best_gsd.shape == (1, 1)
    with pytest.raises(ValueError, match="quality=True needs inspection='camera'"):
        InspectionEnv(city_from_dict(WALL), 1, EnvConfig(), quality=True)


def test_training_sized_camera_env_keeps_no_per_cell_record():
    env = InspectionEnv(city_from_dict(WALL), 65, EnvConfig(inspection="camera"))
    assert not env.quality and env.best_gsd.shape == (1, 1)
    with pytest.raises(ValueError, match="quality"):
        env.cell_quality(0)


@pytest.mark.parametrize("kw, message", [
    (dict(hfov_deg=0.0), "camera hfov_deg 0.0: the field of view must be between 0 and 180"),
    (dict(vfov_deg=-5.0), "camera vfov_deg -5.0"),
    (dict(min_range_m=5.0, max_range_m=5.0), "needs 0 <= min_range_m < max_range_m"),
    (dict(required_gsd_mm=0.5), "camera required_gsd_mm 0.5: this camera .* gives 0.9 mm/px at its min range 2 m"),
    (dict(max_incidence_deg=0.0), "max_incidence_deg"),
    (dict(width_px=0), "width_px"),
])
def test_bad_camera_is_one_clear_line(kw, message):
    with pytest.raises(ValueError, match=message) as e:
        CameraConfig(**kw)
    assert "\n" not in str(e.value)


def test_camera_config_round_trips_through_a_checkpoint_dict():
    import dataclasses

    from taichi_city.rl.checkpoint import env_config_from_dict

    cfg = EnvConfig(inspection="camera", camera=CameraConfig(hfov_deg=70.0))
    assert env_config_from_dict(dataclasses.asdict(cfg)) == cfg
    with pytest.raises(ValueError, match="inspection must be one of"):
        EnvConfig(inspection="lidar")


def test_camera_pool_swap_compiles_nothing_and_matches_per_city_references():
    """Three cities in one camera env (any building: the building boxes are per-slot fields), a city
    swapped into a slot: the reference per city agrees step by step and nothing is compiled again."""
    from test_env_pool import PooledReference, compiled_kernels, pool_cities

    from taichi_city.pool import CityArrays, PoolCapacity

    cfg = EnvConfig(inspection="camera", one_building=False, max_steps=120,
                    camera=CameraConfig(min_range_m=1.0, max_range_m=7.0, max_incidence_deg=60.0, required_gsd_mm=None))
    cities = pool_cities(4)
    spare = random_city(41, size=(20, 22, 9), n_buildings=3)
    capacity = PoolCapacity.fitting([CityArrays.from_city(c) for c in cities + [spare]], slots=3)
    env_slots = np.array([0, 1, 2, 2, 1, 0])
    env = InspectionEnv(cities, 6, cfg, capacity=capacity, env_slots=env_slots)
    ref = PooledReference(cities, env_slots, cfg)
    rng = np.random.default_rng(1)
    p = np.array([0.25, 0.1, 0.1, 0.1, 0.08, 0.07, 0.15, 0.15])
    inspected = 0

    def fly(steps):
        nonlocal inspected
        for t in range(steps):
            actions = rng.choice(8, size=6, p=p).astype(np.int32)
            want = ref.step(actions)
            assert_step_matches(t, env.step(torch.from_numpy(actions)), want)
            inspected += int((want["cell"] >= 0).sum())

    fly(80)
    before = compiled_kernels()
    env.set_city(1, spare)
    ref.replace(1, spare, cfg)
    fly(120)
    assert compiled_kernels() == before and inspected > 20
