"""Export what a route inspected: coverage.ply, route.ply, coverage.png / coverage_top.png, coverage.json.

    python tools/export_coverage.py --city cities/paper60.json --route ROUTE.csv --out DIR

The route is replayed with the environment's own inspection rule (`taichi_city.routes.replay_route`);
the files are described in `taichi_city/export.py`. Bad input (city, route) ends with a one-line message
and exit status 2.

`--demo-route N` flies a hand-made demo instead of a route file (it is written to DIR/route.csv): climb
above the roofs, fly to each of the N buildings nearest the start, and circle each one at 2.5 m from its
walls, facing them, once per cell row. It is a picture, not a planner.

`--inspection camera` replays under the camera model (`--camera.*`, default: the camera of issue 11):
coverage.ply gains per-point `gsd_mm` and `incidence_deg`, coverage.json the share of cells at the
required GSD. A camera that cannot work is refused in one line.

`--headings 8` replays a route of the 8-heading world (45 degree yaws, diagonal moves; the route file does not
say which world it is of); the demo route then turns in 45 degree steps.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

from taichi_city.city import EMPTY, City, CityError, load_city
from taichi_city.config import INSPECTIONS, CameraConfig
from taichi_city.export import DEFAULT_IMAGE_SIZE, DEFAULT_POINTS_PER_M, ExportError, export_coverage
from taichi_city.routes import RouteError, start_pose, write_route_csv

RING_GAP_VOXELS = 2
"""Free voxels between a wall and the demo loop: the drone's centre is 2.5 m from the wall."""


class CameraArgs(CameraConfig):
    """`CameraConfig` as parsed, checked in `run` (one line naming the field)."""

    def __post_init__(self) -> None:
        pass


@dataclass
class Args:
    city: Path
    """City file (JSON)."""
    out: Path
    """Folder to write the files into (created if missing)."""
    route: Path | None = None
    """Route CSV (header step,x,y,z,yaw_deg), starting at the city's start pose."""
    demo_route: int = 0
    """Instead of --route: a hand-made demo loop around this many buildings nearest the start."""
    size: tuple[int, int] = DEFAULT_IMAGE_SIZE
    """Width and height of coverage.png and coverage_top.png, pixels."""
    one_building: bool = False
    """Count only the current building's cells until it is complete (the paper's training rule). Off by
    default: every cell the forward ray sees within range counts, since the export shows what the route saw."""
    points_per_m: int = DEFAULT_POINTS_PER_M
    """Points per metre along each side of a 1 m voxel face in coverage.ply (s x s per face)."""
    renderer: Literal["auto", "open3d", "matplotlib", "none"] = "auto"
    """Pictures: Open3D offscreen (matplotlib if it cannot start), only one of them, or none."""
    device: Literal["cpu", "cuda"] = "cpu"
    """Taichi backend for the replay."""
    inspection: Literal[INSPECTIONS] = "paper"  # type: ignore[valid-type]
    """Inspection rule of the replay: the paper's forward ray, or the camera of --camera.*."""
    camera: CameraArgs = CameraArgs()
    """The camera of --inspection camera."""
    headings: Literal[4, 8] | None = None
    """Headings of the route's world: 4, or 8 (45 degree yaws and diagonal moves); default: the one plan_route
    recorded in the summary.json beside --route, else 4."""


def demo_route(city: City, grid: np.ndarray, n_buildings: int, headings: int = 4) -> np.ndarray:
    """Voxel poses `(T, 4)` (yaw indices of `headings`) of the demo loop described in the module docstring."""
    g = RING_GAP_VOXELS + 1
    transit_k = max(b.bounds().max[2] for b in city.buildings) + 1
    if transit_k >= city.size[2]:
        raise ExportError(f"no room above the roofs of {city.name!r} for the demo route")
    poses = [start_pose(city, headings)]

    def go(axis: int, target: int) -> None:
        i, j, k, yaw = poses[-1]
        p = [i, j, k]
        while p[axis] != target:
            p[axis] += 1 if target > p[axis] else -1
            poses.append((*p, yaw))

    def face(quarter: int) -> None:  # face the quarter's axis direction (yaw 90 * quarter degrees)
        while poses[-1][3] != quarter * headings // 4:
            i, j, k, y = poses[-1]
            poses.append((i, j, k, (y + 1) % headings))

    free_column = np.all(grid == EMPTY, axis=2)
    loops = []
    for b_id, b in enumerate(city.buildings):
        lo, hi = b.bounds().min, b.bounds().max
        x0, y0, x1, y1 = lo[0] - g, lo[1] - g, hi[0] + g - 1, hi[1] + g - 1
        if x0 < 0 or y0 < 0 or x1 >= city.size[0] or y1 >= city.size[1]:
            continue
        ring = np.zeros_like(free_column)
        ring[x0 : x1 + 1, [y0, y1]] = True
        ring[[x0, x1], y0 : y1 + 1] = True
        if free_column[ring].all():
            loops.append((b_id, (x0, y0, x1, y1), hi[2]))
    start = np.array(city.start_voxel[:2])
    loops.sort(key=lambda lp: np.hypot(*(np.array(lp[1][:2]) - start)))
    loops = loops[:n_buildings]
    if not loops:
        raise ExportError(f"no building of {city.name!r} has a free loop around it for the demo route")
    for _, (x0, y0, x1, y1), height in loops:
        go(2, transit_k)
        go(0, x0)
        go(1, y0)
        go(2, 1)
        for k in range(1, height, city.cell[1]):
            go(2, k)
            for yaw, axis, target in ((1, 0, x1), (2, 1, y1), (3, 0, x0), (0, 1, y0)):
                face(yaw)
                go(axis, target)
    return np.array(poses, dtype=np.int64)


def run(args: Args) -> int:
    if (args.route is None) == (args.demo_route <= 0):
        raise ExportError("give either --route ROUTE.csv or --demo-route N")
    camera = None
    if args.inspection == "camera":
        problem = args.camera.problem()
        if problem:
            raise ExportError(problem)
        camera = CameraConfig(**{f: getattr(args.camera, f) for f in CameraConfig.__dataclass_fields__})
    city = load_city(args.city)
    from taichi_city.export import replay_route_file
    from taichi_city.runtime import init_taichi

    init_taichi(args.device)
    route = args.route
    if args.headings is None:
        from taichi_city.report import planned_rule
        from taichi_city.routes import headings_of

        args.headings = headings_of(planned_rule(route)) if route is not None else 4
    if route is None:
        route = args.out / "route.csv"
        demo = demo_route(city, city.voxelize(), args.demo_route, args.headings)
        write_route_csv(route, demo, headings=args.headings)
    poses, replay, env = replay_route_file(city, route, one_building=args.one_building, camera=camera,
                                           headings=args.headings)
    quality = dict(quality=env.cell_quality(0), required_gsd_mm=camera.required_gsd_mm) if camera else {}
    summary = export_coverage(
        args.out, city, replay.inspected, poses, cells=env.cells, inspected_step=replay.inspected_step,
        image_size=args.size, points_per_m=args.points_per_m, renderer=args.renderer, headings=args.headings,
        extra={"route": str(route), "one_building": args.one_building, "inspection": args.inspection,
               "headings": args.headings}, **quality,
    )
    print(summary.text())
    return 0


def main() -> None:
    args = tyro.cli(Args, description=__doc__.split("\n\n")[0])
    try:
        sys.exit(run(args))
    except (CityError, RouteError, ExportError, OSError) as e:
        print(f"export_coverage: error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
