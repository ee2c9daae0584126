"""D3 (seed chapter 4): the compound function's rules in float, and a reference that decides as the firmware does.

Two learning agents share the action set A = rotation x travel (Table 4.2): the goal attainment agent
Q1(dG, A) (table 0) and the obstacle avoidance agent Q2(dO, A) (table 1). Each is updated by eq. 4.1-4.4
with the adaptive discount of eq. 4.5-4.6 (gamma_n = 1 - Q_n(S, A)), values kept in [0, 1]
(:func:`mflc.learning.rules.learning_agent_update`). The merger (eq. 4.7-4.9) takes Q_All(A) = min_n Q_n(s_n, A)
with K(A) the source agent; the firmware applies its policy to Q_All and only agent K of the executed action
learns from it.

Rewards (the seed's figs. 4.3-4.4 are lost; ASSUMPTIONS.md "D3 rewards"):

* goal agent: ``(d_prev - d_now) / travel_max`` clipped to [-1, 1] (closer: positive, further: negative), 1 when
  the goal is reached;
* obstacle agent: the clearance after the action on a ramp, ``-1`` at ``contact_clearance_m`` to ``+1`` at ``safe_clearance_m``
  and beyond (further from the obstacle: higher), ``-1`` on a collision. Far from every obstacle each action
  earns 1, so Q2 tends to 1 there and the min-merge leaves the decision to the goal agent; near one the actions
  that close in fall towards 0 and win the min.

:func:`decide` is the firmware's decision (firmware/app/design_d3.c: recognition, d3_merge over the agents of
``d3_agents``, the policy on the int16 Q_All row with the firmware's PCG32 draws, mflc.learning.policy);
:class:`Reference` replays a run's records with it, decision for decision (tests/python/test_d3_parity.py).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mflc.learning import policy as P
from mflc.learning.recognition import Axis, q16_raw
from mflc.learning.rules import learning_agent_update, quantise
from mflc.protocol.messages import PARAMS

__all__ = [
    "D3Config",
    "GOAL",
    "OBSTACLE",
    "decide",
    "goal_reward",
    "obstacle_on_right",
    "obstacle_reward",
    "recognise",
    "state_of",
    "Reference",
]

GOAL, OBSTACLE = 0, 1
FRAC_BITS = 12


@dataclass(frozen=True)
class D3Config:
    """A validated D3 experiment (mflc.designs.d3.parse_d3)."""

    name: str
    seed: int
    goal_axis: tuple[float, float, float]
    obst_axis: tuple[float, float, float]
    rot_axis: tuple[float, float, float]
    travel_axis: tuple[float, float, float]
    state_dims: int
    alpha: float
    initial_q_goal: float
    initial_q_obstacle: float
    reward_goal_reached: float
    reward_collision: float
    safe_clearance_m: float
    contact_clearance_m: float
    goal_radius_m: float
    policy: str
    epsilon_goal: float
    epsilon_obstacle: float
    eval_policy: str
    eval_epsilon: float
    eval_learns: bool
    goal_episodes: int
    obstacle_episodes: int
    eval_tours: int
    max_decisions: int
    obstacle_start: str
    obstacle_reward: str = "clearance"
    mirror: bool = False
    obstacle_offset_m: float = 0.0
    field_edges: bool = False
    obstacles: int = 1
    map: dict[str, Any] = field(default_factory=dict)
    tracker: dict[str, Any] = field(default_factory=dict)
    filter: dict[str, Any] = field(default_factory=dict)
    plant_overrides: dict[str, Any] = field(default_factory=dict)

    @property
    def goal(self) -> Axis:
        return Axis(*self.goal_axis)

    @property
    def obst(self) -> Axis:
        return Axis(*self.obst_axis)

    @property
    def rot(self) -> Axis:
        return Axis(*self.rot_axis)

    @property
    def travel(self) -> Axis:
        return Axis(*self.travel_axis)

    @property
    def n_actions(self) -> int:
        return self.rot.n * self.travel.n

    def n_states(self, agent: int) -> int:
        ax = self.goal if agent == GOAL else self.obst
        return ax.n**self.state_dims

    def action(self, a: int) -> tuple[float, float]:
        """(rotation rad, travel m) of action a (rotation major, as the firmware)."""
        nt = self.travel.n
        return self.rot.value(a // nt), self.travel.value(a % nt)


# ---------------------------------------------------------------------- recognition


def state_of(axis: Axis, dims: int, dist_m: float, bearing_rad: float) -> int:
    """An agent's state of a distance and bearing (design_d3.c d3_states, in float): dims 1 the signed
    distance (+ on the left); dims 2 the offset in the robot frame (forward, left), s = i_fwd * n + i_left."""
    if dims == 1:
        return axis.index(dist_m if bearing_rad >= 0 else -dist_m)
    return axis.index(dist_m * math.cos(bearing_rad)) * axis.n + axis.index(dist_m * math.sin(bearing_rad))


def second_obstacle_state(cfg: D3Config, obst2_dist_m: float, obst2_bearing_rad: float) -> int | None:
    """The obstacle agent's state at the second-nearest obstacle (design_d3.c d3_states' st[2]), or None when it is
    beyond the obstacle axis (its clearance plus the offset above the axis' maximum) or ``recognition.obstacles``
    is 1. The compound function merges the agent's row there too (:func:`decide`)."""
    dist = obst2_dist_m + cfg.obstacle_offset_m
    if cfg.obstacles < 2 or dist > cfg.obst_axis[1]:
        return None
    return state_of(cfg.obst, cfg.state_dims, dist, obst2_bearing_rad)


def recognise(
    cfg: D3Config, goal_dist_m: float, goal_bearing_rad: float, obst_dist_m: float, obst_bearing_rad: float
) -> tuple[int, int]:
    """(goal state, obstacle state) of one HIL_ROBOT frame's SI values (the obstacle's clearance plus
    ``recognition.obstacle_offset_m``, the firmware's d3_o_offset)."""
    return (
        state_of(cfg.goal, cfg.state_dims, goal_dist_m, goal_bearing_rad),
        state_of(cfg.obst, cfg.state_dims, obst_dist_m + cfg.obstacle_offset_m, obst_bearing_rad),
    )


# ---------------------------------------------------------------------- decision (eq. 4.7-4.9)


def decide(
    rows: Sequence[Sequence[int]],
    agents: int,
    policy: str,
    epsilon: float,
    rng: P.Pcg32 | None,
    roulette_floor: int = 1,
    obstacle2_row: Sequence[int] | None = None,
    action_order: Sequence[int] | None = None,
) -> tuple[int, int]:
    """(action, source agent K) as the firmware decides on int16 rows (row n: table n's row at its agent's
    state): Q_All = min over the agents of mask ``agents`` (ties to the lower table), the policy on Q_All.
    ``obstacle2_row``: the obstacle agent's row at the second obstacle, merged after the agent's own row when both
    agents are (the compound function; a tie goes to the goal agent, K is the obstacle agent either way).
    ``action_order``: the policy sees Q_All in this order (its entry i is action ``action_order[i]``, a
    permutation that is its own inverse); :meth:`Reference.decide_at` reverses the rotations when the compound
    function's nearest obstacle is on the right (:func:`obstacle_on_right`)."""
    ids = [n for n in range(len(rows)) if agents & (1 << n)]
    merged = [(rows[n], n) for n in ids]
    if obstacle2_row is not None and len(ids) == 2:
        merged.append((obstacle2_row, OBSTACLE))
    na = len(rows[ids[0]])
    q_all = []
    k_of = []
    for a in range(na):
        q, k = int(merged[0][0][a]), merged[0][1]
        for row, n in merged[1:]:
            if int(row[a]) < q:
                q, k = int(row[a]), n
        q_all.append(q)
        k_of.append(k)
    order = list(range(na)) if action_order is None else list(action_order)
    seen = [q_all[order[i]] for i in range(na)]
    if policy == "greedy" or rng is None:
        pick = P.greedy(seen)
    elif policy == "epsilon":
        pick, _ = P.epsilon_greedy(rng, seen, epsilon)
    else:
        pick = P.roulette(rng, seen, roulette_floor)
    act = order[pick]
    return act, k_of[act]


# ---------------------------------------------------------------------- rewards (figs. 4.3-4.4)


def goal_reward(cfg: D3Config, d_prev_m: float, d_now_m: float, reached: bool) -> float:
    """Goal attainment: closer is positive, further negative (per metre of the longest travel), reached = 1."""
    if reached:
        return cfg.reward_goal_reached
    return float(np.clip((d_prev_m - d_now_m) / cfg.travel_axis[1], -1.0, 1.0))


def obstacle_reward(cfg: D3Config, clearance_m: float, collided: bool, prev_clearance_m: float | None = None) -> float:
    """Obstacle avoidance; a collision gives ``reward_collision``. ``rewards.obstacle_reward``:

    * ``"clearance"``: the clearance after the action on a ramp, -1 at ``contact_clearance_m`` (and closer)
      rising to +1 at ``safe_clearance_m``;
    * ``"change"``: +1 at ``safe_clearance_m`` and beyond, closer than that the change of the clearance over the
      action per metre of the longest travel, clipped to [-1, 1] (further from the obstacle positive, closer
      negative: the goal agent's reward mirrored), so an action that leaves a close obstacle earns more than
      one that stays or closes in, however close the robot is.
    """
    if collided:
        return cfg.reward_collision
    c0, c1 = cfg.contact_clearance_m, cfg.safe_clearance_m
    if cfg.obstacle_reward == "change" and prev_clearance_m is not None:
        if clearance_m >= c1:
            return 1.0
        return float(np.clip((clearance_m - prev_clearance_m) / cfg.travel_axis[1], -1.0, 1.0))
    return float(np.clip(2.0 * (clearance_m - c0) / (c1 - c0) - 1.0, -1.0, 1.0))


def agent_reward(
    cfg: D3Config,
    agent: int,
    *,
    d_prev_m: float,
    d_now_m: float,
    reached: bool,
    clearance_m: float,
    collided: bool,
    prev_clearance_m: float | None = None,
) -> float:
    """The reward of the source agent of an executed action."""
    if agent == GOAL:
        return goal_reward(cfg, d_prev_m, d_now_m, reached)
    return obstacle_reward(cfg, clearance_m, collided, prev_clearance_m)


def record_update(
    cfg: D3Config,
    *,
    agent: int,
    goal_dist_prev_m: float,
    goal_dist_m: float,
    obst_dist_m: float,
    raw_collision: bool,
    success: bool,
    terminal: bool,
    ended_by: str | None,
    phase: str,
    next_state: int,
    obst_dist_prev_m: float | None = None,
) -> tuple[float, int | None] | None:
    """What one EXPERIENCE record teaches its source agent: ``(reward, next state or None if terminal)``, or None
    when it teaches nothing (the record that follows a goal reached or the decision limit: an action that has
    barely started). ``ended_by`` is why the host ended the trial ("goal", "collision", "decisions", None);
    training ends an episode on a collision, the evaluation goes on after one."""
    if terminal and ended_by in ("goal", "decisions"):
        return None
    collided = raw_collision or (terminal and ended_by == "collision")
    reward = agent_reward(
        cfg,
        agent,
        d_prev_m=goal_dist_prev_m,
        d_now_m=goal_dist_m,
        reached=success,
        clearance_m=obst_dist_m,
        collided=collided,
        prev_clearance_m=obst_dist_prev_m,
    )
    end = success or terminal or (collided and phase != "eval")
    return reward, None if end else next_state


def update(cfg: D3Config, q: np.ndarray, s: int, a: int, reward: float, s_next: int | None) -> float:
    """Eq. 4.1 / 4.3 with gamma_n = 1 - Q_n (eq. 4.5-4.6), clipped to [0, 1]."""
    return learning_agent_update(q, s, a, reward, s_next, cfg.alpha)


def mirror_state(cfg: D3Config, agent: int, s: int) -> int:
    """The state of the same situation seen in a mirror (left and right swapped): dims 2 the left offset's index
    reflected, dims 1 the signed distance's (both state axes are symmetric about 0)."""
    n = (cfg.goal if agent == GOAL else cfg.obst).n
    if cfg.state_dims == 1:
        return n - 1 - s
    return (s // n) * n + (n - 1 - s % n)


def obstacle_on_right(cfg: D3Config, s: int) -> bool:
    """Whether the obstacle agent's state ``s`` has the obstacle on the right: its lateral index (dims 2 the left
    offset's, dims 1 the signed distance's) below the axis' centre (design_d3.c: the compound function's ties
    then turn left, away from it)."""
    n = cfg.obst.n
    return (s % n if cfg.state_dims == 2 else s) < n // 2


def mirror_action(cfg: D3Config, a: int) -> int:
    """The action of the mirrored situation: the rotation's sign reversed, the same travel."""
    nt = cfg.travel.n
    return (cfg.rot.n - 1 - a // nt) * nt + a % nt


def updates(
    cfg: D3Config, agent: int, q: np.ndarray, s: int, a: int, reward: float, s_next: int | None
) -> list[tuple[int, int]]:
    """The entries one record updates, in order: (s, a) by eq. 4.1/4.3, and with ``learning.mirror`` also the
    mirrored experience (``mirror_state``, ``mirror_action``: the robot's problem is the same with left and
    right swapped, so the mirrored action from the mirrored state has the same reward and the mirrored outcome),
    unless it is the same entry."""
    update(cfg, q, s, a, reward, s_next)
    done = [(s, a)]
    if cfg.mirror:
        ms, ma = mirror_state(cfg, agent, s), mirror_action(cfg, a)
        if (ms, ma) != (s, a):
            update(cfg, q, ms, ma, reward, None if s_next is None else mirror_state(cfg, agent, s_next))
            done.append((ms, ma))
    return done


def initial_tables(cfg: D3Config) -> tuple[np.ndarray, np.ndarray]:
    """The agents' knowledge before training."""
    na = cfg.n_actions
    return (
        np.full((cfg.n_states(GOAL), na), cfg.initial_q_goal),
        np.full((cfg.n_states(OBSTACLE), na), cfg.initial_q_obstacle),
    )


# ---------------------------------------------------------------------- the reference


@dataclass
class Decision:
    """One decision of a run: the agents' states, the action, its source agent."""

    trial: int
    states: tuple[int, int]
    action: int
    source: int


class Reference:
    """Float knowledge and the firmware's decisions, fed the records of a run one by one.

    ``decide_at(states)`` is the decision the firmware must take on its int16 tables (the float ones quantised)
    with the trial's generator; ``learn(...)`` applies the host's update of a record. A run through the
    firmware and this reference fed the same states agree decision for decision when the C merge, policy and
    the host's update are what this module says.
    """

    def __init__(self, cfg: D3Config, q_goal: np.ndarray | None = None, q_obst: np.ndarray | None = None) -> None:
        self.cfg = cfg
        g, o = initial_tables(cfg)
        self.q = [g if q_goal is None else q_goal.copy(), o if q_obst is None else q_obst.copy()]
        self.rng: P.Pcg32 | None = None
        self.policy = "greedy"
        self.epsilon = 0.0
        self.agents = 3
        #: the firmware's roulette_floor (the schema's default unless a run sets it)
        self.roulette_floor = PARAMS["roulette_floor"].default

    def start(self, trial_seed: int, policy: str, epsilon: float, agents: int) -> None:
        self.rng = P.mode_rng(trial_seed)
        self.policy, self.epsilon, self.agents = policy, epsilon, agents

    def decide_at(self, states: tuple[int, ...]) -> tuple[int, int]:
        """The decision at ``(goal state, obstacle state[, second-obstacle state])``; the third None or negative
        (the EXPERIENCE record's -1): no second obstacle in range."""
        rows = [quantise(self.q[n][states[n]], FRAC_BITS).tolist() for n in (GOAL, OBSTACLE)]
        s2 = states[2] if len(states) > 2 else None
        row2 = quantise(self.q[OBSTACLE][s2], FRAC_BITS).tolist() if s2 is not None and s2 >= 0 else None
        order = None
        if self.agents & 3 == 3 and obstacle_on_right(self.cfg, states[OBSTACLE]):
            # the compound function's ties turn away from the nearest obstacle: with it on the right the policy
            # sees the rotations reversed (design_d3.c), as the mirror image of the obstacle on the left
            order = [mirror_action(self.cfg, a) for a in range(self.cfg.n_actions)]
        return decide(
            rows,
            self.agents,
            self.policy,
            self.epsilon,
            self.rng,
            self.roulette_floor,
            obstacle2_row=row2,
            action_order=order,
        )

    def learn(self, agent: int, s: int, a: int, reward: float, s_next: int | None) -> float:
        updates(self.cfg, agent, self.q[agent], s, a, reward, s_next)
        return float(self.q[agent][s, a])


def q16_of(v_si: float) -> int:
    """Q16.16 raw of an SI value (the firmware's parameter values)."""
    return q16_raw(v_si)
