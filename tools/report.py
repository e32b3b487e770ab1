"""Write an inspection report: one HTML file that opens offline in a browser, the city in 3D and each route's coverage.

    python tools/report.py --city cities/paper60.json --route runs/plan_paper60/route.csv --out report.html
    python tools/report.py --city CITY --route RL.csv --route SWEEP.csv --out report.html --speed 5

Each route is replayed with the environment's own inspection rule (`taichi_city.routes.replay_route`, as
`tools/export_coverage.py` does); the page is described in `taichi_city/report.py`. Bad input (city, route,
output file) ends with one line and exit status 2.

The rule: `--inspection auto` (the default) takes the one `tools/plan_route.py` recorded in the summary.json
beside each route (its camera for a camera sweep, its inspect distance for a `--standoff` sweep), else the
paper's; `--inspection paper` or `--inspection camera` (with `--camera.*`) sets it for every route. The lower
bound is the paper rule's and is left out for camera routes. `--headings 8` reads and replays every route in
the 8-heading world (45 degree yaws, diagonal moves); the default takes each route's from its summary.json,
else 4.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import tyro
from tqdm import tqdm

from taichi_city.city import CityError, load_city
from taichi_city.config import INSPECTIONS, CameraConfig, EnvConfig
from taichi_city.report import (DEFAULT_SPEED_M_S, DEFAULT_TURN_S, ReportError, bound_routes, check_writable,
                                missing_browser, planned_rule, read_route_files, replay_routes, rule_name, screenshot,
                                write_report)
from taichi_city.routes import RouteError, headings_of, with_headings


class CameraArgs(CameraConfig):
    """`CameraConfig` as parsed, checked in `run` (one line naming the field)."""

    def __post_init__(self) -> None:
        pass


@dataclass
class Args:
    city: Path
    """City file (JSON)."""
    out: Path
    """The HTML file to write (its folder must exist)."""
    route: Annotated[list[Path], tyro.conf.UseAppendAction] = field(default_factory=list)
    """Route CSV (header step,x,y,z,yaw_deg) starting at the city's start pose; repeat for several routes."""
    name: Annotated[list[str], tyro.conf.UseAppendAction] = field(default_factory=list)
    """Name of each --route on the page, in order (default: the file names)."""
    speed: float = DEFAULT_SPEED_M_S
    """Cruise speed for the flight time, m/s (the page can change it)."""
    turn_seconds: float = DEFAULT_TURN_S
    """Seconds added per 90 degrees of turning in the flight time (a 45-degree turn of 8 headings counts half)."""
    lower_bound: bool = True
    """Compute the lower bound on the path (taichi_city.planners.lower_bound) and the gap to it."""
    one_building: bool = False
    """Count only the current building's cells until it is complete (the paper's training rule). Off by
    default: every cell the forward ray sees within range counts, as in the coverage export."""
    inspection: Literal[("auto", *INSPECTIONS)] = "auto"  # type: ignore[valid-type]
    """Inspection rule of the replay: the one plan_route recorded beside each route (else the paper's), the
    paper's forward ray, or the camera of --camera.*."""
    camera: CameraArgs = CameraArgs()
    """The camera of --inspection camera."""
    title: str | None = None
    """Title of the page (default: "Inspection report: CITY")."""
    device: Literal["cpu", "cuda"] = "cpu"
    """Taichi backend for the replay."""
    screenshot: Path | None = None
    """Also save a PNG of the report as headless Chromium shows it (needs chromium, chromedriver, selenium)."""
    screenshot_at: float = 1.0
    """Slider position of the screenshot, as a fraction of the flight (0: take-off, 1: the end)."""
    screenshot_view: Literal["oblique", "top"] = "oblique"
    """Camera preset of the screenshot."""
    screenshot_size: tuple[int, int] = (1600, 900)
    """Width and height of the screenshot's browser window, pixels."""
    headings: Literal[4, 8] | None = None
    """Headings of the routes' world (8: 45 degree yaws and diagonal moves); default: the one plan_route
    recorded beside each route, else 4."""


def unseeable_note(city, city_path: Path, route: Path) -> str | None:
    """Why a route planned by `tools/plan_route.py` under a safety radius or a minimum altitude (or walled in)
    cannot reach 100%: the cells no pose it was allowed sees, from the summary.json beside it when that
    summary is of this city; None otherwise."""
    import json

    try:
        data = json.loads(Path(route).with_name("summary.json").read_text())
        same = Path(data["city"]).resolve() == Path(city_path).resolve() and data["cells"] == city.cells.n
        n = int(data.get("unseeable_cells") or 0)
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if not same or n <= 0:
        return None
    limits = [f"{what} {data[key]:g} m" for what, key in (("safety radius", "safety_radius_m"),
                                                            ("minimum altitude", "min_altitude_m"))
              if isinstance(data.get(key), (int, float)) and data[key] > 0]
    allowed = f" under its {' and '.join(limits)}" if limits else ""
    return (f"{n:,} of the {city.cells.n:,} cells cannot be seen from any pose plan_route allowed{allowed} (walled "
            f"in, or too close to the ground or to other walls; summary.json's unseeable_cells): at most "
            f"{100 * (1 - n / city.cells.n):.1f} % can be inspected")


def run(args: Args) -> int:
    if not args.route:
        raise ReportError("give at least one --route ROUTE.csv")
    if not args.speed > 0:
        raise ReportError(f"--speed must be > 0 m/s, got {args.speed}")
    if not args.turn_seconds >= 0:
        raise ReportError(f"--turn-seconds must be >= 0, got {args.turn_seconds}")
    if args.name and len(args.name) != len(args.route):
        raise ReportError(f"{len(args.name)} --name for {len(args.route)} --route; give one name per route or none")
    if args.screenshot is not None:
        if not 0.0 <= args.screenshot_at <= 1.0:
            raise ReportError(f"--screenshot-at must be in [0, 1], got {args.screenshot_at}")
        check_writable(args.screenshot)
        reason = missing_browser()
        if reason:
            raise ReportError(f"--screenshot: {reason}")
    if args.inspection == "camera":
        problem = args.camera.problem()
        if problem:
            raise ReportError(problem)
        rules = [EnvConfig(inspection="camera", camera=CameraConfig(**{f: getattr(args.camera, f) for f in
                                                                     CameraConfig.__dataclass_fields__}))]
        rules *= len(args.route)
    elif args.inspection == "paper":
        rules = [EnvConfig()] * len(args.route)
    else:
        rules = [planned_rule(r) or EnvConfig() for r in args.route]
    try:
        rules = [with_headings(rule, args.headings or headings_of(planned_rule(r)))
                 for rule, r in zip(rules, args.route)]
    except ValueError as e:
        raise ReportError(f"--headings: {e}") from None
    out = check_writable(args.out)
    city = load_city(args.city)
    loaded = read_route_files(city, args.route, [headings_of(r) for r in rules])  # bad files fail here, before Taichi
    for r, rule in zip(args.route, rules):
        print(f"{r}: inspection rule {rule_name(rule)}")
    camera_only = all(rule.inspection == "camera" for rule in rules)
    from taichi_city.runtime import init_taichi  # imports Taichi: only once the input is known to be good

    with tqdm(total=len(args.route) + 3, desc="report", unit="stage", disable=None, leave=False) as bar:

        def stage(what: str) -> None:
            bar.update()
            bar.set_postfix_str(what)

        bar.set_postfix_str("facade cells")
        city.cells  # noqa: B018  (built once, shared by the replay, the bound and the page)
        init_taichi(args.device)
        routes = replay_routes(city, loaded, one_building=args.one_building, progress=stage, rules=rules)
        for route, name in zip(routes, args.name):
            route.name = name
        stage("lower bound")
        # each route's gap to its own rule's bound; the page's bound is the smallest (it bounds them all)
        bound = bound_routes(city, routes, rules) if args.lower_bound and not camera_only else None
        stage("write")
        summary = write_report(out, city, routes, lower_bound=bound, speed_m_s=args.speed, turn_s=args.turn_seconds,
                               title=args.title)
        bar.update()
    print(summary.text())
    for route, name in zip(args.route, [r.name for r in routes]):
        why = unseeable_note(city, args.city, route)
        if why:
            print(f"note: {name}: {why}")
    if args.screenshot is not None:
        screenshot(out, args.screenshot, size=args.screenshot_size, at=args.screenshot_at, view=args.screenshot_view)
        print(f"wrote {args.screenshot}")
    return 0


def main() -> None:
    args = tyro.cli(Args, description=__doc__.split("\n\n")[0])
    try:
        sys.exit(run(args))
    except (CityError, RouteError, ReportError, OSError) as e:
        print(f"report: error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
