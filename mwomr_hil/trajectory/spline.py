"""C2 cubic splines in time (pure numpy), the curve behind the ``waypoints`` trajectory.

One :class:`CubicSpline` interpolates values ``y_0..y_{n-1}`` (one column per coordinate) at
strictly increasing knot times ``t_0..t_{n-1}``, with the value, first and second derivative
continuous at every knot (C2). Two end conditions:

* ``clamped``: zero first derivative at ``t_0`` and ``t_{n-1}`` (the robot starts and ends at
  rest); before ``t_0`` and after ``t_{n-1}`` the curve holds the end values (zero velocity
  and acceleration).
* ``periodic``: the knots are ``t_0..t_n`` with period ``T = t_n - t_0``, and
  ``y(t + T) = y(t) + drift`` (drift 0 for a closed path; a multiple of 2 pi for a heading
  that turns once per lap); value, velocity and acceleration repeat every lap.

Each piece is stored in power form about its left knot, ``c0 + c1 s + c2 s^2 + c3 s^3`` with
``s = t - t_i``, so the curve passes through ``y_i`` exactly at ``t_i`` (``c0 = y_i``).

The second derivatives ``m_i`` at the knots solve the usual moment equations
(e.g. de Boor, *A Practical Guide to Splines*, ch. IV):
``h_{i-1} m_{i-1} + 2 (h_{i-1} + h_i) m_i + h_i m_{i+1} = 6 (d_i - d_{i-1})`` with
``h_i = t_{i+1} - t_i`` and ``d_i = (y_{i+1} - y_i) / h_i``; clamped ends replace the first and
last rows by ``2 h_0 m_0 + h_0 m_1 = 6 d_0`` and ``h_{n-2} m_{n-2} + 2 h_{n-2} m_{n-1} =
-6 d_{n-2}``; the periodic case closes the rows cyclically. The systems are small (one row per
waypoint) and solved densely. A spline whose coefficients come out non-finite (a piece far
too short for the others) raises :class:`SplineOverflow`.
"""

from __future__ import annotations

import numpy as np


class SplineOverflow(ValueError):
    """The spline's coefficients are not finite (a piece far too short for the others, e.g.
    two points 1e-300 m apart on a 1 m path: the moment equations over- or underflow).
    ``piece`` is the shortest piece, the likely cause (piece i runs from knot i to i + 1)."""

    def __init__(self, piece: int, h: float, span: float) -> None:
        self.piece, self.h, self.span = piece, h, span
        super().__init__(f"the spline's coefficients are not finite: piece {piece} lasts "
                         f"{h:g} s of {span:g} s, too short for the others")


class CubicSpline:
    """C2 cubic spline through ``values`` (shape (n, k)) at ``knots`` (shape (n,), or (n+1,)
    for ``periodic``: the last knot is when the curve is back at ``values[0] + drift``)."""

    def __init__(self, knots: np.ndarray, values: np.ndarray, *, periodic: bool = False,
                 drift: np.ndarray | None = None) -> None:
        t = np.asarray(knots, dtype=float)
        y = np.asarray(values, dtype=float)
        if y.ndim == 1:
            y = y[:, None]
        n = len(y)
        if len(t) != n + (1 if periodic else 0):
            raise ValueError(f"{len(t)} knots for {n} values "
                             f"({'n + 1' if periodic else 'n'} needed)")
        h = np.diff(t)
        if not np.all(h > 0):
            raise ValueError("knot times must be strictly increasing")
        self.periodic = periodic
        self.knots = t
        self.period = float(t[-1] - t[0]) if periodic else 0.0
        self.drift = (np.zeros(y.shape[1]) if drift is None
                      else np.broadcast_to(np.asarray(drift, dtype=float), (y.shape[1],)).copy())
        ends = np.vstack([y, y[:1] + self.drift]) if periodic else y  # y_0 .. y_n (periodic)
        with np.errstate(all="ignore"):  # overflow is checked below, not warned about
            try:
                m = (self._periodic_moments if periodic else self._clamped_moments)(h, ends)
            except np.linalg.LinAlgError:  # singular in floating point: as non-finite
                m = np.full((len(h) if periodic else n, y.shape[1]), np.nan)
            if periodic:
                m = np.vstack([m, m[:1]])
            hh = h[:, None]
            # power form of piece i about t_i
            c1 = np.diff(ends, axis=0) / hh - hh * (2.0 * m[:-1] + m[1:]) / 6.0
            c3 = np.diff(m, axis=0) / (6.0 * hh)
        if not (np.isfinite(m).all() and np.isfinite(c1).all() and np.isfinite(c3).all()):
            i = int(np.argmin(h))
            raise SplineOverflow(i, float(h[i]), float(t[-1] - t[0]))
        self.end = ends
        self.c0 = ends[:-1]
        self.c1, self.c2, self.c3 = c1, 0.5 * m[:-1], c3

    @staticmethod
    def _clamped_moments(h: np.ndarray, y: np.ndarray) -> np.ndarray:
        n = len(y)
        d = np.diff(y, axis=0) / h[:, None]
        A = np.zeros((n, n))
        rhs = np.zeros_like(y)
        A[0, 0], A[0, 1], rhs[0] = 2.0 * h[0], h[0], 6.0 * d[0]
        A[-1, -2], A[-1, -1], rhs[-1] = h[-1], 2.0 * h[-1], -6.0 * d[-1]
        for i in range(1, n - 1):
            A[i, i - 1], A[i, i], A[i, i + 1] = h[i - 1], 2.0 * (h[i - 1] + h[i]), h[i]
            rhs[i] = 6.0 * (d[i] - d[i - 1])
        return np.linalg.solve(A, rhs)

    @staticmethod
    def _periodic_moments(h: np.ndarray, y: np.ndarray) -> np.ndarray:
        n = len(h)  # pieces = distinct knots of one lap
        d = np.diff(y, axis=0) / h[:, None]
        A = np.zeros((n, n))
        rhs = np.zeros((n, y.shape[1]))
        for i in range(n):
            hp = h[i - 1]  # the piece before knot i (cyclic)
            A[i, (i - 1) % n] += hp
            A[i, i] += 2.0 * (hp + h[i])
            A[i, (i + 1) % n] += h[i]
            rhs[i] = 6.0 * (d[i] - d[i - 1])
        return np.linalg.solve(A, rhs)

    def eval(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Value, first and second derivative at times ``t`` (any shape), each of shape
        ``t.shape + (k,)``."""
        t = np.asarray(t, dtype=float)
        k0 = self.knots[0]
        lap = np.zeros_like(t)
        if self.periodic:
            lap = np.floor((t - k0) / self.period)
            tt = t - lap * self.period
        else:
            tt = np.clip(t, k0, self.knots[-1])
        i = np.clip(np.searchsorted(self.knots, tt, side="right") - 1, 0,
                    len(self.knots) - 2)
        s = (tt - self.knots[i])[..., None]
        c1, c2, c3 = self.c1[i], self.c2[i], self.c3[i]
        p = self.c0[i] + s * (c1 + s * (c2 + s * c3)) + lap[..., None] * self.drift
        v = c1 + s * (2.0 * c2 + 3.0 * s * c3)
        a = 2.0 * c2 + 6.0 * s * c3
        if not self.periodic:
            before, after = (t < k0)[..., None], (t >= self.knots[-1])[..., None]
            p = np.where(before, self.end[0], np.where(after, self.end[-1], p))
            rest = before | after
            v, a = np.where(rest, 0.0, v), np.where(rest, 0.0, a)
        return p, v, a

    def max_jerk(self) -> np.ndarray:
        """Largest |third derivative| per coordinate (piecewise constant: ``6 c3``)."""
        return 6.0 * np.abs(self.c3).max(axis=0)
