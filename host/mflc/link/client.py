"""The host's client of the firmware: handshake, parameters, table push/pull, modes, lockstep stepping.

One API over every transport (serial, pty, TCP, CAN, the native process, the QEMU image, a noisy line)::

    with FirmwareClient.open("native") as fw:      # or "qemu", "/dev/ttyACM0", "socket://...", "can:...",
        info = fw.hello()                          #    "faults:native?seed=1&corrupt=0.01&drop=0.01" (a noisy line)
        fw.set_params({"d1_capture": 0.35})
        fw.push_table(0, table_int16, version=1, disc_hash=h)
        fw.set_mode(Mode.LOCKSTEP, Policy.ROULETTE, seed=7)
        act, events = fw.step_cart(tick, x=0.0, xdot=0.0, theta=3.14, omega=0.0)

Protocol v2 (protocol/PROTOCOL.md, "Requests, replies and retries"): every request carries a sequence id; the
firmware executes requests in order and answers each one with a reply that echoes it. This client keeps every
request until a reply at or after it arrives, sends again what was not answered (after a timeout that adapts
to the link, at once when the firmware reports a gap or a frame it could not decode, with exponential backoff
up to RETRY_MAX_S), discards replies to other requests and duplicates by their sequence id, and delivers each
EXPERIENCE record exactly once and in order (asking the firmware again for records it missed). A lockstep
step sends its sensor frame again until the actuator frame of that tick arrives: the firmware answers a
repeated sensor frame from the frame it kept, so a tick never runs twice. `stats` counts what the link did.
"""

from __future__ import annotations

import logging
import math
import os
import time
import zlib
from collections import OrderedDict, deque
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass

import numpy as np

from mflc.errors import LinkError, LinkTimeoutError, ProtocolError, SessionLostError, TableError, VersionMismatchError
from mflc.link.transport import Transport, open_transport
from mflc.protocol import messages as M
from mflc.protocol import sparse
from mflc.protocol.framing import Deframer, cobs_encode, encode_frame, encode_frame_v1

log = logging.getLogger(__name__)

ERROR_NAMES = {e.value: e.name for e in M.Error}

#: the longest wait between two tries of the same request: after a link cut the link resumes within this
RETRY_MAX_S = 0.5
#: lower bounds of the adaptive retry timeout: lockstep steps, and every other request
STEP_RTO_MIN_S = 0.00015
CTL_RTO_MIN_S = 0.005
#: EXPERIENCE records held while an earlier one is missing (more than the firmware's ring of 16 would be lost)
EXP_HOLD_MAX = 64
#: share of lockstep steps that met a fault above which each step's frames go twice in one write (and below
#: which they go once again): on a noisy line a second copy saves most round trips, on a clean one it costs
REDUNDANT_ON, REDUNDANT_OFF = 0.05, 0.01

_ACK_OK = int(M.Error.OK)
_MSG_TABLE_CHUNK = M.TableChunkMsg.ID
_ACK_SEQUENCE = int(M.Error.SEQUENCE)


class FirmwareRefused(ProtocolError):
    """The firmware refused a request (ACK or ERROR): `code` names the reason (enum error of the schema)."""

    def __init__(self, msg: M.AckMsg | M.ErrorMsg, what: str) -> None:
        self.code = ERROR_NAMES.get(msg.code, str(msg.code))
        self.detail = msg.detail
        self.refused_id = msg.msg_id
        super().__init__(f"{what}: firmware refused with {self.code} (detail 0x{msg.detail:X})")


@dataclass(frozen=True)
class FirmwareInfo:
    """What the firmware said about itself in HELLO_ACK."""

    protocol_version: int
    schema_hash: int
    build_id: int
    board: str
    design: str
    max_tables: int
    table_capacity: int
    max_payload: int


@dataclass
class LinkStats:
    """What the link did since the handshake (for a monitor; `as_dict()` for JSON)."""

    requests: int = 0  #: requests sent (first transmissions)
    retransmits: int = 0  #: request frames sent again
    sensor_resends: int = 0  #: sensor frames sent again (the sensor or the actuator frame was lost)
    timeouts: int = 0  #: waits that ran out and were retried
    gaps: int = 0  #: ACK(SEQUENCE) received: the firmware missed a request and asked for it again
    bad_frames_fw: int = 0  #: frames the firmware could not decode (its ERROR notices)
    stale_replies: int = 0  #: replies to another request, or repeated ones, discarded
    repeated_acts: int = 0  #: actuator frames of a tick already answered, discarded
    exp_requests: int = 0  #: EXP_REQUESTs sent for missed EXPERIENCE records
    exp_duplicates: int = 0  #: EXPERIENCE records received again, discarded
    rx_errors: int = 0  #: frames this host could not decode (CRC, COBS, length...)

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class _Rto:
    """Retry timeout from measured round trips (RFC 6298: srtt + 4 rttvar), bounded below and above."""

    def __init__(self, initial: float, lo: float) -> None:
        self.srtt: float | None = None
        self.rttvar = 0.0
        self.initial = initial
        self.lo = lo

    def sample(self, rtt: float) -> None:
        if self.srtt is None:
            self.srtt, self.rttvar = rtt, rtt / 2
        else:
            self.rttvar += 0.25 * (abs(self.srtt - rtt) - self.rttvar)
            self.srtt += 0.125 * (rtt - self.srtt)

    def value(self) -> float:
        if self.srtt is None:
            return self.initial
        return min(RETRY_MAX_S, max(self.lo, self.srtt + 4.0 * self.rttvar))


def _behind(a: int, b: int) -> bool:
    """a <= b in 16-bit sequence arithmetic (within half the space)."""
    return ((b - a) & 0xFFFF) < 0x8000


class FirmwareClient:
    """Talks protocol v2 to one firmware over one transport."""

    def __init__(self, transport: Transport, *, timeout: float = 10.0) -> None:
        self.t = transport
        #: give up (LinkTimeoutError) when a request got no answer for this long, retrying meanwhile
        self.timeout = timeout
        self._rx = Deframer()
        self._queue: deque[M.Message] = deque()
        self.on_text: Callable[[M.TextMsg], None] | None = None
        self.on_telemetry: Callable[[M.TelemetryMsg], None] | None = None
        self.texts: deque[M.TextMsg] = deque(maxlen=1000)
        self.last_telemetry: M.TelemetryMsg | None = None
        self.last_heartbeat: M.HeartbeatMsg | None = None
        self.heartbeats = 0
        self.info: FirmwareInfo | None = None
        self.stats = LinkStats()
        self._out = bytearray()
        self._msg_based = transport.is_message_based
        self._t_err_seen = 0  # receive errors the message-based transport counted (CAN reassembly)
        self._byte_s = float(getattr(transport, "byte_time_s", 0.0))
        self._reset_session()
        if not self._msg_based:
            self.t.write(b"\x00")  # end whatever the line held before us

    def _reset_session(self) -> None:
        self._seq = 0  # sequence id of the last request sent
        #: requests not yet answered: seq -> encoded frame (or the message, on CAN), oldest first
        self._pending: OrderedDict[int, bytes | M.Message] = OrderedDict()
        self._nak_from: int | None = None  # the firmware asked for the requests from this seq again
        self._bad = False  # a frame was lost on the line (either direction) since the last send
        self._exp_next = 0  # sequence id of the next EXPERIENCE record expected
        self._exp_hold: dict[int, M.ExperienceMsg] = {}
        #: the requests answered lately (seq, msg id, chunk offset): the firmware repeats answers up to 64 seqs back
        self._acks_seen: deque[tuple[int, int, int]] = deque(maxlen=128)
        self._rto_step = _Rto(0.02, max(STEP_RTO_MIN_S, float(getattr(self.t, "step_rto_min_s", 0.0))))
        self._rto_ctl = _Rto(0.1, CTL_RTO_MIN_S)
        self._byte_err = 0.0  # estimated probability that a byte is corrupted on the line (chunk sizes)
        self._rx_err_seen = self._rx.error_count
        self._step_faults = 0.0  # moving share of lockstep steps that met a fault
        self.redundant = False  #: lockstep frames are sent twice (a noisy line: see REDUNDANT_ON)

    @classmethod
    def open(cls, conn: str, **kw: object) -> FirmwareClient:
        """Opens the transport a connection string names (mflc.link.transport) and returns a client."""
        return cls(open_transport(conn, **kw))

    def close(self) -> None:
        self.t.close()

    def __enter__(self) -> FirmwareClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -------------------------------------------------------------------------------- low level

    def _next_seq(self) -> int:
        s = (self._seq + 1) & 0xFFFF
        self._seq = s or 1  # 0 is "not a reply" in the firmware's messages
        return self._seq

    def send(self, msg: M.Message, *, flush: bool = True) -> None:
        """Sends one message (buffered with flush=False, so several go in one write).

        A request (a host message with a `seq`) gets the next sequence id and is kept until answered; a sensor
        frame gets the sequence id of the last request (it runs after it); a TABLE_CHUNK keeps the one given."""
        if msg.HAS_SEQ and msg.DIR in ("host->fw", "both") and not isinstance(msg, M.TableChunkMsg):
            msg.seq = self._next_seq()  # type: ignore[attr-defined]
            self.stats.requests += 1
            if self._msg_based:
                self._pending[msg.seq] = msg  # type: ignore[attr-defined]
                self.t.send_msg(msg)  # type: ignore[attr-defined]
                return
            frame = encode_frame(msg)
            self._pending[msg.seq] = frame  # type: ignore[attr-defined]
            self._out += frame
        elif msg.DIR == "sim->fw":
            msg.seq = self._seq  # type: ignore[attr-defined]
            if self._msg_based:
                self.t.send_msg(msg)  # type: ignore[attr-defined]
                return
            self._out += encode_frame(msg)
        elif self._msg_based:
            self.t.send_msg(msg)  # type: ignore[attr-defined]
            return
        else:
            self._out += encode_frame(msg)
        if flush:
            self.flush()

    def flush(self) -> None:
        if self._out:
            data, self._out = bytes(self._out), bytearray()
            self.t.write(data)

    def _retransmit(self, frm: int | None = None, extra: bytes | M.Message | None = None) -> None:
        """Sends again the unanswered requests (from seq `frm` on, else all) and then `extra` (a sensor frame)."""
        out = bytearray(self._out)
        self._out = bytearray()
        n = 0
        for s, f in self._pending.items():
            if frm is not None and not _behind(frm, s):
                continue
            n += 1
            if self._msg_based:
                self.t.send_msg(f)  # type: ignore[attr-defined]
            else:
                out += f  # type: ignore[arg-type]  # a byte link's pending frames are bytes
        self.stats.retransmits += n
        if n:
            log.debug("resending %d unanswered request(s)", n)
        if extra is not None:
            if self._msg_based:
                self.t.send_msg(extra)  # type: ignore[attr-defined]
            else:
                out += extra  # type: ignore[arg-type]  # bytes on a byte link
        if out:
            self.t.write(bytes(out))
        self._bad = False
        self._nak_from = None

    def _confirm(self, seq: int) -> None:
        """Every request up to seq was executed (the firmware executes them in order)."""
        p = self._pending
        while p:
            s = next(iter(p))
            if not _behind(s, seq):
                break
            del p[s]

    def _pump(self, timeout: float) -> bool:
        """Reads once; queues decoded messages (EXPERIENCE in order and once); True if anything arrived."""
        if self._msg_based:
            msgs = self.t.recv_msgs(timeout)  # type: ignore[attr-defined]
            errs = int(getattr(self.t, "errors", 0))
            if errs != self._t_err_seen:  # a frame from the firmware was dropped on the bus: resend at once
                self.stats.rx_errors += errs - self._t_err_seen
                self._t_err_seen = errs
                self._bad = True
        else:
            data = self.t.read(timeout)
            if not data:
                return False
            msgs = self._rx.feed_list(data)
            if self._rx.error_count != self._rx_err_seen:
                self._rx_err_seen = self._rx.error_count
                self.stats.rx_errors = self._rx.error_count
                self._bad = True
                self._note_errors(len(data))
        q = self._queue
        for m in msgs:
            cls = type(m)
            if cls is M.ExperienceMsg:
                self._experience(m)  # type: ignore[arg-type]
            elif cls is M.TextMsg:
                self.texts.append(m)  # type: ignore[arg-type]
                if self.on_text:
                    self.on_text(m)  # type: ignore[arg-type]
            elif cls is M.TelemetryMsg:
                self.last_telemetry = m  # type: ignore[assignment]
                if self.on_telemetry:
                    self.on_telemetry(m)  # type: ignore[arg-type]
            elif cls is M.AckMsg:
                if m.code == _ACK_SEQUENCE:  # type: ignore[attr-defined]
                    # (not deduplicated: each round of resending may get its own, and acting twice is harmless)
                    self.stats.gaps += 1
                    self._confirm((m.detail - 1) & 0xFFFF)  # type: ignore[attr-defined]
                    self._nak_from = m.detail & 0xFFFF  # type: ignore[attr-defined]
                    continue
                # A request has one answer: a later ACK for the same request is a late copy's (the firmware
                # answers a repeated request again, from its state now: an EXP_REQUEST it answered OK may get
                # RANGE once its records have left the ring). TABLE_CHUNKs share their TABLE_BEGIN's seq, so
                # each chunk's offset is its own key.
                mid = m.msg_id  # type: ignore[attr-defined]
                key = (m.seq, mid, m.detail if mid == _MSG_TABLE_CHUNK else -1)  # type: ignore[attr-defined]
                if key in self._acks_seen:
                    self.stats.stale_replies += 1
                    continue
                self._acks_seen.append(key)
                self._confirm(m.seq)  # type: ignore[attr-defined]
                q.append(m)
            elif cls is M.ErrorMsg:
                if m.msg_id == 0:  # type: ignore[attr-defined]
                    self.stats.bad_frames_fw += 1
                    self._bad = True
                    self._note_errors(0)
                    continue
                q.append(m)
            else:
                if cls is M.HeartbeatMsg:
                    # counted too: the reply to MODE/EPISODE is "a heartbeat after the request"
                    self.last_heartbeat = m  # type: ignore[assignment]
                    self.heartbeats += 1
                s = getattr(m, "seq", 0)
                if s and cls in (M.HeartbeatMsg, M.ParamValueMsg, M.TableStatusMsg, M.TableChunkMsg):
                    self._confirm(s)
                q.append(m)
        return True

    def _note_errors(self, nbytes: int) -> None:
        """Updates the estimate of the byte error rate (an error is taken as one corrupted byte in the last
        reads' bytes), which chooses the table chunk size."""
        self._byte_err = min(0.2, 0.7 * self._byte_err + 0.3 / max(64, nbytes + 64))

    def _experience(self, m: M.ExperienceMsg) -> None:
        """Delivers EXPERIENCE records to the queue in sequence order, each once."""
        d = (m.seq - self._exp_next) & 0xFFFF
        if d == 0:
            self._queue.append(m)
            self._exp_next = (self._exp_next + 1) & 0xFFFF
            hold = self._exp_hold
            while hold and self._exp_next in hold:
                self._queue.append(hold.pop(self._exp_next))
                self._exp_next = (self._exp_next + 1) & 0xFFFF
        elif d >= 0x8000 or m.seq in self._exp_hold:
            self.stats.exp_duplicates += 1
        elif len(self._exp_hold) < EXP_HOLD_MAX:
            self._exp_hold[m.seq] = m  # an earlier one is missing: held until it arrives (asked again)

    def _raise_for(self, m: M.Message, what: str) -> None:
        if isinstance(m, M.ErrorMsg) and m.code == M.Error.VERSION:
            raise SessionLostError(
                f"{what}: the firmware no longer knows this session (it restarted, or another "
                "host opened one): handshake and configure it again"
            )
        raise FirmwareRefused(m, what)  # type: ignore[arg-type]

    def wait_for(
        self,
        types: type[M.Message] | tuple[type[M.Message], ...],
        timeout: float | None = None,
        what: str = "reply",
        keep: bool = True,
        *,
        seq: int | None = None,
    ) -> M.Message:
        """The first queued/arriving message of one of `types` (with `seq`: the reply to that request; other
        replies of those types are stale and discarded); a refusal (ACK with a code, ERROR) raises
        FirmwareRefused. Sends nothing again: `request()` does.

        Messages of other types stay queued for whoever asks for them later (keep=False drops them)."""
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        skipped: list[M.Message] = []
        try:
            while True:
                while self._queue:
                    m = self._queue.popleft()
                    if isinstance(m, types) and (seq is None or getattr(m, "seq", None) == seq):
                        return m
                    if isinstance(m, M.AckMsg) and m.code != _ACK_OK and (seq is None or m.seq == seq):
                        raise FirmwareRefused(m, what)
                    if isinstance(m, M.ErrorMsg):
                        self._raise_for(m, what)
                    if seq is not None and isinstance(m, types):
                        self.stats.stale_replies += 1
                    elif keep:
                        skipped.append(m)
                left = deadline - time.monotonic()
                if left <= 0:
                    raise LinkTimeoutError(
                        f"no {what} from the firmware within {self.timeout if timeout is None else timeout} s "
                        f"(is it running, on this port, at this baud rate?)"
                    )
                self._pump(min(left, 0.05))
        finally:
            self._queue.extendleft(reversed(skipped))

    def request(
        self, msg: M.Message, reply: type[M.Message] | tuple[type[M.Message], ...], what: str, *, bulk_bytes: int = 0
    ) -> M.Message:
        """Sends a request and returns its reply, sending it again (with every unanswered request before it)
        until the reply arrives; raises FirmwareRefused on a refusal, LinkTimeoutError after `timeout` s
        without an answer. `bulk_bytes`: bytes sent just before it (their transmission time is allowed for)."""
        self._bad = False  # what went wrong before this request does not concern it
        self.send(msg)
        seq = msg.seq  # type: ignore[attr-defined]
        t0 = time.monotonic()
        give_up = t0 + self.timeout
        rto = self._rto_ctl.value() + bulk_bytes * self._byte_s
        due = t0 + rto
        tries = 1
        skipped: list[M.Message] = []
        try:
            while True:
                q = self._queue
                while q:
                    m = q.popleft()
                    ms = getattr(m, "seq", None)
                    if isinstance(m, reply) and ms == seq:
                        if tries == 1:
                            self._rto_ctl.sample(time.monotonic() - t0)
                        return m
                    if isinstance(m, M.AckMsg):
                        if ms == seq and m.code != _ACK_OK:
                            raise FirmwareRefused(m, what)
                        if m.code != _ACK_OK:
                            skipped.append(
                                m
                            )  # a refusal of a request sent before (wait=False): raised by the next step
                        continue
                    if isinstance(m, M.ErrorMsg):
                        self._raise_for(m, what)
                    if ms is not None and isinstance(m, reply):
                        self.stats.stale_replies += 1
                        continue
                    skipped.append(m)
                now = time.monotonic()
                if self._nak_from is not None or self._bad:
                    self._retransmit(self._nak_from)
                    tries += 1
                    due = now + rto
                elif now >= due:
                    if now >= give_up:
                        raise LinkTimeoutError(
                            f"no answer to {what} from the firmware within {self.timeout} s "
                            f"({tries} tries: is it running, on this port, at this baud rate?)"
                        )
                    self.stats.timeouts += 1
                    self._retransmit()
                    tries += 1
                    rto = min(RETRY_MAX_S, rto * 2)
                    due = now + rto
                self._pump(max(0.0, min(due, give_up) - time.monotonic()))
        finally:
            self._queue.extendleft(reversed(skipped))

    def drain(self, types: type[M.Message] | tuple[type[M.Message], ...]) -> list[M.Message]:
        """Removes and returns every queued message of `types` (no waiting)."""
        out: list[M.Message] = []
        rest: deque[M.Message] = deque()
        for m in self._queue:
            (out if isinstance(m, types) else rest).append(m)
        self._queue = rest
        return out

    # -------------------------------------------------------------------------------- session

    def hello(self, timeout: float = 15.0) -> FirmwareInfo:
        """Handshake; retries HELLO until answered (a booting board drops early bytes), ignoring whatever else
        arrives meanwhile (a stray ERROR, garbage). Every third try also goes in v1 framing, which a firmware
        of protocol v1 reads, so that its answer names its version.

        Raises VersionMismatchError naming both sides' protocol versions and schema hashes."""
        nonce = int.from_bytes(os.urandom(4), "little") or 1
        deadline = time.monotonic() + timeout
        self._rx.accept_v1 = True
        attempt = 0
        try:
            while True:
                attempt += 1
                hello = M.HelloMsg(protocol_version=M.PROTOCOL_VERSION, schema_hash=M.SCHEMA_HASH, nonce=nonce)
                if self._msg_based:
                    self.t.send_msg(hello)  # type: ignore[attr-defined]
                else:
                    self.t.write(encode_frame(hello) + (encode_frame_v1(hello) if attempt % 3 == 0 else b""))
                ack = self._wait_hello_ack(nonce, min(0.3, max(0.01, deadline - time.monotonic())))
                if ack is not None:
                    break
                if time.monotonic() >= deadline:
                    raise LinkTimeoutError(
                        f"the firmware did not answer HELLO within {timeout} s (silent peer: "
                        "wrong port, not flashed, or not running)"
                    )
        finally:
            self._rx.accept_v1 = False
        if ack.protocol_version != M.PROTOCOL_VERSION or ack.schema_hash != M.SCHEMA_HASH:
            raise VersionMismatchError(
                f"protocol mismatch: host speaks v{M.PROTOCOL_VERSION} (schema 0x{M.SCHEMA_HASH:08X}), firmware "
                f"v{ack.protocol_version} (schema 0x{ack.schema_hash:08X}); rebuild/flash the firmware from this "
                "checkout or use a host of the firmware's version"
            )
        self._queue.clear()
        self._out = bytearray()
        self.stats = LinkStats()
        self._reset_session()
        board = {b.value: b.name for b in M.Board}.get(ack.board, str(ack.board))
        design = {d.value: d.name for d in M.Design}.get(ack.design, str(ack.design))
        self.info = FirmwareInfo(
            ack.protocol_version,
            ack.schema_hash,
            ack.build_id,
            board,
            design,
            ack.max_tables,
            ack.table_capacity,
            ack.max_payload,
        )
        log.info(
            "firmware: protocol v%d, schema 0x%08X, board %s, design %s",
            self.info.protocol_version,
            self.info.schema_hash,
            self.info.board,
            self.info.design,
        )
        return self.info

    def _wait_hello_ack(self, nonce: int, timeout: float) -> M.HelloAckMsg | None:
        deadline = time.monotonic() + timeout
        while True:
            while self._queue:
                m = self._queue.popleft()
                if isinstance(m, M.HelloAckMsg) and m.nonce == nonce:
                    return m
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self._pump(min(left, 0.05))

    def heartbeat(self, tick: int = 0, *, flush: bool = True) -> None:
        """HEARTBEAT (a request: the firmware answers it with one)."""
        self.send(M.HeartbeatMsg(tick=tick & 0xFFFFFFFF, mode=0, flags=0), flush=flush)

    # -------------------------------------------------------------------------------- parameters

    def set_param(self, name: str, value: float) -> float:
        """Sets a parameter by name (SI units for q16 parameters); returns the value the firmware holds."""
        info = M.PARAMS.get(name)
        if info is None:
            raise ProtocolError(f"unknown parameter {name!r}; known: {', '.join(sorted(M.PARAMS))}")
        r = self.request(
            M.ParamSetMsg(param_id=info.id, value=info.to_raw(value)), M.ParamValueMsg, f"PARAM_SET {name}"
        )
        return info.from_raw(r.value)  # type: ignore[attr-defined]

    def set_params(self, values: dict[str, float]) -> None:
        """Sets several parameters, idle-only ones first (a new value of one may rebuild the tables). Setting a
        parameter to the value it has changes nothing in the firmware, so configuring again is harmless."""
        for name in sorted(values, key=lambda n: (not M.PARAMS[n].idle_only, n) if n in M.PARAMS else (False, n)):
            self.set_param(name, values[name])

    def get_param(self, name: str) -> float:
        info = M.PARAMS[name]
        r = self.request(M.ParamGetMsg(param_id=info.id), M.ParamValueMsg, f"PARAM_GET {name}")
        return info.from_raw(r.value)  # type: ignore[attr-defined]

    # -------------------------------------------------------------------------------- modes

    def wait_heartbeat(self, after: int, what: str, timeout: float | None = None) -> M.HeartbeatMsg:
        """Waits until more than `after` heartbeats arrived; an ERROR or a refusal on the way raises
        FirmwareRefused. Other messages stay queued. (set_mode and episode wait for the reply to their own
        request instead.)"""
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while self.heartbeats <= after:
            for m in list(self._queue):
                if isinstance(m, (M.ErrorMsg, M.AckMsg)) and (isinstance(m, M.ErrorMsg) or m.code != _ACK_OK):
                    self._queue.remove(m)
                    self._raise_for(m, what)
                if isinstance(m, M.HeartbeatMsg):
                    self._queue.remove(m)
            left = deadline - time.monotonic()
            if left <= 0:
                raise LinkTimeoutError(f"no reply to {what} from the firmware")
            self._pump(min(left, 0.05))
        self._queue = deque(m for m in self._queue if not isinstance(m, M.HeartbeatMsg))
        assert self.last_heartbeat is not None
        return self.last_heartbeat

    def set_mode(
        self,
        mode: M.Mode,
        policy: M.Policy = M.Policy.GREEDY,
        *,
        epsilon: float = 0.0,
        seed: int = 0,
        wait: bool = True,
    ) -> None:
        """MODE; with wait=False it is only queued (in lockstep it takes effect before the next sensor frame,
        and a refusal surfaces as FirmwareRefused from the next step)."""
        eps = min(65535, max(0, int(round(epsilon * 65535))))
        msg = M.ModeMsg(mode=int(mode), policy=int(policy), epsilon=eps, seed=seed & 0xFFFFFFFF)
        if wait:
            self.request(msg, M.HeartbeatMsg, "MODE")
        else:
            self.send(msg, flush=False)

    def episode(
        self, command: int, episode: int = 0, target: tuple[float, float] = (0.0, 0.0), *, wait: bool = True
    ) -> None:
        """EPISODE: 1 start, 2 end, 3 initialise (constraint the host detected)."""
        tgt = tuple(int(round(v * 1000)) for v in target)
        msg = M.EpisodeMsg(command=command, episode=episode & 0xFFFFFFFF, target=tgt)
        if wait:
            self.request(msg, M.HeartbeatMsg, "EPISODE")
        else:
            self.send(msg, flush=False)

    def q_update(self, table_id: int, state: int, action: int, value: int, *, flush: bool = False) -> None:
        """Single-entry update, applied by the firmware at its next tick boundary (also to a table that swaps
        in after it: PROTOCOL.md). Kept and sent again until a later reply shows it executed."""
        self.send(M.QUpdateMsg(table_id=table_id, state=state, action=action, value=value), flush=flush)

    # -------------------------------------------------------------------------------- tables

    def table_status(self, table_id: int) -> M.TableStatusMsg:
        """TABLE_STATUS: the active table's version and the CRC-32 of its content now (pending Q updates
        applied), and the reception state."""
        return self.request(M.TableQueryMsg(table_id=table_id), M.TableStatusMsg, "TABLE_QUERY")  # type: ignore[return-value]

    def table_crc(self, table_id: int) -> int:
        """CRC-32 of the firmware's active table content (as zlib.crc32 of its little-endian image)."""
        return self.table_status(table_id).active_crc32

    @staticmethod
    def image_crc(entries: np.ndarray) -> int:
        """CRC-32 of a dense int16 table as the firmware computes it (content CRC, transfer CRC)."""
        return zlib.crc32(np.ascontiguousarray(entries, dtype="<i2").tobytes()) & 0xFFFFFFFF

    def check_table(self, table_id: int, entries: np.ndarray) -> bool:
        """True if the firmware's active table holds exactly `entries` (a dense int16 table)."""
        return self.table_crc(table_id) == self.image_crc(entries)

    def ensure_table(
        self, table_id: int, entries: np.ndarray, *, version: int, disc_hash: int, frac_bits: int = 12
    ) -> M.TableStatusMsg:
        """Makes the firmware's active table `entries`: nothing is sent if it holds them already (a resume
        against a running firmware), else a push with `version` or, if the firmware's is not older, its
        version + 1. Returns the final TABLE_STATUS."""
        st = self.table_status(table_id)
        if st.active_version > 0 and st.active_crc32 == self.image_crc(entries) and st.state != M.TableState.READY:
            return st
        return self.push_table(
            table_id, entries, version=max(version, st.active_version + 1), disc_hash=disc_hash, frac_bits=frac_bits
        )

    def push_table(
        self,
        table_id: int,
        entries: np.ndarray,
        *,
        version: int,
        disc_hash: int,
        frac_bits: int = 12,
        drop_chunks: Iterable[int] = (),
        max_rounds: int = 200,
    ) -> M.TableStatusMsg:
        """Transfers a dense int16 table [state][action] and commits it; resends chunks the firmware lacks.

        `drop_chunks` skips those chunks (of the first round's chunking) on the first round (to exercise the
        resume path). Returns the final TABLE_STATUS (READY: swapped in at the firmware's next tick boundary).
        Raises FirmwareRefused."""
        a = np.ascontiguousarray(entries, dtype="<i2")
        if a.ndim != 2:
            raise TableError(f"table must be 2-D [state][action], got shape {a.shape}")
        image = a.tobytes()
        crc = zlib.crc32(image) & 0xFFFFFFFF
        begin = M.TableBeginMsg(
            table_id=table_id,
            version=version,
            kind=0,
            n_states=a.shape[0],
            n_actions=a.shape[1],
            frac_bits=frac_bits,
            default_value=0,
            n_records=0,
            disc_hash=disc_hash,
            size=len(image),
            crc32=crc,
        )
        return self._transfer(begin, image, drop_chunks, max_rounds)

    def chunk_size(self) -> int:
        """Table chunk size for the link's estimated byte error rate p: the multiple of the granule up to
        table_chunk_size that maximises the expected goodput n (1 - p)^(n + 16) (a frame adds about 16 bytes)."""
        p = self._byte_err
        if p <= 1e-5:
            return M.TABLE_CHUNK_SIZE
        g = M.TABLE_GRANULE
        best, best_n = 0.0, g
        for n in range(g, M.TABLE_CHUNK_SIZE + 1, g):
            v = n * (1.0 - p) ** (n + 16)
            if v > best:
                best, best_n = v, n
        return best_n

    def _transfer(
        self, begin: M.TableBeginMsg, image: bytes, drop_chunks: Iterable[int] = (), max_rounds: int = 200
    ) -> M.TableStatusMsg:
        """TABLE_BEGIN, the chunks (resending the granules TABLE_STATUS reports missing), TABLE_COMMIT."""
        self.request(begin, M.TableStatusMsg, "TABLE_BEGIN")
        bseq = begin.seq
        g = M.TABLE_GRANULE
        n_gran = -(-len(image) // g)
        missing = list(range(n_gran))
        dropped = set(drop_chunks)
        first = True
        stalled = 0
        for _ in range(max_rounds):
            cs = self.chunk_size()
            per = cs // g
            sent = 0
            runs: list[tuple[int, int]] = []
            for gi in missing:  # group missing granules into chunks of at most `per` granules
                if runs and runs[-1][0] + runs[-1][1] == gi and runs[-1][1] < per:
                    runs[-1] = (runs[-1][0], runs[-1][1] + 1)
                else:
                    runs.append((gi, 1))
            for k, (gi, cnt) in enumerate(runs):
                if first and k in dropped:
                    continue
                off = gi * g
                data = image[off : off + cnt * g]
                self.send(M.TableChunkMsg(table_id=begin.table_id, offset=off, seq=bseq, data=data), flush=False)
                sent += len(data) + 16
            first = False
            st: M.TableStatusMsg = self.request(
                M.TableQueryMsg(table_id=begin.table_id), M.TableStatusMsg, "TABLE_QUERY", bulk_bytes=sent
            )  # type: ignore[assignment]
            if st.state != M.TableState.RECEIVING or st.missing == 0:
                break
            before = len(missing)
            missing = [st.first_missing + i for i in range(len(st.bitmap) * 8) if st.bitmap[i // 8] >> (i % 8) & 1]
            reported_to = st.first_missing + len(st.bitmap) * 8
            missing = [gi for gi in missing if gi < n_gran] + list(range(reported_to, n_gran))
            if sent:
                lost = len(missing) / max(1, before)
                if lost > 0:  # the share of granules lost tells the byte error rate of this link
                    p = -math.log(max(1e-9, 1.0 - min(0.999, lost))) / (cs + 16)
                    self._byte_err = min(0.2, max(self._byte_err, p))
            stalled = stalled + 1 if len(missing) >= before else 0
            if stalled >= 20:
                raise TableError(
                    f"table transfer makes no progress: {len(missing)} of {n_gran} granules still "
                    "missing after 20 rounds (link too noisy?)"
                )
        return self.request(
            M.TableCommitMsg(table_id=begin.table_id),
            M.TableStatusMsg,  # type: ignore[return-value]
            "TABLE_COMMIT",
        )

    def push_sparse_table(
        self,
        table_id: int,
        rows: dict[int, Iterable[int]],
        *,
        n_states: int,
        n_actions: int,
        version: int,
        disc_hash: int,
        default_value: int = 0,
        frac_bits: int = 12,
        max_rounds: int = 200,
    ) -> M.TableStatusMsg:
        """Transfers a sparse table (kind 1, firmware/core/qtable.h) and commits it.

        `rows` maps state index -> its n_actions int16 entries; every other state reads `default_value`.
        The image is the records `state:u16 or u32 | q[n_actions]:i16`, sorted by state (mflc.protocol.sparse).
        Returns the final TABLE_STATUS; raises FirmwareRefused (e.g. NOSPACE beyond the slot's capacity).
        """
        image: bytearray | bytes = bytearray()
        for s in sorted(rows):
            q = np.asarray(list(rows[s]), dtype="<i2")
            if not 0 <= s < n_states or q.shape != (n_actions,):
                raise TableError(f"sparse row {s}: state must be in [0, {n_states}) with {n_actions} entries")
            image += sparse.record(n_states, s, q.tobytes())
        image = bytes(image)
        crc = zlib.crc32(image) & 0xFFFFFFFF
        begin = M.TableBeginMsg(
            table_id=table_id,
            version=version,
            kind=1,
            n_states=n_states,
            n_actions=n_actions,
            frac_bits=frac_bits,
            default_value=default_value,
            n_records=len(rows),
            disc_hash=disc_hash,
            size=len(image),
            crc32=crc,
        )
        return self._transfer(begin, image, (), max_rounds)

    def pull_table(self, table_id: int, n_states: int, n_actions: int) -> np.ndarray:
        """Reads the active dense table back with TABLE_READ."""
        size = 2 * n_states * n_actions
        out = bytearray()
        while len(out) < size:
            off = len(out)
            n = min(self.chunk_size(), size - off)
            ch = self.request(M.TableReadMsg(table_id=table_id, offset=off, length=n), M.TableChunkMsg, "TABLE_READ")
            if ch.offset != off or len(ch.data) != n:  # type: ignore[attr-defined]
                raise TableError(f"TABLE_READ answered offset {ch.offset} length {len(ch.data)}, asked {off}/{n}")  # type: ignore[attr-defined]
            out += ch.data  # type: ignore[attr-defined]
        return np.frombuffer(bytes(out), dtype="<i2").reshape(n_states, n_actions).copy()

    def pull_sparse_table(
        self, table_id: int, n_records: int, n_states: int, n_actions: int, default_value: int = 0
    ) -> np.ndarray:
        """Reads the active sparse table's ``n_records`` records back with TABLE_READ, as the dense int16 table
        [state][action] it stands for (absent states: ``default_value``)."""
        stride = sparse.stride(n_states, n_actions)
        size = n_records * stride
        out = bytearray()
        while len(out) < size:
            off = len(out)
            n = min(self.chunk_size(), size - off)
            ch = self.request(M.TableReadMsg(table_id=table_id, offset=off, length=n), M.TableChunkMsg, "TABLE_READ")
            if ch.offset != off or len(ch.data) != n:  # type: ignore[attr-defined]
                raise TableError(f"TABLE_READ answered offset {ch.offset} length {len(ch.data)}, asked {off}/{n}")  # type: ignore[attr-defined]
            out += ch.data  # type: ignore[attr-defined]
        dense = np.full((n_states, n_actions), default_value, dtype=np.int16)
        for i in range(n_records):
            s, row = sparse.parse_record(n_states, bytes(out[i * stride : (i + 1) * stride]))
            if s >= n_states:
                raise TableError(f"sparse record {i}: state {s} beyond the table's {n_states}")
            dense[s] = np.frombuffer(row, dtype="<i2")
        return dense

    # -------------------------------------------------------------------------------- lockstep

    _CART_ID = bytes((M.HilCartMsg.ID,))
    _CART_EXTRA = bytes((M.HilCartMsg.CRC_EXTRA,))

    def step_cart(
        self, tick: int, x: float, xdot: float, theta: float, omega: float, timeout: float | None = None
    ) -> tuple[M.ActCartMsg, list[M.ExperienceMsg]]:
        """One lockstep tick of the cart-pendulum: sends HIL_CART (SI values, scaled and saturated by the schema's
        codec), returns the ACT_CART for that tick and the experience records emitted during it (pending
        buffered messages, e.g. Q updates, go first)."""
        if self._msg_based:
            msg = M.HilCartMsg.from_si(tick & 0xFFFF, x, xdot, theta, omega, self._seq)
            self.t.send_msg(msg)  # type: ignore[attr-defined]
            return self._await_reply(tick & 0xFFFF, M.ActCartMsg, "HIL_CART", timeout, msg)  # type: ignore[return-value]
        # the frame encode_frame(HilCartMsg.from_si(...)) makes, written out: this runs once per 10 ms tick
        raw = self._CART_ID + M.HilCartMsg.encode_si(tick & 0xFFFF, x, xdot, theta, omega, self._seq)
        frame = cobs_encode(raw + zlib.crc32(self._CART_EXTRA, zlib.crc32(raw)).to_bytes(4, "little")) + b"\x00"
        self._out += frame
        if self.redundant:
            frame += frame  # the firmware runs the first copy that arrives and answers the other from its kept frame
            self._out.extend(bytes(self._out))
        data, self._out = bytes(self._out), bytearray()
        self.t.write(data)
        return self._await_reply(tick & 0xFFFF, M.ActCartMsg, "HIL_CART", timeout, frame)  # type: ignore[return-value]

    def step_hil(
        self, msg: M.Message, reply_type: type[M.Message], timeout: float | None = None, *, flush: bool = True
    ) -> tuple[M.Message, list[M.ExperienceMsg]]:
        """One lockstep tick of any design: sends the HIL sensor frame `msg` (its `tick` field is the tick
        number), returns the `reply_type` actuator frame echoing that tick and the experience records emitted
        during the tick. The sensor frame is sent again until that actuator frame arrives (the firmware never
        runs a tick twice); actuator frames of other ticks are late copies and discarded."""
        msg.seq = self._seq  # type: ignore[attr-defined]
        again: bytes | M.Message = msg if self._msg_based else encode_frame(msg)
        if self._msg_based:
            self.t.send_msg(msg)  # type: ignore[attr-defined]
        else:
            self._out += again  # type: ignore[arg-type]  # encode_frame's bytes on a byte link
            if self.redundant:
                again += again  # type: ignore[operator]
                self._out.extend(bytes(self._out))
            if flush:
                self.flush()
        return self._await_reply(msg.tick & 0xFFFF, reply_type, msg.NAME, timeout, again)  # type: ignore[attr-defined]

    def _await_reply(
        self, want: int, reply_type: type[M.Message], what: str, timeout: float | None, again: bytes | M.Message
    ) -> tuple[M.Message, list[M.ExperienceMsg]]:
        """The `reply_type` frame echoing tick `want` and the experience records of the tick, resending the
        sensor frame `again` (and unanswered requests before it) until they are in."""
        exps: list[M.ExperienceMsg] = []
        act: M.Message | None = None
        self._bad = False  # what went wrong before this tick's frame does not concern it
        t0 = time.monotonic()
        give_up = t0 + (self.timeout if timeout is None else timeout)
        rto = self._rto_step.value()
        due = t0 + rto
        resent = False
        faulted = False
        partial_due = 0.0  # a frame started but its end has not come: its delimiter may be lost on the line
        grace_due = 0.0  # redundant copies: after a fault, the other copy may still bring the answer
        q = self._queue
        rx = self._rx
        while True:
            while q:
                m = q.popleft()
                cls = type(m)
                if cls is M.ExperienceMsg:
                    exps.append(m)  # type: ignore[arg-type]
                elif cls is reply_type:
                    if m.tick != want:  # type: ignore[attr-defined]
                        self.stats.repeated_acts += 1  # a late copy of an earlier tick's frame
                    elif act is None:
                        act = m
                    else:
                        self.stats.repeated_acts += 1
                elif cls is M.AckMsg:
                    if m.code != _ACK_OK:  # type: ignore[attr-defined]
                        raise FirmwareRefused(m, what)  # type: ignore[arg-type]
                elif cls is M.ErrorMsg:
                    self._raise_for(m, what)
            if act is not None:
                if (act.exp_seq - self._exp_next) & 0xFF == 0:  # type: ignore[attr-defined]
                    if self._pending:
                        self._confirm(self._seq)  # the tick ran after every request before it
                    if not resent:
                        self._rto_step.sample(time.monotonic() - t0)
                    faulted = faulted or self._bad or resent or self._nak_from is not None
                    self._bad = False
                    self._nak_from = None  # the tick ran: every request before it was executed
                    f = self._step_faults = 0.98 * self._step_faults + (0.02 if faulted else 0.0)
                    if f > REDUNDANT_ON:
                        self.redundant = True
                    elif f < REDUNDANT_OFF:
                        self.redundant = False
                    return act, exps
                # records of this tick are missing: ask for them (they join `exps` through the queue)
                self._ask_experience(what)
                continue
            now = time.monotonic()
            if rx.pending and not partial_due:
                # (half the retry timeout at least: on a TCP link frames arrive in pieces, and before any round
                # trip was measured the initial timeout holds)
                partial_due = now + max(0.0001, 3.0 * (self._rto_step.srtt or 0.0), 0.5 * rto)
            if self.redundant and (self._nak_from is not None or self._bad) and not grace_due:
                faulted = True
                grace_due = now + max(0.0001, self._rto_step.srtt or 0.0)  # the second copy's answer may follow
            if grace_due and now < grace_due:
                pass
            elif self._nak_from is not None or self._bad or (partial_due and now >= partial_due and rx.pending):
                # the firmware reported a gap or a frame it could not decode, a frame arrived corrupted, or one
                # stopped short: send again now (a repeated frame behind the broken one is recovered by resync)
                self._retransmit(self._nak_from, again)
                self.stats.sensor_resends += 1
                resent = True
                partial_due = grace_due = 0.0
                due = now + rto
            elif now >= due:
                if now >= give_up:
                    raise LinkTimeoutError(
                        f"lockstep: no {reply_type.NAME} for tick {want} within "
                        f"{self.timeout if timeout is None else timeout} s"
                    )
                self.stats.timeouts += 1
                self._retransmit(None, again)
                self.stats.sensor_resends += 1
                resent = True
                rto = min(RETRY_MAX_S, rto * 2)
                due = now + rto
            until = min(due, give_up)
            if partial_due:
                until = min(until, partial_due)
            if grace_due and grace_due > now:
                until = min(until, grace_due)
            self._pump(max(0.0, until - time.monotonic()))

    def _ask_experience(self, what: str) -> None:
        """EXP_REQUEST for the records from the next expected one; they arrive in the queue in order."""
        want_from = self._exp_next
        self.stats.exp_requests += 1
        ack = self.request(M.ExpRequestMsg(from_seq=want_from), M.AckMsg, f"{what}: EXP_REQUEST")
        if ack.code == M.Error.RANGE:  # type: ignore[attr-defined]
            raise ProtocolError(
                f"experience records from {want_from} are gone from the firmware's ring "
                f"(oldest kept {ack.detail}): learning updates were lost"  # type: ignore[attr-defined]
            )  # type: ignore[attr-defined]

    def step_drone(
        self,
        tick: int,
        pos: tuple[float, float, float],
        vel: tuple[float, float, float],
        att: tuple[float, float, float],
        timeout: float | None = None,
    ) -> tuple[M.ActDroneMsg, list[M.ExperienceMsg]]:
        """One lockstep tick of the drone (HIL_DRONE -> ACT_DRONE); SI units in the schema's frame (m, m/s, rad)."""
        msg = M.HilDroneMsg.from_si(tick & 0xFFFF, pos, vel, att)
        return self.step_hil(msg, M.ActDroneMsg, timeout)  # type: ignore[return-value]

    def step_robot(
        self,
        tick: int,
        x: float,
        y: float,
        heading: float,
        goal_dist: float,
        goal_bearing: float,
        obst_dist: float,
        obst_bearing: float,
        flags: int = 0,
        timeout: float | None = None,
        obst2_dist: float = 30.0,
        obst2_bearing: float = 0.0,
    ) -> tuple[M.ActRobotMsg, list[M.ExperienceMsg]]:
        """One lockstep tick of the mobile robot (HIL_ROBOT -> ACT_ROBOT); SI units (m, rad). The second-nearest
        obstacle defaults to none (30 m)."""
        msg = M.HilRobotMsg.from_si(
            tick & 0xFFFF,
            x,
            y,
            heading,
            goal_dist,
            goal_bearing,
            obst_dist,
            obst_bearing,
            obst2_dist,
            obst2_bearing,
            flags & 0xFF,
        )
        return self.step_hil(msg, M.ActRobotMsg, timeout)  # type: ignore[return-value]

    def pump(self, timeout: float) -> bool:
        """Reads what arrived within `timeout` s (one read) and queues it; True if anything arrived. For
        callers that run their own loop (the real-time HIL bridge) together with drain(). Requests the
        firmware reports missing are sent again here."""
        got = self._pump(timeout)
        if self._nak_from is not None:
            self._retransmit(self._nak_from)
        self._bad = False
        return got


def open_firmware(conn: str, **kw: object) -> FirmwareClient:
    """Opens and handshakes; raises LinkError, LinkTimeoutError or VersionMismatchError with the reason."""
    fw = FirmwareClient.open(conn, **kw)
    try:
        fw.hello()
    except BaseException:
        fw.close()
        raise
    return fw


__all__ = [
    "FirmwareClient",
    "FirmwareInfo",
    "FirmwareRefused",
    "LinkError",
    "LinkStats",
    "SessionLostError",
    "open_firmware",
]
