"""Stable-Baselines3's PPO on a taichi-city env, through the SB3 `VecEnv` adapter (`taichi_city.sb3`)."""

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import tyro
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecNormalize

from taichi_city.sb3 import InspectionVecEnv


@dataclass
class Args:
    city: str = "cities/curriculum/01_1_building.json"
    """city file"""
    total_timesteps: int = 100_000
    """env steps to train for"""
    num_envs: int = 16
    """parallel drones (one batched Taichi env)"""
    device: Literal["cpu", "cuda"] = "cpu"
    """where the env and the networks run"""
    obs_preset: Literal["paper", "body"] = "body"
    """observation layout (taichi_city.config.observation_layout)"""
    steps_per_cell: int = 5
    """episode step budget per facade cell (the env's truncation)"""
    n_steps: int = 128
    """steps per env per rollout (PPO's n_steps)"""
    hidden: int = 64
    """units per hidden layer of the policy and value networks (SB3's default size)"""
    layers: int = 2
    """hidden layers"""
    normalize_reward: bool = True
    """scale rewards by a running estimate of the return's spread (SB3's VecNormalize): the env's rewards
    are of order 1e-3 with a +1 for a finished city"""
    seed: int = 1
    """seed of SB3 (torch, numpy)"""
    out: str = "runs/sb3_ppo"
    """folder for TensorBoard logs and the trained model (model.zip); empty: write nothing"""


def main(args: Args) -> None:
    env = InspectionVecEnv(args.num_envs, args.city, device=args.device, obs_preset=args.obs_preset,
                           steps_per_cell=args.steps_per_cell)
    venv = VecNormalize(env, norm_obs=False, norm_reward=True) if args.normalize_reward else env
    model = PPO("MlpPolicy", venv, n_steps=args.n_steps, batch_size=max(1, args.n_steps * args.num_envs // 4),
                ent_coef=0.01, policy_kwargs={"net_arch": [args.hidden] * args.layers}, seed=args.seed,
                device=args.device, tensorboard_log=str(Path(args.out) / "tb") if args.out else None, verbose=1)
    model.learn(total_timesteps=args.total_timesteps, progress_bar=False)
    episodes = list(model.ep_info_buffer)  # the env's own statistics (Monitor's `episode` and more)
    if episodes:
        print(f"last {len(episodes)} episodes: success {np.mean([e['success'] for e in episodes]):.0%}, "
              f"coverage {np.mean([e['coverage'] for e in episodes]):.1%}, "
              f"path {np.mean([e['path_length_m'] for e in episodes]):.0f} m, "
              f"return {np.mean([e['r'] for e in episodes]):.4f}")
    if args.out:
        model.save(Path(args.out) / "model.zip")
        print(f"wrote {Path(args.out) / 'model.zip'} and TensorBoard logs under {Path(args.out) / 'tb'}")


if __name__ == "__main__":
    main(tyro.cli(Args))
