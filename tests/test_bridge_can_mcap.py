"""The bridge's CAN frames in the trial's MCAP (``plant.bridge.can_record`` / ``--can-record``).

Expected counts come from the protocol (drivers/mwomr_stm32.dbc, CM_ BO_ 256/257, and
:meth:`mwomr_hil.bridge.core.Bridge.command`): every wheel command the bridge accepts goes out
as one ``HOST_MotorCmdA`` and one ``HOST_MotorCmdB`` with the same ``Seq`` and ``Enable = 1``
(A first); zeros (deadman, shutdown, refused commands) carry ``Enable = 0``. In lockstep the
controller sends exactly one command per step, so a trial of N steps has N ``Enable = 1``
frames of each id, equal to the ``cmd/wheels`` messages of the same MCAP.
"""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
import yaml
from mcap.reader import make_reader

from mwomr_hil.bridge import protocol as P
from mwomr_hil.bridge.backend import open_backend
from mwomr_hil.bridge.can_record import CanFrameRecorder
from mwomr_hil.bridge.core import Bridge
from mwomr_hil.bridge.profiles import load_profile
from mwomr_hil.bridge.protocol import Frame, load_protocol
from mwomr_hil.bridge.settings import (SettingsError, TransportSettings, from_plant,
                                       plant_bridge_errors)
from mwomr_hil.msgs import keys
from mwomr_hil.msgs.codec import json_schema, time_to_ns
from mwomr_hil.msgs.types import CanFrames
from mwomr_hil.security.acl import DEFAULT_IDENTITIES, AclPolicy

ROOT = Path(__file__).resolve().parents[1]
TOPIC = "mwomr/mwomr0/" + keys.BRIDGE_CAN


class FakeClock:
    def __init__(self, t: int = 1_000) -> None:
        self.t = t

    def __call__(self) -> int:
        return self.t


def _msg(aid: int, rx: bool, data: bytes = b"\x01\x02") -> can.Message:
    return can.Message(arbitration_id=aid, data=data, is_extended_id=False, is_rx=rx)


# ------------------------------------------------------------------------------- batching
def test_frames_are_collected_and_flushed_by_period_and_on_close() -> None:
    wall, mono = FakeClock(5_000), FakeClock(0)
    out: list[CanFrames] = []
    rec = CanFrameRecorder("test:0", load_protocol(), out.append, period_s=0.05,
                           wall_ns=wall, mono_ns=mono)
    rec.on_message_received(_msg(0x100, rx=False))
    wall.t = 6_000
    rec.on_message_received(_msg(0x201, rx=True, data=bytes(8)))
    mono.t = 49_999_999  # 1 ns short of the 50 ms period: nothing yet
    assert rec.poll() is False and out == [] and rec.pending == 2
    mono.t = 50_000_000
    assert rec.poll() is True
    (b,) = out
    assert (b.channel, b.dropped, time_to_ns(b.timestamp)) == ("test:0", 0, 5_000)
    assert [(f.t_ns, f.id, f.rx, f.dlc, f.data, f.name) for f in b.frames] == [
        (5_000, 0x100, False, 2, "0102", "HOST_MotorCmdA"),
        (6_000, 0x201, True, 8, "00" * 8, "MCU_EncoderCh1")]
    # the period restarts at each batch; an empty period publishes nothing
    mono.t = 99_999_999
    assert rec.poll() is False
    mono.t = 200_000_000
    assert rec.poll() is False and len(out) == 1
    # the wall clock stepping back does not reorder the frames
    wall.t = 4_000
    rec.on_message_received(_msg(0x7FF, rx=True))
    assert rec.close() is True  # close flushes what is left, before the period
    assert [(f.t_ns, f.name) for f in out[1].frames] == [(6_000, "")]  # not in the DBC
    rec.on_message_received(_msg(0x100, rx=False))  # after close: not recorded
    assert rec.close() is False and len(out) == 2
    assert rec.health() == {"can_record_frames": 3, "can_record_batches": 2,
                            "can_record_dropped": 0}


def test_frames_beyond_the_buffer_are_counted_as_dropped() -> None:
    out: list[CanFrames] = []
    rec = CanFrameRecorder("x", None, None, max_frames=3, mono_ns=FakeClock())
    for _ in range(5):
        rec.on_message_received(_msg(0x100, rx=False))
    assert rec.flush() is False  # no sink yet: the frames wait
    rec.sink = out.append
    assert rec.flush() is True
    assert (len(out[0].frames), out[0].dropped) == (3, 2)
    for bad in ({"period_s": 0}, {"max_frames": 0}):
        with pytest.raises(ValueError, match="CAN record"):
            CanFrameRecorder(**bad)  # type: ignore[arg-type]


def test_the_can_backend_hands_sent_and_received_frames_to_the_recorder() -> None:
    # the frames --can-log writes (tests/test_bridge_can_log.py): what the bridge core sends,
    # what it receives from the MCU; not the udp echo of its own frames
    proto = load_protocol()
    port = random.Random(time.time_ns()).randrange(40000, 60000)
    kw = dict(interface="udp_multicast", channel="239.74.163.2", port=port)
    host = open_backend("can", role=P.HOST, **kw)
    mcu = open_backend("can", role=P.MCU, **kw)
    out: list[CanFrames] = []
    rec = CanFrameRecorder(host.channel_info, proto, out.append)  # type: ignore[attr-defined]
    host.add_listener(rec)  # type: ignore[attr-defined]
    bridge = Bridge(host, load_profile("paper_robot"))
    try:
        assert bridge.command([1.0, 2.0, 3.0, 4.0]) is True
        sent = [mcu.recv(2.0), mcu.recv(2.0)]
        sample = proto.encode(P.SAMPLE_TIME, {"Counter": 3, "TimeUs": 10_000,
                                              "SamplePeriodUs": 10_000})
        mcu.send(sample)
        deadline = time.monotonic() + 2.0
        while host.counters["rx"] == 0 and time.monotonic() < deadline:
            bridge.receive(0.1)
        host.reopen()  # the listener stays across a reopen
        bridge.command([0.5, 0.5, 0.5, 0.5])
    finally:
        host.shutdown()
        mcu.shutdown()
    rec.close()
    (b,) = out
    assert b.channel == f"udp_multicast:239.74.163.2:{port}"
    assert [(f.name, f.rx) for f in b.frames] == [
        ("HOST_MotorCmdA", False), ("HOST_MotorCmdB", False), ("MCU_SampleTime", True),
        ("HOST_MotorCmdA", False), ("HOST_MotorCmdB", False)]
    assert [bytes.fromhex(f.data) for f in b.frames[:3]] == [
        *(f.data for f in sent if f is not None), sample.data]
    assert all(f.dlc == 8 and not f.extended and not f.error for f in b.frames)


# ------------------------------------------------------------------- settings, access control
def test_can_record_setting_is_validated_and_reaches_the_bridge_child() -> None:
    s = from_plant("can", {"can_record": True})
    assert s.can_record is True
    assert "--can-record" in s.to_args()
    assert "--can-record" not in from_plant("can", {}).to_args()  # default off
    assert "--can-record" not in TransportSettings(backend="serial", serial_port="/p",
                                                   can_record=True).to_args()
    with pytest.raises(SettingsError, match="can_record: records CAN frames, and plant.via "
                                            "is 'serial'"):
        from_plant("serial", {"can_record": True})
    with pytest.raises(SettingsError, match="can_record = 'yes': true or false"):
        from_plant("can", {"can_record": "yes"})
    assert plant_bridge_errors({"can_record": 1}) == [
        "plant.bridge.can_record: expected true or false, got 1"]
    assert plant_bridge_errors({"can_record": False}) == []


def test_only_the_bridge_and_the_twin_may_put_the_can_frames() -> None:
    # the twin: the identity of the twin-behind-the-bridge's bridge child
    p = AclPolicy()
    who = {i for i in DEFAULT_IDENTITIES if i != "router" and p.may_put(i, keys.BRIDGE_CAN)}
    assert who == {"bridge", "twin"}
    assert keys.topic_type(keys.BRIDGE_CAN) is CanFrames


# ----------------------------------------------------------------------------- a real trial
def _run(tmp_path: Path, record: bool | None, duration: float = 1.0,
         env: dict[str, str] | None = None) -> dict:
    exp = yaml.safe_load((ROOT / "experiments" / "paper_lemniscate.yaml").read_text())
    exp["name"] = "can-mcap"
    exp["plant"]["via"] = "can"
    exp["mode"] = "lockstep"
    if record is not None:
        exp["plant"]["bridge"] = {"can_record": record}
    tag = f"rec-{record}"
    cfg = tmp_path / f"{tag}.yaml"
    cfg.write_text(yaml.safe_dump(exp))
    out = tmp_path / tag
    p = subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "run", str(cfg), "--out",
                        str(out), "--only", "bfanftsmc", "--duration", str(duration),
                        "--no-figures"],
                       capture_output=True, text=True, timeout=300, env=env)  # liveness bound
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    (trial,) = json.loads((out / "report.json").read_text())["trials"]
    assert trial.get("faulted") in (None, ""), trial["faulted"]
    return trial


def _read(path: str) -> tuple[dict, dict[str, list], dict[str, str]]:
    """(channels by topic, [(log_time, json)] by topic, mwomr.trial metadata)."""
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        chans = {c.topic: (c, summary.schemas[c.schema_id]) for c in summary.channels.values()}
        msgs: dict[str, list] = {}
        for _, ch, m in reader.iter_messages(log_time_order=False):
            msgs.setdefault(ch.topic, []).append((m.log_time, json.loads(m.data)))
        meta = {r.name: r.metadata for r in reader.iter_metadata()}
    return chans, msgs, meta["mwomr.trial"]


def test_lockstep_trial_records_every_command_frame_in_the_mcap(tmp_path: Path) -> None:
    t = _run(tmp_path, True)
    n = t["samples"]
    assert n == 100  # 1 s at 100 Hz, every step ran
    chans, msgs, tmeta = _read(t["mcap"])
    ch, schema = chans[TOPIC]
    assert (ch.message_encoding, schema.encoding, schema.name) == ("json", "jsonschema",
                                                                   "mwomr.CanFrames")
    assert json.loads(schema.data) == json_schema(CanFrames)
    epoch = int(tmeta["epoch_ns"])  # lockstep: the manager's wall clock before 'prepare'
    batches = msgs[TOPIC]
    assert [b["seq"] for _, b in batches] == sorted(b["seq"] for _, b in batches)
    proto = load_protocol()
    frames, last_t = [], 0
    for log_time, b in batches:
        assert b["frames"] and b["dropped"] == 0
        ts = b["timestamp"]
        assert ts["sec"] * 1_000_000_000 + ts["nsec"] == b["frames"][0]["t_ns"]
        for f in b["frames"]:
            assert f["t_ns"] >= last_t  # one time order over every batch
            assert f["t_ns"] <= log_time  # seen by the bridge before the recorder got it
            last_t = f["t_ns"]
            frames.append(f)
    assert len(batches) < len(frames) / 5  # batched: far fewer messages than frames

    def decoded(name: str) -> list[tuple[int, dict]]:
        fid = proto.frame_id(name)
        out = []
        for f in frames:
            if f["id"] == fid:
                assert f["name"] == name and f["rx"] is (fid in proto.mcu_tx_ids)
                out.append((f["t_ns"], proto.decode(Frame(fid, bytes.fromhex(f["data"])))[1]))
        return out

    cmd_a = [(t_, s) for t_, s in decoded(P.MOTOR_CMD_A) if s["Enable"] == 1]
    cmd_b = [(t_, s) for t_, s in decoded(P.MOTOR_CMD_B) if s["Enable"] == 1]
    samples = decoded(P.SAMPLE_TIME)
    n_cmd = len(msgs["mwomr/mwomr0/" + keys.CMD])
    assert n_cmd == n  # one command per lockstep step
    assert len(cmd_a) == len(cmd_b) == n_cmd  # the protocol: A and B per command
    # the lockstep emulator sends exactly one sample per step (McuEmulator.start_lockstep,
    # then lockstep_step(send_next=k < n - 1)), and the next only after the command
    # answering it: in the log, sample k, then A_k, then B_k, for k = 0 .. n-1
    assert len(samples) == n
    for k in range(n):
        (ts, smp), (ta, a), (tb, b) = samples[k], cmd_a[k], cmd_b[k]
        assert epoch <= ts <= ta <= tb, k  # inside the trial, in causal order
        assert a["RefCounter"] == b["RefCounter"] == smp["Counter"], k  # answers sample k
        assert a["Seq"] == b["Seq"], k  # one Seq for both halves
        if k + 1 < n:
            assert tb <= samples[k + 1][0], k


def test_without_can_record_there_is_no_can_channel(tmp_path: Path) -> None:
    t = _run(tmp_path, None)
    chans, msgs, _ = _read(t["mcap"])
    assert TOPIC not in chans
    assert len(msgs["mwomr/mwomr0/" + keys.CMD]) == t["samples"] == 100  # the trial ran


def test_the_bridge_is_ready_before_the_trial_starts(tmp_path: Path) -> None:
    """The twin's bridge child comes up after the manager's first ``prepare`` (it is started
    with the twin's process); the manager repeats ``prepare`` and sends ``start`` only when
    the bridge, too, reports ready for the trial. Before, the bridge joined at ``start`` and
    its first bus sample could be stamped before it knew the epoch (seen once under load: a
    command stamped 0, 99 of 100 samples)."""
    # the bridge child starts 3 s late (a sitecustomize on its PYTHONPATH sleeps in the
    # process whose command line is `... node bridge ...`): past the first 'prepare'
    site = tmp_path / "late-bridge"
    site.mkdir()
    (site / "sitecustomize.py").write_text(
        "import sys, time\n"
        "if sys.orig_argv[1:5] == ['-m', 'mwomr_hil.cli', 'node', 'bridge']:\n"
        "    time.sleep(3.0)\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(site), *filter(None, [os.environ.get("PYTHONPATH")])])}
    t = _run(tmp_path, None, env=env)
    _, msgs, _ = _read(t["mcap"])
    control = [(lt, m) for lt, m in msgs["mwomr/mwomr0/" + keys.TRIAL_CONTROL]]

    def sent(m: dict) -> int:  # [ns] the publisher's wall clock (one machine: one clock)
        return m["timestamp"]["sec"] * 1_000_000_000 + m["timestamp"]["nsec"]
    # by the publishers' stamps, not the recorder's receive times: the manager may act on
    # the bridge's 'ready' (and send 'start') before the recorder's own subscription has
    # received that 'ready' (seen once in CI: 13 us apart)
    (start_t,) = [sent(m) for _, m in control if m["command"] == "start"]
    # a reset, then 'prepare' repeated every 0.5 s (manager.PREPARE_REPEAT_S) while the
    # bridge was late (3 s), 'start', the end
    commands = [m["command"] for _, m in control]
    assert commands[0] == "stop" and control[0][1]["reason"] == "reset before prepare"
    n_prep = commands.index("start") - 1
    assert commands[1:1 + n_prep] == ["prepare"] * n_prep and n_prep >= 2, commands
    assert commands[1 + n_prep:] == ["start", "stop"], commands
    ready = [sent(m) for _, m in msgs["mwomr/mwomr0/" + keys.status("bridge")]
             if m["state"] == "ready" and m["trial"] == t["name"]]
    assert ready and min(ready) < start_t, (ready[:3], start_t)
    assert len(msgs["mwomr/mwomr0/" + keys.CMD]) == t["samples"] == 100
