"""The experiment manager: runs trials over Zenoh with the nodes as separate OS processes,
records each trial to MCAP and computes the results from the files (architecture.md
sections 1, 4 and 8).

Per robot id of the experiment:

1. ``nodes: managed`` (default): start ``mwomr-hil node {twin,estimator,controller}`` as child
   processes on a loopback full mesh (each listens on its own Unix socket in a private
   directory removed at the end, connects to the earlier ones, multicast scouting off; with a
   TLS identity the mesh is mutual TLS on free TCP ports and each child gets its own role's
   certificate from the same directory). ``nodes: external``: the nodes
   were started elsewhere (with the same YAML, possibly on other hosts); only wait for them.
2. Wait for their liveliness tokens (``timeouts.startup_s``; the error names who is missing).
   External nodes must also answer the query on ``sync/<node>`` with the message-set version
   of this manager (:data:`mwomr_hil.msgs.types.VERSION`), or the run is refused, naming the
   node, its version and its host. Before each trial the manager measures each external
   node's clock offset and the latency to it (:func:`mwomr_hil.security.clock.
   estimate_clock_offset`); they go into the trial's metadata (``hosts``) and the report.
   Nothing depends on the clocks agreeing: lockstep stamps are simulation time, and a real-time
   trial's epoch is given on the twin's clock (the manager's clock plus the measured offset).
3. Per trial: start the :class:`~mwomr_hil.experiment.recorder.Recorder`, send ``prepare``
   (trial name, config digest, epoch), wait for every node ``ready``, send ``start``, watch
   (twin ``done``; any node ``faulted``; a liveliness token lost; no progress for
   ``timeouts.stall_s``), send ``stop``, wait for the nodes' final counters and for the
   recorder to have written every message they sent, close the file, and rebuild the trial's
   :class:`TrialResult` from it (:func:`~mwomr_hil.experiment.recorder.read_trial`).
4. Stop the child processes (SIGINT, then SIGKILL after a grace period), also on an error or
   Ctrl-C; children also exit by themselves when the manager process disappears.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, ClassVar, TextIO

import msgspec

from ..msgs import keys
from ..msgs.codec import ns_to_time
from ..msgs.types import VERSION, NodeStatus, TrialControl
from ..nodes.runtime import (Node, NodeError, ZenohOptions, loopback_mesh, now_ns,
                             recorder_rt_priority, scheduling, set_default_scheduling,
                             unix_socket_dir)
from ..nodes.trials import actuator_limit, timeout, trial_digest, trial_json, trial_to_dict
from ..estimation.pluggable import warm_kernels_for
from .result import TrialResult
from .spec import ExperimentSpec, TrialSpec

NODE_NAMES = ("twin", "estimator", "controller")


def trial_nodes(trial: TrialSpec) -> tuple[str, ...]:
    """The nodes whose faults end a trial and whose messages are drained at its end: the
    three of :data:`NODE_NAMES`, and the bridge when the twin runs behind it (``plant.via``
    can or serial: it publishes the sensors, the clock and the CAN batches, whose last one
    goes out at the trial's last command). Readiness is waited for on all of them
    too: the twin starts its bridge child, which may come up after the first ``prepare``,
    so the manager repeats ``prepare`` until every one of them is ready."""
    via = getattr(trial.plant, "via", "direct")
    return (*NODE_NAMES, "bridge") if via in ("can", "serial") else NODE_NAMES
#: real time: trial time 0 is this far after ``start`` is sent, so every node has it [ns]
REALTIME_LEAD_NS = 200_000_000
#: ``prepare`` is repeated this often until every node of the trial is ready [s]: a node
#: whose subscription matched after the first one (the bridge a twin behind it starts) gets it.
#: Nodes take a ``prepare`` of the trial they hold in any state but idle for a repeat; a
#: ``stop`` of the trial goes first, so that one left over from an earlier run is idle
PREPARE_REPEAT_S = 0.5
#: key suffixes whose counts the manager does not wait for when draining (they keep changing)
_NOT_DRAINED = ("status/",)

#: progress(done, total, trial, result, wall_s), as ``mwomr_hil.experiment.cli_run`` defines it
Progress = Callable[[int, int, TrialSpec, TrialResult, float], None]


class ManagerError(RuntimeError):
    """The distributed run cannot proceed (nodes missing, bad options); names what and how."""


# ----------------------------------------------------------------------------- manager node
class ManagerNode(Node):
    """The manager's Zenoh side: sends ``trial/control``, follows every node's status."""

    NAME = "manager"
    SUBSCRIBES: ClassVar[dict[str, str]] = {keys.STATUS + "/*": "on_status"}
    PUBLISHES = (keys.TRIAL_CONTROL,)

    #: a 'faulted' status that no other state of its node preceded since :meth:`begin_trial`
    #: counts only this long after it [s]: it may be a stale one, sent before the node took
    #: the trial's reset 'stop' (which it answers with 'idle'; the periodic status is 1 s)
    STALE_FAULT_S = 1.5

    def __init__(self, session: Any, robot: str, **kw: Any) -> None:
        super().__init__(session, robot, **kw)
        self.statuses: dict[str, NodeStatus] = {}
        self.lost: list[str] = []
        #: nodes heard in a state other than 'faulted' since begin_trial
        self._heard_ok: set[str] = set()
        self._began = time.monotonic()

    def on_status(self, msg: NodeStatus, arrival_ns: int) -> None:
        self.statuses[msg.node] = msg
        if msg.state != "faulted":
            self._heard_ok.add(msg.node)

    def begin_trial(self) -> None:
        """Forget the nodes' statuses and lost tokens, after handling what is queued: that
        belongs to before the trial (a node's periodic 'faulted' of an earlier run of the
        same trial name must not end this one: its reset 'stop' is on the way)."""
        while self.spin_once(0):
            pass
        self.lost.clear()
        self.statuses.clear()
        self._heard_ok.clear()
        self._began = time.monotonic()

    def fault_of(self, node: str, trial: str, now: float | None = None) -> str | None:
        """The reason ``node`` reports being faulted on ``trial``, or None. A 'faulted' with
        no other state of the node before it since :meth:`begin_trial` counts only after
        :attr:`STALE_FAULT_S` (it may still be in flight from before the reset 'stop'; a
        node that refuses the trial outright is reported that much later)."""
        st = self.statuses.get(node)
        if st is None or st.trial != trial or st.state != "faulted":
            return None
        if node not in self._heard_ok and \
                (time.monotonic() if now is None else now) - self._began < self.STALE_FAULT_S:
            return None
        return st.reason

    def on_alive(self, node: str, alive: bool) -> None:
        if not alive and node in NODE_NAMES:
            self.lost.append(node)

    def send(self, command: str, trial: str, epoch_ns: int = 0, digest: str = "",
             reason: str = "") -> None:
        self.out[keys.TRIAL_CONTROL].put(TrialControl(
            timestamp=ns_to_time(now_ns()), seq=0, command=command,  # type: ignore[arg-type]
            trial=trial, epoch_ns=epoch_ns, digest=digest, reason=reason))

    def pump(self, seconds: float) -> None:
        """Handle incoming messages for ``seconds``."""
        end = time.monotonic() + seconds
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return
            self.spin_once(left)

    def wait_for(self, cond: Callable[[], bool], timeout_s: float,
                 abort: Callable[[], bool] | None = None) -> bool:
        """Handle messages until ``cond()`` (True) or timeout / ``abort()`` (False)."""
        end = time.monotonic() + timeout_s
        while not cond():
            if abort is not None and abort():
                return False
            left = end - time.monotonic()
            if left <= 0:
                return False
            self.spin_once(min(left, 0.05))
        return True


# --------------------------------------------------------------------------- child processes
def process_groups(compose: Sequence[str] = ()) -> list[tuple[str, ...]]:
    """The node processes of a managed run: ``compose`` entries like ``estimator+controller``
    put those nodes in one process (:func:`mwomr_hil.nodes.runtime.run_nodes_process`); every
    other node of :data:`NODE_NAMES` gets its own. Raises ManagerError on a bad entry."""
    from ..nodes.cli_node import parse_node_names
    groups: list[tuple[str, ...]] = []
    taken: set[str] = set()
    for c in compose:
        try:
            names = parse_node_names(c)
        except NodeError as exc:
            raise ManagerError(f"--compose {c}: {exc}") from None
        if len(names) < 2:
            raise ManagerError(f"--compose {c}: name two or more nodes joined with '+'")
        if taken & set(names):
            raise ManagerError(f"--compose {c}: {', '.join(sorted(taken & set(names)))} "
                               f"already composed in another process")
        taken |= set(names)
        groups.append(names)
    return [*groups, *((n,) for n in NODE_NAMES if n not in taken)]


def process_name(group: Sequence[str]) -> str:
    return "+".join(group)


class NodeProcesses:
    """The node processes of one robot, started and always stopped by the manager.

    ``groups``: which nodes share a process (:func:`process_groups`; default one process per
    node). ``mesh`` is keyed by process name (``estimator+controller``); :meth:`exited` and
    :meth:`tail` take node names."""

    def __init__(self, robot: str, trials_file: Path, mesh: dict[str, ZenohOptions],
                 log_dir: Path, python: str | None = None,
                 groups: Sequence[tuple[str, ...]] | None = None) -> None:
        self.robot = robot
        self.trials_file = trials_file
        self.mesh = mesh
        self.log_dir = log_dir
        self.python = python or sys.executable
        self.groups = [tuple(g) for g in (groups or process_groups())]
        self._proc_of = {n: process_name(g) for g in self.groups for n in g}
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self._logs: dict[str, TextIO] = {}

    def command(self, name: str) -> list[str]:
        return [self.python, "-m", "mwomr_hil.cli", "node", name,
                "--trials-json", str(self.trials_file), "--robot", self.robot,
                "--parent-pid", str(os.getpid()), *self.mesh[name].to_args()]

    def log_path(self, name: str) -> Path:
        return self.log_dir / f"{self.robot}-{name}.log"

    def start(self) -> "NodeProcesses":
        self.log_dir.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        for name in (process_name(g) for g in self.groups):
            log = open(self.log_path(name), "w")
            self._logs[name] = log
            self.procs[name] = subprocess.Popen(
                self.command(name), stdin=subprocess.DEVNULL, stdout=log,
                stderr=subprocess.STDOUT, env=env, start_new_session=True)
        return self

    def exited(self) -> dict[str, int]:
        """Nodes whose process has exited -> its exit status."""
        return {n: rc for n, pname in self._proc_of.items()
                if (p := self.procs.get(pname)) is not None and (rc := p.poll()) is not None}

    def tail(self, name: str, lines: int = 5) -> str:
        """The last lines of the log of node ``name``'s process."""
        try:
            text = self.log_path(self._proc_of.get(name, name)).read_text(
                errors="replace").strip().splitlines()
        except OSError:
            return ""
        return " | ".join(text[-lines:])

    def stop(self, grace_s: float = 5.0) -> dict[str, int]:
        """SIGINT every child, SIGKILL whatever is left after ``grace_s``; returns exit codes."""
        for p in self.procs.values():
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    p.send_signal(signal.SIGINT)
        end = time.monotonic() + grace_s
        codes: dict[str, int] = {}
        for name, p in self.procs.items():
            try:
                codes[name] = p.wait(timeout=max(0.0, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                codes[name] = p.wait()
        for log in self._logs.values():
            log.close()
        return codes

    def __enter__(self) -> "NodeProcesses":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


# --------------------------------------------------------------------------------- progress
class ProgressBar:
    """``[#####.....] trial  12.3/60 s`` on stderr while a trial runs (only on a terminal)."""

    def __init__(self, stream: TextIO | None = None, enabled: bool | None = None) -> None:
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self._last = 0.0

    def update(self, trial: str, done_s: float, total_s: float) -> None:
        if not self.enabled or time.monotonic() - self._last < 0.2:
            return
        self._last = time.monotonic()
        frac = 0.0 if total_s <= 0 else min(1.0, done_s / total_s)
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        self.stream.write(f"\r[{bar}] {trial} {done_s:6.1f}/{total_s:g} s")
        self.stream.flush()

    def clear(self) -> None:
        if self.enabled:
            self.stream.write("\r" + " " * 79 + "\r")
            self.stream.flush()


# ---------------------------------------------------------------------------------- a trial
def _drained(mgr: ManagerNode, rec: Any, nodes: Sequence[str]) -> bool:
    """Has the recorder written every message the nodes' last status says they sent? (Keys on
    which the recorder dropped malformed payloads are not waited for.)"""
    bad = rec.stats()["decode_errors"]
    for n in nodes:
        st = mgr.statuses.get(n)
        if st is None:
            continue
        for suffix, sent in st.msgs_out.items():
            if suffix.startswith(_NOT_DRAINED) or suffix in bad:
                continue
            if rec.last_seq(suffix) + 1 < sent:
                return False
    return True


def run_trial_distributed(mgr: ManagerNode, exp: ExperimentSpec, trial: TrialSpec,
                          path: Path, *, procs: NodeProcesses | None = None,
                          bar: ProgressBar | None = None,
                          hosts: dict[str, dict[str, Any]] | None = None) -> TrialResult:
    """Run one trial with the nodes already alive; record it to ``path``; read it back.

    ``hosts``: the clock offset / latency per external node (:func:`measure_hosts`), recorded
    in the trial's metadata; a real-time epoch is then set on the twin's clock."""
    from .recorder import Recorder, read_trial
    digest = trial_digest(trial)
    startup = timeout(trial, "startup_s")
    stall = timeout(trial, "stall_s")
    faults: list[str] = []
    events: list[str] = []
    mgr.begin_trial()

    nodes = trial_nodes(trial)

    def node_faults() -> bool:
        for n in nodes:
            reason = mgr.fault_of(n, trial.name)
            if reason is not None:
                msg = f"{n}: {reason}"
                if msg not in faults:
                    faults.append(msg)
        for n in mgr.lost:
            msg = f"node {n!r} lost (its liveliness token went away)"
            if procs is not None and n in procs.exited():
                msg += f", exit status {procs.exited()[n]}; log: {procs.tail(n)}"
            if msg not in faults:
                faults.append(msg)
        return bool(faults)

    def is_ready(n: str) -> bool:
        st = mgr.statuses.get(n)
        return st is not None and st.trial == trial.name and st.state in ("ready", "running")

    def all_ready() -> bool:
        # ... and the recorder has demonstrably received from every node: zenoh drops what a
        # publisher puts in the first milliseconds after a new subscription matches
        return all(is_ready(n) and rec.count(keys.status(n)) > 0 for n in nodes)

    next_prepare = 0.0

    def prepared() -> bool:
        # (re)send 'prepare' until all are ready: nodes ignore a duplicate of their trial's
        nonlocal next_prepare
        if all_ready():
            return True
        if time.monotonic() >= next_prepare:
            mgr.send("prepare", trial.name, epoch, digest)
            next_prepare = time.monotonic() + PREPARE_REPEAT_S
        return False

    rec = Recorder(mgr.session, mgr.keys.robot, path).start()
    try:
        if exp.source and os.path.isfile(exp.source):
            with open(exp.source, "rb") as fh:
                rec.add_attachment(os.path.basename(exp.source), "application/yaml", fh.read())
        rec.add_metadata("mwomr.experiment", {"name": exp.name, "source": exp.source,
                                              "raw_json": json.dumps(exp.raw, default=repr),
                                              "nodes": exp.nodes,
                                              "warnings_json": json.dumps(list(exp.warnings))})
        epoch = now_ns() if trial.mode != "realtime" else 0
        # a node still 'done' or 'faulted' with this trial's name (a run whose manager died
        # before its 'stop' arrived) would take the 'prepare' below for a repeat: reset it
        mgr.send("stop", trial.name, reason="reset before prepare")
        if not mgr.wait_for(prepared, startup, abort=node_faults) and not faults:
            not_ready = [f"{n} ({st.state if (st := mgr.statuses.get(n)) else 'no status'})"
                         for n in nodes if not is_ready(n)]
            faults.append(f"nodes not ready within timeouts.startup_s = {startup:g} s: "
                          f"{', '.join(not_ready) or 'not heard by the recorder'}")
        if not faults and trial.mode == "realtime":
            epoch = realtime_epoch(now_ns(), hosts)
        rec.add_metadata("mwomr.trial", _trial_metadata(exp, trial, epoch, digest, hosts))
        if not faults:
            mgr.trial = trial.name
            mgr.set_state("running")
            mgr.send("start", trial.name, epoch)
            _watch(mgr, rec, trial, stall, node_faults, faults, bar)
        if mgr.lost and trial.mode == "realtime":
            # give the twin its deadman time to react to a lost node, so the log shows it
            def twin_reacted() -> bool:
                st = mgr.statuses.get("twin")
                return st is not None and st.state == "faulted"
            mgr.wait_for(twin_reacted, timeout(trial, "deadman_s") + 1.0)
            node_faults()
    except KeyboardInterrupt:
        faults.append("interrupted (Ctrl-C)")
        raise
    finally:
        reason = "; ".join(faults)
        try:
            _stop_and_drain(mgr, rec, trial, reason, events)
        finally:
            if bar is not None:
                bar.clear()
            rec.close({"faulted": reason, "events_json": json.dumps(events),
                       "nodes_json": json.dumps({n: _status_dict(st)
                                                 for n, st in mgr.statuses.items()})})
    _, result = read_trial(path)
    return result


def _stop_and_drain(mgr: ManagerNode, rec: Any, trial: TrialSpec, reason: str,
                    events: list[str]) -> None:
    """Send ``stop``, wait for the nodes' final status, then for the recorder to have written
    every message they say they sent (5 s each at most)."""
    with contextlib.suppress(Exception):  # the session may be gone: still close the file
        mgr.send("stop", trial.name, reason=reason)
        alive = [n for n in trial_nodes(trial) if n in mgr.alive]

        def stopped() -> bool:
            return all((st := mgr.statuses.get(n)) is not None and st.trial == trial.name
                       and st.state == "idle" for n in alive)
        mgr.wait_for(stopped, 5.0)
        mgr.set_state("faulted" if reason else "done", reason)
        mgr.wait_for(lambda: _drained(mgr, rec, alive) and rec.pending() == 0, 5.0)
        if not _drained(mgr, rec, alive):
            events.append("recorder: some messages the nodes sent were not received within "
                          "5 s of the end")


def _status_dict(st: NodeStatus) -> dict[str, Any]:
    return msgspec.to_builtins(st)  # type: ignore[no-any-return]


def _watch(mgr: ManagerNode, rec: Any, trial: TrialSpec, stall_s: float,
           node_faults: Callable[[], bool], faults: list[str], bar: ProgressBar | None) -> None:
    """Follow the running trial until the twin is done, something faults, or it stalls."""
    n = trial.n_steps
    last_count, last_change = -1, time.monotonic()
    while True:
        mgr.spin_once(0.05)
        if node_faults():
            return
        st = mgr.statuses.get("twin")
        if st is not None and st.trial == trial.name and st.state == "done":
            return
        count = rec.count(keys.TRUTH)
        if count != last_count:
            last_count, last_change = count, time.monotonic()
        elif time.monotonic() - last_change > stall_s:
            faults.append(f"no progress for timeouts.stall_s = {stall_s:g} s (twin at step "
                          f"{count} of {n})")
            return
        if bar is not None:
            bar.update(trial.name, count / trial.control_rate_hz, trial.duration_s)


def realtime_epoch(manager_now_ns: int, hosts: dict[str, dict[str, Any]] | None,
                   lead_ns: int = REALTIME_LEAD_NS) -> int:
    """Trial time 0 of a real-time trial, on the twin's clock [ns].

    The twin schedules step k at its own wall time ``epoch + k Ts`` and every other node only
    subtracts the epoch from the twin's stamps, so the epoch must be a time of the twin's
    clock: ``manager_now + lead + offset``, with ``offset`` = twin clock - manager clock as
    measured (:func:`measure_hosts`; 0 when the twin is not measured, i.e. on this host).
    The estimate is within ``error_bound_ns`` (half a round trip) of the true offset, far
    less than the lead."""
    twin = (hosts or {}).get("twin") or {}
    offset = twin.get("offset_ns")
    return int(manager_now_ns + lead_ns + (round(offset) if isinstance(offset, (int, float))
                                           else 0))


def check_versions(session: Any, robot: str, nodes: Sequence[str], wait_s: float
                   ) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """Ask each node for its :func:`~mwomr_hil.security.clock.node_info`; returns
    ``(infos, problems)``, a problem naming the node, its versions and host and the fix."""
    from .. import __version__
    from ..security.clock import query_info, sync_key
    infos: dict[str, dict[str, Any]] = {}
    problems: list[str] = []
    deadline = time.monotonic() + wait_s
    for n in nodes:
        key = sync_key(robot, n)
        info = query_info(session, key, wait_s=max(0.0, deadline - time.monotonic()))
        if info is None:
            problems.append(
                f"node {n!r} is alive but did not answer the version query on {key} within "
                f"{wait_s:g} s (an mwomr-hil from before message-set versioning, or an access-"
                f"control policy without queries on mwomr/**): install mwomr-hil {__version__} "
                "on its host")
            continue
        infos[n] = info
        if info.get("msgs_version") != VERSION:
            problems.append(
                f"node {n!r} on host {info.get('host', '?')!r} (mwomr-hil "
                f"{info.get('software', '?')}) speaks message-set version "
                f"{info.get('msgs_version', 'unknown')}, this manager version {VERSION} "
                f"(mwomr-hil {__version__}): refusing to run; install the same mwomr-hil on "
                "every host")
    return infos, problems


def measure_hosts(session: Any, robot: str, nodes: Sequence[str], n: int = 16,
                  infos: dict[str, dict[str, Any]] | None = None) -> dict[str, dict[str, Any]]:
    """Clock offset and latency from this process to each node (RFC 5905 on-wire exchanges,
    :func:`~mwomr_hil.security.clock.estimate_clock_offset`): ``{node: {"offset_ns",
    "error_bound_ns", "latency_ns", "rtt_min_ns", "rtt_median_ns", "samples", "lost",
    "host", "software", "msgs_version", "scheduling"}}``, or ``{node: {"error": why}}``."""
    from ..security.clock import ClockSyncError, estimate_clock_offset, sync_key
    out: dict[str, dict[str, Any]] = {}
    for node in nodes:
        try:
            est = estimate_clock_offset(session, sync_key(robot, node), n=n, timeout_s=1.0)
        except ClockSyncError as exc:
            out[node] = {"error": str(exc)}
            continue
        info = est.info or (infos or {}).get(node, {})
        out[node] = {"offset_ns": est.offset_ns, "error_bound_ns": est.error_bound_ns,
                     "latency_ns": est.latency_ns, "rtt_min_ns": est.rtt_min_ns,
                     "rtt_median_ns": est.rtt_median_ns, "samples": est.samples,
                     "lost": est.lost, "host": info.get("host"),
                     "software": info.get("software"), "msgs_version": info.get("msgs_version"),
                     "scheduling": info.get("scheduling")}
    return out


def _trial_metadata(exp: ExperimentSpec, trial: TrialSpec, epoch: int,
                    digest: str, hosts: dict[str, dict[str, Any]] | None = None
                    ) -> dict[str, str]:
    from ..control import make_controller
    from ..nodes.placeholder import feedback_description
    try:
        ctrl = make_controller(trial.controller, trial.controller_robot,
                               control_period_s=trial.control_period_ns / 1e9).describe()
    except Exception as exc:  # reported by the controller node as a fault
        ctrl = {"name": trial.controller.name, "describe_error": repr(exc)}
    extra = {"controller": ctrl, "controller_label": trial.controller.display,
             "trajectory": trial.trajectory.describe(), "robot": trial.robot.to_dict(),
             "control_rate_hz": trial.control_rate_hz,
             "control_period_ns": trial.control_period_ns,
             "physics_rate_hz": trial.physics_rate_hz, "duration_s": trial.duration_s,
             "feedback": feedback_description(trial),
             "theta": "continuous (not wrapped); the error e3 is wrapped to (-pi, pi]",
             # the manager's (the recorder's) scheduling: fifo:N-1 under `run --rt-priority
             # N` (managed nodes get N); external nodes say theirs in "hosts"
             "scheduling": scheduling()}
    if hosts:
        extra["hosts"] = hosts
    return {"trial": trial.name, "experiment": exp.name, "source": exp.source,
            "robot": trial.robot_id, "mode": trial.mode, "epoch_ns": str(epoch),
            "period_ns": str(trial.control_period_ns), "n_steps": str(trial.n_steps),
            "u_max": repr(actuator_limit(trial)), "digest": digest,
            "trial_json": trial_json(trial), "meta_json": json.dumps(extra, default=repr)}


# ------------------------------------------------------------------------------ experiment
def _groups(trials: Sequence[TrialSpec]) -> list[tuple[str, list[int]]]:
    out: dict[str, list[int]] = {}
    for i, t in enumerate(trials):
        out.setdefault(t.robot_id, []).append(i)
    return list(out.items())


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def run_experiment_distributed(exp: ExperimentSpec, out_dir: str | os.PathLike[str],
                               jobs: int = 1, progress: Progress | None = None, *,
                               zenoh: ZenohOptions | None = None, nodes: str | None = None,
                               progress_bar: bool | None = None, compose: Sequence[str] = ()
                               ) -> tuple[list[TrialResult], list[str | None]]:
    """Run every trial of ``exp`` over Zenoh, one MCAP file per trial in ``out_dir``.

    Parameters
    ----------
    exp
        The experiment (``exp.nodes``: ``managed`` or ``external``).
    out_dir
        Where ``<trial>.mcap`` and ``logs/`` (the node processes' output) go.
    jobs
        Unused: the trials of one robot run one after the other (they share its keys); kept for
        the ``cli_run`` backend signature.
    progress
        Called once per finished trial (``cli_run`` prints a line).
    zenoh
        The manager's Zenoh options. Managed nodes always run on a private loopback mesh that
        the manager joins; with ``external`` nodes these options are how to reach them.
    nodes
        Override ``exp.nodes``.
    progress_bar
        Show a progress bar on stderr (default: when stderr is a terminal).
    compose
        Managed nodes only: nodes that share one process, e.g. ``["estimator+controller"]``
        (one Zenoh session; what one publishes reaches the other by local delivery).

    Returns
    -------
    (results, mcap_paths)
        In trial order; a trial that could not run is a faulted result.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mode = nodes or exp.nodes
    if mode not in ("managed", "external"):
        raise ManagerError(f"nodes = {mode!r}: choose 'managed' or 'external'")
    trials = list(exp.trials)
    results: list[TrialResult | None] = [None] * len(trials)
    paths: list[str | None] = [None] * len(trials)
    bar = ProgressBar(enabled=progress_bar)
    user = zenoh or ZenohOptions()
    if user.acl and user.mode == "router":
        from ..security.acl import FORWARDERS
        if user.tls_name not in FORWARDERS:
            raise ManagerError(
                f"--mode router with --acl and identity {user.tls_name!r}: the nodes accept "
                "what a router forwards only from a forwarder identity, so this session needs "
                f"--tls-name {FORWARDERS[0]} (docs/deployment.md, layout 3)")
    groups = process_groups(compose)
    if compose and mode != "managed":
        raise ManagerError("--compose: the manager composes only the nodes it starts "
                           "(nodes: managed); start composed external nodes yourself with "
                           "`mwomr-hil node estimator+controller ...`")
    if compose and user.secured:
        raise ManagerError("--compose with TLS: each process has one identity, and the access "
                           "control gives the estimator and the controller different keys; run "
                           "them as separate processes")
    if mode == "managed":  # the kernels into numba's cache before the nodes start
        warm_kernels_for(trials)
    done = 0
    interrupted = False
    try:
        with _sigterm_as_interrupt():
            for robot, idxs in _groups(trials):
                done, interrupted = _run_group(exp, trials, robot, idxs, out, user, mode, bar,
                                               progress, results, paths, done, interrupted,
                                               groups)
    finally:
        if user.rt_priority:  # the report and its figures are no real-time work
            set_default_scheduling()
    return [r for r in results if r is not None], paths


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM ends the run like Ctrl-C (trial stopped and recorded, children stopped)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _wait_alive(mgr: "ManagerNode", procs: "NodeProcesses | None",
                timeout_s: float) -> list[str]:
    """Wait for every node's liveliness; give up early when a managed child has exited (a
    node that dies at start-up must not cost the whole ``timeouts.startup_s``)."""
    deadline = time.monotonic() + timeout_s
    while True:
        left = deadline - time.monotonic()
        missing = mgr.wait_alive(NODE_NAMES, max(0.0, min(left, 0.25)))
        if not missing or left <= 0:
            return missing
        if procs is not None and any(n in procs.exited() for n in missing):
            return missing


def _run_group(exp: ExperimentSpec, trials: list[TrialSpec], robot: str, idxs: list[int],
               out: Path, user: ZenohOptions, mode: str, bar: ProgressBar,
               progress: Progress | None, results: list[TrialResult | None],
               paths: list[str | None], done: int, interrupted: bool,
               groups: Sequence[tuple[str, ...]] | None = None) -> tuple[int, bool]:
    """The trials of one robot id, with its node processes; returns (done, interrupted)."""
    groups = list(groups or process_groups())
    from .runner import faulted_result
    startup = max(timeout(trials[i], "startup_s") for i in idxs)
    with contextlib.ExitStack() as stack:
        procs: NodeProcesses | None = None
        if mode == "managed":  # Unix sockets: no port to race for (TLS: TCP ports)
            sockets = None if user.secured else stack.enter_context(unix_socket_dir())
            mesh = loopback_mesh(["manager", *map(process_name, groups)], socket_dir=sockets)
            if user.secured:
                mesh = _secure_mesh(mesh, user)
            mesh = _with_rt_priority(mesh, user.rt_priority)
            tfile = out / "logs" / f"{_safe(robot)}-trials.json"
            tfile.parent.mkdir(parents=True, exist_ok=True)
            tfile.write_text(json.dumps([trial_to_dict(trials[i]) for i in idxs],
                                        default=repr))
            m = mesh["manager"]
            zopts = ZenohOptions(mode=user.mode or "peer", config_file=user.config_file,
                                 listen=(*m.listen, *user.listen),
                                 connect=tuple(user.connect),
                                 multicast_scouting=False, tls_dir=user.tls_dir,
                                 tls_name=user.tls_name, mtls=user.mtls, acl=user.acl,
                                 rt_priority=m.rt_priority)
            procs = stack.enter_context(NodeProcesses(robot, tfile, mesh, out / "logs",
                                                      groups=groups))
        else:
            zopts = dataclasses.replace(user, rt_priority=recorder_rt_priority(user.rt_priority))
        session = stack.enter_context(zopts.open())
        mgr = stack.enter_context(ManagerNode(session, robot))
        missing = _wait_alive(mgr, procs, startup)
        if missing:
            why = f"node(s) {', '.join(missing)} of robot {robot!r} not alive within " \
                  f"timeouts.startup_s = {startup:g} s"
            if procs is not None:
                ex = procs.exited()
                if any(n in ex for n in missing):
                    why = f"node(s) {', '.join(missing)} of robot {robot!r} did not come up"
                why += "".join(f"; {n} exited with status {ex[n]}: {procs.tail(n)}"
                               for n in missing if n in ex)
            else:
                why += " (nodes: external: start them with `mwomr-hil node NAME --config " \
                       f"{exp.source or 'EXP.yaml'}` and the same Zenoh options)"
            return _fault_all(trials, idxs, why, results, progress, done), interrupted
        infos: dict[str, dict[str, Any]] = {}
        if mode == "external":
            infos, problems = check_versions(session, robot, NODE_NAMES, startup)
            if problems:
                why = "incompatible nodes: " + "; ".join(problems)
                return _fault_all(trials, idxs, why, results, progress, done), interrupted
        for i in idxs:
            trial = trials[i]
            path = out / f"{_safe(trial.name)}.mcap"
            t0 = time.perf_counter()
            try:
                if interrupted:
                    raise KeyboardInterrupt
                hosts = (measure_hosts(session, robot, NODE_NAMES, infos=infos)
                         if mode == "external" else None)
                results[i] = run_trial_distributed(mgr, exp, trial, path, procs=procs,
                                                   bar=bar, hosts=hosts)
                paths[i] = str(path)
            except KeyboardInterrupt:
                interrupted = True
                results[i] = faulted_result(trial, "interrupted (Ctrl-C)")
                paths[i] = str(path) if path.exists() else None
            except Exception as exc:  # keep going with the next trial
                results[i] = faulted_result(trial, f"distributed run failed: "
                                                   f"{type(exc).__name__}: {exc}")
            done += 1
            if progress:
                progress(done, len(trials), trial, results[i], time.perf_counter() - t0)  # type: ignore[arg-type]
    return done, interrupted


def _fault_all(trials: list[TrialSpec], idxs: list[int], why: str,
               results: list[TrialResult | None], progress: Progress | None, done: int) -> int:
    """Every trial of ``idxs`` could not run, for ``why``; returns the new ``done`` count."""
    from .runner import faulted_result
    for i in idxs:
        results[i] = faulted_result(trials[i], why)
        done += 1
        if progress:
            progress(done, len(trials), trials[i], results[i], 0.0)  # type: ignore[arg-type]
    return done


def _tls(endpoints: tuple[str, ...]) -> tuple[str, ...]:
    """``tcp/HOST:PORT`` -> ``tls/HOST:PORT``."""
    return tuple("tls/" + e.partition("/")[2] for e in endpoints)


def _secure_mesh(mesh: dict[str, ZenohOptions], user: ZenohOptions
                 ) -> dict[str, ZenohOptions]:
    """The loopback mesh over mutual TLS: ``tls/`` endpoints, each process with its own role's
    identity from ``user.tls_dir`` (the manager keeps the user's own); every identity is
    loaded first, so a missing certificate is named before any process starts."""
    import dataclasses

    from ..security.certs import CertError, load_identity
    out: dict[str, ZenohOptions] = {}
    for name, o in mesh.items():
        role = user.tls_name if name == "manager" else name
        try:
            load_identity(user.tls_dir, role)  # type: ignore[arg-type]
        except CertError as exc:
            raise ManagerError(f"nodes: managed with TLS needs a certificate per node in "
                               f"--tls-dir {user.tls_dir}: {exc}") from exc

        out[name] = dataclasses.replace(o, listen=_tls(o.listen), connect=_tls(o.connect),
                                        tls_dir=user.tls_dir, tls_name=role, mtls=user.mtls,
                                        acl=user.acl)
    return out


def _with_rt_priority(mesh: dict[str, ZenohOptions], rt_priority: int
                      ) -> dict[str, ZenohOptions]:
    """The processes of a managed run at the run's ``--rt-priority`` (0: unchanged): the
    nodes at it, the manager (the recorder) one below (:func:`recorder_rt_priority`)."""
    if not rt_priority:
        return mesh
    return {n: dataclasses.replace(o, rt_priority=recorder_rt_priority(rt_priority)
                                   if n == "manager" else rt_priority)
            for n, o in mesh.items()}


@contextlib.contextmanager
def managed_nodes(exp: ExperimentSpec, robot: str, work_dir: Path,
                  compose: Sequence[str] = (), rt_priority: int = 0
                  ) -> Iterator[tuple[NodeProcesses, ZenohOptions]]:
    """Start the node processes for ``robot`` (tests, benches); yields them and the Zenoh
    options to join their mesh (Unix sockets in a directory removed at the end); with
    ``rt_priority``, the nodes under SCHED_FIFO at that priority and the process opening the
    yielded options one below (:func:`~mwomr_hil.nodes.runtime.recorder_rt_priority`), as
    ``run`` does."""
    groups = process_groups(compose)
    tfile = work_dir / f"{_safe(robot)}-trials.json"
    work_dir.mkdir(parents=True, exist_ok=True)
    tfile.write_text(json.dumps([trial_to_dict(t) for t in exp.trials if t.robot_id == robot],
                                default=repr))
    with unix_socket_dir() as sockets:
        mesh = _with_rt_priority(loopback_mesh(["manager", *map(process_name, groups)],
                                               socket_dir=sockets), rt_priority)
        with NodeProcesses(robot, tfile, mesh, work_dir, groups=groups) as procs:
            yield procs, mesh["manager"]


__all__ = ["ManagerError", "ManagerNode", "NodeProcesses", "ProgressBar", "check_versions",
           "process_groups",
           "managed_nodes", "measure_hosts", "realtime_epoch", "run_experiment_distributed",
           "run_trial_distributed", "NodeError"]
