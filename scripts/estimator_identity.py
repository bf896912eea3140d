"""Bit-identity check of the estimator across a code change: run trials in-process, save or
compare every result array, the report metrics and the estimator's health counters.

    .venv/bin/python scripts/estimator_identity.py save /tmp/before.pkl     # on the old code
    .venv/bin/python scripts/estimator_identity.py check /tmp/before.pkl    # on the new code

Trials (default): every trial of experiments/paper_lemniscate.yaml (four controllers),
paper_circle_saturation.yaml and fault_injection.yaml. Arrays are compared with
``numpy.array_equal`` (to the last bit); the metrics and counters exactly (NaN equal to NaN).
For a difference, the largest absolute change of each metric is printed.
"""

from __future__ import annotations

import argparse
import math
import pickle
import sys
from pathlib import Path
from typing import Any

import numpy as np

from mwomr_hil.experiment.config import load_experiment
from mwomr_hil.experiment.metrics import compute_metrics
from mwomr_hil.experiment.runner import make_feedback, run_trial_inprocess

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ("paper_lemniscate.yaml", "paper_circle_saturation.yaml", "fault_injection.yaml")
ARRAYS = ("t", "truth", "ref", "ref_v", "est", "u_cmd", "u", "s", "k_hat", "phase", "truth_v",
          "est_v", "omega", "u_eq", "u_bf")


def run_one(trial: Any) -> dict[str, Any]:
    fb = make_feedback(trial)
    res = run_trial_inprocess(trial, feedback=fb)
    meta = {k: v for k, v in res.meta.items() if k != "wall_s"}
    health = getattr(getattr(fb, "estimator", None), "health", dict)()
    return {"arrays": {k: getattr(res, k) for k in ARRAYS},
            "faulted": res.faulted, "events": list(res.events), "meta": repr(meta),
            "metrics": compute_metrics(res, trial) if res.samples else {},
            "health": {k: v for k, v in health.items() if not isinstance(v, dict)}}


def run_all(files: list[str], only: str | None) -> dict[str, dict[str, Any]]:
    out = {}
    for f in files:
        exp = load_experiment(ROOT / "experiments" / f)
        for tr in exp.trials:
            key = f"{f}:{tr.name}"
            if only and only not in key:
                continue
            print(f"  {key}", file=sys.stderr, flush=True)
            out[key] = run_one(tr)
    return out


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        r: dict[str, Any] = {}
        for k, v in d.items():
            r.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
        return r
    return {prefix: d}


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return bool(np.array_equal(a, b, equal_nan=True))
    return a == b


def compare(old: dict[str, dict[str, Any]], new: dict[str, dict[str, Any]]) -> int:
    bad = 0
    for key, o in old.items():
        n = new.get(key)
        if n is None:
            continue
        diffs = []
        for k in ARRAYS:
            a, b = o["arrays"][k], n["arrays"][k]
            if not _same(a, b):
                dd = (np.nanmax(np.abs(np.asarray(a, float) - np.asarray(b, float)))
                      if a is not None and b is not None and a.shape == b.shape else "shape")
                diffs.append(f"array {k}: max |diff| {dd}")
        for k in ("faulted", "events", "meta"):
            if o[k] != n[k]:
                diffs.append(f"{k} differs")
        for part in ("metrics", "health"):
            fo, fn = _flat(o[part]), _flat(n[part])
            for k in sorted(set(fo) | set(fn)):
                if not _same(fo.get(k), fn.get(k)):
                    diffs.append(f"{part} {k}: {fo.get(k)!r} -> {fn.get(k)!r}")
        print(f"{key}: {'identical' if not diffs else 'DIFFERENT'}")
        for d in diffs:
            print(f"    {d}")
        bad += bool(diffs)
    return 1 if bad else 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("action", choices=("save", "check"))
    ap.add_argument("file")
    ap.add_argument("--experiments", nargs="*", default=list(DEFAULT))
    ap.add_argument("--only", help="trials whose 'file:name' contains this")
    a = ap.parse_args()
    res = run_all(a.experiments, a.only)
    if a.action == "save":
        with open(a.file, "wb") as fh:
            pickle.dump(res, fh)
        print(f"saved {len(res)} trials to {a.file}")
        return 0
    with open(a.file, "rb") as fh:
        old = pickle.load(fh)
    return compare(old, res)


if __name__ == "__main__":
    raise SystemExit(main())
