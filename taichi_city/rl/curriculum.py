"""The curriculum: stages read from a manifest (one validator, shared with `python -m taichi_city check`),
the success rate that moves training to the next stage, and the envs of one stage (`CityMix`).

Manifest format: `{"stages": [STAGE, ...]}`, each stage `{"name": str, "city": FILE}` (optionally with
`"size": [x, y, z]` and `"buildings": n`, which must match the city) or `{"name": str, "cities": [FILE,
...]}` (trained on together, the drones split evenly over them). City paths are relative to a root
folder (the repository root for training, `--root` for `check`).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import torch

from ..city import City, CityError, load_city
from ..config import EnvConfig
from . import distributed


DRAWN = "drawn"
"""The `--curriculum` value that trains on cities drawn on the fly (`taichi_city.rl.drawn`)."""


class ManifestError(CityError):
    """A curriculum manifest or building order that cannot be used, naming the file and the field."""


@dataclass(frozen=True)
class Stage:
    """One curriculum stage: its name, and its cities as given, resolved and loaded."""

    name: str
    paths: tuple[Path, ...]
    cities: tuple[City, ...]


def _read_json(path: Path, what: str) -> object:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise ManifestError(f"{path}: cannot read the {what} ({e.strerror or e})") from None
    except UnicodeDecodeError as e:
        raise ManifestError(f"{path}: not UTF-8 text (byte {e.start}); the {what} must be a JSON file") from None
    except json.JSONDecodeError as e:
        raise ManifestError(f"{path}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    except (ValueError, RecursionError) as e:  # e.g. integers of thousands of digits, deeply nested arrays
        raise ManifestError(f"{path}: cannot parse the {what}: {str(e).splitlines()[0][:200]}") from None


def _resolve(name: str, roots: Sequence[Path]) -> Path:
    p = Path(name)
    if p.is_absolute():
        return p
    for root in roots:
        if (root / p).exists():
            return root / p
    return roots[0] / p  # load_city names the missing file


def is_manifest(data: object) -> bool:
    """Whether parsed JSON is a manifest (an object with "stages") rather than a city file."""
    return isinstance(data, dict) and "stages" in data


def load_manifest(path: str | Path, roots: Sequence[str | Path] = (".",), data: object = None) -> list[Stage]:
    """Read and validate a manifest, loading every city of every stage (so a bad stage fails before
    training starts, not hours later when it is reached). City paths are tried under each of `roots` in
    turn. `data`: the already parsed JSON, if the caller has it. Raises `ManifestError` or `CityError`."""
    path = Path(path)
    roots = [Path(r) for r in roots]
    data = _read_json(path, "curriculum manifest") if data is None else data
    if not is_manifest(data):
        raise ManifestError(f"{path}: top level: must be a JSON object with \"stages\"")
    stages = data["stages"]
    if not isinstance(stages, list) or not stages:
        raise ManifestError(f"{path}: stages: must be a non-empty list")
    out = []
    for n, stage in enumerate(stages):
        where = f"{path}: stages[{n}]"
        if not isinstance(stage, dict) or "name" not in stage or ("city" in stage) == ("cities" in stage):
            raise ManifestError(f"{where}: needs a name and either a city or a list of cities")
        if not isinstance(stage["name"], str) or not stage["name"]:
            raise ManifestError(f"{where}.name: must be a non-empty string, got {stage['name']!r:.80}")
        if "cities" in stage:
            names = stage["cities"]
            if not isinstance(names, list) or not names or not all(isinstance(c, str) and c for c in names):
                raise ManifestError(f"{where}.cities: must be a non-empty list of city files")
            if "size" in stage or "buildings" in stage:
                raise ManifestError(f"{where}: size and buildings apply to a one-city stage, not to a list of cities")
        else:
            if not isinstance(stage["city"], str) or not stage["city"]:
                raise ManifestError(f"{where}.city: must be a city file name")
            names = [stage["city"]]
        paths = tuple(_resolve(c, roots) for c in names)
        try:
            cities = tuple(load_city(p) for p in paths)
        except CityError as e:
            raise ManifestError(f"{where}: {e}") from None
        if "size" in stage and stage["size"] != list(cities[0].size):
            raise ManifestError(f"{where}.size: {stage['size']!r:.80} but {names[0]} is {list(cities[0].size)}")
        if "buildings" in stage and stage["buildings"] != len(cities[0].buildings):
            raise ManifestError(f"{where}.buildings: {stage['buildings']!r:.80} but {names[0]} has "
                                f"{len(cities[0].buildings)}")
        out.append(Stage(stage["name"], paths, cities))
    return out


def describe_manifest(stages: Sequence[Stage]) -> str:
    """One line for `check`."""
    return f"curriculum manifest, {len(stages)} stages: " + ", ".join(s.name for s in stages)


def one_city(path: str | Path) -> list[Stage]:
    """The single stage of `--city FILE`."""
    city = load_city(path)
    return [Stage(Path(path).stem, (Path(path),), (city,))]


def load_building_order(path: str | Path | None) -> list[int] | None:
    """A building order file: `{"order": [ids...]}` or a bare list (paper section 4.3); None for none."""
    if path is None:
        return None
    data = _read_json(Path(path), "building order")
    order = data.get("order") if isinstance(data, dict) else data
    if not isinstance(order, list) or not all(isinstance(b, int) and not isinstance(b, bool) for b in order):
        raise ManifestError(f"{path}: order: must be a list of building indices (integers), as "
                            "{\"order\": [3, 0, 2, 1]}")
    return order


# ------------------------------------------------------------------------------------------ success rate


class StageSuccess:
    """Success rate for advancing the curriculum: the outcome of each env's latest finished episode in
    the stage, averaged over the envs (of every rank); an env that has not finished one yet counts as a
    failure.

    Not the share of successes among recently finished episodes: all envs start a stage together, so the
    first episodes to finish are the quick ones, mostly successes, while slow failures (truncations at
    `max_steps`) are still flying, and over any short window that share looks too good. Here the envs
    still on their first episode count as failures (the estimate errs low), and an env's latest finished
    episode is an ordinary sample of the policy's outcomes (only the running one is length-biased).
    """

    def __init__(self, num_envs: int, min_episodes: int, device: torch.device | str):
        self.min_episodes = min_episodes
        self.latest = torch.zeros(num_envs, device=device)  # 1 where the env's latest episode succeeded
        self.episodes = torch.zeros((), device=device)  # finished in this stage, on this rank

    def clear(self) -> None:
        """A new stage."""
        self.latest.zero_()
        self.episodes.zero_()

    def update(self, dones: torch.Tensor, success: torch.Tensor) -> None:
        """One rollout's `(T, N)` dones and successes (1 where the episode ended with that step / succeeded)."""
        step = torch.arange(1, dones.shape[0] + 1, device=dones.device, dtype=dones.dtype)[:, None]
        last = (dones * step).amax(0).long()  # 1-based step of each env's last episode end, 0 if none
        outcome = success.gather(0, (last - 1).clamp(min=0)[None])[0]
        self.latest = torch.where(last > 0, outcome, self.latest)
        self.episodes += dones.sum()

    def rate(self) -> tuple[float, bool]:
        """(success rate over every rank's envs, whether enough episodes finished in the stage to act on
        it); one all-reduce and one host transfer."""
        totals = torch.stack([self.latest.sum(), torch.tensor(float(self.latest.numel()), device=self.latest.device),
                              self.episodes.float()])
        succeeded, envs, episodes = distributed.all_sum(totals).tolist()
        return succeeded / envs, episodes >= self.min_episodes


class Curriculum:
    """The stages, the one being trained, and the rule to move on: the success rate reaches
    `threshold` after at least `min_episodes` episodes in the stage."""

    def __init__(self, stages: list[Stage], stage: int, num_envs: int, threshold: float, min_episodes: int,
                 device: torch.device | str):
        if not 0 <= stage < len(stages):
            raise ManifestError(f"stage {stage} is outside the curriculum's {len(stages)} stages (0..{len(stages) - 1})")
        self.stages, self.stage, self.threshold = stages, stage, threshold
        self.success = StageSuccess(num_envs, min_episodes, device)

    @property
    def current(self) -> Stage:
        return self.stages[self.stage]

    def update(self, dones: torch.Tensor, success: torch.Tensor, counted: torch.Tensor | None = None) -> tuple[float, bool]:
        """Record one rollout's `(T, N)` episode ends and successes; return the (global) success rate
        and whether to move to the next stage now. (`counted` is for `DifficultyCurriculum`'s signature:
        every env counts here.)"""
        self.success.update(dones, success)
        rate, enough = self.success.rate()
        return rate, enough and rate >= self.threshold and self.stage + 1 < len(self.stages)

    def next_stage(self) -> Stage:
        self.stage += 1
        self.success.clear()
        return self.current


# ------------------------------------------------------------------------------------------ envs


class CityMix:
    """The envs of one stage: `num_envs` drones split evenly over one or more cities, one InspectionEnv
    each. Each writes into its slice of the env axis of the rollout storage (contiguous views, no copy)."""

    def __init__(self, cities: Sequence[City], num_envs: int, cfg: EnvConfig, device: str,
                 building_order: list[int] | None = None):
        from ..env import InspectionEnv

        if num_envs < len(cities):
            raise ManifestError(f"{num_envs} envs cannot be split over {len(cities)} cities")
        bounds = [round(i * num_envs / len(cities)) for i in range(len(cities) + 1)]
        self.parts = [(InspectionEnv(c, hi - lo, cfg=cfg, device=device, building_order=building_order), lo, hi)
                      for c, lo, hi in zip(cities, bounds[:-1], bounds[1:])]
        self.obs_dim = self.parts[0][0].obs_dim

    def reset(self, obs: torch.Tensor, seed: int = 0) -> None:
        for env, lo, hi in self.parts:
            env.reset(obs[lo:hi])

    def counted(self) -> None:
        """Every env's episodes count for the stage (see `DrawnCities.counted`)."""
        return None

    def record(self, dones: torch.Tensor) -> None:
        """Nothing to track (`DrawnCities` tracks which cities may be replaced)."""

    def refresh(self, iteration: int, obs: torch.Tensor) -> int:
        """A stage's cities stay (`DrawnCities` replaces its own)."""
        return 0

    def step(self, actions: torch.Tensor, out) -> None:
        """Step every city's env into its slice of `out` (a `StepOutputs` over all `num_envs`)."""
        if len(self.parts) == 1:
            self.parts[0][0].step(actions, out)
            return
        for env, lo, hi in self.parts:
            env.step(actions[lo:hi], type(out)(**{f.name: getattr(out, f.name)[lo:hi] for f in fields(out)}))
