"""Node runtime (architecture.md sections 1-3, style.md items 2, 7, 10): Zenoh options, liveliness,
health, strict decoding that counts and never crashes, clean exit on SIGINT/SIGTERM, safe close
twice; node processes run as real subprocesses on real sessions."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import signal
import stat
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from mwomr_hil.msgs import keys
from mwomr_hil.msgs.codec import decode, encode, ns_to_time
from mwomr_hil.msgs.types import Log, NodeStatus, TrialControl, WheelCommand
from mwomr_hil.nodes.runtime import (OWNER_FILE, UNIX_PATH_MAX, Node, NodeError, ZenohOptions,
                                     _owner_identity, add_zenoh_arguments, free_tcp_port,
                                     loopback_mesh, sweep_socket_dirs, unix_endpoint,
                                     unix_socket_dir)
from mwomr_hil.nodes.trials import load_trials, trial_digest

from nodes_support import (Procs, Watcher, endpoint, fifo_allowed, isolated, linked_sessions,
                           log_of, robot_id, wait_until, write_experiment)

GARBAGE = [
    b"not json at all",  # not JSON
    b'{"timestamp":{"sec":1,"nsec":2},"seq":0,"u":[1,2,3,4],"bogus":1}',  # unknown field
    b'{"timestamp":{"sec":1,"nsec":2},"seq":0,"u":[1,2,3]}',  # wrong length
]


@contextlib.contextmanager
def watching(robot: str) -> Iterator[tuple[zenoh.Session, Watcher, ZenohOptions]]:
    """A test session listening on a fresh endpoint, its :class:`Watcher`, and the Zenoh
    options for a node to connect to it."""
    ep = endpoint()
    with isolated(listen=ep).open() as s:
        yield s, Watcher(s, robot), isolated(connect=(ep,))


def start_watched(procs: Procs, watcher: Watcher, name: str, cfg: Path,
                  zopts: ZenohOptions) -> subprocess.Popen[bytes]:
    """Start node ``name`` and wait for its liveliness token (or for it to exit)."""
    p = procs.start_node(name, cfg, zopts)
    wait_until(lambda: watcher.is_alive(name) or p.poll() is not None, 30,
               f"{name}'s liveliness token")
    return p


# ------------------------------------------------------------------------------ pure parts
def test_zenoh_options_args_round_trip_and_clear_errors(tmp_path: Path) -> None:
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p)
    ns = p.parse_args(["--mode", "peer", "--connect", "tcp/10.0.0.1:7447", "--connect",
                       "tcp/10.0.0.2:7447", "--listen", "tcp/0.0.0.0:7447",
                       "--no-multicast-scouting"])
    opts = ZenohOptions.from_args(ns)
    assert opts == ZenohOptions(mode="peer", connect=("tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"),
                                listen=("tcp/0.0.0.0:7447",), multicast_scouting=False)
    assert ZenohOptions.from_args(p.parse_args(opts.to_args())) == opts
    assert "tcp/10.0.0.2:7447" in str(opts.to_config())
    with pytest.raises(NodeError, match="choose one of peer, client, router"):
        ZenohOptions(mode="mesh")
    with pytest.raises(NodeError, match="expected <protocol>/<address>"):
        ZenohOptions(connect=("127.0.0.1:7447",))
    with pytest.raises(NodeError, match="no such file"):
        ZenohOptions(config_file=str(tmp_path / "missing.json5"))


def test_rt_priority_option_round_trips_and_is_checked() -> None:
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p)
    opts = ZenohOptions.from_args(p.parse_args(["--rt-priority", "12", "--listen",
                                                "tcp/127.0.0.1:7447"]))
    assert opts.rt_priority == 12
    assert opts.to_args()[-2:] == ["--rt-priority", "12"]  # what a child process is given
    assert ZenohOptions.from_args(p.parse_args(opts.to_args())) == opts
    assert ZenohOptions.from_args(p.parse_args([])).rt_priority == 0  # default: not asked
    assert "--rt-priority" not in ZenohOptions().to_args()
    for bad in (-1, 100, True, "5", 2.0):  # Linux SCHED_FIFO priorities are 1..99
        with pytest.raises(NodeError, match=r"--rt-priority .*: give a SCHED_FIFO priority "
                                            r"from 1 to 99 \(0: the OS's default"):
            ZenohOptions(rt_priority=bad)  # type: ignore[arg-type]


def test_rt_priority_not_permitted_warns_once_and_goes_on(monkeypatch: pytest.MonkeyPatch,
                                                         capsys: pytest.CaptureFixture[str]
                                                         ) -> None:
    """No CAP_SYS_NICE / rtprio limit (EPERM from sched_setscheduler, simulated here; the real
    switch is tested on node processes below): a warning naming the fix, the default
    scheduling kept, asked once per process."""
    import errno

    from mwomr_hil.nodes import runtime
    calls = []

    def refuse(pid: int, policy: int, param: Any) -> None:
        calls.append((pid, policy, param.sched_priority))
        raise PermissionError(errno.EPERM, "Operation not permitted")
    monkeypatch.setattr(runtime, "_RT_RESULT", None)
    monkeypatch.setattr(runtime.os, "sched_setscheduler", refuse)
    before = runtime.scheduling()
    assert runtime.set_realtime_priority(7) == before  # unchanged (this test process's)
    assert runtime.set_realtime_priority(7) == before
    assert calls == [(0, os.SCHED_FIFO, 7)]  # asked once
    err = capsys.readouterr().err
    assert err.count("--rt-priority 7: cannot switch to SCHED_FIFO (Operation not "
                     "permitted); running under the default scheduling") == 1, err
    assert "ulimit -r 7" in err and "CAP_SYS_NICE" in err


def test_node_process_runs_every_thread_at_its_rt_priority(tmp_path: Path,
                                                          procs: Procs) -> None:
    """``--rt-priority 3``: every thread of the node process (the Zenoh runtime's, the node
    thread, the pool numpy started before the session) under SCHED_FIFO 3, read from
    /proc/<pid>/task; where the machine does not allow SCHED_FIFO, the warning and a node
    that runs anyway."""
    from mwomr_hil.nodes.runtime import thread_scheduling
    robot = robot_id()
    cfg = write_experiment(tmp_path / "exp.yaml", robot=robot)
    with watching(robot) as (s, watcher, node_opts):
        opts = dataclasses.replace(node_opts, rt_priority=3)
        p = start_watched(procs, watcher, "controller", cfg, opts)
        wait_until(lambda: watcher.last("controller") is not None, 10, "its status")
        threads = thread_scheduling(p.pid)
        if fifo_allowed():
            assert set(threads) == {"fifo:3"} and threads["fifo:3"] >= 3, threads
            wait_until(lambda: "threads by scheduling" in log_of(p), 10, "its log line")
            assert "--rt-priority 3: threads by scheduling fifo:3 " in log_of(p), log_of(p)
        else:
            assert "fifo:3" not in threads, threads
            wait_until(lambda: "cannot switch to SCHED_FIFO" in log_of(p), 10, "the warning")
        assert procs.stop(p) == 0, log_of(p)


def test_unix_socket_endpoints_and_their_directory() -> None:
    with unix_socket_dir() as d:
        assert os.path.isdir(d) and stat.S_IMODE(os.stat(d).st_mode) == 0o700
        mesh = loopback_mesh(["a", "b", "c"], socket_dir=d)
        assert mesh["c"] == ZenohOptions(mode="peer", listen=(f"unixsock-stream/{d}/c.sock",),
                                         connect=(f"unixsock-stream/{d}/a.sock",
                                                  f"unixsock-stream/{d}/b.sock"),
                                         multicast_scouting=False)
        # the options a node gets on its command line, and the session configuration
        p = argparse.ArgumentParser()
        add_zenoh_arguments(p)
        assert ZenohOptions.from_args(p.parse_args(mesh["c"].to_args())) == mesh["c"]
        assert f"{d}/c.sock" in str(mesh["c"].to_config())
        (Path(d) / "left-over.sock").touch()  # what a killed process leaves
    assert not os.path.exists(d)
    # sun_path holds 107 bytes and the NUL (zenoh refuses 108: "shorter than SUN_LEN")
    long_dir = "/" + "d" * (UNIX_PATH_MAX - len("//x.sock"))
    assert len(unix_endpoint(long_dir, "x").partition("/")[2]) == UNIX_PATH_MAX
    with pytest.raises(NodeError, match="longer than the 107 a socket address holds"):
        unix_endpoint(long_dir, "xy")


def test_socket_dirs_of_dead_owners_are_swept_and_no_others(tmp_path: Path) -> None:
    # a manager killed with SIGKILL leaves its directory: the next one removes it, but never a
    # directory whose owner runs, has no owner file, or belongs to another host / boot
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # its PID names no process now (reuse within this test is not expected)
    host, _, boot, ns = _owner_identity()

    def owner(pid: int, h: str = host, b: str = boot, n: str = ns) -> str:
        return f"{h} {pid} {b} {n}\n"
    dirs = {}
    for name, text in [("dead", owner(dead.pid)), ("alive", owner(os.getpid())),
                       ("other-host", owner(dead.pid, h="elsewhere")),
                       ("other-boot", owner(dead.pid, b="x")),
                       ("other-pid-namespace", owner(dead.pid, n="pid:[1]")),
                       ("old-format", f"{host} {dead.pid} {boot}\n"),
                       ("no-owner", None), ("garbled", "not an owner line\n")]:
        d = tmp_path / f"mwomr-zenoh-{name}"
        d.mkdir()
        (d / "twin.sock").touch()
        if text is not None:
            (d / OWNER_FILE).write_text(text)
        dirs[name] = d
    (tmp_path / "mwomr-zenoh-file").write_text("a file, not a directory")
    assert sweep_socket_dirs(str(tmp_path)) == [str(dirs["dead"])]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [f"mwomr-zenoh-{n}" for n in dirs if n != "dead"] + ["mwomr-zenoh-file"])
    # unix_socket_dir writes its own owner file, which names this process
    with unix_socket_dir() as d:
        assert (Path(d) / OWNER_FILE).read_text() == owner(os.getpid())
        assert d not in sweep_socket_dirs(os.path.dirname(d)) and os.path.isdir(d)


def test_free_tcp_port_is_below_the_kernels_ephemeral_range() -> None:
    # ports the kernel hands out (bind(0), outgoing connections) cannot take it meanwhile
    lo = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    ports = {free_tcp_port() for _ in range(20)}
    assert all(max(1024, lo - 12000) <= p < lo for p in ports), (lo, ports)
    assert len(ports) > 1  # random, not one port for everyone


class _Echo(Node):
    NAME = "echo"
    SUBSCRIBES = {keys.CMD: "on_cmd"}
    PUBLISHES = (keys.APPLIED,)

    def __init__(self, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.got: list[WheelCommand] = []

    def on_cmd(self, msg: WheelCommand, arrival_ns: int) -> None:
        self.got.append(msg)


@contextlib.contextmanager
def _cmd_node(cls: type[_Echo]) -> Iterator[tuple[Any, Watcher, Any]]:
    """A node of ``cls`` alive on one of two linked sessions; on the other a watcher and a
    publisher on the node's input key (``cmd``)."""
    robot = robot_id()
    with linked_sessions() as (s1, s2):
        watcher = Watcher(s2, robot)
        node = cls(s1, robot)
        with node:
            wait_until(lambda: watcher.is_alive(cls.NAME), 10, f"the {cls.NAME} node's token")
            yield node, watcher, s2.declare_publisher(keys.Keys(robot).key(keys.CMD))


def test_node_counts_malformed_payloads_logs_once_per_kind_and_closes_twice() -> None:
    with _cmd_node(_Echo) as (node, watcher, pub):
        good = WheelCommand(timestamp=ns_to_time(5), seq=0, u=[1.0, 2.0, 3.0, 4.0])
        for payload in [*GARBAGE, encode(good), *GARBAGE]:  # every kind twice
            pub.put(payload)
        wait_until(lambda: (node.spin_once(0.01) or True) and len(node.got) == 1
                   and sum(node.decode_errors.values()) == 6, 10, "all payloads handled")
        while node.spin_once(0.05):  # the queued warnings
            pass
        assert node.got == [good]
        assert node.msgs_in[keys.CMD] == 1
        assert node.decode_errors[keys.CMD] == 6  # 3 kinds x 2, each dropped and counted
        node.publish_status()
        wait_until(lambda: (st := watcher.last("echo")) is not None
                   and st.decode_errors.get(keys.CMD) == 6, 10, "status with the counts")
        wait_until(lambda: len([m for m in watcher.logs if "malformed" in m.message]) >= 3,
                   10, "the warnings")
        warnings = [m for m in watcher.logs if "malformed" in m.message]
        assert len(warnings) == 3  # once per kind, not per payload
        assert all(m.level == 3 and m.name == "echo" and m.file for m in warnings)
        node.close()
        node.close()  # safe twice
        wait_until(lambda: not watcher.is_alive("echo"), 10, "the token to go away")


# ------------------------------------------------------------------------- node processes
@pytest.mark.parametrize("name, sig", [("twin", signal.SIGINT), ("estimator", signal.SIGINT),
                                       ("controller", signal.SIGINT), ("twin", signal.SIGTERM)])
def test_node_process_exits_0_on_signal(tmp_path: Path, procs: Procs, name: str,
                                        sig: int) -> None:
    robot = robot_id()
    cfg = write_experiment(tmp_path / "exp.yaml", robot=robot)
    with watching(robot) as (s, watcher, node_opts):
        p = start_watched(procs, watcher, name, cfg, node_opts)
        assert p.poll() is None, log_of(p)
        wait_until(lambda: watcher.last(name) is not None, 10, f"{name}'s status")
        st = watcher.last(name)
        assert st is not None and st.pid == p.pid and st.state == "idle"
        assert procs.stop(p, sig) == 0, log_of(p)
        wait_until(lambda: not watcher.is_alive(name), 10, "the token to go away")


def _send(session: zenoh.Session, robot: str, command: str, trial: str, digest: str,
          seq: int) -> None:
    session.put(keys.Keys(robot).key(keys.TRIAL_CONTROL), encode(TrialControl(
        timestamp=ns_to_time(1), seq=seq, command=command, trial=trial,  # type: ignore[arg-type]
        epoch_ns=1_000_000_000, digest=digest)))


def test_malformed_payload_on_input_key_is_counted_not_fatal(tmp_path: Path,
                                                             procs: Procs) -> None:
    robot = robot_id()
    cfg = write_experiment(tmp_path / "exp.yaml", robot=robot)
    _, trials, _ = load_trials(cfg)
    trial = next(iter(trials.values()))
    with watching(robot) as (s, watcher, node_opts):
        # stand-ins for the controller's peers, so that it can become ready
        tokens = [s.liveliness().declare_token(keys.Keys(robot).key(keys.alive(n)))
                  for n in ("twin", "estimator")]
        p = start_watched(procs, watcher, "controller", cfg, node_opts)
        k = keys.Keys(robot)
        for payload in GARBAGE:
            s.put(k.key(keys.ESTIMATE), payload)
            s.put(k.key(keys.TRIAL_CONTROL), payload)
        wait_until(lambda: (st := watcher.last("controller")) is not None
                   and st.decode_errors == {keys.ESTIMATE: 3, keys.TRIAL_CONTROL: 3}, 20,
                   "the decode errors in the controller's status")
        assert p.poll() is None, log_of(p)
        # still working: it takes a trial
        _send(s, robot, "prepare", trial.name, trial_digest(trial), 0)
        wait_until(lambda: (st := watcher.last("controller")) is not None
                   and st.state in ("ready", "faulted"), 20, "the controller to get ready")
        st = watcher.last("controller")
        assert st is not None and st.state == "ready", st
        del tokens
        assert procs.stop(p) == 0, log_of(p)


def test_node_refuses_a_trial_whose_config_differs(tmp_path: Path, procs: Procs) -> None:
    """... and takes a repeated 'prepare' of the trial it holds (the manager repeats it every
    0.5 s until all nodes are ready, manager.PREPARE_REPEAT_S) for a repeat: no new
    'preparing', the fault and its reason stay, until 'stop' (which the manager sends before
    its first 'prepare'). Messages are handled in order on the node thread, so the status
    after 'stop' is seen only after the repeat was handled."""
    robot = robot_id()
    cfg = write_experiment(tmp_path / "exp.yaml", robot=robot)
    _, trials, _ = load_trials(cfg)
    trial = next(iter(trials.values()))
    with watching(robot) as (s, watcher, node_opts):
        p = start_watched(procs, watcher, "estimator", cfg, node_opts)
        _send(s, robot, "prepare", trial.name, "0" * 64, 0)
        wait_until(lambda: (st := watcher.last("estimator")) is not None
                   and st.state == "faulted", 20, "the refusal")
        assert "differs from the manager's" in watcher.last("estimator").reason  # type: ignore
        n0 = len(watcher.status)
        _send(s, robot, "prepare", trial.name, trial_digest(trial), 1)  # a repeat
        _send(s, robot, "stop", trial.name, "", 2)
        wait_until(lambda: (st := watcher.last("estimator")) is not None
                   and st.state == "idle", 20, "idle after stop")
        with watcher._lock:
            between = [x for x in watcher.status[n0:] if x.node == "estimator"]
        assert not {"preparing", "ready"} & {x.state for x in between}, between
        assert all("differs from the manager's" in x.reason for x in between
                   if x.state == "faulted")
        _send(s, robot, "prepare", "no-such-trial", "", 3)
        wait_until(lambda: (st := watcher.last("estimator")) is not None
                   and st.state == "faulted", 20, "the unknown-trial refusal")
        reason = watcher.last("estimator").reason  # type: ignore[union-attr]
        assert "'no-such-trial' is not one this node serves" in reason and "csmc" in reason
        assert procs.stop(p) == 0, log_of(p)


def test_node_cli_bad_config_exits_2_with_a_message(tmp_path: Path) -> None:
    out = subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "node", "twin", "--config",
                          str(tmp_path / "missing.yaml")], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 2
    assert "missing.yaml" in out.stderr and "cannot read" in out.stderr
    cfg = write_experiment(tmp_path / "exp.yaml", robot="r1")
    out = subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "node", "twin", "--config",
                          str(cfg), "--trial", "nope"], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 2 and "--trial 'nope'" in out.stderr and "csmc" in out.stderr


def test_manager_begin_trial_forgets_a_queued_status_of_before(tmp_path: Path) -> None:
    """A node left faulted on trial X by a dead manager publishes 'faulted X' every second;
    one such status queued in the new manager's inbox before trial X starts must not end it
    (its reset 'stop' is on the way): ManagerNode.begin_trial handles the queue, then forgets."""
    import time

    from mwomr_hil.experiment.manager import ManagerNode
    robot = robot_id()
    with linked_sessions() as (s1, s2), ManagerNode(s1, robot) as mgr:
        stale = NodeStatus(timestamp=ns_to_time(1), seq=7, node="twin", state="faulted",
                           trial="X", reason="an old fault", msgs_in={}, msgs_out={},
                           decode_errors={}, deadline_misses=0)
        key = keys.Keys(robot).key(keys.status("twin"))
        deadline = time.monotonic() + 10  # a liveness bound (subscription matching)
        while mgr._inbox.empty() and time.monotonic() < deadline:
            s2.put(key, encode(stale))
            time.sleep(0.05)
        assert not mgr._inbox.empty()  # queued, not handled yet
        mgr.begin_trial()
        assert mgr.statuses == {} and mgr.lost == [] and mgr._inbox.empty()


def test_default_scheduling_returns_every_thread(tmp_path: Path) -> None:
    """set_default_scheduling (the manager after its trials) puts back every thread of the
    process, not only the calling one: a thread started under SCHED_FIFO and numpy's pool."""
    if not fifo_allowed():
        pytest.skip("this machine does not allow SCHED_FIFO (the warning path is tested above)")
    code = ("import threading, numpy\n"
            "from mwomr_hil.nodes import runtime as r\n"
            "assert r.set_realtime_priority(2) == 'fifo:2'\n"
            "ev = threading.Event(); t = threading.Thread(target=ev.wait); t.start()\n"
            "a = dict(r.thread_scheduling())\n"
            "r.set_default_scheduling()\n"
            "b = dict(r.thread_scheduling())\n"
            "ev.set(); t.join(); print(a, b)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    a, b = out.stdout.strip().split("} {")
    assert "fifo:2" in a and "other" not in a, out.stdout
    assert "fifo" not in b and "other" in b, out.stdout


def test_manager_counts_a_fault_without_an_earlier_state_only_after_the_grace() -> None:
    """After begin_trial, a node's 'faulted' with no other state of it before may be stale:
    sent before the node took the trial's reset 'stop' (it answers that with 'idle'). It
    counts only ManagerNode.STALE_FAULT_S (1.5 s) after the start of the trial; a fault that
    follows another state of the node (it prepared, then faulted) counts at once."""
    from mwomr_hil.experiment.manager import ManagerNode

    def status(node: str, state: str, reason: str = "") -> NodeStatus:
        return NodeStatus(timestamp=ns_to_time(1), seq=0, node=node,
                          state=state,  # type: ignore[arg-type]
                          trial="X", reason=reason, msgs_in={}, msgs_out={},
                          decode_errors={}, deadline_misses=0)
    with isolated().open() as s, ManagerNode(s, robot_id()) as mgr:
        mgr.begin_trial()
        t0 = mgr._began
        mgr.on_status(status("twin", "faulted", "old"), 0)  # in flight from before the reset
        assert mgr.fault_of("twin", "X", now=t0 + 0.1) is None
        assert mgr.fault_of("twin", "X", now=t0 + 1.6) == "old"  # no answer: it stands
        mgr.on_status(status("twin", "idle"), 0)  # the node took the reset
        mgr.on_status(status("twin", "faulted", "new"), 0)  # a fault of this trial
        assert mgr.fault_of("twin", "X", now=t0 + 0.1) == "new"
        assert mgr.fault_of("twin", "Y", now=t0 + 9) is None  # another trial's name
        mgr.begin_trial()  # the next trial forgets both
        assert mgr.fault_of("twin", "X", now=mgr._began + 9) is None


@pytest.mark.parametrize("direct", [False, True])
def test_handler_wall_time_is_counted_per_key_and_published(direct: bool) -> None:
    """Node.handler_ns: the wall time in each key's handler, queued (node thread) or direct
    (Zenoh's thread), published as ``handler_ns.<key>`` status counters (bench_lockstep
    prints them per step). A handler that sleeps 5 ms per message, 3 messages: at least
    15 ms counted (a lower bound: a sleep never returns early; no upper bound is asserted)."""
    import time

    class _Slow(_Echo):
        NAME = "slow"
        DIRECT = frozenset({keys.CMD}) if direct else frozenset()

        def on_cmd(self, msg: WheelCommand, arrival_ns: int) -> None:
            time.sleep(0.005)
            super().on_cmd(msg, arrival_ns)

    with _cmd_node(_Slow) as (node, watcher, pub):
        for i in range(3):
            pub.put(encode(WheelCommand(timestamp=ns_to_time(i + 1), seq=i,
                                        u=[0.0, 0.0, 0.0, 0.0])))
        wait_until(lambda: (node.spin_once(0.01) or True) and len(node.got) == 3, 10,
                   "three commands handled")
        assert node.msgs_in[keys.CMD] == 3
        assert node.handler_ns[keys.CMD] >= 3 * 5_000_000
        node.publish_status()
        wait_until(lambda: (st := watcher.last("slow")) is not None
                   and st.counters.get(f"handler_ns.{keys.CMD}", 0) >= 15_000_000, 10,
                   "the status with the handler time")
