#!/usr/bin/env python3
"""D2 lean (seed 3.2) method study: every operation of Table 3.2's joint space enumerated at once, then the
learning replayed over many seeds on those outcomes.

1. ``enumerate``: all 41 x 6 x 41 x 6 = 60,516 (theta_T1, V_out1, theta_T2, V_out2) operations of an experiment
   file simulated side by side (numpy, float, the plant's RK4 with the rig's sub-steps and the file's sensor
   latency; the firmware's phases, budgets, lean PD and HOLD stabiliser), judged as the trainer judges them.
   Writes an .npz of final positions, guard trips and times to stabilise per target, and prints how many pairs
   succeed per target.
2. ``learn``: the experiment's schedule replayed on those outcomes with the learning's own code
   (``mflc.learning.d2_lean``: the firmware's PCG32 draws, ``select``, ``lean_update``, rewards, credit) over
   ``--seeds``; prints per target the share of seeds whose greedy operation meets the issue's figures (error
   <= 0.05 m, stabilised within the seed's Table 3.3 time) and how the others fail.

The enumeration is an approximation of the firmware path (float, no Q16.16 rounding, no link quantisation), so it
predicts rates, not a given seed's tables: `tools/d2_research.py` (float reference) and `mflc train` (firmware)
are the measurements. A study takes a few minutes on a 2-core machine.

    .venv/bin/python tools/d2_lean_study.py enumerate experiments/d2_lean_rapid_position.toml --out /tmp/o.npz
    .venv/bin/python tools/d2_lean_study.py learn experiments/d2_lean_rapid_position.toml /tmp/o.npz \
        --seeds 1-200 [--set decision.epsilon=0.5 ...]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "host"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mflc import designs  # noqa: E402
from mflc.designs.d2_lean import SEED_TABLE_3_3  # noqa: E402
from mflc.learning import d2_lean as L  # noqa: E402


def _seeds(spec: str) -> list[int]:
    out: list[int] = []
    for part in spec.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def _load(path: str, sets: list[str]) -> L.D2LeanConfig:
    return designs.load(Path(path), overrides=sets).cfg  # type: ignore[attr-defined,no-any-return]


def simulate(cfg: L.D2LeanConfig, th1: np.ndarray, v1: np.ndarray, th2: np.ndarray, v2: np.ndarray,
             latency: int, sub_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(x, theta) after each tick of every operation (ticks x operations)."""
    from hil_sim.plants.cart_pendulum import CartPendulumParams

    p = CartPendulumParams(**{k: v for k, v in cfg.plant_overrides.items() if k in CartPendulumParams.__dataclass_fields__})
    ml = p.pole_mass_kg * p.pivot_to_cog_m
    a11 = p.cart_mass_kg + p.pole_mass_kg
    a22 = p.pole_inertia_kgm2 + p.pole_mass_kg * p.pivot_to_cog_m ** 2
    kv, kd_x = p.motor_force_per_volt, p.motor_backemf_n_per_mps + p.cart_friction_d
    c, g = p.pole_friction_c, p.gravity_mps2

    def acc(xd: np.ndarray, th: np.ndarray, w: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s, co = np.sin(th), np.cos(th)
        a12 = ml * co
        r1 = kv * v - kd_x * xd + ml * w * w * s
        r2 = ml * g * s - c * w
        det = a11 * a22 - a12 * a12
        return (a22 * r1 - a12 * r2) / det, (a11 * r2 - a12 * r1) / det

    n_ops = th1.size
    n = int(round(cfg.operation_time_s / cfg.dt_s))
    x, xd, th, w = (np.full(n_ops, float(s)) for s in cfg.initial_state)
    phase = np.full(n_ops, L.ACCEL)
    spent = np.zeros(n_ops)

    def advance() -> None:  # a phase whose budget is spent (or zero) hands over at once
        nonlocal phase, spent
        for _ in range(2):
            done = (phase <= L.DECEL) & (spent >= np.where(phase == L.ACCEL, v1, v2))
            phase = np.where(done, phase + 1, phase)
            spent = np.where(done, 0.0, spent)

    advance()
    x_hold = np.full(n_ops, np.nan)
    xs, ths = np.zeros((n, n_ops)), np.zeros((n, n_ops))
    h = cfg.dt_s / sub_steps
    hist = [(x, xd, th, w)] * (latency + 1)
    vl = cfg.v_limit_v
    for k in range(n):
        hist = (hist + [(x, xd, th, w)])[-(latency + 1):]
        mx, mxd, mth, mw = hist[0]
        ref = np.where(phase == L.ACCEL, th1, np.where(phase == L.DECEL, th2, 0.0))
        v_lean = np.clip(cfg.lean_kp_v_per_rad * (mth - ref) + cfg.lean_kd_v_s_per_rad * mw, -vl, vl)
        latch = (phase == L.HOLD) & np.isnan(x_hold) & (np.abs(mxd) <= cfg.hold_v_latch_m_s)
        x_hold = np.where(latch, mx, x_hold)
        pos = np.where(np.isnan(x_hold), 0.0, cfg.hold_k_x_v_per_m * (mx - np.nan_to_num(x_hold)))
        v_hold = np.clip(cfg.hold_k_theta_v_per_rad * mth + cfg.hold_k_omega_v_s_per_rad * mw + pos
                         + cfg.hold_k_xdot_v_s_per_m * mxd, -vl, vl)
        v = np.where(phase == L.HOLD, v_hold, v_lean)
        spent = np.where(phase <= L.DECEL, spent + np.abs(v), spent)
        advance()
        for _ in range(sub_steps):  # RK4
            a1, b1 = acc(xd, th, w, v)
            a2, b2 = acc(xd + h / 2 * a1, th + h / 2 * w, w + h / 2 * b1, v)
            a3, b3 = acc(xd + h / 2 * a2, th + h / 2 * (w + h / 2 * b1), w + h / 2 * b2, v)
            a4, b4 = acc(xd + h * a3, th + h * (w + h / 2 * b2), w + h * b3, v)
            x = x + h / 6 * (xd + 2 * (xd + h / 2 * a1) + 2 * (xd + h / 2 * a2) + (xd + h * a3))
            th = th + h / 6 * (w + 2 * (w + h / 2 * b1) + 2 * (w + h / 2 * b2) + (w + h * b3))
            xd = xd + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
            w = w + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
        xs[k], ths[k] = x, th
    return xs, ths


def stabilise_times(cfg: L.D2LeanConfig, xs: np.ndarray, ths: np.ndarray, x_t: float) -> np.ndarray:
    """L.outcome's time to stabilise for every operation (NaN: not stabilised)."""
    ok = (np.abs(xs - x_t) <= cfg.position_tolerance_m) & (np.abs(ths) <= cfg.angle_tolerance_rad)
    tail = np.cumprod(ok[::-1], axis=0)[::-1].sum(axis=0)  # ticks within the band at the end
    n = xs.shape[0]
    hold = cfg.stable_hold_s / cfg.dt_s - 1e-9
    return np.where(tail >= hold, np.round((n - tail + 1) * cfg.dt_s, 6), np.nan)


def cmd_enumerate(a: argparse.Namespace) -> int:
    cfg = _load(a.experiment, a.set)
    th, vo = np.array(cfg.theta.values()), np.array(cfg.vout.values())
    g = np.meshgrid(np.arange(th.size), np.arange(vo.size), np.arange(th.size), np.arange(vo.size), indexing="ij")
    latency = int(cfg.sensors.get("latency_ticks", 0))
    xs, ths = simulate(cfg, th[g[0].ravel()], vo[g[1].ravel()], th[g[2].ravel()], vo[g[3].ravel()], latency,
                       a.sub_steps)
    lo, hi = cfg.track_guard_m
    out = {"final": xs[-1], "guard": (xs.min(axis=0) < lo) | (xs.max(axis=0) > hi) | (np.abs(ths).max(axis=0) > 1.2)}
    print(f"{cfg.name}: {xs.shape[1]} operations, latency {latency} tick(s)")
    for x_t in cfg.targets_m:
        t = np.where(out["guard"], np.nan, stabilise_times(cfg, xs, ths, x_t))
        out[f"t_{x_t}"] = t
        ok = ~np.isnan(t)
        print(f"  x_T {x_t:+.1f}: {int(ok.sum())} pairs stabilise ({100 * ok.mean():.2f}%), "
              f"{int((ok & (t <= SEED_TABLE_3_3[x_t][4])).sum())} within the seed's time")
    np.savez(a.out, **out)
    print(f"written: {a.out}")
    return 0


def cmd_learn(a: argparse.Namespace) -> int:
    from mflc.learning.policy import mode_rng, trial_seed

    cfg = _load(a.experiment, a.set)
    tab = dict(np.load(a.outcomes))
    other = dict(np.load(a.evaluate_on)) if a.evaluate_on else None
    nt, nv = cfg.theta.n, cfg.vout.n
    n_pairs = nt * nv
    per = cfg.trials_per_target + cfg.eval_trials
    seeds = _seeds(a.seeds)
    print(f"{cfg.name}: epsilon {cfg.epsilon}, {len(seeds)} seeds, {cfg.trials_per_target} trials per target")
    worst = 1.0
    for ti, x_t in enumerate(cfg.targets_m):
        if a.targets and x_t not in a.targets:
            continue
        t_tab, final, guard = tab[f"t_{x_t}"], tab["final"], tab["guard"]

        def judged(i: int, x_t: float = x_t, t_tab: np.ndarray = t_tab) -> L.Outcome:
            err = math.inf if guard[i] else abs(float(final[i]) - x_t)
            stab = None if math.isnan(t_tab[i]) else float(t_tab[i])
            return L.Outcome(float(final[i]), err, stab, stab is not None)

        ok = none = slow = moved = 0
        for seed in seeds:
            q_acc, q_dec = np.zeros((nt, nv)), np.zeros((nt, nv))
            for j in range(cfg.trials_per_target):
                rng = mode_rng(trial_seed(seed, ti * per + j))
                s_a = L.select(cfg, q_acc, cfg.policy, rng)
                s_d = L.select(cfg, q_dec, cfg.policy, rng)
                L.lean_update(cfg, q_acc, q_dec, divmod(s_a, nv), divmod(s_d, nv), judged(s_a * n_pairs + s_d))
            s_a, s_d = L.select(cfg, q_acc, "greedy", None), L.select(cfg, q_dec, "greedy", None)
            o = judged(s_a * n_pairs + s_d)
            if other is not None:  # the greedy pair on the other outcomes (another latency, for instance)
                i = s_a * n_pairs + s_d
                moved += bool(other["guard"][i]) or abs(float(other["final"][i]) - x_t) > a.eval_tolerance
            if not o.success:
                none += 1
            elif o.final_error_m > 0.05 or (o.stabilise_s or math.inf) > SEED_TABLE_3_3[x_t][4]:
                slow += 1
            else:
                ok += 1
        worst = min(worst, ok / len(seeds))
        print(f"  x_T {x_t:+.1f}: {ok}/{len(seeds)} seeds pass ({100 * ok / len(seeds):.1f}%), "
              f"{none} end without a success, {slow} stabilise too late"
              + (f"; on {a.evaluate_on}: {moved} end beyond {a.eval_tolerance} m" if other is not None else ""),
              flush=True)
    print(f"  worst target: {100 * worst:.1f}%")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("enumerate", help="simulate every operation of the joint space")
    e.add_argument("experiment")
    e.add_argument("--out", required=True)
    e.add_argument("--sub-steps", type=int, default=2, help="RK4 sub-steps per 10 ms tick (the cart rig's)")
    e.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    e.set_defaults(fn=cmd_enumerate)
    ln = sub.add_parser("learn", help="replay the learning over seeds on enumerated outcomes")
    ln.add_argument("experiment")
    ln.add_argument("outcomes")
    ln.add_argument("--seeds", default="1-100")
    ln.add_argument("--targets", type=float, nargs="*", help="only these x_T (default: every target)")
    ln.add_argument("--evaluate-on", metavar="NPZ", help="also run each greedy pair on these outcomes (enumerated "
                    "with other settings, e.g. --set sensors.latency_ticks=1) and count those ending beyond ...")
    ln.add_argument("--eval-tolerance", type=float, default=0.1, help="... this distance from x_T [m]")
    ln.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ln.set_defaults(fn=cmd_learn)
    a = ap.parse_args(argv)
    return int(a.fn(a))


if __name__ == "__main__":
    raise SystemExit(main())
