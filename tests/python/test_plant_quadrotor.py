"""Quadrotor plant (chapter 3.3, Table 3.4): physics checks, limits, events, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil_sim.plants.quadrotor import ATTITUDE_RISE_TIME_90_S, OBS_NAMES, Quadrotor, QuadrotorParams
from mflc.errors import ConfigError, MflcError

G = 9.80665


def run(q: Quadrotor, action, seconds: float):
    out = None
    for _ in range(round(seconds / q.params.dt_s)):
        out = q.step(action)
    return out


def test_table_3_4_constants_and_spaces():
    q = Quadrotor()
    assert q.params.mass_kg == 0.42
    assert (q.params.length_m, q.params.width_m, q.params.height_m) == (0.53, 0.52, 0.10)
    obs, info = q.reset()
    assert obs.shape == (12,) and len(OBS_NAMES) == 12
    assert obs[2] == pytest.approx(-1.0)  # NED: 1 m up is z = -1
    assert info["altitude_m"] == pytest.approx(1.0)
    assert not info["collision"] and not info["out_of_range"]


@pytest.mark.parametrize("axis, tilt", [("roll", 0.25), ("roll", -0.15), ("pitch", 0.2), ("pitch", -0.35)])
def test_steady_horizontal_acceleration_is_g_tan_tilt_without_drag(axis, tilt):
    q = Quadrotor(QuadrotorParams(drag=False), bounds_m=math.inf)
    q.reset()
    action = (tilt, 0.0, 0.0) if axis == "roll" else (0.0, tilt, 0.0)
    run(q, action, 3.0)  # attitude and altitude settled
    v0 = q.velocity.copy()
    run(q, action, 1.0)
    a = q.velocity - v0
    expected = G * math.tan(tilt)
    # NED, yaw 0: +roll accelerates east (+y), +pitch (nose up) accelerates south (-x)
    got = a[1] if axis == "roll" else -a[0]
    assert got == pytest.approx(expected, rel=0.02)
    assert abs(q.altitude_m - 1.0) < 0.02


def test_drag_limits_speed():
    q = Quadrotor(bounds_m=math.inf)
    q.reset()
    run(q, (0.25, 0.0, 0.0), 15.0)
    assert 3.0 < q.vy < 6.0  # documented: about 4.3 m/s at 0.25 rad
    v = q.vy
    run(q, (0.25, 0.0, 0.0), 1.0)
    assert abs(q.vy - v) < 0.05


def test_altitude_held_at_1m_after_settling():
    q = Quadrotor(bounds_m=math.inf)
    q.reset(options={"on_ground": True})
    assert q.on_ground
    run(q, (0.0, 0.0, 0.0, 1.0), 4.0)  # take off to 1 m
    heights = []
    for k in range(500):
        t = k * 0.01
        q.step((0.2 * math.sin(1.5 * t), 0.15 * math.cos(1.1 * t), 0.3))  # manoeuvring at 1 m
        heights.append(q.altitude_m)
    assert max(abs(h - 1.0) for h in heights) < 0.02


def test_attitude_step_reaches_90_percent_within_rise_time():
    for axis in (0, 1):
        q = Quadrotor()
        q.reset()
        action = [0.0, 0.0, 0.0]
        action[axis] = 0.25
        t90 = None
        peak = 0.0
        for _ in range(100):
            obs, *_ = q.step(action)
            if t90 is None and obs[6 + axis] >= 0.9 * 0.25:
                t90 = q.time_s
            peak = max(peak, obs[6 + axis])
        assert t90 is not None and t90 <= ATTITUDE_RISE_TIME_90_S
        assert t90 >= 0.15  # a realistic bandwidth, not a jump
        assert peak < 0.25 * 1.10  # well damped


def test_tilt_and_yaw_rate_limits():
    q = Quadrotor()
    q.reset()
    run(q, (1.0, 1.0, 0.0), 2.0)
    assert math.hypot(q.roll, q.pitch) <= q.params.tilt_max_rad * 1.05
    q.reset()
    rates = []
    for _ in range(100):
        obs, *_ = q.step((0.0, 0.0, 3.0))
        rates.append(abs(obs[11]))
    assert max(rates) <= q.params.yaw_rate_max_rad_s + 1e-9
    run(q, (0.0, 0.0, 3.0), 3.0)
    assert q.yaw == pytest.approx(3.0, abs=0.01)


def test_determinism_with_a_seed():
    params = QuadrotorParams(disturbance_accel_std_m_s2=0.3, init_position_std_m=0.2)

    def episode(seed):
        q = Quadrotor(params, seed=seed)
        obs, _ = q.reset(seed=seed)
        traj = [obs]
        for k in range(300):
            obs, *_ = q.step((0.1 * math.sin(k / 50), 0.05, 0.0))
            traj.append(obs)
        return np.array(traj)

    a, b, c = episode(7), episode(7), episode(8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_collision_detected_at_an_obstacle():
    q = Quadrotor(obstacles=[(3.0, 0.0), (-4.0, -4.0, 0.5)])
    q.reset()
    terminated = False
    info = {}
    for _ in range(1000):
        _, _, terminated, _, info = q.step((0.0, -0.25, 0.0))  # nose down: fly north (+x)
        if terminated:
            break
    assert terminated and info["collision"] and info["obstacle"] == 0
    # first contact: body circle touches the 1 m-diameter cylinder
    assert 3.0 - 0.5 - q.params.body_radius_m - 0.1 < q.x <= 3.0 - 0.5 - q.params.body_radius_m + 0.05


def test_out_of_range_and_truncation():
    q = Quadrotor(bounds_m=10.0, max_episode_steps=3000)
    q.reset(options={"position": (9.5, 0.0)})
    info = {}
    for _ in range(500):
        _, _, terminated, truncated, info = q.step((0.0, -0.25, 0.0))
        if terminated:
            break
    assert info["out_of_range"] and not info["collision"]
    q.reset()
    truncated = False
    for _ in range(3000):
        _, _, terminated, truncated, _ = q.step((0.0, 0.0, 0.0))
    assert truncated and not terminated


def test_thrust_mode_hover_and_ground():
    q = Quadrotor(bounds_m=math.inf)
    q.reset()
    run(q, {"roll": 0.0, "pitch": 0.0, "yaw": 0.0, "thrust": 0.5}, 2.0)
    assert abs(q.altitude_m - 1.0) < 0.05 and abs(q.vz) < 0.05
    _, _, _, _, info = run(q, {"thrust": 0.0}, 3.0)
    assert info["on_ground"] and q.z == 0.0 and q.velocity.tolist() == [0.0, 0.0, 0.0]
    run(q, {"thrust": 0.3}, 1.0)  # below the weight: stays down
    assert q.on_ground
    run(q, (0.0, 0.0, 0.0, 2.0), 5.0)  # back to the altitude loop: climbs
    assert q.altitude_m == pytest.approx(2.0, abs=0.02)


def test_bad_inputs_raise_project_errors():
    with pytest.raises(MflcError):
        Quadrotor(QuadrotorParams(mass_kg=-1.0))
    q = Quadrotor()
    q.reset()
    with pytest.raises(ConfigError):
        q.step((0.0, 0.0))
    with pytest.raises(ConfigError):
        q.step((math.nan, 0.0, 0.0))
    with pytest.raises(ConfigError):
        q.reset(options={"bogus": 1})
