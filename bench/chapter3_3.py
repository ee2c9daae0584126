"""Chapter 3.3 training throughput: the drone among obstacles (D2 drone) through the native firmware and the
built-in MAVLink vehicle in lockstep (MAVLink 2 frames in-process). Figures: wall time, simulated seconds per wall
second (goal 200x) and ticks per second of the run, beside this machine's CartPole-v1 step rate measured in the
same process (the issue's alternative goal: 0.2 of it); with --episodes N per target only N learning episodes
(and the full schedule's wall time extrapolated). Measures, never fails on time.

    .venv/bin/python bench/chapter3_3.py [--episodes N] [--targets K] [--seed S] [--firmware native|inproc]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from common import print_results, result, write_result

from mflc.cli import run_training

EXP = "d2_drone_obstacles"


def cartpole_steps_per_s(seconds: float = 2.0) -> float | None:
    """gymnasium CartPole-v1 single-environment steps per second (alternating actions, resets at episode ends);
    None when gymnasium is not installed (pip install gymnasium)."""
    try:
        import gymnasium as gym
    except ImportError:
        return None

    env = gym.make("CartPole-v1")
    env.reset(seed=0)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for _ in range(1000):
            _, _, term, trunc, _ = env.step(n & 1)
            n += 1
            if term or trunc:
                env.reset()
    return n / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=None, help="learning episodes per target (default: the file's)")
    ap.add_argument("--targets", type=int, default=6, help="run the first K targets (default 6)")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--firmware", default="native", help="native (a process, the default) or inproc")
    a = ap.parse_args(argv)
    sets = [] if a.episodes is None else [f"schedule.episodes_per_target={a.episodes}"]
    out: list[dict] = []
    ref0 = cartpole_steps_per_s()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        from mflc import designs

        d = designs.load(designs.find_experiment(EXP), overrides=sets)
        s, _ = run_training(EXP, a.firmware, trials=a.targets * d.per_target, seed=a.seed, out=Path(tmp) / "run",
                            progress=False, quiet=True, pin="auto", overrides=sets)
        wall = time.perf_counter() - t0
    ref1 = cartpole_steps_per_s()
    ref = None if ref0 is None or ref1 is None else (ref0 + ref1) / 2  # before and after the run, the same core
    ticks_per_s = s["ticks"] / s["wall_time_s"]
    label = f"{s['trials']} episodes ({a.targets} targets)"
    out.append(result(f"drone {label}: wall time", wall, "s", a.firmware, episodes=s["trials"],
                      reached=s["reached"], collisions=s["collisions"], out_of_range=s["out_of_range"], seed=s["seed"],
                      sparse_peak=max((v["peak_records"] for v in (s.get("sparse_fill") or {}).values()), default=None)))
    out.append(result(f"drone {label}: simulated seconds per wall second", s["sim_seconds_per_wall_second"], "x",
                      a.firmware))
    out.append(result(f"drone {label}: ticks per second", ticks_per_s, "1/s", a.firmware))
    out.append(result("CartPole-v1 steps per second (same process, mean of before and after)", ref, "1/s", "host",
                      before=ref0, after=ref1))
    out.append(result("drone ticks per second / CartPole-v1 steps per second",
                      None if ref is None else ticks_per_s / ref, "ratio", a.firmware))
    full = 6 * d.cfg.episodes_per_target if a.episodes is not None else None
    if full is not None:
        per_ep = s["wall_time_s"] / max(1, s["trials"])
        out.append(result(f"drone full schedule extrapolated (episodes of this run's mean length)",
                          per_ep * 6 * (designs.load(designs.find_experiment(EXP)).per_target), "s", a.firmware))
    print_results(out)
    write_result("chapter3_3", out, [f"lockstep, {a.firmware} firmware, built-in MAVLink vehicle in-process; see docs/BENCHMARKS.md"])


if __name__ == "__main__":
    main()
