"""Each update rule of the seed against a hand-computed value; quantisation; policies; eq. 1.1 convergence."""

from __future__ import annotations

import numpy as np
import pytest

from mflc.learning import rules as R


def test_eq_1_1_hand_value():
    q = np.zeros((2, 2))
    q[0, 1] = 0.4
    q[1] = [0.2, 1.0]
    # 0.4 + 0.5 * (1 + 0.3 * 1.0 - 0.4) = 0.85
    assert R.q_learning_update(q, 0, 1, 1.0, 1, alpha=0.5, gamma=0.3) == pytest.approx(0.85)
    assert q[0, 1] == pytest.approx(0.85)
    # terminal: no bootstrap, 0.85 + 0.5 * (-1 - 0.85) = -0.075
    assert R.q_learning_update(q, 0, 1, -1.0, None, 0.5, 0.3) == pytest.approx(-0.075)


def test_eq_2_2_equals_eq_1_1_algebra():
    rng = np.random.default_rng(3)
    q1 = rng.normal(size=(5, 9))
    q2 = q1.copy()
    for _ in range(50):
        s, a, s2 = rng.integers(5), rng.integers(9), rng.integers(5)
        r = rng.normal()
        v1 = R.q_learning_update(q1, s, a, r, s2, 0.5, 0.3)
        v2 = R.substitute_target_update(q2, s, a, r, s2, 0.5, 0.3)
        assert v1 == pytest.approx(v2)
    # hand value: (1-0.5)*0.2 + 0.5*(0.5 + 0.3*0.8) = 0.1 + 0.37 = 0.47
    q = np.array([[0.2, 0.0], [0.8, -0.1]])
    assert R.substitute_target_update(q, 0, 0, 0.5, 1, 0.5, 0.3) == pytest.approx(0.47)


def test_eq_3_1_target_angle_continuing_state():
    q = np.zeros((3, 6))
    q[2] = [0, 0.1, 0.9, 0.3, 0, 0]  # continuing target angle theta'_T = index 2, Q_max = 0.9
    q[0, 4] = 0.2
    # 0.5*0.2 + 0.5*(1 + 0.3*0.9) = 0.1 + 0.635 = 0.735
    assert R.target_angle_update(q, 0, 4, 1.0, 2, 0.5, 0.3) == pytest.approx(0.735)
    # operation ended: reward only: 0.5*0.735 + 0.5*0.5 = 0.6175
    assert R.target_angle_update(q, 0, 4, 0.5, None, 0.5, 0.3) == pytest.approx(0.6175)


def test_eq_3_3_per_axis_tables_independent():
    qr, qp, qy = np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3))
    qr[1] = [0.0, 1.0, 0.0]
    qp[1] = [0.5, 0.0, 0.0]
    new = R.axis_knowledge_update([qr, qp, qy], 0, [0, 1, 2], 2.0, 1, 0.5, 0.3)
    # roll: 0.5*(2 + 0.3*1) = 1.15; pitch: 0.5*(2 + 0.3*0.5) = 1.075; yaw: 0.5*2 = 1.0
    assert new == pytest.approx([1.15, 1.075, 1.0])
    assert qr[0, 0] == pytest.approx(1.15) and qp[0, 1] == pytest.approx(1.075) and qy[0, 2] == 1.0
    assert qr[0, 1] == 0.0 and qp[0, 0] == 0.0


def test_eq_3_5_distance_reward():
    # 2 m -> 1 m: (2 - 1 + 1) / 1 = 2
    assert R.distance_reward(2.0, 1.0) == pytest.approx(2.0)
    # moving away 1 -> 2: (1 - 2 + 1) / 2 = 0
    assert R.distance_reward(1.0, 2.0) == pytest.approx(0.0)
    # arrival d_s' = 0 is guarded by eps = 1e-3: (0.5 + 1) / 1e-3 = 1500
    assert R.distance_reward(0.5, 0.0) == pytest.approx(1500.0)
    with pytest.raises(ValueError):
        R.distance_reward(1.0, 1.0, eps=0.0)


def test_eq_4_5_learning_agent_adaptive_gamma_and_bounds():
    q = np.zeros((2, 2))
    q[0, 0] = 0.4
    q[1] = [0.5, 0.2]
    # gamma = 1 - 0.4 = 0.6; 0.5*0.4 + 0.5*(0.2 + 0.6*0.5) = 0.2 + 0.25 = 0.45
    assert R.learning_agent_update(q, 0, 0, 0.2, 1, alpha=0.5) == pytest.approx(0.45)
    # kept in [0, 1]
    assert R.learning_agent_update(q, 0, 0, 5.0, 1, 0.5) == 1.0
    assert R.learning_agent_update(q, 0, 0, -9.0, 1, 0.5) == 0.0
    assert R.adaptive_gamma(1.3) == 0.0 and R.adaptive_gamma(-0.2) == 1.0


def test_eq_4_7_merger_picks_min_and_updates_only_source():
    q1 = np.array([[0.9, 0.2, 0.6], [0.0, 0.0, 0.0]])
    q2 = np.array([[0.0, 0.0, 0.0], [0.3, 0.7, 0.6]])
    cq = R.merge_min([q1[0], q2[1]])  # agent 1 in state 0, agent 2 in state 1
    np.testing.assert_allclose(cq.q_all, [0.3, 0.2, 0.6])
    np.testing.assert_array_equal(cq.source, [1, 0, 0])  # tie at action 2 -> lowest agent index
    a = R.greedy(cq.q_all)
    assert a == 2
    before2 = q2.copy()
    k = int(cq.source[a])
    R.compound_update([q1, q2], [0, 1], a, k, 1.0, [0, 1], alpha=0.5)
    np.testing.assert_array_equal(q2, before2)  # non-source agent untouched
    # q1[0,2]: gamma = 0.4; 0.5*0.6 + 0.5*(1 + 0.4*0.9) = 0.3 + 0.68 = 0.98
    assert q1[0, 2] == pytest.approx(0.98)
    with pytest.raises(ValueError):
        R.compound_update([q1, q2], [0, 1], a, 2, 1.0, [0, 1], 0.5)


def test_eq_1_1_converges_to_analytic_q_star_on_chain():
    # chain 0-1-2; action 0 = left (0 stays at 0), action 1 = right; right from 2 ends with reward 1.
    # Q*(2,R)=1, Q*(1,R)=g, Q*(0,R)=g^2, Q*(s,L)=g*V(max(s-1,0)): Q*(0,L)=g^3, Q*(1,L)=g^3, Q*(2,L)=g^2
    g, n = 0.3, 3
    q = np.zeros((n, 2))
    rng = np.random.default_rng(0)
    for _ in range(3000):
        s = int(rng.integers(n))
        a = int(rng.integers(2))
        if a == 1 and s == n - 1:
            R.q_learning_update(q, s, a, 1.0, None, 0.5, g)
        else:
            s2 = s + 1 if a == 1 else max(s - 1, 0)
            R.q_learning_update(q, s, a, 0.0, s2, 0.5, g)
    q_star = np.array([[g**3, g**2], [g**3, g], [g**2, 1.0]])
    np.testing.assert_allclose(q, q_star, atol=1e-9)


def test_quantise_rounding_and_saturation():
    lsb = 2.0**-12
    np.testing.assert_array_equal(R.quantise([0.0, lsb, 0.5 * lsb, -0.5 * lsb, 1.5 * lsb, -1.5 * lsb]),
                                  [0, 1, 1, -1, 2, -2])  # half away from zero
    np.testing.assert_array_equal(R.quantise([8.0, 100.0, -8.0, -100.0, 7.99987]), [32767, 32767, -32768,
                                                                                   -32768, 32767])
    assert R.quantise(1.0).dtype == np.int16 and int(R.quantise(1.0)) == 4096
    assert int(R.quantise(1.0, frac_bits=8)) == 256
    x = np.linspace(-7.9, 7.9, 1001)
    assert np.max(np.abs(R.dequantise(R.quantise(x)) - x)) <= 0.5 * lsb + 1e-15
    with pytest.raises(ValueError):
        R.quantise(np.nan)


def test_greedy_ties_lowest_and_epsilon_and_roulette():
    assert R.greedy(np.array([0.1, 0.5, 0.5])) == 1
    rng = np.random.default_rng(1)
    assert all(R.epsilon_greedy(np.array([0.0, 1.0, 0.0]), 0.0, rng) == 1 for _ in range(20))
    picks = [R.epsilon_greedy(np.array([0.0, 1.0, 0.0]), 1.0, rng) for _ in range(3000)]
    assert abs(np.mean(np.array(picks) == 0) - 1 / 3) < 0.05
    row = np.array([-1.0, 0.0, 1.0])
    w = R.roulette_weights(row, floor=0.01)
    np.testing.assert_allclose(w, [0.01, 1.01, 2.01])
    counts = np.bincount([R.roulette(row, rng, floor=0.01) for _ in range(20000)], minlength=3) / 20000
    np.testing.assert_allclose(counts, w / w.sum(), atol=0.015)
    with pytest.raises(ValueError):
        R.roulette_weights(row, floor=0.0)
