"""Training throughput: chapter 2 subject 1 (constructed knowledge) through the native firmware and through the
STM32F405 image in QEMU, in lockstep. Figures: wall time, episodes per second and simulated seconds per wall
second of the full 2,300-episode schedule on each target (about 1 minute native, 6-8 minutes through QEMU on
a 2-core machine), or, with --episodes N, of a run of N episodes plus the full schedule's wall time
extrapolated from it. Measures, never fails on time.

    .venv/bin/python bench/training.py [--episodes N] [--on native qemu]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from common import print_results, result, write_result

from mflc.cli import run_training

SCHEDULE = 2300


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=None,
                    help="run only N episodes and extrapolate the full schedule (default: the full schedule)")
    ap.add_argument("--on", nargs="*", default=["native", "qemu"])
    a = ap.parse_args(argv)
    out: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        for on in a.on:
            n, full = a.episodes, a.episodes is None
            t0 = time.perf_counter()
            s, _ = run_training("d1_subject1_constructed", on, trials=n, out=Path(tmp) / f"{on}-{n}",
                                progress=False, quiet=True, pin="auto")
            wall = time.perf_counter() - t0
            eps = s["trials"] / s["wall_time_s"]
            label = f"full schedule ({SCHEDULE} episodes)" if full else f"{s['trials']} episodes"
            out.append(result(f"subject 1 {label}: wall time", wall, "s", on, episodes=s["trials"]))
            out.append(result(f"subject 1 {label}: episodes per second", eps, "1/s", on))
            out.append(result(f"subject 1 {label}: simulated seconds per wall second",
                              s["sim_seconds_per_wall_second"], "x", on))
            if not full:
                out.append(result(f"subject 1 full schedule ({SCHEDULE} episodes): extrapolated wall time",
                                  SCHEDULE / eps, "s", on, extrapolated_from=s["trials"]))
    print_results(out)
    write_result("training", out, ["lockstep, the trainer and the firmware on this machine; see docs/BENCHMARKS.md"])


if __name__ == "__main__":
    main()
