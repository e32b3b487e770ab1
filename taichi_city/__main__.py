"""`python -m taichi_city check FILE...`: validate city files and print what they hold."""

import argparse
import sys

from .city import CityError, load_city
from .facades import build_facade_cells


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m taichi_city", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    check = sub.add_parser("check", help="validate city files; exit 1 with the reason on the first bad one")
    check.add_argument("files", nargs="+", help="city JSON files")
    args = parser.parse_args(argv)
    for path in args.files:
        try:
            city = load_city(path)
        except CityError as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
        cells = build_facade_cells(city.voxelize(), city.cell)
        x, y, z = city.size
        print(f"{path}: {city.name!r}, {len(city.buildings)} buildings, {cells.n} facade cells, "
              f"field {x} x {y} x {z} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
