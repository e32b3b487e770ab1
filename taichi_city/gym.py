"""Gymnasium 1.x vector API over `InspectionEnv`; importing this module registers `taichi_city/Inspection-v0`.

    import gymnasium as gym, taichi_city.gym
    envs = gym.make_vec("taichi_city/Inspection-v0", num_envs=64, city="cities/paper60.json", obs_preset="body")

Every keyword besides `num_envs`, `city`, `device`, `array_type`, `building_order` and `config` is an
`EnvConfig` field (`steps_per_cell=3`, `target_method="B"`, `headings=8`, `rewards={"all_done": 2.0}`, ...). Only
`make_vec` builds it (`num_envs=1` for one drone): the env is batched, `gymnasium.make` has no entry point.

Autoreset: `AutoresetMode.SAME_STEP`, declared in `metadata["autoreset_mode"]`, because that is what the
Taichi kernel does: a finished env is reset inside the step that ends its episode, so the observation
returned for it is already its next episode's first. What the reset erased is where Gymnasium's same-step
convention (its `SyncVectorEnv(autoreset_mode=SAME_STEP)`) puts it, only on steps where an env finished:
- `infos["final_obs"]`, with the mask `infos["_final_obs"]`: the observation of the state the action
  reached. One array `(num_envs, obs_dim)` rather than `SyncVectorEnv`'s object array of rows, so that
  it is one tensor in torch mode and can be used vectorised
  (`np.where(infos["_final_obs"][:, None], infos["final_obs"], obs)`); `infos["final_obs"][i]` reads the
  same either way.
- `infos["final_info"]`, with the mask `infos["_final_info"]`: the finished episode's statistics
  (`config.FINAL_STATS`: success, coverage, path_length_m, steps, collisions, return, the return per
  reward term), one `(num_envs,)` array per name, each with its own `_name` mask.
Rows outside the masks are zeros with numpy arrays, and whatever the env's buffers held (earlier
episodes) with torch tensors.
Gymnasium's `wrappers.vector.RecordEpisodeStatistics` works on top (it reads the autoreset mode);
wrappers that refuse same-step envs (`VectorObservationWrapper`) refuse this one.

Arrays: `array_type="numpy"` (default) copies the env's tensors into fresh numpy arrays every step
(one copy of observations, rewards and dones per step; from CUDA the device-to-host transfer is that
copy), as Gymnasium expects returned data never to change afterwards. `array_type="torch"` returns the
env's own tensors on its device with no copy: they are overwritten by the next `step` or `reset`, so
keep what you need by writing it into your own storage (as a rollout buffer does) or cloning it.

Taichi: the first env created starts Taichi on `device` when nothing started it yet (Gymnasium's
`make_vec` is the entry point here); a Taichi already running on another arch is refused.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .city import City, load_city
from .config import ACTIONS, FINAL_STATS, EnvConfig, RewardScales
from .env import InspectionEnv
from .runtime import DEVICES, init_taichi

ENV_ID = "taichi_city/Inspection-v0"
ARRAY_TYPES = ("numpy", "torch")
CONFIG_OPTIONS = tuple(f.name for f in dataclasses.fields(EnvConfig))
OBS_BOUND = 1.0
"""Every observation slot of both presets lies in [-1, 1] (`config.observation_layout`)."""


def start_taichi(device: str) -> None:
    """Start Taichi on `device` unless it runs already; refuse a running Taichi on another arch."""
    import taichi as ti
    from taichi.lang import impl

    if device not in DEVICES:
        raise ValueError(f"{ENV_ID}: device must be one of {DEVICES}, got {device!r}")
    if impl.get_runtime().prog is None:
        init_taichi(device)
        return
    arch = impl.current_cfg().arch
    if (arch == ti.cuda) != (device == "cuda"):
        raise ValueError(f"{ENV_ID}: device={device!r}, but Taichi already runs on {arch.name} "
                         f"(started by ti.init elsewhere in this process)")


def env_config(config: EnvConfig | None = None, **options: Any) -> EnvConfig:
    """`config` (default `EnvConfig()`) with `options` replacing its fields; unknown names are refused."""
    unknown = sorted(set(options) - set(CONFIG_OPTIONS))
    if unknown:
        raise TypeError(f"{ENV_ID}: unknown option(s) {', '.join(unknown)}; the EnvConfig options are "
                        f"{', '.join(CONFIG_OPTIONS)}")
    if isinstance(options.get("rewards"), dict):
        options["rewards"] = RewardScales(**options["rewards"])
    for name, value in options.items():
        if isinstance(value, list):  # JSON or CLI lists for the tuple fields (ray angles)
            options[name] = tuple(value)
    return dataclasses.replace(config or EnvConfig(), **options)


class InspectionVectorEnv(VectorEnv):
    """`num_envs` drones over one city as a Gymnasium `VectorEnv`; the contract is the module docstring.

    `city`: a city file or a `City`. `device`: "cpu" or "cuda" (Taichi and the env's tensors).
    `array_type`: "numpy" (fresh arrays, one copy per step) or "torch" (the env's own tensors, no copy).
    `building_order`: building ids in the order to inspect them (paper 4.3), None for nearest first.
    `config` and `**options`: the `EnvConfig`, options replacing its fields.
    The `InspectionEnv` is `.env` (poses, inspected cells: `env.outputs.pose`, `env.outputs.cell`).
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int = 1,
        city: str | Path | City | None = None,
        *,
        device: str = "cpu",
        array_type: str = "numpy",
        building_order: list[int] | None = None,
        config: EnvConfig | None = None,
        **options: Any,
    ):
        if city is None:
            raise TypeError(f"{ENV_ID} needs city=PATH, a city file such as cities/paper60.json")
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"{ENV_ID}: num_envs must be a positive integer, got {num_envs!r}")
        if array_type not in ARRAY_TYPES:
            raise ValueError(f"{ENV_ID}: array_type must be one of {ARRAY_TYPES}, got {array_type!r}")
        cfg = env_config(config, **options)
        start_taichi(device)
        self.city = city if isinstance(city, City) else load_city(city)
        self.env = InspectionEnv(self.city, int(num_envs), cfg, device=device, building_order=building_order)
        self.cfg, self.num_envs, self.array_type = cfg, int(num_envs), array_type
        self.metadata = dict(self.metadata)
        self.single_observation_space = spaces.Box(-OBS_BOUND, OBS_BOUND, (self.env.obs_dim,), np.float32)
        self.single_action_space = spaces.Discrete(len(ACTIONS))
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._actions = torch.zeros(self.num_envs, dtype=torch.int32, device=self.env.device)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        """Restart every env from the city's start pose. The env has no randomness: `seed` only seeds
        `np_random`. Returns `(obs, {})`."""
        super().reset(seed=seed)
        if options:
            raise ValueError(f"{ENV_ID}: reset takes no options (every env restarts from the city's start "
                             f"pose), got {sorted(options)}")
        return self._out(self.env.reset()), {}

    def step(self, actions: np.ndarray | torch.Tensor | Sequence[int]) -> tuple[Any, Any, Any, Any, dict]:
        """One action per env (ints in [0, 8): `env.ACTIONS`), numpy, torch or a list.
        Returns `(obs, rewards, terminations, truncations, infos)`; see the module docstring."""
        out = self.env.step(self.actions_tensor(actions))
        obs, reward = self._out(out.obs), self._out(out.reward)
        terminated, truncated = self._out(out.terminated), self._out(out.truncated)
        done = terminated | truncated
        infos: dict[str, Any] = {}
        if done.any():
            infos = self._final_infos(out.final_obs, out.final, done)
        return obs, reward, terminated, truncated, infos

    def actions_tensor(self, actions: np.ndarray | torch.Tensor | Sequence[int]) -> torch.Tensor:
        """Check a batch of actions and copy it into the env's int32 action tensor (on its device)."""
        a = actions if isinstance(actions, torch.Tensor) else np.asarray(actions)
        n = len(ACTIONS)
        if tuple(a.shape) != (self.num_envs,):
            raise ValueError(f"{ENV_ID}: actions must have shape ({self.num_envs},), got {tuple(a.shape)}")
        integer = (not (a.dtype.is_floating_point or a.dtype.is_complex or a.dtype == torch.bool)
                   if isinstance(a, torch.Tensor) else np.issubdtype(a.dtype, np.integer))
        if not integer:
            raise TypeError(f"{ENV_ID}: actions must be integers in [0, {n}), got dtype {a.dtype}")
        bad = (a < 0) | (a >= n)
        if bool(bad.any()):
            raise ValueError(f"{ENV_ID}: actions must be in [0, {n}) ({', '.join(ACTIONS)}), got {a[bad][0].item()}")
        self._actions.copy_(a if isinstance(a, torch.Tensor) else torch.from_numpy(a))
        return self._actions

    # ------------------------------------------------------------------------------------ helpers

    def _out(self, t: torch.Tensor):
        """The env's tensor as returned: itself (torch) or a fresh numpy copy."""
        if self.array_type == "torch":
            return t
        a = t.numpy(force=True)  # a view of a CPU tensor, a copy of a CUDA one
        return a.copy() if t.device.type == "cpu" else a

    def _final_infos(self, final_obs: torch.Tensor, final: torch.Tensor, done) -> dict[str, Any]:
        if self.array_type == "torch":  # the env's own buffers, valid in the masked rows
            copy = torch.clone
        else:  # fresh arrays, zeros outside the masked rows (the columns are views of one array)
            copy = np.copy
            final_obs = np.where(done[:, None], final_obs.numpy(force=True), 0)
            final = np.where(done[:, None], final.numpy(force=True), 0)
        info: dict[str, Any] = {}
        for k, name in enumerate(FINAL_STATS):
            info[name], info[f"_{name}"] = final[:, k], copy(done)
        return {"final_obs": final_obs, "_final_obs": copy(done), "final_info": info, "_final_info": copy(done)}


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, vector_entry_point=f"{__name__}:InspectionVectorEnv")
