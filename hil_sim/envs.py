"""The plants as Gymnasium environments, and the cart-pendulum with the firmware in the loop.

Importing this module registers the environments (or name the module in the id:
``gymnasium.make("hil_sim.envs:mflc/CartPendulum-v0")``)::

    import gymnasium as gym
    import hil_sim.envs  # noqa: F401  (registers the mflc/ ids)

    env = gym.make("mflc/CartPendulum-v0", render_mode="rgb_array")
    obs, info = env.reset(seed=1)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    frame = env.render()  # uint8 (300, 600, 3): rail, cart, pole, constraints

| id | class | plant | step | episode limit |
|---|---|---|---|---|
| ``mflc/CartPendulum-v0`` | :class:`CartPendulumEnv` | cart-pendulum (ch. 2, Table 2.3) | 10 ms | 1000 steps (10 s) |
| ``mflc/Quadrotor-v0`` | :class:`QuadrotorEnv` | quadrotor with its attitude/altitude loops (ch. 3.3) | 10 ms | 3000 steps (30 s, the seed's episode) |
| ``mflc/MobileRobot-v0`` | :class:`MobileRobotEnv` | mobile robot (ch. 4, Table 4.1) | one seed action (turn, then travel) | 200 actions |
| ``mflc/CartPendulumFirmware-v0`` | :class:`FirmwareCartEnv` | the cart-pendulum *and the firmware* (D1) | one knowledge decision | the firmware's trial |

The plants stay exact (``hil_sim.plants``): an env adds the spaces, a task (reward and ending) and a
drawing. Every random source goes through the env's ``np_random``, seeded by ``reset(seed=...)``; two runs
with one seed are identical. Actions are normalised to ``[-1, 1]`` (the scaling to units is in each class).
Extra keyword arguments of ``gymnasium.make`` reach the constructors (``params=``, ``constraints=``...).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, cast

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from mflc.errors import ConfigError

from .plants.cart_pendulum import CartPendulum, CartPendulumParams, wrap_angle
from .plants.constraints import Constraints
from .plants.quadrotor import Quadrotor, QuadrotorParams
from .plants.robot import FieldMap, MobileRobot, MobileRobotParams, Obstacle
from .render import Canvas

__all__ = ["CartPendulumEnv", "FirmwareCartEnv", "MobileRobotEnv", "QuadrotorEnv", "register_envs"]

ObsArray = np.ndarray


def _params(cls: Any, value: Any) -> Any:
    if value is None:
        return cls()
    if isinstance(value, cls):
        return value
    if isinstance(value, Mapping):
        return cls.from_dict(value) if hasattr(cls, "from_dict") else cls(**value)
    raise ConfigError(f"params must be a {cls.__name__} or a table of its fields, not {type(value).__name__}")


def _check_render_mode(env: gym.Env[Any, Any], render_mode: str | None) -> None:
    if render_mode is not None and render_mode not in env.metadata["render_modes"]:
        raise ConfigError(f"render_mode {render_mode!r} is not supported: use one of {env.metadata['render_modes']}")


# ====================================================================================================== cart


def _draw_cart(plant: CartPendulum, width: int = 600, height: int = 300) -> np.ndarray:
    """Side view: rail (grey) to the track limits, forbidden cart zones (pink), tip boxes (orange), cart
    (blue) and pole (brown)."""
    p = plant.params
    half = p.track_limit_m + 0.3
    lp = p.pole_length_m
    c = Canvas(width, height, -half, half, -lp - 0.25, lp + 0.25)
    cons = plant.constraints
    if cons.cart_interval_m is not None:
        lo, hi = cons.cart_interval_m
        c.rect(-half, -lp - 0.25, lo, lp + 0.25, (255, 225, 225))
        c.rect(hi, -lp - 0.25, half, lp + 0.25, (255, 225, 225))
    for b in cons.tip_boxes:
        c.rect(b.x_min_m, b.height_min_m, b.x_max_m, b.height_max_m, (255, 200, 140))
    c.line((-p.track_limit_m, -0.06), (p.track_limit_m, -0.06), 0.02, (120, 120, 120))
    x, _, th, _ = (float(v) for v in plant.state)
    c.rect(x - 0.12, -0.05, x + 0.12, 0.05, (40, 90, 200))
    tip = (x + lp * math.sin(th), lp * math.cos(th))
    c.line((x, 0.0), tip, 0.025, (140, 80, 30))
    c.circle(x, 0.0, 0.02, (0, 0, 0))
    return c.image()


def upright_reward(obs: ObsArray, info: Mapping[str, Any]) -> float:
    """The default task of :class:`CartPendulumEnv`: ``(1 + cos theta) / 2`` per step (1 upright, 0 hanging)."""
    return 0.5 * (1.0 + math.cos(float(obs[2])))


class CartPendulumEnv(gym.Env[ObsArray, ObsArray]):
    """The cart-pendulum of chapter 2 (:class:`~hil_sim.plants.cart_pendulum.CartPendulum`) as a Gymnasium env.

    | space | index | name | unit | range |
    |---|---|---|---|---|
    | action | 0 | motor voltage / ``voltage_limit_v`` | 1 | [-1, 1] (x voltage_limit_v volts, held 10 ms) |
    | observation | 0 | cart position x | m | +-2 track_limit_m (the episode ends beyond +-track_limit_m) |
    | | 1 | cart velocity | m/s | unbounded |
    | | 2 | pole angle theta (0 upright, pi hanging) | rad | [-pi, pi] |
    | | 3 | pole angular velocity | rad/s | unbounded |

    Start: hanging at rest at x = 0 (the seed's start); ``options`` are the plant's reset options
    (``state``, ``random_state_std``, this env adding none). Reward: ``reward_fn(obs, info)``, by default
    :func:`upright_reward`. Terminated: the rail end, or a constraint of ``constraints`` (``{cart_interval_m =
    [lo, hi], tip_boxes = [[x0, x1, h0, h1], ...]}`` as in the experiment files, or a
    :class:`~hil_sim.plants.constraints.Constraints`) when one is given. ``info`` is the plant's.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 100}

    def __init__(
        self,
        render_mode: str | None = None,
        *,
        params: CartPendulumParams | Mapping[str, Any] | None = None,
        constraints: Constraints | Mapping[str, Any] | None = None,
        reward_fn: Callable[[ObsArray, Mapping[str, Any]], float] = upright_reward,
    ) -> None:
        _check_render_mode(self, render_mode)
        self.render_mode = render_mode
        cons = (
            constraints
            if isinstance(constraints, Constraints) or constraints is None
            else Constraints.from_dict(constraints)
        )
        self.plant = CartPendulum(_params(CartPendulumParams, params), constraints=cons)
        self.reward_fn = reward_fn
        lim = self.plant.params.track_limit_m
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        hi = np.array([2 * lim, np.inf, math.pi, np.inf])
        self.observation_space = spaces.Box(-hi, hi, dtype=np.float64)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[ObsArray, dict[str, Any]]:
        super().reset(seed=seed)
        self.plant.np_random = self.np_random  # one generator for every random draw of the env
        obs, info = self.plant.reset(options=options)
        return obs, info

    def step(self, action: ObsArray) -> tuple[ObsArray, float, bool, bool, dict[str, Any]]:
        a = float(np.clip(np.asarray(action, dtype=float).reshape(-1)[0], -1.0, 1.0))
        obs, _, terminated, truncated, info = self.plant.step(a * self.plant.params.voltage_limit_v)
        terminated = terminated or info["constraint"] is not None
        return obs, float(self.reward_fn(obs, info)), terminated, truncated, info

    def render(self) -> np.ndarray | None:  # type: ignore[override]
        return _draw_cart(self.plant) if self.render_mode == "rgb_array" else None


# ====================================================================================================== quadrotor


class QuadrotorEnv(gym.Env[ObsArray, ObsArray]):
    """The chapter 3.3 quadrotor (:class:`~hil_sim.plants.quadrotor.Quadrotor`, NED frame) flying to a goal.

    | space | index | name | unit | range |
    |---|---|---|---|---|
    | action | 0, 1 | target roll, pitch / ``tilt_max_rad`` | 1 | [-1, 1] (x 0.35 rad) |
    | | 2 | target yaw / pi | 1 | [-1, 1] (x pi rad) |
    | observation | 0-2 | position x north, y east, z down | m | +-2 bounds_m, z <= 1 |
    | | 3-5 | velocity (NED) | m/s | unbounded |
    | | 6-8 | roll, pitch, yaw | rad | [-pi, pi] |
    | | 9-11 | body rates p, q, r | rad/s | unbounded |
    | | 12, 13 | goal minus position, north and east | m | +-4 bounds_m |

    The altitude loop holds 1 m (the seed's z = 1). ``goal_m`` (north, east; default (6, 4)) and
    ``obstacles`` (cylinders ``(x, y, radius)``, m; default the seed's four of 1 m diameter) are fixed for the
    env. Reward per step: ``-distance to goal / (10 * bounds_m)``; -2 and terminated on an obstacle or out of
    range (eq. 3.5's penalty); +1 and terminated within ``goal_radius_m`` (1 m, where the seed's PD takes over).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 100}

    def __init__(
        self,
        render_mode: str | None = None,
        *,
        params: QuadrotorParams | Mapping[str, Any] | None = None,
        goal_m: Sequence[float] = (6.0, 4.0),
        goal_radius_m: float = 1.0,
        obstacles: Sequence[Sequence[float]] = ((3.0, 2.0, 0.5), (-3.0, 4.0, 0.5), (4.0, -4.0, 0.5), (-5.0, -3.0, 0.5)),
        bounds_m: float = 10.0,
    ) -> None:
        _check_render_mode(self, render_mode)
        self.render_mode = render_mode
        self.plant = Quadrotor(_params(QuadrotorParams, params), obstacles=obstacles, bounds_m=bounds_m)
        self.goal = np.array([float(goal_m[0]), float(goal_m[1])])
        if goal_radius_m <= 0:
            raise ConfigError(f"goal_radius_m must be > 0, got {goal_radius_m}")
        self.goal_radius_m = float(goal_radius_m)
        b = self.plant.bounds_m
        self.action_space = spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        inf, pi = np.inf, math.pi
        lo = np.array([-2 * b, -2 * b, -inf, -inf, -inf, -inf, -pi, -pi, -pi, -inf, -inf, -inf, -4 * b, -4 * b])
        hi = np.array([2 * b, 2 * b, 1.0, inf, inf, inf, pi, pi, pi, inf, inf, inf, 4 * b, 4 * b])
        self.observation_space = spaces.Box(lo, hi, dtype=np.float64)

    def _obs(self, plant_obs: ObsArray) -> ObsArray:
        return np.concatenate([plant_obs, self.goal - plant_obs[:2]])

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[ObsArray, dict[str, Any]]:
        super().reset(seed=seed)
        self.plant.np_random = self.np_random
        obs, info = self.plant.reset(options=options)
        return self._obs(obs), info

    def step(self, action: ObsArray) -> tuple[ObsArray, float, bool, bool, dict[str, Any]]:
        a = np.clip(np.asarray(action, dtype=float).reshape(3), -1.0, 1.0)
        tmax = self.plant.params.tilt_max_rad
        obs, _, terminated, truncated, info = self.plant.step((a[0] * tmax, a[1] * tmax, a[2] * math.pi))
        dist = float(np.hypot(*(self.goal - obs[:2])))
        reward = -dist / (10.0 * self.plant.bounds_m)
        if info.get("collision") or info.get("out_of_range"):
            reward, terminated = -2.0, True
        elif dist <= self.goal_radius_m:
            reward, terminated = 1.0, True
        info["goal_distance_m"] = dist
        return self._obs(obs), reward, bool(terminated), bool(truncated), info

    def render(self) -> np.ndarray | None:  # type: ignore[override]
        if self.render_mode != "rgb_array":
            return None
        b = self.plant.bounds_m
        c = Canvas(400, 400, -b, b, -b, b)  # top view: east to the right, north up
        for ob in self.plant.obstacles:
            c.circle(float(ob[1]), float(ob[0]), float(ob[2]), (120, 120, 120))
        c.circle(float(self.goal[1]), float(self.goal[0]), self.goal_radius_m, (170, 230, 170))
        x, y, yaw = self.plant.x, self.plant.y, self.plant.yaw
        r = self.plant.params.body_radius_m
        for k in range(4):  # the X frame
            ang = yaw + math.pi / 4 + k * math.pi / 2
            c.line((y, x), (y + r * math.sin(ang), x + r * math.cos(ang)), 0.06, (40, 90, 200))
        c.line((y, x), (y + 0.5 * math.sin(yaw), x + 0.5 * math.cos(yaw)), 0.05, (200, 40, 40))  # heading
        return c.image()


# ====================================================================================================== robot


class MobileRobotEnv(gym.Env[ObsArray, ObsArray]):
    """The chapter 4 mobile robot (:class:`~hil_sim.plants.robot.MobileRobot`) driving to a goal among obstacles.

    | space | index | name | unit | range |
    |---|---|---|---|---|
    | action | 0 | rotation relative to the heading | rad | [-1, 1] (the seed's range, Table 4.2) |
    | | 1 | travel, (a + 1) / 2 of 0.1..0.5 m | 1 | [-1, 1] (-> 0.1..0.5 m, the seed's range) |
    | observation | 0, 1 | position x, y | m | field bounds +- 1 m |
    | | 2 | heading from +x, counter-clockwise | rad | [-pi, pi] |
    | | 3 | distance to the goal | m | [0, field diagonal] |
    | | 4 | bearing of the goal relative to the heading | rad | [-pi, pi] |

    One step executes one seed action (turn on the spot, then drive straight) over as many 10 ms ticks as the
    robot's limits need. ``field`` is a :class:`~hil_sim.plants.robot.FieldMap` or its experiment-file table
    (default: a 10 m x 10 m field, start at the origin, goal (3, 2), three obstacles of 0.5 m radius).
    Reward: the distance gained towards the goal, m; +1 and terminated at the goal (the field's
    ``goal_radius_m``); -1 and terminated on a collision; terminated out of the field.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        render_mode: str | None = None,
        *,
        params: MobileRobotParams | Mapping[str, Any] | None = None,
        field: FieldMap | Mapping[str, Any] | None = None,
    ) -> None:
        _check_render_mode(self, render_mode)
        self.render_mode = render_mode
        if field is None:
            field = FieldMap(
                obstacles=(Obstacle(1.5, 1.0, 0.5), Obstacle(-2.0, 2.5, 0.5), Obstacle(2.0, -2.0, 0.5)),
                goals=((3.0, 2.0),),
            )
        elif not isinstance(field, FieldMap):
            field = FieldMap.from_dict(field)
        if not field.goals:
            raise ConfigError("MobileRobotEnv needs a field with at least one goal (field.goals)")
        self.plant = MobileRobot(_params(MobileRobotParams, params), field)
        self.goal = np.array(field.goals[0], dtype=float)
        x0, x1, y0, y1 = field.bounds_m
        diag = math.hypot(x1 - x0, y1 - y0)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.observation_space = spaces.Box(
            np.array([x0 - 1, y0 - 1, -math.pi, 0.0, -math.pi]),
            np.array([x1 + 1, y1 + 1, math.pi, diag + 2, math.pi]),
            dtype=np.float64,
        )

    def _obs(self, pose: ObsArray) -> ObsArray:
        dx, dy = self.goal - pose[:2]
        return np.array([pose[0], pose[1], pose[2], math.hypot(dx, dy), wrap_angle(math.atan2(dy, dx) - pose[2])])

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[ObsArray, dict[str, Any]]:
        super().reset(seed=seed)
        # the plant seeds its own generator and its tracker's from one seed: derive it from the env's generator
        obs, info = self.plant.reset(seed=int(self.np_random.integers(2**63)), options=options)
        return self._obs(obs), info

    def step(self, action: ObsArray) -> tuple[ObsArray, float, bool, bool, dict[str, Any]]:
        a = np.clip(np.asarray(action, dtype=float).reshape(2), -1.0, 1.0)
        before = float(np.hypot(*(self.goal - self.plant.pose[:2])))
        pose, _, terminated, truncated, info = self.plant.step((float(a[0]), 0.3 + 0.2 * float(a[1])))
        obs = self._obs(pose)
        reward = before - float(obs[3])
        if info.get("collision"):
            reward, terminated = -1.0, True
        elif obs[3] <= self.plant.field.goal_radius_m:
            reward, terminated = 1.0, True
        return obs, float(reward), bool(terminated), bool(truncated), info

    def render(self) -> np.ndarray | None:  # type: ignore[override]
        if self.render_mode != "rgb_array":
            return None
        x0, x1, y0, y1 = self.plant.field.bounds_m
        c = Canvas(400, int(400 * (y1 - y0) / (x1 - x0)), x0, x1, y0, y1)
        for ob in self.plant.field.obstacles:
            c.circle(ob.x_m, ob.y_m, ob.r_m, (120, 120, 120))
        c.circle(float(self.goal[0]), float(self.goal[1]), self.plant.field.goal_radius_m, (170, 230, 170))
        x, y, h = (float(v) for v in self.plant.pose)
        c.circle(x, y, self.plant.params.body_radius_m, (40, 90, 200))
        c.line((x, y), (x + 0.3 * math.cos(h), y + 0.3 * math.sin(h)), 0.05, (200, 40, 40))
        return c.image()


# ====================================================================================================== firmware


class FirmwareCartEnv(gym.Env[ObsArray, np.int64]):
    """The cart-pendulum rig *with the firmware in the loop*: the agent takes the D1 knowledge decisions.

    The firmware runs as it does in training (the native process or the STM32F405 image in QEMU, any
    connection string of :func:`mflc.link.client.open_firmware`): it recognises the state, runs the swing,
    inverted and initialisation sections and their fixed-point PD loops at 100 Hz in lockstep with the plant.
    What the agent chooses is what the learned knowledge chooses in chapter 2: the substitute target
    displacement ``dx`` of each knowledge renewal (``x_T = x + dx``, eq. 2.1). The env makes the firmware's
    greedy choice the agent's through the firmware's own table: a trial's first step pushes a table whose
    every row prefers the action (a verified transfer); each later step sets the entry of the state the
    firmware just recognised (single-entry Q_UPDATEs, applied before the firmware decides).

    | space | name | unit | range |
    |---|---|---|---|
    | action | index of ``dx`` on the experiment's action axis (Table 2.4: -0.2..0.2 m step 0.05) | 1 | Discrete(9) |
    | observation | x, xdot, theta, omega of the plant after the decision (as :class:`CartPendulumEnv`) | SI | |

    One step runs the ticks from one decision to the next. Reward: +1 when the trial ends inverted (captured
    and held), -1 when it ends on a constraint, out of the learning range or by falling, else 0. Terminated at
    the end of the firmware's trial; truncated when it ends on time or on its renewal limit. ``info``:
    ``ticks`` of the step, ``decision_state`` (the recognised state index), ``firmware_action`` (the action the
    firmware's record says it took: the agent's), ``reason`` (a
    :class:`~mflc.protocol.messages.D1Reason` at the end), ``section``.

    ``experiment`` is an episodic D1 experiment file (``mode = "episodes"``, default chapter 2 subject 1):
    it gives the plant, the constraints, the sensor model and every firmware parameter.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 100}
    MAX_TICKS_PER_STEP = 20_000  # 200 s simulated without a decision: the firmware is not deciding

    def __init__(
        self,
        render_mode: str | None = None,
        *,
        experiment: str = "d1_subject1_random",
        firmware: str = "native",
        overrides: Sequence[str] = (),
    ) -> None:
        from mflc import designs
        from mflc.link.client import open_firmware
        from mflc.training import Trainer

        _check_render_mode(self, render_mode)
        self.render_mode = render_mode
        design = designs.load(designs.find_experiment(experiment), overrides=overrides)
        if design.rig_kind != "cart" or design.key != "D1" or not design.restarts_each_trial:
            raise ConfigError(
                f'{experiment}: FirmwareCartEnv runs episodic D1 experiments (mode = "episodes"), '
                f"not design {design.key!r} on a {design.rig_kind!r} rig"
                + ("" if design.restarts_each_trial else " in continuous mode")
            )
        self.design = design
        self.spec_table = design.tables[0]
        self.fw = open_firmware(firmware)
        try:
            self.trainer = Trainer(design, self.fw)
            self.trainer.configure_firmware()
        except BaseException:
            self.fw.close()
            raise
        self.rig = cast(Any, self.trainer.rig)  # the cart bridge (hil_sim.bridge.CartBridge)
        self.action_space = spaces.Discrete(self.spec_table.n_actions)
        lim = self.rig.plant.params.track_limit_m
        hi = np.array([2 * lim, np.inf, math.pi, np.inf])
        self.observation_space = spaces.Box(-hi, hi, dtype=np.float64)
        self._trial = 0
        self._running = False  # a firmware trial is in progress
        self._started = False  # the agent's first decision of the trial was taken
        self._state: int | None = None  # the state the firmware recognised at the last renewal
        self._forced = np.zeros(self.spec_table.n_states, dtype=np.int64)

    # ---- the firmware's trial
    def _end_trial(self) -> None:
        from mflc.training.loop import EPISODE_END

        if self._running:
            self.fw.episode(EPISODE_END, self._trial, wait=False)
            self.rig.tick(apply=False)
            self._running = False

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[ObsArray, dict[str, Any]]:
        super().reset(seed=seed)
        self._end_trial()
        obs = self.rig.reset(seed=int(self.np_random.integers(2**31)), options=options)
        self._started = False
        self._state = None
        return np.asarray(obs, dtype=np.float64), {"section": "wait"}

    def _start_trial(self, action: int) -> None:
        from mflc.protocol import messages as M
        from mflc.training.loop import EPISODE_START

        t = self.spec_table
        image = np.zeros((t.n_states, t.n_actions), dtype=np.int16)
        image[:, action] = np.iinfo(np.int16).max  # every row prefers the action: the trial's first decision
        version = self.fw.table_status(t.table_id).active_version + 1
        self.fw.push_table(t.table_id, image, version=version, disc_hash=t.disc_hash, frac_bits=t.frac_bits)
        self._forced[:] = action
        self._trial += 1
        self.fw.set_mode(M.Mode.LOCKSTEP, M.Policy.GREEDY, seed=self._trial, wait=False)
        self.fw.episode(EPISODE_START, self._trial, wait=True)
        self._running = self._started = True

    def _force(self, state: int, action: int) -> None:
        if self._forced[state] != action:
            tid = self.spec_table.table_id
            self.fw.q_update(tid, state, int(self._forced[state]), 0)
            self.fw.q_update(tid, state, action, int(np.iinfo(np.int16).max))
            self._forced[state] = action

    def step(self, action: np.int64) -> tuple[ObsArray, float, bool, bool, dict[str, Any]]:
        from mflc.protocol import messages as M

        a = int(action)
        if not self.action_space.contains(a):
            raise ConfigError(f"action {action!r} is not in {self.action_space}")
        if not self._started:
            self._start_trial(a)
        elif self._state is not None:
            self._force(self._state, a)
        ended: M.ExperienceMsg | None = None
        taken: int | None = None  # the action the firmware's record says it took at this decision
        ticks = 0
        decided = False
        section = None
        while not (decided or ended is not None) and ticks < self.MAX_TICKS_PER_STEP:
            t = self.rig.tick()
            ticks += 1
            section = int(t.act.section)
            exps = list(t.experiences)
            if t.terminated and not any(e.next_action == M.ACTION_TERMINAL for e in exps):
                exps += self.rig.tick(apply=False).experiences  # the firmware sees the rail end and ends its trial
            for e in exps:
                if e.action != M.ACTION_TERMINAL:
                    taken = int(e.action)
                if e.next_action == M.ACTION_PENDING:
                    self._state, decided = int(e.next_state), True
                elif e.next_action == M.ACTION_TERMINAL:
                    ended = e
        info: dict[str, Any] = {
            "ticks": ticks,
            "decision_state": self._state,
            "section": section,
            "firmware_action": taken,
        }
        if ended is None:
            return np.asarray(self.rig.obs, dtype=np.float64), 0.0, False, ticks >= self.MAX_TICKS_PER_STEP, info
        self._running = False
        reason = M.D1SwingupRaw.of(ended.raw).reason
        info["reason"] = reason
        reward = {
            M.D1Reason.INVERTED: 1.0,
            M.D1Reason.CONSTRAINT: -1.0,
            M.D1Reason.RANGE: -1.0,
            M.D1Reason.FELL: -1.0,
        }.get(reason, 0.0)
        truncated = reason in (M.D1Reason.TIME, M.D1Reason.RENEWALS)
        return np.asarray(self.rig.obs, dtype=np.float64), reward, not truncated, truncated, info

    def render(self) -> np.ndarray | None:  # type: ignore[override]
        return _draw_cart(self.rig.plant) if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        fw = getattr(self, "fw", None)
        if fw is not None:
            try:
                self._end_trial()
            finally:
                fw.close()
                self.fw = None  # type: ignore[assignment]


# ====================================================================================================== ids

ENVS = {
    "mflc/CartPendulum-v0": ("hil_sim.envs:CartPendulumEnv", 1000),
    "mflc/Quadrotor-v0": ("hil_sim.envs:QuadrotorEnv", 3000),
    "mflc/MobileRobot-v0": ("hil_sim.envs:MobileRobotEnv", 200),
    "mflc/CartPendulumFirmware-v0": ("hil_sim.envs:FirmwareCartEnv", None),
}


def register_envs() -> None:
    """Registers the ``mflc/`` ids with Gymnasium (idempotent; done when this module is imported)."""
    for env_id, (entry, steps) in ENVS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry, max_episode_steps=steps)


register_envs()
