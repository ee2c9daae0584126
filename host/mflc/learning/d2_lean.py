"""Float reference of D2 lean (seed 3.2): rapid position control of the cart-pendulum by the lean angle.

Two knowledges over Table 3.2's axes, both Q(theta_T, V_out): the acceleration knowledge (table 0) and the
deceleration knowledge (table 1). One operation (a trial of ``operation_time_s``) is one joint selection in
each: (theta_T1, V_out1) from table 0, (theta_T2, V_out2) from table 1, the policy applied to the whole
table taken as one row (firmware/app/README.md, "D2 lean"). The control function (fig. 3.7) then runs:

* ACCEL: the lean PD ``V = kp (theta - theta_T1) + kd omega`` until the sum of |V| over the samples reaches V_out1;
* DECEL: the same with theta_T2 until the sum since DECEL began reaches V_out2;
* HOLD: the vehicle goes back to hover: the inverted stabiliser ``V = k_th theta + k_w omega + k_x (x - x_hold)
  + k_v xdot``, first without its position term so that the cart brakes, then on the position x_hold where it
  has braked to |xdot| <= ``hold_v_latch_m_s`` (``hold = "stabilise"``, docs/ASSUMPTIONS.md); or the lean PD
  with theta_T = 0 (``hold = "lean"``, the cart then coasts on).

Learning, eq. 3.1-3.2, after the operation (3.2.3): success gives r = 1 to the acceleration selection and
r = 0.5 to the deceleration selection, failure 0 to both; the acceleration update bootstraps from
``max_V' Q_dec(theta_T2, V')`` (the continuing target angle), the deceleration update is terminal. A success
is an operation that *achieved* x_T: the cart stabilised at x_T (:func:`outcome`). ``time_weight`` w makes
"rapid" part of the reward: r = r_success (1 - w t_stab / T) (w = 0: the seed's binary reward).

:class:`LeanController` is the float twin of firmware/core/control_d2.c (d2_lean_*); with the firmware's
selection (:mod:`mflc.learning.policy`) it replays a run decision for decision.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mflc.learning.recognition import Axis
from mflc.learning.rules import target_angle_update

__all__ = [
    "ACCEL",
    "DECEL",
    "HOLD",
    "IDLE",
    "D2LeanConfig",
    "LeanController",
    "Outcome",
    "accel_update",
    "decel_update",
    "lean_update",
    "outcome",
    "rewards",
]

IDLE, ACCEL, DECEL, HOLD = 0, 1, 2, 3


@dataclass
class D2LeanConfig:
    """Every parameter of a D2 lean experiment (experiments/d2_lean_*.toml; units in the names)."""

    name: str
    seed: int
    theta_axis: tuple[float, float, float]  #: Table 3.2 "state": target angle theta_T, rad
    vout_axis: tuple[float, float, float]  #: Table 3.2 "action": total output V_out, V
    alpha: float
    gamma: float
    bootstrap: bool  #: eq. 3.2: the acceleration update bootstraps from the deceleration knowledge
    #: "explorer": when exactly one knowledge explored, only it is updated (its partner's greedy choice is not
    #: blamed for the experiment); "both": both always (docs/ASSUMPTIONS.md, D2 lean)
    credit: str
    reward_accel: float  #: 3.2.3: full reward to the acceleration selection on success
    reward_decel: float  #: 3.2.3: half reward to the deceleration selection on success
    reward_fail: float  #: 3.2.3: reward to both on failure
    time_weight: float  #: success: r = r_success (1 - w t_stab / operation_time_s) (1 - w_e |e| / tolerance) ...
    accuracy_weight: float  #: ... w_e; both 0 = the seed's binary reward
    proximity_weight: float  #: failure: r = r_failure + r_success w_p max(0, 1 - |x_end - x_T| / range); 0 = binary
    proximity_range_m: float
    position_tolerance_m: float  #: stabilised: |x - x_T| within this ...
    angle_tolerance_rad: float  #: ... and |theta| within this ...
    stable_hold_s: float  #: ... from then to the end of the operation, at least this long
    dt_s: float
    v_limit_v: float
    lean_kp_v_per_rad: float  #: the lean PD of fig. 3.7, V = kp (theta - theta_T) + kd omega
    lean_kd_v_s_per_rad: float
    hold: str  #: "stabilise" | "lean"
    hold_k_theta_v_per_rad: float
    hold_k_omega_v_s_per_rad: float
    hold_k_x_v_per_m: float
    hold_k_xdot_v_s_per_m: float
    hold_v_latch_m_s: float  #: the hold position is taken when |xdot| has braked to this
    policy: str  #: learning policy: "epsilon" | "roulette" | "greedy"
    epsilon: float
    eval_policy: str
    roulette_floor: float
    targets_m: tuple[float, ...]  #: x_T of each of the five simulations (fig. 3.10)
    trials_per_target: int  #: 550 (3.2.3)
    eval_trials: int  #: greedy trials after each target's learning (for figs. 3.12-3.13 and Table 3.3)
    operation_time_s: float  #: 10 s (3.2.3)
    initial_state: tuple[float, float, float, float]
    track_guard_m: tuple[float, float]  #: the firmware's constraint guard (track_min, track_max)
    plant_overrides: dict[str, Any] = field(default_factory=dict)
    sensors: dict[str, Any] = field(default_factory=dict)

    @property
    def theta(self) -> Axis:
        return Axis(*self.theta_axis)

    @property
    def vout(self) -> Axis:
        return Axis(*self.vout_axis)


class LeanController:
    """The float twin of d2_lean_* (control_d2.c): phases, budgets, the lean PD and the HOLD stabiliser."""

    def __init__(self, cfg: D2LeanConfig) -> None:
        self.cfg = cfg
        self.phase = IDLE
        self.theta_t = [0.0, 0.0]
        self.vout = [0.0, 0.0]
        self.v_sum = 0.0
        self.x_hold: float | None = None

    def start(self, theta_t1: float, vout1: float, theta_t2: float, vout2: float) -> None:
        self.theta_t = [theta_t1, theta_t2]
        self.vout = [vout1, vout2]
        self.v_sum = 0.0
        self.phase = ACCEL
        self.x_hold = None
        self._advance()

    def _advance(self) -> None:
        while self.phase in (ACCEL, DECEL) and self.v_sum >= self.vout[self.phase - ACCEL]:
            self.phase += 1
            self.v_sum = 0.0

    def _sat(self, v: float) -> float:
        lim = self.cfg.v_limit_v
        return lim if v > lim else -lim if v < -lim else v

    def step(self, x: float, xdot: float, theta: float, omega: float) -> tuple[float, int]:
        """(volts, the phase that ran) for one tick."""
        c = self.cfg
        ran = self.phase
        if ran == IDLE:
            return 0.0, ran
        if ran == HOLD and c.hold == "stabilise":
            if self.x_hold is None and abs(xdot) <= c.hold_v_latch_m_s:
                self.x_hold = x  # braked: hold the position from here
            u = c.hold_k_theta_v_per_rad * theta + c.hold_k_omega_v_s_per_rad * omega + c.hold_k_xdot_v_s_per_m * xdot
            if self.x_hold is not None:
                u += c.hold_k_x_v_per_m * (x - self.x_hold)
            return self._sat(u), ran
        ref = self.theta_t[ran - ACCEL] if ran in (ACCEL, DECEL) else 0.0
        v = self._sat(c.lean_kp_v_per_rad * (theta - ref) + c.lean_kd_v_s_per_rad * omega)
        if ran in (ACCEL, DECEL):
            self.v_sum += abs(v)
            self._advance()
        return v, ran


@dataclass(frozen=True)
class Outcome:
    """How an operation ended: the final error and when (if) it stabilised at x_T."""

    final_x_m: float
    final_error_m: float
    stabilise_s: float | None  #: first time from which the cart stayed stabilised at x_T to the end
    success: bool


def outcome(cfg: D2LeanConfig, x_target: float, trace: Sequence[tuple[float, float]]) -> Outcome:
    """Judges an operation from its trace of (x, theta) after each tick: stabilised from tick k when |x - x_T|
    <= position_tolerance_m and |theta| <= angle_tolerance_rad on every tick from k to the end, and that
    stretch lasts at least stable_hold_s; success = stabilised (so also within tolerance at the end)."""
    n = len(trace)
    if n == 0:
        return Outcome(math.nan, math.inf, None, False)
    tol_x, tol_th = cfg.position_tolerance_m, cfg.angle_tolerance_rad
    first = None
    for k in range(n - 1, -1, -1):
        x, th = trace[k]
        if abs(x - x_target) <= tol_x and abs(th) <= tol_th:
            first = k
        else:
            break
    x_end = trace[-1][0]
    stab = None
    if first is not None and (n - first) * cfg.dt_s >= cfg.stable_hold_s - 1e-9:
        stab = round((first + 1) * cfg.dt_s, 6)  # trace[k] is the state at t = (k + 1) dt
    return Outcome(x_end, abs(x_end - x_target), stab, stab is not None)


def rewards(cfg: D2LeanConfig, out: Outcome) -> tuple[float, float]:
    """(r_accel, r_decel) of an operation: 3.2.3's full (1) and half (0.5) reward on success, scaled by rapidity
    (1 - time_weight t_stab / T) and accuracy (1 - accuracy_weight |x_end - x_T| / tolerance); on failure the failure reward plus a share of them for ending near x_T
    (proximity_weight (1 - |x_end - x_T| / proximity_range_m), floored at 0). Both weights 0: the seed's binary
    rewards."""
    if not out.success or out.stabilise_s is None:
        err = out.final_error_m if math.isfinite(out.final_error_m) else math.inf
        near = cfg.proximity_weight * max(0.0, 1.0 - err / cfg.proximity_range_m) if cfg.proximity_range_m > 0 else 0.0
        return cfg.reward_fail + cfg.reward_accel * near, cfg.reward_fail + cfg.reward_decel * near
    rapid = 1.0 - cfg.time_weight * out.stabilise_s / cfg.operation_time_s
    exact = 1.0 - cfg.accuracy_weight * min(1.0, out.final_error_m / cfg.position_tolerance_m)
    return cfg.reward_accel * rapid * exact, cfg.reward_decel * rapid * exact


def accel_update(
    cfg: D2LeanConfig, q_acc: np.ndarray, q_dec: np.ndarray, sel_acc: tuple[int, int], theta2_index: int, r_acc: float
) -> float:
    """Eq. 3.1-3.2 on the acceleration knowledge: Q_acc(theta_T1, V_out1) <- (1 - alpha) Q_acc + alpha [r + gamma
    max_V' Q_dec(theta_T2, V')], theta_T2 the continuing target angle (no bootstrap when ``cfg.bootstrap`` is
    off). In place; returns the new entry."""
    q_max = float(np.max(q_dec[theta2_index])) if cfg.bootstrap else 0.0
    new = (1.0 - cfg.alpha) * float(q_acc[sel_acc]) + cfg.alpha * (r_acc + cfg.gamma * q_max)
    q_acc[sel_acc] = new
    return new


def decel_update(cfg: D2LeanConfig, q_dec: np.ndarray, sel_dec: tuple[int, int], r_dec: float) -> float:
    """Eq. 3.1 on the deceleration knowledge, terminal (nothing continues after the deceleration)."""
    return target_angle_update(q_dec, sel_dec[0], sel_dec[1], r_dec, None, cfg.alpha, cfg.gamma)


def greedy_index(q: np.ndarray) -> int:
    """The flat index the firmware's greedy selection takes on the quantised table (ties to the lowest)."""
    from mflc.learning.rules import quantise

    return int(np.argmax(quantise(q, 12).ravel()))


def credited(cfg: D2LeanConfig, explored: tuple[bool, bool]) -> tuple[bool, bool]:
    """Which knowledges an operation updates, (acceleration, deceleration), given which of them explored."""
    if cfg.credit == "explorer" and explored[0] != explored[1]:
        return explored
    return True, True


def lean_update(
    cfg: D2LeanConfig,
    q_acc: np.ndarray,
    q_dec: np.ndarray,
    sel_acc: tuple[int, int],
    sel_dec: tuple[int, int],
    out: Outcome,
) -> tuple[bool, bool]:
    """Both knowledges after an operation, in the order the firmware's records arrive (acceleration first,
    bootstrapping from the deceleration knowledge before its own update); ``sel_*`` are (i_theta, i_vout).
    A selection explored when it is not the greedy one of its (quantised) table. Returns what was updated."""
    nv = q_acc.shape[1]
    explored = (
        sel_acc[0] * nv + sel_acc[1] != greedy_index(q_acc),
        sel_dec[0] * nv + sel_dec[1] != greedy_index(q_dec),
    )
    upd = credited(cfg, explored)
    r_acc, r_dec = rewards(cfg, out)
    if upd[0]:
        accel_update(cfg, q_acc, q_dec, sel_acc, sel_dec[0], r_acc)
    if upd[1]:
        decel_update(cfg, q_dec, sel_dec, r_dec)
    return upd


# ---------------------------------------------------------------------------------------------------------------
# The whole schedule in float, drawing as the firmware draws
# ---------------------------------------------------------------------------------------------------------------


def _link(v: float, scale: float) -> float:
    """A value as it crosses the HIL link (HIL_CART / ACT_CART counts, saturated int16)."""
    r = round(v / scale)
    return max(-32768, min(32767, r)) * scale


def select(cfg: D2LeanConfig, q: np.ndarray, policy: str, rng: Any) -> int:
    """The firmware's joint selection over a whole table (flat index i_theta * n_vout + i_vout)."""
    from mflc.learning import policy as P
    from mflc.learning.rules import quantise

    row = [int(v) for v in quantise(q, 12).ravel()]
    if policy == "greedy":
        return P.greedy(row)
    if policy == "epsilon":
        return P.epsilon_greedy(rng, row, cfg.epsilon)[0]
    return P.roulette(rng, row, max(1, int(round(cfg.roulette_floor * 4096))))


def run_operation(
    cfg: D2LeanConfig,
    plant: Any,
    x_target: float,
    sel: tuple[int, int, int, int],
    sensors: Any = None,
    sensor_seed: Any = None,
) -> tuple[Outcome, list[tuple[float, float, float, float]]]:
    """One operation of ``operation_time_s`` on ``plant`` (reset to the initial state) with the selection
    (i_theta1, i_vout1, i_theta2, i_vout2); the controller sees the plant through ``sensors`` (a sensor model
    with ``reset(seed=)`` and ``apply(obs)``, reseeded with ``sensor_seed``; None: exact) and the link's
    resolution. Returns the outcome and the trace of (t, x, theta, volts)."""
    th, vo = cfg.theta, cfg.vout
    ctl = LeanController(cfg)
    ctl.start(th.value(sel[0]), vo.value(sel[1]), th.value(sel[2]), vo.value(sel[3]))
    obs, _ = plant.reset(options={"state": list(cfg.initial_state)})
    if sensors is not None:
        sensors.reset(seed=sensor_seed)
    x, xd, theta, w = (float(v) for v in obs)
    trace = []
    n = int(round(cfg.operation_time_s / cfg.dt_s))
    for k in range(n):
        mx, mxd, mth, mw = x, xd, theta, w
        if sensors is not None:
            m = sensors.apply((x, xd, theta, w))
            mx, mxd, mw = float(m[0]), float(m[1]), float(m[3])
            mth = math.remainder(float(m[2]), 2 * math.pi)  # wrapped as the bridge wraps it
        v, _ = ctl.step(_link(mx, 1e-4), _link(mxd, 1e-3), _link(mth, 1e-4), _link(mw, 1e-3))
        v = _link(v, 1e-2)
        x, xd, theta, w, _, term = plant.step_fast(v)
        trace.append(((k + 1) * cfg.dt_s, x, theta, v))
        if term:
            break
    out = outcome(cfg, x_target, [(p[1], p[2]) for p in trace])
    if len(trace) < n:  # the rail ended the operation
        out = Outcome(out.final_x_m, out.final_error_m, None, False)
    return out, trace


def run_reference(
    cfg: D2LeanConfig,
    plant: Any,
    *,
    seed: int | None = None,
    targets: Sequence[int] | None = None,
    trials_per_target: int | None = None,
    sensors: Any = None,
    sensor_seed: Any = None,
) -> list[dict[str, Any]]:
    """The schedule of an experiment in float on the host: per target fresh knowledge, ``trials_per_target``
    learning trials with the firmware's draws (PCG32 seeded with ``trial_seed(seed, k)``, table 0 drawn first),
    then one greedy trial. ``sensors``: the rig's sensor model (reseeded per trial with ``sensor_seed(reset
    seed)``, the rig's reset seed being ``seed + k``). Returns one record per target: the greedy selection, its
    outcome, the learning curve (final x per trial) and the tables."""
    from mflc.learning.policy import mode_rng, trial_seed

    seed = cfg.seed if seed is None else seed
    n_learn = cfg.trials_per_target if trials_per_target is None else trials_per_target
    per = n_learn + cfg.eval_trials
    nv = cfg.vout.n
    out = []
    for t in range(len(cfg.targets_m)) if targets is None else targets:
        x_t = cfg.targets_m[t]
        q_acc = np.zeros((cfg.theta.n, nv))
        q_dec = np.zeros((cfg.theta.n, nv))
        finals = []
        for j in range(n_learn):
            rng = mode_rng(trial_seed(seed, t * per + j))
            a = select(cfg, q_acc, cfg.policy, rng)
            d = select(cfg, q_dec, cfg.policy, rng)
            k = t * per + j
            res, _ = run_operation(
                cfg,
                plant,
                x_t,
                (a // nv, a % nv, d // nv, d % nv),
                sensors,
                None if sensor_seed is None else sensor_seed(seed + k),
            )
            lean_update(cfg, q_acc, q_dec, (a // nv, a % nv), (d // nv, d % nv), res)
            finals.append((res.final_x_m, res.success))
        a, d = select(cfg, q_acc, "greedy", None), select(cfg, q_dec, "greedy", None)
        k = t * per + n_learn
        res, trace = run_operation(
            cfg,
            plant,
            x_t,
            (a // nv, a % nv, d // nv, d % nv),
            sensors,
            None if sensor_seed is None else sensor_seed(seed + k),
        )
        out.append(
            {
                "x_T": x_t,
                "selection": (
                    cfg.theta.value(a // nv),
                    cfg.vout.value(a % nv),
                    cfg.theta.value(d // nv),
                    cfg.vout.value(d % nv),
                ),
                "outcome": res,
                "finals": finals,
                "trace": trace,
                "q_acc": q_acc,
                "q_dec": q_dec,
            }
        )
    return out
