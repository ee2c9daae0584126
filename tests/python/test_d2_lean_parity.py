"""Parity of the firmware's D2 lean design (firmware/app/design_d2_lean.c, core/control_d2.c) with its float
reference (host/mflc/learning/d2_lean.py), decision for decision, as test_d1_parity does for D1.

* Selection: on int16 tables with ties, for several MODE seeds and every policy, the (theta_T, V_out) pairs the
  firmware selects are the reference's (mflc.learning.policy: PCG32, the flattened-table policies, table 0 first).
* Control (shadow coupling): one plant driven by the firmware's commands; the reference controller sees the very
  same measurements each tick: the same phase every tick (ACT_CART flags PHASE), the same volts within the
  0.01 V of ACT_CART (+ fixed-point rounding).
* Learning: the first trials of a target through the firmware and through the float reference
  (run_reference: the same draws from the same seeds, the same rule): the same selections trial by trial, the
  same outcomes.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, build_dir, need
from mflc import designs
from mflc.learning import d2_lean as L
from mflc.learning.policy import mode_rng
from mflc.link.client import open_firmware
from mflc.protocol import messages as M

EXP = ROOT / "experiments" / "d2_lean_rapid_position.toml"
POLICIES = {"greedy": M.Policy.GREEDY, "epsilon": M.Policy.EPSILON_GREEDY, "roulette": M.Policy.ROULETTE}


@pytest.fixture()
def lean():
    """(design, firmware client, cart rig) with the experiment's parameters in the native firmware."""
    from hil_sim.rigs import CART
    from mflc.training import Trainer

    need(build_dir("native") / "mflc_fw", "native firmware")
    d = designs.load(EXP)
    fw = open_firmware(f"native:{build_dir('native') / 'mflc_fw'}")
    try:
        rig = CART.open(fw, d.rig_spec(), seed=d.seed)
        tr = Trainer(d, fw, rig=rig)
        tr.configure_firmware()
        yield d, fw, rig, tr
    finally:
        fw.close()


def _records(fw, rig, policy: str, epsilon: float, seed: int) -> tuple[int, int]:
    """One operation's selections (flat indices of table 0 and table 1) as the firmware's records report them."""
    fw.set_mode(M.Mode.LOCKSTEP, POLICIES[policy], epsilon=epsilon, seed=seed, wait=False)
    fw.episode(1, 0, (0.5, 0.0))
    rig.reset(options={"state": [0.0, 0.0, 0.0, 0.0]})
    rig.tick()
    fw.episode(2, 0, (0.5, 0.0), wait=False)
    exps = rig.tick(apply=False).experiences
    e0 = next(e for e in exps if e.table_id == 0)
    nv = 6
    return e0.state * nv + e0.action, e0.next_state * nv + e0.next_action


def test_selection_matches_the_float_reference(lean) -> None:
    d, fw, rig, tr = lean
    rng = np.random.default_rng(7)
    for trial in range(6):
        # tables with plenty of ties: values on a coarse grid, some negative
        d.q_acc[0] = rng.integers(-2, 3, size=d.shape) * 0.25
        d.q_dec[0] = rng.integers(-2, 3, size=d.shape) * 0.25
        tr.push_knowledge()
        for policy, eps in (("greedy", 0.0), ("epsilon", 0.4), ("epsilon", 1.0), ("roulette", 0.0)):
            for seed in (1, 12345, 0xDEADBEEF):
                got = _records(fw, rig, policy, eps, seed)
                cfg = dataclasses.replace(d.cfg, epsilon=eps)
                r = mode_rng(seed)
                want = (L.select(cfg, d.q_acc[0], policy, r), L.select(cfg, d.q_dec[0], policy, r))
                assert got == want, (trial, policy, eps, seed)


def test_control_matches_the_float_reference_tick_by_tick(lean) -> None:
    d, fw, rig, tr = lean
    cfg = d.cfg
    nv = d.shape[1]
    for sel in ((cfg.theta.index(0.1), 5, cfg.theta.index(-0.15), 3), (cfg.theta.index(-0.6), 2, cfg.theta.index(0.05), 4),
                (cfg.theta.index(0.0), 0, cfg.theta.index(0.3), 1)):
        d.q_acc[0] = 0.0
        d.q_dec[0] = 0.0
        d.q_acc[0][sel[0], sel[1]] = 1.0  # the greedy selection is this pair
        d.q_dec[0][sel[2], sel[3]] = 1.0
        tr.push_knowledge()
        fw.set_mode(M.Mode.LOCKSTEP, M.Policy.GREEDY, seed=1, wait=False)
        fw.episode(1, 0, (0.5, 0.0))
        rig.reset(options={"state": [0.0, 0.0, 0.0, 0.0]})
        ref = L.LeanController(cfg)
        ref.start(cfg.theta.value(sel[0]), cfg.vout.value(sel[1]), cfg.theta.value(sel[2]), cfg.vout.value(sel[3]))
        phases = []
        for k in range(600):
            t = rig.tick()
            x, xd, th, w = rig.measured
            v_ref, ph_ref = ref.step(round(x * 1e4) * 1e-4, round(xd * 1e3) * 1e-3, round(th * 1e4) * 1e-4,
                                     round(w * 1e3) * 1e-3)
            ph_fw = (t.act.flags & M.ActCartFlags.PHASE) >> M.ACT_CART_FLAGS_PHASE_SHIFT
            assert ph_fw == ph_ref, (sel, k)
            assert abs(t.act.volts_si - v_ref) <= 0.011, (sel, k, t.act.volts_si, v_ref)
            phases.append(ph_fw)
        # the operation ran its phases (a zero budget skips its phase at once)
        assert phases[-1] == L.HOLD
        assert (L.ACCEL in phases) == (sel[1] > 0) and (L.DECEL in phases) == (sel[3] > 0)
        fw.episode(2, 0, wait=False)
        rig.tick(apply=False)
        _ = nv


def test_learning_replays_the_float_reference(tmp_path: Path) -> None:
    need(build_dir("native") / "mflc_fw", "native firmware")
    n = 25
    sets = ["schedule.targets_m=[0.5]", f"schedule.trials_per_target={n}", "schedule.eval_trials=0"]
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "mflc.cli", "train", str(EXP), "--out", str(out), "--no-progress",
                        *sum((["--set", s] for s in sets), [])], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    fw_trials = json.loads((out / "trials.json").read_text())
    d = designs.load(EXP, overrides=sets)
    from hil_sim.rigs import CART

    from hil_sim.bridge import sensor_seed
    from hil_sim.rigs import sensor_model

    plant = CART.plant(d.rig_spec(), seed=d.seed)
    sensors = sensor_model(d.rig_spec().get("sensors"), 4, d.seed)  # the file's sensor model, as the rig's
    seen: list[tuple[tuple[int, int, int, int], L.Outcome]] = []
    real = L.run_operation

    def recording(cfg, p, x_t, sel, *rest):  # noqa: ANN001, ANN002, ANN202
        out_, trace = real(cfg, p, x_t, sel, *rest)
        seen.append((sel, out_))
        return out_, trace

    L.run_operation = recording
    try:
        ref = L.run_reference(d.cfg, plant, seed=d.seed, trials_per_target=n, sensors=sensors,
                              sensor_seed=sensor_seed)[0]
    finally:
        L.run_operation = real
    th, vo = d.cfg.theta, d.cfg.vout
    assert len(fw_trials) == n
    for k, (rec, (sel, o)) in enumerate(zip(fw_trials, seen)):
        got = (th.index(rec["theta_t1"]), vo.index(rec["v_out1"]), th.index(rec["theta_t2"]), vo.index(rec["v_out2"]))
        assert got == sel, k
        assert rec["success"] == o.success, k
        if not rec["guard"]:  # the float reference does not model the firmware's guard (safe output beyond it)
            assert abs(rec["final_x_m"] - o.final_x_m) < 2e-3, k
    assert sum(not r["guard"] for r in fw_trials) >= n // 2  # most trials compared to the millimetre
    with np.load(out / "knowledge.npz") as z:
        np.testing.assert_allclose(z["q_acc"][0], ref["q_acc"], atol=5e-3)
        np.testing.assert_allclose(z["q_dec"][0], ref["q_dec"], atol=5e-3)
