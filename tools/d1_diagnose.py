"""Why a D1 run fails: train through the native firmware (as `mflc train EXP --seed N`) and print, for every greedy
trial that failed or met a constraint, its decisions and the ticks around its end (or around each constraint
encounter): section, x, xdot, theta, omega, the command and x_T.

    .venv/bin/python tools/d1_diagnose.py EXP --seed N [--ticks 80] [--pin 0] [--all-policies] [--json out.json]
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "host"))

from mflc.cli import _open_design, _open_link  # noqa: E402
from mflc.protocol import messages as M  # noqa: E402
from mflc.training import Callback, Trainer  # noqa: E402

SECTIONS = {int(s): s.name.lower() for s in M.Section}


class Recorder(Callback):
    """Keeps the current trial's ticks (and every EXPERIENCE record); files the trial when it went wrong."""

    wants_ticks = True

    def __init__(self, design, keep: int, all_policies: bool) -> None:
        self.d = design
        self.keep = keep
        self.all = all_policies
        self.ticks: list = []
        self.recs: list = []
        self.bad: list[dict] = []
        self.since_init = collections.deque(maxlen=keep)

    def on_tick(self, trainer, tick) -> None:
        a = tick.act
        x, xd, th, w = tick.obs
        row = (round(trainer.prog.sim_time_s, 2), SECTIONS.get(int(a.section), str(a.section)), round(x, 4),
               round(xd, 3), round(th, 4), round(w, 3), round(a.volts * 0.01, 2),
               tick.event)
        self.ticks.append(row)
        for e in tick.experiences:
            r = M.D1SwingupRaw.of(e.raw)
            self.recs.append({"t": row[0], "s": e.state, "a": e.action, "s_next": e.next_state,
                              "next_a": e.next_action, "events": e.events, "reason": int(r.reason),
                              "x_T": round(r.x_target, 4), "swing_max": round(r.swing_max, 3), "x": row[2],
                              "omega": row[5]})

    def on_trial(self, trainer, rec) -> None:
        wrong = not rec["success"] or rec["violations"] or rec.get("init_violations")
        if wrong and (self.all or rec["policy"] == self.d.cfg.eval_policy):
            hits = [i for i, t in enumerate(self.ticks) if t[7]]
            around = sorted({j for i in hits for j in range(max(0, i - self.keep), min(len(self.ticks), i + 10))}
                            | set(range(max(0, len(self.ticks) - self.keep), len(self.ticks))))
            self.bad.append({"trial": rec, "records": self.recs, "ticks": [self.ticks[i] for i in around]})
        self.ticks, self.recs = [], []


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("experiment")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--ticks", type=int, default=80, help="ticks shown before an encounter / the trial's end")
    ap.add_argument("--pin", default="auto")
    ap.add_argument("--all-policies", action="store_true", help="also the learning phase's trials")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    d = _open_design(a.experiment, a.seed)
    fw, old = _open_link("native", a.pin)
    try:
        rec = Recorder(d, a.ticks, a.all_policies)
        tr = Trainer(d, fw, callbacks=[rec])
        tr.configure_firmware()
        prog = tr.run()
        s = d.summarise(prog, 1.0, "native")
    finally:
        fw.close()
        if old is not None:
            os.sched_setaffinity(0, old)
    print(f"{d.name} seed {d.seed}: greedy {s['success_rate_greedy']:.4f} of {s['trials_greedy']}, violations "
          f"{s['constraint_violations_greedy']}, init {s['init_violations_greedy']}, reasons {s['reasons']}")
    first_greedy = next((t["k"] for t in prog.trials if t["policy"] == d.cfg.eval_policy), None)
    for b in rec.bad:
        t = b["trial"]
        print(f"\n== trial {t['k']} (greedy #{t['k'] - (first_greedy or 0)}) {t['policy']} {t['reason']} "
              f"violations {t['violations']} init {t.get('init_violations', 0)} dur {t['duration_s']:.2f}")
        for r in b["records"]:
            print("   rec", r)
        print("   t section x xdot theta omega V event")
        for row in b["ticks"]:
            print("   ", *row)
    if a.json:
        Path(a.json).write_text(json.dumps({"summary": s, "bad": rec.bad}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
