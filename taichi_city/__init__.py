"""taichi-city: a voxelised city of building facades and a batched Taichi drone-inspection environment."""

from .city import City, CityError, load_city
from .config import EnvConfig, RewardScales

__all__ = ["City", "CityError", "load_city", "EnvConfig", "RewardScales"]
