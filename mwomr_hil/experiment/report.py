"""``report.json`` (the contract of architecture.md section 8), ``report.md`` and figures.

``report.json`` (SI units: m, rad, V, s)::

    {"experiment": str, "trials": [{"name", "controller", "trajectory", "samples",
      "duration_s", "metrics": {"x": {"rmse", "maxe"}, "y": {...}, "theta": {...},
                                "u": {"max_abs", "tv", "saturated_fraction"}, ...},
      "passed": bool | null, "mcap": str | null,
      # extra keys: "label", "trajectory_params", "windows", "band", "faulted",
      #   "controller_params", "options", "enabled_fixes", "warnings", "gates_reasons",
      #   "feedback", "events",
      #   "estimation": {"x", "y", "theta": {"rmse", "maxe"}}  (estimate - truth; issue 4)
      #   "metrics_vs_estimate": {"x", "y", "theta": {"rmse", "maxe"}}  (estimate - reference)
      #   "hosts": {node: {"offset_ns", "error_bound_ns", "latency_ns", "rtt_min_ns", ...}}
      #     (nodes: external, issue 6: each node's clock minus the manager's, measured before
      #     the trial; {} when the manager started the nodes itself, on its own host)
      #   "node_handlers": {node: {key: {"messages", "us_per_step", "us_per_message"}}}
      #     (distributed runs: the wall time in each node's handlers of each input key,
      #     from its status counters; {} in process)
      #   "dropped_messages": {key: {"topic", "count", "log_time_ns", "error"}}  (read from
      #     an MCAP: messages that did not decode, dropped; the first one's log time and error)
     }], ...}

``passed`` is null when the experiment has no gates. Non-finite numbers become null (JSON has
no NaN). ``report.md`` shows the same numbers in mm and degrees like the paper's Tables 2-3,
beside the paper's own values for its two cases, plus every configuration value the paper
does not give.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from .metrics import axis_stats
from .repeats import repeats_report
from .result import TrialResult
from .spec import ExperimentSpec, MetricWindow, TrialSpec

AXES = ("x", "y", "theta")
AXIS_TITLE = {"x": "X", "y": "Y", "theta": "θ"}
AXIS_UNIT = {"x": "mm", "y": "mm", "theta": "deg"}

METRIC_DEFINITION = ("RMSE = sqrt(mean(e^2)) over the N samples, MAXE = max|e|, per axis, "
                     "e = P - P_d of the true pose (theta error wrapped to (-pi, pi])")

#: The paper's Tables 2 and 3 (spec section 7): axis -> controller -> (RMSE, MAX).
#: RMSE in the paper's unstated unit (spec 6.2), MAX in mm (x, y) and deg (theta, inferred).
PAPER_TABLES: dict[int, dict[str, Any]] = {
    2: {"title": "Table 2 (Case 1, lemniscate)",
        "rows": {
            "csmc": {"x": (83.3443, 19.5), "y": (29.8249, 27.5), "theta": (10.6019, 4.22)},
            "ntsmc": {"x": (80.3713, 18.4), "y": (24.7306, 27.1), "theta": (9.9900, 4.05)},
            "nftsmc": {"x": (75.0261, 22.1), "y": (22.6643, 24.2), "theta": (7.7377, 4.95)},
            "bfanftsmc": {"x": (64.3143, 11.3), "y": (20.8301, 13.4), "theta": (7.7185, 3.88)},
        }},
    3: {"title": "Table 3 (Case 2, circle with actuator saturation)",
        "rows": {
            "bfanftsmc": {"x": (43.3134, 17.5), "y": (116.699, 18.9), "theta": (9.6591, 2.87)},
            "mbfanftsmc": {"x": (43.6792, 23.1), "y": (121.771, 19.1),
                           "theta": (20.9871, 3.71)},
        }},
}

PAPER_NOTE = ("† The paper's RMSE column has no clear unit: it exceeds MAX in 14 of 16 rows, "
              "impossible for one unit, and its quoted improvements (22.83 %, 19.98 %, 14.28 %) "
              "match the X RMSE column, so that column is probably in another unit "
              "(spec section 6.2). Its θ MAX unit (deg) is inferred. Compare MAXE with MAX; "
              "treat the paper's RMSE as relative only.")


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------

def jsonable(x: Any) -> Any:
    """Plain JSON types: numpy -> python, tuples -> lists, NaN/inf -> None."""
    if isinstance(x, Mapping):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        v = float(x)
        return v if math.isfinite(v) else None
    if x is None or isinstance(x, str):
        return x
    if isinstance(x, Path):
        return str(x)
    return repr(x)


def _num(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def fmt_axis(v: Any, axis: str) -> str:
    """An SI error (m or rad) shown like the paper: mm with 2 decimals, deg with 3."""
    f = _num(v)
    if f is None:
        return "—"
    return f"{f * 1e3:.2f}" if axis in ("x", "y") else f"{math.degrees(f):.3f}"


def _fmt_value(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{k}: {_fmt_value(x)}" for k, x in v.items()) + "}"
    return str(v)


def _controller_description(trial: TrialSpec, result: TrialResult | None) -> dict[str, Any]:
    """Resolved parameters, options, enabled fixes and warnings of a trial's controller.

    From the run (``result.meta["controller"]``, the controller's ``describe()``) when there,
    else resolved here from the spec with :func:`mwomr_hil.control.resolve_params`.
    """
    desc = dict((result.meta.get("controller") if result is not None else None) or {})
    if "params" not in desc:
        try:
            from ..control import resolve_params
            rp = resolve_params(trial.controller.name, trial.controller.params,
                                trial.controller.options)
            desc.update(params={k: list(v) if isinstance(v, tuple) else v
                                for k, v in rp.values.items()},
                        options=dict(rp.options), warnings=list(rp.warnings))
        except Exception as exc:  # an invalid spec: report what was asked for
            desc.update(params=dict(trial.controller.params),
                        options=dict(trial.controller.options),
                        warnings=[f"parameters could not be resolved: {exc}"])
    desc.setdefault("enabled_fixes",
                    sorted(k for k, v in desc.get("options", {}).items() if v is True))
    warnings = list(dict.fromkeys([*trial.warnings, *desc.get("warnings", [])]))
    desc["warnings"] = warnings
    return desc


def _band(desc: Mapping[str, Any], metrics: Mapping[str, Any]) -> dict[str, Any] | None:
    """Per axis, the error bound 2 eps of Eq. (36) [m, m, rad] and the time the error entered
    it for good (``metrics["band"]``, None if it never did or the metrics lack it).

    eps is the one the metrics used (``band_eps``), else the controller's resolved eps."""
    eps = metrics.get("band_eps")
    if eps is None:
        eps = desc.get("params", {}).get("eps")
    if eps is None:
        return None
    e = np.broadcast_to(np.asarray(eps, dtype=float), (3,))
    entered = metrics.get("band") if isinstance(metrics.get("band"), Mapping) else {}
    return {a: {"bound": 2.0 * float(v), "entered_s": entered.get(a)}
            for a, v in zip(AXES, e)}


def _metrics_of(result: TrialResult, trial: TrialSpec) -> tuple[dict[str, Any], str | None]:
    if result.samples == 0:
        return ({a: {"rmse": None, "maxe": None} for a in AXES}
                | {"u": {"max_abs": None, "tv": None, "saturated_fraction": None}},
                "no samples")
    from .metrics import compute_metrics
    try:
        return dict(compute_metrics(result, trial)), None
    except Exception as exc:  # a broken result must not lose the other trials' report
        return ({a: {"rmse": None, "maxe": None} for a in AXES},
                f"metrics could not be computed: {type(exc).__name__}: {exc}")


def _gates_of(metrics: dict[str, Any], result: TrialResult, trial: TrialSpec
              ) -> tuple[bool | None, list[str]]:
    if trial.gates is None:
        return None, []
    reasons: list[str] = []
    passed: bool = False
    if result.samples > 0:
        from .metrics import evaluate_gates
        try:
            ok, reasons = evaluate_gates(metrics, result, trial.gates)
            passed = bool(ok)
            reasons = list(reasons)
        except Exception as exc:
            reasons = [f"gates could not be evaluated: {type(exc).__name__}: {exc}"]
    if result.faulted:
        passed = False
        if not any(r.startswith("trial faulted") for r in reasons):
            reasons = [f"trial faulted: {result.faulted}", *reasons]
    return passed, reasons


# --------------------------------------------------------------------------------------------
# report.json
# --------------------------------------------------------------------------------------------

def _estimation_stats(result: TrialResult) -> dict[str, Any]:
    """Estimate - truth per axis (theta wrapped): zero when the controller ran on truth."""
    d = result.est - result.truth
    if d.shape[0]:
        d[:, 2] = np.mod(d[:, 2] + np.pi, 2 * np.pi) - np.pi
    return axis_stats(d)


def _estimation_lines(report: Mapping[str, Any]) -> list[str]:
    rows = [[t["label"], str(t.get("feedback", ""))]
            + [fmt_axis(t["estimation"][a][k], a) for a in AXES for k in ("rmse", "maxe")]
            for t in report["trials"] if t.get("estimation")]
    if not rows:
        return []
    header = ["trial", "feedback"] + [f"{AXIS_TITLE[a]} {k} [{AXIS_UNIT[a]}]"
                                      for a in AXES for k in ("RMSE", "MAXE")]
    return ["## Estimation", "",
            "The pose the controller used minus the true pose (zero when it ran on truth); "
            "report.json also gives the tracking errors against the estimate "
            "(`metrics_vs_estimate`).", ""] + _table(header, rows) + [""]


def _node_handlers(result: TrialResult) -> dict[str, dict[str, dict[str, float]]]:
    """Per node and input key of a distributed trial: messages handled, and the wall time
    in their handlers per control step and per message [us] ({} in process)."""
    steps = max(1, result.samples)
    return {node: {key: {"messages": int(v["messages"]),
                         "us_per_step": v["ns"] / steps / 1e3,
                         "us_per_message": v["ns"] / max(1, v["messages"]) / 1e3}
                   for key, v in sorted(keys_.items())}
            for node, keys_ in sorted((result.meta.get("handlers") or {}).items())}


def _handler_lines(report: Mapping[str, Any]) -> list[str]:
    """The nodes' handler time per step, one row per trial and node (distributed runs)."""
    rows = []
    for t in report["trials"]:
        for node, ks in (t.get("node_handlers") or {}).items():
            parts = [f"{k} {v['us_per_step']:.0f}" for k, v in ks.items()
                     if v["us_per_step"] >= 0.5]
            if parts:
                rows.append([t["label"], node, ", ".join(parts)])
    if not rows:
        return []
    return ["## Where the step goes", "",
            "Wall time inside each node's message handlers per control step [us], by input "
            "key (the node's status counters `handler_ns.<key>`, over the trial). In lockstep "
            "the stages wait for each other, so a step takes at least the twin's, the "
            "estimator's and the controller's handler times plus the three hops; the "
            "manager's recorder runs beside them.", ""] \
        + _table(["trial", "node", "handler time per step [us], by input key"], rows) + [""]


def _hosts_lines(report: Mapping[str, Any]) -> list[str]:
    """Clock offset and latency per external node (issue 6), one row per trial and node."""
    rows: list[list[str]] = []
    for t in report["trials"]:
        for node, h in sorted((t.get("hosts") or {}).items()):
            if not isinstance(h, Mapping):
                continue
            if "error" in h:
                rows.append([t["label"], node, str(h.get("host") or "?"), "—", "—", "—", "—",
                             f"not measured: {h['error']}"])
                continue

            def ms(k: str, h: Mapping[str, Any] = h) -> str:
                v = _num(h.get(k))
                return "—" if v is None else f"{v / 1e6:.3f}"
            host = str(h.get("host") or "?")
            if h.get("scheduling"):  # fifo:N under --rt-priority N, else other
                host += f" ({h['scheduling']})"
            rows.append([t["label"], node, host, ms("offset_ns"),
                         ms("error_bound_ns"), ms("latency_ns"), ms("rtt_median_ns"),
                         f"{h.get('samples', '?')} exchanges, {h.get('lost', 0)} lost"])
    if not rows:
        return []
    header = ["trial", "node", "host (scheduling)", "clock offset [ms]", "± bound [ms]",
              "latency [ms]", "median RTT [ms]", "measurement"]
    return ["## Hosts", "",
            "Nodes started on other hosts (`nodes: external`): each node's clock minus the "
            "manager's, and the one-way latency from the manager (half the least round trip), "
            "from NTP-style exchanges just before the trial (RFC 5905 section 8); the true "
            "offset lies within ± bound whatever the path asymmetry. Nothing in a trial depends "
            "on these clocks agreeing (lockstep stamps are simulation time; a real-time epoch "
            "is set on the twin's clock).", ""] + _table(header, rows) + [""]


def build_report(exp: ExperimentSpec, trials: Sequence[TrialSpec],
                 results: Sequence[TrialResult], out_dir: str | Path,
                 mcap_paths: Sequence[str | Path | None] | None = None, *,
                 metrics: Sequence[Mapping[str, Any]] | None = None,
                 figures: bool = True) -> dict[str, Any]:
    """Compute metrics and gates, write ``report.json``, ``report.md`` and the figures.

    Parameters
    ----------
    exp
        The experiment (name, description, raw YAML for the configuration section).
    trials, results
        The trials that ran and their results, in the same order.
    out_dir
        Output directory (created).
    mcap_paths
        One MCAP path (or None) per trial.
    metrics
        Precomputed metrics per trial; default :func:`mwomr_hil.experiment.metrics.
        compute_metrics`.
    figures
        Also write the PNG figures (:mod:`mwomr_hil.experiment.plots`).

    Returns
    -------
    dict
        The report, as written to ``report.json``.
    """
    trials, results = list(trials), list(results)
    if len(trials) != len(results):
        raise ValueError(f"build_report: {len(trials)} trials but {len(results)} results")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mcaps = list(mcap_paths) if mcap_paths is not None else [None] * len(trials)
    entries: list[dict[str, Any]] = []
    bands: list[list[float] | None] = []
    for i, (trial, result) in enumerate(zip(trials, results)):
        if metrics is not None:
            m, m_err = dict(metrics[i]), None
        else:
            m, m_err = _metrics_of(result, trial)
        windows = m.pop("windows", None)
        passed, reasons = _gates_of(m, result, trial)
        desc = _controller_description(trial, result)
        band = _band(desc, m)
        bands.append([band[a]["bound"] for a in AXES] if band else None)
        ts = 1.0 / trial.control_rate_hz
        entry = {
            "name": trial.name,
            "controller": trial.controller.name,
            "label": (trial.controller.display if trial.repeat_group is None
                      else f"{trial.controller.display} s{trial.plant.seed}"),
            "trajectory": trial.trajectory.kind,
            "trajectory_params": trial.trajectory.describe(),
            "samples": result.samples,
            "duration_s": result.samples * ts,
            "metrics": m,
            "passed": passed,
            "mcap": str(mcaps[i]) if mcaps[i] is not None else None,
            "windows": windows,
            "band": band,
            "faulted": result.faulted,
            "controller_params": desc.get("params", {}),
            "options": desc.get("options", {}),
            "enabled_fixes": desc.get("enabled_fixes", []),
            "warnings": desc["warnings"] + ([m_err] if m_err else []),
            "gates_reasons": reasons,
            "feedback": result.meta.get("feedback", trial.feedback),
            "events": list(result.events[:50]),
            # issue 4: how good the pose the controller used was, and the tracking error the
            # controller itself saw (``metrics`` is against the truth)
            "estimation": _estimation_stats(result),
            "metrics_vs_estimate": axis_stats(result.error("estimate")),
            "hosts": dict(result.meta.get("hosts") or {}),  # issue 6 (nodes: external)
            "node_handlers": _node_handlers(result),  # where a step's time goes, per node
            "faults": [dict(f) for f in trial.plant.faults],  # plant.faults, as configured
            "fault_counters": dict(result.meta.get("fault_counters") or {}),  # what they did
            # read from a file: per key, the messages that did not decode (dropped, counted)
            "dropped_messages": dict(result.meta.get("dropped_messages") or {}),
            "repeat_group": trial.repeat_group,  # seeds: the controller this repeat is of
            "seed": trial.plant.seed,
        }
        entries.append(entry)
    figs: dict[str, Path] = {}
    if figures and results:
        from .plots import make_figures
        figs = make_figures(results, out, bands)
    report = jsonable({
        "experiment": exp.name,
        "description": exp.description,
        "source": exp.source,
        "mwomr_hil_version": __version__,
        "units": "SI: m, rad, V, s",
        "metric_definition": METRIC_DEFINITION,
        "trials": entries,
        "figures": [f for f in _figure_names() if f in figs],
        "warnings": list(exp.warnings),
        "repeats": repeats_report(entries),  # seeds: statistics over the repeats, else None
    })
    with open(out / "report.json", "w", encoding="utf-8") as fh:
        json.dump(report, fh, indent=2, allow_nan=False)
        fh.write("\n")
    (out / "report.md").write_text(render_markdown(exp, trials, results, report),
                                   encoding="utf-8")
    return report


def dropped_text(dropped: Mapping[str, Mapping[str, Any]]) -> str:
    """'N undecodable message(s) dropped: <channel>: n (the first at log time T ns: why);
    ...' for a warning or a report (``dropped``: per key, as
    :func:`~mwomr_hil.experiment.recorder.read_trial` gives it)."""
    n = sum(d["count"] for d in dropped.values())
    return f"{n} undecodable message{'s' if n != 1 else ''} dropped: " + "; ".join(
        f"{d['topic']}: {d['count']} (the first at log time {d['log_time_ns']} ns: "
        f"{d['error']})" for _, d in sorted(dropped.items()))


def _figure_names() -> list[str]:
    from .plots import FIGURES
    return list(FIGURES)


def exit_status(results: Sequence[TrialResult], report: Mapping[str, Any]) -> int:
    """0: every trial ran to the end and every gate holds; 1: a gate failed or a trial
    faulted (architecture.md section 8)."""
    if any(r.faulted for r in results):
        return 1
    if any(t.get("faulted") or t.get("passed") is False for t in report.get("trials", [])):
        return 1
    return 0


# --------------------------------------------------------------------------------------------
# report.md
# --------------------------------------------------------------------------------------------

def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return lines


def _paper_cell(v: float | None, mark: str = "") -> str:
    return "—" if v is None else f"{v:g}{mark}"


def _metric_rows(report: Mapping[str, Any], paper: Mapping[str, Any] | None) -> list[list[str]]:
    rows: list[list[str]] = []
    shown: set[str] = set()
    for t in report["trials"]:
        m = t["metrics"]
        # a faulted trial's errors are over the samples before the fault (or what a cut
        # file held): marked in the row, so that they are not read as a full trial's
        row = [f"{t['label']}" + (" (FAULTED: see Faults)" if t.get("faulted") else "")]
        for a in AXES:
            row += [fmt_axis((m.get(a) or {}).get("rmse"), a),
                    fmt_axis((m.get(a) or {}).get("maxe"), a)]
        rows.append(row + [str(t["samples"])])
        if paper and t["controller"] in paper["rows"] and t["controller"] not in shown:
            shown.add(t["controller"])
            p = paper["rows"][t["controller"]]
            prow = [f"*paper: {t['controller'].upper()}*"]
            for a in AXES:
                prow += [_paper_cell(p[a][0], " †"), _paper_cell(p[a][1])]
            rows.append(prow + ["—"])
    return rows


def _u_rows(report: Mapping[str, Any]) -> tuple[list[str], list[list[str]]]:
    header = ["trial", "wheel", "max \\|u\\| [V]", "TV(u) [V/s]", "saturated [%]"]
    rows: list[list[str]] = []

    def cells(mx: Any, tv: Any, sat: Any) -> list[str]:
        mx, tv, sat = _num(mx), _num(tv), _num(sat)
        return ["—" if mx is None else f"{mx:.3f}", "—" if tv is None else f"{tv:.2f}",
                "—" if sat is None else f"{100 * sat:.1f}"]

    for t in report["trials"]:
        u = t["metrics"].get("u") or {}
        pw = u.get("per_wheel") or {}
        for w in range(4 if pw else 0):
            def at(k: str) -> Any:
                v = pw.get(k)
                return v[w] if isinstance(v, list) and w < len(v) else None
            rows.append([t["label"], f"u{w + 1}",
                         *cells(at("max_abs"), at("tv"), at("saturated_fraction"))])
        rows.append([t["label"], "all" if not pw else "all (max, sum, mean)",
                     *cells(u.get("max_abs"), u.get("tv"), u.get("saturated_fraction"))])
    return header, rows


def _gate_lines(trials: Sequence[TrialSpec], report: Mapping[str, Any]) -> list[str]:
    gates = next((t.gates for t in trials if t.gates is not None), None)
    if gates is None:
        return ["No pass gates in this experiment (`pass:` not given): `passed` is null."]
    bounds = []
    for kind, d in (("MAXE", gates.maxe), ("RMSE", gates.rmse)):
        for a, v in d.items():
            bounds.append(f"{kind} {AXIS_TITLE.get(a, a)} < {fmt_axis(v, a)} "
                          f"{AXIS_UNIT.get(a, '')}")
    lines = [f"Gates over t ≥ {gates.after_s:g} s: " + "; ".join(bounds) + ".", ""]
    rows = []
    for t in report["trials"]:
        verdict = {True: "PASS", False: "FAIL", None: "—"}[t["passed"]]
        rows.append([t["label"], verdict, "; ".join(t["gates_reasons"]) or ""])
    return lines + _table(["trial", "result", "reasons"], rows)


def _windows_lines(trials: Sequence[TrialSpec], report: Mapping[str, Any]) -> list[str]:
    if all(t.windows == (MetricWindow("whole"),) for t in trials):
        return []  # only the default whole-trial window: the table above
    names: list[str] = []
    for t in report["trials"]:
        for w in (t.get("windows") or {}):
            if w not in names:
                names.append(w)
    if not names:
        return []
    lines = ["## Metrics per window", ""]
    header = ["window", "trial"] + [f"{AXIS_TITLE[a]} {k} [{AXIS_UNIT[a]}]"
                                    for a in AXES for k in ("RMSE", "MAXE")]
    rows = []
    for w in names:
        for t in report["trials"]:
            wm = (t.get("windows") or {}).get(w)
            if not isinstance(wm, Mapping):
                continue
            row = [w, t["label"]]
            for a in AXES:
                row += [fmt_axis((wm.get(a) or {}).get("rmse"), a),
                        fmt_axis((wm.get(a) or {}).get("maxe"), a)]
            rows.append(row)
    return lines + _table(header, rows) + [""]


def _pm(s: Mapping[str, Any], scale: float, digits: int) -> str:
    if s.get("mean") is None:
        return "–"
    if s.get("std") is None:
        return f"{s['mean'] * scale:.{digits}f}"
    return f"{s['mean'] * scale:.{digits}f} ± {s['std'] * scale:.{digits}f}"


def _ci(s: Mapping[str, Any], scale: float, digits: int) -> str:
    ci = s.get("ci95")
    if not ci:
        return "–"
    lo, hi = ci[0] * scale, ci[1] * scale
    mark = " *" if lo > 0 or hi < 0 else ""
    return f"[{lo:+.{digits}f}, {hi:+.{digits}f}]{mark}"


def _repeats_lines(report: Mapping[str, Any]) -> list[str]:
    """``seeds:``: mean ± std over the repeats per controller, and the paired differences."""
    rep = report.get("repeats")
    if not rep:
        return []
    groups = rep["groups"]
    scale = {a: (1e3 if a != "theta" else 180.0 / math.pi) for a in AXES}
    dig = {a: (2 if a != "theta" else 3) for a in AXES}
    lines = ["## Repeats over seeds", "",
             "Each controller ran once per seed of `seeds:` (the plant's seed: sensor noise, "
             "random disturbances without their own seed). Mean ± sample standard deviation "
             "over the seeds (n per row; faulted repeats left out).", ""]
    header = ["controller", "n (faulted)"] + [f"{AXIS_TITLE[a]} {k} [{AXIS_UNIT[a]}]"
                                              for a in AXES for k in ("RMSE", "MAXE")]
    rows = []
    for g, st in groups.items():
        m = st["metrics"]
        nf = st.get("faulted", 0)
        rows.append([g, str(m["x"]["rmse"]["n"]) + (f" ({nf})" if nf else "")]
                    + [_pm(m[a][k], scale[a], dig[a]) for a in AXES for k in ("rmse", "maxe")])
    lines += _table(header, rows)
    if rep.get("paired"):
        base = rep["baseline"]
        lines += ["", f"Paired differences against **{base}** (same seeds): mean of "
                      f"(controller − {base}) and its 95 % Student-t interval; * the interval "
                      f"excludes 0. 'smaller': in how many seeds the controller's error was the "
                      f"smaller.", ""]
        header = ["controller", "n"] + [f"{AXIS_TITLE[a]} RMSE Δ [{AXIS_UNIT[a]}]"
                                        for a in AXES] + ["smaller (x, y, θ RMSE)"]
        rows = []
        for g, pr in rep["paired"].items():
            m = pr["metrics"]
            n = m["x"]["rmse"]["n"]
            cells = [f"{m[a]['rmse']['mean'] * scale[a]:+.{dig[a]}f} "
                     f"{_ci(m[a]['rmse'], scale[a], dig[a])}" if m[a]["rmse"]["mean"]
                     is not None else "–" for a in AXES]
            wins = ", ".join(f"{m[a]['rmse']['b_smaller']}/{m[a]['rmse']['n']}" for a in AXES)
            rows.append([g, str(n)] + cells + [wins])
        lines += _table(header, rows)
    return lines + [""]


def _band_lines(report: Mapping[str, Any]) -> list[str]:
    rows = []
    for t in report["trials"]:
        b = t.get("band")
        if not b:
            continue
        row = [t["label"]]
        for a in AXES:
            ent = b[a].get("entered_s")
            row.append(f"{fmt_axis(b[a]['bound'], a)} / "
                       + ("never" if ent is None else f"{ent:.2f} s"))
        rows.append(row)
    if not rows:
        return []
    return (["Error bound of Eq. (36), |e_i| < 2 ε_i, and the time from which each error "
             "stays inside it to the end of the trial:", ""]
            + _table(["trial"] + [f"{AXIS_TITLE[a]}: 2ε [{AXIS_UNIT[a]}] / entered"
                                  for a in AXES], rows) + [""])


def _disturbance_text(d: Mapping[str, Any]) -> str:
    rest = ", ".join(f"{k} {_fmt_value(v)}" for k, v in d.items() if k != "type")
    return f"{d.get('type', '?')} ({rest})"


def _config_lines(exp: ExperimentSpec, trials: Sequence[TrialSpec],
                  results: Sequence[TrialResult]) -> list[str]:
    if not trials:
        return []
    t0 = trials[0]
    tr = t0.trajectory.describe()
    traj = ", ".join(f"{k} {_fmt_value(v)}" for k, v in tr.items()
                     if k not in ("type", "heading", "start_offset"))
    h = tr.get("heading", {})
    pl = t0.plant
    u_max = pl.u_max if pl.u_max is not None else t0.robot.u_max
    feedback = sorted({str(r.meta.get("feedback", t.feedback)) for t, r in zip(trials, results)})
    lines = [
        "## Configuration",
        "",
        "The paper does not give its trajectory sizes and periods, start point, control rate, "
        "disturbances, parameter mismatch or baseline gains (spec sections 5.3, 7): the values "
        "below are this experiment's choices.",
        "",
        f"- trajectory: **{tr['type']}**, {traj}",
        _heading_line(t0.trajectory, h),
        f"- start offset from P_d(0): {_fmt_value(list(t0.trajectory.start_offset))} "
        "[m, m, rad]",
        f"- control rate {t0.control_rate_hz:g} Hz, physics rate {t0.physics_rate_hz:g} Hz, "
        f"duration {t0.duration_s:g} s, mode {t0.mode}, nodes {exp.nodes}",
        f"- controller feedback: {', '.join(feedback)} (requested: {t0.feedback})",
        f"- plant: {pl.type} (via {pl.via}), u_max {u_max:g} V, "
        + (f"seed {pl.seed}" if t0.repeat_group is None else
           "seeds " + ", ".join(str(t.plant.seed) for t in trials
                                if t.repeat_group == t0.repeat_group)
           + " (one repeat of every controller per seed)"),
        f"- true/nominal parameter ratios per wheel: J {_fmt_value(list(pl.J_scale))}, "
        f"b {_fmt_value(list(pl.b_scale))}, Km {_fmt_value(list(pl.Km_scale))}",
        "- disturbance torques [N m] on the wheels (Eq. 10): " + (
            "; ".join(_disturbance_text(d) for d in pl.disturbances) or "none"),
        f"- initial wheel speeds {_fmt_value(list(pl.initial_omega))} rad/s",
    ]
    if pl.faults:
        from ..plant.faults import describe, parse_faults
        fl = parse_faults(pl.faults)
        end_ns = round(t0.duration_s * 1e9)
        lines.append("- injected faults (plant.faults; each has a metric window of its name): "
                     + "; ".join(d + (" (starts after the end of this run: never acts)"
                                      if f.start_ns >= end_ns else "")
                                 for f, d in zip(fl, describe(fl))))
        for t, r in zip(trials, results):
            fc = r.meta.get("fault_counters") or {}
            if fc:
                lines.append(f"  - what they did, {t.name}: " + ", ".join(
                    f"{k.removeprefix('fault.').replace('_', ' ')} {v}"
                    for k, v in sorted(fc.items())))
    if pl.sensors:
        lines.append(f"- sensors: {_fmt_value(pl.sensors)}")
    if t0.estimator:
        lines.append(f"- estimator: {_fmt_value(t0.estimator)}")
    if t0.timeouts:
        lines.append(f"- timeouts: {_fmt_value(t0.timeouts)}")
    rob = t0.robot.to_dict()
    from ..model.params import PAPER
    changed = [k for k, v in rob.items() if v != getattr(PAPER, k)]
    lines.append("- robot (" + ("Table 1 of the paper" if not changed else
                                f"Table 1 with {', '.join(changed)} changed") + "): "
                 + ", ".join(f"{k} {v:g}" for k, v in rob.items()))
    d_bounds = [r.meta.get("disturbance_D_bound") for r in results if r.meta.get(
        "disturbance_D_bound") is not None]
    if d_bounds:
        lines.append(f"- bound of the lumped disturbance D = h d (Eq. 20) from the torques: "
                     f"{_fmt_value(jsonable(d_bounds[0]))}")
    return lines + [""]


def _heading_line(traj: Any, h: Mapping[str, Any]) -> str:
    """How the reference heading is made: a waypoint path with [x, y, theta] points splines
    theta through them; every other trajectory uses the heading profile."""
    pts = getattr(traj, "points", None)
    if pts and len(pts[0]) == 3:
        return ("- heading θ_d: a cubic spline through the waypoints' θ "
                f"({'shorter turn between points' if traj.unwrap_heading else 'as given'})")
    return (f"- heading θ_d = {_fmt_value(h.get('offset', 0.0))} + "
            f"{_fmt_value(h.get('amplitude', 0.0))} sin(ω t + {_fmt_value(h.get('phase', 0.0))})"
            f" rad (ω: {'the trajectory ω' if h.get('omega') is None else _fmt_value(h['omega'])})")


def _controller_lines(report: Mapping[str, Any]) -> list[str]:
    lines = ["## Controllers", "",
             "Parameters as run (the paper's Sec. 3.3/4.3 values unless overridden; the "
             "baselines' λ and K are ours, the paper gives none). Spec section 8 fixes are "
             "off in the paper variant; enabled ones are listed.", ""]
    rows = []
    # repeats of one controller (seeds:) share its parameters: one row, named by the group
    shown = [t for i, t in enumerate(report["trials"]) if not t.get("repeat_group") or
             t["repeat_group"] not in {u.get("repeat_group") for u in report["trials"][:i]}]
    name = {id(t): (t["repeat_group"] + " (every seed)" if t.get("repeat_group")
                    else t["label"]) for t in shown}
    for t in shown:
        params = ", ".join(f"{k} = {_fmt_value(v)}" for k, v in t["controller_params"].items())
        fixes = ", ".join(t["enabled_fixes"]) or "none (paper variant)"
        rows.append([name[id(t)], t["controller"], params, fixes])
    lines += _table(["trial", "controller", "parameters", "spec-8 fixes enabled"], rows)
    warns = [(name[id(t)], w.removeprefix(f"{t['controller']}: "))
             for t in shown for w in t["warnings"]]
    if warns:
        lines += ["", "Parameter-checker and run warnings:", ""]
        lines += [f"- {label}: {w}" for label, w in warns]
    return lines + [""]


def render_markdown(exp: ExperimentSpec, trials: Sequence[TrialSpec],
                    results: Sequence[TrialResult], report: Mapping[str, Any]) -> str:
    """The Markdown report (see the module docstring)."""
    table_no = exp.raw.get("paper_table") if isinstance(exp.raw, Mapping) else None
    paper = PAPER_TABLES.get(table_no) if table_no else None
    n = sorted({t["samples"] for t in report["trials"]})
    lines = [f"# {exp.name}", ""]
    if exp.description:
        lines += [exp.description.strip(), ""]
    lines += [f"Source: `{exp.source or '?'}` · mwomr-hil {__version__} · "
              f"{len(report['trials'])} trial(s)", ""]
    lines += ["## Tracking errors", "",
              f"{METRIC_DEFINITION}; N = {', '.join(map(str, n))} samples. "
              "Errors in mm (x, y) and degrees (θ), like the paper's Tables 2-3.", ""]
    header = ["trial"] + [f"{AXIS_TITLE[a]} {k} [{AXIS_UNIT[a]}]"
                          for a in AXES for k in ("RMSE", "MAXE")] + ["N"]
    lines += _table(header, _metric_rows(report, paper))
    if paper:
        lines += ["", f"Italic rows: the paper's {paper['title']} (spec section 7). "
                      + PAPER_NOTE]
    lines += [""] + _repeats_lines(report)
    lines += _band_lines(report)
    lines += _windows_lines(trials, report)
    lines += _estimation_lines(report)
    lines += _hosts_lines(report)
    lines += _handler_lines(report)
    lines += ["## Wheel voltages", "",
              "Per wheel: max |u| of the applied (limited) voltage, its total variation per "
              "second Σ_k |u[k+1] − u[k]| / (t[N−1] − t[0]) (a chattering measure), and the "
              "fraction of samples whose command |u_cmd| reached u_max; the 'all' row gives the "
              "maximum, the sum over wheels and the mean.", ""]
    lines += _table(*_u_rows(report)) + [""]
    lines += ["## Pass gates", ""] + _gate_lines(trials, report) + [""]
    faults = [(t["label"], t["faulted"]) for t in report["trials"] if t.get("faulted")]
    if faults:
        lines += ["## Faults", ""] + [f"- **{label}**: {why}" for label, why in faults] + [""]
    lines += _controller_lines(report)
    lines += _config_lines(exp, trials, results)
    if report.get("figures"):
        from .plots import FIGURES
        lines += ["## Figures", ""]
        for f in report["figures"]:
            lines += [f"![{FIGURES.get(f, f)}]({f})", "", f"*{FIGURES.get(f, f)}.*", ""]
    events = [(t["label"], e) for t in report["trials"] for e in t.get("events", [])]
    if events:
        lines += ["## Events", ""] + [f"- {label}: {e}" for label, e in events[:100]] + [""]
    recs = [t for t in report["trials"] if t.get("mcap") or t.get("dropped_messages")]
    if recs:
        lines += ["## Recordings", ""]
        for t in recs:
            line = f"- {t['label']}: `{t['mcap'] or '?'}`"
            if t.get("dropped_messages"):
                line += f"; {dropped_text(t['dropped_messages'])}"
            lines.append(line)
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


__all__ = ["AXES", "METRIC_DEFINITION", "PAPER_TABLES", "build_report", "dropped_text",
           "exit_status", "fmt_axis", "jsonable", "render_markdown"]
