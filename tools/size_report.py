#!/usr/bin/env python3
"""Size report: the STM32F405 images (arm-none-eabi-size) against the 32 KiB flash budget of the default image,
and every seed experiment's Q-tables double-buffered against the image's table slots (firmware/app/app.h:
APP_SLOT_BYTES, APP_MAX_TABLES) and the F405's 128 KB SRAM.

    .venv/bin/python tools/size_report.py [--elf build/stm32/mflc_fw.elf] [--json bench/results/size.json]

The default image is the QEMU board's (build/stm32); the real boards' images (build/stm32-<board>, built by
tools/build.sh) are listed beside it. Flash = .text + .rodata + .data initialisers (what is programmed).

Table bytes: dense = n_states * n_actions * 2 (int16 entries); sparse = records * record size, where a
record is state:u16 (u32 beyond 65,536 states) | q[n_actions]:i16 (firmware/core/qtable.h), and the record budget
of a slot is APP_SLOT_BYTES / record size. Double-buffered = two slots per table (active + staging).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SRAM_BYTES = 128 * 1024
FLASH_BYTES = 1024 * 1024
FLASH_BUDGET = 32 * 1024  # issue 15: the default image in 32 KiB (small parts, room for the bootloader-less boards)


@dataclass(frozen=True)
class Table:
    name: str
    n_states: int
    n_actions: int
    kind: str = "dense"  # or "sparse"

    @property
    def record_bytes(self) -> int:
        return (2 if self.n_states <= 0x10000 else 4) + 2 * self.n_actions  # mflc.protocol.sparse.stride

    @property
    def dense_bytes(self) -> int:
        return 2 * self.n_states * self.n_actions


# Every experiment of the seed (SPEC.md, "The three designs"): its tables and their shapes.
EXPERIMENTS: dict[str, list[Table]] = {
    "D1 swing-up (ch. 2, all subjects)": [Table("Q(x, omega; dx)", 11 * 15, 9)],
    "D2 lean (ch. 3.2)": [Table("Q_accel(theta_T; V_out)", 41, 6), Table("Q_decel(theta_T; V_out)", 41, 6)],
    "D2 drone (ch. 3.3)": [Table("Q_roll(x, y, vx, vy; theta_T)", 11 ** 4, 11, "sparse"),
                           Table("Q_pitch(x, y, vx, vy; theta_T)", 11 ** 4, 11, "sparse"),
                           Table("Q_yaw(x, y, vx, vy; theta_T)", 11 ** 4, 11, "sparse")],
    "D3 robot (ch. 4)": [Table("Q1(dG; rotation x travel)", 11, 15), Table("Q2(dO; rotation x travel)", 9, 15)],
}


def app_limits(app_h: Path) -> tuple[int, int]:
    text = app_h.read_text()
    slot = int(re.search(r"#define\s+APP_SLOT_BYTES\s+(\d+)u?", text).group(1))
    ntab = int(re.search(r"#define\s+APP_MAX_TABLES\s+(\d+)u?", text).group(1))
    return slot, ntab


def image_size(elf: Path) -> dict | None:
    if not elf.exists() or shutil.which("arm-none-eabi-size") is None:
        return None
    out = subprocess.run(["arm-none-eabi-size", "-A", str(elf)], capture_output=True, text=True, check=True).stdout
    sec = {}
    for line in out.splitlines():
        parts = line.split()
        if len(parts) >= 3 and parts[0].startswith(".") and parts[1].isdigit():
            sec[parts[0]] = (int(parts[1]), int(parts[2]))
    sram = sum(s for n, (s, a) in sec.items() if 0x20000000 <= a < 0x20000000 + SRAM_BYTES * 2)
    flash = sum(s for n, (s, a) in sec.items() if 0x08000000 <= a < 0x08000000 + FLASH_BYTES)
    # .data is loaded from flash as well
    flash += sec.get(".data", (0, 0))[0]
    berkeley = subprocess.run(["arm-none-eabi-size", str(elf)], capture_output=True, text=True).stdout.strip()
    return {"flash_bytes": flash, "sram_bytes": sram, "sections": {n: s for n, (s, _) in sec.items()},
            "arm-none-eabi-size": berkeley}


def report(slot: int, ntab: int) -> list[dict]:
    rows = []
    for exp, tables in EXPERIMENTS.items():
        need = 0
        fits = len(tables) <= ntab
        details = []
        for t in tables:
            if t.kind == "dense":
                b = t.dense_bytes
                ok = b <= slot
                details.append({"table": t.name, "kind": "dense", "states": t.n_states, "actions": t.n_actions,
                                "bytes": b, "double_buffered_bytes": 2 * b, "fits_slot": ok})
            else:
                cap = slot // t.record_bytes
                b = cap * t.record_bytes
                ok = cap >= 1
                details.append({"table": t.name, "kind": "sparse", "states": t.n_states, "actions": t.n_actions,
                                "record_bytes": t.record_bytes, "records_per_slot": cap,
                                "state_coverage": cap / t.n_states, "bytes": b, "double_buffered_bytes": 2 * b,
                                "dense_would_need_double_buffered": 2 * t.dense_bytes, "fits_slot": ok})
            need += 2 * b
            fits = fits and ok
        rows.append({"experiment": exp, "tables": details, "double_buffered_bytes": need,
                     "slot_capacity_bytes": 2 * slot * ntab, "fraction_of_sram": need / SRAM_BYTES, "fits": fits})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--elf", type=Path, default=ROOT / "build" / "stm32" / "mflc_fw.elf")
    ap.add_argument("--json", type=Path, default=ROOT / "bench" / "results" / "size.json")
    args = ap.parse_args(argv)
    slot, ntab = app_limits(ROOT / "firmware" / "app" / "app.h")
    img = image_size(args.elf)
    rows = report(slot, ntab)

    boards = {}
    for d in sorted((ROOT / "build").glob("stm32-*")):
        if not (ROOT / "firmware" / "boards" / f"{d.name.removeprefix('stm32-')}.toml").exists():
            continue
        b = image_size(d / "mflc_fw.elf")
        if b:
            boards[d.name.removeprefix("stm32-")] = b
    if img:
        print(img["arm-none-eabi-size"])
        print(f"image: flash {img['flash_bytes']:,} B of {FLASH_BYTES:,} ({img['flash_bytes'] / FLASH_BYTES:.1%}; budget "
              f"{FLASH_BUDGET:,} B: {'within' if img['flash_bytes'] <= FLASH_BUDGET else 'OVER'}), "
              f"SRAM {img['sram_bytes']:,} B of {SRAM_BYTES:,} ({img['sram_bytes'] / SRAM_BYTES:.1%}; table slots "
              f"{2 * slot * ntab:,} B included)")
        for name, b in boards.items():
            print(f"  board {name:<14} flash {b['flash_bytes']:,} B, SRAM {b['sram_bytes']:,} B")
    else:
        print("image: not built (or arm-none-eabi-size missing): tables only")
    print(f"slots: {ntab} tables x 2 x {slot:,} B = {2 * slot * ntab:,} B; F405 SRAM {SRAM_BYTES:,} B\n")
    print(f"{'experiment':<34} {'table':<32} {'kind':<6} {'shape':>12} {'bytes':>8} {'x2':>8} {'slot':>7} fits")
    for r in rows:
        for t in r["tables"]:
            shape = f"{t['states']}x{t['actions']}"
            extra = ""
            if t["kind"] == "sparse":
                extra = (f"  ({t['records_per_slot']} records of {t['record_bytes']} B = "
                         f"{t['state_coverage']:.1%} of the states; dense x2 would be "
                         f"{t['dense_would_need_double_buffered']:,} B)")
            print(f"{r['experiment']:<34} {t['table']:<32} {t['kind']:<6} {shape:>12} {t['bytes']:>8,} "
                  f"{t['double_buffered_bytes']:>8,} {slot:>7,} {'yes' if t['fits_slot'] else 'NO'}{extra}")
        print(f"{'':<34} {'total double-buffered':<32} {'':<6} {'':>12} {'':>8} {r['double_buffered_bytes']:>8,} "
              f"{'':>7} {'yes' if r['fits'] else 'NO'} ({r['fraction_of_sram']:.1%} of SRAM)")
    doc = {"benchmark": "size", "machine": {"python": sys.version.split()[0]},
           "results": [{"what": f"{r['experiment']}: tables double-buffered", "value": r["double_buffered_bytes"],
                        "unit": "B", "on": "stm32f405", "fits": r["fits"], "tables": r["tables"]} for r in rows],
           "slot_bytes": slot, "max_tables": ntab, "sram_bytes": SRAM_BYTES, "image": img,
           "timestamp": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")}
    if img:
        doc["results"].insert(0, {"what": "image SRAM (.data + .bss + stack)", "value": img["sram_bytes"], "unit": "B",
                                  "on": "stm32f405"})
        doc["results"].insert(0, {"what": "image flash (.text + .rodata + .data)", "value": img["flash_bytes"],
                                  "unit": "B", "on": "stm32f405", "budget": FLASH_BUDGET,
                                  "within_budget": img["flash_bytes"] <= FLASH_BUDGET})
        for name, b in boards.items():
            doc["results"].append({"what": f"{name} image flash", "value": b["flash_bytes"], "unit": "B",
                                   "on": f"stm32f405 {name}", "sram_bytes": b["sram_bytes"]})
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"\nwrote {args.json.relative_to(ROOT) if args.json.is_relative_to(ROOT) else args.json}")
    return 0 if all(r["fits"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
