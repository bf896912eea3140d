"""Slamtec RPLIDAR A1/A2 serial protocol: codec, revolution assembler, pyserial driver.

Source: Slamtec, "RPLIDAR Interface Protocol and Application Notes, applied to RPLIDAR A1 &
A2" (rev. 1.1, 2018; the A2M6 user manual has the same chapters). The parts used here:

* **Request** (host -> device): ``0xA5, cmd`` and, for commands >= 0x80 only,
  ``payload_size, payload, checksum`` with checksum = XOR of every preceding byte of the
  packet. Commands: SCAN 0x20, STOP 0x25, RESET 0x40, FORCE_SCAN 0x21, GET_INFO 0x50,
  GET_HEALTH 0x52. STOP and RESET have no response (the host waits >= 1 ms / >= 2 ms before
  the next request; after RESET the A1 prints a text banner).
* **Response descriptor** (device -> host): ``0xA5 0x5A``, then 32 bits little-endian of
  which the low 30 are the length of one response packet and the high 2 the send mode
  (0 single, 1 multiple), then the data type byte. SCAN: ``A5 5A 05 00 00 40 81`` (5 bytes,
  multiple, 0x81); GET_INFO: ``A5 5A 14 00 00 00 04`` (20 bytes); GET_HEALTH:
  ``A5 5A 03 00 00 00 06`` (3 bytes).
* **GET_INFO** packet: model, firmware_minor, firmware_major, hardware, serialnumber[16]
  (printed as hex, least significant byte first). **GET_HEALTH**: status (0 good,
  1 warning, 2 error = protection stop), error_code (u16 little-endian).
* **Measurement node** (5 bytes, SCAN): byte 0 = ``quality << 2 | !S << 1 | S`` (S: first
  node of a new 360-degree revolution; the inverse bit !S is a check), byte 1 =
  ``angle_q6[6:0] << 1 | C`` (C, a check bit, always 1), byte 2 = ``angle_q6[14:7]``,
  bytes 3-4 = ``distance_q2`` little-endian. Angle = angle_q6 / 64 degrees in [0, 360),
  **clockwise seen from above** from the device's 0-degree direction (the protocol's
  "angle and distance value geometric definition" figure; ROS's rplidar node publishes
  ``pi - angle`` for that reason); distance = distance_q2 / 4 mm, 0 = no valid measurement.

Here (spec section 1 frames): bearings are counter-clockwise, so a node at ``theta`` degrees
has the bearing ``b = -theta`` from the device's 0-degree direction; the scan message's pose
carries the mount (``mount_yaw``: the body angle of that direction from x_b; pi/2 = forward,
as the twin's default lidar). A revolution's nodes are resampled to ``beams`` equally spaced
bearings (:func:`bin_revolution`: linear interpolation in bearing between neighbouring
samples, not across an edge; an empty bin is 0, "invalid", as the twin reports a missing
return).

The codec and the assembler are pure (bytes in, objects out, no I/O); :class:`RplidarDriver`
talks to a serial port through pyserial.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["SYNC", "SYNC2", "CMD_SCAN", "CMD_STOP", "CMD_RESET", "CMD_FORCE_SCAN",
           "CMD_GET_INFO", "CMD_GET_HEALTH", "TYPE_SCAN", "TYPE_INFO", "TYPE_HEALTH",
           "RplidarError", "request", "parse_request", "Descriptor", "DESCRIPTORS",
           "DeviceInfo", "Health", "MeasurementNode", "encode_node", "decode_node",
           "NodeStream", "Scan", "ScanAssembler", "bin_revolution", "RplidarDriver"]

SYNC = 0xA5
SYNC2 = 0x5A
CMD_STOP = 0x25
CMD_RESET = 0x40
CMD_SCAN = 0x20
CMD_FORCE_SCAN = 0x21
CMD_GET_INFO = 0x50
CMD_GET_HEALTH = 0x52
TYPE_SCAN = 0x81
TYPE_INFO = 0x04
TYPE_HEALTH = 0x06
NODE_BYTES = 5
HEALTH_NAMES = {0: "good", 1: "warning", 2: "error"}


class RplidarError(RuntimeError):
    """The device did not answer as the protocol says (what, and what came instead)."""


# ------------------------------------------------------------------------------ requests
def request(cmd: int, payload: bytes = b"") -> bytes:
    """A request packet: ``A5 cmd`` (+ ``size payload checksum`` when there is a payload;
    checksum = XOR of all preceding bytes)."""
    if not 0 <= cmd <= 0xFF:
        raise ValueError(f"RPLIDAR command must be a byte, got {cmd!r}")
    if not payload:
        return bytes((SYNC, cmd))
    if len(payload) > 0xFF:
        raise ValueError(f"RPLIDAR payload too long ({len(payload)} > 255 bytes)")
    body = bytes((SYNC, cmd, len(payload))) + bytes(payload)
    chk = 0
    for b in body:
        chk ^= b
    return body + bytes((chk,))


def parse_request(buf: bytes | bytearray) -> tuple[int, bytes, int] | None:
    """The first complete request in ``buf`` (device side, e.g. an emulator): ``(cmd,
    payload, bytes consumed)``; None if incomplete. Bytes before an 0xA5 and packets with a
    wrong checksum are consumed and skipped (cmd -1)."""
    i = buf.find(bytes((SYNC,)))
    if i < 0:
        return (-1, b"", len(buf)) if buf else None
    if i > 0:
        return (-1, b"", i)
    if len(buf) < 2:
        return None
    cmd = buf[1]
    if cmd < 0x80:
        return cmd, b"", 2
    if len(buf) < 3:
        return None
    n = buf[2]
    if len(buf) < 4 + n:
        return None
    chk = 0
    for b in buf[:3 + n]:
        chk ^= b
    if chk != buf[3 + n]:
        return -1, b"", 4 + n
    return cmd, bytes(buf[3:3 + n]), 4 + n


# -------------------------------------------------------------------- response descriptors
@dataclass(frozen=True)
class Descriptor:
    """A response descriptor: packet ``length`` [bytes], send ``mode`` (0 single,
    1 multiple), data ``dtype``."""

    length: int
    mode: int
    dtype: int

    def encode(self) -> bytes:
        word = (self.length & 0x3FFFFFFF) | ((self.mode & 0x3) << 30)
        return bytes((SYNC, SYNC2)) + word.to_bytes(4, "little") + bytes((self.dtype,))

    @classmethod
    def decode(cls, b: bytes | bytearray) -> "Descriptor":
        if len(b) != 7 or b[0] != SYNC or b[1] != SYNC2:
            raise RplidarError(f"not a response descriptor: {bytes(b).hex(' ')} "
                               "(expected A5 5A + 5 bytes)")
        word = int.from_bytes(b[2:6], "little")
        return cls(word & 0x3FFFFFFF, word >> 30, b[6])


#: the descriptor the device sends for each command that has a response
DESCRIPTORS = {CMD_SCAN: Descriptor(5, 1, TYPE_SCAN), CMD_FORCE_SCAN: Descriptor(5, 1, TYPE_SCAN),
               CMD_GET_INFO: Descriptor(20, 0, TYPE_INFO),
               CMD_GET_HEALTH: Descriptor(3, 0, TYPE_HEALTH)}


@dataclass(frozen=True)
class DeviceInfo:
    """GET_INFO response."""

    model: int
    firmware_major: int
    firmware_minor: int
    hardware: int
    serial: bytes  # 16 bytes

    def encode(self) -> bytes:
        if len(self.serial) != 16:
            raise ValueError("RPLIDAR serial number must be 16 bytes")
        return bytes((self.model, self.firmware_minor, self.firmware_major, self.hardware)) \
            + bytes(self.serial)

    @classmethod
    def decode(cls, b: bytes | bytearray) -> "DeviceInfo":
        if len(b) != 20:
            raise RplidarError(f"GET_INFO response: expected 20 bytes, got {len(b)}")
        return cls(b[0], b[2], b[1], b[3], bytes(b[4:20]))

    @property
    def serial_hex(self) -> str:
        """The serial number as the protocol prints it (least significant byte first)."""
        return self.serial.hex().upper()

    @property
    def firmware(self) -> str:
        return f"{self.firmware_major}.{self.firmware_minor:02d}"


@dataclass(frozen=True)
class Health:
    """GET_HEALTH response: ``status`` 0 good, 1 warning, 2 error (protection stop)."""

    status: int
    error_code: int = 0

    def encode(self) -> bytes:
        return bytes((self.status,)) + int(self.error_code).to_bytes(2, "little")

    @classmethod
    def decode(cls, b: bytes | bytearray) -> "Health":
        if len(b) != 3:
            raise RplidarError(f"GET_HEALTH response: expected 3 bytes, got {len(b)}")
        return cls(b[0], int.from_bytes(b[1:3], "little"))

    @property
    def name(self) -> str:
        return HEALTH_NAMES.get(self.status, f"unknown ({self.status})")


# --------------------------------------------------------------------- measurement nodes
@dataclass(frozen=True)
class MeasurementNode:
    """One SCAN sample: ``start`` of a revolution, ``quality`` (0-63), ``angle_q6``
    (degrees x 64, clockwise), ``distance_q2`` (mm x 4; 0: invalid)."""

    start: bool
    quality: int
    angle_q6: int
    distance_q2: int

    @property
    def angle_deg(self) -> float:
        return self.angle_q6 / 64.0

    @property
    def distance_m(self) -> float:
        return self.distance_q2 / 4000.0


def encode_node(start: bool, quality: int, angle_q6: int, distance_q2: int) -> bytes:
    """The 5 bytes of a measurement node (see the module docstring)."""
    if not (0 <= quality <= 63 and 0 <= angle_q6 < 1 << 15 and 0 <= distance_q2 < 1 << 16):
        raise ValueError(f"RPLIDAR node out of range: quality {quality}, angle_q6 {angle_q6},"
                         f" distance_q2 {distance_q2}")
    s = 1 if start else 0
    return bytes(((quality << 2) | ((1 - s) << 1) | s, ((angle_q6 & 0x7F) << 1) | 1,
                  angle_q6 >> 7, distance_q2 & 0xFF, distance_q2 >> 8))


def decode_node(b: bytes | bytearray, i: int = 0) -> MeasurementNode | None:
    """The node at ``b[i:i+5]``; None if its check bits are wrong (S == !S, or C == 0)."""
    b0, b1 = b[i], b[i + 1]
    s, ns = b0 & 1, (b0 >> 1) & 1
    if s == ns or not b1 & 1:
        return None
    return MeasurementNode(bool(s), b0 >> 2, (b1 >> 1) | (b[i + 2] << 7),
                           b[i + 3] | (b[i + 4] << 8))


class NodeStream:
    """Incremental parser of a SCAN stream: bytes in (any chunking), nodes out.

    A 5-byte window whose check bits are wrong is not a node: one byte is dropped and the
    parse goes on (``resync_bytes`` counts them), so the stream recovers after garbage (a
    text banner after RESET, line noise, a lost byte). A window can pass the two check bits
    by chance (1 in 4 for random bytes): such a node is kept only if its angle is plausible
    (below 360 degrees); what is left is caught by the assembler's angle-order check.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.resync_bytes = 0
        self.nodes = 0

    def feed(self, data: bytes | bytearray) -> list[MeasurementNode]:
        buf = self._buf
        buf += data
        out: list[MeasurementNode] = []
        i, n = 0, len(buf)
        while n - i >= NODE_BYTES:
            node = decode_node(buf, i)
            if node is None or node.angle_q6 >= 360 * 64:
                i += 1
                self.resync_bytes += 1
                continue
            out.append(node)
            i += NODE_BYTES
        del buf[:i]
        self.nodes += len(out)
        return out


# ------------------------------------------------------------------------ revolutions
@dataclass
class Scan:
    """One revolution, binned; the localiser's ``ScanLike`` (``mwomr_hil.estimation.
    lidar_loc``) and the fields of the ``sensors/lidar`` message."""

    #: [ns] host time the revolution's last node was read (the revolution completed; the
    #: beams were taken over the ``period_ns`` before it, clockwise: bins 0, B-1, ..., 1)
    t_ns: int
    ranges: np.ndarray  # (beams,) [m]; 0 = no valid node in the bin
    angle_min: float  # [rad] bearing of ranges[0] (counter-clockwise from the 0-deg axis)
    angle_max: float  # [rad] bearing of ranges[-1]
    intensities: np.ndarray  # (beams,) the nodes' quality (0-63); 0 for an empty bin
    n_nodes: int  # nodes in the revolution
    n_valid: int  # of them with a distance
    range_min: float = 0.15  # [m] (A1/A2 datasheets)
    range_max: float = 12.0  # [m]
    mount_yaw: float = math.pi / 2.0  # [rad] body angle of the device's 0-deg axis from x_b
    mount_xy: tuple[float, float] = (0.0, 0.0)  # [m] device centre in the body frame
    #: [ns] the revolution's period: host time from its start flag to the next one; 0: not
    #: known (its start flag and its end came in one read)
    period_ns: int = 0

    @property
    def angle_increment(self) -> float:
        n = int(self.ranges.shape[0])
        return (self.angle_max - self.angle_min) / (n - 1) if n > 1 else 0.0


@dataclass
class ScanAssembler:
    """Nodes -> complete revolutions (:class:`Scan`), binned to ``beams`` bearings.

    A revolution runs from a node with the start flag to the next one. The nodes before the
    first start flag (a partial revolution) are dropped, and so is a revolution with fewer
    than ``min_nodes`` nodes (counted in ``incomplete``). Within a revolution the clockwise
    angle must not step back by more than ``max_backstep_deg``, and a start flag must come
    within ``max_start_deg`` of 0 (else it is a node that passed the check bits by chance
    after garbage): such a node is dropped (``out_of_order``).

    Time (``clock``: host ns, read once per :meth:`push`, the time its nodes were read): a
    revolution is complete when the next start flag arrives; it is stamped with the time
    its last node was read (``Scan.t_ns``) and carries its period, from its start flag to
    the next (``Scan.period_ns``). The device turns clockwise from its 0-degree direction,
    so in time the bins (CCW bearings, :func:`bin_revolution`) come in the order 0, B-1,
    ..., 1: the de-skew's ``estimator.lidar.scan_direction: cw``.
    """

    beams: int = 360
    min_nodes: int = 100
    max_backstep_deg: float = 5.0
    max_gap: float = 0.05  # [m] no interpolation between samples further apart in range
    max_start_deg: float = 10.0  # a start flag further from 0 deg is taken for noise
    mount_yaw: float = math.pi / 2.0
    mount_xy: tuple[float, float] = (0.0, 0.0)
    range_min: float = 0.15
    range_max: float = 12.0
    clock: Callable[[], int] = time.time_ns
    incomplete: int = 0
    out_of_order: int = 0
    #: revolutions dropped because a later one completed in the same read: they waited in
    #: the port's buffer, and their read time says nothing of when their beams were taken
    coalesced: int = 0
    scans: int = 0
    _nodes: list[MeasurementNode] | None = field(default=None, repr=False)
    _t0: int = 0  # [ns] when the current revolution's start flag was read
    _t_last: int = 0  # [ns] when its latest node was read

    def push(self, nodes: list[MeasurementNode]) -> list[Scan]:
        """The revolutions these nodes (read now, ``clock()``) completed."""
        out: list[Scan] = []
        if not nodes:
            return out
        now = self.clock()
        for nd in nodes:
            if nd.start and nd.angle_q6 > self.max_start_deg * 64:
                self.out_of_order += 1  # a device starts a revolution near 0 deg: noise
                continue
            if nd.start:
                if self._nodes is not None:
                    within = self._t0 == now  # this whole revolution came in this read
                    s = self._finish(self._nodes, self._t_last, now - self._t0)
                    if s is not None:
                        if within and out and out[-1].period_ns == 0:
                            # a backlog (the reader was late): of the revolutions read whole
                            # at once, only the newest is kept (one read time for all)
                            out.pop()
                            self.coalesced += 1
                            self.scans -= 1
                        out.append(s)
                self._nodes = [nd]
                self._t0 = self._t_last = now
            elif self._nodes is not None:
                last = self._nodes[-1].angle_q6
                wrap = last > 350 * 64 and nd.angle_q6 < 10 * 64  # the start node was < 360
                if nd.angle_q6 < last - self.max_backstep_deg * 64 and not wrap:
                    self.out_of_order += 1
                    continue
                self._nodes.append(nd)
                self._t_last = now
        return out

    def _finish(self, nodes: list[MeasurementNode], t_last: int, period_ns: int
                ) -> Scan | None:
        if len(nodes) < self.min_nodes:
            self.incomplete += 1
            return None
        self.scans += 1
        ranges, quality, valid = bin_revolution(nodes, self.beams, self.max_gap)
        n = self.beams
        return Scan(t_last, ranges, 0.0, 2.0 * math.pi / n * (n - 1), quality, len(nodes),
                    valid, self.range_min, self.range_max, self.mount_yaw, self.mount_xy,
                    int(period_ns))


def bin_revolution(nodes: list[MeasurementNode], beams: int = 360, max_gap: float = 0.05
                   ) -> tuple[np.ndarray, np.ndarray, int]:
    """A revolution's nodes -> ranges [m] at the bearings ``k 2 pi / beams`` (CCW,
    ``b = -theta``), and each bin's quality; also the number of valid nodes.

    The device's samples do not fall on the bins (their spacing is set by the motor speed
    and the sample rate), and taking the nearest sample would put up to half a bin of
    bearing error into every range, the same for the whole revolution when the spacing
    matches the bins (a heading bias of up to 0.5 degree). So each bin's range is
    interpolated linearly in bearing between the two valid samples around it -- along a
    wall the range is smooth in bearing, and the error is second order (~0.1 mm at 2 m for
    1-degree spacing) -- when they are at most two bins apart and differ by at most
    ``max_gap`` [m] (not across an edge); else the nearer sample within half a bin, else 0
    (no return)."""
    n = beams
    inc = 2.0 * math.pi / n
    ranges = np.zeros(n)
    quality = np.zeros(n)
    q6 = np.array([nd.angle_q6 for nd in nodes], dtype=float)
    d = np.array([nd.distance_q2 for nd in nodes], dtype=float) / 4000.0
    qu = np.array([nd.quality for nd in nodes], dtype=float)
    ok = d > 0
    m = int(np.count_nonzero(ok))
    if m == 0:
        return ranges, quality, 0
    b = np.mod(-np.radians(q6[ok] / 64.0), 2.0 * math.pi)  # CCW bearings
    r, qv = d[ok], qu[ok]
    order = np.argsort(b, kind="stable")
    b, r, qv = b[order], r[order], qv[order]
    # wrap-around neighbours
    b = np.concatenate(([b[-1] - 2.0 * math.pi], b, [b[0] + 2.0 * math.pi]))
    r = np.concatenate(([r[-1]], r, [r[0]]))
    qv = np.concatenate(([qv[-1]], qv, [qv[0]]))
    c = inc * np.arange(n)  # bin centres
    j = np.clip(np.searchsorted(b, c), 1, b.shape[0] - 1)
    b0, b1, r0, r1 = b[j - 1], b[j], r[j - 1], r[j]
    span = b1 - b0
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(span > 0, (c - b0) / span, 0.0)
    interp = (span <= 2.0 * inc) & (np.abs(r1 - r0) <= max_gap)
    near1 = (c - b0) > (b1 - c)
    nearest_r = np.where(near1, r1, r0)
    nearest_e = np.where(near1, b1 - c, c - b0)
    out = np.where(interp, r0 + f * (r1 - r0),
                   np.where(nearest_e <= inc / 2.0, nearest_r, 0.0))
    qb = np.where(out > 0, np.where(near1, qv[j], qv[j - 1]), 0.0)
    return out, qb, m


# ------------------------------------------------------------------------------ driver
class RplidarDriver:
    """An RPLIDAR A1/A2 on a serial port (pyserial).

    Parameters
    ----------
    port : serial device (``/dev/ttyUSB0``, a pseudo-terminal, ``COM3``)
    baudrate : 115200 for the A1 and A2M8; 256000 for the A2M12
    motor_dtr : drive the A1 USB adapter's motor line: DTR low runs the motor, high stops
        it (the A1 has no motor command; the A2's adapter ignores it)
    timeout_s : [s] a response (descriptor and packet) must arrive within this
    assembler : how revolutions are binned (default: 360 beams, mount pi/2)
    """

    def __init__(self, port: str, baudrate: int = 115200, motor_dtr: bool = True,
                 timeout_s: float = 1.0, assembler: ScanAssembler | None = None,
                 serial_factory: Callable[..., Any] | None = None) -> None:
        if serial_factory is None:
            import serial  # pyserial: only the driver needs it, not the codec
            serial_factory = serial.Serial
        self.port = port
        self.timeout_s = timeout_s
        self.motor_dtr = motor_dtr
        self.ser = serial_factory(port, baudrate=baudrate, timeout=0.05)
        self.stream = NodeStream()
        self.assembler = assembler if assembler is not None else ScanAssembler()
        self.garbage_bytes = 0  # skipped while looking for a response descriptor
        self.scanning = False
        #: whether the port has a DTR line to drive the motor (a pseudo-terminal has none)
        self.motor_line = False
        if motor_dtr:
            self.motor_line = self._set_dtr(False)  # motor on

    def _set_dtr(self, level: bool) -> bool:
        try:
            self.ser.dtr = level
            return True
        except OSError:  # no modem lines (a pty, some USB bridges)
            return False

    # -------------------------------------------------------------- requests
    def _send(self, cmd: int, payload: bytes = b"") -> None:
        self.ser.write(request(cmd, payload))
        self.ser.flush()

    def _read_exact(self, n: int, deadline: float, what: str) -> bytes:
        buf = bytearray()
        while len(buf) < n:
            if time.monotonic() > deadline:
                raise RplidarError(f"RPLIDAR on {self.port}: {what}: timed out after "
                                   f"{self.timeout_s:g} s with {len(buf)} of {n} bytes "
                                   f"({bytes(buf).hex(' ') or 'nothing'}); check the port, "
                                   "the baud rate and the power")
            buf += self.ser.read(n - len(buf))
        return bytes(buf)

    def _read_descriptor(self, expect: Descriptor, what: str) -> None:
        """Skip to ``A5 5A`` (anything before it is garbage, counted), read the descriptor,
        check it is ``expect``."""
        deadline = time.monotonic() + self.timeout_s
        prev = -1
        while True:
            b = self._read_exact(1, deadline, what)[0]
            if prev == SYNC and b == SYNC2:
                break
            if prev >= 0:
                self.garbage_bytes += 1
            prev = b
        d = Descriptor.decode(bytes((SYNC, SYNC2)) + self._read_exact(5, deadline, what))
        if d != expect:
            raise RplidarError(f"RPLIDAR on {self.port}: {what}: response descriptor {d} is "
                               f"not the protocol's {expect}")

    def _query(self, cmd: int, what: str) -> bytes:
        if self.scanning:
            self.stop()
        self.ser.reset_input_buffer()
        self._send(cmd)
        d = DESCRIPTORS[cmd]
        self._read_descriptor(d, what)
        return self._read_exact(d.length, time.monotonic() + self.timeout_s, what)

    def get_info(self) -> DeviceInfo:
        """GET_INFO (0x50): model, firmware, hardware, serial number."""
        return DeviceInfo.decode(self._query(CMD_GET_INFO, "GET_INFO"))

    def get_health(self) -> Health:
        """GET_HEALTH (0x52): 0 good, 1 warning, 2 error (send :meth:`reset`)."""
        return Health.decode(self._query(CMD_GET_HEALTH, "GET_HEALTH"))

    def stop(self) -> None:
        """STOP (0x25): leave the scanning state (no response; wait >= 1 ms)."""
        self._send(CMD_STOP)
        self.scanning = False
        time.sleep(0.002)
        self.ser.reset_input_buffer()

    def reset(self) -> None:
        """RESET (0x40): reboot the core (no response; wait >= 2 ms; the A1 then prints a text
        banner, which the next response's search for A5 5A skips)."""
        self._send(CMD_RESET)
        self.scanning = False
        time.sleep(0.01)

    def start_scan(self) -> None:
        """SCAN (0x20): from now on :meth:`read_scans` returns revolutions."""
        if self.scanning:
            self.stop()
        self.ser.reset_input_buffer()
        self._send(CMD_SCAN)
        self._read_descriptor(DESCRIPTORS[CMD_SCAN], "SCAN")
        self.stream = NodeStream()
        self.scanning = True

    # -------------------------------------------------------------- scans
    def read_scans(self, max_bytes: int = 4096) -> list[Scan]:
        """Read what has arrived (waits up to the port's 50 ms read timeout) and return the
        revolutions it completed."""
        n = max(NODE_BYTES, min(max_bytes, getattr(self.ser, "in_waiting", 0) or NODE_BYTES))
        data = self.ser.read(n)
        if not data:
            return []
        return self.assembler.push(self.stream.feed(data))

    def iter_scans(self, stop: Callable[[], bool] = lambda: False) -> Iterator[Scan]:
        """Start scanning and yield revolutions until ``stop()`` is true."""
        self.start_scan()
        while not stop():
            yield from self.read_scans()

    def counters(self) -> dict[str, int]:
        a = self.assembler
        return {"nodes": self.stream.nodes, "resync_bytes": self.stream.resync_bytes,
                "garbage_bytes": self.garbage_bytes, "scans": a.scans,
                "incomplete_revolutions": a.incomplete, "out_of_order_nodes": a.out_of_order,
                "coalesced_revolutions": a.coalesced}

    def close(self) -> None:
        """Stop scanning, stop the motor, close the port (safe to call twice)."""
        try:
            if getattr(self.ser, "is_open", False):
                if self.scanning:
                    self._send(CMD_STOP)
                    self.scanning = False
                if self.motor_line:
                    self._set_dtr(True)  # motor off
        except OSError:
            pass
        finally:
            self.ser.close()

    def __enter__(self) -> "RplidarDriver":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
