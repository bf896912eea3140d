"""Sensor and estimator sections of the trial YAML are checked when the file is loaded: every
bad key or value is a ConfigError line ``file:line:col: key.path: what`` (exit 2 for
``mwomr-hil check``/``run``)."""

from __future__ import annotations

from pathlib import Path

import pytest

from mwomr_hil.experiment.config import ConfigError, load_experiment

BASE = """\
name: cfg
trajectory: {type: lemniscate}
controllers: [csmc]
duration_s: 1
plant:
  type: twin
  sensors:
    lidar: {beams: 360, rate_hz: 10, rnage_sigma: 0.005}
    encoders: {counts_per_rev: -3}
estimator:
  type: ekf
  odom: {fuse: [vx_b, vz]}
"""


def test_bad_sensor_and_estimator_keys_fail_at_load(tmp_path: Path) -> None:
    p = tmp_path / "bad.yaml"
    p.write_text(BASE)
    with pytest.raises(ConfigError) as ei:
        load_experiment(p)
    msg = str(ei.value)
    assert "plant.sensors.lidar.rnage_sigma: unknown key (did you mean 'range_sigma'?)" in msg
    assert "plant.sensors.encoders.counts_per_rev: must be >= 1" in msg
    assert "estimator.odom.fuse: 'vz' is not one of" in msg
    assert all(line.startswith(str(p) + ":") for line in ei.value.errors)


def test_good_sections_load(tmp_path: Path) -> None:
    p = tmp_path / "good.yaml"
    p.write_text(BASE.replace("rnage_sigma", "range_sigma").replace("-3", "1320")
                 .replace(", vz]", "]"))
    exp = load_experiment(p)
    assert exp.trials[0].estimator["type"] == "ekf"
    assert exp.trials[0].plant.sensors["lidar"]["beams"] == 360


# ----------------------------------------------------------------------------- the default
MINIMAL = """\
name: default-estimator
trajectory: {type: lemniscate}
controllers: [csmc]
duration_s: 1
feedback: estimate
"""


def test_feedback_estimate_defaults_to_the_ekf_on_the_sensor_models(tmp_path: Path) -> None:
    """Issue 4: the controller runs on the estimate of the realistic pipeline unless the YAML
    names another estimator; ``passthrough`` (ideal sensors) stays available by name."""
    from mwomr_hil.estimation.pluggable import DEFAULT_ESTIMATOR, EkfPlugin
    from mwomr_hil.nodes.placeholder import (IdealSensors, ModelSensors, PassThroughEstimator,
                                             feedback_description, make_estimator,
                                             make_sensors)
    p = tmp_path / "d.yaml"
    p.write_text(MINIMAL)
    (t,) = load_experiment(p).trials
    assert DEFAULT_ESTIMATOR == "ekf" and t.estimator == {}
    assert isinstance(make_estimator(t.estimator, t.robot, trial=t), EkfPlugin)
    assert isinstance(make_sensors(t), ModelSensors)
    assert feedback_description(t) == "estimate (ekf estimator, models sensors)"
    p.write_text(MINIMAL + "estimator: {type: passthrough}\n")
    (t,) = load_experiment(p).trials
    assert isinstance(make_estimator(t.estimator, t.robot, trial=t), PassThroughEstimator)
    assert isinstance(make_sensors(t), IdealSensors)
    assert feedback_description(t) == "estimate (passthrough estimator, ideal sensors)"
    # a section without 'type' is the EKF's, and checked as such at load
    p.write_text(MINIMAL + "estimator: {accel_nois: 1.0}\n")
    with pytest.raises(ConfigError, match=r"estimator.accel_nois: unknown key \(did you mean "
                                          r"'accel_noise'\?\)"):
        load_experiment(p)


def test_shipped_experiments_name_their_estimator() -> None:
    """The paper's robot localises by lidar + wheel encoders + MPU6050: its cases say
    ``type: ekf``; the CI smoke runs on truth with the cheap pass-through."""
    root = Path(__file__).resolve().parents[1] / "experiments"
    for name in ("paper_lemniscate", "paper_circle_saturation", "paper_lemniscate_fixes",
                 "paper_circle_saturation_fixes"):
        exp = load_experiment(root / f"{name}.yaml")
        assert all(t.estimator == {"type": "ekf"} and t.feedback == "estimate"
                   for t in exp.trials), name
    smoke = load_experiment(root / "ci_smoke.yaml")
    assert all(t.estimator == {"type": "passthrough"} and t.feedback == "truth"
               for t in smoke.trials)


def test_optional_numbers_may_be_written_null() -> None:
    # the estimator module's docstring writes `delay_s: null`, `scan_period_s: null` (the
    # default: the trial's IMU / lidar); the loader refused None ("expected a number")
    from mwomr_hil.estimation.estimator import EstimatorConfig
    c = EstimatorConfig.from_config({"gyro": {"delay_s": None},
                                     "lidar": {"scan_period_s": None}})
    assert c.gyro.delay_s is None and c.lidar.scan_period_s is None
    d = EstimatorConfig.from_config({})  # the same as leaving them out
    assert (c.gyro, c.lidar) == (d.gyro, d.lidar)
