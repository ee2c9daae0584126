"""CAN end to end: the firmware on a CAN bus (SLCAN on a pty: this kernel has no vcan), the host through
python-can's slcan interface, a capture that cantools decodes with protocol/mflc.dbc, bad frames on the bus,
a peer of another protocol version, and the same learned table over CAN as over serial."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from mflc.cli import run_training
from mflc.errors import LinkError
from mflc.link.client import FirmwareClient, open_firmware
from mflc.link.transport import CanTransport, open_transport, parse_can_conn
from mflc.protocol import messages as M
from mflc.protocol.can import CanReassembler, can_id, encode_can

from conftest import ROOT, build_dir, need

DBC = ROOT / "protocol" / "mflc.dbc"


@pytest.fixture(scope="module")
def native_fw() -> Path:
    return need(build_dir("native") / "mflc_fw", "native firmware")


def test_can_connection_strings_keep_the_channel_and_pass_every_option() -> None:
    assert parse_can_conn("can:slcan:/dev/ttyACM0?bitrate=500000&tty_baudrate=921600&node=2") == (
        "slcan", "/dev/ttyACM0", {"bitrate": 500000, "tty_baudrate": 921600, "node": 2})
    assert parse_can_conn("can:slcan:socket://127.0.0.1:5000") == ("slcan", "socket://127.0.0.1:5000", {})
    iface, chan, opts = parse_can_conn("can:pcan:PCAN_USBBUS1?fd=true&data_bitrate=2000000&f_clock_mhz=80.5")
    assert (iface, chan) == ("pcan", "PCAN_USBBUS1")
    assert opts == {"fd": True, "data_bitrate": 2000000, "f_clock_mhz": 80.5}
    for bad in ("can:slcan", "can::x", "can:slcan:", "can:slcan:x?=1"):
        with pytest.raises(LinkError):
            parse_can_conn(bad)
    # the options reach python-can's Bus (here its virtual interface)
    t = open_transport("can:virtual:mflc-opts?receive_own_messages=true&node=3")
    try:
        assert isinstance(t, CanTransport) and t.node == 3 and t.bus.receive_own_messages is True
    finally:
        t.close()
    with pytest.raises(LinkError, match="node must be 1..7"):
        open_transport("can:virtual:mflc-opts?node=9")


def test_cli_can_log_adds_the_capture_to_a_can_connection_only(tmp_path: Path) -> None:
    from mflc.cli import main as cli_main
    from mflc.cli import with_can_log

    assert with_can_log("can:slcan:/dev/ttyACM0", "run.blf") == "can:slcan:/dev/ttyACM0?log=run.blf"
    assert with_can_log("can:slcan:native?node=2", "r.asc") == "can:slcan:native?node=2&log=r.asc"
    assert cli_main(["info", "--firmware", "native", "--can-log", str(tmp_path / "x.asc")]) == 2


def _decode_capture(path: Path) -> tuple[int, int, set[bool]]:
    """(frames, undecodable frames, directions seen) of a python-can capture, decoded with cantools."""
    db = cantools.database.load_file(str(DBC))
    n = bad = 0
    dirs = set()
    for f in can.LogReader(str(path)):
        if f.is_error_frame:
            bad += 1
            continue
        n += 1
        dirs.add(bool(f.is_rx))
        try:
            db.decode_message(f.arbitration_id, bytes(f.data))
        except Exception:  # noqa: BLE001 - any failure to decode is what is counted
            bad += 1
    return n, bad, dirs


def test_training_over_can_learns_the_serial_table_and_the_capture_decodes(tmp_path: Path, native_fw: Path) -> None:
    trials = 6
    s_ser, r_ser = run_training("d1_subject2_p8m8", "native", trials=trials, out=tmp_path / "serial", progress=False,
                                quiet=True)
    cap = tmp_path / "run.asc"
    s_can, r_can = run_training("d1_subject2_p8m8", f"can:slcan:native?log={cap}", trials=trials,
                                out=tmp_path / "can", progress=False, quiet=True)
    assert s_ser["trials"] == s_can["trials"] == trials
    assert s_ser["ticks"] == s_can["ticks"] and s_ser["updates"] == s_can["updates"]
    assert np.array_equal(np.load(r_ser / "firmware_table.npy"), np.load(r_can / "firmware_table.npy"))
    with np.load(r_ser / "knowledge.npz") as a, np.load(r_can / "knowledge.npz") as b:
        assert np.array_equal(a["q"], b["q"])
        assert not np.array_equal(b["q"], b["q0"]), "nothing was learned"
    n, bad, dirs = _decode_capture(cap)
    assert n > 3 * s_can["ticks"], "the capture misses frames (3 HIL_CART frames a tick alone)"
    assert bad == 0
    assert dirs == {True, False}


def _raw(t: CanTransport, ident: int, data: bytes) -> None:
    t.bus.send(can.Message(arbitration_id=ident, data=data, is_extended_id=False))


def _settle(fw: FirmwareClient, s: float = 0.3) -> None:
    end = time.monotonic() + s
    while time.monotonic() < end:
        fw.pump(0.02)


def test_bad_frames_on_the_bus_are_dropped_counted_and_the_next_message_decodes(native_fw: Path) -> None:
    fw = open_firmware(f"can:slcan:native?binary={native_fw}")
    t = fw.t
    assert isinstance(t, CanTransport)
    try:
        assert fw.get_param("telemetry_ticks") >= 0
        before = fw.stats.bad_frames_fw
        chunk = encode_can(M.TableChunkMsg(table_id=0, offset=0, seq=1, data=bytes(range(64))), 1, transfer_id=5)
        get = encode_can(M.ParamGetMsg(param_id=1, seq=1), 1)[0]
        _raw(t, (7 << 8) | (31 << 3) | 1, b"\xc0")            # an unknown message id
        _raw(t, get[0], get[1][:3] + b"\xc0")                  # PARAM_GET with a wrong DLC
        _raw(t, *chunk[2])                                      # a continuation without its start
        _raw(t, *chunk[0]); _raw(t, *chunk[1]); _raw(t, *chunk[3])  # a segment missing
        _settle(fw)
        # each drop was reported (ERROR with msg_id 0: at most 4 notices until a good frame)
        assert fw.stats.bad_frames_fw - before == 4
        assert fw.get_param("telemetry_ticks") >= 0  # the next message decodes
        # an SLCAN line that is not a frame at all: refused by the firmware's line codec, nothing else lost
        t.bus.serialPortOrig.write(b"t1X9301020\rtoolong0123456789012345678901234567890\r")
        _raw(t, *chunk[0])                                      # a reassembly that never completes ...
        assert fw.get_param("telemetry_ticks") >= 0             # ... costs nothing else
        fw.set_param("telemetry_ticks", 1)
        _settle(fw, 1.3)  # past the firmware's reassembly expiry (APP_CAN_REASSEMBLY_MS)
        for k in range(1, 4):  # ticks (IDLE answers with a safe output) carry the telemetry
            fw.step_cart(k, 0.0, 0.0, 3.14, 0.0)
        _settle(fw, 0.1)
        tel = fw.last_telemetry
        # the firmware's CAN receive errors, in telemetry: the four above and the expired reassembly
        assert tel is not None and tel.rx_errors == 5
        # the bus's own health beside them: an SLCAN line has no controller (error active, counters 0), and the
        # two lines the line codec refused are the frames lost on the way in
        assert tel.can_state == M.CanState.ACTIVE
        assert (tel.can_tec, tel.can_rec, tel.can_bus_offs, tel.can_lost) == (0, 0, 0, 2)
        # frames for another node are not for this firmware: ignored, not errors
        _raw(t, can_id(M.ParamGetMsg.ID, M.ParamGetMsg.PRIORITY, 2), get[1])
        assert fw.get_param("telemetry_ticks") == 1
    finally:
        fw.close()


def test_a_peer_of_another_protocol_version_is_told_over_can(native_fw: Path) -> None:
    # a host of protocol v1 says HELLO over CAN: the firmware answers ERROR(VERSION) and a HELLO_ACK naming v2
    t = open_transport(f"can:slcan:native?binary={native_fw}")
    assert isinstance(t, CanTransport)
    try:
        t.send_msg(M.HelloMsg(protocol_version=1, schema_hash=0x12345678, nonce=77))
        got: list[M.Message] = []
        end = time.monotonic() + 5
        while time.monotonic() < end and not any(isinstance(m, M.HelloAckMsg) for m in got):
            got += t.recv_msgs(0.1)
        err = [m for m in got if isinstance(m, M.ErrorMsg)]
        ack = [m for m in got if isinstance(m, M.HelloAckMsg)]
        assert err and err[0].code == M.Error.VERSION and err[0].msg_id == M.HelloMsg.ID
        assert ack and ack[0].protocol_version == M.PROTOCOL_VERSION and ack[0].nonce == 77
    finally:
        t.close()


def test_the_host_names_a_firmware_of_another_version_over_can() -> None:
    # a firmware of "protocol v3" on python-can's virtual bus: the handshake fails naming both versions
    chan = f"mflc-v3-{time.monotonic_ns()}"
    peer = can.Bus(interface="virtual", channel=chan)
    stop = threading.Event()

    def firmware() -> None:
        rx = CanReassembler()
        while not stop.is_set():
            f = peer.recv(0.05)
            if f is None:
                continue
            m = rx.push(f.arbitration_id, bytes(f.data))
            if isinstance(m, M.HelloMsg):
                ack = M.HelloAckMsg(protocol_version=3, schema_hash=0xDEADBEEF, nonce=m.nonce, build_id=0, board=1,
                                    design=1, max_tables=3, table_capacity=16384, max_payload=520)
                for ident, data in encode_can(ack, 1):
                    peer.send(can.Message(arbitration_id=ident, data=data, is_extended_id=False))

    th = threading.Thread(target=firmware, daemon=True)
    th.start()
    try:
        from mflc.errors import VersionMismatchError

        with pytest.raises(VersionMismatchError, match=r"firmware v3 \(schema 0xDEADBEEF\)"):
            open_firmware(f"can:virtual:{chan}")
    finally:
        stop.set()
        th.join(2)
        peer.shutdown()


@pytest.mark.qemu
def test_training_over_can_to_the_qemu_image_learns_the_serial_table(tmp_path: Path, native_fw: Path) -> None:
    need(build_dir("stm32") / "mflc_fw_slcan.elf", "STM32F405 SLCAN image")
    trials = 1  # bench/can_chapter2.py --qemu runs more
    s_ser, r_ser = run_training("d1_subject2_p8m8", "native", trials=trials, out=tmp_path / "serial", progress=False,
                                quiet=True)
    s_q, r_q = run_training("d1_subject2_p8m8", "can:slcan:qemu", trials=trials, out=tmp_path / "qemu",
                            progress=False, quiet=True)
    assert s_ser["ticks"] == s_q["ticks"] and s_ser["updates"] == s_q["updates"]
    assert np.array_equal(np.load(r_ser / "firmware_table.npy"), np.load(r_q / "firmware_table.npy"))


def _vcan0() -> bool:
    import socket
    import subprocess

    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (AttributeError, OSError):
        return False
    return subprocess.run(["ip", "link", "show", "vcan0"], capture_output=True).returncode == 0


def test_socketcan_firmware_names_what_is_missing(native_fw: Path) -> None:
    import subprocess

    p = subprocess.run([str(native_fw), "--bus", "socketcan:mflc-no-such-if0"], capture_output=True, text=True,
                       timeout=10)
    assert p.returncode == 2
    # this kernel has no CAN sockets at all; one that has names the missing interface
    assert "PF_CAN" in p.stderr or "mflc-no-such-if0" in p.stderr, p.stderr


@pytest.mark.skipif(not _vcan0(), reason="needs a vcan0 interface (ip link add dev vcan0 type vcan; up)")
def test_native_firmware_on_socketcan(native_fw: Path) -> None:
    import subprocess

    fwp = subprocess.Popen([str(native_fw), "--bus", "socketcan:vcan0", "--can-node", "3"], stderr=subprocess.PIPE)
    try:
        time.sleep(0.3)
        fw = open_firmware("can:socketcan:vcan0?node=3")
        try:
            assert fw.info is not None and fw.info.board == "POSIX"
            fw.set_param("telemetry_ticks", 7)
            assert fw.get_param("telemetry_ticks") == 7
        finally:
            fw.close()
    finally:
        fwp.kill()
        fwp.wait(5)


def test_the_host_drops_and_counts_bad_frames_from_the_bus() -> None:
    chan = f"mflc-bad-{time.monotonic_ns()}"
    peer = can.Bus(interface="virtual", channel=chan)
    fw = FirmwareClient(open_transport(f"can:virtual:{chan}"))
    try:
        hb = encode_can(M.HeartbeatMsg(tick=5, mode=0, flags=0, seq=0), 1, transfer_id=2)
        for ident, data in [((7 << 8) | (31 << 3) | 1, b"\xc0"),  # unknown message id
                            hb[1],                               # a continuation without its start
                            (can_id(M.HeartbeatMsg.ID, M.HeartbeatMsg.PRIORITY, 2), hb[0][1]),  # another node
                            *hb]:
            peer.send(can.Message(arbitration_id=ident, data=data, is_extended_id=False))
        end = time.monotonic() + 2
        while time.monotonic() < end and fw.last_heartbeat is None:
            fw.pump(0.05)
        assert fw.last_heartbeat is not None and fw.last_heartbeat.tick == 5  # the next message decodes
        assert fw.stats.rx_errors == 2  # the frame for node 2 is not an error
    finally:
        fw.close()
        peer.shutdown()


def test_the_dbc_decodes_every_node() -> None:
    db = cantools.database.load_file(str(DBC))
    for node in range(1, 8):
        [(ident, data)] = encode_can(M.ParamGetMsg(param_id=29, seq=node), node)
        sig = db.decode_message(ident, data)
        assert sig["param_id"] == 29 and sig["seq"] == node
        assert db.get_message_by_frame_id(ident).name == f"PARAM_GET_N{node}"
