"""External pose tracker standing in for the seed's Kinect (4.6.4): its own frame rate, latency, noise, dropouts.

The tracker samples the robot's true pose every ``1 / rate_hz`` seconds of simulated time, adds gaussian noise
(x, y, heading), loses a frame with ``dropout_probability``, and delivers each frame ``latency_s`` after it
was taken. The rig polls it once per control tick (``poll``): it returns the frame that arrived during that
tick, or None. Every draw comes from one seeded generator; a dropped frame draws as many variates as a kept
one, so a dropout does not shift the noise of later frames.

| parameter | unit | default | limits |
|---|---|---|---|
| ``rate_hz`` | Hz | 30 (Kinect) | > 0 and <= the control rate (100 Hz) |
| ``latency_s`` | s | 0.033 (one frame) | >= 0 |
| ``position_std_m`` | m | 0.01 | >= 0 |
| ``heading_std_rad`` | rad | 0.02 | >= 0 |
| ``dropout_probability`` | 1 | 0.05 | [0, 1) |
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from .plants.cart_pendulum import wrap_angle
from .plants.constraints import PlantConfigError

__all__ = ["ExternalTracker", "TrackerParams"]


@dataclass(frozen=True)
class TrackerParams:
    """The tracker's frame rate, latency and errors (units in the names)."""

    rate_hz: float = 30.0
    latency_s: float = 0.033
    position_std_m: float = 0.01
    heading_std_rad: float = 0.02
    dropout_probability: float = 0.05

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "tracker") -> TrackerParams:
        known = {f.name for f in fields(cls)}
        bad = sorted(set(d) - known)
        if bad:
            raise PlantConfigError(f"{where}: unknown key(s) {', '.join(bad)} (known: {', '.join(sorted(known))})")
        for k, v in d.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise PlantConfigError(f"{where}.{k}: must be a finite number, got {v!r}")
        return cls(**{k: float(v) for k, v in d.items()})

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise PlantConfigError(f"tracker.rate_hz: must be > 0, got {self.rate_hz}")
        for name in ("latency_s", "position_std_m", "heading_std_rad"):
            if getattr(self, name) < 0:
                raise PlantConfigError(f"tracker.{name}: must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.dropout_probability < 1.0:
            raise PlantConfigError(f"tracker.dropout_probability: must be in [0, 1), got {self.dropout_probability}")

    def check_against(self, control_rate_hz: float) -> None:
        """A tracker faster than the control loop cannot work here: each tick takes at most one frame."""
        if self.rate_hz > control_rate_hz + 1e-9:
            raise PlantConfigError(
                f"tracker.rate_hz: {self.rate_hz:g} Hz is above the control rate "
                f"{control_rate_hz:g} Hz (the rig reads one frame per control tick)"
            )


class ExternalTracker:
    """Seeded frames of the true pose, at ``rate_hz``, delivered ``latency_s`` late."""

    def __init__(self, params: TrackerParams | None = None, dt_s: float = 0.01, *, seed: Any = None) -> None:
        self.params = params if params is not None else TrackerParams()
        self.params.check_against(1.0 / dt_s)
        self.dt_s = dt_s
        self.rng = np.random.default_rng(seed)
        self._queue: deque[tuple[float, np.ndarray | None]] = deque()
        self.time_s = 0.0
        self._next_frame_s = 0.0
        self.frames = 0
        self.dropped = 0

    def reset(self, *, seed: Any = None) -> None:
        """Empties the frames in flight and restarts the frame clock (reseeded when ``seed`` is given)."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self._queue.clear()
        self.time_s = 0.0
        self._next_frame_s = 0.0

    def _frame(self, pose: Sequence[float] | np.ndarray) -> np.ndarray | None:
        p = self.params
        drop, nx, ny, nh = self.rng.random(), *self.rng.normal(0.0, 1.0, 3)
        self.frames += 1
        if drop < p.dropout_probability:
            self.dropped += 1
            return None
        return np.array(
            [
                pose[0] + p.position_std_m * nx,
                pose[1] + p.position_std_m * ny,
                wrap_angle(float(pose[2]) + p.heading_std_rad * nh),
            ]
        )

    def poll(self, pose: Sequence[float] | np.ndarray) -> np.ndarray | None:
        """Called once per control tick with the true pose at the tick's start: takes a frame when one is due and
        returns the newest frame whose delivery time has come (None: nothing arrived this tick)."""
        eps = 1e-9
        if self.time_s + eps >= self._next_frame_s:
            self._queue.append((self.time_s + self.params.latency_s, self._frame(pose)))
            self._next_frame_s += 1.0 / self.params.rate_hz
        out = None
        while self._queue and self._queue[0][0] <= self.time_s + eps:
            out = self._queue.popleft()[1]  # a dropped frame delivers nothing, but still leaves the line
        self.time_s += self.dt_s
        return out
