"""mflc: the command line of the host — train, evaluate, tables, firmware info, report.

    mflc list                                   experiments of the seed (experiments/*.toml)
    mflc train d1_subject2_p4m4 [--firmware native|qemu|CONN] [--trials N] [--resume]
    mflc eval d1_subject2_p4m4 --knowledge runs/.../knowledge.npz
    mflc info --firmware qemu                   handshake: versions, board, capacities
    mflc table push|pull|show ...               move and inspect tables
    mflc report                                 Markdown report of the runs next to the seed's figures

The default firmware is the built-in simulated rig: the native firmware process (build/native-release or
build/native) in lockstep with the simulated plant. ``--firmware qemu`` runs the STM32F405 image in QEMU;
any other value is a connection string (a serial device, socket://..., can:...) of a real board.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from mflc.errors import MflcError

ROOT = Path(__file__).resolve().parents[2]
EXPERIMENTS = ROOT / "experiments"
RUNS = Path(os.environ.get("MFLC_RUNS", "runs"))


def resolve_experiment(name: str) -> Path:
    p = Path(name)
    for cand in (p, EXPERIMENTS / name, EXPERIMENTS / f"{name}.toml"):
        if cand.is_file():
            return cand
    known = ", ".join(sorted(x.stem for x in EXPERIMENTS.glob("*.toml")))
    raise MflcError(f"no experiment {name!r}; known: {known}")


def default_native() -> str:
    """The built-in rig: the release native build if present (faster), else the sanitised one."""
    for d in (os.environ.get("MFLC_BUILD_NATIVE"), ROOT / "build" / "native-release", ROOT / "build" / "native"):
        if d and (Path(d) / "mflc_fw").exists():
            return f"native:{Path(d) / 'mflc_fw'}"
    return "native"


def connection(firmware: str) -> str:
    return default_native() if firmware in ("native", "sim", "default") else firmware


def _progress(total: int | None, desc: str, enabled: bool):  # noqa: ANN202
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="trial", disable=not enabled, dynamic_ncols=True, leave=True)


def cmd_list(_: argparse.Namespace) -> int:
    from mflc.learning.experiment import load_d1

    for p in sorted(EXPERIMENTS.glob("*.toml")):
        try:
            cfg = load_d1(p)
            n = (f"{cfg.episodes_learning}+{cfg.episodes_eval} episodes" if cfg.mode == "episodes"
                 else f"{cfg.total_time_s:g} s continuous")
            print(f"{p.stem:28s} D1 subject {cfg.subject}  {n}")
        except MflcError as e:
            print(f"{p.stem:28s} (not a D1 experiment: {e})")
    return 0


def pin_cpu(spec: str | None) -> int | None:
    """Pins this process (and so the firmware process it starts, which inherits it) to one CPU.

    Lockstep is a ping-pong between two processes: on these small VMs a wake-up on the other CPU costs tens
    of microseconds, so both on one core run about 3x faster (docs/BENCHMARKS.md). spec: "auto" (default:
    $MFLC_PIN_CPU, else a CPU chosen by process id so parallel runs spread), "none", or a CPU number.
    """
    if spec in (None, "none") or not hasattr(os, "sched_setaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    if spec == "auto":
        env = os.environ.get("MFLC_PIN_CPU")
        cpu = int(env) if env not in (None, "") else cpus[os.getpid() % len(cpus)]
    else:
        cpu = int(spec)
    try:
        os.sched_setaffinity(0, {cpu})
    except OSError as e:
        raise MflcError(f"cannot pin to CPU {cpu}: {e}") from e
    return cpu


def run_training(exp: str, firmware: str, *, trials: int | None = None, seed: int | None = None,
                 out: Path | None = None, resume: bool = False, checkpoint_every: int = 100,
                 progress: bool = True, quiet: bool = False, pin: str | None = None) -> tuple[dict[str, Any], Path]:
    """Trains one experiment end to end; returns its summary and the run directory."""
    from mflc.learning.experiment import load_d1
    from mflc.link.client import open_firmware
    from mflc.trainer import D1Trainer, summarise

    cfg = load_d1(resolve_experiment(exp))
    run_dir = out or (RUNS / cfg.name / (firmware.split(":")[0] if ":" in firmware else firmware))
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt = run_dir / "checkpoint.npz"
    conn = connection(firmware)
    local = conn.startswith(("native", "qemu"))
    old_affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    if local:
        pin_cpu(pin)  # the firmware process started next inherits the CPU
    try:
        fw = open_firmware(conn)
    except BaseException:
        if old_affinity is not None:
            os.sched_setaffinity(0, old_affinity)
        raise
    try:
        total = cfg.episodes_learning + cfg.episodes_eval if cfg.mode == "episodes" else None
        if trials is not None:
            total = trials if total is None else min(total, trials)
        bar = _progress(total, cfg.name, progress)
        state = {"succ": 0, "n": 0}

        def on_trial(tr: Any, prog: Any) -> None:
            state["n"] += 1
            state["succ"] += int(tr.success)
            bar.update(1)
            bar.set_postfix(policy=tr.policy, success=f"{100 * state['succ'] / state['n']:.0f}%",
                            sim=f"{prog.sim_time_s:.0f}s")

        tr = D1Trainer(cfg, fw, seed=seed, checkpoint=ckpt, checkpoint_every=checkpoint_every, on_trial=on_trial,
                       max_trials=trials)
        if resume and ckpt.exists():
            tr.load(ckpt)
            bar.update(tr.prog.trial)
        tr.configure_firmware()
        t0 = time.perf_counter()
        prog = tr.run()
        wall = time.perf_counter() - t0
        bar.close()
        summary = summarise(cfg, prog, wall, firmware)
        np.savez(run_dir / "knowledge.npz", q=tr.q, q0=tr.q0)
        from mflc.learning.rules import quantise

        np.save(run_dir / "table_q3_12.npy", quantise(tr.q, 12))
        # the firmware's own table, read back: what the board would keep running
        fw_table = fw.pull_table(0, tr.rec.n_states, tr.rec.n_actions)
        np.save(run_dir / "firmware_table.npy", fw_table)
        summary["firmware_table_crc32"] = int(__import__("zlib").crc32(fw_table.astype("<i2").tobytes()))
        (run_dir / "trials.json").write_text(json.dumps(prog.trials))
        (run_dir / "results.json").write_text(json.dumps(summary, indent=2))
        _plots(cfg, tr, summary, run_dir)
        if not quiet:
            g = summary["success_rate_greedy"]
            print(f"{cfg.name}: {summary['trials']} trials, greedy success "
                  f"{'n/a' if g is None else f'{100 * g:.1f}%'}, greedy constraint violations "
                  f"{summary['constraint_violations_greedy']}, {summary['sim_time_s']:.0f} s simulated in "
                  f"{wall:.1f} s wall ({summary['sim_seconds_per_wall_second']:.0f}x real time)")
            print(f"results: {run_dir / 'results.json'}")
        return summary, run_dir
    finally:
        fw.close()
        if old_affinity is not None:
            os.sched_setaffinity(0, old_affinity)


def _plots(cfg: Any, tr: Any, summary: dict[str, Any], run_dir: Path) -> None:
    from mflc import plots

    plots.success_curve([summary], run_dir / "success_rate.png", f"{cfg.name}: success rate")
    plots.knowledge_maps(tr.q0, tr.q, tr.rec.n_x, tr.rec.n_w, tr.rec.dx, run_dir / "knowledge.png",
                         f"{cfg.name}: knowledge before / after")
    plots.cart_movement(tr.cart_trace, run_dir / "cart_movement.png", f"{cfg.name}: successful greedy swing-up",
                        cfg.cart_interval_m)
    first_greedy = next((t["k"] for t in tr.prog.trials if t["policy"] == cfg.eval_policy), None)
    (run_dir / "areas.json").write_text(json.dumps({"constraint_points": tr.prog.constraint_points,
                                                    "capture_points": tr.prog.capture_points,
                                                    "first_greedy_trial": first_greedy}))
    plots.areas(tr.prog.constraint_points, tr.prog.capture_points, run_dir / "areas.png",
                f"{cfg.name}: success and constraint areas", cfg.pole_length_m, cfg.cart_interval_m,
                cfg.tip_boxes, first_greedy)


def cmd_train(a: argparse.Namespace) -> int:
    run_training(a.experiment, a.firmware, trials=a.trials, seed=a.seed, out=Path(a.out) if a.out else None,
                 resume=a.resume, checkpoint_every=a.checkpoint_every, progress=not a.no_progress, pin=a.pin)
    if a.report:
        from mflc.report import write_report

        print(f"report: {write_report(RUNS, Path(a.report))}")
    return 0


def cmd_eval(a: argparse.Namespace) -> int:
    from dataclasses import replace

    from mflc.learning.experiment import load_d1
    from mflc.link.client import open_firmware
    from mflc.trainer import D1Trainer, summarise

    cfg = load_d1(resolve_experiment(a.experiment))
    n = a.trials
    if cfg.mode == "episodes":
        cfg = replace(cfg, episodes_learning=0, episodes_eval=n, eval_learning=False)
    else:
        cfg = replace(cfg, learning_trials=0, learning_time_s=0.0, eval_learning=False)
    with np.load(a.knowledge) as z:
        q = z["q"]
    fw = open_firmware(connection(a.firmware))
    try:
        tr = D1Trainer(cfg, fw, max_trials=n)
        tr.q = q.copy()
        tr.q0 = q.copy()
        tr.configure_firmware()
        t0 = time.perf_counter()
        prog = tr.run()
        s = summarise(cfg, prog, time.perf_counter() - t0, a.firmware)
    finally:
        fw.close()
    print(json.dumps({k: s[k] for k in ("trials", "success_rate_greedy", "constraint_violations_greedy",
                                        "swing_up_time_greedy_median_s", "reasons")}, indent=2))
    return 0


def cmd_info(a: argparse.Namespace) -> int:
    from mflc.link.client import open_firmware

    with open_firmware(connection(a.firmware)) as fw:
        info = fw.info
        assert info is not None
        print(f"protocol v{info.protocol_version}, schema 0x{info.schema_hash:08X}, build {info.build_id:08x}")
        print(f"board {info.board}, design {info.design}, {info.max_tables} tables of {info.table_capacity} B, "
              f"max payload {info.max_payload} B")
        for t in range(info.max_tables):
            try:
                st = fw.table_status(t)
                print(f"table {t}: state {st.state}, active version {st.active_version}, crc 0x{st.active_crc32:08X}")
            except MflcError as e:
                print(f"table {t}: {e}")
    return 0


def _load_table(path: str) -> np.ndarray:
    p = Path(path)
    if p.suffix == ".npz":
        with np.load(p) as z:
            from mflc.learning.rules import quantise

            return quantise(z["q"], 12)
    return np.load(p)


def cmd_table(a: argparse.Namespace) -> int:
    from mflc.link.client import open_firmware

    if a.action == "show":
        t = _load_table(a.file)
        np.set_printoptions(linewidth=160, threshold=100000)
        print(f"{a.file}: shape {t.shape}, dtype {t.dtype}")
        if t.dtype == np.int16:
            print((t.astype(float) / 4096).round(3))
        else:
            print(np.asarray(t).round(3))
        if a.png:
            from mflc import plots

            n_x, n_w = 11, 15
            dx = np.linspace(-0.2, 0.2, t.shape[1])
            plots.knowledge_maps(t, t, n_x, n_w, dx, Path(a.png), a.file)
            print(f"heat map: {a.png}")
        return 0
    with open_firmware(connection(a.firmware)) as fw:
        if a.action == "push":
            from mflc.learning.experiment import load_d1
            from mflc.learning.d1_params import firmware_params
            from mflc.trainer import disc_hash_d1

            cfg = load_d1(resolve_experiment(a.experiment))
            fw.set_params(firmware_params(cfg))
            t = _load_table(a.file)
            st = fw.push_table(a.table, t, version=a.version, disc_hash=disc_hash_d1(cfg))
            print(f"pushed {t.shape} to table {a.table}: state {M_state(st.state)}")
        else:
            st = fw.table_status(a.table)
            from mflc.learning.experiment import load_d1
            from mflc.trainer import Recognition

            cfg = load_d1(resolve_experiment(a.experiment))
            rec = Recognition(cfg)
            t = fw.pull_table(a.table, rec.n_states, rec.n_actions)
            np.save(a.file, t)
            print(f"pulled table {a.table} (version {st.active_version}) to {a.file}")
    return 0


def M_state(v: int) -> str:
    from mflc.protocol.messages import TableState

    return TableState(v).name


def cmd_report(a: argparse.Namespace) -> int:
    from mflc.report import write_report

    print(f"report: {write_report(Path(a.runs), Path(a.out))}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="mflc", description="multi-function learning control: host CLI")
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("list", help="list the experiments").set_defaults(func=cmd_list)

    t = sub.add_parser("train", help="train an experiment through the firmware")
    t.add_argument("experiment")
    t.add_argument("--firmware", default="native", help="native (default, simulated rig) | qemu | connection string")
    t.add_argument("--trials", type=int, help="stop after this many trials (default: the seed's schedule)")
    t.add_argument("--seed", type=int)
    t.add_argument("--out", help="run directory (default runs/<experiment>/<firmware>)")
    t.add_argument("--resume", action="store_true", help="continue from the run directory's checkpoint")
    t.add_argument("--checkpoint-every", type=int, default=100, help="trials between checkpoints")
    t.add_argument("--no-progress", action="store_true")
    t.add_argument("--report", help="also write the Markdown report to this path")
    t.add_argument("--pin", default="auto", help="CPU for the trainer and a local firmware: auto | none | N")
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("eval", help="evaluate a saved knowledge greedily")
    e.add_argument("experiment")
    e.add_argument("--knowledge", required=True)
    e.add_argument("--trials", type=int, default=100)
    e.add_argument("--firmware", default="native")
    e.set_defaults(func=cmd_eval)

    i = sub.add_parser("info", help="handshake with a firmware and print what it is")
    i.add_argument("--firmware", default="native")
    i.set_defaults(func=cmd_info)

    tb = sub.add_parser("table", help="push, pull or show a table")
    tb.add_argument("action", choices=("push", "pull", "show"))
    tb.add_argument("file", help=".npy int16 table or .npz knowledge")
    tb.add_argument("--experiment", default="d1_subject2_p4m4", help="experiment whose parameters/axes apply")
    tb.add_argument("--firmware", default="native")
    tb.add_argument("--table", type=int, default=0)
    tb.add_argument("--version", type=int, default=1)
    tb.add_argument("--png", help="show: also write a heat map")
    tb.set_defaults(func=cmd_table)

    r = sub.add_parser("report", help="write the Markdown report of the runs")
    r.add_argument("--runs", default=str(RUNS))
    r.add_argument("--out", default=str(RUNS / "REPORT.md"))
    r.set_defaults(func=cmd_report)

    a = ap.parse_args(argv)
    try:
        return a.func(a)
    except MflcError as ex:
        print(f"mflc: error: {ex}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mflc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
