"""Every seed experiment's Q-tables fit the firmware's table slots double-buffered, within the F405's SRAM; the
default image fits its 32 KiB flash budget."""

from __future__ import annotations

import importlib.util
import json
import sys


from conftest import ROOT, build_dir, need


def _load():
    spec = importlib.util.spec_from_file_location("size_report", ROOT / "tools" / "size_report.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["size_report"] = mod  # dataclasses look the module up
    spec.loader.exec_module(mod)
    return mod


def test_every_seed_experiment_fits_double_buffered() -> None:
    sr = _load()
    slot, ntab = sr.app_limits(ROOT / "firmware" / "app" / "app.h")
    rows = {r["experiment"].split(" (")[0]: r for r in sr.report(slot, ntab)}
    assert set(rows) == {"D1 swing-up", "D2 lean", "D2 drone", "D3 robot"}
    for name, r in rows.items():
        assert r["fits"], f"{name}: {r['double_buffered_bytes']} B do not fit the slots"
        assert len(r["tables"]) <= ntab
        assert r["double_buffered_bytes"] <= 2 * slot * ntab <= sr.SRAM_BYTES
    # deterministic byte counts: 2 bytes per dense entry, two slots per table
    assert rows["D1 swing-up"]["double_buffered_bytes"] == 2 * 165 * 9 * 2 == 5940
    assert rows["D2 lean"]["double_buffered_bytes"] == 2 * 2 * 41 * 6 * 2 == 1968
    assert rows["D3 robot"]["double_buffered_bytes"] == 2 * (11 * 15 + 9 * 15) * 2 == 1200
    drone = rows["D2 drone"]["tables"]
    assert all(t["kind"] == "sparse" and t["record_bytes"] == 24 for t in drone)
    assert all(t["records_per_slot"] == slot // 24 == 682 for t in drone)
    # a dense drone table could not be held at all: that is why it is sparse
    assert all(t["dense_would_need_double_buffered"] == 2 * 11 ** 4 * 11 * 2 > slot for t in drone)


def test_report_writes_json(tmp_path) -> None:
    sr = _load()
    out = tmp_path / "size.json"
    assert sr.main(["--json", str(out), "--elf", str(tmp_path / "missing.elf")]) == 0
    doc = json.loads(out.read_text())
    assert doc["benchmark"] == "size" and len(doc["results"]) == 4


def test_default_image_fits_the_f405_sram() -> None:
    """Slots, rings and stack of the default (QEMU board) image within the 128 KB that QEMU and every F405 have."""
    sr = _load()
    img = sr.image_size(need(build_dir("stm32") / "mflc_fw.elf", "STM32F405 image"))
    assert img is not None
    assert img["sram_bytes"] <= sr.SRAM_BYTES


def test_default_image_fits_32_kib_of_flash() -> None:
    """What gets programmed (.text + .rodata + .data initialisers) of the default (QEMU board) image."""
    sr = _load()
    img = sr.image_size(need(build_dir("stm32") / "mflc_fw.elf", "STM32F405 image"))
    assert img is not None
    assert img["flash_bytes"] <= sr.FLASH_BUDGET == 32768, f"{img['flash_bytes']} B of flash"
