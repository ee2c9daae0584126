"""Fuzzing figures: executions and crashes of the libFuzzer harnesses of the codec (tests/fuzz/fuzz_proto.c) and
of the application layer (tests/fuzz/fuzz_app.c: frame feed, handshake, parameters, table transfers, ticks),
each from its committed corpus (a copy: the corpus is not changed). 0 crashes is the figure that matters.

    .venv/bin/python bench/fuzz.py [--proto-runs 10000000] [--app-runs 2000000] [--seconds S]

With --seconds, each harness also stops after S seconds (libFuzzer -max_total_time): the executions reached
are the figure then.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from common import ROOT, print_results, result, write_result


def run(name: str, corpus: str, runs: int, seconds: int | None = None) -> list[dict]:
    exe = ROOT / "build" / "fuzz" / f"fuzz_{name}"
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp) / "corpus"
        shutil.copytree(ROOT / "tests" / "fuzz" / corpus, work)
        t0 = time.perf_counter()
        cmd = [str(exe), f"-runs={runs}", "-max_len=4000", "-print_final_stats=1", f"-artifact_prefix={tmp}/"]
        if seconds:
            cmd.append(f"-max_total_time={seconds}")
        r = subprocess.run(cmd + [str(work)], capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if r.returncode != 0:  # keep what reproduces it: `build/fuzz/fuzz_NAME FILE` runs the one input again
            keep = ROOT / "bench" / "results" / "fuzz-artifacts"
            keep.mkdir(parents=True, exist_ok=True)
            for f in Path(tmp).glob("*-*"):
                if f.is_file():
                    shutil.copy(f, keep / f"{name}-{f.name}")
            print((r.stdout + r.stderr)[-3000:], f"\nfuzz {name}: crash inputs kept in {keep}", flush=True)
    log = r.stdout + r.stderr
    m = re.search(r"stat::number_of_executed_units:\s*(\d+)", log)
    execs = int(m.group(1)) if m else 0
    crashed = r.returncode != 0
    return [result(f"{name}: executions", execs, "runs", "libFuzzer, ASan+UBSan"),
            result(f"{name}: crashes", 1 if crashed else 0, "crashes", "libFuzzer, ASan+UBSan"),
            result(f"{name}: executions per second", execs / wall if wall > 0 else 0.0, "1/s", "libFuzzer")]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--proto-runs", type=int, default=10_000_000)
    ap.add_argument("--app-runs", type=int, default=2_000_000)
    ap.add_argument("--seconds", type=int, default=None, help="time bound per harness")
    a = ap.parse_args(argv)
    out = run("proto", "corpus", a.proto_runs, a.seconds) + run("app", "corpus_app", a.app_runs, a.seconds)
    total = sum(r["value"] for r in out if r["what"].endswith(": executions"))
    out.append(result("codec + application layer: executions", total, "runs", "libFuzzer, ASan+UBSan"))
    print_results(out)
    write_result("fuzz", out)


if __name__ == "__main__":
    main()
