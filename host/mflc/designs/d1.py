"""D1 adapter (seed chapter 2): substitute-target swing-up of the cart-pendulum, on the one training loop.

The firmware acts (firmware/app/design_d1.c): it recognises the state, selects the substitute target from
its int16 table with the seeded policy, runs the PD loops and sequences the sections. The host learns: each
EXPERIENCE record becomes a Table 2.1 reward (``d1_reward``) and an eq. 2.2 update of the float knowledge.
The record contract (renewal records, terminal records, raw fields) is firmware/app/README.md's, decoded by
name through the schema's D1_SWINGUP layout.

Schedules: subject 1 runs episodes (every trial starts from rest, EPISODE start); subjects 2 and 3 run
continuously for a simulated time, the firmware initialising between trials, and the rig is reset only when
the firmware asks for an operator reset (initialisation timeout, constraint guard) or the cart hits its rail.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from mflc.designs.base import CART_VIEW, Design, Progress, TableSpec, TrialPlan, Tunable
from mflc.learning.d1 import (
    D1Config,
    Interval,
    Recognition,
    d1_reward,
    initial_knowledge,
    learning_progress,
    trial_policy,
)
from mflc.learning.d1_params import firmware_params
from mflc.learning.rules import substitute_target_update
from mflc.protocol import messages as M
from mflc.rig import Tick

__all__ = ["D1", "disc_hash_d1"]

FRAC_BITS = 12
_EV = M.ExperienceEvents
EV_SUCCESS, EV_CART, EV_TIP, EV_RANGE, EV_OVERSPEED = (
    int(_EV.SUCCESS),
    int(_EV.CART),
    int(_EV.TIP),
    int(_EV.RANGE),
    int(_EV.OVER_SPEED),
)
_RESET_FLAGS = int(M.ActCartFlags.WAIT_RESET | M.ActCartFlags.GUARD)
_SWING, _INVERTED, _INIT, _SAFE = (
    int(M.Section.SWING),
    int(M.Section.INVERTED),
    int(M.Section.INIT),
    int(M.Section.SAFE),
)
#: trial end reasons as results.json names them
REASONS = {r.value: r.name.lower() for r in M.D1Reason}

#: at most this many points of each kind are kept for the areas plot (a 5000 s run has a few hundred)
MAX_AREA_POINTS = 5000


def disc_hash_d1(cfg: D1Config) -> int:
    """The firmware's discretisation hash of the D1 axes (firmware/core/discretise.h contract)."""

    def raw(v: float) -> int:
        return int(math.floor(abs(v) * 65536 + 0.5)) * (1 if v >= 0 else -1)

    body = b"".join(struct.pack("<iii", *(raw(v) for v in ax)) for ax in (cfg.x_axis, cfg.omega_axis, cfg.dx_axis))
    return zlib.crc32(bytes([1, 2, 1, 0]) + body) & 0xFFFFFFFF


class D1(Design):
    """Substitute targets: Q(s, dx) over (x, omega) x dx (Table 2.4), eq. 2.2 with the rewards of Table 2.1."""

    key: ClassVar[str] = "D1"
    firmware_design = M.Design.D1_SWINGUP
    rig_kind: ClassVar[str] = "cart"
    ground_view = CART_VIEW
    tunables = (
        Tunable("LRN_ALPHA", "alpha", 0.0, 1.0, doc="learning rate of eq. 2.2"),
        Tunable("LRN_GAMMA", "gamma", 0.0, 0.999, doc="discount of eq. 2.2"),
        Tunable("LRN_EPSILON", "epsilon", 0.0, 1.0, doc="exploration of an epsilon-greedy policy"),
    )

    def __init__(self, cfg: D1Config, seed: int | None = None) -> None:
        super().__init__(cfg, cfg.seed if seed is None else seed)
        self.cfg: D1Config = cfg
        self.rec = Recognition(cfg)
        self.q = initial_knowledge(cfg, np.random.default_rng(self.seed))
        self.q0 = self.q.copy()
        self.restarts_each_trial = cfg.mode == "episodes"  # type: ignore[misc]
        # host-side watchdog: a trial that reports no end within its limits plus margin is ended by EPISODE end
        self.watchdog_ticks = int(
            (cfg.episode_time_limit_s + cfg.success_hold_s + cfg.init_time_limit_s + 5.0) / cfg.dt_s
        )
        # the rail ends beyond the learning range (as the float reference, which ends a trial at the range),
        # unless the experiment file says where they are
        self.track_limit_m = float(
            cfg.plant_overrides.get("track_limit_m", max(abs(v) for v in cfg.learning_range_m) + 0.5)
        )
        self.cart_trace: list[tuple[float, float, float]] = []  # (t, x, theta) of the last successful greedy trial
        # bookkeeping that runs across trials (the section the firmware reported last, ...)
        self._prev_section = -1
        self._in_violation = False
        self._in_trial = False
        self._trial_no = -1
        self._phase = self._trial_phase = "learning"
        self._begin(0.0)

    # ------------------------------------------------------------------ knowledge and firmware
    @property
    def tables(self) -> list[TableSpec]:
        return [TableSpec(0, self.rec.n_states, self.rec.n_actions, disc_hash_d1(self.cfg), FRAC_BITS)]

    def table(self, table_id: int) -> np.ndarray:
        return self.q

    def knowledge(self) -> dict[str, np.ndarray]:
        return {"q": self.q, "q0": self.q0}

    def load_knowledge(self, arrays: Mapping[str, np.ndarray]) -> None:
        self.q = np.array(arrays["q"], dtype=float)
        self.q0 = np.array(arrays.get("q0", arrays["q"]), dtype=float)

    def rig_spec(self) -> dict[str, Any]:
        cfg = self.cfg
        plant = {k: v for k, v in cfg.plant_overrides.items()}
        plant["track_limit_m"] = self.track_limit_m
        cons: dict[str, Any] = {}
        if cfg.cart_interval_m is not None:
            cons["cart_interval_m"] = list(cfg.cart_interval_m)
        if cfg.tip_boxes:
            cons["tip_boxes"] = [list(b) for b in cfg.tip_boxes]
        return {"plant": plant, "constraints": cons, "sensors": dict(cfg.sensors)}

    def firmware_params(self, rig: Any) -> dict[str, float]:
        params = firmware_params(self.cfg)
        params["design"] = int(self.firmware_design)
        # the firmware's constraint guard (hard limits, safe mode) sits between the learning range and the rail
        rail = self.track_limit_m
        edge = max(abs(v) for v in self.cfg.learning_range_m)
        params.setdefault("track_max", min(rail, edge + 0.8 * (rail - edge)) if math.isfinite(rail) else edge + 0.4)
        params.setdefault("track_min", -params["track_max"])
        return params

    # ------------------------------------------------------------------ schedule
    def total_trials(self) -> int | None:
        cfg = self.cfg
        return cfg.episodes_learning + cfg.episodes_eval if cfg.mode == "episodes" else None

    def finished(self, prog: Progress) -> bool:
        return self.cfg.mode != "episodes" and prog.sim_time_s >= self.cfg.total_time_s

    def _learning(self, k: int, prog: Progress) -> bool:
        """Trial k (at the current simulated time) is in the learning phase."""
        return learning_progress(self.cfg, k, prog.sim_time_s) < 1.0

    def plan(self, k: int, prog: Progress) -> TrialPlan:
        # the learning policy, or a greedy rehearsal of the learning phase, or the evaluation policy after it
        # (mflc.learning.d1.trial_policy, as the float reference schedules it)
        policy = trial_policy(self.cfg, k, prog.sim_time_s)
        self._phase = "learning" if self._learning(k, prog) else "eval"
        return TrialPlan(
            policy,
            self.cfg.epsilon,
            learn=self.cfg.eval_learning or self._phase == "learning",
            reset_options={"state": list(self.cfg.initial_state)},
        )

    def learns(self, k: int, plan: TrialPlan, prog: Progress) -> bool:
        # the learning phase can end mid-trial in continuous mode (learning_time_s): decided per record
        return self.cfg.eval_learning or self._learning(k, prog)

    # ------------------------------------------------------------------ a trial
    def _begin(self, t_now: float) -> None:
        self._violations = 0
        self._trace: list[tuple[float, float, float]] = []
        self._prev_swing = 0.0
        self._t_start = t_now

    def begin_trial(self, k: int, plan: TrialPlan, prog: Progress) -> None:
        self._k = k
        self._trial_phase = self._phase
        self._begin(prog.sim_time_s)

    def on_tick(self, tick: Tick, prog: Progress) -> None:
        act = tick.act
        x, _, th, _ = tick.obs
        hit = tick.event
        section = act.section  # type: ignore[attr-defined]
        if self._trial_phase == "eval":
            self._trace.append((prog.sim_time_s - self._t_start, x, th))
        # constraint encounters of the learned control: swing and inverted sections
        if hit and (section == _SWING or section == _INVERTED) and not self._in_violation:
            self._violations += 1
            pts = prog.extra.setdefault("constraint_points", [])
            if len(pts) < MAX_AREA_POINTS:
                pts.append([0 if hit == "cart" else 1, round(x, 4), round(th, 4), self._k])
        if hit and section == _INIT and not self._in_violation and prog.trials:
            prog.trials[-1]["init_violations"] = prog.trials[-1].get("init_violations", 0) + 1
        self._in_violation = hit is not None
        if section == _INVERTED and self._prev_section == _SWING:
            pts = prog.extra.setdefault("capture_points", [])
            if len(pts) < MAX_AREA_POINTS:
                pts.append([round(x, 4), round(th, 4), self._k])
        if section == _SWING and self._prev_section != _SWING:
            self._t_start = prog.sim_time_s - self.cfg.dt_s  # the swing starts (after waiting / initialisation)
            self._trace = []
        self._prev_section = section
        if section != _SAFE:  # failsafe output: the control function's section is not shown
            self._in_trial = section == _SWING or section == _INVERTED
        self._x_now = x

    def needs_reset(self, tick: Tick) -> bool:
        # the firmware waits for an operator reset (init timeout, episode over) or its constraint guard engaged
        return bool(tick.act.flags & _RESET_FLAGS)  # type: ignore[attr-defined]

    def learn(self, e: M.ExperienceMsg, learn: bool) -> Iterable[tuple[int, int, int]]:
        """Reward of the interval the record closes and the eq. 2.2 update (firmware/app/README.md, D1)."""
        cfg = self.cfg
        r = M.D1SwingupRaw.of(e.raw)
        if r.trial != self._trial_no:
            self._trial_no = r.trial
            self._prev_swing = r.swing_start  # the trial's initial "previous swing" (design_d1.c)
        prev_swing = self._prev_swing
        terminal = e.next_action == M.ACTION_TERMINAL
        reason = r.reason
        iv = Interval(
            swing_max_rad=r.swing_max,
            over_speed=bool(e.events & EV_OVERSPEED),
            captured=bool(e.events & EV_SUCCESS),
            constraint=bool(e.events & (EV_CART | EV_TIP | EV_RANGE)),
            timeout=terminal and reason in (M.D1Reason.RENEWALS, M.D1Reason.TIME),
        )
        if terminal and reason == M.D1Reason.FELL:
            reward = cfg.reward_over_speed * cfg.reward_r
        else:
            reward = d1_reward(cfg, iv, prev_swing)
        self.last_reward = reward
        changed: list[tuple[int, int, int]] = []
        if e.action >= self.rec.n_actions:
            pass  # a trial ended from outside between a renewal and its decision: no decision to update
        elif learn and not (terminal and reason == M.D1Reason.TIME and cfg.reward_timeout == 0.0):
            bootstrap = not terminal or reason == M.D1Reason.RENEWALS or cfg.bootstrap_terminal
            substitute_target_update(
                self.q, e.state, e.action, reward, e.next_state if bootstrap else None, cfg.alpha, cfg.gamma
            )
            changed.append((0, e.state, e.action))
        if cfg.swing_reference == "previous" or r.swing_max > prev_swing:
            self._prev_swing = r.swing_max
        return changed

    def end_trial(
        self, k: int, ended: M.ExperienceMsg | None, plan: TrialPlan, prog: Progress
    ) -> dict[str, Any] | None:
        dur = prog.sim_time_s - self._t_start
        if ended is not None:
            r = M.D1SwingupRaw.of(ended.raw)
            return {
                "k": k,
                "policy": plan.policy,
                "phase": self._trial_phase,
                "success": bool(ended.events & EV_SUCCESS),
                "reason": REASONS.get(int(r.reason), "?"),
                "t_start_s": self._t_start,
                "duration_s": dur,
                "renewals": int(r.decisions),
                "violations": max(self._violations, 1 if ended.events & (EV_CART | EV_TIP) else 0),
                "x_target_final": r.x_target,
                "init_violations": 0,
            }
        if self._in_trial:
            # the rig needs a reset in the middle of a trial and the firmware sent no terminal record: the trial
            # ends here, unrewarded, so that it is not run again from the same seed
            return {
                "k": k,
                "policy": plan.policy,
                "phase": self._trial_phase,
                "success": False,
                "reason": "guard",
                "t_start_s": self._t_start,
                "duration_s": dur,
                "renewals": 0,
                "violations": self._violations,
                "x_target_final": self._x_now,
                "init_violations": 0,
            }
        return None

    def trial_finished(self, record: dict[str, Any], prog: Progress) -> None:
        if record["success"] and phase(self.cfg, record) == "eval":
            self.cart_trace = self._trace

    # ------------------------------------------------------------------ results
    def summarise(self, prog: Progress, wall_s: float, firmware: str) -> dict[str, Any]:
        return summarise(self.cfg, prog, wall_s, firmware)

    def figures(self, prog: Progress, summary: dict[str, Any], run_dir: Path) -> None:
        import json

        from mflc import plots

        cfg = self.cfg
        plots.success_curve([summary], run_dir / "success_rate.png", f"{cfg.name}: success rate")
        plots.knowledge_maps(
            self.q0,
            self.q,
            self.rec.n_x,
            self.rec.n_w,
            self.rec.dx,
            run_dir / "knowledge.png",
            f"{cfg.name}: knowledge before / after",
        )
        plots.cart_movement(
            self.cart_trace,
            run_dir / "cart_movement.png",
            f"{cfg.name}: successful greedy swing-up",
            cfg.cart_interval_m,
        )
        first_greedy = next((t["k"] for t in prog.trials if phase(cfg, t) == "eval"), None)
        cp, kp = prog.extra.get("constraint_points", []), prog.extra.get("capture_points", [])
        (run_dir / "areas.json").write_text(
            json.dumps({"constraint_points": cp, "capture_points": kp, "first_greedy_trial": first_greedy})
        )
        plots.areas(
            cp,
            kp,
            run_dir / "areas.png",
            f"{cfg.name}: success and constraint areas",
            cfg.pole_length_m,
            cfg.cart_interval_m,
            cfg.tip_boxes,
            first_greedy,
        )

    def describe(self) -> str:
        cfg = self.cfg
        n = (
            f"{cfg.episodes_learning}+{cfg.episodes_eval} episodes"
            if cfg.mode == "episodes"
            else f"{cfg.total_time_s:g} s continuous"
        )
        return f"D1 subject {cfg.subject}  {n}"

    #: the summary keys `mflc eval` prints
    eval_keys = (
        "trials",
        "success_rate_greedy",
        "constraint_violations_greedy",
        "swing_up_time_greedy_median_s",
        "reasons",
    )

    def for_evaluation(self, n_trials: int) -> D1:
        """The same experiment with its knowledge, run greedily for ``n_trials`` without learning."""
        from dataclasses import replace

        cfg = self.cfg
        if cfg.mode == "episodes":
            ev = replace(cfg, episodes_learning=0, episodes_eval=n_trials, eval_learning=False)
        else:
            ev = replace(cfg, learning_trials=0, learning_time_s=0.0, eval_learning=False)
        d = D1(ev, self.seed)
        d.q, d.q0 = self.q.copy(), self.q.copy()
        return d


def phase(cfg: D1Config, trial: Mapping[str, Any]) -> str:
    """ "learning" or "eval" (the greedy phase): a greedy rehearsal belongs to the learning phase. Records written
    before trials carried their phase are classified by their policy."""
    return trial.get("phase") or ("eval" if trial["policy"] == cfg.eval_policy else "learning")


def summarise(cfg: D1Config, prog: Progress, wall_s: float, firmware: str) -> dict[str, Any]:
    """The figures of a run: success rate per window, first success, stable rate, constraint hits, times."""
    trials = prog.trials
    window = 100 if cfg.mode == "episodes" else 10
    succ = np.array([t["success"] for t in trials], dtype=float)
    rates = [float(succ[i : i + window].mean()) for i in range(0, len(succ), window)] if len(succ) else []
    greedy = [t for t in trials if phase(cfg, t) == "eval"]
    learn = [t for t in trials if phase(cfg, t) != "eval"]
    first = next((t["k"] for t in trials if t["success"]), None)
    stable = None
    for i in range(0, max(0, len(succ) - window + 1)):
        if succ[i : i + window].mean() >= 0.9:
            stable = i
            break
    g_succ = [t for t in greedy if t["success"]]
    return {
        "experiment": cfg.name,
        "design": "D1",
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
