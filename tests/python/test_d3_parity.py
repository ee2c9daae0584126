"""Parity of the firmware's D3 design (firmware/app/design_d3.c, core/control_d3.c: the min-merge, the policy
on Q_All, the source agent K) with its float reference (host/mflc/learning/d3.py), decision for decision.

* Merge and selection on int16 tables full of ties: for every agent mask, policy and several MODE seeds, the
  action and the source agent the firmware reports are the reference's (the compound function's ties turning
  away from an obstacle on the right included; roulette with the firmware's roulette_floor).
* Learning: a short schedule of all three phases through the Trainer (tracker and filter in the loop); every
  decision the firmware took is replayed by the reference (its own tables, the same PCG32 draws from the
  trial's seed, the update of each record applied when the firmware applied it) and must be the same action
  from the same source agent; the firmware's tables read back at the end are the reference's, quantised.
"""

from __future__ import annotations

import numpy as np

from conftest import ROOT, build_dir, need
from mflc import designs
from mflc.designs.d3 import D3
from mflc.learning import d3 as L
from mflc.learning.policy import trial_seed
from mflc.learning.rules import quantise
from mflc.link.client import open_firmware
from mflc.protocol import messages as M

EXP = ROOT / "experiments" / "d3_compound_robot.toml"
POLICIES = {"greedy": M.Policy.GREEDY, "epsilon": M.Policy.EPSILON_GREEDY, "roulette": M.Policy.ROULETTE}
SHORT = ["schedule.goal_episodes=6", "schedule.obstacle_episodes=6", "schedule.eval_tours=2",
         "schedule.max_decisions=25"]


class Logged(D3):
    """The adapter, logging each trial's plan and every record it was given."""

    log: list

    def begin_trial(self, k, plan, prog):  # type: ignore[no-untyped-def]
        super().begin_trial(k, plan, prog)
        self.log.append(("trial", k, plan))

    def learn(self, e, learn):  # type: ignore[no-untyped-def]
        out = list(super().learn(e, learn))
        self.log.append(("record", e, learn, self._end, self._phase))
        return out


def _logged(overrides: list[str]) -> Logged:
    d = designs.load(EXP, overrides=overrides)
    lg = Logged(d.cfg, d.seed)
    lg.log = []
    return lg


def test_merge_and_selection_match_the_float_reference() -> None:
    need(build_dir("native") / "mflc_fw", "native firmware")
    from hil_sim.rigs import ROBOT
    from mflc.training import Trainer

    d = designs.load(EXP)
    fw = open_firmware(f"native:{build_dir('native') / 'mflc_fw'}")
    try:
        rig = ROBOT.open(fw, d.rig_spec(), seed=d.seed)
        tr = Trainer(d, fw, rig=rig)
        tr.configure_firmware()
        rng = np.random.default_rng(11)
        checked = flipped = 0
        for _ in range(4):
            # values on a coarse grid in [0, 1]: many ties within a row and between the agents
            d.q_goal[:] = rng.integers(0, 5, size=d.q_goal.shape) * 0.25
            d.q_obst[:] = rng.integers(0, 5, size=d.q_obst.shape) * 0.25
            tr.push_knowledge()
            for agents in (1, 2, 3):
                fw.set_params({"d3_agents": agents})
                for policy, eps in (("greedy", 0.0), ("epsilon", 0.5), ("epsilon", 1.0), ("roulette", 0.0)):
                    for seed in (1, 4242, 0xDEADBEEF):
                        fw.set_mode(M.Mode.LOCKSTEP, POLICIES[policy], epsilon=eps, seed=seed, wait=False)
                        rig.reset(seed=seed & 0xFFFF, options={"random_start": True})
                        fw.episode(1, 0, (0.0, 0.0))
                        rig.tick()
                        fw.episode(2, 0, (0.0, 0.0), wait=False)
                        e = next(x for x in rig.tick(apply=False).experiences if x.events & int(M.ExperienceEvents.END))
                        raw = M.D3RobotRaw.of(e.raw)
                        states = (raw.goal_state_prev, raw.obst_state_prev, raw.obst2_state_prev)
                        ref = L.Reference(d.cfg, d.q_goal, d.q_obst)
                        ref.start(seed, policy, eps, agents)
                        assert ref.decide_at(states) == (e.action, e.table_id), (agents, policy, eps, seed, states)
                        checked += 1
                        flipped += agents == 3 and L.obstacle_on_right(d.cfg, states[1])
        assert checked == 4 * 3 * 4 * 3
        assert flipped >= 6, f"only {flipped} compound decisions with the obstacle on the right (ties turned left)"
    finally:
        fw.close()


def test_learning_matches_the_float_reference_decision_for_decision() -> None:
    need(build_dir("native") / "mflc_fw", "native firmware")
    from mflc.training import Trainer

    d = _logged(SHORT)
    fw = open_firmware(f"native:{build_dir('native') / 'mflc_fw'}")
    try:
        tr = Trainer(d, fw)
        tr.configure_firmware()
        tr.run()
        fw_tables = [fw.pull_table(t.table_id, t.n_states, t.n_actions) for t in d.tables]
    finally:
        fw.close()

    cfg = d.cfg
    ref = L.Reference(cfg)
    pending = None
    decisions = sources = seconds = 0
    by_agent = [0, 0]

    def apply(p: tuple) -> None:
        e, learn, ended_by, phase = p
        r = M.D3RobotRaw.of(e.raw)
        u = L.record_update(cfg, agent=e.table_id, goal_dist_prev_m=r.goal_dist_prev, goal_dist_m=r.goal_dist,
                            obst_dist_m=r.obst_dist, raw_collision=bool(r.collision),
                            success=bool(e.events & int(M.ExperienceEvents.SUCCESS)),
                            terminal=bool(e.events & int(M.ExperienceEvents.END)), ended_by=ended_by, phase=phase,
                            next_state=e.next_state, obst_dist_prev_m=r.obst_dist_prev)
        if u is not None and learn:
            ref.learn(e.table_id, e.state, e.action, *u)

    for item in d.log:
        if item[0] == "trial":
            if pending is not None:
                apply(pending)
                pending = None
            _, k, plan = item
            ref.start(trial_seed(d.seed, k), plan.policy, plan.epsilon, int(plan.params["d3_agents"]))
            continue
        _, e, learn, ended_by, phase = item
        raw = M.D3RobotRaw.of(e.raw)
        # the record describes the decision taken before it: its states, action and source agent; that decision
        # saw the updates of every record up to the one before the previous
        got = ref.decide_at((raw.goal_state_prev, raw.obst_state_prev, raw.obst2_state_prev))
        seconds += raw.obst2_state_prev >= 0
        assert got == (e.action, e.table_id), f"decision {decisions}: reference {got}, firmware {(e.action, e.table_id)}"
        decisions += 1
        by_agent[e.table_id] += 1
        if pending is not None:
            apply(pending)
        pending = (e, learn, ended_by, phase)
        sources += 1
    if pending is not None:
        apply(pending)
    assert decisions > 200 and min(by_agent) > 20, (decisions, by_agent)  # both agents decided, many times
    assert seconds > 10, seconds  # and the compound function merged the obstacle agent at a second obstacle
    for n, t in enumerate(fw_tables):
        np.testing.assert_array_equal(t, quantise(ref.q[n], 12), err_msg=f"table {n}")
        np.testing.assert_array_equal(t, quantise(d.table(n), 12), err_msg=f"table {n} (the adapter's)")
    assert not np.array_equal(ref.q[0], L.initial_tables(cfg)[0])  # it learned something
