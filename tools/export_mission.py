"""Export a route as mission files a pilot can fly: QGroundControl .plan, QGC WPL 110, KML or Litchi CSV.

    python tools/export_mission.py --city cities/geojson/sample_district.json --route runs/plan/route.csv \
        --format plan --out runs/plan/mission.plan

The route is checked first (`taichi_city.safety`, also run by `tools/check_route.py`), then the mission as
flown (take-off, transits, returns); an unsafe one is refused with the step named unless `--force-unsafe`.
A route whose header names another city is refused unless `--force-city`; `--force` (kept for older
scripts) means both.
Geo-referencing uses the city's `origin_lonlat`; generated cities need `--origin LON LAT`. More files than
one (`--max-waypoints`) are numbered `NAME_01.plan`, `NAME_02.plan`, ... Bad input ends with one line and
exit status 2; a refused unsafe route with exit status 1.

Photo points follow the route's inspection rule: `--inspection auto` (the default) takes the one
`tools/plan_route.py` recorded in the summary.json beside the route (the camera of a camera sweep, the
inspect distance of a `--standoff` sweep), else the paper's; `--inspection camera` with `--camera.*` (as
plan_route has them) places a photo wherever that camera sees a new cell (replayed in the env).
`--headings 8` reads a route of the 8-heading world (45 degree yaws, diagonal moves); the default takes
the one recorded beside the route, else 4.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro

from taichi_city.city import CityError, load_city
from taichi_city.config import INSPECTIONS, CameraConfig, EnvConfig
from taichi_city.geo import GeoError
from taichi_city.mission import MissionError, city_frame, export_route_mission
from taichi_city.routes import RouteError, headings_of, poses_to_actions, read_route_csv, with_headings
from taichi_city.report import planned_rule, rule_name
from taichi_city.safety import LimitError, SafetyError, SafetyLimits


class CameraArgs(CameraConfig):
    """`CameraConfig` as parsed, checked in `run` (one line naming the field)."""

    def __post_init__(self) -> None:
        pass


@dataclass
class Args:
    city: Path
    """City file (JSON)."""
    route: Path
    """Route CSV of that city (header step,x,y,z,yaw_deg)."""
    format: Literal["plan", "wpl", "kml", "litchi"]
    """QGroundControl .plan JSON, QGC WPL 110 text (ArduPilot, Mission Planner), KML, Litchi waypoint CSV."""
    out: Path
    """File to write (numbered beside it when the mission needs several files)."""
    origin: tuple[float, float] | None = None
    """Longitude and latitude (WGS84 degrees) of the field corner (0, 0); default: the city's origin_lonlat."""
    rotation: float | None = None
    """Degrees the field's x axis is turned counter-clockwise from east; default: the city's rotation_deg, else 0."""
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
    """Top speed of the aircraft, m/s (a faster --speed is refused)."""
    photo_stop: float = SafetyLimits.photo_stop_s
    """Hover per photo at a waypoint, s (for the flight time)."""
    max_waypoints: int = 200
    """Waypoints per file at most (Litchi: 99 at most)."""
    inspection: Literal[("auto", *INSPECTIONS)] = "auto"  # type: ignore[valid-type]
    """Inspection rule of the photo points: the one plan_route recorded beside the route (else the paper's),
    the paper's forward ray, or the camera of --camera.*."""
    camera: CameraArgs = CameraArgs()
    """The camera of --inspection camera."""
    inspect_distance: float | None = None
    """Paper rule: inspect distance the route was planned with, m (plan_route.py --standoff raises it;
    default: the one recorded beside the route, else 3 m)."""
    firmware: Literal["ardupilot", "px4"] = "ardupilot"
    """firmwareType of the .plan file."""
    gimbal_pitch: float | None = None
    """Camera pitch every file sets, degrees, positive up (DO_GIMBAL_MANAGER_PITCHYAW; Litchi: the rows' gimbal
    pitch); default: the camera's --camera.pitch-deg (or the one recorded beside the route), level for the
    paper rule; one that contradicts the camera's is refused."""
    force_unsafe: bool = False
    """Write the mission even if the route or a file as flown fails the safety check (the problems are printed)."""
    force_city: bool = False
    """Use a route whose header names another city (its poses must still fit this city)."""
    force: bool = False
    """Both --force-unsafe and --force-city (the single option of earlier versions)."""
    plot: Path | None = None
    """Also draw the mission over the footprints in longitude / latitude into this PNG."""
    headings: Literal[4, 8] | None = None
    """Headings of the route's world (8: 45 degree yaws and diagonal moves); default: the one plan_route
    recorded beside the route, else 4."""


def mission_rule(args: Args) -> EnvConfig:
    """The inspection rule of the photo points and the route's headings (module docstring); ValueError
    naming a bad option."""
    recorded = planned_rule(args.route)
    return with_headings(_inspection_rule(args, recorded), args.headings or headings_of(recorded))


def _inspection_rule(args: Args, recorded) -> EnvConfig:
    if args.inspection == "camera":
        if args.inspect_distance is not None:
            raise ValueError("--inspect-distance: the paper rule's, not with --inspection camera")
        problem = args.camera.problem()
        if problem:
            raise ValueError(problem)
        return EnvConfig(inspection="camera",
                         camera=CameraConfig(**{f: getattr(args.camera, f) for f in CameraConfig.__dataclass_fields__}))
    if args.inspect_distance is not None:
        if not args.inspect_distance > 0:
            raise ValueError(f"--inspect-distance {args.inspect_distance}: must be > 0")
        return EnvConfig(inspect_distance=args.inspect_distance)
    return (recorded if args.inspection == "auto" else None) or EnvConfig()


def run(args: Args) -> int:
    cfg = mission_rule(args)
    city = load_city(args.city)
    limits = SafetyLimits(args.drone_radius, args.position_error, args.min_altitude, args.max_altitude,
                          args.speed, args.max_speed, args.photo_stop)
    frame = city_frame(city, args.origin, args.rotation)
    headings = headings_of(cfg)
    poses = read_route_csv(args.route, city, force=args.force_city or args.force, headings=headings)
    poses_to_actions(city, poses, source=str(args.route), headings=headings)  # fits this city, one move at a time
    if cfg.inspection == "camera":  # the camera's photo points come from a replay in the env
        from taichi_city.runtime import init_taichi

        init_taichi("cpu")
    done = export_route_mission(city, poses, args.out, args.format, frame, limits, cfg, args.max_waypoints,
                                args.force_unsafe or args.force, args.firmware, args.gimbal_pitch)
    if args.plot:
        from taichi_city.mission import plot_mission

        plot_mission(city, done.mission, args.plot)
    for note in done.notes:
        print(f"export_mission: {note}", file=sys.stderr)
    print(f"{city.name}: {done.text()}; photo points by the {rule_name(cfg)} rule")
    return 0


def main() -> None:
    args = tyro.cli(Args, description=__doc__.split("\n\n")[0])
    try:
        sys.exit(run(args))
    except SafetyError as e:
        print(f"export_mission: refused: {e}", file=sys.stderr)
        sys.exit(1)
    except RouteError as e:  # this tool's option for a route of another city
        print(f"export_mission: error: {str(e).replace('pass --force to', 'pass --force-city to')}", file=sys.stderr)
        sys.exit(2)
    except (CityError, MissionError, GeoError, LimitError, ValueError, OSError) as e:
        print(f"export_mission: error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
