"""The host trainer: chapter 2 (D1) learning through the firmware, in lockstep with the simulated cart-pendulum.

The firmware acts: it recognises the state, selects the substitute target from its int16 table with the
seeded policy, runs the PD loops and sequences the sections (firmware/app/design_d1.c). The host learns:
each EXPERIENCE record the firmware streams becomes a Table 2.1 reward (``d1_reward``) and an eq. 2.2 update
of the float knowledge, quantised to Q3.12 and sent back as a single-entry ``Q_UPDATE`` that the firmware
applies at its next tick boundary. Full verified table transfers happen at the start and after a resume.

Determinism: lockstep, the plant seeded, the firmware PRNG reseeded at every trial start with
``trial_seed(seed, k)``, so the same experiment and seed give the same learned table on the native process
and on the STM32F405 image in QEMU, and a resumed run (episode mode) equals an uninterrupted one.
"""

from __future__ import annotations

import json
import math
import os
import signal
import time
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from hil_sim.plants.cart_pendulum import CartPendulum, CartPendulumParams
from hil_sim.plants.constraints import Constraints, TipBox
from mflc.errors import LinkError, MflcError
from mflc.learning import d1 as ref
from mflc.learning.d1 import D1Config, Interval, Recognition, d1_reward, initial_knowledge
from mflc.learning.rules import quantise, substitute_target_update
from mflc.link.client import FirmwareClient, open_firmware
from mflc.protocol import messages as M

FRAC_BITS = 12
EV_SUCCESS, EV_CART, EV_TIP, EV_RANGE, EV_END, EV_RENEWALS, EV_OVERSPEED = 0x01, 0x02, 0x04, 0x08, 0x20, 0x40, 0x80
REASONS = {0: "renewal", 1: "inverted", 2: "constraint", 3: "range", 4: "renewals", 5: "time", 6: "fell"}
FLAG_OPERATOR_RESET = 0x10
FLAG_GUARD = 0x02


def trial_seed(seed: int, k: int) -> int:
    """Firmware PRNG seed of trial k (never 0: 0 means 'keep the current state' in MODE)."""
    return (zlib.crc32(f"{seed}:{k}".encode()) & 0xFFFFFFFF) or 1


def disc_hash_d1(cfg: D1Config) -> int:
    """The firmware's discretisation hash of the D1 axes (firmware/core/discretise.h contract)."""
    import struct

    def raw(v: float) -> int:
        return int(math.floor(abs(v) * 65536 + 0.5)) * (1 if v >= 0 else -1)

    body = b"".join(struct.pack("<iii", *(raw(v) for v in ax)) for ax in (cfg.x_axis, cfg.omega_axis, cfg.dx_axis))
    return zlib.crc32(bytes([1, 2, 1, 0]) + body) & 0xFFFFFFFF


@dataclass
class Trial:
    """One swing-up attempt as the firmware reported it."""

    k: int
    policy: str
    success: bool
    reason: str
    t_start_s: float
    duration_s: float
    renewals: int
    violations: int
    x_target_final: float
    #: constraint encounters in the initialisation section that followed this trial (the fixed init controller,
    #: not the learned control; d1.py TrialResult.init_violations)
    init_violations: int = 0


@dataclass
class Progress:
    """What a checkpoint holds besides the knowledge."""

    experiment: str
    seed: int
    trial: int = 0
    sim_time_s: float = 0.0
    ticks: int = 0
    updates: int = 0
    table_version: int = 1
    operator_resets: int = 0
    watchdog_ends: int = 0
    trials: list[dict[str, Any]] = field(default_factory=list)
    #: where the learned control met a constraint, [kind (0 cart, 1 tip), x, theta, trial] (fig. 2.23)
    constraint_points: list[list[float]] = field(default_factory=list)
    #: where the swing section handed over to the inverted section, [x, theta, trial] (fig. 2.23)
    capture_points: list[list[float]] = field(default_factory=list)


#: at most this many points of each kind are kept for the areas plot (a 5000 s run has a few hundred)
MAX_AREA_POINTS = 5000


class Stop(MflcError):
    """Raised inside the loop when Ctrl-C asked to stop (what was learned is kept)."""


class D1Trainer:
    """Runs a D1 experiment through a firmware (native process, QEMU image or a real board) in lockstep."""

    def __init__(self, cfg: D1Config, fw: FirmwareClient, *, seed: int | None = None,
                 checkpoint: Path | None = None, checkpoint_every: int = 100,
                 on_trial: Callable[[Trial, Progress], None] | None = None,
                 max_trials: int | None = None, heartbeat_every: int = 20) -> None:
        self.cfg = cfg
        self.fw = fw
        self.seed = cfg.seed if seed is None else seed
        self.rec = Recognition(cfg)
        self.checkpoint = checkpoint
        self.checkpoint_every = checkpoint_every
        self.on_trial = on_trial
        self.max_trials = max_trials
        self.heartbeat_every = heartbeat_every
        self.q = initial_knowledge(cfg, np.random.default_rng(self.seed))
        self.q0 = self.q.copy()
        self.prog = Progress(cfg.name, self.seed)
        self._stop = False
        overrides = {k: v for k, v in cfg.plant_overrides.items() if k in CartPendulumParams.__dataclass_fields__}
        # the rail ends beyond the learning range (as the float reference, which ends a trial at the range),
        # unless the experiment file says where they are
        overrides.setdefault("track_limit_m", max(abs(v) for v in cfg.learning_range_m) + 0.5)
        params = CartPendulumParams(**overrides)
        cons = Constraints(cart_interval_m=cfg.cart_interval_m,
                           tip_boxes=tuple(TipBox(*b) for b in cfg.tip_boxes)) if (cfg.cart_interval_m or cfg.tip_boxes) else None
        self.plant = CartPendulum(params, seed=self.seed, constraints=cons)
        self.tick = 0
        self.cart_trace: list[tuple[float, float, float]] = []  # (t, x, theta) of the last successful greedy trial

    # ------------------------------------------------------------------------------------------ setup

    def configure_firmware(self) -> None:
        """Parameters from the experiment, the knowledge as a verified table transfer."""
        from mflc.learning.d1_params import firmware_params

        self.fw.set_mode(M.Mode.IDLE)
        params = firmware_params(self.cfg)
        # the firmware's constraint guard (hard limits, safe mode) sits between the learning range and the rail
        rail = self.plant.params.track_limit_m
        edge = max(abs(v) for v in self.cfg.learning_range_m)
        params.setdefault("track_max", min(rail, edge + 0.8 * (rail - edge)) if math.isfinite(rail) else edge + 0.4)
        params.setdefault("track_min", -params["track_max"])
        self.fw.set_params(params)
        self.push_knowledge()

    def push_knowledge(self) -> None:
        st = self.fw.push_table(0, quantise(self.q, FRAC_BITS), version=self.prog.table_version,
                                disc_hash=disc_hash_d1(self.cfg), frac_bits=FRAC_BITS)
        if st.state != M.TableState.READY:
            raise MflcError(f"knowledge transfer not accepted: {st}")
        self.prog.table_version += 1

    # ------------------------------------------------------------------------------------------ checkpoints

    def save(self, path: Path | None = None) -> None:
        """Knowledge and progress, written atomically (temporary file, fsync, rename)."""
        path = path or self.checkpoint
        if path is None:
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        with open(tmp, "wb") as f:
            np.savez(f, q=self.q, q0=self.q0, progress=json.dumps(asdict(self.prog)))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)

    def load(self, path: Path) -> None:
        with np.load(path, allow_pickle=False) as z:
            self.q = z["q"].copy()
            self.q0 = z["q0"].copy()
            p = json.loads(str(z["progress"]))
        if p["experiment"] != self.cfg.name:
            raise MflcError(f"checkpoint {path} is of experiment {p['experiment']!r}, not {self.cfg.name!r}")
        self.prog = Progress(**p)

    # ------------------------------------------------------------------------------------------ the loop

    def _policy(self, k: int) -> str:
        cfg = self.cfg
        if cfg.mode == "episodes":
            return cfg.learning_policy if k < cfg.episodes_learning else cfg.eval_policy
        done = k >= cfg.learning_trials or (cfg.learning_time_s > 0 and self.prog.sim_time_s >= cfg.learning_time_s)
        return cfg.eval_policy if done else cfg.learning_policy

    def _learns(self, k: int) -> bool:
        cfg = self.cfg
        return cfg.eval_learning or self._policy(k) == cfg.learning_policy

    def _set_policy(self, policy: str, k: int) -> None:
        pol = {"greedy": M.Policy.GREEDY, "roulette": M.Policy.ROULETTE, "epsilon": M.Policy.EPSILON_GREEDY}[policy]
        self.fw.set_mode(M.Mode.LOCKSTEP, pol, epsilon=self.cfg.epsilon, seed=trial_seed(self.seed, k), wait=False)

    def _reset_plant(self) -> tuple[float, float, float, float]:
        o, _ = self.plant.reset(seed=self.seed + self.prog.trial, options={"state": list(self.cfg.initial_state)})
        return float(o[0]), float(o[1]), float(o[2]), float(o[3])

    def request_stop(self, *_: object) -> None:
        self._stop = True

    def _update(self, e: M.ExperienceMsg, prev_swing: float, learn: bool) -> float:
        """Reward of the interval the record closes and the eq. 2.2 update; returns the new swing reference."""
        cfg = self.cfg
        swing_max = e.raw[5] * 1e-4
        terminal = e.next_action == 0xFFFF
        reason = REASONS.get(e.raw[7], "?") if len(e.raw) > 7 else "?"
        iv = Interval(swing_max_rad=swing_max, over_speed=bool(e.events & EV_OVERSPEED),
                      captured=bool(e.events & EV_SUCCESS),
                      constraint=bool(e.events & (EV_CART | EV_TIP | EV_RANGE)),
                      timeout=terminal and reason in ("renewals", "time"))
        if terminal and reason == "fell":
            reward = cfg.reward_over_speed * cfg.reward_r
        else:
            reward = d1_reward(cfg, iv, prev_swing)
        if e.action >= self.rec.n_actions:
            pass  # a trial ended from outside between a renewal and its decision: no decision to update
        elif learn and not (terminal and reason == "time" and cfg.reward_timeout == 0.0):
            s_next = e.next_state if (not terminal or reason == "renewals" or cfg.bootstrap_terminal) else None
            substitute_target_update(self.q, e.state, e.action, reward, s_next, cfg.alpha, cfg.gamma)
            self.fw.q_update(0, e.state, e.action, int(quantise(self.q[e.state, e.action], FRAC_BITS)))
            self.prog.updates += 1
        if cfg.swing_reference == "previous" or swing_max > prev_swing:
            return swing_max
        return prev_swing

    def run(self) -> Progress:
        """Runs (or resumes) the experiment's schedule; returns the progress with every trial."""
        old = signal.signal(signal.SIGINT, self.request_stop) if _main_thread() else None
        try:
            self._run()
        except Stop:
            pass
        finally:
            if old is not None:
                signal.signal(signal.SIGINT, old)
            self.save()
        self.finalise()
        return self.prog

    def finalise(self) -> None:
        """Ends the run with a verified full transfer of the learned table, swapped in by one idle tick, so the
        firmware keeps exactly the host's knowledge (quantised) whatever single-entry updates were in flight."""
        self.fw.flush()
        self.fw.set_mode(M.Mode.IDLE)
        self.push_knowledge()
        self.fw.step_cart(self.tick, 0.0, 0.0, math.pi, 0.0)
        self.tick += 1

    def _n_trials_total(self) -> int | None:
        cfg = self.cfg
        n = cfg.episodes_learning + cfg.episodes_eval if cfg.mode == "episodes" else None
        if self.max_trials is not None:
            n = self.max_trials if n is None else min(n, self.max_trials)
        return n

    def _run(self) -> None:
        cfg = self.cfg
        dt = cfg.dt_s
        episodes = cfg.mode == "episodes"
        n_total = self._n_trials_total()
        x, xd, th, w = self._reset_plant()
        k = self.prog.trial
        policy = self._policy(k)
        self._set_policy(policy, k)
        self.fw.episode(1, k)
        prev_swing = 0.0
        t_start = self.prog.sim_time_s
        violations = 0
        in_violation = False
        prev_section = -1
        in_trial = False
        trial_no = -1
        trace: list[tuple[float, float, float]] = []
        # host-side watchdog: a trial that reports no end within its limits plus margin is ended by EPISODE end
        watchdog = int((cfg.episode_time_limit_s + cfg.success_hold_s + cfg.init_time_limit_s + 5.0) / dt)
        since_end = 0
        while True:
            if self._stop:
                raise Stop()
            if cfg.mode != "episodes" and self.prog.sim_time_s >= cfg.total_time_s:
                return
            if self.tick % self.heartbeat_every == 0:
                self.fw.send(M.HeartbeatMsg(tick=self.tick & 0xFFFFFFFF, mode=1, flags=0), flush=False)
            act, exps = self.fw.step_cart(self.tick, x, xd, th, w)
            self.tick += 1
            volts = act.volts * 0.01
            x, xd, th, w, hit, term = self.plant.step_fast(volts)
            self.prog.sim_time_s += dt
            self.prog.ticks += 1
            if policy == cfg.eval_policy:
                trace.append((self.prog.sim_time_s - t_start, x, th))
            # constraint encounters of the learned control: swing (1) and inverted (2) sections
            if hit and act.section in (1, 2) and not in_violation:
                violations += 1
                if len(self.prog.constraint_points) < MAX_AREA_POINTS:
                    self.prog.constraint_points.append([0 if hit == "cart" else 1, round(x, 4), round(th, 4), k])
            if hit and act.section == 3 and not in_violation and self.prog.trials:
                self.prog.trials[-1]["init_violations"] = self.prog.trials[-1].get("init_violations", 0) + 1
            in_violation = hit is not None
            if act.section == 2 and prev_section == 1 and len(self.prog.capture_points) < MAX_AREA_POINTS:
                self.prog.capture_points.append([round(x, 4), round(th, 4), k])
            if act.section == 1 and prev_section != 1:
                t_start = self.prog.sim_time_s - dt  # the swing starts (after waiting / initialisation)
                trace = []
            prev_section = act.section
            if act.section != 5:  # 5: failsafe output, the control function's section is not shown
                in_trial = act.section in (1, 2)
            learn = self._learns(k)
            ended: M.ExperienceMsg | None = None
            for e in exps:
                if len(e.raw) > 10 and e.raw[9] != trial_no:
                    trial_no = e.raw[9]
                    prev_swing = e.raw[10] * 1e-4  # the trial's initial "previous swing" (design_d1.c)
                prev_swing = self._update(e, prev_swing, learn)
                if e.next_action == 0xFFFF:
                    ended = e
            if term and ended is None:
                # the plant hit its rail: show the firmware that observation (it ends the trial, out of range) ...
                act2, exps2 = self.fw.step_cart(self.tick, x, xd, th, w)
                self.tick += 1
                for e in exps2:
                    prev_swing = self._update(e, prev_swing, learn)
                    if e.next_action == 0xFFFF:
                        ended = e
                if ended is None:  # ... or, if it did not, end the trial from the host (reason: time)
                    self.fw.episode(2, k, wait=False)
                    act2, exps2 = self.fw.step_cart(self.tick, x, xd, th, w)
                    self.tick += 1
                    for e in exps2:
                        prev_swing = self._update(e, prev_swing, learn)
                        if e.next_action == 0xFFFF:
                            ended = e
            # operator reset: the firmware waits for one (init timeout, episode over) or its constraint guard
            # engaged (hard limit: safe mode until the rig is put back and a new episode starts)
            reset_needed = bool(act.flags & (FLAG_OPERATOR_RESET | FLAG_GUARD)) or term
            since_end += 1
            if ended is None and not reset_needed:
                if since_end > watchdog:
                    self.prog.watchdog_ends += 1
                    self.fw.episode(2, k, wait=False)  # answered by the trial's terminal record (reason time)
                    since_end = 0
                continue
            since_end = 0
            tr: Trial | None = None
            if ended is not None:
                tr = Trial(k, policy, bool(ended.events & EV_SUCCESS), REASONS.get(ended.raw[7], "?"), t_start,
                           self.prog.sim_time_s - t_start, int(ended.raw[6]),
                           max(violations, 1 if ended.events & (EV_CART | EV_TIP) else 0),
                           ended.raw[8] * 1e-4)
            elif in_trial:
                # the rig needs a reset in the middle of a trial and the firmware sent no terminal record (older
                # firmware): the trial ends here, unrewarded, so that it is not run again from the same seed
                tr = Trial(k, policy, False, "guard", t_start, self.prog.sim_time_s - t_start, 0, violations, x)
            if tr is not None:
                self.prog.trials.append(asdict(tr))
                if tr.success and policy == cfg.eval_policy:
                    self.cart_trace = trace
                if self.on_trial:
                    self.on_trial(tr, self.prog)
                k += 1
                self.prog.trial = k
                if n_total is not None and k >= n_total:
                    return
                if self.checkpoint is not None and k % self.checkpoint_every == 0:
                    self.save()
                    # checkpoints are also full verified transfers (it swaps in at the next tick boundary)
                    self.push_knowledge()
            violations = 0
            trace = []
            prev_swing = 0.0
            t_start = self.prog.sim_time_s
            new_policy = self._policy(k)
            if episodes or reset_needed:
                if reset_needed and not episodes:
                    self.prog.operator_resets += 1
                x, xd, th, w = self._reset_plant()
                policy = new_policy
                self._set_policy(policy, k)
                self.fw.episode(1, k, wait=False)
            else:
                policy = new_policy
                self._set_policy(policy, k)


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


# ------------------------------------------------------------------------------------------------ results


def summarise(cfg: D1Config, prog: Progress, wall_s: float, firmware: str) -> dict[str, Any]:
    """The figures of a run: success rate per window, first success, stable rate, constraint hits, times."""
    trials = prog.trials
    window = 100 if cfg.mode == "episodes" else 10
    succ = np.array([t["success"] for t in trials], dtype=float)
    pol = [t["policy"] for t in trials]
    rates = [float(succ[i : i + window].mean()) for i in range(0, len(succ), window)] if len(succ) else []
    greedy = [t for t in trials if t["policy"] == cfg.eval_policy]
    learn = [t for t in trials if t["policy"] != cfg.eval_policy]
    first = next((t["k"] for t in trials if t["success"]), None)
    stable = None
    for i in range(0, max(0, len(succ) - window + 1)):
        if succ[i : i + window].mean() >= 0.9:
            stable = i
            break
    g_succ = [t for t in greedy if t["success"]]
    return {
        "experiment": cfg.name,
        "firmware": firmware,
        "seed": prog.seed,
        "trials": len(trials),
        "trials_learning": len(learn),
        "trials_greedy": len(greedy),
        "success_rate_window": window,
        "success_rate_per_window": rates,
        "success_rate_learning": float(np.mean([t["success"] for t in learn])) if learn else None,
        "success_rate_greedy": float(np.mean([t["success"] for t in greedy])) if greedy else None,
        "success_rate_first_window": rates[0] if rates else None,
        "episodes_to_first_success": first,
        "episodes_to_stable_rate": stable,
        "constraint_violations_learning": int(sum(t["violations"] for t in learn)),
        "constraint_violations_greedy": int(sum(t["violations"] for t in greedy)),
        "init_violations_learning": int(sum(t.get("init_violations", 0) for t in learn)),
        "init_violations_greedy": int(sum(t.get("init_violations", 0) for t in greedy)),
        "swing_up_time_greedy_median_s": float(np.median([t["duration_s"] for t in g_succ])) if g_succ else None,
        "reasons": {r: sum(1 for t in trials if t["reason"] == r) for r in sorted({t["reason"] for t in trials})},
        "sim_time_s": prog.sim_time_s,
        "ticks": prog.ticks,
        "updates": prog.updates,
        "operator_resets": prog.operator_resets,
        "watchdog_ends": prog.watchdog_ends,
        "wall_time_s": wall_s,
        "sim_seconds_per_wall_second": prog.sim_time_s / wall_s if wall_s > 0 else None,
    }


__all__ = ["D1Trainer", "Progress", "Trial", "disc_hash_d1", "summarise", "trial_seed", "open_firmware", "LinkError"]
_ = ref
