"""D2 drone (seed 3.3): the rules of rapid position control among obstacles by three knowledges, in float.

The firmware (firmware/app/design_d2_drone.c) recognises s = (x, y, vx, vy) on the grid of Table 3.5 and picks
the target angles theta_roll, theta_pitch, theta_yaw from Q_roll, Q_pitch, Q_yaw every second; the host learns.
This module holds what both the training adapter (:mod:`mflc.designs.d2_drone`) and a host-side dense reference
use:

* the reward of eq. 3.5, ``rew = (d_s - d_s' + 1) / d_s'`` (d: horizontal distance to the target), with the
  constant of 3.3.3 (-2) when the step ends out of range or on an obstacle (and, as the seed's "failed to reach
  the target within the designated simulation time", when the episode's time runs out);
* the update of eq. 3.3-3.4 applied to each knowledge with its own action and its own Q_max over s';
* the geometry checks of the experiment (start, targets, obstacles, range).

The knowledges are independent learners sharing one reward, as the seed's fig. 3.16 draws them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mflc.errors import ConfigError
from mflc.learning.recognition import Axis, centre_out_bin

__all__ = ["D2DroneConfig", "check_geometry", "q_update", "reward", "state_index"]


@dataclass(frozen=True)
class D2DroneConfig:
    """A validated D2 drone experiment (experiments/d2_drone_obstacles.toml)."""

    name: str
    seed: int
    x_axis: tuple[float, float, float]
    y_axis: tuple[float, float, float]
    v_axis: tuple[float, float, float]
    angle_axis: tuple[float, float, float]
    alpha: float
    gamma: float
    initial_q: float
    reward_fail: float
    reward_timeout: float
    min_distance_m: float
    policy: str
    epsilon: float
    eval_policy: str
    episodes_per_target: int
    eval_episodes: int
    episode_time_s: float
    renew_s: float
    end_at_capture: bool
    start: tuple[float, float]
    altitude_m: float
    bounds_m: float
    obstacles: tuple[tuple[float, float, float], ...]
    targets: tuple[tuple[float, float], ...]
    capture_m: float
    hold_tolerance_m: float
    pd_kp: float
    pd_kd: float
    max_angle_rad: float
    yaw_hold_rad: float
    pd_latch: bool
    thrust: float
    transport: str
    mavlink_out: str = "udpout:127.0.0.1:14550"
    #: the last of ``episodes_per_target`` learning episodes that choose with ``eval_policy`` and still learn;
    #: the first of them that reaches the target ends the target's learning (docs/ASSUMPTIONS.md, "D2 drone")
    settle_episodes: int = 0
    #: every ``probe_every``-th learning episode before the settling ones is a settling episode too (a probe):
    #: greedy on fixed knowledge, learned after only if it failed, and ending the learning if it reached the
    #: target; 0: no probes (docs/ASSUMPTIONS.md, "D2 drone")
    probe_every: int = 0
    plant_overrides: dict[str, Any] = field(default_factory=dict)
    sensors: dict[str, Any] = field(default_factory=dict)

    @property
    def axes(self) -> tuple[Axis, Axis, Axis, Axis]:
        """The state axes in the firmware's order: x, y, vx, vy."""
        v = Axis(*self.v_axis)
        return Axis(*self.x_axis), Axis(*self.y_axis), v, v

    @property
    def angle(self) -> Axis:
        return Axis(*self.angle_axis)

    def action_angle(self, action: int) -> float:
        """The target angle [rad] of an action index: centre-out order (disc_centre_out_bin), so action 0 is
        the level angle and a greedy choice in an unvisited state (all values equal) flies level."""
        return self.angle.value(centre_out_bin(self.angle.n, action))

    def angle_action(self, angle_rad: float) -> int:
        """The action index whose angle is nearest ``angle_rad`` (the inverse of :meth:`action_angle`)."""
        n = self.angle.n
        b = self.angle.index(angle_rad)
        return next(i for i in range(n) if centre_out_bin(n, i) == b)

    @property
    def n_states(self) -> int:
        n = 1
        for a in self.axes:
            n *= a.n
        return n


def is_probe(cfg: D2DroneConfig, j: int) -> bool:
    """Whether learning episode ``j`` (0-based, of a target) is a probe: every ``probe_every``-th one."""
    return cfg.probe_every > 0 and (j + 1) % cfg.probe_every == 0


def settle_from(cfg: D2DroneConfig, n_eps: int) -> int:
    """The learning episode (of a target's ``n_eps``) from which every episode is a settling episode."""
    return n_eps - min(cfg.settle_episodes, n_eps)


def settles(cfg: D2DroneConfig, j: int, n_eps: int) -> bool:
    """Whether a target's learning episode ``j`` of ``n_eps`` is a settling episode (greedy on fixed knowledge,
    learned after it only if it failed): one of the last ``settle_episodes``, or a probe before them."""
    return j < n_eps and (j >= settle_from(cfg, n_eps) or is_probe(cfg, j))


def state_index(cfg: D2DroneConfig, x: float, y: float, vx: float, vy: float) -> int:
    """Row-major state index of (x, y, vx, vy) (nearest grid points, ends clamped), as disc_state_index."""
    s = 0
    for ax, v in zip(cfg.axes, (x, y, vx, vy), strict=True):
        s = s * ax.n + ax.index(v)
    return s


def reward(cfg: D2DroneConfig, d_prev_m: float, d_now_m: float) -> float:
    """Eq. 3.5: (d_s - d_s' + 1) / d_s', d_s' bounded below by ``min_distance_m`` (the target's own point)."""
    return (d_prev_m - d_now_m + 1.0) / max(d_now_m, cfg.min_distance_m)


def q_update(cfg: D2DroneConfig, q: np.ndarray, s: int, a: int, rew: float, s_next: int | None) -> None:
    """Eq. 3.3-3.4 on one knowledge: Q(s, a) = (1 - alpha) Q(s, a) + alpha (rew + gamma max_a' Q(s', a')),
    without the bootstrap term when the step ended the trajectory (``s_next`` None)."""
    target = rew if s_next is None else rew + cfg.gamma * float(np.max(q[s_next]))
    q[s, a] = (1.0 - cfg.alpha) * q[s, a] + cfg.alpha * target


def clearance_m(obstacles: Sequence[tuple[float, float, float]], x: float, y: float, body_radius_m: float) -> float:
    """Smallest gap between the body circle and an obstacle cylinder [m] (negative: overlapping)."""
    if not obstacles:
        return math.inf
    return min(math.hypot(x - ox, y - oy) - d / 2.0 - body_radius_m for ox, oy, d in obstacles)


def check_geometry(cfg: D2DroneConfig, where: str, body_radius_m: float) -> None:
    """Bad geometry refused before training starts: obstacles over the start or a target, a target or the start
    outside the state range or the arena."""
    ax, ay = cfg.axes[0], cfg.axes[1]
    lim_x = (max(ax.lo, -cfg.bounds_m), min(ax.hi, cfg.bounds_m))
    lim_y = (max(ay.lo, -cfg.bounds_m), min(ay.hi, cfg.bounds_m))
    points = [("arena.start", cfg.start)] + [(f"arena.targets[{i}]", t) for i, t in enumerate(cfg.targets)]
    for what, (x, y) in points:
        if not (lim_x[0] <= x <= lim_x[1] and lim_y[0] <= y <= lim_y[1]):
            raise ConfigError(
                f"{where}: {what}: ({x:g}, {y:g}) m is outside the state range x {list(lim_x)}, "
                f"y {list(lim_y)} m (recognition axes and arena.bounds_m)"
            )
        for j, (ox, oy, d) in enumerate(cfg.obstacles):
            gap = math.hypot(x - ox, y - oy) - d / 2.0 - body_radius_m
            if gap <= 0.0:
                raise ConfigError(
                    f"{where}: arena.obstacles[{j}]: the cylinder at ({ox:g}, {oy:g}) m, {d:g} m across, "
                    f"overlaps {what} ({x:g}, {y:g}) m with the vehicle's body radius "
                    f"{body_radius_m:g} m"
                )
    for j, (_, _, d) in enumerate(cfg.obstacles):
        if d <= 0:
            raise ConfigError(f"{where}: arena.obstacles[{j}]: diameter must be > 0, got {d:g}")
    if math.hypot(cfg.start[0] - cfg.targets[0][0], cfg.start[1] - cfg.targets[0][1]) < 0 or any(
        math.hypot(cfg.start[0] - tx, cfg.start[1] - ty) <= cfg.capture_m for tx, ty in cfg.targets
    ):
        raise ConfigError(f"{where}: arena.targets: a target lies within control.capture_m of the start")


# ---------------------------------------------------------------------------------------------- the float reference
_Step = tuple[int, int, int, float, int | None]  # knowledge, s, a, reward, s' (None: the trajectory ended)


def _learn_step(
    cfg: D2DroneConfig,
    q: np.ndarray,
    deferred: list[_Step] | None,
    t: int,
    s: int,
    a: int,
    rew: float,
    s_next: int | None,
) -> None:
    """One knowledge's update now, or kept in ``deferred`` (a settling episode) to be applied after the episode."""
    if deferred is not None:
        deferred.append((t, s, a, rew, s_next))
    else:
        q_update(cfg, q[t], s, a, rew, s_next)


def run_reference(
    cfg: D2DroneConfig,
    plant: Any,
    target: int,
    seed: int,
    *,
    first_trial: int = 0,
    episodes: int | None = None,
    on_episode: Any = None,
) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """The same rules on dense float tables without the firmware: one target's learning episodes then its greedy
    episodes, on the exact plant (``plant``: the rig factory's ``plant(spec)``, a Quadrotor), the firmware's
    recognition (mm-resolution measurements, nearest grid point), decision timing (the first tick and every
    ``renew_s``), capture with the latch, and draws (PCG32 seeded with ``trial_seed(seed, k)``, epsilon-greedy on the
    int16 images, roll, pitch, yaw in that order). Trial k of the target is global trial ``first_trial + k``.

    Returns the three dense knowledges (3, n_states, n_actions) and one record per episode (``reached``,
    ``held``, ``collision``, ``out_of_range``, ``time_s``, ``final_error_m``)."""
    from mflc.learning.policy import epsilon_greedy, greedy, mode_rng, roulette, trial_seed
    from mflc.learning.rules import quantise

    n_eps = cfg.episodes_per_target if episodes is None else episodes
    q = np.full((3, cfg.n_states, cfg.angle.n), cfg.initial_q)
    tx, ty = cfg.targets[target]
    renew = int(round(cfg.renew_s / 0.01))
    n_ticks = int(round(cfg.episode_time_s / 0.01))
    lim = cfg.max_angle_rad
    radius = float(plant.params.body_radius_m)
    records = []
    j = -1
    while j + 1 < n_eps + cfg.eval_episodes:
        j += 1
        learning = j < n_eps
        rng = mode_rng(trial_seed(seed, first_trial + j))
        settling = settles(cfg, j, n_eps)
        pol = cfg.eval_policy if settling or not learning else cfg.policy
        plant.reset(options={"position": list(cfg.start), "altitude_m": cfg.altitude_m})
        att = (0.0, 0.0, 0.0)
        prev: tuple[int, list[int], float] | None = None
        captured_at = None
        since = renew
        started = False
        event = None
        # a settling episode's steps are learned after it, only if it did not reach the target
        deferred: list[_Step] | None = [] if settling else None
        for k in range(n_ticks):
            x, y = round(plant.x * 1000) / 1000, round(plant.y * 1000) / 1000
            vx, vy = round(plant.vx * 1000) / 1000, round(plant.vy * 1000) / 1000
            d = math.isqrt(int(round((tx - x) * 1000)) ** 2 + int(round((ty - y) * 1000)) ** 2) / 1000
            s = state_index(cfg, x, y, vx, vy)
            if captured_at is not None or math.hypot(tx - x, ty - y) < cfg.capture_m:
                if captured_at is None:
                    captured_at = k + 1
                    if prev is not None and learning:
                        for t in range(3):
                            _learn_step(cfg, q, deferred, t, prev[0], prev[1][t], reward(cfg, prev[2], d), None)
                    prev = None
                    if learning and cfg.end_at_capture:
                        break
                pitch = max(-lim, min(lim, -cfg.pd_kp * (tx - x) + cfg.pd_kd * vx))
                roll = max(-lim, min(lim, cfg.pd_kp * (ty - y) - cfg.pd_kd * vy))
                att = (roll, pitch, cfg.yaw_hold_rad)
                if not cfg.pd_latch and math.hypot(tx - x, ty - y) >= cfg.capture_m:
                    captured_at, started = None, False
            elif not started or since >= renew:
                started, since = True, 0
                acts = []
                for t in range(3):
                    row = [int(v) for v in quantise(q[t, s], 12)]
                    if pol == "greedy":
                        acts.append(greedy(row))
                    elif pol == "epsilon":
                        acts.append(epsilon_greedy(rng, row, cfg.epsilon)[0])
                    else:
                        acts.append(roulette(rng, row, 1))
                if prev is not None and learning:
                    for t in range(3):
                        _learn_step(cfg, q, deferred, t, prev[0], prev[1][t], reward(cfg, prev[2], d), s)
                prev = (s, acts, d)
                att = tuple(max(-lim, min(lim, cfg.action_angle(a))) for a in acts)  # type: ignore[assignment]
            since += 1
            plant.step({"roll": att[0], "pitch": att[1], "yaw": att[2], "altitude_m": cfg.altitude_m})
            if clearance_m(cfg.obstacles, plant.x, plant.y, radius) < 0:
                event = "collision"
            elif abs(plant.x) > cfg.bounds_m or abs(plant.y) > cfg.bounds_m:
                event = "range"
            if event is not None:
                break
        if prev is not None and learning:
            for t in range(3):
                _learn_step(
                    cfg, q, deferred, t, prev[0], prev[1][t], cfg.reward_fail if event else cfg.reward_timeout, None
                )
        final = math.hypot(tx - plant.x, ty - plant.y)
        rec = {
            "episode": j,
            "learning": learning,
            "reached": captured_at is not None and event is None,
            "held": captured_at is not None and event is None and final <= cfg.hold_tolerance_m,
            "collision": event == "collision",
            "out_of_range": event == "range",
            "time_s": None if captured_at is None else captured_at * 0.01,
            "final_error_m": final,
        }
        records.append(rec)
        if on_episode is not None:
            on_episode(rec)
        if settling and rec["reached"]:
            j = n_eps - 1  # settled: the greedy choice reaches the target, the evaluation comes next
        elif deferred:
            for t, s_, a_, rew_, nxt in deferred:
                q_update(cfg, q[t], s_, a_, rew_, nxt)
    return q, records
