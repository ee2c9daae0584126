"""Quadrotor plant of the seed's chapter 3.3 (Table 3.4), with its inner attitude and altitude loops.

The seed learns *target angles* (roll, pitch, yaw) for an aerial hovering vehicle flying at constant
altitude (z = 1 m) among cylindrical obstacles.  This plant is the vehicle as the learner sees it: an
attitude-stabilised quadrotor whose on-board loops track the commanded angles and hold the altitude,
so that horizontal motion comes from tilting the thrust vector.  It is not a rotor-level model.

Frames and conventions
----------------------
* World frame: **NED**, the MAVLink / PX4 local frame: x north, y east, z *down*; origin on the ground
  at the start point.  Flying at 1 m altitude is ``z = -1``; :attr:`Quadrotor.altitude_m` is ``-z``.
  NED was chosen so that position, velocity and attitude mean the same thing in this plant, in
  ``LOCAL_POSITION_NED`` / ``ATTITUDE`` of the MAVLink stand-in vehicle and in a real PX4 SITL.
* Body frame: FRD (forward, right, down).  Attitude is the aerospace Z-Y-X Euler triple (yaw, then pitch,
  then roll), exactly MAVLink's ``ATTITUDE.roll/pitch/yaw``.  With yaw = 0: positive roll (right side
  down) accelerates east (+y); positive pitch (nose up) accelerates south (-x).
* ``p, q, r`` are body angular rates (FRD), computed from the Euler rates.

Observation (``numpy.ndarray``, shape (12,), float64)
-----------------------------------------------------
=====  ======  ======  ==========================  ==========================================
index  name    unit    range                       meaning
=====  ======  ======  ==========================  ==========================================
0      x       m       +-bounds_m (then episode    north position
                       ends: ``out_of_range``)
1      y       m       +-bounds_m                  east position
2      z       m       <= 0 (ground at 0)          down position; -1.0 at the 1 m hover
3      vx      m/s     about +-12 (drag-limited)   north velocity
4      vy      m/s     about +-12                  east velocity
5      vz      m/s     -climb .. +descent limits   down velocity
6      roll    rad     +-tilt_max_rad              Euler roll
7      pitch   rad     +-tilt_max_rad              Euler pitch
8      yaw     rad     (-pi, pi]                   Euler yaw (heading), 0 = north
9      p       rad/s   +-att_rate_max_rad_s        body roll rate
10     q       rad/s   +-att_rate_max_rad_s        body pitch rate
11     r       rad/s   about +-yaw_rate_max_rad_s  body yaw rate
=====  ======  ======  ==========================  ==========================================

Action
------
One of

* an array-like of 3 floats ``(roll, pitch, yaw)`` [rad]: target angles; the altitude loop holds
  :attr:`Quadrotor.altitude_setpoint_m` (initially ``params.hold_altitude_m`` = 1 m);
* an array-like of 4 floats ``(roll, pitch, yaw, altitude_m)``: the 4th is a new altitude setpoint
  [m, up positive];
* a mapping with keys ``roll``, ``pitch``, ``yaw`` (missing keys keep the previous target) and at most
  one of ``altitude_m`` (altitude setpoint, m up) or ``thrust`` (normalised collective thrust 0..1,
  ``params.hover_thrust`` = 0.5 hovers; bypasses the altitude loop, as PX4's offboard attitude mode).

=============  =====  =====================  ===============================================
component      unit   limit                  note
=============  =====  =====================  ===============================================
roll, pitch    rad    tilt_max_rad = 0.35    clipped so that sqrt(roll^2 + pitch^2) <= tilt_max
yaw            rad    any (wrapped)          tracked at most at yaw_rate_max_rad_s
altitude_m     m      -1 .. 100              rate limited (below); < 0 presses onto the ground
thrust         1      0 .. 1                 0.5 = hover; thrust-to-weight ratio 1/hover = 2
=============  =====  =====================  ===============================================

Model (one :meth:`Quadrotor.step` = ``params.dt_s`` = 10 ms, ``params.substeps`` semi-implicit Euler
substeps)
-----------------------------------------------------------------------------------------------------
* Attitude: each Euler angle follows a second-order loop ``a'' = wn^2 (a_T - a) - 2 zeta wn a'`` with
  roll/pitch ``wn = 10 rad/s, zeta = 0.75`` (0-90 % rise time of a step 0.28 s, documented bound
  :data:`ATTITUDE_RISE_TIME_90_S` = 0.30 s; overshoot 2.6 %), Euler rates limited to
  ``att_rate_max_rad_s`` = 3.8 rad/s (PX4's 220 deg/s); yaw ``wn = 4 rad/s, zeta = 0.8``, rate limited
  to ``yaw_rate_max_rad_s`` = 2 rad/s.  On the ground roll and pitch are held level.
* Thrust: collective thrust ``T`` along body -z with a first-order motor lag ``motor_tau_s`` = 20 ms,
  ``0 <= T <= m g / hover_thrust``.
* Altitude loop (when no ``thrust`` is given): height error -> climb-rate set point (P, gain 2 1/s,
  limited to +2 / -1.5 m/s) -> vertical acceleration (PI, 6 1/s and 3 1/s^2) -> thrust
  ``T = m (g + a) / (cos roll cos pitch)`` (tilt compensated).  Holds 1 m within a few mm.
* Translation: ``m dv/dt = m g e_z + R(roll, pitch, yaw) (0, 0, -T) - m (c1 v + c2 |v| v)`` per axis,
  with linear (rotor) drag ``c1`` = 0.25 1/s horizontally and vertically, quadratic (air) drag
  ``c2`` = 0.08 1/m horizontally (0.5 rho Cd A / m, Cd 1, frontal area 0.53 x 0.1 m^2) and 0.2 1/m
  vertically; ``drag=False`` in the params removes both.  At constant altitude and no drag the
  horizontal acceleration is ``g tan(tilt)`` (e.g. 2.51 m/s^2 at 0.25 rad); with drag the speed at
  0.25 rad settles near 4.3 m/s.
* Ground at ``z = 0``: the vehicle rests there (velocity zeroed, level) while the thrust is below the
  weight; touching down faster than 1 m/s is reported in ``info["hard_landing"]``.
* Optional white acceleration disturbance (``disturbance_accel_std``) and initial-state noise, drawn from
  the plant's single ``numpy.random.Generator``; all default to zero (sensor noise is the sensor
  model's job, not the plant's).

Events (``info``)
-----------------
``collision`` (the body circle of radius ``body_radius_m`` = 0.265 m overlaps an obstacle cylinder of
infinite height), ``obstacle`` (its index or ``None``), ``out_of_range`` (|x| or |y| > ``bounds_m``),
``on_ground``, ``hard_landing``, ``altitude_m``, ``time_s``, ``thrust_n``.  ``terminated`` is
``collision or out_of_range``; ``truncated`` after ``max_episode_steps`` steps (if given).
The seed's reward (eq. 3.5, -2 on collision / out of range) is the learner's business: ``step``
returns reward 0.0.
"""

from __future__ import annotations

import ctypes
import math
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from mflc.errors import ConfigError

from . import native

__all__ = [
    "ATTITUDE_RISE_TIME_90_S",
    "OBS_NAMES",
    "Quadrotor",
    "QuadrotorParams",
    "wrap_pi",
]

#: Names of the observation components, in order.
OBS_NAMES = ("x", "y", "z", "vx", "vy", "vz", "roll", "pitch", "yaw", "p", "q", "r")

#: Documented bound on the 0-90 % rise time of a roll or pitch step with the default parameters [s].
ATTITUDE_RISE_TIME_90_S = 0.30


def wrap_pi(a: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    w = math.fmod(a + math.pi, 2.0 * math.pi)
    if w <= 0.0:
        w += 2.0 * math.pi
    return w - math.pi


@dataclass(frozen=True)
class QuadrotorParams:
    """Physical and inner-loop constants.  Units are in the names; defaults are Table 3.4 plus the
    documented choices of the module docstring."""

    mass_kg: float = 0.42  # Table 3.4
    length_m: float = 0.53  # Table 3.4
    width_m: float = 0.52  # Table 3.4
    height_m: float = 0.10  # Table 3.4
    gravity_m_s2: float = 9.80665
    dt_s: float = 0.01  # one step = one 100 Hz control tick
    substeps: int = 4
    # attitude loop (roll/pitch)
    att_natural_freq_rad_s: float = 10.0
    att_damping: float = 0.75
    att_rate_max_rad_s: float = 3.8
    tilt_max_rad: float = 0.35
    # yaw loop
    yaw_natural_freq_rad_s: float = 4.0
    yaw_damping: float = 0.8
    yaw_rate_max_rad_s: float = 2.0
    # thrust
    hover_thrust: float = 0.5  # normalised thrust that hovers; T_max = m g / hover_thrust
    motor_tau_s: float = 0.02
    # altitude loop
    hold_altitude_m: float = 1.0  # seed: z = 1 m
    alt_pos_gain_per_s: float = 2.0
    alt_vel_gain_per_s: float = 6.0
    alt_vel_int_gain_per_s2: float = 3.0
    climb_rate_max_m_s: float = 2.0
    descent_rate_max_m_s: float = 1.5
    # drag (per unit mass): linear [1/s] and quadratic [1/m], horizontal and vertical
    drag: bool = True
    drag_linear_xy_per_s: float = 0.25
    drag_linear_z_per_s: float = 0.25
    drag_quadratic_xy_per_m: float = 0.08
    drag_quadratic_z_per_m: float = 0.2
    # geometry for collisions: half the length (the body circle)
    body_radius_m: float = 0.265
    # randomness (all zero by default)
    disturbance_accel_std_m_s2: float = 0.0
    init_position_std_m: float = 0.0
    init_attitude_std_rad: float = 0.0
    hard_landing_speed_m_s: float = 1.0

    def validate(self) -> None:
        """Raise :class:`mflc.errors.ConfigError` on values that make no physical sense."""
        positive = (
            "mass_kg",
            "gravity_m_s2",
            "dt_s",
            "att_natural_freq_rad_s",
            "att_damping",
            "att_rate_max_rad_s",
            "tilt_max_rad",
            "yaw_natural_freq_rad_s",
            "yaw_damping",
            "yaw_rate_max_rad_s",
            "motor_tau_s",
            "climb_rate_max_m_s",
            "descent_rate_max_m_s",
        )
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise ConfigError(f"QuadrotorParams.{name} must be > 0, got {getattr(self, name)!r}")
        if not 0.0 < self.hover_thrust < 1.0:
            raise ConfigError(f"QuadrotorParams.hover_thrust must be in (0, 1), got {self.hover_thrust!r}")
        if not self.tilt_max_rad < 1.2:
            raise ConfigError("QuadrotorParams.tilt_max_rad must be < 1.2 rad")
        if int(self.substeps) < 1:
            raise ConfigError("QuadrotorParams.substeps must be >= 1")
        for name in (
            "drag_linear_xy_per_s",
            "drag_linear_z_per_s",
            "drag_quadratic_xy_per_m",
            "drag_quadratic_z_per_m",
            "body_radius_m",
            "disturbance_accel_std_m_s2",
            "init_position_std_m",
            "init_attitude_std_rad",
        ):
            if getattr(self, name) < 0.0:
                raise ConfigError(f"QuadrotorParams.{name} must be >= 0")

    @property
    def max_thrust_n(self) -> float:
        """Largest collective thrust [N] (thrust-to-weight ratio 1 / hover_thrust)."""
        return self.mass_kg * self.gravity_m_s2 / self.hover_thrust

    def with_(self, **changes: Any) -> "QuadrotorParams":
        """A copy with some fields changed (validated)."""
        p = replace(self, **changes)
        p.validate()
        return p


def _as_obstacles(obstacles: Any) -> np.ndarray:
    """(x, y[, radius]) rows -> float array (N, 3); default radius 0.5 m (1 m diameter, as the seed)."""
    rows = []
    for ob in obstacles or ():
        ob = [float(v) for v in ob]
        if len(ob) == 2:
            ob.append(0.5)
        if len(ob) != 3 or ob[2] <= 0.0:
            raise ConfigError(f"obstacle must be (x, y) or (x, y, radius > 0), got {ob!r}")
        rows.append(ob)
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3)


@dataclass
class _Targets:
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0
    thrust: float | None = None  # normalised; None = altitude loop


class Quadrotor:
    """The chapter 3.3 vehicle with attitude and altitude loops; Gymnasium-style API (see module doc).

    Parameters
    ----------
    params: physical constants (default :class:`QuadrotorParams`).
    seed: seed of the plant's single ``numpy.random.Generator``.
    obstacles: cylinders as ``(x, y)`` or ``(x, y, radius)`` [m, NED]; default none (experiments give them).
    bounds_m: half-width of the allowed square |x|, |y| <= bounds_m (seed: 10 m); ``math.inf`` disables.
    max_episode_steps: ``truncated`` becomes true after this many steps (seed: 30 s = 3000); None = never.
    """

    def __init__(
        self,
        params: QuadrotorParams | None = None,
        *,
        seed: int | None = None,
        obstacles: Sequence[Sequence[float]] = (),
        bounds_m: float = 10.0,
        max_episode_steps: int | None = None,
    ) -> None:
        self.params = params if params is not None else QuadrotorParams()
        self.params.validate()
        self.obstacles = _as_obstacles(obstacles)
        if not bounds_m > 0.0:
            raise ConfigError("bounds_m must be > 0")
        self.bounds_m = float(bounds_m)
        self.max_episode_steps = max_episode_steps
        self.np_random = np.random.default_rng(seed)
        # Spaces as plain arrays (no gymnasium dependency): action = (roll, pitch, yaw) [rad].
        tmax = self.params.tilt_max_rad
        self.action_low = np.array([-tmax, -tmax, -math.pi])
        self.action_high = np.array([tmax, tmax, math.pi])
        inf = math.inf
        b = self.bounds_m
        self.observation_low = np.array([-b, -b, -inf, -inf, -inf, -inf, -tmax, -tmax, -math.pi, -inf, -inf, -inf])
        self.observation_high = np.array([b, b, 0.0, inf, inf, inf, tmax, tmax, math.pi, inf, inf, inf])
        self._nq_key: QuadrotorParams | None = None  # what the compiled step's constants were built from
        self._nq = 0  # the address of its buffer (0: none)
        self._set_state_defaults()

    # ------------------------------------------------------------------ state
    def _set_state_defaults(self) -> None:
        self.x = self.y = self.z = 0.0  # NED position [m]
        self.vx = self.vy = self.vz = 0.0  # NED velocity [m/s]
        self.roll = self.pitch = self.yaw = 0.0  # Euler angles [rad]
        self.roll_rate = self.pitch_rate = self.yaw_rate = 0.0  # Euler angle rates [rad/s]
        self.thrust_n = 0.0  # collective thrust [N]
        self.altitude_setpoint_m = self.params.hold_altitude_m
        self.on_ground = False
        self.time_s = 0.0
        self.steps = 0
        self._alt_int = 0.0  # integral of the vertical-rate loop [m/s^2]
        self._targets = _Targets()
        self._hard_landing = False

    @property
    def altitude_m(self) -> float:
        """Height above the ground [m] (= -z)."""
        return -self.z

    @property
    def position(self) -> np.ndarray:
        """NED position [m]."""
        return np.array([self.x, self.y, self.z])

    @property
    def velocity(self) -> np.ndarray:
        """NED velocity [m/s]."""
        return np.array([self.vx, self.vy, self.vz])

    @property
    def attitude(self) -> np.ndarray:
        """(roll, pitch, yaw) [rad]."""
        return np.array([self.roll, self.pitch, self.yaw])

    @property
    def body_rates(self) -> np.ndarray:
        """(p, q, r) body angular rates [rad/s] from the Euler rates."""
        sr, cr = math.sin(self.roll), math.cos(self.roll)
        sp, cp = math.sin(self.pitch), math.cos(self.pitch)
        p = self.roll_rate - self.yaw_rate * sp
        q = self.pitch_rate * cr + self.yaw_rate * cp * sr
        r = -self.pitch_rate * sr + self.yaw_rate * cp * cr
        return np.array([p, q, r])

    @property
    def targets(self) -> tuple[float, float, float]:
        """Current (roll, pitch, yaw) targets after limiting [rad]."""
        return (self._targets.roll, self._targets.pitch, self._targets.yaw)

    def observation(self) -> np.ndarray:
        """The 12-vector of the module docstring."""
        return np.concatenate((self.position, self.velocity, self.attitude, self.body_rates))

    # ------------------------------------------------------------------ API
    def reset(
        self, seed: int | None = None, options: Mapping[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode.

        options: ``position`` (x, y) or (x, y, z) NED [m] (default (0, 0) at the hold altitude),
        ``altitude_m`` (start height and altitude set point, default ``params.hold_altitude_m``),
        ``yaw`` [rad], ``velocity`` (vx, vy[, vz]) [m/s], ``on_ground`` (start landed at z = 0, motors
        idle, altitude set point 0).
        """
        if seed is not None:
            self.np_random = np.random.default_rng(seed)
        opts = dict(options or {})
        unknown = set(opts) - {"position", "altitude_m", "yaw", "velocity", "on_ground"}
        if unknown:
            raise ConfigError(f"unknown reset options: {sorted(unknown)}")
        self._set_state_defaults()
        p = self.params
        on_ground = bool(opts.get("on_ground", False))
        alt = float(opts.get("altitude_m", 0.0 if on_ground else p.hold_altitude_m))
        pos = [float(v) for v in opts.get("position", (0.0, 0.0))]
        if len(pos) == 3:
            alt = -pos[2]
        elif len(pos) != 2:
            raise ConfigError("reset option 'position' must be (x, y) or (x, y, z)")
        if alt < 0.0:
            raise ConfigError("start altitude must be >= 0 (z <= 0)")
        self.x, self.y, self.z = pos[0], pos[1], -alt
        vel = [float(v) for v in opts.get("velocity", (0.0, 0.0, 0.0))]
        if len(vel) == 2:
            vel.append(0.0)
        self.vx, self.vy, self.vz = vel
        self.yaw = wrap_pi(float(opts.get("yaw", 0.0)))
        if p.init_position_std_m > 0.0:
            dx, dy = self.np_random.normal(0.0, p.init_position_std_m, 2)
            self.x += float(dx)
            self.y += float(dy)
        if p.init_attitude_std_rad > 0.0 and alt > 0.0:
            dr, dp = self.np_random.normal(0.0, p.init_attitude_std_rad, 2)
            self.roll, self.pitch = float(dr), float(dp)
        self._targets = _Targets(yaw=self.yaw)
        self.altitude_setpoint_m = alt
        self.on_ground = alt <= 0.0
        # start in equilibrium: hovering thrust in the air, idle on the ground
        c = math.cos(self.roll) * math.cos(self.pitch)
        self.thrust_n = 0.0 if self.on_ground else p.mass_kg * p.gravity_m_s2 / c
        return self.observation(), self._info(collision=False, obstacle=None, out_of_range=False)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Advance one tick (``params.dt_s``) with the given action (see module doc)."""
        self._apply_action(action)
        p = self.params
        tg = self._targets
        t_cmd = self._thrust_command()
        h = p.dt_s / p.substeps
        motor_alpha = 1.0 - math.exp(-h / p.motor_tau_s)
        wn, zeta = p.att_natural_freq_rad_s, p.att_damping
        wny, zy = p.yaw_natural_freq_rad_s, p.yaw_damping
        g, m = p.gravity_m_s2, p.mass_kg
        dist = (
            self.np_random.normal(0.0, p.disturbance_accel_std_m_s2, 3) if p.disturbance_accel_std_m_s2 > 0.0 else None
        )
        nq = self._nq if self._nq_key is p else self._native_q()
        if nq:  # the loop below in C (hil_sim/plants/native.c), the same bits
            buf = self._nqbuf
            # the attributes in native.QUAD_STATE's order, written out (a getattr loop costs a microsecond a step);
            # test_plants_native compares the trajectories of both loops, which a field out of order would change
            _QPACK_S(
                buf,
                0,
                self.roll,
                self.pitch,
                self.yaw,
                self.roll_rate,
                self.pitch_rate,
                self.yaw_rate,
                self.thrust_n,
                self.x,
                self.y,
                self.z,
                self.vx,
                self.vy,
                self.vz,
                1.0 if self.on_ground else 0.0,
                0.0,
            )
            if dist is None:
                _QPACK_IN(buf, _QIN_OFF, tg.roll, tg.pitch, tg.yaw, t_cmd, 0.0, 0.0, 0.0, 0.0)
            else:
                _QPACK_IN(buf, _QIN_OFF, tg.roll, tg.pitch, tg.yaw, t_cmd, *(float(d) for d in dist), 1.0)
            self._nqstep(nq, nq + _QK_OFF, nq + _QIN_OFF)
            (
                self.roll,
                self.pitch,
                self.yaw,
                self.roll_rate,
                self.pitch_rate,
                self.yaw_rate,
                self.thrust_n,
                self.x,
                self.y,
                self.z,
                self.vx,
                self.vy,
                self.vz,
                og,
                hl,
            ) = _QUNPACK_S(buf)
            self.on_ground, self._hard_landing = og != 0.0, hl != 0.0
            return self._step_end()
        self._hard_landing = False
        for _ in range(p.substeps):
            # attitude loops (semi-implicit Euler: rate first)
            if self.on_ground:
                self.roll = self.pitch = self.roll_rate = self.pitch_rate = 0.0
            else:
                acc = wn * wn * (tg.roll - self.roll) - 2.0 * zeta * wn * self.roll_rate
                self.roll_rate = _clip(self.roll_rate + acc * h, p.att_rate_max_rad_s)
                acc = wn * wn * (tg.pitch - self.pitch) - 2.0 * zeta * wn * self.pitch_rate
                self.pitch_rate = _clip(self.pitch_rate + acc * h, p.att_rate_max_rad_s)
                self.roll += self.roll_rate * h
                self.pitch += self.pitch_rate * h
            acc = wny * wny * wrap_pi(tg.yaw - self.yaw) - 2.0 * zy * wny * self.yaw_rate
            self.yaw_rate = _clip(self.yaw_rate + acc * h, p.yaw_rate_max_rad_s)
            self.yaw = wrap_pi(self.yaw + self.yaw_rate * h)
            # motors
            self.thrust_n += (t_cmd - self.thrust_n) * motor_alpha
            # translation
            sr, cr = math.sin(self.roll), math.cos(self.roll)
            sp, cp = math.sin(self.pitch), math.cos(self.pitch)
            sy, cy = math.sin(self.yaw), math.cos(self.yaw)
            f = self.thrust_n / m
            ax = -f * (cy * sp * cr + sy * sr)
            ay = -f * (sy * sp * cr - cy * sr)
            az = g - f * cp * cr
            if p.drag:
                ax -= (p.drag_linear_xy_per_s + p.drag_quadratic_xy_per_m * abs(self.vx)) * self.vx
                ay -= (p.drag_linear_xy_per_s + p.drag_quadratic_xy_per_m * abs(self.vy)) * self.vy
                az -= (p.drag_linear_z_per_s + p.drag_quadratic_z_per_m * abs(self.vz)) * self.vz
            if dist is not None and not self.on_ground:
                ax += float(dist[0])
                ay += float(dist[1])
                az += float(dist[2])
            if self.on_ground:
                if az < 0.0:  # net upward force: lift off
                    self.on_ground = False
                else:
                    continue
            self.vx += ax * h
            self.vy += ay * h
            self.vz += az * h
            self.x += self.vx * h
            self.y += self.vy * h
            self.z += self.vz * h
            if self.z >= 0.0:  # touch down
                if self.vz > p.hard_landing_speed_m_s:
                    self._hard_landing = True
                self.z = 0.0
                self.vx = self.vy = self.vz = 0.0
                self.on_ground = True
        return self._step_end()

    def _step_end(self) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.time_s += self.params.dt_s
        self.steps += 1
        collision, obstacle = self._collision()
        out = abs(self.x) > self.bounds_m or abs(self.y) > self.bounds_m
        terminated = collision or out
        truncated = self.max_episode_steps is not None and self.steps >= self.max_episode_steps
        return (
            self.observation(),
            0.0,
            bool(terminated),
            bool(truncated),
            self._info(collision=collision, obstacle=obstacle, out_of_range=out),
        )

    # ------------------------------------------------------------------ internals
    def _native_q(self) -> int:
        """The address of the compiled step's buffer (state, constants, inputs) for the current params, or 0
        where the compiled loops are not available (hil_sim.plants.native)."""
        p = self._nq_key = self.params
        lib = native.library()
        if lib is None:
            self._nq = 0
            return 0
        self._nqbuf = (ctypes.c_double * (len(native.QUAD_STATE) + len(native.QUAD_K) + len(native.QUAD_IN)))()
        h = p.dt_s / p.substeps
        k = dict(
            h=h,
            motor_alpha=1.0 - math.exp(-h / p.motor_tau_s),
            wn=p.att_natural_freq_rad_s,
            zeta=p.att_damping,
            wny=p.yaw_natural_freq_rad_s,
            zy=p.yaw_damping,
            g=p.gravity_m_s2,
            m=p.mass_kg,
            att_rate_max=p.att_rate_max_rad_s,
            yaw_rate_max=p.yaw_rate_max_rad_s,
            hard_landing_speed=p.hard_landing_speed_m_s,
            drag_lin_xy=p.drag_linear_xy_per_s,
            drag_quad_xy=p.drag_quadratic_xy_per_m,
            drag_lin_z=p.drag_linear_z_per_s,
            drag_quad_z=p.drag_quadratic_z_per_m,
            drag=1.0 if p.drag else 0.0,
            substeps=float(p.substeps),
        )
        struct.pack_into(f"{len(native.QUAD_K)}d", self._nqbuf, _QK_OFF, *(float(k[n]) for n in native.QUAD_K))
        self._nqstep = lib.mflc_quad_substeps
        self._nq = ctypes.addressof(self._nqbuf)
        return self._nq

    def _apply_action(self, action: Any) -> None:
        tg = self._targets
        if isinstance(action, Mapping):
            unknown = set(action) - {"roll", "pitch", "yaw", "thrust", "altitude_m"}
            if unknown:
                raise ConfigError(f"unknown action keys: {sorted(unknown)}")
            roll = float(action.get("roll", tg.roll))
            pitch = float(action.get("pitch", tg.pitch))
            yaw = float(action.get("yaw", tg.yaw))
            if "thrust" in action and "altitude_m" in action:
                raise ConfigError("give either 'thrust' or 'altitude_m', not both")
            if action.get("thrust") is not None:
                tg.thrust = min(max(float(action["thrust"]), 0.0), 1.0)
            else:
                if tg.thrust is not None:  # back to the altitude loop: start from the current state
                    self._alt_int = 0.0
                    self.altitude_setpoint_m = self.altitude_m
                tg.thrust = None
                if action.get("altitude_m") is not None:
                    self.altitude_setpoint_m = min(max(float(action["altitude_m"]), -1.0), 100.0)
        else:
            a = np.asarray(action, dtype=np.float64).ravel()
            if a.size not in (3, 4):
                raise ConfigError(f"action must have 3 or 4 components, got {a.size}")
            roll, pitch, yaw = float(a[0]), float(a[1]), float(a[2])
            if tg.thrust is not None:
                self._alt_int = 0.0
                self.altitude_setpoint_m = self.altitude_m
            tg.thrust = None
            if a.size == 4:
                self.altitude_setpoint_m = min(max(float(a[3]), -1.0), 100.0)
        if not all(math.isfinite(v) for v in (roll, pitch, yaw)):
            raise ConfigError("action angles must be finite")
        tilt = math.hypot(roll, pitch)
        tmax = self.params.tilt_max_rad
        if tilt > tmax:
            roll *= tmax / tilt
            pitch *= tmax / tilt
        tg.roll, tg.pitch, tg.yaw = roll, pitch, wrap_pi(yaw)

    def _thrust_command(self) -> float:
        p = self.params
        tmax = p.max_thrust_n
        if self._targets.thrust is not None:
            return self._targets.thrust * tmax
        h, hdot = self.altitude_m, -self.vz
        v_sp = min(
            max(p.alt_pos_gain_per_s * (self.altitude_setpoint_m - h), -p.descent_rate_max_m_s), p.climb_rate_max_m_s
        )
        e = v_sp - hdot
        if not (self.on_ground and e <= 0.0):
            self._alt_int = min(max(self._alt_int + p.alt_vel_int_gain_per_s2 * e * p.dt_s, -3.0), 3.0)
        else:
            self._alt_int = 0.0
        a_up = p.alt_vel_gain_per_s * e + self._alt_int
        c = max(math.cos(self.roll) * math.cos(self.pitch), 0.5)
        t = p.mass_kg * (p.gravity_m_s2 + a_up) / c
        return min(max(t, 0.0), tmax)

    def _collision(self) -> tuple[bool, int | None]:
        if self.obstacles.shape[0] == 0:
            return False, None
        d = np.hypot(self.obstacles[:, 0] - self.x, self.obstacles[:, 1] - self.y)
        hit = d < self.obstacles[:, 2] + self.params.body_radius_m
        if hit.any():
            return True, int(np.argmax(hit))
        return False, None

    def _info(self, *, collision: bool, obstacle: int | None, out_of_range: bool) -> dict[str, Any]:
        return {
            "collision": collision,
            "obstacle": obstacle,
            "out_of_range": out_of_range,
            "on_ground": self.on_ground,
            "hard_landing": self._hard_landing,
            "altitude_m": self.altitude_m,
            "time_s": self.time_s,
            "thrust_n": self.thrust_n,
        }


_QK_OFF = 8 * len(native.QUAD_STATE)  # byte offsets in the compiled step's buffer
_QIN_OFF = _QK_OFF + 8 * len(native.QUAD_K)
_QPACK_S = struct.Struct(f"{len(native.QUAD_STATE)}d").pack_into
_QUNPACK_S = struct.Struct(f"{len(native.QUAD_STATE)}d").unpack_from
_QPACK_IN = struct.Struct(f"{len(native.QUAD_IN)}d").pack_into


def _clip(v: float, lim: float) -> float:
    return lim if v > lim else (-lim if v < -lim else v)
