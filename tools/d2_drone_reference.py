#!/usr/bin/env python3
"""The D2 drone experiment on the host-side dense float reference (mflc.learning.d2_drone.run_reference): no
firmware, the same rules, recognition, timing and draws, on the rig's exact plant. For the robustness figures over
seeds and targets (figures, not tests):

    .venv/bin/python tools/d2_drone_reference.py [--exp FILE] [--seeds 1-5] [--targets 1-6] [--episodes N] [--settle N] [--probe N] [--json OUT]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

from mflc import designs
from mflc.learning.d2_drone import run_reference
from mflc.rig import rig_factory


def _span(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--exp", default="d2_drone_obstacles")
    ap.add_argument("--seeds", default=None, help="seeds, e.g. 1-5 (default: the file's)")
    ap.add_argument("--targets", default=None, help="targets by number, e.g. 1-6 (default: all)")
    ap.add_argument("--episodes", type=int, default=None, help="learning episodes per target (default: the file's)")
    ap.add_argument("--settle", type=int, default=None, help="schedule.settle_episodes (default: the file's)")
    ap.add_argument("--probe", type=int, default=None, help="schedule.probe_every (default: the file's)")
    ap.add_argument("--json", default=None, help="write every result here")
    a = ap.parse_args(argv)
    d = designs.load(designs.find_experiment(a.exp))
    cfg = d.cfg if a.settle is None else dataclasses.replace(d.cfg, settle_episodes=a.settle)
    cfg = cfg if a.probe is None else dataclasses.replace(cfg, probe_every=a.probe)
    seeds = _span(a.seeds) if a.seeds else [cfg.seed]
    targets = [t - 1 for t in _span(a.targets)] if a.targets else list(range(len(cfg.targets)))
    plant = rig_factory("drone").plant(d.rig_spec(), seed=0)
    out = []
    for seed in seeds:
        row = []
        for t in targets:
            t0 = time.perf_counter()
            q, recs = run_reference(cfg, plant, t, seed, first_trial=t * d.per_target, episodes=a.episodes)
            ev = recs[-1]
            learn = [r for r in recs if r["learning"]]
            settled = len(learn) < (cfg.episodes_per_target if a.episodes is None else a.episodes)
            res = {
                "seed": seed,
                "target": t + 1,
                "greedy": ev,
                "learning_reached": sum(r["reached"] for r in learn),
                "learning_collisions": sum(r["collision"] for r in learn),
                "learning_episodes": len(learn),
                "settled": settled,
                "learning_out_of_range": sum(r["out_of_range"] for r in learn),
                "wall_s": time.perf_counter() - t0,
                # the sparse records the firmware would hold at the end (rows that differ from the default)
                "records": max(int((q[i] != cfg.initial_q).any(axis=1).sum()) for i in range(3)),
            }
            out.append(res)
            row.append(ev["held"] and not ev["collision"] and not ev["out_of_range"])
            print(
                f"seed {seed} T{t + 1}: greedy {'held' if row[-1] else 'FAILED'} (time {ev['time_s']}, final "
                f"{ev['final_error_m']:.2f} m, collision {ev['collision']}, range {ev['out_of_range']}); learning: "
                f"{res['learning_reached']} reached, {res['learning_collisions']} collisions, "
                f"{res['learning_out_of_range']} out of range in {len(learn)} episodes{' (settled)' if settled else ''}; {res['records']} records; "
                f"{res['wall_s']:.0f} s",
                flush=True,
            )
        print(f"seed {seed}: {sum(row)}/{len(row)} targets held", flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
