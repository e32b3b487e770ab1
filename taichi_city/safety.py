"""Flight safety on the real geometry: clearance to the buildings' polygons, the field, altitudes, flight time.

The obstacles are the city's own shapes, not its voxels: a footprint building is its polygon (holes
included) from `bottom` to `height`, a box building each of its boxes. A path is a polyline of 3D points in
local metres; each segment's clearance to an obstacle is `hypot(d_xy, d_z)`, with `d_xy` shapely's exact
distance between the segment's ground projection and the polygon and `d_z` the gap between the segment's
altitude range and the obstacle's `[bottom, top]`. That is exact for horizontal and vertical segments
(every lattice move and every mission leg is one or the other) and never more than the true distance
for others, so a path that passes is safe. The rule is on segments, not on their end points: a diagonal
move (8 headings: one voxel along x and one along y, sqrt(2) m) passes a wall corner between its ends
nearer than either end voxel's centre, so voxels that keep the radius (`Obstacles.free_voxels`, the
planners' inflation) do not make a diagonal move safe; `Obstacles.free_diagonals` says which diagonal
moves keep it, with the same segment distance. Yaws (90 or 45 degree steps) only cost turning time.
A footprint marked `clipped` (cut at the field's ceiling, e.g. by the GeoJSON import's `--max-height`: the
real building is taller) has no top: nothing may pass over it.

Altitude limits are measured from the ground under the take-off point (the floor of the route's first
voxel, where the drone arms and zeroes its altitude), as the mission files state altitudes.
The take-off climb and the landing descent in the take-off column are exempt from the minimum altitude.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import shapely
from shapely import STRtree

from .city import City

REPORT_DISTANCE_M = 20.0
"""Clearances are measured to the obstacles within this distance of a segment; farther counts as open."""


class SafetyError(ValueError):
    """A path that fails the safety check; the message names the first step at fault."""


class LimitError(ValueError):
    """A safety limit that makes no sense (negative radius, speed above the maximum, ...)."""


@dataclass(frozen=True)
class SafetyLimits:
    """What a pilot sets: the drone's size and position error, altitudes, speeds, stops."""

    drone_radius_m: float = 0.5
    """Half the drone's span including propellers, metres."""
    position_error_m: float = 0.5
    """Horizontal and vertical position error to allow for (GNSS / RTK), metres."""
    min_altitude_m: float = 1.0
    """Lowest altitude above the ground under the take-off point, metres (the take-off and landing column is exempt)."""
    max_altitude_m: float = 120.0
    """Highest altitude above the ground under the take-off point, metres (120 m is the EU / US default ceiling)."""
    speed_m_s: float = 2.0
    """Cruise speed along the legs, m/s."""
    max_speed_m_s: float = 10.0
    """The aircraft's (or the law's) top speed; a faster cruise speed is refused."""
    photo_stop_s: float = 1.0
    """Hover time for a photo taken at a waypoint, seconds (distance-triggered photos do not stop)."""
    yaw_rate_deg_s: float = 45.0
    """Turn rate on the spot, degrees per second."""

    def __post_init__(self) -> None:
        checks = {
            "drone_radius_m": self.drone_radius_m >= 0, "position_error_m": self.position_error_m >= 0,
            "min_altitude_m": self.min_altitude_m >= 0, "max_altitude_m": self.max_altitude_m > self.min_altitude_m,
            "speed_m_s": self.speed_m_s > 0, "max_speed_m_s": self.max_speed_m_s > 0,
            "photo_stop_s": self.photo_stop_s >= 0, "yaw_rate_deg_s": self.yaw_rate_deg_s > 0,
        }
        for name, ok in checks.items():
            value = getattr(self, name)
            if not (ok and math.isfinite(value)):
                option = name.removesuffix("_deg_s").removesuffix("_m_s").removesuffix("_m").removesuffix("_s")
                raise LimitError(f"--{option.replace('_', '-')} {value!r} is not allowed (radii, altitudes and times "
                                 ">= 0, speeds and rates > 0, the maximum altitude above the minimum)")
        if self.speed_m_s > self.max_speed_m_s:
            raise LimitError(f"--speed {self.speed_m_s:g} m/s is above --max-speed {self.max_speed_m_s:g} m/s")

    @classmethod
    def planned(cls, safety_radius_m: float | None = None, min_altitude_m: float | None = None) -> SafetyLimits:
        """The defaults, or what a route was planned for (`--safety-radius`, `--min-altitude`): the radius as
        the drone radius with no further position error."""
        out = cls()
        if safety_radius_m is not None:
            out = replace(out, drone_radius_m=safety_radius_m, position_error_m=0.0)
        if min_altitude_m is not None:
            out = replace(out, min_altitude_m=min_altitude_m)
        return out

    @property
    def safety_radius_m(self) -> float:
        """Distance every point of the flight keeps from every building: drone radius + position error."""
        return self.drone_radius_m + self.position_error_m


class Obstacles:
    """The city's buildings as shapely polygons with a bottom and top altitude, in an STR tree (the top of a
    clipped footprint is `inf`: its real roof is above the field)."""

    def __init__(self, city: City):
        geoms, bottom, top, building = [], [], [], []
        self.clipped = {k for k, b in enumerate(city.buildings) if b.footprint is not None and b.footprint.clipped}
        for b_id, b in enumerate(city.buildings):
            fp = b.footprint
            if fp is not None:
                geoms.append(shapely.Polygon(fp.outer, fp.holes))
                bottom.append(float(getattr(fp, "bottom", 0)))
                top.append(math.inf if fp.clipped else float(fp.height))
                building.append(b_id)
            else:
                for box in b.boxes:
                    geoms.append(shapely.box(box.min[0], box.min[1], box.max[0], box.max[1]))
                    bottom.append(float(box.min[2]))
                    top.append(float(box.max[2]))
                    building.append(b_id)
        self.geoms = np.array(geoms, dtype=object)
        self.bottom, self.top = np.array(bottom), np.array(top)
        self.building = np.array(building, dtype=np.int64)
        self.tree = STRtree(self.geoms)

    def clearance(self, a: np.ndarray, b: np.ndarray,
                  within_m: float = REPORT_DISTANCE_M) -> tuple[np.ndarray, np.ndarray]:
        """Per segment `a[n] -> b[n]` (3D, metres), its clearance to the nearest obstacle (see the module
        docstring; `inf` when none is within `within_m`) and that obstacle's building id (-1 if none)."""
        a, b = np.atleast_2d(np.asarray(a, dtype=np.float64)), np.atleast_2d(np.asarray(b, dtype=np.float64))
        lines = shapely.linestrings(np.stack([a[:, :2], b[:, :2]], axis=1))
        flat = np.all(a[:, :2] == b[:, :2], axis=1)
        if flat.any():
            lines[flat] = shapely.points(a[flat, :2])
        seg, obs = self.tree.query(lines, predicate="dwithin", distance=within_m)
        out = np.full(len(a), np.inf)
        near = np.full(len(a), -1, dtype=np.int64)
        if len(seg) == 0:
            return out, near
        d_xy = shapely.distance(lines[seg], self.geoms[obs])
        z_lo, z_hi = np.minimum(a[seg, 2], b[seg, 2]), np.maximum(a[seg, 2], b[seg, 2])
        d_z = np.maximum(0.0, np.maximum(z_lo - self.top[obs], self.bottom[obs] - z_hi))
        d = np.hypot(d_xy, d_z)
        order = np.lexsort((d, seg))  # per segment, its nearest obstacle first
        first = order[np.r_[True, seg[order][1:] != seg[order][:-1]]]
        out[seg[first]] = d[first]
        near[seg[first]] = self.building[obs[first]]
        return out, near

    def free_voxels(self, size: tuple[int, int, int], radius_m: float) -> np.ndarray:
        """Bool grid `size`: True where the voxel centre is at least `radius_m` from every obstacle
        (the planners' inflation of the footprints by the safety radius)."""
        free = np.ones(size, dtype=bool)
        if radius_m <= 0:
            return free
        zc = np.arange(size[2]) + 0.5
        for g, z0, z1 in zip(self.geoms, self.bottom, self.top):
            x0, y0, x1, y1 = g.bounds
            i = np.arange(max(0, math.floor(x0 - radius_m)), min(size[0], math.ceil(x1 + radius_m)))
            j = np.arange(max(0, math.floor(y0 - radius_m)), min(size[1], math.ceil(y1 + radius_m)))
            if not len(i) or not len(j):
                continue
            ii, jj = np.meshgrid(i, j, indexing="ij")
            d = shapely.distance(shapely.points(ii.ravel() + 0.5, jj.ravel() + 0.5), g).reshape(ii.shape)
            close = d < radius_m
            if not close.any():
                continue
            h = np.sqrt(radius_m * radius_m - d[close] ** 2)  # vertical reach of the radius at that column
            blocked = (zc[None, :] > z0 - h[:, None]) & (zc[None, :] < z1 + h[:, None])
            ci, cj = ii[close], jj[close]
            free[ci, cj, :] &= ~blocked
        return free


    def free_diagonals(self, size: tuple[int, int, int], radius_m: float) -> np.ndarray:
        """Bool `size + (4,)`: True where the horizontal segment from the voxel's centre to the centre of its
        diagonal neighbour along `DIAGONALS[d]` keeps `radius_m` from every obstacle (the module docstring's
        segment distance; the end voxels' own check is `free_voxels`). A neighbour outside the field is
        False."""
        nx, ny, nz = size
        free = np.ones((nx, ny, nz, len(DIAGONALS)), dtype=bool)
        for d, (dx, dy) in enumerate(DIAGONALS):  # the neighbour beyond the field's edge
            free[-1 if dx > 0 else 0, :, :, d] = False
            free[:, -1 if dy > 0 else 0, :, d] = False
        if radius_m <= 0:
            return free
        zc = np.arange(nz) + 0.5
        for g, z0, z1 in zip(self.geoms, self.bottom, self.top):
            x0, y0, x1, y1 = g.bounds
            i = np.arange(max(0, math.floor(x0 - radius_m) - 1), min(nx, math.ceil(x1 + radius_m) + 1))
            j = np.arange(max(0, math.floor(y0 - radius_m) - 1), min(ny, math.ceil(y1 + radius_m) + 1))
            if not len(i) or not len(j):
                continue
            ii, jj = (v.ravel() for v in np.meshgrid(i, j, indexing="ij"))
            for d, (dx, dy) in enumerate(DIAGONALS):
                a = np.stack([ii + 0.5, jj + 0.5], axis=1)
                lines = shapely.linestrings(np.stack([a, a + (dx, dy)], axis=1))
                dist = shapely.distance(lines, g)
                close = dist < radius_m
                if not close.any():
                    continue
                h = np.sqrt(radius_m * radius_m - dist[close] ** 2)  # vertical reach of the radius there
                blocked = (zc[None, :] > z0 - h[:, None]) & (zc[None, :] < z1 + h[:, None])
                free[ii[close], jj[close], :, d] &= ~blocked
        return free


DIAGONALS = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.int64)
"""The four diagonal moves of the 8-heading world (odd yaw indices 1, 3, 5, 7), as `free_diagonals` orders them."""


@dataclass
class SafetyReport:
    """The verdict on one path: problems (one line each, first step first) and what it costs to fly."""

    problems: list[str]
    segments: int
    length_m: float
    min_clearance_m: float
    nearest_building: int
    safety_radius_m: float
    flight_time_s: float
    photos: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def text(self) -> str:
        clear = f"{self.min_clearance_m:.2f} m (building {self.nearest_building})" if math.isfinite(
            self.min_clearance_m) else f"over {REPORT_DISTANCE_M:g} m"
        verdict = "safe" if self.ok else f"UNSAFE ({len(self.problems)} problem(s))"
        return (f"{verdict}: {self.segments:,} segments, {self.length_m:,.0f} m, closest approach {clear}, "
                f"safety radius {self.safety_radius_m:.2f} m, flight time {self.flight_time_s / 60:.1f} min "
                f"with {self.photos:,} photo stops")


def check_path(city: City, points: np.ndarray, labels: list[str], limits: SafetyLimits, takeoff_z: float,
               exempt_min_altitude: np.ndarray | None = None, photo_stops: int = 0, turn_deg: float = 0.0,
               obstacles: Obstacles | None = None) -> SafetyReport:
    """Check the polyline `points` `(n, 3)` (local metres); `labels[s]` names segment `s` (points s -> s + 1)
    in the messages; `exempt_min_altitude[s]` marks the take-off / landing segments; `takeoff_z` is the local
    height of the ground under the take-off point (altitude 0)."""
    pts = np.asarray(points, dtype=np.float64)
    obstacles = obstacles or Obstacles(city)
    a, b = pts[:-1], pts[1:]
    n = len(a)
    exempt = np.zeros(n, dtype=bool) if exempt_min_altitude is None else np.asarray(exempt_min_altitude, bool)
    radius = limits.safety_radius_m
    problems: list[tuple[int, str]] = []

    def where(s: int) -> str:
        return f"{labels[s]}: ({_xyz(a[s])}) -> ({_xyz(b[s])})"

    if n:
        clear, near = obstacles.clearance(a, b, max(REPORT_DISTANCE_M, radius))
        for s in np.flatnonzero(clear < radius).tolist():
            what = f"building {near[s]}"
            if near[s] in obstacles.clipped:
                what += (f" (clipped at the field's ceiling {city.size[2]} m: the real building is taller, so nothing "
                         f"may fly over it)")
            problems.append((s, f"{where(s)} passes {clear[s]:.2f} m from {what}, closer than the safety radius "
                                f"{radius:.2f} m"))
        size = np.array(city.size, dtype=np.float64)
        outside = np.any((a < 0) | (a > size) | (b < 0) | (b > size), axis=1)
        for s in np.flatnonzero(outside).tolist():
            problems.append((s, f"{where(s)} leaves the field / geofence [0, {size[0]:g}] x [0, {size[1]:g}] x "
                                f"[0, {size[2]:g}] m"))
        alt_lo = np.minimum(a[:, 2], b[:, 2]) - takeoff_z
        alt_hi = np.maximum(a[:, 2], b[:, 2]) - takeoff_z
        for s in np.flatnonzero((alt_lo < limits.min_altitude_m - 1e-9) & ~exempt).tolist():
            problems.append((s, f"{where(s)} flies at {alt_lo[s]:.2f} m above take-off, below the minimum "
                                f"altitude {limits.min_altitude_m:g} m"))
        for s in np.flatnonzero(alt_hi > limits.max_altitude_m + 1e-9).tolist():
            problems.append((s, f"{where(s)} climbs to {alt_hi[s]:.2f} m above take-off, above the maximum "
                                f"altitude {limits.max_altitude_m:g} m"))
        k = int(np.argmin(clear))
        min_clear, nearest = float(clear[k]), int(near[k])
    else:
        min_clear, nearest = math.inf, -1
    length = float(np.linalg.norm(b - a, axis=1).sum())
    time_s = length / limits.speed_m_s + photo_stops * limits.photo_stop_s + turn_deg / limits.yaw_rate_deg_s
    problems.sort(key=lambda p: p[0])
    return SafetyReport([p for _, p in problems], n, length, min_clear, nearest, radius, time_s, photo_stops)


def _xyz(p: np.ndarray) -> str:
    return ", ".join(f"{c:g}" for c in np.round(p, 2))


def route_segments(poses: np.ndarray, headings: int = 4) -> tuple[np.ndarray, list[str], int]:
    """A lattice route `(T, 4)` as its polyline of straight runs (a run of one move: axis or diagonal):
    points (voxel centres, metres), one label per run naming its route steps and CSV lines, and the number
    of turns (360 / `headings` degrees each)."""
    poses = np.asarray(poses, dtype=np.int64)
    keep = np.r_[True, np.any(poses[1:, :3] != poses[:-1, :3], axis=1)]
    idx = np.flatnonzero(keep)
    xyz = poses[idx, :3]
    turns = int((np.diff(poses[:, 3]) % headings != 0).sum())
    if len(idx) < 2:
        return xyz + 0.5, [], turns
    move = np.diff(xyz, axis=0)
    bend = np.r_[True, np.any(move[1:] != move[:-1], axis=1), True]  # a run ends where the move changes
    ends = np.flatnonzero(bend)
    points = xyz[ends] + 0.5
    labels = []
    for s, e in zip(ends[:-1], ends[1:]):
        t0, t1 = idx[s] + 1, idx[e]  # route steps (rows) of the run's first and last move
        labels.append(f"route step {t0} (CSV line {t0 + 2})" if t0 == t1
                      else f"route steps {t0}-{t1} (CSV lines {t0 + 2}-{t1 + 2})")
    return points, labels, turns


def check_route(city: City, poses: np.ndarray, limits: SafetyLimits, photo_stops: int = 0,
                obstacles: Obstacles | None = None, headings: int = 4) -> SafetyReport:
    """Check a lattice route (voxel poses, the first the take-off; yaw indices of `headings`) as it would
    be flown, run by run: every segment, diagonal ones included, against the real polygons."""
    poses = np.asarray(poses, dtype=np.int64)
    points, labels, turns = route_segments(poses, headings)
    takeoff_z = float(poses[0, 2])  # the take-off voxel's floor: altitude 0
    exempt = np.zeros(len(labels), dtype=bool)
    start_xy = points[0, :2]
    for s in range(len(labels)):  # the first climb from the take-off point, and the last descent to it
        if np.all(points[s, :2] == start_xy) and np.all(points[s + 1, :2] == start_xy):
            exempt[s] = True
        else:
            break
    for s in range(len(labels) - 1, -1, -1):
        column = np.all(points[s, :2] == start_xy) and np.all(points[s + 1, :2] == start_xy)
        if column and points[s + 1, 2] < points[s, 2]:
            exempt[s] = True
        else:
            break
    return check_path(city, points, labels, limits, takeoff_z, exempt, photo_stops, 360.0 / headings * turns,
                      obstacles)
