"""Speed of the standard interfaces against the env they wrap, measured in one run (random actions)."""

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch
import tyro

from taichi_city.gym import InspectionVectorEnv
from taichi_city.sb3 import InspectionVecEnv


@dataclass
class Args:
    city: str = "cities/paper60.json"
    """city file"""
    num_envs: list[int] = field(default_factory=lambda: [256, 4096])
    """drone counts to measure"""
    steps: int = 300
    """timed vector steps per row"""
    device: Literal["cpu", "cuda"] = "cpu"
    """where Taichi and the env's tensors run"""


def timed(step, actions) -> float:
    """Seconds per call of `step` over `actions`, after two untimed calls (the first compiles)."""
    step(actions[0])
    step(actions[1])
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    start = time.perf_counter()
    for a in actions:
        step(a)
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    return (time.perf_counter() - start) / len(actions)


def main(args: Args) -> None:
    print(f"| drones | interface | env-steps/s | x InspectionEnv.step |\n|---|---|---|---|")
    for n in args.num_envs:
        actions = np.random.default_rng(0).integers(0, 8, (args.steps, n))
        numpy_envs = InspectionVectorEnv(n, args.city, device=args.device)
        torch_envs = InspectionVectorEnv(n, args.city, device=args.device, array_type="torch")
        sb3 = InspectionVecEnv(n, args.city, device=args.device)
        raw = torch_envs.env
        device_actions = [torch.from_numpy(a).to(raw.device, torch.int32) for a in actions]
        rows = [
            ("InspectionEnv.step (int32 tensors on the device)", timed(raw.step, device_actions)),
            ('Gymnasium, array_type="numpy"', timed(numpy_envs.step, actions)),
            ('Gymnasium, array_type="torch"', timed(torch_envs.step, device_actions)),
            ("SB3 VecEnv", timed(sb3.step, actions)),
        ]
        for name, seconds in rows:
            print(f"| {n:,} | {name} | {n / seconds:,.0f} | {rows[0][1] / seconds:.2f} |")


if __name__ == "__main__":
    main(tyro.cli(Args))
