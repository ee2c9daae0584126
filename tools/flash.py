#!/usr/bin/env python3
"""Build the firmware image for a board and flash it: one command per board, --dry-run prints it.

    tools/flash.py feather_f405                    # build, then flash with the board's default method (DFU)
    tools/flash.py generic_f405 --method openocd   # ST-Link through OpenOCD instead of st-flash
    tools/flash.py netduinoplus2                   # "flash" the QEMU board = run the image in QEMU
    tools/flash.py feather_f405 --dry-run          # the exact commands, none run
    tools/flash.py --list                          # boards and their methods

Steps: configure and build build/stm32-<board> (build/stm32 for netduinoplus2, the default) with CMake (-DMFLC_BOARD=<board>; the image is mflc_fw.elf
with .bin and .hex beside it), then one of
    stlink   st-flash --reset write <image>.bin 0x08000000                    (Debian: stlink-tools)
    openocd  openocd -f interface/stlink.cfg -f target/stm32f4x.cfg -c "program <image>.elf verify reset exit"
    dfu      dfu-util -a 0 -d 0483:df11 -s 0x08000000:leave -D <image>.bin    (Debian: dfu-util; BOOT0 high + reset first)
    qemu     qemu-system-arm -M netduinoplus2 ... -kernel <image>.elf, the link on a TCP port (--port)
Commands run from the repository root, and are printed relative to it. A missing tool is an error naming
its Debian package. The board's methods and default come from firmware/boards/<board>.toml.
"""

from __future__ import annotations

import argparse
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
import boardgen  # noqa: E402

FLASH_ADDR = "0x08000000"
DFU_ID = "0483:df11"  # the STM32 system bootloader in DFU mode
PACKAGES = {"st-flash": "stlink-tools", "openocd": "openocd", "dfu-util": "dfu-util",
            "qemu-system-arm": "qemu-system-arm", "cmake": "cmake", "arm-none-eabi-gcc": "gcc-arm-none-eabi"}


class FlashError(RuntimeError):
    """A request the tool cannot carry out (unknown board or method, missing tool, failed step)."""


DEFAULT_BOARD = "netduinoplus2"  # firmware/CMakeLists.txt's MFLC_BOARD default: tools/build.sh builds it in build/stm32


def build_dir(board: str) -> Path:
    """Where the board's image is built (relative to the repository root): build/stm32 for the default board
    (as tools/build.sh builds it), build/stm32-<board> for the others."""
    return Path("build") / ("stm32" if board == DEFAULT_BOARD else f"stm32-{board}")


def build_commands(b: boardgen.Board, out: Path, baud: int | None, designs: str | None) -> list[list[str]]:
    cfg = ["cmake", "-S", "firmware", "-B", str(out)]
    if shutil.which("ninja"):
        cfg += ["-G", "Ninja"]
    cfg += ["-DCMAKE_TOOLCHAIN_FILE=firmware/cmake/arm-none-eabi.cmake", "-DMFLC_PORT=stm32f405",
            f"-DMFLC_BOARD={b.name}"]
    if baud is not None:
        cfg.append(f"-DMFLC_UART_BAUD={baud}")
    if designs:
        cfg.append(f"-DMFLC_DESIGNS={designs}")
    return [cfg, ["cmake", "--build", str(out), "--target", "mflc_fw", "mflc_selftest"]]


def flash_command(b: boardgen.Board, method: str, elf: Path, port: int) -> list[str]:
    bin_ = elf.with_suffix(".bin")
    if method == "stlink":
        return ["st-flash", "--reset", "write", str(bin_), FLASH_ADDR]
    if method == "openocd":
        return ["openocd", "-f", "interface/stlink.cfg", "-f", "target/stm32f4x.cfg",
                "-c", f"program {elf} verify reset exit"]
    if method == "dfu":
        return ["dfu-util", "-a", "0", "-d", DFU_ID, "-s", f"{FLASH_ADDR}:leave", "-D", str(bin_)]
    if method == "qemu":
        return ["qemu-system-arm", "-M", "netduinoplus2", "-nographic", "-monitor", "none", "-kernel", str(elf),
                "-chardev", f"socket,id=s0,host=127.0.0.1,port={port},server=on,wait=on,nodelay=on",
                "-serial", "chardev:s0", "-semihosting-config", "enable=on,target=native"]
    raise FlashError(f"unknown method {method!r}")


def plan(board: str, method: str | None = None, *, image: str = "fw", baud: int | None = None,
         designs: str | None = None, build: bool = True, port: int = 4000) -> list[list[str]]:
    """The commands, in order, that build and flash `board` (what --dry-run prints)."""
    try:
        b = boardgen.with_baud(boardgen.load(boardgen.board_path(board)), baud)
    except boardgen.BoardError as e:
        raise FlashError(str(e)) from e
    method = method or b.flash_methods[0]
    if method not in b.flash_methods:
        raise FlashError(f"board {b.name} is flashed with {', '.join(b.flash_methods)}, not {method!r}")
    out = build_dir(b.name)
    elf = out / ("mflc_fw.elf" if image == "fw" else "mflc_selftest.elf")
    cmds = build_commands(b, out, baud, designs) if build else []
    return cmds + [flash_command(b, method, elf, port)]


def show(cmd: list[str]) -> str:
    return shlex.join(cmd)


def run(cmds: list[list[str]]) -> None:
    for cmd in cmds:
        exe = cmd[0]
        if shutil.which(exe) is None:
            pkg = PACKAGES.get(exe, exe)
            raise FlashError(f"{exe} not found: install it (Debian: sudo apt-get install {pkg}), "
                             f"or use another --method")
        print(f"flash: {show(cmd)}", flush=True)
        rc = subprocess.run(cmd, cwd=ROOT).returncode
        if rc != 0:
            raise FlashError(f"{exe} failed with status {rc}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("board", nargs="?", help="board name (firmware/boards/<name>.toml) or board file")
    ap.add_argument("--method", choices=boardgen.FLASH_METHODS, help="default: the board's first")
    ap.add_argument("--image", choices=("fw", "selftest"), default="fw", help="the application (default) or the port self-test")
    ap.add_argument("--baud", type=int, help="link baud rate instead of the board file's")
    ap.add_argument("--designs", help="designs to build in, e.g. 'D1' or 'D1;D3' (default all)")
    ap.add_argument("--port", type=int, default=4000, help="qemu: TCP port of the link (default 4000)")
    ap.add_argument("--no-build", action="store_true", help="flash what is built")
    ap.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    ap.add_argument("--list", action="store_true", help="list the boards and their flashing methods")
    args = ap.parse_args(argv)
    if args.list:
        for b in boardgen.all_boards():
            print(f"{b.name:<16} {b.title:<40} {', '.join(b.flash_methods)}")
        return 0
    if not args.board:
        ap.error("name a board (tools/flash.py --list)")
    try:
        cmds = plan(args.board, args.method, image=args.image, baud=args.baud, designs=args.designs,
                    build=not args.no_build, port=args.port)
        if args.dry_run:
            for cmd in cmds:
                print(show(cmd))
            return 0
        run(cmds)
    except FlashError as e:
        print(f"flash: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
