"""The simulator's rigs, registered under the entry-point group ``mflc.rigs`` (see :mod:`mflc.rig`).

Each factory turns an experiment's rig spec (plain data) into a bridge: the exact plant, the sensor model
between the plant and the firmware, and the frames of the design's link.

Cart spec (``kind = "cart"``)::

    plant       = {...}    # CartPendulumParams fields (hil_sim.plants.cart_pendulum), e.g. track_limit_m
    constraints = {...}    # cart_interval_m = [lo, hi], tip_boxes = [[x0, x1, h0, h1], ...]
    sensors     = {...}    # noise_std, quant_step (4 values: x, xdot, theta, omega), latency_ticks;
                           # absent or all zero: the firmware sees the exact plant state

Drone spec (``kind = "drone"``, the D2 drone of seed 3.3)::

    vehicle     = {...}    # QuadrotorParams fields (hil_sim.plants.quadrotor), e.g. tilt_max_rad
    arena       = {bounds_m = 10.0, obstacles = [[x, y, diameter], ...]}   # NED, m
    mavlink     = {transport = "inproc" | "udp", udp_port = 0, out = "udpout:127.0.0.1:14550"}
    sensors     = {...}    # as the cart's, 9 values (x, y, z, vx, vy, vz, roll, pitch, yaw)

``transport`` says how the MAVLink 2 frames between the bridge and the built-in vehicle travel (in-process or
over loopback UDP, the same trajectory bit for bit); ``out`` is where the vehicle also sends its heartbeat (a
ground station may listen there).

Every random source (sensor noise) is seeded from the rig's ``seed``.
Robot spec (``kind = "robot"``, chapter 4)::

    plant   = {...}    # MobileRobotParams fields (hil_sim.plants.robot), e.g. max_speed_mps
    map     = {...}    # the field: bounds_m/size_m, obstacles [[x, y, r], ...], goals, start_pose, goal_radius_m;
                       # or generate = {seed = N, n_obstacles, ...} (hil_sim.maps); checked (A*) either way
    tracker = {...}    # the external tracker (hil_sim.tracker): rate_hz, latency_s, position_std_m,
                       # heading_std_rad, dropout_probability; absent: the plant's own noisy pose each tick
    filter  = {...}    # the host's Kalman filter (mflc.tracking.PoseFilterParams); needs tracker
    sensors = {...}    # optional latency/noise/quantisation on the pose sent (3 channels: x, y, heading)
    sensing = {field_edges = false,   # true: HIL_ROBOT's nearest obstacle is the nearest of the obstacles and the field's edge
               obstacles = 1}         # 2: HIL_ROBOT also carries the second-nearest (otherwise "none": 30 m)

Every random source (sensor noise, the tracker) is seeded from the rig's ``seed``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from mflc.link.client import FirmwareClient

from mflc.tracking import PoseFilter, PoseFilterParams

from .bridge import CartBridge, DroneRig, RobotBridge
from .maps import map_from_spec
from .plants.cart_pendulum import CartPendulum, CartPendulumParams
from .plants.constraints import Constraints, PlantConfigError
from .plants.robot import MobileRobot, MobileRobotParams
from .sensors import SensorModel
from .tracker import ExternalTracker, TrackerParams

__all__ = ["CART", "DRONE", "ROBOT", "CartRigs", "DroneRigs", "RobotRigs", "sensor_model"]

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


class DroneRigs:
    """Drone rigs (HIL_DRONE / ACT_DRONE) for D2 drone: the built-in MAVLink vehicle in lockstep."""

    kind = "drone"

    def plant(self, spec: Mapping[str, Any], *, seed: int) -> Any:
        from .plants.quadrotor import Quadrotor, QuadrotorParams

        _check_keys(spec, {"vehicle", "arena", "mavlink", "sensors"}, "rig")
        base = QuadrotorParams()
        over = dict(spec.get("vehicle", {}))
        unknown = sorted(set(over) - set(base.__dataclass_fields__))
        if unknown:
            raise PlantConfigError(f"rig.vehicle: unknown key(s) {', '.join(unknown)}")
        arena = dict(spec.get("arena", {}))
        _check_keys(arena, {"bounds_m", "obstacles"}, "rig.arena")
        obstacles = [(float(o[0]), float(o[1]), float(o[2]) / 2.0) for o in arena.get("obstacles", ())]
        return Quadrotor(
            base.with_(**over), seed=seed, obstacles=obstacles, bounds_m=float(arena.get("bounds_m", 10.0))
        )

    def open(self, fw: FirmwareClient, spec: Mapping[str, Any], *, seed: int) -> DroneRig:
        from .mavlink_vehicle import MavlinkVehicle

        plant = self.plant(spec, seed=seed)
        mav = dict(spec.get("mavlink", {}))
        _check_keys(mav, {"transport", "udp_port", "out"}, "rig.mavlink")
        transport = str(mav.get("transport", "inproc"))
        port = int(mav.get("udp_port", 0))
        if transport == "udp" and port == 0:
            import socket

            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # a free loopback port
                s.bind(("127.0.0.1", 0))
                port = s.getsockname()[1]
        links = [str(mav.get("out", "udpout:127.0.0.1:14550"))]
        if transport == "udp":
            links.insert(0, f"udpout:127.0.0.1:{port}")
        # the plant flies on past obstacles and bounds: the rig judges them from the telemetry
        obstacles = [tuple(float(v) for v in o) for o in plant.obstacles]
        plant.obstacles = plant.obstacles[:0]
        bounds = plant.bounds_m
        plant.bounds_m = float("inf")
        vehicle = MavlinkVehicle(plant, links, streams=False)
        return DroneRig(
            vehicle,
            fw,
            obstacles=obstacles,
            bounds_m=bounds,
            body_radius_m=plant.params.body_radius_m,
            transport=transport,
            udp_port=port,
            sensors=sensor_model(spec.get("sensors"), 9, seed),
        )


DRONE = DroneRigs()


class RobotRigs:
    """Mobile robot rigs (HIL_ROBOT / ACT_ROBOT) for D3, with the external tracker and the host's filter."""

    kind = "robot"

    def plant(self, spec: Mapping[str, Any], *, seed: int) -> MobileRobot:
        _check_keys(spec, {"plant", "map", "tracker", "filter", "sensors", "sensing"}, "rig")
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
        sensing = dict(spec.get("sensing", {}))
        _check_keys(sensing, {"field_edges", "obstacles"}, "rig.sensing")
        return RobotBridge(
            plant,
            fw,
            goal,
            sensor_model(spec.get("sensors"), 3, seed),
            tracker=tracker,
            pose_filter=pose_filter,
            field_edges=bool(sensing.get("field_edges", False)),
            obstacles=sensing.get("obstacles", 1),
        )


ROBOT = RobotRigs()
