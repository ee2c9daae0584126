"""Plots in the manner of the seed's figures: success-rate curves (fig. 2.16, 2.18, 2.21), knowledge before and
after as heat maps (fig. 2.17, 2.20, 2.22), cart movement of a successful swing-up (fig. 2.19, 2.24)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np


def _plt():  # noqa: ANN202 - matplotlib's pyplot module
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def success_curve(summaries: Sequence[dict[str, Any]], path: Path, title: str) -> Path:
    """Success rate per window of trials, one line per run (fig. 2.16 / 2.18 / 2.21)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=110)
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
    plt.close(fig)
    return path


def knowledge_maps(q0: np.ndarray, q1: np.ndarray, n_x: int, n_w: int, dx: np.ndarray, path: Path,
                   title: str) -> Path:
    """Knowledge before/after: for each (x, omega) cluster the greedy dx (colour) and its value (fig. 2.17)."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(8.4, 3.6), dpi=110, sharey=True)
    for ax, q, name in ((axes[0], q0, "initial"), (axes[1], q1, "final")):
        best = dx[np.argmax(q, axis=1)].reshape(n_x, n_w)
        im = ax.imshow(best.T, origin="lower", aspect="auto", cmap="coolwarm", vmin=dx.min(), vmax=dx.max(),
                       extent=(-0.5, n_x - 0.5, -0.5, n_w - 0.5))
        ax.set_title(f"{name} knowledge: greedy dx")
        ax.set_xlabel("x cluster (-1 .. 1 m)")
    axes[0].set_ylabel("omega cluster (-14 .. 14 rad/s)")
    fig.colorbar(im, ax=axes, label="dx [m]", shrink=0.9)
    fig.suptitle(title, fontsize=10)
    fig.savefig(path)
    plt.close(fig)
    return path


def cart_movement(trace: Sequence[tuple[float, float, float]], path: Path, title: str,
                  interval: tuple[float, float] | None = None) -> Path:
    """Cart position and pendulum angle during a successful greedy swing-up (fig. 2.19 / 2.24)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=110)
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
    plt.close(fig)
    return path
