"""MAVLink connections of a monitor: pymavlink transports with their own MAVLink 2 codec, the telemetry log,
system ids claimed per machine, signing keys."""

from __future__ import annotations

import fcntl
import hashlib
import os
import struct
import tempfile
import threading
import time
from pathlib import Path
from typing import IO, Any

os.environ.setdefault("MAVLINK20", "1")  # before any pymavlink import: speak MAVLink 2 from the start

from pymavlink import mavutil  # noqa: E402  (transports: udpin/udpout/tcp/tcpin/serial URLs)
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402  (the codec: always MAVLink 2)

from mflc.errors import ConfigError, LinkError  # noqa: E402

__all__ = ["MavLink", "SysidClaim", "Tlog", "claim_system_id", "signing_key"]

_LOCK_DIR = Path(tempfile.gettempdir()) / "mflc-mavlink"


def signing_key(text: str) -> bytes:
    """A MAVLink 2 signing key from ``--mavlink-key``: 64 hex digits are the 32-byte key itself; anything else is
    a passphrase, hashed with SHA-256 as MAVProxy's ``signing key`` and ArduPilot do; ``@FILE`` reads it from a
    file (first line)."""
    if text.startswith("@"):
        try:
            text = Path(text[1:]).read_text().splitlines()[0].strip()
        except (OSError, IndexError) as e:
            raise ConfigError(f"--mavlink-key: cannot read a key from {text[1:]!r}: {e}") from e
    if not text:
        raise ConfigError("--mavlink-key: the key is empty")
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    return hashlib.sha256(text.encode()).digest()


class SysidClaim:
    """A system id held for the life of a monitor: an exclusive lock on a file per id in the temporary directory,
    so that rigs started on one machine (in one process or many) take distinct ids; the OS releases it when the
    process ends, however it ends."""

    def __init__(self, sysid: int, f: IO[bytes] | None) -> None:
        self.sysid = sysid
        self._f = f

    def release(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


def claim_system_id(first: int = 1, last: int = 250) -> SysidClaim:
    """The lowest system id in [first, last] no other monitor on this machine holds."""
    _LOCK_DIR.mkdir(parents=True, exist_ok=True)
    for sysid in range(first, last + 1):
        f = open(_LOCK_DIR / f"sysid-{sysid}.lock", "wb")  # noqa: SIM115 - held open as the lock
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            continue
        return SysidClaim(sysid, f)
    raise ConfigError(
        f"every MAVLink system id {first}..{last} is taken by a monitor on this machine; give one with --mavlink-sysid"
    )


class MavLink:
    """One MAVLink connection (a pymavlink URL) with its own MAVLink 2 codec (sequence numbers, signing)."""

    def __init__(self, url: str, sysid: int, compid: int, index: int, tlog: Tlog | None) -> None:
        self.url = url
        self.index = index
        self.tlog = tlog if index == 0 else None  # each message once in the log
        try:
            self.conn = mavutil.mavlink_connection(
                url, source_system=sysid, source_component=compid, autoreconnect=True
            )
        except Exception as e:  # pymavlink raises bare OSError / ValueError / SerialException
            raise LinkError(f"--mavlink {url!r}: cannot open the connection: {e}") from e
        self.mav = mavlink2.MAVLink(self, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.datagrams = isinstance(self.conn, mavutil.mavudp)
        self.sent = self.received = self.bad = self.write_errors = 0

    def write(self, buf: bytes) -> None:
        """What pymavlink's encoder calls: to the connection (never raising, never waiting), and to the tlog."""
        try:
            self.conn.write(buf)
            self.sent += 1
        except Exception:  # a full serial buffer, a closed TCP peer: the message is lost, the run goes on
            self.write_errors += 1
        if self.tlog is not None:
            self.tlog.write(buf)

    def read(self, max_reads: int = 64) -> list[Any]:
        out: list[Any] = []
        for _ in range(max_reads):
            try:
                data = self.conn.recv(4096)
            except Exception:
                break
            if not data:
                break
            if self.datagrams:  # a MAVLink frame never spans datagrams: a broken one must not swallow the next
                self.mav.buf, self.mav.buf_index = bytearray(), 0
                self.mav.expected_length, self.mav.have_prefix_error = mavlink2.HEADER_LEN_V1 + 2, False
            try:
                msgs = self.mav.parse_buffer(bytearray(data)) or []
            except Exception:
                self.bad += 1
                continue
            for m in msgs:
                if m.get_type() in ("BAD_DATA", "UNKNOWN") or m.get_type().startswith("UNKNOWN"):
                    self.bad += 1
                    continue
                self.received += 1
                if self.tlog is not None:
                    self.tlog.write(m.get_msgbuf())
                out.append(m)
        return out

    def close(self) -> None:
        try:
            self.conn.close()
        except Exception:
            pass


class Tlog:
    """A telemetry log as MAVProxy and QGroundControl write it: each frame after its 64-bit big-endian time in
    microseconds since the epoch (pymavlink, MAVExplorer and QGroundControl replay it)."""

    def __init__(self, path: Path) -> None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            self.f: IO[bytes] | None = open(path, "wb")  # noqa: SIM115 - closed by close()
        except OSError as e:
            raise ConfigError(f"--mavlink-tlog {path}: {e}") from e
        self.lock = threading.Lock()

    def write(self, frame: bytes | bytearray) -> None:
        with self.lock:
            if self.f is not None:
                self.f.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(frame))

    def close(self) -> None:
        with self.lock:
            if self.f is not None:
                self.f.close()
                self.f = None
