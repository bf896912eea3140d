"""Disturbance torques delta(t) of Eq. (10) (mwomr_hil.plant.disturbance)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mwomr_hil.model import PAPER
from mwomr_hil.plant import Disturbance


def test_empty_is_zero() -> None:
    d = Disturbance()
    assert d.is_zero
    np.testing.assert_array_equal(d.torque(np.array([0.0, 1.0])), np.zeros((2, 4)))
    assert d.torque(0.5).shape == (4,)
    np.testing.assert_array_equal(d.bound(), np.zeros(4))


def test_constant_scalar_vector_and_wheels() -> None:
    d = Disturbance([{"type": "constant", "value": 0.1},
                     {"type": "constant", "value": [1.0, 2.0, 3.0, 4.0], "wheels": [2, 4]}])
    # wheel k: 0.1 + (value_k if k in {2, 4})
    np.testing.assert_allclose(d.torque(np.array([0.0, 7.0])),
                               [[0.1, 2.1, 0.1, 4.1]] * 2, atol=1e-15)
    np.testing.assert_allclose(d.bound(), [0.1, 2.1, 0.1, 4.1], atol=1e-15)


def test_sum_of_sinusoids_hand_values() -> None:
    d = Disturbance([
        {"type": "sinusoid", "amplitude": 0.2, "frequency_hz": 0.5},
        {"type": "sinusoid", "amplitude": [0.0, 0.1, 0.0, 0.1], "frequency_hz": 2.0,
         "phase": math.pi / 2},
    ])
    t = np.array([0.0, 0.5, 0.25])
    got = d.torque(t)
    # 0.2 sin(pi t) + [0, .1, 0, .1] cos(4 pi t)
    exp = np.array([[0.2 * math.sin(math.pi * ti) + a * math.cos(4 * math.pi * ti)
                     for a in (0.0, 0.1, 0.0, 0.1)] for ti in t])
    np.testing.assert_allclose(got, exp, atol=1e-15)
    # t = 0.5: 0.2 sin(pi/2) + 0.1 cos(2 pi) = 0.3 on wheels 2 and 4
    np.testing.assert_allclose(got[1], [0.2, 0.3, 0.2, 0.3], atol=1e-15)
    np.testing.assert_allclose(d.bound(), [0.2, 0.3, 0.2, 0.3], atol=1e-15)


def test_square_wave_duty() -> None:
    d = Disturbance([{"type": "square", "amplitude": 0.5, "frequency_hz": 1.0, "duty": 0.25}])
    t = np.array([0.0, 0.1, 0.24, 0.26, 0.9, 1.1, 2.3])
    # +a during the first quarter of each 1 s period, -a otherwise
    exp = np.array([0.5, 0.5, 0.5, -0.5, -0.5, 0.5, -0.5])
    np.testing.assert_allclose(d.torque(t), np.repeat(exp[:, None], 4, axis=1), atol=0)


def test_bump_rect_and_half_sine() -> None:
    d = Disturbance([{"type": "bump", "amplitude": 0.3, "start_s": 1.0, "duration_s": 0.5,
                      "wheels": [1]}])
    t = np.array([0.99, 1.0, 1.2, 1.4999, 1.5, 3.0])
    np.testing.assert_allclose(d.torque(t)[:, 0], [0, 0.3, 0.3, 0.3, 0, 0], atol=0)
    np.testing.assert_array_equal(d.torque(t)[:, 1:], np.zeros((6, 3)))
    hs = Disturbance([{"type": "bump", "amplitude": -0.2, "start_s": 2.0, "duration_s": 1.0,
                       "shape": "half_sine"}])
    # -0.2 sin(pi (t - 2) / 1): peak -0.2 at t = 2.5, 0 at the ends
    np.testing.assert_allclose(hs.torque(np.array([2.0, 2.5, 2.25]))[:, 2],
                               [0.0, -0.2, -0.2 * math.sin(math.pi / 4)], atol=1e-15)
    np.testing.assert_allclose(hs.bound(), [0.2] * 4)


def test_random_bounded_piecewise_constant_reproducible() -> None:
    comp = {"type": "random", "bound": [0.1, 0.2, 0.3, 0.4], "hold_s": 0.5}
    d = Disturbance([comp], seed=7)
    t = np.arange(0, 200.0, 0.05)
    v = d.torque(t)
    b = np.array([0.1, 0.2, 0.3, 0.4])
    assert np.all(np.abs(v) <= b)
    # constant within each 0.5 s hold interval (10 samples each), varying between them
    blocks = v.reshape(-1, 10, 4)
    np.testing.assert_array_equal(blocks, np.repeat(blocks[:, :1], 10, axis=1))
    assert np.unique(blocks[:, 0, 0]).size == blocks.shape[0]
    # uniform on [-b, b]: mean 0 (sd of the mean b/sqrt(3 * 400) ~ 0.03 b), spread ~ b/sqrt(3)
    u = blocks[:, 0, :] / b
    assert np.all(np.abs(u.mean(axis=0)) < 0.15)
    np.testing.assert_allclose(u.std(axis=0), 1 / math.sqrt(3), atol=0.06)
    # the four wheels are not copies of each other
    assert not np.allclose(u[:, 0], u[:, 1])
    # reproducible from the plant seed; another seed gives other values; own seed wins
    np.testing.assert_array_equal(Disturbance([comp], seed=7).torque(t), v)
    assert not np.allclose(Disturbance([comp], seed=8).torque(t), v)
    own = {**comp, "seed": 123}
    np.testing.assert_array_equal(Disturbance([own], seed=1).torque(t),
                                  Disturbance([own], seed=2).torque(t))
    np.testing.assert_allclose(d.bound(), b)


def test_pure_function_of_time_any_order() -> None:
    d = Disturbance([{"type": "random", "bound": 0.1, "hold_s": 0.3},
                     {"type": "sinusoid", "amplitude": 0.05, "frequency_hz": 1.3},
                     {"type": "square", "amplitude": 0.02, "frequency_hz": 0.7},
                     {"type": "bump", "amplitude": 0.4, "start_s": 0.5, "duration_s": 0.2}],
                    seed=3)
    t = np.linspace(0.0, 3.0, 301)
    whole = d.torque(t)
    perm = np.random.default_rng(0).permutation(t.size)
    np.testing.assert_array_equal(d.torque(t[perm]), whole[perm])
    for k in (0, 57, 300):
        np.testing.assert_array_equal(d.torque(float(t[k])), whole[k])


@pytest.mark.parametrize("comp", [
    {"type": "random", "bound": 0.02, "hold_s": 0.5, "seed": 3},
    {"type": "random", "bound": [0.01, 0.02, 0.03, 0.04], "hold_s": [0.1, 0.2, 0.3, 0.5]},
    {"type": "random", "bound": 0.02, "hold_s": 0.013, "wheels": [2, 3]}])
def test_random_at_one_time_is_the_array_value_bit_for_bit(comp: dict) -> None:
    # one time (the twin's accel, Eq. 8) hashes on Python ints, many times on uint64 arrays:
    # the same SplitMix64 bits, so the same floats, at negative times (int64 -> uint64 wrap)
    # and interval edges too
    d = Disturbance([comp], seed=7)
    t = np.concatenate([np.random.default_rng(1).uniform(-50.0, 500.0, 3000),
                        np.arange(0.0, 3.0, 0.0005), [-0.5, 0.0, 0.5, 1e6]])
    many = d.torque(t)
    for k in range(0, t.size, 3):
        one = d.torque(float(t[k]))
        assert one.shape == (4,) and np.array_equal(one, many[k]), (t[k], one, many[k])
    assert np.all(np.abs(many) <= np.asarray(comp["bound"]))  # Eq. (10): |delta| <= bound


def test_D_bound_eq20() -> None:
    d = Disturbance([{"type": "constant", "value": [0.1, 0.2, 0.3, 0.4]}])
    # Eq. (20): |D1|,|D2| <= sqrt2 * hypot(B1+B3, B2+B4) = sqrt2 * hypot(0.4, 0.6);
    # |D3| <= (0.1+0.2+0.3+0.4)/(L+W) = 1/0.19
    np.testing.assert_allclose(d.D_bound(PAPER),
                               [math.sqrt(2) * math.hypot(0.4, 0.6)] * 2 + [1.0 / 0.19])


@pytest.mark.parametrize("comps, needle", [
    ([{"type": "wave"}], "disturbances[0].type"),
    ([{"type": "constant", "value": 1}, {"type": "sinusoid", "amplitude": 1}],
     "disturbances[1]: type 'sinusoid' needs key 'frequency_hz'"),
    ([{"type": "constant", "value": 1, "amplitud": 2}], "unknown key 'amplitud'"),
    ([{"type": "constant", "value": [1, 2, 3]}], "disturbances[0].value"),
    ([{"type": "constant", "value": "big"}], "disturbances[0].value"),
    ([{"type": "constant", "value": float("nan")}], "finite"),
    ([{"type": "constant", "value": 1, "wheels": [0, 5]}], "disturbances[0].wheels"),
    ([{"type": "constant", "value": 1, "wheels": "1,2"}], "disturbances[0].wheels"),
    ([{"type": "random", "bound": 1, "hold_s": 0}], "disturbances[0].hold_s"),
    ([{"type": "random", "bound": -1, "hold_s": 1}], "disturbances[0].bound"),
    ([{"type": "square", "amplitude": 1, "frequency_hz": 1, "duty": 1.5}],
     "disturbances[0].duty"),
    ([{"type": "sinusoid", "amplitude": 1, "frequency_hz": -1}], "frequency_hz"),
    ([{"type": "bump", "amplitude": 1, "start_s": 0, "duration_s": 1, "shape": "tri"}],
     "disturbances[0].shape"),
    ([{"type": "random", "bound": 1, "hold_s": 1, "seed": 1.5}], "disturbances[0].seed"),
    (["constant"], "disturbances[0]"),
])
def test_bad_input_names_component_and_key(comps: list, needle: str) -> None:
    with pytest.raises(ValueError) as exc:
        Disturbance(comps)
    assert needle in str(exc.value)


def test_single_mapping_rejected() -> None:
    with pytest.raises(ValueError, match="list of components"):
        Disturbance({"type": "constant", "value": 1})  # type: ignore[arg-type]
