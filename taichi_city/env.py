"""The batched inspection environment: N drones in one voxelised city, stepped by one Taichi kernel.

Step order per env (one parallel loop over envs): action -> move or collide -> inspect with the forward
ray -> rewards -> dones -> on done, record the final statistics and reset (auto-reset) -> observation.
The observation returned for a finished env is the first one of its next episode (Gymnasium's
same-step auto-reset). What the reset would erase is handed out beside it, as gymnax does: `final` holds
the finished episode's statistics, `final_obs` the observation of the state the action reached, `pose`
that state's pose (what a route records) and `cell` the facade cell the action inspected (-1 for none).
`final` and `final_obs` are written only for envs that finished on this step; their other rows keep
whatever they held (read them through `terminated | truncated`).

Zero copy: actions and every `StepOutputs` tensor are allocated once; the kernel takes them as
`ti.types.ndarray()` and writes in place. `step()` accepts other tensors of the same shape (for example
views of a rollout buffer) to write into instead.
"""


from dataclasses import dataclass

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
    TARGET_DISTANCE_SCALE_M,
    TERM,
    TURN,
    EnvConfig,
    inverse_directions,
    obs_dim,
    observation_layout,
    ray_directions,
)
from .facades import DIRECTIONS, FacadeCells
from .rays import MISS, VoxelGrid

__all__ = ["ACTIONS", "MOVE_BODY", "PROFILE_PARTS", "STAY", "TURN", "FacadeIndex", "InspectionEnv", "StepOutputs"]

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
    """int32 `(N,)`: the facade cell the action inspected, -1 for none."""
    final_obs: torch.Tensor
    """float32 `(N, obs_dim)`: the observation of the state the action reached; rows of finished envs only."""


@ti.data_oriented
class FacadeIndex:
    """Facade cells in Taichi fields: centres, owners, rows, per-building ranges, face lookup."""

    def __init__(self, cells: FacadeCells):
        self.n = cells.n
        self.n_buildings = cells.n_buildings
        self.centre = ti.Vector.field(3, ti.f32, shape=cells.n)  # m
        self.building = ti.field(ti.i32, shape=cells.n)
        self.row = ti.field(ti.i32, shape=cells.n)
        self.direction = ti.field(ti.i32, shape=cells.n)  # outward normal, as a yaw index
        self.first = ti.field(ti.i32, shape=cells.n_buildings)
        self.count = ti.field(ti.i32, shape=cells.n_buildings)
        self.column_base = ti.field(ti.i32, shape=cells.column_base.shape)
        self.slot_cell = ti.field(ti.i32, shape=len(cells.slot_cell))
        self.centre.from_numpy(cells.centre)
        self.building.from_numpy(cells.building)
        self.row.from_numpy(cells.row)
        self.direction.from_numpy(cells.direction)
        self.first.from_numpy(cells.first)
        self.count.from_numpy(cells.count)
        self.column_base.from_numpy(cells.column_base)
        self.slot_cell.from_numpy(cells.slot_cell)

    @ti.func
    def cell_of_face(self, v, normal_dir) -> ti.i32:
        cell = -1
        base = self.column_base[v[0], v[1], normal_dir]
        if base >= 0:
            cell = self.slot_cell[base + v[2]]
        return cell


@ti.data_oriented
class InspectionEnv:
    """`num_envs` drones inspecting the facades of one city; see the module docstring for the contract."""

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
        city: City,
        num_envs: int,
        cfg: EnvConfig | None = None,
        device: str = "cpu",
        building_order: list[int] | None = None,
    ):
        self.city, self.cfg, self.num_envs = city, cfg or EnvConfig(), num_envs
        cfg = self.cfg
        self.device = torch.device(device)
        self.cells = city.cells
        self.voxels = VoxelGrid(city.grid)
        self.index = FacadeIndex(self.cells)
        self.n_cells, self.n_buildings = self.cells.n, self.cells.n_buildings
        self.max_steps = cfg.episode_steps(self.n_cells)
        self.obs_dim = obs_dim(cfg)
        self.slot = {name: slots.start for name, slots, _ in observation_layout(cfg)}  # first index per slot
        self.n_rays = cfg.n_rays
        self.field_size = tuple(float(s) for s in city.size)
        self.start_pose = city.start_pose  # voxel i, j, k, yaw index; compile-time constants in reset_env

        self.ray_dir = ti.Vector.field(3, ti.f32, shape=(4, cfg.n_rays))
        self.ray_inv = ti.Vector.field(3, ti.f32, shape=(4, cfg.n_rays))
        rays = ray_directions(cfg)
        self.ray_dir.from_numpy(rays)
        self.ray_inv.from_numpy(inverse_directions(rays))
        self.start_rays = ti.field(ti.f32, shape=(1, cfg.n_rays))  # readings at the start pose, / ray_range
        self.move_body = ti.Vector.field(3, ti.i32, shape=len(MOVE_BODY))
        self.move_body.from_numpy(MOVE_BODY)
        self.turn = ti.field(ti.i32, shape=len(TURN))
        self.turn.from_numpy(TURN)
        self.directions = ti.Vector.field(2, ti.i32, shape=4)
        self.directions.from_numpy(DIRECTIONS.astype(np.int32))
        self.order = ti.field(ti.i32, shape=self.n_buildings)
        self.use_order = ti.field(ti.i32, shape=())
        self.start_building = ti.field(ti.i32, shape=())  # current building at episode start
        self.start_order_pos = ti.field(ti.i32, shape=())  # its position in the building order
        self.start_target = ti.field(ti.i32, shape=())  # target cell at episode start
        self.set_building_order(building_order)

        n = num_envs
        self.pos = ti.Vector.field(3, ti.i32, shape=n)  # voxel index; position in m is pos + 0.5
        self.yaw = ti.field(ti.i32, shape=n)  # 0..3, x 90 degrees, 0 faces +x
        # A cell is inspected in the current episode when its stamp equals the env's epoch (1..255):
        # a reset only bumps the epoch, and clears the stamps once every 255 episodes.
        self.inspected = ti.field(ti.u8, shape=(n, self.n_cells))
        self.epoch = ti.field(ti.i32, shape=n)
        self.remaining = ti.field(ti.i32, shape=n)  # cells left in the city
        self.b_remaining = ti.field(ti.i32, shape=(n, self.n_buildings))  # cells left per building
        self.current = ti.field(ti.i32, shape=n)  # building whose cells count now
        self.order_pos = ti.field(ti.i32, shape=n)  # position of `current` in the building order
        self.target = ti.field(ti.i32, shape=n)  # target cell (observation, toward-target reward)
        self.last_cell = ti.field(ti.i32, shape=n)  # last inspected cell, -1 at episode start
        self.steps = ti.field(ti.i32, shape=n)
        self.path = ti.field(ti.i32, shape=n)  # metres flown (1 m per successful move)
        self.collisions = ti.field(ti.i32, shape=n)
        self.ep_return = ti.field(ti.f32, shape=n)
        self.term_sum = ti.field(ti.f32, shape=(n, len(REWARD_TERMS)))
        self.rays = ti.field(ti.f32, shape=(n, cfg.n_rays))  # ray readings / ray_range at the current pose
        self.rays_stale = ti.field(ti.u8, shape=n)  # 1: the pose changed since `rays` was written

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
        self._march_start_rays()
        self.reset()

    # ------------------------------------------------------------------------------------ public API

    def set_building_order(self, order: list[int] | None) -> None:
        """Take buildings in this order (paper 4.3); None: next is the one nearest to the drone."""
        if order is not None:
            order = [int(b) for b in order]
            if sorted(order) != list(range(self.n_buildings)):
                raise ValueError(
                    f"building_order must list each of the {self.n_buildings} buildings once, got {order}"
                )
            self.order.from_numpy(np.array(order, dtype=np.int32))
        self.use_order[None] = order is not None
        # Nothing is inspected at an episode's start, so its building and target are the same every time.
        start = np.array(self.city.start_voxel, dtype=np.float32) + np.float32(0.5)
        q = self.cells.centre - start
        d2 = q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2]
        first = int(np.argmin(d2))
        building, target, order_pos = int(self.cells.building[first]), first, 0
        if self.cfg.one_building and order is not None:
            # The first building in the order that has facade cells (a fully enclosed one has none).
            order_pos = next(k for k, b in enumerate(order) if self.cells.count[b] > 0)
            building = order[order_pos]
            lo = self.cells.first[building]
            target = lo + int(np.argmin(d2[lo : lo + self.cells.count[building]]))
        self.start_building[None], self.start_target[None] = building, target
        self.start_order_pos[None] = order_pos

    def reset(self, obs: torch.Tensor | None = None) -> torch.Tensor:
        """Reset every env to the start pose; write and return the first observations."""
        obs = self.outputs.obs if obs is None else obs
        self._reset_all(obs)
        return obs

    def step(self, actions: torch.Tensor, out: StepOutputs | None = None) -> StepOutputs:
        """Apply one action per env (int32 `(N,)`); write the results into `out` (default: own buffers)."""
        out = out or self.outputs
        self._step(actions, out.obs, out.reward, out.terminated, out.truncated, out.final, out.pose, out.cell,
                   out.final_obs)
        return out

    def inspected_flags(self, env: int) -> np.ndarray:
        """Inspected flags of one env's current episode, bool `(n_cells,)` (a copy, for export)."""
        flags = torch.zeros(self.n_cells, dtype=torch.bool)
        self._flags_of(env, flags)
        return flags.numpy()

    def replay(self, actions: np.ndarray) -> np.ndarray:
        """Fly env 0 through `actions` (int, may hold STAY) from the city's start pose with the env's own
        rules, in one kernel launch, ignoring `max_steps`. Stops early at a terminal step.
        Returns int32 `(T,)`: the cell inspected at each step, -1 for none, -2 after the episode ended."""
        acts = torch.as_tensor(np.asarray(actions, dtype=np.int32), device=self.device)
        cells = torch.full((len(acts),), -2, dtype=torch.int32, device=self.device)
        self._replay(acts, cells)
        return cells.cpu().numpy()

    def episode_stats(self, env: int = 0) -> dict[str, float]:
        """Statistics of env `env`'s current episode so far (named like FINAL_STATS, less success)."""
        remaining = self.remaining.to_numpy()[env]
        return {
            "coverage": 1.0 - remaining / self.n_cells,
            "path_length_m": float(self.path.to_numpy()[env]),
            "steps": int(self.steps.to_numpy()[env]),
            "collisions": int(self.collisions.to_numpy()[env]),
            "return": float(self.ep_return.to_numpy()[env]),
        }

    # ------------------------------------------------------------------------------------ kernels

    @ti.kernel
    def _march_start_rays(self):
        for _ in range(1):
            start = ti.math.ivec3(self.start_pose[0], self.start_pose[1], self.start_pose[2])
            self.march_rays(start, self.start_pose[3], self.start_rays, 0, 0)

    @ti.kernel
    def _reset_all(self, obs: ti.types.ndarray()):
        for e in range(self.num_envs):
            self.reset_env(e)
            self.write_obs(e, obs)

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
            trunc = (not term) and self.steps[e] >= self.max_steps
            terminated[e] = ti.cast(term, ti.u1)
            truncated[e] = ti.cast(trunc, ti.u1)
            pose[e, 0], pose[e, 1], pose[e, 2], pose[e, 3] = self.pos[e][0], self.pos[e][1], self.pos[e][2], self.yaw[e]
            cell[e] = inspected
            # --- auto-reset finished envs, recording the final observation and statistics first
            if term or trunc:
                self.write_obs(e, final_obs)
                final[e, STAT["success"]] = ti.cast(success, ti.f32)
                final[e, STAT["coverage"]] = ti.cast(self.n_cells - self.remaining[e], ti.f32) / self.n_cells
                final[e, STAT["path_length_m"]] = ti.cast(self.path[e], ti.f32)
                final[e, STAT["steps"]] = ti.cast(self.steps[e], ti.f32)
                final[e, STAT["collisions"]] = ti.cast(self.collisions[e], ti.f32)
                final[e, STAT["return"]] = self.ep_return[e]
                for t in ti.static(range(len(REWARD_TERMS))):
                    final[e, FIRST_TERM_STAT + t] = self.term_sum[e, t]
                if ti.static("reset" in self.profile_off):
                    self.pos[e] = ti.math.ivec3(self.start_pose[0], self.start_pose[1], self.start_pose[2])
                    self.yaw[e], self.steps[e] = self.start_pose[3], 0
                else:
                    self.reset_env(e)
            # --- observation
            self.write_obs(e, obs)

    @ti.kernel
    def _flags_of(self, e: ti.i32, flags: ti.types.ndarray()):
        for c in range(self.n_cells):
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
    def advance(self, e, a):
        """Apply action `a` to env `e`: move or collide, inspect, reward. Returns
        `(reward, out_of_range, success, inspected cell or -1)`; no reset, no outputs."""
        # --- move or collide
        p = self.drone_position(e)
        to_target = self.index.centre[self.target[e]] - p
        f = self.directions[self.yaw[e]]
        left = self.directions[(self.yaw[e] + 1) % 4]
        mb = self.move_body[a]
        delta = ti.math.ivec3(mb[0] * f[0] + mb[1] * left[0], mb[0] * f[1] + mb[1] * left[1], mb[2])
        self.yaw[e] = (self.yaw[e] + self.turn[a] + 4) % 4
        if self.turn[a] != 0:
            self.rays_stale[e] = 1
        out_of_range = 0
        moved = 0
        if delta.any():
            new = self.pos[e] + delta
            if not self.voxels.inside(new):
                out_of_range = 1
            elif self.voxels.occupied(new):
                self.collisions[e] += 1
            else:
                self.pos[e] = new
                self.path[e] += 1
                moved = 1
                self.rays_stale[e] = 1
        self.steps[e] += 1
        r = self.add_reward(e, TERM["per_step"], ti.f32(self.cfg.rewards.per_step))
        if moved:
            norm = to_target.norm()
            if norm > 0:
                cos = ti.cast(delta, ti.f32).dot(to_target) / norm
                r += self.add_reward(e, TERM["toward_target"], ti.f32(self.cfg.rewards.toward_target) * cos)
        success = 0
        cell = -1
        if out_of_range:
            r += self.add_reward(e, TERM["out_of_range"], ti.f32(self.cfg.rewards.out_of_range))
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
                        self.current[e] = self.index.building[self.target[e]]
        self.ep_return[e] += r
        return r, out_of_range, success, cell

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
        """Back to the city's start pose (compile-time constants) with nothing inspected."""
        self.pos[e] = ti.math.ivec3(self.start_pose[0], self.start_pose[1], self.start_pose[2])
        self.yaw[e] = self.start_pose[3]
        self.epoch[e] += 1
        if self.epoch[e] > 255:
            for c in range(self.n_cells):
                self.inspected[e, c] = ti.u8(0)
            self.epoch[e] = 1
        restore = self.remaining[e] != self.n_cells  # nothing inspected: b_remaining holds the counts still
        if ti.static(self.legacy):
            restore = True
        if restore:
            for b in range(self.n_buildings):
                self.b_remaining[e, b] = self.index.count[b]
        for t in ti.static(range(len(REWARD_TERMS))):
            self.term_sum[e, t] = 0.0
        if ti.static(not self.legacy):
            for r in range(self.n_rays):
                self.rays[e, r] = self.start_rays[0, r]
            self.rays_stale[e] = 0
        self.remaining[e] = self.n_cells
        self.steps[e] = 0
        self.path[e] = 0
        self.collisions[e] = 0
        self.ep_return[e] = 0.0
        self.last_cell[e] = -1
        self.order_pos[e] = self.start_order_pos[None]
        self.current[e] = self.start_building[None]
        self.target[e] = self.start_target[None]

    @ti.func
    def is_inspected(self, e, c) -> ti.i32:
        return ti.cast(self.inspected[e, c], ti.i32) == self.epoch[e]

    @ti.func
    def nearest_cell_of(self, b, p, e) -> ti.i32:
        """Uninspected cell nearest to `p` (squared metres, ties to the lower index): of building `b`,
        or of the whole city when `b` is -1. Returns -1 when there is none."""
        lo, hi = 0, self.n_cells
        if b >= 0:
            lo = self.index.first[b]
            hi = lo + self.index.count[b]
        best, best_d2 = -1, ti.f32(MISS)
        if ti.static("target" in self.profile_off):
            lo, hi, best = 0, 0, self.target[e]
        for c in range(lo, hi):
            if not self.is_inspected(e, c):
                q = self.index.centre[c] - p
                d2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2]
                if d2 < best_d2:
                    best, best_d2 = c, d2
        return best

    @ti.func
    def cell_in_view(self, e) -> ti.i32:
        """New cell inspected by the forward ray this step, or -1 (paper 2.3 with the 3.4 restriction)."""
        f = self.directions[self.yaw[e]]
        d = ti.math.vec3(ti.cast(f[0], ti.f32), ti.cast(f[1], ti.f32), 0.0)
        t, v = self.voxels.march(self.pos[e], d, d, ti.f32(self.cfg.inspect_distance))
        cell = -1
        if t <= self.cfg.inspect_distance:
            c = self.index.cell_of_face(v, (self.yaw[e] + 2) % 4)
            if c >= 0 and not self.is_inspected(e, c):
                if ti.static(self.cfg.one_building):
                    if self.index.building[c] == self.current[e]:
                        cell = c
                else:
                    cell = c
        return cell

    @ti.func
    def inspect(self, e, cell) -> ti.f32:
        """Mark `cell` inspected and return its reward (Table 1, see `config`)."""
        self.inspected[e, cell] = ti.cast(self.epoch[e], ti.u8)
        self.remaining[e] -= 1
        self.b_remaining[e, self.index.building[cell]] -= 1
        coef = ti.f32(self.cfg.rewards.other_cell)
        dist = ti.f32(1.0)
        prev = self.last_cell[e]
        if prev >= 0:
            q = self.index.centre[cell] - self.index.centre[prev]
            dist = ti.max(ti.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2]), 1.0)
            if self.index.building[prev] == self.index.building[cell] and self.index.row[prev] == self.index.row[cell]:
                coef = ti.f32(self.cfg.rewards.same_row_cell)
        self.last_cell[e] = cell
        return coef / (dist * dist * dist)

    @ti.func
    def after_inspection(self, e, cell):
        """Advance the current building when it is complete, then choose the target (methods B, C)."""
        p = self.drone_position(e)
        if ti.static(self.cfg.one_building):
            if self.b_remaining[e, self.current[e]] == 0:
                if self.use_order[None]:
                    k = self.order_pos[e] + 1
                    while self.b_remaining[e, self.order[k]] == 0:
                        k += 1
                    self.order_pos[e] = k
                    self.current[e] = self.order[k]
                else:
                    self.current[e] = self.index.building[self.nearest_cell_of(-1, p, e)]
        scope = self.current[e] if ti.static(self.cfg.one_building) else -1
        if ti.static(self.cfg.target_method == "B"):
            if cell == self.target[e] or self.index.building[self.target[e]] != self.current[e]:
                self.target[e] = self.nearest_cell_of(scope, self.index.centre[cell], e)
        elif ti.static(self.cfg.target_method == "C"):
            self.target[e] = self.nearest_cell_of(scope, p, e)
        if ti.static(not self.cfg.one_building):
            self.current[e] = self.index.building[self.target[e]]

    @ti.func
    def write_obs(self, e, obs: ti.template()):
        """Write env `e`'s observation; slot layouts in `config.observation_layout`."""
        p = self.drone_position(e)
        target = self.target[e]
        to_target = self.index.centre[target] - p
        yaw = self.yaw[e]
        if ti.static("observation" in self.profile_off):
            pass
        elif ti.static(self.cfg.obs_preset == "paper"):
            for a in ti.static(range(3)):
                obs[e, ti.static(self.slot["position"] + a)] = p[a] / self.field_size[a]
                obs[e, ti.static(self.slot["to_target"] + a)] = to_target[a] / self.field_size[a]
            obs[e, ti.static(self.slot["yaw"])] = ti.cast(yaw, ti.f32) * 0.25
        else:  # "body"
            f = ti.cast(self.directions[yaw], ti.f32)
            left = ti.cast(self.directions[(yaw + 1) % 4], ti.f32)
            body = ti.math.vec3(to_target[0] * f[0] + to_target[1] * f[1],
                                to_target[0] * left[0] + to_target[1] * left[1], to_target[2])
            d = to_target.norm()
            for a in ti.static(range(3)):
                obs[e, ti.static(self.slot["to_target_dir"] + a)] = body[a] / d if d > 0 else 0.0
            obs[e, ti.static(self.slot["to_target_distance"])] = d / (d + TARGET_DISTANCE_SCALE_M)
            rel = ti.cast(self.directions[(self.index.direction[target] - yaw + 4) % 4], ti.f32)
            obs[e, ti.static(self.slot["target_normal"])] = rel[0]
            obs[e, ti.static(self.slot["target_normal"] + 1)] = rel[1]
            obs[e, ti.static(self.slot["altitude"])] = p[2] / self.field_size[2]
        rays = ti.static(self.slot["rays"])
        if ti.static(self.legacy):
            self.march_rays(self.pos[e], yaw, obs, e, rays)
        else:
            if self.rays_stale[e]:
                if ti.static("rays" not in self.profile_off):
                    self.march_rays(self.pos[e], yaw, self.rays, e, 0)
                self.rays_stale[e] = 0
            if ti.static("observation" not in self.profile_off):
                for r in range(self.n_rays):
                    obs[e, rays + r] = self.rays[e, r]

    @ti.func
    def march_rays(self, v, yaw, out: ti.template(), row, first: ti.template()):
        """Every ray's reading from voxel `v` with yaw index `yaw` (distance / ray_range, 1.0 for none)
        into `out[row, first + r]`."""
        rng = ti.f32(self.cfg.ray_range)
        all_miss = False
        if ti.static(not self.legacy):
            all_miss = self.voxels.all_miss(v, rng)
        for r in range(self.n_rays):
            reading = ti.f32(1.0)
            if not all_miss:
                t, _v = self.voxels.march(v, self.ray_dir[yaw, r], self.ray_inv[yaw, r], rng)
                reading = ti.min(t, rng) / rng
            out[row, first + r] = reading
