"""Simulated plants: cart-pendulum (chapter 2/3.2), mobile robot (chapter 4); see each module's docstring."""

from .cart_pendulum import CartPendulum, CartPendulumParams, hold_lean_angle, wrap_angle
from .constraints import P2M6, P4M4, P8M8, Constraints, PlantConfigError, PlantStateError, TipBox
from .robot import (
    SEED_ACTIONS,
    FieldMap,
    KinectTracker,
    KinectTrackerParams,
    MobileRobot,
    MobileRobotParams,
    Obstacle,
    ObstacleInfo,
    bearing_to,
    distance_to,
    goal_offset,
    nearest_obstacle,
)

__all__ = [
    "CartPendulum",
    "CartPendulumParams",
    "Constraints",
    "TipBox",
    "PlantConfigError",
    "PlantStateError",
    "P2M6",
    "P4M4",
    "P8M8",
    "hold_lean_angle",
    "wrap_angle",
    "SEED_ACTIONS",
    "FieldMap",
    "KinectTracker",
    "KinectTrackerParams",
    "MobileRobot",
    "MobileRobotParams",
    "Obstacle",
    "ObstacleInfo",
    "bearing_to",
    "distance_to",
    "goal_offset",
    "nearest_obstacle",
]
