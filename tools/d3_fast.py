#!/usr/bin/env python3
"""A fast, decision-level stand-in of the chapter-4 run for method studies (not the judged pipeline).

It runs the D3 schedule (goal training, obstacle training, evaluation tours) and then one greedy tour on
generated maps with the host's own rules (mflc.learning.d3: recognition, rewards, record_update, the update,
the firmware's int16 merge and policy through ``Reference``) on the plant's own action executor
(``MobileRobot.execute``: the same turn-then-drive profile and collision model), but on the *true* pose: no
firmware, no tracker, no filter, and its own random draws. So its figures are not the firmware's; they say
whether a change of the method helps, in seconds instead of a quarter of an hour. The judged figures are
``tools/d3_maps.py`` on a knowledge trained through the firmware.

Usage: tools/d3_fast.py [--set KEY=VALUE ...] [--seeds 9001-9020] [--runs 1] [--out K.npz] [--knowledge K.npz] [-v]

``--runs N`` trains from the file's seed, seed + 1, ... (the spread between training seeds is large: 65-83 of 100
for one setting). The CI schedule (150 + 150 episodes, 3 tours) unless ``--set`` says otherwise. Study switches
that were measured and not kept (docs/STATUS.md): ``--obst-merged`` (the obstacle phase driven by the merger, Q2
learning every action), ``--ramp0`` (the clearance ramp from 0 instead of -1), ``--tiebreak`` (Q_All ties to the
larger sum of the agents' values).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "host"), str(ROOT)]

from mflc import designs  # noqa: E402
from mflc.learning import d3 as L  # noqa: E402
from hil_sim.maps import map_from_spec  # noqa: E402
from hil_sim.plants.robot import (FieldMap, MobileRobot, bearing_to, distance_to, nearest_obstacle,  # noqa: E402
                                  nearest_obstacles)


MERGED = False
WALLS = False


def seeds_of(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def frame(robot: MobileRobot, goal: tuple[float, float]) -> tuple[float, ...]:
    """(goal distance, bearing, nearest clearance, bearing, second clearance, bearing) as HIL_ROBOT carries them."""
    pose = robot.observation()
    obs = nearest_obstacles(pose, robot.field, robot.params.body_radius_m, edges=WALLS)
    near = [(min(max(o.clearance_m, 0.0), 30.0), o.bearing_rad) for o in obs[:2]] + [(30.0, 0.0)] * 2
    return distance_to(pose, goal), bearing_to(pose, goal), *near[0], *near[1]


def episode(cfg, ref: L.Reference, robot: MobileRobot, goal, phase: str, learn: bool, stats: dict) -> None:
    """One trial as the firmware and host run it (design_d3.c d3_tick / d3_experience, designs/d3.py)."""
    agents = {"goal": 1, "obstacle": 3 if MERGED else 2, "eval": 3}[phase]
    prev = None  # (states, action, source, goal_dist, obst_dist)
    decisions = 0
    collided_pending = False
    while True:
        gd, gb, oc, ob, oc2, ob2 = frame(robot, goal)
        s2 = L.second_obstacle_state(cfg, oc2, ob2)
        st = (*L.recognise(cfg, gd, gb, oc, ob), -1 if s2 is None else s2)
        success = gd <= cfg.goal_radius_m
        if prev is not None:
            decisions += 1
            u = L.record_update(cfg, agent=prev[2], goal_dist_prev_m=prev[3], goal_dist_m=gd, obst_dist_m=oc,
                                raw_collision=collided_pending, success=success, terminal=False, ended_by=None,
                                phase=phase, next_state=st[prev[2]], obst_dist_prev_m=prev[4])
            k = 1 if (phase == "obstacle" and MERGED) else prev[2]
            if k != prev[2]:
                u = L.record_update(cfg, agent=k, goal_dist_prev_m=prev[3], goal_dist_m=gd, obst_dist_m=oc,
                                    raw_collision=collided_pending, success=success, terminal=False, ended_by=None,
                                    phase=phase, next_state=st[k], obst_dist_prev_m=prev[4])
            if u is not None and learn and k <= 1:
                L.updates(cfg, k, ref.q[k], prev[0][k], prev[1], u[0], u[1])
            if success:
                stats["reached"] += 1
                return
            if decisions >= cfg.max_decisions:
                return
        act, src = ref.decide_at(st)
        rot, tr = cfg.action(act)
        _, _, out, _, info = robot.execute(rot, tr)
        hit = bool(info["collision"])
        stats["decisions"][src] += 1
        if hit:
            stats["collisions"] += 1
        if out or (hit and phase != "eval"):
            # terminal record: training ends on a collision (reward -1), leaving the field ends it too
            gd2, gb2, oc2, ob2, _, _ = frame(robot, goal)
            k = 1 if (phase == "obstacle" and MERGED) else src
            u = L.record_update(cfg, agent=k, goal_dist_prev_m=gd, goal_dist_m=gd2, obst_dist_m=oc2,
                                raw_collision=hit, success=False, terminal=True,
                                ended_by="collision" if hit else None, phase=phase, next_state=0,
                                obst_dist_prev_m=oc)
            if u is not None and learn and k <= 1:
                L.updates(cfg, k, ref.q[k], st[k], act, u[0], u[1])
            return
        collided_pending = hit
        prev = (st, act, src, gd, oc)


def train(cfg, seed: int) -> L.Reference:
    rng = np.random.default_rng([seed, 0xD3])
    full = map_from_spec(cfg.map)
    bare = FieldMap(bounds_m=full.bounds_m, obstacles=(), goals=full.goals, start_pose=full.start_pose,
                    goal_radius_m=full.goal_radius_m)
    ref = L.Reference(cfg)
    robot = MobileRobot(field_map=full, seed=int(rng.integers(1 << 30)))
    st = {"reached": 0, "collisions": 0, "decisions": [0, 0]}
    near = max(abs(cfg.obst_axis[0]), abs(cfg.obst_axis[1]))
    for k in range(cfg.goal_episodes):
        robot.field = bare
        robot.reset(options={"random_start": True})
        ref.start(int(rng.integers(1 << 31)), cfg.policy, cfg.epsilon_goal, 1)
        episode(cfg, ref, robot, full.goals[k % len(full.goals)], "goal", True, st)
    g = dict(st)
    st = {"reached": 0, "collisions": 0, "decisions": [0, 0]}
    robot.field = full
    for k in range(cfg.obstacle_episodes):
        if cfg.obstacle_start == "map":
            robot.reset()
        else:
            robot.reset(options={"random_start": True})
            if cfg.obstacle_start == "near":
                while nearest_obstacle(robot.pose, full).clearance_m > near:
                    robot.reset(options={"random_start": True})
        ref.start(int(rng.integers(1 << 31)), cfg.policy, cfg.epsilon_obstacle, 3 if MERGED else 2)
        episode(cfg, ref, robot, full.goals[k % len(full.goals)], "obstacle", True, st)
    o = dict(st)
    for t in range(cfg.eval_tours):
        tour(cfg, ref, full, learn=cfg.eval_learns and t < cfg.eval_tours - 1, seed=int(rng.integers(1 << 30)))
    print(f"  train: goal phase {g['reached']}/{cfg.goal_episodes} reached; obstacle phase {o['reached']} reached, "
          f"{o['collisions']} collisions", file=sys.stderr)
    return ref


def tour(cfg, ref: L.Reference, fmap: FieldMap, learn: bool, seed: int) -> dict:
    robot = MobileRobot(field_map=fmap, seed=seed)
    robot.reset()
    st = {"reached": 0, "collisions": 0, "decisions": [0, 0]}
    for goal in fmap.goals:
        ref.start(seed, cfg.eval_policy, cfg.eval_epsilon, 3)
        episode(cfg, ref, robot, goal, "eval", learn, st)
    return st


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--exp", default="d3_compound_robot")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--seeds", default="9001-9020")
    ap.add_argument("--runs", type=int, default=1, help="training seeds (the file's seed, +1, ...)")
    ap.add_argument("--knowledge", help="evaluate this knowledge instead of training")
    ap.add_argument("--out")
    ap.add_argument("-v", action="store_true")
    ap.add_argument("--obst-merged", action="store_true", help="study: obstacle phase driven by the merger, Q2 learns every action")
    ap.add_argument("--ramp0", action="store_true", help="study: the clearance ramp from 0 (not -1) to 1")
    ap.add_argument("--tiebreak", action="store_true", help="study: Q_All ties to the larger sum of the agents")
    a = ap.parse_args(argv)
    global MERGED, WALLS
    MERGED = a.obst_merged
    if a.ramp0:
        def obstacle_reward(cfg, clearance_m, collided, prev_clearance_m=None):  # noqa: ANN001, ANN202
            if collided:
                return cfg.reward_collision
            c0, c1 = cfg.contact_clearance_m, cfg.safe_clearance_m
            return float(np.clip((clearance_m - c0) / (c1 - c0), 0.0, 1.0))

        L.obstacle_reward = obstacle_reward
    if a.tiebreak:
        from mflc.learning import policy as P

        def decide(rows, agents, policy, epsilon, rng, roulette_floor=1, obstacle2_row=None,  # noqa: ANN001, ANN202
                   action_order=None):
            if action_order is not None:  # the policy sees the rows in this order (Reference.decide_at's tie rule)
                rows = [[r[i] for i in action_order] for r in rows]
                obstacle2_row = None if obstacle2_row is None else [obstacle2_row[i] for i in action_order]
                act, k = decide(rows, agents, policy, epsilon, rng, roulette_floor, obstacle2_row)
                return action_order[act], k
            if obstacle2_row is not None and agents == 3:
                rows = [rows[0], [min(int(a), int(b)) for a, b in zip(rows[1], obstacle2_row)]]
            ids = [n for n in range(len(rows)) if agents & (1 << n)]
            na = len(rows[ids[0]])
            key = [(min(int(rows[n][x]) for n in ids), sum(int(rows[n][x]) for n in ids)) for x in range(na)]
            k_of = [min(ids, key=lambda n: (int(rows[n][x]), n)) for x in range(na)]
            best = max(range(na), key=lambda x: (key[x], -x))
            if policy == "epsilon" and rng is not None:
                act, explored = P.epsilon_greedy(rng, [k[0] for k in key], epsilon)
                if not explored:
                    act = best
            else:
                act = best
            return act, k_of[act]

        L.decide = decide
    sets = ["schedule.goal_episodes=150", "schedule.obstacle_episodes=150", "schedule.eval_tours=3"] + a.set
    d = designs.load(designs.find_experiment(a.exp), overrides=sets)
    cfg = d.cfg
    WALLS = cfg.field_edges
    tot_g = tot_c = tot_n = 0
    for run in range(a.runs):
        t0 = time.perf_counter()
        if a.knowledge:
            with np.load(a.knowledge) as z:
                ref = L.Reference(cfg, z["q_goal"], z["q_obstacle"])
        else:
            ref = train(cfg, cfg.seed + run)
        if a.out:
            np.savez(a.out, q_goal=ref.q[0], q_obstacle=ref.q[1])
        own = tour(cfg, ref, map_from_spec(cfg.map), False, 1)
        got = coll = n = 0
        for s in seeds_of(a.seeds):
            r = tour(cfg, ref, map_from_spec({"generate": {"seed": s}}), False, s)
            got += r["reached"]
            coll += r["collisions"]
            n += 5
            if a.v:
                print(f"    map {s}: {r['reached']}/5, {r['collisions']} collisions", file=sys.stderr)
        print(f"run {run}: own map {own['reached']}/5 {own['collisions']} coll; maps {a.seeds}: {got}/{n} goals, "
              f"{coll} collisions ({time.perf_counter() - t0:.0f} s)")
        tot_g, tot_c, tot_n = tot_g + got, tot_c + coll, tot_n + n
    print(f"total: {tot_g}/{tot_n} goals, {tot_c} collisions over {a.runs} run(s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
