"""Tests of the mobile robot plant (hil_sim.plants.robot)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil_sim.plants.robot import (
    SEED_ACTIONS,
    FieldMap,
    KinectTracker,
    KinectTrackerParams,
    MobileRobot,
    MobileRobotParams,
    Obstacle,
    bearing_to,
    goal_offset,
    nearest_obstacle,
)

FIELD = FieldMap(
    bounds_m=(-5.0, 5.0, -5.0, 5.0),
    obstacles=(Obstacle(1.0, 1.0, 0.5), Obstacle(-2.0, 1.5, 0.5), Obstacle(2.0, -2.0, 0.5), Obstacle(-1.0, -2.0, 0.3)),
    goals=((4.0, 4.0), (-4.0, 3.0)),
)


def _min_clearance(robot: MobileRobot) -> float:
    return nearest_obstacle(robot.pose, robot.field, robot.params.body_radius_m).clearance_m


@pytest.mark.parametrize("seed", range(6))
def test_never_passes_through_an_obstacle_seed_actions(seed: int) -> None:
    rng = np.random.default_rng(seed)
    robot = MobileRobot(field_map=FIELD, seed=seed)
    robot.reset(options={"random_start": True})
    collisions = 0
    for _ in range(300):
        a = SEED_ACTIONS[rng.integers(len(SEED_ACTIONS))]
        _, _, terminated, _, info = robot.step(a)
        assert _min_clearance(robot) >= -1e-9
        collisions += info["collision"]
        if terminated:
            robot.reset(options={"random_start": True})
    assert collisions > 0  # random walks do bump into obstacles


@pytest.mark.parametrize("seed", range(4))
def test_never_passes_through_at_high_speed(seed: int) -> None:
    """Speeds of 50 m/s move 0.5 m per tick, more than an obstacle's radius: swept test required."""
    params = MobileRobotParams(max_speed_mps=50.0, max_accel_mps2=1e6, max_turn_rate_radps=20.0, max_angular_accel_radps2=1e6)
    field = replace(FIELD, bounds_m=(-50.0, 50.0, -50.0, 50.0))
    robot = MobileRobot(params, field, seed=seed)
    rng = np.random.default_rng(100 + seed)
    robot.reset(options={"pose": [0.0, 0.0, 0.0]})
    hits = 0
    for _ in range(3000):
        # aim at a random obstacle half of the time so contacts are frequent
        if rng.random() < 0.5:
            o = field.obstacles[rng.integers(len(field.obstacles))]
            w = 50.0 * bearing_to(robot.pose, (o.x_m, o.y_m))
        else:
            w = rng.uniform(-20.0, 20.0)
        _, _, terminated, _, info = robot.step_tick(rng.uniform(-50.0, 50.0), w)
        assert _min_clearance(robot) >= -1e-9
        hits += info["collision"]
        if terminated:
            robot.reset(options={"pose": [0.0, 0.0, rng.uniform(-3, 3)]})
    assert hits > 10  # the test actually exercised contacts


def test_head_on_stops_at_contact_and_can_back_off() -> None:
    field = FieldMap(obstacles=(Obstacle(1.0, 0.0, 0.2),))
    robot = MobileRobot(field_map=field)
    robot.reset(options={"pose": [0.0, 0.0, 0.0]})
    _, _, _, _, info = robot.execute(0.0, 2.0)
    assert info["collision"] and info["obstacle"] == 0
    assert robot.pose[0] == pytest.approx(1.0 - 0.2 - 0.19, abs=1e-6)
    assert info["executed_travel_m"] == pytest.approx(0.61, abs=1e-6)
    # pushing on is blocked, turning on the spot is free, driving away works
    _, _, _, _, info = robot.execute(0.0, 0.1)
    assert info["collision"] and info["executed_travel_m"] < 1e-6
    _, _, _, _, info = robot.execute(math.pi, 0.3)
    assert not info["collision"]
    assert robot.pose[0] == pytest.approx(0.61 - 0.3, abs=1e-3)


@given(
    rot=st.floats(min_value=-3.0, max_value=3.0),
    travel=st.floats(min_value=0.0, max_value=2.0),
    heading=st.floats(min_value=-math.pi, max_value=math.pi),
)
@settings(max_examples=60, deadline=None)
def test_executes_rotation_and_travel_accurately(rot: float, travel: float, heading: float) -> None:
    robot = MobileRobot(field_map=FieldMap(bounds_m=(-10.0, 10.0, -10.0, 10.0)))
    robot.reset(options={"pose": [0.0, 0.0, heading]})
    obs, _, terminated, _, info = robot.step((rot, travel))
    assert not terminated and not info["collision"]
    assert info["executed_rotation_rad"] == pytest.approx(rot, abs=2e-4)
    assert info["executed_travel_m"] == pytest.approx(travel, abs=2e-4)
    final_heading = heading + rot
    assert obs[0] == pytest.approx(travel * math.cos(final_heading), abs=3e-4)
    assert obs[1] == pytest.approx(travel * math.sin(final_heading), abs=3e-4)
    assert math.cos(obs[2] - final_heading) == pytest.approx(1.0, abs=1e-7)
    assert robot.v_mps == 0.0 and robot.w_radps == 0.0


def test_seed_actions_respect_limits_and_durations() -> None:
    p = MobileRobotParams()
    robot = MobileRobot(p, FieldMap())
    for rot, travel in SEED_ACTIONS:
        robot.reset(options={"pose": [0.0, 0.0, 0.0]})
        _, _, _, _, info = robot.step((rot, travel))
        # lower bound: travel at max speed, rotation at max rate
        t_min = abs(rot) / p.max_turn_rate_radps + travel / p.max_speed_mps
        assert info["ticks"] * p.dt_s >= t_min - 1e-9
        assert info["ticks"] * p.dt_s < t_min + 2 * (p.max_speed_mps / p.max_accel_mps2) + 2 * (
            p.max_turn_rate_radps / p.max_angular_accel_radps2
        ) + 0.1


def test_step_tick_limits() -> None:
    p = MobileRobotParams()
    robot = MobileRobot(p, FieldMap())
    robot.reset(options={"pose": [0.0, 0.0, 0.0]})
    _, _, _, _, info = robot.step_tick(10.0, 10.0)
    v, w = info["velocity"]
    assert v == pytest.approx(p.max_accel_mps2 * p.dt_s) and w == pytest.approx(p.max_angular_accel_radps2 * p.dt_s)
    for _ in range(200):
        _, _, _, _, info = robot.step_tick(10.0, -10.0)
    assert info["velocity"] == pytest.approx((p.max_speed_mps, -p.max_turn_rate_radps))


def test_out_of_range_terminates() -> None:
    robot = MobileRobot(field_map=FieldMap(bounds_m=(-1.0, 1.0, -1.0, 1.0)))
    robot.reset(options={"pose": [0.0, 0.0, 0.0]})
    terminated = False
    for _ in range(10):
        _, _, terminated, _, info = robot.step((0.0, 0.5))
        if terminated:
            break
    assert terminated and info["out_of_range"]


def _trajectory(seed: int) -> tuple[np.ndarray, list[np.ndarray | None]]:
    robot = MobileRobot(field_map=FIELD, seed=seed, tracker_params=KinectTrackerParams(dropout_probability=0.1))
    robot.reset(options={"random_start": True})
    rng = np.random.default_rng(0)
    poses, tracked = [], []
    for _ in range(40):
        obs, _, terminated, _, info = robot.step(SEED_ACTIONS[rng.integers(len(SEED_ACTIONS))])
        poses.append(obs)
        tracked.append(info["tracked"])
        if terminated:
            robot.reset(options={"random_start": True})
    return np.array(poses), tracked


def test_determinism_with_seed() -> None:
    p1, t1 = _trajectory(3)
    p2, t2 = _trajectory(3)
    assert np.array_equal(p1, p2)
    assert all((a is None and b is None) or np.array_equal(a, b) for a, b in zip(t1, t2))
    p3, _ = _trajectory(4)
    assert not np.array_equal(p1, p3)  # different random start


def test_tracker_noise_statistics() -> None:
    params = KinectTrackerParams(position_std_m=0.015, heading_std_rad=0.03)
    tr = KinectTracker(params, seed=11)
    pose = (1.0, -2.0, 0.5)
    m = np.array([tr.measure(pose) for _ in range(2000)])
    err = m - np.array(pose)
    std = err.std(axis=0)
    assert std[0] == pytest.approx(0.015, rel=0.2) and std[1] == pytest.approx(0.015, rel=0.2)
    assert std[2] == pytest.approx(0.03, rel=0.2)
    assert np.all(np.abs(err.mean(axis=0)) < 3 * std / math.sqrt(2000) + 1e-12)


def test_tracker_dropouts_and_seeds() -> None:
    tr = KinectTracker(KinectTrackerParams(dropout_probability=0.25), seed=1)
    out = [tr.measure((0.0, 0.0, 0.0)) for _ in range(2000)]
    rate = sum(o is None for o in out) / len(out)
    assert rate == pytest.approx(0.25, abs=0.04)
    a = KinectTracker(seed=1).measure((0, 0, 0))
    b = KinectTracker(seed=1).measure((0, 0, 0))
    c = KinectTracker(seed=2).measure((0, 0, 0))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_geometry_helpers() -> None:
    pose = (1.0, 1.0, math.pi / 2)
    assert bearing_to(pose, (1.0, 3.0)) == pytest.approx(0.0)
    assert bearing_to(pose, (0.0, 1.0)) == pytest.approx(math.pi / 2)  # to the left
    assert bearing_to(pose, (2.0, 1.0)) == pytest.approx(-math.pi / 2)
    assert goal_offset(pose, (1.0, 3.0)) == pytest.approx((0.0, 2.0))
    assert goal_offset(pose, (1.0, 3.0), frame="robot") == pytest.approx((2.0, 0.0))
    info = nearest_obstacle((0.0, 0.0, 0.0), FIELD)
    assert info.index == 0
    assert info.clearance_m == pytest.approx(math.sqrt(2) - 0.5 - 0.19)
    assert info.bearing_rad == pytest.approx(math.pi / 4)
    assert nearest_obstacle((0.0, 0.0, 0.0), FieldMap()).clearance_m == math.inf
    robot = MobileRobot(field_map=FIELD)
    robot.reset(options={"pose": [0.0, 0.0, 0.0]})
    assert robot.distance_to_goal((3.0, 4.0)) == pytest.approx(5.0)


def test_field_from_dict() -> None:
    f = FieldMap.from_dict(
        {
            "size_m": [10, 8],
            "obstacles": [[1, 2, 0.5], {"x_m": -1, "y_m": 0, "r_m": 0.25}],
            "goals": [[3, 3]],
            "start_pose": [0, -3, 1.57],
        }
    )
    assert f.bounds_m == (-5.0, 5.0, -4.0, 4.0)
    assert f.obstacles == (Obstacle(1.0, 2.0, 0.5), Obstacle(-1.0, 0.0, 0.25))
    assert f.goals == ((3.0, 3.0),) and f.start_pose == (0.0, -3.0, 1.57)
    robot = MobileRobot(field_map=f)
    obs, _ = robot.reset()
    assert obs == pytest.approx([0.0, -3.0, 1.57])
