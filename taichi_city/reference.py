"""A slow, plain numpy reference of the environment's rules, to pin the Taichi env's behaviour.

It implements the same contract as `env.InspectionEnv` (see that module) one drone at a time, with the
plainest algorithms: a unit-step Amanatides-Woo DDA over the building-id grid, a dict from cell keys
to cell indices, and `argmin` for the nearest cell. Arithmetic is float32 like the Taichi kernels.
"""

from __future__ import annotations

import numpy as np

from .camera import camera_basis, camera_constants, occlusion_tol_m
from .city import EMPTY, City
from .config import (
    ACTIONS,
    FINAL_STATS,
    MOVE_ACTIONS,
    MOVE_BODY,
    PATCH_HALF,
    REWARD_TERMS,
    SQRT2,
    TURN,
    TARGET_DISTANCE_SCALE_M,
    EnvConfig,
    heading_units,
    heading_vectors,
    inverse_directions,
    obs_dim,
    ray_directions,
)
F32 = np.float32


def entry_face(grid: np.ndarray, start: np.ndarray, d: np.ndarray, v: np.ndarray, t: float) -> int:
    """The face (outward normal as a direction index: 0 +x, 1 +y, 2 -x, 3 -y) through which the horizontal
    ray from the centre of `start` along `d` enters building voxel `v` at `t` (`march`'s hit): of the axes
    whose entry plane of `v` is reached exactly at `t` (float32, the march's formula), the first in x, y
    order whose neighbour back across the face is free and in the field; -1 for none."""
    inv = inverse_directions(d)
    t = F32(t)
    for a in range(2):
        if d[a] == 0:
            continue
        step = 1 if d[a] > 0 else -1
        entry = v[a] if d[a] > 0 else v[a] + 1
        if (F32(entry) - (F32(start[a]) + F32(0.5))) * inv[a] != t:
            continue
        w = np.array(v)
        w[a] -= step
        if all(0 <= w[b] < grid.shape[b] for b in range(3)) and grid[w[0], w[1], w[2]] == EMPTY:
            return a + (2 if d[a] > 0 else 0)
    return -1


def march(grid: np.ndarray, start: np.ndarray, d: np.ndarray, max_t: float) -> tuple[float, np.ndarray | None]:
    """Plain DDA from the centre of voxel `start` along unit `d`: (entry distance, voxel) of the first
    building voxel within `max_t` metres, or (inf, None). Axes whose next planes are reached at the same
    time are crossed together (the tie rule of `rays`)."""
    inv = inverse_directions(d)
    o = [F32(c) + F32(0.5) for c in start]
    v = [int(c) for c in start]
    step = [1 if c > 0 else -1 if c < 0 else 0 for c in d]
    t = F32(0.0)
    limit = F32(max_t)
    while True:
        if not all(0 <= v[a] < grid.shape[a] for a in range(3)):
            return float("inf"), None
        if grid[v[0], v[1], v[2]] != EMPTY:
            return float(t), np.array(v)
        times = [(F32(v[a] + 1 if step[a] > 0 else v[a]) - o[a]) * inv[a] if step[a] else F32(np.inf)
                 for a in range(3)]
        t = min(times)
        if t > limit:
            return float("inf"), None
        for a in range(3):
            if times[a] == t:
                v[a] += step[a]


class ReferenceEnv:
    """Numpy twin of `InspectionEnv`: `step(actions)` returns a dict of arrays named like `StepOutputs`."""

    def __init__(self, city: City, num_envs: int, cfg: EnvConfig | None = None,
                 building_order: list[int] | None = None):
        self.city, self.cfg, self.num_envs = city, cfg or EnvConfig(), num_envs
        self.grid = city.grid
        self.cells = city.cells
        c = self.cells
        self.n_cells = c.n
        self.max_steps = self.cfg.episode_steps(c.n)
        self.rays = ray_directions(self.cfg)
        self.size = np.array(city.size, dtype=F32)
        self.order = building_order
        self.H = self.cfg.headings
        self.V = heading_vectors(self.H)  # forward voxel step per yaw index
        self.scale = (1.0 / np.linalg.norm(self.V, axis=1)).astype(F32)  # 1 / |V[yaw]|
        self.heading = np.concatenate([heading_units(self.H), np.zeros((self.H, 1))], axis=1).astype(F32)
        self.camera = self.cfg.inspection == "camera"
        if self.camera:
            self.cam = {k: F32(v) for k, v in camera_constants(self.cfg.camera).items()}
            self.cam_basis = camera_basis(self.cfg.camera, self.H)
            self.normal = c.normal.astype(F32)
        self.reset()

    def reset(self) -> np.ndarray:
        self.state = [self._fresh_state() for _ in range(self.num_envs)]
        return np.stack([self._obs(s) for s in self.state])

    def _fresh_state(self) -> dict:
        s = {
            "pos": np.array(self.city.start_pose[:3], dtype=np.int64),
            "yaw": self.city.start_pose[3] * (self.H // 4),
            "inspected": np.zeros(self.n_cells, dtype=bool),
            "steps": 0, "path": F32(0), "collisions": 0, "ret": F32(0), "last": -1, "order_pos": 0,
            "last_action": -1, "blocked": 0,
            "terms": {t: F32(0) for t in REWARD_TERMS},
        }
        if self.camera:  # per cell: best GSD (inf: never), its incidence, the step it was inspected at
            s.update(gsd=np.full(self.n_cells, np.inf, F32), incidence=np.zeros(self.n_cells, F32),
                     step=np.full(self.n_cells, -1, np.int64))
        p = self._position(s)
        first = self._nearest(s, None, p)
        if self.cfg.one_building and self.order is not None:
            k = next(k for k, b in enumerate(self.order) if (self.cells.building == b).any())
            s["order_pos"], s["current"] = k, self.order[k]
            s["target"] = self._nearest(s, s["current"], p)
        elif self.cfg.one_building:
            s["current"] = int(self.cells.building[first])
            s["target"] = self._nearest(s, s["current"], p)
        else:
            s["current"] = int(self.cells.building[first])
            s["target"] = first
        return s

    @staticmethod
    def _add_reward(s: dict, term: str, value: np.float32) -> np.float32:
        """The one way a reward enters a step: add to the episode's sum of `term`, return the value."""
        s["terms"][term] += value
        return value

    @staticmethod
    def _position(s: dict) -> np.ndarray:
        return s["pos"].astype(F32) + F32(0.5)

    def _nearest(self, s: dict, building: int | None, p: np.ndarray) -> int:
        """Uninspected cell nearest to p (of `building`, or anywhere when None), lowest index on ties."""
        candidates = ~s["inspected"]
        if building is not None:
            candidates &= self.cells.building == building
        idx = np.flatnonzero(candidates)
        q = self.cells.centre[idx] - p
        d2 = q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2]
        return int(idx[np.argmin(d2)])

    def _camera_cells(self, s: dict, yaw: int | None = None, first_only: bool = False) -> list[int]:
        """The camera's view (`taichi_city.camera`): the new cells that count, in cell order, and with
        `first_only` just the first; records each seen cell's best GSD and incidence unless `first_only`."""
        yaw = s["yaw"] if yaw is None else yaw
        k, (fwd, left, up) = self.cam, self.cam_basis[yaw]
        p = self._position(s)
        c = self.cells
        if self.cfg.one_building:
            buildings = [s["current"]]
        else:
            buildings = []
            for b in range(c.n_buildings):
                if c.count[b] == 0:
                    continue
                cs = c.centre[c.first[b]:c.first[b] + c.count[b]]
                gap = np.maximum(cs.min(axis=0) - p, F32(0)) + np.maximum(p - cs.max(axis=0), F32(0))
                if gap[0] * gap[0] + gap[1] * gap[1] + gap[2] * gap[2] <= k["reach2"]:
                    buildings.append(b)
        out = []
        for b in buildings:
            for cell in range(c.first[b], c.first[b] + c.count[b]):
                new = not s["inspected"][cell]
                if not new and first_only:
                    continue
                q = (c.centre[cell] - p).astype(F32)
                d2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2]
                if not k["min2"] <= d2 <= k["reach2"]:
                    continue
                x = q[0] * fwd[0] + q[1] * fwd[1] + q[2] * fwd[2]
                y = q[0] * left[0] + q[1] * left[1] + q[2] * left[2]
                z = q[0] * up[0] + q[1] * up[1] + q[2] * up[2]
                if not (x > 0 and abs(y) <= x * k["tan_h"] and abs(z) <= x * k["tan_v"]):
                    continue
                n = self.normal[cell]
                d = np.sqrt(d2)
                facing = -(q[0] * n[0] + q[1] * n[1] + q[2] * n[2])
                if not facing >= k["cos_incidence"] * d:
                    continue
                t, _ = march(self.grid, s["pos"], (q / d).astype(F32), F32(d) + F32(0.5))
                if not t >= d - F32(occlusion_tol_m(c.centre[cell], n)):
                    continue
                if first_only:
                    return [cell]
                gsd = d * k["gsd_per_m"]
                if gsd < s["gsd"][cell]:
                    s["gsd"][cell] = gsd
                    s["incidence"][cell] = np.degrees(np.arccos(min(facing / d, F32(1.0))))
                if new:
                    out.append(cell)
                    s["step"][cell] = s["steps"]
        return out

    def _cell_in_view(self, s: dict, yaw: int | None = None) -> int | None:
        """The new cell that counts which the forward ray inspects, facing `yaw` (default: the drone's);
        with the camera, the first new cell that counts in its view."""
        if self.camera:
            first = self._camera_cells(s, yaw, first_only=True)
            return first[0] if first else None
        yaw = s["yaw"] if yaw is None else yaw
        d = self.heading[yaw]
        t, v = march(self.grid, s["pos"], d, self.cfg.inspect_distance)
        if v is None or t > self.cfg.inspect_distance:
            return None
        face = entry_face(self.grid, s["pos"], d, v, t)  # at H = 4 always (yaw + 2) % 4
        if face < 0:
            return None
        base = int(self.cells.column_base[v[0], v[1], face])  # the face lookup: the face's cell
        cell = int(self.cells.slot_cell[base + v[2]]) if base >= 0 else -1
        if cell < 0 or s["inspected"][cell]:
            return None
        if self.cfg.one_building and self.cells.building[cell] != s["current"]:
            return None
        return cell

    def _inspect(self, s: dict, cell: int) -> np.float32:
        s["inspected"][cell] = True
        rw = self.cfg.rewards
        coef, dist = F32(rw.other_cell), F32(1.0)
        prev = s["last"]
        if prev >= 0:
            q = self.cells.centre[cell] - self.cells.centre[prev]
            dist = max(np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2]), F32(1.0))
            same_row = (self.cells.building[prev] == self.cells.building[cell]
                        and self.cells.row[prev] == self.cells.row[cell])
            if same_row:
                coef = F32(rw.same_row_cell)
        s["last"] = cell
        return coef / (dist * dist * dist)

    def _after_inspection(self, s: dict, cell: int) -> None:
        """Next building when the current one is complete, then the target; `cell` the last inspected."""
        p = self._position(s)
        if self.cfg.one_building and (s["inspected"][self.cells.building == s["current"]]).all():
            if self.order is not None:
                k = s["order_pos"] + 1
                while s["inspected"][self.cells.building == self.order[k]].all():
                    k += 1
                s["order_pos"], s["current"] = k, self.order[k]
            else:
                s["current"] = int(self.cells.building[self._nearest(s, None, p)])
        scope = s["current"] if self.cfg.one_building else None
        if self.cfg.target_method == "B":
            reached = s["inspected"][s["target"]] if self.camera else cell == s["target"]
            if reached or self.cells.building[s["target"]] != s["current"]:
                s["target"] = self._nearest(s, scope, self.cells.centre[cell])
        elif self.cfg.target_method == "C":
            s["target"] = self._nearest(s, scope, p)
        if not self.cfg.one_building:
            s["current"] = int(self.cells.building[s["target"]])

    def _obs(self, s: dict) -> np.ndarray:
        p = self._position(s)
        to_target = self.cells.centre[s["target"]] - p
        rng = F32(self.cfg.ray_range)
        rays = []
        for d in self.rays[s["yaw"]]:
            t, _ = march(self.grid, s["pos"], d, self.cfg.ray_range)
            rays.append(min(F32(t), rng) / rng)
        if self.cfg.obs_preset == "paper":
            head = [p / self.size, [F32(s["yaw"]) * F32(1.0 / self.H)], to_target / self.size]
        else:  # "body" and "nav": the target in the drone's frame (integer heading vectors times their scale)
            fwd, left = self._frame(s["yaw"])
            sc = self.scale[s["yaw"]]
            body = np.array([(to_target[:2] @ fwd) * sc, (to_target[:2] @ left) * sc, to_target[2]], dtype=F32)
            d = np.sqrt(to_target @ to_target)
            if self.H == 4:  # the cell's direction index relative to the yaw
                rel = self.V[(self.cells.direction[s["target"]] - s["yaw"]) % 4].astype(F32)
            else:  # the cell's true outward normal in the drone's frame
                n = self.cells.normal[s["target"], :2].astype(F32)
                rel = np.array([(n @ fwd) * sc, (n @ left) * sc], dtype=F32)
            head = [body / d if d > 0 else np.zeros(3, F32), [d / (d + F32(TARGET_DISTANCE_SCALE_M))], rel,
                    [p[2] / self.size[2]]]
        tail = [self._nav(s)] if self.cfg.obs_preset == "nav" else []
        out = np.concatenate(head + [np.array(rays, dtype=F32)] + tail).astype(F32)
        assert out.shape == (obs_dim(self.cfg),)
        return out

    def _solid(self, v) -> bool:
        """A building voxel or outside the field."""
        return not all(0 <= v[a] < self.city.size[a] for a in range(3)) or self.grid[v[0], v[1], v[2]] != EMPTY

    def _frame(self, yaw: int) -> tuple[np.ndarray, np.ndarray]:
        """float32 integer forward and left heading vectors at yaw index `yaw`."""
        return self.V[yaw].astype(F32), self.V[(yaw + self.H // 4) % self.H].astype(F32)

    def _delta(self, yaw: int, a: int) -> np.ndarray:
        """The voxel step of action `a` at yaw index `yaw`."""
        fwd, left = self.V[yaw], self.V[(yaw + self.H // 4) % self.H]
        fb, lb, ub = MOVE_BODY[a]
        return np.array([fb * fwd[0] + lb * left[0], fb * fwd[1] + lb * left[1], ub])

    def _move(self, pos: np.ndarray, delta: np.ndarray) -> str:
        """"move", "out" (leaves the field) or "blocked" (a building voxel: the target, or for a diagonal step
        either side voxel, no corner cutting)."""
        new = pos + delta
        if not all(0 <= new[i] < self.city.size[i] for i in range(3)):
            return "out"
        if self.grid[new[0], new[1], new[2]] != EMPTY:
            return "blocked"
        if delta[0] != 0 and delta[1] != 0 and (self.grid[new[0], pos[1], pos[2]] != EMPTY
                                                or self.grid[pos[0], new[1], pos[2]] != EMPTY):
            return "blocked"
        return "move"

    def _nav(self, s: dict) -> np.ndarray:
        """The `nav` preset's slots after the rays (see `config.observation_layout`)."""
        fwd, left = self._frame(s["yaw"])
        fwd, left = fwd.astype(np.int64), left.astype(np.int64)

        def world(f: int, l: int, u: int) -> np.ndarray:
            return s["pos"] + np.array([f * fwd[0] + l * left[0], f * fwd[1] + l * left[1], u])

        free = [1.0 if self._move(s["pos"], self._delta(s["yaw"], a)) == "move" else 0.0 for a in range(MOVE_ACTIONS)]
        last = [1.0 if s["last_action"] == a else 0.0 for a in range(len(ACTIONS))]
        h = self.H
        view = [0.0 if self._cell_in_view(s, (s["yaw"] + r) % h) is None else 1.0 for r in (1, h // 2, h - 1)]
        for a in range(MOVE_ACTIONS):
            w = world(*MOVE_BODY[a])
            view.append(0.0 if free[a] == 0 or self._cell_in_view(dict(s, pos=w)) is None else 1.0)
        hx, hy, hz = PATCH_HALF
        patch = [1.0 if self._solid(world(i, j, k)) else 0.0
                 for i in range(-hx, hx + 1) for j in range(-hy, hy + 1) for k in range(-hz, hz + 1)]
        return np.array(free + last + [float(s["blocked"])] + view + patch, dtype=F32)

    def step(self, actions: np.ndarray) -> dict[str, np.ndarray]:
        n = self.num_envs
        out = {
            "obs": np.zeros((n, obs_dim(self.cfg)), F32), "reward": np.zeros(n, F32),
            "terminated": np.zeros(n, bool), "truncated": np.zeros(n, bool),
            "final": np.zeros((n, len(FINAL_STATS)), F32), "pose": np.zeros((n, 4), np.int64),
            "cell": np.full(n, -1, np.int32), "final_obs": np.zeros((n, obs_dim(self.cfg)), F32),
        }
        rw = self.cfg.rewards
        for e, s in enumerate(self.state):
            a = int(actions[e])
            p = self._position(s)
            to_target = self.cells.centre[s["target"]] - p
            delta = self._delta(s["yaw"], a)
            length = F32(SQRT2) if delta[0] != 0 and delta[1] != 0 else F32(1.0)  # m
            s["yaw"] = (s["yaw"] + TURN[a]) % self.H
            s["last_action"], s["blocked"] = (a if a < len(ACTIONS) else -1), 0
            out_of_range = moved = False
            if delta.any():
                result = self._move(s["pos"], delta)
                if result == "out":
                    out_of_range = True
                elif result == "blocked":
                    s["collisions"] += 1
                    s["blocked"] = 1
                else:
                    s["pos"], moved = s["pos"] + delta, True
                    s["path"] += length
            s["steps"] += 1
            r = self._add_reward(s, "per_step", F32(rw.per_step))
            if moved:
                norm = np.sqrt(to_target @ to_target)
                if norm > 0:
                    cos = delta.astype(F32) @ to_target / (norm * length)
                    r += self._add_reward(s, "toward_target", F32(rw.toward_target) * cos)
            success = False
            if out_of_range:
                r += self._add_reward(s, "out_of_range", F32(rw.out_of_range))
            else:
                if self.camera:
                    new = self._camera_cells(s)
                    if new:
                        out["cell"][e] = new[0]
                        r += self._add_reward(s, "cells", sum((self._inspect(s, c) for c in new), F32(0)))
                        if s["inspected"].all():
                            r += self._add_reward(s, "all_done", F32(rw.all_done))
                            success = True
                        else:
                            self._after_inspection(s, new[-1])
                else:
                    cell = self._cell_in_view(s)
                    if cell is not None:
                        out["cell"][e] = cell
                        r += self._add_reward(s, "cells", self._inspect(s, cell))
                        if s["inspected"].all():
                            r += self._add_reward(s, "all_done", F32(rw.all_done))
                            success = True
                        else:
                            self._after_inspection(s, cell)
                if self.cfg.target_method == "A" and not success:
                    scope = s["current"] if self.cfg.one_building else None
                    s["target"] = self._nearest(s, scope, self._position(s))
                    if not self.cfg.one_building:
                        s["current"] = int(self.cells.building[s["target"]])
            s["ret"] += r
            out["reward"][e] = r
            term = out_of_range or success
            trunc = not term and s["steps"] >= self.max_steps
            out["terminated"][e], out["truncated"][e] = term, trunc
            out["pose"][e] = [*s["pos"], s["yaw"]]
            if term or trunc:
                out["final_obs"][e] = self._obs(s)
                stats = [success, s["inspected"].mean(), s["path"], s["steps"], s["collisions"], s["ret"]]
                out["final"][e] = stats + [s["terms"][t] for t in REWARD_TERMS]
                s = self.state[e] = self._fresh_state()
            out["obs"][e] = self._obs(s)
        return out
