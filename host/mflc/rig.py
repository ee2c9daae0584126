"""The rig: a plant and the firmware joined over a link, one control tick at a time.

This is the interface the training loop (and any tool that runs a design) drives. A rig owns the plant side:
it measures the plant, sends the design's sensor frame, lets the firmware tick once, applies the actuator
frame the firmware answers with, and steps the plant. The host never reaches around it to the plant.

The simulator implements rigs (``hil_sim.bridge``) and registers their factories under the entry-point
group ``mflc.rigs``, as python-can's interfaces register under ``can.interface``: this package depends on
the simulator only through that name, never by import, so the layers read one way (the simulator uses the
host's link API; the host sees rigs through this interface). Another simulator, or a real test stand,
registers its own factory the same way::

    [project.entry-points."mflc.rigs"]
    cart = "hil_sim.rigs:CART"

| kind | plant | sensor frame | actuator frame | designs |
|---|---|---|---|---|
| ``cart`` | cart-pendulum (seed ch. 2, 3.2) | HIL_CART | ACT_CART | D1, D2 lean |
| ``drone`` | quadrotor through a MAVLink vehicle (ch. 3.3) | HIL_DRONE | ACT_DRONE | D2 drone |
| ``robot`` | mobile robot with an external tracker (ch. 4) | HIL_ROBOT | ACT_ROBOT | D3 |

A rig's *spec* is plain data from the experiment file (plant parameters, constraints, sensor model); the
factory validates it and raises :class:`~mflc.errors.ConfigError` naming the offending key.
"""

from __future__ import annotations

from collections.abc import Mapping
from importlib.metadata import entry_points
from typing import Any, NamedTuple, Protocol

from mflc.errors import ConfigError
from mflc.link.client import FirmwareClient
from mflc.protocol import messages as M

__all__ = ["ENTRY_POINT_GROUP", "Rig", "RigFactory", "Tick", "rig_factory", "rig_kinds"]

ENTRY_POINT_GROUP = "mflc.rigs"


class Tick(NamedTuple):
    """One control tick of a rig."""

    act: M.Message  #: the actuator frame the firmware answered with (ActCartMsg, ActDroneMsg, ActRobotMsg)
    experiences: list[M.ExperienceMsg]  #: experience records the firmware emitted during the tick
    obs: tuple[float, ...]  #: the plant's true observation after the tick (the plant's own units, SI)
    event: str | None  #: what the plant saw during the tick: a constraint ("cart", "tip"), "collision", ...
    terminated: bool  #: the plant ended the episode (rail end, out of range): the rig needs a reset


class Rig(Protocol):
    """A plant and a firmware in lockstep (the firmware in MODE LOCKSTEP ticks once per sensor frame)."""

    kind: str
    fw: FirmwareClient
    dt_s: float  #: control period, s

    def reset(self, *, seed: int | None = None, options: Mapping[str, Any] | None = None) -> tuple[float, ...]:
        """Puts the plant back (``options``: the plant's reset options, e.g. ``{"state": [...]}``); returns
        the observation."""
        ...

    def tick(self, *, apply: bool = True) -> Tick:
        """One lockstep tick: sensor frame out, actuator frame in, plant stepped with it (``apply=False``:
        the firmware ticks on the current measurement and the plant does not move, e.g. at a rail end)."""
        ...

    def close(self) -> None:
        """Releases what the rig opened (not the firmware link, which belongs to the caller)."""
        ...

    # Rigs that can run in real time also offer ``run_realtime(seconds, *, policy, epsilon, seed, callback)``:
    # the firmware in FREE_RUN on its own clock, sensor frames at 100 Hz of wall-clock time, ``callback(tick,
    # latest_act)`` once per period, ``obs`` the plant's observation; see hil_sim.bridge.


class RigFactory(Protocol):
    """Builds rigs of one kind from an experiment's rig spec."""

    kind: str

    def open(self, fw: FirmwareClient, spec: Mapping[str, Any], *, seed: int) -> Rig:
        """A rig on firmware ``fw``; ``seed`` seeds every random source of the plant side (sensor noise...)."""
        ...

    def plant(self, spec: Mapping[str, Any], *, seed: int) -> Any:
        """The exact plant of ``spec`` alone (no firmware), a Gymnasium-style environment: for references,
        baselines and figures computed beside a run."""
        ...


def rig_kinds() -> list[str]:
    """Kinds of rig installed (entry points of group ``mflc.rigs``)."""
    return sorted({ep.name for ep in entry_points(group=ENTRY_POINT_GROUP)})


def rig_factory(kind: str) -> RigFactory:
    """The installed factory of rigs of ``kind``; ConfigError if none is installed."""
    eps = [ep for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name == kind]
    if not eps:
        have = ", ".join(rig_kinds()) or "none"
        raise ConfigError(
            f"no rig of kind {kind!r} is installed (installed: {have}); the simulator registers its "
            f"rigs under the entry-point group {ENTRY_POINT_GROUP!r}: pip install the project "
            "(pip install -e . in a checkout)"
        )
    factory = eps[0].load()
    return factory  # type: ignore[no-any-return]
