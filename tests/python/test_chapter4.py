"""Chapter 4 end to end: the compound-function robot (D3) on the seed's map, through the native firmware in
lockstep, with the external tracker (30 Hz, latency, noise, dropouts) and the host's Kalman filter in the loop.

A shortened schedule (docs/STATUS.md gives the figures of the full one, bench/chapter4.py its wall time): goal
training, obstacle training, evaluation tours with the min-merge; the last tour, greedy and without learning,
must reach every goal of the map without a collision. The CLI's evaluation on a map generated from a seed
(``mflc eval --map-seed``) runs the learned knowledge on a map it has never seen, and the STM32F405 image in
QEMU learns the same tables bit for bit.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, build_dir, need
from mflc.learning.rules import quantise

EXP = "d3_compound_robot"
#: the CI schedule: a fifth of the seed's training episodes, three evaluation tours
CI = ["schedule.goal_episodes=150", "schedule.obstacle_episodes=150", "schedule.eval_tours=3"]


def _train(out: Path, firmware: str, *sets: str) -> dict:
    r = subprocess.run([sys.executable, "-m", "mflc.cli", "train", EXP, "--out", str(out), "--no-progress",
                        "--firmware", firmware, *sum((["--set", s] for s in sets), [])],
                       cwd=ROOT, capture_output=True, text=True, timeout=3000)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads((out / "results.json").read_text())


@pytest.fixture(scope="module")
def chapter4(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:
    need(build_dir("native") / "mflc_fw", "native firmware")
    out = tmp_path_factory.mktemp("runs") / EXP / "native"
    res = _train(out, "native", *CI)
    print(f"\nchapter 4 (CI schedule): {res['goals_reached']}/{res['goals']} goals, {res['collisions']} collisions, "
          f"path {res['path_length_m']:.1f} m, min clearance {res['min_clearance_m']}, tracking {res.get('tracking')}")
    return res, out


def test_the_robot_reaches_every_goal_of_the_seeds_map_without_a_collision(chapter4: tuple[dict, Path]) -> None:
    res, _ = chapter4
    assert res["goals"] == 5
    assert res["goals_reached"] == 5, res["final_tour"]
    assert res["collisions"] == 0, res["final_tour"]
    assert res["min_clearance_m"] > 0.0
    # both agents took part: the merger gave actions to the obstacle agent near the cylinders
    tour = res["final_tour"]
    assert sum(t["goal_agent"] for t in tour) > 0 and sum(t["obstacle_agent"] for t in tour) > 0, tour


def test_the_tracker_and_the_filter_were_in_the_loop(chapter4: tuple[dict, Path]) -> None:
    res, _ = chapter4
    t = res["tracking"]
    assert t["ticks"] == res["ticks"]  # every tick sent the filtered pose
    assert t["frames"] > 0.25 * res["ticks"] and t["dropped"] > 0  # 30 Hz frames for a 100 Hz loop, some lost
    assert 0 < t["filtered_rms_m"] < t["raw_rms_m"]


def test_results_and_figures_are_written(chapter4: tuple[dict, Path]) -> None:
    res, out = chapter4
    for k in ("goals_reached", "goals", "collisions", "path_length_m", "min_clearance_m", "phases", "map"):
        assert k in res, k
    assert res["phases"]["goal"]["trials"] == 150 and res["phases"]["eval"]["trials"] == 15
    for f in ("goal_training_paths.png", "obstacle_training_paths.png", "evaluation_path.png",
              "accumulated_reward.png", "value_change.png", "paths.json", "knowledge.npz",
              "firmware_table.npy", "firmware_table_1.npy"):
        assert (out / f).stat().st_size > 0, f
    with np.load(out / "knowledge.npz") as z:
        fw0 = np.load(out / "firmware_table.npy")
        assert np.array_equal(fw0, quantise(z["q_goal"], 12))  # the firmware holds exactly the host's knowledge


def test_eval_on_a_generated_map_from_the_cli(chapter4: tuple[dict, Path], tmp_path: Path) -> None:
    _, out = chapter4
    r = subprocess.run([sys.executable, "-m", "mflc.cli", "eval", EXP, "--knowledge", str(out / "knowledge.npz"),
                        "--trials", "1", "--map-seed", "77", "--out", str(tmp_path)],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["goals"] == 5 and res["trials"] == 5
    assert res["map"] != json.loads((out / "results.json").read_text())["map"]  # another map
    assert 0 <= res["goals_reached"] <= 5 and res["collisions"] >= 0


SHORT = ["schedule.goal_episodes=5", "schedule.obstacle_episodes=5", "schedule.eval_tours=1",
         "schedule.max_decisions=20"]


@pytest.mark.qemu
def test_qemu_image_learns_the_same_tables_bit_for_bit(tmp_path: Path) -> None:
    need(build_dir("native") / "mflc_fw", "native firmware")
    need(build_dir("stm32") / "mflc_fw.elf", "STM32F405 image")
    a = _train(tmp_path / "nat", "native", *SHORT)
    b = _train(tmp_path / "qemu", "qemu", *SHORT)
    assert a["trials"] == b["trials"] == 15 and a["updates"] == b["updates"] > 0
    with np.load(tmp_path / "nat" / "knowledge.npz") as x, np.load(tmp_path / "qemu" / "knowledge.npz") as y:
        assert np.array_equal(x["q_goal"], y["q_goal"]) and np.array_equal(x["q_obstacle"], y["q_obstacle"])
    for f in ("firmware_table.npy", "firmware_table_1.npy"):
        assert np.array_equal(np.load(tmp_path / "nat" / f), np.load(tmp_path / "qemu" / f))
    ta = json.loads((tmp_path / "nat" / "trials.json").read_text())
    tb = json.loads((tmp_path / "qemu" / "trials.json").read_text())
    assert [t["path_length_m"] for t in ta] == [t["path_length_m"] for t in tb]
