"""The run report (Markdown): each experiment's figures next to what the seed reports, plus the classical
baseline on the same plant and constraints."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

# What the seed (chapter 2) reports for each experiment, in words: it gives curves, not tables.
SEED = {
    "d1_subject1_constructed": "fig. 2.16: success rate rises to its maximum by the end; starts higher than random",
    "d1_subject1_random": "fig. 2.16: success rate rises to its maximum by the end; starts lower than constructed",
    "d1_subject2_p8m8": "fig. 2.18: success rate increases towards maximum (-0.8 < x < 0.8)",
    "d1_subject2_p4m4": "fig. 2.18/2.24: success rate increases towards maximum; knowledge ran on the real machine",
    "d1_subject2_p2m6": "fig. 2.18: success rate increases towards maximum (-0.6 < x < 0.2)",
    "d1_subject3_case1": "fig. 2.21: success rate increases towards maximum (cart constraints)",
    "d1_subject3_case2": "fig. 2.21: success rate increases towards maximum (+ tip areas top left/right)",
    "d1_subject3_case3": "fig. 2.21: success rate increases towards maximum (+ tip area top middle)",
}


def _pct(v: Any) -> str:
    return "n/a" if v is None else f"{100 * v:.1f}%"


def collect(runs: Path) -> list[dict[str, Any]]:
    out = []
    for p in sorted(runs.glob("*/*/results.json")):
        s = json.loads(p.read_text())
        s["_dir"] = str(p.parent)
        out.append(s)
    return out


def baseline_rows(names: list[str]) -> list[str]:
    from mflc import designs
    from mflc.baseline import energy_swing_up
    from mflc.errors import MflcError
    from mflc.rig import rig_factory

    rows = []
    for n in names:
        try:
            d = designs.load(designs.find_experiment(n))
        except MflcError:  # report what can be reported
            continue
        if d.key != "D1":
            continue
        # the experiment's constraints on the default plant (the classical controller has its own rail)
        spec = {"constraints": d.rig_spec()["constraints"]}
        r = energy_swing_up(d.cfg, rig_factory(d.rig_kind).plant(spec, seed=d.seed))
        t = "n/a" if r.swing_up_time_s is None else f"{r.swing_up_time_s:.2f} s"
        rows.append(f"| {n} | {'yes' if r.success else 'no'} | {t} | {r.constraint_hits} | {r.max_abs_x_m:.2f} m |")
    return rows


def _rel(out: Path, d: Path, name: str) -> Path:
    p = Path(d, name).resolve()
    return p.relative_to(out.parent.resolve()) if p.is_relative_to(out.parent.resolve()) else p


def lean_rows(res: list[dict[str, Any]], out: Path) -> list[str]:
    """Chapter 3.2: Table 3.3 of the seed beside what each run's greedy operation did, target by target."""
    if not res:
        return []
    lines = [
        "## Chapter 3.2: rapid position control of the cart-pendulum (D2 lean)",
        "",
        "Table 3.3 of the seed beside the greedy operation after each target's 550 learning trials. Stabilised: "
        "|x - x_T| <= 0.05 m and |theta| <= 0.05 rad from then to the end of the 10 s operation (docs/ASSUMPTIONS.md).",
        "",
        "| run | x_T [m] | | theta_T1 [rad] | theta_T2 [rad] | V_out1 [V] | V_out2 [V] | final error [m] | "
        "time to stabilise [s] | success, last 50 learning trials |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in res:
        for t in s["targets"]:
            seed = t.get("seed_table_3_3") or {}
            st = t.get("stabilise_s")
            lines.append(
                f"| | {t['x_T']:+.1f} | seed | {seed.get('theta_T_accel', '')} | {seed.get('theta_T_decel', '')} | "
                f"{seed.get('v_out_accel', '')} | {seed.get('v_out_decel', '')} | about 0.1 | "
                f"{seed.get('stabilise_s', '')} | |"
            )
            f = lambda v, fmt: "n/a" if v is None else format(v, fmt)  # noqa: E731
            lines.append(
                f"| {s['experiment']} ({s['firmware']}, seed {s['seed']}) | {t['x_T']:+.1f} | ours | "
                f"{f(t.get('theta_T_accel'), '+.3f')} | {f(t.get('theta_T_decel'), '+.3f')} | "
                f"{f(t.get('v_out_accel'), '.0f')} | {f(t.get('v_out_decel'), '.0f')} | "
                f"{f(t.get('final_error_m'), '.3f')} | {'never' if st is None else f'{st:.2f}'} | "
                f"{_pct(t.get('success_rate_last_50'))} |"
            )
    lines.append("")
    for s in res:
        d = Path(s["_dir"])
        lines += [
            f"### {s['experiment']} ({s['firmware']})",
            "",
            f"![final positions]({_rel(out, d, 'final_positions.png')}) "
            f"![pendulum angle]({_rel(out, d, 'pendulum_angle.png')}) "
            f"![cart trajectory]({_rel(out, d, 'cart_trajectory.png')})",
            "",
        ]
    return lines


def sweep_rows(runs: Path) -> list[str]:
    """The robustness table of every sweep under the runs directory (``mflc sweep``: runs/sweep/sweep.json)."""
    from mflc.sweep import robustness_markdown

    lines: list[str] = []
    for p in sorted([*runs.glob("sweep.json"), *runs.glob("*/sweep.json")]):
        lines += robustness_markdown(json.loads(p.read_text()))
    return lines


def _learning_episodes(lw: dict[str, Any]) -> str:
    """A target's learning episodes, and whether a settling episode ended them (ASSUMPTIONS "D2 drone")."""
    n = lw.get("episodes")
    if n is None:
        return "n/a"
    return f"{n} (settled)" if lw.get("settled_at_episode") is not None else str(n)


def drone_rows(res: list[dict[str, Any]], out: Path) -> list[str]:
    """Chapter 3.3: per target, what the greedy episode after learning did (fig. 3.18's paths), beside the seed."""
    if not res:
        return []
    lines = [
        "## Chapter 3.3: the drone among obstacles (D2 drone)",
        "",
        "The seed reports (3.3.4.1, fig. 3.18) that the final greedy operation reached all six targets, the "
        "direct ones (1-2) smoothly, 3-4 less smoothly, 5-6 bending the path around the obstacle in the way; "
        "it gives no times or counts. Reached: inside the 1 m capture circle, then held within 0.2 m by the PD "
        "to the end of the 30 s episode. A target's learning ends early when one of its last greedy episodes on "
        'fixed knowledge (settling) reaches it (docs/ASSUMPTIONS.md, "D2 drone").',
        "",
        "| run | target | goal [m] | reached and held | time to the circle [s] | path [m] | straight line [m] | "
        "min. obstacle clearance [m] | collisions | out of range | learning episodes | "
        "successes per 50 learning episodes |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    f = lambda v, fmt: "n/a" if v is None else format(v, fmt)  # noqa: E731
    for s in res:
        for i, t in enumerate(s["targets"]):
            ok = bool(t.get("reached") and t.get("held"))
            lines.append(
                f"| {s['experiment']} ({s['firmware']}, seed {s['seed']}) | T{i + 1} | "
                f"({t['goal'][0]:g}, {t['goal'][1]:g}) | {'yes' if ok else 'no'} | {f(t.get('time_s'), '.2f')} | "
                f"{f(t.get('path_length_m'), '.1f')} | {f(t.get('straight_line_m'), '.1f')} | "
                f"{f(t.get('min_obstacle_clearance_m'), '.2f')} | {t.get('collisions')} | "
                f"{t.get('out_of_range')} | {_learning_episodes(t['learning'])} | {t['learning']['successes']} |"
            )
    lines.append("")
    for s in res:
        d = Path(s["_dir"])
        fill = s.get("sparse_fill") or {}
        lines += [
            f"### {s['experiment']} ({s['firmware']})",
            "",
            f"{s['reached']} of {len(s['targets'])} targets reached and held, {s['collisions']} collisions, "
            f"{s['out_of_range']} out of range; sparse tables (peak records / capacity): "
            + ", ".join(
                f"Q_{n} {v['peak_records']}/{v['capacity']}"
                for n, v in zip(("roll", "pitch", "yaw"), fill.values(), strict=False)
            ),
            "",
            f"![paths]({_rel(out, d, 'paths.png')}) ![target 1]({_rel(out, d, 'trace_target1.png')}) "
            f"![windows]({_rel(out, d, 'windows.png')})",
            "",
        ]
    return lines


def robot_rows(res: list[dict[str, Any]], out: Path) -> list[str]:
    """Chapter 4: the compound-function robot's final evaluation tour beside what the seed reports (fig. 4.12)."""
    if not res:
        return []
    lines = [
        "## Chapter 4: compound function, the mobile robot (D3)",
        "",
        'The seed (4.6.3, fig. 4.12a) reports that in the evaluation with the merging agent the robot "was able '
        'to successfully reach all the assigned goals while avoiding all the obstacles", and (figs. 4.9, 4.11, '
        "4.12b-c) that both agents' accumulated rewards grow over the episodes. Below, each run's last "
        "evaluation tour (greedy, no learning) through the map's goals, with the pose from the external tracker "
        'through the host\'s Kalman filter (docs/ASSUMPTIONS.md, "D3").',
        "",
        "| run | episodes (goal / obstacle / evaluation) | goals reached | collisions | path [m] | min clearance [m] | "
        "decisions by the goal / obstacle agent | tracker RMS raw / filtered [mm] | simulated | wall |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in res:
        ph = s["phases"]
        tour = s.get("final_tour", [])
        trk = s.get("tracking") or {}
        rms = (
            f"{1000 * trk['raw_rms_m']:.1f} / {1000 * trk['filtered_rms_m']:.1f}"
            if trk.get("raw_rms_m") is not None
            else "n/a"
        )
        mc = s.get("min_clearance_m")
        lines.append(
            f"| {s['experiment']} ({s['firmware']}, seed {s['seed']}) | {ph['goal']['trials']} / "
            f"{ph['obstacle']['trials']} / {ph['eval']['trials']} | {s['goals_reached']} of {s['goals']} | "
            f"{s['collisions']} | {s['path_length_m']:.1f} | {'n/a' if mc is None else f'{mc:.2f}'} | "
            f"{sum(t['goal_agent'] for t in tour)} / {sum(t['obstacle_agent'] for t in tour)} | {rms} | "
            f"{s['sim_time_s']:.0f} s | {s['wall_time_s']:.0f} s |"
        )
    lines.append("")
    for s in res:
        d = Path(s["_dir"])
        lines += [
            f"### {s['experiment']} ({s['firmware']})",
            "",
            f"![goal training]({_rel(out, d, 'goal_training_paths.png')}) "
            f"![obstacle training]({_rel(out, d, 'obstacle_training_paths.png')}) "
            f"![evaluation path]({_rel(out, d, 'evaluation_path.png')})",
            "",
            f"![accumulated reward]({_rel(out, d, 'accumulated_reward.png')}) "
            f"![value change]({_rel(out, d, 'value_change.png')})",
            "",
        ]
    return lines


def write_report(runs: Path, out: Path) -> Path:
    everything = collect(runs)
    lean = [s for s in everything if s.get("design") == "D2_LEAN"]
    robot = [s for s in everything if s.get("design") == "D3"]
    drone = [s for s in everything if s.get("design") == "D2_DRONE"]
    res = [s for s in everything if s.get("design", "D1") == "D1"]
    lines = [
        "# Results against the seed",
        "",
        "## Chapter 2: substitute targets (D1)",
        "",
        "Generated by `mflc report` from the runs under `" + str(runs) + "`. Every run went through the "
        "firmware in lockstep with the simulated plant (column firmware). Success = the pendulum captured "
        "and held upright for the experiment's hold time. Constraint violations count the encounters of the learned "
        "control (swing and inverted sections); in brackets those of the fixed initialisation controller "
        "between trials.",
        "",
        "| experiment | firmware | trials | success, first window | success, learning | success, greedy | "
        "greedy constraint violations (in the initialisation) | median swing-up (greedy) | first success | simulated | wall | seed reports |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in res:
        sw = s.get("swing_up_time_greedy_median_s")
        lines.append(
            f"| {s['experiment']} | {s['firmware']} | {s['trials']} | {_pct(s.get('success_rate_first_window'))} | "
            f"{_pct(s.get('success_rate_learning'))} | {_pct(s.get('success_rate_greedy'))} | "
            f"{s.get('constraint_violations_greedy')} ({s.get('init_violations_greedy', 'n/a')}) | "
            f"{'n/a' if sw is None else f'{sw:.2f} s'} | "
            f"{s.get('episodes_to_first_success')} | {s['sim_time_s']:.0f} s | {s['wall_time_s']:.1f} s | "
            f"{SEED.get(s['experiment'], '')} |"
        )
    lines += ["", "## Figures", ""]
    for s in res:
        d = Path(s["_dir"])
        lines += [
            f"### {s['experiment']} ({s['firmware']})",
            "",
            f"![success rate]({_rel(out, d, 'success_rate.png')}) ![knowledge]({_rel(out, d, 'knowledge.png')}) "
            f"![cart movement]({_rel(out, d, 'cart_movement.png')}) ![areas]({_rel(out, d, 'areas.png')})",
            "",
        ]
    names = sorted({s["experiment"] for s in res})
    lines += [
        "## Classical baseline: energy-based swing-up (Astrom-Furuta) with the same capture",
        "",
        "| experiment | swung up | swing-up time | constraint hits | max |x| |",
        "|---|---|---|---|---|",
    ]
    lines += baseline_rows(names)
    lines += [
        "",
        "The baseline knows nothing of the constraints: it pumps energy with the cart centred by a "
        "spring term, so tight direct constraints (P4M4, P2M6) and the tip areas are where the learned "
        "substitute-target controller is expected to differ.",
        "",
    ]
    lines += lean_rows(lean, out)
    lines += drone_rows(drone, out)
    lines += robot_rows(robot, out)
    lines += sweep_rows(runs)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    return out
