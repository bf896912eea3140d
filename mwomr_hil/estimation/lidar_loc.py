"""Lidar localisation against a known map: scan -> pose, by point-to-line ICP (numpy; the
per-point association and moments compiled: :mod:`mwomr_hil.estimation._kernels`).

Given a 2D scan and a prior pose (the odometry/EKF prediction at the scan's stamp), find the
pose ``[x, y, theta]`` (spec section 1 frames: theta is the yaw of x_b) that puts the scan
points on the map's segments:

1. Beams with a non-finite range or one outside ``[range_min, range_max]`` are invalid
   (RPLIDAR reports 0 for a missing return) and skipped (counted in ``n_invalid``).
2. Each valid beam becomes a point in the body frame, ``b_i = m + Rot(mount_yaw) r_i u(a_i)``.
3. Gauss-Newton on the point-to-line residuals ``r_i = n_j . (t + Rot(theta) b_i - a_j)``,
   with ``j`` the nearest map segment (point-to-segment distance) of the point's current world
   position, a distance gate that shrinks from ``gate_max`` to a few robust sigmas
   (1.4826 x MAD), and Huber weights. The Jacobian row is
   ``[n_x, n_y, n . perp(Rot(theta) b_i)]``, ``perp(v) = [-v_y, v_x]`` (d Rot/d theta).
4. Quality: the inlier RMS residual [m], the inlier fraction (inliers / valid beams), the
   number of Gauss-Newton iterations, and the smallest eigenvalue of the normalised
   information matrix (a corridor or a single wall constrains only some directions).
   A fit is *rejected* (``ok = False`` with a ``reason``) when there are too few points, it
   did not converge, its RMS or inlier fraction is out of bounds, it is degenerate, or it
   moved further from the prior than ``max_jump``.
5. Covariance ``s^2 (J^T W J)^-1`` with ``s = max(rms, sigma_floor)``, times ``cov_scale``
   (the Hessian covariance of ICP is known to be optimistic; see docs/estimation.md for the
   scale measured against the truth).

A rectangle looks the same after a half turn about its centre: poses ``(x, y, theta)`` and
``(2c - (x, y), theta + pi)`` give identical scans and identical fit quality. ICP started from
the prior converges to the minimum in the prior's basin (about +-45 deg in heading for a
rectangle), so the odometry prior is what resolves the ambiguity; ``theta`` of the result is
continuous with the prior's (not wrapped).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Protocol, Sequence

import numpy as np

from ..plant.sensors import RoomMap, SensorConfigError, _dataclass_from
from ._lazy import kernels

__all__ = ["LocalizerConfig", "ScanFit", "LidarLocalizer", "ScanLike", "scan_to_body_points",
           "beam_time_positions", "REJECT_CODES"]

kern = kernels(globals())  # mwomr_hil.estimation._kernels, imported at first use

#: ``ScanFit.code`` of a rejected fit
REJECT_CODES = ("non_finite_prior", "too_few_points", "degenerate", "no_inliers",
                "not_converged", "low_inlier_fraction", "high_rms", "jump",
                "non_finite_covariance")


class ScanLike(Protocol):
    """What the localiser needs of a scan (``mwomr_hil.plant.sensors.LidarScan`` has it)."""

    angle_min: float  # [rad]
    angle_increment: float  # [rad]
    ranges: Any  # (B,) [m]
    range_min: float  # [m]
    range_max: float  # [m]
    mount_yaw: float  # [rad] lidar zero axis relative to x_b
    mount_xy: Sequence[float]  # [m] lidar centre in the body frame


@dataclass(frozen=True)
class LocalizerConfig:
    """Tuning of :class:`LidarLocalizer` (``estimator.lidar.localizer`` in the trial YAML)."""

    max_iterations: int = 15  # [-]
    tol_xy: float = 1e-5  # [m] stop when the Gauss-Newton step is below this ...
    tol_theta: float = 1e-5  # [rad] ... and this
    gate_max: float = 0.3  # [m] association gate of the first iterations
    gate_min: float = 0.03  # [m] the gate never shrinks below this
    gate_sigmas: float = 4.0  # [-] later gate = gate_sigmas x robust sigma of the residuals
    huber: float = 0.015  # [m] Huber threshold of the residual weights
    reassoc_xy: float = 0.01  # [m] re-associate points after moving this far ...
    reassoc_theta: float = 0.01  # [rad] ... or turning this much
    min_points: int = 30  # [-] valid beams needed to try
    min_inlier_fraction: float = 0.5  # [-]
    max_rms: float = 0.03  # [m]
    min_information: float = 0.02  # [-] smallest eigenvalue of J^T J / n (theta row x 1 m)
    max_jump_xy: float = 0.5  # [m] reject a fit this far from the prior ...
    max_jump_theta: float = 0.5  # [rad] ... or turned this much
    sigma_floor: float = 0.002  # [m] lower bound of the residual sigma in the covariance
    cov_scale: float = 2.0  # [-] covariance inflation (see the module docstring)

    def validate(self, where: str) -> list[str]:
        e = []
        if self.max_iterations < 1:
            e.append(f"{where}.max_iterations: must be >= 1")
        for k in ("tol_xy", "tol_theta", "gate_max", "gate_min", "gate_sigmas", "huber",
                  "reassoc_xy", "reassoc_theta",
                  "max_rms", "max_jump_xy", "max_jump_theta", "sigma_floor", "cov_scale"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                e.append(f"{where}.{k}: must be a finite number > 0")
        if self.gate_min > self.gate_max:
            e.append(f"{where}.gate_min: must be <= gate_max")
        if not 0.0 <= self.min_inlier_fraction <= 1.0:
            e.append(f"{where}.min_inlier_fraction: must be in [0, 1]")
        if self.min_points < 3:
            e.append(f"{where}.min_points: must be >= 3 (three unknowns)")
        if self.min_information < 0:
            e.append(f"{where}.min_information: must be >= 0")
        return e

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any] | None,
                    where: str = "estimator.lidar.localizer") -> "LocalizerConfig":
        errs: list[str] = []
        out = _dataclass_from(cls, cfg, where, errs)
        if errs:
            raise SensorConfigError(errs)
        return out


@dataclass
class ScanFit:
    """Result of one scan fit."""

    ok: bool  # accepted by the quality checks
    pose: np.ndarray  # (3,) [m, m, rad] (the prior if nothing could be fitted)
    cov: np.ndarray  # (3, 3) [m^2, m^2 rad, rad^2]
    rms: float  # [m] RMS point-to-line residual of the inliers
    inlier_fraction: float  # [-] inliers / valid beams
    n_valid: int  # beams with a usable range
    n_invalid: int  # beams dropped (non-finite, 0, outside [range_min, range_max])
    n_inliers: int
    iterations: int
    information: float  # smallest eigenvalue of the normalised J^T J
    reason: str = ""  # why rejected ("" if ok), for people
    code: str = ""  # why rejected, for counters: one of REJECT_CODES
    extra: dict[str, Any] = field(default_factory=dict)

    def quality(self) -> dict[str, Any]:
        return {"ok": self.ok, "rms": self.rms, "inlier_fraction": self.inlier_fraction,
                "n_valid": self.n_valid, "n_inliers": self.n_inliers,
                "iterations": self.iterations, "information": self.information,
                "reason": self.reason, "code": self.code}


def _beam_trig(n: int, angle_min: float, angle_increment: float, mount_yaw: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """``cos`` and ``sin`` of every beam's bearing in the body frame,
    ``angle_min + i angle_increment + mount_yaw``, i < n."""
    a = angle_min + angle_increment * np.arange(n)
    a = a + mount_yaw
    return np.cos(a), np.sin(a)


def beam_time_positions(n: int, idx: np.ndarray, cw: bool = False) -> np.ndarray:
    """Where beams ``idx`` of a rotating ``n``-beam scan come in time (0 first, n-1 last):
    ``idx`` itself for a counter-clockwise sweep (the twin's ``scan_time: rotating``); for a
    clockwise one (a real RPLIDAR: it starts at its 0-degree direction, beam 0, and its
    bearings then decrease) ``(n - idx) mod n``, i.e. beams 0, n-1, n-2, ..., 1."""
    return np.mod(n - idx, n) if cw else idx


def scan_to_body_points(scan: ScanLike, trig: dict[tuple, tuple[np.ndarray, np.ndarray]]
                        | None = None, sweep: Sequence[float] | None = None
                        ) -> tuple[np.ndarray, int]:
    """Valid beams of ``scan`` as points in the body frame (N, 2) [m], and the number of
    invalid beams (non-finite, or outside ``[range_min, range_max]``; 0 is RPLIDAR's
    'no return'). ``trig``: a cache of the beams' cos/sin per scan geometry (a lidar's
    geometry does not change; the trigonometry is a third of this function's cost): the
    same floats as computing them for the valid beams only (an elementwise ufunc).

    ``sweep = (vx, vy, omega, period_s[, direction])`` de-skews a rotating scan (the sweep
    starts at beam 0 and ends at the stamp, one beam every ``period_s / B``; ``direction``
    +1, the default, ccw: in index order, beam i at ``dt_i = -(B - 1 - i) / B * period_s``;
    -1, cw: beams 0, B-1, ..., 1, beam i at the time position ``p_i = (B - i) mod B``,
    ``dt_i = -(B - 1 - p_i) / B * period_s``, see :func:`beam_time_positions`): with the
    body velocity ``v = (vx, vy)`` [m/s] in the body frame at the stamp and the yaw rate
    ``omega`` [rad/s], constant over the revolution, the robot at beam i was at
    ``v dt_i`` turned by ``omega dt_i`` (for a constant global velocity ``V``,
    ``v = Rot(-theta) V``), so the beam's point in the stamp's body frame is
    ``v dt_i + Rot(omega dt_i) b_i``. None (or period 0): as taken."""
    r = np.asarray(scan.ranges, dtype=float).reshape(-1)
    bx, by, n_invalid = _points(r, _cached_trig(trig, r.shape[0], scan), scan, sweep)
    pts = np.empty((bx.shape[0], 2))
    pts[:, 0] = bx
    pts[:, 1] = by
    return pts, n_invalid


def _cached_trig(trig: dict[tuple, tuple[np.ndarray, np.ndarray]] | None, n: int,
                 scan: ScanLike) -> tuple[np.ndarray, np.ndarray]:
    """The beams' cos/sin of ``scan``'s geometry (:func:`_beam_trig`), from the cache
    ``trig`` (None: computed)."""
    key = (n, float(scan.angle_min), float(scan.angle_increment), float(scan.mount_yaw))
    cs = None if trig is None else trig.get(key)
    if cs is None:
        cs = _beam_trig(*key)
        if trig is not None:
            if len(trig) > 8:
                trig.clear()
            trig[key] = cs
    return cs


def _points(r: np.ndarray, cs: tuple[np.ndarray, np.ndarray], scan: ScanLike,
            sweep: Sequence[float] | None) -> tuple[np.ndarray, np.ndarray, int]:
    """:func:`scan_to_body_points`'s points as two arrays (x, y), compiled
    (:func:`mwomr_hil.estimation._kernels.scan_points`)."""
    vx = vy = w = period = 0.0
    cw = False
    if sweep is not None and sweep[3] > 0.0:
        vx, vy, w, period = (float(v) for v in sweep[:4])
        cw = bool(len(sweep) > 4 and sweep[4] < 0)
    return kern.scan_points(np.ascontiguousarray(r, dtype=float), cs[0], cs[1],
                            max(float(scan.range_min), 1e-9), float(scan.range_max),
                            float(scan.mount_xy[0]), float(scan.mount_xy[1]), vx, vy, w,
                            period, cw)


class LidarLocalizer:
    """Point-to-line ICP of a scan against a :class:`RoomMap` (see the module docstring)."""

    def __init__(self, room: RoomMap, config: LocalizerConfig | None = None) -> None:
        self.room = room
        self.cfg = config if config is not None else LocalizerConfig()
        seg = room.segments
        a = seg[:, 0:2]  # (S, 2) segment start [m]
        e = seg[:, 2:4] - seg[:, 0:2]  # (S, 2) direction
        len2 = np.einsum("ij,ij->i", e, e)  # (S,) squared length [m^2]
        ln = np.sqrt(len2)
        n = np.stack([-e[:, 1] / ln, e[:, 0] / ln], axis=1)  # (S, 2) unit normals
        #: the compiled fit's map (_kernels.associate_moments): rows [a_x, a_y, e_x, e_y,
        #: 1/|e|^2] and [n_x, n_y, n . a]
        self._seg = np.ascontiguousarray(np.column_stack([a, e, 1.0 / len2]))
        self._nrm = np.ascontiguousarray(np.column_stack([n, np.einsum("ij,ij->i", n, a)]))
        kern.warm_up()
        self.n_fits = 0
        self.n_rejected = 0
        self._trig: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    def fit(self, scan: ScanLike, prior: Sequence[float],
            sweep: Sequence[float] | None = None) -> ScanFit:
        """Fit ``scan`` starting from ``prior`` = [x, y, theta] [m, m, rad]; ``sweep``: the
        de-skew of a rotating scan (:func:`scan_to_body_points`)."""
        r = np.asarray(scan.ranges, dtype=float).reshape(-1)
        bx, by, n_invalid = _points(r, _cached_trig(self._trig, r.shape[0], scan), scan, sweep)
        return self._fit(bx, by, prior, n_invalid)

    def fit_points(self, pts: np.ndarray, prior: Sequence[float], n_invalid: int = 0) -> ScanFit:
        """Fit body-frame points (N, 2) [m] starting from ``prior``."""
        pts = np.asarray(pts, dtype=float).reshape(-1, 2)
        return self._fit(pts[:, 0].copy(), pts[:, 1].copy(), prior, n_invalid)

    def _fit(self, bx: np.ndarray, by: np.ndarray, prior: Sequence[float],
             n_invalid: int) -> ScanFit:
        """Fit the body-frame points (bx, by) [m] (contiguous) starting from ``prior``."""
        c = self.cfg
        self.n_fits += 1
        prior = np.asarray(prior, dtype=float).reshape(3)
        n = int(bx.shape[0])

        def reject(code: str, reason: str, **kw: Any) -> ScanFit:
            self.n_rejected += 1
            cov = kw.pop("cov", None)
            return ScanFit(False, kw.pop("pose", prior.copy()),
                           np.full((3, 3), np.nan) if cov is None else cov,
                           kw.pop("rms", math.nan), kw.pop("frac", 0.0), n, n_invalid,
                           kw.pop("n_in", 0), kw.pop("it", 0), kw.pop("info", 0.0), reason,
                           code)

        x, y, th = prior.tolist()
        isf = math.isfinite
        if not (isf(x) and isf(y) and isf(th)):
            return reject("non_finite_prior", "non-finite prior")
        if n < c.min_points:
            return reject("too_few_points", f"too few valid beams ({n} < {c.min_points})")
        # The Gauss-Newton loop and the figures at the solution, compiled
        # (mwomr_hil.estimation._kernels.fit_scan). Association is redone only when the pose
        # has moved by more than reassoc_xy / reassoc_theta since the last one (Gauss-Newton
        # on fixed lines converges in one or two steps; the nearest-segment search is the
        # expensive part). With the lines and the Huber weights w fixed at an association,
        # every Gauss-Newton step is exact in closed form from 15 weighted moments of the
        # points: with alpha_i = n_i . b_i, gamma_i = n_i x b_i = n_y b_x - n_x b_y and
        # k_i = n_i . a_j, the residual is r_i = n_x x + n_y y + cos(th) alpha_i +
        # sin(th) gamma_i - k_i, and its theta derivative -sin(th) alpha_i + cos(th) gamma_i.
        # At the solution the points are re-associated with the final gate (a point near a
        # corner may now be nearer the other wall).
        out, x, y, th, it, converged, m, rms, info, cov, cov_ok = kern.fit_scan(
            bx, by, self._seg, self._nrm, x, y, th, int(c.max_iterations), float(c.tol_xy),
            float(c.tol_theta), float(c.gate_max), float(c.gate_min), float(c.gate_sigmas),
            float(c.huber), float(c.reassoc_xy), float(c.reassoc_theta), int(c.min_points),
            float(c.sigma_floor), float(c.cov_scale))
        if out == kern.FIT_TOO_FEW:
            return reject("too_few_points",
                          f"too few associated points ({m} < {c.min_points})", it=it)
        if out == kern.FIT_SINGULAR:
            return reject("degenerate", "singular normal equations (degenerate geometry)",
                          it=it)
        pose = np.array([x, y, th])
        if out == kern.FIT_NO_INLIERS:
            return reject("no_inliers", "no inliers at the solution", pose=pose, it=it)
        frac = m / n
        kw = dict(pose=pose, cov=cov, rms=rms, frac=frac, n_in=m, it=it, info=info)
        if not converged:
            return reject("not_converged", f"not converged in {c.max_iterations} iterations",
                          **kw)
        if info < c.min_information:
            return reject("degenerate", f"degenerate geometry (information {info:.3g} < "
                          f"{c.min_information})", **kw)
        if frac < c.min_inlier_fraction:
            return reject("low_inlier_fraction",
                          f"inlier fraction {frac:.2f} < {c.min_inlier_fraction}", **kw)
        if rms > c.max_rms:
            return reject("high_rms",
                          f"RMS residual {rms * 1e3:.1f} mm > {c.max_rms * 1e3:.1f} mm", **kw)
        jump_xy = math.hypot(x - prior[0], y - prior[1])
        jump_th = abs(th - prior[2])
        if jump_xy > c.max_jump_xy or jump_th > c.max_jump_theta:
            return reject("jump", f"moved {jump_xy:.3f} m / {math.degrees(jump_th):.1f} deg "
                          "from the prior (max_jump)", **kw)
        if not cov_ok:
            return reject("non_finite_covariance", "non-finite covariance", **kw)
        return ScanFit(True, pose, cov, rms, frac, n, n_invalid, m, it, info, "")
