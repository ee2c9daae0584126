"""Every error the host and the simulator raise derives from mflc.errors.MflcError and names what to do."""

from __future__ import annotations

import ast
import importlib
import math
from pathlib import Path

import pytest

from mflc.errors import ConfigError, LinkError, MflcError

from conftest import ROOT

#: raised on purpose outside the hierarchy: abstract methods and the interpreter's own control flow
ALLOWED = {"NotImplementedError", "StopIteration", "KeyboardInterrupt", "SystemExit", "AssertionError"}


def _modules() -> list[tuple[str, Path]]:
    out = []
    for base, pkg in ((ROOT / "host", "mflc"), (ROOT, "hil_sim")):
        for p in sorted((base / pkg).rglob("*.py")):
            if "experiments" in p.parts:
                continue
            rel = p.relative_to(base).with_suffix("")
            out.append((".".join(rel.parts).removesuffix(".__init__"), p))
    return out


def test_every_raised_class_derives_from_mflc_error() -> None:
    """Static: each ``raise Name(...)`` in library code (command-line ``main`` functions aside, which turn their
    own argument errors into usage messages) names a class of the hierarchy."""
    bad = []
    for name, path in _modules():
        tree = ast.parse(path.read_text())
        mod = None
        for fn in ast.walk(tree):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)) and fn.name == "main":
                for n in ast.walk(fn):
                    setattr(n, "_in_main", True)
        for node in ast.walk(tree):
            if not isinstance(node, ast.Raise) or node.exc is None or getattr(node, "_in_main", False):
                continue
            exc = node.exc.func if isinstance(node.exc, ast.Call) else node.exc
            if not isinstance(exc, ast.Name) or exc.id in ALLOWED:
                continue
            mod = mod or importlib.import_module(name)
            cls = getattr(mod, exc.id, None)
            if not isinstance(cls, type):
                continue  # a local variable holding an exception instance (re-raised)
            if not issubclass(cls, MflcError):
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno}: raise {exc.id}")
    assert not bad, "errors outside the MflcError hierarchy:\n" + "\n".join(bad)


def test_bad_inputs_say_what_is_wrong_and_what_to_do(tmp_path: Path) -> None:
    from mflc.learning.rules import quantise
    from mflc.link.client import open_firmware
    from mflc.link.firmware_proc import NativeFirmware
    from mflc.protocol import messages as M
    from mflc.training.callbacks import CheckpointCallback

    with pytest.raises(LinkError, match="use native, inproc, qemu, a device path"):
        open_firmware("bogus")
    with pytest.raises(LinkError, match="MFLC_BUILD_NATIVE"):
        NativeFirmware(binary=tmp_path / "mflc_fw")
    with pytest.raises(MflcError, match="link must be one of"):
        NativeFirmware(binary=tmp_path, link="carrier-pigeon")
    with pytest.raises(ConfigError, match="checkpoint interval"):
        CheckpointCallback(tmp_path / "c.npz", 0)
    with pytest.raises(MflcError, match="NaN"):
        quantise(math.nan, 12)
    with pytest.raises(MflcError, match="HIL_CART.theta"):
        M.HilCartMsg.from_si(0, 0.0, 0.0, math.nan, 0.0)
    assert issubclass(ConfigError, ValueError)  # bad values stay catchable as ValueError
