"""Small random cities for the tests."""

import numpy as np

from taichi_city.city import City, city_from_dict


def random_city(seed: int, size=(18, 16, 8), n_buildings: int = 3, max_side: int = 4) -> City:
    """A few random boxes or two-box unions, separated by >= 1 m, with the start in free space."""
    rng = np.random.default_rng(seed)
    taken = np.zeros(size[:2], dtype=bool)
    buildings = []
    for _ in range(200):
        if len(buildings) == n_buildings:
            break
        boxes = []
        w, d = rng.integers(1, max_side + 1, 2)
        x0, y0 = rng.integers(1, size[0] - w - 1), rng.integers(1, size[1] - d - 1)
        h = int(rng.integers(1, size[2] - 1))
        boxes.append(((x0, y0, 0), (x0 + w, y0 + d, h)))
        if rng.random() < 0.4 and x0 + w + 2 < size[0] - 1:  # an L made of two boxes
            w2 = int(rng.integers(1, 3))
            boxes.append(((x0 + w, y0, 0), (x0 + w + w2, y0 + 1, max(1, h - 2))))
        footprint = np.zeros_like(taken)
        for (a, b, _), (c, e, _) in boxes:
            footprint[max(a - 1, 0):c + 1, max(b - 1, 0):e + 1] = True
        if (footprint & taken).any() or any(c > size[0] - 1 for _, (c, _, _) in boxes):
            continue
        for (a, b, _), (c, e, _) in boxes:
            taken[a:c, b:e] = True
        buildings.append({"boxes": [{"min": list(map(int, lo)), "max": list(map(int, hi))} for lo, hi in boxes]})
    free = np.argwhere(~taken)
    sx, sy = free[rng.integers(len(free))]
    return city_from_dict({
        "name": f"random{seed}", "size": list(size), "cell": [1, 2],
        "start": [sx + 0.5, sy + 0.5, float(rng.integers(0, 3)) + 0.5],
        "start_yaw_deg": int(rng.integers(0, 4)) * 90,
        "buildings": buildings,
    })


def plans_by_sweep(cities: dict, sweeps: tuple[str, ...], headings: tuple[int, ...] = (4, 8)) -> dict:
    """`{(name, H): (city, PlanInput, {sweep: Plan})}` for each city maker of `cities` at each heading count."""
    from taichi_city.config import EnvConfig
    from taichi_city.planners import PlanInput, plan_route

    out = {}
    for name, make in cities.items():
        c = make()
        for h in headings:
            inp = PlanInput.build(c, EnvConfig(headings=h))
            out[name, h] = (c, inp, {s: plan_route(c, inp=inp, sweep=s) for s in sweeps})
    return out


def assert_covers_with_legal_steps(inp, by_sweep: dict, headings: int) -> None:
    """Every plan of `by_sweep` sees every cell (numpy replay of the env's rule) with legal lattice steps."""
    from taichi_city.city import EMPTY
    from taichi_city.planners.lattice import first_bad_step

    for sweep, plan in by_sweep.items():
        assert plan.coverage == 1.0 and not plan.unreachable, sweep
        assert first_bad_step(inp.grid == EMPTY, plan.poses, headings) is None, sweep
