"""Helpers for the node, recorder and end-to-end tests: small experiment files, node
subprocesses that are always killed (the ``procs`` fixture of conftest.py), isolated Zenoh
options and sessions (peer mode, explicit loopback endpoints on free ports, no multicast
scouting, a distinct robot id per test)."""

from __future__ import annotations

import contextlib
import itertools
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import zenoh

from mwomr_hil.msgs import keys
from mwomr_hil.msgs.codec import decode
from mwomr_hil.msgs.types import Log, NodeStatus
from mwomr_hil.nodes.runtime import ZenohOptions, free_tcp_port

_counter = itertools.count()

SMALL_YAML = """\
name: {name}
robot: {{params: paper}}
trajectory: {{type: lemniscate, size_m: 1.0, period_s: 40, heading: {{amplitude: 0.3}},
             start_offset: [0.01, -0.01, 0.0]}}
controllers: {controllers}
control_rate_hz: 100
physics_rate_hz: 1000
duration_s: {duration}
mode: {mode}
feedback: {feedback}
plant:
  type: twin
  disturbances: [{{type: sinusoid, amplitude: 0.02, frequency_hz: 0.5}}]
  u_max: 7
  initial_omega: [0.29842, 10.1735, -0.29842, 10.7704]
timeouts: {{lockstep_s: {lockstep_s}, deadman_s: {deadman_s}, startup_s: {startup_s}}}
robot_id: {robot}
"""


def robot_id(prefix: str = "t") -> str:
    """A robot id no other test uses (keys never cross between tests)."""
    return f"{prefix}{os.getpid()}x{next(_counter)}{uuid.uuid4().hex[:6]}"


def write_experiment(path: Path, *, robot: str, controllers: str = "[csmc]",
                     duration: float = 2.0, mode: str = "lockstep", feedback: str = "estimate",
                     lockstep_s: float = 2.0, deadman_s: float = 0.1, startup_s: float = 20.0,
                     name: str = "nodes-test") -> Path:
    path.write_text(SMALL_YAML.format(name=name, controllers=controllers, duration=duration,
                                      mode=mode, feedback=feedback, lockstep_s=lockstep_s,
                                      deadman_s=deadman_s, startup_s=startup_s, robot=robot))
    return path


def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_tcp_port()}"


def isolated(listen: str | None = None, connect: tuple[str, ...] = ()) -> ZenohOptions:
    return ZenohOptions(mode="peer", listen=(listen,) if listen else (), connect=connect,
                        multicast_scouting=False)


@contextlib.contextmanager
def linked_sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """Two sessions of this process on a fresh endpoint: (the listening one, the one connected
    to it); both closed at the end."""
    ep = endpoint()
    with isolated(listen=ep).open() as s1, isolated(connect=(ep,)).open() as s2:
        yield s1, s2


def node_cmd(name: str, config: Path, zopts: ZenohOptions, *extra: str) -> list[str]:
    return [sys.executable, "-m", "mwomr_hil.cli", "node", name, "--config", str(config),
            *zopts.to_args(), *extra]


class Procs:
    """Subprocesses started by a test; :meth:`kill_all` (always called by the fixture) leaves
    none behind."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.procs: list[subprocess.Popen[bytes]] = []

    def start(self, cmd: list[str], name: str) -> subprocess.Popen[bytes]:
        log = open(self.log_dir / f"{name}-{len(self.procs)}.log", "wb")
        p = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             env=dict(os.environ, PYTHONUNBUFFERED="1"))
        log.close()
        p.log_path = log.name  # type: ignore[attr-defined]
        self.procs.append(p)
        return p

    def start_node(self, name: str, config: Path, zopts: ZenohOptions,
                   *extra: str) -> subprocess.Popen[bytes]:
        """``mwomr-hil node NAME --config CONFIG`` with the Zenoh options ``zopts``."""
        return self.start(node_cmd(name, config, zopts, *extra), name)

    def start_nodes(self, names: Iterable[str], config: Path,
                    zopts: ZenohOptions) -> dict[str, subprocess.Popen[bytes]]:
        return {n: self.start_node(n, config, zopts) for n in names}

    def stop(self, p: subprocess.Popen[bytes], sig: int = signal.SIGINT,
             timeout_s: float = 30) -> int:
        """Send ``sig`` and wait for the exit status (a liveness bound, not a timing one)."""
        p.send_signal(sig)
        return p.wait(timeout=timeout_s)

    def kill_all(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    p.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=10)


def log_of(p: subprocess.Popen[bytes]) -> str:
    return Path(p.log_path).read_text(errors="replace")  # type: ignore[attr-defined]


def fifo_allowed() -> bool:
    """Whether this machine lets a process switch to SCHED_FIFO (tried in a child, so this
    test process keeps its scheduling): the ``--rt-priority`` tests check the real switch
    where it is allowed and the warning where it is not."""
    r = subprocess.run([sys.executable, "-c", "import os; os.sched_setscheduler(0, "
                        "os.SCHED_FIFO, os.sched_param(1))"], capture_output=True)
    return r.returncode == 0


def wait_until(cond: Callable[[], bool], timeout_s: float, what: str,
               step_s: float = 0.02) -> None:
    """Poll ``cond`` (a liveness wait, not a timing assertion: fails only on a hang)."""
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(step_s)


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # a zombie is dead for our purposes
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


@contextlib.contextmanager
def sigint_on_exit(p: subprocess.Popen[bytes]) -> Iterator[None]:
    try:
        yield
    finally:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)


class Watcher:
    """A test-side session collecting every status and log message of one robot, and which
    nodes are alive (their liveliness tokens); subclasses add their keys to ``_subs``."""

    def __init__(self, session: zenoh.Session, robot: str) -> None:
        self.k = keys.Keys(robot)
        self.status: list[NodeStatus] = []
        self.logs: list[Log] = []
        self.alive: set[str] = set()
        self._lock = threading.Lock()
        self._subs = [
            session.declare_subscriber(self.k.key("status/*"), self._on_status),
            session.declare_subscriber(self.k.key(keys.LOG), self._on_log),
            session.liveliness().declare_subscriber(self.k.alive_all, self._on_alive,
                                                    history=True),
        ]

    def _on_status(self, s: zenoh.Sample) -> None:
        with self._lock:
            self.status.append(decode(NodeStatus, s.payload.to_bytes()))

    def _on_log(self, s: zenoh.Sample) -> None:
        with self._lock:
            self.logs.append(decode(Log, s.payload.to_bytes()))

    def _on_alive(self, s: zenoh.Sample) -> None:
        name = str(s.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            (self.alive.add if s.kind == zenoh.SampleKind.PUT else self.alive.discard)(name)

    def last(self, node: str | None = None) -> NodeStatus | None:
        """The latest status of ``node`` (None: of any node)."""
        with self._lock:
            mine = [s for s in self.status if node is None or s.node == node]
        return mine[-1] if mine else None

    def state(self, node: str | None = None) -> str:
        st = self.last(node)
        return st.state if st is not None else ""

    def is_alive(self, node: str) -> bool:
        with self._lock:
            return node in self.alive
