"""The MAVLink side of a monitor: its own thread serves every connection (streams, texts, the parameter and
command micro-services), reading the run's :class:`RunState` and leaving what ground stations ask in
:class:`Requests` for the training thread (mflc.gcs.monitor) to apply between trials."""

from __future__ import annotations

import logging
import math
import os
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mflc.designs.base import POLICIES, GroundView
from mflc.errors import ConfigError
from mflc.gcs.links import MavLink, SysidClaim, Tlog, claim_system_id, mavlink2
from mflc.gcs.params import GcsParam, ParamTable
from mflc.protocol import messages as P

__all__ = ["MODE_FINISHED", "MODE_PAUSED", "MODE_TRAINING", "MavlinkServer", "Requests", "RunState"]

log = logging.getLogger("mflc.gcs")
MAV = mavlink2

#: custom_mode of HEARTBEAT: what the run is doing
MODE_TRAINING, MODE_PAUSED, MODE_FINISHED = 0, 1, 2
#: wall-clock periods of the streams, s
PERIODS = {"heartbeat": 1.0, "sys_status": 1.0, "pose": 0.1, "values": 0.5}
#: message ids whose rate MAV_CMD_SET_MESSAGE_INTERVAL may change, by stream
_STREAM_OF_MSG = {
    MAV.MAVLINK_MSG_ID_HEARTBEAT: "heartbeat",
    MAV.MAVLINK_MSG_ID_SYS_STATUS: "sys_status",
    MAV.MAVLINK_MSG_ID_ATTITUDE: "pose",
    MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "pose",
    MAV.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: "values",
    MAV.MAVLINK_MSG_ID_NAMED_VALUE_INT: "values",
}
#: the longest wait for what ground stations send, s
POLL_S = 0.05
#: success rate over this many recent trials
SUCCESS_WINDOW = 100
#: texts waiting for the monitor thread beyond this are dropped (oldest first)
TEXT_QUEUE = 200
_FTP_ACK, _FTP_NAK, _FTP_TERMINATE, _FTP_RESET = 128, 129, 1, 2
_FTP_OPENS = {3, 4, 6, 13}
_FTP_ERR_FILE_NOT_FOUND, _FTP_ERR_UNKNOWN = 10, 8
_CAPABILITIES = (
    MAV.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | MAV.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | MAV.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | MAV.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
)
_SIGNING_EPOCH = 1420070400  # 1 January 2015, MAVLink 2 signing timestamps count 10 us from here


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


@dataclass
class RunState:
    """What the training thread publishes for the server: single references and counters, written by one thread
    and read by the other (no lock: each is replaced whole)."""

    trainer: Any = None  #: the Trainer (its progress, plan, design, firmware link's counters)
    view: GroundView | None = None
    tick: Any = None  #: the latest rig Tick
    failsafe: int = 0
    guard: int = 0
    guard_mask: int = 0
    telemetry: P.TelemetryMsg | None = None  #: the firmware's latest TELEMETRY
    recent: deque[bool] = field(default_factory=lambda: deque(maxlen=SUCCESS_WINDOW))
    successes: int = 0  #: successes among ``recent``
    mode: int = MODE_TRAINING


@dataclass
class Requests:
    """What ground stations asked, for the training thread to apply between trials."""

    writes: deque[tuple[GcsParam, float]] = field(default_factory=deque)
    pause: threading.Event = field(default_factory=threading.Event)
    stop: Callable[[], None] | None = None


class MavlinkServer:
    """Serves a run as a MAVLink 2 system on every connection of ``urls`` (the arguments are
    :class:`~mflc.gcs.MavlinkMonitor`'s). Connections are opened here, so a bad URL fails before any training."""

    def __init__(
        self,
        urls: Sequence[str],
        *,
        sysid: int | None = None,
        compid: int | None = None,
        key: bytes | None = None,
        tlog: Path | None = None,
    ) -> None:
        urls = list(urls)
        if not urls:
            raise ConfigError("--mavlink: at least one connection is needed")
        if sysid is not None and not 1 <= sysid <= 255:
            raise ConfigError(f"--mavlink-sysid {sysid}: a MAVLink system id is 1..255")
        if compid is not None and not 1 <= compid <= 255:
            raise ConfigError(f"--mavlink-compid {compid}: a MAVLink component id is 1..255")
        if key is not None and len(key) != 32:
            raise ConfigError("a MAVLink 2 signing key has 32 bytes")
        self._done = threading.Event()
        self._thread: threading.Thread | None = None
        self._claim = claim_system_id() if sysid is None else SysidClaim(sysid, None)
        self.sysid = self._claim.sysid
        self.requested_compid = compid  #: the component id asked for (None: the monitor decides)
        self.compid = compid or MAV.MAV_COMP_ID_AUTOPILOT1
        self.key = key
        self._tlog = Tlog(tlog) if tlog is not None else None
        self.links: list[MavLink] = []
        try:
            for i, url in enumerate(urls):
                self.links.append(MavLink(url, self.sysid, self.compid, i, self._tlog))
        except BaseException:
            self.close()
            raise
        if key is not None:
            ts = int((max(time.time(), _SIGNING_EPOCH) - _SIGNING_EPOCH) * 100_000)
            for ln in self.links:
                s = ln.mav.signing
                s.secret_key, s.sign_outgoing, s.link_id, s.timestamp = bytes(key), True, ln.index, ts
                # every frame is decoded (a GCS without the key may watch); writes check ``_signed`` themselves
                s.allow_unsigned_callback = lambda _mav, _msgid: True
        self.params = ParamTable([])
        self.periods = dict(PERIODS)
        self.refused = 0  # writes and commands refused (unsigned, out of range, read-only, unknown)
        self.run = RunState()
        self.asks = Requests()
        self._texts: deque[tuple[int, str]] = deque(maxlen=TEXT_QUEUE)
        self._t0 = time.monotonic()
        self._param_queue: deque[tuple[MavLink, int]] = deque()
        self._rate_mark: tuple[float, int] | None = None  # (time, Q updates) at the last NAMED_VALUE
        self._text_id = 0  # id of the last STATUSTEXT sent in chunks

    def start(self) -> None:
        """Starts serving (the thread)."""
        self._thread = threading.Thread(target=self._serve, name=f"mavlink-monitor-{self.sysid}", daemon=True)
        self._thread.start()

    def set_component(self, compid: int) -> None:
        """Changes the component id frames are sent from (before :meth:`start`)."""
        self.compid = compid
        for ln in self.links:
            ln.mav.srcComponent = compid

    def text(self, severity: int, text: str) -> None:
        """Queues a STATUSTEXT (any thread)."""
        self._texts.append((severity, text))

    def close(self) -> None:
        """Sends what is queued and the last heartbeat, stops the thread, closes the connections and the tlog and
        releases the system id (idempotent)."""
        self._done.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        for ln in self.links:
            ln.close()
        self.links = []
        if self._tlog is not None:
            self._tlog.close()
        self._claim.release()

    @property
    def paused(self) -> bool:
        return self.asks.pause.is_set()

    @property
    def closed(self) -> bool:
        return self._done.is_set()

    # ------------------------------------------------------------------ the monitor thread
    def _serve(self) -> None:
        self._off_the_training_cpu()
        due = dict.fromkeys(self.periods, 0.0)
        while True:
            done = self._done.is_set()
            try:
                for ln in self.links:
                    for m in ln.read():
                        self._handle(m, ln)
                now = time.monotonic()
                for stream, period in self.periods.items():
                    if period > 0 and now >= due[stream]:
                        due[stream] = now + period
                        getattr(self, f"_send_{stream}")()
                self._send_texts()
                self._send_queued_params()
                if done:  # the last figures, and a heartbeat that says the run is over
                    self._send_values()
                    self._send_heartbeat()
                    return
            except Exception:  # a bug here must never reach the training: log it and go on
                log.exception("MAVLink monitor")
            # sleep until the next stream is due, waking at least every POLL_S for what ground stations send: few
            # wake-ups, so that this thread seldom holds the interpreter when the training thread wants it
            nxt = min((due[k] for k, v in self.periods.items() if v > 0), default=now + POLL_S)
            self._done.wait(min(POLL_S, max(0.002, nxt - time.monotonic())))

    @staticmethod
    def _off_the_training_cpu() -> None:
        """A training pinned to one CPU (``--pin``, inherited by this thread) keeps it: this thread takes the
        others, where there are any."""
        if not hasattr(os, "sched_getaffinity"):
            return
        try:
            mine = os.sched_getaffinity(0)
            others = set(range(os.cpu_count() or 1)) - mine
            if len(mine) == 1 and others:
                os.sched_setaffinity(0, others)
        except OSError:  # not allowed (a cgroup's CPU set): stay
            pass

    def _ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF

    def _each(self, fn: str, *args: Any) -> None:
        for ln in self.links:
            getattr(ln.mav, fn)(*args)

    def _send_heartbeat(self) -> None:
        view_type = self.run.view.mav_type if self.run.view is not None else "GENERIC"
        if self.compid == MAV.MAV_COMP_ID_ONBOARD_COMPUTER:
            view_type = "ONBOARD_CONTROLLER"
        mav_type = getattr(MAV, f"MAV_TYPE_{view_type}", MAV.MAV_TYPE_GENERIC)
        state = self.run.mode
        base = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV.MAV_MODE_FLAG_SAFETY_ARMED if state == MODE_TRAINING else 0)
        status = {
            MODE_TRAINING: MAV.MAV_STATE_CRITICAL if self.run.failsafe else MAV.MAV_STATE_ACTIVE,
            MODE_PAUSED: MAV.MAV_STATE_STANDBY,
            MODE_FINISHED: MAV.MAV_STATE_POWEROFF,
        }[state]
        self._each("heartbeat_send", mav_type, MAV.MAV_AUTOPILOT_GENERIC, base, state, status, 3)

    def _send_sys_status(self) -> None:
        tr = self.run.trainer
        if tr is None:
            return
        s = tr.fw.stats
        tel = self.run.telemetry
        lost = s.gaps + s.timeouts + s.exp_requests
        frames = max(1, s.requests + tr.prog.ticks)
        u16 = lambda v: max(0, min(int(v), 0xFFFF))  # noqa: E731
        fence = MAV.MAV_SYS_STATUS_GEOFENCE if self.run.guard_mask else 0  # the firmware's constraint guard
        healthy = 0 if self.run.guard else MAV.MAV_SYS_STATUS_GEOFENCE
        self._each(
            "sys_status_send",
            fence,
            fence,
            healthy,
            0,
            0xFFFF,
            -1,
            -1,
            u16(10000 * lost / frames),
            u16(s.rx_errors + s.bad_frames_fw),
            u16(s.retransmits + s.sensor_resends),
            u16(lost),
            u16(tel.overruns if tel else 0),
            u16(tel.failsafes if tel else 0),
        )

    def _send_pose(self) -> None:
        t, view = self.run.tick, self.run.view
        if t is None or view is None:
            return
        obs = t.obs
        ms = self._ms()
        if view.attitude:
            a = {k: float(obs[i]) for k, i in view.attitude}
            self._each(
                "attitude_send",
                ms,
                *(_wrap_pi(a.get(k, 0.0)) for k in ("roll", "pitch", "yaw")),
                *(a.get(k, 0.0) for k in ("rollspeed", "pitchspeed", "yawspeed")),
            )
        if view.position:
            p = {k: float(obs[i]) for k, i in view.position}
            self._each("local_position_ned_send", ms, *(p.get(k, 0.0) for k in ("x", "y", "z", "vx", "vy", "vz")))

    def values(self) -> tuple[dict[str, float], dict[str, int]]:
        """The learning figures as NAMED_VALUE_FLOAT and NAMED_VALUE_INT carry them (name -> value)."""
        tr = self.run.trainer
        if tr is None:
            return {}, {}
        prog, plan = tr.prog, tr.plan
        now = time.monotonic()
        rate = 0.0
        last = self._rate_mark
        if last is not None and now > last[0]:
            rate = (prog.updates - last[1]) / (now - last[0])
        self._rate_mark = (now, prog.updates)
        floats = {
            "succ_rate": self.run.successes / len(self.run.recent) if self.run.recent else 0.0,
            "epsilon": plan.epsilon if plan is not None else 0.0,
            "reward": tr.design.last_reward,
            "q_upd_s": rate,
            "sim_time": prog.sim_time_s,
        }
        try:
            floats.update(tr.design.ground_values(prog))
        except Exception:  # a design's figure that cannot be computed right now is left out
            pass
        ints = {
            "trial": prog.trial,
            "tbl_ver": max(0, prog.table_version - 1),
            "q_updates": prog.updates,
            "policy": int(POLICIES[plan.policy]) if plan is not None else 0,
        }
        return floats, ints

    def _send_values(self) -> None:
        floats, ints = self.values()
        ms = self._ms()
        for name, v in floats.items():
            self._each("named_value_float_send", ms, name[:10].encode(), float(v))
        for name, v in ints.items():
            self._each("named_value_int_send", ms, name[:10].encode(), max(-(2**31), min(int(v), 2**31 - 1)))

    def _send_texts(self, max_n: int = 50) -> None:
        for _ in range(max_n):
            try:
                severity, text = self._texts.popleft()
            except IndexError:
                return
            data = text.encode("ascii", "replace")
            if len(data) <= 50:
                self._each("statustext_send", severity, data, 0, 0)
                continue
            self._text_id = self._text_id % 0xFFFF + 1  # a long text in 50-byte chunks
            chunks = [data[i : i + 50] for i in range(0, len(data), 50)]
            for seq, chunk in enumerate(chunks):
                self._each("statustext_send", severity, chunk, self._text_id, seq)

    # ------------------------------------------------------------------ what ground stations ask
    def _for_me(self, m: Any) -> bool:
        ts = getattr(m, "target_system", 0)
        tc = getattr(m, "target_component", 0)
        return ts in (0, self.sysid) and tc in (0, self.compid)

    def _authentic(self, m: Any) -> bool:
        """With a key set, only correctly signed writes and commands count."""
        return self.key is None or bool(getattr(m, "_signed", False))

    def _handle(self, m: Any, ln: MavLink) -> None:
        h = getattr(self, f"_on_{m.get_type()}", None)
        if h is not None and self._for_me(m):
            h(m, ln)

    def _param_value(self, ln: MavLink, i: int) -> None:
        p = self.params.params[i]
        ln.mav.param_value_send(p.name.encode(), float(p.value), p.mav_type, len(self.params), i)

    def _on_PARAM_REQUEST_LIST(self, m: Any, ln: MavLink) -> None:
        self._param_queue.extend((ln, i) for i in range(len(self.params)))

    def _on_PARAM_REQUEST_READ(self, m: Any, ln: MavLink) -> None:
        name = m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else bytes(m.param_id).rstrip(b"\0").decode()
        i = m.param_index if m.param_index >= 0 else self.params.index.get(name, -1)
        if 0 <= i < len(self.params):
            self._param_value(ln, i)

    def _on_PARAM_SET(self, m: Any, ln: MavLink) -> None:
        name = m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else bytes(m.param_id).rstrip(b"\0").decode()
        p = self.params.by_name.get(name)
        if p is None:
            self.refused += 1
            self.text(MAV.MAV_SEVERITY_WARNING, f"no parameter {name}")
            return
        try:
            if not self._authentic(m):
                raise ConfigError(f"{name}: unsigned write refused (signing is on)")
            value = p.check(float(m.param_value), int(m.param_type))
        except ConfigError as e:  # refused: the current value is the answer (MAVLink's parameter protocol)
            self.refused += 1
            self.text(MAV.MAV_SEVERITY_WARNING, f"refused: {e}")
            self._param_value(ln, self.params.index[name])
            return
        if value != p.value:
            p.value = value
            self.asks.writes.append((p, value))
        for other in self.links:  # the new value on every link, as autopilots echo a write
            self._param_value(other, self.params.index[name])

    def _on_COMMAND_LONG(self, m: Any, ln: MavLink) -> None:
        self._command(m, ln, m.command, (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7))

    def _on_COMMAND_INT(self, m: Any, ln: MavLink) -> None:
        self._command(m, ln, m.command, (m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z))

    def _command(self, m: Any, ln: MavLink, cmd: int, p: tuple[float, ...]) -> None:
        result = MAV.MAV_RESULT_UNSUPPORTED
        if not self._authentic(m):
            result = MAV.MAV_RESULT_DENIED
            self.refused += 1
            self.text(MAV.MAV_SEVERITY_WARNING, f"unsigned command {cmd} refused (signing is on)")
        elif cmd == MAV.MAV_CMD_DO_PAUSE_CONTINUE:
            if p[0] == 0:
                if not self.asks.pause.is_set():
                    self.asks.pause.set()
                    self.text(MAV.MAV_SEVERITY_NOTICE, "pause requested: at the next trial boundary")
                result = MAV.MAV_RESULT_ACCEPTED
            elif p[0] == 1:
                self.asks.pause.clear()
                result = MAV.MAV_RESULT_ACCEPTED
            else:
                result = MAV.MAV_RESULT_DENIED
        elif cmd == MAV.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN and p[0] == 2 and self.asks.stop is not None:
            self.text(MAV.MAV_SEVERITY_NOTICE, "stop requested: the run ends, keeping what was learned")
            self.asks.stop()
            self.asks.pause.clear()
            result = MAV.MAV_RESULT_ACCEPTED
        elif (
            cmd == MAV.MAV_CMD_REQUEST_MESSAGE
            and int(p[0]) == MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION
            or cmd == MAV.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES
        ):
            self._autopilot_version(ln)
            result = MAV.MAV_RESULT_ACCEPTED
        elif cmd == MAV.MAV_CMD_REQUEST_MESSAGE and int(p[0]) in _STREAM_OF_MSG:
            getattr(self, f"_send_{_STREAM_OF_MSG[int(p[0])]}")()
            result = MAV.MAV_RESULT_ACCEPTED
        elif cmd == MAV.MAV_CMD_SET_MESSAGE_INTERVAL and int(p[0]) in _STREAM_OF_MSG:
            stream = _STREAM_OF_MSG[int(p[0])]
            us = p[1]
            self.periods[stream] = PERIODS[stream] if us == 0 else (0.0 if us < 0 else max(0.01, us / 1e6))
            result = MAV.MAV_RESULT_ACCEPTED
        ln.mav.command_ack_send(cmd, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())

    def _autopilot_version(self, ln: MavLink) -> None:
        ln.mav.autopilot_version_send(_CAPABILITIES, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.sysid)

    def _on_MISSION_REQUEST_LIST(self, m: Any, ln: MavLink) -> None:
        # no missions on a training rig: say so at once, so that ground stations do not wait for a time-out
        ln.mav.mission_count_send(m.get_srcSystem(), m.get_srcComponent(), 0, getattr(m, "mission_type", 0))

    def _on_FILE_TRANSFER_PROTOCOL(self, m: Any, ln: MavLink) -> None:
        # no files: a NAK at once, so that MAVProxy downloads the parameters by the list instead of waiting for FTP
        pl = bytes(m.payload)
        seq, session, opcode = struct.unpack_from("<HBB", pl, 0)
        if opcode in (_FTP_TERMINATE, _FTP_RESET):
            op, data = _FTP_ACK, b""
        else:
            op, data = _FTP_NAK, bytes([_FTP_ERR_FILE_NOT_FOUND if opcode in _FTP_OPENS else _FTP_ERR_UNKNOWN])
        hdr = struct.pack("<HBBBBBBI", (seq + 1) & 0xFFFF, session, op, len(data), opcode, 0, 0, 0)
        ln.mav.file_transfer_protocol_send(
            0, m.get_srcSystem(), m.get_srcComponent(), list(hdr + data) + [0] * (251 - len(hdr) - len(data))
        )

    def _send_queued_params(self, max_n: int = 40) -> None:
        for _ in range(max_n):
            try:
                ln, i = self._param_queue.popleft()
            except IndexError:
                return
            if ln in self.links:
                self._param_value(ln, i)
