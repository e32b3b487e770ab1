"""PPO for drone facade inspection on the batched Taichi environment, in one file (CleanRL style).

    python agents/ppo_taichi.py                                  # the paper's curriculum, stage by stage
    python agents/ppo_taichi.py --city cities/curriculum/01_1_building.json --total-timesteps 5000000
    python agents/ppo_taichi.py --resume runs/RUN/checkpoint.pt  # go on where a run stopped
    python agents/ppo_taichi.py --eval --checkpoint PATH --city FILE --episodes 10 --out DIR

Hyperparameter defaults follow the paper's Table 2 (Shibata & Yamada, ML-Agents PPO):
- learning rate 3e-4, linear decay to 0 over `total_timesteps`; gamma 0.99; GAE lambda 0.95; clip
  epsilon 0.2; entropy beta 0.01; two hidden layers of 256 units; no observation normalisation.
- ML-Agents collects a buffer of 2048 steps and cuts it into batches of 128, i.e. 16 minibatches per
  buffer. Here a rollout is `num_envs x num_steps` steps (4096 x 32 = 131,072), cut into the same 16
  minibatches (8,192 each).
- The paper does not give num_epoch; we use ML-Agents' default of 3.
- From CleanRL rather than the paper (ML-Agents has equivalents): separate actor and critic MLPs with
  tanh, orthogonal init, per-minibatch advantage normalisation, value coefficient 0.5, gradient norm
  clip 0.5.

Observation: the default is the env's `body` preset (drone frame, relative to the target cell) rather
than the paper's world-frame one; with it one building is learned in about 1.2M steps and the curriculum
reaches 100% on paper60 (README). `--obs-preset paper` gives the paper's.

What we changed for learning, not in the paper: the paper's rewards are tiny (1e-6 per step, 1e-3 for
leaving the field), smaller than a freshly initialised critic's values, so the first advantages are the
critic's noise: where it starts negative, ending the episode looks good and the policy learns to fly out
of the field at once. So rewards are multiplied by `reward_scale` = 10 before learning (the optimal
policy is the same; logged returns stay in the paper's units), the critic's last layer starts near zero
(std 0.01), and the value loss is not clipped.

Zero copy: the rollout storage is allocated once as `(num_steps, num_envs, ...)` tensors on the device,
and the env kernel writes each step's observations, rewards, dones and final episode statistics straight
into views of it. The rollout makes no host copies and no `.item()` calls; episode statistics are summed
on the device once per iteration.

Truncation: the env auto-resets, so the last observation of a truncated episode is never returned. We
treat a truncated step as the end of the episode and bootstrap it with the value of the state *before*
the last step, `r_T + gamma * V(s_T)`, in place of the unobserved `V(s_{T+1})` (one step apart).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn as nn
import tyro

from taichi_city.city import CityError, load_city
from taichi_city.config import FINAL_STATS, REWARD_TERMS, EnvConfig, RewardScales, observation_layout
from taichi_city.env import ACTIONS, InspectionEnv, StepOutputs

ROOT = Path(__file__).resolve().parent.parent
COL = {name: i for i, name in enumerate(FINAL_STATS)}


@dataclass
class Args:
    exp_name: str = "ppo_taichi"
    """name of this experiment (part of the run name)"""
    seed: int = 1
    """seed of torch, numpy, random and Taichi"""
    device: Literal["cpu", "cuda"] = "cpu"
    """where the env and the networks run"""
    threads: int = 0
    """torch CPU threads (0: torch's default, one per core); the env and the networks take turns, so both
    use every core (on a host busy with other work, 1 can be faster: see tools/bench_ppo.py)"""
    progress: bool = True
    """show a tqdm progress bar"""

    # --- cities and the environment
    city: str | None = None
    """train on this one city file; default: the curriculum"""
    curriculum: str = "cities/curriculum_paper.json"
    """curriculum manifest (used when --city is not given), city paths relative to the repository root"""
    curriculum_threshold: float = 0.9
    """advance to the next stage when the success rate (each env's latest episode; an env with none yet
    counts as a failure) reaches this"""
    curriculum_min_episodes: int = 256
    """a stage advances only after at least this many episodes finished in it (binds only with few envs:
    the threshold alone needs most envs to have finished one)"""
    start_stage: int = 0
    """curriculum stage to start from (a resumed run starts from its checkpoint's stage)"""
    building_order: str | None = None
    """JSON file with the order to take buildings in ({"order": [...]} or a list); paper section 4.3"""
    steps_per_cell: int = EnvConfig.steps_per_cell
    """episode step budget per facade cell (the env's truncation)"""
    ray_azimuths_deg: tuple[float, ...] = EnvConfig.ray_azimuths_deg
    """ray azimuths of the observation, degrees (changes the observation layout)"""
    ray_elevations_deg: tuple[float, ...] = EnvConfig.ray_elevations_deg
    """ray elevations of the observation, degrees (changes the observation layout)"""
    obs_preset: Literal["paper", "body"] = "body"
    """observation layout: drone-frame relative to the target cell (default: it learned paper60 in 11.6M
    steps, see the README), or the paper's world-frame one"""
    reward_scale: float = 10.0
    """factor on every reward before learning; the env keeps the paper's rewards, which are logged"""

    # --- the algorithm (paper Table 2 where it says)
    total_timesteps: int = 20_000_000
    """env steps of the whole run (all stages)"""
    num_envs: int = 4096
    """parallel drones"""
    num_steps: int = 32
    """steps per env per rollout"""
    learning_rate: float = 3e-4
    """Adam learning rate"""
    anneal_lr: bool = True
    """linear decay of the learning rate to 0 at total_timesteps"""
    gamma: float = 0.99
    """discount"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    num_minibatches: int = 16
    """minibatches per rollout (ML-Agents' buffer 2048 / batch 128)"""
    update_epochs: int = 3
    """epochs over each rollout (ML-Agents' default num_epoch)"""
    norm_adv: bool = True
    """normalise advantages per minibatch"""
    clip_coef: float = 0.2
    """PPO clip epsilon"""
    clip_vloss: bool = False
    """clip the value loss like the policy ratio (off: it stalls the critic on returns of order 10)"""
    ent_coef: float = 0.01
    """entropy bonus beta"""
    vf_coef: float = 0.5
    """value loss coefficient"""
    max_grad_norm: float = 0.5
    """gradient norm clip"""
    hidden: int = 256
    """hidden units per layer"""
    layers: int = 2
    """hidden layers"""

    # --- runs and checkpoints
    runs_dir: str = "runs"
    """TensorBoard logs and checkpoints go to runs_dir/run_name"""
    checkpoint_every: int = 50
    """write the checkpoint every this many iterations (and at the end, on Ctrl-C, at each new stage)"""
    resume: str | None = None
    """checkpoint to go on from (networks, optimiser, step, stage, run name); other settings from the
    command line, so pass the same ones (a larger --total-timesteps extends the run)"""

    init_from: str | None = None
    """start a new run with the networks of this checkpoint (not its optimiser, step or stage), e.g. a
    one-building policy for a later curriculum stage with --start-stage"""

    # --- evaluation
    eval: bool = False
    """fly a checkpoint instead of training"""
    checkpoint: str | None = None
    """checkpoint to evaluate"""
    episodes: int = 10
    """evaluation episodes (flown in parallel)"""
    out: str = "out/eval"
    """folder for the route CSVs, summary.json and the coverage exports"""
    export: bool = True
    """replay each evaluation route and write coverage.ply / coverage.png beside it (coverage_XX/)"""
    export_pictures: bool = True
    """render coverage.png in the exports (off: only the PLY files and coverage.json)"""
    stochastic: bool = False
    """sample actions in evaluation instead of taking the most likely one"""

    # --- filled in after parsing
    batch_size: int = 0
    minibatch_size: int = 0
    num_iterations: int = 0
    run_name: str = ""


# ------------------------------------------------------------------------------------------ agent


def layer_init(layer: nn.Linear, std: float = math.sqrt(2), bias: float = 0.0) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, bias)
    return layer


def mlp(n_in: int, hidden: int, layers: int, n_out: int, out_std: float) -> nn.Sequential:
    mods: list[nn.Module] = []
    for i in range(layers):
        mods += [layer_init(nn.Linear(n_in if i == 0 else hidden, hidden)), nn.Tanh()]
    mods.append(layer_init(nn.Linear(hidden if layers else n_in, n_out), std=out_std))
    return nn.Sequential(*mods)


class Agent(nn.Module):
    def __init__(self, obs_dim: int, n_actions: int, hidden: int = 256, layers: int = 2):
        super().__init__()
        self.critic = mlp(obs_dim, hidden, layers, 1, out_std=0.01)
        self.actor = mlp(obs_dim, hidden, layers, n_actions, out_std=0.01)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)

    def act(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sample actions (Gumbel-max); return them with their log-probabilities and the values."""
        logp_all = torch.log_softmax(self.actor(obs), dim=-1)
        gumbel = -torch.log(-torch.log(torch.rand_like(logp_all).clamp_(1e-20, 1.0)))
        action = torch.argmax(logp_all + gumbel, dim=-1)
        return action, logp_all.gather(-1, action[:, None]).squeeze(-1), self.value(obs)

    def evaluate(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Log-probabilities of `action` (int64), entropies and values."""
        logp_all = torch.log_softmax(self.actor(obs), dim=-1)
        entropy = -(logp_all.exp() * logp_all).sum(-1)
        return logp_all.gather(-1, action[:, None]).squeeze(-1), entropy, self.value(obs)


def make_optimizer(agent: Agent, args: Args) -> torch.optim.Adam:
    """Adam over both networks (eps 1e-5 as CleanRL)."""
    return torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)


def compute_gae(rewards, values, dones, next_value, gamma: float, lam: float) -> torch.Tensor:
    """Advantages `(T, N)`. `dones[t]` is 1 where the episode ended with step t's action (no carry over
    to step t + 1); `next_value` is V of the observation after the last step."""
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(next_value)
    for t in reversed(range(rewards.shape[0])):
        nv = next_value if t == rewards.shape[0] - 1 else values[t + 1]
        carry = 1.0 - dones[t]
        delta = rewards[t] + gamma * nv * carry - values[t]
        last = delta + gamma * lam * carry * last
        adv[t] = last
    return adv


# ------------------------------------------------------------------------------------------ helpers


def env_config(args: Args) -> EnvConfig:
    return EnvConfig(steps_per_cell=args.steps_per_cell, ray_azimuths_deg=tuple(args.ray_azimuths_deg),
                     ray_elevations_deg=tuple(args.ray_elevations_deg), obs_preset=args.obs_preset)


def env_config_from_dict(d: dict) -> EnvConfig:
    d = dict(d)
    d["rewards"] = RewardScales(**d["rewards"])
    for k in ("ray_azimuths_deg", "ray_elevations_deg"):
        d[k] = tuple(d[k])
    return EnvConfig(**d)


def layout_of(cfg: EnvConfig) -> list[list]:
    """The observation layout as plain data (kept in checkpoints and compared on load)."""
    return [[name, s.start, s.stop] for name, s, _ in observation_layout(cfg)] + [
        ["preset", cfg.obs_preset], ["rays", list(cfg.ray_azimuths_deg), list(cfg.ray_elevations_deg),
                                     cfg.ray_range]]


def resolve(path: str) -> Path:
    p = Path(path)
    return p if p.is_absolute() or p.exists() else ROOT / p


def load_stages(args: Args) -> list[dict]:
    """Stages as `{"name", "cities": [paths]}`; a manifest stage gives `"city": PATH` or `"cities": [...]`."""
    if args.city:
        return [{"name": Path(args.city).stem, "cities": [args.city]}]
    path = resolve(args.curriculum)
    try:
        stages = json.loads(path.read_text())["stages"]
        out = []
        for s in stages:
            cities = s["cities"] if "cities" in s else [s["city"]]
            if not isinstance(s["name"], str) or not isinstance(cities, list) or not cities or not all(
                    isinstance(c, str) for c in cities):
                raise ValueError(f"bad stage {s}")
            out.append(dict(s, cities=[str(resolve(c)) for c in cities]))
    except (OSError, KeyError, TypeError, ValueError) as e:  # JSONDecodeError is a ValueError
        sys.exit(f"cannot read the curriculum manifest {path}: {e!r}; each stage needs a \"name\" and a \"city\" "
                 "file or a non-empty list of \"cities\"; give --city FILE to train on one city")
    return out


def load_order(path: str | None) -> list[int] | None:
    if path is None:
        return None
    data = json.loads(Path(path).read_text())
    order = data["order"] if isinstance(data, dict) else data
    return [int(b) for b in order]


def make_env(city_path: str, num_envs: int, cfg: EnvConfig, device: str, order_file: str | None) -> InspectionEnv:
    try:
        city = load_city(city_path)
    except CityError as e:
        sys.exit(str(e))
    return InspectionEnv(city, num_envs, cfg=cfg, device=device, building_order=load_order(order_file))


class CityMix:
    """The envs of one stage: `num_envs` drones split evenly over one or more cities, one InspectionEnv
    each. Each writes into its slice of the env axis of the rollout storage (contiguous views, no copy)."""

    def __init__(self, cities: list[str], num_envs: int, cfg: EnvConfig, device: str, order_file: str | None):
        if num_envs < len(cities):
            sys.exit(f"{num_envs} envs cannot be split over {len(cities)} cities")
        bounds = [round(i * num_envs / len(cities)) for i in range(len(cities) + 1)]
        self.parts = [(make_env(c, hi - lo, cfg, device, order_file), lo, hi)
                      for c, lo, hi in zip(cities, bounds[:-1], bounds[1:])]
        self.obs_dim = self.parts[0][0].obs_dim

    def reset(self, obs: torch.Tensor) -> None:
        for env, lo, hi in self.parts:
            env.reset(obs[lo:hi])

    def step(self, actions: torch.Tensor, out: StepOutputs) -> None:
        for env, lo, hi in self.parts:
            env.step(actions[lo:hi], StepOutputs(*(getattr(out, f.name)[lo:hi] for f in dataclasses.fields(out))))


def load_checkpoint(path: str, cfg: EnvConfig | None = None) -> dict:
    """Load with `weights_only=True`; refuse a checkpoint whose observation layout differs from `cfg`'s."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        sys.exit(f"checkpoint {path} does not exist")
    if cfg is not None and ckpt["obs_layout"] != layout_of(cfg):
        sys.exit(
            f"refusing checkpoint {path}: its observation layout {ckpt['obs_layout']} does not match this "
            f"env config's {layout_of(cfg)}; train a new model or use the checkpoint's ray/preset settings"
        )
    return ckpt


def save_checkpoint(path: Path, agent: Agent, optimizer, args: Args, cfg: EnvConfig, global_step: int,
                    iteration: int, stage: int) -> None:
    """Atomic write: a temporary file in the same folder, then rename."""
    state = {
        "agent": agent.state_dict(),
        "optimizer": optimizer.state_dict(),
        "global_step": global_step,
        "iteration": iteration,
        "stage": stage,
        "args": dataclasses.asdict(args),
        "env_config": dataclasses.asdict(cfg),
        "obs_layout": layout_of(cfg),
        "obs_dim": agent.actor[0].in_features,
        "n_actions": len(ACTIONS),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


class Timer:
    """Wall-clock seconds per part of the loop (CPU kernels are synchronous; on CUDA we synchronise)."""

    def __init__(self, device: str):
        self.cuda = device == "cuda"
        self.total = {"env": 0.0, "inference": 0.0, "update": 0.0}
        self.t = 0.0

    def start(self) -> None:
        self._sync()
        self.t = time.perf_counter()

    def stop(self, part: str) -> None:
        self._sync()
        now = time.perf_counter()
        self.total[part] += now - self.t
        self.t = now

    def _sync(self) -> None:
        if self.cuda:
            import taichi as ti

            ti.sync()
            torch.cuda.synchronize()


class StageSuccess:
    """Success rate for advancing the curriculum: the outcome of each env's latest finished episode in
    the stage, averaged over the envs; an env that has not finished one yet counts as a failure.

    Not the share of successes among recently finished episodes: all envs start a stage together, so the
    first episodes to finish are the quick ones, mostly successes, while slow failures (truncations at
    `max_steps`) are still flying, and over any short window that share looks too good. Here the envs
    still on their first episode count as failures (the estimate errs low), and an env's latest finished
    episode is an ordinary sample of the policy's outcomes (only the running one is length-biased).
    """

    def __init__(self, num_envs: int, min_episodes: int, device: torch.device):
        self.min_episodes = min_episodes
        self.latest = torch.zeros(num_envs, device=device)  # 1 where the env's latest episode succeeded
        self.episodes = 0  # finished in this stage

    def clear(self) -> None:
        """A new stage."""
        self.latest.zero_()
        self.episodes = 0

    def update(self, dones: torch.Tensor, success: torch.Tensor) -> None:
        """One rollout's `(T, N)` dones and successes (1 where the episode ended with that step / succeeded)."""
        step = torch.arange(1, dones.shape[0] + 1, device=dones.device, dtype=dones.dtype)[:, None]
        last = (dones * step).amax(0).long()  # 1-based step of each env's last episode end, 0 if none
        outcome = success.gather(0, (last - 1).clamp(min=0)[None])[0]
        self.latest = torch.where(last > 0, outcome, self.latest)
        self.episodes += int(dones.sum())

    def rate(self) -> tuple[float, bool]:
        """(success rate, whether enough episodes finished in the stage to act on it)."""
        return float(self.latest.mean()), self.episodes >= self.min_episodes


# ------------------------------------------------------------------------------------------ training


def train(args: Args, max_iterations: int | None = None) -> dict:
    """Train; returns the timing split and the last statistics (tools/bench_ppo.py uses them)."""
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    device = torch.device(args.device)
    cfg = env_config(args)
    stages = load_stages(args)
    resume = load_checkpoint(args.resume, cfg) if args.resume else None
    stage = resume["stage"] if resume else args.start_stage
    if not 0 <= stage < len(stages):
        sys.exit(f"stage {stage} is outside the curriculum's {len(stages)} stages")
    if resume:
        args.run_name = resume["args"]["run_name"]
    else:
        city_name = Path(args.city).stem if args.city else Path(args.curriculum).stem
        args.run_name = f"{city_name}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = Path(args.runs_dir) / args.run_name
    ckpt_path = run_dir / "checkpoint.pt"

    env = CityMix(stages[stage]["cities"], args.num_envs, cfg, args.device, args.building_order)
    N, T, D, F = args.num_envs, args.num_steps, env.obs_dim, len(FINAL_STATS)
    agent = Agent(D, len(ACTIONS), args.hidden, args.layers).to(device)
    optimizer = make_optimizer(agent, args)
    global_step, iteration = 0, 0
    if resume:
        agent.load_state_dict(resume["agent"])
        optimizer.load_state_dict(resume["optimizer"])
        global_step, iteration = resume["global_step"], resume["iteration"]
        print(f"resumed {args.resume}: step {global_step:,}, iteration {iteration}, stage {stage}")
    elif args.init_from:
        agent.load_state_dict(load_checkpoint(args.init_from, cfg)["agent"])
        print(f"networks from {args.init_from}")

    writer = SummaryWriter(str(run_dir))
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(
        f"|{k}|{v}|" for k, v in dataclasses.asdict(args).items()))
    writer.add_text("env_config", json.dumps(dataclasses.asdict(cfg)))

    # rollout storage, written in place by the env (obs has one extra row: the next rollout's first obs)
    obs_buf = torch.zeros((T + 1, N, D), device=device)
    act_buf = torch.zeros((T, N), dtype=torch.int32, device=device)
    logp_buf = torch.zeros((T, N), device=device)
    val_buf = torch.zeros((T, N), device=device)
    rew_buf = torch.zeros((T, N), device=device)
    term_buf = torch.zeros((T, N), dtype=torch.bool, device=device)
    trunc_buf = torch.zeros((T, N), dtype=torch.bool, device=device)
    final_buf = torch.zeros((T, N, F), device=device)
    pose_scratch = torch.zeros((N, 4), dtype=torch.int32, device=device)
    cell_scratch = torch.zeros(N, dtype=torch.int32, device=device)
    final_obs_scratch = torch.zeros((N, D), device=device)
    outs = [StepOutputs(obs_buf[t + 1], rew_buf[t], term_buf[t], trunc_buf[t], final_buf[t], pose_scratch,
                        cell_scratch, final_obs_scratch) for t in range(T)]
    env.reset(obs_buf[0])

    stage_success = StageSuccess(N, args.curriculum_min_episodes, device)
    timer = Timer(args.device)
    stats: dict = {}
    history: list[tuple[int, float, dict]] = []  # (global step, wall time, timer totals) per iteration
    start_step, start_time = global_step, time.time()
    bar = tqdm(total=args.total_timesteps, initial=global_step, unit="step", disable=not args.progress,
               dynamic_ncols=True)
    stop_reason = "done"
    # Ctrl-C, `kill -INT` (also for a background run, which starts with SIGINT ignored) and `kill -TERM`
    # stop after writing the checkpoint
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    done_step, done_iteration = global_step, iteration  # state after the last complete iteration
    try:
        while global_step < args.total_timesteps and (max_iterations is None or iteration < max_iterations):
            iteration += 1
            if args.anneal_lr:
                optimizer.param_groups[0]["lr"] = args.learning_rate * max(0.0, 1.0 - global_step / args.total_timesteps)

            # rollout
            with torch.no_grad():
                for t in range(T):
                    timer.start()
                    action, logp, value = agent.act(obs_buf[t])
                    act_buf[t].copy_(action)
                    logp_buf[t] = logp
                    val_buf[t] = value
                    timer.stop("inference")
                    env.step(act_buf[t], outs[t])
                    timer.stop("env")
            global_step += N * T

            # bootstrap value
            with torch.no_grad():
                timer.start()
                next_value = agent.value(obs_buf[T])
                dones = (term_buf | trunc_buf).float()
                rewards = rew_buf * args.reward_scale + args.gamma * val_buf * trunc_buf.float()
                advantages = compute_gae(rewards, val_buf, dones, next_value, args.gamma, args.gae_lambda)
                returns = advantages + val_buf
                timer.stop("update")

            # episode statistics, summed on the device, one host transfer per iteration
            done_mask = dones.bool()
            sums = (final_buf * done_mask[..., None]).sum((0, 1))
            n_done = int(done_mask.sum())
            if n_done:
                mean = (sums / n_done).tolist()
                stats = {name: mean[i] for i, name in enumerate(FINAL_STATS)}
                stats["episodes"] = n_done
                for name in ("return", "success", "coverage", "path_length_m", "steps", "collisions"):
                    tag = {"return": "episodic_return", "success": "success_rate", "steps": "episodic_length"}.get(name, name)
                    writer.add_scalar(f"charts/{tag}", stats[name], global_step)
                writer.add_scalar("charts/episodes", n_done, global_step)
                for term in REWARD_TERMS:
                    writer.add_scalar(f"episode_reward/{term}", stats[f"reward_{term}"], global_step)
            stage_success.update(dones, final_buf[..., COL["success"]] * dones)

            # flatten the batch
            b_obs = obs_buf[:T].reshape(-1, D)
            b_act = act_buf.reshape(-1).long()
            b_logp, b_val = logp_buf.reshape(-1), val_buf.reshape(-1)
            b_adv, b_ret = advantages.reshape(-1), returns.reshape(-1)

            # optimise
            timer.start()
            clipfracs = []
            for _epoch in range(args.update_epochs):
                perm = torch.randperm(args.batch_size, device=device)
                for lo in range(0, args.batch_size, args.minibatch_size):
                    idx = perm[lo : lo + args.minibatch_size]
                    new_logp, entropy, new_val = agent.evaluate(b_obs[idx], b_act[idx])
                    log_ratio = new_logp - b_logp[idx]
                    ratio = log_ratio.exp()
                    with torch.no_grad():
                        old_approx_kl = (-log_ratio).mean()
                        approx_kl = ((ratio - 1) - log_ratio).mean()
                        clipfracs.append(((ratio - 1.0).abs() > args.clip_coef).float().mean())
                    mb_adv = b_adv[idx]
                    if args.norm_adv:
                        mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
                    pg_loss = torch.max(-mb_adv * ratio,
                                        -mb_adv * ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef)).mean()
                    if args.clip_vloss:
                        v_clipped = b_val[idx] + (new_val - b_val[idx]).clamp(-args.clip_coef, args.clip_coef)
                        v_loss = 0.5 * torch.max((new_val - b_ret[idx]) ** 2, (v_clipped - b_ret[idx]) ** 2).mean()
                    else:
                        v_loss = 0.5 * ((new_val - b_ret[idx]) ** 2).mean()
                    entropy_loss = entropy.mean()
                    loss = pg_loss - args.ent_coef * entropy_loss + args.vf_coef * v_loss
                    if not torch.isfinite(loss):
                        stop_reason = "nan"
                        raise FloatingPointError
                    optimizer.zero_grad()
                    loss.backward()
                    nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm, foreach=True)
                    optimizer.step()
            timer.stop("update")

            # logging, curriculum, checkpoints
            var_y = b_ret.var()
            explained_var = float("nan") if var_y == 0 else float(1 - (b_ret - b_val).var() / var_y)
            sps = int((global_step - start_step) / (time.time() - start_time))
            for tag, v in (("losses/value_loss", v_loss), ("losses/policy_loss", pg_loss),
                           ("losses/entropy", entropy_loss), ("losses/old_approx_kl", old_approx_kl),
                           ("losses/approx_kl", approx_kl), ("losses/clipfrac", torch.stack(clipfracs).mean())):
                writer.add_scalar(tag, v.item(), global_step)
            writer.add_scalar("losses/explained_variance", explained_var, global_step)
            writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], global_step)
            writer.add_scalar("charts/SPS", sps, global_step)
            writer.add_scalar("charts/curriculum_stage", stage, global_step)
            for part, secs in timer.total.items():
                writer.add_scalar(f"perf/{part}_s", secs, global_step)
            success_rate, stage_ready = stage_success.rate()
            writer.add_scalar("charts/success_rate_stage", success_rate, global_step)
            bar.update(N * T)
            bar.set_postfix(SPS=sps, stage=f"{stage}/{len(stages) - 1}", success=f"{success_rate:.2f}",
                            cov=f"{stats.get('coverage', 0):.2f}", refresh=False)
            if stage_ready and success_rate >= args.curriculum_threshold and stage + 1 < len(stages):
                save_checkpoint(run_dir / f"stage{stage}.pt", agent, optimizer, args, cfg, global_step, iteration, stage)
                stage += 1
                tqdm.write(f"step {global_step:,}: success {success_rate:.2f} -> stage {stage} {stages[stage]['name']}")
                env = CityMix(stages[stage]["cities"], N, cfg, args.device, args.building_order)
                env.reset(obs_buf[T])
                stage_success.clear()
                save_checkpoint(ckpt_path, agent, optimizer, args, cfg, global_step, iteration, stage)
            elif iteration % args.checkpoint_every == 0:
                save_checkpoint(ckpt_path, agent, optimizer, args, cfg, global_step, iteration, stage)
            obs_buf[0].copy_(obs_buf[T])
            done_step, done_iteration = global_step, iteration
            history.append((global_step, time.time(), dict(timer.total)))
    except KeyboardInterrupt:
        stop_reason = "interrupted"
    except FloatingPointError:
        pass
    bar.close()
    if stop_reason == "nan":
        print(f"stopping: the loss is not finite at iteration {iteration} (step {global_step:,}); "
              f"the last good checkpoint is kept at {ckpt_path}", file=sys.stderr)
    else:
        # on Ctrl-C the unfinished iteration is not counted (its rollout is dropped)
        global_step, iteration = done_step, done_iteration
        save_checkpoint(ckpt_path, agent, optimizer, args, cfg, global_step, iteration, stage)
        print(f"{stop_reason}: step {global_step:,}, stage {stage}; checkpoint {ckpt_path}")
    writer.close()
    return {"stop": stop_reason, "global_step": global_step, "stage": stage, "timing": timer.total,
            "steps_timed": global_step - start_step, "wall_s": time.time() - start_time, "stats": stats,
            "checkpoint": str(ckpt_path), "history": history}


# ------------------------------------------------------------------------------------------ evaluation


def evaluate(args: Args) -> dict:
    """Fly `episodes` drones with the checkpoint's policy; write route CSVs and summary.json into `out`."""
    from taichi_city.routes import write_route_csv

    if not args.checkpoint or not args.city:
        sys.exit("--eval needs --checkpoint PATH and --city FILE")
    ckpt = load_checkpoint(args.checkpoint)
    # fly with the checkpoint's env config (its observation layout), and this command's step budget
    cfg = dataclasses.replace(env_config_from_dict(ckpt["env_config"]), steps_per_cell=args.steps_per_cell)
    load_checkpoint(args.checkpoint, cfg)  # the layout check against the config we fly with
    device = torch.device(args.device)
    E = args.episodes
    env = make_env(args.city, E, cfg, args.device, args.building_order)
    hidden, layers = ckpt["args"]["hidden"], ckpt["args"]["layers"]
    agent = Agent(env.obs_dim, len(ACTIONS), hidden, layers).to(device)
    agent.load_state_dict(ckpt["agent"])
    agent.eval()

    obs = env.reset()
    poses = torch.zeros((env.max_steps + 1, E, 4), dtype=torch.int32, device=device)
    poses[0] = torch.tensor(env.city.start_pose, dtype=torch.int32)
    finals = torch.zeros((E, len(FINAL_STATS)), device=device)
    length = torch.zeros(E, dtype=torch.long, device=device)
    finished = torch.zeros(E, dtype=torch.bool, device=device)
    actions = torch.zeros(E, dtype=torch.int32, device=device)
    with torch.no_grad():
        for t in range(env.max_steps):
            logits = agent.actor(obs)
            if args.stochastic:
                actions.copy_(torch.multinomial(torch.softmax(logits, -1), 1).squeeze(-1))
            else:
                actions.copy_(logits.argmax(-1))
            out = env.step(actions)
            poses[t + 1] = out.pose
            done = (out.terminated | out.truncated) & ~finished
            if done.any():
                finals[done] = out.final[done]
                length[done] = t + 1
                finished |= done
                if finished.all():
                    break

    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    episodes = []
    for e in range(E):
        route = out_dir / f"route_{e:02d}.csv"
        write_route_csv(route, poses[: length[e] + 1, e].cpu().numpy())
        f = finals[e].tolist()
        episodes.append({"episode": e, "success": bool(f[COL["success"]]), "coverage": f[COL["coverage"]],
                         "path_length_m": f[COL["path_length_m"]], "steps": int(f[COL["steps"]]),
                         "collisions": int(f[COL["collisions"]]), "return": f[COL["return"]],
                         "route": route.name})
    if args.export:
        export_routes(args, env, cfg, out_dir, [poses[: length[e] + 1, e].cpu().numpy() for e in range(E)], episodes)

    def path_summary(eps: list[dict]) -> dict | None:
        paths = [ep["path_length_m"] for ep in eps]
        return {"mean": float(np.mean(paths)), "shortest": min(paths), "longest": max(paths)} if paths else None

    ok = [ep for ep in episodes if ep["success"]]
    summary = {
        "checkpoint": str(args.checkpoint), "city": str(args.city), "policy": "stochastic" if args.stochastic else "greedy",
        "building_order": load_order(args.building_order), "max_steps": env.max_steps, "n_cells": env.n_cells,
        "episodes": episodes, "successes": len(ok), "mean_coverage": float(np.mean([ep["coverage"] for ep in episodes])),
        "path_length_m": path_summary(episodes), "successful_path_length_m": path_summary(ok),
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    p = summary["path_length_m"]
    print(f"{len(ok)}/{E} episodes at 100% coverage; mean coverage {summary['mean_coverage']:.4f}; path "
          f"mean {p['mean']:.0f} m, shortest {p['shortest']:.0f} m, longest {p['longest']:.0f} m -> {out_dir}")
    return summary


def export_routes(args: Args, env: InspectionEnv, cfg: EnvConfig, out_dir: Path, routes: list[np.ndarray],
                  episodes: list[dict]) -> None:
    """Replay each route with the env's rules (the env has auto-reset, so its flags are the next
    episode's) and write its coverage export into `out_dir/coverage_XX`."""
    from taichi_city.export import export_coverage
    from taichi_city.routes import replay_route

    replayer = InspectionEnv(env.city, 1, cfg=dataclasses.replace(cfg, max_steps=max(len(r) for r in routes) + 1),
                             device=args.device, building_order=load_order(args.building_order))
    for e, poses in enumerate(routes):
        replay = replay_route(replayer, poses)
        folder = out_dir / f"coverage_{e:02d}"
        export_coverage(folder, env.city, replay.inspected, poses, cells=env.cells,
                        inspected_step=replay.inspected_step, renderer="auto" if args.export_pictures else "none",
                        log=lambda *a: None)
        episodes[e]["export"] = folder.name
        episodes[e]["replay_coverage"] = replay.coverage


def setup(args: Args) -> Args:
    """Derived sizes, seeds and the Taichi runtime (the only `ti.init` of this program)."""
    from taichi_city.runtime import init_taichi

    args.batch_size = args.num_envs * args.num_steps
    if args.batch_size % args.num_minibatches:
        sys.exit(f"num_envs x num_steps = {args.batch_size} is not divisible by num_minibatches {args.num_minibatches}")
    args.minibatch_size = args.batch_size // args.num_minibatches
    args.num_iterations = math.ceil(args.total_timesteps / args.batch_size)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    if args.threads:
        torch.set_num_threads(args.threads)
    init_taichi(args.device, seed=args.seed)
    return args


def main() -> None:
    args = setup(tyro.cli(Args))
    if args.eval:
        evaluate(args)
    else:
        result = train(args)
        if result["stop"] == "nan":
            sys.exit(1)


if __name__ == "__main__":
    main()
