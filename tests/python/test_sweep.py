"""Seed sweeps on Ray (mflc sweep): 2 experiments x 4 seeds on a local Ray of 2 workers, one worker killed
mid-task, the task retried with the identical result; a running cluster joined by address; the robustness table;
bad seed specifications.

A short schedule (--trials) keeps it under a couple of minutes here: most of that is Ray starting its processes.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, build_dir, need
from netutil import free_port
from mflc.errors import ConfigError
from mflc.sweep import deterministic_part, parse_seeds, robustness

EXPS = ["d1_subject2_p8m8", "d2_lean_rapid_position"]
SEEDS = [1, 2, 3, 4]
TRIALS = 6
VICTIM = ("d1_subject2_p8m8", 3)  # the task whose worker is killed


def _has_child(pid: int) -> bool:
    """The process has a child (Linux: /proc/PID/task/PID/children); True where that cannot be read."""
    try:
        return bool(Path(f"/proc/{pid}/task/{pid}/children").read_text().split())
    except OSError:
        return True


def _kill_when_running(run_dir: Path, killed: dict, stop: threading.Event) -> None:
    """SIGKILLs the Ray worker process running the task of run_dir once it is under way: task.json written, the
    firmware process started (the worker's child), results.json not yet. At once then: the task's whole run takes
    a few tenths of a second here (an earlier fixed 0.3 s wait let it end first on a fast machine)."""
    task, results = run_dir / "task.json", run_dir / "results.json"
    while not stop.is_set():
        if task.exists() and not results.exists():
            try:
                pid = json.loads(task.read_text())["pid"]
            except (ValueError, KeyError, OSError):
                time.sleep(0.005)
                continue
            while not _has_child(pid) and not results.exists() and not stop.is_set():
                time.sleep(0.002)
            if results.exists():
                return
            os.kill(pid, signal.SIGKILL)
            killed["pid"] = pid
            return
        time.sleep(0.005)


@pytest.mark.native
def test_sweep_on_local_ray_survives_a_killed_worker(tmp_path: Path) -> None:
    need(build_dir("native") / "mflc_fw", "native firmware")
    out = tmp_path / "sweep"
    victim_dir = out / VICTIM[0] / f"seed-{VICTIM[1]}" / "native"
    killed: dict = {}
    stop = threading.Event()
    killer = threading.Thread(target=_kill_when_running, args=(victim_dir, killed, stop), daemon=True)
    killer.start()
    try:
        r = subprocess.run([sys.executable, "-m", "mflc.cli", "sweep", *EXPS, "--seeds", "1-4", "--workers", "2",
                            "--trials", str(TRIALS), "--out", str(out), "--no-progress"],
                           cwd=ROOT, capture_output=True, text=True, timeout=600)
    finally:
        stop.set()
        killer.join()
    assert r.returncode == 0, r.stderr[-3000:]
    assert "pid" in killed, "the victim's worker was never seen running"
    doc = json.loads((out / "sweep.json").read_text())

    # every (experiment, seed) ran, in Ray workers (not this process, not one process for all)
    assert sorted((t["experiment"], t["seed"]) for t in doc["tasks"]) == sorted((e, s) for e in EXPS for s in SEEDS)
    pids = {t["worker"]["pid"] for t in doc["tasks"]}
    assert os.getpid() not in pids and len(pids) >= 2 and doc["workers"] == 2
    # the killed task was retried on another worker process
    assert doc["retries"] >= 1
    victim = next(t for t in doc["tasks"] if (t["experiment"], t["seed"]) == VICTIM)
    assert victim["attempt"] >= 2 and victim["worker"]["pid"] != killed["pid"]
    assert all(t["attempt"] == 1 for t in doc["tasks"] if t is not victim)
    res = json.loads((victim_dir / "results.json").read_text())

    # ... with the result of an uninterrupted run of the same task outside Ray
    ref = tmp_path / "ref"
    r = subprocess.run([sys.executable, "-m", "mflc.cli", "train", VICTIM[0], "--seed", str(VICTIM[1]), "--trials",
                        str(TRIALS), "--out", str(ref), "--no-progress"], cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    want = json.loads((ref / "results.json").read_text())
    assert deterministic_part(res) == deterministic_part(want)
    assert np.array_equal(np.load(victim_dir / "firmware_table.npy"), np.load(ref / "firmware_table.npy"))
    assert (victim_dir / "trials.json").read_text() == (ref / "trials.json").read_text()

    # the robustness table: per experiment its seeds, the seeds passing each target, medians and spreads
    for exp in EXPS:
        row = doc["table"][exp]
        assert row["seeds"] == SEEDS
        assert row["passing"] and all(set(p) <= set(SEEDS) for p in row["passing"].values())
        assert set(row["passing_all"]) == set.intersection(*(set(p) for p in row["passing"].values()))
        assert all(st["n"] <= len(SEEDS) for st in row["figures"].values())
        assert row["figures"]["wall_time_s"]["n"] == len(SEEDS)
        # different seeds learn different tables (the seed reaches the firmware's policy and the plant)
        assert len(set(row["table_crc32"].values())) > 1
    md = (out / "sweep.md").read_text()
    assert "## Robustness over seeds" in md and all(f"### {e}" in md for e in EXPS)
    assert doc["table"][VICTIM[0]]["figures"]["trials"]["median"] == TRIALS


def test_seed_specifications() -> None:
    assert parse_seeds("1-4") == [1, 2, 3, 4]
    assert parse_seeds("1-3,9") == [1, 2, 3, 9]
    assert parse_seeds("7") == [7]
    for bad, why in (("4-1", "ends before"), ("a-b", "not a seed"), ("1-3,2", "twice"), ("", "not a seed")):
        with pytest.raises(ConfigError, match=why):
            parse_seeds(bad)


def test_robustness_counts_the_seeds_that_meet_each_target() -> None:
    def d1(seed: int, greedy: float, viol: int) -> dict:
        return {"experiment": "e", "design": "D1", "seed": seed, "success_rate_greedy": greedy,
                "constraint_violations_greedy": viol, "success_rate_first_window": 0.5, "trials": 10,
                "wall_time_s": float(seed), "firmware_table_crc32": seed}

    t = robustness([d1(1, 1.0, 0), d1(2, 0.9, 0), d1(3, 0.99, 2), d1(4, 0.96, 0)])["e"]
    assert t["passing"] == {"greedy success >= 95%": [1, 3, 4], "0 greedy constraint violations": [1, 2, 4]}
    assert t["passing_all"] == [1, 4]
    assert t["figures"]["success_rate_greedy"]["median"] == pytest.approx(0.975)
    assert (t["figures"]["wall_time_s"]["min"], t["figures"]["wall_time_s"]["max"]) == (1.0, 4.0)


def test_sweep_refuses_a_board_connection() -> None:
    from mflc.cli import _open_design, run_training
    from mflc.sweep import run_sweep

    with pytest.raises(ConfigError, match="native, inproc or qemu"):
        run_sweep(["d1_subject2_p8m8"], [1], runner=run_training, open_design=_open_design, firmware="/dev/ttyACM0")


def test_report_includes_the_robustness_table(tmp_path: Path) -> None:
    from mflc.report import write_report
    from mflc.sweep import robustness

    s = [{"experiment": "d1_subject2_p8m8", "design": "D1", "seed": k, "success_rate_greedy": 1.0,
          "constraint_violations_greedy": 0 if k != 2 else 1, "trials": 5, "wall_time_s": 1.0,
          "firmware_table_crc32": k} for k in (1, 2)]
    doc = {"command": "mflc sweep d1_subject2_p8m8 --seeds 1-2", "firmware": "native", "workers": 2,
           "wall_time_s": 3.0, "retries": 0, "tasks": s, "table": robustness(s)}
    (tmp_path / "sweep").mkdir()
    (tmp_path / "sweep" / "sweep.json").write_text(json.dumps(doc))
    md = write_report(tmp_path, tmp_path / "REPORT.md").read_text()
    assert "## Robustness over seeds" in md and "`mflc sweep d1_subject2_p8m8 --seeds 1-2`" in md
    assert "| 0 greedy constraint violations | 1 / 2 | 1 |" in md


def _drone(seed: int, fates: list[tuple[bool, int, int]]) -> dict:
    """A D2 drone summary whose target i ends as fates[i] = (reached and held, collisions, out of range)."""
    targets = [{"goal": [6.0, float(2 * i)], "reached": ok, "held": ok, "collisions": c, "out_of_range": o,
                "time_s": 3.0 + i if ok else None, "path_length_m": 8.0, "min_obstacle_clearance_m": 0.5}
               for i, (ok, c, o) in enumerate(fates)]
    return {"experiment": "drone", "design": "D2_DRONE", "seed": seed, "targets": targets,
            "reached": sum(f[0] for f in fates), "collisions": sum(f[1] for f in fates),
            "out_of_range": sum(f[2] for f in fates), "trials": 12, "wall_time_s": 1.0,
            "sparse_fill": {"0": {"records": 40, "peak_records": 40 + seed, "capacity": 682}}}


def test_robustness_of_the_drone_counts_targets_reached_held_and_clear() -> None:
    good = (True, 0, 0)
    runs = [_drone(1, [good, good]), _drone(2, [good, (False, 1, 0)]), _drone(3, [(False, 0, 1), good]),
            _drone(4, [good, good])]
    t = robustness(runs)["drone"]
    names = list(t["passing"])
    assert names == ["T1 (+6, +0): reached and held, no collision", "T2 (+6, +2): reached and held, no collision"]
    assert t["passing"][names[0]] == [1, 2, 4] and t["passing"][names[1]] == [1, 3, 4]
    assert t["passing_all"] == [1, 4]
    assert t["figures"]["collisions"]["max"] == 1 and t["figures"]["sparse peak records"]["max"] == 44
    assert t["figures"]["T2 (+6, +2) time to 1 m s"]["n"] == 3  # a target not reached has no time


def test_robustness_of_the_robot_counts_whole_tours_without_collision() -> None:
    def d3(seed: int, reached: int, coll: int) -> dict:
        return {"experiment": "robot", "design": "D3", "seed": seed, "goals": 5, "goals_reached": reached,
                "collisions": coll, "path_length_m": 27.0, "min_clearance_m": 0.4, "trials": 9, "wall_time_s": 2.0}

    t = robustness([d3(1, 5, 0), d3(2, 4, 0), d3(3, 5, 1)])["robot"]
    assert t["passing"] == {"final tour: every goal reached": [1, 3], "final tour: 0 collisions": [1, 2]}
    assert t["passing_all"] == [1]
    assert t["figures"]["goals_reached"]["median"] == 5.0


@pytest.mark.native
def test_sweep_joins_a_running_cluster_by_address(tmp_path: Path) -> None:
    """`ray start --head` (token authentication, Ray's default since 2.61: a token made for the test), then
    `mflc sweep --address HOST:PORT`: the tasks run on the cluster's worker and learn what a local sweep learns
    (which starts a Ray of its own beside the cluster); without the token the sweep stops with Ray's reason before
    any task."""
    need(build_dir("native") / "mflc_fw", "native firmware")
    import secrets

    ray_bin = Path(sys.executable).with_name("ray")
    port = free_port("tcp")
    env = {**os.environ, "RAY_AUTH_TOKEN": secrets.token_hex(16)}
    # --block: the head's processes live as long as this one, in a session of their own, so the test stops its own
    # cluster only (`ray stop` would stop every Ray of this machine, a user's too)
    log = tmp_path / "ray_head.log"
    with log.open("w") as f:
        head = subprocess.Popen([str(ray_bin), "start", "--head", "--block", f"--port={port}", "--num-cpus=1",
                                 "--include-dashboard=false", "--disable-usage-stats"],
                                env=env, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        status = [str(ray_bin), "status", f"--address=127.0.0.1:{port}"]
        deadline = time.monotonic() + 180
        while subprocess.run(status, env=env, capture_output=True, timeout=120).returncode != 0:
            assert head.poll() is None, f"ray start --head ended: {log.read_text()[-2000:]}"
            assert time.monotonic() < deadline, "the Ray head did not come up within 180 s"
            time.sleep(1.0)
        exp, out = "d1_subject2_p8m8", tmp_path / "sweep"
        cmd = [sys.executable, "-m", "mflc.cli", "sweep", exp, "--seeds", "1-2", "--trials", str(TRIALS),
               "--address", f"127.0.0.1:{port}", "--out", str(out)]
        r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr[-3000:]
        doc = json.loads((out / "sweep.json").read_text())
        assert doc["cluster"] == f"127.0.0.1:{port}" and doc["workers"] == 1
        assert f"of the cluster at 127.0.0.1:{port}" in (out / "sweep.md").read_text()
        # without --address a sweep starts a Ray of its own, even now that `ray start` has named its cluster in
        # Ray's temp directory (ray_current_cluster), and learns what the cluster's task learned
        local = subprocess.run([sys.executable, "-m", "mflc.cli", "sweep", exp, "--seeds", "2", "--trials",
                                str(TRIALS), "--workers", "1", "--out", str(tmp_path / "local"), "--no-progress"],
                               cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
        assert local.returncode == 0, local.stderr[-2000:]
        mine = json.loads((tmp_path / "local" / "sweep.json").read_text())
        assert mine["cluster"] == "local"
        assert doc["table"][exp]["table_crc32"]["2"] == mine["table"][exp]["table_crc32"]["2"]
        no_token = {k: v for k, v in env.items() if k != "RAY_AUTH_TOKEN"}
        no_token["RAY_AUTH_TOKEN_PATH"] = str(tmp_path / "no-such-token")
        bad = subprocess.run(cmd[:-1] + [str(tmp_path / "bad")], cwd=ROOT, env=no_token, capture_output=True,
                             text=True, timeout=120)
        assert bad.returncode != 0 and f"--address 127.0.0.1:{port}: cannot join a Ray cluster there" in bad.stderr
        assert not (tmp_path / "bad" / exp).exists()
    finally:
        os.killpg(head.pid, signal.SIGTERM)
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
            head.wait(timeout=30)
        from ray._common.utils import get_ray_address_file

        named = Path(get_ray_address_file(None))  # `ray start` names its cluster there; a stopped head leaves it
        if named.exists() and named.read_text().strip().endswith(f":{port}"):
            named.unlink()
