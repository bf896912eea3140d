"""Dead reckoning from the wheel encoders and the gyro (``estimator: {type: odometry}``), pure.

What a robot without a lidar knows: the pose integrated from the trial's start with the wheel
odometry of Eq. (1) (the body velocity from the four wheel speeds) and the heading from the
gyro's yaw rate (``heading: gyro``, the default) or from the wheels' (``heading: wheels``,
Eq. 1's third row). No lidar, no filter, no bias estimate: its error grows without bound,
which is what it is for (what the lidar buys, next to the EKF on the same sensor stream; issue
3's allowed placeholder estimator). It runs on the twin's sensor models (``ModelSensors``:
quantised encoders with cumulative counts, the MPU6050-like IMU), like the EKF.

YAML (the trial's ``estimator``; every key optional)::

    estimator:
      type: odometry
      heading: gyro           # or wheels
      initial_pose: null      # [x, y, theta] [m, m, rad]; null: the reference start P_d(0)
      counts_per_rev: null    # [counts/rev]; null: plant.sensors.encoders.counts_per_rev

**Integration.** The encoder sample of stamp ``t_e`` carries cumulative counts (``ticks``); the
count difference to the previous sample over ``t_e - t_c`` is the mean wheel speed of that
interval, Eq. (1) maps it to the body velocity ``v_b = [xdot_b, ydot_b, thetadot_b]``, and the
position advances by ``Theta(theta_mid) [xdot_b, ydot_b] (t_e - t_c)`` (Eqs. 2-3) with
``theta_mid`` the mean of the headings at both ends (the midpoint rule: for a constant twist
the chord is short by the factor ``sinc(dtheta / 2)`` ~ 1 - dtheta^2 / 24: 1e-5 relative
at 1.5 rad/s and 100 Hz). A sample without counts integrates its ``omega`` (the mean speed over
the sensor's own last period). The heading: ``gyro`` integrates each IMU sample's rate over
its sample period (the twin's gyro, like the MPU6050's low-pass filter, reads the mean rate
over that period); ``wheels`` integrates ``thetadot_b``.

**Missing and late samples.** A lost encoder sample: the last body velocity is held (the
estimate of the step extrapolates with it, counted ``encoders.held``); the next sample's count
difference spans the gap, so the integrated position is back on the wheels' true displacement
(no error accumulates from a dropout with counts). A lost IMU sample: the last rate is held
over the gap (``imu.held``), the next sample's rate covers its own period only. A sample not
newer than the last one of its sensor is dropped (``*.out_of_order``); a malformed one
(wrong length, not finite) too (``*.invalid``). Scans and pose-sensor samples are ignored
(counted). Nothing here raises on data.

**When the estimate goes out** (the contract of
:class:`~mwomr_hil.estimation.pluggable.EkfPlugin`, so that a lockstep run over Zenoh gives the
in-process floats): :meth:`OdometryEstimator.update` returns the estimate of a step as soon as
the samples it needs (the encoders, plus the IMU with ``heading: gyro``) of that stamp are
both in -- the estimator node publishes it then, without waiting for the ``clock`` --;
:meth:`~OdometryEstimator.end_of_step` (the twin's ``clock`` / the in-process runner after the
step's samples) returns it when one was lost, else None. The estimate's velocity is the
global ``Pdot`` (Eqs. 2-3 of the held body velocity; thetadot: the gyro's last reading, or the
wheels'); its covariance is None (unknown: dead reckoning has no measurement model to give
one).
"""

from __future__ import annotations

import math
import numbers
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from ..hints import did_you_mean
from ..model.params import PAPER, RobotParams
from ..plant.sensors import EncoderConfig, ImuConfig, SensorConfigError, _unknown_keys
from .steps import StepSamples

__all__ = ["HEADINGS", "OdometryConfig", "OdometryEstimate", "OdometryEstimator"]

#: where the heading comes from: the gyro's yaw rate or the wheels' (Eq. 1)
HEADINGS = ("gyro", "wheels")


@dataclass(frozen=True)
class OdometryConfig:
    heading: str = "gyro"
    initial_pose: tuple[float, float, float] | None = None  # [m, m, rad]; None: P_d(0)
    counts_per_rev: int | None = None  # [counts/rev]; None: the trial's encoder model's
    #: [rad/s] a wheel faster than this is a counter glitch: the sample is invalid (as the
    #: EKF's odom.max_wheel_speed; 1e308 rad/s made the pose NaN/inf for good)
    max_wheel_speed: float = 200.0

    KEYS = ("type", "heading", "initial_pose", "counts_per_rev", "max_wheel_speed")

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any] | None,
                    where: str = "estimator") -> "OdometryConfig":
        """Strict: every problem at once as ``estimator.key: what`` in a
        :class:`SensorConfigError` (the load adds the YAML line)."""
        m = dict(cfg or {})
        errs = _unknown_keys(m, cls.KEYS, where)
        heading = m.get("heading", cls.heading)
        if heading not in HEADINGS:
            hint = did_you_mean(heading, HEADINGS)
            errs.append(f"{where}.heading: unknown value {heading!r}{hint}; choose one of "
                        f"{', '.join(HEADINGS)}")
        pose = m.get("initial_pose")
        if pose is not None:
            ok = isinstance(pose, (list, tuple)) and len(pose) == 3 and all(
                isinstance(v, (int, float)) and not isinstance(v, bool)
                and math.isfinite(float(v)) for v in pose)
            if ok:
                pose = tuple(float(v) for v in pose)
            else:
                errs.append(f"{where}.initial_pose: expected [x, y, theta] (3 finite numbers, "
                            f"m, m, rad) or null, got {pose!r}")
        cpr = m.get("counts_per_rev")
        if cpr is not None and (isinstance(cpr, bool) or not isinstance(cpr, int) or cpr < 1):
            errs.append(f"{where}.counts_per_rev: expected an integer >= 1 (counts per wheel "
                        f"revolution) or null, got {cpr!r}")
        mws = m.get("max_wheel_speed", cls.max_wheel_speed)
        try:  # an int beyond a float's range overflows: not a number the check can use
            bad = isinstance(mws, bool) or not (math.isfinite(float(mws)) and mws > 0)
        except (TypeError, ValueError, OverflowError):
            bad = True
        if bad:
            errs.append(f"{where}.max_wheel_speed: expected a finite number > 0 [rad/s], got "
                        f"{mws!r}")
        if errs:
            raise SensorConfigError(errs)
        return cls(str(heading), pose, cpr, float(mws))



class OdometryEstimate(NamedTuple):
    """Same fields as ``mwomr_hil.nodes.placeholder.Estimate``."""

    t_ns: int  # [ns] trial time of the step
    pose: np.ndarray  # (3,) [m, m, rad]
    velocity: np.ndarray  # (3,) [m/s, m/s, rad/s] global frame (Pdot)
    covariance: None = None  # unknown


def _stamp(t: Any) -> int | None:
    """A sample's stamp as an int [ns] (Python or numpy integer), or None (not an integer:
    a float, a bool, None)."""
    if isinstance(t, bool) or not isinstance(t, numbers.Integral):
        return None
    return int(t)


class OdometryEstimator:
    """Dead reckoning (see the module docstring) behind the pluggable estimator interface
    (``reset``, ``update``, ``end_of_step``, ``describe``).

    Parameters
    ----------
    robot : the nominal geometry of Eq. (1) (R, L + W)
    config : the trial's ``estimator`` mapping (``type: odometry`` plus OdometryConfig keys)
    initial_pose : the start if ``config`` has no ``initial_pose`` (default: the origin)
    counts_per_rev : the encoders' counts per revolution if ``config`` does not say (1320)
    imu_rate_hz : the IMU's sample rate [Hz]: a gyro reading covers one period
    control_period_ns : the control period, when the sensors are read once per control step
        (the twin): an IMU faster than the control rate is then read once per step, its
        reading the mean over the step, and a slower one every whole number of steps
    """

    name = "odometry"

    def __init__(self, robot: RobotParams = PAPER, config: Mapping[str, Any] | None = None,
                 initial_pose: Any = None, counts_per_rev: int | None = None,
                 imu_rate_hz: float = ImuConfig().rate_hz,
                 control_period_ns: int | None = None) -> None:
        self.robot = robot
        self.config = dict(config or {})
        self.cfg = OdometryConfig.from_config(self.config)
        pose0 = self.cfg.initial_pose if self.cfg.initial_pose is not None else initial_pose
        self.initial_pose = (0.0, 0.0, 0.0) if pose0 is None else \
            tuple(float(v) for v in pose0)
        cpr = self.cfg.counts_per_rev or counts_per_rev or EncoderConfig().counts_per_rev
        self.counts_per_rev = int(cpr)
        self._q = 2.0 * math.pi / self.counts_per_rev  # [rad/count]
        period = max(int(round(1e9 / float(imu_rate_hz))), 1)
        if control_period_ns:  # read at control steps: the spacing of its readings
            period = -(-period // control_period_ns) * control_period_ns
        self._imu_period_ns = period
        #: [ns] a reading later than a period plus this has samples lost before it
        self._imu_slack_ns = (control_period_ns or period) // 2
        self._gyro = self.cfg.heading == "gyro"
        #: the samples an early estimate needs: 1 wheel encoders, 2 IMU (heading: gyro)
        self._steps = StepSamples(3 if self._gyro else 1)
        self.counters: Counter[str] = Counter()
        self.reset()

    @classmethod
    def from_trial(cls, trial: Any) -> "OdometryEstimator":
        """From a TrialSpec: its ``estimator`` mapping and robot, the reference start
        ``P_d(0)`` as the start pose (as the EKF's: where the user meant to put the robot; the
        twin's ``start_offset`` is then an error dead reckoning keeps), the encoder model's
        counts per revolution and the IMU's rate (``plant.sensors``)."""
        sensors = dict(getattr(trial.plant, "sensors", None) or {})
        enc = dict(sensors.get("encoders") or {})
        imu = dict(sensors.get("imu") or {})
        return cls(trial.robot, trial.estimator, trial.trajectory.sample(0.0).p,
                   int(enc.get("counts_per_rev", EncoderConfig().counts_per_rev)),
                   float(imu.get("rate_hz", ImuConfig().rate_hz)),
                   int(trial.control_period_ns))

    # ---------------------------------------------------------------- lifecycle
    def reset(self) -> None:
        x, y, th = self.initial_pose
        self._t_c = 0  # [ns] stamp of the integrated pose (the last encoder sample, the start)
        self._x_c, self._y_c, self._th_c = x, y, th
        self._vb = (0.0, 0.0, 0.0)  # body velocity held [m/s, m/s, rad/s] (Eq. 1)
        self._counts: list[float] | None = None  # cumulative counts at _t_c
        self._enc_t: int | None = None  # stamp of the last encoder sample taken
        self._pending: tuple[int, tuple[float, float, float]] | None = None  # not integrated
        # the gyro heading track: theta(t) = _th_g + _rate (t - _t_g) for t >= _t_g, linear
        # from the previous track point (_t_gp, _th_gp) before it
        self._t_g, self._th_g, self._rate = 0, th, 0.0
        self._t_gp, self._th_gp = 0, th
        self._imu_t: int | None = None
        self._step_t: int | None = None  # stamp of the last estimate out
        self._steps.clear()
        self.counters.clear()

    # ---------------------------------------------------------------- samples
    def update(self, sample: Any) -> OdometryEstimate | None:
        """Feed one sample (duck-typed like the EKF plug-in's: ``omega`` (+ ``ticks``) ->
        encoders, ``gyro_z`` -> IMU, ``ranges`` / ``pose`` -> ignored); never raises on a bad
        one. Returns the step's estimate once the samples it needs of that stamp are in."""
        t = getattr(sample, "t_ns", None)
        if hasattr(sample, "ranges"):
            self.counters["lidar.ignored"] += 1
            return None
        if hasattr(sample, "gyro_z"):
            bit = 2 if self._on_imu(t, sample.gyro_z) and self._gyro else 0
        elif hasattr(sample, "omega"):
            bit = 1 if self._on_encoders(t, sample.omega, getattr(sample, "ticks", None)) else 0
        elif hasattr(sample, "pose"):
            self.counters["pose_sensor.ignored"] += 1
            return None
        else:
            self.counters["unknown_sample"] += 1
            return None
        if bit and (self._step_t is None or t > self._step_t) and self._steps.add(t, bit):
            return self._estimate(t)
        return None

    def _bad(self, src: str, why: str) -> bool:
        self.counters[f"{src}.invalid"] += 1
        self.counters[f"{src}.invalid.{why}"] += 1
        return False

    def _four(self, values: Any, what: str) -> list[float] | bool:
        """An encoder sample's four finite numbers (counts or speeds), else False (counted
        ``encoders.invalid.type`` / ``.<what>``)."""
        try:
            v = [float(x) for x in values]
        except (TypeError, ValueError):
            return self._bad("encoders", "type")
        if len(v) != 4 or not all(map(math.isfinite, v)):
            return self._bad("encoders", what)
        return v

    def _on_encoders(self, t: Any, omega: Any, ticks: Any) -> bool:
        """Validate an encoder sample and keep its interval's body velocity for the
        integration (done at the estimate, once the heading at ``t`` is known)."""
        self.counters["encoders.received"] += 1
        t = _stamp(t)
        if t is None:
            return self._bad("encoders", "stamp")
        last = self._enc_t
        if (last is not None and t <= last) or t < self._t_c:
            self.counters["encoders.out_of_order"] += 1
            return False
        c = None if ticks is None else self._four(ticks, "ticks")
        w = self._four(omega, "omega") if c is not False else False
        if c is False or w is False:
            return False
        if self._pending is not None:  # two samples before an estimate: the first one first
            self._integrate()
        prev = self._counts
        if c is not None and prev is not None and t > self._t_c:
            f = self._q / ((t - self._t_c) * 1e-9)  # count difference -> mean speed [rad/s]
            w = [(c[i] - prev[i]) * f for i in range(4)]
        if max(map(abs, w)) > self.cfg.max_wheel_speed:  # a glitch: as a lost sample (the
            return self._bad("encoders", "implausible_speed")  # velocity held; the counts
            # of the next good sample catch up from the last good baseline)
        self._counts = c  # without counts: no baseline for the next sample
        self._enc_t = t
        r4 = self.robot.R / 4.0
        w1, w2, w3, w4 = w
        vb = (r4 * (-w1 + w2 - w3 + w4), r4 * (w1 + w2 + w3 + w4),  # Eq. (1)
              r4 * (w1 - w2 - w3 + w4) / self.robot.LW)
        self._pending = (t, vb)
        return True

    def _on_imu(self, t: Any, gyro_z: Any) -> bool:
        """Extend the heading track with a gyro reading (the mean rate over its period)."""
        self.counters["imu.received"] += 1
        t = _stamp(t)
        if t is None:
            return self._bad("imu", "stamp")
        try:
            g = float(gyro_z)
        except (TypeError, ValueError):
            return self._bad("imu", "type")
        if not math.isfinite(g):
            return self._bad("imu", "non_finite")
        if (self._imu_t is not None and t <= self._imu_t) or t < self._t_g:
            self.counters["imu.out_of_order"] += 1
            return False
        self._imu_t = t
        if not self._gyro:
            return True
        span = t - self._t_g
        th = self._th_g
        if span > self._imu_period_ns + self._imu_slack_ns:  # samples lost: the last rate
            # held over the gap
            th += self._rate * ((span - self._imu_period_ns) * 1e-9)
            span = self._imu_period_ns
        self._t_gp, self._th_gp = self._t_g, self._th_g
        self._t_g, self._th_g, self._rate = t, th + g * (span * 1e-9), g
        return True

    # ---------------------------------------------------------------- integration
    def _heading(self, t: int) -> float:
        """theta at ``t`` [rad]: the gyro track (linear between its points, the held rate
        after the last), or the wheels' yaw rate from the integrated pose."""
        if not self._gyro:
            return self._th_c + self._vb[2] * ((t - self._t_c) * 1e-9)
        if t >= self._t_g or self._t_g == self._t_gp:
            return self._th_g + self._rate * ((t - self._t_g) * 1e-9)
        a = max(t - self._t_gp, 0) / (self._t_g - self._t_gp)
        return self._th_gp + a * (self._th_g - self._th_gp)

    def _advance(self, t: int) -> tuple[float, float, float]:
        """The pose at ``t >= _t_c``: the held body velocity over ``[_t_c, t]``, rotated by
        the mean heading of both ends (Eqs. 2-3, the midpoint rule)."""
        dt = (t - self._t_c) * 1e-9
        th = self._heading(t)
        if dt == 0.0:
            return self._x_c, self._y_c, th
        vx, vy, _ = self._vb
        m = 0.5 * (self._th_c + th)
        c, s = math.cos(m), math.sin(m)
        return self._x_c + (c * vx - s * vy) * dt, self._y_c + (s * vx + c * vy) * dt, th

    def _integrate(self) -> None:
        """Integrate the waiting encoder interval: the pose moves to its stamp."""
        assert self._pending is not None
        t, self._vb = self._pending
        self._pending = None
        self._x_c, self._y_c, self._th_c = self._advance(t)
        self._t_c = t

    def _estimate(self, t_ns: int) -> OdometryEstimate:
        if self._pending is not None:
            self._integrate()
        if self._t_c < t_ns:
            self.counters["encoders.held"] += 1
        if self._gyro and (self._imu_t is None or self._imu_t < t_ns):
            self.counters["imu.held"] += 1
        x, y, th = self._advance(t_ns) if t_ns >= self._t_c else \
            (self._x_c, self._y_c, self._heading(t_ns))
        vx, vy, wz = self._vb
        c, s = math.cos(th), math.sin(th)
        self._step_t = t_ns
        return OdometryEstimate(t_ns, np.array([x, y, th]),
                                np.array([c * vx - s * vy, s * vx + c * vy,
                                          self._rate if self._gyro else wz]))

    def end_of_step(self, t_ns: int) -> OdometryEstimate | None:
        """The estimate for control step ``t_ns`` (all its samples are in); None if
        :meth:`update` returned it already."""
        t_ns = int(t_ns)
        if self._step_t is not None and t_ns <= self._step_t:
            return None
        return self._estimate(t_ns)

    # ---------------------------------------------------------------- report
    def health(self) -> dict[str, Any]:
        return dict(self.counters)

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "heading": self.cfg.heading,
                "counts_per_rev": self.counts_per_rev, "initial_pose": list(self.initial_pose),
                "health": self.health()}
