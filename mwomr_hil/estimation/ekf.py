"""Extended Kalman filter over pose, global velocity and gyro bias (numpy; the arithmetic
compiled: :mod:`mwomr_hil.estimation._kernels`).

State (global frame, spec section 1; theta continuous, never wrapped)::

    X = [x, y, theta, vx, vy, omega, b_g]    [m, m, rad, m/s, m/s, rad/s, rad/s]

``vx, vy, omega`` is the global velocity ``Pdot`` of Eq. (2)/(7), the quantity the controllers
take; ``b_g`` is the gyro's bias.

Process model (piecewise-constant velocity, white acceleration noise)::

    P_{k+1} = P_k + dt Pdot_k,   Pdot_{k+1} = Pdot_k + w,   b_{k+1} = b_k + w_b

so F is linear: ``F = [[I3, dt I3, 0], [0, I3, 0], [0, 0, 1]]``, with the discrete process noise
of a continuous white acceleration of density q per axis, ``q [[dt^3/3, dt^2/2], [dt^2/2, dt]]``
(Bar-Shalom, Li, Kirubarajan 2001, section 6.2.2), and ``q_b dt`` for the bias random walk.

Measurements (each a subset of rows, chosen per sensor, robot_localization-style):

* ``odom``: body velocity ``[xdot_b, ydot_b, thetadot]`` from the wheel encoders (Eq. 1),
  ``h(X) = [Theta(theta)^T [vx, vy], omega]`` (Eqs. 2-3), nonlinear in theta, hence the EKF.
  Wheel odometry thus drives the prediction through the velocity states: between lidar fixes
  the pose is the integral of the odometry/gyro velocity, exactly as Eq. (7) integrates.
* ``gyro``: ``h(X) = omega + b_g``.
* ``odom_gyro``: both at one stamp (the front end's usual case: the interval-mean odometry
  and the interval-mean gyro rate of the same sample period, both stamped at its midpoint),
  fused in **one** 4-row update: ``H`` stacks the odometry rows and ``e_omega + e_b``, ``R`` is
  block-diagonal, so the result equals the two updates applied one after the other at that
  stamp (exactly so for the linear gyro row) at half the cost; each block keeps its own
  Mahalanobis gate (a gated block is left out, the other still fused).
* ``pose``: a lidar fix ``[x, y, theta]`` (innovation of theta wrapped to (-pi, pi]).

Every update is gated on the Mahalanobis distance ``d^2 = nu^T S^-1 nu`` against the
chi-square quantile of the chosen probability with dof = number of fused rows, and uses the
Joseph form of the covariance update.

Time: stamps are integer ns. A measurement older than the filter time but within
``history_s`` is *buffered and replayed*: the filter rewinds to the last snapshot before it,
applies it, and re-applies the newer measurements (robot_localization's
``smooth_lagged_data``). Older ones are dropped and counted (``late_dropped``). A stamp not
newer than the previous one *of the same source* is invalid (``out_of_order``). Non-finite
values, wrong shapes, non-positive-definite covariances are dropped and counted
(``invalid``); no update method raises on bad data.
"""

from __future__ import annotations

import bisect
import functools
import math
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from ._lazy import kernels

__all__ = ["EkfConfig", "Ekf", "Estimate", "UpdateResult", "chi2_quantile", "STATE_NAMES",
           "ODOM_ROWS", "POSE_ROWS"]

kern = kernels(globals())  # mwomr_hil.estimation._kernels, imported at first use

STATE_NAMES = ("x", "y", "theta", "vx", "vy", "omega", "b_g")
NX = 7
#: rows of the odometry measurement, by name (body frame, Eq. 1)
ODOM_ROWS = ("vx_b", "vy_b", "omega")
#: rows of a pose fix, by name
POSE_ROWS = ("x", "y", "theta")


# --------------------------------------------------------------------------------------------
# Chi-square quantiles (no scipy): regularised lower incomplete gamma + bisection
# --------------------------------------------------------------------------------------------

def _gammainc_lower(a: float, x: float) -> float:
    """Regularised lower incomplete gamma P(a, x) (Numerical Recipes 6.2: series for
    x < a + 1, Lentz continued fraction otherwise)."""
    if x <= 0.0:
        return 0.0
    gln = math.lgamma(a)
    if x < a + 1.0:
        ap, s, d = a, 1.0 / a, 1.0 / a
        for _ in range(500):
            ap += 1.0
            d *= x / ap
            s += d
            if abs(d) < abs(s) * 1e-15:
                break
        return s * math.exp(-x + a * math.log(x) - gln)
    b = x + 1.0 - a
    c = 1.0 / 1e-300
    d = 1.0 / b
    h = d
    for i in range(1, 500):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = 1e-300 if abs(d) < 1e-300 else d
        c = b + an / c
        c = 1e-300 if abs(c) < 1e-300 else c
        d = 1.0 / d
        de = d * c
        h *= de
        if abs(de - 1.0) < 1e-15:
            break
    return 1.0 - math.exp(-x + a * math.log(x) - gln) * h


@functools.lru_cache(maxsize=256)
def chi2_quantile(p: float, dof: int) -> float:
    """x with ``P(chi2_dof <= x) = p`` (e.g. 6.635 for p = 0.99, dof = 1).
    ``p >= 1`` gives ``inf`` (gate off)."""
    if p >= 1.0:
        return math.inf
    if not (0.0 < p < 1.0) or dof < 1:
        raise ValueError(f"chi2_quantile: need 0 < p < 1 and dof >= 1, got p={p}, dof={dof}")
    lo, hi = 0.0, max(10.0, 10.0 * dof)
    while _gammainc_lower(dof / 2.0, hi / 2.0) < p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _gammainc_lower(dof / 2.0, mid / 2.0) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-10 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


def _positive_definite(A: list[list[float]]) -> bool:
    """Sylvester's criterion for a symmetric n x n (n <= 3, else Cholesky)."""
    n = len(A)
    if n == 1:
        return A[0][0] > 0.0
    if n == 2:
        return A[0][0] > 0.0 and A[0][0] * A[1][1] - A[0][1] * A[1][0] > 0.0
    if n == 3:
        a, b, c = A[0]
        _, e, f = A[1]
        i = A[2][2]
        return a > 0.0 and a * e - b * b > 0.0 and \
            a * (e * i - f * f) - b * (b * i - f * c) + c * (b * f - e * c) > 0.0
    try:
        np.linalg.cholesky(np.array(A))
        return True
    except np.linalg.LinAlgError:
        return False


# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class EkfConfig:
    """Process noise, initial uncertainty and the lag buffer (``estimator`` in the YAML)."""

    accel_noise: float = 1.0  # [m/s^2/sqrt(Hz)] white acceleration density, x and y
    angular_accel_noise: float = 2.0  # [rad/s^2/sqrt(Hz)] white angular acceleration density
    gyro_bias_walk: float = 1e-4  # [rad/s/sqrt(s)] bias random walk
    #: one sigma of the initial state [x m, y m, theta rad, vx m/s, vy m/s, omega rad/s, b_g rad/s]
    initial_sigma: tuple = (0.02, 0.02, 0.02, 0.05, 0.05, 0.05, 0.005)
    history_s: float = 0.5  # [s] late measurements within this are replayed, older dropped
    #: consecutive gated pose fixes after which the filter resets its pose to the next fix
    #: (0: never) -- an escape from a filter that has diverged from the lidar's truth
    reset_after_gated: int = 10

    def validate(self, where: str) -> list[str]:
        e = []
        for k in ("accel_noise", "angular_accel_noise", "gyro_bias_walk", "history_s"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v >= 0):
                e.append(f"{where}.{k}: must be a finite number >= 0")
        if len(self.initial_sigma) != NX or not all(
                isinstance(s, float) and math.isfinite(s) and s > 0 for s in self.initial_sigma):
            e.append(f"{where}.initial_sigma: expected {NX} numbers > 0 "
                     f"({', '.join(STATE_NAMES)})")
        if self.reset_after_gated < 0:
            e.append(f"{where}.reset_after_gated: must be >= 0")
        return e


@dataclass
class Estimate:
    """What the estimator publishes."""

    t_ns: int  # [ns] stamp of the estimate
    pose: np.ndarray  # (3,) [m, m, rad] x, y, theta (theta continuous)
    velocity: np.ndarray  # (3,) [m/s, m/s, rad/s] global Pdot
    covariance: np.ndarray  # (6, 6) of [x, y, theta, vx, vy, omega]
    gyro_bias: float = 0.0  # [rad/s]
    initialised: bool = True


@dataclass
class UpdateResult:
    """Outcome of one measurement."""

    status: str  # "accepted", "gated", "late_dropped", "invalid", "out_of_order", "reset"
    mahalanobis2: float = math.nan  # d^2 = nu^T S^-1 nu
    threshold: float = math.nan  # the gate on d^2
    replayed: int = 0  # measurements re-applied after this late one
    #: odom_gyro: the status of each block (odometry, gyro); None otherwise
    parts: tuple[str, str] | None = None

    @property
    def accepted(self) -> bool:
        return self.status in ("accepted", "reset")


@functools.lru_cache(maxsize=256)
def _key(source: str, status: str) -> str:
    """The counter of ``status`` of ``source`` (``odom.accepted``), built once."""
    return f"{source}.{status}"


#: UpdateResult's status and parts of each outcome of _kernels.odom_gyro (OG_BOTH ..
#: OG_INVALID)
_OG_RESULT = (("accepted", ("accepted", "accepted")), ("accepted", ("accepted", "gated")),
              ("accepted", ("gated", "accepted")), ("gated", ("gated", "gated")),
              ("invalid", ("invalid", "invalid")))


def _og_meas(z: Sequence[float], R: Sequence[Sequence[float]], rate: float, var: float
             ) -> tuple[Any, Any]:
    """An odom_gyro measurement's z and R as :class:`_Meas` keeps them: for all three
    odometry rows, floats (the compiled step update takes them so); else z + [rate] and the
    block-diagonal array."""
    n = len(z)
    if n == 3:
        (a, b, c), (_, e, f), (_, _, i) = R
        return (z[0], z[1], z[2], rate), (a, b, c, e, f, i, var)
    Rf = np.zeros((n + 1, n + 1))
    Rf[:n, :n] = R
    Rf[n, n] = var
    return list(z) + [rate], Rf


@dataclass(slots=True)
class _Meas:
    t_ns: int
    kind: str  # "odom", "gyro", "pose"
    #: odom_gyro of all three odometry rows: ``(z0, z1, z2, z_gyro)`` and R as
    #: ``(r00, r01, r02, r11, r12, r22, r_gyro)`` (floats for the kernel: _og_meas); of
    #: fewer rows: a list and the (n+1) x (n+1) array
    z: np.ndarray | list[float] | tuple[float, ...]
    R: np.ndarray | tuple[float, ...]
    rows: tuple[int, ...]  # selected rows of the full measurement
    gate: float  # threshold on d^2 (odom_gyro: of the odometry block)
    seq: int = 0  # arrival order, tie-breaker for equal stamps
    gate2: float = math.inf  # odom_gyro: threshold on the gyro row's d^2


@dataclass(slots=True)
class _Snap:
    t_ns: int
    x: np.ndarray
    P: np.ndarray
    meas: _Meas | None
    gated_run: int
    status: str = ""


class Ekf:
    """The filter; see the module docstring for the model.

    Typical use::

        ekf = Ekf(EkfConfig())
        ekf.initialise(t0_ns, pose0)
        ekf.update_odometry(t_ns, body_vel, R3)      # Eq. (1) body velocity
        ekf.update_gyro(t_ns, gyro_z, var)
        ekf.update_pose(t_ns, pose_fix, cov3)         # a lidar fix
        est = ekf.estimate(t_ns)
    """

    def __init__(self, config: EkfConfig | None = None) -> None:
        self.cfg = config if config is not None else EkfConfig()
        self.counters: Counter[str] = Counter()
        self.x = np.zeros(NX)
        self.P = np.diag(np.square(np.asarray(self.cfg.initial_sigma, dtype=float)))
        self.t_ns: int | None = None
        self._hist: deque[_Snap] = deque()
        self._base: _Snap | None = None
        self._last_stamp: dict[str, int] = {}
        self._gated_run = 0
        self._seq = 0
        self._rows_cache: dict[tuple, tuple[int, ...]] = {}
        self._history_ns = int(self.cfg.history_s * 1e9)
        c = self.cfg
        #: the process noise densities squared (x and y, theta, the bias walk): Q's inputs
        self._q = (float(c.accel_noise) ** 2, float(c.angular_accel_noise) ** 2,
                   float(c.gyro_bias_walk) ** 2)
        kern.warm_up()  # compile or load the kernels now, not at the first trial step
        #: the estimate the last step update computed ahead (_submit's out_t): (stamp, the
        #: state it is of, (pose, velocity, pose covariance)); see output()
        self._ahead: tuple[int, np.ndarray, tuple[np.ndarray, ...]] | None = None

    # ---------------------------------------------------------------- lifecycle
    @property
    def initialised(self) -> bool:
        return self.t_ns is not None

    def initialise(self, t_ns: int, pose: Sequence[float],
                   velocity: Sequence[float] = (0.0, 0.0, 0.0),
                   sigma: Sequence[float] | None = None, gyro_bias: float = 0.0) -> None:
        """Start at ``pose`` [m, m, rad] / ``velocity`` (global) with one-sigma ``sigma``
        (7 values; default ``config.initial_sigma``)."""
        pose = np.asarray(pose, dtype=float).reshape(3)
        vel = np.asarray(velocity, dtype=float).reshape(3)
        if not (np.all(np.isfinite(pose)) and np.all(np.isfinite(vel))):
            raise ValueError(f"Ekf.initialise: non-finite pose {pose} or velocity {vel}")
        sig = np.asarray(self.cfg.initial_sigma if sigma is None else sigma, dtype=float)
        if sig.shape != (NX,) or not np.all(np.isfinite(sig)) or np.any(sig <= 0):
            raise ValueError(f"Ekf.initialise: sigma must be {NX} numbers > 0, got {sig}")
        self.x = np.concatenate([pose, vel, [float(gyro_bias)]])
        self.P = np.diag(sig * sig)
        self.t_ns = int(t_ns)
        self._hist.clear()
        self._base = _Snap(self.t_ns, self.x.copy(), self.P.copy(), None, 0)
        self._last_stamp.clear()
        self._gated_run = 0

    # ---------------------------------------------------------------- prediction
    def _propagate(self, x: np.ndarray, P: np.ndarray, dt_ns: int
                   ) -> tuple[np.ndarray, np.ndarray]:
        """``x' = F x``, ``P' = F P F^T + Q``, F = [[I3, dt I3, 0], [0, I3, 0], [0, 0, 1]]
        (:func:`mwomr_hil.estimation._kernels.predict`; new arrays)."""
        qa, qw, qb = self._q
        return kern.predict(x, P, dt_ns * 1e-9, qa, qw, qb)

    def estimate(self, t_ns: int | None = None) -> Estimate:
        """The estimate at ``t_ns`` (predicted forward without changing the filter; a time
        before the filter's gives the filter's current state). Velocity is global Pdot."""
        if self.t_ns is None:
            return Estimate(0 if t_ns is None else int(t_ns), np.full(3, np.nan),
                            np.full(3, np.nan), np.full((6, 6), np.nan), math.nan, False)
        x, P, t = self.x, self.P, self.t_ns
        if t_ns is not None and t_ns > t:
            x, P = self._propagate(x, P, int(t_ns) - t)
            t = int(t_ns)
        return Estimate(t, x[0:3].copy(), x[3:6].copy(), P[0:6, 0:6].copy(), float(x[6]))

    def output(self, t_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What a controller step needs of :meth:`estimate` (``t_ns`` not before the filter's
        time): pose, global velocity and the pose's 3x3 covariance, ``estimate(t_ns)``'s
        ``pose``, ``velocity`` and ``covariance[0:3, 0:3]``, with the covariance propagated by
        the pose block of F alone (:func:`mwomr_hil.estimation._kernels.pose_output`)."""
        x, P, t = self.x, self.P, self.t_ns
        a = self._ahead
        if a is not None and a[0] == t_ns and a[1] is x:  # computed with the update
            self._ahead = None  # handed out once: the caller owns these arrays
            return a[2]
        if t is None or t_ns <= t:
            e = self.estimate(t_ns)
            return e.pose, e.velocity, e.covariance[0:3, 0:3].copy()
        qa, qw, _ = self._q
        return kern.pose_output(x, P, (t_ns - t) * 1e-9, qa, qw)

    def pose_at(self, t_ns: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Pose [m, m, rad] and its 3x3 covariance at ``t_ns``, from the history for a past
        stamp (the prior of a late lidar scan); None if older than the history."""
        if self.t_ns is None:
            return None
        if t_ns >= self.t_ns:
            pose, _, cov = self.output(t_ns)
            return pose, cov
        snap = self._snapshot_before(t_ns)
        if snap is None:
            return None
        x, P = self._propagate(snap.x, snap.P, int(t_ns) - snap.t_ns)
        return x[0:3].copy(), P[0:3, 0:3].copy()

    # ---------------------------------------------------------------- updates (public)
    def update_odometry(self, t_ns: int, body_velocity: Sequence[float], R: Any,
                        fuse: Sequence[str] = ODOM_ROWS, gate_probability: float = 1.0,
                        source: str = "odom") -> UpdateResult:
        """Fuse a body-velocity measurement ``[xdot_b, ydot_b, thetadot]`` (Eq. 1) with
        covariance ``R`` (3x3, or 3 variances), rows ``fuse`` (subset of ODOM_ROWS)."""
        return self._update("odom", t_ns, body_velocity, R, fuse, ODOM_ROWS, gate_probability,
                            source)

    def update_gyro(self, t_ns: int, rate: float, variance: float,
                    gate_probability: float = 1.0, source: str = "gyro") -> UpdateResult:
        """Fuse a gyro z rate [rad/s] (``h = omega + b_g``) of variance [rad^2/s^2]."""
        return self._update("gyro", t_ns, [rate], [[variance]], ("omega",), ("omega",),
                            gate_probability, source)

    def update_odometry_gyro(self, t_ns: int, body_velocity: Sequence[float], R: Any,
                             rate: float, variance: float, fuse: Sequence[str] = ODOM_ROWS,
                             gate_probability: float = 1.0,
                             gyro_gate_probability: float = 1.0) -> UpdateResult:
        """Fuse an odometry measurement (as :meth:`update_odometry`) and a gyro rate (as
        :meth:`update_gyro`) of the same stamp in one update (counted under ``odom`` and
        ``gyro``). Equal to the two updates in sequence at that stamp; each block is gated
        on its own."""
        if self.t_ns is None:
            return self._invalid("odom", "not_initialised")
        chk = self._check("odom", t_ns, body_velocity, R, fuse, ODOM_ROWS)
        if isinstance(chk, UpdateResult):
            return chk
        t, zs, Rs, rows = chk
        try:
            g, v = float(rate), float(variance)
        except (TypeError, ValueError):
            return self._invalid("gyro", "type")
        if not (math.isfinite(g) and math.isfinite(v)):
            return self._invalid("gyro", "non_finite")
        if not v > 0.0:
            return self._invalid("gyro", "covariance_not_positive_definite")
        z, Rf = _og_meas(zs, Rs, g, v)
        return self._submit("odom_gyro", t, z, Rf, rows, gate_probability,
                            "odom", gyro_gate_probability, "gyro")

    def update_pose(self, t_ns: int, pose: Sequence[float], cov: Any,
                    fuse: Sequence[str] = POSE_ROWS, gate_probability: float = 1.0,
                    source: str = "pose") -> UpdateResult:
        """Fuse a pose fix ``[x, y, theta]`` with covariance ``cov`` (3x3 or 3 variances)."""
        if type(pose) is np.ndarray and pose.shape == (3,) and type(cov) is np.ndarray and \
                cov.shape == (3, 3) and type(t_ns) is int and self.t_ns is not None and \
                tuple(fuse) == POSE_ROWS:
            # the front end's lidar fix (arrays: the fit's pose and covariance): the checks
            # of _check in floats, without its general conversions
            z = pose.astype(float).tolist()
            (a, b, c), (b2, e, f), (c2, f2, i) = cov.astype(float).tolist()
            if b == b2 and c == c2 and f == f2:
                if not all(map(math.isfinite, (*z, a, b, c, e, f, i))):
                    return self._invalid(source, "non_finite")
                if not _positive_definite([[a, b, c], [b, e, f], [c, f, i]]):
                    return self._invalid(source, "covariance_not_positive_definite")
                return self._submit("pose", t_ns, (z[0], z[1], z[2]),
                                    np.array(cov, dtype=float), (0, 1, 2),
                                    gate_probability, source)
        return self._update("pose", t_ns, pose, cov, fuse, POSE_ROWS, gate_probability, source)

    # ---------------------------------------------------------------- internals
    def _invalid(self, source: str, why: str) -> UpdateResult:
        self.counters[f"{source}.invalid"] += 1
        self.counters[f"{source}.invalid.{why}"] += 1
        return UpdateResult("invalid")

    def _rows(self, fuse: Sequence[str], names: Sequence[str]) -> tuple[int, ...] | None:
        key = (tuple(names), tuple(fuse))
        rows = self._rows_cache.get(key)
        if rows is None:
            try:
                rows = tuple(names.index(f) for f in fuse)
            except (ValueError, TypeError):
                return None
            if not rows or len(set(rows)) != len(rows):
                return None
            self._rows_cache[key] = rows
        return rows

    def _update(self, kind: str, t_ns: Any, z: Any, R: Any, fuse: Sequence[str],
                names: Sequence[str], p_gate: float, source: str) -> UpdateResult:
        if self.t_ns is None:
            return self._invalid(source, "not_initialised")
        chk = self._check(source, t_ns, z, R, fuse, names)
        if isinstance(chk, UpdateResult):
            return chk
        t, zs, Rs, rows = chk
        return self._submit(kind, t, np.array(zs), np.array(Rs), rows, p_gate, source)

    def _check(self, source: str, t_ns: Any, z: Any, R: Any, fuse: Sequence[str],
               names: Sequence[str]
               ) -> UpdateResult | tuple[int, list[float], list[list[float]], tuple[int, ...]]:
        """Validate, never raise (plain-float checks: numpy reductions on 3-vectors cost more
        than the update itself): (stamp, selected z, selected symmetric R, rows) or the
        ``invalid`` result."""
        n = len(names)
        try:
            t_ns = int(t_ns)
            zl = [float(v) for v in z]
            Rl = R.tolist() if isinstance(R, np.ndarray) else list(R)
            if len(Rl) == n and not isinstance(Rl[0], (list, tuple, np.ndarray)):
                Rm = [[float(Rl[i]) if i == j else 0.0 for j in range(n)] for i in range(n)]
            else:
                Rm = [[float(v) for v in row] for row in Rl]
        except (TypeError, ValueError, OverflowError, IndexError):
            return self._invalid(source, "type")
        if len(zl) != n or len(Rm) != n or any(len(row) != n for row in Rm):
            return self._invalid(source, "shape")
        rows = self._rows(fuse, names)
        if rows is None:
            return self._invalid(source, "fuse")
        zs = [zl[i] for i in rows]
        Rs = [[0.5 * (Rm[i][j] + Rm[j][i]) for j in rows] for i in rows]
        isf = math.isfinite
        if not (all(map(isf, zs)) and all(isf(v) for row in Rs for v in row)):
            return self._invalid(source, "non_finite")
        if not _positive_definite(Rs):
            return self._invalid(source, "covariance_not_positive_definite")
        return t_ns, zs, Rs, rows

    def _submit(self, kind: str, t_ns: int, z: Any, R: Any,
                rows: tuple[int, ...], p_gate: float, source: str,
                p_gate2: float = 1.0, source2: str = "", out_t: int | None = None
                ) -> UpdateResult:
        """A validated measurement (finite, right shapes, R symmetric positive definite):
        stamp checks, then apply now, replay, or drop as late. The front end
        (:class:`~mwomr_hil.estimation.estimator.EkfEstimator`) calls this directly with
        measurements it built itself. ``odom_gyro``: ``source2``/``p_gate2`` are the gyro
        row's (the last row of z and R; their form: :func:`_og_meas`). ``out_t``: the stamp
        the next :meth:`output` will ask for (the step's), computed with an in-order
        odometry + gyro update in the same compiled call."""
        if self.t_ns is None:
            return self._invalid(source, "not_initialised")
        srcs = (source, source2) if source2 else (source,)
        stamps = self._last_stamp
        for src in srcs:
            last = stamps.get(src)
            if last is not None and t_ns <= last:
                self.counters[f"{src}.out_of_order"] += 1
                return UpdateResult("out_of_order")
        gate = chi2_quantile(p_gate, len(rows)) if p_gate < 1.0 else math.inf
        self._seq += 1
        m = _Meas(t_ns, kind, z, R, rows, gate, self._seq,
                  chi2_quantile(p_gate2, 1) if p_gate2 < 1.0 else math.inf)
        # ---- late: replay from the history, or drop
        if t_ns < self.t_ns:
            base_t = self._base.t_ns if self._base is not None else self.t_ns
            if t_ns < base_t or self.cfg.history_s <= 0:
                for src in srcs:
                    self.counters[f"{src}.late_dropped"] += 1
                return UpdateResult("late_dropped")
            for src in srcs:
                stamps[src] = t_ns
            res = self._replay_with(m)
            for src in srcs:
                self.counters[f"{src}.late_replayed"] += 1
            self._count(res, srcs)
            return res
        for src in srcs:
            stamps[src] = t_ns
        res = self._apply(m, out_t)
        self._record(m, res.status)
        self._count(res, srcs)
        return res

    def _count(self, res: UpdateResult, srcs: tuple[str, ...]) -> None:
        c = self.counters
        if len(srcs) == 1:
            c[_key(srcs[0], res.status)] += 1
        else:  # odom_gyro: each block's own outcome
            for src, st in zip(srcs, res.parts or (res.status, res.status)):
                c[_key(src, st)] += 1

    def _apply(self, m: _Meas, out_t: int | None = None) -> UpdateResult:
        """Predict to m's stamp and apply it (gated); ``out_t``: see :meth:`_submit`."""
        t = self.t_ns
        assert t is not None
        if m.kind == "odom_gyro" and len(m.rows) == 3:  # every step's: one compiled call
            qa, qw, qb = self._q
            z0, z1, z2, zg = m.z
            r00, r01, r02, r11, r12, r22, rg = m.R
            t1 = m.t_ns if m.t_ns > t else t
            out_dt = (out_t - t1) * 1e-9 if out_t is not None else -1.0
            code, d2o, x, self.P, est = kern.step_odom_gyro(
                self.x, self.P, (m.t_ns - t) * 1e-9, qa, qw, qb, z0, z1, z2, zg, r00, r01,
                r02, r11, r12, r22, rg, m.gate, m.gate2, out_dt)
            self.x = x
            self.t_ns = t1
            if out_dt > 0.0:  # what output(out_t) computes, the same floats
                self._ahead = (out_t, x, (est[0:3], est[3:6], est[6:15].reshape(3, 3)))
            status, parts = _OG_RESULT[code]
            return UpdateResult(status, d2o, m.gate, 0, parts)
        if m.t_ns > t:  # predict to its stamp
            self.x, self.P = self._propagate(self.x, self.P, m.t_ns - t)
            self.t_ns = int(m.t_ns)
        x, P = self.x, self.P
        if m.kind == "odom_gyro":
            return self._apply_odom_gyro(m, x, P)
        rows = list(m.rows)
        if m.kind == "pose" and len(rows) == 3:  # a lidar fix of the whole pose: compiled
            x0, x1, x2 = x[0:3].tolist()
            z0, z1, z2 = m.z
            code, d2, xn, Pn = kern.pose_fix(x, P, z0 - x0, z1 - x1,
                                             math.remainder(z2 - x2, 2.0 * math.pi), m.R,
                                             m.gate)
            if code == 2:
                return UpdateResult("invalid")
            if code == 1:
                return self._pose_gated(m, d2)
            self._gated_run = 0
            self.x, self.P = xn, Pn
            return UpdateResult("accepted", d2, m.gate)
        if m.kind == "gyro":  # h = omega + b_g: H = e5 + e6
            H = np.zeros((1, NX))
            H[0, 5] = H[0, 6] = 1.0
            nu = np.array([float(m.z[0]) - float(x[5] + x[6])])
        elif m.kind == "pose":
            H = np.zeros((len(rows), NX))
            H[range(len(rows)), rows] = 1.0
            nu = np.asarray(m.z, dtype=float) - x[rows]
            if 2 in m.rows:  # wrap the heading innovation to (-pi, pi]
                k = m.rows.index(2)
                nu[k] = math.remainder(float(nu[k]), 2.0 * math.pi)
        else:  # odom: h = [Theta(theta)^T [vx, vy], omega] (Eqs. 2-3 inverted)
            Hf, hz = self._odom_h(x)
            H = Hf[rows]
            nu = np.asarray(m.z, dtype=float) - hz[rows]
        R = np.ascontiguousarray(m.R, dtype=float)
        PHt, Si, d2, ok = kern.innovate(P, H, R, nu)
        if not ok:
            return UpdateResult("invalid")
        if m.kind == "pose" and d2 > m.gate:
            return self._pose_gated(m, d2)
        if d2 > m.gate:
            return UpdateResult("gated", d2, m.gate)
        if m.kind == "pose":
            self._gated_run = 0
        # K = P H^T S^-1 and the Joseph form P = (I - K H) P (I - K H)^T + K R K^T:
        # symmetric and positive semi-definite by construction, even with rounding errors or
        # a suboptimal gain, where the short form (I - K H) P slowly loses both (Bucy &
        # Joseph 1968)
        self.x, self.P = kern.correct(x, P, H, R, nu, PHt, Si)  # new arrays: snapshots
        return UpdateResult("accepted", d2, m.gate)

    def _pose_gated(self, m: _Meas, d2: float) -> UpdateResult:
        """A gated pose fix: counted in the run of gated fixes, after ``reset_after_gated``
        of which the pose is reset to the fix."""
        self._gated_run += 1
        if self.cfg.reset_after_gated and self._gated_run > self.cfg.reset_after_gated:
            self._reset_pose(m)
            self._gated_run = 0
            return UpdateResult("reset", d2, m.gate)
        return UpdateResult("gated", d2, m.gate)

    @staticmethod
    def _odom_h(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The odometry measurement's Jacobian H (3 x 7) and ``h(X)`` (Eqs. 1-3)."""
        th, vx, vy, w = x[2:6].tolist()
        c, s = math.cos(th), math.sin(th)
        vxb, vyb = c * vx + s * vy, -s * vx + c * vy
        H = np.zeros((3, NX))
        H[0, 2], H[0, 3], H[0, 4] = vyb, c, s  # d vxb / d theta = -s vx + c vy = vyb
        H[1, 2], H[1, 3], H[1, 4] = -vxb, -s, c  # d vyb / d theta = -c vx - s vy
        H[2, 5] = 1.0
        return H, np.array([vxb, vyb, w])

    def _apply_odom_gyro(self, m: _Meas, x: np.ndarray, P: np.ndarray) -> UpdateResult:
        """One update with the odometry rows (Eqs. 1-3, as in :meth:`_apply`) and the gyro
        row ``h = omega + b_g`` stacked: ``H`` ((n+1) x 7), ``R = blockdiag(R_odom, r_g)``.
        Gates are marginal, per block: ``d2_odom = nu_o^T S_oo^-1 nu_o`` and
        ``d2_gyro = nu_g^2 / S_gg``; the blocks that pass are fused in one correction. For a
        subset of the odometry rows; the usual case, all three, is one compiled call in
        :meth:`_apply` (:func:`mwomr_hil.estimation._kernels.step_odom_gyro`)."""
        no = len(m.rows)
        R = m.R
        rows = list(m.rows)
        Hf, hz = self._odom_h(x)
        H = np.zeros((no + 1, NX))
        H[:no] = Hf[rows]
        H[no, 5] = H[no, 6] = 1.0
        zl = m.z
        nu = np.array([zl[i] - hz[r] for i, r in enumerate(rows)]
                      + [zl[no] - float(x[5]) - float(x[6])])
        C = np.ascontiguousarray  # the kernels' signatures are for contiguous arrays
        PHt, Si, d2o, ok = kern.innovate(P, C(H[:no]), C(R[:no, :no]), C(nu[:no]))
        sg = float(R[no, no] + P[5, 5] + P[5, 6] + P[6, 5] + P[6, 6])
        d2g = float(nu[no]) ** 2 / sg if sg > 0.0 else math.nan
        if not (ok and math.isfinite(d2g)):
            return UpdateResult("invalid", d2o, m.gate, parts=("invalid", "invalid"))
        ok_o, ok_g = d2o <= m.gate, d2g <= m.gate2
        if ok_o and ok_g:
            parts = ("accepted", "accepted")
            PHt, Si, _, ok = kern.innovate(P, H, R, nu)
            if not ok:
                return UpdateResult("invalid", d2o, m.gate, parts=("invalid", "invalid"))
        elif ok_o:  # the odometry block alone
            parts = ("accepted", "gated")
            H, R, nu = C(H[:no]), C(R[:no, :no]), C(nu[:no])
        elif ok_g:  # the gyro row alone
            parts = ("gated", "accepted")
            H, R, nu = C(H[no:]), C(R[no:, no:]), C(nu[no:])
            PHt, Si, _, ok = kern.innovate(P, H, R, nu)
            if not ok:
                return UpdateResult("invalid", d2o, m.gate, parts=("invalid", "invalid"))
        else:
            return UpdateResult("gated", d2o, m.gate, parts=("gated", "gated"))
        self.x, self.P = kern.correct(x, P, H, C(R), nu, PHt, Si)
        return UpdateResult("accepted", d2o, m.gate, parts=parts)

    def _reset_pose(self, m: _Meas) -> None:
        """Take the fix's pose components as the state; zero their cross-covariances."""
        self.x, self.P = self.x.copy(), self.P.copy()  # snapshots hold the old arrays
        for k, r in enumerate(m.rows):
            if r == 2:  # keep theta continuous
                self.x[2] = self.x[2] + math.remainder(m.z[k] - self.x[2], 2.0 * math.pi)
            else:
                self.x[r] = m.z[k]
        idx = list(m.rows)
        self.P[idx, :] = 0.0
        self.P[:, idx] = 0.0
        self.P[np.ix_(idx, idx)] = m.R

    # ---------------------------------------------------------------- history / replay
    def _record(self, m: _Meas, status: str) -> None:
        assert self.t_ns is not None
        # x and P are never modified in place (every step makes new arrays), so the snapshot
        # can keep references
        self._hist.append(_Snap(self.t_ns, self.x, self.P, m, self._gated_run, status))
        horizon = self.t_ns - self._history_ns
        while len(self._hist) > 1 and self._hist[0].t_ns < horizon:
            self._base = self._hist.popleft()

    def _snapshot_before(self, t_ns: int) -> _Snap | None:
        """The latest snapshot with stamp <= t_ns (history, else the base)."""
        ts = [s.t_ns for s in self._hist]
        i = bisect.bisect_right(ts, t_ns)
        if i > 0:
            return self._hist[i - 1]
        if self._base is not None and self._base.t_ns <= t_ns:
            return self._base
        return None

    def _replay_with(self, m: _Meas) -> UpdateResult:
        ts = [s.t_ns for s in self._hist]
        i = bisect.bisect_right(ts, m.t_ns)
        start = self._hist[i - 1] if i > 0 else self._base
        assert start is not None
        later = [s.meas for s in list(self._hist)[i:] if s.meas is not None]
        for _ in range(len(self._hist) - i):
            self._hist.pop()
        self.x, self.P, self.t_ns = start.x.copy(), start.P.copy(), start.t_ns
        self._gated_run = start.gated_run
        res = self._apply(m)
        self._record(m, res.status)
        for old in later:
            r2 = self._apply(old)
            self._record(old, r2.status)
        self.counters["replayed_updates"] += len(later)
        res.replayed = len(later)
        return res

    def describe(self) -> dict[str, Any]:
        from dataclasses import asdict
        return {"type": "ekf", "state": list(STATE_NAMES), **asdict(self.cfg)}
