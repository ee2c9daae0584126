"""The sparse table image (kind 1; firmware/core/qtable.h, protocol/PROTOCOL.md "Tables").

Records sorted by strictly ascending state index, each the state (a little-endian uint16 when the table has at most
65,536 states, else a uint32) followed by the row's ``n_actions`` little-endian int16 entries, with no padding.
Every state without a record reads the table's default value.
"""

from __future__ import annotations

import struct

__all__ = ["key_bytes", "parse_record", "record", "stride"]


def key_bytes(n_states: int) -> int:
    """Bytes of a record's state key: 2 when every state index fits a uint16, else 4."""
    return 2 if n_states <= 0x10000 else 4


def stride(n_states: int, n_actions: int) -> int:
    """Bytes per record: the key, then ``n_actions`` int16 entries."""
    return key_bytes(n_states) + 2 * n_actions


def record(n_states: int, state: int, row: bytes) -> bytes:
    """One record: ``state``'s key and its row (``n_actions`` little-endian int16 entries, already packed)."""
    return struct.pack("<H" if key_bytes(n_states) == 2 else "<I", state) + row


def parse_record(n_states: int, rec: bytes) -> tuple[int, bytes]:
    """(state, the row's bytes) of one record."""
    k = key_bytes(n_states)
    (state,) = struct.unpack_from("<H" if k == 2 else "<I", rec)
    return int(state), bytes(rec[k:])
