"""Chapter 3.2 end to end: rapid position control of the cart-pendulum (D2 lean), full schedule, through the native
firmware in lockstep.

The issue's targets, per target x_T of fig. 3.10: the greedy operation after learning ends within 0.05 m of x_T
(the seed reports about +-0.1 m) and stabilises (docs/ASSUMPTIONS.md, "D2 lean": |x - x_T| <= 0.05 m and
|theta| <= 0.05 rad from then to the end of the operation, at least 1 s) no later than the seed's Table 3.3 time
for that target. Writes bench/results/chapter3_2.json (wall time, real-time factor: figures, never asserted).
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, build_dir, need
from mflc.designs.d2_lean import SEED_TABLE_3_3

pytestmark = pytest.mark.slow  # the seed's full schedules: pytest -m "not slow" leaves them out

EXP = "d2_lean_rapid_position"


@pytest.fixture(scope="module")
def chapter3_2(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:
    need(build_dir("native") / "mflc_fw", "native firmware")
    runs = Path(os.environ.get("MFLC_CHAPTER3_RUNS", tmp_path_factory.mktemp("runs")))
    out = runs / EXP / "native"
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "mflc.cli", "train", EXP, "--out", str(out), "--no-progress"],
                       cwd=ROOT, capture_output=True, text=True, timeout=3000)
    wall = time.perf_counter() - t0
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((out / "results.json").read_text())
    sys.path.insert(0, str(ROOT / "bench"))
    from common import cartpole_rate  # the reference rate of every speed figure, measured right after the run

    ref = cartpole_rate()
    bench = ROOT / "bench" / "results"
    bench.mkdir(parents=True, exist_ok=True)
    (bench / "chapter3_2.json").write_text(json.dumps({
        "benchmark": "chapter3_2_training",
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                    "python": platform.python_version()},
        "timestamp": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "results": [{"what": f"{EXP}, full schedule ({res['trials']} trials), native firmware, wall time",
                     "value": wall, "unit": "s", "on": "native"},
                    {"what": f"{EXP} simulated seconds per wall second", "value": res["sim_seconds_per_wall_second"],
                     "unit": "x", "on": "native"},
                    {"what": "Gymnasium CartPole-v1 bare steps per second (reference rate, same run)", "value": ref,
                     "unit": "1/s", "on": "host"},
                    {"what": f"{EXP} lockstep ticks per second / CartPole-v1 steps per second",
                     "value": res["ticks"] / res["wall_time_s"] / ref, "unit": "ratio", "on": "native"}],
    }, indent=2))
    print(f"\nchapter 3.2 through the native firmware: {wall:.0f} s wall, "
          f"{res['sim_seconds_per_wall_second']:.0f}x real time")
    for t in res["targets"]:
        print(f"  x_T {t['x_T']:+.1f}: error {t['final_error_m']:.3f} m, stabilised "
              f"{t['stabilise_s']} s (seed {t['seed_table_3_3']['stabilise_s']} s), accel "
              f"({t['theta_T_accel']:+.3f} rad, {t['v_out_accel']:.0f} V), decel ({t['theta_T_decel']:+.3f} rad, "
              f"{t['v_out_decel']:.0f} V), success in the last 50 learning trials {t['success_rate_last_50']:.2f}")
    return res, out


@pytest.mark.parametrize("x_t", sorted(SEED_TABLE_3_3))
def test_greedy_operation_reaches_the_target(chapter3_2: tuple[dict, Path], x_t: float) -> None:
    res, _ = chapter3_2
    t = next(t for t in res["targets"] if abs(t["x_T"] - x_t) < 1e-9)
    assert t["final_error_m"] <= 0.05, t


@pytest.mark.parametrize("x_t", sorted(SEED_TABLE_3_3))
def test_greedy_operation_is_as_rapid_as_the_seeds(chapter3_2: tuple[dict, Path], x_t: float) -> None:
    res, _ = chapter3_2
    t = next(t for t in res["targets"] if abs(t["x_T"] - x_t) < 1e-9)
    assert t["stabilise_s"] is not None and t["stabilise_s"] <= SEED_TABLE_3_3[x_t][4], t


def test_results_and_figures_are_written(chapter3_2: tuple[dict, Path]) -> None:
    res, out = chapter3_2
    assert res["design"] == "D2_LEAN" and res["trials"] == 5 * 551
    for t in res["targets"]:
        for k in ("x_T", "final_error_m", "stabilise_s", "theta_T_accel", "theta_T_decel", "v_out_accel",
                  "v_out_decel", "success_rate_last_50"):
            assert k in t, k
        assert -1.0 <= t["theta_T_accel"] <= 1.0 and 0.0 <= t["v_out_accel"] <= 100.0
    for f in ("final_positions.png", "pendulum_angle.png", "cart_trajectory.png", "greedy_traces.json",
              "knowledge.npz", "firmware_table.npy", "firmware_table_1.npy"):
        assert (out / f).stat().st_size > 0, f
    traces = json.loads((out / "greedy_traces.json").read_text())
    assert sorted(float(k) for k in traces) == sorted(SEED_TABLE_3_3)


SHORT = ["schedule.targets_m=[0.5, -0.3]", "schedule.trials_per_target=10", "schedule.eval_trials=1"]


def _train(out: Path, firmware: str, *sets: str) -> dict:
    r = subprocess.run([sys.executable, "-m", "mflc.cli", "train", EXP, "--out", str(out), "--no-progress",
                        "--firmware", firmware, *sum((["--set", s] for s in sets), [])],
                       cwd=ROOT, capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads((out / "results.json").read_text())


@pytest.mark.qemu
def test_qemu_image_learns_the_same_tables_bit_for_bit(tmp_path: Path) -> None:
    """A shortened schedule (2 targets x 10 learning trials + 1 greedy) natively and on the STM32F405 image."""
    need(build_dir("native") / "mflc_fw", "native firmware")
    need(build_dir("stm32") / "mflc_fw.elf", "STM32F405 image")
    a = _train(tmp_path / "nat", "native", *SHORT)
    b = _train(tmp_path / "qemu", "qemu", *SHORT)
    assert a["trials"] == b["trials"] == 22 and a["updates"] == b["updates"] > 0
    with np.load(tmp_path / "nat" / "knowledge.npz") as x, np.load(tmp_path / "qemu" / "knowledge.npz") as y:
        assert np.array_equal(x["q_acc"], y["q_acc"]) and np.array_equal(x["q_dec"], y["q_dec"])
        assert np.any(x["q_acc"] != 0), "nothing was learned"
    for f in ("firmware_table.npy", "firmware_table_1.npy"):
        assert np.array_equal(np.load(tmp_path / "nat" / f), np.load(tmp_path / "qemu" / f))
    ta = json.loads((tmp_path / "nat" / "trials.json").read_text())
    tb = json.loads((tmp_path / "qemu" / "trials.json").read_text())
    assert [t["final_x_m"] for t in ta] == [t["final_x_m"] for t in tb]


# encoder-like noise of the real-time evaluation (docs/ASSUMPTIONS.md, "D2 lean": sensors while learning)
NOISE = ["sensors.noise_std=[0.0005, 0.005, 0.001, 0.01]"]


@pytest.mark.qemu
def test_learned_knowledge_in_real_time_on_the_qemu_image(chapter3_2: tuple[dict, Path], tmp_path: Path) -> None:
    """Real operation as the seed's real machine: the knowledge learned above on the STM32F405 image free-running at
    100 Hz on its own clock, encoder noise and the model's tick of latency, the plant on the firmware's clock
    (`run_realtime(plant_clock="firmware")`, docs/HIL.md): every target within 0.1 m, nearly every reading used in
    the tick it was meant for."""
    need(build_dir("stm32") / "mflc_fw.elf", "STM32F405 image")
    _, trained = chapter3_2
    out = tmp_path / "rt"
    r = subprocess.run([sys.executable, "-m", "mflc.cli", "eval", EXP, "--knowledge", str(trained / "knowledge.npz"),
                        "--firmware", "qemu", "--trials", "1", "--realtime", "5", "--out", str(out),
                        *sum((["--set", s] for s in NOISE), [])],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((out / "results.json").read_text())
    trials = json.loads((out / "trials.json").read_text())
    print("\nreal time on the QEMU image, noise and latency on, the plant on the firmware's clock:")
    for t, tr in zip(res["targets"], trials, strict=True):
        rt = tr["realtime"]
        print(f"  x_T {t['x_T']:+.1f}: final x {t['final_x_m']:+.3f} m (error {t['final_error_m']:.3f} m), "
              f"{rt['periods']} periods ({rt['wall_periods']} on the wall clock), {rt['answered']}/{rt['sent']} readings used, {rt['repeated']} ticks on a "
              f"reading already used, reading used {rt['age_median_ms']:.1f} ms after sending (p99 "
              f"{rt['age_p99_ms']:.1f})")
        assert rt["plant_clock"] == "firmware" and rt["periods"] == 500, rt
        assert t["final_error_m"] <= 0.1, t
        assert rt["answered"] >= 0.9 * rt["sent"], rt
