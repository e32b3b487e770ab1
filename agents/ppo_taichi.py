"""PPO for drone facade inspection on the batched Taichi env, in one file (CleanRL style); data parallel
under torchrun.

    python agents/ppo_taichi.py                                  # the generalist: cities drawn on the fly
    python agents/ppo_taichi.py --curriculum cities/curriculum_paper.json   # the paper's curriculum, stage by stage
    python agents/ppo_taichi.py --city cities/curriculum/01_1_building.json --total-timesteps 5000000
    python agents/ppo_taichi.py --resume runs/RUN/checkpoint.pt  # go on where a run stopped
    python agents/ppo_taichi.py --eval --checkpoint PATH --city FILE --episodes 10 --out DIR
    torchrun --standalone --nproc_per_node 2 agents/ppo_taichi.py --city FILE   # 2 processes, same global batch

The networks, GAE and the update are in `taichi_city.rl.agent`, the curriculum in
`taichi_city.rl.curriculum`, evaluation in `taichi_city.rl.evaluation`, the process group in
`taichi_city.rl.distributed`. How the defaults map to the paper's Table 2, what we changed for learning
(rewards x `reward_scale`, a near-zero critic head, no value clipping) and the truncation bootstrap are
in the README's PPO section.
"""

from __future__ import annotations

import dataclasses
import json
import math
import random
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from taichi_city.threads import ThreadTuner, configure_openmp, pin_threads

configure_openmp()  # before torch loads libgomp: waiting threads yield instead of spinning (see threads.py)
import torch  # noqa: E402
import tyro  # noqa: E402

from taichi_city.city import CityError
from taichi_city.config import FINAL_STATS, INSPECTIONS, REWARD_TERMS, CameraConfig, EnvConfig
from taichi_city.env import ACTIONS, STAT, StepOutputs
from taichi_city.rl import distributed
from taichi_city.citydist import RECIPES
from taichi_city.rl.agent import (Agent, Batch, UpdateConfig, autocast, bf16_is_fast, compute_gae, free_moves_slot,
                                  make_optimizer, minibatch_plan, ppo_update)
from taichi_city.rl.checkpoint import (CheckpointError, SafeWriter, StopRequest, checkpoint_dict, claim_run_dir,
                                       load_checkpoint, restore_resume_state, resume_run_dir, resume_state,
                                       run_name_of, sanitise, save_checkpoint)
from taichi_city.rl.checks import ArgsError, check_eval_args, check_train_args
from taichi_city.rl.curriculum import DRAWN, CityMix, Curriculum, Stage, load_building_order
from taichi_city.rl.drawn import DifficultyCurriculum, DrawnCities, DrawSettings
from taichi_city.rl.evaluation import EvaluationError, evaluate

ROOT = Path(__file__).resolve().parent.parent


@dataclass
class Args:
    exp_name: str = "ppo_taichi"
    """name of this experiment (part of the run name)"""
    seed: int = 1
    """seed of torch, numpy, random and Taichi (rank r of a multi-process run samples with seed + r)"""
    device: Literal["cpu", "cuda"] = "cpu"
    """where the env and the networks run (under torchrun with cuda: each rank its own GPU)"""
    threads: int = 0
    """torch CPU threads per process (0: one per core that other processes leave free, read from the
    kernel's CPU counters every second; see taichi_city/threads.py). Float sums can round
    differently with another count, so give a fixed count to reproduce a run bit for bit"""
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    """matrix products of the networks: bf16 autocast (float32 weights and Adam state) or float32; auto:
    bf16 where the hardware has it (CPU: AMX or AVX512-BF16)"""
    adam: Literal["fused", "foreach", "for-loop"] = "fused"
    """torch's Adam kernel (the same maths)"""
    progress: bool = True
    """show a tqdm progress bar"""

    # --- cities and the environment
    city: str | None = None
    """train on this one city file; default: the curriculum"""
    curriculum: str = DRAWN
    """"drawn": cities drawn on the fly from taichi_city.citydist with a curriculum over difficulty (the
    generalist); or a curriculum manifest such as cities/curriculum_paper.json (the paper's stages), city
    paths relative to the current folder or the repository root. Used when --city is not given"""
    pool_slots: int = 128
    """drawn cities: cities flown at once (the drones are split evenly over them, one pooled env)"""
    refresh_every: int = 2
    """drawn cities: look for cities to replace every this many iterations"""
    replace_per_refresh: int = 16
    """drawn cities: at most this many cities replaced per refresh (those whose drones all finished an episode
    there, the longest held first)"""
    difficulty_step: float = 0.1
    """drawn cities: the difficulty levels are 0, step, 2 step, ... up to --difficulty-max"""
    difficulty_max: float = 1.0
    """drawn cities: the last difficulty level (1: up to 64 buildings, heights 4-40 m, every shape)"""
    difficulty_review: float = 0.3
    """drawn cities: share of new cities drawn at an easier level than the current one"""
    max_buildings: int = 24
    """drawn cities: buildings of a city at the last level are drawn from a third of this up to this (a skill
    learnt on 24 buildings is the skill for 60: more buildings only make episodes longer)"""
    recipes: tuple[str, ...] = RECIPES
    """drawn cities: the taichi_city.citydist recipes drawn from"""
    curriculum_threshold: float = 0.9
    """advance to the next stage when the success rate (each env's latest episode; an env with none yet counts
    as a failure) reaches this; drawn cities: the next difficulty level, the rate being the share of successes
    among the drones whose latest episode was in a city of the current level (drones still flying their first
    one there are not counted: the rate errs high, and levels move on early; README)"""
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
    obs_preset: Literal["paper", "body", "nav"] = "nav"
    """observation layout: body plus an occupancy patch, the free moves, the last action and the cells in view
    (default; README: the nav preset), drone-frame relative to the target cell (body), or the paper's world-frame
    one"""
    action_mask: bool = True
    """with the nav observation: moves into a building or out of the field get probability 0 (the policy reads
    them from the free_moves slot); the other presets have no such slot and are never masked"""
    reward_scale: float = 10.0
    """factor on every reward before learning; the env keeps the paper's rewards, which are logged"""
    inspection: Literal[INSPECTIONS] = "paper"  # type: ignore[valid-type]
    """inspection rule: the paper's forward ray within 3 m, or the camera of --camera.* (README: Inspection by
    camera)"""
    camera: CameraConfig = CameraConfig()
    """the camera of --inspection camera"""
    headings: Literal[4, 8] = 4
    """yaw steps per turn: 4 (90 degrees, the paper's) or 8 (45 degrees, diagonal moves; README: headings)"""

    # --- the algorithm (paper Table 2 where it says)
    total_timesteps: int = 100_000_000
    """env steps of the whole run (all stages, all processes)"""
    num_envs: int = 4096
    """parallel drones in all (split evenly over the processes of a torchrun)"""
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
    num_minibatches: int = 64
    """minibatches per rollout: 64 cuts 4,096 x 32 steps into minibatches of 2,048, the size at which 256
    drones learned fast (16, ML-Agents' buffer 2048 / batch 128, gave 4 times fewer gradient steps per
    sample at 4,096 drones and learned more slowly per step: README, PPO defaults at 4,096 drones)"""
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
    """write the checkpoint every this many iterations (and at the end, on Ctrl-C / SIGTERM, at each new stage)"""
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
    """write each evaluation flight's coverage.ply / coverage.png (coverage_XX/)"""
    export_pictures: bool = True
    """render coverage.png in the exports (off: only the PLY files and coverage.json)"""
    stochastic: bool = False
    """sample actions in evaluation instead of taking the most likely one"""
    break_loops: bool = True
    """greedy evaluation: at a pose met again since the last inspected cell, rule out the actions already taken
    there (the plain most likely action can cycle forever; README, the no-repeat rule)"""
    mission: Literal["plan", "wpl", "kml", "litchi"] | None = None
    """also write each complete flight as a safety-checked mission file of this format (taichi_city.mission)"""
    origin: tuple[float, float] | None = None
    """longitude and latitude of the field's (0, 0) corner for --mission, when the city file has none"""
    force: bool = False
    """with --mission: write flights that fail the safety check too (their problems become notes)"""
    safety_radius: float | None = None
    """with --mission: the check's safety radius in m (default: drone radius 0.5 + position error 0.5)"""
    min_altitude: float | None = None
    """with --mission: the check's minimum altitude above the ground under take-off in m (default 1)"""

    # --- filled in after parsing
    world_size: int = 1
    """processes (torchrun's WORLD_SIZE)"""
    local_num_envs: int = 0
    """drones of this process"""
    batch_size: int = 0
    """env steps per iteration, all processes"""
    minibatch_size: int = 0
    """samples per minibatch, all processes"""
    bf16: bool = False
    """bf16 autocast on (from --precision)"""
    num_iterations: int = 0
    run_name: str = ""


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


def env_config(args: Args) -> EnvConfig:
    return EnvConfig(steps_per_cell=args.steps_per_cell, ray_azimuths_deg=tuple(args.ray_azimuths_deg),
                     ray_elevations_deg=tuple(args.ray_elevations_deg), obs_preset=args.obs_preset,
                     inspection=args.inspection, camera=args.camera, headings=args.headings)


def train(args: Args, world: distributed.World, stages: list[Stage]) -> dict:
    """Train on cities drawn on the fly (`stages` empty) or through `stages` (the checked curriculum);
    returns the last statistics, the step reached and the timing split."""
    from tqdm import tqdm

    device = torch.device(args.device)
    cfg = env_config(args)
    order = load_building_order(args.building_order)
    resume = load_checkpoint(args.resume, cfg) if args.resume else None
    drawn = not stages
    first_stage = resume["stage"] if resume else args.start_stage
    if drawn:
        settings = DrawSettings.of(args)
        curriculum = DifficultyCurriculum(settings.levels(), first_stage, args.local_num_envs, args.curriculum_threshold,
                                          args.curriculum_min_episodes, device)
    else:
        curriculum = Curriculum(stages, first_stage, args.local_num_envs, args.curriculum_threshold,
                                args.curriculum_min_episodes, device)
    n_stages = len(curriculum.levels) if drawn else len(stages)
    # the run folder: the resumed run's, or a new one claimed by rank 0 (unique even for runs started together)
    if resume:
        args.run_name = run_name_of(resume, args.resume)
        run_dir = resume_run_dir(args.runs_dir, resume, args.resume) if world.main else Path(args.runs_dir) / args.run_name
    else:
        prefix = sanitise(f"{Path(args.city or args.curriculum).stem}__{args.exp_name}__{args.seed}")
        args.run_name = distributed.broadcast_object(claim_run_dir(args.runs_dir, prefix).name if world.main else None)
        run_dir = Path(args.runs_dir) / args.run_name
    ckpt_path = run_dir / "checkpoint.pt"

    if drawn:  # city k of rank r: citydist draw seed_base + k (reproducible, disjoint between ranks and seeds)
        env = DrawnCities(args.local_num_envs, cfg, args.device, settings, seed_base=(args.seed * 64 + world.rank) << 32,
                          curriculum=curriculum, rng=np.random.default_rng([args.seed, world.rank]))
    else:
        env = CityMix(curriculum.current.cities, args.local_num_envs, cfg, args.device, order)
    N, T, D = args.local_num_envs, args.num_steps, env.obs_dim
    agent = Agent(D, len(ACTIONS), args.hidden, args.layers,
                  mask_moves=free_moves_slot(cfg) if args.action_mask else None).to(device)
    optimizer = make_optimizer(agent, args.learning_rate, args.adam)
    global_step, iteration = 0, 0
    if resume:
        agent.load_state_dict(resume["agent"])
        optimizer.load_state_dict(resume["optimizer"])
        global_step, iteration = resume["global_step"], resume["iteration"]
        if world.main:
            print(f"resumed {args.resume}: step {global_step:,}, iteration {iteration}, stage {curriculum.stage}")
    elif args.init_from:
        agent.load_state_dict(load_checkpoint(args.init_from, cfg)["agent"])
        if world.main:
            print(f"networks from {args.init_from}")
    distributed.broadcast_module(agent)  # every rank starts from rank 0's weights
    update_cfg = UpdateConfig.of(args)

    writer = SafeWriter(run_dir) if world.main else None  # a full disk stops the logs, not the run
    if writer:
        writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(
            f"|{k}|{v}|" for k, v in dataclasses.asdict(args).items()))
        writer.add_text("env_config", json.dumps(dataclasses.asdict(cfg)))

    # rollout storage, written in place by the env (obs has one extra row: the next rollout's first obs)
    obs_buf = torch.zeros((T + 1, N, D), device=device)
    final_obs_buf = torch.zeros((T, N, D), device=device)
    act_buf = torch.zeros((T, N), dtype=torch.int32, device=device)
    logp_buf = torch.zeros((T, N), device=device)
    val_buf = torch.zeros((T, N), device=device)
    rew_buf = torch.zeros((T, N), device=device)
    term_buf = torch.zeros((T, N), dtype=torch.bool, device=device)
    trunc_buf = torch.zeros((T, N), dtype=torch.bool, device=device)
    final_buf = torch.zeros((T, N, len(FINAL_STATS)), device=device)
    pose_scratch = torch.zeros((N, 4), dtype=torch.int32, device=device)
    cell_scratch = torch.zeros(N, dtype=torch.int32, device=device)
    outs = [StepOutputs(obs=obs_buf[t + 1], reward=rew_buf[t], terminated=term_buf[t], truncated=trunc_buf[t],
                        final=final_buf[t], pose=pose_scratch, cell=cell_scratch, final_obs=final_obs_buf[t])
            for t in range(T)]
    env.reset(obs_buf[0], seed=args.seed + world.rank)  # drawn cities: first episodes of spread lengths
    if resume and drawn and isinstance(resume.get("drawn"), dict):  # the same cities again; new episodes
        env.restore(resume["drawn"], obs_buf[0], seed=args.seed + world.rank + iteration)
    elif resume and world.size == 1 and not drawn:  # the drones, generators and success record as they were (one process only)
        restore_resume_state(resume, env, obs_buf[0], curriculum.success)

    def save(path: Path) -> bool:
        """Rank 0 writes (atomically; a failed write is reported, returns False and training goes on)."""
        if not world.main:
            return True
        exact = resume_state(env, obs_buf[0], curriculum.success) if world.size == 1 and not drawn else None
        state = checkpoint_dict(agent, optimizer, args, cfg, global_step, iteration, curriculum.stage, exact)
        if drawn:
            state["drawn"] = env.state()
        return save_checkpoint(path, state)

    # Ctrl-C, `kill -INT` (also for a background run, which starts with SIGINT ignored) and `kill -TERM`
    # ask every rank to stop after the current iteration (agreed on by an all-reduce) and save; a second
    # one stops at once, without saving
    stop_asked = torch.zeros((), device=device)
    stop_request = StopRequest()

    def ask_stop(*signal_args) -> None:
        stop_request(*signal_args)  # a second signal (more than a second later) stops at once
        stop_asked.fill_(1)

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, ask_stop)
    timer = Timer(args.device)
    # torch threads: --threads, or one per core other processes leave free (CPU; taichi_city/threads.py)
    tuner = ThreadTuner(args.threads, cores=distributed.cores_per_process()) if device.type == "cpu" else None
    stats: dict = {}
    history: list[tuple[int, float, dict]] = []  # (global step, wall time, timer totals) per iteration
    start_step, start_time = global_step, time.time()
    bar = tqdm(total=args.total_timesteps, initial=global_step, unit="step", disable=not (args.progress and world.main),
               dynamic_ncols=True)
    stop_reason = "done"
    while global_step < args.total_timesteps:
        iteration += 1
        if args.anneal_lr:
            optimizer.param_groups[0]["lr"] = args.learning_rate * max(0.0, 1.0 - global_step / args.total_timesteps)

        # rollout
        with torch.no_grad():
            for t in range(T):
                timer.start()
                with autocast(device, args.bf16):
                    action, logp_buf[t], val_buf[t] = agent.act(obs_buf[t])
                act_buf[t].copy_(action)
                timer.stop("inference")
                env.step(act_buf[t], outs[t])
                timer.stop("env")
        global_step += args.batch_size

        # bootstrap value: GAE from the next rollout's first observation; a truncated episode is
        # bootstrapped with the value of its final observation (the env hands it out before the reset)
        timer.start()
        with torch.no_grad(), autocast(device, args.bf16):
            rewards = rew_buf * args.reward_scale
            rewards[trunc_buf] += args.gamma * agent.value(final_obs_buf[trunc_buf])
            dones = (term_buf | trunc_buf).float()
            advantages = compute_gae(rewards, val_buf, dones, agent.value(obs_buf[T]), args.gamma, args.gae_lambda)
            returns = advantages + val_buf

        # flatten the batch
        b = Batch(obs=obs_buf[:T].reshape(-1, D), actions=act_buf.reshape(-1).long(), logp=logp_buf.reshape(-1),
                  values=val_buf.reshape(-1), advantages=advantages.reshape(-1), returns=returns.reshape(-1))

        # optimise
        losses = ppo_update(agent, optimizer, b, minibatch_plan(N * T, update_cfg, device), update_cfg)
        timer.stop("update")
        if losses is None:
            stop_reason = "nan"
            break

        # log: episode statistics summed over the ranks' finished episodes, one all-reduce per iteration
        episode_sums = torch.cat([(final_buf * dones[..., None]).sum((0, 1)), dones.sum().reshape(1),
                                  stop_asked.reshape(1)])
        *sums, n_done, n_stop = distributed.all_sum(episode_sums).tolist()
        rate, advance = curriculum.update(dones, final_buf[..., STAT["success"]] * dones, env.counted())
        env.record(dones)
        sps = int((global_step - start_step) / (time.time() - start_time))
        if n_done:
            stats = {name: s / n_done for name, s in zip(FINAL_STATS, sums)} | {"episodes": int(n_done)}
        if writer:
            if n_done:
                for name in ("return", "success", "coverage", "path_length_m", "steps", "collisions"):
                    tag = {"return": "episodic_return", "success": "success_rate", "steps": "episodic_length"}.get(name, name)
                    writer.add_scalar(f"charts/{tag}", stats[name], global_step)
                writer.add_scalar("charts/episodes", n_done, global_step)
                for term in REWARD_TERMS:
                    writer.add_scalar(f"episode_reward/{term}", stats[f"reward_{term}"], global_step)
            for name, v in losses.items():
                writer.add_scalar(f"losses/{name}", v, global_step)
            var_y = b.returns.var()
            writer.add_scalar("losses/explained_variance",
                              float("nan") if var_y == 0 else float(1 - (b.returns - b.values).var() / var_y), global_step)
            writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], global_step)
            writer.add_scalar("charts/SPS", sps, global_step)
            writer.add_scalar("charts/curriculum_stage", curriculum.stage, global_step)
            if drawn:
                writer.add_scalar("charts/difficulty", curriculum.difficulty, global_step)
                writer.add_scalar("charts/cities_drawn", env.next_seed, global_step)
            writer.add_scalar("charts/success_rate_stage", rate, global_step)
            for part, secs in timer.total.items():
                writer.add_scalar(f"perf/{part}_s", secs, global_step)
            writer.add_scalar("perf/torch_threads", torch.get_num_threads(), global_step)
        bar.update(args.batch_size)
        bar.set_postfix(SPS=sps, stage=f"{curriculum.stage}/{n_stages - 1}", success=f"{rate:.2f}",
                        cov=f"{stats.get('coverage', 0):.2f}", refresh=False)
        history.append((global_step, time.time(), dict(timer.total)))
        if tuner:
            tuner.update()

        # curriculum and checkpoints
        obs_buf[0].copy_(obs_buf[T])
        env.refresh(iteration, obs_buf[0])  # drawn cities: new ones in place of those every drone finished
        if advance:
            save(run_dir / f"stage{curriculum.stage}.pt")
            if drawn:
                curriculum.next_level()
                if world.main:
                    tqdm.write(f"step {global_step:,}: success {rate:.2f} -> difficulty {curriculum.difficulty:g}")
            else:
                stage = curriculum.next_stage()
                if world.main:
                    tqdm.write(f"step {global_step:,}: success {rate:.2f} -> stage {curriculum.stage} {stage.name}")
                env = CityMix(stage.cities, N, cfg, args.device, order)
                env.reset(obs_buf[0])
        if advance or iteration % args.checkpoint_every == 0:
            save(ckpt_path)
        if n_stop:
            stop_reason = "interrupted"
            break
    bar.close()
    if stop_reason == "nan":
        global_step -= args.batch_size
        print(f"stopping: the loss is not finite at iteration {iteration} (step {global_step:,}); "
              f"the last good checkpoint is kept at {ckpt_path}", file=sys.stderr)
    else:
        saved = save(ckpt_path)
        if world.main:
            print(f"{stop_reason}: step {global_step:,}, stage {curriculum.stage}; checkpoint {ckpt_path}"
                  + ("" if saved else " (the last good one: this step's was not written)"))
    if writer:
        writer.close()
    return {"stop": stop_reason, "global_step": global_step, "stage": curriculum.stage, "timing": timer.total,
            "steps_timed": global_step - start_step, "wall_s": time.time() - start_time, "stats": stats,
            "checkpoint": str(ckpt_path), "history": history}


def main() -> None:
    from taichi_city.runtime import init_taichi

    args = tyro.cli(Args)
    world = distributed.init(args.device) if not args.eval else distributed.World()
    # derived sizes: --num-envs and the batch are global, each rank steps num_envs / world_size drones
    args.world_size = world.size
    args.local_num_envs = args.num_envs // world.size
    args.batch_size = args.num_envs * args.num_steps
    args.minibatch_size = args.batch_size // max(args.num_minibatches, 1)
    args.num_iterations = math.ceil(args.total_timesteps / max(args.batch_size, 1))
    args.bf16 = args.precision == "bf16" or (args.precision == "auto" and bf16_is_fast(args.device))
    args.action_mask = args.action_mask and args.obs_preset == "nav"  # only nav has the free_moves flags
    try:  # every argument, folder, input file and the memory needed, before any work (one line each)
        stages = [] if args.eval else check_train_args(args, ROOT, world.size)
        if args.eval:
            check_eval_args(args)
    except (ArgsError, CheckpointError) as e:
        sys.exit(str(e))
    random.seed(args.seed + world.rank)
    np.random.seed(args.seed + world.rank)
    torch.manual_seed(args.seed + world.rank)
    if args.threads:
        pin_threads(args.threads)  # evaluation's flights keep it too
    init_taichi(args.device, seed=args.seed + world.rank)
    try:
        if args.eval:
            if not args.checkpoint or not args.city:
                sys.exit("--eval needs --checkpoint PATH and --city FILE")
            evaluate(args.checkpoint, args.city, args.episodes, args.out, stochastic=args.stochastic, device=args.device,
                     steps_per_cell=args.steps_per_cell, building_order=args.building_order, export=args.export,
                     export_pictures=args.export_pictures, progress=args.progress, mission=args.mission,
                     origin_lonlat=args.origin, force_mission=args.force,
                     mission_safety_radius_m=args.safety_radius, mission_min_altitude_m=args.min_altitude,
                     break_loops=args.break_loops)
        elif train(args, world, stages)["stop"] == "nan":
            sys.exit(1)
    except (CityError, CheckpointError, EvaluationError) as e:
        sys.exit(str(e))
    except KeyboardInterrupt:
        sys.exit("interrupted" + ("" if args.eval else " at once (a second signal): the last checkpoint written is kept"))
    finally:
        distributed.close()


if __name__ == "__main__":
    main()
