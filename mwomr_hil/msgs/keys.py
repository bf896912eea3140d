"""Every Zenoh key expression, declared once (architecture.md section 2).

All keys live under ``mwomr/<robot>/`` so several robots share one Zenoh network; a key is
``mwomr/<robot>/<suffix>``. :data:`TOPICS` maps each suffix to its one message type; the
recorder, the nodes and the tests all read it from here.

=====================  ===================  =====================================================
suffix                 publisher            message
=====================  ===================  =====================================================
sensors/encoders       twin / bridge        WheelEncoders: 4 wheel speeds [rad/s]
sensors/imu            twin / bridge        Imu: gyro z [rad/s], accel x_b, y_b [m/s^2]
sensors/lidar          twin / lidar driver  LaserScan (foxglove.LaserScan)
sensors/pose           twin / localiser     PoseInFrame (foxglove.PoseInFrame)
state/estimate         estimator            PoseEstimate: pose, velocity, covariance
ref/pose               controller           ReferencePose: P_d, Pdot_d, Pddot_d it tracked
cmd/wheels             controller           WheelCommand: 4 voltages [V], stamped with the state
cmd/applied            twin / bridge        AppliedCommand: voltages after the limit, deadman
diag/controller        controller           ControllerDiag: s, k_hat, phase, u_eq, u_bf ...
truth/pose             twin                 TruePose: ground truth (twin only)
clock                  twin / bridge        Clock: the step's sensor data are out
tf                     twin                 FrameTransform world -> base (foxglove)
log                    every node           Log (foxglove.Log)
status/<node>          every node           NodeStatus: health, state, counters
trial/control          manager              TrialControl: prepare / start / stop
alive/<node>           every node           liveliness token (no messages)
bridge/can             bridge (can_record)  CanFrames: batches of the CAN frames sent / received
=====================  ===================  =====================================================
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import msgspec

from . import types as t

PREFIX = "mwomr"

ENCODERS = "sensors/encoders"
IMU = "sensors/imu"
LIDAR = "sensors/lidar"
POSE_SENSOR = "sensors/pose"
ESTIMATE = "state/estimate"
REF = "ref/pose"
CMD = "cmd/wheels"
APPLIED = "cmd/applied"
DIAG = "diag/controller"
TRUTH = "truth/pose"
CLOCK = "clock"
TF = "tf"
LOG = "log"
STATUS = "status"  # status/<node>
TRIAL_CONTROL = "trial/control"
ALIVE = "alive"  # alive/<node>: liveliness tokens only
BRIDGE_CAN = "bridge/can"  # the bridge's CAN traffic (--can-record), batches

#: key suffix -> message type (``status/*`` stands for every ``status/<node>``)
TOPICS: dict[str, type[msgspec.Struct]] = {
    ENCODERS: t.WheelEncoders,
    IMU: t.Imu,
    LIDAR: t.LaserScan,
    POSE_SENSOR: t.PoseInFrame,
    ESTIMATE: t.PoseEstimate,
    REF: t.ReferencePose,
    CMD: t.WheelCommand,
    APPLIED: t.AppliedCommand,
    DIAG: t.ControllerDiag,
    TRUTH: t.TruePose,
    CLOCK: t.Clock,
    TF: t.FrameTransform,
    LOG: t.Log,
    STATUS + "/*": t.NodeStatus,
    TRIAL_CONTROL: t.TrialControl,
    BRIDGE_CAN: t.CanFrames,
}

_ID = re.compile(r"[A-Za-z0-9_-]+")


def check_id(what: str, value: str) -> str:
    """A robot id or node name must be one key chunk: letters, digits, '_' or '-'."""
    if not isinstance(value, str) or not _ID.fullmatch(value):
        raise ValueError(f"{what} {value!r} is not a valid Zenoh key chunk: use letters, digits, "
                         "'_' and '-' only (e.g. 'mwomr0')")
    return value


def status(node: str) -> str:
    """Suffix ``status/<node>``."""
    return f"{STATUS}/{check_id('node name', node)}"


def alive(node: str) -> str:
    """Suffix ``alive/<node>`` of a node's liveliness token."""
    return f"{ALIVE}/{check_id('node name', node)}"


@dataclass(frozen=True)
class Keys:
    """Full key expressions of one robot: ``Keys('mwomr0').key(CMD) == 'mwomr/mwomr0/cmd/wheels'``."""

    robot: str = "mwomr0"

    def __post_init__(self) -> None:
        check_id("robot id", self.robot)

    @property
    def prefix(self) -> str:
        return f"{PREFIX}/{self.robot}"

    def key(self, suffix: str) -> str:
        return f"{self.prefix}/{suffix}"

    @property
    def all(self) -> str:
        """``mwomr/<robot>/**``: every message of this robot (what the recorder records)."""
        return f"{self.prefix}/**"

    @property
    def alive_all(self) -> str:
        """``mwomr/<robot>/alive/*``: every node's liveliness token."""
        return f"{self.prefix}/{ALIVE}/*"

    def suffix(self, key: str) -> str | None:
        """Inverse of :meth:`key`; None if ``key`` is not under this robot's prefix."""
        p = self.prefix + "/"
        return key[len(p):] if key.startswith(p) else None


def topic_type(suffix: str) -> type[msgspec.Struct] | None:
    """Message type of a key suffix (``status/<node>`` included); None if unknown."""
    typ = TOPICS.get(suffix)
    if typ is None and suffix.startswith(STATUS + "/") and suffix.count("/") == 1:
        typ = TOPICS[STATUS + "/*"]
    return typ
