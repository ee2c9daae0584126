"""D1 float reference: rewards from raw quantities, recognition, control laws, loader validation, a short learning run."""

from __future__ import annotations

import dataclasses
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

from mflc.errors import ConfigError
from mflc.learning import d1
from mflc.learning.experiment import load_d1

ROOT = Path(__file__).resolve().parents[2]
EXP = ROOT / "experiments"


def _research():
    spec = importlib.util.spec_from_file_location("d1_research", ROOT / "tools" / "d1_research.py")
    mod = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def cfg() -> d1.D1Config:
    return load_d1(EXP / "d1_subject2_p8m8.toml")


def test_all_experiment_files_load():
    names = sorted(p.name for p in EXP.glob("d1_*.toml"))
    assert len(names) == 8
    for n in names:
        c = load_d1(EXP / n)
        rec = d1.Recognition(c)
        assert (rec.n_states, rec.n_actions) == (165, 9)  # Table 2.4: 11 x 15 states, 9 actions = 1485 entries


def test_recognition_nearest_grid_point(cfg):
    rec = d1.Recognition(cfg)
    # x = 0.29 -> grid 0.2 (index 6); omega = -3.1 -> -4 (index 5)
    assert rec.cluster(0.29, -3.1) == 6 * 15 + 5
    # halfway rounds up: x = 0.1 -> 0.2, omega = 1.0 -> 2
    assert rec.cluster(0.1, 1.0) == 6 * 15 + 8
    # clipped to the grid
    assert rec.cluster(-5.0, 99.0) == 0 * 15 + 14
    np.testing.assert_allclose(rec.dx, [-0.2, -0.15, -0.1, -0.05, 0.0, 0.05, 0.1, 0.15, 0.2])


def test_reward_table_2_1_on_hand_made_intervals(cfg):
    r = cfg.reward_r
    assert d1.d1_reward(cfg, d1.Interval(swing_max_rad=2.0, constraint=True), 1.0) == -r
    assert d1.d1_reward(cfg, d1.Interval(swing_max_rad=3.0, over_speed=True), 1.0) == -r
    assert d1.d1_reward(cfg, d1.Interval(swing_max_rad=3.0, captured=True), 1.0) == r
    # increasing swing: +r * dtheta / pi with dtheta = 1.5 rad -> 0.4775
    assert d1.d1_reward(cfg, d1.Interval(swing_max_rad=1.5), 1.0) == pytest.approx(r * 1.5 / math.pi)
    # decreasing swing: 0
    assert d1.d1_reward(cfg, d1.Interval(swing_max_rad=0.9), 1.0) == 0.0
    # renewal limit reached (downward): the file's timeout reward
    assert d1.d1_reward(cfg, d1.Interval(swing_max_rad=0.9, timeout=True), 1.0) == cfg.reward_timeout * r


def test_geometry_thresholds_and_constraints():
    c = load_d1(EXP / "d1_subject3_case3.toml")
    assert d1.swing_angle(math.pi) == 0.0 and d1.swing_angle(0.0) == math.pi
    assert d1.in_capture_region(c, 0.2, -1.0) and not d1.in_capture_region(c, 0.2, -7.0)
    assert d1.is_over_speed(c, 0.1, 7.0) and not d1.is_over_speed(c, 1.0, 7.0)
    assert d1.constraint_hit(c, 0.85, math.pi) == "cart"
    # tip at x = 0 + 0.4 sin(0.4) = 0.156, height 0.4 cos(0.4) = 0.368: inside the top-middle box
    assert d1.constraint_hit(c, 0.0, 0.4) == "tip"
    assert d1.constraint_hit(c, 0.0, -0.4) is None  # the left-hand approach is free
    assert d1.constraint_hit(c, 0.0, 0.0) is None  # upright at x = 0 is reachable
    assert d1.bottom_crossing(3.1, -3.1) and not d1.bottom_crossing(0.1, -0.1)


def test_control_laws_signs(cfg):
    # swing PD pushes toward the target and saturates
    assert d1.swing_pd(cfg, 0.2, 0.0, 0.0) == pytest.approx(cfg.swing_kp_v_per_m * 0.2)
    assert d1.swing_pd(cfg, 5.0, 0.0, 0.0) == cfg.v_limit_v
    # stabiliser: pole leaning to +x -> drive the cart to +x
    assert d1.stabiliser(cfg, 0.0, 0.0, 0.0, 0.1, 0.0) > 0
    # constructed knowledge pumps: best dx has the sign of omega (x = 0)
    q = d1.constructed_knowledge(cfg)
    rec = d1.Recognition(cfg)
    assert rec.dx[int(np.argmax(q[rec.cluster(0.0, 6.0)]))] == pytest.approx(0.2)
    assert rec.dx[int(np.argmax(q[rec.cluster(0.0, -6.0)]))] == pytest.approx(-0.2)


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


def test_loader_rejects_broken_files(tmp_path):
    good = (EXP / "d1_subject2_p8m8.toml").read_text()
    with pytest.raises(ConfigError, match=r"learning\.alpha"):
        load_d1(_write(tmp_path, good.replace("alpha = 0.5", "alpha = 1.5")))
    with pytest.raises(ConfigError, match=r"learning\.gamma: missing"):
        load_d1(_write(tmp_path, good.replace("gamma = 0.3", "")))
    with pytest.raises(ConfigError, match=r"recognition\.dx_axis"):
        load_d1(_write(tmp_path, good.replace("dx_axis = [-0.2, 0.2, 0.05]", "dx_axis = [-0.2, 0.2, 0.07]")))
    with pytest.raises(ConfigError, match=r"decision\.learning_policy"):
        load_d1(_write(tmp_path, good.replace('learning_policy = "roulette"', 'learning_policy = "softmax"')))
    with pytest.raises(ConfigError, match=r"constraints\.tip_boxes\[0\]"):
        load_d1(_write(tmp_path, good.replace("tip_boxes = []", "tip_boxes = [[0.3, 0.1, 0.0, 0.5]]")))
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_d1(_write(tmp_path, good + "\n[[[broken"))
    with pytest.raises(ConfigError, match="file not found"):
        load_d1(tmp_path / "nope.toml")


def test_target_guard_interval(tmp_path):
    good = (EXP / "d1_subject2_p8m8.toml").read_text()
    line = next(ln for ln in good.splitlines() if ln.startswith("target_guard_margin_m"))
    # a margin shrinks the cart interval (-0.8, 0.8); an explicit interval wins over it
    c = load_d1(_write(tmp_path, good.replace(line, "target_guard_margin_m = 0.1")))
    assert d1.target_interval(c) == pytest.approx((-0.7, 0.7))
    assert d1.guard_target(c, 0.95) == pytest.approx(0.7) and d1.guard_target(c, 0.3) == 0.3
    c = load_d1(_write(tmp_path, good.replace(line, "target_guard_margin_m = 0.1\ntarget_interval_m = [-0.5, 0.2]")))
    assert d1.target_interval(c) == (-0.5, 0.2) and d1.guard_target(c, -0.9) == -0.5
    from mflc.learning.d1_params import firmware_params, unpack_pair

    assert unpack_pair(firmware_params(c)["d1_target_range"]) == (-500, 200)
    off = load_d1(_write(tmp_path, good.replace(line, "target_guard_margin_m = 0.0")))
    assert d1.target_interval(off) is None and firmware_params(off)["d1_target_range"] == 0
    assert d1.guard_target(off, 0.95) == 0.95
    with pytest.raises(ConfigError, match=r"target_guard_margin_m: 0.8 m leaves no target"):
        load_d1(_write(tmp_path, good.replace(line, "target_guard_margin_m = 0.8")))
    with pytest.raises(ConfigError, match=r"constraints\.target_interval_m"):
        load_d1(_write(tmp_path, good.replace(line, line + "\ntarget_interval_m = [0.3, 0.1]")))
    with pytest.raises(ConfigError, match=r"target interval: 0.0005"):
        firmware_params(load_d1(_write(tmp_path, good.replace(line, line + "\ntarget_interval_m = [-0.3, 0.0005]"))))


def test_short_learning_run_improves_p8m8():
    """P8M8, constructed knowledge: roulette for 120 trials, then greedy; the greedy phase must beat the start."""
    research = _research()
    cfg = dataclasses.replace(load_d1(EXP / "d1_subject2_p8m8.toml"), total_time_s=2200.0, learning_time_s=1500.0)
    # the stand-in plant (same equations as hil_sim's, checked below) keeps this test at a few seconds
    res = d1.run_experiment(cfg, research.make_plant(cfg, "fast"))
    first = res.rate(cfg.learning_policy, first=50)
    greedy = res.rate(cfg.eval_policy)
    assert res.count(cfg.eval_policy) >= 30
    assert greedy >= 0.9 > first
    assert greedy > first + 0.4
    assert res.violations(cfg.eval_policy) <= 1
    assert not np.array_equal(res.q_initial, res.q_final)  # eq. 2.2 changed the knowledge


def test_fast_plant_matches_hil_plant():
    research = _research()
    cp = pytest.importorskip("hil_sim.plants.cart_pendulum")
    cfg = load_d1(EXP / "d1_subject1_constructed.toml")
    fast, real = research.make_plant(cfg, "fast"), research.make_plant(cfg, "hil")
    assert isinstance(real, cp.CartPendulum)
    st = [0.0, 0.0, math.pi - 0.3, 0.0]
    fast.reset(options={"state": st})
    real.reset(options={"state": st})
    for k in range(300):
        v = 20.0 * math.sin(0.06 * k)
        a = fast.step(v)[0]
        b = real.step(v)[0]
    np.testing.assert_allclose(a, b, atol=1e-4)


def test_greedy_rehearsal_schedule():
    """From greedy_rehearsal_from of the learning phase on, every greedy_rehearsal_every-th trial is greedy; the
    learning phase still ends at learning_trials or learning_time_s (whichever first), episodes at
    episodes_learning; the firmware adapter plans the same policies and counts rehearsals as learning trials."""
    c = dataclasses.replace(load_d1(EXP / "d1_subject2_p4m4.toml"), greedy_rehearsal_from=0.5, greedy_rehearsal_every=2,
                            greedy_rehearsal_all_from=1.0)
    assert (c.learning_trials, c.learning_time_s) == (120, 2000.0)
    pol = [d1.trial_policy(c, k, 0.0) for k in range(130)]
    assert set(pol[:60]) == {"roulette"}
    assert pol[60:120] == ["roulette", "greedy"] * 30
    assert set(pol[120:]) == {"greedy"}
    # the time cap: half of 2000 s is reached before trial 60, the phase ends at 2000 s
    assert d1.trial_policy(c, 11, 1000.0) == "greedy" and d1.trial_policy(c, 11, 999.0) == "roulette"
    assert d1.trial_policy(c, 10, 1999.0) == "roulette" and d1.trial_policy(c, 10, 2000.0) == "greedy"
    # from greedy_rehearsal_all_from on, every trial of the learning phase is greedy (it ends in greedy operation)
    ramp = dataclasses.replace(c, greedy_rehearsal_all_from=0.8)
    pol = [d1.trial_policy(ramp, k, 0.0) for k in range(130)]
    assert set(pol[:60]) == {"roulette"} and pol[60:96] == ["roulette", "greedy"] * 18
    assert set(pol[96:]) == {"greedy"}
    assert d1.trial_policy(ramp, 10, 1600.0) == "greedy" and d1.trial_policy(ramp, 10, 1599.0) == "roulette"
    assert load_d1(EXP / "d1_subject1_random.toml").greedy_rehearsal_all_from == 1.0  # subject 1: never
    off = dataclasses.replace(c, greedy_rehearsal_every=0)
    assert [d1.trial_policy(off, k, 0.0) for k in range(130)] == ["roulette"] * 120 + ["greedy"] * 10
    ep = dataclasses.replace(load_d1(EXP / "d1_subject1_random.toml"), greedy_rehearsal_from=0.75,
                             greedy_rehearsal_every=4)
    pol = [d1.trial_policy(ep, k, 0.0) for k in range(ep.episodes_learning + ep.episodes_eval)]
    assert pol.count("greedy") == 500 // 4 + 300 and pol[1503] == "greedy" and pol[1499] == "roulette"

    from mflc.designs.base import Progress
    from mflc.designs.d1 import D1, summarise

    d = D1(c)
    prog = Progress(experiment=c.name, seed=c.seed)
    plans = [d.plan(k, prog) for k in range(130)]
    assert [p.policy for p in plans] == [d1.trial_policy(c, k, 0.0) for k in range(130)]
    assert all(p.learn for p in plans)
    trials = [{"k": k, "policy": d1.trial_policy(c, k, 0.0), "phase": "learning" if k < 120 else "eval",
               "success": k % 3 == 0, "reason": "inverted", "duration_s": 1.0, "violations": 0} for k in range(130)]
    prog.trials = trials
    s = summarise(c, prog, 1.0, "native")
    assert (s["trials_learning"], s["trials_greedy"]) == (120, 10)
    assert s["success_rate_greedy"] == pytest.approx(np.mean([k % 3 == 0 for k in range(120, 130)]))
