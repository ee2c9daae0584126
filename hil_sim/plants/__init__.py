"""Simulated plants: cart-pendulum (chapter 2/3.2), mobile robot (chapter 4); see each module's docstring."""

from .cart_pendulum import CartPendulum, CartPendulumParams, hold_lean_angle, wrap_angle
from .constraints import P2M6, P4M4, P8M8, Constraints, TipBox

__all__ = [
    "CartPendulum",
    "CartPendulumParams",
    "Constraints",
    "TipBox",
    "P2M6",
    "P4M4",
    "P8M8",
    "hold_lean_angle",
    "wrap_angle",
]
