"""`python -m taichi_city check FILE...`: validate city files, curriculum manifests and route files.

Every file is checked, one line each: what it holds on stdout, or why it is refused on stderr; the exit
status is 1 if any was refused. A manifest (a JSON object with "stages") is checked stage by stage with
the trainer's own validator. A route (`.csv`) is checked against `--city`: it must be readable, name that
city (or no city: older files), start at its start and fly lattice moves outside the buildings.
"""

import argparse
import sys
from pathlib import Path

from .city import City, CityError, load_city, read_json
from .routes import RouteError, path_length_m, poses_to_actions, read_route


def describe_city(path: str) -> str:
    city = load_city(path)
    x, y, z = city.size
    return f"{city.name!r}, {len(city.buildings)} buildings, {city.cells.n} facade cells, field {x} x {y} x {z} m"


def describe_route(path: str, city: City | None, force: bool, headings: int | None = None) -> str:
    if city is None:
        raise RouteError(f"{path}: a route is checked against a city: pass --city CITY.json")
    if headings is None:  # the headings plan_route recorded beside the route, else 4
        from .report import planned_rule
        from .routes import headings_of

        headings = headings_of(planned_rule(path))
    route = read_route(path, headings)
    note = route.check_city(city, path, force)
    poses_to_actions(city, route.poses, source=path, headings=headings)
    metres = path_length_m(route.poses)
    steps = f"route of {len(route.poses) - 1} steps, {metres:,.{0 if metres.is_integer() else 1}f} m"
    if note:
        return f"{steps}, checked against {city.name!r}; warning: {note}"
    return f"{steps}, for {city.name!r}" + ("" if route.city_hash else " (checked: the file names no city)")


def check(path: str, root: Path, city: City | None = None, force: bool = False, headings: int | None = None) -> str:
    if path.lower().endswith(".csv"):
        return describe_route(path, city, force, headings)
    data = read_json(path, "city or manifest")
    if isinstance(data, dict) and "stages" in data:
        from .rl.curriculum import describe_manifest, load_manifest  # the trainer's validator (imports torch)

        return describe_manifest(load_manifest(path, (root,), data))
    return describe_city(path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m taichi_city", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("check", help="validate city files, curriculum manifests and route files")
    p.add_argument("files", nargs="+", help="city or manifest JSON files, route CSV files (with --city)")
    p.add_argument("--root", default=".", help="folder that manifest city paths are relative to")
    p.add_argument("--city", help="the city JSON that route files are checked against")
    p.add_argument("--force", action="store_true", help="accept a route of another city with a warning")
    p.add_argument("--headings", type=int, choices=(4, 8), default=None,
                   help="headings of the routes' world (8: 45 degree yaws and diagonal moves); default: the one "
                   "plan_route recorded in the summary.json beside each route, else 4")
    args = parser.parse_args(argv)
    city = None
    if args.city:
        try:
            city = load_city(args.city)
        except CityError as e:
            print(f"error: --city: {e}", file=sys.stderr)
            return 1
    bad = 0
    for path in args.files:
        try:
            print(f"{path}: {check(path, Path(args.root), city, args.force, args.headings)}")
            continue
        except (CityError, RouteError) as e:
            message = str(e)
        except MemoryError:
            message = f"{path}: ran out of memory while checking it"
        except Exception as e:  # noqa: BLE001 - a checker reports every file and goes on
            message = f"{path}: unexpected {type(e).__name__} while checking it: {str(e)[:200]}"
        print(f"error: {' '.join(message.split())}", file=sys.stderr)
        bad += 1
    if bad:
        print(f"{bad} of {len(args.files)} files refused", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
