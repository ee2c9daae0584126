"""The MAVLink SITL stand-in vehicle against real MAVLink clients: MAVSDK 4 (asyncio), MAVProxy, pymavlink.

Every peer runs on loopback UDP ports found free by binding to port 0.  Every wait is bounded; the
timeouts are generous (a noisy 2-core CI machine), the expected durations are a few seconds each.
"""

from __future__ import annotations

import asyncio
import math
import os
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from hil_sim.mavlink_vehicle import FlightMode, MavlinkVehicle  # noqa: E402
from netutil import free_port  # noqa: E402

pytestmark = pytest.mark.mavlink

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def vehicle_port():
    """A vehicle running in real time, sending to a free port; yields (vehicle, port)."""
    port = free_port()
    vehicle = MavlinkVehicle(connection=f"udpout:127.0.0.1:{port}").start()
    try:
        yield vehicle, port
    finally:
        vehicle.close()


# ---------------------------------------------------------------------------------------------- MAVSDK
async def _poll(fn, pred, timeout_s: float, what: str, period_s: float = 0.1):
    """Await fn() until pred(value) holds; fail after timeout_s with the last value."""
    deadline = time.monotonic() + timeout_s
    value = None
    while time.monotonic() < deadline:
        value = await fn()
        if pred(value):
            return value
        await asyncio.sleep(period_s)
    pytest.fail(f"timed out after {timeout_s} s waiting for {what}; last value {value}")


def test_mavsdk_discovers_reads_telemetry_and_flies(vehicle_port):
    mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio")
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import Attitude, OffboardAsync
    from mavsdk.asyncio.plugins.param import ParamAsync
    from mavsdk.asyncio.plugins.telemetry import FlightMode as Fm
    from mavsdk.asyncio.plugins.telemetry import LandedState, TelemetryAsync

    vehicle, port = vehicle_port

    async def scenario():
        cfg = mavsdk_asyncio.Configuration.create_with_component_type(
            mavsdk_asyncio.ComponentType.GROUND_STATION)
        async with mavsdk_asyncio.Mavsdk(cfg) as sdk:
            await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
            drone = await sdk.first_autopilot(timeout_s=15.0)
            assert drone is not None, "MAVSDK did not discover the vehicle"
            assert await drone.autopilot_type() == mavsdk_asyncio.Autopilot.PX4
            tel, act = TelemetryAsync(drone), ActionAsync(drone)
            off, par = OffboardAsync(drone), ParamAsync(drone)

            # telemetry: position, attitude, armed, flight mode, health, landed state
            pos = await _poll(tel.position, lambda p: math.isfinite(p.latitude_deg), 10.0, "position")
            assert pos.latitude_deg == pytest.approx(vehicle.home_lat, abs=1e-5)
            assert pos.relative_altitude_m == pytest.approx(0.0, abs=0.05)
            att = await _poll(tel.attitude_euler, lambda a: math.isfinite(a.roll_deg), 10.0, "attitude")
            assert abs(att.roll_deg) < 1.0 and abs(att.pitch_deg) < 1.0
            assert await tel.armed() is False
            assert await tel.flight_mode() == Fm.HOLD
            await _poll(tel.health, lambda h: h.is_armable and h.is_global_position_ok, 10.0, "armable")
            await _poll(tel.landed_state, lambda s: s == LandedState.ON_GROUND, 10.0, "on ground")

            # parameters: read and write (and the write acts: it is the take-off altitude)
            assert await par.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(2.5)
            assert await par.get_param_int("SYS_AUTOSTART") == 4001
            await par.set_param_float("MIS_TAKEOFF_ALT", 2.0)
            assert await par.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(2.0)
            assert vehicle.get_param("MIS_TAKEOFF_ALT") == pytest.approx(2.0)
            assert await act.get_takeoff_altitude() == pytest.approx(2.0)

            # arm and take off
            await act.arm()
            await _poll(tel.armed, bool, 10.0, "armed")
            await act.takeoff()
            await _poll(tel.position, lambda p: p.relative_altitude_m > 1.9, 15.0, "take-off altitude")
            await _poll(tel.flight_mode, lambda m: m == Fm.HOLD, 10.0, "hold after take-off")
            assert await tel.in_air() is True
            start = (await tel.position_velocity_ned()).position
            assert -start.down_m == pytest.approx(2.0, abs=0.15)  # the take-off altitude we set

            # offboard attitude: nose down 10 deg, right 5 deg, thrust about hover, for 3 s
            await off.set_attitude(Attitude(5.0, -10.0, 0.0, 0.51))
            await off.start()
            await _poll(tel.flight_mode, lambda m: m == Fm.OFFBOARD, 10.0, "offboard")
            await asyncio.sleep(3.0)
            end = (await tel.position_velocity_ned()).position
            dn, de = end.north_m - start.north_m, end.east_m - start.east_m
            assert dn > 1.0, f"pitched nose down but moved {dn:.2f} m north"
            assert 0.1 < de < dn, f"rolled right by half the pitch but moved {de:.2f} m east"
            att = await tel.attitude_euler()
            assert att.pitch_deg == pytest.approx(-10.0, abs=1.5)
            await off.stop()
            await _poll(tel.flight_mode, lambda m: m == Fm.HOLD, 10.0, "hold after offboard")

            # land
            await act.land()
            await _poll(tel.landed_state, lambda s: s == LandedState.ON_GROUND, 20.0, "landed")
            assert vehicle.pose().on_ground
            await _poll(tel.armed, lambda a: not a, 10.0, "auto disarm after landing")

    asyncio.run(asyncio.wait_for(scenario(), timeout=50.0))


# ---------------------------------------------------------------------------------------------- MAVProxy
def test_mavproxy_connects_and_downloads_parameters(vehicle_port, tmp_path):
    exe = shutil.which("mavproxy.py", path=str(Path(sys.executable).parent)) or shutil.which("mavproxy.py")
    if exe is None:
        pytest.skip("mavproxy.py not installed")
    vehicle, port = vehicle_port
    env = dict(os.environ, HOME=str(tmp_path))
    proc = subprocess.Popen([sys.executable, exe, f"--master=udpin:127.0.0.1:{port}", "--non-interactive",
                             "--no-state"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=tmp_path, env=env, stdin=subprocess.DEVNULL)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)  # type: ignore[arg-type]
    reader.start()
    try:
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and not any("Received" in ln for ln in lines):
            time.sleep(0.1)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
        reader.join(timeout=5)
    out = "".join(lines)
    assert "Detected vehicle 1:1" in out, out
    assert f"Received {len(vehicle.param_names)} parameters" in out, out
    assert "fence breach" not in out


# ---------------------------------------------------------------------------------------------- pymavlink
class _Client:
    """A bare pymavlink ground station on udpin, with the vehicle stepped by hand (lockstep)."""

    def __init__(self, vehicle: MavlinkVehicle, port: int) -> None:
        self.vehicle = vehicle
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255,
                                               source_component=190)
        self.mav = mavlink2.MAVLink(self.conn, srcSystem=255, srcComponent=190)
        self.raw: list[bytes] = []
        self.inbox: list = []  # received, not yet consumed by wait()

    def pump(self, steps: int = 1) -> None:
        for _ in range(steps):
            self.vehicle.step(wait_for_message_s=0.002)
            while True:
                data = self.conn.recv()
                if not data:
                    break
                self.raw.append(bytes(data))
                self.inbox.extend(self.mav.parse_buffer(bytearray(data)) or [])

    def wait(self, mtype: str, pred=lambda m: True, steps: int = 300):
        """The next message of that type (and predicate) in arrival order, stepping the vehicle."""
        for _ in range(steps + 1):
            for i, m in enumerate(self.inbox):
                if m.get_type() == mtype and pred(m):
                    del self.inbox[: i + 1]
                    return m
            self.inbox = [m for m in self.inbox if m.get_type() != mtype]
            self.pump()
        pytest.fail(f"no {mtype} within {steps} steps")

    def close(self) -> None:
        self.conn.close()


@pytest.fixture
def lockstep():
    port = free_port()
    vehicle = MavlinkVehicle(connection=f"udpout:127.0.0.1:{port}")
    client = _Client(vehicle, port)
    try:
        client.wait("HEARTBEAT")  # the vehicle's first heartbeat also gives the client its address
        yield vehicle, client
    finally:
        client.close()
        vehicle.close()


def test_heartbeat_is_px4_quadrotor_mavlink2(lockstep):
    vehicle, client = lockstep
    hb = client.wait("HEARTBEAT")
    assert hb.type == mavlink2.MAV_TYPE_QUADROTOR and hb.autopilot == mavlink2.MAV_AUTOPILOT_PX4
    assert hb.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == (4 << 16) | (3 << 24)  # AUTO LOITER = Hold
    assert all(frame[0] == 0xFD for frame in client.raw)  # every frame is MAVLink 2
    client.mav.mission_request_list_send(1, 1, mavlink2.MAV_MISSION_TYPE_MISSION)
    mc = client.wait("MISSION_COUNT")
    assert mc.count == 0 and (mc.target_system, mc.target_component) == (255, 190)


def test_params_bytewise_ints_request_message_and_ftp_nak(lockstep):
    vehicle, client = lockstep
    client.mav.param_request_read_send(1, 1, b"SYS_AUTOSTART", -1)
    pv = client.wait("PARAM_VALUE", lambda m: m.param_id == "SYS_AUTOSTART")
    assert pv.param_type == mavlink2.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 4001
    assert pv.param_count == len(vehicle.param_names)
    client.mav.param_set_send(1, 1, b"MPC_TILTMAX_AIR", 15.0, mavlink2.MAV_PARAM_TYPE_REAL32)
    pv = client.wait("PARAM_VALUE", lambda m: m.param_id == "MPC_TILTMAX_AIR")
    assert pv.param_value == pytest.approx(15.0)
    assert vehicle.plant.params.tilt_max_rad == pytest.approx(math.radians(15.0))
    # AUTOPILOT_VERSION on request, with an ACK addressed to us
    client.mav.command_long_send(1, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0, 148, *([math.nan] * 6))
    ack = client.wait("COMMAND_ACK")
    assert ack.command == mavlink2.MAV_CMD_REQUEST_MESSAGE and ack.result == mavlink2.MAV_RESULT_ACCEPTED
    assert (ack.target_system, ack.target_component) == (255, 190)
    av = client.wait("AUTOPILOT_VERSION")
    assert av.capabilities & mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    # MAVLink FTP: OpenFileRO of the parameter file is refused with a NAK (no FTP here)
    name = b"@PARAM/param.pck"
    hdr = struct.pack("<HBBBBBBI", 7, 0, 4, len(name), 0, 0, 0, 0)
    payload = list(hdr + name) + [0] * (251 - len(hdr) - len(name))
    client.mav.file_transfer_protocol_send(0, 1, 1, payload)
    ftp = client.wait("FILE_TRANSFER_PROTOCOL")
    seq, _session, opcode, size, req_opcode = struct.unpack_from("<HBBBB", bytes(ftp.payload))
    assert (seq, opcode, size, req_opcode) == (8, 129, 1, 4)
    assert (ftp.target_system, ftp.target_component) == (255, 190)
    # an unknown message id is refused, not ignored
    client.mav.command_long_send(1, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0, 60000, *([math.nan] * 6))
    ack = client.wait("COMMAND_ACK")
    assert ack.result == mavlink2.MAV_RESULT_UNSUPPORTED


def test_offboard_needs_setpoints_and_falls_back_to_hold(lockstep):
    vehicle, client = lockstep
    # set mode offboard without set points: denied
    client.mav.command_long_send(1, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, 129, 6, 0, *([math.nan] * 4))
    ack = client.wait("COMMAND_ACK")
    assert ack.result == mavlink2.MAV_RESULT_DENIED
    # arm, take off over MAVLink (lockstep, about 2 s simulated)
    client.mav.command_long_send(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, *([math.nan] * 6))
    assert client.wait("COMMAND_ACK").result == mavlink2.MAV_RESULT_ACCEPTED
    client.mav.command_long_send(1, 1, mavlink2.MAV_CMD_NAV_TAKEOFF, 0, *([math.nan] * 7))
    assert client.wait("COMMAND_ACK").result == mavlink2.MAV_RESULT_ACCEPTED
    for _ in range(600):
        client.pump()
        if vehicle.mode is FlightMode.HOLD and vehicle.pose().altitude_m > 2.3:
            break
    assert vehicle.pose().altitude_m == pytest.approx(2.5, abs=0.15)
    # stream attitude set points, switch to offboard
    q = [math.cos(-0.05), 0.0, math.sin(-0.05), 0.0]  # pitch -0.1 rad
    for _ in range(5):
        client.mav.set_attitude_target_send(0, 1, 1, 7, q, 0, 0, 0, 0.5)
        client.pump()
    client.mav.command_long_send(1, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, 129, 6, 0, *([math.nan] * 4))
    assert client.wait("COMMAND_ACK").result == mavlink2.MAV_RESULT_ACCEPTED
    assert vehicle.mode is FlightMode.OFFBOARD
    for _ in range(20):
        client.mav.set_attitude_target_send(0, 1, 1, 7, q, 0, 0, 0, 0.5)
        client.pump(5)
    assert vehicle.mode is FlightMode.OFFBOARD
    assert vehicle.pose().attitude[1] == pytest.approx(-0.1, abs=0.01)
    assert vehicle.pose().velocity_ned[0] > 0.5
    # stop streaming: after COM_OF_LOSS_T = 0.5 s of simulated time the vehicle holds and says so
    client.pump(40)
    assert vehicle.mode is FlightMode.OFFBOARD
    text = client.wait("STATUSTEXT", lambda m: "offboard" in m.text.lower(), steps=20)
    assert vehicle.mode is FlightMode.HOLD and text.severity == mavlink2.MAV_SEVERITY_WARNING
    client.pump(300)
    hb = client.wait("HEARTBEAT")
    assert hb.custom_mode == (4 << 16) | (3 << 24)
    assert math.hypot(*vehicle.pose().velocity_ned[:2]) < 0.2  # braked and holding


def test_lockstep_is_deterministic_and_pose_matches_plant():
    def flight():
        v = MavlinkVehicle(connection=f"udpout:127.0.0.1:{free_port()}")
        try:
            assert v.arm() == mavlink2.MAV_RESULT_ACCEPTED
            assert v.takeoff(1.0) == mavlink2.MAV_RESULT_ACCEPTED
            for _ in range(300):
                v.step()
            v.set_attitude_target(0.1, 0.0, 0.0, thrust=None)  # altitude-holding extension
            assert v.set_mode("offboard") == mavlink2.MAV_RESULT_ACCEPTED
            poses = []
            for _ in range(200):
                v.set_attitude_target(0.1, 0.0, 0.0, thrust=None)
                poses.append(v.step())
            return poses
        finally:
            v.close()

    a, b = flight(), flight()
    assert a == b
    last = a[-1]
    assert last.mode == "OFFBOARD" and last.armed
    assert last.altitude_m == pytest.approx(1.0, abs=0.05)
    assert last.velocity_ned[1] > 1.0  # rolled right: east


def test_cli_runs_the_vehicle_alone():
    port = free_port()
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), str(REPO / "host"),
                                                       os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, "-m", "hil_sim.mavlink_vehicle", "--out",
                             f"udpout:127.0.0.1:{port}", "--duration", "2"], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=20)
        assert hb is not None and hb.autopilot == mavlink2.MAV_AUTOPILOT_PX4
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
        conn.close()


def test_offboard_position_setpoint_and_return_to_launch():
    v = MavlinkVehicle(connection=f"udpout:127.0.0.1:{free_port()}", streams=False)
    try:
        v.arm()
        v.takeoff(1.5)
        for _ in range(400):
            v.step()
        assert v.mode is FlightMode.HOLD
        mask = 0b110111111000  # position only
        sp = mavlink2.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, mavlink2.MAV_FRAME_LOCAL_NED, mask, 3.0, -2.0, -1.5, 0, 0, 0, 0, 0, 0, 0, 0)
        v.handle_message(sp)
        assert v.set_mode("offboard") == mavlink2.MAV_RESULT_ACCEPTED
        for _ in range(1000):
            v.handle_message(sp)
            pose = v.step()
        assert pose.position_ned == pytest.approx((3.0, -2.0, -1.5), abs=0.1)
        assert v.set_mode("rtl") == mavlink2.MAV_RESULT_ACCEPTED
        for _ in range(3000):
            pose = v.step()
            if not pose.armed:
                break
        assert pose.on_ground and not pose.armed
        assert math.hypot(*pose.position_ned[:2]) < 0.35
    finally:
        v.close()


def test_signing_rejects_unsigned_commands():
    key = bytes(range(32))
    port = free_port()
    vehicle = MavlinkVehicle(connection=f"udpout:127.0.0.1:{port}", signing_key=key)
    client = _Client(vehicle, port)
    try:
        hb = client.wait("HEARTBEAT")
        assert client.raw[-1][2] & 0x01  # incompat flag: signed
        client.mav.command_long_send(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, *([math.nan] * 6))
        client.pump(30)
        assert not vehicle.armed and not [m for m in client.inbox if m.get_type() == "COMMAND_ACK"]
        client.mav.signing.secret_key = key
        client.mav.signing.sign_outgoing = True
        client.mav.signing.link_id = 3
        client.mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
        client.mav.command_long_send(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, *([math.nan] * 6))
        assert client.wait("COMMAND_ACK").result == mavlink2.MAV_RESULT_ACCEPTED
        assert vehicle.armed and hb is not None
    finally:
        client.close()
        vehicle.close()


def test_reset_starts_an_episode_in_the_air_and_reports_collisions():
    from hil_sim.plants.quadrotor import Quadrotor

    plant = Quadrotor(obstacles=[(2.0, 0.0)], bounds_m=10.0)
    v = MavlinkVehicle(plant, f"udpout:127.0.0.1:{free_port()}", streams=False)
    try:
        for _ in range(10):
            v.step()
        t = v.time_s
        pose = v.reset(options={"position": (-1.0, 0.0), "altitude_m": 1.0})
        assert pose.armed and pose.mode == "HOLD" and not pose.on_ground
        assert pose.position_ned == pytest.approx((-1.0, 0.0, -1.0))
        assert v.time_s == pytest.approx(t)  # the vehicle clock keeps running
        for _ in range(100):
            pose = v.step()
        assert pose.position_ned == pytest.approx((-1.0, 0.0, -1.0), abs=0.02)  # holds there
        v.set_attitude_target(0.0, -0.2, 0.0)  # nose down, altitude held: fly north into the obstacle
        assert v.set_mode("offboard") == mavlink2.MAV_RESULT_ACCEPTED
        for _ in range(500):
            v.set_attitude_target(0.0, -0.2, 0.0)
            pose = v.step()
            if pose.collision:
                break
        assert pose.collision and not pose.out_of_range
        assert pose.altitude_m == pytest.approx(1.0, abs=0.05)
    finally:
        v.close()
