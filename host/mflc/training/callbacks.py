"""Callbacks of the training loop: checkpoints, the progress bar."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mflc.errors import ConfigError
from mflc.training.loop import Callback, Trainer

__all__ = ["CheckpointCallback", "ProgressBar"]


class CheckpointCallback(Callback):
    """Saves knowledge and progress every ``every`` trials and when the run ends (also on Ctrl-C or an error).

    A periodic checkpoint first checks the firmware's tables against the host's knowledge by their content
    CRC (protocol v2: an error if any Q update was lost), and is also a full verified transfer of the tables,
    so that the firmware and the checkpoint agree on what was learned (``--resume`` then restarts from exactly
    that knowledge; against a firmware that still holds it, nothing is sent again).
    """

    def __init__(self, path: Path, every: int = 100) -> None:
        if every < 1:
            raise ConfigError("checkpoint interval must be >= 1 trial")
        self.path = path
        self.every = every
        self._due = every

    def on_start(self, trainer: Trainer) -> None:
        self._due = (trainer.prog.trial // self.every + 1) * self.every

    def on_boundary(self, trainer: Trainer) -> None:
        # at every multiple of ``every`` trials, or the first boundary past one (a design may skip trials)
        if trainer.prog.trial >= self._due:
            self._due = (trainer.prog.trial // self.every + 1) * self.every
            trainer.verify_tables()  # every Q update reached the firmware: its content CRC is the host's
            trainer.save(self.path)
            trainer.push_knowledge()

    def on_end(self, trainer: Trainer) -> None:
        trainer.save(self.path)


class ProgressBar(Callback):
    """A tqdm bar over the schedule's trials: policy, success rate so far, simulated time."""

    def __init__(self, total: int | None, desc: str, *, enabled: bool = True, start: int = 0) -> None:
        from tqdm import tqdm

        self.bar = tqdm(
            total=total, desc=desc, unit="trial", disable=not enabled, dynamic_ncols=True, leave=True, initial=start
        )
        self.n = self.succ = 0

    def on_trial(self, trainer: Trainer, record: dict[str, Any]) -> None:
        self.n += 1
        self.succ += int(bool(record.get("success")))
        self.bar.update(1)
        self.bar.set_postfix(
            policy=record.get("policy"),
            success=f"{100 * self.succ / self.n:.0f}%",
            sim=f"{trainer.prog.sim_time_s:.0f}s",
        )

    def on_end(self, trainer: Trainer) -> None:
        self.bar.close()
