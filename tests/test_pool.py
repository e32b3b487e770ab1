"""City pool packing: every slot's voxels, facade cells, face lookup and start read back exactly, through
the flat index formulas the env uses, and a swap leaves the other slots untouched."""

import numpy as np
import pytest
from helpers import random_city

from taichi_city.city import EMPTY, city_from_dict, load_city
from taichi_city.citydist import CityDistribution
from taichi_city.facades import DIRECTIONS
from taichi_city.pool import CityArrays, CityPool, PoolCapacity, PoolError, start_choice
from taichi_city.rays import clearance_grid


def footprint_city():
    """Touching footprint houses of two heights and a turned block: faces off the box path."""
    return city_from_dict({
        "name": "footprints", "size": [30, 26, 12], "cell": [1, 2], "start": [27.5, 2.5, 3.5], "start_yaw_deg": 180,
        "buildings": [
            {"footprint": [[2, 2], [6, 2], [6, 8], [2, 8]], "height": 5},
            {"footprint": [[6, 2], [9, 2], [9, 8], [6, 8]], "height": 8},
            {"footprint": [[15, 10], [22, 13], [19, 20], [12, 17]], "height": 7},
        ]})


@pytest.fixture(scope="module")
def cities():
    drawn = CityDistribution(difficulty=0.15, max_field=(96, 96, 32)).draw_many(range(3))
    return [random_city(1, n_buildings=4), footprint_city(), load_city("cities/curriculum/01_1_building.json"), *drawn]


def check_slot(pool: CityPool, slot: int, city) -> None:
    """Every array of `city` against the pool's slot, read through the env's flat index formulas."""
    sx, sy, sz = city.size
    assert tuple(pool.size[slot]) == city.size
    assert tuple(pool.start[slot]) == city.start_pose
    cells = city.cells
    assert pool.n_cells[slot] == cells.n and pool.n_buildings[slot] == cells.n_buildings
    # voxels: occupancy and clearance at every voxel
    i, j, k = np.meshgrid(np.arange(sx), np.arange(sy), np.arange(sz), indexing="ij")
    flat = pool.voxel_offset[slot] + (i * sy + j) * sz + k
    clearance = pool.clearance[flat]
    np.testing.assert_array_equal(clearance == 0, city.grid != EMPTY)
    np.testing.assert_array_equal(clearance, clearance_grid(city.grid))
    # cells, per cell and per building
    c = pool.cell_offset[slot] + np.arange(cells.n)
    np.testing.assert_array_equal(pool.cell_centre[c], cells.centre)
    np.testing.assert_array_equal(pool.cell_building[c], cells.building)
    np.testing.assert_array_equal(pool.cell_row[c], cells.row)
    np.testing.assert_array_equal(pool.cell_direction[c], cells.direction)
    b = pool.building_offset[slot] + np.arange(cells.n_buildings)
    np.testing.assert_array_equal(pool.building_first[b], cells.first)
    np.testing.assert_array_equal(pool.building_count[b], cells.count)
    # face lookup: every (voxel, direction) of the field gives the city's cell or -1
    for d in range(4):
        base = pool.column_base[pool.column_offset[slot] + (i[:, :, 0] * sy + j[:, :, 0]) * 4 + d]
        np.testing.assert_array_equal(base, cells.column_base[:, :, d])
        has = base >= 0
        got = np.full((sx, sy, sz), -1, np.int32)
        idx = pool.face_offset[slot] + base[has][:, None] + np.arange(sz)[None]
        ok = base[has][:, None] + np.arange(sz)[None] < pool.n_face_slots[slot]
        got[has] = np.where(ok, pool.slot_cell[np.where(ok, idx, 0)], -1)
        want = np.full((sx, sy, sz), -1, np.int32)
        want[has] = np.where(ok, cells.slot_cell[np.where(ok, base[has][:, None] + np.arange(sz)[None], 0)], -1)
        np.testing.assert_array_equal(got, want)
        # and every exposed face's cell is found (the lookup is complete)
        occupied = city.grid != EMPTY
        di, dj = DIRECTIONS[d]
        fi, fj, fk = np.nonzero(occupied)
        ni, nj = fi + di, fj + dj
        inside = (ni >= 0) & (ni < sx) & (nj >= 0) & (nj < sy)
        exposed = np.zeros_like(fi, bool)
        exposed[inside] = ~occupied[ni[inside], nj[inside], fk[inside]]
        assert (got[fi[exposed], fj[exposed], fk[exposed]] >= 0).all()
    building, target, _ = start_choice(cells.centre, cells.building, cells.first, cells.count, city.start_voxel)
    assert (pool.start_building[slot], pool.start_target[slot]) == (building, target)


def test_every_city_reads_back_exactly(cities):
    pool = CityPool.of(cities)
    assert pool.capacity.slots == len(cities)
    for slot, city in enumerate(cities):
        check_slot(pool, slot, city)
        back = pool.city_arrays(slot)
        want = CityArrays.from_city(city)
        for name in ("clearance", "column_base", "slot_cell", "cell_centre", "cell_building", "cell_row",
                     "cell_direction", "building_first", "building_count"):
            np.testing.assert_array_equal(getattr(back, name), getattr(want, name), err_msg=f"{city.name}: {name}")
        assert (back.size, back.start, back.name) == (want.size, want.start, want.name)


def test_swap_rewrites_one_slot_only(cities):
    arrays = [CityArrays.from_city(c) for c in cities]
    pool = CityPool(PoolCapacity.fitting(arrays, slots=3))
    largest = max(range(len(cities)), key=lambda n: arrays[n].need()["voxels"])
    smallest = min(range(len(cities)), key=lambda n: arrays[n].need()["voxels"])
    pool.put(0, arrays[0])
    pool.put(1, arrays[largest])
    pool.put(2, arrays[2])
    before = {name: getattr(pool, name).copy() for name in ("clearance", "slot_cell", "cell_centre")}
    pool.put(1, arrays[smallest])  # a smaller city where a larger one was
    check_slot(pool, 0, cities[0])
    check_slot(pool, 1, cities[smallest])
    check_slot(pool, 2, cities[2])
    for name, old in before.items():  # slots 0 and 2 are byte for byte what they were
        new = getattr(pool, name)
        for s in (0, 2):
            per = len(new) // 3
            np.testing.assert_array_equal(new[s * per:(s + 1) * per], old[s * per:(s + 1) * per])
    # what the larger city left beyond the smaller one reads as empty: buildings, no faces, no cells
    per = len(pool.clearance) // 3
    n = arrays[smallest].need()["voxels"]
    assert (pool.clearance[per + n:2 * per] == 0).all()
    face = len(pool.slot_cell) // 3
    assert (pool.slot_cell[face + pool.n_face_slots[1]:2 * face] == -1).all()


def test_capacity_refusals(cities):
    small = PoolCapacity(slots=2, voxels=10, columns=4, face_slots=4, cells=2, buildings=1)
    pool = CityPool(small)
    with pytest.raises(PoolError, match=r"needs [\d,]+ voxels, more than the pool's 10 per slot"):
        pool.put(0, cities[0])
    with pytest.raises(PoolError, match="slot 2 is outside the pool's 2 slots"):
        pool.put(2, cities[0])
    with pytest.raises(PoolError, match="cells must be a whole number >= 1"):
        PoolCapacity(slots=1, voxels=1, columns=1, face_slots=1, cells=0, buildings=1)


def test_start_choice_with_an_order():
    city = random_city(4, n_buildings=4)
    cells = city.cells
    order = list(reversed(range(cells.n_buildings)))
    building, target, pos = start_choice(cells.centre, cells.building, cells.first, cells.count, city.start_voxel,
                                         order)
    first = next(b for b in order if cells.count[b] > 0)
    assert (building, pos) == (first, order.index(first))
    assert cells.building[target] == first
    p = np.array(city.start_voxel) + 0.5
    d2 = ((cells.centre - p) ** 2).sum(axis=1)
    mine = np.flatnonzero(cells.building == first)
    assert d2[target] == d2[mine].min()


def test_capacity_for_a_distribution_holds_its_draws():
    dist = CityDistribution(difficulty=0.3, max_field=(80, 80, 32))
    cap = PoolCapacity.for_distribution(dist, slots=2, sample=8)
    assert (cap.voxels, cap.columns) == (80 * 80 * 32, 80 * 80)
    pool = CityPool(cap)
    fitted = 0
    for s in range(12):  # the training stream's seeds, not the sample's
        try:
            pool.put(s % 2, dist.draw(s))
            fitted += 1
        except PoolError as e:
            assert "more than the pool's" in str(e)
    assert fitted >= 10
