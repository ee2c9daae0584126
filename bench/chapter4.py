"""Chapter 4 (D3, the compound-function robot) through the native firmware in lockstep, the tracker and the
filter in the loop: wall time and real-time factor of the seed's schedule (750 goal + 750 obstacle episodes,
75 evaluation tours of the 5 goals), or with --fraction F of a schedule F times as long (the full schedule's
wall time extrapolated from it). Also the final tour's figures and the tracking errors. Measures, never fails
on time.

    .venv/bin/python bench/chapter4.py [--fraction 0.2] [--on native qemu]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from common import cartpole_rate, print_results, result, write_result

from mflc.cli import run_training

GOAL, OBSTACLE, TOURS = 750, 750, 75


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fraction", type=float, default=1.0, help="run this fraction of the seed's schedule")
    ap.add_argument("--on", nargs="*", default=["native"])
    a = ap.parse_args(argv)
    f = a.fraction
    sets = [f"schedule.goal_episodes={max(1, round(GOAL * f))}",
            f"schedule.obstacle_episodes={max(1, round(OBSTACLE * f))}",
            f"schedule.eval_tours={max(2, round(TOURS * f))}"]
    out: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        for on in a.on:
            t0 = time.perf_counter()
            s, _ = run_training("d3_compound_robot", on, out=Path(tmp) / on, progress=False, quiet=True, pin="auto",
                                overrides=sets)
            wall = time.perf_counter() - t0
            ref = cartpole_rate()  # the reference rate, in the same run, on the core the run was pinned to
            ticks_per_s = s["ticks"] / s["wall_time_s"]
            label = "seed's schedule" if f == 1.0 else f"{f:g} of the seed's schedule ({s['trials']} episodes)"
            out.append(result(f"chapter 4 {label}: wall time", wall, "s", on, episodes=s["trials"],
                              sim_time_s=s["sim_time_s"], ticks=s["ticks"]))
            out.append(result(f"chapter 4 {label}: simulated seconds per wall second",
                              s["sim_seconds_per_wall_second"], "x", on))
            out.append(result(f"chapter 4 {label}: ticks per second", ticks_per_s, "1/s", on))
            out.append(result("CartPole-v1 bare step rate (same run, same core)", ref, "1/s", "host"))
            out.append(result(f"chapter 4 {label}: ticks per second / CartPole-v1 steps per second",
                              ticks_per_s / ref, "ratio", on))
            if f != 1.0:
                out.append(result("chapter 4 seed's schedule: extrapolated wall time", wall / f, "s", on,
                                  extrapolated_from=s["trials"]))
            out.append(result(f"chapter 4 {label}: goals reached in the final tour", s["goals_reached"], "goals", on,
                              goals=s["goals"], collisions=s["collisions"], path_length_m=s["path_length_m"],
                              min_clearance_m=s["min_clearance_m"]))
            trk = s.get("tracking", {})
            out.append(result(f"chapter 4 {label}: position RMS of the raw tracker / the filter",
                              trk.get("filtered_rms_m"), "m", on, raw_rms_m=trk.get("raw_rms_m")))
    print_results(out)
    write_result("chapter4", out, ["lockstep, the trainer and the firmware on this machine; docs/BENCHMARKS.md"])


if __name__ == "__main__":
    main()
