"""Experiment files are refused before any trial, with an error that names the key or the design.

Every file in experiments/ loads; a missing, unknown or out-of-range key, a bad plant or sensor key, an override
of a key that does not exist, and a firmware that does not run the experiment's design are each refused with a
ConfigError naming what is wrong (and, for the CLI, exit code 2 and no traceback).
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from conftest import ROOT
from mflc import designs
from mflc.cli import main as cli_main
from mflc.errors import ConfigError
from mflc.link.client import FirmwareClient
from mflc.protocol import messages as M
from mflc.protocol.framing import Deframer, encode_frame
from mflc.rig import rig_factory

FILES = sorted((ROOT / "experiments").glob("*.toml"))
D2 = ROOT / "experiments" / "d2_lean_rapid_position.toml"
D1 = ROOT / "experiments" / "d1_subject2_p4m4.toml"


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.stem)
def test_every_experiment_file_loads_and_its_rig_builds(path: Path) -> None:
    d = designs.load(path)
    assert d.name == path.stem
    assert d.tables and all(t.n_states > 0 and t.n_actions > 0 for t in d.tables)
    rig_factory(d.rig_kind).plant(d.rig_spec(), seed=d.seed)
    assert "design" in d.firmware_params(None)


def _write(tmp_path: Path, src: Path, edit) -> Path:  # noqa: ANN001
    doc = tomllib.loads(src.read_text())
    edit(doc)

    def dump(d: dict, prefix: str = "") -> list[str]:
        out, tables = [], []
        for k, v in d.items():
            if isinstance(v, dict):
                tables.append((k, v))
            else:
                out.append(f"{k} = {_toml(v)}")
        for k, v in tables:
            out += ["", f"[{prefix}{k}]"] + dump(v, f"{prefix}{k}.")
        return out

    p = tmp_path / src.name
    p.write_text("\n".join(dump(doc)) + "\n")
    return p


def _toml(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml(e) for e in v) + "]"
    return repr(v)


@pytest.mark.parametrize("src, key", [(D2, "learning.alpha"), (D2, "schedule.targets_m"), (D1, "rewards.r"),
                                      (D1, "decision.epsilon")])
def test_a_missing_key_is_named(tmp_path: Path, src: Path, key: str) -> None:
    table, name = key.split(".")
    p = _write(tmp_path, src, lambda d: d[table].pop(name))
    with pytest.raises(ConfigError, match=f"{key}: missing"):
        designs.load(p)


@pytest.mark.parametrize("src", [D1, D2])
def test_an_unknown_key_is_named(tmp_path: Path, src: Path) -> None:
    p = _write(tmp_path, src, lambda d: d["learning"].__setitem__("alhpa", 0.5))
    with pytest.raises(ConfigError, match="learning.alhpa: unknown key"):
        designs.load(p)


@pytest.mark.parametrize("src, key, value, msg", [
    (D2, "learning.alpha", 1.5, "must be in"), (D2, "decision.epsilon", -0.1, "must be in"),
    (D2, "schedule.targets_m", [0.5, 3.0], "target 3.0 m is outside the track guard"), (D2, "rewards.time_weight", 2.0, "must be in"),
    (D2, "control.hold.mode", "coast", "must be one of"), (D1, "learning.gamma", 1.0, "must be in"),
])
def test_an_out_of_range_value_is_named(tmp_path: Path, src: Path, key: str, value: object, msg: str) -> None:
    table, *rest = key.split(".")

    def edit(d: dict) -> None:
        cur = d[table]
        for r in rest[:-1]:
            cur = cur[r]
        cur[rest[-1]] = value

    p = _write(tmp_path, src, edit)
    with pytest.raises(ConfigError, match=f"{key}: {msg}"):
        designs.load(p)


def test_a_bad_plant_or_sensor_key_is_refused_before_the_firmware_is_opened(tmp_path: Path) -> None:
    p = _write(tmp_path, D2, lambda d: d["plant"].__setitem__("track_limit", 2.0))
    with pytest.raises(ConfigError, match="track_limit"):
        d = designs.load(p)
        rig_factory(d.rig_kind).plant(d.rig_spec(), seed=1)
    p = _write(tmp_path, D2, lambda d: d.setdefault("sensors", {}).__setitem__("noise", 0.1))
    d = designs.load(p)
    from hil_sim.rigs import CART

    with pytest.raises(ConfigError, match="rig.sensors: unknown key.*noise"):
        CART.open(None, d.rig_spec(), seed=1)  # type: ignore[arg-type]  # refused before the link is used


def test_overrides_must_name_existing_keys() -> None:
    assert designs.load(D2, overrides=["schedule.trials_per_target=7"]).cfg.trials_per_target == 7
    with pytest.raises(ConfigError, match="no such key"):
        designs.load(D2, overrides=["schedule.trials=7"])
    with pytest.raises(ConfigError, match="not a TOML value"):
        designs.load(D2, overrides=["schedule.trials_per_target=seven"])


def test_cli_names_the_key_and_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = _write(tmp_path, D2, lambda d: d["learning"].pop("gamma"))
    assert cli_main(["train", str(p), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "learning.gamma: missing" in err and "Traceback" not in err


class _NoLeanFirmware:
    """A firmware that answers the handshake-free requests of configure_firmware and refuses design D2_LEAN
    (PARAM_SET design=2) with ACK(RANGE) for that request's sequence id, as a build without that design does."""

    is_message_based = False

    def __init__(self) -> None:
        self.rx = bytearray()
        self.d = Deframer()

    def write(self, data: bytes) -> None:
        for m in self.d.feed(data):
            if isinstance(m, M.ModeMsg):
                self.rx += encode_frame(M.HeartbeatMsg(tick=0, mode=m.mode, flags=0, seq=m.seq))
            elif isinstance(m, M.ParamSetMsg):
                if m.param_id == M.PARAMS["design"].id and m.value == int(M.Design.D2_LEAN):
                    self.rx += encode_frame(M.AckMsg(seq=m.seq, msg_id=M.ParamSetMsg.ID, code=int(M.Error.RANGE),
                                                     detail=2))
                else:
                    self.rx += encode_frame(M.ParamValueMsg(param_id=m.param_id, type=0, value=m.value, min=0, max=0,
                                                            seq=m.seq))

    def read(self, timeout: float) -> bytes:
        data, self.rx = bytes(self.rx), bytearray()
        return data

    def close(self) -> None:
        pass


def test_a_firmware_without_the_design_is_refused_by_name() -> None:
    from hil_sim.rigs import CART
    from mflc.training import Trainer

    fw = FirmwareClient(_NoLeanFirmware())  # type: ignore[arg-type]
    d = designs.load(D2)
    tr = Trainer(d, fw, rig=CART.open(fw, d.rig_spec(), seed=1))
    with pytest.raises(ConfigError, match="does not run design D2_LEAN"):
        tr.configure_firmware()

