"""Inspection report: one self-contained HTML file with the city in 3D, what each route inspected, the flight
replayed on a slider, the figures per route and per building.

The file opens offline from disk in a current browser (WebGL 2, `DecompressionStream`): three.js (MIT,
vendored in `report_assets/`, see `build_three.sh`) and the page's own script are inlined, and the data is
one JSON block of gzip + base64 typed arrays (no list of objects per cell). The scene is a handful of draw
calls whatever the city:
- walls: one instanced quad per facade cell (one per exposed 1 m voxel face where a cell's faces do not fill
  its rectangle), one `InstancedBufferGeometry` for the whole city; the shader colours each quad from its
  cell's inspection step and the slider time (uniform), so replaying a flight changes one number per frame;
- roofs: runs of top voxel faces along x, one quad each, in a second instanced geometry;
- each route: one `LineSegments2` (screen-space width), coloured by time or in the route's colour, its
  draw count following the slider; a cone for the drone; a sphere at the take-off;
- the frame is drawn only when something changed (camera, slider, a toggle).

`write_report(out_path, city, routes)` is the API for planners and evaluations: `routes` are `ReportRoute`s
(`ReportRoute.from_replay` for a route replayed with `taichi_city.routes.replay_route`,
`ReportRoute.from_step_cells` for a live rollout's cell per step). `replay_route_files` replays route CSVs in
one env (`read_route_files` checks them without Taichi first, as `tools/report.py` does).
A route of the 8-heading world (`ReportRoute.headings`, from the replaying env's `EnvConfig`) has 45 degree
yaws and diagonal moves of sqrt(2) m; its moves are coded with `moves_table(8)`. Each route's gap is to the
lower bound of its own rule (headings, inspect distance); the page shows the smallest of them, which bounds
every route on it (the 8-heading one where any route has 8: it also bounds the routes of 4, which fly in that
world too), a tighter one of 4 headings where all have 4.
"""

from __future__ import annotations

import base64
import gzip
import html
import json
import os
import re
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from importlib import resources
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from .city import EMPTY, City
from .export import (
    CHECKER_SHADE,
    GROUND_RGB,
    INSPECTED_RGB,
    MISSED_RGB,
    OBLIQUE_AZIMUTH_DEG,
    OBLIQUE_ELEVATION_DEG,
    ROOF_RGB,
    VFOV_DEG,
    facade_quads,
    time_colours,
)
from .facades import FacadeCells
from .routes import headings_of, path_length_m, start_pose, turn_count

DEFAULT_SPEED_M_S = 3.0
"""Cruise speed for the flight time, m/s: a slow inspection pace (every step of a route is 1 m)."""
DEFAULT_TURN_S = 0.0
"""Seconds added per 90 degrees of turning in the flight time (a 45-degree turn of 8 headings counts half; 0: turns
are free, as in the path length)."""
DIRECTION_SHADE = (1.0, 0.86, 0.93, 0.79)
"""Brightness of walls facing +x, +y, -x, -y, so the sides of a building read apart (no lighting)."""
ROUTE_RGB = ((31, 119, 180), (255, 127, 14), (148, 103, 189), (140, 86, 75), (227, 119, 194), (127, 127, 127),
             (188, 189, 34), (23, 190, 207))
"""Route colours in order (matplotlib's tab10 without its green and red, which mean inspected and missed)."""
TAKEOFF_RGB = (20, 20, 20)
TIME_LUT_SIZE = 256
"""Entries of the viridis table the page colours paths by time with."""
ROOF_DIR = 4
"""Direction code of a horizontal (roof) quad in the page's instance data; 0..3 are the wall directions."""
ASSETS = "report_assets"


class ReportError(ValueError):
    """Inputs that do not fit together (a route of another city, an empty route), with a one-line message."""


@dataclass
class ReportRoute:
    """One flight as the report shows it."""

    name: str
    poses: np.ndarray
    """`(T, 4)` voxel poses i, j, k, yaw index; row 0 is the city's start pose."""
    inspected_step: np.ndarray
    """Per cell: the route row at which it was inspected, -1 if never (`Replay.inspected_step`)."""
    collisions: int = 0
    notes: dict[str, Any] = field(default_factory=dict)
    """Shown under the route's name: e.g. source file, planner, seed, episode, success."""
    headings: int = 4
    """H of the route's world (`EnvConfig.headings`): its yaw indices are of 360 / H degrees."""
    lower_bound_m: float | None = None
    """The lower bound of this route's own rule (headings, inspect distance) for its gap; None: the page's."""

    @classmethod
    def from_replay(cls, name: str, poses: np.ndarray, replay, env=None, headings: int | None = None,
                    **notes: Any) -> ReportRoute:
        """From `routes.replay_route(env, poses)`; `env` (the replaying `InspectionEnv`) gives collisions and,
        unless `headings` is given, the headings."""
        collisions = int(env.episode_stats(0)["collisions"]) if env is not None else 0
        if headings is None:
            headings = headings_of(getattr(env, "cfg", None))
        return cls(name, np.asarray(poses), np.asarray(replay.inspected_step), collisions, dict(notes), headings)

    @classmethod
    def from_step_cells(cls, name: str, poses: np.ndarray, step_cells: np.ndarray, n_cells: int,
                        collisions: int = 0, headings: int = 4, **notes: Any) -> ReportRoute:
        """From a rollout: `step_cells[t]` is the cell inspected by action t (-1 none), which leads to row t + 1;
        `headings`: the rollout's `EnvConfig.headings`."""
        step_cells = np.asarray(step_cells, dtype=np.int64)
        inspected_step = np.full(n_cells, -1, dtype=np.int64)
        t = np.flatnonzero(step_cells >= 0)
        if len(t) and step_cells[t].max() >= n_cells:
            raise ReportError(f"route {name!r}: cell {step_cells[t].max()} inspected, but the city has {n_cells}")
        seen, first = np.unique(step_cells[t], return_index=True)  # the first step that saw a cell counts
        inspected_step[seen] = t[first] + 1
        return cls(name, np.asarray(poses), inspected_step, int(collisions), dict(notes), headings)


@dataclass
class ReportSummary:
    """What `write_report` wrote: the file, its size and the figures per route."""

    path: Path
    bytes: int
    city: str
    cells: int
    lower_bound_m: int | None
    routes: list[dict[str, Any]]

    def text(self) -> str:
        lines = []
        for r in self.routes:
            gap = f", gap to the lower bound {r['gap']:+.1%}" if r.get("gap") is not None else ""
            lines.append(f"{r['name']}: {r['path_length_m']:,.0f} m, {r['steps']:,} steps, coverage "
                         f"{100 * r['coverage']:.1f} % ({r['inspected']:,} / {self.cells:,} cells), "
                         f"{r['collisions']} collisions{gap}")
        lines.append(f"wrote {self.path} ({self.bytes / 1e6:.2f} MB)")
        return "\n".join(lines)


# ------------------------------------------------------------------------------------------ geometry


def wall_instances(grid: np.ndarray, cells: FacadeCells) -> dict[str, np.ndarray]:
    """The walls as quads: one per cell whose exposed faces fill its rectangle, else one per face.

    Returns `base` uint16 `(m, 3)` (the quad's corner with the smallest coordinates, metres), `shape`
    uint16 `(m, 4)` (width along the wall, height, direction 0..3, checker 0/1) and `cell` uint32 `(m,)`.
    """
    tris, tri_cell = facade_quads(grid, cells, true_walls=False)  # axis-aligned quads: wall cells by their faces
    base = tris[0::2, 0].astype(np.int64)  # corner c00 of each face's first triangle
    along_y = (tris[0::2, 1] - tris[0::2, 0])[:, 1] > 0.5
    face_cell = tri_cell[0::2].astype(np.int64)
    a = np.where(along_y, base[:, 1], base[:, 0])
    z = base[:, 2]
    n = cells.n
    a_lo, z_lo = np.full(n, np.iinfo(np.int64).max), np.full(n, np.iinfo(np.int64).max)
    a_hi, z_hi = np.full(n, -1), np.full(n, -1)
    np.minimum.at(a_lo, face_cell, a)
    np.maximum.at(a_hi, face_cell, a)
    np.minimum.at(z_lo, face_cell, z)
    np.maximum.at(z_hi, face_cell, z)
    faces_per_cell = np.bincount(face_cell, minlength=n)
    width, height = a_hi - a_lo + 1, z_hi - z_lo + 1
    whole = (faces_per_cell == width * height) & ~cells.is_wall  # a wall cell's staircase is drawn face by face

    # one quad per whole cell: any of its faces, moved to the rectangle's low corner
    first_face = np.full(n, -1)
    first_face[face_cell[::-1]] = np.arange(len(face_cell))[::-1]
    cw = np.flatnonzero(whole & (faces_per_cell > 0))
    cb = base[first_face[cw]].copy()
    cy = along_y[first_face[cw]]
    cb[cy, 1] = a_lo[cw][cy]
    cb[~cy, 0] = a_lo[cw][~cy]
    cb[:, 2] = z_lo[cw]
    # one quad per face of the other cells
    loose = np.flatnonzero(~whole[face_cell])
    base_all = np.concatenate([cb, base[loose]])
    cell_all = np.concatenate([cw, face_cell[loose]])
    w_all = np.concatenate([width[cw], np.ones(len(loose), np.int64)])
    h_all = np.concatenate([height[cw], np.ones(len(loose), np.int64)])
    checker = (cells.u[cell_all] + cells.row[cell_all]) % 2
    # a face of a wall cell faces the way of its wall normal's component across the face
    across_x, normal = np.concatenate([cy, along_y[loose]]), cells.normal[cell_all]
    face_dir = np.where(across_x, np.where(normal[:, 0] > 0, 0, 2), np.where(normal[:, 1] > 0, 1, 3))
    direction = np.where(cells.is_wall[cell_all], face_dir, cells.direction[cell_all])
    shape = np.stack([w_all, h_all, direction, checker], axis=1)
    return {"base": base_all.astype(np.uint16), "shape": shape.astype(np.uint16), "cell": cell_all.astype(np.uint32)}


def roof_instances(grid: np.ndarray) -> dict[str, np.ndarray]:
    """The roofs as quads: each run along x of top faces (an occupied voxel with free space or the ceiling
    above) of one building at one height. `base` uint16 `(r, 3)` (z is the roof's height), `shape` uint16
    `(r, 4)` (length along x, 1, `ROOF_DIR`, 0), `building` uint16 `(r,)`."""
    occupied = grid >= 0
    top = occupied.copy()
    top[:, :, :-1] &= ~occupied[:, :, 1:]
    i, j, k = np.nonzero(top)
    b = grid[i, j, k].astype(np.int64)
    order = np.lexsort((i, b, k, j))
    i, j, k, b = i[order], j[order], k[order], b[order]
    new_run = np.ones(len(i), bool)
    new_run[1:] = (j[1:] != j[:-1]) | (k[1:] != k[:-1]) | (b[1:] != b[:-1]) | (i[1:] != i[:-1] + 1)
    starts = np.flatnonzero(new_run)
    lengths = np.diff(np.r_[starts, len(i)])
    base = np.stack([i[starts], j[starts], k[starts] + 1], axis=1)
    shape = np.stack([lengths, np.ones_like(lengths), np.full_like(lengths, ROOF_DIR), np.zeros_like(lengths)], 1)
    return {"base": base.astype(np.uint16), "shape": shape.astype(np.uint16), "building": b[starts].astype(np.uint16)}


MOVES = np.array([[0, 0, 0, 0], [1, 0, 0, 0], [-1, 0, 0, 0], [0, 1, 0, 0], [0, -1, 0, 0], [0, 0, 1, 0], [0, 0, -1, 0],
                  [0, 0, 0, 1], [0, 0, 0, 3]])
"""Pose change of each move code the page decodes a route from: stay, +-x, +-y, +-z, turn left, turn right
(the yaw change modulo 4; `moves_table(8)` for 8 headings)."""
DIAGONAL_MOVES = np.array([[1, 1, 0, 0], [-1, 1, 0, 0], [-1, -1, 0, 0], [1, -1, 0, 0]])


def moves_table(headings: int = 4) -> np.ndarray:
    """The move codes of a route of `headings`: `MOVES` for 4; for 8 the turn right as 7 and the four
    diagonal moves after them (codes 9-12)."""
    if headings == 4:
        return MOVES
    table = MOVES.copy()
    table[8, 3] = headings - 1
    return np.concatenate([table, DIAGONAL_MOVES])


def encode_moves(poses: np.ndarray, name: str, headings: int = 4) -> np.ndarray:
    """uint8 move code per step (`moves_table(headings)`); `ReportError` for a step that is not one lattice
    move or turn."""
    table = moves_table(headings)
    d = np.diff(poses, axis=0)
    d[:, 3] %= headings
    match = np.all(d[:, None, :] == table[None, :, :], axis=2)
    bad = ~match.any(axis=1)
    if bad.any():
        t = int(np.argmax(bad)) + 1
        raise ReportError(f"route {name!r}: row {t} {tuple(poses[t])} is not one lattice move or one "
                          f"{360 // headings} degree turn from row {t - 1} {tuple(poses[t - 1])} ({headings} headings)")
    return np.argmax(match, axis=1).astype(np.uint8)


# ------------------------------------------------------------------------------------------ data


def _pack(arr: np.ndarray, dtype: str) -> dict[str, Any]:
    """A typed array for the page: little-endian `dtype` ("u1", "u2", "u4", "i4", "f4"), gzip, base64."""
    a = np.ascontiguousarray(arr, dtype=np.dtype(dtype).newbyteorder("<"))
    return {"dtype": dtype, "length": int(a.size),
            "b64": base64.b64encode(gzip.compress(a.tobytes(), compresslevel=6, mtime=0)).decode("ascii")}


def route_figures(route: ReportRoute, n_cells: int, lower_bound_m: int | None, speed_m_s: float,
                  turn_s: float) -> dict[str, Any]:
    """The side panel's figures of one route (also what `ReportSummary.routes` lists)."""
    poses = route.poses
    path, turns = path_length_m(poses), turn_count(poses, route.headings)
    step = route.inspected_step
    inspected = int((step >= 0).sum())
    coverage = inspected / n_cells if n_cells else 0.0
    bound = route.lower_bound_m if route.lower_bound_m is not None else lower_bound_m
    gap = path / bound - 1 if bound and inspected == n_cells else None
    return {"name": route.name, "path_length_m": path, "steps": len(poses) - 1, "turns": turns,
            "turned_quarters": turns * 4 / route.headings,  # turning in units of 90 degrees (turn_s each)
            "flight_time_s": path / speed_m_s + turns * 4 / route.headings * turn_s, "coverage": coverage,
            "inspected": inspected,
            "photos": int(len(np.unique(step[step >= 0]))), "collisions": int(route.collisions), "gap": gap}


def check_route(city: City, route: ReportRoute, n_cells: int) -> None:
    """`ReportError` naming the route when it does not fit the city (shape, start, field) or flies nowhere."""
    poses = np.asarray(route.poses)
    if poses.ndim != 2 or poses.shape[1] != 4:
        raise ReportError(f"route {route.name!r}: poses must be a (T, 4) array of voxel poses, got shape {poses.shape}")
    if len(poses) < 2:
        raise ReportError(f"route {route.name!r}: only {len(poses)} pose(s), nothing was flown")
    start = start_pose(city, route.headings)
    if tuple(int(v) for v in poses[0]) != start:
        raise ReportError(f"route {route.name!r}: starts at voxel pose {tuple(int(v) for v in poses[0])}, but "
                          f"{city.name!r} starts at {start}; is it a route of another city?")
    outside = ~np.all((poses[:, :3] >= 0) & (poses[:, :3] < np.array(city.size)), axis=1)
    if outside.any():
        t = int(np.argmax(outside))
        raise ReportError(f"route {route.name!r}: row {t} {tuple(poses[t])} is outside the field {city.size} of "
                          f"{city.name!r}; is it a route of another city?")
    step = np.asarray(route.inspected_step)
    if step.shape != (n_cells,):
        raise ReportError(f"route {route.name!r}: {step.size} inspection steps given, but {city.name!r} has "
                          f"{n_cells} facade cells; is it a route of another city?")
    if step.max(initial=-1) >= len(poses):
        raise ReportError(f"route {route.name!r}: a cell is inspected at row {int(step.max())}, after the last row")


def report_data(city: City, routes: list[ReportRoute], *, grid: np.ndarray | None = None,
                cells: FacadeCells | None = None, lower_bound: Any = None, speed_m_s: float = DEFAULT_SPEED_M_S,
                turn_s: float = DEFAULT_TURN_S, title: str | None = None) -> tuple[dict[str, Any], list[dict]]:
    """The page's JSON data block and the figures per route. `lower_bound`: a `planners.LowerBound` (of the
    routes' headings: `compute_lower_bound`), its total in metres, or None."""
    grid = city.grid if grid is None else grid
    cells = city.cells if cells is None else cells
    if not routes:
        raise ReportError("no route to report")
    if not speed_m_s > 0 or not turn_s >= 0:
        raise ReportError(f"speed must be > 0 and turn time >= 0, got {speed_m_s} m/s and {turn_s} s")
    for r in routes:
        check_route(city, r, cells.n)
    bound_m = None if lower_bound is None else int(getattr(lower_bound, "total_m", lower_bound))
    bound_info = lower_bound.as_dict() if hasattr(lower_bound, "as_dict") else None
    walls, roofs = wall_instances(grid, cells), roof_instances(grid)
    boxes = np.array([[*b.bounds().min, *b.bounds().max] for b in city.buildings], dtype=np.int64).reshape(-1, 6)
    figures, route_data = [], []
    for n, r in enumerate(routes):
        poses = np.asarray(r.poses, dtype=np.int64)
        fig = route_figures(r, cells.n, bound_m, speed_m_s, turn_s)
        figures.append(fig)
        route_data.append({
            **fig, "colour": list(ROUTE_RGB[n % len(ROUTE_RGB)]), "start": poses[0].tolist(),
            "notes": {k: str(v) for k, v in r.notes.items()},
            "moves": _pack(encode_moves(poses, r.name, r.headings), "u1"),
            "headings": int(r.headings),
            **({} if r.headings == 4 else {"moves_table": moves_table(r.headings).tolist()}),
            "cell_step": _pack(np.asarray(r.inspected_step), "i4"),
        })
    data = {
        "title": title or f"Inspection report: {city.name}",
        "made": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "city": {"name": city.name, "size": list(city.size), "cell": list(city.cell), "start": list(city.start_pose),
                 "buildings": len(city.buildings), "cells": cells.n, "description": str(city.extra.get("description", ""))},
        "view": {"azimuth_deg": OBLIQUE_AZIMUTH_DEG, "elevation_deg": OBLIQUE_ELEVATION_DEG, "vfov_deg": VFOV_DEG},
        "colours": {"inspected": INSPECTED_RGB.tolist(), "missed": MISSED_RGB.tolist(), "checker": CHECKER_SHADE,
                    "direction_shade": list(DIRECTION_SHADE), "roof": [round(255 * c) for c in ROOF_RGB],
                    "ground": [round(255 * c) for c in GROUND_RGB], "takeoff": list(TAKEOFF_RGB),
                    "time_lut": _pack(np.round(255 * time_colours(TIME_LUT_SIZE)), "u1")},
        "speed_m_s": speed_m_s, "turn_s": turn_s, "moves_table": MOVES.tolist(),
        "lower_bound_m": bound_m, "lower_bound": bound_info,
        "cell_building": _pack(cells.building, "u2"),
        "building_box": _pack(boxes, "u2"),
        "walls": {k: _pack(v, "u4" if k == "cell" else "u2") for k, v in walls.items()},
        "roofs": {k: _pack(v, "u2") for k, v in roofs.items()},
        "routes": route_data,
    }
    return data, figures


def _asset(name: str) -> str:
    return resources.files(__package__).joinpath(ASSETS, name).read_text(encoding="utf-8")


def render_html(data: dict[str, Any]) -> str:
    """The whole page: template, three.js, the page's script and the data, inline."""
    parts = {"TITLE": html.escape(data["title"]), "THREE": _asset("three.bundle.min.js"), "APP": _asset("report.js"),
             "DATA": json.dumps(data, separators=(",", ":")).replace("<", "\\u003c")}
    return re.sub(r"\{\{(TITLE|THREE|APP|DATA)\}\}", lambda m: parts[m.group(1)], _asset("report.html"))


def check_writable(out_path: str | Path) -> Path:
    """The output path, or `OSError` with a one-line reason when the file cannot be written there."""
    out = Path(out_path)
    if out.is_dir():
        raise OSError(f"{out}: is a folder, give a file name such as {out / 'report.html'}")
    parent = out.parent
    if not parent.is_dir():
        raise OSError(f"{out}: the folder {parent} does not exist")
    if out.exists() and not os.access(out, os.W_OK):
        raise OSError(f"{out}: cannot write there (permission denied)")
    try:  # what the final write does: a temporary file beside the output
        fd, probe = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".probe", dir=parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise OSError(f"{out}: cannot write in {parent} ({e.strerror or e})") from None
    return out


def write_report(out_path: str | Path, city: City, routes: Iterable[ReportRoute], *,
                 grid: np.ndarray | None = None, cells: FacadeCells | None = None, lower_bound: Any = "auto",
                 speed_m_s: float = DEFAULT_SPEED_M_S, turn_s: float = DEFAULT_TURN_S,
                 title: str | None = None) -> ReportSummary:
    """Write the report of `routes` over `city` to `out_path` (one HTML file, written atomically).

    `lower_bound`: "auto" computes `planners.lower_bound` (about 2 s on the district), a `LowerBound` or a
    number of metres is used as given, None leaves it out. Raises `ReportError` for routes that do not fit
    the city and `OSError` when the file cannot be written.
    """
    out = check_writable(out_path)
    routes = list(routes)
    if isinstance(lower_bound, str):
        if lower_bound != "auto":
            raise ReportError(f"lower_bound must be 'auto', a LowerBound, metres or None, got {lower_bound!r}")
        lower_bound = bound_routes(city, routes)
    data, figures = report_data(city, routes, grid=grid, cells=cells, lower_bound=lower_bound, speed_m_s=speed_m_s,
                                turn_s=turn_s, title=title)
    page = render_html(data).encode("utf-8")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
    except OSError as e:
        raise OSError(f"{out}: cannot write in {out.parent} ({e.strerror or e})") from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(page)
        os.chmod(tmp, 0o644)
        os.replace(tmp, out)
    except OSError as e:
        Path(tmp).unlink(missing_ok=True)
        raise OSError(f"{out}: cannot write the report ({e.strerror or e})") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    n_cells = (city.cells if cells is None else cells).n
    return ReportSummary(out, len(page), city.name, n_cells, data["lower_bound_m"], figures)


def compute_lower_bound(city: City, headings: int = 4, inspect_distance: float | None = None):
    """`planners.lower_bound` of the city in the world of `headings` under the paper rule with
    `inspect_distance` (default 3 m): the bound on any route of at most that many headings that inspects every
    cell under that rule."""
    from .config import EnvConfig
    from .planners import PlanInput, lower_bound

    cfg = EnvConfig(headings=headings, inspect_distance=inspect_distance or EnvConfig.inspect_distance)
    return lower_bound(PlanInput.build(city, cfg, grid=city.grid))


def bound_routes(city: City, routes: list[ReportRoute], rules: list[Any] | None = None):
    """Set each route's own `lower_bound_m` (one bound per distinct rule: headings and, per `rules`, the paper
    rule's inspect distance; camera routes get none) and return the page's: the smallest, which bounds every
    route on the page (a route of 4 headings is one of 8 too). None when no route has a paper-rule bound."""
    from .config import EnvConfig

    rules = rules or [None] * len(routes)
    bounds: dict[tuple[int, float], Any] = {}
    for route, rule in zip(routes, rules):
        if rule is not None and rule.inspection == "camera":
            continue
        key = (route.headings, (rule or EnvConfig()).inspect_distance)
        if key not in bounds:
            bounds[key] = compute_lower_bound(city, *key)
        route.lower_bound_m = float(bounds[key].total_m)
    return min(bounds.values(), key=lambda b: b.total_m) if bounds else None


def read_route_files(city: City, paths: Iterable[str | Path], headings=4) -> list[tuple[Path, np.ndarray]]:
    """Read route CSVs and look for another city's route (start, field, buildings), without Taichi.
    `headings`: H of every route (4 or 8), or one per route.

    Returns `(path, poses)` per file; raises `RouteError` naming the file and line (`replay_routes` then
    checks every step with the env's own rules).
    """
    from .routes import RouteError, poses_to_actions, read_route_csv

    paths = list(paths)
    per_route = list(headings) if isinstance(headings, (list, tuple)) else [headings] * len(paths)
    loaded = []
    for p, h in zip(paths, per_route):
        poses = read_route_csv(p, city=city, headings=h)  # a file that names another city is refused here
        if len(poses) < 2:
            raise RouteError(f"{p}: only the start pose, nothing was flown")
        inside = np.all((poses[:, :3] >= 0) & (poses[:, :3] < np.array(city.size)), axis=1)
        blocked = ~inside
        blocked[inside] = city.grid[tuple(poses[inside, :3].T)] != EMPTY
        if tuple(int(v) for v in poses[0]) != start_pose(city, h) or blocked.any() or h != 4:
            poses_to_actions(city, poses, grid=city.grid, source=str(p), headings=h)  # raises, naming the line
        loaded.append((Path(p), poses))
    return loaded


def planned_rule(route_path: str | Path):
    """The inspection rule `tools/plan_route.py` recorded in the summary.json beside `route_path` as an
    `EnvConfig` (the camera and its fields, or the paper's rule and its inspect distance); None where there
    is no such file or it records no rule."""
    from .config import CameraConfig, EnvConfig
    from .routes import with_headings

    try:
        data = json.loads(Path(route_path).with_name("summary.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict):
        return None
    headings = data.get("headings") if data.get("headings") in (4, 8) else None
    rule = None
    try:
        if data.get("inspection") == "camera" and isinstance(data.get("camera"), dict):
            rule = EnvConfig(inspection="camera", camera=CameraConfig(**data["camera"]))
        else:
            distance = data.get("inspect_distance_m")
            if isinstance(distance, (int, float)) and distance > 0:
                rule = EnvConfig(inspect_distance=float(distance))
        if headings not in (None, 4):  # the route's world (a summary of 8 headings), with or without a rule
            rule = with_headings(rule or EnvConfig(), headings)
    except (TypeError, ValueError):  # a summary of another version: no rule read from it
        return None
    return rule


def rule_name(cfg) -> str:
    """One line naming an inspection rule (`EnvConfig`), for the page's notes and the tools' output (with the
    headings where they are 8)."""
    eight = f", {headings_of(cfg)} headings" if headings_of(cfg) != 4 else ""
    if cfg.inspection == "camera":
        c = cfg.camera
        gsd = f", GSD <= {c.required_gsd_mm:g} mm/px" if c.required_gsd_mm is not None else ""
        pitch = f", pitch {c.pitch_deg:g} deg" if c.pitch_deg else ""
        return (f"camera ({c.hfov_deg:g} deg, {c.width_px} x {c.height_px} px, {c.min_range_m:g}-{c.max_range_m:g} m, "
                f"incidence <= {c.max_incidence_deg:g} deg{gsd}{pitch}{eight})")
    return f"paper (forward ray within {cfg.inspect_distance:g} m{eight})"


def replay_routes(city: City, loaded: list[tuple[Path, np.ndarray]], *, one_building: bool = False,
                  progress: Callable[[str], None] | None = None, rules=None) -> list[ReportRoute]:
    """Replay `read_route_files`' routes with the env's own rule in a one-env `InspectionEnv` per rule
    (`RouteError` naming the file and line for a step the env refuses). `rules`: the inspection rule
    (`EnvConfig`; its `one_building` is `one_building`; its headings the routes' H, as read) of all routes,
    or one per route, None the paper's default. Needs Taichi initialised."""
    from dataclasses import replace

    from .config import EnvConfig
    from .env import InspectionEnv
    from .routes import Replay, poses_to_actions, replay_route

    per_route = list(rules) if isinstance(rules, (list, tuple)) else [rules] * len(loaded)
    envs: dict[Any, Any] = {}
    routes = []
    for name, (p, poses), rule in zip(_route_names([p for p, _ in loaded]), loaded, per_route):
        cfg = replace(rule or EnvConfig(), one_building=one_building)
        key = repr(cfg)
        if key not in envs:
            envs[key] = InspectionEnv(city, 1, cfg, quality=cfg.inspection == "camera")
        env = envs[key]
        if progress:
            progress(f"replay {name}")
        if cfg.inspection == "camera":
            headings = headings_of(cfg)
            step = env.replay_steps(poses_to_actions(city, poses, source=str(p), headings=headings))
            replay = Replay(step, path_length_m(poses), len(poses) - 1, turn_count(poses, headings))
        else:
            replay = replay_route(env, poses, source=str(p))
        routes.append(ReportRoute.from_replay(name, poses, replay, env, file=str(p), inspection=rule_name(cfg)))
    return routes


def replay_route_files(city: City, paths: Iterable[str | Path], *, one_building: bool = False,
                       rules=None) -> list[ReportRoute]:
    """`replay_routes(city, read_route_files(city, paths))`: route CSVs as `ReportRoute`s, read with the
    headings of their rules."""
    paths = list(paths)
    per_route = list(rules) if isinstance(rules, (list, tuple)) else [rules] * len(paths)
    loaded = read_route_files(city, paths, [headings_of(r) for r in per_route])
    return replay_routes(city, loaded, one_building=one_building, rules=rules)


def _route_names(paths: list[Path]) -> list[str]:
    """Short unique names: the file name, or parent/file where two files share a name."""
    names = [p.stem for p in paths]
    if len(set(names)) < len(names):
        names = [f"{p.parent.name}/{p.stem}" for p in paths]
    if len(set(names)) < len(names):
        names = [f"{n} ({i + 1})" for i, n in enumerate(names)]
    return names


# ------------------------------------------------------------------------------------------ headless browser

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
CHROMIUM_FLAGS = ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--hide-scrollbars", "--use-angle=swiftshader", "--enable-unsafe-swiftshader")
"""Headless Chromium as root with no GPU: WebGL 2 runs on SwiftShader (ANGLE), which must be opted into."""


def missing_browser() -> str | None:
    """Why `headless_chromium` cannot start here (a sentence), or None when it can."""
    missing = [str(p) for p in (CHROMIUM, CHROMEDRIVER) if not p.exists()]
    if missing:
        return f"headless Chromium is not installed: missing {', '.join(missing)} (Debian packages chromium, chromium-driver)"
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (the extra `test`: pip install selenium)"
    return None


@contextmanager
def headless_chromium(width: int = 1400, height: int = 860):
    """A selenium Chrome driver on headless Chromium with a fresh profile and the console log kept."""
    reason = missing_browser()
    if reason:
        raise ReportError(reason)
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    with tempfile.TemporaryDirectory(prefix="report_chromium_") as profile:
        opts = webdriver.ChromeOptions()
        opts.binary_location = str(CHROMIUM)
        for flag in (*CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--window-size={width},{height}"):
            opts.add_argument(flag)
        opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
        driver = webdriver.Chrome(options=opts, service=Service(str(CHROMEDRIVER)))
        try:
            driver.set_page_load_timeout(120)
            driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride",  # the page gets exactly width x height
                                   {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False})
            yield driver
        finally:
            driver.quit()


def open_report(driver, html_path: str | Path, timeout_s: float = 60.0) -> None:
    """Load a report and wait for its first frame; `ReportError` on a console error or a timeout."""
    driver.get(Path(html_path).resolve().as_uri())
    end = time.monotonic() + timeout_s
    while not driver.execute_script("return !!(window.report && window.report.ready)"):
        if time.monotonic() > end:
            raise ReportError(f"{html_path}: the page was not ready after {timeout_s:g} s")
        time.sleep(0.1)
    errors = [e["message"] for e in driver.get_log("browser") if e["level"] == "SEVERE"]
    if errors:
        raise ReportError(f"{html_path}: the page logged an error: {errors[0]}")


def screenshot(html_path: str | Path, png_path: str | Path, *, size: tuple[int, int] = (1600, 900),
               at: float = 1.0, view: str = "oblique") -> None:
    """A PNG of the report in headless Chromium, the slider at fraction `at` of the flight, from `view`."""
    if not 0.0 <= at <= 1.0:
        raise ReportError(f"the slider position must be in [0, 1], got {at}")
    with headless_chromium(*size) as driver:
        open_report(driver, html_path)
        driver.execute_script(f"window.report.view({json.dumps(view)});"
                              f"window.report.setTime({at} * Number(document.getElementById('time').max));")
        time.sleep(0.5)  # two frames: the one asked for and the compositor's
        if not driver.save_screenshot(str(png_path)):
            raise OSError(f"{png_path}: cannot write the screenshot")
