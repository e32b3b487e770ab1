"""Mission files a pilot can fly: a lattice route as few legs, photo points, and four file formats.

From lattice poses (`routes`) to a mission:
- Legs: consecutive moves in one direction at one yaw become one straight leg (the sweep's sideways
  moves keep the yaw, so a leg along a wall runs parallel to it, facing it); a heading change happens on
  the spot, as a MAVLink CONDITION_YAW with its turning direction, one per turn kept by the route.
  Beside a wall off the lattice, where the route zig-zags and turns at every step, a stretch becomes one
  straight leg facing the wall's real normal (a facing leg), and a staircase at one yaw one straight leg,
  each within `PARALLEL_TOL_DEG` of parallel to the wall and re-expanding to the cells the stretch saw
  (paper rule only: a camera mission keeps its legs on the lattice).
- Headings (`EnvConfig.headings`): with 8, yaws come in 45 degree steps and a route moves diagonally at odd
  yaws (sqrt(2) m a move); a run of one diagonal move becomes one straight leg like an axis run, turns on the
  spot are 45 degrees each, and there are no facing legs (the route's own diagonals and 45 degree yaws already
  follow a wall turned by 45 degrees). A drone facing a diagonal moves only diagonally, so a route that flies
  along an axis looking 45 degrees off it turns there and back at every step (move at the even yaw, turn to
  the odd one, photograph, turn back): such a stretch becomes one straight leg flown facing the odd yaw, its
  photos by distance trigger (a glance leg, paper rule only, re-expanded to the same lattice poses).
- Photo points: every pose that sees a facade cell first (the env's rule with every cell in view
  counting: the forward ray's cell, or with `EnvConfig(inspection="camera")` every cell in the camera's
  view, replayed in the env by `CameraViews`) takes one photo facing that wall. A photo at a waypoint is IMAGE_START_CAPTURE; photos
  inside a leg evenly spaced from the leg's start are a distance trigger (DO_SET_CAM_TRIGG_DIST at that
  spacing, param 3 = 0 so it does not shoot at the start, switched off at the leg's end) when it shoots
  exactly those points (its last shot may be the end's photo); irregularly spaced ones a waypoint and a
  capture each. A turn on the spot (and its photos) is followed by a NAV_DELAY that holds the drone
  there for the turn and the photos: ArduPilot runs the commands after a waypoint while it executes the
  next navigation command, which then is the delay at that place instead of the flight to the next
  waypoint (PX4 also implements NAV_DELAY's seconds).
- Gimbal: each file sets the camera's pitch after take-off (DO_GIMBAL_MANAGER_PITCHYAW; Litchi: every row's
  gimbal pitch): the pitch of the camera the photo points were computed for (`CameraConfig.pitch_deg`; level
  for the paper rule), so a gimbal left pointing down by an earlier flight does not photograph the ground.
- Files: at most `max_waypoints` positional items (take-off and NAV_WAYPOINT) each (numbered files); every file takes off at the
  take-off point (the route's first pose), flies to where the previous file stopped at a transit
  altitude above every roof, flies its part, climbs, returns above the take-off point and lands (RTL);
  a transit goes around the buildings clipped at the field's ceiling (`--max-height`), which have no roof
  to fly over, through their corners grown by the safety radius (`_Detours`).
- Geo-referencing through `geo.LocalFrame`; compass headings; altitudes above the ground under the
  take-off point (the floor of the first pose's voxel, where the drone arms and zeroes its altitude), so a
  pose at voxel centre z = 1.5 m over take-off ground at z = 0 is written as 1.5 m.

`expand_items` turns a mission (items with local positions, e.g. read back from any of the four files)
into lattice poses again, so the env can replay it; `tools/export_mission.py` is the command line.
"""

from __future__ import annotations

import bisect
import csv
import json
import math
import textwrap
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import shapely
from tqdm import tqdm

from .city import EMPTY, City
from .config import EnvConfig, heading_vectors
from .geo import LocalFrame
from .routes import headings_of, path_length_m, yaw_step_deg
from .safety import Obstacles, SafetyLimits, SafetyReport, check_path

FORMATS = ("plan", "wpl", "kml", "litchi")
SUFFIX = {"plan": ".plan", "wpl": ".waypoints", "kml": ".kml", "litchi": ".csv"}

NAV_WAYPOINT, NAV_RETURN_TO_LAUNCH, NAV_TAKEOFF, NAV_DELAY = 16, 20, 22, 93
CONDITION_YAW, DO_CHANGE_SPEED, DO_SET_CAM_TRIGG_DIST, IMAGE_START_CAPTURE = 115, 178, 206, 2000
DO_GIMBAL_MANAGER_PITCHYAW = 1000
"""Params: pitch (degrees, positive up), yaw (0: straight ahead; flags 0, in the vehicle's frame), pitch and yaw
rates 0 (the angles are used); ArduPilot 4.3+ and PX4 1.13+ run it as a mission command."""
POSITIONAL = (NAV_WAYPOINT, NAV_TAKEOFF)
FRAME_GLOBAL, FRAME_MISSION, FRAME_GLOBAL_RELATIVE_ALT = 0, 2, 3
FIRMWARE = {"ardupilot": 3, "px4": 12}
"""QGroundControl firmwareType: MAV_AUTOPILOT_ARDUPILOTMEGA, MAV_AUTOPILOT_PX4."""
VEHICLE_QUADROTOR = 2
LITCHI_MAX_WAYPOINTS = 99
LITCHI_MAX_ACTIONS = 15
LITCHI_TAKE_PHOTO, LITCHI_ROTATE_AIRCRAFT = 1, 4
TRANSIT_MARGIN_M = 2.0
"""Transit altitude: this far above the tallest roof plus the safety radius."""
DETOUR_MARGIN_M = 1.0
"""A transit around a clipped building (`_Detours`) passes its corners this far beyond the safety radius."""
DETOUR_EPS_M = 0.01
"""A detour's legs keep at least the safety radius plus this from the clipped footprints."""
TURN_LEFT, TURN_RIGHT = -1, 1
"""CONDITION_YAW param 3: -1 counter-clockwise (a left turn seen from above), 1 clockwise, 0 the short way."""


class MissionError(ValueError):
    """A mission that cannot be built or written (the message names the option or file)."""


@dataclass(frozen=True)
class Item:
    """One mission item: a MAVLink command, a local position (metres) for positional ones, params 1-4."""

    command: int
    xyz: tuple[float, float, float] | None = None
    params: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    label: str = ""
    """What the item comes from ("route step 57", "transit"), for the safety messages."""
    turn_deg: float = 0.0
    """CONDITION_YAW: the turn the route makes here (a multiple of 90, or with 8 headings of 45 degrees), for
    the flight time."""
    settle: bool = False
    """A NAV_DELAY that keeps the drone at the last waypoint while the turn (and photos) before it run:
    ArduPilot executes the commands after a waypoint during the next navigation command."""


@dataclass
class MissionFile:
    items: list[Item]
    photos: list[tuple[tuple[float, float, float], float, int]]
    """Photo points: local position, compass heading, route step."""
    images: int = 0
    """Images the file takes: a capture each, and every shot of its distance triggers (those past a leg's
    last photo point included)."""

    @property
    def waypoints(self) -> int:
        """NAV_WAYPOINT items (the figure per km; the file limit also counts the take-off)."""
        return sum(it.command == NAV_WAYPOINT for it in self.items)

    @property
    def waits_s(self) -> float:
        """Seconds the file holds the drone still as an autopilot runs it: the NAV_WAYPOINT holds (param 1) and
        the NAV_DELAYs (the turns on the spot and the photos run during them)."""
        return float(sum(it.params[0] for it in self.items if it.command in (NAV_WAYPOINT, NAV_DELAY)))

    @property
    def holds(self) -> int:
        """NAV_DELAY items holding the drone in place during a turn on the spot and its photos."""
        return sum(it.command == NAV_DELAY for it in self.items)


@dataclass
class Mission:
    """A route as mission files: the frame, the take-off point, the files and the figures for the README."""

    frame: LocalFrame
    home: tuple[float, float, float]
    """The take-off pose's voxel centre (local metres): where each file's take-off climbs from and lands."""
    ground_z: float
    """Local height of the ground under the take-off point (the take-off voxel's floor): altitude 0."""
    files: list[MissionFile]
    limits: SafetyLimits
    field_size: tuple[int, int, int]
    lattice_poses: int
    route_length_m: float
    transit_z: float
    photo_points: int
    gimbal_pitch_deg: float = 0.0
    """The camera's pitch every file sets (degrees, positive up)."""

    @property
    def waypoints(self) -> int:
        return sum(f.waypoints for f in self.files)

    @property
    def holds(self) -> int:
        return sum(f.holds for f in self.files)

    @property
    def images(self) -> int:
        return sum(f.images for f in self.files)

    def per_km(self, n: int) -> float:
        return n / (self.route_length_m / 1000.0) if self.route_length_m else math.inf

    def altitude(self, z: float) -> float:
        """Altitude of local height `z` above the ground under the take-off point (the drone's zero)."""
        return float(z) - self.ground_z

    def lonlat(self, xyz) -> tuple[float, float]:
        lon, lat = self.frame.to_lonlat(xyz[0], xyz[1])
        return float(lon), float(lat)

    def summary(self, fmt: str = "") -> str:
        """The figures in one line; for `fmt` "litchi" without the holds (Litchi runs a waypoint's actions
        before it flies on: the file has no NAV_DELAY)."""
        holds = "" if fmt == "litchi" else f"; + {self.holds:,} NAV_DELAY holds after turns"
        return (f"{len(self.files)} file(s), {self.waypoints:,} waypoints (NAV_WAYPOINT, "
                f"{self.per_km(self.waypoints):,.1f} per km{holds}) "
                f"for {self.lattice_poses:,} lattice poses ({self.per_km(self.lattice_poses):,.1f} per km, "
                f"{self.lattice_poses / max(self.waypoints, 1):.1f}x fewer waypoints), {self.photo_points:,} photo points "
                f"({self.images:,} images, gimbal pitch {self.gimbal_pitch_deg:g} deg), "
                f"route {self.route_length_m:,.0f} m")


# ------------------------------------------------------------------------------------------ building


class CameraViews:
    """The camera rule's seeing for missions (`EnvConfig(inspection="camera")`): a camera pose sees many
    cells, occlusion included, so a route is replayed in a one-env `InspectionEnv` with every cell in view
    counting (the rule the camera sweep's summary and the coverage export use). Needs Taichi initialised."""

    def __init__(self, city: City, cfg: EnvConfig):
        from .env import InspectionEnv

        self.city = city
        self.headings = headings_of(cfg)
        self.env = InspectionEnv(city, 1, replace(cfg, one_building=False), quality=True)
        self._last: tuple[bytes, np.ndarray] | None = None

    def first_seen(self, poses: np.ndarray) -> np.ndarray:
        """Per cell, the route row at which the camera first sees it (-1 never); the last route's answer
        is kept (the mission asks twice)."""
        from .routes import poses_to_actions

        poses = np.ascontiguousarray(poses, dtype=np.int64)
        if self._last is None or self._last[0] != poses.tobytes():
            actions = poses_to_actions(self.city, poses, headings=self.headings)
            self._last = (poses.tobytes(), self.env.replay_steps(actions))
        return self._last[1].copy()


def view_table(city: City, cfg: EnvConfig | None = None):
    """What sees what under `cfg`'s inspection rule: the env's view table (which pose sees which cell, as
    the planners build it) for the paper's rule, `CameraViews` for the camera's."""
    from .planners.lattice import build_view_table

    cfg = cfg or EnvConfig()
    if cfg.inspection == "camera":
        return CameraViews(city, cfg)
    return build_view_table(city.grid, city.cells, cfg.inspect_distance, headings_of(cfg))


def cells_seen_by(table, poses: np.ndarray) -> set[int]:
    """The cells route `poses` sees (its first row, the take-off, excluded) under `view_table`'s rule."""
    if isinstance(table, CameraViews):
        return set(np.flatnonzero(table.first_seen(poses) >= 1).tolist())
    return set(table.cells_seen(np.asarray(poses, dtype=np.int64)[1:]).tolist()) - {-1}


def photo_rows(city: City, poses: np.ndarray, cfg: EnvConfig | None = None, table=None) -> np.ndarray:
    """Bool per route row: the pose sees a facade cell that no earlier pose saw (the start pose excluded,
    as the env inspects after each action); under the camera rule, a row where the camera sees a new cell."""
    table = view_table(city, cfg) if table is None else table
    out = np.zeros(len(poses), dtype=bool)
    if isinstance(table, CameraViews):
        step = table.first_seen(poses)
        out[np.unique(step[step >= 1])] = True
        return out
    seen = table.cells_seen(np.asarray(poses, dtype=np.int64))
    seen[0] = -1
    rows = np.flatnonzero(seen >= 0)
    _, first = np.unique(seen[rows], return_index=True)
    out[rows[first]] = True
    return out


# ------------------------------------------------------------------------------------------ facing legs


def line_cells(a: tuple[int, int], b: tuple[int, int]) -> list[tuple[int, int]]:
    """The 4-connected columns from `a` (excluded) to `b` (included) that follow the straight line between
    their centres: the next step is along the axis whose next column boundary the line meets first
    (x on a tie)."""
    (x, y), (bx, by) = a, b
    nx, ny = abs(bx - x), abs(by - y)
    sx, sy = (1 if bx > x else -1), (1 if by > y else -1)
    ix = iy = 0
    out = []
    while ix < nx or iy < ny:
        if iy >= ny or (ix < nx and (2 * ix + 1) * ny <= (2 * iy + 1) * nx):
            ix += 1
            x += sx
        else:
            iy += 1
            y += sy
        out.append((x, y))
    return out


def facing_pair(phi_deg: float) -> tuple[int, int]:
    """The two lattice yaws on either side of a local facing angle (degrees, 0 = +x, counter-clockwise)."""
    a = int(math.floor((phi_deg % 360.0) / 90.0)) % 4
    return a, (a + 1) % 4


def facing_leg_poses(start: tuple[int, int, int, int], target: tuple[int, int], pair: tuple[int, int]) -> list:
    """Lattice poses of a leg flown facing a wall that is not on the lattice: at the start and at every
    column of `line_cells` the drone looks both ways (the two yaws of `pair`, turning from one to the
    other), which a camera pointed between them sees. `start`'s yaw is one of the pair."""
    i, j, k, yaw = (int(v) for v in start)
    out = []
    yaw = pair[1] if yaw == pair[0] else pair[0]
    out.append((i, j, k, yaw))
    for i, j in line_cells((i, j), target):
        out.append((i, j, k, yaw))
        yaw = pair[1] if yaw == pair[0] else pair[0]
        out.append((i, j, k, yaw))
    return out


PARALLEL_DEG = 20.0
"""A wall edge within this angle of a leg's direction counts as the wall the leg runs along."""


def _edges(obstacles: Obstacles, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Start and end points of every edge of obstacle `k`'s rings (cached on the obstacles)."""
    cache = obstacles.__dict__.setdefault("_edges", {})
    if k not in cache:
        g = obstacles.geoms[k]
        rings = [np.asarray(g.exterior.coords)] + [np.asarray(r.coords) for r in g.interiors]
        cache[k] = (np.concatenate([r[:-1] for r in rings]), np.concatenate([r[1:] for r in rings]))
    return cache[k]


def wall_angle(obstacles: Obstacles, a: np.ndarray, b: np.ndarray) -> float | None:
    """Local angle (degrees) a drone flying from `a` to `b` (ground points) faces to look straight at the
    nearest wall edge running along the leg (within `PARALLEL_DEG`), or None when there is none."""
    leg = shapely.linestrings([a, b])
    p0, p1 = _edges(obstacles, int(obstacles.tree.query_nearest(leg)[0]))
    e, u = p1 - p0, b - a
    sin = np.abs(e[:, 0] * u[1] - e[:, 1] * u[0]) / (np.linalg.norm(e, axis=1) * np.linalg.norm(u))
    along = sin < math.sin(math.radians(PARALLEL_DEG))
    if not along.any():
        return None
    d = shapely.distance(leg, shapely.linestrings(np.stack([p0[along], p1[along]], axis=1)))
    k = int(np.argmin(d))
    e0, e1 = p0[along][k], p1[along][k]
    n = np.array([-(e1 - e0)[1], (e1 - e0)[0]])
    if np.dot(n, e0 - (a + b) / 2) < 0:
        n = -n
    return math.degrees(math.atan2(n[1], n[0])) % 360.0


PARALLEL_TOL_DEG = 5.0
"""A diagonal leg runs within this angle of the wall beside it (a staircase of 1 m steps between two
voxel centres is within atan(1 / length) of the line)."""
MIN_FACING_ROWS = 4
"""A facing leg replaces at least this many lattice rows."""
FACING_MARGIN_DEG = 1.0
"""A wall within this angle of a lattice direction is flown on the lattice."""


PROGRESS_POSES = 20_000
"""Routes with this many poses show a progress bar while their legs are chosen."""
MAX_TRIES = 24
"""Ends tried per start of a diagonal leg, from the farthest: all of them on short stretches, spread
evenly over long ones (a long wall is usually flown in one leg or in a few)."""


def _candidates(t: int, end: int) -> list[int]:
    ends = list(range(end, t + MIN_FACING_ROWS - 1, -1))
    if len(ends) <= MAX_TRIES:
        return ends
    return sorted({ends[round(k * (len(ends) - 1) / (MAX_TRIES - 1))] for k in range(MAX_TRIES)}, reverse=True)


def _facing_legs(city: City, p: np.ndarray, table, obstacles: Obstacles, radius_m: float) -> dict[int, tuple]:
    """Start row -> (end row, local facing angle or None) of the diagonal legs (module docstring): a
    horizontal, monotone stretch of the route that looks only along two neighbouring yaws beside a wall
    off the lattice (a facing leg), or along one yaw (a staircase flown straight at that yaw, angle None),
    replaced by the straight leg between its ends when that leg keeps the safety radius from the real
    walls, its lattice re-expansion (`facing_leg_poses`, or `line_cells` at the one yaw) stays in free
    voxels, sees every cell the stretch saw, and sees no cell the whole route does not."""
    slanted = set()
    for k in range(len(obstacles.geoms)):  # obstacles with an edge off the lattice
        p0, p1 = _edges(obstacles, k)
        a = np.degrees(np.arctan2(p1[:, 1] - p0[:, 1], p1[:, 0] - p0[:, 0])) % 90.0
        if np.any(np.minimum(a, 90.0 - a) >= FACING_MARGIN_DEG):
            slanted.add(k)
    seen = table.cells_seen(p)
    seen_all = set(seen.tolist()) - {-1}
    grid = city.grid
    n = len(p)
    d = np.diff(p, axis=0)
    yaw_changes = np.r_[0, np.cumsum(d[:, 3] != 0)]  # turns before each row
    legs: dict[int, tuple] = {}
    bar = tqdm(total=2 * n, desc="mission legs", unit="pose", leave=False, disable=n < PROGRESS_POSES)
    for diagonal_pass in (False, True):  # facing legs first, then staircases at one yaw between them
        starts = sorted(legs)
        t = 0
        no_wall_until = -1  # the stretch from an earlier start ended here along no wall off the lattice
        while t < n - MIN_FACING_ROWS:
            bar.n = t + diagonal_pass * n
            bar.refresh() if t % 512 == 0 else None
            cap = n - 1
            if diagonal_pass:
                k = bisect.bisect_right(starts, t)
                if k and t < legs[starts[k - 1]][0]:  # inside a facing leg
                    t = legs[starts[k - 1]][0]
                    continue
                cap = starts[k] if k < len(starts) else n - 1
            yaws = {int(p[t, 3])}
            signs = [0, 0]
            end = end1 = t  # the stretch, and its part at the first yaw
            for e in range(t + 1, cap + 1):
                if p[e, 2] != p[t, 2]:
                    break
                if len(yaws) == 1 and p[e, 3] != p[t, 3]:
                    end1 = e - 1
                yaws.add(int(p[e, 3]))
                if len(yaws) > 2 or (len(yaws) == 2 and (max(yaws) - min(yaws)) % 2 == 0):
                    break
                ok = True
                for axis in (0, 1):
                    m = int(d[e - 1, axis])
                    if m and signs[axis] and m != signs[axis]:
                        ok = False
                    signs[axis] = signs[axis] or m
                if not ok:
                    break
                end = e
            if len(yaws) == 1:
                end1 = end
            found = None
            # the wall along the whole stretch: off the lattice, or no facing leg starts here
            whole = None
            if not diagonal_pass and p[t, 0] != p[end, 0] and p[t, 1] != p[end, 1] and len(yaws) == 2 and \
                    end - t >= MIN_FACING_ROWS and end != no_wall_until and \
                    int(obstacles.tree.query_nearest(shapely.points(p[t, :2] + 0.5))[0]) in slanted:
                whole = wall_angle(obstacles, p[t, :2] + 0.5, p[end, :2] + 0.5)
                if whole is None or min(whole % 90.0, 90.0 - whole % 90.0) < FACING_MARGIN_DEG:
                    no_wall_until = end
            if whole is not None and min(whole % 90.0, 90.0 - whole % 90.0) >= FACING_MARGIN_DEG:
                for e in _candidates(t, end):
                    a, b = p[t], p[e]
                    if a[0] == b[0] or a[1] == b[1] or yaw_changes[e] == yaw_changes[t]:
                        continue
                    phi = wall_angle(obstacles, a[:2] + 0.5, b[:2] + 0.5)
                    if phi is None:
                        continue
                    heading = math.degrees(math.atan2(b[1] - a[1], b[0] - a[0]))
                    if abs((heading - phi) % 180.0 - 90.0) > PARALLEL_TOL_DEG:
                        continue  # the leg runs parallel to the wall
                    pair = facing_pair(phi)
                    off = min(phi % 90.0, 90.0 - phi % 90.0)
                    if off < FACING_MARGIN_DEG or int(a[3]) not in pair or set(p[t:e + 1, 3].tolist()) != set(pair):
                        continue
                    ex = np.array(facing_leg_poses(tuple(a), (int(b[0]), int(b[1])), pair), dtype=np.int64)
                    if np.any(grid[ex[:, 0], ex[:, 1], ex[:, 2]] != EMPTY):
                        continue
                    clear, _ = obstacles.clearance(a[None, :3] + 0.5, b[None, :3] + 0.5)
                    if clear[0] < radius_m:
                        continue
                    s_ex = set(table.cells_seen(ex).tolist()) - {-1}
                    s_or = set(seen[t + 1:e + 1].tolist()) - {-1}
                    if s_or <= s_ex <= seen_all:
                        found = (e, phi)
                        break
            if diagonal_pass and end1 - t >= MIN_FACING_ROWS:  # a staircase at one yaw: one diagonal leg
                for e in _candidates(t, end1):
                    a, b = p[t], p[e]
                    if a[0] == b[0] or a[1] == b[1]:
                        continue
                    phi = wall_angle(obstacles, a[:2] + 0.5, b[:2] + 0.5)
                    heading = math.degrees(math.atan2(b[1] - a[1], b[0] - a[0]))
                    if phi is None or abs((heading - phi) % 180.0 - 90.0) > PARALLEL_TOL_DEG:
                        continue  # only along a wall, parallel to it
                    ex = np.array([(i, j, int(a[2]), int(a[3])) for i, j in line_cells((int(a[0]), int(a[1])),
                                                                                       (int(b[0]), int(b[1])))])
                    if np.any(grid[ex[:, 0], ex[:, 1], ex[:, 2]] != EMPTY):
                        continue
                    if obstacles.clearance(a[None, :3] + 0.5, b[None, :3] + 0.5)[0][0] < radius_m:
                        continue
                    s_ex = set(table.cells_seen(ex).tolist()) - {-1}
                    if set(seen[t + 1:e + 1].tolist()) - {-1} <= s_ex <= seen_all:
                        found = (e, None)
                        break
            if found:
                legs[t] = found
                t = found[0]
            else:
                t += 1
    bar.close()
    return legs


MIN_GLANCE_MOVES = 2
"""A glance leg (8 headings, module docstring) replaces at least this many moves and their turns."""


def _glance_legs(p: np.ndarray, photo: np.ndarray) -> dict[int, tuple[int, float]]:
    """8 headings: start row -> (end row, local facing angle) of the glance legs of lattice poses `p` (no
    repeated rows) with photo flags `photo`: from a pose at an odd yaw b, n >= `MIN_GLANCE_MOVES` times a turn
    to the even yaw a next to b that lies along the move, one axis move at a (the same each time), a turn back
    to b; a photo at every b row after a move and none at the a rows."""
    vectors = heading_vectors(8)
    legs: dict[int, tuple[int, float]] = {}
    t, n = 0, len(p)
    while t < n - 3:
        b = int(p[t, 3])
        e, a, move = t, None, None
        while b % 2 and e + 3 < n:
            r0, r1, r2, r3 = p[e], p[e + 1], p[e + 2], p[e + 3]
            m = r2[:3] - r1[:3]
            yaw_a = int(r1[3])
            ok = (np.array_equal(r1[:3], r0[:3]) and yaw_a in ((b + 1) % 8, (b - 1) % 8) and r2[3] == yaw_a
                  and r3[3] == b and np.array_equal(r3[:3], r2[:3]) and m[2] == 0 and np.abs(m).sum() == 1
                  and abs(int(np.dot(m[:2], vectors[yaw_a]))) == 1 and (a is None or (yaw_a == a and
                                                                                     np.array_equal(m, move)))
                  and photo[e + 3] and not photo[e + 1] and not photo[e + 2])
            if not ok:
                break
            a, move, e = yaw_a, m, e + 3
        if e - t >= 3 * MIN_GLANCE_MOVES:
            legs[t] = (e, 45.0 * b)
            t = e
        else:
            t += 1
    return legs


@dataclass
class _Stop:
    row: int
    xyz: np.ndarray
    yaw: int
    """Lattice yaw after this stop (for a facing leg: the yaw its re-expansion ends with)."""
    turn: int = 0
    """Yaw steps (360 / H degrees each) turned on the spot to reach this yaw: > 0 left, < 0 right, 0 a move."""
    photo: bool = False
    facing_deg: float | None = None
    """The leg arriving here is flown facing a wall at this local angle (degrees), not on the lattice."""
    trigger_m: float = 0.0
    """Distance trigger on the leg that leaves this stop (0: none)."""
    leg_photos: list = field(default_factory=list)
    """Photo points inside the leg that leaves this stop: (local xyz, local facing angle, route row)."""
    by_trigger: bool = False
    """This stop's photo is the last shot of the distance trigger on the leg arriving here (no capture)."""


def _stops(poses: np.ndarray, photo: np.ndarray, facing: dict[int, tuple] | None = None,
           headings: int = 4, glance: set[int] = frozenset()) -> list[_Stop]:
    """The poses where the motion changes and the facing legs (see the module docstring), with photo and
    trigger data. `facing` maps rows of the route without its repeated poses to (end row, angle); the rows in
    `glance` start glance legs (8 headings: the angle is the odd yaw's, flown on the lattice's line); yaws are
    indices of `headings`."""
    step_deg = yaw_step_deg(headings)
    keep = np.r_[True, np.any(poses[1:] != poses[:-1], axis=1)]  # drop blocked moves / STAY
    idx = np.flatnonzero(keep)
    p, ph = poses[idx], photo[idx]
    facing = facing or {}
    stops = [_Stop(int(idx[0]), p[0, :3] + 0.5, int(p[0, 3]))]
    at = [0]  # index into p of each stop
    d = np.diff(p, axis=0)
    if len(d):
        d[:, 3] = (d[:, 3] + 1) % headings - 1  # a turn as +1 (left) or -1 (right)

    def add(t: int, yaw: int, turn_dir: int, photo_here: bool, facing_deg=None) -> None:
        turn = turn_dir * (((yaw - stops[-1].yaw) * turn_dir) % headings) if turn_dir else 0
        stops.append(_Stop(int(idx[t]), p[t, :3] + 0.5, yaw, turn, photo_here, facing_deg))
        at.append(t)

    def lattice(u: int, v: int) -> None:
        for t in range(u + 1, v + 1):
            turn_end = d[t - 1, 3] != 0
            changes = t == v or np.any(d[t] != d[t - 1])
            if changes or (turn_end and ph[t]):
                add(t, int(p[t, 3]), int(d[t - 1, 3]) if turn_end else 0, bool(ph[t]))

    u = 0
    diagonal = set()
    for t0 in sorted(facing):
        e, phi = facing[t0]
        lattice(u, t0)  # ends with a stop at t0
        if phi is None:  # a staircase at one yaw
            add(e, int(p[e, 3]), 0, False)
            diagonal.add(len(stops) - 1)
        elif t0 in glance:  # moves along an axis facing the odd yaw beside it
            add(e, int(p[e, 3]), 0, False, phi)
        else:
            ex = facing_leg_poses(tuple(p[t0]), (int(p[e, 0]), int(p[e, 1])), facing_pair(phi))
            add(e, int(ex[-1][3]), 0, False, phi)
        a = stops[-2]
        n_ph = int(ph[t0 + 1:e + 1].sum())
        if n_ph:
            length = float(np.linalg.norm(p[e, :2] - p[t0, :2]))
            a.trigger_m = length / n_ph
            angle = step_deg * int(p[t0, 3]) if phi is None else phi
            a.leg_photos = [(tuple(a.xyz + (p[e, :3] + 0.5 - a.xyz) * (q + 1) / n_ph), angle, int(idx[t0]))
                            for q in range(n_ph)]
        if int(p[e, 3]) != stops[-1].yaw:
            diff = (int(p[e, 3]) - stops[-1].yaw) % headings
            add(e, int(p[e, 3]), 1 if diff == 1 else -1, False)
        u = e
    lattice(u, len(p) - 1)
    out = []
    for k in range(len(stops)):  # photos inside lattice legs: a distance trigger, or a stop each
        out.append(stops[k])
        if k + 1 == len(stops) or stops[k + 1].facing_deg is not None or k + 1 in diagonal:
            continue
        a, ka, kb = stops[k], at[k], at[k + 1]
        inner = [q for q in range(ka + 1, kb) if ph[q]]
        if not inner:
            continue
        # a lattice leg is a run of one move (axis or diagonal): offsets count its moves, each `unit` metres
        offsets = [int(np.abs(p[q, :3] - p[ka, :3]).max()) for q in inner]
        step, length = math.gcd(*offsets), int(np.abs(p[kb, :3] - p[ka, :3]).max())
        unit = float(np.linalg.norm(p[ka + 1, :3] - p[ka, :3]))
        end = stops[k + 1]
        # the trigger shoots every `step` metres from the leg's start (not at it) until it is switched off at
        # the leg's end: every photo point when they are evenly spaced from `step` on, and past the last one
        # a shot per `step` up to the end (the end's photo when it falls there, else images in excess)
        even = offsets == [step * (q + 1) for q in range(len(offsets))]
        at_end = (length - offsets[-1]) % step == 0 and end.photo and not end.turn
        if even:
            a.trigger_m = float(step) if unit == 1.0 else step * unit
            a.leg_photos = [(tuple(p[q, :3] + 0.5), step_deg * int(p[q, 3]), int(idx[q])) for q in inner]
            end.by_trigger = at_end
        else:  # irregular spacing: a waypoint and one capture per photo point
            out += [_Stop(int(idx[q]), p[q, :3] + 0.5, int(p[q, 3]), 0, True) for q in inner]
    return out


def _groups(stops: list[_Stop]) -> list[list[_Stop]]:
    """Consecutive stops at one position: a waypoint and what happens on the spot."""
    groups: list[list[_Stop]] = []
    for s in stops:
        if groups and np.all(groups[-1][-1].xyz == s.xyz):
            groups[-1].append(s)
        else:
            groups.append([s])
    return groups


def check_flyable(poses: np.ndarray) -> np.ndarray:
    """`poses` as an int array `(T, 4)`, or `MissionError` when it does not fly anywhere (fewer than two
    distinct positions: a mission of it would be a take-off and a landing, its length 0)."""
    poses = np.asarray(poses, dtype=np.int64)
    if poses.ndim != 2 or poses.shape[1] != 4 or len(poses) == 0:
        raise MissionError(f"a route is (T, 4) lattice poses, got an array of shape {poses.shape}")
    if len(np.unique(poses[:, :3], axis=0)) < 2:
        raise MissionError(f"the route does not move ({len(poses)} pose(s), all at {tuple(poses[0, :3].tolist())}): "
                           "no mission to write")
    return poses


def transit_height(city: City, limits: SafetyLimits, ground_z: float) -> float:
    """Local height of the transit legs: above the tallest roof by the safety radius and a margin, on a
    voxel centre, inside the field and under the maximum altitude; `MissionError` when there is none.
    A clipped building (cut at the ceiling) has no roof to clear: the transits go around it (`_Detours`)."""
    top = max((float(b.bounds().max[2]) for b in city.buildings if b.footprint is None or not b.footprint.clipped),
              default=0.0)
    k = math.ceil(top + limits.safety_radius_m + TRANSIT_MARGIN_M - 0.5)
    z = k + 0.5
    if z > city.size[2] or z - ground_z > limits.max_altitude_m:
        raise MissionError(f"no transit altitude: the tallest roof ({top:g} m) plus the safety radius and "
                           f"{TRANSIT_MARGIN_M:g} m is above the field's ceiling ({city.size[2]} m) or the maximum "
                           f"altitude ({limits.max_altitude_m:g} m above take-off)")
    return z


class _Detours:
    """Transit legs around the clipped buildings: they stand to the field's ceiling, so a transit at
    `transit_height` may not cross them. `path(a, b)` is the list of voxel-centre waypoints (x, y) between two
    points at the transit altitude: none when the straight leg keeps the safety radius from every clipped
    footprint, else the shortest way through the corners of those footprints grown by the radius and
    `DETOUR_MARGIN_M` (a visibility graph, snapped to voxel centres inside the field); none either when no such
    way exists (the safety check then names the building)."""

    def __init__(self, city: City, radius_m: float):
        polys = [shapely.Polygon(b.footprint.outer) for b in city.buildings
                 if b.footprint is not None and b.footprint.clipped]
        self.radius = float(radius_m)
        self.obstacle = shapely.union_all(polys) if polys else None
        self.cache: dict[tuple, list] = {}
        if self.obstacle is None:
            return
        grown = shapely.buffer(self.obstacle, self.radius + DETOUR_MARGIN_M, join_style="mitre", mitre_limit=2.0)
        rings = [r for g in shapely.get_parts(grown) for r in (g.exterior, *g.interiors)]
        corners = np.concatenate([np.asarray(r.coords)[:-1] for r in rings])
        nodes = np.unique(np.floor(corners) + 0.5, axis=0)
        sx, sy = city.size[0], city.size[1]
        inside = (nodes[:, 0] > 0) & (nodes[:, 0] < sx) & (nodes[:, 1] > 0) & (nodes[:, 1] < sy)
        nodes = nodes[inside]
        self.nodes = nodes[self._clear(shapely.points(nodes))]
        n = len(self.nodes)
        ii, jj = np.triu_indices(n, 1)
        ok = self._clear(shapely.linestrings(np.stack([self.nodes[ii], self.nodes[jj]], axis=1))) if n > 1 else []
        self.edges = (ii[ok], jj[ok], np.linalg.norm(self.nodes[ii[ok]] - self.nodes[jj[ok]], axis=1)) if n > 1 \
            else (np.zeros(0, int), np.zeros(0, int), np.zeros(0))

    def _clear(self, geoms) -> np.ndarray:
        return shapely.distance(geoms, self.obstacle) >= self.radius + DETOUR_EPS_M

    def path(self, a, b) -> list[tuple[float, float]]:
        a, b = (float(a[0]), float(a[1])), (float(b[0]), float(b[1]))
        if self.obstacle is None or a == b or self._clear(shapely.LineString([a, b])):
            return []
        if (a, b) not in self.cache:
            self.cache[(a, b)] = self._search(np.array(a), np.array(b))
        return self.cache[(a, b)]

    def _search(self, a: np.ndarray, b: np.ndarray) -> list[tuple[float, float]]:
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import dijkstra

        n = len(self.nodes)
        if n == 0:
            return []
        pts = np.vstack([a, b, self.nodes])
        ends = np.repeat([0, 1], n)
        others = np.tile(np.arange(2, n + 2), 2)
        ok = self._clear(shapely.linestrings(np.stack([pts[ends], pts[others]], axis=1)))
        i = np.concatenate([ends[ok], self.edges[0] + 2])
        j = np.concatenate([others[ok], self.edges[1] + 2])
        w = np.concatenate([np.linalg.norm(pts[ends[ok]] - pts[others[ok]], axis=1), self.edges[2]])
        graph = coo_matrix((w, (i, j)), shape=(n + 2, n + 2)).tocsr()
        dist, pred = dijkstra(graph, directed=False, indices=0, return_predecessors=True)
        if not math.isfinite(dist[1]):
            return []
        way, k = [], int(pred[1])
        while k != 0:
            way.append((float(pts[k, 0]), float(pts[k, 1])))
            k = int(pred[k])
        return way[::-1]


def build_mission(city: City, poses: np.ndarray, frame: LocalFrame, limits: SafetyLimits | None = None,
                  cfg: EnvConfig | None = None, max_waypoints: int = 200, acceptance_m: float = 0.5,
                  facing_legs: bool = True, table=None, gimbal_pitch_deg: float | None = None) -> Mission:
    """The mission of lattice `poses` (the module docstring), split into files of at most `max_waypoints`
    positional items; `facing_legs=False` keeps every leg on the lattice; `table`: `view_table(city, cfg)`
    where the caller has it; `gimbal_pitch_deg`: the camera pitch the files set (`gimbal_pitch(cfg, ...)`)."""
    limits = limits or SafetyLimits()
    gimbal = gimbal_pitch(cfg, gimbal_pitch_deg)
    if max_waypoints < 8:
        raise MissionError(f"max waypoints per file must be at least 8 (take-off, transits and one leg), "
                           f"got {max_waypoints}")
    poses = check_flyable(poses)
    headings = headings_of(cfg)
    step_deg = yaw_step_deg(headings)
    table = view_table(city, cfg) if table is None else table
    obstacles = Obstacles(city)
    photo = photo_rows(city, poses, table=table)
    camera = isinstance(table, CameraViews)  # a camera leg off the lattice is not checked cell by cell: lattice legs
    keep = np.r_[True, np.any(poses[1:] != poses[:-1], axis=1)]
    facing = _facing_legs(city, poses[keep], table, obstacles,
                          limits.safety_radius_m) if facing_legs and not camera and headings == 4 else {}
    if facing_legs and not camera and headings == 8:
        facing = _glance_legs(poses[keep], photo[keep])
    stops = _stops(poses, photo, facing, headings, set(facing) if headings == 8 else set())
    groups = _groups(stops)
    home = tuple(float(c) for c in poses[0, :3] + 0.5)
    ground_z = float(poses[0, 2])  # the take-off voxel's floor: altitude 0
    transit_z = transit_height(city, limits, ground_z)
    detours = _Detours(city, limits.safety_radius_m)
    heading = lambda yaw: float(frame.compass_heading_deg(step_deg * yaw))  # noqa: E731
    compass = lambda phi: float(frame.compass_heading_deg(phi))  # noqa: E731
    hold = limits.photo_stop_s

    def settle(items: list[Item], turn_deg: float | None = None) -> None:
        """After a turn on the spot (and its photos): a NAV_DELAY (relative: params 2-4 = -1) of, in whole
        seconds, at least the turn at the yaw rate plus a photo stop per photo, so they happen where the
        drone is, before it flies on."""
        run = []
        for it in reversed(items):
            if it.command in (*POSITIONAL, NAV_DELAY):  # since the last navigation command
                break
            run.append(it)
        if not any(it.command == CONDITION_YAW for it in run):
            return
        turn = sum(it.turn_deg for it in run if it.command == CONDITION_YAW) if turn_deg is None else turn_deg
        seconds = turn / limits.yaw_rate_deg_s + hold * sum(it.command == IMAGE_START_CAPTURE for it in run)
        items.append(Item(NAV_DELAY, None, (max(1, math.ceil(seconds - 1e-9)), -1, -1, -1), "hold for the turn",
                          settle=True))  # at least 1: ArduPilot reads seconds <= 0 as a UTC time

    def on_spot(g: list[_Stop], skip_first_move: bool) -> tuple[list[Item], list]:
        """Items after arriving at group `g`: its turns on the spot and photos (and their photo points)."""
        items, photos = [], []
        for n, s in enumerate(g):
            label = f"route step {s.row}"
            if s.turn:
                direction = TURN_LEFT if s.turn > 0 else TURN_RIGHT
                items.append(Item(CONDITION_YAW, None, (heading(s.yaw), limits.yaw_rate_deg_s, direction, 0), label,
                                  step_deg * abs(s.turn)))
            if s.photo and not (n == 0 and skip_first_move):
                if not s.by_trigger:
                    items.append(Item(IMAGE_START_CAPTURE, None, (0, 0, 1, 0), label))
                photos.append((tuple(s.xyz), heading(s.yaw), s.row))
        return items, photos

    files: list[MissionFile] = []
    gi = 0  # next group to fly to
    first_file = True
    while gi < len(groups) or first_file:
        items: list[Item] = [Item(DO_CHANGE_SPEED, None, (1, limits.speed_m_s, -1, 0), "speed"),
                             Item(DO_GIMBAL_MANAGER_PITCHYAW, None, (gimbal, 0, 0, 0), "gimbal")]
        photos: list = []
        images = 0
        if first_file:
            g0 = groups[0]
            nxt = groups[1][0].xyz if len(groups) > 1 else None
            climb = nxt is not None and np.all(nxt[:2] == g0[0].xyz[:2]) and nxt[2] > g0[0].xyz[2]
            top = groups[1] if climb else g0
            alt = top[0].xyz[2] - home[2] if climb else max(limits.min_altitude_m, 1.0)
            items.insert(0, Item(NAV_TAKEOFF, (home[0], home[1], home[2] + alt), (0, 0, 0, heading(g0[0].yaw)),
                                 "take-off"))
            extra, ph = on_spot(g0, True)
            items += extra
            photos += ph
            if climb:
                extra, ph = on_spot(groups[1], False)
                items += extra
                photos += ph
            settle(items)
            gi = 2 if climb else 1
            last = (top[-1].xyz, top[-1].yaw, top[-1].trigger_m)
            leg_photos = top[-1].leg_photos
            first_file = False
        else:
            xyz, yaw, trig = last
            items.insert(0, Item(NAV_TAKEOFF, (home[0], home[1], transit_z), (0, 0, 0, heading(yaw)), "take-off"))
            items += [Item(NAV_WAYPOINT, (x, y, transit_z), (0, acceptance_m, 0, heading(yaw)), "transit")
                      for x, y in detours.path(home, xyz)]
            items += [Item(NAV_WAYPOINT, (xyz[0], xyz[1], transit_z), (0, acceptance_m, 0, heading(yaw)), "transit"),
                      Item(NAV_WAYPOINT, tuple(xyz), (hold, acceptance_m, 0, heading(yaw)), "transit"),
                      Item(CONDITION_YAW, None, (heading(yaw), limits.yaw_rate_deg_s, 0, 0), "transit", 0.0)]
            settle(items, 180.0)  # from wherever the transit left the nose
        budget = max_waypoints - 2  # the climb and the return above the take-off point (and its detour)
        added = 0
        while gi < len(groups) and (sum(it.command in POSITIONAL for it in items) + len(detours.path(
                groups[gi][-1].xyz, home)) < budget or added == 0):  # a group adds one waypoint
            g = groups[gi]
            added += 1
            xyz, yaw, trig = last
            label = f"route step {g[0].row}"
            face = g[0].facing_deg
            turn_to_face = abs((face - step_deg * yaw + 180.0) % 360.0 - 180.0) if face is not None else 0.0
            if turn_to_face > 1e-9:  # turn to the wall, fly along it (a glance leg already faces its yaw)
                items.append(Item(CONDITION_YAW, None, (compass(face), limits.yaw_rate_deg_s, 0, 0), label,
                                  turn_to_face))
                settle(items)
            if trig:
                items.append(Item(DO_SET_CAM_TRIGG_DIST, None, (trig, 0, 0, 0), label))  # param 3 = 0: no shot now
                photos += [(xyz_p, compass(phi), row) for xyz_p, phi, row in leg_photos]
                images += math.floor(float(np.linalg.norm(np.asarray(g[0].xyz) - np.asarray(xyz))) / trig + 1e-6)
            has_action = any(s.turn or s.photo for s in g)
            items.append(Item(NAV_WAYPOINT, tuple(g[0].xyz), (hold if has_action else 0, acceptance_m, 0,
                                                              compass(face) if face is not None else heading(g[0].yaw)),
                              label))
            if trig:
                items.append(Item(DO_SET_CAM_TRIGG_DIST, None, (0, 0, 0, 0), label))
            extra, ph = on_spot(g, False)
            items += extra
            photos += ph
            settle(items)
            last = (g[-1].xyz, g[-1].yaw, g[-1].trigger_m)
            leg_photos = g[-1].leg_photos
            gi += 1
        xyz, yaw, _ = last
        items += [Item(NAV_WAYPOINT, (xyz[0], xyz[1], transit_z), (0, acceptance_m, 0, heading(yaw)), "return"),
                  *(Item(NAV_WAYPOINT, (x, y, transit_z), (0, acceptance_m, 0, heading(yaw)), "return")
                    for x, y in detours.path(xyz, home)),
                  Item(NAV_WAYPOINT, (home[0], home[1], transit_z), (0, acceptance_m, 0, heading(yaw)), "return"),
                  Item(NAV_RETURN_TO_LAUNCH, None, (0, 0, 0, 0), "return")]
        items = _merge_repeats(items)
        images += sum(it.command == IMAGE_START_CAPTURE for it in items)
        seq = iter(range(1, len(items) + 1))  # param 4 of a single capture: its sequence number from 1 in each file
        items = [replace(it, params=(*it.params[:3], float(next(seq)))) if it.command == IMAGE_START_CAPTURE else it
                 for it in items]
        files.append(MissionFile(items, photos, images))
    length = path_length_m(poses)
    n_photos = int(photo.sum())
    return Mission(frame, home, ground_z, files, limits, city.size, len(poses), length, transit_z, n_photos, gimbal)


def _merge_repeats(items: list[Item]) -> list[Item]:
    """`items` without a NAV_WAYPOINT at the position of the positional item before it: where a file's part
    starts or ends in the take-off column or at the transit altitude, the transit, the arrival and the return
    legs have no length (a file could fly to its take-off point at the transit altitude four times over). A
    repeat right after a waypoint merges into it (the longer hold, the later heading); one after commands drops
    (they run where the drone already is)."""
    out: list[Item] = []
    last = None  # index in `out` of the last positional item
    for it in items:
        if it.command == NAV_WAYPOINT and last is not None and np.allclose(out[last].xyz, it.xyz, rtol=0, atol=1e-9):
            prev = out[last]
            if last == len(out) - 1 and prev.command == NAV_WAYPOINT:
                out[last] = replace(prev, params=(max(prev.params[0], it.params[0]), prev.params[1], prev.params[2],
                                                  it.params[3]))
            continue
        out.append(it)
        if it.command in POSITIONAL:
            last = len(out) - 1
    return out


def gimbal_pitch(cfg: EnvConfig | None, given: float | None = None) -> float:
    """The camera pitch a mission sets (degrees, positive up): `given`, else the camera's of a camera rule, else
    level. `MissionError` when `given` contradicts the camera the photo points are computed for, or is not a
    pitch a gimbal takes (-90 to 90 degrees)."""
    own = float(cfg.camera.pitch_deg) if cfg is not None and cfg.inspection == "camera" else None
    if given is None:
        return own if own is not None else 0.0
    if not (math.isfinite(float(given)) and -90.0 <= float(given) <= 90.0):
        raise MissionError(f"gimbal pitch {given!r}: must be a number of degrees from -90 (down) to 90 (up)")
    if own is not None and abs(float(given) - own) > 1e-9:
        raise MissionError(f"gimbal pitch {float(given):g} deg contradicts the camera's pitch {own:g} deg that the photo "
                           "points were computed for: leave the gimbal pitch out (the camera's is used), or give "
                           "the camera's pitch (--camera.pitch-deg) instead")
    return float(given)


# ------------------------------------------------------------------------------------------ checking


def mission_path(mission: Mission, f: MissionFile) -> tuple[np.ndarray, list[str], np.ndarray]:
    """The flown polyline of one file (take-off column, items, landing), a label per segment, and which
    segments are the take-off climb or the landing (exempt from the minimum altitude)."""
    home = np.array(mission.home)
    pts, labels, exempt = [home], [], []
    for n, it in enumerate(f.items):
        if it.command in POSITIONAL:
            pts.append(np.array(it.xyz))
            labels.append(f"item {n + 1} ({it.label})")
            exempt.append(it.command == NAV_TAKEOFF)
        elif it.command == NAV_RETURN_TO_LAUNCH:
            above = np.array([home[0], home[1], pts[-1][2]])
            if np.any(above != pts[-1]):
                pts.append(above)
                labels.append(f"item {n + 1} (return to launch)")
                exempt.append(False)
            pts.append(home)
            labels.append(f"item {n + 1} (landing)")
            exempt.append(True)
    return np.array(pts), labels, np.array(exempt, dtype=bool)


def check_mission(city: City, mission: Mission, obstacles: Obstacles | None = None) -> list[SafetyReport]:
    """The safety check of every file as flown (transits and returns included)."""
    obstacles = obstacles or Obstacles(city)
    reports = []
    for k, f in enumerate(mission.files):
        pts, labels, exempt = mission_path(mission, f)
        labels = [f"file {k + 1}, {lb}" for lb in labels]
        stops = sum(it.command == IMAGE_START_CAPTURE for it in f.items)
        turns = sum(it.turn_deg for it in f.items)
        reports.append(check_path(city, pts, labels, mission.limits, mission.ground_z, exempt, stops, turns,
                                  obstacles))
    return reports


# ------------------------------------------------------------------------------------------ writers


def mission_out_path(out: str | Path, fmt: str) -> Path:
    """Where a mission in `fmt` goes for the `out` asked: inside an existing folder `mission.<suffix>`, and a
    name without a suffix gets the format's (`SUFFIX`), so QGroundControl, Mission Planner, Google Earth and
    Litchi see their files (a folder given used to get suffix-less `FOLDER_01`, ... beside it)."""
    out = Path(out)
    if out.is_dir():
        return out / f"mission{SUFFIX[fmt]}"
    return out if out.suffix else out.with_name(out.name + SUFFIX[fmt])


def file_names(out: Path, n: int) -> list[Path]:
    """`out` itself for one file, else `stem_01.ext`, `stem_02.ext`, ... beside it."""
    if n == 1:
        return [out]
    return [out.with_name(f"{out.stem}_{k + 1:02d}{out.suffix}") for k in range(n)]


def write_mission(mission: Mission, fmt: str, out: str | Path, firmware: str = "ardupilot",
                  gimbal_pitch_deg: float | None = None) -> list[Path]:
    """Write every file of `mission` in `fmt` (one of `FORMATS`); returns the paths written. The Litchi gimbal
    pitch is the mission's (`gimbal_pitch_deg` overrides it, for Litchi only: the other formats carry the
    mission's DO_GIMBAL_MANAGER_PITCHYAW)."""
    if fmt not in FORMATS:
        raise MissionError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if firmware not in FIRMWARE:
        raise MissionError(f"firmware must be one of {', '.join(FIRMWARE)}, got {firmware!r}")
    out = mission_out_path(out, fmt)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OSError(f"{out}: cannot create its folder {out.parent} ({e.strerror or e})") from None
    paths = file_names(out, len(mission.files))
    for path, f in zip(paths, mission.files):
        if fmt == "plan":
            text = json.dumps(_plan(mission, f, firmware), indent=1)
        elif fmt == "wpl":
            text = _wpl(mission, f)
        elif fmt == "kml":
            text = _kml(mission, f, path.stem)
        else:
            text = _litchi(mission, f, mission.gimbal_pitch_deg if gimbal_pitch_deg is None else gimbal_pitch_deg)
        path.write_text(text)
    return paths


def _geo(mission: Mission, it: Item) -> tuple[float, float, float]:
    lon, lat = mission.lonlat(it.xyz)
    return lat, lon, round(mission.altitude(it.xyz[2]), 3)


def _fence(mission: Mission) -> list[tuple[float, float]]:
    """The field's corners as (lon, lat), counter-clockwise from (0, 0)."""
    sx, sy, _ = mission.field_size
    return [mission.lonlat((x, y)) for x, y in ((0, 0), (sx, 0), (sx, sy), (0, sy))]


def _plan(mission: Mission, f: MissionFile, firmware: str) -> dict:
    items = []
    for n, it in enumerate(f.items):
        if it.command in POSITIONAL:
            lat, lon, alt = _geo(mission, it)
            item = {"AMSLAltAboveTerrain": None, "Altitude": alt, "AltitudeMode": 1, "autoContinue": True,
                    "command": it.command, "doJumpId": n + 1, "frame": FRAME_GLOBAL_RELATIVE_ALT,
                    "params": [*map(float, it.params), lat, lon, alt], "type": "SimpleItem"}
        else:
            item = {"autoContinue": True, "command": it.command, "doJumpId": n + 1, "frame": FRAME_MISSION,
                    "params": [*map(float, it.params), 0, 0, 0], "type": "SimpleItem"}
        items.append(item)
    lon0, lat0 = mission.lonlat(mission.home)
    return {
        "fileType": "Plan",
        "version": 1,
        "groundStation": "taichi-city",
        "mission": {
            "version": 2,
            "firmwareType": FIRMWARE[firmware],
            "vehicleType": VEHICLE_QUADROTOR,
            "cruiseSpeed": mission.limits.speed_m_s,
            "hoverSpeed": mission.limits.speed_m_s,
            "globalPlanAltitudeMode": 1,
            "plannedHomePosition": [lat0, lon0, 0],
            "items": items,
        },
        "geoFence": {"version": 2, "circles": [],
                     "polygons": [{"inclusion": True, "version": 1,
                                   "polygon": [[lat, lon] for lon, lat in _fence(mission)]}]},
        "rallyPoints": {"version": 2, "points": []},
    }


def _wpl(mission: Mission, f: MissionFile) -> str:
    lon0, lat0 = mission.lonlat(mission.home)
    lines = ["QGC WPL 110", "\t".join(map(str, [0, 1, FRAME_GLOBAL, NAV_WAYPOINT, 0, 0, 0, 0,
                                                 f"{lat0:.9f}", f"{lon0:.9f}", 0, 1]))]
    for n, it in enumerate(f.items):
        if it.command in POSITIONAL:
            lat, lon, alt = _geo(mission, it)
            frame, where = FRAME_GLOBAL_RELATIVE_ALT, [f"{lat:.9f}", f"{lon:.9f}", f"{alt:.3f}"]
        else:
            frame, where = FRAME_MISSION, [0, 0, 0]
        lines.append("\t".join(map(str, [n + 1, 0, frame, it.command, *(f"{p:g}" for p in it.params), *where, 1])))
    return "\n".join(lines) + "\n"


def _kml(mission: Mission, f: MissionFile, name: str) -> str:
    ns = "http://www.opengis.net/kml/2.2"
    ET.register_namespace("", ns)
    q = lambda tag: f"{{{ns}}}{tag}"  # noqa: E731
    root = ET.Element(q("kml"))
    doc = ET.SubElement(root, q("Document"))
    ET.SubElement(doc, q("name")).text = name

    def coords(xyz) -> str:
        lon, lat = mission.lonlat(xyz)
        return f"{lon:.9f},{lat:.9f},{mission.altitude(xyz[2]):.3f}"

    def placemark(parent, title: str, xyz, data: dict) -> None:
        pm = ET.SubElement(parent, q("Placemark"))
        ET.SubElement(pm, q("name")).text = title
        ext = ET.SubElement(pm, q("ExtendedData"))
        for k, v in data.items():
            d = ET.SubElement(ext, q("Data"), name=k)
            ET.SubElement(d, q("value")).text = str(v)
        pt = ET.SubElement(pm, q("Point"))
        ET.SubElement(pt, q("altitudeMode")).text = "relativeToGround"
        ET.SubElement(pt, q("coordinates")).text = coords(xyz)

    pts, _, _ = mission_path(mission, f)
    pm = ET.SubElement(doc, q("Placemark"))
    ET.SubElement(pm, q("name")).text = f"{name}: flight path"
    line = ET.SubElement(pm, q("LineString"))
    ET.SubElement(line, q("altitudeMode")).text = "relativeToGround"
    ET.SubElement(line, q("coordinates")).text = " ".join(coords(p) for p in pts)
    folder = ET.SubElement(doc, q("Folder"))
    ET.SubElement(folder, q("name")).text = "photo points"
    for k, (xyz, hdg, row) in enumerate(f.photos):
        placemark(folder, f"photo {k + 1}", xyz, {"heading_deg": f"{hdg:.2f}", "route_step": row})
    folder = ET.SubElement(doc, q("Folder"))
    ET.SubElement(folder, q("name")).text = "mission items"
    here = mission.home
    for n, it in enumerate(f.items):
        if it.command in POSITIONAL:
            here = it.xyz
        if it.command in (*POSITIONAL, CONDITION_YAW, NAV_RETURN_TO_LAUNCH):
            data = {"command": it.command, "heading_deg": f"{it.params[3 if it.command in POSITIONAL else 0]:.2f}",
                    "direction": int(it.params[2]) if it.command == CONDITION_YAW else 0, "label": it.label}
            placemark(folder, f"item {n + 1}", here if it.command != NAV_RETURN_TO_LAUNCH else mission.home, data)
    ET.indent(root)
    return ET.tostring(root, encoding="unicode", xml_declaration=True) + "\n"


LITCHI_COLUMNS = (["latitude", "longitude", "altitude(m)", "heading(deg)", "curvesize(m)", "rotationdir", "gimbalmode",
                   "gimbalpitchangle"] + [f"action{k}{n}" for n in range(1, LITCHI_MAX_ACTIONS + 1)
                                          for k in ("type", "param")]
                  + ["altitudemode", "speed(m/s)", "poi_latitude", "poi_longitude", "poi_altitude(m)",
                     "poi_altitudemode", "photo_timeinterval", "photo_distinterval"])


def _litchi(mission: Mission, f: MissionFile, gimbal_pitch_deg: float) -> str:
    """Litchi waypoint CSV: a row per waypoint, its on-the-spot turns (a rotate action per 90 degrees, or per
    45 for a turn of an odd number of 45 degree steps, so the direction is kept) and photos as actions,
    distance triggers as the row's photo_distinterval.
    Altitudes above take-off (altitudemode 0); Litchi flies home itself after the last row."""
    rows: list[dict] = []
    for it in f.items:
        if it.settle:  # Litchi runs a waypoint's actions before it flies on
            continue
        if it.command in POSITIONAL:
            lat, lon, alt = _geo(mission, it)
            rows.append({"lat": lat, "lon": lon, "alt": alt, "heading": it.params[3], "actions": [], "dist": -1})
        elif it.command == CONDITION_YAW:
            target, sense = it.params[0], it.params[2]
            unit = next((u for u in (90.0, 45.0) if it.turn_deg % u == 0), None)
            steps = int(round(it.turn_deg / unit)) if sense and unit and it.turn_deg else 1
            for k in range(steps - 1, -1, -1):  # each 90 (45) degree step (Litchi turns the short way), in order
                rows[-1]["actions"].append((LITCHI_ROTATE_AIRCRAFT, round((target - (unit or 0) * k * sense) % 360, 2)))
        elif it.command == IMAGE_START_CAPTURE:
            rows[-1]["actions"].append((LITCHI_TAKE_PHOTO, 0))
        elif it.command == DO_SET_CAM_TRIGG_DIST and it.params[0] > 0:
            rows[-1]["dist"] = it.params[0]
    out = []
    for r in rows:  # more actions than a row holds: repeat the waypoint
        acts = r["actions"]
        for k in range(0, max(len(acts), 1), LITCHI_MAX_ACTIONS):
            out.append({**r, "actions": acts[k:k + LITCHI_MAX_ACTIONS], "dist": r["dist"] if k == 0 else -1})
    if len(out) > LITCHI_MAX_WAYPOINTS:
        raise MissionError(f"a Litchi mission holds at most {LITCHI_MAX_WAYPOINTS} waypoints, this file needs "
                           f"{len(out)}: lower --max-waypoints")
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(LITCHI_COLUMNS)
    for r in out:
        acts = r["actions"] + [(-1, 0)] * (LITCHI_MAX_ACTIONS - len(r["actions"]))
        heading = r["heading"] % 360
        w.writerow([f"{r['lat']:.9f}", f"{r['lon']:.9f}", f"{r['alt']:.3f}", f"{heading:.2f}", 0, 0, 2,
                    f"{gimbal_pitch_deg:g}", *[v for a in acts for v in a], 0, f"{mission.limits.speed_m_s:g}",
                    0, 0, 0, 0, -1, f"{r['dist']:g}"])
    return buf.getvalue()


# ------------------------------------------------------------------------------------------ re-expansion


def local_angle(frame: LocalFrame, heading_deg: float) -> float:
    """Local angle (degrees, 0 = +x, counter-clockwise) of a compass heading."""
    return (90.0 - float(heading_deg) - frame.rotation_deg) % 360.0


def on_lattice(frame: LocalFrame, heading_deg: float, tol_deg: float = FACING_MARGIN_DEG / 2,
               headings: int = 4) -> bool:
    """Whether a compass heading is one of the `headings` lattice yaws (else it faces a wall off the lattice)."""
    step = yaw_step_deg(headings)
    a = local_angle(frame, heading_deg) % step
    return min(a, step - a) < tol_deg


def heading_to_yaw(frame: LocalFrame, heading_deg: float, headings: int = 4) -> int:
    """Lattice yaw index of `headings` (0 = +x, counter-clockwise) nearest to a compass heading."""
    return int(round(local_angle(frame, heading_deg) / yaw_step_deg(headings))) % headings


def expand_items(items, frame: LocalFrame, start_pose: tuple[int, int, int, int], headings: int = 4) -> np.ndarray:
    """Lattice poses `(T, 4)` (yaw indices of `headings`) of mission items `(command, local xyz or None,
    params 1-4)` flown from `start_pose` (the take-off), e.g. read back from any of the four files:
    - a positional item at the drone's altitude flies the straight line (`line_cells`; with 8 headings a
      45 degree line as diagonal moves, and a line along an axis at an odd yaw a glance leg, `_glance_poses`);
      one whose heading is off the lattice is a facing leg
      (`facing_leg_poses`); others move one axis at a time (z, x, y when climbing; x, y, z otherwise; with
      8 headings diagonally first, and at a yaw of the other kind turned one step right and, after the
      horizontal part, back, as the env moves only along the heading's vectors);
    - CONDITION_YAW on the lattice turns in steps of 360 / `headings` degrees in its direction (param 3; 0:
      the short way); off the lattice (facing a wall before a facing leg) it changes no lattice pose;
    - return to launch flies home at its altitude and lands.
    Several files in a row re-expand into one route."""
    i, j, k, yaw = (int(v) for v in start_pose)
    home = (i, j, k)
    out = [(i, j, k, yaw)]

    def go(target) -> None:
        nonlocal i, j, k
        goal = tuple(target)
        if headings == 8:
            go8(goal)
            return
        for axis in ((2, 0, 1) if goal[2] > k else (0, 1, 2)):
            while (i, j, k)[axis] != goal[axis]:
                step = 1 if goal[axis] > (i, j, k)[axis] else -1
                i, j, k = (i + step * (axis == 0), j + step * (axis == 1), k + step * (axis == 2))
                out.append((i, j, k, yaw))

    def go8(goal) -> None:
        nonlocal i, j, k, yaw
        keep = yaw

        def turn_to(parity: int) -> None:  # one step right to an odd (diagonal) or even (axis) yaw
            nonlocal yaw
            if yaw % 2 != parity:
                yaw = (yaw - 1) % 8
                out.append((i, j, k, yaw))

        while k < goal[2]:  # climbing: up first
            k += 1
            out.append((i, j, k, yaw))
        while i != goal[0] and j != goal[1]:  # diagonal moves: at odd yaws the forward / left vectors
            turn_to(1)
            i, j = i + (1 if goal[0] > i else -1), j + (1 if goal[1] > j else -1)
            out.append((i, j, k, yaw))
        if (i, j) != goal[:2]:  # axis moves: at even yaws
            turn_to(0)
        for axis in (0, 1):
            while (i, j)[axis] != goal[axis]:
                step = 1 if goal[axis] > (i, j)[axis] else -1
                i, j = i + step * (axis == 0), j + step * (axis == 1)
                out.append((i, j, k, yaw))
        while yaw != keep:  # back to the yaw the leg was flown with
            yaw = (yaw + 1) % 8
            out.append((i, j, k, yaw))
        while k > goal[2]:
            k -= 1
            out.append((i, j, k, yaw))

    for command, xyz, params in items:
        if command in POSITIONAL:
            target = tuple(int(round(c - 0.5)) for c in xyz)
            if headings == 8 and target[2] == k and abs(target[0] - i) == abs(target[1] - j) != 0 and yaw % 2:
                sx, sy = (1 if target[0] > i else -1), (1 if target[1] > j else -1)  # a diagonal leg of the route
                out += [(i + n * sx, j + n * sy, k, yaw) for n in range(1, abs(target[0] - i) + 1)]
                i, j = target[:2]
            elif (headings == 8 and command == NAV_WAYPOINT and target[2] == k and yaw % 2
                  and (target[0] == i) != (target[1] == j)):  # a glance leg: along an axis facing the odd yaw
                out += _glance_poses((i, j, k, yaw), target[:2])
                i, j = target[:2]
            elif headings == 8:
                go(target)
            elif command == NAV_WAYPOINT and not on_lattice(frame, params[3]) and target[2] == k:
                poses = facing_leg_poses((i, j, k, yaw), target[:2], facing_pair(local_angle(frame, params[3])))
                out += poses
                i, j, k, yaw = poses[-1]
            elif target[2] == k and target[0] != i and target[1] != j:  # a straight diagonal leg
                out += [(x, y, k, yaw) for x, y in line_cells((i, j), target[:2])]
                i, j = target[:2]
            else:
                go(target)
        elif command == CONDITION_YAW and on_lattice(frame, params[0], headings=headings):
            target = heading_to_yaw(frame, params[0], headings)
            short = 1 if 0 < (target - yaw) % headings <= headings // 2 else -1
            step = {TURN_LEFT: 1, TURN_RIGHT: -1}.get(int(params[2]), short)
            while yaw != target:
                yaw = (yaw + step) % headings
                out.append((i, j, k, yaw))
        elif command == NAV_RETURN_TO_LAUNCH:
            go((home[0], home[1], k))
            go(home)
    return np.array(out, dtype=np.int64)


def _glance_poses(start: tuple[int, int, int, int], target: tuple[int, int]) -> list:
    """8 headings: the lattice poses of a glance leg from `start` (at an odd yaw b) along an axis to `target`:
    per move a turn to the even yaw next to b that lies along the leg, the move, a turn back to b."""
    i, j, k, b = (int(v) for v in start)
    m = np.sign([target[0] - i, target[1] - j]).astype(np.int64)
    vectors = heading_vectors(8)
    a = next(c for c in ((b + 1) % 8, (b - 1) % 8) if abs(int(np.dot(vectors[c], m))) == 1)
    out = []
    while (i, j) != tuple(target):
        out.append((i, j, k, a))
        i, j = i + int(m[0]), j + int(m[1])
        out += [(i, j, k, a), (i, j, k, b)]
    return out


# ------------------------------------------------------------------------------------------ one call


def city_frame(city: City, origin_lonlat: tuple[float, float] | None = None,
               rotation_deg: float | None = None) -> LocalFrame:
    """The city's geo-reference: `origin_lonlat` if given, else the city file's; `rotation_deg` (the field's x
    axis, degrees counter-clockwise from east) if given, else the city file's (an import aligned with its
    walls), else 0. With the file's own origin its rotation (0 if it has none) is the only one that places the
    city where it is: another `rotation_deg` is refused. `MissionError` when it has no origin or such a
    rotation, `geo.GeoError` for an origin outside WGS84."""
    # the city's own geo-reference is its origin with its rotation (0 when the file has none)
    own = city.extra.get("rotation_deg")
    if own is None and origin_lonlat is None and city.extra.get("origin_lonlat") is not None:
        own = 0.0
    if rotation_deg is None:
        rotation_deg = float(own if own is not None else 0.0)
    elif not (math.isfinite(float(rotation_deg)) and -360.0 <= float(rotation_deg) <= 360.0):
        raise MissionError(f"--rotation must be a number of degrees from -360 to 360, got {rotation_deg!r}")
    elif own is not None and abs((float(rotation_deg) - float(own) + 180.0) % 360.0 - 180.0) > 1e-9:
        raise MissionError(f"--rotation {rotation_deg:g} contradicts city {city.name!r}'s geo-reference (rotation "
                           f"{float(own):g} degrees: its grid was laid out at that turn, so another one puts the route "
                           f"inside buildings): leave --rotation out, or give --origin for another placement")
    origin = origin_lonlat if origin_lonlat is not None else city.extra.get("origin_lonlat")
    if origin is None:
        raise MissionError(f"city {city.name!r} has no origin_lonlat (a generated city): give --origin LON LAT, "
                           "the longitude and latitude of its field corner (0, 0)")
    what = "--origin" if origin_lonlat is not None else f"city {city.name!r} origin_lonlat"
    if isinstance(origin, (str, bytes, dict)) or not hasattr(origin, "__len__") or len(origin) != 2:
        raise MissionError(f"{what} must be two numbers (longitude, latitude), got {origin!r}")
    lon, lat = origin
    return LocalFrame((lon, lat), rotation_deg)


@dataclass
class MissionExport:
    """What `export_route_mission` did: the mission, the files, the safety reports and notes."""

    mission: Mission
    paths: list[Path]
    route_report: SafetyReport
    file_reports: list[SafetyReport]
    notes: list[str]
    fmt: str = ""
    """The format written (`FORMATS`)."""

    @property
    def flight_time_s(self) -> float:
        """Flight time of all files as flown (transits included) at the mission's speed: for the QGC plan and
        WPL files the waits they command (waypoint holds and NAV_DELAYs, `MissionFile.waits_s`); for Litchi,
        which has neither, the turns at the yaw rate and a photo stop per photo at a waypoint (the safety
        check's estimate)."""
        if self.fmt == "litchi":
            return float(sum(r.flight_time_s for r in self.file_reports))
        speed = self.mission.limits.speed_m_s
        return float(sum(r.length_m / speed + f.waits_s for f, r in zip(self.mission.files, self.file_reports)))

    def text(self) -> str:
        worst = min((r.min_clearance_m for r in self.file_reports), default=math.inf)
        minutes = self.flight_time_s / 60
        files = ", ".join(str(p) for p in self.paths[:3]) + (" ..." if len(self.paths) > 3 else "")
        verdict = "safe" if self.route_report.ok else "UNSAFE"
        return (f"{self.mission.summary(self.fmt)}; route {verdict} (closest approach "
                f"{self.route_report.min_clearance_m:.2f} m, safety radius {self.route_report.safety_radius_m:.2f} m); as flown with transits: closest approach "
                f"{worst:.2f} m, {minutes:.1f} min of flight in all at {self.mission.limits.speed_m_s:g} m/s -> {files}")


def export_route_mission(city: City, poses: np.ndarray, out: str | Path, fmt: str, frame: LocalFrame,
                         limits: SafetyLimits | None = None, cfg: EnvConfig | None = None,
                         max_waypoints: int | None = None, force: bool = False, firmware: str = "ardupilot",
                         gimbal_pitch_deg: float | None = None, force_option: str = "--force-unsafe") -> MissionExport:
    """Check a lattice route, build its mission, check the mission as flown, check that its re-expansion
    sees the route's cells, and write it in `fmt`. Unsafe routes or missions raise `SafetyError` naming the
    first step at fault (with `force`, they are written and the problems become notes; `force_option` is the
    option the message names). `gimbal_pitch_deg` (None: the camera's pitch, level for the paper rule) is the
    camera pitch the files set; one that contradicts a camera rule's is a `MissionError`. This is the one
    call behind `tools/export_mission.py`, `tools/plan_route.py --mission` and the PPO evaluation's."""
    from .safety import SafetyError, check_route

    limits = limits or SafetyLimits()
    poses = check_flyable(poses)
    gimbal = gimbal_pitch(cfg, gimbal_pitch_deg)
    if fmt not in FORMATS:
        raise MissionError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    cap = max_waypoints if max_waypoints is not None else 200
    if fmt == "litchi":
        cap = min(cap, LITCHI_MAX_WAYPOINTS)
    table = view_table(city, cfg)
    obstacles = Obstacles(city)
    notes: list[str] = []
    headings = headings_of(cfg)
    route_report = check_route(city, poses, limits, int(photo_rows(city, poses, table=table).sum()), obstacles,
                               headings)

    def refuse(report: SafetyReport, what: str) -> None:
        first = report.problems[0]
        more = f" (and {len(report.problems) - 1} more problem(s))" if len(report.problems) > 1 else ""
        if not force:
            raise SafetyError(f"{what} fails the safety check: {first}{more}; pass {force_option} to write it anyway")
        notes.append(f"{what} is UNSAFE, written because of {force_option}: {first}{more}")

    if not route_report.ok:
        refuse(route_report, "the route")
    mission = build_mission(city, poses, frame, limits, cfg, cap, table=table, gimbal_pitch_deg=gimbal)
    reports = check_mission(city, mission, obstacles)
    for k, r in enumerate(reports):
        if not r.ok:
            refuse(r, f"mission file {k + 1}")
    expanded = expand_items([(it.command, it.xyz, it.params) for f in mission.files for it in f.items], frame,
                            tuple(int(v) for v in poses[0]), headings)
    seen_route, seen_mission = cells_seen_by(table, poses), cells_seen_by(table, expanded)
    if seen_route - seen_mission:
        raise MissionError(f"the mission re-expanded on the lattice misses {len(seen_route - seen_mission):,} of the "
                           f"{len(seen_route):,} cells the route sees: a bug, please report it with the route")
    if seen_mission - seen_route:  # an incomplete route: the climbs and transits the files add pass unseen walls
        notes.append(f"the legs the mission adds (climbs, transits) pass {len(seen_mission - seen_route):,} cells the "
                     "route did not inspect; they are not photographed (the route covers "
                     f"{len(seen_route):,} of {city.cells.n:,} cells)")
    paths = write_mission(mission, fmt, out, firmware)
    note = heading_note(fmt, firmware)
    if note:
        notes.append(note)
    return MissionExport(mission, paths, route_report, reports, notes, fmt)


def heading_note(fmt: str, firmware: str = "ardupilot") -> str | None:
    """What the pilot must set for the drone to keep the files' headings: the legs along the walls are flown
    sideways (the camera facing the wall), which the autopilots' default yaw modes turn into nose-first flight
    to the next waypoint, so the photos would not face the walls. None for KML (not flown)."""
    if fmt in ("plan", "wpl") and firmware == "ardupilot":
        return ("before flying, set the ArduPilot parameter WP_YAW_BEHAVIOR to 0 (never change yaw): the legs along "
                "the walls are flown sideways facing them, and the default (2) turns the nose to the next waypoint, "
                "so the photos would not face the walls")
    if fmt in ("plan", "wpl"):
        return ("before flying, set the PX4 parameter MIS_YAWMODE to 0 (heading as set by the mission): the legs along "
                "the walls are flown sideways facing them, and the default turns the nose to the next waypoint, so "
                "the photos would not face the walls")
    if fmt == "litchi":
        return ("in Litchi, set the mission's heading mode to Custom (the rows' headings): the legs along the walls "
                "are flown sideways facing them, and Auto turns the aircraft to the next waypoint, so the photos "
                "would not face the walls")
    return None


def plot_mission(city: City, mission: Mission, path: str | Path, title: str = "") -> Path:
    """A PNG of the mission in longitude / latitude over the city's footprints: each file's flight path,
    its waypoints, and the photo points with a tick towards their heading."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    obstacles = Obstacles(city)
    fig, ax = plt.subplots(figsize=(11, 8), dpi=120)
    for g in obstacles.geoms:
        for ring in [g.exterior, *g.interiors]:
            xy = np.asarray(ring.coords)
            lon, lat = mission.frame.to_lonlat(xy[:, 0], xy[:, 1])
            ax.fill(lon, lat, color="0.75" if ring is g.exterior else "white", zorder=1)
            ax.plot(lon, lat, color="0.35", lw=0.6, zorder=2)
    colours = plt.cm.viridis(np.linspace(0, 0.9, max(len(mission.files), 1)))
    m_per_deg = 111_320.0
    for k, (f, col) in enumerate(zip(mission.files, colours)):
        pts, _, _ = mission_path(mission, f)
        lon, lat = mission.frame.to_lonlat(pts[:, 0], pts[:, 1])
        ax.plot(lon, lat, color=col, lw=0.8, zorder=3, label=f"file {k + 1}: {f.waypoints} waypoints")
        ax.scatter(lon[1:-1], lat[1:-1], s=7, color=col, zorder=4)
        if f.photos:
            p = np.array([xyz for xyz, _, _ in f.photos])
            h = np.radians([hdg for _, hdg, _ in f.photos])
            plon, plat = mission.frame.to_lonlat(p[:, 0], p[:, 1])
            tick = 1.2 / m_per_deg  # a 1.2 m tick towards the heading
            ax.quiver(plon, plat, np.sin(h) * tick / np.cos(np.radians(plat)), np.cos(h) * tick, color="tab:red",
                      angles="xy", scale_units="xy", scale=1, width=0.0012, zorder=5)
    ax.scatter([], [], marker=">", color="tab:red", label=f"{mission.photo_points:,} photo points (heading)")
    hlon, hlat = mission.lonlat(mission.home)
    ax.scatter([hlon], [hlat], marker="*", s=120, color="black", zorder=6, label="take-off")
    ax.set_aspect(1.0 / math.cos(math.radians(hlat)))
    ax.set_xlabel("longitude (deg)")
    ax.set_ylabel("latitude (deg)")
    ax.ticklabel_format(useOffset=False)
    ax.set_title("\n".join(textwrap.wrap(title or f"{city.name}: {mission.summary()}", 140)), fontsize=8)
    ax.legend(fontsize=7, loc="upper right")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
