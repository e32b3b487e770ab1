"""Export of inspected facades: coloured PLY point clouds, the flight path, rendered pictures, a summary.

Files written into the output folder by `export_coverage` (any of Open3D, MeshLab or CloudCompare opens
the PLY files):
- `coverage.ply`: every exposed 1 m voxel face of every voxel cell sampled as a `s x s` grid of points
  (`s = points_per_m`), so a 1 x 2 m cell holds `2 s^2` points; a wall cell (on a turned footprint edge,
  `facades`) is sampled on its rectangle on the true wall, `s` points per metre each way. Colour:
  `INSPECTED_RGB` or `MISSED_RGB`,
  darkened by `CHECKER_SHADE` on every other cell (by `u + row`) so the cell grid reads on a wall.
  Per-point int attributes: `cell` (index into `FacadeCells`), `building`, `inspected_step` (route row at
  which the cell was inspected; -1 never; 0 inspected at an unknown step, e.g. flags of a live env).
  Points are sorted by cell. With a camera replay's per-cell record (`quality`), also float `gsd_mm`
  (the best GSD the cell was seen at, mm/px) and `incidence_deg` (at that view), NaN where never seen.
- `coverage_cells.csv`: the same per cell (index, building, direction, u, row, centre, inspected_step).
- `route.ply` (with poses): an Open3D LineSet, one vertex per pose (voxel centres, metres), one line per
  step (axis, or with 8 headings diagonal), coloured by time (viridis: dark at the start, yellow at the end).
- `coverage.png` (oblique view) and `coverage_top.png` (top-down view): rendered offscreen by Open3D in
  a child process (a renderer that cannot start must not take the caller down); when that fails, drawn
  with matplotlib instead, and one line says so. The pictures draw each exposed voxel face as one flat
  quad in its cell's colour (two triangles), and each wall cell as its rectangle on the true wall, not the
  dense points of coverage.ply.
- `coverage.json`: the summary (cells, inspected, coverage, per building, path length, files; with
  `quality`, a `camera` entry: the required GSD, the share of all cells seen at or under it, the median and
  worst best-GSD and the median incidence of the cells seen).

`export_coverage(out_dir, city, inspected, poses=None, ...)` is the API for live runs (PPO evaluation,
planners); `export_env(env, i, out_dir, poses)` takes env `i`'s flags straight from an `InspectionEnv`.
`replay_route_file` replays a route CSV with the env's own rule for the CLI (`tools/export_coverage.py`).
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .city import City
from .facades import DIRECTIONS, FacadeCells, build_facade_cells, exposed_faces
from .routes import headings_of, path_length_m, turn_count

INSPECTED_RGB = np.array([40, 170, 70], dtype=np.uint8)
"""Colour of an inspected cell (green)."""
MISSED_RGB = np.array([215, 50, 40], dtype=np.uint8)
"""Colour of a missed cell (red)."""
CHECKER_SHADE = 0.8
"""Brightness of every other cell (odd `u + row`), so single cells stand out on a wall."""
ROOF_RGB = (0.72, 0.72, 0.74)
GROUND_RGB = (0.90, 0.90, 0.88)
BACKGROUND_RGBA = (1.0, 1.0, 1.0, 1.0)

DEFAULT_POINTS_PER_M = 4
"""Points per metre along each side of a voxel face: 16 points per m^2, 32 per 1 x 2 m cell."""
DEFAULT_IMAGE_SIZE = (1600, 1000)
"""Width and height of the rendered pictures, pixels."""
RENDERERS = ("auto", "open3d", "matplotlib", "none")
RENDER_TIMEOUT_S = 180
"""Longest wait for the Open3D render process before falling back to matplotlib."""
OBLIQUE_AZIMUTH_DEG = 235.0
"""Direction from the city's centre to the oblique camera (0 = east, 90 = north): from the south-west."""
OBLIQUE_ELEVATION_DEG = 40.0
VFOV_DEG = 35.0
TOP_VFOV_DEG = 10.0
"""Field of view of the top-down camera: narrow, so walls barely show (nearly orthographic)."""
FRAME_MARGIN_M = 4.0
"""Free space around the buildings and the route in the pictures, metres."""
FRAME_FILL = 0.96
"""Share of the oblique picture's width or height (whichever binds) the framed box spans."""
CAMERA_FIT_ROUNDS = 12
"""Rounds of the oblique camera's fit (aim point and distance); it settles in a few."""


class ExportError(ValueError):
    """Inputs that do not fit together (flags or poses for another city), with a message for the CLI."""


@dataclass
class CoverageSummary:
    """What `export_coverage` wrote and measured; `to_json()` is the content of `coverage.json`."""

    city: str
    cells: int
    inspected: int
    per_building: list[dict[str, Any]]
    path_length_m: float | None = None
    steps: int | None = None
    turns: int | None = None
    renderer: str | None = None
    """"open3d", "matplotlib" (fallback or asked for) or None (no pictures)."""
    files: dict[str, str] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def coverage(self) -> float:
        return self.inspected / self.cells if self.cells else 0.0

    def to_json(self) -> dict[str, Any]:
        return {
            "city": self.city,
            "cells": self.cells,
            "inspected": self.inspected,
            "coverage": round(self.coverage, 6),
            "path_length_m": self.path_length_m,
            "steps": self.steps,
            "turns": self.turns,
            **self.extra,
            "renderer": self.renderer,
            "files": self.files,
            "buildings": self.per_building,
        }

    def text(self) -> str:
        """A few lines for the terminal."""
        complete = sum(b["inspected"] == b["cells"] for b in self.per_building)
        untouched = sum(b["inspected"] == 0 for b in self.per_building)
        lines = [
            f"{self.city}: {self.inspected} / {self.cells} facade cells inspected ({100 * self.coverage:.1f} %); "
            f"{len(self.per_building)} buildings: {complete} complete, {untouched} untouched"
        ]
        if self.path_length_m is not None:
            lines.append(f"route: {self.steps} steps, {self.path_length_m:g} m flown, {self.turns} turns")
        lines += [f"wrote {path}" for path in self.files.values()]
        return "\n".join(lines)


# ------------------------------------------------------------------------------------------ geometry


def _exposed_faces_by_direction(grid: np.ndarray, cells: FacadeCells, true_walls: bool = True):
    """Per direction with exposed faces: `(base float32 (f, 3), along (3,), face_cell (f,))`, where a face
    spans `base + a * along + b * z` for a, b in [0, 1] (metres) and belongs to cell `face_cell`; with
    `true_walls`, the faces of wall cells are left out (`_wall_rectangles` draws those cells)."""
    for d, vox in enumerate(exposed_faces(grid)):
        if len(vox) == 0:
            continue
        i, j, k = vox.T
        face_cell = cells.slot_cell[cells.column_base[i, j, d] + k]
        keep = face_cell >= 0  # a clipped building's faces above its cut have no cell
        if true_walls:
            keep &= ~cells.is_wall[np.maximum(face_cell, 0)]
        if not keep.all():
            vox, face_cell, (i, j, k) = vox[keep], face_cell[keep], vox[keep].T
        dx, dy = DIRECTIONS[d]
        base = vox.astype(np.float32)
        base[:, 0] += max(dx, 0)  # the face's plane: x = i + 1 for +x, x = i for -x (likewise y)
        base[:, 1] += max(dy, 0)
        along = np.array([0, 1, 0] if dx else [1, 0, 0], dtype=np.float32)
        yield base, along, face_cell


def _wall_rectangles(cells: FacadeCells) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The wall cells as rectangles on the true wall: float32 low corner `(w, 3)`, width vector `(w, 3)`,
    height vector `(w, 3)` and the cell of each (`facades.FacadeCells`: centre, `span`, `height`)."""
    cell = np.flatnonzero(cells.is_wall).astype(np.int32)
    up = np.zeros((len(cell), 3), np.float32)
    up[:, 2] = cells.height[cell]
    return cells.centre[cell] - 0.5 * cells.span[cell] - 0.5 * up, cells.span[cell], up, cell


def facade_points(grid: np.ndarray, cells: FacadeCells, points_per_m: int = DEFAULT_POINTS_PER_M):
    """Sample every exposed voxel face of a voxel cell as an `s x s` grid of points on the face (metres),
    and every wall cell as a grid of `s` points per metre each way on its rectangle on the true wall.

    Returns `(points float32 (m, 3), cell int32 (m,))`, sorted by cell; for voxel cells `m = faces * s^2`.
    """
    s = int(points_per_m)
    if s < 1:
        raise ExportError(f"points_per_m must be at least 1, got {points_per_m}")
    offs = (np.arange(s, dtype=np.float32) + 0.5) / s
    ga, gb = np.meshgrid(offs, offs, indexing="ij")
    grid_ab = np.stack([ga.ravel(), gb.ravel()], axis=1)  # (s^2, 2): along, up inside one face
    all_points, all_cells = [], []
    for base, along, face_cell in _exposed_faces_by_direction(grid, cells):
        pts = (base[:, None, :] + grid_ab[None, :, 0:1] * along + grid_ab[None, :, 1:2] * np.float32([0, 0, 1]))
        all_points.append(pts.reshape(-1, 3))
        all_cells.append(np.repeat(face_cell, s * s))
    lo, span, up, wall_cell = _wall_rectangles(cells)
    if len(wall_cell):  # an na x nb grid per wall cell, na and nb from its width and height
        na = np.maximum(1, np.round(np.linalg.norm(span, axis=1) * s)).astype(np.int64)
        nb = np.maximum(1, np.round(up[:, 2] * s)).astype(np.int64)
        per = na * nb
        owner = np.repeat(np.arange(len(wall_cell)), per)
        idx = np.arange(per.sum()) - np.repeat(np.cumsum(per) - per, per)
        a, b = (idx // nb[owner] + 0.5) / na[owner], (idx % nb[owner] + 0.5) / nb[owner]
        all_points.append(lo[owner] + a[:, None] * span[owner] + b[:, None] * up[owner])
        all_cells.append(wall_cell[owner])
    points = np.concatenate(all_points).astype(np.float32)
    cell = np.concatenate(all_cells).astype(np.int32)
    order = np.argsort(cell, kind="stable")
    return points[order], cell[order]


def facade_quads(grid: np.ndarray, cells: FacadeCells, true_walls: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Every exposed voxel face as two triangles, for the pictures: float32 `(t, 3, 3)` corners and the
    cell of each triangle (`t = 2 * faces`); with `true_walls`, a wall cell is its rectangle on the true
    wall instead of its voxel faces (two triangles per cell)."""
    up = np.float32([0, 0, 1])
    tris, tri_cells = [], []
    for base, along, face_cell in _exposed_faces_by_direction(grid, cells, true_walls):
        c00, c10, c11, c01 = base, base + along, base + along + up, base + up
        tris.append(np.stack([np.stack([c00, c10, c11], 1), np.stack([c00, c11, c01], 1)], 1).reshape(-1, 3, 3))
        tri_cells.append(np.repeat(face_cell, 2))
    lo, span, height, wall_cell = _wall_rectangles(cells) if true_walls else (None, None, None, ())
    if len(wall_cell):
        c00, c10, c11, c01 = lo, lo + span, lo + span + height, lo + height
        tris.append(np.stack([np.stack([c00, c10, c11], 1), np.stack([c00, c11, c01], 1)], 1).reshape(-1, 3, 3))
        tri_cells.append(np.repeat(wall_cell, 2))
    if not tris:
        return np.zeros((0, 3, 3), np.float32), np.zeros(0, np.int32)
    return np.concatenate(tris).astype(np.float32), np.concatenate(tri_cells).astype(np.int32)


def cell_colours(cells: FacadeCells, inspected: np.ndarray) -> np.ndarray:
    """uint8 `(n_cells, 3)`: inspected green / missed red, every other cell darkened (see module doc)."""
    rgb = np.where(np.asarray(inspected, bool)[:, None], INSPECTED_RGB, MISSED_RGB).astype(np.float32)
    shade = np.where((cells.u + cells.row) % 2 == 1, CHECKER_SHADE, 1.0).astype(np.float32)
    return np.round(rgb * shade[:, None]).astype(np.uint8)


def roof_triangles(grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two triangles on top of every occupied voxel with free space (or the ceiling) above, for the
    pictures: float32 `(t, 3, 3)` corners and the building of each triangle."""
    occupied = grid >= 0
    top = occupied.copy()
    top[:, :, :-1] &= ~occupied[:, :, 1:]
    i, j, k = np.nonzero(top)
    z = (k + 1).astype(np.float32)
    x0, y0 = i.astype(np.float32), j.astype(np.float32)
    c00 = np.stack([x0, y0, z], 1)
    c10 = np.stack([x0 + 1, y0, z], 1)
    c11 = np.stack([x0 + 1, y0 + 1, z], 1)
    c01 = np.stack([x0, y0 + 1, z], 1)
    tris = np.stack([np.stack([c00, c10, c11], 1), np.stack([c00, c11, c01], 1)], 1)
    return tris.reshape(-1, 3, 3), np.repeat(grid[i, j, k].astype(np.int64), 2)


def _coverage_tints(scene: "_Scene") -> np.ndarray:
    """float `(n_buildings, 3)`: a light tint per building from missed red (0 %) to inspected green (100 %)."""
    cov = np.array([b["coverage"] for b in per_building(scene.cells, scene.inspected)])[:, None]
    rgb = (cov * INSPECTED_RGB + (1 - cov) * MISSED_RGB) / 255.0
    return 0.45 * rgb + 0.55


def time_colours(n: int) -> np.ndarray:
    """float `(n, 3)` in [0, 1]: viridis from the first to the last of `n` items."""
    from matplotlib import colormaps

    t = np.linspace(0.0, 1.0, max(n, 1))[:n]
    return colormaps["viridis"](t)[:, :3]


def pose_points(poses: np.ndarray) -> np.ndarray:
    """Voxel poses `(T, 4)` (or `(T, 3)`) to positions in metres, voxel centres."""
    return np.asarray(poses)[:, :3].astype(np.float64) + 0.5


# ------------------------------------------------------------------------------------------ writers


def _write_binary_ply(path: Path, elements: list[tuple[str, np.ndarray]]) -> None:
    """Binary little-endian PLY of structured arrays (one per element, fields in order)."""
    kinds = {"f4": "float", "f8": "double", "u1": "uchar", "i4": "int"}
    header = ["ply", "format binary_little_endian 1.0", "comment Created by taichi_city.export"]
    for name, arr in elements:
        header.append(f"element {name} {len(arr)}")
        header += [f"property {kinds[arr.dtype[f].str[1:]]} {f}" for f in arr.dtype.names]
    header.append("end_header")
    with Path(path).open("wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        for _, arr in elements:
            f.write(arr.tobytes())


def write_coverage_ply(path: Path, points: np.ndarray, point_cell: np.ndarray, cells: FacadeCells,
                       inspected: np.ndarray, inspected_step: np.ndarray, quality: dict | None = None) -> None:
    """Binary PLY: float x y z, uchar red green blue, int cell, building, inspected_step (and with `quality`
    float gsd_mm, incidence_deg)."""
    extra = [("gsd_mm", "<f4"), ("incidence_deg", "<f4")] if quality is not None else []
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
                      ("cell", "<i4"), ("building", "<i4"), ("inspected_step", "<i4")] + extra)
    v = np.empty(len(points), dtype)
    for a, name in enumerate("xyz"):
        v[name] = points[:, a]
    rgb = cell_colours(cells, inspected)
    for a, name in enumerate(("red", "green", "blue")):
        v[name] = rgb[point_cell, a]
    v["cell"] = point_cell
    v["building"] = cells.building[point_cell]
    v["inspected_step"] = inspected_step[point_cell]
    for name, _ in extra:
        v[name] = np.asarray(quality[name], np.float32)[point_cell]
    _write_binary_ply(path, [("vertex", v)])


def camera_summary(quality: dict, required_gsd_mm: float | None) -> dict[str, Any]:
    """coverage.json's `camera` entry from a replay's per-cell record (`InspectionEnv.cell_quality`)."""
    gsd, inc = np.asarray(quality["gsd_mm"], np.float64), np.asarray(quality["incidence_deg"], np.float64)
    seen = np.isfinite(gsd)
    out: dict[str, Any] = {"required_gsd_mm": required_gsd_mm, "cells_seen": int(seen.sum())}
    if required_gsd_mm is not None:
        out["share_at_required_gsd"] = round(float((seen & (gsd <= required_gsd_mm + 1e-6)).mean()), 6)
    if seen.any():
        out.update(median_gsd_mm=round(float(np.median(gsd[seen])), 4), worst_gsd_mm=round(float(gsd[seen].max()), 4),
                   median_incidence_deg=round(float(np.median(inc[seen])), 3),
                   worst_incidence_deg=round(float(inc[seen].max()), 3))
    return out


def write_route_ply(path: Path, poses: np.ndarray) -> None:
    """Binary PLY LineSet: one vertex per pose (double x y z), one edge per step coloured by time."""
    pts = pose_points(poses)
    n = len(pts)
    v = np.empty(n, np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8")]))
    v["x"], v["y"], v["z"] = pts.T
    e = np.empty(max(n - 1, 0), np.dtype([("vertex1", "<i4"), ("vertex2", "<i4"), ("red", "u1"), ("green", "u1"),
                                          ("blue", "u1")]))
    e["vertex1"], e["vertex2"] = np.arange(n - 1), np.arange(1, n)
    rgb = np.round(time_colours(n)[: max(n - 1, 0)] * 255).astype(np.uint8)
    e["red"], e["green"], e["blue"] = rgb.T if len(e) else np.zeros((3, 0), np.uint8)
    _write_binary_ply(path, [("vertex", v), ("edge", e)])


def write_cells_csv(path: Path, cells: FacadeCells, inspected_step: np.ndarray) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["cell", "building", "direction", "u", "row", "x", "y", "z", "inspected_step"])
        table = np.column_stack([np.arange(cells.n), cells.building, cells.direction, cells.u, cells.row])
        for ids, c, step in zip(table.tolist(), cells.centre.tolist(), inspected_step.tolist()):
            w.writerow(ids + [f"{v:g}" for v in c] + [step])


def per_building(cells: FacadeCells, inspected: np.ndarray) -> list[dict[str, Any]]:
    n_b = cells.n_buildings
    total = np.bincount(cells.building, minlength=n_b)
    done = np.bincount(cells.building, weights=inspected.astype(np.float64), minlength=n_b).astype(int)
    return [
        {"building": b, "cells": int(total[b]), "inspected": int(done[b]),
         "coverage": round(float(done[b] / total[b]) if total[b] else 0.0, 6)}
        for b in range(n_b)
    ]


# ------------------------------------------------------------------------------------------ export


def export_coverage(
    out_dir: str | Path,
    city: City,
    inspected: np.ndarray,
    poses: np.ndarray | None = None,
    *,
    cells: FacadeCells | None = None,
    grid: np.ndarray | None = None,
    inspected_step: np.ndarray | None = None,
    image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
    points_per_m: int = DEFAULT_POINTS_PER_M,
    renderer: str = "auto",
    extra: dict[str, Any] | None = None,
    log=print,
    quality: dict | None = None,
    required_gsd_mm: float | None = None,
    headings: int = 4,
) -> CoverageSummary:
    """Write coverage.ply, coverage_cells.csv, route.ply (with poses), coverage.png, coverage_top.png
    and coverage.json into `out_dir`; return the summary.

    `inspected`: bool `(n_cells,)` flags (e.g. `env.inspected_flags(i)`); `poses`: voxel poses `(T, 4)`
    (i, j, k, yaw index) of the flight, or None; `cells`/`grid`: pass `env.cells` / the city's voxel
    grid to skip recomputing them; `inspected_step`: int per cell (-1 never), default 0 where inspected.
    `renderer`: "auto" (Open3D, matplotlib if it cannot start), "open3d", "matplotlib" or "none".
    `extra`: more fields for coverage.json. `log`: where the one-line renderer fallback notice goes.
    `quality`: a camera replay's per-cell record (`InspectionEnv.cell_quality`: `gsd_mm`, `incidence_deg`),
    written per point and summarised against `required_gsd_mm` (module docstring). `headings`: H of the
    poses' world (`EnvConfig.headings`, for the turn count; the path length counts diagonal moves sqrt(2) m).
    Raises `ExportError` when the flags or poses do not fit the city, or when `renderer="open3d"`
    cannot render.
    """
    if renderer not in RENDERERS:
        raise ExportError(f"renderer must be one of {RENDERERS}, got {renderer!r}")
    width, height = (int(v) for v in image_size)
    if width < 16 or height < 16:
        raise ExportError(f"image size must be at least 16 x 16 pixels, got {width} x {height}")
    grid = city.voxelize() if grid is None else grid
    cells = build_facade_cells(grid, city.cell, city.buildings) if cells is None else cells
    inspected = np.asarray(inspected)
    if inspected.shape != (cells.n,):
        raise ExportError(f"{inspected.shape[0] if inspected.ndim else 0} inspected flags given, but city "
                          f"{city.name!r} has {cells.n} facade cells; are they from another city?")
    inspected = inspected.astype(bool)
    if inspected_step is None:
        inspected_step = np.where(inspected, 0, -1)
    inspected_step = np.asarray(inspected_step, dtype=np.int64)
    if inspected_step.shape != (cells.n,) or not np.array_equal(inspected_step >= 0, inspected):
        raise ExportError("inspected_step must have one entry per cell, >= 0 exactly where inspected")
    if poses is not None:
        poses = np.asarray(poses, dtype=np.int64)
        if poses.ndim != 2 or poses.shape[1] < 3 or len(poses) == 0:
            raise ExportError(f"poses must be a (T, 4) array of voxel poses, got shape {poses.shape}")
        outside = ~np.all((poses[:, :3] >= 0) & (poses[:, :3] < np.array(city.size)), axis=1)
        if outside.any():
            t = int(np.argmax(outside))
            raise ExportError(f"pose {t} {tuple(poses[t])} is outside the field {city.size} of {city.name!r}")

    if quality is not None and any(np.shape(quality.get(k)) != (cells.n,) for k in ("gsd_mm", "incidence_deg")):
        raise ExportError("quality must hold gsd_mm and incidence_deg, one entry per cell")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = CoverageSummary(city.name, cells.n, int(inspected.sum()), per_building(cells, inspected),
                              extra=dict(extra or {}))
    if quality is not None:
        summary.extra["camera"] = camera_summary(quality, required_gsd_mm)
    if poses is not None:
        summary.path_length_m = path_length_m(poses)
        summary.steps = len(poses) - 1
        summary.turns = turn_count(poses, headings)

    points, point_cell = facade_points(grid, cells, points_per_m)
    write_coverage_ply(out / "coverage.ply", points, point_cell, cells, inspected, inspected_step, quality)
    summary.files["coverage_ply"] = str(out / "coverage.ply")
    write_cells_csv(out / "coverage_cells.csv", cells, inspected_step)
    summary.files["cells_csv"] = str(out / "coverage_cells.csv")
    if poses is not None:
        write_route_ply(out / "route.ply", poses)
        summary.files["route_ply"] = str(out / "route.ply")

    if renderer != "none":
        views = {"oblique": out / "coverage.png", "top": out / "coverage_top.png"}
        walls, wall_cell = facade_quads(grid, cells)
        scene = _Scene(city, grid, walls, cell_colours(cells, inspected)[wall_cell], poses, cells, inspected)
        used = None
        if renderer in ("auto", "open3d"):
            reason = _render_open3d(scene, views, width, height)
            if reason is None:
                used = "open3d"
            elif renderer == "open3d":
                raise ExportError(f"Open3D offscreen rendering failed: {reason}")
            else:
                log(f"Open3D offscreen rendering is not available here ({reason}); drew the pictures with matplotlib")
        if used is None:
            _render_matplotlib(scene, views, width, height)
            used = "matplotlib"
        summary.renderer = used
        summary.files["png"] = str(views["oblique"])
        summary.files["png_top"] = str(views["top"])

    summary.files["json"] = str(out / "coverage.json")
    (out / "coverage.json").write_text(json.dumps(summary.to_json(), indent=1) + "\n")
    return summary


def export_env(env, i: int, out_dir: str | Path, poses: np.ndarray | None = None, **kw) -> CoverageSummary:
    """`export_coverage` of env `i` of an `InspectionEnv` (its current episode's inspected flags)."""
    kw.setdefault("headings", headings_of(getattr(env, "cfg", None)))
    return export_coverage(out_dir, env.city, env.inspected_flags(i), poses, cells=env.cells, **kw)


def replay_route_file(city: City, route_path: str | Path, one_building: bool = False, camera=None,
                      headings: int = 4):
    """Read a route CSV of `headings` (4 or 8) and replay it in a fresh one-env `InspectionEnv` with the env's
    own rule, or with the camera model when `camera` (a `CameraConfig`) is given.

    Returns `(poses, replay, env)`; raises `RouteError` naming the line for a bad file or a route that
    does not fit the city. Needs Taichi initialised (`taichi_city.runtime.init_taichi`). With the camera,
    `env.cell_quality(0)` holds the per-cell GSD record of the replay.
    """
    from .config import EnvConfig
    from .env import InspectionEnv
    from .routes import Replay, poses_to_actions, read_route_csv, replay_route, with_headings

    poses = read_route_csv(route_path, city=city, headings=headings)  # a route that names another city is refused
    actions = poses_to_actions(city, poses, source=str(route_path), headings=headings)  # before building the env
    if camera is None:
        env = InspectionEnv(city, 1, with_headings(EnvConfig(one_building=one_building), headings))
        return poses, replay_route(env, poses, source=str(route_path)), env
    cfg = with_headings(EnvConfig(one_building=one_building, inspection="camera", camera=camera), headings)
    env = InspectionEnv(city, 1, cfg, quality=True)
    replay = Replay(env.replay_steps(actions), path_length_m(poses), len(poses) - 1, turn_count(poses, headings))
    return poses, replay, env


# ------------------------------------------------------------------------------------------ pictures


@dataclass
class _Scene:
    city: City
    grid: np.ndarray
    walls: np.ndarray  # float32 (t, 3, 3) triangles of the exposed voxel faces
    colours: np.ndarray  # uint8 (t, 3) per triangle
    poses: np.ndarray | None
    cells: FacadeCells
    inspected: np.ndarray


def _cameras(lo: np.ndarray, hi: np.ndarray, width: int, height: int) -> dict[str, dict[str, Any]]:
    """Camera of each view, framing the box `lo..hi` (metres): oblique and top-down perspectives."""
    centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    ext = hi - lo
    aspect = width / height
    az, el = math.radians(OBLIQUE_AZIMUTH_DEG), math.radians(OBLIQUE_ELEVATION_DEG)
    view = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    # Fit the box's corners to the picture under perspective: the far side projects smaller, so the
    # camera aims off the box's centre. A few fixed-point rounds move the aim point (along the image's
    # right and up) until the projected corners are centred, and the distance until they fill FRAME_FILL.
    right = np.array([-math.sin(az), math.cos(az), 0.0])
    up = np.cross(right, -view)
    corners = lo + ext * np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], dtype=float)
    tan_v = math.tan(math.radians(VFOV_DEG) / 2)
    tan_h = tan_v * aspect
    target, dist = centre.copy(), float(np.linalg.norm(ext)) / tan_v
    for _ in range(CAMERA_FIT_ROUNDS):
        rel = corners - (target + dist * view)
        depth = -(rel @ view)
        x, y = (rel @ right) / depth / tan_h, (rel @ up) / depth / tan_v
        cx, cy = (x.max() + x.min()) / 2, (y.max() + y.min()) / 2
        half = max((x.max() - x.min()) / 2, (y.max() - y.min()) / 2)
        target = target + dist * (cx * tan_h * right + cy * tan_v * up)
        dist *= half / FRAME_FILL
    eye = target + dist * view
    # Top-down: a narrow perspective from high above (Open3D draws no lines under an orthographic camera).
    top_dist = 1.04 * max(0.5 * ext[0] / (math.tan(math.radians(TOP_VFOV_DEG) / 2) * aspect),
                          0.5 * ext[1] / math.tan(math.radians(TOP_VFOV_DEG) / 2)) + hi[2]
    return {
        "oblique": {"vfov": VFOV_DEG, "center": target.tolist(), "eye": eye.tolist(),
                    "up": [0.0, 0.0, 1.0], "near": 1.0, "far": 4 * dist, "roofs": "roofs"},
        "top": {"vfov": TOP_VFOV_DEG, "center": centre.tolist(), "eye": [centre[0], centre[1], top_dist],
                "up": [0.0, 1.0, 0.0], "near": 1.0, "far": 2 * top_dist, "roofs": "roofs_coverage"},
    }


def _frame(scene: _Scene) -> tuple[np.ndarray, np.ndarray]:
    """Box the pictures frame: the buildings and the route, plus a margin (metres)."""
    occupied = np.argwhere(scene.grid >= 0)
    pts = [occupied, occupied + 1]
    if scene.poses is not None:
        pts.append(pose_points(scene.poses))
    allp = np.concatenate(pts).astype(np.float64)
    lo, hi = allp.min(axis=0) - FRAME_MARGIN_M, allp.max(axis=0) + FRAME_MARGIN_M
    lo[2], hi[2] = 0.0, max(allp[:, 2].max(), 1.0)
    return lo, hi


def _render_open3d(scene: _Scene, views: dict[str, Path], width: int, height: int) -> str | None:
    """Render the views with Open3D in a child process; None on success, else the reason it failed."""
    sx, sy, _ = scene.city.size
    job = {
        "width": width, "height": height, "cameras": _cameras(*_frame(scene), width, height),
        "outputs": {k: str(v) for k, v in views.items()},
        "line_width": max(1.0, round(1.5 * width / 1000, 1)),
    }
    route = pose_points(scene.poses) if scene.poses is not None else np.zeros((0, 3))
    with tempfile.TemporaryDirectory(prefix="coverage_render_") as tmp:
        roofs, roof_building = roof_triangles(scene.grid)
        np.savez(Path(tmp) / "scene.npz", walls=scene.walls, colours=scene.colours, roofs=roofs,
                 roof_colours=_coverage_tints(scene)[roof_building], route=route,
                 ground=np.array([sx, sy], np.float64))
        (Path(tmp) / "job.json").write_text(json.dumps(job))
        code = "import sys; from taichi_city.export import _render_job; _render_job(sys.argv[1])"
        try:
            res = subprocess.run([sys.executable, "-c", code, tmp], capture_output=True, text=True,
                                 timeout=RENDER_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            return f"the render process took more than {RENDER_TIMEOUT_S} s"
    if res.returncode != 0:
        lines = [ln for ln in (res.stderr + res.stdout).strip().splitlines() if ln.strip()]
        return (lines[-1].strip() if lines else f"the render process exited with status {res.returncode}")[:300]
    missing = [str(p) for p in views.values() if not p.exists()]
    return f"no picture written: {', '.join(missing)}" if missing else None


def _render_job(folder: str) -> None:
    """Child-process entry point: render the scene in `folder` (scene.npz, job.json) with Open3D."""
    import open3d as o3d
    from open3d.visualization import rendering

    job = json.loads((Path(folder) / "job.json").read_text())
    data = np.load(Path(folder) / "scene.npz")
    r = rendering.OffscreenRenderer(job["width"], job["height"])
    r.scene.set_background(list(BACKGROUND_RGBA))
    r.scene.view.set_post_processing(False)  # exact colours: no tone mapping

    m_flat = rendering.MaterialRecord()
    m_flat.shader = "defaultUnlit"
    walls = data["walls"].reshape(-1, 3).astype(np.float64)
    if len(walls):
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(walls),
                                         o3d.utility.Vector3iVector(np.arange(len(walls)).reshape(-1, 3)))
        mesh.vertex_colors = o3d.utility.Vector3dVector(np.repeat(data["colours"], 3, axis=0) / 255.0)
        r.scene.add_geometry("facades", mesh, m_flat)
    roofs = data["roofs"].reshape(-1, 3).astype(np.float64)
    roof_names = []
    if len(roofs):
        tri = o3d.utility.Vector3iVector(np.arange(len(roofs)).reshape(-1, 3))
        for name, rgb in (("roofs", np.tile(ROOF_RGB, (len(roofs), 1))),
                          ("roofs_coverage", np.repeat(data["roof_colours"], 3, axis=0))):
            mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(roofs), tri)
            mesh.vertex_colors = o3d.utility.Vector3dVector(rgb.astype(np.float64))
            r.scene.add_geometry(name, mesh, m_flat)
            roof_names.append(name)
    sx, sy = data["ground"]
    ground = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.array([[0, 0, 0], [sx, 0, 0], [sx, sy, 0], [0, sy, 0]], np.float64)),
        o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]], np.int32)))
    ground.paint_uniform_color(GROUND_RGB)
    r.scene.add_geometry("ground", ground, m_flat)

    route = data["route"]
    if len(route) > 1:
        lines = np.stack([np.arange(len(route) - 1), np.arange(1, len(route))], 1).astype(np.int32)
        ls = o3d.geometry.LineSet(o3d.utility.Vector3dVector(route), o3d.utility.Vector2iVector(lines))
        ls.colors = o3d.utility.Vector3dVector(time_colours(len(route))[:-1])
        m_line = rendering.MaterialRecord()
        m_line.shader, m_line.line_width = "unlitLine", float(job["line_width"])
        r.scene.add_geometry("route", ls, m_line)

    aspect = job["width"] / job["height"]
    for name, cam in job["cameras"].items():
        r.scene.camera.set_projection(cam["vfov"], aspect, cam["near"], cam["far"],
                                      rendering.Camera.FovType.Vertical)
        r.scene.camera.look_at(cam["center"], cam["eye"], cam["up"])
        if len(route) > 1:  # Open3D scales line width with the projection: keep it in pixels
            m_line.line_width = float(job["line_width"]) * math.tan(math.radians(cam["vfov"]) / 2) / math.tan(
                math.radians(VFOV_DEG) / 2)
            r.scene.modify_geometry_material("route", m_line)
        for roof in roof_names:
            r.scene.show_geometry(roof, roof == cam["roofs"])
        img = r.render_to_image()
        if not o3d.io.write_image(job["outputs"][name], img):
            raise OSError(f"cannot write {job['outputs'][name]}")


def _render_matplotlib(scene: _Scene, views: dict[str, Path], width: int, height: int) -> None:
    """The fallback pictures: cell centres as dots (3D oblique and top-down) and the path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    cells = scene.cells
    colours = cell_colours(cells, scene.inspected) / 255.0
    route = pose_points(scene.poses) if scene.poses is not None else None
    sx, sy, sz = scene.city.size
    dpi = 100
    for name, path in views.items():
        fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi)
        FigureCanvasAgg(fig)
        marker = max(0.5, 2.0 * width / 1000)
        if name == "oblique":
            ax = fig.add_subplot(projection="3d")
            ax.scatter(*cells.centre.T, c=colours, s=marker, depthshade=False, linewidths=0)
            if route is not None:
                ax.plot(*route.T, color="tab:blue", linewidth=1.0)
            ax.set_box_aspect((sx, sy, max(sz, 1)))
            ax.view_init(elev=OBLIQUE_ELEVATION_DEG, azim=OBLIQUE_AZIMUTH_DEG)
            ax.set_axis_off()
        else:
            ax = fig.add_axes((0.02, 0.02, 0.96, 0.96))
            ax.scatter(cells.centre[:, 0], cells.centre[:, 1], c=colours, s=marker, linewidths=0)
            if route is not None:
                ax.plot(route[:, 0], route[:, 1], color="tab:blue", linewidth=1.0)
            ax.set_xlim(0, sx)
            ax.set_ylim(0, sy)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
        fig.suptitle(f"{scene.city.name}: inspected (green) / missed (red) facade cells", fontsize=9)
        fig.savefig(path, dpi=dpi)
