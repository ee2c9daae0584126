"""Run directories from connection strings, and a training run over a real device path (a pty).

``mflc train EXP --firmware CONN`` writes ``runs/EXP/<slug of CONN>``: the slug must be one relative path
component for every string (a device path joined onto the runs folder used to *be* the device path), and two
strings must never share a folder (two boards trained side by side).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mflc.cli import run_slug

from conftest import build_dir, need

CONNS = [
    "native", "qemu", "/dev/ttyACM0", "/dev/ttyACM1", "/dev/pts/3", "COM3", "socket://127.0.0.1:5760",
    "socket://127.0.0.1:5761", "rfc2217://host:7000", "can:socketcan:can0", "can:socketcan/can0",
    "can:slcan:/dev/ttyACM0?node=2", "can:slcan:/dev/ttyACM0?node=3", "serial:/dev/ttyUSB0?baud=921600",
    "pty:/dev/pts/7", "faults:native?seed=1&corrupt=0.01", "faults:native?seed=2&corrupt=0.01", "loop://",
    ".", "..", "/", "", "a" * 200, "a" * 201, "native:" + "/x" * 100, "dev-ttyACM0", "x/../../etc",
]


def test_every_connection_string_gives_one_distinct_relative_component(tmp_path: Path) -> None:
    slugs = [run_slug(c) for c in CONNS]
    assert len(set(slugs)) == len(CONNS), "two connection strings share a run folder"
    for conn, slug in zip(CONNS, slugs):
        assert slug and slug not in (".", "..") and "/" not in slug and "\\" not in slug, (conn, slug)
        assert len(slug) <= 72, (conn, slug)
        d = tmp_path / "exp" / slug
        assert d.parent == tmp_path / "exp"
        d.mkdir(parents=True)  # a valid directory name here
    assert run_slug("native") == "native" and run_slug("qemu") == "qemu"  # the built-in rigs keep their names
    assert run_slug("/dev/ttyACM0").startswith("dev-ttyACM0-")  # readable


@pytest.mark.native
def test_training_over_a_pty_device_path(tmp_path: Path) -> None:
    """``mflc train d1_subject2_p8m8 --firmware /dev/pts/N`` against a native firmware serving that pty (the
    route of a real board): the run directory is created under the runs folder and holds the results."""
    from mflc.link.firmware_proc import NativeFirmware

    binary = need(build_dir("native") / "mflc_fw", "native firmware")
    runs = tmp_path / "runs"
    with NativeFirmware(binary, link="pty", connect=False) as fw:
        assert fw.url is not None and fw.url.startswith("/dev/")
        env = {**os.environ, "MFLC_RUNS": str(runs)}
        r = subprocess.run([sys.executable, "-m", "mflc.cli", "train", "d1_subject2_p8m8", "--firmware", fw.url,
                            "--trials", "3", "--no-progress", "--pin", "none"],
                           cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        assert Path(fw.url).is_char_device()  # still the device: nothing was created at its path
    run_dir = runs / "d1_subject2_p8m8" / run_slug(fw.url)
    res = json.loads((run_dir / "results.json").read_text())
    assert res["trials"] == 3
    assert (run_dir / "knowledge.npz").exists() and (run_dir / "firmware_table.npy").exists()
    assert str(run_dir / "results.json") in r.stdout
