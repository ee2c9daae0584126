"""CAN bus load per control tick of each design at 1 Mbit/s and 500 kbit/s, and the table transfer time over CAN
against serial.

Bus load: each design runs --ticks lockstep ticks through the native firmware over CAN (python-can's slcan
interface on a pty, ``can:slcan:native``); every frame of the ticks (sensor, actuator, experience, telemetry,
heartbeats) is captured and its length on the wire computed three ways: exactly (the frame's real bit stream,
its CRC-15 and its stuff bits), and the bounds without stuffing (47 + 8n bits for a standard data frame of n
bytes, interframe space included) and with worst-case stuffing (+ floor((34 + 8n - 1) / 4)). Load = bits per
tick / (bit rate x 10 ms).

Table transfer: the frames of FirmwareClient.push_table for the 1,485-entry D1 table (BEGIN, 6 CHUNKs, QUERY,
COMMIT one way; three TABLE_STATUS back) on a CAN bus at 1 Mbit/s and 500 kbit/s (exact bits, back to back)
against the same exchange's COBS bytes at 115200 and 921600 baud 8N1; and measured on this machine through
SLCAN on a pty and through the native firmware's pipe (emulated links: their times are the host's, not a bus's).
"""

from __future__ import annotations

import argparse
import sys
import time
import zlib
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common as C  # noqa: E402
from mflc.link.client import FirmwareClient  # noqa: E402
from mflc.link.transport import open_transport  # noqa: E402
from mflc.protocol.can import encode_can  # noqa: E402
from mflc.protocol.framing import encode_frame  # noqa: E402

M = C.M
RATES = (1_000_000, 500_000)
TICK_S = 0.01


def _crc15(bits: list[int]) -> int:
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return crc


def frame_bits(ident: int, data: bytes) -> int:
    """Bits of a classic standard data frame on the wire, stuff bits and 3-bit interframe space included."""
    bits = [0]  # SOF
    bits += [(ident >> (10 - i)) & 1 for i in range(11)]
    bits += [0, 0, 0]  # RTR (data), IDE (standard), r0
    bits += [(len(data) >> (3 - i)) & 1 for i in range(4)]
    for byte in data:
        bits += [(byte >> (7 - i)) & 1 for i in range(8)]
    crc = _crc15(bits)
    bits += [(crc >> (14 - i)) & 1 for i in range(15)]
    stuff, run, last = 0, 0, None
    for b in bits:  # a bit of the other level after five equal ones; stuff bits count in the next run
        if b == last:
            run += 1
        else:
            run, last = 1, b
        if run == 5:
            stuff += 1
            last, run = 1 - b, 1
    return len(bits) + stuff + 13  # + CRC delimiter, ACK slot, ACK delimiter, EOF 7, IFS 3


def bounds(n: int) -> tuple[int, int]:
    """(no stuffing, worst-case stuffing) bits of a standard data frame of n data bytes."""
    return 47 + 8 * n, 47 + 8 * n + (34 + 8 * n - 1) // 4


class _Tap:
    """A python-can listener collecting the frames the CAN transport logs (sent and received)."""

    def __init__(self) -> None:
        self.frames: list[tuple[int, bytes, bool]] = []

    def on_message_received(self, msg) -> None:  # noqa: ANN001 - can.Message
        self.frames.append((msg.arbitration_id, bytes(msg.data), bool(msg.is_rx)))

    def stop(self) -> None:
        pass


def design_load(design: str, ticks: int) -> dict | None:
    t = open_transport("can:slcan:native")
    fw = FirmwareClient(t, timeout=10.0)
    try:
        fw.hello()
        if C.try_design(fw, design) is not None:
            return None
        tap = _Tap()
        t.logger = tap  # type: ignore[attr-defined]
        act = getattr(M, C.SENSOR[design][1])
        t0 = time.perf_counter()
        C.run_ticks(fw, C.sensor_frames(design, ticks), act)
        wall = time.perf_counter() - t0
        t.logger = None  # type: ignore[attr-defined]
    finally:
        fw.close()
    exact = sum(frame_bits(i, d) for i, d, _ in tap.frames)
    lo = sum(bounds(len(d))[0] for _, d, _ in tap.frames)
    hi = sum(bounds(len(d))[1] for _, d, _ in tap.frames)
    up = sum(1 for *_, rx in tap.frames if not rx)
    return {"frames_per_tick": len(tap.frames) / ticks, "host_to_fw_frames_per_tick": up / ticks,
            "bits_per_tick": exact / ticks, "bits_per_tick_no_stuffing": lo / ticks,
            "bits_per_tick_worst_stuffing": hi / ticks, "wall_s_per_tick_slcan_pty": wall / ticks}


def transfer_messages(table) -> tuple[list[M.Message], list[M.Message]]:
    image = table.astype("<i2").tobytes()
    crc = zlib.crc32(image) & 0xFFFFFFFF
    cs = M.TABLE_CHUNK_SIZE
    up: list[M.Message] = [M.TableBeginMsg(table_id=0, version=1, kind=0, n_states=table.shape[0],
                                           n_actions=table.shape[1], frac_bits=12, default_value=0, n_records=0,
                                           disc_hash=C.d1_disc_hash(), size=len(image), crc32=crc, seq=1)]
    up += [M.TableChunkMsg(table_id=0, offset=o, seq=1, data=image[o:o + cs]) for o in range(0, len(image), cs)]
    up += [M.TableQueryMsg(table_id=0, seq=2), M.TableCommitMsg(table_id=0, seq=3)]
    n_gran = -(-len(image) // M.TABLE_GRANULE)
    st = M.TableStatusMsg(table_id=0, state=M.TableState.RECEIVING, received=len(image), seq=1,
                          bitmap=bytes([0xFF]) * (-(-n_gran // 8)))
    return up, [st, st, st]


def transfer_time_measured(conn: str, runs: int) -> list[float]:
    fw = C.open_session("native") if conn == "native" else FirmwareClient(open_transport(conn), timeout=10.0)
    out = []
    try:
        if conn != "native":
            fw.hello()
        table = C.d1_table()
        for v in range(1, runs + 1):
            t0 = time.perf_counter()
            fw.push_table(0, table, version=v, disc_hash=C.d1_disc_hash())
            out.append(time.perf_counter() - t0)
            fw.set_mode(M.Mode.LOCKSTEP, M.Policy.GREEDY)  # a tick swaps it in: the next version is newer
            fw.send(M.HilCartMsg(tick=v, x=0, xdot=0, theta=31000, omega=0))
            fw.wait_for(M.ActCartMsg, keep=False)
            fw.set_mode(M.Mode.IDLE)
    finally:
        fw.close()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ticks", type=int, default=300, help="lockstep ticks per design")
    ap.add_argument("--runs", type=int, default=5, help="measured table transfers per link")
    args = ap.parse_args(argv)
    results: list[dict] = []
    for design in ("D1_SWINGUP", "D2_LEAN", "D2_DRONE", "D3_ROBOT"):
        r = design_load(design, args.ticks)
        if r is None:
            continue
        for rate in RATES:
            cap = rate * TICK_S
            results.append(C.result(f"{design}: CAN bus load per 10 ms tick", round(100 * r["bits_per_tick"] / cap, 2),
                                    "%", f"can-{rate // 1000}k (from the captured frames)",
                                    bound_no_stuffing_pct=round(100 * r["bits_per_tick_no_stuffing"] / cap, 2),
                                    bound_worst_stuffing_pct=round(100 * r["bits_per_tick_worst_stuffing"] / cap, 2),
                                    frames_per_tick=round(r["frames_per_tick"], 2),
                                    host_to_fw_frames_per_tick=round(r["host_to_fw_frames_per_tick"], 2),
                                    bits_per_tick=round(r["bits_per_tick"], 1), ticks=args.ticks))
        results.append(C.result(f"{design}: wall time per lockstep tick over SLCAN on a pty", 
                                round(1000 * r["wall_s_per_tick_slcan_pty"], 3), "ms", "can:slcan:native (this machine)"))
    table = C.d1_table()
    up, down = transfer_messages(table)
    can_frames = [f for m in up + down for f in encode_can(m, 1)]
    can_bits = sum(frame_bits(i, d) for i, d in can_frames)
    can_worst = sum(bounds(len(d))[1] for _, d in can_frames)
    ser_bytes = sum(len(encode_frame(m)) for m in up + down)
    for rate in RATES:
        results.append(C.result("table transfer time (1,485-entry D1 table, push_table exchange)",
                                round(1000 * can_bits / rate, 2), "ms", f"can-{rate // 1000}k (computed, back to back)",
                                frames=len(can_frames), bits=can_bits,
                                worst_stuffing_ms=round(1000 * can_worst / rate, 2)))
    for baud in (115200, 921600):
        results.append(C.result("table transfer time (1,485-entry D1 table, push_table exchange)",
                                round(1000 * ser_bytes * 10 / baud, 2), "ms", f"uart-{baud} (computed, 8N1)",
                                bytes=ser_bytes))
    for conn, on in (("native", "native pipe (measured)"), ("can:slcan:native", "can:slcan:native pty (measured)")):
        ts = transfer_time_measured(conn, args.runs)
        results.append(C.result("table transfer time (TABLE_BEGIN .. READY), median", round(1000 * C.median(ts), 2),
                                "ms", on, runs=[round(1000 * t, 2) for t in ts]))
    notes = ["Loads count every frame of the ticks both ways (sensor, actuator, experience, telemetry, heartbeats)",
             "with the exact stuff bits of each frame's content; the bounds are the content-free limits.",
             "The measured SLCAN figures are this machine's pty and python-can's byte-wise line reader, not a bus.",
             "No CartPole-v1 reference rate: gymnasium is not among the project's requirements."]
    C.print_results(results)
    p = C.write_result("can_bus", results, notes)
    print(f"wrote {p.relative_to(C.ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
