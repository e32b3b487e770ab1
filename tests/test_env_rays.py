"""The ray marcher's tie rule (rays through exact voxel edges and corners) and boundary cases, in the
Taichi march and the numpy reference's DDA, against hand-computed answers and against each other."""

import math

import numpy as np
import pytest
import taichi as ti
from helpers import random_city

from taichi_city.city import EMPTY
from taichi_city.config import EnvConfig, inverse_directions, ray_directions
from taichi_city.rays import MISS, VoxelGrid
from taichi_city.reference import march as reference_march

S2 = np.float32(math.sqrt(0.5))  # 45 degrees in the xy plane: the ray crosses a corner at every voxel
S3 = np.float32(math.sqrt(1 / 3))  # the space diagonal: three planes at once


@ti.kernel
def _march_all(g: ti.template(), starts: ti.types.ndarray(), dirs: ti.types.ndarray(), max_t: ti.f32,
               t_out: ti.types.ndarray(), v_out: ti.types.ndarray()):
    for n in range(starts.shape[0]):
        start = ti.math.ivec3(starts[n, 0], starts[n, 1], starts[n, 2])
        d = ti.math.vec3(dirs[n, 0], dirs[n, 1], dirs[n, 2])
        inv = ti.math.vec3(dirs[n, 3], dirs[n, 4], dirs[n, 5])
        t, v = g.march(start, d, inv, max_t)
        t_out[n] = t
        for a in ti.static(range(3)):
            v_out[n, a] = v[a]


def taichi_march(grid: np.ndarray, starts, dirs, max_t: float):
    """(t or inf, voxel or None) per (start, direction) pair, from the Taichi march."""
    starts = np.asarray(starts, np.int32).reshape(-1, 3)
    d = np.asarray(dirs, np.float32).reshape(-1, 3)
    t = np.zeros(len(starts), np.float32)
    v = np.zeros((len(starts), 3), np.int32)
    _march_all(VoxelGrid(grid), starts, np.concatenate([d, inverse_directions(d)], axis=1), max_t, t, v)
    return [(float("inf"), None) if t[n] >= MISS else (float(t[n]), v[n]) for n in range(len(t))]


def both(grid, start, d, max_t=20.0):
    """The hit from both marchers, after checking that they agree exactly."""
    (fast,) = taichi_march(grid, [start], [d], max_t)
    ref = reference_march(grid, np.array(start), np.asarray(d, np.float32), max_t)
    assert fast[0] == ref[0], f"t: taichi {fast[0]} vs reference {ref[0]}"
    assert (fast[1] is None) == (ref[1] is None) and (fast[1] is None or (fast[1] == ref[1]).all())
    return ref


def grid_with(size, *voxels):
    grid = np.full(size, EMPTY, np.int16)
    for v in voxels:
        grid[v] = 0
    return grid


# Mirror images of one xy layout, so every sign of the diagonal is checked.
SIGNS = [(1, 1), (-1, 1), (1, -1), (-1, -1)]


def mirror(size, sx, sy, v):
    return (v[0] if sx > 0 else size[0] - 1 - v[0], v[1] if sy > 0 else size[1] - 1 - v[1], *v[2:])


@pytest.mark.parametrize("sx, sy", SIGNS)
def test_a_45_degree_ray_passes_between_two_side_neighbours(sx, sy):
    size = (8, 8, 3)
    m = lambda v: mirror(size, sx, sy, v)  # noqa: E731
    d = (sx * S2, sy * S2, 0)
    grid = grid_with(size, m((2, 1, 1)), m((1, 2, 1)), m((4, 4, 1)))
    t, v = both(grid, m((1, 1, 1)), d)
    assert t == pytest.approx(2.5 * math.sqrt(2), rel=1e-6) and tuple(v) == m((4, 4, 1))
    # One side neighbour alone is touched at its corner only: no hit at all.
    assert both(grid_with(size, m((2, 1, 1))), m((1, 1, 1)), d) == (float("inf"), None)
    # The diagonal voxel itself is entered through the corner.
    t, v = both(grid_with(size, m((2, 2, 1))), m((1, 1, 1)), d)
    assert t == pytest.approx(0.5 * math.sqrt(2), rel=1e-6) and tuple(v) == m((2, 2, 1))


def test_a_space_diagonal_ray_crosses_three_planes_at_once():
    size = (8, 8, 8)
    sides = [(2, 1, 1), (1, 2, 1), (1, 1, 2), (2, 2, 1), (2, 1, 2), (1, 2, 2)]
    grid = grid_with(size, *sides, (4, 4, 4))
    t, v = both(grid, (1, 1, 1), (S3, S3, S3))
    assert t == pytest.approx(2.5 * math.sqrt(3), rel=1e-6) and tuple(v) == (4, 4, 4)
    t, v = both(grid_with(size, (2, 2, 2)), (1, 1, 1), (S3, S3, S3))
    assert t == pytest.approx(0.5 * math.sqrt(3), rel=1e-6) and tuple(v) == (2, 2, 2)


@pytest.mark.parametrize("sx, sy", SIGNS)
def test_far_corners_in_open_space_follow_the_same_rule(sx, sy):
    """Far from buildings the Taichi march jumps many voxels at once; it must land exactly as the DDA."""
    size = (40, 40, 3)
    m = lambda v: mirror(size, sx, sy, v)  # noqa: E731
    d = (sx * S2, sy * S2, 0)
    grid = grid_with(size, m((20, 19, 1)), m((19, 20, 1)), m((27, 26, 1)), m((30, 30, 1)))
    t, v = both(grid, m((0, 0, 1)), d, max_t=50.0)
    assert t == pytest.approx(29.5 * math.sqrt(2), rel=1e-6) and tuple(v) == m((30, 30, 1))
    assert both(grid, m((0, 0, 1)), d, max_t=29.5 * math.sqrt(2) * 0.999) == (float("inf"), None)


@pytest.mark.parametrize("d, wall, t_hit", [
    ((1, 0, 0), (4, 1, 1), 2.5), ((-1, 0, 0), (0, 1, 1), 0.5), ((0, 1, 0), (1, 5, 1), 3.5),
    ((0, -1, 0), (1, 0, 1), 0.5), ((0, 0, 1), (1, 1, 2), 0.5), ((0, 0, -1), (1, 1, 0), 0.5),
])
def test_axis_aligned_rays_hit_at_exact_plane_distances(d, wall, t_hit):
    grid = grid_with((8, 8, 3), wall)
    t, v = both(grid, (1, 1, 1), d)
    assert t == t_hit and tuple(v) == wall
    assert both(grid, (1, 1, 1), d, max_t=t_hit)[0] == t_hit  # a hit exactly at the range counts
    assert both(grid, (1, 1, 1), d, max_t=np.nextafter(np.float32(t_hit), np.float32(0)))[0] == float("inf")
    assert both(grid_with((8, 8, 3)), (1, 1, 1), d) == (float("inf"), None)  # leaves the field


def tie_heavy_directions() -> np.ndarray:
    """Unit directions whose plane crossings coincide often: 45 degrees, the space diagonal, 1:3 slopes."""
    raw = []
    for x, y, z in [(1, 1, 0), (1, 1, 1), (1, 3, 0), (3, 1, 1), (1, 0, 1), (2, 2, 1), (1, 0, 0), (0, 0, 1)]:
        for sx in (1, -1):
            for sy in (1, -1):
                for sz in (1, -1):
                    raw.append((sx * x, sy * y, sz * z))
    d = np.unique(np.array(raw, np.float64), axis=0)
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


@pytest.mark.parametrize("seed", range(3))
def test_both_marchers_agree_on_random_cities_with_tie_heavy_rays(seed):
    city = random_city(seed, size=(22, 20, 8), n_buildings=8)
    grid = city.grid
    rng = np.random.default_rng(seed)
    free = np.argwhere(grid[:, :, :4] == EMPTY)  # low, among the buildings
    starts = free[rng.choice(len(free), 60, replace=False)]
    cfg = EnvConfig(ray_azimuths_deg=(-45.0, 0.0, 45.0, 135.0), ray_elevations_deg=(-35.26438968975, 0.0, 45.0))
    dirs = np.concatenate([tie_heavy_directions(), ray_directions(cfg).reshape(-1, 3)])
    pairs = [(s, d) for s in starts for d in dirs]
    fast = taichi_march(grid, [s for s, _ in pairs], [d for _, d in pairs], 20.0)
    hits = 0
    for (s, d), (t, v) in zip(pairs, fast):
        want_t, want_v = reference_march(grid, s, d, 20.0)
        assert t == want_t, f"start {s}, direction {d}: taichi {t} vs reference {want_t}"
        assert (v is None and want_v is None) or (v == want_v).all()
        hits += want_v is not None
    assert hits > len(pairs) // 10, "the rays must meet buildings"
