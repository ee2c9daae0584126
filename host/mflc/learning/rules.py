"""Update rules of the seed (eq. 1.1, 2.2, 3.1-3.5, 4.1-4.9), fixed-point quantisation and float policies.

All functions work on numpy arrays in float64. Tables are indexed ``q[state, action]`` (2-D) unless a function
says otherwise. The functions that update a table do it in place and also return the new entry, so the host
trainer can quantise and push exactly that entry to the firmware.

Policies take a ``numpy.random.Generator``; the firmware uses its own PRNG, so the float reference is
statistically, not bit-for-bit, equivalent.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from mflc.errors import ConfigError

FloatArray = NDArray[np.float64]

#: Fractional bits of the firmware's Q-table entries (Q3.12, see docs/ARCHITECTURE.md).
DEFAULT_FRAC_BITS = 12
INT16_MIN = -32768
INT16_MAX = 32767


# --------------------------------------------------------------------------------------------------------------
# Scalar targets
# --------------------------------------------------------------------------------------------------------------


def td_target(reward: float, gamma: float, q_next_max: float) -> float:
    """Bootstrapped target r + gamma * max_a' Q(s', a') shared by eq. 1.1, 2.2, 3.1, 3.3, 4.1, 4.3."""
    return float(reward) + float(gamma) * float(q_next_max)


def q_learning_value(q_sa: float, reward: float, q_next_max: float, alpha: float, gamma: float) -> float:
    """Eq. 1.1 on one entry: Q + alpha * (r + gamma * max Q' - Q)."""
    return float(q_sa) + float(alpha) * (td_target(reward, gamma, q_next_max) - float(q_sa))


# --------------------------------------------------------------------------------------------------------------
# Eq. 1.1 and 2.2
# --------------------------------------------------------------------------------------------------------------


def q_learning_update(
    q: FloatArray,
    s: int,
    a: int,
    reward: float,
    s_next: int | None,
    alpha: float,
    gamma: float,
) -> float:
    """Eq. 1.1: Q(s,a) <- Q(s,a) + alpha (r + gamma max_a' Q(s',a') - Q(s,a)); s_next None = terminal (no bootstrap)."""
    q_next_max = 0.0 if s_next is None else float(np.max(q[s_next]))
    new = q_learning_value(q[s, a], reward, q_next_max, alpha, gamma)
    q[s, a] = new
    return new


def substitute_target_update(
    q: FloatArray,
    s: int,
    dx_index: int,
    reward: float,
    s_next: int | None,
    alpha: float,
    gamma: float,
) -> float:
    """Eq. 2.2: Q(s_t, ds_t+1) <- (1-alpha) Q + alpha [r + gamma max_ds' Q(s_t+1, ds')].

    The action is the index of the substitute-target displacement dx (x_T = x_now + dx, eq. 2.1). The algebra is
    that of eq. 1.1 written in the (1-alpha)/alpha form; s_next None = terminal transition (no bootstrap).
    """
    q_next_max = 0.0 if s_next is None else float(np.max(q[s_next]))
    new = (1.0 - alpha) * float(q[s, dx_index]) + alpha * td_target(reward, gamma, q_next_max)
    q[s, dx_index] = new
    return new


# --------------------------------------------------------------------------------------------------------------
# Eq. 3.1-3.5
# --------------------------------------------------------------------------------------------------------------


def target_angle_update(
    q: FloatArray,
    theta_index: int,
    vout_index: int,
    reward: float,
    theta_next_index: int | None,
    alpha: float,
    gamma: float,
) -> float:
    """Eq. 3.1-3.2: Q(theta_T, V_out) <- (1-alpha) Q + alpha [r + gamma Q_max], Q_max = max_V' Q(theta'_T, V').

    ``theta_next_index`` is the continuing target angle theta'_T (None = the operation ended: no bootstrap).
    """
    q_max = 0.0 if theta_next_index is None else float(np.max(q[theta_next_index]))
    new = (1.0 - alpha) * float(q[theta_index, vout_index]) + alpha * td_target(reward, gamma, q_max)
    q[theta_index, vout_index] = new
    return new


def axis_knowledge_update(
    tables: Sequence[FloatArray],
    s: int,
    actions: Sequence[int],
    reward: float,
    s_next: int | None,
    alpha: float,
    gamma: float,
) -> list[float]:
    """Eq. 3.3-3.4 for the drone: one independent Q(s, theta_T) per axis (roll, pitch, yaw), same s, s', reward.

    ``tables[k][s, actions[k]]`` is updated with Q_max = max_theta' Q_k(s', theta'). Returns the new entries.
    """
    if len(tables) != len(actions):
        raise ConfigError(f"{len(tables)} tables but {len(actions)} actions")
    out = []
    for q_k, a_k in zip(tables, actions, strict=True):
        q_max = 0.0 if s_next is None else float(np.max(q_k[s_next]))
        new = (1.0 - alpha) * float(q_k[s, a_k]) + alpha * td_target(reward, gamma, q_max)
        q_k[s, a_k] = new
        out.append(new)
    return out


def distance_reward(d_s: float, d_s_next: float, eps: float = 1e-3) -> float:
    """Eq. 3.5: rew = (d_s - d_s' + 1) / d_s'; d_s' is clamped to >= eps (arrival at the target: d_s' -> 0)."""
    if eps <= 0.0:
        raise ConfigError("eps must be positive")
    d_next = max(float(d_s_next), eps)
    return (float(d_s) - float(d_s_next) + 1.0) / d_next


# --------------------------------------------------------------------------------------------------------------
# Eq. 4.1-4.9 (compound function)
# --------------------------------------------------------------------------------------------------------------


def adaptive_gamma(q_sa: float) -> float:
    """Eq. 4.5-4.6: gamma_n = 1 - Q_n(S, A), clipped to [0, 1] (values are kept in [0, 1])."""
    return float(np.clip(1.0 - float(q_sa), 0.0, 1.0))


def learning_agent_update(
    q: FloatArray,
    s: int,
    a: int,
    reward: float,
    s_next: int | None,
    alpha: float,
) -> float:
    """Eq. 4.1-4.6: Q_n <- (1-alpha) Q_n + alpha [r + gamma_n Q_max], gamma_n = 1 - Q_n(s, a); result clipped to [0, 1].

    gamma_n uses the entry's value before the update. s_next None = terminal (Q_max = 0).
    """
    q_sa = float(q[s, a])
    gamma_n = adaptive_gamma(q_sa)
    q_max = 0.0 if s_next is None else float(np.max(q[s_next]))
    new = float(np.clip((1.0 - alpha) * q_sa + alpha * (float(reward) + gamma_n * q_max), 0.0, 1.0))
    q[s, a] = new
    return new


@dataclass(frozen=True)
class CompoundKnowledge:
    """Eq. 4.9: CQ(S_t, A) = {Q_All, K} over the action set for one time step."""

    q_all: FloatArray  #: eq. 4.7, min over agents of Q_n(s_n, A), shape (n_actions,)
    source: NDArray[np.int64]  #: eq. 4.8, K(s_t, A) = argmin agent index, shape (n_actions,)


def merge_min(agent_rows: Sequence[FloatArray]) -> CompoundKnowledge:
    """Eq. 4.7-4.9: Q_All(A) = min_n Q_n(s_n, A), K(A) = the source n (ties -> lowest agent index)."""
    stacked = np.vstack([np.asarray(r, dtype=np.float64) for r in agent_rows])
    k = np.argmin(stacked, axis=0).astype(np.int64)
    return CompoundKnowledge(q_all=stacked[k, np.arange(stacked.shape[1])], source=k)


def compound_update(
    tables: Sequence[FloatArray],
    states: Sequence[int],
    action: int,
    source: int,
    reward: float,
    next_states: Sequence[int | None],
    alpha: float,
) -> float:
    """Eq. 4.1-4.8 step: only the source agent K of the executed action is updated (with its own gamma_n)."""
    if not 0 <= source < len(tables):
        raise ConfigError(f"source agent {source} out of range 0..{len(tables) - 1}")
    return learning_agent_update(tables[source], states[source], action, reward, next_states[source], alpha)


# --------------------------------------------------------------------------------------------------------------
# Fixed point
# --------------------------------------------------------------------------------------------------------------


def quantise(q_float: float | FloatArray, frac_bits: int = DEFAULT_FRAC_BITS) -> NDArray[np.int16]:
    """Float -> int16 Q(15-f).f: round half away from zero, saturate to [-32768, 32767]. NaN raises ValueError."""
    x = np.asarray(q_float, dtype=np.float64)
    if np.isnan(x).any():
        raise ConfigError("cannot quantise NaN")
    scaled = x * float(1 << frac_bits)
    rounded = np.sign(scaled) * np.floor(np.abs(scaled) + 0.5)
    return np.clip(rounded, INT16_MIN, INT16_MAX).astype(np.int16)


def dequantise(q_int: int | NDArray[np.integer], frac_bits: int = DEFAULT_FRAC_BITS) -> FloatArray:
    """int16 Q(15-f).f -> float: q / 2**f."""
    return np.asarray(q_int, dtype=np.float64) / float(1 << frac_bits)


# --------------------------------------------------------------------------------------------------------------
# Policies (float reference)
# --------------------------------------------------------------------------------------------------------------


def greedy(row: FloatArray) -> int:
    """Index of the largest value; ties -> the lowest index (np.argmax semantics, mirrored by the firmware)."""
    return int(np.argmax(row))


def epsilon_greedy(row: FloatArray, epsilon: float, rng: np.random.Generator) -> int:
    """With probability epsilon a uniformly random action, otherwise greedy()."""
    if rng.random() < epsilon:
        return int(rng.integers(len(row)))
    return greedy(row)


#: Default roulette floor: the weight of the worst action, so it keeps a small non-zero probability.
ROULETTE_FLOOR = 1e-3


def roulette_weights(row: FloatArray, floor: float = ROULETTE_FLOOR, power: int = 1) -> FloatArray:
    """Roulette weights w_i = (q_i - min(q) + floor) ** power.

    floor > 0 keeps every weight positive (the worst action keeps a small probability) and makes the rule work
    for negative values; power = 1 is the plain rule, power = 2 sharpens it (one integer multiply in fixed point).
    """
    if floor <= 0.0:
        raise ConfigError("roulette floor must be positive")
    if power < 1:
        raise ConfigError("roulette power must be >= 1")
    r = np.asarray(row, dtype=np.float64)
    w = r - r.min() + floor
    return w if power == 1 else w**power


def roulette(row: FloatArray, rng: np.random.Generator, floor: float = ROULETTE_FLOOR, power: int = 1) -> int:
    """Roulette-wheel selection with probability w_i / sum(w) (w from roulette_weights), one uniform draw."""
    w = roulette_weights(row, floor, power)
    c = np.cumsum(w)
    u = rng.random() * c[-1]
    return int(min(np.searchsorted(c, u, side="right"), len(row) - 1))
