"""Start the firmware as a process and talk to its link: the native build or the QEMU STM32F405 image.

Both classes are context managers with the same byte-stream interface::

    with NativeFirmware() as fw:             # build/native/mflc_fw over a pipe
        fw.write(b"E\\x41")
        assert fw.read(1, timeout=1.0) == b"A"

    with QemuFirmware() as fw:               # build/stm32/mflc_fw.elf in qemu-system-arm -M netduinoplus2
        ...
        code = fw.wait(5.0)                  # status passed to port_exit() through semihosting

``read(n, timeout)`` returns up to ``n`` bytes: fewer only when ``timeout`` seconds pass or the link
reaches end of file (pyserial semantics). ``write(data)`` sends everything. ``close()`` closes the link,
stops the process if it has not ended by itself and returns its exit status. Also: ``pid``,
``returncode``, ``wait(timeout)``, ``fileno()`` (for select), ``stderr_text()`` (QEMU semihosting text
lands there), and ``url`` (pty path or ``socket://...``) for ``connect=False``, where the helper only
starts the firmware and an outside client (the host CLI, pyserial) opens the link.

Binaries default to ``<repo>/build/native`` and ``<repo>/build/stm32`` (environment ``MFLC_BUILD_NATIVE``
and ``MFLC_BUILD_STM32`` override the directories). ``MFLC_PIN_CPU=<n>`` pins the firmware process to
CPU ``n`` with ``taskset`` (``pin_self(n)`` does the same for the calling process: on small VMs a
lockstep exchange is several times faster with both ends on one core).
"""

from __future__ import annotations

import logging
import os
import select
import shutil
import signal
import socket
import subprocess
import tempfile
import termios
import threading
import time
import tty
from pathlib import Path

from mflc.errors import LinkError

__all__ = [
    "FirmwareProcess",
    "FirmwareError",
    "NativeFirmware",
    "QemuFirmware",
    "REPO_ROOT",
    "native_build_dir",
    "pin_self",
    "stm32_build_dir",
]

REPO_ROOT = Path(__file__).resolve().parents[3]  # host/mflc/link/ -> the checkout

DEFAULT_ICOUNT = "shift=0,sleep=off"

log = logging.getLogger(__name__)


class FirmwareError(LinkError):
    """The firmware process could not be started or its link could not be opened."""


def native_build_dir() -> Path:
    """Directory of the native (posix port) build: $MFLC_BUILD_NATIVE or build/native."""
    return _resolve(os.environ.get("MFLC_BUILD_NATIVE", "build/native"))


def stm32_build_dir() -> Path:
    """Directory of the STM32F405 build: $MFLC_BUILD_STM32 or build/stm32."""
    return _resolve(os.environ.get("MFLC_BUILD_STM32", "build/stm32"))


def _resolve(p: str) -> Path:
    path = Path(p)
    return path if path.is_absolute() else REPO_ROOT / path


def _pin_from_env(pin_cpu: int | None) -> int | None:
    if pin_cpu is not None:
        return pin_cpu
    v = os.environ.get("MFLC_PIN_CPU", "").strip()
    return int(v) if v else None


def pin_self(cpu: int | None = None) -> int | None:
    """Pin the calling process to ``cpu`` (default $MFLC_PIN_CPU); returns the CPU or None if unpinned."""
    cpu = _pin_from_env(cpu)
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
    return cpu


def _taskset_prefix(cpu: int | None) -> list[str]:
    if cpu is None:
        return []
    exe = shutil.which("taskset")
    if exe is None:
        raise FirmwareError("MFLC_PIN_CPU is set but taskset (util-linux) is not installed")
    return [exe, "-c", str(cpu)]


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FirmwareProcess:
    """Common part: a child process plus a byte link read and written through file descriptors."""

    def __init__(self) -> None:
        self.proc: subprocess.Popen | None = None
        self._rfd = -1
        self._wfd = -1
        self._keep: list = []  # objects owning the fds (sockets, files)
        self._stderr_lines: list[str] = []
        self._stderr_cond = threading.Condition()
        self._stderr_thread: threading.Thread | None = None
        self._tmpdir: tempfile.TemporaryDirectory | None = None
        self._eof = False
        self.url: str | None = None  # where an outside client connects (pyserial URL or device path)

    # ---- process ----
    @property
    def pid(self) -> int:
        """Process id of the firmware (of qemu-system-arm for QemuFirmware)."""
        assert self.proc is not None
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        """Exit status once the process has ended, else None."""
        return None if self.proc is None else self.proc.poll()

    def wait(self, timeout: float | None = None) -> int:
        """Wait for the process to end by itself; returns its exit status (raises TimeoutExpired)."""
        assert self.proc is not None
        return self.proc.wait(timeout)

    def stderr_text(self) -> str:
        """Everything the process wrote to stderr so far (QEMU semihosting text lands here too)."""
        with self._stderr_cond:
            return "".join(self._stderr_lines)

    def _start(self, argv: list[str], *, merge_stdout: bool = False, **popen_kw) -> None:
        """Starts argv with stderr read line by line (merge_stdout: stdout joins it, for what QEMU prints there)."""
        if merge_stdout:
            self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, **popen_kw)
            self.proc.stderr = self.proc.stdout  # read through the one pipe
        else:
            self.proc = subprocess.Popen(argv, stderr=subprocess.PIPE, **popen_kw)
        log.debug("started %s (pid %d)", " ".join(argv), self.proc.pid)
        self._stderr_thread = threading.Thread(target=self._drain_stderr, daemon=True)
        self._stderr_thread.start()

    def _drain_stderr(self) -> None:
        assert self.proc is not None and self.proc.stderr is not None
        for raw in iter(self.proc.stderr.readline, b""):
            with self._stderr_cond:
                self._stderr_lines.append(raw.decode(errors="replace"))
                self._stderr_cond.notify_all()
        with self._stderr_cond:
            self._stderr_cond.notify_all()

    def _wait_stderr_line_containing(self, text: str, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        with self._stderr_cond:
            while True:
                for line in self._stderr_lines:
                    if text in line:
                        return line
                left = deadline - time.monotonic()
                if left <= 0 or (self.proc is not None and self.proc.poll() is not None):
                    raise FirmwareError(
                        f"firmware process did not report '{text}'; exit status "
                        f"{self.returncode}; stderr: {''.join(self._stderr_lines)!r}"
                    )
                self._stderr_cond.wait(min(left, 0.05))

    def _wait_stderr_line(self, prefix: str, timeout: float) -> str:
        """Wait for a stderr line starting with prefix; returns the rest of the line."""
        deadline = time.monotonic() + timeout
        with self._stderr_cond:
            while True:
                for line in self._stderr_lines:
                    if line.startswith(prefix):
                        return line[len(prefix) :].strip()
                left = deadline - time.monotonic()
                if left <= 0 or (
                    self.proc is not None
                    and self.proc.poll() is not None
                    and not (self._stderr_thread is not None and self._stderr_thread.is_alive())
                ):
                    raise FirmwareError(
                        f"no '{prefix.strip()}' line from the firmware; stderr: {''.join(self._stderr_lines)!r}"
                    )
                self._stderr_cond.wait(min(left, 0.05))

    # ---- link ----
    def fileno(self) -> int:
        """File descriptor to read the link from (for select/selectors)."""
        return self._rfd

    def _need_link(self) -> None:
        if self._rfd < 0:
            raise FirmwareError(f"not connected (connect=False): open {self.url} instead")

    def read(self, n: int, timeout: float | None = 1.0) -> bytes:
        """Read up to n bytes; returns early only on timeout (seconds, None = forever) or end of file."""
        self._need_link()
        out = bytearray()
        deadline = None if timeout is None else time.monotonic() + timeout
        while len(out) < n and not self._eof:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            r, _, _ = select.select([self._rfd], [], [], left)
            if not r:
                break
            try:
                chunk = os.read(self._rfd, n - len(out))
            except OSError:  # EIO from a pty whose other side closed
                chunk = b""
            if not chunk:
                self._eof = True
                break
            out += chunk
        return bytes(out)

    def write(self, data: bytes) -> None:
        """Send all of data on the link."""
        self._need_link()
        view = memoryview(data)
        while view:
            n = os.write(self._wfd, view)
            view = view[n:]

    def _close_link(self) -> None:
        if self._keep:  # the fds belong to these objects
            for k in self._keep:
                try:
                    k.close()
                except OSError:
                    pass
        else:
            for fd in {self._rfd, self._wfd} - {-1}:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._keep = []
        self._rfd = self._wfd = -1

    def close(self, timeout: float = 2.0) -> int | None:
        """Close the link, give the process `timeout` s to exit, then terminate it; returns its status."""
        if self.proc is None:
            return None
        self._close_link()
        try:
            code = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.send_signal(signal.SIGTERM)
            try:
                code = self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                code = self.proc.wait()
        if self._stderr_thread is not None:
            self._stderr_thread.join(1.0)
        if self.proc.stderr is not None:
            self.proc.stderr.close()
        if self._tmpdir is not None:
            self._tmpdir.cleanup()
            self._tmpdir = None
        return code

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # last resort: never leave a child behind
        p = getattr(self, "proc", None)
        if p is not None and p.poll() is None:
            p.kill()


class NativeFirmware(FirmwareProcess):
    """The native firmware process (posix port) with its link on a pipe, socketpair, unix socket, pty or TCP.

    link: "pipe" (stdin/stdout, default), "socketpair" (--link fd:N,N), "unix" (the helper listens, the
    firmware connects), "pty" (the firmware creates it; the helper opens the slave in raw mode) or
    "tcp" (the firmware listens on an ephemeral loopback port, the helper connects with TCP_NODELAY).

    connect=False (pty and tcp only) starts the firmware but leaves the link to another client: ``url``
    is then the pty device path or ``socket://127.0.0.1:<port>``, both pyserial URLs.
    """

    LINKS = ("pipe", "socketpair", "unix", "pty", "tcp")

    def __init__(
        self,
        binary: str | os.PathLike | None = None,
        link: str = "pipe",
        args: tuple[str, ...] = (),
        pin_cpu: int | None = None,
        start_timeout: float = 5.0,
        env: dict | None = None,
        connect: bool = True,
    ) -> None:
        super().__init__()
        if link not in self.LINKS:
            raise FirmwareError(f"link must be one of {self.LINKS}, not {link!r}")
        if not connect and link not in ("pty", "tcp"):
            raise FirmwareError("connect=False needs link='pty' or link='tcp'")
        self.binary = Path(binary) if binary is not None else native_build_dir() / "mflc_fw"
        if not self.binary.exists():
            raise FirmwareError(
                f"native firmware not built: {self.binary}; build it (tools/build.sh in a checkout) "
                "and give its path (native:PATH) or its directory ($MFLC_BUILD_NATIVE)"
            )
        self.link = link
        pre = _taskset_prefix(_pin_from_env(pin_cpu))
        exe = [*pre, str(self.binary)]
        try:
            if link == "pipe":
                self._start([*exe, "--link", "stdio", *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
                assert self.proc is not None and self.proc.stdin is not None and self.proc.stdout is not None
                self._keep = [self.proc.stdin, self.proc.stdout]
                self._rfd, self._wfd = self.proc.stdout.fileno(), self.proc.stdin.fileno()
            elif link == "socketpair":
                mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
                fd = theirs.fileno()
                self._start([*exe, "--link", f"fd:{fd},{fd}", *args], pass_fds=(fd,), stdin=subprocess.DEVNULL, env=env)
                theirs.close()
                self._keep = [mine]
                self._rfd = self._wfd = mine.fileno()
            elif link == "unix":
                self._tmpdir = tempfile.TemporaryDirectory(prefix="mflc-fw-")
                path = os.path.join(self._tmpdir.name, "link.sock")
                srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                srv.bind(path)
                srv.listen(1)
                srv.settimeout(start_timeout)
                self._start([*exe, "--link", f"unix:{path}", *args], stdin=subprocess.DEVNULL, env=env)
                try:
                    conn, _ = srv.accept()
                finally:
                    srv.close()
                conn.settimeout(None)
                self._keep = [conn]
                self._rfd = self._wfd = conn.fileno()
            elif link == "pty":
                self._start([*exe, "--link", "pty", *args], stdin=subprocess.DEVNULL, env=env)
                self.pty_path = self.url = self._wait_stderr_line("PTY ", start_timeout)
                if not connect:
                    return
                fd = os.open(self.pty_path, os.O_RDWR | os.O_NOCTTY)
                tty.setraw(fd, termios.TCSANOW)
                self._rfd = self._wfd = fd
            elif link == "tcp":
                self._start([*exe, "--link", "tcp-listen:127.0.0.1:0", *args], stdin=subprocess.DEVNULL, env=env)
                self.tcp_port = int(self._wait_stderr_line("TCP ", start_timeout))
                self.url = f"socket://127.0.0.1:{self.tcp_port}"
                if not connect:
                    return
                conn = socket.create_connection(("127.0.0.1", self.tcp_port), timeout=start_timeout)
                conn.settimeout(None)
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self._keep = [conn]
                self._rfd = self._wfd = conn.fileno()
        except BaseException:
            self.close(0.5)
            raise


class QemuFirmware(FirmwareProcess):
    """The STM32F405 image in qemu-system-arm -M netduinoplus2, USART1 on a unix-socket chardev.

    icount: the -icount option ("shift=0,sleep=off" by default: one instruction = 1 ns of virtual time,
    deterministic, virtual time runs ahead of the wall clock while the guest sleeps); None or "" runs
    without icount (guest time follows the host clock). Semihosting is on, so port_exit(code) ends QEMU
    with that status. The constructor returns once QEMU has accepted the link connection; the guest
    starts only then (wait=on), but bytes sent before it has enabled USART1 are dropped by QEMU, so wait
    for something from the firmware (a banner or a handshake reply) before relying on the link.

    link="pty" puts USART1 on a pseudo-terminal (``pty_path``), left to another client (python-can's slcan).

    link="tcp" puts USART1 on a loopback TCP port instead (``nodelay=on``; ``url`` is
    ``socket://127.0.0.1:<port>``); with connect=False the helper does not connect, so another client
    (the host CLI, pyserial) can, and the guest starts when it does.

    serial_index: which of the SoC's serial ports carries the link (QEMU hands the -serial options to
    USART1, USART2, USART3, UART4, UART5, USART6 in that order): 0 for USART1 (the netduinoplus2 and generic
    board files), 2 for a board whose link is USART3 (feather_f405). What the image writes to the ports
    before it goes to files: ``serial_output(i)`` reads port i's.
    """

    def __init__(
        self,
        image: str | os.PathLike | None = None,
        icount: str | None = DEFAULT_ICOUNT,
        machine: str = "netduinoplus2",
        extra_args: tuple[str, ...] = (),
        pin_cpu: int | None = None,
        qemu: str | None = None,
        start_timeout: float = 10.0,
        link: str = "unix",
        connect: bool = True,
        serial_index: int = 0,
    ) -> None:
        super().__init__()
        if link not in ("unix", "tcp", "pty", "semihost"):
            raise FirmwareError(f"link must be 'unix', 'tcp', 'pty' or 'semihost', not {link!r}")
        if link == "semihost" and not connect:
            raise FirmwareError("the semihosting link is this helper's own (connect=False needs unix, tcp or pty)")
        self.link = link
        default = "mflc_fw_semihost.elf" if link == "semihost" else "mflc_fw.elf"
        self.image = Path(image) if image is not None else stm32_build_dir() / default
        if not self.image.exists():
            raise FirmwareError(
                f"STM32F405 image not built: {self.image}; build it (tools/build.sh in a checkout) "
                "and give its path (qemu:ELF) or its directory ($MFLC_BUILD_STM32)"
            )
        exe = qemu or os.environ.get("MFLC_QEMU", "qemu-system-arm")
        if shutil.which(exe) is None:
            raise FirmwareError(
                f"{exe} not found: install QEMU (Debian: apt-get install qemu-system-arm) or set $MFLC_QEMU to its path"
            )
        self._tmpdir = tempfile.TemporaryDirectory(prefix="mflc-qemu-")
        self.socket_path = os.path.join(self._tmpdir.name, "uart.sock")
        if link == "semihost":
            # the image opens "link.in" and "link.out" in QEMU's working directory (link_semihost.c): two named
            # pipes, opened here read-write so that neither open waits for the other side
            chardev = "null,id=s0"
            fifo_in = os.path.join(self._tmpdir.name, "link.in")
            fifo_out = os.path.join(self._tmpdir.name, "link.out")
            os.mkfifo(fifo_in)
            os.mkfifo(fifo_out)
            self._wfd = os.open(fifo_in, os.O_RDWR)
            self._rfd = os.open(fifo_out, os.O_RDWR)
            self.url = self._tmpdir.name
        elif link == "pty":
            chardev = "pty,id=s0"
        elif link == "tcp":
            self.tcp_port = _free_tcp_port()
            chardev = f"socket,id=s0,host=127.0.0.1,port={self.tcp_port},server=on,wait=on,nodelay=on"
            self.url = f"socket://127.0.0.1:{self.tcp_port}"
        else:
            chardev = f"socket,id=s0,path={self.socket_path},server=on,wait=on"
            self.url = self.socket_path
        argv = [
            *_taskset_prefix(_pin_from_env(pin_cpu)),
            exe,
            "-M",
            machine,
            "-nographic",
            "-monitor",
            "none",
            "-kernel",
            str(self.image.resolve()),
            "-chardev",
            chardev,
            *[
                a
                for i in range(serial_index)
                for a in ("-serial", f"file:{os.path.join(self._tmpdir.name, f'serial{i}.out')}")
            ],
            "-serial",
            "chardev:s0",
            "-semihosting-config",
            "enable=on,target=native",
        ]
        if icount:
            argv += ["-icount", icount]
        argv += list(extra_args)
        self.argv = argv
        try:
            # QEMU names the pty on stdout: with a pty link stdout joins the stderr that is read
            if link == "semihost":
                self._start(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, cwd=self._tmpdir.name)
                return
            if link == "pty":
                self._start(argv, stdin=subprocess.DEVNULL, merge_stdout=True)
            else:
                self._start(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
            if link == "pty":
                # "char device redirected to /dev/pts/N (label s0)"; the guest runs at once, the pty is the client's
                line = self._wait_stderr_line_containing("char device redirected to", start_timeout)
                self.pty_path = self.url = line.split("redirected to", 1)[1].split()[0]
                return
            # QEMU prints "... QEMU waiting for connection on: ..." once its server socket listens
            self._wait_stderr_line_containing("waiting for connection", start_timeout)
            if not connect:
                return
            if link == "tcp":
                sock = socket.create_connection(("127.0.0.1", self.tcp_port), timeout=start_timeout)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            else:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                sock.settimeout(start_timeout)
                sock.connect(self.socket_path)
            sock.settimeout(None)
            self._keep = [sock]
            self._rfd = self._wfd = sock.fileno()
        except BaseException:
            self.close(0.5)
            raise

    def serial_output(self, index: int) -> bytes:
        """What the guest wrote so far to serial port `index` (< serial_index) of this QEMU."""
        if self._tmpdir is None:
            raise FirmwareError(
                "serial_output: this QEMU was closed (its serial files are gone); read them before close()"
            )
        path = os.path.join(self._tmpdir.name, f"serial{index}.out")
        try:
            with open(path, "rb") as f:
                return f.read()
        except FileNotFoundError:
            return b""


def main(argv: list[str] | None = None) -> int:
    """Start a firmware for an outside client and print where to connect:

        python -m mflc.link.firmware_proc qemu             # prints "URL socket://127.0.0.1:<port>"
        python -m mflc.link.firmware_proc native --link pty  # prints "URL /dev/pts/N"

    Runs until the firmware exits (its status is returned) or Ctrl-C.
    """
    import argparse

    ap = argparse.ArgumentParser(
        prog="python -m mflc.link.firmware_proc", description=(main.__doc__ or "").split("\n")[0]
    )
    ap.add_argument("kind", choices=("native", "qemu"))
    ap.add_argument("--image", help="firmware binary (default build/native/mflc_fw or build/stm32/mflc_fw.elf)")
    ap.add_argument("--link", choices=("pty", "tcp"), default="tcp")
    ap.add_argument("--icount", default=DEFAULT_ICOUNT, help="QEMU -icount option, '' for none")
    args = ap.parse_args(argv)
    if args.kind == "qemu":
        if args.link != "tcp":
            ap.error("QEMU is served on TCP only (use -serial pty in QEMU directly for a pty)")
        fw: FirmwareProcess = QemuFirmware(args.image, icount=args.icount or None, link="tcp", connect=False)
    else:
        fw = NativeFirmware(args.image, link=args.link, connect=False)
    print(f"URL {fw.url}", flush=True)
    try:
        return fw.wait()
    except KeyboardInterrupt:
        return fw.close() or 0
    finally:
        fw.close()


if __name__ == "__main__":
    raise SystemExit(main())
