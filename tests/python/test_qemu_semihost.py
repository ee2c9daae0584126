"""The QEMU test image on its semihosting link (connection ``qemu-semihost``) learns what the firmware learns
everywhere else.

``mflc_fw_semihost.elf`` is the STM32F405 image's application, core and port with the link through ARM
semihosting instead of USART1 (firmware/port/stm32f405/link_semihost.c): a faster lockstep in QEMU. A short
schedule of every design trains through it to the tables the in-process firmware learns (bit for bit, every
table's CRC), and a QEMU that dies under the link is an error, not a hang.
"""

from __future__ import annotations

import os
import shutil
import signal
import time
from pathlib import Path

import pytest

from conftest import build_dir, need, train_cli
from mflc.errors import LinkError
from mflc.link.client import open_firmware
from mflc.link.transport import open_transport

pytestmark = pytest.mark.qemu


@pytest.fixture(scope="module", autouse=True)
def _image() -> None:
    if shutil.which("qemu-system-arm") is None:
        pytest.skip("qemu-system-arm not installed")
    need(build_dir("stm32") / "mflc_fw_semihost.elf", "QEMU semihosting test image")


@pytest.mark.parametrize(
    "exp, sets",
    [
        ("d1_subject2_p8m8", ("--trials", "10")),
        ("d2_lean_rapid_position", ("--trials", "12")),
        ("d2_drone_obstacles", ("--set", "schedule.episodes_per_target=2", "--set", "schedule.settle_episodes=1")),
        (
            "d3_compound_robot",
            ("--set", "schedule.goal_episodes=6", "--set", "schedule.obstacle_episodes=6", "--set",
             "schedule.eval_tours=1"),
        ),
    ],
    ids=["d1", "d2-lean", "d2-drone", "d3"],
)
def test_every_design_learns_the_in_process_tables(tmp_path: Path, exp: str, sets: tuple[str, ...]) -> None:
    ref = train_cli(exp, "inproc", tmp_path / "inproc", *sets)
    got = train_cli(exp, "qemu-semihost", tmp_path / "semihost", *sets)
    assert got["firmware_table_crc32"] == ref["firmware_table_crc32"]
    assert got.get("firmware_tables_crc32") == ref.get("firmware_tables_crc32")
    assert got["ticks"] == ref["ticks"] > 0


def test_the_handshake_names_the_stm32_board() -> None:
    fw = open_firmware("qemu-semihost")
    try:
        info = fw.hello()  # again: the same session answers
        assert "STM32F405" in info.board.upper()  # the image's port: only its link differs
        assert fw.get_param("d1_renew_ticks") > 0  # a request and its reply
    finally:
        fw.close()


def test_a_missing_image_is_named() -> None:
    with pytest.raises(LinkError, match="no-such.elf"):
        open_transport("qemu-semihost:/nonexistent/no-such.elf")


def test_a_qemu_that_dies_is_an_error_not_a_hang() -> None:
    t = open_transport("qemu-semihost")
    try:
        t.write(b"\x00")
        os.kill(t.proc.pid, signal.SIGKILL)  # type: ignore[attr-defined]
        t0 = time.monotonic()
        with pytest.raises(LinkError, match="ended"):
            while time.monotonic() - t0 < 10:
                t.read(0.2)
    finally:
        t.close()
