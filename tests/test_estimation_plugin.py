"""The EKF behind the nodes' pluggable interface (``estimator: {type: ekf}``): duck-typed
samples in, one estimate per control step out, the same floats as the direct front end
driven in the plug-in's order (the estimate as soon as the step's encoder and IMU samples are
in, the step's scan fitted after it; before the first fix, scan first)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from mwomr_hil.control import make_controller
from mwomr_hil.estimation.estimator import EkfEstimator, EstimatorConfig
from mwomr_hil.estimation.pluggable import EkfPlugin
from mwomr_hil.experiment.spec import ControllerSpec, PlantSpec, TrialSpec
from mwomr_hil.plant.sensors import SensorSuite
from mwomr_hil.plant.twin import Twin
from mwomr_hil.trajectory import make_trajectory


def trial() -> TrialSpec:
    traj = make_trajectory("lemniscate", heading={"amplitude": 0.3},
                           start_offset=[0.01, -0.01, 0.0])
    return TrialSpec(name="t", controller=ControllerSpec("bfanftsmc"), trajectory=traj,
                     plant=PlantSpec(seed=3), duration_s=3.0, estimator={"type": "ekf"})


def test_plugin_matches_direct_front_end_exactly() -> None:
    tr = trial()
    plugin = EkfPlugin.from_trial(tr)
    direct = EkfEstimator(EstimatorConfig.from_config(tr.estimator), tr.robot)
    direct.reset(0, tr.trajectory.sample(0.0).p)
    suite = SensorSuite.from_config({}, seed=3)
    twin = Twin(tr.robot, pose0=tr.trajectory.start_pose())
    ctrl = make_controller(tr.controller, tr.robot, 0.01)
    ctrl.reset()
    suite.reset(0)
    ts = tr.control_period_ns
    fixed = False
    n_early = 0
    for k in range(tr.n_steps):
        t = k * ts
        out = suite.observe(twin)
        # the samples as the nodes' placeholder types carry them (wheel speeds + ticks);
        # once a fix is in, the plug-in returns the estimate when the step's encoder and IMU
        # samples are both in, and fits the step's scan after it
        got = []
        if out.encoders is not None:
            e = out.encoders
            got.append(plugin.update(SimpleNamespace(t_ns=e.t_ns, omega=tuple(e.omega.tolist()),
                                                     ticks=tuple(int(c) for c in e.counts))))
            direct.on_encoders(e.t_ns, e.counts, e.omega)
        if out.imu is not None:
            got.append(plugin.update(SimpleNamespace(t_ns=out.imu.t_ns, gyro_z=out.imu.gyro_z,
                                                     accel=tuple(out.imu.accel.tolist()))))
            direct.on_imu(out.imu.t_ns, out.imu.gyro_z, out.imu.accel)
        b = direct.estimate(t) if fixed else None
        if out.lidar is not None:
            got.append(plugin.update(out.lidar))
            ok = direct.on_scan(out.lidar.t_ns, out.lidar)
            fixed = fixed or ok
        got.append(plugin.update(SimpleNamespace(t_ns=t, pose=(0.0, 0.0, 0.0))))  # ignored
        end = plugin.end_of_step(t)
        plugin.after_step()
        early = [g for g in got if g is not None]
        assert len(early) + (end is not None) == 1  # one estimate per step
        a = early[0] if early else end
        n_early += bool(early)
        if b is None:  # before the first fix: the estimate waits for end_of_step
            b = direct.estimate(t)
        assert a.t_ns == t
        np.testing.assert_array_equal(a.pose, b.pose)
        np.testing.assert_array_equal(a.velocity, b.velocity)
        np.testing.assert_array_equal(a.covariance, b.covariance[:3, :3])
        o = ctrl.step(t * 1e-9, a.pose, a.velocity, tr.trajectory.sample(t * 1e-9))
        twin.step(o.u, ts)
    assert n_early == tr.n_steps - 1  # all but step 0 (the first fix)
    h = plugin.health()
    assert h["pose.accepted"] == 30 and h["pose_sensor.ignored"] == tr.n_steps
    d = plugin.describe()
    assert d["name"] == "ekf" and d["initial_pose"] == list(tr.trajectory.sample(0.0).p)


def test_plugin_bad_samples_counted() -> None:
    p = EkfPlugin(initial_pose=(0.0, 0.0, 0.0))
    p.update(SimpleNamespace(t_ns=10, omega=(1.0, 2.0)))  # wrong length
    p.update(SimpleNamespace(t_ns=10, gyro_z=float("nan"), accel=(0.0, 0.0)))
    p.update(object())
    h = p.health()
    assert h["encoders.invalid.shape"] == 1 and h["imu.invalid.non_finite"] == 1
    assert h["unknown_sample"] == 1
    est = p.end_of_step(10_000_000)
    assert np.all(np.isfinite(est.pose)) and est.covariance.shape == (3, 3)


def test_lidar_off_estimate_leaves_early_from_the_first_step() -> None:
    """With ``lidar.enabled: false`` no fix can come, so the estimate does not wait for
    end_of_step (the twin's clock) in any step: update returns it once the step's encoder
    and IMU samples are in, with the floats of the direct front end's estimate then."""
    tr = trial()
    cfg = {"type": "ekf", "lidar": {"enabled": False}}
    plugin = EkfPlugin(tr.robot, cfg, tr.trajectory.sample(0.0).p)
    direct = EkfEstimator(EstimatorConfig.from_config(cfg), tr.robot)
    direct.reset(0, tr.trajectory.sample(0.0).p)
    suite = SensorSuite.from_config({}, seed=3)
    twin = Twin(tr.robot, pose0=tr.trajectory.start_pose())
    suite.reset(0)
    ts = tr.control_period_ns
    for k in range(100):
        t = k * ts
        out = suite.observe(twin)
        e = out.encoders
        got = [plugin.update(SimpleNamespace(t_ns=e.t_ns, omega=tuple(e.omega.tolist()),
                                             ticks=tuple(int(c) for c in e.counts))),
               plugin.update(SimpleNamespace(t_ns=out.imu.t_ns, gyro_z=out.imu.gyro_z,
                                             accel=tuple(out.imu.accel.tolist())))]
        direct.on_encoders(e.t_ns, e.counts, e.omega)
        direct.on_imu(out.imu.t_ns, out.imu.gyro_z, out.imu.accel)
        if out.lidar is not None:
            assert plugin.update(out.lidar) is None  # counted, not fitted
        assert got[0] is None and got[1] is not None, k  # early, at the IMU sample
        assert plugin.end_of_step(t) is None
        plugin.after_step()
        b = direct.estimate(t)
        np.testing.assert_array_equal(got[1].pose, b.pose)
        np.testing.assert_array_equal(got[1].covariance, b.covariance[:3, :3])
        twin.step(np.full(4, 1.0), ts)
    assert plugin.health()["lidar.received"] == 10 and "pose.accepted" not in plugin.health()
