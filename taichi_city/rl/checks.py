"""Argument checks for `agents/ppo_taichi.py`, run before any work: each refusal is one `ArgsError` line
naming the argument and the rule it breaks.

`check_train_args` checks every training argument, the folders it will write, the cities and the
building order it will read, a checkpoint to resume or start from, and the memory the run will need
(estimated from the envs' sizes, before anything is allocated). `check_eval_args` does the same for
`--eval`, which flies the checkpoint's own observation (preset and rays) and refuses a conflicting one
given on the command line.
"""

from __future__ import annotations

import math
import os
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import MISSING, fields
from pathlib import Path
from typing import Any

from ..city import City, CityError, field_memory_bytes
from ..config import FINAL_STATS, REWARD_TERMS, EnvConfig, obs_dim
from .checkpoint import CheckpointError, env_config_from_dict, load_checkpoint, run_name_of, safe_name

MAX_SEED = 2**32 - 1
"""numpy's seeds are 32-bit (a process of a torchrun adds its rank)."""

MEMORY_HEADROOM = 0.9
"""Share of the available memory a run may plan to use (the rest: the runtime, the kernels, fragmentation)."""


class ArgsError(ValueError):
    """A command-line argument that breaks a rule; the message names the argument and the rule."""


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _finite(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


Rule = tuple[str, Callable[[Any], bool], str]

TRAIN_RULES: tuple[Rule, ...] = (
    ("num_envs", lambda v: _int(v) and v >= 1, "must be at least 1 (parallel drones)"),
    ("num_steps", lambda v: _int(v) and v >= 1, "must be at least 1 (steps per env per rollout)"),
    ("num_minibatches", lambda v: _int(v) and v >= 1, "must be at least 1"),
    ("update_epochs", lambda v: _int(v) and v >= 1, "must be at least 1"),
    ("checkpoint_every", lambda v: _int(v) and v >= 1, "must be at least 1 (iterations between checkpoints)"),
    ("total_timesteps", lambda v: _int(v) and v >= 0, "must be a positive number of env steps"),
    ("episodes", lambda v: _int(v) and v >= 1, "must be at least 1 (evaluation flights)"),
    ("hidden", lambda v: _int(v) and 1 <= v <= 65536, "must be between 1 and 65536 units"),
    ("layers", lambda v: _int(v) and 0 <= v <= 64, "must be between 0 and 64 hidden layers"),
    ("threads", lambda v: _int(v) and v >= 0, "must be 0 (torch's default) or more"),
    ("seed", lambda v: _int(v) and 0 <= v <= MAX_SEED, f"must be between 0 and {MAX_SEED}"),
    ("steps_per_cell", lambda v: _int(v) and v >= 1, "must be at least 1 (the episode step budget per facade cell)"),
    ("learning_rate", lambda v: _finite(v) and v > 0, "must be a positive finite number"),
    ("gamma", lambda v: _finite(v) and 0 <= v <= 1, "must be between 0 and 1"),
    ("gae_lambda", lambda v: _finite(v) and 0 <= v <= 1, "must be between 0 and 1"),
    ("clip_coef", lambda v: _finite(v) and v > 0, "must be a positive finite number"),
    ("ent_coef", lambda v: _finite(v) and v >= 0, "must be a finite number, 0 or more"),
    ("vf_coef", lambda v: _finite(v) and v >= 0, "must be a finite number, 0 or more"),
    ("max_grad_norm", lambda v: _finite(v) and v > 0, "must be a positive finite number"),
    # NaN passes on purpose: it is how the tests make the loss NaN to check the stop on a NaN loss
    ("reward_scale", lambda v: isinstance(v, (int, float)) and not v <= 0, "must be positive"),
    ("curriculum_threshold", lambda v: _finite(v) and 0 <= v <= 1, "must be a success rate between 0 and 1"),
    ("curriculum_min_episodes", lambda v: _int(v) and v >= 0, "must be 0 or more"),
    ("start_stage", lambda v: _int(v) and v >= 0, "must be 0 or more (a curriculum stage index)"),
    ("ray_azimuths_deg", lambda v: len(v) >= 1 and all(_finite(a) and -180 <= a <= 180 for a in v),
     "must be one or more finite angles between -180 and 180 degrees"),
    ("ray_elevations_deg", lambda v: len(v) >= 1 and all(_finite(a) and -90 <= a <= 90 for a in v),
     "must be one or more finite angles between -90 and 90 degrees"),
)
"""(argument, test, the rule in words) for every number of the training command line."""

EVAL_RULES: tuple[Rule, ...] = (
    ("episodes", lambda v: _int(v) and v >= 1, "must be at least 1 (evaluation flights)"),
    ("steps_per_cell", lambda v: _int(v) and v >= 1, "must be at least 1 (the episode step budget per facade cell)"),
    ("seed", lambda v: _int(v) and 0 <= v <= MAX_SEED, f"must be between 0 and {MAX_SEED}"),
    ("threads", lambda v: _int(v) and v >= 0, "must be 0 (torch's default) or more"),
)

EVAL_FROM_CHECKPOINT = ("obs_preset", "ray_azimuths_deg", "ray_elevations_deg", "headings")
"""Options `--eval` takes from the checkpoint's env config (they fix the observation the policy reads and its moves)."""


def check_device(args: Any) -> None:
    """`--device cuda` needs a GPU that torch can see (Taichi's own check comes later, in `init_taichi`)."""
    if getattr(args, "device", "cpu") == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise ArgsError("--device cuda: no CUDA GPU is visible here (torch.cuda.is_available() is False); "
                            "use --device cpu")


def _apply(args: Any, rules: Sequence[Rule]) -> None:
    for name, ok, rule in rules:
        if hasattr(args, name):
            value = getattr(args, name)
            try:
                good = ok(value)
            except TypeError:
                good = False
            if not good:
                raise ArgsError(f"{_flag(name)} {_show(value)}: {rule}")


def _show(value: object) -> str:
    if isinstance(value, (tuple, list)):
        return " ".join(map(str, value)) if value else "(none)"
    return str(value)


def given_options(argv: Sequence[str] | None = None) -> set[str]:
    """Field names of the options on the command line (`--obs-preset x`, `--obs-preset=x`, `--no-export`)."""
    argv = sys.argv[1:] if argv is None else argv
    names = set()
    for token in argv:
        if token.startswith("--") and len(token) > 2:
            name = token[2:].split("=", 1)[0].replace("-", "_")
            names.add(name)
            if name.startswith("no_"):
                names.add(name[3:])
    return names


def _default(args: Any, name: str) -> object:
    for f in fields(args):
        if f.name == name:
            return f.default if f.default is not MISSING else f.default_factory()  # type: ignore[misc]
    raise KeyError(name)


def was_given(args: Any, name: str, argv: Sequence[str] | None = None) -> bool:
    """Whether option `name` was given: it is on the command line, or its value is not the default."""
    return name in given_options(argv) or getattr(args, name) != _default(args, name)


# ------------------------------------------------------------------------------------------ files and folders


def check_writable_dir(flag: str, path: str | Path) -> None:
    """`path` is a folder this process can create files in, or can be created: probe with a temporary file
    in it or in its nearest existing parent (permission bits alone do not tell: read-only mounts, root)."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ArgsError(f"{flag} {path}: exists and is not a folder")
    probe = p
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        raise ArgsError(f"{flag} {path}: {probe} is a file, so the folder cannot be made")
    try:
        with tempfile.TemporaryFile(dir=probe):
            pass
    except OSError as e:
        raise ArgsError(f"{flag} {path}: cannot write in {probe} ({e.strerror or e})") from None


def check_building_order(flag: str, path: str | None, cities: Sequence[City]) -> list[int] | None:
    """Read `--building-order` and check it lists each building of every city once."""
    if path is None:
        return None
    from .curriculum import load_building_order

    try:
        order = load_building_order(path)
    except CityError as e:  # ManifestError: missing, not JSON, not a list of integers
        raise ArgsError(f"{flag} {e}") from None
    for city in cities:
        n = len(city.buildings)
        if sorted(order) != list(range(n)):
            raise ArgsError(f"{flag} {path}: must list each of the {n} buildings of {city.name!r} once (0..{n - 1}), "
                            f"got {len(order)} entries {_show(order[:8])}{' ...' if len(order) > 8 else ''}")
    return order


# ------------------------------------------------------------------------------------------ memory


def available_memory(device: str = "cpu") -> tuple[int, str]:
    """Bytes a new run can use, and where the figure comes from: free GPU memory on CUDA; otherwise
    MemAvailable, lowered to the cgroup's limit where one is set (a container)."""
    if device == "cuda":
        import torch

        if torch.cuda.is_available():
            free, _total = torch.cuda.mem_get_info()
            return int(free), "free on the GPU"
    avail, where = None, "available"
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                avail = int(line.split()[1]) * 1024
    except (OSError, ValueError):
        pass
    if avail is None:
        avail = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        used = int(Path("/sys/fs/cgroup/memory.current").read_text().strip())
        if limit != "max" and int(limit) - used < avail:
            avail, where = int(limit) - used, "left under this container's memory limit"
    except (OSError, ValueError):
        pass
    return max(avail, 0), where


def _cells(city: City) -> int:
    cells = getattr(city, "cells", None)
    if cells is None:  # pragma: no cover - older City without the shared facade cells
        from ..facades import build_facade_cells

        cells = build_facade_cells(city.voxelize(), city.cell)
    return int(cells.n)


def env_bytes_per_drone(city: City, cfg: EnvConfig) -> int:
    """Bytes of one drone's state in an `InspectionEnv` of `city`: its Taichi fields (one byte per facade
    cell for the inspected stamps, four per building for the cells left) and its step outputs."""
    d, f, r = obs_dim(cfg), len(FINAL_STATS), len(REWARD_TERMS)
    fields_b = 12 + 4 + _cells(city) + 4 * 11 + 4 * len(city.buildings) + 4 * r
    outputs_b = 4 * d + 4 + 1 + 1 + 4 * f + 16 + 4 + 4 * d
    return fields_b + outputs_b


def _voxel_bytes(city: City) -> int:
    """An env's memory that grows with the city's field (its voxel grids), from `city.field_memory_bytes`."""
    return field_memory_bytes(city.size, training=True) - field_memory_bytes((0, 0, 0), training=True)


def estimate_train_bytes(args: Any, stages: Sequence[Any], cfg: EnvConfig) -> int:
    """Peak bytes of a training run, per process: the runtime, the envs of its largest stage with their
    voxel grids, the rollout storage `(num_steps, num_envs, ...)`, the update's batch temporaries and
    activations, and a checkpoint's copy of the envs' state while it is written."""
    n = max(1, args.num_envs // max(1, getattr(args, "world_size", 1)))
    t, d, f = args.num_steps, obs_dim(cfg), len(FINAL_STATS)
    per_stage = []
    for stage in stages:
        cities = list(stage.cities)
        share = math.ceil(n / len(cities))
        drones = sum(share * env_bytes_per_drone(c, cfg) for c in cities)
        per_stage.append(3 * drones + sum(_voxel_bytes(c) for c in cities))  # x 3: the state, its copy, its file
    rollout = (t + 1) * n * 4 * d + t * n * 4 * d + t * n * (4 * 4 + 2 + 4 * f)
    update = t * n * (4 * 6 + 8) + t * n * 4 * f  # rewards, dones, advantages, returns, ..., episode sums
    minibatch = max(1, t * n // max(1, args.num_minibatches))
    activations = 2 * (n + minibatch) * 4 * (args.hidden * max(args.layers, 1) * 3 + d)
    return field_memory_bytes((0, 0, 0), training=True) + max(per_stage) + rollout + update + activations


def estimate_eval_bytes(episodes: int, city: City, cfg: EnvConfig) -> int:
    """Peak bytes of `--eval`: the runtime, the env of `episodes` drones and the recorded flights (poses
    and cells per step of the episode budget)."""
    max_steps = cfg.episode_steps(_cells(city))
    return (field_memory_bytes(city.size, training=True)
            + episodes * (env_bytes_per_drone(city, cfg) + (max_steps + 1) * (16 + 4)))


def check_memory(flag: str, value: int, needed: int, device: str) -> None:
    avail, where = available_memory(device)
    if needed > MEMORY_HEADROOM * avail:
        raise ArgsError(f"{flag} {value}: needs about {_gb(needed)} of memory, more than the {_gb(avail)} {where}; "
                        f"lower {flag}")


def _gb(n: float) -> str:
    return f"{n / 2**30:,.1f} GB" if n >= 2**27 else f"{n / 2**20:.0f} MB"


# ------------------------------------------------------------------------------------------ the checks


def _stages(args: Any, root: Path) -> list[Any]:
    """The curriculum's stages; none for cities drawn on the fly (`--curriculum drawn`)."""
    from .curriculum import DRAWN, load_manifest, one_city

    try:
        if args.city:
            return one_city(args.city)
        if args.curriculum == DRAWN:
            return []
        manifest = Path(args.curriculum)
        manifest = manifest if manifest.is_absolute() or manifest.exists() else root / manifest
        return load_manifest(manifest, (".", root))
    except CityError as e:  # CityError and ManifestError name the file and the field
        raise ArgsError(f"{'--city' if args.city else '--curriculum'} {e}") from None


def _env_config(args: Any) -> EnvConfig:
    return EnvConfig(steps_per_cell=args.steps_per_cell, ray_azimuths_deg=tuple(args.ray_azimuths_deg),
                     ray_elevations_deg=tuple(args.ray_elevations_deg), obs_preset=args.obs_preset,
                     headings=args.headings)


def check_train_args(args: Any, root: str | Path = ".", world_size: int = 1) -> list[Any]:
    """Check every training argument before any work; returns the curriculum's stages (loaded and
    validated). `root`: the folder manifest paths may be relative to (the repository root). Raises
    ArgsError, or CheckpointError for a bad `--resume` / `--init-from` checkpoint."""
    _apply(args, TRAIN_RULES)
    check_device(args)
    if args.total_timesteps == 0:
        raise ArgsError("--total-timesteps 0: nothing to train (give the number of env steps to train for)")
    if args.num_envs % world_size:
        raise ArgsError(f"--num-envs {args.num_envs}: must be divisible by the {world_size} processes")
    batch = args.num_envs * args.num_steps
    if batch % (args.num_minibatches * world_size):
        raise ArgsError(f"--num-minibatches {args.num_minibatches}: must divide the batch, --num-envs x --num-steps = "
                        f"{args.num_envs} x {args.num_steps} = {batch}" + (f", into equal parts for {world_size} processes"
                                                                           if world_size > 1 else ""))
    if not safe_name(args.exp_name):
        raise ArgsError(f"--exp-name {args.exp_name!r}: must be one folder name (letters, digits, . _ -), it is part "
                        "of the run folder's name")
    if args.resume and args.init_from:
        raise ArgsError("--init-from: not with --resume (a resumed run has its own networks); give one of them")
    check_writable_dir("--runs-dir", args.runs_dir)
    stages = _stages(args, Path(root))
    cfg = _env_config(args)
    n_stages = check_drawn_args(args, world_size) if not stages else len(stages)
    if args.resume:
        ckpt = load_checkpoint(args.resume, cfg)
        run_name_of(ckpt, args.resume)
        if ckpt["global_step"] >= args.total_timesteps:
            raise ArgsError(f"--total-timesteps {args.total_timesteps}: nothing to train, the checkpoint {args.resume} "
                            f"is at step {ckpt['global_step']:,} already; give a larger --total-timesteps to go on")
        check_same_mode(args, ckpt, drawn=not stages)
        if ckpt["stage"] >= n_stages:
            raise ArgsError(f"--resume {args.resume}: its stage {ckpt['stage']} is outside the curriculum's "
                            f"{n_stages} stages; resume with the curriculum it was trained on")
    else:
        if args.start_stage >= n_stages:
            raise ArgsError(f"--start-stage {args.start_stage}: must be a stage of the curriculum, 0 to {n_stages - 1}")
        if args.init_from:
            load_checkpoint(args.init_from, cfg)
    cities = [c for s in stages for c in s.cities]
    for s in stages:
        if len(s.cities) > args.num_envs // world_size:
            raise ArgsError(f"--num-envs {args.num_envs}: stage {s.name!r} splits the drones over {len(s.cities)} "
                            "cities, so it needs at least one drone per city")
    check_building_order("--building-order", args.building_order, cities)
    if stages:
        check_memory("--num-envs", args.num_envs, estimate_train_bytes(args, stages, cfg), args.device)
    return stages


def check_same_mode(args: Any, ckpt: dict, drawn: bool) -> None:
    """A resumed run goes on with the kind of curriculum (drawn cities or a manifest) and, for drawn cities, the
    pool it was saved with: otherwise its stage number would mean something else, or its pool be lost."""
    from .curriculum import DRAWN

    saved_args = ckpt.get("args") if isinstance(ckpt.get("args"), dict) else {}
    saved_drawn = isinstance(ckpt.get("drawn"), dict) or (not saved_args.get("city") and saved_args.get("curriculum") == DRAWN)
    if saved_drawn != drawn:
        was = "cities drawn on the fly (--curriculum drawn)" if saved_drawn else (
            f"--city {saved_args.get('city')}" if saved_args.get("city") else f"--curriculum {saved_args.get('curriculum')}")
        raise ArgsError(f"--resume {args.resume}: it was trained on {was}; resume it the same way (its stage number "
                        "means a stage of that curriculum)")
    if drawn and isinstance(ckpt.get("drawn"), dict):
        slots = len(ckpt["drawn"].get("slot_seed", []))
        if slots != args.pool_slots:
            raise ArgsError(f"--pool-slots {args.pool_slots}: the checkpoint {args.resume} flew a pool of {slots} cities; "
                            f"resume with --pool-slots {slots}")


def check_drawn_args(args: Any, world_size: int = 1) -> int:
    """The options of training on drawn cities (`--curriculum drawn`); returns the number of difficulty
    levels (the curriculum's stages)."""
    from ..citydist import RECIPES
    from .drawn import DrawSettings

    local = args.num_envs // max(1, world_size)
    if not (_int(args.pool_slots) and 1 <= args.pool_slots <= local):
        raise ArgsError(f"--pool-slots {args.pool_slots}: must be from 1 to the drones of a process ({local})")
    for name in ("refresh_every", "replace_per_refresh"):
        if not (_int(getattr(args, name)) and getattr(args, name) >= 0):
            raise ArgsError(f"--{name.replace('_', '-')} {getattr(args, name)}: must be 0 or more")
    if not (_finite(args.difficulty_max) and 0 <= args.difficulty_max <= 1):
        raise ArgsError(f"--difficulty-max {args.difficulty_max}: must be from 0 to 1")
    if not (_finite(args.difficulty_step) and 0 < args.difficulty_step <= 1):
        raise ArgsError(f"--difficulty-step {args.difficulty_step}: must be more than 0 and at most 1")
    if not (_finite(args.difficulty_review) and 0 <= args.difficulty_review < 1):
        raise ArgsError(f"--difficulty-review {args.difficulty_review}: must be a share from 0 to below 1 (at 1 no city "
                        "of the current level is ever drawn, so the level could never go up)")
    if not (_int(args.max_buildings) and 1 <= args.max_buildings <= 1000):
        raise ArgsError(f"--max-buildings {args.max_buildings}: must be from 1 to 1000")
    bad = sorted(set(args.recipes) - set(RECIPES))
    if bad or not args.recipes:
        raise ArgsError(f"--recipes: unknown {', '.join(bad) or '(none given)'}; choose from {', '.join(RECIPES)}")
    if args.building_order:
        raise ArgsError("--building-order: is for one city (--city); drawn cities take the nearest building next")
    return len(DrawSettings.of(args).levels())


def check_eval_args(args: Any, ckpt: dict | None = None, argv: Sequence[str] | None = None) -> dict:
    """Check the arguments of `--eval` before any work; returns the checkpoint (loaded from
    `--checkpoint` when not given). The observation comes from the checkpoint: `--obs-preset` or a ray
    option given on the command line with another value than the checkpoint's is refused."""
    if not args.checkpoint or not args.city:
        raise ArgsError("--eval needs --checkpoint PATH and --city FILE")
    _apply(args, EVAL_RULES)
    check_device(args)
    if ckpt is None:
        ckpt = load_checkpoint(args.checkpoint)
    stored = env_config_from_dict(ckpt["env_config"], args.checkpoint)
    for name in EVAL_FROM_CHECKPOINT:
        value, theirs = getattr(args, name), getattr(stored, name)
        if isinstance(theirs, tuple):
            value, theirs = tuple(float(v) for v in value), tuple(float(v) for v in theirs)
        if was_given(args, name, argv) and value != theirs:
            raise ArgsError(f"{_flag(name)} {_show(value)}: the checkpoint {args.checkpoint} was trained with "
                            f"{_show(theirs)}, and --eval flies the checkpoint's observation; leave {_flag(name)} out")
    check_writable_dir("--out", args.out)
    from .curriculum import one_city

    try:
        (stage,) = one_city(args.city)
    except CityError as e:
        raise ArgsError(f"--city {e}") from None
    city = stage.cities[0]
    check_building_order("--building-order", args.building_order, [city])
    import dataclasses

    cfg = dataclasses.replace(stored, steps_per_cell=args.steps_per_cell)
    check_memory("--episodes", args.episodes, estimate_eval_bytes(args.episodes, city, cfg), args.device)
    return ckpt


__all__ = ["ArgsError", "CheckpointError", "check_train_args", "check_eval_args", "given_options", "was_given",
           "estimate_train_bytes", "estimate_eval_bytes", "available_memory"]
