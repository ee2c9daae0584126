"""MAVLink ground-station monitoring of training runs (mflc.gcs) against real MAVLink clients: pymavlink ground
stations, MAVProxy. The runs are short D2 lean schedules (operations of 1.5 s) through the native firmware."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from mflc.cli import run_training  # noqa: E402
from mflc.designs.base import Tunable  # noqa: E402
from mflc.errors import ConfigError  # noqa: E402
from mflc.gcs import MavlinkMonitor, ParamTable, claim_system_id, signing_key  # noqa: E402
from mflc.training import Callback  # noqa: E402

from conftest import build_dir, need  # noqa: E402
from netutil import free_port  # noqa: E402

pytestmark = pytest.mark.mavlink
EXP = "d2_lean_rapid_position"
SHORT = ["schedule.operation_time_s=1.5", "success.stable_hold_s=0.5", "schedule.trials_per_target=6",
         "schedule.eval_trials=1", "schedule.targets_m=[-0.3, 0.5]", "decision.epsilon=0.4"]  # 14 trials of 1.5 s
M = mavlink2
#: 302 trials (45,300 ticks): seconds of wall time even on a fast machine, so the 2 Hz counters are seen moving
LONGER = [*SHORT[:2], "schedule.trials_per_target=150", *SHORT[3:]]


@pytest.fixture(scope="module")
def native_fw() -> Path:
    return need(build_dir("native") / "mflc_fw", "native firmware")


class Gcs:
    """A pymavlink ground station on udpin (the monitor sends to it with udpout), reading in a thread."""

    def __init__(self, port: int, *, key: bytes | None = None, sysid: int = 255) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=sysid, source_component=190)
        self.mav = mavlink2.MAVLink(self.conn, srcSystem=sysid, srcComponent=190)
        self.mav.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = 1
            self.mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
            self.mav.signing.allow_unsigned_callback = lambda _m, _i: True
        self.msgs: list[Any] = []
        self.lock = threading.Lock()
        self._stop = False
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        while not self._stop:
            data = self.conn.recv(65535)
            if not data:
                time.sleep(0.002)
                continue
            for m in self.mav.parse_buffer(bytearray(data)) or []:
                if m.get_type() != "BAD_DATA":
                    with self.lock:
                        self.msgs.append(m)

    def unsigned(self) -> mavlink2.MAVLink:
        """An encoder without the key, on the same socket (a ground station that does not sign)."""
        return mavlink2.MAVLink(self.conn, srcSystem=254, srcComponent=190)

    def wait(self, mtype: str, pred: Callable[[Any], bool] = lambda m: True, timeout: float = 30.0,
             after: int = 0) -> Any:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                for m in self.msgs[after:]:
                    if m.get_type() == mtype and pred(m):
                        return m
            time.sleep(0.01)
        raise AssertionError(f"no {mtype} in {timeout} s; got {sorted({m.get_type() for m in self.msgs})}")

    def mark(self) -> int:
        with self.lock:
            return len(self.msgs)

    def texts(self) -> list[str]:
        with self.lock:
            return [m.text for m in self.msgs if m.get_type() == "STATUSTEXT"]

    def close(self) -> None:
        self._stop = True
        self.thread.join(timeout=2)
        self.conn.close()


class PlanSpy(Callback):
    """Records the plan each trial ran with."""

    def __init__(self) -> None:
        self.eps: list[float] = []
        self.trainer: Any = None

    def on_trial(self, trainer: Any, record: dict[str, Any]) -> None:
        self.trainer = trainer
        self.eps.append(trainer.plan.epsilon)


class Gate(Callback):
    """Holds the run at its start, after the monitor's server is up (put it after the monitor), until ``open`` is
    set, keeping the firmware's failsafe clock fed: a test's first command then reaches a run that has not ended
    yet (the short schedule takes tens of milliseconds on a fast machine; CI once saw it end first)."""

    def __init__(self) -> None:
        self.open = threading.Event()

    def on_start(self, trainer: Any) -> None:
        deadline = time.monotonic() + 60.0
        while not self.open.wait(0.1) and time.monotonic() < deadline:
            trainer.fw.get_param("failsafe_ticks")


def train(tmp: Path, name: str, callbacks: list[Any], overrides: list[str] = SHORT, **kw: Any) -> tuple[dict, Path]:
    return run_training(EXP, "native", out=tmp / name, progress=False, quiet=True, pin="none", overrides=overrides,
                        callbacks=callbacks, **kw)


def in_thread(fn: Callable[[], Any]) -> tuple[threading.Thread, dict[str, Any]]:
    box: dict[str, Any] = {}

    def run() -> None:
        try:
            box["result"] = fn()
        except BaseException as e:  # noqa: BLE001 - re-raised by the test
            box["error"] = e

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t, box


def tables(run: Path) -> tuple[bytes, bytes, list[dict]]:
    import json

    return (np.load(run / "firmware_table.npy").tobytes(), np.load(run / "firmware_table_1.npy").tobytes(),
            [{k: v for k, v in t.items()} for t in json.loads((run / "trials.json").read_text())])


def command(mav: mavlink2.MAVLink, sysid: int, cmd: int, p1: float = 0.0, p2: float = 0.0, compid: int = 1) -> None:
    mav.command_long_send(sysid, compid, cmd, 0, p1, p2, 0, 0, 0, 0, 0)


# ------------------------------------------------------------------------------------------------ no firmware
def test_parameter_writes_are_type_and_range_checked() -> None:
    from mflc.protocol import messages as P

    table = ParamTable.build({"failsafe_ticks": 50, "track_max": 0.8, "design": 2},
                             [Tunable("LRN_EPSILON", "epsilon", 0.0, 1.0)], {"LRN_EPSILON": 0.4})
    assert [p.name for p in table.params] == ["DESIGN", "FAILSAFE_TICKS", "TRACK_MAX", "LRN_EPSILON"]
    eps, ticks, track, design = (table.by_name[n] for n in ("LRN_EPSILON", "FAILSAFE_TICKS", "TRACK_MAX", "DESIGN"))
    assert eps.check(0.05) == 0.05
    assert ticks.check(20.0) == 20.0
    assert track.check(0.3) == round(0.3 * 65536) / 65536  # what the Q16.16 firmware will hold
    for p, v, why in ((eps, 1.5, "outside"), (eps, float("nan"), "not a number"), (ticks, 2.5, "not an integer"),
                      (ticks, 0.0, "outside"), (track, 11.0, "outside"), (design, 1.0, "read-only")):
        with pytest.raises(ConfigError, match=why):
            p.check(v)
    with pytest.raises(ConfigError, match="type"):
        ticks.check(20.0, M.MAV_PARAM_TYPE_REAL32)
    assert P.PARAMS["track_max"].max == round(10.0 * 65536)


def test_system_ids_are_unique_on_a_machine_and_keys_parse(tmp_path: Path) -> None:
    a, b = claim_system_id(), claim_system_id()
    assert a.sysid != b.sysid
    a.release()
    c = claim_system_id()
    assert c.sysid == a.sysid  # released: taken again
    b.release()
    c.release()
    assert signing_key("00" * 32) == bytes(32)
    assert len(signing_key("a passphrase")) == 32 and signing_key("x") != signing_key("y")
    (tmp_path / "k").write_text("ab" * 32 + "\n")
    assert signing_key(f"@{tmp_path / 'k'}") == bytes([0xAB]) * 32
    with pytest.raises(ConfigError, match="empty"):
        signing_key("")
    with pytest.raises(Exception, match="--mavlink 'udpin:nowhere"):
        MavlinkMonitor(["udpin:nowhere.invalid:1"])


# ------------------------------------------------------------------------------------------------ with firmware
def test_monitoring_and_pause_do_not_change_what_is_learned(tmp_path: Path, native_fw: Path) -> None:
    """The same tables and trials with no monitor, and with a monitor whose ground stations watch, send garbage,
    go away, and pause and resume the run in the middle; the GCS sees the learning move."""
    longer = LONGER  # the pause lands before the end
    ref = tables(train(tmp_path, "ref", [], overrides=longer)[1])
    port, gone_port = free_port(), free_port()
    gcs = Gcs(port)
    gone = Gcs(gone_port)  # a second ground station that disconnects at once
    gone.close()
    tlog = tmp_path / "run.tlog"
    mon = MavlinkMonitor([f"udpout:127.0.0.1:{port}", f"udpout:127.0.0.1:{gone_port}"], tlog=tlog)
    sysid = mon.sysid
    t, box = in_thread(lambda: train(tmp_path, "mon", [mon], overrides=longer))
    try:
        hb = gcs.wait("HEARTBEAT", lambda m: m.get_srcSystem() == sysid)
        assert hb.type == M.MAV_TYPE_GROUND_ROVER and hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        # garbage at the monitor (through the GCS socket, which knows the monitor's address): broken frames, bytes
        for i in range(200):
            gcs.conn.write(bytes([0xFD, 9, 0, 0, i & 0xFF]) + os.urandom(20))
        command(gcs.mav, sysid, M.MAV_CMD_DO_PAUSE_CONTINUE, 0)
        ack = gcs.wait("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_DO_PAUSE_CONTINUE)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        first = gcs.wait("NAMED_VALUE_INT", lambda m: m.name == "trial").value
        gcs.wait("HEARTBEAT", lambda m: m.custom_mode == 1 and m.system_status == M.MAV_STATE_STANDBY)
        mark = gcs.mark()
        time.sleep(1.5)  # paused: well beyond the firmware's failsafe time (50 ticks of its clock)
        paused_at = gcs.wait("NAMED_VALUE_INT", lambda m: m.name == "trial", after=mark).value
        command(gcs.mav, sysid, M.MAV_CMD_DO_PAUSE_CONTINUE, 1)
        gcs.wait("HEARTBEAT", lambda m: m.custom_mode == 0, after=mark)
        t.join(timeout=120)
        assert not t.is_alive() and "error" not in box, box.get("error")
        assert paused_at >= first
        texts = gcs.texts()
        assert any(s.startswith("paused before trial") for s in texts), texts
        assert sum(s.startswith("trial ") for s in texts) >= 10, texts  # trial ends (the queue may drop a few)
        # the pause never looks like a lost host: any failsafe is the track guard of an exploring trial
        assert [s for s in texts if s.startswith("fw: failsafe engaged") and "constraint guard" not in s] == []
        att = gcs.wait("ATTITUDE")
        assert abs(att.pitch) <= np.pi and gcs.wait("LOCAL_POSITION_NED")
        rates = [m.value for m in gcs.msgs if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == "q_upd_s"]
        assert max(rates) > 0
        assert gcs.wait("HEARTBEAT", lambda m: m.custom_mode == 2).system_status == M.MAV_STATE_POWEROFF
    finally:
        mon.close()
        gcs.close()
    got = tables(tmp_path / "mon")
    assert got[0] == ref[0] and got[1] == ref[1]
    assert got[2] == ref[2]  # every trial, same outcome, none lost to the pause
    # the tlog replays with pymavlink: what was sent, in order
    log = mavutil.mavlink_connection(str(tlog))
    kinds = set()
    while (m := log.recv_match()) is not None:
        kinds.add(m.get_type())
    assert {"HEARTBEAT", "SYS_STATUS", "NAMED_VALUE_INT", "STATUSTEXT", "COMMAND_LONG"} <= kinds, kinds


def test_two_rigs_at_once_distinct_system_ids_moving_values(tmp_path: Path, native_fw: Path) -> None:
    port = free_port()
    gcs = Gcs(port)
    procs = [subprocess.Popen([sys.executable, "-m", "mflc.cli", "train", EXP, "--firmware", "native", "--out",
                               str(tmp_path / f"r{i}"), "--no-progress", "--pin", "none",
                               *(x for o in LONGER for x in ("--set", o)), "--mavlink", f"udpout:127.0.0.1:{port}"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]
    try:
        for p in procs:
            assert p.wait(timeout=180) == 0, p.stdout.read() if p.stdout else ""
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        gcs.close()
    trials: dict[int, list[int]] = {}
    for m in gcs.msgs:
        if m.get_type() == "NAMED_VALUE_INT" and m.name == "trial":
            trials.setdefault(m.get_srcSystem(), []).append(m.value)
    assert len(trials) == 2, trials
    for sysid, seen in trials.items():
        assert max(seen) > min(seen), (sysid, seen)  # the learning moved
    hb_ids = {m.get_srcSystem() for m in gcs.msgs if m.get_type() == "HEARTBEAT"}
    assert hb_ids == set(trials)


def test_an_evaluation_in_real_time_is_watched_from_a_ground_station(tmp_path: Path, native_fw: Path) -> None:
    """`mflc eval --realtime ... --mavlink URL`: the knowledge run in real time is a MAVLink system too, its
    trials counted, each trial's end a STATUSTEXT, the cart's position moving as LOCAL_POSITION_NED."""
    _, run = train(tmp_path, "learned", [])
    port = free_port()
    gcs = Gcs(port)
    try:
        r = subprocess.run([sys.executable, "-m", "mflc.cli", "eval", EXP, "--knowledge", str(run / "knowledge.npz"),
                            "--firmware", "native", "--trials", "1", "--realtime", "1.5",
                            *(x for o in SHORT for x in ("--set", o)), "--mavlink", f"udpout:127.0.0.1:{port}"],
                           capture_output=True, text=True, timeout=300)
        time.sleep(0.3)
    finally:
        gcs.close()
    assert r.returncode == 0, r.stderr[-3000:]
    hb = [m for m in gcs.msgs if m.get_type() == "HEARTBEAT"]
    assert hb and {m.get_srcSystem() for m in hb} == {hb[0].get_srcSystem()}
    trials = [m.value for m in gcs.msgs if m.get_type() == "NAMED_VALUE_INT" and m.name == "trial"]
    assert trials and max(trials) == 2, trials  # both targets' operations, counted as they ended
    print("\nstation saw:", gcs.texts())
    assert sum(t.startswith("trial ") and "greedy" in t for t in gcs.texts()) == 2, gcs.texts()  # each trial's end
    xs = [m.x for m in gcs.msgs if m.get_type() == "LOCAL_POSITION_NED"]
    assert len(xs) >= 5 and np.ptp(xs) > 0.1, xs


@pytest.mark.parametrize("exp, sets", [
    ("d2_drone_obstacles", ["arena.targets=[[-6.0, 0.0]]", "schedule.episodes_per_target=6"]),
    ("d3_compound_robot", ["schedule.goal_episodes=2", "schedule.obstacle_episodes=2", "schedule.eval_tours=1"]),
], ids=["drone", "robot"])
def test_drone_and_robot_training_is_watched_from_a_ground_station(tmp_path: Path, native_fw: Path, exp: str,
                                                                   sets: list[str]) -> None:
    """Chapter 3.3 and 4 runs monitored: the ground station sees the learning (trial counting up) and the plant's
    pose moving as LOCAL_POSITION_NED and ATTITUDE; beside the drone's learning (a second component,
    ONBOARD_CONTROLLER) it also sees the MAVLink vehicle itself, a quadrotor in OFFBOARD (system 1)."""
    port = free_port()
    gcs = Gcs(port)
    drone = exp.startswith("d2_drone")
    if drone:
        sets = [*sets, f'mavlink.out="udpout:127.0.0.1:{port}"']  # the vehicle streams to the same station
    try:
        r = subprocess.run([sys.executable, "-m", "mflc.cli", "train", exp, "--firmware", "native", "--out",
                            str(tmp_path / "run"), "--no-progress", "--pin", "none",
                            *(x for o in sets for x in ("--set", o)), "--mavlink", f"udpout:127.0.0.1:{port}"],
                           capture_output=True, text=True, timeout=600)
        time.sleep(0.3)
    finally:
        gcs.close()
    assert r.returncode == 0, r.stderr[-3000:]
    def src(m: Any) -> tuple[int, int]:
        return m.get_srcSystem(), m.get_srcComponent()

    learning = {src(m) for m in gcs.msgs if m.get_type() == "NAMED_VALUE_INT" and m.name == "trial"}
    assert len(learning) == 1, learning
    me = learning.pop()
    trials = [m.value for m in gcs.msgs if m.get_type() == "NAMED_VALUE_INT" and m.name == "trial"]
    assert max(trials) > min(trials), trials
    hb = [m for m in gcs.msgs if m.get_type() == "HEARTBEAT" and src(m) == me]
    want = mavlink2.MAV_TYPE_ONBOARD_CONTROLLER if drone else mavlink2.MAV_TYPE_GROUND_ROVER
    assert hb and {m.type for m in hb} == {want}, {m.type for m in hb}
    pos = [(m.x, m.y) for m in gcs.msgs if m.get_type() == "LOCAL_POSITION_NED" and src(m) == me]
    att = [m for m in gcs.msgs if m.get_type() == "ATTITUDE" and src(m) == me]
    assert len(pos) >= 5 and att, (len(pos), len(att))
    xs, ys = np.array(pos).T
    assert max(np.ptp(xs), np.ptp(ys)) > 0.5, "the pose the station saw did not move"
    if drone:
        assert me[1] == mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER
        vehicle = [m for m in gcs.msgs if m.get_type() == "HEARTBEAT" and src(m) == (1, 1)]
        assert vehicle and all(m.type == mavlink2.MAV_TYPE_QUADROTOR for m in vehicle)
        assert any((m.custom_mode >> 16) & 0xFF == 6 for m in vehicle), "the vehicle never showed OFFBOARD"


def test_signing_refuses_unsigned_writes_and_commands(tmp_path: Path, native_fw: Path) -> None:
    key = signing_key("training rig secret")
    port = free_port()
    gcs = Gcs(port, key=key)
    mon = MavlinkMonitor([f"udpout:127.0.0.1:{port}"], key=key)
    sysid = mon.sysid
    spy = PlanSpy()
    gate = Gate()
    t, box = in_thread(lambda: train(tmp_path, "signed", [mon, gate, spy]))
    try:
        hb = gcs.wait("HEARTBEAT", lambda m: m.get_srcSystem() == sysid)
        assert hb._signed  # what the monitor sends is signed with the key
        plain = gcs.unsigned()
        # pause the run (signed) so that everything below happens between the same two trials
        command(gcs.mav, sysid, M.MAV_CMD_DO_PAUSE_CONTINUE, 0)
        assert gcs.wait("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_DO_PAUSE_CONTINUE).result == \
            M.MAV_RESULT_ACCEPTED
        gate.open.set()
        gcs.wait("HEARTBEAT", lambda m: m.custom_mode == 1)
        mark = gcs.mark()
        command(plain, sysid, M.MAV_CMD_DO_PAUSE_CONTINUE, 1)  # unsigned resume: refused
        ack = gcs.wait("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_DO_PAUSE_CONTINUE, after=mark)
        assert ack.result == M.MAV_RESULT_DENIED
        mark = gcs.mark()
        plain.param_set_send(sysid, 1, b"LRN_EPSILON", 0.9, M.MAV_PARAM_TYPE_REAL32)  # unsigned write: refused
        pv = gcs.wait("PARAM_VALUE", lambda m: m.param_id == "LRN_EPSILON", after=mark)
        assert pv.param_value == pytest.approx(0.4)  # the answer is the unchanged value
        mark = gcs.mark()
        gcs.mav.param_set_send(sysid, 1, b"LRN_EPSILON", 0.2, M.MAV_PARAM_TYPE_REAL32)  # signed: accepted
        pv = gcs.wait("PARAM_VALUE", lambda m: m.param_id == "LRN_EPSILON", after=mark)
        assert pv.param_value == pytest.approx(0.2)
        mark = gcs.mark()
        gcs.mav.param_set_send(sysid, 1, b"LRN_EPSILON", 1.5, M.MAV_PARAM_TYPE_REAL32)  # signed, out of range
        pv = gcs.wait("PARAM_VALUE", lambda m: m.param_id == "LRN_EPSILON", after=mark)
        assert pv.param_value == pytest.approx(0.2)
        gcs.wait("STATUSTEXT", lambda m: "outside" in m.text, after=mark)
        time.sleep(0.3)
        assert mon.paused and t.is_alive()
        paused_after = len(spy.eps)
        command(gcs.mav, sysid, M.MAV_CMD_DO_PAUSE_CONTINUE, 1)  # signed resume
        assert gcs.wait("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_DO_PAUSE_CONTINUE and
                        m.result == M.MAV_RESULT_ACCEPTED, after=mark)
        t.join(timeout=120)
        assert not t.is_alive() and "error" not in box, box.get("error")
    finally:
        mon.close()
        gcs.close()
    # trials before the pause explored with the run's 0.4, every one after it with the signed write's 0.2
    assert spy.eps[:paused_after] == [0.4] * paused_after and paused_after < len(spy.eps)
    assert spy.eps[paused_after:] == [0.2] * (len(spy.eps) - paused_after)
    assert mon.refused == 3  # the unsigned command, the unsigned write, the out-of-range write


def test_stop_command_ends_the_run_keeping_what_was_learned(tmp_path: Path, native_fw: Path) -> None:
    """Also the learning beside a MAVLink vehicle: two components of one system (the vehicle's autopilot, 1, and
    the learning, 191), each answering for itself."""
    from hil_sim.mavlink_vehicle import MavlinkVehicle

    port = free_port()
    gcs = Gcs(port)
    claim = claim_system_id()  # a system id nobody else on the machine uses, for the vehicle and the learning
    vehicle = MavlinkVehicle(connection=f"udpout:127.0.0.1:{port}", system_id=claim.sysid, streams=False).start()
    mon = MavlinkMonitor([f"udpout:127.0.0.1:{port}"], sysid=claim.sysid, compid=M.MAV_COMP_ID_ONBOARD_COMPUTER)
    t, box = in_thread(lambda: train(tmp_path, "stop", [mon], overrides=[*SHORT[:2], SHORT[-1]]))  # the long schedule
    try:
        gcs.wait("NAMED_VALUE_INT", lambda m: m.name == "trial" and m.value >= 2, timeout=60)
        hb = {m.get_srcComponent(): m.type for m in gcs.msgs[:] if m.get_type() == "HEARTBEAT"
              and m.get_srcSystem() == claim.sysid}
        assert hb == {1: M.MAV_TYPE_QUADROTOR, 191: M.MAV_TYPE_ONBOARD_CONTROLLER}, hb
        command(gcs.mav, claim.sysid, M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 2, compid=191)
        ack = gcs.wait("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN)
        assert ack.result == M.MAV_RESULT_ACCEPTED and ack.get_srcComponent() == 191
        t.join(timeout=60)
        assert not t.is_alive() and "error" not in box, box.get("error")
    finally:
        mon.close()
        vehicle.close()
        claim.release()
        gcs.close()
    summary = box["result"][0]
    assert 2 <= summary["trials"] < 2755
    assert (tmp_path / "stop" / "knowledge.npz").exists()


def test_mavproxy_lists_parameters_and_changes_epsilon_for_the_next_trial(tmp_path: Path, native_fw: Path) -> None:
    exe = shutil.which("mavproxy.py", path=str(Path(sys.executable).parent)) or shutil.which("mavproxy.py")
    if exe is None:
        pytest.skip("mavproxy.py not installed (requirements-dev.txt)")
    port, mp_port = free_port(), free_port()
    gcs = Gcs(port)  # the test's own eyes, beside MAVProxy, on a second connection of the same monitor
    mon = MavlinkMonitor([f"udpout:127.0.0.1:{mp_port}", f"udpout:127.0.0.1:{port}"])
    spy = PlanSpy()
    gate = Gate()
    t, box = in_thread(lambda: train(tmp_path, "mp", [mon, gate, spy]))
    env = dict(os.environ, HOME=str(tmp_path))
    mp = subprocess.Popen([sys.executable, exe, f"--master=udpin:127.0.0.1:{mp_port}", "--no-state"],
                          stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          cwd=tmp_path, env=env)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(mp.stdout), daemon=True)  # type: ignore[arg-type]
    reader.start()

    def until(*what: str, timeout: float = 40.0) -> None:
        def seen() -> bool:
            return any(all(w in ln for w in what) for ln in list(lines))

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not seen():
            time.sleep(0.1)
        assert seen(), "".join(lines)[-3000:]

    try:
        gcs.wait("HEARTBEAT")  # (the GCS socket answers where the first datagram came from)
        command(gcs.mav, mon.sysid, M.MAV_CMD_DO_PAUSE_CONTINUE, 0)  # hold the run while MAVProxy starts
        gcs.wait("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_DO_PAUSE_CONTINUE)
        gate.open.set()
        gcs.wait("HEARTBEAT", lambda m: m.custom_mode == 1)
        until(f"Received {len(mon.params)} parameters")
        paused_after = len(spy.eps)
        assert mp.stdin is not None
        mp.stdin.write("param show LRN_EPSILON\n")
        mp.stdin.flush()
        until("LRN_EPSILON", "0.4")
        mark = gcs.mark()
        mp.stdin.write("param set LRN_EPSILON 0.05\n")
        mp.stdin.flush()
        gcs.wait("STATUSTEXT", lambda m: m.text.startswith("LRN_EPSILON=0.05 from trial"), after=mark)
        command(gcs.mav, mon.sysid, M.MAV_CMD_DO_PAUSE_CONTINUE, 1)
        t.join(timeout=120)
        assert not t.is_alive() and "error" not in box, box.get("error")
    finally:
        mp.send_signal(signal.SIGTERM)
        try:
            mp.wait(timeout=10)
        except subprocess.TimeoutExpired:
            mp.kill()
        reader.join(timeout=5)
        mon.close()
        gcs.close()
    out = "".join(lines)
    assert f"Detected vehicle {mon.sysid}:1" in out, out[-3000:]
    # the trial after the change explores with MAVProxy's value; the ones before with the file's
    assert spy.eps[:paused_after] == [0.4] * paused_after
    assert spy.eps[paused_after] == pytest.approx(0.05)


def test_mavsdk_discovers_the_rig_reads_and_writes_parameters(tmp_path: Path, native_fw: Path) -> None:
    """MAVSDK (the C++ library in its wheel) as the ground station written elsewhere: it finds the rig as an
    autopilot, shows its attitude and status texts, reads a learning parameter and writes one the run then uses."""
    import asyncio
    import math

    ma = pytest.importorskip("mavsdk.asyncio")
    from mavsdk.asyncio.plugins.param import ParamAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    port = free_port()
    mon = MavlinkMonitor([f"udpout:127.0.0.1:{port}"])
    spy = PlanSpy()
    started = threading.Event()

    def run() -> Any:
        started.wait(30)
        return train(tmp_path, "sdk", [mon, spy], overrides=[*SHORT[:2], SHORT[-1]])  # the long schedule, stopped below

    t, box = in_thread(run)

    async def scenario() -> int:
        cfg = ma.Configuration.create_with_component_type(ma.ComponentType.GROUND_STATION)
        async with ma.Mavsdk(cfg) as sdk:
            await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
            started.set()
            rig = await sdk.first_autopilot(timeout_s=30.0)
            assert rig is not None, "MAVSDK did not discover the rig"
            tel, par = TelemetryAsync(rig), ParamAsync(rig)
            deadline = time.monotonic() + 20
            att = await tel.attitude_euler()
            while not math.isfinite(att.pitch_deg) and time.monotonic() < deadline:
                await asyncio.sleep(0.1)
                att = await tel.attitude_euler()
            assert -180.0 <= att.pitch_deg <= 180.0  # the pendulum's angle
            text = (await tel.status_text()).text  # MAVSDK may hand over an empty one before the first arrives
            while not text and time.monotonic() < deadline:
                text = (await tel.status_text()).text
            assert text  # the trial ends, the firmware's texts
            assert await par.get_param_float("LRN_EPSILON") == pytest.approx(0.4)
            before = len(spy.eps)  # trials finished before the write
            await par.set_param_float("LRN_EPSILON", 0.1)
            assert await par.get_param_float("LRN_EPSILON") == pytest.approx(0.1)
            return before

    try:
        before = asyncio.run(asyncio.wait_for(scenario(), timeout=90))
        deadline = time.monotonic() + 30
        while 0.1 not in spy.eps and time.monotonic() < deadline:
            time.sleep(0.05)
        spy.trainer.request_stop()
        t.join(timeout=60)
        assert not t.is_alive() and "error" not in box, box.get("error")
    finally:
        mon.close()
    # every trial up to the write explored with the run's 0.4, every one from the next boundary on with 0.1
    first = spy.eps.index(0.1)
    assert first >= before and spy.eps[:first] == [0.4] * first
    assert spy.eps[first:] == [0.1] * (len(spy.eps) - first)
