"""Shared fixtures: where the C builds are, and whether a missing build is a skip or a failure."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def build_dir(kind: str) -> Path:
    """build/native or build/stm32 (overridable with MFLC_BUILD_NATIVE / MFLC_BUILD_STM32)."""
    env = {"native": "MFLC_BUILD_NATIVE", "stm32": "MFLC_BUILD_STM32"}[kind]
    return Path(os.environ.get(env, ROOT / "build" / kind))


def need(path: Path, what: str) -> Path:
    """Returns path if it exists; else skips, or fails when MFLC_REQUIRE_BUILDS=1 (as in CI)."""
    if path.exists():
        return path
    msg = f"{what} not built ({path}); run tools/build.sh"
    if os.environ.get("MFLC_REQUIRE_BUILDS") == "1":
        pytest.fail(msg)
    pytest.skip(msg)


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return ROOT


def train_cli(exp: str, firmware: str, runs: Path, *sets: str, env: dict[str, str] | None = None) -> dict:
    """`mflc train EXP --firmware FIRMWARE` in a subprocess with its runs under `runs`: the run's results.json."""
    env = {**os.environ, "MFLC_RUNS": str(runs), **(env or {})}
    cmd = [sys.executable, "-m", "mflc.cli", "train", exp, "--firmware", firmware, "--no-progress", *sets]
    subprocess.run(cmd, check=True, cwd=ROOT, env=env, capture_output=True, timeout=900)
    (res,) = runs.glob(f"{exp}/*/results.json")
    return json.loads(res.read_text())
