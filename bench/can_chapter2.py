"""Chapter 2 (P8M8, the experiment file's full schedule) over CAN against serial: the native firmware through
python-can's slcan interface on a pty (``can:slcan:native``) must learn the serial run's table bit for bit.
Writes bench/results/can_chapter2.json with both runs' table CRCs, trials, ticks and wall times.
--qemu adds the STM32 SLCAN image in QEMU (``can:slcan:qemu``) on --qemu-trials trials.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common as C  # noqa: E402
import numpy as np  # noqa: E402
from mflc.cli import run_training  # noqa: E402


def _run(conn: str, out: Path, trials: int | None) -> tuple[dict, np.ndarray, float]:
    t0 = time.perf_counter()
    s, r = run_training("d1_subject2_p8m8", conn, trials=trials, out=out, progress=False, quiet=True)
    return s, np.load(r / "firmware_table.npy"), time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=None, help="cut the schedule (default: the file's full one)")
    ap.add_argument("--qemu", action="store_true")
    ap.add_argument("--qemu-trials", type=int, default=8)
    args = ap.parse_args(argv)
    results = []
    with tempfile.TemporaryDirectory(prefix="mflc-can-ch2-") as d:
        runs = [("native", "serial (native pipe)", args.trials), ("can:slcan:native", "CAN (SLCAN on a pty, native)",
                                                                   args.trials)]
        if args.qemu:
            runs += [("native", "serial (native pipe), QEMU's schedule", args.qemu_trials),
                     ("can:slcan:qemu", "CAN (SLCAN, STM32 image in QEMU)", args.qemu_trials)]
        ref: dict[int | None, np.ndarray] = {}
        for i, (conn, on, trials) in enumerate(runs):
            s, table, wall = _run(conn, Path(d) / str(i), trials)
            if conn == "native":
                ref[trials] = table
            same = bool(np.array_equal(ref[trials], table))
            results.append(C.result("P8M8 learned table CRC-32", s["firmware_table_crc32"], "crc32", on,
                                    identical_to_serial=same, trials=s["trials"], ticks=s["ticks"],
                                    success_rate_greedy=s.get("success_rate_greedy"), wall_s=round(wall, 1),
                                    link=s.get("link")))
            C.print_results(results[-1:])
    p = C.write_result("can_chapter2", results)
    print(f"wrote {p.relative_to(C.ROOT)}")
    return 0 if all(r["identical_to_serial"] for r in results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
