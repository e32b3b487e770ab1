"""Env-steps per second of the Taichi env, the step before and after the ray cache, and where a step's time goes.

    python tools/bench_env.py                                   # paper60, 1 to 16,384 envs, profile at 4,096
    python tools/bench_env.py --envs 4096 --repeats 3 --device cuda

Two workloads: `random` (uniform random actions from the start pose: drones leave the field often, so
resets are part of the figure, and they stay in the open corner of the field) and `route` (every drone
flies the classical planner's route, each from a different point of it: near walls, inspecting on most
steps). For each env count it prints the legacy step (`InspectionEnv.legacy`: every ray marched for every
observation) beside the current one, measured in the same run and interleaved window by window (best of
`--repeats`, every variant over the same steps), because a shared host's speed drifts. The profile times the step with one part at a time
replaced by a stand-in that does nothing (`InspectionEnv.profile_off`) and reports the time saved, so a
part's cost includes what it causes (no inspection: no target search either); the rest is what no part
covers (kernel launch, moves, rewards, dones, outputs). The pooled row (`--pool`) flies random actions in one
env holding that many distinct cities drawn from `taichi_city.citydist` (each drone from its city's start,
anywhere free in the field), interleaved with the single city at the same env count, and times a city swap.
The camera rows (`--no-camera` skips them) time the camera model of inspection (`EnvConfig(inspection="camera")`, the
default camera) beside the paper's rule, both the current step, interleaved window by window: `random` as
above, `route` flying each rule's own classical route (the paper sweep, the camera sweep) with its order.
The heading rows (`--no-headings` skips them) time `EnvConfig(headings=8)` beside 4 in the same way, each
world flying its own sweep on `route`.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from typing import Callable, Literal

import numpy as np
import torch
import tyro

from taichi_city.city import City, CityError, load_city
from taichi_city.config import STAY, EnvConfig

WORKLOADS = ("random", "route")


@dataclass
class Args:
    city: str = "cities/paper60.json"
    """city file"""
    envs: tuple[int, ...] = (1, 256, 4096, 16384)
    """env counts, one row each"""
    seconds: float = 2.0
    """about how long each timing window lasts (a fixed step count, the same for every variant)"""
    repeats: int = 2
    """windows per figure, legacy and current interleaved; the best is reported"""
    workloads: tuple[Literal["random", "route"], ...] = WORKLOADS
    """which workloads to time"""
    profile_envs: int = 4096
    """env count of the profile (0: no profile)"""
    warmup_steps: int = 500
    """`route`: steps flown before timing, while the drones' start points along the route spread out"""
    reference_envs: int = 16
    """env count of the numpy reference run"""
    device: Literal["cpu", "cuda"] = "cpu"
    """where Taichi runs"""
    pool: int = 64
    """distinct cities of the pooled row, drawn from `taichi_city.citydist` (0: no pooled row)"""
    pool_envs: int = 4096
    """env count of the pooled row (the drones split evenly over the cities)"""
    pool_recipes: tuple[str, ...] = ("boxes",)
    """citydist recipes of the pooled cities (default: paper-like boxes, 21 to 60 of them)"""
    camera: bool = True
    """time the camera model beside the paper rule (--no-camera: no camera rows)"""
    camera_envs: tuple[int, ...] | None = None
    """env counts of the camera rows (default: --envs)"""
    headings: bool = True
    """time 8 headings (`EnvConfig(headings=8)`) beside 4 (--no-headings: no such rows)"""
    headings_envs: tuple[int, ...] = (256, 4096)
    """env counts of the heading rows"""


def memory_per_env_bytes(env) -> int:
    """Bytes of per-env state: Taichi fields with the env axis first, plus the step's torch tensors."""
    fields = [env.pos, env.yaw, env.inspected, env.epoch, env.remaining, env.b_remaining, env.current,
              env.order_pos, env.target, env.last_cell, env.steps, env.limit, env.path, env.collisions,
              env.ep_return, env.term_sum, env.rays, env.rays_stale, env.env_slot, env.last_action, env.blocked]
    if env.quality:  # the camera's per-cell record (evaluation-sized envs only)
        fields += [env.best_gsd, env.best_incidence, env.seen_step]
    total = 0
    for f in fields:
        bits = int("".join(c for c in f.dtype.to_string() if c.isdigit()))  # "i32", "u8", "f32"
        total += int(np.prod(f.shape)) * (f.n if hasattr(f, "n") else 1) * bits // 8
    total += sum(t.element_size() * t.numel() for t in vars(env.outputs).values())
    return total // env.num_envs


class Workload:
    """Actions for one env instance: `next()` gives this step's, after the previous step's outputs."""

    def __init__(self, kind: str, env, route: np.ndarray | None, warmup_steps: int, seed: int = 0):
        n, dev = env.num_envs, env.device
        self.env, self.kind = env, kind
        g = torch.Generator().manual_seed(seed)
        if kind == "random":
            self.table = torch.randint(0, 8, (64, n), generator=g, dtype=torch.int32).to(dev)
            self.t = 0
            return
        self.route = torch.as_tensor(route, dtype=torch.int32, device=dev)
        # Drone e waits at the start for its first `delay[e]` steps, so the drones spread along the route.
        self.ptr = -torch.randint(0, max(warmup_steps, 1), (n,), generator=g).to(dev)
        self.stay = torch.full((n,), STAY, dtype=torch.int32, device=dev)
        for _ in range(warmup_steps):
            env.step(self.next())

    def next(self) -> torch.Tensor:
        if self.kind == "random":
            self.t += 1
            return self.table[self.t % 64]
        out = self.env.outputs
        self.ptr = torch.where(out.terminated | out.truncated, 0, self.ptr + 1)
        return torch.where(self.ptr >= 0, self.route[self.ptr.clamp(0, len(self.route) - 1)], self.stay)


def timed(step: Callable[[], None], n_steps: int, sync: Callable[[], None]) -> float:
    """Steps per second of `step` over `n_steps` steps."""
    sync()
    t0 = time.perf_counter()
    for i in range(n_steps):
        step()
        if i % 32 == 31:
            sync()
    sync()
    return n_steps / (time.perf_counter() - t0)


def steps_for(step: Callable[[], None], seconds: float, sync: Callable[[], None]) -> tuple[int, int]:
    """How many steps of `step` take about `seconds`, measured over a tenth of that after one step;
    and how many steps that measurement took."""
    step()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds / 10:
        step()
        n += 1
    sync()
    return max(1, round(n * seconds / (time.perf_counter() - t0))), n + 1


def make_env(city: City | list[City], num_envs: int, cfg: EnvConfig, device: str, order, legacy=False,
             off=frozenset()):
    from taichi_city.env import InspectionEnv

    cls = InspectionEnv
    if legacy or off:
        cls = type("BenchEnv", (InspectionEnv,), {"legacy": legacy, "profile_off": frozenset(off)})
    return cls(city, num_envs, cfg, device=device, building_order=order)


def main(args: Args) -> int:
    try:
        city = load_city(args.city)
    except CityError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    for name, value in (("--seconds", args.seconds), ("--repeats", args.repeats), ("--reference-envs",
                                                                                   args.reference_envs)):
        if not value > 0:
            print(f"error: {name} must be positive, got {value}", file=sys.stderr)
            return 1
    if not args.envs or min(args.envs) < 1 or args.profile_envs < 0:
        print("error: --envs must list positive counts and --profile-envs be >= 0", file=sys.stderr)
        return 1
    if args.pool < 0 or (args.pool and args.pool_envs < args.pool):
        print(f"error: --pool must be >= 0 and --pool-envs at least --pool (one drone per city), got {args.pool} and "
              f"{args.pool_envs}", file=sys.stderr)
        return 1
    if args.device == "cuda" and not torch.cuda.is_available():
        print("error: --device cuda: no CUDA device is visible to torch", file=sys.stderr)
        return 1
    from taichi_city.runtime import init_taichi

    init_taichi(args.device)
    from taichi_city.env import PROFILE_PARTS
    from taichi_city.planners import plan_route
    from taichi_city.reference import ReferenceEnv
    from taichi_city.routes import poses_to_actions

    cfg = EnvConfig()
    sync = torch.cuda.synchronize if args.device == "cuda" else (lambda: None)
    route, order = None, None
    if "route" in args.workloads:
        plan = plan_route(city, "2opt")
        route, order = poses_to_actions(city, plan.poses), plan.order
        print(f"route: the planner's {plan.steps:,} steps (coverage {plan.coverage:.0%}), with its building order")
    orders = {"random": None, "route": order}
    ref = ReferenceEnv(city, args.reference_envs, cfg)
    ref_actions = np.random.default_rng(0).integers(0, 8, (64, args.reference_envs))
    steps = iter(range(1 << 62))
    ref_step = lambda: ref.step(ref_actions[next(steps) % 64])  # noqa: E731
    ref_sps = timed(ref_step, steps_for(ref_step, args.seconds, lambda: None)[0], lambda: None) * args.reference_envs
    print(f"city {city.name}: {len(city.buildings)} buildings, {city.cells.n:,} cells, field {city.size}, "
          f"{cfg.n_rays} rays of {cfg.ray_range:g} m, device {args.device}, torch threads {torch.get_num_threads()}")
    print(f"numpy reference ({args.reference_envs} envs, random actions): {ref_sps:,.0f} env-steps/s")

    def sps(env, work: Workload, n_steps: int) -> float:
        return timed(lambda: env.step(work.next()), n_steps, sync) * env.num_envs

    def window(env, work: Workload, others: list) -> int:
        """Steps per window, measured on `env`; each of `others` (env, workload) flies as many steps, so
        every variant is timed over the same steps (drones flying a route at the same points of it)."""
        n_steps, done = steps_for(lambda: env.step(work.next()), args.seconds, sync)
        for other, w in others:
            for _ in range(done):
                other.step(w.next())
        return n_steps

    print(f"\n{'workload':>8} | {'envs':>6} | {'legacy steps/s':>14} | {'current steps/s':>15} | {'ratio':>5} | "
          f"{'x reference':>11} | {'memory/env':>10}")
    print("-" * 93)
    for kind in args.workloads:
        for n in args.envs:
            old, new = (make_env(city, n, cfg, args.device, orders[kind], legacy=legacy) for legacy in (True, False))
            w_old, w_new = Workload(kind, old, route, args.warmup_steps), Workload(kind, new, route, args.warmup_steps)
            best_old = best_new = 0.0
            n_steps = window(new, w_new, [(old, w_old)])
            for _ in range(args.repeats):
                best_old = max(best_old, sps(old, w_old, n_steps))
                best_new = max(best_new, sps(new, w_new, n_steps))
            print(f"{kind:>8} | {n:>6} | {best_old:>14,.0f} | {best_new:>15,.0f} | {best_new / best_old:>4.2f}x | "
                  f"{best_new / ref_sps:>10,.0f}x | {memory_per_env_bytes(new) / 1024:>7.1f} KB")

    if args.pool:
        pooled_rows(args, city, cfg, sync, sps, window)

    if args.camera:
        camera_rows(args, city, cfg, route, order, sync, sps, window)

    if args.headings:
        heading_rows(args, city, cfg, route, order, sps, window)

    if args.profile_envs:
        n = args.profile_envs
        print(f"\nprofile at {n} envs (ms per step; a part's cost = the step's time minus the time with that "
              f"part replaced by a stand-in that does nothing; best of {args.repeats} windows):")
        for kind in args.workloads:
            envs = {part: make_env(city, n, cfg, args.device, orders[kind], off={part} if part else ())
                    for part in (None, *PROFILE_PARTS)}
            works = {part: Workload(kind, env, route, args.warmup_steps) for part, env in envs.items()}
            ms = {part: 0.0 for part in envs}
            n_steps = window(envs[None], works[None], [(envs[p], works[p]) for p in PROFILE_PARTS])
            for _ in range(args.repeats):
                for part, env in envs.items():
                    ms[part] = max(ms[part], sps(env, works[part], n_steps) / n)
            ms = {part: 1e3 / best for part, best in ms.items()}
            full = ms[None]
            saved = {part: full - ms[part] for part in PROFILE_PARTS}
            cells = [f"{part} {saved[part]:.3f} ({saved[part] / full:.0%})" for part in PROFILE_PARTS]
            rest = full - sum(saved.values())
            print(f"  {kind:>6}: step {full:.3f} ms = " + ", ".join(cells) + f", rest {rest:.3f} ({rest / full:.0%})")
    return 0


def camera_rows(args: Args, city: City, cfg: EnvConfig, route, order, sync, sps, window) -> None:
    """The camera model beside the paper rule at each of `args.camera_envs`, interleaved in the same windows;
    the `route` workload flies each rule's own classical route."""
    from dataclasses import replace

    from taichi_city.planners.camera_sweep import plan_camera_sweep
    from taichi_city.routes import poses_to_actions

    cam_cfg = replace(cfg, inspection="camera")
    cam_route = cam_order = None
    if "route" in args.workloads:
        plan = plan_camera_sweep(city, cam_cfg)
        cam_route, cam_order = poses_to_actions(city, plan.poses), plan.order
        print(f"\ncamera route: the camera sweep's {plan.steps:,} steps ({plan.photos:,} photos), with its order")
    c = cam_cfg.camera
    print(f"camera: {c.hfov_deg:g} x {c.vfov:.1f} deg, {c.width_px} x {c.height_px} px, {c.min_range_m:g}-"
          f"{c.max_range_m:g} m (reach {c.reach_m:.2f} m at {c.required_gsd_mm} mm/px), incidence <= "
          f"{c.max_incidence_deg:g} deg; the paper rule and the camera interleaved, best of {args.repeats}:")
    print(f"{'workload':>8} | {'envs':>6} | {'paper steps/s':>13} | {'camera steps/s':>14} | {'ratio':>5} | "
          f"{'camera memory/env':>17}")
    for kind in args.workloads:
        for n in args.camera_envs or args.envs:
            paper = make_env(city, n, cfg, args.device, order if kind == "route" else None)
            cam = make_env(city, n, cam_cfg, args.device, cam_order if kind == "route" else None)
            w_paper = Workload(kind, paper, route, args.warmup_steps)
            w_cam = Workload(kind, cam, cam_route, args.warmup_steps)
            n_steps = window(paper, w_paper, [(cam, w_cam)])
            best_paper = best_cam = 0.0
            for _ in range(args.repeats):
                best_paper = max(best_paper, sps(paper, w_paper, n_steps))
                best_cam = max(best_cam, sps(cam, w_cam, n_steps))
            print(f"{kind:>8} | {n:>6} | {best_paper:>13,.0f} | {best_cam:>14,.0f} | {best_cam / best_paper:>4.2f}x | "
                  f"{memory_per_env_bytes(cam) / 1024:>14.1f} KB")


def heading_rows(args: Args, city: City, cfg: EnvConfig, route, order, sps, window) -> None:
    """8 headings beside 4 (the paper rule) at each of `args.headings_envs`, interleaved in the same windows;
    the `route` workload flies each world's own classical sweep."""
    from dataclasses import replace

    from taichi_city.planners import PlanInput, plan_route
    from taichi_city.routes import poses_to_actions

    h8 = replace(cfg, headings=8)
    route8 = order8 = None
    if "route" in args.workloads:
        plan = plan_route(city, "2opt", inp=PlanInput.build(city, h8))
        route8, order8 = poses_to_actions(city, plan.poses, headings=8), plan.order
        print(f"\n8-heading route: the 8-heading sweep's {plan.steps:,} steps ({plan.path_length_m:,.0f} m)")
    print(f"\n8 headings beside 4, interleaved, best of {args.repeats}:")
    print(f"{'workload':>8} | {'envs':>6} | {'4 headings steps/s':>18} | {'8 headings steps/s':>18} | {'ratio':>5}")
    for kind in args.workloads:
        for n in args.headings_envs:
            four = make_env(city, n, cfg, args.device, order if kind == "route" else None)
            eight = make_env(city, n, h8, args.device, order8 if kind == "route" else None)
            w4, w8 = Workload(kind, four, route, args.warmup_steps), Workload(kind, eight, route8, args.warmup_steps)
            n_steps = window(four, w4, [(eight, w8)])
            best4 = best8 = 0.0
            for _ in range(args.repeats):
                best4 = max(best4, sps(four, w4, n_steps))
                best8 = max(best8, sps(eight, w8, n_steps))
            print(f"{kind:>8} | {n:>6} | {best4:>18,.0f} | {best8:>18,.0f} | {best8 / best4:>4.2f}x")


def pooled_rows(args: Args, city: City, cfg: EnvConfig, sync, sps, window) -> None:
    """The pooled env (`args.pool` distinct cities in one env) beside the single city, interleaved in the
    same windows, and the time of a city swap (no compilation)."""
    from taichi_city.citydist import CityDistribution
    from taichi_city.pool import CityArrays, PoolCapacity

    n = args.pool_envs
    dist = CityDistribution(1.0, recipes=args.pool_recipes)
    t0 = time.perf_counter()
    arrays = [CityArrays.from_city(dist.draw(s)) for s in range(args.pool + 1)]  # one more, to swap in
    drawn_s = time.perf_counter() - t0
    from taichi_city.env import InspectionEnv

    pooled = InspectionEnv(arrays[:-1], n, cfg, device=args.device, capacity=PoolCapacity.fitting(arrays, slots=args.pool))
    single = make_env(city, n, cfg, args.device, None)
    w_pool, w_single = Workload("random", pooled, None, 0), Workload("random", single, None, 0)
    best_pool = best_single = 0.0
    n_steps = window(single, w_single, [(pooled, w_pool)])
    for _ in range(args.repeats):
        best_single = max(best_single, sps(single, w_single, n_steps))
        best_pool = max(best_pool, sps(pooled, w_pool, n_steps))
    cells = [a.n_cells for a in arrays[:-1]]
    buildings = [a.n_buildings for a in arrays[:-1]]
    print(f"\npooled: {args.pool} distinct cities (citydist {'/'.join(args.pool_recipes)}, difficulty 1: "
          f"{min(buildings)}-{max(buildings)} buildings, {min(cells):,}-{max(cells):,} cells; drawn and packed in "
          f"{drawn_s / len(arrays) * 1e3:.0f} ms each), random actions, {n:,} envs, interleaved with the single city "
          f"(best of {args.repeats}):")
    print(f"{'env':>14} | {'steps/s':>12} | {'memory/env':>10}")
    print(f"{'single city':>14} | {best_single:>12,.0f} | {memory_per_env_bytes(single) / 1024:>7.1f} KB")
    print(f"{'pool of ' + str(args.pool):>14} | {best_pool:>12,.0f} | {memory_per_env_bytes(pooled) / 1024:>7.1f} KB")
    t0 = time.perf_counter()
    pooled.set_city(0, arrays[-1])
    sync()
    print(f"a city swap (set_city: one slot's arrays copied, its {len(pooled.envs_of(0))} drones restarted): "
          f"{(time.perf_counter() - t0) * 1e3:.1f} ms, no compilation")


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Args, description=__doc__)))
