"""The compiled kernels (mwomr_hil.estimation._kernels) against the formulas written out in
numpy here: the EKF's prediction, correction (Joseph form), the odometry + gyro update with
its per-block gates, and the scan fit's association and moments.

The references are the textbook expressions (module docstring of ekf.py: F, Q, Eqs. 1-3 for
h(X); lidar_loc.py: point-to-segment association, residual r = n . (p - a), moments
sum w M M^T), evaluated by numpy; the kernels sum in another order, so the tolerance is a few
ulps of the magnitudes involved (rtol 1e-12)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mwomr_hil.estimation import _kernels as k

RTOL, ATOL = 1e-12, 1e-15


def spd(n: int, rng: np.random.Generator, scale: float = 1e-3) -> np.ndarray:
    A = rng.normal(size=(n, n))
    return scale * (A @ A.T + n * np.eye(n))


def FQ(dt: float, qa: float, qw: float, qb: float) -> tuple[np.ndarray, np.ndarray]:
    F = np.eye(7)
    F[0, 3] = F[1, 4] = F[2, 5] = dt
    Q = np.zeros((7, 7))
    for i, q in ((0, qa), (1, qa), (2, qw)):
        Q[i, i] = q * dt ** 3 / 3
        Q[i, i + 3] = Q[i + 3, i] = q * dt ** 2 / 2
        Q[i + 3, i + 3] = q * dt
    Q[6, 6] = qb * dt
    return F, Q


def odom_H(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """h(X) of the odometry rows (Eqs. 1-3: body velocity = Theta(theta)^T [vx, vy], omega)
    and the gyro row (omega + b_g), and the Jacobian (4 x 7)."""
    th, vx, vy, w, b = x[2:7]
    c, s = math.cos(th), math.sin(th)
    h = np.array([c * vx + s * vy, -s * vx + c * vy, w, w + b])
    H = np.zeros((4, 7))
    H[0, 2:5] = [-s * vx + c * vy, c, s]
    H[1, 2:5] = [-c * vx - s * vy, -s, c]
    H[2, 5] = 1.0
    H[3, 5] = H[3, 6] = 1.0
    return h, H


def kalman(x: np.ndarray, P: np.ndarray, H: np.ndarray, R: np.ndarray, nu: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray, float]:
    S = H @ P @ H.T + R
    Si = np.linalg.inv(S)
    K = P @ H.T @ Si
    A = np.eye(7) - K @ H
    return x + K @ nu, A @ P @ A.T + K @ R @ K.T, float(nu @ Si @ nu)


@pytest.fixture
def state() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(7)
    x = np.array([0.3, -0.2, 0.7, 0.15, -0.05, 0.2, 0.002])
    return x, spd(7, rng)


def test_predict_is_F_P_Ft_plus_Q(state: tuple) -> None:
    x, P = state
    F, Q = FQ(0.01, 1.0, 4.0, 1e-8)
    xn, Pn = k.predict(x, P, 0.01, 1.0, 4.0, 1e-8)
    np.testing.assert_allclose(xn, F @ x, rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(Pn, F @ P @ F.T + Q, rtol=RTOL, atol=ATOL)
    assert np.array_equal(Pn, Pn.T)  # exactly symmetric
    assert xn is not x and Pn is not P


def test_pose_output_is_the_pose_block_of_the_prediction(state: tuple) -> None:
    x, P = state
    xn, Pn = k.predict(x, P, 0.02, 1.0, 4.0, 1e-8)
    pose, vel, C = k.pose_output(x, P, 0.02, 1.0, 4.0)
    np.testing.assert_allclose(pose, xn[0:3], rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(vel, x[3:6], rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(C, Pn[0:3, 0:3], rtol=RTOL, atol=ATOL)


def test_innovate_and_correct_are_the_kalman_update_in_joseph_form(state: tuple) -> None:
    x, P = state
    rng = np.random.default_rng(3)
    H = rng.normal(size=(3, 7))
    R = spd(3, rng, 1e-4)
    nu = rng.normal(size=3) * 1e-2
    PHt, Si, d2, ok = k.innovate(P, H, R, nu)
    assert ok
    xr, Pr, d2r = kalman(x, P, H, R, nu)
    assert d2 == pytest.approx(d2r, rel=1e-10)
    xn, Pn = k.correct(x, P, H, R, nu, PHt, Si)
    np.testing.assert_allclose(xn, xr, rtol=1e-10, atol=1e-15)
    np.testing.assert_allclose(Pn, 0.5 * (Pr + Pr.T), rtol=1e-9, atol=1e-15)
    assert np.array_equal(Pn, Pn.T)


def test_innovate_refuses_a_covariance_that_is_not_positive_definite(state: tuple) -> None:
    x, P = state
    H = np.zeros((1, 7))  # S = H P H^T + R = R
    for bad in (-1.0, 0.0, math.nan):
        assert not k.innovate(P, H, np.array([[bad]]), np.zeros(1))[3]
    assert not k.innovate(P, np.eye(7)[:1], np.array([[1e-4]]), np.array([math.inf]))[3]


@pytest.mark.parametrize("gates,code", [((math.inf, math.inf), k.OG_BOTH),
                                        ((math.inf, 1e-6), k.OG_ODOM),
                                        ((1e-6, math.inf), k.OG_GYRO),
                                        ((1e-6, 1e-6), k.OG_GATED)])
def test_odom_gyro_fuses_the_blocks_that_pass_their_gate(state: tuple, gates: tuple,
                                                         code: int) -> None:
    x, P = state
    rng = np.random.default_rng(5)
    R = np.zeros((4, 4))
    R[0:3, 0:3] = spd(3, rng, 1e-4)
    R[3, 3] = 1e-6
    h, H = odom_H(x)
    z = h + np.array([0.01, -0.02, 0.005, 0.03])  # every block off by a few sigma
    got, d2o, xn, Pn = k.odom_gyro(x, P, z, R, *gates)
    assert got == code
    nu = z - h
    d2o_ref = float(nu[:3] @ np.linalg.inv(H[:3] @ P @ H[:3].T + R[:3, :3]) @ nu[:3])
    assert d2o == pytest.approx(d2o_ref, rel=1e-10)
    rows = {k.OG_BOTH: [0, 1, 2, 3], k.OG_ODOM: [0, 1, 2], k.OG_GYRO: [3]}.get(code)
    if rows is None:
        assert xn is x and Pn is P  # nothing fused: the inputs back
        return
    xr, Pr, _ = kalman(x, P, H[rows], R[np.ix_(rows, rows)], nu[rows])
    np.testing.assert_allclose(xn, xr, rtol=1e-10, atol=1e-15)
    np.testing.assert_allclose(Pn, 0.5 * (Pr + Pr.T), rtol=1e-9, atol=1e-15)


def test_odom_gyro_invalid_on_non_finite_input(state: tuple) -> None:
    x, P = state
    z = np.array([0.1, 0.0, math.nan, 0.0])
    code, _, xn, Pn = k.odom_gyro(x, P, z, np.eye(4) * 1e-4, math.inf, math.inf)
    assert code == k.OG_INVALID and xn is x and Pn is P


def test_step_odom_gyro_is_predict_then_odom_gyro_then_the_estimate(state: tuple) -> None:
    x, P = state
    R = np.zeros((4, 4))
    R[0:3, 0:3] = [[1e-4, 2e-6, 1e-6], [2e-6, 2e-4, -1e-6], [1e-6, -1e-6, 3e-4]]
    R[3, 3] = 1e-6
    z = odom_H(x)[0] + 1e-3
    args = (*z, R[0, 0], R[0, 1], R[0, 2], R[1, 1], R[1, 2], R[2, 2], R[3, 3])
    xp, Pp = k.predict(x, P, 0.01, 1.0, 4.0, 1e-8)
    ref = k.odom_gyro(xp, Pp, z, R, math.inf, math.inf)
    got = k.step_odom_gyro(x, P, 0.01, 1.0, 4.0, 1e-8, *args, math.inf, math.inf, 0.005)
    # the fused path is written out with H's zeros left out: the same formulas, another
    # summation order
    assert got[0] == ref[0] == k.OG_BOTH
    assert got[1] == pytest.approx(ref[1], rel=1e-12)
    np.testing.assert_allclose(got[2], ref[2], rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(got[3], ref[3], rtol=1e-11, atol=ATOL)
    assert np.array_equal(got[3], got[3].T)
    pose, vel, C = k.pose_output(got[2], got[3], 0.005, 1.0, 4.0)  # Ekf.output's floats
    np.testing.assert_array_equal(got[4], np.concatenate([pose, vel, C.ravel()]))
    # dt <= 0: no prediction; out_dt <= 0: no estimate
    same = k.step_odom_gyro(x, P, 0.0, 1.0, 4.0, 1e-8, *args, math.inf, math.inf, -1.0)
    np.testing.assert_allclose(same[2], k.odom_gyro(x, P, z, R, math.inf, math.inf)[2],
                               rtol=RTOL, atol=ATOL)
    assert same[4].shape == (0,)


@pytest.mark.parametrize("gates,code", [((math.inf, 1e-6), k.OG_ODOM),
                                        ((1e-6, math.inf), k.OG_GYRO),
                                        ((1e-6, 1e-6), k.OG_GATED)])
def test_step_odom_gyro_one_block_or_none_as_odom_gyro(state: tuple, gates: tuple,
                                                       code: int) -> None:
    x, P = state
    R = np.diag([1e-4, 2e-4, 3e-4, 1e-6])
    z = odom_H(x)[0] + np.array([0.01, -0.02, 0.005, 0.03])
    args = (*z, R[0, 0], 0.0, 0.0, R[1, 1], 0.0, R[2, 2], R[3, 3])
    got = k.step_odom_gyro(x, P, 0.0, 1.0, 4.0, 1e-8, *args, *gates, -1.0)
    ref = k.odom_gyro(x, P, z, R, *gates)
    assert got[0] == ref[0] == code
    np.testing.assert_array_equal(got[2], ref[2])
    np.testing.assert_array_equal(got[3], ref[3])


def test_the_estimate_computed_ahead_equals_output() -> None:
    """Ekf.output(t) after an update that computed the estimate at t ahead returns the
    same floats as computing it then, and a later update invalidates it."""
    from mwomr_hil.estimation.ekf import Ekf, EkfConfig, _og_meas

    def run(ahead: bool) -> list[np.ndarray]:
        e = Ekf(EkfConfig())
        e.initialise(0, (0.1, 0.2, 0.3))
        outs = []
        for i in range(1, 6):
            t = i * 10_000_000
            z, R = _og_meas([0.1, 0.02, 0.05], [[1e-4, 0, 0], [0, 1e-4, 0], [0, 0, 1e-4]],
                            0.05 + 1e-3 * i, 1e-6)
            e._submit("odom_gyro", t - 5_000_000, z, R, (0, 1, 2), 1.0, "odom", 1.0, "gyro",
                      out_t=t if ahead else None)
            assert (e._ahead is not None and e._ahead[0] == t) == ahead
            first = e.output(t)
            outs.append(np.concatenate([np.ravel(a) for a in first]))
            first[0][0] += 100.0  # the caller owns what it got: the filter is unchanged
            again = e.output(t)
            assert again[0] is not first[0]
            np.testing.assert_array_equal(np.concatenate([np.ravel(a) for a in again])[1:],
                                          outs[-1][1:])
            assert again[0][0] == outs[-1][0]
        e.update_gyro(60_000_000, 0.05, 1e-6)  # a new state: the cached estimate is stale
        outs.append(np.concatenate([np.ravel(a) for a in e.output(50_000_000)]))
        return outs

    for a, b in zip(run(True), run(False)):
        np.testing.assert_array_equal(a, b)


# ---------------------------------------------------------------- scan fit

def room(w: float = 4.0, h: float = 3.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A w x h rectangle plus one free segment: segments (S, 4) and the kernels' tables."""
    segs = np.array([[0, 0, w, 0], [w, 0, w, h], [w, h, 0, h], [0, h, 0, 0],
                     [1.0, 1.0, 1.5, 1.6]], dtype=float)
    e = segs[:, 2:4] - segs[:, 0:2]
    l2 = (e * e).sum(axis=1)
    n = np.stack([-e[:, 1], e[:, 0]], axis=1) / np.sqrt(l2)[:, None]
    seg = np.column_stack([segs[:, 0:2], e, 1.0 / l2])
    nrm = np.column_stack([n, (n * segs[:, 0:2]).sum(axis=1)])
    return segs, np.ascontiguousarray(seg), np.ascontiguousarray(nrm)


def reference_association(pose: tuple, bx: np.ndarray, by: np.ndarray, segs: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Brute force: each world point's nearest segment (clamped projection), its distance,
    and M's columns (n_x, n_y, n . b, n x b, n . a)."""
    x, y, th = pose
    c, s = math.cos(th), math.sin(th)
    p = np.stack([x + c * bx - s * by, y + s * bx + c * by], axis=1)
    a, e = segs[:, 0:2], segs[:, 2:4] - segs[:, 0:2]
    d = np.empty((len(p), len(segs)))
    for j in range(len(segs)):
        u = np.clip(((p - a[j]) @ e[j]) / (e[j] @ e[j]), 0.0, 1.0)
        d[:, j] = np.linalg.norm(p - a[j] - u[:, None] * e[j], axis=1)
    jj = d.argmin(axis=1)
    n = np.stack([-e[:, 1], e[:, 0]], axis=1) / np.linalg.norm(e, axis=1)[:, None]
    nj, aj = n[jj], a[jj]
    M = np.stack([nj[:, 0], nj[:, 1], nj[:, 0] * bx + nj[:, 1] * by,
                  nj[:, 1] * bx - nj[:, 0] * by, (nj * aj).sum(axis=1)])
    r = ((p - aj) * nj).sum(axis=1)
    return M, r, d[np.arange(len(p)), jj]


def test_associate_moments_match_brute_force() -> None:
    segs, seg, nrm = room()
    rng = np.random.default_rng(11)
    pose = (2.1, 1.4, 0.3)
    # points on the walls as seen from the pose, with noise, and some far outliers
    ang = np.linspace(-math.pi, math.pi, 181)[:-1]
    rng_ = rng.uniform(0.3, 2.0, size=ang.size)
    bx, by = rng_ * np.cos(ang), rng_ * np.sin(ang)
    gate, h = 0.5, 0.02
    m, mad, mo, M, inl = k.associate_moments(*pose, bx, by, seg, nrm, gate, h)
    Mr, r, dist = reference_association(pose, bx, by, segs)
    np.testing.assert_allclose(M, Mr, rtol=RTOL, atol=1e-14)
    inl_r = dist < gate
    assert 0 < m < len(bx) and np.array_equal(inl, inl_r) and m == int(inl_r.sum())
    assert mad == pytest.approx(float(np.median(np.abs(r[inl_r]))), rel=1e-12)
    w = np.where(inl_r, np.minimum(h / np.maximum(np.abs(r), 1e-12), 1.0), 0.0)  # Huber
    np.testing.assert_allclose(mo, (Mr * w) @ Mr.T, rtol=1e-11, atol=1e-14)
    # the residual is (x, y, cos th, sin th, -1) . M (lidar_loc's moment identity)
    v = np.array([pose[0], pose[1], math.cos(pose[2]), math.sin(pose[2]), -1.0])
    np.testing.assert_allclose(v @ M, r, rtol=1e-10, atol=1e-13)

    # refresh at a moved pose, association kept
    p2 = (2.12, 1.39, 0.31)
    v2 = np.array([p2[0], p2[1], math.cos(p2[2]), math.sin(p2[2]), -1.0])
    r2 = v2 @ Mr
    w2 = np.where(inl_r, np.minimum(h / np.maximum(np.abs(r2), 1e-12), 1.0), 0.0)
    np.testing.assert_allclose(k.refresh_moments(*p2, M, inl, h), (Mr * w2) @ Mr.T,
                               rtol=1e-11, atol=1e-14)

    # the final association: inlier moments and the Huber-weighted ones
    mf, mi, mw = k.final_moments(*pose, bx, by, seg, nrm, gate, h)
    assert mf == m
    np.testing.assert_allclose(mi, (Mr * inl_r) @ Mr.T, rtol=1e-11, atol=1e-14)
    np.testing.assert_allclose(mw, (Mr * w) @ Mr.T, rtol=1e-11, atol=1e-14)


def test_associate_median_of_an_even_count_is_the_mean_of_the_middle_two() -> None:
    # two points on the bottom wall of a 4 x 3 room, 1 cm and 3 cm above it: median 2 cm
    _, seg, nrm = room()
    bx, by = np.array([1.0, 2.0]), np.array([0.01, 0.03])
    m, mad, _, _, _ = k.associate_moments(0.0, 0.0, 0.0, bx, by, seg, nrm, 1.0, 0.02)
    assert m == 2 and mad == pytest.approx(0.02, abs=1e-15)
    m, mad, _, _, _ = k.associate_moments(0.0, 0.0, 0.0, bx, by, seg, nrm, 1e-9, 0.02)
    assert m == 0 and math.isnan(mad)


def test_no_kernel_compiles_after_warm_up() -> None:
    """Every call the estimator makes matches a signature warm_up compiled: a trial step
    never stops for numba's compiler (seconds). Runs every path: the usual odometry + gyro
    update, a subset of the odometry rows (each block alone, both), a gyro update alone,
    lidar fixes (scan fit and pose update), and a late measurement replayed."""
    from mwomr_hil.estimation.ekf import Ekf, EkfConfig
    from mwomr_hil.estimation.estimator import EkfEstimator, EstimatorConfig
    from mwomr_hil.plant.sensors import SensorSuite
    from mwomr_hil.plant.twin import Twin

    k.warm_up()
    dispatchers = {n: getattr(k, n) for n in dir(k) if hasattr(getattr(k, n), "signatures")}
    before = {n: len(d.signatures) for n, d in dispatchers.items()}
    assert before["step_odom_gyro"] >= 1 and before["associate_moments"] >= 1

    suite = SensorSuite.from_config({}, seed=2)
    twin = Twin(pose0=(1.0, 1.0, 0.2))
    suite.reset(0)
    for cfg in ({}, {"odom": {"fuse": ["vx_b", "vy_b"]}}, {"gyro": {"enabled": False}}):
        est = EkfEstimator(EstimatorConfig.from_config(cfg))
        est.reset(0, (1.0, 1.0, 0.2))
        for _ in range(30):
            twin.step(np.array([0.3, 0.2, 0.3, 0.2]), 10_000_000)
            out = suite.observe(twin)
            if out.encoders is not None:
                est.on_encoders(out.encoders.t_ns, out.encoders.counts.tolist(),
                                out.encoders.omega.tolist())
            if out.imu is not None:
                est.on_imu(out.imu.t_ns, out.imu.gyro_z)
            if out.lidar is not None:
                est.on_scan(out.lidar.t_ns, out.lidar)
            est.output(twin.t_ns)
        assert est.health().get("pose.accepted", 0) >= 2, est.health()
    e = Ekf(EkfConfig())
    e.initialise(0, (0.0, 0.0, 0.0))
    e.update_gyro(20_000_000, 0.01, 1e-6)
    e.update_odometry_gyro(30_000_000, (0.1, 0.0, 0.01), (1e-4, 1e-4, 1e-4), 0.01, 1e-6,
                           fuse=("vx_b", "omega"), gate_probability=0.5,
                           gyro_gate_probability=0.5)
    assert e.update_pose(10_000_000, (0.0, 0.0, 0.0), (1e-4, 1e-4, 1e-4)).replayed == 2
    after = {n: len(d.signatures) for n, d in dispatchers.items()}
    assert after == before


def test_kernels_are_imported_only_by_what_builds_an_ekf() -> None:
    """numba (0.4 s to import) is loaded by a process that builds an EKF or a lidar
    localiser, not by one that only imports the estimators (the twin and controller
    nodes import the registry); and an experiment without the EKF does not warm them."""
    import subprocess
    import sys
    code = ("import sys\n"
            "import mwomr_hil.nodes.placeholder, mwomr_hil.nodes.estimator\n"
            "import mwomr_hil.experiment.manager, mwomr_hil.experiment.runner\n"
            "from types import SimpleNamespace as N\n"
            "from mwomr_hil.estimation.pluggable import warm_kernels_for\n"
            "a = 'numba' in sys.modules\n"
            "w1 = warm_kernels_for([N(estimator={'type': 'odometry'})])\n"
            "b = 'numba' in sys.modules\n"
            "w2 = warm_kernels_for([N(estimator={'type': 'odometry'}), N(estimator=None)])\n"
            "print(a, w1, b, w2, 'numba' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    # estimator: None is the default type, the EKF: warm_kernels_for warms for it
    assert out.stdout.split() == ["False", "False", "False", "True", "True"]
