"""`python -m taichi_city check FILE...`: validate city files and curriculum manifests.

Every file is checked; each bad one gets one line on stderr, and the exit status is 1 if any was bad.
A manifest (a JSON object with "stages") is checked stage by stage: a stage with one "city" must load
and match the manifest's field size (and building count, if given); a stage with a list of "cities"
(trained on together) must have every one load.
"""

import argparse
import json
import sys
from pathlib import Path

from .city import CityError, load_city


def describe_city(path: str) -> str:
    city = load_city(path)
    x, y, z = city.size
    return f"{city.name!r}, {len(city.buildings)} buildings, {city.cells.n} facade cells, field {x} x {y} x {z} m"


def check_manifest(path: str, stages: object, root: Path) -> str:
    if not isinstance(stages, list) or not stages:
        raise CityError(f"{path}: stages: must be a non-empty list")
    for n, stage in enumerate(stages):
        if isinstance(stage, dict) and "name" in stage and "cities" in stage:  # the trainer's rule too
            if not isinstance(stage["cities"], list) or not stage["cities"]:
                raise CityError(f"{path}: stages[{n}].cities: must be a non-empty list of city files")
            for city_path in stage["cities"]:
                load_city(root / city_path)
            continue
        if not isinstance(stage, dict) or not {"name", "city", "size"} <= stage.keys():
            raise CityError(f"{path}: stages[{n}]: needs name, city and size (or name and a list of cities)")
        city = load_city(root / stage["city"])
        if list(city.size) != list(stage["size"]):
            raise CityError(f"{path}: stages[{n}].size: {stage['size']} but {stage['city']} is {list(city.size)}")
        if "buildings" in stage and stage["buildings"] != len(city.buildings):
            raise CityError(f"{path}: stages[{n}].buildings: {stage['buildings']} but {stage['city']} has "
                            f"{len(city.buildings)}")
    return f"curriculum manifest, {len(stages)} stages: " + ", ".join(s["name"] for s in stages)


def check(path: str, root: Path) -> str:
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        data = None  # load_city gives the clear message
    if isinstance(data, dict) and "stages" in data:
        return check_manifest(path, data["stages"], root)
    return describe_city(path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m taichi_city", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("check", help="validate city files and curriculum manifests")
    p.add_argument("files", nargs="+", help="city or manifest JSON files")
    p.add_argument("--root", default=".", help="folder that manifest city paths are relative to")
    args = parser.parse_args(argv)
    bad = 0
    for path in args.files:
        try:
            print(f"{path}: {check(path, Path(args.root))}")
        except CityError as e:
            print(f"error: {e}", file=sys.stderr)
            bad += 1
    if bad:
        print(f"{bad} of {len(args.files)} files refused", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
