"""Training throughput: chapter 2 subject 1 (constructed knowledge) through the firmware in lockstep, natively (the
firmware process on a pipe), in process (``inproc``: the same application as a library, no process switch per
tick) and through the STM32F405 image in QEMU. Figures per target: wall time, episodes and lockstep ticks per
second, simulated seconds per wall second, and the ticks per second as a ratio to Gymnasium's CartPole-v1 bare
step rate measured in the same process just before and after (bench/common.py: the machine's speed varies 2-3x,
the ratio much less). Full 2,300-episode schedule, or ``--episodes N`` and the full schedule extrapolated.
Measures, never fails on time.

    taskset -c 0 .venv/bin/python bench/training.py [--episodes N] [--on native inproc qemu] [--repeat R]

Under taskset the trainer, the firmware process and the reference share one CPU (``--pin auto`` picks the only
allowed one). With --repeat R each target runs R times and the medians are reported.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import tempfile
import time
from pathlib import Path

from common import cartpole_rate, print_results, result, write_result

from mflc.cli import run_training

SCHEDULE = 2300


def _cpu() -> float:
    """CPU seconds of this process and of its waited-for children (the firmware process, once closed)."""
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=None,
                    help="run only N episodes and extrapolate the full schedule (default: the full schedule)")
    ap.add_argument("--on", nargs="*", default=["native", "inproc", "qemu"])
    ap.add_argument("--repeat", type=int, default=1, help="runs per target; medians reported")
    a = ap.parse_args(argv)
    out: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        for on in a.on:
            n, full = a.episodes, a.episodes is None
            walls, tps, sims, eps, ratios, refs = [], [], [], [], [], []
            cpu_tps, cpu_refs, cpu_ratios = [], [], []
            for r in range(a.repeat):
                ref0 = cartpole_rate()
                cpu_refs.append(cartpole_rate(cpu=True))
                c0 = _cpu()
                t0 = time.perf_counter()
                s, _ = run_training("d1_subject1_constructed", on, trials=n, out=Path(tmp) / f"{on}-{n}-{r}",
                                    progress=False, quiet=True, pin="auto", figures=False)
                wall = time.perf_counter() - t0
                cpu_tps.append(s["ticks"] / (_cpu() - c0))  # the trainer's CPU time and the firmware process's
                cpu_ratios.append(cpu_tps[-1] / cpu_refs[-1])
                ref = statistics.median([ref0, cartpole_rate()])
                walls.append(wall)
                eps.append(s["trials"] / s["wall_time_s"])
                tps.append(s["ticks"] / s["wall_time_s"])
                sims.append(s["sim_seconds_per_wall_second"])
                refs.append(ref)
                ratios.append(tps[-1] / ref)
                print(f"  {on} run {r + 1}: {tps[-1]:,.0f} ticks/s, CartPole-v1 {ref:,.0f} steps/s, "
                      f"ratio {ratios[-1]:.3f}, {sims[-1]:.0f}x real time; per CPU second: {cpu_tps[-1]:,.0f} ticks, "
                      f"CartPole-v1 {cpu_refs[-1]:,.0f} steps, ratio {cpu_ratios[-1]:.3f}", flush=True)
            med = statistics.median
            label = f"full schedule ({SCHEDULE} episodes)" if full else f"{s['trials']} episodes"
            extra = {"runs": a.repeat, "episodes": s["trials"], "ticks": s["ticks"]}
            out.append(result(f"subject 1 {label}: wall time", med(walls), "s", on, **extra))
            out.append(result(f"subject 1 {label}: episodes per second", med(eps), "1/s", on))
            out.append(result(f"subject 1 {label}: lockstep ticks per second", med(tps), "1/s", on))
            out.append(result("CartPole-v1 bare step rate (reference, same process)", med(refs), "1/s", on))
            out.append(result("lockstep ticks per second / CartPole-v1 steps per second", med(ratios), "ratio", on,
                              all_runs=ratios))
            out.append(result(f"subject 1 {label}: simulated seconds per wall second", med(sims), "x", on))
            out.append(result("lockstep ticks per CPU second (trainer + firmware process)", med(cpu_tps), "1/s", on))
            out.append(result("CartPole-v1 bare steps per CPU second (reference)", med(cpu_refs), "1/s", on))
            out.append(result("ticks per CPU second / CartPole-v1 steps per CPU second", med(cpu_ratios), "ratio", on,
                              all_runs=cpu_ratios))
            if not full:
                out.append(result(f"subject 1 full schedule ({SCHEDULE} episodes): extrapolated wall time",
                                  SCHEDULE / med(eps), "s", on, extrapolated_from=s["trials"]))
    print_results(out)
    write_result("training", out, ["lockstep, the trainer and the firmware on this machine; see docs/BENCHMARKS.md",
                                   "ratio = lockstep ticks/s over CartPole-v1's bare step rate in the same process"])


if __name__ == "__main__":
    main()
