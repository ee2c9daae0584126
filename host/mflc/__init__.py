"""mflc: host side of the multi-function learning control firmware/host pair.

The public API (docs/LIBRARY.md has the longer tour)::

    import mflc

    mflc.list_experiments()                           # ['d1_subject1_constructed', ...]
    design = mflc.load_experiment("d1_subject2_p8m8")  # the experiment file's design adapter
    with mflc.open_firmware("native") as fw:          # or "qemu", "/dev/ttyACM0", "socket://...", "can:..."
        print(fw.info)                                 # the handshake: protocol, schema, board, capacities
        trainer = mflc.Trainer(design, fw, max_trials=5)
        trainer.configure_firmware()
        progress = trainer.run()                       # the one training loop, through the firmware
    summary, run_dir = mflc.train("d1_subject2_p8m8", "native", trials=5)  # what `mflc train` does

The simulator's plants as Gymnasium environments are in :mod:`hil_sim.envs` (``mflc/CartPendulum-v0``...).
Every error raised derives from :class:`MflcError`. Importing this package has no side effects (no
environment variables, no matplotlib backend, no logging configuration: the library logs to the ``mflc.*``
loggers, with only the NullHandler the logging HOWTO recommends for libraries)
and imports nothing heavy: the names below load their modules on first use.
"""

from __future__ import annotations

import logging
from importlib import import_module
from typing import TYPE_CHECKING, Any

from mflc.errors import ConfigError, LinkError, LinkTimeoutError, MflcError, ProtocolError, TableError

__version__ = "0.1.0"

logging.getLogger("mflc").addHandler(logging.NullHandler())

__all__ = [
    "ConfigError",
    "FirmwareClient",
    "LinkError",
    "LinkTimeoutError",
    "MflcError",
    "ProtocolError",
    "TableError",
    "Trainer",
    "__version__",
    "list_experiments",
    "load_experiment",
    "open_firmware",
    "train",
]

_LAZY = {
    "open_firmware": ("mflc.link.client", "open_firmware"),
    "FirmwareClient": ("mflc.link.client", "FirmwareClient"),
    "Trainer": ("mflc.training", "Trainer"),
    "train": ("mflc.cli", "run_training"),
}

if TYPE_CHECKING:
    from mflc.cli import run_training as train
    from mflc.link.client import FirmwareClient, open_firmware
    from mflc.training import Trainer


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        module, attr = _LAZY[name]
        value = getattr(import_module(module), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'mflc' has no attribute {name!r}")


def list_experiments() -> list[str]:
    """Names of the seed's experiments shipped with the package (``mflc list``)."""
    from mflc.designs import EXPERIMENTS

    return sorted(p.stem for p in EXPERIMENTS.glob("*.toml"))


def load_experiment(name: str, *, seed: int | None = None, overrides: tuple[str, ...] | list[str] = ()) -> Any:
    """The design adapter of an experiment (a name from :func:`list_experiments` or a path to a TOML file);
    ``overrides`` are ``dotted.key=VALUE`` strings as ``mflc train --set``. ConfigError names a bad key."""
    from mflc import designs

    return designs.load(designs.find_experiment(name), seed=seed, overrides=overrides)
