"""The EKF: steps against hand-computed values, Jacobians, gating, late/invalid inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mwomr_hil.estimation.ekf import Ekf, EkfConfig, chi2_quantile
from mwomr_hil.model import rot

# sigma of [x, y, theta, vx, vy, omega, b_g]
SIG = (0.1, 0.1, 0.1, 0.2, 0.2, 0.2, 0.01)


def make(**kw: object) -> Ekf:
    cfg = EkfConfig(**{"accel_noise": 1.0, "angular_accel_noise": 1.0, "gyro_bias_walk": 0.0,
                       "initial_sigma": SIG, **kw})
    e = Ekf(cfg)
    e.initialise(0, (0.0, 0.0, 0.0))
    return e


@pytest.mark.parametrize("p,dof,x", [(0.95, 1, 3.841459), (0.99, 1, 6.634897),
                                     (0.95, 2, 5.991465), (0.9999, 3, 21.107513),
                                     (0.999, 6, 22.457744)])
def test_chi2_quantile_matches_tables(p: float, dof: int, x: float) -> None:
    # values from the standard chi-square table (e.g. NIST/SEMATECH e-Handbook 1.3.6.7.4)
    assert chi2_quantile(p, dof) == pytest.approx(x, abs=1e-5)
    assert math.isinf(chi2_quantile(1.0, 3))


def test_one_dimensional_predict_and_update_by_hand() -> None:
    """x axis only (the x/vx block is decoupled from y and theta when only x is fused).

    P0 = diag(0.1^2, 0.2^2) for (x, vx); predict dt = 0.1 s with q = 1 m^2/s^3:
      Pxx = 0.01 + 0.1^2 * 0.04 + 1 * 0.1^3/3 = 0.0107333...
      Pxv = 0.1 * 0.04 + 1 * 0.1^2/2            = 0.009
      Pvv = 0.04 + 1 * 0.1                       = 0.14
    fix z = 0.05 m, R = 0.01^2:  S = 0.0108333..., K = [Pxx, Pxv] / S = [0.990769, 0.830769]
      x = 0.0495385, vx = 0.0415385
      Pxx+ = Pxx R / S = 9.90769e-5, Pxv+ = Pxv R / S = 8.30769e-5,
      Pvv+ = Pvv - Pxv^2 / S = 0.1325231
    """
    e = make()
    r = e.update_pose(100_000_000, (0.05, 0.0, 0.0), (1e-4, 1e-4, 1e-4), fuse=("x",))
    assert r.status == "accepted"
    S = 0.0107333333333 + 1e-4
    assert r.mahalanobis2 == pytest.approx(0.05 ** 2 / S, rel=1e-9)
    np.testing.assert_allclose(e.x[[0, 3]], [0.0495384615, 0.0415384615], rtol=1e-8)
    np.testing.assert_allclose(e.P[0, 0], 9.907692308e-5, rtol=1e-8)
    np.testing.assert_allclose(e.P[0, 3], 8.307692308e-5, rtol=1e-8)
    np.testing.assert_allclose(e.P[3, 3], 0.1325230769, rtol=1e-8)
    # the y and theta blocks only saw the prediction
    assert e.x[1] == 0.0 and e.P[1, 1] == pytest.approx(0.01 + 0.01 * 0.04 + 1e-3 / 3)
    assert e.P[0, 1] == 0.0


def test_gyro_update_by_hand() -> None:
    """h = omega + b_g: S = P_ww + P_bb + R (no prediction: same stamp).
    P_ww = 0.04, P_bb = 1e-4, R = 1e-6: S = 0.040101; z = 0.1 rad/s:
      omega = 0.04 / S * 0.1 = 0.0997481, b_g = 1e-4 / S * 0.1 = 2.49370e-4,
      P_ww+ = 0.04 - 0.04^2 / S = 9.97481e-4 ... and P_wb+ = -0.04 * 1e-4 / S."""
    e = make()
    r = e.update_gyro(0 + 1, 0.1, 1e-6)  # 1 ns later: the prediction is negligible
    assert r.status == "accepted"
    S = 0.04 + 1e-4 + 1e-6
    np.testing.assert_allclose(e.x[5], 0.04 / S * 0.1, rtol=1e-6)
    np.testing.assert_allclose(e.x[6], 1e-4 / S * 0.1, rtol=1e-6)
    np.testing.assert_allclose(e.P[5, 5], 0.04 - 0.04 ** 2 / S, rtol=1e-6)
    np.testing.assert_allclose(e.P[5, 6], -0.04 * 1e-4 / S, rtol=1e-6)


def test_fused_omega_odometry_and_gyro_by_hand() -> None:
    """Odometry (fusing only its omega row) and the gyro at one stamp, in one update
    (``odom_gyro``): on (omega, b_g), H = [[1, 0], [1, 1]], P = diag(0.04, 1e-4),
    R = diag(1e-4, 1e-6), z = (0.1, 0.1) (1 ns after the start: no prediction):
      S = H P H^T + R = [[0.0401, 0.04], [0.04, 0.040101]], det S = 8.0501e-6,
      K = P H^T S^-1 = [[0.04 * 1.01e-4, 0.04 * 1e-4], [-1e-4 * 0.04, 1e-4 * 0.0401]] / det S
        = [[0.5018571, 0.4968882], [-0.4968882, 0.4981305]],
      omega = 0.1 (0.5018571 + 0.4968882) = 0.09987454, b_g = 0.1 (0.4981305 - 0.4968882)
        = 1.2422e-4,  P+ = (I - K H) P: P_ww = 5.018571e-5, P_wb = -4.968882e-5."""
    e = make()
    r = e.update_odometry_gyro(1, (0.0, 0.0, 0.1), (1.0, 1.0, 1e-4), 0.1, 1e-6,
                               fuse=("omega",))
    assert r.status == "accepted" and r.parts == ("accepted", "accepted")
    np.testing.assert_allclose(e.x[[5, 6]], [0.09987454, 1.2422e-4], rtol=1e-4)
    np.testing.assert_allclose(e.P[5, 5], 5.018571e-5, rtol=1e-6)
    np.testing.assert_allclose(e.P[5, 6], -4.968882e-5, rtol=1e-6)
    assert e.counters["odom.accepted"] == 1 and e.counters["gyro.accepted"] == 1


def test_fused_update_equals_the_two_updates_in_sequence() -> None:
    """R is block-diagonal (the encoders and the gyro are independent), so one stacked update
    equals the odometry update followed by the gyro update at the same stamp (the gyro row
    is linear; the odometry Jacobian is taken at the same prior in both)."""
    rng = np.random.default_rng(3)
    R = np.array([[1e-4, 2e-5, 1e-5], [2e-5, 2e-4, -1e-5], [1e-5, -1e-5, 3e-4]])
    a, b = make(), make()
    for e in (a, b):
        e.x = np.array([0.1, -0.2, 0.5, 0.1, 0.05, 0.2, 0.0])
    for k in range(1, 60):
        t = k * 10_000_000
        z, g = rng.normal(0, 0.1, 3), float(rng.normal(0.2, 0.01))
        a.update_odometry(t, z, R)
        a.update_gyro(t, g, 1e-6)
        assert b.update_odometry_gyro(t, z, R, g, 1e-6).accepted
    np.testing.assert_allclose(b.x, a.x, rtol=0, atol=1e-13)
    np.testing.assert_allclose(b.P, a.P, rtol=0, atol=1e-15)
    assert np.array_equal(b.P, b.P.T)


def test_fused_update_gates_each_block_on_its_own() -> None:
    """A gyro outlier is gated while the odometry of the same stamp is fused: the result is
    the odometry update alone."""
    a, b = make(), make()
    R = np.diag([1e-4, 1e-4, 1e-4])
    a.update_odometry(1, (0.01, 0.02, 0.0), R, gate_probability=0.999)
    r = b.update_odometry_gyro(1, (0.01, 0.02, 0.0), R, 5.0, 1e-6, gate_probability=0.999,
                               gyro_gate_probability=0.999)  # 5 rad/s: 25 sigma off
    assert r.parts == ("accepted", "gated") and r.accepted
    assert b.counters["gyro.gated"] == 1 and b.counters["odom.accepted"] == 1
    np.testing.assert_allclose(b.x, a.x, rtol=0, atol=1e-15)
    np.testing.assert_allclose(b.P, a.P, rtol=0, atol=1e-17)


def test_odometry_jacobian_matches_finite_differences() -> None:
    """h(X) = [Theta(theta)^T [vx, vy], omega] (Eqs. 2-3); the EKF's H vs central
    differences, at a non-trivial state."""
    e = make()
    e.x = np.array([0.3, -0.2, 0.7, 0.12, -0.05, 0.3, 0.0])

    def h(x: np.ndarray) -> np.ndarray:
        return np.concatenate([rot(x[2])[:2, :2].T @ x[3:5], [x[5]]])

    # the H the filter uses: S = H P H^T + R, so recover H from a unit P probe
    eps = 1e-6
    Hn = np.array([(h(e.x + eps * d) - h(e.x - eps * d)) / (2 * eps) for d in np.eye(7)]).T
    th, vx, vy = 0.7, 0.12, -0.05
    c, s = math.cos(th), math.sin(th)
    H = np.zeros((3, 7))
    H[0, 2:5] = [-s * vx + c * vy, c, s]
    H[1, 2:5] = [-c * vx - s * vy, -s, c]
    H[2, 5] = 1.0
    np.testing.assert_allclose(H, Hn, atol=1e-8)
    # and the filter agrees: with P = I the innovation covariance is H H^T + R
    e.P = np.eye(7)
    before = e.x.copy()
    z = h(before) + np.array([0.01, 0.0, 0.0])
    e.update_odometry(e.t_ns, z, np.eye(3) * 1e-2)
    # K = H^T (H H^T + R)^-1, dx = K nu
    K = H.T @ np.linalg.inv(H @ H.T + np.eye(3) * 1e-2)
    np.testing.assert_allclose(e.x - before, K @ (z - h(before)), atol=1e-12)


def test_odometry_drives_the_pose_in_the_global_frame() -> None:
    """Body velocity (0, 0.1, 0) at theta = pi/2: forward is (-sin, cos) = (-1, 0) (spec
    section 1), so after 1 s of odometry the pose moved about 0.1 m along -X."""
    e = Ekf(EkfConfig())
    e.initialise(0, (0.0, 0.0, math.pi / 2), sigma=(1e-3, 1e-3, 1e-4, 0.1, 0.1, 0.1, 1e-4))
    for k in range(1, 101):
        e.update_odometry(k * 10_000_000, (0.0, 0.1, 0.0), np.diag([1e-6, 1e-6, 1e-6]))
    est = e.estimate()
    np.testing.assert_allclose(est.velocity, [-0.1, 0.0, 0.0], atol=1e-3)
    assert est.pose[0] == pytest.approx(-0.1, abs=3e-3) and abs(est.pose[1]) < 1e-3


def test_joseph_form_keeps_covariance_symmetric_positive() -> None:
    e = make()
    rng = np.random.default_rng(0)
    for k in range(1, 2001):
        t = k * 5_000_000
        if k % 2:
            e.update_odometry(t, rng.normal(0, 0.1, 3), np.diag([1e-6, 1e-6, 1e-6]))
        else:
            e.update_gyro(t, rng.normal(0, 0.1), 1e-10)  # very precise: stresses the update
        if k % 20 == 0:
            e.update_pose(t, rng.normal(0, 0.1, 3), np.diag([1e-8, 1e-8, 1e-8]),
                          gate_probability=1.0)
    assert np.array_equal(e.P, e.P.T)
    assert np.linalg.eigvalsh(e.P).min() > 0


def test_outlier_pose_fix_is_gated_and_counted() -> None:
    e = make(initial_sigma=(0.005, 0.005, 0.005, 0.01, 0.01, 0.01, 0.001))
    before = e.x.copy()
    r = e.update_pose(1_000_000, (0.5, 0.0, 0.0), np.diag([1e-4] * 3), gate_probability=0.9999)
    assert r.status == "gated" and r.mahalanobis2 > r.threshold == pytest.approx(21.1075, 1e-4)
    np.testing.assert_array_equal(e.x[:6], before[:6] + 0.0)
    assert e.counters["pose.gated"] == 1
    # a consistent fix passes
    r = e.update_pose(2_000_000, (0.004, 0.0, 0.0), np.diag([1e-4] * 3), gate_probability=0.9999)
    assert r.status == "accepted" and e.counters["pose.accepted"] == 1


def test_reset_after_consecutive_gated_fixes() -> None:
    e = make(initial_sigma=(0.005, 0.005, 0.005, 0.01, 0.01, 0.01, 0.001), reset_after_gated=3)
    for k in range(1, 4):
        assert e.update_pose(k * 100_000_000, (1.0, 0.0, 0.0), np.diag([1e-4] * 3),
                             gate_probability=0.9999).status == "gated"
    r = e.update_pose(4 * 100_000_000, (1.0, 0.0, 0.0), np.diag([1e-4] * 3),
                      gate_probability=0.9999)
    assert r.status == "reset" and e.x[0] == pytest.approx(1.0)
    assert e.P[0, 0] == pytest.approx(1e-4) and e.P[0, 3] == 0.0


def _feed(e: Ekf, items: list[tuple]) -> None:
    for kind, t, z in items:
        if kind == "odom":
            e.update_odometry(t, z, np.diag([1e-4, 1e-4, 1e-4]))
        elif kind == "gyro":
            e.update_gyro(t, z, 1e-6)
        else:
            e.update_pose(t, z, np.diag([1e-4, 1e-4, 1e-4]))


def test_late_measurement_replayed_equals_in_order() -> None:
    rng = np.random.default_rng(1)
    items = [("odom", k * 10_000_000, rng.normal(0, 0.1, 3)) for k in range(1, 30)]
    items += [("gyro", k * 10_000_000 + 5_000_000, float(rng.normal(0, 0.1)))
              for k in range(1, 30)]
    fix = ("pose", 150_000_000, np.array([0.01, -0.02, 0.03]))
    in_order = sorted(items + [fix], key=lambda i: i[1])
    a, b = make(), make()
    _feed(a, in_order)
    _feed(b, sorted(items, key=lambda i: i[1]))  # the fix arrives after everything else
    _feed(b, [fix])
    assert b.counters["pose.late_replayed"] == 1 and b.counters["replayed_updates"] > 0
    np.testing.assert_allclose(b.x, a.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.P, a.P, rtol=0, atol=1e-15)
    # pose_at a past stamp comes from the history
    pa = b.pose_at(150_000_000)
    assert pa is not None and np.all(np.isfinite(pa[0]))


def test_too_late_measurement_dropped_and_counted() -> None:
    e = make(history_s=0.1)
    for k in range(1, 60):
        e.update_odometry(k * 10_000_000, (0.0, 0.0, 0.0), np.diag([1e-4] * 3))
    before = (e.x.copy(), e.P.copy())
    r = e.update_pose(200_000_000, (0.0, 0.0, 0.0), np.diag([1e-4] * 3))  # 0.39 s late
    assert r.status == "late_dropped" and e.counters["pose.late_dropped"] == 1
    np.testing.assert_array_equal(e.x, before[0])
    np.testing.assert_array_equal(e.P, before[1])


@pytest.mark.parametrize("z,R,why", [
    ((math.nan, 0.0, 0.0), np.eye(3), "non_finite"),
    ((math.inf, 0.0, 0.0), np.eye(3), "non_finite"),
    ((0.0, 0.0), np.eye(3), "shape"),
    ((0.0, 0.0, 0.0), np.eye(2), "shape"),
    ((0.0, 0.0, 0.0), -np.eye(3), "covariance_not_positive_definite"),
    ((0.0, 0.0, 0.0), [[1, 2, 0], [2, 1, 0], [0, 0, 1]], "covariance_not_positive_definite"),
    ("abc", np.eye(3), "type"),
    (None, np.eye(3), "type"),
])
def test_invalid_measurements_dropped_and_counted(z: object, R: object, why: str) -> None:
    e = make()
    before = (e.x.copy(), e.P.copy(), e.t_ns)
    r = e.update_pose(10_000_000, z, R)  # type: ignore[arg-type]
    assert r.status == "invalid"
    assert e.counters["pose.invalid"] == 1 and e.counters[f"pose.invalid.{why}"] == 1
    np.testing.assert_array_equal(e.x, before[0])
    assert e.t_ns == before[2]


def test_out_of_order_stamp_of_one_source_dropped() -> None:
    e = make()
    assert e.update_gyro(20_000_000, 0.0, 1e-6).accepted
    assert e.update_gyro(20_000_000, 0.0, 1e-6).status == "out_of_order"
    assert e.update_gyro(10_000_000, 0.0, 1e-6).status == "out_of_order"
    assert e.counters["gyro.out_of_order"] == 2
    assert e.update_gyro("soon", 0.0, 1e-6).status == "invalid"  # type: ignore[arg-type]


def test_missing_measurements_grow_the_covariance() -> None:
    e = make()
    p0 = e.estimate(0).covariance[0, 0]
    p1 = e.estimate(1_000_000_000).covariance[0, 0]
    p2 = e.estimate(2_000_000_000).covariance[0, 0]
    assert p0 < p1 < p2
    # estimate() does not change the filter
    assert e.t_ns == 0 and e.P[0, 0] == p0


def test_config_validation() -> None:
    assert EkfConfig().validate("estimator") == []
    errs = EkfConfig(accel_noise=-1.0, initial_sigma=(1.0,), reset_after_gated=-1).validate("e")
    assert len(errs) == 3 and any("initial_sigma" in m for m in errs)
