"""Checkpoints and run folders that survive crashes, kills, full disks and hostile files.

- `save_checkpoint` writes a uniquely named temporary file beside the checkpoint, flushes and fsyncs it,
  renames it over the checkpoint and fsyncs the folder: a reader (or a resume after `kill -9` or a power
  cut) finds the old checkpoint or the new one, never a mix. A failed write (disk full, file too large,
  permission) does not stop training: the temporary file is removed, the last good checkpoint is kept,
  one line says which file and why, and the call returns False.
- `load_checkpoint` loads with `weights_only=True` (no code runs from the file) and turns every way a
  file can be wrong (missing, a folder, empty, truncated, random bytes, pickled objects, the wrong
  structure, an observation layout other than the run's) into one `CheckpointError` line.
- `claim_run_dir` makes a run folder whose name is unique even for runs started in the same
  microsecond (a sweep), claimed with `os.mkdir`, which fails if another process got there first.
- Every string read from a checkpoint is untrusted: a stored run name must be one safe folder name, so
  `--resume` can never write outside `--runs-dir`.
- `resume_state` / `restore_resume_state` carry what an exact resume needs beyond the weights and the
  optimiser: the torch, numpy and `random` generator states, the envs' Taichi state, the next
  observation and the curriculum's success record, so a resumed run continues exactly as an
  uninterrupted one with the same seed (at an iteration boundary).

The dict format is that of every earlier checkpoint (`agent`, `optimizer`, `global_step`, `iteration`,
`stage`, `args`, `env_config`, `obs_layout`, `obs_dim`, `n_actions`), with an optional `resume` entry.
"""

from __future__ import annotations

import dataclasses
import io
import os
import random
import re
import secrets
import sys
import time
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..config import EnvConfig, RewardScales, observation_layout

REQUIRED = {"agent": dict, "optimizer": dict, "global_step": int, "iteration": int, "stage": int,
            "args": dict, "env_config": dict, "obs_layout": list}
"""Top-level entries every checkpoint has, with their types."""

SAFE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9._-]{0,199}")
"""A run or experiment name: one folder name, no separators, not hidden, not `.` or `..`."""


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message is one line naming the file and the fault."""


def _say(message: str) -> None:
    """One line on stderr, above a tqdm progress bar if one is showing."""
    try:
        from tqdm import tqdm

        tqdm.write(message, file=sys.stderr)
    except ImportError:  # pragma: no cover - tqdm is a dependency
        print(message, file=sys.stderr, flush=True)


def _reason(e: BaseException) -> str:
    if isinstance(e, OSError) and e.strerror:
        return e.strerror + (f" (errno {e.errno})" if e.errno else "")
    return str(e).splitlines()[0][:200] if str(e) else type(e).__name__


# ------------------------------------------------------------------------------------------ layout


def layout_of(cfg: EnvConfig) -> list[list]:
    """The observation layout as plain data (kept in checkpoints and compared on load)."""
    return [[name, s.start, s.stop] for name, s, _ in observation_layout(cfg)] + [
        ["preset", cfg.obs_preset], ["rays", list(cfg.ray_azimuths_deg), list(cfg.ray_elevations_deg),
                                     cfg.ray_range]]


def env_config_from_dict(d: Mapping[str, Any], path: str | Path = "checkpoint") -> EnvConfig:
    """The `EnvConfig` stored in a checkpoint (as `dataclasses.asdict` wrote it); CheckpointError if it
    is not one."""
    try:
        d = dict(d)
        d["rewards"] = RewardScales(**d["rewards"])
        for k in ("ray_azimuths_deg", "ray_elevations_deg"):
            d[k] = tuple(float(v) for v in d[k])
        return EnvConfig(**d)
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"checkpoint {path}: env_config: not an environment configuration ({_reason(e)})") from None


# ------------------------------------------------------------------------------------------ saving


def checkpoint_dict(agent: torch.nn.Module, optimizer: torch.optim.Optimizer, args: Any, cfg: EnvConfig,
                    global_step: int, iteration: int, stage: int, resume: dict | None = None) -> dict:
    """The checkpoint's entries (`args` a dataclass); `resume` from `resume_state`, for an exact resume."""
    from ..env import ACTIONS

    state = {
        "agent": agent.state_dict(),
        "optimizer": optimizer.state_dict(),
        "global_step": int(global_step),
        "iteration": int(iteration),
        "stage": int(stage),
        "args": dataclasses.asdict(args),
        "env_config": dataclasses.asdict(cfg),
        "obs_layout": layout_of(cfg),
        "obs_dim": agent.actor[0].in_features,
        "n_actions": len(ACTIONS),
    }
    if resume is not None:
        state["resume"] = resume
    return state


def save_checkpoint(path: str | Path, state: dict, say: Callable[[str], None] = _say) -> bool:
    """Write `state` to `path` atomically and durably. Returns True when written; on an OS error (disk
    full, file too large, permission, ...) removes the temporary file, leaves any earlier checkpoint at
    `path` as it was, says so in one line with the path and the reason, and returns False."""
    path = Path(path)
    buf = io.BytesIO()
    torch.save(state, buf)  # serialise first: a write error is then a plain OSError with its errno
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = _make_temp(path)
        with os.fdopen(fd, "wb") as f:
            f.write(buf.getbuffer())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        tmp = None
        _fsync_dir(path.parent)
        return True
    except OSError as e:
        kept = f"the last good checkpoint {path} is kept" if path.is_file() else "there is no earlier checkpoint"
        say(f"warning: checkpoint not written: {path}: {_reason(e)}; training goes on and {kept}")
        return False
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass


def _make_temp(path: Path) -> tuple[int, str]:
    """A new temporary file beside `path`, unique across processes (pid and a random part, O_EXCL)."""
    while True:
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644), str(tmp)
        except FileExistsError:
            continue


def _fsync_dir(folder: Path) -> None:
    """Make the rename durable; best effort (some file systems cannot fsync a folder)."""
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def remove_stale_temps(folder: str | Path) -> list[Path]:
    """Remove temporary checkpoint files left in `folder` by processes that no longer run (a `kill -9`
    in the middle of a write); returns the removed paths."""
    removed = []
    for tmp in Path(folder).glob(".*.tmp"):
        m = re.fullmatch(r"\..+\.(\d+)\.[0-9a-f]{8}\.tmp", tmp.name)
        if not m or int(m.group(1)) == os.getpid():
            continue
        try:
            os.kill(int(m.group(1)), 0)
            continue  # that process still runs (and may be writing)
        except ProcessLookupError:
            pass
        except (PermissionError, OverflowError):
            continue
        try:
            tmp.unlink()
            removed.append(tmp)
        except OSError:
            pass
    return removed


# ------------------------------------------------------------------------------------------ loading


def load_checkpoint(path: str | Path, cfg: EnvConfig | None = None) -> dict:
    """Load a checkpoint with `weights_only=True` and check its structure; with `cfg`, refuse one whose
    observation layout or heading count differs from `cfg`'s. Raises CheckpointError (one line) for any bad file."""
    p = Path(path)
    if p.is_dir():
        raise CheckpointError(f"checkpoint {path} is a folder, not a checkpoint file (give the .pt file in it)")
    try:
        size = p.stat().st_size
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {path} does not exist") from None
    except OSError as e:
        raise CheckpointError(f"checkpoint {path}: cannot read it ({_reason(e)})") from None
    if size == 0:
        raise CheckpointError(f"checkpoint {path} is empty (0 bytes): an interrupted copy? Use another checkpoint")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # e.g. the pickle protocol notice
            ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # every failure of an untrusted file is one message
        text = str(e)
        what = re.search(r"GLOBAL ([\w.]+)", text)  # "Unsupported global: GLOBAL x" / "unsupported GLOBAL x"
        if what:
            raise CheckpointError(f"refusing checkpoint {path}: it holds Python objects ({what.group(1)}), not only "
                                  "tensors and plain data; nothing from it was run") from None
        if "zip archive" in text or isinstance(e, EOFError):
            raise CheckpointError(f"checkpoint {path} is truncated or corrupt ({size} bytes; not a complete "
                                  "torch.save archive)") from None
        if isinstance(e, OSError):
            raise CheckpointError(f"checkpoint {path}: cannot read it ({_reason(e)})") from None
        raise CheckpointError(f"checkpoint {path} is not a PyTorch checkpoint ({size} bytes of something else)") from None
    check_structure(ckpt, path)
    theirs = (ckpt["env_config"] or {}).get("headings", 4)  # checkpoints before headings flew 4
    if cfg is not None and theirs != cfg.headings:
        raise CheckpointError(f"refusing checkpoint {path}: it was trained with {theirs} headings and this run has "
                              f"{cfg.headings} (the same observation layout means other moves); pass --headings {theirs}")
    if cfg is not None and ckpt["obs_layout"] != layout_of(cfg):
        raise CheckpointError(
            f"refusing checkpoint {path}: its observation layout {ckpt['obs_layout']} does not match this "
            f"env config's {layout_of(cfg)}; train a new model or use the checkpoint's ray/preset settings"
        )
    return ckpt


def check_structure(ckpt: object, path: str | Path) -> None:
    """The entries a checkpoint must have, their types, and networks whose shapes fit their stored sizes."""
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"checkpoint {path}: not a training checkpoint (holds a {type(ckpt).__name__}, "
                              "not a dict)")
    for key, kind in REQUIRED.items():
        if key not in ckpt:
            raise CheckpointError(f"checkpoint {path}: not a training checkpoint of this project (no {key!r})")
        value = ckpt[key]
        if not isinstance(value, kind) or (kind is int and (isinstance(value, bool) or value < 0)):
            raise CheckpointError(f"checkpoint {path}: {key}: must be a {'non-negative integer' if kind is int else kind.__name__}, "
                                  f"got {value!r:.60}")
    if not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in ckpt["agent"].items()):
        raise CheckpointError(f"checkpoint {path}: agent: must map parameter names to tensors")
    hidden, layers = ckpt["args"].get("hidden"), ckpt["args"].get("layers")
    if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in (hidden, layers)) or not hidden:
        raise CheckpointError(f"checkpoint {path}: args.hidden / args.layers: must be positive / non-negative "
                              f"integers, got {hidden!r:.40} / {layers!r:.40}")
    agent = ckpt["agent"]
    first = agent.get("actor.0.weight")
    if first is None or first.ndim != 2:
        raise CheckpointError(f"checkpoint {path}: agent: no actor input layer (actor.0.weight)")
    from ..env import ACTIONS
    from .agent import Agent

    with torch.device("meta"):  # the expected shapes, without allocating anything
        want = {k: tuple(v.shape) for k, v in Agent(first.shape[1], len(ACTIONS), hidden, layers).state_dict().items()}
    got = {k: tuple(v.shape) for k, v in agent.items()}
    if got != want:
        diff = sorted(set(got.items()) ^ set(want.items()))[:2]
        raise CheckpointError(f"checkpoint {path}: agent: the networks do not match {layers} layers of {hidden} "
                              f"units and {len(ACTIONS)} actions (first differences {diff})")
    env_config_from_dict(ckpt["env_config"], path)


def safe_name(name: object) -> bool:
    """Whether `name` is one safe folder name (letters, digits, `._-`, not starting with a dot)."""
    return isinstance(name, str) and SAFE_NAME.fullmatch(name) is not None


def run_name_of(ckpt: dict, path: str | Path) -> str:
    """The run name stored in a checkpoint, refused unless it is one safe folder name (a stored
    `../../x` or `/tmp/x` must not send a resumed run's files outside the runs folder)."""
    name = ckpt["args"].get("run_name")
    if not safe_name(name):
        raise CheckpointError(f"refusing checkpoint {path}: its run name {name!r:.80} is not a single folder name "
                              "(letters, digits, . _ -); it would put the resumed run outside --runs-dir")
    return name


# ------------------------------------------------------------------------------------------ run folders


def sanitise(text: str) -> str:
    """`text` as part of a folder name: unsafe characters become `_`."""
    out = re.sub(r"[^A-Za-z0-9._-]", "_", text).lstrip(".") or "run"
    return out[:80]


def claim_run_dir(runs_dir: str | Path, prefix: str) -> Path:
    """Create and return `runs_dir/{prefix}__{time}`, a name no other run has: UTC time to the
    microsecond plus a random suffix, claimed with `os.mkdir` (which fails when it exists, so two runs
    never share a folder; on a collision a new suffix is drawn)."""
    runs_dir = Path(runs_dir)
    runs_dir.mkdir(parents=True, exist_ok=True)
    for _ in range(100):
        now = time.time()
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(now)) + f".{int(now % 1 * 1e6):06d}"
        folder = runs_dir / f"{prefix}__{stamp}-{secrets.token_hex(2)}"
        try:
            folder.mkdir()
            return folder
        except FileExistsError:
            continue
    raise OSError(f"cannot claim a new run folder in {runs_dir}")  # pragma: no cover - 100 collisions


class StopRequest:
    """What SIGINT / SIGTERM do during training: the first asks for a stop at the end of the iteration (with its
    checkpoint); another one more than `repeat_s` later stops at once (KeyboardInterrupt). One within
    `repeat_s` is the same signal delivered twice (`timeout` signals the process, then its process group) and
    changes nothing."""

    def __init__(self, repeat_s: float = 1.0, clock: Callable[[], float] = time.monotonic):
        self.asked_at: float | None = None
        self.repeat_s, self.clock = repeat_s, clock

    def __call__(self, *_) -> None:
        now = self.clock()
        if self.asked_at is None:
            self.asked_at = now
        elif now - self.asked_at > self.repeat_s:
            raise KeyboardInterrupt

    @property
    def asked(self) -> bool:
        return self.asked_at is not None


class SafeWriter:
    """A TensorBoard `SummaryWriter` that a full disk does not stop: the first failed write is reported in
    one line and the run goes on without logs; every `retry_s` seconds a new event file is tried (the
    old writer's thread is dead), and a success is reported too. Calls pass through (`add_scalar`, ...)."""

    def __init__(self, log_dir: str | Path, retry_s: float = 10.0, say: Callable[[str], None] = _say, **kwargs: Any):
        self.log_dir, self.retry_s, self.say, self.kwargs = str(log_dir), retry_s, say, kwargs
        self.failures = 0  # times logging went from working to failing
        self._writer: Any = None
        self._failed_at: float | None = None
        _quiet_tensorboard_thread_errors()
        self._open()

    def _open(self) -> None:
        from torch.utils.tensorboard import SummaryWriter

        try:
            self._writer = SummaryWriter(self.log_dir, **self.kwargs)
        except Exception as e:  # noqa: BLE001 - any failure to log must not stop training
            self._fail(e)
            return
        if self._failed_at is not None:
            self.say(f"note: TensorBoard logs are written again in {self.log_dir} (a new event file)")
            self._failed_at = None

    def _fail(self, e: BaseException) -> None:
        if self._writer is not None:
            try:
                self._writer.close()
            except Exception:  # noqa: BLE001 - its thread already died of the same error
                pass
            self._writer = None
        if self._failed_at is None:
            self.failures += 1
            self.say(f"warning: TensorBoard logs not written: {self.log_dir}: {_reason(e)}; training goes on, "
                     f"retrying every {self.retry_s:g} s")
        self._failed_at = time.monotonic()

    def __getattr__(self, name: str) -> Callable[..., Any]:
        def call(*args: Any, **kwargs: Any) -> Any:
            if self._writer is None:
                if name == "close" or time.monotonic() - (self._failed_at or 0.0) < self.retry_s:
                    return None
                self._open()
                if self._writer is None:
                    return None
            try:
                return getattr(self._writer, name)(*args, **kwargs)
            except Exception as e:  # noqa: BLE001
                self._fail(e)
                return None

        return call


def _quiet_tensorboard_thread_errors() -> None:
    """TensorBoard's writer thread dies of an OSError (disk full) with a traceback on stderr, and its
    writer re-raises the error in the main thread, where `SafeWriter` reports it in one line: silence the
    thread's copy."""
    import threading

    try:
        from tensorboard.summary.writer.event_file_writer import _AsyncWriterThread
    except ImportError:  # pragma: no cover - another tensorboard layout: keep the default hook
        return
    previous = threading.excepthook
    if getattr(previous, "_taichi_city_quiet", False):
        return

    def hook(a: threading.ExceptHookArgs) -> None:
        if isinstance(a.thread, _AsyncWriterThread) and isinstance(a.exc_value, OSError):
            return
        previous(a)

    hook._taichi_city_quiet = True  # type: ignore[attr-defined]
    threading.excepthook = hook


def resume_run_dir(runs_dir: str | Path, ckpt: dict, path: str | Path) -> Path:
    """The folder a resumed run goes on in: `runs_dir/` + the checkpoint's (validated) run name. Removes
    temporary files that killed processes left there."""
    folder = Path(runs_dir) / run_name_of(ckpt, path)
    folder.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(folder)
    return folder


# ------------------------------------------------------------------------------------------ exact resume


def _env_parts(env: Any) -> list[Any]:
    """The InspectionEnvs of a `CityMix` (or of a single env)."""
    return [part[0] for part in env.parts] if hasattr(env, "parts") else [env]


def _env_fields(env: Any) -> dict[str, Any]:
    """The env's own Taichi fields with the env axis first (its per-drone state)."""
    import taichi as ti

    return {name: f for name, f in vars(env).items()
            if isinstance(f, ti.Field) and len(f.shape) >= 1 and f.shape[0] == env.num_envs}


def _numpy_shape(f: Any) -> tuple[int, ...]:
    """The shape of `f.to_numpy()`: the field's shape, then a vector's or matrix's own."""
    import taichi as ti

    if isinstance(f, ti.MatrixField):
        return tuple(f.shape) + ((f.n,) if f.ndim == 1 else (f.n, f.m))
    return tuple(f.shape)


def resume_state(env: Any, next_obs: torch.Tensor, success: Any = None) -> dict:
    """What an exact resume needs besides weights and optimiser, taken at an iteration boundary: the
    generator states, each env's per-drone Taichi state, the next rollout's first observation and the
    curriculum's success record (`StageSuccess`: `latest`, `episodes`)."""
    np_state = np.random.get_state()
    state = {
        "torch_rng": torch.get_rng_state(),
        "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() and torch.cuda.is_initialized() else [],
        "numpy_rng": [np_state[0], torch.from_numpy(np_state[1].copy()), *np_state[2:]],
        "python_rng": list(random.getstate()),
        "envs": [{name: torch.from_numpy(f.to_numpy()) for name, f in _env_fields(part).items()}
                 for part in _env_parts(env)],
        "next_obs": next_obs.detach().cpu().clone(),
    }
    if success is not None:
        state["success"] = {"latest": success.latest.detach().cpu().clone(),
                            "episodes": torch.as_tensor(success.episodes).detach().cpu().clone()}
    return state


def restore_resume_state(ckpt: dict, env: Any, next_obs: torch.Tensor, success: Any = None,
                         say: Callable[[str], None] = _say) -> bool:
    """Put back what `resume_state` saved (call it last, after the networks and envs are built: building
    them draws random numbers). Returns False, saying why in one line, when the checkpoint has no such
    state or it does not fit this run (other --num-envs, cities or rays): the drones then start new
    episodes and the run goes on, not exactly as an uninterrupted one."""
    state = ckpt.get("resume")
    if not isinstance(state, dict):
        say("note: the checkpoint has no env or generator state (an older checkpoint): the drones start new episodes")
        return False
    parts = _env_parts(env)
    envs = state.get("envs")
    fields = [_env_fields(part) for part in parts]
    fits = (isinstance(envs, list) and len(envs) == len(parts)
            and all(isinstance(saved, dict) and saved.keys() == have.keys()
                    and all(tuple(saved[k].shape) == _numpy_shape(have[k]) for k in have)
                    for saved, have in zip(envs, fields))
            and isinstance(state.get("next_obs"), torch.Tensor) and state["next_obs"].shape == next_obs.shape)
    if not fits:
        say("note: the checkpoint's env state is for other envs (--num-envs, cities or rays differ): the drones "
            "start new episodes, so this run does not continue exactly as the saved one would have")
        return False
    for saved, have in zip(envs, fields):
        for name, f in have.items():
            f.from_numpy(saved[name].numpy())
    next_obs.copy_(state["next_obs"])
    if success is not None and isinstance(state.get("success"), dict):
        s = state["success"]
        if tuple(s["latest"].shape) == tuple(success.latest.shape):
            success.latest.copy_(s["latest"])
            if isinstance(success.episodes, torch.Tensor):
                success.episodes.copy_(s["episodes"])
            else:
                success.episodes = type(success.episodes)(s["episodes"].item())
    torch.set_rng_state(state["torch_rng"])
    if state.get("cuda_rng") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda_rng"])
    kind, keys, pos, has_gauss, cached = state["numpy_rng"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    version, internal, gauss = state["python_rng"]
    random.setstate((version, tuple(internal), gauss))
    return True
