"""D3 adapter (seed chapter 4): the compound-function robot on the one loop, through the tracker and the filter.

Three phases (seed 4.5), one trial per episode, on the robot rig (hil_sim.rigs:ROBOT):

1. goal training: the goal attainment agent Q1(dG, A) alone (``d3_agents = 1``) on the field without its
   obstacles, epsilon-greedy, from a seeded random start to goal ``k mod n_goals``;
2. obstacle training: the obstacle avoidance agent Q2(dO, A) alone (``d3_agents = 2``) on the field with its
   obstacles, epsilon-greedy, from a seeded random free start (or the map's start), towards the same goals;
3. evaluation: the merger (``d3_agents = 3``, Q_All = min(Q1, Q2), eq. 4.7-4.9) in tours of the map's goals in
   order, each tour from the map's start and each goal's trial from where the previous one ended; only the
   source agent K of each executed action is updated (eq. 4.9); the last tour learns nothing and is the one
   results.json reports (``goals_reached``, ``collisions``, ``path_length_m``, ``min_clearance_m``).

A trial ends when the firmware reports the goal reached (EXPERIENCE SUCCESS: the tracked pose within
``d3_goal_radius`` at a decision), on a collision, when the robot leaves the field, or after
``max_decisions`` decisions. The firmware decides (recognition, merge, policy) from the filtered tracker pose;
the host rewards and updates (mflc.learning.d3) and sends Q_UPDATEs.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from mflc.designs.base import ROBOT_VIEW, Design, Progress, TableSpec, TrialPlan
from mflc.errors import ConfigError
from mflc.learning import d3 as L
from mflc.learning import experiment as X
from mflc.learning.recognition import disc_hash
from mflc.protocol import messages as M
from mflc.rig import Tick, rig_factory

__all__ = ["D3", "parse_d3"]

_SUCCESS = int(M.ExperienceEvents.SUCCESS)
_END = int(M.ExperienceEvents.END)
PHASES = ("goal", "obstacle", "eval")
AGENTS = {"goal": 1, "obstacle": 2, "eval": 3}


def _pos(v: float) -> bool:
    return v > 0


def _unit(v: float) -> bool:
    return 0 <= v <= 1


_SCHEMA: X.Schema = [
    ("experiment.name", "name", "str", None, ""),
    ("experiment.seed", "seed", "int", lambda v: v >= 0, "must be >= 0"),
    ("recognition.goal_axis", "goal_axis", "axis", None, ""),
    ("recognition.obstacle_axis", "obst_axis", "axis", None, ""),
    ("recognition.rotation_axis", "rot_axis", "axis", None, ""),
    ("recognition.travel_axis", "travel_axis", "axis", None, ""),
    ("recognition.state_dims", "state_dims", "int", lambda v: v in (1, 2), "must be 1 or 2"),
    ("recognition.obstacle_offset_m", "obstacle_offset_m", "num", lambda v: 0 <= v <= 2, "must be in [0, 2]"),
    ("recognition.field_edges", "field_edges", "bool", None, ""),
    ("recognition.obstacles", "obstacles", "int", lambda v: v in (1, 2), "must be 1 or 2"),
    ("learning.alpha", "alpha", "num", lambda v: 0 < v <= 1, "must be in (0, 1]"),
    ("learning.initial_q_goal", "initial_q_goal", "num", _unit, "must be in [0, 1]"),
    ("learning.initial_q_obstacle", "initial_q_obstacle", "num", _unit, "must be in [0, 1]"),
    ("rewards.goal_reached", "reward_goal_reached", "num", lambda v: -1 <= v <= 1, "must be in [-1, 1]"),
    ("rewards.collision", "reward_collision", "num", lambda v: -1 <= v <= 1, "must be in [-1, 1]"),
    ("rewards.safe_clearance_m", "safe_clearance_m", "num", _pos, "must be > 0"),
    ("rewards.contact_clearance_m", "contact_clearance_m", "num", lambda v: v >= 0, "must be >= 0"),
    ("success.goal_radius_m", "goal_radius_m", "num", _pos, "must be > 0"),
    ("decision.policy", "policy", "str:epsilon|roulette|greedy", None, ""),
    ("decision.epsilon_goal", "epsilon_goal", "num", _unit, "must be in [0, 1]"),
    ("decision.epsilon_obstacle", "epsilon_obstacle", "num", _unit, "must be in [0, 1]"),
    ("decision.eval_policy", "eval_policy", "str:greedy|epsilon|roulette", None, ""),
    ("decision.eval_epsilon", "eval_epsilon", "num", _unit, "must be in [0, 1]"),
    ("decision.eval_learns", "eval_learns", "bool", None, ""),
    ("schedule.goal_episodes", "goal_episodes", "int", lambda v: v >= 0, "must be >= 0"),
    ("schedule.obstacle_episodes", "obstacle_episodes", "int", lambda v: v >= 0, "must be >= 0"),
    ("schedule.eval_tours", "eval_tours", "int", lambda v: v >= 1, "must be >= 1"),
    ("schedule.max_decisions", "max_decisions", "int", lambda v: v >= 1, "must be >= 1"),
    ("schedule.obstacle_start", "obstacle_start", "str:near|random|map", None, ""),
    ("rewards.obstacle_reward", "obstacle_reward", "str:clearance|change", None, ""),
    ("learning.mirror", "mirror", "bool", None, ""),
]
RIG_KEYS = ("plant", "map", "tracker", "filter", "sensors")


def parse_d3(doc: dict[str, Any], where: str = "<experiment>") -> L.D3Config:
    """Validates a D3 experiment document; ConfigError names the offending key."""
    if X.design_of(doc, where) != "D3":
        raise ConfigError(f'{where}: experiment.design: must be "D3"')
    v = X.parse_with(doc, _SCHEMA, where, free=RIG_KEYS)
    v["map"] = dict(doc.get("map", {}))
    v["tracker"] = dict(doc.get("tracker", {}))
    v["filter"] = dict(doc.get("filter", {}))
    v["plant_overrides"] = dict(doc.get("plant", {}))
    cfg = L.D3Config(**v)
    if not cfg.contact_clearance_m < cfg.safe_clearance_m:
        raise ConfigError(f"{where}: rewards.contact_clearance_m: must be below rewards.safe_clearance_m")
    if cfg.n_actions > 64:
        raise ConfigError(f"{where}: recognition: {cfg.n_actions} actions exceed the firmware's 64")
    if cfg.travel_axis[0] < 0:
        raise ConfigError(f"{where}: recognition.travel_axis: travel distances must be >= 0")
    if not doc.get("map"):
        raise ConfigError(f"{where}: map: missing (the field: obstacles, goals, start; or generate = {{seed = N}})")
    return cfg


class D3(Design):
    """Goal attainment Q1 (table 0) and obstacle avoidance Q2 (table 1), merged by min (eq. 4.7-4.9)."""

    key: ClassVar[str] = "D3"
    firmware_design = M.Design.D3_ROBOT
    rig_kind: ClassVar[str] = "robot"
    ground_view = ROBOT_VIEW
    restarts_each_trial: ClassVar[bool] = True

    def __init__(self, cfg: L.D3Config, seed: int | None = None) -> None:
        super().__init__(cfg, cfg.seed if seed is None else seed)
        self.cfg: L.D3Config = cfg
        self.q_goal, self.q_obst = L.initial_tables(cfg)
        self.q_init = (self.q_goal.copy(), self.q_obst.copy())
        self._field: Any = None
        self.paths: dict[str, list[list[tuple[float, float]]]] = {p: [] for p in PHASES}
        self.final_tour: list[tuple[float, float, int]] = []  # (x, y, source agent) of the last tour
        self._last_pose: tuple[float, float, float] | None = None
        self.eval_only = False

    # ------------------------------------------------------------------ the map (from the rig factory)
    @property
    def field(self) -> Any:
        """The rig's field map (goals, obstacles, start), built by the rig factory from the experiment's spec."""
        if self._field is None:
            self._field = rig_factory(self.rig_kind).plant(self.rig_spec(), seed=self.seed).field
        return self._field

    @property
    def goals(self) -> tuple[tuple[float, float], ...]:
        return tuple(self.field.goals)

    def use_map(self, spec: Mapping[str, Any]) -> None:
        """Runs on another map (``mflc eval --map-seed``): a map table or ``{"generate": {...}}``."""
        from dataclasses import replace

        self.cfg = replace(self.cfg, map=dict(spec))
        self._field = None

    # ------------------------------------------------------------------ knowledge and firmware
    @property
    def tables(self) -> list[TableSpec]:
        cfg = self.cfg
        acts = [cfg.rot, cfg.travel]
        return [
            TableSpec(0, cfg.n_states(L.GOAL), cfg.n_actions, disc_hash([cfg.goal] * cfg.state_dims, acts)),
            TableSpec(1, cfg.n_states(L.OBSTACLE), cfg.n_actions, disc_hash([cfg.obst] * cfg.state_dims, acts)),
        ]

    def table(self, table_id: int) -> np.ndarray:
        return self.q_goal if table_id == 0 else self.q_obst

    def knowledge(self) -> dict[str, np.ndarray]:
        return {"q_goal": self.q_goal, "q_obstacle": self.q_obst}

    def load_knowledge(self, arrays: Mapping[str, np.ndarray]) -> None:
        for name, ref in (("q_goal", self.q_goal), ("q_obstacle", self.q_obst)):
            if name not in arrays:
                raise ConfigError(f"knowledge: no array {name!r} (a D3 knowledge has q_goal and q_obstacle)")
            a = np.array(arrays[name], dtype=float)
            if a.shape != ref.shape:
                raise ConfigError(f"knowledge {name}: shape {a.shape}, this experiment's is {ref.shape}")
        self.q_goal = np.array(arrays["q_goal"], dtype=float)
        self.q_obst = np.array(arrays["q_obstacle"], dtype=float)

    def rig_spec(self) -> dict[str, Any]:
        cfg = self.cfg
        spec: dict[str, Any] = {"plant": dict(cfg.plant_overrides), "map": dict(cfg.map)}
        if cfg.field_edges or cfg.obstacles != 1:
            spec["sensing"] = {"field_edges": cfg.field_edges, "obstacles": cfg.obstacles}
        if cfg.tracker:
            spec["tracker"] = dict(cfg.tracker)
            spec["filter"] = dict(cfg.filter)
        elif cfg.filter:
            spec["filter"] = dict(cfg.filter)  # refused by the rig: a filter needs a tracker
        return spec

    def firmware_params(self, rig: Any) -> dict[str, float]:
        cfg = self.cfg
        p: dict[str, float] = {"design": int(self.firmware_design)}
        for pre, ax in (
            ("d3_g", cfg.goal_axis),
            ("d3_o", cfg.obst_axis),
            ("d3_rot", cfg.rot_axis),
            ("d3_tr", cfg.travel_axis),
        ):
            p[f"{pre}_min"], p[f"{pre}_max"], p[f"{pre}_step"] = (float(v) for v in ax)
        p["d3_state_dims"] = cfg.state_dims
        p["d3_o_offset"] = cfg.obstacle_offset_m
        p["d3_goal_radius"] = cfg.goal_radius_m
        p["d3_agents"] = 3
        return p

    # ------------------------------------------------------------------ schedule
    def _counts(self) -> tuple[int, int, int]:
        c = self.cfg
        if self.eval_only:
            return 0, 0, c.eval_tours * len(self.goals)
        return c.goal_episodes, c.obstacle_episodes, c.eval_tours * len(self.goals)

    def total_trials(self) -> int | None:
        return sum(self._counts())

    def phase(self, k: int) -> tuple[str, int]:
        """(phase, index of the trial within it)."""
        n1, n2, _ = self._counts()
        if k < n1:
            return "goal", k
        if k < n1 + n2:
            return "obstacle", k - n1
        return "eval", k - n1 - n2

    def plan(self, k: int, prog: Progress) -> TrialPlan:
        cfg = self.cfg
        ph, j = self.phase(k)
        n_goals = len(self.goals)
        goal = self.goals[j % n_goals]
        opts: dict[str, Any] = {"goal": list(goal)}
        if ph == "goal":
            opts.update(obstacles=False, random_start=True)
            return TrialPlan(
                cfg.policy,
                cfg.epsilon_goal,
                target=goal,
                learn=True,
                reset_options=opts,
                params={"d3_agents": AGENTS[ph]},
            )
        if ph == "obstacle":
            if cfg.obstacle_start in ("random", "near"):
                opts["random_start"] = True
            if cfg.obstacle_start == "near":  # within the obstacle agent's range of an obstacle
                opts["near_obstacle_m"] = max(abs(cfg.obst_axis[0]), abs(cfg.obst_axis[1]))
            return TrialPlan(
                cfg.policy,
                cfg.epsilon_obstacle,
                target=goal,
                learn=True,
                reset_options=opts,
                params={"d3_agents": AGENTS[ph]},
            )
        tour, g = divmod(j, n_goals)
        if g > 0 and self._last_pose is not None:
            opts["pose"] = list(self._last_pose)  # the tour goes on from where the previous goal's trial ended
        last_tour = tour == cfg.eval_tours - 1
        return TrialPlan(
            cfg.eval_policy,
            cfg.eval_epsilon,
            target=goal,
            learn=cfg.eval_learns and not last_tour,
            reset_options=opts,
            params={"d3_agents": AGENTS[ph]},
        )

    # ------------------------------------------------------------------ a trial
    def begin_trial(self, k: int, plan: TrialPlan, prog: Progress) -> None:
        self._k = k
        self._plan = plan
        self._phase, self._j = self.phase(k)
        self._decisions = 0
        self._reached = False
        self._collided = False
        self._touching = False
        self._contacts = 0
        self._end: str | None = None
        self._rewards = [0.0, 0.0]
        self._sources = [0, 0]
        self._path: list[tuple[float, float]] = []
        self._segment_start = 0
        self._sources_along: list[tuple[int, int]] = []  # (path index where the action ended, its source agent)
        self._t0 = prog.sim_time_s
        self._q_before = (self.q_goal.copy(), self.q_obst.copy())
        self._min_clear = math.inf

    def on_tick(self, tick: Tick, prog: Progress) -> None:
        x, y, h = tick.obs[0], tick.obs[1], tick.obs[2]
        self._path.append((x, y))
        self._last_pose = (x, y, h)
        if self._phase != "goal":
            self._min_clear = min(self._min_clear, self._clearance(x, y))
        hit = tick.event == "collision"
        if hit and not self._touching:
            self._contacts += 1  # a new contact (the robot stays stopped against the obstacle until it turns away)
        self._touching = hit
        if hit:
            self._collided = True

    def _clearance(self, x: float, y: float) -> float:
        body = 0.19
        best = math.inf
        for o in self.field.obstacles:
            best = min(best, math.hypot(x - o.x_m, y - o.y_m) - o.r_m - body)
        return best

    def host_ends_trial(self, prog: Progress) -> bool:
        if self._end is None:
            # training ends an episode on a collision; the evaluation counts it and goes on (the seed's robot
            # drives on through the goals)
            if self._collided and self._phase != "eval":
                self._end = "collision"
            elif self._reached:
                self._end = "goal"
            elif self._decisions >= self.cfg.max_decisions:
                self._end = "decisions"
        return self._end is not None

    def learn(self, e: M.ExperienceMsg, learn: bool) -> Iterable[tuple[int, int, int]]:
        """The source agent's reward (mflc.learning.d3) and eq. 4.1/4.3 for one record (table_id = K)."""
        r = M.D3RobotRaw.of(e.raw)
        terminal = bool(e.events & _END)
        k = int(e.table_id)
        if not terminal:
            self._decisions += 1
            self._sources_along.append((len(self._path), k))
        if e.events & _SUCCESS:
            self._reached = True
        u = L.record_update(
            self.cfg,
            agent=k,
            goal_dist_prev_m=r.goal_dist_prev,
            goal_dist_m=r.goal_dist,
            obst_dist_m=r.obst_dist,
            raw_collision=bool(r.collision),
            success=bool(e.events & _SUCCESS),
            terminal=terminal,
            ended_by=self._end,
            phase=self._phase,
            next_state=int(e.next_state),
            obst_dist_prev_m=r.obst_dist_prev,
        )
        if u is None:
            return ()
        reward, s_next = u
        self._rewards[k] += reward
        self._sources[k] += 1
        if not learn or k > 1:
            return ()
        done = L.updates(self.cfg, k, self.table(k), int(e.state), int(e.action), reward, s_next)
        return tuple((k, s, a) for s, a in done)

    def end_trial(
        self, k: int, ended: M.ExperienceMsg | None, plan: TrialPlan, prog: Progress
    ) -> dict[str, Any] | None:
        path = self._path
        length = float(sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(path, path[1:], strict=False)))
        dq = [
            float(np.abs(self.q_goal - self._q_before[0]).sum()),
            float(np.abs(self.q_obst - self._q_before[1]).sum()),
        ]
        reason = self._end or ("field" if ended is None or not self._reached else "goal")
        rec = {
            "k": k,
            "phase": self._phase,
            "index": self._j,
            "goal": self._j % len(self.goals),
            "policy": plan.policy,
            "learning": plan.learn,
            "reached": self._reached,
            "collided": self._collided,
            "collisions": self._contacts,
            "reason": reason,
            "decisions": self._decisions,
            "duration_s": prog.sim_time_s - self._t0,
            "path_length_m": length,
            "min_clearance_m": None if math.isinf(self._min_clear) else self._min_clear,
            "reward_goal": self._rewards[0],
            "reward_obstacle": self._rewards[1],
            "decisions_goal_agent": self._sources[0],
            "decisions_obstacle_agent": self._sources[1],
            "q_change_goal": dq[0],
            "q_change_obstacle": dq[1],
        }
        return rec

    def trial_finished(self, record: dict[str, Any], prog: Progress) -> None:
        ph = record["phase"]
        step = max(1, len(self._path) // 400)
        pts = self._path[::step] + self._path[-1:]
        if ph != "eval":
            if (
                record["index"] % max(1, (self.cfg.goal_episodes if ph == "goal" else self.cfg.obstacle_episodes) // 10)
                == 0
            ):
                self.paths[ph].append([(round(x, 3), round(y, 3)) for x, y in pts])
            return
        tour = record["index"] // len(self.goals)
        if tour == self.cfg.eval_tours - 1:
            src = self._sources_along
            j = 0
            for i, (x, y) in enumerate(self._path):
                while j < len(src) and src[j][0] <= i:
                    j += 1
                # the source of the action being executed at path point i is that of the next record
                kk = src[j][1] if j < len(src) else (src[-1][1] if src else 0)
                if i % step == 0:
                    self.final_tour.append((round(x, 3), round(y, 3), kk))

    # ------------------------------------------------------------------ results
    def _map_dict(self) -> dict[str, Any]:
        f = self.field
        return {
            "bounds_m": list(f.bounds_m),
            "obstacles": [[o.x_m, o.y_m, o.r_m] for o in f.obstacles],
            "goals": [list(g) for g in f.goals],
            "start_pose": list(f.start_pose),
        }

    def summarise(self, prog: Progress, wall_s: float, firmware: str) -> dict[str, Any]:
        cfg = self.cfg
        n_goals = len(self.goals)
        ev = [r for r in prog.trials if r["phase"] == "eval"]
        last = ev[-n_goals:] if len(ev) >= n_goals else ev
        phases = {}
        for ph in PHASES:
            trs = [r for r in prog.trials if r["phase"] == ph]
            tail = trs[-max(1, len(trs) // 5) :] if trs else []
            phases[ph] = {
                "trials": len(trs),
                "reached": sum(r["reached"] for r in trs),
                "collisions": sum(r["collided"] for r in trs),
                "reached_rate_last_fifth": float(np.mean([r["reached"] for r in tail])) if tail else None,
                "collision_rate_last_fifth": float(np.mean([r["collided"] for r in tail])) if tail else None,
            }
        clear = [r["min_clearance_m"] for r in last if r["min_clearance_m"] is not None]
        return {
            "experiment": cfg.name,
            "design": "D3",
            "firmware": firmware,
            "seed": prog.seed,
            "map": self._map_dict(),
            "goals": n_goals,
            "goals_reached": sum(r["reached"] for r in last),
            "collisions": sum(r["collisions"] for r in last),
            "path_length_m": float(sum(r["path_length_m"] for r in last)),
            "min_clearance_m": min(clear) if clear else None,
            "final_tour": [
                {
                    "goal": r["goal"],
                    "reached": r["reached"],
                    "reason": r["reason"],
                    "decisions": r["decisions"],
                    "goal_agent": r["decisions_goal_agent"],
                    "obstacle_agent": r["decisions_obstacle_agent"],
                }
                for r in last
            ],
            "phases": phases,
            "trials": len(prog.trials),
            "sim_time_s": prog.sim_time_s,
            "ticks": prog.ticks,
            "updates": prog.updates,
            "watchdog_ends": prog.watchdog_ends,
            "wall_time_s": wall_s,
            "sim_seconds_per_wall_second": prog.sim_time_s / wall_s if wall_s > 0 else None,
        }

    def headline(self, s: dict[str, Any]) -> str:
        mc = s["min_clearance_m"]
        clear = "n/a" if mc is None else f"{mc:.2f} m"
        return (
            f"{s['experiment']}: {s['trials']} trials; final tour {s['goals_reached']} of {s['goals']} goals, "
            f"{s['collisions']} collisions, path {s['path_length_m']:.1f} m, min clearance {clear}; "
            f"{s['sim_time_s']:.0f} s simulated in {s['wall_time_s']:.1f} s wall "
            f"({s['sim_seconds_per_wall_second']:.0f}x real time)"
        )

    def figures(self, prog: Progress, summary: dict[str, Any], run_dir: Path) -> None:
        from mflc import plots

        (run_dir / "paths.json").write_text(
            json.dumps({"map": self._map_dict(), "training": self.paths, "final_tour": self.final_tour})
        )
        m = self._map_dict()
        plots.robot_paths(
            m,
            self.paths["goal"],
            run_dir / "goal_training_paths.png",
            f"{self.name}: goal training paths (fig. 4.8)",
            obstacles=False,
        )
        plots.robot_paths(
            m,
            self.paths["obstacle"],
            run_dir / "obstacle_training_paths.png",
            f"{self.name}: obstacle training paths (fig. 4.10)",
        )
        plots.robot_tour(
            m,
            self.final_tour,
            run_dir / "evaluation_path.png",
            f"{self.name}: evaluation path through the goals, by source agent (fig. 4.12a)",
        )
        plots.robot_rewards(
            prog.trials,
            run_dir / "accumulated_reward.png",
            f"{self.name}: accumulated reward per agent (figs. 4.9, 4.11, 4.12b-c)",
        )
        plots.robot_q_change(prog.trials, run_dir / "value_change.png", f"{self.name}: value-function change per agent")

    def describe(self) -> str:
        c = self.cfg
        return (
            f"D3 compound function, {c.goal_episodes} goal + {c.obstacle_episodes} obstacle episodes, "
            f"{c.eval_tours} evaluation tours"
        )

    eval_keys = ("goals", "goals_reached", "collisions", "path_length_m", "min_clearance_m", "final_tour")

    def for_evaluation(self, n_trials: int) -> D3:
        """The knowledge on the merger alone: ``n_trials`` tours of the goals, the last greedy without learning
        (the others learn only if the file's evaluation does)."""
        from dataclasses import replace

        d = D3(replace(self.cfg, eval_tours=max(1, n_trials)), self.seed)
        d.eval_only = True
        d.q_goal, d.q_obst = self.q_goal.copy(), self.q_obst.copy()
        d._field = self._field
        return d
