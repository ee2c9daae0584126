"""D1 (seed chapter 2) float reference runs: learn, evaluate and report success rates per experiment file.

Usage:
    python tools/d1_research.py experiments/d1_subject1_constructed.toml [more.toml ...] [--plant fast|hil]
                                [--max-trials N] [--seed N | --seeds A-B] [--json out.json] [--plot out.png]

``--plant hil`` (default) runs the project's plant, hil_sim.plants.cart_pendulum.CartPendulum (constraints are
detected by mflc.learning.d1 from the experiment file, not by the plant). ``--plant fast`` is the stand-in written
before the plant existed: a lean pure-float copy of the same equations (eq. 2.7-2.8, motor force
k_v V - k_e xdot, RK4 with 2 substeps) reading its constants from CartPendulumParams; it is ~3x faster.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "host"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mflc.learning import d1  # noqa: E402
from mflc.learning.experiment import load_d1  # noqa: E402

# Table 2.3 fall-back values, used only when hil_sim's plant is not importable.
_TABLE_2_3 = dict(cart_mass_kg=3.117, pole_length_m=0.4, pole_mass_kg=0.08, pole_inertia_kgm2=0.0012,
                  pivot_to_cog_m=0.2, gravity_mps2=9.81, pole_friction_c=2.5e-4, cart_friction_d=2.0,
                  motor_force_per_volt=9.0, motor_backemf_n_per_mps=16.5, voltage_limit_v=24.0, dt_s=0.01)


def plant_params(overrides: dict[str, Any]) -> dict[str, float]:
    """Plant constants: hil_sim CartPendulumParams defaults (or Table 2.3 fall-back) with the file's overrides."""
    try:
        from dataclasses import asdict

        from hil_sim.plants.cart_pendulum import CartPendulumParams

        base = asdict(CartPendulumParams())
    except ImportError:
        base = dict(_TABLE_2_3)
    base.update(overrides)
    return base


class FastCartPendulum:
    """Stand-in plant: eq. 2.7-2.8 with the motor model, pure floats, RK4 with ``substeps`` per 10 ms."""

    def __init__(self, params: dict[str, float], substeps: int = 2) -> None:
        p = params
        self.M = p["cart_mass_kg"] + p["pole_mass_kg"]
        self.mL = p["pole_mass_kg"] * p["pivot_to_cog_m"]
        self.J = p["pole_inertia_kgm2"] + p["pole_mass_kg"] * p["pivot_to_cog_m"] ** 2
        self.g = p["gravity_mps2"]
        self.c = p["pole_friction_c"]
        self.d = p["cart_friction_d"]
        self.kv = p["motor_force_per_volt"]
        self.ke = p["motor_backemf_n_per_mps"]
        self.vlim = p["voltage_limit_v"]
        self.dt = p["dt_s"]
        self.n = substeps
        self.s = (0.0, 0.0, math.pi, 0.0)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        st = (options or {}).get("state", [0.0, 0.0, math.pi, 0.0])
        self.s = tuple(float(v) for v in st)
        return self._obs(), {}

    def _obs(self):
        x, xd, th, w = self.s
        th = math.remainder(th, 2.0 * math.pi)
        return (x, xd, th, w)

    def _f(self, xd: float, th: float, w: float, v: float):
        mL, J, M = self.mL, self.J, self.M
        sn, cs = math.sin(th), math.cos(th)
        u = self.kv * v - self.ke * xd
        a12 = mL * cs
        r1 = u + mL * w * w * sn - self.d * xd
        r2 = mL * self.g * sn - self.c * w
        det = M * J - a12 * a12
        return (J * r1 - a12 * r2) / det, (M * r2 - a12 * r1) / det

    def step(self, action: float):
        v = min(max(float(action), -self.vlim), self.vlim)
        x, xd, th, w = self.s
        h = self.dt / self.n
        f = self._f
        for _ in range(self.n):
            a1, b1 = f(xd, th, w, v)
            xd2, w2 = xd + 0.5 * h * a1, w + 0.5 * h * b1
            a2, b2 = f(xd2, th + 0.5 * h * w, w2, v)
            xd3, w3 = xd + 0.5 * h * a2, w + 0.5 * h * b2
            a3, b3 = f(xd3, th + 0.5 * h * w2, w3, v)
            xd4, w4 = xd + h * a3, w + h * b3
            a4, b4 = f(xd4, th + h * w3, w4, v)
            x += h / 6.0 * (xd + 2 * xd2 + 2 * xd3 + xd4)
            th += h / 6.0 * (w + 2 * w2 + 2 * w3 + w4)
            xd += h / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
            w += h / 6.0 * (b1 + 2 * b2 + 2 * b3 + b4)
        if th > math.pi or th < -math.pi:
            th = math.remainder(th, 2.0 * math.pi)
        self.s = (x, xd, th, w)
        return self.s, 0.0, False, False, None


def make_plant(cfg: d1.D1Config, kind: str):
    """The plant for a run: "fast" stand-in or the "hil" hil_sim CartPendulum (no constraints: d1 detects them)."""
    params = plant_params(cfg.plant_overrides)
    if kind == "fast":
        return FastCartPendulum(params)
    from dataclasses import fields

    from hil_sim.plants.cart_pendulum import CartPendulum, CartPendulumParams

    names = {f.name for f in fields(CartPendulumParams)}
    pp = CartPendulumParams(**{k: v for k, v in params.items() if k in names} | {"track_limit_m": math.inf})
    return CartPendulum(pp)


def summarise(cfg: d1.D1Config, res: d1.RunSummary) -> dict[str, Any]:
    """Figures of one run: success rates per phase, violations, speed."""
    lp, ep = cfg.learning_policy, cfg.eval_policy
    out: dict[str, Any] = {
        "name": cfg.name,
        "trials": len(res.trials),
        "learning_trials": res.count(lp),
        "eval_trials": res.count(ep),
        "success_learning": res.rate(lp),
        "success_learning_first100": res.rate(lp, first=100),
        "success_learning_last100": res.rate(lp, last=100),
        "success_eval": res.rate(ep),
        "violations_learning": res.violations(lp),
        "violations_eval": res.violations(ep),
        "init_violations_learning": res.init_violations_of(lp),
        "init_violations_eval": res.init_violations_of(ep),
        "init_failures": res.init_failures,
        "sim_time_s": round(res.sim_time_s, 1),
        "wall_s": round(res.wall_s, 2),
        "steps_per_s": round(res.steps / res.wall_s),
        "trials_per_s": round(len(res.trials) / res.wall_s, 1),
        "reasons_eval": {},
        "success_eval_after10": float(np.mean([r.success for r in res._of(ep)[10:]]
                                              or [np.nan])),
        "violations_eval_after10": sum(r.violations + r.init_violations
                                       for r in res._of(ep)[10:]),
        "mean_eval_duration_s": float(np.mean([r.duration_s for r in res._of(ep)] or [np.nan])),
    }
    for r in res._of(ep):
        out["reasons_eval"][r.reason] = out["reasons_eval"].get(r.reason, 0) + 1
    return out


def moving_rate(res: d1.RunSummary, window: int) -> np.ndarray:
    """Success rate over a moving window of trials (fig. 2.16 / 2.18 / 2.21 style)."""
    s = np.array([r.success for r in res.trials], dtype=float)
    if len(s) == 0:
        return s
    k = np.ones(min(window, len(s))) / min(window, len(s))
    return np.convolve(s, k, mode="valid")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="+")
    ap.add_argument("--plant", choices=["fast", "hil"], default="hil")
    ap.add_argument("--max-trials", type=int, default=None)
    ap.add_argument("--seed", type=int, default=None, help="override the file's seed")
    ap.add_argument("--seeds", default=None, metavar="A-B",
                    help="run every file with each seed A..B and print a robustness summary per file: greedy "
                         "success >= 95%% with 0 greedy violations counts as a pass")
    ap.add_argument("--json", default=None)
    ap.add_argument("--plot", default=None)
    args = ap.parse_args(argv)
    results = []
    runs = []
    if args.seeds is not None:
        a, _, b = args.seeds.partition("-")
        seeds: list[int | None] = list(range(int(a), int(b or a) + 1))
    else:
        seeds = [args.seed]
    for f in args.files:
        per_file = []
        for seed in seeds:
            cfg = load_d1(f)
            if seed is not None:
                cfg.seed = seed
            plant = make_plant(cfg, args.plant)
            res = d1.run_experiment(cfg, plant, max_trials=args.max_trials)
            s = summarise(cfg, res)
            s["plant"] = args.plant
            s["seed"] = cfg.seed
            results.append(s)
            per_file.append(s)
            runs.append((cfg, res))
            print(json.dumps(s) if args.seeds is None else
                  f"{cfg.name} seed {cfg.seed:3d}: greedy {s['success_eval']:.3f} of {s['eval_trials']}, "
                  f"violations {s['violations_eval']}, init violations {s['init_violations_eval']}")
            sys.stdout.flush()
        if args.seeds is not None:
            ok = sum(1 for s in per_file if s["success_eval"] >= 0.95 and s["violations_eval"] == 0)
            print(f"SUMMARY {per_file[0]['name']} seeds {args.seeds}: pass {ok}/{len(per_file)}, greedy success "
                  f"min {min(s['success_eval'] for s in per_file):.3f} mean "
                  f"{np.mean([s['success_eval'] for s in per_file]):.3f}, violations "
                  f"{sum(s['violations_eval'] for s in per_file)}, init violations "
                  f"{sum(s['init_violations_eval'] for s in per_file)}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(8, 4))
        for cfg, res in runs:
            ax.plot(moving_rate(res, 50), label=cfg.name)
        ax.set_xlabel("trial")
        ax.set_ylabel("success rate (moving 50)")
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.plot)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
