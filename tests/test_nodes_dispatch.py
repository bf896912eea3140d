"""The nodes' fast paths (issue 3, Speed; docs/performance.md): handlers run directly in the
Zenoh callback for ``DIRECT`` keys (still one at a time, counted, an exception surfacing on
the node thread), ``Node.batch`` publishes back to back in order, each node subscribes only to
what its trials read, and the controller skips stale inputs in real time. Real sessions on
loopback; no timing thresholds (the speed itself is measured by bench/, not asserted)."""

from __future__ import annotations

import contextlib
import dataclasses
import threading
from pathlib import Path
from collections.abc import Iterator
from typing import Any

import pytest
import zenoh

from mwomr_hil.msgs import keys
from mwomr_hil.msgs.codec import decode, encode, ns_to_time
from mwomr_hil.msgs.types import (AppliedCommand, FrameTransform, PoseEstimate, Quaternion,
                                  TrialControl, Vector3, WheelCommand)
from mwomr_hil.nodes.controller import ControllerNode
from mwomr_hil.nodes.convert import WORLD, pose3
from mwomr_hil.nodes.estimator import EstimatorNode
from mwomr_hil.nodes.runtime import Node
from mwomr_hil.nodes.trials import load_trials

from nodes_support import endpoint, isolated, robot_id, wait_until, write_experiment


class _Direct(Node):
    NAME = "direct"
    SUBSCRIBES = {keys.CMD: "on_cmd", keys.APPLIED: "on_queued"}
    PUBLISHES = (keys.REF, keys.DIAG, keys.TF)
    DIRECT = frozenset({keys.CMD})

    def __init__(self, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.got: list[tuple[WheelCommand, int]] = []
        self.queued: list[Any] = []
        self.fail = False

    def on_cmd(self, msg: WheelCommand, arrival_ns: int) -> None:
        if self.fail:
            raise RuntimeError("handler failed on purpose")
        self.got.append((msg, threading.get_ident()))

    def on_queued(self, msg: Any, arrival_ns: int) -> None:
        self.queued.append(msg)


def _cmd(seq: int) -> bytes:
    return encode(WheelCommand(timestamp=ns_to_time(1_000 + seq), seq=seq,
                               u=[float(seq), 0.0, 0.0, 0.0]))


@contextlib.contextmanager
def _direct_node() -> Iterator[tuple[_Direct, Any, zenoh.Session, str]]:
    """A _Direct node on one session and a command publisher on another, connected, with
    the first command through (zenoh drops the first ms after a match): (node, publisher,
    the publisher's session, robot id)."""
    robot = robot_id()
    ep = endpoint()
    with isolated(listen=ep).open() as s1, isolated(connect=(ep,)).open() as s2:
        with _Direct(s1, robot) as node:
            pub = s2.declare_publisher(keys.Keys(robot).key(keys.CMD))
            wait_until(lambda: (pub.put(_cmd(0)) or True) and len(node.got) > 0, 10,
                       "the first command through")
            yield node, pub, s2, robot


def test_direct_handler_runs_in_the_zenoh_thread_counted_and_in_order() -> None:
    with _direct_node() as (node, pub, s2, robot):
        for i in range(1, 201):
            pub.put(_cmd(i))
        # nobody calls spin_once: the handler runs in the Zenoh callback
        wait_until(lambda: len([m for m, _ in node.got if m.seq > 0]) == 200, 10,
                   "every command handled")
        seqs = [m.seq for m, _ in node.got if m.seq > 0]
        assert seqs == list(range(1, 201))  # in publisher order
        assert {tid for _, tid in node.got} != {threading.get_ident()}
        assert node.msgs_in[keys.CMD] == len(node.got)
        # a non-direct key still goes through the node thread
        apub = s2.declare_publisher(keys.Keys(robot).key(keys.APPLIED))
        payload = encode(AppliedCommand(timestamp=ns_to_time(1), seq=0, u=[0.0] * 4,
                                        cmd_seq=0, cmd_latency_ns=0))
        wait_until(lambda: (apub.put(payload) or True) and node.spin_once(0.05)
                   and len(node.queued) > 0, 10, "the queued message")


def test_direct_handler_exception_surfaces_on_the_node_thread() -> None:
    with _direct_node() as (node, pub, _, _robot):
        node.fail = True
        pub.put(_cmd(1))
        with pytest.raises(RuntimeError, match="failed on purpose"):
            wait_until(lambda: node.spin_once(0.05) and False, 10, "the re-raised error")


def test_batch_publishes_in_order_with_consecutive_seq_after_the_block() -> None:
    robot = robot_id()
    ep = endpoint()
    k = keys.Keys(robot)
    with isolated(listen=ep).open() as s1, isolated(connect=(ep,)).open() as s2:
        got: list[tuple[str, int]] = []
        lock = threading.Lock()

        def on(sample: zenoh.Sample) -> None:
            sfx = k.suffix(str(sample.key_expr))
            assert sfx is not None
            typ = keys.topic_type(sfx)
            assert typ is not None
            with lock:
                got.append((sfx, decode(typ, sample.payload.to_bytes()).seq))  # type: ignore

        sub = s2.declare_subscriber(k.key("**"), zenoh.handlers.Callback(on, indirect=False))
        with _Direct(s1, robot) as node:
            wait_until(lambda: node.publish_status() or any(s == keys.status("direct")
                                                            for s, _ in got), 10,
                       "the subscriber matched")
            tf = FrameTransform(timestamp=ns_to_time(1), parent_frame_id="world",
                                child_frame_id="base", translation=Vector3(x=0.0, y=0.0, z=0.0),
                                rotation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0), seq=0)
            with node.batch():
                for _ in range(3):
                    node.out[keys.TF].put(tf)
                assert len(node._batched) == 3  # held until the block ends
                with node.batch():  # nested: same batch
                    node.out[keys.TF].put(tf)
            assert node._batched == []
            node.out[keys.TF].put(tf)
            wait_until(lambda: len([s for s, _ in got if s == keys.TF]) == 5, 10,
                       "the five transforms")
            with lock:
                assert [q for s, q in got if s == keys.TF] == [0, 1, 2, 3, 4]
            assert node.msgs_out[keys.TF] == 5
        sub.undeclare()


def _trials(tmp_path: Path, **kw: Any) -> tuple[dict[str, Any], str]:
    robot = robot_id()
    cfg = write_experiment(tmp_path / "exp.yaml", robot=robot, **kw)
    _, trials, robot = load_trials(cfg)
    return trials, robot


@pytest.mark.parametrize("feedback, has, lacks", [("estimate", keys.ESTIMATE, keys.TRUTH),
                                                  ("truth", keys.TRUTH, keys.ESTIMATE)])
def test_controller_subscribes_only_to_the_feedback_it_uses(tmp_path: Path, feedback: str,
                                                            has: str, lacks: str) -> None:
    trials, robot = _trials(tmp_path, feedback=feedback)
    with isolated().open() as s, ControllerNode(s, trials, robot) as node:
        assert has in node.SUBSCRIBES and lacks not in node.SUBSCRIBES
        assert keys.TRIAL_CONTROL in node.SUBSCRIBES
        assert set(ControllerNode.SUBSCRIBES) >= set(node.SUBSCRIBES)  # class left as it was


def test_estimator_subscribes_to_what_its_estimator_reads(tmp_path: Path) -> None:
    trials, robot = _trials(tmp_path)
    # the pass-through reads the pose sensor and the wheel speeds only (nodes.placeholder)
    pt = {n: dataclasses.replace(t, estimator={"type": "passthrough"})
          for n, t in trials.items()}
    with isolated().open() as s, EstimatorNode(s, pt, robot) as node:
        assert set(node.SUBSCRIBES) == {keys.TRIAL_CONTROL, keys.ENCODERS, keys.POSE_SENSOR}
    ekf = {n: dataclasses.replace(t, estimator={"type": "ekf"}) for n, t in trials.items()}
    with isolated().open() as s, EstimatorNode(s, ekf, robot) as node:
        assert set(node.SUBSCRIBES) == set(EstimatorNode.SUBSCRIBES)  # everything it may read


def test_realtime_controller_skips_an_input_that_arrives_stale(tmp_path: Path) -> None:
    trials, robot = _trials(tmp_path, mode="realtime")
    trial = next(iter(trials.values()))
    period = trial.control_period_ns  # 10 ms at 100 Hz
    epoch = 1_000_000_000_000
    with isolated().open() as s, ControllerNode(s, trials, robot) as node:
        node.PEERS = ()  # type: ignore[misc]  # no peers needed to get ready
        node.on_trial_control(TrialControl(timestamp=ns_to_time(epoch), seq=0,
                                           command="prepare", trial=trial.name,
                                           epoch_ns=epoch, digest=""), 0)
        assert node.state == "ready", node.reason
        sent: list[int] = []
        orig = node.out[keys.CMD].put
        node.out[keys.CMD].put = lambda m: (orig(m), sent.append(m.seq))  # type: ignore

        def est(k: int) -> PoseEstimate:
            return PoseEstimate(timestamp=ns_to_time(epoch + k * period), frame_id=WORLD,
                                pose=pose3(0.01, -0.01, 0.0), seq=k, theta=0.0,
                                velocity=[0.0, 0.0, 0.0], covariance=None, estimator="x")

        lag = 300_000  # [ns] arrival - stamp of a timely input
        node.on_estimate(est(0), epoch + lag)
        node.on_estimate(est(1), epoch + period + lag)
        assert sent == [0, 1] and node.deadline_misses == 0
        # a hiccup: steps 2..5 arrive together at t_6 + lag, 0.1 ms apart (a backlog)
        t6 = epoch + 6 * period + lag
        for i, k in enumerate((2, 3, 4, 5)):
            node.on_estimate(est(k), t6 + i * 100_000)
        # step 2: 4 periods late but the first after a gap (not queued behind another): kept;
        # steps 3 (3 periods + 0.1 ms late) and 4 (2 periods + 0.2 ms): queued and more than
        # STALE_PERIODS = 2 late: skipped; step 5 (1 period + 0.3 ms): kept
        assert sent == [0, 1, 2, 3]  # seq of the commands sent (steps 0, 1, 2, 5)
        assert node.deadline_misses == 1 + 2  # step 2's late arrival, two stale skipped
        node.on_estimate(est(6), t6 + period)  # on time again
        assert len(sent) == 5
        # a lasting latency change (or a clock offset between hosts) never stops commands:
        # every later input 5 periods late, but each a period after the last: all kept
        for k in range(7, 12):
            node.on_estimate(est(k), epoch + k * period + lag + 5 * period)
        assert len(sent) == 10
        assert node.state == "running"
