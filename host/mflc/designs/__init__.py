"""Design adapters of the one training loop: one per design of the seed, chosen by ``experiment.design``.

| ``experiment.design`` | adapter | seed | rig |
|---|---|---|---|
| ``D1`` | :class:`~mflc.designs.d1.D1` | ch. 2, substitute targets (swing-up) | cart |
| ``D2_LEAN`` | :class:`~mflc.designs.d2_lean.D2Lean` | ch. 3.2, rapid position control by the lean angle | cart |
| ``D2_DRONE`` | :class:`~mflc.designs.d2_drone.D2Drone` | ch. 3.3, the drone among obstacles (three knowledges) | drone |
| ``D3`` | :class:`~mflc.designs.d3.D3` | ch. 4, compound function: goal attainment and obstacle avoidance | robot |
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mflc.designs.base import Design, Progress, TableSpec, TrialPlan, trial_seed
from mflc.errors import ConfigError
from mflc.learning.experiment import design_of, read_toml

__all__ = [
    "DESIGNS",
    "EXPERIMENTS",
    "Design",
    "Progress",
    "TableSpec",
    "TrialPlan",
    "find_experiment",
    "load",
    "parse",
    "trial_seed",
]

#: the seed's experiment files
EXPERIMENTS = (
    Path(__file__).resolve().parents[1] / "experiments"
)  # the package data (a symlink to experiments/ in a checkout)


def find_experiment(name: str) -> Path:
    """An experiment file by path, by file name or by name (``d1_subject2_p4m4``); ConfigError lists the known."""
    p = Path(name)
    for cand in (p, EXPERIMENTS / name, EXPERIMENTS / f"{name}.toml"):
        if cand.is_file():
            return cand
    known = ", ".join(sorted(x.stem for x in EXPERIMENTS.glob("*.toml")))
    raise ConfigError(f"no experiment {name!r}; known: {known}")


def _d1(doc: dict[str, Any], where: str, seed: int | None) -> Design:
    from mflc.designs.d1 import D1
    from mflc.learning.experiment import parse_d1

    return D1(parse_d1(doc, where), seed)


def _d2_lean(doc: dict[str, Any], where: str, seed: int | None) -> Design:
    from mflc.designs.d2_lean import D2Lean, parse_d2_lean

    return D2Lean(parse_d2_lean(doc, where), seed)


def _d3(doc: dict[str, Any], where: str, seed: int | None) -> Design:
    from mflc.designs.d3 import D3, parse_d3

    return D3(parse_d3(doc, where), seed)


def _d2_drone(doc: dict[str, Any], where: str, seed: int | None) -> Design:
    from mflc.designs.d2_drone import D2Drone, parse_d2_drone

    return D2Drone(parse_d2_drone(doc, where), seed)


#: experiment.design -> builder of the adapter from a parsed experiment document
DESIGNS = {"D1": _d1, "D2_LEAN": _d2_lean, "D2_DRONE": _d2_drone, "D3": _d3}


def parse(doc: dict[str, Any], where: str = "<experiment>", *, seed: int | None = None) -> Design:
    """The adapter of a parsed experiment document (``seed`` overrides the file's)."""
    design = design_of(doc, where)
    if design not in DESIGNS:
        raise ConfigError(f"{where}: experiment.design: unknown design {design!r} (known: {', '.join(DESIGNS)})")
    return DESIGNS[design](doc, where, seed)


def load(path: str | Path, *, seed: int | None = None, overrides: Sequence[str] = ()) -> Design:
    """The adapter of an experiment file; ``overrides`` are ``dotted.key=VALUE`` (VALUE in TOML syntax, e.g.
    ``schedule.trials_per_target=20``), applied before the file is validated."""
    doc, where = read_toml(path)
    for ov in overrides:
        set_key(doc, ov, where)
    return parse(doc, where, seed=seed)


def set_key(doc: dict[str, Any], assignment: str, where: str = "<experiment>") -> None:
    """Applies ``dotted.key=VALUE`` (VALUE a TOML value) to a parsed experiment document; the key must exist."""
    import tomllib

    key, eq, text = assignment.partition("=")
    key = key.strip()
    if not eq or not key:
        raise ConfigError(f"{where}: override {assignment!r}: write it as dotted.key=VALUE")
    try:
        value = tomllib.loads(f"v = {text.strip()}")["v"]
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{where}: override {key}: {text!r} is not a TOML value ({e})") from e
    from mflc.learning.experiment import RIG_TABLES

    *head, last = key.split(".")
    free = bool(head) and head[0] in (
        *RIG_TABLES,
        "map",
        "tracker",
        "filter",
    )  # the rig's tables may gain keys (the rig factory checks them)
    cur = doc
    for h in head:
        nxt = cur.get(h)
        if nxt is None and free:
            nxt = cur[h] = {}
        if not isinstance(nxt, dict):
            raise ConfigError(f"{where}: override {key}: no table {h!r} in the experiment")
        cur = nxt
    if last not in cur and not free:
        raise ConfigError(f"{where}: override {key}: no such key in the experiment")
    cur[last] = value
