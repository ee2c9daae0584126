"""The pytest plugin (mflc.pytest_plugin) as another project's CI uses it: the example test outside tests/ boots
the firmware natively and in QEMU through the plugin's fixtures alone; a missing build skips, or fails with
--mflc-require."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from conftest import ROOT, build_dir, need


def _pytest(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=600)


@pytest.mark.qemu
def test_example_runs_on_native_and_qemu_through_the_plugin() -> None:
    native = need(build_dir("native") / "mflc_fw", "native firmware")
    image = need(build_dir("stm32") / "mflc_fw.elf", "STM32F405 image")
    r = _pytest(str(ROOT / "examples" / "pytest_hil"), "--mflc-firmware", "native,qemu", "--mflc-native", str(native),
                "--mflc-image", str(image), "--mflc-require", "-rA")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "PASSED examples/pytest_hil/test_my_firmware.py::test_table_decides_the_actuator_answer[native]" in r.stdout
    assert "PASSED examples/pytest_hil/test_my_firmware.py::test_table_decides_the_actuator_answer[qemu]" in r.stdout


def test_missing_build_skips_or_fails_when_required(tmp_path: Path) -> None:
    (tmp_path / "test_x.py").write_text("def test_x(mflc_firmware):\n    pass\n")
    missing = str(tmp_path / "nowhere" / "mflc_fw")
    r = _pytest("--mflc-native", missing, "-rs", cwd=tmp_path)
    assert r.returncode == 0 and "1 skipped" in r.stdout and "the native firmware not found" in r.stdout
    r = _pytest("--mflc-native", missing, "--mflc-require", cwd=tmp_path)
    assert r.returncode == 1 and "the native firmware not found" in r.stdout
    r = _pytest("--mflc-firmware", "board", cwd=tmp_path)
    assert r.returncode != 0 and "not one of native, qemu" in r.stdout + r.stderr
