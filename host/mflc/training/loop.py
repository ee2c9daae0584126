"""The one training loop: every design learns through it, through the firmware and the rig.

Per tick::

    rig.tick()  ->  design.on_tick (bookkeeping)  ->  design.learn(each EXPERIENCE)  ->  Q_UPDATEs
                ->  trial ended?  ->  record, callbacks, checkpoint, next trial's plan (policy, target, reset)

The firmware acts (it recognises the state, selects from its fixed-point tables with the seeded policy, runs
the PD loops); the host learns: each record the firmware streams becomes the design's reward and update of
the float knowledge, quantised and sent back as a single-entry Q_UPDATE that the firmware applies at its
next tick boundary. Full verified table transfers happen at the start, at checkpoints, when a design asks
(a new target's fresh knowledge) and at the end.

Determinism: lockstep, the rig seeded, the firmware PRNG reseeded at every trial start with
``trial_seed(seed, k)``: the same experiment and seed give the same tables on the native process and on the
STM32F405 image in QEMU, and a resumed episodic run equals an uninterrupted one.

What is not the loop's is a callback (:class:`Callback`): progress bars, MAVLink monitors, sweep reporters.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import threading
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from mflc.designs.base import POLICIES, Design, Progress, TrialPlan, trial_seed
from mflc.errors import ConfigError, MflcError, TableFullError
from mflc.learning.rules import quantise
from mflc.link.client import FirmwareClient, FirmwareRefused
from mflc.protocol import messages as M
from mflc.protocol import sparse
from mflc.rig import Rig, Tick, rig_factory

__all__ = ["Callback", "Stop", "Trainer"]

log = logging.getLogger(__name__)

EPISODE_START, EPISODE_END = 1, 2


class Stop(MflcError):
    """Raised inside the loop when a stop was requested (Ctrl-C, a callback): what was learned is kept."""


class Callback:
    """Hooks into the loop (all optional)."""

    def on_start(self, trainer: Trainer) -> None:
        """The firmware is configured; the first trial is about to start."""

    def on_trial(self, trainer: Trainer, record: dict[str, Any]) -> None:
        """A trial ended and was recorded (``trainer.prog.trials`` holds it)."""

    def on_boundary(self, trainer: Trainer) -> None:
        """Between two trials of the schedule (``trainer.prog.trial`` is the next one): checkpoints go here."""

    def on_tick(self, trainer: Trainer, tick: Any) -> None:
        """Every tick (keep it cheap: it runs 10^5-10^6 times per run). Only called for callbacks that set
        ``wants_ticks = True``."""

    wants_ticks = False

    def on_error(self, trainer: Trainer, error: BaseException) -> None:
        """The run failed with ``error`` (called before :meth:`on_end`; the error is raised on afterwards)."""

    def on_end(self, trainer: Trainer) -> None:
        """The run is over (finished, stopped, or failed with an error), before the final table transfer."""


class Trainer:
    """Runs a design's experiment through a firmware and a rig."""

    def __init__(
        self,
        design: Design,
        fw: FirmwareClient,
        *,
        rig: Rig | None = None,
        callbacks: Sequence[Callback] = (),
        max_trials: int | None = None,
    ) -> None:
        self.design = design
        self.fw = fw
        self.rig: Rig = (
            rig if rig is not None else rig_factory(design.rig_kind).open(fw, design.rig_spec(), seed=design.seed)
        )
        self.callbacks = list(callbacks)
        self._tick_callbacks = [c for c in self.callbacks if c.wants_ticks]
        self.max_trials = max_trials
        self.prog = Progress(design.name, design.seed)
        self._frac_bits = {t.table_id: t.frac_bits for t in design.tables}
        #: sparse tables: the states that hold a record in the firmware (pushed rows + rows Q updates inserted)
        self._records: dict[int, set[int]] = {t.table_id: set() for t in design.tables if t.sparse}
        self._peak: dict[int, int] = {t: 0 for t in self._records}
        self._default = {t.table_id: int(quantise(t.default_value, t.frac_bits)) for t in design.tables}
        self._stop = False
        #: the plan of the trial in progress (None before the first): policy, epsilon, target
        self.plan: TrialPlan | None = None

    # ------------------------------------------------------------------ set-up
    def configure_firmware(self) -> None:
        """Parameters from the experiment, then the knowledge as verified table transfers."""
        d = self.design
        self.fw.set_mode(M.Mode.IDLE)
        params = d.firmware_params(self.rig)
        design = params.pop("design", None)
        if design is not None:
            try:
                self.fw.set_param("design", design)
            except FirmwareRefused as e:
                raise ConfigError(
                    f"{d.name}: the connected firmware does not run design "
                    f"{M.Design(int(design)).name} ({e.code}); build it with that design"
                ) from e
        self.fw.set_params(params)
        log.info("%s: %d firmware parameters set", d.name, len(params))
        # a running firmware (a resume, a reconnect) keeps a table that is already the host's: configuration is
        # idempotent (protocol v2), and its content CRC says whether it matches
        self.push_knowledge(only_if_different=True)

    def push_knowledge(self, *, only_if_different: bool = False) -> None:
        """Every table of the design, as verified transfers (each swaps in at the firmware's next tick); the
        version is the next one after both the host's count and the firmware's active table."""
        version = self.prog.table_version
        for spec in self.design.tables:
            if spec.sparse:
                version = self._push_sparse(spec, version, only_if_different)
                continue
            image = self.design.table_image(spec.table_id)
            st = self.fw.table_status(spec.table_id)
            if only_if_different and st.active_version > 0 and st.active_crc32 == self.fw.image_crc(image):
                version = max(version, st.active_version)
                continue
            version = max(version, st.active_version + 1)
            st = self.fw.push_table(
                spec.table_id, image, version=version, disc_hash=spec.disc_hash, frac_bits=spec.frac_bits
            )
            if st.state != M.TableState.READY:
                raise MflcError(f"table {spec.table_id} transfer not accepted: {st}")
        self.prog.table_version = version + 1

    # ------------------------------------------------------------------ sparse tables (firmware/core/qtable.h)
    def sparse_capacity(self) -> int | None:
        """Records a sparse table slot of the connected firmware holds (HELLO_ACK table_capacity / record
        stride), None when the firmware did not say."""
        info = self.fw.info
        specs = [t for t in self.design.tables if t.sparse]
        if info is None or not specs:
            return None
        return int(info.table_capacity) // sparse.stride(specs[0].n_states, specs[0].n_actions)

    @staticmethod
    def _sparse_crc(image: np.ndarray, states: set[int], n_actions: int) -> int:
        """CRC-32 of the sparse image of ``states``' rows (the firmware's content CRC of that table)."""
        import zlib

        n_states = int(image.shape[0])
        crc = 0
        for s in sorted(states):
            crc = zlib.crc32(sparse.record(n_states, s, np.ascontiguousarray(image[s], dtype="<i2").tobytes()), crc)
        return crc & 0xFFFFFFFF

    def _push_sparse(self, spec: Any, version: int, only_if_different: bool) -> int:
        tid = spec.table_id
        image = self.design.table_image(tid)
        dflt = self._default[tid]
        rows = {int(s): image[s] for s in np.flatnonzero(np.any(image != dflt, axis=1))}
        cap = self.sparse_capacity()
        if cap is not None and len(rows) > cap:
            raise TableFullError(
                f"{self.design.name}: table {tid} has {len(rows)} rows that differ from the default, "
                f"the firmware's sparse slot holds {cap} records (firmware/app/app.h APP_SLOT_BYTES)"
            )
        st = self.fw.table_status(tid)
        if (
            only_if_different
            and st.active_version > 0
            and st.active_crc32 == self._sparse_crc(image, set(rows), spec.n_actions)
        ):
            self._records[tid] = set(rows)
            return max(version, st.active_version)
        version = max(version, st.active_version + 1)
        st = self.fw.push_sparse_table(
            tid,
            rows,
            n_states=spec.n_states,
            n_actions=spec.n_actions,
            version=version,
            disc_hash=spec.disc_hash,
            default_value=dflt,
            frac_bits=spec.frac_bits,
        )
        if st.state != M.TableState.READY:
            raise MflcError(f"table {tid} transfer not accepted: {st}")
        self._records[tid] = set(rows)
        self._peak[tid] = max(self._peak[tid], len(rows))
        return version

    def _insert_record(self, tid: int, s: int, value: int) -> None:
        """A Q update to a state without a record inserts one in the firmware (unless the value is the default,
        which an absent state reads already): refused here, with the reason, when the slot is full (the firmware
        would refuse it too: an update must never be lost silently)."""
        recs = self._records[tid]
        if s in recs or value == self._default[tid]:
            return
        cap = self.sparse_capacity()
        if cap is not None and len(recs) >= cap:
            raise TableFullError(
                f"{self.design.name}: sparse table {tid} is full ({len(recs)} records of {cap}) at "
                f"trial {self.prog.trial}: state {s} needs a new record; the knowledge visits more "
                "states than the firmware's slot holds (raise APP_SLOT_BYTES or coarsen the grid)"
            )
        recs.add(s)
        self._peak[tid] = max(self._peak[tid], len(recs))

    def table_fill(self) -> dict[str, dict[str, int | None]]:
        """Per sparse table: records in the firmware now, the most it held during the run, the capacity."""
        cap = self.sparse_capacity()
        return {
            str(t): {"records": len(r), "peak_records": self._peak[t], "capacity": cap}
            for t, r in self._records.items()
        }

    def verify_tables(self) -> None:
        """Raises MflcError unless every table of the firmware holds exactly the host's knowledge (quantised):
        its content CRC (pending Q updates applied) against the host's CRC of the same image."""
        for spec in self.design.tables:
            image = self.design.table_image(spec.table_id)
            fw_crc = self.fw.table_crc(spec.table_id)
            if spec.sparse:
                want = self._sparse_crc(image, self._records[spec.table_id], spec.n_actions)
                if fw_crc != want:
                    raise MflcError(
                        f"sparse table {spec.table_id}: the firmware's content (CRC-32 0x{fw_crc:08X}) is "
                        f"not the host's knowledge (0x{want:08X}) at trial {self.prog.trial}"
                    )
                continue
            if fw_crc != self.fw.image_crc(image):
                raise MflcError(
                    f"table {spec.table_id}: the firmware's content (CRC-32 0x{fw_crc:08X}) is not the "
                    f"host's knowledge (0x{self.fw.image_crc(image):08X}) at trial {self.prog.trial}"
                )

    # ------------------------------------------------------------------ checkpoints
    def save(self, path: Path) -> None:
        """Knowledge and progress, written atomically (temporary file, fsync, rename)."""
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        with open(tmp, "wb") as f:
            np.savez(f, progress=json.dumps(asdict(self.prog)), **self.design.knowledge())  # type: ignore[arg-type]  # array names, never allow_pickle
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)

    def load(self, path: Path) -> None:
        """Resumes from a checkpoint of the same experiment."""
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k].copy() for k in z.files if k != "progress"}
            p = json.loads(str(z["progress"]))
        if p.get("experiment") != self.design.name:
            raise ConfigError(f"checkpoint {path} is of experiment {p.get('experiment')!r}, not {self.design.name!r}")
        self.design.load_knowledge(arrays)
        self.prog = Progress(**p)
        self.design.resume(self.prog)

    # ------------------------------------------------------------------ the loop
    def request_stop(self, *_: object) -> None:
        """Stops the run at the next tick, keeping what was learned (Ctrl-C; any thread may call it)."""
        self._stop = True

    @property
    def stop_requested(self) -> bool:
        return self._stop

    def _watched(self, body: Callable[[], None]) -> None:
        """Runs ``body`` between the callbacks' on_start and on_end (on_error first if it raises), Ctrl-C
        stopping it at the next tick (:meth:`request_stop`) when this is the main thread."""
        main = threading.current_thread() is threading.main_thread()
        old = signal.signal(signal.SIGINT, self.request_stop) if main else None
        try:
            for c in self.callbacks:
                c.on_start(self)
            body()
        except Stop:
            pass
        except BaseException as e:
            for c in self.callbacks:
                c.on_error(self, e)
            raise
        finally:
            if old is not None:
                signal.signal(signal.SIGINT, old)
            for c in self.callbacks:
                c.on_end(self)

    def run(self) -> Progress:
        """Runs (or resumes) the schedule; returns the progress with every trial."""
        self._watched(self._run)
        self.finalise()
        return self.prog

    def finalise(self) -> None:
        """Ends with a verified full transfer of the learned tables, swapped in by one idle tick, so the
        firmware keeps exactly the host's knowledge (quantised) whatever single-entry updates were in flight."""
        self.fw.flush()
        self.fw.set_mode(M.Mode.IDLE)
        self.push_knowledge()
        self.rig.tick(apply=False)
        if self._records:
            self.prog.extra["sparse_fill"] = self.table_fill()

    def run_realtime(self, seconds: float, *, plant_clock: str = "firmware") -> Progress:
        """Runs the schedule in real time instead of lockstep: per trial the firmware free-runs on its own 100 Hz
        clock for ``seconds`` (FREE_RUN) while the rig answers with sensor frames and applies its latest command,
        as a real rig would (``rig.run_realtime``; ``plant_clock`` "firmware": the plant steps one period per
        control tick the firmware runs, "wall": per 10 ms of wall-clock time). No learning: the knowledge is used
        as it is (an evaluation, ``Design.for_evaluation``); each trial's record carries the real-time figures."""
        d, rig = self.design, self.rig
        if not d.realtime_capable or not hasattr(rig, "run_realtime"):
            raise ConfigError(f"{d.name}: design {d.key} on a {d.rig_kind} rig cannot be judged in real time yet")
        self._watched(lambda: self._run_realtime(seconds, plant_clock))
        return self.prog

    def _run_realtime(self, seconds: float, plant_clock: str) -> None:
        d, fw, rig, prog = self.design, self.fw, self.rig, self.prog
        tick_cbs = self._tick_callbacks
        n_total = self._n_total() or 0
        for k in range(prog.trial, n_total):
            if self._stop:
                break
            plan = d.plan(k, prog)
            self._start_trial(k, plan, reset=True, wait=True)

            def on_period(_tick: int, act: Any) -> None:
                if act is not None:
                    t = Tick(act, [], rig.obs, getattr(rig, "last_event", None), rig.terminated)  # type: ignore[attr-defined]
                    d.on_tick(t, prog)
                    for c in tick_cbs:
                        c.on_tick(self, t)
                prog.sim_time_s += rig.dt_s
                prog.ticks += 1

            stats = rig.run_realtime(  # type: ignore[attr-defined]
                seconds,
                policy=POLICIES[plan.policy],
                epsilon=plan.epsilon,  # type: ignore[attr-defined]
                seed=trial_seed(d.seed, k),
                callback=on_period,
                plant_clock=plant_clock,
            )
            fw.episode(EPISODE_END, k, plan.target, wait=False)
            ended = self._learn(rig.tick(apply=False).experiences, False)
            rec = d.end_trial(k, ended, plan, prog)
            if rec is not None:
                rec["realtime"] = {
                    key: stats.as_dict()[key]
                    for key in (
                        "plant_clock",
                        "periods",
                        "wall_periods",
                        "sent",
                        "answered",
                        "repeated",
                        "jitter_median_ms",
                        "jitter_p99_ms",
                        "age_median_ms",
                        "age_p99_ms",
                    )
                }
                prog.trials.append(rec)
                d.trial_finished(rec, prog)
                for c in self.callbacks:
                    c.on_trial(self, rec)
            prog.trial = k + 1
            if k + 1 < n_total:
                for c in self.callbacks:
                    c.on_boundary(self)

    def _n_total(self) -> int | None:
        n = self.design.total_trials()
        if self.max_trials is not None:
            n = self.max_trials if n is None else min(n, self.max_trials)
        return n

    def _start_trial(self, k: int, plan: TrialPlan, *, reset: bool, wait: bool) -> None:
        d = self.design
        self.plan = plan
        if plan.push_tables:
            self.push_knowledge()
        if plan.params:
            self.fw.set_params(dict(plan.params))  # idempotent: a value the firmware has changes nothing
        if reset:
            self.rig.reset(seed=d.reset_seed(k), options=plan.reset_options)
        self.fw.set_mode(
            M.Mode.LOCKSTEP, POLICIES[plan.policy], epsilon=plan.epsilon, seed=trial_seed(d.seed, k), wait=False
        )
        if reset:
            self.fw.episode(EPISODE_START, k, plan.target, wait=wait)
        d.begin_trial(k, plan, self.prog)

    def _swap_in_knowledge(self) -> None:
        """The design changed its knowledge in bulk, not by single-entry updates: the tables go to the firmware
        now and swap in at one idle tick, so that at the trial boundary (checkpoints verify there) the firmware
        holds the host's knowledge."""
        self.design.push_pending = False
        self.fw.flush()
        self.fw.set_mode(M.Mode.IDLE)
        self.push_knowledge(only_if_different=True)
        self.rig.tick(apply=False)

    def _learn(self, exps: list[M.ExperienceMsg], learn: bool) -> M.ExperienceMsg | None:
        """Updates from the tick's records; returns the terminal one, if any."""
        d = self.design
        ended = None
        for e in exps:
            for table_id, s, a in d.learn(e, learn):
                value = int(quantise(d.table(table_id)[s, a], self._frac_bits[table_id]))
                if table_id in self._records:
                    self._insert_record(table_id, s, value)
                self.fw.q_update(table_id, s, a, value)
                self.prog.updates += 1
            if d.is_terminal(e):
                ended = e
        return ended

    def _run(self) -> None:
        d, fw, rig, prog = self.design, self.fw, self.rig, self.prog
        dt = rig.dt_s
        n_total = self._n_total()
        k = prog.trial
        plan = d.plan(k, prog)
        self._start_trial(k, plan, reset=True, wait=True)
        watchdog = d.watchdog_ticks
        since_end = 0
        tick_cbs = self._tick_callbacks
        while True:
            if self._stop:
                raise Stop()
            if d.finished(prog):
                return
            t = rig.tick()
            prog.sim_time_s += dt
            prog.ticks += 1
            d.on_tick(t, prog)
            for c in tick_cbs:
                c.on_tick(self, t)
            ended = None
            if t.experiences:
                ended = self._learn(t.experiences, d.learns(k, plan, prog))
            host_end = False
            if ended is None and (t.terminated or d.host_ends_trial(prog)):
                learn = d.learns(k, plan, prog)
                if t.terminated:
                    # the plant hit its end: show the firmware that observation (it ends the trial, out of range)
                    ended = self._learn(rig.tick(apply=False).experiences, learn)
                if ended is None:  # ... or end the trial from the host (its operation time is over)
                    fw.episode(EPISODE_END, k, plan.target, wait=False)
                    ended = self._learn(rig.tick(apply=False).experiences, learn)
                    host_end = ended is None  # no terminal record even then: the trial ends without one
            reset_needed = t.terminated or host_end or d.needs_reset(t)
            since_end += 1
            if ended is None and not reset_needed:
                if watchdog is not None and since_end > watchdog:
                    prog.watchdog_ends += 1
                    fw.episode(EPISODE_END, k, wait=False)  # answered by the trial's terminal record
                    since_end = 0
                continue
            since_end = 0
            rec = d.end_trial(k, ended, plan, prog)
            if d.push_pending:
                self._swap_in_knowledge()
            if rec is not None:
                prog.trials.append(rec)
                d.trial_finished(rec, prog)
                log.debug("%s: trial %d ended: %s", d.name, k, rec.get("reason", rec.get("success")))
                for c in self.callbacks:
                    c.on_trial(self, rec)
                k = d.next_trial(k, prog)
                prog.trial = k
                if n_total is not None and k >= n_total:
                    return
                for c in self.callbacks:
                    c.on_boundary(self)
            plan = d.plan(k, prog)
            restart = d.restarts_each_trial or reset_needed
            if reset_needed and not d.restarts_each_trial:
                prog.operator_resets += 1
            self._start_trial(k, plan, reset=restart, wait=False)
