"""``mwomr-hil node {twin,estimator,controller} --config EXP.yaml [--trial NAME]``: one node
process (``estimator+controller``: both in one process, on one Zenoh session). It serves the trials of the config on the manager's ``trial/control`` commands and runs
until SIGINT/SIGTERM (exit 0). Exit 2: bad config or options.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from .runtime import NodeError, ZenohOptions, add_zenoh_arguments, configure_logging, \
    run_nodes_process

#: node name -> "module:Class" (imported only when asked for)
NODES: dict[str, str] = {
    "twin": "mwomr_hil.nodes.twin:TwinNode",
    "estimator": "mwomr_hil.nodes.estimator:EstimatorNode",
    "controller": "mwomr_hil.nodes.controller:ControllerNode",
}
#: device nodes (issue 5): name -> module with its own ``main(args)``; no --config needed
DEVICE_NODES: dict[str, str] = {
    "bridge": "mwomr_hil.nodes.bridge_node",
    "mcu-emulator": "mwomr_hil.nodes.mcu_emulator_node",
    "lidar": "mwomr_hil.nodes.lidar_node",  # issue 4: RPLIDAR A1/A2 -> sensors/lidar
}


def node_class(name: str) -> Any:
    import importlib
    try:
        spec = NODES[name]
    except KeyError:
        raise NodeError(f"unknown node {name!r}; choose one of {', '.join(NODES)}") from None
    module, cls = spec.split(":")
    return getattr(importlib.import_module(module), cls)


def parse_node_names(text: str) -> tuple[str, ...]:
    """``estimator+controller`` -> ('estimator', 'controller'): nodes composed in one process
    (trial nodes only, each at most once); a single name is a one-node process."""
    names = tuple(text.split("+"))
    if len(names) == 1:
        if text in NODES or text in DEVICE_NODES:
            return names
        raise NodeError(f"unknown node {text!r}; choose one of "
                        f"{', '.join(sorted({*NODES, *DEVICE_NODES}))}, or join trial nodes "
                        f"with '+' to run them in one process (e.g. estimator+controller)")
    bad = [n for n in names if n not in NODES]
    if bad or len(set(names)) != len(names):
        raise NodeError(f"cannot compose {text!r}: only the trial nodes {', '.join(NODES)} "
                        f"can share a process, each once")
    if "twin" in names and "controller" in names:
        # the session delivers locally inside put(): the twin's sensors -> the controller's
        # command -> the twin's next step would nest one call per step (a stack overflow)
        raise NodeError(f"cannot compose {text!r}: the twin and the controller close the "
                        f"control loop; in one process each step would call the next. "
                        f"Compose estimator+controller or twin+estimator")
    return names


def _node_name(text: str) -> str:
    try:
        parse_node_names(text)
    except NodeError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", type=_node_name, metavar="NAME",
                        help="which node to run: " + ", ".join(sorted({*NODES, *DEVICE_NODES}))
                        + "; or trial nodes joined with '+' (e.g. estimator+controller) to "
                          "run them in one process on one Zenoh session")
    src = parser.add_mutually_exclusive_group(required=False)  # required for NODES (main)
    src.add_argument("--config", metavar="EXP.yaml",
                     help="experiment YAML (the same file the manager runs)")
    src.add_argument("--trials-json", metavar="FILE", help=argparse.SUPPRESS)  # manager-written
    parser.add_argument("--trial", default=None, metavar="NAME",
                        help="serve only this trial (default: every trial of the config)")
    parser.add_argument("--robot", default=None, metavar="ID",
                        help="robot id (default: the trials' robot_id)")
    parser.add_argument("--parent-pid", type=int, default=None, metavar="PID",
                        help="exit when this process (the manager that started us) is gone")
    parser.add_argument("--verbose", "-v", action="store_true", help="debug logging")
    add_zenoh_arguments(parser)
    from ..bridge.settings import add_transport_arguments
    add_transport_arguments(parser)
    from .lidar_node import add_lidar_arguments
    add_lidar_arguments(parser)


def main(args: argparse.Namespace) -> int:
    from .trials import load_trials, load_trials_json
    if args.name in DEVICE_NODES:
        import importlib
        return int(importlib.import_module(DEVICE_NODES[args.name]).main(args))
    if not (args.config or args.trials_json):
        print(f"mwomr-hil node {args.name}: --config EXP.yaml is required", file=sys.stderr)
        return 2
    configure_logging(getattr(args, "verbose", False))
    source = args.config or args.trials_json
    names = parse_node_names(args.name)
    try:
        classes = [node_class(n) for n in names]
        zopts = ZenohOptions.from_args(args)
        if args.config:
            _, trials, robot = load_trials(args.config, args.trial, args.robot)
        else:
            trials, robot = load_trials_json(args.trials_json, args.robot)
    except (NodeError, ValueError, OSError) as exc:  # ConfigError is a ValueError
        print(f"mwomr-hil node {args.name}: {exc}", file=sys.stderr)
        return 2
    if "twin" in names:  # plant.via can/serial: the twin runs behind the bridge (issue 5)
        from ..bridge.settings import SettingsError, plant_settings
        try:
            behind_bridge = plant_settings(trials) is not None
        except SettingsError as exc:
            print(f"mwomr-hil node twin: {exc}", file=sys.stderr)
            return 2
        if behind_bridge and len(names) > 1:
            print(f"mwomr-hil node {args.name}: the twin behind the bridge (plant.via) runs "
                  f"in its own process; start it alone", file=sys.stderr)
            return 2
        if behind_bridge:
            from .mcu_emulator_node import run_as_twin
            return run_as_twin(args, trials, robot, str(source))
    try:
        return run_nodes_process([
            (lambda s, c=c: c(s, trials, robot, source=str(source), parent_pid=args.parent_pid))
            for c in classes], zopts)
    except NodeError as exc:
        print(f"mwomr-hil node {args.name}: {exc}", file=sys.stderr)
        return 2
