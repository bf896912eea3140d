"""Bit-identity check of the in-process runner across a code change (prints; exit 1 on a
difference).

    # 1. with the old code: save the results
    PYTHONPATH=OLD .venv/bin/python bench/check_bitidentical.py --save /tmp/before.pkl
    # 2. with the new code: compare
    PYTHONPATH=NEW .venv/bin/python bench/check_bitidentical.py --compare /tmp/before.pkl

Runs ``run_trial_inprocess`` on every trial of the experiments given (default: the paper
lemniscate's four controllers, the paper circle under saturation and the fault-injection
experiment) and compares every array of each ``TrialResult`` with ``numpy.array_equal``,
its events, fault reason and fault counters, the estimator's health counters (gated,
dropped, isolated ...), and the report metrics
(``mwomr_hil.experiment.metrics.compute_metrics``) exactly; on a difference it prints the
largest absolute change of each array and of each metric.
"""

from __future__ import annotations

import argparse
import math
import pickle
import sys
from dataclasses import fields
from typing import Any

import numpy as np

DEFAULT = ("experiments/paper_lemniscate.yaml", "experiments/paper_circle_saturation.yaml",
           "experiments/fault_injection.yaml")


def run_all(paths: list[str], duration: float | None) -> dict[str, Any]:
    import dataclasses

    from mwomr_hil.experiment.config import load_experiment
    from mwomr_hil.experiment.metrics import compute_metrics
    from mwomr_hil.experiment.runner import make_feedback, run_trial_inprocess
    out: dict[str, Any] = {}
    for path in paths:
        exp = load_experiment(path)
        for trial in exp.trials:
            if duration is not None:
                trial = dataclasses.replace(trial, duration_s=duration)
            fb = make_feedback(trial)
            res = run_trial_inprocess(trial, feedback=fb)
            health = getattr(getattr(fb, "estimator", None), "health", dict)()
            arrays = {f.name: np.asarray(getattr(res, f.name)) for f in fields(res)
                      if isinstance(getattr(res, f.name), np.ndarray)}
            out[f"{path}:{trial.name}"] = {
                "arrays": arrays, "events": list(res.events), "faulted": res.faulted,
                "fault_counters": res.meta.get("fault_counters"),
                "estimator_health": health, "metrics": compute_metrics(res, trial)}
            print(f"ran {path}:{trial.name}: {res.samples} samples, faulted={res.faulted}",
                  flush=True)
    return out


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        r: dict[str, Any] = {}
        for k, v in d.items():
            r.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
        return r
    if isinstance(d, (list, tuple)):
        r = {}
        for i, v in enumerate(d):
            r.update(_flat(v, f"{prefix}[{i}]"))
        return r
    return {prefix: d}


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b


def compare(before: dict[str, Any], after: dict[str, Any]) -> int:
    bad = 0
    for name, b in before.items():
        a = after.get(name)
        if a is None:
            print(f"MISSING {name}")
            bad += 1
            continue
        diffs = []
        for k, x in b["arrays"].items():
            y = a["arrays"].get(k)
            if y is None or x.shape != y.shape or x.dtype != y.dtype:
                diffs.append(f"  array {k}: shape/dtype {x.shape} {x.dtype} -> "
                             f"{None if y is None else (y.shape, y.dtype)}")
            elif not np.array_equal(x, y, equal_nan=x.dtype.kind == "f"):
                d = np.nanmax(np.abs(x.astype(float) - y.astype(float)))
                diffs.append(f"  array {k}: max |diff| {d:.3g}")
        for k in ("events", "faulted", "fault_counters", "estimator_health"):
            if b.get(k) != a.get(k):
                diffs.append(f"  {k}: {b.get(k)!r} -> {a.get(k)!r}")
        fb, fa = _flat(b["metrics"]), _flat(a["metrics"])
        for k in sorted(set(fb) | set(fa)):
            if not _same(fb.get(k), fa.get(k)):
                diffs.append(f"  metric {k}: {fb.get(k)!r} -> {fa.get(k)!r}")
        if diffs:
            bad += 1
            print(f"DIFFERENT {name}")
            print("\n".join(diffs))
        else:
            print(f"identical {name} ({len(b['arrays'])} arrays, {len(fb)} metric values)")
    for name in after.keys() - before.keys():  # a trial the saved run did not have
        print(f"NEW {name} (not in the saved run)")
        bad += 1
    return 1 if bad else 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--save", metavar="FILE")
    g.add_argument("--compare", metavar="FILE")
    ap.add_argument("--duration", type=float, default=None,
                    help="override every trial's duration_s (default: the YAML's)")
    ap.add_argument("yaml", nargs="*", default=list(DEFAULT))
    ns = ap.parse_args(argv)
    res = run_all(ns.yaml, ns.duration)
    if ns.save:
        with open(ns.save, "wb") as fh:
            pickle.dump(res, fh)
        print(f"saved {len(res)} trials to {ns.save}")
        return 0
    with open(ns.compare, "rb") as fh:
        before = pickle.load(fh)
    return compare(before, res)


if __name__ == "__main__":
    sys.exit(main())
