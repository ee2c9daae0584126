"""The firmware application inside this process: connection string ``inproc`` (or ``inproc:PATH`` to the library).

The native firmware's application and core, built as ``build/native-release/libmflc_fw_inproc.so``
(``firmware/port/inproc/port_inproc.c``), loaded with ctypes. Its link is two byte buffers in memory instead of
a pipe: :meth:`InprocTransport.write` hands the bytes to the application (deframing, dispatch, the lockstep
tick, the replies all run during the call) and :meth:`read` takes what it wrote. Every protocol byte is still
exchanged, so what is learned is the same, bit for bit, as through the native process or the STM32F405 image
(tests/python/test_inproc.py); what is gone is the process switch per lockstep tick, which on a loaded 2-core
machine is most of a tick's cost (docs/BENCHMARKS.md, "Lockstep on one host process").

The 100 Hz timer (free-running mode, the failsafe's clock bound) advances when the host reads, by the periods
of this process's monotonic clock that elapsed since the last read, as the native process's main loop would
see them; a read with nothing to take sleeps until the next period (or the timeout).
"""

from __future__ import annotations

import ctypes
import os
import time
from pathlib import Path

from mflc.errors import LinkError
from mflc.link.transport import Transport, register_scheme

__all__ = ["InprocTransport", "default_library", "open_inproc"]

LIB_NAME = "libmflc_fw_inproc.so"
TICK_S = 0.01
MAX_BACKLOG_TICKS = 10  # as the POSIX port: after a longer stall the timer resynchronises instead of catching up

_libs: dict[str, ctypes.CDLL] = {}


def default_library() -> Path:
    """$MFLC_INPROC_LIB, else the release native build's library."""
    env = os.environ.get("MFLC_INPROC_LIB")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / "build" / "native-release" / LIB_NAME


def _load(path: Path) -> ctypes.CDLL:
    key = str(path.resolve())
    lib = _libs.get(key)
    if lib is None:
        if not path.exists():
            raise LinkError(f"in-process firmware not built: {path} (run tools/build.sh)")
        try:
            lib = ctypes.CDLL(key)
        except OSError as e:
            raise LinkError(f"cannot load the in-process firmware {path}: {e}") from e
        vp, sz, u8p = ctypes.c_void_p, ctypes.c_size_t, ctypes.c_char_p
        lib.mflc_inproc_new.restype = vp
        lib.mflc_inproc_new.argtypes = []
        lib.mflc_inproc_free.argtypes = [vp]
        lib.mflc_inproc_free.restype = None
        lib.mflc_inproc_feed.argtypes = [vp, u8p, sz]
        lib.mflc_inproc_feed.restype = sz
        lib.mflc_inproc_timer.argtypes = [vp]
        lib.mflc_inproc_timer.restype = sz
        lib.mflc_inproc_take.argtypes = [vp, ctypes.c_void_p, sz]
        lib.mflc_inproc_take.restype = sz
        lib.mflc_inproc_overflowed.argtypes = [vp]
        lib.mflc_inproc_overflowed.restype = ctypes.c_int
        _libs[key] = lib
    return lib


class InprocTransport(Transport):
    """One firmware instance in this process (several may coexist: one per rig)."""

    def __init__(self, library: str | os.PathLike | None = None) -> None:
        self._lib = _load(Path(library) if library else default_library())
        self._h = self._lib.mflc_inproc_new()
        if not self._h:
            raise LinkError("in-process firmware: out of memory")
        self._buf = ctypes.create_string_buffer(1 << 16)
        self._pending = 0  # bytes the application wrote and read() has not taken
        self._feed = self._lib.mflc_inproc_feed
        self._take = self._lib.mflc_inproc_take
        self._next_tick = time.monotonic() + TICK_S

    def write(self, data: bytes) -> None:
        if self._h is None:
            raise LinkError("in-process firmware closed")
        self._pending = self._feed(self._h, data, len(data))

    def _timer(self) -> None:
        now = time.monotonic()
        if now < self._next_tick:
            return
        late = int((now - self._next_tick) / TICK_S)
        if late > MAX_BACKLOG_TICKS:
            self._next_tick = now
            late = 0
        for _ in range(late + 1):
            self._pending = self._lib.mflc_inproc_timer(self._h)
        self._next_tick += (late + 1) * TICK_S

    def read(self, timeout: float) -> bytes:
        if self._h is None:
            raise LinkError("in-process firmware closed")
        if not self._pending:
            self._timer()
        if not self._pending:
            wait = min(timeout, max(0.0, self._next_tick - time.monotonic()))
            if wait > 0:
                time.sleep(wait)
            self._timer()
            if not self._pending:
                return b""
        n = self._take(self._h, self._buf, len(self._buf))
        self._pending -= n
        if self._lib.mflc_inproc_overflowed(self._h):
            raise LinkError("in-process firmware: output lost (out of memory)")
        return self._buf.raw[:n]

    def close(self) -> None:
        if self._h is not None:
            self._lib.mflc_inproc_free(self._h)
            self._h = None


def open_inproc(conn: str, **_kw: object) -> InprocTransport:
    """The transport of ``inproc`` / ``inproc:LIBRARY`` (mflc.link.transport.open_transport calls it)."""
    return InprocTransport(conn.split(":", 1)[1] if ":" in conn else None)


register_scheme("inproc", open_inproc)
