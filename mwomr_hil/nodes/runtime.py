"""What every process shares: Zenoh options, one session, a liveliness token, health, strict
decoding, a single-threaded dispatch loop and a clean shutdown (architecture.md sections 1-3).

A node is a subclass of :class:`Node` whose class header lists its wiring (style.md item 2)::

    class ControllerNode(TrialNode):
        NAME = "controller"
        SUBSCRIBES = {keys.ESTIMATE: "on_estimate"}        # key suffix -> handler method
        PUBLISHES = (keys.CMD, keys.REF, keys.DIAG)

Every node also publishes ``status/<name>`` (:class:`~mwomr_hil.msgs.types.NodeStatus`, every
``health_period_s`` and at each state change) and ``log`` (foxglove.Log), and holds the liveliness
token ``mwomr/<robot>/alive/<name>`` while it runs.

Threading: Zenoh calls the subscriber callbacks in its network threads; a callback decodes
(strictly: a payload that does not match the key's type is dropped, counted per key in
``decode_errors`` and logged once per kind) and then either queues the message for the node's
thread (:meth:`Node.spin_once`) or, for the keys in ``DIRECT`` (a node's hot path: the twin's
command, the estimator's sensors, the controller's state), runs the handler at once in the
callback. Either way handlers run one at a time, under the node's dispatch lock, so node code
needs no locks of its own. Direct dispatch saves a thread handoff per message and leaves one
Python thread busy per node, so the node thread and the Zenoh thread do not compete for the
GIL (measured in docs/performance.md).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import queue
import signal
import stat
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from types import FrameType
from typing import Any, ClassVar

import msgspec
import zenoh

from ..msgs import keys
from ..msgs.codec import DecodeError, decoder, encode, ns_to_time, schema_name
from ..msgs.keys import Keys
from ..msgs.types import Log, NodeStatus

LOG_DEBUG, LOG_INFO, LOG_WARNING, LOG_ERROR, LOG_FATAL = 1, 2, 3, 4, 5
_PY_LEVEL = {LOG_DEBUG: logging.DEBUG, LOG_INFO: logging.INFO, LOG_WARNING: logging.WARNING,
             LOG_ERROR: logging.ERROR, LOG_FATAL: logging.CRITICAL}
_MODES = ("peer", "client", "router")


class NodeError(RuntimeError):
    """A node cannot start or run (bad Zenoh options, config, ...); the message says how to fix."""


# ------------------------------------------------------------------------------ Zenoh options
@dataclass(frozen=True)
class ZenohOptions:
    """The Zenoh options every process takes (``--connect``, ``--listen``, ``--mode``,
    ``--zenoh-config``, ``--no-multicast-scouting``, and the security options ``--tls-dir``,
    ``--tls-name``, ``--no-mtls``, ``--acl``), shared by the nodes and ``run``; the session
    configuration is built by :func:`mwomr_hil.security.zenoh_config.build_config`.

    Explicit endpoints (``tcp/127.0.0.1:7447``) are what works across hosts: lab networks often
    block multicast scouting (architecture.md section 9).
    """

    mode: str | None = None  # peer (default), client or router
    connect: tuple[str, ...] = ()  # endpoints to connect to, e.g. "tcp/192.168.1.10:7447"
    listen: tuple[str, ...] = ()  # endpoints to listen on
    config_file: str | None = None  # a Zenoh JSON5 config file; the options above override it
    multicast_scouting: bool | None = None  # None: Zenoh's default (on)
    tls_dir: str | None = None  # directory with <tls_name>.crt/.key and ca.crt (mwomr-hil certs)
    tls_name: str | None = None  # TLS identity (certificate CN), e.g. "controller"
    mtls: bool = True  # with TLS: mutual authentication (client certificates)
    acl: bool = False  # enforce mwomr_hil.security.acl's policy (needs the TLS identity)
    #: SCHED_FIFO priority (1-99) of the process that opens the session and of every thread
    #: it starts from then on, Zenoh's included (:func:`set_realtime_priority`); 0: the OS's
    #: default scheduling. Not a Zenoh option, but one every process takes and hands on
    rt_priority: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.rt_priority, bool) or not isinstance(self.rt_priority, int) \
                or not 0 <= self.rt_priority <= RT_PRIORITY_MAX:
            raise NodeError(f"--rt-priority {self.rt_priority!r}: give a SCHED_FIFO priority "
                            f"from 1 to {RT_PRIORITY_MAX} (0: the OS's default scheduling), "
                            "e.g. --rt-priority 10")
        if (self.tls_dir is None) != (self.tls_name is None):
            raise NodeError("--tls-dir and --tls-name go together: give both (e.g. --tls-dir "
                            "/etc/mwomr-hil/tls --tls-name controller)")
        if self.acl and self.tls_name is None:
            raise NodeError("--acl matches peers by their certificate's name, so it needs a TLS "
                            "identity: add --tls-dir DIR --tls-name ROLE")
        if self.mode is not None and self.mode not in _MODES:
            raise NodeError(f"zenoh mode {self.mode!r}: choose one of {', '.join(_MODES)}")
        for ep in (*self.connect, *self.listen):
            if "/" not in ep:
                raise NodeError(f"zenoh endpoint {ep!r}: expected <protocol>/<address>, e.g. "
                                "tcp/127.0.0.1:7447")
        if self.config_file is not None and not os.path.isfile(self.config_file):
            raise NodeError(f"--zenoh-config {self.config_file!r}: no such file")

    @property
    def secured(self) -> bool:
        """A TLS identity is configured."""
        return self.tls_name is not None

    def with_identity(self, name: str) -> "ZenohOptions":
        """The same options with the TLS identity ``name`` from the same directory (the
        manager gives each node it starts its own role)."""
        import dataclasses
        return dataclasses.replace(self, tls_name=name) if self.secured else self

    def to_config(self) -> zenoh.Config:
        from ..security.certs import CertError, load_identity
        from ..security.zenoh_config import ZenohConfigError, build_config
        try:
            ident = (load_identity(self.tls_dir, self.tls_name)
                     if self.tls_dir is not None and self.tls_name is not None else None)
            return build_config(self.mode, self.connect, self.listen, self.config_file,
                                tls=ident, mtls=self.mtls, acl=True if self.acl else None,
                                multicast_scouting=self.multicast_scouting,
                                default_multicast=True)
        except (CertError, ZenohConfigError) as exc:
            raise NodeError(str(exc)) from exc
        except zenoh.ZError as exc:
            raise NodeError(f"invalid Zenoh configuration ({self}): {exc}") from exc

    def to_args(self) -> list[str]:
        """The same options as command-line arguments (for starting a child process)."""
        out: list[str] = []
        if self.mode:
            out += ["--mode", self.mode]
        for ep in self.connect:
            out += ["--connect", ep]
        for ep in self.listen:
            out += ["--listen", ep]
        if self.config_file:
            out += ["--zenoh-config", self.config_file]
        if self.multicast_scouting is False:
            out.append("--no-multicast-scouting")
        if self.tls_dir is not None and self.tls_name is not None:
            out += ["--tls-dir", self.tls_dir, "--tls-name", self.tls_name]
            if not self.mtls:
                out.append("--no-mtls")
        if self.acl:
            out.append("--acl")
        if self.rt_priority:
            out += ["--rt-priority", str(self.rt_priority)]
        return out

    @classmethod
    def from_args(cls, ns: argparse.Namespace) -> "ZenohOptions":
        ms = False if getattr(ns, "no_multicast_scouting", False) else None
        return cls(mode=getattr(ns, "mode", None), connect=tuple(getattr(ns, "connect", ()) or ()),
                   listen=tuple(getattr(ns, "listen", ()) or ()),
                   config_file=getattr(ns, "zenoh_config", None), multicast_scouting=ms,
                   tls_dir=getattr(ns, "tls_dir", None), tls_name=getattr(ns, "tls_name", None),
                   mtls=not getattr(ns, "no_mtls", False), acl=bool(getattr(ns, "acl", False)),
                   rt_priority=getattr(ns, "rt_priority", 0) or 0)

    def open(self) -> zenoh.Session:
        """Open a session (close it: use ``with opts.open() as session:``). With
        ``rt_priority``, the calling thread goes to SCHED_FIFO first, so that the threads
        Zenoh starts for the session (and every thread started later) inherit it."""
        if self.rt_priority:
            set_realtime_priority(self.rt_priority)
        try:
            return zenoh.open(self.to_config())
        except zenoh.ZError as exc:
            raise NodeError(f"cannot open a Zenoh session with {self.to_args() or 'defaults'}: "
                            f"{exc} (is the endpoint free / reachable?)") from exc


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the shared Zenoh options to a sub-command's parser."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--connect", action="append", metavar="ENDPOINT", default=[],
                   help="endpoint to connect to, e.g. tcp/192.168.1.10:7447 (repeatable)")
    g.add_argument("--listen", action="append", metavar="ENDPOINT", default=[],
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    g.add_argument("--mode", choices=_MODES, default=None, help="Zenoh mode (default peer)")
    g.add_argument("--zenoh-config", metavar="FILE", default=None,
                   help="Zenoh JSON5 configuration file (the options above override it)")
    g.add_argument("--no-multicast-scouting", action="store_true",
                   help="disable multicast discovery (use explicit --connect/--listen)")
    from ..security.zenoh_config import add_security_arguments
    add_security_arguments(parser)
    g = parser.add_argument_group("scheduling")
    g.add_argument("--rt-priority", type=int, default=0, metavar="N",
                   help="run this process's threads (Zenoh's too) under SCHED_FIFO at priority "
                        f"N (1-{RT_PRIORITY_MAX}; needs CAP_SYS_NICE or an rtprio limit, "
                        "docs/deployment.md); processes this one starts get it too; default 0: "
                        "the OS's normal scheduling")


#: the highest SCHED_FIFO priority on Linux
RT_PRIORITY_MAX = 99
#: what :func:`set_realtime_priority` did in this process: (priority asked, the result)
_RT_RESULT: tuple[int, str] | None = None


def recorder_rt_priority(priority: int) -> int:
    """The manager's (the recorder's) priority in a run at ``--rt-priority priority``: one
    below the nodes', so that logging yields to the control loop (0 stays 0, 1 stays 1)."""
    return max(1, priority - 1) if priority else 0


def set_realtime_priority(priority: int) -> str:
    """Put this process's threads under SCHED_FIFO at ``priority``: the calling one and those
    already running (e.g. OpenBLAS's pool, started at numpy's import); threads started
    afterwards inherit the policy from their creator (Linux), which is why
    :meth:`ZenohOptions.open` calls this before the session starts Zenoh's threads. Returns
    what the calling thread runs at (:func:`scheduling`).

    Not permitted (no CAP_SYS_NICE, ``ulimit -r`` below ``priority``) or not supported: one
    warning on stderr naming the fix, and the process goes on under the default scheduling: a
    node that cannot get its priority still runs its trial (the deadline misses it then
    reports say so). Asked again for the same priority, it does nothing."""
    global _RT_RESULT
    if _RT_RESULT is not None and _RT_RESULT[0] == priority:
        return _RT_RESULT[1]
    try:
        _set_every_thread(os.SCHED_FIFO, priority)
    except (OSError, AttributeError) as exc:  # AttributeError: no sched_* (not Linux)
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        print(f"mwomr-hil: --rt-priority {priority}: cannot switch to SCHED_FIFO ({why}); "
              "running under the default scheduling. Allow it with CAP_SYS_NICE or an rtprio "
              f"limit of at least {priority} (`ulimit -r {priority}`, /etc/security/limits.conf; "
              "docs/deployment.md)", file=sys.stderr, flush=True)
    _RT_RESULT = (priority, scheduling())
    return _RT_RESULT[1]


def set_default_scheduling() -> None:
    """Every thread of this process back to the OS's default scheduling (SCHED_OTHER): what
    the manager does once its trials are over, so that the report and its figures (numpy's
    pool, Zenoh's threads that outlive the session) do not run at real-time priority.
    No-op where that is not supported."""
    global _RT_RESULT
    with contextlib.suppress(OSError, AttributeError):
        _set_every_thread(os.SCHED_OTHER, 0)
        _RT_RESULT = None


def _set_every_thread(policy: int, priority: int) -> None:
    """``policy`` at ``priority`` for the calling thread (raises OSError if refused), then
    for every other thread of this process (one that ended meanwhile is skipped)."""
    param = os.sched_param(priority)
    os.sched_setscheduler(0, policy, param)
    with contextlib.suppress(OSError):
        for tid in os.listdir("/proc/self/task"):
            with contextlib.suppress(OSError):
                os.sched_setscheduler(int(tid), policy, param)


def scheduling(tid: int = 0) -> str:
    """The scheduling of a thread (0: the calling one): ``fifo:N``, ``rr:N`` or ``other``."""
    try:
        pol = os.sched_getscheduler(tid)
        prio = os.sched_getparam(tid).sched_priority
    except (OSError, AttributeError):
        return "unknown"
    names = {getattr(os, "SCHED_FIFO", -1): "fifo", getattr(os, "SCHED_RR", -2): "rr"}
    return f"{names[pol]}:{prio}" if pol in names else "other"


def thread_scheduling(pid: int | None = None) -> Counter[str]:
    """How many threads of a process (default this one) run under each scheduling (Linux
    ``/proc/<pid>/task``): e.g. ``{"fifo:10": 23}``; empty where there is no /proc."""
    out: Counter[str] = Counter()
    task = f"/proc/{pid or os.getpid()}/task"
    try:
        tids = os.listdir(task)
    except OSError:
        return out
    for tid in tids:
        got = scheduling(int(tid))
        # a thread that ended meanwhile (Zenoh's idle workers come and go) is skipped, also
        # when its id already went to a thread of another process (pid_max may be 32768)
        if got != "unknown" and os.path.exists(f"{task}/{tid}"):
            out[got] += 1
    return out


def _gilstate_ensure() -> Callable[[], int] | None:
    try:
        import ctypes
        fn = ctypes.pythonapi.PyGILState_Ensure
    except (ImportError, AttributeError):  # not CPython
        return None
    fn.restype = ctypes.c_int
    return fn  # type: ignore[no-any-return]


_GILSTATE_ENSURE = _gilstate_ensure()
_PINNED: set[int] = set()


def pin_thread_state() -> None:
    """Keep a Python thread state for the calling thread (a Zenoh network thread running a
    callback) instead of one created and destroyed per call.

    zenoh-python runs an ``indirect=False`` callback with ``Python::with_gil`` from a Rust
    thread that Python does not know, so every call allocates a thread state and frees it
    again. One extra ``PyGILState_Ensure`` (public C API), never released, keeps that thread
    state alive: later calls only take the GIL. Measured here (one subscriber receiving
    7 kHz of 250 B samples): 23-27 us of CPU per sample without, 8-15 us with; in the
    lockstep loop -300 us of CPU per step (docs/performance.md). Safe as long as every
    session is closed before the interpreter exits (the nodes, the manager and the tests do;
    zenoh-python hangs at exit otherwise anyway, architecture.md section 9)."""
    tid = threading.get_ident()
    if tid not in _PINNED:
        _PINNED.add(tid)
        if _GILSTATE_ENSURE is not None:
            _GILSTATE_ENSURE()


def _reraise(exc: BaseException, arrival_ns: int) -> None:
    raise exc


def _in_order(callback: Callable[[zenoh.Sample], None]) -> Any:
    """Run a subscriber callback in the Zenoh network thread (``indirect=False``), so that the
    inbox keeps the wire order *across keys* from one publisher. zenoh-python's default runs
    each subscriber's callback in its own thread, which reorders keys: measured on loopback,
    a ``clock`` overtook the ``sensors/imu`` of its step in 667 of 2000 steps (issue 4: the
    EKF publishes on ``clock``). A callback only decodes and queues, or runs a ``DIRECT``
    handler, which must not block."""
    try:
        return zenoh.handlers.Callback(callback, indirect=False)
    except (AttributeError, TypeError):  # a zenoh-python without the (unstable) option
        return callback


def now_ns() -> int:
    """Wall clock [ns since the Unix epoch] (status, logs, real-time stamps)."""
    return time.time_ns()


# ----------------------------------------------------------------------------------- outputs
class Output:
    """One publisher: encodes, numbers (``seq``) and counts what it sends."""

    def __init__(self, node: "Node", suffix: str, msg_type: type[msgspec.Struct],
                 express: bool) -> None:
        self.suffix = suffix
        self.type = msg_type
        self.seq = 0  # seq of the next message
        self._node = node
        self._counts = node.msgs_out
        self._pub = node.session.declare_publisher(
            node.keys.key(suffix),
            encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(schema_name(msg_type)),
            congestion_control=zenoh.CongestionControl.BLOCK,  # never drop: the log is complete
            express=express)

    def put(self, msg: msgspec.Struct) -> None:
        """Publish ``msg`` with the next sequence number (its ``seq`` field is overwritten)."""
        msg.seq = self.seq  # type: ignore[attr-defined]
        payload = encode(msg)
        self.seq += 1
        self._counts[self.suffix] += 1
        node = self._node
        if node._batch_tid == threading.get_ident():  # inside Node.batch(): sent at its end
            node._batched.append((self._pub, payload))
        else:
            self._pub.put(payload)

    def undeclare(self) -> None:
        try:
            self._pub.undeclare()
        except zenoh.ZError:
            pass


Handler = Callable[[Any, int], None]  # handler(msg, arrival_ns)


# -------------------------------------------------------------------------------------- node
class Node:
    """Base class of every process (see the module docstring).

    Parameters
    ----------
    session
        An open Zenoh session; the caller owns it (opens and closes it).
    robot
        Robot id: every key is under ``mwomr/<robot>/``.
    name
        Node name (default the class's ``NAME``): ``status/<name>``, ``alive/<name>``.
    health_period_s
        [s] period of the ``status/<name>`` messages.
    parent_pid
        Stop (as on SIGTERM) when this process is no longer our parent: a node started by the
        manager never outlives it, even when the manager is killed.
    """

    NAME: ClassVar[str] = "node"
    #: key suffix -> name of the handler method ``handler(msg, arrival_ns)``
    SUBSCRIBES: ClassVar[dict[str, str]] = {}
    #: key suffixes this node publishes (status/<name> and log are added for every node)
    PUBLISHES: ClassVar[tuple[str, ...]] = ()
    #: published with ``express`` (no batching). Measured here: an express put costs the caller
    #: ~30 us against ~7 us, for no latency gain on loopback (bench/bench_lockstep.py), so
    #: no node uses it by default.
    EXPRESS: ClassVar[frozenset[str]] = frozenset()
    #: input key suffixes (of ``SUBSCRIBES``) whose handler runs in the Zenoh callback, under
    #: the dispatch lock, instead of on the node thread (see the module docstring). Such a
    #: handler must not block: it holds the Zenoh network thread of its link.
    DIRECT: ClassVar[frozenset[str]] = frozenset()

    def __init__(self, session: zenoh.Session, robot: str, *, name: str | None = None,
                 health_period_s: float = 1.0, parent_pid: int | None = None) -> None:
        self.session = session
        self.parent_pid = parent_pid
        self.keys = Keys(robot)
        self.name = keys.check_id("node name", name or self.NAME)
        self.logger = logging.getLogger(f"mwomr_hil.{self.name}")
        self.health_period_ns = int(health_period_s * 1e9)
        # health counters (per key suffix)
        self.msgs_in: Counter[str] = Counter()
        #: [ns] wall time spent in the handlers of each key suffix (what a step's stages
        #: cost inside the node; published as ``handler_ns.<suffix>`` status counters)
        self.handler_ns: Counter[str] = Counter()
        self.msgs_out: Counter[str] = Counter()
        self.decode_errors: Counter[str] = Counter()
        self.deadline_misses = 0
        self.state = "idle"
        self.trial = ""
        self.reason = ""
        self.step = -1
        self._err_lock = threading.Lock()
        #: held while any handler runs (node thread or a direct Zenoh callback)
        self._dispatch = threading.RLock()
        self._batch_tid = 0  # the thread inside batch() (0: none)
        self._batched: list[tuple[Any, bytes]] = []
        self._logged_kinds: set[str] = set()
        # (handler, message, key suffix counted in msgs_in or None, arrival [ns]); None wakes up
        self._inbox: queue.SimpleQueue[tuple[Handler, Any, str | None, int] | None] = \
            queue.SimpleQueue()
        self._stop = threading.Event()
        self._closed = False
        self._token: zenoh.LivelinessToken | None = None
        self._subs: list[Any] = []
        self._alive: set[str] = set()
        self._alive_cv = threading.Condition()
        self._next_health = 0
        # wiring: outputs first, so handlers may publish from the first message on
        self.out: dict[str, Output] = {}
        for suffix in (*self.PUBLISHES, keys.status(self.name), keys.LOG):
            self.add_output(suffix, express=suffix in self.EXPRESS)
        for suffix, method in self.SUBSCRIBES.items():  # a subclass may narrow SUBSCRIBES
            self.add_input(suffix, getattr(self, method), direct=suffix in self.DIRECT)
        self._subs.append(session.liveliness().declare_subscriber(
            self.keys.alive_all, self._on_liveliness, history=True))
        # issue 6: clock offset / latency queries and the message-set version, answered in the
        # Zenoh thread (before the liveliness token exists: whoever sees it can query)
        from ..security.clock import ClockServer, node_info
        self.clock_server = ClockServer(session, robot, self.name, info=node_info(self.name))

    # -------------------------------------------------------------------------------- wiring
    def add_output(self, suffix: str, express: bool = False) -> Output:
        typ = keys.topic_type(suffix)
        if typ is None:
            raise NodeError(f"node {self.name}: no message type declared for key {suffix!r} "
                            "(mwomr_hil.msgs.keys.TOPICS)")
        o = Output(self, suffix, typ, express)
        self.out[suffix] = o
        return o

    def add_input(self, suffix: str, handler: Handler, direct: bool = False) -> None:
        """Subscribe to ``mwomr/<robot>/<suffix>`` (``suffix`` may end in ``*``); ``direct``:
        run ``handler`` in the Zenoh callback (see :attr:`DIRECT`)."""
        typ = keys.topic_type(suffix)
        if typ is None:
            raise NodeError(f"node {self.name}: no message type declared for key {suffix!r} "
                            "(mwomr_hil.msgs.keys.TOPICS)")
        dec = decoder(typ)
        inbox = self._inbox
        wildcard = "*" in suffix
        prefix_len = len(self.keys.prefix) + 1
        lock = self._dispatch
        counts, busy = self.msgs_in, self.handler_ns
        get_ident, pinned = threading.get_ident, _PINNED
        clock = time.perf_counter_ns

        def callback(sample: zenoh.Sample) -> None:
            arrival = time.time_ns()
            if get_ident() not in pinned:
                pin_thread_state()
            sfx = str(sample.key_expr)[prefix_len:] if wildcard else suffix
            try:
                msg = dec.decode(sample.payload.to_bytes())
            except DecodeError as exc:
                self._decode_error(sfx, exc)
                return
            if not direct:
                inbox.put((handler, msg, sfx, arrival))
                return
            with lock:
                if self._closed:
                    return
                counts[sfx] += 1
                t0 = clock()
                try:
                    handler(msg, arrival)
                except Exception as exc:  # re-raised on the node thread, as if queued
                    inbox.put((_reraise, exc, None, 0))
                busy[sfx] += clock() - t0

        self._subs.append(self.session.declare_subscriber(self.keys.key(suffix),
                                                          _in_order(callback)))

    def _decode_error(self, suffix: str, exc: Exception) -> None:
        """(Zenoh thread) count the dropped payload; the warning is logged by the node thread."""
        with self._err_lock:
            self.decode_errors[suffix] += 1
        kind = f"decode:{suffix}:{str(exc).split(' - ')[0][:60]}"
        self._inbox.put((self._warn_handler, (kind, f"dropped a malformed payload on {suffix} "
                                                    f"(counted in decode_errors): {exc}"),
                         None, 0))

    @contextlib.contextmanager
    def batch(self) -> Iterator[None]:
        """Publish what this thread puts inside the block back to back at its end (same order,
        same ``seq``), so that Zenoh sends them in one batch per link instead of waking its
        sender for each. Measured here: 10-13 us of CPU per put in a burst against 19-22 us
        for puts spaced by ~15 us of Python work (docs/performance.md). For what nobody waits
        for: put the critical message first, outside."""
        if self._batch_tid:  # nested, or another thread is batching: publish as usual
            yield
            return
        self._batch_tid = threading.get_ident()
        try:
            yield
        finally:
            self._batch_tid = 0
            batched, self._batched = self._batched, []
            for pub, payload in batched:
                pub.put(payload)

    @contextlib.contextmanager
    def released(self) -> Iterator[None]:
        """Let direct handlers run while this thread waits (e.g. for peers, in a handler):
        releases the dispatch lock if this thread holds it, and takes it back after."""
        lock = self._dispatch
        if not lock._is_owned():  # type: ignore[attr-defined]
            yield
            return
        state = lock._release_save()  # type: ignore[attr-defined]  # as Condition.wait does
        try:
            yield
        finally:
            lock._acquire_restore(state)  # type: ignore[attr-defined]

    def _warn_handler(self, item: tuple[str, str], arrival_ns: int) -> None:
        self.warn_once(*item)

    # ---------------------------------------------------------------------------- liveliness
    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        node = str(sample.key_expr).rsplit("/", 1)[-1]
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._alive_cv:
            if alive:
                self._alive.add(node)
            else:
                self._alive.discard(node)
            self._alive_cv.notify_all()
        self._inbox.put((self._alive_handler, (node, alive), None, time.time_ns()))

    def _alive_handler(self, item: tuple[str, bool], arrival_ns: int) -> None:
        self.on_alive(*item)

    def on_alive(self, node: str, alive: bool) -> None:
        """A node's liveliness token appeared or went away (override to react)."""

    @property
    def alive(self) -> set[str]:
        with self._alive_cv:
            return set(self._alive)

    def wait_alive(self, names: Iterable[str], timeout_s: float) -> list[str]:
        """Wait until every named node is alive; returns the ones still missing."""
        want = set(names)
        deadline = time.monotonic() + timeout_s
        with self.released(), self._alive_cv:
            while not want <= self._alive and not self._stop.is_set():
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._alive_cv.wait(min(left, 0.1))
            return sorted(want - self._alive)

    # ------------------------------------------------------------------------------ lifecycle
    def open(self) -> "Node":
        """Declare the liveliness token (after every subscriber: a peer that sees the token can
        rely on this node's subscriptions being declared)."""
        if self._token is None and not self._closed:
            self._token = self.session.liveliness().declare_token(
                self.keys.key(keys.alive(self.name)))
            self.publish_status()
        return self

    def __enter__(self) -> "Node":
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def request_stop(self) -> None:
        """Ask :meth:`run` to return (safe from a signal handler or another thread)."""
        self._stop.set()
        self._inbox.put(None)

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def close(self) -> None:
        """Undeclare everything (safe to call twice). The session stays open: its owner closes
        it."""
        if self._closed:
            return
        with self._dispatch:  # no direct handler runs past this point
            self._closed = True
        self._stop.set()
        if self._token is not None and not self.session.is_closed():
            try:
                self.set_state("stopping" if self.state != "faulted" else self.state,
                               self.reason)
            except zenoh.ZError:
                pass
        for sub in self._subs:
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass
        self._subs.clear()
        try:
            self.clock_server.close()
        except zenoh.ZError:
            pass
        if self._token is not None:
            try:
                self._token.undeclare()
            except zenoh.ZError:
                pass
            self._token = None
        for o in self.out.values():
            o.undeclare()

    # ----------------------------------------------------------------------------- dispatch
    def spin_once(self, timeout_s: float) -> bool:
        """Handle at most one queued message, waiting up to ``timeout_s``; publish health when
        due. Returns True if a message was handled."""
        now = time.monotonic_ns()
        if now >= self._next_health:
            if self.parent_pid is not None and os.getppid() != self.parent_pid:
                self.log(LOG_WARNING, f"parent process {self.parent_pid} is gone: stopping")
                self.request_stop()
            self.publish_status()
            now = time.monotonic_ns()
        wait = min(timeout_s, (self._next_health - now) / 1e9)
        try:
            item = self._inbox.get(timeout=wait) if wait > 0 else self._inbox.get_nowait()
        except queue.Empty:
            return False
        if item is None:  # wake-up from request_stop
            return False
        handler, msg, suffix, arrival = item
        with self._dispatch:
            if suffix is None:
                handler(msg, arrival)
                return True
            self.msgs_in[suffix] += 1
            t0 = time.perf_counter_ns()
            try:
                handler(msg, arrival)
            finally:
                self.handler_ns[suffix] += time.perf_counter_ns() - t0
        return True

    def run(self) -> int:
        """Handle messages until :meth:`request_stop`; returns the exit status (0)."""
        self.open()
        while not self._stop.is_set():
            self.spin_once(0.2)
        return 0

    # ------------------------------------------------------------------------ health, logging
    def set_state(self, state: str, reason: str = "") -> None:
        self.state = state
        self.reason = reason
        self.publish_status()

    def status_counters(self) -> dict[str, int]:
        """Node-specific counters for ``NodeStatus.counters`` (a subclass adds its own; the
        handlers' wall time per key, ``handler_ns.<suffix>``, is added to them)."""
        return {}

    def publish_status(self) -> None:
        with self._err_lock:
            errors = dict(self.decode_errors)
        with self._dispatch:  # the counters change in direct handlers
            self.out[keys.status(self.name)].put(NodeStatus(
                timestamp=ns_to_time(now_ns()), seq=0, node=self.name, state=self.state,  # type: ignore[arg-type]
                trial=self.trial, reason=self.reason, msgs_in=dict(self.msgs_in),
                msgs_out=dict(self.msgs_out), decode_errors=errors,
                deadline_misses=self.deadline_misses, step=self.step, pid=os.getpid(),
                counters={**self.status_counters(),
                          **{f"handler_ns.{k}": v for k, v in self.handler_ns.items()}}))
        self._next_health = time.monotonic_ns() + self.health_period_ns

    def log(self, level: int, text: str, _depth: int = 1) -> None:
        """Log to stderr and publish on ``log`` (foxglove.Log, with the caller's file/line)."""
        self.logger.log(_PY_LEVEL.get(level, logging.INFO), "%s", text)
        f = sys._getframe(_depth)
        try:
            self.out[keys.LOG].put(Log(timestamp=ns_to_time(now_ns()), level=level,
                                       message=text, name=self.name,
                                       file=os.path.basename(f.f_code.co_filename),
                                       line=f.f_lineno, seq=0))
        except zenoh.ZError:  # session closing
            pass

    def warn_once(self, kind: str, text: str) -> None:
        """Log ``text`` as a warning the first time ``kind`` happens."""
        if kind in self._logged_kinds:
            return
        self._logged_kinds.add(kind)
        self.log(LOG_WARNING, text, _depth=2)


# ----------------------------------------------------------------------------- process entry
def run_node_process(make: Callable[[zenoh.Session], Node], zopts: ZenohOptions,
                     install_signals: bool = True) -> int:
    """Open the session, build the node, run it until SIGINT/SIGTERM, close both; returns 0.

    The session is closed in every case (zenoh-python hangs at exit otherwise,
    architecture.md section 9).
    """
    return run_nodes_process([make], zopts, install_signals)


def run_nodes_process(makers: Sequence[Callable[[zenoh.Session], Node]], zopts: ZenohOptions,
                      install_signals: bool = True) -> int:
    """Several nodes in this process on one Zenoh session (composition, as a ROS 2 component
    container does): each keeps its own subscriptions, liveliness token, health and dispatch
    lock, and runs its own node thread; what one publishes reaches another through the
    session's local delivery (a few microseconds here, against ~0.1 ms for a hop between
    processes). SIGINT/SIGTERM, or any node stopping, stops all; returns the largest exit
    status."""
    previous: dict[int, Any] = {}
    try:
        with zopts.open() as session, contextlib.ExitStack() as stack:
            nodes = [stack.enter_context(make(session)) for make in makers]
            if zopts.rt_priority and nodes:  # what the threads got (some may predate open)
                got = thread_scheduling()
                want = f"fifo:{zopts.rt_priority}"
                nodes[0].log(LOG_INFO if set(got) == {want} else LOG_WARNING,
                             f"--rt-priority {zopts.rt_priority}: threads by scheduling "
                             + ", ".join(f"{k} {v}" for k, v in sorted(got.items())))
            if install_signals:
                def on_signal(signum: int, frame: FrameType | None) -> None:
                    for n in nodes:
                        n.request_stop()
                for sig in (signal.SIGINT, signal.SIGTERM):
                    previous[sig] = signal.signal(sig, on_signal)
            if len(nodes) == 1:
                return nodes[0].run()
            codes = [0] * len(nodes)

            def body(i: int) -> None:
                try:
                    codes[i] = nodes[i].run()
                except BaseException as exc:
                    codes[i] = 1
                    with contextlib.suppress(Exception):  # say which node, and why
                        nodes[i].set_state("faulted", f"node thread crashed: "
                                                      f"{type(exc).__name__}: {exc}")
                    raise
                finally:  # one node ending ends the process: stop the others too
                    for n in nodes:
                        n.request_stop()
            threads = [threading.Thread(target=body, args=(i,), name=f"node-{n.name}",
                                        daemon=True) for i, n in enumerate(nodes)]
            for t in threads:
                t.start()
            for t in threads:  # join with a timeout: the main thread must see signals
                while t.is_alive():
                    t.join(0.2)
            return max(codes)
    finally:  # only once the nodes and the session are closed: a second Ctrl-C (a child's
        # process group gets the terminal's, then its parent's) must not interrupt the close
        for sig, h in previous.items():
            signal.signal(sig, h)


def configure_logging(verbose: bool = False) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")


def _ephemeral_ports() -> tuple[int, int] | None:
    """The kernel's range for ``bind(port 0)`` and outgoing connections (Linux), or None."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as fh:
            lo, hi = (int(x) for x in fh.read().split())
    except (OSError, ValueError):
        return None
    return lo, hi


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago, for a process that binds it later (tests, the
    manager's mesh under TLS, benches).

    Picked at random *below* the kernel's ephemeral range (Linux: the 12000 ports under
    ``ip_local_port_range``), so that what the kernel hands out meanwhile (other processes'
    ``bind(0)``, Zenoh's default ``tcp/[::]:0`` listeners, every outgoing connection's source
    port) cannot take it. Measured with 8 processes picking a port, then binding it 0.1 s
    later while opening listeners and connections (~100/s each): 26 and 31 of 800 binds
    failed (two runs) with a port from ``bind(0)``, 0 and 0 with this. Only another explicit
    picker can still take it: for processes on one host, :func:`unix_socket_dir` endpoints
    avoid ports altogether.
    Elsewhere (no such range, or nothing below it): a port from ``bind(0)``."""
    import secrets
    import socket
    rng = _ephemeral_ports()
    if rng is not None and rng[0] - 1024 >= 1000:
        lo = max(1024, rng[0] - 12000)
        for _ in range(64):
            port = lo + secrets.randbelow(rng[0] - lo)  # not `random`: forks share its state
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                try:
                    s.bind((host, port))
                except OSError:  # in use (or in TIME_WAIT): another one
                    continue
                return port
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


#: [bytes] the longest Unix socket path (``sun_path`` holds 108 bytes with the NUL; measured
#: with eclipse-zenoh 1.10.2: 107 opens, 108 is refused "path must be shorter than SUN_LEN")
UNIX_PATH_MAX = 107


#: the file in a socket directory that names the process owning it (see :func:`unix_socket_dir`)
OWNER_FILE = "owner"


def _owner_alive(d: str, me: list[str]) -> bool | None:
    """Whether the process named by ``d``'s owner file still runs: True, False, or None when
    that cannot be told (no readable owner file, another host's, boot's or PID namespace's
    process than ``me``, this process's :func:`_owner_identity`)."""
    try:
        fields = open(os.path.join(d, OWNER_FILE), encoding="ascii").read().split()
        host, pid_s, boot, ns = fields
        pid = int(pid_s)
    except (OSError, ValueError):
        return None
    me_host, _, me_boot, me_ns = me
    if (host, boot, ns) != (me_host, me_boot, me_ns):
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def _owner_identity() -> list[str]:
    """[host, PID, boot id, PID namespace] of this process, as its owner files say it."""
    import socket
    try:
        boot = open("/proc/sys/kernel/random/boot_id", encoding="ascii").read().strip() or "-"
    except OSError:
        boot = "-"
    try:  # containers share the boot id: a PID of another namespace says nothing here
        ns = os.readlink("/proc/self/ns/pid")
    except OSError:
        ns = "-"
    return [socket.gethostname(), str(os.getpid()), boot, ns]


def sweep_socket_dirs(parent: str, prefix: str = "mwomr-zenoh-") -> list[str]:
    """Remove the socket directories in ``parent`` whose owner process is gone (a manager or
    bench killed with SIGKILL cannot remove its own); returns what was removed.

    Only directories of this user, with an owner file naming a process of this host and boot
    that no longer exists, are touched: one without an owner file, or whose owner runs, or
    that another host (a shared /tmp), boot or PID namespace wrote, is left alone."""
    import shutil
    removed: list[str] = []
    try:
        names = [n for n in os.listdir(parent) if n.startswith(prefix)]
    except OSError:
        return removed
    uid = os.getuid()
    me = _owner_identity()  # once: two /proc reads
    for n in names:
        d = os.path.join(parent, n)
        try:
            st = os.lstat(d)
        except OSError:
            continue
        if not stat.S_ISDIR(st.st_mode) or st.st_uid != uid:
            continue
        if _owner_alive(d, me) is False:
            shutil.rmtree(d, ignore_errors=True)
            removed.append(d)
    return removed


@contextlib.contextmanager
def unix_socket_dir(prefix: str = "mwomr-zenoh-") -> Iterator[str]:
    """A new private directory (mode 0700) for Unix-socket endpoints, removed on exit with
    whatever is left in it (a killed process leaves its socket and Zenoh's ``.lock`` file).

    In the system's temporary directory, or ``/tmp`` when that path is too long for a socket
    path (:data:`UNIX_PATH_MAX`). The directory holds an :data:`OWNER_FILE` (host, PID, boot
    id, PID namespace): a process killed with SIGKILL cannot remove its directory, so each new
    one first sweeps the directories left by owners that are gone (:func:`sweep_socket_dirs`)."""
    import shutil
    import tempfile
    d = tempfile.mkdtemp(prefix=prefix)
    if len(os.fsencode(d)) > UNIX_PATH_MAX - 32 and os.path.isdir("/tmp"):
        os.rmdir(d)
        d = tempfile.mkdtemp(prefix=prefix, dir="/tmp")
    try:
        with open(os.path.join(d, OWNER_FILE), "w", encoding="ascii") as f:
            f.write(" ".join(_owner_identity()) + "\n")
        sweep_socket_dirs(os.path.dirname(d), prefix)
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)


def unix_endpoint(directory: str, name: str) -> str:
    """``unixsock-stream/<directory>/<name>.sock``: a loopback endpoint unique by construction
    (no port another process could take first)."""
    path = os.path.join(directory, f"{name}.sock")
    if len(os.fsencode(path)) > UNIX_PATH_MAX:
        raise NodeError(f"Unix socket path {path!r} is {len(os.fsencode(path))} bytes, longer "
                        f"than the {UNIX_PATH_MAX} a socket address holds: use a shorter "
                        "directory (TMPDIR) or name")
    return f"unixsock-stream/{path}"


def loopback_mesh(names: Sequence[str], host: str = "127.0.0.1", *,
                  socket_dir: str | None = None) -> dict[str, ZenohOptions]:
    """Per-process Zenoh options for processes on one host: each listens on its own endpoint
    and connects to every earlier one (a full mesh, no multicast scouting).

    ``socket_dir`` (from :func:`unix_socket_dir`): Unix-socket endpoints in it, one per name,
    unique by construction. Without it: TCP on ``host``, on ports free a moment ago
    (:func:`free_tcp_port`: another process may take one first; TLS needs TCP)."""
    eps = {n: unix_endpoint(socket_dir, n) if socket_dir is not None
           else f"tcp/{host}:{free_tcp_port(host)}" for n in names}
    out: dict[str, ZenohOptions] = {}
    seen: list[str] = []
    for n in names:
        out[n] = ZenohOptions(mode="peer", listen=(eps[n],), connect=tuple(eps[m] for m in seen),
                              multicast_scouting=False)
        seen.append(n)
    return out
