"""Classical baseline for chapter 2: energy-based swing-up (Astrom & Furuta, 2000) with LQR-type capture.

On the same plant and constraints as the learned controller. The cart is velocity-driven through the motor
(back-EMF), so the swing law commands a cart acceleration a = k_e * (E - E_top) * sign(omega cos theta),
realised by a velocity servo, with a cart-centring term; within the capture region the D1 stabiliser of the
experiment takes over. Figures: swing-up time and constraint hits, side by side with the learned controller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from typing import Any

from mflc.learning.d1 import D1Config, constraint_hit, in_capture_region, stabiliser


@dataclass
class BaselineResult:
    success: bool
    swing_up_time_s: float | None
    constraint_hits: int
    max_abs_x_m: float


def energy_swing_up(
    cfg: D1Config,
    plant: Any,
    *,
    k_energy: float = 20.0,
    k_centre: float = 3.0,
    e_margin_j: float = 0.02,
    k_vel_v_per_mps: float = 30.0,
    a_max: float = 6.0,
    time_limit_s: float = 20.0,
    hold_s: float = 3.0,
) -> BaselineResult:
    """One swing-up from hanging at rest; success when captured and held for hold_s. ``plant``: the exact
    cart-pendulum of the experiment (a Gymnasium-style env with ``params``; ``mflc.rig`` factories give it)."""
    p = plant.params
    m, L, g = p.pole_mass_kg, p.pivot_to_cog_m, p.gravity_mps2
    j = p.pole_inertia_kgm2 + m * L * L  # inertia about the pivot
    obs, _ = plant.reset(options={"state": list(cfg.initial_state)})
    x, xd, th, w = (float(v) for v in obs)
    dt = cfg.dt_s
    v_cmd = 0.0
    hits = 0
    in_hit = False
    max_x = 0.0
    t = 0.0
    captured_at = None
    x_ref = 0.0
    while t < time_limit_s + hold_s:
        if captured_at is None and in_capture_region(cfg, th, w):
            captured_at = t
            x_ref = x
        if captured_at is not None:
            volts = stabiliser(cfg, x_ref, x, xd, th, w)
            if abs(th) > cfg.fall_angle_rad:
                return BaselineResult(False, None, hits, max_x)
            if t - captured_at >= hold_s:
                return BaselineResult(True, captured_at, hits, max_x)
        else:
            # pendulum energy relative to upright (0 at rest upright, -2 m g L hanging)
            e = 0.5 * j * w * w + m * g * L * (math.cos(th) - 1.0)
            s = w * math.cos(th)
            # dE/dt = -m L xddot omega cos(theta): push against sign(omega cos theta) while E is below the top
            # (aim slightly above the top: the centring terms otherwise leave the swing just short of it)
            a = k_energy * (e - e_margin_j) * (1.0 if s > 0 else -1.0) - k_centre * x - 1.5 * xd
            a = max(-a_max, min(a_max, a))
            v_cmd += a * dt
            volts = k_vel_v_per_mps * (v_cmd - xd)
            volts = max(-cfg.v_limit_v, min(cfg.v_limit_v, volts))
        obs, _, term, _, info = plant.step(volts)
        x, xd, th, w = (float(v) for v in obs)
        t += dt
        max_x = max(max_x, abs(x))
        hit = constraint_hit(cfg, x, th) is not None
        if hit and not in_hit:
            hits += 1
        in_hit = hit
        if term:
            return BaselineResult(False, None, hits, max_x)
    return BaselineResult(False, None, hits, max_x)
