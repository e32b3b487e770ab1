"""End-to-end PPO throughput at 4,096 envs, with the env / inference / update split.

    python tools/bench_ppo.py                       # CPU, the paper's network, one-building city
    python tools/bench_ppo.py --device cuda --num-envs 65536

Prints one table; the baselines are measured in the same run, because this shared host's speed drifts by
up to 2x between runs: the env alone with random actions, the rollout (env + policy inference, no
learning), the update's network work alone (forward, backward and Adam on one fixed minibatch, no env:
the ceiling of end-to-end PPO), then full PPO iterations from `agents/ppo_taichi.py` (its own loop, first
iteration dropped as warm-up) with the chosen torch threads and, for comparison, with one.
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
    threads: int = 0
    """torch CPU threads (0: torch's default, the training default)"""
    compare_one_thread: bool = True
    """also run PPO end to end with one torch thread (CPU only)"""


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

    # the update's network work alone: the same minibatch over and over, no gathers, no env
    ceiling = network_ceiling(args, obs.shape[1])
    rows.append(("update networks alone", ceiling, "ceiling of PPO end to end"))

    # full PPO from the training file
    threads = torch.get_num_threads()
    runs_for = [threads] + ([1] if b.compare_one_thread and b.device == "cpu" and threads != 1 else [])
    for n_threads in runs_for:
        torch.set_num_threads(n_threads)
        with tempfile.TemporaryDirectory() as runs:
            result = ppo.train(dataclasses.replace(args, runs_dir=runs))
        (s0, w0, p0), (s1, w1, p1) = result["history"][0], result["history"][-1]
        wall = w1 - w0
        split = {k: p1[k] - p0[k] for k in p1}
        shares = ", ".join(f"{k} {v / wall:.0%} ({(s1 - s0) / v:,.0f} SPS)" for k, v in split.items())
        sps = (s1 - s0) / wall
        rows.append((f"PPO end to end, {n_threads} thr", sps, f"{sps / ceiling:.0%} of the ceiling; {shares}"))

    print(f"\n{b.num_envs} envs x {b.num_steps} steps on {b.device}, network {args.layers}x{args.hidden}, "
          f"{args.update_epochs} epochs x {args.num_minibatches} minibatches, torch threads {threads}")
    print(f"{'what':<28}{'SPS':>12}  notes")
    for name, sps, note in rows:
        print(f"{name:<28}{sps:>12,.0f}  {note}")


def network_ceiling(args: ppo.Args, obs_dim: int, repeats: int = 12) -> float:
    """Env steps per second if PPO did nothing but the update's matrix work: `update_epochs` forward +
    backward + Adam steps of one minibatch per `minibatch_size` env steps."""
    agent = ppo.Agent(obs_dim, len(ppo.ACTIONS), args.hidden, args.layers).to(args.device)
    optimizer = ppo.make_optimizer(agent, args)
    obs = torch.randn(args.minibatch_size, obs_dim, device=args.device)
    act = torch.randint(0, len(ppo.ACTIONS), (args.minibatch_size,), device=args.device)
    target = torch.randn(args.minibatch_size, device=args.device)

    def step() -> None:
        logp, entropy, value = agent.evaluate(obs, act)
        loss = -logp.mean() - args.ent_coef * entropy.mean() + args.vf_coef * ((value - target) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    for _ in range(2):
        step()
    sync(args.device)
    t0 = time.perf_counter()
    for _ in range(repeats):
        step()
    sync(args.device)
    return args.minibatch_size / (args.update_epochs * (time.perf_counter() - t0) / repeats)


if __name__ == "__main__":
    main()
