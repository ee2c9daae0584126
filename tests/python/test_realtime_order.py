"""Frame order of a control tick: free-running (real time) sends the actuator frame first, lockstep last.

In FREE_RUN the plant waits for the actuator command, so a tick's EXPERIENCE records go out after it (on a
board at 115200 baud a 45-byte record in front of it made the command 3.9 ms late). In LOCKSTEP the
actuator frame ends the tick for the host (its records are all in when it arrives), so they stay in front.
With telemetry_ticks = 1 every tick ends with a TELEMETRY carrying the tick number, and EXPERIENCE carries
it too, which gives each frame its tick. Native firmware; the order comes from firmware/app/app.c alone.
"""

from __future__ import annotations

import os
import select
import time

import numpy as np
import pytest

from conftest import build_dir, need
from mflc.link.firmware_proc import NativeFirmware
from mflc.protocol import messages as M
from mflc.protocol.framing import Deframer, encode_frame

ACTS = (M.ActCartMsg, M.ActDroneMsg, M.ActRobotMsg)


def _read_some(fw, timeout: float) -> bytes:
    """What the firmware has sent within timeout (not waiting for a byte count)."""
    r, _, _ = select.select([fw.fileno()], [], [], max(0.0, timeout))
    return os.read(fw.fileno(), 65536) if r else b""


def _session(fw, mode: M.Mode) -> int:
    """Handshake, D3 (a decision and its records whenever the sensor frame says the move is done), one
    TELEMETRY per tick, then `mode`. Returns the sequence id of the last request (the sensor frames carry it)."""
    d = Deframer()

    seq = 0

    def ask(msg, want):
        nonlocal seq
        if msg.HAS_SEQ:  # protocol v2: requests are numbered from 1 in a session, each once
            seq += 1
            msg.seq = seq
        fw.write(encode_frame(msg))
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            for m in d.feed_list(_read_some(fw, 0.2)):
                if isinstance(m, want):
                    return m
                assert not isinstance(m, (M.ErrorMsg, M.AckMsg)), m
        raise AssertionError(f"no {want.__name__}")

    ask(M.HelloMsg(protocol_version=M.PROTOCOL_VERSION, schema_hash=M.SCHEMA_HASH, nonce=7), M.HelloAckMsg)
    for name, value in (("design", int(M.Design.D3_ROBOT)), ("telemetry_ticks", 1), ("failsafe_ticks", 100000)):
        info = M.PARAMS[name]
        ask(M.ParamSetMsg(param_id=info.id, value=info.to_raw(value)), M.ParamValueMsg)
    ask(M.ModeMsg(mode=mode, policy=M.Policy.GREEDY, epsilon=0, seed=1), M.HeartbeatMsg)
    return seq


def _frames(fw, mode: M.Mode, n_ticks: int, seq: int) -> list[M.Message]:
    """Robot sensor frames for n_ticks, "move done" every 5th (lockstep: one per tick, each answered before the
    next; free run: one per 10 ms while the firmware ticks on its own timer)."""
    rng = np.random.default_rng(3)
    d = Deframer()
    out: list[M.Message] = []
    for k in range(1, n_ticks + 1):
        f = M.HilRobotMsg(tick=k, x=int(rng.integers(-5000, 5000)), y=int(rng.integers(-5000, 5000)),
                          heading=int(rng.integers(-31000, 31000)), goal_dist=int(rng.integers(0, 9000)),
                          goal_bearing=int(rng.integers(-31000, 31000)), obst_dist=int(rng.integers(0, 2000)),
                          obst_bearing=int(rng.integers(-31000, 31000)), flags=1 if k % 5 == 0 else 0, seq=seq)
        fw.write(encode_frame(f))
        deadline = time.monotonic() + (0.01 if mode == M.Mode.FREE_RUN else 5.0)
        while time.monotonic() < deadline:
            got = d.feed_list(_read_some(fw, deadline - time.monotonic()))
            out += got
            if mode == M.Mode.LOCKSTEP and any(isinstance(m, M.TelemetryMsg) for m in got):
                break
    deadline = time.monotonic() + 0.2
    while time.monotonic() < deadline:
        out += d.feed_list(_read_some(fw, 0.05))
    return out


def _ticks_with_records(msgs: list[M.Message]) -> dict[int, list[str]]:
    """tick -> the kinds of frame it sent, in order (a tick's frames end with its TELEMETRY)."""
    per_tick: dict[int, list[str]] = {}
    pending: list[str] = []
    for m in msgs:
        if isinstance(m, ACTS):
            pending.append("ACT")
        elif isinstance(m, M.ExperienceMsg):
            pending.append("EXP")
        elif isinstance(m, M.TelemetryMsg):
            per_tick[m.tick] = pending
            pending = []
    return {t: kinds for t, kinds in per_tick.items() if "EXP" in kinds}


@pytest.mark.native
@pytest.mark.parametrize("mode,first", [(M.Mode.FREE_RUN, "ACT"), (M.Mode.LOCKSTEP, "EXP")])
def test_actuator_frame_goes_first_in_real_time_only(mode, first):
    binary = need(build_dir("native") / "mflc_fw", "native firmware")
    with NativeFirmware(binary) as fw:
        seq = _session(fw, mode)
        ticks = _ticks_with_records(_frames(fw, mode, 150, seq))
    assert len(ticks) >= 10, f"too few ticks with records to judge: {ticks}"
    for t, kinds in ticks.items():
        assert kinds.count("ACT") == 1, (t, kinds)
        assert kinds[0] == first, f"tick {t}: {kinds}"
        if first == "ACT":
            assert set(kinds[1:]) == {"EXP"}, (t, kinds)
        else:
            assert kinds[-1] == "ACT", (t, kinds)
