"""D2 lean adapter (seed 3.2): rapid position control of the cart-pendulum by the lean angle, on the one loop.

The seed runs five simulations, one per target x_T (fig. 3.10), each from zero knowledge for 550 trials of
10 s with epsilon-greedy selection; here they run one after the other in one session (trial k belongs to
target ``k // (trials_per_target + eval_trials)``), each target with its own pair of knowledges, followed by
``eval_trials`` greedy trials without learning that give Table 3.3's figures and figs. 3.12-3.13. The
firmware selects and controls (firmware/app/design_d2_lean.c); the host ends each operation after
``operation_time_s`` (EPISODE end), judges it from the rig's trace (:func:`mflc.learning.d2_lean.outcome`)
and updates both knowledges (eq. 3.1-3.2) from the two EXPERIENCE records the firmware sends.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from mflc.designs.base import CART_VIEW, Design, Progress, TableSpec, TrialPlan, Tunable
from mflc.errors import ConfigError
from mflc.learning import experiment as X
from mflc.learning.d2_lean import (
    D2LeanConfig,
    Outcome,
    accel_update,
    credited,
    decel_update,
    greedy_index,
    outcome,
    rewards,
)
from mflc.learning.recognition import disc_hash
from mflc.protocol import messages as M
from mflc.rig import Tick

__all__ = ["D2Lean", "SEED_TABLE_3_3", "parse_d2_lean"]

FRAC_BITS = 12
#: seed Table 3.3: x_T -> (theta_T1, theta_T2 [rad], V_out1, V_out2 [V], time until stabilisation [s])
SEED_TABLE_3_3 = {
    -0.8: (-0.05, 0.05, 100, 80, 3.8),
    -0.3: (-0.05, 0.05, 80, 40, 1.2),
    0.2: (0.05, -0.1, 80, 60, 2.8),
    0.5: (0.05, -0.1, 80, 20, 2.5),
    0.8: (0.05, 0.0, 40, 100, 2.3),
}
_GUARD = int(M.ActCartFlags.GUARD)
_FAILSAFE = int(M.ActCartFlags.FAILSAFE)


def _pos(v: float) -> bool:
    return v > 0


def _nonneg(v: float) -> bool:
    return v >= 0


_SCHEMA: X.Schema = [
    ("experiment.name", "name", "str", None, ""),
    ("experiment.seed", "seed", "int", _nonneg, "must be >= 0"),
    ("recognition.theta_t_axis", "theta_axis", "axis", None, ""),
    ("recognition.v_out_axis", "vout_axis", "axis", None, ""),
    ("learning.alpha", "alpha", "num", lambda v: 0 < v <= 1, "must be in (0, 1]"),
    ("learning.gamma", "gamma", "num", lambda v: 0 <= v < 1, "must be in [0, 1)"),
    ("learning.bootstrap", "bootstrap", "bool", None, ""),
    ("learning.credit", "credit", "str:explorer|both", None, ""),
    ("rewards.accel_success", "reward_accel", "num", None, ""),
    ("rewards.decel_success", "reward_decel", "num", None, ""),
    ("rewards.failure", "reward_fail", "num", None, ""),
    ("rewards.time_weight", "time_weight", "num", lambda v: 0 <= v <= 1, "must be in [0, 1]"),
    ("rewards.accuracy_weight", "accuracy_weight", "num", lambda v: 0 <= v <= 1, "must be in [0, 1]"),
    ("rewards.proximity_weight", "proximity_weight", "num", lambda v: 0 <= v <= 1, "must be in [0, 1]"),
    ("rewards.proximity_range_m", "proximity_range_m", "num", _pos, "must be > 0"),
    ("success.position_tolerance_m", "position_tolerance_m", "num", _pos, "must be > 0"),
    ("success.angle_tolerance_rad", "angle_tolerance_rad", "num", _pos, "must be > 0"),
    ("success.stable_hold_s", "stable_hold_s", "num", _nonneg, "must be >= 0"),
    ("control.dt_s", "dt_s", "num", _pos, "must be > 0"),
    ("control.v_limit_v", "v_limit_v", "num", _pos, "must be > 0"),
    ("control.lean.kp_v_per_rad", "lean_kp_v_per_rad", "num", _pos, "must be > 0"),
    ("control.lean.kd_v_s_per_rad", "lean_kd_v_s_per_rad", "num", _nonneg, "must be >= 0"),
    ("control.hold.mode", "hold", "str:stabilise|lean", None, ""),
    ("control.hold.k_theta_v_per_rad", "hold_k_theta_v_per_rad", "num", None, ""),
    ("control.hold.k_omega_v_s_per_rad", "hold_k_omega_v_s_per_rad", "num", None, ""),
    ("control.hold.k_x_v_per_m", "hold_k_x_v_per_m", "num", None, ""),
    ("control.hold.k_xdot_v_s_per_m", "hold_k_xdot_v_s_per_m", "num", None, ""),
    ("control.hold.v_latch_m_s", "hold_v_latch_m_s", "num", _nonneg, "must be >= 0"),
    ("decision.policy", "policy", "str:epsilon|roulette|greedy", None, ""),
    ("decision.epsilon", "epsilon", "num", lambda v: 0 <= v <= 1, "must be in [0, 1]"),
    ("decision.eval_policy", "eval_policy", "str:greedy|epsilon|roulette", None, ""),
    ("decision.roulette_floor", "roulette_floor", "num", _pos, "must be > 0"),
    ("schedule.targets_m", "targets_m", "nums", None, ""),
    ("schedule.trials_per_target", "trials_per_target", "int", _nonneg, "must be >= 0"),
    ("schedule.eval_trials", "eval_trials", "int", _nonneg, "must be >= 0"),
    ("schedule.operation_time_s", "operation_time_s", "num", _pos, "must be > 0"),
    ("schedule.initial_state", "initial_state", "state", None, ""),
    ("constraints.track_guard_m", "track_guard_m", "pair", None, ""),
]


def parse_d2_lean(doc: dict[str, Any], where: str = "<experiment>") -> D2LeanConfig:
    """Validates a D2_LEAN experiment document; ConfigError names the offending key."""
    if X.design_of(doc, where) != "D2_LEAN":
        raise ConfigError(f'{where}: experiment.design: must be "D2_LEAN"')
    v = X.parse_with(doc, _SCHEMA, where)
    v["plant_overrides"] = dict(doc.get("plant", {}))
    v["sensors"] = dict(doc.get("sensors", {}))
    cfg = D2LeanConfig(**v)
    if not math.isclose(cfg.dt_s, 0.01):
        raise ConfigError(f"{where}: control.dt_s: the firmware ticks at 0.01 s, got {cfg.dt_s}")
    if cfg.trials_per_target + cfg.eval_trials == 0:
        raise ConfigError(f"{where}: schedule.trials_per_target: no trials to run")
    n_sel = cfg.theta.n * cfg.vout.n
    if n_sel > 0xFFFF:
        raise ConfigError(f"{where}: recognition: {n_sel} (theta_T, V_out) pairs exceed the firmware's 65535")
    if cfg.vout_axis[0] < 0:
        raise ConfigError(f"{where}: recognition.v_out_axis: V_out budgets must be >= 0, got {list(cfg.vout_axis)}")
    lo, hi = cfg.track_guard_m
    for x_t in cfg.targets_m:
        if not lo < x_t < hi or abs(x_t) > 32.0:
            raise ConfigError(
                f"{where}: schedule.targets_m: target {x_t} m is outside the track guard {list(cfg.track_guard_m)}"
            )
    if cfg.operation_time_s <= cfg.stable_hold_s:
        raise ConfigError(f"{where}: success.stable_hold_s: must be shorter than schedule.operation_time_s")
    return cfg


class D2Lean(Design):
    """Acceleration and deceleration knowledge Q(theta_T, V_out) (Table 3.2), eq. 3.1-3.2, one pair per target."""

    key: ClassVar[str] = "D2_LEAN"
    firmware_design = M.Design.D2_LEAN
    rig_kind: ClassVar[str] = "cart"
    restarts_each_trial: ClassVar[bool] = True
    realtime_capable: ClassVar[bool] = True
    ground_view = CART_VIEW
    tunables = (
        Tunable("LRN_ALPHA", "alpha", 0.0, 1.0, doc="learning rate of eq. 3.1-3.2"),
        Tunable("LRN_GAMMA", "gamma", 0.0, 0.999, doc="discount of eq. 3.1"),
        Tunable("LRN_EPSILON", "epsilon", 0.0, 1.0, doc="exploration of the epsilon-greedy selection"),
    )

    def __init__(self, cfg: D2LeanConfig, seed: int | None = None) -> None:
        super().__init__(cfg, cfg.seed if seed is None else seed)
        self.cfg: D2LeanConfig = cfg
        n_t, n_v = cfg.theta.n, cfg.vout.n
        self.shape = (n_t, n_v)
        n_targets = len(cfg.targets_m)
        # seed 3.2.4.1: "the value function Q(theta_T, V_out) is at zeros at the beginning"
        self.q_acc = np.zeros((n_targets, n_t, n_v))
        self.q_dec = np.zeros((n_targets, n_t, n_v))
        self.per_target = cfg.trials_per_target + cfg.eval_trials
        self.current = 0  # the target whose knowledge the firmware holds
        self.n_op = int(round(cfg.operation_time_s / cfg.dt_s))
        self.hash = disc_hash([cfg.theta], [cfg.vout])
        self.eval_traces: dict[int, list[tuple[float, float, float, float]]] = {}
        self._trace: list[tuple[float, float, float, float]] = []
        self._out: Outcome | None = None

    # ------------------------------------------------------------------ knowledge and firmware
    @property
    def tables(self) -> list[TableSpec]:
        n_t, n_v = self.shape
        return [TableSpec(0, n_t, n_v, self.hash, FRAC_BITS), TableSpec(1, n_t, n_v, self.hash, FRAC_BITS)]

    def table(self, table_id: int) -> np.ndarray:
        return (self.q_acc if table_id == 0 else self.q_dec)[self.current]

    def knowledge(self) -> dict[str, np.ndarray]:
        return {"q_acc": self.q_acc, "q_dec": self.q_dec}

    def load_knowledge(self, arrays: Mapping[str, np.ndarray]) -> None:
        for name in ("q_acc", "q_dec"):
            a = np.array(arrays[name], dtype=float)
            if a.shape != self.q_acc.shape:
                raise ConfigError(f"knowledge {name}: shape {a.shape}, this experiment's is {self.q_acc.shape}")
            setattr(self, name, a)

    def resume(self, prog: Progress) -> None:
        self.current = min(prog.trial // self.per_target, len(self.cfg.targets_m) - 1)

    def rig_spec(self) -> dict[str, Any]:
        cfg = self.cfg
        plant = dict(cfg.plant_overrides)
        return {"plant": plant, "sensors": dict(cfg.sensors)}

    def firmware_params(self, rig: Any) -> dict[str, float]:
        cfg = self.cfg
        p: dict[str, float] = {"design": int(self.firmware_design)}
        for pre, ax in (("d2l_th", cfg.theta_axis), ("d2l_v", cfg.vout_axis)):
            p[f"{pre}_min"], p[f"{pre}_max"], p[f"{pre}_step"] = (float(v) for v in ax)
        # the firmware's PD is D = -kd * omega on the error (theta_T - theta): the plant-convention gains negated
        p["d2l_kp"] = -cfg.lean_kp_v_per_rad
        p["d2l_kd"] = -cfg.lean_kd_v_s_per_rad
        p["d2l_hold"] = 1 if cfg.hold == "stabilise" else 0
        p["d2l_hold_k_theta"] = cfg.hold_k_theta_v_per_rad
        p["d2l_hold_k_omega"] = cfg.hold_k_omega_v_s_per_rad
        p["d2l_hold_k_x"] = cfg.hold_k_x_v_per_m
        p["d2l_hold_k_xdot"] = cfg.hold_k_xdot_v_s_per_m
        p["d2l_hold_v_latch"] = cfg.hold_v_latch_m_s
        p["v_limit"] = cfg.v_limit_v
        p["roulette_floor"] = max(1, int(round(cfg.roulette_floor * (1 << FRAC_BITS))))
        p["track_min"], p["track_max"] = cfg.track_guard_m
        return p

    # ------------------------------------------------------------------ schedule
    def total_trials(self) -> int | None:
        return self.per_target * len(self.cfg.targets_m)

    def _where(self, k: int) -> tuple[int, int]:
        return k // self.per_target, k % self.per_target

    def plan(self, k: int, prog: Progress) -> TrialPlan:
        cfg = self.cfg
        t, j = self._where(k)
        learning = j < cfg.trials_per_target
        new_target = t != self.current
        self.current = t
        return TrialPlan(
            cfg.policy if learning else cfg.eval_policy,
            cfg.epsilon,
            target=(cfg.targets_m[t], 0.0),
            learn=learning,
            reset_options={"state": list(cfg.initial_state)},
            push_tables=new_target,
        )

    # ------------------------------------------------------------------ a trial
    def begin_trial(self, k: int, plan: TrialPlan, prog: Progress) -> None:
        self._k = k
        self._plan = plan
        self._ticks = 0
        self._trace = []
        self._out = None
        self._guard = False
        self._t0 = prog.sim_time_s

    def on_tick(self, tick: Tick, prog: Progress) -> None:
        x, xd, th, w = tick.obs
        self._trace.append((x, th, xd, tick.act.volts_si))  # type: ignore[attr-defined]
        self._ticks += 1
        if tick.act.flags & _GUARD:  # type: ignore[attr-defined]
            self._guard = True

    def host_ends_trial(self, prog: Progress) -> bool:
        return self._ticks >= self.n_op

    def _outcome(self) -> Outcome:
        if self._out is None:
            x_t = self._plan.target[0]
            self._out = outcome(self.cfg, x_t, [(x, th) for x, th, _, _ in self._trace])
        return self._out

    def learn(self, e: M.ExperienceMsg, learn: bool) -> Iterable[tuple[int, int, int]]:
        """Eq. 3.1-3.2 from the operation's two records: table 0's (theta_T1, V_out1) continuing to theta_T2,
        then table 1's (theta_T2, V_out2), terminal; only the knowledges :func:`credited` says."""
        sel = (int(e.state), int(e.action))
        t = self.current
        if e.table_id == 0:
            self._sel0 = sel
            # a selection explored when it is not its table's greedy choice (the table the firmware chose from)
            nv = self.shape[1]
            self._explored = (
                sel[0] * nv + sel[1] != greedy_index(self.q_acc[t]),
                e.next_state * nv + e.next_action != greedy_index(self.q_dec[t]),
            )
        if not learn or e.table_id > 1 or not credited(self.cfg, self._explored)[e.table_id]:
            return ()
        out = self._outcome()
        if self._guard:  # the constraint guard stopped the operation: a failure whatever the end looks like
            out = Outcome(out.final_x_m, out.final_error_m, None, False)
        r_acc, r_dec = rewards(self.cfg, out)
        self.last_reward = r_acc if e.table_id == 0 else r_dec
        if e.table_id == 0:
            accel_update(self.cfg, self.q_acc[t], self.q_dec[t], sel, int(e.next_state), r_acc)
        else:
            decel_update(self.cfg, self.q_dec[t], sel, r_dec)
        return ((int(e.table_id), sel[0], sel[1]),)

    def end_trial(
        self, k: int, ended: M.ExperienceMsg | None, plan: TrialPlan, prog: Progress
    ) -> dict[str, Any] | None:
        cfg = self.cfg
        t, j = self._where(k)
        out = self._outcome()
        rec: dict[str, Any] = {
            "k": k,
            "target": t,
            "x_target": cfg.targets_m[t],
            "policy": plan.policy,
            "learning": plan.learn,
            "success": bool(out.success and not self._guard),
            "final_x_m": out.final_x_m,
            "final_error_m": out.final_error_m,
            "stabilise_s": out.stabilise_s,
            "guard": self._guard,
            "duration_s": prog.sim_time_s - self._t0,
            "explored": list(self._explored),
            "reason": "time" if ended is not None else "reset",
        }
        if ended is not None:
            r = M.D2LeanRaw.of(ended.raw)
            rec.update(
                {
                    "theta_t1": None,
                    "v_out1": None,
                    "theta_t2": cfg.theta.value(ended.state),
                    "v_out2": cfg.vout.value(ended.action),
                    "accel_ticks": r.accel_ticks,
                    "decel_ticks": r.decel_ticks,
                }
            )
            if self._sel0 is not None:
                rec["theta_t1"] = cfg.theta.value(self._sel0[0])
                rec["v_out1"] = cfg.vout.value(self._sel0[1])
        return rec

    #: the acceleration selection of the operation (table 0's record arrives just before the terminal one)
    _sel0: tuple[int, int] | None = None
    _explored: tuple[bool, bool] = (False, False)

    def trial_finished(self, record: dict[str, Any], prog: Progress) -> None:
        self._sel0 = None
        if not record["learning"]:
            self.eval_traces[record["target"]] = [
                (i * self.cfg.dt_s, x, th, v) for i, (x, th, _, v) in enumerate(self._trace, start=1)
            ]

    # ------------------------------------------------------------------ results
    def summarise(self, prog: Progress, wall_s: float, firmware: str) -> dict[str, Any]:
        cfg = self.cfg
        targets = []
        for t, x_t in enumerate(cfg.targets_m):
            trs = [r for r in prog.trials if r["target"] == t]
            learn = [r for r in trs if r["learning"]]
            ev = [r for r in trs if not r["learning"]]
            last = ev[-1] if ev else (trs[-1] if trs else None)
            tail = learn[-50:]
            seed = SEED_TABLE_3_3.get(round(x_t, 3))
            targets.append(
                {
                    "x_T": x_t,
                    "trials": len(trs),
                    "final_error_m": None if last is None else last["final_error_m"],
                    "final_x_m": None if last is None else last["final_x_m"],
                    "stabilise_s": None if last is None else last["stabilise_s"],
                    "success_greedy": None if last is None else last["success"],
                    "theta_T_accel": None if last is None else last.get("theta_t1"),
                    "theta_T_decel": None if last is None else last.get("theta_t2"),
                    "v_out_accel": None if last is None else last.get("v_out1"),
                    "v_out_decel": None if last is None else last.get("v_out2"),
                    "success_rate_last_50": float(np.mean([r["success"] for r in tail])) if tail else None,
                    "first_success_trial": next((r["k"] - t * self.per_target for r in learn if r["success"]), None),
                    "guard_trips": sum(1 for r in trs if r["guard"]),
                    "seed_table_3_3": None
                    if seed is None
                    else {
                        "theta_T_accel": seed[0],
                        "theta_T_decel": seed[1],
                        "v_out_accel": seed[2],
                        "v_out_decel": seed[3],
                        "stabilise_s": seed[4],
                    },
                }
            )
        return {
            "experiment": cfg.name,
            "design": "D2_LEAN",
            "firmware": firmware,
            "seed": prog.seed,
            "trials": len(prog.trials),
            "targets": targets,
            "sim_time_s": prog.sim_time_s,
            "ticks": prog.ticks,
            "updates": prog.updates,
            "watchdog_ends": prog.watchdog_ends,
            "wall_time_s": wall_s,
            "sim_seconds_per_wall_second": prog.sim_time_s / wall_s if wall_s > 0 else None,
            "success_definition": {
                "position_tolerance_m": cfg.position_tolerance_m,
                "angle_tolerance_rad": cfg.angle_tolerance_rad,
                "stable_hold_s": cfg.stable_hold_s,
            },
        }

    def headline(self, s: dict[str, Any]) -> str:
        parts = []
        for t in s["targets"]:
            e, st = t["final_error_m"], t["stabilise_s"]
            parts.append(
                f"x_T {t['x_T']:+.1f}: error {'n/a' if e is None else f'{e:.3f}'} m, "
                f"stable {'never' if st is None else f'{st:.2f} s'}"
            )
        return (
            f"{s['experiment']}: {s['trials']} trials; "
            + "; ".join(parts)
            + f"; {s['sim_time_s']:.0f} s simulated in {s['wall_time_s']:.1f} s wall "
            f"({s['sim_seconds_per_wall_second']:.0f}x real time)"
        )

    def figures(self, prog: Progress, summary: dict[str, Any], run_dir: Path) -> None:
        from mflc import plots

        cfg = self.cfg
        (run_dir / "greedy_traces.json").write_text(
            json.dumps({str(cfg.targets_m[t]): tr for t, tr in self.eval_traces.items()})
        )
        plots.lean_final_positions(
            prog.trials,
            cfg.targets_m,
            cfg.position_tolerance_m,
            run_dir / "final_positions.png",
            f"{cfg.name}: final cart position per trial",
        )
        plots.lean_traces(
            {cfg.targets_m[t]: tr for t, tr in self.eval_traces.items()},
            run_dir,
            f"{cfg.name}: greedy operations after learning",
        )

    def ground_values(self, prog: Progress) -> dict[str, float]:
        return {"x_target": float(self.cfg.targets_m[self.current])}  # the target x_T of the knowledge in use, m

    def describe(self) -> str:
        c = self.cfg
        return (
            f"D2 lean, {len(c.targets_m)} targets x ({c.trials_per_target} + {c.eval_trials} greedy) trials "
            f"of {c.operation_time_s:g} s"
        )

    eval_keys = ("trials", "targets")

    def for_evaluation(self, n_trials: int) -> D2Lean:
        from dataclasses import replace

        d = D2Lean(replace(self.cfg, trials_per_target=0, eval_trials=n_trials), self.seed)
        d.q_acc, d.q_dec = self.q_acc.copy(), self.q_dec.copy()
        return d
