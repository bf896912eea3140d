"""The EKF's arithmetic, compiled (numba): prediction, the Kalman correction, the odometry +
gyro update of every control step, the estimate a step publishes, and the per-point work of
the scan fit (association to the map's segments and the Gauss-Newton moments).

Why compiled: the filter is 7 states; in numpy every product is a call of about a
microsecond whatever its size, and the odometry + gyro update of one step took about 20
such calls (20 us in process, several times that inside a node process that has just woken
up, on the lockstep step's path: docs/performance.md section 5f). The same arithmetic in
loops compiled by numba takes about a microsecond, and the step's estimate leaves that
much sooner.

The formulas are the ones :mod:`mwomr_hil.estimation.ekf` documents (F, Q, the odometry
``h(X)`` of Eqs. 1-3, the Joseph form); the floats differ from numpy's in the last bits
(BLAS sums in another order). Every function takes and returns float64 arrays and never
modifies its inputs (the filter's history keeps references to its states).

Compiled on first use and cached next to this file (numba ``cache=True``; where that
directory is not writable, numba's user cache): :func:`warm_up` compiles or loads every
kernel, so that the first trial step does not pay for it.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
from numba import njit

__all__ = ["predict", "pose_output", "innovate", "correct", "odom_gyro", "step_odom_gyro", "pose_fix",
           "scan_points", "associate_moments",
           "refresh_moments", "final_moments", "fit_scan", "warm_up",
           "OG_BOTH", "OG_ODOM", "OG_GYRO", "OG_GATED", "OG_INVALID"]

#: :func:`odom_gyro`'s outcome: both blocks fused, the odometry block alone, the gyro row
#: alone, both gated, invalid (a singular or non-positive innovation covariance, non-finite
#: distances)
OG_BOTH, OG_ODOM, OG_GYRO, OG_GATED, OG_INVALID = 0, 1, 2, 3, 4

_OPTS = dict(nogil=True, error_model="numpy")
_uncached: list[str] = []  # kernels numba found no writable cache directory for


def _jit(fn: Any) -> Any:
    """``numba.njit`` with the compiled code cached on disk (next to this file, else numba's
    user cache); where neither is writable numba refuses ``cache=True`` when the function is
    decorated, so the kernel is compiled in each process instead (a warning, once, says how
    to give it a cache: ``NUMBA_CACHE_DIR``)."""
    try:
        return njit(cache=True, **_OPTS)(fn)
    except RuntimeError as exc:  # "cannot cache function ...: no locator available"
        if not _uncached:
            warnings.warn(f"numba cannot cache the estimator's compiled kernels ({exc}); each "
                          "process compiles them again (about 8 s). Set NUMBA_CACHE_DIR to a "
                          "writable directory.", RuntimeWarning, stacklevel=2)
        _uncached.append(fn.__name__)
        return njit(cache=False, **_OPTS)(fn)


@_jit
def predict(x, P, dt, qa, qw, qb):  # pragma: no cover (compiled; tested through its results)
    """``x' = F x``, ``P' = F P F^T + Q`` with ``F = [[I3, dt I3, 0], [0, I3, 0], [0, 0, 1]]``
    and the white-acceleration Q of the module docstring of :mod:`..ekf` (densities qa for
    x and y, qw for theta, qb for the bias walk, all squared). P' is exactly symmetric (its
    upper triangle is computed and mirrored)."""
    n = 7
    xn = x.copy()
    xn[0] += dt * x[3]
    xn[1] += dt * x[4]
    xn[2] += dt * x[5]
    A = P.copy()  # F P: rows 0..2 += dt rows 3..5
    for i in range(3):
        for j in range(n):
            A[i, j] += dt * P[i + 3, j]
    Pn = np.empty((n, n))
    for i in range(n):  # (F P) F^T: columns 0..2 += dt columns 3..5
        for j in range(i, n):
            v = A[i, j] + dt * A[i, j + 3] if j < 3 else A[i, j]
            Pn[i, j] = v
    d2, d3 = dt * dt / 2.0, dt * dt * dt / 3.0
    for i in range(3):
        q = qw if i == 2 else qa
        Pn[i, i] += q * d3
        Pn[i, i + 3] += q * d2
        Pn[i + 3, i + 3] += q * dt
    Pn[6, 6] += qb * dt
    for i in range(n):
        for j in range(i):
            Pn[i, j] = Pn[j, i]
    return xn, Pn


@_jit
def pose_output(x, P, dt, qa, qw):  # pragma: no cover
    """The pose, global velocity and pose covariance of :func:`predict` over ``dt``, without
    the rest of the prediction: ``(x[0:3] + dt x[3:6], x[3:6], (F P F^T + Q)[0:3, 0:3])``."""
    pose = np.empty(3)
    vel = np.empty(3)
    for i in range(3):
        pose[i] = x[i] + dt * x[i + 3]
        vel[i] = x[i + 3]
    C = np.empty((3, 3))
    for i in range(3):
        for j in range(i, 3):
            v = (P[i, j] + dt * P[i + 3, j]) + dt * (P[i, j + 3] + dt * P[i + 3, j + 3])
            C[i, j] = v
            C[j, i] = v
    d3 = dt * dt * dt / 3.0
    C[0, 0] += qa * d3
    C[1, 1] += qa * d3
    C[2, 2] += qw * d3
    return pose, vel, C


@_jit
def _inv_spd(S):  # pragma: no cover
    """Inverse of a small symmetric positive definite matrix by Cholesky; (inverse, True),
    or (garbage, False) if it is not positive definite or not finite."""
    m = S.shape[0]
    L = np.zeros((m, m))
    for j in range(m):
        s = S[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not (s > 0.0) or not math.isfinite(s):
            return L, False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, m):
            t = S[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / d
    Li = np.zeros((m, m))  # L^-1, lower triangular
    for j in range(m):
        Li[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, m):
            t = 0.0
            for k in range(j, i):
                t -= L[i, k] * Li[k, j]
            Li[i, j] = t / L[i, i]
    Si = np.empty((m, m))  # S^-1 = L^-T L^-1, symmetric
    for i in range(m):
        for j in range(i, m):
            t = 0.0
            for k in range(j, m):
                t += Li[k, i] * Li[k, j]
            Si[i, j] = t
            Si[j, i] = t
    return Si, True


@_jit
def innovate(P, H, R, nu):  # pragma: no cover
    """``P H^T``, ``S^-1`` of ``S = H P H^T + R`` and ``d^2 = nu^T S^-1 nu``; ``ok`` False
    if S is not positive definite or d^2 not finite."""
    m = H.shape[0]
    n = P.shape[0]
    PHt = np.zeros((n, m))
    for i in range(n):
        for r in range(m):
            t = 0.0
            for k in range(n):
                t += P[i, k] * H[r, k]
            PHt[i, r] = t
    S = np.empty((m, m))
    for a in range(m):
        for b in range(a, m):
            t = 0.0
            for k in range(n):
                t += H[a, k] * PHt[k, b]
            t += 0.5 * (R[a, b] + R[b, a])
            S[a, b] = t
            S[b, a] = t
    Si, ok = _inv_spd(S)
    d2 = math.nan
    if ok:
        d2 = 0.0
        for a in range(m):
            for b in range(m):
                d2 += nu[a] * Si[a, b] * nu[b]
        ok = math.isfinite(d2)
    return PHt, Si, d2, ok


@_jit
def _mm(A, B, transpose_b):  # pragma: no cover
    """``A B`` (or ``A B^T``) of small matrices, by loops."""
    n, k = A.shape
    m = B.shape[0] if transpose_b else B.shape[1]
    C = np.empty((n, m))
    for i in range(n):
        for j in range(m):
            t = 0.0
            for r in range(k):
                t += A[i, r] * (B[j, r] if transpose_b else B[r, j])
            C[i, j] = t
    return C


@_jit
def correct(x, P, H, R, nu, PHt, Si):  # pragma: no cover
    """The Kalman correction with the gain ``K = P H^T S^-1``: ``x + K nu`` and the Joseph
    form ``(I - K H) P (I - K H)^T + K R K^T``, symmetric and positive semi-definite by
    construction even with rounding errors (Bucy & Joseph 1968); returned symmetrised."""
    n = P.shape[0]
    K = _mm(PHt, Si, False)
    xn = x.copy()
    xn += _mm(K, nu.reshape(-1, 1), False)[:, 0]
    A = -_mm(K, H, False)  # I - K H
    for i in range(n):
        A[i, i] += 1.0
    C = _mm(_mm(A, P, False), A, True)
    C += _mm(_mm(K, R, False), K, True)
    Pn = np.empty((n, n))
    for i in range(n):
        for j in range(i, n):
            v = 0.5 * (C[i, j] + C[j, i])
            Pn[i, j] = v
            Pn[j, i] = v
    return xn, Pn


@_jit
def odom_gyro(x, P, z, R, gate, gate2):  # pragma: no cover
    """One update of a full odometry measurement ``z[0:3] = [xdot_b, ydot_b, thetadot]``
    (``h = [Theta(theta)^T [vx, vy], omega]``, Eqs. 1-3) and a gyro rate ``z[3]``
    (``h = omega + b_g``) of the same stamp, ``R = blockdiag(R_odom, r_g)`` (4 x 4).

    Each block is gated on its own marginal Mahalanobis distance (``d2_odom`` on
    ``S[0:3, 0:3]`` against ``gate``, ``d2_gyro = nu_g^2 / S[3, 3]`` against ``gate2``); the
    blocks that pass are fused in one correction. Returns ``(outcome, d2_odom, x', P')``
    with outcome one of the ``OG_*`` codes (x', P' are the inputs unless fused)."""
    th, vx, vy, w, b = x[2], x[3], x[4], x[5], x[6]
    c, s = math.cos(th), math.sin(th)
    vxb = c * vx + s * vy
    vyb = -s * vx + c * vy
    H = np.zeros((4, 7))
    H[0, 2] = vyb  # d vxb / d theta = -s vx + c vy
    H[0, 3] = c
    H[0, 4] = s
    H[1, 2] = -vxb  # d vyb / d theta = -c vx - s vy
    H[1, 3] = -s
    H[1, 4] = c
    H[2, 5] = 1.0
    H[3, 5] = 1.0
    H[3, 6] = 1.0
    nu = np.empty(4)
    nu[0] = z[0] - vxb
    nu[1] = z[1] - vyb
    nu[2] = z[2] - w
    nu[3] = z[3] - w - b
    PHt, Si, d2, ok = innovate(P, H[0:3], R[0:3, 0:3], nu[0:3])  # the odometry block
    if not ok:
        return OG_INVALID, d2, x, P
    sg = R[3, 3]  # S_gg = P_55 + 2 P_56 + P_66 + r_g
    sg += P[5, 5] + P[5, 6] + P[6, 5] + P[6, 6]
    if not sg > 0.0:
        return OG_INVALID, d2, x, P
    d2g = nu[3] * nu[3] / sg
    if not math.isfinite(d2g):
        return OG_INVALID, d2, x, P
    ok_o, ok_g = d2 <= gate, d2g <= gate2
    if ok_o and ok_g:
        PHt, Si, _, ok = innovate(P, H, R, nu)
        if not ok:
            return OG_INVALID, d2, x, P
        xn, Pn = correct(x, P, H, R, nu, PHt, Si)
        return OG_BOTH, d2, xn, Pn
    if ok_o:
        xn, Pn = correct(x, P, H[0:3], R[0:3, 0:3], nu[0:3], PHt, Si)
        return OG_ODOM, d2, xn, Pn
    if ok_g:
        PHt, Si, _, ok = innovate(P, H[3:4], R[3:4, 3:4], nu[3:4])
        if not ok:
            return OG_INVALID, d2, x, P
        xn, Pn = correct(x, P, H[3:4], R[3:4, 3:4], nu[3:4], PHt, Si)
        return OG_GYRO, d2, xn, Pn
    return OG_GATED, d2, x, P


@_jit
def step_odom_gyro(x, P, dt, qa, qw, qb, z0, z1, z2, zg, r00, r01, r02, r11, r12, r22, rg,
                   gate, gate2, out_dt):  # pragma: no cover
    """Every control step's update in one call: :func:`predict` over ``dt`` (none if
    ``dt <= 0``), :func:`odom_gyro` with ``z = (z0, z1, z2, zg)`` and ``R =
    blockdiag([[r00, r01, r02], [r01, r11, r12], [r02, r12, r22]], rg)``, and, if
    ``out_dt > 0``, the step's estimate :func:`pose_output` ``out_dt`` after the
    measurement, flat: ``(pose 3, velocity 3, pose covariance 9)``.

    Returns ``(outcome, d2_odom, x', P', estimate)``; x', P' are the predicted state unless
    fused; the estimate is empty if ``out_dt <= 0``.

    The usual outcome (both blocks pass their gates) is written out for the 7 states and 4
    rows with H's zeros left out (H has nonzeros in columns 2-6 only): the same formulas as
    :func:`odom_gyro` (the marginal gates, ``S^-1`` by Cholesky, ``K = P H^T S^-1``, the
    Joseph form), in fewer operations and temporaries. Floats, not arrays, for z and R. (In
    a node process that has just woken up, its caches taken by the other processes, every
    array built and every line of code run costs main-memory reads: this path was 3-4x its
    in-process time there.)"""
    if dt > 0.0:
        x, P = predict(x, P, dt, qa, qw, qb)
    th, vx, vy, w, b = x[2], x[3], x[4], x[5], x[6]
    c, s = math.cos(th), math.sin(th)
    vxb = c * vx + s * vy
    vyb = -s * vx + c * vy
    # H rows: [0, 0, vyb, c, s, 0, 0], [0, 0, -vxb, -s, c, 0, 0], e5, e5 + e6
    h = np.empty((4, 5))  # H[:, 2:7]
    h[0, 0], h[0, 1], h[0, 2], h[0, 3], h[0, 4] = vyb, c, s, 0.0, 0.0
    h[1, 0], h[1, 1], h[1, 2], h[1, 3], h[1, 4] = -vxb, -s, c, 0.0, 0.0
    h[2, 0], h[2, 1], h[2, 2], h[2, 3], h[2, 4] = 0.0, 0.0, 0.0, 1.0, 0.0
    h[3, 0], h[3, 1], h[3, 2], h[3, 3], h[3, 4] = 0.0, 0.0, 0.0, 1.0, 1.0
    nu = np.empty(4)
    nu[0] = z0 - vxb
    nu[1] = z1 - vyb
    nu[2] = z2 - w
    nu[3] = zg - w - b
    PHt = np.empty((7, 4))
    for i in range(7):
        for a in range(4):
            t = 0.0
            for j in range(5):
                t += P[i, j + 2] * h[a, j]
            PHt[i, a] = t
    S = np.empty((4, 4))
    for a in range(4):
        for bb in range(a, 4):
            t = 0.0
            for j in range(5):
                t += h[a, j] * PHt[j + 2, bb]
            S[a, bb] = t
    S[0, 0] += r00
    S[0, 1] += r01
    S[0, 2] += r02
    S[1, 1] += r11
    S[1, 2] += r12
    S[2, 2] += r22
    S[3, 3] += rg
    for a in range(4):
        for bb in range(a):
            S[a, bb] = S[bb, a]
    # S^-1 for the update, and the odometry block's gate on S_oo^-1 (factorised on its own)
    Si, ok = _inv_spd(S)
    So, ok_o3 = _inv_spd(S[0:3, 0:3])
    if not ok_o3 or not S[3, 3] > 0.0:
        return OG_INVALID, math.nan, x, P, np.empty(0)
    d2 = 0.0
    for a in range(3):
        for bb in range(3):
            d2 += nu[a] * So[a, bb] * nu[bb]
    d2g = nu[3] * nu[3] / S[3, 3]
    if not (math.isfinite(d2) and math.isfinite(d2g)):
        return OG_INVALID, d2, x, P, np.empty(0)
    if not (d2 <= gate and d2g <= gate2 and ok):  # one block alone, or none: the general way
        R = np.zeros((4, 4))
        R[0, 0], R[0, 1], R[0, 2] = r00, r01, r02
        R[1, 0], R[1, 1], R[1, 2] = r01, r11, r12
        R[2, 0], R[2, 1], R[2, 2] = r02, r12, r22
        R[3, 3] = rg
        z = np.empty(4)
        z[0], z[1], z[2], z[3] = z0, z1, z2, zg
        code, d2, xn, Pn = odom_gyro(x, P, z, R, gate, gate2)
    else:
        code = OG_BOTH
        K = np.empty((7, 4))  # P H^T S^-1
        xn = x.copy()
        for i in range(7):
            for bb in range(4):
                t = 0.0
                for a in range(4):
                    t += PHt[i, a] * Si[a, bb]
                K[i, bb] = t
            t = 0.0
            for a in range(4):
                t += K[i, a] * nu[a]
            xn[i] += t
        A = np.empty((7, 5))  # columns 2-6 of I - K H (the others are the identity's)
        for i in range(7):
            for j in range(5):
                t = 1.0 if i == j + 2 else 0.0
                for a in range(4):
                    t -= K[i, a] * h[a, j]
                A[i, j] = t
        B = np.empty((7, 7))  # (I - K H) P
        for i in range(7):
            for j in range(7):
                t = P[i, j] if i < 2 else 0.0
                for q in range(5):
                    t += A[i, q] * P[q + 2, j]
                B[i, j] = t
        KR = np.empty((7, 4))
        for i in range(7):
            KR[i, 0] = K[i, 0] * r00 + K[i, 1] * r01 + K[i, 2] * r02
            KR[i, 1] = K[i, 0] * r01 + K[i, 1] * r11 + K[i, 2] * r12
            KR[i, 2] = K[i, 0] * r02 + K[i, 1] * r12 + K[i, 2] * r22
            KR[i, 3] = K[i, 3] * rg
        Pn = np.empty((7, 7))  # B (I - K H)^T + K R K^T, symmetrised
        C = np.empty((7, 7))
        for i in range(7):
            for j in range(7):
                t = B[i, j] if j < 2 else 0.0
                for q in range(5):
                    t += B[i, q + 2] * A[j, q]
                for a in range(4):
                    t += KR[i, a] * K[j, a]
                C[i, j] = t
        for i in range(7):
            for j in range(i, 7):
                v = 0.5 * (C[i, j] + C[j, i])
                Pn[i, j] = v
                Pn[j, i] = v
    if not out_dt > 0.0:
        return code, d2, xn, Pn, np.empty(0)
    est = np.empty(15)
    d3 = out_dt * out_dt * out_dt / 3.0
    for i in range(3):  # pose_output's floats
        est[i] = xn[i] + out_dt * xn[i + 3]
        est[i + 3] = xn[i + 3]
        for j in range(i, 3):
            v = (Pn[i, j] + out_dt * Pn[i + 3, j]) + out_dt * (Pn[i, j + 3]
                                                              + out_dt * Pn[i + 3, j + 3])
            est[6 + 3 * i + j] = v
            est[6 + 3 * j + i] = v
    est[6] += qa * d3
    est[10] += qa * d3
    est[14] += qw * d3
    return code, d2, xn, Pn, est


@_jit
def pose_fix(x, P, nu0, nu1, nu2, R, gate):  # pragma: no cover
    """A lidar fix of all three pose components (``H = [I3, 0]``): innovation ``nu`` (the
    heading's wrapped by the caller), gated on ``d^2 = nu^T S^-1 nu`` against ``gate``,
    then :func:`correct`. Returns ``(outcome, d2, x', P')``: outcome 0 fused, 1 gated (x, P
    returned), 2 invalid (S not positive definite, d^2 not finite)."""
    H = np.zeros((3, 7))
    H[0, 0] = H[1, 1] = H[2, 2] = 1.0
    nu = np.empty(3)
    nu[0], nu[1], nu[2] = nu0, nu1, nu2
    PHt, Si, d2, ok = innovate(P, H, R, nu)
    if not ok:
        return 2, d2, x, P
    if d2 > gate:
        return 1, d2, x, P
    xn, Pn = correct(x, P, H, R, nu, PHt, Si)
    return 0, d2, xn, Pn


# ------------------------------------------------------------------ scan fit (lidar_loc)

@_jit
def scan_points(r, cb, sb, rmin, rmax, mx, my, vx, vy, w, period, cw):  # pragma: no cover
    """The valid beams of a scan as body-frame points ``(bx, by)`` and the number of invalid
    beams (lidar_loc.scan_to_body_points, which documents the de-skew): a beam is valid if
    its range is finite and within ``[rmin, rmax]``; point ``m + r (cos, sin)`` of its
    bearing (``cb``, ``sb``); with ``period > 0`` moved to the stamp's body frame by the
    motion ``(vx, vy, w)`` over its time offset ``dt = (p - (n - 1)) period / n``, p its time
    position (``i``, or ``(n - i) mod n`` for a clockwise sweep)."""
    n = r.shape[0]
    cnt = 0
    for i in range(n):
        ri = r[i]
        if math.isfinite(ri) and ri >= rmin and ri <= rmax:
            cnt += 1
    bx = np.empty(cnt)
    by = np.empty(cnt)
    k = 0
    for i in range(n):
        ri = r[i]
        if not (math.isfinite(ri) and ri >= rmin and ri <= rmax):
            continue
        px = mx + ri * cb[i]
        py = my + ri * sb[i]
        if period > 0.0:
            pos = (n - i) % n if cw else i
            dt = (pos - (n - 1)) * (period / n)
            a = w * dt
            ca, sa = math.cos(a), math.sin(a)
            px, py = ca * px - sa * py + vx * dt, sa * px + ca * py + vy * dt
        bx[k] = px
        by[k] = py
        k += 1
    return bx, by, n - cnt


@_jit
def _nearest(px, py, seg):  # pragma: no cover
    """The nearest segment of world point (px, py) and its squared point-to-segment
    distance; ``seg`` (S, 5) rows ``[a_x, a_y, e_x, e_y, 1/|e|^2]`` (start, direction)."""
    best = 0
    bd = math.inf
    for j in range(seg.shape[0]):
        wx = px - seg[j, 0]
        wy = py - seg[j, 1]
        ex, ey = seg[j, 2], seg[j, 3]
        u = (wx * ex + wy * ey) * seg[j, 4]
        u = min(max(u, 0.0), 1.0)  # the projection clamped to the segment's ends
        wx -= u * ex
        wy -= u * ey
        d = wx * wx + wy * wy
        if d < bd:
            bd = d
            best = j
    return best, bd


@_jit
def _moments(M, w):  # pragma: no cover
    """``sum_i w_i M_i M_i^T`` (5 x 5) of the columns of M (5, N)."""
    mo = np.zeros((5, 5))
    n = M.shape[1]
    for i in range(n):
        wi = w[i]
        if wi == 0.0:
            continue
        for a in range(5):
            va = wi * M[a, i]
            for b in range(a, 5):
                mo[a, b] += va * M[b, i]
    for a in range(5):
        for b in range(a):
            mo[a, b] = mo[b, a]
    return mo


@_jit
def _huber(ar, inl, h):  # pragma: no cover
    """Huber weights of the absolute residuals ``ar``, zero outside ``inl``:
    ``min(h / max(|r|, 1e-12), 1)``."""
    n = ar.shape[0]
    w = np.zeros(n)
    for i in range(n):
        if inl[i]:
            w[i] = min(h / max(ar[i], 1e-12), 1.0)
    return w


@_jit
def _associate(x, y, th, bx, by, seg, nrm):  # pragma: no cover
    """Points (bx, by) in the body frame placed at pose (x, y, th), each associated with its
    nearest segment: ``M`` (5, N), the columns ``(n_x, n_y, n . b, n x b, n . a)`` of the
    residual ``r = (x, y, cos th, sin th, -1) . M`` (``nrm`` (S, 3) rows ``[n_x, n_y, n . a]``),
    the signed residuals r and the distances to the segments."""
    n = bx.shape[0]
    ct, st = math.cos(th), math.sin(th)
    M = np.empty((5, n))
    r = np.empty(n)
    dist = np.empty(n)
    for i in range(n):
        px = x + (ct * bx[i] - st * by[i])
        py = y + (st * bx[i] + ct * by[i])
        j, d2 = _nearest(px, py, seg)
        nx, ny, k = nrm[j, 0], nrm[j, 1], nrm[j, 2]
        M[0, i] = nx
        M[1, i] = ny
        M[2, i] = nx * bx[i] + ny * by[i]
        M[3, i] = ny * bx[i] - nx * by[i]
        M[4, i] = k
        r[i] = nx * px + ny * py - k
        dist[i] = math.sqrt(d2)
    return M, r, dist


@_jit
def associate_moments(x, y, th, bx, by, seg, nrm, gate, h):  # pragma: no cover
    """One association of the Gauss-Newton loop (lidar_loc.LidarLocalizer.fit_points):
    ``(m, mad, mo, M, inl)``: the number of inliers (distance < ``gate``), the median
    absolute residual of the inliers (nan if none), the Huber-weighted moments
    ``sum w M M^T``, M and the inlier mask."""
    M, r, dist = _associate(x, y, th, bx, by, seg, nrm)
    n = bx.shape[0]
    inl = dist < gate
    m = 0
    for i in range(n):
        if inl[i]:
            m += 1
    ar = np.abs(r)
    mad = math.nan
    if m > 0:
        sel = np.empty(m)
        k = 0
        for i in range(n):
            if inl[i]:
                sel[k] = ar[i]
                k += 1
        sel.sort()
        mad = sel[(m - 1) // 2] if m % 2 == 1 else (sel[m // 2 - 1] + sel[m // 2]) / 2.0
    w = _huber(ar, inl, h)
    return m, mad, _moments(M, w), M, inl


@_jit
def refresh_moments(x, y, th, M, inl, h):  # pragma: no cover
    """The Huber-weighted moments at a new pose with the association kept (IRLS)."""
    n = M.shape[1]
    ct, st = math.cos(th), math.sin(th)
    ar = np.empty(n)
    for i in range(n):
        ar[i] = abs(x * M[0, i] + y * M[1, i] + ct * M[2, i] + st * M[3, i] - M[4, i])
    return _moments(M, _huber(ar, inl, h))


@_jit
def final_moments(x, y, th, bx, by, seg, nrm, gate, h):  # pragma: no cover
    """The association at the solution: ``(m, mi, mw)``, the number of inliers, their
    moments ``sum M M^T`` and the Huber-weighted ones."""
    M, r, dist = _associate(x, y, th, bx, by, seg, nrm)
    inl = dist < gate
    m = 0
    ones = np.zeros(bx.shape[0])
    for i in range(bx.shape[0]):
        if inl[i]:
            m += 1
            ones[i] = 1.0
    return m, _moments(M, ones), _moments(M, _huber(np.abs(r), inl, h))


@_jit
def _solve3(H00, H01, H02, H11, H12, H22, g0, g1, g2):  # pragma: no cover
    """``H^-1 g`` of a symmetric 3x3 by its adjugate; ``ok`` False if singular."""
    A, B, C = H11 * H22 - H12 * H12, H02 * H12 - H01 * H22, H01 * H12 - H02 * H11
    det = H00 * A + H01 * B + H02 * C
    if not (det != 0.0 and math.isfinite(det)):
        return 0.0, 0.0, 0.0, False
    E, F, I = H00 * H22 - H02 * H02, H01 * H02 - H00 * H12, H00 * H11 - H01 * H01  # noqa: E741
    r = 1.0 / det
    return ((A * g0 + B * g1 + C * g2) * r, (B * g0 + E * g1 + F * g2) * r,
            (C * g0 + F * g1 + I * g2) * r, True)


@_jit
def _min_eig3(a, b, c, e, f, i):  # pragma: no cover
    """Smallest eigenvalue of the symmetric ``[[a, b, c], [b, e, f], [c, f, i]]`` (closed
    form: O. K. Smith, "Eigenvalues of a symmetric 3 x 3 matrix", CACM 4(4), 1961)."""
    p1 = b * b + c * c + f * f
    q = (a + e + i) / 3.0
    if p1 == 0.0:  # diagonal
        return min(a, min(e, i))
    a0, e0, i0 = a - q, e - q, i - q
    p2 = a0 * a0 + e0 * e0 + i0 * i0 + 2.0 * p1
    p = math.sqrt(p2 / 6.0)
    det = (a0 * (e0 * i0 - f * f) - b * (b * i0 - f * c) + c * (b * f - e0 * c)) / (p * p * p)
    r = min(1.0, max(-1.0, det / 2.0))
    phi = math.acos(r) / 3.0
    return q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)


@_jit
def _normal(mo, ct, st):  # pragma: no cover
    """The Gauss-Newton normal matrix ``sum w J J^T`` (its upper triangle H00, H01, H02,
    H11, H12, H22) from the moments at heading (cos, sin): ``J = T M`` with
    ``T = [e_x; e_y; (0, 0, -sin th, cos th, 0)]``."""
    h02 = -st * mo[0, 2] + ct * mo[0, 3]
    h12 = -st * mo[1, 2] + ct * mo[1, 3]
    h22 = st * st * mo[2, 2] - 2.0 * st * ct * mo[2, 3] + ct * ct * mo[3, 3]
    return mo[0, 0], mo[0, 1], h02, mo[1, 1], h12, h22


#: fit_scan's outcomes: ran to the end (the caller judges its quality), too few associated
#: points in an iteration, singular normal equations, no inliers at the solution
FIT_DONE, FIT_TOO_FEW, FIT_SINGULAR, FIT_NO_INLIERS = 0, 1, 2, 3


@_jit
def fit_scan(bx, by, seg, nrm, x, y, th, max_iterations, tol_xy, tol_theta, gate_max,
             gate_min, gate_sigmas, huber, reassoc_xy, reassoc_theta, min_points,
             sigma_floor, cov_scale):  # pragma: no cover
    """The Gauss-Newton point-to-line ICP of lidar_loc.LidarLocalizer.fit_points, from the
    prior ``(x, y, th)``, and the fit's figures (the caller applies the acceptance tests).

    Per iteration: re-associate (:func:`associate_moments`) when the pose has moved more
    than ``reassoc_xy`` / ``reassoc_theta`` since the last association (then the next gate
    is ``clip(gate_sigmas 1.4826 MAD, gate_min, gate_max)``), else refresh the Huber
    weights at the new pose (IRLS); one Gauss-Newton step in closed form from the moments
    (residual ``r = n_x x + n_y y + cos th alpha + sin th gamma - k``); converged when the
    step is below ``tol`` and the weights were taken within 10 tol of the pose. At the
    solution: the final association with the last gate, the inliers' RMS residual, the
    smallest eigenvalue of ``J^T J / m``, and the covariance
    ``cov_scale max(rms, sigma_floor)^2 (sum w J J^T)^-1``.

    Returns ``(outcome, x, y, th, iterations, converged, m, rms, information, cov, cov_ok)``
    (``m``: associated points in the failing iteration for FIT_TOO_FEW, inliers at the
    solution otherwise)."""
    gate = gate_max
    converged = False
    it = 0
    ax = ay = ath = math.inf  # pose of the last association
    wx = wy = wth = math.inf  # pose of the last Huber weights
    cov = np.full((3, 3), math.nan)
    M = np.empty((5, 0))
    inl = np.zeros(0, dtype=np.bool_)
    mo = np.zeros((5, 5))
    for it in range(1, max_iterations + 1):
        if math.hypot(x - ax, y - ay) > reassoc_xy or abs(th - ath) > reassoc_theta:
            m, mad, mo, M, inl = associate_moments(x, y, th, bx, by, seg, nrm, gate, huber)
            if m < min_points:
                return FIT_TOO_FEW, x, y, th, it, False, m, math.nan, 0.0, cov, False
            gate = min(gate_max, max(gate_min, gate_sigmas * 1.4826 * mad))
            ax, ay, ath = x, y, th
            wx, wy, wth = x, y, th
        elif x != wx or y != wy or th != wth:  # refresh the weights at the new pose
            mo = refresh_moments(x, y, th, M, inl, huber)
            wx, wy, wth = x, y, th
        ct, st = math.cos(th), math.sin(th)
        H00, H01, H02, H11, H12, H22 = _normal(mo, ct, st)
        g0 = x * mo[0, 0] + y * mo[0, 1] + ct * mo[0, 2] + st * mo[0, 3] - mo[0, 4]
        g1 = x * mo[0, 1] + y * mo[1, 1] + ct * mo[1, 2] + st * mo[1, 3] - mo[1, 4]
        g2 = (x * H02 + y * H12 + (ct * ct - st * st) * mo[2, 3]
              + st * ct * (mo[3, 3] - mo[2, 2]) + st * mo[2, 4] - ct * mo[3, 4])
        d0, d1, d2, ok = _solve3(H00, H01, H02, H11, H12, H22, g0, g1, g2)
        if not ok:
            return FIT_SINGULAR, x, y, th, it, False, 0, math.nan, 0.0, cov, False
        x -= d0  # delta = -H^-1 g
        y -= d1
        th -= d2
        if math.hypot(d0, d1) < tol_xy and abs(d2) < tol_theta:
            # converged with these weights; done if they were taken (nearly) here
            if math.hypot(x - wx, y - wy) < 10.0 * tol_xy and abs(th - wth) < 10.0 * tol_theta:
                converged = True
                break
    m, mi, mw = final_moments(x, y, th, bx, by, seg, nrm, gate, huber)
    if m < 3:
        return FIT_NO_INLIERS, x, y, th, it, converged, m, math.nan, 0.0, cov, False
    ct, st = math.cos(th), math.sin(th)
    v = np.array((x, y, ct, st, -1.0))
    rr = 0.0  # sum r_i^2 over the inliers = v^T (sum M M^T) v
    for i in range(5):
        for j in range(5):
            rr += v[i] * mi[i, j] * v[j]
    rms = math.sqrt(max(rr, 0.0) / m)
    a, b, c, e, f, i = _normal(mi, ct, st)
    info = _min_eig3(a / m, b / m, c / m, e / m, f / m, i / m)  # of J^T J / m
    if not math.isfinite(info):
        info = 0.0
    a, b, c, e, f, i = _normal(mw, ct, st)
    A, B, C = e * i - f * f, c * f - b * i, b * f - c * e  # the adjugate of sum w J J^T
    det = a * A + b * B + c * C
    cov_ok = det != 0.0 and math.isfinite(det)
    if cov_ok:
        sd = max(rms, sigma_floor)
        sc = cov_scale * sd * sd / det
        E, F, I = a * i - c * c, b * c - a * f, a * e - b * b  # noqa: E741
        cov[0, 0], cov[0, 1], cov[0, 2] = A * sc, B * sc, C * sc
        cov[1, 0], cov[1, 1], cov[1, 2] = B * sc, E * sc, F * sc
        cov[2, 0], cov[2, 1], cov[2, 2] = C * sc, F * sc, I * sc
        for r in range(3):
            for q in range(3):
                cov_ok = cov_ok and math.isfinite(cov[r, q])
    return FIT_DONE, x, y, th, it, converged, m, rms, info, cov, cov_ok


_warm = False


def warm_up() -> None:
    """Compile (or load from the cache) every kernel for its float64 signature, once per
    process; the estimator calls it when it is built, before any trial step."""
    global _warm
    if _warm:
        return
    x = np.zeros(7)
    P = np.eye(7)
    xn, Pn = predict(x, P, 0.01, 1.0, 4.0, 1e-8)
    pose_output(xn, Pn, 0.01, 1.0, 4.0)
    odom_gyro(xn, Pn, np.zeros(4), np.eye(4), 1.0, 1.0)
    for out_dt in (0.005, -1.0):
        step_odom_gyro(xn, Pn, 0.01, 1.0, 4.0, 1e-8, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0,
                       0.0, 1.0, 1.0, 1.0, 1.0, out_dt)
    H = np.zeros((3, 7))
    H[0, 0] = H[1, 1] = H[2, 2] = 1.0
    PHt, Si, _, _ = innovate(Pn, H, np.eye(3), np.zeros(3))
    correct(xn, Pn, H, np.eye(3), np.zeros(3), PHt, Si)
    pose_fix(xn, Pn, 0.0, 0.0, 0.0, np.eye(3), 1.0)
    seg = np.array([[0.0, 0.0, 1.0, 0.0, 1.0]])
    nrm = np.array([[0.0, 1.0, 0.0]])
    b = np.zeros(3)
    for period in (0.0, 0.1):
        scan_points(b + 1.0, b, b, 0.1, 10.0, 0.0, 0.0, 0.0, 0.0, 0.0, period, False)
    _, _, _, M, inl = associate_moments(0.0, 0.0, 0.0, b, b, seg, nrm, 1.0, 0.01)
    refresh_moments(0.0, 0.0, 0.0, M, inl, 0.01)
    final_moments(0.0, 0.0, 0.0, b, b, seg, nrm, 1.0, 0.01)
    fit_scan(b, b, seg, nrm, 0.0, 0.0, 0.0, 2, 1e-5, 1e-5, 0.3, 0.03, 4.0, 0.015, 0.01,
             0.01, 3, 0.002, 2.0)
    _warm = True
