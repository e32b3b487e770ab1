"""A seeded distribution of cities drawn on the fly, for training policies that fly any city.

`CityDistribution(difficulty, split).draw(seed)` returns a validated `City`, the same one for the same
arguments on any machine. Each draw picks a recipe (`RECIPES`: the style and shapes of one city), a
number of buildings, footprint and height ranges, a gap and a field size, places the footprints with the
generator (`citygen.generate_city`, boxes only), then dresses some boxes in other shapes: L, U and
courtyard (the generator's own unions of boxes), terraced rows (a footprint cut into touching units of
different heights) and turned polygons (a rectangle or an L rotated by an angle off the grid, inscribed
in the footprint), which the generator does not make. Every dressed shape stays inside its footprint
rectangle, so the generator's gaps hold. The start is any free voxel up to a little above the tallest
roof, with any of the four yaws.

`difficulty` in [0, 1] scales the three things that make a city hard: the number of buildings (1 at 0,
up to `max_buildings` at 1), the spread of heights (all 8 m at 0, the recipe's full range at 1) and the
share of non-box shapes (none at 0 in the box recipes; a third of the buildings at 0 in the shape
recipes, all of them at 1).

Held-out cities (`split="heldout"`) can never be drawn by training (`split="train"`), for two reasons
that each suffice:
1. Seeds: a draw's random stream is `SeedSequence((SPLIT_TAG[split], seed))` and the generator seed it
   derives is even for training and odd for held-out, at least `GENERATOR_SEED_BASE` (no bundled file
   uses a seed that large), so no training draw shares its layout stream with a held-out one.
2. Options: training fields have even x and y sides, held-out fields odd ones (`split_of(city)` reads it
   back), so no training city equals a held-out city whatever the seeds do.
`tools/heldout_suite.py` writes the held-out suite (`cities/heldout/`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .city import City, city_from_dict
from .citygen import CityGenError, LayoutParams, generate_city
from .citygen import _shape_boxes as shape_boxes  # the generator's L, U and courtyard: one source of the shapes

RECIPES = ("boxes", "mixed_heights", "grid", "clusters", "towers", "shapes", "terraced", "turned", "mixed")
"""City recipes, drawn uniformly unless a subset is given."""
SPLITS = ("train", "heldout")
SPLIT_TAG = {"train": 0x7472_6169, "heldout": 0x6865_6C64}
"""Entropy words that separate the splits' random streams ('trai', 'held')."""
GENERATOR_SEED_BASE = 2**32
"""Generator seeds of drawn cities start here (bundled generated cities use seeds under 100)."""

DRESSINGS = ("box", "L", "U", "courtyard", "terraced", "turned")
"""What a footprint rectangle can become."""
BASE_HEIGHT_M = 8
"""Height of every building at difficulty 0 (the paper's boxes)."""
MAX_FIELD = (256, 256, 56)
"""Largest field a draw makes (x, y, z metres): the pool's capacity follows from it."""
MAX_BUILDINGS = 64
"""Buildings of the largest draws (difficulty 1)."""
MARGIN_M = (6, 14)
"""Free border between the buildings and the field's sides (metres, drawn)."""
HEADROOM_M = (8, 16)
"""Free height above the tallest building up to the field's ceiling (metres, drawn)."""
START_ABOVE_ROOF_M = 4
"""Starts are drawn up to this far above the tallest roof."""
FILL = (0.18, 0.4)
"""Share of the field's inner area the footprints with their gaps take (drawn)."""
MAX_TRIES = 8
"""A layout that does not fit is retried in a field 15% larger, at most this many times."""
GRID_FILL = 0.85
"""Share of a grid city's blocks that hold a building (before the retries that widen a full field)."""
TURN_DEG = (12.0, 78.0)
"""Turned polygons are rotated by an angle drawn from this range (degrees off the grid)."""
TERRACE_UNIT_M = 3
"""Narrowest unit of a terraced row (metres)."""
TERRACE_UNITS = (2, 5)
"""Units per terraced row (drawn, fewer where the row is short)."""
TERRACE_MEAN_UNITS = 3.3
"""About the mean units per row: a city's building count counts the units, so it places fewer rows."""


@dataclass(frozen=True)
class Recipe:
    """One kind of city at difficulty 1. Ranges are inclusive `(min, max)` in metres."""

    footprint: tuple[int, int]
    height: tuple[int, int]
    gap: tuple[int, int]
    weights: dict[str, float]
    """Relative weight of each dressing of `DRESSINGS` at difficulty 1 (missing: 0)."""
    style: str = "uniform"
    long_side: tuple[int, int] | None = None
    """When set, footprints are `long_side x footprint` (turned either way): rows of houses."""
    shape_recipe: bool = False
    """Its non-box shapes keep a third of their weight at difficulty 0."""


RECIPE = {
    "boxes": Recipe((8, 12), (6, 10), (3, 8), {"box": 1.0}),
    "mixed_heights": Recipe((8, 20), (4, 40), (3, 6), {"box": 1.0}),
    "grid": Recipe((10, 16), (10, 40), (3, 3), {"box": 1.0}, style="grid"),
    "clusters": Recipe((8, 16), (4, 30), (3, 5), {"box": 1.0}, style="clustered"),
    "towers": Recipe((8, 14), (20, 40), (4, 8), {"box": 1.0}),
    "shapes": Recipe((12, 24), (8, 20), (3, 6), {"L": 1.0, "U": 1.0, "courtyard": 1.0}, shape_recipe=True),
    "terraced": Recipe((6, 10), (6, 16), (3, 6), {"terraced": 1.0}, long_side=(12, 30), shape_recipe=True),
    "turned": Recipe((10, 22), (6, 24), (3, 6), {"turned": 1.0}, shape_recipe=True),
    "mixed": Recipe((8, 22), (4, 40), (3, 6), {"box": 2.0, "L": 1.0, "U": 1.0, "courtyard": 1.0, "terraced": 1.0,
                                                 "turned": 1.0}, shape_recipe=True),
}


class CityDistError(ValueError):
    """Distribution parameters that cannot be drawn from; the message is one line."""


@dataclass(frozen=True)
class CityDistribution:
    """Cities drawn on the fly; see the module docstring. `draw(seed)` is deterministic."""

    difficulty: float = 1.0
    """0 (one 8 m box) to 1 (the recipes' full ranges)."""
    split: str = "train"
    """"train" or "heldout": disjoint seeds and field sizes."""
    recipes: tuple[str, ...] = RECIPES
    """Recipes drawn from, uniformly."""
    max_buildings: int = MAX_BUILDINGS
    """Buildings of a city at difficulty 1 are drawn from `max_buildings // 3` to `max_buildings`."""
    max_field: tuple[int, int, int] = MAX_FIELD
    """No field is larger than this (buildings are dropped to fit)."""

    def __post_init__(self) -> None:
        if not (isinstance(self.difficulty, (int, float)) and 0.0 <= self.difficulty <= 1.0):
            raise CityDistError(f"difficulty must be from 0 to 1, got {self.difficulty!r}")
        if self.split not in SPLITS:
            raise CityDistError(f"split must be one of {', '.join(SPLITS)}, got {self.split!r}")
        bad = sorted(set(self.recipes) - set(RECIPES))
        if bad or not self.recipes:
            raise CityDistError(f"unknown recipe(s) {', '.join(bad) or '(none)'}; choose from {', '.join(RECIPES)}")
        if not 1 <= self.max_buildings <= 1000:
            raise CityDistError(f"max_buildings must be 1 to 1000, got {self.max_buildings}")
        if min(self.max_field[:2]) < 48 or self.max_field[2] < 24:
            raise CityDistError(f"max_field must be at least 48 x 48 x 24 m, got {list(self.max_field)}")

    def rng(self, seed: int) -> np.random.Generator:
        """The random stream of draw `seed` in this split (independent of the difficulty)."""
        if not (isinstance(seed, (int, np.integer)) and seed >= 0):
            raise CityDistError(f"seed must be a whole number >= 0, got {seed!r}")
        return np.random.default_rng(np.random.SeedSequence((SPLIT_TAG[self.split], int(seed))))

    def draw(self, seed: int, name: str | None = None) -> City:
        """City number `seed` of this distribution (the same city for the same arguments)."""
        rng = self.rng(seed)
        recipe_name = self.recipes[int(rng.integers(len(self.recipes)))]
        gen_seed = GENERATOR_SEED_BASE + 2 * int(rng.integers(2**40)) + (self.split == "heldout")
        name = name or f"{self.split}_{recipe_name}_{seed}"
        return _draw(self, RECIPE[recipe_name], recipe_name, rng, gen_seed, name)

    def draw_many(self, seeds: range | list[int]) -> list[City]:
        return [self.draw(s) for s in seeds]


def split_of(city: City) -> str:
    """The split a drawn city belongs to, read from its field (even x and y sides: train; odd: heldout)."""
    x, y = city.size[0] % 2, city.size[1] % 2
    if x != y:
        return "neither"
    return "heldout" if x else "train"


# ------------------------------------------------------------------------------------------ drawing


def _span(rng: np.random.Generator, lo: int, hi: int) -> int:
    return int(rng.integers(lo, hi + 1))


def _toward(base: int, full: int, d: float) -> int:
    """The value at difficulty `d` between `base` (at 0) and `full` (at 1)."""
    return int(round(base + d * (full - base)))


def _draw(dist: CityDistribution, recipe: Recipe, recipe_name: str, rng: np.random.Generator, gen_seed: int,
          name: str) -> City:
    d = float(dist.difficulty)
    n_max = max(1, int(round(1 + d * (dist.max_buildings - 1))))
    n = _span(rng, max(1, n_max // 3), n_max)
    h_lo = min(_toward(BASE_HEIGHT_M, recipe.height[0], d), _toward(BASE_HEIGHT_M, recipe.height[1], d))
    h_hi = max(h_lo, _toward(BASE_HEIGHT_M, recipe.height[1], d))
    gap = _span(rng, *recipe.gap)
    margin = _span(rng, *MARGIN_M)
    ceiling = min(h_hi + _span(rng, *HEADROOM_M), dist.max_field[2])
    h_hi = min(h_hi, ceiling - HEADROOM_M[0])  # a low max_field: the tallest buildings lose height
    h_lo = min(h_lo, h_hi)
    probs = _dressing_probs(recipe, d)
    n_rects = max(1, int(round(n / (1 + probs[DRESSINGS.index("terraced")] * (TERRACE_MEAN_UNITS - 1)))))

    fp_lo, fp_hi = recipe.footprint
    if recipe.long_side is not None:  # rows: one side long, the other a house's depth
        long_x = bool(rng.integers(2))
        width = recipe.long_side if long_x else recipe.footprint
        depth = recipe.footprint if long_x else recipe.long_side
    else:
        width = depth = recipe.footprint
    params = dict(width=width, depth=depth, height=(h_lo, h_hi), gap=gap, margin=margin, style=recipe.style,
                  seed=gen_seed, name=name)
    if recipe.style == "grid":
        block = _span(rng, fp_lo, fp_hi)
        street = _span(rng, 3, 8)
        params.update(block=block, street=street, width=(max(fp_lo, block - 4), block),
                      depth=(max(fp_lo, block - 4), block), gap=min(gap, street))
        cell = block + street
    elif recipe.style == "clustered":
        params.update(clusters=_span(rng, 1, 4), spread=float(rng.uniform(12.0, 30.0)))
    if recipe.style != "grid":
        cell = math.sqrt((np.mean(width) + gap) * (np.mean(depth) + gap))
    fill = float(rng.uniform(*FILL)) if recipe.style != "grid" else GRID_FILL
    aspect = float(rng.uniform(0.75, 1.33))
    inner = math.sqrt(n_rects * cell * cell / fill)
    parity = 1 if dist.split == "heldout" else 0
    sx, sy = _side(inner * math.sqrt(aspect), margin, parity), _side(inner / math.sqrt(aspect), margin, parity)
    limit = tuple(s - (s % 2 != parity) for s in dist.max_field[:2])

    data = None
    for _ in range(MAX_TRIES):
        sx, sy = min(sx, limit[0]), min(sy, limit[1])
        lp = LayoutParams(n_buildings=n_rects, size=(sx, sy, ceiling), **params)
        try:
            data = generate_city(lp)
            break
        except CityGenError:
            if (sx, sy) == limit:
                n_rects = max(1, int(n_rects * 0.8))  # the largest field is full: fewer buildings
            sx, sy = _side((sx - 2 * margin) * 1.15, margin, parity), _side((sy - 2 * margin) * 1.15, margin, parity)
    if data is None:  # the loop's last fallback: one building always fits
        data = generate_city(LayoutParams(n_buildings=1, size=(sx, sy, ceiling), **params))

    data["buildings"] = [b for raw in data["buildings"] for b in _dress(raw, rng, probs, h_lo, h_hi)]
    data["description"] = (f"citydist {dist.split} recipe {recipe_name}, difficulty {d:g}: "
                           f"{data['description'].removesuffix(' (tools/city_gen.py)')}")
    city = city_from_dict(data, source=f"<citydist {name}>")
    return _with_start(city, rng, h_hi, ceiling)


def _dressing_probs(recipe: Recipe, d: float) -> np.ndarray:
    """Probability of each of `DRESSINGS` at difficulty `d`: the recipe's weights at 1; at 0, boxes for a box
    recipe and, for a shape recipe, two thirds boxes and a third its shapes (in their proportions)."""
    w = np.array([recipe.weights.get(s, 0.0) for s in DRESSINGS])
    full = w / w.sum()
    if not recipe.shape_recipe:
        return full
    shaped = w.copy()
    shaped[0] = 0.0
    easy = shaped / shaped.sum() / 3
    easy[0] = 2 / 3
    return (1 - d) * easy + d * full


def _side(inner: float, margin: int, parity: int) -> int:
    """A field side of at least `inner + 2 margin` metres whose parity is `parity` (0 even, 1 odd)."""
    side = max(int(math.ceil(inner)) + 2 * margin, 2 * margin + 8)
    return side + (side % 2 != parity)


def _dress(raw: dict[str, Any], rng: np.random.Generator, probs: np.ndarray, h_lo: int, h_hi: int) -> list[dict]:
    """A generated box building, turned into a dressing drawn with `probs` (one or more buildings)."""
    shape = DRESSINGS[int(rng.choice(len(DRESSINGS), p=probs))]
    (x0, y0, _), (x1, y1, h) = raw["min"], raw["max"]
    w, dp = x1 - x0, y1 - y0
    if shape in ("L", "U", "courtyard"):
        if min(w, dp) < 5:
            return [raw]
        return [shape_boxes(shape, int(rng.integers(4)), x0, y0, w, dp, h)]
    if shape == "terraced":
        return _terraced(rng, x0, y0, x1, y1, h, h_lo, h_hi) or [raw]
    if shape == "turned":
        fp = _turned(rng, x0, y0, x1, y1)
        return [{"footprint": fp, "height": h}] if fp else [raw]
    return [raw]


def _terraced(rng: np.random.Generator, x0: int, y0: int, x1: int, y1: int, h: int, h_lo: int,
              h_hi: int) -> list[dict] | None:
    """A row of touching footprint units along the rectangle's longer side, each its own height."""
    along_x = x1 - x0 >= y1 - y0
    lo, hi = (x0, x1) if along_x else (y0, y1)
    n_max = (hi - lo) // TERRACE_UNIT_M
    if n_max < 2:
        return None
    n = _span(rng, TERRACE_UNITS[0], min(n_max, TERRACE_UNITS[1]))
    cuts = np.sort(rng.choice(np.arange(1, n_max), size=n - 1, replace=False)) * TERRACE_UNIT_M + lo
    edges = [lo, *cuts.tolist(), hi]
    out = []
    for a, b in zip(edges[:-1], edges[1:]):
        uh = int(np.clip(h + _span(rng, -4, 4), max(3, h_lo), max(3, h_hi)))
        ring = [[a, y0], [b, y0], [b, y1], [a, y1]] if along_x else [[x0, a], [x1, a], [x1, b], [x0, b]]
        out.append({"footprint": ring, "height": uh})
    return out


def _turned(rng: np.random.Generator, x0: int, y0: int, x1: int, y1: int) -> list[list[float]] | None:
    """A rectangle or an L rotated off the grid, scaled to fit inside the rectangle (2 cm inside)."""
    if min(x1 - x0, y1 - y0) < 6:
        return None
    q = float(rng.uniform(0.45, 1.0))
    if rng.random() < 0.6:
        local = np.array([[-1, -q], [1, -q], [1, q], [-1, q]], dtype=np.float64)
    else:
        local = np.array([[-1, -1], [1, -1], [1, 0], [0, 0], [0, 1], [-1, 1]], dtype=np.float64) * [1, q]
    angle = math.radians(float(rng.uniform(*TURN_DEG)))
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    pts = local @ rot.T
    pts -= (pts.max(axis=0) + pts.min(axis=0)) / 2
    half = (pts.max(axis=0) - pts.min(axis=0)) / 2
    scale = min(((x1 - x0) / 2 - 0.02) / half[0], ((y1 - y0) / 2 - 0.02) / half[1])
    pts = pts * scale + [(x0 + x1) / 2, (y0 + y1) / 2]
    return np.round(pts, 2).tolist()


def _with_start(city: City, rng: np.random.Generator, h_hi: int, ceiling: int) -> City:
    """`city` with its start moved to a free voxel drawn uniformly up to a little above the tallest roof,
    and a drawn yaw. Free is read from the height map: every building stands on the ground."""
    sx, sy, _ = city.size
    top = np.zeros((sx, sy), dtype=np.int32)
    for b in city.buildings:
        for box in b.boxes:
            (bx0, by0, _), (bx1, by1, bz1) = box.min, box.max
            top[bx0:bx1, by0:by1] = np.maximum(top[bx0:bx1, by0:by1], bz1)
    k_max = min(ceiling - 1, h_hi + START_ABOVE_ROOF_M)
    free = (k_max + 1 - top).clip(min=0).ravel()  # free voxels per column with k <= k_max
    cum = np.cumsum(free)
    pick = int(rng.integers(int(cum[-1])))  # the pick-th free voxel, column by column
    col = int(np.searchsorted(cum, pick, side="right"))
    i, j = divmod(col, sy)
    k = int(top[i, j]) + pick - int(cum[col] - free[col])
    start = (i + 0.5, j + 0.5, k + 0.5)
    yaw = 90 * int(rng.integers(4))
    moved = dataclasses.replace(city, start=start, start_yaw_deg=yaw)
    for key in ("grid", "cells"):  # neither depends on the start: keep what was built
        if key in city.__dict__:
            moved.__dict__[key] = city.__dict__[key]
    return moved
