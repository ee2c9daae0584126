"""Protocol v1 in Python: golden vectors, round trips, bit flips, resync, fingerprints, and C/Python agreement."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mflc.errors import DecodeError, EncodeError
from mflc.protocol import messages as M
from mflc.protocol.framing import Deframer, crc16, decode_frame, encode_frame

from conftest import ROOT, build_dir, need

VECTORS = ROOT / "protocol" / "vectors" / "vectors.txt"
LIMITS = {"B": (0, 255), "b": (-128, 127), "H": (0, 65535), "h": (-32768, 32767), "I": (0, 2**32 - 1),
          "i": (-(2**31), 2**31 - 1)}


def load_vectors() -> list[tuple[str, bytes, str]]:
    out = []
    for line in VECTORS.read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        name, hx, text = line.split("\t")
        out.append((name, bytes.fromhex(hx), text))
    return out


def parse_text(text: str) -> M.Message:
    """The text form back into a message (the same form the C tool parses)."""
    name, *kv = text.split(" ")
    cls = M.BY_NAME[name]
    kw = {}
    for item in kv:
        k, v = item.split("=", 1)
        if v.startswith("["):
            vals = [int(x) for x in v[1:-1].split(",") if x]
            default = cls.__dataclass_fields__[k].default
            kw[k] = bytes(vals) if cls.__dataclass_fields__[k].type == "bytes" else (
                tuple(vals) if isinstance(default, tuple) else vals)
        else:
            kw[k] = int(v)
    return cls(**kw)


def test_every_message_has_vectors() -> None:
    names = {t.split(" ")[0] for _, _, t in load_vectors()}
    assert names == set(M.BY_NAME)


@pytest.mark.parametrize("name,frame,text", load_vectors(), ids=[v[0] for v in load_vectors()])
def test_vector_decodes_and_reencodes(name: str, frame: bytes, text: str) -> None:
    assert frame.endswith(b"\x00") and b"\x00" not in frame[:-1]
    msg = decode_frame(frame[:-1])
    assert msg.to_text() == text
    assert encode_frame(parse_text(text)) == frame


def test_crc_check_value() -> None:
    assert crc16(b"123456789") == 0x6F91


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600), st.integers(0, 0xFFFF))
def test_fast_crc_equals_the_bitwise_reference(data: bytes, init: int) -> None:
    from mflc.protocol.framing import crc16_bitwise

    assert crc16(data, init) == crc16_bitwise(data, init)


def _cobs_encode_bytewise(raw: bytes) -> bytes:
    """COBS by the textbook byte loop (the encoder the project had before the split-based one)."""
    out = bytearray([0])
    code_at, code = 0, 1
    for b in raw:
        if b == 0:
            out[code_at] = code
            code_at, code = len(out), 1
            out.append(0)
        else:
            out.append(b)
            code += 1
            if code == 0xFF:
                out[code_at] = code
                code_at, code = len(out), 1
                out.append(0)
    out[code_at] = code
    return bytes(out)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(st.just(b"\x00"), st.binary(min_size=1, max_size=600).map(lambda b: b.replace(b"\x00", b"\x01"))),
                max_size=6).map(b"".join))
def test_cobs_encoder_matches_the_bytewise_loop_and_round_trips(raw: bytes) -> None:
    from mflc.protocol.framing import cobs_decode, cobs_encode

    enc = cobs_encode(raw)
    assert enc == _cobs_encode_bytewise(raw)
    assert b"\x00" not in enc and cobs_decode(enc) == raw


def test_generated_files_are_current() -> None:
    for tool in ("tools/protogen.py", "tools/gen_vectors.py"):
        r = subprocess.run([sys.executable, tool, "--check"], cwd=ROOT, capture_output=True, text=True)
        assert r.returncode == 0, r.stdout + r.stderr


def _msg_strategy() -> st.SearchStrategy[M.Message]:
    def for_cls(cls: type[M.Message]) -> st.SearchStrategy[M.Message]:
        fmt = cls._FMT.format.lstrip("<")
        kw = {}
        i = 0
        for f in dataclasses.fields(cls):
            fname = f.name
            if f.type == "bytes":
                kw[fname] = st.binary(max_size=cls._VAR_MAX)
            elif f.type == "list[int]":
                lo, hi = LIMITS[cls._ELEM]
                kw[fname] = st.lists(st.integers(lo, hi), max_size=cls._VAR_MAX)
            elif f.type == "tuple[int, ...]":
                n = len(f.default)
                lo, hi = LIMITS[fmt[i]]
                kw[fname] = st.tuples(*[st.integers(lo, hi)] * n)
                i += n
            else:
                lo, hi = LIMITS[fmt[i]]
                kw[fname] = st.integers(lo, hi)
                i += 1
        return st.builds(cls, **kw)

    return st.one_of([for_cls(c) for c in M.MESSAGES.values()])


@settings(max_examples=300, deadline=None)
@given(_msg_strategy())
def test_roundtrip_any_message(msg: M.Message) -> None:
    frame = encode_frame(msg)
    assert b"\x00" not in frame[:-1]
    assert decode_frame(frame[:-1]) == msg
    assert list(Deframer().feed(frame)) == [msg]


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=1500))
def test_arbitrary_bytes_raise_only_decode_error(data: bytes) -> None:
    d = Deframer()
    for r in d.feed_results(data + b"\x00"):
        assert isinstance(r, (M.Message, DecodeError))
    try:
        decode_frame(data)
    except DecodeError:
        pass


@settings(max_examples=100, deadline=None)
@given(_msg_strategy(), st.data())
def test_single_bit_flip_is_rejected_and_next_frame_decodes(msg: M.Message, data: st.DataObject) -> None:
    frame = encode_frame(msg)
    pos = data.draw(st.integers(0, len(frame) - 2))
    bit = data.draw(st.integers(0, 7))
    bad = bytearray(frame)
    bad[pos] ^= 1 << bit
    good = encode_frame(M.HeartbeatMsg(tick=1, mode=1, flags=0))
    d = Deframer()
    out = list(d.feed_results(bytes(bad) + good))
    assert out[-1] == M.HeartbeatMsg(tick=1, mode=1, flags=0)
    assert all(isinstance(r, DecodeError) for r in out[:-1]), "a corrupted frame was accepted"
    assert out[:-1], "the corrupted frame was not reported"
    if 1 <= pos <= len(frame) - 2 and bad[pos] != 0 and not _touches_cobs_code(frame, pos):
        assert {e.code for e in out[:-1]} <= {"crc", "unknown_msg"}


def _touches_cobs_code(frame: bytes, pos: int) -> bool:
    j = 0
    while j < len(frame) - 1:
        if j == pos:
            return True
        j += frame[j]
    return False


def test_garbage_before_frame_is_skipped() -> None:
    hb = M.HeartbeatMsg(tick=42, mode=2, flags=1)
    d = Deframer()
    assert list(d.feed(bytes(range(1, 200)) + encode_frame(hb))) == [hb]
    assert d.resyncs == 1
    d2 = Deframer()
    assert list(d2.feed(b"\x17\x99\x00" + encode_frame(hb))) == [hb]


def test_oversize_and_truncated_frames() -> None:
    hb = M.HeartbeatMsg(tick=7, mode=0, flags=0)
    d = Deframer()
    out = list(d.feed_results(b"\x11" * 5000 + b"\x00" + encode_frame(hb)))
    assert isinstance(out[0], DecodeError) and out[0].code == "oversize"
    assert out[-1] == hb
    f = encode_frame(hb)
    out = list(Deframer().feed_results(f[:-4] + b"\x00" + f))
    assert isinstance(out[0], DecodeError) and out[-1] == hb


def test_other_schema_is_refused_by_fingerprint() -> None:
    """A peer whose HIL_CART has another layout computes another CRC_EXTRA: its frames fail the CRC."""
    msg = M.HilCartMsg(tick=1, x=2, xdot=3, theta=4, omega=5)
    raw = bytes([msg.ID]) + msg.encode()
    from mflc.protocol.framing import cobs_encode

    other = crc16(bytes([msg.CRC_EXTRA ^ 0x40]), crc16(raw))
    with pytest.raises(DecodeError) as e:
        decode_frame(cobs_encode(raw + other.to_bytes(2, "little")))
    assert e.value.code == "crc"


def test_encode_errors() -> None:
    with pytest.raises(EncodeError):
        encode_frame(M.HeartbeatMsg(tick=-1))
    with pytest.raises(EncodeError):
        encode_frame(M.TableChunkMsg(table_id=0, offset=0, data=bytes(513)))
    with pytest.raises(EncodeError):
        encode_frame(M.HilDroneMsg(pos=(1, 2)))


# ------------------------------------------------------------------------------------------ C <-> Python


class CTool:
    def __init__(self) -> None:
        exe = need(build_dir("native") / "tests" / "c" / "proto" / "proto_tool", "C proto_tool")
        self.p = subprocess.Popen([str(exe)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def ask(self, line: str) -> str:
        assert self.p.stdin and self.p.stdout
        self.p.stdin.write(line + "\n")
        self.p.stdin.flush()
        return self.p.stdout.readline().strip()

    def close(self) -> None:
        assert self.p.stdin
        self.p.stdin.close()
        self.p.wait(timeout=10)


@pytest.fixture(scope="module")
def ctool():
    t = CTool()
    yield t
    t.close()


def test_c_vectors_check(ctool: CTool) -> None:
    exe = ctool.p.args[0]
    r = subprocess.run([exe, str(VECTORS)], capture_output=True, text=True)
    assert r.returncode == 0 and " 0 failed" in r.stdout, r.stdout


@settings(max_examples=200, deadline=None)
@given(_msg_strategy())
def test_c_decodes_python_and_back(ctool: CTool, msg: M.Message) -> None:
    frame = encode_frame(msg)
    text = ctool.ask("dec " + frame.hex())
    assert text == msg.to_text()
    assert ctool.ask("enc " + text) == frame.hex()


def test_c_rejects_flipped_bits(ctool: CTool) -> None:
    frame = encode_frame(M.HilCartMsg(tick=3, x=100, xdot=-100, theta=2000, omega=-3000))
    for pos in range(len(frame) - 1):
        for bit in range(8):
            bad = bytearray(frame)
            bad[pos] ^= 1 << bit
            assert ctool.ask("dec " + bytes(bad).hex()).startswith("ERR"), (pos, bit)
