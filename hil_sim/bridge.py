"""The HIL bridge: a simulated plant and the firmware, joined over the protocol as PX4 HITL does.

Per control tick the bridge reads the plant, passes the reading through the sensor model, sends it as the
design's HIL sensor frame, and applies the actuator frame the firmware answers with::

    plant.observation() -> SensorModel -> HIL_CART  --link-->  firmware tick  --link-->  ACT_CART -> plant.step(volts)

| bridge | plant | sensor frame | actuator frame | design |
|---|---|---|---|---|
| :class:`CartBridge` | :class:`~hil_sim.plants.cart_pendulum.CartPendulum` | HIL_CART | ACT_CART (volts) | D1, D2 lean |
| :class:`RobotBridge` | :class:`~hil_sim.plants.robot.MobileRobot` | HIL_ROBOT | ACT_ROBOT (rotation, travel) | D3 |
| :class:`DroneBridge` | :class:`~hil_sim.mavlink_vehicle.MavlinkVehicle` or an external SITL over MAVLink | HIL_DRONE | ACT_DRONE -> SET_ATTITUDE_TARGET | D2 drone |

Two ways to run (docs/HIL.md):

- **Lockstep** (:meth:`step`, :meth:`run_lockstep`): the firmware in LOCKSTEP mode ticks once per sensor
  frame; the bridge keeps its own tick counter (16 bits on the wire, wrapping) and takes the actuator frame
  that echoes it (protocol v2: the client sends the sensor frame again until that frame arrives; the firmware
  answers a repeated one from the frame it kept and never runs a tick twice; late copies are discarded).
  As fast as both sides go, and deterministic: same seeds, same trajectory, on a clean or a noisy line.
- **Real time** (:meth:`run_realtime`): the firmware in FREE_RUN mode ticks on its own 100 Hz timer with
  the latest sensor frame it has. By default the plant's time is the firmware's (``plant_clock="firmware"``):
  each actuator frame the firmware sends steps the plant one 10 ms period and the next sensor frame goes out
  at once. With ``plant_clock="wall"`` the bridge sends sensor frames at 100 Hz of wall-clock time (sleeping
  to an absolute deadline minus ``spin_s``, then spinning) in step with the firmware's tick (``sync_age_s``)
  and applies the latest command. Either way it measures the actuator frames' arrival (:class:`RealtimeStats`).

Either way the bridge sends HEARTBEAT every ``heartbeat_every`` ticks (sensor frames do not count as host
traffic for the firmware's failsafe; keep ``heartbeat_every`` below ``failsafe_ticks / 2``).
``heartbeats = False`` stops them, to exercise the failsafe.

The caller selects the firmware's design, tables and mode (``fw.set_mode(Mode.LOCKSTEP, ...)``) first;
the bridge only moves frames.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from mflc.errors import ConfigError, LinkError, LinkTimeoutError
from mflc.link.client import FirmwareClient
from mflc.protocol import messages as M
from mflc.rig import Tick
from mflc.tracking import PoseFilter

from .plants.cart_pendulum import CartPendulum, wrap_angle
from .plants.robot import FieldMap, MobileRobot, bearing_to, distance_to, nearest_obstacles
from .sensors import SensorModel
from .tracker import ExternalTracker

if TYPE_CHECKING:
    from .mavlink_vehicle import MavlinkVehicle

__all__ = [
    "CartBridge",
    "DroneBridge",
    "DroneRig",
    "LockstepStats",
    "RealtimeStats",
    "RobotBridge",
    "StepResult",
    "TrackingErrors",
    "enu_from_ned",
    "ned_from_enu",
]

TICK_S = 0.01  # the firmware's control period (100 Hz)


class StepResult(NamedTuple):
    """One lockstep tick, a 4-tuple ``(obs, act, experiences, info)``: ``obs`` after the plant step, the
    actuator frame, the experience records and ``info`` (tick, what was measured and applied, plant info,
    TEXT events)."""

    obs: Any
    act: Any  # the design's actuator message (M.ActCartMsg, M.ActRobotMsg, M.ActDroneMsg)
    experiences: list[M.ExperienceMsg]
    info: dict[str, Any]


@dataclass
class LockstepStats:
    """Summary of :meth:`run_lockstep`."""

    ticks: int
    wall_s: float
    steps_per_s: float
    experiences: int
    failsafe_ticks: int  # ticks whose actuator frame had the failsafe flag
    terminated: bool  # the plant ended the run (e.g. the cart hit the rail end)
    texts: list[str] = field(default_factory=list)


@dataclass
class RealtimeStats:
    """Summary of :meth:`run_realtime`. Times in milliseconds; jitter is ``|interval - 10 ms|`` between
    consecutive actuator frames as they arrived at the bridge."""

    seconds: float
    sent: int  # sensor frames sent
    received: int  # actuator frames received
    answered: int  # distinct sensor ticks echoed by an actuator frame
    repeated: int  # actuator frames echoing a tick already answered: a control tick on a reading already used
    unanswered: int  # sensor ticks no actuator frame echoed (firmware timer slower than ours)
    interval_mean_ms: float
    jitter_median_ms: float
    jitter_p99_ms: float
    jitter_max_ms: float
    send_late_median_ms: float  # how late the bridge sent its frames after their deadlines
    send_late_p99_ms: float
    age_median_ms: float  # sensor frame sent -> first actuator frame echoing it
    age_p99_ms: float
    experiences: int
    texts: list[str] = field(default_factory=list)
    plant_clock: str = "wall"  # what advanced the plant: "firmware" (one period per control tick) or "wall"
    periods: int = 0  # plant periods stepped
    wall_periods: int = 0  # of them, stepped on the wall clock (plant_clock "firmware": no control tick for 100 ms)

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _pct(values: Sequence[float] | np.ndarray, q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else math.nan


class _Bridge:
    """What every bridge shares: the tick counter, heartbeats, TEXT capture, the lockstep and real-time loops."""

    sensor_type: type[M.Message]
    act_type: type[M.Message]

    def __init__(self, fw: FirmwareClient, heartbeat_every: int = 20, start_tick: int = 0) -> None:
        if heartbeat_every < 1:
            raise ConfigError("heartbeat_every must be >= 1 tick")
        self.fw = fw
        self.heartbeat_every = heartbeat_every
        self.heartbeats = True  # False: stop sending HEARTBEAT (the firmware's failsafe then engages)
        self.tick_no = int(start_tick)  # number of the next tick (sent modulo 2^16)
        self.ticks_run = 0
        self.heartbeats_sent = 0
        self._since_hb: int | None = None  # ticks since the last heartbeat (None: none sent yet)
        self._texts: deque[M.TextMsg] = deque(maxlen=1000)  # bounded: a bridge no longer stepped keeps the hook
        prev = fw.on_text

        def on_text(m: M.TextMsg) -> None:
            self._texts.append(m)
            if prev is not None:
                prev(m)

        fw.on_text = on_text

    # ------------------------------------------------------------------ shared pieces
    def _heartbeat_if_due(self) -> bool:
        """Queues a HEARTBEAT (sent in the same write as the next sensor frame) when one is due."""
        if not self.heartbeats:
            self._since_hb = self.heartbeat_every if self._since_hb is None else self._since_hb + 1
            return False
        if self._since_hb is None or self._since_hb + 1 >= self.heartbeat_every:
            self.fw.send(M.HeartbeatMsg(tick=self.tick_no & 0xFFFFFFFF, mode=0, flags=0), flush=False)
            self._since_hb = 0
            self.heartbeats_sent += 1
            return True
        self._since_hb += 1
        return False

    def _take_texts(self) -> list[M.TextMsg]:
        t = list(self._texts)
        self._texts.clear()
        return t

    def _sync(self) -> None:
        """Barrier: everything the firmware sent before now is received and dropped (frames of a free run)."""
        self.fw.get_param("failsafe_ticks")
        self.fw.drain((self.act_type, M.ExperienceMsg, M.HeartbeatMsg))

    def step(self) -> StepResult:  # pragma: no cover - abstract
        raise NotImplementedError

    def close(self) -> None:
        """Releases what the bridge opened (the firmware link belongs to the caller)."""

    def run_lockstep(
        self,
        n_ticks: int,
        callback: Callable[[StepResult], bool | None] | None = None,
        *,
        stop_on_terminated: bool = True,
    ) -> LockstepStats:
        """Runs ``n_ticks`` lockstep ticks (fewer if the plant terminates, or ``callback(result)`` returns
        True). Returns the figures of the run."""
        t0 = time.perf_counter()
        n = n_exp = n_fs = 0
        texts: list[str] = []
        terminated = False
        for _ in range(n_ticks):
            r = self.step()
            n += 1
            n_exp += len(r.experiences)
            n_fs += bool(r.info["failsafe"])
            texts += [
                t.text.decode(errors="replace") if isinstance(t.text, (bytes, bytearray)) else str(t.text)
                for t in r.info["texts"]
            ]
            stop = callback(r) if callback is not None else None
            if r.info.get("terminated") and stop_on_terminated:
                terminated = True
                break
            if stop:
                break
        wall = time.perf_counter() - t0
        return LockstepStats(n, wall, n / wall if wall > 0 else math.inf, n_exp, n_fs, terminated, texts)

    # ------------------------------------------------------------------ real time
    def _rt_sensor_msg(self, tick: int) -> M.Message:  # pragma: no cover - per bridge
        raise NotImplementedError

    def _rt_apply(self, act: M.Message | None) -> None:  # pragma: no cover - per bridge
        raise NotImplementedError

    def _rt_arrived(self, act: M.Message) -> None:
        """Sees every actuator frame of a real-time run as it arrives (not only the latest per period)."""

    def run_realtime(
        self,
        seconds: float,
        *,
        policy: M.Policy = M.Policy.GREEDY,
        epsilon: float = 0.0,
        seed: int = 0,
        spin_s: float = 0.001,
        restore_mode: M.Mode = M.Mode.LOCKSTEP,
        callback: Callable[[int, M.Message | None], None] | None = None,
        sync_age_s: float | None = 0.005,
        plant_clock: str = "firmware",
    ) -> RealtimeStats:
        """Real-time HIL for ``seconds``: the firmware in FREE_RUN on its own 100 Hz timer, sensor frames at
        100 Hz of wall-clock time, the latest actuator command applied each period. Puts the firmware in
        ``restore_mode`` afterwards. ``callback(tick, latest_act)`` runs once per period (keep it short).

        ``sync_age_s``: the rig samples in step with the firmware's tick, as a real rig's ADC triggered by the
        control timer does: the period's deadlines are shifted until the firmware answers a sensor frame this long
        after it was sent (the frame arrives a few ms before the firmware's tick, and the answer well before the
        rig's next period, so a reading is never a whole period older than the model's latency). The first
        answer sets the phase; later answers trim it by at most 1 ms per period (the two clocks drift). ``None``:
        the rig keeps its own free phase (a reading is then 0-10 ms older, depending on where the two clocks
        happen to lie).

        ``plant_clock``: what advances the plant. ``"firmware"`` (the default): one 10 ms period per control tick
        the firmware runs, that is per actuator frame it sends, and the next sensor frame goes out at once; the
        plant's time is the firmware's timer, as a physical plant's time is a board's crystal time. The QEMU image's
        clock is not a crystal: under host load its virtual clock stalls and jumps, and the firmware then runs one
        tick for two periods (counted as an overrun); on the wall clock the plant would run those 20 ms on one
        command, an error no board makes. ``"wall"``: one period per 10 ms of wall-clock time (the deadlines above,
        ``sync_age_s``), the latest command applied; the figure of how well the two clocks agree. Either way the
        firmware free-runs: a sensor frame that reaches it after its tick is used one tick late (``repeated``). When
        no actuator frame comes for 100 ms (a cut link, a stopped firmware), the plant runs on the wall clock with
        the last command until frames come again (``wall_periods``), as a physical plant would."""
        if plant_clock not in ("firmware", "wall"):
            raise ConfigError(f"plant_clock must be 'firmware' or 'wall', not {plant_clock!r}")
        fw = self.fw
        self._sync()
        fw.set_mode(M.Mode.FREE_RUN, policy, epsilon=epsilon, seed=seed)
        n = max(1, int(round(seconds / TICK_S)))
        arrivals: list[float] = []
        first_answer: dict[int, float] = {}
        sent_at: dict[int, float] = {}
        send_late: list[float] = []
        received = repeated = n_exp = 0
        last_tick: int | None = None
        latest: M.Message | None = None
        texts: list[str] = []
        start_tick = self.tick_no
        new_age: float | None = None  # the age of the latest newly answered frame, for the phase lock
        locked = False
        queue: deque[M.Message] = deque()  # actuator frames not yet applied (plant_clock "firmware")

        def collect() -> None:
            nonlocal received, repeated, n_exp, last_tick, latest, new_age
            now = time.perf_counter()
            for m in fw.drain((self.act_type, M.ExperienceMsg)):
                if isinstance(m, M.ExperienceMsg):
                    n_exp += 1
                    continue
                received += 1
                arrivals.append(now)
                latest = m
                queue.append(m)
                self._rt_arrived(m)
                t = m.tick  # type: ignore[attr-defined]
                if t == last_tick:
                    repeated += 1
                last_tick = t
                if t not in first_answer:
                    first_answer[t] = now
                    if t in sent_at and now >= sent_at[t]:
                        new_age = now - sent_at[t]

        def send_next(period_done: bool = True) -> None:
            msg = self._rt_sensor_msg(self.tick_no)
            self._heartbeat_if_due()
            sent_at[self.tick_no & 0xFFFF] = time.perf_counter()
            fw.send(msg)
            if callback is not None and period_done:
                callback(self.tick_no, latest)
            self.tick_no += 1
            self.ticks_run += 1

        periods = wall_periods = 0
        hold_s = 0.1  # plant_clock "firmware": this long without an actuator frame, the plant runs on the wall clock
        t0 = time.perf_counter() + 0.005
        try:
            if plant_clock == "firmware":
                send_next(period_done=False)  # the reading the first control tick uses
                last_step = time.perf_counter()
                while periods < n:
                    if not queue:
                        fw.pump(0.002)
                        collect()
                    if queue:
                        while queue and periods < n:
                            self._rt_apply(queue.popleft())
                            periods += 1
                            send_next()
                        last_step = time.perf_counter()
                    elif time.perf_counter() - last_step > hold_s:
                        # no control tick for hold_s: a cut link or a stopped firmware. The plant does not wait
                        # for it: a period per 10 ms of wall-clock time on the last command until frames come
                        self._rt_apply(latest)
                        periods += 1
                        wall_periods += 1
                        send_next()
                        last_step += TICK_S
                n_sent = periods + 1
            for k in range(n if plant_clock == "wall" else 0):
                if sync_age_s is not None and new_age is not None:
                    err = new_age - sync_age_s
                    t0 += err if not locked else max(-0.001, min(0.001, 0.3 * err))
                    locked = True
                    new_age = None
                deadline = t0 + k * TICK_S
                while True:  # sleep (woken by arriving frames) until deadline - spin_s, then spin
                    left = deadline - time.perf_counter()
                    if left <= 0:
                        break
                    fw.pump(left - spin_s if left > spin_s else 0.0)
                    collect()
                now = time.perf_counter()
                send_late.append(now - deadline)
                self._rt_apply(latest)
                periods += 1
                send_next()
            if plant_clock == "wall":
                n_sent = n
            end = time.perf_counter() + 0.03  # the answer to the last frame
            while time.perf_counter() < end:
                fw.pump(max(0.0, end - time.perf_counter()))
                collect()
        finally:
            self.fw.drain((M.HeartbeatMsg,))
            self.fw.set_mode(restore_mode)
            self._sync()
        texts = [
            t.text.decode(errors="replace") if isinstance(t.text, (bytes, bytearray)) else str(t.text)
            for t in self._take_texts()
        ]
        iv = np.diff(np.asarray(arrivals)) * 1e3 if len(arrivals) > 1 else np.zeros(0)
        jit = np.abs(iv - TICK_S * 1e3)
        ages = [
            (first_answer[t] - sent_at[t]) * 1e3 for t in first_answer if t in sent_at and first_answer[t] >= sent_at[t]
        ]
        answered = sum(1 for k in range(n_sent) if ((start_tick + k) & 0xFFFF) in first_answer)
        return RealtimeStats(
            seconds=periods * TICK_S,
            sent=n_sent,
            received=received,
            answered=answered,
            repeated=repeated,
            unanswered=n_sent - answered,
            interval_mean_ms=float(iv.mean()) if iv.size else math.nan,
            jitter_median_ms=_pct(jit, 50),
            jitter_p99_ms=_pct(jit, 99),
            jitter_max_ms=float(jit.max()) if jit.size else math.nan,
            send_late_median_ms=_pct([s * 1e3 for s in send_late], 50),
            send_late_p99_ms=_pct([s * 1e3 for s in send_late], 99),
            age_median_ms=_pct(ages, 50),
            age_p99_ms=_pct(ages, 99),
            experiences=n_exp,
            texts=texts,
            plant_clock=plant_clock,
            periods=periods,
            wall_periods=wall_periods if plant_clock == "firmware" else periods,
        )


# ====================================================================================================== cart


class CartBridge(_Bridge):
    """Cart-pendulum (D1 swing-up, D2 lean) on HIL_CART / ACT_CART: the ``cart`` rig (:class:`mflc.rig.Rig`).

    ``sensors`` (4 channels: x, xdot, theta, omega) adds latency, noise and quantisation to what the
    firmware sees; the plant itself is deterministic. :meth:`tick` is the rig's lean per-tick path (the
    training loop runs it 10^5-10^6 times); :meth:`step` is the same tick with the rich
    ``(obs, act, experiences, info)`` result: ``obs`` the true observation after the plant step and
    ``info``: ``tick`` (wire tick), ``measured`` (the values sent), ``volts`` (commanded), ``section``,
    ``failsafe`` (ACT flags FAILSAFE), ``flags``, ``heartbeat`` (sent this tick), ``texts`` (TEXT events
    received), ``terminated``, ``truncated`` and ``plant`` (the plant's info dict).
    """

    kind = "cart"
    sensor_type = M.HilCartMsg
    act_type = M.ActCartMsg

    def __init__(
        self,
        plant: CartPendulum,
        fw: FirmwareClient,
        sensors: SensorModel | None = None,
        heartbeat_every: int = 20,
        *,
        start_tick: int = 0,
    ) -> None:
        super().__init__(fw, heartbeat_every, start_tick)
        if sensors is not None and sensors.n_channels != 4:
            raise ConfigError(
                f"the cart sensor model needs 4 channels (x, xdot, theta, omega), not {sensors.n_channels}"
            )
        self.plant = plant
        self.sensors = sensors
        self.dt_s = plant.params.dt_s
        self.obs: tuple[float, ...] = tuple(float(v) for v in plant.observation())
        self.terminated = False
        self._hb_sent = False
        self.measured: tuple[float, float, float, float] = self.obs  # type: ignore[assignment]  # last values sent

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[float, ...]:
        """Puts the plant back (``options``: :meth:`CartPendulum.reset` options) and empties the sensor model's
        latency line; ``seed`` also reseeds the sensor noise (from ``[seed, 0x5E]``, a stream of its own), so a
        trial's noise depends only on its seed and a resumed run measures what an uninterrupted one did.
        Returns the true observation."""
        o, _ = self.plant.reset(seed=seed, options=options)
        self.obs = (float(o[0]), float(o[1]), float(o[2]), float(o[3]))
        self.terminated = False
        if self.sensors is not None:
            self.sensors.reset(seed=None if seed is None else sensor_seed(seed))
        return self.obs

    def _measure(self) -> tuple[float, float, float, float]:
        if self.sensors is None:
            return self.obs  # type: ignore[return-value]  # the plant's own wrapped observation, exact
        m = self.sensors.apply(np.asarray(self.obs, dtype=float))
        return float(m[0]), float(m[1]), wrap_angle(float(m[2])), float(m[3])  # noise may push theta past +-pi

    def tick(self, *, apply: bool = True) -> Tick:
        """One lockstep tick (the rig interface): HIL_CART of the measured state -> firmware -> ACT_CART ->
        the plant stepped with its volts (``apply=False``: the plant does not move)."""
        self.measured = x, xd, th, w = self._measure()
        self._hb_sent = self._heartbeat_if_due()
        act, exps = self.fw.step_cart(self.tick_no, x, xd, th, w)
        self.tick_no += 1
        self.ticks_run += 1
        if not apply:
            return Tick(act, exps, self.obs, None, self.terminated)
        x, xd, th, w, hit, term = self.plant.step_fast(act.volts_si)
        self.obs = (x, xd, th, w)
        self.terminated = term
        return Tick(act, exps, self.obs, hit, term)

    def step(self) -> StepResult:
        t = self.tick()
        p = self.plant
        v = p._voltage_v
        volts = t.act.volts_si  # type: ignore[attr-defined]
        pinfo = {
            "time_s": p.time_s,
            "voltage_v": v,
            "saturated": v != volts,
            "force_n": p.motor_force(v, t.obs[1]),
            "constraint": t.event,
            "reason": "track" if t.terminated else None,
            "tip": p.tip_position(),
        }
        flags = t.act.flags  # type: ignore[attr-defined]
        info = {
            "tick": t.act.tick,  # type: ignore[attr-defined]
            "measured": self.measured,
            "volts": volts,  # type: ignore[attr-defined]
            "section": t.act.section,  # type: ignore[attr-defined]
            "flags": flags,  # type: ignore[attr-defined]
            "failsafe": bool(flags & _CART_FAILSAFE),
            "heartbeat": self._hb_sent,
            "texts": self._take_texts(),
            "terminated": t.terminated,
            "truncated": False,
            "plant": pinfo,
        }
        return StepResult(np.asarray(t.obs), t.act, t.experiences, info)

    def _rt_sensor_msg(self, tick: int) -> M.Message:
        x, xd, th, w = self._measure()
        return M.HilCartMsg.from_si(tick & 0xFFFF, x, xd, th, w)

    def _rt_apply(self, act: M.Message | None) -> None:
        volts = act.volts_si if act is not None else 0.0  # type: ignore[attr-defined]
        x, xd, th, w, _, self.terminated = self.plant.step_fast(volts)
        self.obs = (x, xd, th, w)


def sensor_seed(seed: int) -> list[int]:
    """The sensor model's seed of a rig reset seeded ``seed`` (an entropy list: its own stream, not the plant's)."""
    return [int(seed), 0x5E]


_CART_FAILSAFE = int(M.ActCartFlags.FAILSAFE)
_ROBOT_FAILSAFE = int(M.ActRobotFlags.FAILSAFE)
_ROBOT_NEW = int(M.ActRobotFlags.NEW_COMMAND)
_ROBOT_DONE = int(M.HilRobotFlags.DONE)
_ROBOT_COLLISION = int(M.HilRobotFlags.COLLISION)
_DRONE_FAILSAFE = int(M.ActDroneFlags.FAILSAFE)


# ====================================================================================================== robot

#: HIL_ROBOT.obst_dist when there is no obstacle (or it is further): the frame's field holds up to 32.767 m
OBSTACLE_FAR_M = 30.0


@dataclass
class TrackingErrors:
    """Position errors against the true pose, per control tick: the raw tracker's last frame (what the firmware
    would see without the filter) and the filter's output (what it sees)."""

    n: int = 0
    raw_sq_m2: float = 0.0
    filtered_sq_m2: float = 0.0

    def add(
        self,
        true_pose: Sequence[float] | np.ndarray,
        raw: Sequence[float] | np.ndarray,
        filtered: Sequence[float] | np.ndarray,
    ) -> None:
        self.n += 1
        self.raw_sq_m2 += (raw[0] - true_pose[0]) ** 2 + (raw[1] - true_pose[1]) ** 2
        self.filtered_sq_m2 += (filtered[0] - true_pose[0]) ** 2 + (filtered[1] - true_pose[1]) ** 2

    def rms(self) -> dict[str, float]:
        """RMS position errors, m (raw tracker held between frames, and filtered)."""
        if self.n == 0:
            return {"ticks": 0, "raw_rms_m": math.nan, "filtered_rms_m": math.nan}
        return {
            "ticks": self.n,
            "raw_rms_m": math.sqrt(self.raw_sq_m2 / self.n),
            "filtered_rms_m": math.sqrt(self.filtered_sq_m2 / self.n),
        }


class RobotBridge(_Bridge):
    """Mobile robot (D3) on HIL_ROBOT / ACT_ROBOT.

    The firmware decides (rotation, travel) actions; an ACT_ROBOT with flags bit3 starts one, which the
    bridge executes over the following ticks (turn on the spot, then drive straight, within the robot's
    speed and acceleration limits, through :meth:`MobileRobot.step_tick`). With ``tracker`` and ``pose_filter``
    (the ``robot`` rig, chapter 4) the pose sent is the host's Kalman estimate (:mod:`mflc.tracking`) of the
    external tracker's frames (:mod:`hil_sim.tracker`: its own rate, latency, noise, lost frames), and
    :attr:`track_err` keeps the raw and filtered RMS errors. Without them HIL_ROBOT carries the tracked
    pose (the plant's noisy :class:`~hil_sim.plants.robot.KinectTracker`; a dropout repeats the last
    fix, and ``sensors`` may add latency/quantisation on [x, y, heading]), the goal's distance and bearing
    and the nearest obstacle's clearance and bearing, computed from the *tracked* pose as the real rig
    would; flags bit0 "previous command done", bit1 "collision". ACT flags bit0 (failsafe) stops the robot.
    An obstacle contact ends the command being executed.
    """

    sensor_type = M.HilRobotMsg
    act_type = M.ActRobotMsg

    kind = "robot"

    def __init__(
        self,
        plant: MobileRobot,
        fw: FirmwareClient,
        goal: Sequence[float],
        sensors: SensorModel | None = None,
        heartbeat_every: int = 20,
        *,
        start_tick: int = 0,
        tracker: ExternalTracker | None = None,
        pose_filter: PoseFilter | None = None,
        field_edges: bool = False,
        obstacles: int = 1,
    ) -> None:
        super().__init__(fw, heartbeat_every, start_tick)
        self.field_edges = field_edges  # the field's edge counts as an obstacle in HIL_ROBOT's nearest obstacle
        if obstacles not in (1, 2):
            raise ConfigError(f"rig.sensing.obstacles: {obstacles!r}, must be 1 or 2 (HIL_ROBOT carries two)")
        self.obstacles = obstacles  # 2: HIL_ROBOT also carries the second-nearest obstacle
        if sensors is not None and sensors.n_channels != 3:
            raise ConfigError("the robot sensor model needs 3 channels (x, y, heading)")
        if (tracker is None) != (pose_filter is None):
            raise ConfigError("the robot rig needs both an external tracker and the host's pose filter, or neither")
        self.plant = plant
        self.sensors = sensors
        self.tracker = tracker
        self.pose_filter = pose_filter
        self.dt_s = plant.params.dt_s
        self.field_map = plant.field  # the map with its obstacles (reset may run a trial without them)
        self.goal = (float(goal[0]), float(goal[1]))
        self.obs = plant.observation()
        self.command: tuple[float, float] | None = None  # (rotation, travel) being executed
        self._rotated = 0.0
        self._travelled = 0.0
        self.collision = False
        self.terminated = False
        self.commands = 0
        self._rt_new: M.Message | None = None
        self.last_fix: np.ndarray | None = None
        self.track_err = TrackingErrors()
        self._start_sensing()

    def _start_sensing(self) -> None:
        """The tracked pose the first frame carries: a fix of the pose at rest (the filter starts from it)."""
        plant = self.plant
        if self.tracker is not None and self.pose_filter is not None:
            fix = None
            while fix is None:  # the first frame the tracker delivers (the robot is at rest meanwhile)
                fix = self.tracker.poll(plant.pose)
            self.pose_filter.reset(fix)
            self.last_fix = fix
            self.tracked = self.pose_filter.pose()
        else:
            fix = plant.tracker.measure(plant.pose)
            self.tracked = np.asarray(fix if fix is not None else self.obs, dtype=float)

    def tracking_summary(self) -> dict[str, Any]:
        """What the sensing path did: the raw tracker's and the filter's RMS position errors against the true
        pose over every tick sent, and the tracker's frames (taken, dropped)."""
        out: dict[str, Any] = dict(self.track_err.rms())
        if self.tracker is not None:
            out.update(
                frames=self.tracker.frames,
                dropped=self.tracker.dropped,
                rate_hz=self.tracker.params.rate_hz,
                latency_s=self.tracker.params.latency_s,
            )
        return out

    def reset(self, *, seed: int | None = None, options: Mapping[str, Any] | None = None) -> tuple[float, ...]:
        """Puts the robot back (the rig interface). ``options``: ``goal`` [x, y] (the trial's goal),
        ``obstacles`` (False: the field without its obstacles, the goal agent's training), the plant's
        ``pose`` / ``random_start``, ``near_obstacle_m`` (with random_start: a start within that clearance of an
        obstacle); ``seed`` reseeds the plant and the tracker (a stream of its own)."""
        opts = dict(options or {})
        if "goal" in opts:
            g = opts.pop("goal")
            self.goal = (float(g[0]), float(g[1]))
        with_obstacles = bool(opts.pop("obstacles", True))
        near = opts.pop("near_obstacle_m", None)
        fm = self.field_map
        self.plant.field = (
            fm
            if with_obstacles
            else FieldMap(
                bounds_m=fm.bounds_m,
                obstacles=(),
                goals=fm.goals,
                start_pose=fm.start_pose,
                goal_radius_m=fm.goal_radius_m,
            )
        )
        o, _ = self.plant.reset(seed=seed, options=opts)
        if near is not None and opts.get("random_start") and self.plant.field.obstacles:
            # a seeded random free pose within ``near`` (clearance, m) of an obstacle: draw again until one is
            for _ in range(10000):
                if self.plant.nearest_obstacle().clearance_m <= float(near):
                    break
                o, _ = self.plant.reset(options=opts)
        self.obs = o
        self.command = None
        self._rotated = self._travelled = 0.0
        self.collision = False
        self.terminated = False
        if self.tracker is not None:
            self.tracker.reset(seed=None if seed is None else [int(seed), 0x7A])
        if self.sensors is not None:
            self.sensors.reset(seed=None if seed is None else sensor_seed(seed))
        self._start_sensing()
        return tuple(float(v) for v in o)

    def hil_frame(self) -> M.HilRobotMsg:
        """The sensor frame for this tick, from the tracked pose."""
        seen = self.sensors.apply(self.tracked) if self.sensors is not None else self.tracked
        pose = (float(seen[0]), float(seen[1]), wrap_angle(float(seen[2])))
        seen_obs = nearest_obstacles(
            pose, self.plant.field, self.plant.params.body_radius_m, edges=self.field_edges, k=self.obstacles
        )
        flags = (_ROBOT_DONE if self.command is None else 0) | (_ROBOT_COLLISION if self.collision else 0)
        # no obstacle (or one beyond the frame's range): as far as the frame can say
        near = [(min(max(o.clearance_m, 0.0), OBSTACLE_FAR_M), o.bearing_rad) for o in seen_obs[: self.obstacles]]
        near += [(OBSTACLE_FAR_M, 0.0)] * (2 - len(near))
        return M.HilRobotMsg.from_si(
            self.tick_no & 0xFFFF,
            pose[0],
            pose[1],
            pose[2],
            distance_to(pose, self.goal),
            bearing_to(pose, self.goal),
            near[0][0],
            near[0][1],
            near[1][0],
            near[1][1],
            flags,
        )

    def _speed(self, remaining: float, v_max: float, a_max: float) -> float:
        """Speed command for this tick: the fastest v from which the robot still stops within `remaining`,
        moving v h this tick and then braking by a_max h per tick (v h / 2 + v^2 / (2 a_max) <= remaining),
        and never past the end in one tick."""
        h = self.plant.params.dt_s
        v_stop = a_max * (math.sqrt(0.25 * h * h + 2.0 * remaining / a_max) - 0.5 * h)
        return min(v_max, v_stop, remaining / h)

    def _apply(self, act: M.ActRobotMsg) -> dict[str, Any]:
        p = self.plant.params
        if act.flags & _ROBOT_FAILSAFE:  # failsafe: stop
            self.command = None
        elif act.flags & _ROBOT_NEW:
            travel = max(0.0, act.travel_si)
            self.command = (act.rotation_si, travel)
            self._rotated = self._travelled = 0.0
            self.commands += 1
        v = w = 0.0
        rotating = False
        if self.command is not None:
            rot, travel = self.command
            left_rot = abs(rot) - self._rotated
            if left_rot > p.angle_tolerance_rad:
                rotating = True
                w = math.copysign(self._speed(left_rot, p.max_turn_rate_radps, p.max_angular_accel_radps2), rot)
            elif travel - self._travelled > p.position_tolerance_m:
                v = self._speed(travel - self._travelled, p.max_speed_mps, p.max_accel_mps2)
            else:
                self.command = None
        x0, y0, h0 = (float(q) for q in self.plant.pose)
        # with the external tracker the robot's own measurement is not read: not drawn either
        external = self.tracker is not None and self.pose_filter is not None
        obs, _, terminated, truncated, info = self.plant.step_tick(v, w, measure=not external)
        if rotating:
            self._rotated += abs(float(self.plant.pose[2]) - h0)
        else:
            self._travelled += math.hypot(float(self.plant.pose[0]) - x0, float(self.plant.pose[1]) - y0)
        if self.command is not None:
            rot, travel = self.command
            if abs(rot) - self._rotated <= p.angle_tolerance_rad and travel - self._travelled <= p.position_tolerance_m:
                self.command = None  # done: the next frame says so
        self.collision = bool(info["collision"])
        if self.collision:
            self.command = None
        if self.tracker is not None and self.pose_filter is not None:
            fix = self.tracker.poll(self.plant.pose)  # what the external tracker delivered during this tick
            if fix is not None:
                self.last_fix = fix
            self.tracked = self.pose_filter.step(fix)
            assert self.last_fix is not None
            self.track_err.add(self.plant.pose, self.last_fix, self.tracked)
        elif info["tracked"] is not None:
            self.tracked = np.asarray(info["tracked"], dtype=float)
        self.obs = obs
        self.terminated = terminated
        info["truncated"] = truncated
        return info

    def tick(self, *, apply: bool = True) -> Tick:
        """One lockstep tick (the rig interface): HIL_ROBOT of the tracked pose -> firmware -> ACT_ROBOT -> the
        command executed for one tick (``apply=False``: the robot does not move). ``event`` is "collision" when
        the robot touched an obstacle during the tick; ``terminated`` when it left the field."""
        msg = self.hil_frame()
        self._heartbeat_if_due()
        act, exps = self.fw.step_hil(msg, M.ActRobotMsg)
        self.tick_no += 1
        self.ticks_run += 1
        if not apply:
            return Tick(act, exps, tuple(float(v) for v in self.obs), None, self.terminated)
        self._apply(act)  # type: ignore[arg-type]
        return Tick(
            act, exps, tuple(float(v) for v in self.obs), "collision" if self.collision else None, self.terminated
        )

    def step(self) -> StepResult:
        msg = self.hil_frame()
        hb = self._heartbeat_if_due()
        act, exps = self.fw.step_hil(msg, M.ActRobotMsg)
        pinfo = self._apply(act)  # type: ignore[arg-type]
        info = {
            "tick": act.tick,  # type: ignore[attr-defined]
            "measured": msg,
            "rotation": act.rotation_si,  # type: ignore[attr-defined]
            "travel": act.travel_si,  # type: ignore[attr-defined]
            "flags": act.flags,  # type: ignore[attr-defined]
            "failsafe": bool(act.flags & _ROBOT_FAILSAFE),  # type: ignore[attr-defined]
            "new_command": bool(act.flags & _ROBOT_NEW),  # type: ignore[attr-defined]
            "heartbeat": hb,
            "texts": self._take_texts(),
            "terminated": self.terminated,
            "truncated": pinfo["truncated"],
            "plant": pinfo,
        }
        self.tick_no += 1
        self.ticks_run += 1
        return StepResult(self.obs, act, exps, info)

    def _rt_sensor_msg(self, tick: int) -> M.Message:
        return self.hil_frame()

    def _rt_arrived(self, act: M.Message) -> None:
        if act.flags & _ROBOT_NEW:  # type: ignore[attr-defined]
            self._rt_new = act  # a new command, even if a later frame of the same period supersedes it

    def _rt_apply(self, act: M.Message | None) -> None:
        new, self._rt_new = self._rt_new, None
        if new is not None and not (act is not None and act.flags & _ROBOT_FAILSAFE):  # type: ignore[attr-defined]
            act = new
        elif act is None:
            act = M.ActRobotMsg(tick=0, rotation=0, travel=0, flags=0)
        else:  # the latest frame again, or one that repeats the command: not a new command
            act = M.ActRobotMsg(
                tick=act.tick,  # type: ignore[attr-defined]
                rotation=act.rotation,  # type: ignore[attr-defined]
                travel=act.travel,  # type: ignore[attr-defined]
                flags=act.flags & ~_ROBOT_NEW,  # type: ignore[attr-defined]
            )  # type: ignore[attr-defined]
        self._apply(act)  # type: ignore[arg-type]


# ====================================================================================================== drone


def enu_from_ned(
    pos: Sequence[float], vel: Sequence[float], att: Sequence[float]
) -> tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]:
    """MAVLink local NED position/velocity and FRD Euler attitude -> the HIL_DRONE frame: x east, y north,
    z up, and the attitude of the FLU body in ENU (roll as FRD, pitch negated: positive = nose down,
    yaw = pi/2 - NED yaw, counter-clockwise from east), as ROS REP 103 / MAVROS convert it."""
    p = (float(pos[1]), float(pos[0]), -float(pos[2]))
    v = (float(vel[1]), float(vel[0]), -float(vel[2]))
    a = (float(att[0]), -float(att[1]), wrap_angle(math.pi / 2 - float(att[2])))
    return p, v, a


def ned_from_enu(att: Sequence[float]) -> tuple[float, float, float]:
    """Target attitude in the HIL_DRONE frame (FLU roll, pitch, ENU yaw) -> MAVLink FRD/NED Euler angles."""
    return float(att[0]), -float(att[1]), wrap_angle(math.pi / 2 - float(att[2]))


def _quat_from_euler(roll: float, pitch: float, yaw: float) -> list[float]:
    """Aerospace Z-Y-X Euler angles -> quaternion (w, x, y, z), as SET_ATTITUDE_TARGET carries it."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]


class DroneBridge(_Bridge):
    """The drone (D2, seed 3.3) on HIL_DRONE / ACT_DRONE, through MAVLink.

    ``vehicle`` is either the built-in :class:`~hil_sim.mavlink_vehicle.MavlinkVehicle` (lockstep: the
    bridge calls its ``step()`` once per tick, so a run is deterministic) or the connection URL of an
    external PX4 / ArduPilot SITL (``udpin:0.0.0.0:14540``; real time only, :meth:`run_realtime`).

    Each tick the firmware's target angles (ACT_DRONE ``att``) become a MAVLink SET_ATTITUDE_TARGET,
    encoded and decoded through the MAVLink 2 wire format (for the built-in vehicle) or sent on the
    link (external). The vehicle's LOCAL_POSITION_NED and ATTITUDE (for the built-in vehicle its
    ``pose()``, the same data) go back as HIL_DRONE; ``sensors`` (9 channels: pos, vel, att) adds noise.

    ``frame``: ``"ned"`` (default) passes the MAVLink local frame through (x north, y east, z down;
    MAVLink Euler angles), which is what the firmware's D2 drone gains are written for
    (``d2d_x_kp``: "+pitch accelerates -x"); ``"enu"`` converts to x east, y north, z up with FLU
    attitude (:func:`enu_from_ned`), for a firmware written for ENU (HIL_DRONE itself is NED: MESSAGES.md).

    ``thrust``: ``"hold"`` (default) treats ACT_DRONE ``thrust`` as the hover value of a vehicle that
    holds its altitude (the design's ``d2d_thrust`` doc): the built-in vehicle gets the throttle-ignore
    bit (its altitude hold), an external SITL a thrust from the bridge's own altitude hold at
    ``hold_altitude_m`` around that hover value; ``"direct"`` sends the firmware's thrust as is.
    """

    sensor_type = M.HilDroneMsg
    act_type = M.ActDroneMsg

    def __init__(
        self,
        vehicle: Any,
        fw: FirmwareClient,
        sensors: SensorModel | None = None,
        heartbeat_every: int = 20,
        *,
        start_tick: int = 0,
        hold_altitude_m: float = 1.0,
        hover_thrust: float = 0.5,
        system_id: int = 255,
        component_id: int = 190,
        connect_timeout_s: float = 30.0,
        frame: str = "ned",
        thrust: str = "hold",
    ) -> None:
        super().__init__(fw, heartbeat_every, start_tick)
        from pymavlink.dialects.v20 import common as mavlink2

        if sensors is not None and sensors.n_channels != 9:
            raise ConfigError("the drone sensor model needs 9 channels (pos, vel, att)")
        if frame not in ("ned", "enu") or thrust not in ("hold", "direct"):
            raise ConfigError(f"frame must be 'ned' or 'enu' and thrust 'hold' or 'direct', not {frame!r}, {thrust!r}")
        self.frame = frame
        self.thrust_mode = thrust
        self._mav2 = mavlink2
        self.sensors = sensors
        self.hold_altitude_m = float(hold_altitude_m)
        self.hover_thrust = float(hover_thrust)
        self._enc = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._dec = mavlink2.MAVLink(None)
        self.terminated = False
        self.setpoints_sent = 0
        if isinstance(vehicle, str):
            from pymavlink import mavutil

            self.vehicle = None
            self.conn = mavutil.mavlink_connection(vehicle, source_system=system_id, source_component=component_id)
            hb = self.conn.wait_heartbeat(timeout=connect_timeout_s)
            if hb is None:
                raise LinkTimeoutError(
                    f"no MAVLink HEARTBEAT on {vehicle!r} within {connect_timeout_s} s "
                    "(is the SITL running and sending to this port?)"
                )
            self.target = (self.conn.target_system, self.conn.target_component or 1)
            self.autopilot = hb.autopilot
            for mid in (mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink2.MAVLINK_MSG_ID_ATTITUDE):
                self.conn.mav.command_long_send(
                    *self.target, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, int(TICK_S * 1e6), 0, 0, 0, 0, 0
                )
            self._state = {"pos": (0.0, 0.0, 0.0), "vel": (0.0, 0.0, 0.0), "att": (0.0, 0.0, 0.0)}
            self._have: set[int] = set()
        else:
            self.vehicle = vehicle
            self.conn = None
            self.target = (vehicle.system_id, vehicle.component_id)
            self.autopilot = mavlink2.MAV_AUTOPILOT_PX4
        self.pose = None if self.vehicle is None else self.vehicle.pose()

    # ------------------------------------------------------------------ MAVLink out
    def _through_wire(self, msg: Any) -> Any:
        return self._dec.decode(bytearray(msg.pack(self._enc)))

    def _send(self, msg: Any) -> None:
        if self.conn is not None:
            self.conn.mav.send(msg)
        elif self.vehicle is not None:
            self.vehicle.handle_message(self._through_wire(msg))
        else:  # __init__ sets one of them
            raise LinkError("drone bridge: neither a MAVLink connection nor a built-in vehicle to send to")

    def attitude_target(self, act: M.ActDroneMsg | None) -> Any:
        """The SET_ATTITUDE_TARGET message for an actuator frame (None: level, current yaw, hold the altitude)."""
        mv = self._mav2
        if act is None:
            roll, pitch, yaw = 0.0, 0.0, self._ned_yaw()
            hover = self.hover_thrust
        else:
            att = act.att_si
            roll, pitch, yaw = ned_from_enu(att) if self.frame == "enu" else att
            hover = act.thrust_si if act.thrust else self.hover_thrust
        mask = (
            mv.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
            | mv.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
            | mv.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
        )
        thrust = hover
        if self.thrust_mode == "hold" or act is None:
            if self.conn is None:
                mask |= mv.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE  # the built-in vehicle holds the altitude
            else:
                thrust = self._altitude_hold_thrust(hover)
        t_ms = int((self.vehicle.time_s if self.vehicle is not None else time.monotonic()) * 1000) & 0xFFFFFFFF
        return mv.MAVLink_set_attitude_target_message(
            t_ms, self.target[0], self.target[1], mask, _quat_from_euler(roll, pitch, yaw), 0.0, 0.0, 0.0, thrust
        )

    def _ned_yaw(self) -> float:
        if self.vehicle is not None:
            return float(self.vehicle.pose().attitude[2])
        return float(self._state["att"][2])

    def _altitude_hold_thrust(self, hover: float) -> float:
        """Normalised thrust for an external SITL: hover + PD on the height error (NED z is down)."""
        z_up = -self._state["pos"][2]
        vz_up = -self._state["vel"][2]
        roll, pitch = self._state["att"][0], self._state["att"][1]
        tilt = max(math.cos(roll) * math.cos(pitch), 0.7)  # the vertical share of the thrust
        t = (hover + 0.15 * (self.hold_altitude_m - z_up) - 0.1 * vz_up) / tilt
        return min(max(t, 0.05), 0.95)

    def set_mode_offboard(self) -> None:
        """Sends a level set point and switches the vehicle to offboard (PX4) / GUIDED (ArduPilot)."""
        mv = self._mav2
        self._send(self.attitude_target(None))
        if self.autopilot == mv.MAV_AUTOPILOT_ARDUPILOTMEGA:
            p1, p2 = mv.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4  # GUIDED
        else:
            p1, p2 = mv.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6  # PX4 main mode OFFBOARD
        self._send(
            mv.MAVLink_command_long_message(
                self.target[0], self.target[1], mv.MAV_CMD_DO_SET_MODE, 0, p1, p2, 0, 0, 0, 0, 0
            )
        )

    def arm(self) -> None:
        mv = self._mav2
        self._send(
            mv.MAVLink_command_long_message(
                self.target[0], self.target[1], mv.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
            )
        )

    # ------------------------------------------------------------------ MAVLink in
    def _read_external(self) -> None:
        mv = self._mav2
        while True:
            m = self.conn.recv_match(blocking=False)
            if m is None:
                return
            t = m.get_type()
            if t == "LOCAL_POSITION_NED":
                self._state["pos"] = (m.x, m.y, m.z)
                self._state["vel"] = (m.vx, m.vy, m.vz)
                self._have.add(mv.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
            elif t == "ATTITUDE":
                self._state["att"] = (m.roll, m.pitch, m.yaw)
                self._have.add(mv.MAVLINK_MSG_ID_ATTITUDE)

    def _state_ned(self) -> tuple[Sequence[float], Sequence[float], Sequence[float]]:
        if self.vehicle is not None:
            p = self.pose
            if p is None:  # __init__ and every step set it with a built-in vehicle
                raise LinkError("drone bridge: no pose of the built-in vehicle yet")
            return p.position_ned, p.velocity_ned, p.attitude
        return self._state["pos"], self._state["vel"], self._state["att"]

    def hil_frame(self) -> M.HilDroneMsg:
        """The sensor frame for this tick from the vehicle's latest position and attitude."""
        pos, vel, att = self._state_ned()
        if self.frame == "enu":
            pos, vel, att = enu_from_ned(pos, vel, att)
        v = np.array([*pos, *vel, *att], dtype=float)
        if self.sensors is not None:
            v = self.sensors.apply(v)
        return M.HilDroneMsg.from_si(self.tick_no & 0xFFFF, v[0:3], v[3:6], [wrap_angle(float(q)) for q in v[6:9]])

    def step(self) -> StepResult:
        """One lockstep tick with the built-in vehicle: HIL_DRONE -> ACT_DRONE -> SET_ATTITUDE_TARGET ->
        ``vehicle.step()`` (10 ms)."""
        if self.vehicle is None:
            raise ConfigError("an external SITL runs in real time: use run_realtime()")
        msg = self.hil_frame()
        hb = self._heartbeat_if_due()
        act, exps = self.fw.step_hil(msg, M.ActDroneMsg)
        self._send(self.attitude_target(act))  # type: ignore[arg-type]
        self.setpoints_sent += 1
        self.pose = self.vehicle.step()
        self.terminated = bool(self.pose.collision or self.pose.out_of_range)
        info = {
            "tick": act.tick,  # type: ignore[attr-defined]
            "measured": msg,
            "att": act.att_si,  # type: ignore[attr-defined]
            "thrust": act.thrust_si,  # type: ignore[attr-defined]
            "flags": act.flags,  # type: ignore[attr-defined]
            "failsafe": bool(act.flags & _DRONE_FAILSAFE),  # type: ignore[attr-defined]
            "heartbeat": hb,
            "texts": self._take_texts(),
            "terminated": self.terminated,
            "truncated": False,
            "mode": self.pose.mode,
            "pose": self.pose,
        }
        self.tick_no += 1
        self.ticks_run += 1
        return StepResult(self.pose, act, exps, info)

    def _rt_sensor_msg(self, tick: int) -> M.Message:
        return self.hil_frame()

    def _rt_apply(self, act: M.Message | None) -> None:
        if self.conn is not None:
            self._read_external()
        self._send(self.attitude_target(act))  # type: ignore[arg-type]
        self.setpoints_sent += 1
        if self.vehicle is not None:  # built-in vehicle in real time: stepped by the bridge's 100 Hz loop
            self.pose = self.vehicle.step()
            self.terminated = bool(self.pose.collision or self.pose.out_of_range)

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()


class DroneRig(DroneBridge):
    """The ``drone`` rig (:class:`mflc.rig.Rig`): the firmware flies the built-in MAVLink vehicle in lockstep,
    everything between them as encoded MAVLink 2 frames, as a real drone would be flown.

    Per tick: the vehicle's telemetry (ATTITUDE, LOCAL_POSITION_NED, as decoded from their frames) ->
    HIL_DRONE (sensor model in the path) -> firmware -> ACT_DRONE -> SET_ATTITUDE_TARGET (encoded) -> the
    vehicle (``step()``: 10 ms) -> its telemetry frames. ``transport``:

    * ``"inproc"``: the frames are passed in-process (packed by the sender, parsed by the receiver), no socket;
    * ``"udp"``: the vehicle sends to ``udpout:127.0.0.1:PORT`` and the bridge listens there (pymavlink
      ``udpin``): the frames cross the loopback interface. The same trajectory bit for bit: both decode the
      same MAVLink 2 bytes (float32 fields).

    Obstacles and the range are judged from the telemetry (what a ground station knows), not from the plant:
    a collision when the body circle (``body_radius_m``) overlaps a cylinder, out of range beyond
    ``bounds_m`` in x or y. ``obs`` is (x, y, z, vx, vy, vz, roll, pitch, yaw) NED as decoded.
    """

    kind = "drone"
    vehicle: MavlinkVehicle  # always the built-in vehicle (DroneBridge's is None for an external SITL)

    def __init__(
        self,
        vehicle: Any,
        fw: FirmwareClient,
        *,
        obstacles: Sequence[Sequence[float]] = (),
        bounds_m: float = 10.0,
        body_radius_m: float = 0.265,
        transport: str = "inproc",
        udp_port: int = 0,
        sensors: SensorModel | None = None,
        heartbeat_every: int = 20,
        timeout_s: float = 5.0,
    ) -> None:
        if transport not in ("inproc", "udp"):
            raise ConfigError(f"rig.mavlink.transport: must be 'inproc' or 'udp', not {transport!r}")
        super().__init__(vehicle, fw, sensors, heartbeat_every)
        self.transport = transport
        self.dt_s = TICK_S
        self.obstacles = [tuple(float(v) for v in ob) for ob in obstacles]
        self.bounds_m = float(bounds_m)
        self.body_radius_m = float(body_radius_m)
        self.timeout_s = float(timeout_s)
        self._udp: Any = None
        self._tele: dict[str, tuple[float, ...]] = {}
        self.frames_in = 0
        if transport == "udp":
            from pymavlink import mavutil

            self._udp = mavutil.mavlink_connection(
                f"udpin:127.0.0.1:{udp_port}", source_system=255, source_component=190
            )
            for mid in (self._mav2.MAVLINK_MSG_ID_ATTITUDE, self._mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED):
                vehicle.set_message_interval(mid, TICK_S)
            vehicle.send_telemetry_now()  # the first datagram tells the listening side where the vehicle is
            self._read_udp(int(vehicle.time_s * 1000) & 0xFFFFFFFF)
            self.frames_in = 0  # count the frames of the ticks and resets only
        self.obs: tuple[float, ...] = (0.0,) * 9

    # ------------------------------------------------------------------ MAVLink both ways
    def _send(self, msg: Any) -> None:
        if self._udp is not None:
            self._udp.mav.send(msg)
        else:
            self.vehicle.handle_message(self._through_wire(msg))

    def _take(self, m: Any) -> None:
        t = m.get_type()
        if t == "ATTITUDE":
            self._tele["ATTITUDE"] = (m.time_boot_ms, m.roll, m.pitch, m.yaw)
        elif t == "LOCAL_POSITION_NED":
            self._tele["LOCAL_POSITION_NED"] = (m.time_boot_ms, m.x, m.y, m.z, m.vx, m.vy, m.vz)

    def _read_udp(self, t_ms: int) -> None:
        """Reads the vehicle's datagrams until ATTITUDE and LOCAL_POSITION_NED of time ``t_ms`` are in."""
        give_up = time.monotonic() + self.timeout_s
        while True:
            a, p = self._tele.get("ATTITUDE"), self._tele.get("LOCAL_POSITION_NED")
            if a is not None and p is not None and a[0] == t_ms and p[0] == t_ms:
                return
            left = give_up - time.monotonic()
            if left <= 0:
                raise LinkTimeoutError(
                    f"no ATTITUDE + LOCAL_POSITION_NED of t = {t_ms} ms from the vehicle over UDP "
                    f"within {self.timeout_s} s"
                )
            m = self._udp.recv_match(type=["ATTITUDE", "LOCAL_POSITION_NED"], blocking=True, timeout=min(left, 0.5))
            if m is not None:
                self.frames_in += 1
                self._take(m)

    def _telemetry(self) -> None:
        """The vehicle's telemetry after its step (or reset), through the chosen transport."""
        self._tele.clear()  # a reset keeps the clock: the previous tick's frames carry the same time stamp
        if self._udp is not None:
            self._read_udp(int(self.vehicle.time_s * 1000) & 0xFFFFFFFF)
            return
        for m in self._dec.parse_buffer(bytearray(self.vehicle.telemetry_frames())) or ():
            self.frames_in += 1
            self._take(m)

    def _observe(self) -> tuple[float, ...]:
        _, roll, pitch, yaw = self._tele["ATTITUDE"]
        _, x, y, z, vx, vy, vz = self._tele["LOCAL_POSITION_NED"]
        self.obs = (x, y, z, vx, vy, vz, roll, pitch, yaw)
        return self.obs

    def _state_ned(self) -> tuple[Sequence[float], Sequence[float], Sequence[float]]:
        o = self.obs
        return o[0:3], o[3:6], o[6:9]

    def _event(self) -> str | None:
        x, y = self.obs[0], self.obs[1]
        for ob in self.obstacles:
            if math.hypot(x - ob[0], y - ob[1]) < ob[2] + self.body_radius_m:
                return "collision"
        if abs(x) > self.bounds_m or abs(y) > self.bounds_m:
            return "range"
        return None

    # ------------------------------------------------------------------ the rig interface
    def reset(self, *, seed: int | None = None, options: Mapping[str, Any] | None = None) -> tuple[float, ...]:
        """Puts the vehicle back (``options``: ``Quadrotor.reset`` options, e.g. ``position``, ``altitude_m``):
        armed in the air in HOLD, then a level set point and the switch to OFFBOARD (as a companion computer
        takes over a PX4); the sensor model's noise is reseeded from ``seed``."""
        self.vehicle.reset(seed=seed, options=dict(options or {}))
        self.set_mode_offboard()
        self.terminated = False
        if self.sensors is not None:
            self.sensors.reset(seed=None if seed is None else sensor_seed(seed))
        if self._udp is not None:
            self.vehicle.send_telemetry_now()
        self._telemetry()
        return self._observe()

    def tick(self, *, apply: bool = True) -> Tick:
        """HIL_DRONE of the telemetry -> firmware -> ACT_DRONE -> SET_ATTITUDE_TARGET -> vehicle step -> telemetry
        (``apply=False``: the firmware ticks on the current telemetry, the vehicle does not move)."""
        msg = self.hil_frame()
        self._heartbeat_if_due()
        act, exps = self.fw.step_hil(msg, M.ActDroneMsg)
        self.tick_no += 1
        self.ticks_run += 1
        if not apply:
            return Tick(act, exps, self.obs, None, self.terminated)
        self._send(self.attitude_target(act))  # type: ignore[arg-type]
        self.setpoints_sent += 1
        self.vehicle.step(wait_for_message_s=self.timeout_s if self._udp is not None else 0.0)
        self._telemetry()
        self._observe()
        ev = self._event()
        self.terminated = ev is not None
        return Tick(act, exps, self.obs, ev, self.terminated)

    # ------------------------------------------------------------------ real time
    last_event: str | None = None  # the rig's event of the latest real-time period (collision, range, None)

    def run_realtime(self, seconds: float, *, gcs_streams: bool = True, **kw: Any) -> RealtimeStats:
        """The knowledge flown in real time: the firmware in FREE_RUN on its own 100 Hz clock, the built-in vehicle
        stepped 10 ms by each period of the bridge's wall-clock loop (``_Bridge.run_realtime``, ``kw`` its options),
        the set points and the telemetry through the same MAVLink frames as in lockstep.

        ``gcs_streams``: meanwhile the vehicle streams what a real one does (HEARTBEAT with its OFFBOARD mode,
        SYS_STATUS, ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT, ... at their usual rates) on its links, so a
        ground station or a MAVSDK / pymavlink client on ``rig.mavlink.out`` watches the flight; afterwards only
        the heartbeat again (and the bridge's own 100 Hz pair over ``udp``)."""
        from .mavlink_vehicle import _DEFAULT_STREAMS

        own = (self._mav2.MAVLINK_MSG_ID_ATTITUDE, self._mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
        streams = {
            mid: iv
            for mid, iv in _DEFAULT_STREAMS.items()
            if mid != self._mav2.MAVLINK_MSG_ID_HEARTBEAT and not (self._udp is not None and mid in own)
        }
        self.last_event = None
        if gcs_streams:
            for mid, iv in streams.items():
                self.vehicle.set_message_interval(mid, iv)
        try:
            return super().run_realtime(seconds, **kw)
        finally:
            if gcs_streams:
                for mid in streams:
                    self.vehicle.set_message_interval(mid, None)

    def _rt_apply(self, act: M.Message | None) -> None:
        """One real-time period: the latest command as SET_ATTITUDE_TARGET, the vehicle's 10 ms step, its
        telemetry decoded into ``obs`` (the next HIL_DRONE), the rig's judgement of obstacles and range."""
        self._send(self.attitude_target(act))  # type: ignore[arg-type]
        self.setpoints_sent += 1
        self.vehicle.step(wait_for_message_s=self.timeout_s if self._udp is not None else 0.0)
        self._telemetry()
        self._observe()
        self.last_event = self._event()
        self.terminated = self.last_event is not None

    def close(self) -> None:
        if self._udp is not None:
            self._udp.close()
            self._udp = None
        self.vehicle.close()
