"""The EKF estimator front end: bad inputs, encoder outages, lidar outliers, closed loop.

The closed-loop tests run twin -> sensor models -> EKF -> controller in this process, through
the runner's feedback hook for ``estimator: {type: ekf}`` (``nodes.placeholder.
EstimatorFeedback``: the same classes the twin and estimator nodes run), on the spec's default
lemniscate
(section 7: A = 1 m, period 40 s, theta_d = 0.3 sin(Wt)).
"""

from __future__ import annotations

import math
from typing import Any
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from pathlib import Path

from mwomr_hil.control import make_controller
from mwomr_hil.experiment.config import load_experiment
from mwomr_hil.experiment.runner import run_trial_inprocess
from mwomr_hil.estimation.estimator import (EkfEstimator, EstimatorConfig, isolate_stuck_wheel,
                                            three_wheel_odometry)
from mwomr_hil.nodes.placeholder import EstimatorFeedback
from mwomr_hil.experiment.spec import ControllerSpec, PlantSpec, TrialSpec
from mwomr_hil.model.params import PAPER, RobotParams
from mwomr_hil.plant.sensors import SensorConfigError, SensorSuite
from mwomr_hil.experiment.runner import build_twin
from mwomr_hil.trajectory import make_trajectory

DEG = math.pi / 180
ROOT = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- bad inputs
def fresh(**cfg: object) -> tuple[EkfEstimator, SensorSuite]:
    est = EkfEstimator(EstimatorConfig.from_config(cfg))
    est.reset(0, (0.2, 0.1, 0.3))
    return est, SensorSuite.from_config({}, seed=1)


def test_nan_and_inf_ranges_counted_scan_still_used() -> None:
    est, suite = fresh()
    s = suite.lidar.scan(100_000_000, (0.2, 0.1, 0.3))
    s.ranges[[3, 50, 200]] = [math.nan, math.inf, -math.inf]
    assert est.on_scan(s.t_ns, s)
    h = est.health()
    assert h["lidar.beams_nonfinite"] == 3 and h["pose.accepted"] == 1


def test_wrong_length_scan_dropped_and_counted() -> None:
    est, suite = fresh()
    s = suite.lidar.scan(100_000_000, (0.2, 0.1, 0.3))
    assert est.on_scan(s.t_ns, s)  # locks the expected length (360)
    s2 = suite.lidar.scan(200_000_000, (0.2, 0.1, 0.3))
    s2.ranges = s2.ranges[:300]
    assert not est.on_scan(s2.t_ns, s2)
    assert est.counters["lidar.invalid.wrong_length"] == 1
    # a configured length rejects from the first scan on
    est, _ = fresh(lidar={"beams": 720})
    assert not est.on_scan(s.t_ns, s) and est.counters["lidar.invalid.wrong_length"] == 1


def test_out_of_order_stamps_dropped_and_counted() -> None:
    est, suite = fresh()
    s = suite.lidar.scan(100_000_000, (0.2, 0.1, 0.3))
    assert est.on_scan(200_000_000, s)
    assert not est.on_scan(150_000_000, s)
    assert not est.on_scan(200_000_000, s)
    assert est.counters["lidar.out_of_order"] == 2
    est.on_encoders(10_000_000, [0, 0, 0, 0])
    est.on_encoders(20_000_000, [1, 1, 1, 1])
    assert not est.on_encoders(15_000_000, [2, 2, 2, 2])
    est.on_imu(20_000_000, 0.0)
    assert not est.on_imu(20_000_000, 0.0)
    assert est.counters["encoders.out_of_order"] == 1 and est.counters["imu.out_of_order"] == 1


@pytest.mark.parametrize("call,key", [
    (lambda e: e.on_encoders(10, [0, 0, math.nan, 0]), "encoders.invalid.non_finite"),
    (lambda e: e.on_encoders(10, [0, 0, 0]), "encoders.invalid.shape"),
    (lambda e: e.on_encoders(10, "abcd"), "encoders.invalid.type"),
    (lambda e: e.on_encoders(10, None, None), "encoders.invalid.empty"),
    (lambda e: e.on_encoders(10, None, [0, 0, 0, math.inf]), "encoders.invalid.non_finite"),
    (lambda e: e.on_imu(10, math.nan), "imu.invalid.non_finite"),
    (lambda e: e.on_imu(10, 0.0, [0.0, math.inf]), "imu.invalid.accel"),
    (lambda e: e.on_imu(10, "fast"), "imu.invalid.type"),
    (lambda e: e.on_scan(10, object()), "lidar.invalid.type"),
    (lambda e: e.on_scan(10, SimpleNamespace(ranges=[1.0] * 10, angle_min=0.0,
                                             angle_increment=math.nan, range_min=0.1,
                                             range_max=5.0, mount_yaw=0.0, mount_xy=(0, 0))),
     "lidar.invalid.geometry"),
    (lambda e: e.on_scan(10, SimpleNamespace(ranges=[1.0] * 10, angle_min=0.0,
                                             angle_increment=1.0, range_min=0.1,
                                             range_max=5.0, mount_yaw=0.0, mount_xy=(0, 0))),
     "lidar.invalid.geometry"),  # 10 beams 1 rad apart: more than a full turn
])
def test_bad_inputs_never_raise_and_are_counted(call, key: str) -> None:
    est, _ = fresh()
    before = est.estimate(0)
    assert call(est) is False
    assert est.health()[key] == 1
    after = est.estimate(0)
    np.testing.assert_array_equal(before.pose, after.pose)


def test_odometry_and_gyro_of_one_period_fused_in_one_update() -> None:
    """The encoders' count difference over (10, 20] ms and the gyro's mean rate over the same
    period are both the motion at 15 ms (the midpoint): the front end holds the odometry
    until the gyro of that stamp arrives and fuses both in one EKF update. With the gyro
    sample missing, the odometry goes alone when the estimate is asked for."""
    est, _ = fresh()
    est.on_encoders(10_000_000, [0, 0, 0, 0])
    assert est.on_encoders(20_000_000, [1, 1, 1, 1])  # held
    assert est.ekf.counters["odom.accepted"] == 0
    assert est.on_imu(20_000_000, 0.0)  # 20 ms - 5 ms (half the 100 Hz period) = 15 ms
    snap = est.ekf._hist[-1]
    assert (snap.meas.kind, snap.t_ns) == ("odom_gyro", 15_000_000)
    assert est.ekf.counters["odom.accepted"] == 1 and est.ekf.counters["gyro.accepted"] == 1
    est.on_encoders(30_000_000, [2, 2, 2, 2])  # its IMU sample is lost
    est.estimate(30_000_000)
    snap = est.ekf._hist[-1]
    assert (snap.meas.kind, snap.t_ns) == ("odom", 25_000_000)
    assert est.ekf.counters["odom.accepted"] == 2 and est.ekf.counters["gyro.accepted"] == 1


def test_counter_glitch_implausible_speed() -> None:
    est, _ = fresh()
    est.on_encoders(10_000_000, [0, 0, 0, 0])
    assert not est.on_encoders(20_000_000, [0, 0, 10 ** 6, 0])  # 10^6 counts in 10 ms
    assert est.counters["encoders.invalid.implausible_speed"] == 1


def test_estimator_config_errors() -> None:
    with pytest.raises(SensorConfigError) as ei:
        EstimatorConfig.from_config({"type": "ukf", "odom": {"fuse": ["vz"]},
                                     "lidar": {"localizer": {"max_rm": 1}},
                                     "gyro": {"sigma": -1}, "accel_nois": 1})
    msg = str(ei.value)
    for expect in ("estimator.type: 'ukf'", "estimator.odom.fuse: 'vz'",
                   "estimator.lidar.localizer.max_rm: unknown key (did you mean 'max_rms'?)",
                   "estimator.gyro.sigma", "estimator.accel_nois: unknown key"):
        assert expect in msg, msg


# ----------------------------------------------------------------------------- closed loop
def lemniscate_trial(duration_s: float = 60.0, sensors: dict | None = None,
                     estimator: dict | None = None, seed: int = 1) -> TrialSpec:
    traj = make_trajectory("lemniscate", heading={"amplitude": 0.3},
                           start_offset=[0.01, -0.01, 0.0])
    return TrialSpec(name="t", controller=ControllerSpec("bfanftsmc"), trajectory=traj,
                     plant=PlantSpec(seed=seed, sensors=sensors or {}),
                     duration_s=duration_s, estimator={"type": "ekf", **(estimator or {})})


def closed_loop(trial: TrialSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                           EstimatorFeedback]:
    """t [s], estimate (N, 3), truth (N, 3): the controller runs on the estimate."""
    fb = EstimatorFeedback(trial)
    twin = build_twin(trial)  # true parameters, disturbances, start pose of the trial
    ctrl = make_controller(trial.controller, trial.robot, 0.01)
    ctrl.reset()
    fb.reset(twin)
    ts = trial.control_period_ns
    t, est, truth = [], [], []
    for k in range(trial.n_steps):
        tk = k * ts
        pose, vel = fb.measure(twin, tk)
        t.append(tk * 1e-9)
        est.append(pose)
        truth.append(twin.pose)
        out = ctrl.step(tk * 1e-9, pose, vel, trial.trajectory.sample(tk * 1e-9))
        twin.step(out.u, ts)
    return np.array(t), np.array(est), np.array(truth), fb


def est_error(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    d = est - truth
    d[:, 2] = np.mod(d[:, 2] + math.pi, 2 * math.pi) - math.pi
    return d


def test_closed_loop_lemniscate_rmse_default_noise() -> None:
    """Issue 4 acceptance: estimation RMSE <= 5 mm in position, <= 0.5 deg in heading, with
    the default sensor noise, the controller running on the estimate (measured: ~0.6 mm,
    ~0.02 deg; see docs/estimation.md)."""
    t, est, truth, fb = closed_loop(lemniscate_trial(60.0))
    d = est_error(est, truth)
    rmse_pos = math.sqrt(float(np.mean(d[:, 0] ** 2 + d[:, 1] ** 2)))
    rmse_th = math.sqrt(float(np.mean(d[:, 2] ** 2)))
    assert rmse_pos <= 0.005 and rmse_th <= 0.5 * DEG
    h = fb.estimator.health()
    assert h["pose.accepted"] >= 590 and h.get("pose.gated", 0) == 0
    assert h["odom.accepted"] >= 5990 and h["gyro.accepted"] >= 5990


def test_injected_lidar_outlier_is_gated() -> None:
    """A scan taken 0.15 m off the true pose (a glitch): the fit itself is good, the EKF's
    Mahalanobis gate rejects it and the estimate does not jump."""
    sensors = {"lidar": {"faults": [{"t_s": 5.0, "kind": "pose_offset",
                                     "offset": [0.15, 0.0, 0.0]}]}}
    t, est, truth, fb = closed_loop(lemniscate_trial(8.0, sensors))
    h = fb.estimator.health()
    assert fb.sensors.suite.lidar.n_faults == 1
    assert h["pose.gated"] == 1 and h.get("pose.reset", 0) == 0
    d = est_error(est, truth)
    assert np.abs(d[:, :2]).max() < 0.005


def test_encoder_outage_and_dropouts_degrade_gracefully() -> None:
    """No encoder data for 2 s, then 20 % of the samples lost: the lidar fixes and the gyro
    carry the filter; the error grows a little but stays within a few mm."""
    sensors = {"encoders": {"outages": [[5.0, 7.0]], "dropout_prob": 0.2}}
    t, est, truth, fb = closed_loop(lemniscate_trial(12.0, sensors))
    d = est_error(est, truth)
    pos = np.hypot(d[:, 0], d[:, 1])
    during = (t >= 5.0) & (t < 7.0)
    assert pos[during].max() < 0.01 and pos.max() < 0.01
    assert math.sqrt(float(np.mean(pos ** 2))) < 0.005
    h = fb.estimator.health()
    # 1201 slots - 200 in the outage, 20 % of the rest dropped: about 800 received
    assert 700 < h["encoders.received"] < 900
    # the first sample after the outage spans 2 s: its midpoint stamp is older than the
    # 0.5 s history, so that one odometry measurement is dropped as late
    assert h["odom.late_dropped"] >= 1


def test_truth_and_estimate_differ_only_by_estimation_error() -> None:
    """The filter is not the truth in disguise: with the lidar off and the encoders biased
    the estimate drifts (odometry only), so the estimate is really being used."""
    sensors = {"lidar": {"enabled": False}, "encoders": {"scale_error_sigma": 0.05}}
    t, est, truth, fb = closed_loop(lemniscate_trial(10.0, sensors, seed=4))
    d = est_error(est, truth)
    assert np.hypot(d[-1, 0], d[-1, 1]) > 0.005  # dead reckoning drifts
    assert fb.estimator.health().get("lidar.received", 0) == 0


def test_feedback_from_trial_uses_reference_start() -> None:
    tr = replace(lemniscate_trial(1.0), estimator={"type": "ekf",
                                                   "initial_sigma": [0.03, 0.03, 0.03, 0.05,
                                                                     0.05, 0.05, 0.005]})
    fb = EstimatorFeedback(tr)
    assert fb.name == "estimate (ekf estimator, models sensors)"
    np.testing.assert_allclose(fb.estimator.initial_pose, tr.trajectory.sample(0.0).p)
    assert fb.estimator.cfg.ekf.initial_sigma[0] == 0.03


def test_wheel_consistency_gate_drops_a_stuck_wheel() -> None:
    """Four wheels, three body velocities: r = w1 + w2 - w3 - w4 is orthogonal to the rows
    of Eq. (1). Hand calculation, CPR 1320 at 100 Hz: one count = q/dt = 2 pi / 1320 / 0.01
    = 0.476 rad/s, quantisation variance (q/dt)^2 / 6 = 0.0378; per wheel (0.05 + 0.02 |w|)^2
    = 0.0025 (w = 0) or 0.0159 (w = 3.81); sigma_r = sqrt(0.0403 + 3 x 0.0537) = 0.449 rad/s,
    so the default 6-sigma gate is 2.69 rad/s.
    (a) wheel 1 stuck while the others turn at 8 counts / 10 ms (3.81 rad/s): r = -3.81
    rad/s, suspect; its yaw rate (R/4)(w1 - w2 - w3 + w4)/(L+W) = 0.0075 (-3.81) / 0.19
    = -0.150 rad/s against the gyro's 0 with sigma sqrt(3.1e-4 + 1e-6 + 2.5e-5) = 0.018 rad/s:
    8 sigma, faulty; with isolation off (``odom.isolate_stuck_wheel: false``) dropped, the
    gyro fused alone (isolation: test_stuck_wheel_isolated_hand_computed).
    (b) wheels that fight, counts (10, 10, 6, 6): r = 8 counts = 3.81 rad/s, suspect, but
    the yaw rate (10 - 10 - 6 + 6) = 0 agrees with the gyro: fused.
    (c) a suspect sample without a gyro sample of its period: the wheel residual decides."""
    c4 = round(4.0 * 0.01 / (2 * math.pi / 1320))  # 8.4 -> 8 counts per 10 ms
    est, _ = fresh(odom={"isolate_stuck_wheel": False})
    est.on_encoders(10_000_000, [0, 0, 0, 0])
    assert est.on_encoders(20_000_000, [0, c4, c4, c4])  # held for the gyro of its period
    assert est.counters["encoders.suspect"] == 1
    assert est.on_imu(20_000_000, 0.0)
    assert est.counters["encoders.inconsistent"] == 1 and est.counters["encoders.isolated"] == 0
    assert est.ekf.counters["gyro.accepted"] == 1 and est.ekf.counters["odom.accepted"] == 0

    est, _ = fresh()
    est.on_encoders(10_000_000, [0, 0, 0, 0])
    est.on_encoders(20_000_000, [10, 10, 6, 6])
    est.on_imu(20_000_000, 0.0)
    assert est.counters["encoders.suspect"] == 1 and est.counters["encoders.suspect_explained"] == 1
    assert est.counters["encoders.inconsistent"] == 0
    assert est.ekf.counters["odom.accepted"] == 1 and est.ekf.counters["gyro.accepted"] == 1

    est, _ = fresh()
    est.on_encoders(10_000_000, [0, 0, 0, 0])
    est.on_encoders(20_000_000, [0, c4, c4, c4])
    est.estimate(20_000_000)  # no gyro sample: the held odometry goes alone -> dropped
    assert est.counters["encoders.inconsistent"] == 1 and est.ekf.counters["odom.accepted"] == 0

    off, _ = fresh(odom={"consistency_gate": 0})  # the gate off: fused as before
    off.on_encoders(10_000_000, [0, 0, 0, 0])
    off.on_encoders(20_000_000, [0, c4, c4, c4])
    off.on_imu(20_000_000, 0.0)
    assert off.ekf.counters["odom.accepted"] == 1 and off.counters["encoders.suspect"] == 0


# ------------------------------------------------------------------- stuck-wheel isolation
#: wheel speeds of 8 counts per 10 ms at 1320 CPR [rad/s] (the hand calculations' a)
A8 = 8 * 2 * math.pi / 1320 / 0.01


def _ik_rows(robot: RobotParams) -> np.ndarray:
    """Inverse kinematics in the body frame, w = B v_b: spec Eq. (6) at theta = 0
    (phi = pi/4, sin = cos = 1/sqrt 2) with omega = (4/R) h+ Pdot (Eq. 16)."""
    lw = robot.L + robot.W
    return np.array([[-1, 1, lw], [1, 1, -lw], [-1, 1, -lw], [1, 1, lw]]) / robot.R


@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_three_wheel_odometry_is_the_3x3_solve(k: int) -> None:
    """three_wheel_odometry without wheel k equals solving the other three rows of the
    inverse kinematics, v = B_3^-1 m_3, with covariance B_3^-1 diag(var_3) B_3^-T (numpy
    solve, independent of the closed form), for arbitrary speeds; and it recovers the body
    velocity of a consistent sample whatever wheel k reads."""
    rng = np.random.default_rng(k)
    B = _ik_rows(PAPER)
    keep = [j for j in range(4) if j != k]
    for _ in range(20):
        w = rng.normal(0.0, 5.0, 4)
        var = rng.uniform(0.01, 0.1, 4)
        z, R = three_wheel_odometry(w.tolist(), var.tolist(), k)
        Bi = np.linalg.inv(B[keep])
        np.testing.assert_allclose(z, Bi @ w[keep], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(R, Bi @ np.diag(var[keep]) @ Bi.T, rtol=1e-12, atol=1e-18)
        v = rng.normal(0.0, 0.2, 3)  # a consistent sample: B v, wheel k reading garbage
        m = B @ v
        m[k] = 99.0
        np.testing.assert_allclose(three_wheel_odometry(m.tolist(), var.tolist(), k)[0], v,
                                   rtol=1e-12, atol=1e-14)


def _driven(fe: tuple[EkfEstimator, Any], step_counts: list[int], gyro: float,
            n: int = 30) -> tuple[EkfEstimator, int]:
    """The estimator after ``n`` consistent 10 ms samples whose counts grow by ``step_counts``
    (with the gyro at ``gyro``): its velocity is what they imply. Returns it and the next
    sample's stamp."""
    est = fe[0]
    for i in range(n + 1):
        t = 10_000_000 * (i + 1)
        est.on_encoders(t, [c * i for c in step_counts])
        est.on_imu(t, gyro)
    assert est.counters["encoders.inconsistent"] == 0
    return est, 10_000_000 * (n + 2)


@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_stuck_wheel_isolated_hand_computed(k: int) -> None:
    """Driving straight forward, every wheel at a = 8 counts / 10 ms = 3.808 rad/s, gyro 0
    (30 samples, so that the filter's velocity expects every wheel at a: rule 4); then
    wheel k+1's encoder stuck (reads 0). With n = [1, 1, -1, -1] and t = [1, -1, -1, 1]
    (isolate_stuck_wheel's docstring; Eq. 1 and its null space, spec Eq. 6), the fault is
    f = -a on wheel k+1, so r = n_k f = -n_k a (-3.81, -3.81, +3.81, +3.81 rad/s for wheels
    1..4) and the odometry yaw rate c t_k f = -t_k c a, c = 0.0075 / 0.19 = 0.0395:
    (-, +, +, -) 0.150 rad/s: signs (r, d) = (-,-), (-,+), (+,+), (+,-), as derived.
    The pair: d = +c r for wheels 1, 3 and -c r for 2, 4; the other pair's three-wheel yaw
    rate is 2 c a = 0.301 rad/s off the gyro, against 6 sigma = 6 x 0.025 = 0.149 rad/s
    (three-wheel variance 4 c^2 (0.0403 + 0.0537) = 5.9e-4, plus the gyro's 1e-6 and the
    bias' 2.5e-5): it does not fit; the named pair's yaw rate is exactly 0 (fits). Of the
    pair only wheel k+1 reads 0: isolated. Its speed from the others, w_k' = 0 - r / n_k = a,
    so the fused odometry is Eq. (1) of (a, a, a, a): [0, R a, 0] = [0, 0.1142 m/s, 0], with
    the x variance (2 R/4)^2 (two wheels' 0.0537 each) = 2.42e-5 (for wheel 1; every k
    has two of its three wheels on each body row)."""
    est, ts = _driven(fresh(), [8, 8, 8, 8], 0.0)  # the filter has learnt the speed a
    counts = [8 * (ts // 10_000_000 - 1)] * 4  # sample i at (i + 1) x 10 ms had 8 i counts
    prev = [8 * (ts // 10_000_000 - 2)] * 4
    counts[k] = prev[k]  # wheel k+1's count does not move: it reads speed 0
    est.on_encoders(ts, counts)
    sus = est._suspects[ts - 5_000_000]
    r = sus[2][0] + sus[2][1] - sus[2][2] - sus[2][3]
    n, t = (1, 1, -1, -1), (1, -1, -1, 1)
    assert r == pytest.approx(-n[k] * A8, rel=1e-12)
    assert sus[0] == pytest.approx(-t[k] * 0.0075 / 0.19 * A8, rel=1e-12)
    accepted = est.ekf.counters["odom.accepted"]
    est.on_imu(ts, 0.0)
    assert est.counters["encoders.inconsistent"] == 1
    assert est.counters[f"encoders.isolated.wheel{k + 1}"] == 1
    assert est.counters["encoders.isolated"] == 1
    assert est.ekf.counters["odom.accepted"] == accepted + 1
    iso = isolate_stuck_wheel(sus[2], sus[3], 0.0, 1e-6 + 2.5e-5, 6.0, expected=[A8] * 4)
    assert iso is not None and iso[0] == k
    # a filter that has the robot at rest does not take the zero reading for a fault
    assert isolate_stuck_wheel(sus[2], sus[3], 0.0, 1e-6 + 2.5e-5, 6.0,
                               expected=[0.0] * 4) is None
    np.testing.assert_allclose(iso[1], [0.0, 0.03 * A8, 0.0], atol=1e-15)
    assert iso[1][1] == pytest.approx(0.1142, abs=1e-4)
    assert iso[2][0][0] == pytest.approx(2.42e-5, rel=0.01)


def test_stuck_wheel_not_isolated_without_clear_evidence() -> None:
    """Each case is faulty (both residuals beyond 6 sigma) but does not name one stuck wheel,
    so it is dropped as before (inconsistent, not isolated); a = 3.81 rad/s, c = 0.0395.
    (a) the named pair has two zero readings: true speeds (2a, a, 0, 3a) (n . w = 0), wheel 1
    stuck, read (0, a, 0, 3a): r = -2a, odometry yaw rate c (0 - a - 0 + 3a) = 2ca against
    the gyro's 4ca: d = -2ca = +c r, pair {1, 3}, both of which read 0: either could be it.
    (b) faults on two wheels, read (0, 3a, a, a) at true (a, a, a, a): r = a, d = -3ca;
    pair {1, 3} leaves d - c r = -4ca, pair {2, 4} d + c r = -2ca, both far beyond the
    0.15 rad/s gate: neither fits. (c) one wheel reading too much, (2a, a, a, a): pair {1, 3}
    fits (d = c a = c r), but no wheel of it reads 0: not a stuck encoder."""
    c = 0.0075 / 0.19
    cases = [([0, 8, 0, 24], 4 * c * A8), ([0, 24, 8, 8], 0.0), ([16, 8, 8, 8], 0.0)]
    for counts, gyro in cases:
        est, _ = fresh()
        est.on_encoders(10_000_000, [0, 0, 0, 0])
        est.on_encoders(20_000_000, counts)
        est.on_imu(20_000_000, gyro)
        assert est.counters["encoders.inconsistent"] == 1, counts
        assert est.counters["encoders.isolated"] == 0, counts
        assert est.ekf.counters["odom.accepted"] == 0, counts


def test_wheel_at_rest_is_not_blamed_for_its_partners_fault() -> None:
    """Review finding: wheels 2 and 3 at rest (true speeds (b, 0, 0, b), b = 16 counts /
    10 ms = 7.6 rad/s: n . w = 0; yaw rate c (b + b) = 2cb = 0.60 rad/s, the gyro's), then
    wheel 1's encoder reads twice its speed: (2b, 0, 0, b). r = 2b - b = b = 7.6 rad/s (beyond
    6 sigma_r ~ 2.9), odometry yaw rate 3cb against the gyro's 2cb: d = cb = c r (0.30 rad/s,
    beyond the gate): pair {1, 3}, of which wheel 3 reads 0, so the readings alone would
    isolate wheel 3 and fuse a diagonal error. The filter's velocity has wheel 3 at rest:
    dropped, not isolated (before: isolated to wheel 3)."""
    c = 0.0075 / 0.19
    b = 2 * A8
    est, ts = _driven(fresh(), [16, 0, 0, 16], 2 * c * b)
    i = ts // 10_000_000 - 1
    est.on_encoders(ts, [16 * (i - 1) + 32, 0, 0, 16 * i])
    est.on_imu(ts, 2 * c * b)
    assert est.counters["encoders.inconsistent"] == 1
    assert est.counters["encoders.isolated"] == 0


def test_stuck_encoder_closed_loop_with_and_without_the_gate() -> None:
    """Wheel 1's encoder stuck for 1 s at 45 s of the lemniscate (wheel 1 turns at ~4 rad/s
    there; plant.faults encoder_stuck). Measured: without the gate the estimate runs away
    by 169 mm within the second (the lidar fixes are then gated against the over-confident
    filter); with the gate dropping the faulty samples (isolation off) 86 of the 100 are
    dropped and the error stays at 11 mm (gyro, lidar and the velocity states carry the
    filter); isolating the stuck wheel (the default) fuses all 100 from wheels 2-4 and the
    error stays at 1.3 mm, as without the fault. Bounds between the three with margin: 4 mm,
    30 mm, 80 mm; 50 of 100 samples flagged, 90 isolated to wheel 1 (none to another)."""
    fault = ({"type": "encoder_stuck", "wheels": [1], "start_s": 45.0, "end_s": 46.0},)
    base = lemniscate_trial(46.5)
    res = {}
    for gate, iso in ((6.0, True), (6.0, False), (0.0, True)):
        tr = replace(base, plant=replace(base.plant, faults=fault),
                     estimator={"type": "ekf", "odom": {"consistency_gate": gate,
                                                        "isolate_stuck_wheel": iso}})
        t, est, truth, fb = closed_loop(tr)
        d = est_error(est, truth)
        h = fb.estimator.health()
        res[gate, iso] = (float(np.hypot(d[:, 0], d[:, 1])[t >= 44.0].max()),
                          h.get("encoders.inconsistent", 0), h.get("encoders.isolated", 0),
                          h.get("encoders.isolated.wheel1", 0))
    assert res[6.0, True][0] < 0.004 and res[6.0, True][1] >= 50
    assert res[6.0, True][3] >= 90 and res[6.0, True][2] == res[6.0, True][3]
    assert 0.004 < res[6.0, False][0] < 0.03 and res[6.0, False][1] >= 50
    assert res[6.0, False][2] == 0
    assert res[0.0, True][0] > 0.08 and res[0.0, True][1] == 0


@pytest.mark.parametrize("imu_hz", [200.0, 50.0])
def test_gate_uses_the_nearest_gyro_when_rates_differ(imu_hz: float) -> None:
    """IMU at 200 or 50 Hz, encoders at 100 Hz: no gyro sample shares an odometry stamp, so
    the gate checks a suspect sample against the latest gyro sample within one IMU period
    (review finding: it fell back to the wheel residual alone and dropped the good odometry
    of the fault-free, saturating Case 2: x RMSE 7.5 -> 23.8 mm at 200 Hz). Case 2 with the
    gate gives the gate-off floats; a stuck encoder is still caught."""
    exp = load_experiment(ROOT / "experiments" / "paper_circle_saturation.yaml")
    t = exp.trials[0]
    t = replace(t, duration_s=20.0, plant=replace(t.plant, sensors={"imu": {"rate_hz": imu_hz}}))
    runs = [run_trial_inprocess(replace(t, estimator={"type": "ekf",
                                                      "odom": {"consistency_gate": g}}))
            for g in (6.0, 0.0)]
    assert np.array_equal(runs[0].truth, runs[1].truth)
    fault = ({"type": "encoder_stuck", "wheels": [1], "start_s": 45.0, "end_s": 46.0},)
    base = lemniscate_trial(46.5, sensors={"imu": {"rate_hz": imu_hz}})
    tr = replace(base, plant=replace(base.plant, faults=fault))
    tt, est, truth, fb = closed_loop(tr)
    d = est_error(est, truth)
    assert float(np.hypot(d[:, 0], d[:, 1])[tt >= 44.0].max()) < 0.03
    assert fb.estimator.health().get("encoders.inconsistent", 0) >= 50
