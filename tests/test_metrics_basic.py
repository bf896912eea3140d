"""Trial metrics and gates (mwomr_hil.experiment.metrics) on a hand-made series.

Every expected number is computed by hand in the comments (spec section 6.2 definitions:
RMSE = sqrt(mean e^2) over the N samples, MAXE = max |e|).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mwomr_hil.experiment.metrics import (band_entry_time, compute_metrics, controller_eps,
                                          evaluate_gates)
from mwomr_hil.experiment.result import TrialResult
from mwomr_hil.experiment.spec import ControllerSpec, Gates, MetricWindow, TrialSpec
from mwomr_hil.trajectory import make_trajectory


def _result() -> TrialResult:
    t = np.array([0.0, 0.1, 0.2, 0.3])
    ref = np.zeros((4, 3))
    ref[:, 2] = 3.1
    truth = np.zeros((4, 3))
    truth[:, 0] = [0.03, -0.04, 0.0, 0.0]  # e_x
    truth[:, 1] = 0.02  # e_y
    truth[:, 2] = -3.1  # e_theta = -6.2, wrapped: 2 pi - 6.2 = 0.0831853...
    u = np.array([[1.0, 0, 0, 0], [3.0, 0, 0, 0], [2.0, 0, 0, -7.0], [2.0, 0, 0, -7.0]])
    u_cmd = u.copy()
    u_cmd[2:, 3] = -9.0  # clipped to -7 by the actuator
    z3 = np.zeros((4, 3))
    return TrialResult(name="hand", controller="test", t=t, truth=truth, ref=ref,
                       ref_v=z3.copy(), est=truth.copy(), u_cmd=u_cmd, u=u, s=z3.copy(),
                       k_hat=z3.copy(), phase=np.zeros((4, 3), dtype=int), u_max=7.0)


def _trial(windows: tuple = (MetricWindow("whole"),), params: dict | None = None,
           gates: Gates | None = None) -> TrialSpec:
    return TrialSpec(name="hand", controller=ControllerSpec("bfanftsmc", params=params or {}),
                     trajectory=make_trajectory("hold"), control_rate_hz=10.0, duration_s=0.4,
                     windows=windows, gates=gates)


E_TH = 2 * math.pi - 6.2  # wrapped theta error [rad]


def test_whole_trial_rmse_maxe() -> None:
    m = compute_metrics(_result(), _trial())
    # x: sqrt((0.03^2 + 0.04^2 + 0 + 0) / 4) = sqrt(0.0025/4) = 0.025; max 0.04
    assert m["x"]["rmse"] == pytest.approx(0.025, abs=1e-15)
    assert m["x"]["maxe"] == pytest.approx(0.04, abs=1e-15)
    # y: constant 0.02
    assert m["y"]["rmse"] == pytest.approx(0.02, abs=1e-15)
    assert m["y"]["maxe"] == pytest.approx(0.02, abs=1e-15)
    # theta: wrapped to (-pi, pi], constant 0.0831853 rad
    assert m["theta"]["rmse"] == pytest.approx(E_TH, abs=1e-12)
    assert m["theta"]["maxe"] == pytest.approx(E_TH, abs=1e-12)
    assert m["samples"] == 4
    assert m["duration_s"] == pytest.approx(0.4)  # N Ts = 4 * 0.1 s
    assert all(isinstance(m[ax]["rmse"], float) for ax in ("x", "y", "theta"))


def test_windows() -> None:
    m = compute_metrics(_result(), _trial(windows=(
        MetricWindow("whole"), MetricWindow("early", 0.0, 0.1), MetricWindow("late", 0.15),
        MetricWindow("none", 5.0))))
    assert m["windows"]["whole"]["x"] == m["x"]
    # early = samples t = 0, 0.1 (end inclusive): x rmse sqrt((9 + 16)e-4 / 2) = 0.0353553
    assert m["windows"]["early"]["x"]["rmse"] == pytest.approx(math.sqrt(0.0025 / 2), abs=1e-15)
    assert m["windows"]["early"]["x"]["maxe"] == pytest.approx(0.04, abs=1e-15)
    # late = t = 0.2, 0.3: e_x = 0
    assert m["windows"]["late"]["x"] == {"rmse": 0.0, "maxe": 0.0}
    assert m["windows"]["late"]["y"]["rmse"] == pytest.approx(0.02, abs=1e-15)
    assert m["windows"]["none"]["x"] == {"rmse": None, "maxe": None}


def test_u_statistics() -> None:
    m = compute_metrics(_result(), _trial())["u"]
    # max |u| over all wheels: 7 V (wheel 4)
    assert m["max_abs"] == 7.0
    assert m["per_wheel"]["max_abs"] == [3.0, 0.0, 0.0, 7.0]
    # TV: wheel 1 |3-1| + |2-3| + |2-2| = 3 V, wheel 4 |-7-0| = 7 V; total 10 V over the
    # span t[3] - t[0] = 0.3 s -> 33.33 V/s; per wheel [10, 0, 0, 23.33] V/s
    assert m["tv"] == pytest.approx(10.0 / 0.3, rel=1e-14)
    np.testing.assert_allclose(m["per_wheel"]["tv"], [3 / 0.3, 0.0, 0.0, 7 / 0.3], rtol=1e-14)
    # |u_cmd| >= 7 V in 2 of 16 (sample, wheel) pairs (wheel 4 at samples 2 and 3: -9 V)
    assert m["saturated_fraction"] == pytest.approx(2 / 16)
    assert m["per_wheel"]["saturated_fraction"] == [0.0, 0.0, 0.0, 0.5]


def test_saturation_counts_exact_limit_and_nonfinite() -> None:
    r = _result()
    r.u_cmd[0] = [7.0, -7.0, float("nan"), 6.999]
    m = compute_metrics(r, _trial())["u"]
    # pairs at/over the limit: 7, -7, NaN (sample 0) + two -9 (wheel 4) = 5 of 16
    assert m["saturated_fraction"] == pytest.approx(5 / 16)


def test_band_entry_times() -> None:
    # paper eps (0.015, 0.015, 0.07): 2 eps = 0.03 m, 0.03 m, 0.14 rad
    m = compute_metrics(_result(), _trial())
    assert m["band_eps"] == [0.015, 0.015, 0.07]
    # x: |0.03| is not < 0.03, |0.04| no, then 0, 0 -> inside from t = 0.2 s to the end
    assert m["band"]["x"] == pytest.approx(0.2)
    assert m["band"]["y"] == 0.0  # 0.02 < 0.03 throughout
    assert m["band"]["theta"] == 0.0  # 0.083 < 0.14
    # eps from the controller params (scalar broadcast): 2 eps = 0.02, |e_y| = 0.02 never inside
    m = compute_metrics(_result(), _trial(params={"eps": 0.01}))
    assert m["band_eps"] == [0.01, 0.01, 0.01]
    assert m["band"]["y"] is None
    assert m["band"]["theta"] is None  # 0.083 > 0.02
    assert m["band"]["x"] == pytest.approx(0.2)


def test_band_entry_time_leaves_and_returns() -> None:
    t = np.arange(6) * 1.0
    assert band_entry_time(t, np.array([0.0, 0.5, 0.0, 0.5, 0.0, 0.0]), 0.1) == 4.0
    assert band_entry_time(t, np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.5]), 0.1) is None
    assert band_entry_time(np.zeros(0), np.zeros(0), 0.1) is None


def test_bad_eps_rejected() -> None:
    with pytest.raises(ValueError, match="eps"):
        controller_eps(_trial(params={"eps": [0.1, -1, 0.1]}))


def test_gates_pass_and_fail_with_reasons() -> None:
    r = _result()
    g = Gates(after_s=0.15, maxe={"x": 0.001, "y": 0.01}, rmse={"theta": 0.1})
    trial = _trial(gates=g)
    m = compute_metrics(r, trial)
    # over t >= 0.15 (samples 2, 3): e_x = 0 <= 0.001 ok; e_y = 0.02 > 0.01 fails;
    # theta rmse 0.083 <= 0.1 ok
    assert m["gated"]["after_s"] == 0.15
    passed, reasons = evaluate_gates(m, r, g)
    assert passed is False
    # in report.md's units: 0.02 m = 20 mm against 0.01 m = 10 mm
    assert reasons == ["maxe y = 20 mm > 10 mm (t >= 0.15 s)"]
    ok = Gates(after_s=0.15, maxe={"x": 0.001, "y": 0.03}, rmse={"theta": 0.1})
    assert evaluate_gates(m, r, ok) == (True, [])
    # the same when the metrics carry no precomputed gated window
    assert evaluate_gates({}, r, ok) == (True, [])
    assert evaluate_gates(m, r, None) == (None, [])


def test_gates_faulted_or_empty_fail() -> None:
    r = _result()
    r.faulted = "controller raised at t = 0.3 s"
    passed, reasons = evaluate_gates({}, r, Gates(after_s=0.0, maxe={"x": 1.0}))
    assert passed is False and "faulted" in reasons[0]
    r.faulted = None
    passed, reasons = evaluate_gates({}, r, Gates(after_s=10.0, maxe={"x": 1.0}))
    assert passed is False and "no samples" in reasons[0]
    with pytest.raises(ValueError, match="unknown axis 'z'"):
        evaluate_gates({}, r, Gates(maxe={"z": 1.0}))


def test_empty_result_metrics_are_none() -> None:
    r = _result()
    for name in ("t", "truth", "ref", "ref_v", "est", "u_cmd", "u", "s", "k_hat", "phase"):
        setattr(r, name, getattr(r, name)[:0])
    m = compute_metrics(r, _trial())
    assert m["x"] == {"rmse": None, "maxe": None}
    assert m["u"]["max_abs"] is None and m["band"]["x"] is None and m["samples"] == 0
