"""A MAVLink 2 SITL stand-in vehicle: the chapter 3.3 quadrotor behind a PX4-like MAVLink interface.

Real MAVLink clients (MAVSDK, MAVProxy, QGroundControl, pymavlink scripts) discover it as a PX4
quadrotor, read its telemetry and parameters, and fly it: arm, take off, hold, offboard attitude /
position / velocity set points, land, return to launch.  The HIL bridge drives the same object in
lockstep through :meth:`MavlinkVehicle.step` and reads the truth through :meth:`MavlinkVehicle.pose`.

Run it alone in real time (see ``docs/MAVLINK_VEHICLE.md``)::

    python -m hil_sim.mavlink_vehicle --out udpout:127.0.0.1:14540

Time is *simulation time*: one :meth:`~MavlinkVehicle.step` is 10 ms.  Every rate, timeout and time
stamp (heartbeat period, offboard-loss timeout, auto-disarm, ``time_boot_ms``) is counted in steps, so
the vehicle behaves the same in real time (:meth:`~MavlinkVehicle.start`) and in lockstep.

Frames: the plant is NED (see :mod:`hil_sim.plants.quadrotor`); ``LOCAL_POSITION_NED`` and
``SET_POSITION_TARGET_LOCAL_NED`` use the plant's frame as is (its origin plays PX4's EKF origin),
``GLOBAL_POSITION_INT`` puts that origin at ``home`` (lat, lon, alt AMSL) with a flat-earth projection,
``HOME_POSITION`` is where the vehicle last armed.  Telemetry is ground truth (no sensor noise).
"""

from __future__ import annotations

import argparse
import enum
import logging
import math
import select
import struct
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

# MAVLink 2 without touching the process environment (MAVLINK20): every link has its own v2 codec below and
# uses the mavfile only for bytes
from pymavlink import mavutil  # transport: udpin/udpout/tcp/serial URLs
from pymavlink.dialects.v20 import common as mavlink2  # codec: always MAVLink 2

from mflc.errors import ConfigError, LinkError

from .plants.quadrotor import Quadrotor, QuadrotorParams, wrap_pi

__all__ = ["FlightMode", "MavlinkVehicle", "VehiclePose", "main"]

log = logging.getLogger("hil_sim.mavlink_vehicle")

M = mavlink2  # enum constants live on the dialect module
EARTH_RADIUS_M = 6_378_137.0
DEFAULT_HOME = (47.397742, 8.545594, 488.0)  # lat [deg], lon [deg], alt AMSL [m]
FORCE_MAGIC = 21196  # param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces arm/disarm (PX4, ArduPilot)


class FlightMode(enum.Enum):
    """PX4 flight modes as (main mode, sub mode) of PX4's custom_mode (``main << 16 | sub << 24``)."""

    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    HOLD = (4, 3)  # AUTO_LOITER
    TAKEOFF = (4, 2)
    RTL = (4, 5)
    LAND = (4, 6)
    OFFBOARD = (6, 0)
    STABILIZED = (7, 0)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return (main << 16) | (sub << 24)

    @classmethod
    def from_px4(cls, main: int, sub: int) -> "FlightMode | None":
        if main == 4:
            sub_map = {
                0: cls.HOLD,
                1: cls.HOLD,
                2: cls.TAKEOFF,
                3: cls.HOLD,
                5: cls.RTL,
                6: cls.LAND,
                9: cls.LAND,
            }  # 1 READY and 9 PRECLAND are mapped to their closest kin
            return sub_map.get(sub)
        return {1: cls.MANUAL, 2: cls.ALTCTL, 3: cls.POSCTL, 6: cls.OFFBOARD, 7: cls.STABILIZED}.get(main)


@dataclass(frozen=True)
class VehiclePose:
    """Ground truth for the HIL path.  NED, SI units, angles in rad."""

    time_s: float
    position_ned: tuple[float, float, float]
    velocity_ned: tuple[float, float, float]
    attitude: tuple[float, float, float]  # roll, pitch, yaw
    body_rates: tuple[float, float, float]  # p, q, r
    altitude_m: float
    armed: bool
    mode: str
    landed_state: int  # MAV_LANDED_STATE
    on_ground: bool
    collision: bool = False  # the plant's info of the last step (obstacles, bounds of the plant)
    out_of_range: bool = False


# ---------------------------------------------------------------------------------------------------
# parameters: (name, MAV_PARAM_TYPE, default, unit/meaning); a few act on the simulation (see docs)
_R32 = M.MAV_PARAM_TYPE_REAL32
_I32 = M.MAV_PARAM_TYPE_INT32
_INT_TYPES = {
    M.MAV_PARAM_TYPE_UINT8,
    M.MAV_PARAM_TYPE_INT8,
    M.MAV_PARAM_TYPE_UINT16,
    M.MAV_PARAM_TYPE_INT16,
    M.MAV_PARAM_TYPE_UINT32,
    M.MAV_PARAM_TYPE_INT32,
}


def _default_params(plant: QuadrotorParams, system_id: int) -> list[tuple[str, int, float]]:
    return [
        ("BAT1_N_CELLS", _I32, 3),
        ("COM_DISARM_LAND", _R32, 2.0),  # s after landing; <= 0 disables
        ("COM_DISARM_PRFLT", _R32, 10.0),  # s armed on the ground without taking off; <= 0 disables
        ("COM_OF_LOSS_T", _R32, 0.5),  # s without offboard set points -> Hold
        ("COM_RC_IN_MODE", _I32, 4),  # 4 = no RC
        ("MAV_SYS_ID", _I32, system_id),
        ("MC_PITCH_P", _R32, 6.5),
        ("MC_ROLL_P", _R32, 6.5),
        ("MC_YAWRATE_MAX", _R32, math.degrees(plant.yaw_rate_max_rad_s)),  # deg/s
        ("MC_YAW_P", _R32, 2.8),
        ("MIS_TAKEOFF_ALT", _R32, 2.5),  # m above home
        ("MPC_LAND_SPEED", _R32, 0.7),  # m/s
        ("MPC_THR_HOVER", _R32, plant.hover_thrust),
        ("MPC_TILTMAX_AIR", _R32, math.degrees(plant.tilt_max_rad)),  # deg
        ("MPC_TKO_SPEED", _R32, 1.5),  # m/s
        ("MPC_XY_P", _R32, 0.95),  # 1/s
        ("MPC_XY_VEL_MAX", _R32, 5.0),  # m/s
        ("MPC_XY_VEL_P_ACC", _R32, 1.8),  # 1/s
        ("MPC_Z_VEL_MAX_DN", _R32, plant.descent_rate_max_m_s),  # m/s
        ("MPC_Z_VEL_MAX_UP", _R32, plant.climb_rate_max_m_s),  # m/s
        ("NAV_DLL_ACT", _I32, 0),
        ("SYS_AUTOSTART", _I32, 4001),  # generic quadcopter
        ("SYS_HITL", _I32, 0),
    ]


def _int_to_float_bits(v: int) -> float:
    return struct.unpack("<f", struct.pack("<i", int(v)))[0]


def _float_bits_to_int(f: float) -> int:
    return struct.unpack("<i", struct.pack("<f", f))[0]


# streams: message id -> default interval [s]
_DEFAULT_STREAMS = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 2.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 0.05,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 0.05,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.05,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.1,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 0.2,
    M.MAVLINK_MSG_ID_VFR_HUD: 0.25,
}
_ON_REQUEST_ONLY = {M.MAVLINK_MSG_ID_AUTOPILOT_VERSION}

_SENSORS = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_GPS
    | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | M.MAV_SYS_STATUS_AHRS
    | M.MAV_SYS_STATUS_SENSOR_BATTERY
)
_PREARM = M.MAV_SYS_STATUS_PREARM_CHECK

# MAVLink FTP (opcodes and errors of the FTP microservice)
_FTP_TERMINATE, _FTP_RESET = 1, 2
_FTP_ACK, _FTP_NAK = 128, 129
_FTP_ERR_FILE_NOT_FOUND, _FTP_ERR_UNKNOWN = 10, 8
_FTP_OPENS = {3, 4, 6, 13}  # ListDirectory, OpenFileRO, CreateFile, OpenFileWO


class _Link:
    """One transport (pymavlink mavfile) with its own MAVLink 2 codec."""

    def __init__(self, url: str, system_id: int, component_id: int, index: int) -> None:
        self.url = url
        try:
            self.conn = mavutil.mavlink_connection(
                url, source_system=system_id, source_component=component_id, autoreconnect=True
            )
        except Exception as e:  # pymavlink raises bare OSError/ValueError/SerialException
            raise LinkError(f"cannot open MAVLink connection {url!r}: {e}") from e
        self.mav = mavlink2.MAVLink(self.conn, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self.index = index

    def fileno(self) -> int | None:
        port = getattr(self.conn, "port", None)
        if port is not None and hasattr(port, "fileno"):
            try:
                return port.fileno()
            except (OSError, ValueError):
                return None
        fd = getattr(self.conn, "fd", None)
        return fd if isinstance(fd, int) else None

    def read_messages(self, max_reads: int = 256) -> list[Any]:
        out: list[Any] = []
        for _ in range(max_reads):
            try:
                data = self.conn.recv()
            except OSError:
                break
            if not data:
                break
            try:
                msgs = self.mav.parse_buffer(bytearray(data))
            except Exception:  # a malformed frame must never stop the vehicle
                log.debug("dropped malformed bytes on %s", self.url)
                continue
            if msgs:
                out.extend(m for m in msgs if m.get_type() not in ("BAD_DATA", "UNKNOWN"))
        return out

    def close(self) -> None:
        try:
            self.conn.close()
        except Exception:
            pass


class MavlinkVehicle:
    """The :class:`~hil_sim.plants.quadrotor.Quadrotor` as a PX4-like MAVLink 2 vehicle.

    Parameters
    ----------
    plant: the simulated quadrotor (its ``bounds_m``/obstacles only feed ``info``; the vehicle flies on).
    connection: a pymavlink URL (``udpout:host:port``, ``udpin:host:port``, ``tcp:host:port``, a serial
        device) or a sequence of them: streams go to every link, answers to the asking link.
    system_id, component_id: the vehicle's MAVLink ids (autopilot component 1).
    home: (lat deg, lon deg, alt AMSL m) of the local origin.
    signing_key: optional 32-byte MAVLink 2 signing key: outgoing frames are signed and unsigned
        incoming frames rejected (``allow_unsigned`` to accept them anyway).
    start_on_ground: reset the plant landed at the origin (default) instead of leaving its state.
    streams: send the telemetry streams (default); False sends only the 1 Hz heartbeat and answers,
        for a lockstep driver running far faster than real time that reads :meth:`pose` instead.
    """

    def __init__(
        self,
        plant: Quadrotor | None = None,
        connection: str | Sequence[str] = "udpout:127.0.0.1:14540",
        system_id: int = 1,
        component_id: int = 1,
        *,
        home: tuple[float, float, float] = DEFAULT_HOME,
        signing_key: bytes | None = None,
        allow_unsigned: bool = False,
        start_on_ground: bool = True,
        streams: bool = True,
    ) -> None:
        if not (1 <= system_id <= 255 and 1 <= component_id <= 255):
            raise ConfigError("system_id and component_id must be 1..255")
        self.plant = plant if plant is not None else Quadrotor(bounds_m=math.inf)
        if start_on_ground:
            self.plant.reset(options={"on_ground": True})
        self.system_id = system_id
        self.component_id = component_id
        self.home_lat, self.home_lon, self.home_alt = (float(v) for v in home)
        self.home_ned = (0.0, 0.0, 0.0)
        self._base_plant_params = self.plant.params
        urls = [connection] if isinstance(connection, str) else list(connection)
        if not urls:
            raise ConfigError("at least one MAVLink connection is needed")
        self._links = [_Link(u, system_id, component_id, i) for i, u in enumerate(urls)]
        if signing_key is not None:
            self.setup_signing(signing_key, allow_unsigned=allow_unsigned)
        # parameters
        self._param_names: list[str] = []
        self._params: dict[str, list[Any]] = {}  # name -> [value, type]
        for name, ptype, value in _default_params(self.plant.params, system_id):
            self._param_names.append(name)
            self._params[name] = [int(value) if ptype in _INT_TYPES else float(value), ptype]
        self._apply_params()
        self._param_queue: list[tuple[_Link, int]] = []
        # streams
        self._intervals = dict(_DEFAULT_STREAMS) if streams else {M.MAVLINK_MSG_ID_HEARTBEAT: 1.0}
        self._next_due = {mid: 0.0 for mid in self._intervals}
        # state
        self.armed = False
        self.mode = FlightMode.HOLD
        self._lock = threading.RLock()
        self._step_count = 0
        self._clock = 0.0  # simulation time [s] = steps * dt
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._sp_time = -math.inf  # sim time of the last offboard set point
        self._sp: dict[str, Any] = {}
        self._hold_target: Sequence[float] | np.ndarray = self.plant.position
        self._hold_yaw = self.plant.yaw
        self._alt_sp = self.plant.altitude_m
        self._takeoff_alt = 0.0
        self._landed_since = 0.0
        self._flown_since_arm = False
        self._xy_speed_max: float | None = None
        self._announced: tuple[Any, ...] = (self.armed, self.mode, self._landed_state())
        self.statustexts: deque[tuple[int, str]] = deque(maxlen=200)  # (severity, text), newest last
        self.overruns = 0  # real-time ticks that could not keep up
        self.last_info: dict[str, Any] = {}
        self._telemetry_enc: Any = None  # encoder of telemetry_frames()

    # ------------------------------------------------------------------------------------ public API
    @property
    def time_s(self) -> float:
        """Simulation time since the vehicle booted [s] (monotonic across :meth:`reset`)."""
        return self._clock

    def pose(self) -> VehiclePose:
        """Ground truth for the HIL bridge (thread-safe)."""
        with self._lock:
            p = self.plant
            rates = p.body_rates
            return VehiclePose(
                time_s=self._clock,
                position_ned=(p.x, p.y, p.z),
                velocity_ned=(p.vx, p.vy, p.vz),
                attitude=(p.roll, p.pitch, p.yaw),
                body_rates=(float(rates[0]), float(rates[1]), float(rates[2])),
                altitude_m=p.altitude_m,
                armed=self.armed,
                mode=self.mode.name,
                landed_state=self._landed_state(),
                on_ground=p.on_ground,
                collision=bool(self.last_info.get("collision", False)),
                out_of_range=bool(self.last_info.get("out_of_range", False)),
            )

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> VehiclePose:
        """Start a new episode: reset the plant (``Quadrotor.reset`` options, e.g. ``position``,
        ``altitude_m``, ``on_ground``), drop set points, and hold there - armed if the plant starts in
        the air, disarmed on the ground.  Simulation time keeps running (``time_boot_ms`` stays monotonic)."""
        with self._lock:
            t = self._clock
            _, self.last_info = self.plant.reset(seed=seed, options=options)
            self._sp, self._sp_time = {}, -math.inf
            self.armed = not self.plant.on_ground
            self._flown_since_arm = self.armed
            self._landed_since = t
            self.mode = FlightMode.HOLD
            self._enter_mode(FlightMode.HOLD)
            if self.armed:
                self.home_ned = (self.plant.x, self.plant.y, 0.0)
        return self.pose()

    def step(self, *, wait_for_message_s: float = 0.0) -> VehiclePose:
        """Service inbound messages, advance the simulation 10 ms, send what is due; returns the pose.

        ``wait_for_message_s`` > 0 first waits (at most that long) until a message is readable, for a
        lockstep driver that has just sent a set point over a socket.
        """
        if wait_for_message_s > 0.0:
            fds = [fd for fd in (ln.fileno() for ln in self._links) if fd is not None]
            if fds:
                select.select(fds, [], [], wait_for_message_s)
        with self._lock:
            for link in self._links:
                for msg in link.read_messages():
                    self._handle(msg, link)
            self._control_and_step()
            self._send_streams()
            self._send_queued_params()
        return self.pose()

    def telemetry_frames(self) -> bytes:
        """The telemetry a lockstep HIL bridge reads, now, as encoded MAVLink 2 frames (ATTITUDE then
        LOCAL_POSITION_NED, the values and time stamp the streams would carry): the in-process path of the
        bridge, which decodes them exactly as it decodes the same frames received over UDP."""
        with self._lock:
            p = self.plant
            if self._telemetry_enc is None:
                self._telemetry_enc = mavlink2.MAVLink(None, srcSystem=self.system_id, srcComponent=self.component_id)
            enc = self._telemetry_enc
            t_ms = int(self._clock * 1000) & 0xFFFFFFFF
            pr, qr, rr = (float(v) for v in p.body_rates)
            att = M.MAVLink_attitude_message(t_ms, p.roll, p.pitch, p.yaw, pr, qr, rr)
            lpn = M.MAVLink_local_position_ned_message(t_ms, p.x, p.y, p.z, p.vx, p.vy, p.vz)
            return bytes(att.pack(enc)) + bytes(lpn.pack(enc))

    def send_telemetry_now(self) -> None:
        """Sends ATTITUDE and LOCAL_POSITION_NED on every link at once (a lockstep bridge over UDP after a
        reset, before the first step)."""
        with self._lock:
            self._send_now(M.MAVLINK_MSG_ID_ATTITUDE)
            self._send_now(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED)

    def handle_message(self, msg: Any) -> None:
        """Process a decoded pymavlink message as if it had arrived on the first link (lockstep injection)."""
        with self._lock:
            self._handle(msg, self._links[0])

    def run_realtime(self, duration_s: float | None = None) -> None:
        """Step at 100 Hz of wall-clock time in the calling thread until :meth:`stop` or ``duration_s``."""
        dt = self.plant.params.dt_s
        t0 = time.monotonic()
        n = 0
        while not self._stop.is_set():
            if duration_s is not None and n * dt >= duration_s:
                break
            self.step()
            n += 1
            deadline = t0 + n * dt
            delay = deadline - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            elif delay < -0.1:  # far behind (machine stalled): resynchronise instead of bursting
                self.overruns += 1
                t0 = time.monotonic() - n * dt

    def start(self) -> "MavlinkVehicle":
        """Run :meth:`run_realtime` in a daemon thread."""
        if self._thread is not None and self._thread.is_alive():
            return self
        self._stop.clear()
        self._thread = threading.Thread(target=self.run_realtime, name="mavlink-vehicle", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the real-time thread (if any) and wait for it."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def close(self) -> None:
        """Stop and close every link."""
        self.stop()
        for link in self._links:
            link.close()

    def __enter__(self) -> "MavlinkVehicle":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def setup_signing(self, key: bytes, *, allow_unsigned: bool = False) -> None:
        """Enable MAVLink 2 signing on every link (32-byte secret key)."""
        if len(key) != 32:
            raise ConfigError("a MAVLink 2 signing key has 32 bytes")
        ts = int((max(time.time(), 1420070400) - 1420070400) * 100_000)
        for link in self._links:
            s = link.mav.signing
            s.secret_key = bytes(key)
            s.sign_outgoing = True
            s.link_id = link.index
            s.timestamp = ts
            s.allow_unsigned_callback = (lambda _mav, _msgid: True) if allow_unsigned else None

    # programmatic equivalents of the MAVLink commands (return a MAV_RESULT)
    def arm(self, force: bool = False) -> int:
        with self._lock:
            return self._cmd_arm(1.0, FORCE_MAGIC if force else 0.0)

    def disarm(self, force: bool = False) -> int:
        with self._lock:
            return self._cmd_arm(0.0, FORCE_MAGIC if force else 0.0)

    def takeoff(self, altitude_m: float | None = None) -> int:
        """Take off to ``altitude_m`` above home (default MIS_TAKEOFF_ALT)."""
        with self._lock:
            amsl = math.nan if altitude_m is None else self.home_alt + altitude_m
            return self._cmd_takeoff(amsl)

    def land(self) -> int:
        with self._lock:
            return self._set_mode(FlightMode.LAND)

    def set_mode(self, mode: FlightMode | str) -> int:
        with self._lock:
            m = mode if isinstance(mode, FlightMode) else FlightMode[str(mode).upper()]
            return self._set_mode(m)

    def set_attitude_target(self, roll: float, pitch: float, yaw: float, thrust: float | None = None) -> None:
        """Offboard attitude set point [rad]; ``thrust`` None holds the altitude (stand-in extension)."""
        with self._lock:
            prev_alt = self._sp.get("alt") if self._sp.get("kind") == "attitude" else None
            self._sp = {
                "kind": "attitude",
                "att": (roll, pitch, yaw),
                "rates": None,
                "thrust": thrust,
                "alt": self.plant.altitude_m if prev_alt is None else prev_alt,
            }
            self._sp_time = self._clock

    def set_message_interval(self, msg_id: int, interval_s: float | None) -> None:
        """Stream ``msg_id`` every ``interval_s`` seconds of simulation time; None stops it."""
        with self._lock:
            self._cmd_set_interval(float(msg_id), -1.0 if interval_s is None else float(interval_s) * 1e6)

    def get_param(self, name: str) -> float | int:
        with self._lock:
            return self._params[name][0]

    def set_param(self, name: str, value: float | int) -> None:
        with self._lock:
            if name not in self._params:
                raise ConfigError(f"unknown parameter {name!r}")
            self._store_param(name, value)

    @property
    def param_names(self) -> list[str]:
        return list(self._param_names)

    # ------------------------------------------------------------------------------- flight control
    def _control_and_step(self) -> None:
        p = self.plant
        now = self._clock
        dt = p.params.dt_s
        # offboard loss failsafe
        if self.mode is FlightMode.OFFBOARD and now - self._sp_time > self._param("COM_OF_LOSS_T"):
            self._enter_mode(FlightMode.HOLD)
            self._statustext(M.MAV_SEVERITY_WARNING, "Failsafe: offboard signal lost, switching to Hold")
        action: dict[str, Any]
        if not self.armed:
            action = {"roll": 0.0, "pitch": 0.0, "yaw": p.yaw, "thrust": 0.0}
        elif self.mode is FlightMode.OFFBOARD:
            action = self._offboard_action(dt)
        elif self.mode is FlightMode.TAKEOFF:
            self._alt_sp = min(self._alt_sp + self._param("MPC_TKO_SPEED") * dt, self._takeoff_alt)
            action = self._position_action(self._hold_target[:2], self._alt_sp, self._hold_yaw)
            if self._alt_sp >= self._takeoff_alt and abs(p.altitude_m - self._takeoff_alt) < 0.1:
                self._enter_mode(FlightMode.HOLD)
                self._alt_sp = self._takeoff_alt  # hold the take-off altitude, not where we are
                self._statustext(M.MAV_SEVERITY_INFO, "Takeoff complete, holding")
        elif self.mode is FlightMode.LAND:
            if p.on_ground:
                action = {"roll": 0.0, "pitch": 0.0, "yaw": p.yaw, "thrust": 0.0}
            else:
                self._alt_sp = max(min(self._alt_sp, p.altitude_m + 0.5) - self._param("MPC_LAND_SPEED") * dt, -1.0)
                action = self._position_action(self._hold_target[:2], self._alt_sp, self._hold_yaw)
        elif self.mode is FlightMode.RTL:
            home_xy = self.home_ned[:2]
            action = self._position_action(home_xy, self._alt_sp, self._hold_yaw)
            if math.hypot(p.x - home_xy[0], p.y - home_xy[1]) < 0.3 and math.hypot(p.vx, p.vy) < 0.3:
                self._hold_target = p.position
                self._enter_mode(FlightMode.LAND)
        else:  # HOLD and the manual modes (no RC: sticks centred = hold position and altitude)
            if p.on_ground and self._alt_sp <= 0.05:
                action = {"roll": 0.0, "pitch": 0.0, "yaw": p.yaw, "thrust": 0.0}  # armed, idle
            else:
                action = self._position_action(self._hold_target[:2], self._alt_sp, self._hold_yaw)
        _, _, _, _, self.last_info = p.step(action)
        self._step_count += 1
        self._clock = self._step_count * p.params.dt_s
        # land detector and auto-disarm
        if not p.on_ground:
            self._flown_since_arm = self._flown_since_arm or self.armed
            self._landed_since = self._clock
        elif self.armed:
            timeout = self._param("COM_DISARM_LAND" if self._flown_since_arm else "COM_DISARM_PRFLT")
            if self.mode not in (FlightMode.TAKEOFF, FlightMode.OFFBOARD) or self._flown_since_arm:
                if timeout > 0 and self._clock - self._landed_since >= timeout:
                    self._disarm_now("Disarmed by auto disarm")
            else:
                self._landed_since = self._clock

    def _offboard_action(self, dt: float) -> dict[str, Any]:
        sp = self._sp
        p = self.plant
        if sp.get("kind") == "attitude":
            if sp.get("rates") is not None:  # attitude ignored: integrate body rates (small angles)
                r, q, y = sp["att"]
                pr, qr, yr = sp["rates"]
                sp["att"] = (r + pr * dt, q + qr * dt, wrap_pi(y + yr * dt))
            roll, pitch, yaw = sp["att"]
            if sp.get("thrust") is None:
                return {"roll": roll, "pitch": pitch, "yaw": yaw, "altitude_m": max(sp["alt"], 0.0)}
            return {"roll": roll, "pitch": pitch, "yaw": yaw, "thrust": sp["thrust"]}
        if sp.get("kind") == "local":
            yaw = sp["yaw"] if sp.get("yaw") is not None else self._hold_yaw
            if sp.get("yaw_rate") is not None:
                yaw = wrap_pi(yaw + sp["yaw_rate"] * dt)
                sp["yaw"] = yaw
            # vertical: position, else integrate the velocity
            if sp.get("pos_z") is not None:
                alt = -sp["pos_z"]
            elif sp.get("vel_z") is not None:
                sp["alt"] = max(sp.get("alt", p.altitude_m) - sp["vel_z"] * dt, 0.0)
                alt = sp["alt"]
            else:
                alt = sp.get("alt", p.altitude_m)
                sp["alt"] = alt
            if sp.get("pos_xy") is not None:
                return self._position_action(sp["pos_xy"], alt, yaw, vel_ff=sp.get("vel_xy"))
            if sp.get("vel_xy") is not None:
                return self._velocity_action(sp["vel_xy"], alt, yaw)
            if sp.get("acc_xy") is not None:
                return self._accel_action(sp["acc_xy"], alt, yaw)
            return self._position_action(self._hold_target[:2], alt, yaw)
        return self._position_action(self._hold_target[:2], self._alt_sp, self._hold_yaw)

    def _position_action(
        self, xy: Sequence[float] | np.ndarray, alt: float, yaw: float, vel_ff: Sequence[float] | None = None
    ) -> dict[str, Any]:
        p = self.plant
        kp = self._param("MPC_XY_P")
        vx = kp * (xy[0] - p.x) + (vel_ff[0] if vel_ff is not None else 0.0)
        vy = kp * (xy[1] - p.y) + (vel_ff[1] if vel_ff is not None else 0.0)
        return self._velocity_action((vx, vy), alt, yaw)

    def _velocity_action(self, v: Sequence[float], alt: float, yaw: float) -> dict[str, Any]:
        p = self.plant
        vmax = self._xy_speed_max or self._param("MPC_XY_VEL_MAX")
        vx, vy = float(v[0]), float(v[1])
        s = math.hypot(vx, vy)
        if s > vmax:
            vx, vy = vx * vmax / s, vy * vmax / s
        k = self._param("MPC_XY_VEL_P_ACC")
        return self._accel_action((k * (vx - p.vx), k * (vy - p.vy)), alt, yaw)

    def _accel_action(self, a: Sequence[float], alt: float, yaw: float) -> dict[str, Any]:
        p = self.plant
        g = p.params.gravity_m_s2
        cy, sy = math.cos(p.yaw), math.sin(p.yaw)
        a_fwd = cy * a[0] + sy * a[1]
        a_right = -sy * a[0] + cy * a[1]
        pitch = -math.atan2(a_fwd, g)
        roll = math.atan2(a_right * math.cos(pitch), g)
        return {"roll": roll, "pitch": pitch, "yaw": yaw, "altitude_m": alt}

    def _enter_mode(self, mode: FlightMode) -> None:
        p = self.plant
        if mode is not self.mode:
            log.info("mode %s -> %s", self.mode.name, mode.name)
        self.mode = mode
        self._hold_target = p.position
        self._hold_yaw = p.yaw
        self._alt_sp = p.altitude_m if not p.on_ground else 0.0
        if mode is FlightMode.TAKEOFF:
            self._alt_sp = p.altitude_m
        if mode is FlightMode.LAND:
            self._alt_sp = p.altitude_m
        if mode is FlightMode.OFFBOARD and self._sp.get("kind") == "attitude":
            self._sp["alt"] = p.altitude_m

    def _set_mode(self, mode: FlightMode) -> int:
        if mode is self.mode:
            return M.MAV_RESULT_ACCEPTED  # idempotent: MAVSDK resends commands
        if mode is FlightMode.OFFBOARD and self._clock - self._sp_time > self._param("COM_OF_LOSS_T"):
            self._statustext(M.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
            return M.MAV_RESULT_DENIED
        if mode is FlightMode.TAKEOFF:
            return self._cmd_takeoff(math.nan, via_mode=True)
        self._enter_mode(mode)
        return M.MAV_RESULT_ACCEPTED

    def _cmd_takeoff(self, alt_amsl: float, via_mode: bool = False) -> int:
        if not self.armed and not via_mode:
            self._statustext(M.MAV_SEVERITY_CRITICAL, "Takeoff denied: vehicle not armed")
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        rel = (alt_amsl - self.home_alt) if math.isfinite(alt_amsl) else self._param("MIS_TAKEOFF_ALT")
        rel = max(rel, 0.5)
        if self.mode is FlightMode.TAKEOFF and abs(rel - self._takeoff_alt) < 1e-3:
            return M.MAV_RESULT_ACCEPTED
        self._enter_mode(FlightMode.TAKEOFF)
        self._takeoff_alt = max(rel, self.plant.altitude_m)
        return M.MAV_RESULT_ACCEPTED

    def _cmd_arm(self, p1: float, p2: float) -> int:
        force = int(round(p2)) == FORCE_MAGIC if math.isfinite(p2) else False
        p = self.plant
        if p1 >= 0.5:
            if self.armed:
                return M.MAV_RESULT_ACCEPTED
            if not p.on_ground and not force:
                self._statustext(M.MAV_SEVERITY_CRITICAL, "Arming denied: vehicle not landed")
                return M.MAV_RESULT_DENIED
            self.armed = True
            self._flown_since_arm = not p.on_ground
            self._landed_since = self._clock
            self.home_ned = (p.x, p.y, p.z)
            self._enter_mode(self.mode if self.mode is not FlightMode.LAND else FlightMode.HOLD)
            self._statustext(M.MAV_SEVERITY_INFO, "Armed by external command")
            self._send_now(M.MAVLINK_MSG_ID_HOME_POSITION)
            return M.MAV_RESULT_ACCEPTED
        if not self.armed:
            return M.MAV_RESULT_ACCEPTED
        if not p.on_ground and not force:
            self._statustext(M.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
            return M.MAV_RESULT_DENIED
        self._disarm_now("Disarmed by external command")
        return M.MAV_RESULT_ACCEPTED

    def _disarm_now(self, why: str) -> None:
        self.armed = False
        self._flown_since_arm = False
        self._statustext(M.MAV_SEVERITY_INFO, why)
        log.info("%s", why)

    def _landed_state(self) -> int:
        p = self.plant
        if self.armed and self.mode is FlightMode.TAKEOFF:
            return M.MAV_LANDED_STATE_TAKEOFF
        if p.on_ground:
            return M.MAV_LANDED_STATE_ON_GROUND
        if self.mode is FlightMode.LAND:
            return M.MAV_LANDED_STATE_LANDING
        return M.MAV_LANDED_STATE_IN_AIR

    # ----------------------------------------------------------------------------------- parameters
    def _param(self, name: str) -> float:
        return float(self._params[name][0])

    def _store_param(self, name: str, value: float | int) -> None:
        entry = self._params[name]
        entry[0] = int(round(value)) if entry[1] in _INT_TYPES else float(value)
        self._apply_params()

    def _apply_params(self) -> None:
        base = self._base_plant_params
        pr = self._params
        try:
            new = base.with_(
                tilt_max_rad=math.radians(float(pr["MPC_TILTMAX_AIR"][0])),
                yaw_rate_max_rad_s=math.radians(float(pr["MC_YAWRATE_MAX"][0])),
                hover_thrust=float(pr["MPC_THR_HOVER"][0]),
                climb_rate_max_m_s=float(pr["MPC_Z_VEL_MAX_UP"][0]),
                descent_rate_max_m_s=float(pr["MPC_Z_VEL_MAX_DN"][0]),
            )
        except ConfigError as e:
            log.warning("parameter value rejected by the plant, keeping the old limits: %s", e)
            return
        self.plant.params = new

    def _param_value_msg(self, name: str) -> tuple[bytes, float, int, int, int]:
        value, ptype = self._params[name]
        wire = _int_to_float_bits(value) if ptype in _INT_TYPES else float(value)
        return (name.encode("ascii"), wire, ptype, len(self._param_names), self._param_names.index(name))

    def _send_param(self, link: _Link, name: str) -> None:
        link.mav.param_value_send(*self._param_value_msg(name))

    def _send_queued_params(self) -> None:
        for _ in range(min(len(self._param_queue), 20)):
            link, idx = self._param_queue.pop(0)
            self._send_param(link, self._param_names[idx])

    # ------------------------------------------------------------------------------------ inbound
    def _for_me(self, msg: Any, comp_attr: str = "target_component") -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, comp_attr, 0)
        return ts in (0, self.system_id) and tc in (0, self.component_id)

    def _handle(self, msg: Any, link: _Link) -> None:
        t = msg.get_type()
        if msg.get_srcSystem() == self.system_id and msg.get_srcComponent() == self.component_id:
            return  # our own echo (broadcast links)
        handler = getattr(self, "_on_" + t, None)
        if handler is not None:
            try:
                handler(msg, link)
            except Exception:  # a hostile or odd message must not kill the vehicle
                log.exception("error handling %s", t)

    def _on_COMMAND_LONG(self, msg: Any, link: _Link) -> None:
        if not self._for_me(msg):
            return
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        self._command(msg, link, msg.command, params)

    def _on_COMMAND_INT(self, msg: Any, link: _Link) -> None:
        if not self._for_me(msg):
            return
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x / 1e7, msg.y / 1e7, msg.z]
        self._command(msg, link, msg.command, params)

    def _command(self, msg: Any, link: _Link, cmd: int, prm: list[float]) -> None:
        result = M.MAV_RESULT_UNSUPPORTED
        after = None
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self._cmd_arm(prm[0], prm[1]) if math.isfinite(prm[0]) else M.MAV_RESULT_DENIED
        elif cmd == M.MAV_CMD_NAV_TAKEOFF:
            result = self._cmd_takeoff(prm[6])
        elif cmd == M.MAV_CMD_NAV_LAND:
            result = self._set_mode(FlightMode.LAND)
        elif cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = self._set_mode(FlightMode.RTL)
        elif cmd == M.MAV_CMD_NAV_LOITER_UNLIM:
            result = self._set_mode(FlightMode.HOLD)
        elif cmd == M.MAV_CMD_DO_SET_MODE:
            result = M.MAV_RESULT_DENIED
            if math.isfinite(prm[0]) and math.isfinite(prm[1]) and int(prm[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                mode = FlightMode.from_px4(int(prm[1]), int(prm[2]) if math.isfinite(prm[2]) else 0)
                result = self._set_mode(mode) if mode is not None else M.MAV_RESULT_UNSUPPORTED
        elif cmd == M.MAV_CMD_DO_REPOSITION:
            result = self._cmd_reposition(prm)
        elif cmd == M.MAV_CMD_DO_CHANGE_SPEED:
            if math.isfinite(prm[1]) and prm[1] > 0:
                self._xy_speed_max = float(prm[1])
            result = M.MAV_RESULT_ACCEPTED
        elif cmd == M.MAV_CMD_REQUEST_MESSAGE:
            mid = int(prm[0]) if math.isfinite(prm[0]) else -1
            if self._can_send(mid):
                result = M.MAV_RESULT_ACCEPTED
                after = mid
            else:
                result = M.MAV_RESULT_UNSUPPORTED
        elif cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result, after = M.MAV_RESULT_ACCEPTED, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION
        elif cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._cmd_set_interval(prm[0], prm[1])
        elif cmd == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = int(prm[0]) if math.isfinite(prm[0]) else -1
            if mid in self._intervals or mid in _ON_REQUEST_ONLY:
                iv = self._intervals.get(mid)
                link.mav.message_interval_send(mid, -1 if iv is None else int(iv * 1e6))
                result = M.MAV_RESULT_ACCEPTED
        link.mav.command_ack_send(cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        if after is not None:
            self._send_message(after, link)

    def _cmd_reposition(self, prm: list[float]) -> int:
        lat, lon, alt = prm[4], prm[5], prm[6]
        if not (math.isfinite(lat) and math.isfinite(lon)) or not self.armed or self.plant.on_ground:
            return M.MAV_RESULT_DENIED
        x, y = self._latlon_to_ned(lat, lon)
        self._enter_mode(FlightMode.HOLD)
        self._hold_target = (x, y, self.plant.z)
        if math.isfinite(alt):
            self._alt_sp = max(alt - self.home_alt, 0.5)
        if math.isfinite(prm[0]) and prm[0] > 0:
            self._xy_speed_max = float(prm[0])
        return M.MAV_RESULT_ACCEPTED

    def _cmd_set_interval(self, p1: float, p2: float) -> int:
        if not (math.isfinite(p1) and math.isfinite(p2)):
            return M.MAV_RESULT_DENIED
        mid, us = int(p1), p2
        if mid not in _DEFAULT_STREAMS and mid not in _ON_REQUEST_ONLY:
            return M.MAV_RESULT_UNSUPPORTED
        if us < 0:
            self._intervals.pop(mid, None)
        elif us == 0:
            if mid in _DEFAULT_STREAMS:
                self._intervals[mid] = _DEFAULT_STREAMS[mid]
            else:
                self._intervals.pop(mid, None)
        else:
            self._intervals[mid] = max(us / 1e6, self.plant.params.dt_s)
        self._next_due[mid] = self._clock
        return M.MAV_RESULT_ACCEPTED

    def _on_SET_ATTITUDE_TARGET(self, msg: Any, link: _Link) -> None:
        if not self._for_me(msg):
            return
        mask = msg.type_mask
        prev = self._sp if self._sp.get("kind") == "attitude" else {}
        sp: dict[str, Any] = {"kind": "attitude"}
        if mask & M.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
            sp["att"] = prev.get("att", tuple(self.plant.attitude))
            sp["rates"] = (
                0.0 if mask & 1 else msg.body_roll_rate,
                0.0 if mask & 2 else msg.body_pitch_rate,
                0.0 if mask & 4 else msg.body_yaw_rate,
            )
        else:
            sp["att"] = _quat_to_euler(msg.q)
            sp["rates"] = None
        if mask & M.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE:
            sp["thrust"] = None  # stand-in extension: hold the altitude
        else:
            sp["thrust"] = min(max(float(msg.thrust), 0.0), 1.0)
        sp["alt"] = prev.get("alt", self.plant.altitude_m)
        self._sp = sp
        self._sp_time = self._clock

    def _on_SET_POSITION_TARGET_LOCAL_NED(self, msg: Any, link: _Link) -> None:
        if not self._for_me(msg) or msg.coordinate_frame != M.MAV_FRAME_LOCAL_NED:
            return
        m = msg.type_mask
        prev = self._sp if self._sp.get("kind") == "local" else {}
        sp: dict[str, Any] = {"kind": "local", "alt": prev.get("alt", self.plant.altitude_m)}
        sp["pos_xy"] = None if m & 0b11 else (msg.x, msg.y)
        sp["pos_z"] = None if m & 0b100 else msg.z
        sp["vel_xy"] = None if m & 0b11000 else (msg.vx, msg.vy)
        sp["vel_z"] = None if m & 0b100000 else msg.vz
        sp["acc_xy"] = None if m & 0b11000000 else (msg.afx, msg.afy)
        sp["yaw"] = None if m & M.POSITION_TARGET_TYPEMASK_YAW_IGNORE else float(msg.yaw)
        sp["yaw_rate"] = None if m & M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE else float(msg.yaw_rate)
        if sp["yaw"] is None and sp["yaw_rate"] is not None:
            sp["yaw"] = prev.get("yaw", self.plant.yaw)
        self._sp = sp
        self._sp_time = self._clock

    def _on_PARAM_REQUEST_LIST(self, msg: Any, link: _Link) -> None:
        if self._for_me(msg):
            self._param_queue = [q for q in self._param_queue if q[0] is not link]
            self._param_queue.extend((link, i) for i in range(len(self._param_names)))

    def _on_PARAM_REQUEST_READ(self, msg: Any, link: _Link) -> None:
        if not self._for_me(msg):
            return
        if msg.param_index >= 0:
            if msg.param_index < len(self._param_names):
                self._send_param(link, self._param_names[msg.param_index])
        else:
            name = _param_name(msg.param_id)
            if name in self._params:
                self._send_param(link, name)

    def _on_PARAM_SET(self, msg: Any, link: _Link) -> None:
        if not self._for_me(msg):
            return
        name = _param_name(msg.param_id)
        if name not in self._params:
            return  # as PX4: unknown names are ignored
        ptype = self._params[name][1]
        if ptype in _INT_TYPES and msg.param_type in _INT_TYPES:
            value: float | int = _float_bits_to_int(msg.param_value)  # bytewise, as PX4
        else:
            value = float(msg.param_value)
        if not math.isfinite(float(value)):
            return
        self._store_param(name, value)
        log.info("param %s = %s", name, self._params[name][0])
        for ln in self._links:  # echo on every link, as PX4
            self._send_param(ln, name)

    def _on_FILE_TRANSFER_PROTOCOL(self, msg: Any, link: _Link) -> None:
        """No file system here: NAK every request so clients (MAVProxy) fall back to the param list."""
        if msg.target_system not in (0, self.system_id) or msg.target_component not in (0, self.component_id):
            return
        pl = bytes(msg.payload)
        seq, session, opcode = struct.unpack_from("<HBB", pl, 0)
        if opcode in (_FTP_TERMINATE, _FTP_RESET):
            reply_op, size, data = _FTP_ACK, 0, b""
        else:
            err = _FTP_ERR_FILE_NOT_FOUND if opcode in _FTP_OPENS else _FTP_ERR_UNKNOWN
            reply_op, size, data = _FTP_NAK, 1, bytes([err])
        hdr = struct.pack("<HBBBBBBI", (seq + 1) & 0xFFFF, session, reply_op, size, opcode, 0, 0, 0)
        payload = list(hdr + data) + [0] * (251 - len(hdr) - len(data))
        link.mav.file_transfer_protocol_send(0, msg.get_srcSystem(), msg.get_srcComponent(), payload)

    # mission protocol: there are no missions, fences or rally points; say so at once so that ground
    # stations (QGroundControl, MAVProxy) do not wait for a time-out
    def _on_MISSION_REQUEST_LIST(self, msg: Any, link: _Link) -> None:
        if self._for_me(msg):
            link.mav.mission_count_send(msg.get_srcSystem(), msg.get_srcComponent(), 0, getattr(msg, "mission_type", 0))

    def _on_MISSION_CLEAR_ALL(self, msg: Any, link: _Link) -> None:
        if self._for_me(msg):
            link.mav.mission_ack_send(
                msg.get_srcSystem(), msg.get_srcComponent(), M.MAV_MISSION_ACCEPTED, getattr(msg, "mission_type", 0)
            )

    def _on_MISSION_COUNT(self, msg: Any, link: _Link) -> None:
        if self._for_me(msg):
            result = M.MAV_MISSION_ACCEPTED if msg.count == 0 else M.MAV_MISSION_UNSUPPORTED
            link.mav.mission_ack_send(
                msg.get_srcSystem(), msg.get_srcComponent(), result, getattr(msg, "mission_type", 0)
            )

    def _on_TIMESYNC(self, msg: Any, link: _Link) -> None:
        if msg.tc1 == 0:
            link.mav.timesync_send(int(self._clock * 1e9), msg.ts1)

    def _on_HEARTBEAT(self, msg: Any, link: _Link) -> None:
        pass  # ground stations: nothing to do (no GCS-loss failsafe: NAV_DLL_ACT = 0)

    # ----------------------------------------------------------------------------------- outbound
    def _send_streams(self) -> None:
        now = self._clock
        # state changes are announced at once (PX4 waits for the next 1 Hz heartbeat; clients then
        # see mode, arming and landing changes up to a second late)
        state = (self.armed, self.mode, self._landed_state())
        if state != self._announced:
            if state[:2] != self._announced[:2] and M.MAVLINK_MSG_ID_HEARTBEAT in self._intervals:
                self._next_due[M.MAVLINK_MSG_ID_HEARTBEAT] = now
            if state[2] != self._announced[2] and M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE in self._intervals:
                self._next_due[M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE] = now
            self._announced = state
        for mid, iv in list(self._intervals.items()):
            if now + 1e-9 >= self._next_due.get(mid, 0.0):
                self._next_due[mid] = max(self._next_due.get(mid, 0.0) + iv, now + 0.5 * iv)
                for link in self._links:
                    self._send_message(mid, link)

    def _send_now(self, mid: int) -> None:
        for link in self._links:
            self._send_message(mid, link)

    def _can_send(self, mid: int) -> bool:
        return mid in _DEFAULT_STREAMS or mid in _ON_REQUEST_ONLY

    def _statustext(self, severity: int, text: str) -> None:
        self.statustexts.append((severity, text))
        for link in self._links:
            link.mav.statustext_send(severity, text[:50].encode("ascii", "replace"))

    def _latlon_to_ned(self, lat: float, lon: float) -> tuple[float, float]:
        x = math.radians(lat - self.home_lat) * EARTH_RADIUS_M
        y = math.radians(lon - self.home_lon) * EARTH_RADIUS_M * math.cos(math.radians(self.home_lat))
        return x, y

    def _ned_to_latlon(self, x: float, y: float) -> tuple[float, float]:
        lat = self.home_lat + math.degrees(x / EARTH_RADIUS_M)
        lon = self.home_lon + math.degrees(y / (EARTH_RADIUS_M * math.cos(math.radians(self.home_lat))))
        return lat, lon

    def _send_message(self, mid: int, link: _Link) -> None:
        p = self.plant
        mav = link.mav
        t_ms = int(self._clock * 1000) & 0xFFFFFFFF
        t_us = int(self._clock * 1e6)
        if mid == M.MAVLINK_MSG_ID_HEARTBEAT:
            base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
            if self.mode in (FlightMode.HOLD, FlightMode.TAKEOFF, FlightMode.LAND, FlightMode.RTL, FlightMode.OFFBOARD):
                base |= M.MAV_MODE_FLAG_AUTO_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED
            else:
                base |= M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
            if self.armed:
                base |= M.MAV_MODE_FLAG_SAFETY_ARMED
            status = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
            mav.heartbeat_send(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base, self.mode.custom_mode, status)
        elif mid == M.MAVLINK_MSG_ID_SYS_STATUS:
            # the geofence health bit is set (no fence = nothing breached) so ground stations that
            # watch it (MAVProxy) do not announce a breach
            health = _SENSORS | M.MAV_SYS_STATUS_GEOFENCE | (_PREARM if (p.on_ground or self.armed) else 0)
            mav.sys_status_send(_SENSORS | _PREARM, _SENSORS | _PREARM, health, 150, 12150, -1, 100, 0, 0, 0, 0, 0, 0)
        elif mid == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            mav.extended_sys_state_send(M.MAV_VTOL_STATE_MC, self._landed_state())
        elif mid == M.MAVLINK_MSG_ID_BATTERY_STATUS:
            cells = [4050] * 3 + [65535] * 7
            mav.battery_status_send(
                0,
                M.MAV_BATTERY_FUNCTION_ALL,
                M.MAV_BATTERY_TYPE_LIPO,
                32767,
                cells,
                -1,
                -1,
                -1,
                100,
                0,
                M.MAV_BATTERY_CHARGE_STATE_OK,
            )
        elif mid == M.MAVLINK_MSG_ID_HOME_POSITION:
            hx, hy, hz = self.home_ned
            lat, lon = self._ned_to_latlon(hx, hy)
            mav.home_position_send(
                int(lat * 1e7),
                int(lon * 1e7),
                int((self.home_alt - hz) * 1000),
                hx,
                hy,
                hz,
                [1.0, 0.0, 0.0, 0.0],
                0.0,
                0.0,
                0.0,
                t_us,
            )
        elif mid == M.MAVLINK_MSG_ID_ATTITUDE:
            pr, qr, rr = (float(v) for v in p.body_rates)
            mav.attitude_send(t_ms, p.roll, p.pitch, p.yaw, pr, qr, rr)
        elif mid == M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            pr, qr, rr = (float(v) for v in p.body_rates)
            w, x, y, z = _euler_to_quat(p.roll, p.pitch, p.yaw)
            mav.attitude_quaternion_send(t_ms, w, x, y, z, pr, qr, rr)
        elif mid == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            mav.local_position_ned_send(t_ms, p.x, p.y, p.z, p.vx, p.vy, p.vz)
        elif mid == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lat, lon = self._ned_to_latlon(p.x, p.y)
            hdg = int(round(math.degrees(p.yaw) * 100)) % 36000
            mav.global_position_int_send(
                t_ms,
                int(lat * 1e7),
                int(lon * 1e7),
                int((self.home_alt - p.z) * 1000),
                int((self.home_ned[2] - p.z) * 1000),
                int(p.vx * 100),
                int(p.vy * 100),
                int(p.vz * 100),
                hdg,
            )
        elif mid == M.MAVLINK_MSG_ID_GPS_RAW_INT:
            lat, lon = self._ned_to_latlon(p.x, p.y)
            gs = math.hypot(p.vx, p.vy)
            cog = int(round(math.degrees(math.atan2(p.vy, p.vx)) * 100)) % 36000 if gs > 0.1 else 65535
            mav.gps_raw_int_send(
                t_us,
                M.GPS_FIX_TYPE_3D_FIX,
                int(lat * 1e7),
                int(lon * 1e7),
                int((self.home_alt - p.z) * 1000),
                80,
                120,
                int(gs * 100),
                cog,
                12,
            )
        elif mid == M.MAVLINK_MSG_ID_VFR_HUD:
            gs = math.hypot(p.vx, p.vy)
            thr = int(round(100 * p.thrust_n / p.params.max_thrust_n))
            mav.vfr_hud_send(gs, gs, int(math.degrees(p.yaw)) % 360, thr, self.home_alt - p.z, -p.vz)
        elif mid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (
                M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            )
            version = (1 << 24) | (15 << 16) | (0 << 8) | 255  # reported as PX4 v1.15.0 (release)
            mav.autopilot_version_send(
                caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x4D464C43_00000000 | self.system_id
            )


def _param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0]


def _euler_to_quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def _quat_to_euler(q: Sequence[float]) -> tuple[float, float, float]:
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not n > 1e-6 or not math.isfinite(n):
        return (0.0, 0.0, 0.0)
    w, x, y, z = w / n, x / n, y / n, z / n
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return (roll, pitch, yaw)


# ------------------------------------------------------------------------------------------------ CLI
def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m hil_sim.mavlink_vehicle",
        description="Run the built-in MAVLink 2 quadrotor (PX4-like SITL stand-in) in real time.",
    )
    ap.add_argument(
        "--out",
        action="append",
        metavar="URL",
        help="pymavlink connection URL; repeat for several (default udpout:127.0.0.1:14540)",
    )
    ap.add_argument("--sysid", type=int, default=1, help="MAVLink system id (default 1)")
    ap.add_argument("--compid", type=int, default=1, help="MAVLink component id (default 1)")
    ap.add_argument(
        "--home",
        default=",".join(str(v) for v in DEFAULT_HOME),
        metavar="LAT,LON,ALT",
        help="home position in degrees and metres AMSL (default %(default)s)",
    )
    ap.add_argument("--seed", type=int, default=None, help="seed of the plant's random generator")
    ap.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    ap.add_argument(
        "--signing-key",
        default=None,
        metavar="HEX",
        help="MAVLink 2 signing key as 64 hex digits (signs output, rejects unsigned input)",
    )
    ap.add_argument("-v", "--verbose", action="store_true", help="log commands and mode changes")
    args = ap.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING, format="%(asctime)s %(name)s: %(message)s"
    )
    try:
        home = tuple(float(v) for v in args.home.split(","))
        if len(home) != 3:
            raise ValueError
    except ValueError:
        ap.error("--home needs LAT,LON,ALT")
    key = bytes.fromhex(args.signing_key) if args.signing_key else None
    plant = Quadrotor(seed=args.seed, bounds_m=math.inf)
    outs = args.out or ["udpout:127.0.0.1:14540"]
    vehicle = MavlinkVehicle(plant, outs, args.sysid, args.compid, home=home, signing_key=key)  # type: ignore[arg-type]
    print(f"mavlink_vehicle: system {args.sysid} on {', '.join(outs)} (Ctrl-C to stop)", flush=True)
    try:
        vehicle.run_realtime(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        vehicle.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
