"""Real-time (FREE_RUN) tick jitter: the firmware ticks from its own 100 Hz timer and sends an ACT_CART per tick;
the host timestamps each arriving ACT_CART for --seconds and reports the interval statistics.

Deviation = |interval - 10 ms|: median, p99 and max, plus the mean rate. Measured at the host, so it includes
the link (pipe) and the Python reader's wake-up latency on top of the firmware's own timer jitter: an upper
bound of the firmware's jitter. The native port resynchronises after a stall > 1 s instead of bursting (README).
QEMU without -icount (guest time follows the host clock) is measured too; with icount sleep=off free-running
mode is not real time (virtual time runs ahead), so it is not measured.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common as C  # noqa: E402

M = C.M


def intervals(on: str, seconds: float) -> np.ndarray:
    fw = C.open_session(on, icount=None)
    stamps: list[float] = []
    try:
        fw.send(M.HilCartMsg(tick=1, x=0, xdot=0, theta=31000, omega=0))  # latest sensor frame (IDLE: one tick)
        fw.wait_for(M.ActCartMsg, keep=False)
        fw.set_mode(M.Mode.FREE_RUN, M.Policy.GREEDY)
        t_end = time.perf_counter() + seconds
        next_hb = 0.0
        while (now := time.perf_counter()) < t_end:
            if now >= next_hb:  # failsafe: the link must not look silent (50 ticks)
                fw.heartbeat(0)
                next_hb = now + 0.1
            if fw._pump(0.05):
                t = time.perf_counter()
                for m in fw.drain(M.ActCartMsg):
                    stamps.append(t)
            fw._queue.clear()
        fw.set_mode(M.Mode.IDLE)
    finally:
        fw.close()
    s = np.array(stamps[5:])  # skip the start
    return np.diff(s)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--on", nargs="*", default=["native", "qemu"])
    args = ap.parse_args(argv)
    results = []
    for on in args.on:
        iv = intervals(on, args.seconds)
        if len(iv) < 10:
            results.append(C.result("ACT_CART frames received in FREE_RUN", int(len(iv)), "frames", on))
            continue
        dev = np.abs(iv - 0.010) * 1e6
        tag = on if on == "native" else "qemu (no icount)"
        results += [
            C.result("FREE_RUN tick rate", round(1.0 / float(np.mean(iv)), 2), "Hz", tag, ticks=int(len(iv))),
            C.result("|interval - 10 ms| median", round(float(np.median(dev)), 1), "us", tag),
            C.result("|interval - 10 ms| p99", round(float(np.percentile(dev, 99)), 1), "us", tag),
            C.result("|interval - 10 ms| max", round(float(np.max(dev)), 1), "us", tag),
            C.result("interval median", round(float(np.median(iv)) * 1e3, 3), "ms", tag),
        ]
    C.print_results(results)
    p = C.write_result("jitter", results)
    print(f"wrote {p.relative_to(C.ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
