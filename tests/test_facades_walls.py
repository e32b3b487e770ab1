"""Facade cells along the true walls (`taichi_city.facades` wall cells): identical voxel cells where walls
are on the grid, cell area = facade area at any angle, a face for every cell, and every consumer (planner,
Taichi env against the numpy reference, camera rule) working on turned footprints."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import shapely
import torch
from shapely import affinity
from test_camera_env import first_view
from test_env_parity import assert_same, assert_step_matches, fly_routes

from taichi_city import camera
from taichi_city.camera import in_view
from taichi_city.city import City, city_from_dict, load_city
from taichi_city.config import CameraConfig, EnvConfig
from taichi_city.env import InspectionEnv
from taichi_city.export import facade_points, facade_quads
from taichi_city.facades import FootprintEdges, _fill_segments, build_facade_cells, exposed_faces, segments_of
from taichi_city.planners import PlanInput, lower_bound, plan_route
from taichi_city.reference import ReferenceEnv
from taichi_city.report import wall_instances

ROOT = Path(__file__).resolve().parents[1]
ANGLES = (10.0, 22.5, 30.0, 45.0, 60.0)
L_SHAPE = shapely.Polygon([(-10, -10), (10, -10), (10, 0), (0, 0), (0, 10), (-10, 10)])
COURT = shapely.Polygon([(-10, -10), (10, -10), (10, 10), (-10, 10)], [[(-4, -4), (4, -4), (4, 4), (-4, 4)]])


def turned(poly: shapely.Polygon, angle: float, at: tuple[float, float]) -> dict:
    """A footprint building dict: `poly` (about the origin) turned by `angle` degrees and moved to `at`."""
    p = affinity.translate(affinity.rotate(poly, angle, origin=(0, 0)), *at)
    ring = lambda r: np.round(np.asarray(r.coords)[:-1], 4).tolist()  # noqa: E731
    return {"footprint": ring(p.exterior), "holes": [ring(h) for h in p.interiors]}


def city_of(buildings: list[dict], size=(64, 64, 16), start=(0.5, 0.5, 0.5), yaw: int = 0) -> City:
    return city_from_dict({"name": "walls", "size": list(size), "cell": [1, 2], "start": list(start),
                           "start_yaw_deg": yaw, "buildings": buildings})


def square(angle: float) -> City:
    """The issue's case: a 28 m square footprint, 8 m tall (4 x 28 x 8 m of facade: 448 cells of 1 x 2 m)."""
    return city_of([dict(turned(shapely.box(-14, -14, 14, 14), angle, (32, 32)), height=8)])


def faces_per_cell(city: City) -> np.ndarray:
    """Exposed faces of each cell, through the face lookup (every face must have a cell)."""
    c = city.cells
    cell = np.concatenate([c.slot_cell[c.column_base[v[:, 0], v[:, 1], d] + v[:, 2]]
                           for d, v in enumerate(exposed_faces(city.grid))])
    assert (cell >= 0).all(), "an exposed face without a cell"
    return np.bincount(cell, minlength=c.n)


def assert_faces_on_their_segment(city: City) -> None:
    """Every face of a wall cell is in the cell's row, within half a metre of its segment along the wall
    and of the wall across it (the staircase that stands for it)."""
    c = city.cells
    for d, v in enumerate(exposed_faces(city.grid)):
        cell = c.slot_cell[c.column_base[v[:, 0], v[:, 1], d] + v[:, 2]]
        w = c.is_wall[cell]
        v, cell = v[w], cell[w]
        dx, dy = ((1, 0), (0, 1), (-1, 0), (0, -1))[d]
        off = np.stack([v[:, 0] + 0.5 + 0.5 * dx, v[:, 1] + 0.5 + 0.5 * dy], 1) - c.centre[cell, :2]
        length = np.linalg.norm(c.span[cell, :2], axis=1)
        along = np.abs((off * c.span[cell, :2]).sum(axis=1)) / length
        assert (along <= length / 2 + 0.5 + 1e-5).all(), "a face beyond its cell's segment"
        assert (np.abs((off * c.normal[cell, :2]).sum(axis=1)) <= 0.5 + 1e-5).all(), "a face away from its wall"
        assert (c.row[cell] == v[:, 2] // city.cell[1]).all()


def wall_area(city: City) -> float:
    c = city.cells
    return float((np.hypot(c.span[:, 0], c.span[:, 1]) * c.height).sum())


def assert_same_cells(a, b) -> None:
    for name in ("building", "direction", "plane", "u", "row", "centre", "normal", "first", "count", "column_base",
                 "slot_cell", "edge", "span", "height"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_boxes_and_on_grid_footprints_keep_their_voxel_cells():
    """Where every wall is on the grid, the cells are the voxel-face cells, array for array (the face-only
    path is the code that made every cell before wall cells)."""
    paper = load_city(ROOT / "cities" / "paper60.json")
    assert paper.cells.n == 9600 and not paper.cells.is_wall.any()
    assert_same_cells(paper.cells, build_facade_cells(paper.grid, paper.cell))
    axis = city_of([{"footprint": [[4, 4], [20, 4], [20, 12], [12, 12], [12, 20], [4, 20]], "height": 7},
                    {"footprint": [[26, 4], [40, 4], [40, 18], [26, 18]], "height": 6, "bottom": 1,
                     "holes": [[[30, 8], [36, 8], [36, 14], [30, 14]]]},
                    {"footprint": [[20, 30], [30, 30], [30, 36], [20, 36]], "height": 9},  # terraced: touching
                    {"footprint": [[30, 30], [38, 30], [38, 36], [30, 36]], "height": 5},
                    {"min": [50, 50, 0], "max": [56, 58, 4]}])
    assert_same_cells(axis.cells, build_facade_cells(axis.grid, axis.cell))
    assert axis.cells.n == faces_per_cell(axis).size and not axis.cells.is_wall.any()


@pytest.mark.parametrize("angle", (0.0,) + ANGLES)
def test_turned_square_cells_measure_its_facade(angle):
    city = square(angle)
    c = city.cells
    n = faces_per_cell(city)
    assert c.n == 448 and n.min() >= 1, "4 walls x 28 segments x 4 rows, each with a face to inspect"
    if angle == 0.0:
        assert not c.is_wall.any()
        return
    assert c.is_wall.all() and wall_area(city) == pytest.approx(4 * 28 * 8, rel=1e-5)
    poly = shapely.Polygon(city.buildings[0].footprint.outer)
    xy = shapely.points(c.centre[:, :2].astype(np.float64))
    assert shapely.distance(poly.exterior, xy).max() < 1e-4, "centres on the real wall"
    np.testing.assert_allclose(np.linalg.norm(c.normal, axis=1), 1.0, rtol=1e-6)
    out = shapely.points((c.centre[:, :2] + 0.2 * c.normal[:, :2]).astype(np.float64))
    assert not shapely.contains(poly, out).any(), "normals point out of the building"
    assert set(np.unique(c.row)) == {0, 1, 2, 3} and np.allclose(c.height, 2.0)
    heading = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])[c.direction]
    assert ((heading * c.normal[:, :2]).sum(axis=1) >= np.cos(np.radians(45)) - 1e-6).all()


@pytest.mark.parametrize("angle", (7.0,) + ANGLES + (83.0,))
@pytest.mark.parametrize("shape", ["L", "courtyard"])
def test_turned_l_and_courtyard_get_every_segment(angle, shape):
    """Concave corners and a hole: every segment of every edge and row is a cell with a face (odd height:
    the top row is one layer), the area is the walls' area, and faces stay on their cell's segment."""
    poly = L_SHAPE if shape == "L" else COURT
    city = city_of([dict(turned(poly, angle, (24, 24)), height=7)], size=(48, 48, 12))
    c = city.cells
    edges = FootprintEdges.of(city.buildings[0].footprint)
    assert c.n == int(segments_of(edges.length, 1).sum()) * 4 and faces_per_cell(city).min() >= 1
    assert wall_area(city) == pytest.approx(edges.length.sum() * 7, rel=1e-5)
    assert sorted(set(c.edge.tolist())) == list(range(len(edges.length)))
    assert_faces_on_their_segment(city)


def test_handing_faces_along_fills_every_touched_segment():
    """Natural segments [0, 0, 2, 2] over three touched segments: the third column steps back into segment 1."""
    group, g_off, g_seg = np.zeros(4, np.int64), np.zeros(1, np.int64), np.array([3])
    t, column, k = np.array([0.2, 0.3, 2.5, 2.6]), np.arange(4), np.zeros(4, np.int64)
    out = _fill_segments(group, g_off, g_seg, t, column, k, np.array([0, 0, 2, 2]), np.ones(3, bool))
    assert out.tolist() == [0, 0, 1, 2]
    # the two layers of one column stay together when there are columns enough
    t2, col2, k2 = np.repeat([0.2, 0.3, 2.5], 2), np.repeat([0, 1, 2], 2), np.tile([0, 1], 3)
    out = _fill_segments(np.zeros(6, np.int64), g_off, g_seg, t2, col2, k2, np.repeat([0, 0, 2], 2), np.ones(3, bool))
    assert out.tolist() == [0, 0, 1, 1, 2, 2]


@pytest.mark.parametrize("path", sorted((ROOT / "cities" / "geojson").glob("*.json")), ids=lambda p: p.stem)
def test_imported_cities_every_cell_has_a_face(path):
    city = load_city(path)
    c = city.cells
    n = faces_per_cell(city)
    assert n.min() >= 1 and c.is_wall.any()
    wall = c.is_wall
    assert (c.plane[wall] == -1).all() and (c.height[wall] > 0).all() and (c.height[wall] <= city.cell[1]).all()
    assert_faces_on_their_segment(city)


def test_sweep_covers_a_turned_city_and_the_bound_holds():
    city = city_of([dict(turned(shapely.box(-7, -5, 7, 5), 30.0, (14, 14)), height=6),
                    dict(turned(affinity.scale(L_SHAPE, 0.5, 0.5), 60.0, (34, 30)), height=5),
                    {"min": [4, 34, 0], "max": [9, 40, 4]}], size=(46, 46, 10))
    assert city.cells.is_wall.sum() > 0 and (~city.cells.is_wall).sum() > 0
    inp = PlanInput.build(city)
    assert_same_cells(inp.cells, city.cells)
    plan = plan_route(city, "2opt", inp=inp)
    assert plan.coverage == 1.0 and not plan.unreachable
    assert lower_bound(inp).total_m <= plan.path_length_m


TURNED = dict(buildings=[dict(turned(shapely.box(-3, -2, 3, 2), 30.0, (7, 7)), height=4),
                         dict(turned(affinity.scale(L_SHAPE, 0.3, 0.3), 60.0, (17, 15)), height=3),
                         {"min": [3, 15, 0], "max": [5, 18, 2]}], size=(24, 22, 6), start=(7.5, 2.5, 1.5), yaw=90)
"""A turned box, a turned L (odd heights: one-layer top rows) and a box; its 2-opt route is 209 steps."""


def test_env_matches_reference_on_turned_footprints():
    """Random walks and planner routes with detours, the paper rule, step by step (test_env_parity's checks)."""
    city = city_of(**TURNED)
    assert city.cells.is_wall.any()
    cfg = EnvConfig(max_steps=300, ray_azimuths_deg=(-45.0, 0.0, 45.0), ray_elevations_deg=(0.0,))
    fast, ref = InspectionEnv(city, 4, cfg), ReferenceEnv(city, 4, cfg)
    np.testing.assert_array_equal(fast.index.normal.to_numpy()[:city.cells.n], city.cells.normal)
    assert_same(0, "obs", fast.outputs.obs.numpy(), ref.reset())
    rng = np.random.default_rng(0)
    p = np.array([0.25, 0.1, 0.1, 0.1, 0.08, 0.07, 0.15, 0.15])
    inspected = 0
    for step in range(100):
        actions = rng.choice(8, size=4, p=p).astype(np.int32)
        out, want = fast.step(torch.from_numpy(actions)), ref.step(actions)
        assert_step_matches(step, out, want)
        inspected += int((want["cell"] >= 0).sum())
    assert inspected > 10
    (c,) = fly_routes(city, cfg, [plan_route(city, "2opt").order], n_envs=3, n_steps=260)
    assert c["inspections"] > 150 and c["successes"] >= 1 and c["next_building"] >= 2, c


def test_camera_sees_a_turned_wall_and_matches_the_reference(monkeypatch):
    """A pose about 4 m in front of a wall turned 30 degrees sees every cell inside its frustum, range and
    incidence (true normals; its own staircase occludes nothing: with the voxel-plane tolerance it would
    hide some), and the camera env keeps parity with the reference on turned footprints."""
    wall = dict(turned(shapely.box(-1, -6, 1, 6), 30.0, (10, 9)), height=6)
    spec = {"name": "turned_wall", "size": [20, 20, 8], "cell": [1, 2], "start": [5.5, 7.5, 2.5], "buildings": [wall]}
    city = city_from_dict(spec)
    cfg = EnvConfig(inspection="camera")
    seen, _ = first_view(cfg, spec)  # facing +y, then +x again
    c = city.cells
    p = np.array(spec["start"], np.float32)
    view = [in_view(cfg.camera, c.centre, c.normal, p, yaw) for yaw in (1, 0)]
    want = set(np.flatnonzero(view[0] | view[1]))
    assert len(seen) >= 6 and seen == want
    monkeypatch.setattr(camera, "WALL_OCCLUSION_TOL_M", camera.OCCLUSION_TOL_M)
    ref = ReferenceEnv(city, 1, cfg)
    assert len(ref._camera_cells(ref.state[0])) < len(in_view(cfg.camera, c.centre, c.normal, p, 0).nonzero()[0])
    monkeypatch.undo()
    wide = EnvConfig(inspection="camera", one_building=False, max_steps=200,
                     camera=CameraConfig(hfov_deg=100.0, min_range_m=1.0, max_range_m=8.0, max_incidence_deg=45.0,
                                         required_gsd_mm=None))
    (counts,) = fly_routes(city_of(**TURNED), wide, [None], n_envs=2, n_steps=100)
    assert counts["inspections"] > 20, counts


def test_bench_walls_tool_smoke():
    """tools/bench_walls.py at its smallest: the aligned and the 45 degree square, both kinds of cells, 4 and 8
    headings (as a user runs it)."""
    out = subprocess.run([sys.executable, str(ROOT / "tools" / "bench_walls.py"), "--angles", "0", "45", "--cities"],
                         capture_output=True, text=True, timeout=120, check=True).stdout
    rows = [[c.strip() for c in line.split("|")] for line in out.splitlines() if line.startswith("| square_45deg")]
    assert [(r[2], r[3], r[4], r[5]) for r in rows] == [("voxel", "4", "loops", "608"), ("wall", "4", "loops", "448"),
                                                  ("voxel", "8", "loops", "608"), ("wall", "8", "loops", "448")]
    ratio = {(r[2], r[3]): float(r[-2]) for r in rows}
    assert ratio["wall", "8"] <= 1.05 < ratio["wall", "4"]  # diagonal legs along the turned walls


def test_export_samples_and_the_report_draws_wall_cells():
    """coverage.ply points and picture quads lie on the true wall (8 points per 1 x 2 m cell at 2 per
    metre); the report's axis-aligned quads are the cell's voxel faces, each facing its own way."""
    city = square(30.0)
    c = city.cells
    points, point_cell = facade_points(city.grid, c, 2)
    assert (np.bincount(point_cell, minlength=c.n) == 8).all()
    ring = shapely.Polygon(city.buildings[0].footprint.outer).exterior
    assert shapely.distance(ring, shapely.points(points[:, :2].astype(np.float64))).max() < 1e-4
    tris, tri_cell = facade_quads(city.grid, c)
    assert len(tris) == 2 * c.n and (np.bincount(tri_cell) == 2).all()
    walls = wall_instances(city.grid, c)
    assert (walls["shape"][:, :2] == 1).all(), "no wall cell drawn as one rectangle of voxel faces"
    got = sorted(zip(*walls["base"].astype(int).T, walls["shape"][:, 2].astype(int), walls["cell"].astype(int)))
    want = []
    for d, v in enumerate(exposed_faces(city.grid)):
        cell = c.slot_cell[c.column_base[v[:, 0], v[:, 1], d] + v[:, 2]]
        plane = v + [[d == 0, d == 1, 0]]
        want += [(x, y, z, d, int(n)) for (x, y, z), n in zip(plane.tolist(), cell)]
    assert got == sorted(want)
