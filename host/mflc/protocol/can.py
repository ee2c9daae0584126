"""CAN mapping of protocol v1: 11-bit identifiers with priorities, and segmentation for classic CAN and CAN FD.

Identifier (11 bits): ``priority:3 | msg_id:5 | node:3``; a lower priority value wins arbitration, so HIL
and actuator traffic (priority 0) goes before bulk table chunks (6, 7). ``node`` is the firmware node the
message concerns (1..7; 0 is reserved for the host), so one host can drive up to 7 boards on a bus.

Every CAN frame's last byte is a tail byte ``SOT:1 | EOT:1 | TOGGLE:1 | TRANSFER_ID:5`` (bit 7 first).
- Single-frame transfer (SOT=EOT=1, TOGGLE=0): ``payload | tail`` when payload+1 fits one frame. On CAN FD a
  frame length must be one of FD_LENGTHS: a fixed-length message is zero-padded before the tail to the
  smallest valid length (the receiver knows its length); a variable-length one whose length+1 is not valid
  goes as a transfer with header.
- Transfer with header: the first frame starts with ``length:u16 LE | crc16:u16 LE`` (crc16 as on serial:
  CRC-16/MCRF4XX over msg_id, payload, then CRC_EXTRA), then payload bytes; every frame but the last is full
  (8 or 64 bytes), the last is zero-padded before its tail byte (classic: to 8; FD: to the smallest valid
  length); TOGGLE alternates from 0; EOT marks the last. A transfer with header that fits one frame is sent
  with SOT=EOT=1 and TOGGLE=1, which tells it from a plain single frame.
The mapping is described in protocol/mflc.dbc (generated) for cantools.
"""

from __future__ import annotations

from dataclasses import dataclass

from mflc.errors import DecodeError, EncodeError
from mflc.protocol.framing import crc16
from mflc.protocol.messages import MESSAGES, Message

FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def can_id(msg_id: int, priority: int, node: int) -> int:
    """The 11-bit identifier of a message for a node."""
    if not (0 <= priority <= 7 and 0 < msg_id < 32 and 0 <= node <= 7):
        raise EncodeError(f"CAN id fields out of range: priority {priority}, msg {msg_id}, node {node}")
    return (priority << 8) | (msg_id << 3) | node


def split_can_id(ident: int) -> tuple[int, int, int]:
    """(priority, msg_id, node) of an 11-bit identifier."""
    return (ident >> 8) & 0x7, (ident >> 3) & 0x1F, ident & 0x7


def _tail(sot: bool, eot: bool, toggle: int, tid: int) -> int:
    return (sot << 7) | (eot << 6) | ((toggle & 1) << 5) | (tid & 0x1F)


def encode_can(msg: Message, node: int = 1, *, fd: bool = False, transfer_id: int = 0) -> list[tuple[int, bytes]]:
    """The CAN frames (identifier, data) carrying msg."""
    payload = msg.encode()
    ident = can_id(msg.ID, msg.PRIORITY, node)
    mtu = 64 if fd else 8
    per = mtu - 1
    fixed = msg.FIXED_LEN == msg.MAX_LEN
    if len(payload) <= per and (not fd or fixed or len(payload) + 1 in FD_LENGTHS):
        size = _fd_len(len(payload) + 1) if fd else len(payload) + 1
        return [(ident, payload.ljust(size - 1, b"\x00") + bytes([_tail(True, True, 0, transfer_id)]))]
    crc = crc16(bytes([msg.CRC_EXTRA]), crc16(bytes([msg.ID]) + payload))
    body = len(payload).to_bytes(2, "little") + crc.to_bytes(2, "little") + payload
    frames = []
    n = (len(body) + per - 1) // per
    for i in range(n):
        seg = body[i * per : (i + 1) * per]
        size = (_fd_len(len(seg) + 1) if fd else mtu) if i == n - 1 else mtu
        toggle = 1 if n == 1 else i
        frames.append((ident, seg.ljust(size - 1, b"\x00") + bytes([_tail(i == 0, i == n - 1, toggle, transfer_id)])))
    return frames


def _fd_len(n: int) -> int:
    """Smallest valid CAN FD data length >= n."""
    return next(v for v in FD_LENGTHS if v >= n)


@dataclass
class _Partial:
    buf: bytearray
    toggle: int
    tid: int


class CanReassembler:
    """Reassembles transfers per identifier; ``push()`` returns a message when one completes.

    Errors (bad toggle, missing start, CRC, length) raise DecodeError and drop that transfer only.
    """

    def __init__(self) -> None:
        self._partial: dict[int, _Partial] = {}

    def push(self, ident: int, data: bytes) -> Message | None:
        """Feeds one received frame; returns the completed message or None."""
        if not data:
            raise DecodeError("CAN frame without tail byte", "length")
        _, msg_id, _ = split_can_id(ident)
        cls = MESSAGES.get(msg_id)
        if cls is None:
            raise DecodeError(f"CAN: unknown message id {msg_id}", "unknown_msg")
        tail = data[-1]
        sot, eot, toggle, tid = bool(tail & 0x80), bool(tail & 0x40), (tail >> 5) & 1, tail & 0x1F
        seg = data[:-1]
        if sot and eot and toggle == 0:
            self._partial.pop(ident, None)
            if cls.FIXED_LEN == cls.MAX_LEN and len(data) > 8 and len(seg) > cls.FIXED_LEN:
                if any(seg[cls.FIXED_LEN :]) or _fd_len(cls.FIXED_LEN + 1) != len(data):
                    raise DecodeError(f"CAN FD: {cls.NAME} frame of {len(data)} B is not padded as specified", "length")
                seg = seg[: cls.FIXED_LEN]
            return cls.decode(seg)
        if sot and eot:
            return self._finish(cls, bytes(seg))
        if sot:
            self._partial[ident] = _Partial(bytearray(seg), 1, tid)
            return None
        p = self._partial.get(ident)
        if p is None:
            raise DecodeError(f"CAN: continuation of {cls.NAME} without a start frame", "state")
        if toggle != p.toggle or tid != p.tid:
            del self._partial[ident]
            raise DecodeError(f"CAN: {cls.NAME} toggle/transfer id out of sequence (frame lost)", "state")
        p.buf += seg
        p.toggle ^= 1
        if not eot:
            return None
        del self._partial[ident]
        return self._finish(cls, bytes(p.buf))

    @staticmethod
    def _finish(cls: type[Message], body: bytes) -> Message:
        if len(body) < 4:
            raise DecodeError("CAN: multi-frame transfer shorter than its header", "length")
        length = int.from_bytes(body[0:2], "little")
        crc = int.from_bytes(body[2:4], "little")
        payload = body[4 : 4 + length]
        if len(payload) != length:
            raise DecodeError(f"CAN: {cls.NAME} transfer of {len(payload)} B, header says {length}", "length")
        want = crc16(bytes([cls.CRC_EXTRA]), crc16(bytes([cls.ID]) + payload))
        if want != crc:
            raise DecodeError(f"CAN: {cls.NAME} transfer CRC mismatch", "crc")
        return cls.decode(payload)
