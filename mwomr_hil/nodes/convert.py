"""Pure samples / estimates <-> wire messages (the only place the two meet).

Wire stamps are absolute (``epoch_ns + t_ns``); the pure core works in trial time ``t_ns``.
Both directions are exact: integers stay integers and floats round-trip through JSON
unchanged (:mod:`mwomr_hil.msgs.codec`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..model.kinematics import quaternion_to_yaw, yaw_to_quaternion
from ..msgs import keys
from ..msgs.codec import ns_to_time, time_to_ns
from ..msgs.types import (Imu, LaserScan, Pose, PoseEstimate, PoseInFrame, Quaternion, Vector3,
                          WheelEncoders)
from ..plant.sensors import LidarScan
from .placeholder import Estimate, ImuSample, PoseSample, Sample, WheelSpeedSample

WORLD = "world"
BASE = "base"


def pose3(x: float, y: float, theta: float) -> Pose:
    """foxglove.Pose of a planar pose [m, m, rad] (z = 0, yaw-only quaternion)."""
    qx, qy, qz, qw = yaw_to_quaternion(theta)
    return Pose(position=Vector3(x=x, y=y, z=0.0), orientation=Quaternion(x=qx, y=qy, z=qz, w=qw))


def xytheta(msg: PoseInFrame) -> list[float]:
    """[x, y, theta] of a pose message (theta the exact yaw field, not the quaternion)."""
    p = msg.pose.position
    return [p.x, p.y, msg.theta]


def sample_to_message(sample: Sample, epoch_ns: int) -> tuple[str, object]:
    """A sensor sample -> (key suffix, message)."""
    stamp = ns_to_time(epoch_ns + sample.t_ns)
    if isinstance(sample, WheelSpeedSample):
        ticks = None if sample.ticks is None else [int(c) for c in sample.ticks]
        return keys.ENCODERS, WheelEncoders(timestamp=stamp, seq=0, omega=list(sample.omega),
                                            ticks=ticks)
    if isinstance(sample, LidarScan):  # issue 4: origin = the lidar's mount in 'base'
        mx, my = sample.mount_xy
        return keys.LIDAR, LaserScan(timestamp=stamp, frame_id=BASE,
                                     pose=pose3(float(mx), float(my), float(sample.mount_yaw)),
                                     start_angle=float(sample.angle_min),
                                     end_angle=float(sample.angle_max),
                                     ranges=np.asarray(sample.ranges, dtype=float).tolist(),
                                     intensities=[],
                                     seq=0)
    if isinstance(sample, ImuSample):
        return keys.IMU, Imu(timestamp=stamp, seq=0, gyro_z=sample.gyro_z,
                             accel=list(sample.accel))
    if isinstance(sample, PoseSample):
        x, y, th = sample.pose
        return keys.POSE_SENSOR, PoseInFrame(timestamp=stamp, frame_id=WORLD, pose=pose3(x, y, th),
                                             seq=0, theta=th)
    raise TypeError(f"no message for sample type {type(sample).__name__}")


def message_to_sample(msg: object, epoch_ns: int) -> Sample | None:
    """A sensor message -> sample (None: a message the placeholder has no sample type for)."""
    if isinstance(msg, WheelEncoders):
        w = msg.omega
        tk = None if msg.ticks is None else (msg.ticks[0], msg.ticks[1], msg.ticks[2],
                                              msg.ticks[3])
        return WheelSpeedSample(time_to_ns(msg.timestamp) - epoch_ns, (w[0], w[1], w[2], w[3]),
                                tk)
    if isinstance(msg, LaserScan):  # issue 4; the message carries no range limits
        o = msg.pose.orientation
        return LidarScan(time_to_ns(msg.timestamp) - epoch_ns, msg.start_angle, msg.end_angle,
                         np.array(msg.ranges, dtype=float), 0.0, math.inf,
                         quaternion_to_yaw((o.x, o.y, o.z, o.w)),
                         (msg.pose.position.x, msg.pose.position.y))
    if isinstance(msg, Imu):
        return ImuSample(time_to_ns(msg.timestamp) - epoch_ns, msg.gyro_z,
                         (msg.accel[0], msg.accel[1]))
    if isinstance(msg, PoseInFrame) and type(msg) is PoseInFrame:
        x, y, th = xytheta(msg)
        return PoseSample(time_to_ns(msg.timestamp) - epoch_ns, (x, y, th))
    return None


def _floats(v: Any) -> list[float]:
    """A float array (any shape, row-major) or sequence as a list of Python floats (the same
    values; ``tolist`` is a few times cheaper than converting element by element)."""
    return np.asarray(v, dtype=float).ravel().tolist()


def estimate_to_message(est: Estimate, epoch_ns: int, estimator: str) -> PoseEstimate:
    x, y, th = _floats(est.pose)
    cov = None if est.covariance is None else _floats(est.covariance)
    return PoseEstimate(timestamp=ns_to_time(epoch_ns + est.t_ns), frame_id=WORLD,
                        pose=pose3(x, y, th), seq=0, theta=th,
                        velocity=_floats(est.velocity), covariance=cov,
                        estimator=estimator)


def truth_messages(stamp_ns: int, twin: "object") -> tuple["TruePose", "FrameTransform"]:
    """Ground truth of a twin at ``stamp_ns``: ``truth/pose`` and the ``tf`` world -> base.

    One builder for the twin node and the twin behind the bridge (the MCU emulator node)."""
    from ..msgs.types import FrameTransform, TruePose
    x, y, th = twin.pose_tuple()  # type: ignore[attr-defined]
    stamp = ns_to_time(stamp_ns)
    pose = pose3(x, y, th)
    truth = TruePose(timestamp=stamp, frame_id=WORLD, pose=pose, seq=0, theta=th,
                     velocity=list(twin.velocity_tuple()),  # type: ignore[attr-defined]
                     omega=list(twin.omega_tuple()))  # type: ignore[attr-defined]
    q = pose.orientation
    tf = FrameTransform(timestamp=stamp, parent_frame_id=WORLD, child_frame_id=BASE,
                        translation=Vector3(x=x, y=y, z=0.0),
                        rotation=Quaternion(x=q.x, y=q.y, z=q.z, w=q.w), seq=0)
    return truth, tf
