"""Random actions through the Gymnasium vector API: the loop any Gymnasium-based code runs."""

import time
from dataclasses import dataclass
from typing import Literal

import gymnasium as gym
import numpy as np
import tyro

import taichi_city.gym  # noqa: F401  (registers taichi_city/Inspection-v0)


@dataclass
class Args:
    city: str = "cities/paper60.json"
    """city file"""
    num_envs: int = 256
    """parallel drones"""
    steps: int = 1000
    """vector steps to run"""
    device: Literal["cpu", "cuda"] = "cpu"
    """where Taichi and the env's tensors run"""
    array_type: Literal["numpy", "torch"] = "numpy"
    """numpy: fresh arrays every step (one copy); torch: the env's own tensors (no copy)"""
    seed: int = 0
    """seed of the action sampling"""


def main(args: Args) -> None:
    envs = gym.make_vec("taichi_city/Inspection-v0", num_envs=args.num_envs, city=args.city, device=args.device,
                        array_type=args.array_type)
    envs.action_space.seed(args.seed)
    envs.reset(seed=args.seed)
    envs.step(envs.action_space.sample())  # compiles the step kernel, outside the timing
    obs, info = envs.reset(seed=args.seed)
    returns, coverage = [], []
    start = time.perf_counter()
    for _ in range(args.steps):
        obs, rewards, terminations, truncations, infos = envs.step(envs.action_space.sample())
        if "final_info" in infos:  # same-step autoreset: the finished episodes' statistics
            done = infos["_final_info"]
            returns.extend(infos["final_info"]["return"][done].tolist())
            coverage.extend(infos["final_info"]["coverage"][done].tolist())
    sps = args.steps * args.num_envs / (time.perf_counter() - start)
    envs.close()
    print(f"{len(returns)} episodes finished, mean return {np.mean(returns or [0]):.6f}, "
          f"mean coverage {np.mean(coverage or [0]):.2%}; {sps:,.0f} env-steps/s with {args.array_type} arrays")


if __name__ == "__main__":
    main(tyro.cli(Args))
