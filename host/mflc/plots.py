"""Plots in the manner of the seed's figures: success-rate curves (fig. 2.16, 2.18, 2.21), knowledge before and
after as heat maps (fig. 2.17, 2.20, 2.22), cart movement of a successful swing-up (fig. 2.19, 2.24), success and
constraint areas (fig. 2.23); for D2 lean the final cart positions per trial (fig. 3.11) and the greedy
operations' pendulum angle and cart trajectory (fig. 3.12, 3.13). Figures are drawn with matplotlib's object API
(no pyplot), so using this module never changes the backend or state of the program around it."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np


def _subplots(*grid: int, figsize: tuple[float, float], dpi: int = 110, **kw: Any) -> tuple[Any, Any]:
    """A figure and its axes, drawn off screen with matplotlib's object API: no pyplot, no global backend, so
    importing or calling this module never changes the plotting set-up of the program that uses it."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi)
    return fig, fig.subplots(*grid, **kw)


def success_curve(summaries: Sequence[dict[str, Any]], path: Path, title: str) -> Path:
    """Success rate per window of trials, one line per run (fig. 2.16 / 2.18 / 2.21)."""
    fig, ax = _subplots(figsize=(6.4, 3.6), dpi=110)
    for s in summaries:
        w = s["success_rate_window"]
        rates = s["success_rate_per_window"]
        xs = [(i + 1) * w for i in range(len(rates))]
        ax.plot(xs, [100 * r for r in rates], marker=".", label=s.get("label", s["experiment"]))
    ax.set_xlabel("trials (episodes)")
    ax.set_ylabel(f"success rate per {summaries[0]['success_rate_window'] if summaries else ''} trials [%]")
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    return path


def knowledge_maps(q0: np.ndarray, q1: np.ndarray, n_x: int, n_w: int, dx: np.ndarray, path: Path, title: str) -> Path:
    """Knowledge before/after: for each (x, omega) cluster the greedy dx (colour) and its value (fig. 2.17)."""
    fig, axes = _subplots(1, 2, figsize=(8.4, 3.6), dpi=110, sharey=True)
    for ax, q, name in ((axes[0], q0, "initial"), (axes[1], q1, "final")):
        best = dx[np.argmax(q, axis=1)].reshape(n_x, n_w)
        im = ax.imshow(
            best.T,
            origin="lower",
            aspect="auto",
            cmap="coolwarm",
            vmin=dx.min(),
            vmax=dx.max(),
            extent=(-0.5, n_x - 0.5, -0.5, n_w - 0.5),
        )
        ax.set_title(f"{name} knowledge: greedy dx")
        ax.set_xlabel("x cluster (-1 .. 1 m)")
    axes[0].set_ylabel("omega cluster (-14 .. 14 rad/s)")
    fig.colorbar(im, ax=axes, label="dx [m]", shrink=0.9)
    fig.suptitle(title, fontsize=10)
    fig.savefig(path)
    return path


def cart_movement(
    trace: Sequence[tuple[float, float, float]], path: Path, title: str, interval: tuple[float, float] | None = None
) -> Path:
    """Cart position and pendulum angle during a successful greedy swing-up (fig. 2.19 / 2.24)."""
    fig, ax = _subplots(figsize=(6.4, 3.6), dpi=110)
    if trace:
        t = np.array([p[0] for p in trace])
        ax.plot(t, [p[1] for p in trace], label="cart x [m]")
        ax2 = ax.twinx()
        ax2.plot(t, [p[2] for p in trace], color="tab:orange", alpha=0.6, label="theta [rad]")
        ax2.set_ylabel("theta [rad]")
    if interval is not None:
        for v in interval:
            ax.axhline(v, color="red", ls="--", lw=0.8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("x [m]")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    return path


def areas(
    constraint_points: Sequence[Sequence[float]],
    capture_points: Sequence[Sequence[float]],
    path: Path,
    title: str,
    pole_length_m: float,
    cart_interval_m: tuple[float, float] | None = None,
    tip_boxes: Sequence[Sequence[float]] = (),
    learning_trials: int | None = None,
) -> Path:
    """Success area and constraint area (fig. 2.23), in the vertical plane of the rig: the pole tip where the
    swing section handed over to the inverted section (captures) and where the learned control met a constraint
    (tip areas: the tip; cart limits: the cart, on the rail line); the constraint areas drawn as given.
    Filled markers: the greedy phase (trials from ``learning_trials`` on); hollow: the learning phase."""
    from matplotlib.patches import Rectangle

    fig, ax = _subplots(figsize=(6.4, 3.8), dpi=110)
    for x0, x1, y0, y1 in tip_boxes:
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color="tab:red", alpha=0.15, lw=0))
    if cart_interval_m is not None:
        for xc in cart_interval_m:
            ax.axvline(xc, color="tab:red", alpha=0.4, lw=1.5)
    split = learning_trials if learning_trials is not None else 10**9

    def tip(x: float, th: float) -> tuple[float, float]:
        return x + pole_length_m * float(np.sin(th)), pole_length_m * float(np.cos(th))

    for phase, filled in (("learning", False), ("greedy", True)):
        pts = [tip(p[0], p[1]) for p in capture_points if (p[2] >= split) == filled]
        if pts:
            a = np.array(pts)
            ax.scatter(
                a[:, 0],
                a[:, 1],
                s=10,
                marker="o",
                label=f"capture ({phase})",
                facecolors="tab:green" if filled else "none",
                edgecolors="tab:green",
                lw=0.6,
            )
        for kind, label in ((1, "tip in a constraint area"), (0, "cart at a limit")):
            sel = [p for p in constraint_points if int(p[0]) == kind and (p[3] >= split) == filled]
            if not sel:
                continue
            a = np.array([tip(p[1], p[2]) if kind == 1 else (p[1], 0.0) for p in sel])
            ax.scatter(
                a[:, 0],
                a[:, 1],
                s=14,
                marker="x" if kind == 1 else "|",
                color="tab:red" if filled else "tab:orange",
                lw=0.8,
                label=f"{label} ({phase})",
            )
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_xlabel("horizontal position [m]")
    ax.set_ylabel("tip height above the pivot [m]")
    ax.set_ylim(
        -1.1 * pole_length_m, max(1.5 * pole_length_m, *(b[3] for b in tip_boxes)) if tip_boxes else 1.5 * pole_length_m
    )
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=6, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    return path


def table_map(table: np.ndarray, path: Path, title: str) -> Path:
    """A table as a heat map: states down, actions across (``mflc table show --png``)."""
    fig, ax = _subplots(figsize=(6.4, 4.2))
    t = np.asarray(table, dtype=float)
    if t.dtype == np.int16 or np.issubdtype(np.asarray(table).dtype, np.integer):
        t = t / 4096.0
    im = ax.imshow(t, aspect="auto", cmap="viridis", origin="lower")
    ax.set_xlabel("action index")
    ax.set_ylabel("state index")
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, label="Q")
    fig.tight_layout()
    fig.savefig(path)
    return path


def lean_final_positions(
    trials: Sequence[dict[str, Any]], targets: Sequence[float], tolerance_m: float, path: Path, title: str
) -> Path:
    """Final cart position of every trial, one panel row per target (fig. 3.11): scattered at first, then on
    the target as the knowledge improves. Greedy evaluation trials are marked."""
    n = len(targets)
    fig, axes = _subplots(n, 1, figsize=(6.4, 1.6 * n + 0.8), sharex=True, squeeze=False)
    for t, x_t in enumerate(targets):
        ax = axes[t][0]
        trs = [r for r in trials if r["target"] == t]
        base = min((r["k"] for r in trs), default=0)
        ks = [r["k"] - base for r in trs]
        xs = [r["final_x_m"] for r in trs]
        colours = ["tab:green" if r["success"] else "tab:gray" for r in trs]
        ax.scatter(ks, xs, s=4, c=colours)
        ev = [(r["k"] - base, r["final_x_m"]) for r in trs if not r["learning"]]
        if ev:
            ax.scatter(*zip(*ev, strict=True), s=18, marker="*", color="tab:red", label="greedy")
        ax.axhspan(x_t - tolerance_m, x_t + tolerance_m, color="tab:blue", alpha=0.15)
        ax.axhline(x_t, color="tab:blue", lw=0.8)
        ax.set_ylabel(f"x_T {x_t:+.1f}\nx [m]", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1][0].set_xlabel("trial")
    axes[0][0].set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    return path


def lean_traces(traces: dict[float, Sequence[Sequence[float]]], run_dir: Path, title: str) -> list[Path]:
    """The greedy operations after learning: pendulum angle (fig. 3.12, ``pendulum_angle.png``) and cart
    position (fig. 3.13, ``cart_trajectory.png``) over time, one line per target."""
    out = []
    for name, idx, ylabel, fname in (
        ("pendulum angle", 2, "theta [rad]", "pendulum_angle.png"),
        ("cart trajectory", 1, "x [m]", "cart_trajectory.png"),
    ):
        fig, ax = _subplots(figsize=(6.4, 3.6))
        for x_t, tr in sorted(traces.items()):
            if not tr:
                continue
            ax.plot([p[0] for p in tr], [p[idx] for p in tr], lw=1.0, label=f"x_T = {x_t:+.1f} m")
            if idx == 1:
                ax.axhline(x_t, color="gray", lw=0.5, ls="--")
        ax.set_xlabel("time [s]")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if ax.get_lines():
            ax.legend(fontsize=7)
        ax.set_title(f"{title}: {name}", fontsize=9)
        fig.tight_layout()
        fig.savefig(run_dir / fname)
        out.append(run_dir / fname)
    return out


# ---------------------------------------------------------------------- D3 robot (figs. 4.8-4.12)


def _field(ax: Any, m: dict[str, Any], obstacles: bool = True) -> None:
    from matplotlib.patches import Circle

    x0, x1, y0, y1 = m["bounds_m"]
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    if obstacles:
        for x, y, r in m["obstacles"]:
            ax.add_patch(Circle((x, y), r, color="0.35"))
    for i, (x, y) in enumerate(m["goals"]):
        ax.plot(x, y, marker="*", ms=12, color="gold", mec="k")
        ax.annotate(f"G{i + 1}", (x, y), textcoords="offset points", xytext=(5, 5), fontsize=8)
    sx, sy = m["start_pose"][:2]
    ax.plot(sx, sy, marker="s", color="k")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.2)


def robot_paths(
    m: dict[str, Any], paths: Sequence[Sequence[Sequence[float]]], path: Path, title: str, obstacles: bool = True
) -> Path:
    """Robot paths of training episodes on the field map (fig. 4.8 goal training, fig. 4.10 obstacle training)."""
    fig, ax = _subplots(figsize=(5.6, 5.6), dpi=110)
    _field(ax, m, obstacles)
    n = len(paths)
    for i, p in enumerate(paths):
        if len(p):
            a = np.asarray(p)
            ax.plot(a[:, 0], a[:, 1], lw=0.8, color=(0.1, 0.3 + 0.6 * i / max(1, n), 0.9 - 0.6 * i / max(1, n)))
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    return path


def robot_tour(m: dict[str, Any], tour: Sequence[Sequence[float]], path: Path, title: str) -> Path:
    """The evaluation's path through every goal, coloured by the agent the merger took each action from."""
    fig, ax = _subplots(figsize=(5.6, 5.6), dpi=110)
    _field(ax, m)
    if len(tour):
        a = np.asarray(tour)
        for k, colour, name in ((0, "tab:blue", "goal agent (K = 1)"), (1, "tab:red", "obstacle agent (K = 2)")):
            sel = a[:, 2] == k
            ax.scatter(a[sel, 0], a[sel, 1], s=3, color=colour, label=name)
        ax.legend(fontsize=8, loc="upper left")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    return path


def robot_rewards(trials: Sequence[dict[str, Any]], path: Path, title: str) -> Path:
    """Accumulated reward per agent over the episodes of each phase (figs. 4.9, 4.11, 4.12b-c)."""
    fig, axes = _subplots(1, 3, figsize=(11.0, 3.4), dpi=110)
    for ax, ph, name in zip(
        axes, ("goal", "obstacle", "eval"), ("goal training", "obstacle training", "evaluation"), strict=True
    ):
        trs = [t for t in trials if t["phase"] == ph]
        if trs:
            ax.plot(np.cumsum([t["reward_goal"] for t in trs]), label="goal agent")
            ax.plot(np.cumsum([t["reward_obstacle"] for t in trs]), label="obstacle agent")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("episode")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("accumulated reward")
    axes[0].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    return path


def robot_q_change(trials: Sequence[dict[str, Any]], path: Path, title: str) -> Path:
    """Sum of |dQ| per episode of each agent over the whole schedule (how much each knowledge still changes)."""
    fig, ax = _subplots(figsize=(6.4, 3.4), dpi=110)
    ax.semilogy([max(t["q_change_goal"], 1e-6) for t in trials], lw=0.8, label="goal agent Q1")
    ax.semilogy([max(t["q_change_obstacle"], 1e-6) for t in trials], lw=0.8, label="obstacle agent Q2")
    ax.set_xlabel("episode (goal training, obstacle training, evaluation)")
    ax.set_ylabel("sum |dQ| per episode")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    return path


def drone_paths(
    traces: Mapping[int, Sequence[Sequence[float]]],
    targets: Sequence[Sequence[float]],
    obstacles: Sequence[Sequence[float]],
    start: Sequence[float],
    bounds_m: float,
    capture_m: float,
    path: Path,
    title: str,
) -> Path:
    """The greedy paths to every target around the obstacles on one map (fig. 3.18). Axes: east (y) to the
    right, north (x) up, as a map of the NED frame; traces are (t, x, y, z, roll, pitch, yaw)."""
    from matplotlib.patches import Circle

    fig, ax = _subplots(figsize=(6.0, 6.0), dpi=110)
    for ox, oy, d in obstacles:
        ax.add_patch(Circle((oy, ox), d / 2.0, color="0.35"))
    for i, (tx, ty) in enumerate(targets):
        ax.add_patch(Circle((ty, tx), capture_m, fill=False, ls=":", color=f"C{i}"))
        ax.plot([ty], [tx], marker="*", ms=12, color=f"C{i}")
        ax.annotate(f"T{i + 1}", (ty, tx), textcoords="offset points", xytext=(6, 6), fontsize=9)
        tr = traces.get(i)
        if tr:
            ax.plot([p[2] for p in tr], [p[1] for p in tr], color=f"C{i}", lw=1.4)
    ax.plot([start[1]], [start[0]], marker="o", color="k")
    ax.set_xlim(-bounds_m, bounds_m)
    ax.set_ylim(-bounds_m, bounds_m)
    ax.set_aspect("equal")
    ax.set_xlabel("y (east) [m]")
    ax.set_ylabel("x (north) [m]")
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    return path


def drone_trace(trace: Sequence[Sequence[float]], target: Sequence[float], path: Path, title: str) -> Path:
    """Position per axis and roll, pitch, yaw over time of one greedy episode (fig. 3.19 a, b)."""
    fig, (a1, a2) = _subplots(2, 1, figsize=(6.4, 5.4), dpi=110, sharex=True)
    t = [p[0] for p in trace]
    for j, (name, goal) in enumerate((("x", target[0]), ("y", target[1]), ("z", None))):
        vals = [p[1 + j] for p in trace]
        a1.plot(t, vals, label=name, color=f"C{j}")
        if goal is not None:
            a1.axhline(goal, ls=":", color=f"C{j}")
    a1.set_ylabel("position (NED) [m]")
    a1.legend(fontsize=8)
    a1.grid(alpha=0.3)
    for j, name in enumerate(("roll", "pitch", "yaw")):
        a2.plot(t, [p[4 + j] for p in trace], label=name, color=f"C{j}")
    a2.set_ylabel("angle [rad]")
    a2.set_xlabel("time [s]")
    a2.legend(fontsize=8)
    a2.grid(alpha=0.3)
    a1.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    return path


def drone_windows(targets: Sequence[dict[str, Any]], path: Path, title: str) -> Path:
    """Successes and collisions per window of learning episodes, one line per target."""
    fig, (a1, a2) = _subplots(2, 1, figsize=(6.4, 5.0), dpi=110, sharex=True)
    for i, t in enumerate(targets):
        lw = t["learning"]
        w = lw["window"]
        xs = [(j + 1) * w for j in range(len(lw["successes"]))]
        a1.plot(xs, lw["successes"], marker=".", color=f"C{i}", label=f"T{i + 1}")
        a2.plot(
            xs, [c + r for c, r in zip(lw["collisions"], lw["out_of_range"], strict=True)], marker=".", color=f"C{i}"
        )
    a1.set_ylabel("targets reached")
    a2.set_ylabel("collisions + out of range")
    a2.set_xlabel("learning episodes")
    a1.legend(fontsize=7, ncol=3)
    for a in (a1, a2):
        a.grid(alpha=0.3)
    a1.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    return path
