"""Seed sweeps on Ray: every (experiment, seed) one Ray task with its own firmware process; a robustness table.

    mflc sweep d1_subject2_p8m8 d1_subject3_case3 --seeds 1-8 [--firmware native|qemu] [--address auto|HOST:PORT]

Each task runs the CLI's ``run_training`` (handed in as ``runner``: the one training loop, the rig, a firmware process of its own:
the native process or the STM32F405 image in QEMU) in a Ray worker and returns the run's summary. Local Ray
(``ray.init`` with ``--workers`` CPUs, default all of this machine's) needs no set-up; ``--address`` joins a
running cluster (``auto``: the one ``ray start`` made on this machine; ``HOST:PORT``: its head node), whose nodes
need this package installed and the firmware built at the same path (docs/ASSUMPTIONS.md, "Sweeps").

A failed or killed task is retried (Ray's ``max_retries`` for a dead worker, ``retry_exceptions`` for an
error): lockstep runs are deterministic, so a retried task gives the identical result. Progress is one bar
over every task's trials (the tasks report to a small Ray actor at each trial's end).

The robustness table gathers the runs of each experiment: how many seeds meet each of the experiment's targets
(:data:`TARGETS`: the issue's figures for each design, as the chapter tests assert them), and the median and the
spread (min-max) of its figures. It is written as ``sweep.json`` and as a Markdown section (``sweep.md``);
``mflc report`` includes every ``sweep.json`` under the runs directory.
"""

from __future__ import annotations

import json
import os
import re
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mflc.errors import ConfigError, MflcError

__all__ = ["SweepTask", "TARGETS", "parse_seeds", "robustness", "robustness_markdown", "run_sweep", "run_task"]

#: wall-clock and machine-dependent keys of a summary: everything else of a run is deterministic
VOLATILE_KEYS = frozenset(
    {"wall_time_s", "sim_seconds_per_wall_second", "link", "faults", "firmware", "attempt", "worker", "run_dir"}
)


def parse_seeds(spec: str) -> list[int]:
    """Seeds from ``A-B`` (inclusive), ``A,B,C`` or a mix (``1-4,9``); an error names what is wrong."""
    seeds: list[int] = []
    for part in spec.split(","):
        part = part.strip()
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if not m:
            raise ConfigError(f"--seeds {spec!r}: {part!r} is not a seed (N) or a range (A-B)")
        a, b = int(m.group(1)), int(m.group(2) or m.group(1))
        if b < a:
            raise ConfigError(f"--seeds {spec!r}: range {part!r} ends before it starts")
        seeds += range(a, b + 1)
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"--seeds {spec!r}: a seed is given twice")
    return seeds


@dataclass(frozen=True)
class SweepTask:
    """One (experiment, seed) run of a sweep."""

    experiment: str
    seed: int
    firmware: str = "native"
    trials: int | None = None
    overrides: tuple[str, ...] = ()
    out: str = "runs/sweep"  # run directory root on the node that runs the task
    slug: str = "native"  # the firmware's run-directory name (mflc.cli.run_slug)
    figures: bool = False  # plot each run's figures (matplotlib: seconds per run)

    @property
    def key(self) -> str:
        return f"{self.experiment}/seed-{self.seed}"

    def run_dir(self) -> Path:
        return Path(self.out) / self.experiment / f"seed-{self.seed}" / self.slug


def run_task(
    task: SweepTask, runner: Callable[..., tuple[dict[str, Any], Path]], progress: Any = None
) -> dict[str, Any]:
    """Runs one task here (in a Ray worker, or in this process) with ``runner`` (``mflc.cli.run_training``): the
    run's summary, plus where it ran.

    ``progress``: a Ray actor handle with ``report(key, trials_done)``, told at each trial's end (optional).
    The run directory gets ``task.json`` at the start (process id, host, start time): what a person or a
    test looks at to see which worker runs which task.
    """
    import socket

    from mflc.training import Callback

    run_dir = task.run_dir()
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "task.json").write_text(
        json.dumps({"task": asdict(task), "pid": os.getpid(), "host": socket.gethostname(), "started": time.time()})
    )
    callbacks: list[Any] = []
    if progress is not None:
        # told, never waited for: a task blocked in ray.get gives its CPU back to Ray, which then starts another
        progress.start.remote(task.key)

        class _Report(Callback):
            def on_trial(self, trainer: Any, record: dict[str, Any]) -> None:
                progress.report.remote(task.key, trainer.prog.trial)

        callbacks.append(_Report())
    # a fresh start every attempt (never --resume): a retried task repeats the run from its beginning and, being
    # deterministic, gives the same result whatever the killed attempt had done
    ckpt = run_dir / "checkpoint.npz"
    if ckpt.exists():
        ckpt.unlink()
    summary, _ = runner(
        task.experiment,
        task.firmware,
        trials=task.trials,
        seed=task.seed,
        out=run_dir,
        progress=False,
        quiet=True,
        pin="auto",
        overrides=task.overrides,
        callbacks=callbacks,
        figures=task.figures,
    )
    summary["run_dir"] = str(run_dir)
    summary["worker"] = {"pid": os.getpid(), "host": socket.gethostname()}
    return summary


def deterministic_part(summary: dict[str, Any]) -> dict[str, Any]:
    """What must be identical between two runs of one task (wall-clock figures and where it ran left out)."""
    return {k: v for k, v in summary.items() if k not in VOLATILE_KEYS}


# ---------------------------------------------------------------------------------------------- targets


@dataclass(frozen=True)
class Target:
    """One pass/fail target of a design, judged on a run's summary."""

    name: str
    passes: Callable[[dict[str, Any]], bool]


def _d1_targets(_: dict[str, Any]) -> list[Target]:
    return [
        Target("greedy success >= 95%", lambda s: (s.get("success_rate_greedy") or 0.0) >= 0.95),
        Target("0 greedy constraint violations", lambda s: s.get("constraint_violations_greedy") == 0),
    ]


def _d2_lean_targets(summary: dict[str, Any]) -> list[Target]:
    out = []
    for i, t in enumerate(summary.get("targets", [])):
        seed_s = (t.get("seed_table_3_3") or {}).get("stabilise_s")

        def ok(s: dict[str, Any], i: int = i, seed_s: float | None = seed_s) -> bool:
            r = s["targets"][i]
            e, st = r.get("final_error_m"), r.get("stabilise_s")
            return e is not None and e <= 0.05 and st is not None and (seed_s is None or st <= seed_s)

        out.append(Target(f"x_T {t['x_T']:+.1f}: error <= 0.05 m, stable by the seed's time", ok))
    return out


def _goal_name(goal: Sequence[float], i: int) -> str:
    return f"T{i + 1} ({goal[0]:+g}, {goal[1]:+g})"


def _d2_drone_targets(summary: dict[str, Any]) -> list[Target]:
    """Issue 17's figure per target: the greedy evaluation reaches it and the PD holds it, with no collision and
    inside the range (the "all targets" row is then 6 of 6 with 0 collisions)."""
    out = []
    for i, t in enumerate(summary.get("targets", [])):

        def ok(s: dict[str, Any], i: int = i) -> bool:
            ts = s.get("targets", [])
            if i >= len(ts):
                return False
            r = ts[i]
            return bool(r.get("reached") and r.get("held")) and r.get("collisions") == 0 and r.get("out_of_range") == 0

        out.append(Target(f"{_goal_name(t['goal'], i)}: reached and held, no collision", ok))
    return out


def _d3_targets(_: dict[str, Any]) -> list[Target]:
    """Chapter 4's figures on the training map: the final greedy tour reaches every goal, with no collision."""
    return [
        Target(
            "final tour: every goal reached",
            lambda s: s.get("goals") is not None and s.get("goals_reached") == s.get("goals"),
        ),
        Target("final tour: 0 collisions", lambda s: s.get("collisions") == 0),
    ]


#: the targets of each design (tests/python/test_chapter2.py, test_chapter3_2.py, test_chapter3_3.py and
#: test_chapter4.py assert the same on the files' own seeds)
TARGETS: dict[str, Callable[[dict[str, Any]], list[Target]]] = {
    "D1": _d1_targets,
    "D2_LEAN": _d2_lean_targets,
    "D2_DRONE": _d2_drone_targets,
    "D3": _d3_targets,
}


def _figures(s: dict[str, Any]) -> dict[str, float | None]:
    """The figures whose medians and spreads the table shows, per design."""
    if s.get("design", "D1") == "D1":
        keys = (
            "success_rate_greedy",
            "success_rate_first_window",
            "constraint_violations_greedy",
            "episodes_to_first_success",
            "swing_up_time_greedy_median_s",
            "trials",
            "wall_time_s",
        )
        return {k: s.get(k) for k in keys}
    if s.get("design") == "D2_LEAN":
        f: dict[str, float | None] = {}
        for t in s.get("targets", []):
            f[f"x_T {t['x_T']:+.1f} error m"] = t.get("final_error_m")
            f[f"x_T {t['x_T']:+.1f} stabilise s"] = t.get("stabilise_s")
        f["wall_time_s"] = s.get("wall_time_s")
        return f
    if s.get("design") == "D2_DRONE":
        f = {
            "targets reached and held": s.get("reached"),
            "collisions": s.get("collisions"),
            "out of range": s.get("out_of_range"),
        }
        for i, t in enumerate(s.get("targets", [])):
            name = _goal_name(t["goal"], i)
            f[f"{name} time to 1 m s"] = t.get("time_s")
            f[f"{name} path m"] = t.get("path_length_m")
            f[f"{name} clearance m"] = t.get("min_obstacle_clearance_m")
        peaks = [x.get("peak_records") for x in (s.get("sparse_fill") or {}).values()]
        f["sparse peak records"] = max((v for v in peaks if v is not None), default=None)
        f["trials"] = s.get("trials")
        f["wall_time_s"] = s.get("wall_time_s")
        return f
    if s.get("design") == "D3":
        return {
            k: s.get(k)
            for k in ("goals_reached", "collisions", "path_length_m", "min_clearance_m", "trials", "wall_time_s")
        }
    return {"trials": s.get("trials"), "wall_time_s": s.get("wall_time_s")}


def _stats(values: Iterable[float | None]) -> dict[str, Any]:
    v = [float(x) for x in values if x is not None]
    if not v:
        return {"n": 0, "median": None, "min": None, "max": None, "iqr": None}
    q1, q3 = np.percentile(v, [25, 75])
    return {"n": len(v), "median": float(np.median(v)), "min": min(v), "max": max(v), "iqr": float(q3 - q1)}


def robustness(summaries: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The robustness table of a sweep: per experiment, the seeds that pass each target, and per figure its
    median and spread over the seeds."""
    by_exp: dict[str, list[dict[str, Any]]] = {}
    for s in summaries:
        by_exp.setdefault(s["experiment"], []).append(s)
    table = {}
    for exp, runs in by_exp.items():
        runs = sorted(runs, key=lambda s: s["seed"])
        design = runs[0].get("design", "D1")
        targets = TARGETS.get(design, lambda _: [])(runs[0])
        passing = {t.name: [s["seed"] for s in runs if t.passes(s)] for t in targets}
        all_pass = [s["seed"] for s in runs if all(t.passes(s) for t in targets)]
        figs = [_figures(s) for s in runs]
        table[exp] = {
            "design": design,
            "seeds": [s["seed"] for s in runs],
            "passing": passing,
            "passing_all": all_pass,
            "figures": {k: _stats(f.get(k) for f in figs) for k in figs[0]},
            "table_crc32": {str(s["seed"]): s.get("firmware_table_crc32") for s in runs},
        }
    return table


def _fmt(v: float | None) -> str:
    if v is None:
        return "n/a"
    return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"


def robustness_markdown(doc: dict[str, Any]) -> list[str]:
    """The robustness table as Markdown lines (a section of the report)."""
    lines = [
        "## Robustness over seeds",
        "",
        f"Sweep of {len(doc['tasks'])} runs (`{doc['command']}`), firmware {doc['firmware']}, "
        f"{doc['wall_time_s']:.0f} s wall on {doc['workers']} Ray workers"
        + (f" of the cluster at {doc['cluster']}" if doc.get("cluster", "local") != "local" else "")
        + (f", {doc['retries']} task(s) retried" if doc.get("retries") else "")
        + ".",
        "",
    ]
    for exp, r in doc["table"].items():
        n = len(r["seeds"])
        lines += [
            f"### {exp} (seeds {_seed_list(r['seeds'])})",
            "",
            "| target | seeds passing | which |",
            "|---|---|---|",
        ]
        for name, seeds in r["passing"].items():
            lines.append(f"| {name} | {len(seeds)} / {n} | {_seed_list(seeds) or '-'} |")
        lines.append(f"| **all targets** | **{len(r['passing_all'])} / {n}** | {_seed_list(r['passing_all']) or '-'} |")
        lines += ["", "| figure | median | min - max | IQR |", "|---|---|---|---|"]
        for k, st in r["figures"].items():
            lines.append(f"| {k} | {_fmt(st['median'])} | {_fmt(st['min'])} - {_fmt(st['max'])} | {_fmt(st['iqr'])} |")
        lines.append("")
    return lines


def _seed_list(seeds: Sequence[int]) -> str:
    """1,2,3,5 -> '1-3, 5'."""
    out, i = [], 0
    s = sorted(seeds)
    while i < len(s):
        j = i
        while j + 1 < len(s) and s[j + 1] == s[j] + 1:
            j += 1
        out.append(str(s[i]) if i == j else f"{s[i]}-{s[j]}")
        i = j + 1
    return ", ".join(out)


# ---------------------------------------------------------------------------------------------- Ray


@dataclass
class SweepResult:
    """What :func:`run_sweep` gathered."""

    summaries: list[dict[str, Any]]
    table: dict[str, Any]
    wall_time_s: float
    retries: int
    paths: dict[str, str] = field(default_factory=dict)


def _init_ray(address: str | None, workers: int | None) -> Any:
    try:
        import ray
    except ImportError as e:  # pragma: no cover - ray is in requirements.txt
        raise MflcError("mflc sweep needs Ray: pip install 'ray[default]'") from e
    if ray.is_initialized():
        return ray
    # the project's packages on sys.path of every worker (a local cluster; a remote one has the package installed)
    kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
    if address is None:
        # "local": a new Ray of its own even where /tmp/ray names a cluster (one `ray start` left, running or not)
        kw["address"] = "local"
        kw["num_cpus"] = workers or os.cpu_count() or 1
    elif workers is not None:
        raise ConfigError("--workers applies to a local Ray; a cluster's size is its own (--address)")
    else:
        kw["address"] = address
    # a loaded machine starts Ray's Python agents slowly: the raylet's default wait for them (seconds) is too short
    os.environ.setdefault("RAY_agent_register_timeout_ms", "120000")
    # Ray runs its workers 15 nice levels below the raylet by default: on a shared machine they then starve behind
    # everything else. The tasks run at this process's priority instead (an increment of 0 over the raylet, which
    # inherits ours: `nice -n 5 mflc sweep ...` is honoured)
    os.environ.setdefault("RAY_worker_niceness", "0")
    for attempt in (1, 2):
        try:
            ray.init(**kw)
            break
        except ConnectionError as e:
            raise MflcError(f"--address {address}: cannot join a Ray cluster there ({e})") from e
        except Exception as e:  # noqa: BLE001 - Ray raises a bare Exception when its node starts too slowly
            ray.shutdown()
            if attempt == 2 or address is not None or "timed out during startup" not in str(e):
                raise MflcError(f"could not start a local Ray: {e}") from e
    return ray


def run_sweep(
    experiments: Sequence[str],
    seeds: Sequence[int],
    *,
    runner: Callable[..., tuple[dict[str, Any], Path]],
    open_design: Callable[[str, int, Sequence[str]], Any],
    slug: str = "native",
    firmware: str = "native",
    trials: int | None = None,
    overrides: Sequence[str] = (),
    out: Path = Path("runs/sweep"),
    address: str | None = None,
    workers: int | None = None,
    max_retries: int = 3,
    progress: bool = True,
    on_result: Callable[[dict[str, Any]], None] | None = None,
    command: str = "",
    figures: bool = False,
) -> SweepResult:
    """Runs every (experiment, seed) as a Ray task and gathers the robustness table (written to
    ``out/sweep.json`` and ``out/sweep.md``). ``runner`` trains one run (``mflc.cli.run_training``),
    ``open_design(experiment, seed, overrides)`` checks an experiment and returns its adapter (the CLI's), ``slug``
    names the firmware's run directories."""

    if not experiments:
        raise ConfigError("mflc sweep: no experiment given")
    if not seeds:
        raise ConfigError("mflc sweep: no seed given")
    if firmware.removeprefix("faults:").split("?")[0].split(":")[0] not in ("native", "inproc", "qemu"):
        raise ConfigError(
            f"mflc sweep --firmware {firmware}: each task starts a firmware of its own, so a sweep "
            "runs on native, inproc or qemu (a board's connection string is one firmware: use mflc train)"
        )
    for exp in experiments:  # a bad file or override fails here, before any worker starts
        open_design(exp, seeds[0], overrides)
    out = Path(out).resolve()
    tasks = [
        SweepTask(e, s, firmware, trials, tuple(overrides), str(out), slug, figures) for e in experiments for s in seeds
    ]

    started_here = not _ray_running()
    ray = _init_ray(address, workers)
    try:
        return _sweep(
            ray,
            tasks,
            experiments,
            seeds,
            address=address,
            runner=runner,
            open_design=open_design,
            firmware=firmware,
            trials=trials,
            overrides=overrides,
            out=out,
            max_retries=max_retries,
            progress=progress,
            on_result=on_result,
            command=command,
        )
    finally:
        if started_here:
            ray.shutdown()


def _ray_running() -> bool:
    try:
        import ray
    except ImportError:  # pragma: no cover
        return False
    return bool(ray.is_initialized())


def _sweep(
    ray: Any,
    tasks: list[SweepTask],
    experiments: Sequence[str],
    seeds: Sequence[int],
    *,
    address: str | None,
    runner: Callable[..., Any],
    open_design: Callable[..., Any],
    firmware: str,
    trials: int | None,
    overrides: Sequence[str],
    out: Path,
    max_retries: int,
    progress: bool,
    on_result: Callable[[dict[str, Any]], None] | None,
    command: str,
) -> SweepResult:
    n_workers = int(ray.cluster_resources().get("CPU", 1))

    @ray.remote
    class Progress:
        def __init__(self) -> None:
            self.done: dict[str, int] = {}
            self.attempts: dict[str, int] = {}

        def start(self, key: str) -> None:
            """A task's attempt begins (a retry starts over from trial 0)."""
            self.attempts[key] = self.attempts.get(key, 0) + 1
            self.done[key] = 0

        def attempts_of(self) -> dict[str, int]:
            return dict(self.attempts)

        def report(self, key: str, trials_done: int) -> None:
            self.done[key] = trials_done

        def get(self) -> dict[str, int]:
            return dict(self.done)

        def retries(self) -> int:
            return sum(n - 1 for n in self.attempts.values())

    remote_task = ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=True)(run_task)
    prog = Progress.remote()  # type: ignore[attr-defined]  # @ray.remote made it an actor class; mypy skips class decorators
    t0 = time.perf_counter()
    pending = {remote_task.remote(t, runner, prog): t for t in tasks}
    total = _total_trials(tasks, open_design)
    from tqdm import tqdm

    bar = tqdm(total=total, desc=f"sweep {len(tasks)} runs", unit="trial", disable=not progress, dynamic_ncols=True)
    summaries: list[dict[str, Any]] = []
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
            done = ray.get(prog.get.remote())
            bar.n = sum(done.values())
            bar.set_postfix(runs=f"{len(summaries)}/{len(tasks)}")
            bar.refresh()
            for ref in ready:
                task = pending.pop(ref)
                try:
                    s = ray.get(ref)
                except Exception as e:
                    raise MflcError(f"sweep task {task.key} failed after {max_retries} retries: {e}") from e
                summaries.append(s)
                if on_result is not None:
                    on_result(s)
    finally:
        bar.close()
        for ref in pending:
            ray.cancel(ref, force=True)
    wall = time.perf_counter() - t0
    retries = int(ray.get(prog.retries.remote()))
    attempts = ray.get(prog.attempts_of.remote())
    for s in summaries:
        s["attempt"] = attempts.get(f"{s['experiment']}/seed-{s['seed']}", 1)
    summaries.sort(
        key=lambda s: (experiments.index(s["experiment"]) if s["experiment"] in experiments else 0, s["seed"])
    )
    table = robustness(summaries)
    res = SweepResult(summaries, table, wall, retries)
    doc = {
        "command": command or "mflc sweep " + " ".join(experiments),
        "firmware": firmware,
        "experiments": list(experiments),
        "seeds": list(seeds),
        "trials": trials,
        "overrides": list(overrides),
        "workers": n_workers,
        "cluster": address or "local",
        "wall_time_s": wall,
        "retries": retries,
        "tasks": [
            {
                "experiment": s["experiment"],
                "seed": s["seed"],
                "run_dir": s.get("run_dir"),
                "firmware_table_crc32": s.get("firmware_table_crc32"),
                "wall_time_s": s.get("wall_time_s"),
                "worker": s.get("worker"),
                "attempt": s.get("attempt"),
            }
            for s in summaries
        ],
        "table": table,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "sweep.json").write_text(json.dumps(doc, indent=2) + "\n")
    (out / "sweep.md").write_text("\n".join(robustness_markdown(doc)) + "\n")
    res.paths = {"json": str(out / "sweep.json"), "markdown": str(out / "sweep.md")}
    return res


def _total_trials(tasks: Sequence[SweepTask], open_design: Callable[..., Any]) -> int | None:
    total = 0
    for t in tasks:
        n = open_design(t.experiment, t.seed, t.overrides).total_trials()
        if n is None:
            if t.trials is None:
                return None  # a time-based schedule: the number of trials is known only at its end
            total += t.trials
        else:
            total += n if t.trials is None else min(n, t.trials)
    return total
