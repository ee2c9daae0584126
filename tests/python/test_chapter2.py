"""Chapter 2 end to end: every experiment of the seed, full schedule, through the native firmware in lockstep.

The issue's targets: greedy-phase success >= 95% and 0 greedy-phase constraint violations in every
experiment; constructed knowledge starts higher than random knowledge (fig. 2.16). Writes the run
directories, the Markdown report and bench/results/chapter2.json (wall times, episodes per second: figures,
never asserted).
"""

from __future__ import annotations

import json
import os
import platform
import queue
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from conftest import ROOT, build_dir, need

pytestmark = pytest.mark.slow  # the seed's full schedules: pytest -m "not slow" leaves them out

EXPERIMENTS = ["d1_subject1_constructed", "d1_subject1_random", "d1_subject2_p8m8", "d1_subject2_p4m4",
               "d1_subject2_p2m6", "d1_subject3_case1", "d1_subject3_case2", "d1_subject3_case3"]
#: the firmware table each file learns (CRC-32 of the int16 image read back after the run), recorded from the
#: trainer before it moved onto the one training loop through the bridge: a change of the path that changes what
#: is learned fails here; a deliberate change of the method updates these in the same commit, saying why
#: (subjects 2-3: greedy rehearsals in the learning phase, and its last fifth all greedy, docs/D1_DESIGN.md 6c).
TABLE_CRC32 = {"d1_subject1_constructed": 744757003, "d1_subject1_random": 1950006431,
               "d1_subject2_p8m8": 3706755505, "d1_subject2_p4m4": 2977653978, "d1_subject2_p2m6": 2042327247,
               "d1_subject3_case1": 982301920, "d1_subject3_case2": 341743305, "d1_subject3_case3": 3447626363}
# Robustness over seeds is measured by bench/chapter2_seeds.py (the judging seeds 2001-2010 of every file through
# the firmware, docs/D1_DESIGN.md 6c); this test runs each file's own seed, and one seed that neither tuning nor the
# sweep used for the experiments that failed most before the greedy rehearsals (P4M4, P2M6) and for subject 3's
# hardest case: those must meet the issue's figure for other seeds, >= 99% greedy success and 0 greedy violations.
HELD_OUT_SEED = 1001
HELD_OUT = ["d1_subject2_p4m4", "d1_subject2_p2m6", "d1_subject3_case3"]


@pytest.fixture(scope="module")
def chapter2(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict]:
    need(build_dir("native") / "mflc_fw", "native firmware")
    runs = Path(os.environ.get("MFLC_CHAPTER2_RUNS", tmp_path_factory.mktemp("runs")))

    cpus: queue.Queue[int] = queue.Queue()
    for c in sorted(os.sched_getaffinity(0))[:2]:
        cpus.put(c)

    def out_dir(job: str) -> Path:  # held-out runs outside the report's runs/<experiment>/<firmware>
        return (runs / "held_out" / job if "@" in job else runs / job) / "native"

    def train(job: str) -> tuple[str, float]:
        name, _, seed = job.partition("@")
        cpu = cpus.get()  # one CPU per parallel run: trainer and firmware pinned together on it
        try:
            t0 = time.perf_counter()
            r = subprocess.run([sys.executable, "-m", "mflc.cli", "train", name, "--out", str(out_dir(job)),
                                "--no-progress", "--pin", str(cpu)] + (["--seed", seed] if seed else []),
                               cwd=ROOT, capture_output=True, text=True, timeout=3000)
            assert r.returncode == 0, r.stderr[-2000:]
            return job, time.perf_counter() - t0
        finally:
            cpus.put(cpu)

    held_out = [f"{n}@{HELD_OUT_SEED}" for n in HELD_OUT]
    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=cpus.qsize()) as ex:
        walls = dict(ex.map(train, EXPERIMENTS + held_out))
    total = time.perf_counter() - t0
    res = {n: json.loads((out_dir(n) / "results.json").read_text()) for n in EXPERIMENTS + held_out}
    from mflc.report import write_report

    report = write_report(runs, runs / "REPORT.md")
    out = ROOT / "bench" / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / "chapter2.json").write_text(json.dumps({
        "benchmark": "chapter2_training",
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                    "python": platform.python_version()},
        "timestamp": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "results": [{"what": f"all of chapter 2 (8 experiments and {len(held_out)} held-out seeds, 2 in parallel), "
                             "native firmware", "value": total, "unit": "s", "on": "native"}]
        + [{"what": f"{n} wall time", "value": walls[n], "unit": "s", "on": "native"} for n in EXPERIMENTS]
        + [{"what": f"{n} trials per second", "value": res[n]["trials"] / res[n]["wall_time_s"], "unit": "1/s",
            "on": "native"} for n in EXPERIMENTS]
        + [{"what": f"{n} simulated seconds per wall second", "value": res[n]["sim_seconds_per_wall_second"],
            "unit": "x", "on": "native"} for n in EXPERIMENTS],
    }, indent=2))
    print(f"\nchapter 2 through the native firmware: {total:.0f} s wall; report {report}")
    for n in EXPERIMENTS + held_out:
        s = res[n]
        print(f"  {n:26s} trials {s['trials']:5d}  greedy {100 * (s['success_rate_greedy'] or 0):5.1f}%  "
              f"violations {s['constraint_violations_greedy']:3d}/{s['trials_greedy']}  first window "
              f"{100 * (s['success_rate_first_window'] or 0):5.1f}%  {walls[n]:.0f} s")
    return res


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_greedy_phase_succeeds(chapter2: dict[str, dict], name: str) -> None:
    s = chapter2[name]
    assert s["trials_greedy"] > 0
    assert s["success_rate_greedy"] >= 0.95, s


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_greedy_phase_has_no_constraint_violations(chapter2: dict[str, dict], name: str) -> None:
    """No constraint encounter of the learned control (swing and inverted sections) in the greedy phase."""
    s = chapter2[name]
    assert s["constraint_violations_greedy"] == 0, s


def test_constructed_knowledge_starts_higher_than_random(chapter2: dict[str, dict]) -> None:
    c = chapter2["d1_subject1_constructed"]["success_rate_first_window"]
    r = chapter2["d1_subject1_random"]["success_rate_first_window"]
    assert c > r, (c, r)


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_learned_table_is_the_recorded_one(chapter2: dict[str, dict], name: str) -> None:
    assert chapter2[name]["firmware_table_crc32"] == TABLE_CRC32[name], chapter2[name]["firmware_tables_crc32"]


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_every_trial_ended_by_the_firmware(chapter2: dict[str, dict], name: str) -> None:
    """No trial had to be ended by the host's watchdog or after a reset without a terminal record."""
    s = chapter2[name]
    assert s["watchdog_ends"] == 0 and "guard" not in s["reasons"], s


@pytest.mark.parametrize("name", HELD_OUT)
def test_held_out_seed_meets_the_issue_figure(chapter2: dict[str, dict], name: str) -> None:
    """A seed no test or tuning used: >= 99% greedy success and no greedy constraint violation (issue 9)."""
    s = chapter2[f"{name}@{HELD_OUT_SEED}"]
    assert s["seed"] == HELD_OUT_SEED and s["trials_greedy"] > 0
    assert s["success_rate_greedy"] >= 0.99 and s["constraint_violations_greedy"] == 0, s
    assert s["watchdog_ends"] == 0 and "guard" not in s["reasons"], s
