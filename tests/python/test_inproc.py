"""The firmware application inside the host process (connection "inproc", firmware/port/inproc): the same bits as
the native firmware process, with no process switch per lockstep tick.

Checked: the handshake names the POSIX board; short schedules of D1 (chapter 2) and D2 lean (chapter 3.2) learn
the native process's tables and trial records bit for bit; the full chapter-2 P8M8 schedule learns the table whose
CRC test_chapter2 records; two instances in one process are independent; a missing library is a clear error.
"""

from __future__ import annotations

import json
import zlib
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT
from mflc.errors import LinkError
from mflc.link.client import FirmwareClient, open_firmware
from mflc.link.inproc import InprocTransport, default_library
from test_chapter2 import TABLE_CRC32

LIB = default_library()
NATIVE = ROOT / "build" / "native-release" / "mflc_fw"

pytestmark = pytest.mark.skipif(not LIB.exists() or not NATIVE.exists(),
                                reason="native release build with the in-process library missing: tools/build.sh")


def _train(exp: str, firmware: str, out: Path, **kw) -> dict:
    from mflc.cli import run_training

    s, _ = run_training(exp, firmware, out=out, progress=False, quiet=True, pin="none", figures=False, **kw)
    return s


def test_handshake_names_the_posix_board() -> None:
    with open_firmware("inproc") as fw:
        assert fw.info is not None and fw.info.board == "POSIX" and fw.info.protocol_version >= 2


@pytest.mark.parametrize("exp,trials", [("d1_subject2_p8m8", 25), ("d2_lean_rapid_position", 8)])
def test_inproc_learns_what_the_native_process_learns(tmp_path: Path, exp: str, trials: int) -> None:
    a = _train(exp, f"native:{NATIVE}", tmp_path / "native", trials=trials, seed=3)
    b = _train(exp, "inproc", tmp_path / "inproc", trials=trials, seed=3)
    assert a["trials"] == b["trials"] == trials and a["updates"] == b["updates"] > 0
    assert a["firmware_tables_crc32"] == b["firmware_tables_crc32"]
    assert (tmp_path / "native" / "trials.json").read_text() == (tmp_path / "inproc" / "trials.json").read_text()
    with np.load(tmp_path / "native" / "knowledge.npz") as x, np.load(tmp_path / "inproc" / "knowledge.npz") as y:
        assert sorted(x.files) == sorted(y.files)
        for k in x.files:
            assert np.array_equal(x[k], y[k]), k


def test_full_p8m8_schedule_learns_the_recorded_table(tmp_path: Path) -> None:
    s = _train("d1_subject2_p8m8", "inproc", tmp_path / "run")
    table = np.load(tmp_path / "run" / "firmware_table.npy")
    assert zlib.crc32(table.astype("<i2").tobytes()) == s["firmware_table_crc32"] == TABLE_CRC32["d1_subject2_p8m8"]
    assert json.loads((tmp_path / "run" / "results.json").read_text())["trials"] == s["trials"] > 200


def test_two_instances_in_one_process_are_independent() -> None:
    a, b = FirmwareClient(InprocTransport()), FirmwareClient(InprocTransport())
    try:
        a.hello()
        b.hello()
        a.set_param("failsafe_ticks", 77)
        assert a.get_param("failsafe_ticks") == 77
        assert b.get_param("failsafe_ticks") != 77
    finally:
        a.close()
        b.close()


def test_missing_library_is_named(tmp_path: Path) -> None:
    with pytest.raises(LinkError, match="not built"):
        InprocTransport(tmp_path / "libnothing.so")
