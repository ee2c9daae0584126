"""The host as a library: importing it changes nothing in the process, the public API is there, the
experiments are package data."""

from __future__ import annotations

import subprocess
import sys

from conftest import ROOT


def test_import_has_no_process_wide_side_effects() -> None:
    code = """
import logging, os, sys
import gymnasium, pymavlink.mavutil  # their own import-time variables (PYGAME_HIDE_SUPPORT_PROMPT, MAVLINK_DIALECT)
before = dict(os.environ)
import mflc, mflc.cli, mflc.plots, mflc.training, hil_sim.bridge, hil_sim.mavlink_vehicle, hil_sim.envs, hil_sim.rigs
assert dict(os.environ) == before, set(os.environ.items()) ^ set(before.items())
assert "matplotlib.pyplot" not in sys.modules  # no backend chosen, no global figure state
assert not logging.getLogger().handlers  # the application configures logging, not the library
print("ok")
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


def test_import_mflc_is_light_and_the_api_loads_on_use() -> None:
    code = """
import sys
import mflc
assert not [m for m in sys.modules if m.startswith(("numpy", "mflc.link", "mflc.training"))], "heavy import"
from mflc import open_firmware, Trainer, train, FirmwareClient, MflcError
assert open_firmware.__module__ == "mflc.link.client" and Trainer.__module__ == "mflc.training.loop"
print(" ".join(mflc.list_experiments()))
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == sorted(p.stem for p in (ROOT / "experiments").glob("*.toml"))


def test_experiments_are_package_data() -> None:
    from mflc.designs import EXPERIMENTS

    assert EXPERIMENTS.parent.name == "mflc"  # inside the package, so a wheel carries them
    assert EXPERIMENTS.resolve() == (ROOT / "experiments").resolve()  # the one copy of each file
    assert (ROOT / "host" / "mflc" / "py.typed").exists() and (ROOT / "hil_sim" / "py.typed").exists()
