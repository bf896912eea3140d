"""``mwomr-hil node lidar --port /dev/ttyUSB0``: a real RPLIDAR A1/A2 publishing ``sensors/lidar``.

The same ``foxglove.LaserScan`` message the twin's lidar model publishes (frame ``base``, the
mount as the scan's pose, first/last bearing, 0 = no return), so the estimator node fuses a
real scan exactly as a simulated one. Wiring::

    publishes   sensors/lidar   LaserScan, one per revolution, stamped with the host's wall
                                clock when the revolution's last node arrived (the ranges
                                span the revolution before it, clockwise: bins 0, B-1, ...,
                                1; for the EKF's de-skew set ``estimator.lidar.
                                scan_period_s`` to the period this node logs after its first
                                revolutions and ``scan_direction: cw``)
                status/lidar    NodeStatus: device health in ``reason``, protocol counters in
                                ``decode_errors`` (``resync_bytes``, ``garbage_bytes``,
                                ``incomplete_revolutions``, ``out_of_order_nodes``,
                                ``coalesced_revolutions``)

At start the node asks the device for GET_INFO and GET_HEALTH (logged; a health of "error" is
answered with RESET once), then SCAN; revolutions are read on an I/O thread. On SIGINT/SIGTERM
it sends STOP and stops the motor (A1: DTR high) before exiting 0. Exit 2: the port cannot be
opened or the device does not answer (the message says which).
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from typing import Any

import zenoh

from ..lidar.rplidar import RplidarDriver, RplidarError, Scan, ScanAssembler
from ..msgs import keys
from ..msgs.codec import ns_to_time
from ..msgs.types import LaserScan
from .convert import pose3
from .runtime import (LOG_ERROR, LOG_INFO, LOG_WARNING, Node, NodeError, ZenohOptions,
                      add_zenoh_arguments, configure_logging, run_node_process)

__all__ = ["LidarNode", "scan_message", "add_lidar_arguments", "main"]


def scan_message(scan: Scan, frame_id: str = "base") -> LaserScan:
    """A revolution as the ``sensors/lidar`` message (the twin's format, nodes.convert)."""
    mx, my = scan.mount_xy
    return LaserScan(timestamp=ns_to_time(scan.t_ns), frame_id=frame_id,
                     pose=pose3(float(mx), float(my), float(scan.mount_yaw)),
                     start_angle=float(scan.angle_min), end_angle=float(scan.angle_max),
                     ranges=scan.ranges.tolist(), intensities=scan.intensities.tolist(), seq=0)


class LidarNode(Node):
    """The lidar process (see the module docstring)."""

    NAME = "lidar"
    PUBLISHES = (keys.LIDAR,)

    def __init__(self, session: zenoh.Session, robot: str, driver: RplidarDriver, *,
                 frame_id: str = "base", **kw: Any) -> None:
        super().__init__(session, robot, **kw)
        self.driver = driver
        self.frame_id = frame_id
        self._io_stop = threading.Event()
        self._io: threading.Thread | None = None
        self.device = ""

    def open(self) -> "LidarNode":
        super().open()
        if self._io is not None:  # open() runs on entering the node and again in run()
            return self
        d = self.driver
        info = d.get_info()
        health = d.get_health()
        if health.status == 2:
            self.log(LOG_WARNING, f"RPLIDAR reports error {health.error_code:#06x}: RESET")
            d.reset()
            time.sleep(0.5)
            health = d.get_health()
        self.device = (f"RPLIDAR model {info.model:#04x}, firmware {info.firmware}, "
                       f"hardware {info.hardware}, serial {info.serial_hex}")
        self.log(LOG_INFO, f"{self.device} on {d.port}: health {health.name}"
                           + ("" if d.motor_line else " (no DTR line: motor not switched)"))
        if health.status == 2:
            raise NodeError(f"RPLIDAR on {d.port}: health 'error' (code "
                            f"{health.error_code:#06x}) after RESET: check the device")
        d.start_scan()
        self.set_state("running")
        self._io = threading.Thread(target=self._io_loop, name="lidar-io", daemon=True)
        self._io.start()
        return self

    #: revolutions whose periods are logged (their median), for ``scan_period_s``
    PERIOD_SAMPLES = 20

    def _io_loop(self) -> None:
        periods: list[int] = []
        try:
            while not self._io_stop.is_set():
                for scan in self.driver.read_scans():
                    self.out[keys.LIDAR].put(scan_message(scan, self.frame_id))
                    if len(periods) < self.PERIOD_SAMPLES and scan.period_ns > 0:
                        periods.append(scan.period_ns)
                        if len(periods) == self.PERIOD_SAMPLES:
                            self._log_period(periods)
        except Exception as exc:  # the node reports and stops, never dies silently
            self.logger.exception("lidar I/O loop failed")
            self._inbox.put((lambda item, arrival, e=exc: self._io_failed(e), None, None, 0))

    def _log_period(self, periods: list[int]) -> None:
        p = sorted(periods)[len(periods) // 2] * 1e-9
        self.log(LOG_INFO, f"revolution period {p * 1e3:.1f} ms (median of {len(periods)}, "
                           f"{1.0 / p:.2f} Hz): for the EKF's de-skew set estimator.lidar."
                           f"scan_period_s: {p:.4f} and scan_direction: cw"
                 if p > 0 else "revolution period not measured (0)")

    def _io_failed(self, exc: BaseException) -> None:
        self.log(LOG_ERROR, f"lidar I/O: {exc!r}")
        self.set_state("faulted", f"lidar I/O: {exc!r}")

    def publish_status(self) -> None:
        with self._err_lock:
            for k, v in self.driver.counters().items():
                if k not in ("nodes", "scans"):
                    self.decode_errors[f"rplidar:{k}"] = v
        super().publish_status()

    def close(self) -> None:
        self._io_stop.set()
        if self._io is not None:
            self._io.join(2.0)
        self.driver.close()
        super().close()


def add_lidar_arguments(parser: argparse.ArgumentParser) -> None:
    """The lidar node's own options (``mwomr-hil node lidar``)."""
    g = parser.add_argument_group("lidar (node lidar)")
    g.add_argument("--port", default=None, metavar="PATH",
                   help="the RPLIDAR's serial port (/dev/ttyUSB0)")
    g.add_argument("--beams", type=int, default=360,
                   help="bearings per published scan (default 360)")
    g.add_argument("--mount-yaw", type=float, default=math.pi / 2, metavar="RAD",
                   help="body angle of the device's 0-degree axis from x_b (default pi/2: "
                        "forward, as the twin's lidar)")
    g.add_argument("--mount-xy", type=float, nargs=2, default=(0.0, 0.0), metavar=("X", "Y"),
                   help="device centre in the body frame [m]")
    g.add_argument("--frame", default="base", help="frame_id of the scans (default base)")
    g.add_argument("--no-motor-dtr", action="store_true",
                   help="do not drive the A1 adapter's motor line (DTR)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", default="mwomr0", metavar="ID", help="robot id")
    parser.add_argument("--parent-pid", type=int, default=None, metavar="PID",
                        help="exit when this process is gone")
    parser.add_argument("--verbose", "-v", action="store_true", help="debug logging")
    parser.add_argument("--baudrate", type=int, default=None,
                        help="serial baud rate (115200: A1, A2M8; 256000: A2M12)")
    add_lidar_arguments(parser)
    add_zenoh_arguments(parser)


def main(args: argparse.Namespace) -> int:
    """``mwomr-hil node lidar``: exit 0 on SIGINT/SIGTERM, 2 on bad options or no device."""
    configure_logging(getattr(args, "verbose", False))
    if not getattr(args, "port", None):
        print("mwomr-hil node lidar: --port PATH is required (the RPLIDAR's serial port, "
              "e.g. /dev/ttyUSB0)", file=sys.stderr)
        return 2
    if args.beams < 3:
        print(f"mwomr-hil node lidar: --beams {args.beams}: need at least 3", file=sys.stderr)
        return 2
    try:
        zopts = ZenohOptions.from_args(args)
    except NodeError as exc:
        print(f"mwomr-hil node lidar: {exc}", file=sys.stderr)
        return 2
    try:
        asm = ScanAssembler(beams=args.beams, mount_yaw=float(args.mount_yaw),
                            mount_xy=(float(args.mount_xy[0]), float(args.mount_xy[1])))
        driver = RplidarDriver(args.port, baudrate=getattr(args, "baudrate", None) or 115200,
                               motor_dtr=not args.no_motor_dtr, assembler=asm)
    except (NodeError, ValueError, OSError) as exc:  # serial.SerialException is an OSError
        print(f"mwomr-hil node lidar: cannot open {args.port}: {exc}", file=sys.stderr)
        return 2
    try:
        return run_node_process(lambda s: LidarNode(s, args.robot or "mwomr0", driver,
                                                    frame_id=args.frame,
                                                    name=getattr(args, "name", None),
                                                    parent_pid=getattr(args, "parent_pid",
                                                                       None)), zopts)
    except (RplidarError, NodeError) as exc:
        print(f"mwomr-hil node lidar: {exc}", file=sys.stderr)
        return 2
    finally:
        driver.close()


if __name__ == "__main__":  # pragma: no cover
    p = argparse.ArgumentParser(prog="python -m mwomr_hil.nodes.lidar_node")
    add_arguments(p)
    sys.exit(main(p.parse_args()))
