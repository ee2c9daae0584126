#!/usr/bin/env python3
"""Board files (firmware/boards/<name>.toml) -> mflc_board.h for the STM32F405 port, with validation.

    python3 tools/boardgen.py firmware/boards/feather_f405.toml --out build/x/mflc_board.h
    python3 tools/boardgen.py --list                 # the boards and what each one names

A board file names what differs between STM32F405 boards: the link USART and its pins, the crystal, the
CAN pins, the LED, and how the board is flashed (firmware/boards/README.md). Everything the port needs
that follows from those names (register base, interrupt numbers, DMA streams and channels, clock-enable
bits, alternate function) is looked up here from RM0090 and the STM32F405 datasheet, so a board file
cannot ask for a pin that is not that USART's, or a USART without a DMA mapping. The CMake build runs
this at configure time and again when the board file changes; PlatformIO runs it from
firmware/boards/pio_board.py. Only the Python standard library is used (Python >= 3.11 for tomllib).
"""

from __future__ import annotations

import argparse
import re
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BOARDS_DIR = ROOT / "firmware" / "boards"

# ---- RM0090 / DS8626 facts used below ---------------------------------------------------------------
# USARTs the port drives: base, bus (1 = APB1, 2 = APB2), RCC enable bit on that bus, IRQ, alternate
# function, TX and RX pins, DMA (controller, stream, channel) for RX and TX (RM0090 tables 42 and 43).
USARTS = {
    1: dict(base=0x40011000, apb=2, rcc_bit=4, irq=37, af=7, tx=("PA9", "PB6"), rx=("PA10", "PB7"),
            dma_rx=(2, 2, 4), dma_tx=(2, 7, 4)),
    2: dict(base=0x40004400, apb=1, rcc_bit=17, irq=38, af=7, tx=("PA2", "PD5"), rx=("PA3", "PD6"),
            dma_rx=(1, 5, 4), dma_tx=(1, 6, 4)),
    3: dict(base=0x40004800, apb=1, rcc_bit=18, irq=39, af=7, tx=("PB10", "PC10", "PD8"),
            rx=("PB11", "PC11", "PD9"), dma_rx=(1, 1, 4), dma_tx=(1, 3, 4)),
    6: dict(base=0x40011400, apb=2, rcc_bit=5, irq=71, af=8, tx=("PC6", "PG14"), rx=("PC7", "PG9"),
            dma_rx=(2, 1, 5), dma_tx=(2, 6, 5)),
}
# bxCAN pins (alternate function 9)
CAN_PINS = {1: dict(tx=("PA12", "PB9", "PD1"), rx=("PA11", "PB8", "PD0")), 2: dict(tx=("PB6", "PB13"), rx=("PB5", "PB12"))}
DMA_BASE = {1: 0x40026000, 2: 0x40026400}
DMA_RCC_BIT = {1: 21, 2: 22}  # RCC_AHB1ENR
# NVIC numbers of the DMA streams
DMA_IRQ = {1: [11, 12, 13, 14, 15, 16, 17, 47], 2: [56, 57, 58, 59, 60, 68, 69, 70]}
GPIO_PORTS = "ABCDEFGHI"      # GPIOx at 0x40020000 + 0x400 * index, RCC_AHB1ENR bit = index
FLASH_METHODS = ("stlink", "openocd", "dfu", "qemu")
HSE_RANGE = (4_000_000, 26_000_000)  # DS8626: 4-26 MHz crystal
BAUDS = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600)


class BoardError(ValueError):
    """A board file that names something the STM32F405 (or this port) does not have."""


@dataclass(frozen=True)
class Pin:
    port: int  # 0 = A
    num: int

    @classmethod
    def parse(cls, s: str, what: str) -> "Pin":
        m = re.fullmatch(r"P([A-I])(\d{1,2})", s)
        if not m or int(m.group(2)) > 15:
            raise BoardError(f"{what}: {s!r} is not a pin name like PA9")
        return cls(GPIO_PORTS.index(m.group(1)), int(m.group(2)))

    def __str__(self) -> str:
        return f"P{GPIO_PORTS[self.port]}{self.num}"


@dataclass(frozen=True)
class Board:
    name: str
    title: str
    hse_hz: int
    emulated: bool
    usart: int
    tx: Pin
    rx: Pin
    baud: int
    dma: bool
    can_tx: Pin | None
    can_rx: Pin | None
    led: Pin | None
    led_active_high: bool
    flash_methods: tuple[str, ...]
    pio_env: str
    path: Path

    @property
    def usart_info(self) -> dict:
        return USARTS[self.usart]


def _get(d: dict, key: str, typ, what: str, default=None):
    if key not in d:
        if default is None:
            raise BoardError(f"{what}: missing `{key}`")
        return default
    v = d[key]
    if typ is int and isinstance(v, bool) or not isinstance(v, typ):
        raise BoardError(f"{what}.{key}: expected {typ.__name__}, got {v!r}")
    return v


def load(path: str | Path) -> Board:
    """Reads and validates one board file; raises BoardError naming the field that is wrong."""
    path = Path(path)
    if not path.exists():
        known = ", ".join(sorted(p.stem for p in BOARDS_DIR.glob("*.toml")))
        shown = path.resolve().relative_to(ROOT) if path.resolve().is_relative_to(ROOT) else path
        raise BoardError(f"no board file {shown} (boards: {known})")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise BoardError(f"{path.name}: {e}") from e
    name = path.stem
    if not re.fullmatch(r"[a-z0-9_]+", name):
        raise BoardError(f"{path.name}: board names are lower-case letters, digits and _")
    known_top = {"title", "mcu", "hse_hz", "emulated", "link", "can", "led", "flash"}
    for k in raw:
        if k not in known_top:
            raise BoardError(f"{name}: unknown key `{k}` (known: {', '.join(sorted(known_top))})")
    mcu = _get(raw, "mcu", str, name)
    if not mcu.startswith("STM32F405"):
        raise BoardError(f"{name}.mcu: this port is for the STM32F405, not {mcu}")
    hse = _get(raw, "hse_hz", int, name)
    if hse and not HSE_RANGE[0] <= hse <= HSE_RANGE[1]:
        raise BoardError(f"{name}.hse_hz: {hse} Hz is outside the F405's 4-26 MHz crystal range")
    if hse and hse % 1_000_000:
        raise BoardError(f"{name}.hse_hz: the PLL set-up needs a whole number of MHz (PLLM = MHz), got {hse}")
    link = _get(raw, "link", dict, name)
    usart = _get(link, "usart", int, f"{name}.link")
    if usart not in USARTS:
        raise BoardError(f"{name}.link.usart: USART{usart} is not supported (use {', '.join(map(str, USARTS))})")
    info = USARTS[usart]
    tx = Pin.parse(_get(link, "tx", str, f"{name}.link"), f"{name}.link.tx")
    rx = Pin.parse(_get(link, "rx", str, f"{name}.link"), f"{name}.link.rx")
    if str(tx) not in info["tx"]:
        raise BoardError(f"{name}.link.tx: {tx} is not a TX pin of USART{usart} (that is {' or '.join(info['tx'])})")
    if str(rx) not in info["rx"]:
        raise BoardError(f"{name}.link.rx: {rx} is not an RX pin of USART{usart} (that is {' or '.join(info['rx'])})")
    baud = _get(link, "baud", int, f"{name}.link")
    if baud not in BAUDS:
        raise BoardError(f"{name}.link.baud: {baud} (use one of {', '.join(map(str, BAUDS))})")
    dma = _get(link, "dma", bool, f"{name}.link")
    can = raw.get("can", {})
    can_tx = can_rx = None
    if can:
        can_tx = Pin.parse(_get(can, "tx", str, f"{name}.can"), f"{name}.can.tx")
        can_rx = Pin.parse(_get(can, "rx", str, f"{name}.can"), f"{name}.can.rx")
        if not any(str(can_tx) in p["tx"] and str(can_rx) in p["rx"] for p in CAN_PINS.values()):
            raise BoardError(f"{name}.can: {can_tx}/{can_rx} are not the TX/RX pins of CAN1 or CAN2")
    led_t = raw.get("led", {})
    led_pin = _get(led_t, "pin", str, f"{name}.led", "") if led_t else ""
    led = Pin.parse(led_pin, f"{name}.led.pin") if led_pin else None
    active = _get(led_t, "active", str, f"{name}.led", "high") if led_t else "high"
    if active not in ("high", "low"):
        raise BoardError(f"{name}.led.active: 'high' or 'low', not {active!r}")
    for p, what in ((tx, "link.tx"), (rx, "link.rx"), (can_tx, "can.tx"), (can_rx, "can.rx")):
        if led is not None and p == led:
            raise BoardError(f"{name}.led.pin: {led} is also {what}")
    fl = _get(raw, "flash", dict, name)
    methods = tuple(_get(fl, "methods", list, f"{name}.flash"))
    if not methods or any(m not in FLASH_METHODS for m in methods):
        raise BoardError(f"{name}.flash.methods: a non-empty list of {', '.join(FLASH_METHODS)}")
    emulated = _get(raw, "emulated", bool, name, False)
    if ("qemu" in methods) != emulated:
        raise BoardError(f"{name}: the 'qemu' flash method and `emulated = true` go together")
    if emulated and (dma or hse):
        raise BoardError(f"{name}: QEMU models neither DMA nor the HSE: an emulated board has dma = false, hse_hz = 0")
    return Board(name=name, title=_get(raw, "title", str, name), hse_hz=hse, emulated=emulated, usart=usart,
                 tx=tx, rx=rx, baud=baud, dma=dma, can_tx=can_tx, can_rx=can_rx, led=led,
                 led_active_high=active == "high", flash_methods=methods,
                 pio_env=_get(fl, "pio_env", str, f"{name}.flash"), path=path)


def board_path(name_or_path: str) -> Path:
    """A board name (firmware/boards/<name>.toml) or a path to a board file."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or "/" in name_or_path:
        return p
    return BOARDS_DIR / f"{name_or_path}.toml"


def all_boards() -> list[Board]:
    return [load(p) for p in sorted(BOARDS_DIR.glob("*.toml"))]


def with_baud(b: Board, baud: int | None) -> Board:
    """The board with another link baud rate (the build's MFLC_UART_BAUD), validated like the file's."""
    if baud is None or baud == b.baud:
        return b
    if baud not in BAUDS:
        raise BoardError(f"baud {baud}: use one of {', '.join(map(str, BAUDS))}")
    from dataclasses import replace
    return replace(b, baud=baud)


def header(b: Board) -> str:
    """The C header of a board: names and the register facts that follow from them."""
    u = b.usart_info
    lines = [
        f"/* mflc_board.h - board {b.name}: {b.title}. */",
        f"/* GENERATED by tools/boardgen.py from firmware/boards/{b.name}.toml - do not edit by hand. */",
        "#ifndef MFLC_BOARD_H",
        "#define MFLC_BOARD_H",
        "",
        f'#define MFLC_BOARD_NAME "{b.name}"',
        f"#define MFLC_BOARD_HSE_HZ {b.hse_hz}u          /* 0: no crystal, PLL from the 16 MHz HSI */",
        f"#define MFLC_BOARD_EMULATED {int(b.emulated)}          /* 1: QEMU (absent RCC accepted) */",
        "",
        f"/* link: USART{b.usart} {b.tx} TX / {b.rx} RX, AF{u['af']}, {b.baud} baud 8N1 */",
        f"#define MFLC_LINK_USART {b.usart}",
        f"#define MFLC_LINK_BASE 0x{u['base']:08X}u",
        f"#define MFLC_LINK_IRQN {u['irq']}u",
        f"#define MFLC_LINK_APB {u['apb']}                /* PCLK{u['apb']} */",
        f"#define MFLC_LINK_RCC_BIT {u['rcc_bit']}u          /* RCC_APB{u['apb']}ENR */",
        f"#define MFLC_LINK_AF {u['af']}u",
        f"#define MFLC_LINK_TX_PORT {b.tx.port}u            /* {b.tx} */",
        f"#define MFLC_LINK_TX_PIN {b.tx.num}u",
        f"#define MFLC_LINK_RX_PORT {b.rx.port}u            /* {b.rx} */",
        f"#define MFLC_LINK_RX_PIN {b.rx.num}u",
        f"#define MFLC_LINK_BAUD {b.baud}u",
        f"#define MFLC_LINK_DMA {int(b.dma)}",
    ]
    if b.dma:
        (rc, rs, rch), (tc, ts, tch) = u["dma_rx"], u["dma_tx"]
        if rc != tc:
            raise BoardError(f"USART{b.usart}: RX and TX DMA on different controllers")
        lines += [
            f"#define MFLC_LINK_DMA_BASE 0x{DMA_BASE[rc]:08X}u   /* DMA{rc} */",
            f"#define MFLC_LINK_DMA_RCC_BIT {DMA_RCC_BIT[rc]}u     /* RCC_AHB1ENR DMA{rc}EN */",
            f"#define MFLC_LINK_DMA_RX_STREAM {rs}u",
            f"#define MFLC_LINK_DMA_RX_CHANNEL {rch}u",
            f"#define MFLC_LINK_DMA_RX_IRQN {DMA_IRQ[rc][rs]}u",
            f"#define MFLC_LINK_DMA_TX_STREAM {ts}u",
            f"#define MFLC_LINK_DMA_TX_CHANNEL {tch}u",
            f"#define MFLC_LINK_DMA_TX_IRQN {DMA_IRQ[tc][ts]}u",
        ]
    lines.append("")
    if b.led is not None:
        lines += [f"#define MFLC_LED_PORT {b.led.port}u                /* {b.led} */",
                  f"#define MFLC_LED_PIN {b.led.num}u",
                  f"#define MFLC_LED_ACTIVE_HIGH {int(b.led_active_high)}"]
    else:
        lines.append("/* no LED */")
    if b.can_tx is not None:
        unit = next(n for n, p in CAN_PINS.items() if str(b.can_tx) in p["tx"] and str(b.can_rx) in p["rx"])
        lines += ["", f"/* CAN{unit} pins for an external transceiver (the CAN image, port/stm32f405/bxcan.c, drives CAN1) */",
                  f"#define MFLC_CAN_UNIT {unit}",
                  f"#define MFLC_CAN_TX_PORT {b.can_tx.port}u  /* {b.can_tx} */",
                  f"#define MFLC_CAN_TX_PIN {b.can_tx.num}u",
                  f"#define MFLC_CAN_RX_PORT {b.can_rx.port}u  /* {b.can_rx} */",
                  f"#define MFLC_CAN_RX_PIN {b.can_rx.num}u"]
    lines += ["", "#endif /* MFLC_BOARD_H */", ""]
    return "\n".join(lines)


def write_if_changed(path: Path, text: str) -> bool:
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists() and path.read_text() == text:
        return False
    path.write_text(text)
    return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("board", nargs="?", help="board name (firmware/boards/<name>.toml) or board file")
    ap.add_argument("--out", type=Path, help="write mflc_board.h here (default: print it)")
    ap.add_argument("--baud", type=int, help="link baud rate instead of the board file's")
    ap.add_argument("--list", action="store_true", help="list the boards")
    args = ap.parse_args(argv)
    try:
        if args.list:
            for b in all_boards():
                led = str(b.led) if b.led else "none"
                hse = f"{b.hse_hz // 1_000_000} MHz crystal" if b.hse_hz else "HSI"
                print(f"{b.name:<16} {b.title:<40} USART{b.usart} {b.tx}/{b.rx} {'DMA' if b.dma else 'IRQ'}  "
                      f"{hse}  LED {led}  flash: {', '.join(b.flash_methods)}")
            return 0
        if not args.board:
            ap.error("a board (or --list)")
        b = with_baud(load(board_path(args.board)), args.baud)
        text = header(b)
    except BoardError as e:
        print(f"boardgen: {e}", file=sys.stderr)
        return 2
    if args.out:
        write_if_changed(args.out, text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
