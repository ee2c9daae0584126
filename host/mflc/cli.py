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
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mflc.designs import EXPERIMENTS, find_experiment
from mflc.errors import ConfigError, MflcError

ROOT = Path(__file__).resolve().parents[2]
RUNS = Path(os.environ.get("MFLC_RUNS", "runs"))


def default_native() -> str:
    """The built-in rig: the release native build if present (faster), else the sanitised one."""
    for d in (os.environ.get("MFLC_BUILD_NATIVE"), ROOT / "build" / "native-release", ROOT / "build" / "native"):
        if d and (Path(d) / "mflc_fw").exists():
            return f"native:{Path(d) / 'mflc_fw'}"
    return "native"


def connection(firmware: str) -> str:
    """The connection string of a --firmware value: the built-in rig for native/sim/default, also inside a
    ``faults:`` string (a noisy line in front of it, mflc.link.faults)."""
    if firmware.startswith("faults:"):
        from mflc.link.faults import split_conn

        inner, query = split_conn(firmware)
        return f"faults:{connection(inner)}?{query}"
    return default_native() if firmware in ("native", "sim", "default") else firmware


def cmd_list(_: argparse.Namespace) -> int:
    from mflc import designs

    files = sorted(EXPERIMENTS.glob("*.toml"))
    if not files:
        raise MflcError(
            f"no experiment files in {EXPERIMENTS}: the installation is incomplete; reinstall the package "
            "(pip install mflc, or pip install -e . in a checkout)"
        )
    for p in files:
        try:
            print(f"{p.stem:28s} {designs.load(p).describe()}")
        except MflcError as e:
            print(f"{p.stem:28s} (invalid: {e})")
    return 0


def pin_cpu(spec: str | None) -> int | None:
    """Pins this process (and so the firmware process it starts, which inherits it) to one CPU.

    Lockstep is a ping-pong between two processes: on these small VMs a wake-up on the other CPU costs tens
    of microseconds, so both on one core run about 3x faster (docs/BENCHMARKS.md). spec: "auto" (default:
    $MFLC_PIN_CPU, else the CPU that was idle the longest just now, so parallel runs spread), "none", or a CPU
    number.
    """
    if spec in (None, "none") or not hasattr(os, "sched_setaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    if spec == "auto":
        env = os.environ.get("MFLC_PIN_CPU")
        cpu = int(env) if env not in (None, "") else _idlest_cpu(cpus)
    else:
        cpu = int(spec)
    try:
        os.sched_setaffinity(0, {cpu})
    except OSError as e:
        raise MflcError(f"cannot pin to CPU {cpu}: {e}") from e
    return cpu


def _idlest_cpu(cpus: list[int], window_s: float = 0.05) -> int:
    """The allowed CPU that was idle the longest over a short window (/proc/stat), so that runs started side by side
    do not share a core; the process id decides where /proc/stat cannot be read."""

    def idle() -> dict[int, int]:
        out = {}
        with open("/proc/stat") as f:
            for line in f:
                if line.startswith("cpu") and line[3].isdigit():
                    name, *vals = line.split()
                    out[int(name[3:])] = int(vals[3]) + int(vals[4])  # idle + iowait, in clock ticks
        return out

    try:
        a = idle()
        time.sleep(window_s)
        b = idle()
        return max(cpus, key=lambda c: (b.get(c, 0) - a.get(c, 0), -c))
    except (OSError, ValueError, IndexError):
        return cpus[os.getpid() % len(cpus)]


def with_can_log(firmware: str, path: str) -> str:
    """The CAN connection string with a capture to path (the transport's log= option)."""
    if not firmware.startswith("can:"):
        raise ConfigError(f"--can-log needs a CAN firmware (--firmware can:INTERFACE:CHANNEL), not {firmware!r}")
    if "log=" in firmware.partition("?")[2]:
        raise ConfigError("--can-log and a log= option in the connection string: give one")
    return f"{firmware}{'&' if '?' in firmware else '?'}log={path}"


def run_slug(firmware: str) -> str:
    """A run-directory name for a firmware connection string, one path component, readable and distinct.

    ``native`` and ``qemu`` (and any string made only of letters, digits, ``.``, ``_`` and ``-``) name their
    folder as they are; any other string (a device path such as ``/dev/ttyACM0``, ``socket://HOST:PORT``,
    ``can:socketcan:can0``, a ``faults:`` string) is reduced to those characters and followed by eight hex
    digits of its CRC-32, so that two strings that reduce alike (``can:a:b`` and ``can:a/b``) still get two
    folders: ``dev-ttyACM0-1f0e3a5c``. Never absolute, never ``.`` or ``..``, at most 72 characters.
    """
    import re
    import zlib

    slug = re.sub(r"[^A-Za-z0-9._-]+", "-", firmware).strip("-.")
    if slug == firmware and slug and len(slug) <= 72:
        return slug
    tag = f"{zlib.crc32(firmware.encode()) & 0xFFFFFFFF:08x}"
    return f"{slug[:63].rstrip('-.') or 'firmware'}-{tag}"


def _open_design(exp: str, seed: int | None, overrides: Sequence[str] = ()):  # noqa: ANN202
    """The experiment's adapter, with its rig spec checked (ConfigError before any firmware is touched)."""
    from mflc import designs
    from mflc.rig import rig_factory

    d = designs.load(find_experiment(exp), seed=seed, overrides=overrides)
    rig_factory(d.rig_kind).plant(d.rig_spec(), seed=d.seed)  # validates plant, constraints and sensors
    return d


def _open_link(firmware: str, pin: str | None):  # noqa: ANN202
    from mflc.link.client import open_firmware

    conn = connection(firmware)
    local = conn.startswith(
        (
            "native",
            "inproc",
            "qemu",
            "faults:native",
            "faults:inproc",
            "faults:qemu",
            "can:slcan:native",
            "can:slcan:qemu",
        )
    )
    old_affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    if local:
        pin_cpu(pin)  # the firmware process started next inherits the CPU
    try:
        return open_firmware(conn), old_affinity
    except BaseException:
        if old_affinity is not None:
            os.sched_setaffinity(0, old_affinity)
        raise


def write_run(design: Any, fw: Any, prog: Any, summary: dict[str, Any], run_dir: Path, figures: bool = True) -> None:
    """The run's outputs: knowledge, the tables as pushed and as read back from the firmware, trials, results,
    figures (unless ``figures`` is false)."""
    import zlib

    np.savez(run_dir / "knowledge.npz", **design.knowledge())
    crcs = {}
    for spec in design.tables:
        img = design.table_image(spec.table_id)
        suffix = "" if spec.table_id == 0 else f"_{spec.table_id}"
        np.save(run_dir / f"table_q3_12{suffix}.npy", img)
        # the firmware's own table, read back: what the board would keep running
        if spec.sparse:  # the records of the rows that differ from the default (the final push compacted them)
            from mflc.learning.rules import quantise

            dflt = int(quantise(spec.default_value, spec.frac_bits))
            n_rec = int(np.count_nonzero(np.any(img != dflt, axis=1)))
            fw_table = fw.pull_sparse_table(spec.table_id, n_rec, spec.n_states, spec.n_actions, default_value=dflt)
        else:
            fw_table = fw.pull_table(spec.table_id, spec.n_states, spec.n_actions)
        np.save(run_dir / f"firmware_table{suffix}.npy", fw_table)
        crcs[str(spec.table_id)] = int(zlib.crc32(fw_table.astype("<i2").tobytes()))
    summary["firmware_table_crc32"] = crcs["0"]
    summary["firmware_tables_crc32"] = crcs
    (run_dir / "trials.json").write_text(json.dumps(prog.trials))
    (run_dir / "results.json").write_text(json.dumps(summary, indent=2))
    if figures:
        design.figures(prog, summary, run_dir)


def run_training(
    exp: str,
    firmware: str,
    *,
    trials: int | None = None,
    seed: int | None = None,
    out: Path | None = None,
    resume: bool = False,
    checkpoint_every: int = 100,
    progress: bool = True,
    quiet: bool = False,
    pin: str | None = None,
    overrides: Sequence[str] = (),
    callbacks: Sequence[Any] = (),
    figures: bool = True,
) -> tuple[dict[str, Any], Path]:
    """Trains one experiment end to end; returns its summary and the run directory. ``callbacks`` are added to
    the loop's (a MAVLink monitor, mflc.gcs; a sweep's progress reporter, mflc.sweep); ``figures``: write the
    run's PNG figures."""
    from mflc.training import CheckpointCallback, ProgressBar, Trainer

    design = _open_design(exp, seed, overrides)
    run_dir = out or (RUNS / design.name / run_slug(firmware))
    ckpt = run_dir / "checkpoint.npz"
    fw, old_affinity = _open_link(firmware, pin)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        total = design.total_trials()
        if trials is not None:
            total = trials if total is None else min(total, trials)
        bar = ProgressBar(total, design.name, enabled=progress)
        tr = Trainer(
            design, fw, callbacks=[bar, CheckpointCallback(ckpt, checkpoint_every), *callbacks], max_trials=trials
        )
        if resume and ckpt.exists():
            tr.load(ckpt)
            bar.bar.update(tr.prog.trial)
        tr.configure_firmware()
        t0 = time.perf_counter()
        prog = tr.run()
        wall = time.perf_counter() - t0
        summary = design.summarise(prog, wall, firmware)
        summary["link"] = fw.stats.as_dict()  # what the line did (protocol v2: retries, gaps, bad frames...)
        if hasattr(tr.rig, "tracking_summary"):
            summary["tracking"] = tr.rig.tracking_summary()  # an external tracker and the host's filter
        if hasattr(fw.t, "counts"):
            summary["faults"] = dict(fw.t.counts)  # what a fault injector (faults:...) did
        write_run(design, fw, prog, summary, run_dir, figures)
        if not quiet:
            print(design.headline(summary) if hasattr(design, "headline") else _headline(design, summary, wall))
            print(f"results: {run_dir / 'results.json'}")
        return summary, run_dir
    finally:
        fw.close()
        if old_affinity is not None:
            os.sched_setaffinity(0, old_affinity)


def _headline(design: Any, summary: dict[str, Any], wall: float) -> str:
    g = summary.get("success_rate_greedy")
    return (
        f"{design.name}: {summary['trials']} trials, greedy success {'n/a' if g is None else f'{100 * g:.1f}%'}, "
        f"greedy constraint violations {summary.get('constraint_violations_greedy')}, "
        f"{summary['sim_time_s']:.0f} s simulated in {wall:.1f} s wall "
        f"({summary['sim_seconds_per_wall_second']:.0f}x real time)"
    )


def mavlink_monitor(a: argparse.Namespace) -> Any:
    """The MAVLink monitor the --mavlink options ask for (connections opened now: a bad URL fails before any
    training), or None."""
    if not a.mavlink:
        for opt in ("mavlink_sysid", "mavlink_compid", "mavlink_key", "mavlink_tlog"):
            if getattr(a, opt) is not None:
                raise MflcError(f"--{opt.replace('_', '-')} needs --mavlink URL")
        return None
    from mflc.gcs import MavlinkMonitor, signing_key

    key = signing_key(a.mavlink_key) if a.mavlink_key is not None else None
    return MavlinkMonitor(
        a.mavlink,
        sysid=a.mavlink_sysid,
        compid=a.mavlink_compid,
        key=key,
        tlog=Path(a.mavlink_tlog) if a.mavlink_tlog else None,
    )


def cmd_train(a: argparse.Namespace) -> int:
    monitor = mavlink_monitor(a)
    if monitor is not None:
        print(f"MAVLink: system {monitor.sysid} component {monitor.compid} on {', '.join(a.mavlink)}", file=sys.stderr)
    try:
        run_training(
            a.experiment,
            a.firmware,
            trials=a.trials,
            seed=a.seed,
            out=Path(a.out) if a.out else None,
            resume=a.resume,
            checkpoint_every=a.checkpoint_every,
            progress=not a.no_progress,
            pin=a.pin,
            overrides=a.set,
            callbacks=[monitor] if monitor is not None else [],
            figures=not a.no_figures,
        )
    finally:
        if monitor is not None:
            monitor.close()
    if a.report:
        from mflc.report import write_report

        print(f"report: {write_report(RUNS, Path(a.report))}")
    return 0


def cmd_sweep(a: argparse.Namespace) -> int:
    from mflc.sweep import parse_seeds, robustness_markdown, run_sweep

    seeds = parse_seeds(a.seeds)
    out = Path(a.out) if a.out else RUNS / "sweep"

    def show(s: dict[str, Any]) -> None:
        if not a.no_progress:
            return
        print(
            f"{s['experiment']} seed {s['seed']}: table CRC-32 0x{s.get('firmware_table_crc32', 0):08X}, "
            f"{s['wall_time_s']:.1f} s",
            flush=True,
        )

    res = run_sweep(
        a.experiments,
        seeds,
        runner=run_training,
        open_design=_open_design,
        slug=run_slug(a.firmware),
        firmware=a.firmware,
        trials=a.trials,
        overrides=a.set,
        out=out,
        address=a.address,
        workers=a.workers,
        max_retries=a.retries,
        progress=not a.no_progress,
        on_result=show,
        figures=a.figures,
        command=_sweep_command(a),
    )
    print("\n".join(robustness_markdown(json.loads(Path(res.paths["json"]).read_text()))))
    print(f"sweep: {res.paths['json']}, {res.paths['markdown']}")
    return 0


def _add_mavlink_options(p: argparse.ArgumentParser) -> None:
    """The --mavlink options of `mflc train` and `mflc eval` (docs/GCS.md)."""
    g = p.add_argument_group("MAVLink ground-station monitoring (docs/GCS.md)")
    g.add_argument(
        "--mavlink",
        action="append",
        default=[],
        metavar="URL",
        help="publish the run as a MAVLink 2 system on this pymavlink connection (repeatable): "
        "udpout:127.0.0.1:14550 (QGroundControl), udpin:0.0.0.0:14551, tcpin:0.0.0.0:5760, "
        "/dev/ttyUSB0",
    )
    g.add_argument("--mavlink-sysid", type=int, help="MAVLink system id (default: the lowest one free on this machine)")
    g.add_argument("--mavlink-compid", type=int, help="MAVLink component id (default 1; 191 beside a MAVLink vehicle)")
    g.add_argument(
        "--mavlink-key",
        metavar="KEY",
        help="MAVLink 2 signing: 64 hex digits, a passphrase (SHA-256, as MAVProxy's 'signing key'), or "
        "@FILE; unsigned parameter writes and commands are then refused",
    )
    g.add_argument("--mavlink-tlog", metavar="PATH", help="write a telemetry log (.tlog) of the MAVLink traffic")


def _sweep_command(a: argparse.Namespace) -> str:
    """The command line of a sweep, as the report quotes it."""
    words = ["mflc", "sweep", *a.experiments, "--seeds", a.seeds]
    for opt in ("firmware", "address", "workers", "trials"):
        v = getattr(a, opt)
        if v is not None and not (opt == "firmware" and v == "native"):
            words += [f"--{opt}", str(v)]
    for kv in a.set:
        words += ["--set", kv]
    return " ".join(words)


def cmd_eval(a: argparse.Namespace) -> int:
    from mflc.training import Trainer

    design = _open_design(a.experiment, None, a.set)
    with np.load(a.knowledge) as z:
        design.load_knowledge({k: z[k] for k in z.files})
    design = design.for_evaluation(a.trials)
    if a.map_seed is not None:
        if not hasattr(design, "use_map"):
            raise ConfigError(f"{design.name}: --map-seed needs a design on a map (D3)")
        design.use_map({"generate": {"seed": a.map_seed}})
    monitor = mavlink_monitor(a)
    if monitor is not None:
        print(f"MAVLink: system {monitor.sysid} component {monitor.compid} on {', '.join(a.mavlink)}", file=sys.stderr)
    fw, old_affinity = _open_link(a.firmware, "none" if a.realtime else "auto")
    try:
        tr = Trainer(design, fw, callbacks=[monitor] if monitor is not None else [])
        tr.configure_firmware()
        t0 = time.perf_counter()
        prog = tr.run_realtime(a.realtime, plant_clock=a.plant_clock) if a.realtime else tr.run()
        s = design.summarise(prog, time.perf_counter() - t0, a.firmware)
        if hasattr(tr.rig, "tracking_summary"):
            s["tracking"] = tr.rig.tracking_summary()
        if a.out:
            out = Path(a.out)
            out.mkdir(parents=True, exist_ok=True)
            (out / "trials.json").write_text(json.dumps(prog.trials))
            (out / "results.json").write_text(json.dumps(s, indent=2))
    finally:
        fw.close()
        if monitor is not None:
            monitor.close()
        if old_affinity is not None:
            os.sched_setaffinity(0, old_affinity)
    print(json.dumps({k: v for k, v in s.items() if k in design.eval_keys}, indent=2))
    return 0


def cmd_info(a: argparse.Namespace) -> int:
    from mflc.link.client import open_firmware

    with open_firmware(connection(a.firmware)) as fw:
        info = fw.info
        assert info is not None
        print(f"protocol v{info.protocol_version}, schema 0x{info.schema_hash:08X}, build {info.build_id:08x}")
        print(
            f"board {info.board}, design {info.design}, {info.max_tables} tables of {info.table_capacity} B, "
            f"max payload {info.max_payload} B"
        )
        for t in range(info.max_tables):
            try:
                st = fw.table_status(t)
                print(f"table {t}: state {st.state}, active version {st.active_version}, crc 0x{st.active_crc32:08X}")
            except MflcError as e:
                print(f"table {t}: {e}")
    return 0


def _load_table(path: str, table: int = 0) -> np.ndarray:
    p = Path(path)
    if p.suffix == ".npz":
        from mflc.learning.rules import quantise

        with np.load(p) as z:
            name = "q" if "q" in z.files else sorted(k for k in z.files if not k.endswith("0"))[table]
            return quantise(z[name], 12)
    return np.load(p)


def cmd_table(a: argparse.Namespace) -> int:
    if a.action == "show":
        t = _load_table(a.file, a.table)
        np.set_printoptions(linewidth=160, threshold=100000)
        print(f"{a.file}: shape {t.shape}, dtype {t.dtype}")
        print((t.astype(float) / 4096).round(3) if t.dtype == np.int16 else np.asarray(t).round(3))
        if a.png:
            from mflc import plots

            plots.table_map(t, Path(a.png), a.file)
            print(f"heat map: {a.png}")
        return 0
    design = _open_design(a.experiment, None)
    spec = next((t for t in design.tables if t.table_id == a.table), None)
    if spec is None:
        raise MflcError(f"{design.name} has no table {a.table} (tables: {[t.table_id for t in design.tables]})")
    fw, old_affinity = _open_link(a.firmware, "none")
    try:
        if a.action == "push":
            params = design.firmware_params(None)
            fw.set_param("design", params.pop("design"))
            fw.set_params(params)
            t = _load_table(a.file, a.table)
            if t.shape != (spec.n_states, spec.n_actions):
                raise MflcError(
                    f"{a.file}: shape {t.shape}, table {a.table} of {design.name} is {spec.n_states} x {spec.n_actions}"
                )
            st = fw.push_table(a.table, t, version=a.version, disc_hash=spec.disc_hash, frac_bits=spec.frac_bits)
            print(f"pushed {t.shape} to table {a.table}: state {M_state(st.state)}")
        else:
            st = fw.table_status(a.table)
            t = fw.pull_table(a.table, spec.n_states, spec.n_actions)
            np.save(a.file, t)
            print(f"pulled table {a.table} (version {st.active_version}) to {a.file}")
    finally:
        fw.close()
        if old_affinity is not None:
            os.sched_setaffinity(0, old_affinity)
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
    ap.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=0,
        help="log what the library does (-v: connections and configuration, -vv: retries, trials)",
    )
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("list", help="list the experiments").set_defaults(func=cmd_list)

    t = sub.add_parser("train", help="train an experiment through the firmware")
    t.add_argument("experiment")
    t.add_argument(
        "--firmware", default="native", help="native (default, simulated rig) | inproc | qemu | connection string"
    )
    t.add_argument("--trials", type=int, help="stop after this many trials (default: the seed's schedule)")
    t.add_argument("--seed", type=int)
    t.add_argument("--out", help="run directory (default runs/<experiment>/<firmware>)")
    t.add_argument("--resume", action="store_true", help="continue from the run directory's checkpoint")
    t.add_argument("--checkpoint-every", type=int, default=100, help="trials between checkpoints")
    t.add_argument("--no-progress", action="store_true")
    t.add_argument(
        "--no-figures",
        action="store_true",
        help="write no PNG figures (results, trials and tables only; sweeps over seeds)",
    )
    t.add_argument("--report", help="also write the Markdown report to this path")
    t.add_argument("--pin", default="auto", help="CPU for the trainer and a local firmware: auto | none | N")
    t.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a key of the experiment file (TOML value), e.g. schedule.trials_per_target=20",
    )
    _add_mavlink_options(t)
    t.set_defaults(func=cmd_train)

    sw = sub.add_parser("sweep", help="train experiments over many seeds on Ray: the robustness table")
    sw.add_argument("experiments", nargs="+", metavar="EXP")
    sw.add_argument("--seeds", required=True, help="seeds: A-B (inclusive), A,B,C or a mix (1-4,9)")
    sw.add_argument("--firmware", default="native", help="native (default) | qemu: each task starts its own")
    sw.add_argument(
        "--address",
        help="a running Ray cluster: auto (started with 'ray start' here) | HOST:PORT "
        "(default: a local Ray started for this sweep)",
    )
    sw.add_argument("--workers", type=int, help="local Ray: parallel tasks (default: the number of CPUs)")
    sw.add_argument("--trials", type=int, help="stop each run after this many trials (default: the schedule)")
    sw.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a key of every experiment"
    )
    sw.add_argument("--retries", type=int, default=3, help="attempts after a failed or killed task (default 3)")
    sw.add_argument("--out", help="sweep directory (default runs/sweep): run directories, sweep.json, sweep.md")
    sw.add_argument("--no-progress", action="store_true", help="no progress bar; a line per finished run instead")
    sw.add_argument("--figures", action="store_true", help="also plot each run's figures (seconds per run)")
    sw.set_defaults(func=cmd_sweep)

    e = sub.add_parser("eval", help="evaluate a saved knowledge greedily")
    e.add_argument("experiment")
    e.add_argument("--knowledge", required=True)
    e.add_argument(
        "--trials",
        type=int,
        default=100,
        help="greedy trials (per target where the design has targets; D3: tours of the goals, the last without learning)",
    )
    e.add_argument(
        "--realtime",
        type=float,
        metavar="SECONDS",
        help="run each trial in real time for SECONDS: the firmware free-runs at 100 Hz on its own clock",
    )
    e.add_argument(
        "--plant-clock",
        choices=("firmware", "wall"),
        default="firmware",
        help="with --realtime, what advances the plant: one 10 ms period per control tick the firmware runs "
        "(default: the plant's time is the board's, as with a crystal) or per 10 ms of wall-clock time",
    )
    e.add_argument("--out", help="also write results.json and trials.json into this directory")
    e.add_argument("--firmware", default="native")
    e.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a key of the experiment")
    e.add_argument(
        "--map-seed",
        type=int,
        metavar="N",
        help="D3: evaluate on the map generated from seed N (hil_sim.maps) instead of the file's map",
    )
    _add_mavlink_options(e)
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

    for p in (t, e, i, tb):
        p.add_argument(
            "--can-log",
            metavar="FILE",
            help="a CAN firmware (--firmware can:...): capture every frame "
            "with python-can's logger (.asc, .blf, .log, .csv, .trc); cantools reads it with protocol/mflc.dbc",
        )

    a = ap.parse_args(argv)
    if a.verbose:
        import logging

        logging.basicConfig(
            level=logging.INFO if a.verbose == 1 else logging.DEBUG, format="%(asctime)s %(name)s: %(message)s"
        )
    try:
        if getattr(a, "can_log", None):
            a.firmware = with_can_log(a.firmware, a.can_log)
        return a.func(a)
    except MflcError as ex:
        print(f"mflc: error: {ex}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mflc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
