"""Cart-pendulum plant of seed chapter 2 (eq. 2.7-2.8, Table 2.3) with a DC-motor cart drive.

The pole is a rigid body hinged on the cart; the cart runs on a straight rail and is pushed by a
DC motor whose command voltage is the action. Both accelerations are solved simultaneously from
eq. 2.7 and 2.8 at every derivative evaluation (a 2x2 linear system), integrated with classic RK4
using ``substeps`` steps per control period (default 2, i.e. 5 ms), the voltage held constant over the period
(zero-order hold, as a 100 Hz firmware writes it).

Conventions: ``theta = 0`` is upright, ``theta = pi`` hanging; positive ``theta`` is the pole leaning
toward ``+x``; height is measured upward from the pivot.

Action space (one float):

| name | meaning | unit | limits |
|---|---|---|---|
| ``voltage`` | motor command voltage, held for one control period | V | clipped to ``+-voltage_limit_v`` |

Motor (cart drive) model, force on the cart::

    force_n = motor_force_per_volt * V - motor_backemf_n_per_mps * xdot

(armature inductance neglected: its time constant, ~1 ms, is well below the 10 ms control period). The rail's own
viscous friction is ``cart_friction_d`` (the seed's d of eq. 2.8) and acts on top of the back-EMF.

Observation space (``numpy.ndarray`` shape (4,), float64, true values; noise and latency are added
by :class:`hil_sim.sensors.SensorModel`):

| index | name | unit | range |
|---|---|---|---|
| 0 | cart position x | m | ``+-track_limit_m`` (episode terminates beyond) |
| 1 | cart velocity xdot | m/s | unbounded |
| 2 | pole angle theta, wrapped | rad | (-pi, pi] |
| 3 | pole angular velocity omega | rad/s | unbounded |

``step`` returns ``(obs, 0.0, terminated, truncated, info)``; the reward is always 0.0 because the
host computes rewards. ``terminated`` is True only when ``|x| > track_limit_m`` (the hard rail end,
``info["reason"] = "track"``); ``truncated`` is never set by the plant. ``info`` keys:

| key | meaning |
|---|---|
| ``time_s`` | simulated time after the step, s |
| ``voltage_v`` | the voltage actually applied (after saturation), V |
| ``saturated`` | True when the command was clipped |
| ``force_n`` | motor force at the end of the step, N |
| ``constraint`` | ``None``, ``"cart"`` or ``"tip"``: first soft constraint hit during the step (checked at every substep) |
| ``reason`` | ``None`` or ``"track"`` |
| ``tip`` | pole tip ``(x, height)``, m |

Parameter choices beyond Table 2.3 (frictions, motor constants, voltage limit) and the Table 3.1
calibration are explained in ``docs/ASSUMPTIONS.md`` (section "Cart-pendulum").
"""

from __future__ import annotations

import ctypes
import math
import struct
from dataclasses import dataclass, replace
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from . import native
from .constraints import Constraints, PlantConfigError, PlantStateError, TipBox, params_from_dict

__all__ = [
    "CartPendulumParams",
    "CartPendulum",
    "Constraints",
    "TipBox",
    "PlantConfigError",
    "PlantStateError",
    "wrap_angle",
    "hold_lean_angle",
    "LEAN_PD_KP_V_PER_RAD",
    "LEAN_PD_KD_V_S_PER_RAD",
    "TABLE_3_1",
]


_CONSTRAINT_NAMES: tuple[str | None, ...] = (None, "cart", "tip")  # mflc_cart_step's return codes
_PACK4 = struct.Struct("4d").pack_into
_UNPACK5 = struct.Struct("5d").unpack_from


def wrap_angle(theta_rad: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    w = math.pi - math.fmod(math.pi - theta_rad, 2.0 * math.pi)
    if w <= -math.pi:
        w += 2.0 * math.pi
    elif w > math.pi:
        w -= 2.0 * math.pi
    return w


@dataclass(frozen=True)
class CartPendulumParams:
    """Physical constants (Table 2.3 plus documented choices). Units are in the names."""

    cart_mass_kg: float = 3.117  # M, Table 2.3
    pole_length_m: float = 0.4  # l, Table 2.3
    pole_mass_kg: float = 0.08  # m, Table 2.3
    pole_inertia_kgm2: float = 0.0012  # I about the pole's centre of gravity, Table 2.3
    pivot_to_cog_m: float = 0.2  # L = l / 2
    gravity_mps2: float = 9.81  # g
    pole_friction_c: float = 2.5e-4  # c, N m s/rad, pivot viscous friction (ASSUMPTIONS.md)
    cart_friction_d: float = 2.0  # d, N s/m, rail viscous friction (ASSUMPTIONS.md)
    motor_force_per_volt: float = 8.0  # k_v, N/V (calibrated to Table 3.1)
    motor_backemf_n_per_mps: float = 11.2  # k_e, N s/m (calibrated to Table 3.1)
    voltage_limit_v: float = 24.0  # command saturation, V
    dt_s: float = 0.01  # control period, s
    substeps: int = 2  # RK4 steps per control period (5 ms; see ASSUMPTIONS.md)
    track_limit_m: float = 1.0  # hard rail end, |x| beyond it terminates the episode

    def __post_init__(self) -> None:
        if self.substeps < 1:
            raise PlantConfigError("substeps must be >= 1")
        if self.dt_s <= 0.0:
            raise PlantConfigError("dt_s must be > 0")
        if self.voltage_limit_v <= 0.0:
            raise PlantConfigError("voltage_limit_v must be > 0")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> CartPendulumParams:
        """From an experiment-file table with these field names; unknown keys raise PlantConfigError."""
        return params_from_dict(cls, d)

    @property
    def total_mass_kg(self) -> float:
        """M + m, kg."""
        return self.cart_mass_kg + self.pole_mass_kg

    @property
    def pole_pivot_inertia_kgm2(self) -> float:
        """I + m L^2, the pole's inertia about the pivot, kg m^2."""
        return self.pole_inertia_kgm2 + self.pole_mass_kg * self.pivot_to_cog_m**2

    @property
    def velocity_damping_n_per_mps(self) -> float:
        """Total velocity-proportional force on the cart under voltage drive, k_e + d, N s/m."""
        return self.motor_backemf_n_per_mps + self.cart_friction_d


class CartPendulum:
    """Cart-pendulum plant, Gymnasium-style (``reset`` / ``step``), deterministic.

    The plant itself has no randomness: ``seed`` only seeds ``np_random``, used when
    ``reset(options={"random_state_std": [...]})`` asks for a perturbed start. Sensor noise lives in
    :mod:`hil_sim.sensors`.
    """

    def __init__(
        self,
        params: CartPendulumParams | None = None,
        *,
        seed: int | None = None,
        constraints: Constraints | None = None,
    ) -> None:
        self.params = params if params is not None else CartPendulumParams()
        self.constraints: Constraints = constraints if constraints is not None else Constraints()
        self.np_random: np.random.Generator = np.random.default_rng(seed)
        self.state: np.ndarray = np.array([0.0, 0.0, math.pi, 0.0])
        self.time_s: float = 0.0
        self._voltage_v: float = 0.0
        self._nkey: tuple[Any, Any] = (None, None)  # what the compiled step's constants were built from
        self._nk = 0  # their address (0: none)

    @property
    def params(self) -> CartPendulumParams:
        """The plant constants (replace the whole dataclass to change them)."""
        return self._params

    @params.setter
    def params(self, value: CartPendulumParams) -> None:
        self._params = value
        mL = value.pole_mass_kg * value.pivot_to_cog_m
        # constants of the integrator's inner loop
        self._k: tuple[float, ...] = (
            value.total_mass_kg,
            value.pole_pivot_inertia_kgm2,
            mL,
            mL * value.gravity_mps2,
            value.motor_force_per_volt,
            value.velocity_damping_n_per_mps,
            value.pole_friction_c,
        )

    # ------------------------------------------------------------------ physics
    def accelerations(self, state: np.ndarray, force_n: float) -> tuple[float, float]:
        """(xddot m/s^2, thetaddot rad/s^2) from eq. 2.7-2.8 solved simultaneously.

        Eq. 2.8: (M+m) xdd + m L cos(th) thdd = u + m L w^2 sin(th) - d xd
        Eq. 2.7: m L cos(th) xdd + (I + m L^2) thdd = m L g sin(th) - c w
        """
        p = self.params
        _, xd, th, w = state
        mL = p.pole_mass_kg * p.pivot_to_cog_m
        s, c = math.sin(th), math.cos(th)
        a11 = p.total_mass_kg
        a12 = mL * c
        a22 = p.pole_pivot_inertia_kgm2
        r1 = force_n + mL * w * w * s - p.cart_friction_d * xd
        r2 = mL * p.gravity_mps2 * s - p.pole_friction_c * w
        det = a11 * a22 - a12 * a12  # = I(M+m) + m L^2 (M + m sin^2) > 0
        xdd = (a22 * r1 - a12 * r2) / det
        thdd = (a11 * r2 - a12 * r1) / det
        return xdd, thdd

    def _accel_voltage(self, xd: float, th: float, w: float, v: float) -> tuple[float, float]:
        """Accelerations for a held voltage (motor back-EMF included); floats only, for the integrator."""
        a11, a22, mL, mLg, kv, kd_tot, c = self._k
        sn, cs = math.sin(th), math.cos(th)
        a12 = mL * cs
        r1 = kv * v - kd_tot * xd + mL * w * w * sn
        r2 = mLg * sn - c * w
        det = a11 * a22 - a12 * a12
        return (a22 * r1 - a12 * r2) / det, (a11 * r2 - a12 * r1) / det

    def motor_force(self, voltage_v: float, xdot_mps: float) -> float:
        """Motor force on the cart, N, for a (saturated) voltage and cart velocity."""
        p = self.params
        return p.motor_force_per_volt * voltage_v - p.motor_backemf_n_per_mps * xdot_mps

    def derivatives_force(self, state: np.ndarray, force_n: float) -> np.ndarray:
        """Continuous dynamics ds/dt with a force input u [N] (eq. 2.7-2.8)."""
        xdd, thdd = self.accelerations(state, force_n)
        return np.array([state[1], xdd, state[3], thdd])

    def derivatives_voltage(self, state: np.ndarray, voltage_v: float) -> np.ndarray:
        """Continuous dynamics ds/dt with the motor voltage as input (back-EMF included)."""
        return self.derivatives_force(state, self.motor_force(voltage_v, float(state[1])))

    def linearised_matrices(self, *, eps: float = 1e-6, input: str = "force") -> tuple[np.ndarray, np.ndarray]:
        """Central-difference Jacobians (A, B) of the continuous dynamics at upright rest.

        State order [x, xdot, theta, omega]. ``input="force"`` (default): u = force on the cart, N,
        compare eq. 2.11. ``input="voltage"``: u = motor voltage, V (back-EMF then appears in A);
        use this one to design controllers for the firmware, which outputs volts.
        """
        f: Callable[[np.ndarray, float], np.ndarray]
        if input == "force":
            f = self.derivatives_force
        elif input == "voltage":
            f = self.derivatives_voltage
        else:
            raise PlantConfigError(f"input must be 'force' or 'voltage', got {input!r}")
        s0 = np.zeros(4)
        A = np.zeros((4, 4))
        for j in range(4):
            e = np.zeros(4)
            e[j] = eps
            A[:, j] = (f(s0 + e, 0.0) - f(s0 - e, 0.0)) / (2 * eps)
        B = ((f(s0, eps) - f(s0, -eps)) / (2 * eps)).reshape(4, 1)
        return A, B

    def energy(self) -> float:
        """Total mechanical energy, J: kinetic of cart and pole plus the pole's potential (zero at pivot height)."""
        p = self.params
        _, xd, th, w = self.state
        mL = p.pole_mass_kg * p.pivot_to_cog_m
        kinetic = 0.5 * p.total_mass_kg * xd * xd + mL * xd * w * math.cos(th) + 0.5 * p.pole_pivot_inertia_kgm2 * w * w
        potential = mL * p.gravity_mps2 * math.cos(th)
        return float(kinetic + potential)

    def tip_position(self) -> tuple[float, float]:
        """Pole tip (x, height) in metres; height upward from the pivot."""
        return self._tip_of(self.state)

    def _tip_of(self, state: np.ndarray) -> tuple[float, float]:
        lp = self.params.pole_length_m
        return float(state[0] + lp * math.sin(state[2])), float(lp * math.cos(state[2]))

    # ------------------------------------------------------------------ gym API
    def observation(self) -> np.ndarray:
        """True observation [x, xdot, theta wrapped to (-pi, pi], omega]."""
        x, xd, th, w = self.state
        return np.array([x, xd, wrap_angle(float(th)), w])

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start hanging at rest at x = 0 unless ``options["state"] = [x, xdot, theta, omega]``.

        ``options["random_state_std"] = [sx, sxd, sth, sw]`` adds seeded gaussian perturbations.
        """
        if seed is not None:
            self.np_random = np.random.default_rng(seed)
        opts = options or {}
        state = np.array(opts.get("state", [0.0, 0.0, math.pi, 0.0]), dtype=float)
        if state.shape != (4,):
            raise PlantConfigError("options['state'] must be [x, xdot, theta, omega]")
        if "random_state_std" in opts:
            state = state + self.np_random.normal(0.0, 1.0, 4) * np.asarray(opts["random_state_std"], dtype=float)
        self.state = state
        self.time_s = 0.0
        self._voltage_v = 0.0
        return self.observation(), {"time_s": 0.0, "tip": self.tip_position(), "constraint": self._constraint_now()}

    def _constraint_now(self) -> str | None:
        tx, th = self._tip_of(self.state)
        return self.constraints.check(float(self.state[0]), tx, th)

    def step(self, action: float) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply ``action`` volts (clipped) for one control period; RK4 substeps (Gymnasium API)."""
        v_cmd = (
            float(action) if isinstance(action, (int, float)) else float(np.asarray(action, dtype=float).reshape(-1)[0])
        )
        x, xd, th, w, constraint, terminated = self.step_fast(v_cmd)
        v = self._voltage_v
        info: dict[str, Any] = {
            "time_s": self.time_s,
            "voltage_v": v,
            "saturated": v != v_cmd,
            "force_n": self.motor_force(v, xd),
            "constraint": constraint,
            "reason": "track" if terminated else None,
            "tip": self._tip_of(self.state),
        }
        return np.array([x, xd, th, w]), 0.0, terminated, False, info

    def _native_k(self) -> int:
        """The address of the compiled step's constants for the current params and constraints (rebuilt when
        either is replaced), or 0 where the compiled loops are not available (hil_sim.plants.native)."""
        self._nkey = (self._params, self.constraints)
        lib = native.library()
        if lib is None:
            self._nk = 0
            return 0
        p, cons = self.params, self.constraints
        boxes = [v for b in cons.tip_boxes for v in (b.x_min_m, b.x_max_m, b.height_min_m, b.height_max_m)]
        self._nboxes = (ctypes.c_double * max(1, len(boxes)))(*boxes)
        lo, hi = cons.cart_interval_m if cons.cart_interval_m is not None else (0.0, 0.0)
        self._nbuf = (ctypes.c_double * 5)()  # (x, xd, th, w) in and out, then theta wrapped
        self._nkst = native.CartK(
            *self._k,
            p.dt_s / p.substeps,
            p.pole_length_m,
            lo,
            hi,
            p.substeps,
            cons.cart_interval_m is not None,
            len(cons.tip_boxes),
            0,
            ctypes.cast(self._nboxes, ctypes.POINTER(ctypes.c_double)),
            ctypes.cast(self._nbuf, ctypes.POINTER(ctypes.c_double)),
        )
        self._nstep = lib.mflc_cart_step
        self._nk = ctypes.addressof(self._nkst)
        return self._nk

    def step_fast(self, volts: float) -> tuple[float, float, float, float, str | None, bool]:
        """``step()`` without the arrays and the info dict, for lockstep loops that run it 10^5-10^6 times:
        ``(x, xdot, theta wrapped, omega, constraint or None, terminated)`` with the same physics, bit for bit."""
        p = self.params
        v_cmd = float(volts)
        if not math.isfinite(v_cmd):
            raise PlantConfigError(f"non-finite action {volts!r}")
        lim = p.voltage_limit_v
        v = lim if v_cmd > lim else -lim if v_cmd < -lim else v_cmd
        self._voltage_v = v
        st = self.state
        x, xd, th, w = float(st[0]), float(st[1]), float(st[2]), float(st[3])
        nk = self._nk if self._nkey[0] is self._params and self._nkey[1] is self.constraints else self._native_k()
        if nk:  # the loop below in C (hil_sim/plants/native.c), the same bits
            buf = self._nbuf
            _PACK4(buf, 0, x, xd, th, w)
            hit = self._nstep(nk, v)
            x, xd, th, w, thw = _UNPACK5(buf)
            self.state = np.array((x, xd, th, w))
            self.time_s += p.dt_s
            return x, xd, thw, w, _CONSTRAINT_NAMES[hit], abs(x) > p.track_limit_m
        h = p.dt_s / p.substeps
        hh, h6 = 0.5 * h, h / 6.0
        constraint: str | None = None
        cons = self.constraints
        interval = cons.cart_interval_m
        boxes = cons.tip_boxes
        has_constraints = interval is not None or bool(boxes)
        lp = p.pole_length_m
        a11, a22, mL, mLg, kv, kd_tot, c = self._k
        kvv = kv * v
        a1122 = a11 * a22
        sin, cos = math.sin, math.cos
        # classic RK4 on (x, xd, th, w), pure floats, 4 evaluations per substep; the acceleration of
        # _accel_voltage() is written out in each stage (the same arithmetic, without the call overhead)
        sn0, cs0 = sin(th), cos(th)
        for _ in range(p.substeps):
            a12 = mL * cs0
            sn = sn0
            r1 = kvv - kd_tot * xd + mL * w * w * sn
            r2 = mLg * sn - c * w
            det = a1122 - a12 * a12
            a1, b1 = (a22 * r1 - a12 * r2) / det, (a11 * r2 - a12 * r1) / det
            xd2, w2 = xd + hh * a1, w + hh * b1
            sn, cs = sin(th + hh * w), cos(th + hh * w)
            a12 = mL * cs
            r1 = kvv - kd_tot * xd2 + mL * w2 * w2 * sn
            r2 = mLg * sn - c * w2
            det = a1122 - a12 * a12
            a2, b2 = (a22 * r1 - a12 * r2) / det, (a11 * r2 - a12 * r1) / det
            xd3, w3 = xd + hh * a2, w + hh * b2
            sn, cs = sin(th + hh * w2), cos(th + hh * w2)
            a12 = mL * cs
            r1 = kvv - kd_tot * xd3 + mL * w3 * w3 * sn
            r2 = mLg * sn - c * w3
            det = a1122 - a12 * a12
            a3, b3 = (a22 * r1 - a12 * r2) / det, (a11 * r2 - a12 * r1) / det
            xd4, w4 = xd + h * a3, w + h * b3
            sn, cs = sin(th + h * w3), cos(th + h * w3)
            a12 = mL * cs
            r1 = kvv - kd_tot * xd4 + mL * w4 * w4 * sn
            r2 = mLg * sn - c * w4
            det = a1122 - a12 * a12
            a4, b4 = (a22 * r1 - a12 * r2) / det, (a11 * r2 - a12 * r1) / det
            x += h6 * (xd + 2.0 * xd2 + 2.0 * xd3 + xd4)
            th += h6 * (w + 2.0 * w2 + 2.0 * w3 + w4)
            xd += h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
            w += h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
            sn0, cs0 = sin(th), cos(th)
            if has_constraints and constraint is None:
                # Constraints.check() written out (the cart constraint wins when both are hit)
                if interval is not None and not (interval[0] < x < interval[1]):
                    constraint = "cart"
                else:
                    tx, ty = x + lp * sn0, lp * cs0
                    for b in boxes:
                        if b.x_min_m < tx < b.x_max_m and b.height_min_m < ty < b.height_max_m:
                            constraint = "tip"
                            break
        self.state = np.array([x, xd, th, w])
        self.time_s += p.dt_s
        return x, xd, wrap_angle(th), w, constraint, abs(x) > p.track_limit_m


# ---------------------------------------------------------------------- Table 3.1 calibration

#: Seed Table 3.1: theta_T [rad] -> (V_out 3 s [V], x 3 s [m], V_out 5 s [V], x 5 s [m]).
TABLE_3_1: dict[float, tuple[float, float, float, float]] = {
    0.02: (184.5, 0.80, 504.2, 2.28),
    0.05: (460.0, 2.00, 1259.8, 5.71),
    0.10: (919.6, 4.02, 2522.9, 11.45),
}

#: Lean-angle PD of seed fig. 3.7: V = Kp (theta - theta_T) + Kd omega, theta wrapped, volts.
LEAN_PD_KP_V_PER_RAD: float = 700.0
LEAN_PD_KD_V_S_PER_RAD: float = 14.0


def hold_lean_angle(
    plant: CartPendulum,
    theta_T: float,
    seconds: float,
    *,
    kp_v_per_rad: float = LEAN_PD_KP_V_PER_RAD,
    kd_v_s_per_rad: float = LEAN_PD_KD_V_S_PER_RAD,
) -> tuple[float, float]:
    """Hold the lean angle ``theta_T`` with the PD of fig. 3.7; return (V_out total [V], distance [m]).

    Resets ``plant`` to upright at rest at x = 0, runs ``round(seconds / dt)`` control periods with
    ``V = Kp (theta - theta_T) + Kd omega`` and sums ``|V|`` (applied, after saturation) over the
    samples, as Table 3.1's "total output" does. Distance is ``|x_end - x_start|``. The plant's
    ``track_limit_m`` must be large enough (use ``math.inf``); hitting it raises ``PlantStateError``.
    """
    obs, _ = plant.reset(options={"state": [0.0, 0.0, 0.0, 0.0]})
    n = int(round(seconds / plant.params.dt_s))
    v_out = 0.0
    for _ in range(n):
        v = kp_v_per_rad * (obs[2] - theta_T) + kd_v_s_per_rad * obs[3]
        obs, _, terminated, _, info = plant.step(v)
        v_out += abs(info["voltage_v"])
        if terminated:
            raise PlantStateError("track limit hit during hold_lean_angle; use track_limit_m=math.inf")
    return v_out, abs(float(obs[0]))


def with_params(params: CartPendulumParams, **changes: Any) -> CartPendulumParams:
    """Copy of ``params`` with fields changed (thin wrapper over ``dataclasses.replace``)."""
    return replace(params, **changes)
