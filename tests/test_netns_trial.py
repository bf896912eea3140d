"""The issue-6 verification: a secured two-host lockstep trial in two network namespaces.

Layout (docs/deployment.md, layout 3): namespace B is the PC (10.231.0.2): ``mwomr-hil run``
whose session is the router (identity ``router``, ``--mode router --listen tls/...``) and
records the trial, and the twin (client, identity ``twin``). Namespace A is the Jetson
(10.231.0.1): the controller and the estimator (clients of the PC's router, their own
identities). Every link is mutual TLS and every session enforces the access-control policy
(mwomr_hil/security/acl.py). The namespaces and the veth pair are created by tests/netns.py,
which gives them only ``lo`` and the pair: nothing else on any network is reachable, and every
process is ended at teardown, also on failure.

Also in A, during the trial, three would-be intruders:

* a peer without a certificate (plain ``tcp/`` to the router's port) and one with a
  controller certificate signed by another CA: both must fail to connect at all;
* a peer with a valid lab certificate of the wrong identity (``estimator``) that forges a
  well-formed ``cmd/wheels`` for every step it sees on ``clock``, stamped for that step, at
  once -- ahead of the real controller, whose command waits for the estimator. Had one reached
  the twin, the twin (which applies the first command stamped for its step) would have applied
  it and the trajectory would differ; none may arrive: the twin's own counters show exactly one
  command per step and no dropped payload, the MCAP holds exactly the controller's commands,
  and every recorded series equals the in-process run bit for bit.

Expected values: the same trial run in-process (``run_trial_inprocess``, no Zenoh) -- the
distributed lockstep run is exact (tests/test_e2e_lockstep.py), so metrics are compared with
``==``. Both namespaces share the kernel's clock, so the true clock offset is 0 and the
estimate must satisfy |offset| <= error_bound (RFC 5905 section 8 bound).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from mwomr_hil.experiment.config import load_experiment
from mwomr_hil.experiment.metrics import compute_metrics
from mwomr_hil.experiment.recorder import read_trial
from mwomr_hil.experiment.report import build_report
from mwomr_hil.experiment.runner import run_trial_inprocess
from mwomr_hil.msgs import keys
from mwomr_hil.msgs.types import VERSION
from mwomr_hil.security.testing import make_pki
from netns import require_netns, veth_pair

pytestmark = pytest.mark.netns

REPO = Path(__file__).resolve().parents[1]
LEMNISCATE = REPO / "experiments" / "paper_lemniscate.yaml"
PORT = 7447
SERIES = ("t", "truth", "ref", "ref_v", "est", "u_cmd", "u", "s", "k_hat", "phase", "truth_v",
          "est_v", "omega", "u_eq", "u_bf")
FORGED_U = -3.25  # [V] the intruder's voltage (any value; the series check catches it)
WAIT_PORT = """
import socket, sys, time
end = time.monotonic() + float(sys.argv[3])
while True:
    try:
        socket.create_connection((sys.argv[1], int(sys.argv[2])), timeout=1).close(); break
    except OSError:
        if time.monotonic() > end: sys.exit("nothing listens on %s:%s" % tuple(sys.argv[1:3]))
        time.sleep(0.05)
"""


def write_trial_yaml(path: Path) -> Path:
    """The README's lemniscate experiment, BFANFTSMC only, 3 s, nodes started elsewhere."""
    doc = yaml.safe_load(LEMNISCATE.read_text())
    doc.update(controllers=["bfanftsmc"], duration_s=3, nodes="external",
               timeouts={**doc["timeouts"], "startup_s": 60})  # startup: a liveness bound
    doc.pop("windows", None)  # 'steady' starts at 20 s, after this short trial
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "mwomr_hil.cli", *args]


def probe(*args: str) -> list[str]:
    return [sys.executable, "-m", "mwomr_hil.security.probe", *args]


def test_secure_lockstep_trial_across_hosts_equals_one_host(tmp_path: Path) -> None:
    require_netns()
    exp_file = write_trial_yaml(tmp_path / "lemniscate-3s.yaml")
    exp = load_experiment(exp_file)
    (trial,) = exp.trials
    ref = run_trial_inprocess(trial)
    out = tmp_path / "run"
    with veth_pair() as net:
        jetson, pc = net.a, net.b
        pki = make_pki(tmp_path / "pki", hosts=[jetson.addr, pc.addr])
        ids = str(pki["twin"].cert.parent)
        router_ep = f"tls/{pc.addr}:{PORT}"
        common = ["--no-multicast-scouting"]
        client = ["--mode", "client", "--connect", router_ep, *common]

        def sec(name: str) -> list[str]:
            return ["--tls-dir", ids, "--tls-name", name, "--acl"]

        logs: dict[str, Path] = {}

        def start(ns, name: str, cmd: list[str]) -> subprocess.Popen:
            logs[name] = tmp_path / f"{name}.log"
            with open(logs[name], "w") as fh:
                return ns.popen(cmd, cwd=REPO, stdout=fh, stderr=subprocess.STDOUT)

        def log(name: str) -> str:
            return logs[name].read_text(errors="replace")[-3000:]

        # PC: the manager, its session the router, waits for the external nodes
        manager = start(pc, "manager", cli(
            "run", str(exp_file), "--out", str(out), "--no-figures", "--mode", "router",
            "--listen", router_ep, *common, *sec("router")))
        pc.run([sys.executable, "-c", WAIT_PORT, pc.addr, str(PORT), "60"], timeout=90)

        # Jetson: the intruder with a lab certificate of the wrong role, ready before the trial
        forger = jetson.popen(probe("forge-cmd", "--robot", trial.robot_id, "--u",
                                    str(FORGED_U), *client, *sec("estimator")), cwd=REPO)
        line = forger.stdout.readline()
        assert line and json.loads(line)["ready"], forger.stderr.read()

        node = ["node"]
        start(pc, "twin", cli(*node, "twin", "--config", str(exp_file), *client, *sec("twin")))
        for name in ("estimator", "controller"):
            start(jetson, name, cli(*node, name, "--config", str(exp_file), *client, *sec(name)))

        # no certificate at all, and the controller's name signed by another CA: no link
        r = jetson.run(probe("pub", "--mode", "client", "--connect", f"tcp/{pc.addr}:{PORT}",
                             "--key", f"mwomr/{trial.robot_id}/cmd/wheels", "--count", "1"),
                       cwd=REPO, check=False, timeout=60)
        assert r.returncode == 1 and "Unable to connect" in r.stderr, r.stderr
        r = jetson.run(probe("pub", *client, "--tls-dir", str(pki["rogue"].cert.parent),
                             "--tls-name", "controller", "--key",
                             f"mwomr/{trial.robot_id}/cmd/wheels", "--count", "1"),
                       cwd=REPO, check=False, timeout=60)
        assert r.returncode == 1 and "Unable to connect" in r.stderr, r.stderr

        try:
            rc = manager.wait(timeout=240)  # a liveness bound: the run itself takes seconds
        except subprocess.TimeoutExpired:
            raise AssertionError(f"run did not finish: {log('manager')}") from None
        assert rc == 0, f"run exited {rc}: {log('manager')}\ntwin: {log('twin')}"
        forger.send_signal(signal.SIGTERM)
        forged_out, forged_err = forger.communicate(timeout=30)
        forged = json.loads(forged_out.strip().splitlines()[-1])

    # the intruder was connected and forged a command for every step it saw ...
    assert forged["forged"] == forged["clocks"] > 0, (forged, forged_err)
    report = json.loads((out / "report.json").read_text())
    (entry,) = report["trials"]
    assert entry["faulted"] is None and entry["mcap"]
    meta, res = read_trial(entry["mcap"])
    # ... and none reached the twin: one command per step (the controller's), none dropped
    nodes = json.loads(meta["outcome"]["nodes_json"])
    assert nodes["twin"]["msgs_in"][keys.CMD] == trial.n_steps == 300
    assert nodes["twin"]["decode_errors"] == {}
    assert meta["counts"][keys.CMD] == trial.n_steps
    assert nodes["controller"]["msgs_out"][keys.CMD] == trial.n_steps
    # the same trial on one host, in-process: every series and the metrics, exactly
    for name in SERIES:
        np.testing.assert_array_equal(getattr(res, name), getattr(ref, name), err_msg=name)
    assert not np.any(np.all(res.u_cmd == FORGED_U, axis=1))
    assert compute_metrics(res, trial) == compute_metrics(ref, trial)
    one_host = build_report(exp, [trial], [ref], tmp_path / "one-host", figures=False)
    assert entry["metrics"] == one_host["trials"][0]["metrics"]

    # the report's hosts section: the nodes' clocks as the manager saw them
    hosts = entry["hosts"]
    assert set(hosts) == {"twin", "estimator", "controller"}
    for node_name, h in hosts.items():
        assert h["samples"] >= 1 and h["latency_ns"] > 0, (node_name, h)
        assert abs(h["offset_ns"]) <= h["error_bound_ns"], (node_name, h)  # same clock: 0
        assert h["msgs_version"] == VERSION  # this build's message set
    assert "## Hosts" in (out / "report.md").read_text()
