"""Trial metrics (architecture.md section 8) and pass gates.

Definitions (spec section 6.2; the paper's Eq. (75) is inconsistent, these are ours and every
report says so), with ``e = P - P_d`` of the *true* pose, theta wrapped to (-pi, pi]:

* ``RMSE = sqrt(mean_k e_k^2)`` over the N samples, ``MAXE = max_k |e_k|`` (SI units);
* ``u.max_abs``: ``max |u|`` of the applied voltages over all samples and wheels [V];
* ``u.tv``: total variation per second, ``sum_wheels sum_k |u[k+1] - u[k]| / (t[N-1] - t[0])``
  [V/s] (the span the differences cover), a chattering measure;
* ``u.saturated_fraction``: fraction of (sample, wheel) pairs with ``|u_cmd| >= u_max``
  (non-finite commands count as saturated);
* ``band``: per axis, the first time from which ``|e_i| < 2 eps_i`` holds to the end
  (Eq. 36 bound), None if the last sample is outside.

All numbers are plain Python floats (JSON-ready); a statistic over no samples is None.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .result import TrialResult
from .spec import Gates, TrialSpec

AXES = ("x", "y", "theta")
#: the paper's eps (spec 5.4) [m, m, rad], used when the controller spec gives none
PAPER_EPS = (0.015, 0.015, 0.07)


def _f(v: Any) -> float | None:
    return None if v is None else float(v)


def axis_stats(e: np.ndarray) -> dict[str, dict[str, float | None]]:
    """``{axis: {"rmse", "maxe"}}`` of an (N, 3) error series (None for N = 0)."""
    out: dict[str, dict[str, float | None]] = {}
    for i, ax in enumerate(AXES):
        col = e[:, i] if e.shape[0] else None
        out[ax] = {"rmse": _f(np.sqrt(np.mean(col ** 2))) if col is not None else None,
                   "maxe": _f(np.max(np.abs(col))) if col is not None else None}
    return out


def controller_eps(trial: TrialSpec) -> tuple[float, float, float]:
    """eps (x, y, theta) from ``trial.controller.params`` (scalar broadcast), else the paper's."""
    v = trial.controller.params.get("eps", PAPER_EPS)
    arr = np.asarray(v, dtype=float).reshape(-1)
    if arr.shape == (1,):
        arr = np.repeat(arr, 3)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"trial {trial.name!r}: controller eps = {v!r}: expected a number or "
                         f"3 finite numbers > 0 (x m, y m, theta rad)")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


def band_entry_time(t: np.ndarray, e: np.ndarray, bound: float) -> float | None:
    """First t_k with ``|e_j| < bound`` for every j >= k; None if ``|e_last| >= bound``."""
    if t.shape[0] == 0:
        return None
    outside = np.flatnonzero(~(np.abs(e) < bound))
    if outside.size == 0:
        return float(t[0])
    last = int(outside[-1])
    return None if last == t.shape[0] - 1 else float(t[last + 1])


def u_stats(result: TrialResult) -> dict[str, Any]:
    """Actuator statistics of a result (see the module docstring)."""
    u, u_cmd, t = result.u, result.u_cmd, result.t
    n = u.shape[0]
    if n == 0:
        return {"max_abs": None, "tv": None, "saturated_fraction": None,
                "per_wheel": {"max_abs": [None] * 4, "tv": [None] * 4,
                              "saturated_fraction": [None] * 4}}
    span = float(t[-1] - t[0])
    max_w = np.max(np.abs(u), axis=0)
    var_w = np.sum(np.abs(np.diff(u, axis=0)), axis=0)
    tv_w = var_w / span if span > 0 else np.full(4, np.nan)
    sat = ~(np.abs(u_cmd) < result.u_max)  # NaN counts as saturated
    sat_w = np.mean(sat, axis=0)
    return {
        "max_abs": float(np.max(max_w)),
        "tv": float(np.sum(var_w) / span) if span > 0 else None,
        "saturated_fraction": float(np.mean(sat)),
        "per_wheel": {"max_abs": [float(v) for v in max_w],
                      "tv": [float(v) if span > 0 else None for v in tv_w],
                      "saturated_fraction": [float(v) for v in sat_w]},
    }


def _window_mask(t: np.ndarray, start: float, end: float | None) -> np.ndarray:
    m = t >= start
    if end is not None:
        m &= t <= end
    return m


def compute_metrics(result: TrialResult, trial: TrialSpec) -> dict[str, Any]:
    """Metrics of one trial.

    Returns
    -------
    dict
        ``{"x": {"rmse", "maxe"}, "y": ..., "theta": ...}`` over the whole trial [m, rad],
        ``"windows": {name: {axis: {"rmse", "maxe"}}}`` (samples with start <= t <= end),
        ``"u": {"max_abs" [V], "tv" [V/s], "saturated_fraction", "per_wheel": {...}}``,
        ``"band": {axis: s or None}``, ``"band_eps"`` (the eps used), ``"samples"``,
        ``"duration_s"`` (N Ts, the time the samples cover), ``"definitions"``, and
        ``"gated"`` (stats over t >= gates.after_s) when the trial has gates.
    """
    e = result.error("truth")
    t = result.t
    out: dict[str, Any] = dict(axis_stats(e))
    out["windows"] = {w.name: axis_stats(e[_window_mask(t, w.start_s, w.end_s)])
                      for w in trial.windows}
    out["u"] = u_stats(result)
    eps = controller_eps(trial)
    out["band"] = {ax: band_entry_time(t, e[:, i], 2.0 * eps[i]) for i, ax in enumerate(AXES)}
    out["band_eps"] = list(eps)
    out["samples"] = result.samples
    out["duration_s"] = result.samples * trial.control_period_ns / 1e9
    out["definitions"] = ("RMSE = sqrt(mean(e^2)) over the N samples, MAXE = max|e| (SI units, "
                          "true pose, theta error wrapped); u.tv = sum over wheels of "
                          "sum_k |u[k+1]-u[k]| / (t[N-1]-t[0]) [V/s]; saturated_fraction over "
                          "(sample, wheel) pairs with |u_cmd| >= u_max")
    if trial.gates is not None:
        out["gated"] = {"after_s": float(trial.gates.after_s),
                        **axis_stats(e[t >= trial.gates.after_s])}
    return out


def evaluate_gates(metrics: dict[str, Any], result: TrialResult,
                   gates: Gates | None) -> tuple[bool | None, list[str]]:
    """Check a trial against its pass gates (over samples with ``t >= gates.after_s``).

    Returns
    -------
    (passed, reasons)
        ``passed`` is None when there are no gates; ``reasons`` lists every failed bound
        (and a fault, or no samples after ``after_s``).
    """
    if gates is None:
        return None, []
    for kind, bounds in (("maxe", gates.maxe), ("rmse", gates.rmse)):
        for ax, v in bounds.items():
            if ax not in AXES:
                raise ValueError(f"gates.{kind}: unknown axis {ax!r}; use {list(AXES)}")
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"gates.{kind}.{ax} = {v!r}: expected a finite number >= 0 "
                                 f"(m or rad)")
    reasons: list[str] = []
    if result.faulted:
        reasons.append(f"trial faulted: {result.faulted}")
    gated = metrics.get("gated")
    if gated is None or gated.get("after_s") != float(gates.after_s):
        gated = axis_stats(result.error("truth")[result.t >= gates.after_s])
    n_after = int(np.count_nonzero(result.t >= gates.after_s))
    if n_after == 0:
        reasons.append(f"no samples at t >= after_s = {gates.after_s:g} s "
                       f"(trial has {result.samples} samples)")
        return False, reasons
    for kind, bounds in (("maxe", gates.maxe), ("rmse", gates.rmse)):
        for ax, bound in bounds.items():
            val = gated[ax][kind]
            if val is None or not val <= bound:  # in the report's units: mm, deg
                reasons.append(f"{kind} {ax} = {_mm_deg(ax, val)} > {_mm_deg(ax, bound)} "
                               f"(t >= {gates.after_s:g} s)" if val is not None else
                               f"{kind} {ax}: no value")
    return not reasons, reasons


def _mm_deg(axis: str, v: float) -> str:
    """An error on ``axis`` (x, y [m]; theta [rad]) as report.md shows it (mm, deg)."""
    return f"{math.degrees(v):.4g} deg" if axis == "theta" else f"{v * 1e3:.4g} mm"


__all__ = ["AXES", "PAPER_EPS", "axis_stats", "band_entry_time", "compute_metrics",
           "controller_eps", "evaluate_gates", "u_stats"]
