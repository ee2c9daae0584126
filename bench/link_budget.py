"""Link budget: bytes per control tick in each direction, per design, against the line capacity per baud rate.

The workloads of bench/insn_per_tick.py (each EXPERIENCE answered by a Q_UPDATE, a HEARTBEAT every 20 ticks,
TELEMETRY every 100) run in lockstep through the native firmware, and every byte on the wire is counted: the
mean per tick and the heaviest single tick, host -> firmware and firmware -> host. The counts are
deterministic (the same frames give the same bytes). Capacity of an 8N1 UART: baud / 10 bytes per second,
baud / 1000 per 10 ms tick. A direction whose heaviest tick needs more than one tick of line time makes the
next tick's frames wait; the mean above capacity can never be carried.

    .venv/bin/python bench/link_budget.py [--ticks 2000]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common as C  # noqa: E402
from insn_per_tick import WORKLOADS  # noqa: E402

BAUDS = (115200, 230400, 460800, 921600)
DEFAULT_BAUD = 115200  # the board files' default (firmware/boards/*.toml)


class Counting:
    """Wraps a transport and counts the bytes written and read, per tick."""

    def __init__(self, t) -> None:
        self.t = t
        self.out = self.inn = 0

    def __getattr__(self, name):
        return getattr(self.t, name)

    def write(self, data: bytes) -> None:
        self.out += len(data)
        self.t.write(data)

    def read(self, timeout: float) -> bytes:
        data = self.t.read(timeout)
        self.inn += len(data)
        return data


def measure(workload: str, n_ticks: int) -> dict:
    design, renew, _ = WORKLOADS[workload]
    fw = C.open_session("native")
    try:
        C.configure(fw, design, renew=renew)
        counter = Counting(fw.t)
        fw.t = counter
        frames = C.sensor_frames(design, n_ticks)
        act = getattr(C.M, C.SENSOR[design][1])
        to_fw, from_fw = [], []
        for k, f in enumerate(frames):
            o0, i0 = counter.out, counter.inn
            C.run_ticks(fw, [f], act, heartbeat_every=0, design=design)
            if k % 20 == 0:  # the heartbeat of run_ticks' schedule, and its reply
                fw.heartbeat(k)
                fw.wait_for(C.M.HeartbeatMsg, what="HEARTBEAT", keep=False)
            to_fw.append(counter.out - o0)
            from_fw.append(counter.inn - i0)
        return {"to_fw_mean": sum(to_fw) / n_ticks, "to_fw_max": max(to_fw),
                "from_fw_mean": sum(from_fw) / n_ticks, "from_fw_max": max(from_fw)}
    finally:
        fw.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ticks", type=int, default=2000)
    args = ap.parse_args(argv)
    results = []
    print(f"{'workload':<12} {'host->fw B/tick':>16} {'fw->host B/tick':>16}   " +
          "  ".join(f"{b // 1000}k: load, worst ms" for b in BAUDS))
    for w in WORKLOADS:
        m = measure(w, args.ticks)
        row = f"{w:<12} {m['to_fw_mean']:7.1f} (max {m['to_fw_max']:3d}) {m['from_fw_mean']:7.1f} (max {m['from_fw_max']:3d})"
        for baud in BAUDS:
            cap = baud / 1000  # bytes per 10 ms tick
            load = max(m["to_fw_mean"], m["from_fw_mean"]) / cap
            worst_ms = max(m["to_fw_max"], m["from_fw_max"]) * 10 / (baud / 1000)
            row += f"   {load:6.1%} {worst_ms:5.2f}"
            results.append(C.result(f"{w} link load at {baud} baud (busier direction, mean)", round(load, 4), "fraction",
                                    "native", workload=w, baud=baud, capacity_bytes_per_tick=cap,
                                    worst_tick_ms=round(worst_ms, 2), **{k: round(v, 2) for k, v in m.items()}))
        print(row)
    p = C.write_result("link_budget", results)
    print(f"wrote {p.relative_to(C.ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
