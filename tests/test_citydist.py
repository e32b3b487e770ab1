"""The city distribution: deterministic draws, every recipe valid, difficulty, varied starts, and the
train / held-out separation."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from taichi_city.city import EMPTY, city_from_dict, load_city
from taichi_city.citydist import (
    GENERATOR_SEED_BASE,
    RECIPES,
    CityDistError,
    CityDistribution,
    split_of,
)

SMALL = dict(max_buildings=12, max_field=(128, 128, 56))


def generator_seed(city) -> int:
    return int(city.extra["description"].split(" seed ")[1].split(",")[0])


def test_same_seed_same_city_other_seed_other_city():
    dist = CityDistribution(0.7, **SMALL)
    a, b, c = dist.draw(5), dist.draw(5), dist.draw(6)
    assert json.dumps(a.to_json()) == json.dumps(b.to_json())
    assert a.content_hash != c.content_hash


@pytest.mark.parametrize("recipe", RECIPES)
def test_every_recipe_gives_valid_cities(recipe):
    dist = CityDistribution(1.0, recipes=(recipe,), **SMALL)
    for seed in range(3):
        city = dist.draw(seed)
        again = city_from_dict(city.to_json())  # the file format round trip validates it again
        assert again.content_hash == city.content_hash
        assert city.grid[city.start_voxel] == EMPTY
        assert city.cells.n > 0
        assert all(c <= m for c, m in zip(city.size, SMALL["max_field"]))
        assert f"recipe {recipe}" in city.extra["description"]


def test_shapes_of_the_recipes():
    """Terraced rows touch (footprints sharing an edge), turned polygons are off the grid, L/U/courtyard are
    unions of boxes."""
    terraced = CityDistribution(1.0, recipes=("terraced",), **SMALL).draw(1)
    fps = [b.footprint for b in terraced.buildings if b.footprint is not None]
    assert len(fps) >= 2
    xs = {round(p[0], 3) for fp in fps for p in fp.outer} | {round(p[1], 3) for fp in fps for p in fp.outer}
    assert all(float(x).is_integer() for x in xs)
    grid = terraced.grid
    touching = (grid[:-1] != EMPTY) & (grid[1:] != EMPTY) & (grid[:-1] != grid[1:])
    touching_y = (grid[:, :-1] != EMPTY) & (grid[:, 1:] != EMPTY) & (grid[:, :-1] != grid[:, 1:])
    assert touching.any() or touching_y.any()
    turned = CityDistribution(1.0, recipes=("turned",), **SMALL).draw(2)
    angles = []
    for b in turned.buildings:
        if b.footprint is not None:
            p = np.array(b.footprint.outer)
            e = np.diff(np.vstack([p, p[:1]]), axis=0)
            angles += list(np.degrees(np.arctan2(e[:, 1], e[:, 0])) % 90)
    assert angles and all(5 < a < 85 for a in angles)
    shapes = CityDistribution(1.0, recipes=("shapes",), **SMALL).draw(3)
    assert sum(len(b.boxes) >= 3 for b in shapes.buildings) >= len(shapes.buildings) // 2


def test_difficulty_scales_buildings_heights_and_shapes():
    easy = CityDistribution(0.0).draw_many(range(12))
    hard = CityDistribution(1.0, max_buildings=40).draw_many(range(12))
    for city in easy:
        tops = {bx.max[2] for b in city.buildings for bx in b.boxes}
        assert tops == {8}
    assert max(len(c.buildings) for c in easy if "recipe terraced" not in c.extra["description"]) == 1
    assert np.mean([len(c.buildings) for c in hard]) > 10
    heights = [bx.max[2] for c in hard for b in c.buildings for bx in b.boxes]
    assert min(heights) < 8 < max(heights) and max(heights) >= 25
    box_recipes = CityDistribution(0.0, recipes=("boxes", "towers"))
    assert all(len(b.boxes) == 1 and b.footprint is None for s in range(6) for b in box_recipes.draw(s).buildings)


def test_starts_and_yaws_vary():
    cities = CityDistribution(0.5, **SMALL).draw_many(range(16))
    starts = {c.start for c in cities}
    assert len(starts) == 16
    assert len({c.start_yaw_deg for c in cities}) == 4
    assert len({c.start[2] for c in cities}) > 3  # not all on the ground
    assert len({c.size[:2] for c in cities}) > 8  # field sizes vary


def test_train_and_heldout_never_meet():
    train = CityDistribution(1.0, **SMALL).draw_many(range(20))
    held = CityDistribution(1.0, split="heldout", **SMALL).draw_many(range(20))
    assert all(split_of(c) == "train" for c in train) and all(split_of(c) == "heldout" for c in held)
    assert all(generator_seed(c) % 2 == 0 and generator_seed(c) >= GENERATOR_SEED_BASE for c in train)
    assert all(generator_seed(c) % 2 == 1 and generator_seed(c) >= GENERATOR_SEED_BASE for c in held)
    assert not {c.content_hash for c in train} & {c.content_hash for c in held}
    assert train[0].content_hash != held[0].content_hash  # the same seed number in the two splits


def test_bad_parameters_are_one_line():
    for kwargs, message in [(dict(difficulty=1.5), "difficulty must be from 0 to 1"),
                            (dict(split="test"), "split must be one of train, heldout"),
                            (dict(recipes=("boxes", "castles")), "unknown recipe"),
                            (dict(max_buildings=0), "max_buildings must be 1 to 1000")]:
        with pytest.raises(CityDistError, match=message):
            CityDistribution(**kwargs)
    with pytest.raises(CityDistError, match="seed must be a whole number >= 0"):
        CityDistribution().draw(-1)


def test_the_bundled_heldout_suite_regenerates(tmp_path):
    """`cities/heldout/*.json` are what tools/heldout_suite.py writes, byte for byte, and all held-out."""
    r = subprocess.run([sys.executable, "tools/heldout_suite.py", "--out", str(tmp_path), "--no-png"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    bundled = sorted(Path("cities/heldout").glob("*.json"))
    assert [p.name for p in bundled] == sorted(p.name for p in tmp_path.glob("*.json"))
    for p in bundled:
        assert (tmp_path / p.name).read_bytes() == p.read_bytes(), p.name
        assert split_of(load_city(p)) == "heldout"


def test_fields_stay_within_max_field():
    dist = CityDistribution(1.0, max_buildings=8, max_field=(64, 72, 24))
    for city in dist.draw_many(range(12)):
        assert all(c <= m for c, m in zip(city.size, (64, 72, 24))), city.size
