"""``mwomr-hil run EXP.yaml --out DIR [--inprocess] [--jobs N] [--only NAME] [--duration S]``

Validates the experiment, runs its trials with the chosen backend, writes ``DIR/report.json``,
``DIR/report.md`` and the figures, and prints where the report is.

Exit status (architecture.md section 8): 0 every trial ran and every gate holds; 1 a gate
failed or a trial faulted; 2 bad configuration or arguments (message on stderr, no traceback).

Backends (:data:`BACKENDS`), each ``backend(exp, out_dir, jobs, progress) -> (results,
mcap_paths)``:

- ``inprocess`` (``--inprocess``): twin and controller in this process's workers, no Zenoh
  (:func:`mwomr_hil.experiment.runner.run_trial_inprocess`);
- ``distributed`` (the default): one OS process per node over Zenoh, each trial recorded to
  ``DIR/<trial>.mcap`` (:func:`mwomr_hil.experiment.manager.run_experiment_distributed`); the
  Zenoh options (``--connect``, ``--listen``, ``--mode``, ``--zenoh-config``, and the security
  options ``--tls-dir``, ``--tls-name``, ``--no-mtls``, ``--acl``) say how to reach
  ``nodes: external``; ``--mode router --listen tls/0.0.0.0:7447`` makes the manager's session
  the router of the PC + Jetson layout (docs/deployment.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from .config import ConfigError, load_experiment
from .result import TrialResult
from .spec import ExperimentSpec, TrialSpec

#: progress(done, total, trial, result, wall_s): called once per finished trial
Progress = Callable[[int, int, TrialSpec, TrialResult, float], None]
Backend = Callable[[ExperimentSpec, Path, int, Progress],
                   tuple[list[TrialResult], list[str | None]]]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("experiment", metavar="EXP.yaml", help="experiment file (see experiments/)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="output directory (default: runs/<experiment name>)")
    p.add_argument("--inprocess", action="store_true",
                   help="run twin and controller in-process (no Zenoh, no MCAP)")
    p.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="with --inprocess: trials run in parallel worker processes "
                        "(default: min(cores, trials)); over Zenoh the trials of one robot "
                        "run one after the other (they share its keys) and N is not used")
    p.add_argument("--only", action="append", default=None, metavar="NAME",
                   help="run only this trial (trial name, label or controller); repeatable")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="override duration_s of every trial [s]")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--compose", action="append", default=[], metavar="A+B",
                   help="managed nodes: run these nodes in one process, on one Zenoh session "
                        "(e.g. estimator+controller: one hop less per step); repeatable")
    from ..nodes.runtime import add_zenoh_arguments
    add_zenoh_arguments(p)


# --------------------------------------------------------------------------- progress
def stderr_progress(done: int, total: int, trial: TrialSpec, result: TrialResult,
                    wall_s: float) -> None:
    """One line per finished trial on stderr."""
    state = f"FAULTED: {result.faulted}" if result.faulted else "ok"
    print(f"[{done}/{total}] {trial.name}: {result.samples} samples "
          f"({result.samples / trial.control_rate_hz:g} s simulated) in {wall_s:.1f} s, {state}",
          file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- backends
def _run_one(trial: TrialSpec) -> tuple[TrialResult, float]:
    from .runner import faulted_result, run_trial_inprocess
    t0 = time.perf_counter()
    try:
        res = run_trial_inprocess(trial)
    except Exception as exc:  # a trial that cannot run is a fault, not a crash of the run
        res = faulted_result(trial, f"trial could not run: {type(exc).__name__}: {exc}")
    return res, time.perf_counter() - t0


def run_inprocess(exp: ExperimentSpec, out_dir: Path, jobs: int,
                  progress: Progress) -> tuple[list[TrialResult], list[str | None]]:
    """Every trial in-process (worker processes when jobs > 1), results in trial order."""
    trials = list(exp.trials)
    results: list[TrialResult | None] = [None] * len(trials)
    done = 0
    if jobs <= 1 or len(trials) <= 1:
        for i, trial in enumerate(trials):
            results[i], wall = _run_one(trial)
            done += 1
            progress(done, len(trials), trial, results[i], wall)  # type: ignore[arg-type]
    else:
        from .runner import faulted_result
        with ProcessPoolExecutor(max_workers=min(jobs, len(trials))) as pool:
            futs = {pool.submit(_run_one, t): i for i, t in enumerate(trials)}
            for fut in as_completed(futs):
                i = futs[fut]
                try:
                    results[i], wall = fut.result()
                except Exception as exc:  # the worker died
                    results[i], wall = faulted_result(
                        trials[i], f"worker process failed: {type(exc).__name__}: {exc}"), 0.0
                done += 1
                progress(done, len(trials), trials[i], results[i], wall)  # type: ignore[arg-type]
    return [r for r in results if r is not None], [None] * len(trials)


def run_distributed(exp: ExperimentSpec, out_dir: Path, jobs: int,
                    progress: Progress, zenoh: object = None, compose: Sequence[str] = ()
                    ) -> tuple[list[TrialResult], list[str | None]]:
    """One process per node (or per ``compose`` group) over Zenoh, each trial recorded to
    ``out_dir/<trial>.mcap``."""
    from .manager import run_experiment_distributed
    return run_experiment_distributed(exp, out_dir, jobs, progress, zenoh=zenoh,  # type: ignore[arg-type]
                                      compose=compose)


BACKENDS: dict[str, Backend] = {"inprocess": run_inprocess, "distributed": run_distributed}


# --------------------------------------------------------------------------- selection
def select_trials(exp: ExperimentSpec, only: Sequence[str] | None,
                  duration: float | None) -> ExperimentSpec:
    """Apply ``--only`` and ``--duration``; raises ConfigError naming the valid choices."""
    trials = list(exp.trials)
    if only:
        keep, unknown = [], []
        for name in only:
            hits = [t for t in trials if name in (t.name, t.controller.name,
                                                  t.controller.display)]
            if not hits:
                unknown.append(name)
            keep += [t for t in hits if t not in keep]
        if unknown:
            raise ConfigError([f"--only {', '.join(unknown)}: no such trial in {exp.source}; "
                               f"trials: {', '.join(t.name for t in trials)}"])
        trials = [t for t in trials if t in keep]
    if duration is not None:
        if not (duration > 0 and duration != float("inf")):
            raise ConfigError([f"--duration {duration:g}: must be a finite number of seconds "
                               f"> 0"])
        trials = [dataclasses.replace(t, duration_s=float(duration)) for t in trials]
        for t in trials:
            if t.gates is not None and t.gates.after_s >= duration:
                raise ConfigError([f"--duration {duration:g}: the pass gates start at after_s "
                                   f"= {t.gates.after_s:g} s, after the end of the trial; "
                                   f"use a longer duration"])
    return dataclasses.replace(exp, trials=tuple(trials))


def _unwritable(out: Path) -> str:
    """Why the report cannot be written in ``out`` ('' if it can): one of its files is a
    directory (or other non-file), or the directory takes no new file."""
    import tempfile
    for name in ("report.json", "report.md"):
        p = out / name
        if p.exists() and not p.is_file():
            return (f"{p} exists and is not a regular file (a directory?): the report cannot "
                    f"be written there; remove it or give another --out")
    try:
        with tempfile.NamedTemporaryFile(dir=out, prefix=".mwomr-write-test-"):
            pass
    except OSError as exc:
        return (f"cannot write files in it ({exc.strerror or exc}); give a writable "
                f"directory")
    return ""


def main(args: argparse.Namespace) -> int:
    d = args.duration
    if d is not None and not (d > 0 and d != float("inf")):
        print(f"mwomr-hil run: --duration {d:g}: must be a finite number of seconds > 0",
              file=sys.stderr)
        return 2
    try:  # the file checked with --duration in place of its duration_s (windows, gates, faults)
        exp = load_experiment(args.experiment, duration_s=d)
        exp = select_trials(exp, args.only, None)  # (the load applied --duration)
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        if d is not None:
            print(f"(checked with --duration {d:g} s in place of the file's duration_s)",
                  file=sys.stderr)
        return 2
    jobs = args.jobs if args.jobs is not None else min(os.cpu_count() or 1,
                                                       max(len(exp.trials), 1))
    if jobs < 1:
        print(f"mwomr-hil run: --jobs {jobs}: must be >= 1", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path("runs") / exp.name
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"mwomr-hil run: --out {out}: cannot create the output directory "
              f"({exc.strerror or exc}); give a writable directory path", file=sys.stderr)
        return 2
    problem = _unwritable(out)
    if problem:  # found now, not after the trials have run
        print(f"mwomr-hil run: --out {out}: {problem}", file=sys.stderr)
        return 2
    if args.compose and args.inprocess:
        print("mwomr-hil run: --compose applies to the node processes, not to --inprocess",
              file=sys.stderr)
        return 2
    if getattr(args, "rt_priority", 0) and args.inprocess:
        print("mwomr-hil run: --rt-priority applies to the processes of a distributed run "
              "(the nodes, the manager), not to --inprocess", file=sys.stderr)
        return 2
    realtime = [t.name for t in exp.trials if t.mode == "realtime"]
    if realtime and args.inprocess:  # the in-process runner has one clock: it is lockstep
        print(f"mwomr-hil run: {exp.source}: mode: realtime (trials {', '.join(realtime)}) "
              "needs the node processes, each on its own clock; --inprocess would run them "
              "in lockstep and report other numbers. Drop --inprocess, or set mode: lockstep "
              "for an in-process sweep", file=sys.stderr)
        return 2
    backend = BACKENDS["inprocess" if args.inprocess else "distributed"]
    if not args.inprocess:
        import functools

        from ..nodes.runtime import NodeError, ZenohOptions
        try:
            zopts = ZenohOptions.from_args(args)
            zopts.to_config()  # bad endpoints, certificates or files: exit 2 before any trial
            backend = functools.partial(backend, zenoh=zopts, compose=tuple(args.compose))
        except NodeError as exc:
            print(f"mwomr-hil run: {exc}", file=sys.stderr)
            return 2
    for w in exp.warnings:
        print(f"warning: {w}", file=sys.stderr)
    t0 = time.perf_counter()
    from ..nodes.runtime import NodeError
    from .manager import ManagerError
    try:
        results, mcaps = backend(exp, out, jobs, stderr_progress)
    except (NodeError, ManagerError) as exc:  # e.g. the session cannot open (port in use)
        print(f"mwomr-hil run: {exc}", file=sys.stderr)
        return 2
    from .report import build_report, exit_status
    try:
        report = build_report(exp, list(exp.trials), results, out, mcaps,
                              figures=not args.no_figures)
    except OSError as exc:  # e.g. the disk filled up while the trials ran
        logs = [m for m in mcaps if m]
        print(f"mwomr-hil run: cannot write the report: {exc.filename or out}: "
              f"{exc.strerror or exc}. {len(results)} trial(s) ran"
              + (f"; their MCAP logs are in {out}: once the problem is fixed, `mwomr-hil "
                 f"report {out}/*.mcap --out {out}` writes the report from them" if logs else
                 "; fix the problem and run again"), file=sys.stderr)
        return 2
    status = exit_status(results, report)
    for t in report["trials"]:
        verdict = {True: "passed", False: "FAILED", None: "no gates"}[t["passed"]]
        if t.get("faulted"):
            verdict = "FAULTED"
        why = "; ".join(t.get("gates_reasons") or []) if t["passed"] is False else ""
        print(f"  {t['name']}: {verdict}" + (f" ({why})" if why else ""), file=sys.stderr)
    print(f"report: {out / 'report.md'} (json: {out / 'report.json'}); "
          f"{len(results)} trial(s) in {time.perf_counter() - t0:.1f} s; exit {status}")
    return status
