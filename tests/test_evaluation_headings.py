"""Evaluation of an 8-heading checkpoint: routes start at the env's start pose and keep 45-degree yaws, the
summary names the headings, and a checkpoint is refused where the run's heading count differs."""

import dataclasses
import json
from dataclasses import dataclass

import numpy as np
import pytest
import torch
from helpers import random_city

from taichi_city.config import ACTIONS, EnvConfig, obs_dim
from taichi_city.rl.agent import Agent
from taichi_city.rl.checkpoint import CheckpointError, checkpoint_dict, load_checkpoint, save_checkpoint
from taichi_city.rl.evaluation import evaluate
from taichi_city.routes import read_route_csv

H8 = EnvConfig(obs_preset="nav", headings=8, steps_per_cell=2)


@dataclass
class FakeArgs:
    hidden: int = 8
    layers: int = 1
    action_mask: bool = True


def save(path, cfg: EnvConfig):
    torch.manual_seed(3)
    agent = Agent(obs_dim(cfg), len(ACTIONS), FakeArgs.hidden, FakeArgs.layers)
    assert save_checkpoint(path, checkpoint_dict(agent, torch.optim.Adam(agent.parameters()), FakeArgs(), cfg, 0, 0, 0))
    return path


def test_an_eight_heading_flight_writes_its_own_yaws(tmp_path):
    city = dataclasses.replace(random_city(5, n_buildings=3), start_yaw_deg=90)  # yaw 1 of 4 is 2 of 8
    out = tmp_path / "eval"
    summary = evaluate(save(tmp_path / "h8.pt", H8), city, episodes=3, out=out, stochastic=True, seed=1,
                       export=False, progress=False, log=lambda *a: None)
    assert summary["headings"] == 8
    start = (*np.floor(city.start).astype(int), city.start_yaw_deg // 45)
    for ep in summary["episodes"]:
        poses = read_route_csv(out / ep["route"], city=city, headings=8)
        assert tuple(poses[0]) == start  # the start yaw in eighths, not in quarters
        assert 0 <= poses[:, 3].min() and poses[:, 3].max() < 8
        assert (poses[:, 3] % 2 == 1).any()  # a random policy turns to a 45-degree yaw: the CSV keeps it
    assert json.loads((out / "summary.json").read_text())["headings"] == 8


def test_a_checkpoint_of_other_headings_is_refused_for_training(tmp_path):
    four = save(tmp_path / "h4.pt", EnvConfig(obs_preset="nav"))
    eight = save(tmp_path / "h8.pt", H8)
    assert load_checkpoint(four, EnvConfig(obs_preset="nav"))["env_config"].get("headings", 4) == 4
    with pytest.raises(CheckpointError, match="trained with 4 headings and this run has 8"):
        load_checkpoint(four, EnvConfig(obs_preset="nav", headings=8))
    with pytest.raises(CheckpointError, match="trained with 8 headings and this run has 4.*--headings 8"):
        load_checkpoint(eight, EnvConfig(obs_preset="nav"))


def test_eval_refuses_a_heading_count_other_than_the_checkpoints(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    ckpt = save(tmp_path / "h8.pt", H8)
    p = subprocess.run([sys.executable, str(root / "agents" / "ppo_taichi.py"), "--eval", "--checkpoint", str(ckpt),
                        "--city", str(root / "cities" / "curriculum" / "01_1_building.json"), "--headings", "4",
                        "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=120)
    assert p.returncode != 0
    assert "--headings 4: the checkpoint" in p.stderr + p.stdout and "Traceback" not in p.stderr
