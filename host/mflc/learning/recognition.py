"""Recognition axes as the firmware holds them (firmware/core/discretise.h), and the discretisation hash.

An axis is ``(min, max, step)`` in SI units; the firmware keeps each in Q16.16 (the parameter's raw value),
so grid point i is ``min_q16 + i * step_q16`` (theta_T = 0.1 on -1..1 step 0.05 is -65536 + 22 * 3277 LSB,
0.10007 rad). :class:`Axis` gives those exact values; :func:`disc_hash` the CRC-32 that a table's
TABLE_BEGIN must carry for the firmware's recognition function to accept it.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = ["ORDER_CENTRE_OUT", "ORDER_GRID", "Axis", "centre_out_bin", "disc_hash", "q16_raw"]

ORDER_GRID = 0
"""Action i is grid point i (disc_hash byte 3 = 0)."""
ORDER_CENTRE_OUT = 1
"""Action 0 is the middle grid point, then alternately below and above (disc_hash byte 3 = 1)."""


def q16_raw(v: float) -> int:
    """The Q16.16 raw value a q16 parameter of ``v`` becomes (ParamInfo.to_raw)."""
    return int(round(v * 65536))


@dataclass(frozen=True)
class Axis:
    """A recognition axis (nearest grid point, ends clamped) with the firmware's Q16.16 grid."""

    lo: float
    hi: float
    step: float

    @property
    def raw(self) -> tuple[int, int, int]:
        return q16_raw(self.lo), q16_raw(self.hi), q16_raw(self.step)

    @property
    def n(self) -> int:
        """Grid points (disc_axis_bins)."""
        lo, hi, st = self.raw
        return (hi - lo + st // 2) // st + 1

    def value(self, i: int) -> float:
        """Grid point i as the firmware uses it (disc_axis_value), in SI."""
        lo, _, st = self.raw
        return (lo + i * st) / 65536.0

    def values(self) -> list[float]:
        return [self.value(i) for i in range(self.n)]

    def index(self, v: float) -> int:
        """Nearest grid point of an SI value, clamped (disc_axis_index on the value's Q16.16 raw)."""
        lo, _, st = self.raw
        i = math.floor((2 * (q16_raw(v) - lo) + st) / (2 * st))
        return 0 if i < 0 else min(i, self.n - 1)


def centre_out_bin(n: int, i: int) -> int:
    """Grid point of action ``i`` of ``n`` in centre-out order (disc_centre_out_bin): with ``c = n // 2``,
    0 -> c, then c - 1, c + 1, c - 2, c + 2, ... (n = 11: 5, 4, 6, 3, 7, ...; n = 4: 2, 1, 3, 0)."""
    if not 0 <= i < n:
        raise IndexError(f"action {i} outside 0..{n - 1}")
    c = n // 2
    return c - (i + 1) // 2 if i & 1 else c + i // 2


def disc_hash(state_axes: Sequence[Axis], action_axes: Sequence[Axis], order: int = ORDER_GRID) -> int:
    """CRC-32 of the header (1, n_state_axes, n_action_axes, order) and every axis's (min, max, step) raw
    values (disc_hash_ordered; ``order`` one of ORDER_GRID, ORDER_CENTRE_OUT)."""
    if order not in (ORDER_GRID, ORDER_CENTRE_OUT):
        raise ValueError(f"unknown action order {order}")
    body = bytes([1, len(state_axes), len(action_axes), order])
    for a in (*state_axes, *action_axes):
        body += struct.pack("<iii", *a.raw)
    return zlib.crc32(body) & 0xFFFFFFFF
