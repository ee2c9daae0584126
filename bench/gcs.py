"""MAVLink ground-station monitoring (mflc.gcs): what it costs the training. Chapter 2 subject 2 P8M8 (the full
3000 s schedule) through the native firmware, alternately without a monitor and with one that publishes to a
pymavlink ground station reading every message (udpin, in this process) and to a port nobody listens on. Figures:
training speed (simulated seconds per wall second) with monitoring on as a share of off, the same for CPU time
(host + firmware, which the machine's load moves less than wall time), the messages the ground station received,
and whether both learned the same table. Measures, never fails on time.

    .venv/bin/python bench/gcs.py [--runs 3] [--experiment d1_subject2_p8m8]
"""

from __future__ import annotations

import argparse
import os
import resource
import socket
import tempfile
import threading
from pathlib import Path

import numpy as np

from common import print_results, result, write_result

from mflc.cli import run_training
from mflc.gcs import MavlinkMonitor

try:  # the reference rate of speed figures (bench/common.py), where this checkout has it
    from common import cartpole_rate  # type: ignore[attr-defined]
except ImportError:  # pragma: no cover - older common.py
    cartpole_rate = None


def _cpu() -> float:
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Listener:
    """A ground station that reads and decodes everything (pymavlink), in a thread."""

    def __init__(self, port: int) -> None:
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
        self.count = 0
        self.stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop:
            if self.conn.recv_match(blocking=True, timeout=0.1) is not None:
                self.count += 1

    def close(self) -> None:
        self.stop = True
        self.thread.join(timeout=2)
        self.conn.close()


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="pairs of runs (off, on), alternating")
    ap.add_argument("--experiment", default="d1_subject2_p8m8")
    a = ap.parse_args(argv)
    speed: dict[str, list[float]] = {"off": [], "on": []}
    cpu: dict[str, list[float]] = {"off": [], "on": []}
    crcs: dict[str, set[int]] = {"off": set(), "on": set()}
    received = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(a.runs):
            for kind in ("off", "on"):
                listener, cbs = None, []
                if kind == "on":
                    port = _port()
                    listener = _Listener(port)
                    cbs = [MavlinkMonitor([f"udpout:127.0.0.1:{port}", f"udpout:127.0.0.1:{_port()}"])]
                c0 = _cpu()
                try:
                    s, _ = run_training(a.experiment, "native", out=Path(tmp) / f"{kind}{i}", progress=False,
                                        quiet=True, pin="auto", callbacks=cbs)
                finally:
                    for c in cbs:
                        c.close()
                    if listener is not None:
                        listener.close()
                        received.append(listener.count)
                cpu[kind].append(s["sim_time_s"] / (_cpu() - c0))
                speed[kind].append(s["sim_seconds_per_wall_second"])
                crcs[kind].add(s["firmware_table_crc32"])
                print(f"run {i} monitoring {kind}: {speed[kind][-1]:.0f}x real time, {cpu[kind][-1]:.0f} simulated s "
                      f"per CPU s, table 0x{s['firmware_table_crc32']:08X}", flush=True)
    med = {k: float(np.median(v)) for k, v in speed.items()}
    cmed = {k: float(np.median(v)) for k, v in cpu.items()}
    out = [
        result(f"{a.experiment}: training speed, monitoring off", med["off"], "x real time", "native",
               runs=speed["off"]),
        result(f"{a.experiment}: training speed, monitoring on", med["on"], "x real time", "native", runs=speed["on"]),
        result("training speed with monitoring on / off (wall clock, median of runs)", med["on"] / med["off"], "ratio",
               "native", target=">= 0.9"),
        result("simulated seconds per CPU second (host + firmware) with monitoring on / off", cmed["on"] / cmed["off"],
               "ratio", "native", runs_off=cpu["off"], runs_on=cpu["on"]),
        result("MAVLink messages the ground station received per run", float(np.median(received)), "messages",
               "native", runs=received),
        result("the same table with monitoring on and off", crcs["on"] == crcs["off"] and len(crcs["on"]) == 1,
               "bool", "native", crcs=sorted(crcs["on"] | crcs["off"])),
    ]
    if cartpole_rate is not None:
        try:
            out.append(result("reference: Gymnasium CartPole-v1 steps per second", cartpole_rate(), "1/s", "host"))
        except ImportError:
            pass
    print_results(out)
    write_result("gcs", out, ["lockstep, trainer and firmware pinned to one CPU as `mflc train` does; the monitor's "
                              "thread shares that CPU; machine load recorded; docs/GCS.md"])


if __name__ == "__main__":
    main()
