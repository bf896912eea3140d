"""The EKF estimator: raw sensor samples in, pose/velocity/covariance out (pure).

This is the front end around :class:`~mwomr_hil.estimation.ekf.Ekf` and
:class:`~mwomr_hil.estimation.lidar_loc.LidarLocalizer`:

* encoder counts -> wheel speeds over the sample interval -> body velocity, Eq. (1), fused
  as an odometry measurement stamped at the *middle* of the interval (an interval-mean
  velocity is, to second order, the velocity at the midpoint; stamping it at the end would
  lag the pose by v dt / 2, 0.8 mm at 0.16 m/s and 100 Hz);
* gyro z -> omega + b_g, stamped ``delay_s`` before the sample (the twin's gyro, like the
  MPU6050's low-pass filter, averages over one sample period: its reading is the rate at the
  period's middle); the odometry and the gyro of the same period then share a stamp and are
  fused in **one** EKF update (:meth:`Ekf.update_odometry_gyro`): the front end holds the
  odometry of a sample until the gyro of the same stamp arrives (or anything else happens:
  an estimate, a scan, a sample of another stamp);
* a scan -> a pose fix by ICP against the known map, with the EKF's pose at the scan's stamp
  as the prior (which resolves the rectangle's half-turn ambiguity) -> a pose update.

Per-sensor configuration follows robot_localization: each sensor can be disabled, chooses
which components it fuses, gives its noise, and has its own Mahalanobis gate. YAML
(``estimator`` of the trial; every key optional)::

    estimator:
      type: ekf
      accel_noise: 1.0            # process noise, see EkfConfig
      angular_accel_noise: 2.0
      gyro_bias_walk: 1.0e-4
      initial_sigma: [0.02, 0.02, 0.02, 0.05, 0.05, 0.05, 0.005]
      history_s: 0.5              # late measurements within this are replayed
      reset_after_gated: 10
      odom:  {enabled: true, fuse: [vx_b, vy_b, omega], speed_sigma: 0.05,
              speed_sigma_rel: 0.02, counts_per_rev: 1320, gate_probability: 0.99999,
              consistency_gate: 6.0,   # wheel residual + gyro check (OdomFusion)
              isolate_stuck_wheel: true}
      gyro:  {enabled: true, sigma: 0.001, gate_probability: 0.99999,
              delay_s: null}      # null: half the IMU sample period (plant.sensors.imu)
      lidar: {enabled: true, fuse: [x, y, theta], sigma: [], gate_probability: 0.9999,
              beams: 0, deskew: true,
              scan_period_s: null,  # null: the trial's lidar (rotating: 1/rate_hz, else 0)
              scan_direction: ccw,  # beams' time order: ccw (index order), cw (RPLIDAR)
              localizer: {max_rms: 0.03, ...}}
      map:   {...}                # default: the twin's map (plant.sensors.map)

Invalid input never raises: it is dropped and counted in :attr:`EkfEstimator.counters`
(``encoders.invalid.shape``, ``lidar.invalid.wrong_length``, ``lidar.beams_nonfinite``,
``imu.out_of_order``...), next to the filter's own counters (``pose.gated``,
``odom.late_replayed``...).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, NamedTuple

import numpy as np

from ..model.kinematics import global_to_wheel
from ..model.params import PAPER, RobotParams
from ..plant.sensors import (RoomMap, SensorConfigError, _as_mapping, _dataclass_from,
                             _unknown_keys)
from .ekf import ODOM_ROWS, POSE_ROWS, Ekf, EkfConfig, Estimate, UpdateResult, _og_meas
from .lidar_loc import LidarLocalizer, LocalizerConfig, ScanFit

__all__ = ["OdomFusion", "GyroFusion", "LidarFusion", "EstimatorConfig", "EkfEstimator",
           "isolate_stuck_wheel", "three_wheel_odometry", "WHEEL_NULL", "WHEEL_YAW"]


def _check_fuse(fuse: tuple, allowed: Sequence[str], where: str) -> list[str]:
    e = []
    if not fuse:
        e.append(f"{where}.fuse: empty; list some of {list(allowed)} or set enabled: false")
    for f in fuse:
        if f not in allowed:
            e.append(f"{where}.fuse: {f!r} is not one of {list(allowed)}")
    if len(set(fuse)) != len(fuse):
        e.append(f"{where}.fuse: duplicate entries in {list(fuse)}")
    return e


def _check_p(p: float, where: str) -> list[str]:
    return [] if 0.0 < p <= 1.0 else [f"{where}.gate_probability: must be in (0, 1] "
                                      "(1: no gate)"]


#: the redundant wheel combination: ``n . w = 0`` for every body velocity (the null space of
#: Eq. 1, spec Eq. 6), and the yaw-rate row of Eq. (1) without its factor (R/4)/(L+W)
WHEEL_NULL = (1.0, 1.0, -1.0, -1.0)
WHEEL_YAW = (1.0, -1.0, -1.0, 1.0)


def three_wheel_odometry(w: Sequence[float], var: Sequence[float], k: int,
                         robot: RobotParams = PAPER) -> tuple[list[float], list[list[float]]]:
    """Body velocity ``[xdot_b, ydot_b, thetadot]`` (Eq. 1) from the wheels other than ``k``
    (0-based) and its covariance, from wheel speeds ``w`` [rad/s] with variances ``var``.

    Wheel k's speed is the one the other three imply through ``n . w = 0``
    (:data:`WHEEL_NULL`): ``w_k' = w_k - (n . w) / n_k``, the others unchanged; so
    ``z = J T w`` with ``J`` the matrix of Eq. (1) and ``T = I - e_k n^T / n_k``, whose column
    k is zero (wheel k's reading drops out), and ``R = G diag(var) G^T`` with ``G = J T``, the
    same per-wheel noise model as the four-wheel odometry. This is the 3x3 solve of the three
    wheels' inverse kinematics (``w' `` is the one speed vector without a null-space part that
    agrees with them; any three rows of the inverse kinematics are independent because every
    ``n_j`` is nonzero)."""
    r4 = robot.R / 4.0
    t4 = r4 / robot.LW
    J = ((-r4, r4, -r4, r4), (r4, r4, r4, r4),
         (t4 * WHEEL_YAW[0], t4 * WHEEL_YAW[1], t4 * WHEEL_YAW[2], t4 * WHEEL_YAW[3]))
    n, nk = WHEEL_NULL, WHEEL_NULL[k]
    G = [[0.0 if j == k else row[j] - row[k] * n[j] / nk for j in range(4)] for row in J]
    z = [sum(g[j] * w[j] for j in range(4)) for g in G]
    R = [[sum(G[a][j] * G[b][j] * var[j] for j in range(4)) for b in range(3)] for a in range(3)]
    return z, R


def isolate_stuck_wheel(w: Sequence[float], var: Sequence[float], rate: float,
                        var_rate: float, gate: float, robot: RobotParams = PAPER, *,
                        expected: Sequence[float]
                        ) -> tuple[int, list[float], list[list[float]]] | None:
    """Which wheel of a sample judged faulty (both residuals beyond the gate, see
    OdomFusion.consistency_gate) is a stuck encoder, and the odometry of the other three:
    ``(k, z, R)`` (k 0-based), or None when the evidence does not name one wheel.

    ``w``/``var``: the four wheel speeds [rad/s] and their variances; ``rate``/``var_rate``:
    the gyro's yaw rate minus the bias estimate and its variance; ``gate`` [sigma];
    ``expected``: the wheel speeds the filter's velocity implies (Eq. 16 of its prior).

    **What the two residuals can tell.** Let the measured speeds be ``m = w + f e_k``, a
    fault f on wheel k alone (e_k the unit vector; true speeds w). With
    ``n = [1, 1, -1, -1]`` (``n . w = 0`` for every body velocity: Eq. 1's null space, spec
    Eq. 6) and ``t = [1, -1, -1, 1]`` (the yaw-rate row of Eq. 1, ``thetadot = c t . w``,
    ``c = (R/4)/(L+W)``; the twin's ``(w1 + w4) - (w2 + w3)``, whose body follows Eq. 7),
    the residuals are linear in f::

        r = n . m            = n_k f      (the wheel residual)
        d = c t . m - rate   = c t_k f    (odometry yaw rate - gyro)

    so ``(sign r, sign d) = sign(f) (n_k, t_k)``: (+, +) for wheel 1, (+, -) wheel 2,
    (-, -) wheel 3, (-, +) wheel 4 when f > 0, the opposite when f < 0. The patterns differ,
    but the fault's sign is not known, and wheel 3's pattern is minus wheel 1's
    (``n_3 = -n_1``, ``t_3 = -t_1``), wheel 4's minus wheel 2's: a fault +f on wheel 1 and -f
    on wheel 3 give the same r and d. **The sign pattern names a diagonal pair, not a
    wheel**: {1, 3} when ``d = +c r`` (r and d of one sign), {2, 4} when ``d = -c r``. No
    test on r and d can do better: the two hypotheses differ by the speeds ``f (e_1 + e_3)``,
    which lie in the range of the inverse kinematics (``n . (e_1 + e_3) = 0``): by Eq. 1 a
    diagonal translation ``(R/4) (-2, 2, 0) f`` at zero yaw rate, which neither the null
    space nor the gyro sees (likewise ``e_2 + e_4``: ``(R/4) (2, 2, 0) f``).

    **The third piece of evidence.** A stuck encoder reads no counts: speed exactly 0. Of the
    named pair, the wheel that reads 0 while its partner does not is the candidate. The
    other hypothesis -- the zero-reading wheel really at rest (a diagonal move, a turn about
    a wheel) and its partner's encoder reading wrong counts -- gives the same four readings
    and the same residuals, so the readings alone cannot reject it: the filter's prior
    decides, the candidate must be clearly turning by the filter's velocity, and at the speed
    the other three imply. The decision, which wants every piece clear, else None (the
    sample is dropped as before):

    1. for each wheel k, the three-wheel odometry without it (:func:`three_wheel_odometry`)
       and its yaw rate against the gyro, ``d_k = d - c (t_k / n_k) r`` (the same for both
       wheels of a pair: ``t_k / n_k`` is +1 for wheels 1 and 3, -1 for 2 and 4), within
       ``gate`` sigmas (its variance from the three-wheel R plus ``var_rate``): the fault
       fits that wheel within the noise;
    2. the wheels that fit are of one pair (a fault on two wheels, or a residual pair too
       small to tell, fits neither or both);
    3. exactly one wheel of that pair reads 0, and it fits;
    4. the filter expects that wheel to turn, ``|expected_k| > gate sigma_k``, and at the
       speed the other three imply, ``|w_k' - expected_k| <= gate sigma'`` (``sigma'^2``: the
       other three wheels' variances plus wheel k's), where ``w_k' = w_k - (n . w) / n_k``.
    """
    fits = []
    for k in range(4):
        z, R = three_wheel_odometry(w, var, k, robot)
        dk = z[2] - rate
        if dk * dk <= gate * gate * (R[2][2] + var_rate):
            fits.append((k, z, R))
    pairs = {k % 2 for k, _, _ in fits}  # 0-based: wheels 1, 3 -> 0; wheels 2, 4 -> 1
    if len(pairs) != 1:
        return None
    p = pairs.pop()
    zero = [k for k in (p, p + 2) if w[k] == 0.0]
    if len(zero) != 1:
        return None
    k0 = zero[0]
    e = float(expected[k0])
    if e * e <= gate * gate * var[k0]:
        return None  # the filter has the wheel (nearly) at rest: a wheel at rest reads 0
    r = w[0] + w[1] - w[2] - w[3]
    wk = w[k0] - r / WHEEL_NULL[k0]
    if (wk - e) ** 2 > gate * gate * sum(var):
        return None  # the others say another speed than the filter does
    for k, z, R in fits:
        if k == k0:
            return k, z, R
    return None


@dataclass(frozen=True)
class OdomFusion:
    enabled: bool = True
    fuse: tuple = ODOM_ROWS  # of vx_b, vy_b, omega (body frame, Eq. 1)
    speed_sigma: float = 0.05  # [rad/s] per-wheel speed noise (slip, vibration), one sigma
    speed_sigma_rel: float = 0.02  # [-] plus this fraction of the wheel speed
    counts_per_rev: int = 1320  # [counts/rev] if the message does not say
    max_wheel_speed: float = 200.0  # [rad/s] faster = a counter glitch: invalid
    gate_probability: float = 0.99999  # [-] chi-square gate; 1: none
    #: [sigma] wheel-consistency gate: four wheels measure three body velocities, so
    #: ``r = w1 + w2 - w3 - w4`` (orthogonal to the three rows of Eq. 1) should be noise. A
    #: sample with ``|r| > consistency_gate * sigma_r`` (sigma_r from the same per-wheel
    #: variances as R) is *suspect*: a wheel slips or an encoder failed, or (in the twin,
    #: whose wheels are independent states) the wheels fight without any sensor fault. The
    #: gyro decides: the suspect odometry is faulty (``encoders.inconsistent``) only when its
    #: yaw rate also disagrees with the gyro's (minus the bias estimate) by more than the same
    #: number of sigmas; without a gyro sample of its period, on the wheel residual alone. A
    #: faulty sample is fused from three wheels if one stuck wheel is named
    #: (``isolate_stuck_wheel``), else dropped (the gyro fused alone). A stuck or slipping
    #: wheel moves both residuals, wheels that merely fight move only r. 0: off
    consistency_gate: float = 6.0
    #: a sample the gate judges faulty is fused from the other three wheels instead of being
    #: dropped when the evidence names one stuck wheel (:func:`isolate_stuck_wheel`: the
    #: residuals name a diagonal pair, the wheel of it that reads no counts is the stuck one;
    #: counted ``encoders.isolated.wheelK``); false: always drop
    isolate_stuck_wheel: bool = True
    #: "midpoint" (stamp the interval-mean velocity at the interval's middle) or "end"
    stamp: str = "midpoint"

    def validate(self, where: str) -> list[str]:
        e = _check_fuse(tuple(str(f) for f in self.fuse), ODOM_ROWS, where)
        for k in ("speed_sigma", "speed_sigma_rel", "max_wheel_speed", "consistency_gate"):
            if not (math.isfinite(getattr(self, k)) and getattr(self, k) >= 0):
                e.append(f"{where}.{k}: must be a finite number >= 0")
        if self.counts_per_rev < 1:
            e.append(f"{where}.counts_per_rev: must be >= 1")
        if self.stamp not in ("midpoint", "end"):
            e.append(f"{where}.stamp: {self.stamp!r}: choose 'midpoint' or 'end'")
        return e + _check_p(self.gate_probability, where)


@dataclass(frozen=True)
class GyroFusion:
    enabled: bool = True
    #: [rad/s] one sigma per sample: the MPU6050's 0.005 deg/s/sqrt(Hz) over 50 Hz is
    #: 6.2e-4 rad/s, plus its 1-LSB quantisation (1.3e-4 rad/s), rounded up
    sigma: float = 0.001
    gate_probability: float = 0.99999
    #: [s] the sample is fused as the rate at (stamp - delay_s). None: half the IMU's sample
    #: period (the twin's gyro averages over one period; the MPU6050's DLPF_CFG = 3, 42 Hz,
    #: delays by 4.8 ms: register map rev. 4.2, sec. 4.6)
    delay_s: float | None = None

    def validate(self, where: str) -> list[str]:
        e = [] if (math.isfinite(self.sigma) and self.sigma > 0) else \
            [f"{where}.sigma: must be a finite number > 0 [rad/s]"]
        if self.delay_s is not None and not (math.isfinite(self.delay_s)
                                             and 0.0 <= self.delay_s < 1.0):
            e.append(f"{where}.delay_s: must be null or a number of seconds in [0, 1)")
        return e + _check_p(self.gate_probability, where)


#: ``LidarFusion.scan_direction``
SCAN_DIRECTIONS = ("ccw", "cw")


@dataclass(frozen=True)
class LidarFusion:
    enabled: bool = True
    fuse: tuple = POSE_ROWS  # of x, y, theta
    #: [] (use the fit's covariance) or three sigmas [m, m, rad]
    sigma: tuple = ()
    gate_probability: float = 0.9999
    #: expected beams per scan; 0: the first accepted scan's length. A scan of another length
    #: is invalid (counted ``lidar.invalid.wrong_length``)
    beams: int = 0
    #: [m] beams outside [range_min, range_max] are invalid (also the scan's own limits apply;
    #: a LaserScan message carries none)
    range_min: float = 0.15
    range_max: float = 12.0
    #: de-skew a rotating scan (beam i of B taken (B-1-i)/B * scan_period_s before the
    #: stamp, the last beam's time) into the stamp's body frame with the filter's mean
    #: velocity over the revolution, constant velocity and yaw rate (see
    #: :meth:`EkfEstimator.on_scan`). Nothing changes for an instantaneous scan (period 0)
    deskew: bool = True
    #: [s] time of one revolution; None: the trial's lidar, ``1 / rate_hz`` when
    #: ``plant.sensors.lidar.scan_time`` is ``rotating``, 0 (instantaneous) otherwise
    scan_period_s: float | None = None
    #: the beams' time order over a revolution, which starts at beam 0 and ends at the stamp:
    #: ``ccw`` in index order (counter-clockwise bearings; the twin's ``scan_time:
    #: rotating``), ``cw`` beams 0, B-1, ..., 1 (a clockwise device as the RPLIDAR, whose
    #: driver stamps a revolution with its last node)
    scan_direction: str = "ccw"

    def validate(self, where: str) -> list[str]:
        e = _check_fuse(tuple(str(f) for f in self.fuse), POSE_ROWS, where)
        if self.scan_direction not in SCAN_DIRECTIONS:
            e.append(f"{where}.scan_direction: {self.scan_direction!r}: choose 'ccw' (beams "
                     "taken in index order, the twin's rotating lidar) or 'cw' (beams 0, "
                     "B-1, ..., 1: a clockwise device such as the RPLIDAR)")
        if self.scan_period_s is not None and not (math.isfinite(self.scan_period_s)
                                                   and 0.0 <= self.scan_period_s < 10.0):
            e.append(f"{where}.scan_period_s: must be null (the trial's lidar) or a number of "
                     "seconds in [0, 10) (0: instantaneous scans)")
        if not (0 <= self.range_min < self.range_max):
            e.append(f"{where}.range_min/range_max: need 0 <= range_min < range_max [m]")
        if self.sigma and (len(self.sigma) != 3 or any(s <= 0 for s in self.sigma)):
            e.append(f"{where}.sigma: expected [] or three sigmas > 0 [m, m, rad]")
        if self.beams < 0:
            e.append(f"{where}.beams: must be >= 0")
        return e + _check_p(self.gate_probability, where)


@dataclass(frozen=True)
class EstimatorConfig:
    ekf: EkfConfig = field(default_factory=EkfConfig)
    odom: OdomFusion = field(default_factory=OdomFusion)
    gyro: GyroFusion = field(default_factory=GyroFusion)
    lidar: LidarFusion = field(default_factory=LidarFusion)
    localizer: LocalizerConfig = field(default_factory=LocalizerConfig)
    room: RoomMap | None = None  # None: the caller supplies the twin's map
    #: [x m, y m, theta rad] where the filter starts; None: the caller's (the trajectory's
    #: reference start P_d(0) in a trial)
    initial_pose: tuple | None = None

    TYPES = ("ekf",)

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any] | None, where: str = "estimator",
                    default_map: Mapping[str, Any] | None = None) -> "EstimatorConfig":
        """Parse the ``estimator`` mapping (see the module docstring); raises
        :class:`SensorConfigError` listing every problem. ``default_map`` is the twin's
        ``plant.sensors.map``, used when the estimator has no ``map`` of its own."""
        errs: list[str] = []
        m = dict(_as_mapping(cfg, where, errs))
        kind = m.pop("type", "ekf")
        if kind not in cls.TYPES:
            errs.append(f"{where}.type: {kind!r} is not one of {list(cls.TYPES)}")
        ekf_keys = [f for f in EkfConfig.__dataclass_fields__]
        sections = ("odom", "gyro", "lidar", "map", "initial_pose")
        errs.extend(_unknown_keys(m, [*ekf_keys, *sections], where))
        ekf = _dataclass_from(EkfConfig, {k: v for k, v in m.items() if k in ekf_keys}, where,
                              errs)
        odom = _dataclass_from(OdomFusion, m.get("odom"), f"{where}.odom", errs)
        gyro = _dataclass_from(GyroFusion, m.get("gyro"), f"{where}.gyro", errs)
        lraw = dict(_as_mapping(m.get("lidar"), f"{where}.lidar", errs))
        loc = LocalizerConfig()
        if "localizer" in lraw:
            loc = _dataclass_from(LocalizerConfig, lraw.pop("localizer"),
                                  f"{where}.lidar.localizer", errs)
        lidar = _dataclass_from(LidarFusion, lraw, f"{where}.lidar", errs)
        init = m.get("initial_pose")
        if init is not None:
            if not (isinstance(init, (list, tuple)) and len(init) == 3 and all(
                    isinstance(v, (int, float)) and not isinstance(v, bool)
                    and math.isfinite(v) for v in init)):
                errs.append(f"{where}.initial_pose: expected [x m, y m, theta rad], got {init!r}")
                init = None
            else:
                init = tuple(float(v) for v in init)
        room = None
        map_cfg = m.get("map", default_map)
        try:
            room = RoomMap.from_config(map_cfg, f"{where}.map" if "map" in m else
                                       "plant.sensors.map")
        except SensorConfigError as exc:
            errs.extend(exc.errors)
        if errs:
            raise SensorConfigError(errs)
        return cls(ekf, odom, gyro, lidar, loc, room, init)

    def describe(self) -> dict[str, Any]:
        d = {"type": "ekf", **asdict(self.ekf), "odom": asdict(self.odom),
             "gyro": asdict(self.gyro), "lidar": {**asdict(self.lidar),
                                                  "localizer": asdict(self.localizer)}}
        if self.room is not None:
            d["map"] = self.room.to_config()
        return d


class _ScanView(NamedTuple):
    """A validated scan with the effective range limits (the localiser's ScanLike)."""

    ranges: np.ndarray
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    mount_yaw: float
    mount_xy: tuple[float, float]


class EkfEstimator:
    """EKF fusing wheel odometry, the gyro and lidar fixes (see the module docstring).

    Parameters
    ----------
    config : the parsed ``estimator`` section
    robot : nominal geometry (R, L, W) for Eq. (1)
    room : the known map (default ``config.room``, else the default room)
    imu_rate_hz : the IMU's sample rate [Hz], for the default gyro delay (half a period)
    scan_period_s : the lidar's revolution time [s] when its beams are taken over the
        revolution (``plant.sensors.lidar.scan_time: rotating``), 0 for instantaneous scans;
        ``estimator.lidar.scan_period_s`` overrides it
    """

    name = "ekf"

    def __init__(self, config: EstimatorConfig | None = None, robot: RobotParams = PAPER,
                 room: RoomMap | None = None, imu_rate_hz: float = 100.0,
                 scan_period_s: float = 0.0) -> None:
        self.cfg = config if config is not None else EstimatorConfig()
        self.robot = robot
        self.room = room if room is not None else (
            self.cfg.room if self.cfg.room is not None else RoomMap.from_config(None))
        self.ekf = Ekf(self.cfg.ekf)
        self.localizer = LidarLocalizer(self.room, self.cfg.localizer)
        self.counters: Counter[str] = Counter()
        self.last_fit: ScanFit | None = None
        self._enc_prev: tuple[int, np.ndarray] | None = None
        self._enc_last_t: int | None = None
        self._imu_last_t: int | None = None
        self._scan_last_t: int | None = None
        self._fix_last_t: int | None = None  # stamp of the last lidar fix fused [ns]
        self._beams = self.cfg.lidar.beams
        self._odom_rows = tuple(ODOM_ROWS.index(f) for f in self.cfg.odom.fuse)
        self._gyro_R = np.array([[self.cfg.gyro.sigma ** 2]])
        self._gyro_var = self.cfg.gyro.sigma ** 2
        self._r4, self._lw = robot.R / 4.0, robot.LW  # Eq. (1)'s R/4 and L + W
        d = self.cfg.gyro.delay_s
        self.gyro_delay_ns = int(round((0.5 / imu_rate_hz if d is None else d) * 1e9))
        #: a measurement waiting for its partner of the same stamp (odometry <-> gyro)
        self._pending: tuple[str, int, Any, Any] | None = None
        self._t0 = 0  # [ns] the filter's start
        #: suspect odometry awaiting the gyro check: stamp -> (yaw rate, its variance)
        self._suspects: dict[int, tuple[float, float]] = {}
        #: the latest gyro measurement (stamp, rate, variance), for the check of a suspect
        #: odometry sample whose stamp no gyro sample shares (other rates, host stamps)
        self._last_gyro: tuple[int, float, float] | None = None
        #: [ns] how far apart a gyro sample may be to check an odometry sample: one IMU
        #: period (the gyro is the period's mean rate)
        self._gyro_tol_ns = max(2 * self.gyro_delay_ns, 1)
        sp = self.cfg.lidar.scan_period_s
        #: [s] the revolution a scan's beams span, 0: instantaneous or no de-skew
        self.scan_period_s = float(scan_period_s if sp is None else sp) \
            if self.cfg.lidar.deskew else 0.0
        #: the de-skew's beam time order: +1 ccw (index order), -1 cw (0, B-1, ..., 1)
        self._scan_dir = -1.0 if self.cfg.lidar.scan_direction == "cw" else 1.0

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any] | None, robot: RobotParams = PAPER,
                    default_map: Mapping[str, Any] | None = None) -> "EkfEstimator":
        return cls(EstimatorConfig.from_config(cfg, default_map=default_map), robot)

    # ---------------------------------------------------------------- lifecycle
    def reset(self, t0_ns: int, pose0: Sequence[float],
              velocity0: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        """Start the filter at ``pose0`` [m, m, rad] with ``config.ekf.initial_sigma``."""
        self.ekf = Ekf(self.cfg.ekf)
        self.ekf.initialise(int(t0_ns), pose0, velocity0)
        self._t0 = int(t0_ns)
        self.counters.clear()
        self._enc_prev = None
        self._enc_last_t = self._imu_last_t = self._scan_last_t = self._fix_last_t = None
        self._beams = self.cfg.lidar.beams
        self.last_fit = None
        self._odom_rows = tuple(ODOM_ROWS.index(f) for f in self.cfg.odom.fuse)
        self._gyro_R = np.array([[self.cfg.gyro.sigma ** 2]])
        self._pending = None
        self._suspects = {}
        self._last_gyro = None

    def _bad(self, src: str, why: str) -> bool:
        self.counters[f"{src}.invalid"] += 1
        self.counters[f"{src}.invalid.{why}"] += 1
        return False

    # ---------------------------------------------------------------- encoders
    def on_encoders(self, t_ns: int, counts: Sequence[int] | None = None,
                    omega: Sequence[float] | None = None,
                    counts_per_rev: int | None = None) -> bool:
        """Wheel encoder sample: cumulative ``counts`` (preferred) and/or ``omega``
        [rad/s], wheels 1..4. Returns True if it was fused."""
        src = "encoders"
        self.counters["encoders.received"] += 1
        if not self.cfg.odom.enabled:
            return False
        try:
            t_ns = int(t_ns)
        except (TypeError, ValueError, OverflowError):
            return self._bad(src, "stamp")
        if self._enc_last_t is not None and t_ns <= self._enc_last_t:
            self.counters[f"{src}.out_of_order"] += 1
            return False
        cfg = self.cfg.odom
        cpr = counts_per_rev if counts_per_rev else cfg.counts_per_rev
        isf = math.isfinite
        if counts is not None:
            try:
                c = list(map(float, counts))
            except (TypeError, ValueError):
                return self._bad(src, "type")
            if len(c) != 4:
                return self._bad(src, "shape")
            if not all(map(isf, c)):
                return self._bad(src, "non_finite")
            if not isinstance(cpr, (int, np.integer)) or cpr < 1:
                return self._bad(src, "counts_per_rev")
            self._enc_last_t = t_ns
            prev = self._enc_prev
            self._enc_prev = (t_ns, c)
            if prev is None:
                return False  # the first sample only sets the baseline
            dt = (t_ns - prev[0]) * 1e-9
            q = 2.0 * math.pi / cpr  # [rad/count]
            (p1, p2, p3, p4), (c1, c2, c3, c4) = prev[1], c
            speed = [(c1 - p1) * q / dt, (c2 - p2) * q / dt, (c3 - p3) * q / dt,
                     (c4 - p4) * q / dt]  # [rad/s] interval mean
            quant_var = (q / dt) ** 2 / 6.0  # two truncations, each uniform on [0, q)
            stamp = t_ns - (t_ns - prev[0]) // 2 if cfg.stamp == "midpoint" else t_ns
        elif omega is not None:
            try:
                speed = list(map(float, omega))
            except (TypeError, ValueError):
                return self._bad(src, "type")
            if len(speed) != 4:
                return self._bad(src, "shape")
            if not all(map(isf, speed)):
                return self._bad(src, "non_finite")
            self._enc_last_t = t_ns
            quant_var = 0.0
            stamp = t_ns
        else:
            return self._bad(src, "empty")
        if max(map(abs, speed)) > cfg.max_wheel_speed:
            return self._bad(src, "implausible_speed")
        ss, sr = cfg.speed_sigma, cfg.speed_sigma_rel
        w1, w2, w3, w4 = speed
        var = [quant_var + (ss + sr * abs(w1)) ** 2, quant_var + (ss + sr * abs(w2)) ** 2,
               quant_var + (ss + sr * abs(w3)) ** 2, quant_var + (ss + sr * abs(w4)) ** 2]
        g = cfg.consistency_gate
        suspect = False
        if g > 0.0:  # the redundant wheel equation (see OdomFusion.consistency_gate)
            r = speed[0] + speed[1] - speed[2] - speed[3]
            suspect = r * r > g * g * (var[0] + var[1] + var[2] + var[3])
            if suspect:
                self.counters["encoders.suspect"] += 1
        z, R = self._odom_from_speeds(speed, var)
        if suspect:  # its yaw rate, variance and speeds, for the gyro check (_odom_decision)
            if len(self._suspects) >= 8:
                del self._suspects[min(self._suspects)]
            self._suspects[stamp] = (z[2], R[2][2], speed, var)
        # built here from validated, finite speeds: R = J diag(var > 0) J^T is positive
        # definite (J has rank 3), so the filter's own input checks can be skipped
        z, R = self._fused_rows(z, R)
        return self._ready("odom", stamp, z, R, t_ns)

    def _fused_rows(self, z: list[float], R: list[list[float]]
                    ) -> tuple[list[float], list[list[float]]]:
        """The rows of ``odom.fuse`` of a full body-velocity measurement."""
        rows = self._odom_rows
        if len(rows) == 3:
            return z, R
        return [z[i] for i in rows], [[R[i][j] for j in rows] for i in rows]

    # ---------------------------------------------------------------- odometry + gyro
    def _ready(self, kind: str, stamp: int, z: Any, R: Any, out_t: int | None = None) -> bool:
        """A validated odometry (z, R lists) or gyro (rate, variance) measurement: fused with
        the waiting partner of the same stamp in one update, else held for it (if the other
        sensor is on), else submitted alone. True if fused or held. ``out_t``: the stamp of
        the sample it came from, where the step's estimate will be asked for (the fused
        update computes it in the same compiled call: Ekf._submit)."""
        if kind == "gyro":
            self._last_gyro = (stamp, z, R)
        p = self._pending
        if p is not None:
            self._pending = None
            if p[0] != kind and p[1] == stamp:
                odom, gyro = ((z, R), (p[2], p[3])) if kind == "odom" else ((p[2], p[3]), (z, R))
                fused = self._odom_decision(stamp, odom, gyro)
                if fused is None:
                    return self._submit_one(("gyro", stamp, gyro[0], gyro[1]))
                return self._submit_odom_gyro(stamp, fused, gyro, out_t)
            self._submit_one(p)
        other = self.cfg.gyro if kind == "odom" else self.cfg.odom
        if other.enabled:
            self._pending = (kind, stamp, z, R)
            return True
        return self._submit_one((kind, stamp, z, R))

    def _flush(self) -> None:
        """Submit a waiting odometry or gyro measurement alone (before an estimate or a scan
        needs the filter up to date)."""
        p = self._pending
        if p is not None:
            self._pending = None
            self._submit_one(p)

    def _odom_decision(self, stamp: int, odom: tuple[list, list],
                       gyro: tuple[float, float] | None) -> tuple[list, list] | None:
        """The wheel-consistency decision for the odometry ``odom`` = (z, R) of ``stamp``
        (see OdomFusion.consistency_gate): the odometry to fuse -- ``odom`` itself, or the
        three-wheel one of an isolated stuck wheel -- or None: drop it. Only a suspect sample
        is judged; with the gyro of its period (or the latest gyro sample within one IMU
        period) it is faulty only if its yaw rate disagrees with the gyro's too, and then
        :func:`isolate_stuck_wheel` may name the wheel; without a gyro sample the wheel
        residual alone decides (dropped: no second residual, no wheel named)."""
        sus = self._suspects.pop(stamp, None)
        if sus is None:
            return odom
        lg = self._last_gyro
        if gyro is None and lg is not None and abs(lg[0] - stamp) <= self._gyro_tol_ns:
            gyro = (lg[1], lg[2])  # no gyro sample of this stamp: the nearest one, one period
        cfg = self.cfg.odom
        if gyro is not None:
            g = cfg.consistency_gate
            rate = gyro[0] - float(self.ekf.x[6])  # the gyro minus the bias estimate
            var_rate = gyro[1] + float(self.ekf.P[6, 6])
            d = sus[0] - rate  # odometry yaw rate - (gyro - b_g)
            if d * d <= g * g * (sus[1] + var_rate):
                self.counters["encoders.suspect_explained"] += 1  # the gyro agrees: fuse
                return odom
            self.counters["encoders.inconsistent"] += 1
            if cfg.isolate_stuck_wheel:
                x = self.ekf.x  # the filter's prior: which wheels should be turning (Eq. 16)
                expected = global_to_wheel(np.array([x[3], x[4], x[5]]), float(x[2]),
                                           self.robot).tolist()
                iso = isolate_stuck_wheel(sus[2], sus[3], rate, var_rate, g, self.robot,
                                          expected=expected)
                if iso is not None:
                    k, z, R = iso
                    self.counters["encoders.isolated"] += 1
                    self.counters[f"encoders.isolated.wheel{k + 1}"] += 1
                    return self._fused_rows(z, R)
            return None
        self.counters["encoders.inconsistent"] += 1
        return None

    def _submit_one(self, p: tuple[str, int, Any, Any]) -> bool:
        kind, stamp, z, R = p
        if kind == "odom":
            fused = self._odom_decision(stamp, (z, R), None)  # no gyro sample of its period
            if fused is None:
                return False
            z, R = fused
            return self.ekf._submit("odom", stamp, np.array(z), np.array(R), self._odom_rows,
                                    self.cfg.odom.gate_probability, "odom").accepted
        return self.ekf._submit("gyro", stamp, np.array([z]), self._gyro_R, (0,),
                                self.cfg.gyro.gate_probability, "gyro").accepted

    def _submit_odom_gyro(self, stamp: int, odom: tuple[list, list],
                          gyro: tuple[float, float], out_t: int | None = None) -> bool:
        z, R = _og_meas(odom[0], odom[1], gyro[0], gyro[1])
        return self.ekf._submit("odom_gyro", stamp, z, R, self._odom_rows,
                                self.cfg.odom.gate_probability, "odom",
                                self.cfg.gyro.gate_probability, "gyro", out_t).accepted

    def _odom_from_speeds(self, w: list[float], var: list[float]
                          ) -> tuple[list[float], list[list[float]]]:
        """Eq. (1), ``[xdot_b, ydot_b, thetadot] = (R/4) [[-1, 1, -1, 1], [1, 1, 1, 1],
        [1, -1, -1, 1]/(L+W)] w``, and its covariance ``J diag(var) J^T``, in floats."""
        r4, lw = self._r4, self._lw
        w1, w2, w3, w4 = w
        z = [r4 * (-w1 + w2 - w3 + w4), r4 * (w1 + w2 + w3 + w4),
             r4 * (w1 - w2 - w3 + w4) / lw]
        v1, v2, v3, v4 = var
        s = r4 * r4
        vs = v1 + v2 + v3 + v4
        xx, yy = s * vs, s * vs
        tt = s * vs / (lw * lw)
        xy = s * (-v1 + v2 - v3 + v4)
        xt = s * (-v1 - v2 + v3 + v4) / lw
        yt = s * (v1 - v2 - v3 + v4) / lw
        return z, [[xx, xy, xt], [xy, yy, yt], [xt, yt, tt]]

    # ---------------------------------------------------------------- imu
    def on_imu(self, t_ns: int, gyro_z: float, accel: Sequence[float] | None = None) -> bool:
        """IMU sample: gyro z [rad/s] (accel x, y [m/s^2] is checked but not fused)."""
        src = "imu"
        self.counters["imu.received"] += 1
        if not self.cfg.gyro.enabled:
            return False
        try:
            t_ns = int(t_ns)
            g = float(gyro_z)
        except (TypeError, ValueError, OverflowError):
            return self._bad(src, "type")
        if not math.isfinite(g):
            return self._bad(src, "non_finite")
        if accel is not None:
            try:
                a = tuple(map(float, accel))  # (map: no comprehension frame per sample)
            except (TypeError, ValueError):
                return self._bad(src, "type")
            if len(a) != 2 or not (math.isfinite(a[0]) and math.isfinite(a[1])):
                return self._bad(src, "accel")
        if self._imu_last_t is not None and t_ns <= self._imu_last_t:
            self.counters[f"{src}.out_of_order"] += 1
            return False
        self._imu_last_t = t_ns
        # the rate at the middle of the sample period; the first sample after the filter's
        # start, at its start (the twin's first gyro sample is the instantaneous rate)
        stamp = max(t_ns - self.gyro_delay_ns, self._t0)
        return self._ready("gyro", stamp, g, self._gyro_var, t_ns)

    # ---------------------------------------------------------------- lidar
    def on_scan(self, t_ns: int, scan: Any) -> bool:
        """A scan (``ScanLike``: angle_min, angle_increment, ranges, range_min, range_max,
        mount_yaw, mount_xy) stamped ``t_ns``. Returns True if its fix was fused."""
        src = "lidar"
        self.counters[f"{src}.received"] += 1
        if not self.cfg.lidar.enabled:
            return False
        try:
            t_ns = int(t_ns)
            r = np.asarray(scan.ranges, dtype=float).reshape(-1)
            a0, da = float(scan.angle_min), float(scan.angle_increment)
            rmin, rmax = float(scan.range_min), float(scan.range_max)
            float(scan.mount_yaw)
            mx, my = (float(v) for v in scan.mount_xy)
        except (TypeError, ValueError, AttributeError, OverflowError):
            return self._bad(src, "type")
        if not all(math.isfinite(v) for v in (a0, da, rmin, mx, my)) or math.isnan(rmax) or \
                not (0 <= rmin < rmax) or da == 0.0 or abs(da) * (r.shape[0] - 1) >= 2 * math.pi:
            return self._bad(src, "geometry")
        if r.shape[0] < 3 or (self._beams and r.shape[0] != self._beams):
            return self._bad(src, "wrong_length")
        if self._scan_last_t is not None and t_ns <= self._scan_last_t:
            self.counters[f"{src}.out_of_order"] += 1
            return False
        self._scan_last_t = t_ns
        self._flush()
        nonfinite = r.shape[0] - int(np.count_nonzero(np.isfinite(r)))
        if nonfinite:
            self.counters[f"{src}.beams_nonfinite"] += nonfinite
        prior = self.ekf.pose_at(t_ns)
        if prior is None:
            self.counters[f"{src}.late_dropped"] += 1
            return False
        c = self.cfg.lidar
        view = _ScanView(r, a0, da, max(rmin, c.range_min), min(rmax, c.range_max),
                         float(scan.mount_yaw), (mx, my))
        sweep = self._sweep(t_ns, prior[0], r.shape[0]) if self.scan_period_s > 0.0 else None
        fit = self.localizer.fit(view, prior[0], sweep)
        self.last_fit = fit
        self.counters[f"{src}.beams_invalid"] += fit.n_invalid - nonfinite
        if not fit.ok:
            self.counters[f"{src}.fit_rejected"] += 1
            self.counters[f"{src}.fit_rejected.{fit.code}"] += 1
            return False
        if not self._beams:
            self._beams = r.shape[0]
        cov = np.diag(np.square(c.sigma)) if c.sigma else fit.cov
        res: UpdateResult = self.ekf.update_pose(t_ns, fit.pose, cov, c.fuse,
                                                 c.gate_probability, "pose")
        if res.accepted:
            self._fix_last_t = t_ns
        return res.accepted

    def _sweep(self, t_ns: int, pose: np.ndarray, n: int) -> tuple[float, float, float, float]:
        """The de-skew of a rotating scan stamped ``t_ns`` (its last beam) with ``n`` beams:
        ``(vx_b, vy_b, omega, period_s, direction)`` for :func:`scan_to_body_points` (beam 0
        is the first in either direction, so the span is the same). The velocity is
        the filter's mean over the beams, ``(pose(t_ns) - pose(t_0)) / (t_ns - t_0)`` with
        ``t_0 = t_ns - (n-1)/n T`` the first beam's time (the chord of the filter's own
        odometry-driven trajectory: its error is ``|a| dt (T - dt) / 2``, a quarter of the
        ``|a| T^2 / 2`` of the velocity at the stamp), rotated into the body frame at the
        stamp; the velocity at the stamp when ``t_0`` is older than the filter's history.
        The chord starts after the last lidar fix if that is later than ``t_0`` (a lidar whose
        revolution is shorter than T): the fix's correction is a jump of the filter's pose,
        not a motion, and would go into the velocity whole."""
        period = self.scan_period_s
        span_ns = int(round(period * 1e9 * (n - 1) / n))
        lf = self._fix_last_t
        if lf is not None and span_ns > 0 and lf >= t_ns - span_ns:
            span_ns = t_ns - lf - 1  # from just after the last fix
        first = self.ekf.pose_at(t_ns - span_ns) if span_ns > 0 else None
        if first is not None:
            f = 1e9 / span_ns
            p0 = first[0]
            vx, vy, w = ((pose[0] - p0[0]) * f, (pose[1] - p0[1]) * f, (pose[2] - p0[2]) * f)
        else:
            v = self.ekf.estimate(t_ns).velocity
            vx, vy, w = float(v[0]), float(v[1]), float(v[2])
        ct, st = math.cos(float(pose[2])), math.sin(float(pose[2]))
        self.counters["lidar.deskewed"] += 1
        return (ct * vx + st * vy, -st * vx + ct * vy, float(w), period, self._scan_dir)

    # ---------------------------------------------------------------- output
    def estimate(self, t_ns: int) -> Estimate:
        """Pose, global velocity and covariance at ``t_ns`` (a waiting odometry or gyro
        measurement is fused first)."""
        self._flush()
        return self.ekf.estimate(int(t_ns))

    def output(self, t_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pose, global velocity and the pose's 3x3 covariance at ``t_ns``: the same floats
        as :meth:`estimate`, for a control step (:meth:`Ekf.output`)."""
        self._flush()
        return self.ekf.output(int(t_ns))

    def health(self) -> dict[str, Any]:
        """All counters (front end and filter), for the node's status and the report."""
        d: dict[str, Any] = dict(self.counters)
        d.update(self.ekf.counters)
        if self.last_fit is not None:
            d["lidar.last_fit"] = self.last_fit.quality()
        return d

    def describe(self) -> dict[str, Any]:
        return self.cfg.describe()
