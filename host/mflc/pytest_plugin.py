"""The HIL harness as a pytest plugin: fixtures that find (or build) the firmware, start it natively or in QEMU,
and hand a test a rig (plant + bridge + firmware client). Installed with the package (entry point ``pytest11``),
so a firmware change is tested in a few lines (docs/PYTEST_PLUGIN.md)::

    def test_pushes_and_answers(mflc_rig):
        design = mflc_rig.configure("d1_subject1_random")    # the experiment's firmware parameters
        ...                                                  # mflc_rig.fw.push_table(...), mflc_rig.bridge.step()

Options: ``--mflc-firmware native|qemu|native,qemu`` (the firmware the fixtures start; with both, every test
using them runs once on each), ``--mflc-native PATH`` and ``--mflc-image ELF`` (the builds; default
``$MFLC_BUILD_NATIVE`` / ``$MFLC_BUILD_STM32``, then ``build/native-release``, ``build/native`` and
``build/stm32`` under the rootdir), ``--mflc-build CMD`` (run once, in the rootdir, when a build is missing,
e.g. ``"bash tools/build.sh"``) and ``--mflc-require`` (a missing build or QEMU fails instead of skipping).

Fixtures: ``mflc_native_binary``, ``mflc_qemu_image`` (session: paths), ``mflc_connection`` (the connection
string of the firmware under test), ``mflc_firmware`` (a handshaken :class:`~mflc.link.client.FirmwareClient`
on a freshly started firmware), ``mflc_rig`` (:class:`HilRig` on it).
"""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

__all__ = ["HilRig"]

KINDS = ("native", "qemu")


def pytest_addoption(parser: pytest.Parser) -> None:
    g = parser.getgroup("mflc", "mflc hardware-in-the-loop harness")
    g.addoption(
        "--mflc-firmware",
        default="native",
        help="firmware the mflc fixtures start: native, qemu or native,qemu (default native)",
    )
    g.addoption("--mflc-native", default=None, help="the native firmware binary (mflc_fw)")
    g.addoption("--mflc-image", default=None, help="the STM32F405 image for QEMU (mflc_fw.elf)")
    g.addoption("--mflc-build", default=None, help="command that builds the firmware when a build is missing")
    g.addoption("--mflc-require", action="store_true", help="a missing build or QEMU fails instead of skipping")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "mflc_firmware(kinds): run this test only on these firmware kinds")


def _kinds(config: pytest.Config) -> list[str]:
    kinds = [k.strip() for k in str(config.getoption("--mflc-firmware")).split(",") if k.strip()]
    bad = [k for k in kinds if k not in KINDS]
    if bad or not kinds:
        raise pytest.UsageError(f"--mflc-firmware: {', '.join(bad) or 'nothing'} is not one of {', '.join(KINDS)}")
    return kinds


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if {"mflc_connection", "mflc_firmware", "mflc_rig"} & set(metafunc.fixturenames):
        kinds = _kinds(metafunc.config)
        m = metafunc.definition.get_closest_marker("mflc_firmware")
        if m is not None:
            kinds = [k for k in kinds if k in m.args]
        metafunc.parametrize("mflc_kind", kinds, scope="session")


def _missing(config: pytest.Config, what: str) -> None:
    msg = f"{what}; give --mflc-native/--mflc-image, set MFLC_BUILD_NATIVE/MFLC_BUILD_STM32, or --mflc-build CMD"
    if config.getoption("--mflc-require"):
        pytest.fail(msg, pytrace=False)
    pytest.skip(msg)


def _find(config: pytest.Config, option: str, env: str, subdirs: Sequence[str], name: str) -> Path | None:
    given = config.getoption(option)
    if given:
        return Path(given)
    root = Path(config.rootpath)
    dirs = [Path(os.environ[env])] if os.environ.get(env) else []
    dirs += [root / "build" / d for d in subdirs]
    return next((d / name for d in dirs if (d / name).exists()), None)


_built: set[str] = set()


def _locate(config: pytest.Config, option: str, env: str, subdirs: Sequence[str], name: str, what: str) -> Path:
    path = _find(config, option, env, subdirs, name)
    cmd = config.getoption("--mflc-build")
    if (path is None or not path.exists()) and cmd and cmd not in _built:
        _built.add(cmd)
        r = subprocess.run(shlex.split(cmd), cwd=config.rootpath, capture_output=True, text=True)
        if r.returncode != 0:
            pytest.fail(f"--mflc-build {cmd!r} failed ({r.returncode}): {r.stderr[-2000:]}", pytrace=False)
        path = _find(config, option, env, subdirs, name)
    if path is None or not path.exists():
        _missing(config, f"{what} not found ({path or name})")
    assert path is not None
    return path


@pytest.fixture(scope="session")
def mflc_native_binary(pytestconfig: pytest.Config) -> Path:
    """The native firmware (the POSIX port's ``mflc_fw``)."""
    return _locate(
        pytestconfig,
        "--mflc-native",
        "MFLC_BUILD_NATIVE",
        ("native-release", "native"),
        "mflc_fw",
        "the native firmware",
    )


@pytest.fixture(scope="session")
def mflc_qemu_image(pytestconfig: pytest.Config) -> Path:
    """The STM32F405 image (``mflc_fw.elf``) and a qemu-system-arm to run it."""
    image = _locate(pytestconfig, "--mflc-image", "MFLC_BUILD_STM32", ("stm32",), "mflc_fw.elf", "the STM32F405 image")
    if shutil.which(os.environ.get("MFLC_QEMU", "qemu-system-arm")) is None:
        _missing(pytestconfig, "qemu-system-arm is not installed")
    return image


@pytest.fixture(scope="session")
def mflc_kind() -> str:
    """The firmware kind under test (parametrised from --mflc-firmware)."""
    return "native"


@pytest.fixture
def mflc_connection(request: pytest.FixtureRequest, mflc_kind: str) -> str:
    """Connection string of the firmware under test: ``native:PATH`` or ``qemu:ELF``."""
    if mflc_kind == "qemu":
        return f"qemu:{request.getfixturevalue('mflc_qemu_image')}"
    return f"native:{request.getfixturevalue('mflc_native_binary')}"


@pytest.fixture
def mflc_firmware(mflc_connection: str) -> Iterator[Any]:
    """A freshly started firmware, handshaken (:class:`mflc.link.client.FirmwareClient`); stopped afterwards."""
    from mflc.link.client import open_firmware

    fw = open_firmware(mflc_connection)
    try:
        yield fw
    finally:
        fw.close()


@dataclass
class HilRig:
    """What a HIL test drives: the firmware client, the simulated plant and the bridge between them."""

    fw: Any  #: mflc.link.client.FirmwareClient
    plant: Any  #: the rig's plant (the simulator's CartPendulum)
    bridge: Any  #: the rig (the simulator's CartBridge: bridge.step() sends a sensor frame, applies the answer)
    connection: str

    def configure(self, experiment: str, overrides: Sequence[str] = ()) -> Any:
        """Sets the firmware's parameters and tables from an experiment file (as training does, through the
        same bridge); returns the experiment's design adapter (``design.tables`` gives each table's shape and
        recognition hash for ``fw.push_table``)."""
        from mflc import designs
        from mflc.rig import rig_factory
        from mflc.training import Trainer

        design = designs.load(designs.find_experiment(experiment), overrides=overrides)
        self.bridge.close()
        self.bridge = rig_factory(design.rig_kind).open(self.fw, design.rig_spec(), seed=design.seed)
        self.plant = self.bridge.plant  # the experiment's plant, constraints and sensor model
        Trainer(design, self.fw, rig=self.bridge).configure_firmware()
        return design


@pytest.fixture
def mflc_rig(mflc_firmware: Any, mflc_connection: str) -> Iterator[HilRig]:
    """The cart-pendulum rig (plant + bridge + client) on the firmware under test: the installed ``cart`` rig
    (entry point ``mflc.rigs``; the host never imports the simulator) with the default plant."""
    from mflc.rig import rig_factory

    bridge: Any = rig_factory("cart").open(mflc_firmware, {}, seed=0)
    try:
        yield HilRig(mflc_firmware, bridge.plant, bridge, mflc_connection)
    finally:
        bridge.close()
