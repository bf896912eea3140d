"""Adaptive / barrier switching-gain laws, spec 5.1 Eqs. (31)-(33) and 5.2 Eqs. (70)-(72)."""

from __future__ import annotations

import math

import numpy as np

PHASE_FIXED, PHASE_INTEGRAL, PHASE_BARRIER = 0, 1, 2


def barrier(s_abs: np.ndarray | float, eps: np.ndarray | float) -> np.ndarray:
    """Eq. (32): ``f_b(s) = |s| / (eps - |s|)``, defined for |s| < eps; +inf at or beyond eps.

    (Beyond eps the printed formula turns negative: spec 8.3. We return +inf there, which is the
    MBF reading of 5.2 and which the callers below never let reach the motors.)
    """
    s_abs = np.abs(np.asarray(s_abs, dtype=float))
    eps = np.asarray(eps, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(s_abs < eps, s_abs / (eps - s_abs), np.inf)
    return out


class AdaptiveBarrierGain:
    """Per-axis gain k_hat of BFANFTSMC (k_bar = None) or MBFANFTSMC (k_bar given).

    Phase 1 (until the first time |s_i| <= eps_i/2): ``dk/dt = rho exp(sigma |s|) |s|``, k(0) = 0,
    integrated by the rectangle rule at the current stamp, ``k_n = k_(n-1) + (t_n - t_(n-1))
    rho exp(sigma |s_n|) |s_n|`` (Eq. 31). Phase 2: the
    barrier ``k = f_b(s) = |s|/(eps - |s|)`` (Eq. 32). MBF caps both at k_bar (Eqs. 70-72), with
    f_b = +inf for |s| >= eps (spec 5.2).

    The switch is applied at the sample where ``|s_i| <= eps_i/2`` is first seen (so a trial that
    starts inside the band is in phase 2 from t = 0).

    Options (spec 8, off by default):

    - ``barrier_fallback`` (8.3): at ``|s| >= (1 - kappa) eps`` go back to phase 1, starting from
      ``k >= f_b((1 - kappa) eps)``, and re-switch at eps/2.
    - ``freeze_on_saturation`` (8.5): the phase-1 integral does not grow while the actuator
      saturated at the previous step.

    Paper variant safety (spec 8.3): where the barrier is undefined (|s| >= eps) and nothing caps
    it, the last finite gain is held and an event is counted: a non-finite or negative gain never
    reaches the output.
    """

    def __init__(self, rho: np.ndarray, sigma: np.ndarray, eps: np.ndarray,
                 k_bar: np.ndarray | None = None, barrier_fallback: bool = False,
                 barrier_kappa: float = 0.02, freeze_on_saturation: bool = False) -> None:
        self.rho = np.asarray(rho, dtype=float)
        self.sigma = np.asarray(sigma, dtype=float)
        self.eps = np.asarray(eps, dtype=float)
        self.k_bar = None if k_bar is None else np.asarray(k_bar, dtype=float)
        self.barrier_fallback = barrier_fallback
        self.kappa = float(barrier_kappa)
        self.freeze_on_saturation = freeze_on_saturation
        # plain floats for the per-step loop (numpy element access costs ~0.1 us each)
        self._rho = self.rho.tolist()
        self._sigma = self.sigma.tolist()
        self._eps = self.eps.tolist()
        self._k_bar = None if self.k_bar is None else self.k_bar.tolist()
        self.reset()

    def reset(self) -> None:
        self.integral = [0.0, 0.0, 0.0]  # phase-1 integral of Eq. (31)/(70)
        self.k = [0.0, 0.0, 0.0]  # last output gain
        self.phase = [PHASE_INTEGRAL] * 3
        self.t_prev: float | None = None
        self.t_switch: list[float | None] = [None, None, None]  # t_i*
        self.events: dict[str, int] = {}

    def _event(self, name: str, out: list[str]) -> None:
        self.events[name] = self.events.get(name, 0) + 1
        out.append(name)

    def step(self, t: float, s: np.ndarray, saturated: bool = False) -> tuple[np.ndarray, np.ndarray,
                                                                             list[str]]:
        """Advance to time t [s] with sliding variable s; return (k_hat, phase, events)."""
        k, phase, events = self.step_floats(t, np.asarray(s, dtype=float).tolist(), saturated)
        return np.array(k), np.array(phase), events

    def step_floats(self, t: float, s: list[float], saturated: bool = False
                    ) -> tuple[list[float], list[int], list[str]]:
        """:meth:`step` on 3 plain floats; returns this law's own lists (k_hat, phase): copy
        them to keep them past the next step."""
        dt = 0.0 if self.t_prev is None else max(0.0, t - self.t_prev)
        self.t_prev = t
        events: list[str] = []
        k_out = [0.0, 0.0, 0.0]
        k_prev, phase, integral = self.k, self.phase, self.integral
        k_bar = self._k_bar
        for i in range(3):
            si = abs(s[i])
            eps = self._eps[i]
            if not math.isfinite(si):
                self._event(f"non-finite s on axis {i}: gain held", events)
                k_out[i] = k_prev[i]
                continue
            if phase[i] == PHASE_BARRIER and self.barrier_fallback and \
                    si >= (1.0 - self.kappa) * eps:
                # 8.3: leave the barrier before it turns singular; restart the integral law from
                # at least the barrier's value at the fallback threshold.
                kb = (1.0 - self.kappa) / self.kappa  # f_b((1-kappa) eps), = 49 for kappa = 0.02
                integral[i] = max(integral[i], k_prev[i], kb)
                phase[i] = PHASE_INTEGRAL
                self._event(f"barrier fallback on axis {i}", events)
            if phase[i] == PHASE_INTEGRAL:
                if si <= 0.5 * eps:
                    phase[i] = PHASE_BARRIER
                    if self.t_switch[i] is None:
                        self.t_switch[i] = t
                else:
                    if not (self.freeze_on_saturation and saturated):
                        # exp overflows past 709: the integral is then +inf, and the hold
                        # below keeps the last finite gain (spec 8.3)
                        arg = self._sigma[i] * si
                        rate = self._rho[i] * math.exp(arg) * si if arg < 700.0 else math.inf
                        integral[i] += dt * rate
                    k = integral[i]
            if phase[i] == PHASE_BARRIER:
                k = si / (eps - si) if si < eps else math.inf
            if k_bar is not None:
                k = min(k, k_bar[i])
            if not math.isfinite(k) or k < 0.0:
                self._event(f"barrier undefined (|s| >= eps) on axis {i}: last finite gain held",
                            events)
                k = k_prev[i]
            k_out[i] = k
        self.k = k_out
        return k_out, phase, events
