"""Statistics over repeated trials (``seeds:`` in the experiment YAML).

With ``seeds: [1, 2, ..., n]`` every controller runs once per seed (the seed is the plant's:
sensor noise, random disturbances without their own seed, dropouts), so a comparison of
controllers rests on n paired samples instead of one realisation. Per controller (a
*group*) and axis, :func:`group_stats` gives the mean, the sample standard deviation, the
range and a 95 % confidence interval of the mean of RMSE and MAXE (Student t,
``mean +- t_{0.975, n-1} s / sqrt(n)``); :func:`paired` compares every group with the first
one on the seeds both ran: the mean difference ``b - a`` with its 95 % t interval (the
differences are paired: the same seed means the same noise and disturbances for both), and
in how many seeds ``b`` had the smaller error. A difference whose interval excludes 0 is
unlikely to be a matter of the seed alone (two-sided, 5 %).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

AXES = ("x", "y", "theta")
KINDS = ("rmse", "maxe")

#: t_{0.975, df} for df = 1..30 (Student t, two-sided 95 %), from the standard tables
#: (e.g. NIST/SEMATECH e-Handbook, section 1.3.6.7.2)
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228,
         2.201, 2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086,
         2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


def t975(df: int) -> float:
    """The 97.5 % quantile of Student's t with ``df`` degrees of freedom (df >= 1); beyond the
    table, the Cornish-Fisher expansion to second order, ``z + (z^3 + z) / (4 df) +
    (5 z^5 + 16 z^3 + 3 z) / (96 df^2)`` (2.0394 at df 31 against 2.0395)."""
    if df < 1:
        raise ValueError(f"t quantile needs df >= 1, got {df}")
    if df <= len(_T975):
        return _T975[df - 1]
    z = 1.959964
    return z + (z ** 3 + z) / (4.0 * df) + (5 * z ** 5 + 16 * z ** 3 + 3 * z) / (96.0 * df * df)


def summary(values: Sequence[float]) -> dict[str, Any]:
    """mean, std (n - 1), min, max, n and the 95 % t interval of the mean (None for n < 2)."""
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    n = len(v)
    if n == 0:
        return {"n": 0, "mean": None, "std": None, "min": None, "max": None, "ci95": None}
    mean = math.fsum(v) / n
    if n < 2:
        return {"n": 1, "mean": mean, "std": None, "min": v[0], "max": v[0], "ci95": None}
    std = math.sqrt(math.fsum((x - mean) ** 2 for x in v) / (n - 1))
    h = t975(n - 1) * std / math.sqrt(n)
    return {"n": n, "mean": mean, "std": std, "min": min(v), "max": max(v),
            "ci95": [mean - h, mean + h]}


def _metric(entry: Mapping[str, Any], axis: str, kind: str) -> float | None:
    m = (entry.get("metrics") or {}).get(axis) or {}
    v = m.get(kind)
    return None if v is None else float(v)


def groups(entries: Sequence[Mapping[str, Any]]) -> dict[str, list[Mapping[str, Any]]]:
    """The report's trial entries by ``repeat_group`` (trial order), faulted ones left out; a
    group whose every repeat faulted is kept, empty."""
    out: dict[str, list[Mapping[str, Any]]] = {}
    for e in entries:
        g = e.get("repeat_group")
        if g:
            members = out.setdefault(g, [])
            if not e.get("faulted"):
                members.append(e)
    return out


def group_stats(members: Sequence[Mapping[str, Any]], faulted: int = 0) -> dict[str, Any]:
    """Per axis and metric kind, :func:`summary` over the group's trials; ``faulted``: the
    group's repeats left out because they faulted."""
    return {"seeds": [e.get("seed") for e in members], "faulted": faulted,
            "metrics": {a: {k: summary([_metric(e, a, k) for e in members]) for k in KINDS}
                        for a in AXES}}


def paired(a: Sequence[Mapping[str, Any]], b: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """``b - a`` per axis and kind over the seeds both groups ran: :func:`summary` of the
    differences, plus ``b_smaller`` (seeds where b's error is the smaller)."""
    by_seed = {e.get("seed"): e for e in a}
    pairs = [(by_seed[e.get("seed")], e) for e in b if e.get("seed") in by_seed]
    out: dict[str, Any] = {"seeds": [p[1].get("seed") for p in pairs], "metrics": {}}
    for axis in AXES:
        out["metrics"][axis] = {}
        for kind in KINDS:
            d = [(_metric(y, axis, kind), _metric(x, axis, kind)) for x, y in pairs]
            d = [(yb, xa) for yb, xa in d if yb is not None and xa is not None]
            s = summary([yb - xa for yb, xa in d])
            s["b_smaller"] = sum(1 for yb, xa in d if yb < xa)
            out["metrics"][axis][kind] = s
    return out


def repeats_report(entries: Sequence[Mapping[str, Any]]) -> dict[str, Any] | None:
    """The ``repeats`` section of report.json, or None when no trial is a repeat."""
    gs = groups(entries)
    if not gs:
        return None
    names = list(gs)
    base = names[0]  # the experiment's first controller, even if all its repeats faulted
    nfault = {g: sum(1 for e in entries if e.get("repeat_group") == g and e.get("faulted"))
              for g in names}
    return {"groups": {g: group_stats(m, nfault[g]) for g, m in gs.items()},
            "baseline": base,
            "paired": {g: paired(gs[base], gs[g]) for g in names[1:]},
            "method": "mean, sample std (n-1), range and Student-t 95 % interval of the mean "
                      "over the seeds; paired differences (same seed) against the first "
                      "controller; b_smaller: seeds where that controller's error is smaller"}
