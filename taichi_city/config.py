"""The environment's configuration: the paper's defaults in one place.

Every number the environment uses comes from `EnvConfig`; the Taichi env and the numpy reference read
the same object. Units are in the comments.

Reading of the paper's Table 1 (Shibata & Yamada), where it is ambiguous:
- "When a horizontal wall is detected: +1/(10^2 x distance^3)": we read "horizontal" as "in the same
  row as the previously inspected cell" (same building, same cell row `k // cell_h`), i.e. sweeping
  sideways along a band of the facade. Any other new cell gets `1/(10^3 x distance^3)`.
- "distance" is between the centres of the previously and the newly inspected cell, at least 1.0 m.
  The first cell of an episode has no predecessor: it gets the "other" term with distance 1.0.
- "Out of range / per step: -10^-3, -10^-6": -1e-3 once when the drone leaves the field (the episode
  ends), -1e-6 on every step.
- "When moving toward a distant target cell: alpha x 10 x normalised dot(a, b)", alpha = 1e-6 (Figure 7):
  `toward_target` = 1e-5 times the cosine between the move made (a, 1 m) and the vector from the
  drone to the target cell before the move (b). Negative when moving away; zero for turns and
  blocked moves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

TARGET_METHODS = ("A", "B", "C")
OBS_PRESETS = ("paper", "body", "nav")
INSPECTIONS = ("paper", "camera")
HEADINGS = (4, 8)
"""Allowed `EnvConfig.headings`: the paper's 90 degree yaw steps, or 45 degree steps with diagonal moves."""

SQRT2 = math.sqrt(2.0)
"""Metres of one diagonal move (an axis move is 1 m)."""

TARGET_DISTANCE_SCALE_M = 10.0
"""`body` preset: a target d metres away reads d / (d + TARGET_DISTANCE_SCALE_M), in [0, 1)."""

PATCH_HALF = (2, 2, 1)
"""`nav` preset: the occupancy patch reaches this many voxels forward/back, left/right and up/down."""
MOVE_ACTIONS = 6
"""The first six actions move (forward, backward, left, right, up, down); the `nav` preset's `free_moves`
slot has one flag per move, and a policy masks the moves whose flag is 0 (turns are always allowed)."""


@dataclass(frozen=True)
class RewardScales:
    """Named reward coefficients (paper Table 1)."""

    same_row_cell: float = 1e-2
    """New cell in the same row as the previous one: `same_row_cell / max(d, 1)^3`, d in metres."""
    other_cell: float = 1e-3
    """Any other new cell: `other_cell / max(d, 1)^3`."""
    all_done: float = 1.0
    """Once, when every cell of the city is inspected."""
    out_of_range: float = -1e-3
    """Once, when a move leaves the field (the episode ends)."""
    per_step: float = -1e-6
    """Every step."""
    toward_target: float = 1e-5
    """Times cos(move, drone-to-target) on each 1 m move: the paper's alpha = 1e-6 times 10."""


REWARD_TERMS = ("cells", "all_done", "out_of_range", "per_step", "toward_target")
"""Reward terms summed per episode and reported in the final statistics."""

TERM = {name: i for i, name in enumerate(REWARD_TERMS)}
"""Column of each reward term in the per-episode term sums."""

ACTIONS = ("forward", "backward", "left", "right", "up", "down", "turn_left", "turn_right")
"""Discrete actions; moves are one voxel step along the body frame's heading vectors (`heading_vectors`),
turns are 360 / `EnvConfig.headings` degrees."""

STAY = len(ACTIONS)
"""A no-op used only when replaying recorded routes (a row that repeats the pose: a blocked move)."""

MOVE_BODY = np.array(
    [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [0, 0, 0], [0, 0, 0], [0, 0, 0]],
    dtype=np.int32,
)
"""Per action (and STAY): (forward, left, up) components of the move in voxels."""

TURN = np.array([0, 0, 0, 0, 0, 0, 1, -1, 0], dtype=np.int32)
"""Per action (and STAY): change of the yaw index (+1 = one heading, 360 / H degrees, to the left)."""


def heading_vectors(headings: int) -> np.ndarray:
    """int `(H, 2)`: per yaw index the xy voxel step of a forward move, CCW from +x (diagonal at odd yaws
    when H = 8); forward is `V[yaw]`, left `V[(yaw + H // 4) % H]`."""
    if headings == 4:
        return np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], dtype=np.int64)
    if headings == 8:
        return np.array([[1, 0], [1, 1], [0, 1], [-1, 1], [-1, 0], [-1, -1], [0, -1], [1, -1]], dtype=np.int64)
    raise ValueError(f"headings must be one of {HEADINGS}, got {headings!r}")


def heading_units(headings: int) -> np.ndarray:
    """float64 `(H, 2)`: per yaw index the unit heading (cos theta, sin theta), theta = 2 pi yaw / H, with
    exact zeros (so axis headings are exactly the integer vectors)."""
    v = heading_vectors(headings).astype(np.float64)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


@dataclass(frozen=True)
class CameraConfig:
    """The drone's forward camera for `EnvConfig(inspection="camera")` (defaults: the camera of issue 11).

    A cell is inspected when its centre is inside the frustum (the drone's yaw, pitched by `pitch_deg`),
    between `min_range_m` and the camera's reach (`reach_m`: `max_range_m`, or nearer where the required
    GSD binds), seen at most `max_incidence_deg` off the wall's normal, and not occluded. GSD (mm per pixel)
    at distance d metres: `1000 * 2 d tan(hfov / 2) / width_px`, d the distance to the cell centre."""

    hfov_deg: float = 84.0
    """Horizontal field of view, degrees, in (0, 180)."""
    width_px: int = 4000
    height_px: int = 3000
    vfov_deg: float | None = None
    """Vertical field of view, degrees; None: from the aspect, `2 atan(tan(hfov / 2) height / width)`."""
    min_range_m: float = 2.0
    """Nearest distance in focus (and kept from the wall), metres."""
    max_range_m: float = 20.0
    max_incidence_deg: float = 30.0
    """Largest angle between the view ray (cell to camera) and the wall's outward normal, degrees."""
    required_gsd_mm: float | None = 2.0
    """A view counts only at or under this GSD (mm/px), i.e. from at most `gsd_distance_m`; None: any."""
    pitch_deg: float = 0.0
    """Gimbal pitch, degrees, positive up, in (-90, 90)."""

    def __post_init__(self) -> None:
        bad = self.problem()
        if bad:
            raise ValueError(bad)

    def problem(self) -> str | None:
        """The first thing wrong with this camera as one line naming the field, or None."""
        for name in ("hfov_deg", "vfov_deg"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and 0 < v < 180):
                return f"camera {name} {v!r}: the field of view must be between 0 and 180 degrees (exclusive)"
        for name in ("width_px", "height_px"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                return f"camera {name} {v!r}: must be a whole number of pixels >= 1"
        if not (0 <= self.min_range_m < self.max_range_m and math.isfinite(self.max_range_m)):
            return (f"camera range {self.min_range_m!r} to {self.max_range_m!r} m: needs 0 <= min_range_m < "
                    "max_range_m (finite)")
        if not 0 < self.max_incidence_deg <= 90:
            return f"camera max_incidence_deg {self.max_incidence_deg!r}: must be in (0, 90] degrees"
        if not -90 < self.pitch_deg < 90:
            return f"camera pitch_deg {self.pitch_deg!r}: must be in (-90, 90) degrees"
        g = self.required_gsd_mm
        if g is not None:
            if not (isinstance(g, (int, float)) and g > 0 and math.isfinite(g)):
                return f"camera required_gsd_mm {g!r}: must be a positive number of mm per pixel (or None)"
            if self.gsd_distance_m <= self.min_range_m:
                return (f"camera required_gsd_mm {g:g}: this camera ({self.hfov_deg:g} deg, {self.width_px} px wide) "
                        f"gives {self.gsd_mm(self.min_range_m):.3g} mm/px at its min range {self.min_range_m:g} m and "
                        f"{g:g} only nearer than {self.gsd_distance_m:.3g} m; raise the GSD, narrow the field of view, "
                        "use more pixels or lower min_range_m")
        return None

    @property
    def vfov(self) -> float:
        """Vertical field of view, degrees (given, or from the aspect)."""
        if self.vfov_deg is not None:
            return float(self.vfov_deg)
        return math.degrees(2 * math.atan(math.tan(math.radians(self.hfov_deg) / 2) * self.height_px / self.width_px))

    @property
    def gsd_mm_per_m(self) -> float:
        """GSD (mm/px) per metre of distance."""
        return 1000.0 * 2.0 * math.tan(math.radians(self.hfov_deg) / 2) / self.width_px

    def gsd_mm(self, distance_m: float) -> float:
        return self.gsd_mm_per_m * distance_m

    @property
    def gsd_distance_m(self) -> float:
        """Farthest distance at which the required GSD is met (inf without one)."""
        return math.inf if self.required_gsd_mm is None else self.required_gsd_mm / self.gsd_mm_per_m

    @property
    def reach_m(self) -> float:
        """Farthest distance a view counts from: the max range, or nearer where the required GSD binds."""
        return min(self.max_range_m, self.gsd_distance_m)

    def footprint_m(self, distance_m: float) -> tuple[float, float]:
        """Width and height (m) of the image on a wall `distance_m` away, facing it."""
        return (2 * distance_m * math.tan(math.radians(self.hfov_deg) / 2),
                2 * distance_m * math.tan(math.radians(self.vfov) / 2))


@dataclass(frozen=True)
class EnvConfig:
    """Rules, observation and reward settings of the inspection environment (paper defaults)."""

    inspect_distance: float = 3.0
    """Metres from the drone to the facade face its forward ray hits, at most, for the cell to count."""
    one_building: bool = True
    """Paper 3.4: only cells of the current building count until it is complete."""
    target_method: str = "C"
    """Paper 3.1: A nearest to the drone every step; B nearest to the last inspected cell, kept until
    inspected; C nearest to the drone, chosen again after each inspection."""
    obs_preset: str = "paper"
    """Observation layout: "paper" (world frame, paper Table 1) or "body" (drone frame, relative to the
    target, independent of the field size); see `observation_layout`."""
    ray_azimuths_deg: tuple[float, ...] = (-60.0, -30.0, 0.0, 30.0, 60.0)
    """Ray azimuths around forward, degrees, positive to the left."""
    ray_elevations_deg: tuple[float, ...] = (-30.0, 0.0, 30.0)
    """Ray elevations, degrees, positive up."""
    ray_range: float = 20.0
    """Metres; a ray that meets no building within it reads 1.0."""
    max_steps: int = 0
    """Steps before an episode is truncated; 0 means `steps_per_cell` x the number of cells."""
    steps_per_cell: int = 5
    """Step budget per facade cell when `max_steps` is 0 (not in the paper, which never truncates). A facade
    sweep needs under 2 steps per cell with its travel (paper60: 12,886 m for 9,600 cells), so 5 leaves room
    and still ends a stuck flight soon enough to learn from."""
    rewards: RewardScales = field(default_factory=RewardScales)
    inspection: str = "paper"
    """"paper": the forward ray within `inspect_distance` inspects one cell (paper 2.3); "camera": every new
    cell in `camera`'s view counts (see `CameraConfig`), each with the paper's per-cell reward term."""
    camera: CameraConfig = field(default_factory=CameraConfig)
    """The camera of the "camera" inspection (ignored by "paper"); a dict is read as its fields."""
    headings: int = 4
    """Yaw steps per turn: 4 (90 degrees, the paper's world) or 8 (45 degrees: at odd yaws the body-frame moves
    are diagonal, without corner cutting, sqrt(2) m each); a stored config without it reads as 4."""

    def __post_init__(self) -> None:
        if isinstance(self.camera, dict):  # as `dataclasses.asdict` stores it (checkpoints)
            object.__setattr__(self, "camera", CameraConfig(**self.camera))
        if isinstance(self.headings, bool) or not isinstance(self.headings, int) or self.headings not in HEADINGS:
            raise ValueError(f"headings must be one of {HEADINGS}, got {self.headings!r}")
        if self.inspection not in INSPECTIONS:
            raise ValueError(f"inspection must be one of {INSPECTIONS}, got {self.inspection!r}")
        if self.target_method not in TARGET_METHODS:
            raise ValueError(f"target_method must be one of {TARGET_METHODS}, got {self.target_method!r}")
        if self.obs_preset not in OBS_PRESETS:
            raise ValueError(f"obs_preset must be one of {OBS_PRESETS}, got {self.obs_preset!r}")
        if not self.inspect_distance > 0 or not self.ray_range > 0:
            raise ValueError("inspect_distance and ray_range must be positive")
        if self.max_steps < 0 or self.steps_per_cell < 1:
            raise ValueError("max_steps must be >= 0 and steps_per_cell >= 1")
        if not self.ray_azimuths_deg or not self.ray_elevations_deg:
            raise ValueError("at least one ray azimuth and one elevation are needed")

    @property
    def n_rays(self) -> int:
        return len(self.ray_azimuths_deg) * len(self.ray_elevations_deg)

    def episode_steps(self, n_cells: int) -> int:
        return self.max_steps or self.steps_per_cell * n_cells


def ray_directions(cfg: EnvConfig) -> np.ndarray:
    """World-frame unit ray directions, float32 `(H yaws, n_rays, 3)`, elevation-major order."""
    h = cfg.headings
    out = np.zeros((h, cfg.n_rays, 3), dtype=np.float64)
    for yaw in range(h):
        theta = yaw * (2 * math.pi / h)  # at H = 4 the same float64 as yaw * pi / 2
        fwd = np.array([math.cos(theta), math.sin(theta)])
        left = np.array([-fwd[1], fwd[0]])
        r = 0
        for el in cfg.ray_elevations_deg:
            for az in cfg.ray_azimuths_deg:
                e, a = math.radians(el), math.radians(az)
                xy = math.cos(e) * (math.cos(a) * fwd + math.sin(a) * left)
                out[yaw, r] = (xy[0], xy[1], math.sin(e))
                r += 1
    out[np.abs(out) < 1e-12] = 0.0  # exact zeros keep axis-aligned rays axis-aligned
    return out.astype(np.float32)


def inverse_directions(d: np.ndarray) -> np.ndarray:
    """`1 / d` per component in float32, 0 where the component is 0 (the ray marchers multiply by it)."""
    inv = np.zeros_like(d, dtype=np.float32)
    nz = d != 0
    inv[nz] = np.float32(1.0) / d[nz]
    return inv


def observation_layout(cfg: EnvConfig) -> list[tuple[str, slice, str]]:
    """The observation vector slot by slot: (name, slice, normalisation)."""
    if cfg.obs_preset == "paper":
        r = cfg.n_rays
        return [
            ("position", slice(0, 3), "drone position (m) / field size per axis, in [0, 1)"),
            ("yaw", slice(3, 4), f"yaw index / {cfg.headings} (yaw / 360 deg)"),
            ("to_target", slice(4, 7), "target cell centre - drone (m) / field size per axis, in (-1, 1)"),
            ("rays", slice(7, 7 + r), f"distance to the first building along each ray / {cfg.ray_range} m; 1 = none"),
        ]
    if cfg.obs_preset == "body":
        r = cfg.n_rays
        return [
            ("to_target_dir", slice(0, 3), "unit vector to the target cell centre in the drone frame (forward, left, up)"),
            ("to_target_distance", slice(3, 4), f"d / (d + {TARGET_DISTANCE_SCALE_M:g} m), d the distance to the target"),
            ("target_normal", slice(4, 6), "cos, sin of the target cell's outward normal relative to forward"),
            ("altitude", slice(6, 7), "drone height (m) / field height"),
            ("rays", slice(7, 7 + r), f"distance to the first building along each ray / {cfg.ray_range} m; 1 = none"),
        ]
    if cfg.obs_preset == "nav":
        px, py, pz = (2 * h + 1 for h in PATCH_HALF)
        parts = [
            ("to_target_dir", 3, "as in body"),
            ("to_target_distance", 1, "as in body"),
            ("target_normal", 2, "as in body"),
            ("altitude", 1, "as in body"),
            ("rays", cfg.n_rays, f"as in body (/ {cfg.ray_range} m)"),
            ("free_moves", MOVE_ACTIONS, "per move action: 1 if the voxel it leads to is free and in the field (the "
             "action mask), else 0"),
            ("last_action", len(ACTIONS), "one-hot of the last action, zeros at an episode's start"),
            ("blocked", 1, "1 if the last action was a move into a building, else 0"),
            ("view_cells", 3 + MOVE_ACTIONS, "1 where the forward ray would inspect a new cell that counts: turned "
             "left, behind, turned right (from here), then after each move action with the yaw kept (0 for a "
             "blocked move)"),
            ("patch", px * py * pz, f"egocentric occupancy, {px} forward x {py} left x {pz} up voxels around the drone "
             "(forward-major, then left, then up, each from - to +): 1 building or outside the field, 0 free"),
        ]
        out, at = [], 0
        for name, n, what in parts:
            out.append((name, slice(at, at + n), what))
            at += n
        return out
    raise ValueError(cfg.obs_preset)


def action_mask(cfg: EnvConfig, obs):
    """bool `(N, len(ACTIONS))` of the actions allowed in each observation of the `nav` preset: the moves whose
    `free_moves` flag is 1 and both turns (a torch tensor or numpy array, like `obs`); a policy sets the
    logits of the others to -inf. Raises `ValueError` for a preset without `free_moves`."""
    slots = {name: s for name, s, _ in observation_layout(cfg)}
    if "free_moves" not in slots:
        raise ValueError(f"the {cfg.obs_preset!r} observation has no free_moves slot; use obs_preset='nav'")
    free = obs[:, slots["free_moves"]] > 0.5
    n_turns = len(ACTIONS) - MOVE_ACTIONS
    if isinstance(obs, np.ndarray):
        return np.concatenate([free, np.ones((len(obs), n_turns), bool)], axis=1)
    import torch

    return torch.cat([free, torch.ones(len(obs), n_turns, dtype=torch.bool, device=obs.device)], dim=1)


def obs_dim(cfg: EnvConfig) -> int:
    return observation_layout(cfg)[-1][1].stop


FINAL_STATS = ("success", "coverage", "path_length_m", "steps", "collisions", "return") + tuple(
    f"reward_{t}" for t in REWARD_TERMS
)
"""Columns of the per-episode statistics an env exposes on the step an episode ends."""

STAT = {name: i for i, name in enumerate(FINAL_STATS)}
"""Column of each final statistic: `final[:, STAT["success"]]`."""

FIRST_TERM_STAT = STAT[f"reward_{REWARD_TERMS[0]}"]
"""Column of the first per-term return; the terms follow in `REWARD_TERMS` order."""

