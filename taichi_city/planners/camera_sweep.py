"""Facade sweep for the camera model (`EnvConfig(inspection="camera")`): standoff from the GSD target,
loops spaced by the camera's vertical footprint and an overlap, like QGroundControl's Structure Scan.

Standoff: the lattice distance from the wall (`s - 0.5` m for `s` voxels, within `min_range_m` and the
camera's reach) whose view covers the tallest band of the wall, seen from in front of it. From `d` metres
the camera, pitched by `p` (`pitch_deg`, positive up), counts a cell `a` m along and `b` m up from the
point in front of it when `a^2 + b^2 <= min(d^2 tan^2(max_incidence), reach^2 - d^2)` (incidence and
range), `d tan(p - vfov/2) <= b <= d tan(p + vfov/2)` (the frustum's bottom and top planes: they do not
depend on `a`) and `|a| <= (d cos p + b sin p) tan(hfov/2)` (its side planes). The drone passes every cell
within `a <= 0.5` m, so the band is `b_lo(d) .. b_hi(d)` at `a = 0.5`: `-b_max .. b_max` for a level camera,
shifted up (down) and cut by the incidence limit for a camera pitched up (down).
Loops: `spacing = max(1, floor((b_hi - b_lo) (1 - overlap)))` metres apart, the lowest one just high enough
to see the lowest cells (its band's bottom at or under them), until the highest is seen. Each loop flies the ring of slots at the standoff facing the
walls (`sweep._walk_plane`: along the walls, around corners), skipping slots whose cells the camera has
already seen; a cell whose slot cannot be flown (a neighbour within the standoff) or that no loop saw is
then visited directly from the nearest free pose that sees it. Seeing follows the env's rule exactly
(`taichi_city.camera.in_view` and the reference's march for occlusion), one building at a time in the
planned order, as the env replays it with the building order.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ..camera import camera_basis, camera_constants, in_view, occlusion_tol_m
from ..city import EMPTY, City
from ..config import CameraConfig, EnvConfig
from ..facades import DIRECTIONS
from ..reference import march
from .order import path_cost, solve_order
from .plan import PlanInput, RouteFigures
from .sweep import RouteBuilder, _walk_plane

F32 = np.float32


@dataclass(frozen=True)
class SweepGeometry:
    """What the camera sweep derives from the camera and the overlap (module docstring)."""

    standoff: int
    """Voxels from the wall to the loop's slots (the drone is `standoff - 0.5` m from the face)."""
    distance_m: float
    band_lo_m: float
    band_hi_m: float
    """`b_lo`, `b_hi`: the band of the wall the camera sees from the standoff, metres above (below, < 0) the
    camera's height (`-b_max`, `b_max` for a level camera)."""
    spacing_m: int
    """Metres between consecutive loops."""

    @property
    def half_height_m(self) -> float:
        """Half the band's height (`b_max` for a level camera)."""
        return (self.band_hi_m - self.band_lo_m) / 2

    @staticmethod
    def band(cam: CameraConfig, d: float) -> tuple[float, float] | None:
        """`(b_lo, b_hi)` seen from `d` m in front of a wall (module docstring), or None when the camera sees
        no cell there (out of range, or the frustum misses the incidence disc)."""
        reach = cam.reach_m
        if d < cam.min_range_m or d > reach:
            return None
        tan_inc = math.tan(math.radians(cam.max_incidence_deg)) if cam.max_incidence_deg < 90 else math.inf
        radius2 = min((d * tan_inc) ** 2, reach ** 2 - d ** 2)
        if radius2 < 0.25:
            return None
        disc = math.sqrt(radius2 - 0.25)
        p, half_v = math.radians(cam.pitch_deg), math.radians(cam.vfov) / 2
        lo = -disc if p - half_v <= -math.pi / 2 else max(-disc, d * math.tan(p - half_v))
        hi = disc if p + half_v >= math.pi / 2 else min(disc, d * math.tan(p + half_v))
        # side planes at a = 0.5: (d cos p + b sin p) tan(hfov/2) >= 0.5
        need = 0.5 / math.tan(math.radians(cam.hfov_deg) / 2) - d * math.cos(p)
        sp = math.sin(p)
        if abs(sp) < 1e-12:
            if need > 0:
                return None
        elif sp > 0:
            lo = max(lo, need / sp)
        else:
            hi = min(hi, need / sp)
        return (lo, hi) if hi >= lo else None

    @classmethod
    def of(cls, cam: CameraConfig, overlap: float = 0.2) -> SweepGeometry:
        """The standoff with the tallest band and its loop spacing; ValueError when no lattice standoff
        (0.5, 1.5, ... m) lies within the camera's range and sees a cell in front of it."""
        if not 0 <= overlap < 1:
            raise ValueError(f"overlap {overlap!r}: must be in [0, 1)")
        reach, best = cam.reach_m, None
        for s in range(1, int(reach + 0.5) + 1):
            d = s - 0.5
            band = cls.band(cam, d)
            if band is not None and (best is None or band[1] - band[0] > best[2][1] - best[2][0] + 1e-9):
                best = (s, d, band)
        if best is None:
            pitched = f" pitched {cam.pitch_deg:g} deg" if cam.pitch_deg else ""
            raise ValueError(f"the camera's range {cam.min_range_m:g} to {reach:.3g} m (reach with the GSD target) "
                             f"holds no lattice standoff (0.5, 1.5, ... m) from which the camera{pitched} sees the "
                             "wall in front of it within its incidence limit")
        s, d, (lo, hi) = best
        return cls(s, d, lo, hi, max(1, int(math.floor((hi - lo) * (1 - overlap) + 1e-9))))


class CameraRouteBuilder(RouteBuilder):
    """A `RouteBuilder` that marks every cell of the watched building the camera sees at each pose."""

    def __init__(self, free: np.ndarray, grid: np.ndarray, start_pose, cam: CameraConfig, centre: np.ndarray,
                 normal: np.ndarray):
        self.grid, self.cam, self.centre_all, self.normal_all = grid, cam, centre, normal
        self.lo = 0
        self.b_centre = self.b_normal = np.zeros((0, 3), F32)
        self.photos = 0
        self.unseeable: list[int] = []
        """Cells no free pose sees under the camera rule (e.g. in a gap narrower than the min range)."""
        super().__init__(free, start_pose)

    def watch_cells(self, lo: int, n: int) -> None:
        """From now on, mark the cells `lo .. lo + n` (one building) seen by the camera along the route."""
        self.lo = lo
        self.b_centre, self.b_normal = self.centre_all[lo:lo + n], self.normal_all[lo:lo + n]
        self.watch_building({}, n)

    def sees(self, pose) -> np.ndarray:
        """Local indices of the watched, unseen cells the camera sees from `pose` (x, y, z, yaw)."""
        x, y, z, yaw = pose
        todo = np.flatnonzero(~self.seen)
        if len(todo) == 0:
            return todo
        p = np.array([x, y, z], F32) + F32(0.5)
        ok = todo[in_view(self.cam, self.b_centre[todo], self.b_normal[todo], p, yaw)]
        out = []
        for c in ok.tolist():
            q = (self.b_centre[c] - p).astype(F32)
            d = np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2])
            t, _ = march(self.grid, np.array([x, y, z]), (q / d).astype(F32), F32(d) + F32(0.5))
            if t >= d - F32(occlusion_tol_m(self.b_centre[c], self.b_normal[c])):
                out.append(c)
        return np.array(out, dtype=np.int64)

    def _record(self) -> None:
        self.poses.append((self.x, self.y, self.z, self.yaw))
        if len(self.seen):
            new = self.sees((self.x, self.y, self.z, self.yaw))
            if len(new):
                self.seen[new] = True
                self.unseen -= len(new)
                self.photos += 1


@dataclass
class CameraPlan(RouteFigures):
    """A camera sweep and what its own (numpy) tracking of the camera rule says about it."""

    poses: np.ndarray
    order: list[int]
    geometry: SweepGeometry
    loops: int
    """Loops flown (summed over buildings)."""
    photos: int
    """Poses at which the camera saw at least one new cell of the current building."""
    unreachable: list[int]
    """Cells the route does not see (the env's rule, one building at a time)."""
    unseeable: list[int]
    """Those of `unreachable` that no free pose sees at all (the rest: no path reaches a pose that does)."""
    order_cost: int
    timings: dict

    n_cells: int = 0
    quality: dict | None = None
    """Per-cell GSD record of an env replay (`InspectionEnv.cell_quality`), where the caller keeps one."""

    @property
    def coverage(self) -> float:
        """Share of the cells the planner's own tracking saw (every cell but the unreachable ones)."""
        return 1.0 - len(self.unreachable) / self.n_cells if self.n_cells else 1.0



def loop_altitudes(z_lo: float, z_hi: float, geo: SweepGeometry, top: int) -> list[int]:
    """Voxel layers of the loops that see cell centres from `z_lo` to `z_hi` m (module docstring), within
    layers 0 .. top."""
    lo, hi = geo.band_lo_m, geo.band_hi_m
    k = int(math.floor(z_lo - lo - 0.5 + 1e-9))  # highest layer whose band still reaches down to the lowest cells
    k = min(max(k, 0), top)
    out = [k]
    while out[-1] + 0.5 + hi < z_hi - 1e-9 and out[-1] + geo.spacing_m <= top:
        out.append(out[-1] + geo.spacing_m)
    if out[-1] + 0.5 + hi < z_hi - 1e-9 and out[-1] < top:
        out.append(top)
    return out


def sweep_building_camera(rb: CameraRouteBuilder, inp: PlanInput, free: np.ndarray, b: int, geo: SweepGeometry) -> int:
    """Fly the camera loops of building `b` (module docstring); returns the loops flown."""
    cells = inp.cells
    lo, n = int(cells.first[b]), int(cells.count[b])
    rb.watch_cells(lo, n)
    centre, direction = cells.centre[lo:lo + n], cells.direction[lo:lo + n]
    top = free.shape[2] - 1
    layers = loop_altitudes(float(centre[:, 2].min()), float(centre[:, 2].max()), geo, top)
    if abs(rb.z - layers[0]) > abs(rb.z - layers[-1]):
        layers = layers[::-1]
    loops, before = 0, len(rb.unreachable)
    for k in layers:
        if rb.unseen == 0:
            break
        up = centre[:, 2] - (k + 0.5)
        near = (up >= geo.band_lo_m - 1e-6) & (up <= geo.band_hi_m + 1e-6)
        pos, yaw, local = [], [], []
        for c in np.flatnonzero(near & ~rb.seen).tolist():
            slot = _slot(centre[c], int(direction[c]), geo.standoff, k, free)
            if slot is not None:
                pos.append(slot)
                yaw.append((int(direction[c]) + 2) % 4)
                local.append(c)
        if not pos:
            continue
        loops += 1
        _walk_plane(rb, np.array(pos, np.int64), np.array(yaw, np.int64), np.array(local, np.int64), lo)
    # `_walk_plane` gives up (marks seen) the slots it cannot reach: those and whatever is unseen now are
    # visited directly
    given_up = [g - lo for g in rb.unreachable[before:]]
    del rb.unreachable[before:]
    rb.seen[given_up] = False
    rb.unseen += len(given_up)
    for c in np.flatnonzero(~rb.seen).tolist():
        if rb.seen[c]:
            continue
        why = _visit(rb, free, c)
        if why is not None:
            rb.seen[c] = True
            rb.unseen -= 1
            rb.unreachable.append(lo + c)
            if why == "no pose sees it":
                rb.unseeable.append(lo + c)
    return loops


def _slot(centre: np.ndarray, direction: int, standoff: int, k: int, free: np.ndarray):
    """The voxel `standoff` voxels in front of the cell at layer `k`, or None when it cannot be flown."""
    n = DIRECTIONS[direction]
    x = int(math.floor(centre[0] + n[0] * (standoff - 0.5)))
    y = int(math.floor(centre[1] + n[1] * (standoff - 0.5)))
    if 0 <= x < free.shape[0] and 0 <= y < free.shape[1] and free[x, y, k]:
        return (x, y, k)
    return None


def poses_seeing(rb: CameraRouteBuilder, free: np.ndarray, c: int) -> np.ndarray:
    """`(m, 4)` every free pose (voxel, yaw) from which the camera sees watched cell `c` (the env's rule,
    occlusion included), nearest to the drone first: all voxels within the camera's reach, tested at once."""
    cam, centre, normal = rb.cam, rb.b_centre[c], rb.b_normal[c]
    r = int(math.ceil(cam.reach_m)) + 1
    lo = np.maximum(np.floor(centre).astype(int) - r, 0)
    hi = np.minimum(np.floor(centre).astype(int) + r + 1, free.shape)
    box = np.argwhere(free[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]) + lo
    if len(box) == 0:
        return np.zeros((0, 4), np.int64)
    k = camera_constants(cam)
    basis = camera_basis(cam)
    q = (centre[None, :] - (box.astype(F32) + F32(0.5))).astype(F32)
    d2 = q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2]
    d = np.sqrt(d2)
    facing = -(q[:, 0] * normal[0] + q[:, 1] * normal[1] + q[:, 2] * normal[2])
    base = (F32(k["min2"]) <= d2) & (d2 <= F32(k["reach2"])) & (facing >= F32(k["cos_incidence"]) * d)
    out = []
    for yaw in range(4):
        fwd, left, up = basis[yaw]
        x = q[:, 0] * fwd[0] + q[:, 1] * fwd[1] + q[:, 2] * fwd[2]
        y = q[:, 0] * left[0] + q[:, 1] * left[1] + q[:, 2] * left[2]
        z = q[:, 0] * up[0] + q[:, 1] * up[1] + q[:, 2] * up[2]
        ok = base & (x > 0) & (np.abs(y) <= x * F32(k["tan_h"])) & (np.abs(z) <= x * F32(k["tan_v"]))
        for n in np.flatnonzero(ok).tolist():
            t, _ = march(rb.grid, box[n], (q[n] / d[n]).astype(F32), F32(d[n]) + F32(0.5))
            if t >= d[n] - F32(occlusion_tol_m(centre, normal)):
                out.append((*box[n].tolist(), yaw))
    poses = np.array(out, dtype=np.int64).reshape(-1, 4)
    far = np.abs(poses[:, :3] - np.array([rb.x, rb.y, rb.z])).sum(axis=1)
    return poses[np.argsort(far, kind="stable")]


def _visit(rb: CameraRouteBuilder, free: np.ndarray, c: int) -> str | None:
    """Fly to the pose nearest to the drone (lattice steps, the first reachable one) that sees watched cell
    `c` and face the wall there; None when done, else why not: "no pose sees it" or "no path reaches it"."""
    poses = poses_seeing(rb, free, c)
    if len(poses) == 0:
        return "no pose sees it"
    for x, y, z, yaw in poses[:64].tolist():
        if (rb.x, rb.y, rb.z) != (x, y, z) and not rb.travel((x, y, z)):
            continue
        rb.face(yaw)
        if not rb.seen[c]:  # already facing that way: record the pose once more to take the photo
            rb._record()
        if rb.seen[c]:
            return None
    return "no path reaches it"


def plan_camera_sweep(city: City, cfg: EnvConfig, order: str = "2opt", overlap: float = 0.2, seed: int = 0,
                      time_limit_s: float | None = None, inp: PlanInput | None = None) -> CameraPlan:
    """Plan a camera sweep of `city` for `cfg.camera` with building order `order` (`order.ORDERS`)."""
    t0 = time.perf_counter()
    geo = SweepGeometry.of(cfg.camera, overlap)
    inp = inp or PlanInput.build(city)
    cells = inp.cells
    ids = solve_order(inp.distances, order, seed=seed, time_limit_s=time_limit_s)
    ids = [b for b in ids if cells.count[b] > 0] + [b for b in ids if cells.count[b] == 0]
    t1 = time.perf_counter()
    free = inp.grid == EMPTY if inp.allowed is None else inp.allowed
    normal = cells.normal.astype(F32)
    rb = CameraRouteBuilder(free, inp.grid, inp.start_pose, cfg.camera, cells.centre.astype(F32), normal)
    loops = 0
    for b in ids:
        if cells.count[b]:
            loops += sweep_building_camera(rb, inp, free, b, geo)
    t2 = time.perf_counter()
    return CameraPlan(poses=rb.array(), order=ids, geometry=geo, loops=loops, photos=rb.photos,
                      unreachable=rb.unreachable, unseeable=rb.unseeable, order_cost=path_cost(inp.distances, [0] + [b + 1 for b in ids]),
                      n_cells=cells.n,
                      timings={"input_s": inp.seconds, "order_s": t1 - t0, "route_s": t2 - t1,
                               "total_s": inp.seconds + t2 - t0})
