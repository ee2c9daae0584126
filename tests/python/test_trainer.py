"""The trainer through the firmware: learning in lockstep, results and plots, resume after a kill, and the
same learned table from the native process and from the STM32F405 image in QEMU."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mflc.cli import main as cli_main
from mflc.cli import run_training

from conftest import ROOT, build_dir, need


@pytest.fixture(scope="module")
def native_fw() -> Path:
    return need(build_dir("native") / "mflc_fw", "native firmware")


def test_short_p8m8_run_learns_and_writes_results(tmp_path: Path, native_fw: Path) -> None:
    summary, run = run_training("d1_subject2_p8m8", "native", trials=25, out=tmp_path / "run", progress=False,
                                quiet=True)
    assert summary["trials"] == 25
    assert summary["success_rate_learning"] > 0.2, summary  # the constructed knowledge already swings up
    for f in ("results.json", "knowledge.npz", "firmware_table.npy", "success_rate.png", "knowledge.png",
              "cart_movement.png", "areas.png", "areas.json", "trials.json"):
        assert (run / f).exists(), f
    # fig. 2.23's points: one per constraint encounter the trials counted, at the cart limits of P8M8 (+-0.8 m,
    # the state at the end of the 10 ms step that met it), and a capture for every success
    trials = json.loads((run / "trials.json").read_text())
    areas = json.loads((run / "areas.json").read_text())
    assert len(areas["constraint_points"]) == sum(t["violations"] for t in trials)
    assert all(kind == 0 and 0.75 < abs(x) < 1.0 for kind, x, _, _ in areas["constraint_points"])
    assert len(areas["capture_points"]) >= sum(t["success"] for t in trials) > 0
    assert all(abs(th) < 0.6 for _, th, _ in areas["capture_points"])  # captured near upright
    # the firmware's table read back equals the host's knowledge quantised (every update reached it)
    from mflc.learning.rules import quantise

    with np.load(run / "knowledge.npz") as z:
        q = z["q"]
    assert np.array_equal(np.load(run / "firmware_table.npy"), quantise(q, 12))
    assert not np.array_equal(q, np.load(run / "knowledge.npz")["q0"]), "nothing was learned"


def test_no_figures_writes_the_results_and_tables_only(tmp_path: Path, native_fw: Path) -> None:
    """mflc train --no-figures (sweeps over seeds): results, trials and tables, the same as with figures, no PNG."""
    r = subprocess.run([sys.executable, "-m", "mflc.cli", "train", "d1_subject2_p8m8", "--trials", "3", "--out",
                        str(tmp_path / "run"), "--no-progress", "--no-figures"], cwd=ROOT, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    run = tmp_path / "run"
    for f in ("results.json", "trials.json", "knowledge.npz", "firmware_table.npy"):
        assert (run / f).exists(), f
    assert not list(run.glob("*.png"))
    s = json.loads((run / "results.json").read_text())
    assert s["trials"] == 3 and isinstance(s["firmware_table_crc32"], int)


def _train_cmd(out: Path, trials: int, *extra: str) -> list[str]:
    return [sys.executable, "-m", "mflc.cli", "train", "d1_subject1_random", "--trials", str(trials), "--out", str(out),
            "--checkpoint-every", "5", "--no-progress", *extra]


def test_resume_after_kill_gives_the_identical_table(tmp_path: Path, native_fw: Path) -> None:
    n = 30
    ref = tmp_path / "ref"
    subprocess.run(_train_cmd(ref, n), check=True, cwd=ROOT, capture_output=True, timeout=300)
    run = tmp_path / "killed"
    p = subprocess.Popen(_train_cmd(run, n), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt = run / "checkpoint.npz"
    deadline = time.monotonic() + 120
    killed_at = None
    while time.monotonic() < deadline and p.poll() is None:
        if ckpt.exists():
            try:
                with np.load(ckpt) as z:
                    k = json.loads(str(z["progress"]))["trial"]
            except Exception:  # noqa: BLE001 - being replaced right now
                k = 0
            if k >= 10:
                p.send_signal(signal.SIGKILL)
                killed_at = k
                break
        time.sleep(0.02)
    p.wait(10)
    if killed_at is None:
        pytest.skip("the run finished before it could be killed (machine too fast for this check)")
    assert killed_at < n
    subprocess.run(_train_cmd(run, n, "--resume"), check=True, cwd=ROOT, capture_output=True, timeout=300)
    with np.load(ref / "knowledge.npz") as a, np.load(run / "knowledge.npz") as b:
        assert np.array_equal(a["q"], b["q"]), "resumed run learned a different table"
    assert np.array_equal(np.load(ref / "firmware_table.npy"), np.load(run / "firmware_table.npy"))
    ra = json.loads((ref / "trials.json").read_text())
    rb = json.loads((run / "trials.json").read_text())
    assert [t["success"] for t in ra] == [t["success"] for t in rb]


@pytest.mark.qemu
def test_native_and_qemu_learn_the_same_table_bit_for_bit(tmp_path: Path, native_fw: Path) -> None:
    need(build_dir("stm32") / "mflc_fw.elf", "STM32F405 image")
    trials = int(os.environ.get("MFLC_QEMU_TRIALS", "8"))
    s_nat, r_nat = run_training("d1_subject2_p8m8", "native", trials=trials, out=tmp_path / "nat", progress=False,
                                quiet=True)
    s_q, r_q = run_training("d1_subject2_p8m8", "qemu", trials=trials, out=tmp_path / "qemu", progress=False,
                            quiet=True)
    assert s_nat["trials"] == s_q["trials"] == trials
    assert s_nat["reasons"].get("inverted", 0) >= 1, "schedule too short to include a success"
    assert np.array_equal(np.load(r_nat / "firmware_table.npy"), np.load(r_q / "firmware_table.npy"))
    with np.load(r_nat / "knowledge.npz") as a, np.load(r_q / "knowledge.npz") as b:
        assert np.array_equal(a["q"], b["q"])
    assert s_nat["ticks"] == s_q["ticks"] and s_nat["updates"] == s_q["updates"]


def test_cli_list_and_table_show(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert cli_main(["list"]) == 0
    out = capsys.readouterr().out
    assert "d1_subject2_p4m4" in out and "d1_subject1_constructed" in out
    t = tmp_path / "t.npy"
    np.save(t, (np.arange(165 * 9).reshape(165, 9) % 50).astype(np.int16))
    assert cli_main(["table", "show", str(t), "--png", str(tmp_path / "h.png")]) == 0
    assert (tmp_path / "h.png").exists()


def test_cli_reports_errors_without_a_traceback(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["train", "no_such_experiment"]) == 2
    assert "no experiment" in capsys.readouterr().err
