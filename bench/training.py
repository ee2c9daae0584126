"""Training throughput of whole experiments through the firmware in lockstep, with the reference rate beside it.

Per experiment and firmware: wall time, trials per second, lockstep ticks per second and simulated seconds per
wall second of the full schedule (or, with --trials N, of N trials, with the full schedule's wall time
extrapolated), and Gymnasium CartPole-v1's bare step rate measured on the same core just before and after the
run (the median of both), so that the figures compare across days: ``ticks_per_s / cartpole_steps_per_s``.
Chapter 2 subject 1 takes about a minute natively and 6-8 minutes through QEMU on a 2-core machine; chapter 3.2
(27,550 simulated seconds) about 2 minutes natively. Measures, never fails on time.

    .venv/bin/python bench/training.py [--experiments d1_subject1_constructed d2_lean_rapid_position]
                                       [--on native inproc qemu] [--trials N]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

from common import cartpole_rate, print_results, result, write_result

from mflc import designs
from mflc.cli import run_training

DEFAULT = ["d1_subject1_constructed", "d2_lean_rapid_position"]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--experiments", nargs="*", default=DEFAULT)
    ap.add_argument("--trials", type=int, default=None,
                    help="run only N trials and extrapolate the full schedule (default: the full schedule)")
    ap.add_argument("--on", nargs="*", default=["native", "inproc", "qemu", "qemu-semihost"],
                    help="firmware: native (process on a pipe), inproc (the same application in this process), qemu "
                         "(the STM32F405 image), qemu-semihost (the QEMU test image on semihosting)")
    a = ap.parse_args(argv)
    out: list[dict] = []
    cpu = sorted(os.sched_getaffinity(0))[-1]
    with tempfile.TemporaryDirectory() as tmp:
        for exp in a.experiments:
            schedule = designs.load(designs.find_experiment(exp)).total_trials()
            for on in a.on:
                ref0 = cartpole_rate(cpu=cpu)
                t0 = time.perf_counter()
                s, _ = run_training(exp, on, trials=a.trials, out=Path(tmp) / f"{exp}-{on}", progress=False,
                                    quiet=True, pin=str(cpu))
                wall = time.perf_counter() - t0
                ref = statistics.median([ref0, cartpole_rate(cpu=cpu)])
                tps = s["ticks"] / s["wall_time_s"]
                full = a.trials is None or (schedule is not None and s["trials"] >= schedule)
                label = f"{exp} full schedule ({s['trials']} trials)" if full else f"{exp} {s['trials']} trials"
                out.append(result(f"{label}: wall time", wall, "s", on, trials=s["trials"]))
                out.append(result(f"{label}: trials per second", s["trials"] / s["wall_time_s"], "1/s", on))
                out.append(result(f"{label}: simulated seconds per wall second", s["sim_seconds_per_wall_second"],
                                  "x", on))
                out.append(result(f"{label}: lockstep ticks per second", tps, "1/s", on))
                out.append(result(f"{label}: Gymnasium CartPole-v1 bare steps per second, same core", ref, "1/s", on))
                out.append(result(f"{label}: ticks per second / CartPole-v1 steps per second", tps / ref, "ratio", on))
                if not full and schedule:
                    out.append(result(f"{exp} full schedule ({schedule} trials): extrapolated wall time",
                                      schedule * s["wall_time_s"] / s["trials"], "s", on,
                                      extrapolated_from=s["trials"]))
    print_results(out)
    write_result("training", out, ["lockstep, the trainer and the firmware pinned to one core; the reference rate "
                                   "measured on that core before and after each run; see docs/BENCHMARKS.md"])


if __name__ == "__main__":
    main()
