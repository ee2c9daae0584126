"""The parameters a ground station sees of a training run: the firmware's (protocol/schema.toml) and the learning's
(the design adapter's tunables), each with its MAVLink name, type, range and whether it may be written."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from mflc.designs.base import Tunable
from mflc.errors import ConfigError
from mflc.protocol import messages as M

__all__ = ["GcsParam", "ParamTable", "mavlink_name", "READ_ONLY_FIRMWARE"]

#: MAV_PARAM_TYPE values (MAVLink common.xml)
UINT32, INT32, REAL32 = 5, 6, 9

#: firmware parameters a ground station may read but not write during a run: the design, the table format and
#: the recognition axes (``idle_only`` in the schema: they change what a table means), and the experience stream
#: the learning depends on
READ_ONLY_FIRMWARE = frozenset({"experience"})


def mavlink_name(name: str) -> str:
    """A firmware parameter's MAVLink id: upper case, at most 16 characters (MAVLink's param_id)."""
    return name.upper()[:16]


@dataclass
class GcsParam:
    """One parameter as the PARAM protocol shows it."""

    name: str  #: MAVLink param_id (<= 16 characters)
    source: str  #: "firmware" or "learning"
    key: str  #: the firmware parameter's schema name, or the tunable's configuration field
    mav_type: int  #: MAV_PARAM_TYPE
    value: float  #: current (or accepted, pending) value, SI units for q16 parameters
    lo: float
    hi: float
    integer: bool
    writable: bool
    doc: str = ""
    tunable: Tunable | None = None

    def check(self, value: float, mav_type: int = 0) -> float:
        """The value a write would set; ConfigError saying why a write of ``value`` (as ``mav_type``, 0 for any) is
        refused: read-only, wrong type, not a number, not an integer for an integer parameter, out of range."""
        if not self.writable:
            raise ConfigError(f"{self.name} is read-only during a run")
        if mav_type not in (0, self.mav_type):
            raise ConfigError(f"{self.name} is of MAVLink type {self.mav_type}, not {mav_type}")
        if not math.isfinite(value):
            raise ConfigError(f"{self.name}={value} is not a number")
        if self.integer:
            if value != round(value):
                raise ConfigError(f"{self.name}={value:g} is not an integer")
            value = float(round(value))
        elif self.source == "firmware":
            value = round(value * 65536) / 65536  # Q16.16, as the firmware will hold it
        else:  # the decimal a user typed, not its nearest float32 (PARAM_SET carries a float32: 0.2 -> 0.2000000030)
            value = float(str(np.float32(value)))
        if not self.lo <= value <= self.hi:
            raise ConfigError(f"{self.name}={value:g} outside [{self.lo:g}, {self.hi:g}]")
        return value


class ParamTable:
    """The run's parameters in a fixed order (the PARAM protocol's index)."""

    def __init__(self, params: Iterable[GcsParam]) -> None:
        self.params = list(params)
        self.by_name: dict[str, GcsParam] = {}
        for p in self.params:
            if len(p.name) > 16:
                raise ConfigError(f"parameter name {p.name!r} is longer than MAVLink's 16 characters")
            if p.name in self.by_name:
                raise ConfigError(f"two parameters are shown as {p.name!r}")
            self.by_name[p.name] = p
        self.index = {p.name: i for i, p in enumerate(self.params)}

    def __len__(self) -> int:
        return len(self.params)

    @classmethod
    def build(
        cls, firmware_values: Mapping[str, float], tunables: Iterable[Tunable], tunable_values: Mapping[str, float]
    ) -> ParamTable:
        """Firmware parameters (schema name -> SI value read from the firmware) first, by schema id, then the
        design's tunable learning parameters."""
        out: list[GcsParam] = []
        for name in sorted(firmware_values, key=lambda n: M.PARAMS[n].id):
            info = M.PARAMS[name]
            q16 = info.type == "q16"
            out.append(
                GcsParam(
                    mavlink_name(name),
                    "firmware",
                    name,
                    REAL32 if q16 else (UINT32 if info.type == "u32" else INT32),
                    float(firmware_values[name]),
                    info.from_raw(info.min),
                    info.from_raw(info.max),
                    integer=not q16,
                    writable=not info.idle_only and name not in READ_ONLY_FIRMWARE,
                    doc=info.doc,
                )
            )
        for t in tunables:
            out.append(
                GcsParam(
                    t.name,
                    "learning",
                    t.field,
                    INT32 if t.integer else REAL32,
                    float(tunable_values[t.name]),
                    t.lo,
                    t.hi,
                    integer=t.integer,
                    writable=True,
                    doc=t.doc,
                    tunable=t,
                )
            )
        return cls(out)
