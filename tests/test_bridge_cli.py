"""The command line of the two motor-bus processes (mwomr_hil/nodes/device_cli.py): the
bridge and the MCU emulator take the same options, and a bad option exits 2 with a message
that names the node (before any bus or Zenoh session is opened)."""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from mwomr_hil.nodes import bridge_node, mcu_emulator_node

ROOT = Path(__file__).resolve().parents[1]


def _parser(module) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=module.__name__)
    module.add_arguments(p)
    return p


def _options(p: argparse.ArgumentParser) -> dict[str, tuple]:
    return {s: (a.dest, a.default, a.help, a.metavar, a.choices)
            for a in p._actions for s in a.option_strings}


def test_bridge_and_emulator_take_the_same_options() -> None:
    b, m = _options(_parser(bridge_node)), _options(_parser(mcu_emulator_node))
    assert b == m
    # the device options, the bus options and the Zenoh / security options are all there
    for opt in ("--robot", "--parent-pid", "--verbose", "--backend", "--serial-port",
                "--can-option", "--watchdog-ms", "--connect", "--zenoh-config", "--tls-dir",
                "--acl"):
        assert opt in b, opt


@pytest.mark.parametrize("module, node, hint", [
    (bridge_node, "bridge", ""),
    (mcu_emulator_node, "mcu-emulator", " (where the emulator creates its pseudo-terminal)"),
])
def test_serial_without_a_port_exits_2_naming_the_node(module, node, hint, capsys) -> None:
    args = _parser(module).parse_args(["--backend", "serial"])
    assert module.main(args) == 2
    err = capsys.readouterr().err
    assert err == f"mwomr-hil node {node}: --backend serial needs --serial-port PATH{hint}\n"


@pytest.mark.parametrize("module, node", [(bridge_node, "bridge"),
                                          (mcu_emulator_node, "mcu-emulator")])
def test_bad_can_option_and_zenoh_option_exit_2(module, node, capsys) -> None:
    p = _parser(module)
    assert module.main(p.parse_args(["--can-option", "port"])) == 2
    assert capsys.readouterr().err.startswith(
        f"mwomr-hil node {node}: --can-option 'port': expected KEY=VALUE")
    assert module.main(p.parse_args(["--acl"])) == 2  # --acl needs a TLS identity
    assert "--acl matches peers by their certificate's name" in capsys.readouterr().err


def test_twin_behind_the_bridge_without_endpoints_exits_2_at_once(tmp_path: Path) -> None:
    """``mwomr-hil node twin`` for a ``via: can`` trial on Zenoh's defaults (no --listen,
    --connect or --zenoh-config): its bridge child would have no endpoint to dial (the twin
    listens on an OS-chosen port, the child's multicast scouting is off), so the trial would
    fault after the start-up timeout. It now exits 2 before opening the bus or Zenoh, saying
    what to pass (it used to run on, serving nothing: the liveness bound below)."""
    exp = yaml.safe_load((ROOT / "experiments" / "paper_lemniscate.yaml").read_text())
    exp["plant"]["via"] = "can"
    cfg = tmp_path / "exp.yaml"
    cfg.write_text(yaml.safe_dump(exp, sort_keys=False))
    proc = subprocess.Popen([sys.executable, "-m", "mwomr_hil.cli", "node", "twin",
                             "--config", str(cfg)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        _, err = proc.communicate(timeout=120)  # liveness bound, not a timing check
    finally:
        if proc.poll() is None:  # the old behaviour: still running; end it and its bridge
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert proc.returncode == 2, err
    assert err.startswith("mwomr-hil node twin (behind the bridge): the twin behind the "
                          "bridge (plant.via: can|serial) starts a bridge process"), err
    assert "pass --listen ENDPOINT" in err and "--zenoh-config" in err, err
