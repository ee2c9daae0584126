"""A seeded fault injector for byte links: what a noisy line does, reproducibly, in each direction.

Put it between the host and any firmware with a connection string (``mflc train EXP --firmware
"faults:native?seed=1&corrupt=0.01&drop=0.01&dup=0.01"``) or run it as a stand-alone TCP proxy in front of a
board (``python -m mflc.link.faults --listen 127.0.0.1:5760 "/dev/ttyACM0?seed=1&corrupt=0.001"``, then point
the host at ``socket://127.0.0.1:5760``)::

    faults:CONN?KEY=VALUE&KEY=VALUE...

CONN is any byte-stream connection string of mflc.link.transport (native, qemu, a device, a pyserial URL, a
pty); if it has a query string of its own, the faults' one comes after it
(``faults:serial:/dev/ttyUSB0?baud=921600?seed=3&drop=0.01``). A key applies to both directions; prefixed with
``up.`` only to what the host sends, with ``down.`` only to what the firmware sends.

| key | what | unit | default |
|---|---|---|---|
| ``seed`` | seed of the fault generator (each direction draws from its own stream) | | 0 |
| ``corrupt`` | probability that a byte gets one bit flipped | per byte | 0 |
| ``burst`` | probability that a burst of ``burst_len`` random bytes starts at a byte | per byte | 0 |
| ``burst_len`` | length of a burst | bytes | 8 |
| ``bytedrop`` | probability that a byte is lost | per byte | 0 |
| ``drop`` | probability that a frame (the bytes up to a 0x00 delimiter) is lost | per frame | 0 |
| ``dup`` | probability that a frame arrives twice (the copy up to ``dup_ms`` later, behind later frames) | per frame | 0 |
| ``dup_ms`` | how much later the copy arrives, at most | ms | 2 |
| ``delay`` | probability that a frame is held back ``delay_ms`` (later frames overtake it) | per frame | 0 |
| ``delay_ms`` | how long a delayed frame is held | ms | 5 |
| ``cut`` | link cuts, both directions silent: ``DURATION@START[,DURATION@START...]`` | s after opening | none |

Frame faults are decided first (drop, dup, delay), byte faults on what is left (bytedrop, corrupt, burst).
Faults are drawn by skipping ahead geometrically, so a clean stretch costs one comparison per read or write.
The same seed gives the same fault decisions for the same byte streams. ``FaultTransport.counts`` says what
was injected; ``FaultTransport.cut(seconds)`` cuts the link now; ``tap=True`` records what the firmware sent
(before the faults), with times, in ``FaultTransport.tapped``.
"""

from __future__ import annotations

import argparse
import math
import random
import socket
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from mflc.errors import LinkError
from mflc.link.transport import Transport, open_transport, register_scheme

#: the keys of one direction's faults (FaultSpec fields) and of both (seed, cut)
DIRECTION_KEYS = ("corrupt", "burst", "burst_len", "bytedrop", "drop", "dup", "dup_ms", "delay", "delay_ms")


@dataclass
class FaultSpec:
    """The faults of one direction (probabilities per byte or per frame; times in ms)."""

    corrupt: float = 0.0
    burst: float = 0.0
    burst_len: int = 8
    bytedrop: float = 0.0
    drop: float = 0.0
    dup: float = 0.0
    dup_ms: float = 2.0
    delay: float = 0.0
    delay_ms: float = 5.0

    def frame_faults(self) -> bool:
        return self.drop > 0 or self.dup > 0 or self.delay > 0


@dataclass
class Faults:
    """A parsed fault specification: both directions, the seed and the cuts."""

    seed: int = 0
    up: FaultSpec = field(default_factory=FaultSpec)  #: host -> firmware
    down: FaultSpec = field(default_factory=FaultSpec)  #: firmware -> host
    cuts: list[tuple[float, float]] = field(default_factory=list)  #: (start, duration) in s after opening


def parse_faults(query: str) -> Faults:
    """``seed=1&corrupt=0.01&up.drop=0.02&cut=2@10`` -> Faults; raises LinkError naming a bad key or value."""
    f = Faults()
    for item in filter(None, query.split("&")):
        key, _, val = item.partition("=")
        key = key.strip()
        try:
            if key == "seed":
                f.seed = int(val)
                continue
            if key == "cut":
                for part in filter(None, val.split(",")):
                    dur, _, start = part.partition("@")
                    f.cuts.append((float(start or 0.0), float(dur)))
                continue
            side, _, name = key.rpartition(".")
            if name not in DIRECTION_KEYS or side not in ("", "up", "down"):
                raise LinkError(
                    f"faults: unknown key {key!r}; known: seed, cut, and {', '.join(DIRECTION_KEYS)} "
                    "(each optionally prefixed up. or down.)"
                )
            v: float = int(val) if name == "burst_len" else float(val)
            if name in ("corrupt", "burst", "bytedrop", "drop", "dup", "delay") and not 0.0 <= v < 1.0:
                raise LinkError(f"faults: {key}={val} is not a probability in [0, 1)")
            for spec in (f.up, f.down) if not side else (f.up,) if side == "up" else (f.down,):
                setattr(spec, name, v)
        except ValueError as e:
            raise LinkError(f"faults: bad value in {item!r}: {e}") from None
    return f


class _Direction:
    """The faults of one direction of the line, applied to the bytes as they pass.

    One countdown per level: the frames (bytes) until the next frame (byte) fault, drawn geometrically with the
    total probability of that level; the kind of each fault is then drawn by the kinds' probabilities. A clean
    stretch costs a count and a comparison."""

    def __init__(self, spec: FaultSpec, rng: random.Random, counts: Counter[str], name: str) -> None:
        self.s = spec
        self.rng = rng
        self.counts = counts
        self.name = name
        self.partial = bytearray()  # an incomplete frame (frame faults are decided when it completes)
        self.held: list[tuple[float, int, bytes]] = []  # (release time, order, frame) of delayed frames / copies
        self._order = 0
        self.f_kinds = [(k, getattr(spec, k)) for k in ("drop", "dup", "delay") if getattr(spec, k) > 0]
        self.b_kinds = [(k, getattr(spec, k)) for k in ("corrupt", "burst", "bytedrop") if getattr(spec, k) > 0]
        self.pf = 1.0 - math.prod(1.0 - p for _, p in self.f_kinds)
        self.pb = 1.0 - math.prod(1.0 - p for _, p in self.b_kinds)
        self.fgap = self._gap(self.pf)  # frames before the next frame fault
        self.bgap = self._gap(self.pb)  # bytes before the next byte fault

    def _gap(self, p: float) -> float:
        """Trials of probability p skipped before the next event (geometric), inf if p is 0."""
        if p <= 0.0:
            return math.inf
        return math.floor(math.log(1.0 - self.rng.random()) / math.log(1.0 - p))

    def _kind(self, kinds: list[tuple[str, float]]) -> str:
        if len(kinds) == 1:
            return kinds[0][0]
        r = self.rng.random() * sum(p for _, p in kinds)
        for k, p in kinds:
            r -= p
            if r < 0:
                return k
        return kinds[-1][0]

    def feed(self, data: bytes, now: float) -> bytes:
        """What of `data` gets through now (held frames come out of `due()` later)."""
        if self.pf > 0.0:
            n = data.count(0)
            if n <= self.fgap and not self.partial and data[-1:] == b"\x00":
                self.fgap -= n
            else:
                data = self._frames(data, now)
        n = len(data)
        if n <= self.bgap:
            self.bgap -= n
            return data
        return self._bytes(data)

    def _frames(self, data: bytes, now: float) -> bytes:
        buf = self.partial + data
        parts = bytes(buf).split(b"\x00")
        self.partial = bytearray(parts[-1])
        out = bytearray()
        s = self.s
        for p in parts[:-1]:
            frame = p + b"\x00"
            if self.fgap > 0 or not p:  # (a lone delimiter is not a frame, but counts as in the fast path)
                self.fgap -= 1
                out += frame
                continue
            self.fgap = self._gap(self.pf)
            kind = self._kind(self.f_kinds)
            self.counts[f"{self.name}.{kind}"] += 1
            if kind == "dup":
                out += frame
                self._hold(now + self.rng.random() * s.dup_ms * 1e-3, frame)
            elif kind == "delay":
                self._hold(now + s.delay_ms * 1e-3, frame)
            # drop: nothing
        return bytes(out)

    def _hold(self, when: float, frame: bytes) -> None:
        self._order += 1
        self.held.append((when, self._order, frame))
        self.held.sort()

    def due(self, now: float) -> bytes:
        """Held frames whose time has come (byte faults apply to them as they leave)."""
        if not self.held or self.held[0][0] > now:
            return b""
        out = bytearray()
        while self.held and self.held[0][0] <= now:
            out += self.held.pop(0)[2]
        n = len(out)
        if n <= self.bgap:
            self.bgap -= n
            return bytes(out)
        return self._bytes(bytes(out))

    def _bytes(self, data: bytes) -> bytes:
        """Byte faults (bit flips, bursts, lost bytes) at the drawn positions of this stretch."""
        n = len(data)
        b = bytearray(data)
        lost: list[int] = []
        c = self.bgap
        rng = self.rng
        while c < n:
            i = int(c)
            kind = self._kind(self.b_kinds)
            self.counts[f"{self.name}.{kind}"] += 1
            if kind == "corrupt":
                b[i] ^= 1 << rng.randrange(8)
            elif kind == "burst":
                for k in range(i, min(n, i + self.s.burst_len)):
                    b[k] = rng.randrange(256)
            else:
                lost.append(i)
            c += 1 + self._gap(self.pb)
        self.bgap = c - n
        for i in reversed(lost):
            del b[i]
        return bytes(b)


class FaultTransport(Transport):
    """Wraps a byte transport: what is written passes the ``up`` faults, what is read the ``down`` ones."""

    def __init__(self, inner: Transport, faults: Faults, *, tap: bool = False) -> None:
        if inner.is_message_based:
            raise LinkError("faults: needs a byte-stream link (native, qemu, serial, pty, TCP), not a CAN bus")
        self.inner = inner
        self.faults = faults
        self.byte_time_s = inner.byte_time_s
        self.step_rto_min_s = inner.step_rto_min_s
        self.counts: Counter[str] = Counter()
        self._up = _Direction(faults.up, random.Random(f"{faults.seed}:up"), self.counts, "up")
        self._down = _Direction(faults.down, random.Random(f"{faults.seed}:down"), self.counts, "down")
        self.t0 = time.monotonic()
        self._cuts = [(self.t0 + start, self.t0 + start + dur) for start, dur in faults.cuts]
        self.tapped: list[tuple[float, Any]] | None = [] if tap else None
        self._tap_rx = None
        if tap:
            from mflc.protocol.framing import Deframer

            self._tap_rx = Deframer()

    def cut(self, seconds: float) -> tuple[float, float]:
        """Cuts the link (both directions) for `seconds` from now; returns the (start, end) monotonic times."""
        now = time.monotonic()
        self._cuts.append((now, now + seconds))
        return now, now + seconds

    def _cut_now(self, now: float) -> bool:
        cut = False
        for a, b in self._cuts:
            if a <= now < b:
                cut = True
        if self._cuts and all(b <= now for _, b in self._cuts):
            self._cuts = []  # every cut is over: back to the fast path
        return cut

    def write(self, data: bytes) -> None:
        up = self._up
        if not self._cuts and not up.held:  # the common case: no cut scheduled, nothing held back
            out = up.feed(data, 0.0 if up.pf == 0.0 else time.monotonic())
        else:
            now = time.monotonic()
            if self._cut_now(now):
                self.counts["up.cut_bytes"] += len(data)
                up.partial.clear()
                return
            out = up.due(now) + up.feed(data, now)
        if out:
            self.inner.write(out)

    def read(self, timeout: float) -> bytes:
        down, up = self._down, self._up
        if not self._cuts and not down.held and not up.held and self.tapped is None:
            data = self.inner.read(timeout)
            if not data:
                return b""
            return down.feed(data, 0.0 if down.pf == 0.0 else time.monotonic())
        now = time.monotonic()
        late = up.due(now)  # delayed host frames go out while the host waits
        if late and not self._cut_now(now):
            self.inner.write(late)
        held = down.due(now)
        if held:
            timeout = 0.0
        elif down.held or up.held:
            timeout = min(timeout, max(0.0, min(h[0] for h in down.held + up.held) - now))
        data = self.inner.read(timeout)
        now = time.monotonic()
        if data and self.tapped is not None:
            for m in self._tap_rx.feed(data):  # type: ignore[union-attr]
                self.tapped.append((now, m))
        if self._cut_now(now):
            self.counts["down.cut_bytes"] += len(data)
            down.partial.clear()
            return b""
        return held + (down.feed(data, now) if data else b"") + down.due(now)

    def close(self) -> None:
        self.inner.close()

    def __getattr__(self, name: str) -> Any:
        # the wrapped transport's own attributes (e.g. `proc` of a firmware process) stay reachable
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)


def split_conn(conn: str) -> tuple[str, str]:
    """``faults:CONN?QUERY`` -> (CONN, QUERY); the fault query is the part after the last '?'."""
    rest = conn[len("faults:") :] if conn.startswith("faults:") else conn
    inner, sep, query = rest.rpartition("?")
    if not sep:
        return rest, ""
    return inner, query


def open_faults(conn: str, **kw: Any) -> FaultTransport:
    """The transport of ``faults:CONN?QUERY`` (mflc.link.transport.open_transport calls it)."""
    inner, query = split_conn(conn)
    if not inner:
        raise LinkError(f"faults: no link to put the faults on in {conn!r} (faults:CONN?KEY=VALUE...)")
    faults = parse_faults(query)
    tap = bool(kw.pop("tap", False))
    return FaultTransport(open_transport(inner, **kw), faults, tap=tap)


register_scheme("faults", open_faults)


# ------------------------------------------------------------------------------------------- stand-alone proxy


def _serve(listen: str, conn: str) -> None:
    host, _, port = listen.rpartition(":")
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind((host or "127.0.0.1", int(port)))
    srv.listen(1)
    print(f"faults: listening on {srv.getsockname()[0]}:{srv.getsockname()[1]}", flush=True)
    client, _ = srv.accept()
    client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    srv.close()
    t = open_faults("faults:" + conn)
    stop = threading.Event()

    def up() -> None:
        try:
            while not stop.is_set():
                data = client.recv(65536)
                if not data:
                    break
                t.write(data)
        finally:
            stop.set()

    th = threading.Thread(target=up, daemon=True)
    th.start()
    try:
        while not stop.is_set():
            data = t.read(0.01)
            if data:
                client.sendall(data)
    finally:
        stop.set()
        print("faults: " + ", ".join(f"{k} {v}" for k, v in sorted(t.counts.items())), flush=True)
        client.close()
        t.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m mflc.link.faults", description="A seeded fault-injecting TCP proxy in front of a firmware link."
    )
    ap.add_argument("--listen", default="127.0.0.1:5760", help="HOST:PORT the host connects to (socket://...)")
    ap.add_argument("conn", help="CONN?KEY=VALUE&... : the firmware link and the faults (see this module)")
    a = ap.parse_args(argv)
    try:
        _serve(a.listen, a.conn)
    except (LinkError, OSError) as e:
        print(f"faults: {e}", file=sys.stderr)
        return 2
    return 0


__all__ = ["FaultSpec", "FaultTransport", "Faults", "open_faults", "parse_faults", "split_conn"]

if __name__ == "__main__":
    raise SystemExit(main())
