"""Transfer of the 1,485-entry D1 table (165 x 9 int16) into the firmware: time over the native and QEMU links,
and the deterministic frame and byte counts of the exchange.

FirmwareClient.push_table: TABLE_BEGIN -> TABLE_STATUS, 6 TABLE_CHUNKs (silent), TABLE_QUERY -> TABLE_STATUS,
TABLE_COMMIT -> TABLE_STATUS(READY). Timed from TABLE_BEGIN to READY; median of --runs transfers, each a new
version of the table on the same link. At 115200 baud 8N1 (11,520 B/s) the host-to-firmware bytes alone would
take bytes / 11,520 s on a real board: given as "on": "uart-115200 (computed)".
"""

from __future__ import annotations

import argparse
import sys
import time
import zlib
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common as C  # noqa: E402
from mflc.protocol.framing import encode_frame  # noqa: E402

M = C.M


def wire_counts(table) -> dict:
    """Frames and bytes of push_table's exchange (host -> firmware, and what the firmware answers)."""
    image = table.astype("<i2").tobytes()
    crc = zlib.crc32(image) & 0xFFFFFFFF
    cs = M.TABLE_CHUNK_SIZE
    h2f = [M.TableBeginMsg(table_id=0, version=1, kind=0, n_states=table.shape[0], n_actions=table.shape[1],
                           frac_bits=12, default_value=0, n_records=0, disc_hash=C.d1_disc_hash(), size=len(image),
                           crc32=crc)]
    h2f += [M.TableChunkMsg(table_id=0, offset=o, data=image[o:o + cs]) for o in range(0, len(image), cs)]
    data_frames = len(h2f) + 1  # + COMMIT (BEGIN + chunks + COMMIT: the table's own frames)
    data_bytes = sum(len(encode_frame(m)) for m in h2f) + len(encode_frame(M.TableCommitMsg(table_id=0, version=1, crc32=crc)))
    h2f.append(M.TableQueryMsg(table_id=0))
    h2f.append(M.TableCommitMsg(table_id=0, version=1, crc32=crc))
    return {"table_bytes": len(image), "table_frames": data_frames, "table_wire_bytes": data_bytes,
            "h2f_frames": len(h2f), "h2f_bytes": sum(len(encode_frame(m)) for m in h2f)}


def transfer_times(on: str, runs: int) -> list[float]:
    fw = C.open_session(on)
    out = []
    try:
        table = C.d1_table()
        for v in range(1, runs + 1):
            t0 = time.perf_counter()
            st = fw.push_table(0, table, version=v, disc_hash=C.d1_disc_hash())
            out.append(time.perf_counter() - t0)
            if st.state != M.TableState.READY:
                raise RuntimeError(f"transfer ended in state {st.state}")
            # a tick swaps the table in (the next version must be newer than the active one)
            fw.set_mode(M.Mode.LOCKSTEP, M.Policy.GREEDY)
            fw.send(M.HilCartMsg(tick=v, x=0, xdot=0, theta=31000, omega=0))
            fw.wait_for(M.ActCartMsg, keep=False)
            fw.set_mode(M.Mode.IDLE)
    finally:
        fw.close()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=7)
    args = ap.parse_args(argv)
    wc = wire_counts(C.d1_table())
    results = [
        C.result("table frames (BEGIN + chunks + COMMIT)", wc["table_frames"], "frames", "protocol"),
        C.result("table bytes on the wire (BEGIN + chunks + COMMIT)", wc["table_wire_bytes"], "B", "protocol",
                 table_bytes=wc["table_bytes"],
                 overhead=round(wc["table_wire_bytes"] / wc["table_bytes"] - 1, 4)),
        C.result("host->firmware frames of push_table (with TABLE_QUERY)", wc["h2f_frames"], "frames", "protocol"),
        C.result("host->firmware bytes of push_table (with TABLE_QUERY)", wc["h2f_bytes"], "B", "protocol"),
        C.result("transfer time at 115200 baud (host->firmware bytes only)", round(wc["h2f_bytes"] / 11520 * 1000, 1),
                 "ms", "uart-115200 (computed)"),
    ]
    for on in ("native", "qemu"):
        ts = transfer_times(on, args.runs)
        med = C.median(ts)
        results.append(C.result("table transfer time (TABLE_BEGIN .. READY), median", round(med * 1000, 2), "ms", on,
                                runs=[round(t * 1000, 2) for t in ts],
                                throughput_table_bytes_per_s=round(wc["table_bytes"] / med)))
    C.print_results(results)
    p = C.write_result("table_transfer", results)
    print(f"wrote {p.relative_to(C.ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
