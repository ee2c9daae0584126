"""A client written from the published protocol alone: protocol/schema.toml (read with tomllib), the schema hash
printed in protocol/MESSAGES.md and the rules of protocol/PROTOCOL.md, with its own COBS, its own frame coding
and its own request numbering; nothing of the host package (`mflc`) is imported by the client.

It opens a session with the native firmware, configures it, runs lockstep ticks and checks what PROTOCOL.md
promises a client written elsewhere: CRC_EXTRA computed from the signature text as the document says it is, the
handshake, replies echoing `seq`, a request after a gap refused with ACK(SEQUENCE) and the expected seq, a
corrupted frame reported with ERROR(msg_id 0, CRC), a frame written one byte per write or behind garbage still
read, a repeated sensor frame answered and not run again, a peer with another schema told ERROR(VERSION). Its
actuator frames are then compared with the reference client's run of the same inputs.
"""

from __future__ import annotations

import os
import re
import select
import struct
import subprocess
import tomllib
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from conftest import ROOT, build_dir, need

PROTO = ROOT / "protocol"
_FMT = {"u8": "B", "i8": "b", "u16": "H", "i16": "h", "u32": "I", "i32": "i"}


def crc16_mcrf4xx(data: bytes, crc: int = 0xFFFF) -> int:
    for b in data:
        t = (b ^ crc) & 0xFF
        t = (t ^ (t << 4)) & 0xFF
        crc = ((crc >> 8) ^ (t << 8) ^ (t << 3) ^ (t >> 4)) & 0xFFFF
    return crc


class Schema:
    """Messages, enums and parameters of schema.toml, as a client elsewhere would read them."""

    def __init__(self, path: Path) -> None:
        doc = tomllib.loads(path.read_text())
        self.version: int = doc["protocol"]["version"]
        self.enums = {name: {v["name"]: v["value"] for v in e["values"]} for name, e in doc["enums"].items()}
        self.params = {p["name"]: p["id"] for p in doc["param"]}
        self.by_name: dict[str, dict] = {}
        self.by_id: dict[int, dict] = {}
        for m in doc["message"]:
            sig, fmt, names = [m["name"]], "<", []
            for f in m["fields"]:
                if "count" in f:
                    n = f["count"]
                    sig.append(f"{f['type']}[<={f['max']}] {f['name']}" if n == "var" else f"{f['type']}[{n}] {f['name']}")
                    fmt = None if n == "var" else fmt + _FMT[f["type"]] * n  # type: ignore[operator]
                else:
                    sig.append(f"{f['type']} {f['name']}")
                    if fmt is not None:
                        fmt += _FMT[f["type"]]
                names.append(f["name"])
            c = crc16_mcrf4xx(" ".join(sig).encode())
            info = {"name": m["name"], "id": m["id"], "fields": names, "fmt": fmt, "crc_extra": (c & 0xFF) ^ (c >> 8)}
            self.by_name[m["name"]] = info
            self.by_id[m["id"]] = info


def cobs_encode(raw: bytes) -> bytes:
    out, block = bytearray(), bytearray()
    for b in raw:
        if b == 0:
            out += bytes([len(block) + 1]) + block
            block = bytearray()
        else:
            block.append(b)
            if len(block) == 254:
                out += b"\xff" + block
                block = bytearray()
    return bytes(out + bytes([len(block) + 1]) + block)


def cobs_decode(enc: bytes) -> bytes:
    out, i = bytearray(), 0
    while i < len(enc):
        code = enc[i]
        if code == 0 or i + code > len(enc):
            raise ValueError("bad COBS")
        out += enc[i + 1:i + code]
        i += code
        if code != 0xFF and i < len(enc):
            out.append(0)
    return bytes(out)


class CleanRoomClient:
    """Frames, requests and replies by PROTOCOL.md; `seq` numbered here, 1, 2, ..."""

    def __init__(self, exe: Path, schema: Schema, schema_hash: int) -> None:
        self.s, self.hash = schema, schema_hash
        self.p = subprocess.Popen([str(exe), "--link", "stdio"], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        self.buf = bytearray()
        self.seq = 0
        self.write(b"\x00")

    def close(self) -> None:
        self.p.kill()
        self.p.wait()

    def write(self, data: bytes) -> None:
        assert self.p.stdin is not None
        self.p.stdin.write(data)
        self.p.stdin.flush()

    def frame(self, name: str, *, flip: int | None = None, **values: int) -> bytes:
        """The frame on the wire; `flip`: that byte of id | payload changes after the CRC was computed."""
        m = self.s.by_name[name]
        body = bytearray([m["id"]]) + struct.pack(m["fmt"], *(values[f] for f in m["fields"]))
        crc = zlib.crc32(bytes([m["crc_extra"]]), zlib.crc32(body)) & 0xFFFFFFFF
        if flip is not None:
            body[flip] ^= 0x40
        return cobs_encode(bytes(body) + struct.pack("<I", crc)) + b"\x00"

    def request(self, name: str, **values: int) -> tuple[int, bytes]:
        self.seq += 1
        return self.seq, self.frame(name, seq=self.seq, **values)

    def messages(self, timeout: float = 5.0) -> Iterator[tuple[str, dict]]:
        """Decoded messages as they arrive (a frame that does not check is skipped, as PROTOCOL.md says)."""
        assert self.p.stdout is not None
        fd = self.p.stdout.fileno()
        while True:
            while b"\x00" in self.buf:
                i = self.buf.index(0)
                run, self.buf = bytes(self.buf[:i]), self.buf[i + 1:]
                if not run:
                    continue
                raw = cobs_decode(run)
                m = self.s.by_id.get(raw[0])
                if m is None or m["fmt"] is None:
                    continue  # a message with a variable array: not read by this client
                body, crc = raw[:-4], struct.unpack("<I", raw[-4:])[0]
                if zlib.crc32(bytes([m["crc_extra"]]), zlib.crc32(body)) & 0xFFFFFFFF != crc:
                    continue
                if len(body) - 1 != struct.calcsize(m["fmt"]):
                    continue
                yield m["name"], dict(zip(m["fields"], struct.unpack(m["fmt"], body[1:]), strict=True))
            r, _, _ = select.select([fd], [], [], timeout)
            if not r:
                raise TimeoutError("the firmware did not answer")
            self.buf += os.read(fd, 4096)

    def wait(self, name: str, **match: int) -> dict:
        for n, v in self.messages():
            if n == name and all(v[k] == x for k, x in match.items()):
                return v
        raise AssertionError("unreachable")

    def hello(self, nonce: int, schema_hash: int | None = None) -> tuple[dict, list[tuple[str, dict]]]:
        self.write(self.frame("HELLO", protocol_version=self.s.version,
                              schema_hash=self.hash if schema_hash is None else schema_hash, nonce=nonce))
        before = []
        for n, v in self.messages():
            if n == "HELLO_ACK" and v["nonce"] == nonce:
                return v, before
            before.append((n, v))
        raise AssertionError("unreachable")


SCHEMA = Schema(PROTO / "schema.toml")


def published_hash() -> int:
    m = re.search(r"Schema hash `0x([0-9A-Fa-f]{8})`", (PROTO / "MESSAGES.md").read_text())
    assert m, "MESSAGES.md names the schema hash"
    return int(m.group(1), 16)


@pytest.fixture(scope="module")
def exe() -> Path:
    return need(build_dir("native") / "mflc_fw", "native firmware")


@contextmanager
def session(exe: Path) -> Iterator[CleanRoomClient]:
    c = CleanRoomClient(exe, SCHEMA, published_hash())
    try:
        ack, _ = c.hello(0x5EED0001)
        assert ack["protocol_version"] == SCHEMA.version and ack["schema_hash"] == published_hash()
        yield c
    finally:
        c.close()


INPUTS = [(int(900 * ((k * 37) % 19 - 9)), int(40 * ((k * 11) % 23 - 11)), (31400 - 97 * k) % 62800 - 31400,
           int(300 * ((k * 5) % 13 - 6))) for k in range(120)]
CONFIG = {"failsafe_ticks": 100000, "telemetry_ticks": 0, "d1_renew_ticks": 1 | 3 << 16, "d1_renewal_limit": 0}


def test_crc_extra_as_protocol_md_describes_it_is_the_one_in_messages_md() -> None:
    table = dict(re.findall(r"^\| \d+ \| \[(\w+)\]\(#\w+\) \|.*\| (\d+) \|$", (PROTO / "MESSAGES.md").read_text(), re.M))
    assert len(table) == len(SCHEMA.by_name)
    for name, m in SCHEMA.by_name.items():
        assert m["crc_extra"] == int(table[name]), name


def _clean_room_run(c: CleanRoomClient) -> list[tuple[int, int, int, int]]:
    for k, v in CONFIG.items():
        seq, f = c.request("PARAM_SET", param_id=SCHEMA.params[k], value=v)
        c.write(f)
        assert c.wait("PARAM_VALUE", seq=seq)["value"] == v
    seq, f = c.request("MODE", mode=SCHEMA.enums["mode"]["LOCKSTEP"], policy=SCHEMA.enums["policy"]["ROULETTE"],
                       epsilon=0, seed=11)
    c.write(f)
    c.wait("HEARTBEAT", seq=seq)
    rows = []
    for k, (x, xd, th, w) in enumerate(INPUTS):
        f = c.frame("HIL_CART", tick=k, x=x, xdot=xd, theta=th, omega=w, seq=c.seq)
        if k % 10 == 3:
            for b in f:  # one byte per write
                c.write(bytes([b]))
        elif k % 10 == 7:
            c.write(b"\x13\x37\xff" + f)  # garbage before the frame, no delimiter between
        else:
            c.write(f)
        a = c.wait("ACT_CART", tick=k)
        rows.append((a["tick"], a["volts"], a["section"], a["flags"]))
    return rows


def test_a_client_from_the_spec_runs_lockstep_ticks_like_the_reference_client(exe: Path) -> None:
    with session(exe) as c:
        got = _clean_room_run(c)

    from mflc.link.client import open_firmware
    from mflc.protocol import messages as M

    with open_firmware(f"native:{exe}") as fw:
        fw.set_params(CONFIG)
        fw.set_mode(M.Mode.LOCKSTEP, M.Policy.ROULETTE, seed=11)
        ref = []
        for k, (x, xd, th, w) in enumerate(INPUTS):
            msg = M.HilCartMsg(tick=k, x=x, xdot=xd, theta=th, omega=w)
            act, _ = fw.step_hil(msg, M.ActCartMsg)
            ref.append((act.tick, act.volts, act.section, act.flags))
    assert got == ref
    assert len({r[1] for r in got}) > 3  # the policy chose several actions: a run that can differ


def test_the_rules_a_client_elsewhere_relies_on(exe: Path) -> None:
    with session(exe) as c:
        seq, f = c.request("MODE", mode=SCHEMA.enums["mode"]["LOCKSTEP"], policy=0, epsilon=0, seed=3)
        c.write(f)
        assert c.wait("HEARTBEAT", seq=seq)["mode"] == SCHEMA.enums["mode"]["LOCKSTEP"]
        # a repeated request is answered again, not executed again
        c.write(f)
        assert c.wait("HEARTBEAT", seq=seq)["seq"] == seq
        # a request after a gap: refused with the seq expected, not executed
        c.seq += 1  # seq + 1 never sent
        gap, f = c.request("PARAM_GET", param_id=SCHEMA.params["failsafe_ticks"])
        c.write(f)
        ack = c.wait("ACK", seq=gap)
        assert ack["code"] == SCHEMA.enums["error"]["SEQUENCE"] and ack["detail"] == seq + 1
        # a corrupted frame: ERROR(msg_id 0, CRC)
        c.seq = seq
        c.write(c.frame("HIL_CART", tick=0, x=0, xdot=0, theta=31400, omega=0, seq=seq, flip=8))  # theta's byte
        err = c.wait("ERROR")
        assert err["msg_id"] == 0 and err["code"] == SCHEMA.enums["error"]["CRC"]
        # a sensor frame runs one tick; the same frame again is answered from the kept frame, not run again
        f = c.frame("HIL_CART", tick=0, x=0, xdot=0, theta=31400, omega=0, seq=seq)
        c.write(f)
        first = c.wait("ACT_CART", tick=0)
        c.write(f)
        assert c.wait("ACT_CART", tick=0) == first
        f = c.frame("HIL_CART", tick=1, x=0, xdot=0, theta=31400, omega=0, seq=seq)
        c.write(f)
        c.wait("ACT_CART", tick=1)
        seq, f = c.request("HEARTBEAT", tick=1, mode=0, flags=0)
        c.write(f)
        assert c.wait("HEARTBEAT", seq=seq)["tick"] == 2  # two ticks ran, not three

        # a peer built from another schema: ERROR(VERSION) before HELLO_ACK, and its requests are refused
        other = published_hash() ^ 0x1
        ack, before = c.hello(0x5EED0002, schema_hash=other)
        assert ("ERROR", {"msg_id": SCHEMA.by_name["HELLO"]["id"], "code": SCHEMA.enums["error"]["VERSION"],
                          "detail": published_hash()}) in before
        assert ack["schema_hash"] == published_hash()
