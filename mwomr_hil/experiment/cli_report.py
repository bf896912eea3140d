"""``mwomr-hil report RUN.mcap... --out DIR``: rebuild report.json / report.md / figures
from recorded trials.

Each MCAP file holds one trial; it is read with
``mwomr_hil.experiment.recorder.read_trial(path) -> (meta, TrialResult)``, where ``meta`` is
the trial's :class:`TrialSpec` (or a mapping holding it under ``"trial"``, with the
experiment's name under ``"experiment"``). The report is computed exactly as ``run`` does.

Exit status: as ``run`` (0 / 1), and 2 when a file cannot be read or the reader is missing.
A file without its proper end (killed recording, cut copy) is read up to its last complete
chunk and its trial reported as faulted (exit 1), with a warning on stderr naming the file.
A complete file of a trial that ran to the end but lacks a key every step publishes is an
error (exit 2, naming the key and the file); a message that does not decode is dropped and
counted (a warning naming its channel and log time; ``dropped_messages`` in report.json).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from .spec import ExperimentSpec, TrialSpec


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("mcaps", nargs="+", metavar="RUN.mcap", help="recorded trial(s)")
    p.add_argument("--out", metavar="DIR", required=True, help="output directory")
    p.add_argument("--name", default=None, help="experiment name (default: from the files)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")


def _trial_of(meta: Any, path: str) -> tuple[TrialSpec, str | None, dict[str, Any]]:
    """(TrialSpec, experiment name, raw YAML) from whatever read_trial gave as meta."""
    if isinstance(meta, TrialSpec):
        return meta, None, {}
    if isinstance(meta, Mapping) and isinstance(meta.get("trial"), TrialSpec):
        raw = meta.get("raw") if isinstance(meta.get("raw"), Mapping) else {}
        return meta["trial"], meta.get("experiment"), dict(raw)
    raise TypeError(f"{path}: the recorder returned {type(meta).__name__} as trial metadata; "
                    f"expected a TrialSpec (or a mapping with one under 'trial')")


def _experiment_order(raw: Any, trials: list[TrialSpec]) -> list[int] | None:
    """Indices that put ``trials`` in the experiment's order (its ``controllers`` list, then
    the seeds as listed), so that e.g. the repeats' baseline is the experiment's first
    controller and not the first file of a shell glob; None when the experiment is unknown."""
    from .config import slug
    ctrls = raw.get("controllers") if isinstance(raw, dict) else None
    if not isinstance(ctrls, list):
        return None
    rank: dict[str, int] = {}
    for i, c in enumerate(ctrls):
        name = c if isinstance(c, str) else (c.get("label") or c.get("name")) \
            if isinstance(c, dict) else None
        if isinstance(name, str):
            rank.setdefault(slug(name), i)
    seeds = raw.get("seeds") if isinstance(raw.get("seeds"), list) else []

    def key(i: int) -> tuple[int, int, int]:
        t = trials[i]
        group = t.repeat_group or t.name
        seed = seeds.index(t.plant.seed) if t.plant.seed in seeds else len(seeds)
        return (rank.get(group, len(rank)), seed, i)
    return sorted(range(len(trials)), key=key)


def main(args: argparse.Namespace) -> int:
    try:
        from .recorder import read_trial  # type: ignore[attr-defined]
    except ImportError as exc:
        print(f"mwomr-hil report: cannot read MCAP files: "
              f"mwomr_hil.experiment.recorder.read_trial is not available in this build "
              f"({exc}). Re-run the experiment with `mwomr-hil run EXP.yaml --out DIR` "
              f"to get its report.", file=sys.stderr)
        return 2
    trials: list[TrialSpec] = []
    results = []
    names: list[str] = []
    raw: dict[str, Any] = {}
    nodes = ""
    warnings: list[str] = []
    seen: dict[Path, int] = {}
    for i, path in enumerate(args.mcaps):
        if Path(path).is_dir():
            print(f"mwomr-hil report: {path}: is a directory; give the MCAP files in it "
                  f"(e.g. {Path(path) / '*.mcap'})", file=sys.stderr)
            return 2
        if not Path(path).is_file():
            print(f"mwomr-hil report: {path}: no such file", file=sys.stderr)
            return 2
        first = seen.setdefault(Path(path).resolve(), i)
        if first != i:
            print(f"mwomr-hil report: {path}: given twice (also as {args.mcaps[first]}); each "
                  "trial once", file=sys.stderr)
            return 2
        try:
            meta, result = read_trial(path)
            trial, exp_name, raw_i = _trial_of(meta, path)
        except Exception as exc:  # a broken or foreign file: say which and why
            print(f"mwomr-hil report: {path}: cannot read the trial: "
                  f"{type(exc).__name__}: {exc}", file=sys.stderr)
            return 2
        if isinstance(meta, Mapping) and meta.get("complete") is False:
            # read up to its last complete chunk: reported, as a faulted trial (exit 1)
            print(f"mwomr-hil report: warning: {path}: {result.faulted}", file=sys.stderr)
        if isinstance(meta, Mapping) and meta.get("dropped"):
            from .report import dropped_text
            print(f"mwomr-hil report: warning: {path}: {dropped_text(meta['dropped'])}",
                  file=sys.stderr)
        trials.append(trial)
        results.append(result)
        if exp_name and exp_name not in names:
            names.append(exp_name)
        raw = raw or raw_i
        if isinstance(meta, Mapping):
            nodes = nodes or str(meta.get("nodes") or "")
            warnings += [w for w in meta.get("experiment_warnings") or [] if w not in warnings]
    if len(names) > 1:
        mixed = (f"this report combines trials of {len(names)} experiments "
                 f"({', '.join(names)}): its description and configuration are those of "
                 f"{names[0]}'s file")
        print(f"mwomr-hil report: warning: {mixed}", file=sys.stderr)
        warnings.append(mixed)
    name = args.name or "+".join(names) or "report"
    mcaps = list(args.mcaps)
    order = _experiment_order(raw, trials)
    if order is not None:  # the experiment's trial order, whatever order the files came in
        trials, results, mcaps = ([x[i] for i in order] for x in (trials, results, mcaps))
    desc = raw.get("description") if isinstance(raw.get("description"), str) else ""
    exp = ExperimentSpec(name=name, trials=tuple(trials), source=", ".join(args.mcaps),
                         raw=raw, description=desc, nodes=nodes or "managed",
                         warnings=tuple(warnings))
    from .report import build_report, exit_status
    out = Path(args.out)
    report = build_report(exp, trials, results, out, mcaps, figures=not args.no_figures)
    status = exit_status(results, report)
    print(f"report: {out / 'report.md'} (json: {out / 'report.json'}); exit {status}")
    return status
