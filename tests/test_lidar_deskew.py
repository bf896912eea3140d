"""A rotating lidar's motion distortion in the twin (``plant.sensors.lidar.scan_time:
rotating``: beam i of N taken at ``stamp - (N-1-i)/N * T``, the stamp being the last beam's
time) and the EKF front end's de-skew (``estimator.lidar.deskew``, docs/estimation.md
sections 2 and 4).

Expected values: the geometry tests are exact (noise-free beams, motions the twin's linear
pose interpolation and the de-skew's constant-velocity model represent exactly), so their
tolerances are rounding (1e-9 m). The closed-loop bounds come from the measured runs of
docs/estimation.md section 5 (paper_lemniscate's BFANFTSMC trial, 20 s, in-process:
instantaneous scans 0.658 mm / 0.0216 deg RMSE, rotating without de-skew 7.46 mm /
0.139 deg, rotating with de-skew 0.669 mm / 0.0230 deg).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from mwomr_hil.estimation.estimator import EkfEstimator, EstimatorConfig
from mwomr_hil.estimation.lidar_loc import scan_to_body_points
from mwomr_hil.estimation.pluggable import EkfPlugin
from mwomr_hil.experiment.config import ConfigError, load_experiment, parse_experiment
from mwomr_hil.experiment.runner import make_feedback, run_trial_inprocess
from mwomr_hil.plant.sensors import LidarConfig, RoomMap, SensorConfigError, SensorSuite

REPO = Path(__file__).resolve().parents[1]
T_NS = 100_000_000  # one revolution at the default 10 Hz
STEP_NS = 10_000_000  # the control period the twin calls the sensors at


def exact_lidar(**kw) -> LidarConfig:
    return LidarConfig(range_sigma=0.0, range_sigma_rel=0.0, range_quantum=0.0,
                       dropout_prob=0.0, **kw)


def motion(t_ns: float) -> np.ndarray:
    """Constant global velocity and yaw rate: 0.3 m/s in x, -0.2 m/s in y, 0.8 rad/s."""
    t = t_ns * 1e-9
    return np.array([-0.4 + 0.3 * t, 0.2 - 0.2 * t, 0.3 + 0.8 * t])


def drive(lidar, t_end_ns: int):
    """Call the lidar at every control step from 0 to t_end_ns; the scans it produced."""
    scans = []
    for t in range(0, t_end_ns + 1, STEP_NS):
        s = lidar.step(t, motion(t))
        if s is not None:
            scans.append(s)
    return scans


def room_wall_distance(pose, pts: np.ndarray) -> np.ndarray:
    """[m] distance of body-frame points ``pts`` (N, 2), seen from ``pose``, to the nearest
    wall of the default room (x = +-2 m, y = +-1.5 m)."""
    x, y, th = (float(v) for v in pose)
    ct, st = math.cos(th), math.sin(th)
    wx, wy = x + ct * pts[:, 0] - st * pts[:, 1], y + st * pts[:, 0] + ct * pts[:, 1]
    return np.minimum.reduce([np.abs(wx + 2), np.abs(wx - 2), np.abs(wy + 1.5),
                              np.abs(wy - 1.5)])


# ------------------------------------------------------------------------------- config
def test_scan_time_is_validated_with_its_key() -> None:
    with pytest.raises(SensorConfigError) as ei:
        SensorSuite.from_config({"lidar": {"scan_time": "spinning"}})
    assert ei.value.errors == [
        "plant.sensors.lidar.scan_time: 'spinning': choose 'instantaneous' (every beam at the "
        "stamp) or 'rotating' (beam i at stamp - (N-1-i)/N / rate_hz)"]
    assert SensorSuite.from_config({"lidar": {"scan_time": "rotating"}}).lidar.rotating
    assert LidarConfig().scan_time == "instantaneous" and LidarConfig().scan_period_s == 0.0
    assert LidarConfig(scan_time="rotating", rate_hz=5.0).scan_period_s == 0.2


def test_scan_time_error_carries_the_yaml_line() -> None:
    text = ("name: t\ntrajectory: {type: lemniscate}\ncontrollers: [csmc]\n"
            "plant:\n  type: twin\n  sensors:\n    lidar:\n      scan_time: rotatin\n"
            "estimator:\n  type: ekf\n  lidar: {scan_period_s: -1}\n")
    with pytest.raises(ConfigError) as ei:
        parse_experiment(text, "x.yaml")
    errs = ei.value.errors
    assert len(errs) == 2, errs
    assert errs[0].startswith("x.yaml:8:") and "plant.sensors.lidar.scan_time: 'rotatin'" \
        in errs[0], errs
    assert errs[1].startswith("x.yaml:11:") and "estimator.lidar.scan_period_s" in errs[1]


# ------------------------------------------------------------------------------- twin
def test_rotating_beams_are_cast_from_the_pose_at_their_time() -> None:
    room = RoomMap.from_config(None)
    lidar = SensorSuite(lidar=exact_lidar(scan_time="rotating", mount_xy=(0.02, 0.05)),
                        room=room).lidar
    scans = drive(lidar, 3 * T_NS)
    assert [s.t_ns for s in scans] == [0, T_NS, 2 * T_NS, 3 * T_NS]
    ref = SensorSuite(lidar=exact_lidar(mount_xy=(0.02, 0.05)), room=room).lidar
    n = 360
    for s in scans[1:]:  # the first scan has no earlier poses (taken at the first one)
        for i in (0, 1, 90, 180, 300, n - 1):
            t_i = s.t_ns - (n - 1 - i) / n * T_NS
            r = ref.true_ranges(motion(t_i))[i]
            assert s.ranges[i] == pytest.approx(r, abs=1e-9), (s.t_ns, i)
    # the first beam of a scan is ~T earlier: the robot moved 36 mm, so the scan differs
    inst = ref.true_ranges(motion(scans[-1].t_ns))
    assert np.max(np.abs(scans[-1].ranges - inst)) > 0.02


def test_rotating_scan_of_a_robot_at_rest_is_the_instantaneous_one() -> None:
    rot = SensorSuite(lidar=LidarConfig(scan_time="rotating"), seed=4)
    inst = SensorSuite(lidar=LidarConfig(), seed=4)
    pose = (0.3, -0.2, 0.7)
    for t in range(0, 2 * T_NS + 1, STEP_NS):
        a, b = rot.lidar.step(t, pose), inst.lidar.step(t, pose)
        assert (a is None) == (b is None)
        if a is not None:  # the same noise draws; ranges to rounding of the ray-cast
            np.testing.assert_allclose(a.ranges, b.ranges, rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------- de-skew
def test_deskewed_points_lie_on_the_walls_from_the_stamp_pose() -> None:
    room = RoomMap.from_config(None)
    lidar = SensorSuite(lidar=exact_lidar(scan_time="rotating", mount_xy=(0.02, 0.05)),
                        room=room).lidar
    scan = drive(lidar, 2 * T_NS)[-1]
    x, y, th = motion(scan.t_ns)
    ct, st = math.cos(th), math.sin(th)
    v_body = (ct * 0.3 + st * -0.2, -st * 0.3 + ct * -0.2)  # Rot(-theta) V

    def wall_distance(pts: np.ndarray) -> np.ndarray:
        return room_wall_distance((x, y, th), pts)

    pts, n_bad = scan_to_body_points(scan, None, (v_body[0], v_body[1], 0.8, 0.1))
    assert n_bad == 0 and pts.shape == (360, 2)
    assert np.max(wall_distance(pts)) < 1e-9
    raw, _ = scan_to_body_points(scan)
    assert np.max(wall_distance(raw)) > 0.02  # the skew the de-skew removed
    same, _ = scan_to_body_points(scan, None, (v_body[0], v_body[1], 0.8, 0.0))
    np.testing.assert_array_equal(same, raw)  # period 0: as taken


def test_scan_period_from_the_trial_and_the_options() -> None:
    exp = load_experiment(REPO / "experiments/paper_lemniscate.yaml")
    trial = exp.trials[0]
    assert EkfPlugin.from_trial(trial).est.scan_period_s == 0.0  # instantaneous: nothing
    rot = dataclasses.replace(trial, plant=dataclasses.replace(
        trial.plant, sensors={"lidar": {"scan_time": "rotating", "rate_hz": 5}}))
    assert EkfPlugin.from_trial(rot).est.scan_period_s == pytest.approx(0.2)
    off = dataclasses.replace(rot, estimator={"type": "ekf", "lidar": {"deskew": False}})
    assert EkfPlugin.from_trial(off).est.scan_period_s == 0.0
    cfg = EstimatorConfig.from_config({"lidar": {"scan_period_s": 0.125}})
    assert EkfEstimator(cfg, scan_period_s=0.1).scan_period_s == 0.125


# ------------------------------------------------------------------------------- closed loop
def run_case(trial, rotating: bool, deskew: bool) -> tuple[float, float, dict]:
    sensors = {"lidar": {"scan_time": "rotating"}} if rotating else {}
    t = dataclasses.replace(
        trial, duration_s=20.0, plant=dataclasses.replace(trial.plant, sensors=sensors),
        estimator={"type": "ekf", "lidar": {"deskew": deskew}})
    fb = make_feedback(t)
    res = run_trial_inprocess(t, feedback=fb)
    d = res.est - res.truth
    d[:, 2] = np.mod(d[:, 2] + np.pi, 2 * np.pi) - np.pi
    rm = np.sqrt(np.mean(d ** 2, axis=0))
    return math.hypot(rm[0], rm[1]), math.degrees(rm[2]), fb.estimator.health()


def test_deskew_recovers_the_instantaneous_accuracy_on_the_lemniscate() -> None:
    exp = load_experiment(REPO / "experiments/paper_lemniscate.yaml")
    trial = next(t for t in exp.trials if t.name == "bfanftsmc")
    assert trial.plant.sensors in ({}, None)  # the file's defaults: instantaneous scans
    p_a, th_a, h_a = run_case(trial, False, True)
    p_b, th_b, h_b = run_case(trial, True, False)
    p_c, th_c, h_c = run_case(trial, True, True)
    # measured (module docstring): a 0.658 mm / 0.0216 deg, b 7.46 / 0.139, c 0.669 / 0.0230
    assert p_a == pytest.approx(0.658e-3, rel=0.05) and th_a == pytest.approx(0.0216, rel=0.05)
    assert "lidar.deskewed" not in h_a and "lidar.deskewed" not in h_b
    assert h_c["lidar.deskewed"] == 200  # every scan of 20 s at 10 Hz
    # without de-skew the ~22 mm smear of a revolution biases the fix: >= 8x worse
    assert p_b > 8 * p_a and th_b > 4 * th_a
    # with it, within 5 % (position) and 10 % (heading) of instantaneous scans
    assert p_c < 1.05 * p_a and th_c < 1.10 * th_a


# ------------------------------------------------------------------------------- lockstep


def test_rotating_scans_lockstep_over_zenoh_equal_inprocess(tmp_path: Path) -> None:
    """The twin node keeps its own pose history and the estimator node de-skews from the
    trial's lidar config: every series equals the in-process run bit for bit (as
    tests/test_estimation_nodes.py checks for instantaneous scans)."""
    from mwomr_hil.experiment.manager import run_experiment_distributed
    from nodes_support import robot_id
    from test_estimation_nodes import YAML  # the EKF's lockstep trial, with rotating scans

    plant = "sensors: {{encoders: {{dropout_prob: 0.05}}}}"
    assert plant in YAML
    p = tmp_path / "deskew.yaml"
    p.write_text(YAML.replace(plant, "sensors: {{lidar: {{scan_time: rotating}}}}").format(
        duration=2.0, mode="lockstep", robot=robot_id("deskew")))
    exp = load_experiment(p)
    (res,), _ = run_experiment_distributed(exp, tmp_path / "run", progress_bar=False)
    assert res.faulted is None, res.faulted
    fb = make_feedback(exp.trials[0])
    ref = run_trial_inprocess(exp.trials[0], feedback=fb)
    assert fb.estimator.health()["lidar.deskewed"] == 20  # 2 s of 10 Hz scans, de-skewed
    for name in ("t", "truth", "ref", "est", "u_cmd", "u", "s", "k_hat", "est_v"):
        np.testing.assert_array_equal(getattr(res, name), getattr(ref, name), err_msg=name)
    assert np.any(res.est != res.truth)


# ------------------------------------------------------------------------------- clockwise
def test_scan_direction_is_validated_with_its_yaml_line() -> None:
    assert EstimatorConfig.from_config(None).lidar.scan_direction == "ccw"
    assert EstimatorConfig.from_config({"lidar": {"scan_direction": "cw"}}).lidar \
        .scan_direction == "cw"
    text = ("name: t\ntrajectory: {type: lemniscate}\ncontrollers: [csmc]\n"
            "plant:\n  type: twin\n"
            "estimator:\n  type: ekf\n  lidar:\n    scan_direction: clockwise\n")
    with pytest.raises(ConfigError) as ei:
        parse_experiment(text, "x.yaml")
    (err,) = ei.value.errors
    assert err.startswith("x.yaml:9:") and "estimator.lidar.scan_direction: 'clockwise': " \
        "choose 'ccw'" in err, err


def clockwise_scan(t_ns: int, mount_xy=(0.02, 0.05)):
    """A clockwise revolution ending at ``t_ns`` (an RPLIDAR's, as its driver stamps and bins
    it: bins are CCW bearings, taken in the order 0, B-1, ..., 1, the last at the stamp),
    built by hand: bin i is ray-cast from ``motion`` at its time ``t_ns - (B-1-p_i)/B T``,
    ``p_i = (B - i) mod B`` (tests/test_lidar_rplidar.py derives that order from the
    protocol's bytes). The twin's instantaneous lidar does the ray-cast."""
    room = RoomMap.from_config(None)
    ref = SensorSuite(lidar=exact_lidar(mount_xy=mount_xy), room=room).lidar
    scan = ref.scan(t_ns, motion(t_ns))
    n = scan.ranges.shape[0]
    r = np.empty(n)
    for i in range(n):
        p = (n - i) % n
        r[i] = ref.true_ranges(motion(t_ns - (n - 1 - p) / n * T_NS))[i]
    return dataclasses.replace(scan, ranges=r)


def test_clockwise_deskew_recovers_the_pose_and_ccw_does_not() -> None:
    from mwomr_hil.estimation.lidar_loc import LidarLocalizer
    t = 2 * T_NS
    scan = clockwise_scan(t)
    truth = motion(t)
    x, y, th = truth
    ct, st = math.cos(th), math.sin(th)
    vb = (ct * 0.3 + st * -0.2, -st * 0.3 + ct * -0.2)  # Rot(-theta) V of motion()
    prior = truth + np.array([0.01, -0.01, 0.01])
    loc = LidarLocalizer(RoomMap.from_config(None))

    def fit(sweep) -> tuple[bool, float, float]:
        f = loc.fit(scan, prior, sweep)
        return (f.ok, math.hypot(f.pose[0] - x, f.pose[1] - y),
                abs(math.degrees(f.pose[2] - th)))

    def wall_distance(sweep) -> float:  # [m] worst point, from the true stamp pose
        return float(np.max(room_wall_distance(truth, scan_to_body_points(scan, None,
                                                                          sweep)[0])))

    cw_sweep, ccw_sweep = (vb[0], vb[1], 0.8, 0.1, -1.0), (vb[0], vb[1], 0.8, 0.1, 1.0)
    # cw: the points are on the walls to rounding, the fit exact (measured 1e-13 mm, 1e-14 deg)
    ok, dp, dth = fit(cw_sweep)
    assert wall_distance(cw_sweep) < 1e-9
    assert ok and dp < 1e-3 and dth < 0.05, (dp, dth)
    # ccw on the same scan moves each point by the motion of another beam's time: points up
    # to 0.12 m off the walls, the fit rejected (RMS 35.4 mm > max_rms 30 mm) 17.5 mm and
    # 0.35 deg off (measured); no de-skew: 0.12 m, a fit 12.4 mm / 2.08 deg off
    ok, dp, dth = fit(ccw_sweep)
    assert wall_distance(ccw_sweep) > 0.1
    assert not ok and dp > 0.01 and dth > 0.2, (ok, dp, dth)
    assert wall_distance(None) > 0.1 and fit(None)[1] > 0.01


def test_ekf_front_end_deskews_a_clockwise_scan_with_scan_direction_cw() -> None:
    """The same scan through ``EkfEstimator.on_scan``: the filter starts 0.15 s before the
    stamp at the true pose and velocity (motion() is constant-velocity, which the filter's
    prediction follows exactly), so its chord velocity is the true one."""
    t = 2 * T_NS
    scan, truth = clockwise_scan(t), motion(t)
    out = {}
    for d in ("cw", "ccw"):
        est = EkfEstimator(EstimatorConfig.from_config({"lidar": {"scan_direction": d}}),
                           scan_period_s=0.1)
        t0 = t - 3 * T_NS // 2
        est.reset(t0, motion(t0), (0.3, -0.2, 0.8))
        fused = est.on_scan(t, scan)
        assert est._fix_last_t == (t if fused else None)  # the chord's start (next test)
        f = est.last_fit
        out[d] = (fused, math.hypot(*(f.pose[:2] - truth[:2])),
                  abs(math.degrees(f.pose[2] - truth[2])))
        assert est.health()["lidar.deskewed"] == 1
    # measured: cw fused, 1e-13 mm / 1e-14 deg; ccw rejected (RMS 35.6 mm), 16.6 mm / 0.24 deg
    assert out["cw"][0] and out["cw"][1] < 1e-3 and out["cw"][2] < 0.05, out
    assert not out["ccw"][0] and out["ccw"][1] > 0.01, out


def test_deskew_chord_does_not_take_the_last_fix_for_motion() -> None:
    """Review finding: a revolution shorter than the configured T (a real lidar's motor
    drift) puts the previous fix inside the chord's window [t_s - (N-1)/N T, t_s]; its
    correction (here 5 mm and 0.3 deg) is a jump of the filter's pose, and the chord took it
    for motion: 66 mm/s and 5.75 deg/s off. Starting the chord just after the fix leaves the
    error of the filter's own velocity (15.3 / 16.3 mm/s, 2.7 / 2.8 deg/s measured, the
    velocity state being off after the correction)."""
    V = (0.3, -0.2, 0.8)  # motion()'s constant global velocity
    tn = 2 * T_NS
    errs = {}
    for prev_dt, bookkeeping in ((T_NS, True), (T_NS - 2_000_000, True),
                                 (T_NS - 2_000_000, False)):
        est = EkfEstimator(EstimatorConfig.from_config({"lidar": {"scan_direction": "cw"}}),
                           scan_period_s=0.1)
        t0 = tn - 3 * T_NS // 2
        est.reset(t0, motion(t0), V)
        tp = tn - prev_dt
        res = est.ekf.update_pose(tp, motion(tp) + np.array([0.005, 0.0, math.radians(0.3)]),
                                  np.diag([1e-6, 1e-6, 1e-6]), ("x", "y", "theta"), 1.0, "pose")
        assert res.accepted
        est._fix_last_t = tp if bookkeeping else None  # what on_scan records for a fix
        prior = est.ekf.pose_at(tn)[0]
        vx, vy, w, *_ = est._sweep(tn, prior, 360)
        ct, st = math.cos(prior[2]), math.sin(prior[2])
        vbx, vby = ct * V[0] + st * V[1], -st * V[0] + ct * V[1]
        errs[(prev_dt, bookkeeping)] = (math.hypot(vx - vbx, vy - vby), abs(w - V[2]))
    inside, outside = errs[(T_NS - 2_000_000, True)], errs[(T_NS, True)]
    leaked = errs[(T_NS - 2_000_000, False)]
    assert inside[0] < 1.2 * outside[0] + 1e-3 and inside[1] < 1.2 * outside[1] + 1e-3, errs
    assert leaked[0] > 3.0 * inside[0] and leaked[1] > 1.5 * inside[1], errs  # the old chord
