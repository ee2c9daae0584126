"""The simulator's rigs, registered under the entry-point group ``mflc.rigs`` (see :mod:`mflc.rig`).

Each factory turns an experiment's rig spec (plain data) into a bridge: the exact plant, the sensor model
between the plant and the firmware, and the frames of the design's link.

Cart spec (``kind = "cart"``)::

    plant       = {...}    # CartPendulumParams fields (hil_sim.plants.cart_pendulum), e.g. track_limit_m
    constraints = {...}    # cart_interval_m = [lo, hi], tip_boxes = [[x0, x1, h0, h1], ...]
    sensors     = {...}    # noise_std, quant_step (4 values: x, xdot, theta, omega), latency_ticks;
                           # absent or all zero: the firmware sees the exact plant state

Robot spec (``kind = "robot"``, chapter 4)::

    plant   = {...}    # MobileRobotParams fields (hil_sim.plants.robot), e.g. max_speed_mps
    map     = {...}    # the field: bounds_m/size_m, obstacles [[x, y, r], ...], goals, start_pose, goal_radius_m;
                       # or generate = {seed = N, n_obstacles, ...} (hil_sim.maps); checked (A*) either way
    tracker = {...}    # the external tracker (hil_sim.tracker): rate_hz, latency_s, position_std_m,
                       # heading_std_rad, dropout_probability; absent: the plant's own noisy pose each tick
    filter  = {...}    # the host's Kalman filter (mflc.tracking.PoseFilterParams); needs tracker
    sensors = {...}    # optional latency/noise/quantisation on the pose sent (3 channels: x, y, heading)

Every random source (sensor noise, the tracker) is seeded from the rig's ``seed``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from mflc.link.client import FirmwareClient

from mflc.tracking import PoseFilter, PoseFilterParams

from .bridge import CartBridge, RobotBridge
from .maps import map_from_spec
from .plants.cart_pendulum import CartPendulum, CartPendulumParams
from .plants.constraints import Constraints, PlantConfigError
from .plants.robot import MobileRobot, MobileRobotParams
from .sensors import SensorModel
from .tracker import ExternalTracker, TrackerParams

__all__ = ["CART", "ROBOT", "CartRigs", "RobotRigs", "sensor_model"]

_SENSOR_KEYS = {"noise_std", "quant_step", "latency_ticks"}


def _check_keys(spec: Mapping[str, Any], known: set[str], where: str) -> None:
    unknown = sorted(set(spec) - known)
    if unknown:
        raise PlantConfigError(f"{where}: unknown key(s) {', '.join(unknown)} (known: {', '.join(sorted(known))})")


def sensor_model(spec: Mapping[str, Any] | None, n_channels: int, seed: int) -> SensorModel | None:
    """The sensor model a rig spec's ``sensors`` table describes, or None when it is absent or all off."""
    if not spec:
        return None
    _check_keys(spec, _SENSOR_KEYS, "rig.sensors")
    noise, quant, lat = spec.get("noise_std"), spec.get("quant_step"), spec.get("latency_ticks", 0)
    for name, v in (("noise_std", noise), ("quant_step", quant)):
        if v is not None and isinstance(v, list) and len(v) != n_channels:
            raise PlantConfigError(f"rig.sensors.{name}: needs {n_channels} values, got {len(v)}")
    m = SensorModel(n_channels, noise_std=noise, quant_step=quant, latency_ticks=lat, seed=seed)
    if not (m.noise_std.any() or m.quant_step.any() or m.latency_ticks.any()):
        return None  # exact: the firmware sees the plant's own values, bit for bit
    return m


class CartRigs:
    """Cart-pendulum rigs (HIL_CART / ACT_CART) for D1 and D2 lean."""

    kind = "cart"

    def plant(self, spec: Mapping[str, Any], *, seed: int) -> CartPendulum:
        _check_keys(spec, {"plant", "constraints", "sensors"}, "rig")
        params = CartPendulumParams.from_dict(spec.get("plant", {}))
        c = spec.get("constraints")
        cons = Constraints.from_dict(c) if c else None
        return CartPendulum(params, seed=seed, constraints=cons)

    def open(self, fw: FirmwareClient, spec: Mapping[str, Any], *, seed: int) -> CartBridge:
        plant = self.plant(spec, seed=seed)
        return CartBridge(plant, fw, sensor_model(spec.get("sensors"), 4, seed))


CART = CartRigs()


class RobotRigs:
    """Mobile robot rigs (HIL_ROBOT / ACT_ROBOT) for D3, with the external tracker and the host's filter."""

    kind = "robot"

    def plant(self, spec: Mapping[str, Any], *, seed: int) -> MobileRobot:
        _check_keys(spec, {"plant", "map", "tracker", "filter", "sensors"}, "rig")
        params = MobileRobotParams.from_dict(spec.get("plant", {}))
        fmap = map_from_spec(spec.get("map", {}), params.body_radius_m)
        return MobileRobot(params, fmap, seed=seed)

    def open(self, fw: FirmwareClient, spec: Mapping[str, Any], *, seed: int) -> RobotBridge:
        plant = self.plant(spec, seed=seed)
        tr, flt = spec.get("tracker"), spec.get("filter")
        tracker = pose_filter = None
        if tr is not None:
            tp = TrackerParams.from_dict(tr, "rig.tracker")
            tracker = ExternalTracker(tp, plant.params.dt_s, seed=[int(seed), 0x7A])
            fp = dict(flt or {})
            fp.setdefault("latency_s", tp.latency_s)  # the filter compensates the tracker's known latency
            pose_filter = PoseFilter(PoseFilterParams.from_dict(fp, "rig.filter"), plant.params.dt_s)
        elif flt is not None:
            raise PlantConfigError("rig.filter: needs rig.tracker (the filter smooths the external tracker's frames)")
        goal = plant.field.goals[0]
        return RobotBridge(plant, fw, goal, sensor_model(spec.get("sensors"), 3, seed), tracker=tracker,
                           pose_filter=pose_filter)


ROBOT = RobotRigs()
