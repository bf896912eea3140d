"""End to end over Zenoh, lockstep (architecture.md sections 1, 4, 8): the nodes as separate
processes give exactly the in-process runner's floats, every message is in the MCAP with its
schema, the report regenerates from the MCAP, a silent controller faults the trial with the
reason, and no process is left behind (also on Ctrl-C or a killed manager)."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from mwomr_hil.experiment import manager
from mwomr_hil.experiment.cli_run import select_trials
from mwomr_hil.experiment.config import load_experiment
from mwomr_hil.experiment.manager import (NODE_NAMES, ManagerNode, managed_nodes,
                                          run_experiment_distributed, run_trial_distributed)
from mwomr_hil.experiment.metrics import compute_metrics
from mwomr_hil.experiment.recorder import read_trial
from mwomr_hil.experiment.runner import run_trial_inprocess
from mwomr_hil.experiment.spec import ExperimentSpec, TrialSpec
from mwomr_hil.msgs import keys
from mwomr_hil.msgs.codec import decode
from mwomr_hil.msgs.types import SCHEMA_NAMES
from mwomr_hil.nodes.controller import ControllerNode
from mwomr_hil.nodes.runtime import unix_socket_dir
from mwomr_hil.nodes.trials import load_trials

from nodes_support import (Procs, endpoint, fifo_allowed, isolated, log_of, pid_alive, robot_id,
                           wait_until, write_experiment)

ROOT = Path(__file__).resolve().parents[1]
LEMNISCATE = ROOT / "experiments" / "paper_lemniscate.yaml"
FOXGLOVE = ROOT / "mwomr_hil" / "msgs" / "foxglove"
SERIES = ("t", "truth", "ref", "ref_v", "est", "u_cmd", "u", "s", "k_hat", "phase", "truth_v",
          "est_v", "omega", "u_eq", "u_bf")
#: keys a lockstep trial of the paper's experiment publishes: its estimator is the EKF on the
#: twin's sensor models (issue 4), so a lidar scan instead of the placeholder's pose sensor
PUBLISHED = {keys.ENCODERS, keys.IMU, keys.LIDAR, keys.ESTIMATE, keys.REF, keys.CMD,
             keys.APPLIED, keys.DIAG, keys.TRUTH, keys.CLOCK, keys.TF, keys.LOG,
             keys.TRIAL_CONTROL, *(keys.status(n) for n in (*NODE_NAMES, "manager"))}
#: keys the twin/estimator/controller publish once per control step (the lidar: every 10th,
#: at 10 Hz)
PER_STEP = {keys.ENCODERS, keys.IMU, keys.ESTIMATE, keys.REF, keys.CMD,
            keys.APPLIED, keys.DIAG, keys.TRUTH, keys.CLOCK, keys.TF}


def _on_robot(exp: ExperimentSpec, robot: str) -> ExperimentSpec:
    return dataclasses.replace(exp, trials=tuple(dataclasses.replace(t, robot_id=robot)
                                                 for t in exp.trials))


def check_mcap(path: Path, trial: TrialSpec) -> dict[str, Any]:
    """Every key has a json channel with its jsonschema schema, counts match the publishers'
    seq numbers, Foxglove-named channels validate against Foxglove's schemas."""
    official = {p.stem: jsonschema.Draft7Validator(json.loads(p.read_text()))
                for p in FOXGLOVE.glob("*.json")}
    k = keys.Keys(trial.robot_id)
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {k.key(s) for s in PUBLISHED}
        seqs: dict[str, list[int]] = {}
        for schema, channel, message in reader.iter_messages():
            sfx = channel.topic[len(k.prefix) + 1:]
            typ = keys.topic_type(sfx)
            assert typ is not None
            assert channel.message_encoding == "json"
            assert schema is not None and schema.encoding == "jsonschema"
            assert schema.name == SCHEMA_NAMES[typ]
            msg = decode(typ, message.data)
            seqs.setdefault(sfx, []).append(msg.seq)
            if schema.name.startswith("foxglove."):
                official[schema.name.split(".")[1]].validate(json.loads(message.data))
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    nodes = json.loads(meta["mwomr.outcome"]["nodes_json"])
    for sfx, got in seqs.items():
        assert got == list(range(got[0], got[0] + len(got))), f"{sfx}: seq gaps or reordering"
        assert summary.statistics.channel_message_counts[topics[k.key(sfx)].id] == len(got)
        if sfx == keys.LIDAR:
            assert len(got) == trial.n_steps // 10, sfx
        if sfx in PER_STEP:
            assert len(got) == trial.n_steps, sfx
            sender = next(n for n in nodes.values() if sfx in n["msgs_out"])
            assert got[-1] + 1 == sender["msgs_out"][sfx]  # the publisher's own count
    return nodes


def test_lemniscate_lockstep_over_zenoh_equals_inprocess(tmp_path: Path) -> None:
    # the README's experiment, 3 s per controller: every series bit-identical to --inprocess
    exp = _on_robot(select_trials(load_experiment(LEMNISCATE), None, 3.0), robot_id())
    results, paths = run_experiment_distributed(exp, tmp_path / "run", progress_bar=False)
    assert len(results) == len(exp.trials) == 4
    pids = set()
    for trial, res, path in zip(exp.trials, results, paths):
        assert res.faulted is None, res.faulted
        ref = run_trial_inprocess(trial)
        for name in SERIES:
            np.testing.assert_array_equal(getattr(res, name), getattr(ref, name), err_msg=name)
        assert compute_metrics(res, trial) == compute_metrics(ref, trial)
        assert res.meta["feedback"] == ref.meta["feedback"]
        assert res.events == ref.events
        # where the step went (report "Where the step goes"): from the nodes' status deltas
        # over this trial alone (the same node processes serve all four trials), every
        # step's estimate handled once by the controller and its command once by the twin
        h = res.meta["handlers"]
        assert h["controller"][keys.ESTIMATE]["messages"] == res.samples == trial.n_steps
        assert h["twin"][keys.CMD]["messages"] == trial.n_steps
        assert all(v["ns"] > 0 for node in NODE_NAMES for v in h[node].values()), h
        nodes = check_mcap(Path(path), trial)  # type: ignore[arg-type]
        pids |= {n["pid"] for name, n in nodes.items() if name in NODE_NAMES}
        meta, again = read_trial(path)  # type: ignore[arg-type]
        assert meta["trial"] == trial and meta["complete"]
        np.testing.assert_array_equal(again.truth, res.truth)
    assert len(pids) == 3 and not any(pid_alive(p) for p in pids)  # nothing left behind

    # `mwomr-hil report RUN.mcap` regenerates the run's report
    cmd = [sys.executable, "-m", "mwomr_hil.cli"]
    run_json = tmp_path / "run.json"
    from mwomr_hil.experiment.report import build_report
    build_report(exp, list(exp.trials), results, tmp_path / "run", paths, figures=False)
    run_json.write_text((tmp_path / "run" / "report.json").read_text())
    out = subprocess.run([*cmd, "report", *map(str, paths), "--out", str(tmp_path / "rep"),
                          "--no-figures"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    a = json.loads(run_json.read_text())
    b = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert [t["metrics"] for t in a["trials"]] == [t["metrics"] for t in b["trials"]]
    # the experiment's warnings (the paper's p/q < a/b, spec 6.1) and its nodes setting come
    # back too (they were [] and "managed" whatever the run had: a reviewer's report)
    assert b["warnings"] == a["warnings"] == list(exp.warnings) and exp.warnings
    assert f"nodes {exp.nodes}\n" in (tmp_path / "rep" / "report.md").read_text()
    # a file given twice, or a directory, is refused with the reason (exit 2)
    for bad, why in (([paths[0], paths[0]], "given twice"), ([tmp_path / "run"], "is a "
                                                                                "directory")):
        p = subprocess.run([*cmd, "report", *map(str, bad), "--out", str(tmp_path / "x")],
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 2 and why in p.stderr, p.stderr


def test_feedback_truth_and_estimate_both_exact(tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    robot = robot_id()
    made: list[str] = []  # the managed mesh's socket directories
    real = manager.unix_socket_dir

    @contextlib.contextmanager
    def spy() -> Any:
        with real() as d:
            made.append(d)
            yield d
    monkeypatch.setattr(manager, "unix_socket_dir", spy)
    for fb in ("truth", "estimate"):
        cfg = write_experiment(tmp_path / f"{fb}.yaml", robot=robot, feedback=fb,
                               controllers="[bfanftsmc]", duration=1.5)
        exp = load_experiment(cfg)
        (res,), (path,) = run_experiment_distributed(exp, tmp_path / fb, progress_bar=False)
        ref = run_trial_inprocess(exp.trials[0])
        assert res.faulted is None
        for name in SERIES:
            np.testing.assert_array_equal(getattr(res, name), getattr(ref, name), err_msg=name)
    assert len(made) == 2 and not any(os.path.exists(d) for d in made)  # one per run, removed


def test_managed_mesh_on_unix_sockets_removed_at_the_end(tmp_path: Path) -> None:
    # each managed process listens on its own Unix socket (no TCP port that another process
    # could take between choosing and binding it), in one private directory that goes with
    # the nodes
    robot = robot_id()
    exp = load_experiment(write_experiment(tmp_path / "exp.yaml", robot=robot))
    names = ("manager", *NODE_NAMES)
    with managed_nodes(exp, robot, tmp_path / "nodes") as (procs, zmgr):
        sockets = os.path.dirname(zmgr.listen[0].partition("/")[2])
        assert stat.S_IMODE(os.stat(sockets).st_mode) == 0o700
        for i, name in enumerate(names):
            o = procs.mesh[name]
            assert o.listen == (f"unixsock-stream/{sockets}/{name}.sock",)
            assert o.connect == tuple(f"unixsock-stream/{sockets}/{n}.sock" for n in names[:i])
        with zmgr.open() as s, ManagerNode(s, robot) as mgr:
            assert mgr.wait_alive(NODE_NAMES, 30) == [], [procs.tail(n) for n in NODE_NAMES]
            assert all(stat.S_ISSOCK(os.stat(f"{sockets}/{n}.sock").st_mode) for n in names)
    assert not os.path.exists(sockets)


class SilentController(ControllerNode):
    """A controller that stops answering after ``quiet_after`` steps (but stays alive)."""

    quiet_after = 20

    def on_estimate(self, msg: Any, arrival_ns: int) -> None:
        if self.step + 1 < self.quiet_after:
            super().on_estimate(msg, arrival_ns)


@pytest.mark.parametrize("via", ["direct", "can"])
def test_lockstep_without_reply_faults_with_the_reason(tmp_path: Path, procs: Procs,
                                                       via: str) -> None:
    # via can: the emulated board's LockstepTimeout (its reason used to be lost to a NameError
    # in the node's handler, and the trial ended as "node 'twin' lost")
    robot = robot_id()
    cfg = write_experiment(tmp_path / "exp.yaml", robot=robot, lockstep_s=0.5, duration=2.0)
    if via != "direct":
        cfg.write_text(cfg.read_text().replace("  type: twin\n", f"  type: twin\n  via: {via}\n"))
    exp = load_experiment(cfg)
    _, trials, _ = load_trials(cfg)
    ep = endpoint()
    node_opts = isolated(connect=(ep,))
    procs.start_nodes(("twin", "estimator"), cfg, node_opts)  # nodes: external
    with isolated(listen=ep).open() as mgr_s, node_opts.open() as ctrl_s:
        ctrl = SilentController(ctrl_s, trials, robot, source=str(cfg))
        th = threading.Thread(target=ctrl.run, daemon=True)
        th.start()
        try:
            with ManagerNode(mgr_s, robot) as mgr:
                assert mgr.wait_alive(NODE_NAMES, 30) == [], [log_of(p) for p in procs.procs]
                res = run_trial_distributed(mgr, exp, exp.trials[0], tmp_path / "t.mcap")
        finally:
            ctrl.request_stop()
            th.join(timeout=10)
            ctrl.close()
    assert res.faulted is not None
    if via == "direct":
        assert "twin: lockstep: no cmd/wheels stamped for step 20" in res.faulted
        assert "timeouts.lockstep_s" in res.faulted
        np.testing.assert_array_equal(res.truth, run_trial_inprocess(exp.trials[0]).truth[:20])
    else:  # the MCU waits for the command whose RefCounter is sample 20's
        assert "twin: lockstep: no command answering sample 20 within 0.5 s" in res.faulted, \
            res.faulted
    assert res.samples == 20  # the steps that completed


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


@pytest.mark.parametrize("how", ["sigint", "sigkill"])
def test_interrupted_run_leaves_no_process_behind(tmp_path: Path, procs: Procs,
                                                  how: str) -> None:
    cfg = write_experiment(tmp_path / "exp.yaml", robot=robot_id(), duration=600.0)
    out = tmp_path / "out"
    run = procs.start([sys.executable, "-m", "mwomr_hil.cli", "run", str(cfg), "--out",
                       str(out), "--no-figures"], "run")
    kids: list[int] = []

    def started() -> bool:
        kids[:] = [p for p in _children(run.pid) if pid_alive(p)]
        return (len(kids) == 3 and (out / "csmc.mcap").exists()) or run.poll() is not None
    wait_until(started, 60, "the run to start its three nodes and its recording")
    assert run.poll() is None, log_of(run)
    # the nodes' mesh: Unix sockets in one directory, removed when the run ends (Ctrl-C)
    args = {a for k in kids for a in Path(f"/proc/{k}/cmdline").read_bytes().split(b"\0")}
    sockets = {os.path.dirname(a.decode().partition("/")[2]) for a in args
               if a.startswith(b"unixsock-stream/")}
    assert len(sockets) == 1 and os.path.isdir(next(iter(sockets))), args
    wait_until(lambda: (out / "csmc.mcap").stat().st_size > 10_000, 60, "steps to be recorded")
    if how == "sigint":
        run.send_signal(signal.SIGINT)  # Ctrl-C
        assert run.wait(timeout=60) == 1, log_of(run)  # the trial is reported as faulted
        report = json.loads((out / "report.json").read_text())
        assert "interrupted" in report["trials"][0]["faulted"]
        meta, res = read_trial(out / "csmc.mcap")
        assert meta["complete"] and res.faulted and "interrupted" in res.faulted
        assert not os.path.exists(next(iter(sockets)))
    else:
        run.send_signal(signal.SIGKILL)  # the manager dies without cleaning up
        run.wait(timeout=10)
    # the nodes stop by themselves when their manager is gone (--parent-pid)
    wait_until(lambda: not any(pid_alive(p) for p in kids), 30, f"nodes {kids} to exit")
    if how == "sigkill":  # a killed manager cannot remove its socket directory: the next
        left = next(iter(sockets))  # run's (any new socket directory) sweeps it
        assert os.path.isdir(left)
        try:
            with unix_socket_dir() as fresh:
                assert fresh != left and not os.path.exists(left)
        finally:
            shutil.rmtree(left, ignore_errors=True)


@pytest.mark.slow
def test_readme_command_full_lemniscate_metrics_equal_inprocess(tmp_path: Path) -> None:
    # the README's first command (4 controllers x 60 s, nodes as processes) against --inprocess
    cmd = [sys.executable, "-m", "mwomr_hil.cli", "run", str(LEMNISCATE), "--no-figures"]
    dist = subprocess.run([*cmd, "--out", str(tmp_path / "d")], capture_output=True, text=True,
                          timeout=900)
    inp = subprocess.run([*cmd, "--out", str(tmp_path / "i"), "--inprocess"],
                         capture_output=True, text=True, timeout=900)
    assert dist.returncode == inp.returncode == 0, dist.stderr + inp.stderr
    a = json.loads((tmp_path / "d" / "report.json").read_text())
    b = json.loads((tmp_path / "i" / "report.json").read_text())
    assert [t["samples"] for t in a["trials"]] == [6000] * 4
    assert [t["metrics"] for t in a["trials"]] == [t["metrics"] for t in b["trials"]]
    assert all(Path(t["mcap"]).is_file() for t in a["trials"])


def test_external_nodes_started_elsewhere(tmp_path: Path, procs: Procs) -> None:
    # nodes: external -- started by hand with the same YAML; the manager only connects
    robot = robot_id()
    cfg = write_experiment(tmp_path / "exp.yaml", robot=robot, duration=1.0, startup_s=3.0)
    exp = load_experiment(cfg)
    ep = endpoint()
    with_manager = isolated(connect=(ep,))
    procs.start_node("twin", cfg, isolated(listen=ep))
    (res,), _ = run_experiment_distributed(exp, tmp_path / "one", zenoh=with_manager,
                                           nodes="external", progress_bar=False)
    # only the twin is up: the trial faults, naming who is missing and how to start them
    assert res.faulted is not None and "node(s) controller, estimator of robot" in res.faulted
    assert "not alive within timeouts.startup_s = 3 s" in res.faulted
    assert "mwomr-hil node NAME --config" in res.faulted
    procs.start_nodes(("estimator", "controller"), cfg, isolated(connect=(ep,)))
    (res,), (path,) = run_experiment_distributed(exp, tmp_path / "two", zenoh=with_manager,
                                                 nodes="external", progress_bar=False)
    assert res.faulted is None and path is not None
    ref = run_trial_inprocess(exp.trials[0])
    for name in SERIES:
        np.testing.assert_array_equal(getattr(res, name), getattr(ref, name), err_msg=name)


def test_run_with_rt_priority_gives_every_process_it_and_the_same_floats(tmp_path: Path
                                                                         ) -> None:
    """``mwomr-hil run --rt-priority 2``: each node process says in its log that all its
    threads run under SCHED_FIFO 2 (runtime.run_nodes_process reads /proc/self/task), and
    the trial's floats equal the in-process runner's (scheduling changes timing, never
    results: lockstep). Where SCHED_FIFO is not allowed, each process warns and runs anyway."""
    robot = robot_id()
    cfg = write_experiment(tmp_path / "exp.yaml", robot=robot, controllers="[bfanftsmc]",
                           duration=1.0)
    r = subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "run", str(cfg), "--out",
                        str(tmp_path / "out"), "--no-figures", "--rt-priority", "2"],
                       capture_output=True, text=True, timeout=300)  # a liveness bound
    assert r.returncode == 0, r.stderr
    allowed = fifo_allowed()
    for n in NODE_NAMES:
        log = (tmp_path / "out" / "logs" / f"{robot}-{n}.log").read_text()
        if allowed:
            assert "--rt-priority 2: threads by scheduling fifo:2 " in log, (n, log[-2000:])
            assert "other" not in log.split("threads by scheduling", 1)[1].split("\n", 1)[0]
        else:
            assert "cannot switch to SCHED_FIFO" in log, (n, log[-2000:])
    (entry,) = json.loads((tmp_path / "out" / "report.json").read_text())["trials"]
    exp = load_experiment(cfg)
    _, res = read_trial(entry["mcap"])
    ref = run_trial_inprocess(exp.trials[0])
    for name in SERIES:
        np.testing.assert_array_equal(getattr(res, name), getattr(ref, name), err_msg=name)
