"""Flight-safety check of a route on the city's real geometry: clearance, field, altitudes, flight time.

    python tools/check_route.py --city cities/geojson/sample_district.json --route runs/plan/route.csv

Measures every straight run of the route against the buildings' polygons (not the voxels) with the
safety radius (drone radius + position error), checks that it stays in the field and between the
minimum and maximum altitude above take-off, and prints the flight time of the route flown pose by pose:
path at the cruise speed, a stop per photo point (under the rule and headings plan_route recorded beside the
route, or as given) and every turn at `--yaw-rate` (a mission file merges legs and distance-triggered photos, so
`export_mission.py` prints a shorter time for the same route). Exit status 0 when safe, 1 when unsafe (each problem on one line, the step named, first
first), 2 on bad input (one line).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro

from taichi_city.city import CityError, load_city
from taichi_city.config import EnvConfig
from taichi_city.mission import photo_rows, view_table
from taichi_city.report import planned_rule
from taichi_city.routes import RouteError, headings_of, poses_to_actions, read_route_csv, with_headings
from taichi_city.safety import LimitError, SafetyLimits, check_route


@dataclass
class Args:
    city: Path
    """City file (JSON)."""
    route: Path
    """Route CSV of that city."""
    drone_radius: float = SafetyLimits.drone_radius_m
    """Drone radius including propellers, m."""
    position_error: float = SafetyLimits.position_error_m
    """Position error to allow for, m (safety radius = drone radius + position error)."""
    min_altitude: float = SafetyLimits.min_altitude_m
    """Lowest altitude above the ground under take-off, m (the take-off column is exempt)."""
    max_altitude: float = SafetyLimits.max_altitude_m
    """Highest altitude above the ground under take-off, m."""
    speed: float = SafetyLimits.speed_m_s
    """Cruise speed, m/s."""
    max_speed: float = SafetyLimits.max_speed_m_s
    """Top speed of the aircraft, m/s."""
    photo_stop: float = SafetyLimits.photo_stop_s
    """Hover per photo point, s."""
    yaw_rate: float = SafetyLimits.yaw_rate_deg_s
    """Turn rate on the spot, degrees per second (each turn is 360 / headings degrees)."""
    inspect_distance: float | None = None
    """Paper rule: inspect distance the route was planned with, m (which poses are photo points); default: the
    rule plan_route recorded in the summary.json beside the route (its camera too), else the paper's 3 m."""
    headings: Literal[4, 8] | None = None
    """Headings of the route's world (8: 45 degree yaws and diagonal moves); default: the one recorded beside
    the route, else 4."""
    max_problems: int = 20
    """Problems printed at most (all are counted)."""
    force: bool = False
    """Check a route that names another city anyway."""


def run(args: Args) -> int:
    city = load_city(args.city)
    limits = SafetyLimits(args.drone_radius, args.position_error, args.min_altitude, args.max_altitude,
                          args.speed, args.max_speed, args.photo_stop, args.yaw_rate)
    recorded = planned_rule(args.route)
    if args.inspect_distance is not None:
        if not args.inspect_distance > 0:
            raise ValueError(f"--inspect-distance {args.inspect_distance}: must be > 0")
        rule = EnvConfig(inspect_distance=args.inspect_distance)
    else:
        rule = recorded or EnvConfig()
    cfg = with_headings(rule, args.headings or headings_of(recorded))
    poses = read_route_csv(args.route, city, force=args.force, headings=cfg.headings)
    poses_to_actions(city, poses, source=str(args.route), headings=cfg.headings)
    if cfg.inspection == "camera":  # the camera's photo points come from a replay in the env
        from taichi_city.runtime import init_taichi

        init_taichi("cpu")
    photos = int(photo_rows(city, poses, table=view_table(city, cfg)).sum())
    report = check_route(city, poses, limits, photos, headings=cfg.headings)
    for problem in report.problems[:args.max_problems]:
        print(f"{args.route}: {problem}")
    if len(report.problems) > args.max_problems:
        print(f"{args.route}: ... and {len(report.problems) - args.max_problems} more problem(s)")
    print(f"{city.name}: {args.route}: {report.text()}")
    return 0 if report.ok else 1


def main() -> None:
    args = tyro.cli(Args, description=__doc__.split("\n\n")[0])
    try:
        sys.exit(run(args))
    except (CityError, RouteError, LimitError, ValueError, OSError) as e:
        print(f"check_route: error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
