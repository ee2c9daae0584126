"""Constraints of the cart-pendulum experiments (seed section 2.3.1.4 and 2.3.1.5).

Two kinds, both *soft*: the plant reports an encounter in ``info["constraint"]`` and keeps
simulating; the control function (firmware) decides to initialise, and the host gives the reward.

| kind | seed name | geometry | units |
|---|---|---|---|
| direct | cart interval, e.g. P4M4 | ``x_min < x < x_max`` for the cart position | m |
| indirect | areas the pendulum tip must not enter | axis-aligned rectangles in the (x, height) plane | m |

Height is measured upward from the pivot (the cart's axle line), so an upright tip is at
``height = pole_length_m`` and a hanging tip at ``-pole_length_m``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

try:  # the project's error root; hil_sim stays importable on its own
    from mflc.errors import ConfigError as _ConfigBase
    from mflc.errors import MflcError as _ErrorBase
except ImportError:  # pragma: no cover - only without the host package
    _ErrorBase = Exception  # type: ignore[misc,assignment]
    _ConfigBase = Exception  # type: ignore[misc,assignment]


class PlantConfigError(_ConfigBase, ValueError):
    """Invalid plant, constraint, field or sensor parameter (shared by all hil_sim plants)."""


class PlantStateError(_ErrorBase, RuntimeError):
    """A plant was driven into a state its helper cannot handle (e.g. the rail end during calibration)."""


def params_from_dict(cls: type[Any], d: Mapping[str, Any]) -> Any:
    """Build the parameter dataclass ``cls`` from an experiment-file table; unknown keys are an error.

    Values are converted to the type of the field's default (int or float), so TOML integers work
    for float fields; ``"inf"`` strings and TOML ``inf`` both give ``math.inf``.
    """
    from dataclasses import MISSING, fields

    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(d) - set(known))
    if unknown:
        raise PlantConfigError(f"unknown {cls.__name__} keys: {', '.join(unknown)}")
    kwargs: dict[str, Any] = {}
    for k, v in d.items():
        default = known[k].default
        if default is not MISSING and isinstance(default, bool):
            kwargs[k] = bool(v)
        elif default is not MISSING and isinstance(default, int):
            kwargs[k] = int(v)
        elif default is not MISSING and isinstance(default, float):
            kwargs[k] = float(v)
        else:
            kwargs[k] = v
    return cls(**kwargs)


@dataclass(frozen=True)
class TipBox:
    """A rectangle in the (x, height) plane, metres; the tip is inside when strictly inside all sides."""

    x_min_m: float
    x_max_m: float
    height_min_m: float
    height_max_m: float

    def __post_init__(self) -> None:
        if not (self.x_min_m < self.x_max_m and self.height_min_m < self.height_max_m):
            raise PlantConfigError(f"empty tip box {self}")

    def contains(self, x_m: float, height_m: float) -> bool:
        """True when the point (x_m, height_m) lies strictly inside the rectangle."""
        return (self.x_min_m < x_m < self.x_max_m) and (self.height_min_m < height_m < self.height_max_m)


@dataclass(frozen=True)
class Constraints:
    """Direct (cart interval) and indirect (tip rectangles) constraints; all optional.

    ``cart_interval_m``: ``(x_min, x_max)`` in metres, or ``None`` for no direct constraint. The cart
    violates it when ``x <= x_min`` or ``x >= x_max`` (the seed writes the allowed set as open
    intervals, e.g. P4M4 is ``-0.4 < x < 0.4``).
    ``tip_boxes``: rectangles the pole tip must not enter.
    """

    cart_interval_m: tuple[float, float] | None = None
    tip_boxes: tuple[TipBox, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if self.cart_interval_m is not None:
            lo, hi = self.cart_interval_m
            if not lo < hi:
                raise PlantConfigError(f"cart interval must have x_min < x_max, got {self.cart_interval_m}")
            object.__setattr__(self, "cart_interval_m", (float(lo), float(hi)))
        object.__setattr__(self, "tip_boxes", tuple(self.tip_boxes))

    def cart_violated(self, x_m: float) -> bool:
        """True when the cart position is outside the allowed open interval."""
        if self.cart_interval_m is None:
            return False
        lo, hi = self.cart_interval_m
        return not (lo < x_m < hi)

    def tip_violated(self, tip_x_m: float, tip_height_m: float) -> bool:
        """True when the pole tip is inside any forbidden rectangle."""
        return any(b.contains(tip_x_m, tip_height_m) for b in self.tip_boxes)

    def check(self, x_m: float, tip_x_m: float, tip_height_m: float) -> str | None:
        """``"cart"``, ``"tip"`` or ``None``; the cart constraint wins when both are hit."""
        if self.cart_violated(x_m):
            return "cart"
        if self.tip_violated(tip_x_m, tip_height_m):
            return "tip"
        return None

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Constraints:
        """Build from an experiment-file table.

        Keys: ``cart_interval_m = [x_min, x_max]`` (optional) and ``tip_boxes`` = list of
        ``[x_min, x_max, height_min, height_max]`` or of tables with the ``TipBox`` field names.
        """
        interval = d.get("cart_interval_m")
        boxes: list[TipBox] = []
        raw_boxes: Iterable[Any] = d.get("tip_boxes", ())
        for b in raw_boxes:
            if isinstance(b, Mapping):
                boxes.append(TipBox(**{k: float(v) for k, v in b.items()}))
            else:
                seq: Sequence[float] = b
                boxes.append(TipBox(*(float(v) for v in seq)))
        return cls(
            cart_interval_m=None if interval is None else (float(interval[0]), float(interval[1])),
            tip_boxes=tuple(boxes),
        )


#: The direct-constraint cases of seed 2.3.1.4, cart interval in metres.
P8M8 = Constraints(cart_interval_m=(-0.8, 0.8))
P4M4 = Constraints(cart_interval_m=(-0.4, 0.4))
P2M6 = Constraints(cart_interval_m=(-0.6, 0.2))
