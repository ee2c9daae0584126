"""Seeded sensor model: latency, gaussian noise and quantisation applied to an observation vector.

Everything is off by default, so ``SensorModel(n).apply(obs)`` returns ``obs`` unchanged.
Per control tick, in this order (as a real sampled sensor behaves):

| stage | parameter | unit | meaning |
|---|---|---|---|
| latency | ``latency_ticks`` (int or one per channel) | control ticks | output at tick t is the true value of tick t - k (FIFO); before k samples exist the first sample is repeated |
| noise | ``noise_std`` (one per channel) | channel unit | additive zero-mean gaussian, std as given |
| quantisation | ``quant_step`` (one per channel, 0 = off) | channel unit | ``round(v / step) * step``, e.g. encoder counts |

Example for the cart-pendulum (an encoder of 2048 counts/rev on the pole is ``2 * pi / 2048`` rad).
All randomness comes from one ``numpy.random.Generator`` created from ``seed``.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np

from hil_sim.plants.constraints import PlantConfigError

__all__ = ["SensorModel"]


def _per_channel(value: float | Sequence[float] | None, n: int, name: str) -> np.ndarray:
    if value is None:
        return np.zeros(n)
    arr = np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy()
    if np.any(arr < 0) or not np.all(np.isfinite(arr)):
        raise PlantConfigError(f"{name} must be finite and >= 0, got {value!r}")
    return arr


class SensorModel:
    """Latency + gaussian noise + quantisation on an ``n_channels`` observation vector."""

    def __init__(
        self,
        n_channels: int,
        *,
        noise_std: float | Sequence[float] | None = None,
        quant_step: float | Sequence[float] | None = None,
        latency_ticks: int | Sequence[int] = 0,
        seed: int | None = None,
    ) -> None:
        if n_channels < 1:
            raise PlantConfigError("n_channels must be >= 1")
        self.n_channels: int = n_channels
        self.noise_std: np.ndarray = _per_channel(noise_std, n_channels, "noise_std")
        self.quant_step: np.ndarray = _per_channel(quant_step, n_channels, "quant_step")
        lat = np.broadcast_to(np.asarray(latency_ticks), (n_channels,)).copy()
        if lat.dtype.kind not in "iu" or np.any(lat < 0):
            raise PlantConfigError(f"latency_ticks must be whole ticks >= 0, got {latency_ticks!r}")
        self.latency_ticks: np.ndarray = lat.astype(int)
        self._max_latency: int = int(self.latency_ticks.max())
        self._fifo: deque[np.ndarray] = deque(maxlen=self._max_latency + 1)
        self.np_random: np.random.Generator = np.random.default_rng(seed)

    def reset(self, *, seed: int | Sequence[int] | None = None) -> None:
        """Empty the latency FIFO; reseed when ``seed`` is given."""
        self._fifo.clear()
        if seed is not None:
            self.np_random = np.random.default_rng(seed)

    def apply(self, true_obs: Sequence[float] | np.ndarray) -> np.ndarray:
        """Feed this tick's true observation; return the measured one."""
        x = np.asarray(true_obs, dtype=float).reshape(-1)
        if x.shape != (self.n_channels,):
            raise PlantConfigError(f"expected {self.n_channels} channels, got shape {x.shape}")
        if not self._fifo:
            for _ in range(self._max_latency):
                self._fifo.append(x.copy())
        self._fifo.append(x.copy())
        # fifo[-1] is this tick, fifo[-1 - k] is k ticks ago
        out = np.array([self._fifo[-1 - int(k)][i] for i, k in enumerate(self.latency_ticks)])
        if np.any(self.noise_std > 0):
            out = out + self.np_random.normal(0.0, 1.0, self.n_channels) * self.noise_std
        q = self.quant_step > 0
        if np.any(q):
            out[q] = np.round(out[q] / self.quant_step[q]) * self.quant_step[q]
        return out
