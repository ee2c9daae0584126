"""A board left running recovers: the application image in QEMU is stalled and faulted from outside, reboots,
and reports why; the real boards' images stop in the clock-error state where their PLL cannot lock.

The faults are injected through QEMU's gdbstub into the unmodified image (tests/python/qemu_gdb.py): its main
loop is replaced by `cpsie i; b .` (a hang with interrupts on) or by an undefined instruction. What QEMU 7.2
exercises and what it does not (firmware/port/README.md): the SysTick stall detector, the fault handler, the
no-init reset record and the reset by SYSRESETREQ run for real; the independent watchdog (IWDG) is written
but not modelled (a hang with interrupts off is not caught in QEMU), and RCC_CSR reads 0, so the reset
flags of a real board (power-on, pin, IWDG) are not seen here: QEMU's first boot reports "unknown".
QEMU models no RCC, so the PLL of generic_f405 and feather_f405 never locks there: their images must stop
in the error state (TEXT every second, no handshake) and never run the control on a wrong clock.
"""

from __future__ import annotations

import os
import re
import tempfile
import time
from pathlib import Path

import pytest

import qemu_gdb
from conftest import ROOT, build_dir, need
from mflc.link.firmware_proc import QemuFirmware
from mflc.link.client import FirmwareClient
from mflc.link.transport import ProcessTransport
from mflc.protocol import messages as M

pytestmark = pytest.mark.qemu


def _texts(fw: FirmwareClient, code: int, timeout: float, n: int = 1) -> list[str]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = [bytes(t.text).decode() for t in fw.texts if t.code == code]
        if len(got) >= n:
            return got
        fw._pump(0.05)
    raise AssertionError(f"no TEXT code {code} within {timeout} s; texts: {[bytes(t.text) for t in fw.texts]}")


def _settle(fw: FirmwareClient) -> None:
    """Clears the TEXTs once everything sent so far has arrived: a request's reply comes after them (the boot
    report, and the reports of every HELLO the handshake may have repeated)."""
    fw.get_param("design")
    fw.texts.clear()


def _lockstep_ticks(fw: FirmwareClient, n: int) -> None:
    fw.set_mode(M.Mode.LOCKSTEP, M.Policy.GREEDY, seed=1)
    for k in range(1, n + 1):
        act, _ = fw.step_cart(k, 0.0, 0.0, 3.0, 0.0)
        assert act.tick == k


@pytest.fixture
def app_with_gdb():
    """The application image in QEMU (no icount: the 0.5 s stall limit is the host's time) with a gdbstub."""
    image = need(build_dir("stm32") / "mflc_fw.elf", "STM32F405 image")
    d = tempfile.TemporaryDirectory(prefix="mflc-gdb-")
    sock = os.path.join(d.name, "gdb.sock")
    proc = QemuFirmware(image, icount=None, extra_args=("-gdb", f"unix:{sock},server=on,wait=off"))
    fw = FirmwareClient(ProcessTransport(proc), timeout=10.0)
    try:
        fw.hello(timeout=20.0)
        yield fw, sock
    finally:
        fw.close()
        d.cleanup()


def test_stalled_main_loop_reboots_and_reports_where(app_with_gdb):
    fw, sock = app_with_gdb
    first = _texts(fw, M.Event.RESET, 5.0)[0]
    assert first.endswith("#0"), first  # QEMU's first boot: no reset flags (RCC_CSR reads 0), boot 0
    _lockstep_ticks(fw, 5)
    _settle(fw)
    g = qemu_gdb.inject(sock, qemu_gdb.STALL_CODE)
    t0 = time.monotonic()
    try:
        report = _texts(fw, M.Event.RESET, 30.0)[0]  # sent by the rebooted image right after boot
    finally:
        g.close()
    waited = time.monotonic() - t0
    m = re.fullmatch(r"main loop stalled pc=([0-9a-f]{8}) lr=([0-9a-f]{8}) #1", report)
    assert m, report
    assert int(m.group(1), 16) in (qemu_gdb.SCRATCH, qemu_gdb.SCRATCH + 2), report  # in the injected loop
    assert waited > 0.3, f"reset {waited:.2f} s after the stall: not the 0.5 s limit"  # (upper bound: host load)
    # the rebooted firmware pairs again, says why it reset after the handshake too, and runs
    _texts(fw, M.Event.RESET, 1.0)
    fw.texts.clear()  # (the rebooted image is not paired yet: no request as a barrier; its boot report is in)
    fw.hello(timeout=20.0)
    assert _texts(fw, M.Event.RESET, 5.0)[0] == report
    fw.set_param("telemetry_ticks", 1)
    _lockstep_ticks(fw, 3)
    fw._pump(0.2)
    assert fw.last_telemetry is not None and fw.last_telemetry.reset_cause == M.ResetCause.STALL
    assert fw.last_telemetry.can_state == M.CanState.NONE  # the serial image has no CAN bus to report


def test_fault_reboots_and_reports_its_pc(app_with_gdb):
    fw, sock = app_with_gdb
    _texts(fw, M.Event.RESET, 5.0)
    _settle(fw)
    with qemu_gdb.inject(sock, qemu_gdb.FAULT_CODE):
        report = _texts(fw, M.Event.RESET, 30.0)[0]
    # UDF: UsageFault UNDEFINSTR (CFSR bit 16) escalated to HardFault (HFSR FORCED, bit 30), pc = the UDF
    assert report.startswith(f"fault pc={qemu_gdb.SCRATCH:08x} "), report
    m = re.fullmatch(r"fault pc=[0-9a-f]{8} lr=[0-9a-f]{8} cfsr=([0-9a-f]{8}) hfsr=([0-9a-f]{8}) #1", report)
    assert m and int(m.group(1), 16) == 1 << 16 and int(m.group(2), 16) == 1 << 30, report
    sev = [t.severity for t in fw.texts if t.code == M.Event.RESET][0]
    assert sev == M.Severity.CRITICAL
    # a second fault: the boot counter goes on
    fw.hello(timeout=20.0)
    _settle(fw)
    with qemu_gdb.inject(sock, qemu_gdb.FAULT_CODE):
        assert _texts(fw, M.Event.RESET, 30.0)[0].endswith(" #2")


def _clock_error(image: Path, serial_index: int, want: int = 2,
                 timeout: float = 15.0) -> tuple[list[M.TextMsg], bool, list[bytes]]:
    """Boots `image` with the link on QEMU's serial `serial_index` and offers HELLO every 0.3 s until `want`
    CLOCK texts arrived (or `timeout`); returns the TEXTs, whether any HELLO was answered and what went to
    the serial ports below `serial_index`. (icount: the boot's bounded crystal and PLL waits are polls of
    an unmodelled device, slow in wall time.)"""
    proc = QemuFirmware(image, serial_index=serial_index)
    fw = FirmwareClient(ProcessTransport(proc), timeout=5.0)
    try:
        deadline = time.monotonic() + timeout
        answered = False
        while time.monotonic() < deadline:
            fw.send(M.HelloMsg(protocol_version=M.PROTOCOL_VERSION, schema_hash=M.SCHEMA_HASH, nonce=5))
            fw._pump(0.3)
            answered = answered or any(isinstance(m, M.HelloAckMsg) for m in fw._queue)
            if sum(t.code == M.Event.CLOCK for t in fw.texts) >= want:
                break
        return list(fw.texts), answered, [proc.serial_output(i) for i in range(serial_index)]
    finally:
        fw.close()


@pytest.mark.parametrize("board,serial_index,crystal", [("generic_f405", 0, False), ("feather_f405", 2, True)])
def test_pll_that_does_not_lock_is_an_error_state(board, serial_index, crystal):
    """QEMU models no RCC, so on these boards' images the crystal never starts and the PLL never locks: the
    image must stop in the clock-error state on the board's own link USART (the Feather's is USART3, QEMU's
    third serial), repeat why, and never answer the handshake."""
    image = need(ROOT / "build" / f"stm32-{board}" / "mflc_fw.elf", f"{board} image (tools/build.sh)")
    texts, answered, others = _clock_error(image, serial_index)
    clock = [t for t in texts if t.code == M.Event.CLOCK]
    assert not answered, "a board whose PLL did not lock ran the application"
    assert len(clock) >= 2, [bytes(t.text) for t in texts]  # repeated (every second of the board's clock)
    text = bytes(clock[0].text).decode()
    assert clock[0].severity == M.Severity.CRITICAL and text.startswith("clock error: PLL did not lock"), text
    assert ("crystal failed too" in text) == crystal, text
    assert any(t.code == M.Event.RESET for t in texts)
    assert others == [b""] * serial_index, "the link went out on another USART too"  # Feather: not on USART1
