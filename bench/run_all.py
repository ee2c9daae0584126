"""Runs every benchmark; each writes bench/results/<name>.json (docs/BENCHMARKS.md explains the figures).

    .venv/bin/python bench/run_all.py            # all (about two hours: the seeds' whole schedules included)
    .venv/bin/python bench/run_all.py --quick    # fewer runs and ticks
    .venv/bin/python bench/run_all.py --only insn_per_tick size

Needs the builds of tools/build.sh (build/native-release, build/stm32, build/tools/libqemu_insn.so) and
qemu-system-arm; a benchmark whose prerequisites are missing is skipped with a note. Benchmarks measure and
never fail on time: the exit status is non-zero only if a benchmark crashed.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))


def _size(quick: bool) -> list[str]:
    return [sys.executable, str(ROOT / "tools" / "size_report.py")]


BENCHES = {
    "size": (_size, None),
    "insn_per_tick": (None, lambda q: ["--na", "100", "--nb", "600"] if q else []),
    "link_budget": (None, lambda q: ["--ticks", "500"] if q else []),
    "table_transfer": (None, lambda q: ["--runs", "3"] if q else []),
    "jitter": (None, lambda q: ["--seconds", "2"] if q else []),
    "throughput": (None, lambda q: ["--runs", "1", "--native-ticks", "2000", "--qemu-ticks", "800"] if q else []),
    "training": (None, lambda q: ["--trials", "40", "--on", "native"] if q else []),
    "corrupt_frames": (None, lambda q: ["--frames", "1000000"] if q else []),
    "fuzz": (None, lambda q: ["--proto-runs", "300000", "--app-runs", "30000"] if q else []),
    "noisy_link": (None, lambda q: ["--skip-chapter2", "--rounds", "5"] if q else []),
    "can_bus": (None, lambda q: ["--ticks", "100", "--runs", "2"] if q else []),
    "can_chapter2": (None, lambda q: ["--trials", "10"] if q else []),
    "gcs": (None, lambda q: ["--runs", "1"] if q else []),
    "mavlink_tick": (None, lambda q: ["--n", "3000"] if q else []),
    # the seeds' whole schedules: tens of minutes each (--quick: a short part of each)
    "chapter2_seeds": (None, lambda q: ["--seeds", "2001-2002", "--experiments", "d1_subject2_p8m8"] if q else []),
    "chapter3_3": (None, lambda q: ["--episodes", "20", "--targets", "2"] if q else ["--firmware", "inproc"]),
    "chapter4": (None, lambda q: ["--fraction", "0.05"] if q else []),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", nargs="*", choices=sorted(BENCHES))
    args = ap.parse_args(argv)
    missing = [p for p in ("build/native-release/mflc_fw", "build/stm32/mflc_fw.elf") if not (ROOT / p).exists()]
    if missing:
        print(f"run_all: not built: {', '.join(missing)} (run tools/build.sh)")
    if shutil.which("qemu-system-arm") is None:
        print("run_all: qemu-system-arm not installed: QEMU figures will be missing")
    failed = []
    for name in args.only or list(BENCHES):
        cmd_fn, extra = BENCHES[name]
        print(f"== {name}", flush=True)
        t0 = time.perf_counter()
        try:
            if cmd_fn is not None:
                rc = subprocess.run(cmd_fn(args.quick), cwd=ROOT).returncode
                if rc not in (0, 1):  # size_report: 1 = something does not fit (a finding, reported)
                    failed.append(name)
            else:
                mod = __import__(name)
                mod.main(extra(args.quick))
        except Exception:  # a crash is reported, the other benchmarks still run
            traceback.print_exc()
            failed.append(name)
        print(f"   ({time.perf_counter() - t0:.1f} s)", flush=True)
    if failed:
        print(f"run_all: crashed: {', '.join(failed)}")
        return 1
    print(f"run_all: results in {(ROOT / 'bench' / 'results').relative_to(ROOT)}/")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
