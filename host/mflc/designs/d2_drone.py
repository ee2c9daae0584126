"""D2 drone adapter (seed 3.3): rapid position control among obstacles by three knowledges, on the one loop.

The seed runs one simulation per target (six targets, the same start, four cylindrical obstacles), each learning
Q_roll, Q_pitch, Q_yaw over s = (x, y, vx, vy) (Table 3.5) from zero knowledge with epsilon-greedy selection of
each angle, renewed every second; here the targets run one after the other in one session (trial k belongs to
target ``k // (episodes_per_target + eval_episodes)``), each with its own three knowledges, followed by
``eval_episodes`` greedy episodes without learning that give fig. 3.18-3.19 and the ``targets`` figures.

The firmware (firmware/app/design_d2_drone.c) recognises, selects and flies (PD within ``capture_m`` of the
target); it sends three EXPERIENCE records per decision (one per knowledge, same state and next state, each its own
action). The host turns each into eq. 3.5's reward and eq. 3.3-3.4's update (mflc.learning.d2_drone), -2 when
the step ended on an obstacle or out of range (the rig judges both from the MAVLink telemetry). A learning
episode ends at the capture (the learned trajectory is over: the PD's hold teaches the knowledges nothing), on a
collision, out of range, or after ``episode_time_s``; a greedy episode always flies the whole ``episode_time_s``,
so the hold within ``hold_tolerance_m`` is seen.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from mflc.designs.base import DRONE_VIEW, Design, Progress, TableSpec, TrialPlan
from mflc.errors import ConfigError
from mflc.learning import experiment as X
from mflc.learning.d2_drone import D2DroneConfig, check_geometry, clearance_m, q_update, reward, settle_from, settles
from mflc.learning.recognition import ORDER_CENTRE_OUT, disc_hash
from mflc.protocol import messages as M
from mflc.rig import Tick

__all__ = ["D2Drone", "parse_d2_drone"]

FRAC_BITS = 12
#: the vehicle's body circle (Table 3.4: half its 0.53 m length), as hil_sim.plants.quadrotor's default
BODY_RADIUS_M = 0.265
_PD = int(M.ActDroneFlags.PD)
_DECISION = int(M.ActDroneFlags.DECISION)
_SUCCESS = int(M.ExperienceEvents.SUCCESS)


def _pos(v: float) -> bool:
    return v > 0


def _nonneg(v: float) -> bool:
    return v >= 0


_SCHEMA: X.Schema = [
    ("experiment.name", "name", "str", None, ""),
    ("experiment.seed", "seed", "int", _nonneg, "must be >= 0"),
    ("recognition.x_axis", "x_axis", "axis", None, ""),
    ("recognition.y_axis", "y_axis", "axis", None, ""),
    ("recognition.v_axis", "v_axis", "axis", None, ""),
    ("recognition.angle_axis", "angle_axis", "axis", None, ""),
    ("learning.alpha", "alpha", "num", lambda v: 0 < v <= 1, "must be in (0, 1]"),
    ("learning.gamma", "gamma", "num", lambda v: 0 <= v < 1, "must be in [0, 1)"),
    ("learning.initial_q", "initial_q", "num", lambda v: -8 <= v < 8, "must be in [-8, 8) (Q3.12)"),
    ("rewards.failure", "reward_fail", "num", None, ""),
    ("rewards.timeout", "reward_timeout", "num", None, ""),
    ("rewards.min_distance_m", "min_distance_m", "num", _pos, "must be > 0"),
    ("decision.policy", "policy", "str:epsilon|roulette|greedy", None, ""),
    ("decision.epsilon", "epsilon", "num", lambda v: 0 <= v <= 1, "must be in [0, 1]"),
    ("decision.eval_policy", "eval_policy", "str:greedy|epsilon|roulette", None, ""),
    ("decision.renew_s", "renew_s", "num", _pos, "must be > 0"),
    ("schedule.episodes_per_target", "episodes_per_target", "int", _nonneg, "must be >= 0"),
    ("schedule.eval_episodes", "eval_episodes", "int", _nonneg, "must be >= 0"),
    ("schedule.settle_episodes", "settle_episodes", "int", _nonneg, "must be >= 0"),
    ("schedule.probe_every", "probe_every", "int", _nonneg, "must be >= 0"),
    ("schedule.episode_time_s", "episode_time_s", "num", _pos, "must be > 0"),
    ("schedule.end_at_capture", "end_at_capture", "bool", None, ""),
    ("arena.start", "start", "pair_any", None, ""),
    ("arena.altitude_m", "altitude_m", "num", _pos, "must be > 0"),
    ("arena.bounds_m", "bounds_m", "num", _pos, "must be > 0"),
    ("arena.obstacles", "obstacles", "points3", None, ""),
    ("arena.targets", "targets", "points2", None, ""),
    ("control.capture_m", "capture_m", "num", _pos, "must be > 0"),
    ("control.hold_tolerance_m", "hold_tolerance_m", "num", _pos, "must be > 0"),
    ("control.pd_kp_rad_per_m", "pd_kp", "num", _nonneg, "must be >= 0"),
    ("control.pd_kd_rad_s_per_m", "pd_kd", "num", _nonneg, "must be >= 0"),
    ("control.max_angle_rad", "max_angle_rad", "num", lambda v: 0 < v <= 1.5, "must be in (0, 1.5]"),
    ("control.yaw_hold_rad", "yaw_hold_rad", "num", None, ""),
    ("control.pd_latch", "pd_latch", "bool", None, ""),
    ("control.thrust", "thrust", "num", lambda v: 0 < v < 1, "must be in (0, 1)"),
    ("mavlink.transport", "transport", "str:inproc|udp", None, ""),
    ("mavlink.out", "mavlink_out", "str", None, ""),
]
#: where the vehicle streams MAVLink for a ground station when the file does not say (QGroundControl's port)
_OPTIONAL = {"mavlink.out": "udpout:127.0.0.1:14550", "schedule.settle_episodes": 0, "schedule.probe_every": 0}


def parse_d2_drone(doc: dict[str, Any], where: str = "<experiment>") -> D2DroneConfig:
    """Validates a D2_DRONE experiment document; ConfigError names the offending key."""
    if X.design_of(doc, where) != "D2_DRONE":
        raise ConfigError(f'{where}: experiment.design: must be "D2_DRONE"')
    start = doc.get("arena", {}).get("start")
    if not (isinstance(start, list) and len(start) == 2 and all(isinstance(v, (int, float)) for v in start)):
        raise ConfigError(f"{where}: arena.start: must be [x, y] in m, got {start!r}")
    schema = [s for s in _SCHEMA if s[0] != "arena.start"]
    doc_wo = json.loads(json.dumps(doc))
    del doc_wo["arena"]["start"]
    v = X.parse_with(doc_wo, schema, where, optional=_OPTIONAL)
    v["start"] = (float(start[0]), float(start[1]))
    v["plant_overrides"] = dict(doc.get("plant", {}))
    v["sensors"] = dict(doc.get("sensors", {}))
    cfg = D2DroneConfig(**v)
    if cfg.episodes_per_target + cfg.eval_episodes == 0:
        raise ConfigError(f"{where}: schedule.episodes_per_target: no episodes to run")
    if cfg.n_states > 0xFFFFFFFF or cfg.angle.n > 16:
        raise ConfigError(f"{where}: recognition: {cfg.angle.n} angles (at most 16) over {cfg.n_states} states")
    renew = cfg.renew_s / 0.01
    if abs(renew - round(renew)) > 1e-6:
        raise ConfigError(f"{where}: decision.renew_s: must be a whole number of 0.01 s ticks, got {cfg.renew_s}")
    if cfg.episode_time_s < cfg.renew_s:
        raise ConfigError(f"{where}: schedule.episode_time_s: shorter than one decision (decision.renew_s)")
    radius = float(cfg.plant_overrides.get("body_radius_m", BODY_RADIUS_M))
    check_geometry(cfg, where, radius)
    return cfg


class D2Drone(Design):
    """Q_roll, Q_pitch, Q_yaw over (x, y, vx, vy) (Table 3.5), eq. 3.3-3.5, three knowledges per target."""

    key: ClassVar[str] = "D2_DRONE"
    firmware_design: ClassVar[M.Design] = M.Design.D2_DRONE
    rig_kind: ClassVar[str] = "drone"
    ground_view = DRONE_VIEW
    realtime_capable: ClassVar[bool] = True  # `mflc eval --realtime`: the vehicle stepped on the wall clock

    def __init__(self, cfg: D2DroneConfig, seed: int | None = None) -> None:
        super().__init__(cfg, cfg.seed if seed is None else seed)
        self.n_states = cfg.n_states
        self.n_actions = cfg.angle.n
        self.q = np.full((len(cfg.targets), 3, self.n_states, self.n_actions), cfg.initial_q)
        self.per_target = cfg.episodes_per_target + cfg.eval_episodes
        self.n_op = int(round(cfg.episode_time_s / 0.01))
        self.current = 0
        self._settling = False
        self._deferred: list[tuple[int, int, int, float, int | None]] = []
        self.eval_traces: dict[int, list[tuple[float, ...]]] = {}
        self._hash = disc_hash(list(cfg.axes), [cfg.angle], ORDER_CENTRE_OUT)
        self.body_radius_m = float(cfg.plant_overrides.get("body_radius_m", BODY_RADIUS_M))

    # ------------------------------------------------------------------ knowledge and firmware
    @property
    def tables(self) -> list[TableSpec]:
        return [
            TableSpec(
                t, self.n_states, self.n_actions, self._hash, FRAC_BITS, sparse=True, default_value=self.cfg.initial_q
            )
            for t in range(3)
        ]

    def table(self, table_id: int) -> np.ndarray:
        return self.q[self.current, table_id]

    def knowledge(self) -> dict[str, np.ndarray]:
        return {"q": self.q}

    def load_knowledge(self, arrays: Mapping[str, np.ndarray]) -> None:
        a = np.array(arrays["q"], dtype=float)
        if a.shape != self.q.shape:
            raise ConfigError(f"knowledge q: shape {a.shape}, this experiment's is {self.q.shape}")
        self.q = a

    def resume(self, prog: Progress) -> None:
        self.current = min(prog.trial // self.per_target, len(self.cfg.targets) - 1)

    def rig_spec(self) -> dict[str, Any]:
        c = self.cfg
        return {
            "vehicle": dict(c.plant_overrides),
            "sensors": dict(c.sensors),
            "arena": {"bounds_m": c.bounds_m, "obstacles": [list(o) for o in c.obstacles]},
            "mavlink": {"transport": c.transport, "out": c.mavlink_out},
        }

    def firmware_params(self, rig: Any) -> dict[str, float]:
        c = self.cfg
        p: dict[str, float] = {"design": int(self.firmware_design)}
        for pre, ax in (("d2d_x", c.x_axis), ("d2d_y", c.y_axis), ("d2d_v", c.v_axis), ("d2d_a", c.angle_axis)):
            p[f"{pre}_min"], p[f"{pre}_max"], p[f"{pre}_step"] = (float(v) for v in ax)
        # NED plant: +pitch accelerates -x, +roll accelerates +y (hil_sim.plants.quadrotor); the firmware's PD is
        # out = kp (goal - pos) - kd v, so pitch takes the gains negated
        p["d2d_x_kp"], p["d2d_x_kd"] = -c.pd_kp, -c.pd_kd
        p["d2d_y_kp"], p["d2d_y_kd"] = c.pd_kp, c.pd_kd
        p["d2d_capture"] = c.capture_m
        p["d2d_renew"] = int(round(c.renew_s / 0.01))
        p["d2d_max_angle"] = c.max_angle_rad
        p["d2d_yaw_hold"] = c.yaw_hold_rad
        p["d2d_pd_latch"] = 1 if c.pd_latch else 0
        p["d2d_thrust"] = c.thrust
        return p

    # ------------------------------------------------------------------ schedule
    def total_trials(self) -> int | None:
        return self.per_target * len(self.cfg.targets)

    def _where(self, k: int) -> tuple[int, int]:
        return k // self.per_target, k % self.per_target

    @property
    def settle_from(self) -> int:
        """The episode (of a target's) from which the learning episodes choose with ``eval_policy``."""
        return settle_from(self.cfg, self.cfg.episodes_per_target)

    def settles(self, j: int) -> bool:
        """Whether a target's learning episode ``j`` is a settling episode: one of the last ``settle_episodes``,
        or a probe (every ``probe_every``-th before them)."""
        return settles(self.cfg, j, self.cfg.episodes_per_target)

    def next_trial(self, k: int, prog: Progress) -> int:
        """After a settling episode that reached the target the target's learning is over: its evaluation next."""
        t, j = self._where(k)
        last = prog.trials[-1] if prog.trials else None
        settled = last is not None and last["k"] == k and last["learning"] and last["reached"]
        if settled and self.settles(j):
            return t * self.per_target + self.cfg.episodes_per_target
        return k + 1

    def plan(self, k: int, prog: Progress) -> TrialPlan:
        c = self.cfg
        t, j = self._where(k)
        learning = j < c.episodes_per_target
        new_target = t != self.current
        self.current = t
        return TrialPlan(
            c.eval_policy if self.settles(j) or not learning else c.policy,
            c.epsilon,
            target=c.targets[t],
            learn=learning,
            reset_options={"position": list(c.start), "altitude_m": c.altitude_m},
            push_tables=new_target,
        )

    # ------------------------------------------------------------------ a trial
    def begin_trial(self, k: int, plan: TrialPlan, prog: Progress) -> None:
        self._k = k
        self._plan = plan
        self._ticks = 0
        self._trace: list[tuple[float, ...]] = []
        self._event: str | None = None
        self._captured_at: int | None = None
        self._path = 0.0
        self._clear = math.inf
        self._last_xy: tuple[float, float] | None = None
        self._decisions = 0
        self._reward = 0.0
        self._pending: dict[int, tuple[int, int, float]] = {}
        _, j = self._where(k)
        self._settling = plan.learn and self.settles(j)
        self._deferred = []
        self._t0 = prog.sim_time_s

    def on_tick(self, tick: Tick, prog: Progress) -> None:
        o = tick.obs
        x, y = float(o[0]), float(o[1])
        self._ticks += 1
        if self._last_xy is not None:
            self._path += math.hypot(x - self._last_xy[0], y - self._last_xy[1])
        self._last_xy = (x, y)
        self._clear = min(self._clear, clearance_m(self.cfg.obstacles, x, y, self.body_radius_m))
        flags = int(tick.act.flags)  # type: ignore[attr-defined]
        if flags & _DECISION:
            self._decisions += 1
        if flags & _PD and self._captured_at is None:
            self._captured_at = self._ticks
        if tick.event is not None and self._event is None:
            self._event = tick.event
        if not self._plan.learn:
            self._trace.append((self._ticks * 0.01, x, y, float(o[2]), float(o[6]), float(o[7]), float(o[8])))

    def host_ends_trial(self, prog: Progress) -> bool:
        return self._ticks >= self.n_op

    def is_terminal(self, e: M.ExperienceMsg) -> bool:
        if e.next_action != M.ACTION_TERMINAL:
            return False
        # the capture ends a learning episode (end_at_capture); a greedy one flies on to show the hold
        if e.events & _SUCCESS and not (self._plan.learn and self.cfg.end_at_capture):
            return False
        return e.table_id == 2  # the trial ends after the last of the three records

    def learn(self, e: M.ExperienceMsg, learn: bool) -> Iterable[tuple[int, int, int]]:
        """Eq. 3.3-3.5 for one record: its knowledge (table_id), its action, the shared reward; -2 when the step
        ended on an obstacle or out of range (the rig's event), the timeout reward at the episode's end."""
        r = M.D2DroneRaw.of(e.raw)
        terminal = e.next_action == M.ACTION_TERMINAL
        c = self.cfg
        if terminal and e.events & _SUCCESS:
            rew = reward(c, r.dist_prev, r.dist_now)
        elif terminal and (self._event is not None or e.events & int(M.ExperienceEvents.RANGE)):
            rew = c.reward_fail
        elif terminal:
            rew = c.reward_timeout
        else:
            rew = reward(c, r.dist_prev, r.dist_now)
        if e.table_id == 0:
            self._reward += rew
        if not learn:
            return ()
        step = (int(e.table_id), int(e.state), int(e.action), rew, None if terminal else int(e.next_state))
        if self._settling:
            # a settling episode flies the knowledge as it was: its steps are learned after it, in order, and
            # only when it did not reach the target (then the same updates as online; else none, and it settles)
            self._deferred.append(step)
            if not (terminal and e.table_id == 2):
                return ()
            todo, self._deferred = self._deferred, []
            if e.events & _SUCCESS and self._event is None:
                return ()
            for tid, s, a, rw, nxt in todo:
                q_update(c, self.q[self.current, tid], s, a, rw, nxt)
            self.push_pending = True  # a whole episode's updates at once: the loop pushes the tables
            return ()
        q_update(c, self.q[self.current, step[0]], step[1], step[2], rew, step[4])
        return ((step[0], step[1], step[2]),)

    def _outcome(self) -> dict[str, Any]:
        c = self.cfg
        tx, ty = c.targets[self.current]
        x, y = self._last_xy if self._last_xy is not None else c.start
        final = math.hypot(x - tx, y - ty)
        reached = self._captured_at is not None and self._event is None
        return {
            "reached": reached,
            "time_s": None if self._captured_at is None else self._captured_at * 0.01,
            "final_error_m": final,
            "collision": self._event == "collision",
            "out_of_range": self._event == "range",
            "held": reached and final <= c.hold_tolerance_m,
        }

    def end_trial(
        self, k: int, ended: M.ExperienceMsg | None, plan: TrialPlan, prog: Progress
    ) -> dict[str, Any] | None:
        c = self.cfg
        t, _ = self._where(k)
        out = self._outcome()
        tx, ty = c.targets[t]
        rec: dict[str, Any] = {
            "k": k,
            "target": t,
            "goal": [tx, ty],
            "policy": plan.policy,
            "learning": plan.learn,
            **out,
            "path_length_m": self._path,
            "straight_line_m": math.hypot(tx - c.start[0], ty - c.start[1]),
            "min_obstacle_clearance_m": self._clear,
            "decisions": self._decisions,
            "reward": self._reward,
            "duration_s": prog.sim_time_s - self._t0,
            "reason": self._event or ("capture" if ended is not None and ended.events & _SUCCESS else "time"),
        }
        return rec

    def trial_finished(self, record: dict[str, Any], prog: Progress) -> None:
        if not record["learning"]:
            self.eval_traces[record["target"]] = self._trace

    # ------------------------------------------------------------------ results
    def summarise(self, prog: Progress, wall_s: float, firmware: str) -> dict[str, Any]:
        c = self.cfg
        targets = []
        window = 50
        for t, (tx, ty) in enumerate(c.targets):
            trs = [r for r in prog.trials if r["target"] == t]
            learn = [r for r in trs if r["learning"]]
            ev = [r for r in trs if not r["learning"]]
            last = ev[-1] if ev else (trs[-1] if trs else None)
            wins = [learn[i : i + window] for i in range(0, len(learn), window)]
            entry: dict[str, Any] = {"goal": [tx, ty], "episodes": len(trs)}
            for key in (
                "reached",
                "held",
                "time_s",
                "path_length_m",
                "straight_line_m",
                "min_obstacle_clearance_m",
                "final_error_m",
            ):
                entry[key] = None if last is None else last[key]
            entry["collisions"] = 0 if last is None else int(last["collision"])
            entry["out_of_range"] = 0 if last is None else int(last["out_of_range"])
            entry["learning"] = {
                "window": window,
                "successes": [sum(r["reached"] for r in w) for w in wins],
                "collisions": [sum(r["collision"] for r in w) for w in wins],
                "out_of_range": [sum(r["out_of_range"] for r in w) for w in wins],
                "first_success_episode": next((i for i, r in enumerate(learn) if r["reached"]), None),
                "episodes": len(learn),
                # the settling episode whose greedy choice reached the target (the learning ended there), or None
                "settled_at_episode": next((i for i, r in enumerate(learn) if self.settles(i) and r["reached"]), None),
            }
            targets.append(entry)
        reached = [t for t in targets if t["reached"] and t["held"]]
        return {
            "experiment": c.name,
            "design": "D2_DRONE",
            "firmware": firmware,
            "seed": prog.seed,
            "trials": len(prog.trials),
            "targets": targets,
            "reached": len(reached),
            "collisions": sum(t["collisions"] for t in targets),
            "out_of_range": sum(t["out_of_range"] for t in targets),
            "sparse_fill": prog.extra.get("sparse_fill"),
            "sim_time_s": prog.sim_time_s,
            "ticks": prog.ticks,
            "updates": prog.updates,
            "wall_time_s": wall_s,
            "sim_seconds_per_wall_second": prog.sim_time_s / wall_s if wall_s > 0 else None,
            "obstacles": [list(o) for o in c.obstacles],
            "start": list(c.start),
            "success_definition": {
                "capture_m": c.capture_m,
                "hold_tolerance_m": c.hold_tolerance_m,
                "at": "the end of the greedy episode",
            },
        }

    def headline(self, s: dict[str, Any]) -> str:
        fill = s.get("sparse_fill") or {}
        fills = ", ".join(f"table {k}: {v['peak_records']}/{v['capacity']}" for k, v in fill.items())
        return (
            f"{s['experiment']}: {s['reached']}/{len(s['targets'])} targets reached and held, "
            f"{s['collisions']} collisions, {s['out_of_range']} out of range (greedy); {s['trials']} episodes, "
            f"{s['sim_time_s']:.0f} s simulated in {s['wall_time_s']:.1f} s wall "
            f"({s['sim_seconds_per_wall_second']:.0f}x real time); sparse fill (peak records/capacity) {fills}"
        )

    def figures(self, prog: Progress, summary: dict[str, Any], run_dir: Path) -> None:
        from mflc import plots

        c = self.cfg
        (run_dir / "greedy_traces.json").write_text(json.dumps({str(t): tr for t, tr in self.eval_traces.items()}))
        plots.drone_paths(
            self.eval_traces,
            c.targets,
            c.obstacles,
            c.start,
            c.bounds_m,
            c.capture_m,
            run_dir / "paths.png",
            f"{c.name}: greedy paths after learning (fig. 3.18)",
        )
        for t, tr in self.eval_traces.items():
            plots.drone_trace(
                tr, c.targets[t], run_dir / f"trace_target{t + 1}.png", f"{c.name}: target {t + 1} (fig. 3.19)"
            )
        plots.drone_windows(
            summary["targets"], run_dir / "windows.png", f"{c.name}: successes and collisions per window"
        )

    def describe(self) -> str:
        c = self.cfg
        return (
            f"D2 drone, {len(c.targets)} targets x ({c.episodes_per_target} + {c.eval_episodes} greedy) episodes "
            f"of {c.episode_time_s:g} s among {len(c.obstacles)} obstacles"
        )

    eval_keys = ("trials", "targets")

    def for_evaluation(self, n_trials: int) -> D2Drone:
        from dataclasses import replace

        d = D2Drone(replace(self.cfg, episodes_per_target=0, eval_episodes=n_trials), self.seed)
        d.q = self.q.copy()
        return d
