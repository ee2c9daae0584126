"""Lockstep D1 through the real firmware image in QEMU (and the native build): greedy decisions, tick echo,
and bit-for-bit agreement between the native process and the STM32F405 image.

The host pushes a hand-made D1 table (165 states x 9 actions, discretisation hash computed here from the
contract in firmware/core/discretise.h), selects LOCKSTEP + GREEDY with decisions forced every 3 ticks
(d1_renew_ticks = 3 | 3 << 16: a renewal every 3 ticks, no renewal limit), and feeds synthetic HIL_CART frames that keep the controller in its
swing section (|theta| near pi, x inside the learning range). Every EXPERIENCE record with a next action
must carry the argmax (ties: lowest index) of the pushed row of the state recognised from that tick's
x and omega (nearest grid point), and every ACT_CART must echo its tick.
"""

from __future__ import annotations

import shutil
import struct
import zlib

import numpy as np
import pytest

from conftest import build_dir, need
from mflc.link.client import open_firmware
from mflc.protocol import messages as M

N_TICKS = 400
HEARTBEAT_EVERY = 20
MAX_TICKS = 3  # a decision at the latest every 3 ticks (earlier at a bottom crossing)
SWING = 1  # ACT_CART.section of the swing (firmware/core/control.h, enum d1_section)

# ---------------------------------------------------------------------------------------- the contract


def q16(value: float) -> int:
    """Q16.16 raw of a parameter value, rounded half away from zero (discretise.h)."""
    v = abs(value) * 65536
    r = int(v + 0.5)
    return r if value >= 0 else -r


def axis_param(name: str) -> int:
    return M.PARAMS[name].default


def d1_axes() -> tuple[list[tuple[int, int, int]], list[tuple[int, int, int]]]:
    """(state axes x, omega), (action axis dx) as Q16.16 raw (min, max, step): the schema defaults."""
    st = [(axis_param("d1_x_min"), axis_param("d1_x_max"), axis_param("d1_x_step")),
          (axis_param("d1_w_min"), axis_param("d1_w_max"), axis_param("d1_w_step"))]
    act = [(axis_param("d1_dx_min"), axis_param("d1_dx_max"), axis_param("d1_dx_step"))]
    return st, act


def disc_hash(state_axes, action_axes) -> int:
    """CRC-32 of the canonical serialisation (discretise.h)."""
    blob = bytes([1, len(state_axes), len(action_axes), 0]) + b"".join(
        struct.pack("<iii", mn, mx, st) for (mn, mx, st) in [*state_axes, *action_axes])
    return zlib.crc32(blob) & 0xFFFFFFFF


def axis_bins(axis: tuple[int, int, int]) -> int:
    mn, mx, st = axis
    return (mx - mn + st // 2) // st + 1


def axis_index(axis: tuple[int, int, int], v: int) -> int:
    """Nearest grid point, half-way goes up, clamped to the edge bins (floor division as in int64 C)."""
    mn, _, st = axis
    i = (2 * (v - mn) + st) // (2 * st)
    return min(max(i, 0), axis_bins(axis) - 1)


def from_raw(v: int, div: int) -> int:
    """app_from_raw: v * 65536 / div rounded half away from zero (C truncating division)."""
    n = v * 65536
    q = n + div // 2 if n >= 0 else n - div // 2
    return abs(q) // div * (1 if q >= 0 else -1)


def state_of(x_raw: int, omega_raw: int) -> int:
    (ax, aw), _ = d1_axes()
    return axis_index(ax, from_raw(x_raw, 10000)) * axis_bins(aw) + axis_index(aw, from_raw(omega_raw, 1000))


def greedy(row: np.ndarray) -> int:
    return int(np.argmax(row))  # numpy: first maximum = lowest index on ties


# ---------------------------------------------------------------------------------------- the run


def make_table() -> np.ndarray:
    rng = np.random.default_rng(20261214)
    t = rng.integers(-4096, 4096, size=(165, 9), dtype=np.int16)
    # rows with ties at the maximum, to check the lowest-index rule
    for s in range(0, 165, 4):
        hi = int(t[s].max())
        cols = rng.choice(9, size=3, replace=False)
        t[s, cols] = hi + 1
    return t


def make_inputs(n: int) -> list[tuple[int, int, int, int]]:
    """(x, xdot, theta, omega) raw HIL_CART values: swing section, inside the learning range."""
    rng = np.random.default_rng(7)
    out = []
    for _ in range(n):
        x = int(rng.integers(-9800, 9801))            # +-0.98 m: inside the track guard, edge bins included
        xdot = int(rng.integers(-2000, 2001))
        mag = int(rng.integers(25000, 31416))          # |theta| 2.5 .. pi: far from the capture angle
        theta = mag if rng.random() < 0.5 else -mag
        omega = int(rng.integers(-16000, 16001))       # beyond +-14 too: edge bins
        out.append((x, xdot, theta, omega))
    return out


def run_lockstep(conn: str) -> tuple[list[tuple], list[tuple], list[tuple[int, int, int, int]], np.ndarray]:
    table = make_table()
    sa, aa = d1_axes()
    assert [axis_bins(a) for a in sa] == [11, 15] and axis_bins(aa[0]) == 9
    inputs = make_inputs(N_TICKS)
    acts: list[tuple] = []
    exps: list[tuple] = []
    with open_firmware(conn) as fw:
        assert fw.info is not None and fw.info.design == "D1_SWINGUP"
        fw.set_params({"d1_renew_ticks": MAX_TICKS | (MAX_TICKS << 16), "d1_renewal_limit": 0, "failsafe_ticks": 50,
                       "experience": 1})
        st = fw.push_table(0, table, version=1, disc_hash=disc_hash(sa, aa))
        assert st.state == M.TableState.READY
        fw.set_mode(M.Mode.LOCKSTEP, M.Policy.GREEDY, seed=1)
        for k, (x, xdot, theta, omega) in enumerate(inputs):
            if k % HEARTBEAT_EVERY == 0:
                fw.heartbeat(k)
            tick = k + 1
            msg = M.HilCartMsg(tick=tick & 0xFFFF, x=x, xdot=xdot, theta=theta, omega=omega)
            fw.send(msg)
            act, ex = _wait_act(fw, tick)
            acts.append((act.tick, act.volts, act.section, act.flags))
            for e in ex:
                exps.append((k, e.tick, e.table_id, e.state, e.action, e.next_state, e.next_action, e.events,
                             tuple(e.raw)))
        fw.set_mode(M.Mode.IDLE)
    return acts, exps, inputs, table


def _wait_act(fw, tick: int):
    # HilCartMsg with raw values (FirmwareClient.step_cart takes SI floats); same reply handling
    import time

    want = tick & 0xFFFF
    got: list[M.ExperienceMsg] = []
    deadline = time.monotonic() + 5.0
    while True:
        while fw._queue:
            m = fw._queue.popleft()
            if isinstance(m, M.ExperienceMsg):
                got.append(m)
            elif isinstance(m, M.ActCartMsg):
                assert m.tick == want, f"ACT_CART for tick {m.tick}, expected {want} (skipped or duplicated)"
                return m, got
            elif isinstance(m, M.ErrorMsg):
                raise AssertionError(f"firmware ERROR {m}")
        assert time.monotonic() < deadline, f"no ACT_CART for tick {want}"
        fw._pump(0.05)


def check_run(acts, exps, inputs, table) -> None:
    assert [a[0] for a in acts] == [(k + 1) & 0xFFFF for k in range(len(inputs))]
    assert all(a[2] == 1 for a in acts), "left the swing section (ACT_CART.section 1)"
    assert all(not (a[3] & 1) for a in acts), "failsafe engaged"
    decisions = [e for e in exps if e[6] != 0xFFFF]
    assert len(decisions) >= len(inputs) // MAX_TICKS - 2
    # the first decision has no previous one: records start with the second; a renewal's decision is taken on
    # the tick after it (D1_PENDING_ACTION), so one on the last input tick has not been taken yet
    last_pending = decisions[-1][0] == len(inputs) - 1
    assert sum(1 for a in acts if a[3] & 8) == len(decisions) + (0 if last_pending else 1)
    for (k, _tick, table_id, _s, _a, next_state, next_action, _ev, _raw) in decisions:
        x, _, _, omega = inputs[k]
        assert table_id == 0
        assert next_state == state_of(x, omega), f"tick {k + 1}: state {next_state}, expected {state_of(x, omega)}"
        assert next_action == 0xFFFE, f"tick {k + 1}: next_action {next_action}, expected pending"
    # every decision is the greedy action of its state, and the records chain: the state of one is the
    # next_state of the previous
    for _k, _tick, _t, state, action, *_ in decisions:
        assert action == greedy(table[state]), f"action {action} for state {state}"
    for p, q in zip(decisions, decisions[1:]):
        assert q[3] == p[5]
    ties = {e[5] for e in decisions if (table[e[5]] == table[e[5]].max()).sum() > 1}
    assert ties, "no tie row was exercised"


_RESULTS: dict[str, tuple] = {}


def _available(conn: str) -> None:
    if conn == "native":
        need(build_dir("native") / "mflc_fw", "native firmware")
    else:
        if shutil.which("qemu-system-arm") is None:
            pytest.skip("qemu-system-arm not installed")
        image = "mflc_fw_semihost.elf" if conn == "qemu-semihost" else "mflc_fw.elf"
        need(build_dir("stm32") / image, "STM32F405 image")


@pytest.mark.parametrize("conn", [pytest.param("native", marks=pytest.mark.native),
                                  pytest.param("qemu", marks=pytest.mark.qemu),
                                  pytest.param("qemu-semihost", marks=pytest.mark.qemu)])
def test_lockstep_greedy_decisions(conn: str) -> None:
    _available(conn)
    acts, exps, inputs, table = run_lockstep(conn)
    check_run(acts, exps, inputs, table)
    _RESULTS[conn] = (acts, exps)


@pytest.mark.qemu
@pytest.mark.native
def test_native_and_qemu_agree_bit_for_bit() -> None:
    """The native process, the STM32F405 image on its USART and the QEMU test image on semihosting."""
    conns = ("native", "qemu", "qemu-semihost")
    for conn in conns:
        _available(conn)
    runs = {}
    for conn in conns:
        if conn not in _RESULTS:
            acts, exps, inputs, table = run_lockstep(conn)
            check_run(acts, exps, inputs, table)
            _RESULTS[conn] = (acts, exps)
        runs[conn] = _RESULTS[conn]
    n_acts, n_exps = runs["native"]
    for conn in conns[1:]:
        q_acts, q_exps = runs[conn]
        assert n_acts == q_acts, conn
        assert n_exps == q_exps, conn
