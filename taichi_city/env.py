"""The batched inspection environment: N drones in one voxelised city, or in several cities at once (a
pool: each drone flies its own slot's city, `taichi_city.pool`'s layout), stepped by one Taichi kernel.

Step order per env (one parallel loop over envs): action -> move or collide -> inspect with the forward
ray (or the camera: `EnvConfig.inspection`, `camera_scan`) -> rewards -> dones -> on done, record the final statistics and reset (auto-reset) -> observation.
The observation returned for a finished env is the first one of its next episode (Gymnasium's
same-step auto-reset). What the reset would erase is handed out beside it, as gymnax does: `final` holds
the finished episode's statistics, `final_obs` the observation of the state the action reached, `pose`
that state's pose (what a route records) and `cell` the facade cell the action inspected (-1 for none;
with the camera model, which inspects every new cell in view, the first of them).
`final` and `final_obs` are written only for envs that finished on this step; their other rows keep
whatever they held (read them through `terminated | truncated`).

Headings (`EnvConfig.headings`, 4 or 8, a compile-time constant of the kernels): yaw is an index of H
headings, forward the heading vector `config.heading_vectors(H)[yaw]`, diagonal at odd yaws when H = 8;
a diagonal move needs its target and both side voxels free (no corner cutting) and counts sqrt(2) m. The
paper ray's cell is that of the entry face (`rays.VoxelGrid.entry_face_in`); at H = 4 it is the face facing
the drone, and every output is what it was before headings existed.

Cities live in fixed-capacity slots, every index relative to its city, so `set_city` swaps a city into a
slot by copying its arrays: no field changes shape and nothing is compiled again.

Zero copy: actions and every `StepOutputs` tensor are allocated once; the kernel takes them as
`ti.types.ndarray()` and writes in place. `step()` accepts other tensors of the same shape (for example
views of a rollout buffer) to write into instead.
"""


from collections.abc import Sequence
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import taichi as ti
import torch

from .city import City
from .config import (  # the action table lives in config; re-exported here for existing imports
    ACTIONS,
    FINAL_STATS,
    FIRST_TERM_STAT,
    MOVE_BODY,
    REWARD_TERMS,
    STAT,
    STAY,
    MOVE_ACTIONS,
    PATCH_HALF,
    TARGET_DISTANCE_SCALE_M,
    TERM,
    TURN,
    SQRT2,
    EnvConfig,
    heading_units,
    heading_vectors,
    inverse_directions,
    obs_dim,
    observation_layout,
    ray_directions,
)
from .pool import CityArrays, CityPool, PoolCapacity, start_choice
from .camera import OCCLUSION_TOL_M, WALL_OCCLUSION_TOL_M, camera_basis, camera_constants
from .rays import MISS, VoxelGrid

__all__ = ["ACTIONS", "MOVE_BODY", "PROFILE_PARTS", "STAY", "TURN", "FacadeIndex", "InspectionEnv", "StepOutputs"]

N_ACTIONS = len(ACTIONS)

QUALITY_MAX_ENVS = 64
"""Camera inspection: envs up to this many keep each cell's best GSD, its incidence and the step it was
inspected at (12 bytes per env and cell: evaluation sizes, not 4,096 training envs); see `InspectionEnv`."""

BIG = 1e30
"""Best GSD of a cell no counted view has seen."""

PROFILE_PARTS = ("rays", "inspection", "target", "observation", "reset")
"""Parts of the step that `tools/bench_env.py` times by switching each off (`InspectionEnv.profile_off`)."""


@dataclass(frozen=True)
class StepOutputs:
    """The tensors one step writes, env axis first (see the module docstring for when each is written)."""

    obs: torch.Tensor
    """float32 `(N, obs_dim)`: the next observation (a finished env's is its next episode's first)."""
    reward: torch.Tensor
    """float32 `(N,)`."""
    terminated: torch.Tensor
    """bool `(N,)`: success or out of range."""
    truncated: torch.Tensor
    """bool `(N,)`: `max_steps` reached."""
    final: torch.Tensor
    """float32 `(N, len(FINAL_STATS))`: the finished episode's statistics; rows of finished envs only."""
    pose: torch.Tensor
    """int32 `(N, 4)`: voxel i, j, k and yaw index the action reached, before any reset."""
    cell: torch.Tensor
    """int32 `(N,)`: the facade cell the action inspected, -1 for none (camera: the first of the step's)."""
    final_obs: torch.Tensor
    """float32 `(N, obs_dim)`: the observation of the state the action reached; rows of finished envs only."""


def cell_bounds(centre: np.ndarray, first: np.ndarray, count: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per building, float32 `(B, 3)` lowest and highest corner of its cells' centres (0 for none): the box
    the camera's reach is tested against before any of its cells (`inspection="camera"`, any building)."""
    lo, hi = np.zeros((len(first), 3), np.float32), np.zeros((len(first), 3), np.float32)
    for b, (f, n) in enumerate(zip(first.tolist(), count.tolist())):
        if n > 0:
            lo[b], hi[b] = centre[f:f + n].min(axis=0), centre[f:f + n].max(axis=0)
    return lo, hi


@ti.data_oriented
class FacadeIndex:
    """The facade cells of every slot of a city pool in flat Taichi fields (the layout of `pool.CityPool`):
    centres, owners, rows, normals, per-building ranges, the face lookup, and per slot its offsets, counts
    and start. Indices stored in them are relative to the slot's city; the fields' shapes depend on the
    capacity only, so putting another city into a slot compiles nothing."""

    def __init__(self, capacity: PoolCapacity):
        s, cap = capacity.slots, capacity
        self.capacity = capacity
        self.centre = ti.Vector.field(3, ti.f32, shape=s * cap.cells)  # m
        self.building = ti.field(ti.i32, shape=s * cap.cells)
        self.row = ti.field(ti.i32, shape=s * cap.cells)
        self.direction = ti.field(ti.i32, shape=s * cap.cells)  # outward normal, as a yaw index
        self.normal = ti.Vector.field(3, ti.f32, shape=s * cap.cells)  # outward unit normal (camera incidence)
        self.first = ti.field(ti.i32, shape=s * cap.buildings)
        self.count = ti.field(ti.i32, shape=s * cap.buildings)
        self.order = ti.field(ti.i32, shape=s * cap.buildings)  # building order (paper 4.3), when used
        self.box_lo = ti.Vector.field(3, ti.f32, shape=s * cap.buildings)  # bounds of its cell centres, m
        self.box_hi = ti.Vector.field(3, ti.f32, shape=s * cap.buildings)
        self.column_base = ti.field(ti.i32, shape=s * 4 * cap.columns)
        self.slot_cell = ti.field(ti.i32, shape=s * cap.face_slots)
        # per slot
        self.size = ti.Vector.field(3, ti.i32, shape=s)  # field voxels per axis
        self.start = ti.Vector.field(4, ti.i32, shape=s)  # voxel i, j, k, yaw index
        self.n_cells = ti.field(ti.i32, shape=s)
        self.n_buildings = ti.field(ti.i32, shape=s)
        self.max_steps = ti.field(ti.i32, shape=s)
        self.use_order = ti.field(ti.i32, shape=s)
        self.start_building = ti.field(ti.i32, shape=s)  # current building at episode start
        self.start_order_pos = ti.field(ti.i32, shape=s)  # its position in the building order
        self.start_target = ti.field(ti.i32, shape=s)  # target cell at episode start
        self.cell_off = ti.field(ti.i32, shape=s)
        self.building_off = ti.field(ti.i32, shape=s)
        self.column_off = ti.field(ti.i32, shape=s)
        self.face_off = ti.field(ti.i32, shape=s)

    def put(self, pool: CityPool, slot: int, max_steps: int, yaw_scale: int = 1) -> None:
        """Copy `slot` of the host pool into the fields (its whole regions, so what a larger city left is
        overwritten), with its episode budget; the building order is cleared. The start's yaw index (of 4)
        is multiplied by `yaw_scale` (`headings // 4`)."""
        cap = self.capacity
        parts = (("cells", ("cell_centre", "cell_building", "cell_row", "cell_direction", "cell_normal")),
                 ("buildings", ("building_first", "building_count")), ("columns4", ("column_base",)),
                 ("face_slots", ("slot_cell",)))
        per = {"cells": cap.cells, "buildings": cap.buildings, "columns4": 4 * cap.columns, "face_slots": cap.face_slots}
        off = {"cells": pool.cell_offset, "buildings": pool.building_offset, "columns4": pool.column_offset,
               "face_slots": pool.face_offset}
        regions = {}
        for what, names in parts:
            lo = int(off[what][slot])
            for name in names:
                regions[name] = np.ascontiguousarray(getattr(pool, name)[lo:lo + per[what]])
        normal = regions["cell_normal"]  # a wall cell's true normal (camera incidence)
        lo, hi = cell_bounds(regions["cell_centre"], regions["building_first"], regions["building_count"])
        start = [*pool.start[slot][:3], pool.start[slot][3] * yaw_scale]
        meta = np.array([*pool.size[slot], *start, pool.n_cells[slot], pool.n_buildings[slot], max_steps,
                         pool.start_building[slot], pool.start_target[slot], pool.cell_offset[slot],
                         pool.building_offset[slot], pool.column_offset[slot], pool.face_offset[slot]], dtype=np.int32)
        self._put(slot, meta, regions["cell_centre"], regions["cell_building"], regions["cell_row"],
                  regions["cell_direction"], regions["building_first"], regions["building_count"],
                  regions["column_base"], regions["slot_cell"], normal, lo, hi)

    @ti.kernel
    def _put(self, slot: ti.i32, meta: ti.types.ndarray(), centre: ti.types.ndarray(), building: ti.types.ndarray(),
             row: ti.types.ndarray(), direction: ti.types.ndarray(), first: ti.types.ndarray(),
             count: ti.types.ndarray(), column_base: ti.types.ndarray(), slot_cell: ti.types.ndarray(),
             normal: ti.types.ndarray(), box_lo: ti.types.ndarray(), box_hi: ti.types.ndarray()):
        self.size[slot] = ti.math.ivec3(meta[0], meta[1], meta[2])
        self.start[slot] = ti.math.ivec4(meta[3], meta[4], meta[5], meta[6])
        self.n_cells[slot], self.n_buildings[slot], self.max_steps[slot] = meta[7], meta[8], meta[9]
        self.start_building[slot], self.start_target[slot], self.start_order_pos[slot] = meta[10], meta[11], 0
        self.use_order[slot] = 0
        self.cell_off[slot], self.building_off[slot] = meta[12], meta[13]
        self.column_off[slot], self.face_off[slot] = meta[14], meta[15]
        c0 = meta[12]
        for c in range(centre.shape[0]):
            self.centre[c0 + c] = ti.math.vec3(centre[c, 0], centre[c, 1], centre[c, 2])
            self.building[c0 + c] = building[c]
            self.row[c0 + c] = row[c]
            self.direction[c0 + c] = direction[c]
            self.normal[c0 + c] = ti.math.vec3(normal[c, 0], normal[c, 1], normal[c, 2])
        for b in range(first.shape[0]):
            self.first[meta[13] + b] = first[b]
            self.count[meta[13] + b] = count[b]
            self.box_lo[meta[13] + b] = ti.math.vec3(box_lo[b, 0], box_lo[b, 1], box_lo[b, 2])
            self.box_hi[meta[13] + b] = ti.math.vec3(box_hi[b, 0], box_hi[b, 1], box_hi[b, 2])
        for n in range(column_base.shape[0]):
            self.column_base[meta[14] + n] = column_base[n]
        for n in range(slot_cell.shape[0]):
            self.slot_cell[meta[15] + n] = slot_cell[n]

    @ti.kernel
    def _set_order(self, slot: ti.i32, use: ti.i32, order: ti.types.ndarray(), building: ti.i32, target: ti.i32,
                   pos: ti.i32):
        for k in range(order.shape[0]):
            self.order[self.building_off[slot] + k] = order[k]
        self.use_order[slot] = use
        self.start_building[slot], self.start_target[slot], self.start_order_pos[slot] = building, target, pos

    @ti.func
    def cell_of_face(self, s, v, normal_dir) -> ti.i32:
        """The (slot-relative) cell of the face of voxel `v` of slot `s` with normal `normal_dir`, or -1."""
        cell = -1
        n = self.size[s]
        base = self.column_base[self.column_off[s] + (v[0] * n[1] + v[1]) * 4 + normal_dir]
        if base >= 0:
            cell = self.slot_cell[self.face_off[s] + base + v[2]]
        return cell


@ti.data_oriented
class InspectionEnv:
    """`num_envs` drones inspecting the facades of one city or of a pool of cities; see the module
    docstring for the contract."""

    legacy: bool = False
    """True: every ray marched for every observation written, as up to commit 8894f93 (same outputs);
    kept so that `tools/bench_env.py` compares the two steps in one run. False: each drone's ray readings
    are kept until its pose changes, the start pose's are computed once, and a drone whose free box
    reaches past the ray range reads 1.0 on every ray without marching."""
    profile_off: frozenset[str] = frozenset()
    """Parts of `PROFILE_PARTS` replaced by stand-ins that do nothing, for `tools/bench_env.py`'s profile
    only (the outputs are then wrong): rays not marched, no inspection, the target kept, no observation
    written, a reset that only puts the drone back at the start."""

    def __init__(
        self,
        city: City | Sequence[City | CityArrays],
        num_envs: int,
        cfg: EnvConfig | None = None,
        device: str = "cpu",
        building_order: list[int] | None = None,
        *,
        capacity: PoolCapacity | None = None,
        env_slots: Sequence[int] | np.ndarray | None = None,
        quality: bool | None = None,
    ):
        """`city`: one city, or several (a pool: slot `s` holds `city[s]`, and env `e` flies slot
        `env_slots[e]`, by default the envs split into contiguous equal blocks, as `CityMix` splits them).
        `capacity`: room per slot for larger cities to be swapped in later (`set_city`); default: just
        room for the cities given. A pool (several slots, or a capacity given) compiles its swap kernels at
        construction, so that `set_city` and `set_env_slots` compile nothing; a plain one-city env compiles
        them at its first swap. `building_order` applies to a single city (`set_building_order`).
        `quality` (camera inspection only): keep per env and cell the best GSD, its incidence and the step
        of inspection (`cell_quality`, `replay_steps`); default: with at most `QUALITY_MAX_ENVS` envs."""
        cities = [city] if isinstance(city, (City, CityArrays)) else list(city)
        if not cities:
            raise ValueError("an env needs at least one city")
        self.cfg, self.num_envs = cfg or EnvConfig(), num_envs
        cfg = self.cfg
        self.device = torch.device(device)
        arrays = [c if isinstance(c, CityArrays) else CityArrays.from_city(c) for c in cities]
        capacity_given = capacity is not None
        capacity = capacity or PoolCapacity.fitting(arrays)
        if capacity.slots < len(cities):
            raise ValueError(f"a pool of {capacity.slots} slots cannot hold {len(cities)} cities")
        self.capacity = capacity
        self.pool = CityPool(capacity)  # the host copy: what every slot holds, in the fields' layout
        self.cities: list[City | None] = [None] * capacity.slots
        self.obs_dim = obs_dim(cfg)
        self.slot = {name: slots.start for name, slots, _ in observation_layout(cfg)}  # first index per slot
        self.n_rays = cfg.n_rays
        if env_slots is None:
            bounds = [round(i * num_envs / len(cities)) for i in range(len(cities) + 1)]
            env_slots = np.repeat(np.arange(len(cities)), np.diff(bounds))
        env_slots = np.asarray(env_slots, dtype=np.int32)
        if env_slots.shape != (num_envs,) or env_slots.min(initial=0) < 0 or env_slots.max(initial=0) >= capacity.slots:
            raise ValueError(f"env_slots must give each of the {num_envs} envs a slot from 0 to {capacity.slots - 1}")

        self.voxels = VoxelGrid(slots=capacity.slots, voxels=capacity.voxels)
        self.index = FacadeIndex(capacity)
        self.H = h = cfg.headings  # yaw indices 0..H-1 (a compile-time constant of the kernels)
        self.ray_dir = ti.Vector.field(3, ti.f32, shape=(h, cfg.n_rays))
        self.ray_inv = ti.Vector.field(3, ti.f32, shape=(h, cfg.n_rays))
        rays = ray_directions(cfg)
        self.ray_dir.from_numpy(rays)
        self.ray_inv.from_numpy(inverse_directions(rays))
        self.start_rays = ti.field(ti.f32, shape=(capacity.slots, cfg.n_rays))  # readings at each start, / range
        self.move_body = ti.Vector.field(3, ti.i32, shape=len(MOVE_BODY))
        self.move_body.from_numpy(MOVE_BODY)
        self.turn = ti.field(ti.i32, shape=len(TURN))
        self.turn.from_numpy(TURN)
        self.directions = ti.Vector.field(2, ti.i32, shape=h)  # xy voxel step of a forward move per yaw
        self.directions.from_numpy(heading_vectors(h).astype(np.int32))
        units = heading_units(h)
        self.heading_scale = ti.field(ti.f32, shape=h)  # 1 / |directions[yaw]|: 1, or 1 / sqrt(2) diagonally
        self.heading_scale.from_numpy((1.0 / np.linalg.norm(heading_vectors(h), axis=1)).astype(np.float32))
        heading = np.concatenate([units, np.zeros((h, 1))], axis=1).astype(np.float32)
        self.heading_dir = ti.Vector.field(3, ti.f32, shape=h)  # unit forward ray (cos theta, sin theta, 0)
        self.heading_dir.from_numpy(heading)
        self.heading_inv = ti.Vector.field(3, ti.f32, shape=h)
        self.heading_inv.from_numpy(inverse_directions(heading))

        n = num_envs
        self.env_slot = ti.field(ti.i32, shape=n)  # the slot (city) env e flies
        self.env_slot.from_numpy(env_slots)
        self.env_slots = env_slots
        self.pos = ti.Vector.field(3, ti.i32, shape=n)  # voxel index; position in m is pos + 0.5
        self.yaw = ti.field(ti.i32, shape=n)  # 0..H-1, x 360 / H degrees, 0 faces +x
        # A cell is inspected in the current episode when its stamp equals the env's epoch (1..255):
        # a reset only bumps the epoch, and clears the stamps once every 255 episodes.
        self.inspected = ti.field(ti.u8, shape=(n, capacity.cells))
        self.epoch = ti.field(ti.i32, shape=n)
        self.remaining = ti.field(ti.i32, shape=n)  # cells left in the city
        self.b_remaining = ti.field(ti.i32, shape=(n, capacity.buildings))  # cells left per building
        self.current = ti.field(ti.i32, shape=n)  # building whose cells count now
        self.order_pos = ti.field(ti.i32, shape=n)  # position of `current` in the building order
        self.target = ti.field(ti.i32, shape=n)  # target cell (observation, toward-target reward)
        self.last_cell = ti.field(ti.i32, shape=n)  # last inspected cell, -1 at episode start
        self.steps = ti.field(ti.i32, shape=n)
        self.limit = ti.field(ti.i32, shape=n)  # the step at which this episode is truncated
        self.path = ti.field(ti.f32, shape=n)  # metres flown (1 m per axis move, sqrt(2) m per diagonal one)
        self.collisions = ti.field(ti.i32, shape=n)
        self.ep_return = ti.field(ti.f32, shape=n)
        self.term_sum = ti.field(ti.f32, shape=(n, len(REWARD_TERMS)))
        self.rays = ti.field(ti.f32, shape=(n, cfg.n_rays))  # ray readings / ray_range at the current pose
        self.rays_stale = ti.field(ti.u8, shape=n)  # 1: the pose changed since `rays` was written
        self.last_action = ti.field(ti.i32, shape=n)  # `nav` observation: -1 at an episode's start
        self.blocked = ti.field(ti.i32, shape=n)  # `nav` observation: 1 if the last move hit a building
        self.camera = cfg.inspection == "camera"
        if quality and not self.camera:
            raise ValueError("quality=True needs inspection='camera' (the paper's rule has no GSD)")
        self.quality = bool(self.camera and (num_envs <= QUALITY_MAX_ENVS if quality is None else quality))
        if self.camera:
            self._camera_fields(cfg)
        nq = n if self.quality else 1  # a placeholder without quality: no kernel reads it
        self.best_gsd = ti.field(ti.f32, shape=(nq, capacity.cells if self.quality else 1))  # mm/px, BIG: none
        self.best_incidence = ti.field(ti.f32, shape=self.best_gsd.shape)  # degrees, at the best GSD
        self.seen_step = ti.field(ti.i32, shape=self.best_gsd.shape)  # step it was inspected at, -1 never

        kw = dict(device=self.device)
        self.outputs = StepOutputs(
            obs=torch.zeros(n, self.obs_dim, dtype=torch.float32, **kw),
            reward=torch.zeros(n, dtype=torch.float32, **kw),
            terminated=torch.zeros(n, dtype=torch.bool, **kw),
            truncated=torch.zeros(n, dtype=torch.bool, **kw),
            final=torch.zeros(n, len(FINAL_STATS), dtype=torch.float32, **kw),
            pose=torch.zeros(n, 4, dtype=torch.int32, **kw),
            cell=torch.zeros(n, dtype=torch.int32, **kw),
            final_obs=torch.zeros(n, self.obs_dim, dtype=torch.float32, **kw),
        )
        for s, (c, a) in enumerate(zip(cities, arrays)):
            self._put_city(s, c, a)
        for s in range(len(cities), capacity.slots):  # spare slots hold the first city until one is set
            self._put_city(s, cities[0], arrays[0])
        if building_order is not None:
            if len(cities) > 1:
                raise ValueError("building_order is for a one-city env; use set_building_order(order, slot)")
            self.set_building_order(building_order)
        if self.capacity.slots > 1 or capacity_given:  # a pool: its swap kernels compiled now, not at a swap
            self._reset_slot(0, self.outputs.obs)
            self._move_envs(np.zeros(0, np.int32), np.zeros(0, np.int32), self.outputs.obs)
        self.reset()

    def _camera_fields(self, cfg: EnvConfig) -> None:
        """The camera's basis per yaw (forward, left, up) and its constants (`camera.camera_constants`)."""
        self.cam = SimpleNamespace(**camera_constants(cfg.camera))
        basis = camera_basis(cfg.camera, cfg.headings)
        self.cam_basis = ti.Vector.field(3, ti.f32, shape=(cfg.headings, 3))
        self.cam_basis.from_numpy(basis)

    # ------------------------------------------------------------------------------------ public API

    @property
    def single(self) -> bool:
        return self.capacity.slots == 1

    def _only(self, what: str):
        if not self.single:
            raise ValueError(f"env.{what} is one city's; this env holds {self.capacity.slots} (use env.cities[slot])")

    @property
    def city(self) -> City:
        """The city of a one-city env."""
        self._only("city")
        return self.cities[0]

    @property
    def cells(self):
        self._only("cells")
        return self.cities[0].cells

    @property
    def n_cells(self) -> int:
        self._only("n_cells")
        return int(self.pool.n_cells[0])

    @property
    def n_buildings(self) -> int:
        self._only("n_buildings")
        return int(self.pool.n_buildings[0])

    @property
    def start_pose(self) -> tuple[int, int, int, int]:
        """The city's start pose with the yaw as an index of `cfg.headings` (`City.start_pose`'s is of 4)."""
        self._only("start_pose")
        i, j, k, yaw = self.cities[0].start_pose
        return i, j, k, yaw * (self.H // 4)

    @property
    def start_poses(self) -> np.ndarray:
        """int32 `(N, 4)`: each env's start pose (its slot's city), the yaw an index of `cfg.headings`, as
        `StepOutputs.pose` gives poses (a route's first row)."""
        out = self.pool.start[self.env_slots].astype(np.int32)
        out[:, 3] *= self.H // 4
        return out

    @property
    def field_size(self) -> tuple[float, float, float]:
        self._only("field_size")
        return tuple(float(v) for v in self.cities[0].size)

    @property
    def max_steps(self) -> int:
        """The longest episode budget of any slot (a one-city env's budget)."""
        return int(max(self.cfg.episode_steps(int(n)) for n in self.pool.n_cells if n > 0))

    def slot_max_steps(self, slot: int) -> int:
        return self.cfg.episode_steps(int(self.pool.n_cells[slot]))

    def envs_of(self, slot: int) -> np.ndarray:
        """The envs flying `slot`."""
        return np.flatnonzero(self.env_slots == slot)

    def _put_city(self, slot: int, city: City | CityArrays | None, arrays: CityArrays) -> None:
        self.pool.put(slot, arrays)
        self.voxels.put(slot, arrays.clearance, arrays.size)
        self.index.put(self.pool, slot, self.cfg.episode_steps(arrays.n_cells), self.H // 4)
        self.cities[slot] = city if isinstance(city, City) else None
        self._march_start_rays(slot)

    def set_city(self, slot: int, city: City | CityArrays, obs: torch.Tensor | None = None) -> torch.Tensor:
        """Put `city` into `slot` (no recompilation: the fields keep their shapes) and start a new episode
        in every env flying that slot, writing their first observations into `obs` (default: the env's
        own); other envs go on. Raises `PoolError` when the city does not fit the slot's capacity."""
        arrays = city if isinstance(city, CityArrays) else CityArrays.from_city(city)
        self.pool.check_fits(arrays)
        self._put_city(slot, city if isinstance(city, City) else None, arrays)
        obs = self.outputs.obs if obs is None else obs
        self._reset_slot(slot, obs)
        return obs

    def set_env_slots(self, envs: Sequence[int] | np.ndarray, slots: Sequence[int] | np.ndarray,
                      obs: torch.Tensor | None = None) -> torch.Tensor:
        """Move each of `envs` to fly `slots` (same length; e.g. more drones onto a harder city) and start a
        new episode there, writing its first observation into `obs` (default: the env's own); the other envs
        go on. No recompilation."""
        envs = np.asarray(envs, dtype=np.int32).reshape(-1)
        slots = np.asarray(slots, dtype=np.int32).reshape(-1)
        if envs.shape != slots.shape:
            raise ValueError(f"set_env_slots needs one slot per env, got {len(envs)} envs and {len(slots)} slots")
        if len(envs) and (envs.min() < 0 or envs.max() >= self.num_envs or slots.min() < 0
                          or slots.max() >= self.capacity.slots):
            raise ValueError(f"envs must be in 0..{self.num_envs - 1} and slots in 0..{self.capacity.slots - 1}")
        obs = self.outputs.obs if obs is None else obs
        self.env_slots[envs] = slots
        if len(envs):
            self._move_envs(envs, slots, obs)
        return obs

    def set_building_order(self, order: list[int] | None, slot: int = 0) -> None:
        """Take the buildings of `slot`'s city in this order (paper 4.3); None: next is the one nearest to
        the drone. Applies from the next episode on."""
        a = self.pool.city_arrays(slot)
        if order is not None:
            order = [int(b) for b in order]
            if sorted(order) != list(range(a.n_buildings)):
                raise ValueError(f"building_order must list each of the {a.n_buildings} buildings once, got {order}")
        building, target, pos = start_choice(a.cell_centre, a.cell_building, a.building_first, a.building_count,
                                             a.start[:3], order, self.cfg.one_building)
        self.index._set_order(slot, order is not None, np.array(order or [0], dtype=np.int32), building, target, pos)

    def reset(self, obs: torch.Tensor | None = None) -> torch.Tensor:
        """Reset every env to its city's start pose; write and return the first observations."""
        obs = self.outputs.obs if obs is None else obs
        self._reset_all(obs)
        return obs

    def spread_starts(self, seed: int = 0, obs: torch.Tensor | None = None) -> torch.Tensor:
        """Reset every env and give each first episode a budget drawn uniformly from 1 to its `max_steps`,
        so that episodes end, and the next ones start, at different steps instead of all together. Later
        episodes have the full budget. Returns the first observations."""
        rng = np.random.default_rng(seed)
        budget = np.array([self.slot_max_steps(int(s)) for s in self.env_slots], dtype=np.int64)
        limits = (1 + np.floor(rng.random(self.num_envs) * budget)).astype(np.int32)
        obs = self.reset(obs)
        self._set_limits(np.minimum(limits, budget).astype(np.int32))
        return obs

    def step(self, actions: torch.Tensor, out: StepOutputs | None = None) -> StepOutputs:
        """Apply one action per env (int32 `(N,)`); write the results into `out` (default: own buffers)."""
        out = out or self.outputs
        self._step(actions, out.obs, out.reward, out.terminated, out.truncated, out.final, out.pose, out.cell,
                   out.final_obs)
        return out

    def inspected_flags(self, env: int) -> np.ndarray:
        """Inspected flags of one env's current episode, bool `(n_cells of its city,)` (a copy, for export)."""
        flags = torch.zeros(self.capacity.cells, dtype=torch.bool)
        self._flags_of(env, flags)
        return flags.numpy()[: int(self.pool.n_cells[self.env_slots[env]])]

    def replay(self, actions: np.ndarray) -> np.ndarray:
        """Fly env 0 through `actions` (int, may hold STAY) from its city's start pose with the env's own
        rules, in one kernel launch, ignoring `max_steps`. Stops early at a terminal step.
        Returns int32 `(T,)`: the cell inspected at each step, -1 for none, -2 after the episode ended."""
        acts = torch.as_tensor(np.asarray(actions, dtype=np.int32), device=self.device)
        cells = torch.full((len(acts),), -2, dtype=torch.int32, device=self.device)
        self._replay(acts, cells)
        return cells.cpu().numpy()

    def replay_steps(self, actions: np.ndarray) -> np.ndarray:
        """`replay` env 0 and return, per cell of its city, the route row at which it was inspected (-1
        never); with the camera several cells can share a row (needs `quality`)."""
        if self.camera and not self.quality:
            raise ValueError("replay_steps with the camera needs the per-cell record: build the env with quality=True")
        cells = self.replay(actions)
        n = int(self.pool.n_cells[self.env_slots[0]])
        if self.camera:
            return self.cell_quality(0)["step"].astype(np.int64)
        out = np.full(n, -1, dtype=np.int64)
        steps = np.flatnonzero(cells >= 0)
        out[cells[steps]] = steps + 1  # action t leads to route row t + 1
        return out

    def cell_quality(self, env: int) -> dict[str, np.ndarray]:
        """Camera inspection with `quality`: per cell of env `env`'s city in its current episode, `gsd_mm`
        (best GSD of the views that counted, mm/px, NaN never seen), `incidence_deg` (at that view) and
        `step` (the step it was inspected at, -1 never)."""
        if not self.quality:
            raise ValueError("cell_quality needs inspection='camera' and an env built with quality (at most "
                             f"{QUALITY_MAX_ENVS} envs by default)")
        n = int(self.pool.n_cells[self.env_slots[env]])
        gsd = self.best_gsd.to_numpy()[env, :n].astype(np.float64)
        seen = gsd < BIG / 2
        return {"gsd_mm": np.where(seen, gsd, np.nan),
                "incidence_deg": np.where(seen, self.best_incidence.to_numpy()[env, :n], np.nan),
                "step": self.seen_step.to_numpy()[env, :n].astype(np.int64)}

    def episode_stats(self, env: int = 0) -> dict[str, float]:
        """Statistics of env `env`'s current episode so far (named like FINAL_STATS, less success)."""
        remaining = self.remaining.to_numpy()[env]
        n_cells = int(self.pool.n_cells[self.env_slots[env]])
        return {
            "coverage": 1.0 - remaining / n_cells,
            "path_length_m": float(self.path.to_numpy()[env]),
            "steps": int(self.steps.to_numpy()[env]),
            "collisions": int(self.collisions.to_numpy()[env]),
            "return": float(self.ep_return.to_numpy()[env]),
        }

    # ------------------------------------------------------------------------------------ kernels

    @ti.kernel
    def _march_start_rays(self, slot: ti.i32):
        for _ in range(1):
            p = self.index.start[slot]
            self.march_rays(slot, ti.math.ivec3(p[0], p[1], p[2]), p[3], self.start_rays, slot, 0)

    @ti.kernel
    def _reset_all(self, obs: ti.types.ndarray()):
        for e in range(self.num_envs):
            self.reset_env(e)
            self.write_obs(e, obs)

    @ti.kernel
    def _reset_slot(self, slot: ti.i32, obs: ti.types.ndarray()):
        """A new city in `slot`: its envs' stamps cleared (the old city's cells are not the new one's)."""
        for e in range(self.num_envs):
            if self.env_slot[e] == slot:
                self.restart_in_new_city(e)
                self.write_obs(e, obs)

    @ti.kernel
    def _move_envs(self, envs: ti.types.ndarray(), slots: ti.types.ndarray(), obs: ti.types.ndarray()):
        for n in range(envs.shape[0]):
            e = envs[n]
            self.env_slot[e] = slots[n]
            self.restart_in_new_city(e)
            self.write_obs(e, obs)

    @ti.kernel
    def _set_limits(self, limits: ti.types.ndarray()):
        for e in range(self.num_envs):
            self.limit[e] = limits[e]

    @ti.kernel
    def _step(
        self,
        actions: ti.types.ndarray(),
        obs: ti.types.ndarray(),
        reward: ti.types.ndarray(),
        terminated: ti.types.ndarray(),
        truncated: ti.types.ndarray(),
        final: ti.types.ndarray(),
        pose: ti.types.ndarray(),
        cell: ti.types.ndarray(),
        final_obs: ti.types.ndarray(),
    ):
        for e in range(self.num_envs):
            r, out_of_range, success, inspected = self.advance(e, actions[e])
            # --- dones and rewards
            reward[e] = r
            term = out_of_range or success
            trunc = (not term) and self.steps[e] >= self.limit[e]
            terminated[e] = ti.cast(term, ti.u1)
            truncated[e] = ti.cast(trunc, ti.u1)
            pose[e, 0], pose[e, 1], pose[e, 2], pose[e, 3] = self.pos[e][0], self.pos[e][1], self.pos[e][2], self.yaw[e]
            cell[e] = inspected
            # --- auto-reset finished envs, recording the final observation and statistics first
            if term or trunc:
                s = self.env_slot[e]
                self.write_obs(e, final_obs)
                final[e, STAT["success"]] = ti.cast(success, ti.f32)
                n_cells = self.index.n_cells[s]
                final[e, STAT["coverage"]] = ti.cast(n_cells - self.remaining[e], ti.f32) / n_cells
                final[e, STAT["path_length_m"]] = self.path[e]
                final[e, STAT["steps"]] = ti.cast(self.steps[e], ti.f32)
                final[e, STAT["collisions"]] = ti.cast(self.collisions[e], ti.f32)
                final[e, STAT["return"]] = self.ep_return[e]
                for t in ti.static(range(len(REWARD_TERMS))):
                    final[e, FIRST_TERM_STAT + t] = self.term_sum[e, t]
                if ti.static("reset" in self.profile_off):
                    p = self.index.start[s]
                    self.pos[e] = ti.math.ivec3(p[0], p[1], p[2])
                    self.yaw[e], self.steps[e] = p[3], 0
                else:
                    self.reset_env(e)
            # --- observation
            self.write_obs(e, obs)

    @ti.kernel
    def _flags_of(self, e: ti.i32, flags: ti.types.ndarray()):
        for c in range(self.index.n_cells[self.env_slot[e]]):
            flags[c] = ti.cast(self.is_inspected(e, c), ti.u1)

    @ti.kernel
    def _replay(self, actions: ti.types.ndarray(), cells: ti.types.ndarray()):
        for _ in range(1):  # one serial pass over time for env 0
            self.reset_env(0)
            for t in range(actions.shape[0]):
                _r, out_of_range, success, cell = self.advance(0, actions[t])
                cells[t] = cell
                if out_of_range or success:
                    break

    # ------------------------------------------------------------------------------------ helpers

    @ti.func
    def centre(self, e, c) -> ti.math.vec3:
        """Centre (m) of cell `c` of env `e`'s city."""
        return self.index.centre[self.index.cell_off[self.env_slot[e]] + c]

    @ti.func
    def cell_building(self, e, c) -> ti.i32:
        return self.index.building[self.index.cell_off[self.env_slot[e]] + c]

    @ti.func
    def advance(self, e, a):
        """Apply action `a` to env `e`: move or collide, inspect, reward. Returns
        `(reward, out_of_range, success, inspected cell or -1)`; no reset, no outputs."""
        s = self.env_slot[e]
        # --- move or collide
        p = self.drone_position(e)
        to_target = self.centre(e, self.target[e]) - p
        delta = self.move_delta(self.yaw[e], a)
        self.yaw[e] = (self.yaw[e] + self.turn[a] + self.H) % self.H
        if ti.static(self.cfg.obs_preset == "nav"):
            self.last_action[e] = a if a < N_ACTIONS else -1  # STAY (route replay) is no action
            self.blocked[e] = 0
        if self.turn[a] != 0:
            self.rays_stale[e] = 1
        out_of_range = 0
        moved = 0
        length = ti.f32(1.0)  # m
        if ti.static(self.H == 8):
            if delta[0] != 0 and delta[1] != 0:
                length = ti.f32(SQRT2)
        if delta.any():
            result = self.voxels.move_in(s, self.pos[e], delta)
            if result == 1:
                out_of_range = 1
            elif result == 2:
                self.collisions[e] += 1
                if ti.static(self.cfg.obs_preset == "nav"):
                    self.blocked[e] = 1
            else:
                self.pos[e] += delta
                self.path[e] += length
                moved = 1
                self.rays_stale[e] = 1
        self.steps[e] += 1
        r = self.add_reward(e, TERM["per_step"], ti.f32(self.cfg.rewards.per_step))
        if moved:
            norm = to_target.norm()
            if norm > 0:
                cos = ti.cast(delta, ti.f32).dot(to_target) / (norm * length)  # length 1: as before
                r += self.add_reward(e, TERM["toward_target"], ti.f32(self.cfg.rewards.toward_target) * cos)
        success = 0
        cell = -1
        if out_of_range:
            r += self.add_reward(e, TERM["out_of_range"], ti.f32(self.cfg.rewards.out_of_range))
        else:
            if ti.static(self.camera):
                # --- inspect with the camera: every new cell in view, each with its reward term
                r_cells = ti.f32(0.0)
                if ti.static("inspection" not in self.profile_off):
                    r_cells, cell = self.camera_scan(e, self.pos[e], self.yaw[e], True)
                if cell >= 0:
                    r += self.add_reward(e, TERM["cells"], r_cells)
                    if self.remaining[e] == 0:
                        r += self.add_reward(e, TERM["all_done"], ti.f32(self.cfg.rewards.all_done))
                        success = 1
                    else:
                        self.after_inspection(e, self.last_cell[e])
            else:
                # --- inspect with the forward ray
                if ti.static("inspection" not in self.profile_off):
                    cell = self.cell_in_view(e)
                if cell >= 0:
                    r += self.add_reward(e, TERM["cells"], self.inspect(e, cell))
                    if self.remaining[e] == 0:
                        r += self.add_reward(e, TERM["all_done"], ti.f32(self.cfg.rewards.all_done))
                        success = 1
                    else:
                        self.after_inspection(e, cell)
            if ti.static(self.cfg.target_method == "A"):
                if not success:
                    scope = self.current[e] if ti.static(self.cfg.one_building) else -1
                    self.target[e] = self.nearest_cell_of(scope, self.drone_position(e), e)
                    if ti.static(not self.cfg.one_building):
                        self.current[e] = self.cell_building(e, self.target[e])
        self.ep_return[e] += r
        return r, out_of_range, success, cell

    @ti.func
    def move_delta(self, yaw, a) -> ti.math.ivec3:
        """The voxel step of action `a` at yaw index `yaw`: `MOVE_BODY[a]` on (forward, left, up)."""
        f = self.directions[yaw]
        left = self.directions[(yaw + self.H // 4) % self.H]
        mb = self.move_body[a]
        return ti.math.ivec3(mb[0] * f[0] + mb[1] * left[0], mb[0] * f[1] + mb[1] * left[1], mb[2])

    @ti.func
    def add_reward(self, e, term: ti.template(), value) -> ti.f32:
        """The one way a reward enters a step: add `value` to env `e`'s episode sum of term `term` (a
        column of `TERM`) and return it, for the caller to add to the step's reward."""
        self.term_sum[e, term] += value
        return value

    @ti.func
    def drone_position(self, e) -> ti.math.vec3:
        return ti.cast(self.pos[e], ti.f32) + 0.5

    @ti.func
    def reset_env(self, e):
        """Back to the start pose of the env's city with nothing inspected."""
        s = self.env_slot[e]
        p = self.index.start[s]
        self.pos[e] = ti.math.ivec3(p[0], p[1], p[2])
        self.yaw[e] = p[3]
        self.epoch[e] += 1
        if self.epoch[e] > 255:
            for c in range(self.index.n_cells[s]):
                self.inspected[e, c] = ti.u8(0)
            self.epoch[e] = 1
        restore = self.remaining[e] != self.index.n_cells[s]  # nothing inspected: b_remaining holds the counts
        if ti.static(self.legacy):
            restore = True
        if restore:
            b0 = self.index.building_off[s]
            for b in range(self.index.n_buildings[s]):
                self.b_remaining[e, b] = self.index.count[b0 + b]
        for t in ti.static(range(len(REWARD_TERMS))):
            self.term_sum[e, t] = 0.0
        if ti.static(self.quality):
            for c in range(self.index.n_cells[s]):
                self.best_gsd[e, c] = ti.f32(BIG)
                self.best_incidence[e, c] = 0.0
                self.seen_step[e, c] = -1
        if ti.static(not self.legacy):
            for r in range(self.n_rays):
                self.rays[e, r] = self.start_rays[s, r]
            self.rays_stale[e] = 0
        self.remaining[e] = self.index.n_cells[s]
        self.steps[e] = 0
        self.limit[e] = self.index.max_steps[s]
        self.path[e] = 0
        self.collisions[e] = 0
        self.ep_return[e] = 0.0
        self.last_cell[e] = -1
        self.last_action[e] = -1
        self.blocked[e] = 0
        self.order_pos[e] = self.index.start_order_pos[s]
        self.current[e] = self.index.start_building[s]
        self.target[e] = self.index.start_target[s]

    @ti.func
    def restart_in_new_city(self, e):
        """Reset env `e` whose slot's city changed: the old city's stamps and per-building counts do not
        apply to the new one."""
        for c in range(self.inspected.shape[1]):
            self.inspected[e, c] = ti.u8(0)
        self.epoch[e] = 0
        self.remaining[e] = -1  # forces reset_env to restore the per-building counts
        self.reset_env(e)

    @ti.func
    def is_inspected(self, e, c) -> ti.i32:
        return ti.cast(self.inspected[e, c], ti.i32) == self.epoch[e]

    @ti.func
    def nearest_cell_of(self, b, p, e) -> ti.i32:
        """Uninspected cell nearest to `p` (squared metres, ties to the lower index): of building `b`,
        or of the whole city when `b` is -1. Returns -1 when there is none."""
        s = self.env_slot[e]
        c0 = self.index.cell_off[s]
        lo, hi = 0, self.index.n_cells[s]
        if b >= 0:
            k = self.index.building_off[s] + b
            lo = self.index.first[k]
            hi = lo + self.index.count[k]
        best, best_d2 = -1, ti.f32(MISS)
        if ti.static("target" in self.profile_off):
            lo, hi, best = 0, 0, self.target[e]
        for c in range(lo, hi):
            if not self.is_inspected(e, c):
                q = self.index.centre[c0 + c] - p
                d2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2]
                if d2 < best_d2:
                    best, best_d2 = c, d2
        return best

    @ti.func
    def cell_in_view(self, e) -> ti.i32:
        """New cell inspected by the forward ray this step, or -1 (paper 2.3 with the 3.4 restriction)."""
        return self.cell_seen(e, self.pos[e], self.yaw[e])

    @ti.func
    def cell_seen(self, e, at, yaw) -> ti.i32:
        """The new cell that counts which env `e`'s forward ray would inspect from free voxel `at` facing
        `yaw`, or -1 (with the camera: the first such cell in view)."""
        if ti.static(self.camera):
            _r, first = self.camera_scan(e, at, yaw, False)
            return first
        s = self.env_slot[e]
        cell, c = -1, -1
        if ti.static(self.H == 4):  # axis rays: the entry face is always the one facing the drone
            f = self.directions[yaw]
            d = ti.math.vec3(ti.cast(f[0], ti.f32), ti.cast(f[1], ti.f32), 0.0)
            t, v = self.voxels.march_in(s, at, d, d, ti.f32(self.cfg.inspect_distance))
            if t <= self.cfg.inspect_distance:
                c = self.index.cell_of_face(s, v, (yaw + 2) % 4)
        else:
            d, inv = self.heading_dir[yaw], self.heading_inv[yaw]
            t, v = self.voxels.march_in(s, at, d, inv, ti.f32(self.cfg.inspect_distance))
            if t <= self.cfg.inspect_distance:
                face = self.voxels.entry_face_in(s, v, ti.cast(at, ti.f32) + 0.5, d, inv, t)
                if face >= 0:
                    c = self.index.cell_of_face(s, v, face)
        if c >= 0:
            if not self.is_inspected(e, c):
                if ti.static(self.cfg.one_building):
                    if self.cell_building(e, c) == self.current[e]:
                        cell = c
                else:
                    cell = c
        return cell

    @ti.func
    def camera_scan(self, e, at, yaw, inspect: ti.template()):
        """The camera at free voxel `at` facing `yaw`: with `inspect`, inspect every new cell that counts
        in view (in cell order, each with its reward term, `inspect`) and return `(reward sum, first new
        cell or -1)`; without, only find the first such cell (`(0, cell)`), inspecting nothing.

        Work bound: with `one_building` only the current building's cells (contiguous) are looked at, and
        only buildings whose box of cell centres is within the camera's reach. Per cell the
        cheapest test first: already inspected, distance, frustum, incidence, then the occlusion march."""
        s = self.env_slot[e]
        p = ti.cast(at, ti.f32) + 0.5
        fwd, left, up = self.cam_basis[yaw, 0], self.cam_basis[yaw, 1], self.cam_basis[yaw, 2]
        bo, c0 = self.index.building_off[s], self.index.cell_off[s]
        b_lo, b_hi = 0, self.index.n_buildings[s]
        if ti.static(self.cfg.one_building):
            b_lo, b_hi = self.current[e], self.current[e] + 1
        reward, first = ti.f32(0.0), -1
        for b in range(b_lo, b_hi):
            if ti.static(not inspect):
                if first >= 0:
                    break
            # the building's box of cell centres within reach (exact: a farther cell fails the range test)
            gap = ti.max(self.index.box_lo[bo + b] - p, 0.0) + ti.max(p - self.index.box_hi[bo + b], 0.0)
            if gap[0] * gap[0] + gap[1] * gap[1] + gap[2] * gap[2] <= ti.f32(self.cam.reach2):
                lo = self.index.first[bo + b]
                for c in range(lo, lo + self.index.count[bo + b]):
                    new = not self.is_inspected(e, c)
                    if new or ti.static(self.quality and inspect):
                        q = self.index.centre[c0 + c] - p
                        d2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2]
                        if ti.f32(self.cam.min2) <= d2 <= ti.f32(self.cam.reach2):
                            x = q[0] * fwd[0] + q[1] * fwd[1] + q[2] * fwd[2]
                            y = q[0] * left[0] + q[1] * left[1] + q[2] * left[2]
                            z = q[0] * up[0] + q[1] * up[1] + q[2] * up[2]
                            if x > 0 and ti.abs(y) <= x * ti.f32(self.cam.tan_h) and ti.abs(z) <= x * ti.f32(self.cam.tan_v):
                                n = self.index.normal[c0 + c]
                                d = ti.sqrt(d2)
                                facing = -(q[0] * n[0] + q[1] * n[1] + q[2] * n[2])
                                if facing >= ti.f32(self.cam.cos_incidence) * d and self.unoccluded(s, at, q, d, self.index.centre[c0 + c], n):
                                    if ti.static(inspect):
                                        if new:
                                            reward += self.inspect(e, c)
                                            if first < 0:
                                                first = c
                                        if ti.static(self.quality):
                                            gsd = d * ti.f32(self.cam.gsd_per_m)
                                            if gsd < self.best_gsd[e, c]:
                                                self.best_gsd[e, c] = gsd
                                                cos = ti.min(facing / d, 1.0)
                                                self.best_incidence[e, c] = ti.acos(cos) * ti.f32(180.0 / np.pi)
                                            if new:
                                                self.seen_step[e, c] = self.steps[e]
                                    else:
                                        first = c
                                        break
        return reward, first

    @ti.func
    def unoccluded(self, s, at, q, d, centre, n) -> ti.i32:
        """Whether the march from the centre of voxel `at` along `q` (length `d` m) enters no building voxel
        before `d` (the `rays` DDA; the tolerance of `camera.occlusion_tol_m` for the cell's centre and normal)."""
        u = q / d
        inv = ti.math.vec3(0.0)
        for a in ti.static(range(3)):
            if u[a] != 0:
                inv[a] = 1.0 / u[a]
        t, _v = self.voxels.march_in(s, at, u, inv, d + ti.f32(0.5))
        tol = ti.f32(WALL_OCCLUSION_TOL_M)
        if (n[1] == 0 and ti.floor(centre[0]) == centre[0]) or (n[0] == 0 and ti.floor(centre[1]) == centre[1]):
            tol = ti.f32(OCCLUSION_TOL_M)
        return t >= d - tol

    @ti.func
    def inspect(self, e, cell) -> ti.f32:
        """Mark `cell` inspected and return its reward (Table 1, see `config`)."""
        c0 = self.index.cell_off[self.env_slot[e]]
        self.inspected[e, cell] = ti.cast(self.epoch[e], ti.u8)
        self.remaining[e] -= 1
        self.b_remaining[e, self.index.building[c0 + cell]] -= 1
        coef = ti.f32(self.cfg.rewards.other_cell)
        dist = ti.f32(1.0)
        prev = self.last_cell[e]
        if prev >= 0:
            q = self.index.centre[c0 + cell] - self.index.centre[c0 + prev]
            dist = ti.max(ti.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2]), 1.0)
            if self.index.building[c0 + prev] == self.index.building[c0 + cell] and \
                    self.index.row[c0 + prev] == self.index.row[c0 + cell]:
                coef = ti.f32(self.cfg.rewards.same_row_cell)
        self.last_cell[e] = cell
        return coef / (dist * dist * dist)

    @ti.func
    def after_inspection(self, e, cell):
        """Advance the current building when it is complete, then choose the target (methods B, C)."""
        s = self.env_slot[e]
        p = self.drone_position(e)
        if ti.static(self.cfg.one_building):
            if self.b_remaining[e, self.current[e]] == 0:
                if self.index.use_order[s]:
                    b0 = self.index.building_off[s]
                    k = self.order_pos[e] + 1
                    while self.b_remaining[e, self.index.order[b0 + k]] == 0:
                        k += 1
                    self.order_pos[e] = k
                    self.current[e] = self.index.order[b0 + k]
                else:
                    self.current[e] = self.cell_building(e, self.nearest_cell_of(-1, p, e))
        scope = self.current[e] if ti.static(self.cfg.one_building) else -1
        if ti.static(self.cfg.target_method == "B"):
            reached = cell == self.target[e]
            if ti.static(self.camera):  # several cells a step: the target may be one of the others
                reached = self.is_inspected(e, self.target[e])
            if reached or self.cell_building(e, self.target[e]) != self.current[e]:
                self.target[e] = self.nearest_cell_of(scope, self.centre(e, cell), e)
        elif ti.static(self.cfg.target_method == "C"):
            self.target[e] = self.nearest_cell_of(scope, p, e)
        if ti.static(not self.cfg.one_building):
            self.current[e] = self.cell_building(e, self.target[e])

    @ti.func
    def write_obs(self, e, obs: ti.template()):
        """Write env `e`'s observation; slot layouts in `config.observation_layout`."""
        s = self.env_slot[e]
        p = self.drone_position(e)
        target = self.target[e]
        to_target = self.centre(e, target) - p
        yaw = self.yaw[e]
        size = ti.cast(self.index.size[s], ti.f32)
        if ti.static("observation" in self.profile_off):
            pass
        elif ti.static(self.cfg.obs_preset == "paper"):
            for a in ti.static(range(3)):
                obs[e, ti.static(self.slot["position"] + a)] = p[a] / size[a]
                obs[e, ti.static(self.slot["to_target"] + a)] = to_target[a] / size[a]
            obs[e, ti.static(self.slot["yaw"])] = ti.cast(yaw, ti.f32) * ti.static(1.0 / self.H)
        else:  # "body" and "nav"
            # forward and left are the integer heading vectors times their scale (1 or 1 / sqrt(2)): the
            # products are exact, so the sums round the same in the reference
            f = ti.cast(self.directions[yaw], ti.f32)
            left = ti.cast(self.directions[(yaw + self.H // 4) % self.H], ti.f32)
            body = ti.math.vec3(to_target[0] * f[0] + to_target[1] * f[1],
                                to_target[0] * left[0] + to_target[1] * left[1], to_target[2])
            if ti.static(self.H == 8):
                body[0] *= self.heading_scale[yaw]
                body[1] *= self.heading_scale[yaw]
            d = to_target.norm()
            for a in ti.static(range(3)):
                obs[e, ti.static(self.slot["to_target_dir"] + a)] = body[a] / d if d > 0 else 0.0
            obs[e, ti.static(self.slot["to_target_distance"])] = d / (d + TARGET_DISTANCE_SCALE_M)
            rel = ti.math.vec2(0.0)
            if ti.static(self.H == 4):  # the cell's direction index relative to the yaw, as before
                normal = self.index.direction[self.index.cell_off[s] + target]
                rel = ti.cast(self.directions[(normal - yaw + 4) % 4], ti.f32)
            else:  # the cell's true outward normal in the drone's frame
                n = self.index.normal[self.index.cell_off[s] + target]
                rel = ti.math.vec2(n[0] * f[0] + n[1] * f[1], n[0] * left[0] + n[1] * left[1]) * self.heading_scale[yaw]
            obs[e, ti.static(self.slot["target_normal"])] = rel[0]
            obs[e, ti.static(self.slot["target_normal"] + 1)] = rel[1]
            obs[e, ti.static(self.slot["altitude"])] = p[2] / size[2]
            if ti.static(self.cfg.obs_preset == "nav"):
                self.write_nav(e, s, obs)
        rays = ti.static(self.slot["rays"])
        if ti.static(self.legacy):
            self.march_rays(s, self.pos[e], yaw, obs, e, rays)
        else:
            if self.rays_stale[e]:
                if ti.static("rays" not in self.profile_off):
                    self.march_rays(s, self.pos[e], yaw, self.rays, e, 0)
                self.rays_stale[e] = 0
            if ti.static("observation" not in self.profile_off):
                for r in range(self.n_rays):
                    obs[e, rays + r] = self.rays[e, r]

    @ti.func
    def write_nav(self, e, s, obs: ti.template()):
        """The `nav` preset's slots past the body ones (`config.observation_layout`)."""
        v, yaw = self.pos[e], self.yaw[e]
        f = self.directions[yaw]
        left = self.directions[(yaw + self.H // 4) % self.H]
        free0, view0 = ti.static(self.slot["free_moves"], self.slot["view_cells"])
        for a in range(MOVE_ACTIONS):  # runtime loops: each helper is inlined once, not unrolled
            delta = self.move_delta(yaw, a)
            w = v + delta
            free = ti.cast(self.voxels.move_in(s, v, delta) == 0, ti.i32)
            obs[e, free0 + a] = ti.cast(free, ti.f32)
            seen = 0
            if free:
                seen = ti.cast(self.cell_seen(e, w, yaw) >= 0, ti.i32)
            obs[e, view0 + 3 + a] = ti.cast(seen, ti.f32)
        for r in range(3):  # turned left (yaw + 1), behind (yaw + H / 2), turned right (yaw - 1)
            turned = (yaw + 1 + r * (self.H // 2 - 1)) % self.H
            obs[e, view0 + r] = ti.cast(self.cell_seen(e, v, turned) >= 0, ti.f32)
        last0 = ti.static(self.slot["last_action"])
        for a in range(N_ACTIONS):
            obs[e, last0 + a] = ti.cast(self.last_action[e] == a, ti.f32)
        obs[e, ti.static(self.slot["blocked"])] = ti.cast(self.blocked[e], ti.f32)
        hx, hy, hz = ti.static(PATCH_HALF)
        ny, nz = ti.static(2 * hy + 1, 2 * hz + 1)
        patch0 = ti.static(self.slot["patch"])
        for n in range((2 * hx + 1) * ny * nz):  # forward-major, then left, then up
            i, j, k = n // (ny * nz) - hx, (n // nz) % ny - hy, n % nz - hz
            w = v + ti.math.ivec3(i * f[0] + j * left[0], i * f[1] + j * left[1], k)
            obs[e, patch0 + n] = ti.cast(self.voxels.solid_in(s, w), ti.f32)

    @ti.func
    def march_rays(self, s, v, yaw, out: ti.template(), row, first: ti.template()):
        """Every ray's reading from voxel `v` of slot `s` with yaw index `yaw` (distance / ray_range, 1.0
        for none) into `out[row, first + r]`."""
        rng = ti.f32(self.cfg.ray_range)
        all_miss = False
        if ti.static(not self.legacy):
            all_miss = self.voxels.all_miss_in(s, v, rng)
        for r in range(self.n_rays):
            reading = ti.f32(1.0)
            if not all_miss:
                t, _v = self.voxels.march_in(s, v, self.ray_dir[yaw, r], self.ray_inv[yaw, r], rng)
                reading = ti.min(t, rng) / rng
            out[row, first + r] = reading
