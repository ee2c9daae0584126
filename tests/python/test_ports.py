"""Port self-test: the native process and the QEMU STM32F405 image run firmware/app/selftest.c.

What is checked: the link carries every byte value both ways (stdio pipe, socketpair, unix socket, pty, TCP;
QEMU's USART1 over a unix-socket chardev), the 100 Hz timer advances at the right rate, port_exit()'s
status reaches the caller (process exit; semihosting on QEMU), end of file on the link ends the native
process with status 0 without spinning, and on the MCU a fault and a stalled main loop reset the processor,
which reports why after the reboot (the fault's pc, the stall's pc). The application image's recovery is
tests/python/test_board_recovery.py.
Round trips/s of a 1-byte echo are printed (a measurement, not an assertion).

Builds: MFLC_BUILD_NATIVE (default build/native) and MFLC_BUILD_STM32 (default build/stm32); a missing
build is a skip, or a failure when MFLC_REQUIRE_BUILDS=1 (CI).
"""

from __future__ import annotations

import os
import re
import shutil
import struct
import subprocess
import time
from pathlib import Path

import pytest

from mflc.link.firmware_proc import NativeFirmware, QemuFirmware, native_build_dir, stm32_build_dir

BOARD_POSIX = 1
BOARD_STM32F405 = 2
RESET_STALL, RESET_FAULT = 5, 6  # schema enum reset_cause
MEMORY_CHECKSUM = 0x12345678 ^ 0x9ABCDEF0 ^ 0x00C0FFEE  # selftest.c: .data and MFLC_CCM initialisers


def _need(path: Path, what: str) -> Path:
    if path.exists():
        return path
    msg = f"{what} not built ({path}): cmake --build it first (see firmware/port/README.md)"
    if os.environ.get("MFLC_REQUIRE_BUILDS") == "1":
        pytest.fail(msg)
    pytest.skip(msg)


@pytest.fixture(scope="module")
def native_bin() -> Path:
    return _need(native_build_dir() / "mflc_selftest", "native self-test firmware")


@pytest.fixture(scope="module")
def qemu_image() -> Path:
    if shutil.which(os.environ.get("MFLC_QEMU", "qemu-system-arm")) is None:
        if os.environ.get("MFLC_REQUIRE_BUILDS") == "1":
            pytest.fail("qemu-system-arm not installed")
        pytest.skip("qemu-system-arm not installed")
    return _need(stm32_build_dir() / "mflc_selftest.elf", "STM32F405 self-test image")


def _ready(fw) -> None:
    assert fw.read(1, timeout=10.0) == b"R", f"no boot banner; stderr: {fw.stderr_text()!r}"


def _u32(fw, cmd: bytes) -> int:
    fw.write(cmd)
    data = fw.read(4, timeout=5.0)
    assert len(data) == 4, f"short reply to {cmd!r}: {data!r}"
    return struct.unpack("<I", data)[0]


def _check_echo_all_bytes(fw) -> None:
    values = bytes(range(256))
    fw.write(b"".join(b"E" + bytes([v]) for v in values))
    assert fw.read(256, timeout=10.0) == values


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


# ---------------------------------------------------------------- native
@pytest.mark.native
@pytest.mark.parametrize("link", NativeFirmware.LINKS)
def test_native_link_round_trips(native_bin, link):
    with NativeFirmware(native_bin, link=link) as fw:
        _ready(fw)
        fw.write(b"B")
        assert fw.read(1) == bytes([BOARD_POSIX])
        _check_echo_all_bytes(fw)
        fw.write(b"x")
        assert fw.read(1) == b"?"
        assert _u32(fw, b"C") == MEMORY_CHECKSUM
        fw.write(b"Q\x07")
        assert fw.wait(5.0) == 7



def _assert_timer_configured_for_100hz(ticks: int, wall_s: float) -> None:
    """The timer runs at 100 Hz *as configured*: a wrong reload value or clock assumption is off by a factor
    (10x for a 16 vs 168 MHz mix-up, 1000x for us vs ms), so the bounds are a factor 4 either way. How close to
    100 Hz the timer keeps on a loaded machine is a measurement (bench/jitter.py), not a test."""
    rate = ticks / wall_s
    assert 25 < rate < 400, f"{rate:.1f} ticks/s over {wall_s:.2f} s: the timer is not configured for 100 Hz"

@pytest.mark.native
def test_native_timer_is_100hz(native_bin):
    with NativeFirmware(native_bin) as fw:
        _ready(fw)
        t1, w1 = _u32(fw, b"T"), time.monotonic()
        time.sleep(1.0)
        t2, w2 = _u32(fw, b"T"), time.monotonic()
        _assert_timer_configured_for_100hz(t2 - t1, w2 - w1)
        ms = _u32(fw, b"M")
        assert abs(ms - 10 * t2) <= 50, (ms, t2)


@pytest.mark.native
def test_native_eof_exits_cleanly_without_spinning(native_bin):
    with NativeFirmware(native_bin, link="pipe") as fw:
        _ready(fw)
        cpu0 = _cpu_seconds(fw.pid)
        time.sleep(0.5)
        assert _cpu_seconds(fw.pid) - cpu0 < 0.1, "idle firmware burns CPU"
        fw.write(b"EA")
        assert fw.read(1) == b"A"
        fw._close_link()  # end of file on its stdin
        assert fw.wait(5.0) == 0


@pytest.mark.native
def test_native_stdio_batch(native_bin):
    """A plain shell pipeline: all input answered, then EOF -> status 0."""
    out = subprocess.run([str(native_bin), "--link", "stdio"], input=b"EaEbB", capture_output=True, timeout=10)
    assert out.returncode == 0
    assert out.stdout == b"Rab" + bytes([BOARD_POSIX])


@pytest.mark.native
def test_native_bad_arguments(native_bin):
    assert subprocess.run([str(native_bin), "--help"], capture_output=True, timeout=10).returncode == 0
    bad = subprocess.run([str(native_bin), "--link", "carrier-pigeon"], capture_output=True, timeout=10)
    assert bad.returncode == 2 and b"unknown link" in bad.stderr


# ---------------------------------------------------------------- QEMU
@pytest.mark.qemu
def test_qemu_link_round_trips_and_exit_code(qemu_image):
    with QemuFirmware(qemu_image) as fw:
        _ready(fw)
        fw.write(b"B")
        assert fw.read(1) == bytes([BOARD_STM32F405])
        _check_echo_all_bytes(fw)
        assert _u32(fw, b"C") == MEMORY_CHECKSUM, "start-up did not copy .data/.ccmram"
        fw.write(b"Q\x2a")
        assert fw.wait(10.0) == 42


@pytest.mark.qemu
def test_qemu_exit_zero(qemu_image):
    with QemuFirmware(qemu_image) as fw:
        _ready(fw)
        fw.write(b"Q\x00")
        assert fw.wait(10.0) == 0


@pytest.mark.qemu
def test_qemu_ticks_advance_in_virtual_time(qemu_image):
    """-icount shift=0,sleep=off: virtual time jumps ahead while the guest sleeps, ticks keep counting."""
    with QemuFirmware(qemu_image) as fw:
        _ready(fw)
        t1 = _u32(fw, b"T")
        time.sleep(0.05)
        t2 = _u32(fw, b"T")
        assert t2 > t1
        ms = _u32(fw, b"M")
        t3 = _u32(fw, b"T")
        assert 10 * t2 <= ms + 10 and ms <= 10 * t3 + 10, (t2, ms, t3)


@pytest.mark.qemu
def test_qemu_systick_is_100hz_in_real_time(qemu_image):
    """Without icount the guest clock follows the host: the SysTick reload must give 100 Hz."""
    with QemuFirmware(qemu_image, icount=None) as fw:
        _ready(fw)
        t1, w1 = _u32(fw, b"T"), time.monotonic()
        time.sleep(1.0)
        t2, w2 = _u32(fw, b"T"), time.monotonic()
        _assert_timer_configured_for_100hz(t2 - t1, w2 - w1)


def _reset_report(fw) -> tuple[int, str]:
    fw.write(b"W")
    hdr = fw.read(2, timeout=5.0)
    assert len(hdr) == 2, hdr
    text = fw.read(hdr[1], timeout=5.0).decode()
    return hdr[0], text


def _symbol_range(elf: Path, name: str) -> tuple[int, int]:
    out = subprocess.run(["arm-none-eabi-nm", "-S", str(elf)], capture_output=True, text=True, check=True).stdout
    for line in out.splitlines():
        parts = line.split()
        if len(parts) == 4 and parts[3] == name:
            a = int(parts[0], 16) & ~1
            return a, a + int(parts[1], 16)
    raise AssertionError(f"{name} not in {elf}")


@pytest.mark.qemu
def test_qemu_fault_resets_and_reports_its_pc(qemu_image):
    """__builtin_trap (UDF) in the self-test's loop: the fault handler records it, resets; after the reboot the
    report names the faulting instruction (inside app_run), CFSR UNDEFINSTR and HFSR FORCED."""
    lo, hi = _symbol_range(qemu_image, "app_run")
    with QemuFirmware(qemu_image) as fw:
        _ready(fw)
        cause, text = _reset_report(fw)
        assert text.endswith(" #0"), text
        fw.write(b"F")
        _ready(fw)  # the banner again: it rebooted instead of stopping
        cause, text = _reset_report(fw)
        assert cause == RESET_FAULT, text
        m = re.fullmatch(r"fault pc=([0-9a-f]{8}) lr=([0-9a-f]{8}) cfsr=([0-9a-f]{8}) hfsr=([0-9a-f]{8}) #1", text)
        assert m, text
        assert lo <= int(m.group(1), 16) < hi, (text, hex(lo), hex(hi))
        assert int(m.group(3), 16) & (1 << 16), "CFSR.UNDEFINSTR"
        assert int(m.group(4), 16) & (1 << 30), "HFSR.FORCED"
        assert fw.returncode is None  # still running


@pytest.mark.qemu
def test_qemu_stalled_main_loop_is_reset_by_the_watchdog(qemu_image):
    """'S' spins forever with interrupts on: the SysTick stall detector (the main loop has not fed the watchdog
    for 50 ticks) resets the processor; the report after the reboot points into the spin loop. No icount: the
    500 ms are the host's."""
    lo, hi = _symbol_range(qemu_image, "app_run")
    with QemuFirmware(qemu_image, icount=None) as fw:
        _ready(fw)
        fw.write(b"S")
        t0 = time.monotonic()
        _ready(fw)
        waited = time.monotonic() - t0
        cause, text = _reset_report(fw)
        assert cause == RESET_STALL, text
        m = re.fullmatch(r"main loop stalled pc=([0-9a-f]{8}) lr=([0-9a-f]{8}) #1", text)
        assert m and lo <= int(m.group(1), 16) < hi, text
        assert waited > 0.3, f"reset after {waited:.2f} s: not the 0.5 s stall limit"


# ---------------------------------------------------------------- measurement (prints, never fails on speed)
@pytest.mark.native
@pytest.mark.qemu
# ---------------------------------------------------------------- outside clients (pyserial URLs, as the host uses)
def _pyserial_round_trip(url: str, board: int) -> None:
    """Open the link as the host does. pyserial discards pending input when it opens a port (so the banner
    may be gone) and QEMU drops bytes sent before USART1 is on: poll with 'B' until the firmware answers."""
    serial = pytest.importorskip("serial")
    port = serial.serial_for_url(url, timeout=0.1)
    try:
        deadline = time.monotonic() + 10.0
        seen = b""
        while bytes([board]) not in seen:
            assert time.monotonic() < deadline, f"no answer on {url}: {seen!r}"
            port.write(b"B")
            seen += port.read(8)
        # answers to earlier polls may still be on their way: the echo of "z" comes after all of them (the link
        # is in order), and everything before it must be board ids
        port.timeout = 10.0
        port.write(b"Ez")
        rest = port.read_until(b"z")
        assert rest.endswith(b"z") and set(rest[:-1]) <= {board}, rest
    finally:
        port.close()


@pytest.mark.native
@pytest.mark.parametrize("link", ["pty", "tcp"])
def test_native_outside_client(native_bin, link):
    with NativeFirmware(native_bin, link=link, connect=False) as fw:
        _pyserial_round_trip(fw.url, BOARD_POSIX)


@pytest.mark.qemu
def test_qemu_tcp_outside_client(qemu_image):
    with QemuFirmware(qemu_image, link="tcp", connect=False) as fw:
        assert fw.url.startswith("socket://127.0.0.1:")
        _pyserial_round_trip(fw.url, BOARD_STM32F405)


@pytest.mark.qemu
def test_qemu_tcp_link(qemu_image):
    with QemuFirmware(qemu_image, link="tcp") as fw:
        _ready(fw)
        _check_echo_all_bytes(fw)
        fw.write(b"Q\x03")
        assert fw.wait(10.0) == 3
