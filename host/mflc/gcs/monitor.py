"""The MAVLink monitor of a training run: a callback of the one training loop that publishes the rig as a
MAVLink 2 system to any number of ground stations (QGroundControl, MAVProxy, MAVSDK, pymavlink scripts).

Two threads, one rule: the training thread (this callback) only records (a reference to the latest tick,
counters, a bounded queue of texts) and, at trial boundaries, applies what a ground station asked (parameter
writes, pause); all MAVLink I/O (encoding, sockets, serial ports, signing, the tlog) runs in the server's own
thread (:mod:`mflc.gcs.server`). A ground station that is absent, slow, gone or sending garbage therefore never
blocks or alters a trial: what it does not take is dropped (the text queue is bounded; UDP sends do not wait),
and every malformed or unexpected frame is counted and ignored.

What is sent (rates in wall-clock time; docs/GCS.md lists every message and parameter):

| message | rate |
|---|---|
| HEARTBEAT (the design's MAV_TYPE, autopilot generic; armed while training runs) | 1 Hz |
| SYS_STATUS (the host link's lost / retried / corrupted frames; firmware overruns, failsafes) | 1 Hz |
| ATTITUDE, LOCAL_POSITION_NED (the plant as the design's :class:`~mflc.designs.base.GroundView` maps it) | 10 Hz |
| NAMED_VALUE_FLOAT / NAMED_VALUE_INT (trial, success rate, epsilon, reward, table version, Q updates/s...) | 2 Hz |
| STATUSTEXT (each trial end, failsafe on/off, firmware texts, parameter changes, pause, errors, the end) | at once |
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mflc.errors import MflcError
from mflc.gcs.params import ParamTable
from mflc.gcs.server import MODE_FINISHED, MODE_PAUSED, MODE_TRAINING, MAV, MavlinkServer
from mflc.protocol import messages as P
from mflc.training.loop import Callback, Trainer

__all__ = ["KEEPALIVE_S", "MavlinkMonitor"]

#: keep-alive period while paused (well inside the firmware's failsafe time)
KEEPALIVE_S = 0.05


class MavlinkMonitor(Callback):
    """Publishes a training run as a MAVLink 2 system on every connection of ``urls`` (pymavlink URLs:
    ``udpout:HOST:PORT``, ``udpin:HOST:PORT``, ``tcpin:HOST:PORT``, ``tcp:HOST:PORT``, a serial device).

    ``sysid`` None takes the lowest id no other monitor on the machine holds; ``compid`` None is 1 (the rig is the
    vehicle), or 191 (MAV_COMP_ID_ONBOARD_COMPUTER) when the design's rig is itself a MAVLink vehicle (the learning
    beside the vehicle's autopilot, in the vehicle's system: give its ``sysid``). ``key``: a 32-byte MAVLink 2
    signing key: every frame sent is signed, and unsigned (or wrongly signed) PARAM_SET and commands are refused
    with an answer. ``tlog``: write every frame sent and received to this telemetry log.
    Connections are opened here, so a bad URL fails before any training starts.
    """

    wants_ticks = True

    def __init__(
        self,
        urls: Sequence[str],
        *,
        sysid: int | None = None,
        compid: int | None = None,
        key: bytes | None = None,
        tlog: Path | None = None,
    ) -> None:
        self.server = MavlinkServer(urls, sysid=sysid, compid=compid, key=key, tlog=tlog)
        self._run, self._asks = self.server.run, self.server.asks

    @property
    def sysid(self) -> int:
        return self.server.sysid

    @property
    def compid(self) -> int:
        return self.server.compid

    @property
    def params(self) -> ParamTable:
        return self.server.params

    @property
    def refused(self) -> int:
        """Writes and commands refused so far (unsigned, unknown, read-only, wrong type, out of range)."""
        return self.server.refused

    @property
    def paused(self) -> bool:
        return self.server.paused

    def close(self) -> None:
        """Stops the server and releases the system id (idempotent)."""
        self.server.close()

    # ------------------------------------------------------------------ callbacks (the training thread)
    def on_start(self, trainer: Trainer) -> None:
        d, run, srv = trainer.design, self._run, self.server
        run.trainer = trainer
        run.view = d.ground_view
        run.guard_mask = run.view.guard_flags if run.view is not None else 0
        self._asks.stop = trainer.request_stop
        if srv.requested_compid is None and run.view is not None and run.view.has_vehicle:
            srv.set_component(MAV.MAV_COMP_ID_ONBOARD_COMPUTER)
        fw_names = [n for n, p in P.PARAMS.items() if p.id < 20]
        fw_names += [n for n in d.firmware_params(trainer.rig) if n in P.PARAMS and n not in fw_names]
        values = {n: trainer.fw.get_param(n) for n in fw_names}
        srv.params = ParamTable.build(values, d.tunables, {t.name: d.tunable_value(t) for t in d.tunables})
        self._chain_firmware_hooks(trainer)
        srv.text(MAV.MAV_SEVERITY_INFO, f"{d.name[:30]} trial {trainer.prog.trial}")
        srv.start()

    def on_tick(self, trainer: Trainer, tick: Any) -> None:
        run = self._run
        run.tick = tick
        flags = tick.act.flags
        run.guard = flags & run.guard_mask
        fs = flags & 1  # bit 0 is FAILSAFE in every actuator frame (ACT_CART, ACT_DRONE, ACT_ROBOT)
        if fs != run.failsafe:
            run.failsafe = fs
            self.server.text(
                *(
                    (MAV.MAV_SEVERITY_WARNING, f"failsafe engaged, trial {trainer.prog.trial}")
                    if fs
                    else (MAV.MAV_SEVERITY_NOTICE, f"failsafe cleared, trial {trainer.prog.trial}")
                )
            )

    def on_trial(self, trainer: Trainer, record: dict[str, Any]) -> None:
        run = self._run
        ok = bool(record.get("success"))
        if len(run.recent) == run.recent.maxlen:
            run.successes -= run.recent[0]
        run.recent.append(ok)
        run.successes += ok
        why = record.get("reason")
        self.server.text(
            MAV.MAV_SEVERITY_INFO,
            f"trial {record.get('k')} {'success' if ok else 'failure'}"
            + (f" ({why})" if why else "")
            + f", {record.get('policy')}",
        )

    def on_boundary(self, trainer: Trainer) -> None:
        self._apply_writes(trainer)
        if not self._asks.pause.is_set():
            return
        srv = self.server
        self._run.mode = MODE_PAUSED
        srv.text(MAV.MAV_SEVERITY_NOTICE, f"paused before trial {trainer.prog.trial}")
        next_alive = 0.0
        while self._asks.pause.is_set() and not trainer.stop_requested and not srv.closed:
            now = time.monotonic()
            if now >= next_alive:  # a request the firmware answers: its failsafe clock sees the host alive
                trainer.fw.get_param("failsafe_ticks")
                next_alive = now + KEEPALIVE_S
            self._apply_writes(trainer)
            time.sleep(0.01)
        self._run.mode = MODE_TRAINING
        srv.text(MAV.MAV_SEVERITY_NOTICE, f"resumed at trial {trainer.prog.trial}")

    def on_error(self, trainer: Trainer, error: BaseException) -> None:
        self.server.text(MAV.MAV_SEVERITY_CRITICAL, f"error: {type(error).__name__}: {error}")

    def on_end(self, trainer: Trainer) -> None:
        self._run.mode = MODE_FINISHED
        self.server.text(MAV.MAV_SEVERITY_NOTICE, f"training ended after {len(trainer.prog.trials)} trials")
        self.close()

    # ------------------------------------------------------------------ training-thread helpers
    def _chain_firmware_hooks(self, trainer: Trainer) -> None:
        fw, run, srv = trainer.fw, self._run, self.server
        prev_text, prev_tel = fw.on_text, fw.on_telemetry

        def on_text(m: P.TextMsg) -> None:
            text = m.text.decode("utf-8", "replace") if isinstance(m.text, bytes | bytearray) else str(m.text)
            srv.text(min(int(m.severity), 7), f"fw: {text}")
            if prev_text is not None:
                prev_text(m)

        def on_telemetry(m: P.TelemetryMsg) -> None:
            run.telemetry = m
            if prev_tel is not None:
                prev_tel(m)

        fw.on_text, fw.on_telemetry = on_text, on_telemetry

    def _apply_writes(self, trainer: Trainer) -> None:
        """Parameter writes a ground station made, in order, between trials (the next trial uses them)."""
        writes, srv = self._asks.writes, self.server
        while writes:
            p, value = writes.popleft()
            try:
                if p.tunable is not None:
                    trainer.design.set_tunable(p.tunable, value)
                else:
                    value = trainer.fw.set_param(p.key, value)
                    p.value = value
            except MflcError as e:
                srv.refused += 1
                if p.tunable is None:
                    p.value = trainer.fw.get_param(p.key)
                srv.text(MAV.MAV_SEVERITY_ERROR, f"{p.name} not set: {e}")
                continue
            trainer.prog.extra.setdefault("gcs_param_changes", []).append(
                {"trial": trainer.prog.trial, "name": p.name, "value": value}
            )
            srv.text(MAV.MAV_SEVERITY_NOTICE, f"{p.name}={value:g} from trial {trainer.prog.trial}")
