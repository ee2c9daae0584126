"""What a design supplies to the one training loop (:mod:`mflc.training`): the adapter interface.

The loop is design-agnostic: it opens the rig, configures the firmware, runs trials tick by tick, sends the
learning updates, keeps checkpoints and calls back. A design adapter says everything that differs between
the seed's designs: its tables, its firmware parameters and rig, its schedule (which trial runs with which
policy and target), how an EXPERIENCE record becomes an update (the design's reward and rule), when a trial
ends and what it records, and its figures.

Adapters are stateful for one run (they hold the float knowledge and the bookkeeping of the trial in
progress) and are built from a validated experiment configuration by :func:`mflc.designs.load`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from mflc.learning.policy import trial_seed
from mflc.learning.rules import quantise
from mflc.protocol import messages as M
from mflc.rig import Tick

__all__ = ["CART_VIEW", "Design", "GroundView", "Progress", "TableSpec", "TrialPlan", "Tunable", "trial_seed"]


@dataclass(frozen=True)
class TableSpec:
    """One firmware table of a design: id, shape, storage kind, recognition hash and Q-format."""

    table_id: int
    n_states: int
    n_actions: int
    disc_hash: int
    frac_bits: int = 12
    sparse: bool = False
    #: sparse: the value every state without a record reads (the initial knowledge), in table units
    default_value: float = 0.0


@dataclass(frozen=True)
class TrialPlan:
    """How trial k runs: the firmware policy and exploration, the episode target, and whether it learns."""

    policy: str  # "greedy" | "epsilon" | "roulette"
    epsilon: float = 0.0
    target: tuple[float, float] = (0.0, 0.0)  # EPISODE.target (D2: x_T; drone/robot: goal x, y), m
    learn: bool = True
    #: the plant's reset options for this trial (None: the design's default start)
    reset_options: Mapping[str, Any] | None = None
    #: set when the knowledge the firmware must use changed (a new target's fresh tables): the loop pushes them
    push_tables: bool = False
    #: firmware parameters this trial needs (name -> value), set before it starts (D3: the agents merged)
    params: Mapping[str, float] | None = None


@dataclass(frozen=True)
class GroundView:
    """How a ground station (MAVLink, :mod:`mflc.gcs`) shows the rig: its vehicle type and where the fields of
    ATTITUDE and LOCAL_POSITION_NED are in the rig's ``Tick.obs`` (index into the observation, SI units, rad)."""

    #: MAV_TYPE name without the prefix (``GROUND_ROVER``, ``QUADROTOR``, ``GENERIC``...)
    mav_type: str = "GENERIC"
    #: ATTITUDE fields (roll, pitch, yaw, rollspeed, pitchspeed, yawspeed) -> index in ``Tick.obs``
    attitude: tuple[tuple[str, int], ...] = ()
    #: LOCAL_POSITION_NED fields (x, y, z, vx, vy, vz) -> index in ``Tick.obs``
    position: tuple[tuple[str, int], ...] = ()
    #: True when the rig's plant is itself a MAVLink vehicle (the drone): the learning is then published as a
    #: second component (MAV_COMP_ID_ONBOARD_COMPUTER) of the vehicle's system, beside it
    has_vehicle: bool = False
    #: the bits of the actuator frame's flags that say the firmware's constraint guard engaged (shown as a fence
    #: breach: MAV_SYS_STATUS_GEOFENCE present, enabled, unhealthy); 0: the rig has no guard
    guard_flags: int = 0


#: the drone's rig (obs = x, y, z, vx, vy, vz, roll, pitch, yaw, NED as its telemetry decodes): the learning is
#: a second component beside the MAVLink vehicle, and shows the pose it trains on
DRONE_VIEW = GroundView(
    "QUADROTOR",
    attitude=(("roll", 6), ("pitch", 7), ("yaw", 8)),
    position=(("x", 0), ("y", 1), ("z", 2), ("vx", 3), ("vy", 4), ("vz", 5)),
    has_vehicle=True,
)

#: the mobile robot (obs = x, y, heading, the true pose on the field): heading as yaw, the field's x, y as north, east
ROBOT_VIEW = GroundView("GROUND_ROVER", attitude=(("yaw", 2),), position=(("x", 0), ("y", 1)))

#: the cart-pendulum (obs = x, xdot, theta, omega): the pendulum's angle as pitch (0 upright, +-pi hanging), the
#: cart along the track as north
CART_VIEW = GroundView(
    "GROUND_ROVER",
    attitude=(("pitch", 2), ("pitchspeed", 3)),
    position=(("x", 0), ("vx", 1)),
    guard_flags=int(M.ActCartFlags.GUARD),
)


@dataclass(frozen=True)
class Tunable:
    """A learning parameter a ground station may read and change during a run (MAVLink PARAM protocol): the
    experiment configuration's field ``field``, shown as ``name`` (<= 16 characters), changed only at a trial
    boundary and only within [lo, hi]."""

    name: str
    field: str
    lo: float
    hi: float
    integer: bool = False
    doc: str = ""


POLICIES = {"greedy": M.Policy.GREEDY, "roulette": M.Policy.ROULETTE, "epsilon": M.Policy.EPSILON_GREEDY}


@dataclass
class Progress:
    """What a checkpoint holds besides the knowledge: where the run is, and every finished trial."""

    experiment: str
    seed: int
    trial: int = 0
    sim_time_s: float = 0.0
    ticks: int = 0
    updates: int = 0
    table_version: int = 1
    operator_resets: int = 0
    watchdog_ends: int = 0
    trials: list[dict[str, Any]] = field(default_factory=list)
    #: design-specific running records (D1: constraint and capture points for fig. 2.23)
    extra: dict[str, Any] = field(default_factory=dict)


class Design(ABC):
    """The adapter of one design for one run of one experiment."""

    #: the experiment file's ``experiment.design``
    key: ClassVar[str]
    #: the firmware design it runs
    firmware_design: ClassVar[M.Design]
    #: the kind of rig it needs (mflc.rig)
    rig_kind: ClassVar[str]

    #: how a ground station shows the rig (mflc.gcs); None: heartbeat, learning values and parameters only
    ground_view: ClassVar[GroundView | None] = None
    #: learning parameters a ground station may change between trials (mflc.gcs)
    tunables: ClassVar[tuple[Tunable, ...]] = ()

    def __init__(self, cfg: Any, seed: int) -> None:
        self.cfg = cfg
        self.seed = seed
        #: set when the design changed its knowledge other than by the updates :meth:`learn` returns (a D2 drone
        #: settling episode's steps, learned after it): the loop pushes the tables when the trial ends
        self.push_pending = False
        #: the reward of the last record learned from (for monitors; NaN until the first)
        self.last_reward = float("nan")

    @property
    def name(self) -> str:
        return str(self.cfg.name)

    # ------------------------------------------------------------------ knowledge and firmware
    @property
    @abstractmethod
    def tables(self) -> list[TableSpec]:
        """The tables this design keeps in the firmware."""

    @abstractmethod
    def table(self, table_id: int) -> np.ndarray:
        """The float knowledge of a table as the firmware should hold it now."""

    def table_image(self, table_id: int) -> np.ndarray:
        """The int16 image pushed to the firmware (quantised to the table's Q-format)."""
        spec = next(t for t in self.tables if t.table_id == table_id)
        return quantise(self.table(table_id), spec.frac_bits)

    @abstractmethod
    def knowledge(self) -> dict[str, np.ndarray]:
        """Every array of the knowledge, by name (saved in checkpoints and knowledge.npz)."""

    @abstractmethod
    def load_knowledge(self, arrays: Mapping[str, np.ndarray]) -> None:
        """Restores what :meth:`knowledge` returned."""

    def resume(self, prog: Progress) -> None:
        """Called after a checkpoint's progress is restored (before the firmware is configured)."""

    @abstractmethod
    def firmware_params(self, rig: Any) -> dict[str, float]:
        """The firmware parameters of the experiment (name -> SI value or raw integer), ``design`` included."""

    @abstractmethod
    def rig_spec(self) -> dict[str, Any]:
        """The rig spec (mflc.rig) of the experiment: plant, constraints, sensors."""

    # ------------------------------------------------------------------ schedule
    def total_trials(self) -> int | None:
        """Trials of the schedule, or None when the schedule ends on time (:meth:`finished`)."""
        return None

    def finished(self, prog: Progress) -> bool:
        """True when a time-bounded schedule is over (checked every tick)."""
        return False

    @abstractmethod
    def plan(self, k: int, prog: Progress) -> TrialPlan:
        """How trial k runs."""

    def next_trial(self, k: int, prog: Progress) -> int:
        """The trial that follows trial k once its record is stored (default k + 1; a design whose learning may
        end early skips the rest of a phase)."""
        return k + 1

    #: True: every trial starts with a plant reset and EPISODE start (episodes); False: trials follow each
    #: other on the running plant (the firmware initialises between them) unless the rig needs a reset
    restarts_each_trial: ClassVar[bool] = True

    def reset_seed(self, k: int) -> int:
        """Seed of the rig reset before trial k."""
        return self.seed + k

    # ------------------------------------------------------------------ a trial, tick by tick
    @abstractmethod
    def begin_trial(self, k: int, plan: TrialPlan, prog: Progress) -> None:
        """Trial k starts (its bookkeeping starts afresh)."""

    def on_tick(self, tick: Tick, prog: Progress) -> None:
        """Bookkeeping of one tick of the plant (constraint encounters, traces)."""

    @abstractmethod
    def learn(self, e: M.ExperienceMsg, learn: bool) -> Iterable[tuple[int, int, int]]:
        """The design's reward and update rule for one record; returns the (table, state, action) entries
        changed, which the loop sends as Q_UPDATEs (none when ``learn`` is False)."""

    def learns(self, k: int, plan: TrialPlan, prog: Progress) -> bool:
        """Whether the records arriving now update the knowledge (default: the plan's ``learn``)."""
        return plan.learn

    def is_terminal(self, e: M.ExperienceMsg) -> bool:
        """A record that ends the trial."""
        return e.next_action == M.ACTION_TERMINAL

    def host_ends_trial(self, prog: Progress) -> bool:
        """True when the host must end the trial now (EPISODE end), e.g. its operation time is over."""
        return False

    def needs_reset(self, tick: Tick) -> bool:
        """The firmware asks for the rig to be put back (beyond the plant's own termination)."""
        return False

    #: ticks without a trial end after which the host ends the trial itself (a watchdog), None: never
    watchdog_ticks: int | None = None

    #: True when a trial can be judged from the rig's trace alone, so it can run in real time (Trainer.run_realtime):
    #: the firmware's records then arrive only at the trial's end
    realtime_capable: ClassVar[bool] = False

    @abstractmethod
    def end_trial(
        self, k: int, ended: M.ExperienceMsg | None, plan: TrialPlan, prog: Progress
    ) -> dict[str, Any] | None:
        """The record of trial k (``ended``: its terminal EXPERIENCE, None when the rig needed a reset without
        one); None when there was no trial to record."""

    def trial_finished(self, record: dict[str, Any], prog: Progress) -> None:
        """Called after the record is stored (e.g. to keep the trace of the last successful greedy trial)."""

    # ------------------------------------------------------------------ results
    @abstractmethod
    def summarise(self, prog: Progress, wall_s: float, firmware: str) -> dict[str, Any]:
        """The run's figures (results.json)."""

    def figures(self, prog: Progress, summary: dict[str, Any], run_dir: Path) -> None:
        """Writes the run's plots and side files into ``run_dir``."""

    def describe(self) -> str:
        """One line for ``mflc list``."""
        return self.key

    # ------------------------------------------------------------------ monitoring (mflc.gcs)
    def tunable_value(self, t: Tunable) -> float:
        """The current value of a tunable learning parameter."""
        return float(getattr(self.cfg, t.field))

    def set_tunable(self, t: Tunable, value: float) -> None:
        """Changes a tunable learning parameter (the loop calls this only between trials); the adapter reads its
        configuration at every plan and update, so the next trial uses the new value."""
        setattr(self.cfg, t.field, int(value) if t.integer else float(value))

    def ground_values(self, prog: Progress) -> dict[str, float]:
        """Design-specific figures a ground station shows beside the loop's (name <= 10 characters -> value)."""
        return {}
