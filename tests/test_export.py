"""Export: PLY files read back with Open3D, pictures, bad input, the CLI as a user runs it."""

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from taichi_city.city import city_from_dict
from taichi_city.export import (
    INSPECTED_RGB,
    MISSED_RGB,
    ExportError,
    cell_colours,
    export_coverage,
    facade_points,
    facade_quads,
    replay_route_file,
)
from taichi_city.facades import build_facade_cells, exposed_faces
from taichi_city.routes import RouteError, write_route_csv

ROOT = Path(__file__).resolve().parents[1]
CLI = ROOT / "tools" / "export_coverage.py"

CITY = {
    "name": "two_boxes", "size": [20, 20, 10], "cell": [1, 2], "start": [0.5, 0.5, 0.5],
    "buildings": [{"min": [5, 5, 0], "max": [9, 8, 4]}, {"min": [12, 11, 0], "max": [15, 14, 6]}],
}


def south_wall_poses():
    """Climb to k = 1, go to 2.5 m south of building 0, face north and strafe along its south wall."""
    poses = [(0, 0, 0, 0), (0, 0, 1, 0), (0, 1, 1, 0), (0, 2, 1, 0)]
    poses += [(i, 2, 1, 0) for i in range(1, 5)]
    poses.append((4, 2, 1, 1))
    poses += [(i, 2, 1, 1) for i in range(5, 10)]
    return np.array(poses)


@pytest.fixture(scope="module")
def city_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("city")
    path = d / "two_boxes.json"
    path.write_text(json.dumps(CITY))
    write_route_csv(d / "route.csv", south_wall_poses())
    return path


@pytest.fixture(scope="module")
def replayed(city_file):
    city = city_from_dict(CITY)
    poses, replay, env = replay_route_file(city, city_file.parent / "route.csv")
    return city, poses, replay, env


def test_replay_sees_the_south_wall_cells(replayed):
    city, poses, replay, env = replayed
    c = env.cells
    expected = (c.building == 0) & (c.direction == 3) & (c.row == 0)
    assert expected.sum() == 4
    np.testing.assert_array_equal(replay.inspected, expected)
    assert (replay.inspected_step[expected] > 0).all()


def test_coverage_ply_points_colours_and_attributes(replayed, tmp_path):
    city, poses, replay, env = replayed
    s = 3
    summary = export_coverage(tmp_path, city, replay.inspected, poses, cells=env.cells,
                              inspected_step=replay.inspected_step, points_per_m=s, renderer="none")
    cells = env.cells
    n_faces = sum(len(f) for f in exposed_faces(city.voxelize()))
    pc = o3d.t.io.read_point_cloud(str(tmp_path / "coverage.ply"))
    assert len(pc.point.positions) == n_faces * s * s
    assert len(o3d.io.read_point_cloud(str(tmp_path / "coverage.ply")).points) == n_faces * s * s
    cell = pc.point.cell.numpy().ravel()
    assert np.array_equal(np.bincount(cell, minlength=cells.n) > 0, np.ones(cells.n, bool))
    np.testing.assert_array_equal(pc.point.building.numpy().ravel(), cells.building[cell])
    np.testing.assert_array_equal(pc.point.inspected_step.numpy().ravel(), replay.inspected_step[cell])
    rgb = pc.point.colors.numpy()
    np.testing.assert_array_equal(rgb, cell_colours(cells, replay.inspected)[cell])
    green = rgb[:, 1] > rgb[:, 0]
    np.testing.assert_array_equal(green, replay.inspected[cell])
    assert {tuple(v) for v in rgb[green]} <= {tuple(INSPECTED_RGB), tuple(np.round(INSPECTED_RGB * 0.8))}
    assert tuple(MISSED_RGB) in {tuple(v) for v in rgb[~green]}
    # Points lie on their cell's wall: on the plane of the face, within the cell's column and row.
    pts = pc.point.positions.numpy()
    one = cell == int(np.flatnonzero(replay.inspected)[0])
    assert np.allclose(pts[one, 1], 5.0) and pts[one, 2].min() > 0 and pts[one, 2].max() < 2

    ls = o3d.io.read_line_set(str(tmp_path / "route.ply"))
    assert len(ls.points) == len(poses)
    assert len(ls.lines) == len(poses) - 1
    np.testing.assert_allclose(np.asarray(ls.points), poses[:, :3] + 0.5)
    colours = np.asarray(ls.colors)
    assert len(colours) == len(poses) - 1 and not np.allclose(colours[0], colours[-1])

    data = json.loads((tmp_path / "coverage.json").read_text())
    assert data["cells"] == cells.n and data["inspected"] == 4
    assert data["buildings"][0] == {"building": 0, "cells": int(cells.count[0]), "inspected": 4,
                                    "coverage": round(4 / cells.count[0], 6)}
    assert data["path_length_m"] == summary.path_length_m == 12
    lines = (tmp_path / "coverage_cells.csv").read_text().splitlines()
    assert len(lines) == cells.n + 1


def test_picture_quads_cover_the_same_faces_as_the_points():
    city = city_from_dict(CITY)
    grid = city.voxelize()
    cells = build_facade_cells(grid, city.cell)
    points, point_cell = facade_points(grid, cells, 2)
    walls, wall_cell = facade_quads(grid, cells)
    for cell_ids, xyz in ((point_cell, points), (np.repeat(wall_cell, 3), walls.reshape(-1, 3))):
        count = np.bincount(cell_ids, minlength=cells.n)
        centre = np.stack([np.bincount(cell_ids, xyz[:, a], cells.n) for a in range(3)], 1) / count[:, None]
        np.testing.assert_allclose(centre, cells.centre, atol=1e-5)


def _not_blank(path, size):
    from PIL import Image

    img = np.asarray(Image.open(path).convert("RGB"))
    assert img.shape == (size[1], size[0], 3)
    background = (img > 245).all(axis=2)
    assert (~background).mean() > 0.01
    return img


def test_open3d_pictures_have_the_size_and_show_both_colours(replayed, tmp_path):
    city, poses, replay, env = replayed
    size = (320, 200)
    summary = export_coverage(tmp_path, city, replay.inspected, poses, cells=env.cells, image_size=size,
                              renderer="auto")
    if summary.renderer != "open3d":
        pytest.skip("no Open3D offscreen renderer on this machine")
    img = _not_blank(tmp_path / "coverage.png", size)
    _not_blank(tmp_path / "coverage_top.png", size)
    r, g, b = (img[..., i].astype(int) for i in range(3))
    assert ((r > 150) & (g < 90)).any(), "missed (red) cells are visible"
    assert ((g > 130) & (r < 90)).any(), "inspected (green) cells are visible"


def test_fallback_to_matplotlib_says_so(replayed, tmp_path, monkeypatch):
    import taichi_city.export as export

    city, poses, replay, env = replayed
    monkeypatch.setattr(export, "_render_open3d", lambda *a: "no device")
    said = []
    summary = export_coverage(tmp_path, city, replay.inspected, poses, cells=env.cells,
                              image_size=(300, 180), log=said.append)
    assert summary.renderer == "matplotlib"
    assert len(said) == 1 and "no device" in said[0] and "matplotlib" in said[0]
    _not_blank(tmp_path / "coverage.png", (300, 180))
    _not_blank(tmp_path / "coverage_top.png", (300, 180))


def test_open3d_asked_for_and_failing_is_an_export_error(replayed, tmp_path, monkeypatch):
    import taichi_city.export as export

    city, poses, replay, env = replayed
    monkeypatch.setattr(export, "_render_open3d", lambda *a: "no device")
    with pytest.raises(ExportError, match="Open3D offscreen rendering failed: no device"):
        export_coverage(tmp_path, city, replay.inspected, poses, cells=env.cells, image_size=(64, 48),
                        renderer="open3d")


def test_flags_or_poses_of_another_city_are_refused(replayed, tmp_path):
    city, poses, replay, env = replayed
    with pytest.raises(ExportError, match="another city"):
        export_coverage(tmp_path, city, np.zeros(env.cells.n + 3, bool), renderer="none")
    with pytest.raises(ExportError, match="outside the field"):
        export_coverage(tmp_path, city, replay.inspected, np.array([[0, 0, 0, 0], [0, 0, 30, 0]]),
                        renderer="none")


@pytest.mark.parametrize(
    "text, message",
    [
        ("step,x,y,yaw_deg\n0,0.5,0.5,0\n", "line 1: missing column"),
        ("step,x,y,z,yaw_deg\n0,0.5,0.5,0.5,0\n1,0.5,abc,1.5,0\n", "line 3: non-numeric"),
        ("step,x,y,z,yaw_deg\n0,0.5,0.5,0.5,0\n1,-0.5,0.5,0.5,0\n", "line 3: .* outside the field"),
    ],
)
def test_bad_routes_name_the_line(text, message, tmp_path):
    city = city_from_dict(CITY)
    path = tmp_path / "route.csv"
    path.write_text(text)
    with pytest.raises(RouteError, match=message):
        replay_route_file(city, path)


def test_route_for_another_city_is_reported(tmp_path):
    other = dict(CITY, buildings=[{"min": [1, 3, 0], "max": [4, 6, 4]}])
    city = city_from_dict(other)
    path = tmp_path / "route.csv"
    poses = [(0, 0, 0, 0), (0, 0, 1, 0), (1, 0, 1, 0), (1, 1, 1, 0), (1, 2, 1, 0), (1, 3, 1, 0)]
    write_route_csv(path, np.array(poses))
    with pytest.raises(RouteError, match=r"line 7: .*inside building 0.*another city"):
        replay_route_file(city, path)


def test_export_of_a_300_building_district_in_seconds(tmp_path):
    buildings = [{"min": [2 + 14 * a, 2 + 14 * b, 0], "max": [12 + 14 * a, 12 + 14 * b, 8 + (a + b) % 5]}
                 for a in range(20) for b in range(15)]
    city = city_from_dict({"name": "district300", "size": [284, 214, 16], "cell": [1, 2],
                           "start": [0.5, 0.5, 0.5], "buildings": buildings})
    grid = city.voxelize()
    cells = build_facade_cells(grid, city.cell)
    inspected = np.random.default_rng(0).random(cells.n) < 0.3
    poses = np.array([[0, 0, 0, 0], [0, 0, 1, 0], [1, 0, 1, 0]])
    t = time.perf_counter()
    summary = export_coverage(tmp_path, city, inspected, poses, cells=cells, grid=grid, renderer="none")
    elapsed = time.perf_counter() - t
    n_faces = sum(len(f) for f in exposed_faces(grid))
    header = (tmp_path / "coverage.ply").read_bytes()[:400].split(b"end_header")[0].decode()
    assert f"element vertex {n_faces * 16}" in header and n_faces * 16 > 1_000_000
    assert summary.inspected == int(inspected.sum())
    assert elapsed < 6.0, f"{elapsed:.1f} s for {n_faces * 16} points"
    walls, wall_cell = facade_quads(grid, cells)
    assert walls.shape == (2 * n_faces, 3, 3) and len(wall_cell) == 2 * n_faces  # the pictures: 2 per face


def _cli(*args):
    return subprocess.run([sys.executable, str(CLI), *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)


def test_cli_smoke(city_file, tmp_path):
    res = _cli("--city", city_file, "--route", city_file.parent / "route.csv", "--out", tmp_path / "out",
               "--size", 200, 150, "--renderer", "matplotlib")
    assert res.returncode == 0, res.stderr
    assert "4 / " in res.stdout
    for name in ("coverage.ply", "route.ply", "coverage.png", "coverage_top.png", "coverage.json",
                 "coverage_cells.csv"):
        assert (tmp_path / "out" / name).exists(), name

    bad = tmp_path / "bad.csv"
    bad.write_text("step,x,y,z,yaw_deg\n0,0.5,0.5,0.5,0\n1,0.5,nope,0.5,0\n")
    res = _cli("--city", city_file, "--route", bad, "--out", tmp_path / "bad_out", "--renderer", "none")
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    assert res.stderr.strip().count("\n") == 0 and "line 3" in res.stderr


# ------------------------------------------------------------------------------------------ 8 headings



def diagonal_poses():
    """8 headings: climb, turn to 45 degrees and fly two diagonal moves, turn to face north and strafe east
    along building 0's south wall 2.5 m from it (as `south_wall_poses`)."""
    poses = [(0, 0, 0, 0), (0, 0, 1, 0), (0, 0, 1, 1), (1, 1, 1, 1), (2, 2, 1, 1), (2, 2, 1, 2)]
    poses += [(i, 2, 1, 2) for i in range(3, 10)]
    return np.array(poses)


def test_eight_heading_route_export(tmp_path):
    city = city_from_dict(CITY)
    path = tmp_path / "diagonal.csv"
    write_route_csv(path, diagonal_poses(), headings=8)
    poses, replay, env = replay_route_file(city, path, headings=8)
    assert np.array_equal(poses, diagonal_poses()) and env.cfg.headings == 8
    c = env.cells
    np.testing.assert_array_equal(replay.inspected, (c.building == 0) & (c.direction == 3) & (c.row == 0))
    summary = export_coverage(tmp_path / "out", city, replay.inspected, poses, cells=c,
                              inspected_step=replay.inspected_step, renderer="none", headings=8)
    data = json.loads((tmp_path / "out" / "coverage.json").read_text())
    assert data["path_length_m"] == summary.path_length_m == pytest.approx(1 + 2 * np.sqrt(2) + 7)
    assert summary.turns == 2 and summary.steps == len(poses) - 1
    lines = o3d.io.read_line_set(str(tmp_path / "out" / "route.ply"))
    assert np.asarray(lines.points)[4].tolist() == [2.5, 2.5, 1.5]  # a diagonal line from (1.5, 1.5, 1.5)
    with pytest.raises(RouteError, match=r"line 4: pose \(0.5, 0.5, 1.5, 45 deg\).*--headings 8"):
        replay_route_file(city, path)  # 4 headings


def test_cli_takes_the_headings(city_file, tmp_path):
    route = tmp_path / "diagonal.csv"
    write_route_csv(route, diagonal_poses(), headings=8)
    res = _cli("--city", city_file, "--route", route, "--out", tmp_path / "out", "--renderer", "none",
               "--headings", 8)
    assert res.returncode == 0, res.stderr
    assert "4 / " in res.stdout and "10.8" in res.stdout  # 4 cells, 10.83 m flown
    res = _cli("--city", city_file, "--route", route, "--out", tmp_path / "four", "--renderer", "none")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.strip().count("\n") == 0 and "45 deg" in res.stderr and "--headings 8" in res.stderr
