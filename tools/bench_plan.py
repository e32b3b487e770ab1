"""Planning speed: cities/paper60.json (target < 5 s) and a generated 1,000-building city (target < 60 s).

    python tools/bench_plan.py            # both cities, every order on paper60, 2-opt on the big one
    python tools/bench_plan.py --small    # a tiny run (the smoke test, run by tests/test_planners.py)

Prints one row per (city, order): buildings, cells, planning time split into input (voxels, cells, view
table, distances), order, route and check, path length, lower bound and gap. The baseline row of each
city is the nearest-neighbour order, measured in the same run.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

from taichi_city.city import city_from_dict, load_city
from taichi_city.citygen import LayoutParams, generate_city
from taichi_city.planners import ORDERS, PlanInput, lower_bound, plan_route

ROOT = Path(__file__).resolve().parents[1]

BIG = LayoutParams(n_buildings=1000, size=(800, 800, 24), width=(8, 14), depth=(8, 14), height=(6, 16),
                   shapes=("box", "L", "U", "courtyard"), gap=6, margin=10, seed=0, name="generated1000")
"""The 1,000-building city: paper-sized buildings (8..14 m footprints, 6..16 m tall) of mixed shapes."""
SMALL = LayoutParams(n_buildings=6, size=(60, 60, 14), width=(4, 8), depth=(4, 8), height=(3, 10), margin=4,
                     seed=0, name="small")


def bench(city, orders: tuple[str, ...], target_s: float) -> None:
    """One table row per order: the planning time split, path length and the gap to the lower bound."""
    t0 = time.perf_counter()
    inp = PlanInput.build(city)
    bound = lower_bound(inp)
    t_bound = time.perf_counter() - t0 - inp.seconds
    for order in orders:
        plan = plan_route(city, order, inp=inp)
        t = plan.timings
        ok = "ok" if t["total_s"] < target_s else "SLOW"
        print(f"| {city.name} | {inp.cells.n_buildings:,} | {inp.cells.n:,} | {order} | {t['input_s']:.2f} | "
              f"{t['order_s']:.2f} | {t['route_s']:.2f} | {t['check_s']:.2f} | {t['total_s']:.2f} ({ok}, "
              f"< {target_s:g} s) | {plan.path_length_m:,.0f} | {plan.coverage:.4f} | {bound.total_m:,} "
              f"({t_bound:.2f} s) | {plan.path_length_m / bound.total_m - 1:+.1%} |", flush=True)


@dataclass
class BenchArgs:
    small: bool = False
    """a tiny city only (smoke test)"""


def main(argv: list[str] | None = None) -> int:
    """The planners run on numpy only (no Taichi), so there is no `--device`."""
    args = tyro.cli(BenchArgs, args=argv, description=__doc__.split("\n\n")[0])
    print("| city | buildings | cells | order | input s | order s | route s | check s | total s | path m | "
          "coverage | lower bound m | gap |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    if args.small:
        bench(city_from_dict(generate_city(SMALL)), ORDERS, 5)
        return 0
    bench(load_city(ROOT / "cities" / "paper60.json"), ORDERS, 5)
    t0 = time.perf_counter()
    big = city_from_dict(generate_city(BIG))
    print(f"(generated {BIG.n_buildings} buildings in {time.perf_counter() - t0:.1f} s, not counted)", flush=True)
    bench(big, ("nn", "2opt"), 60)
    return 0


if __name__ == "__main__":
    sys.exit(main())
