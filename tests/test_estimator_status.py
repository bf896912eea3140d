"""The estimator node's status carries its algorithm's health (mwomr_hil/nodes/estimator.py,
docs/estimation.md section 6): messages that decode but make no sense to the estimator are
dropped and counted by the algorithm (its ``health()``), and ``status/estimator`` publishes
those counts as ``algo.<key>``, for every estimator type, over the last prepared trial and
still after it ends. A real estimator node process on a real Zenoh session; this test plays
the manager (``trial/control``), the twin (the sensor messages) and the twin's and
controller's liveliness tokens."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from mwomr_hil.model.kinematics import wheel_to_global

from mwomr_hil.msgs import keys
from mwomr_hil.msgs.codec import encode, ns_to_time
from mwomr_hil.msgs.types import (Imu, LaserScan, NodeStatus, PoseInFrame, TrialControl,
                                  WheelEncoders)
from mwomr_hil.nodes.convert import BASE, WORLD, pose3
from mwomr_hil.nodes.estimator import HEALTH_PREFIX
from mwomr_hil.nodes.placeholder import (ImuSample, PassThroughEstimator, PoseSample,
                                         WheelSpeedSample)
from mwomr_hil.nodes.trials import load_trials, trial_digest

from nodes_support import Procs, Watcher, endpoint, isolated, log_of, robot_id, wait_until, \
    write_experiment

EPOCH = 1_000_000_000_000  # [ns] the trial's epoch (any: the stamps below are relative to it)
MS = 1_000_000  # [ns]


def scan(t_ns: int, ranges: list[float], start: float, end: float) -> LaserScan:
    return LaserScan(timestamp=ns_to_time(EPOCH + t_ns), frame_id=BASE, pose=pose3(0, 0, 0),
                     start_angle=start, end_angle=end, ranges=ranges, intensities=[], seq=0)


def encoders(t_ns: int, omega: list[float]) -> WheelEncoders:
    return WheelEncoders(timestamp=ns_to_time(EPOCH + t_ns), seq=0, omega=omega, ticks=None)


def imu(t_ns: int) -> Imu:
    return Imu(timestamp=ns_to_time(EPOCH + t_ns), seq=0, gyro_z=0.0, accel=[0.0, 0.0])


def pose(t_ns: int) -> PoseInFrame:
    return PoseInFrame(timestamp=ns_to_time(EPOCH + t_ns), frame_id=WORLD, pose=pose3(0, 0, 0),
                       seq=0, theta=0.0)


#: per estimator type: the messages sent (key, message) and the health they must give,
#: derived from the estimators' code
CASES = {
    # EkfEstimator.on_scan (estimation/estimator.py): a bearing increment of 0 is bad
    # geometry; LidarScan.angle_increment is 0 for 0 or 1 beams, and for start == end;
    # on_encoders: |omega| above EstimatorConfig.odom max_wheel_speed (200 rad/s) is
    # implausible. Each counted as received, invalid and invalid.<why>
    "ekf": ([(keys.LIDAR, scan(10 * MS, [], 0.0, 1.0)),  # empty ranges
             (keys.LIDAR, scan(20 * MS, [1.0], 0.0, 1.0)),  # one beam
             (keys.LIDAR, scan(30 * MS, [1.0, 1.0, 1.0], 0.5, 0.5)),  # start == end
             (keys.ENCODERS, encoders(10 * MS, [1e308, 1e308, 1e308, 1e308]))],
            {"lidar.received": 3, "lidar.invalid": 3, "lidar.invalid.geometry": 3,
             "encoders.received": 1, "encoders.invalid": 1,
             "encoders.invalid.implausible_speed": 1}),
    # OdometryEstimator._on_encoders / _on_imu (estimation/odometry.py): a sample not newer
    # than the last one of its sensor is out of order. The 20 ms pair makes a step's
    # estimate; with the gyro heading its encoder interval needs no holding
    "odometry": ([(keys.ENCODERS, encoders(20 * MS, [1.0, 1.0, 1.0, 1.0])),
                  (keys.IMU, imu(20 * MS)),
                  (keys.ENCODERS, encoders(10 * MS, [1.0, 1.0, 1.0, 1.0])),
                  (keys.IMU, imu(10 * MS))],
                 {"encoders.received": 2, "encoders.out_of_order": 1, "imu.received": 2,
                  "imu.out_of_order": 1}),
    # PassThroughEstimator (nodes/placeholder.py): poses of 17 stamps without wheel speeds
    # overflow its PENDING = 16 unmatched samples (the oldest dropped), and a second pose of
    # the last stamp replaces the first
    "passthrough": ([(keys.POSE_SENSOR, pose(k * 10 * MS)) for k in range(1, 18)]
                    + [(keys.POSE_SENSOR, pose(17 * 10 * MS))],
                    {"pose_sensor.received": 18, "pose_sensor.unmatched_dropped": 1,
                     "pose_sensor.duplicate": 1}),
}


def algo(st: NodeStatus | None) -> dict[str, int]:
    """The algorithm's counters of a status, without the prefix."""
    if st is None:
        return {}
    return {k[len(HEALTH_PREFIX):]: v for k, v in st.counters.items()
            if k.startswith(HEALTH_PREFIX)}


@pytest.mark.parametrize("kind", sorted(CASES))
def test_estimator_status_counts_what_its_algorithm_dropped(tmp_path: Path, procs: Procs,
                                                            kind: str) -> None:
    messages, want = CASES[kind]
    robot = robot_id()
    cfg = write_experiment(tmp_path / "exp.yaml", robot=robot)
    with cfg.open("a") as f:
        f.write(f"estimator: {{type: {kind}}}\n")
    _, trials, _ = load_trials(cfg)
    trial = next(iter(trials.values()))
    ep = endpoint()
    p = procs.start_node("estimator", cfg, isolated(connect=(ep,)))
    with isolated(listen=ep).open() as s:
        k = keys.Keys(robot)
        w = Watcher(s, robot)  # status/*: only the estimator node runs here
        tokens = [s.liveliness().declare_token(k.key(keys.alive(n)))
                  for n in ("twin", "controller")]
        pubs = {sfx: s.declare_publisher(k.key(sfx)) for sfx in {m[0] for m in messages}}
        ctl = s.declare_publisher(k.key(keys.TRIAL_CONTROL))
        seq = iter(range(10_000))

        def control(command: str) -> None:
            ctl.put(encode(TrialControl(timestamp=ns_to_time(time.time_ns()), seq=next(seq),
                                        command=command, trial=trial.name,  # type: ignore
                                        epoch_ns=EPOCH, digest=trial_digest(trial))))

        def prepared() -> bool:  # prepare, repeated until ready (as the manager does)
            if w.state() in ("ready", "faulted"):
                return True
            control("prepare")
            return False

        try:
            wait_until(lambda: "estimator" in w.alive or p.poll() is not None, 30,
                       "the estimator's token")
            wait_until(prepared, 30, "the estimator ready", step_s=0.3)
            assert w.state() == "ready", (w.last(), log_of(p))
            assert algo(w.last()) == {}  # nothing counted yet
            for sfx, msg in messages:
                pubs[sfx].put(encode(msg))
            # the status goes out every second (health_period_s): wait for one with them all
            wait_until(lambda: algo(w.last()) == want, 20, f"{want} in status/estimator")
            st = w.last()
            assert st is not None and st.state == "running", st  # it took the inputs
            assert st.decode_errors == {}  # they all decoded: only the algorithm saw them
            assert sum(st.msgs_in.get(sfx, 0) for sfx in pubs) == len(messages)
            assert any(c.startswith("handler_ns.") for c in st.counters)  # the node's own too
            # the trial's final status keeps them (what the recorder stores) ...
            control("stop")
            wait_until(lambda: w.state() == "idle", 20, "idle after stop")
            assert algo(w.last()) == want
            # ... until the next prepare builds the algorithm anew
            wait_until(prepared, 30, "ready again", step_s=0.3)
            assert w.state() == "ready" and algo(w.last()) == {}, w.last()
        finally:
            for x in (*tokens, *pubs.values(), ctl, *w._subs):
                x.undeclare()
        assert p.poll() is None, log_of(p)
        assert procs.stop(p) == 0, log_of(p)


def test_passthrough_health_counts_and_leaves_its_estimates_alone() -> None:
    """The pass-through's new counters only count: the same estimates as before, one per
    matched pose + wheel speeds pair (in either order), none for the others."""
    e = PassThroughEstimator()
    w = (1.0, 2.0, 3.0, 4.0)
    assert e.update(PoseSample(5, (0.1, 0.2, 0.3))) is None
    assert e.update(ImuSample(5, 0.0, (0.0, 0.0))) is None
    est = e.update(WheelSpeedSample(5, w))
    assert est is not None and est.t_ns == 5
    np.testing.assert_array_equal(est.pose, [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(est.velocity, wheel_to_global(np.array(w), 0.3, e.robot))
    assert e.health() == {"pose_sensor.received": 1, "imu.ignored": 1,
                          "encoders.received": 1}
    e.reset()
    assert e.health() == {}
