"""The voxel grid in Taichi and its ray marcher (Amanatides-Woo DDA with empty-space skipping).

The grid stores, per voxel, its Chebyshev clearance: 0 for a building voxel, otherwise the distance in
voxels to the nearest building voxel (capped). From a free voxel `v` with clearance `D`, every voxel
within Chebyshev distance `D - 1` is free, so the ray can leave the whole box
`[v - (D - 1), v + D)` in one step. With `D = 1` this is one step of the classic DDA. The time at which
the ray enters a voxel is always computed as `(boundary - origin) / direction` from integer voxel
bounds, exactly as the plain DDA of the numpy reference does, so both agree on hit distances.
"""


import numpy as np
import taichi as ti
from scipy.ndimage import distance_transform_cdt

from .city import EMPTY

CLEARANCE_CAP = 64
"""Largest clearance stored (voxels); bigger open spaces are skipped in several jumps."""

MISS = 1e30
"""Ray time for 'no building within range'."""


def clearance_grid(grid: np.ndarray) -> np.ndarray:
    """Chebyshev distance (voxels) from each voxel to the nearest building voxel, 0 inside, uint8."""
    free = grid == EMPTY
    dist = distance_transform_cdt(free, metric="chessboard")
    return np.minimum(dist, CLEARANCE_CAP).astype(np.uint8)


@ti.data_oriented
class VoxelGrid:
    """Clearance grid of the field and the ray marcher over it."""

    def __init__(self, grid: np.ndarray):
        self.size = tuple(int(s) for s in grid.shape)
        self.clearance = ti.field(ti.u8, shape=self.size)
        self.clearance.from_numpy(clearance_grid(grid))

    @ti.func
    def inside(self, v):
        return (
            0 <= v[0] < self.size[0] and 0 <= v[1] < self.size[1] and 0 <= v[2] < self.size[2]
        )

    @ti.func
    def occupied(self, v):
        return self.clearance[v] == 0

    @ti.func
    def march(self, start, d, inv_d, max_t):
        """First building voxel along the ray from the centre of voxel `start` in unit direction `d`.

        `inv_d` holds `1 / d` per axis (0 where `d` is 0), so the march divides nothing.
        Returns `(t, voxel)`: the distance (m) at which the ray enters that voxel, or `(MISS, start)`
        when no building starts within `max_t` metres.
        """
        o = ti.cast(start, ti.f32) + 0.5
        v = start
        t = ti.f32(0.0)
        result_t = ti.f32(MISS)
        hit_v = start
        while True:
            if not self.inside(v):
                break
            c = ti.cast(self.clearance[v], ti.i32)
            if c == 0:
                result_t, hit_v = t, v
                break
            # Leave the free box [v - (c - 1), v + c) through its nearest face.
            t_next = ti.f32(MISS)
            axis = -1
            for a in ti.static(range(3)):
                ta = ti.f32(MISS)
                if d[a] > 0:
                    ta = (ti.cast(v[a] + c, ti.f32) - o[a]) * inv_d[a]
                elif d[a] < 0:
                    ta = (ti.cast(v[a] - c + 1, ti.f32) - o[a]) * inv_d[a]
                if ta < t_next:
                    t_next, axis = ta, a
            if t_next > max_t:
                break
            t = t_next
            for a in ti.static(range(3)):
                if a == axis:
                    v[a] += ti.select(d[a] > 0, c, -c)
                else:
                    fa = ti.cast(ti.floor(o[a] + t * d[a]), ti.i32)
                    v[a] = ti.min(ti.max(fa, v[a] - c + 1), v[a] + c - 1)
        return result_t, hit_v
