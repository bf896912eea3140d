"""The five sliding-mode controllers of the paper (spec section 5).

All share ``u = g+(phi) [e_ddot_des - A Pdot + Pddot_d] - (1/Km) h+(phi) diag(K) sign(s)``
(spec 5.3), with ``e = P - P_d`` (theta wrapped to (-pi, pi]) and ``edot = Pdot - Pdot_d``;
they differ in the surface s, the desired error acceleration on s = 0, and the gain law.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..model.params import PAPER, RobotParams
from ..trajectory.base import RefSample
from .base import ControlOutput, Controller
from .gains import PHASE_FIXED, AdaptiveBarrierGain
from .params import ResolvedParams, resolve_params

TWO_PI = 2.0 * math.pi


def sig(x: np.ndarray, r: float) -> np.ndarray:
    """``sig(x)^r = |x|^r sign(x)``, element-wise (spec notation)."""
    return np.abs(x) ** r * np.sign(x)


def sig_lz(x: np.ndarray, r: float, delta: np.ndarray | None) -> np.ndarray:
    """sig(x)^r, replaced by its chord ``x delta^(r-1)`` for |x| < delta (spec 8.2)."""
    y = sig(x, r)
    if delta is None:
        return y
    with np.errstate(divide="ignore", invalid="ignore"):
        chord = x * np.where(delta > 0, delta ** (r - 1.0), 0.0)
    return np.where(np.abs(x) < delta, chord, y)


def _sgn(x: float) -> float:
    """``np.sign`` of one float: -1.0, 1.0, 0.0 at +-0 (numpy gives +0.0 for -0.0), nan."""
    return 1.0 if x > 0.0 else -1.0 if x < 0.0 else 0.0 if x == 0.0 else x


def _recip(v: float) -> float:
    return math.inf if v == 0.0 else 1.0 / v


#: exponents for which numpy's ``array ** scalar`` (what the array code wrote) calls another
#: ufunc -- square, sqrt, reciprocal -- whose floats differ from ``np.power``'s in the last
#: bit in ~5 % of cases (measured, numpy 2.4); in Python floats these are exact the same way
_FAST_POW = {2.0: lambda v: v * v, 0.5: math.sqrt, -1.0: _recip}


def _fast_indices(exps: Any) -> tuple[tuple[int, Any], ...]:
    """(index, function) of the exponents :data:`_FAST_POW` covers."""
    return tuple((i, _FAST_POW[float(e)]) for i, e in enumerate(exps) if float(e) in _FAST_POW)


def _powers(bases: list[float], exps: np.ndarray,
            fast: tuple[tuple[int, Any], ...]) -> list[float]:
    """``bases ** exps`` element by element, with the floats ``array ** scalar`` gives:
    one ``np.power`` call, then the exponents of ``fast`` (:func:`_fast_indices`) redone."""
    pw = np.power(bases, exps).tolist()
    for i, f in fast:
        pw[i] = f(bases[i])
    return pw


def _power(bases: list[float], e: float) -> list[float]:
    """``np.asarray(bases) ** e`` (a scalar exponent) as a list, the same floats."""
    f = _FAST_POW.get(float(e))
    if f is not None:
        return [f(b) for b in bases]
    return np.power(bases, e).tolist()


class SlidingModeController(Controller):
    """Shared machinery: errors, equivalent control through g+, switching term through h+.

    Speed: a step works on plain floats (numpy on 3-vectors costs ~0.3-1 us per operation),
    with the operations in the order the array form wrote them, so the floats are the same.
    Two things stay numpy, because their results differ from the scalar code's in the last
    bit: the powers ``|x|^r`` (numpy's float64 ``power`` is not libm's ``pow``; all the
    powers of a step go in one ``np.power`` call, which gives the same floats element by
    element) and the two products with g+ / h+ (BLAS ``dgemv``, not a plain sum).
    """

    def __init__(self, robot: RobotParams = PAPER, params: dict[str, Any] | None = None,
                 options: dict[str, Any] | None = None, control_period_s: float = 0.01) -> None:
        super().__init__(robot)
        self.resolved: ResolvedParams = resolve_params(self.name, params, options)
        self.P = self.resolved.values
        self.opts = self.resolved.options
        self.warnings = list(self.resolved.warnings)
        self.Ts = float(control_period_s)
        self.u_max = robot.u_max
        self.eps = self.resolved.vec("eps")
        r = robot
        self._kg = 4.0 * r.J0 / (r.Km * r.R)  # g+ = kg h+   (spec 4)
        self._kb = 1.0 / r.Km  # u_bf = -(1/Km) h+ diag(k) sign(s)   (Eqs. 29-30)
        self._mkb = -self._kb
        self._c = r.b0 / r.J0
        self._s2 = math.sqrt(2.0)
        self._lw4 = 0.25 * r.LW  # the h+ entries are 0.25 x (Eq. 6): the product is exact
        self._lz = bool(self.opts.get("linear_zone"))
        self.reset()

    # -- per-controller pieces ------------------------------------------------------------
    def surface(self, e: list[float], ed: list[float]) -> tuple[list[float], list[float]]:
        """Return (s, e_ddot_des) from the error e and its rate ed (3 floats each): the
        sliding variable and the error acceleration that holds ds/dt = 0 (the equivalent
        control's target)."""
        raise NotImplementedError

    def gain(self, t: float, s: list[float]) -> tuple[list[float], list[int], list[str]]:
        """(k_hat, phase, events) at time t for the sliding variable s (3 floats)."""
        return self._K, [PHASE_FIXED] * 3, []

    # -- shared ---------------------------------------------------------------------------
    def reset(self) -> None:
        self._sat_prev = False
        self._K = list(self.P["K"]) if "K" in self.P else [0.0, 0.0, 0.0]

    def h_pinv(self, phi: float) -> np.ndarray:
        """Eq. (6), inlined for speed (same numbers as mwomr_hil.model.h_pinv)."""
        s2 = self._s2
        sp, cp = 0.25 * (s2 * math.sin(phi)), 0.25 * (s2 * math.cos(phi))
        lw = self._lw4
        return np.array([[-sp, cp, lw], [cp, sp, -lw], [-sp, cp, -lw], [cp, sp, lw]])

    def step(self, t: float, pose: np.ndarray, velocity: np.ndarray,
             ref: RefSample) -> ControlOutput:
        p0, p1, p2 = _floats3(pose, "pose")
        v0, v1, v2 = _floats3(velocity, "velocity")
        r0, r1, r2 = _floats3(ref.p, "ref.p")
        rv0, rv1, rv2 = _floats3(ref.v, "ref.v")
        ra0, ra1, ra2 = _floats3(ref.a, "ref.a")
        w = (p2 - r2 + math.pi) % TWO_PI - math.pi  # wrap to (-pi, pi], as model.wrap_angle
        e = [p0 - r0, p1 - r1, math.pi if w == -math.pi else w]
        ed = [v0 - rv0, v1 - rv1, v2 - rv2]
        s, edd = self.surface(e, ed)
        k, phase, events = self.gain(t, s)
        hp = self.h_pinv(p2 + 0.25 * math.pi)
        c = self._c
        # A Pdot, Eq. (17): A = [[-c, -thd, 0], [thd, -c, 0], [0, 0, -c]], c = b0/J0, thd = v2
        mc = -c
        x = np.array([edd[0] - (mc * v0 - v2 * v1) + ra0, edd[1] - (v2 * v0 - c * v1) + ra1,
                      edd[2] - mc * v2 + ra2])
        k0, k1, k2 = k
        s0, s1, s2 = s
        u_eq = self._kg * (hp @ x)  # Eqs. (27)-(28)
        u_bf = self._mkb * (hp @ np.array([k0 * _sgn(s0), k1 * _sgn(s1), k2 * _sgn(s2)]))
        u = u_eq + u_bf  # Eq. (34); the actuator limit is the plant's
        u0, u1, u2, u3 = u.tolist()
        isfinite = math.isfinite
        if not (isfinite(u0) and isfinite(u1) and isfinite(u2) and isfinite(u3)):
            events = [*events, "non-finite control output replaced by 0 V"]
            u = np.zeros(4)
            u0 = u1 = u2 = u3 = 0.0
        um = self.u_max
        sat = (abs(u0) >= um, abs(u1) >= um, abs(u2) >= um, abs(u3) >= um)
        self._sat_prev = sat[0] or sat[1] or sat[2] or sat[3]
        return ControlOutput(u=u, s=np.array(s), k_hat=np.array(k), phase=np.array(phase),
                             u_eq=u_eq, u_bf=u_bf, e=np.array(e), edot=np.array(ed),
                             saturated=np.array(sat), events=events)

    def describe(self) -> dict:
        return {"name": self.name, "params": {k: (list(v) if isinstance(v, tuple) else v)
                                              for k, v in self.P.items()},
                "options": dict(self.opts),
                "enabled_fixes": sorted(k for k, v in self.opts.items()
                                        if v is True),
                "warnings": list(self.warnings)}


def _floats3(v: Any, name: str) -> list[float]:
    """3 floats from an array or a sequence (a ValueError naming ``name`` otherwise)."""
    out = v.tolist() if type(v) is np.ndarray else [float(x) for x in v]
    if len(out) != 3 or not isinstance(out[0], float):
        out = np.asarray(v, dtype=float).reshape(-1).tolist()
        if len(out) != 3:
            raise ValueError(f"{name} has {len(out)} elements, expected 3 (x, y, theta)")
    return out


class CSMC(SlidingModeController):
    """Conventional SMC (spec 5.3): ``s = edot + lam e``, ``e_ddot_des = -lam edot``."""

    name = "csmc"

    def surface(self, e: list[float], ed: list[float]) -> tuple[list[float], list[float]]:
        l0, l1, l2 = self._lam
        return ([ed[0] + l0 * e[0], ed[1] + l1 * e[1], ed[2] + l2 * e[2]],
                [-l0 * ed[0], -l1 * ed[1], -l2 * ed[2]])

    def reset(self) -> None:
        super().reset()
        self._lam = list(self.P["lam"])


def _lz(x: list[float], y: list[float], r: float, delta: list[float]) -> list[float]:
    """:func:`sig_lz` on floats: ``y = sig(x)^r`` (given), replaced by the chord
    ``x delta^(r-1)`` where |x| < delta."""
    with np.errstate(divide="ignore", invalid="ignore"):
        d = _power(delta, r - 1.0)
    return [x[i] * (d[i] if delta[i] > 0 else 0.0) if abs(x[i]) < delta[i] else y[i]
            for i in range(3)]


class NTSMC(SlidingModeController):
    """Nonsingular terminal SMC (spec 5.3, Feng-Yu-Man 2002 form, our assumption):
    ``s = e + (1/beta) sig(edot)^(p/q)``, ``e_ddot_des = -beta (q/p) sig(edot)^(2-p/q)``."""

    name = "ntsmc"

    def reset(self) -> None:
        super().reset()
        P = self.P
        self._beta = self.resolved.vec("beta")
        self._pq = float(P["p"]) / float(P["q"])
        self._coef = self._beta * (float(P["q"]) / float(P["p"]))
        # spec 8.2: the chord's half-width (c (1+N) Ts)^(1/(p/q-1)), = ^(3/2) for p/q = 5/3: the
        # width at which one explicit step of de/dt = -c (1+N) sig(e)^(2-p/q) lands on zero
        self._lz_exp = 1.0 / (self._pq - 1.0)
        self._b = self._beta.tolist()
        self._mcoef = (-self._coef).tolist()
        self._exps = np.array([self._pq] * 3 + [2.0 - self._pq] * 3)
        self._fast = _fast_indices(self._exps)
        self._delta = ((self._coef * self.Ts) ** self._lz_exp).tolist() if self._lz else None

    def surface(self, e: list[float], ed: list[float]) -> tuple[list[float], list[float]]:
        g = [_sgn(ed[0]), _sgn(ed[1]), _sgn(ed[2])]
        a = [abs(ed[0]), abs(ed[1]), abs(ed[2])]
        pw = _powers(a + a, self._exps, self._fast)  # |ed|^(p/q), |ed|^(2-p/q)
        b, mc = self._b, self._mcoef
        s = [e[i] + pw[i] * g[i] / b[i] for i in range(3)]
        y = [pw[3] * g[0], pw[4] * g[1], pw[5] * g[2]]
        if self._delta is not None:
            y = _lz(ed, y, 2.0 - self._pq, self._delta)
        return s, [mc[0] * y[0], mc[1] * y[1], mc[2] * y[2]]


class NFTSMC(SlidingModeController):
    """Nonsingular fast terminal SMC: surface (23), equivalent control (27) in the nonsingular
    form, fixed gain K (spec 5.3)."""

    name = "nftsmc"

    def reset(self) -> None:
        super().reset()
        P = self.P
        self._alpha = self.resolved.vec("alpha")
        self._beta = self.resolved.vec("beta")
        self._ab = float(P["a"]) / float(P["b"])  # floats, spec 8.1
        self._pq = float(P["p"]) / float(P["q"])
        self._lz_exp = 1.0 / (self._pq - 1.0)  # spec 8.2, see NTSMC
        self._cq = (float(P["q"]) / float(P["p"])) / self._beta  # c = q/(beta p)
        ab, pq = self._ab, self._pq
        self._al = self._alpha.tolist()
        self._alab = (self._alpha * ab).tolist()
        self._b = self._beta.tolist()
        self._cql = self._cq.tolist()
        self._mcq = (-self._cq).tolist()
        self._exps = np.array([ab] * 3 + [pq] * 3 + [ab - 1.0] * 3 + [2.0 - pq] * 3)
        self._fast = _fast_indices(self._exps)

    def surface(self, e: list[float], ed: list[float]) -> tuple[list[float], list[float]]:
        """Eq. (23) ``s = e + alpha sig(e)^(a/b) + beta sig(edot)^(p/q)`` and the nonsingular
        Eq. (27)-(28) target ``-(q/(beta p)) (1 + alpha (a/b) |e|^(a/b-1)) sig(edot)^(2-p/q)``."""
        e0, e1, e2 = e
        d0, d1, d2 = ed
        ae = [abs(e0), abs(e1), abs(e2)]
        ad = [abs(d0), abs(d1), abs(d2)]
        # |e|^(a/b), |ed|^(p/q), |e|^(a/b-1), |ed|^(2-p/q)
        pw = _powers(ae + ad + ae + ad, self._exps, self._fast)
        al, alab, b, mcq = self._al, self._alab, self._b, self._mcq
        ge = (_sgn(e0), _sgn(e1), _sgn(e2))
        gd = (_sgn(d0), _sgn(d1), _sgn(d2))
        s = [e[i] + al[i] * pw[i] * ge[i] + b[i] * (pw[3 + i] * gd[i]) for i in range(3)]
        one_n = [1.0 + alab[0] * pw[6], 1.0 + alab[1] * pw[7], 1.0 + alab[2] * pw[8]]  # 1 + N
        y = [pw[9] * gd[0], pw[10] * gd[1], pw[11] * gd[2]]
        if self._lz:
            cq, ts = self._cql, self.Ts
            delta = _power([cq[0] * one_n[0] * ts, cq[1] * one_n[1] * ts,
                            cq[2] * one_n[2] * ts], self._lz_exp)
            y = _lz(ed, y, 2.0 - self._pq, delta)
        return s, [mcq[0] * one_n[0] * y[0], mcq[1] * one_n[1] * y[1],
                   mcq[2] * one_n[2] * y[2]]


class BFANFTSMC(NFTSMC):
    """Barrier-function adaptive NFTSMC (spec 5.1): surface (23), u_eq (27), adaptive gain
    (31)-(33)."""

    name = "bfanftsmc"
    _capped = False

    def reset(self) -> None:
        super().reset()
        o = self.opts
        self.gain_law = AdaptiveBarrierGain(
            self.resolved.vec("rho"), self.resolved.vec("sigma"), self.eps,
            k_bar=self.resolved.vec("k_bar") if self._capped else None,
            barrier_fallback=bool(o.get("barrier_fallback")),
            barrier_kappa=float(o.get("barrier_kappa", 0.02)),
            freeze_on_saturation=bool(o.get("freeze_on_saturation")))

    def gain(self, t: float, s: list[float]) -> tuple[list[float], list[int], list[str]]:
        return self.gain_law.step_floats(t, s, self._sat_prev)


class MBFANFTSMC(BFANFTSMC):
    """Saturation-aware variant (spec 5.2): the gain capped at k_bar, Eqs. (70)-(72)."""

    name = "mbfanftsmc"
    _capped = True


CONTROLLERS: dict[str, type[SlidingModeController]] = {
    c.name: c for c in (CSMC, NTSMC, NFTSMC, BFANFTSMC, MBFANFTSMC)
}
