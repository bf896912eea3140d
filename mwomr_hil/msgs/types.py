"""Every message on the wire, defined once (architecture.md section 3, style.md item 1).

Each type is a :class:`msgspec.Struct`; JSON is the wire format and exactly what the MCAP log
holds. Every field carries its unit in its schema description (``[V]``, ``[rad/s]``, ``[ns]``),
so the units show in the JSON Schema that is stored beside this module
(``mwomr_hil/msgs/schemas/``) and registered in every MCAP file.

Where Foxglove knows the concept the type has Foxglove's well-known *name and shape*
(``foxglove.PoseInFrame``, ``foxglove.FrameTransform``, ``foxglove.LaserScan``, ``foxglove.Log``;
times as ``{sec, nsec}``); the Foxglove schemas allow extra properties, and ours add ``seq``
and, for poses, the exact yaw ``theta`` (so metrics never go through a quaternion) and
velocities. Other types are named ``mwomr.*``.

Conventions
-----------
* ``timestamp`` is the time the data refers to (the sensor sample time for measurements and
  everything computed from them: an estimate, the command computed from it and the reference it
  tracked carry the stamp of the sensor sample they came from). Internally stamps are integer
  nanoseconds since the Unix epoch (:func:`mwomr_hil.msgs.codec.time_to_ns`); trial time is
  ``(stamp_ns - epoch_ns) / 1e9`` with ``epoch_ns`` from :class:`TrialControl`.
* ``seq`` counts the messages one publisher has sent on one key, from 0 with no gaps; a reader
  knows how many were sent from the last ``seq``.
* Frames: ``world`` is the paper's global frame (x, y, theta of spec section 1); ``base`` is the
  paper's body frame (x_b to the robot's right, y_b forward). Yaw ``theta`` is continuous (not
  wrapped); the orientation quaternion is ``(0, 0, sin(theta/2), cos(theta/2))``.
* Decoding is strict (unknown fields, wrong types, wrong vector lengths, ``null`` for NaN are
  errors): see :mod:`mwomr_hil.msgs.codec`.

Bump :data:`VERSION` on any change to a message; the version is stored with every schema.
"""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec
from msgspec import Meta

#: Version of this message set (stored in every MCAP channel's metadata and schema).
VERSION = 2

_STRUCT = {"forbid_unknown_fields": True, "kw_only": True}

# ---------------------------------------------------------------------------- field shorthands
_Int = Annotated[int, Meta(ge=0)]
Seq = Annotated[int, Meta(ge=0, description="publisher's message counter on this key, from 0 "
                                            "with no gaps [-]")]
Vec3 = Annotated[list[float], Meta(min_length=3, max_length=3)]
Vec4 = Annotated[list[float], Meta(min_length=4, max_length=4)]


def _f(desc: str) -> Meta:
    return Meta(description=desc)


# ---------------------------------------------------------------------- Foxglove building blocks
class Time(msgspec.Struct, **_STRUCT):
    """Foxglove ``time``: seconds and nanoseconds since the Unix epoch."""

    sec: Annotated[int, Meta(ge=0, description="[s]")]
    nsec: Annotated[int, Meta(ge=0, le=999_999_999, description="[ns]")]


class Vector3(msgspec.Struct, **_STRUCT):
    """``foxglove.Vector3``."""

    x: Annotated[float, _f("[m]")]
    y: Annotated[float, _f("[m]")]
    z: Annotated[float, _f("[m]")]


class Quaternion(msgspec.Struct, **_STRUCT):
    """``foxglove.Quaternion`` (x, y, z, w)."""

    x: Annotated[float, _f("[-]")]
    y: Annotated[float, _f("[-]")]
    z: Annotated[float, _f("[-]")]
    w: Annotated[float, _f("[-]")]


class Pose(msgspec.Struct, **_STRUCT):
    """``foxglove.Pose``."""

    position: Annotated[Vector3, _f("[m]")]
    orientation: Annotated[Quaternion, _f("yaw about z: (0, 0, sin(theta/2), cos(theta/2))")]


# -------------------------------------------------------------------------------------- poses
class PoseInFrame(msgspec.Struct, **_STRUCT):
    """``foxglove.PoseInFrame`` + ``seq`` and the exact yaw. Key ``sensors/pose`` (a pose
    sensor: motion capture, or a lidar localiser's output)."""

    timestamp: Annotated[Time, _f("sample time")]
    frame_id: Annotated[str, _f("frame of the pose: 'world'")]
    pose: Annotated[Pose, _f("pose of 'base' in frame_id [m]")]
    seq: Seq
    theta: Annotated[float, _f("[rad] yaw of the body x axis (the robot's right) from world X, "
                               "counter-clockwise, continuous (spec section 1)")]


class PoseEstimate(PoseInFrame, **_STRUCT):
    """An estimator's output (key ``state/estimate``), ``foxglove.PoseInFrame``-shaped."""

    velocity: Annotated[Vec3, _f("[m/s, m/s, rad/s] Pdot = [xdot, ydot, thetadot], world frame")]
    covariance: Annotated[list[float], Meta(
        min_length=9, max_length=9,
        description="[m^2, m^2 rad, rad^2] 3x3 covariance of (x, y, theta), row-major")] | None = None
    estimator: Annotated[str, _f("algorithm name, e.g. 'passthrough'")] = ""


class TruePose(PoseInFrame, **_STRUCT):
    """The twin's ground truth (key ``truth/pose``, twin only), ``foxglove.PoseInFrame``-shaped."""

    velocity: Annotated[Vec3, _f("[m/s, m/s, rad/s] true Pdot, world frame, Eq. (7)")]
    omega: Annotated[Vec4, _f("[rad/s] true wheel speeds, wheels 1..4 (spec section 1)")]


class ReferencePose(PoseInFrame, **_STRUCT):
    """The reference the controller tracked at ``timestamp`` (key ``ref/pose``)."""

    velocity: Annotated[Vec3, _f("[m/s, m/s, rad/s] Pdot_d, world frame")]
    acceleration: Annotated[Vec3, _f("[m/s^2, m/s^2, rad/s^2] Pddot_d, world frame")]


# ------------------------------------------------------------------------------------ sensors
class WheelEncoders(msgspec.Struct, **_STRUCT):
    """Wheel speeds (key ``sensors/encoders``), ``mwomr.WheelEncoders``."""

    timestamp: Annotated[Time, _f("sample time")]
    seq: Seq
    omega: Annotated[Vec4, _f("[rad/s] wheel speeds, wheels 1..4, > 0 rolls the wheel forward")]
    ticks: Annotated[list[int], Meta(
        min_length=4, max_length=4,
        description="[counts] cumulative encoder counts, wheels 1..4 (hardware only)")] | None = None


class Imu(msgspec.Struct, **_STRUCT):
    """Planar IMU (key ``sensors/imu``), ``mwomr.Imu``; body frame ``base``."""

    timestamp: Annotated[Time, _f("sample time")]
    seq: Seq
    gyro_z: Annotated[float, _f("[rad/s] yaw rate thetadot")]
    accel: Annotated[list[float], Meta(
        min_length=2, max_length=2,
        description="[m/s^2] specific force along x_b (right), y_b (forward)")]


class LaserScan(msgspec.Struct, **_STRUCT):
    """``foxglove.LaserScan`` + ``seq`` (key ``sensors/lidar``)."""

    timestamp: Annotated[Time, _f("sample time")]
    frame_id: Annotated[str, _f("frame of the scan origin, e.g. 'base'")]
    pose: Annotated[Pose, _f("origin of the scan in frame_id [m]")]
    start_angle: Annotated[float, _f("[rad] bearing of the first range")]
    end_angle: Annotated[float, _f("[rad] bearing of the last range")]
    ranges: Annotated[list[float], _f("[m] ranges at equally spaced bearings")]
    intensities: Annotated[list[float], _f("[-] intensity per range (may be empty)")]
    seq: Seq


# ------------------------------------------------------------------------------ command path
class WheelCommand(msgspec.Struct, **_STRUCT):
    """The controller's output (key ``cmd/wheels``), ``mwomr.WheelCommand``.

    ``timestamp`` is the stamp of the state it was computed from: in lockstep the twin waits
    for the command stamped with its current step.
    """

    timestamp: Annotated[Time, _f("stamp of the state the command was computed from")]
    seq: Seq
    u: Annotated[Vec4, _f("[V] motor voltages u = u_eq + u_bf, wheels 1..4, before the "
                          "actuator limit (Eq. 34)")]


class AppliedCommand(msgspec.Struct, **_STRUCT):
    """What the actuator applied (key ``cmd/applied``, twin or bridge), ``mwomr.AppliedCommand``.

    ``u`` is held over ``[timestamp, next timestamp)``.
    """

    timestamp: Annotated[Time, _f("start of the interval over which u is held")]
    seq: Seq
    u: Annotated[Vec4, _f("[V] applied voltages after the limit |u| <= u_max, wheels 1..4")]
    cmd_seq: Annotated[int, Meta(ge=-1, description="[-] seq of the WheelCommand applied, "
                                                    "-1 none (deadman, before the first)")]
    cmd_latency_ns: Annotated[int, Meta(ge=-1, description=(
        "[ns] wall-clock arrival time of that command minus, in real time, its stamp (the "
        "sensor sample time), in lockstep the time the step's sensors were published; -1 n/a"))]
    deadman: Annotated[bool, _f("motors zeroed because no command arrived within the deadman "
                                "timeout")] = False
    since_cmd_ns: Annotated[int, Meta(ge=-1, description="[ns] time since the last command "
                                                         "arrived (wall clock), -1 none yet")] = -1


class ControllerDiag(msgspec.Struct, **_STRUCT):
    """Controller internals per step (key ``diag/controller``), ``mwomr.ControllerDiag``."""

    timestamp: Annotated[Time, _f("stamp of the state the step used")]
    seq: Seq
    controller: Annotated[str, _f("registry name, e.g. 'bfanftsmc'")]
    s: Annotated[Vec3, _f("[m, m, rad] sliding variable per axis x, y, theta (Eq. 23)")]
    k_hat: Annotated[Vec3, _f("[-] switching gain per axis (Eqs. 31-33, or fixed)")]
    phase: Annotated[list[int], Meta(min_length=3, max_length=3,
                                     description="[-] 0 fixed gain, 1 integral law (31), "
                                                 "2 barrier law (32), per axis")]
    u_eq: Annotated[Vec4, _f("[V] equivalent control (Eqs. 27-28)")]
    u_bf: Annotated[Vec4, _f("[V] reaching control (Eqs. 29-30)")]
    e: Annotated[Vec3, _f("[m, m, rad] tracking error P - P_d, e3 wrapped to (-pi, pi]")]
    edot: Annotated[Vec3, _f("[m/s, m/s, rad/s] Pdot - Pdot_d")]
    saturated: Annotated[list[bool], Meta(min_length=4, max_length=4,
                                          description="|u| >= u_max, wheels 1..4")]
    feedback: Annotated[str, _f("which pose fed the controller: 'estimate' or 'truth'")]
    events: Annotated[list[str], _f("e.g. 'non-finite gain replaced'")] = []
    compute_ns: Annotated[int, Meta(ge=0, description="[ns] wall time of the control step")] = 0


# --------------------------------------------------------------------------- motor-driver bus
class CanFrame(msgspec.Struct, **_STRUCT):
    """One CAN frame the bridge sent or received (inside :class:`CanFrames`)."""

    t_ns: Annotated[_Int, _f("[ns] host wall clock (Unix epoch) when the bridge sent the frame "
                             "or took it from the bus: the clock of the MCAP log_time")]
    id: Annotated[_Int, _f("[-] arbitration id (11-bit for the protocol's frames)")]
    extended: Annotated[bool, _f("29-bit (extended) arbitration id")]
    rx: Annotated[bool, _f("received from the bus (true) or sent by the bridge (false)")]
    dlc: Annotated[int, Meta(ge=0, le=64, description="[bytes] data length")]
    data: Annotated[str, _f("data bytes as lower-case hex, two digits per byte")]
    error: Annotated[bool, _f("a CAN error frame (reported by the interface)")] = False
    name: Annotated[str, _f("DBC message name (drivers/mwomr_stm32.dbc), '' if not in it")] = ""


class CanFrames(msgspec.Struct, **_STRUCT):
    """A batch of the motor-driver bus traffic (key ``bridge/can``, the bridge with
    ``--can-record`` / ``plant.bridge.can_record``), ``mwomr.CanFrames``: every frame the
    bridge sent and every frame of the MCU it received, in time order, since the previous
    batch (docs/bridge.md, "CAN frames in the trial's MCAP")."""

    timestamp: Annotated[Time, _f("time of the first frame (its t_ns)")]
    seq: Seq
    channel: Annotated[str, _f("the bus: python-can interface and channel")]
    frames: Annotated[list[CanFrame], _f("frames in time order (t_ns non-decreasing across "
                                         "batches)")]
    dropped: Annotated[_Int, _f("[-] frames not recorded since the previous batch (buffer "
                                "full)")] = 0


# -------------------------------------------------------------------------------- time, frames
class Clock(msgspec.Struct, **_STRUCT):
    """Simulation time (key ``clock``, the twin in lockstep), ``mwomr.Clock``."""

    timestamp: Annotated[Time, _f("time of step k = epoch + k period")]
    seq: Seq
    step: Annotated[_Int, _f("[-] control step k")]
    steps: Annotated[_Int, _f("[-] number of steps in the trial")]
    period_ns: Annotated[int, Meta(gt=0, description="[ns] control period")]
    mode: Annotated[Literal["lockstep", "realtime"], _f("time mode of the trial")]


class FrameTransform(msgspec.Struct, **_STRUCT):
    """``foxglove.FrameTransform`` + ``seq`` (key ``tf``): ``world`` -> ``base``."""

    timestamp: Annotated[Time, _f("time of the transform")]
    parent_frame_id: Annotated[str, _f("'world'")]
    child_frame_id: Annotated[str, _f("'base'")]
    translation: Annotated[Vector3, _f("[m] origin of child in parent")]
    rotation: Annotated[Quaternion, _f("orientation of child in parent")]
    seq: Seq


# --------------------------------------------------------------------------------- operations
NodeState = Literal["idle", "preparing", "ready", "running", "done", "faulted", "stopping"]


class NodeStatus(msgspec.Struct, **_STRUCT):
    """A node's health (key ``status/<node>``, every second and on each state change),
    ``mwomr.NodeStatus``."""

    timestamp: Annotated[Time, _f("wall clock")]
    seq: Seq
    node: Annotated[str, _f("node name, e.g. 'twin'")]
    state: Annotated[NodeState, _f("idle, preparing, ready, running, done, faulted, stopping")]
    trial: Annotated[str, _f("trial the state refers to ('' none)")]
    reason: Annotated[str, _f("why faulted (or other detail)")]
    msgs_in: Annotated[dict[str, int], _f("[-] messages received per key suffix")]
    msgs_out: Annotated[dict[str, int], _f("[-] messages published per key suffix")]
    decode_errors: Annotated[dict[str, int], _f("[-] payloads dropped per key suffix")]
    deadline_misses: Annotated[_Int, _f("[-] deadlines missed (late or missing inputs)")]
    step: Annotated[int, Meta(ge=-1, description="[-] last control step handled, -1 none")] = -1
    pid: Annotated[_Int, _f("[-] process id")] = 0
    #: message set 2: node-specific counters (the twin: what its injected faults did,
    #: ``fault.commands_lost`` ..., docs/faults.md)
    counters: Annotated[dict[str, int], _f("[-] node-specific counters, e.g. the twin's "
                                           "fault.* counts")] = msgspec.field(
        default_factory=dict)


class Log(msgspec.Struct, **_STRUCT):
    """``foxglove.Log`` + ``seq`` (key ``log``). ``level``: 1 debug, 2 info, 3 warning,
    4 error, 5 fatal."""

    timestamp: Annotated[Time, _f("wall clock")]
    level: Annotated[int, Meta(ge=0, le=5, description="[-] foxglove.LogLevel")]
    message: Annotated[str, _f("text")]
    name: Annotated[str, _f("node name")]
    file: Annotated[str, _f("source file")]
    line: Annotated[_Int, _f("[-] line in the source file")]
    seq: Seq


TrialCommand = Literal["prepare", "start", "stop"]


class TrialControl(msgspec.Struct, **_STRUCT):
    """Manager -> nodes (key ``trial/control``), ``mwomr.TrialControl``.

    ``prepare``: build the trial (check ``digest`` against the node's own copy of the config),
    then report ``ready``. ``start``: the twin begins stepping. ``stop``: end the trial, report
    ``done`` and go back to ``idle``.
    """

    timestamp: Annotated[Time, _f("wall clock")]
    seq: Seq
    command: Annotated[TrialCommand, _f("prepare, start or stop")]
    trial: Annotated[str, _f("trial name")]
    epoch_ns: Annotated[_Int, _f("[ns] trial time origin: stamp of step 0 (0: not yet known)")]
    digest: Annotated[str, _f("sha256 of the trial's canonical JSON (config agreement)")] = ""
    reason: Annotated[str, _f("why (stop)")] = ""


#: every message type -> its schema name (Foxglove's well-known name where it applies)
SCHEMA_NAMES: dict[type[msgspec.Struct], str] = {
    PoseInFrame: "foxglove.PoseInFrame",
    PoseEstimate: "foxglove.PoseInFrame",
    TruePose: "foxglove.PoseInFrame",
    ReferencePose: "foxglove.PoseInFrame",
    LaserScan: "foxglove.LaserScan",
    FrameTransform: "foxglove.FrameTransform",
    Log: "foxglove.Log",
    WheelEncoders: "mwomr.WheelEncoders",
    Imu: "mwomr.Imu",
    WheelCommand: "mwomr.WheelCommand",
    AppliedCommand: "mwomr.AppliedCommand",
    ControllerDiag: "mwomr.ControllerDiag",
    Clock: "mwomr.Clock",
    NodeStatus: "mwomr.NodeStatus",
    TrialControl: "mwomr.TrialControl",
    CanFrames: "mwomr.CanFrames",
}

MESSAGE_TYPES: tuple[type[msgspec.Struct], ...] = tuple(SCHEMA_NAMES)
