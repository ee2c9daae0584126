"""Float reference of the D1 control function (seed chapter 2): substitute targets, rewards, sections, bookkeeping.

The firmware (fixed point) and the host trainer mirror the functions named in docs/D1_DESIGN.md, section
"Contract". Every number comes from an experiment file (experiments/d1_*.toml) through :class:`D1Config`.

Sections of the control function (seed 2.2.1):

* SWING: a PD drives the cart to the substitute target x_T = x_now + dx (eq. 2.1); dx is chosen from
  Q(s, dx) at each *knowledge renewal* (the pendulum passing through the hanging vertical, or a timeout).
* INVERTED: near upright, a PD on angle and position stabilises the pendulum about the last x_T.
* INIT: PD back to the initial position while attenuating the swing (subjects 2 and 3).

Plant interface: anything with ``reset(options={"state": [...]}) -> (obs, info)`` and
``step(volts) -> (obs, reward, terminated, truncated, info)``, obs = [x, xdot, theta (0 upright, wrapped),
omega]. Constraints are detected here from the observation and the experiment's geometry (the firmware's
constraint guard does the same), not from the plant.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from . import rules

SWING, INVERTED, INIT = 0, 1, 2
SECTION_NAMES = ("swing", "inverted", "init")


class Plant(Protocol):
    """Gymnasium-style plant (volts in)."""

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]: ...

    def step(self, action: float) -> tuple[Any, float, bool, bool, dict]: ...


# --------------------------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------------------------


@dataclass
class D1Config:
    """Every parameter of a D1 experiment (see experiments/d1_*.toml for meaning, units and seed reference)."""

    name: str
    subject: int
    seed: int
    # recognition, Table 2.4 (axes are (min, max, step), nearest-grid-point clusters)
    x_axis: tuple[float, float, float]
    omega_axis: tuple[float, float, float]
    dx_axis: tuple[float, float, float]
    # learning, eq. 2.2
    alpha: float
    gamma: float
    bootstrap_terminal: bool
    # rewards, Table 2.1
    reward_r: float
    reward_near_objective: float
    reward_over_speed: float
    reward_constraint: float
    reward_swing_scale: float
    reward_timeout: float
    swing_reference: str  #: "trial_max": increase over the best swing of the trial; "previous": over the last interval
    # thresholds
    capture_angle_rad: float
    capture_omega_rad_s: float
    over_speed_angle_rad: float
    fall_angle_rad: float
    # controllers (volts)
    dt_s: float
    v_limit_v: float
    swing_kp_v_per_m: float
    swing_kd_v_s_per_m: float
    stab_k_theta_v_per_rad: float
    stab_k_omega_v_s_per_rad: float
    stab_k_x_v_per_m: float
    stab_k_xdot_v_s_per_m: float
    init_kp_v_per_m: float
    init_kd_v_s_per_m: float
    init_attenuation_v_s_per_rad: float
    init_attenuation_v: float
    init_transport_speed_m_s: float
    init_release_x_m: float
    init_park_swing_rad: float  #: park at init_release_x_m while swing_amplitude() is above this
    pendulum_w0_rad_s: float  #: small-swing natural frequency of the hanging pendulum (for swing_amplitude)
    init_done_x_m: float
    init_done_xdot_m_s: float
    init_done_swing_rad: float
    init_done_omega_rad_s: float
    # decision (knowledge renewal)
    renewal: str
    renewal_max_interval_s: float
    renewal_min_interval_s: float
    learning_policy: str
    eval_policy: str
    eval_learning: bool  #: eq. 2.2 updates continue during the greedy (evaluation) phase
    roulette_floor: float
    roulette_power: int
    epsilon: float
    # initial knowledge
    initial_knowledge: str
    constructed_pump: float
    constructed_centre: float
    constructed_zero_omega_bias: float
    random_low: float
    random_high: float
    # constraints
    learning_range_m: tuple[float, float]
    cart_interval_m: tuple[float, float] | None
    tip_boxes: tuple[tuple[float, float, float, float], ...]
    target_guard_margin_m: float  #: 0 = off; else x_T is clipped inside the cart interval by this margin
    pole_length_m: float
    # schedule
    mode: str  # "episodes" (subject 1) or "continuous" (subjects 2, 3)
    episodes_learning: int
    episodes_eval: int
    episode_time_limit_s: float
    success_hold_s: float
    total_time_s: float
    learning_trials: int
    learning_time_s: float  #: continuous mode: the learning policy also ends after this much time (0 = no cap)
    downward_renewal_limit: int
    init_time_limit_s: float
    initial_state: tuple[float, float, float, float]
    plant_overrides: dict[str, Any] = field(default_factory=dict)
    #: x_T is clipped into this interval at every decision (overrides target_guard_margin_m); None = see target_interval()
    target_interval_m: tuple[float, float] | None = None
    #: the sensor model between the plant and the firmware (rig.sensors: noise_std, quant_step, latency_ticks);
    #: empty = the firmware sees the exact plant state (the seed's simulations)
    sensors: dict[str, Any] = field(default_factory=dict)
    #: greedy rehearsals in the learning phase (docs/D1_DESIGN.md 6c): from this fraction of the learning phase
    #: on, every ``greedy_rehearsal_every``-th trial runs the evaluation policy (and learns); 0 = never
    greedy_rehearsal_from: float = 1.0
    greedy_rehearsal_every: int = 0
    #: from this fraction of the learning phase on, every trial is a greedy rehearsal (1.0 = never): the learning
    #: phase ends in greedy operation, so consecutive greedy trials (each starting where a greedy one left the
    #: plant) are rehearsed too
    greedy_rehearsal_all_from: float = 1.0


# --------------------------------------------------------------------------------------------------------------
# Recognition (Table 2.4) and initial knowledge
# --------------------------------------------------------------------------------------------------------------


def axis_points(axis: tuple[float, float, float]) -> np.ndarray:
    """Grid points min, min+step, ..., max of an axis (min, max, step)."""
    lo, hi, step = axis
    n = int(round((hi - lo) / step)) + 1
    return lo + step * np.arange(n)


class Recognition:
    """State clusters of Table 2.4: nearest grid point on x and omega, clipped to the grid; index = ix * n_w + iw."""

    def __init__(self, cfg: D1Config) -> None:
        self.x_lo, _, self.x_step = cfg.x_axis
        self.w_lo, _, self.w_step = cfg.omega_axis
        self.n_x = len(axis_points(cfg.x_axis))
        self.n_w = len(axis_points(cfg.omega_axis))
        self.n_states = self.n_x * self.n_w
        self.dx = axis_points(cfg.dx_axis)
        self.n_actions = len(self.dx)

    def cluster(self, x: float, omega: float) -> int:
        """d1_state_index: nearest-grid-point cluster of (x, omega); halfway rounds up (floor(v + 0.5))."""
        ix = int(math.floor((x - self.x_lo) / self.x_step + 0.5))
        iw = int(math.floor((omega - self.w_lo) / self.w_step + 0.5))
        ix = 0 if ix < 0 else (self.n_x - 1 if ix >= self.n_x else ix)
        iw = 0 if iw < 0 else (self.n_w - 1 if iw >= self.n_w else iw)
        return ix * self.n_w + iw


def constructed_knowledge(cfg: D1Config) -> np.ndarray:
    """Initial knowledge "structured on the basics of swing intensification" (seed 2.3.1.3, fig. 2.17b).

    Q(x, w, dx) = pump * sign(w) * dx/dx_max - centre * x/x_max * dx/dx_max; for the w = 0 cluster a small
    bias toward dx > 0 (any kick starts the swing) replaces the pump term. Moving the cart with the sign of
    omega at the hanging vertical adds energy: dE/dt = -m L xddot cos(theta) omega, cos = -1 there.
    """
    rec = Recognition(cfg)
    xs = axis_points(cfg.x_axis)
    ws = axis_points(cfg.omega_axis)
    dxn = rec.dx / np.max(np.abs(rec.dx))
    xmax = max(abs(cfg.x_axis[0]), abs(cfg.x_axis[1]))
    q = np.zeros((rec.n_states, rec.n_actions))
    for ix, x in enumerate(xs):
        for iw, w in enumerate(ws):
            sgn = float(np.sign(w)) if abs(w) > 1e-9 else 0.0
            pump = cfg.constructed_pump * sgn * dxn if sgn != 0.0 else cfg.constructed_zero_omega_bias * dxn
            q[ix * rec.n_w + iw] = pump - cfg.constructed_centre * (x / xmax) * dxn
    return q


def random_knowledge(cfg: D1Config, rng: np.random.Generator) -> np.ndarray:
    """Random initial knowledge (fig. 2.13a): uniform in [random_low, random_high)."""
    rec = Recognition(cfg)
    return rng.uniform(cfg.random_low, cfg.random_high, size=(rec.n_states, rec.n_actions))


def initial_knowledge(cfg: D1Config, rng: np.random.Generator) -> np.ndarray:
    """The experiment's initial knowledge: "constructed" or "random"."""
    if cfg.initial_knowledge == "constructed":
        return constructed_knowledge(cfg)
    return random_knowledge(cfg, rng)


# --------------------------------------------------------------------------------------------------------------
# Geometry, constraints, rewards
# --------------------------------------------------------------------------------------------------------------


def swing_angle(theta: float) -> float:
    """Pendulum angular displacement from the hanging position, [0, pi] (theta wrapped, 0 upright)."""
    return math.pi - abs(theta)


def constraint_hit(cfg: D1Config, x: float, theta: float) -> str | None:
    """d1_constraint_check: "cart" (outside the open cart interval), "tip" (tip strictly inside a box) or None."""
    if cfg.cart_interval_m is not None:
        lo, hi = cfg.cart_interval_m
        if not lo < x < hi:
            return "cart"
    if cfg.tip_boxes:
        tx = x + cfg.pole_length_m * math.sin(theta)
        ty = cfg.pole_length_m * math.cos(theta)
        for x0, x1, y0, y1 in cfg.tip_boxes:
            if x0 < tx < x1 and y0 < ty < y1:
                return "tip"
    return None


def out_of_learning_range(cfg: D1Config, x: float) -> bool:
    """Cart outside the learning range (subject 1 failure, seed 2.3.1.3)."""
    lo, hi = cfg.learning_range_m
    return not lo <= x <= hi


def target_interval(cfg: D1Config) -> tuple[float, float] | None:
    """The interval the substitute target is clipped into (firmware parameter ``d1_target_range``):
    ``target_interval_m`` when the file gives one, else the cart interval shrunk by ``target_guard_margin_m``
    when that is > 0, else None (no clip: pure seed learning)."""
    if cfg.target_interval_m is not None:
        return cfg.target_interval_m
    m = cfg.target_guard_margin_m
    if m <= 0.0 or cfg.cart_interval_m is None:
        return None
    lo, hi = cfg.cart_interval_m
    return lo + m, hi - m


def guard_target(cfg: D1Config, x_target: float) -> float:
    """d1_target's guard: clip the substitute target into target_interval(cfg) (identity when there is none)."""
    iv = target_interval(cfg)
    if iv is None:
        return x_target
    lo, hi = iv
    return lo if x_target < lo else (hi if x_target > hi else x_target)


@dataclass
class Interval:
    """Raw quantities of one decision interval (renewal to renewal), as the firmware streams them."""

    swing_max_rad: float = 0.0  #: max swing_angle() during the interval
    over_speed: bool = False  #: passed |theta| < over_speed_angle with |omega| >= capture_omega
    captured: bool = False  #: entered the capture region (inverted section started)
    constraint: bool = False  #: constraint encounter or out of learning range
    timeout: bool = False  #: episode/trial ended without success (time or renewal limit)


def d1_reward(cfg: D1Config, iv: Interval, prev_swing_max_rad: float) -> float:
    """Table 2.1 reward of one interval from raw quantities (first matching row wins).

    constraint -> -r; over speed / exceeding the objective -> -r; near the objective (captured) -> +r;
    swing angle increased over the previous interval -> +scale * r * swing_max/pi; otherwise (decreased) 0;
    timeout -> reward_timeout (0 by default: the seed gives none).
    """
    r = cfg.reward_r
    if iv.constraint:
        return cfg.reward_constraint * r
    if iv.over_speed:
        return cfg.reward_over_speed * r
    if iv.captured:
        return cfg.reward_near_objective * r
    if iv.timeout:
        return cfg.reward_timeout * r
    if iv.swing_max_rad > prev_swing_max_rad:
        return cfg.reward_swing_scale * r * iv.swing_max_rad / math.pi
    return 0.0


# --------------------------------------------------------------------------------------------------------------
# Control laws (volts)
# --------------------------------------------------------------------------------------------------------------


def _sat(v: float, lim: float) -> float:
    return lim if v > lim else (-lim if v < -lim else v)


def swing_pd(cfg: D1Config, x_target: float, x: float, xdot: float) -> float:
    """d1_swing_pd: V = Kp (x_T - x) - Kd xdot, saturated (swing section, eq. 2.1 target)."""
    return _sat(cfg.swing_kp_v_per_m * (x_target - x) - cfg.swing_kd_v_s_per_m * xdot, cfg.v_limit_v)


def stabiliser(cfg: D1Config, x_ref: float, x: float, xdot: float, theta: float, omega: float) -> float:
    """d1_stabiliser: V = k_th theta + k_w omega + k_x (x - x_ref) + k_v xdot, saturated (inverted section)."""
    v = (
        cfg.stab_k_theta_v_per_rad * theta
        + cfg.stab_k_omega_v_s_per_rad * omega
        + cfg.stab_k_x_v_per_m * (x - x_ref)
        + cfg.stab_k_xdot_v_s_per_m * xdot
    )
    return _sat(v, cfg.v_limit_v)


def swing_amplitude(cfg: D1Config, theta: float, omega: float) -> float:
    """Swing amplitude [rad from hanging] the pendulum would reach with its energy: cos A = cos(phi) - omega^2/(2 w0^2).

    phi = swing_angle(theta); w0 = pendulum_w0_rad_s = sqrt(m g L / (I + m L^2)) (5.97 rad/s for Table 2.3).
    Returns pi when the energy is enough to go over the top.
    """
    c = math.cos(swing_angle(theta)) - omega * omega / (2.0 * cfg.pendulum_w0_rad_s**2)
    return math.pi if c <= -1.0 else math.acos(c)


def init_control(cfg: D1Config, x0: float, x: float, xdot: float, theta: float, omega: float) -> float:
    """d1_init_control: V = Kp_i (x_goal - x) - Kd_i xdot + k_att_w omega cos(theta) + k_att sin(theta), saturated.

    x_goal = init_release_x_m (the parking place) while the swing amplitude exceeds init_park_swing_rad, else x0.

    The last term commands a cart acceleration xddot ~ k_att omega cos(theta), so the pendulum loses energy at
    dE/dt = -m L xddot cos(theta) omega ~ -k omega^2 cos^2(theta) <= 0: the swing is attenuated while the PD
    brings the cart back to x0.
    """
    x_goal = x0 if swing_amplitude(cfg, theta, omega) <= cfg.init_park_swing_rad else cfg.init_release_x_m
    v = (
        cfg.init_kp_v_per_m * (x_goal - x)
        - cfg.init_kd_v_s_per_m * xdot
        + cfg.init_attenuation_v_s_per_rad * omega * math.cos(theta)
        + cfg.init_attenuation_v * math.sin(theta)
    )
    return _sat(v, cfg.v_limit_v)


def init_done(cfg: D1Config, x0: float, x: float, xdot: float, theta: float, omega: float) -> bool:
    """Initialisation complete: cart at x0 and at rest, pendulum hanging still (thresholds from the file)."""
    return (
        abs(x - x0) < cfg.init_done_x_m
        and abs(xdot) < cfg.init_done_xdot_m_s
        and swing_angle(theta) < cfg.init_done_swing_rad
        and abs(omega) < cfg.init_done_omega_rad_s
    )


def in_capture_region(cfg: D1Config, theta: float, omega: float) -> bool:
    """Near the control objective: |theta| < capture angle and |omega| < capture omega -> inverted section."""
    return abs(theta) < cfg.capture_angle_rad and abs(omega) < cfg.capture_omega_rad_s


def is_over_speed(cfg: D1Config, theta: float, omega: float) -> bool:
    """Over speed / exceeding the objective: near upright (|theta| < over-speed angle) but |omega| too high."""
    return abs(theta) < cfg.over_speed_angle_rad and abs(omega) >= cfg.capture_omega_rad_s


def bottom_crossing(theta_prev: float, theta: float) -> bool:
    """Pendulum passed the hanging vertical between two samples (theta wraps at +-pi there)."""
    return abs(theta_prev) > math.pi / 2 and abs(theta) > math.pi / 2 and (theta_prev > 0.0) != (theta > 0.0)


# --------------------------------------------------------------------------------------------------------------
# The learning agent: decisions and eq. 2.2 updates
# --------------------------------------------------------------------------------------------------------------


class D1Learner:
    """Knowledge Q(s, dx), policies and eq. 2.2 updates; what the host trainer does with streamed experience."""

    def __init__(self, cfg: D1Config, q: np.ndarray, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.rec = Recognition(cfg)
        self.q = q
        self.rng = rng
        self.updates = 0

    def select(self, s: int, policy: str) -> int:
        """d1_select: action index by "greedy" (ties lowest), "roulette" (floor) or "epsilon"."""
        row = self.q[s]
        if policy == "greedy":
            return rules.greedy(row)
        if policy == "roulette":
            return rules.roulette(row, self.rng, self.cfg.roulette_floor, self.cfg.roulette_power)
        return rules.epsilon_greedy(row, self.cfg.epsilon, self.rng)

    def update(self, s: int, a: int, reward: float, s_next: int | None) -> float:
        """Eq. 2.2 on (s, a); s_next None (terminal) bootstraps only when bootstrap_terminal is set."""
        self.updates += 1
        return rules.substitute_target_update(self.q, s, a, reward, s_next, self.cfg.alpha, self.cfg.gamma)


# --------------------------------------------------------------------------------------------------------------
# One trial of the swing section (shared by episodes and continuous runs)
# --------------------------------------------------------------------------------------------------------------


@dataclass
class TrialResult:
    """Outcome of one trial (one swing-up attempt)."""

    success: bool
    reason: str  #: "inverted", "constraint", "range", "renewals", "time", "fell"
    policy: str
    t_start_s: float
    duration_s: float
    renewals: int
    x_target_final: float
    violations: int  #: constraint encounters in the swing and inverted sections (the learned control)
    init_violations: int = 0  #: constraint encounters in the initialisation section after this trial
    rehearsal: bool = False  #: a greedy rehearsal of the learning phase (trial_policy), not an evaluation trial
    trace: list[tuple[float, float, float, float, float]] | None = None


class D1Runner:
    """Runs the control function on a plant: sections, renewals, rewards, eq. 2.2 updates and bookkeeping."""

    def __init__(self, cfg: D1Config, plant: Plant, learner: D1Learner, *, trace: bool = False) -> None:
        self.cfg = cfg
        self.plant = plant
        self.learner = learner
        self.trace = trace
        self.t = 0.0
        self.obs = (0.0, 0.0, math.pi, 0.0)
        self.steps = 0

    def _step(self, v: float) -> tuple[float, float, float, float]:
        obs, _, _, _, _ = self.plant.step(v)
        self.obs = (float(obs[0]), float(obs[1]), float(obs[2]), float(obs[3]))
        self.t += self.cfg.dt_s
        self.steps += 1
        return self.obs

    def reset_plant(self) -> None:
        obs, _ = self.plant.reset(options={"state": list(self.cfg.initial_state)})
        self.obs = (float(obs[0]), float(obs[1]), float(obs[2]), float(obs[3]))

    def run_trial(
        self, policy: str, learn: bool, time_limit_s: float, renewal_limit: int, hold_s: float
    ) -> TrialResult:
        """Swing section from the current state until capture+hold, constraint, range, renewal or time limit."""
        cfg = self.cfg
        lr = self.learner
        rec = lr.rec
        t0 = self.t
        x, xd, th, w = self.obs
        tr: list | None = [] if self.trace else None
        s = rec.cluster(x, w)
        a = lr.select(s, policy)
        x_t = guard_target(cfg, x + float(rec.dx[a]))
        renewals = 1
        last_renewal_t = self.t
        iv = Interval(swing_max_rad=swing_angle(th))
        prev_swing = iv.swing_max_rad
        th_prev = th
        reason = "time"
        success = False
        violations = 0
        pending = False  # a renewal's decision, taken on the next tick (firmware/core/control.h, SWING)
        x_dec = x
        while True:
            v = swing_pd(cfg, x_t, x, xd)
            x, xd, th, w = self._step(v)
            if pending:
                a = lr.select(s, policy)
                x_t = guard_target(cfg, x_dec + float(rec.dx[a]))
                pending = False
            if tr is not None:
                tr.append((self.t, x, th, x_t, v))
            sw = swing_angle(th)
            if sw > iv.swing_max_rad:
                iv.swing_max_rad = sw
            c = constraint_hit(cfg, x, th)
            if c is not None or out_of_learning_range(cfg, x):
                iv.constraint = True
                if c is not None:
                    violations += 1
                reason = "constraint" if c is not None else "range"
                if learn:
                    lr.update(s, a, d1_reward(cfg, iv, prev_swing), None)
                break
            if in_capture_region(cfg, th, w):
                reason, success = self._hold(x_t, hold_s, tr)
                iv.captured = success
                iv.constraint = not success and reason == "constraint"
                if reason == "constraint":
                    violations += 1
                if learn:
                    rew = (
                        d1_reward(cfg, iv, prev_swing)
                        if (success or iv.constraint)
                        else cfg.reward_over_speed * cfg.reward_r
                    )
                    lr.update(s, a, rew, None)
                break
            if is_over_speed(cfg, th, w):
                iv.over_speed = True
            since = self.t - last_renewal_t
            crossing = bottom_crossing(th_prev, th)
            th_prev = th
            if self.t - t0 >= time_limit_s:
                reason = "time"
                if learn and cfg.reward_timeout != 0.0:
                    iv.timeout = True
                    lr.update(s, a, d1_reward(cfg, iv, prev_swing), None)
                break
            if (crossing and since >= cfg.renewal_min_interval_s) or since >= cfg.renewal_max_interval_s:
                s_next = rec.cluster(x, w)
                if renewals >= renewal_limit:  # downward after the renewal limit: initialise (seed 2.3.1.4)
                    reason = "renewals"
                    if learn:
                        iv.timeout = True
                        lr.update(s, a, d1_reward(cfg, iv, prev_swing), s_next)
                    break
                if learn:
                    lr.update(s, a, d1_reward(cfg, iv, prev_swing), s_next)
                if cfg.swing_reference == "previous" or iv.swing_max_rad > prev_swing:
                    prev_swing = iv.swing_max_rad
                iv = Interval(swing_max_rad=swing_angle(th))
                s = s_next
                # the decision in s_next is taken on the next tick, after this update reached the firmware's
                # table (one-tick deferral); x_T is relative to the cart position at the renewal
                pending = True
                x_dec = x
                renewals += 1
                last_renewal_t = self.t
        return TrialResult(success, reason, policy, t0, self.t - t0, renewals, x_t, violations, trace=tr)

    def _hold(self, x_ref: float, hold_s: float, tr: list | None) -> tuple[str, bool]:
        """Inverted section for hold_s seconds about x_ref; success unless the pendulum falls or hits a constraint."""
        cfg = self.cfg
        n = int(round(hold_s / cfg.dt_s))
        x, xd, th, w = self.obs
        for _ in range(n):
            v = stabiliser(cfg, x_ref, x, xd, th, w)
            x, xd, th, w = self._step(v)
            if tr is not None:
                tr.append((self.t, x, th, x_ref, v))
            if constraint_hit(cfg, x, th) is not None:
                return "constraint", False
            if abs(th) > cfg.fall_angle_rad:
                return "fell", False
        return "inverted", True

    def initialise(self, x0: float) -> tuple[bool, int]:
        """Initialisation section; returns (completed within init_time_limit_s, new constraint encounters).

        If the pendulum is still upright (after a success) the stabiliser first carries it to init_release_x_m, its
        reference moving at init_transport_speed_m_s, so the release and the fall happen at a chosen place; then
        init_control() brings the cart to x0 while attenuating the swing.
        """
        cfg = self.cfg
        n = int(round(cfg.init_time_limit_s / cfg.dt_s))
        x, xd, th, w = self.obs
        hits = 0
        in_hit = constraint_hit(cfg, x, th) is not None  # an encounter already counted by the trial
        upright = abs(th) < cfg.fall_angle_rad
        x_ref = x
        x_rel = cfg.init_release_x_m
        step_ref = cfg.init_transport_speed_m_s * cfg.dt_s
        for _ in range(n):
            if upright:
                if abs(x_ref - x_rel) <= step_ref and abs(x - x_rel) < cfg.init_done_x_m:
                    upright = False
                x_ref += max(-step_ref, min(step_ref, x_rel - x_ref))
                v = stabiliser(cfg, x_ref, x, xd, th, w)
            else:
                if init_done(cfg, x0, x, xd, th, w):
                    return True, hits
                v = init_control(cfg, x0, x, xd, th, w)
            x, xd, th, w = self._step(v)
            if upright and abs(th) > cfg.fall_angle_rad:
                upright = False
            hit = constraint_hit(cfg, x, th) is not None
            if hit and not in_hit:
                hits += 1
            in_hit = hit
        return False, hits


# --------------------------------------------------------------------------------------------------------------
# Schedule
# --------------------------------------------------------------------------------------------------------------


def learning_progress(cfg: D1Config, k: int, t_s: float) -> float:
    """How far trial k, starting at simulated time t_s, is into the learning phase: 0 at the start, >= 1 once the
    phase is over (episodes: k / episodes_learning; continuous: whichever of k / learning_trials and
    t_s / learning_time_s is further, as the phase ends at the first of the two)."""
    if cfg.mode == "episodes":
        return k / cfg.episodes_learning if cfg.episodes_learning > 0 else 1.0
    p = k / cfg.learning_trials if cfg.learning_trials > 0 else 1.0
    if cfg.learning_time_s > 0:
        p = max(p, t_s / cfg.learning_time_s)
    return p


def trial_policy(cfg: D1Config, k: int, t_s: float) -> str:
    """The policy of trial k starting at t_s: the learning policy during the learning phase, except for greedy
    rehearsals (from ``greedy_rehearsal_from`` of the phase on, every ``greedy_rehearsal_every``-th trial runs the
    evaluation policy, so the learned greedy path is tried and corrected before the phase ends); the evaluation
    policy after it."""
    p = learning_progress(cfg, k, t_s)
    if p >= 1.0:
        return cfg.eval_policy
    if p >= cfg.greedy_rehearsal_all_from:
        return cfg.eval_policy
    n = cfg.greedy_rehearsal_every
    if n > 0 and p >= cfg.greedy_rehearsal_from and k % n == n - 1:
        return cfg.eval_policy
    return cfg.learning_policy


# --------------------------------------------------------------------------------------------------------------
# Experiment drivers
# --------------------------------------------------------------------------------------------------------------


@dataclass
class RunSummary:
    """Result of a whole experiment run."""

    name: str
    trials: list[TrialResult]
    q_initial: np.ndarray
    q_final: np.ndarray
    sim_time_s: float
    steps: int
    wall_s: float
    init_failures: int = 0
    init_violations: int = 0
    learning_policy: str = "roulette"  #: what a greedy rehearsal counts as (it belongs to the learning phase)

    def _of(self, policy: str | None) -> list[TrialResult]:
        """The trials of one phase, named by its policy (a rehearsal belongs to the learning phase), or all."""
        return [
            r for r in self.trials if policy is None or (self.learning_policy if r.rehearsal else r.policy) == policy
        ]

    def rate(self, policy: str | None = None, first: int | None = None, last: int | None = None) -> float:
        """Success rate over the trials of one policy (or all), optionally only the first/last N of them."""
        t = self._of(policy)
        if first is not None:
            t = t[:first]
        if last is not None:
            t = t[-last:]
        return float(np.mean([r.success for r in t])) if t else float("nan")

    def violations(self, policy: str | None = None) -> int:
        """Constraint encounters (cart or tip) in the swing/inverted sections of trials of one policy."""
        return sum(r.violations for r in self._of(policy))

    def init_violations_of(self, policy: str | None = None) -> int:
        """Constraint encounters in the initialisation sections that followed trials of one policy."""
        return sum(r.init_violations for r in self._of(policy))

    def count(self, policy: str | None = None) -> int:
        return len(self._of(policy))


def run_experiment(
    cfg: D1Config,
    plant: Plant,
    *,
    rng: np.random.Generator | None = None,
    q0: np.ndarray | None = None,
    max_trials: int | None = None,
    progress: Any = None,
) -> RunSummary:
    """Run a D1 experiment: "episodes" mode (subject 1) or "continuous" mode (subjects 2, 3)."""
    rng = rng if rng is not None else np.random.default_rng(cfg.seed)
    q = q0.copy() if q0 is not None else initial_knowledge(cfg, rng)
    learner = D1Learner(cfg, q.copy(), rng)
    runner = D1Runner(cfg, plant, learner)
    trials: list[TrialResult] = []
    wall0 = time.perf_counter()
    init_fail = init_viol = 0
    x0 = cfg.initial_state[0]
    if cfg.mode == "episodes":
        n_total = cfg.episodes_learning + cfg.episodes_eval
        if max_trials is not None:
            n_total = min(n_total, max_trials)
        for k in range(n_total):
            policy = trial_policy(cfg, k, runner.t)
            runner.reset_plant()  # seed 2.3.1.3: the simulation stops and restarts for each episode
            learn = cfg.eval_learning or k < cfg.episodes_learning
            res = runner.run_trial(policy, learn, cfg.episode_time_limit_s, 10**9, cfg.success_hold_s)
            res.rehearsal = k < cfg.episodes_learning and policy != cfg.learning_policy
            trials.append(res)
            if progress is not None:
                progress(k, res)
    else:
        runner.reset_plant()
        k = 0
        learning_done = False
        while runner.t < cfg.total_time_s and (max_trials is None or k < max_trials):
            if learning_progress(cfg, k, runner.t) >= 1.0:
                learning_done = True
            policy = cfg.eval_policy if learning_done else trial_policy(cfg, k, runner.t)
            remaining = cfg.total_time_s - runner.t
            learn = cfg.eval_learning or not learning_done
            res = runner.run_trial(
                policy, learn, min(cfg.episode_time_limit_s, remaining), cfg.downward_renewal_limit, cfg.success_hold_s
            )
            res.rehearsal = not learning_done and policy != cfg.learning_policy
            done, hits = runner.initialise(x0)
            res.init_violations = hits
            init_viol += hits
            if not done:
                init_fail += 1
                runner.reset_plant()  # operator reset (counted in init_failures)
            trials.append(res)
            if progress is not None:
                progress(k, res)
            k += 1
    return RunSummary(
        cfg.name,
        trials,
        q,
        learner.q,
        runner.t,
        runner.steps,
        time.perf_counter() - wall0,
        init_fail,
        init_viol,
        cfg.learning_policy,
    )
