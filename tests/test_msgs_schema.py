"""Message contract (architecture.md sections 2-3): one type per key, stored JSON Schemas equal
to the generated ones, Foxglove-named messages valid against Foxglove's own schemas, exact float
round trip, strict decoding."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import jsonschema
import msgspec
import numpy as np
import pytest

from mwomr_hil.msgs import codec, keys
from mwomr_hil.msgs import types as T
from mwomr_hil.msgs.codec import decode, encode, json_schema, ns_to_time, time_to_ns

FOXGLOVE = Path(__file__).resolve().parents[1] / "mwomr_hil" / "msgs" / "foxglove"
TS = T.Time(sec=1_700_000_000, nsec=123_456_789)
POSE = T.Pose(position=T.Vector3(x=1.0, y=-2.0, z=0.0),
              orientation=T.Quaternion(x=0.0, y=0.0, z=math.sin(0.15), w=math.cos(0.15)))


def examples() -> dict[type, msgspec.Struct]:
    """One valid instance of every message type."""
    base = {"timestamp": TS, "frame_id": "world", "pose": POSE, "seq": 3, "theta": 0.3}
    return {
        T.PoseInFrame: T.PoseInFrame(**base),
        T.PoseEstimate: T.PoseEstimate(**base, velocity=[0.1, 0.2, 0.3],
                                       covariance=[1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 1e-3],
                                       estimator="passthrough"),
        T.TruePose: T.TruePose(**base, velocity=[0.1, 0.2, 0.3], omega=[1.0, 2.0, 3.0, 4.0]),
        T.ReferencePose: T.ReferencePose(**base, velocity=[0.1, 0.2, 0.3],
                                         acceleration=[0.0, -0.1, 0.0]),
        T.LaserScan: T.LaserScan(timestamp=TS, frame_id="base", pose=POSE, start_angle=0.0,
                                 end_angle=math.pi, ranges=[1.0, 2.0, 0.0], intensities=[],
                                 seq=0),
        T.FrameTransform: T.FrameTransform(timestamp=TS, parent_frame_id="world",
                                           child_frame_id="base",
                                           translation=T.Vector3(x=1.0, y=2.0, z=0.0),
                                           rotation=POSE.orientation, seq=7),
        T.Log: T.Log(timestamp=TS, level=3, message="hello", name="twin", file="twin.py",
                     line=12, seq=0),
        T.WheelEncoders: T.WheelEncoders(timestamp=TS, seq=0, omega=[1.0, -1.0, 1.0, -1.0]),
        T.Imu: T.Imu(timestamp=TS, seq=0, gyro_z=0.1, accel=[0.0, 9.0]),
        T.WheelCommand: T.WheelCommand(timestamp=TS, seq=0, u=[1.0, 2.0, -3.0, 7.0]),
        T.AppliedCommand: T.AppliedCommand(timestamp=TS, seq=0, u=[1.0, 2.0, -3.0, 7.0],
                                           cmd_seq=0, cmd_latency_ns=250_000),
        T.ControllerDiag: T.ControllerDiag(
            timestamp=TS, seq=0, controller="bfanftsmc", s=[0.0, 0.1, 0.2],
            k_hat=[1.0, 1.0, 1.0], phase=[1, 2, 0], u_eq=[0.0] * 4, u_bf=[0.1] * 4,
            e=[0.0] * 3, edot=[0.0] * 3, saturated=[False, True, False, False],
            feedback="estimate", events=["x"], compute_ns=5000),
        T.Clock: T.Clock(timestamp=TS, seq=0, step=0, steps=100, period_ns=10_000_000,
                         mode="lockstep"),
        T.NodeStatus: T.NodeStatus(timestamp=TS, seq=0, node="twin", state="running",
                                   trial="t", reason="", msgs_in={"cmd/wheels": 3},
                                   msgs_out={}, decode_errors={}, deadline_misses=0),
        T.TrialControl: T.TrialControl(timestamp=TS, seq=0, command="prepare", trial="t",
                                       epoch_ns=1, digest="ab"),
        T.CanFrames: T.CanFrames(timestamp=TS, seq=0, channel="udp_multicast:239.74.163.2",
                                 frames=[T.CanFrame(t_ns=1, id=0x100, extended=False, rx=False,
                                                    dlc=8, data="00" * 8,
                                                    name="HOST_MotorCmdA")]),
    }


def test_every_type_has_an_example_a_key_and_a_schema_name() -> None:
    ex = examples()
    assert set(ex) == set(T.MESSAGE_TYPES)
    assert set(keys.TOPICS.values()) == set(T.MESSAGE_TYPES)  # every type is on some key
    for typ in T.MESSAGE_TYPES:
        name = T.SCHEMA_NAMES[typ]
        assert name.startswith(("foxglove.", "mwomr.")), name


def test_stored_schemas_are_the_generated_ones() -> None:
    # regenerate with `python -m mwomr_hil.msgs` after changing a type (and bump VERSION)
    for typ in T.MESSAGE_TYPES:
        stored = json.loads(codec.stored_schema_path(typ).read_text())
        assert stored == json_schema(typ), f"{codec.stored_schema_path(typ)} is stale"
        assert stored["title"] == T.SCHEMA_NAMES[typ]
        assert "$ref" not in json.dumps(stored), "an MCAP schema must be self-contained"
        assert f"version {T.VERSION}" in stored["$comment"]


def _units_missing(schema: dict, path: str = "") -> list[str]:
    """Leaf properties without a unit ('[...]') in their description."""
    out = []
    for name, prop in schema.get("properties", {}).items():
        where = f"{path}.{name}"
        if prop.get("type") == "object" and "properties" in prop:
            out += _units_missing(prop, where)
            continue
        if "anyOf" in prop:
            prop = next(p for p in prop["anyOf"] if p.get("type") != "null")
        desc = schema["properties"][name].get("description", "") + prop.get("description", "")
        kind = prop.get("type")
        if kind == "array":
            kind = prop.get("items", {}).get("type")
        if kind in ("number", "integer") and "[" not in desc:
            out.append(where)
    return out


def test_every_numeric_field_states_its_unit() -> None:
    for typ in T.MESSAGE_TYPES:
        assert _units_missing(json_schema(typ)) == [], typ.__name__


@pytest.mark.parametrize("typ", T.MESSAGE_TYPES, ids=lambda t: t.__name__)
def test_examples_validate_against_our_schema_and_round_trip(typ: type) -> None:
    msg = examples()[typ]
    payload = encode(msg)
    jsonschema.Draft202012Validator(json_schema(typ)).validate(json.loads(payload))
    assert decode(typ, payload) == msg


@pytest.mark.parametrize("typ", [t for t in T.MESSAGE_TYPES
                                 if T.SCHEMA_NAMES[t].startswith("foxglove.")],
                         ids=lambda t: t.__name__)
def test_foxglove_named_messages_validate_against_foxglove_schemas(typ: type) -> None:
    official = json.loads((FOXGLOVE / (T.SCHEMA_NAMES[typ].split(".")[1] + ".json")).read_text())
    assert official["title"] == T.SCHEMA_NAMES[typ]
    jsonschema.Draft7Validator(official).validate(json.loads(encode(examples()[typ])))


def test_floats_round_trip_exactly_through_json() -> None:
    # the lockstep run reproduces the in-process floats only if JSON loses no bit: random
    # bit patterns (every finite double is reachable), subnormals, extremes, -0.0
    rng = np.random.default_rng(1)
    bits = rng.integers(0, 2**64, size=20000, dtype=np.uint64)
    vals = [v for v in bits.view(np.float64).tolist() if math.isfinite(v)]
    vals += [5e-324, -5e-324, 2.2250738585072014e-308, 1.7976931348623157e308, -0.0, 0.1,
             1 / 3]
    for i in range(0, len(vals) - 3, 4):
        u = vals[i:i + 4]
        back = decode(T.WheelCommand, encode(T.WheelCommand(timestamp=TS, seq=0, u=u))).u
        assert [struct.pack("<d", v) for v in back] == [struct.pack("<d", v) for v in u]


@pytest.mark.parametrize("payload, why", [
    (b'{"timestamp":{"sec":1,"nsec":2},"seq":0,"u":[1,2,3,4],"extra":1}', "unknown field"),
    (b'{"timestamp":{"sec":1,"nsec":2},"seq":0,"u":[1,2,3]}', "expected length 4"),
    (b'{"timestamp":{"sec":1,"nsec":2},"seq":0,"u":[null,2,3,4]}', "NaN is written as null"),
    (b'{"timestamp":{"sec":1,"nsec":2},"seq":0}', "missing u"),
    (b'{"timestamp":{"sec":1,"nsec":1000000000},"seq":0,"u":[1,2,3,4]}', "nsec > 999999999"),
    (b'{"timestamp":{"sec":1,"nsec":2},"seq":-1,"u":[1,2,3,4]}', "seq < 0"),
    (b'{"timestamp":{"sec":1,"nsec":2},"seq":0,"u":"1,2,3,4"}', "wrong type"),
    (b'\xff\xfe', "not JSON"),
])
def test_strict_decoding_rejects(payload: bytes, why: str) -> None:
    with pytest.raises(codec.DecodeError):
        decode(T.WheelCommand, payload)


def test_nan_cannot_reach_a_decoder() -> None:
    payload = encode(T.WheelCommand(timestamp=TS, seq=0, u=[float("nan"), 0.0, 0.0, 0.0]))
    assert b"null" in payload
    with pytest.raises(codec.DecodeError):
        decode(T.WheelCommand, payload)


def test_time_conversion_is_exact() -> None:
    ns = 1_700_000_000_123_456_789
    t = ns_to_time(ns)
    assert (t.sec, t.nsec) == (1_700_000_000, 123_456_789)
    assert time_to_ns(t) == ns
    assert time_to_ns(ns_to_time(0)) == 0


def test_keys_declared_once_under_the_robot_prefix() -> None:
    k = keys.Keys("robot-7")
    assert k.key(keys.CMD) == "mwomr/robot-7/cmd/wheels"
    assert k.all == "mwomr/robot-7/**"
    assert k.suffix("mwomr/robot-7/sensors/imu") == keys.IMU
    assert k.suffix("mwomr/other/sensors/imu") is None
    assert keys.topic_type(keys.status("twin")) is T.NodeStatus
    assert keys.topic_type("status/a/b") is None
    assert keys.topic_type("nope") is None
    suffixes = [s for s in keys.TOPICS]
    assert len(suffixes) == len(set(suffixes))
    for bad in ("", "a/b", "a*", "r 1", "$x"):
        with pytest.raises(ValueError, match="Zenoh key chunk"):
            keys.Keys(bad)
