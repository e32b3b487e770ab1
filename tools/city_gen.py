"""Generate city files: random layouts, the paper's curriculum, or an import of GeoJSON footprints.

    python tools/city_gen.py -o cities/my.json -n 60 --seed 1            # paper-like 10 x 10 x 8 m boxes
    python tools/city_gen.py -o big.json -n 300 --size 600 600 40 --style clustered --height 6 24
    python tools/city_gen.py -o shapes.json --shapes box L U courtyard --width 12 24 --depth 12 24
    python tools/city_gen.py --from-geojson district.geojson -o cities/district.json
    python tools/city_gen.py --curriculum-from cities/paper60.json -o cities/curriculum_paper.json
    python tools/city_gen.py --plot cities/paper60.json                 # only the PNG

Every city is written with a top-down PNG beside it (same name, .png). Errors print one line and exit 1.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from taichi_city.city import DEFAULT_FOOTPRINT_HEIGHT_M, City, CityError, city_from_dict, load_city
from taichi_city.citygen import (
    PROGRESS_MIN_BUILDINGS,
    SHAPES,
    STYLES,
    CityGenError,
    LayoutParams,
    curriculum_stages,
    dumps_rows,
    generate_city,
    plot_city,
)
from taichi_city.geojson import DEFAULT_HEADROOM_M, GeoJSONError, city_from_geojson, load_geojson

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULTS = LayoutParams()


class _DefaultsHelp(argparse.ArgumentDefaultsHelpFormatter):
    """Shows "(default: ...)" only for options that have a default value (not None, where the help says
    what happens without the option)."""

    def _get_help_string(self, action):
        return action.help if action.default is None else super()._get_help_string(action)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="city_gen.py",
        description="Write a city JSON file and a top-down PNG beside it (footprints shaded by height, start "
                    "marked). Without a mode option, places N buildings at random; lengths are whole metres.",
        formatter_class=_DefaultsHelp,
    )
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--from-geojson", metavar="FILE", type=Path,
                      help="import a GeoJSON FeatureCollection of building (Multi)Polygons in WGS84 lon/lat: "
                           "height from 'height' (m), else 'building:levels' x 3 m, else --default-height")
    mode.add_argument("--curriculum-from", metavar="CITY", type=Path,
                      help="write the paper's curriculum stages (three walls, then 1, 2, 3, 10, 20, 30, 60 "
                           "buildings) of CITY into --stage-dir, and the manifest to -o")
    mode.add_argument("--plot", metavar="CITY", type=Path, help="only draw the PNG of an existing city file")
    p.add_argument("-o", "--out", type=Path, help="output city JSON (the manifest with --curriculum-from); "
                   "required except with --plot")
    p.add_argument("--name", help="city name (default: the output file's stem)")
    p.add_argument("--no-png", action="store_true", help="do not write the PNG")

    g = p.add_argument_group("random layout")
    g.add_argument("-n", "--buildings", type=int, default=DEFAULTS.n_buildings, help="number of buildings")
    g.add_argument("--size", type=int, nargs=3, metavar=("X", "Y", "Z"), default=list(DEFAULTS.size),
                   help="field size in metres (Z must leave at least 1 m above the tallest building)")
    g.add_argument("--seed", type=int, default=DEFAULTS.seed, help="random seed: same options and seed, same file")
    g.add_argument("--style", choices=STYLES, default=DEFAULTS.style,
                   help="uniform: any free spot alike; grid: buildings inside blocks between streets; "
                        "clustered: spots around random centres")
    g.add_argument("--gap", type=int, default=DEFAULTS.gap,
                   help="minimum free strip between two buildings, along x or y (at least 1)")
    g.add_argument("--margin", type=int, default=DEFAULTS.margin,
                   help="minimum distance from a building to the field's sides (at least 1; also used "
                        "around imported footprints)")
    g.add_argument("--width", type=int, nargs="+", metavar="M", default=list(DEFAULTS.width),
                   help="footprint along x: one value (fixed) or MIN MAX (drawn uniformly)")
    g.add_argument("--depth", type=int, nargs="+", metavar="M", default=list(DEFAULTS.depth),
                   help="footprint along y: one value or MIN MAX")
    g.add_argument("--height", type=int, nargs="+", metavar="M", default=list(DEFAULTS.height),
                   help="building height: one value or MIN MAX")
    g.add_argument("--shapes", nargs="+", choices=SHAPES, default=list(DEFAULTS.shapes),
                   help="shapes drawn uniformly per building; L, U and courtyard are unions of boxes "
                        "inside the footprint and need footprints of at least 3 m")
    g.add_argument("--block", type=int, default=DEFAULTS.block, help="grid style: block side")
    g.add_argument("--street", type=int, default=DEFAULTS.street, help="grid style: street width")
    g.add_argument("--clusters", type=int, default=DEFAULTS.clusters, help="clustered style: number of clusters")
    g.add_argument("--spread", type=float, default=DEFAULTS.spread,
                   help="clustered style: standard deviation of a building's distance to its cluster centre (m)")
    g.add_argument("--start", type=float, nargs=3, metavar=("X", "Y", "Z"), default=list(DEFAULTS.start),
                   help="drone start, a voxel centre (coordinates ending in .5); kept free of buildings")
    g.add_argument("--cell", type=int, nargs=2, metavar=("W", "H"), default=list(DEFAULTS.cell),
                   help="facade cell width and height")

    gj = p.add_argument_group("GeoJSON import")
    gj.add_argument("--default-height", type=int, default=DEFAULT_FOOTPRINT_HEIGHT_M,
                    help="height of a feature with neither 'height' nor 'building:levels'")
    gj.add_argument("--headroom", type=int, default=DEFAULT_HEADROOM_M,
                    help="free air above the tallest imported building")

    gc = p.add_argument_group("curriculum")
    gc.add_argument("--stage-dir", type=Path,
                    help="where the stage cities go (default: a 'curriculum' folder beside the manifest)")
    args = p.parse_args(argv)
    if args.out is None and args.plot is None:
        p.error("-o/--out is required")
    for opt in ("width", "depth", "height"):
        values = getattr(args, opt)
        if len(values) > 2:
            p.error(f"--{opt} takes one value or MIN MAX, got {len(values)} values")
        setattr(args, opt, (values[0], values[-1]))
    return args


def write_city(data: dict, path: Path, png: bool) -> City:
    """Validate, write the JSON (and the PNG beside it) and return the city."""
    city = city_from_dict(data, source=str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(dumps_rows(data))
    if png:
        plot_city(city, path.with_suffix(".png"))
    return city


def relative(path: Path) -> str:
    """`path` relative to the repository root (as the curriculum manifest records it)."""
    return Path(os.path.relpath(path.resolve(), REPO_ROOT)).as_posix()


def run(args: argparse.Namespace) -> None:
    png = not args.no_png
    if args.plot is not None:
        out = args.plot.with_suffix(".png")
        plot_city(load_city(args.plot), out)
        print(f"wrote {out}")
        return
    name = args.name or args.out.stem
    if args.curriculum_from is not None:
        source = load_city(args.curriculum_from)
        stage_dir = args.stage_dir or args.out.parent / "curriculum"
        stages = []
        for k, (stage_name, city) in enumerate(curriculum_stages(source)):
            if city is None:
                path, city = args.curriculum_from, source
            else:
                path = stage_dir / f"{k:02d}_{stage_name}.json"
                write_city(city.to_json(), path, png)
            stages.append({"name": stage_name, "city": relative(path), "size": list(city.size),
                           "buildings": len(city.buildings)})
            print(f"stage {k}: {stage_name:<13} {len(city.buildings):>3} buildings  {list(city.size)}  "
                  f"{relative(path)}")
        manifest = {"name": name, "description": f"The paper's curriculum (section 4.1) grown from "
                    f"{relative(args.curriculum_from)}; every stage keeps its buildings at their coordinates",
                    "stages": stages}
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(dumps_rows(manifest, "stages"))
        print(f"wrote {args.out}")
        return
    if args.from_geojson is not None:
        data, notes = city_from_geojson(load_geojson(args.from_geojson), name, str(args.from_geojson),
                                        margin=args.margin, headroom=args.headroom,
                                        default_height=args.default_height, cell=tuple(args.cell))
        for note in notes:
            print(f"note: {note}", file=sys.stderr)
    else:
        params = LayoutParams(
            n_buildings=args.buildings, size=tuple(args.size), seed=args.seed, style=args.style, gap=args.gap,
            margin=args.margin, width=args.width, depth=args.depth, height=args.height, shapes=tuple(args.shapes),
            block=args.block, street=args.street, clusters=args.clusters, spread=args.spread,
            start=tuple(args.start), cell=tuple(args.cell), name=name,
        )
        data = generate_city(params, progress=args.buildings >= PROGRESS_MIN_BUILDINGS)
    city = write_city(data, args.out, png)
    print(f"wrote {args.out} ({len(city.buildings)} buildings, field {list(city.size)})"
          + (f" and {args.out.with_suffix('.png')}" if png else ""))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        run(args)
    except (CityGenError, CityError, GeoJSONError, OSError) as e:
        print(f"city_gen.py: error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
