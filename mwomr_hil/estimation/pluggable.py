"""The EKF behind the nodes' pluggable estimator interface (``estimator: {type: ekf}``).

:mod:`mwomr_hil.nodes.placeholder` defines the interface every estimator implements, which both
the estimator node and the in-process runner drive, in the same order, so that a lockstep run
over Zenoh and an in-process run give the same floats:

* ``reset()``; ``update(sample)`` once per sample, in arrival order; ``describe()``.
* ``end_of_step(t_ns)`` (this class adds it): called once every sample of control step
  ``t_ns`` is in -- by the in-process runner after the step's samples, by the estimator node
  when the twin's ``clock`` message for that step arrives -- and returns the estimate to
  publish for that step, unless ``update`` already returned it (then None). (An EKF cannot
  know from the samples alone when a step is complete: any of them may be dropped.)
* ``after_step()`` (this class adds it): called right after that -- by the in-process runner
  after ``end_of_step``, by the estimator node after the clock's work.

**When the estimate goes out.** A lidar fix is fused *after* the estimate of its step: a
scan's fix reaches the estimate of the next step (one control period of processing latency,
as on a robot whose scan matcher needs a few ms), and over Zenoh the fit (~0.2-0.3 ms) runs
while the controller and the twin compute instead of delaying the step's estimate. The
step's estimate then depends on its wheel encoder and IMU samples only, so ``update``
returns it as soon as both of the step's samples (same stamp) are in -- the nodes publish it
then, without waiting for the ``clock`` -- and ``end_of_step`` is the fallback when one was
lost. A scan that arrives after its step's estimate is fitted and fused on arrival; one that
arrives before (the estimate waits for a lost sample) waits for ``after_step``. Until the
first fix is in, the estimate always waits for ``end_of_step`` and scans are fitted on
arrival (the start pose is a guess: the first command should not be computed from it);
with the lidar off (``estimator.lidar.enabled: false``) no fix can come, and the estimate
leaves early from the first step. The same calls in the same order in both runners, so the
floats are the same.

Samples are recognised by their fields (duck typing, so this pure module needs nothing from
``nodes``): ``ranges`` -> a lidar scan (``LidarScan``), ``gyro_z`` -> IMU, ``omega`` (and an
optional ``ticks``) -> wheel encoders, ``pose`` -> an external pose sensor (fused only when
``estimator.pose_sensor`` says so; ignored and counted otherwise).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any, NamedTuple

import numpy as np

from ..model.params import PAPER, RobotParams
from ..plant.sensors import ImuConfig, LidarConfig
from .estimator import EkfEstimator, EstimatorConfig
from .steps import StepSamples

__all__ = ["EkfPluginEstimate", "EkfPlugin", "DEFAULT_ESTIMATOR", "estimator_type",
           "warm_kernels_for"]

#: what ``feedback: estimate`` runs when the trial's ``estimator`` has no ``type``: the
#: realistic pipeline (the twin's sensor models + this EKF), as on the paper's robot (lidar +
#: wheel encoders + MPU6050). ``passthrough`` (ideal sensors, pose sensor's pose) stays
#: available by name.
DEFAULT_ESTIMATOR = "ekf"


def warm_kernels_for(trials: Iterable[Any]) -> bool:
    """Compile (or load from numba's cache) the EKF's kernels in this process if any of
    ``trials`` (TrialSpecs) runs the EKF; True if so. Before starting processes that will
    need them (node processes, a pool of in-process workers): on a fresh install the
    compilation takes seconds, which each process would otherwise spend on its own (and a
    node in its start-up, against ``timeouts.startup_s``)."""
    if not any(estimator_type(getattr(t, "estimator", None)) == "ekf" for t in trials):
        return False
    from . import _kernels
    _kernels.warm_up()
    return True


def estimator_type(config: Mapping[str, Any] | None) -> str:
    """The estimator a trial's ``estimator`` mapping selects (``type``, default
    :data:`DEFAULT_ESTIMATOR`)."""
    return str(dict(config or {}).get("type", DEFAULT_ESTIMATOR))


class EkfPluginEstimate(NamedTuple):
    """Same fields as ``mwomr_hil.nodes.placeholder.Estimate``."""

    t_ns: int  # [ns] trial time of the step
    pose: np.ndarray  # (3,) [m, m, rad]
    velocity: np.ndarray  # (3,) [m/s, m/s, rad/s] global frame (Pdot)
    covariance: np.ndarray  # (3, 3) of (x, y, theta)


class EkfPlugin:
    """:class:`EkfEstimator` as a pluggable estimator.

    Parameters
    ----------
    robot : nominal geometry for Eq. (1)
    config : the trial's ``estimator`` mapping (``type: ekf`` plus EstimatorConfig keys)
    initial_pose : where the filter starts if ``config`` has no ``initial_pose``
    default_map : the twin's ``plant.sensors.map`` (the estimator's map unless it has its own)
    imu_rate_hz : the IMU's sample rate [Hz] (the gyro's default delay is half a period)
    scan_period_s : [s] the revolution a rotating scan's beams span (0: instantaneous), for
        the de-skew (``from_trial``: ``1 / rate_hz`` if ``plant.sensors.lidar.scan_time`` is
        ``rotating``)
    """

    name = "ekf"

    def __init__(self, robot: RobotParams = PAPER, config: Mapping[str, Any] | None = None,
                 initial_pose: Any = None, default_map: Mapping[str, Any] | None = None,
                 imu_rate_hz: float = 100.0, scan_period_s: float = 0.0) -> None:
        self.robot = robot
        self.config = dict(config or {})
        self.cfg = EstimatorConfig.from_config(self.config, default_map=default_map)
        pose0 = self.cfg.initial_pose if self.cfg.initial_pose is not None else initial_pose
        self.initial_pose = np.zeros(3) if pose0 is None else np.asarray(pose0, dtype=float)
        self.est = EkfEstimator(self.cfg, robot, imu_rate_hz=imu_rate_hz,
                                scan_period_s=scan_period_s)
        self.n_pose_sensor_ignored = 0
        self._scans: list[Any] = []  # scans waiting for after_step
        self._step_t: int | None = None  # stamp of the last end_of_step
        #: a lidar fix has been fused, or none can come (lidar off): the estimate may leave
        #: as soon as the step's encoder and IMU samples are in
        self._fixed = not self.cfg.lidar.enabled
        #: the samples an early estimate needs: 1 wheel encoders, 2 IMU (the enabled ones)
        self._need = (1 if self.cfg.odom.enabled else 0) | (2 if self.cfg.gyro.enabled else 0)
        self._steps = StepSamples(self._need)  # which of them are in, per stamp
        self.reset()

    @classmethod
    def from_trial(cls, trial: Any) -> "EkfPlugin":
        """From a TrialSpec: its ``estimator`` mapping, robot, the twin's map, and the
        reference start ``P_d(0)`` as the initial pose (where the user meant to put the
        robot; an off-path start is then something the lidar has to find)."""
        sensors = dict(getattr(trial.plant, "sensors", None) or {})
        imu = dict(sensors.get("imu") or {})
        lidar = dict(sensors.get("lidar") or {})
        period = 0.0  # the revolution a rotating scan's beams span (the de-skew's)
        if lidar.get("scan_time", LidarConfig().scan_time) == "rotating":
            period = 1.0 / float(lidar.get("rate_hz", LidarConfig().rate_hz))
        return cls(trial.robot, trial.estimator, trial.trajectory.sample(0.0).p,
                   sensors.get("map"), float(imu.get("rate_hz", ImuConfig().rate_hz)), period)

    def reset(self) -> None:
        self.est.reset(0, self.initial_pose)
        self.n_pose_sensor_ignored = 0
        self._scans = []
        self._step_t = None
        self._fixed = not self.cfg.lidar.enabled
        self._steps.clear()

    def update(self, sample: Any) -> EkfPluginEstimate | None:
        """Feed one sample; never raises on a bad one (counted in :meth:`health`). Returns
        the step's estimate once its encoder and IMU samples are both in (see the module
        docstring), else None."""
        e = self.est
        t = getattr(sample, "t_ns", None)
        bit = 0
        if hasattr(sample, "ranges"):
            if not self._fixed or (self._step_t is not None and isinstance(t, int)
                                   and t <= self._step_t):
                # no fix yet, or its step's estimate is out already: fit it now
                self._fixed = e.on_scan(t, sample) or self._fixed
            else:
                self._scans.append(sample)
        elif hasattr(sample, "gyro_z"):
            e.on_imu(t, sample.gyro_z, getattr(sample, "accel", None))
            bit = 2
        elif hasattr(sample, "omega"):
            ticks = getattr(sample, "ticks", None)
            if ticks is None:
                ticks = getattr(sample, "counts", None)
            e.on_encoders(t, ticks, sample.omega, getattr(sample, "counts_per_rev", None))
            bit = 1
        elif hasattr(sample, "pose"):
            self.n_pose_sensor_ignored += 1
        else:
            e.counters["unknown_sample"] += 1
        if bit & self._need and type(t) is int and self._fixed and \
                (self._step_t is None or t > self._step_t) and self._steps.add(t, bit):
            return self._estimate(t)
        return None

    def _estimate(self, t_ns: int) -> EkfPluginEstimate:
        pose, vel, cov = self.est.output(t_ns)
        self._step_t = t_ns
        return EkfPluginEstimate(t_ns, pose, vel, cov)

    def end_of_step(self, t_ns: int) -> EkfPluginEstimate | None:
        """The estimate for control step ``t_ns`` (all its samples are in); None if
        :meth:`update` returned it already."""
        t_ns = int(t_ns)
        if self._step_t is not None and t_ns <= self._step_t:
            return None
        return self._estimate(t_ns)

    def after_step(self) -> None:
        """Fit and fuse the scans of the steps whose estimate is out (see the module
        docstring); never raises on a bad scan (counted)."""
        if not self._scans:
            return
        keep = []
        for scan in self._scans:
            t = getattr(scan, "t_ns", None)
            if isinstance(t, int) and self._step_t is not None and t > self._step_t:
                keep.append(scan)  # a later step's
            else:
                self._fixed = self.est.on_scan(t, scan) or self._fixed
        self._scans = keep

    def health(self) -> dict[str, Any]:
        h = self.est.health()
        if self.n_pose_sensor_ignored:
            h["pose_sensor.ignored"] = self.n_pose_sensor_ignored
        return h

    def describe(self) -> dict[str, Any]:
        d = {"name": self.name, **self.cfg.describe(),
             "initial_pose": [float(v) for v in self.initial_pose]}
        d["health"] = {k: v for k, v in self.health().items()
                       if not isinstance(v, dict) and not (isinstance(v, float)
                                                           and math.isnan(v))}
        return d
