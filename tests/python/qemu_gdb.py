"""A minimal GDB remote-protocol client for QEMU's gdbstub: fault injection into the very image under test.

QEMU (-gdb unix:PATH,server=on,wait=off) stops the guest when a debugger connects; the test then writes a
few instructions into RAM, points the PC at them and lets the guest go on. No hook is compiled into the
firmware: the image tested is the image shipped. Packets: $data#checksum, acknowledged with '+'.
"""

from __future__ import annotations

import socket
import time

# Thumb code written into RAM the image does not use (QEMU's netduinoplus2 has 192 KB of SRAM, the image is
# linked into the first 128 KB of it, so 0x20020000 is never touched by the firmware)
SCRATCH = 0x20020000
STALL_CODE = bytes.fromhex("62b6" "fee7")  # cpsie i; b .   (a hang with interrupts on)
FAULT_CODE = bytes.fromhex("00de" "00de")  # udf #0          (an undefined instruction: UsageFault -> HardFault)
REG_PC, REG_XPSR = 15, 0x19


class Gdb:
    def __init__(self, path: str, timeout: float = 10.0) -> None:
        deadline = time.monotonic() + timeout
        while True:
            try:
                self.s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                self.s.settimeout(timeout)
                self.s.connect(path)
                break
            except OSError:
                self.s.close()
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        self.buf = b""
        self.s.sendall(b"+")
        self.cmd("qSupported")
        self.cmd("qXfer:features:read:target.xml:0,ffb")  # QEMU answers p/P only after this

    def _packet(self) -> str:
        while True:
            i = self.buf.find(b"$")
            if i >= 0:
                j = self.buf.find(b"#", i)
                if j >= 0 and len(self.buf) >= j + 3:
                    body, self.buf = self.buf[i + 1:j], self.buf[j + 3:]
                    self.s.sendall(b"+")
                    return body.decode()
            chunk = self.s.recv(4096)
            if not chunk:
                raise ConnectionError("gdbstub closed the connection")
            self.buf += chunk

    def _send(self, p: str) -> None:
        self.s.sendall(f"${p}#{sum(p.encode()) & 0xFF:02x}".encode())

    def cmd(self, p: str) -> str:
        self._send(p)
        while True:
            r = self._packet()
            if r[:1] not in ("T", "S"):  # stop notifications (the connect stopped the guest) are not answers
                return r

    def reg(self, n: int) -> int:
        return int.from_bytes(bytes.fromhex(self.cmd(f"p{n:x}")), "little")

    def set_reg(self, n: int, value: int) -> None:
        assert self.cmd(f"P{n:x}={value.to_bytes(4, 'little').hex()}") == "OK"

    def write(self, addr: int, data: bytes) -> None:
        assert self.cmd(f"M{addr:x},{len(data):x}:{data.hex()}") == "OK"

    def resume(self) -> None:
        self._send("c")

    def close(self) -> None:
        self.s.close()

    def __enter__(self) -> "Gdb":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def inject(path: str, code: bytes) -> Gdb:
    """Stops the guest in thread mode (its main loop) and runs `code` from SCRATCH instead. Returns the open
    connection: close it once the effect was seen (closing right after 'c' can race the continue)."""
    g = Gdb(path)
    try:
        for _ in range(50):  # stopped inside an interrupt handler: let it run on and stop again
            if g.reg(REG_XPSR) & 0x1FF == 0:
                break
            g.resume()
            time.sleep(0.01)
            g.s.sendall(b"\x03")  # interrupt
            g._packet()
        else:
            raise AssertionError("the guest never stopped in thread mode")
        g.write(SCRATCH, code)
        g.set_reg(REG_PC, SCRATCH | 0)  # Thumb state is in xPSR.T, not in the PC
        g.resume()
    except BaseException:
        g.close()
        raise
    return g
