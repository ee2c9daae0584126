"""Field maps for the mobile robot (seed fig. 4.7) as data: read from a table, or generated from a seed, and checked.

A map is a :class:`~hil_sim.plants.robot.FieldMap`: rectangular bounds, circular obstacles, goals in the order the
robot visits them, a start pose. :func:`check_map` refuses a map that cannot be run: obstacles that overlap,
a goal or the start inside an obstacle (grown by the robot's body radius) or outside the field, a goal the robot
cannot reach from the start; reachability is decided by A* on an occupancy grid (:func:`astar`) whose cells
are free when the robot's body fits there.

Generated maps (:func:`generate_map`) place ``n_obstacles`` obstacles of radius ``r_min_m..r_max_m`` uniformly,
each at least ``min_gap_m`` from the others' edges and from the start, then ``n_goals`` goals at least
``goal_clearance_m`` from every obstacle's edge and ``goal_spacing_m`` from each other, and retry until
:func:`check_map` accepts the whole map. One seed gives one map, on every machine.

Generator keys (``[map] generate = {...}``): ``seed`` (required), ``n_obstacles``, ``r_min_m``, ``r_max_m``,
``min_gap_m``, ``n_goals``, ``goal_clearance_m``, ``goal_spacing_m``, ``size_m`` ([w, h], centred on the
origin), ``start_pose``, ``goal_radius_m``.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from .plants.constraints import PlantConfigError
from .plants.robot import FieldMap, Obstacle

__all__ = ["GENERATOR_DEFAULTS", "astar", "check_map", "generate_map", "map_from_spec", "occupancy"]

GENERATOR_DEFAULTS: dict[str, Any] = {
    "n_obstacles": 6,
    "r_min_m": 0.3,
    "r_max_m": 0.5,
    "min_gap_m": 0.8,
    "n_goals": 5,
    "goal_clearance_m": 0.6,
    "goal_spacing_m": 2.0,
    "size_m": [10.0, 10.0],
    "start_pose": [-4.0, -4.0, 0.0],
    "goal_radius_m": 0.3,
}
GRID_M = 0.1  #: A* cell size


def occupancy(fmap: FieldMap, body_radius_m: float, cell_m: float = GRID_M) -> tuple[np.ndarray, float, float]:
    """Boolean grid (True = blocked) of cell centres where the body would touch an obstacle or leave the field."""
    x0, x1, y0, y1 = fmap.bounds_m
    nx, ny = int(math.ceil((x1 - x0) / cell_m)), int(math.ceil((y1 - y0) / cell_m))
    xs = x0 + (np.arange(nx) + 0.5) * cell_m
    ys = y0 + (np.arange(ny) + 0.5) * cell_m
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    blocked = (
        (gx < x0 + body_radius_m) | (gx > x1 - body_radius_m) | (gy < y0 + body_radius_m) | (gy > y1 - body_radius_m)
    )
    for o in fmap.obstacles:
        blocked |= np.hypot(gx - o.x_m, gy - o.y_m) <= o.r_m + body_radius_m
    return blocked, x0, y0


def astar(blocked: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]] | None:
    """Shortest 8-connected path of free cells from ``start`` to ``goal`` (A*, octile heuristic), None if none."""
    nx, ny = blocked.shape
    if blocked[start] or blocked[goal]:
        return None
    sq2 = math.sqrt(2.0)

    def h(c: tuple[int, int]) -> float:
        dx, dy = abs(c[0] - goal[0]), abs(c[1] - goal[1])
        return max(dx, dy) + (sq2 - 1.0) * min(dx, dy)

    g = {start: 0.0}
    came: dict[tuple[int, int], tuple[int, int]] = {}
    heap = [(h(start), start)]
    done: set[tuple[int, int]] = set()
    while heap:
        _, c = heapq.heappop(heap)
        if c in done:
            continue
        if c == goal:
            path = [c]
            while c in came:
                c = came[c]
                path.append(c)
            return path[::-1]
        done.add(c)
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                if dx == 0 and dy == 0:
                    continue
                n = (c[0] + dx, c[1] + dy)
                if not (0 <= n[0] < nx and 0 <= n[1] < ny) or blocked[n]:
                    continue
                if dx and dy and (blocked[c[0] + dx, c[1]] or blocked[c[0], c[1] + dy]):
                    continue  # no corner cutting
                ng = g[c] + (sq2 if dx and dy else 1.0)
                if ng < g.get(n, math.inf):
                    g[n] = ng
                    came[n] = c
                    heapq.heappush(heap, (ng + h(n), n))
    return None


def check_map(fmap: FieldMap, body_radius_m: float = 0.19, where: str = "map") -> None:
    """Raises PlantConfigError naming what makes the map unusable (see the module docstring)."""
    obs = fmap.obstacles
    for i in range(len(obs)):
        for j in range(i + 1, len(obs)):
            a, b = obs[i], obs[j]
            if math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) < a.r_m + b.r_m:
                raise PlantConfigError(f"{where}: obstacles {i} and {j} overlap ({a} and {b})")
    if not fmap.goals:
        raise PlantConfigError(f"{where}: no goals")
    points = [("start", (fmap.start_pose[0], fmap.start_pose[1]))] + [
        (f"goal {i}", g) for i, g in enumerate(fmap.goals)
    ]
    for name, (x, y) in points:
        if not fmap.inside(x, y):
            raise PlantConfigError(f"{where}: {name} ({x:g}, {y:g}) is outside the field {list(fmap.bounds_m)}")
        for j, o in enumerate(obs):
            if math.hypot(x - o.x_m, y - o.y_m) <= o.r_m + body_radius_m:
                raise PlantConfigError(
                    f"{where}: {name} ({x:g}, {y:g}) is inside obstacle {j} (grown by the robot's "
                    f"body radius {body_radius_m} m)"
                )
    blocked, x0, y0 = occupancy(fmap, body_radius_m)

    def cell(p: tuple[float, float]) -> tuple[int, int]:
        return (
            min(int((p[0] - x0) / GRID_M), blocked.shape[0] - 1),
            min(int((p[1] - y0) / GRID_M), blocked.shape[1] - 1),
        )

    prev_name, prev = points[0]
    for name, p in points[1:]:
        if astar(blocked, cell(prev), cell(p)) is None:
            raise PlantConfigError(
                f"{where}: {name} ({p[0]:g}, {p[1]:g}) cannot be reached from the {prev_name} "
                "(no path for the robot's body, A* on a 0.1 m grid)"
            )
        prev_name, prev = name, p


def generate_map(seed: int, body_radius_m: float = 0.19, **kw: Any) -> FieldMap:
    """The map of a generator seed (module docstring); PlantConfigError for an unknown key or no valid map."""
    bad = sorted(set(kw) - set(GENERATOR_DEFAULTS))
    if bad:
        raise PlantConfigError(
            f"map.generate: unknown key(s) {', '.join(bad)} (known: seed, {', '.join(GENERATOR_DEFAULTS)})"
        )
    c = {**GENERATOR_DEFAULTS, **kw}
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise PlantConfigError(f"map.generate.seed: must be an integer >= 0, got {seed!r}")
    if not 0 < c["r_min_m"] <= c["r_max_m"]:
        raise PlantConfigError(f"map.generate: needs 0 < r_min_m <= r_max_m, got {c['r_min_m']}, {c['r_max_m']}")
    if c["n_obstacles"] < 0 or c["n_goals"] < 1 or c["min_gap_m"] < 0:
        raise PlantConfigError("map.generate: n_obstacles >= 0, n_goals >= 1 and min_gap_m >= 0 are needed")
    w, hgt = (float(v) for v in c["size_m"])
    bounds = (-w / 2, w / 2, -hgt / 2, hgt / 2)
    start = tuple(float(v) for v in c["start_pose"])
    rng = np.random.default_rng([seed, 0x4D4150])  # "MAP"
    margin = body_radius_m + 0.3
    for _attempt in range(200):
        obs: list[Obstacle] = []
        for _ in range(2000):
            if len(obs) == c["n_obstacles"]:
                break
            r = float(rng.uniform(c["r_min_m"], c["r_max_m"]))
            x = float(rng.uniform(bounds[0] + r + margin, bounds[1] - r - margin))
            y = float(rng.uniform(bounds[2] + r + margin, bounds[3] - r - margin))
            if math.hypot(x - start[0], y - start[1]) < r + body_radius_m + c["min_gap_m"]:
                continue
            if all(math.hypot(x - o.x_m, y - o.y_m) >= r + o.r_m + c["min_gap_m"] for o in obs):
                obs.append(Obstacle(x, y, r))
        goals: list[tuple[float, float]] = []
        for _ in range(2000):
            if len(goals) == c["n_goals"]:
                break
            x = float(rng.uniform(bounds[0] + margin, bounds[1] - margin))
            y = float(rng.uniform(bounds[2] + margin, bounds[3] - margin))
            if any(math.hypot(x - o.x_m, y - o.y_m) < o.r_m + c["goal_clearance_m"] for o in obs):
                continue
            prev = [(start[0], start[1])] + goals
            if all(math.hypot(x - g[0], y - g[1]) >= c["goal_spacing_m"] for g in prev):
                goals.append((x, y))
        if len(obs) < c["n_obstacles"] or len(goals) < c["n_goals"]:
            continue
        fmap = FieldMap(
            bounds_m=bounds,
            obstacles=tuple(obs),
            goals=tuple(goals),
            start_pose=start,  # type: ignore[arg-type]
            goal_radius_m=float(c["goal_radius_m"]),
        )
        try:
            check_map(fmap, body_radius_m, f"generated map {seed}")
        except PlantConfigError:
            continue
        return fmap
    raise PlantConfigError(
        f"map.generate: no valid map with these settings from seed {seed} (too many obstacles or goals for the field?)"
    )


def map_from_spec(spec: Mapping[str, Any], body_radius_m: float = 0.19) -> FieldMap:
    """A checked map from an experiment's ``[map]`` table: either the map's own keys (FieldMap.from_dict) or
    ``generate = {seed = N, ...}``."""
    spec = dict(spec)
    if "generate" in spec:
        gen = dict(spec.pop("generate"))
        if spec:
            raise PlantConfigError(f"map: with generate, no other keys ({', '.join(sorted(spec))})")
        if "seed" not in gen:
            raise PlantConfigError("map.generate.seed: missing")
        return generate_map(gen.pop("seed"), body_radius_m, **gen)
    known = {"bounds_m", "size_m", "obstacles", "goals", "start_pose", "goal_radius_m"}
    bad = sorted(set(spec) - known)
    if bad:
        raise PlantConfigError(f"map: unknown key(s) {', '.join(bad)} (known: generate, {', '.join(sorted(known))})")
    try:
        fmap = FieldMap.from_dict(spec)
    except (KeyError, TypeError, IndexError, ValueError) as e:
        if isinstance(e, PlantConfigError):
            raise
        raise PlantConfigError(f"map: malformed ({e})") from e
    check_map(fmap, body_radius_m)
    return fmap
