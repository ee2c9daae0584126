#!/usr/bin/env python3
"""Generalisation of a learned D3 knowledge to maps it has never seen: one greedy tour of the goals on each map
generated from the given seeds (hil_sim.maps), through the firmware, tracker and filter in the loop.

Usage: tools/d3_maps.py KNOWLEDGE.npz --seeds 9001-9020 [--exp d3_compound_robot] [--firmware native]
                        [--set KEY=VALUE ...] [--out runs/d3_maps.json]

Prints a Markdown table (map seed, obstacles, goals reached, collisions, path length, min clearance) and the
totals; ``--out`` also writes them as JSON. Equivalent to ``mflc eval EXP --knowledge FILE --trials 1
--map-seed N`` for each seed, in one process.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "host"), str(ROOT)]

from mflc import designs  # noqa: E402
from mflc.cli import connection  # noqa: E402
from mflc.link.client import open_firmware  # noqa: E402
from mflc.training import Trainer  # noqa: E402


def seeds_of(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("knowledge")
    ap.add_argument("--seeds", required=True, help="map seeds, e.g. 9001-9020 or 5,7,9")
    ap.add_argument("--exp", default="d3_compound_robot")
    ap.add_argument("--firmware", default="native")
    ap.add_argument("--out")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a key of the experiment file, as mflc train --set (the knowledge's own settings)")
    a = ap.parse_args(argv)
    base = designs.load(designs.find_experiment(a.exp), overrides=a.set)
    with np.load(a.knowledge) as z:
        base.load_knowledge({k: z[k] for k in z.files})
    rows = []
    fw = open_firmware(connection(a.firmware))
    try:
        for seed in seeds_of(a.seeds):
            d = base.for_evaluation(1)
            d.use_map({"generate": {"seed": seed}})
            t0 = time.perf_counter()
            tr = Trainer(d, fw)
            tr.configure_firmware()
            prog = tr.run()
            s = d.summarise(prog, time.perf_counter() - t0, a.firmware)
            rows.append({"map_seed": seed, "obstacles": len(s["map"]["obstacles"]), "goals": s["goals"],
                         "goals_reached": s["goals_reached"], "collisions": s["collisions"],
                         "path_length_m": round(s["path_length_m"], 2),
                         "min_clearance_m": None if s["min_clearance_m"] is None else round(s["min_clearance_m"], 3),
                         "tracking": tr.rig.track_err.rms()})  # type: ignore[attr-defined]
            print(f"map {seed}: {s['goals_reached']}/{s['goals']} goals, {s['collisions']} collisions", file=sys.stderr)
    finally:
        fw.close()
    print("| map seed | obstacles | goals reached | collisions | path [m] | min clearance [m] |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['map_seed']} | {r['obstacles']} | {r['goals_reached']} / {r['goals']} | {r['collisions']} | "
              f"{r['path_length_m']:.1f} | {r['min_clearance_m']} |")
    got, total = sum(r["goals_reached"] for r in rows), sum(r["goals"] for r in rows)
    coll = sum(r["collisions"] for r in rows)
    print(f"\n{got} of {total} goals reached ({100 * got / total:.0f}%), {coll} collisions on {len(rows)} maps")
    if a.out:
        Path(a.out).write_text(json.dumps({"knowledge": a.knowledge, "rows": rows, "goals_reached": got,
                                           "goals": total, "collisions": coll}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
