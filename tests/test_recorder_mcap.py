"""MCAP recorder (architecture.md sections 3, 8, 9): one channel per key with its jsonschema
schema, every message kept with its seq, malformed payloads dropped and counted, chunks flushed
on a timer so that a killed recorder leaves a readable file."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from mwomr_hil.experiment.recorder import Recorder, RecorderError, _scan, read_trial
from mwomr_hil.msgs import keys
from mwomr_hil.msgs.codec import decode, encode, json_schema, ns_to_time, time_to_ns
from mwomr_hil.msgs.types import SCHEMA_NAMES, WheelCommand

from nodes_support import Procs, endpoint, isolated, linked_sessions, robot_id, wait_until
from test_msgs_schema import examples

N = 40  # messages per key


def _concrete(suffix: str) -> str:
    return suffix.replace("*", "twin")


def test_every_key_recorded_with_schema_counts_and_seq(tmp_path: Path) -> None:
    robot = robot_id()
    path = tmp_path / "rec.mcap"
    ex = examples()
    k = keys.Keys(robot)
    with linked_sessions() as (s1, s2):
        rec = Recorder(s1, robot, path).start()
        rec.add_metadata("mwomr.test", {"hello": "world"})
        pubs = {sfx: s2.declare_publisher(k.key(_concrete(sfx))) for sfx in keys.TOPICS}
        wait_until(lambda: all(p.matching_status for p in pubs.values()), 10,
                   "the recorder's subscription")
        # zenoh drops what is put in the first milliseconds after a subscription matches:
        # probe until the recorder demonstrably receives, on another key
        probe = s2.declare_publisher(k.key("probe"))
        wait_until(lambda: (probe.put(b"{}") or True) and bool(rec.stats()["unknown"]), 10,
                   "the recorder to receive", step_s=0.01)
        # valid for its schema (sec has no upper bound) but past a uint64 MCAP time: it used
        # to kill the writer thread, and nothing after it was recorded
        pubs[keys.CMD].put(b'{"timestamp":{"sec":20000000000,"nsec":0},"seq":98,'
                           b'"u":[0,0,0,0]}')
        sent: dict[str, list[Any]] = {}
        for sfx, typ in keys.TOPICS.items():
            for i in range(N):
                msg = ex[typ]
                msg.seq = i
                msg.timestamp = ns_to_time(1_700_000_000_000_000_000 + i * 10_000_000)
                pubs[sfx].put(encode(msg))
                sent.setdefault(_concrete(sfx), []).append(decode(typ, encode(msg)))
        pubs[keys.CMD].put(b'{"timestamp":{"sec":1,"nsec":2},"seq":99,"u":[1,2]}')  # bad
        wait_until(lambda: all(rec.count(_concrete(sfx)) == N for sfx in keys.TOPICS)
                   and sum(rec.stats()["decode_errors"].values()) == 2, 20,
                   "every message to be written")
        rec.close({"faulted": ""})
        rec.close()  # safe twice

    with open(path, "rb") as fh:  # the seeking reader: the file is finished, with a summary
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == {k.key(_concrete(sfx)) for sfx in keys.TOPICS}
        for sfx, typ in keys.TOPICS.items():
            ch = channels[k.key(_concrete(sfx))]
            schema = summary.schemas[ch.schema_id]
            assert ch.message_encoding == "json"
            assert schema.encoding == "jsonschema" and schema.name == SCHEMA_NAMES[typ]
            assert json.loads(schema.data) == json_schema(typ)
            assert summary.statistics.channel_message_counts[ch.id] == N
        got: dict[str, list[Any]] = {}
        for schema, channel, message in reader.iter_messages():
            sfx = channel.topic[len(k.prefix) + 1:]
            m = decode(keys.topic_type(sfx), message.data)  # type: ignore[arg-type]
            assert message.sequence == m.seq
            assert message.publish_time == time_to_ns(m.timestamp)
            assert message.log_time > 1_600_000_000 * 10**9  # receive time, wall clock [ns]
            got.setdefault(sfx, []).append(m)
        assert got == sent  # every message, in order, unchanged
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert meta["mwomr.test"] == {"hello": "world"}
    stats = json.loads(meta["mwomr.outcome"]["recorder_json"])
    assert stats["decode_errors"] == {keys.CMD: 2}  # the malformed one and the far future
    assert set(stats["unknown"]) == {"probe"}  # a key with no declared type: counted, not kept
    assert stats["seq_gaps"] == {}
    assert all(stats["last_seq"][_concrete(s)] == N - 1 for s in keys.TOPICS)


RECORDER_SCRIPT = textwrap.dedent("""
    import sys, time
    from mwomr_hil.experiment.recorder import Recorder
    from mwomr_hil.nodes.runtime import ZenohOptions
    robot, path, ep = sys.argv[1:4]
    with ZenohOptions(mode="peer", listen=(ep,), multicast_scouting=False).open() as s:
        rec = Recorder(s, robot, path, flush_period_s=0.2).start()
        print("recording", flush=True)
        time.sleep(120)
""")


def test_killed_recorder_leaves_a_file_readable_by_linear_scan(tmp_path: Path,
                                                               procs: Procs) -> None:
    robot = robot_id()
    ep = endpoint()
    path = tmp_path / "crash.mcap"
    p = procs.start([sys.executable, "-c", RECORDER_SCRIPT, robot, str(path), ep], "recorder")
    k = keys.Keys(robot)
    seq = 0

    def put() -> None:
        nonlocal seq
        pub.put(encode(WheelCommand(timestamp=ns_to_time(10**18 + seq), seq=seq,
                                    u=[0.1 * seq, 0.0, 0.0, 1.0])))
        seq += 1

    def in_file() -> list[int]:
        try:
            msgs, _, _, _ = _scan(path)
        except RecorderError:  # not even the first chunk yet
            return []
        return [decode(WheelCommand, d).seq for _, d in msgs.get(k.key(keys.CMD), [])]

    with isolated(connect=(ep,)).open() as s:
        pub = s.declare_publisher(k.key(keys.CMD))
        # warm up until the recorder demonstrably receives (zenoh drops what is put in the
        # first milliseconds after a new subscription matches), then send a batch of 200
        wait_until(lambda: (put() or True) and bool(in_file()) or p.poll() is not None, 30,
                   "the recorder to record", step_s=0.05)
        first, batch = seq, range(seq, seq + 200)
        for _ in batch:
            put()
        # the timer flush (0.2 s here, 1 s by default) puts them in the file without close()
        wait_until(lambda: batch[-1] in in_file(), 30, "the periodic chunk flush")
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=10)
    msgs, meta, _, complete = _scan(path)
    assert not complete  # no footer: only a linear scan reads it
    seqs = [decode(WheelCommand, d).seq for _, d in msgs[k.key(keys.CMD)]]
    assert seqs == list(range(seqs[0], batch[-1] + 1))  # no gap, nothing lost
    assert seqs[0] < first
    with pytest.raises(RecorderError, match="no 'mwomr.trial' metadata"):
        read_trial(path)


def test_read_trial_errors_name_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"definitely not mcap")
    with pytest.raises(RecorderError, match="bad.mcap: not a readable MCAP file"):
        read_trial(bad)
    with pytest.raises(RecorderError, match="no such file"):
        read_trial(tmp_path / "none.mcap")
    out = subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "report", str(bad), "--out",
                          str(tmp_path / "r")], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "bad.mcap" in out.stderr


def test_handler_times_are_the_trials_status_deltas() -> None:
    """recorder._handler_times: per node and key, the last recorded status minus the first
    (a node's counters span its life). Hand calculation: the estimator handled 10 -> 310
    encoder messages in 1.0 -> 4.0 ms of handler time (300 messages, 3 ms); trial/control is
    left out; a node whose pid changed (restarted) and one with a single status are left
    out; a key with no new message is left out."""
    from mwomr_hil.experiment.recorder import _handler_times
    from mwomr_hil.msgs.types import NodeStatus

    def st(node: str, pid: int, n: dict[str, int], ns: dict[str, int]) -> bytes:
        return encode(NodeStatus(
            timestamp=ns_to_time(1), seq=0, node=node, state="idle", trial="t", reason="",
            msgs_in=n, msgs_out={}, decode_errors={}, deadline_misses=0, pid=pid,
            counters={"fault.x": 3, **{f"handler_ns.{k}": v for k, v in ns.items()}}))
    enc, imu, ctl = keys.ENCODERS, keys.IMU, keys.TRIAL_CONTROL
    pre = "mwomr/r"
    msgs = {
        f"{pre}/status/estimator": [
            (1, st("estimator", 7, {enc: 10, imu: 5, ctl: 2}, {enc: 1_000_000, imu: 9, ctl: 5})),
            (2, st("estimator", 7, {enc: 100, imu: 5, ctl: 3}, {enc: 2_000_000, imu: 9, ctl: 6})),
            (3, st("estimator", 7, {enc: 310, imu: 5, ctl: 4}, {enc: 4_000_000, imu: 9, ctl: 8}))],
        f"{pre}/status/twin": [(1, st("twin", 8, {keys.CMD: 1}, {keys.CMD: 10})),
                               (2, st("twin", 9, {keys.CMD: 5}, {keys.CMD: 50}))],
        f"{pre}/status/controller": [(1, st("controller", 6, {keys.ESTIMATE: 4},
                                            {keys.ESTIMATE: 40}))],
        f"{pre}/{enc}": [(1, b"{}")],
    }
    assert _handler_times(msgs, pre) == {"estimator": {enc: {"messages": 300,
                                                             "ns": 3_000_000}}}
