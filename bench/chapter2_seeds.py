"""Chapter 2 over seeds: every D1 experiment through the native firmware (lockstep, full schedule), on seeds no
test or tuning uses, and how many seeds meet the issue's figure (greedy success >= 99% and 0 greedy constraint
violations). Each run is `mflc train EXP --seed N` under `nice -n 10` (--nice), pinned to one CPU, at most
--jobs at a time (the 80 runs of one range of 10 seeds take about 20-30 minutes on a quiet 2-core machine; subject
1's 2,300 episodes are most of it). Writes bench/results/chapter2_seeds.json; measures, never fails.

The default seeds, 2001-2010, are the judging seeds of docs/D1_DESIGN.md 6c: no test (the files' own seeds, 1001
in tests/python/test_chapter2.py) and no tuning (seeds 1-45 of the float reference and 1-20 of the firmware) used
them. A seed range studied while changing the method is no longer a judging range; take a fresh one.

    .venv/bin/python bench/chapter2_seeds.py [--seeds 2001-2010 ...] [--experiments NAME ...] [--runs DIR]
        [--jobs 2] [--nice 10] [--reuse]
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from common import ROOT, result, write_result

EXPERIMENTS = ["d1_subject1_constructed", "d1_subject1_random", "d1_subject2_p8m8", "d1_subject2_p4m4",
               "d1_subject2_p2m6", "d1_subject3_case1", "d1_subject3_case2", "d1_subject3_case3"]
SUCCESS = 0.99  # the issue's figure: >= 99% greedy success ...
PASS_SEEDS = 9  # ... and 0 greedy violations on at least 9 of 10 seeds


def seeds(spec: str) -> list[int]:
    a, _, b = spec.partition("-")
    return list(range(int(a), int(b or a) + 1))


def passes(r: dict) -> bool:
    return (r["success_rate_greedy"] or 0.0) >= SUCCESS and r["constraint_violations_greedy"] == 0


def greedy_misses(trials_json: Path) -> list[list]:
    """[greedy trial index, reason, violations] of every greedy-phase trial that failed or met a constraint (the
    last trial, cut by the end of the run, is left out as results.json leaves it out)."""
    if not trials_json.exists():
        return []
    g = [t for t in json.loads(trials_json.read_text()) if t.get("phase") == "eval"]
    if g and g[-1]["reason"] == "time":
        g = g[:-1]
    return [[i, t["reason"], t["violations"]] for i, t in enumerate(g) if not t["success"] or t["violations"]]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", nargs="*", default=["2001-2010"],
                    help="seed ranges A-B, each one group (default: the judging seeds, docs/D1_DESIGN.md 6c)")
    ap.add_argument("--experiments", nargs="*", default=EXPERIMENTS)
    ap.add_argument("--runs", type=Path, default=None, help="keep the run directories here (default: temporary)")
    ap.add_argument("--jobs", type=int, default=2, help="parallel runs, one CPU each (at most the CPUs available)")
    ap.add_argument("--nice", type=int, default=10, help="niceness added to each run (default 10)")
    ap.add_argument("--reuse", action="store_true",
                    help="keep a run directory's results.json if it exists, and wait for a run another sweep on the "
                         "same --runs directory has started (its directory exists) instead of running it again")
    a = ap.parse_args(argv)

    tmp = None
    runs = a.runs
    if runs is None:
        tmp = tempfile.TemporaryDirectory()
        runs = Path(tmp.name)
    cpus: queue.Queue[int] = queue.Queue()
    for c in sorted(os.sched_getaffinity(0))[:max(1, a.jobs)]:
        cpus.put(c)

    reused: list[tuple[str, int]] = []  # runs whose results.json was already there (--reuse)

    def train(job: tuple[str, int]) -> tuple[str, int, dict]:
        name, seed = job
        out = runs / name / f"seed{seed}"
        res = out / "results.json"
        deadline = time.monotonic() + 3 * 3600
        if a.reuse and res.exists():
            reused.append(job)
        while not (a.reuse and res.exists()):
            if a.reuse and out.exists():
                # another sweep on the same run directories is training it (it made the directory): wait for it
                if time.monotonic() > deadline:
                    raise RuntimeError(f"{out}: no results.json for hours (a stale directory? remove it)")
                time.sleep(5)
                continue
            cpu = cpus.get()
            try:
                try:
                    out.mkdir(parents=True, exist_ok=not a.reuse)  # claims the run (atomic) once it has a CPU
                except FileExistsError:
                    continue
                r = subprocess.run(["nice", "-n", str(a.nice), sys.executable, "-m", "mflc.cli", "train", name,
                                    "--seed", str(seed), "--out", str(out), "--no-progress", "--no-figures",
                                    "--pin", str(cpu)],
                                   cwd=ROOT, capture_output=True, text=True, timeout=3600)
            finally:
                cpus.put(cpu)
            if r.returncode != 0:
                raise RuntimeError(f"{name} seed {seed}: {r.stderr[-2000:]}")
            break
        r = json.loads(res.read_text())
        r["_greedy_misses"] = greedy_misses(out / "trials.json")
        return name, seed, r

    groups = {g: seeds(g) for g in a.seeds}
    jobs = [(n, s) for g in a.seeds for n in a.experiments for s in groups[g]]  # the first range of every file first
    t0 = time.perf_counter()
    n_cpus = cpus.qsize()
    # one thread per run: they queue for the CPUs in order (a thread waiting for another sweep's run holds none)
    with ThreadPoolExecutor(max_workers=max(1, len(jobs))) as ex:
        done = {(n, s): r for n, s, r in ex.map(train, jobs)}
    wall = time.perf_counter() - t0

    out: list[dict] = []
    print(f"chapter 2 over seeds, native firmware, {len(jobs)} runs ({len(reused)} reused) in {wall:.0f} s "
          f"(pass = greedy success >= {SUCCESS:.0%} and 0 greedy violations)")
    for n in a.experiments:
        for g, ss in groups.items():
            rs = [done[(n, s)] for s in ss]
            ok = sum(passes(r) for r in rs)
            per_seed = [{"seed": s, "success_rate_greedy": r["success_rate_greedy"],
                         "constraint_violations_greedy": r["constraint_violations_greedy"],
                         "init_violations_greedy": r.get("init_violations_greedy"),
                         "trials_greedy": r["trials_greedy"], "greedy_misses": r["_greedy_misses"],
                         "firmware_table_crc32": r["firmware_table_crc32"], "passes": passes(r)}
                        for s, r in zip(ss, rs)]
            out.append(result(f"{n} seeds {g}: seeds passing", ok, f"of {len(ss)}", "native",
                              meets_issue=ok >= PASS_SEEDS * len(ss) / 10, per_seed=per_seed))
            print(f"  {n:26s} seeds {g:6s} pass {ok:2d}/{len(ss)}  greedy "
                  + " ".join(f"{100 * (r['success_rate_greedy'] or 0):5.1f}" for r in rs)
                  + "  violations " + " ".join(str(r["constraint_violations_greedy"]) for r in rs))
    out.append(result("all runs: wall time of this invocation", wall, "s", "native", runs=len(jobs),
                      reused=len(reused), jobs=n_cpus))
    path = write_result("chapter2_seeds", out, [
        f"mflc train EXP --seed N through the native firmware in lockstep, full schedule; nice -n {a.nice}, pinned",
        f"a seed passes with success_rate_greedy >= {SUCCESS} and constraint_violations_greedy == 0"])
    print(f"results: {path.relative_to(ROOT)}")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
