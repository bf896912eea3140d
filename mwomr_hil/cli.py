"""Command line: ``mwomr-hil {run,report,node,check,certs} ...``.

Each sub-command lives in its own module and is imported only when used, so that
``mwomr-hil --help`` starts fast and a missing optional piece breaks only its command.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

#: name -> (module, help). The module defines ``add_arguments(parser)`` and ``main(args) -> int``.
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("mwomr_hil.experiment.cli_run", "run an experiment YAML, write report + MCAP"),
    "report": ("mwomr_hil.experiment.cli_report", "regenerate a report from MCAP file(s)"),
    "node": ("mwomr_hil.nodes.cli_node", "run one node process (twin, estimator, controller, "
                                         "bridge, mcu-emulator, lidar; estimator+controller: "
                                         "two in one process)"),
    "check": ("mwomr_hil.experiment.cli_check", "validate an experiment YAML and its parameters"),
    "certs": ("mwomr_hil.security.cli_certs", "create a lab CA and per-host TLS certificates"),
}


def build_parser() -> argparse.ArgumentParser:
    from . import __version__
    parser = argparse.ArgumentParser(prog="mwomr-hil", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"mwomr-hil {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_)
        p.set_defaults(_module=module)
        if name in sys.argv[1:2] or "-h" in sys.argv or "--help" in sys.argv:
            try:
                importlib.import_module(module).add_arguments(p)
            except ModuleNotFoundError as exc:  # a command not built yet
                if exc.name and exc.name.startswith("mwomr_hil"):
                    p.set_defaults(_missing=str(exc))
                else:
                    raise
    return parser


def main(argv: list[str] | None = None) -> int:
    if argv is not None:
        sys.argv = [sys.argv[0], *argv]
    parser = build_parser()
    args = parser.parse_args(sys.argv[1:])
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    if getattr(args, "_missing", None):
        print(f"mwomr-hil {args.command}: not available in this build ({args._missing})",
              file=sys.stderr)
        return 2
    try:
        return int(importlib.import_module(args._module).main(args) or 0)
    except BrokenPipeError:
        if not _stdout_broken():
            raise  # another pipe (a device, a child process): a real error
        # `mwomr-hil check X | head`: the reader of stdout left; end quietly
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # Python flushes stdout again at exit
        return 141  # 128 + SIGPIPE, what a shell reports for a command killed by it


def _stdout_broken() -> bool:
    """True when stdout is a pipe whose reader has gone (poll reports POLLERR)."""
    import select
    try:
        p = select.poll()
        p.register(sys.stdout.fileno(), select.POLLOUT)
        return any(ev & select.POLLERR for _, ev in p.poll(0))
    except (OSError, ValueError, AttributeError):
        return False


if __name__ == "__main__":
    sys.exit(main())
