"""Serial framing of protocol v2: COBS byte stuffing, 0x00 delimiter, CRC-32 with schema fingerprint.

Frame on the wire: ``COBS(id:u8 | payload | crc32:u32 LE) 0x00`` where crc32 (zlib's CRC-32) covers id and
payload and then one more byte, the message's ``CRC_EXTRA`` (protocol/PROTOCOL.md, with the residual error
probability). The frozen messages (HELLO, HELLO_ACK, ERROR) can also be written and read in v1 framing
(CRC-16/MCRF4XX instead of the CRC-32), so a peer of protocol v1 is told in words that the versions differ.
Mirrors firmware/core/proto/frame.c.
"""

from __future__ import annotations

import binascii
import zlib
from collections import Counter
from collections.abc import Iterator

from mflc.errors import DecodeError, EncodeError
from mflc.protocol.messages import MAX_PAYLOAD, MESSAGES, Message

MAX_RAW = 1 + MAX_PAYLOAD + 4
MIN_ENCODED = 6  # COBS code byte, id, crc32: no frame is shorter
MAX_ENCODED = MAX_RAW + MAX_RAW // 254 + 2


#: Bit reversal of every byte value, and of every 16-bit value.
_REV8 = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))
_REV16 = [(_REV8[v & 0xFF] << 8) | _REV8[v >> 8] for v in range(65536)]


def crc16_bitwise(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/MCRF4XX accumulate, byte by byte as frame.c does it (the reference for ``crc16``)."""
    for b in data:
        tmp = (b ^ crc) & 0xFF
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


def crc16(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/MCRF4XX accumulate (check value of b"123456789" is 0x6F91).

    MCRF4XX is the bit-reflected form of the CCITT polynomial 0x1021 without a final XOR, so it equals
    the non-reflected CRC (``binascii.crc_hqx``, in C) of the bit-reversed bytes, bit-reversed back:
    about 15x faster than the Python loop of ``crc16_bitwise``, which the tests compare it with.
    """
    return _REV16[binascii.crc_hqx(bytes(data).translate(_REV8), _REV16[crc])]


def cobs_encode(raw: bytes) -> bytes:
    """COBS-encodes raw (no delimiter appended)."""
    out = bytearray()
    for run in bytes(raw).split(b"\x00"):
        # a run of non-zero bytes between zeros: full 254-byte blocks (code 0xFF, no implied zero) then the rest
        while len(run) >= 0xFE:
            out.append(0xFF)
            out += run[:0xFE]
            run = run[0xFE:]
        out.append(len(run) + 1)
        out += run
    return bytes(out)


def cobs_decode(enc: bytes) -> bytes:
    """Decodes one COBS block sequence; raises DecodeError(code="cobs") on a malformed one."""
    out = bytearray()
    r, n = 0, len(enc)
    while r < n:
        code = enc[r]
        r += 1
        if code == 0 or code - 1 > n - r:
            raise DecodeError(f"COBS: bad code byte {code} at {r - 1}", "cobs")
        out += enc[r : r + code - 1]
        r += code - 1
        if code != 0xFF and r < n:
            out.append(0)
    return bytes(out)


RESYNC_TRIES = 4


def _plausible(cls: type[Message] | None, plen: int) -> bool:
    """A known message id with a payload length it can have."""
    if cls is None or plen < cls.FIXED_LEN or plen > cls.MAX_LEN:
        return False
    elem = getattr(cls, "_ELEM_SIZE", 0)
    return plen == cls.FIXED_LEN if not elem else (plen - cls.FIXED_LEN) % elem == 0


def resync_decode(run: bytes) -> Message | None:
    """Recovers a frame preceded by garbage that had no delimiter: tries the suffixes of run that are valid
    COBS chains ending exactly at its end and that would decode to a known id with a length it can have,
    shortest first, at most RESYNC_TRIES CRC checks (as frame.c). One pass from the end: ok(k) = run[k] != 0
    and k + run[k] <= n and ok(k + run[k]), ok(n); w(k) = the decoded length of the suffix from k."""
    n = len(run)
    ok = bytearray(n + 1)
    ok[n] = 1
    w = [0] * (n + 1)
    tries = 0
    for k in range(n - 1, 0, -1):
        c = run[k]
        j = k + c
        if not c or j > n or not ok[j]:
            continue
        ok[k] = 1
        w[k] = c - 1 + (1 if c != 0xFF and j < n else 0) + w[j]
        if n - k < MIN_ENCODED or c == 1 or not _plausible(MESSAGES.get(run[k + 1]), w[k] - 5):
            continue  # not a frame of this schema: no CRC check spent on it
        tries += 1
        try:
            return decode_frame(run[k:])
        except DecodeError:
            if tries >= RESYNC_TRIES:
                return None
    return None


def frame_crc(raw: bytes, crc_extra: int) -> int:
    """The v2 frame check of id + payload: CRC-32 (zlib) over raw, then over the CRC_EXTRA byte."""
    return zlib.crc32(bytes((crc_extra,)), zlib.crc32(raw))


def encode_frame(msg: Message) -> bytes:
    """The complete v2 frame of msg, delimiter included."""
    payload = msg.encode()
    if len(payload) > MAX_PAYLOAD:
        raise EncodeError(f"{msg.NAME}: payload {len(payload)} B > {MAX_PAYLOAD}")
    raw = bytes([msg.ID]) + payload
    return cobs_encode(raw + frame_crc(raw, msg.CRC_EXTRA).to_bytes(4, "little")) + b"\x00"


def encode_frame_v1(msg: Message) -> bytes:
    """A frozen message in v1 framing (CRC-16), as a peer of protocol v1 reads it; delimiter included."""
    if not msg.FROZEN:
        raise EncodeError(f"{msg.NAME} is not frozen: only HELLO, HELLO_ACK and ERROR have a v1 framing")
    raw = bytes([msg.ID]) + msg.encode()
    return cobs_encode(raw + crc16(raw + bytes([msg.CRC_EXTRA])).to_bytes(2, "little")) + b"\x00"


def decode_frame(enc: bytes, *, accept_v1: bool = False) -> Message:
    """Decodes one frame given without its delimiter; raises DecodeError with code cobs|length|unknown_msg|crc.

    accept_v1: a frozen message of exactly its v1 length with a valid v1 CRC-16 is accepted too (the handshake
    with a peer of another version)."""
    raw = cobs_decode(enc)
    if len(raw) < 3:
        raise DecodeError(f"frame of {len(raw)} B is shorter than id + crc", "length")
    cls = MESSAGES.get(raw[0])
    if cls is None:
        raise DecodeError(f"unknown message id {raw[0]}", "unknown_msg")
    if accept_v1 and cls.FROZEN and len(raw) == 3 + cls.FIXED_LEN:
        if crc16(raw[:-2] + bytes([cls.CRC_EXTRA])) == int.from_bytes(raw[-2:], "little"):
            return cls.decode(raw[1:-2])
    if len(raw) < 5:
        raise DecodeError(f"frame of {len(raw)} B is shorter than id + crc", "length")
    crc = frame_crc(raw[:-4], cls.CRC_EXTRA)
    got = int.from_bytes(raw[-4:], "little")
    if crc != got:
        raise DecodeError(
            f"{cls.NAME}: CRC 0x{got:08X} != 0x{crc:08X} (corrupt, or peer built from another schema)", "crc"
        )
    return cls.decode(raw[1:-4])


class Deframer:
    """Splits a byte stream at 0x00 delimiters and decodes frames, resynchronising after any error.

    ``feed()`` yields decoded messages; dropped frames are counted in ``errors`` (by code) and the last one is
    kept in ``last_error``. ``feed_results()`` yields the DecodeError objects too.
    """

    def __init__(self) -> None:
        #: also accept frozen messages in v1 framing (set by the client during the handshake only)
        self.accept_v1 = False
        self._buf = bytearray()
        self._overflow = False
        self.frames_ok = 0
        self.errors: Counter[str] = Counter()
        self.error_count = 0  # sum of errors, kept as an int for the per-tick hot path
        self._last_frame: bytes | None = None
        self._last_msg: Message | None = None
        self.last_error: DecodeError | None = None
        self.resyncs = 0

    @property
    def pending(self) -> int:
        """Bytes of a frame whose delimiter has not arrived yet."""
        return len(self._buf)

    def feed_results(self, data: bytes) -> Iterator[Message | DecodeError]:
        """Feeds bytes; yields each decoded message or the DecodeError of each dropped frame."""
        if not self._buf and not self._overflow and data[-1:] == b"\x00" and len(data) <= 4096:
            # the common case on a quiet link: whole frames only, nothing pending (the slow path gives the same)
            for frame in bytes(data).split(b"\x00")[:-1]:
                if frame:
                    yield self._decode_one(frame)
            return
        start = 0
        while True:
            z = data.find(b"\x00", start)
            chunk = data[start:] if z < 0 else data[start:z]
            if not self._overflow:
                self._buf += chunk
                if len(self._buf) > MAX_ENCODED:
                    self._overflow = True
                    self._buf.clear()
            if z < 0:
                return
            start = z + 1
            frame, over = bytes(self._buf), self._overflow
            self._buf.clear()
            self._overflow = False
            if over:
                err = DecodeError(f"frame longer than {MAX_ENCODED} B dropped", "oversize")
                self.errors[err.code] += 1
                self.error_count += 1
                self.last_error = err
                yield err
            elif frame:
                yield self._decode_one(frame)

    def _decode_one(self, frame: bytes) -> Message | DecodeError:
        """One delimited frame: the message (resynchronised if garbage preceded it) or the counted error. A frame
        byte-identical to the last one decoded (a copy on a noisy line) is the same message object again."""
        if frame == self._last_frame:
            self.frames_ok += 1
            return self._last_msg  # type: ignore[return-value]
        if len(frame) > MAX_ENCODED:
            err = DecodeError(f"frame longer than {MAX_ENCODED} B dropped", "oversize")
        else:
            try:
                msg = decode_frame(frame, accept_v1=self.accept_v1)
            except DecodeError as e:
                err = e
                rec = resync_decode(frame) if len(frame) > 5 else None
                if rec is not None:
                    self.resyncs += 1
                    self.frames_ok += 1
                    return rec
            else:
                self.frames_ok += 1
                self._last_frame, self._last_msg = frame, msg
                return msg
        self.errors[err.code] += 1
        self.error_count += 1
        self.last_error = err
        return err

    def feed_list(self, data: bytes) -> list[Message]:
        """``list(feed(data))``, without the generators in the common case of whole frames on a quiet link."""
        if not self._buf and not self._overflow and data[-1:] == b"\x00" and len(data) <= 4096:
            out = []
            for frame in bytes(data).split(b"\x00")[:-1]:
                if frame:
                    r = self._decode_one(frame)
                    if not isinstance(r, DecodeError):
                        out.append(r)
            return out
        return list(self.feed(data))

    def feed(self, data: bytes) -> Iterator[Message]:
        """Feeds bytes; yields decoded messages only (errors are counted)."""
        for r in self.feed_results(data):
            if not isinstance(r, DecodeError):
                yield r
