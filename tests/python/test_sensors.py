"""Tests of hil_sim.sensors.SensorModel."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil_sim.plants.constraints import PlantConfigError
from hil_sim.sensors import SensorModel


def test_default_is_identity() -> None:
    s = SensorModel(3)
    for k in range(10):
        x = np.array([k, -2.0 * k, 0.1 * k])
        assert np.array_equal(s.apply(x), x)


@given(k=st.integers(min_value=0, max_value=12))
@settings(max_examples=25, deadline=None)
def test_latency_delays_exactly_k_ticks(k: int) -> None:
    s = SensorModel(2, latency_ticks=k)
    inputs = [np.array([float(t), 100.0 + t]) for t in range(40)]
    outputs = [s.apply(x) for x in inputs]
    for t, out in enumerate(outputs):
        expected = inputs[max(t - k, 0)]  # before k samples exist the first one is repeated
        assert np.array_equal(out, expected)


def test_per_channel_latency() -> None:
    s = SensorModel(2, latency_ticks=[0, 3])
    outs = [s.apply([t, t]) for t in range(10)]
    assert [o[0] for o in outs] == list(range(10))
    assert [o[1] for o in outs] == [0, 0, 0, 0, 1, 2, 3, 4, 5, 6]


def test_reset_empties_fifo() -> None:
    s = SensorModel(1, latency_ticks=2)
    for t in range(5):
        s.apply([t])
    s.reset()
    assert s.apply([42.0])[0] == 42.0


def test_quantisation() -> None:
    step = 2 * np.pi / 2048  # a 2048 count/rev encoder
    s = SensorModel(2, quant_step=[0.001, step])
    rng = np.random.default_rng(0)
    for _ in range(200):
        x = rng.uniform(-3, 3, 2)
        y = s.apply(x)
        assert np.all(np.abs(y - x) <= np.array([0.001, step]) / 2 + 1e-12)
        assert np.allclose(y / np.array([0.001, step]), np.round(y / np.array([0.001, step])))


def test_same_seed_same_noise_and_different_seed_different_noise() -> None:
    x = np.zeros(4)
    a = [SensorModel(4, noise_std=0.1, seed=5).apply(x) for _ in range(1)]
    s1, s2, s3 = (SensorModel(4, noise_std=0.1, seed=q) for q in (5, 5, 6))
    r1 = np.array([s1.apply(x) for _ in range(100)])
    r2 = np.array([s2.apply(x) for _ in range(100)])
    r3 = np.array([s3.apply(x) for _ in range(100)])
    assert np.array_equal(r1, r2)
    assert np.array_equal(r1[0], a[0])
    assert not np.array_equal(r1, r3)
    s1.reset(seed=6)
    assert np.array_equal(np.array([s1.apply(x) for _ in range(100)]), r3)


def test_noise_std_per_channel() -> None:
    std = np.array([0.01, 0.5, 0.0])
    s = SensorModel(3, noise_std=std, seed=1)
    r = np.array([s.apply(np.ones(3)) for _ in range(5000)])
    assert np.allclose(r.std(axis=0), std, rtol=0.05)
    assert np.all(r[:, 2] == 1.0)


def test_rejects_bad_config() -> None:
    with pytest.raises(ValueError):
        SensorModel(2, noise_std=[-1.0, 0.0])
    with pytest.raises(ValueError):
        SensorModel(2, latency_ticks=1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        SensorModel(2).apply([1.0, 2.0, 3.0])


def test_the_callers_array_is_never_changed_and_the_parameters_are_read_only() -> None:
    m = SensorModel(3, noise_std=[0.1, 0.0, 0.2], quant_step=[0.0, 0.5, 0.0], latency_ticks=[0, 1, 0], seed=3)
    x = np.array([0.26, 0.74, -1.0])
    for _ in range(3):
        out = m.apply(x)
        assert out is not x
        assert x.tolist() == [0.26, 0.74, -1.0]
        out[:] = 99.0  # the result is the caller's: changing it does not reach the latency line
    assert m.apply(x)[1] == 0.5  # one tick late: the 0.74 fed before, quantised, not the 99 written into a result
    with pytest.raises(ValueError):
        m.noise_std[0] = 1.0  # in place: refused (the flags the model keeps would go stale)
    m.noise_std = 0.0  # replaced: checked, and the model follows
    m.quant_step = None
    assert m.apply(x).tolist() == x.tolist()
    with pytest.raises(PlantConfigError):
        m.noise_std = [-1.0, 0.0, 0.0]
