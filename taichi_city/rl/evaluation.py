"""Fly a checkpoint's policy over a city: route CSVs, summary.json and coverage exports.

All episodes fly in parallel in one env (one kernel launch and one network call per step). What each
flight inspected comes from the rollout itself (`StepOutputs.cell`, the cell each step inspected), so
the coverage exports need no second env and no replay. Under the camera rule one step can inspect many
cells and `StepOutputs.cell` names only the first, so there each recorded flight is replayed once, in one
kernel launch, in a one-env camera env that keeps the per-cell record (`camera_record`): the exports then
carry every cell and its GSD and incidence. Called by `agents/ppo_taichi.py --eval` and by
`tools/evaluate.py`, as CleanRL's scripts call `cleanrl_utils/evals`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from ..city import City, load_city
from ..config import FINAL_STATS, EnvConfig
from ..env import ACTIONS, STAT, InspectionEnv
from ..threads import ThreadTuner
from .agent import Agent, autocast, free_moves_slot
from .checkpoint import env_config_from_dict, layout_of, load_checkpoint
from .curriculum import load_building_order

if TYPE_CHECKING:
    from tqdm import tqdm


class EvaluationError(Exception):
    """A checkpoint or city that cannot be flown, with a one-line message."""


# ------------------------------------------------------------------------------------------ the policy


def load_policy(path: str | Path, device: str = "cpu", steps_per_cell: int | None = None) -> tuple[Agent, EnvConfig]:
    """The checkpoint's policy (in eval mode on `device`) and the env config to fly it with: the
    checkpoint's own (its observation layout), with `steps_per_cell` replaced when given. A checkpoint
    trained with action masking (`args["action_mask"]`, the `nav` preset) flies masked, as it trained;
    older checkpoints have no such entry and fly unmasked. Raises `CheckpointError` for a file that is not
    a usable checkpoint."""
    ckpt = load_checkpoint(path)  # checks the structure and the networks' shapes
    cfg = env_config_from_dict(ckpt["env_config"], path)
    if steps_per_cell is not None:
        cfg = dataclasses.replace(cfg, steps_per_cell=steps_per_cell)
    if ckpt["obs_layout"] != layout_of(cfg):
        raise EvaluationError(f"refusing checkpoint {path}: its stored observation layout does not match its own env config")
    mask = None
    if ckpt["args"].get("action_mask", False):
        try:
            mask = free_moves_slot(cfg)
        except ValueError as e:
            raise EvaluationError(f"refusing checkpoint {path}: args.action_mask is set, but {e}") from None
    args = ckpt["args"]
    agent = Agent(ckpt["agent"]["actor.0.weight"].shape[1], len(ACTIONS), args["hidden"], args["layers"], mask_moves=mask)
    agent.load_state_dict(ckpt["agent"])
    return agent.to(device).eval(), cfg


# ------------------------------------------------------------------------------------------ flights


class LoopBreaker:
    """Greedy flights that cannot cycle forever: the most likely action, except at a pose met again since the
    drone last inspected a cell, where the actions already taken from that pose are ruled out (once every
    allowed action was tried there, that pose's record starts again). A deterministic policy in a
    deterministic env otherwise repeats one cycle of poses to the step budget; the rule is a no-repeat
    constraint on greedy decoding (as a language model's `no_repeat_ngram_size`), and `overrides` counts the
    steps where it changed the policy's choice in each env's first episode (the one `fly` records; after it an
    env flies the plain most likely action)."""

    def __init__(self, envs: torch.Tensor, n_actions: int):
        self.envs = envs.long()
        self.tried: list[dict[tuple[int, ...], int]] = [{} for _ in range(len(envs))]
        self.overrides = np.zeros(len(envs), np.int64)
        self.done = np.zeros(len(envs), bool)
        self._bits = 1 << torch.arange(n_actions)

    def rule_out(self, logits: torch.Tensor, pose: torch.Tensor) -> None:
        """Set the logits of the actions already tried from each greedy env's current pose to -inf."""
        self._keys = [tuple(p) for p in pose[self.envs].tolist()]
        for n, key in enumerate(self._keys):
            tried = 0 if self.done[n] else self.tried[n].get(key, 0)
            if not tried:
                continue
            row = logits[self.envs[n]]
            ruled = (tried & self._bits) != 0
            allowed = row > -1e8  # the action mask's -1e9: moves into buildings or out of the field
            if bool((allowed & ~ruled).any()):
                if bool(ruled[row.argmax()]):
                    self.overrides[n] += 1
                row.masked_fill_(ruled, float("-inf"))
            else:  # every allowed action tried from here: start this pose's record again
                self.tried[n][key] = 0

    def record(self, actions: torch.Tensor, inspected: torch.Tensor, ended: torch.Tensor) -> None:
        """Note each greedy env's action at its pose; forget the record of an env that inspected a cell, and
        stop following an env whose first episode `ended`."""
        acts, progress = actions[self.envs].tolist(), (inspected[self.envs] >= 0).tolist()
        self.done |= ended[self.envs].cpu().numpy()
        for n, (key, a, new_cell) in enumerate(zip(self._keys, acts, progress)):
            if new_cell or self.done[n]:
                self.tried[n].clear()
            else:
                self.tried[n][key] = self.tried[n].get(key, 0) | (1 << a)

    def per_env(self, n_envs: int) -> np.ndarray:
        """`overrides` as an `(n_envs,)` array (0 for the envs the rule does not follow)."""
        out = np.zeros(n_envs, np.int64)
        out[self.envs.cpu().numpy()] = self.overrides
        return out


@dataclass
class Flights:
    """What `fly` recorded, per env `e` (on the CPU)."""

    poses: np.ndarray
    """int32 `(T + 1, E, 4)`: each env's start pose, then the pose after each step; rows past an env's first
    episode belong to its next one (cut with `steps`)."""
    cells: np.ndarray
    """int32 `(T, E)`: the cell each step inspected, -1 for none (indices into the env's own city)."""
    final: np.ndarray
    """float `(E, len(FINAL_STATS))`: each first episode's final statistics."""
    steps: np.ndarray
    """int `(E,)`: the length of each first episode."""
    loop_breaks: np.ndarray | None = None
    """int `(E,)`: steps where `LoopBreaker` changed a greedy env's action in its first episode (0 for sampled
    envs; None when the rule was off)."""

    def route(self, e: int) -> np.ndarray:
        """Voxel poses `(steps + 1, 4)` of episode `e`."""
        return self.poses[: self.steps[e] + 1, e]

    def inspected_step(self, e: int, n_cells: int) -> np.ndarray:
        """Per cell, the route row at which episode `e` inspected it, -1 if never."""
        cells = self.cells[: self.steps[e], e]
        t = np.flatnonzero(cells >= 0)
        out = np.full(n_cells, -1, dtype=np.int64)
        out[cells[t]] = t + 1  # step t's action leads to route row t + 1
        return out


NOISE_CHUNK = 256
"""Steps of Gumbel noise `fly` draws at once (one random call per chunk instead of one per step)."""
BAR_EVERY = 64
"""`fly` moves its progress bar every this many steps (a tqdm call per step would cost more than a step)."""


def fly(agent: Agent, env: InspectionEnv, stochastic: bool | torch.Tensor = False, progress: bool = False,
        desc: str = "flight steps", bf16: bool = False, bar: tqdm | None = None, break_loops: bool | torch.Tensor = True) -> Flights:
    """Fly every env of `env` (one city or a pool) through its first episode with `agent`: one network call
    and one kernel launch per step for all envs, until the last first episode ends.

    `stochastic`: sample the actions of every env (True), of none (False: the most likely action), or of
    the envs where a bool `(E,)` tensor is True. Actions come from `agent.logits` (the checkpoint's action
    mask applies) and are sampled by Gumbel-max with noise drawn `NOISE_CHUNK` steps at a time from torch's
    generator. `bf16`: the network in bfloat16 autocast, as training's rollout may run it; off by default,
    since a flight's batch (a few envs to a few hundred) is too small for it to pay (README). The kernel
    writes poses and inspected cells straight into the recording; the progress bar counts steps against
    the step budget (its ETA is the worst case: every flight to its budget) and shows the flights done.
    `bar`: a tqdm bar of the caller's to advance instead (left open; the suite's spans all its groups).
    `break_loops`: the greedy envs fly with `LoopBreaker`'s no-repeat rule (True), none does (False: the plain
    most likely action), or those where a bool `(E,)` tensor is True."""
    from tqdm import tqdm

    E, T, device = env.num_envs, env.max_steps, env.device
    n_actions = len(ACTIONS)
    poses = torch.zeros((T + 1, E, 4), dtype=torch.int32, device=device)
    poses[0] = torch.from_numpy(env.start_poses)
    cells = torch.full((T, E), -1, dtype=torch.int32, device=device)
    final = torch.zeros((E, len(FINAL_STATS)), device=device)
    steps = torch.zeros(E, dtype=torch.long, device=device)
    finished = torch.zeros(E, dtype=torch.bool, device=device)
    if isinstance(stochastic, torch.Tensor):
        sample = stochastic.to(device=device, dtype=torch.float32)[None, :, None]  # 0: greedy env, 1: sampled
        sampling = bool(sample.any())
    else:
        sample, sampling = None, bool(stochastic)
    noise = torch.empty((NOISE_CHUNK, E, n_actions), device=device)
    greedy = torch.full((E,), not sampling) if sample is None else sample[0, :, 0].cpu() == 0
    greedy &= break_loops.cpu().bool() if isinstance(break_loops, torch.Tensor) else bool(break_loops)
    breaker = LoopBreaker(torch.nonzero(greedy).flatten(), n_actions) if bool(greedy.any()) else None
    own = env.outputs
    own_bar = bar is None
    if own_bar:
        bar = tqdm(total=T, desc=desc, unit="step", disable=not progress, dynamic_ncols=True, leave=False)
    bar.set_postfix_str(f"0/{E} flights done", refresh=False)
    shown = 0  # steps passed to the bar
    # torch threads as training chooses them: the cores other processes leave free, or --threads
    tuner = ThreadTuner(probe_s=0) if torch.device(device).type == "cpu" else None
    with torch.inference_mode(), autocast(device, True) if bf16 else contextlib.nullcontext():
        obs = env.reset()
        for t in range(T):
            if tuner:
                tuner.update()
            logits = agent.logits(obs)
            if sampling:
                k = t % NOISE_CHUNK
                if k == 0:  # Gumbel(0, 1) noise for the next chunk of steps
                    noise.uniform_().clamp_(min=1e-20).log_().neg_().log_().neg_()
                    if sample is not None:
                        noise.mul_(sample)
                logits = logits + noise[k]
            if breaker:
                breaker.rule_out(logits, poses[t])
            actions = logits.argmax(-1).to(torch.int32)
            out = env.step(actions, dataclasses.replace(own, pose=poses[t + 1], cell=cells[t]))
            ended = out.terminated | out.truncated
            if breaker:
                breaker.record(actions, cells[t], ended)
            if ended.any():
                done = ended & ~finished
                final[done] = out.final[done]
                steps[done] = t + 1
                finished |= done
                n_done = int(finished.sum())
                bar.set_postfix_str(f"{n_done}/{E} flights done", refresh=False)
                if n_done == E:
                    bar.update(t + 1 - shown)
                    break
            if (t + 1) % BAR_EVERY == 0:
                bar.update(BAR_EVERY)
                shown += BAR_EVERY
    if own_bar:
        bar.close()
    return Flights(poses.cpu().numpy(), cells.cpu().numpy(), final.cpu().numpy(), steps.cpu().numpy(),
                   breaker.per_env(E) if breaker else None)


def _path_summary(eps: list[dict]) -> dict | None:
    paths = [ep["path_length_m"] for ep in eps]
    return {"mean": float(np.mean(paths)), "shortest": min(paths), "longest": max(paths)} if paths else None


def evaluate(checkpoint: str | Path, city: str | Path | City, episodes: int = 10, out: str | Path = "out/eval", *,
             stochastic: bool = False, device: str = "cpu", steps_per_cell: int | None = EnvConfig.steps_per_cell,
             building_order: str | Path | list[int] | None = None, export: bool = True,
             export_pictures: bool = True, progress: bool = True, seed: int | None = None,
             mission: str | None = None, origin_lonlat: tuple[float, float] | None = None,
             force_mission: bool = False, mission_safety_radius_m: float | None = None,
             mission_min_altitude_m: float | None = None, break_loops: bool = True, log=print) -> dict:
    """Fly `episodes` drones with the checkpoint's policy over `city`; write route_XX.csv, summary.json
    and (with `export`) coverage_XX/ into `out`; return the summary. Taichi must be started.

    `steps_per_cell`: the episode budget (None: the checkpoint's); `building_order`: a file or a list;
    `seed`: seeds torch first (the sampled actions), as `ppo_taichi.py --eval --seed` does; None leaves it.
    `mission`: also write each complete flight as a mission file of that format (plan, wpl, kml, litchi)
    through `taichi_city.mission` with its safety check; a flight that fails the check is noted in the
    summary instead (the policy flies the paper's 0.5-2.5 m standoff, closer than the check allows);
    `mission_safety_radius_m` / `mission_min_altitude_m`: the check's limits (`SafetyLimits.planned`).
    `break_loops`: greedy flights take `LoopBreaker`'s no-repeat rule (off: the plain most likely action).
    Raises `CheckpointError` (checkpoint), `CityError` (city), `ManifestError` (order file) or
    `EvaluationError` (a checkpoint that does not fit the city).
    """
    from ..routes import write_route_csv

    if seed is not None:
        torch.manual_seed(seed)
    if not stochastic and episodes > 1:  # the policy, the env and the start are deterministic
        log(f"greedy flights of one city are all the same: flying 1, not {episodes} (--stochastic samples {episodes})")
        episodes = 1
    limits = mission_limits(mission_safety_radius_m, mission_min_altitude_m) if mission else None  # before flying
    agent, cfg = load_policy(checkpoint, device, steps_per_cell)
    city_obj = city if isinstance(city, City) else load_city(city)
    if mission:  # the geo-reference before flying: a city without one is refused at once
        from ..geo import GeoError
        from ..mission import MissionError, city_frame

        try:
            city_frame(city_obj, origin_lonlat)
        except (GeoError, MissionError) as e:
            raise EvaluationError(str(e)) from None
    order = building_order if isinstance(building_order, list) or building_order is None else load_building_order(building_order)
    try:
        env = InspectionEnv(city_obj, episodes, cfg=cfg, device=device, building_order=order)
    except ValueError as e:  # a building order of another city
        raise EvaluationError(f"cannot fly {city_obj.name!r}: {e}") from None
    if env.obs_dim != agent.obs_dim:
        raise EvaluationError(f"checkpoint {checkpoint} expects {agent.obs_dim} observation floats, the env gives {env.obs_dim}")
    flights = fly(agent, env, stochastic, progress, break_loops=break_loops)
    policy = "stochastic" if stochastic else "greedy" if break_loops else "argmax"
    records = camera_record(city_obj, cfg, order, flights, episodes, device) if cfg.inspection == "camera" else None
    steps_of = [records[e][0] if records else flights.inspected_step(e, env.n_cells) for e in range(episodes)]

    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    eps = []
    for e in range(episodes):
        route = out_dir / f"route_{e:02d}.csv"
        write_route_csv(route, flights.route(e), city=city_obj, headings=cfg.headings)
        f = flights.final[e]
        eps.append({"episode": e, "success": bool(f[STAT["success"]]), "coverage": float(f[STAT["coverage"]]),
                    "path_length_m": float(f[STAT["path_length_m"]]), "steps": int(f[STAT["steps"]]),
                    "collisions": int(f[STAT["collisions"]]), "return": float(f[STAT["return"]]),
                    "inspected_cells": int((steps_of[e] >= 0).sum()), "route": route.name})
        if flights.loop_breaks is not None:
            eps[-1]["loop_breaks"] = int(flights.loop_breaks[e])
    if export:
        from ..export import export_coverage

        from tqdm import tqdm

        for e in tqdm(range(episodes), desc="coverage exports", unit="flight", disable=not progress or episodes < 2,
                      dynamic_ncols=True, leave=False):
            step = steps_of[e]
            folder = out_dir / f"coverage_{e:02d}"
            quality = dict(quality=records[e][1], required_gsd_mm=cfg.camera.required_gsd_mm) if records else {}
            export_coverage(folder, city_obj, step >= 0, flights.route(e), cells=city_obj.cells, grid=city_obj.grid,
                            inspected_step=step, renderer="auto" if export_pictures else "none", log=lambda *a: None,
                            headings=cfg.headings, **quality)
            eps[e]["export"] = folder.name
        from ..report import ReportRoute, write_report  # report.html: every flight on one page (taichi_city.report)

        write_report(out_dir / "report.html", city_obj, [
            ReportRoute(f"episode {e}", flights.route(e), steps_of[e], eps[e]["collisions"],
                        {"policy": policy, "success": eps[e]["success"]}, headings=cfg.headings)
            for e in range(episodes)], title=f"PPO evaluation: {city_obj.name}")

    if mission:
        write_missions(out_dir, city_obj, flights, eps, mission, origin_lonlat, cfg, force_mission, log, limits)

    ok = [ep for ep in eps if ep["success"]]
    summary = {
        "checkpoint": str(checkpoint), "city": str(city) if not isinstance(city, City) else city.name,
        "city_name": city_obj.name, "city_hash": city_obj.content_hash,
        "policy": policy, "headings": cfg.headings, "building_order": order, "max_steps": env.max_steps,
        "n_cells": env.n_cells, "episodes": eps, "successes": len(ok),
        "mean_coverage": float(np.mean([ep["coverage"] for ep in eps])),
        "path_length_m": _path_summary(eps), "successful_path_length_m": _path_summary(ok),
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    p = summary["path_length_m"]
    breaks = sum(ep.get("loop_breaks", 0) for ep in eps)
    log(f"{len(ok)}/{episodes} episodes at 100% coverage; mean coverage {summary['mean_coverage']:.4f}; path "
        f"mean {p['mean']:.0f} m, shortest {p['shortest']:.0f} m, longest {p['longest']:.0f} m"
        + (f"; the no-repeat rule changed {breaks} of the policy's choices" if breaks else "") + f" -> {out_dir}")
    return summary


def camera_record(city: City, cfg: EnvConfig, order: list[int] | None, flights: Flights, episodes: int,
                  device: str = "cpu") -> list[tuple[np.ndarray, dict[str, np.ndarray]]]:
    """Per flight `e < episodes` under the camera rule: the route row each cell was inspected at (-1 never) and
    its `InspectionEnv.cell_quality` record, from one replay of the flight's actions in a one-env camera env
    of the same config and building order (module docstring)."""
    from ..routes import poses_to_actions

    replay = InspectionEnv(city, 1, cfg=cfg, device=device, building_order=order, quality=True)
    out = []
    for e in range(episodes):
        step = replay.replay_steps(poses_to_actions(city, flights.route(e), headings=cfg.headings))
        out.append((step, replay.cell_quality(0)))
    return out


def mission_limits(safety_radius_m: float | None = None, min_altitude_m: float | None = None):
    """`SafetyLimits.planned` for the evaluation's missions; `EvaluationError` naming the option when invalid."""
    from ..safety import LimitError, SafetyLimits

    try:
        return SafetyLimits.planned(safety_radius_m, min_altitude_m)
    except LimitError as e:
        raise EvaluationError(str(e).replace("--drone-radius", "--safety-radius")) from None


def write_missions(out_dir: Path, city: City, flights: Flights, eps: list[dict], fmt: str,
                   origin_lonlat: tuple[float, float] | None, cfg: EnvConfig, force: bool = False, log=print,
                   limits=None) -> None:
    """Each complete flight as `mission_XX.<fmt>` (safety-checked with `limits`, a `SafetyLimits`; None: the
    defaults); the outcome goes into `eps[e]["mission"]`, a file that cannot be written as a one-line note."""
    from ..geo import GeoError
    from ..mission import SUFFIX, MissionError, city_frame, export_route_mission
    from ..safety import SafetyError

    try:
        frame = city_frame(city, origin_lonlat)
    except (GeoError, MissionError) as e:
        raise EvaluationError(str(e)) from None
    for e, ep in enumerate(eps):
        if not ep["success"]:
            ep["mission"] = "not written: the flight did not inspect every cell"
            continue
        try:
            result = export_route_mission(city, flights.route(e), out_dir / f"mission_{e:02d}{SUFFIX[fmt]}", fmt,
                                          frame, limits, cfg=cfg, force=force, force_option="--force")
            ep["mission"] = [str(p.name) for p in result.paths]
        except OSError as err:
            ep["mission"] = f"not written: cannot write {err.filename or out_dir} ({err.strerror or err})"
            log(f"episode {e}: mission {ep['mission']}")
        except (SafetyError, MissionError) as err:
            ep["mission"] = f"not written: {err}"
            log(f"episode {e}: mission not written: {err}")
