"""The firmware's action selection, bit for bit, for float references that must draw as the firmware draws.

firmware/core/policy.c: PCG32 (PCG-XSH-RR 64/32, ``pcg32_srandom_r`` seeding), Lemire's unbiased bounded
integer, greedy (argmax, ties to the lowest index), epsilon-greedy (one 16-bit draw against epsilon in Q0.16,
then a bounded draw on exploration) and roulette (weights ``q - min(q) + floor``). ``MODE.seed`` seeds the
firmware's generator as ``pcg32_seed(seed, 54)`` (firmware/app/app.c), :func:`mode_rng` does the same.

Tables are the int16 images the firmware holds (``rules.quantise``), so ties and draws are the firmware's.
"""

from __future__ import annotations

from collections.abc import Sequence

import zlib

__all__ = ["MODE_STREAM", "Pcg32", "epsilon_greedy", "greedy", "mode_rng", "roulette", "trial_seed"]


def trial_seed(seed: int, k: int) -> int:
    """The firmware PRNG seed (MODE.seed) of trial k of a run seeded ``seed`` (never 0: 0 means 'keep the
    current state' in MODE)."""
    return (zlib.crc32(f"{seed}:{k}".encode()) & 0xFFFFFFFF) or 1


_MASK64 = (1 << 64) - 1
_MULT = 6364136223846793005
#: the stream (initseq) the firmware seeds MODE's generator with
MODE_STREAM = 54


class Pcg32:
    """PCG32 as firmware/core/policy.c implements it."""

    def __init__(self, initstate: int, initseq: int) -> None:
        self.state = 0
        self.inc = ((initseq << 1) | 1) & _MASK64
        self.next()
        self.state = (self.state + initstate) & _MASK64
        self.next()

    def next(self) -> int:
        """The next 32-bit output (PCG-XSH-RR)."""
        old = self.state
        self.state = (old * _MULT + self.inc) & _MASK64
        xorshifted = (((old >> 18) ^ old) >> 27) & 0xFFFFFFFF
        rot = old >> 59
        return ((xorshifted >> rot) | (xorshifted << ((-rot) & 31))) & 0xFFFFFFFF

    def below(self, n: int) -> int:
        """Unbiased integer in [0, n) (Lemire's method, as pcg32_below)."""
        if n == 0:
            return 0
        m = self.next() * n
        low = m & 0xFFFFFFFF
        if low < n:
            t = ((1 << 32) - n) % n
            while low < t:
                m = self.next() * n
                low = m & 0xFFFFFFFF
        return m >> 32


def mode_rng(seed: int) -> Pcg32:
    """The generator MODE(seed) leaves in the firmware."""
    return Pcg32(seed & 0xFFFFFFFF, MODE_STREAM)


def greedy(row: Sequence[int]) -> int:
    """Argmax, ties to the lowest index (policy_greedy)."""
    best = 0
    for i in range(1, len(row)):
        if row[i] > row[best]:
            best = i
    return best


def epsilon_greedy(rng: Pcg32, row: Sequence[int], epsilon: float) -> tuple[int, bool]:
    """(action, explored) as policy_epsilon_greedy with MODE's epsilon (round(epsilon * 65535) in Q0.16;
    65535 means 1)."""
    eps = min(65535, max(0, int(round(epsilon * 65535))))
    eps_q16 = 65536 if eps == 0xFFFF else eps
    explore = (rng.next() >> 16) < eps_q16
    if explore:
        return rng.below(len(row)), True
    return greedy(row), False


def roulette(rng: Pcg32, row: Sequence[int], floor: int) -> int:
    """policy_roulette: probability proportional to ``q - min(q) + floor`` (floor >= 1, table LSB)."""
    qmin = min(row)
    total = sum(int(v) - qmin + floor for v in row)
    r = rng.below(total)
    acc = 0
    for i, v in enumerate(row):
        acc += int(v) - qmin + floor
        if acc > r:
            return i
    return len(row) - 1
