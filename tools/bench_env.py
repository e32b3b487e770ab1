"""Env-steps per second of the Taichi env on a city with random actions, beside the numpy reference.

    python tools/bench_env.py [--city cities/paper60.json] [--envs 1 256 4096 16384] [--seconds 3]

Prints one row per env count: steps/s, the speed-up over the numpy reference (measured in the same
run), and the env's memory per drone. Random actions from the start pose: drones leave the field
often, so resets are part of the figure.
"""

import argparse
import sys
import time

import numpy as np
import torch

from taichi_city.city import CityError, load_city
from taichi_city.config import EnvConfig
from taichi_city.runtime import init_taichi


def memory_per_env_bytes(env) -> int:
    """Bytes of per-env state: Taichi fields with the env axis first, plus the step's torch tensors."""
    fields = [env.pos, env.yaw, env.inspected, env.epoch, env.remaining, env.b_remaining, env.current,
              env.order_pos, env.target, env.last_cell, env.steps, env.path, env.collisions, env.ep_return,
              env.term_sum]
    total = 0
    for f in fields:
        per_elem = f.dtype.to_string()  # e.g. "i32", "u8", "f32"
        bits = int("".join(c for c in per_elem if c.isdigit()))
        n = int(np.prod(f.shape)) * (f.n if hasattr(f, "n") else 1)
        total += n * bits // 8
    tensors = [getattr(env.outputs, k) for k in env.outputs.__dataclass_fields__]
    total += sum(t.element_size() * t.numel() for t in tensors)
    return total // env.num_envs


def time_steps(step, seconds: float) -> tuple[int, float]:
    step(0)  # compile / warm up
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        step(n)
        n += 1
    return n, time.perf_counter() - t0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--city", default="cities/paper60.json", help="city file")
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 256, 4096, 16384], help="env counts")
    parser.add_argument("--seconds", type=float, default=3.0, help="timing window per row")
    parser.add_argument("--reference-envs", type=int, default=16, help="env count of the numpy reference run")
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    args = parser.parse_args()
    try:
        city = load_city(args.city)
    except CityError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    init_taichi(args.device)
    from taichi_city.env import InspectionEnv
    from taichi_city.reference import ReferenceEnv

    cfg = EnvConfig()
    rng = np.random.default_rng(0)
    ref = ReferenceEnv(city, args.reference_envs, cfg)
    ref_actions = rng.integers(0, 8, (64, args.reference_envs))
    n, dt = time_steps(lambda i: ref.step(ref_actions[i % 64]), args.seconds)
    ref_sps = n * args.reference_envs / dt
    print(f"city {city.name}: {len(city.buildings)} buildings, field {city.size}, {cfg.n_rays} rays of "
          f"{cfg.ray_range:g} m, device {args.device}, torch threads {torch.get_num_threads()}")
    print(f"numpy reference ({args.reference_envs} envs): {ref_sps:,.0f} env-steps/s")
    print(f"{'envs':>7} | {'env-steps/s':>13} | {'x reference':>11} | {'memory/env':>10}")
    print(f"{'-' * 7}-+-{'-' * 13}-+-{'-' * 11}-+-{'-' * 10}")
    for num_envs in args.envs:
        env = InspectionEnv(city, num_envs, cfg, device=args.device)
        actions = [torch.randint(0, 8, (num_envs,), dtype=torch.int32, device=args.device) for _ in range(64)]
        sync = torch.cuda.synchronize if args.device == "cuda" else (lambda: None)

        def step(i):
            env.step(actions[i % 64])
            if i % 64 == 63:
                sync()

        n, dt = time_steps(step, args.seconds)
        sync()
        sps = n * num_envs / dt
        mem = memory_per_env_bytes(env)
        print(f"{num_envs:>7} | {sps:>13,.0f} | {sps / ref_sps:>10,.0f}x | {mem / 1024:>7.1f} KB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
