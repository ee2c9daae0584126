"""The MAVLink coding of one drone lockstep tick, alone, beside the reference rate (issue 17's speed goal).

Per lockstep tick the drone rig (hil_sim.bridge.DroneRig, the in-process MAVLink path) packs SET_ATTITUDE_TARGET
and decodes it for the vehicle, and the vehicle packs ATTITUDE and LOCAL_POSITION_NED, which the bridge parses:
four pymavlink codings of three frames. This times those calls on the rig's own objects (a drone rig of
chapter 3.3's experiment on the in-process firmware) and divides: the tick rate that MAVLink coding alone
would allow, as a ratio to Gymnasium CartPole-v1's bare step rate on the same core. A tick that also runs
the firmware, the vehicle, the plant and the trainer is slower than that ceiling. Measures, never fails on time.

    .venv/bin/python bench/mavlink_tick.py [--n 20000]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

from common import cartpole_rate, print_results, result, write_result

from mflc import designs
from mflc.link.client import open_firmware
from mflc.rig import rig_factory

EXP = "d2_drone_obstacles"


def _per_call_us(f, n: int, repeats: int = 5) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            f()
        times.append((time.perf_counter() - t0) / n * 1e6)
    return float(statistics.median(times))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000, help="calls per timing (5 timings, the median)")
    a = ap.parse_args(argv)
    cpu = sorted(os.sched_getaffinity(0))[-1]
    os.sched_setaffinity(0, {cpu})
    d = designs.load(designs.find_experiment(EXP))
    with open_firmware("inproc") as fw:
        rig = rig_factory(d.rig_kind).open(fw, d.rig_spec(), seed=d.seed)
        try:
            rig.reset(seed=d.seed)
            sat = rig.attitude_target(None)  # the message as the bridge builds it (its set-point logic not timed)
            frames = rig.vehicle.telemetry_frames()
            parts = {
                "SET_ATTITUDE_TARGET packed (bridge) and decoded (vehicle)": lambda: rig._through_wire(sat),
                "ATTITUDE + LOCAL_POSITION_NED built and packed (vehicle)": rig.vehicle.telemetry_frames,
                "ATTITUDE + LOCAL_POSITION_NED parsed (bridge)": lambda: rig._dec.parse_buffer(bytearray(frames)),
            }
            ref0 = cartpole_rate(cpu=cpu)
            us = {k: _per_call_us(f, a.n) for k, f in parts.items()}
            ref = statistics.median([ref0, cartpole_rate(cpu=cpu)])
        finally:
            close = getattr(rig, "close", None)
            if close is not None:
                close()
    tick_us = sum(us.values())
    out = [result(f"{k}: per tick", v, "us", "pymavlink") for k, v in us.items()]
    out += [
        result("MAVLink coding per drone lockstep tick", tick_us, "us", "pymavlink"),
        result("Gymnasium CartPole-v1 bare step, same core", 1e6 / ref, "us", "reference"),
        result("ticks/s ceiling from MAVLink coding alone / CartPole-v1 steps/s (issue 17 goal: 0.2)",
               (1e6 / tick_us) / ref, "ratio", "pymavlink"),
    ]
    print_results(out)
    write_result("mavlink_tick", out, notes=[
        "the ceiling counts only pymavlink's coding of the tick's three frames: firmware, vehicle, plant, "
        "sensor model and trainer come on top"])


if __name__ == "__main__":
    main()
