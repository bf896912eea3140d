"""MCAP recording of a trial, and the reader that rebuilds its ``TrialResult``.

:class:`Recorder` subscribes to ``mwomr/<robot>/**`` and writes one MCAP file per trial:

* one channel per key (topic = the full key), message encoding ``json``; what is on the wire is
  exactly what is in the file;
* one schema per message type, encoding ``jsonschema``, named with Foxglove's well-known name
  where there is one (``foxglove.PoseInFrame`` ...) so Foxglove / Lichtblick show the file
  natively (3D, Plot, Log panels);
* ``log_time`` = receive time (wall clock, ns: when the writer thread took the sample from
  Zenoh's queue, within ``poll_s`` of its arrival), ``publish_time`` = the message's
  ``timestamp``, ``sequence`` = the message's ``seq`` (mod 2^32);
* zstd chunks, each closed and flushed to the file at least every ``flush_period_s`` (1 s), so
  a crash loses at most about a second (architecture.md section 9);
* the trial's configuration as metadata (``mwomr.trial``: the TrialSpec as JSON, its digest,
  the trial epoch ...), the experiment YAML as an attachment, and at the end ``mwomr.outcome``
  (fault reason, events, recorder statistics), written after the last data chunk, just before
  the summary and footer: a file that has it holds every message of the trial.

Samples go into a Zenoh FIFO (``FIFO_CAPACITY`` samples), filled in Zenoh's network threads
without Python or the GIL, and one writer thread drains it every ``poll_s`` (2 ms), in batches:
no Python thread per sample handing it to the writer, and a slow moment of the writer never
holds up the manager's network threads. Measured against the Python-callback recorder in the
lockstep loop (8 interleaved pairs of 2000-step trials): -110 us per step (1101 against
1215 us), -170 us of CPU per step, faster in 7 of the 8 pairs (docs/performance.md). When the
FIFO is full, back-pressure reaches the publishers (congestion control ``BLOCK``): nothing is
dropped.

Payloads are decoded strictly before they are written: a message that does not match its key's
type is dropped and counted (``decode_errors``), a key with no declared type is counted in
``unknown``; the file holds only valid messages.

:func:`read_trial` reads a file with a linear scan (so an unfinished file, without footer or
summary, reads up to its last complete chunk, and its trial is faulted: never a pass) and
rebuilds the :class:`TrialResult` from the messages, exactly as the in-process runner builds
it: ``mwomr-hil report RUN.mcap --out DIR`` regenerates the report. A message in the file that
does not decode for its key (a file written or edited elsewhere) is dropped and counted
(``dropped_messages``: channel, count, the first one's log time and error); a finished file of
a trial that ran to the end with no message on a key every step publishes is refused
(:class:`RecorderError` naming the key and the file).
"""

from __future__ import annotations

import dataclasses
import json
import os
import queue
import struct
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import zenoh
from mcap.writer import CompressionType, Writer

from ..msgs import keys
from ..msgs.codec import DecodeError, decoder, schema_bytes, schema_name, time_to_ns
from ..msgs.keys import Keys, topic_type
from ..msgs.types import VERSION, NodeStatus
from .result import TrialResult

_SEQ_MOD = 1 << 32
#: the keys a trial's samples are rebuilt from (the estimate last: needed with feedback
#: estimate only)
_TRIAL_KEYS = (keys.CMD, keys.TRUTH, keys.REF, keys.DIAG, keys.APPLIED, keys.ESTIMATE)
_U64 = 1 << 64  #: MCAP times are uint64 [ns]
#: keep at most this many distinct controller event kinds (as the in-process runner does)
_MAX_EVENT_KINDS = 50


class RecorderError(RuntimeError):
    """The recording cannot be written or read (message names the file and the problem)."""


class Recorder:
    """Record every message of one robot to ``path`` (see the module docstring).

    Use as a context manager, or :meth:`start` then :meth:`close` (safe twice).
    """

    #: capacity of the Zenoh FIFO between the network threads and the writer [samples]
    FIFO_CAPACITY = 1 << 18
    #: at most this many samples written between two looks at the control queue and the timer
    BATCH = 4096

    def __init__(self, session: Any, robot: str, path: str | os.PathLike[str], *,
                 flush_period_s: float = 1.0, chunk_size: int = 1 << 20,
                 poll_s: float = 0.002) -> None:
        self.session = session
        self.keys = Keys(robot)
        self.path = Path(path)
        self.flush_period_ns = int(flush_period_s * 1e9)
        self.chunk_size = chunk_size
        self.poll_s = poll_s  # [s] the writer's sleep between two drains of the FIFO
        self._rx: Any = None  # the subscriber's FIFO handler
        self._inflight = 0  # samples taken from the FIFO and not yet written
        self._wake = threading.Event()  # cuts the writer's sleep short (close)
        # control items (metadata, attachments, the outcome), in order
        self._q: queue.SimpleQueue[tuple[Any, ...]] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()  # written messages per key suffix
        self._first_seq: dict[str, int] = {}
        self._last_seq: dict[str, int] = {}
        self._gaps: Counter[str] = Counter()  # missing seq numbers per key suffix
        self._decode_errors: Counter[str] = Counter()
        self._unknown: Counter[str] = Counter()
        self._chunks_flushed = 0
        self._sub: Any = None
        self._thread: threading.Thread | None = None
        self._file: Any = None
        self._writer: Writer | None = None
        self._error: BaseException | None = None
        self._closed = False

    # ----------------------------------------------------------------------------- control
    def start(self) -> "Recorder":
        if self._thread is not None:
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise RecorderError(f"cannot write {self.path}: {exc.strerror or exc}") from exc
        self._writer = Writer(self._file, chunk_size=self.chunk_size,
                              compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"mwomr-hil msgs v{VERSION}")
        self._sub = self.session.declare_subscriber(
            self.keys.all, zenoh.handlers.FifoChannel(self.FIFO_CAPACITY))
        self._rx = self._sub.handler  # receive on the handler: undeclare stays possible
        self._thread = threading.Thread(target=self._run, name="mcap-recorder", daemon=True)
        self._thread.start()
        return self

    def __enter__(self) -> "Recorder":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Queue an MCAP metadata record (all values strings)."""
        self._q.put(("meta", name, {k: str(v) for k, v in data.items()}))

    def add_attachment(self, name: str, media_type: str, data: bytes) -> None:
        self._q.put(("attach", name, media_type, bytes(data)))

    def close(self, outcome: dict[str, str] | None = None) -> None:
        """Stop recording, write ``outcome`` as ``mwomr.outcome`` metadata, finish the file."""
        if self._closed:
            return
        self._closed = True
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception:  # session already closed
                pass
        if self._thread is not None:
            self._q.put(("outcome", dict(outcome or {})))
            self._wake.set()
            self._thread.join()
        if self._error is not None:
            raise RecorderError(f"recording {self.path} failed: {self._error!r}") from self._error

    # ------------------------------------------------------------------------------- stats
    def stats(self) -> dict[str, Any]:
        with self._lock:
            return {"messages": dict(self._counts), "first_seq": dict(self._first_seq),
                    "last_seq": dict(self._last_seq), "seq_gaps": dict(self._gaps),
                    "decode_errors": dict(self._decode_errors), "unknown": dict(self._unknown),
                    "chunks_flushed": self._chunks_flushed}

    def count(self, suffix: str) -> int:
        """Messages written so far on key ``suffix``."""
        with self._lock:
            return self._counts.get(suffix, 0)

    def last_seq(self, suffix: str) -> int:
        """Highest ``seq`` written on ``suffix`` (-1 none)."""
        with self._lock:
            return self._last_seq.get(suffix, -1)

    def pending(self) -> int:
        """Control items and messages taken from Zenoh but not yet written (approximate: what
        is still in Zenoh's FIFO is not counted; :meth:`last_seq` tells what was written)."""
        return self._q.qsize() + self._inflight

    # ------------------------------------------------------------------------------ writer
    def _drain(self, w: Writer, schemas: dict[type, int],
               channels: dict[str, tuple[int, Any]], limit: int) -> int:
        """Write up to ``limit`` samples waiting in Zenoh's FIFO; returns how many."""
        try_recv = self._rx.try_recv
        prefix_len = len(self.keys.prefix) + 1
        n = 0
        while n < limit:
            try:
                sample = try_recv()
            except zenoh.ZError:  # empty, and the subscriber is undeclared (close)
                break
            if sample is None:
                break
            self._inflight = 1
            self._write_message(w, schemas, channels, str(sample.key_expr)[prefix_len:],
                                sample.payload.to_bytes(), time.time_ns())
            n += 1
        self._inflight = 0
        return n

    def _run(self) -> None:
        """Writer thread: every ``poll_s``, the messages waiting in Zenoh's FIFO, then the
        control items (``("meta" | "attach" | "outcome", ...)``), then the flush timer."""
        w = self._writer
        assert w is not None
        schemas: dict[type, int] = {}
        channels: dict[str, tuple[int, Any]] = {}
        next_flush = time.monotonic_ns() + self.flush_period_ns
        get = self._q.get_nowait
        try:
            while True:
                n = self._drain(w, schemas, channels, self.BATCH)
                while True:
                    try:
                        item = get()
                    except queue.Empty:
                        break
                    kind = item[0]
                    if kind == "meta":
                        w.add_metadata(item[1], item[2])
                    elif kind == "attach":
                        now = time.time_ns()
                        w.add_attachment(now, now, item[1], item[2], item[3])
                    elif kind == "outcome":  # the subscriber is gone: write what it left
                        while self._drain(w, schemas, channels, self.BATCH):
                            pass
                        # close the open chunk first: the outcome must follow the trial's
                        # last data, so that a file cut after it still holds every message
                        w.flush()
                        out = dict(item[1])
                        out["recorder_json"] = json.dumps(self.stats())
                        w.add_metadata("mwomr.outcome", out)
                        w.finish()
                        self._file.close()
                        return
                if time.monotonic_ns() >= next_flush:
                    w.flush()  # close the chunk and flush: a crash loses at most one period
                    with self._lock:
                        self._chunks_flushed += 1
                    next_flush = time.monotonic_ns() + self.flush_period_ns
                if n < self.BATCH:
                    self._wake.wait(self.poll_s)
        except BaseException as exc:  # reported by close(); the file is left as written
            self._error = exc
            try:
                self._file.close()
            except Exception:
                pass

    def _write_message(self, w: Writer, schemas: dict[type, int],
                       channels: dict[str, tuple[int, Any]], suffix: str, payload: bytes,
                       recv_ns: int) -> None:
        ch = channels.get(suffix)
        if ch is None:
            typ = topic_type(suffix)
            if typ is None:
                with self._lock:
                    self._unknown[suffix] += 1
                return
            sid = schemas.get(typ)
            if sid is None:
                sid = w.register_schema(schema_name(typ), "jsonschema", schema_bytes(typ))
                schemas[typ] = sid
            cid = w.register_channel(self.keys.key(suffix), "json", sid,
                                     {"mwomr.type": typ.__name__, "mwomr.msgs_version":
                                      str(VERSION)})
            ch = channels[suffix] = (cid, decoder(typ))
        cid, dec = ch
        try:
            msg = dec.decode(payload)
        except DecodeError:
            with self._lock:
                self._decode_errors[suffix] += 1
            return
        seq = msg.seq
        stamp = time_to_ns(msg.timestamp)
        if stamp >= _U64:  # valid JSON for its schema (sec has no upper bound), but past what
            with self._lock:  # an MCAP time holds (year 2554): dropped and counted, not fatal
                self._decode_errors[suffix] += 1
            return
        w.add_message(cid, log_time=recv_ns, data=payload, publish_time=stamp,
                      sequence=seq % _SEQ_MOD)
        with self._lock:
            self._counts[suffix] += 1
            last = self._last_seq.get(suffix)
            if last is None:
                self._first_seq[suffix] = seq
            elif seq > last + 1:
                self._gaps[suffix] += seq - last - 1
            if last is None or seq > last:
                self._last_seq[suffix] = seq


# ------------------------------------------------------------------------------------ reader
@dataclasses.dataclass
class _Scan:
    """What a linear scan of a recording read."""

    msgs: dict[str, list[tuple[int, bytes]]]  #: per topic, [(log_time, data)] in file order
    meta: dict[str, dict[str, str]]  #: metadata records by name
    att: dict[str, bytes]  #: attachments by name
    #: the file has its proper end: the footer (and the closing magic) read without error
    complete: bool
    size: int  #: the file's size [bytes]
    read_to: int  #: end of the last complete record read [bytes]
    stop: str | None  #: why the scan stopped before the footer (the reader's error), if so
    at_end: bool = True  #: the reader was at the end of the file when it stopped

    def damage(self) -> str:
        """Where and how the file ends short of its footer (for a message)."""
        if self.read_to >= self.size:
            return (f"it ends at byte {self.size}, after a complete record, without the MCAP "
                    "footer")
        rest = f"its last complete record ends at byte {self.read_to} of {self.size}"
        if self.at_end:
            return f"{rest}, the {self.size - self.read_to} bytes after it are a cut record"
        return f"{rest}, the record after it cannot be read ({self.stop})"


def _scan_file(path: Path) -> _Scan:
    """Linear scan of ``path``, up to its end or its first unreadable record: a file cut
    inside a chunk keeps every complete chunk before the cut."""
    from mcap.exceptions import McapError
    from mcap.records import Attachment, Channel, Footer, Message, Metadata
    from mcap.stream_reader import StreamReader
    topics: dict[int, str] = {}
    msgs: dict[str, list[tuple[int, bytes]]] = {}
    meta: dict[str, dict[str, str]] = {}
    att: dict[str, bytes] = {}
    footer = False
    stop: str | None = None
    read_to = 0
    at_end = True
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        try:
            # (a chunk's messages come out after the whole chunk was read: fh.tell() after
            # any record is the end of a complete record)
            for rec in StreamReader(fh).records:
                if isinstance(rec, Message):
                    msgs.setdefault(topics[rec.channel_id], []).append((rec.log_time, rec.data))
                elif isinstance(rec, Channel):
                    topics[rec.id] = rec.topic
                elif isinstance(rec, Metadata):
                    meta[rec.name] = dict(rec.metadata)
                elif isinstance(rec, Attachment):
                    att[rec.name] = rec.data
                elif isinstance(rec, Footer):
                    footer = True
                read_to = fh.tell()
            read_to = fh.tell()  # the closing magic
        except (McapError, struct.error, EOFError, ValueError, KeyError, OSError) as exc:
            if not msgs and not meta:
                raise RecorderError(f"{path}: not a readable MCAP file ({type(exc).__name__}: "
                                    f"{exc})") from exc
            # an unfinished file: everything up to the last complete record is kept
            stop, at_end = f"{type(exc).__name__}: {exc}", fh.tell() >= size
        except Exception as exc:  # zstd errors on a cut chunk
            if not msgs and not meta:
                raise RecorderError(f"{path}: not a readable MCAP file ({exc!r})") from exc
            stop, at_end = f"{type(exc).__name__}: {exc}", fh.tell() >= size
    return _Scan(msgs, meta, att, footer and stop is None, size, read_to, stop, at_end)


def _scan(path: Path) -> tuple[dict[str, list[tuple[int, bytes]]], dict[str, dict[str, str]],
                               dict[str, bytes], bool]:
    """Linear scan: (messages per topic [(log_time, data)], metadata, attachments, complete)."""
    sc = _scan_file(path)
    return sc.msgs, sc.meta, sc.att, sc.complete


def _decode_all(msgs: dict[str, list[tuple[int, bytes]]], prefix: str, suffix: str,
                dropped: dict[str, dict[str, Any]] | None = None) -> list[Any]:
    """The messages of ``prefix/suffix``, decoded strictly, in file order. One that does not
    decode is dropped and counted in ``dropped[suffix]`` (``topic``, ``count``, and the first
    one's ``log_time_ns`` and ``error``); without ``dropped`` it raises
    :class:`RecorderError` naming the channel and the message's log time."""
    typ = topic_type(suffix)
    assert typ is not None
    dec = decoder(typ)
    topic = f"{prefix}/{suffix}"
    out = []
    for log_time, data in msgs.get(topic, []):
        try:
            out.append(dec.decode(data))
        except DecodeError as exc:
            if dropped is None:
                raise RecorderError(f"undecodable message on {topic} at log time {log_time} "
                                    f"ns: {exc}") from exc
            d = dropped.setdefault(suffix, {"topic": topic, "count": 0,
                                            "log_time_ns": log_time, "error": str(exc)})
            d["count"] += 1
    return out


def _by_stamp(items: list[Any]) -> dict[int, Any]:
    out: dict[int, Any] = {}
    for m in items:
        out.setdefault(time_to_ns(m.timestamp), m)
    return out


def _handler_times(msgs: dict[str, list[tuple[int, bytes]]], prefix: str
                   ) -> dict[str, dict[str, dict[str, int]]]:
    """Per node and input key, the messages handled and the wall time in their handlers
    [ns] during the recording: the last ``status/<node>`` recorded minus the first (their
    ``msgs_in`` and ``handler_ns.<key>`` counters count over the node's life, which may span
    several trials). The trial-control key is left out; so are nodes with one status."""
    dec = decoder(NodeStatus)
    pre = f"{prefix}/{keys.STATUS}/"
    out: dict[str, dict[str, dict[str, int]]] = {}
    for topic, items in msgs.items():
        if not topic.startswith(pre) or len(items) < 2:
            continue
        try:
            first, last = dec.decode(items[0][1]), dec.decode(items[-1][1])
        except DecodeError:  # recorded as received: a malformed status is skipped
            continue
        if first.pid != last.pid:  # the node restarted during the recording
            continue
        node: dict[str, dict[str, int]] = {}
        for k, v in last.counters.items():
            if not k.startswith("handler_ns."):
                continue
            key = k[len("handler_ns."):]
            ns = v - first.counters.get(k, 0)
            n = last.msgs_in.get(key, 0) - first.msgs_in.get(key, 0)
            if key != keys.TRIAL_CONTROL and n > 0:
                node[key] = {"messages": n, "ns": ns}
        if node:
            out[topic[len(pre):]] = node
    return out


def read_trial(path: str | os.PathLike[str]) -> tuple[dict[str, Any], TrialResult]:
    """Rebuild a trial from its MCAP file.

    Returns
    -------
    meta : dict
        ``trial`` (:class:`~mwomr_hil.experiment.spec.TrialSpec`), ``experiment`` (name),
        ``raw`` (the experiment YAML as loaded), ``digest``, ``epoch_ns``, ``complete`` (False
        for a file without its proper end: never finished, or cut), ``outcome``, ``recorder``
        statistics, ``counts`` (messages per key suffix), ``dropped`` (per key suffix, the
        messages that did not decode: see below; also in ``result.meta["dropped_messages"]``).
    result : TrialResult
        Sample k is the controller step stamped ``epoch + k Ts``: the true pose at that stamp,
        the reference and command of that step, the voltage the actuator applied from that stamp
        on. Steps without all of those (an interrupted last step) are left out.

    A file without its proper end (no footer: the recording was killed, or the file was cut
    later) is read up to its last complete chunk, and the trial is ``faulted``, whatever its
    outcome record says: the reason says where the file ends and how many of the trial's
    steps were recovered. A message that does not decode for its key's type is dropped and
    counted (channel, count, the first one's log time and error), and the rest is used.

    Raises
    ------
    RecorderError
        The file cannot be read, is not a trial recorded by mwomr-hil, or is complete with an
        outcome saying the trial ran to the end but has no (decodable) message on a key every
        step publishes: the message names the key(s) and the file.
    """
    from ..nodes.trials import trial_from_dict
    path = Path(path)
    if not path.is_file():
        raise RecorderError(f"{path}: no such file")
    sc = _scan_file(path)
    msgs, metadata, attachments, complete = sc.msgs, sc.meta, sc.att, sc.complete
    tmeta = metadata.get("mwomr.trial")
    if tmeta is None:
        raise RecorderError(f"{path}: no 'mwomr.trial' metadata: not a trial recorded by "
                            "mwomr-hil, or the recording stopped before the trial started")
    trial = trial_from_dict(json.loads(tmeta["trial_json"]))
    epoch = int(tmeta["epoch_ns"])
    robot = tmeta.get("robot", trial.robot_id)
    prefix = Keys(robot).prefix
    extra = json.loads(tmeta.get("meta_json", "{}"))
    outcome = metadata.get("mwomr.outcome")

    # a message that does not decode (a file written or edited elsewhere: the recorder keeps
    # only valid ones) is dropped and counted; the rest of the file is used
    dropped: dict[str, dict[str, Any]] = {}
    decoded = {sfx: _decode_all(msgs, prefix, sfx, dropped) for sfx in _TRIAL_KEYS}
    required = _TRIAL_KEYS[:-1] if trial.feedback == "truth" else _TRIAL_KEYS
    missing = [sfx for sfx in required if not decoded[sfx]]
    if missing and complete and outcome is not None and not outcome.get("faulted"):
        # the trial ran to the end (a trial that faulted, e.g. at its start, may well lack
        # them, and a cut file is reported as cut): the file lost what every step publishes
        what = ", ".join(f"{prefix}/{sfx}" + (f" ({dropped[sfx]['count']} undecodable, "
                                               "dropped)" if sfx in dropped else "")
                         for sfx in missing)
        raise RecorderError(
            f"no messages on {what} in {path}: the trial ran to the end (its outcome record "
            f"says so), so every step published {', '.join(required)}, but this file has "
            f"none on {'that key' if len(missing) == 1 else 'those keys'} (never received by "
            "the recorder, or removed from the file after the recording?): the trial's "
            "samples cannot be rebuilt from it")
    cmds = _by_stamp(decoded[keys.CMD])
    truth = _by_stamp(decoded[keys.TRUTH])
    refs = _by_stamp(decoded[keys.REF])
    diags = _by_stamp(decoded[keys.DIAG])
    applied_l = decoded[keys.APPLIED]
    applied = _by_stamp(applied_l)
    ests = _by_stamp(decoded[keys.ESTIMATE])
    rows = [s for s in sorted(cmds) if s in truth and s in refs and s in diags and s in applied
            and (diags[s].feedback == "truth" or s in ests)]

    def xyt(m: Any) -> list[float]:
        p = m.pose.position
        return [p.x, p.y, m.theta]

    def arr(vals: list[Any], width: int, dtype: Any = float) -> np.ndarray:
        return np.array(vals, dtype=dtype).reshape(len(rows), width)

    est_src = [truth[s] if diags[s].feedback == "truth" else ests[s] for s in rows]
    t = (np.array(rows, dtype=np.int64) - epoch) / 1e9
    events: list[str] = []
    event_counts: Counter[str] = Counter()
    for s, tk in zip(rows, t.tolist()):
        for ev in diags[s].events:
            if ev not in event_counts and len(event_counts) < _MAX_EVENT_KINDS:
                events.append(f"t = {tk:.6g} s: {ev}")
            event_counts[ev] += 1
    faulted: str | None
    if not complete:  # read up to the cut: what is there is kept, the trial is not a pass
        got = (f"read up to its last complete chunk: {len(rows)} of the trial's "
               f"{trial.n_steps} steps recovered")
        if outcome is None:
            faulted = ("recording incomplete: the file has no outcome record and no proper end "
                       "(the recording was killed, or the file was cut): "
                       f"{sc.damage()}; {got}")
        else:
            faulted = ("recording truncated: the file was cut after its outcome record (a "
                       f"partial copy, a full disk?): {sc.damage()}; {got}")
            if outcome.get("faulted"):
                faulted += f"; the trial itself faulted: {outcome['faulted']}"
    elif outcome is None:
        faulted = ("recording incomplete: the file has no outcome record (the manager stopped "
                   "before finishing it)")
    else:
        faulted = outcome.get("faulted") or None
        if faulted is None and trial.mode == "lockstep" and len(rows) < trial.n_steps:
            # a clean lockstep trial has every step in its file (real time may skip inputs);
            # fewer is a file that lost messages: its errors would be over part of the trial
            faulted = (f"recording incomplete: {len(rows)} of the trial's {trial.n_steps} "
                       f"steps are in the file (the trial ran to the end, so messages were "
                       f"lost or removed: see the recorder's seq_gaps and dropped messages)")
    if outcome is not None:
        events.extend(json.loads(outcome.get("events_json", "[]")))
    counts = {topic[len(prefix) + 1:]: len(v) for topic, v in msgs.items()}
    latency = [a.cmd_latency_ns for a in applied_l if a.cmd_latency_ns >= 0]
    meta_out = dict(extra)
    meta_out.update({
        "runner": "distributed", "mode": trial.mode, "mcap": str(path),
        "event_counts": dict(event_counts), "messages": counts,
        "deadman_steps": sum(1 for a in applied_l if a.deadman),
        "cmd_latency_ns": ({"p50": float(np.percentile(latency, 50)),
                            "p99": float(np.percentile(latency, 99)), "n": len(latency)}
                           if latency else None),
    })
    if outcome is not None and "recorder_json" in outcome:
        meta_out["recorder"] = json.loads(outcome["recorder_json"])
    if dropped:
        meta_out["dropped_messages"] = dropped
    handlers = _handler_times(msgs, prefix)
    if handlers:
        meta_out["handlers"] = handlers
    if outcome is not None and "nodes_json" in outcome:  # the twin's final counters
        twin_counters = json.loads(outcome["nodes_json"]).get("twin", {}).get("counters") or {}
        fc = {k: int(v) for k, v in twin_counters.items() if k.startswith("fault.")}
        if fc:
            meta_out["fault_counters"] = fc
    result = TrialResult(
        name=trial.name, controller=trial.controller.display, t=t,
        truth=arr([xyt(truth[s]) for s in rows], 3),
        ref=arr([xyt(refs[s]) for s in rows], 3),
        ref_v=arr([refs[s].velocity for s in rows], 3),
        est=arr([xyt(m) for m in est_src], 3),
        u_cmd=arr([cmds[s].u for s in rows], 4), u=arr([applied[s].u for s in rows], 4),
        s=arr([diags[s].s for s in rows], 3), k_hat=arr([diags[s].k_hat for s in rows], 3),
        phase=arr([diags[s].phase for s in rows], 3, dtype=int),
        u_max=float(tmeta.get("u_max", trial.robot.u_max)), meta=meta_out, faulted=faulted,
        events=events, truth_v=arr([truth[s].velocity for s in rows], 3),
        est_v=arr([m.velocity for m in est_src], 3),
        omega=arr([truth[s].omega for s in rows], 4),
        u_eq=arr([diags[s].u_eq for s in rows], 4), u_bf=arr([diags[s].u_bf for s in rows], 4))
    raw: dict[str, Any] = {}
    emeta = metadata.get("mwomr.experiment", {})
    if "raw_json" in emeta:
        raw = json.loads(emeta["raw_json"])
    nodes = emeta.get("nodes") or (raw.get("nodes") if raw.get("nodes") in ("managed",
                                                                            "external")
                                    else "managed")  # files before the key: from the YAML
    meta = {"trial": trial, "experiment": emeta.get("name") or tmeta.get("experiment"),
            "raw": raw, "nodes": nodes,
            "experiment_warnings": json.loads(emeta.get("warnings_json") or "[]"),
            "digest": tmeta.get("digest"), "epoch_ns": epoch, "complete": complete,
            "outcome": outcome, "recorder": meta_out.get("recorder"), "counts": counts,
            "dropped": dropped, "attachments": sorted(attachments)}
    return meta, result


def decode_channel(path: str | os.PathLike[str], suffix: str) -> list[msgspec.Struct]:
    """Every message of one key suffix in a recording (linear scan), decoded, in file order."""
    msgs, _, _, _ = _scan(Path(path))
    topics = [t for t in msgs if t.endswith("/" + suffix)]
    if len(topics) > 1:
        raise RecorderError(f"{path}: several robots recorded {suffix!r}: {topics}")
    try:
        return _decode_all(msgs, topics[0][: -len(suffix) - 1], suffix) if topics else []
    except RecorderError as exc:
        raise RecorderError(f"{path}: {exc}") from exc
