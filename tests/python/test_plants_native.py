"""The plants' compiled inner loops (hil_sim/plants/native.c) give the bits of their Python reference.

Each pair of plants is stepped through the same random commands, one with the compiled loop and one with the
Python loop, and every returned value and the whole state are compared for equality (floats bit for bit), on
the paths that branch: saturated voltages, soft constraints, the rail's end; the quadrotor in the air, on the
ground, lifting off, landing hard, with drag off and a seeded disturbance. A training run through the firmware
then learns the same table with either loop.
"""

from __future__ import annotations

import math
import random
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from conftest import train_cli
from hil_sim.plants import native
from hil_sim.plants.cart_pendulum import CartPendulum
from hil_sim.plants.constraints import Constraints, TipBox
from hil_sim.plants.quadrotor import Quadrotor, QuadrotorParams



@contextmanager
def python_loops() -> Iterator[None]:
    native.enable(False)
    try:
        yield
    finally:
        native.enable(True)


def test_the_compiled_loops_are_built_and_in_use() -> None:
    # tools/build.sh builds them; the suite must measure the path the trainer takes
    assert native.describe().startswith("compiled"), native.describe()
    with python_loops():
        assert native.describe().startswith("python")
    assert native.library() is not None


def _bits(v: object) -> object:
    """Floats as their bit patterns (so -0.0 != 0.0 and NaNs compare), containers element-wise."""
    if isinstance(v, float):
        return np.float64(v).tobytes()
    if isinstance(v, np.ndarray):
        return v.astype(np.float64).tobytes()
    if isinstance(v, (tuple, list)):
        return tuple(_bits(x) for x in v)
    if isinstance(v, dict):
        return {k: _bits(x) for k, x in v.items()}
    return v


CART_CASES = [
    Constraints(),
    Constraints(cart_interval_m=(-0.8, 0.8)),
    Constraints(cart_interval_m=(-0.6, 0.2), tip_boxes=(TipBox(-0.3, 0.3, -0.5, 0.1), TipBox(0.4, 0.9, 0.0, 0.5))),
]


@pytest.mark.parametrize("cons", CART_CASES, ids=["none", "interval", "interval+tip"])
def test_the_cart_steps_the_same_bits(cons: Constraints) -> None:
    def run(seed: int) -> tuple[list[object], dict[str | None, int]]:
        plant = CartPendulum(constraints=cons)
        rng = random.Random(seed)
        out: list[object] = []
        seen: dict[str | None, int] = {}
        for _episode in range(4):
            start = [rng.uniform(-0.5, 0.5), rng.uniform(-1, 1), rng.uniform(-math.pi, math.pi), rng.uniform(-6, 6)]
            plant.reset(options={"state": start})
            for k in range(800):
                # mostly ordinary volts, sometimes far beyond the limit (saturation) or exactly zero
                v = rng.choice((1e6, -1e6, 0.0)) if k % 9 == 0 else rng.uniform(-40.0, 40.0)
                r = plant.step_fast(v)
                seen[r[4]] = seen.get(r[4], 0) + 1
                out.append((r, plant.state.copy(), plant.time_s, plant._voltage_v))
                if r[5]:
                    seen["track"] = seen.get("track", 0) + 1
                    break
        return out, seen

    for seed in (1, 2):
        fast, seen = run(seed)
        with python_loops():
            ref, seen_ref = run(seed)
        assert seen == seen_ref
        assert _bits(fast) == _bits(ref)
        # the branches were taken: constraints hit where there are any, the rail's end reached
        if cons.cart_interval_m is not None:
            assert seen.get("cart", 0) > 0
        if cons.tip_boxes:
            assert seen.get("tip", 0) > 0
    # the whole step() (Gymnasium API) too
    a, b = CartPendulum(constraints=cons), None
    with python_loops():
        b = CartPendulum(constraints=cons)
    for p in (a, b):
        p.reset(options={"state": [0.0, 0.0, 3.0, 0.0]})
    for k in range(300):
        assert _bits(a.step(12.0 * math.sin(0.05 * k))) == _bits(b.step(12.0 * math.sin(0.05 * k)))


def _quad_episode(plant: Quadrotor, rng: random.Random, on_ground: bool) -> list[object]:
    out: list[object] = []
    plant.reset(options={"position": (rng.uniform(-2, 2), rng.uniform(-2, 2)), "on_ground": on_ground})
    for k in range(600):
        roll, pitch, yaw = rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-4.0, 4.0)
        phase = (k // 100) % 3
        if phase == 0:
            action: dict[str, float] = {"roll": roll, "pitch": pitch, "yaw": yaw, "altitude_m": rng.uniform(0.5, 3.0)}
        elif phase == 1:  # thrust cut: it falls, lands (hard from height), then climbs again on the altitude loop
            action = {"roll": roll, "pitch": pitch, "yaw": yaw, "thrust": 0.0}
        else:
            action = {"roll": roll, "pitch": pitch, "yaw": yaw, "altitude_m": 2.0}
        obs, rew, term, trunc, info = plant.step(action)
        out.append((obs, rew, term, trunc, info, plant.targets))
    return out


@pytest.mark.parametrize(
    "params",
    [
        QuadrotorParams(),
        replace(QuadrotorParams(), drag=False),
        replace(QuadrotorParams(), disturbance_accel_std_m_s2=0.8, substeps=3),
    ],
    ids=["default", "no-drag", "disturbed"],
)
def test_the_quadrotor_steps_the_same_bits(params: QuadrotorParams) -> None:
    def run(seed: int) -> list[object]:
        plant = Quadrotor(params, seed=seed)
        rng = random.Random(seed)
        return _quad_episode(plant, rng, False) + _quad_episode(plant, rng, True)

    for seed in (3, 4):
        fast = run(seed)
        with python_loops():
            ref = run(seed)
        assert _bits(fast) == _bits(ref)
        infos = [row[4] for row in fast]  # type: ignore[index]
        assert any(i["on_ground"] for i in infos) and not all(i["on_ground"] for i in infos)
        assert any(i["hard_landing"] for i in infos)


@pytest.mark.parametrize(
    "exp, sets",
    [
        ("d1_subject2_p8m8", ("--trials", "12")),
        ("d2_drone_obstacles", ("--set", "schedule.episodes_per_target=2", "--set", "schedule.settle_episodes=1")),
    ],
    ids=["cart", "drone"],
)
def test_a_training_run_learns_the_same_table_with_either_loop(tmp_path: Path, exp: str, sets: tuple[str, ...]) -> None:
    fast = train_cli(exp, "inproc", tmp_path / "compiled", *sets, env={"MFLC_PLANTS": ""})
    ref = train_cli(exp, "inproc", tmp_path / "python", *sets, env={"MFLC_PLANTS": "python"})
    assert fast["firmware_table_crc32"] == ref["firmware_table_crc32"]
    assert fast.get("firmware_tables_crc32") == ref.get("firmware_tables_crc32")
    assert fast["ticks"] == ref["ticks"] and fast["ticks"] > 0
