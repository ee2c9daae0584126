"""Protocol v2 on a noisy line: the project's fault injector (mflc.link.faults) between the host and the native
firmware, seeded, with bit flips, bursts, lost bytes, lost, duplicated and delayed frames in each direction.

A lockstep run through it sends, receives and learns exactly what the clean run does (no request lost or
executed twice, no tick run twice, every EXPERIENCE record once); table pushes and Q updates in any order leave
exactly the host's table active, checked by the firmware's content CRC at every step; a link cut puts the
firmware in safe output by its own clock, in lockstep and in real time, and the run goes on. Wall-time figures
(the latency of the failsafe, the cost of the faults) are measured by bench/noisy_link.py, not asserted here.
"""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from conftest import build_dir, need
from mflc.link.client import FirmwareClient, open_firmware
from mflc.link.faults import FaultTransport, open_faults, parse_faults
from mflc.link.transport import Transport
from mflc.protocol import messages as M

NOISY = "corrupt=0.01&drop=0.01&dup=0.01&delay=0.005&bytedrop=0.001&burst=0.0005"


@pytest.fixture(scope="module")
def native() -> str:
    return f"native:{need(build_dir('native') / 'mflc_fw', 'native firmware')}"


def d1_disc_hash() -> int:
    import struct

    axes = [(M.PARAMS[f"d1_{a}_min"].default, M.PARAMS[f"d1_{a}_max"].default, M.PARAMS[f"d1_{a}_step"].default)
            for a in ("x", "w", "dx")]
    return zlib.crc32(bytes([1, 2, 1, 0]) + b"".join(struct.pack("<iii", *a) for a in axes)) & 0xFFFFFFFF


def crc(table: np.ndarray) -> int:
    return zlib.crc32(table.astype("<i2").tobytes()) & 0xFFFFFFFF


def _inputs(n: int, seed: int = 5) -> list[tuple[float, float, float, float]]:
    """Swing-section sensor values (the pendulum near the bottom, the cart inside the track)."""
    rng = np.random.default_rng(seed)
    return [(float(rng.uniform(-0.9, 0.9)), float(rng.uniform(-1, 1)), float(rng.choice([-1, 1]) * rng.uniform(2.6, 3.14)),
             float(rng.uniform(-12, 12))) for _ in range(n)]


def _d1_run(fw: FirmwareClient, n: int) -> tuple[list, list, np.ndarray]:
    """A lockstep D1 run with decisions every 1-3 ticks, a Q update per EXPERIENCE record (a value computed from
    it), a table push in the middle, episodes ended and started: (actuator rows, records, host table)."""
    fw.set_params({"failsafe_ticks": 50, "telemetry_ticks": 50, "d1_renew_ticks": 1 | 3 << 16,
                   "d1_renewal_limit": 0})
    table = np.random.default_rng(3).integers(-4000, 4000, size=(165, 9), dtype=np.int16)
    fw.push_table(0, table, version=1, disc_hash=d1_disc_hash())
    fw.set_mode(M.Mode.LOCKSTEP, M.Policy.ROULETTE, seed=11)
    acts, exps = [], []
    version = 1
    for k, (x, xd, th, w) in enumerate(_inputs(n)):
        if k % 20 == 0:
            fw.heartbeat(k, flush=False)
        if k == n // 2:
            version += 1
            table = table // 2 + 7
            fw.push_table(0, table, version=version, disc_hash=d1_disc_hash())
        if k % 300 == 299:
            fw.episode(2, k, wait=False)
            fw.episode(1, k + 1, wait=False)
        act, ex = fw.step_cart(k, x, xd, th, w)
        acts.append((act.tick, act.volts, act.section, act.flags))
        for e in ex:
            exps.append((e.seq, e.tick, e.state, e.action, e.next_state, e.next_action, e.events, tuple(e.raw)))
            if e.action < 9:
                v = int((e.raw[5] * 3 + e.state * 11 - e.action * 5) % 8000 - 4000)
                table[e.state, e.action] = v
                fw.q_update(0, e.state, e.action, v)
    act, _ = fw.step_cart(n, 0.0, 0.0, 3.14, 0.0)  # the last updates reach the table at this tick boundary
    return acts, exps, table


def test_fault_strings_parse_and_bad_ones_are_refused() -> None:
    f = parse_faults("seed=4&corrupt=0.01&up.drop=0.02&down.dup=0.03&cut=2@10,0.5@30")
    assert f.seed == 4 and f.up.corrupt == f.down.corrupt == 0.01 and f.up.drop == 0.02 and f.down.drop == 0
    assert f.down.dup == 0.03 and f.up.dup == 0 and f.cuts == [(10.0, 2.0), (30.0, 0.5)]
    from mflc.errors import LinkError

    with pytest.raises(LinkError, match="unknown key"):
        parse_faults("corupt=0.1")
    with pytest.raises(LinkError, match="probability"):
        parse_faults("drop=1.5")


class _Pipe(Transport):
    """A byte sink/source that records what passes (to check the fault injector itself)."""

    def __init__(self) -> None:
        self.got = bytearray()
        self.rx = bytearray()

    def write(self, data: bytes) -> None:
        self.got += data

    def read(self, timeout: float) -> bytes:
        d, self.rx = bytes(self.rx), bytearray()
        return d

    def close(self) -> None:
        pass


def test_the_fault_injector_is_seeded_and_does_what_it_says() -> None:
    frames = b"".join(bytes([5] + [(i * 7 + k) % 255 + 1 for k in range(12)]) + b"\x00" for i in range(4000))

    def through(seed: int) -> tuple[bytes, dict]:
        p = _Pipe()
        t = FaultTransport(p, parse_faults(f"seed={seed}&up.corrupt=0.01&up.drop=0.02&up.bytedrop=0.001"))
        for i in range(0, len(frames), 70):
            t.write(frames[i : i + 70])
        return bytes(p.got), dict(t.counts)

    a, ca = through(1)
    b, cb = through(1)
    c, _ = through(2)
    assert a == b and ca == cb and a != c  # the same seed, the same faults
    n_bytes, n_frames = len(frames), 4000
    assert 0.5 * 0.01 * n_bytes < ca["up.corrupt"] < 1.5 * 0.01 * n_bytes
    assert 0.5 * 0.02 * n_frames < ca["up.drop"] < 1.5 * 0.02 * n_frames
    assert len(a) == n_bytes - 14 * ca["up.drop"] - ca["up.bytedrop"]  # a lost frame takes its 14 bytes


def test_lockstep_through_a_noisy_line_is_exactly_the_clean_run(native: str) -> None:
    n = 1500
    with open_firmware(native) as fw:
        clean = _d1_run(fw, n)
        assert fw.stats.gaps == fw.stats.rx_errors == fw.stats.bad_frames_fw == 0  # (a slow moment may still retry)
    with open_firmware(f"faults:{native}?seed=7&{NOISY}") as fw:
        noisy = _d1_run(fw, n)
        st = fw.table_status(0)
        counts, stats = dict(fw.t.counts), fw.stats
    assert len(clean[1]) > 100  # decisions were taken and learned from
    assert noisy[0] == clean[0], "actuator frames differ: a tick ran twice, or on other inputs"
    assert noisy[1] == clean[1], "experience records differ: one was lost or delivered twice"
    assert np.array_equal(noisy[2], clean[2])
    assert st.active_version == 2 and st.active_crc32 == crc(noisy[2])  # every Q update reached the table
    # the line really was noisy, both ways, and every kind of recovery was used
    for k in ("up.corrupt", "down.corrupt", "up.drop", "down.drop", "up.dup", "down.dup", "up.delay", "down.delay"):
        assert counts.get(k, 0) > 0, k
    assert stats.sensor_resends > 0 and stats.retransmits > 0 and stats.bad_frames_fw > 0 and stats.rx_errors > 0
    assert stats.repeated_acts > 0 and stats.timeouts > 0 and stats.gaps > 0


def test_a_repeated_sensor_frame_is_answered_not_run_again(native: str) -> None:
    """A duplicated HIL_CART (v1 ran a second tick) is answered from the kept frame: the run equals one without
    the duplicate."""

    def run(dup_at: int | None) -> list:
        with open_firmware(native) as fw:
            fw.set_params({"failsafe_ticks": 100000, "d1_renew_ticks": 1 | 3 << 16})
            fw.set_mode(M.Mode.LOCKSTEP, M.Policy.ROULETTE, seed=5)
            rows = []
            for k, (x, xd, th, w) in enumerate(_inputs(60)):
                act, ex = fw.step_cart(k, x, xd, th, w)
                rows.append((act.tick, act.volts, act.section, act.flags, len(ex)))
                if k == dup_at:
                    fw.send(M.HilCartMsg.from_si(k, x, xd, th, w))  # the same frame again
                    again = fw.wait_for(M.ActCartMsg, what="repeated ACT_CART")
                    assert (again.tick, again.volts, again.section, again.flags) == rows[-1][:4]
                    assert fw.drain(M.ExperienceMsg) == []
            return rows

    assert run(30) == run(None)


def test_a_late_copy_of_an_answered_request_is_not_taken_for_its_answer(native: str) -> None:
    """A copy of an EXP_REQUEST the firmware answered (OK) arrives late, after its records left the ring: the
    firmware answers it again, now with RANGE. That second answer is to a request the host has settled; it is
    counted as stale and the run goes on (CI once failed a noisy run on exactly this)."""
    from mflc.protocol.framing import encode_frame

    with open_firmware(native) as fw:
        fw.set_params({"failsafe_ticks": 100000, "d1_renew_ticks": 1 | 3 << 16, "d1_renewal_limit": 0})
        fw.set_mode(M.Mode.LOCKSTEP, M.Policy.ROULETTE, seed=5)
        inputs = _inputs(200)
        for k in range(6):
            fw.step_cart(k, *inputs[k])
        req = M.ExpRequestMsg(from_seq=0)
        ack = fw.request(req, M.AckMsg, "EXP_REQUEST")
        assert ack.code == M.Error.OK
        late = encode_frame(req)  # the same frame, its seq as sent
        k = 6
        while fw._exp_next < 40:  # the ring (16 records) has moved well past record 0
            fw.step_cart(k, *inputs[k])
            k += 1
        stale = fw.stats.stale_replies
        fw.t.write(late)
        for j in range(k, k + 5):
            act, _ = fw.step_cart(j, *inputs[j])
            assert act.tick == j
        assert fw.stats.stale_replies == stale + 1


class _DropNth(Transport):
    """Drops the frames written in the calls `drop` (0-based) to the inner transport: a request lost for sure."""

    def __init__(self, inner: Transport, drop: set[int]) -> None:
        self.inner, self.drop, self.n = inner, drop, 0
        self.byte_time_s = 0.0

    def write(self, data: bytes) -> None:
        n, self.n = self.n, self.n + 1
        if n not in self.drop:
            self.inner.write(data)

    def read(self, timeout: float) -> bytes:
        return self.inner.read(timeout)

    def close(self) -> None:
        self.inner.close()


def test_a_lost_q_update_is_sent_again_before_the_tick(native: str) -> None:
    """The Q update written just before a sensor frame is lost: the firmware refuses the sensor frame (a request
    before it is missing), the host sends both again, and the tick runs with the update in the table."""
    from mflc.link.transport import open_transport

    inner = open_transport(native)
    fw = FirmwareClient(inner)
    fw.hello()
    fw.set_param("failsafe_ticks", 100000)
    fw.set_mode(M.Mode.LOCKSTEP, M.Policy.GREEDY, seed=1)
    fw.step_cart(0, 0.0, 0.0, 3.1, 0.0)
    drop = _DropNth(inner, {0})
    fw.t = drop
    fw.q_update(0, 12, 3, 1234, flush=True)  # write 0: lost
    act, _ = fw.step_cart(1, 0.0, 0.0, 3.1, 0.0)
    assert act.tick == 1 and fw.stats.gaps == 1 and fw.stats.retransmits >= 1
    table = fw.pull_table(0, 165, 9)
    assert table[12, 3] == 1234
    fw.close()


def test_tables_through_a_noisy_line_are_never_stale_or_corrupt(native: str) -> None:
    """Pushes (each a new version) and Q updates in every order against them - before a push, between its COMMIT
    and the swap, between ticks - through the noisy line: after every push and every 25 ticks the firmware's
    content CRC equals the host's table's, and its version is the last pushed (bench/noisy_link.py runs more)."""
    with open_firmware(f"faults:{native}?seed=3&{NOISY}") as fw:
        fw.set_param("failsafe_ticks", 100000)
        rng = np.random.default_rng(9)
        table = rng.integers(-4000, 4000, size=(165, 9), dtype=np.int16)
        fw.push_table(0, table, version=1, disc_hash=d1_disc_hash())
        fw.set_mode(M.Mode.LOCKSTEP, M.Policy.GREEDY, seed=1)
        version, tick, checks, mismatches = 1, 0, 0, 0

        def update() -> None:
            s, a, v = int(rng.integers(165)), int(rng.integers(9)), int(rng.integers(-4000, 4000))
            table[s, a] = v
            fw.q_update(0, s, a, v)

        for rnd in range(8):
            for k in range(50):
                update()
                fw.step_cart(tick, 0.0, 0.0, 3.1, 0.0)
                tick += 1
                if k % 25 == 24:
                    st = fw.table_status(0)
                    checks += 1
                    mismatches += st.active_crc32 != crc(table) or st.active_version != version
            for _ in range(3):
                update()  # sent with the push's first frames, before its BEGIN
            new = rng.integers(-4000, 4000, size=(165, 9), dtype=np.int16)  # the image supersedes those updates
            version += 1
            st = fw.push_table(0, new, version=version, disc_hash=d1_disc_hash())
            assert st.state == M.TableState.READY
            table = new
            update()  # between the COMMIT and the tick boundary that swaps it in (v1 lost these)
            fw.step_cart(tick, 0.0, 0.0, 3.1, 0.0)
            tick += 1
            st = fw.table_status(0)
            checks += 1
            mismatches += st.active_crc32 != crc(table) or st.active_version != version
        fw.set_mode(M.Mode.IDLE)
        pulled = fw.pull_table(0, 165, 9)
        counts = dict(fw.t.counts)
    assert mismatches == 0 and checks == 8 * 3
    assert np.array_equal(pulled, table)
    assert counts.get("up.corrupt", 0) > 100 and counts.get("down.drop", 0) > 0


def _tapped_failsafe(t: FaultTransport, since: float) -> list[tuple[float, M.Message]]:
    """What the firmware said about its failsafe from `since` on, as it left the firmware (before the faults)."""
    return [(when, m) for when, m in (t.tapped or []) if when >= since and (
        (isinstance(m, M.TextMsg) and m.code in (2, 3)) or (isinstance(m, M.HeartbeatMsg) and m.flags & 1))]


def test_a_link_cut_in_lockstep_puts_the_firmware_in_safe_output_and_the_run_goes_on(native: str) -> None:
    """A 2 s cut (both directions) in the middle of a lockstep run: the firmware's clock puts it in safe output
    while nothing arrives (TEXT and HEARTBEAT with the failsafe flag, seen on the wire before the faults), the
    host's retries bring the link back after the cut, the next frame releases the failsafe before its tick,
    and the run is the same as without the cut."""

    def run(cut: bool) -> tuple[list, list]:
        fw = FirmwareClient(open_faults(f"faults:{native}?seed=1", tap=True))
        try:
            fw.hello()
            fw.set_params({"failsafe_ticks": 40, "telemetry_ticks": 0, "d1_renew_ticks": 1 | 3 << 16})
            fw.set_mode(M.Mode.LOCKSTEP, M.Policy.ROULETTE, seed=2)
            rows, events = [], []
            for k, (x, xd, th, w) in enumerate(_inputs(400)):
                if k % 20 == 0:
                    fw.heartbeat(k, flush=False)
                if cut and k == 200:
                    start, end = fw.t.cut(2.0)
                act, ex = fw.step_cart(k, x, xd, th, w)
                rows.append((act.tick, act.volts, act.section, act.flags, [(e.state, e.action) for e in ex]))
            if cut:
                events = _tapped_failsafe(fw.t, start)
                events = [(when - start, when < end, m) for when, m in events]
            return rows, events
        finally:
            fw.close()

    clean, _ = run(False)
    cut, events = run(True)
    assert cut == clean
    entered = [e for e in events if isinstance(e[2], M.TextMsg) and e[2].code == 2]
    assert entered, "the firmware did not engage its failsafe while the link was cut"
    assert b"firmware clock" in entered[0][2].text
    assert any(isinstance(m, M.HeartbeatMsg) and inside and m.mode == M.Mode.SAFE for _, inside, m in events)
    assert any(isinstance(m, M.TextMsg) and m.code == 3 and not inside for _, inside, m in events), "not released"


def test_a_link_cut_in_real_time_puts_the_firmware_in_safe_output_and_it_recovers(native: str) -> None:
    """FREE_RUN at 100 Hz through the bridge with a 2 s cut: the firmware's actuator frames carry the failsafe
    flag during the cut (seen on the wire), and after it the control runs again without the flag."""
    from hil_sim.bridge import CartBridge
    from hil_sim.plants.cart_pendulum import CartPendulum

    fw = FirmwareClient(open_faults(f"faults:{native}?seed=1", tap=True))
    try:
        fw.hello()
        fw.set_params({"failsafe_ticks": 40, "telemetry_ticks": 0})
        fw.set_mode(M.Mode.LOCKSTEP, M.Policy.GREEDY, seed=1)
        b = CartBridge(CartPendulum(), fw, heartbeat_every=10)
        marks: dict[str, float] = {}
        periods = [0]

        def cb(tick: int, _act: M.Message | None) -> None:
            periods[0] += 1
            if periods[0] == 100:  # 1 s into the run
                marks["start"], marks["end"] = fw.t.cut(2.0)

        st = b.run_realtime(4.0, callback=cb)
        acts = [(when, m) for when, m in fw.t.tapped if isinstance(m, M.ActCartMsg)]
    finally:
        fw.close()
    start, end = marks["start"], marks["end"]
    during = [m for when, m in acts if start + 0.6 < when < end]
    after = [m for when, m in acts if when > end + 0.3]
    before = [m for when, m in acts if when < start]
    assert before and all(not (m.flags & 1) for m in before[-50:])
    assert during and all(m.flags & 1 for m in during), "not in safe output during the cut"
    assert after and all(not (m.flags & 1) for m in after[-50:]), "did not recover after the cut"
    # the plant on the firmware's clock did not wait for the cut link: it ran on the wall clock through the cut
    assert st.plant_clock == "firmware" and st.periods == 400 and 100 <= st.wall_periods < 250, st


def test_training_through_a_noisy_line_and_a_cut_learns_the_clean_table(native: str, tmp_path) -> None:
    """The training loop through the noisy line with a 2 s link cut in the middle: no trial is lost (lockstep
    waits the cut out), every checkpoint's content-CRC check passes, and the learned table and the trials are
    the clean run's, bit for bit."""
    from mflc.cli import run_training

    clean, rc = run_training("d1_subject2_p8m8", native, trials=12, out=tmp_path / "clean", progress=False, quiet=True,
                             checkpoint_every=4)
    noisy, rn = run_training("d1_subject2_p8m8", f"faults:{native}?seed=2&{NOISE_TRAIN}&cut=2@0.5", trials=12,
                             out=tmp_path / "noisy", progress=False, quiet=True, checkpoint_every=4)
    assert noisy["trials"] == clean["trials"] == 12
    assert noisy["faults"].get("up.cut_bytes", 0) > 0 and noisy["faults"]["down.corrupt"] > 0  # the cut happened
    assert noisy["link"]["retransmits"] > 0 and clean["link"]["gaps"] == 0
    assert noisy["firmware_table_crc32"] == clean["firmware_table_crc32"]
    assert np.array_equal(np.load(rn / "firmware_table.npy"), np.load(rc / "firmware_table.npy"))
    import json

    assert json.loads((rn / "trials.json").read_text()) == json.loads((rc / "trials.json").read_text())


NOISE_TRAIN = "corrupt=0.01&drop=0.01&dup=0.01"


@pytest.mark.parametrize(
    ("experiment", "sets"),
    [
        # chapter 4: the robot rig (tracker and filter in the loop), the three phases, a short schedule
        ("d3_compound_robot", ["schedule.goal_episodes=6", "schedule.obstacle_episodes=6", "schedule.eval_tours=2",
                               "schedule.max_decisions=25"]),
        # chapter 3.3: the drone rig through its MAVLink vehicle, three sparse tables, two targets
        # (the last episode of each settles: a failed one is learned after it and the tables pushed whole)
        ("d2_drone_obstacles", ["schedule.episodes_per_target=3", "schedule.settle_episodes=1",
                                "arena.targets=[[6.0, 0.0], [-6.0, 0.0]]"]),
    ],
)
def test_the_robot_and_the_drone_through_a_noisy_line_learn_the_clean_tables(native: str, tmp_path, experiment: str,
                                                                           sets: list[str]) -> None:
    """The other designs' rigs through the same noisy line: every table the firmware holds at the end (dense for the
    robot, sparse for the drone) and every trial are the clean run's, bit for bit."""
    import json

    from mflc.cli import run_training

    clean, rc = run_training(experiment, native, out=tmp_path / "clean", progress=False, quiet=True, overrides=sets)
    noisy, rn = run_training(experiment, f"faults:{native}?seed=4&{NOISE_TRAIN}", out=tmp_path / "noisy",
                             progress=False, quiet=True, overrides=sets)
    assert noisy["faults"]["up.corrupt"] > 0 and noisy["faults"]["down.drop"] > 0 and noisy["link"]["retransmits"] > 0
    assert noisy["trials"] == clean["trials"] > 0
    assert len(clean["firmware_tables_crc32"]) >= 2
    assert noisy["firmware_tables_crc32"] == clean["firmware_tables_crc32"]
    assert json.loads((rn / "trials.json").read_text()) == json.loads((rc / "trials.json").read_text())


class _Late(Transport):
    """Loses nothing, but holds the replies to every `every`-th write for `late_s` (a link with a long tail, as
    QEMU's USART has); declares `floor` as its least lockstep retry timeout."""

    def __init__(self, inner: Transport, every: int, late_s: float, floor: float) -> None:
        import time

        self.inner, self.every, self.late_s, self.clock = inner, every, late_s, time
        self.step_rto_min_s = floor
        self.writes, self.release, self.held = 0, 0.0, bytearray()

    def write(self, data: bytes) -> None:
        self.writes += 1
        if self.writes % self.every == 0:
            self.release = max(self.release, self.clock.monotonic() + self.late_s)
        self.inner.write(data)

    def read(self, timeout: float) -> bytes:
        now = self.clock.monotonic()
        end = now + timeout
        while True:
            held = self.release > now  # replies now in flight are held until the release time
            self.held += self.inner.read(max(0.0, (min(end, self.release) if held else end) - now))
            now = self.clock.monotonic()
            if self.held and now >= self.release:
                data, self.held = bytes(self.held), bytearray()
                return data
            if now >= end:
                return b""

    def close(self) -> None:
        self.inner.close()


@pytest.mark.parametrize("floor", [0.0, 0.05])
def test_a_late_but_lossless_link_is_not_flooded_with_resends(native: str, floor: float) -> None:
    """One reply in 10 comes 20 ms late. The adaptive timeout learns only from answers that were not resent
    (Karn), so without a floor it stays near the fast round trips and every late tick is sent again; a transport
    that declares a floor above its tail (QEMU's USART: ProcessTransport) is waited for instead. Both runs tick
    the same."""
    from mflc.link.transport import open_transport

    fw = FirmwareClient(_Late(open_transport(native), every=10, late_s=0.02, floor=floor))
    try:
        fw.hello()
        fw.set_params({"failsafe_ticks": 100000, "d1_renew_ticks": 1 | 3 << 16})
        fw.set_mode(M.Mode.LOCKSTEP, M.Policy.ROULETTE, seed=5)
        rows = [fw.step_cart(k, x, xd, th, w)[0] for k, (x, xd, th, w) in enumerate(_inputs(200))]
        assert [a.tick for a in rows] == list(range(200))
        if floor:
            assert fw.stats.timeouts == 0 and fw.stats.sensor_resends == 0
        else:
            assert fw.stats.timeouts >= 10  # (of about 20 late ticks)
    finally:
        fw.close()
