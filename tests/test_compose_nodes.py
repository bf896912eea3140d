"""Composition: several trial nodes in one process on one Zenoh session
(``mwomr-hil node estimator+controller``, ``run --compose``; nodes.runtime.run_nodes_process).
The composed run must give exactly the in-process floats, like the separate processes do."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mwomr_hil.experiment.config import load_experiment
from mwomr_hil.experiment.manager import (ManagerError, process_groups,
                                          run_experiment_distributed)
from mwomr_hil.experiment.runner import run_trial_inprocess
from mwomr_hil.nodes.cli_node import parse_node_names
from mwomr_hil.nodes.runtime import NodeError

ROOT = Path(__file__).resolve().parents[1]


def test_names_and_groups() -> None:
    assert parse_node_names("estimator+controller") == ("estimator", "controller")
    assert parse_node_names("bridge") == ("bridge",)
    for bad, words in (("estimator+bridge", "only the trial nodes"),
                       ("controller+controller", "each once"), ("nope", "unknown node"),
                       ("twin+controller", "close the control loop"),
                       ("twin+estimator+controller", "close the control loop")):
        with pytest.raises(NodeError) as exc:
            parse_node_names(bad)
        assert words in str(exc.value)
    assert process_groups() == [("twin",), ("estimator",), ("controller",)]
    assert process_groups(["estimator+controller"]) == [("estimator", "controller"),
                                                        ("twin",)]
    with pytest.raises(ManagerError, match="two or more"):
        process_groups(["twin"])
    with pytest.raises(ManagerError, match="already composed"):
        process_groups(["estimator+controller", "twin+estimator"])


def test_cli_rejects_a_bad_composition() -> None:
    r = subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "node", "twin+bridge",
                        "--config", str(ROOT / "experiments" / "ci_smoke.yaml")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "cannot compose 'twin+bridge'" in r.stderr
    r = subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "run",
                        str(ROOT / "experiments" / "ci_smoke.yaml"), "--inprocess",
                        "--compose", "estimator+controller"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "--compose" in r.stderr


def test_composed_estimator_and_controller_give_the_in_process_floats(tmp_path: Path) -> None:
    """The paper lemniscate (EKF on the sensor models) for 2 s in lockstep with the estimator
    and the controller in one process: two node processes instead of three, the estimate
    reaching the controller by the session's local delivery; every float equal to the
    in-process run (the estimate, the command, the applied voltages, the true pose)."""
    exp = load_experiment(ROOT / "experiments" / "paper_lemniscate.yaml")
    import dataclasses
    trial = dataclasses.replace(exp.trials[3], duration_s=2.0,
                                robot_id=f"comp{abs(hash(str(tmp_path))) % 10 ** 6}")
    exp = dataclasses.replace(exp, trials=(trial,))
    (res,), _ = run_experiment_distributed(exp, tmp_path / "out", progress_bar=False,
                                           compose=["estimator+controller"])
    assert res.faulted is None, res.faulted
    ref = run_trial_inprocess(trial)
    for f in ("truth", "est", "u_cmd", "u"):
        assert np.array_equal(getattr(ref, f), getattr(res, f)), f
    logs = sorted(p.name for p in (tmp_path / "out" / "logs").glob("*.log"))
    assert logs == [f"{trial.robot_id}-estimator+controller.log", f"{trial.robot_id}-twin.log"]


def test_run_compose_from_the_command_line(tmp_path: Path) -> None:
    """`mwomr-hil run --compose estimator+controller`: exit 0, a report, and the composed
    process ended cleanly (its log has no traceback)."""
    r = subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "run",
                        str(ROOT / "experiments" / "ci_smoke.yaml"), "--only", "csmc",
                        "--duration", "2", "--compose", "estimator+controller", "--no-figures",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    (t,) = json.loads((tmp_path / "report.json").read_text())["trials"]
    assert t["samples"] == 200 and not t["faulted"]
    log = next((tmp_path / "logs").glob("*estimator+controller.log")).read_text()
    assert "Traceback" not in log
