"""Parity of the firmware's D1 control function with the float reference (host/mflc/learning/d1.py).

P8M8 (experiments/d1_subject2_p8m8.toml), continuous mode, greedy, no learning, on the real plant (hil_sim
CartPendulum with the experiment's overrides):

* the float reference: D1Runner.run_trial + initialise, exactly as run_experiment sequences them;
* the native firmware in lockstep: firmware_params(cfg), the knowledge quantised to Q3.12 (rules.quantise),
  the firmware sequencing the trials itself, the host only stepping the plant (heartbeat every 20 ticks).

Two knowledges: "constructed" (the file's initial knowledge: greedy pumps until the cart meets the P8M8
constraint, 3 trials ending "constraint") and "learned" (20 roulette trials of the float reference learning
from the constructed start, seeded: greedy then swings up in 4 renewals and holds, so the hold, the upright
transport, the release and the attenuating initialisation run; 3 trials ending "inverted").

Two couplings:

* shadow (exact logic parity): ONE plant driven by the firmware's commands; the reference runs on the very
  same observations (its plant is a proxy that steps the real plant with the firmware's command). Sections
  and decisions must be identical tick by tick, the commands within TOL_V.
* independent closed loops: two plants, one per controller. The swing-up is chaotic (spinning at up to
  30 rad/s in the constrained runs), so the 1e-4 V-level fixed-point differences, which flip a 0.01 V
  rounding of the command now and then, grow; over the first trial of each knowledge (from rest to its end)
  the sections and decisions must still be identical and the trajectories within TOL_X / TOL_THETA.

Both controllers see the plant through the same channel: observations at the HIL_CART resolution (x 1e-4 m,
xdot 1e-3 m/s, theta 1e-4 rad, omega 1e-3 rad/s) and commands at ACT_CART's 0.01 V.

Time: the reference measures time as a float sum of dt_s = 0.01, which is inexact, so a renewal due exactly
at min_interval_s / max_interval_s can fall one tick later there (e.g. 0.2 s after t = 0.3 is 0.19999...).
The firmware counts ticks. The reference is therefore run with time in ticks (dt_s = 1, every time of the
file divided by 0.01 s, the transport speed in m per tick) - the same reference code, exact arithmetic.

Ties: the reference runs on the dequantised table (rules.dequantise(rules.quantise(q))), i.e. on exactly the
values the firmware holds; both take the lowest index on a tie (rules.greedy, policy.c). Cluster boundaries: a value exactly half-way between two grid
points goes up in the firmware (exact integer arithmetic); the float reference's floor((v - lo)/step + 0.5)
may round it either way; the run below does not hit one (a mismatch would show as a differing state).

Checked: the same sequence of sections tick by tick, the same decisions (tick, state, action), the same trial
outcomes (reason, renewals, success, final x_T) as the terminal EXPERIENCE records report them.
"""

from __future__ import annotations

import dataclasses
import math
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from conftest import build_dir, need
from mflc.learning import d1, rules
from mflc.learning.d1_params import firmware_params
from mflc.learning.experiment import load_d1
from mflc.protocol import messages as M

EXP = Path(__file__).resolve().parents[2] / "experiments"
N_TRIALS = 3         # shadow coupling
LEARN_TRIALS = 20
HEARTBEAT_EVERY = 20
TOL_V = 0.01         # V, |V_ref - V_fw| per tick in the shadow coupling (ACT_CART carries 0.01 V)
TOL_X = 1e-2         # m, independent loops: max |x_ref - x_fw| over the compared ticks
TOL_THETA = 5e-2     # rad
REASONS = {"inverted": 1, "constraint": 2, "range": 3, "renewals": 4, "time": 5, "fell": 6}
SECTION = {"swing": 1, "inverted": 2, "init": 3}


def _q(v: float, scale: float) -> float:
    r = int(round(v * scale))
    return max(-32768, min(32767, r)) / scale


class LinkPlant:
    """The plant as seen through the HIL link: quantised observations, commands at 0.01 V."""

    def __init__(self, plant) -> None:
        self.p = plant

    @staticmethod
    def quantise(obs) -> np.ndarray:
        return np.array([_q(obs[0], 1e4), _q(obs[1], 1e3), _q(obs[2], 1e4), _q(obs[3], 1e3)])

    def reset(self, *, seed=None, options=None):
        obs, info = self.p.reset(seed=seed, options=options)
        return self.quantise(obs), info

    def step(self, volts: float):
        v = max(-32768, min(32767, int(round(volts * 100)))) / 100
        obs, r, term, trunc, info = self.p.step(v)
        return self.quantise(obs), r, term, trunc, info


def make_plant(cfg: d1.D1Config):
    from hil_sim.plants.cart_pendulum import CartPendulum, CartPendulumParams

    names = {f.name for f in dataclasses.fields(CartPendulumParams)}
    over = {k: v for k, v in cfg.plant_overrides.items() if k in names}
    return LinkPlant(CartPendulum(CartPendulumParams(**over | {"track_limit_m": math.inf})))


def in_ticks(cfg: d1.D1Config) -> d1.D1Config:
    """The same experiment with time measured in ticks (see the module docstring)."""
    dt = cfg.dt_s
    return dataclasses.replace(
        cfg, dt_s=1.0, renewal_min_interval_s=round(cfg.renewal_min_interval_s / dt),
        renewal_max_interval_s=round(cfg.renewal_max_interval_s / dt),
        episode_time_limit_s=round(cfg.episode_time_limit_s / dt), success_hold_s=round(cfg.success_hold_s / dt),
        init_time_limit_s=round(cfg.init_time_limit_s / dt), init_transport_speed_m_s=cfg.init_transport_speed_m_s * dt)


# ----------------------------------------------------------------------------------------------- reference


class Recorder:
    """What one controller did: per step the section, the command and the observation after it; decisions."""

    def __init__(self) -> None:
        self.sections: list[int] = []
        self.volts: list[float] = []
        self.obs: list[np.ndarray] = []
        self.decisions: list[tuple[int, int, int]] = []


def run_reference(cfg: d1.D1Config, q: np.ndarray, n_trials: int, plant) -> tuple[Recorder, list]:
    """The float reference (run_experiment's continuous loop, greedy, no updates) on `plant`."""
    tcfg = in_ticks(cfg)
    learner = d1.D1Learner(tcfg, q.copy(), np.random.default_rng(0))
    runner = d1.D1Runner(tcfg, plant, learner)
    rec = Recorder()
    phase = {"name": "swing"}
    select0 = learner.select

    def select(s, policy):
        a = select0(s, policy)
        rec.decisions.append((runner.steps, s, a))
        return a

    learner.select = select  # type: ignore[method-assign]
    step0 = runner._step

    def step(v):
        rec.volts.append(v)
        o = step0(v)
        rec.obs.append(np.array(o))
        return o

    runner._step = step  # type: ignore[method-assign]
    laws = {name: getattr(d1, name) for name in ("swing_pd", "stabiliser", "init_control")}

    def wrap(name):
        f = laws[name]

        def g(*a, **kw):
            if phase["name"] == "init":
                rec.sections.append(SECTION["init"])
            else:
                rec.sections.append(SECTION["swing"] if name == "swing_pd" else SECTION["inverted"])
            return f(*a, **kw)

        return g

    trials = []
    try:
        for name in laws:
            setattr(d1, name, wrap(name))
        runner.reset_plant()
        for _ in range(n_trials):
            phase["name"] = "swing"
            res = runner.run_trial(tcfg.eval_policy, False, tcfg.episode_time_limit_s, tcfg.downward_renewal_limit,
                                   tcfg.success_hold_s)
            phase["name"] = "init"
            done, _hits = runner.initialise(tcfg.initial_state[0])
            trials.append((res, done))
            if not done:
                break
    finally:
        for name, f in laws.items():
            setattr(d1, name, f)
    return rec, trials


# ----------------------------------------------------------------------------------------------- firmware


def disc_hash(cfg: d1.D1Config) -> int:
    raws = []
    for pre, ax in (("d1_x", cfg.x_axis), ("d1_w", cfg.omega_axis), ("d1_dx", cfg.dx_axis)):
        raws.append(tuple(M.PARAMS[f"{pre}_{k}"].to_raw(v) for k, v in zip(("min", "max", "step"), ax)))
    blob = bytes([1, 2, 1, 0]) + b"".join(struct.pack("<iii", *r) for r in raws)
    return zlib.crc32(blob) & 0xFFFFFFFF


class Firmware:
    """The native firmware configured for the experiment, in lockstep: one tick per observation."""

    def __init__(self, cfg: d1.D1Config, table: np.ndarray, first_obs) -> None:
        from mflc.link.client import open_firmware

        self.rec = Recorder()
        self.records: list[M.ExperienceMsg] = []
        self.tick = 0
        self.k = 0
        self.fw = open_firmware("native")
        fw = self.fw
        assert fw.info is not None and fw.info.design == "D1_SWINGUP"
        fw.set_params(firmware_params(cfg) | {"experience": 1, "failsafe_ticks": 200})
        st = fw.push_table(0, table, version=1, disc_hash=disc_hash(cfg))
        assert st.state == M.TableState.READY
        # a committed table becomes active at the next tick boundary: one IDLE tick swaps it in before the
        # first decision (the trainer does the same after a push)
        fw.heartbeat(0)
        fw.step_cart(0, *first_obs)
        assert fw.table_status(0).state == M.TableState.ACTIVE
        fw.set_mode(M.Mode.LOCKSTEP, M.Policy.GREEDY, seed=1)

    def act(self, o) -> float:
        """One tick on observation o; the command [V]."""
        if self.tick % HEARTBEAT_EVERY == 0:
            self.fw.heartbeat(self.tick)
        self.tick += 1
        act, exps = self.fw.step_cart(self.tick, *o)
        self.records += exps
        assert not act.flags & 1, "failsafe engaged"
        assert not act.flags & 16, "firmware waits for EPISODE start (init timeout)"
        self.rec.sections.append(act.section)
        if act.flags & 8:
            self.rec.decisions.append((self.k, -1, -1))
        self.k += 1
        v = act.volts / 100
        self.rec.volts.append(v)
        return v

    def close(self) -> None:
        self.fw.set_mode(M.Mode.IDLE)
        self.fw.close()

    def decisions(self) -> list[tuple[int, int, int]]:
        """(tick, state, action): every record's (state, action) is one decision, in order."""
        return [(d[0], int(r.state), int(r.action)) for d, r in zip(self.rec.decisions, self.records)]


class ShadowPlant:
    """The reference's plant in the shadow coupling: each step applies the FIRMWARE's command to the real plant
    (the firmware ticks on the same observation first) and returns the next observation to the reference."""

    def __init__(self, cfg: d1.D1Config, table: np.ndarray) -> None:
        self.plant = make_plant(cfg)
        self.cfg = cfg
        self.table = table
        self.fwc: Firmware | None = None
        self.o = None

    def reset(self, *, seed=None, options=None):
        self.o, info = self.plant.reset(options=options)
        if self.fwc is None:
            self.fwc = Firmware(self.cfg, self.table, self.o)
        return self.o, info

    def step(self, _v_ref: float):
        assert self.fwc is not None
        v = self.fwc.act(self.o)
        self.o, r, term, trunc, info = self.plant.step(v)
        self.fwc.rec.obs.append(self.o)
        return self.o, r, term, trunc, info


def run_firmware_alone(cfg: d1.D1Config, table: np.ndarray, n_steps: int) -> Firmware:
    plant = make_plant(cfg)
    o, _ = plant.reset(options={"state": list(cfg.initial_state)})
    f = Firmware(cfg, table, o)
    try:
        while f.k < n_steps:
            o = plant.step(f.act(o))[0]
            f.rec.obs.append(o)
    finally:
        f.close()
    return f


# ----------------------------------------------------------------------------------------------- the test

_TABLES: dict[str, np.ndarray] = {}


def knowledge(cfg: d1.D1Config, kind: str) -> np.ndarray:
    """int16 Q3.12 table: the constructed knowledge, or after LEARN_TRIALS roulette trials of the reference."""
    if kind not in _TABLES:
        if kind == "constructed":
            q = d1.constructed_knowledge(cfg)
        else:
            res = d1.run_experiment(cfg, make_plant(cfg).p, rng=np.random.default_rng(cfg.seed), max_trials=LEARN_TRIALS)
            q = res.q_final
        _TABLES[kind] = rules.quantise(q, 12).astype(np.int16)
    return _TABLES[kind]


def check_outcomes(trials, records) -> None:
    ends = [r for r in records if r.events & 0x20]
    assert len(ends) == len(trials)
    for (res, _), e in zip(trials, ends):
        assert e.raw[7] == REASONS[res.reason], (res.reason, e.raw[7])
        assert e.raw[6] == res.renewals
        assert bool(e.events & 1) == res.success
        assert abs(e.raw[8] / 1e4 - res.x_target_final) <= 1.5e-4
    for r, nxt in zip(records, records[1:]):
        if r.next_action != 0xFFFF:  # a renewal record chains to the next decision, taken on the next tick
            assert r.next_action == 0xFFFE and r.next_state == nxt.state


def first_mismatch(a: list, b: list) -> int | None:
    for i, (x, y) in enumerate(zip(a, b)):
        if x != y:
            return i
    return None if len(a) == len(b) else min(len(a), len(b))


def shadow_run(cfg: d1.D1Config, table: np.ndarray, n_trials: int) -> tuple[Recorder, list, Firmware]:
    """Reference and firmware in the shadow coupling for n_trials; asserts the exact logic parity (sections tick
    by tick, decisions, trial outcomes) and returns both recordings."""
    shadow = ShadowPlant(cfg, table)
    try:
        ref, trials = run_reference(cfg, rules.dequantise(table, 12), n_trials, shadow)
    finally:
        if shadow.fwc is not None:
            shadow.fwc.close()
    fwc = shadow.fwc
    assert fwc is not None and len(trials) == n_trials and all(done for _, done in trials)
    i = first_mismatch(ref.sections, fwc.rec.sections)
    assert i is None, f"section mismatch at tick {i}: reference {ref.sections[i:i + 3]}, firmware {fwc.rec.sections[i:i + 3]}"
    assert ref.decisions == fwc.decisions()
    check_outcomes(trials, fwc.records)
    return ref, trials, fwc


@pytest.fixture(scope="module")
def p8m8() -> d1.D1Config:
    need(build_dir("native") / "mflc_fw", "native firmware")
    pytest.importorskip("hil_sim.plants.cart_pendulum")
    return load_d1(EXP / "d1_subject2_p8m8.toml")


@pytest.mark.native
def test_d1_shadow_parity_tip_boxes_and_park():
    """Subject 3 case 3 (cart interval, the top-middle tip box, release/park at x = -0.25), constructed knowledge:
    the tip-box check and the parking initialisation, in the shadow coupling."""
    need(build_dir("native") / "mflc_fw", "native firmware")
    pytest.importorskip("hil_sim.plants.cart_pendulum")
    cfg = load_d1(EXP / "d1_subject3_case3.toml")
    table = rules.quantise(d1.constructed_knowledge(cfg), 12).astype(np.int16)
    ref, trials, fwc = shadow_run(cfg, table, 2)
    dv = float(np.max(np.abs(np.array(ref.volts) - np.array(fwc.rec.volts))))
    print(f"\nshadow case 3: {len(ref.sections)} ticks, {len(ref.decisions)} decisions, "
          f"trials {[t.reason for t, _ in trials]}: max |V_ref - V_fw| = {dv:.4f} V")
    assert dv <= TOL_V


@pytest.mark.native
def test_d1_shadow_parity_with_target_guard(p8m8):
    """P8M8 with a substitute-target guard [-0.5, 0.45] m (d1_target_range): the constructed knowledge pumps
    with dx = +-0.2 from wherever the cart is, so targets beyond the guard occur and are clipped, identically."""
    cfg = dataclasses.replace(p8m8, target_interval_m=(-0.5, 0.45))
    assert firmware_params(cfg)["d1_target_range"] != 0
    table = knowledge(cfg, "constructed")
    ref, trials, fwc = shadow_run(cfg, table, 2)
    targets = [r.raw[8] / 1e4 for r in fwc.records]
    assert all(-0.5 - 1e-4 <= t <= 0.45 + 1e-4 for t in targets), targets
    assert any(abs(t - 0.45) < 1e-4 or abs(t + 0.5) < 1e-4 for t in targets), targets  # some were clipped


@pytest.mark.native
@pytest.mark.parametrize("kind", ["constructed", "learned"])
def test_d1_shadow_parity(p8m8, kind):
    """Same observations: identical sections and decisions tick by tick, commands within TOL_V."""
    cfg = p8m8
    table = knowledge(cfg, kind)
    ref, trials, fwc = shadow_run(cfg, table, N_TRIALS)
    dv = float(np.max(np.abs(np.array(ref.volts) - np.array(fwc.rec.volts))))
    reasons = [t.reason for t, _ in trials]
    print(f"\nshadow {kind}: {len(ref.sections)} ticks, {len(ref.decisions)} decisions, trials {reasons}: "
          f"max |V_ref - V_fw| = {dv:.4f} V")
    assert dv <= TOL_V
    if kind == "learned":
        assert all(t.success for t, _ in trials)
        assert SECTION["inverted"] in ref.sections


@pytest.mark.native
@pytest.mark.parametrize("kind", ["constructed", "learned"])
def test_d1_closed_loop_parity(p8m8, kind):
    """Independent closed loops: same sections and decisions, trajectories within TOL_X / TOL_THETA.

    The first trial of each knowledge, from rest to its end (constructed: the constraint encounter after 8
    renewals of ever faster spinning; learned: the swing-up in 4 renewals and the 3 s hold). Beyond, two
    independent loops part: the constrained runs spin at up to 30 rad/s (chaotic), and an upright pendulum
    released by the initialisation falls from an unstable equilibrium at slightly different instants; the
    shadow coupling covers the logic of those parts exactly.
    """
    cfg = p8m8
    table = knowledge(cfg, kind)
    ref, trials = run_reference(cfg, rules.dequantise(table, 12), 1, make_plant(cfg))
    assert all(done for _, done in trials)
    n = ref.sections.index(SECTION["init"])  # the tick the first trial ended
    assert trials[0][0].success == (kind == "learned")
    f = run_firmware_alone(cfg, table, n + 1)
    i = first_mismatch(ref.sections[:n], f.rec.sections[:n])
    assert i is None, f"section mismatch at tick {i}: reference {ref.sections[i:i + 3]}, firmware {f.rec.sections[i:i + 3]}"
    r_dec = [d for d in ref.decisions if d[0] < n]
    assert r_dec == [d for d in f.decisions() if d[0] < n]
    first_end = next(j for j, r in enumerate(f.records) if r.events & 0x20)
    check_outcomes(trials, f.records[:first_end + 1])
    ro, fo = np.array(ref.obs[:n]), np.array(f.rec.obs[:n])
    dx = float(np.max(np.abs(ro[:, 0] - fo[:, 0])))
    dth = float(np.max(np.abs(np.angle(np.exp(1j * (ro[:, 2] - fo[:, 2]))))))
    print(f"\nclosed loop {kind}: {n} ticks, {len(r_dec)} decisions, trials {[t.reason for t, _ in trials]}: "
          f"max |dx| = {dx:.2e} m, max |dtheta| = {dth:.2e} rad")
    assert dx <= TOL_X and dth <= TOL_THETA


@pytest.mark.native
def test_track_guard_ends_the_running_trial_with_a_terminal_record(p8m8):
    """The firmware's constraint guard (track_max, a hard limit beyond the learning range) engaging in the middle
    of a trial ends that trial with a terminal record (out of range), so the learner sees it and the host does
    not run the trial again; a new EPISODE start with the rig back releases the guard and starts a new trial."""
    f = Firmware(p8m8, knowledge(p8m8, "constructed"), (0.0, 0.0, math.pi, 0.0))
    try:
        fw = f.fw
        fw.set_params({"track_max": 1.2, "track_min": -1.2})
        for _ in range(5):
            f.act((0.0, 0.0, math.pi, 0.0))
        assert f.rec.sections[-1] == SECTION["swing"] and not f.records
        f.tick += 1
        act, exps = fw.step_cart(f.tick, 1.25, 0.0, 0.3, 0.0)  # upright in the hold or swinging: beyond the limit
        assert act.flags & 2 and act.section == 5, act  # guard latched, failsafe output
        assert len(exps) == 1, exps
        e = exps[0]
        assert e.next_action == 0xFFFF and e.events & 0x20 and e.events & 0x08 and e.raw[7] == 3, e  # END, RANGE
        f.tick += 1
        act, exps = fw.step_cart(f.tick, 1.25, 0.0, 0.3, 0.0)
        assert act.flags & 2 and not exps  # no second record while the guard holds
        fw.episode(1, 1)
        f.tick += 1
        act, exps = fw.step_cart(f.tick, 0.0, 0.0, math.pi, 0.0)  # the rig put back: released, a new trial
        assert not act.flags & 2 and act.section == SECTION["swing"], act
    finally:
        f.close()
