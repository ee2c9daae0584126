"""Byte transports to the firmware, chosen by one connection string (like pymavlink's mavlink_connection).

| connection string | transport |
|---|---|
| ``native`` / ``native:PATH`` | start the native firmware process (build/native/mflc_fw) on a pipe |
| ``inproc`` / ``inproc:PATH`` | the native firmware's application as a library in this process (mflc.link.inproc): no process switch per tick |
| ``qemu`` / ``qemu:ELF`` | start the STM32F405 image in qemu-system-arm (netduinoplus2) on a unix socket |
| ``qemu-semihost`` / ``qemu-semihost:ELF`` | the QEMU test image ``mflc_fw_semihost.elf``: the same application, its link through semihosting on two named pipes instead of USART1 (lockstep only; ``firmware/port/stm32f405/link_semihost.c``) |
| ``/dev/ttyACM0``, ``COM3``, ``serial:/dev/ttyUSB0?baud=921600`` | a serial device (pyserial) |
| ``socket://HOST:PORT``, ``rfc2217://...``, ``loop://`` | any pyserial URL |
| ``pty:/dev/pts/N`` | a pseudo-terminal (pyserial) |
| ``can:INTERFACE:CHANNEL[?node=1&bitrate=1000000&log=run.asc&...]`` | a CAN bus through python-can: any interface and its options (``can:slcan:/dev/ttyACM0?bitrate=500000``, ``can:socketcan:can0``, ``can:pcan:PCAN_USBBUS1``, ``can:virtual:bus0``) |
| ``can:slcan:native[?binary=PATH]`` / ``can:slcan:qemu[?image=ELF]`` | the native firmware (``--bus slcan``, on a pty) or the STM32 SLCAN image in QEMU (USART1 on a pty), driven through python-can's ``slcan`` interface |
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
from collections.abc import Callable
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qs, urlsplit

from mflc.errors import LinkError
from mflc.protocol.can import CanReassembler, encode_can
from mflc.protocol.messages import Message

if TYPE_CHECKING:
    from mflc.link.firmware_proc import FirmwareProcess


#: transports of the link layer's other modules, by connection-string scheme ("faults", "inproc"); each module
#: registers its opener when it is imported (mflc/link/__init__.py imports them), so this module imports none of them
_SCHEMES: dict[str, Callable[..., Transport]] = {}


def register_scheme(scheme: str, opener: Callable[..., Transport]) -> None:
    """Lets ``open_transport`` open ``SCHEME`` and ``SCHEME:...`` with ``opener(conn, **kw)``."""
    _SCHEMES[scheme] = opener


class Transport(ABC):
    """A byte stream to the firmware."""

    is_message_based = False
    #: seconds one byte takes on the line (0: a pipe or socket on this machine); retry timeouts allow for it
    byte_time_s = 0.0
    #: the least time a lockstep step waits before it sends its sensor frame again (the client's adaptive timeout
    #: never goes below it): a link that loses nothing but answers late now and then sets it above its tail
    step_rto_min_s = 0.0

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
        # QEMU's USART takes about 14 us per received byte (docs/BENCHMARKS.md); the native process is a pipe, and
        # so, in effect, is the QEMU test image's semihosting link
        usart = type(proc).__name__ == "QemuFirmware" and getattr(proc, "link", "") != "semihost"
        self.byte_time_s = 15e-6 if usart else 0.0
        # QEMU's USART on a local socket loses nothing, but its round trip has a long tail (the vCPU thread woken
        # per byte): an adaptive timeout below the tail resends, every resent frame costs QEMU its bytes again
        # and delays the next tick, and the resends feed on themselves (measured 18 December: 66 lockstep ticks
        # per second with the client's own floor, 885 with this one, the same tables; docs/BENCHMARKS.md)
        self.step_rto_min_s = 0.01 if usart else 0.0

    def write(self, data: bytes) -> None:
        try:
            self.proc.write(data)
        except OSError as e:
            raise LinkError(f"firmware process link closed: {e}") from e

    def read(self, timeout: float) -> bytes:
        r, _, _ = select.select([self._fd], [], [], timeout)
        if not r:
            if self.proc.returncode is not None:  # a link this side also holds open (named pipes) sees no EOF
                raise LinkError(
                    f"firmware process ended (status {self.proc.returncode}); "
                    f"stderr: {self.proc.stderr_text()[-500:]!r}"
                )
            return b""
        try:
            data = os.read(self._fd, 65536)
        except OSError as e:
            raise LinkError(f"firmware process link failed: {e}") from e
        if not data:
            raise LinkError(
                f"firmware process ended (status {self.proc.returncode}); stderr: {self.proc.stderr_text()[-500:]!r}"
            )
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


def _option_value(v: str) -> Any:
    """A connection-string option as python-can expects it: int, float, bool or the string."""
    low = v.lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    for conv in (int, float):
        try:
            return conv(v)
        except ValueError:
            pass
    return v


def parse_can_conn(conn: str) -> tuple[str, str, dict[str, Any]]:
    """(interface, channel, options) of ``can:INTERFACE:CHANNEL?k=v&...``; the channel is kept verbatim (a device
    path keeps its leading ``/``, a channel may contain ``:``), option values are typed (int, float, bool)."""
    if not conn.startswith("can:"):
        raise LinkError(f"not a CAN connection string: {conn!r}")
    body, _, query = conn[4:].partition("?")
    iface, sep, channel = body.partition(":")
    if not sep or not iface or not channel:
        raise LinkError(f"CAN connection string must be can:INTERFACE:CHANNEL[?options], not {conn!r}")
    opts: dict[str, Any] = {}
    if query:
        for k, v in parse_qs(query, keep_blank_values=True, strict_parsing=False).items():
            if not k:
                raise LinkError(f"empty option name in {conn!r}")
            opts[k] = _option_value(v[-1])
    return iface, channel, opts


class CanTransport(Transport):
    """A python-can bus; messages are segmented per protocol/PROTOCOL.md (CAN mapping) for one firmware node.

    ``log``: a capture of every frame sent and received, written by python-can's ``can.Logger`` (the file's
    extension picks the format: .asc, .blf, .log, .csv, .trc, ...). ``proc``: a firmware process this
    transport owns (can:slcan:native / qemu) and stops on close. Other keyword arguments go to ``can.Bus``.
    """

    is_message_based = True

    def __init__(
        self,
        interface: str,
        channel: str,
        node: int = 1,
        fd: bool = False,
        *,
        log: str | None = None,
        proc: Any = None,
        **bus_kw: Any,
    ) -> None:
        import can

        if not 1 <= int(node) <= 7:
            raise LinkError(f"CAN node must be 1..7, not {node}")
        self.proc = proc
        try:
            self.bus = can.Bus(interface=interface, channel=channel, fd=fd, **bus_kw)
        except (can.CanError, OSError, ValueError, ImportError, TypeError) as e:
            if proc is not None:
                proc.close()
            raise LinkError(f"cannot open CAN bus {interface}:{channel}: {e}") from e
        sock = getattr(getattr(self.bus, "serialPortOrig", None), "_socket", None)
        if sock is not None:  # slcan over socket://: each frame's line must not wait for Nagle's algorithm
            import socket

            try:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            except OSError:
                pass
        self.interface, self.channel = interface, channel
        self.node, self.fd = int(node), fd
        self._rx = CanReassembler()
        self._tid = 0
        self.errors = 0  #: received frames dropped (reassembly errors), for the link's counters
        self.frames_sent = 0
        self.frames_received = 0
        try:
            self._fileno: int | None = self.bus.fileno()
        except (NotImplementedError, AttributeError, OSError):
            self._fileno = None
        self.logger: Any = None
        if log:
            try:
                self.logger = can.Logger(str(log))
            except (ValueError, OSError) as e:
                self.bus.shutdown()
                raise LinkError(f"cannot write the CAN capture {log!r}: {e}") from e
        self.log_path = log

    def send_msg(self, msg: Message) -> None:
        import can

        self._tid = (self._tid + 1) & 0x1F
        for ident, data in encode_can(msg, self.node, fd=self.fd, transfer_id=self._tid):
            frame = can.Message(
                arbitration_id=ident,
                data=data,
                is_extended_id=False,
                is_fd=self.fd,
                timestamp=time.time(),
                is_rx=False,
                channel=self.channel,
            )
            try:
                self.bus.send(frame)
            except can.CanError as e:
                raise LinkError(f"CAN send failed: {e}") from e
            self.frames_sent += 1
            if self.logger is not None:
                self.logger.on_message_received(frame)

    def _recv(self, timeout: float) -> Any:
        if timeout <= 0 or self._fileno is None:
            return self.bus.recv(timeout)
        frame = self.bus.recv(0)
        if frame is not None:
            return frame
        # wait on the bus's descriptor instead of polling (python-can's slcan reads with a serial timeout)
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            r, _, _ = select.select([self._fileno], [], [], left)
            if r:
                frame = self.bus.recv(0)
                if frame is not None:
                    return frame

    def recv_msgs(self, timeout: float) -> list[Message]:
        from mflc.errors import DecodeError

        out: list[Message] = []
        frame = self._recv(timeout)
        while frame is not None:
            self.frames_received += 1
            if self.logger is not None:
                self.logger.on_message_received(frame)
            if frame.is_error_frame or frame.is_remote_frame or frame.is_extended_id:
                self.errors += 1
            elif (frame.arbitration_id & 0x7) == self.node:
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
        try:
            self.bus.shutdown()
        finally:
            if self.logger is not None:
                self.logger.stop()
                self.logger = None
            if self.proc is not None:
                self.proc.close()
                self.proc = None


def open_can(conn: str, **kw: Any) -> CanTransport:
    """The CAN transport of a ``can:`` connection string (module docstring)."""
    iface, channel, opts = parse_can_conn(conn)
    node = opts.pop("node", 1)
    fd = bool(opts.pop("fd", False))
    log = opts.pop("log", None)
    if not isinstance(node, int):
        raise LinkError(f"CAN node must be a number 1..7, not {node!r}")
    proc: FirmwareProcess | None = None
    if iface == "slcan" and channel in ("native", "qemu"):
        # the firmware to start: ?binary=PATH (native) / ?image=ELF (qemu), else the default builds
        kw = {**kw, "binary": opts.pop("binary", kw.get("binary")), "image": opts.pop("image", kw.get("image"))}
        from mflc.link.firmware_proc import FirmwareError, NativeFirmware, QemuFirmware

        try:
            if channel == "native":
                proc = NativeFirmware(
                    kw.get("binary") or _native_binary(),
                    link="pty",
                    connect=False,
                    args=("--bus", "slcan", "--can-node", str(node)),
                    pin_cpu=kw.get("pin_cpu"),
                )
            else:
                # USART1 on a pty (QEMU's -chardev pty); link="tcp" (socket://) measured slower here
                proc = QemuFirmware(
                    kw.get("image") or _slcan_image(), link="pty", pin_cpu=kw.get("pin_cpu"), icount=kw.get("icount")
                )
        except (FirmwareError, OSError) as e:
            raise LinkError(f"cannot start the {channel} firmware for SLCAN: {e}") from e
        if proc.url is None:  # connect=False on a pty always sets it
            proc.close()
            raise LinkError(f"the {channel} firmware for SLCAN did not report its pty")
        channel = proc.url
        opts.setdefault("sleep_after_open", 0)  # a pty is ready at once (USB adaptors may need python-can's 2 s)
    if iface == "slcan":
        # python-can's slcan reads with a serial timeout; 0 lets this transport wait on the descriptor instead
        opts.setdefault("timeout", 0)
    return CanTransport(iface, channel, node=node, fd=fd, log=log, proc=proc, **opts)


def _native_binary() -> str | None:
    """The release native build if present (faster), else firmware_proc's default."""
    from mflc.link.firmware_proc import _resolve

    for d in (os.environ.get("MFLC_BUILD_NATIVE"), "build/native-release"):
        if d and (_resolve(d) / "mflc_fw").exists():
            return str(_resolve(d) / "mflc_fw")
    return None


def _slcan_image() -> str:
    from mflc.link.firmware_proc import stm32_build_dir

    return str(stm32_build_dir() / "mflc_fw_slcan.elf")


def open_transport(conn: str, **kw: Any) -> Transport:
    """The transport a connection string names (table above); raises LinkError with the reason."""
    if conn == "native" or conn.startswith("native:"):
        from mflc.link.firmware_proc import FirmwareError, NativeFirmware

        path = conn.split(":", 1)[1] if ":" in conn else None
        try:
            return ProcessTransport(NativeFirmware(binary=path, pin_cpu=kw.get("pin_cpu")))
        except (FirmwareError, OSError) as e:
            raise LinkError(f"cannot start the native firmware: {e}") from e
    scheme = conn.split(":", 1)[0]
    if scheme in _SCHEMES:
        return _SCHEMES[scheme](conn, **kw)
    if scheme in ("qemu", "qemu-semihost"):
        from mflc.link.firmware_proc import FirmwareError, QemuFirmware

        path = conn.split(":", 1)[1] if ":" in conn else None
        link = "semihost" if scheme == "qemu-semihost" else "unix"
        try:
            # lockstep does not need QEMU's icount (results are bit-identical either way: the frames tick the
            # firmware, not its SysTick), and without it QEMU exchanges frames 1.4-2.5x faster
            return ProcessTransport(
                QemuFirmware(image=path, pin_cpu=kw.get("pin_cpu"), icount=kw.get("icount"), link=link)
            )
        except (FirmwareError, OSError) as e:
            raise LinkError(f"cannot start the QEMU firmware image: {e}") from e
    if conn.startswith("can:"):
        return open_can(conn, **kw)
    if conn.startswith("serial:"):
        u = urlsplit(conn[len("serial:") :])
        q = {k: v[-1] for k, v in parse_qs(u.query).items()}
        return SerialTransport(u.path, baudrate=int(q.get("baud", 115200)))
    if conn.startswith("pty:"):
        return SerialTransport(conn[4:])
    if "://" in conn or conn.startswith("/dev/") or conn.upper().startswith("COM"):
        if conn.startswith("/dev/") and not os.path.exists(conn):
            raise LinkError(f"no such device: {conn} (is the board plugged in? ls /dev/ttyACM* /dev/ttyUSB*)")
        return SerialTransport(conn, baudrate=int(kw.get("baudrate", 115200)))
    raise LinkError(
        f"unknown connection string {conn!r}: use native, inproc, qemu, a device path, a pyserial URL, "
        "pty:PATH or can:INTERFACE:CHANNEL"
    )
