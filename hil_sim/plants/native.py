"""The plants' inner loops in compiled code (``native.c``), the same bits as their Python reference.

``tools/build.sh`` builds ``build/native-release/libmflc_plants.so``; :func:`library` loads it once
(``$MFLC_PLANTS_LIB`` names another path). Where it is not built (an installed wheel, a machine without a C
compiler) or ``$MFLC_PLANTS=python`` is set, the plants run their Python loops: the results are the same, bit for
bit (tests/python/test_plants_native.py), only slower. ``describe()`` says which is in use, for benchmarks.
"""

from __future__ import annotations

import ctypes
import os
from pathlib import Path

__all__ = ["QUAD_IN", "QUAD_K", "QUAD_STATE", "CartK", "describe", "enable", "library"]

LIB_NAME = "libmflc_plants.so"

_dbl = ctypes.c_double
_i32 = ctypes.c_int32


class CartK(ctypes.Structure):
    """``mflc_cart_k``: what one cart-pendulum's steps share."""

    _fields_ = [
        *((n, _dbl) for n in ("a11", "a22", "mL", "mLg", "kv", "kd_tot", "c", "h", "lp", "lo", "hi")),
        ("substeps", _i32),
        ("has_interval", _i32),
        ("n_boxes", _i32),
        ("pad", _i32),
        ("boxes", ctypes.POINTER(_dbl)),
        ("st", ctypes.POINTER(_dbl)),
    ]


#: mflc_quad_substeps's arrays: the state (Quadrotor's attributes, then on_ground and hard_landing as 0.0 / 1.0),
#: the constants (``drag`` 0.0 / 1.0, ``substeps`` as a double) and one step's inputs.
QUAD_STATE = (
    "roll", "pitch", "yaw", "roll_rate", "pitch_rate", "yaw_rate", "thrust_n", "x", "y", "z", "vx", "vy", "vz",
    "on_ground", "hard_landing",
)  # fmt: skip
QUAD_K = (
    "h", "motor_alpha", "wn", "zeta", "wny", "zy", "g", "m", "att_rate_max", "yaw_rate_max", "hard_landing_speed",
    "drag_lin_xy", "drag_quad_xy", "drag_lin_z", "drag_quad_z", "drag", "substeps",
)  # fmt: skip
QUAD_IN = ("roll", "pitch", "yaw", "t_cmd", "dx", "dy", "dz", "has_dist")


_lib: ctypes.CDLL | None = None
_tried = False
_why = ""
_off = False


def _default_path() -> Path:
    env = os.environ.get("MFLC_PLANTS_LIB")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "build" / "native-release" / LIB_NAME


def library() -> ctypes.CDLL | None:
    """The compiled loops, or None where they are not built or ``$MFLC_PLANTS=python``."""
    global _lib, _tried, _why
    if _tried:
        return _lib
    _tried = True
    if _off:
        _why = "python (hil_sim.plants.native.enable(False))"
        return None
    if os.environ.get("MFLC_PLANTS", "").lower() == "python":
        _why = "python ($MFLC_PLANTS=python)"
        return None
    path = _default_path()
    if not path.exists():
        _why = f"python ({path} not built: tools/build.sh)"
        return None
    try:
        lib = ctypes.CDLL(str(path))
    except OSError as e:
        _why = f"python (cannot load {path}: {e})"
        return None
    lib.mflc_cart_step.argtypes = [ctypes.c_void_p, _dbl]  # the address of a CartK
    lib.mflc_cart_step.restype = ctypes.c_int
    lib.mflc_quad_substeps.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]  # QUAD_STATE, _K, _IN
    lib.mflc_quad_substeps.restype = None
    _lib = lib
    _why = f"compiled ({path.name})"
    return _lib


def enable(on: bool) -> None:
    """Use the compiled loops (where built) or not, for plants created (or given new params) from now on;
    ``$MFLC_PLANTS=python`` is the same as ``enable(False)`` from the start."""
    global _lib, _tried, _why, _off
    _off = not on
    _lib, _tried, _why = None, False, ""


def describe() -> str:
    """Which loops the plants run: ``compiled (...)`` or ``python (why)``."""
    library()
    return _why
