"""Inter-host latency and clock offset from NTP-style 4-timestamp exchanges over Zenoh.

Hosts' clocks differ and nothing in a trial may depend on them agreeing (lockstep stamps
carry the time); the run report only *states* how far apart they were and how long a message
took. Each node serves a queryable on ``mwomr/<robot>/sync/<node>`` (:class:`ClockServer`);
the manager queries it (:func:`estimate_clock_offset`).

One exchange (RFC 5905 section 8, the on-wire protocol of NTP)::

    client  t1 ----- query ----->  t2  server
    client  t4 <---- reply ------  t3  server

    offset  theta = ((t2 - t1) + (t3 - t4)) / 2     # server clock minus client clock [ns]
    delay   delta = (t4 - t1) - (t3 - t2)           # round trip, server time excluded [ns]

If the path is symmetric, ``theta`` is the true offset; whatever the asymmetry, the true
offset lies within ``theta +- delta / 2`` (each leg took between 0 and ``delta``). Of ``n``
exchanges the one with the smallest ``delta`` is kept (NTP's clock filter: the least queued
exchange bounds the offset most tightly). Latency is reported as ``delta / 2`` one way.

Clocks are ``time.time_ns()`` (the wall clocks that differ between hosts) unless another
integer-nanosecond clock is injected (tests use an offset clock to check the estimator).

Every node (:class:`mwomr_hil.nodes.runtime.Node`) serves one, and its replies also carry the
node's :func:`node_info` (message-set version, software version, host name): the manager's
compatibility check for ``nodes: external`` (:func:`query_info`) uses the same queryable.
"""

from __future__ import annotations

import json
import os
import socket
import statistics
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import zenoh

__all__ = ["ClockServer", "ClockEstimate", "ClockSyncError", "estimate_clock_offset",
           "sync_key", "offset_from_exchange", "node_info", "query_info"]

Clock = Callable[[], int]  # -> [ns]


class ClockSyncError(RuntimeError):
    """No usable reply from a clock server (names the key and how long we waited)."""


def sync_key(robot: str, node: str) -> str:
    """Key of a node's clock server: ``mwomr/<robot>/sync/<node>``."""
    for what, v in (("robot", robot), ("node", node)):
        if not v or any(c in v for c in "/*$?#"):
            raise ValueError(f"clock sync: {what} {v!r} must be one plain key chunk")
    return f"mwomr/{robot}/sync/{node}"


def node_info(node: str) -> dict[str, Any]:
    """What a node says about itself in every clock reply: ``{"node", "msgs_version"
    (:data:`mwomr_hil.msgs.types.VERSION`), "software" (mwomr-hil version), "host", "pid",
    "scheduling" (of the calling thread: ``fifo:N`` with ``--rt-priority N``, else ``other``)}``."""
    from .. import __version__
    from ..msgs.types import VERSION
    from ..nodes.runtime import scheduling
    return {"node": node, "msgs_version": VERSION, "software": __version__,
            "host": socket.gethostname(), "pid": os.getpid(), "scheduling": scheduling()}


def offset_from_exchange(t1: int, t2: int, t3: int, t4: int) -> tuple[float, int]:
    """``(theta, delta)`` of one exchange [ns] (RFC 5905 section 8; see module docstring)."""
    theta = ((t2 - t1) + (t3 - t4)) / 2.0
    delta = (t4 - t1) - (t3 - t2)
    return theta, delta


@dataclass(frozen=True)
class ClockEstimate:
    """Result of :func:`estimate_clock_offset` (all in ns; JSON-ready via :meth:`to_json`)."""

    key: str  # the server's key
    offset_ns: float  # server clock - client clock, from the least-delay exchange
    error_bound_ns: float  # |true offset - offset_ns| <= this (= delay / 2 of that exchange)
    latency_ns: float  # one-way latency estimate: delay / 2 of the least-delay exchange
    rtt_min_ns: int  # least round-trip delay (server processing excluded)
    rtt_median_ns: float  # median round-trip delay over the exchanges
    offset_median_ns: float  # median offset over the exchanges (robustness check)
    samples: int  # exchanges that got a reply
    lost: int  # exchanges without a valid reply within the timeout
    info: dict[str, Any] = field(default_factory=dict)  # the server's node_info (if it sends one)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


class ClockServer:
    """Queryable answering clock-sync queries with its receive and send stamps (t2, t3).

    Parameters
    ----------
    session
        An open Zenoh session (the node's own).
    robot, node
        Key chunks: the server listens on ``mwomr/<robot>/sync/<node>``.
    clock
        Integer-ns clock of this host (default ``time.time_ns``).
    info
        JSON-serialisable description sent with every reply (:func:`node_info`).

    Use as a context manager, or call :meth:`close`; closing twice is safe.
    """

    def __init__(self, session: "zenoh.Session", robot: str, node: str,
                 clock: Clock = time.time_ns, info: Mapping[str, Any] | None = None) -> None:
        self.key = sync_key(robot, node)
        self._clock = clock
        self._info = dict(info) if info is not None else None
        self.answered = 0
        self.malformed = 0  # queries dropped for a bad payload (counted, never raised)
        self._queryable = session.declare_queryable(self.key, self._on_query)

    def _on_query(self, query: "zenoh.Query") -> None:
        t2 = self._clock()
        try:
            req = json.loads(query.payload.to_bytes()) if query.payload is not None else None
            t1 = int(req["t1"])  # echoed back so the client can match stale replies
        except (ValueError, TypeError, KeyError):
            self.malformed += 1
            return
        reply: dict[str, Any] = {"t1": t1, "t2": t2}
        if self._info is not None:
            reply["info"] = self._info
        reply["t3"] = self._clock()
        query.reply(self.key, json.dumps(reply))
        self.answered += 1

    def close(self) -> None:
        q, self._queryable = self._queryable, None
        if q is not None:
            q.undeclare()

    def __enter__(self) -> "ClockServer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def estimate_clock_offset(session: "zenoh.Session", key: str, *, n: int = 16,
                          timeout_s: float = 1.0, clock: Clock = time.time_ns,
                          min_samples: int = 1) -> ClockEstimate:
    """Estimate the clock offset and latency to the server at ``key``.

    Parameters
    ----------
    session
        Open Zenoh session of the caller (e.g. the manager).
    key
        Server key, :func:`sync_key(robot, node) <sync_key>`.
    n
        Number of exchanges (sequential).
    timeout_s
        Wait for each reply at most this long [s].
    clock
        Integer-ns clock of this host (default ``time.time_ns``).
    min_samples
        Raise unless at least this many exchanges succeed.

    Returns
    -------
    ClockEstimate
        Offset = server clock minus this host's clock.

    Raises
    ------
    ClockSyncError
        Fewer than ``min_samples`` replies (the server is not running, not reachable, or
        the access-control policy denies queries on ``key``).
    """
    if n < 1 or min_samples < 1 or min_samples > n:
        raise ValueError(f"clock sync: need 1 <= min_samples <= n, got n={n}, "
                         f"min_samples={min_samples}")
    exchanges: list[tuple[float, int]] = []
    info: dict[str, Any] = {}
    lost = 0
    for _ in range(n):
        t1 = clock()
        got = None
        for reply in session.get(key, payload=json.dumps({"t1": t1}), timeout=timeout_s):
            t4 = clock()
            sample = reply.ok
            if sample is None or got is not None:
                continue
            try:
                r = json.loads(sample.payload.to_bytes())
                if int(r["t1"]) != t1:
                    continue  # a stale reply to an earlier exchange
                got = (int(r["t2"]), int(r["t3"]), t4)
                if isinstance(r.get("info"), dict):
                    info = r["info"]
            except (ValueError, TypeError, KeyError):
                continue
        if got is None:
            lost += 1
            continue
        t2, t3, t4 = got
        exchanges.append(offset_from_exchange(t1, t2, t3, t4))
    if len(exchanges) < min_samples:
        raise ClockSyncError(f"clock sync with {key}: {len(exchanges)} of {n} exchanges "
                             f"answered within {timeout_s} s each; is the node running and "
                             "reachable, and does the ACL allow queries on mwomr/**?")
    best_theta, best_delta = min(exchanges, key=lambda e: e[1])
    return ClockEstimate(
        key=key,
        offset_ns=best_theta,
        error_bound_ns=best_delta / 2.0,
        latency_ns=best_delta / 2.0,
        rtt_min_ns=best_delta,
        rtt_median_ns=float(statistics.median(d for _, d in exchanges)),
        offset_median_ns=float(statistics.median(t for t, _ in exchanges)),
        samples=len(exchanges),
        lost=lost,
        info=info,
    )


def query_info(session: "zenoh.Session", key: str, *, wait_s: float,
               timeout_s: float = 0.5) -> dict[str, Any] | None:
    """The :func:`node_info` a clock server sends, retrying for up to ``wait_s`` [s] (the
    server may not be reachable yet); ``{}`` if it answers without one, None if it never
    answers."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return estimate_clock_offset(session, key, n=1, timeout_s=timeout_s).info
        except ClockSyncError:
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.05)
