"""Write a suite of held-out cities: drawn from `taichi_city.citydist` with split "heldout", which training
never draws (odd field sides and odd generator seeds; see that module's docstring).

    python tools/heldout_suite.py                                  # cities/heldout/: one city per recipe
    python tools/heldout_suite.py --out DIR --per-recipe 3 --max-buildings 40

Each city is written as JSON with a top-down PNG beside it, and `index.md` lists them with the command
that wrote them. The same options write the same files, byte for byte. Errors print one line, exit 2.
"""

from __future__ import annotations

import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

import tyro
from tqdm import tqdm

from taichi_city.city import CityError, open_for_writing
from taichi_city.citydist import MAX_FIELD, RECIPES, CityDistError, CityDistribution, split_of
from taichi_city.citygen import dumps_rows, plot_city


@dataclass
class Args:
    out: Path = Path("cities/heldout")
    """folder for the city files, their PNGs and index.md (created)"""
    per_recipe: int = 1
    """cities per recipe"""
    recipes: tuple[str, ...] = RECIPES
    """recipes to draw (default: all)"""
    difficulty: float = 1.0
    """0 to 1, as in training's curriculum"""
    max_buildings: int = 24
    """buildings of the largest cities (the distribution's range at this difficulty)"""
    max_field: tuple[int, int, int] = (160, 160, MAX_FIELD[2])
    """largest field, x y z metres"""
    first_seed: int = 0
    """seed of the first city; city n of recipe r uses seed first_seed + n * len(RECIPES) + index of r"""
    no_png: bool = False
    """do not draw the PNGs"""


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(Args, args=argv, description=__doc__.split("\n\n")[0])
    try:
        return run(args, argv if argv is not None else sys.argv[1:])
    except (CityDistError, CityError) as e:
        print(f"heldout_suite: error: {e}", file=sys.stderr)
    except OSError as e:
        print(f"heldout_suite: error: cannot write {e.filename or args.out}: {e.strerror}", file=sys.stderr)
    return 2


def run(args: Args, argv: list[str]) -> int:
    if args.per_recipe < 1:
        raise CityDistError(f"--per-recipe {args.per_recipe}: must be at least 1")
    if args.first_seed < 0:
        raise CityDistError(f"--first-seed {args.first_seed}: must be at least 0")
    dists = {r: CityDistribution(args.difficulty, "heldout", (r,), args.max_buildings, args.max_field)
             for r in args.recipes}
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    jobs = [(n, r) for n in range(args.per_recipe) for r in args.recipes]
    for n, recipe in tqdm(jobs, desc="held-out cities", unit="city"):
        seed = args.first_seed + n * len(RECIPES) + RECIPES.index(recipe)
        name = f"heldout_{recipe}_{seed}"
        city = dists[recipe].draw(seed, name=name)
        assert split_of(city) == "heldout"
        path = args.out / f"{name}.json"
        with open_for_writing(path) as f:
            f.write(dumps_rows(city.to_json()))
        if not args.no_png:
            plot_city(city, path.with_suffix(".png"))
        rows.append(f"| `{path.name}` | {recipe} | {seed} | {len(city.buildings)} | "
                    f"{' x '.join(map(str, city.size))} | {city.cells.n:,} | {list(city.start)}, {city.start_yaw_deg} deg |")
    command = "python tools/heldout_suite.py" + "".join(f" {shlex.quote(a)}" for a in argv)
    index = ["# Held-out cities", "",
             "Drawn from `taichi_city.citydist` with split `heldout`: odd field sides and odd generator seeds, which",
             "the training split never draws. Written by:", "", "```bash", command, "```", "",
             "| file | recipe | seed | buildings | field (m) | cells | start, yaw |", "|---|---|---|---|---|---|---|", *rows]
    with open_for_writing(args.out / "index.md") as f:
        f.write("\n".join(index) + "\n")
    print(f"{len(rows)} held-out cities -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
