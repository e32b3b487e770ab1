"""Stable-Baselines3 `VecEnv` over the Gymnasium adapter (`taichi_city.gym`), for SB3's algorithms.

    from stable_baselines3 import PPO
    from taichi_city.sb3 import InspectionVecEnv
    PPO("MlpPolicy", InspectionVecEnv(16, "cities/curriculum/01_1_building.json")).learn(100_000)

SB3's conventions, as its `DummyVecEnv` + `Monitor` give them: `step` returns numpy `(obs, rewards,
dones, infos)` with one info dict per env; a finished env's returned observation is already its next
episode's first (the env resets in the same step), and its info holds
- `terminal_observation`: the observation of the state the action reached (what SB3 bootstraps from),
- `TimeLimit.truncated`: True when the episode hit `max_steps` rather than ending (success, out of range),
- `episode`: `{"r": return, "l": steps}` as `Monitor` writes it (SB3's logger shows `rollout/ep_rew_mean`
  and `ep_len_mean` from it), plus the other final statistics (`config.FINAL_STATS`) by name,
- `is_success`: whether every cell was inspected (SB3 logs `rollout/success_rate`).
Since the adapter reports `Monitor`'s statistics itself, `env_is_wrapped(Monitor)` is True (so
`evaluate_policy` reads them) and wrapping it in `VecMonitor` is not needed.

The drones are one batched Taichi env, not `num_envs` Python objects: `get_attr`, `set_attr` and
`env_method` act on the Gymnasium adapter (`.gym_env`, its `InspectionEnv` is `.gym_env.env`), the same
for every index.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import VecEnv

from .city import City
from .gym import InspectionVectorEnv


class InspectionVecEnv(VecEnv):
    """`num_envs` drones over `city` as an SB3 `VecEnv`; keywords as `taichi_city.gym.InspectionVectorEnv`
    (`device`, `building_order`, `config`, EnvConfig fields such as `obs_preset="body"`)."""

    def __init__(self, num_envs: int, city: str | Path | City, **kwargs: Any):
        if kwargs.get("array_type", "numpy") != "numpy":
            raise ValueError("InspectionVecEnv: SB3 takes numpy arrays; array_type cannot be changed")
        kwargs.pop("array_type", None)
        self.gym_env = InspectionVectorEnv(num_envs, city, array_type="numpy", **kwargs)
        super().__init__(num_envs, self.gym_env.single_observation_space, self.gym_env.single_action_space)
        self._actions: np.ndarray | None = None

    def reset(self) -> np.ndarray:
        seed = self._seeds[0]
        obs, _ = self.gym_env.reset(seed=seed)
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        if self._actions is None:
            raise RuntimeError("InspectionVecEnv: step_wait() called without step_async(actions)")
        obs, rewards, terminated, truncated, infos = self.gym_env.step(self._actions)
        self._actions = None
        dones = terminated | truncated
        env_infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if infos:
            stats = infos["final_info"]
            for i in np.flatnonzero(dones):
                episode = {name: stats[name][i].item() for name in stats if not name.startswith("_")}
                episode["r"], episode["l"] = episode["return"], int(episode["steps"])
                env_infos[i] = {
                    "terminal_observation": infos["final_obs"][i],
                    "TimeLimit.truncated": bool(truncated[i] and not terminated[i]),
                    "episode": episode,
                    "is_success": bool(episode["success"]),
                }
        return obs, rewards, dones, env_infos

    def close(self) -> None:
        self.gym_env.close()

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        return [getattr(self.gym_env, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        self._all(indices, "set_attr")
        setattr(self.gym_env, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        self._all(indices, "env_method")
        result = getattr(self.gym_env, method_name)(*method_args, **method_kwargs)
        return [result for _ in range(self.num_envs)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [wrapper_class is Monitor for _ in self._get_indices(indices)]

    def _all(self, indices, what: str) -> None:
        if indices is not None and sorted(self._get_indices(indices)) != list(range(self.num_envs)):
            raise ValueError(f"InspectionVecEnv.{what}: the drones share one batched env; "
                             f"it acts on all of them, not on indices {indices}")
