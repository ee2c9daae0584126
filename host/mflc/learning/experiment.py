"""Experiment-file loader (tomllib): validates every key of an experiment file and builds its configuration.

One file per experiment (experiments/*.toml); ``experiment.design`` says which design it is (``D1``,
``D2_LEAN``) and so which keys it must have. Every key is checked: a missing, unknown or out-of-range one
raises :class:`mflc.errors.ConfigError` naming the file and the dotted key, e.g.
``d1_x.toml: learning.alpha: must be in (0, 1], got 1.5`` or ``d2_x.toml: learning.alhpa: unknown key``.
The tables ``plant`` and ``sensors`` hold the rig's plant parameters and sensor model: the simulator's
rig factory checks their keys when the experiment is opened (mflc.rig), before any trial.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any, Callable

from ..errors import ConfigError
from .d1 import D1Config

_NUM = (int, float)


def _pos(v: float) -> bool:
    return v > 0


def _nonneg(v: float) -> bool:
    return v >= 0


def _unit(v: float) -> bool:
    return 0 < v <= 1


def _unit0(v: float) -> bool:
    return 0 <= v < 1


# (dotted key, config field, kind, check, message); kind: "num", "int", "bool", "str:<a|b>", "axis", "pair",
# "pair?", "boxes", "state", "nums"
Schema = list[tuple[str, str, str, Callable[[Any], bool] | None, str]]
_SCHEMA: list[tuple[str, str, str, Callable[[Any], bool] | None, str]] = [
    ("experiment.name", "name", "str", None, ""),
    ("experiment.subject", "subject", "int", lambda v: v in (1, 2, 3), "must be 1, 2 or 3"),
    ("experiment.seed", "seed", "int", _nonneg, "must be >= 0"),
    ("recognition.x_axis", "x_axis", "axis", None, ""),
    ("recognition.omega_axis", "omega_axis", "axis", None, ""),
    ("recognition.dx_axis", "dx_axis", "axis", None, ""),
    ("learning.alpha", "alpha", "num", _unit, "must be in (0, 1]"),
    ("learning.gamma", "gamma", "num", _unit0, "must be in [0, 1)"),
    ("learning.bootstrap_terminal", "bootstrap_terminal", "bool", None, ""),
    ("rewards.r", "reward_r", "num", _pos, "must be > 0"),
    ("rewards.near_objective", "reward_near_objective", "num", None, ""),
    ("rewards.over_speed", "reward_over_speed", "num", None, ""),
    ("rewards.constraint", "reward_constraint", "num", None, ""),
    ("rewards.swing_scale", "reward_swing_scale", "num", _nonneg, "must be >= 0"),
    ("rewards.timeout", "reward_timeout", "num", None, ""),
    ("rewards.swing_reference", "swing_reference", "str:trial_max|previous", None, ""),
    ("thresholds.capture_angle_rad", "capture_angle_rad", "num", _pos, "must be > 0"),
    ("thresholds.capture_omega_rad_s", "capture_omega_rad_s", "num", _pos, "must be > 0"),
    ("thresholds.over_speed_angle_rad", "over_speed_angle_rad", "num", _pos, "must be > 0"),
    ("thresholds.fall_angle_rad", "fall_angle_rad", "num", _pos, "must be > 0"),
    ("control.dt_s", "dt_s", "num", _pos, "must be > 0"),
    ("control.v_limit_v", "v_limit_v", "num", _pos, "must be > 0"),
    ("control.swing.kp_v_per_m", "swing_kp_v_per_m", "num", _pos, "must be > 0"),
    ("control.swing.kd_v_s_per_m", "swing_kd_v_s_per_m", "num", _nonneg, "must be >= 0"),
    ("control.stabiliser.k_theta_v_per_rad", "stab_k_theta_v_per_rad", "num", None, ""),
    ("control.stabiliser.k_omega_v_s_per_rad", "stab_k_omega_v_s_per_rad", "num", None, ""),
    ("control.stabiliser.k_x_v_per_m", "stab_k_x_v_per_m", "num", None, ""),
    ("control.stabiliser.k_xdot_v_s_per_m", "stab_k_xdot_v_s_per_m", "num", None, ""),
    ("control.init.kp_v_per_m", "init_kp_v_per_m", "num", _pos, "must be > 0"),
    ("control.init.kd_v_s_per_m", "init_kd_v_s_per_m", "num", _nonneg, "must be >= 0"),
    ("control.init.attenuation_v_s_per_rad", "init_attenuation_v_s_per_rad", "num", None, ""),
    ("control.init.attenuation_v", "init_attenuation_v", "num", None, ""),
    ("control.init.transport_speed_m_s", "init_transport_speed_m_s", "num", _pos, "must be > 0"),
    ("control.init.release_x_m", "init_release_x_m", "num", None, ""),
    ("control.init.park_swing_rad", "init_park_swing_rad", "num", _nonneg, "must be >= 0"),
    ("control.init.pendulum_w0_rad_s", "pendulum_w0_rad_s", "num", _pos, "must be > 0"),
    ("control.init.done_x_m", "init_done_x_m", "num", _pos, "must be > 0"),
    ("control.init.done_xdot_m_s", "init_done_xdot_m_s", "num", _pos, "must be > 0"),
    ("control.init.done_swing_rad", "init_done_swing_rad", "num", _pos, "must be > 0"),
    ("control.init.done_omega_rad_s", "init_done_omega_rad_s", "num", _pos, "must be > 0"),
    ("decision.renewal", "renewal", "str:bottom_crossing", None, ""),
    ("decision.max_interval_s", "renewal_max_interval_s", "num", _pos, "must be > 0"),
    ("decision.min_interval_s", "renewal_min_interval_s", "num", _nonneg, "must be >= 0"),
    ("decision.learning_policy", "learning_policy", "str:roulette|epsilon|greedy", None, ""),
    ("decision.eval_policy", "eval_policy", "str:greedy|epsilon|roulette", None, ""),
    ("decision.eval_learning", "eval_learning", "bool", None, ""),
    ("decision.roulette_floor", "roulette_floor", "num", _pos, "must be > 0"),
    ("decision.roulette_power", "roulette_power", "int", lambda v: 1 <= v <= 4, "must be 1..4"),
    ("decision.epsilon", "epsilon", "num", lambda v: 0 <= v <= 1, "must be in [0, 1]"),
    ("decision.greedy_rehearsal_from", "greedy_rehearsal_from", "num", lambda v: 0 <= v <= 1, "must be in [0, 1]"),
    ("decision.greedy_rehearsal_every", "greedy_rehearsal_every", "int", _nonneg, "must be >= 0"),
    (
        "decision.greedy_rehearsal_all_from",
        "greedy_rehearsal_all_from",
        "num",
        lambda v: 0 <= v <= 1,
        "must be in [0, 1]",
    ),
    ("knowledge.initial", "initial_knowledge", "str:constructed|random", None, ""),
    ("knowledge.constructed_pump", "constructed_pump", "num", None, ""),
    ("knowledge.constructed_centre", "constructed_centre", "num", None, ""),
    ("knowledge.constructed_zero_omega_bias", "constructed_zero_omega_bias", "num", None, ""),
    ("knowledge.random_low", "random_low", "num", None, ""),
    ("knowledge.random_high", "random_high", "num", None, ""),
    ("constraints.learning_range_m", "learning_range_m", "pair", None, ""),
    ("constraints.cart_interval_m", "cart_interval_m", "pair?", None, ""),
    ("constraints.tip_boxes", "tip_boxes", "boxes", None, ""),
    ("constraints.target_guard_margin_m", "target_guard_margin_m", "num", _nonneg, "must be >= 0"),
    ("constraints.target_interval_m", "target_interval_m", "pair?", None, ""),
    ("plant.pole_length_m", "pole_length_m", "num", _pos, "must be > 0"),
    ("schedule.mode", "mode", "str:episodes|continuous", None, ""),
    ("schedule.episodes_learning", "episodes_learning", "int", _nonneg, "must be >= 0"),
    ("schedule.episodes_eval", "episodes_eval", "int", _nonneg, "must be >= 0"),
    ("schedule.episode_time_limit_s", "episode_time_limit_s", "num", _pos, "must be > 0"),
    ("schedule.success_hold_s", "success_hold_s", "num", _nonneg, "must be >= 0"),
    ("schedule.total_time_s", "total_time_s", "num", _nonneg, "must be >= 0"),
    ("schedule.learning_trials", "learning_trials", "int", _nonneg, "must be >= 0"),
    ("schedule.learning_time_s", "learning_time_s", "num", _nonneg, "must be >= 0"),
    ("schedule.downward_renewal_limit", "downward_renewal_limit", "int", _pos, "must be > 0"),
    ("schedule.init_time_limit_s", "init_time_limit_s", "num", _pos, "must be > 0"),
    ("schedule.initial_state", "initial_state", "state", None, ""),
]


#: keys an experiment file may leave out, and the value they then take
_OPTIONAL: dict[str, Any] = {
    "constraints.target_interval_m": None,
    # no greedy rehearsals (docs/D1_DESIGN.md 6c) unless the file asks for them
    "decision.greedy_rehearsal_from": 1.0,
    "decision.greedy_rehearsal_every": 0,
    "decision.greedy_rehearsal_all_from": 1.0,
}


def _get(doc: dict[str, Any], dotted: str) -> tuple[bool, Any]:
    cur: Any = doc
    for part in dotted.split("."):
        if not isinstance(cur, dict) or part not in cur:
            return False, None
        cur = cur[part]
    return True, cur


def _isnum(v: Any) -> bool:
    return isinstance(v, _NUM) and not isinstance(v, bool) and math.isfinite(float(v))


def _convert(where: str, key: str, kind: str, v: Any) -> Any:
    def bad(msg: str) -> ConfigError:
        return ConfigError(f"{where}: {key}: {msg}, got {v!r}")

    if kind == "num":
        if not _isnum(v):
            raise bad("must be a finite number")
        return float(v)
    if kind == "int":
        if not isinstance(v, int) or isinstance(v, bool):
            raise bad("must be an integer")
        return v
    if kind == "bool":
        if not isinstance(v, bool):
            raise bad("must be true or false")
        return v
    if kind == "str":
        if not isinstance(v, str) or not v:
            raise bad("must be a non-empty string")
        return v
    if kind.startswith("str:"):
        allowed = kind[4:].split("|")
        if v not in allowed:
            raise bad(f"must be one of {allowed}")
        return v
    if kind == "axis":
        if not (isinstance(v, list) and len(v) == 3 and all(_isnum(e) for e in v)):
            raise bad("must be [min, max, step]")
        lo, hi, step = (float(e) for e in v)
        if not (step > 0 and hi > lo):
            raise bad("needs max > min and step > 0")
        n = (hi - lo) / step
        if abs(n - round(n)) > 1e-6:
            raise bad("(max - min) must be a whole number of steps")
        return (lo, hi, step)
    if kind in ("pair", "pair?"):
        if kind == "pair?" and (v == [] or v == "none"):
            return None
        if not (isinstance(v, list) and len(v) == 2 and all(_isnum(e) for e in v) and float(v[0]) < float(v[1])):
            raise bad("must be [min, max] with min < max" + (" (or [] for none)" if kind == "pair?" else ""))
        return (float(v[0]), float(v[1]))
    if kind == "boxes":
        if not isinstance(v, list):
            raise bad("must be a list of [x_min, x_max, height_min, height_max]")
        out = []
        for i, b in enumerate(v):
            if not (isinstance(b, list) and len(b) == 4 and all(_isnum(e) for e in b) and b[0] < b[1] and b[2] < b[3]):
                raise ConfigError(
                    f"{where}: {key}[{i}]: must be [x_min, x_max, height_min, height_max] with min < max, got {b!r}"
                )
            out.append(tuple(float(e) for e in b))
        return tuple(out)
    if kind in ("points2", "points3"):
        n = int(kind[-1])
        shape = "[x, y]" if n == 2 else "[x, y, diameter]"
        if not isinstance(v, list) or not v:
            raise bad(f"must be a non-empty list of {shape}")
        pts = []
        for i, pt in enumerate(v):
            if not (isinstance(pt, list) and len(pt) == n and all(_isnum(e) for e in pt)):
                raise ConfigError(f"{where}: {key}[{i}]: must be {shape}, got {pt!r}")
            pts.append(tuple(float(e) for e in pt))
        return tuple(pts)
    if kind == "state":
        if not (isinstance(v, list) and len(v) == 4 and all(_isnum(e) for e in v)):
            raise bad("must be [x, xdot, theta, omega]")
        return tuple(float(e) for e in v)
    if kind == "nums":
        if not (isinstance(v, list) and v and all(_isnum(e) for e in v)):
            raise bad("must be a non-empty list of numbers")
        return tuple(float(e) for e in v)
    raise AssertionError(kind)


def _dotted_keys(doc: dict[str, Any], pre: str = "") -> list[str]:
    out: list[str] = []
    for k, v in doc.items():
        if isinstance(v, dict):
            out += _dotted_keys(v, f"{pre}{k}.")
        else:
            out.append(f"{pre}{k}")
    return out


#: tables whose keys belong to the rig (checked by the rig factory, mflc.rig)
RIG_TABLES = ("plant", "sensors")


def parse_with(
    doc: dict[str, Any],
    schema: Schema,
    where: str,
    *,
    optional: dict[str, Any] | None = None,
    free: tuple[str, ...] = RIG_TABLES,
) -> dict[str, Any]:
    """Values of ``schema``'s keys from a parsed document (field -> value); ConfigError names the key that is
    missing, malformed, out of range or unknown (keys under the ``free`` tables are not checked here)."""
    optional = optional or {}
    known = {key for key, *_ in schema} | {"experiment.design"}
    for key in _dotted_keys(doc):
        if key not in known and not any(key.startswith(t + ".") for t in free):
            raise ConfigError(f"{where}: {key}: unknown key")
    values: dict[str, Any] = {}
    for key, fld, kind, check, msg in schema:
        found, raw = _get(doc, key)
        if not found and key in optional:
            values[fld] = optional[key]
            continue
        if not found:
            raise ConfigError(f"{where}: {key}: missing")
        val = _convert(where, key, kind, raw)
        if check is not None and not check(val):
            raise ConfigError(f"{where}: {key}: {msg}, got {raw!r}")
        values[fld] = val
    for t in free:
        tab = doc.get(t, {})
        if not isinstance(tab, dict):
            raise ConfigError(f"{where}: {t}: must be a table")
    return values


def read_toml(path: str | Path) -> tuple[dict[str, Any], str]:
    """The parsed document and the file's name (for messages); ConfigError if unreadable."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            return tomllib.load(f), p.name
    except FileNotFoundError as e:
        raise ConfigError(f"{p.name}: file not found") from e
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p.name}: not valid TOML: {e}") from e


def design_of(doc: dict[str, Any], where: str) -> str:
    """The ``experiment.design`` of a document."""
    ok, design = _get(doc, "experiment.design")
    if not ok or not isinstance(design, str):
        raise ConfigError(f"{where}: experiment.design: missing (the design this experiment runs: D1, D2_LEAN, D3)")
    return design


def parse_d1(doc: dict[str, Any], where: str = "<experiment>") -> D1Config:
    """Validate a parsed TOML document and build the D1Config; ConfigError names the offending key."""
    design = design_of(doc, where)
    if design != "D1":
        raise ConfigError(f'{where}: experiment.design: must be "D1", got {design!r}')
    values = parse_with(doc, _SCHEMA, where, optional=_OPTIONAL)
    plant = doc.get("plant", {})
    values["plant_overrides"] = {k: v for k, v in plant.items() if k != "pole_length_m"}
    values["sensors"] = dict(doc.get("sensors", {}))
    for k, v in values["plant_overrides"].items():
        if not _isnum(v):
            raise ConfigError(f"{where}: plant.{k}: must be a finite number, got {v!r}")
    cfg = D1Config(**values)
    if cfg.eval_policy == cfg.learning_policy == "roulette":
        pass
    if cfg.target_interval_m is None and cfg.target_guard_margin_m > 0 and cfg.cart_interval_m is not None:
        lo, hi = cfg.cart_interval_m
        if lo + cfg.target_guard_margin_m >= hi - cfg.target_guard_margin_m:
            raise ConfigError(
                f"{where}: constraints.target_guard_margin_m: {cfg.target_guard_margin_m} m leaves no "
                f"target inside the cart interval {list(cfg.cart_interval_m)}"
            )
    if cfg.renewal_min_interval_s >= cfg.renewal_max_interval_s:
        raise ConfigError(f"{where}: decision.min_interval_s: must be < decision.max_interval_s")
    if cfg.mode == "episodes" and cfg.episodes_learning + cfg.episodes_eval == 0:
        raise ConfigError(f"{where}: schedule.episodes_learning: no episodes to run")
    if cfg.mode == "continuous" and cfg.total_time_s <= 0:
        raise ConfigError(f"{where}: schedule.total_time_s: must be > 0 in continuous mode")
    return cfg


def load_d1(path: str | Path) -> D1Config:
    """Read and validate a D1 experiment file (experiments/d1_*.toml)."""
    doc, where = read_toml(path)
    return parse_d1(doc, where)
