"""The chapter-4 robot rig's parts: maps (file and generated, checked by A*), the external tracker, the host's
Kalman filter, and the clear errors a map or a tracker that cannot work gets."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil_sim.maps import astar, check_map, generate_map, map_from_spec, occupancy
from hil_sim.plants.robot import FieldMap, Obstacle
from hil_sim.tracker import ExternalTracker, TrackerParams
from mflc.errors import ConfigError
from mflc.tracking import PoseFilter, PoseFilterParams

GOOD = {"bounds_m": [-5, 5, -5, 5], "start_pose": [-4, -4, 0], "obstacles": [[0, 0, 0.5], [2, 2, 0.4]],
        "goals": [[3, -3], [-3, 3]]}


def test_a_map_from_a_table_is_checked() -> None:
    m = map_from_spec(GOOD)
    assert len(m.obstacles) == 2 and m.goals == ((3.0, -3.0), (-3.0, 3.0))


@pytest.mark.parametrize("change, words", [
    ({"goals": [[0.2, 0.1]]}, "goal 0 (0.2, 0.1) is inside obstacle 0"),
    ({"obstacles": [[0, 0, 0.5], [0.6, 0, 0.3]]}, "obstacles 0 and 1 overlap"),
    ({"goals": [[6, 0]]}, "outside the field"),
    ({"start_pose": [0, 0.3, 0]}, "start (0, 0.3) is inside obstacle 0"),
    ({"goals": [[9.9, 0]], "bounds_m": [-5, 10, -5, 5],
      "obstacles": [[9.9, 0, 0.3], [0, 0, 0.5]]}, "inside obstacle 0"),
    ({"typo": 1}, "unknown key(s) typo"),
])
def test_a_map_that_cannot_be_run_is_refused_by_name(change: dict, words: str) -> None:
    with pytest.raises(ConfigError, match=words.replace("(", r"\(").replace(")", r"\)")):
        map_from_spec({**GOOD, **change})


def test_an_unreachable_goal_is_refused() -> None:
    # a ring of touching cylinders around the goal: the body (0.19 m radius) cannot pass between them
    ring = [[3 + 1.0 * math.cos(a), 3 + 1.0 * math.sin(a), 0.2] for a in np.linspace(0, 2 * math.pi, 12, endpoint=False)]  # gaps 0.12 m
    with pytest.raises(ConfigError, match=r"goal 0 \(3, 3\) cannot be reached from the start"):
        map_from_spec({**GOOD, "obstacles": ring, "goals": [[3, 3]]})


def test_astar_finds_the_way_round_a_wall() -> None:
    fm = FieldMap(bounds_m=(-2, 2, -2, 2), obstacles=tuple(Obstacle(0.0, -1.8 + 0.4 * i, 0.199) for i in range(8)),
                  goals=((1.5, 0.0),), start_pose=(-1.5, 0.0, 0.0))
    blocked, x0, y0 = occupancy(fm, 0.19)
    path = astar(blocked, (5, 20), (35, 20))
    assert path is not None and path[0] == (5, 20) and path[-1] == (35, 20)
    ys = [y0 + (c[1] + 0.5) * 0.1 for c in path]
    assert max(ys) > 1.3  # it went round the top of the wall
    check_map(fm)


def test_generated_maps_are_reproducible_valid_and_different() -> None:
    a, b, c = generate_map(7), generate_map(7), generate_map(8)
    assert a == b and a != c
    for m in (a, c):
        assert len(m.obstacles) == 6 and len(m.goals) == 5
        check_map(m)
        for g in m.goals:
            assert all(math.hypot(g[0] - o.x_m, g[1] - o.y_m) >= o.r_m + 0.6 for o in m.obstacles)
    with pytest.raises(ConfigError, match="unknown key"):
        generate_map(1, n_obstacle=3)
    with pytest.raises(ConfigError, match="no valid map"):
        generate_map(1, n_obstacles=60, r_min_m=0.6, r_max_m=0.8)


def test_the_tracker_keeps_its_own_rate_and_latency() -> None:
    tp = TrackerParams(rate_hz=30.0, latency_s=0.05, position_std_m=0.0, heading_std_rad=0.0, dropout_probability=0.0)
    tr = ExternalTracker(tp, 0.01, seed=1)
    got = []
    for k in range(100):  # one second; the pose is the tick number, so a frame says when it was taken
        fix = tr.poll((float(k), 0.0, 0.0))
        if fix is not None:
            got.append((k, fix[0]))
    assert 29 <= len(got) <= 31  # 30 frames per second
    for arrived, taken in got:
        assert arrived - taken == 5  # 50 ms late, to the tick


@pytest.mark.parametrize("spec, words", [
    ({"rate_hz": 200.0}, "above the control rate"),
    ({"position_std_m": -0.01}, "position_std_m: must be >= 0"),
    ({"dropout_probability": 1.0}, r"dropout_probability: must be in \[0, 1\)"),
    ({"rate_hz": 0}, "rate_hz: must be > 0"),
    ({"latency": 0.1}, "unknown key"),
])
def test_a_tracker_that_cannot_work_is_refused(spec: dict, words: str) -> None:
    with pytest.raises(ConfigError, match=words):
        ExternalTracker(TrackerParams.from_dict(spec), 0.01)


def test_a_filter_that_cannot_work_is_refused() -> None:
    with pytest.raises(ConfigError, match="position_std_m: must be > 0"):
        PoseFilterParams.from_dict({"position_std_m": 0.0})
    with pytest.raises(ConfigError, match="latency_s: must be >= 0"):
        PoseFilterParams(latency_s=-0.1)
    from hil_sim.rigs import ROBOT

    with pytest.raises(ConfigError, match="rig.filter: needs rig.tracker"):
        ROBOT.open(None, {"map": GOOD, "filter": {}}, seed=1)  # type: ignore[arg-type]


def test_the_filter_beats_the_raw_tracker_on_a_moving_robot() -> None:
    """A robot driving a circle at 0.4 m/s, seen at 30 Hz with 2 cm noise, 33 ms latency and 5% dropouts: the
    filtered pose, sent every 10 ms tick, is closer to the truth than the last raw frame (the issue's RMS pair)."""
    tp = TrackerParams(rate_hz=30.0, latency_s=0.033, position_std_m=0.02, heading_std_rad=0.03, dropout_probability=0.05)
    tr = ExternalTracker(tp, 0.01, seed=3)
    flt = PoseFilter(PoseFilterParams(position_std_m=0.02, heading_std_rad=0.03, latency_s=0.033), 0.01)
    v, w = 0.4, 0.4
    raw_sq = filt_sq = 0.0
    last = None
    n = 0
    for k in range(3000):
        t = k * 0.01
        pose = (v / w * math.sin(w * t), v / w * (1 - math.cos(w * t)), w * t)
        fix = tr.poll(pose)
        if fix is not None:
            last = fix
        if last is None:
            continue
        est = flt.step(fix)
        if k > 100:
            raw_sq += (last[0] - pose[0]) ** 2 + (last[1] - pose[1]) ** 2
            filt_sq += (est[0] - pose[0]) ** 2 + (est[1] - pose[1]) ** 2
            n += 1
    raw, filt = math.sqrt(raw_sq / n), math.sqrt(filt_sq / n)
    print(f"raw tracker RMS {raw * 1000:.1f} mm, filtered {filt * 1000:.1f} mm")
    assert filt < 0.7 * raw


def test_mirror_of_a_d3_experience_and_the_field_edge():
    """learning.mirror: the mirrored state and action of mflc.learning.d3; sensing.field_edges: the field's edge
    as the nearest obstacle (hil_sim.plants.robot.nearest_obstacle_or_edge)."""
    import math

    from mflc import designs
    from mflc.learning import d3 as L
    from hil_sim.plants.robot import FieldMap, Obstacle, nearest_obstacle_or_edge

    cfg = designs.load(designs.find_experiment("d3_compound_robot")).cfg
    for dist, bear in ((3.0, 0.7), (0.3, -1.2), (1.1, 2.9)):
        for agent, ax in ((L.GOAL, cfg.goal), (L.OBSTACLE, cfg.obst)):
            s = L.state_of(ax, 2, dist, bear)
            assert L.mirror_state(cfg, agent, s) == L.state_of(ax, 2, dist, -bear)
    for a in range(cfg.n_actions):
        rot, tr = cfg.action(a)
        mrot, mtr = cfg.action(L.mirror_action(cfg, a))
        assert math.isclose(mrot, -rot, abs_tol=1e-4) and mtr == tr
    from dataclasses import replace

    q = np.full((cfg.n_states(L.OBSTACLE), cfg.n_actions), 1.0)
    done = L.updates(replace(cfg, mirror=True), L.OBSTACLE, q, 41, 2, -1.0, None)
    assert done == [(41, 2), (L.mirror_state(cfg, L.OBSTACLE, 41), L.mirror_action(cfg, 2))]
    assert q[41, 2] == q[done[1]] < 1.0
    fm = FieldMap(bounds_m=(-5.0, 5.0, -5.0, 5.0), obstacles=(Obstacle(0.0, 0.0, 0.4),), goals=((3.0, 3.0),),
                  start_pose=(-4.0, -4.0, 0.0))
    ob = nearest_obstacle_or_edge((4.5, 1.0, 0.0), fm)
    assert ob.index == -2 and math.isclose(ob.clearance_m, 0.5 - 0.19) and math.isclose(ob.bearing_rad, 0.0)
    ob = nearest_obstacle_or_edge((0.0, 1.0, math.pi / 2), fm)
    assert ob.index == 0 and math.isclose(ob.bearing_rad, math.pi, abs_tol=1e-9)
