"""Generate city files: random layouts, the paper's curriculum, or an import of GeoJSON footprints.

    python tools/city_gen.py -o cities/my.json -n 60 --seed 1            # paper-like 10 x 10 x 8 m boxes
    python tools/city_gen.py -o big.json -n 300 --size 600 600 40 --style clustered --height 6 24
    python tools/city_gen.py -o shapes.json --shapes box L U courtyard --width 12 24 --depth 12 24
    python tools/city_gen.py --from-geojson district.geojson -o cities/district.json
    python tools/city_gen.py --from-geojson city.geojson -o c.json --size 400 400 130 --max-height 120 \\
        --start 24.94 60.17 2
    python tools/city_gen.py --curriculum-from cities/paper60.json -o cities/curriculum_paper.json
    python tools/city_gen.py --plot cities/paper60.json                 # only the PNG

Every city is written with a top-down PNG beside it (same name, .png). Errors print one line and exit 1.
"""

from __future__ import annotations

import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, Optional

import tyro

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
from taichi_city.geo import GeoError
from taichi_city.geojson import (
    DEFAULT_HEADROOM_M,
    NOTE_KINDS,
    GeoJSONError,
    as_feature_collection,
    city_from_geojson,
    load_geojson,
    summarize,
)

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULTS = LayoutParams()
NOTES_PER_KIND = 50
"""Notes of one kind printed before the rest of that kind is one line with their count (--all-notes: all)."""
MODE = tyro.conf.create_mutex_group(required=False, title="mode (at most one; default: a random layout)")

Style = Literal[STYLES]  # type: ignore[valid-type]
Shape = Literal[SHAPES]  # type: ignore[valid-type]


def _hint(text: str) -> str:
    return f"(default: {text})"


@dataclass
class Args:
    """Write a city JSON file and a top-down PNG beside it (footprints shaded by height, start marked).
    Without a mode option, places N buildings at random; lengths are whole metres."""

    from_geojson: Annotated[Optional[Path], MODE, tyro.conf.arg(metavar="FILE", help_behavior_hint="")] = None
    """import a GeoJSON FeatureCollection (or one Feature or geometry) of building (Multi)Polygons in WGS84 lon/lat:
    height from 'height' (m, or feet: '40 ft', "40'"),
    else 'building:levels' x 3 m, else --default-height; 'min_height' / 'building:min_level' lift a part off the
    ground. Every problem is a note and what can be imported is (see the README's rules); --strict refuses"""
    curriculum_from: Annotated[Optional[Path], MODE, tyro.conf.arg(metavar="CITY", help_behavior_hint="")] = None
    """write the paper's curriculum stages (three walls, then 1, 2, 3, 10, 20, 30, 60 buildings) of CITY into
    --stage-dir, and the manifest to -o"""
    plot: Annotated[Optional[Path], MODE, tyro.conf.arg(metavar="CITY", help_behavior_hint="")] = None
    """only draw the PNG of an existing city file"""
    out: Annotated[Optional[Path], tyro.conf.arg(aliases=("-o",), metavar="FILE", help_behavior_hint="")] = None
    """output city JSON (the manifest with --curriculum-from); required except with --plot. A symbolic link is
    refused (it would write onto another file)"""
    name: Annotated[Optional[str], tyro.conf.arg(metavar="NAME", help_behavior_hint="")] = None
    """city name (default: the output file's stem)"""
    no_png: bool = False
    """do not write the PNG"""

    # random layout
    buildings: Annotated[int, tyro.conf.arg(aliases=("-n",))] = DEFAULTS.n_buildings
    """number of buildings"""
    size: Annotated[Optional[tuple[int, int, int]], tyro.conf.arg(
        metavar="X Y Z", help_behavior_hint=_hint(f"{' '.join(map(str, DEFAULTS.size))}; with --from-geojson "
                                                  f"the footprints' extent"))] = None
    """field size in metres (Z must leave at least 1 m above the tallest building). With --from-geojson: a field
    of X by Y centred on --start if given, else on the footprints (those crossing its edge are cut 1 m inside it,
    those outside dropped, each with a note), and a ceiling of Z (a building that reaches Z - 1 m is cut there, marked
    clipped and stands to the ceiling)"""
    seed: int = DEFAULTS.seed
    """random seed (at least 0): same options and seed, same file"""
    style: Style = DEFAULTS.style
    """uniform: any free spot alike; grid: buildings inside blocks between streets; clustered: spots around
    random centres"""
    gap: int = DEFAULTS.gap
    """minimum free strip between two buildings, along x or y (at least 1)"""
    margin: int = DEFAULTS.margin
    """minimum distance from a building to the field's sides (at least 1; also used around imported
    footprints)"""
    width: Annotated[tuple[int, ...], tyro.conf.arg(metavar="M [M]")] = tuple(sorted(set(DEFAULTS.width)))
    """footprint along x: one value (fixed) or MIN MAX (drawn uniformly)"""
    depth: Annotated[tuple[int, ...], tyro.conf.arg(metavar="M [M]")] = tuple(sorted(set(DEFAULTS.depth)))
    """footprint along y: one value or MIN MAX"""
    height: Annotated[tuple[int, ...], tyro.conf.arg(metavar="M [M]")] = tuple(sorted(set(DEFAULTS.height)))
    """building height: one value or MIN MAX"""
    shapes: tuple[Shape, ...] = tuple(DEFAULTS.shapes)
    """shapes drawn uniformly per building; L, U and courtyard are unions of boxes inside the footprint and need
    footprints of at least 3 m"""
    block: int = DEFAULTS.block
    """grid style: block side"""
    street: int = DEFAULTS.street
    """grid style: street width"""
    clusters: int = DEFAULTS.clusters
    """clustered style: number of clusters"""
    spread: float = DEFAULTS.spread
    """clustered style: standard deviation of a building's distance to its cluster centre (m)"""
    start: Annotated[Optional[tuple[float, ...]], tyro.conf.arg(
        metavar="X Y Z | LON LAT [ALT]",
        help_behavior_hint=_hint(f"{' '.join(f'{c:g}' for c in DEFAULTS.start)}, the field's corner"))] = None
    """drone start: a voxel centre X Y Z in local metres (coordinates ending in .5; kept free of buildings), or
    with --from-geojson LON LAT [ALT] in WGS84 degrees and metres above the ground (snapped to its voxel's
    centre; it must be in the field and not inside a building)"""
    cell: Annotated[tuple[int, int], tyro.conf.arg(metavar="W H")] = tuple(DEFAULTS.cell)
    """facade cell width and height"""

    # GeoJSON import
    default_height: int = DEFAULT_FOOTPRINT_HEIGHT_M
    """height of a feature with neither 'height' nor 'building:levels'"""
    headroom: int = DEFAULT_HEADROOM_M
    """free air above the tallest imported building"""
    max_height: Annotated[Optional[int], tyro.conf.arg(metavar="M", help_behavior_hint="(default: no cap)")] = None
    """altitude cap for the import (e.g. 120 m): the ceiling is the cap plus --headroom; a taller building is cut
    there, marked clipped and stands to the ceiling, so nothing flies over it (a cap below every building is
    refused)"""
    strict: bool = False
    """refuse a GeoJSON file at its first problem instead of importing what can be imported (what --size and
    --max-height cut is no problem of the file)"""
    keep_untagged: bool = False
    """import the footprints without tags of a file whose other features are tagged (OSM buildings merged with an
    untagged footprint dataset); by default they are skipped, with a note, as no buildings"""
    all_notes: bool = False
    """print every note of the import (default: at most 50 of each kind, then one line with the count of the rest:
    a file of a million untagged footprints prints a million alike)"""
    align: Annotated[str, tyro.conf.arg(metavar="auto|none|DEG")] = "auto"
    """turn the grid of an import: auto = along the dominant wall direction (walls on the grid are flat rows of
    voxel faces, flown straight), none = x east and y north, or DEG counter-clockwise from east; kept in the
    city as rotation_deg for mission files"""

    # curriculum
    stage_dir: Annotated[Optional[Path], tyro.conf.arg(metavar="DIR", help_behavior_hint="")] = None
    """where the stage cities go (default: a 'curriculum' folder beside the manifest)"""


class ArgError(ValueError):
    """A command-line argument that breaks a rule; the message names it."""


LAYOUT_ONLY = ("buildings", "style", "gap", "width", "depth", "height", "shapes", "block", "street", "clusters",
               "spread")
"""Options of the random layout that an import would ignore (so a --height 30 meant for untagged footprints would
be lost without a word)."""
DEFAULT_ARGS = Args()


def parse_args(argv: list[str] | None = None) -> Args:
    """Parse and check the arguments; `ArgError` (one line) for a broken rule."""
    args = tyro.cli(Args, prog="city_gen.py", args=argv, config=(tyro.conf.FlagCreatePairsOff,))
    if args.out is None and args.plot is None:
        raise ArgError("-o/--out is required (except with --plot)")
    for opt in ("width", "depth", "height"):
        values = getattr(args, opt)
        if len(values) not in (1, 2):
            raise ArgError(f"--{opt} takes one value or MIN MAX, got {len(values)} values")
    if args.seed < 0:
        raise ArgError(f"--seed must be at least 0, got {args.seed}")
    if args.start is not None:
        wanted = (2, 3) if args.from_geojson is not None else (3,)
        if len(args.start) not in wanted:
            form = "LON LAT [ALT] with --from-geojson" if args.from_geojson is not None else "X Y Z"
            raise ArgError(f"--start takes {form}, got {len(args.start)} values")
    if args.max_height is not None and args.from_geojson is None:
        raise ArgError("--max-height applies to --from-geojson only")
    if args.align != "auto" and args.from_geojson is None:
        raise ArgError("--align applies to --from-geojson only")
    if args.from_geojson is not None:
        given = [f for f in LAYOUT_ONLY if getattr(args, f) != getattr(DEFAULT_ARGS, f)]
        if given:
            names = ", ".join("--" + f.replace("_", "-") for f in given)
            raise ArgError(f"{names} {'apply' if len(given) > 1 else 'applies'} to a random layout, not to "
                           f"--from-geojson: an import takes its footprints and heights from the file "
                           f"(--default-height sets the height of a feature without one)")
    return args


def check_out(path: Path) -> None:
    """Refuse to write through a symbolic link or onto a directory (`OSError` names the path)."""
    for p in (path, path.with_suffix(".png")):
        if p.is_symlink():
            raise OSError(f"{p}: is a symbolic link (to {os.readlink(p)}); refusing to write through it")
        if p.is_dir():
            raise OSError(f"{p}: is a directory")


def write_text(path: Path, text: str) -> None:
    """Write atomically: a temporary file beside `path`, then a rename (which replaces a link, never follows it)."""
    check_out(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)  # mkstemp's 0600 would make the city private; open() gives 0666 less the umask
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_city(data: dict, path: Path, png: bool) -> City:
    """Validate, write the JSON (and the PNG beside it) and return the city."""
    city = city_from_dict(data, source=str(path))
    write_text(path, dumps_rows(data))
    if png:
        plot_city(city, path.with_suffix(".png"))
    return city


def plural(n: int, noun: str) -> str:
    """"1 building", "2 buildings"."""
    return f"{n:,} {noun}{'' if n == 1 else 's'}"


def relative(path: Path) -> str:
    """`path` relative to the repository root (as the curriculum manifest records it)."""
    return Path(os.path.relpath(path.resolve(), REPO_ROOT)).as_posix()


def run(args: Args) -> None:
    png = not args.no_png
    if args.plot is not None:
        out = args.plot.with_suffix(".png")
        check_out(out)
        plot_city(load_city(args.plot), out)
        print(f"wrote {out}")
        return
    name = args.name or args.out.stem
    check_out(args.out)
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
        write_text(args.out, dumps_rows(manifest, "stages"))
        print(f"wrote {args.out}")
        return
    summary = ""
    if args.from_geojson is not None:
        geojson = load_geojson(args.from_geojson)
        try:
            data, notes = city_from_geojson(
                geojson, name, str(args.from_geojson), margin=args.margin, headroom=args.headroom,
                default_height=args.default_height, cell=args.cell, strict=args.strict, size=args.size,
                start=args.start, max_height=args.max_height, align=args.align, keep_untagged=args.keep_untagged)
        except GeoJSONError as e:
            print_notes(e.notes, args.all_notes)
            raise
        print_notes(notes, args.all_notes)
        counts = ", ".join(f"{kind} {n}" for kind, n in summarize(notes).items()) or "no notes"
        n_features = len(as_feature_collection(geojson)["features"])
        turned = data.get("rotation_deg", 0.0)
        summary = (f"; {plural(n_features, 'feature')}, notes: {counts}; grid "
                   + ((f"turned {turned:g} degrees from east" + (" along the walls (--align none keeps x east)"
                                                                        if args.align == "auto" else ""))
                      if turned else "x east"))
    else:
        params = LayoutParams(
            n_buildings=args.buildings, size=args.size or DEFAULTS.size, seed=args.seed, style=args.style,
            gap=args.gap, margin=args.margin, width=(args.width[0], args.width[-1]),
            depth=(args.depth[0], args.depth[-1]), height=(args.height[0], args.height[-1]),
            shapes=tuple(args.shapes), block=args.block, street=args.street, clusters=args.clusters,
            spread=args.spread, start=args.start or DEFAULTS.start, cell=args.cell, name=name,
        )
        data = generate_city(params, progress=args.buildings >= PROGRESS_MIN_BUILDINGS)
    city = write_city(data, args.out, png)
    print(f"wrote {args.out} ({plural(len(city.buildings), 'building')}, field {list(city.size)})"
          + (f" and {args.out.with_suffix('.png')}" if png else "") + summary)


def print_notes(notes: list, every: bool = False) -> None:
    """The import's notes on stderr, at most `NOTES_PER_KIND` of each kind unless `every`, then per kind one line
    with the count of those not shown."""
    seen: dict[str, int] = {}
    for note in notes:
        seen[note.kind] = seen.get(note.kind, 0) + 1
        if every or seen[note.kind] <= NOTES_PER_KIND:
            print(f"note: {note}", file=sys.stderr)
    for kind, n in seen.items():
        if not every and n > NOTES_PER_KIND:
            print(f"note: ... and {n - NOTES_PER_KIND:,} more '{kind}' notes ({NOTE_KINDS.get(kind, kind)}); "
                  f"--all-notes prints every one", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    try:
        run(parse_args(argv))
    except (ArgError, CityGenError, CityError, GeoJSONError, GeoError, OSError) as e:
        print(f"city_gen.py: error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
