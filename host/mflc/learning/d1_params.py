"""Firmware parameters of a D1 experiment: maps a loaded :class:`~mflc.learning.d1.D1Config` to the typed
parameters of protocol/schema.toml (ids 20..59 and 70, plus the global ``v_limit`` and ``roulette_floor``), so that
the firmware's control function (firmware/core/control_d1.c, the fixed-point twin of d1.py) runs the
experiment exactly as the float reference does::

    fw.set_params(firmware_params(cfg))

Conversions (the firmware counts time in 100 Hz ticks):

* times -> ticks: ``round(t / dt_s)`` (dt_s must be 0.01 s, the firmware's tick);
* "packed" parameters carry two int16 values, ``raw = (lo & 0xFFFF) | (hi << 16)`` as a signed int32:
  ``d1_capture`` (mrad, mrad/s), ``d1_angles`` (over-speed, fall: mrad), ``d1_park`` (park swing amplitude
  mrad, w0 mrad/s), ``d1_done_cart`` (mm, mm/s), ``d1_done_pole`` (mrad, mrad/s),
  ``d1_renew_ticks`` (ticks), ``d1_learn_range`` / ``d1_cart_range`` / ``d1_target_range`` / ``d1_tip{1,2}_{x,y}``
  (mm);
  a value that is not a whole number of those units raises ConfigError (the firmware could not mirror it);
* an absent cart interval, tip box or target guard is ``lo >= hi`` (packed 0);
* ``d1_renewal_limit``: the file's downward_renewal_limit in continuous mode, 0 (none) in episodes mode
  (the reference passes no limit there);
* ``roulette_floor``: the file's floor in table LSB (Q3.12: 0.01 -> 41). roulette_power must be 1 (the
  firmware's roulette is linear).
"""

from __future__ import annotations

import math

from ..errors import ConfigError
from .d1 import D1Config, target_interval

FIRMWARE_DT_S = 0.01
TABLE_FRAC_BITS = 12


def pack_pair(lo: int, hi: int) -> int:
    """Two int16 values in one signed int32 parameter: (lo & 0xFFFF) | (hi << 16)."""
    for v in (lo, hi):
        if not -32768 <= v <= 32767:
            raise ConfigError(f"packed parameter value {v} outside int16")
    raw = (lo & 0xFFFF) | ((hi & 0xFFFF) << 16)
    return raw - (1 << 32) if raw >= 1 << 31 else raw


def unpack_pair(raw: int) -> tuple[int, int]:
    """Inverse of :func:`pack_pair`."""
    lo = raw & 0xFFFF
    lo = lo - 65536 if lo >= 32768 else lo
    return lo, raw >> 16


def _units(name: str, value: float, per_unit: float) -> int:
    """value / per_unit as an exact integer (1e-9 tolerance) or ConfigError."""
    n = value / per_unit
    r = int(round(n))
    if abs(n - r) > 1e-6:
        raise ConfigError(f"{name}: {value} is not a whole number of {per_unit} (the firmware parameter's unit)")
    return r


def _ticks(name: str, seconds: float) -> int:
    return _units(name, seconds, FIRMWARE_DT_S)


def firmware_params(cfg: D1Config) -> dict[str, float]:
    """The firmware parameters (name -> value in the parameter's SI unit or raw integer) of an experiment."""
    if not math.isclose(cfg.dt_s, FIRMWARE_DT_S):
        raise ConfigError(f"{cfg.name}: control.dt_s = {cfg.dt_s}: the firmware ticks at {FIRMWARE_DT_S} s")
    if cfg.roulette_power != 1:
        raise ConfigError(
            f"{cfg.name}: decision.roulette_power = {cfg.roulette_power}: the firmware's roulette is linear"
        )
    if len(cfg.tip_boxes) > 2:
        raise ConfigError(f"{cfg.name}: constraints.tip_boxes: the firmware holds at most 2 boxes")
    p: dict[str, float] = {}
    for pre, ax in (("d1_x", cfg.x_axis), ("d1_w", cfg.omega_axis), ("d1_dx", cfg.dx_axis)):
        p[f"{pre}_min"], p[f"{pre}_max"], p[f"{pre}_step"] = (float(v) for v in ax)
    p["v_limit"] = cfg.v_limit_v
    p["roulette_floor"] = max(1, int(round(cfg.roulette_floor * (1 << TABLE_FRAC_BITS))))
    p["d1_mode"] = 1 if cfg.mode == "episodes" else 0
    p["d1_swing_kp"] = cfg.swing_kp_v_per_m
    p["d1_swing_kd"] = cfg.swing_kd_v_s_per_m
    p["d1_stab_k_theta"] = cfg.stab_k_theta_v_per_rad
    p["d1_stab_k_omega"] = cfg.stab_k_omega_v_s_per_rad
    p["d1_stab_k_x"] = cfg.stab_k_x_v_per_m
    p["d1_stab_k_xdot"] = cfg.stab_k_xdot_v_s_per_m
    p["d1_init_kp"] = cfg.init_kp_v_per_m
    p["d1_init_kd"] = cfg.init_kd_v_s_per_m
    p["d1_init_att_w"] = cfg.init_attenuation_v_s_per_rad
    p["d1_init_att"] = cfg.init_attenuation_v
    p["d1_capture"] = pack_pair(
        _units("capture_angle_rad", cfg.capture_angle_rad, 1e-3),
        _units("capture_omega_rad_s", cfg.capture_omega_rad_s, 1e-3),
    )
    p["d1_angles"] = pack_pair(
        _units("over_speed_angle_rad", cfg.over_speed_angle_rad, 1e-3),
        _units("fall_angle_rad", cfg.fall_angle_rad, 1e-3),
    )
    park = getattr(cfg, "init_park_swing_rad", None)  # absent in older references: never park
    w0 = getattr(cfg, "pendulum_w0_rad_s", 5.97)
    p["d1_park"] = pack_pair(
        3142 if park is None or park >= math.pi else _units("init.park_swing_rad", park, 1e-3),
        _units("init.pendulum_w0_rad_s", w0, 1e-3),
    )
    p["d1_transport_speed"] = cfg.init_transport_speed_m_s
    p["d1_release_x"] = cfg.init_release_x_m
    p["d1_x0"] = cfg.initial_state[0]
    p["d1_done_cart"] = pack_pair(
        _units("init.done_x_m", cfg.init_done_x_m, 1e-3), _units("init.done_xdot_m_s", cfg.init_done_xdot_m_s, 1e-3)
    )
    p["d1_done_pole"] = pack_pair(
        _units("init.done_swing_rad", cfg.init_done_swing_rad, 1e-3),
        _units("init.done_omega_rad_s", cfg.init_done_omega_rad_s, 1e-3),
    )
    lo = _ticks("decision.min_interval_s", cfg.renewal_min_interval_s)
    hi = _ticks("decision.max_interval_s", cfg.renewal_max_interval_s)
    p["d1_renew_ticks"] = lo | (hi << 16)
    p["d1_hold_ticks"] = int(round(cfg.success_hold_s / cfg.dt_s))  # as D1Runner._hold
    p["d1_trial_ticks"] = _ticks("schedule.episode_time_limit_s", cfg.episode_time_limit_s)
    p["d1_renewal_limit"] = 0 if cfg.mode == "episodes" else cfg.downward_renewal_limit
    p["d1_init_ticks"] = int(round(cfg.init_time_limit_s / cfg.dt_s))  # as D1Runner.initialise
    mm = lambda name, v: _units(name, v, 1e-3)  # noqa: E731
    p["d1_learn_range"] = pack_pair(
        mm("learning_range_m", cfg.learning_range_m[0]), mm("learning_range_m", cfg.learning_range_m[1])
    )
    if cfg.cart_interval_m is not None:
        p["d1_cart_range"] = pack_pair(
            mm("cart_interval_m", cfg.cart_interval_m[0]), mm("cart_interval_m", cfg.cart_interval_m[1])
        )
    else:
        p["d1_cart_range"] = 0
    guard = target_interval(cfg)
    p["d1_target_range"] = (
        0 if guard is None else pack_pair(mm("target interval", guard[0]), mm("target interval", guard[1]))
    )
    for i in range(2):
        if i < len(cfg.tip_boxes):
            x0, x1, y0, y1 = cfg.tip_boxes[i]
            p[f"d1_tip{i + 1}_x"] = pack_pair(mm("tip_boxes", x0), mm("tip_boxes", x1))
            p[f"d1_tip{i + 1}_y"] = pack_pair(mm("tip_boxes", y0), mm("tip_boxes", y1))
        else:
            p[f"d1_tip{i + 1}_x"] = 0
            p[f"d1_tip{i + 1}_y"] = 0
    p["d1_pole_length"] = cfg.pole_length_m
    return p


__all__ = ["firmware_params", "pack_pair", "unpack_pair", "FIRMWARE_DT_S"]
