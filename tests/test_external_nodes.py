"""``nodes: external`` (issue 6 item 2): the manager waits for nodes started elsewhere, names
who is missing, refuses nodes of another message-set version, and reports each node's clock
offset and latency; nothing depends on the hosts' clocks agreeing.

Real processes and real Zenoh sessions on loopback (explicit endpoints on free ports, no
multicast scouting, a robot id per test). The "nodes" of the version test are Zenoh sessions
of this test process that announce themselves exactly like nodes do (liveliness token
``alive/<node>``, a clock server on ``sync/<node>`` sending a node_info): the behaviour under
test is the manager's, against a peer that says it speaks another version.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from mwomr_hil import __version__
from mwomr_hil.experiment.config import load_experiment
from mwomr_hil.experiment.manager import (NODE_NAMES, REALTIME_LEAD_NS, realtime_epoch,
                                          run_experiment_distributed)
from mwomr_hil.experiment.metrics import compute_metrics
from mwomr_hil.experiment.runner import run_trial_inprocess
from mwomr_hil.msgs import keys
from mwomr_hil.msgs.types import VERSION
from mwomr_hil.security.clock import ClockServer, node_info
from nodes_support import Procs, endpoint, isolated, log_of, robot_id, write_experiment

SERIES = ("t", "truth", "ref", "est", "u_cmd", "u", "s", "k_hat", "phase")


def external_yaml(tmp_path: Path, robot: str, startup_s: float, duration: float = 1.0) -> Path:
    cfg = write_experiment(tmp_path / "exp.yaml", robot=robot, duration=duration,
                           startup_s=startup_s)
    with open(cfg, "a") as fh:
        fh.write("nodes: external\n")
    return cfg


def run_cli(cfg: Path, out: Path, *zargs: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "run", str(cfg), "--out",
                           str(out), "--no-figures", *zargs], capture_output=True, text=True,
                          timeout=180)  # a liveness bound, not a timing threshold


def test_run_exits_1_naming_the_missing_node(tmp_path: Path, procs: Procs) -> None:
    robot = robot_id()
    cfg = external_yaml(tmp_path, robot, startup_s=3.0)
    ep = endpoint()
    procs.start_nodes(("twin", "estimator"), cfg, isolated(connect=(ep,)))  # no controller
    r = run_cli(cfg, tmp_path / "out", "--listen", ep, "--no-multicast-scouting")
    assert r.returncode == 1, r.stderr
    assert f"node(s) controller of robot {robot!r} not alive within timeouts.startup_s " \
           "= 3 s" in r.stderr, r.stderr
    assert "mwomr-hil node NAME --config" in r.stderr  # how to start it
    (entry,) = json.loads((tmp_path / "out" / "report.json").read_text())["trials"]
    assert "node(s) controller of robot" in entry["faulted"] and entry["mcap"] is None


@contextlib.contextmanager
def announced_nodes(listen: str, robot: str, infos: dict[str, dict[str, Any] | None]) -> Any:
    """One session announcing each node like Node does: a clock server with ``info`` (None:
    no clock server at all, like a node from before versioning) and the liveliness token."""
    k = keys.Keys(robot)
    with zenoh.open(isolated(listen=listen).to_config()) as s, contextlib.ExitStack() as st:
        for name, info in infos.items():
            if info is not None:
                st.enter_context(ClockServer(s, robot, name, info=info))
            token = s.liveliness().declare_token(k.key(keys.alive(name)))
            st.callback(token.undeclare)
        yield s


@pytest.mark.parametrize("case", ["other-version", "no-answer"])
def test_incompatible_external_node_is_refused(tmp_path: Path, case: str) -> None:
    robot = robot_id()
    cfg = external_yaml(tmp_path, robot, startup_s=2.0)
    exp = load_experiment(cfg)
    ep = endpoint()
    infos: dict[str, dict[str, Any] | None] = {n: node_info(n) for n in NODE_NAMES}
    if case == "other-version":
        infos["controller"] = {**node_info("controller"), "msgs_version": VERSION + 1,
                               "software": "9.9.9", "host": "jetson"}
    else:
        infos["estimator"] = None
    with announced_nodes(ep, robot, infos):
        (res,), (path,) = run_experiment_distributed(exp, tmp_path / "run",
                                                     zenoh=isolated(connect=(ep,)),
                                                     nodes="external", progress_bar=False)
    assert res.faulted is not None and path is None  # refused before the trial started
    assert res.faulted.startswith("incompatible nodes: ")
    if case == "other-version":
        assert (f"node 'controller' on host 'jetson' (mwomr-hil 9.9.9) speaks message-set "
                f"version {VERSION + 1}, this manager version {VERSION} (mwomr-hil "
                f"{__version__}): refusing to run") in res.faulted, res.faulted
        assert "twin" not in res.faulted and "estimator" not in res.faulted
    else:
        assert (f"node 'estimator' is alive but did not answer the version query on "
                f"mwomr/{robot}/sync/estimator within 2 s") in res.faulted, res.faulted


def test_external_nodes_report_clock_offset_and_latency(tmp_path: Path, procs: Procs) -> None:
    """Real nodes on this host, `run` as in the docs: the report's hosts section holds each
    node's offset within its bound of the true offset 0 (one clock), and the trial equals the
    in-process run exactly."""
    robot = robot_id()
    cfg = external_yaml(tmp_path, robot, startup_s=30.0)
    ep = endpoint()
    node_procs = procs.start_nodes(NODE_NAMES, cfg, isolated(connect=(ep,)))
    r = run_cli(cfg, tmp_path / "out", "--listen", ep, "--no-multicast-scouting")
    assert r.returncode == 0, r.stderr + "".join(log_of(p) for p in node_procs.values())
    (entry,) = json.loads((tmp_path / "out" / "report.json").read_text())["trials"]
    assert set(entry["hosts"]) == set(NODE_NAMES)
    for name, h in entry["hosts"].items():
        assert h["samples"] >= 1 and h["samples"] + h["lost"] == 16, h
        assert 0 < h["latency_ns"] == h["error_bound_ns"] == h["rtt_min_ns"] / 2
        assert abs(h["offset_ns"]) <= h["error_bound_ns"], (name, h)
        assert h["rtt_median_ns"] >= h["rtt_min_ns"]
        assert h["msgs_version"] == VERSION and h["software"] == __version__
        assert h["scheduling"] == "other"  # started without --rt-priority
    md = (tmp_path / "out" / "report.md").read_text()
    assert "## Hosts" in md and "| csmc | controller |" in md
    exp = load_experiment(cfg)
    from mwomr_hil.experiment.recorder import read_trial
    meta, res = read_trial(entry["mcap"])
    # `mwomr-hil report` rebuilt the experiment as "nodes managed" from any file (a
    # reviewer's report); the file now says how the run's nodes were started
    assert exp.nodes == "external" and meta["nodes"] == "external"
    ref = run_trial_inprocess(exp.trials[0])
    for name in SERIES:
        np.testing.assert_array_equal(getattr(res, name), getattr(ref, name), err_msg=name)
    assert compute_metrics(res, exp.trials[0]) == compute_metrics(ref, exp.trials[0])
    assert res.meta["hosts"] == entry["hosts"]  # `mwomr-hil report RUN.mcap` has them too


def test_realtime_epoch_is_on_the_twins_clock() -> None:
    # the twin's clock is 5 s behind the manager's (offset = twin - manager = -5e9 ns): trial
    # time 0 at manager time now + lead is twin time now + lead - 5e9
    now = 1_700_000_000_000_000_000
    hosts = {"twin": {"offset_ns": -5_000_000_000.4, "error_bound_ns": 1e5}}
    assert realtime_epoch(now, hosts) == now + REALTIME_LEAD_NS - 5_000_000_000
    assert realtime_epoch(now, None) == now + REALTIME_LEAD_NS  # managed: one host, one clock
    assert realtime_epoch(now, {"twin": {"error": "no reply"}}) == now + REALTIME_LEAD_NS
