"""``mwomr-hil check EXP.yaml...``: validate experiment files and print parameter warnings.

Exit status: 0 every file is valid (warnings do not fail the check unless ``--strict``),
2 a file is invalid (every problem printed as ``file:line:col: key: what``, no traceback).
"""

from __future__ import annotations

import argparse
import sys

from .config import ConfigError, load_experiment


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("experiments", nargs="+", metavar="EXP.yaml", help="experiment file(s)")
    p.add_argument("--strict", action="store_true", help="exit 1 when there are warnings")
    p.add_argument("-q", "--quiet", action="store_true",
                   help="print problems only: errors and warnings, not the OK lines")


def main(args: argparse.Namespace) -> int:
    status = 0
    for path in args.experiments:
        try:
            exp = load_experiment(path)
        except ConfigError as exc:
            print(exc, file=sys.stderr)
            n = len(exc.errors)
            print(f"{path}: INVALID ({n} problem{'s' if n != 1 else ''})", file=sys.stderr)
            status = 2
            continue
        if not args.quiet:
            t0 = exp.trials[0]
            print(f"{path}: OK: experiment {exp.name!r}, {len(exp.trials)} trial(s): "
                  f"{', '.join(t.name for t in exp.trials)}; {t0.trajectory.kind}, "
                  f"{t0.duration_s:g} s at {t0.control_rate_hz:g} Hz "
                  f"(physics {t0.physics_rate_hz:g} Hz), {t0.mode}, feedback {t0.feedback}")
        for w in exp.warnings:
            print(f"{path}: warning: {w}")
        if exp.warnings and args.strict and status == 0:
            status = 1
    return status
