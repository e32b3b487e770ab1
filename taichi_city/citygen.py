"""City generation: random layouts, the paper's curriculum, the city file writer and the top-down plot.

Layouts place N buildings one after another in a field, each on a free spot of the 1 m grid. A spot is
free when the building's footprint rectangle keeps `gap` metres from every placed rectangle (measured
along x or y: the free strip between two footprints is at least `gap` wide along one axis) and `margin`
metres from the field's sides. Each building first tries `PROPOSALS_PER_BUILDING` spots drawn from the
style's distribution; if all are taken it picks among every free spot, computed exactly from a summed
area table, and if there is none the request fails, saying how many buildings fitted. So generation
never loops forever, and the same parameters and seed give the same city, byte for byte.

Styles: `uniform` (every free spot alike), `grid` (blocks of `block` metres between streets of `street`
metres, buildings only inside blocks) and `clustered` (spots drawn around `clusters` random centres with
a normal spread of `spread` metres). Non-box shapes (L, U, courtyard) are unions of boxes carved from the
footprint rectangle, so the gap holds for them too.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from .city import EDGE_MARGIN_M, Box, Building, City, CityError, check_field_size, open_for_writing

STYLES = ("uniform", "grid", "clustered")
SHAPES = ("box", "L", "U", "courtyard")
MIN_SHAPED_FOOTPRINT_M = 3
"""Smallest footprint side (m) of an L, U or courtyard: a 1 m wall, a 1 m opening, a 1 m wall."""
DEFAULT_MARGIN_M = 10
"""Default free distance (m) from buildings to the field's sides, for layouts and GeoJSON imports."""
MIN_GAP_M = 1
"""Buildings made of boxes must keep at least 1 m apart (the city format's rule)."""
PROPOSALS_PER_BUILDING = 64
"""Random spots tried per building before the exact search over every free spot."""
PROGRESS_MIN_BUILDINGS = 1000
"""Requests of at least this many buildings show a progress bar."""
MAX_BUILDINGS = int(np.iinfo(np.int16).max)
"""The voxel grid stores building ids as int16."""

CURRICULUM_COUNTS = (1, 2, 3, 10, 20, 30, 60)
"""Paper section 4.1: after the three-wall stage, 1, 2, 3, 10, 20, 30 and 60 buildings."""
CURRICULUM_PAD_M = 20
"""Free space (m) kept beyond the farthest building of a cropped curriculum stage, before rounding."""
CURRICULUM_ROUND_M = 10
"""Cropped stage fields are rounded up to a multiple of this many metres."""
WALL_THICKNESS_M = 1
"""Thickness of the walls of the three-wall stage."""

PLOT_DPI = 110
PLOT_INCHES = 6.5


class CityGenError(ValueError):
    """A generation request that cannot be met; the message is one line, fit for a CLI."""


@dataclass(frozen=True)
class LayoutParams:
    """What to generate. Lengths in metres; ranges are inclusive `(min, max)`, equal for a fixed value."""

    n_buildings: int = 60
    size: tuple[int, int, int] = (340, 390, 40)
    seed: int = 0
    style: str = "uniform"
    gap: int = 3
    margin: int = DEFAULT_MARGIN_M
    width: tuple[int, int] = (10, 10)
    """Footprint extent along x."""
    depth: tuple[int, int] = (10, 10)
    """Footprint extent along y."""
    height: tuple[int, int] = (8, 8)
    shapes: tuple[str, ...] = ("box",)
    """Shapes drawn uniformly per building."""
    block: int = 40
    """Grid style: side of a block."""
    street: int = 10
    """Grid style: width of the streets between blocks."""
    clusters: int = 4
    """Clustered style: number of cluster centres."""
    spread: float = 30.0
    """Clustered style: standard deviation of a building's offset from its cluster centre."""
    start: tuple[float, float, float] = (0.5, 0.5, 0.5)
    cell: tuple[int, int] = (1, 2)
    name: str = "generated"

    def check(self) -> None:
        """Raise `CityGenError` for parameters no layout can satisfy before placing anything."""
        x, y, z = self.size
        if not 1 <= self.n_buildings <= MAX_BUILDINGS:
            raise CityGenError(f"the number of buildings must be 1 to {MAX_BUILDINGS}, got {self.n_buildings}")
        if min(self.size) < 2 * EDGE_MARGIN_M + 1:
            raise CityGenError(f"every side of the field must be at least {2 * EDGE_MARGIN_M + 1} m, "
                               f"got {list(self.size)}")
        try:
            check_field_size(self.size, "", "the field")  # before allocating the field's plan
        except CityError as e:
            raise CityGenError(str(e)) from None
        if self.seed < 0:
            raise CityGenError(f"the seed must be at least 0, got {self.seed}")
        if min(self.cell) < 1:
            raise CityGenError(f"cell width and height must be at least 1 m, got {list(self.cell)}")
        if self.style not in STYLES:
            raise CityGenError(f"unknown style {self.style!r}; choose from {', '.join(STYLES)}")
        if self.gap < MIN_GAP_M:
            raise CityGenError(f"the gap must be at least {MIN_GAP_M} m, got {self.gap}")
        if self.margin < EDGE_MARGIN_M:
            raise CityGenError(f"the margin must be at least {EDGE_MARGIN_M} m, got {self.margin}")
        for what, (lo, hi) in (("width", self.width), ("depth", self.depth), ("height", self.height)):
            if not 1 <= lo <= hi:
                raise CityGenError(f"the {what} range must satisfy 1 <= min <= max, got {lo}..{hi}")
        if self.height[1] > z - EDGE_MARGIN_M:
            raise CityGenError(f"buildings up to {self.height[1]} m need a field at least "
                               f"{self.height[1] + EDGE_MARGIN_M} m tall, got {z}")
        bad = sorted(set(self.shapes) - set(SHAPES))
        if bad or not self.shapes:
            raise CityGenError(f"unknown shape(s) {', '.join(bad) or '(none)'}; choose from {', '.join(SHAPES)}")
        if set(self.shapes) != {"box"} and min(self.width[0], self.depth[0]) < MIN_SHAPED_FOOTPRINT_M:
            raise CityGenError(f"L, U and courtyard shapes need footprints of at least {MIN_SHAPED_FOOTPRINT_M} m "
                               f"a side, got width {self.width[0]}, depth {self.depth[0]}")
        if self.style == "grid":
            if self.block < 1 or self.street < 0:
                raise CityGenError(f"grid blocks must be at least 1 m and streets at least 0 m, got "
                                   f"{self.block} and {self.street}")
            if max(self.width[1], self.depth[1]) > self.block:
                raise CityGenError(f"footprints up to {self.width[1]} x {self.depth[1]} m do not fit in "
                                   f"{self.block} m blocks")
        if self.style == "clustered" and not (1 <= self.clusters <= MAX_BUILDINGS and 0 < self.spread < math.inf):
            raise CityGenError(f"clustered layouts need 1 to {MAX_BUILDINGS} clusters and a finite spread above 0, "
                               f"got {self.clusters} and {self.spread}")
        for a, c in enumerate(self.start):
            if not 0 <= c < self.size[a] or c - math.floor(c) != 0.5:
                raise CityGenError(f"the start {list(self.start)} must be a voxel centre (ending in .5) inside "
                                   f"the field {list(self.size)}")

    def describe(self) -> str:
        """One line naming the parameters, written into the city file."""

        def span(r: tuple[int, int]) -> str:
            return str(r[0]) if r[0] == r[1] else f"{r[0]}..{r[1]}"

        style = self.style
        if style == "grid":
            style += f" ({self.block} m blocks, {self.street} m streets)"
        elif style == "clustered":
            style += f" ({self.clusters} clusters, spread {self.spread:g} m)"
        return (f"{self.n_buildings} buildings, {style} layout, seed {self.seed}, footprint {span(self.width)} x "
                f"{span(self.depth)} m, height {span(self.height)} m, shapes {'/'.join(self.shapes)}, gap "
                f"{self.gap} m, margin {self.margin} m (tools/city_gen.py)")


# ------------------------------------------------------------------------------------------ layouts


def generate_city(params: LayoutParams, progress: bool = False) -> dict[str, Any]:
    """Place the buildings and return the city as a JSON-ready dict; raise `CityGenError` if they don't fit."""
    params.check()
    rng = np.random.default_rng(params.seed)
    sx, sy, _ = params.size
    blocked = np.zeros((sx, sy), dtype=bool)  # cells a new footprint may not cover
    m = params.margin
    blocked[:m, :] = blocked[sx - m:, :] = blocked[:, :m] = blocked[:, sy - m:] = True
    if params.style == "grid":
        pitch = params.block + params.street
        blocked[(np.arange(sx) - m) % pitch >= params.block, :] = True
        blocked[:, (np.arange(sy) - m) % pitch >= params.block] = True
    blocked[int(params.start[0]), int(params.start[1])] = True  # never build on the start
    centres = rng.uniform([m, m], [sx - m, sy - m], size=(params.clusters, 2)) if params.style == "clustered" else None

    buildings = []
    with tqdm(total=params.n_buildings, disable=not progress, unit="building", desc="placing", leave=False) as bar:
        for n in range(params.n_buildings):
            buildings.append(_place_one(n, blocked, params, centres, rng))
            bar.update()
    return {
        "name": params.name,
        "size": list(params.size),
        "cell": list(params.cell),
        "start": list(params.start),
        "start_yaw_deg": 0,
        "description": params.describe(),
        "buildings": buildings,
    }


def _place_one(n: int, blocked: np.ndarray, params: LayoutParams, centres: np.ndarray | None,
               rng: np.random.Generator) -> dict[str, Any]:
    """Draw building `n`, place it on a free spot, block its surroundings and return its JSON."""
    sx, sy = blocked.shape
    w = int(rng.integers(params.width[0], params.width[1] + 1))
    d = int(rng.integers(params.depth[0], params.depth[1] + 1))
    h = int(rng.integers(params.height[0], params.height[1] + 1))
    shape = params.shapes[int(rng.integers(len(params.shapes)))]
    orientation = int(rng.integers(4))
    spot = _find_spot(blocked, w, d, params, centres, rng)
    if spot is None:
        raise CityGenError(
            f"only {n} of {params.n_buildings} buildings fitted: no free spot for a {w} x {d} m footprint "
            f"in the {sx} x {sy} m field ({params.style} layout, gap {params.gap} m, margin {params.margin} m); "
            "ask for fewer or smaller buildings, a larger field or a smaller gap"
        )
    x, y = spot
    g = params.gap
    blocked[max(x - g, 0):x + w + g, max(y - g, 0):y + d + g] = True
    return _shape_boxes(shape, orientation, x, y, w, d, h)


def _find_spot(blocked: np.ndarray, w: int, d: int, params: LayoutParams, centres: np.ndarray | None,
               rng: np.random.Generator) -> tuple[int, int] | None:
    """Lower-left corner of a free `w x d` spot drawn from the style's distribution, or None if none is free."""
    sx, sy = blocked.shape
    if w > sx or d > sy:
        return None
    for _ in range(PROPOSALS_PER_BUILDING):
        if centres is None:
            x, y = int(rng.integers(0, sx - w + 1)), int(rng.integers(0, sy - d + 1))
        else:
            c = centres[int(rng.integers(len(centres)))] + rng.normal(0.0, params.spread, 2)
            x, y = int(round(c[0] - w / 2)), int(round(c[1] - d / 2))
            if not (0 <= x <= sx - w and 0 <= y <= sy - d):
                continue
        if not blocked[x:x + w, y:y + d].any():
            return x, y
    # Exact search: the blocked-cell count of every window from a summed area table.
    table = np.zeros((sx + 1, sy + 1), dtype=np.int32 if sx * sy < 2**31 else np.int64)
    table[1:, 1:] = blocked.cumsum(axis=0).cumsum(axis=1)
    windows = table[w:, d:] - table[:-w, d:] - table[w:, :-d] + table[:-w, :-d]
    free = np.flatnonzero(windows == 0)
    if free.size == 0:
        return None
    if centres is None:
        pick = int(free[rng.integers(free.size)])
    else:
        xs, ys = np.divmod(free, windows.shape[1])
        mid = np.stack([xs + w / 2, ys + d / 2], axis=1)
        sq = ((mid[:, None, :] - centres[None]) ** 2).sum(axis=2)
        weight = np.exp(-sq / (2 * params.spread**2)).sum(axis=1)
        total = weight.sum()
        pick = int(free[rng.choice(free.size, p=weight / total)] if total > 0 else free[rng.integers(free.size)])
    x, y = divmod(pick, windows.shape[1])
    return int(x), int(y)


def _shape_boxes(shape: str, orientation: int, x: int, y: int, w: int, d: int, h: int) -> dict[str, Any]:
    """The building JSON of `shape` carved from the rectangle `[x, x+w) x [y, y+d)`, `h` tall.

    L: two arms half the footprint thick; U: a base and two arms a third thick, open on one side;
    courtyard: a ring a quarter of the shorter side thick. `orientation` (0..3) mirrors or turns it.
    """
    if shape == "box":
        return {"min": [x, y, 0], "max": [x + w, y + d, h]}
    if shape == "L":
        tx, ty = max(1, w // 2), max(1, d // 2)
        rects = [(0, 0, w, ty), (0, 0, tx, d)]
    elif shape == "U":
        tx, ty = max(1, w // 3), max(1, d // 3)
        if orientation < 2:  # open along +y or -y
            rects = [(0, 0, w, ty), (0, 0, tx, d), (w - tx, 0, w, d)]
        else:  # open along +x or -x
            rects = [(0, 0, tx, d), (0, 0, w, ty), (0, d - ty, w, d)]
    else:  # courtyard
        t = max(1, min(w, d) // 4)
        rects = [(0, 0, w, t), (0, d - t, w, d), (0, 0, t, d), (w - t, 0, w, d)]
    flip_x = (shape == "L" and orientation in (1, 3)) or (shape == "U" and orientation == 3)
    flip_y = (shape == "L" and orientation in (2, 3)) or (shape == "U" and orientation == 1)
    boxes = []
    for a0, b0, a1, b1 in rects:
        if flip_x:
            a0, a1 = w - a1, w - a0
        if flip_y:
            b0, b1 = d - b1, d - b0
        boxes.append({"min": [x + a0, y + b0, 0], "max": [x + a1, y + b1, h]})
    return {"boxes": boxes}


# ------------------------------------------------------------------------------------------ curriculum


def curriculum_order(city: City) -> list[int]:
    """Building ids in the order a growing field takes them in from the start corner.

    The first is the building nearest the start; each next one is the building that keeps the rectangle
    from the field's origin to the farthest building (plus `CURRICULUM_PAD_M`) smallest: shortest longer
    side, then least area, then nearest the start, then lowest id. So the field grows roughly as a square.
    """
    start = np.array(city.start[:2])
    far = np.array([b.bounds().max[:2] for b in city.buildings], dtype=np.float64)
    centre = np.array([[(b.bounds().min[a] + b.bounds().max[a]) / 2 for a in range(2)] for b in city.buildings])
    dist = np.linalg.norm(centre - start, axis=1)
    order = [int(np.lexsort((np.arange(len(dist)), dist))[0])]
    reach = far[order[0]].copy()
    left = [i for i in range(len(city.buildings)) if i != order[0]]
    while left:
        grown = np.maximum(reach, far[left]) + CURRICULUM_PAD_M
        best = left[int(np.lexsort((np.array(left), dist[left], grown.prod(axis=1), grown.max(axis=1)))[0])]
        order.append(best)
        reach = np.maximum(reach, far[best])
        left.remove(best)
    return order


def three_walls(building: Building) -> Building:
    """The south, east and north walls (`WALL_THICKNESS_M` thick) of a building's bounding box, open west.

    A city holds buildings only, so the paper's three-wall stage is this U of walls: its outside is three
    full walls; the inner faces and the two 1 m wall ends are facade cells as well.
    """
    (x0, y0, _), (x1, y1, z1) = building.bounds().min, building.bounds().max
    t = WALL_THICKNESS_M
    return Building((
        Box((x0, y0, 0), (x1, y0 + t, z1)),
        Box((x1 - t, y0, 0), (x1, y1, z1)),
        Box((x0, y1 - t, 0), (x1, y1, z1)),
    ))


def curriculum_stages(city: City, counts: tuple[int, ...] = CURRICULUM_COUNTS) -> list[tuple[str, City | None]]:
    """The stages `(name, city)`: three walls, then the first `counts` buildings of `curriculum_order`.

    Each stage keeps its buildings at their coordinates in `city` (same ids order, no shift) in a field
    cropped to the lower-left corner; a stage holding every building is `None`, meaning `city` itself.
    """
    n_all = len(city.buildings)
    if max(counts) > n_all:
        raise CityGenError(f"the curriculum needs {max(counts)} buildings, the city has {n_all}")
    order = curriculum_order(city)

    def stage(name: str, buildings: tuple[Building, ...]) -> City:
        far = np.max([b.bounds().max[:2] for b in buildings], axis=0) + CURRICULUM_PAD_M
        size = tuple(int(min(city.size[a], math.ceil(far[a] / CURRICULUM_ROUND_M) * CURRICULUM_ROUND_M))
                     for a in range(2)) + (city.size[2],)
        ids = [i for i, b in enumerate(city.buildings) if b in buildings]
        what = f"buildings {ids} of {city.name}" if ids else f"three walls of building {order[0]} of {city.name}"
        note = (f"Paper curriculum (section 4.1), stage {name}: {what} at their own coordinates, in the "
                f"field's lower-left {size[0]} x {size[1]} m (tools/city_gen.py --curriculum-from)")
        return City(f"{city.name}_{name}", size, city.cell, city.start, city.start_yaw_deg, buildings,
                    {"description": note})

    walls = three_walls(city.buildings[order[0]])
    stages: list[tuple[str, City | None]] = [("three_walls", stage("three_walls", (walls,)))]
    for n in counts:
        name = f"{n}_building" + ("s" if n > 1 else "")
        stages.append((name, None if n == n_all else stage(name, tuple(city.buildings[i] for i in sorted(order[:n])))))
    return stages


# ------------------------------------------------------------------------------------------ writing


def dumps_rows(data: dict[str, Any], rows: str = "buildings") -> str:
    """JSON text with one top-level key per line and one item of the list `data[rows]` per line, last.

    Used for city files (`rows="buildings"`) and the curriculum manifest (`rows="stages"`): stable and
    diff-friendly.
    """
    lines = [f" {json.dumps(k)}: {json.dumps(v)}," for k, v in data.items() if k != rows]
    body = ",\n".join(f"  {json.dumps(b)}" for b in data[rows])
    return "{\n" + "\n".join(lines) + f'\n {json.dumps(rows)}: [\n' + body + "\n ]\n}\n"


def plot_city(city: City, path: str | Path) -> None:
    """Top-down PNG: footprints shaded by height, building outlines, the start marked with a star."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sx, sy, _ = city.size
    top = np.zeros((sx, sy), dtype=np.int32)
    owner = np.full((sx, sy), -1, dtype=np.int32)
    for b_id, b in enumerate(city.buildings):
        for box in b.boxes:
            (x0, y0, _), (x1, y1, z1) = box.min, box.max
            top[x0:x1, y0:y1] = np.maximum(top[x0:x1, y0:y1], z1)
            owner[x0:x1, y0:y1] = b_id
    edge = np.zeros_like(top, dtype=bool)  # building cells next to another building or free space
    edge[:-1, :] |= owner[:-1, :] != owner[1:, :]
    edge[1:, :] |= owner[1:, :] != owner[:-1, :]
    edge[:, :-1] |= owner[:, :-1] != owner[:, 1:]
    edge[:, 1:] |= owner[:, 1:] != owner[:, :-1]
    edge &= owner >= 0

    fig, ax = plt.subplots(figsize=(PLOT_INCHES, PLOT_INCHES * 0.85 * float(np.clip(sy / sx, 0.5, 1.5))))
    extent = (0, sx, 0, sy)
    shade = ax.imshow(np.ma.masked_equal(top, 0).T, origin="lower", extent=extent, cmap="viridis",
                      vmin=0, vmax=max(1, int(top.max())), interpolation="nearest")
    ax.imshow(np.ma.masked_equal(edge, False).T, origin="lower", extent=extent, cmap="gray_r", vmin=0,
              vmax=1, alpha=0.45, interpolation="nearest")
    ax.plot(city.start[0], city.start[1], marker="*", color="red", markersize=15, markeredgecolor="black",
            linestyle="none", label="start", clip_on=False)
    ax.set_xlim(0, sx)
    ax.set_ylim(0, sy)
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    ax.set_title(f"{city.name}: {len(city.buildings)} buildings, field {sx} x {sy} x {city.size[2]} m", fontsize=10)
    ax.legend(loc="upper right", fontsize=8)
    fig.colorbar(shade, ax=ax, label="height (m)", shrink=0.8)
    fig.tight_layout()
    try:
        with open_for_writing(path, binary=True) as f:  # never through a symbolic link onto another file
            fig.savefig(f, format="png", dpi=PLOT_DPI, metadata={"Software": None})
    finally:
        plt.close(fig)
