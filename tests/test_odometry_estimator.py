"""Dead reckoning from the wheel encoders and the gyro (``estimator: {type: odometry}``,
mwomr_hil.estimation.odometry): by hand on pure motions (spec Eqs. 1-3), its publication
contract (the EKF plug-in's: an estimate once the step's encoder and IMU samples are in, else
on ``end_of_step``), missing samples (the last velocity / rate held), closed loop in process
(the error grows without the lidar), over Zenoh in lockstep (the in-process floats exactly),
and its options checked at load (``mwomr-hil check`` exits 2 with the line)."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mwomr_hil.estimation.odometry import OdometryEstimator
from mwomr_hil.experiment.config import ConfigError, parse_experiment
from mwomr_hil.model.params import PAPER
from mwomr_hil.msgs import keys
from mwomr_hil.nodes.placeholder import ImuSample, WheelSpeedSample
from mwomr_hil.plant.sensors import SensorConfigError

REPO = Path(__file__).resolve().parents[1]
T_NS = 10_000_000  # [ns] 100 Hz samples
CPR = 1320  # [counts/rev] the encoder model's default
Q = 2.0 * math.pi / CPR  # [rad/count]
R, LW = PAPER.R, PAPER.LW  # Table 1: 0.03 m, L + W = 0.19 m


def enc(k: int, counts: tuple[int, int, int, int]) -> WheelSpeedSample:
    """Encoder sample of step k: cumulative counts (and their last-period speed)."""
    return WheelSpeedSample(k * T_NS, (0.0, 0.0, 0.0, 0.0), counts)


def run(est: OdometryEstimator, steps: int, per_step: tuple[int, int, int, int],
        gyro: float | None = 0.0, start: int = 0) -> list:
    """Steps ``start..start+steps``, wheel k turning ``per_step[k]`` counts a step, the gyro
    (if not None) reading ``gyro``; the estimates the steps gave (update or end_of_step)."""
    out = []
    for k in range(start, start + steps + 1):
        c = tuple(per_step[i] * k for i in range(4))
        e = est.update(enc(k, c))  # type: ignore[arg-type]
        if gyro is not None:
            e = est.update(ImuSample(k * T_NS, gyro, (0.0, 0.0))) or e
        e = est.end_of_step(k * T_NS) or e
        assert e is not None and e.t_ns == k * T_NS
        out.append(e)
    return out


@pytest.mark.parametrize("heading", ["gyro", "wheels"])
def test_pure_forward_motion_by_hand(heading: str) -> None:
    # all four wheels 21 counts a step (omega = 21 Q / 10 ms = 9.996 rad/s): Eq. (1) gives
    # xdot_b = (R/4)(-w + w - w + w) = 0, ydot_b = (R/4) 4w = R w, thetadot = 0; forward is
    # (-sin theta, cos theta) in the global frame (Eqs. 2-3, spec section 1)
    th0 = 0.3
    est = OdometryEstimator(PAPER, {"type": "odometry", "heading": heading},
                            initial_pose=(0.5, -0.2, th0))
    e = run(est, 100, (21, 21, 21, 21))
    d = R * 2100 * Q  # [m] wheel radius x wheel angle after 100 steps: 0.29988 m
    np.testing.assert_allclose(e[-1].pose, [0.5 - d * math.sin(th0), -0.2 + d * math.cos(th0),
                                            th0], rtol=0, atol=1e-12)
    v = R * 21 * Q / 0.01  # [m/s]
    np.testing.assert_allclose(e[-1].velocity, [-v * math.sin(th0), v * math.cos(th0), 0.0],
                               rtol=0, atol=1e-12)
    assert e[-1].covariance is None  # dead reckoning has no covariance
    assert e[0].pose.tolist() == [0.5, -0.2, th0]


def test_pure_rotation_by_hand() -> None:
    # wheels [+21, -21, -21, +21] counts a step: Eq. (1) gives xdot_b = (R/4)(-w - w + w + w)
    # = 0, ydot_b = (R/4)(w - w - w + w) = 0, thetadot = (R/4) 4w / (L + W) = R w / (L + W)
    th0 = -0.4
    wheels = OdometryEstimator(PAPER, {"heading": "wheels"}, initial_pose=(0.1, 0.2, th0))
    e = run(wheels, 100, (21, -21, -21, 21), gyro=None)
    dth = R * 2100 * Q / LW  # [rad] after 100 steps: 1.5783 rad
    np.testing.assert_allclose(e[-1].pose, [0.1, 0.2, th0 + dth], rtol=0, atol=1e-12)
    assert e[-1].pose[:2].tolist() == [0.1, 0.2]  # no translation at all, not even rounding
    np.testing.assert_allclose(e[-1].velocity, [0.0, 0.0, R * 21 * Q / 0.01 / LW], atol=1e-12)
    # heading: gyro takes the gyro's rate instead (1.2 rad/s here, the wheels say 1.578): each
    # reading covers its sample period, the first (t = 0) none: 100 periods of 10 ms
    gyro = OdometryEstimator(PAPER, {}, initial_pose=(0.1, 0.2, th0))
    e = run(gyro, 100, (21, -21, -21, 21), gyro=1.2)
    np.testing.assert_allclose(e[-1].pose, [0.1, 0.2, th0 + 1.2 * 1.0], rtol=0, atol=1e-12)
    assert e[-1].velocity[2] == 1.2


def test_constant_twist_arc_within_the_midpoint_rule_bound() -> None:
    # forward and turning at once (wheels 28, 14, 14, 28 counts a step): a circle. The
    # midpoint rule rotates each step's chord by the mean heading, which is the chord's exact
    # direction on a circle; its length is off by the factor sinc(dth / 2) ~ 1 - dth^2 / 24
    th0 = 0.2
    est = OdometryEstimator(PAPER, {"heading": "wheels"}, initial_pose=(0.0, 0.0, th0))
    n = 300
    e = run(est, n, (28, 14, 14, 28), gyro=None)
    w = np.array([28, 14, 14, 28]) * Q / 0.01
    vx, vy, om = (R / 4) * np.array([-w[0] + w[1] - w[2] + w[3], w.sum(),
                                     (w[0] - w[1] - w[2] + w[3]) / LW])  # Eq. (1)
    th = th0 + om * n * 0.01
    exact = [(vx * (math.sin(th) - math.sin(th0)) + vy * (math.cos(th) - math.cos(th0))) / om,
             (-vx * (math.cos(th) - math.cos(th0)) + vy * (math.sin(th) - math.sin(th0))) / om]
    err = math.hypot(*(e[-1].pose[:2] - exact))
    dth = om * 0.01
    bound = n * math.hypot(vx, vy) * 0.01 * dth ** 2 / 24
    # 3 s, 0.90 m along the circle: 0.93 um off (the bound: 1.04 um); the error being near
    # the bound shows it is the rule's, not something else's
    assert 0.5 * bound <= err <= 1.01 * bound < 1.1e-6
    assert e[-1].pose[2] == pytest.approx(th, abs=1e-12)


def test_estimate_goes_out_once_the_steps_samples_are_in() -> None:
    """The EKF plug-in's contract: update returns the step's estimate when its encoder and
    IMU samples (same stamp) are both in, in either order; end_of_step then gives None;
    without one of them, end_of_step gives it. heading: wheels needs the encoders only."""
    est = OdometryEstimator(PAPER, {})
    c = (0, 0, 0, 0)
    assert est.update(enc(0, c)) is None  # type: ignore[arg-type]
    e = est.update(ImuSample(0, 0.0, (0.0, 0.0)))
    assert e is not None and e.t_ns == 0 and est.end_of_step(0) is None
    assert est.update(ImuSample(T_NS, 0.0, (0.0, 0.0))) is None
    e = est.update(enc(1, (21, 21, 21, 21)))  # type: ignore[arg-type]
    assert e is not None and e.t_ns == T_NS and est.end_of_step(T_NS) is None
    assert est.update(ImuSample(2 * T_NS, 0.0, (0.0, 0.0))) is None  # encoders lost
    e = est.end_of_step(2 * T_NS)
    assert e is not None and e.t_ns == 2 * T_NS
    assert est.update(enc(2, (42, 42, 42, 42))) is None  # type: ignore[arg-type]  # late
    assert est.counters["encoders.out_of_order"] == 0  # newer than the last one: taken
    wheels = OdometryEstimator(PAPER, {"heading": "wheels"})
    e = wheels.update(enc(0, c))  # type: ignore[arg-type]
    assert e is not None and e.t_ns == 0


def test_lost_encoder_sample_holds_the_velocity_and_the_counts_catch_up() -> None:
    est = OdometryEstimator(PAPER, {"heading": "wheels"}, initial_pose=(0.0, 0.0, 0.0))
    e = run(est, 4, (21, 21, 21, 21), gyro=None)
    y4 = e[-1].pose[1]
    v = R * 21 * Q / 0.01  # [m/s] forward (+Y at theta = 0)
    assert y4 == pytest.approx(4 * v * 0.01, abs=1e-12)
    # step 5's sample lost: the estimate holds the last velocity
    e5 = est.end_of_step(5 * T_NS)
    assert e5 is not None and e5.pose[1] == pytest.approx(y4 + v * 0.01, abs=1e-12)
    assert e5.velocity[1] == pytest.approx(v, abs=1e-12)
    assert est.counters["encoders.held"] == 1
    # the robot had in fact stopped at step 4: step 6's counts are step 4's, and the count
    # difference over the gap puts the pose back on the wheels' displacement
    e6 = est.update(enc(6, (84, 84, 84, 84)))  # type: ignore[arg-type]
    assert e6 is not None and e6.pose[1] == y4 and e6.velocity[1] == 0.0


def test_lost_gyro_sample_holds_the_rate() -> None:
    est = OdometryEstimator(PAPER, {}, initial_pose=(0.0, 0.0, 1.0))
    z = (0, 0, 0, 0)
    for k in range(4):  # rate 0.5 rad/s, steps 0..3
        est.update(enc(k, z))  # type: ignore[arg-type]
        est.update(ImuSample(k * T_NS, 0.5, (0.0, 0.0)))
    est.update(enc(4, z))  # type: ignore[arg-type]  # step 4: the IMU sample lost
    e4 = est.end_of_step(4 * T_NS)
    assert e4 is not None and e4.pose[2] == pytest.approx(1.0 + 0.5 * 0.04, abs=1e-12)
    est.update(enc(5, z))  # type: ignore[arg-type]
    e5 = est.update(ImuSample(5 * T_NS, 2.0, (0.0, 0.0)))  # its own period only
    assert e5 is not None
    assert e5.pose[2] == pytest.approx(1.0 + 0.5 * 0.04 + 2.0 * 0.01, abs=1e-12)
    assert est.counters["imu.held"] == 1


@pytest.mark.parametrize("imu_hz", [100.0, 200.0, 250.0])
def test_imu_faster_than_the_control_rate_is_read_once_a_step(imu_hz: float) -> None:
    # review finding: the twin reads its sensors at control steps, so a 200 Hz IMU gives one
    # reading per 10 ms, the mean rate over those 10 ms; taken for a 5 ms period, every
    # interval looked like a lost sample (half of it at the old rate: 0.57 deg off on
    # theta = 0.5 sin 2t). With the control period known the heading is exact (the mean
    # rates integrate to the true theta: 1e-12 rad) and nothing is held.
    est = OdometryEstimator(PAPER, {}, imu_rate_hz=imu_hz, control_period_ns=T_NS)
    th = [0.5 * math.sin(2.0 * k * 0.01) for k in range(301)]
    z = (0, 0, 0, 0)
    for k in range(301):
        est.update(enc(k, z))  # type: ignore[arg-type]
        g = (th[k] - th[k - 1]) / 0.01 if k else 1.0
        e = est.update(ImuSample(k * T_NS, g, (0.0, 0.0))) or est.end_of_step(k * T_NS)
        assert e is not None and e.pose[2] == pytest.approx(th[k], abs=1e-12), k
    assert est.counters["imu.held"] == 0


def test_numpy_integer_stamps_are_stamps() -> None:
    # review finding: np.int64 stamps (what numpy arithmetic on stamps gives) were all
    # counted invalid.stamp and the estimate never moved
    est = OdometryEstimator(PAPER, {})
    e = None
    for k in range(3):
        est.update(WheelSpeedSample(np.int64(k * T_NS), (0.0,) * 4, (10 * k,) * 4))
        e = est.update(ImuSample(np.int64(k * T_NS), 0.0, (0.0, 0.0))) or e
    e = est.end_of_step(2 * T_NS) or e
    assert e is not None and not any(k.endswith("invalid.stamp") for k in est.counters)
    # 10 counts a step on every wheel: forward R * 10 Q / T (Eq. 1), 0.0476 m over 2 steps
    assert e.pose[1] == pytest.approx(R * 20 * Q, rel=1e-12) and e.pose[0] == pytest.approx(0.0)
    assert est.update(WheelSpeedSample(True, (0.0,) * 4, (30,) * 4)) is None  # type: ignore[arg-type]
    assert est.counters["encoders.invalid.stamp"] == 1


def test_bad_samples_are_counted_never_raised() -> None:
    est = OdometryEstimator(PAPER, {})
    assert est.update(WheelSpeedSample(0, (1.0, 2.0, math.nan, 0.0))) is None
    assert est.update(WheelSpeedSample(0, (0.0,) * 4, (1, 2, 3))) is None  # type: ignore[arg-type]
    assert est.update(ImuSample(0, math.inf, (0.0, 0.0))) is None
    est.update(ImuSample(T_NS, 0.0, (0.0, 0.0)))
    assert est.update(ImuSample(T_NS, 0.0, (0.0, 0.0))) is None

    class Scan:
        t_ns, ranges = 0, [1.0, 2.0]
    assert est.update(Scan()) is None
    assert est.health() == {"encoders.received": 2, "encoders.invalid": 2,
                            "encoders.invalid.omega": 1, "encoders.invalid.ticks": 1,
                            "imu.received": 3, "imu.invalid": 1, "imu.invalid.non_finite": 1,
                            "imu.out_of_order": 1, "lidar.ignored": 1}


def test_an_implausible_wheel_speed_is_invalid_not_integrated() -> None:
    # 1e308 rad/s decoded and was integrated: the pose became [nan, inf, 0] for good and
    # every later estimate went out as null (a helper's report); the EKF's bound (200 rad/s)
    est = OdometryEstimator(PAPER, {"heading": "wheels"}, initial_pose=(0.0, 0.0, 0.0))
    assert est.update(WheelSpeedSample(0, (1e308, 0.0, 0.0, 0.0))) is None
    assert est.health()["encoders.invalid.implausible_speed"] == 1
    est = OdometryEstimator(PAPER, {"heading": "wheels"}, initial_pose=(0.0, 0.0, 0.0))
    # by counts: one reading of 1e6 counts (~4.8e5 rad/s over 10 ms) is a lost sample: the
    # velocity is held, and the next good counts catch up from the last good baseline
    e = run(est, 2, (21, 21, 21, 21), gyro=None)
    y2 = e[-1].pose[1]
    v = R * 21 * Q / 0.01  # [m/s]: 21 counts per 10 ms
    assert est.update(enc(3, (10**6,) * 4)) is None  # type: ignore[arg-type]
    assert est.health()["encoders.invalid.implausible_speed"] == 1
    e3 = est.end_of_step(3 * T_NS)
    assert e3 is not None and e3.velocity[1] == pytest.approx(v, abs=1e-12)  # held
    e4 = est.update(enc(4, (84,) * 4))  # type: ignore[arg-type]
    assert e4 is not None and e4.velocity[1] == pytest.approx(v, abs=1e-12)
    assert e4.pose[1] == pytest.approx(y2 + 2 * v * 0.01, abs=1e-12)  # on the wheels again
    for bad in (0, 10**400, "fast"):  # 10**400: an OverflowError traceback (a review)
        with pytest.raises(SensorConfigError, match="max_wheel_speed: expected a finite nu"):
            OdometryEstimator(PAPER, {"max_wheel_speed": bad})


# ---------------------------------------------------------------------------- trials
TRIAL = """\
name: odo
trajectory: {{type: lemniscate, size_m: 1.0, period_s: 40, heading: {{amplitude: 0.3}},
             start_offset: [0.01, -0.01, 0.0]}}
controllers: [bfanftsmc]
duration_s: {duration}
mode: {mode}
feedback: estimate
plant: {{type: twin, seed: {seed}, sensors: {sensors}}}
estimator: {estimator}
timeouts: {{lockstep_s: 2.0, deadman_s: 0.5, startup_s: 20}}
robot_id: {robot}
"""


def trial_yaml(estimator: str = "{type: odometry}", duration: float = 20.0, seed: int = 1,
               sensors: str = "{}", mode: str = "lockstep", robot: str = "odo0") -> str:
    return TRIAL.format(estimator=estimator, duration=duration, seed=seed, sensors=sensors,
                        mode=mode, robot=robot)


def test_odometry_runs_on_the_sensor_models_and_reads_no_lidar() -> None:
    from mwomr_hil.nodes.estimator import EstimatorNode, inputs
    from mwomr_hil.nodes.placeholder import ModelSensors, feedback_description, make_sensors
    (t,) = parse_experiment(trial_yaml(), "x.yaml").trials
    assert isinstance(make_sensors(t), ModelSensors)  # the same sensor stream as the EKF's
    assert feedback_description(t) == "estimate (odometry estimator, models sensors)"
    every = EstimatorNode.SUBSCRIBES.keys()
    assert inputs(t, every) == {keys.ENCODERS, keys.IMU, keys.CLOCK}
    (w,) = parse_experiment(trial_yaml("{type: odometry, heading: wheels}"), "x.yaml").trials
    assert inputs(w, every) == {keys.ENCODERS, keys.CLOCK}


def test_closed_loop_inprocess_error_grows_without_the_lidar() -> None:
    from mwomr_hil.experiment.runner import run_trial_inprocess
    (t,) = parse_experiment(trial_yaml(), "x.yaml").trials
    res = run_trial_inprocess(t)
    assert "odometry" in res.meta["feedback"]
    d = res.est - res.truth
    pos = np.hypot(d[:, 0], d[:, 1])
    # measured (seed 1, 20 s, BFANFTSMC): 14.1 mm at t = 0 (the start_offset: it starts from
    # P_d(0), like the EKF), 16.4 mm max over the first 2 s, 32.9 mm min over the last second,
    # 47.6 mm at 20 s; heading 4.9 deg off at 20 s (this seed's residual gyro bias, about
    # 0.25 deg/s, integrated). The EKF on the same seed and sensors: 1.7 mm max after 1 s
    assert pos[0] == pytest.approx(math.hypot(0.01, 0.01), abs=1e-12)
    assert pos[-100:].min() > 1.5 * pos[:200].max() and pos[-1] > 0.03
    assert abs(math.degrees(d[-1, 2])) > 2.0
    # the same trial with the sensors' errors off (gyro bias, noise and quantum, the wheels'
    # scale errors): the dead reckoning then follows the truth; what is left is the encoders'
    # 1320-count quantum (measured 0.135 mm max), the gyro heading exact to rounding
    ideal = ("{encoders: {scale_error_sigma: 0}, imu: {gyro_bias_sigma: 0, gyro_bias_walk: 0, "
             "gyro_noise_density: 0, gyro_lsb: 0}}")
    (t0,) = parse_experiment(trial_yaml(sensors=ideal, estimator="{type: odometry, "
                                        "initial_pose: [0.01, -0.01, 0.0]}"), "x.yaml").trials
    d0 = (r0 := run_trial_inprocess(t0)).est - r0.truth
    assert np.hypot(d0[:, 0], d0[:, 1]).max() < 0.3e-3
    assert np.abs(d0[:, 2]).max() < 1e-9


def test_lockstep_over_zenoh_equals_inprocess(tmp_path: Path) -> None:
    """Encoder and IMU dropouts (5 % each) exercise both paths of the contract (the estimate
    from update, and on the clock when a sample is lost)."""
    from mwomr_hil.experiment.config import load_experiment
    from mwomr_hil.experiment.manager import run_experiment_distributed
    from mwomr_hil.experiment.recorder import decode_channel
    from mwomr_hil.experiment.runner import run_trial_inprocess

    from nodes_support import robot_id

    p = tmp_path / "odo.yaml"
    p.write_text(trial_yaml(duration=3.0, seed=2, robot=robot_id("odo"),
                            sensors="{encoders: {dropout_prob: 0.05}, imu: {dropout_prob: 0.05}}"))
    exp = load_experiment(p)
    (res,), (path,) = run_experiment_distributed(exp, tmp_path / "run", progress_bar=False)
    assert res.faulted is None, res.faulted
    ref = run_trial_inprocess(exp.trials[0])
    assert "odometry" in ref.meta["feedback"]
    for name in ("t", "truth", "ref", "est", "u_cmd", "u", "s", "k_hat", "est_v"):
        np.testing.assert_array_equal(getattr(res, name), getattr(ref, name), err_msg=name)
    assert np.any(res.est != res.truth)
    est = decode_channel(path, "state/estimate")
    assert len(est) == 300 and all(e.estimator == "odometry" and e.covariance is None
                                   for e in est)
    # the twin published the EKF's sensor stream: 10 Hz scans, encoders with ticks (5 % lost)
    assert len(decode_channel(path, "sensors/lidar")) == 30
    enc_msgs = decode_channel(path, "sensors/encoders")
    assert 250 < len(enc_msgs) < 300 and all(e.ticks is not None for e in enc_msgs)


# ---------------------------------------------------------------------------- options
def test_bad_options_fail_at_load_each_at_its_line() -> None:
    text = trial_yaml(estimator="\n  type: odometry\n  heading: gyroscope\n  initial_pose: "
                      "[0, 1]\n  counts_per_rev: 0\n  headnig: wheels")
    with pytest.raises(ConfigError) as ei:
        parse_experiment(text, "x.yaml")
    start = text.index("estimator:")
    line = {k: text[:text.index(k + ":", start)].count("\n") + 1
            for k in ("heading", "initial_pose", "counts_per_rev", "headnig")}
    assert ei.value.errors == [
        f"x.yaml:{line['heading']}:12: estimator.heading: unknown value 'gyroscope' (did "
        f"you mean 'gyro'?); choose one of gyro, wheels",
        f"x.yaml:{line['initial_pose']}:17: estimator.initial_pose: expected [x, y, theta] (3 "
        f"finite numbers, m, m, rad) or null, got [0, 1]",
        f"x.yaml:{line['counts_per_rev']}:19: estimator.counts_per_rev: expected an integer "
        f">= 1 (counts per wheel revolution) or null, got 0",
        f"x.yaml:{line['headnig']}:3: estimator.headnig: unknown key (did you mean "
        f"'heading'?)"]


def test_sensor_faults_run_with_the_odometry_estimator() -> None:
    y = trial_yaml().replace("sensors: {}}", "sensors: {},\n  faults: [{type: "
                             "gyro_bias_step, bias: 0.01, start_s: 1}]}")
    (t,) = parse_experiment(y, "x.yaml").trials
    assert t.plant.faults and t.estimator == {"type": "odometry"}
    with pytest.raises(ConfigError, match="not with passthrough"):
        parse_experiment(y.replace("{type: odometry}", "{type: passthrough}"), "x.yaml")


def test_check_command_exits_2_with_the_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    text = trial_yaml(estimator="{type: odometry, heading: wheel}")
    bad.write_text(text)
    line = text[:text.index("estimator:")].count("\n") + 1
    col = text.splitlines()[line - 1].index("wheel}") + 1
    p = subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "check", str(bad)], cwd=REPO,
                       capture_output=True, text=True, timeout=300)  # guards a hang only
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert f"{bad}:{line}:{col}: estimator.heading: unknown value 'wheel' (did you mean " \
           f"'wheels'?); choose one of gyro, wheels" in p.stderr
    assert "Traceback" not in p.stderr
    bad.write_text(trial_yaml(estimator="{type: odometry, heading: wheels}"))
    p = subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "check", str(bad)], cwd=REPO,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, (p.stdout, p.stderr)
