"""An emulated STM32 motor controller: the device side of ``drivers/`` running the twin.

It speaks exactly the protocol a firmware would (DBC frames over CAN, or the same bytes in
COBS/CRC packets over serial, through the same backends as the bridge) and behaves like one:

* **Command latch**: applies ``HOST_MotorCmdA`` + ``HOST_MotorCmdB`` with the same ``Seq`` and
  ``Mode`` together; an unmatched half is dropped and sets ``CommandInvalid``. ``Enable = 0``
  means outputs off. Duty is converted with the supply voltage; every channel is limited to
  the supply (``Limited`` flag).
* **Own command watchdog** (real-time mode): no latched command for ``watchdog_s``
  (default 0.2 s) -> outputs zero, ``State = WATCHDOG``, ``WatchdogTripped`` latched until the
  host's ``ClearFaults``.
* **Sampling**: every ``sample_period_ns`` it sends ``MCU_SampleTime`` (its clock in us),
  ``MCU_EncoderCh1..4`` (cumulative counts quantised by the profile's encoder CPR and gear;
  the speed of the sensor model, or the true wheel speed as an edge-timing firmware measures
  it, at the bus's 0.01 rad/s), ``MCU_Imu`` and ``MCU_AppliedVoltage`` (the voltages applied
  at the sample instant); ``MCU_Status`` and ``MCU_Heartbeat`` at 10 Hz (status also on a
  change), ``MCU_Version`` at boot, every 5 s and on request.
* The physics behind it is :class:`EmulatedRobot`: the project's twin
  (:class:`mwomr_hil.plant.twin.Twin`) in the spec's logical wheel order, plus the sensor
  models of :mod:`mwomr_hil.plant.sensors` when a trial configures them. The emulator maps
  channels <-> logical wheels with the *same* driver profile as the bridge, inverted, so a
  profile error shows up as wrong motion, as on a real robot.

Two time modes: ``realtime`` (free-running on the monotonic clock, the watchdog active) and
``lockstep`` (simulated time advances one period per command whose ``RefCounter`` answers the
current sample; a wall-clock ``lockstep_timeout_s`` without one is a fault).
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import protocol as P
from .backend import DriverBackend
from .errors import BackendError, ProtocolError
from .profiles import DriverProfile
from .protocol import Frame

_U32 = 1 << 32
_I32 = 1 << 31


def _wrap_i32(x: int) -> int:
    return ((x + _I32) % _U32) - _I32


def _q(x: float, lsb: float, lim: float) -> float:
    """Quantise to the DBC resolution and clip to its range (what a firmware's int16 does)."""
    return max(-lim, min(lim, round(x / lsb) * lsb))


# ------------------------------------------------------------------------------ the plant
class EmulatedRobot:
    """The physics behind the emulated MCU: a twin, its wheel angles, optional sensor models.

    Parameters
    ----------
    twin
        :class:`mwomr_hil.plant.twin.Twin` (or anything with its API: ``step(u, dt_ns)``,
        ``omega``, ``pose``, ``velocity``, ``accel``, ``t_ns``, ``h_ns``).
    sensors
        Optional sensor model with ``observe(twin) -> samples`` (the twin node's:
        :func:`mwomr_hil.nodes.placeholder.make_sensors`, or
        :class:`mwomr_hil.plant.sensors.SensorSuite`), so that the bus carries the same
        measurements the direct twin publishes. Its wheel-encoder sample (``omega`` and, if
        it has them, ``counts``) becomes the encoder frames, its IMU sample (``gyro_z``,
        ``accel``) the IMU frame; every other sample (pose sensor, lidar) is kept in
        :attr:`world` for the node to publish, since it does not travel on the motor bus.
        Without a sensor model: counts = floor(true angle x counts/rad), speed = the true
        wheel speed (the period-measurement speed of a firmware), ideal IMU.
    """

    def __init__(self, twin: Any, sensors: Any = None) -> None:
        self.twin = twin
        self.sensors = sensors
        self.angle = np.zeros(4)  # [rad] true wheel angles, logical wheels
        self.h_ns = int(getattr(twin, "h_ns", 1_000_000))
        self.world: list[Any] = []  # non-bus samples of the last measure()

    @property
    def t_ns(self) -> int:
        return int(self.twin.t_ns)

    def advance(self, u_logical: np.ndarray, dt_ns: int) -> None:
        """Hold ``u_logical`` [V] for ``dt_ns``; integrate the wheel angles (trapezoid per
        physics step, error far below one count)."""
        left = int(dt_ns)
        u = [float(x) for x in u_logical]
        w0 = np.asarray(self.twin.omega, float)
        while left > 0:
            h = min(self.h_ns, left)
            self.twin.step(u, h)
            w1 = np.asarray(self.twin.omega, float)
            self.angle += 0.5 * (h * 1e-9) * (w0 + w1)
            w0 = w1
            left -= h

    def _ideal_imu(self) -> tuple[float, float, float]:
        tw = self.twin
        th = float(tw.pose[2])
        a = np.asarray(tw.accel, float)  # global Pddot, Eq. (8)
        c, s = math.cos(th), math.sin(th)
        # body frame: Theta(theta)^T Pddot (Eqs. 2-3)
        return float(tw.velocity[2]), c * a[0] + s * a[1], -s * a[0] + c * a[1]

    def measure(self, counts_per_rad: float
                ) -> tuple[np.ndarray | None, np.ndarray | None,
                           tuple[float, float, float] | None]:
        """(encoder counts, wheel speeds [rad/s], (gyro z, accel x, y)) now, logical wheels;
        an element is None when the sensor model has no such sample at this instant (its
        rate, a dropout): the MCU then sends no such frame, as the direct twin publishes no
        such message."""
        if self.sensors is None:
            self.world = []
            counts = np.floor(self.angle * counts_per_rad)
            return counts, np.asarray(self.twin.omega, float), self._ideal_imu()
        enc = None
        imu = None
        world = []
        for smp in self.sensors.observe(self.twin):
            if enc is None and hasattr(smp, "omega") and len(smp.omega) == 4:
                enc = smp
            elif imu is None and hasattr(smp, "gyro_z"):
                imu = smp
            else:
                world.append(smp)
        self.world = world
        imu_v = None if imu is None else (float(imu.gyro_z), float(imu.accel[0]),
                                          float(imu.accel[1]))
        if enc is None:
            return None, None, imu_v
        raw = getattr(enc, "ticks", None)
        if raw is None:
            raw = getattr(enc, "counts", None)
        counts = (np.asarray(raw, float) if raw is not None
                  else np.floor(self.angle * counts_per_rad))
        return counts, np.asarray(enc.omega, float), imu_v


# ----------------------------------------------------------------------------- the MCU
@dataclass(frozen=True)
class McuConfig:
    sample_period_ns: int = 10_000_000  # [ns] sensor sample period (100 Hz)
    watchdog_s: float = 0.2  # [s] own command watchdog (real time)
    status_period_s: float = 0.1  # [s]
    heartbeat_period_s: float = 0.1  # [s]
    version_period_s: float = 5.0  # [s]
    mode: str = "realtime"  # or "lockstep"
    #: MCU clock (MCU_SampleTime.TimeUs): "boot" (us since start, as a firmware) or "sim"
    #: (the twin's time: 0 at the trial's start, so the bridge can stamp epoch + MCU time)
    clock: str = "boot"
    lockstep_timeout_s: float = 5.0  # [s] wall time to wait for the command of a step
    firmware: tuple[int, int, int] = (0, 1, 0)
    hardware_revision: int = 0  # 0: the emulator
    temperature: float = 25.0  # [degC] reported

    def __post_init__(self) -> None:
        if self.clock not in ("boot", "sim"):
            raise ValueError(f"MCU emulator clock {self.clock!r}: 'boot' or 'sim'")
        if self.mode not in ("realtime", "lockstep"):
            raise ValueError(f"MCU emulator mode {self.mode!r}: 'realtime' or 'lockstep'")
        if int(self.sample_period_ns) <= 0 or self.sample_period_ns % 1000:
            raise ValueError(f"sample_period_ns = {self.sample_period_ns}: must be a positive "
                             f"whole number of microseconds (the MCU clock counts us)")
        if not (self.watchdog_s > 0 and math.isfinite(self.watchdog_s)):
            raise ValueError(f"watchdog_s = {self.watchdog_s!r}: must be > 0 [s]")


class LockstepTimeout(RuntimeError):
    """No command for the current step within ``lockstep_timeout_s``."""


class McuEmulator:
    """Device side of the protocol (see the module docstring).

    Parameters
    ----------
    backend
        An open backend with role ``"MCU"``.
    profile
        The same driver profile the bridge uses (the emulator inverts it).
    robot
        The physics (:class:`EmulatedRobot`).
    config
        Rates, watchdog and time mode.
    """

    def __init__(self, backend: DriverBackend, profile: DriverProfile, robot: EmulatedRobot,
                 config: McuConfig | None = None, *,
                 mono_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.backend = backend
        self.protocol = backend.protocol
        self.profile = profile
        self.robot = robot
        self.config = config or McuConfig()
        self.mono_ns = mono_ns
        self.supply = profile.volts_full_scale  # [V] what duty 1.0 applies
        self.counters: Counter[str] = Counter()
        self.state = P.STATE_BOOT
        self.flags: dict[str, bool] = {f: False for f in P.STATUS_FAULTS}
        self.applied = np.zeros(4)  # [V] channel voltages now applied
        self.limited = [False] * 4
        self.last_seq = 0
        self.last_ref = -1  # RefCounter of the last latched command (-1: none)
        self._pending_a: dict[str, Any] | None = None
        self._answer: np.ndarray | None = None  # [V] channels of the step's command
        self._last_latch_ns: int | None = None
        self.last_drive_ns: int | None = None  # monotonic, last latched Enable = 1 command
        self._boot_ns = mono_ns()
        self._counter = 0  # sample counter of the *next* sample
        self._sample_counter = -1  # counter of the last sample sent
        self._hb = 0
        self._status_counter = 0
        self._next_status = 0
        self._next_hb = 0
        self._next_version = 0
        self._status_dirty = True
        self.host_state = -1
        self._host_rx_ns: int | None = None  # monotonic, last frame from the host
        #: commands latched since the current sample went out that did not answer it:
        #: [drive commands (Enable 1, another RefCounter), zeros (Enable 0)], and the last
        #: drive command's RefCounter (the lockstep timeout says what the host did send)
        self._unanswering = [0, 0]
        self._unanswering_ref = -1
        #: called in :meth:`send_sample` after the sensors are read, before any frame is sent
        self.on_measured: Callable[["McuEmulator"], None] | None = None
        #: (monotonic ns, cause) each time the outputs went from non-zero to zero
        self.zero_events: list[tuple[int, str]] = []
        self.watchdog_trips = 0

    # ------------------------------------------------------------------- frames in
    def handle_frame(self, frame: Frame) -> None:
        try:
            name, sig = self.protocol.decode(frame)
        except ProtocolError:
            self.counters["decode_errors"] += 1
            self._set_flag("CommandInvalid")
            return
        self._host_rx_ns = self.mono_ns()
        if name == P.MOTOR_CMD_A:
            if self._pending_a is not None:
                self.counters["unpaired"] += 1
                self._set_flag("CommandInvalid")
            self._pending_a = sig
        elif name == P.MOTOR_CMD_B:
            a, self._pending_a = self._pending_a, None
            if a is None or a["Seq"] != sig["Seq"] or a["Mode"] != sig["Mode"]:
                self.counters["unpaired"] += 1
                self._set_flag("CommandInvalid")
                return
            self._latch(a, sig)
        elif name == P.HOST_HEARTBEAT:
            self.host_state = int(sig["HostState"])
            if int(sig["ProtocolMajor"]) != self.protocol.version[0]:
                self._set_flag("ProtocolMismatch")
            if sig["RequestVersion"]:
                self._next_version = 0
            if sig["ClearFaults"]:
                for f in self.flags:
                    if self.flags[f]:
                        self.flags[f] = False
                        self._status_dirty = True
        else:
            self.counters["unexpected_frames"] += 1

    def _latch(self, a: dict[str, Any], b: dict[str, Any]) -> None:
        if int(a["Mode"]) == P.MODE_DUTY:
            raw = [a["DutyCh1"], a["DutyCh2"], b["DutyCh3"], b["DutyCh4"]]
            volts = np.array([float(d) * self.supply for d in raw])
        else:
            volts = np.array([float(a["VoltageCh1"]), float(a["VoltageCh2"]),
                              float(b["VoltageCh3"]), float(b["VoltageCh4"])])
        if not (a["Enable"] and b["Enable"]):
            volts = np.zeros(4)
        self.limited = [bool(abs(v) > self.supply) for v in volts]
        self._apply(np.clip(volts, -self.supply, self.supply),
                    "host_zero" if not a["Enable"] else "host")
        self.last_seq = int(a["Seq"])
        self.last_ref = int(a["RefCounter"])
        self._last_latch_ns = self.mono_ns()
        if a["Enable"]:
            self.last_drive_ns = self._last_latch_ns
        if (a["Enable"] and self._answer is None and self.last_ref == self._sample_counter):
            self._answer = self.applied.copy()  # lockstep: the command of the current step
        elif self._answer is None:
            self._unanswering[0 if a["Enable"] else 1] += 1
            if a["Enable"]:
                self._unanswering_ref = self.last_ref
        self.counters["latched"] += 1
        if self.state in (P.STATE_BOOT, P.STATE_IDLE, P.STATE_WATCHDOG):
            self.state = P.STATE_ACTIVE
            self._status_dirty = True

    def _apply(self, volts: np.ndarray, cause: str) -> None:
        was_nonzero = bool(np.any(self.applied != 0.0))
        self.applied = np.asarray(volts, float)
        if was_nonzero and not np.any(self.applied != 0.0):
            self.zero_events.append((self.mono_ns(), cause))

    def _set_flag(self, name: str) -> None:
        if not self.flags[name]:
            self.flags[name] = True
            self._status_dirty = True

    def poll(self, timeout: float | None) -> bool:
        """Receive and handle frames for up to ``timeout`` [s]; True if any arrived."""
        got = False
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                frame = self.backend.recv(left)
            except BackendError:
                self.counters["recv_failed"] += 1
                try:
                    self.backend.reopen()
                except BackendError:
                    time.sleep(min(left or 0.01, 0.01))
                frame = None
            if frame is not None:
                got = True
                self.handle_frame(frame)
                left = 0.0  # drain what is queued without waiting again
                deadline = time.monotonic()
                continue
            return got

    # ------------------------------------------------------------------ firmware loop
    def check_watchdog(self) -> None:
        """Real-time watchdog: zero the outputs when no command was latched in time."""
        if self.state != P.STATE_ACTIVE or self._last_latch_ns is None:
            return
        if self.mono_ns() - self._last_latch_ns > self.config.watchdog_s * 1e9:
            self._apply(np.zeros(4), "watchdog")
            self.state = P.STATE_WATCHDOG
            self._set_flag("WatchdogTripped")
            self.watchdog_trips += 1
            self._status_dirty = True

    def logical_voltage(self) -> np.ndarray:
        """[V] what the twin's wheels get: the applied channels mapped back to the spec's
        wheels through the profile."""
        return self.profile.channels_to_logical_voltage(self.applied)

    def _mcu_time_us(self) -> int:
        if self.config.mode == "lockstep" or self.config.clock == "sim":
            return self.robot.t_ns // 1000
        return (self.mono_ns() - self._boot_ns) // 1000

    def send_sample(self) -> int:
        """Send one sensor sample of the current state; returns its counter."""
        c = self._counter
        self._counter = (self._counter + 1) & 0xFF
        period_us = self.config.sample_period_ns // 1000
        k = self.profile.counts_per_wheel_rev / (2.0 * math.pi)  # [counts/rad]
        counts_l, speed_l, imu = self.robot.measure(k)
        if self.on_measured is not None:
            self.on_measured(self)  # e.g. publish what does not travel on the bus, first
        self._send(P.SAMPLE_TIME, {"Counter": c, "TimeUs": self._mcu_time_us() % _U32,
                                   "SamplePeriodUs": period_us})
        if counts_l is not None and speed_l is not None:
            counts = np.rint(self.profile.logical_to_channels(counts_l)).astype(np.int64)
            speed = self.profile.logical_to_channels(speed_l)
            enc_fault = self.flags["EncoderFault"]
            for ch in range(4):
                self._send(P.ENCODER[ch], {
                    "Counter": c, "Count": _wrap_i32(int(counts[ch])),
                    "Speed": _q(float(speed[ch]), 0.01, 327.67), "EncoderFault": int(enc_fault),
                    "Overcurrent": 0, "DriverFault": 0, "Limited": int(self.limited[ch])})
        else:
            self.counters["encoder_samples_missing"] += 1
        if imu is not None:
            gz, ax, ay = self.profile.body_to_imu(*imu)
            self._send(P.IMU, {"Counter": c, "GyroZ": _q(gz, 0.0002, 6.5534),
                               "AccelX": _q(ax, 0.001, 32.767),
                               "AccelY": _q(ay, 0.001, 32.767),
                               "ImuFault": int(self.flags["ImuFault"])})
        self._send(P.APPLIED, {f"AppliedCh{i + 1}": _q(float(self.applied[i]), 0.001, 32.767)
                               for i in range(4)})
        self._sample_counter = c
        self._unanswering = [0, 0]
        self._unanswering_ref = -1
        self.counters["samples"] += 1
        return c

    def send_housekeeping(self) -> None:
        """Status (10 Hz + on change), heartbeat (10 Hz), version (boot, 0.2 Hz, request)."""
        now = self.mono_ns()
        if self.state == P.STATE_BOOT:
            self.state = P.STATE_IDLE
            self._status_dirty = True
        if self._status_dirty or now >= self._next_status:
            self._status_dirty = False
            self._next_status = now + int(self.config.status_period_s * 1e9)
            sig = {"Counter": self._status_counter, "State": self.state,
                   **{f: int(v) for f, v in self.flags.items()},
                   "BusVoltage": round(self.supply, 3), "LastSeq": self.last_seq,
                   "Temperature": round(self.config.temperature)}
            self._status_counter = (self._status_counter + 1) & 0xFF
            self._send(P.STATUS, sig)
        if now >= self._next_hb:
            self._next_hb = now + int(self.config.heartbeat_period_s * 1e9)
            self._send(P.MCU_HEARTBEAT, {"Counter": self._hb, "State": self.state,
                                         "UptimeMs": ((now - self._boot_ns) // 1_000_000) % _U32})
            self._hb = (self._hb + 1) & 0xFF
        if now >= self._next_version:
            self._next_version = now + int(self.config.version_period_s * 1e9)
            fw = self.config.firmware
            self._send(P.VERSION, {"ProtocolMajor": self.protocol.version[0],
                                   "ProtocolMinor": self.protocol.version[1],
                                   "FirmwareMajor": fw[0], "FirmwareMinor": fw[1],
                                   "FirmwarePatch": fw[2],
                                   "HardwareRevision": self.config.hardware_revision,
                                   "BuildId": 0})

    def _send(self, name: str, sig: dict[str, Any]) -> None:
        try:
            self.backend.send(self.protocol.encode(name, sig))
        except BackendError:
            self.counters["send_failed"] += 1  # nobody listening (bus-off, pty full): go on

    # ---------------------------------------------------------------------- main loops
    def run_realtime(self, stop: threading.Event,
                     on_sample: Callable[["McuEmulator"], None] | None = None,
                     until_ns: int | None = None, start_mono_ns: int | None = None) -> None:
        """Free-running firmware loop on the monotonic clock until ``stop`` is set (or the
        simulated time reaches ``until_ns``). The first sample is sent at ``start_mono_ns``
        (default now); sample k at ``start + k period``."""
        period = self.config.sample_period_ns
        if start_mono_ns is not None:
            while not stop.is_set() and self.mono_ns() < start_mono_ns:
                self.poll(min(0.002, max(0.0, (start_mono_ns - self.mono_ns()) / 1e9)))
                self.check_watchdog()
                self.send_housekeeping()
        self.send_housekeeping()
        self.send_sample()
        if on_sample is not None:
            on_sample(self)
        next_t = (start_mono_ns if start_mono_ns is not None else self.mono_ns()) + period
        while not stop.is_set():
            while True:
                left = (next_t - self.mono_ns()) / 1e9
                if left <= 0:
                    break
                self.poll(min(left, 0.002))
                self.check_watchdog()
                if self._status_dirty:
                    self.send_housekeeping()
            self.check_watchdog()
            self.robot.advance(self.logical_voltage(), period)
            if until_ns is not None and self.robot.t_ns >= until_ns:
                return  # the last step is applied; no sample after the end
            self.send_sample()
            self.send_housekeeping()
            if on_sample is not None:
                on_sample(self)
            next_t += period
            late = self.mono_ns() - next_t
            if late > period:
                self.counters["overruns"] += 1
                if self.config.clock == "boot":  # fell behind: skip, do not burst
                    next_t = self.mono_ns() + period
                # "sim": catch up, so that MCU (= simulated) time stays on the wall schedule

    def start_lockstep(self, on_sample: Callable[["McuEmulator"], None] | None = None) -> None:
        """Send the first sample (step 0) of a lockstep run."""
        self.send_housekeeping()
        self._answer = None
        self.send_sample()
        if on_sample is not None:
            on_sample(self)

    def lockstep_step(self, stop: threading.Event | None = None,
                      on_sample: Callable[["McuEmulator"], None] | None = None,
                      send_next: bool = True) -> bool:
        """Wait for the command answering the current sample, advance one period, send the
        next sample (not after the last step: ``send_next=False``). Returns False if ``stop``
        was set; raises :class:`LockstepTimeout`."""
        deadline = time.monotonic() + self.config.lockstep_timeout_s
        while self._answer is None:
            if stop is not None and stop.is_set():
                return False
            if time.monotonic() > deadline:
                raise LockstepTimeout(self._lockstep_timeout_text())
            self.poll(0.01)
            self.send_housekeeping()
        # the step's command, even if a later frame (a deadman zero) changed the outputs
        self.applied = self._answer
        self.robot.advance(self.logical_voltage(), self.config.sample_period_ns)
        self._answer = None
        if send_next:
            self.send_sample()
            if on_sample is not None:
                on_sample(self)
        self.send_housekeeping()
        return True

    def _lockstep_timeout_text(self) -> str:
        """Why no command answered the current sample, from what the host sent since it:
        commands for another sample (``RefCounter``), only zeros (``Enable = 0``: the
        bridge's deadman), no command, and whether the host is still heard at all (its
        heartbeats come every 100 ms: nothing for 0.5 s means no bridge on this bus)."""
        c = self._sample_counter
        head = f"no command answering sample {c} within {self.config.lockstep_timeout_s} s"
        drive, zero = self._unanswering
        zeros = f"{zero} zero(s) (Enable 0: the bridge's deadman or a refused command)"
        if drive:
            got = (f"the MCU latched {drive} drive command(s) for another sample (the last "
                   f"with RefCounter {self._unanswering_ref})"
                   + (f" and {zeros}" if zero else "") + " since it")
        elif zero:
            got = f"the MCU latched only {zeros} since it"
        else:
            got = "no command since it"
        rx = self._host_rx_ns
        quiet_s = None if rx is None else (self.mono_ns() - rx) / 1e9
        if quiet_s is None or quiet_s > 0.5:
            return (f"{head}: {got}; nothing from the host "
                    + ("ever" if quiet_s is None else f"for the last {quiet_s:.1f} s")
                    + " (is the bridge running, on this bus?)")
        why = ("its commands carried another sample's counter" if drive
               else "is the controller answering?")
        return f"{head}: {got}; the bridge is up (its frames arrive): {why}"

    def health(self) -> dict[str, Any]:
        return {"state": P.STATE_NAMES[self.state],
                "faults": [f for f, v in self.flags.items() if v],
                "applied": [float(v) for v in self.applied], "watchdog_trips": self.watchdog_trips,
                **dict(self.counters), "transport": self.backend.health()}
