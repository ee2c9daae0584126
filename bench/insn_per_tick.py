"""Cortex-M4 instructions per lockstep control tick, per design, counted exactly in QEMU with a TCG plugin.

Method (docs/BENCHMARKS.md): the image runs in qemu-system-arm -M netduinoplus2 WITHOUT -icount (so the
guest's SysTick follows the host clock: 100 interrupts per wall second, not tens of thousands as with
icount sleep=off) with tools/qemu_insn_plugin.c loaded; the plugin counts every executed instruction per
translation block and writes the counts at exit. Two runs with identical set-up and N_A resp. N_B lockstep
ticks give the instructions of N_B - N_A ticks as the difference, including everything the firmware does
for them: USART RX interrupts, ring copy, deframing, CRC, decode, dispatch, the control tick, encoding,
CRC, COBS and the polled transmission, the HEARTBEAT every 20 ticks and its reply, EXPERIENCE records,
TELEMETRY. WFI sleep executes no instruction. The instructions of the SysTick interrupts that fall into
the run (SysTick_Handler, app_timer_tick) are subtracted; the main-loop pass each one causes stays in
(about 60 instructions per interrupt, fewer than 5 per tick).

Workloads (WORKLOADS): each design with its default parameters and pseudo-random sensor frames, and every
EXPERIENCE record answered by a Q_UPDATE sent with the next sensor frame, as the trainer does. D1: the bench
table, swing-section inputs that cross the bottom on almost every tick, so a knowledge renewal (decision +
EXPERIENCE record + Q update) comes as often as the parameters allow: "D1_SWINGUP" with the seed
experiments' limits (experiments/d1_*.toml: at the earliest 0.2 s after the last renewal, d1_renew_ticks =
20 | 150 << 16), "D1_STRESS" with a renewal at the latest every 3rd tick (d1_renew_ticks = 1 | 3 << 16,
about 10x what any experiment produces; no target, it shows the cost per record).
"""

from __future__ import annotations

import argparse
import bisect
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common as C  # noqa: E402

# workload name -> (design, D1 renewal limits (lo, hi) in ticks, target instructions per tick or None)
WORKLOADS = {
    "D1_SWINGUP": ("D1_SWINGUP", (20, 150), 2000),
    "D2_LEAN": ("D2_LEAN", (20, 150), 2000),
    "D2_DRONE": ("D2_DRONE", (20, 150), 2000),
    "D3_ROBOT": ("D3_ROBOT", (20, 150), 2000),
    "D1_STRESS": ("D1_SWINGUP", (1, 3), None),
}
TARGET = 2000  # issue 15: every design in QEMU, with Q updates in the workload
# what only the 100 Hz timer runs: subtracted exactly (SysTick_Handler is the port's naked entry)
TIMER_ONLY = ("SysTick_Handler", "systick_isr", "app_timer_tick")


def symbols(elf: Path) -> tuple[list[int], list[tuple[int, int, str]]]:
    out = subprocess.run(["arm-none-eabi-nm", "-S", "-n", "--defined-only", str(elf)], capture_output=True,
                         text=True, check=True).stdout
    syms = []
    for line in out.splitlines():
        parts = line.split()
        if len(parts) == 4 and parts[2].lower() == "t":
            addr, size = int(parts[0], 16) & ~1, int(parts[1], 16)
            syms.append((addr, addr + size, parts[3]))
    syms.sort()
    return [s[0] for s in syms], syms


def read_counts(path: Path) -> dict[int, int]:
    per_addr: dict[int, int] = defaultdict(int)
    with path.open() as f:
        next(f)
        for line in f:
            parts = line.split()
            c = int(parts[0])
            for a in parts[1:]:
                per_addr[int(a, 16)] += c
    return per_addr


def by_function(per_addr: dict[int, int], starts, syms) -> dict[str, int]:
    out: dict[str, int] = defaultdict(int)
    for a, c in per_addr.items():
        i = bisect.bisect_right(starts, a) - 1
        name = syms[i][2] if i >= 0 and a < syms[i][1] else f"?{a:x}"
        out[name] += c
    return out


def qemu_run(workload: str, n_ticks: int, idle_s: float, out: Path, stats: dict | None = None,
             image: Path | None = None) -> str | None:
    """One QEMU session with the counting plugin: set-up, n_ticks lockstep ticks, idle_s seconds idle."""
    design, renew, _ = WORKLOADS[workload]
    fw = C.open_session("qemu", icount=None, extra_args=("-plugin", f"{C.PLUGIN},outfile={out}"), image=image)
    try:
        why = C.try_design(fw, design, renew=renew)
        if why:
            return why
        frames = C.sensor_frames(design, n_ticks)
        C.run_ticks(fw, frames, getattr(C.M, C.SENSOR[design][1]), stats=stats, design=design)
        if idle_s:
            time.sleep(idle_s)
        fw.heartbeat(0)
        fw.wait_for(C.M.HeartbeatMsg, what="HEARTBEAT", keep=False)
    finally:
        C.stop_qemu(fw)
    return None


def measure(workload: str, n_a: int, n_b: int, tmp: Path, starts, syms, image: Path | None = None) -> dict:
    files = {k: tmp / f"{workload}_{k}.txt" for k in ("a", "b")}
    sa: dict = {}
    sb: dict = {}
    why = qemu_run(workload, n_a, 0.0, files["a"], sa, image)
    if why:
        return {"skipped": why}
    qemu_run(workload, n_b, 0.0, files["b"], sb, image)
    counts = {k: read_counts(files[k]) for k in ("a", "b")}
    f = {k: by_function(v, starts, syms) for k, v in counts.items()}
    tot = {k: sum(v.values()) for k, v in f.items()}
    entry = next(s[0] for s in syms if s[2] == "SysTick_Handler")
    irq = {k: v.get(entry, 0) for k, v in counts.items()}  # interrupts taken = executions of its entry
    # what only the 100 Hz timer runs (its handler and app_timer_tick) is subtracted exactly; the main-loop
    # pass each SysTick interrupt causes (about 60 instructions, ~1 per 20 ticks here) stays in
    # (by base name: with LTO GCC may clone a function as name.constprop.0 or name.part.0)
    timer = sum(c * (1 if k == "b" else -1) for k in ("a", "b")
                for name, c in f[k].items() if name.split(".")[0] in TIMER_ONLY)
    raw = tot["b"] - tot["a"]
    per_tick = (raw - timer) / (n_b - n_a)
    wake = timer / max(1, irq["b"] - irq["a"])
    funcs = {name: (f["b"].get(name, 0) - f["a"].get(name, 0)) / (n_b - n_a) for name in set(f["a"]) | set(f["b"])}
    top = sorted(((v, k) for k, v in funcs.items() if v > 0.5), reverse=True)
    dec = (sb.get("decisions", 0) - sa.get("decisions", 0)) / (n_b - n_a)
    exp = (sb.get("experience", 0) - sa.get("experience", 0)) / (n_b - n_a)
    qup = (sb.get("q_updates", 0) - sa.get("q_updates", 0)) / (n_b - n_a)
    # The board's DMA path cannot run in QEMU (no DMA, no idle-line flag): estimated from this count by taking
    # out what it does not run (the receive interrupt and the WFI loop per byte, the interrupt transmission per
    # byte) and adding what it runs instead (an idle-line interrupt per received burst, ~15 instructions; a
    # DMA start and a transfer-complete interrupt per write, ~50). Frames per tick: the sensor frame, the Q
    # updates and the heartbeat every 20 in; the actuator frame, the records, heartbeat and telemetry out.
    byte_path = sum(v for n, v in funcs.items() if n.split(".")[0] in ("link_usart_isr", "rx_slow", "tx_pump", "port_idle"))
    frames_in, writes_out = 1.0 + qup + 0.05, 1.0 + exp + 0.05 + 0.01
    dma = per_tick - byte_path + 15 * frames_in + 50 * writes_out
    return {"per_tick": per_tick, "dma_estimate": dma, "decisions_per_tick": dec, "experience_per_tick": exp,
            "q_updates_per_tick": qup,
            "raw_per_tick": raw / (n_b - n_a), "systick_irqs": irq["b"] - irq["a"],
            "wake_cost": wake, "top": [(k, round(v, 1)) for v, k in top[:25]]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--na", type=int, default=200)
    ap.add_argument("--nb", type=int, default=1200)
    ap.add_argument("--workloads", "--designs", nargs="*", default=list(WORKLOADS), choices=list(WORKLOADS))
    ap.add_argument("--image", type=Path, default=C.STM32_ELF, help="the image to count (default the QEMU board's)")
    ap.add_argument("--label", default="", help="tag stored with the figures (e.g. before/after)")
    args = ap.parse_args(argv)
    if not C.PLUGIN.exists():
        print(f"insn_per_tick: {C.PLUGIN} not built (tools/build.sh builds it)")
        return 0
    starts, syms = symbols(args.image)
    results, notes = [], []
    with tempfile.TemporaryDirectory(prefix="mflc-insn-") as td:
        for d in args.workloads:
            try:
                m = measure(d, args.na, args.nb, Path(td), starts, syms, args.image)
            except Exception as e:  # e.g. QEMU did not start in time on a loaded machine: note it, go on
                m = {"skipped": f"run failed: {type(e).__name__}: {e}"}
            if "skipped" in m:
                notes.append(f"{d}: skipped ({m['skipped']})")
                print(f"  {d}: skipped ({m['skipped']})")
                continue
            design, renew, target = WORKLOADS[d]
            results.append(C.result(f"{d} instructions per lockstep tick (incl. protocol)", round(m["per_tick"], 1),
                                    "instructions", "qemu", workload=d, design=design, d1_renew_ticks=list(renew),
                                    target=target, label=args.label, image=str(args.image.name),
                                    uncorrected=round(m["raw_per_tick"], 1), systick_irqs=m["systick_irqs"],
                                    systick_timer_insns_per_irq=round(m["wake_cost"], 1), ticks=args.nb - args.na,
                                    decisions_per_tick=round(m["decisions_per_tick"], 3),
                                    experience_per_tick=round(m["experience_per_tick"], 3),
                                    q_updates_per_tick=round(m["q_updates_per_tick"], 3),
                                    board_dma_path_estimate=round(m["dma_estimate"]),
                                    per_function=m["top"]))
            print(f"  {d}: {m['per_tick']:.1f} instructions/tick (board DMA path, estimated: {m['dma_estimate']:.0f}; "
                  f"uncorrected {m['raw_per_tick']:.1f}, "
                  f"{m['systick_irqs']} SysTick irqs; {m['decisions_per_tick']:.2f} decisions, "
                  f"{m['experience_per_tick']:.2f} EXPERIENCE records, {m['q_updates_per_tick']:.2f} Q updates per tick)")
            for name, v in m["top"][:14]:
                print(f"      {v:8.1f}  {name}")
    p = C.write_result("insn_per_tick", results, notes)
    print(f"wrote {p.relative_to(C.ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
