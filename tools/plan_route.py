"""Plan a classical inspection route: building order, lattice travel and facade sweeps; replay it in the env.

    python tools/plan_route.py --city cities/paper60.json --order ortools --out runs/plan_paper60

Writes into `--out`: `route.csv` (the route format of `taichi_city.routes`), `order.json`
(`{"order": [building ids]}`, what `agents/ppo_taichi.py --building-order` reads), `summary.json`
(coverage, path length, turns, steps, planning time, the lower bound and the gap to it, and the
Taichi env's own replay of the route), and unless `--no-export`, the coverage export of
`taichi_city.export` (coverage.ply, coverage.png, route.ply, ...). summary.json is written before the
export, so a failed export leaves the plan's files in place; the one-line message says so.
Errors (bad city, unwritable folder, failed replay or export) print one line and exit 2.

Two coverages, labelled apart: `coverage` (and `env_replay.coverage`) is the env's training rule, one
building at a time in the planned order (a cell of a later building counts only once every earlier one is
complete); `coverage_cells_seen` counts every cell in view, as `tools/export_coverage.py` and
`tools/report.py` do, and is what the coverage export and `--report` show. `unseeable_cells` are the cells
no pose the route may fly (free, or kept by `--safety-radius` / `--min-altitude`, and connected to the
take-off) sees; they are printed with a hint. The exit status is 0 when the route sees every other cell
(`missed_seeable_cells` 0), 1 otherwise.

Camera: `--inspection camera` plans the camera sweep (`taichi_city.planners.camera_sweep`: standoff from
the GSD target, loops spaced by the band of wall the camera sees at its `--camera.pitch-deg`, less
`--overlap`, and placed so that the band reaches the lowest and highest cells) for the camera given by
`--camera.*` (default: 84 deg, 4000 x 3000 px, 2-20 m, incidence <= 30 deg, 2 mm/px) and replays it in the
env under the camera rule, every cell in view counting; summary.json adds photos (the env replay's count,
every cell in view: the mission's photo points; `planner_photos` is the sweep's own count, one building at a
time, a few off either way where poses see a neighbour's wall), loops, the standoff, the band each loop sees
(`loop_band_m`, metres below and above the camera), the flight time at `--speed`, the cells no free pose
sees under the camera rule (in gaps narrower than the min range) and the share of cells at the required GSD;
the exit status is 0 when every cell some pose sees was inspected. A camera that cannot work (zero field of
view, a GSD it cannot reach within its range) is refused in one line. `--mission` writes the camera's photo
points (a photo wherever the camera sees a new cell).

Headings: `--headings 8` plans in the world of 8 yaws (45 degree turns, diagonal moves of sqrt(2) m without
corner cutting, `EnvConfig.headings`): the sweep follows turned walls with diagonal legs, the bound is the
8-heading one, and the env replay, the coverage export, the report and `--mission` take the route at 8
headings (route.csv yaws are multiples of 45 degrees). Not with `--inspection camera` (the camera sweep plans
for 4 headings).

Sweep: `--sweep loops` (the default) flies one loop per row of cells around each building; `--sweep columns`
climbs or descends beside the wall and moves along it between columns (`taichi_city.planners.columns`);
`--sweep walls` flies every row of one wall before the next (`taichi_city.planners.walls`); `--sweep hybrid`
flies columns on the turned walls and loops elsewhere; `--sweep zigzag` flies two rows per loop, crossing
between them where a cell is due (`taichi_city.planners.zigzag`); `--sweep best` takes, per building, whichever is
shortest from where the drone is (a greedy choice: never longer than the loops, but the whole route may be
longer than all columns or all walls; summary.json names the sweep of each building, `sweep_per_building`,
and counts them, `sweeps_flown`). Not with `--inspection camera`.

Pilot options: `--standoff`, `--safety-radius` and `--min-altitude` plan a route that keeps its distance
from the real footprints (`taichi_city.planners.plan`); `--mission FORMAT` then writes it as a mission
file (`tools/export_mission.py`), refused with exit status 1 when it fails the safety check. With `--mission`,
the pilot options left out are the check's own (1 m radius, 1 m above take-off), so the route planned is one
the check accepts; without it they are 0 (the paper's lattice). summary.json then records the mission under
"mission" (files, waypoints, photo points, images, gimbal pitch, and its length and flight time as flown with
take-offs, transits and returns at the mission's 2 m/s), and the export's notes are printed (among them the
autopilot setting that keeps the sideways legs facing the walls). An existing folder as `--mission-out` gets
`mission.<suffix>` files inside it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import tyro
from tqdm import tqdm

from taichi_city.city import EMPTY, CityError, load_city
from taichi_city.config import INSPECTIONS, CameraConfig, EnvConfig
from taichi_city.export import RENDERERS, ExportError
from taichi_city.geo import GeoError
from taichi_city.mission import FORMATS, MissionError
from taichi_city.planners import ORDERS, SWEEPS, PlanInput, lower_bound, plan_route
from taichi_city.planners.plan import standoff_voxels
from taichi_city.routes import RouteError, write_route_csv
from taichi_city.runtime import DEVICES
from taichi_city.safety import LimitError, SafetyError

Order = Literal[ORDERS]  # type: ignore[valid-type]  # the choices come from the planners' own tuple
Renderer = Literal[RENDERERS]  # type: ignore[valid-type]
MissionFormat = Literal[FORMATS]  # type: ignore[valid-type]
Device = Literal[DEVICES]  # type: ignore[valid-type]
Inspection = Literal[INSPECTIONS]  # type: ignore[valid-type]
Sweep = Literal[SWEEPS]  # type: ignore[valid-type]


class CameraArgs(CameraConfig):
    """`CameraConfig` as parsed, checked afterwards by `check_args` (one line naming the field)."""

    def __post_init__(self) -> None:
        pass


@dataclass
class PlanArgs:
    city: str
    """city JSON file"""
    out: str
    """output folder"""
    order: Order = "2opt"
    """building order: nearest neighbour, simulated annealing, 2-opt + Or-opt, OR-Tools"""
    seed: int = 0
    """seed of the simulated annealing"""
    time_limit: float | None = None
    """OR-Tools search time in s, > 0 (default: by size)"""
    export: bool = True
    """write coverage.ply / coverage.png (--no-export skips them)"""
    renderer: Renderer = "auto"
    """pictures of the export: Open3D (matplotlib if it cannot start), one of them, or none"""
    env_replay: bool = True
    """replay the route in the Taichi env (--no-env-replay: the numpy rule only)"""
    device: Device = "cpu"
    """Taichi backend of the env replay"""
    report: str | None = None
    """also write the inspection report here (one HTML file, taichi_city.report)"""
    standoff: float | None = None
    """sweep the walls from at least this far, m, > 0 (pilots fly 3-10; default: the paper's 0.5 m slots)"""
    safety_radius: float | None = None
    """keep every move this far from the real footprints, m (drone radius + position error; default 0, with --mission the check's 1 m)"""
    min_altitude: float | None = None
    """fly at least this high above take-off, m (default 0, with --mission the check's 1 m)"""
    mission: MissionFormat | None = None
    """also write a mission file (tools/export_mission.py), checked with --safety-radius, --min-altitude (or 1 m)"""
    mission_out: str | None = None
    """mission file (default: OUT/mission.<format suffix>)"""
    origin: tuple[float, float] | None = None
    """LON LAT: WGS84 origin of the field corner for --mission (default: the city's origin_lonlat)"""
    rotation: float | None = None
    """degrees the field's x axis is turned counter-clockwise from east, for --mission (default: the city's rotation_deg, else 0)"""
    inspection: Inspection = "paper"
    """inspection rule: the paper's (forward ray within 3 m) or the camera's (--camera.*: the camera sweep)"""
    camera: CameraArgs = CameraArgs()
    """the camera of --inspection camera"""
    overlap: float = 0.2
    """--inspection camera: share of the vertical footprint consecutive loops share, in [0, 1)"""
    speed: float = 5.0
    """m/s, for the route's flight time in summary.json (moves only; a --mission flies at its own 2 m/s, its time under summary.json's \"mission\")"""
    headings: Literal[4, 8] = 4
    """yaws of the world (EnvConfig.headings): 4 (90 degree turns, the paper's), 8 (45 degrees, diagonal moves)"""
    sweep: Sweep = "loops"
    """facade sweep of each building (--inspection paper): loops, columns, walls, hybrid, zigzag, or best (per building the shortest of them from the drone's pose)"""
    turn_cost: float = 0.0
    """metres a 90 degree turn counts for when --sweep best compares sweeps, >= 0 (0: path length only; e.g. 4 = 2 s of turning at the mission's 2 m/s)"""


def check_args(args: PlanArgs) -> str | None:
    """The refusal of the values tyro cannot check, one line naming the argument; None when all are valid."""
    bad_camera = args.camera.problem()  # names the field: --camera.<field> on the command line
    if bad_camera:
        return bad_camera
    if not 0 <= args.overlap < 1:
        return f"--overlap {args.overlap}: must be in [0, 1)"
    if not args.speed > 0:
        return f"--speed {args.speed}: must be > 0"
    if not (math.isfinite(args.turn_cost) and args.turn_cost >= 0):
        return f"--turn-cost {args.turn_cost}: must be a number of metres >= 0"
    if args.turn_cost and args.sweep != "best":
        return f"--turn-cost {args.turn_cost:g}: only --sweep best compares sweeps (this is --sweep {args.sweep})"
    if args.inspection == "camera" and not args.env_replay and (args.export or args.report):
        return ("--no-env-replay: with --inspection camera the coverage export and the report come from the env "
                "replay; add --no-export and leave out --report, or replay")
    if args.inspection == "camera" and args.headings != 4:
        return "--headings 8: the camera sweep plans with 4 headings; leave out --headings or use --inspection paper"
    if args.inspection == "camera" and args.sweep != "loops":
        return f"--sweep {args.sweep}: not with --inspection camera (the camera sweep flies its own loops)"
    if args.inspection == "camera" and args.standoff is not None:
        return "--standoff: not with --inspection camera (the camera sweep's standoff comes from the GSD target)"
    for flag, value in (("--time-limit", args.time_limit), ("--standoff", args.standoff)):
        if value is not None and not value > 0:
            return f"{flag} {value}: must be > 0"
    for flag, value in (("--safety-radius", args.safety_radius), ("--min-altitude", args.min_altitude)):
        if value is not None and not value >= 0:
            return f"{flag} {value}: must be >= 0"
    return None


def pilot_defaults(args: PlanArgs) -> str | None:
    """Fill in `--safety-radius` and `--min-altitude` left out: 0 (the paper's lattice), or with `--mission` the
    limits its safety check applies (`SafetyLimits`), so that the route planned is the one the check accepts.
    Returns the note to print when the mission's were taken."""
    from taichi_city.safety import SafetyLimits

    check = SafetyLimits()
    taken = []
    if args.safety_radius is None:
        args.safety_radius = check.safety_radius_m if args.mission else 0.0
        taken += [f"safety radius {args.safety_radius:g} m"] if args.mission else []
    if args.min_altitude is None:
        args.min_altitude = check.min_altitude_m if args.mission else 0.0
        taken += [f"minimum altitude {args.min_altitude:g} m"] if args.mission else []
    if not taken:
        return None
    return (f"plan_route: --mission: planning with the safety check's {' and '.join(taken)} "
            f"(--safety-radius and --min-altitude set them)")


def parse_args(argv: list[str] | None = None) -> PlanArgs:
    """The command line as PlanArgs (tyro); a value out of range exits 2 with one line naming the argument."""
    args = tyro.cli(PlanArgs, args=argv, description=__doc__.split("\n\n")[0])
    problem = check_args(args)
    if problem:
        print(f"plan_route: error: {problem}", file=sys.stderr)
        sys.exit(2)
    note = pilot_defaults(args)
    if note:
        print(note, file=sys.stderr)
    return args


def plan_and_replay(args: PlanArgs, city, out: Path, written: list[str], stage=lambda what: None):
    """Plan, write route.csv, order.json and summary.json (with the env replay unless switched off);
    `written` collects the names of the files written so far, `stage(what)` is told each phase."""
    out.mkdir(parents=True, exist_ok=True)
    if args.inspection == "camera":
        return plan_camera_and_replay(args, city, out, written, stage)
    stage("input: grid, facade cells, view table, distances")

    cfg = EnvConfig(headings=args.headings)
    if args.standoff is not None:
        cfg = dataclasses.replace(cfg, inspect_distance=max(cfg.inspect_distance, standoff_voxels(args.standoff) - 0.5))
    inp = PlanInput.build(city, cfg, standoff_m=args.standoff, safety_radius_m=args.safety_radius,
                          min_altitude_m=args.min_altitude, sweep=args.sweep, turn_cost_m=args.turn_cost)
    stage(f"order ({args.order}) and sweep")
    with tqdm(desc="sweeps", unit="building", disable=None, leave=False, dynamic_ncols=True) as sweeps:
        def swept(done: int, total: int) -> None:
            sweeps.total = total
            sweeps.update(done - sweeps.n)

        plan = plan_route(city, args.order, seed=args.seed, time_limit_s=args.time_limit, inp=inp, progress=swept)
    stage("lower bound")
    bound = lower_bound(inp)
    write_route_csv(out / "route.csv", plan.poses, city=city, headings=args.headings)
    (out / "order.json").write_text(json.dumps({"order": plan.order}))
    written += ["route.csv", "order.json"]

    summary = {
        "city": str(args.city),
        "inspection": "paper",
        "headings": args.headings,
        "order_method": args.order,
        "sweep": args.sweep,
        "sweeps_flown": dict(Counter(plan.sweeps.values())),
        "sweep_per_building": {str(b): s for b, s in plan.sweeps.items()},
        "seed": args.seed,
        "buildings": inp.cells.n_buildings,
        "buildings_with_cells": int((inp.cells.count > 0).sum()),
        "cells": inp.cells.n,
        "coverage": plan.coverage,
        "path_length_m": plan.path_length_m,
        "flight_time_s": round(plan.path_length_m / args.speed, 1),
        "turns": plan.turns,
        "steps": plan.steps,
        "order_cost_m": plan.order_cost,
        "unreachable_cells": len(plan.unreachable),
        "planning_time_s": round(plan.timings["total_s"], 3),
        "timings_s": {k: round(v, 3) for k, v in plan.timings.items()},
        "lower_bound_m": bound.total_m,
        "gap_to_lower_bound": plan.path_length_m / bound.total_m - 1 if bound.total_m else None,
        "lower_bound": bound.as_dict(),
        "inspect_distance_m": cfg.inspect_distance,
        "standoff_m": args.standoff,
        "sweep_standoff_voxels": inp.sweep_standoff,
        "safety_radius_m": args.safety_radius,
        "min_altitude_m": args.min_altitude,
    }
    seen_step = first_seen_rows(inp.table, plan.poses, inp.cells.n)
    seeable = seeable_cells(inp)
    seen = seen_step >= 0
    summary.update({
        "coverage_rule": "one building at a time in the planned order (the env's training rule, paper 3.4)",
        "cells_seen": int(seen.sum()),
        "coverage_cells_seen": float(seen.mean()) if len(seen) else 1.0,
        "cells_seen_rule": "every cell in view counts (as tools/export_coverage.py and tools/report.py count)",
        "unseeable_cells": int((~seeable).sum()),
        "missed_seeable_cells": int((seeable & ~seen).sum()),
        "coverage_of_seeable": float(seen[seeable].mean()) if seeable.any() else 1.0,
    })
    if args.env_replay:
        stage("env replay")
        from taichi_city.env import InspectionEnv
        from taichi_city.routes import replay_route
        from taichi_city.runtime import init_taichi

        t0 = time.perf_counter()
        init_taichi(args.device)
        env = InspectionEnv(city, 1, cfg, device=args.device, building_order=plan.order)
        replay = replay_route(env, plan.poses)
        stats = env.episode_stats(0)
        summary["env_replay"] = {"coverage": replay.coverage, "path_length_m": replay.path_length_m,
                                 "turns": replay.turns, "steps": replay.steps, "collisions": stats["collisions"],
                                 "seconds": round(time.perf_counter() - t0, 2)}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    written.append("summary.json")
    return summary, plan, bound, inp, seen_step


def first_seen_rows(table, poses: np.ndarray, n_cells: int) -> np.ndarray:
    """Per cell, the route row whose pose first sees it under the paper's rule with every cell in view
    counting (-1 never): what the coverage export and the report count, the take-off row excluded."""
    seen = table.cells_seen(poses)
    seen[0] = -1
    rows = np.flatnonzero(seen >= 0)
    cells, first = np.unique(seen[rows], return_index=True)
    out = np.full(n_cells, -1, np.int64)
    out[cells] = rows[first]
    return out


def seeable_cells(inp: PlanInput, table=None) -> np.ndarray:
    """Bool per cell: some pose the route may reach (free, or allowed by the safety radius and minimum
    altitude, and connected to the take-off) sees it under the paper's rule (`table`: the plan's view table,
    or one of another inspect distance)."""
    from scipy import ndimage

    table = inp.table if table is None else table
    free = inp.grid == EMPTY if inp.allowed is None else inp.allowed
    labels, _ = ndimage.label(free)
    reach = labels == labels[tuple(inp.city.start_voxel)]
    pos = table.positions()
    out = np.zeros(inp.cells.n, bool)
    out[table.cell[reach[pos[:, 0], pos[:, 1], pos[:, 2]]]] = True
    return out


MAX_HINT_STANDOFF_M = 10
"""The largest --standoff the hint for unseeable cells tries (pilots fly 3-10 m)."""


def standoff_hint(inp: PlanInput, inspect_distance: float) -> int | None:
    """The smallest whole --standoff (m, up to `MAX_HINT_STANDOFF_M`) whose inspect distance lets some
    allowed pose see every cell, or None."""
    from taichi_city.planners import build_view_table

    for standoff in range(1, MAX_HINT_STANDOFF_M + 1):
        distance = standoff_voxels(standoff) - 0.5
        if distance <= inspect_distance:
            continue
        if seeable_cells(inp, build_view_table(inp.grid, inp.cells, distance)).all():
            return standoff
    return None


PLANNER_PHOTOS_RULE = ("the planner's own count: poses at which the camera sees a cell of the building being swept "
                       "that no earlier pose saw (one building at a time; the env replay and the mission count every "
                       "cell in view, so views of a neighbouring building's wall make them differ by a few, either way)")
REPLAY_PHOTOS_RULE = ("poses at which the camera sees a cell no earlier pose saw, every cell in view counting (the env "
                      "replay): the mission's photo points; planner_photos counts one building at a time")


def plan_camera_and_replay(args: PlanArgs, city, out: Path, written: list[str], stage=lambda what: None):
    """`--inspection camera`: the camera sweep, its files and its replay in the env under the camera rule
    (every cell in view counts, as in the coverage export); same returns as `plan_and_replay`, the bound
    None (the lower bound is the paper rule's)."""
    from taichi_city.planners.camera_sweep import plan_camera_sweep

    cfg = EnvConfig(inspection="camera", camera=CameraConfig(**dataclasses.asdict(args.camera)))
    stage("input: grid, facade cells, distances")
    inp = PlanInput.build(city, safety_radius_m=args.safety_radius, min_altitude_m=args.min_altitude)
    stage(f"order ({args.order}) and camera sweep")
    plan = plan_camera_sweep(city, cfg, args.order, args.overlap, seed=args.seed, time_limit_s=args.time_limit,
                             inp=inp)
    write_route_csv(out / "route.csv", plan.poses, city=city)
    (out / "order.json").write_text(json.dumps({"order": plan.order}))
    written += ["route.csv", "order.json"]
    geo = plan.geometry
    summary = {
        "city": str(args.city), "inspection": "camera", "camera": dataclasses.asdict(args.camera),
        "order_method": args.order, "seed": args.seed, "buildings": inp.cells.n_buildings, "cells": inp.cells.n,
        "coverage": plan.coverage, "path_length_m": plan.path_length_m, "turns": plan.turns, "steps": plan.steps,
        "photos": plan.photos, "planner_photos": plan.photos, "photos_rule": PLANNER_PHOTOS_RULE, "loops": plan.loops, "standoff_m": geo.distance_m, "loop_spacing_m": geo.spacing_m,
        "loop_band_m": [round(geo.band_lo_m, 3), round(geo.band_hi_m, 3)],
        "overlap": args.overlap, "speed_m_s": args.speed, "flight_time_s": round(plan.path_length_m / args.speed, 1),
        "unreachable_cells": len(plan.unreachable), "unseeable_cells": len(plan.unseeable),
        "order_cost_m": plan.order_cost,
        "planning_time_s": round(plan.timings["total_s"], 3),
        "timings_s": {k: round(v, 3) for k, v in plan.timings.items()},
        "safety_radius_m": args.safety_radius, "min_altitude_m": args.min_altitude,
    }
    quality = None
    if args.env_replay:
        stage("env replay")
        from taichi_city.env import InspectionEnv
        from taichi_city.routes import poses_to_actions
        from taichi_city.runtime import init_taichi

        t0 = time.perf_counter()
        init_taichi(args.device)
        replay_cfg = dataclasses.replace(cfg, one_building=False)
        env = InspectionEnv(city, 1, replay_cfg, device=args.device, quality=True)
        inspected_step = env.replay_steps(poses_to_actions(city, plan.poses))
        quality = env.cell_quality(0)
        stats = env.episode_stats(0)
        gsd = quality["gsd_mm"]
        if args.camera.required_gsd_mm is not None:
            at_gsd = np.isfinite(gsd) & (gsd <= args.camera.required_gsd_mm + 1e-6)
            summary["share_at_required_gsd"] = float(at_gsd.mean())
        seen = inspected_step >= 0
        seeable = np.ones(len(seen), bool)
        seeable[plan.unseeable] = False
        photos = int(len(np.unique(inspected_step[seen])))
        summary.update(photos=photos, photos_rule=REPLAY_PHOTOS_RULE)  # what the mission photographs
        summary["env_replay"] = {"coverage": float(seen.mean()), "coverage_of_seeable": float(seen[seeable].mean()),
                                 "photos": photos,
                                 "path_length_m": plan.path_length_m, "collisions": stats["collisions"],
                                 "seconds": round(time.perf_counter() - t0, 2)}
    else:
        inspected_step = np.full(inp.cells.n, -1, np.int64)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    written.append("summary.json")
    plan.quality = quality
    return summary, plan, None, inp, inspected_step


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        city = load_city(args.city)
    except CityError as e:
        print(f"plan_route: error: {e}", file=sys.stderr)
        return 2
    if args.mission:  # the geo-reference before planning: a missing origin or a contradicting --rotation
        from taichi_city.geo import GeoError
        from taichi_city.mission import MissionError, city_frame

        try:
            city_frame(city, tuple(args.origin) if args.origin else None, args.rotation)
        except (MissionError, GeoError) as e:
            print(f"plan_route: error: {e}", file=sys.stderr)
            return 2
    out = Path(args.out)
    written: list[str] = []
    stages = 3 + args.env_replay + args.export + bool(args.report) - (args.inspection == "camera")
    with tqdm(total=stages, desc="plan_route", unit="stage", disable=None, leave=False) as bar:
        started: list[str] = []

        def stage(what: str) -> None:
            if started:  # the previous stage is done
                bar.update()
            started.append(what)
            bar.set_postfix_str(what)

        status = plan_export_report(args, city, out, written, stage)
    if isinstance(status, int):
        return status
    summary, plan, bound, inp, inspected_step = status
    return print_and_mission(args, city, out, summary, plan, bound, inp)


def plan_export_report(args: PlanArgs, city, out: Path, written: list[str], stage):
    """Plan and replay, then the coverage export and the report: their results, or the exit status 2 of a
    failure (its one line printed)."""
    try:
        summary, plan, bound, inp, inspected_step = plan_and_replay(args, city, out, written, stage)
    except (RouteError, ValueError, RuntimeError, OSError) as e:
        done = f"; wrote only {', '.join(written)} in {out}" if written else ""
        print(f"plan_route: error: {e}{done}", file=sys.stderr)
        return 2
    if args.export:
        stage("coverage export")
        from taichi_city.export import export_coverage

        try:
            camera = {}
            if getattr(plan, "quality", None) is not None:
                camera = dict(quality=plan.quality, required_gsd_mm=args.camera.required_gsd_mm)
            export_coverage(out, city, inspected_step >= 0, plan.poses, cells=inp.cells, grid=inp.grid,
                            inspected_step=inspected_step, renderer=args.renderer,
                            extra={"planner": f"{planner_name(args)} + {args.order}", "one_building": False,
                                   "inspection": args.inspection}, headings=args.headings, **camera)
        except (ExportError, OSError) as e:
            print(f"plan_route: error: the export failed ({e}); wrote only {', '.join(written)} in {out}",
                  file=sys.stderr)
            return 2
    if args.report:
        stage("report")
        from taichi_city.report import ReportError, ReportRoute, rule_name, write_report

        name = f"{planner_name(args)} + {args.order}"
        if args.inspection == "camera":
            rule = EnvConfig(inspection="camera", camera=CameraConfig(**dataclasses.asdict(args.camera)))
        else:
            rule = EnvConfig(inspect_distance=summary.get("inspect_distance_m", EnvConfig.inspect_distance),
                             headings=args.headings)
        route = ReportRoute(name, plan.poses, inspected_step, summary.get("env_replay", {}).get("collisions", 0),
                            {"planner": name, "inspection": rule_name(rule)}, args.headings)
        try:
            done = write_report(args.report, city, [route], cells=inp.cells, grid=inp.grid, lower_bound=bound,
                                speed_m_s=args.speed)  # the flight time at the summary's speed
        except (ReportError, OSError) as e:
            print(f"plan_route: error: the report failed ({e}); the plan's files are in {out}", file=sys.stderr)
            return 2
        print(f"wrote {done.path} ({done.bytes / 1e6:.2f} MB)")
    return summary, plan, bound, inp, inspected_step


def print_and_mission(args: PlanArgs, city, out: Path, summary: dict, plan, bound, inp) -> int:
    """The summary lines, the `--mission` file, and the exit status (module docstring)."""
    replayed = "env_replay" in summary
    env_cov = summary.get("env_replay", {}).get("coverage", plan.coverage)
    if args.inspection == "camera":
        geo = plan.geometry
        rule = "env replay, camera rule" if replayed else "the planner's own tracking, camera rule"
        photo_rule = "" if replayed else " (the planner's count, one building at a time)"
        band = (f" (pitched {args.camera.pitch_deg:g} deg: each sees {geo.band_lo_m:+.2f} to {geo.band_hi_m:+.2f} m "
                f"about its height)") if args.camera.pitch_deg else ""
        print(f"{city.name}: camera sweep + {args.order}: {plan.path_length_m:,} m ({summary['flight_time_s']:,.0f} s at "
              f"{args.speed:g} m/s), {plan.turns:,} turns, {summary['photos']:,} photos{photo_rule}, {plan.loops:,} loops "
              f"{geo.spacing_m} m apart at {geo.distance_m:g} m from the walls{band}, coverage {env_cov:.4f} ({rule}; "
              f"{len(plan.unseeable)} cells no free pose sees), planned in {plan.timings['total_s']:.2f} s "
              f"-> {out}")
        if args.mission:
            if not replayed:  # the mission replays the route in the env under the camera rule
                from taichi_city.runtime import init_taichi

                init_taichi(args.device)
            cfg = EnvConfig(inspection="camera", camera=CameraConfig(**dataclasses.asdict(args.camera)))
            status = write_mission_files(args, city, plan, cfg, out, summary)
            if status:
                return status
        return 0 if summary.get("env_replay", {}).get("coverage_of_seeable", plan.coverage) == 1.0 else 1
    rule = "env replay" if replayed else "numpy replay"
    gap = "no gap: nothing to inspect" if summary["gap_to_lower_bound"] is None else \
        f"{summary['gap_to_lower_bound']:+.1%}"
    print(f"{city.name}: sweep ({args.sweep}) + {args.order} ({args.headings} headings): {plan.path_length_m:,.1f} m, "
          f"{plan.turns:,} turns, {plan.steps:,} steps, "
          f"coverage {env_cov:.4f} ({rule}, one building at a time in order), cells seen "
          f"{summary['coverage_cells_seen']:.4f} (every cell in view, as export_coverage and report count), lower "
          f"bound {bound.total_m:,} m ({gap}), planned in "
          f"{plan.timings['total_s']:.2f} s -> {out}")
    missed, unseeable = summary["missed_seeable_cells"], summary["unseeable_cells"]
    if summary["inspect_distance_m"] > EnvConfig.inspect_distance:
        print(f"plan_route: note: the inspect distance is {summary['inspect_distance_m']:g} m (raised from "
              f"{EnvConfig.inspect_distance:g} m so that --standoff {args.standoff:g} m still sees the walls)",
              file=sys.stderr)
    if unseeable:
        print(f"plan_route: of the {inp.cells.n - unseeable:,} cells some allowed pose sees, the route sees "
              f"{summary['coverage_of_seeable']:.4f}", file=sys.stderr)
        pilot = args.safety_radius > 0 or args.min_altitude > 0
        why = "no pose reachable from the take-off sees them (walled in)"
        if pilot:
            hint = standoff_hint(inp, summary["inspect_distance_m"])
            hint = (f"--standoff {hint} raises it far enough for every cell" if hint else
                    f"no --standoff up to {MAX_HINT_STANDOFF_M} m reaches them all")
            why = ("no pose the safety radius and minimum altitude allow sees them within the inspect distance "
                   f"{summary['inspect_distance_m']:g} m; {hint}")
            floor = int(city.start_voxel[2])  # the take-off voxel's floor, metres above the field's ground
            if args.min_altitude > 0 and floor > 0:
                why += (f" (--min-altitude counts from the take-off, {floor} m above the ground: the route keeps "
                        f"above {floor + args.min_altitude:g} m, so the walls below cannot be seen)")
        print(f"plan_route: {unseeable:,} of {inp.cells.n:,} cells cannot be seen: {why}", file=sys.stderr)
    if missed:
        print(f"plan_route: the route misses {missed:,} cells some reachable pose sees (coverage of the seeable "
              f"cells {summary['coverage_of_seeable']:.4f})", file=sys.stderr)
    if args.mission:
        zigzags = sum(1 for v in plan.sweeps.values() if v == "zigzag")
        if zigzags:  # shorter in metres, slower to fly: a waypoint at nearly every metre
            print(f"plan_route: note: {zigzags} building(s) flown by the zigzag (--sweep {args.sweep}), which climbs "
                  f"and descends one metre at nearly every step along the walls: the mission gets a waypoint there "
                  f"and flies far longer than by the loops (paper60: 532 against 216 min); --sweep loops, or --sweep "
                  f"best with --turn-cost, for the shorter flight", file=sys.stderr)
        cfg = EnvConfig(inspect_distance=summary["inspect_distance_m"], headings=args.headings)
        status = write_mission_files(args, city, plan, cfg, out, summary)
        if status:
            return status
    return 0 if missed == 0 else 1


def planner_name(args: PlanArgs) -> str:
    return "camera sweep" if args.inspection == "camera" else "sweep"


def _refusal_hint(city, poses, limits) -> str:
    """What to change when the mission is refused: the planner keeps the safety radius and the minimum altitude
    it is given, but flies wherever the city has cells, up to its ceiling."""
    poses = np.asarray(poses)
    top = float(poses[:, 2].max() - poses[0, 2])  # altitude above the take-off voxel's floor of the highest pose
    if top + 0.5 > limits.max_altitude_m:
        uncut = any(b.footprint is not None and b.footprint.clipped and b.footprint.cut_height is None
                    for b in city.buildings)
        cut = (f"; buildings cut at the ceiling with no \"cut_height\" (a city file imported before it was written) "
               f"have cells up to the ceiling ({city.size[2]} m): import again, so that their cells end at the "
               f"--max-height cap") if uncut else ""
        return (f"the route climbs to {top + 0.5:g} m above take-off, over the mission's maximum altitude "
                f"{limits.max_altitude_m:g} m, to inspect the city's walls up to its {city.size[2]} m ceiling{cut}; "
                f"or write it with tools/export_mission.py --max-altitude")
    return "plan with --safety-radius and --min-altitude"


def write_mission_files(args: PlanArgs, city, plan, cfg: EnvConfig, out: Path, summary: dict | None = None) -> int:
    """`--mission`: the planned route as a mission file, checked with the planning's safety radius and
    minimum altitude (the export's defaults, 1 m each, where the plan did not set them); its figures go into
    `summary` (rewritten to OUT/summary.json) under "mission", beside the route's own."""
    from dataclasses import replace

    from taichi_city.mission import SUFFIX, city_frame, export_route_mission
    from taichi_city.safety import SafetyLimits

    path = Path(args.mission_out) if args.mission_out else out / f"mission{SUFFIX[args.mission]}"
    try:
        limits = SafetyLimits()  # the export's defaults, or what the route was planned for
        if args.safety_radius > 0:
            limits = replace(limits, drone_radius_m=args.safety_radius, position_error_m=0.0)
        if args.min_altitude > 0:
            limits = replace(limits, min_altitude_m=args.min_altitude)
        frame = city_frame(city, tuple(args.origin) if args.origin else None, args.rotation)
        done = export_route_mission(city, plan.poses, path, args.mission, frame, limits, cfg,
                                    force_option=f"--force-unsafe to tools/export_mission.py --route {out / 'route.csv'}")
    except SafetyError as e:
        print(f"plan_route: the mission was refused: {e} ({_refusal_hint(city, plan.poses, limits)})", file=sys.stderr)
        return 1
    except (MissionError, GeoError, LimitError, OSError) as e:
        print(f"plan_route: error: the mission export failed ({e}); the plan's files are in {out}", file=sys.stderr)
        return 2
    print(f"mission: {done.text()}")
    for note in done.notes:  # as export_mission prints them
        print(f"plan_route: mission: {note}", file=sys.stderr)
    if summary is not None:
        summary["mission"] = mission_figures(done)
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return 0


def mission_figures(done) -> dict:
    """What summary.json records of the mission written (`mission.MissionExport`): its files and, as flown
    (take-offs, transits and returns included, at the mission's speed with its holds and turns), its length
    and time, which the route's own `path_length_m` and `flight_time_s` (moves only, at --speed) leave out."""
    m = done.mission
    return {
        "format": done.fmt, "files": [str(p) for p in done.paths], "waypoints": m.waypoints, "holds": m.holds,
        "photo_points": m.photo_points, "images": m.images, "gimbal_pitch_deg": m.gimbal_pitch_deg,
        "speed_m_s": m.limits.speed_m_s, "flown_length_m": round(sum(r.length_m for r in done.file_reports), 1),
        "flight_time_s": round(done.flight_time_s, 1),
        "closest_approach_m": round(min(r.min_clearance_m for r in done.file_reports), 3),
        "rule": "as flown: every file's take-off, transit, part of the route, return and landing, at the mission's "
                "speed with its holds and turns (the route's flight_time_s: its moves only, at --speed)",
    }


if __name__ == "__main__":
    sys.exit(main())
