"""Facade cells on the true walls against voxel-face cells: a turned square and the imported cities.

    python tools/bench_walls.py                           # the 28 m square at 0-60 degrees, cities/geojson/*.json
    python tools/bench_walls.py --angles 0 45 --cities           # the squares only
    python tools/bench_walls.py --headings 4 8 --kinds wall      # the sweep with 4 and with 8 headings

One row per (city, cells, headings): `voxel` cuts every exposed voxel face into cells (what footprints had
before wall cells, `facades.build_facade_cells` without buildings), `wall` is `City.cells` (footprint edges
cut along the real walls). Columns: cells, their area, the exposed facade area of the real geometry (each
footprint's outline, less what touching footprints cover, layer by layer; box buildings: their voxel faces),
and the paper-rule sweep (`plan_route`, 2-opt order, `--sweeps`) at `EnvConfig.headings` H: coverage, path, turns, the
lower bound, the gap to it, and for a turned square the path over the 0 degree square's at the same H and
cells (`turned/aligned`, when 0 is among the angles).
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely
import tyro
from shapely import affinity

from taichi_city.city import City, city_from_dict, load_city
from taichi_city.config import EnvConfig
from taichi_city.facades import FacadeCells, build_facade_cells, exposed_faces
from taichi_city.planners import SWEEPS, PlanInput, build_view_table, lower_bound, plan_route

ROOT = Path(__file__).resolve().parents[1]
GEOJSON = ROOT / "cities" / "geojson"


def turned_square(angle_deg: float, side_m: float = 28.0, height_m: int = 8, field_m: int = 64) -> City:
    """One `side_m` square footprint turned by `angle_deg` about the middle of a `field_m` square field,
    the start in the field's corner (the issue's case: 4 x 28 x 8 m of facade, 448 cells of 1 x 2 m)."""
    c = field_m / 2
    square = shapely.box(c - side_m / 2, c - side_m / 2, c + side_m / 2, c + side_m / 2)
    ring = np.round(np.asarray(affinity.rotate(square, angle_deg, origin=(c, c)).exterior.coords)[:-1], 6)
    return city_from_dict({"name": f"square_{angle_deg:g}deg", "size": [field_m, field_m, 2 * height_m],
                           "cell": [1, 2], "start": [0.5, 0.5, 0.5],
                           "buildings": [{"footprint": ring.tolist(), "height": height_m}]})


def cell_area_m2(cells: FacadeCells) -> float:
    """Wall cells: segment length x row height; voxel cells: their faces (1 m^2 each)."""
    faces = np.bincount(cells.slot_cell[cells.slot_cell >= 0], minlength=cells.n)
    wall = cells.is_wall
    return float((np.hypot(cells.span[wall, 0], cells.span[wall, 1]) * cells.height[wall]).sum() + faces[~wall].sum())


def exposed_area_m2(city: City) -> float:
    """The facade area of the real geometry: per footprint and layer, its outline less the footprints of
    the other buildings in that layer (touching walls are no facade); box buildings by their voxel faces."""
    polys = [shapely.Polygon(b.footprint.outer, list(b.footprint.holes)) if b.footprint else None
             for b in city.buildings]
    tree_ids = [i for i, p in enumerate(polys) if p is not None]
    tree = shapely.STRtree([polys[i].buffer(0.01) for i in tree_ids])
    total = 0.0
    for b, (building, poly) in enumerate(zip(city.buildings, polys)):
        if poly is None:
            continue
        fp, fps = building.footprint, [x.footprint for x in city.buildings]
        near = [tree_ids[n] for n in tree.query(poly) if tree_ids[n] != b]
        cache: dict[frozenset, float] = {}
        for k in range(fp.bottom, fp.height):
            others = frozenset(o for o in near if fps[o].bottom <= k < fps[o].height)
            if others not in cache:
                cover = shapely.union_all([polys[o] for o in others]).buffer(0.01) if others else None
                cache[others] = poly.boundary.difference(cover).length if cover is not None else poly.boundary.length
            total += cache[others]
    grid = city.grid
    boxes = np.array([b.footprint is None for b in city.buildings] + [False])
    total += sum(int(boxes[grid[v[:, 0], v[:, 1], v[:, 2]]].sum()) for v in exposed_faces(grid))
    return total


def row(city: City, kind: str, inp: PlanInput, aligned: dict, sweep: str = "loops") -> str:
    """One table row; `aligned` keeps the 0 degree square's path per (kind, headings, sweep) for the ratio
    column."""
    plan = plan_route(city, "2opt", inp=inp, sweep=sweep)
    bound = lower_bound(inp)
    path = plan.path_length_m
    ratio = ""
    if city.name.startswith("square_"):
        if city.name == "square_0deg":
            aligned[kind, inp.headings, sweep] = path
        if (kind, inp.headings, sweep) in aligned:
            ratio = f"{path / aligned[kind, inp.headings, sweep]:.3f}"
    return (f"| {city.name} | {kind} | {inp.headings} | {sweep} | {inp.cells.n:,} | {cell_area_m2(inp.cells):,.0f} | "
            f"{exposed_area_m2(city):,.0f} | "
            f"{plan.coverage:.1%} | {path:,.1f} | {plan.turns:,} | {bound.total_m:,} | "
            f"{path / bound.total_m - 1:+.1%} | {ratio} |")


@dataclass
class WallsArgs:
    angles: tuple[float, ...] = (0.0, 10.0, 22.5, 30.0, 45.0, 60.0)
    """turns of the 28 m square, degrees"""
    cities: tuple[Path, ...] = field(default_factory=lambda: tuple(sorted(GEOJSON.glob("*.json"))))
    """city files"""
    kinds: tuple[str, ...] = ("voxel", "wall")
    """which cells: voxel (voxel faces only), wall (City.cells)"""
    headings: tuple[int, ...] = (4, 8)
    """EnvConfig.headings of the sweep and the bound: 4 (the paper's yaws), 8 (45 degrees, diagonal moves)"""
    sweeps: tuple[str, ...] = ("loops",)
    """facade sweeps (planners.SWEEPS): loops, columns, walls, hybrid, best"""


def main(argv: list[str] | None = None) -> int:
    """Numpy only (no Taichi): no `--device`."""
    args = tyro.cli(WallsArgs, args=argv, description=__doc__.split("\n\n")[0])
    bad = sorted(set(args.kinds) - {"voxel", "wall"})
    if bad:
        print(f"error: --kinds takes voxel and wall, got {', '.join(bad)}", file=sys.stderr)
        return 2
    bad_h = sorted(set(args.headings) - {4, 8})
    if bad_h or not args.headings:
        print(f"error: --headings takes 4 and 8, got {', '.join(map(str, bad_h)) or 'nothing'}", file=sys.stderr)
        return 2
    bad_s = sorted(set(args.sweeps) - set(SWEEPS))
    if bad_s or not args.sweeps:
        print(f"error: --sweeps takes {', '.join(SWEEPS)}, got {', '.join(bad_s) or 'nothing'}", file=sys.stderr)
        return 2
    cities = [turned_square(a) for a in args.angles]
    for path in args.cities:
        try:
            cities.append(load_city(path))
        except (OSError, ValueError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    print("| city | cells | H | sweep | count | cell area m² | exposed facade m² | coverage | path m | turns | "
          "lower bound m | gap | turned/aligned |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    aligned: dict = {}
    for city in cities:
        for h in args.headings:
            cfg = EnvConfig(headings=h)
            inp = PlanInput.build(city, cfg, grid=city.grid)
            for kind in args.kinds:
                if kind == "voxel":
                    voxel = build_facade_cells(inp.grid, city.cell)
                    table = build_view_table(inp.grid, voxel, cfg.inspect_distance, h)
                    use = dataclasses.replace(inp, cells=voxel, table=table)
                else:
                    use = inp
                for sweep in args.sweeps:
                    print(row(city, kind, use, aligned, sweep), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
