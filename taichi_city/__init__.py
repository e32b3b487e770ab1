"""taichi-city: a voxelised city of building facades and a batched Taichi drone-inspection environment.

The public API; each name's own docstring is its reference:

- `load_city(path) -> City`: read and validate a city file (`CityError`, naming the file and field, on
  any problem). `City`: the buildings, field size, cell size and start; `City.voxelize()` gives the grid.
- `EnvConfig`: every rule, reward and observation setting (the paper's defaults); `RewardScales`: the
  named reward coefficients.
- `init_taichi(device)`: start Taichi ("cpu" or "cuda"), once per process, before building an env.
- `InspectionEnv(city, num_envs, cfg, device, building_order)`: `num_envs` drones in one Taichi kernel;
  `step(actions)` writes a `StepOutputs` (observations, rewards, terminated, truncated, the finished
  episodes' statistics and final observations, poses, inspected cells) in place.
- `plan_route(city, order) -> Plan`: a classical full inspection route (facade sweep, building order
  "nn", "sa", "2opt" or "ortools"); `lower_bound(PlanInput.build(city)) -> LowerBound`: a provable bound
  on the path length of any route that inspects every cell.
- `export_coverage(out_dir, city, inspected, poses)`: PLY point clouds, pictures and a summary of what a
  flight inspected; `export_env(env, i, out_dir, poses)` does it for env `i` of a live `InspectionEnv`.
- Standard interfaces (the optional extra `rl`): `import taichi_city.gym` registers the Gymnasium vector
  env `taichi_city/Inspection-v0`; `taichi_city.sb3.InspectionVecEnv` is a Stable-Baselines3 `VecEnv`.

`import taichi_city` loads only numpy: Taichi, torch, the planners and the export are imported on the
first use of a name that needs them.
"""

from importlib import import_module

from .city import City, CityError, load_city
from .config import EnvConfig, RewardScales

_LAZY = {
    "init_taichi": "runtime",
    "InspectionEnv": "env",
    "StepOutputs": "env",
    "plan_route": "planners",
    "Plan": "planners",
    "PlanInput": "planners",
    "lower_bound": "planners",
    "LowerBound": "planners",
    "export_coverage": "export",
    "export_env": "export",
}
"""Public names whose modules load on first use (Taichi and torch for the env, scipy for the planners)."""

__all__ = ["City", "CityError", "load_city", "EnvConfig", "RewardScales", *_LAZY]


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
