"""tools/flash.py and tools/boardgen.py: one command per board, its dry run, and board files that are checked.

The dry run of every board prints the build (CMake with the board) and the exact flash command of each of
its methods; the QEMU board's printed command is run and answers the handshake; bad boards, methods and
baud rates are refused with the reason. Board files name what the STM32F405 has (pins of the chosen USART,
crystal range, DMA only where the hardware has it), and the generated header carries the register facts.
"""

from __future__ import annotations

import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import ROOT, build_dir, need
from netutil import free_port

sys.path.insert(0, str(ROOT / "tools"))
import boardgen  # noqa: E402
import flash  # noqa: E402

FLASH = [sys.executable, str(ROOT / "tools" / "flash.py")]
EXPECTED = {  # method -> the flash command for the image at <elf> (.bin beside it)
    "stlink": "st-flash --reset write {bin} 0x08000000",
    "openocd": "openocd -f interface/stlink.cfg -f target/stm32f4x.cfg -c 'program {elf} verify reset exit'",
    "dfu": "dfu-util -a 0 -d 0483:df11 -s 0x08000000:leave -D {bin}",
}


def _dry(*args: str) -> list[str]:
    out = subprocess.run([*FLASH, *args, "--dry-run"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip().splitlines()


@pytest.mark.parametrize("board", [b.name for b in boardgen.all_boards()])
def test_dry_run_of_every_board_and_method(board):
    b = boardgen.load(boardgen.board_path(board))
    out_dir = "build/stm32" if board == "netduinoplus2" else f"build/stm32-{board}"
    elf, bin_ = f"{out_dir}/mflc_fw.elf", f"{out_dir}/mflc_fw.bin"
    for method in b.flash_methods:
        lines = _dry(board, "--method", method)
        assert len(lines) == 3, lines
        configure, build, flash_cmd = (shlex.split(x) for x in lines)
        assert configure[:5] == ["cmake", "-S", "firmware", "-B", out_dir]
        assert f"-DMFLC_BOARD={board}" in configure and "-DMFLC_PORT=stm32f405" in configure
        assert "-DCMAKE_TOOLCHAIN_FILE=firmware/cmake/arm-none-eabi.cmake" in configure
        assert build[:4] == ["cmake", "--build", out_dir, "--target"] and "mflc_fw" in build
        if method == "qemu":
            assert flash_cmd[:3] == ["qemu-system-arm", "-M", "netduinoplus2"]
            assert flash_cmd[flash_cmd.index("-kernel") + 1] == elf
            assert "port=4000" in flash_cmd[flash_cmd.index("-chardev") + 1]
        else:
            assert lines[2] == EXPECTED[method].format(elf=elf, bin=bin_), lines[2]
    # the default method is the board file's first
    assert _dry(board)[-1] == _dry(board, "--method", b.flash_methods[0])[-1]


def test_options_reach_the_build():
    configure = shlex.split(_dry("generic_f405", "--baud", "921600", "--designs", "D1;D3")[0])
    assert "-DMFLC_UART_BAUD=921600" in configure and "-DMFLC_DESIGNS=D1;D3" in configure
    only = _dry("feather_f405", "--no-build", "--image", "selftest")
    assert only == [EXPECTED["dfu"].format(bin="build/stm32-feather_f405/mflc_selftest.bin", elf="")]


@pytest.mark.parametrize("args,why", [
    (["nosuch"], "no board file"),
    (["feather_f405", "--method", "qemu"], "is flashed with dfu, stlink, openocd"),
    (["generic_f405", "--baud", "12345"], "baud 12345"),
])
def test_bad_requests_are_refused_with_the_reason(args, why):
    out = subprocess.run([*FLASH, *args, "--dry-run"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.returncode == 2 and why in out.stderr, out.stderr


def test_missing_tool_names_its_debian_package(monkeypatch):
    monkeypatch.setattr(shutil, "which", lambda exe: None)
    with pytest.raises(flash.FlashError, match=r"st-flash not found.*apt-get install stlink-tools"):
        flash.run(flash.plan("generic_f405", "stlink", build=False))


@pytest.mark.qemu
def test_qemu_board_command_runs_the_image():
    """The printed command of the QEMU board, run as printed (on a free port): the image answers HELLO."""
    need(build_dir("stm32") / "mflc_fw.elf", "STM32F405 image")
    if shutil.which("qemu-system-arm") is None:
        pytest.skip("qemu-system-arm not installed")
    port = free_port("tcp")
    cmd = shlex.split(_dry("netduinoplus2", "--no-build", "--port", str(port))[0])
    proc = subprocess.Popen(cmd, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        from mflc.link.client import FirmwareClient
        from mflc.link.transport import open_transport

        deadline = time.monotonic() + 10
        while True:
            try:
                t = open_transport(f"socket://127.0.0.1:{port}")
                break
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        fw = FirmwareClient(t, timeout=10)
        try:
            info = fw.hello(timeout=15)
            assert info.board == "STM32F405"
        finally:
            fw.close()
    finally:
        proc.terminate()
        proc.wait(5)


# ------------------------------------------------------------------------------------------ board files

def _board_file(tmp_path: Path, **changes) -> Path:
    """feather_f405.toml with `key=value` lines replaced (key as it appears in the file)."""
    text = (boardgen.BOARDS_DIR / "feather_f405.toml").read_text()
    for key, value in changes.items():
        lines = text.splitlines()
        hits = [i for i, ln in enumerate(lines) if ln.split("=")[0].strip() == key]
        assert hits, key
        lines[hits[0]] = f"{key} = {value}"
        text = "\n".join(lines) + "\n"
    p = tmp_path / "myboard.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("key,value,why", [
    ("tx", '"PA9"', "PA9 is not a TX pin of USART3"),
    ("rx", '"PB7"', "PB7 is not an RX pin of USART3"),
    ("usart", "4", "USART4 is not supported"),
    ("hse_hz", "32000000", "outside the F405's 4-26 MHz"),
    ("hse_hz", "12500000", "whole number of MHz"),
    ("baud", "100000", "link.baud"),
    ("mcu", '"STM32F103C8"', "for the STM32F405"),
    ("pin", '"PB10"', "is also link.tx"),
    ("methods", '["usb-stick"]', "flash.methods"),
])
def test_board_files_are_checked(tmp_path, key, value, why):
    with pytest.raises(boardgen.BoardError, match=why.replace("(", r"\(").replace(")", r"\)")):
        boardgen.load(_board_file(tmp_path, **{key: value}))


def test_emulated_board_cannot_claim_dma(tmp_path):
    text = (boardgen.BOARDS_DIR / "netduinoplus2.toml").read_text().replace("dma = false", "dma = true")
    p = tmp_path / "qemu2.toml"
    p.write_text(text)
    with pytest.raises(boardgen.BoardError, match="QEMU models neither DMA"):
        boardgen.load(p)


def test_generated_header_carries_the_register_facts():
    """RM0090: USART3 0x40004800 on APB1 (RCC bit 18, IRQ 39), RX DMA1 stream 1 channel 4 (IRQ 12), TX DMA1
    stream 3 channel 4 (IRQ 14); USART1 0x40011000 on APB2 (bit 4, IRQ 37)."""
    h = boardgen.header(boardgen.load(boardgen.board_path("feather_f405")))
    for line in ("#define MFLC_LINK_BASE 0x40004800u", "#define MFLC_LINK_IRQN 39u", "#define MFLC_LINK_APB 1",
                 "#define MFLC_LINK_RCC_BIT 18u", "#define MFLC_LINK_DMA_RX_STREAM 1u", "#define MFLC_LINK_DMA_RX_CHANNEL 4u",
                 "#define MFLC_LINK_DMA_RX_IRQN 12u", "#define MFLC_LINK_DMA_TX_STREAM 3u", "#define MFLC_LINK_DMA_TX_IRQN 14u",
                 "#define MFLC_LINK_TX_PORT 1u", "#define MFLC_LINK_TX_PIN 10u", "#define MFLC_BOARD_HSE_HZ 12000000u",
                 "#define MFLC_LED_PORT 2u", "#define MFLC_LED_PIN 1u"):
        assert line in h, line
    g = boardgen.header(boardgen.load(boardgen.board_path("netduinoplus2")))
    assert "#define MFLC_LINK_BASE 0x40011000u" in g and "#define MFLC_LINK_IRQN 37u" in g
    assert "#define MFLC_LINK_DMA 0" in g and "MFLC_LED_PORT" not in g and "#define MFLC_BOARD_EMULATED 1" in g


def test_cmake_refuses_a_bad_board(tmp_path):
    if shutil.which("arm-none-eabi-gcc") is None or shutil.which("cmake") is None:
        pytest.skip("cross toolchain not installed")
    bad = _board_file(tmp_path, tx='"PA2"')
    out = subprocess.run(["cmake", "-S", str(ROOT / "firmware"), "-B", str(tmp_path / "b"),
                          f"-DCMAKE_TOOLCHAIN_FILE={ROOT / 'firmware/cmake/arm-none-eabi.cmake'}",
                          "-DMFLC_PORT=stm32f405", f"-DMFLC_BOARD={bad}"], capture_output=True, text=True, timeout=120)
    assert out.returncode != 0 and "PA2 is not a TX pin of USART3" in out.stdout + out.stderr


def test_platformio_pre_script_writes_the_board_header(tmp_path):
    """firmware/boards/pio_board.py run with a stand-in for PlatformIO's SCons environment (PlatformIO's
    ststm32 platform cannot be fetched offline): the environment's board file becomes mflc_board.h in the
    build directory, which is put on the include path, and the per-byte link sources get -O2."""

    class Node:
        def __init__(self, path):
            self.path = path

        def get_path(self):
            return self.path

    class Env(dict):
        def __init__(self, options):
            super().__init__(CCFLAGS=["-Os"], CPPPATH=[])
            self.options, self.middleware = options, []

        def subst(self, s):
            return {"$PROJECT_DIR": str(ROOT / "firmware"), "$BUILD_DIR": str(tmp_path)}[s]

        def GetProjectOption(self, name, default=None):  # noqa: N802 - PlatformIO's name
            return self.options.get(name, default)

        def Append(self, **kw):  # noqa: N802
            for k, v in kw.items():
                self[k] = self.get(k, []) + v

        def AddBuildMiddleware(self, fn):  # noqa: N802
            self.middleware.append(fn)

        def Object(self, node, CCFLAGS):  # noqa: N802, N803
            return ("object", node.get_path(), CCFLAGS)

    env = Env({"custom_mflc_board": "feather_f405", "custom_mflc_baud": "230400"})
    script = ROOT / "firmware" / "boards" / "pio_board.py"
    exec(compile(script.read_text(), str(script), "exec"), {"Import": lambda name: None, "env": env})
    header = (tmp_path / "generated" / "mflc_board.h").read_text()
    assert "#define MFLC_LINK_USART 3" in header and "#define MFLC_LINK_BAUD 230400u" in header
    assert env["CPPPATH"] == [str(tmp_path / "generated")]
    (fast,) = env.middleware
    assert fast(env, Node("firmware/port/stm32f405/link_usart.c"))[2] == ["-Os", "-O2"]
    assert fast(env, Node("firmware/core/proto/frame.c"))[2] == ["-Os", "-O2"]
    # as the CMake build: start-up code and the message codec stay -Os
    for once in ("firmware/core/control_d1.c", "firmware/port/stm32f405/startup.c", "firmware/core/proto/mflc_msgs.c"):
        plain = Node(once)
        assert fast(env, plain) is plain
    with pytest.raises(SystemExit, match="custom_mflc_board"):
        exec(compile(script.read_text(), str(script), "exec"), {"Import": lambda name: None, "env": Env({})})
