"""The voxel grid in Taichi and its ray marcher (Amanatides-Woo DDA with empty-space skipping).

The grid stores, per voxel, its Chebyshev clearance: 0 for a building voxel, otherwise the distance in
voxels to the nearest building voxel (capped). From a free voxel `v` with clearance `D`, every voxel
within Chebyshev distance `D - 1` is free, so the ray can leave the whole box
`[v - (D - 1), v + D)` in one step. With `D = 1` this is one step of the classic DDA.

Times are float32 and always computed the same way, `(plane - origin) * (1 / direction)` from an
integer plane, so a voxel's entry time is the same number in the skipping march here and in the numpy
reference's unit-step DDA, and the two agree on every hit distance.

Tie rule (a ray through an exact voxel edge or corner): a ray hits a building voxel only by entering
its interior. When the times at which the ray crosses planes of two or three axes are equal, it crosses
them all at that time and enters the diagonal voxel directly, touching the side neighbours at that edge
or corner in one point only: they are not hit. Equal means equal as float32 times, which is what both
marchers compare. Example: a 45-degree ray from a voxel centre passes through a corner at every voxel;
with buildings on both sides of that corner and none diagonally, it passes between them.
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
    """Clearance grids of one or more cities in one flat field, and the ray marcher over them.

    Slot `s` holds a field of `size[s]` voxels from `offset[s]` on, voxel `(i, j, k)` at
    `offset[s] + (i * sy + j) * sz + k` (the layout of `pool.CityArrays.clearance`). `VoxelGrid(grid)` is
    one slot holding `grid`; `VoxelGrid(slots=n, voxels=m)` has `n` empty slots of `m` voxels to `put`
    cities into, which changes no field's shape (nothing is compiled again).
    """

    def __init__(self, grid: np.ndarray | None = None, *, slots: int = 1, voxels: int | None = None):
        if grid is not None:
            voxels = int(np.prod(grid.shape))
        if voxels is None or voxels < 1 or slots < 1:
            raise ValueError("VoxelGrid needs a grid, or slots >= 1 and voxels >= 1 per slot")
        self.slots, self.voxels_per_slot = slots, voxels
        self.clearance = ti.field(ti.u8, shape=slots * voxels)
        self.size = ti.Vector.field(3, ti.i32, shape=slots)  # voxels per axis of each slot's field
        self.offset = ti.field(ti.i32, shape=slots)  # first voxel of each slot
        self.offset.from_numpy((np.arange(slots, dtype=np.int64) * voxels).astype(np.int32))
        if grid is not None:
            self.put(0, clearance_grid(grid).ravel(), grid.shape)

    def put(self, slot: int, clearance: np.ndarray, size) -> None:
        """Write a city's flat clearance (C order, `size` voxels per axis) into `slot`; the rest of the slot
        reads as building voxels (clearance 0), which no march can reach from inside the field."""
        n = int(np.prod(size))
        if n > self.voxels_per_slot or len(clearance) != n:
            raise ValueError(f"a field of {list(size)} voxels does not fit a slot of {self.voxels_per_slot:,}")
        region = np.zeros(self.voxels_per_slot, np.uint8)
        region[:n] = clearance
        self._put(slot, region, ti.math.ivec3(*(int(c) for c in size)))

    @ti.kernel
    def _put(self, slot: ti.i32, region: ti.types.ndarray(), size: ti.math.ivec3):
        base = self.offset[slot]
        for n in range(region.shape[0]):
            self.clearance[base + n] = region[n]
        self.size[slot] = size

    @ti.func
    def inside_in(self, s, v):
        n = self.size[s]
        return 0 <= v[0] < n[0] and 0 <= v[1] < n[1] and 0 <= v[2] < n[2]

    @ti.func
    def at(self, s, v):
        """Clearance of voxel `v` of slot `s` (inside its field)."""
        n = self.size[s]
        return self.clearance[self.offset[s] + (v[0] * n[1] + v[1]) * n[2] + v[2]]

    @ti.func
    def occupied_in(self, s, v):
        return self.at(s, v) == 0

    @ti.func
    def solid_in(self, s, v) -> ti.i32:
        """1 where voxel `v` of slot `s` is a building voxel or outside the field (no move can end there)."""
        out = 1
        if self.inside_in(s, v):
            out = ti.cast(self.at(s, v) == 0, ti.i32)
        return out

    @ti.func
    def move_in(self, s, v, delta) -> ti.i32:
        """The move rule from free voxel `v` of slot `s` by voxel step `delta`: 0 it moves, 1 it leaves the
        field (out of range), 2 it is blocked by a building voxel: the target, or for a horizontal diagonal
        step either side voxel `v + (dx, 0, 0)`, `v + (0, dy, 0)` (no corner cutting; both are inside the
        field whenever the target is)."""
        w = v + delta
        out = 0
        if not self.inside_in(s, w):
            out = 1
        elif self.occupied_in(s, w):
            out = 2
        elif delta[0] != 0 and delta[1] != 0:
            if self.occupied_in(s, ti.math.ivec3(w[0], v[1], v[2])) or self.occupied_in(s, ti.math.ivec3(v[0], w[1], v[2])):
                out = 2
        return out

    @ti.func
    def entry_face_in(self, s, v, o, d, inv_d, t) -> ti.i32:
        """The face through which the ray from `o` (m) along horizontal `d` enters building voxel `v` of slot
        `s` at time `t` (`march_in`'s hit): among the axes whose entry plane of `v` is reached exactly at `t`
        (the `plane_time` formula), the first in x, y order whose face is exposed (the neighbour the ray
        comes from across it is free and in the field). Returns the face's outward normal as a direction
        index (0 +x, 1 +y, 2 -x, 3 -y), or -1: no exposed entry face (the ray slipped between two covered
        faces at a corner)."""
        face = -1
        for a in ti.static(range(2)):
            if face < 0 and d[a] != 0:
                step = 1 if d[a] > 0 else -1
                entry = v[a] if d[a] > 0 else v[a] + 1
                if plane_time(entry, o[a], inv_d[a]) == t:
                    w = ti.math.ivec3(v[0], v[1], v[2])
                    w[a] -= step
                    if self.inside_in(s, w):
                        if not self.occupied_in(s, w):
                            face = a + (2 if d[a] > 0 else 0)  # the normal points back along -d[a]
        return face

    @ti.func
    def all_miss_in(self, s, start, max_t) -> ti.i32:
        """Whether every ray from the centre of free voxel `start` meets no building within `max_t`
        metres, read from the clearance alone: `march`'s first box face is at least `D - 0.5` metres away
        on each axis (`|1 / d| >= 1` in float32 too), so `march` stops there when `D - 0.5 > max_t`."""
        return ti.cast(self.at(s, start), ti.f32) - 0.5 > max_t

    @ti.func
    def inside(self, v):
        return self.inside_in(0, v)

    @ti.func
    def occupied(self, v):
        return self.occupied_in(0, v)

    @ti.func
    def all_miss(self, start, max_t) -> ti.i32:
        return self.all_miss_in(0, start, max_t)

    @ti.func
    def march(self, start, d, inv_d, max_t):
        """`march_in` slot 0."""
        return self.march_in(0, start, d, inv_d, max_t)

    @ti.func
    def march_in(self, s, start, d, inv_d, max_t):
        """First building voxel along the ray from the centre of voxel `start` of slot `s`'s field in unit
        direction `d`.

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
            if not self.inside_in(s, v):
                break
            c = ti.cast(self.at(s, v), ti.i32)
            if c == 0:
                result_t, hit_v = t, v
                break
            # Leave the free box [v - (c - 1), v + c) through its nearest face.
            t_next = ti.f32(MISS)
            for a in ti.static(range(3)):
                if d[a] > 0:
                    t_next = ti.min(t_next, plane_time(v[a] + c, o[a], inv_d[a]))
                elif d[a] < 0:
                    t_next = ti.min(t_next, plane_time(v[a] - c + 1, o[a], inv_d[a]))
            if t_next > max_t:
                break
            t = t_next
            for a in ti.static(range(3)):
                if d[a] != 0:
                    v[a] = voxel_at(t, o[a], d[a], inv_d[a])
        return result_t, hit_v


@ti.func
def plane_time(plane, o, inv_d) -> ti.f32:
    """Time (m) at which the ray reaches integer plane `plane` on one axis: the one formula for it."""
    return (ti.cast(plane, ti.f32) - o) * inv_d


@ti.func
def voxel_at(t, o, d, inv_d) -> ti.i32:
    """Voxel index on one axis (d != 0) at time `t`, every plane reached by `t` crossed (the tie rule).

    `floor(o + t d)` is off by at most one near a plane; the result is corrected against `plane_time`,
    so it is exactly the unit-step DDA's index whatever the rounding."""
    k = ti.cast(ti.floor(o + t * d), ti.i32)
    step = 1 if d > 0 else -1
    entry = k if d > 0 else k + 1  # the plane through which the ray enters voxel k
    if plane_time(entry + step, o, inv_d) <= t:
        k += step
    elif plane_time(entry, o, inv_d) > t:
        k -= step
    return k
