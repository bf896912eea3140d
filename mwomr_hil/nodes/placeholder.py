"""Placeholder sensing and estimation (issue 3), pure: numpy only, no Zenoh, no msgspec.

The real sensor models and the EKF are the estimation issue's; this module is the seam they
plug into, and the one code path both runs share, so that the in-process runner and the
distributed run give the same floats:

* :class:`IdealSensors` -- noise-free wheel encoders (speeds), gyro/accelerometer and a pose
  sensor, read from the twin at the control step (``observe``). The twin node publishes exactly
  these samples; the in-process runner feeds them straight to the estimator.
* :class:`Estimator` -- the pluggable estimator interface (``reset``, ``update(sample)``),
  registered by name in :data:`ESTIMATORS` and chosen by ``estimator: {type: NAME}`` in the
  trial YAML.
* :class:`PassThroughEstimator` -- pose from the pose sensor, velocity from the encoders by
  Eq. (7), ``Pdot = (R/4) h(theta + pi/4) omega``. Not a filter: a stand-in.
* :class:`EstimatorFeedback` -- sensors + estimator as the in-process runner's feedback hook
  (``mwomr_hil.experiment.runner.Feedback``).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from ..model.kinematics import wheel_to_global
from ..model.params import PAPER, RobotParams
from ..estimation.odometry import OdometryEstimator
from ..estimation.pluggable import DEFAULT_ESTIMATOR, EkfPlugin, estimator_type
from ..plant.faults import SensorFaults, parse_faults
from ..plant.sensors import EncoderSample, LidarScan, SensorSuite


# ---------------------------------------------------------------------------------- samples
@dataclass(frozen=True)
class WheelSpeedSample:
    """Wheel encoder speeds at ``t_ns``."""

    t_ns: int  # [ns] trial time of the sample
    omega: tuple[float, float, float, float]  # [rad/s] wheels 1..4
    #: [counts] cumulative encoder counts, wheels 1..4, when the sensor has them (issue 4)
    ticks: tuple[int, int, int, int] | None = None


@dataclass(frozen=True)
class ImuSample:
    """Planar IMU at ``t_ns`` (body frame: x_b right, y_b forward)."""

    t_ns: int  # [ns]
    gyro_z: float  # [rad/s] thetadot
    accel: tuple[float, float]  # [m/s^2] along x_b, y_b


@dataclass(frozen=True)
class PoseSample:
    """A pose sensor reading (motion capture or a localiser's output) at ``t_ns``."""

    t_ns: int  # [ns]
    pose: tuple[float, float, float]  # [m, m, rad] x, y, theta (continuous)


#: issue 4: a lidar scan is a :class:`mwomr_hil.plant.sensors.LidarScan` sample
Sample = WheelSpeedSample | ImuSample | PoseSample | LidarScan


class IdealSensors:
    """Noise-free encoders, IMU and pose sensor: the twin's state, read at the control step.

    ``observe(twin)`` yields ``WheelSpeedSample``, ``PoseSample``, ``ImuSample`` stamped
    ``twin.t_ns`` (trial time), each computed when asked for (the twin node publishes each at
    once: the cheap samples the placeholder estimator needs go out before the IMU's Eq. 8).
    The accelerometer reads ``Theta(theta)^T Pddot`` (Eqs. 2-3, 8).
    """

    name = "ideal"

    def reset(self, twin: Any) -> None:
        pass

    def observe(self, twin: Any) -> Iterator[Sample]:
        t = int(twin.t_ns)
        x, y, th = twin.pose_tuple()
        yield WheelSpeedSample(t, twin.omega_tuple())
        yield PoseSample(t, (x, y, th))
        a = twin.accel  # Eq. (8), global frame
        c, s = math.cos(th), math.sin(th)
        accel_b = (c * float(a[0]) + s * float(a[1]), -s * float(a[0]) + c * float(a[1]))
        yield ImuSample(t, twin.velocity_tuple()[2], accel_b)


# -------------------------------------------------------------------------------- estimators
class Estimate(NamedTuple):
    """An estimator's output at ``t_ns``."""

    t_ns: int  # [ns] trial time (the stamp of the samples it came from)
    pose: np.ndarray  # (3,) [m, m, rad]
    velocity: np.ndarray  # (3,) [m/s, m/s, rad/s] global frame
    covariance: np.ndarray | None = None  # (3, 3) of (x, y, theta), None: unknown


class Estimator(ABC):
    """The estimator interface (the estimation issue's EKF implements it too).

    ``update`` takes one sample at a time, in arrival order, and returns an estimate when it has
    a new one to publish (None otherwise). The estimate's ``t_ns`` is the stamp the controller
    step will carry.
    """

    name: str = ""

    def __init__(self, robot: RobotParams = PAPER, config: Mapping[str, Any] | None = None) -> None:
        self.robot = robot
        self.config = dict(config or {})

    @abstractmethod
    def reset(self) -> None: ...

    @abstractmethod
    def update(self, sample: Sample) -> Estimate | None: ...

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, **self.config}

    def health(self) -> dict[str, Any]:
        """Counters of what it was given and what it dropped (``{source}.invalid.{why}``, ...):
        the estimator node publishes the integer ones in its status (``algo.<key>``)."""
        return {}


class PassThroughEstimator(Estimator):
    """Placeholder: the pose sensor's pose, the velocity from the wheel speeds by Eq. (7).

    An estimate is produced once both the pose and the wheel speeds of the same stamp are in
    (in either order, samples of several stamps may interleave), so the result does not depend
    on message arrival order.

    :meth:`health` counts what it was given and what it dropped: ``<kind>.received``,
    ``<kind>.duplicate`` (a second unmatched sample of one stamp: the earlier one is
    replaced), ``<kind>.unmatched_dropped`` (the oldest unmatched sample, past
    :attr:`PENDING`), with ``<kind>`` ``pose_sensor`` or ``encoders``; ``imu.ignored``,
    ``lidar.ignored``, ``unknown_sample`` for the samples it does not use.
    """

    #: unmatched samples kept per kind (the oldest are dropped)
    PENDING = 16

    name = "passthrough"

    def __init__(self, robot: RobotParams = PAPER, config: Mapping[str, Any] | None = None) -> None:
        super().__init__(robot, config)
        extra = sorted(set(self.config) - {"type"})
        if extra:
            raise ValueError(f"estimator passthrough takes no options; got {extra}")
        self.reset()

    def reset(self) -> None:
        self._poses: dict[int, PoseSample] = {}
        self._speeds: dict[int, WheelSpeedSample] = {}
        self.counters: Counter[str] = Counter()

    def update(self, sample: Sample) -> Estimate | None:
        if isinstance(sample, PoseSample):
            mine, other, kind = self._poses, self._speeds, "pose_sensor"
        elif isinstance(sample, WheelSpeedSample):
            mine, other, kind = self._speeds, self._poses, "encoders"
        else:
            self.counters["imu.ignored" if isinstance(sample, ImuSample) else "lidar.ignored"
                          if isinstance(sample, LidarScan) else "unknown_sample"] += 1
            return None
        self.counters[f"{kind}.received"] += 1
        match = other.pop(sample.t_ns, None)
        if match is None:
            if sample.t_ns in mine:
                self.counters[f"{kind}.duplicate"] += 1
            mine[sample.t_ns] = sample  # type: ignore[assignment]
            if len(mine) > self.PENDING:
                del mine[min(mine)]
                self.counters[f"{kind}.unmatched_dropped"] += 1
            return None
        p, w = (sample, match) if isinstance(sample, PoseSample) else (match, sample)
        assert isinstance(p, PoseSample) and isinstance(w, WheelSpeedSample)
        pose = np.array(p.pose, dtype=float)
        vel = wheel_to_global(np.array(w.omega, dtype=float), p.pose[2], self.robot)  # Eq. (7)
        return Estimate(p.t_ns, pose, vel)

    def health(self) -> dict[str, int]:
        """The counters of the class docstring (a key appears at its first count)."""
        return dict(self.counters)


class ModelSensors:
    """Issue 4: the twin's sensor models (:class:`mwomr_hil.plant.sensors.SensorSuite`, from
    ``plant.sensors`` and ``plant.seed``) as samples: quantised encoders (speeds + ticks),
    MPU6050-like IMU, lidar scans ray-cast against the room map. Any of them may be missing
    at a step (rates, dropouts), so an estimator learns that a step is complete from
    ``end_of_step`` (in-process) / the ``clock`` message (nodes), not from the samples."""

    name = "models"

    def __init__(self, trial: Any) -> None:
        self.suite = SensorSuite.from_config(dict(trial.plant.sensors or {}),
                                             seed=trial.plant.seed, robot=trial.robot)
        #: the trial's sensor faults (plant.faults: encoder_stuck, sensor_blackout, ...)
        self.faults = SensorFaults(parse_faults(getattr(trial.plant, "faults", ())))

    def reset(self, twin: Any) -> None:
        self.suite.reset(int(twin.t_ns))
        self.faults.reset()

    def observe(self, twin: Any) -> Iterator[Sample]:
        """The step's samples, each as its sensor produces it (encoders, IMU, lidar), through
        the trial's sensor faults."""
        faults = self.faults
        for s in self.suite.iter_observe(twin):
            if faults:
                s = faults.apply("encoders" if isinstance(s, EncoderSample) else "lidar"
                                 if isinstance(s, LidarScan) else "imu", s)
                if s is None:
                    continue
            if isinstance(s, EncoderSample):
                w = s.omega.tolist()
                c = s.counts.tolist()
                yield WheelSpeedSample(s.t_ns, (w[0], w[1], w[2], w[3]),
                                       (c[0], c[1], c[2], c[3]))
            elif isinstance(s, LidarScan):
                yield s
            else:
                a = s.accel.tolist()
                yield ImuSample(s.t_ns, s.gyro_z, (a[0], a[1]))


#: estimator registry: ``estimator: {type: NAME}`` in the trial YAML (default
#: ``DEFAULT_ESTIMATOR``, ``ekf``); ``ekf`` (issue 4) implements the same interface plus
#: ``from_trial`` and ``end_of_step``, and so does ``odometry`` (dead reckoning from the
#: encoders and the gyro, no lidar: mwomr_hil.estimation.odometry); ``passthrough`` is the
#: ideal-sensor stand-in
ESTIMATORS: dict[str, Any] = {"passthrough": PassThroughEstimator, "ekf": EkfPlugin,
                              "odometry": OdometryEstimator}

#: the estimators that read ideal sensors (the pose sensor's pose); every other one runs on
#: the twin's sensor models
IDEAL_SENSOR_ESTIMATORS = frozenset({"passthrough"})


def make_estimator(config: Mapping[str, Any] | None, robot: RobotParams = PAPER,
                   trial: Any = None) -> Estimator:
    """Build the estimator named by ``config['type']`` (default ``ekf``); with
    ``trial``, a class that has ``from_trial(trial)`` is built from it (the EKF takes its
    map and initial pose from the trial)."""
    cfg = dict(config or {})
    kind = estimator_type(cfg)
    try:
        cls = ESTIMATORS[kind]
    except KeyError:
        raise ValueError(f"estimator.type = {kind!r}: choose one of {sorted(ESTIMATORS)}") \
            from None
    if trial is not None and hasattr(cls, "from_trial"):
        return cls.from_trial(trial)
    return cls(robot, cfg)


def _sensors_name(trial: Any) -> str:
    return IdealSensors.name if estimator_type(trial.estimator) in IDEAL_SENSOR_ESTIMATORS \
        else ModelSensors.name


def make_sensors(trial: Any) -> IdealSensors | ModelSensors:
    """The twin's sensor model for a trial: the sensor models of issue 4 for every estimator
    but the pass-through (the EKF, the default ``estimator: {}`` or ``{type: ekf}``, and
    ``{type: odometry}``: the same encoders, IMU and scans), the ideal placeholder for
    ``estimator: {type: passthrough}``."""
    if _sensors_name(trial) == ModelSensors.name:
        return ModelSensors(trial)
    return IdealSensors()


def feedback_description(trial: Any) -> str:
    """What feeds the controller, as reports show it."""
    if trial.feedback == "truth":
        return "truth"
    kind = estimator_type(trial.estimator)
    return f"estimate ({kind} estimator, {_sensors_name(trial)} sensors)"


class EstimatorFeedback:
    """In-process feedback hook: the twin's sensors -> the estimator -> (pose, velocity).

    The same sensor model and estimator classes the twin and estimator nodes run, called in the
    same order, so the in-process and distributed runs agree exactly.
    """

    def __init__(self, trial: Any) -> None:
        self.sensors = make_sensors(trial)
        self.estimator = make_estimator(trial.estimator, trial.robot, trial=trial)
        self.name = feedback_description(trial)
        self._end = getattr(self.estimator, "end_of_step", None)
        self._after = getattr(self.estimator, "after_step", None)

    def reset(self, twin: Any) -> None:
        self.sensors.reset(twin)
        self.estimator.reset()

    def measure(self, twin: Any, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        est = None
        for sample in self.sensors.observe(twin):
            est = self.estimator.update(sample) or est
        if self._end is not None:  # the step's samples are all in (the nodes: its clock)
            est = self._end(t_ns) or est
        if self._after is not None:  # the nodes: right after publishing the estimate
            self._after()
        if est is None or est.t_ns != t_ns:
            raise RuntimeError(f"estimator {self.estimator.name!r} gave no estimate for "
                               f"t = {t_ns} ns")
        return est.pose, est.velocity
