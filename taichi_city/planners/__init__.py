"""Classical inspection routes: facade sweeps, lattice travel, building orders and a lower bound.

`plan_route(city, order, sweep=...)` gives a `Plan` (poses, building order, numpy replay of the env's rule);
the facade sweep is one of `SWEEPS` (loops, columns, walls, hybrid, zigzag, or per building the shortest);
`lower_bound(inp)` a provable bound on the path length of any route that inspects every cell. Both at
4 or 8 headings (`EnvConfig.headings`). Plain numpy; no Taichi.
"""

from .bound import LowerBound, lower_bound
from .lattice import ViewTable, build_view_table, shortest_path, simulate_inspection
from .order import ORDERS, building_distances, solve_order
from .plan import SWEEPS, Plan, PlanInput, fly_order, plan_route

__all__ = [
    "ORDERS", "SWEEPS", "LowerBound", "Plan", "PlanInput", "ViewTable", "build_view_table", "building_distances",
    "fly_order", "lower_bound", "plan_route", "shortest_path", "simulate_inspection", "solve_order",
]
