"""End-to-end PPO throughput, with the env / inference / update split, in one process or several.

    python tools/bench_ppo.py                       # CPU, the paper's network, one-building city
    python tools/bench_ppo.py --processes 1 2       # also data-parallel PPO over 2 processes (torchrun)
    python tools/bench_ppo.py --background-load 1   # also with one busy process of its own on the machine
    python tools/bench_ppo.py --device cuda --num-envs 65536

Prints one table; the baselines are measured in the same run, because a shared host's speed drifts
between runs: the env alone with random actions, the rollout (env + policy inference, no learning), the
update's network work alone (forward, backward and Adam on one fixed minibatch, no env: the ceiling of
end-to-end PPO), then full PPO runs of `agents/ppo_taichi.py` as a user starts it (a subprocess, or
torchrun for several processes), timed from its TensorBoard log with the first iteration dropped as
warm-up: before (float32, for-loop Adam, every core), with today's defaults (bf16 autocast where the
hardware has it, fused Adam, one torch thread per core other processes leave free), with the defaults'
thread count pinned at one and at every core, with OpenMP threads that spin longer before they sleep, and
at each `--processes` count (same global batch). With `--background-load K` the PPO rows are measured
again while K busy processes of the bench's own hold cores. The update's variants are rows of their own
(network work alone). Last, the issue's two thread checks: the defaults against the pinned counts of the
same load.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
import tyro

from taichi_city.city import CityError, load_city
from taichi_city.config import ACTIONS, EnvConfig
from taichi_city.env import InspectionEnv
from taichi_city.rl.agent import Agent, UpdateConfig, autocast, make_optimizer

SCRIPT = Path(__file__).resolve().parents[1] / "agents" / "ppo_taichi.py"
ISSUE_SETTINGS = ["--obs-preset", "body", "--num-minibatches", "16"]
"""The training settings when issue 15 set its targets (the body observation, 16 minibatches of 8,192 at 4,096
x 32): the update ceiling rows use them, and so do the "before" row and the row the 1.3 x target is read from.
Today's defaults (the nav observation with masking, 64 minibatches of 2,048) are the other PPO rows."""
TRAIN_MINIBATCHES = 64
"""`agents/ppo_taichi.py`'s default --num-minibatches (the batch of every process count must divide into it)."""
LONG_SPIN = "200000"
"""GOMP_SPINCOUNT of the spin row (the defaults' is `taichi_city.threads.SPINCOUNT`): waking a sleeping
thread costs microseconds at every parallel op, which spinning saves where no other process needs the core."""


@dataclass
class BenchArgs:
    city: str = "cities/curriculum/01_1_building.json"
    """city to step"""
    device: Literal["cpu", "cuda"] = "cpu"
    """where Taichi and the networks run"""
    num_envs: int = 4096
    """parallel drones (in all: several processes share them)"""
    num_steps: int = 32
    """rollout length"""
    iterations: int = 8
    """timed PPO iterations (after one warm-up)"""
    repeats: int = 1
    """runs of each PPO row per load, interleaved (row 1, row 2, ..., row 1 again): the table gives the median,
    so a burst of another process's work or a slow start weighs on one run, not on one row"""
    threads: int = 0
    """torch CPU threads of the in-process rows (0: torch's default, one per core)"""
    background_load: int = 0
    """also measure the PPO rows while this many busy processes (one core each) run beside them"""
    variants: bool = True
    """rows for the update's variants: Adam kernels, bf16 autocast, larger minibatches, torch.compile"""
    compare_one_thread: bool = True
    """also run PPO end to end with one torch thread (CPU only)"""
    thread_rows_only: bool = False
    """of the PPO runs, only those the thread checks compare (the defaults and the pinned counts), for a
    quicker --repeats measurement of the two checks"""
    spin_row: bool = True
    """also run the defaults with OpenMP threads that spin longer before they sleep (GOMP_SPINCOUNT; CPU only)"""
    processes: tuple[int, ...] = ()
    """also run PPO end to end over each of these process counts with torchrun (same global batch)"""
    hidden: int = 256
    """hidden units per layer (the training default)"""
    layers: int = 2
    """hidden layers"""


def sync(device: str) -> None:
    if device == "cuda":
        import taichi as ti

        ti.sync()
        torch.cuda.synchronize()


def check(b: BenchArgs) -> None:
    for name in ("num_envs", "num_steps", "iterations", "repeats", "hidden"):
        if getattr(b, name) < 1:
            sys.exit(f"--{name.replace('_', '-')} {getattr(b, name)}: must be at least 1")
    if b.threads < 0:
        sys.exit(f"--threads {b.threads}: must be 0 (torch's default) or more")
    for p in b.processes:
        if p < 1 or b.num_envs % p or (b.num_envs * b.num_steps) % (TRAIN_MINIBATCHES * p):
            sys.exit(f"--processes {p}: must divide --num-envs {b.num_envs} and the batch's "
                     f"{TRAIN_MINIBATCHES} minibatches")


def main() -> None:
    from taichi_city.runtime import init_taichi

    b = tyro.cli(BenchArgs)
    check(b)
    try:
        city = load_city(b.city)
    except CityError as e:
        sys.exit(str(e))
    if b.threads:
        torch.set_num_threads(b.threads)
    init_taichi(b.device)
    env = InspectionEnv(city, b.num_envs, cfg=EnvConfig(obs_preset="body"), device=b.device)  # ISSUE_SETTINGS' obs
    agent = Agent(env.obs_dim, len(ACTIONS), b.hidden, b.layers).to(b.device)
    n_steps = b.num_envs * b.num_steps
    rows = []

    # env alone, random actions drawn beforehand
    actions = torch.randint(0, len(ACTIONS), (b.num_steps, b.num_envs), dtype=torch.int32, device=b.device)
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
    ceiling = network_ceiling(b, env.obs_dim)
    rows.append(("update: fp32, for-loop Adam", ceiling, "the update before: the ceiling of PPO end to end"))

    threads = torch.get_num_threads()
    if b.variants:
        for label, kw in VARIANTS:
            try:
                sps = network_ceiling(b, env.obs_dim, **kw)
                rows.append((label, sps, f"{sps / ceiling:.2f} x the float32 ceiling"))
            except Exception as e:  # noqa: BLE001 - a variant this torch or CPU cannot run is a row, not a crash
                rows.append((label, float("nan"), f"not run: {type(e).__name__}: {str(e).splitlines()[0][:80]}"))

    # full PPO, as a user runs it: before (float32, for-loop Adam, every core), today's defaults, pinned counts
    before = [*ISSUE_SETTINGS, "--precision", "fp32", "--adam", "for-loop", "--threads", str(threads)]
    runs = [(1, before, f"PPO before ({threads} thr, fp32)", {}),
            (1, ISSUE_SETTINGS, "PPO defaults, issue's settings", {})] if not b.thread_rows_only else []
    runs.append((1, [], "PPO defaults", {}))
    pinned = ([1] if b.compare_one_thread else []) + ([threads] if threads > 1 else []) if b.device == "cpu" else []
    runs += [(1, ["--threads", str(n)], f"PPO defaults, {n} thr", {}) for n in pinned]
    if b.spin_row and b.device == "cpu" and not b.thread_rows_only:
        runs.append((1, [], f"PPO defaults, spin {LONG_SPIN}", {"GOMP_SPINCOUNT": LONG_SPIN}))
    runs += [(p, [], f"PPO defaults, {p} processes", {}) for p in b.processes if p > 1 and not b.thread_rows_only]
    loads = [0] + ([b.background_load] if b.background_load > 0 else [])
    checks = []
    for load in loads:
        with busy_processes(load):
            by_threads = {}
            measured = [[ppo_sps(b, procs, flags, env_vars) for procs, flags, _, env_vars in runs]
                        for _ in range(b.repeats)]  # interleaved: every row once, then again
            for r, (procs, flags, label, env_vars) in enumerate(runs):
                sps, split = median_run([rep[r] for rep in measured])
                shares = ", ".join(f"{k} {v:.0%}" for k, v in split.items() if k != "threads")
                spread = (f"; {b.repeats} runs {min(m[r][0] for m in measured):,.0f}-{max(m[r][0] for m in measured):,.0f}"
                          if b.repeats > 1 else "")
                note = f"{sps / ceiling:.2f} x the fp32 ceiling; threads {split['threads']:.1f}; rank 0: {shares}{spread}"
                rows.append((label + (f", load {load}" if load else ""), sps, note))
                if flags is ISSUE_SETTINGS and load == 0:
                    checks.append(f"quiet, end to end at the issue's settings: {sps:,.0f} SPS = {sps / ceiling:.2f} x this "
                                  f"run's float32 update ceiling ({ceiling:,.0f}); the target is 1.3 x the ceiling when "
                                  f"the issue was filed (1.3 x 48,693 = 63,300)")
                if procs == 1 and not env_vars and (not flags or flags[0] == "--threads"):
                    by_threads[int(flags[1]) if flags else 0] = sps
        if len(by_threads) > 1:  # the defaults (0) against the pinned counts under the same load
            best = max((n for n in by_threads if n), key=by_threads.get)
            one = f"{by_threads[0] / by_threads[1]:.2f} x one thread, " if 1 in by_threads else ""
            checks.append(f"load {load}: the defaults give {one}{by_threads[0] / by_threads[best]:.2f} x the best "
                          f"pinned count ({best} thr)")

    cfg = UpdateConfig()
    print(f"\n{b.num_envs} envs x {b.num_steps} steps on {b.device}, network {b.layers}x{b.hidden}, "
          f"{cfg.update_epochs} epochs, torch threads {threads}; the update rows, 'PPO before' and 'issue's settings': "
          f"body observation, {cfg.num_minibatches} minibatches; the other PPO rows: the defaults (nav + mask, "
          f"{TRAIN_MINIBATCHES} minibatches)")
    print(f"{'what':<32}{'SPS':>12}  notes")
    for name, sps, note in rows:
        print(f"{name:<32}{sps:>12,.0f}  {note}")
    for line in checks:
        print(line)


VARIANTS = (
    ("update: fp32, foreach Adam", dict(adam="foreach")),
    ("update: fp32, fused Adam", dict(adam="fused")),
    ("update: bf16, for-loop Adam", dict(bf16=True)),
    ("update: bf16, fused Adam (kept)", dict(bf16=True, adam="fused")),
    ("update: bf16 fused, minibatch x2", dict(bf16=True, adam="fused", minibatch_factor=2)),
    ("update: torch.compile fp32", dict(compiled=True)),
    ("update: torch.compile bf16 fused", dict(compiled=True, bf16=True, adam="fused")),
)
"""Rows of the update's network work: (label, keyword arguments of `network_ceiling`)."""


def median_run(runs: list[tuple[float, dict[str, float]]]) -> tuple[float, dict[str, float]]:
    """The run with the median SPS of one row's repeats (the lower middle one for an even count)."""
    return sorted(runs, key=lambda r: r[0])[(len(runs) - 1) // 2]


@contextlib.contextmanager
def busy_processes(k: int):
    """`k` processes that keep one core busy each (another user's work), stopped on exit."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(k)]
    try:
        yield
    finally:
        for p in procs:
            p.kill()
            p.wait()


def ppo_sps(b: BenchArgs, processes: int, flags: list[str], env_vars: dict[str, str] | None = None
            ) -> tuple[float, dict[str, float]]:
    """Env steps per second of `agents/ppo_taichi.py` between its first and last iteration (from the
    wall times of its TensorBoard scalars), and rank 0's split of that time; `env_vars` are set for it."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    launcher = [sys.executable] if processes == 1 else [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(processes)]
    with tempfile.TemporaryDirectory() as runs:
        cmd = [*launcher, str(SCRIPT), "--city", b.city, "--device", b.device, "--num-envs", str(b.num_envs),
               "--num-steps", str(b.num_steps), "--total-timesteps", str((b.iterations + 1) * b.num_envs * b.num_steps),
               "--hidden", str(b.hidden), "--layers", str(b.layers), "--runs-dir", runs,
               "--checkpoint-every", str(10**6), "--no-progress", *flags]
        res = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, **(env_vars or {})})
        if res.returncode != 0:  # the trainer's own one-line message, not torchrun's summary around it
            lines = [ln for ln in res.stderr.splitlines() if ln.strip() and not ln.startswith(("[Taichi]", "W", "="))]
            sys.exit(f"bench_ppo: the PPO run ({processes} processes) failed: {(lines or ['no message'])[-1]}\n"
                     f"  command: {' '.join(cmd)}")
        (run_dir,) = Path(runs).iterdir()
        ea = EventAccumulator(str(run_dir), size_guidance={"scalars": 0}).Reload()
        sps_events = ea.Scalars("charts/SPS")
        (s0, w0), (s1, w1) = (sps_events[0].step, sps_events[0].wall_time), (sps_events[-1].step, sps_events[-1].wall_time)
        split = {}
        for part in ("env", "inference", "update"):
            ev = ea.Scalars(f"perf/{part}_s")
            split[part] = (ev[-1].value - ev[0].value) / (w1 - w0)
        threads = [e.value for e in ea.Scalars("perf/torch_threads")][1:]  # the timed iterations
        split["threads"] = sum(threads) / max(len(threads), 1)
    return (s1 - s0) / (w1 - w0), split


def network_ceiling(b: BenchArgs, obs_dim: int, repeats: int = 12, adam: str = "for-loop", bf16: bool = False,
                    minibatch_factor: int = 1, compiled: bool = False) -> float:
    """Env steps per second if PPO did nothing but the update's matrix work: `update_epochs` forward +
    backward + Adam steps of one minibatch per `minibatch_size` env steps. The defaults are the update
    before the bf16 and Adam changes (the ceiling the other rows are compared with)."""
    cfg = UpdateConfig()
    size = b.num_envs * b.num_steps // cfg.num_minibatches * minibatch_factor
    agent = Agent(obs_dim, len(ACTIONS), b.hidden, b.layers).to(b.device)
    optimizer = make_optimizer(agent, 3e-4, adam)
    obs = torch.randn(size, obs_dim, device=b.device)
    act = torch.randint(0, len(ACTIONS), (size,), device=b.device)
    target = torch.randn(size, device=b.device)

    def loss_of() -> torch.Tensor:
        with autocast(b.device, bf16):
            logp, entropy, value = agent.evaluate(obs, act)
        return -logp.mean() - cfg.ent_coef * entropy.mean() + cfg.vf_coef * ((value - target) ** 2).mean()

    loss_fn = torch.compile(loss_of) if compiled else loss_of

    def step() -> None:
        loss = loss_fn()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    for _ in range(2):
        step()
    sync(b.device)
    t0 = time.perf_counter()
    for _ in range(repeats):
        step()
    sync(b.device)
    return size / (cfg.update_epochs * (time.perf_counter() - t0) / repeats)


if __name__ == "__main__":
    main()
