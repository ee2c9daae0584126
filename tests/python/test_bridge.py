"""HIL bridge (hil_sim/bridge.py): plants against the native firmware and the QEMU STM32F405 image.

What is checked: lockstep moves one sensor frame in and one actuator frame out per tick, in order, tick
numbers echoed across the 16-bit wrap, a duplicated sensor frame is answered without a second tick; two runs with the same seeds are
identical and another noise seed changes only the noise stream; without heartbeats the firmware's failsafe
engages on exactly the failsafe_ticks-th silent tick (0 V, flag, TEXT) and releases on the next heartbeat;
real-time mode reports its jitter figures (measured, never asserted on time); the CLI. Robot and drone
bridges run against the firmware once it accepts those designs (else skipped with the reason), and their
plant-side halves (command execution, the MAVLink set point path, frames) are tested without firmware.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time

import numpy as np
import pytest

from conftest import build_dir, need
from netutil import free_port
from hil_sim.bridge import CartBridge, DroneBridge, RobotBridge, enu_from_ned, ned_from_enu
from hil_sim.plants.cart_pendulum import CartPendulum, wrap_angle
from hil_sim.plants.robot import FieldMap, MobileRobot, Obstacle
from hil_sim.sensors import SensorModel
from mflc.errors import ConfigError
from mflc.link.client import FirmwareRefused, open_firmware
from mflc.protocol import messages as M

NOISE_STD = np.array([2e-3, 2e-2, 2e-3, 2e-2])
REPLY_TIMEOUT_S = 10.0  # per reply: generous, so a loaded 2-core machine slows the tests but does not fail them


def _open(conn: str):
    fw = open_firmware(conn)
    fw.timeout = REPLY_TIMEOUT_S
    return fw
EVT_FAILSAFE_ENTERED, EVT_FAILSAFE_RELEASED = 2, 3


def _native() -> str:
    need(build_dir("native") / "mflc_fw", "native firmware")
    return "native"


def _qemu() -> str:
    if shutil.which(os.environ.get("MFLC_QEMU", "qemu-system-arm")) is None:
        if os.environ.get("MFLC_REQUIRE_BUILDS") == "1":
            pytest.fail("qemu-system-arm not installed")
        pytest.skip("qemu-system-arm not installed")
    need(build_dir("stm32") / "mflc_fw.elf", "STM32F405 firmware image")
    return "qemu"


@pytest.fixture(params=["native", pytest.param("qemu", marks=pytest.mark.qemu)])
def firmware(request):
    conn = _native() if request.param == "native" else _qemu()
    fw = _open(conn)
    yield fw
    fw.close()


@pytest.fixture
def native_fw():
    fw = _open(_native())
    yield fw
    fw.close()


def _cart_run(conn: str, n: int, noise_seed: int | None, fw_seed: int = 7, start_tick: int = 0):
    """A fresh firmware, roulette with fw_seed, noisy sensors: per tick (true obs before, measured, act, exps)."""
    fw = _open(conn)
    try:
        fw.set_mode(M.Mode.LOCKSTEP, M.Policy.ROULETTE, seed=fw_seed)
        sensors = None if noise_seed is None else SensorModel(4, noise_std=NOISE_STD, seed=noise_seed)
        b = CartBridge(CartPendulum(), fw, sensors, start_tick=start_tick)
        rows = []
        for _ in range(n):
            before = np.array(b.obs)
            obs, act, exps, info = b.step()
            rows.append((before, info["measured"], (act.tick, act.volts, act.section, act.flags),
                         [(e.tick, e.state, e.action, e.next_state, e.next_action, e.events, tuple(e.raw)) for e in exps],
                         obs.copy()))
        return rows
    finally:
        fw.close()


# ---------------------------------------------------------------------------------------------- lockstep


def test_lockstep_in_order_across_the_wrap(firmware):
    """N frames in, N out, each echoing its tick; the counter starts 40 below 65535 and wraps."""
    firmware.set_mode(M.Mode.LOCKSTEP, M.Policy.GREEDY, seed=1)
    start = 65535 - 40
    b = CartBridge(CartPendulum(), firmware, start_tick=start)
    n = 120
    ticks = []
    stats = b.run_lockstep(n, lambda r: ticks.append((r.info["tick"], r.act.tick)), stop_on_terminated=False)
    assert stats.ticks == n and len(ticks) == n
    want = [(start + i) & 0xFFFF for i in range(n)]
    assert [t for t, _ in ticks] == want and [t for _, t in ticks] == want
    assert 0 in want and 65535 in want  # the wrap was crossed
    assert b.tick_no == start + n
    assert firmware.drain((M.ActCartMsg,)) == []  # nothing left over: no duplicate frame
    assert b.heartbeats_sent == math.ceil(n / b.heartbeat_every)
    print(f"\n{firmware.info.board}: lockstep {stats.steps_per_s:.0f} steps/s through the bridge")


def test_a_duplicated_sensor_frame_is_answered_not_ticked_again():
    """A stray copy of the last tick's sensor frame (v1 ran a second tick on it): the firmware answers it from the
    actuator frame it kept, the bridge discards that late copy, and the trajectory is the one without it."""

    def run(dup: bool) -> list:
        fw = _open(_native())
        try:
            fw.set_mode(M.Mode.LOCKSTEP, M.Policy.ROULETTE, seed=1)
            b = CartBridge(CartPendulum(), fw)
            rows = [(r.act.tick, r.act.volts, r.act.flags) for r in (b.step() for _ in range(5))]
            if dup:
                fw.send(M.HilCartMsg(tick=4, x=0, xdot=0, theta=31416, omega=0))
            rows += [(r.act.tick, r.act.volts, r.act.flags) for r in (b.step() for _ in range(20))]
            if dup:
                assert fw.stats.repeated_acts >= 1  # the copy (and any resend of a loaded machine)
            return rows
        finally:
            fw.close()

    assert run(True) == run(False)


def test_same_seeds_same_trajectory_and_another_noise_seed_changes_only_the_noise():
    conn = _native()
    n = 250
    a = _cart_run(conn, n, noise_seed=11)
    b = _cart_run(conn, n, noise_seed=11)
    for ra, rb in zip(a, b):
        assert np.array_equal(ra[0], rb[0]) and np.array_equal(ra[1], rb[1]) and ra[2] == rb[2] and ra[3] == rb[3]
    assert sum(len(r[3]) for r in a) > 0  # decisions were taken (and streamed) along the way
    c = _cart_run(conn, n, noise_seed=12)
    assert np.array_equal(a[0][0], c[0][0])  # same plant start
    # the noise (measured - true) is exactly the sensor model's own stream for its seed: nothing else random
    for seed, run in ((11, a), (12, c)):
        rng = np.random.default_rng(seed)
        for before, measured, *_ in run:
            d = measured - before
            d[2] = wrap_angle(float(d[2]))
            assert d == pytest.approx(rng.normal(0.0, 1.0, 4) * NOISE_STD, abs=1e-9)
    assert not np.array_equal(a[0][1], c[0][1])  # other noise
    assert any(ra[2][1] != rc[2][1] for ra, rc in zip(a, c))  # the loop closes on the measurements


@pytest.mark.qemu
def test_native_and_qemu_agree_bit_for_bit():
    """The same firmware sources on the host and on the MCU model: same seeds, same frames."""
    qemu, native = _qemu(), _native()
    a = _cart_run(native, 150, noise_seed=3, start_tick=65500)
    b = _cart_run(qemu, 150, noise_seed=3, start_tick=65500)
    assert [r[2] for r in a] == [r[2] for r in b]
    assert [r[3] for r in a] == [r[3] for r in b]


# ---------------------------------------------------------------------------------------------- failsafe


def test_failsafe_engages_after_exactly_failsafe_ticks_and_releases_on_the_next_heartbeat(native_fw):
    k = 20
    native_fw.set_params({"failsafe_ticks": k, "failsafe_mode": 0, "track_min": -10.0, "track_max": 10.0})
    native_fw.set_mode(M.Mode.LOCKSTEP, M.Policy.GREEDY, seed=1)
    b = CartBridge(CartPendulum(), native_fw, heartbeat_every=5)
    log = []
    for _ in range(12):
        log.append(b.step().info)
    assert not any(i["failsafe"] for i in log)
    last_hb = max(i for i, inf in enumerate(log) if inf["heartbeat"])
    b.heartbeats = False
    while len(log) < last_hb + k + 5:
        log.append(b.step().info)
    flagged = [i for i, inf in enumerate(log) if inf["failsafe"]]
    # the heartbeat went in the same write as frame last_hb: that frame is the 1st silent tick, so the
    # k-th silent tick is last_hb + k - 1, and it is the first with the failsafe
    first = last_hb + k - 1
    assert flagged == list(range(first, len(log)))
    for inf in log[first:]:
        assert inf["volts"] == 0.0 and inf["section"] == 5
    assert log[first - 1]["volts"] != 0.0 or log[first - 1]["section"] != 5
    texts = [(i, t.code) for i, inf in enumerate(log) for t in inf["texts"]]
    entered = [i for i, c in texts if c == EVT_FAILSAFE_ENTERED]
    assert len(entered) == 1 and entered[0] in (first, first + 1)  # sent right after the tick's actuator frame
    b.heartbeats = True
    r = b.step()
    assert r.info["heartbeat"] and not r.info["failsafe"]
    log.append(r.info)
    log.append(b.step().info)
    released = [c for inf in log[-2:] for t in inf["texts"] for c in [t.code] if c == EVT_FAILSAFE_RELEASED]
    assert released == [EVT_FAILSAFE_RELEASED]
    assert not log[-1]["failsafe"]


# ---------------------------------------------------------------------------------------------- real time


def test_realtime_reports_jitter_and_lockstep_resumes(native_fw):
    b = CartBridge(CartPendulum(), native_fw)
    native_fw.set_mode(M.Mode.LOCKSTEP, M.Policy.GREEDY, seed=1)
    b.run_lockstep(10)
    st = b.run_realtime(2.0)
    print(f"\nreal time 2 s, the plant on the firmware's clock: {st.as_dict()}")
    # one plant period per control tick the firmware ran, each answered by the next reading (plus the first one)
    assert st.plant_clock == "firmware" and st.periods == 200 and st.sent == 201
    assert st.received >= st.periods and st.answered > 0
    assert all(math.isfinite(v) for v in (st.jitter_median_ms, st.jitter_p99_ms, st.interval_mean_ms))
    # on the wall clock: a period per 10 ms, whatever the firmware did
    st = b.run_realtime(1.0, plant_clock="wall")
    assert st.plant_clock == "wall" and st.periods == st.sent == 100 and st.received > 0
    with pytest.raises(ConfigError, match="plant_clock"):
        b.run_realtime(0.1, plant_clock="sitl")
    # back in lockstep with no stale frames in the way
    t0 = b.tick_no
    r = b.step()
    assert r.act.tick == t0 & 0xFFFF


def test_cli_cart_lockstep(capsys):
    from hil_sim.__main__ import main

    _native()
    assert main(["cart", "--firmware", "native", "--seconds", "0.5", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["mode"] == "lockstep" and out["link"]["ticks"] == 50 and out["board"] == "POSIX"


# ---------------------------------------------------------------------------------------------- robot


class _NoFirmware:
    """Stands in for a FirmwareClient where only the plant side of a bridge is exercised."""

    on_text = None


def test_robot_bridge_executes_a_command_over_ticks_and_reports_done():
    robot = MobileRobot(seed=1, tracker_params=None)
    b = RobotBridge(robot, _NoFirmware(), goal=(3.0, 0.0))
    assert b.hil_frame().flags & 1  # nothing to do yet: "previous command done"
    b._apply(M.ActRobotMsg(tick=0, rotation=5000, travel=300, flags=8))  # 0.5 rad, 0.3 m
    ticks = 1
    while b.command is not None and ticks < 500:
        b._apply(M.ActRobotMsg(tick=ticks, rotation=5000, travel=300, flags=0))  # held, not new
        ticks += 1
    x, y, h = robot.pose
    assert h == pytest.approx(0.5, abs=2e-3)
    assert (x, y) == pytest.approx((0.3 * math.cos(0.5), 0.3 * math.sin(0.5)), abs=2e-3)
    assert 20 < ticks < 300 and b.hil_frame().flags & 1


def test_robot_bridge_frames_from_the_tracked_pose_and_stops_on_contact():
    field = FieldMap(obstacles=(Obstacle(0.8, 0.0, 0.2),))
    robot = MobileRobot(field_map=field, seed=2)
    b = RobotBridge(robot, _NoFirmware(), goal=(0.0, 2.0))
    f = b.hil_frame()
    assert f.goal_dist * 1e-3 == pytest.approx(2.0, abs=0.06)  # tracker noise, 1.5 cm std
    assert f.goal_bearing * 1e-4 == pytest.approx(math.pi / 2, abs=0.15)
    assert f.obst_dist * 1e-3 == pytest.approx(0.8 - 0.2 - 0.19, abs=0.06) and abs(f.obst_bearing) < 1500
    b._apply(M.ActRobotMsg(tick=0, rotation=0, travel=500, flags=8))  # drive into the obstacle
    for t in range(300):
        b._apply(M.ActRobotMsg(tick=t + 1, rotation=0, travel=500, flags=0))
        if b.collision:
            break
    assert b.collision and b.command is None and b.hil_frame().flags == 3
    b._apply(M.ActRobotMsg(tick=999, rotation=0, travel=500, flags=8 | 1))  # failsafe wins: no command
    assert b.command is None


def _design_or_skip(fw, name: str) -> None:
    try:
        fw.set_param("design", float(getattr(M.Design, name)))
    except FirmwareRefused as e:
        msg = f"the firmware does not run {name} ({e})"
        if os.environ.get("MFLC_REQUIRE_BUILDS") == "1":
            pytest.fail(msg)  # CI builds every design: a refusal there is a regression, not a skip
        pytest.skip(msg)


def test_robot_lockstep_with_the_firmware(native_fw):
    _design_or_skip(native_fw, "D3_ROBOT")
    field = FieldMap(obstacles=(Obstacle(2.0, 1.0, 0.3),))
    robot = MobileRobot(field_map=field, seed=3)
    native_fw.set_mode(M.Mode.LOCKSTEP, M.Policy.ROULETTE, seed=5)
    native_fw.episode(1, 1, target=(4.0, 0.0))
    b = RobotBridge(robot, native_fw, goal=(4.0, 0.0), start_tick=65500)
    seen = []
    b.run_lockstep(600, lambda r: seen.append(r.act.tick), stop_on_terminated=False)
    assert seen == [(65500 + i) & 0xFFFF for i in range(600)]
    assert b.commands >= 3  # the firmware decided again whenever a command was done
    assert np.hypot(*robot.pose[:2]) > 0.05  # and the robot moved


def test_robot_realtime_with_the_firmware(native_fw):
    _design_or_skip(native_fw, "D3_ROBOT")
    robot = MobileRobot(seed=4)
    native_fw.set_mode(M.Mode.LOCKSTEP, M.Policy.ROULETTE, seed=5)
    native_fw.episode(1, 1, target=(4.0, 0.0))
    b = RobotBridge(robot, native_fw, goal=(4.0, 0.0))
    st = b.run_realtime(1.5, policy=M.Policy.ROULETTE, seed=5)
    assert st.received > 0 and b.commands >= 1


# ---------------------------------------------------------------------------------------------- drone


def test_frames_enu_ned_round_trip():
    pos, vel, att = enu_from_ned((1.0, 2.0, -3.0), (0.1, 0.2, -0.3), (0.1, 0.2, 0.3))
    assert pos == (2.0, 1.0, 3.0) and vel == pytest.approx((0.2, 0.1, 0.3))
    assert att == pytest.approx((0.1, -0.2, math.pi / 2 - 0.3))
    assert ned_from_enu(att) == pytest.approx((0.1, 0.2, 0.3))


def _builtin_vehicle():
    from hil_sim.mavlink_vehicle import MavlinkVehicle
    from hil_sim.plants.quadrotor import Quadrotor

    port = free_port()
    v = MavlinkVehicle(Quadrotor(seed=1, bounds_m=10.0), f"udpout:127.0.0.1:{port}", streams=False)
    v.reset(options={"position": (0.0, 0.0), "altitude_m": 1.0})
    return v


def test_drone_setpoints_reach_the_builtin_vehicle_through_mavlink():
    """ACT_DRONE -> SET_ATTITUDE_TARGET (wire-encoded) -> the vehicle flies it in offboard, altitude held."""
    v = _builtin_vehicle()
    try:
        b = DroneBridge(v, _NoFirmware())
        b.set_mode_offboard()
        v.step()
        assert v.pose().mode == "OFFBOARD"
        act = M.ActDroneMsg(tick=0, att=(0, -1500, 0), thrust=32768, flags=8)  # pitch -0.15 rad: nose down
        for _ in range(150):
            b._send(b.attitude_target(act))
            b.pose = v.step()
        f = b.hil_frame()
        assert f.pos[0] > 500 and abs(f.pos[1]) < 50  # flew north (+x, NED) ...
        assert f.pos[2] == pytest.approx(-1000, abs=60)  # ... at 1 m (z down)
        assert f.att[1] * 1e-4 == pytest.approx(-0.15, abs=0.01)
        b_enu = DroneBridge(v, _NoFirmware(), frame="enu")
        g = b_enu.hil_frame()
        assert g.pos[1] == f.pos[0] and g.pos[2] == -f.pos[2]  # the same place as x east, y north, z up
    finally:
        v.close()


def test_drone_lockstep_with_the_firmware_is_deterministic(native_fw):
    _design_or_skip(native_fw, "D2_DRONE")
    conn = "native"

    def run():
        fw = _open(conn)
        v = _builtin_vehicle()
        try:
            fw.set_param("design", float(M.Design.D2_DRONE))
            fw.set_mode(M.Mode.LOCKSTEP, M.Policy.ROULETTE, seed=9)
            fw.episode(1, 1, target=(6.0, 4.0))
            b = DroneBridge(v, fw, start_tick=65400)
            b.set_mode_offboard()
            out = []
            b.run_lockstep(400, lambda r: out.append((r.act.tick, tuple(r.act.att), r.act.flags,
                                                      r.obs.position_ned)), stop_on_terminated=False)
            return out, v.pose().mode
        finally:
            v.close()
            fw.close()

    a, mode = run()
    assert [t for t, *_ in a] == [(65400 + i) & 0xFFFF for i in range(400)]
    assert mode == "OFFBOARD" and sum(1 for _, _, f, _ in a if f & 8) >= 3  # a decision every second
    assert math.hypot(*a[-1][3][:2]) > 0.2  # the angles moved the vehicle
    b, _ = run()
    assert a == b


@pytest.mark.mavlink
def test_drone_realtime_against_a_sitl_over_udp(native_fw):
    """The external-SITL path: the built-in vehicle runs on its own in real time and the bridge only has
    its MAVLink URL (as with PX4: udpin), firmware in FREE_RUN."""
    from hil_sim.mavlink_vehicle import MavlinkVehicle
    from hil_sim.plants.quadrotor import Quadrotor

    _design_or_skip(native_fw, "D2_DRONE")
    native_fw.episode(1, 1, target=(6.0, 4.0))
    port = free_port()
    v = MavlinkVehicle(Quadrotor(seed=1, bounds_m=10.0), f"udpout:127.0.0.1:{port}")
    v.reset(options={"position": (0.0, 0.0), "altitude_m": 1.0})
    v.set_param("COM_OF_LOSS_T", 5.0)  # a stalled test machine must not end offboard
    v.start()
    b = None
    try:
        b = DroneBridge(f"udpin:127.0.0.1:{port}", native_fw, connect_timeout_s=10)
        for _ in range(20):  # PX4 wants set points streaming before it accepts offboard
            b._read_external()
            b._send(b.attitude_target(None))
            time.sleep(0.01)
        b.set_mode_offboard()
        st = b.run_realtime(2.0, policy=M.Policy.ROULETTE, seed=3)
        print(f"\ndrone over MAVLink, real time: {st.as_dict()}")
        assert st.received > 0 and b.setpoints_sent == st.periods > 0
        pose = v.pose()
        assert pose.mode == "OFFBOARD" and pose.armed
        assert pose.altitude_m == pytest.approx(1.0, abs=0.3)  # the bridge's altitude hold
        assert b._have  # LOCAL_POSITION_NED / ATTITUDE arrived
    finally:
        if b is not None:
            b.close()
        v.close()



def test_cli_cart_realtime(capsys):
    from hil_sim.__main__ import main

    _native()
    assert main(["cart", "--firmware", "native", "--seconds", "0.5", "--realtime", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["mode"] == "realtime" and out["link"]["periods"] == 50 and out["link"]["received"] > 0


def test_cli_drone_lockstep(capsys, native_fw):
    from hil_sim.__main__ import main

    _design_or_skip(native_fw, "D2_DRONE")
    assert main(["drone", "--seconds", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["mode"] == "lockstep" and out["link"]["ticks"] == 100 and out["vehicle_mode"] == "OFFBOARD"
    assert out["decisions"] >= 1
