"""Evaluation of a camera checkpoint: one step can inspect several cells, and the coverage export, the
episode's inspected count and the report carry all of them (with their GSD), as the env's own coverage says."""

import json
from dataclasses import dataclass

import numpy as np
import torch
from helpers import random_city

from taichi_city.config import ACTIONS, CameraConfig, EnvConfig, obs_dim
from taichi_city.rl.agent import Agent
from taichi_city.rl.checkpoint import checkpoint_dict, save_checkpoint
from taichi_city.rl.evaluation import evaluate

CAMERA = EnvConfig(obs_preset="nav", inspection="camera", steps_per_cell=2,
                   camera=CameraConfig(min_range_m=1.0, required_gsd_mm=None))


@dataclass
class FakeArgs:
    hidden: int = 8
    layers: int = 1
    action_mask: bool = True


def test_camera_flights_export_every_cell_a_step_inspected(tmp_path):
    torch.manual_seed(0)
    agent = Agent(obs_dim(CAMERA), len(ACTIONS), FakeArgs.hidden, FakeArgs.layers)
    ckpt = tmp_path / "camera.pt"
    assert save_checkpoint(ckpt, checkpoint_dict(agent, torch.optim.Adam(agent.parameters()), FakeArgs(), CAMERA, 0, 0, 0))
    city = random_city(2, n_buildings=3)
    out = tmp_path / "eval"
    summary = evaluate(ckpt, city, episodes=3, out=out, stochastic=True, seed=0, export_pictures=False,
                       progress=False, log=lambda *a: None)
    n = summary["n_cells"]
    several = False
    for ep in summary["episodes"]:
        cov = json.loads((out / ep["export"] / "coverage.json").read_text())
        # the env's own final coverage, the episode's count and the export agree
        assert ep["inspected_cells"] == round(ep["coverage"] * n) == cov["inspected"]
        assert "camera" in cov
        assert cov["camera"]["cells_seen"] == ep["inspected_cells"]
        steps = np.loadtxt(out / ep["export"] / "coverage_cells.csv", delimiter=",", skiprows=1, usecols=-1, ndmin=1)
        seen = [s for s in steps.astype(int).tolist() if s >= 0]
        several |= len(seen) > len(set(seen))  # a step that inspected more than one cell
    assert several, "the random flights never saw two cells in one step: the test shows nothing"
