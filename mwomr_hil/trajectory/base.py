"""Reference trajectories with analytic first and second derivatives.

Every trajectory gives ``P_d = [x_d, y_d, theta_d]`` (m, m, rad) in the global frame with
``Pdot_d`` and ``Pddot_d``. ``theta_d`` is continuous (not wrapped).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from .spline import CubicSpline, SplineOverflow


def _trig(t: Any) -> tuple[Any, Any]:
    """(sin, cos) for t: :mod:`math`'s for one float (numpy on a scalar costs ~1 us per call),
    numpy's for arrays. numpy's float64 sin and cos give the same floats as libm's here
    (checked on 3e5 arguments, and by bench/check_bitidentical.py's trials)."""
    return (math.sin, math.cos) if isinstance(t, float) else (np.sin, np.cos)


class RefSample(NamedTuple):
    """Reference at one time: pose, velocity, acceleration (each shape (3,), global frame)."""

    p: np.ndarray  # [m, m, rad]
    v: np.ndarray  # [m/s, m/s, rad/s]
    a: np.ndarray  # [m/s^2, m/s^2, rad/s^2]


@dataclass(frozen=True)
class Heading:
    """Heading profile ``theta_d(t) = offset + amplitude * sin(omega t + phase)`` [rad].

    ``omega`` [rad/s] defaults to the trajectory's own angular frequency (see
    :meth:`Trajectory.heading_omega`). ``amplitude = 0`` gives a constant heading.
    """

    offset: float = 0.0  # [rad]
    amplitude: float = 0.0  # [rad]
    omega: float | None = None  # [rad/s]
    phase: float = 0.0  # [rad]

    def eval(self, t: np.ndarray, default_omega: float) -> tuple[np.ndarray, ...]:
        w = default_omega if self.omega is None else self.omega
        arg = w * t + self.phase
        sin, cos = _trig(arg)
        s, c = sin(arg), cos(arg)
        return (self.offset + self.amplitude * s, self.amplitude * w * c,
                -self.amplitude * w * w * s)


@dataclass(frozen=True)
class Trajectory(ABC):
    """Base class. Subclasses implement :meth:`_xy` (vectorised over t); one with its own
    heading overrides :meth:`_components`."""

    heading: Heading = field(default_factory=Heading)
    #: pose of the robot at t = 0 relative to P_d(0) [m, m, rad]
    start_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    @abstractmethod
    def kind(self) -> str: ...

    @abstractmethod
    def _xy(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        """Return x, y, xdot, ydot, xddot, yddot at times t."""

    def heading_omega(self) -> float:
        return 0.0

    def _components(self, t: Any) -> tuple[Any, ...]:
        """x, y, theta, xdot, ydot, thetadot, xddot, yddot, thetaddot at times t: the path
        of :meth:`_xy` with the :class:`Heading` profile (a trajectory with its own heading
        overrides this)."""
        x, y, vx, vy, ax, ay = self._xy(t)
        th, w, al = self.heading.eval(t, self.heading_omega())
        return x, y, th, vx, vy, w, ax, ay, al

    def sample_many(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """P_d, Pdot_d, Pddot_d at times t, each of shape (len(t), 3)."""
        t = np.asarray(t, dtype=float)
        c = self._components(t)
        full = lambda *c: np.stack([np.broadcast_to(ci, t.shape) for ci in c], axis=-1)  # noqa: E731
        return full(*c[0:3]), full(*c[3:6]), full(*c[6:9])

    def sample(self, t: float) -> RefSample:
        """Reference at one time t [s] (scalar fast path of :meth:`sample_many`)."""
        c = np.array(self._components(float(t)), dtype=float)  # one array, three views
        return RefSample(c[0:3], c[3:6], c[6:9])

    def start_pose(self) -> np.ndarray:
        return self.sample(0.0).p + np.asarray(self.start_offset, dtype=float)

    def describe(self) -> dict[str, Any]:
        from dataclasses import asdict
        d = asdict(self)
        d["type"] = self.kind
        return d


@dataclass(frozen=True)
class Lemniscate(Trajectory):
    """Lemniscate of Gerono ``x = cx + A sin(Wt+ph)``, ``y = cy + (A/2) sin 2(Wt+ph)``,
    ``W = 2 pi / period`` (spec section 7 default: A = 1 m, period 40 s)."""

    size_m: float = 1.0  # [m] A
    period_s: float = 40.0  # [s]
    phase: float = 0.0  # [rad]
    center: tuple[float, float] = (0.0, 0.0)  # [m]

    @property
    def kind(self) -> str:
        return "lemniscate"

    def heading_omega(self) -> float:
        return 2.0 * math.pi / self.period_s

    def _xy(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        A, w = self.size_m, 2.0 * math.pi / self.period_s
        arg = w * t + self.phase
        sin, cos = _trig(arg)
        s1, c1, s2, c2 = sin(arg), cos(arg), sin(2 * arg), cos(2 * arg)
        return (self.center[0] + A * s1, self.center[1] + 0.5 * A * s2,
                A * w * c1, A * w * c2,
                -A * w * w * s1, -2.0 * A * w * w * s2)


@dataclass(frozen=True)
class Circle(Trajectory):
    """Circle ``x = cx + r cos(Wt+ph)``, ``y = cy + r sin(Wt+ph)``, counter-clockwise for
    period > 0 (spec section 7 default: r = 0.5 m, period 20 s)."""

    radius_m: float = 0.5  # [m]
    period_s: float = 20.0  # [s]
    phase: float = 0.0  # [rad]
    center: tuple[float, float] = (0.0, 0.0)  # [m]

    @property
    def kind(self) -> str:
        return "circle"

    def heading_omega(self) -> float:
        return 2.0 * math.pi / self.period_s

    def _xy(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        r, w = self.radius_m, 2.0 * math.pi / self.period_s
        arg = w * t + self.phase
        sin, cos = _trig(arg)
        s, c = sin(arg), cos(arg)
        return (self.center[0] + r * c, self.center[1] + r * s,
                -r * w * s, r * w * c, -r * w * w * c, -r * w * w * s)


@dataclass(frozen=True)
class Line(Trajectory):
    """Straight line from ``start`` at constant ``velocity`` [m/s] (global frame)."""

    start: tuple[float, float] = (0.0, 0.0)  # [m]
    velocity: tuple[float, float] = (0.05, 0.0)  # [m/s]

    @property
    def kind(self) -> str:
        return "line"

    def _xy(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        z = np.zeros_like(t) if isinstance(t, np.ndarray) else 0.0
        return (self.start[0] + self.velocity[0] * t, self.start[1] + self.velocity[1] * t,
                z + self.velocity[0], z + self.velocity[1], z, z)


@dataclass(frozen=True)
class Hold(Trajectory):
    """Stand still at ``point`` (regulation / step-response trials)."""

    point: tuple[float, float] = (0.0, 0.0)  # [m]

    @property
    def kind(self) -> str:
        return "hold"

    def _xy(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        z = np.zeros_like(t) if isinstance(t, np.ndarray) else 0.0
        return (z + self.point[0], z + self.point[1], z, z, z, z)


class TrajectoryError(ValueError):
    """A trajectory's parameters are invalid. ``key`` names the parameter (``points[3]``,
    ``times_s``, ...; empty for the trajectory as a whole), so that the experiment loader can
    report it at its line."""

    def __init__(self, key: str, message: str) -> None:
        self.key, self.message = key, message
        super().__init__(f"{key}: {message}" if key else message)


def _piece_ends(i: int, n: int) -> tuple[int, int]:
    """(the point to name, the other) for piece i of n points: piece i runs from points[i] to
    points[i + 1] (name the later one); a loop's last piece, back to points[0], names
    points[n - 1] (points[0] is where the loop starts)."""
    return (i, 0) if i + 1 == n else (i + 1, i)


def _wrap(a: np.ndarray) -> np.ndarray:
    """Angle(s) to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class Waypoints(Trajectory):
    """A C2 cubic spline through ``points`` ([x, y] or [x, y, theta], m and rad).

    Timing: exactly one of ``times_s`` (the time at each point; with ``closed`` one more, the
    time back at ``points[0]``), ``duration_s`` (total time, shared out in proportion to the
    straight-line distance between consecutive points: a chord-length, i.e. roughly
    arc-length, parametrisation) or ``speed_m_s`` (``duration_s`` = total chord length /
    speed, so the mean speed along the chords).

    Open (default): zero velocity at the first and the last point (clamped spline: the robot
    starts and ends at rest); before the first time and after the last the reference holds
    the end point. ``closed``: a periodic spline back to ``points[0]`` (value, velocity and
    acceleration continuous around the loop), repeated every ``duration_s``.

    Heading: with [x, y, theta] points, theta is splined through the given angles (with
    ``unwrap_heading``, the default, each step is the shorter turn, in [-pi, pi): 3.1 then
    -3.1 turns by +0.083 rad, not -6.2; the result is continuous, not wrapped; a closed loop
    may gain a multiple of 2 pi per lap); ``heading`` is then not given at all (None; any
    profile, even the default one, is an error). With [x, y] points, the :class:`Heading`
    profile (the default one when not given);
    its default omega is 2 pi / duration_s for a closed loop and 0 (a constant heading
    ``offset + amplitude sin(phase)``) for an open path.
    """

    #: None: not given (required with [x, y, theta] points; [x, y] points then use the
    #: default :class:`Heading`, so it is never None for them after construction)
    heading: Heading | None = None  # type: ignore[assignment]
    points: tuple[tuple[float, ...], ...] = ()  # [m, m(, rad)]
    times_s: tuple[float, ...] | None = None  # [s]
    duration_s: float | None = None  # [s]
    speed_m_s: float | None = None  # [m/s]
    closed: bool = False
    unwrap_heading: bool = True

    @property
    def kind(self) -> str:
        return "waypoints"

    def __post_init__(self) -> None:
        pts = self._check_points()
        n = len(pts)
        # periodic: the time back at points[0] is one more knot
        chords = np.hypot(*np.diff(np.vstack([pts, pts[:1]]) if self.closed else pts,
                                   axis=0)[:, :2].T)
        knots = self._check_timing(n, chords)
        values = pts.copy()
        drift = np.zeros(pts.shape[1])
        if pts.shape[1] == 3:
            if self.heading is not None:  # given, even if equal to the default profile
                raise TrajectoryError("heading", "the points give theta (3 values each): "
                                      "remove heading, or give [x, y] points to use a "
                                      "heading profile")
            th = pts[:, 2]
            if self.unwrap_heading:
                th = th[0] + np.concatenate([[0.0], np.cumsum(_wrap(np.diff(th)))])
                if self.closed:  # the shorter turn back to points[0]: whole turns per lap
                    turn = th[-1] + _wrap(np.array(th[0] - th[-1])) - th[0]
                    drift[2] = 2.0 * math.pi * round(float(turn) / (2.0 * math.pi))
            values[:, 2] = th
        elif self.heading is None:
            object.__setattr__(self, "heading", Heading())
        object.__setattr__(self, "points", tuple(tuple(float(v) for v in p) for p in pts))
        for name in ("duration_s", "speed_m_s"):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, float(v))
        if self.times_s is not None:
            object.__setattr__(self, "times_s", tuple(float(v) for v in self.times_s))
        try:
            spline = CubicSpline(knots, values, periodic=self.closed, drift=drift)
        except SplineOverflow as exc:
            raise self._too_short(exc, pts, chords) from None
        object.__setattr__(self, "_spline", spline)

    @property
    def spline(self) -> CubicSpline:
        """The spline through the points (columns x, y and, when given, theta)."""
        return self.__dict__["_spline"]  # type: ignore[no-any-return]

    def _check_points(self) -> np.ndarray:
        try:
            rows = [list(p) for p in self.points]
        except TypeError:
            raise TrajectoryError("points", "expected a list of [x, y] or [x, y, theta] "
                                  "points") from None
        need = 3 if self.closed else 2
        if len(rows) < need:
            raise TrajectoryError("points", f"need at least {need} points"
                                  f"{' for a closed loop' if self.closed else ''}, "
                                  f"got {len(rows)}")
        for i, r in enumerate(rows):
            if len(r) not in (2, 3):
                raise TrajectoryError(f"points[{i}]", f"expected [x, y] or [x, y, theta], "
                                      f"got {len(r)} values")
            if len(r) != len(rows[0]):
                raise TrajectoryError(f"points[{i}]", f"has {len(r)} values but points[0] "
                                      f"has {len(rows[0])}: give theta for every point or "
                                      "for none")
            try:
                ok = all(math.isfinite(float(v)) for v in r)
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise TrajectoryError(f"points[{i}]", f"values must be finite numbers, got {r}")
        pts = np.array(rows, dtype=float)
        for i in range(1, len(pts)):
            if np.array_equal(pts[i], pts[i - 1]):
                raise TrajectoryError(f"points[{i}]", f"repeats points[{i - 1}] "
                                      f"({rows[i]}): remove it (the spline passes through "
                                      "each point once and does not stop there)")
        if self.closed and np.array_equal(pts[-1], pts[0]):
            raise TrajectoryError(f"points[{len(pts) - 1}]", "repeats points[0]: with "
                                  "closed: true the loop returns to points[0] by itself; "
                                  "remove the last point")
        return pts

    def _check_timing(self, n: int, chords: np.ndarray) -> np.ndarray:
        given = [k for k in ("times_s", "duration_s", "speed_m_s")
                 if getattr(self, k) is not None]
        if not given:
            raise TrajectoryError("", "give the timing: one of times_s, duration_s or "
                                  "speed_m_s")
        if len(given) > 1:
            raise TrajectoryError(given[1], f"give only one of times_s, duration_s, "
                                  f"speed_m_s (also given: {given[0]})")
        if self.times_s is not None:
            try:
                t = np.array([float(v) for v in self.times_s])
            except (TypeError, ValueError):
                raise TrajectoryError("times_s", "expected a list of numbers [s]") from None
            want = n + 1 if self.closed else n
            if len(t) != want:
                raise TrajectoryError("times_s", f"expected {want} times (one per point"
                                      f"{', and the time back at points[0]' if self.closed else ''}"
                                      f"), got {len(t)}")
            for i, v in enumerate(t):
                if not math.isfinite(v):
                    raise TrajectoryError(f"times_s[{i}]", f"must be finite, got {v}")
                if i and v <= t[i - 1]:
                    raise TrajectoryError(f"times_s[{i}]", f"must be > times_s[{i - 1}] "
                                          f"({t[i - 1]:g} s): times increase strictly, "
                                          f"got {v:g}")
            return t
        key = given[0]
        try:
            v = float(getattr(self, key))
        except (TypeError, ValueError):
            v = math.nan
        if not (math.isfinite(v) and v > 0):
            raise TrajectoryError(key, f"must be a number > 0, got {getattr(self, key)!r}")
        for i, c in enumerate(chords):
            if c == 0.0:
                j, i = _piece_ends(i, n)
                raise TrajectoryError(f"points[{j}]", f"is at the same (x, y) as "
                                      f"points[{i}]: {key} times the path by its length, "
                                      "so this turn on the spot would take no time; give "
                                      "times_s")
        total = float(chords.sum())
        T = v if key == "duration_s" else total / v
        for i, c in enumerate(chords):  # a near-duplicate: no time to get there
            if c <= np.finfo(float).eps * total:
                j, i = _piece_ends(i, n)
                raise TrajectoryError(f"points[{j}]", f"is only {c:g} m from points[{i}], "
                                      f"the same point at the {total:g} m path's float "
                                      f"precision: {key} would give this piece "
                                      f"{c / total * T:g} s; remove the point, or give "
                                      "times_s")
        return np.concatenate([[0.0], np.cumsum(chords)]) * (T / total)

    def _too_short(self, exc: SplineOverflow, pts: np.ndarray,
                   chords: np.ndarray) -> TrajectoryError:
        """The error for a spline that overflowed, at its shortest piece (exc.piece)."""
        i = exc.piece
        j, k = _piece_ends(i, len(pts))
        if self.times_s is not None:
            return TrajectoryError(f"times_s[{i + 1}]", f"is only {exc.h:g} s after "
                                   f"times_s[{i}]: the spline through the points overflows "
                                   "(non-finite coefficients); space the times further apart "
                                   f"or remove points[{j}]")
        return TrajectoryError(f"points[{j}]", f"is only {chords[i]:g} m from points[{k}] "
                               f"({exc.h:g} s of the {exc.span:g} s): the spline through "
                               "the points overflows "
                               "(non-finite coefficients); remove the point or move it "
                               "further away")

    @property
    def knot_times(self) -> np.ndarray:
        """Time at each point [s] (for ``closed``, and the time back at ``points[0]``)."""
        return self.spline.knots.copy()

    def heading_omega(self) -> float:
        return 2.0 * math.pi / self.spline.period if self.closed else 0.0

    def _xy(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        p, v, a = self.spline.eval(t)
        return p[..., 0], p[..., 1], v[..., 0], v[..., 1], a[..., 0], a[..., 1]

    def _components(self, t: Any) -> tuple[Any, ...]:
        if len(self.points[0]) == 2:
            return super()._components(t)
        p, v, a = self.spline.eval(t)
        return (*np.moveaxis(p, -1, 0), *np.moveaxis(v, -1, 0), *np.moveaxis(a, -1, 0))


TRAJECTORIES: dict[str, type[Trajectory]] = {
    "lemniscate": Lemniscate, "circle": Circle, "line": Line, "hold": Hold, "waypoints": Waypoints,
}


def make_trajectory(kind: str, heading: dict[str, Any] | None = None, **kw: Any) -> Trajectory:
    """Build a trajectory by name; ``heading`` is a dict of :class:`Heading` fields, None
    when not given (``{}`` is given: the default profile, an error with [x, y, theta]
    waypoints)."""
    try:
        cls = TRAJECTORIES[kind]
    except KeyError:
        raise ValueError(
            f"unknown trajectory type {kind!r}; choose one of {sorted(TRAJECTORIES)}") from None
    for k in ("start_offset", "center", "start", "velocity", "point"):
        if k in kw and kw[k] is not None:
            kw[k] = tuple(float(v) for v in kw[k])
    if heading is not None:  # absent: the class's default (Waypoints tells them apart)
        kw["heading"] = Heading(**heading)
    return cls(**kw)
