"""Bridge core + MCU emulator core over real transports, in one process (issue 5, items 4-5).

The bridge (host side) and the emulated STM32 (device side) talk through real backends:
python-can udp_multicast or a pseudo-terminal pair. Physics: the project's twin.
"""

from __future__ import annotations

import math
import random
import threading
import time
from collections.abc import Iterator
from dataclasses import replace

import numpy as np
import pytest

from mwomr_hil.bridge import protocol as P
from mwomr_hil.bridge.backend import open_backend
from mwomr_hil.bridge.core import (AppliedReading, Bridge, BridgeConfig, EncoderReading,
                                   ImuReading, StatusReading)
from mwomr_hil.bridge.mcu_emulator import EmulatedRobot, McuConfig, McuEmulator
from mwomr_hil.bridge.profiles import load_profile
from mwomr_hil.bridge.protocol import Frame, load_protocol
from mwomr_hil.model.kinematics import NULL_SPACE as NULL
from mwomr_hil.model.params import PAPER
from mwomr_hil.plant.twin import Twin

PERIOD_NS = 10_000_000  # 100 Hz


def _pair(kind: str, tmp_path):
    if kind == "can":
        kw = dict(interface="udp_multicast", channel="239.74.163.2",
                  port=random.Random(time.time_ns()).randrange(40000, 60000))
        return open_backend("can", role=P.HOST, **kw), open_backend("can", role=P.MCU, **kw)
    link = str(tmp_path / "mcu.pty")
    mcu = open_backend("serial", role=P.MCU, port=link, create_pty=True)
    return open_backend("serial", role=P.HOST, port=link), mcu


class Rig:
    """A bridge and an emulated MCU joined by a real transport."""

    def __init__(self, kind: str, tmp_path, profile: str = "paper_robot",
                 mode: str = "lockstep", **bridge_kw) -> None:
        self.profile = load_profile(profile)
        host, mcu = _pair(kind, tmp_path)
        self.twin = Twin(PAPER, physics_rate_hz=1000.0)
        self.robot = EmulatedRobot(self.twin)
        self.mcu = McuEmulator(mcu, self.profile, self.robot,
                               McuConfig(sample_period_ns=PERIOD_NS, mode=mode))
        self.bridge = Bridge(host, self.profile, BridgeConfig(**bridge_kw))
        self.readings: list = []

    def pump(self, want: type, n: int = 1, timeout: float = 3.0) -> list:
        """Receive on the bridge until ``n`` readings of type ``want`` arrived."""
        got = []
        deadline = time.monotonic() + timeout
        while len(got) < n and time.monotonic() < deadline:
            for r in self.bridge.receive(0.05):
                self.readings.append(r)
                if isinstance(r, want):
                    got.append(r)
        assert len(got) == n, f"got {len(got)} {want.__name__} of {n}"
        return got

    def close(self) -> None:
        self.bridge.shutdown()
        self.mcu.backend.shutdown()


@pytest.fixture(params=["can", "serial"])
def rig(request, tmp_path) -> Iterator[Rig]:
    r = Rig(request.param, tmp_path)
    try:
        yield r
    finally:
        r.close()


def _latch(rig: Rig, timeout: float = 3.0) -> None:
    n = rig.mcu.counters["latched"]
    deadline = time.monotonic() + timeout
    while rig.mcu.counters["latched"] == n and time.monotonic() < deadline:
        rig.mcu.poll(0.05)
    assert rig.mcu.counters["latched"] > n, "the MCU latched no command"


@pytest.mark.parametrize("profile,channels", [
    ("paper_robot", [1.0, 2.0, 3.0, 4.0]),
    # mirrored_motors: wheel 1 -> M3 +, 2 -> M1 -, 3 -> M2 -, 4 -> M4 + (profile by hand)
    ("mirrored_motors", [-2.0, -3.0, 1.0, 4.0]),
])
@pytest.mark.parametrize("kind", ["can", "serial"])
def test_command_reaches_the_channels_through_the_profile(tmp_path, kind, profile, channels):
    r = Rig(kind, tmp_path, profile)
    try:
        r.bridge.command([1.0, 2.0, 3.0, 4.0])
        _latch(r)
        # volts at 1 mV/bit, or duty at 1e-4 of 12 V = 1.2 mV/bit (mirrored_motors: duty)
        np.testing.assert_allclose(r.mcu.applied, channels, atol=1.2e-3)
        np.testing.assert_allclose(r.mcu.logical_voltage(), [1, 2, 3, 4], atol=1.2e-3)
    finally:
        r.close()


def test_clamp_to_u_max(rig: Rig) -> None:
    rig.bridge.command([9.0, -9.0, 6.999, -20.0])
    _latch(rig)
    np.testing.assert_allclose(rig.mcu.applied, [7.0, -7.0, 6.999, -7.0], atol=1e-9)
    assert rig.bridge.counters["clamped"] == 3


@pytest.mark.parametrize("bad", [[1.0, math.nan, 0.0, 0.0], [math.inf, 0, 0, 0],
                                 [0, 0, 0, -math.inf], [1.0, 2.0]])
def test_non_finite_or_wrong_shape_is_rejected_and_zero_sent(rig: Rig, bad) -> None:
    rig.bridge.command([3.0, 3.0, 3.0, 3.0])
    _latch(rig)
    assert not rig.bridge.command(bad)
    _latch(rig)
    np.testing.assert_array_equal(rig.mcu.applied, 0.0)
    assert rig.mcu.zero_events[-1][1] == "host_zero"
    assert rig.bridge.counters["rejected_nonfinite"] + rig.bridge.counters["rejected_shape"] == 1


def test_deadman_zeroes_the_motors(rig: Rig) -> None:
    rig.bridge.command([2.0, 2.0, 2.0, 2.0])
    _latch(rig)
    t_last = time.monotonic_ns()
    deadline = time.monotonic() + 3.0
    while not rig.mcu.zero_events and time.monotonic() < deadline:
        rig.bridge.maintain()
        rig.mcu.poll(0.002)
    assert rig.mcu.zero_events, "the deadman never zeroed the motors"
    t_zero, cause = rig.mcu.zero_events[0]
    assert cause == "host_zero" and rig.bridge.counters["deadman_trips"] == 1
    np.testing.assert_array_equal(rig.mcu.applied, 0.0)
    print(f"\n[{rig.bridge.backend.name}] deadman: last command -> MCU at zero "
          f"{(t_zero - t_last) / 1e6:.1f} ms (deadman {rig.bridge.config.deadman_s * 1e3:.0f} ms)")
    # a new command releases the deadman
    rig.bridge.command([1.0, 0, 0, 0])
    _latch(rig)
    assert not rig.bridge.deadman_active and rig.mcu.applied[0] == pytest.approx(1.0)


def test_mcu_watchdog_zeroes_when_the_host_goes_silent(rig: Rig) -> None:
    rig.mcu.config = McuConfig(sample_period_ns=PERIOD_NS, mode="realtime", watchdog_s=0.2)
    rig.bridge.command([2.0, -2.0, 2.0, -2.0])  # then the host says nothing at all
    _latch(rig)
    t_last = time.monotonic_ns()
    deadline = time.monotonic() + 3.0
    while rig.mcu.watchdog_trips == 0 and time.monotonic() < deadline:
        rig.mcu.poll(0.005)
        rig.mcu.check_watchdog()
        rig.mcu.send_housekeeping()
    assert rig.mcu.watchdog_trips == 1
    t_zero, cause = rig.mcu.zero_events[-1]
    assert cause == "watchdog" and rig.mcu.state == P.STATE_WATCHDOG
    print(f"\n[{rig.bridge.backend.name}] MCU watchdog zeroed after "
          f"{(t_zero - t_last) / 1e6:.1f} ms (timeout 200 ms)")
    # the bridge sees the fault in MCU_Status ...
    st = [s for s in rig.pump(StatusReading, 1)]
    deadline = time.monotonic() + 2
    while "WatchdogTripped" not in rig.bridge.mcu_faults and time.monotonic() < deadline:
        rig.mcu.send_housekeeping()
        rig.bridge.receive(0.05)
    assert "WatchdogTripped" in rig.bridge.health()["mcu_faults"], st
    # ... and a ClearFaults heartbeat (sent after (re)start) clears the latched flag
    rig.bridge._clear_faults_pending = True
    rig.bridge._next_hb_ns = 0
    rig.bridge.maintain()
    deadline = time.monotonic() + 2
    while rig.mcu.flags["WatchdogTripped"] and time.monotonic() < deadline:
        rig.mcu.poll(0.05)
    assert not rig.mcu.flags["WatchdogTripped"]


def test_shutdown_sends_zero_first_and_is_safe_twice(rig: Rig) -> None:
    rig.bridge.command([3.0, 3.0, 3.0, 3.0])
    _latch(rig)
    rig.bridge.shutdown()
    rig.bridge.shutdown()
    deadline = time.monotonic() + 2
    while rig.mcu.host_state != P.HOST_STOPPING and time.monotonic() < deadline:
        rig.mcu.poll(0.05)
    assert rig.mcu.host_state == P.HOST_STOPPING
    np.testing.assert_array_equal(rig.mcu.applied, 0.0)
    assert rig.mcu.zero_events[-1][1] == "host_zero"


def test_lockstep_sensors_in_si_and_logical_order(rig: Rig) -> None:
    """Drive the twin behind the bridge; readings match the twin's state to the protocol's
    resolution, stamps are epoch + k * period exactly (stamp_mode mcu)."""
    epoch = 1_700_000_000_000_000_000
    rig.bridge.config = BridgeConfig(stamp_mode="mcu", epoch_ns=epoch)
    u = np.array([3.0, 1.0, -2.0, 0.5])
    rig.mcu.start_lockstep()
    k_cpr = 1320 / (2 * math.pi)  # counts per rad (paper_robot: 44 x 30)
    for k in range(30):
        (enc,) = rig.pump(EncoderReading)
        (imu,) = rig.pump(ImuReading)
        (app,) = rig.pump(AppliedReading)
        assert enc.stamp_ns == imu.stamp_ns == epoch + k * PERIOD_NS
        np.testing.assert_array_equal(enc.ticks, np.floor(rig.robot.angle * k_cpr))
        # wheel speed (no sensor model: the true speed) at 0.01 rad/s per bit
        np.testing.assert_allclose(enc.omega, rig.twin.omega, atol=0.005 + 1e-9)
        # gyro = thetadot (Eq. 1, third row), 0.2 mrad/s per bit
        assert imu.gyro_z == pytest.approx(rig.twin.velocity[2], abs=1e-4 + 1e-12)
        np.testing.assert_allclose(app.u, rig.mcu.logical_voltage(), atol=1e-9)
        rig.bridge.command(u, stamp_ns=enc.stamp_ns)
        assert rig.mcu.lockstep_step()
    assert rig.twin.t_ns == 30 * PERIOD_NS
    # the twin got exactly the commanded voltages (1 mV quantisation)
    np.testing.assert_allclose(rig.twin.last_applied_u, u, atol=5e-4)
    assert rig.bridge.counters["incomplete_samples"] == 0
    assert rig.bridge.counters["stray_frames"] == 0


def test_decoder_errors_are_counted_not_raised(rig: Rig) -> None:
    proto = load_protocol()
    assert rig.bridge.handle_frame(Frame(proto.frame_id(P.ENCODER[0]), b"\x01\x02")) == []
    assert rig.bridge.handle_frame(Frame(0x7F0, bytes(8))) == []
    # an encoder frame of a sample that never began is stray
    f = proto.encode(P.ENCODER[1], {"Counter": 9, "Count": 0, "Speed": 0, "EncoderFault": 0,
                                    "Overcurrent": 0, "DriverFault": 0, "Limited": 0})
    assert rig.bridge.handle_frame(f) == []
    assert rig.bridge.counters["decode_errors"] == 2
    assert rig.bridge.counters["stray_frames"] == 1
    assert rig.bridge.error_counts()["decode_errors"] == 2


def _sample_frames(proto, counter, time_us, counts, speeds):
    out = [proto.encode(P.SAMPLE_TIME, {"Counter": counter, "TimeUs": time_us,
                                        "SamplePeriodUs": 10000})]
    for ch in range(4):
        out.append(proto.encode(P.ENCODER[ch], {
            "Counter": counter, "Count": counts[ch], "Speed": speeds[ch], "EncoderFault": 0,
            "Overcurrent": 0, "DriverFault": 0, "Limited": 0}))
    return out


def test_count_and_clock_wrap_are_unwrapped() -> None:
    proto = load_protocol()

    class Null:  # frames are handed in directly; the bridge sends nothing here
        protocol = proto
        counters: dict = {}

        def send(self, f): ...
        def shutdown(self): ...
        def health(self): return {}

    b = Bridge(Null(), load_profile("mirrored_motors"),  # type: ignore[arg-type]
               BridgeConfig(stamp_mode="mcu", epoch_ns=0))
    top = 2**31 - 10
    readings = []
    for i, (t_us, c) in enumerate([(2**32 - 5000, top), (5000, -2**31 + 5)]):
        for f in _sample_frames(proto, i, t_us, [c, 0, 0, 0], [1.0, 0, 0, 0]):
            readings += b.handle_frame(f)
    r0, r1 = readings
    # MCU clock wrapped after 2^32 us: 10 ms later, not 71 minutes earlier
    assert r1.stamp_ns - r0.stamp_ns == 10_000_000
    # channel 1 is wheel 2 mirrored (sign -1): int32 wrap from 2^31-10 to -2^31+5 is +15
    assert r1.ticks[1] - r0.ticks[1] == -15
    assert r1.omega[1] == -1.0
    # a clock going backwards is an MCU restart: counted, unwrapping starts over
    for f in _sample_frames(proto, 7, 100, [0, 0, 0, 0], [0, 0, 0, 0]):
        b.handle_frame(f)
    assert b.counters["mcu_clock_resets"] == 1


def test_serial_link_lost_and_recovered_with_backoff(tmp_path) -> None:
    r = Rig("serial", tmp_path, reopen_backoff_s=(0.02, 0.2))
    try:
        r.bridge.command([1.0, 1.0, 1.0, 1.0])
        _latch(r)
        # the MCU's USB port disappears (cable pulled) ...
        link = r.mcu.backend.port_name
        r.mcu.backend.shutdown()
        deadline = time.monotonic() + 3
        while r.bridge.link_up and time.monotonic() < deadline:
            r.bridge.receive(0.05)
            r.bridge.maintain()
        assert not r.bridge.link_up and r.bridge.counters["link_failures"] == 1
        # ... the bridge keeps retrying while nothing is there ...
        t_end = time.monotonic() + 0.3
        while time.monotonic() < t_end:
            r.bridge.receive(0.01)
            r.bridge.maintain()
        assert r.bridge.counters["reopen_failures"] >= 1
        # ... and comes back when the port does; it commands zero first
        r.mcu.backend = open_backend("serial", role=P.MCU, port=link, create_pty=True)
        deadline = time.monotonic() + 5
        while not r.bridge.link_up and time.monotonic() < deadline:
            r.bridge.receive(0.01)
            r.bridge.maintain()
        assert r.bridge.link_up and r.bridge.counters["reopened"] == 1
        _latch(r)
        np.testing.assert_array_equal(r.mcu.applied, 0.0)
        r.bridge.command([0.5, 0.5, 0.5, 0.5])
        _latch(r)
        assert r.mcu.applied[0] == pytest.approx(0.5)
    finally:
        r.close()


def test_can_bus_off_is_counted_and_recovered(tmp_path) -> None:
    r = Rig("can", tmp_path, reopen_backoff_s=(0.01, 0.1))
    try:
        state = {"v": "error"}
        r.bridge.backend.bus_state = lambda: state["v"]  # the adapter reports bus-off once
        r.bridge.maintain()
        assert r.bridge.counters["bus_off"] == 1 and not r.bridge.link_up
        state["v"] = "active"
        deadline = time.monotonic() + 3
        while not r.bridge.link_up and time.monotonic() < deadline:
            time.sleep(0.01)
            r.bridge.maintain()
        assert r.bridge.link_up and r.bridge.backend.counters["reopen"] == 1
        r.bridge.command([1.0, 0, 0, 0])
        _latch(r)
        assert r.mcu.applied[0] == pytest.approx(1.0)
    finally:
        r.close()


def test_run_io_thread_delivers_readings(rig: Rig) -> None:
    rig.mcu.config = McuConfig(sample_period_ns=PERIOD_NS, mode="realtime")
    stop = threading.Event()
    got: list = []
    t = threading.Thread(target=rig.bridge.run_io, args=(stop, got.extend), daemon=True)
    m = threading.Thread(target=rig.mcu.run_realtime, args=(stop,), daemon=True)
    t.start()
    m.start()
    try:
        deadline = time.monotonic() + 3
        while sum(isinstance(x, EncoderReading) for x in got) < 10 and time.monotonic() < deadline:
            rig.bridge.command([1.0, 1.0, 1.0, 1.0])
            time.sleep(0.01)
    finally:
        stop.set()
        t.join(2)
        m.join(2)
    encs = [x for x in got if isinstance(x, EncoderReading)]
    assert len(encs) >= 10
    stamps = [e.stamp_ns for e in encs]
    assert stamps == sorted(stamps)
    # host-mapped stamps are close to the wall clock (within a second: no timing claim)
    assert abs(stamps[-1] - time.time_ns()) < 1e9
    assert rig.bridge.mcu_state == "ACTIVE" and rig.bridge.mcu_version is not None


def test_emulated_robot_carries_the_trials_sensor_models() -> None:
    """With a sensor model the bus carries what the direct twin would publish: its encoder
    speeds (and counts, if it has them), its IMU; the pose sensor stays off the bus."""
    from mwomr_hil.nodes.placeholder import IdealSensors, PoseSample
    from mwomr_hil.plant.sensors import SensorSuite

    k = 1320 / (2 * math.pi)
    twin = Twin(PAPER, physics_rate_hz=1000.0)
    robot = EmulatedRobot(twin, IdealSensors())
    robot.advance(np.array([3.0, -1.0, 2.0, 0.5]), PERIOD_NS)
    counts, speed, imu = robot.measure(k)
    np.testing.assert_array_equal(speed, twin.omega)  # ideal encoders: the true speeds
    np.testing.assert_array_equal(counts, np.floor(robot.angle * k))  # no counts: firmware's
    assert imu[0] == pytest.approx(twin.velocity[2], abs=1e-15)  # gyro = thetadot, Eq. (1)
    assert [type(s) for s in robot.world] == [PoseSample]

    twin2 = Twin(PAPER, physics_rate_hz=1000.0)
    suite = SensorSuite.from_config({"lidar": {"enabled": False}}, seed=4)
    robot2 = EmulatedRobot(twin2, suite)
    robot2.measure(k)
    robot2.advance(np.array([3.0, -1.0, 2.0, 0.5]), PERIOD_NS)
    counts2, speed2, _ = robot2.measure(k)
    # the suite's own encoder model (counts with its per-wheel scale error, count-difference
    # speed) is what goes on the bus
    assert counts2 is not None and np.all(counts2 == np.round(counts2))
    np.testing.assert_allclose(speed2, np.asarray(counts2) / k / 0.01, atol=1e-9)


def test_mcu_of_another_protocol_major_is_never_driven(rig: Rig) -> None:
    proto = load_protocol()
    v2 = proto.encode(P.VERSION, {"ProtocolMajor": 2, "ProtocolMinor": 0, "FirmwareMajor": 9,
                                  "FirmwareMinor": 0, "FirmwarePatch": 0,
                                  "HardwareRevision": 1, "BuildId": 0})
    rig.bridge.handle_frame(v2)
    assert rig.bridge.health()["protocol_mismatch"]
    assert not rig.bridge.command([2.0, 2.0, 2.0, 2.0])
    _latch(rig)
    np.testing.assert_array_equal(rig.mcu.applied, 0.0)
    assert rig.bridge.counters["refused_protocol"] == 1
    assert "protocol 2.0" in rig.bridge.last_error


@pytest.mark.parametrize("kind", ["can"])
def test_flipped_rollers_profile_end_to_end(tmp_path, kind) -> None:
    """rollers: O: the emulated O robot (by the linear equivalence of profiles.py) gets the
    controller's wheel voltages and reports the spec robot's wheel speeds. The roller
    transform amplifies the bus quantisation in yaw by (L+W)/(W-L) = 19 (0.19/0.01), so the
    tolerances are 19 x the 1 mV / 0.005 rad/s rounding, with margin."""
    r = Rig(kind, tmp_path, "flipped_rollers")
    try:
        r.bridge.config = BridgeConfig(stamp_mode="mcu")
        u = np.array([2.0, 1.0, -1.0, 0.5])
        u -= NULL * (NULL @ u) / 4.0  # as a controller through h+ sends (no null space)
        r.mcu.start_lockstep()
        for _ in range(20):
            (enc,) = r.pump(EncoderReading)
            r.bridge.command(u, stamp_ns=enc.stamp_ns)
            assert r.mcu.lockstep_step()
        np.testing.assert_allclose(r.twin.last_applied_u, u, atol=19 * 5e-4 * 2)
        (enc,) = r.pump(EncoderReading)
        np.testing.assert_allclose(enc.omega, r.twin.omega, atol=19 * 0.005 * 2)
    finally:
        r.close()


class _Sink:
    """A transport that records what the bridge sends (frames are handed in directly)."""

    def __init__(self, yield_in_send: bool = False) -> None:
        self.protocol = load_protocol()
        self.counters: dict = {}
        self.sent: list[Frame] = []
        self._yield = yield_in_send

    def send(self, f: Frame) -> None:
        if self._yield:
            time.sleep(0)  # what a real send does: gives the GIL to the other thread
        self.sent.append(f)

    def shutdown(self) -> None: ...

    def health(self) -> dict:
        return {}

    def commands(self) -> list[dict]:
        return [self.protocol.decode(f)[1] for f in self.sent
                if self.protocol.decode(f)[0] in (P.MOTOR_CMD_A, P.MOTOR_CMD_B)]


def test_command_ahead_of_its_sample_is_held_until_the_sample_arrives() -> None:
    # feedback: truth behind the emulated board: the truth of sample k leaves the MCU emulator
    # before sample k's frames, so the controller can answer k before the bridge knows k. The
    # MCU (lockstep) waits for RefCounter = k: the command must carry k, not k - 1.
    sink = _Sink()
    proto = sink.protocol
    b = Bridge(sink, load_profile("paper_robot"),  # type: ignore[arg-type]
               BridgeConfig(stamp_mode="mcu", epoch_ns=0))
    for f in _sample_frames(proto, 4, 40_000, [0] * 4, [0.0] * 4):  # sample 4 at 40 ms
        b.handle_frame(f)
    b.command([1.0, 0, 0, 0], stamp_ns=40_000_000)  # answers a known sample: sent at once
    assert [c["RefCounter"] for c in sink.commands()] == [4, 4]
    b.command([2.0, 0, 0, 0], stamp_ns=50_000_000)  # answers sample 5, not received yet
    assert len(sink.commands()) == 2 and b.counters["held_for_sample"] == 1
    b.handle_frame(_sample_frames(proto, 5, 50_000, [0] * 4, [0.0] * 4)[0])  # its time frame
    cmds = sink.commands()
    assert [c["RefCounter"] for c in cmds] == [4, 4, 5, 5]
    assert cmds[2]["VoltageCh1"] != 0.0 and cmds[2]["Enable"] == 1
    assert b.error_counts().get("held_timeout", 0) == 0


def _held_bridge(now: list[int] | None = None) -> tuple[_Sink, Bridge]:
    """A bridge with MCU stamps (epoch 0) and hold_s = 20 ms, on the clock ``now[0]`` [ns]
    (None: the real one), which has received sample 4 (at 40 ms)."""
    sink = _Sink()
    clock = {} if now is None else {"mono_ns": lambda: now[0]}
    b = Bridge(sink, load_profile("paper_robot"),  # type: ignore[arg-type]
               BridgeConfig(stamp_mode="mcu", epoch_ns=0, hold_s=0.02), **clock)
    for f in _sample_frames(sink.protocol, 4, 40_000, [0] * 4, [0.0] * 4):
        b.handle_frame(f)
    return sink, b


def test_held_command_goes_out_after_hold_s_and_with_a_newer_command() -> None:
    now = [0]
    sink, b = _held_bridge(now)
    b.command([1.0, 0, 0, 0], stamp_ns=90_000_000)  # a sample that never comes
    now[0] = 19_000_000
    b.maintain()
    assert sink.commands() == []  # still within hold_s = 20 ms
    now[0] = 20_000_000
    b.maintain()
    assert [c["RefCounter"] for c in sink.commands()] == [4, 4]  # the last counter, as before
    assert b.error_counts()["held_timeout"] == 1
    b.command([1.0, 0, 0, 0], stamp_ns=100_000_000)
    b.command([2.0, 0, 0, 0], stamp_ns=110_000_000)  # the held one goes out first
    assert len(sink.commands()) == 4 and b.counters["held_superseded"] == 1
    # stamp_mode host: stamps are the host's clock, never held
    h = Bridge(_Sink(), load_profile("paper_robot"), BridgeConfig())  # type: ignore[arg-type]
    h.command([1.0, 0, 0, 0], stamp_ns=10**18)
    assert len(h.backend.commands()) == 2 and h.counters["held_for_sample"] == 0


def test_a_held_command_sent_at_hold_s_goes_again_when_its_sample_comes() -> None:
    # under load the sample can come later than hold_s: the command went out with the last
    # counter, which a lockstep board never latches for the new sample, so the trial faulted
    # ("no command answering sample k", held_timeout 1: a helper's report); now it is sent
    # again with the sample's counter when the sample arrives
    now = [0]
    sink, b = _held_bridge(now)
    b.command([2.0, 0, 0, 0], stamp_ns=50_000_000)  # answers sample 5, not received yet
    now[0] = 20_000_000
    b.maintain()
    assert [c["RefCounter"] for c in sink.commands()] == [4, 4]  # at hold_s: the last counter
    b.handle_frame(_sample_frames(sink.protocol, 5, 50_000, [0] * 4, [0.0] * 4)[0])
    cmds = sink.commands()
    assert [c["RefCounter"] for c in cmds] == [4, 4, 5, 5] and cmds[2]["VoltageCh1"] != 0.0
    assert b.counters["held_resent"] == 1 and b.error_counts()["held_timeout"] == 1
    b.handle_frame(_sample_frames(sink.protocol, 6, 60_000, [0] * 4, [0.0] * 4)[0])
    assert len(sink.commands()) == 4  # once only
    # a newer command in between: the old one is not sent again
    b.command([3.0, 0, 0, 0], stamp_ns=80_000_000)  # sample 8: held
    now[0] = 50_000_000
    b.maintain()  # sent at hold_s with counter 6
    b.command([4.0, 0, 0, 0], stamp_ns=60_000_000)  # a command for a known sample
    n = len(sink.commands())
    b.handle_frame(_sample_frames(sink.protocol, 8, 80_000, [0] * 4, [0.0] * 4)[0])
    assert len(sink.commands()) == n and b.counters["held_resent"] == 1


def test_a_command_sent_at_hold_s_is_not_sent_again_after_the_deadman() -> None:
    # sent at hold_s (20 ms) with the last counter; the deadman (80 ms) zeroes the motors;
    # its sample comes after that: sending it again would drive the zeroed motors (a review)
    now = [0]
    sink, b = _held_bridge(now)
    b.command([2.0, 0, 0, 0], stamp_ns=50_000_000)
    now[0] = 20_000_000
    b.maintain()
    now[0] = 101_000_000
    b.maintain()
    assert b.deadman_active and sink.commands()[-1]["Enable"] == 0
    n = len(sink.commands())
    b.handle_frame(_sample_frames(sink.protocol, 5, 50_000, [0] * 4, [0.0] * 4)[0])
    assert len(sink.commands()) == n and b.counters["held_resent"] == 0


def test_unknown_mcu_state_is_named_and_counted_and_a_failing_frame_keeps_the_loop() -> None:
    sink = _Sink()
    proto = sink.protocol
    b = Bridge(sink, load_profile("paper_robot"))  # type: ignore[arg-type]
    # State is an 8-bit signal: a newer firmware's state 9 is not in STATE_NAMES
    assert len(P.STATE_NAMES) < 9
    msg = proto.message(P.MCU_HEARTBEAT)  # encoded without the DBC's range check
    b.handle_frame(Frame(msg.frame_id, bytes(msg.encode(
        {sg.name: (9 if sg.name == "State" else 0) for sg in msg.signals}, strict=False))))
    assert b.mcu_state == "STATE_9" and b.error_counts()["unknown_mcu_states"] == 1

    class Boom(Exception):
        pass

    def boom(frame: Frame) -> list:
        raise Boom("a handler bug")

    class One:  # a transport that delivers one frame
        protocol = proto
        counters: dict = {}

        def recv(self, timeout):
            return Frame(0x123, bytes(8))

    b.backend = One()  # type: ignore[assignment]
    b.handle_frame = boom  # type: ignore[method-assign]
    assert b.receive(0.0) == []  # not raised: run_io (and its deadman) would have ended
    assert b.error_counts()["handler_errors"] == 1 and "Boom: a handler bug" in b.last_error


def test_command_frame_pairs_from_two_threads_never_interleave() -> None:
    # the node thread's commands and the I/O thread's zeroes (deadman, repeats): each A/B pair
    # shares one Seq and goes out back to back, else the MCU drops both halves as unpaired
    sink = _Sink(yield_in_send=True)
    b = Bridge(sink, load_profile("paper_robot"))  # type: ignore[arg-type]
    n = 300

    def zeroes() -> None:
        for _ in range(n):
            b._send_zero()

    t = threading.Thread(target=zeroes)
    t.start()
    for _ in range(n):
        b.command([1.0, 0, 0, 0])
    t.join()
    names = [proto_name for proto_name, _ in (sink.protocol.decode(f) for f in sink.sent)]
    sigs = sink.commands()
    assert len(sigs) == 4 * n
    assert names == [P.MOTOR_CMD_A, P.MOTOR_CMD_B] * (2 * n)
    assert all(sigs[i]["Seq"] == sigs[i + 1]["Seq"] for i in range(0, len(sigs), 2))


def test_reopen_zeroes_only_a_bridge_that_drove_the_motors() -> None:
    # a lone zero after a reopen latches the MCU ACTIVE and its watchdog trips 200 ms later:
    # a WatchdogTripped fault that stays, on a robot nobody drove
    from mwomr_hil.bridge.errors import BackendError

    class Reopenable(_Sink):
        def reopen(self) -> None: ...

    for driven in (False, True):
        now = [0]
        sink = Reopenable()
        b = Bridge(sink, load_profile("paper_robot"),  # type: ignore[arg-type]
                   BridgeConfig(reopen_backoff_s=(0.05, 1.0)), mono_ns=lambda: now[0])
        if driven:
            b.command([1.0, 0, 0, 0])
        b._link_failed(BackendError("cable pulled"))
        n = len(sink.commands())
        now[0] = 60_000_000  # past the first backoff
        b.maintain()
        assert b.link_up and b.counters["reopened"] == 1
        after = sink.commands()[n:]
        assert ([c["Enable"] for c in after] == [0, 0]) if driven else after == [], after


def test_sample_arriving_between_the_check_and_the_hold_releases_the_command() -> None:
    # the race the hold must survive (review): the I/O thread takes sample 5's time frame
    # after command() found sample 5 unknown but before it stored the held command. Before,
    # the command then waited the whole hold_s (20 ms, a lockstep stall) and was counted
    # held_timeout; now the sample's bookkeeping and the hold are one step under _tx_lock.
    now = [0]
    sink = _Sink()
    proto = sink.protocol
    b = Bridge(sink, load_profile("paper_robot"),  # type: ignore[arg-type]
               BridgeConfig(stamp_mode="mcu", epoch_ns=0), mono_ns=lambda: now[0])
    for f in _sample_frames(proto, 4, 40_000, [0] * 4, [0.0] * 4):
        b.handle_frame(f)
    io: list[threading.Thread] = []
    check = b._ahead

    def ahead(stamp: int | None) -> bool:
        r = check(stamp)
        t = threading.Thread(target=b.handle_frame,
                             args=(_sample_frames(proto, 5, 50_000, [0] * 4, [0.0] * 4)[0],))
        t.start()
        t.join(0.2)  # it waits for the lock command() holds (before: it ran through at once)
        io.append(t)
        return r

    b._ahead = ahead  # type: ignore[method-assign]
    b.command([2.0, 0, 0, 0], stamp_ns=50_000_000)
    io[0].join(5.0)
    assert not io[0].is_alive()
    assert [c["RefCounter"] for c in sink.commands()] == [5, 5]  # sent when the sample came
    assert b._held is None and b.error_counts().get("held_timeout", 0) == 0
    with pytest.raises(ValueError, match="hold_s = 0.1 must be shorter than deadman_s"):
        BridgeConfig(hold_s=0.1, deadman_s=0.08)


def test_refused_command_drops_a_held_one() -> None:
    # a held command (its sample not in yet) followed by a refused one (non-finite): the zero
    # goes out, and the held command must not drive the motors afterwards
    sink, b = _held_bridge()
    proto = sink.protocol
    b.command([2.0, 0, 0, 0], stamp_ns=50_000_000)  # held for sample 5
    assert b.command([math.nan, 0, 0, 0], stamp_ns=50_000_000) is False
    b.handle_frame(_sample_frames(proto, 5, 50_000, [0] * 4, [0.0] * 4)[0])
    assert [c["Enable"] for c in sink.commands()] == [0, 0]  # only the zero went out
    assert b.counters["held_superseded"] == 1


def test_bridge_node_whose_bus_io_ended_stays_faulted_through_prepare_and_start(
        tmp_path) -> None:
    """The manager repeats 'prepare' until every node is ready (manager.PREPARE_REPEAT_S): a
    bridge whose bus I/O loop has ended must answer each prepare/start with 'faulted' and the
    reason, under the trial's name (the manager ends the trial on it), never 'ready'. The
    I/O failure is forced (run_io raises) on a real bridge, node and Zenoh session; the
    end-to-end trial behind the bridge is tests/test_bridge_trial.py."""
    from mwomr_hil.msgs.codec import ns_to_time
    from mwomr_hil.msgs.types import TrialControl
    from mwomr_hil.nodes.bridge_node import BridgeNode
    from mwomr_hil.nodes.runtime import ZenohOptions
    r = Rig("can", tmp_path)

    def broken(stop, sink) -> None:
        raise RuntimeError("bus gone")
    r.bridge.run_io = broken  # type: ignore[method-assign]
    try:
        with ZenohOptions(mode="peer", multicast_scouting=False).open() as s, \
                BridgeNode(s, "bridgefault", r.bridge) as node:
            deadline = time.monotonic() + 10  # a liveness bound for the I/O thread
            while node._io_failed is None and time.monotonic() < deadline:
                time.sleep(0.01)
            assert node._io_failed == "bridge I/O loop: RuntimeError('bus gone')"

            def control(command: str) -> None:
                node.on_trial_control(TrialControl(
                    timestamp=ns_to_time(1), seq=0, command=command,  # type: ignore[arg-type]
                    trial="t1", epoch_ns=1_000_000_000, digest=""), 0)
            for command in ("prepare", "prepare", "start"):
                control(command)
                assert (node.state, node.trial, node.reason) == (
                    "faulted", "t1", "bridge I/O loop: RuntimeError('bus gone')"), command
            control("stop")
            assert node.state == "idle"  # the manager's wait for the end of the trial
            control("prepare")
            assert node.state == "faulted"  # and the next trial faults on it too
    finally:
        r.close()


@pytest.mark.parametrize("kind", ["can", "serial"])
def test_next_trials_first_command_ahead_of_its_sample_is_held_for_it(tmp_path, kind) -> None:
    """Two lockstep trials back to back behind the bridge (``feedback: truth``), with the
    race of the second trial's start provoked: its first command reaches the bridge node
    before the bridge has read that trial's first sample (the truth leaves the emulated board
    before the sample's frames). A lockstep trial runs faster than real time, so the first
    trial's last stamps (epoch 1 + 40 ms here) are past the second trial's epoch (epoch 1 +
    20 ms); the bridge used to judge the command against the first trial's last sample,
    found it not ahead and sent it at once with that sample's counter (4), and the MCU,
    waiting for RefCounter 5, timed out ('no command answering sample 200', 3 of 20 runs of
    ci_smoke behind either bus). The new epoch now forgets the old trial's samples
    (Bridge.set_epoch, on 'prepare'), so the command is held for its sample. Real bridge
    node, real transport; the bridge's I/O is pumped by hand to fix the order."""
    from mwomr_hil.msgs.codec import ns_to_time
    from mwomr_hil.msgs.types import TrialControl, WheelCommand
    from mwomr_hil.nodes.bridge_node import BridgeNode
    from mwomr_hil.nodes.runtime import ZenohOptions
    r = Rig(kind, tmp_path, stamp_mode="mcu")
    r.mcu.config = McuConfig(sample_period_ns=PERIOD_NS, mode="lockstep", clock="sim",
                             lockstep_timeout_s=1.0)
    n = 5
    e1 = 1_700_000_000_000_000_000
    e2 = e1 + 20_000_000  # trial 1 (5 steps, 50 ms simulated) took 20 ms of wall time
    try:
        with ZenohOptions(mode="peer", multicast_scouting=False).open() as s:
            node = BridgeNode(s, "bridge2trials", r.bridge)  # not opened: no I/O thread
            try:
                def control(command: str, trial: str, epoch: int = 0) -> None:
                    node.on_trial_control(TrialControl(
                        timestamp=ns_to_time(1), seq=0, command=command,  # type: ignore[arg-type]
                        trial=trial, epoch_ns=epoch, digest=""), 0)

                def answer(stamp: int) -> None:
                    node.on_command(WheelCommand(timestamp=ns_to_time(stamp), seq=0,
                                                 u=[1.0, 1.0, 1.0, 1.0]), 0)

                def sample() -> EncoderReading:
                    (enc,) = r.pump(EncoderReading)
                    r.pump(ImuReading)
                    r.pump(AppliedReading)  # the last frame of the sample
                    return enc

                control("prepare", "t1", e1)
                control("start", "t1", e1)
                r.mcu.start_lockstep()
                for k in range(n):
                    enc = sample()  # the usual order: the sample, then its command
                    assert (enc.counter, enc.stamp_ns) == (k, e1 + k * PERIOD_NS)
                    answer(enc.stamp_ns)
                    assert r.mcu.lockstep_step(send_next=k < n - 1)
                control("stop", "t1")
                assert e1 + (n - 1) * PERIOD_NS > e2  # trial 1's last stamp: past epoch 2
                # trial 2: a new twin, the MCU (= trial) clock at 0 again
                control("prepare", "t2", e2)
                control("prepare", "t2", e2)  # the manager repeats it: nothing changes
                control("start", "t2", e2)
                r.mcu.robot = EmulatedRobot(Twin(PAPER, physics_rate_hz=1000.0))
                r.mcu.start_lockstep()  # sample 5, MCU time 0: stamp e2
                answer(e2)  # the provoked race: before the bridge read sample 5's frames
                for k in range(3):
                    enc = sample()
                    assert (enc.counter, enc.stamp_ns) == (n + k, e2 + k * PERIOD_NS)
                    if k:
                        answer(enc.stamp_ns)
                    assert r.mcu.lockstep_step(), k  # before: LockstepTimeout at k = 0
                assert r.mcu.last_ref == n + 2
                assert r.bridge.counters["held_for_sample"] == 1  # held, not sent with 4
                assert r.bridge.error_counts().get("held_timeout", 0) == 0
                assert r.bridge.counters["stray_frames"] == 0
            finally:
                node.close()
    finally:
        r.close()


def test_bridge_epoch_forgets_the_old_trials_samples_only_for_mcu_stamps() -> None:
    """Bridge.set_epoch: a new epoch in stamp_mode "mcu" drops the last sample, the stamp ->
    counter map and a command still held for an old sample; the same epoch again or host
    stamps keep them."""
    sink, b = _held_bridge()
    proto = sink.protocol
    b.command([1.0, 0, 0, 0], stamp_ns=50_000_000)  # held for sample 5
    b.set_epoch(0)  # the same epoch (a repeated 'prepare'): nothing forgotten
    assert b._held is not None and b._sample is not None
    b.set_epoch(30_000_000)
    assert b.config.epoch_ns == 30_000_000
    assert b._held is None and b._sample is None and not b._stamp_to_counter
    assert b.counters["held_dropped"] == 1
    b.command([2.0, 0, 0, 0], stamp_ns=30_000_000)  # before the first sample of the epoch:
    assert sink.commands() == [] and b.counters["held_for_sample"] == 2  # held for it
    b.handle_frame(_sample_frames(proto, 5, 0, [0] * 4, [0.0] * 4)[0])  # MCU time 0
    cmds = sink.commands()
    assert [(c["RefCounter"], c["Enable"]) for c in cmds] == [(5, 1)] * 2
    assert cmds[0]["VoltageCh1"] == 2.0  # the held command of the old epoch never went out
    h = Bridge(_Sink(), load_profile("paper_robot"), BridgeConfig())  # type: ignore[arg-type]
    for f in _sample_frames(proto, 4, 40_000, [0] * 4, [0.0] * 4):
        h.handle_frame(f)
    h.set_epoch(30_000_000)  # host stamps do not depend on it
    assert h._sample is not None and h._stamp_to_counter


def test_lockstep_timeout_says_what_the_host_sent(tmp_path) -> None:
    """The MCU's lockstep fault names what came from the host since the sample: nothing
    (no bridge), heartbeats only (the bridge is up, no command reached it), or commands for
    another sample and zeros (it used to ask 'is the bridge running?' in every case, also
    when the bridge was up and sent the wrong counter)."""
    from mwomr_hil.bridge.mcu_emulator import LockstepTimeout
    r = Rig("serial", tmp_path)
    try:
        r.mcu.config = replace(r.mcu.config, lockstep_timeout_s=0.2)
        r.mcu.start_lockstep()  # sample 0
        with pytest.raises(LockstepTimeout) as exc:
            r.mcu.lockstep_step()
        assert str(exc.value) == (
            "no command answering sample 0 within 0.2 s: no command since it; nothing from "
            "the host ever (is the bridge running, on this bus?)")
        r.bridge.maintain()  # a heartbeat
        with pytest.raises(LockstepTimeout) as exc:
            r.mcu.lockstep_step()
        assert str(exc.value).endswith(
            ": no command since it; the bridge is up (its frames arrive): is the controller "
            "answering?")
        r.bridge._send_channels(np.ones(4), enable=True, ref=255)  # another sample's counter
        r.bridge._send_zero()
        with pytest.raises(LockstepTimeout) as exc:
            r.mcu.lockstep_step()
        assert str(exc.value) == (
            "no command answering sample 0 within 0.2 s: the MCU latched 1 drive command(s) "
            "for another sample (the last with RefCounter 255) and 1 zero(s) (Enable 0: the "
            "bridge's deadman or a refused command) since it; the bridge is up (its frames "
            "arrive): its commands carried another sample's counter")
    finally:
        r.close()
