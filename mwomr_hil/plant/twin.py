"""The virtual twin: the plant the controllers drive (spec section 4, last item).

Seven states, integrated with classical RK4 at the physics rate:

* four wheel speeds, Eq. (10) per wheel with the *true* parameters
  ``J_k w_k' + b_k w_k + delta_k(t) = Km_k u_k`` (``u`` the applied, limited voltages);
* the pose ``P = [x, y, theta]``, Eq. (4)/(7): ``P' = (R/4) h(phi) w``, ``phi = theta + pi/4``.

The command is held (zero-order hold) over each :meth:`Twin.step`; the actuator limit
``|u| <= u_max`` is always applied, and a non-finite command element becomes 0 V (counted).
Time is an integer number of nanoseconds. ``theta`` is kept continuous (not wrapped); the
tracking error wraps ``e3`` (``TrialResult.error``).

The RK4 derivative is written out with plain Python floats and :mod:`math`: numpy on
4-element arrays costs about 1 us per operation, which would dominate a 60000-step trial.
The disturbance torques are evaluated vectorised, in advance, on the half-step grid that
RK4 needs (t, t + h/2, t + h), in chunks.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..model.kinematics import h as h_matrix
from ..model.kinematics import h_prime
from ..model.params import PAPER, RobotParams
from .disturbance import Disturbance
from .faults import ActuatorFaults, Fault

_PI4 = math.pi / 4.0
_SQRT2 = math.sqrt(2.0)
_ZERO4 = (0.0, 0.0, 0.0, 0.0)
#: physics steps per chunk of precomputed disturbance torques
_CHUNK_STEPS = 2048


def _check_len(u_cmd: Sequence[float]) -> None:
    if len(u_cmd) != 4:
        raise ValueError(f"u_cmd has {len(u_cmd)} elements: expected 4 voltages (wheels 1..4)")


def _vec4(name: str, v: Any) -> tuple[float, float, float, float]:
    try:
        arr = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{name} = {v!r}: expected 4 numbers (wheels 1..4)") from None
    if arr.shape == (1,):
        arr = np.repeat(arr, 4)
    if arr.shape != (4,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} = {v!r}: expected 4 finite numbers (wheels 1..4)")
    return (float(arr[0]), float(arr[1]), float(arr[2]), float(arr[3]))


@dataclass(frozen=True)
class TrueParams:
    """True per-wheel parameters of the twin (Eqs. 10-12: ``J = J0 + dJ``, ``b = b0 + db``).

    The controller only knows the nominal ``RobotParams``; these may differ.
    """

    J: tuple[float, float, float, float]  # [kg m^2] rotational inertia per wheel
    b: tuple[float, float, float, float]  # [N m s/rad] viscous friction per wheel
    Km: tuple[float, float, float, float]  # [N m/V] motor constant per wheel

    def __post_init__(self) -> None:
        for name in ("J", "b", "Km"):
            v = _vec4(f"true {name}", getattr(self, name))
            if name in ("J", "Km") and min(v) <= 0.0:
                raise ValueError(f"true {name} = {v}: must be > 0 for every wheel")
            if name == "b" and min(v) < 0.0:
                raise ValueError(f"true b = {v}: must be >= 0 for every wheel")
            object.__setattr__(self, name, v)

    @classmethod
    def nominal(cls, robot: RobotParams = PAPER) -> "TrueParams":
        """True == nominal: ``J = J0``, ``b = b0``, ``Km = Km`` on every wheel."""
        return cls(J=(robot.J0,) * 4, b=(robot.b0,) * 4, Km=(robot.Km,) * 4)

    @classmethod
    def from_spec(cls, robot: RobotParams, plant_spec: Any) -> "TrueParams":
        """Nominal values times ``PlantSpec.J_scale``, ``b_scale``, ``Km_scale`` per wheel."""
        js = _vec4("plant.J_scale", plant_spec.J_scale)
        bs = _vec4("plant.b_scale", plant_spec.b_scale)
        ks = _vec4("plant.Km_scale", plant_spec.Km_scale)
        return cls(J=tuple(robot.J0 * s for s in js), b=tuple(robot.b0 * s for s in bs),
                   Km=tuple(robot.Km * s for s in ks))

    def to_dict(self) -> dict[str, list[float]]:
        return {"J": list(self.J), "b": list(self.b), "Km": list(self.Km)}


class Twin:
    """Virtual Mecanum robot: 4 wheel speeds + pose, RK4 at ``physics_rate_hz``.

    Parameters
    ----------
    robot
        Geometry (R, L, W) and nominal parameters; the geometry is taken as true.
    true
        True J, b, Km per wheel (default: nominal).
    disturbance
        delta(t) of Eq. (10) (default: none).
    physics_rate_hz
        RK4 rate; the step is ``round(1e9 / rate)`` ns. A :meth:`step` whose length is not a
        multiple of it ends with one shorter RK4 step.
    u_max
        Actuator limit [V] (default ``robot.u_max``).
    pose0, omega0
        Initial pose [m, m, rad] and wheel speeds [rad/s].
    t0_ns
        Initial time [ns].
    faults
        Injected motor and command-link faults (:mod:`mwomr_hil.plant.faults`; sensor
        faults in the list are ignored here), evaluated at the start of each :meth:`step`.
    """

    def __init__(self, robot: RobotParams = PAPER, true: TrueParams | None = None,
                 disturbance: Disturbance | None = None, physics_rate_hz: float = 1000.0,
                 u_max: float | None = None, pose0: Sequence[float] = (0.0, 0.0, 0.0),
                 omega0: Sequence[float] = _ZERO4, t0_ns: int = 0,
                 faults: Sequence[Fault] = ()) -> None:
        self.robot = robot
        self.true = true if true is not None else TrueParams.nominal(robot)
        self.disturbance = disturbance if disturbance is not None else Disturbance()
        rate = float(physics_rate_hz)
        if not (math.isfinite(rate) and rate > 0.0):
            raise ValueError(f"physics_rate_hz = {physics_rate_hz!r}: must be a finite number > 0")
        self.h_ns = int(round(1e9 / rate))  # [ns] RK4 step
        if self.h_ns < 1:
            raise ValueError(f"physics_rate_hz = {physics_rate_hz!r}: step below 1 ns")
        self.u_max = float(robot.u_max if u_max is None else u_max)  # [V]
        if not (math.isfinite(self.u_max) and self.u_max > 0.0):
            raise ValueError(f"u_max = {u_max!r}: must be a finite number > 0 [V]")
        pose = np.asarray(pose0, dtype=float).reshape(-1)
        if pose.shape != (3,) or not np.all(np.isfinite(pose)):
            raise ValueError(f"pose0 = {pose0!r}: expected 3 finite numbers [x m, y m, theta rad]")
        self._w = list(_vec4("omega0", omega0))  # [rad/s]
        self._x, self._y, self._th = (float(pose[0]), float(pose[1]), float(pose[2]))
        if int(t0_ns) != t0_ns:
            raise ValueError(f"t0_ns = {t0_ns!r}: expected an integer [ns]")
        self._t_ns = int(t0_ns)

        J, b, Km = self.true.J, self.true.b, self.true.Km
        self._c = tuple(b[k] / J[k] for k in range(4))  # [1/s] b/J
        self._kmj = tuple(Km[k] / J[k] for k in range(4))  # [rad/s^2/V] Km/J
        self._invJ = np.array([1.0 / j for j in J])
        self._kxy = robot.R * _SQRT2 / 4.0  # Eq. (5)/(7): x, y rows of (R/4) h
        self._kth = robot.R / (4.0 * robot.LW)  # Eq. (5)/(7): theta row
        self._u = _ZERO4  # last applied voltages [V]
        self.faults = ActuatorFaults(faults)
        self._gain: tuple[float, float, float, float] | None = None  # motor_gain factors
        self._dist_zero = self.disturbance.is_zero
        self._cache: list[float] = []  # delta/J on the half-step grid, flat [rad/s^2]
        self._cache_j0 = 0  # half-step index of _cache[0]
        self.n_clipped = 0  # command elements limited to +-u_max
        self.n_rejected = 0  # non-finite command elements replaced by 0 V
        self.n_steps = 0  # calls of step()

    # ------------------------------------------------------------------ state
    @property
    def t_ns(self) -> int:
        """Simulation time [ns]."""
        return self._t_ns

    @property
    def t(self) -> float:
        """Simulation time [s]."""
        return self._t_ns / 1e9

    @property
    def pose(self) -> np.ndarray:
        """[x, y, theta] [m, m, rad], theta continuous."""
        return np.array([self._x, self._y, self._th])

    @property
    def omega(self) -> np.ndarray:
        """Wheel speeds [rad/s], wheels 1..4."""
        return np.array(self._w)

    @property
    def state(self) -> np.ndarray:
        """The 7 states [w1, w2, w3, w4, x, y, theta]."""
        return np.array([*self._w, self._x, self._y, self._th])

    def pose_tuple(self) -> tuple[float, float, float]:
        """(x, y, theta) as plain floats [m, m, rad]."""
        return (self._x, self._y, self._th)

    def omega_tuple(self) -> tuple[float, float, float, float]:
        """Wheel speeds as plain floats [rad/s]."""
        w = self._w
        return (w[0], w[1], w[2], w[3])

    def velocity_tuple(self) -> tuple[float, float, float]:
        """Eq. (7) with plain floats: ``Pdot = (R/4) h(phi) w`` [m/s, m/s, rad/s]."""
        w1, w2, w3, w4 = self._w
        phi = self._th + _PI4
        s, c = math.sin(phi), math.cos(phi)
        a, b = w1 + w3, w2 + w4
        return (self._kxy * (c * b - s * a), self._kxy * (c * a + s * b),
                self._kth * (w1 - w2 - w3 + w4))

    @property
    def velocity(self) -> np.ndarray:
        """Global velocity Pdot, Eq. (7) [m/s, m/s, rad/s]."""
        return np.array(self.velocity_tuple())

    @property
    def last_applied_u(self) -> np.ndarray:
        """Voltages applied during the last step (after the actuator limit) [V]."""
        return np.array(self._u)

    def last_applied_u_tuple(self) -> tuple[float, float, float, float]:
        """Voltages applied during the last step, as plain floats [V]."""
        return self._u

    @property
    def wheel_accel(self) -> np.ndarray:
        """Eq. (10): ``w' = (Km u - b w - delta(t)) / J`` at the current state and time [rad/s^2],
        with ``u`` the last applied (held) voltages."""
        d = self.disturbance.torque(self.t) if not self._dist_zero else np.zeros(4)
        J, b, Km = self.true.J, self.true.b, self.true.Km
        g = self._gain or (1.0, 1.0, 1.0, 1.0)
        return np.array([(g[k] * Km[k] * self._u[k] - b[k] * self._w[k] - d[k]) / J[k]
                         for k in range(4)])

    @property
    def accel(self) -> np.ndarray:
        """Global acceleration, Eq. (8): ``P'' = (R/4)(theta' h'(phi) w + h(phi) w')``."""
        phi = self._th + _PI4
        w = self.omega
        thetadot = self.velocity_tuple()[2]
        return (self.robot.R / 4.0) * (thetadot * h_prime(phi, self.robot) @ w
                                       + h_matrix(phi, self.robot) @ self.wheel_accel)

    def describe(self) -> dict[str, Any]:
        return {"true": self.true.to_dict(), "physics_step_ns": self.h_ns, "u_max": self.u_max,
                "disturbance": self.disturbance.describe()}

    # ---------------------------------------------------------------- actuator
    def limit(self, u_cmd: Sequence[float], u_max: float | None = None
              ) -> tuple[float, float, float, float]:
        """Actuator: clip to ``[-u_max, u_max]``, non-finite -> 0 V (both counted)."""
        _check_len(u_cmd)
        um = self.u_max if u_max is None else u_max
        u0, u1, u2, u3 = u_cmd.tolist() if type(u_cmd) is np.ndarray else u_cmd
        u0, u1, u2, u3 = float(u0), float(u1), float(u2), float(u3)
        if -um <= u0 <= um and -um <= u1 <= um and -um <= u2 <= um and -um <= u3 <= um:
            return (u0, u1, u2, u3)  # the usual case: nothing to limit (NaN fails the test)
        out = []
        for v in (u0, u1, u2, u3):
            if not math.isfinite(v):
                self.n_rejected += 1
                v = 0.0
            elif v > um:
                self.n_clipped += 1
                v = um
            elif v < -um:
                self.n_clipped += 1
                v = -um
            out.append(v)
        return (out[0], out[1], out[2], out[3])

    # ------------------------------------------------------------- integration
    def step(self, u_cmd: Sequence[float], dt_ns: int) -> None:
        """Hold ``u_cmd`` (limited) for ``dt_ns`` nanoseconds, integrating with RK4."""
        if isinstance(dt_ns, float):
            if not dt_ns.is_integer():
                raise ValueError(f"dt_ns = {dt_ns!r}: expected an integer number of ns")
        dt_ns = int(dt_ns)
        if dt_ns < 0:
            raise ValueError(f"dt_ns = {dt_ns}: must be >= 0")
        af = self.faults
        if af:  # injected faults: the command link, the supply, the motors' torque
            _check_len(u_cmd)  # before the link holds it
            u_cmd = af.link(self._t_ns, tuple(u_cmd))
            um, self._gain = af.limit_and_gain(self._t_ns, self.u_max)
            u = self.limit(u_cmd, um)
        else:
            u = self.limit(u_cmd)
        self._u = u
        self.n_steps += 1
        if dt_ns == 0:
            return
        kmj = self._kmj
        if self._gain is not None:
            g = self._gain
            kmj = (kmj[0] * g[0], kmj[1] * g[1], kmj[2] * g[2], kmj[3] * g[3])
        a = (kmj[0] * u[0], kmj[1] * u[1], kmj[2] * u[2], kmj[3] * u[3])  # Km u / J [rad/s^2]
        h_ns = self.h_ns
        t_ns = self._t_ns
        n_full, rem = divmod(dt_ns, h_ns)
        if n_full:
            if self._dist_zero:
                self._rk4(n_full, h_ns * 1e-9, a, None, 0)
            elif t_ns % h_ns == 0:
                j = 2 * (t_ns // h_ns)
                self._ensure_cache(j, n_full)
                self._rk4(n_full, h_ns * 1e-9, a, self._cache, 4 * (j - self._cache_j0))
            else:  # off the physics grid (after a partial step): evaluate for this call only
                self._rk4(n_full, h_ns * 1e-9, a, self._eval_grid(t_ns, h_ns, n_full), 0)
            t_ns += n_full * h_ns
        if rem:
            cache = None if self._dist_zero else self._eval_grid(t_ns, rem, 1)
            self._rk4(1, rem * 1e-9, a, cache, 0)
            t_ns += rem
        self._t_ns = t_ns

    def _eval_grid(self, t0_ns: int, h_ns: int, n: int) -> list[float]:
        """delta/J at t0 + j h/2, j = 0..2n [rad/s^2], flat (4 per grid point)."""
        t = (t0_ns + np.arange(2 * n + 1, dtype=np.int64) * (h_ns * 0.5)) / 1e9
        return (self.disturbance.torque(t) * self._invJ).ravel().tolist()

    def _ensure_cache(self, j: int, n: int) -> None:
        """Make ``_cache`` cover half-step indices j .. j + 2n."""
        j0 = self._cache_j0
        if j >= j0 and j + 2 * n < j0 + len(self._cache) // 4:
            return
        m = max(_CHUNK_STEPS, n)
        idx = j + np.arange(2 * m + 1, dtype=np.int64)
        t = (idx * (self.h_ns * 0.5)) / 1e9  # [s]: grid point j is at j h/2
        self._cache = (self.disturbance.torque(t) * self._invJ).ravel().tolist()
        self._cache_j0 = j

    def _rk4(self, n: int, h: float, a: tuple[float, float, float, float],
             dd: list[float] | None, j: int) -> None:
        """n classical RK4 steps of length h [s] of Eqs. (10) and (7).

        ``dd`` is delta/J on the half-step grid, flat (4 floats per grid point, wheels 1..4),
        with grid point t_i at ``dd[j + 8 i]`` (None: no disturbance).
        Per stage: ``f_k = Km_k u_k/J_k - delta_k/J_k - (b_k/J_k) v_k`` (Eq. 10) and
        ``(x', y') = (R sqrt2/4) (c q - s p, c p + s q)``, ``theta' = R/(4(L+W)) r`` with
        ``p = v1 + v3``, ``q = v2 + v4``, ``r = v1 - v2 - v3 + v4``, ``s, c = sin, cos(theta +
        pi/4)`` (Eq. 5/7 written out); the constant factors are applied once per step.
        """
        c1, c2, c3, c4 = self._c
        w1, w2, w3, w4 = self._w
        x, y, th = self._x, self._y, self._th
        hh = 0.5 * h
        h6 = h / 6.0
        kxy6 = self._kxy * h6  # combines the x, y stage slopes
        kt6 = self._kth * h6  # combines the theta stage slopes
        kth_h = self._kth * hh  # theta half-step increment per unit r
        kth_1 = self._kth * h  # theta full-step increment per unit r
        sin, cos = math.sin, math.cos
        pi4 = _PI4
        a1, a2, a3, a4 = a
        e01, e02, e03, e04 = a  # Km u/J - delta/J at t
        em1, em2, em3, em4 = a  # ... at t + h/2
        e11, e12, e13, e14 = a  # ... at t + h
        for _ in range(n):
            if dd is not None:
                # delta/J at t, t + h/2, t + h: 12 consecutive floats of the flat grid
                d01, d02, d03, d04, dm1, dm2, dm3, dm4, d11, d12, d13, d14 = dd[j:j + 12]
                j += 8
                e01 = a1 - d01; e02 = a2 - d02; e03 = a3 - d03; e04 = a4 - d04  # noqa: E702
                em1 = a1 - dm1; em2 = a2 - dm2; em3 = a3 - dm3; em4 = a4 - dm4  # noqa: E702
                e11 = a1 - d11; e12 = a2 - d12; e13 = a3 - d13; e14 = a4 - d14  # noqa: E702
            # stage 1 at (t, state)
            f11 = e01 - c1 * w1; f12 = e02 - c2 * w2; f13 = e03 - c3 * w3; f14 = e04 - c4 * w4  # noqa: E702,E501
            phi = th + pi4
            s = sin(phi); c = cos(phi)  # noqa: E702
            p = w1 + w3; q = w2 + w4; r1 = (w1 + w4) - (w2 + w3)  # noqa: E702
            x1 = c * q - s * p; y1 = c * p + s * q  # noqa: E702
            # stage 2 at t + h/2
            v1 = w1 + hh * f11; v2 = w2 + hh * f12; v3 = w3 + hh * f13; v4 = w4 + hh * f14  # noqa: E702,E501
            f21 = em1 - c1 * v1; f22 = em2 - c2 * v2; f23 = em3 - c3 * v3; f24 = em4 - c4 * v4  # noqa: E702,E501
            phi = th + kth_h * r1 + pi4
            s = sin(phi); c = cos(phi)  # noqa: E702
            p = v1 + v3; q = v2 + v4; r2 = (v1 + v4) - (v2 + v3)  # noqa: E702
            x2 = c * q - s * p; y2 = c * p + s * q  # noqa: E702
            # stage 3 at t + h/2
            v1 = w1 + hh * f21; v2 = w2 + hh * f22; v3 = w3 + hh * f23; v4 = w4 + hh * f24  # noqa: E702,E501
            f31 = em1 - c1 * v1; f32 = em2 - c2 * v2; f33 = em3 - c3 * v3; f34 = em4 - c4 * v4  # noqa: E702,E501
            phi = th + kth_h * r2 + pi4
            s = sin(phi); c = cos(phi)  # noqa: E702
            p = v1 + v3; q = v2 + v4; r3 = (v1 + v4) - (v2 + v3)  # noqa: E702
            x3 = c * q - s * p; y3 = c * p + s * q  # noqa: E702
            # stage 4 at t + h
            v1 = w1 + h * f31; v2 = w2 + h * f32; v3 = w3 + h * f33; v4 = w4 + h * f34  # noqa: E702,E501
            f41 = e11 - c1 * v1; f42 = e12 - c2 * v2; f43 = e13 - c3 * v3; f44 = e14 - c4 * v4  # noqa: E702,E501
            phi = th + kth_1 * r3 + pi4
            s = sin(phi); c = cos(phi)  # noqa: E702
            p = v1 + v3; q = v2 + v4; r4 = (v1 + v4) - (v2 + v3)  # noqa: E702
            # combine (x4, y4 inlined)
            x += kxy6 * (x1 + 2.0 * (x2 + x3) + (c * q - s * p))
            y += kxy6 * (y1 + 2.0 * (y2 + y3) + (c * p + s * q))
            th += kt6 * (r1 + 2.0 * (r2 + r3) + r4)
            w1 += h6 * (f11 + 2.0 * (f21 + f31) + f41)
            w2 += h6 * (f12 + 2.0 * (f22 + f32) + f42)
            w3 += h6 * (f13 + 2.0 * (f23 + f33) + f43)
            w4 += h6 * (f14 + 2.0 * (f24 + f34) + f44)
        self._w = [w1, w2, w3, w4]
        self._x, self._y, self._th = x, y, th
