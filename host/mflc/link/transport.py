"""Byte transports to the firmware, chosen by one connection string (like pymavlink's mavlink_connection).

| connection string | transport |
|---|---|
| ``native`` / ``native:PATH`` | start the native firmware process (build/native/mflc_fw) on a pipe |
| ``inproc`` / ``inproc:PATH`` | the native firmware's application as a library in this process (mflc.link.inproc): no process switch per tick |
| ``qemu`` / ``qemu:ELF`` | start the STM32F405 image in qemu-system-arm (netduinoplus2) on a unix socket |
| ``/dev/ttyACM0``, ``COM3``, ``serial:/dev/ttyUSB0?baud=921600`` | a serial device (pyserial) |
| ``socket://HOST:PORT``, ``rfc2217://...``, ``loop://`` | any pyserial URL |
| ``pty:/dev/pts/N`` | a pseudo-terminal (pyserial) |
| ``can:INTERFACE:CHANNEL[?node=1&fd=1&bitrate=1000000]`` | a CAN bus through python-can (``can:socketcan:can0``, ``can:virtual:bus0``) |
| ``faults:CONN?seed=1&corrupt=0.01&drop=0.01&dup=0.01...`` | CONN through a seeded fault injector (mflc.link.faults: a noisy line) |

Every transport implements ``write(bytes)``, ``read(timeout) -> bytes`` (whatever arrived, at least one
byte unless the timeout passed) and ``close()``. Serial-like transports carry the COBS frame stream; the
CAN transport carries messages (``send_msg``/``recv_msgs``) since CAN has its own framing.
"""

from __future__ import annotations

import os
import select
import time
from abc import ABC, abstractmethod
from typing import Any
from urllib.parse import parse_qs, urlsplit

from mflc.errors import LinkError
from mflc.protocol.can import CanReassembler, encode_can
from mflc.protocol.messages import Message


class Transport(ABC):
    """A byte stream to the firmware."""

    is_message_based = False
    #: seconds one byte takes on the line (0: a pipe or socket on this machine); retry timeouts allow for it
    byte_time_s = 0.0

    @abstractmethod
    def write(self, data: bytes) -> None:
        """Send all of data."""

    @abstractmethod
    def read(self, timeout: float) -> bytes:
        """Bytes that arrived; b"" if none within timeout seconds."""

    @abstractmethod
    def close(self) -> None:
        """Release the link (and stop a process this transport started)."""

    def __enter__(self) -> Transport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ProcessTransport(Transport):
    """A firmware process started by mflc.link.firmware_proc (native or QEMU), read through its file descriptor."""

    def __init__(self, proc: Any) -> None:
        self.proc = proc
        self._fd = proc.fileno()
        # QEMU's USART takes about 14 us per received byte (docs/BENCHMARKS.md); the native process is a pipe
        self.byte_time_s = 15e-6 if type(proc).__name__ == "QemuFirmware" else 0.0

    def write(self, data: bytes) -> None:
        try:
            self.proc.write(data)
        except OSError as e:
            raise LinkError(f"firmware process link closed: {e}") from e

    def read(self, timeout: float) -> bytes:
        r, _, _ = select.select([self._fd], [], [], timeout)
        if not r:
            return b""
        try:
            data = os.read(self._fd, 65536)
        except OSError as e:
            raise LinkError(f"firmware process link failed: {e}") from e
        if not data:
            raise LinkError(f"firmware process ended (status {self.proc.returncode}); stderr: {self.proc.stderr_text()[-500:]!r}")
        return data

    def close(self) -> None:
        self.proc.close()


class SerialTransport(Transport):
    """A serial device or any pyserial URL (socket://, rfc2217://, loop://, a pty path)."""

    def __init__(self, url: str, baudrate: int = 115200) -> None:
        import serial  # pyserial

        try:
            self.port = serial.serial_for_url(url, baudrate=baudrate, timeout=0, write_timeout=5)
        except (serial.SerialException, ValueError, OSError) as e:
            raise LinkError(f"cannot open serial link {url!r}: {e}") from e
        self.url = url
        self.byte_time_s = 10.0 / baudrate if url.startswith(("/dev/", "COM", "serial")) or "://" not in url else 0.0
        sock = getattr(self.port, "_socket", None)
        if sock is not None:  # socket://: small frames must not wait for Nagle's algorithm (tens of ms each)
            import socket

            try:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            except OSError:
                pass

    def write(self, data: bytes) -> None:
        import serial

        try:
            self.port.write(data)
            self.port.flush()
        except (serial.SerialException, OSError) as e:
            raise LinkError(f"serial link {self.url!r} failed: {e}") from e

    def read(self, timeout: float) -> bytes:
        import serial

        deadline = time.monotonic() + timeout
        try:
            while True:
                n = self.port.in_waiting
                if n:
                    return self.port.read(n)
                fd = getattr(self.port, "fd", None)
                left = deadline - time.monotonic()
                if left <= 0:
                    return b""
                if fd is not None:
                    select.select([fd], [], [], left)
                else:
                    time.sleep(min(left, 0.0005))
        except (serial.SerialException, OSError) as e:
            raise LinkError(f"serial link {self.url!r} failed: {e}") from e

    def close(self) -> None:
        self.port.close()


class CanTransport(Transport):
    """python-can bus; messages are segmented per protocol/PROTOCOL.md (CAN mapping) for one firmware node."""

    is_message_based = True

    def __init__(self, interface: str, channel: str, node: int = 1, fd: bool = False, **bus_kw: Any) -> None:
        import can

        try:
            self.bus = can.Bus(interface=interface, channel=channel, fd=fd, **bus_kw)
        except (can.CanError, OSError, ValueError, ImportError) as e:
            raise LinkError(f"cannot open CAN bus {interface}:{channel}: {e}") from e
        self.node, self.fd = node, fd
        self._rx = CanReassembler()
        self._tid = 0
        self.errors = 0

    def send_msg(self, msg: Message) -> None:
        import can

        self._tid = (self._tid + 1) & 0x1F
        for ident, data in encode_can(msg, self.node, fd=self.fd, transfer_id=self._tid):
            try:
                self.bus.send(can.Message(arbitration_id=ident, data=data, is_extended_id=False, is_fd=self.fd))
            except can.CanError as e:
                raise LinkError(f"CAN send failed: {e}") from e

    def recv_msgs(self, timeout: float) -> list[Message]:
        from mflc.errors import DecodeError

        out: list[Message] = []
        frame = self.bus.recv(timeout)
        while frame is not None:
            if not frame.is_extended_id and (frame.arbitration_id & 0x7) == self.node:
                try:
                    m = self._rx.push(frame.arbitration_id, bytes(frame.data))
                except DecodeError:
                    self.errors += 1
                    m = None
                if m is not None:
                    out.append(m)
            frame = self.bus.recv(0)
        return out

    def write(self, data: bytes) -> None:  # pragma: no cover - message based
        raise LinkError("CAN transport carries messages, not a byte stream")

    def read(self, timeout: float) -> bytes:  # pragma: no cover - message based
        raise LinkError("CAN transport carries messages, not a byte stream")

    def close(self) -> None:
        self.bus.shutdown()


def open_transport(conn: str, **kw: Any) -> Transport:
    """The transport a connection string names (table above); raises LinkError with the reason."""
    if conn == "native" or conn.startswith("native:"):
        from mflc.link.firmware_proc import FirmwareError, NativeFirmware

        path = conn.split(":", 1)[1] if ":" in conn else None
        try:
            return ProcessTransport(NativeFirmware(binary=path, pin_cpu=kw.get("pin_cpu")))
        except (FirmwareError, OSError) as e:
            raise LinkError(f"cannot start the native firmware: {e}") from e
    if conn == "inproc" or conn.startswith("inproc:"):
        from mflc.link.inproc import InprocTransport

        return InprocTransport(conn.split(":", 1)[1] if ":" in conn else None)
    if conn == "qemu" or conn.startswith("qemu:"):
        from mflc.link.firmware_proc import FirmwareError, QemuFirmware

        path = conn.split(":", 1)[1] if ":" in conn else None
        try:
            # lockstep does not need QEMU's icount (results are bit-identical either way: the frames tick the
            # firmware, not its SysTick), and without it QEMU exchanges frames 1.4-2.5x faster
            return ProcessTransport(QemuFirmware(image=path, pin_cpu=kw.get("pin_cpu"), icount=kw.get("icount")))
        except (FirmwareError, OSError) as e:
            raise LinkError(f"cannot start the QEMU firmware image: {e}") from e
    if conn.startswith("faults:"):
        from mflc.link.faults import open_faults

        return open_faults(conn, **kw)
    if conn.startswith("can:"):
        u = urlsplit("can://" + conn[4:].replace(":", "/", 1))
        q = {k: v[-1] for k, v in parse_qs(u.query).items()}
        iface, channel = u.netloc, u.path.lstrip("/")
        if not iface or not channel:
            raise LinkError(f"CAN connection string must be can:INTERFACE:CHANNEL, not {conn!r}")
        extra: dict[str, Any] = {}
        if "bitrate" in q:
            extra["bitrate"] = int(q["bitrate"])
        return CanTransport(iface, channel, node=int(q.get("node", 1)), fd=q.get("fd", "0") == "1", **extra)
    if conn.startswith("serial:"):
        u = urlsplit(conn[len("serial:"):])
        q = {k: v[-1] for k, v in parse_qs(u.query).items()}
        return SerialTransport(u.path, baudrate=int(q.get("baud", 115200)))
    if conn.startswith("pty:"):
        return SerialTransport(conn[4:])
    if "://" in conn or conn.startswith("/dev/") or conn.upper().startswith("COM"):
        if conn.startswith("/dev/") and not os.path.exists(conn):
            raise LinkError(f"no such device: {conn} (is the board plugged in? ls /dev/ttyACM* /dev/ttyUSB*)")
        return SerialTransport(conn, baudrate=int(kw.get("baudrate", 115200)))
    raise LinkError(f"unknown connection string {conn!r}: use native, inproc, qemu, a device path, a pyserial URL, "
                    "pty:PATH or can:INTERFACE:CHANNEL")
