"""Training on cities drawn on the fly: a pool of cities in one env, replaced as training goes, and a
curriculum over the distribution's difficulty.

`DrawnCities` holds `slots` cities of `taichi_city.citydist` in one pooled `InspectionEnv` (one field,
one kernel launch per step, no recompilation when a city is swapped in). The drones are split evenly
over the slots. A slot is replaced by a newly drawn city once every drone flying it has finished at
least one episode there (so no city is dropped before its drones could complete it), at most
`replace_per_refresh` slots per refresh, the longest-held first. The drones of a replaced slot start
new episodes in the new city; the episodes they were flying are cut, and the trainer's bootstrap from
the next observation (taken before the swap) treats the cut like a truncation.

Difficulty: `DifficultyCurriculum` walks levels `0, step, 2 step, ..., max`. A city is drawn at the
current level with probability `1 - review` and at a level drawn uniformly below it otherwise (so easy
cities keep being seen). The level goes up when the success rate of the drones' latest finished
episodes *in cities of the current level* reaches `threshold`, counted over at least `min_episodes`
such episodes. Drones still flying their first episode at the level are not counted (unlike
`curriculum.StageSuccess`, which counts them as failures): the quick successes finish first, so the
rate errs high and a level moves on early. This is the rule the shipped generalist was trained with; the
review share keeps the easier levels in the pool.

Draws are reproducible: city k of a run is `settings.distribution(difficulty).draw(seed_base + k)`, with the
training split (`citydist` keeps it disjoint from the held-out suite).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ..citydist import RECIPES, CityDistribution
from ..config import EnvConfig
from ..pool import PoolCapacity, PoolError
from . import distributed


@dataclass(frozen=True)
class DrawSettings:
    """How the pool draws and replaces cities and how the difficulty moves (fields named as `Args`)."""

    pool_slots: int = 128
    refresh_every: int = 2
    replace_per_refresh: int = 16
    difficulty_step: float = 0.1
    difficulty_max: float = 1.0
    difficulty_review: float = 0.3
    max_buildings: int = 24
    recipes: tuple[str, ...] = RECIPES

    @classmethod
    def of(cls, args: object) -> DrawSettings:
        from dataclasses import fields

        return cls(**{f.name: getattr(args, f.name) for f in fields(cls)})

    def distribution(self, difficulty: float) -> CityDistribution:
        return CityDistribution(difficulty=float(difficulty), recipes=tuple(self.recipes),
                                max_buildings=self.max_buildings)

    def levels(self) -> np.ndarray:
        n = int(math.floor(self.difficulty_max / self.difficulty_step + 1e-9)) + 1
        return np.minimum(np.arange(n) * self.difficulty_step, self.difficulty_max)


class DifficultyCurriculum:
    """The difficulty level and the rule to raise it (see the module docstring)."""

    def __init__(self, levels: np.ndarray, level: int, num_envs: int, threshold: float, min_episodes: int,
                 device: torch.device | str):
        self.levels, self.level = levels, min(max(level, 0), len(levels) - 1)
        self.threshold, self.min_episodes = threshold, min_episodes
        self.latest = torch.zeros(num_envs, device=device)  # outcome of each env's latest episode at this level
        self.seen = torch.zeros(num_envs, dtype=torch.bool, device=device)
        self.episodes = 0.0

    @property
    def difficulty(self) -> float:
        return float(self.levels[self.level])

    @property
    def stage(self) -> int:
        return self.level

    def update(self, dones: torch.Tensor, success: torch.Tensor, at_level: torch.Tensor | None) -> tuple[float, bool]:
        """One rollout's `(T, N)` episode ends and successes, and per env whether its city is of the
        current level; returns the (global) success rate at this level and whether to go up now."""
        done = dones if at_level is None else dones * at_level[None].float()
        step = torch.arange(1, done.shape[0] + 1, device=done.device, dtype=done.dtype)[:, None]
        last = (done * step).amax(0).long()
        outcome = success.gather(0, (last - 1).clamp(min=0)[None])[0]
        self.latest = torch.where(last > 0, outcome, self.latest)
        self.seen |= last > 0
        totals = torch.stack([(self.latest * self.seen).sum(), self.seen.sum().float(), done.sum()])
        succeeded, envs, episodes = distributed.all_sum(totals).tolist()
        self.episodes += episodes
        rate = succeeded / envs if envs else 0.0
        return rate, (self.episodes >= self.min_episodes and rate >= self.threshold
                      and self.level + 1 < len(self.levels))

    def next_level(self) -> None:
        self.level += 1
        self.latest.zero_()
        self.seen.zero_()
        self.episodes = 0.0


class DrawnCities:
    """`num_envs` drones over a pool of drawn cities in one `InspectionEnv` (see the module docstring)."""

    def __init__(self, num_envs: int, cfg: EnvConfig, device: str, settings: DrawSettings, seed_base: int,
                 curriculum: DifficultyCurriculum, rng: np.random.Generator, next_seed: int = 0):
        from ..env import InspectionEnv

        s = settings
        if not 1 <= s.pool_slots <= num_envs:
            raise ValueError(f"pool_slots must be from 1 to num_envs ({num_envs}), got {s.pool_slots}")
        self.settings, self.curriculum, self.rng = s, curriculum, rng
        self.seed_base, self.next_seed = seed_base, next_seed
        self.num_envs = num_envs
        hardest = s.distribution(settings.levels()[-1])
        capacity = PoolCapacity.for_distribution(hardest, s.pool_slots)
        self.slot_level = np.zeros(s.pool_slots, np.int64)  # difficulty level each slot's city was drawn at
        self.slot_seed = np.zeros(s.pool_slots, np.int64)
        self.slot_age = np.zeros(s.pool_slots, np.int64)  # refreshes since the slot's city was put in
        cities = [self._draw(slot, capacity) for slot in range(s.pool_slots)]
        self.env = InspectionEnv(cities, num_envs, cfg, device, capacity=capacity)
        self.parts = [(self.env, 0, num_envs)]  # the CityMix interface (checkpoint helpers)
        self.obs_dim = self.env.obs_dim
        self.slot_of_env = torch.as_tensor(self.env.env_slots.astype(np.int64), device=device)
        self.finished = np.zeros(num_envs, bool)  # env finished an episode in its current city
        self.replaced = 0

    def _draw(self, slot: int, capacity: PoolCapacity):
        """Draw the city for `slot` at a level picked by the curriculum's review rule (retried when it does
        not fit the slot's capacity)."""
        cur = self.curriculum
        for _ in range(16):
            level = cur.level
            if cur.level > 0 and self.rng.random() < self.settings.difficulty_review:
                level = int(self.rng.integers(cur.level))
            seed = self.seed_base + self.next_seed
            self.next_seed += 1
            city = self.settings.distribution(cur.levels[level]).draw(seed)
            from ..pool import CityArrays

            arrays = CityArrays.from_city(city)
            try:
                capacity.check_fits(arrays)
            except PoolError:
                continue
            self.slot_level[slot], self.slot_seed[slot], self.slot_age[slot] = level, seed, 0
            return arrays
        raise PoolError("16 draws in a row did not fit the pool's capacity")

    def counted(self) -> torch.Tensor:
        """bool `(N,)`: the env's city is of the curriculum's current level."""
        levels = torch.as_tensor(self.slot_level, device=self.slot_of_env.device)
        return levels[self.slot_of_env] == self.curriculum.level

    def reset(self, obs: torch.Tensor, seed: int = 0) -> None:
        """Every drone starts; first episodes get spread budgets (`InspectionEnv.spread_starts`)."""
        self.env.spread_starts(seed, obs)
        self.finished[:] = False

    def step(self, actions: torch.Tensor, out) -> None:
        self.env.step(actions, out)

    def record(self, dones: torch.Tensor) -> None:
        """One rollout's `(T, N)` episode ends."""
        self.finished |= dones.any(0).cpu().numpy()

    def refresh(self, iteration: int, obs: torch.Tensor) -> int:
        """Every `refresh_every` iterations, replace the longest-held slots whose drones have all finished an
        episode there (at most `replace_per_refresh`); returns how many were replaced."""
        s = self.settings
        if s.refresh_every <= 0 or iteration % s.refresh_every:
            return 0
        self.slot_age += 1
        slots = self.env.env_slots
        unfinished = np.bincount(slots[~self.finished], minlength=s.pool_slots)
        ready = np.flatnonzero(unfinished == 0)
        ready = ready[np.argsort(-self.slot_age[ready], kind="stable")][: s.replace_per_refresh]
        for slot in ready:
            self.env.set_city(int(slot), self._draw(int(slot), self.env.capacity), obs)
            self.finished[slots == slot] = False
        self.replaced += len(ready)
        return len(ready)

    def state(self) -> dict:
        """What a resume needs to draw the same pool again."""
        return {"slot_seed": self.slot_seed.tolist(), "slot_level": self.slot_level.tolist(),
                "slot_age": self.slot_age.tolist(), "next_seed": int(self.next_seed),
                "level": int(self.curriculum.level), "replaced": int(self.replaced),
                "rng": self.rng.bit_generator.state}

    def restore(self, state: dict, obs: torch.Tensor, seed: int = 0) -> None:
        """Put back the pool of `state()` (same cities in the same slots, the same draws to come); drones start
        new episodes, with spread first budgets drawn from `seed`."""
        from ..pool import CityArrays

        seeds, levels = state["slot_seed"], state["slot_level"]
        if len(seeds) != self.settings.pool_slots:
            return
        for slot, (seed, level) in enumerate(zip(seeds, levels)):
            city = self.settings.distribution(self.curriculum.levels[min(level, len(self.curriculum.levels) - 1)]).draw(int(seed))
            self.env.set_city(slot, CityArrays.from_city(city), obs)
            self.slot_seed[slot], self.slot_level[slot] = seed, level
        self.next_seed, self.replaced = int(state["next_seed"]), int(state.get("replaced", 0))
        if "slot_age" in state:
            self.slot_age[:] = state["slot_age"]
        if isinstance(state.get("rng"), dict):
            self.rng.bit_generator.state = state["rng"]
        self.reset(obs, seed)


def describe(levels: Sequence[float]) -> str:
    return ", ".join(f"{v:g}" for v in levels)
