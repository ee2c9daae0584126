"""Physics tests of the cart-pendulum plant (hil_sim.plants.cart_pendulum)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil_sim.plants.cart_pendulum import (
    LEAN_PD_KD_V_S_PER_RAD,
    LEAN_PD_KP_V_PER_RAD,
    TABLE_3_1,
    CartPendulum,
    CartPendulumParams,
    hold_lean_angle,
    wrap_angle,
)
from hil_sim.plants.constraints import P4M4, Constraints, PlantStateError, TipBox
from hil_sim.sensors import SensorModel


def _frictionless() -> CartPendulumParams:
    return CartPendulumParams(pole_friction_c=0.0, cart_friction_d=0.0, motor_backemf_n_per_mps=0.0)


def test_energy_conserved_without_friction_and_input() -> None:
    plant = CartPendulum(replace(_frictionless(), track_limit_m=math.inf))
    plant.reset(options={"state": [0.0, 0.0, 2.0, 0.0]})
    e0 = plant.energy()
    worst = 0.0
    for _ in range(1000):  # 10 s
        plant.step(0.0)
        worst = max(worst, abs(plant.energy() - e0))
    # the pole's potential energy spans 2 m g L; relative to the total it is what the brief asks
    assert worst <= 1e-3 * abs(e0)
    assert worst <= 1e-3 * (2 * 0.08 * 9.81 * 0.2)


def _seed_matrices(p: CartPendulumParams) -> tuple[np.ndarray, np.ndarray]:
    """A and B of seed eq. 2.11 with a, b of eq. 2.13-2.14.

    The seed writes A[1,1] = -k b; the derivation from eq. 2.9-2.10 gives -d b (k is the cart
    friction coefficient d of Table 2.2, a naming slip in the print). With k = d every other entry
    of the printed matrix agrees with the derivation. B is per unit force u [N].
    """
    M, m, I, L, g = p.cart_mass_kg, p.pole_mass_kg, p.pole_inertia_kgm2, p.pivot_to_cog_m, p.gravity_mps2
    c, d = p.pole_friction_c, p.cart_friction_d
    den = I * (M + m) + L * L * m * M
    a = (M + m) / den
    b = (I + L * L * m) / den
    Lm = L * m
    A = np.array(
        [
            [0, 1, 0, 0],
            [0, -d * b, -(Lm**2) * g * b / (I + L * L * m), Lm * c * b / (I + L * L * m)],
            [0, 0, 0, 1],
            [0, Lm * d * a / (M + m), Lm * g * a, -c * a],
        ],
        dtype=float,
    )
    B = np.array([[0.0], [b], [0.0], [-Lm * a / (M + m)]])
    return A, B


@pytest.mark.parametrize(
    "params",
    [CartPendulumParams(), CartPendulumParams(pole_friction_c=0.01, cart_friction_d=5.0)],
    ids=["default", "high-friction"],
)
def test_linearisation_matches_eq_2_11(params: CartPendulumParams) -> None:
    A_num, B_num = CartPendulum(params).linearised_matrices()
    A_ref, B_ref = _seed_matrices(params)
    np.testing.assert_allclose(A_num, A_ref, rtol=1e-3, atol=1e-9)
    np.testing.assert_allclose(B_num, B_ref, rtol=1e-3, atol=1e-9)


def test_table_3_1_reproduced_within_15_percent() -> None:
    plant = CartPendulum(replace(CartPendulumParams(), track_limit_m=math.inf))
    rows = []
    worst = 0.0
    for theta_T, ref in TABLE_3_1.items():
        v3, x3 = hold_lean_angle(plant, theta_T, 3.0)
        v5, x5 = hold_lean_angle(plant, theta_T, 5.0)
        sim = (v3, x3, v5, x5)
        err = [s / r - 1.0 for s, r in zip(sim, ref)]
        worst = max(worst, *(abs(e) for e in err))
        rows.append((theta_T, ref, sim, err))
    print(f"\nTable 3.1, lean PD Kp={LEAN_PD_KP_V_PER_RAD} V/rad Kd={LEAN_PD_KD_V_S_PER_RAD} V s/rad")
    print("theta_T | quantity      |   seed  |  model  | error")
    names = ("V_out 3 s [V]", "x 3 s [m]", "V_out 5 s [V]", "x 5 s [m]")
    for theta_T, ref, sim, err in rows:
        for n, r, s, e in zip(names, ref, sim, err):
            print(f"{theta_T:7.2f} | {n:13s} | {r:7.2f} | {s:7.2f} | {100 * e:+5.1f} %")
    assert worst < 0.15


def test_hold_lean_angle_needs_open_track() -> None:
    with pytest.raises(PlantStateError):
        hold_lean_angle(CartPendulum(), 0.1, 5.0)


def _run(plant: CartPendulum, n: int, seed: int | None) -> np.ndarray:
    plant.reset(seed=seed, options={"state": [0.0, 0.0, 2.5, 0.0]})
    out = []
    for k in range(n):
        obs, *_ = plant.step(3.0 * math.sin(0.05 * k))
        out.append(obs)
    return np.array(out)


def test_same_seed_identical_runs() -> None:
    a = _run(CartPendulum(seed=7), 300, seed=7)
    b = _run(CartPendulum(seed=7), 300, seed=7)
    assert np.array_equal(a, b)


def test_different_seed_changes_only_the_noise() -> None:
    true_a = _run(CartPendulum(seed=1), 200, seed=1)
    true_b = _run(CartPendulum(seed=2), 200, seed=2)
    assert np.array_equal(true_a, true_b)  # the plant itself is deterministic
    std = [0.001, 0.01, 0.002, 0.02]
    na = SensorModel(4, noise_std=std, seed=1)
    nb = SensorModel(4, noise_std=std, seed=2)
    obs_a = np.array([na.apply(o) for o in true_a])
    obs_b = np.array([nb.apply(o) for o in true_a])
    assert not np.array_equal(obs_a, obs_b)
    for obs in (obs_a, obs_b):
        dev = obs - true_a
        assert np.all(np.abs(dev) < 6 * np.asarray(std))


def test_hanging_rest_stays_hanging() -> None:
    plant = CartPendulum()
    obs, _ = plant.reset()
    assert obs[2] == pytest.approx(math.pi)
    for _ in range(1000):
        obs, reward, terminated, truncated, info = plant.step(0.0)
        assert reward == 0.0 and not terminated and not truncated
    assert abs(wrap_angle(obs[2] - math.pi)) < 1e-9
    assert abs(obs[0]) < 1e-9 and abs(obs[1]) < 1e-9 and abs(obs[3]) < 1e-9


def test_upright_stays_up_with_state_feedback() -> None:
    """Sanity: a hand-placed full-state PD (voltage) keeps the pole upright near x = 0."""
    plant = CartPendulum()
    obs, _ = plant.reset(options={"state": [0.1, 0.0, 0.05, 0.0]})
    # V = k_th th + k_w w + k_x x + k_v v; pole loop as the lean PD, slow outer cart-position loop
    k_th, k_w, k_x, k_v = 300.0, 10.0, 10.0, 15.0
    for _ in range(1000):
        v = k_th * obs[2] + k_w * obs[3] + k_x * obs[0] + k_v * obs[1]
        obs, _, terminated, _, _ = plant.step(v)
        assert not terminated
        assert abs(obs[2]) < 0.3
    assert abs(obs[2]) < 0.01 and abs(obs[0]) < 0.05


def test_wrap_and_start_convention() -> None:
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert -math.pi < wrap_angle(-7.0) <= math.pi
    plant = CartPendulum()
    plant.reset()
    x, h = plant.tip_position()
    assert x == pytest.approx(0.0, abs=1e-12) and h == pytest.approx(-0.4)
    plant.reset(options={"state": [0.0, 0.0, 0.1, 0.0]})
    x, h = plant.tip_position()
    assert x > 0  # positive theta leans toward +x


def test_positive_theta_falls_to_positive_theta() -> None:
    plant = CartPendulum()
    plant.reset(options={"state": [0.0, 0.0, 0.01, 0.0]})
    for _ in range(20):
        obs, *_ = plant.step(0.0)
    assert obs[2] > 0.01 and obs[3] > 0  # gravity increases a positive lean
    assert obs[1] < 0  # and the reaction pushes the cart back


def test_voltage_saturates_and_pushes_plus_x() -> None:
    plant = CartPendulum()
    plant.reset()
    obs, _, _, _, info = plant.step(1000.0)
    assert info["saturated"] and info["voltage_v"] == plant.params.voltage_limit_v
    assert obs[1] > 0


def test_track_end_terminates() -> None:
    plant = CartPendulum()
    plant.reset()
    for _ in range(500):
        _, _, terminated, _, info = plant.step(24.0)
        if terminated:
            break
    assert terminated and info["reason"] == "track"


def test_cart_constraint_reported_not_terminal() -> None:
    plant = CartPendulum(constraints=P4M4)
    plant.reset()
    hits = []
    for _ in range(200):
        _, _, terminated, _, info = plant.step(6.0)
        hits.append(info["constraint"])
        if terminated:
            break
    assert "cart" in hits
    first = hits.index("cart")
    assert all(h is None for h in hits[:first])
    assert plant.state[0] >= 0.4 or terminated


def test_tip_constraint_detected() -> None:
    # a box at the upper right, the tip swings into it from a release near upright
    box = TipBox(0.2, 0.5, 0.2, 0.5)
    plant = CartPendulum(constraints=Constraints(tip_boxes=(box,)))
    plant.reset(options={"state": [0.0, 0.0, 0.05, 0.0]})
    seen = False
    for _ in range(200):
        _, _, _, _, info = plant.step(0.0)
        seen = seen or info["constraint"] == "tip"
    assert seen


def test_constraints_from_dict() -> None:
    c = Constraints.from_dict({"cart_interval_m": [-0.6, 0.2], "tip_boxes": [[-0.5, -0.2, 0.2, 0.5]]})
    assert c.cart_interval_m == (-0.6, 0.2)
    assert c.check(0.25, 0.0, 0.0) == "cart"
    assert c.check(0.0, -0.3, 0.3) == "tip"
    assert c.check(0.0, 0.0, 0.4) is None


def test_voltage_linearisation_and_params_from_dict() -> None:
    plant = CartPendulum()
    A_f, B_f = plant.linearised_matrices()
    A_v, B_v = plant.linearised_matrices(input="voltage")
    p = plant.params
    np.testing.assert_allclose(B_v, B_f * p.motor_force_per_volt, rtol=1e-6)
    np.testing.assert_allclose(A_v[:, 1], A_f[:, 1] - B_f[:, 0] * p.motor_backemf_n_per_mps, rtol=1e-6, atol=1e-9)
    q = CartPendulumParams.from_dict({"cart_friction_d": 3, "substeps": 4, "track_limit_m": math.inf})
    assert q.cart_friction_d == 3.0 and isinstance(q.cart_friction_d, float) and q.substeps == 4
    with pytest.raises(ValueError):
        CartPendulumParams.from_dict({"cart_mas_kg": 3.0})


@given(
    theta0=st.floats(min_value=-math.pi, max_value=math.pi),
    omega0=st.floats(min_value=-10.0, max_value=10.0),
    xdot0=st.floats(min_value=-2.0, max_value=2.0),
)
@settings(max_examples=30, deadline=None)
def test_energy_never_increases_with_friction_and_no_input(theta0: float, omega0: float, xdot0: float) -> None:
    """Passivity: with c, d, k_e > 0 and V = 0 the mechanical energy can only decrease."""
    plant = CartPendulum(replace(CartPendulumParams(), track_limit_m=math.inf))
    plant.reset(options={"state": [0.0, xdot0, theta0, omega0]})
    e_prev = plant.energy()
    for _ in range(200):
        plant.step(0.0)
        e = plant.energy()
        assert e <= e_prev + 1e-9
        e_prev = e
