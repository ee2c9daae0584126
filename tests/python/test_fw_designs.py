"""The native firmware runs the policies and PD loops of D2 lean, D2 drone and D3 (firmware/app/README.md).

Each test boots build/native/mflc_fw, selects the design with the `design` parameter, pushes hand-made
tables, runs lockstep ticks with synthetic sensor frames and asserts that the actions are exactly the
greedy choices of the tables (D3: the argmax of the minimum over the agents, with the source agent K in
EXPERIENCE.table_id), the V_out budget phase switching (D2 lean), the PD takeover near the goal (drone),
and the tick echo of every actuator frame. The same tests run on the STM32F405 image in QEMU (marker
`qemu`, skipped when qemu-system-arm or the image is missing). The STM32 image's memory use is checked
with arm-none-eabi-size.
"""

from __future__ import annotations

import os
import shutil
import struct
import subprocess
import zlib

import numpy as np
import pytest

from conftest import build_dir, need
from mflc.link.client import FirmwareClient, FirmwareRefused, open_firmware
from mflc.protocol import messages as M


EV_SUCCESS, EV_CART, EV_RANGE, EV_COLLISION, EV_END = 0x01, 0x02, 0x08, 0x10, 0x20


# ------------------------------------------------------------------ discretisation contract (discretise.h)
def q16(v: float) -> int:
    r = abs(v) * 65536
    n = int(r + 0.5)
    return n if v >= 0 else -n


class Axis:
    def __init__(self, mn: float, mx: float, st: float) -> None:
        self.mn, self.mx, self.st = q16(mn), q16(mx), q16(st)
        self.n = (self.mx - self.mn + self.st // 2) // self.st + 1

    def index(self, v: float) -> int:
        i = (2 * (q16(v) - self.mn) + self.st) // (2 * self.st)
        return min(max(i, 0), self.n - 1)

    def value(self, i: int) -> float:
        return (self.mn + i * self.st) / 65536

    def pack(self) -> bytes:
        return struct.pack("<iii", self.mn, self.mx, self.st)


def disc_hash(state_axes: list[Axis], action_axes: list[Axis], order: int = 0) -> int:
    blob = bytes([1, len(state_axes), len(action_axes), order]) + b"".join(a.pack() for a in state_axes + action_axes)
    return zlib.crc32(blob) & 0xFFFFFFFF


def centre_out(n: int, i: int) -> int:
    """The D2 drone's action order (firmware/core/discretise.h): 0 -> n // 2, then one below, one above, ..."""
    c = n // 2
    return c - (i + 1) // 2 if i % 2 else c + i // 2


# ------------------------------------------------------------------ link helpers
@pytest.fixture(params=[pytest.param("native", marks=pytest.mark.native), pytest.param("qemu", marks=pytest.mark.qemu)])
def fw(request):
    if request.param == "native":
        conn = f"native:{need(build_dir('native') / 'mflc_fw', 'native firmware')}"
    else:
        if shutil.which(os.environ.get("MFLC_QEMU", "qemu-system-arm")) is None:
            if os.environ.get("MFLC_REQUIRE_BUILDS") == "1":
                pytest.fail("qemu-system-arm not installed")
            pytest.skip("qemu-system-arm not installed")
        conn = f"qemu:{need(build_dir('stm32') / 'mflc_fw.elf', 'STM32F405 image')}"
    client = open_firmware(conn)
    client.timeout = 10.0  # QEMU answers slower than the native process
    try:
        client.set_param("failsafe_ticks", 100000)
        client.set_param("telemetry_ticks", 0)
        yield client
    finally:
        client.close()


def step(fw: FirmwareClient, msg: M.Message, reply: type[M.Message]) -> tuple[M.Message, list[M.ExperienceMsg]]:
    """One lockstep tick: the actuator frame must echo the sensor frame's tick; experience of that tick."""
    fw.send(msg)
    act = fw.wait_for(reply, what=reply.NAME)
    assert act.tick == msg.tick, f"{reply.NAME} echoed tick {act.tick}, sent {msg.tick}"
    return act, fw.drain(M.ExperienceMsg)


def end_episode(fw: FirmwareClient, command: int = 2) -> list[M.ExperienceMsg]:
    # the reply to this EPISODE by its sequence id (the firmware sends the episode's records before it): any
    # HEARTBEAT would do only on a quiet machine, where no earlier request was answered twice after a resend
    fw.episode(command)
    return fw.drain(M.ExperienceMsg)


def entry(v: float) -> int:
    return int(round(v * 4096))


# ------------------------------------------------------------------ D2 lean
LEAN_TH = Axis(-1.0, 1.0, 0.05)
LEAN_V = Axis(0.0, 100.0, 20.0)


def cart(tick: int, x: float = 0.0, xdot: float = 0.0, theta: float = 0.0, omega: float = 0.0) -> M.HilCartMsg:
    return M.HilCartMsg(tick=tick & 0xFFFF, x=round(x * 1e4), xdot=round(xdot * 1e3), theta=round(theta * 1e4),
                        omega=round(omega * 1e3))


def lean_setup(fw: FirmwareClient, t0: np.ndarray, t1: np.ndarray, tick: int) -> int:
    fw.set_param("design", 2)
    assert LEAN_TH.n == 41 and LEAN_V.n == 6
    h = disc_hash([LEAN_TH], [LEAN_V])
    for tid, t in ((0, t0), (1, t1)):
        st = fw.push_table(tid, t, version=1, disc_hash=h)
        assert st.state == M.TableState.READY, st
    act, _ = step(fw, cart(tick), M.ActCartMsg)  # IDLE tick: the tables swap in at its boundary
    assert act.section == 0 and act.volts == 0
    fw.set_mode(M.Mode.LOCKSTEP, M.Policy.GREEDY)
    return tick + 1


def test_d2_lean_operation_from_tables(fw):
    t0 = np.zeros((41, 6), np.int16)
    t1 = np.zeros((41, 6), np.int16)
    t0[LEAN_TH.index(0.1), LEAN_V.index(100)] = entry(0.6)   # acceleration: theta_T1 = 0.1, V_out1 = 100
    t0[LEAN_TH.index(-0.3), LEAN_V.index(20)] = entry(0.5)
    t1[LEAN_TH.index(-0.05), LEAN_V.index(60)] = entry(0.4)  # deceleration: theta_T2 = -0.05, V_out2 = 60
    t1[LEAN_TH.index(0.5), LEAN_V.index(0)] = entry(-0.5)
    tick = lean_setup(fw, t0, t1, 65530)  # the tick field wraps during the run
    fw.episode(1, episode=7, target=(0.5, 0.0))

    theta = 0.08  # PD: V = 700 (theta - theta_T) + 14 omega, saturated to 24 V
    phases, volts, flags = [], [], []
    for _ in range(16):
        act, exps = step(fw, cart(tick, x=0.1, theta=theta), M.ActCartMsg)
        assert not exps
        assert act.section == 4
        phases.append((act.flags >> 4) & 3)
        volts.append(act.volts / 100)
        flags.append(act.flags)
        tick += 1
    assert flags[0] & 8 and not any(f & 8 for f in flags[1:]), "one selection, on the first tick"
    # ACCEL with theta_T1 = 0.1 (grid point -1 + 22 * step in Q16.16): about -14 V per tick until sum |V|
    # >= 100 (8 ticks)
    v_acc = 700 * (theta - LEAN_TH.value(LEAN_TH.index(0.1)))
    assert phases[:8] == [1] * 8 and volts[:8] == [pytest.approx(v_acc, abs=0.02)] * 8
    # DECEL with theta_T2 = -0.05: 700 * 0.13 = 91 V saturated at 24 V until sum >= 60 (3 ticks)
    assert phases[8:11] == [2] * 3 and volts[8:11] == [24.0] * 3
    assert all(f & 4 for f in flags[8:11]), "saturation bit"
    # HOLD, back to hover (d2l_hold = 1, the default): the inverted stabiliser; xdot = 0 latches the position at
    # once, so only k_theta theta acts: 52 V/rad * 0.08 rad = 4.16 V
    assert phases[11:] == [3] * 5 and volts[11:] == [pytest.approx(52.0 * theta, abs=0.02)] * 5
    # d2l_hold = 0: the lean PD with theta_T = 0 instead: 700 * 0.08 = 56 V, saturated
    fw.set_param("d2l_hold", 0)
    fw.episode(1, episode=8, target=(0.5, 0.0))
    for _ in range(12):
        act, _ = step(fw, cart(tick, x=0.1, theta=theta), M.ActCartMsg)
        tick += 1
    assert (act.flags >> 4) & 3 == 3 and act.volts / 100 == 24.0
    fw.set_param("d2l_hold", 1)
    fw.episode(1, episode=7, target=(0.5, 0.0))
    for _ in range(16):
        step(fw, cart(tick, x=0.1, theta=theta), M.ActCartMsg)
        tick += 1

    exps = end_episode(fw)
    assert [e.table_id for e in exps] == [0, 1]
    a, d = exps
    assert (a.state, a.action, a.next_state, a.next_action) == (LEAN_TH.index(0.1), 5, LEAN_TH.index(-0.05), 3)
    assert (d.state, d.action, d.next_state, d.next_action) == (LEAN_TH.index(-0.05), 3, LEAN_TH.index(-0.05), 0xFFFF)
    for e in exps:
        assert e.events & EV_END
        assert e.raw[0] == 1000 and e.raw[2] == 800  # final x [1e-4 m], theta [1e-4 rad]
        assert e.raw[4] == 500 and e.raw[5] == 1000  # target [1e-3 m], x at the selection [1e-4 m]
        assert list(e.raw[6:10]) == [3, 8, 3, 16]    # phase at the end, ticks in ACCEL, DECEL, operation


def test_d2_lean_zero_budgets_skip_to_hold_and_epsilon_explores(fw):
    t0 = np.zeros((41, 6), np.int16)  # all equal: greedy takes the lowest flat index, V_out = 0
    t1 = np.zeros((41, 6), np.int16)
    tick = lean_setup(fw, t0, t1, 0)
    fw.episode(1, target=(-0.3, 0.0))
    act, _ = step(fw, cart(tick), M.ActCartMsg)
    assert act.flags & 8 and (act.flags >> 4) & 3 == 3, "both budgets 0: HOLD on the first tick"
    exps = end_episode(fw)
    assert [(e.table_id, e.state, e.action) for e in exps] == [(0, 0, 0), (1, 0, 0)]

    # epsilon = 1: every selection explores uniformly over all 246 (theta_T, V_out) pairs of each table
    fw.set_mode(M.Mode.LOCKSTEP, M.Policy.EPSILON_GREEDY, epsilon=1.0, seed=5)
    seen = set()
    for ep in range(12):
        fw.episode(1, episode=ep)
        tick += 1
        step(fw, cart(tick), M.ActCartMsg)
        for e in end_episode(fw):
            seen.add((e.table_id, e.state * 6 + e.action))
    assert len(seen) > 12, "exploration covers many flat actions"


# ------------------------------------------------------------------ D2 drone
DR_P = Axis(-10.0, 10.0, 2.0)
DR_A = Axis(-0.25, 0.25, 0.05)


def drone_state(x: float, y: float, vx: float, vy: float) -> int:
    return ((DR_P.index(x) * 11 + DR_P.index(y)) * 11 + DR_P.index(vx)) * 11 + DR_P.index(vy)


def drone(tick: int, x: float, y: float, vx: float = 0.0, vy: float = 0.0, z: float = 1.0) -> M.HilDroneMsg:
    return M.HilDroneMsg(tick=tick & 0xFFFF, pos=(round(x * 1e3), round(y * 1e3), round(z * 1e3)),
                         vel=(round(vx * 1e3), round(vy * 1e3), 0), att=(0, 0, 0))


def one_hot(best: int, n: int = 11, v: float = 0.5) -> list[int]:
    row = [entry(-0.1)] * n
    row[best] = entry(v)
    return row


def test_d2_drone_sparse_knowledge_decisions_and_pd(fw):
    fw.set_param("design", 3)
    info = fw.hello()
    assert info.design == "D2_DRONE" and info.max_tables == 3 and info.table_capacity == 16384
    h = disc_hash([DR_P, DR_P, DR_P, DR_P], [DR_A], order=1)
    s0, s1 = drone_state(-6, -4, 0, 0), drone_state(-2, -2, 2, 0)
    best = {0: (8, 1), 1: (2, 9), 2: (6, 5)}  # table -> best action in s0, s1
    for tid in range(3):
        rows = {s0: one_hot(best[tid][0]), s1: one_hot(best[tid][1]), 14640: one_hot(0)}
        st = fw.push_sparse_table(tid, rows, n_states=11**4, n_actions=11, version=1, disc_hash=h)
        assert st.state == M.TableState.READY, st
    tick = 100
    step(fw, drone(tick, -6, -4), M.ActDroneMsg)
    fw.set_mode(M.Mode.LOCKSTEP, M.Policy.GREEDY)
    fw.episode(1, episode=1, target=(4.0, 4.0))

    def angles(act: M.ActDroneMsg) -> tuple[float, ...]:
        return tuple(round(a / 1e4, 4) for a in act.att)

    want0 = tuple(DR_A.value(centre_out(11, best[t][0])) for t in range(3))
    for k in range(100):  # decision on the first tick, held for the 1 s renewal period
        tick += 1
        act, exps = step(fw, drone(tick, -6, -4), M.ActDroneMsg)
        assert bool(act.flags & 8) == (k == 0) and not act.flags & 16
        assert angles(act) == pytest.approx(want0, abs=1e-4)
        assert act.thrust == 32768
        assert not exps
    tick += 1
    act, exps = step(fw, drone(tick, -2, -2, vx=2.0), M.ActDroneMsg)  # 101st tick: renewal
    assert act.flags & 8
    assert angles(act) == pytest.approx(tuple(DR_A.value(centre_out(11, best[t][1])) for t in range(3)), abs=1e-4)
    assert [e.table_id for e in exps] == [0, 1, 2]
    for e in exps:
        assert (e.state, e.action, e.next_state, e.next_action) == (s0, best[e.table_id][0], s1, best[e.table_id][1])
        assert list(e.raw[:5]) == [-2000, -2000, 2000, 0, 1000]
        assert e.raw[5] == round(np.hypot(10, 8) * 1000) - 1 or e.raw[5] == round(np.hypot(10, 8) * 1000)
        assert abs(e.raw[6] - np.hypot(6, 6) * 1000) <= 1 and e.raw[7] == 0 and list(e.raw[8:10]) == [4000, 4000]

    # an absent state reads the default 0 everywhere: greedy takes action 0, the level angle, at the next renewal
    for _ in range(100):
        tick += 1
        act, exps = step(fw, drone(tick, 8, 8), M.ActDroneMsg)
    assert act.flags & 8 and angles(act) == pytest.approx((0.0, 0.0, 0.0), abs=1e-4)

    # within 1 m of the goal the position PDs fly: pitch = -0.15 (4 - x) + 0.3 vx, roll = 0.15 (4 - y) - 0.3 vy
    tick += 1
    act, exps = step(fw, drone(tick, 3.5, 4.2, vx=0.1), M.ActDroneMsg)
    assert act.flags & 16 and not act.flags & 8
    assert angles(act) == pytest.approx((0.15 * -0.2, -0.15 * 0.5 + 0.3 * 0.1, 0.0), abs=2e-4)
    assert [e.table_id for e in exps] == [0, 1, 2]
    assert all(e.events & EV_SUCCESS and e.next_action == 0xFFFF for e in exps)
    for _ in range(5):
        tick += 1
        act, exps = step(fw, drone(tick, 4.0, 4.0), M.ActDroneMsg)
        assert act.flags & 16 and not exps and angles(act) == pytest.approx((0, 0, 0), abs=1e-4)
    tick += 1
    act, _ = step(fw, drone(tick, -6, -4), M.ActDroneMsg)  # leaving the circle decides at once
    assert act.flags & 8 and not act.flags & 16 and angles(act) == pytest.approx(want0, abs=1e-4)
    exps = end_episode(fw)
    assert [e.table_id for e in exps] == [0, 1, 2] and all(e.events & EV_END and e.next_action == 0xFFFF for e in exps)


def test_d2_drone_sparse_capacity(fw):
    fw.set_param("design", 3)
    h = disc_hash([DR_P, DR_P, DR_P, DR_P], [DR_A], order=1)
    cap = 16384 // 24  # records of a uint16 state and 11 int16 entries (firmware/core/qtable.h)
    assert cap == 682
    rows = {s * 21: [s % 100] * 11 for s in range(cap)}  # spread over the 14,641 states
    st = fw.push_sparse_table(2, rows, n_states=11**4, n_actions=11, version=1, disc_hash=h)
    assert st.state == M.TableState.READY
    rows[14640] = [1] * 11
    with pytest.raises(FirmwareRefused) as e:
        fw.push_sparse_table(1, rows, n_states=11**4, n_actions=11, version=1, disc_hash=h)
    assert e.value.code == "NOSPACE"


# ------------------------------------------------------------------ D3
D3_G = Axis(-10.0, 10.0, 2.0)
D3_O = Axis(-2.0, 2.0, 0.5)
D3_ROT = Axis(-1.0, 1.0, 0.5)
D3_TR = Axis(0.1, 0.5, 0.2)


def robot(tick: int, gd: float, gb: float, od: float, ob: float, flags: int = 1, od2: float = 30.0,
          ob2: float = 0.0) -> M.HilRobotMsg:
    """A HIL_ROBOT frame; the second obstacle none (30 m) unless given."""
    return M.HilRobotMsg(tick=tick & 0xFFFF, x=0, y=0, heading=0, goal_dist=round(gd * 1e3),
                         goal_bearing=round(gb * 1e4), obst_dist=round(od * 1e3), obst_bearing=round(ob * 1e4),
                         obst2_dist=round(od2 * 1e3), obst2_bearing=round(ob2 * 1e4), flags=flags)


def d3_states(gd: float, gb: float, od: float, ob: float) -> tuple[int, int]:
    return D3_G.index(gd if gb >= 0 else -gd), D3_O.index(od if ob >= 0 else -od)


def test_d3_compound_merge_and_source(fw):
    fw.set_param("design", 4)
    assert (D3_G.n, D3_O.n, D3_ROT.n, D3_TR.n) == (11, 9, 5, 3)
    rng = np.random.default_rng(3)
    q1 = rng.integers(0, 4097, size=(11, 15)).astype(np.int16)  # values in [0, 1] (Q3.12)
    q2 = rng.integers(0, 4097, size=(9, 15)).astype(np.int16)
    q2[:, 4] = q1[:, 4].max()  # a column where the goal agent is always the minimum source (ties: K = 0)
    for tid, (t, ax) in enumerate(((q1, D3_G), (q2, D3_O))):
        st = fw.push_table(tid, t, version=1, disc_hash=disc_hash([ax], [D3_ROT, D3_TR]))
        assert st.state == M.TableState.READY
    tick = 0
    step(fw, robot(tick, 5, 0.3, 1, -0.5, flags=0), M.ActRobotMsg)
    fw.set_mode(M.Mode.LOCKSTEP, M.Policy.GREEDY)
    fw.episode(1, target=(3.0, 2.0))

    frames = [(gd, gb, od, ob) for gd in (0.4, 3.1, 6.0, 9.5) for gb in (-1.0, 0.2) for od in (0.2, 1.3, 2.5)
              for ob in (-0.3, 0.9)]
    prev = None
    sources = set()
    for i, f in enumerate(frames):
        tick += 1
        collision = 2 if i == 5 else 0
        act, exps = step(fw, robot(tick, *f, flags=1 | collision), M.ActRobotMsg)
        sg, so = d3_states(*f)
        q_all = np.minimum(q1[sg], q2[so])
        a = int(np.argmax(q_all))
        k = 1 if q2[so, a] < q1[sg, a] else 0
        sources.add(k)
        assert act.flags & 8
        assert act.rotation == round(D3_ROT.value(a // 3) * 1e4) and act.travel == round(D3_TR.value(a % 3) * 1e3)
        if prev is None:
            assert not exps
        else:
            (pa, pk, ps) = prev
            assert len(exps) == 1
            e = exps[0]
            assert e.table_id == pk
            assert (e.state, e.action, e.next_state, e.next_action) == (ps[pk], pa, (sg, so)[pk], a)
            assert bool(e.events & EV_COLLISION) == (i == 5)
            assert list(e.raw[:4]) == [round(f[0] * 1e3), round(f[1] * 1e4), round(f[2] * 1e3), round(f[3] * 1e4)]
            assert list(e.raw[7:11]) == [ps[0], ps[1], sg, so]
            assert bool(e.events & EV_SUCCESS) == (f[0] <= 0.3)
        prev = (a, k, (sg, so))
    assert sources == {0, 1}, "both agents were the source of some executed action"

    # while the command runs (done flag clear) the firmware holds it and decides nothing
    for _ in range(3):
        tick += 1
        act2, exps = step(fw, robot(tick, 1.0, 0.5, 1.0, 0.5, flags=0), M.ActRobotMsg)
        assert not act2.flags & 8 and not exps and (act2.rotation, act2.travel) == (act.rotation, act.travel)
    exps = end_episode(fw)
    assert len(exps) == 1 and exps[0].next_action == 0xFFFF and exps[0].events & EV_END
    assert exps[0].table_id == prev[1]
    tick += 1
    act3, _ = step(fw, robot(tick, 1.0, 0.5, 1.0, 0.5, flags=1), M.ActRobotMsg)
    assert not act3.flags & 8 and (act3.rotation, act3.travel) == (0, 0), "no command after the episode ended"


def test_designs_refuse_the_wrong_sensor_frame(fw):
    fw.set_param("design", 4)
    fw.send(cart(1))
    with pytest.raises(FirmwareRefused) as e:
        fw.wait_for(M.ActCartMsg)
    assert e.value.code == "STATE"


# ------------------------------------------------------------------ STM32 image size
def test_stm32_image_fits_sram():
    elf = need(build_dir("stm32") / "mflc_fw.elf", "STM32F405 image")
    size = shutil.which("arm-none-eabi-size")
    if size is None:
        pytest.skip("arm-none-eabi-size not installed")
    out = subprocess.run([size, "-A", str(elf)], capture_output=True, text=True, check=True).stdout
    sections = {}
    for line in out.splitlines():
        parts = line.split()
        if len(parts) >= 3 and parts[0].startswith(".") and parts[1].isdigit():
            sections[parts[0]] = (int(parts[1]), int(parts[2]))
    sram = [(n, s) for n, (s, addr) in sections.items() if 0x20000000 <= addr < 0x20020000]
    used = sum(s for _, s in sram)
    assert used <= 128 * 1024, sram
    assert sections.get(".stack", (0, 0))[0] >= 8 * 1024, "the stack reservation is in the image"
    # 3 tables x 2 slots of 16 KB are in .bss
    assert sections[".bss"][0] >= 3 * 2 * 16384


def _clear_of_boundaries(v: float, ax: Axis, margin: float = 0.01) -> bool:
    rel = (v - ax.mn / 65536) / (ax.st / 65536)
    return abs(rel - np.floor(rel) - 0.5) > margin


def _d3_xy_greedy(fw, seed: int, tables=None, **params: float):
    """D3 with the seed's {dX, dY} states, Q1 (121 x 15) and Q2 (81 x 15) pushed (``tables`` (q1, q2), else random),
    a greedy episode started on tick 0: (rng, q1, q2)."""
    fw.set_param("design", 4)
    fw.set_param("d3_state_dims", 2)
    for name, value in params.items():
        fw.set_param(name, value)
    rng = np.random.default_rng(seed)
    if tables is None:
        q1 = rng.integers(0, 4097, size=(121, 15)).astype(np.int16)
        q2 = rng.integers(0, 4097, size=(81, 15)).astype(np.int16)
    else:
        q1, q2 = tables
    for tid, (t, ax) in enumerate(((q1, D3_G), (q2, D3_O))):
        st = fw.push_table(tid, t, version=1, disc_hash=disc_hash([ax, ax], [D3_ROT, D3_TR]))
        assert st.state == M.TableState.READY
    step(fw, robot(0, 5, 0.3, 1, -0.5, flags=0), M.ActRobotMsg)
    fw.set_mode(M.Mode.LOCKSTEP, M.Policy.GREEDY)
    fw.episode(1, target=(3.0, 2.0))
    return rng, q1, q2


def test_d3_seed_xy_states(fw):
    """d3_state_dims = 2: the agents' states are the seed's {dX, dY} (forward, left) in the robot frame."""
    import math

    rng, q1, q2 = _d3_xy_greedy(fw, 11)
    tick = 0
    checked = 0
    prev = None
    for gd, gb, od, ob in rng.uniform((0.2, -3.1, 0.1, -3.1), (9.5, 3.1, 2.4, 3.1), size=(40, 4)):
        gd, gb, od, ob = round(gd, 3), round(gb, 4), round(od, 3), round(ob, 4)
        g = (gd * math.cos(gb), gd * math.sin(gb))
        o = (od * math.cos(ob), od * math.sin(ob))
        if not all(_clear_of_boundaries(v, D3_G) for v in g) or not all(_clear_of_boundaries(v, D3_O) for v in o):
            continue
        sg = D3_G.index(g[0]) * 11 + D3_G.index(g[1])
        so = D3_O.index(o[0]) * 9 + D3_O.index(o[1])
        tick += 1
        act, exps = step(fw, robot(tick, gd, gb, od, ob), M.ActRobotMsg)
        a = int(np.argmax(np.minimum(q1[sg], q2[so])))
        k = 1 if q2[so, a] < q1[sg, a] else 0
        assert act.flags & 8
        assert act.rotation == round(D3_ROT.value(a // 3) * 1e4) and act.travel == round(D3_TR.value(a % 3) * 1e3)
        if prev is not None:
            e = exps[0]
            assert (e.table_id, e.state, e.action) == (prev[1], prev[2][prev[1]], prev[0])
            assert e.next_state == (sg, so)[prev[1]] and e.next_action == a
        prev = (a, k, (sg, so))
        checked += 1
    assert checked >= 20


def test_d3_obstacle_offset_keeps_the_direction_at_contact(fw):
    """d3_o_offset: the obstacle state is recognised from the clearance plus the offset, as mflc.learning.d3
    recognise does with recognition.obstacle_offset_m; at contact the state still says where the obstacle is."""
    import math

    rng, q1, q2 = _d3_xy_greedy(fw, 12, d3_o_offset=0.5)
    tick = 0
    prev = None
    checked = 0
    seen = set()
    for gd, gb, od, ob in rng.uniform((0.2, -3.1, 0.0, -3.1), (9.5, 3.1, 0.2, 3.1), size=(40, 4)):
        gd, gb, od, ob = round(gd, 3), round(gb, 4), round(od, 3), round(ob, 4)
        g = (gd * math.cos(gb), gd * math.sin(gb))
        o = ((od + 0.5) * math.cos(ob), (od + 0.5) * math.sin(ob))
        if not all(_clear_of_boundaries(v, D3_G) for v in g) or not all(_clear_of_boundaries(v, D3_O) for v in o):
            continue
        sg = D3_G.index(g[0]) * 11 + D3_G.index(g[1])
        so = D3_O.index(o[0]) * 9 + D3_O.index(o[1])
        assert so != 40  # never the centre cell, whatever the direction
        seen.add(so)
        tick += 1
        act, exps = step(fw, robot(tick, gd, gb, od, ob), M.ActRobotMsg)
        a = int(np.argmax(np.minimum(q1[sg], q2[so])))
        k = 1 if q2[so, a] < q1[sg, a] else 0
        if prev is not None:
            e = exps[0]
            assert (e.table_id, e.state, e.action) == (prev[1], prev[2][prev[1]], prev[0])
        prev = (a, k, (sg, so))
        checked += 1
    assert checked >= 20 and len(seen) >= 4


def test_d3_second_obstacle_joins_the_compound_merge_only(fw):
    """HIL_ROBOT's second-nearest obstacle: within the obstacle axis (clearance + d3_o_offset <= d3_o_max) the
    compound function merges the obstacle agent's row there too (Q_All = min(Q1, Q2 at both), K the obstacle
    agent if either of its rows is the minimum) and reports that state in the next record (raw[11], -1: none);
    beyond the axis, or in a training phase (one agent alone), it is ignored."""
    import math

    rng, q1, q2 = _d3_xy_greedy(fw, 13, d3_o_offset=0.5)

    def xy_state(d: float, b: float, ax: Axis, n: int) -> int | None:
        v = (d * math.cos(b), d * math.sin(b))
        return ax.index(v[0]) * n + ax.index(v[1]) if all(_clear_of_boundaries(c, ax) for c in v) else None

    tick = 0
    prev = None
    used = ignored = changed = 0
    for agents in (3, 2):
        fw.set_params({"d3_agents": agents})
        for gd, gb, od, ob, od2, ob2 in rng.uniform((0.2, -3.1, 0.0, -3.1, 0.0, -3.1), (9.5, 3.1, 1.4, 3.1, 2.4, 3.1),
                                                    size=(60, 6)):
            gd, gb, od, ob, od2, ob2 = (round(v, 3 if i % 2 == 0 else 4) for i, v in enumerate((gd, gb, od, ob, od2, ob2)))
            sg, so = xy_state(gd, gb, D3_G, 11), xy_state(od + 0.5, ob, D3_O, 9)
            in_range = od2 + 0.5 <= 2.0 - 0.002
            so2 = xy_state(od2 + 0.5, ob2, D3_O, 9) if in_range else -1
            if sg is None or so is None or so2 is None or abs(od2 + 0.5 - 2.0) < 0.002:
                continue
            tick += 1
            act, exps = step(fw, robot(tick, gd, gb, od, ob, od2=od2, ob2=ob2), M.ActRobotMsg)
            rows = [q1[sg], q2[so]] if agents == 3 else [q2[so]]
            merged = agents == 3 and so2 >= 0
            if merged:
                rows.append(q2[so2])
            q_all = np.min(rows, axis=0)
            a = int(np.argmax(q_all))
            k = 1 if agents == 2 or min(int(r[a]) for r in rows[1:]) < int(q1[sg, a]) else 0
            assert act.rotation == round(D3_ROT.value(a // 3) * 1e4) and act.travel == round(D3_TR.value(a % 3) * 1e3)
            if merged:
                used += 1
                changed += a != int(np.argmax(np.minimum(q1[sg], q2[so])))
            else:
                ignored += 1
            if prev is not None:
                e = exps[0]
                assert (e.table_id, e.state, e.action) == (prev[1], prev[2], prev[0])
                assert e.raw[11] == prev[3]
            prev = (a, k, (sg, so)[k], so2 if merged else -1)
    assert used >= 15 and ignored >= 15 and changed >= 3, (used, ignored, changed)


def test_d3_compound_ties_turn_away_from_the_nearest_obstacle(fw):
    """A row of equal values (the obstacle agent near contact, where every action ended inside the contact
    clearance and its values fell to 0): in the compound function the merge's tie turns away from the nearest
    obstacle, the largest left turn with it on the right and the largest right turn with it on the left, each
    with the shortest travel; straight ahead (the centre column of its state) and in the obstacle agent's own
    training phase the tie stays with action 0. The record names the action executed and the source agent."""
    import math

    q1 = np.random.default_rng(21).integers(1, 4097, size=(121, 15)).astype(np.int16)  # an opinion everywhere
    q2 = np.zeros((81, 15), np.int16)  # the obstacle agent objects equally to every action
    _d3_xy_greedy(fw, 21, (q1, q2), d3_o_offset=0.5)
    left_turn, right_turn = 4 * 3, 0  # (rotation +1 rad, travel 0.1 m), (rotation -1 rad, travel 0.1 m)
    tick = 0
    seen: dict[tuple[int, str], int] = {}
    prev = None
    for agents in (3, 2):
        fw.set_param("d3_agents", agents)
        for ob, side in ((-1.2, "right"), (-2.6, "right"), (1.2, "left"), (2.6, "left"), (0.0, "ahead")):
            od = 0.1
            lat = D3_O.index((od + 0.5) * math.sin(ob))
            assert (lat < 4, lat > 4) == (side == "right", side == "left"), (ob, lat)
            tick += 1
            act, exps = step(fw, robot(tick, 4.0, 0.4, od, ob), M.ActRobotMsg)
            a = round((act.rotation / 1e4 + 1.0) / 0.5) * 3 + round((act.travel / 1e3 - 0.1) / 0.2)
            want = left_turn if agents == 3 and side == "right" else right_turn
            assert a == want, (agents, side, a)
            seen[agents, side] = a
            if prev is not None:
                e = exps[0]
                assert (e.action, e.table_id) == prev, "the record names the executed action and its source agent"
            prev = (a, 1)  # Q_All = Q2 = 0 < Q1: the obstacle agent is the source in both cases
    assert seen[3, "right"] != seen[3, "left"] and seen[2, "right"] == seen[2, "left"]
