"""Mobile robot of seed chapter 4 (Table 4.1, 4.2) on a field with circular obstacles.

A differential-drive robot (5.5 kg, 0.27 x 0.27 x 0.15 m) modelled as a unicycle with speed, turn
rate and acceleration limits, updated every 10 ms control tick. Two ways to drive it:

- ``step_tick(v_cmd_mps, w_cmd_radps)``: one 10 ms tick of velocity commands (HIL operation, the
  firmware closes its own loops);
- ``step((rotation_rad, travel_m))`` / ``execute(rotation_rad, travel_m)``: one seed action, i.e.
  turn on the spot by ``rotation_rad`` relative to the current heading, then drive straight
  ``travel_m``; executed over as many ticks as the limits need by a built-in profile planner.

Action space of ``step`` (the seed's set, Table 4.2, is ``SEED_ACTIONS``; any values are accepted):

| index | name | unit | seed values |
|---|---|---|---|
| 0 | rotation relative to the heading (positive = counter-clockwise) | rad | -1, -0.5, 0, 0.5, 1 |
| 1 | travel distance, forward | m | 0.1, 0.3, 0.5 |

Tick command space of ``step_tick``:

| name | unit | limits |
|---|---|---|
| ``v_cmd_mps`` forward speed | m/s | clipped to +-``max_speed_mps`` (0.5), slewed at ``max_accel_mps2`` (1.0) |
| ``w_cmd_radps`` turn rate | rad/s | clipped to +-``max_turn_rate_radps`` (2.0), slewed at ``max_angular_accel_radps2`` (6.0) |

Observation (``numpy.ndarray`` shape (3,), true pose; the noisy tracker pose is ``info["tracked"]``):

| index | name | unit | range |
|---|---|---|---|
| 0 | x | m | field bounds (beyond: terminated, ``info["out_of_range"]``) |
| 1 | y | m | field bounds |
| 2 | heading, from +x counter-clockwise | rad | (-pi, pi] |

Both ``step`` and ``step_tick`` return ``(obs, 0.0, terminated, truncated, info)``; the reward is
computed by the host. ``info`` keys: ``collision`` (contact with an obstacle this step),
``obstacle`` (index or None), ``out_of_range``, ``tracked`` (noisy ``[x, y, heading]`` or ``None``
on a tracker dropout), ``ticks``, ``time_s``, ``velocity`` ``(v, w)``; ``step`` adds
``executed_rotation_rad`` and ``executed_travel_m``.

Collision model: the body is its bounding circle, radius ``body_radius_m = 0.19 m`` (half diagonal
of the 0.27 m square, so conservative for every heading). Pose at tick boundaries is the exact
unicycle arc; between them the swept path is its chord, and the chord is tested analytically against
every obstacle circle grown by the body radius, so no speed can tunnel through an obstacle. On contact
the robot stops at the contact point (velocity zeroed); motion away from the obstacle is allowed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from .cart_pendulum import wrap_angle
from .constraints import PlantConfigError, PlantStateError, params_from_dict

__all__ = [
    "MobileRobotParams",
    "MobileRobot",
    "FieldMap",
    "Obstacle",
    "KinectTrackerParams",
    "KinectTracker",
    "ObstacleInfo",
    "nearest_obstacle_or_edge",
    "nearest_obstacles",
    "SEED_ACTIONS",
    "SEED_ROTATIONS_RAD",
    "SEED_TRAVELS_M",
    "goal_offset",
    "bearing_to",
    "distance_to",
    "nearest_obstacle",
]

#: Table 4.2 action grid.
SEED_ROTATIONS_RAD: tuple[float, ...] = (-1.0, -0.5, 0.0, 0.5, 1.0)
SEED_TRAVELS_M: tuple[float, ...] = (0.1, 0.3, 0.5)
SEED_ACTIONS: tuple[tuple[float, float], ...] = tuple((r, t) for r in SEED_ROTATIONS_RAD for t in SEED_TRAVELS_M)


@dataclass(frozen=True)
class MobileRobotParams:
    """Robot constants; units in the names. Table 4.1 plus documented choices (ASSUMPTIONS.md)."""

    mass_kg: float = 5.5  # Table 4.1
    length_m: float = 0.27  # Table 4.1
    width_m: float = 0.27  # Table 4.1
    height_m: float = 0.15  # Table 4.1
    body_radius_m: float = 0.19  # bounding circle of the 0.27 m square (half diagonal 0.191 m)
    max_speed_mps: float = 0.5
    max_turn_rate_radps: float = 2.0
    max_accel_mps2: float = 1.0
    max_angular_accel_radps2: float = 6.0
    dt_s: float = 0.01  # control tick
    position_tolerance_m: float = 1e-4  # execute() stops when the remaining travel is below this
    angle_tolerance_rad: float = 1e-4  # execute() stops when the remaining rotation is below this

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> MobileRobotParams:
        """From an experiment-file table with these field names; unknown keys raise PlantConfigError."""
        return params_from_dict(cls, d)

    def __post_init__(self) -> None:
        for name in ("max_speed_mps", "max_turn_rate_radps", "max_accel_mps2", "max_angular_accel_radps2", "dt_s"):
            if getattr(self, name) <= 0:
                raise PlantConfigError(f"{name} must be > 0")


@dataclass(frozen=True)
class Obstacle:
    """A circular obstacle (cylinder seen from above): centre (x_m, y_m), radius r_m."""

    x_m: float
    y_m: float
    r_m: float

    def __post_init__(self) -> None:
        if self.r_m <= 0:
            raise PlantConfigError(f"obstacle radius must be > 0, got {self.r_m}")


@dataclass(frozen=True)
class FieldMap:
    """Rectangular field with circular obstacles and goals. Lengths in m, heading in rad.

    ``bounds_m = (x_min, x_max, y_min, y_max)``; ``start_pose = (x, y, heading)``;
    ``goals`` are points; a goal counts as reached within ``goal_radius_m`` (the host decides).
    """

    bounds_m: tuple[float, float, float, float] = (-5.0, 5.0, -5.0, 5.0)
    obstacles: tuple[Obstacle, ...] = field(default_factory=tuple)
    goals: tuple[tuple[float, float], ...] = field(default_factory=tuple)
    start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    goal_radius_m: float = 0.3

    def __post_init__(self) -> None:
        x0, x1, y0, y1 = self.bounds_m
        if not (x0 < x1 and y0 < y1):
            raise PlantConfigError(f"bad field bounds {self.bounds_m}")
        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        object.__setattr__(self, "goals", tuple((float(g[0]), float(g[1])) for g in self.goals))

    def inside(self, x_m: float, y_m: float) -> bool:
        """True when the point is inside the field (closed bounds)."""
        x0, x1, y0, y1 = self.bounds_m
        return x0 <= x_m <= x1 and y0 <= y_m <= y1

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> FieldMap:
        """From an experiment-file table.

        Keys: ``bounds_m = [x_min, x_max, y_min, y_max]`` or ``size_m = [w, h]`` (field centred on the
        origin); ``obstacles`` = list of ``[x, y, r]`` or tables ``{x_m, y_m, r_m}``; ``goals`` =
        list of ``[x, y]``; optional ``start_pose = [x, y, heading]`` and ``goal_radius_m``.
        """
        if "bounds_m" in d:
            b = d["bounds_m"]
            bounds = (float(b[0]), float(b[1]), float(b[2]), float(b[3]))
        elif "size_m" in d:
            w, h = (float(v) for v in d["size_m"])
            bounds = (-w / 2, w / 2, -h / 2, h / 2)
        else:
            bounds = cls.bounds_m
        obs: list[Obstacle] = []
        for o in d.get("obstacles", ()):
            if isinstance(o, Mapping):
                obs.append(Obstacle(float(o["x_m"]), float(o["y_m"]), float(o["r_m"])))
            else:
                obs.append(Obstacle(float(o[0]), float(o[1]), float(o[2])))
        sp = d.get("start_pose", (0.0, 0.0, 0.0))
        return cls(
            bounds_m=bounds,
            obstacles=tuple(obs),
            goals=tuple((float(g[0]), float(g[1])) for g in d.get("goals", ())),
            start_pose=(float(sp[0]), float(sp[1]), float(sp[2])),
            goal_radius_m=float(d.get("goal_radius_m", 0.3)),
        )


# ---------------------------------------------------------------------- geometry helpers


def distance_to(pose: Sequence[float] | np.ndarray, point: Sequence[float]) -> float:
    """Euclidean distance from the pose's position to a point, m."""
    return math.hypot(point[0] - pose[0], point[1] - pose[1])


def bearing_to(pose: Sequence[float] | np.ndarray, point: Sequence[float]) -> float:
    """Signed bearing of ``point`` relative to the heading, rad in (-pi, pi]; positive = to the left."""
    return wrap_angle(math.atan2(point[1] - pose[1], point[0] - pose[0]) - pose[2])


def goal_offset(
    pose: Sequence[float] | np.ndarray, goal: Sequence[float], *, frame: str = "world"
) -> tuple[float, float]:
    """Goal minus position, m: ``(dX, dY)`` in the world frame, or ``(forward, left)`` with ``frame="robot"``."""
    dx, dy = goal[0] - pose[0], goal[1] - pose[1]
    if frame == "world":
        return dx, dy
    if frame == "robot":
        c, s = math.cos(pose[2]), math.sin(pose[2])
        return c * dx + s * dy, -s * dx + c * dy
    raise PlantConfigError(f"frame must be 'world' or 'robot', got {frame!r}")


class ObstacleInfo(NamedTuple):
    """Nearest obstacle seen from a pose."""

    clearance_m: float  # centre distance minus obstacle radius minus body radius (0 = contact)
    bearing_rad: float  # signed bearing of the obstacle centre relative to the heading
    dx_m: float  # obstacle centre minus robot position, world frame
    dy_m: float
    index: int | None  # type: ignore[assignment]  # shadows tuple.index (public name); in field.obstacles, None if none


def nearest_obstacle(
    pose: Sequence[float] | np.ndarray, field_map: FieldMap, body_radius_m: float = 0.19
) -> ObstacleInfo:
    """The obstacle with the smallest clearance from the robot body; ``inf`` clearance if none."""
    best = ObstacleInfo(math.inf, 0.0, math.inf, math.inf, None)
    for i, o in enumerate(field_map.obstacles):
        dx, dy = o.x_m - pose[0], o.y_m - pose[1]
        clearance = math.hypot(dx, dy) - o.r_m - body_radius_m
        if clearance < best.clearance_m:
            best = ObstacleInfo(clearance, wrap_angle(math.atan2(dy, dx) - pose[2]), dx, dy, i)
    return best


def nearest_obstacle_or_edge(
    pose: Sequence[float] | np.ndarray, field_map: FieldMap, body_radius_m: float = 0.19
) -> ObstacleInfo:
    """As :func:`nearest_obstacle`, the field's edge counting as an obstacle too: the nearest of the obstacles
    and the four edges (an edge's clearance is the distance to it minus the body radius, its bearing the
    direction of the edge's nearest point, i.e. perpendicular to it; ``index`` -1 to -4)."""
    return nearest_obstacles(pose, field_map, body_radius_m, edges=True)[0]  # four edges: never empty


def nearest_obstacles(
    pose: Sequence[float] | np.ndarray,
    field_map: FieldMap,
    body_radius_m: float = 0.19,
    *,
    edges: bool = False,
    k: int | None = None,
) -> list[ObstacleInfo]:
    """Every obstacle (and with ``edges`` the four field edges, as in :func:`nearest_obstacle_or_edge`) seen from
    ``pose``, nearest first (ties in map order, the edges after the obstacles); with ``k`` only the ``k`` nearest
    (the same values: the others' bearings are not computed)."""
    # (clearance, index, dx, dy, the edge's bearing in the world or None for an obstacle's atan2)
    cands: list[tuple[float, int, float, float, float | None]] = []
    for i, o in enumerate(field_map.obstacles):
        dx, dy = o.x_m - pose[0], o.y_m - pose[1]
        cands.append((math.hypot(dx, dy) - o.r_m - body_radius_m, i, dx, dy, None))
    if edges:
        x0, x1, y0, y1 = field_map.bounds_m
        px, py = float(pose[0]), float(pose[1])
        cands.append((px - x0 - body_radius_m, -1, x0 - px, 0.0, math.pi))
        cands.append((x1 - px - body_radius_m, -2, x1 - px, 0.0, 0.0))
        cands.append((py - y0 - body_radius_m, -3, 0.0, y0 - py, -math.pi / 2))
        cands.append((y1 - py - body_radius_m, -4, 0.0, y1 - py, math.pi / 2))
    cands.sort(key=lambda c: c[0])  # stable: equal clearances keep map order
    if k is not None:
        del cands[k:]
    return [
        ObstacleInfo(
            c,
            wrap_angle(math.atan2(dy, dx) - pose[2]) if ang is None else wrap_angle(ang - float(pose[2])),
            dx,
            dy,
            i,
        )
        for c, i, dx, dy, ang in cands
    ]


def _first_contact(px: float, py: float, dx: float, dy: float, cx: float, cy: float, rr: float) -> float | None:
    """Smallest t in [0, 1] where the point p + t d is at distance rr from c, moving inward.

    Returns 0.0 when p is already at/inside the circle and d does not point outward; None when the
    segment stays outside (or starts inside and moves outward).
    """
    a = dx * dx + dy * dy
    if a == 0.0:
        return None  # not moving (turning on the spot cannot collide: the body is a circle)
    ex, ey = px - cx, py - cy
    c0 = ex * ex + ey * ey - rr * rr
    b = ex * dx + ey * dy  # half the linear coefficient
    if c0 <= 0.0:
        return None if b > 0.0 else 0.0
    if b >= 0.0:
        return None  # moving away: the distance does not decrease
    disc = b * b - a * c0
    if disc < 0.0:
        return None
    t = (-b - math.sqrt(disc)) / a
    return t if t <= 1.0 else None


# ---------------------------------------------------------------------- tracker


@dataclass(frozen=True)
class KinectTrackerParams:
    """External pose tracker standing in for the seed's Kinect (ASSUMPTIONS.md)."""

    position_std_m: float = 0.015
    heading_std_rad: float = 0.03
    dropout_probability: float = 0.0  # per measurement

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> KinectTrackerParams:
        """From an experiment-file table with these field names; unknown keys raise PlantConfigError."""
        return params_from_dict(cls, d)

    def __post_init__(self) -> None:
        if self.position_std_m < 0 or self.heading_std_rad < 0 or not 0.0 <= self.dropout_probability <= 1.0:
            raise PlantConfigError(f"bad tracker parameters {self}")


class KinectTracker:
    """Seeded noisy pose measurements: gaussian on x, y and heading, optional dropouts (``None``)."""

    def __init__(
        self, params: KinectTrackerParams | None = None, *, seed: int | np.random.SeedSequence | None = None
    ) -> None:
        self.params: KinectTrackerParams = params if params is not None else KinectTrackerParams()
        self.np_random: np.random.Generator = np.random.default_rng(seed)

    def reset(self, *, seed: int | np.random.SeedSequence | None = None) -> None:
        """Reseed when ``seed`` is given."""
        if seed is not None:
            self.np_random = np.random.default_rng(seed)

    def measure(self, pose: Sequence[float] | np.ndarray) -> np.ndarray | None:
        """Noisy ``[x, y, heading]`` (heading wrapped) or ``None`` on a dropout."""
        p = self.params
        # draw the same number of variates per call so dropouts do not shift later noise
        drop, nx, ny, nh = self.np_random.random(), *self.np_random.normal(0.0, 1.0, 3)
        if drop < p.dropout_probability:
            return None
        return np.array(
            [
                pose[0] + p.position_std_m * nx,
                pose[1] + p.position_std_m * ny,
                wrap_angle(pose[2] + p.heading_std_rad * nh),
            ]
        )


# ---------------------------------------------------------------------- robot


class MobileRobot:
    """Unicycle robot on a :class:`FieldMap`, Gymnasium-style, deterministic given ``seed``."""

    def __init__(
        self,
        params: MobileRobotParams | None = None,
        field_map: FieldMap | None = None,
        *,
        seed: int | None = None,
        tracker: KinectTracker | None = None,
        tracker_params: KinectTrackerParams | None = None,
    ) -> None:
        self.params: MobileRobotParams = params if params is not None else MobileRobotParams()
        self.field: FieldMap = field_map if field_map is not None else FieldMap()
        self._own_tracker = tracker is None
        self.tracker: KinectTracker = tracker if tracker is not None else KinectTracker(tracker_params)
        self._seed(seed)
        self.pose: np.ndarray = np.array(self.field.start_pose, dtype=float)
        self.v_mps: float = 0.0
        self.w_radps: float = 0.0
        self.time_s: float = 0.0

    def _seed(self, seed: int | None) -> None:
        ss = np.random.SeedSequence(seed)
        own, trk = ss.spawn(2)
        self.np_random = np.random.default_rng(own)
        if self._own_tracker:
            self.tracker.reset(seed=trk)

    # ------------------------------------------------------------------ gym API
    def observation(self) -> np.ndarray:
        """True pose ``[x, y, heading wrapped]``."""
        return np.array([self.pose[0], self.pose[1], wrap_angle(float(self.pose[2]))])

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start at ``options["pose"]``, or a seeded random free pose with ``options["random_start"]``,
        else at ``field.start_pose``; at rest."""
        if seed is not None:
            self._seed(seed)
        opts = options or {}
        if "pose" in opts:
            pose = np.array(opts["pose"], dtype=float)
        elif opts.get("random_start"):
            pose = self._random_free_pose()
        else:
            pose = np.array(self.field.start_pose, dtype=float)
        if pose.shape != (3,):
            raise PlantConfigError("pose must be [x, y, heading]")
        self.pose = pose
        self.v_mps = 0.0
        self.w_radps = 0.0
        self.time_s = 0.0
        return self.observation(), {"tracked": self.tracker.measure(self.pose), "time_s": 0.0}

    def _random_free_pose(self) -> np.ndarray:
        x0, x1, y0, y1 = self.field.bounds_m
        m = self.params.body_radius_m
        for _ in range(10000):
            x = self.np_random.uniform(x0 + m, x1 - m)
            y = self.np_random.uniform(y0 + m, y1 - m)
            h = self.np_random.uniform(-math.pi, math.pi)
            if nearest_obstacle((x, y, h), self.field, m).clearance_m > 0.0:
                return np.array([x, y, h])
        raise PlantStateError("no free start pose found")

    # ------------------------------------------------------------------ one tick
    def _tick(self, v_cmd_mps: float, w_cmd_radps: float) -> tuple[bool, int | None, bool]:
        """Advance one tick; return (collision, obstacle index, out_of_range)."""
        p = self.params
        h = p.dt_s
        if not (math.isfinite(v_cmd_mps) and math.isfinite(w_cmd_radps)):
            raise PlantConfigError("non-finite velocity command")
        v_cmd = min(max(v_cmd_mps, -p.max_speed_mps), p.max_speed_mps)
        w_cmd = min(max(w_cmd_radps, -p.max_turn_rate_radps), p.max_turn_rate_radps)
        dv = p.max_accel_mps2 * h
        dw = p.max_angular_accel_radps2 * h
        v = min(max(v_cmd, self.v_mps - dv), self.v_mps + dv)
        w = min(max(w_cmd, self.w_radps - dw), self.w_radps + dw)
        x, y, th = (float(q) for q in self.pose)
        # exact unicycle arc over the tick with constant (v, w)
        if abs(w) > 1e-12:
            nx = x + v / w * (math.sin(th + w * h) - math.sin(th))
            ny = y - v / w * (math.cos(th + w * h) - math.cos(th))
        else:
            nx = x + v * h * math.cos(th)
            ny = y + v * h * math.sin(th)
        dx, dy = nx - x, ny - y
        t_hit = math.inf
        hit: int | None = None
        for i, o in enumerate(self.field.obstacles):
            t = _first_contact(x, y, dx, dy, o.x_m, o.y_m, o.r_m + p.body_radius_m)
            if t is not None and t < t_hit:
                t_hit, hit = t, i
        if hit is not None:
            seg = math.hypot(dx, dy)
            t_stop = max(0.0, t_hit - (1e-9 / seg if seg > 0 else 0.0))
            self.pose = np.array([x + t_stop * dx, y + t_stop * dy, th + w * h * t_stop])
            self.v_mps = 0.0
            self.w_radps = 0.0
        else:
            self.pose = np.array([nx, ny, th + w * h])
            self.v_mps, self.w_radps = v, w
        self.time_s += h
        out = not self.field.inside(float(self.pose[0]), float(self.pose[1]))
        return hit is not None, hit, out

    def step_tick(
        self, v_cmd_mps: float, w_cmd_radps: float, *, measure: bool = True
    ) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One 10 ms tick with forward speed and turn-rate commands (limits applied). ``measure=False``: no
        ``info["tracked"]`` (None) and no draw from the built-in tracker, for a caller whose poses come from an
        external tracker."""
        collision, hit, out = self._tick(float(v_cmd_mps), float(w_cmd_radps))
        info = self._info(collision, hit, out, 1, measure)
        return self.observation(), 0.0, out, False, info

    def _info(self, collision: bool, hit: int | None, out: bool, ticks: int, measure: bool = True) -> dict[str, Any]:
        return {
            "collision": collision,
            "obstacle": hit,
            "out_of_range": out,
            "tracked": self.tracker.measure(self.pose) if measure else None,
            "ticks": ticks,
            "time_s": self.time_s,
            "velocity": (self.v_mps, self.w_radps),
        }

    # ------------------------------------------------------------------ seed actions
    def _profile(self, remaining: float, v_max: float, a_max: float) -> float:
        """Speed command that reaches ``remaining`` (>= 0) and stops there under limits."""
        h = self.params.dt_s
        # largest speed from which the discrete slew (a_max h per tick) still stops within `remaining`
        # after moving v h this tick: v h + v^2 / (2 a) - v h / 2 <= remaining
        v_stop = a_max * (-0.5 * h + math.sqrt(0.25 * h * h + 2.0 * remaining / a_max))
        return min(v_max, v_stop, remaining / h)

    def execute(self, rotation_rad: float, travel_m: float) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Turn on the spot by ``rotation_rad``, then drive ``travel_m`` (>= 0) straight; stops early on a
        collision or when leaving the field. Returns the Gymnasium 5-tuple for the whole action."""
        p = self.params
        if travel_m < 0:
            raise PlantConfigError("travel_m must be >= 0 (turn around with the rotation instead)")
        sign = 1.0 if rotation_rad >= 0 else -1.0
        target_rot = abs(float(rotation_rad))
        ticks = 0
        rotated = 0.0
        collision, hit, out = False, None, False
        budget = 10 + int(
            4 * (target_rot / p.max_turn_rate_radps + p.max_turn_rate_radps / p.max_angular_accel_radps2) / p.dt_s
        )
        while target_rot - rotated > p.angle_tolerance_rad and ticks < budget:
            w = sign * self._profile(target_rot - rotated, p.max_turn_rate_radps, p.max_angular_accel_radps2)
            h0 = float(self.pose[2])
            collision, hit, out = self._tick(0.0, w)
            ticks += 1
            rotated += sign * (float(self.pose[2]) - h0)
            if collision or out:
                break
        self.w_radps = 0.0
        travelled = 0.0
        if not (collision or out):
            budget = ticks + 10 + int(4 * (travel_m / p.max_speed_mps + p.max_speed_mps / p.max_accel_mps2) / p.dt_s)
            while travel_m - travelled > p.position_tolerance_m and ticks < budget:
                v = self._profile(travel_m - travelled, p.max_speed_mps, p.max_accel_mps2)
                x0, y0 = float(self.pose[0]), float(self.pose[1])
                collision, hit, out = self._tick(v, 0.0)
                ticks += 1
                travelled += math.hypot(float(self.pose[0]) - x0, float(self.pose[1]) - y0)
                if collision or out:
                    break
        self.v_mps = 0.0
        info = self._info(collision, hit, out, ticks)
        info["executed_rotation_rad"] = sign * rotated
        info["executed_travel_m"] = travelled
        return self.observation(), 0.0, out, False, info

    def step(self, action: Sequence[float] | np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Execute one seed action ``(rotation_rad, travel_m)``; see :meth:`execute`."""
        rot, travel = (float(a) for a in np.asarray(action, dtype=float).reshape(2))
        return self.execute(rot, travel)

    # ------------------------------------------------------------------ helpers bound to this robot
    def nearest_obstacle(self) -> ObstacleInfo:
        """Nearest obstacle from the true pose, with this robot's body radius."""
        return nearest_obstacle(self.pose, self.field, self.params.body_radius_m)

    def goal_offset(self, goal: Sequence[float], *, frame: str = "world") -> tuple[float, float]:
        """Goal minus true position (see :func:`goal_offset`)."""
        return goal_offset(self.pose, goal, frame=frame)

    def distance_to_goal(self, goal: Sequence[float]) -> float:
        """Distance from the true position to ``goal``, m."""
        return distance_to(self.pose, goal)

    def bearing_to_goal(self, goal: Sequence[float]) -> float:
        """Signed bearing of ``goal`` relative to the true heading, rad."""
        return bearing_to(self.pose, goal)
