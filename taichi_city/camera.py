"""The camera model of inspection (`EnvConfig(inspection="camera")`): one source for the numbers the
Taichi env, the numpy reference and the camera sweep compare against, and the plain numpy view test.

The camera sits at the drone's voxel centre and looks along the drone's yaw, pitched by `pitch_deg`.
A cell is in view when, with `q` its centre minus the camera and (x, y, z) = q in the camera's (forward,
left, up) basis: `min_range^2 <= |q|^2 <= reach^2`, `x > 0`, `|y| <= x tan(hfov/2)`, `|z| <= x tan(vfov/2)`,
`-q . normal >= cos(max_incidence) |q|`, and the march from the camera along `q` enters no building
voxel before `|q| - OCCLUSION_TOL_M`. Each comparison is written the same way, in float32, in the
env and in `reference.py`, so the two agree cell by cell.
"""

from __future__ import annotations

import math

import numpy as np

from .config import CameraConfig, heading_units

F32 = np.float32

OCCLUSION_TOL_M = 1e-3
"""A cell is occluded when the march to its centre enters a building voxel more than this much before the
centre's distance (its own wall is entered at that distance, up to rounding)."""
WALL_OCCLUSION_TOL_M = 1.0
"""The same for a cell whose centre is not on a voxel face plane (a wall cell of `facades`, on a turned or
off-grid footprint edge): the voxels standing for that wall reach up to sqrt(2)/2 m in front of it (a
voxel is the building's when its centre is inside), which a march within 45 degrees of the normal
crosses in at most 1 m."""


def occlusion_tol_m(centre: np.ndarray, normal: np.ndarray) -> float:
    """`OCCLUSION_TOL_M` for a cell (float32 centre and normal) on a voxel face plane (axis-aligned normal,
    whole coordinate across it), else `WALL_OCCLUSION_TOL_M`; the env's kernel tests the same."""
    c, n = np.asarray(centre, F32), np.asarray(normal, F32)
    on_plane = (n[1] == 0 and np.floor(c[0]) == c[0]) or (n[0] == 0 and np.floor(c[1]) == c[1])
    return OCCLUSION_TOL_M if on_plane else WALL_OCCLUSION_TOL_M


def camera_constants(cam: CameraConfig) -> dict[str, float]:
    """The view test's constants, each rounded to float32 (what the kernels compare with)."""
    values = {
        "tan_h": math.tan(math.radians(cam.hfov_deg) / 2),
        "tan_v": math.tan(math.radians(cam.vfov) / 2),
        "min2": cam.min_range_m ** 2,
        "reach2": cam.reach_m ** 2,
        "cos_incidence": math.cos(math.radians(cam.max_incidence_deg)),
        "gsd_per_m": cam.gsd_mm_per_m,
    }
    return {k: float(F32(v)) for k, v in values.items()}


def camera_basis(cam: CameraConfig, headings: int = 4) -> np.ndarray:
    """float32 `(H yaws, 3, 3)`: per yaw index (`headings` H of them) the camera's forward, left and up unit
    vectors (world)."""
    out = np.zeros((headings, 3, 3), np.float64)
    cp, sp = math.cos(math.radians(cam.pitch_deg)), math.sin(math.radians(cam.pitch_deg))
    for yaw, f in enumerate(heading_units(headings)):
        out[yaw, 0] = (cp * f[0], cp * f[1], sp)
        out[yaw, 1] = (-f[1], f[0], 0.0)
        out[yaw, 2] = (-sp * f[0], -sp * f[1], cp)
    out[np.abs(out) < 1e-12] = 0.0  # exact zeros keep a level camera's tests exact
    return out.astype(F32)


def in_view(cam: CameraConfig, centre: np.ndarray, normal: np.ndarray, position: np.ndarray, yaw: int,
            headings: int = 4) -> np.ndarray:
    """bool `(m,)`: cells (float32 centres and unit normals `(m, 3)`) inside the frustum, range and incidence
    of the camera at `position` (m) facing yaw index `yaw` of `headings`; occlusion is not tested (see `visible`)."""
    k = camera_constants(cam)
    fwd, left, up = camera_basis(cam, headings)[yaw]
    q = (np.asarray(centre, F32) - np.asarray(position, F32)).astype(F32)
    d2 = q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2]
    x = q[:, 0] * fwd[0] + q[:, 1] * fwd[1] + q[:, 2] * fwd[2]
    y = q[:, 0] * left[0] + q[:, 1] * left[1] + q[:, 2] * left[2]
    z = q[:, 0] * up[0] + q[:, 1] * up[1] + q[:, 2] * up[2]
    n = np.asarray(normal, F32)
    facing = -(q[:, 0] * n[:, 0] + q[:, 1] * n[:, 1] + q[:, 2] * n[:, 2])
    d = np.sqrt(d2)
    return ((F32(k["min2"]) <= d2) & (d2 <= F32(k["reach2"])) & (x > 0) & (np.abs(y) <= x * F32(k["tan_h"]))
            & (np.abs(z) <= x * F32(k["tan_v"])) & (facing >= F32(k["cos_incidence"]) * d))


def gsd_and_incidence(cam: CameraConfig, centre: np.ndarray, normal: np.ndarray, position: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """float32 GSD (mm/px) and incidence (degrees) of cells seen from `position` (m)."""
    q = (np.asarray(centre, F32) - np.asarray(position, F32)).astype(F32)
    d = np.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2])
    n = np.asarray(normal, F32)
    facing = -(q[:, 0] * n[:, 0] + q[:, 1] * n[:, 1] + q[:, 2] * n[:, 2])
    cos = np.minimum(facing / d, F32(1.0))
    return d * F32(camera_constants(cam)["gsd_per_m"]), np.degrees(np.arccos(cos)).astype(F32)
