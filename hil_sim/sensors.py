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
        self.noise_std = noise_std  # type: ignore[assignment]  # the setters check and convert
        self.quant_step = quant_step  # type: ignore[assignment]
        lat = np.broadcast_to(np.asarray(latency_ticks), (n_channels,)).copy()
        if lat.dtype.kind not in "iu" or np.any(lat < 0):
            raise PlantConfigError(f"latency_ticks must be whole ticks >= 0, got {latency_ticks!r}")
        self.latency_ticks: np.ndarray = lat.astype(int)
        self.latency_ticks.setflags(write=False)  # the FIFO is sized for these
        self._lat = tuple(int(k) for k in self.latency_ticks)
        self._max_latency: int = int(self.latency_ticks.max())
        self._fifo: deque[np.ndarray] = deque(maxlen=self._max_latency + 1)
        self.np_random: np.random.Generator = np.random.default_rng(seed)

    # the per-channel parameters are read-only arrays; assigning one (a number or one per channel) replaces it
    @property
    def noise_std(self) -> np.ndarray:
        """Gaussian noise std per channel (0 = none)."""
        return self._noise_std

    @noise_std.setter
    def noise_std(self, value: float | Sequence[float] | None) -> None:
        arr = _per_channel(value, self.n_channels, "noise_std")
        arr.setflags(write=False)
        self._noise_std = arr
        self._noisy = bool(np.any(arr > 0))

    @property
    def quant_step(self) -> np.ndarray:
        """Quantisation step per channel (0 = off)."""
        return self._quant_step

    @quant_step.setter
    def quant_step(self, value: float | Sequence[float] | None) -> None:
        arr = _per_channel(value, self.n_channels, "quant_step")
        arr.setflags(write=False)
        self._quant_step = arr
        self._qmask = arr > 0
        self._qstep = arr[self._qmask]
        self._quantised = bool(np.any(self._qmask))

    def reset(self, *, seed: int | Sequence[int] | None = None) -> None:
        """Empty the latency FIFO; reseed when ``seed`` is given."""
        self._fifo.clear()
        if seed is not None:
            self.np_random = np.random.default_rng(seed)

    def apply(self, true_obs: Sequence[float] | np.ndarray) -> np.ndarray:
        """Feed this tick's true observation; return the measured one."""
        out = np.array(true_obs, dtype=float).reshape(-1)  # a copy: the caller's array is never changed
        if out.shape != (self.n_channels,):
            raise PlantConfigError(f"expected {self.n_channels} channels, got shape {out.shape}")
        if self._max_latency:
            fifo = self._fifo
            if not fifo:
                for _ in range(self._max_latency):
                    fifo.append(out)
            fifo.append(out)
            # fifo[-1] is this tick, fifo[-1 - k] is k ticks ago
            out = np.array([fifo[-1 - k][i] for i, k in enumerate(self._lat)])
        if self._noisy:
            out = out + self.np_random.normal(0.0, 1.0, self.n_channels) * self._noise_std
        if self._quantised:
            q = self._qmask
            out[q] = np.round(out[q] / self._qstep) * self._qstep
        return out
