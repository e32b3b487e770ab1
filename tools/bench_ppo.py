"""End-to-end PPO throughput at 4,096 envs, with the env / inference / update split.

    python tools/bench_ppo.py                       # CPU, the paper's network, one-building city
    python tools/bench_ppo.py --device cuda --num-envs 65536

Prints one table; the baselines are measured in the same run: the env alone with random actions (the
ceiling), the rollout (env + policy inference, no learning), then full PPO iterations from
`agents/ppo_taichi.py` (its own loop, first iteration dropped as warm-up).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("ppo_taichi", ROOT / "agents" / "ppo_taichi.py")
ppo = importlib.util.module_from_spec(_spec)
sys.modules["ppo_taichi"] = ppo
_spec.loader.exec_module(ppo)


@dataclass
class BenchArgs:
    city: str = "cities/curriculum/01_1_building.json"
    """city to step"""
    device: str = "cpu"
    """cpu or cuda"""
    num_envs: int = 4096
    """parallel drones"""
    num_steps: int = 32
    """rollout length"""
    iterations: int = 4
    """timed PPO iterations (after one warm-up)"""
    threads: int = 1
    """torch CPU threads (0: torch's default; 1 is the training default)"""


def sync(device: str) -> None:
    if device == "cuda":
        import taichi as ti

        ti.sync()
        torch.cuda.synchronize()


def main() -> None:
    b = tyro.cli(BenchArgs)
    args = ppo.Args(city=str(ppo.resolve(b.city)), device=b.device, num_envs=b.num_envs, num_steps=b.num_steps,
                    threads=b.threads, progress=False, checkpoint_every=10**9,
                    total_timesteps=(b.iterations + 1) * b.num_envs * b.num_steps)
    args = ppo.setup(args)
    env = ppo.make_env(args.city, b.num_envs, ppo.env_config(args), b.device, None)
    agent = ppo.Agent(env.obs_dim, len(ppo.ACTIONS), args.hidden, args.layers).to(b.device)
    n_steps = b.num_envs * b.num_steps
    rows = []

    # env alone, random actions drawn beforehand
    actions = torch.randint(0, len(ppo.ACTIONS), (b.num_steps, b.num_envs), dtype=torch.int32, device=b.device)
    env.step(actions[0])
    sync(b.device)
    t0 = time.perf_counter()
    for t in range(b.num_steps):
        env.step(actions[t])
    sync(b.device)
    rows.append(("env only (random actions)", n_steps / (time.perf_counter() - t0), ""))

    # rollout: env + policy inference
    obs = env.outputs.obs
    with torch.no_grad():
        agent.act(obs)
        sync(b.device)
        t0 = time.perf_counter()
        for t in range(b.num_steps):
            a, _, _ = agent.act(obs)
            actions[t].copy_(a)
            env.step(actions[t])
        sync(b.device)
    rows.append(("rollout (env + inference)", n_steps / (time.perf_counter() - t0), ""))

    # full PPO from the training file
    with tempfile.TemporaryDirectory() as runs:
        args = dataclasses.replace(args, runs_dir=runs)
        result = ppo.train(args)
    (s0, w0, p0), (s1, w1, p1) = result["history"][0], result["history"][-1]
    wall = w1 - w0
    split = {k: p1[k] - p0[k] for k in p1}
    shares = ", ".join(f"{k} {v / wall:.0%} ({(s1 - s0) / v:,.0f} SPS)" for k, v in split.items())
    rows.append(("PPO end to end", (s1 - s0) / wall, shares))

    print(f"\n{b.num_envs} envs x {b.num_steps} steps on {b.device}, network {args.layers}x{args.hidden}, "
          f"{args.update_epochs} epochs x {args.num_minibatches} minibatches, torch threads "
          f"{torch.get_num_threads()}")
    print(f"{'what':<28}{'SPS':>12}  split of the wall time")
    for name, sps, note in rows:
        print(f"{name:<28}{sps:>12,.0f}  {note}")


if __name__ == "__main__":
    main()
