"""The host's pose filter for an external tracker (the seed's Kinect, 4.6.4): a constant-velocity Kalman filter.

An external tracker reports the robot's pose ``[x, y, heading]`` at its own frame rate (30 Hz for a Kinect),
late by its latency, with noise and dropouts. The host runs :class:`PoseFilter` at the control rate: it
predicts every control tick, updates when a fix arrives, and hands the firmware the filtered pose (HIL_ROBOT),
predicted forward by the tracker's known latency. The filter is filterpy's ``KalmanFilter`` on the state
``[x, vx, y, vy, h, w]`` (m, m/s, rad, rad/s) with a piecewise-white-acceleration process noise
(``filterpy.common.Q_discrete_white_noise``); the heading innovation is wrapped to (-pi, pi].

| parameter | unit | meaning |
|---|---|---|
| ``accel_std_mps2`` | m/s^2 | process noise: standard deviation of the unmodelled linear acceleration |
| ``angular_accel_std_radps2`` | rad/s^2 | process noise of the turn rate |
| ``position_std_m`` | m | measurement noise the filter assumes for x and y |
| ``heading_std_rad`` | rad | measurement noise the filter assumes for the heading |
| ``latency_s`` | s | the tracker's latency, compensated by predicting the output forward |
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from mflc.errors import ConfigError

__all__ = ["PoseFilter", "PoseFilterParams", "wrap"]


def wrap(a: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    w = math.fmod(a + math.pi, 2.0 * math.pi)
    if w <= 0.0:
        w += 2.0 * math.pi
    return w - math.pi


@dataclass(frozen=True)
class PoseFilterParams:
    """Tuning of the constant-velocity filter (units in the names)."""

    accel_std_mps2: float = 1.0
    angular_accel_std_radps2: float = 6.0
    position_std_m: float = 0.015
    heading_std_rad: float = 0.03
    latency_s: float = 0.0

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "filter") -> PoseFilterParams:
        """From an experiment-file table; an unknown key or a value that cannot work raises ConfigError."""
        known = {f.name for f in fields(cls)}
        bad = sorted(set(d) - known)
        if bad:
            raise ConfigError(f"{where}: unknown key(s) {', '.join(bad)} (known: {', '.join(sorted(known))})")
        vals = {}
        for k, v in d.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"{where}.{k}: must be a finite number, got {v!r}")
            vals[k] = float(v)
        return cls(**vals)

    def __post_init__(self) -> None:
        for name in ("accel_std_mps2", "angular_accel_std_radps2", "position_std_m", "heading_std_rad"):
            if not getattr(self, name) > 0:
                raise ConfigError(
                    f"filter.{name}: must be > 0 (a Kalman filter needs positive noise), got {getattr(self, name)}"
                )
        if self.latency_s < 0:
            raise ConfigError(f"filter.latency_s: must be >= 0, got {self.latency_s}")


class PoseFilter:
    """Constant-velocity Kalman filter of a planar pose, stepped at the control period ``dt_s``."""

    def __init__(self, params: PoseFilterParams | None = None, dt_s: float = 0.01) -> None:
        if not dt_s > 0:
            raise ConfigError(f"filter: the control period must be > 0, got {dt_s}")
        self.params = params if params is not None else PoseFilterParams()
        self.dt_s = dt_s
        p = self.params
        kf = KalmanFilter(dim_x=6, dim_z=3)
        f1 = np.array([[1.0, dt_s], [0.0, 1.0]])
        kf.F = np.kron(np.eye(3), f1)
        kf.H = np.zeros((3, 6))
        kf.H[0, 0] = kf.H[1, 2] = kf.H[2, 4] = 1.0
        q_lin = Q_discrete_white_noise(2, dt=dt_s, var=p.accel_std_mps2**2)
        q_ang = Q_discrete_white_noise(2, dt=dt_s, var=p.angular_accel_std_radps2**2)
        kf.Q = np.zeros((6, 6))
        kf.Q[0:2, 0:2] = q_lin
        kf.Q[2:4, 2:4] = q_lin
        kf.Q[4:6, 4:6] = q_ang
        kf.R = np.diag([p.position_std_m**2, p.position_std_m**2, p.heading_std_rad**2])
        self.kf = kf
        self.started = False
        self.updates = 0

    def reset(self, pose: Sequence[float] | np.ndarray) -> None:
        """Starts at ``pose`` at rest, with the measurement's uncertainty."""
        p = self.params
        self.kf.x = np.array([pose[0], 0.0, pose[1], 0.0, wrap(float(pose[2])), 0.0]).reshape(6, 1)
        self.kf.P = np.diag([p.position_std_m**2, 0.01, p.position_std_m**2, 0.01, p.heading_std_rad**2, 0.01])
        self.started = True
        self.updates = 0

    def step(self, fix: Sequence[float] | np.ndarray | None) -> np.ndarray:
        """One control tick: predict, then update with ``fix`` (``[x, y, heading]``) if one arrived. Returns the
        pose to send: the estimate predicted forward by the tracker's latency, heading wrapped."""
        if not self.started:
            if fix is None:
                raise ConfigError("filter: no pose to start from (the tracker has not reported yet)")
            self.reset(fix)
        kf = self.kf
        kf.predict()
        if fix is not None:
            h = float(kf.x[4, 0])
            z = np.array([fix[0], fix[1], h + wrap(float(fix[2]) - h)])
            kf.update(z)
            self.updates += 1
        kf.x[4, 0] = wrap(float(kf.x[4, 0]))
        return self.pose()

    def pose(self) -> np.ndarray:
        """The current estimate ``[x, y, heading]`` predicted forward by the latency."""
        x = self.kf.x[:, 0]
        lat = self.params.latency_s
        return np.array([x[0] + x[1] * lat, x[2] + x[3] * lat, wrap(x[4] + x[5] * lat)])
