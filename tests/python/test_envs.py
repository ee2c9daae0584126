"""The plants as Gymnasium environments (hil_sim.envs): Gymnasium's own checker on every registered id, seeding,
the tasks' physics, the drawings, and a random agent driving the firmware-in-the-loop env."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import hil_sim.envs  # noqa: F401  (registers the ids)
from mflc.errors import MflcError

from conftest import build_dir, need

PLANT_IDS = ["mflc/CartPendulum-v0", "mflc/Quadrotor-v0", "mflc/MobileRobot-v0"]


@pytest.mark.parametrize("env_id", PLANT_IDS)
def test_check_env_passes(env_id: str) -> None:
    env = gym.make(env_id, render_mode="rgb_array")
    check_env(env.unwrapped)  # spaces, reset(seed=) determinism, step types, render
    frame = env.reset(seed=0) and env.render()
    assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) >= 3  # background plus the rig's parts, not a blank frame
    env.close()


@pytest.mark.parametrize("env_id", PLANT_IDS)
def test_same_seed_same_episode(env_id: str) -> None:
    def run(seed: int) -> list[np.ndarray]:
        env = gym.make(env_id)
        env.action_space.seed(seed)
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for _ in range(30):
            obs, _, term, trunc, _ = env.step(env.action_space.sample())
            out.append(obs)
            if term or trunc:
                break
        return out

    a, b = run(3), run(3)
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))


def test_cart_env_is_the_plant_with_volts_scaled() -> None:
    """Full positive action = +voltage_limit_v: the cart accelerates towards +x from rest, and the registered
    env truncates at 10 s."""
    env = gym.make("mflc/CartPendulum-v0")
    obs, _ = env.reset(seed=0)
    assert np.allclose(obs, [0.0, 0.0, math.pi, 0.0])  # the seed's start: hanging at rest at x = 0
    obs, reward, *_ , info = env.step(np.array([1.0], dtype=np.float32))
    assert info["voltage_v"] == pytest.approx(env.unwrapped.plant.params.voltage_limit_v)
    assert obs[1] > 0.0 and reward == pytest.approx(0.0, abs=1e-3)  # hanging: (1 + cos pi) / 2 = 0
    assert env.spec is not None and env.spec.max_episode_steps == 1000


def test_cart_env_ends_on_a_constraint() -> None:
    env = gym.make("mflc/CartPendulum-v0", constraints={"cart_interval_m": [-0.1, 0.1]})
    env.reset(seed=0)
    for k in range(200):
        _, _, term, _, info = env.step(np.array([1.0], dtype=np.float32))
        if term:
            break
    assert term and info["constraint"] == "cart" and k < 100


def test_quadrotor_env_reaches_reward_and_obstacle_penalty() -> None:
    env = gym.make("mflc/Quadrotor-v0", goal_m=(1.5, 0.0), obstacles=())
    obs, _ = env.reset(seed=0)
    assert obs.shape == (14,) and obs[12] == pytest.approx(1.5)
    # nose down (negative pitch) flies north, towards the goal (NED: +x north)
    for _ in range(1000):
        obs, r, term, trunc, info = env.step(np.array([0.0, -0.5, 0.0], dtype=np.float32))
        if term:
            break
    assert term and r == 1.0 and info["goal_distance_m"] <= 1.0
    env = gym.make("mflc/Quadrotor-v0", goal_m=(9.0, 0.0), obstacles=((2.0, 0.0, 0.5),))
    env.reset(seed=0)
    for _ in range(1000):
        obs, r, term, trunc, info = env.step(np.array([0.0, -0.5, 0.0], dtype=np.float32))
        if term:
            break
    assert term and r == -2.0 and info["collision"]


def test_robot_env_rewards_progress() -> None:
    env = gym.make("mflc/MobileRobot-v0", field={"bounds_m": [-5, 5, -5, 5], "goals": [[2.0, 0.0]]})
    obs, _ = env.reset(seed=0)
    assert obs[3] == pytest.approx(2.0) and obs[4] == pytest.approx(0.0)
    obs, r, term, _, _ = env.step(np.array([0.0, 1.0], dtype=np.float32))  # straight on, 0.5 m
    assert r == pytest.approx(0.5, abs=1e-3) and obs[3] == pytest.approx(1.5, abs=1e-3) and not term


def test_bad_arguments_are_project_errors() -> None:
    with pytest.raises(MflcError, match="render_mode"):
        hil_sim.envs.CartPendulumEnv(render_mode="human")
    with pytest.raises(MflcError, match="goal"):
        gym.make("mflc/MobileRobot-v0", field={"bounds_m": [-5, 5, -5, 5]})


@pytest.mark.native
def test_firmware_in_the_loop_env_random_agent() -> None:
    """A random agent takes the D1 decisions through the native firmware: Gymnasium's checker passes (the same
    seed gives the same episode through the firmware), episodes end in the firmware's own trial ends, and the
    firmware's table holds what the agent chose."""
    need(build_dir("native") / "mflc_fw", "native firmware")
    env = gym.make("mflc/CartPendulumFirmware-v0", render_mode="rgb_array",
                   firmware=f"native:{build_dir('native') / 'mflc_fw'}")
    try:
        fil = env.unwrapped
        assert isinstance(env.action_space, gym.spaces.Discrete) and env.action_space.n == 9
        check_env(fil, skip_render_check=False)
        env.action_space.seed(7)
        rewards, steps, ended, agreed = [], 0, 0, 0
        for ep in range(3):
            env.reset(seed=ep)
            while True:
                a = env.action_space.sample()
                obs, r, term, trunc, info = env.step(a)
                steps += 1
                assert env.observation_space.contains(obs)
                if info["firmware_action"] is not None:
                    assert info["firmware_action"] == a  # the firmware decided what the agent chose
                    agreed += 1
                if info["decision_state"] is not None and not (term or trunc):
                    assert fil._forced[info["decision_state"]] in range(9)
                if term or trunc:
                    rewards.append(r)
                    ended += "reason" in info
                    break
        assert ended == 3 and steps > 3 and agreed >= steps - 3
        assert all(r in (-1.0, 0.0, 1.0) for r in rewards)
        assert env.render().shape == (300, 600, 3)
    finally:
        env.close()
