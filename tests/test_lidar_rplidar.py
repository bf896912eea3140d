"""RPLIDAR A1/A2 driver (issue 4, item 5): protocol codec against the protocol document's
byte layouts, resync after garbage, revolutions assembled from an emulated device on a
pseudo-terminal (os.openpty) that ray-casts the room map, the localiser fitting them, and
``mwomr-hil node lidar`` publishing ``sensors/lidar`` over Zenoh.

Byte layouts: Slamtec "RPLIDAR Interface Protocol and Application Notes" (A1 & A2):
requests ``A5 cmd``; descriptors SCAN ``A5 5A 05 00 00 40 81``, GET_INFO
``A5 5A 14 00 00 00 04``, GET_HEALTH ``A5 5A 03 00 00 00 06``; a node is
``quality<<2 | !S<<1 | S``, ``angle_q6[6:0]<<1 | 1``, ``angle_q6[14:7]``, ``distance_q2`` LE.
"""

from __future__ import annotations

import math
import signal
import sys
import time
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest

from mwomr_hil.estimation.lidar_loc import LidarLocalizer
from mwomr_hil.lidar.emulator import BANNER, RplidarEmulator
from mwomr_hil.lidar.rplidar import (CMD_GET_HEALTH, CMD_GET_INFO, CMD_RESET, CMD_SCAN,
                                     CMD_STOP, DESCRIPTORS, Descriptor, DeviceInfo, Health,
                                     MeasurementNode, NodeStream, RplidarDriver, RplidarError,
                                     ScanAssembler, bin_revolution, decode_node, encode_node,
                                     parse_request, request)
from mwomr_hil.msgs.types import LaserScan
from mwomr_hil.nodes.convert import message_to_sample
from mwomr_hil.plant.sensors import RoomMap

from nodes_support import Procs, endpoint, isolated, log_of, robot_id, wait_until

DEG = math.pi / 180.0


# ----------------------------------------------------------------------------- codec
def test_requests_and_descriptors_are_the_protocols_bytes() -> None:
    assert request(CMD_SCAN) == bytes.fromhex("a520")
    assert request(CMD_STOP) == bytes.fromhex("a525")
    assert request(CMD_RESET) == bytes.fromhex("a540")
    assert request(CMD_GET_INFO) == bytes.fromhex("a550")
    assert request(CMD_GET_HEALTH) == bytes.fromhex("a552")
    # a payload request (e.g. A2 motor PWM 0xF0, 2 bytes 660 = 0x0294): checksum = XOR of
    # A5 F0 02 94 02 = 0xA5 ^ 0xF0 ^ 0x02 ^ 0x94 ^ 0x02 = 0xC1 (hand)
    assert request(0xF0, bytes((0x94, 0x02))) == bytes.fromhex("a5f0029402c1")
    assert parse_request(bytes.fromhex("a5f0029402c1")) == (0xF0, bytes((0x94, 0x02)), 6)
    assert parse_request(bytes.fromhex("a5f0029402c2"))[0] == -1  # bad checksum: skipped
    assert DESCRIPTORS[CMD_SCAN].encode() == bytes.fromhex("a55a0500004081")
    assert DESCRIPTORS[CMD_GET_INFO].encode() == bytes.fromhex("a55a1400000004")
    assert DESCRIPTORS[CMD_GET_HEALTH].encode() == bytes.fromhex("a55a0300000006")
    # 0x40000005: length = low 30 bits = 5, mode = top 2 bits = 1 (multiple responses)
    assert Descriptor.decode(bytes.fromhex("a55a0500004081")) == Descriptor(5, 1, 0x81)
    with pytest.raises(RplidarError, match="not a response descriptor"):
        Descriptor.decode(bytes.fromhex("a55b0500004081"))


def test_info_and_health_packets() -> None:
    info = DeviceInfo(model=0x18, firmware_major=1, firmware_minor=29, hardware=7,
                      serial=bytes(range(16)))
    b = info.encode()
    assert b[:4] == bytes((0x18, 29, 1, 7))  # model, firmware_minor, firmware_major, hardware
    assert DeviceInfo.decode(b) == info and info.firmware == "1.29"
    assert info.serial_hex == "000102030405060708090A0B0C0D0E0F"  # LSB first
    h = Health.decode(bytes((2, 0x34, 0x12)))
    assert (h.status, h.error_code, h.name) == (2, 0x1234, "error")  # u16 little-endian


def test_measurement_node_by_hand() -> None:
    """start, quality 47, 90 deg, 1500 mm: angle_q6 = 90 * 64 = 5760 = 0x1680,
    distance_q2 = 1500 * 4 = 6000 = 0x1770:
      byte0 = 47 << 2 | !S=0 << 1 | S=1 = 0xBD; byte1 = (0x1680 & 0x7F) << 1 | C=1 = 0x01;
      byte2 = 0x1680 >> 7 = 0x2D; bytes 3, 4 = 0x70, 0x17."""
    b = encode_node(True, 47, 5760, 6000)
    assert b == bytes((0xBD, 0x01, 0x2D, 0x70, 0x17))
    n = decode_node(b)
    assert n == MeasurementNode(True, 47, 5760, 6000)
    assert n.angle_deg == 90.0 and n.distance_m == 1.5
    # not a start: S = 0, !S = 1
    assert encode_node(False, 10, 1, 4)[0] == (10 << 2) | 0b10
    # check bits: S == !S, or C == 0, is not a node
    assert decode_node(bytes((0xBF, 0x01, 0x2D, 0x70, 0x17))) is None
    assert decode_node(bytes((0xBD, 0x00, 0x2D, 0x70, 0x17))) is None


def test_stream_resyncs_after_garbage_in_any_chunking() -> None:
    nodes = [encode_node(i == 0, 47, i * 64, 4000 + i) for i in range(200)]
    garbage = bytes((0xFF, 0x00, 0x00)) + BANNER  # 0xFF: S == !S, 0x00: C = 0: never a node
    data = b"".join(nodes[:50]) + garbage + b"".join(nodes[50:])
    rng = np.random.default_rng(0)
    for _ in range(5):
        st = NodeStream()
        got: list[MeasurementNode] = []
        i = 0
        while i < len(data):
            k = int(rng.integers(1, 40))
            got += st.feed(data[i:i + k])
            i += k
        want = [decode_node(b) for b in nodes]
        # every real node comes out, in order; a few junk windows of the banner can pass the
        # two check bits (1 in 4 of random windows), they are extra nodes, never lost ones
        it = iter(got)
        assert all(any(g == w for g in it) for w in want)
        assert st.resync_bytes >= 3 and len(got) - 200 <= len(BANNER) // 5


def test_binning_interpolates_between_samples_not_across_edges() -> None:
    """Samples at 0.5 + i degrees (clockwise) on a range that grows linearly with bearing:
    the bins at integer degrees get the linear interpolation exactly (hand: bearing
    b = -theta; bin k at b = k deg lies half-way between the samples at b = k - 0.5 and
    k + 0.5 deg); an edge (a 1 m step) is not interpolated across."""
    nodes = []
    for i in range(360):
        theta = 0.5 + i  # [deg] clockwise
        b = (-theta) % 360.0
        r_mm = 1000.0 + b if b < 180 else 3000.0  # step at b = 180
        nodes.append(MeasurementNode(i == 0, 47, int(theta * 64), int(round(r_mm * 4))))
    r, q, valid = bin_revolution(nodes, 360)
    assert valid == 360
    k = np.arange(1, 179)
    np.testing.assert_allclose(r[k], (1000.0 + k) / 1000.0, atol=1e-6)
    assert r[180] in (3.0, pytest.approx(1.1795)) and r[200] == 3.0  # nearest at the edge
    assert np.all(q[r > 0] == 47)


# ----------------------------------------------------------------------------- emulated device
@pytest.fixture
def device() -> Any:
    pose = [0.4, -0.3, 0.5]
    emu = RplidarEmulator(pose=lambda: pose, jitter_deg=0.1, range_sigma=0.005, seed=3)
    emu.pose_list = pose
    emu.start()
    try:
        yield emu
    finally:
        emu.close()


def read_scans(drv: RplidarDriver, n: int, timeout_s: float = 10.0) -> list:
    scans: list = []
    wait_until(lambda: (scans.extend(drv.read_scans()), len(scans) >= n)[1], timeout_s,
               f"{n} scans from the emulated RPLIDAR")
    return scans


def test_driver_info_health_and_scans_fit_the_map(device: RplidarEmulator) -> None:
    with RplidarDriver(device.port, timeout_s=2.0) as drv:
        info = drv.get_info()
        assert (info.model, info.firmware) == (0x18, "1.29")
        assert drv.get_health() == Health(0, 0)
        drv.start_scan()
        scans = read_scans(drv, 4)
        c = drv.counters()
        assert c["incomplete_revolutions"] == 0 and c["out_of_order_nodes"] == 0
    assert device.requests[CMD_GET_INFO] == 1 and device.requests[CMD_SCAN] == 1
    wait_until(lambda: device.requests.get(CMD_STOP, 0) >= 1, 5, "STOP")  # close() stops it
    room = device.room
    loc = LidarLocalizer(room)
    truth = np.array(device.pose_list)
    for s in scans:
        assert s.ranges.shape == (360,) and s.n_nodes == 360 and np.all(s.ranges > 0)
        # the ranges are the map's, bearing by bearing (5 mm noise + interpolation)
        exp = room.raycast(truth[:2], truth[2] + s.mount_yaw + s.angle_min
                           + s.angle_increment * np.arange(360))
        assert np.sqrt(np.mean((s.ranges - exp) ** 2)) < 0.01
        # and the localiser recovers the pose from a prior 3 cm / 3 deg off (issue 4: within
        # 1 cm and 0.5 deg)
        fit = loc.fit(s, truth + np.array([0.03, -0.03, 3 * DEG]))
        assert fit.ok, fit.reason
        assert np.hypot(*(fit.pose[:2] - truth[:2])) < 0.01
        assert abs(fit.pose[2] - truth[2]) < 0.5 * DEG


def test_driver_resyncs_after_garbage_and_reset_banner(device: RplidarEmulator) -> None:
    with RplidarDriver(device.port, timeout_s=2.0) as drv:
        drv.start_scan()
        read_scans(drv, 1)
        # line noise mid-stream: 200 random bytes (a quarter of random 5-byte windows pass
        # the two check bits; the assembler's angle-order check catches most of those)
        junk = np.random.default_rng(5).integers(0, 256, 200, dtype=np.uint8).tobytes()
        device.inject(junk)
        scans = read_scans(drv, 3)
        c = drv.counters()
        assert c["resync_bytes"] >= 50 and c["resync_bytes"] + 5 * c["out_of_order_nodes"] \
            >= 100
        loc = LidarLocalizer(device.room)
        truth = np.array(device.pose_list)
        for s in scans[1:]:  # the revolutions after the noise are whole and fit the map
            assert 360 <= s.n_nodes <= 370
            fit = loc.fit(s, truth + np.array([0.02, 0.02, 2 * DEG]))
            assert fit.ok and np.hypot(*(fit.pose[:2] - truth[:2])) < 0.01
        # RESET: the A1 prints a text banner; the next response's search for A5 5A skips it
        drv.reset()
        time.sleep(0.05)
        assert drv.get_health().name == "good"
        assert device.requests[CMD_RESET] == 1


def test_driver_reports_a_silent_port() -> None:
    emu = RplidarEmulator()  # not started: nobody answers
    try:
        with RplidarDriver(emu.port, timeout_s=0.2) as drv:
            with pytest.raises(RplidarError, match="GET_INFO: timed out after 0.2 s"):
                drv.get_info()
    finally:
        emu.close()


def test_assembler_drops_partial_and_short_revolutions() -> None:
    reads = iter([7, 8, 9, 10])  # one read per revolution (no backlog: see the test below)
    asm = ScanAssembler(min_nodes=100, clock=lambda: next(reads))
    part = [MeasurementNode(False, 47, i * 64, 4000) for i in range(50)]  # before a start
    rev = [MeasurementNode(i == 0, 47, i * 64, 4000) for i in range(360)]
    short = [MeasurementNode(i == 0, 47, i * 64, 4000) for i in range(20)]
    out = [s for chunk in (part + rev, short, rev, rev[:1]) for s in asm.push(chunk)]
    assert [s.n_nodes for s in out] == [360, 360] and asm.incomplete == 1
    assert out[0].t_ns == 7 and np.allclose(out[0].ranges, 1.0)
    assert asm.coalesced == 0


def test_revolution_is_stamped_with_its_last_node_and_carries_its_period() -> None:
    """Each push is a read of the port at ``clock()``: the revolution is stamped with the read
    that delivered its last node (not the one of its start flag, nor of the next start
    flag), and its period runs from its start flag's read to the next one's."""
    reads = iter([1_000, 2_000, 3_000, 4_000, 5_000])
    asm = ScanAssembler(min_nodes=100, clock=lambda: next(reads))
    rev = [MeasurementNode(i == 0, 47, i * 64, 4000) for i in range(360)]
    assert asm.push(rev[:100]) == []  # read at 1000: the start flag
    assert asm.push(rev[100:359]) == []  # 2000
    assert asm.push(rev[359:]) == []  # 3000: the last node
    assert asm.push([]) == []  # nothing read: no clock
    (s,) = asm.push(rev[:1])  # 4000: the next start flag completes the revolution
    assert (s.t_ns, s.period_ns, s.n_nodes) == (3_000, 3_000, 360)
    (s,) = asm.push(rev[1:] + rev[:1])  # 5000: a whole revolution and the next start flag
    assert (s.t_ns, s.period_ns) == (5_000, 1_000)


def test_bins_come_clockwise_in_time_from_the_protocols_bytes() -> None:
    """Node j of a revolution (in time) is sent at angle_q6 = 64 j (j degrees, clockwise
    from the 0-degree axis: the protocol's geometry figure), the start flag on j = 0. Its
    CCW bearing is -j degrees, the bin (360 - j) mod 360: in time the bins come 0, 359, 358,
    ..., 1, whatever the mount yaw (it turns the scan's pose, not its bins). Each node's
    distance encodes j (1 m + j mm, within the binning's 50 mm interpolation gap), so every
    bin's range gives back when it was taken: ``beam_time_positions(..., cw=True)``, the
    de-skew's ``scan_direction: cw``."""
    from mwomr_hil.estimation.lidar_loc import beam_time_positions
    data = b"".join(encode_node(j == 0, 47, 64 * j, 4 * (1000 + j)) for j in range(360))
    data += encode_node(True, 47, 0, 4000)  # the next revolution's start flag
    for mount in (math.pi / 2, -0.3):
        asm = ScanAssembler(min_nodes=100, mount_yaw=mount, clock=lambda: 1)
        (scan,) = asm.push(NodeStream().feed(data))
        j = np.rint((scan.ranges - 1.0) * 1000.0).astype(int)  # time position of each bin
        np.testing.assert_allclose(scan.ranges, 1.0 + j * 1e-3, rtol=0, atol=1e-9)
        assert list(np.argsort(j)[:4]) == [0, 359, 358, 357] and np.argmax(j) == 1
        np.testing.assert_array_equal(j, beam_time_positions(360, np.arange(360), cw=True))
        assert not np.array_equal(j, beam_time_positions(360, np.arange(360)))


# ----------------------------------------------------------------------------- the node
def test_lidar_node_publishes_scans_over_zenoh(device: RplidarEmulator, tmp_path: Path) -> None:
    robot = robot_id("lidar")
    ep = endpoint()
    procs = Procs(tmp_path)
    got: list[LaserScan] = []
    dec = msgspec.json.Decoder(LaserScan)
    try:
        with isolated(listen=ep).open() as s:
            sub = s.declare_subscriber(f"mwomr/{robot}/sensors/lidar",
                                       lambda smp: got.append(dec.decode(smp.payload.to_bytes())))
            p = procs.start([sys.executable, "-m", "mwomr_hil.cli", "node", "lidar", "--port",
                             device.port, "--robot", robot, "--no-multicast-scouting",
                             "--connect", ep], "lidar")
            wait_until(lambda: len(got) >= 3 or p.poll() is not None, 30,
                       "3 LaserScans from the lidar node")
            assert len(got) >= 3, log_of(p)
            p.send_signal(signal.SIGTERM)
            assert p.wait(timeout=15) == 0, log_of(p)
            sub.undeclare()
    finally:
        procs.kill_all()
    wait_until(lambda: device.requests.get(CMD_STOP, 0) >= 1, 5,
               "STOP")  # the node stopped the scan on SIGTERM
    assert "RPLIDAR model 0x18, firmware 1.29" in log_of(p)
    truth = np.array(device.pose_list)
    loc = LidarLocalizer(RoomMap.from_config(None))
    for m in got[-2:]:
        assert m.frame_id == "base" and len(m.ranges) == 360 and len(m.intensities) == 360
        sample = message_to_sample(m, 0)  # the estimator node's conversion
        assert sample.mount_yaw == pytest.approx(math.pi / 2)
        fit = loc.fit(sample, truth + np.array([0.02, 0.02, -2 * DEG]))
        assert fit.ok and np.hypot(*(fit.pose[:2] - truth[:2])) < 0.01
        assert abs(fit.pose[2] - truth[2]) < 0.5 * DEG


def test_a_backlog_of_whole_revolutions_in_one_read_keeps_the_newest() -> None:
    # review finding: a late reader gets several revolutions in one read; all of them got
    # that read's time as their stamp and period 0, and the estimator then dropped the
    # repeated stamps as out of order. Of the revolutions read whole at once only the newest
    # is kept (counted coalesced); one begun in an earlier read keeps its own stamp.
    reads = iter([1_000_000, 2_000_000, 400_000_000])
    asm = ScanAssembler(min_nodes=100, clock=lambda: next(reads))
    rev = [MeasurementNode(i == 0, 47, i * 64, 4000) for i in range(360)]
    assert asm.push(rev[:1]) == [] and asm.push(rev[1:]) == []  # revolution A
    out = asm.push(rev + rev + rev[:1])  # B, C and D's start flag in one read
    assert [(s.t_ns, s.period_ns) for s in out] == [(2_000_000, 399_000_000),
                                                    (400_000_000, 0)]
    assert asm.coalesced == 1 and asm.scans == 2
