"""Chapter 3.3 through the firmware: the drone among obstacles (D2 drone), learning through MAVLink.

* The experiment file is data and bad geometry is refused by name before anything runs (an obstacle over the start
  or a target, a target outside the state range); a vehicle URL that does not answer is a clear error.
* The MAVLink path: firmware -> ACT_DRONE -> SET_ATTITUDE_TARGET -> the built-in vehicle -> ATTITUDE +
  LOCAL_POSITION_NED -> HIL_DRONE, as encoded MAVLink 2 frames, in-process and over loopback UDP: the same
  trajectory and the same knowledge bit for bit.
* Sparse tables: the fill is reported; the firmware's tables equal the host's knowledge (content CRC, read back);
  a table that would overflow its slot stops the run with TableFullError, never a silent loss.
* Selection parity: the firmware's three draws (roll, pitch, yaw, in that order, epsilon-greedy) are the float
  reference's (mflc.learning.policy: PCG32) for several seeds.
* Learning: CI's schedule (six targets, 300 episodes each) through the firmware reaches and holds all six with no
  collision (test_greedy_evaluation_*), and its knowledge of T3 flown in real time is watched by a MAVLink client;
  the float reference on a short schedule (150 episodes, T3) reaches the goal, more often as it goes on, and settles
  with knowledge whose greedy flight holds it (test_float_reference_*); settling ends a target's learning at its
  first greedy episode on fixed knowledge that reaches it, and the evaluation flies that episode again
  (test_settling_*, test_the_firmware_settles_*).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, build_dir, need
from netutil import free_port
from mflc import designs
from mflc.errors import ConfigError, LinkTimeoutError, TableFullError
from mflc.learning import d2_drone as L
from mflc.learning.policy import epsilon_greedy, mode_rng
from mflc.learning.rules import quantise
from mflc.link.client import open_firmware
from mflc.protocol import messages as M

EXP = ROOT / "experiments" / "d2_drone_obstacles.toml"


def _fw():
    need(build_dir("native") / "mflc_fw", "native firmware")
    return open_firmware(f"native:{build_dir('native') / 'mflc_fw'}")


def _trainer(fw, *sets: str, max_trials: int | None = None):
    from mflc.training import Trainer

    d = designs.load(EXP, overrides=list(sets))
    tr = Trainer(d, fw, max_trials=max_trials)
    tr.configure_firmware()
    return d, tr


# ------------------------------------------------------------------------------------------------ the file
def test_experiment_file_is_the_seeds() -> None:
    d = designs.load(EXP)
    c = d.cfg
    assert d.key == "D2_DRONE" and d.rig_kind == "drone"
    assert (c.x_axis, c.y_axis, c.v_axis, c.angle_axis) == ((-10, 10, 2), (-10, 10, 2), (-10, 10, 2), (-0.25, 0.25, 0.05))
    assert c.n_states == 11 ** 4 and c.angle.n == 11 and (c.alpha, c.gamma) == (0.5, 0.3)
    assert len(c.targets) == 6 and len(c.obstacles) == 4 and all(o[2] == 1.0 for o in c.obstacles)
    assert c.episode_time_s == 30 and c.renew_s == 1 and c.reward_fail == -2 and c.capture_m == 1
    assert c.episodes_per_target * len(c.targets) == 3000
    assert [t.sparse for t in d.tables] == [True, True, True]


@pytest.mark.parametrize("override, what", [
    ("arena.obstacles=[[0.3, 0.0, 1.0]]", "overlaps arena.start"),
    ("arena.obstacles=[[6.0, 0.5, 1.0]]", "overlaps arena.targets[0]"),
    ("arena.targets=[[12.0, 0.0]]", "arena.targets[0]: (12, 0) m is outside the state range"),
    ("arena.start=[0.0, -11.0]", "arena.start"),
    ("arena.targets=[[0.5, 0.0]]", "within control.capture_m of the start"),
    ("arena.obstacles=[[1.0, 1.0]]", "arena.obstacles[0]: must be [x, y, diameter]"),
    ("mavlink.transport='tcp'", "mavlink.transport"),
])
def test_bad_geometry_is_refused_by_name(override: str, what: str) -> None:
    with pytest.raises(ConfigError, match=what.replace("[", r"\[").replace("]", r"\]").replace("(", r"\(")
                       .replace(")", r"\)")):
        designs.load(EXP, overrides=[override])


def test_a_vehicle_that_does_not_answer_is_a_clear_error() -> None:
    from hil_sim.bridge import DroneBridge

    port = free_port()

    class _NoFirmware:
        on_text = None

    with pytest.raises(LinkTimeoutError, match="no MAVLink HEARTBEAT"):
        DroneBridge(f"udpin:127.0.0.1:{port}", _NoFirmware(), connect_timeout_s=0.5)  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------------ reward and rule
def test_actions_count_from_the_level_angle_and_the_hash_says_so() -> None:
    """Action 0 of each knowledge is 0 rad, then -0.05, +0.05, ... (firmware/core/discretise.h
    disc_centre_out_bin); the tables' disc_hash carries the order, so a grid-order table is refused."""
    from mflc.learning.recognition import ORDER_CENTRE_OUT, ORDER_GRID, centre_out_bin, disc_hash

    c = designs.load(EXP).cfg
    assert [round(c.action_angle(i), 3) for i in range(4)] == [0.0, -0.05, 0.05, -0.1]
    assert sorted(round(c.action_angle(i), 3) for i in range(11)) == [round(v, 3) for v in c.angle.values()]
    assert all(c.angle_action(c.action_angle(i)) == i for i in range(11))
    assert [centre_out_bin(4, i) for i in range(4)] == [2, 1, 3, 0]
    want = disc_hash(list(c.axes), [c.angle], ORDER_CENTRE_OUT)
    assert {t.disc_hash for t in designs.load(EXP).tables} == {want}
    assert want != disc_hash(list(c.axes), [c.angle], ORDER_GRID)


def test_reward_and_rule_are_eq_3_3_to_3_5() -> None:
    c = designs.load(EXP).cfg
    assert L.reward(c, 5.0, 3.0) == pytest.approx((5 - 3 + 1) / 3)  # came 2 m closer, 3 m away
    assert L.reward(c, 5.0, 6.0) == 0.0  # 1 m further: nothing
    assert L.reward(c, 1.5, 0.0) == pytest.approx(2.5 / 0.1)  # on the target: d_s' bounded by min_distance_m
    q = np.zeros((3, 11))
    q[1] = np.arange(11)
    L.q_update(c, q, 0, 4, 1.0, 1)
    assert q[0, 4] == pytest.approx(0.5 * (1.0 + 0.3 * 10))  # (1 - alpha) 0 + alpha (rew + gamma Qmax)
    L.q_update(c, q, 0, 4, -2.0, None)
    assert q[0, 4] == pytest.approx(0.5 * 2.0 + 0.5 * -2.0)  # terminal: no bootstrap


# ------------------------------------------------------------------------------------------------ MAVLink path
def _short_run(fw, transport: str, n: int = 4, *sets: str):
    d, tr = _trainer(fw, f"mavlink.transport='{transport}'", f"schedule.episodes_per_target={n}",
                     "schedule.settle_episodes=0", *sets, max_trials=n + 1)  # every episode exploring, learning online
    traces = []

    class Trace:
        wants_ticks = True

        def on_start(self, t): ...
        def on_trial(self, t, r): ...
        def on_boundary(self, t): ...
        def on_end(self, t): ...

        def on_tick(self, t, tick):
            traces.append(tuple(tick.obs) + (tuple(tick.act.att),))

    tr.callbacks.append(Trace())
    tr._tick_callbacks.append(tr.callbacks[-1])
    prog = tr.run()
    tr.verify_tables()
    frames = tr.rig.frames_in
    tr.rig.close()
    return d, prog, traces, frames, tr


def test_inproc_and_udp_give_the_same_trajectory_bit_for_bit() -> None:
    runs = {}
    for transport in ("inproc", "udp"):
        fw = _fw()
        try:
            runs[transport] = _short_run(fw, transport)
        finally:
            fw.close()
    (da, pa, ta, fa, _), (db, pb, tb, fb, _) = runs["inproc"], runs["udp"]
    assert len(ta) > 300 and ta == tb  # every tick's decoded telemetry and the firmware's angles
    assert fa == fb >= 2 * len(ta)  # ATTITUDE + LOCAL_POSITION_NED each tick, decoded from MAVLink 2 frames
    assert [r["reason"] for r in pa.trials] == [r["reason"] for r in pb.trials]
    assert np.array_equal(da.q, db.q) and np.any(da.q != 0)
    assert pa.updates == pb.updates > 0


@pytest.mark.parametrize("initial_q", [0.0, 1.5])
def test_sparse_fill_is_reported_and_the_firmware_holds_the_knowledge(initial_q: float) -> None:
    """The tables as the host holds them, quantised, are the firmware's (absent states read the initial knowledge,
    the sparse default value); the fill counts the rows that differ from it."""
    fw = _fw()
    try:
        d, prog, _, _, tr = _short_run(fw, "inproc", 6, f"learning.initial_q={initial_q}")
        fill = prog.extra["sparse_fill"]
        cap = tr.sparse_capacity()
        assert cap == 16384 // 24 == 682  # firmware/app/app.h: APP_SLOT_BYTES / (a uint16 state + 11 int16 entries)
        dflt = int(quantise(initial_q, 12))
        for t in range(3):
            img = d.table_image(t)
            assert img[0, 0] == dflt  # a state never visited
            rows = int(np.count_nonzero(np.any(img != dflt, axis=1)))
            assert fill[str(t)]["records"] == rows > 0 and fill[str(t)]["peak_records"] >= rows
            assert fill[str(t)]["capacity"] == cap
            # read back: the firmware's sparse records are the host's quantised knowledge, entry for entry
            assert np.array_equal(fw.pull_sparse_table(t, rows, d.n_states, d.n_actions, dflt), img)
    finally:
        fw.close()


@pytest.mark.parametrize(("settle", "match"), [
    (0, r"sparse table 0 is full \(3 records of 3\)"),  # an update online that needs a 4th record
    (20, r"table 0 has \d+ rows that differ from the default, the firmware's sparse slot holds 3 records"),  # a push
])
def test_a_full_sparse_table_stops_the_run_with_a_clear_error(settle: int, match: str) -> None:
    fw = _fw()
    try:
        d, tr = _trainer(fw, "schedule.episodes_per_target=20", f"schedule.settle_episodes={settle}", max_trials=20)
        tr.sparse_capacity = lambda: 3  # type: ignore[method-assign]  # a firmware with a 3-record slot
        with pytest.raises(TableFullError, match=match):
            tr.run()
    finally:
        fw.close()


# ------------------------------------------------------------------------------------------------ selection parity
@pytest.mark.parametrize("seed", [1, 7, 1234, 99991])
def test_three_draws_are_the_references(seed: int) -> None:
    """One decision from known tables: the firmware's roll, pitch, yaw indices are the reference's draws."""
    fw = _fw()
    try:
        d, tr = _trainer(fw)
        rng = np.random.default_rng(seed)
        s0 = L.state_index(d.cfg, *d.cfg.start, 0.0, 0.0)
        for t in range(3):
            d.q[0, t, s0] = rng.integers(-4, 5, d.n_actions) * 0.25  # ties on purpose
        tr.push_knowledge()
        rig = tr.rig
        eps = 0.5
        fw.set_mode(M.Mode.LOCKSTEP, M.Policy.EPSILON_GREEDY, epsilon=eps, seed=seed, wait=False)
        fw.episode(1, 0, d.cfg.targets[0])
        rig.reset(options={"position": list(d.cfg.start), "altitude_m": 1.0})
        tick = rig.tick()
        assert tick.act.flags & M.ActDroneFlags.DECISION
        got = [d.cfg.angle_action(a) for a in tick.act.att_si]
        ref = mode_rng(seed)
        want = [epsilon_greedy(ref, [int(v) for v in quantise(d.q[0, t, s0], 12)], eps)[0] for t in range(3)]
        assert got == want
        rig.close()
    finally:
        fw.close()


# ------------------------------------------------------------------------------------------------ learning
@pytest.fixture(scope="module")
def ci_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """CI's schedule: all six targets, 300 learning episodes each of which the last 50 settle (the file's 500
    do not fit CI's time; the bench measures them: docs/BENCHMARKS.md, chapter 3.3), through the firmware in
    process, once for the tests that read it: (run directory, the CLI's output)."""
    need(build_dir("native") / "mflc_fw", "native firmware")
    out = tmp_path_factory.mktemp("ci") / "runs" / "d2_drone_obstacles" / "inproc"
    r = subprocess.run([sys.executable, "-m", "mflc.cli", "train", str(EXP), "--out", str(out), "--no-progress",
                        "--firmware", "inproc", "--set", f"schedule.episodes_per_target={CI_EPISODES}"],
                       cwd=ROOT, capture_output=True, text=True, timeout=3000)
    assert r.returncode == 0, r.stderr[-3000:]
    return out, r.stdout


def test_greedy_evaluation_reaches_and_holds_all_six_targets(ci_run: tuple[Path, str], tmp_path: Path) -> None:
    """The must-show of chapter 3.3 on CI's schedule (seed 33, lockstep: the same figures on every machine): the
    greedy evaluation through the firmware and the MAVLink vehicle reaches every target among the four cylinders,
    the PD holds it within 0.2 m, with no collision and never out of range; the learning reached each target more
    often as it went on, settled, and the run wrote its figures and report section."""
    out, stdout = ci_run
    res = json.loads((out / "results.json").read_text())
    print("\n" + stdout)
    for i, t in enumerate(res["targets"]):
        lw = t["learning"]
        print(f"T{i + 1} {t['goal']}: reached {t['reached']}, held {t['held']}, {t['time_s']} s, path "
              f"{t['path_length_m']:.1f} m (straight {t['straight_line_m']:.1f}), clearance "
              f"{t['min_obstacle_clearance_m']:.2f} m; successes per 50 {lw['successes']}, settled at "
              f"{lw['settled_at_episode']}")
    assert res["reached"] == 6 and res["collisions"] == 0 and res["out_of_range"] == 0, res["targets"]
    for t in res["targets"]:
        lw = t["learning"]
        assert t["reached"] and t["held"] and t["final_error_m"] <= 0.2 and t["min_obstacle_clearance_m"] > 0
        assert t["path_length_m"] >= t["straight_line_m"] > 0
        assert lw["first_success_episode"] is not None and lw["settled_at_episode"] is not None
        assert CI_EPISODES - 50 <= lw["settled_at_episode"] < CI_EPISODES and lw["episodes"] == lw["settled_at_episode"] + 1
        assert max(lw["successes"][1:]) > lw["successes"][0], lw
    for f in ("paths.png", "trace_target1.png", "windows.png", "greedy_traces.json", "firmware_table_2.npy"):
        assert (out / f).stat().st_size > 0, f
    for k in ("0", "1", "2"):
        assert 0 < res["sparse_fill"][k]["peak_records"] <= res["sparse_fill"][k]["capacity"] == 682
    rep = tmp_path / "REPORT.md"
    r = subprocess.run([sys.executable, "-m", "mflc.cli", "report", "--runs", str(out.parent.parent), "--out", str(rep)],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    text = rep.read_text()
    assert "## Chapter 3.3: the drone among obstacles" in text and "| T5 | (-6, 6) | yes |" in text


def test_the_sweeps_robustness_rules_read_this_runs_results(ci_run: tuple[Path, str]) -> None:
    """`mflc sweep`'s per-target rules judged on the real results.json of CI's run (not on a constructed
    summary): every target passes, so the rules read the keys the run writes; with one target's hold removed
    from that same summary, exactly that target and the "all" row fail."""
    from mflc.sweep import robustness

    out, _ = ci_run
    res = json.loads((out / "results.json").read_text())
    table = robustness([res])[res["experiment"]]
    assert table["design"] == "D2_DRONE"
    assert len(table["passing"]) == len(res["targets"]) == 6
    assert all(seeds == [res["seed"]] for seeds in table["passing"].values()), table["passing"]
    assert table["passing_all"] == [res["seed"]]
    assert table["figures"]["targets reached and held"]["median"] == 6
    broken = json.loads(json.dumps(res))
    broken["targets"][4]["held"] = False
    t2 = robustness([broken])[res["experiment"]]
    failing = [name for name, seeds in t2["passing"].items() if not seeds]
    assert len(failing) == 1 and failing[0].startswith("T5 "), failing
    assert t2["passing_all"] == []


@pytest.mark.mavlink
def test_learned_knowledge_flown_in_real_time_watched_by_a_mavlink_client(ci_run: tuple[Path, str],
                                                                          tmp_path: Path) -> None:
    """CI's knowledge of T3 flown in real time (`mflc eval --realtime 30`: the firmware free-runs on its own
    100 Hz clock, the built-in vehicle steps on the wall clock) while a pymavlink client, as a ground station
    would, listens where the vehicle streams (`mavlink.out`): it sees the vehicle armed in OFFBOARD and its
    LOCAL_POSITION_NED reaching the target and holding it."""
    import threading

    from pymavlink import mavutil

    out, _ = ci_run
    knowledge = tmp_path / "knowledge_t3.npz"  # CI's knowledge of T3 (-6, 0), the third of the six
    with np.load(out / "knowledge.npz") as k:
        np.savez(knowledge, q=k["q"][2:3])
    port = free_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
    tx, ty = json.loads(SHORT_TARGET)
    seen: dict[str, list] = {"offboard": [], "dist": []}
    stop = threading.Event()

    def watch() -> None:
        while not stop.is_set():
            m = gcs.recv_match(type=["HEARTBEAT", "LOCAL_POSITION_NED"], blocking=True, timeout=0.2)
            if m is None or m.get_srcSystem() != 1:
                continue
            if m.get_type() == "HEARTBEAT":
                custom = bool(m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
                armed = bool(m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                seen["offboard"].append(custom and armed and (m.custom_mode >> 16) & 0xFF == 6)  # PX4 OFFBOARD
            else:
                seen["dist"].append(float(np.hypot(m.x - tx, m.y - ty)))

    th = threading.Thread(target=watch, daemon=True)
    th.start()
    try:
        r = subprocess.run([sys.executable, "-m", "mflc.cli", "eval", str(EXP), "--knowledge", str(knowledge),
                            "--trials", "1", "--realtime", "30", "--out", str(tmp_path / "rt"),
                            "--set", f"arena.targets=[{SHORT_TARGET}]", "--set", f'mavlink.out="udpout:127.0.0.1:{port}"'],
                           cwd=ROOT, capture_output=True, text=True, timeout=300)
    finally:
        stop.set()
        th.join(timeout=2)
        gcs.close()
    assert r.returncode == 0, r.stderr[-3000:]
    trial = json.loads((tmp_path / "rt" / "trials.json").read_text())[-1]
    rt = trial["realtime"]
    print(f"\nreal time: {json.dumps(rt)}; greedy: reached {trial['reached']}, held {trial['held']}, "
          f"final error {trial['final_error_m']:.3f} m; the client saw {len(seen['offboard'])} heartbeats, "
          f"{len(seen['dist'])} positions, closest {min(seen['dist'], default=float('nan')):.3f} m")
    assert rt["answered"] >= 0.95 * rt["sent"], rt
    assert seen["offboard"] and all(seen["offboard"][1:]), "the client did not see the vehicle in OFFBOARD"
    d = seen["dist"]
    assert len(d) > 300 and d[0] > 5.0, "the client saw no flight from the start"  # LOCAL_POSITION_NED at 20 Hz
    assert min(d) < 1.0 and d[-1] < 0.2, f"the client saw the vehicle end {d[-1]:.2f} m from the target"
    assert trial["reached"] and trial["held"] and not trial["collision"]


# CI's schedule: 300 learning episodes per target, 250 exploring and 50 settling (the file's: 500). On the float
# reference seed 33 holds all six targets at this length and 4 of 6 at 150 (docs/STATUS.md, chapter 3.3).
CI_EPISODES = 300
SHORT = 150
# The short schedule flies to the file's T3 (-6, 0): on the float reference (150 episodes, seeds 33 and 1001-1004)
# its learning reached the target in 43-66 of the episodes on every seed, where T1's 2.5 m gap between the
# cylinders at x = 4 gave 4-56 depending on the seed (docs/STATUS.md, chapter 3.3).
SHORT_TARGET = "[-6.0, 0.0]"


def test_float_reference_reaches_the_same_target() -> None:
    """The host-side dense float reference (the same rules, recognition, timing and draws, no firmware) on the same
    short schedule meets the same learning figures as the firmware's sparse tables (the trajectories are not
    bit-identical: the reference steps the exact plant, the firmware sees float32 MAVLink telemetry)."""
    from mflc.rig import rig_factory

    d = designs.load(EXP, overrides=[f"arena.targets=[{SHORT_TARGET}]", f"schedule.episodes_per_target={SHORT}"])
    plant = rig_factory("drone").plant(d.rig_spec(), seed=0)
    q, recs = L.run_reference(d.cfg, plant, 0, d.seed)
    learn = [r["reached"] for r in recs if r["learning"]]
    wins = [sum(learn[i:i + 50]) for i in range(0, len(learn), 50)]
    assert q.shape == (3, 11 ** 4, 11) and len(learn) <= SHORT and not recs[-1]["learning"] and recs[-1]["held"]
    assert learn.index(True) < 50 and max(wins[1:]) > wins[0] and sum(wins) >= 0.2 * SHORT, wins
    # dense tables, but only the visited rows differ from 0: the firmware's sparse form holds them all
    assert max(int(np.count_nonzero(np.any(q[t] != 0, axis=1))) for t in range(3)) <= 16384 // 24


# Settling (schedule.settle_episodes, ASSUMPTIONS "D2 drone"): T3 with 40 learning episodes of which the last 20
# settle; on seed 33 the reference's and the firmware's learning both settle inside those 20 (lockstep: every machine)
SETTLE = ("arena.targets=[[-6.0, 0.0]]", "schedule.episodes_per_target=40", "schedule.settle_episodes=20")


def _settled(learn: list[dict], ev: dict, settle_from: int) -> int:
    """The checks shared by the reference and the firmware: the learning ended at the first settling episode that
    reached, and the greedy evaluation on the knowledge it left flew that episode again, to the hold."""
    last = len(learn) - 1
    assert settle_from <= last < 40, f"no settling episode reached the target ({len(learn)} learning episodes)"
    assert learn[last]["reached"] and not any(r["reached"] for r in learn[settle_from:last])
    assert ev["reached"] and ev["held"] and not ev["collision"] and not ev["out_of_range"]
    assert ev["time_s"] == learn[last]["time_s"]  # the same flight: the knowledge was not changed by it
    return last


def test_settling_ends_the_learning_and_the_evaluation_flies_it_again() -> None:
    """The float reference: the settling episodes choose greedily on fixed knowledge, a failed one is learned after
    it (its steps in order: the knowledge changes), the first that reaches ends the target's learning unchanged."""
    from mflc.rig import rig_factory

    d = designs.load(EXP, overrides=list(SETTLE))
    plant = rig_factory("drone").plant(d.rig_spec(), seed=0)
    q, recs = L.run_reference(d.cfg, plant, 0, d.seed)
    learn = [r for r in recs if r["learning"]]
    last = _settled(learn, recs[-1], 20)
    assert recs[-1]["episode"] == 40 and len(recs) == last + 2
    # without settling the same schedule's last greedy episode is another flight (the knowledge moves on)
    d0 = designs.load(EXP, overrides=[*SETTLE[:2], "schedule.settle_episodes=0"])
    q0, recs0 = L.run_reference(d0.cfg, plant, 0, d0.seed)
    assert len(recs0) == 41 and not np.array_equal(q, q0)


def test_the_firmware_settles_as_the_reference_does(tmp_path: Path) -> None:
    """The same settling through the native firmware: the trial after the settling success is the evaluation, which
    holds the target on the same flight; the firmware ends with the host's knowledge (the run's CRC check)."""
    need(build_dir("native") / "mflc_fw", "native firmware")
    res = _train(tmp_path / "settle", "native", *SETTLE)
    t = res["targets"][0]
    trials = json.loads((tmp_path / "settle" / "trials.json").read_text())
    learn = [r for r in trials if r["learning"]]
    last = _settled(learn, trials[-1], 20)
    assert t["learning"]["settled_at_episode"] == last and t["learning"]["episodes"] == last + 1
    assert trials[-1]["k"] == 40 and res["trials"] == last + 2 and t["reached"] and t["held"]


# Probes (schedule.probe_every, ASSUMPTIONS "D2 drone"): T3 with 40 learning episodes, no settling at the end, every
# 5th a probe; on seed 33 the probes at episodes 4 and 9 fail (they are learned after) and the one at 14 reaches
PROBE = ("arena.targets=[[-6.0, 0.0]]", "schedule.episodes_per_target=40", "schedule.settle_episodes=0",
         "schedule.probe_every=5")


def _ended_at_a_probe(learn: list[dict], ev: dict) -> int:
    """The learning ended at the first probe that reached, and the evaluation flew it again, to the hold."""
    last = len(learn) - 1
    assert last < 39 and (last + 1) % 5 == 0, f"the learning did not end at a probe ({len(learn)} episodes)"
    assert learn[last]["reached"] and not any(learn[j]["reached"] for j in range(4, last, 5))
    assert ev["reached"] and ev["held"] and not ev["collision"] and not ev["out_of_range"]
    assert ev["time_s"] == learn[last]["time_s"]
    return last


def test_a_probe_that_reaches_ends_the_learning() -> None:
    """The float reference with probes: a probe chooses greedily on fixed knowledge; a failed one is learned after
    it, so the next episodes differ from a run without probes, but the episodes before the first probe are the
    same flights (each episode's draws are its own); the first probe that reaches ends the learning."""
    from mflc.rig import rig_factory

    d = designs.load(EXP, overrides=list(PROBE))
    plant = rig_factory("drone").plant(d.rig_spec(), seed=0)
    _, recs = L.run_reference(d.cfg, plant, 0, d.seed)
    learn = [r for r in recs if r["learning"]]
    last = _ended_at_a_probe(learn, recs[-1])
    assert last > 4, "the first probe already reached: nothing was learned after a failed probe"
    d0 = designs.load(EXP, overrides=[*PROBE[:3], "schedule.probe_every=0"])
    _, recs0 = L.run_reference(d0.cfg, plant, 0, d0.seed)
    assert learn[:4] == recs0[:4] and learn[4:last + 1] != recs0[4:last + 1]


def test_the_firmware_probes_as_the_reference_does(tmp_path: Path) -> None:
    """The same probes through the native firmware end the learning at the same episode as the reference."""
    from mflc.rig import rig_factory

    need(build_dir("native") / "mflc_fw", "native firmware")
    res = _train(tmp_path / "probe", "native", *PROBE)
    trials = json.loads((tmp_path / "probe" / "trials.json").read_text())
    learn = [r for r in trials if r["learning"]]
    last = _ended_at_a_probe(learn, trials[-1])
    assert res["targets"][0]["learning"]["settled_at_episode"] == last
    d = designs.load(EXP, overrides=list(PROBE))
    _, recs = L.run_reference(d.cfg, rig_factory("drone").plant(d.rig_spec(), seed=0), 0, d.seed)
    assert [r["reached"] for r in learn] == [r["reached"] for r in recs if r["learning"]]


def _train(out: Path, firmware: str, *sets: str) -> dict:
    r = subprocess.run([sys.executable, "-m", "mflc.cli", "train", str(EXP), "--out", str(out), "--no-progress",
                        "--firmware", firmware, *sum((["--set", s] for s in sets), [])],
                       cwd=ROOT, capture_output=True, text=True, timeout=1500)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads((out / "results.json").read_text())


@pytest.mark.qemu
def test_qemu_image_learns_the_same_tables_bit_for_bit(tmp_path: Path) -> None:
    """A shortened schedule (2 targets x 3 learning episodes, the last settling, + 1 greedy) natively and on the
    STM32F405 image."""
    need(build_dir("native") / "mflc_fw", "native firmware")
    need(build_dir("stm32") / "mflc_fw.elf", "STM32F405 image")
    sets = ("arena.targets=[[6.0, 0.0], [-6.0, 6.0]]", "schedule.episodes_per_target=3", "schedule.settle_episodes=1")
    a = _train(tmp_path / "nat", "native", *sets)
    b = _train(tmp_path / "qemu", "qemu", *sets)
    assert a["trials"] == b["trials"] == 8 and a["updates"] == b["updates"] > 0
    with np.load(tmp_path / "nat" / "knowledge.npz") as x, np.load(tmp_path / "qemu" / "knowledge.npz") as y:
        assert np.array_equal(x["q"], y["q"]) and np.any(x["q"] != 0)
    for f in ("firmware_table.npy", "firmware_table_1.npy", "firmware_table_2.npy"):
        assert np.array_equal(np.load(tmp_path / "nat" / f), np.load(tmp_path / "qemu" / f))
    assert a["firmware_tables_crc32"] == b["firmware_tables_crc32"]
    ta = json.loads((tmp_path / "nat" / "trials.json").read_text())
    tb = json.loads((tmp_path / "qemu" / "trials.json").read_text())
    assert [t["path_length_m"] for t in ta] == [t["path_length_m"] for t in tb]
