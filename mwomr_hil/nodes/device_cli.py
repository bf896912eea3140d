"""The command line both motor-bus processes share: ``mwomr-hil node bridge`` and ``mwomr-hil
node mcu-emulator`` (their ``python -m`` entry points take the same options), and the start-up
of their ``main``: logging, the bus settings, the Zenoh options, exit 2 with a message on bad
options."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

from ..bridge.errors import BridgeError
from ..bridge.settings import (SettingsError, TransportSettings, add_transport_arguments,
                               from_args)
from .runtime import NodeError, ZenohOptions, add_zenoh_arguments, configure_logging

#: what a device node's ``main`` reports as bad options (exit 2) rather than a traceback
DEVICE_ERRORS: tuple[type[Exception], ...] = (SettingsError, BridgeError, NodeError, ValueError)


def add_device_arguments(parser: argparse.ArgumentParser) -> None:
    """``--robot``, ``--parent-pid``, ``--verbose``, the bus options and the Zenoh options."""
    parser.add_argument("--robot", default="mwomr0", metavar="ID", help="robot id")
    parser.add_argument("--parent-pid", type=int, default=None, metavar="PID",
                        help="exit when this process is gone")
    parser.add_argument("--verbose", "-v", action="store_true", help="debug logging")
    add_transport_arguments(parser)
    add_zenoh_arguments(parser)


def device_main(args: argparse.Namespace, node: str,
                start: Callable[[TransportSettings, ZenohOptions], int], *,
                serial_port_hint: str = "",
                errors: tuple[type[Exception], ...] = DEVICE_ERRORS) -> int:
    """Configure logging, read the bus settings (``--backend serial`` needs ``--serial-port``;
    ``serial_port_hint`` says what it is for) and the Zenoh options, and return
    ``start(settings, zopts)``; ``errors`` raised on the way print ``mwomr-hil node NODE:
    ...`` and give exit status 2."""
    configure_logging(getattr(args, "verbose", False))
    try:
        settings = from_args(args)
        if settings.backend == "serial" and not settings.serial_port:
            raise SettingsError(f"--backend serial needs --serial-port PATH{serial_port_hint}")
        return start(settings, ZenohOptions.from_args(args))
    except errors as exc:
        print(f"mwomr-hil node {node}: {exc}", file=sys.stderr)
        return 2
