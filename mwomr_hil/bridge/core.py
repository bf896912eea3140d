"""The bridge core: wheel commands -> frames, frames -> sensor readings; safety and recovery.

Pure of Zenoh (the node :mod:`mwomr_hil.nodes.bridge_node` adapts it to messages), so it is
tested against real backends in-process.

Host side of the contract in ``drivers/`` (architecture.md section 6):

* :meth:`Bridge.command`: four logical wheel voltages [V] (spec section 1 order). A command
  with a NaN or inf is rejected and the motors are commanded to zero at once (counted);
  otherwise every wheel is limited to ``+-u_max`` (counted), mapped through the driver
  profile to the motor channels (order, signs, rollers), and sent as
  ``HOST_MotorCmdA``/``HOST_MotorCmdB`` with one sequence number, in volts (1 mV/bit) or PWM
  duty as the profile says.
* **Deadman**: when no command has arrived for ``deadman_s`` (default 0.08 s) the bridge sends
  zero (``Enable = 0``) and repeats it every heartbeat until commands come back.
* **Shutdown** sends zero first, then a STOPPING heartbeat, then closes the transport.
* Received samples (``MCU_SampleTime`` + ``MCU_EncoderCh1..4`` + ``MCU_Imu`` +
  ``MCU_AppliedVoltage``) become :class:`EncoderReading`, :class:`ImuReading` and
  :class:`AppliedReading` in SI units and logical wheel order; ``MCU_Status`` becomes
  :class:`StatusReading` (the MCU's fault flags go to :meth:`Bridge.health`).
* An MCU reporting another protocol major version (``MCU_Version``) is never driven: every
  command becomes zero (counted ``refused_protocol``) and health says why.
* Bus errors (error frames, bus-off, serial framing/CRC, undecodable frames) are counted; a
  failed transport is reopened with exponential backoff while the MCU's own watchdog keeps
  the motors at zero.

Stamps: ``stamp_mode="host"`` maps the MCU clock to the host's wall clock with the smallest
observed (receive time - MCU time), allowing 100 ppm of drift; ``"mcu"`` stamps
``epoch_ns + MCU time`` (the lockstep emulator starts its clock at 0 with the trial).
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Union

import numpy as np

from . import protocol as P
from .settings import COMMAND_HOLD_S
from .backend import DriverBackend
from .errors import BackendError, ProtocolError
from .profiles import DriverProfile
from .protocol import Frame

_U32 = 1 << 32
_I32_HALF = 1 << 31


def _t4(v: Any) -> tuple[float, float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]), float(v[3]))


def _t4i(v: Any) -> tuple[int, int, int, int]:
    return (int(v[0]), int(v[1]), int(v[2]), int(v[3]))


# -------------------------------------------------------------------------------- readings
@dataclass(frozen=True)
class EncoderReading:
    """One encoder sample, logical wheels 1..4 (spec section 1)."""

    stamp_ns: int  # [ns] sample time (see the module docstring)
    counter: int  # MCU sample counter 0..255
    omega: tuple[float, float, float, float]  # [rad/s] wheel speeds, > 0 rolls forward
    ticks: tuple[int, int, int, int]  # [counts] cumulative encoder counts (profile signs)
    faults: tuple[bool, bool, bool, bool]  # encoder, overcurrent or driver fault per wheel
    mcu_ns: int = 0  # [ns] MCU clock of the sample (unwrapped)


@dataclass(frozen=True)
class ImuReading:
    stamp_ns: int  # [ns]
    counter: int
    gyro_z: float  # [rad/s] yaw rate, body z (up)
    accel: tuple[float, float]  # [m/s^2] specific force along x_b, y_b
    fault: bool = False


@dataclass(frozen=True)
class AppliedReading:
    """Voltages the MCU applies (after its own watchdog and limits)."""

    stamp_ns: int  # [ns] of the sample it came with
    counter: int
    u: tuple[float, float, float, float]  # [V] logical wheels 1..4
    channels: tuple[float, float, float, float]  # [V] motor channels 1..4


@dataclass(frozen=True)
class StatusReading:
    state: str  # BOOT, IDLE, ACTIVE, WATCHDOG, FAULT
    faults: tuple[str, ...]  # active fault flags of MCU_Status
    bus_voltage: float  # [V]
    last_seq: int
    temperature: float  # [degC]
    rx_ns: int  # [ns] host wall clock at reception


Reading = Union[EncoderReading, ImuReading, AppliedReading, StatusReading]


@dataclass(frozen=True)
class BridgeConfig:
    # [s] zero the motors when no command for this long. 80 ms, so that with the I/O loop's
    # check period and the bus latency the motors are at 0 V within 100 ms of the last
    # command (measured in docs/bridge.md); 8 missed commands at 100 Hz.
    deadman_s: float = 0.08
    heartbeat_s: float = 0.1  # [s] HOST_Heartbeat period (and deadman zero repeat)
    mcu_timeout_s: float = 0.5  # [s] no frame from the MCU for this long: "mcu_lost"
    stamp_mode: str = "host"  # "host" (MCU clock mapped to wall clock) or "mcu"
    epoch_ns: int = 0  # [ns] added to the MCU clock in stamp_mode "mcu"
    reopen_backoff_s: tuple[float, float] = (0.05, 2.0)  # [s] first and largest retry delay
    drift_ppm: float = 100.0  # [ppm] clock drift the "host" stamp mapping allows
    #: [s] stamp_mode "mcu": the longest a command answering a sample the bridge has not
    #: received yet is held for it (see Bridge.command)
    hold_s: float = COMMAND_HOLD_S

    def __post_init__(self) -> None:
        for name in ("deadman_s", "heartbeat_s", "mcu_timeout_s", "hold_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"bridge {name} = {v!r}: must be a finite number > 0 [s]")
        if self.hold_s >= self.deadman_s:
            raise ValueError(f"bridge hold_s = {self.hold_s!r} must be shorter than deadman_s "
                             f"= {self.deadman_s!r} [s] (a held command must not outlive the "
                             "deadman)")
        if self.stamp_mode not in ("host", "mcu"):
            raise ValueError(f"bridge stamp_mode = {self.stamp_mode!r}: 'host' or 'mcu'")


@dataclass
class _Sample:
    counter: int
    mcu_ns: int
    stamp_ns: int
    enc: list[dict[str, Any] | None] = field(default_factory=lambda: [None] * 4)
    emitted: bool = False


class Bridge:
    """Host side of the motor-driver contract (see the module docstring).

    Parameters
    ----------
    backend
        An open :class:`~mwomr_hil.bridge.backend.DriverBackend` with role ``"HOST"``.
    profile
        The robot's driver profile.
    config
        Timeouts and stamp mode.
    mono_ns, wall_ns
        Clocks (monotonic for timeouts, wall for stamps); injectable for tests.

    Thread use: :meth:`command` from one thread (the node's), :meth:`receive` and
    :meth:`maintain` from another (the I/O loop, :meth:`run_io`); sends are serialised.
    """

    def __init__(self, backend: DriverBackend, profile: DriverProfile,
                 config: BridgeConfig | None = None, *,
                 mono_ns: Callable[[], int] = time.monotonic_ns,
                 wall_ns: Callable[[], int] = time.time_ns) -> None:
        self.backend = backend
        self.profile = profile
        self.config = config or BridgeConfig()
        self.protocol = backend.protocol
        self.mono_ns = mono_ns
        self.wall_ns = wall_ns
        self.counters: Counter[str] = Counter()
        self.last_error = ""
        self._tx_lock = threading.RLock()
        self._closed = False
        # command side
        self._seq = 0
        self._last_cmd_ns: int | None = None  # monotonic, last valid command
        self.deadman_active = False
        self.deadman_at_ns: int | None = None  # monotonic time the last deadman fired
        self.last_command: np.ndarray = np.zeros(4)  # [V] logical, as sent (after limits)
        self._next_hb_ns = 0
        self._hb_counter = 0
        self._clear_faults_pending = True
        self._mode = P.MODE_DUTY if profile.command == "duty" else P.MODE_VOLTAGE
        #: a command held for its sample: (logical voltages, stamp, monotonic deadline)
        self._held: tuple[np.ndarray, int, int] | None = None
        #: a held command sent at hold_s with the last counter, and its sample's stamp: sent
        #: again with that sample's counter when the sample comes (a lockstep board waits for
        #: it); cleared by any newer command
        self._late: tuple[np.ndarray, int] | None = None
        # receive side
        self._sample: _Sample | None = None
        self._last_counter = 0
        self._stamp_to_counter: OrderedDict[int, int] = OrderedDict()
        self._mcu_us_last: int | None = None
        self._mcu_us_total = 0
        self._offset_ns: float | None = None
        self._offset_mcu_ns = 0
        self._count_last: list[int | None] = [None] * 4
        self._count_total = [0] * 4
        self._last_rx_mono: int | None = None
        self.mcu_state = "UNKNOWN"
        self.mcu_faults: tuple[str, ...] = ()
        self.mcu_version: dict[str, int] | None = None
        self.protocol_mismatch = False
        # link
        self.link_up = True
        self._reopen_at: int | None = None
        self._backoff_s = self.config.reopen_backoff_s[0]

    # ============================================================================ commands
    def _ref_counter(self, stamp_ns: int | None) -> int:
        if stamp_ns is not None:
            c = self._stamp_to_counter.get(int(stamp_ns))
            if c is not None:
                return c
        return self._last_counter

    def _ahead(self, stamp_ns: int | None) -> bool:
        """Whether a command stamped ``stamp_ns`` answers a sample newer than every one the
        bridge has received: possible when the controller's feedback does not come through the
        bridge (``feedback: truth`` behind the emulated board, whose truth goes out before the
        sample's frames). Only in stamp_mode "mcu", where the stamps are the MCU's samples'."""
        if stamp_ns is None or self.config.stamp_mode != "mcu":
            return False
        s = self._sample
        return int(stamp_ns) not in self._stamp_to_counter and (s is None or stamp_ns > s.stamp_ns)

    def _release_held(self, why: str) -> None:
        """Send the held command now: with its sample's counter if that sample arrived, else
        with the last counter (``why`` is counted: ``held_<why>``)."""
        held, self._held = self._held, None
        if held is None:
            return
        arr, stamp, _ = held
        if why != "matched":
            self.counters[f"held_{why}"] += 1
        if why == "timeout":  # sent with the last counter now, and again when its sample comes
            self._late = (arr, stamp)
        self._send_channels(self.profile.to_channels(arr), enable=True,
                            ref=self._ref_counter(stamp))

    def command(self, u: Sequence[float], stamp_ns: int | None = None) -> bool:
        """Send four logical wheel voltages [V]; returns True if they were sent as given
        (possibly limited), False if rejected (non-finite: zero was sent instead).

        ``stamp_ns`` is the command's stamp (the sensor sample it was computed from); the
        bridge puts that sample's counter in ``RefCounter``.
        """
        try:
            arr = np.asarray(u, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            arr = np.full(4, np.nan)
        if arr.shape != (4,) or not np.all(np.isfinite(arr)):
            self.counters["rejected_nonfinite" if arr.shape == (4,) else "rejected_shape"] += 1
            self.last_error = f"rejected command {list(np.atleast_1d(arr))}: zero sent"
            self._zero_instead(stamp_ns)
            return False
        if self.protocol_mismatch:  # the MCU would misread the frames: never drive it
            self.counters["refused_protocol"] += 1
            self._zero_instead(stamp_ns)
            return False
        um = self.profile.u_max
        over = np.abs(arr) > um
        if over.any():
            self.counters["clamped"] += int(over.sum())
            arr = np.clip(arr, -um, um)
        with self._tx_lock:  # against the I/O thread's deadman, held release and zeroes
            self._last_cmd_ns = self.mono_ns()
            if self.deadman_active:
                self.deadman_active = False
                self.counters["deadman_released"] += 1
            self.last_command = arr
            self.counters["commands"] += 1
            self._late = None  # a newer command: an older one is not sent again
            if self._held is not None:  # a newer command: the held one goes first
                self._release_held("superseded")
            if self._ahead(stamp_ns):
                # the MCU waits for RefCounter = that sample's counter (lockstep): hold the
                # command until the sample's time frame arrives (_on_sample_time), at most
                # hold_s (maintain), instead of sending the previous sample's counter
                assert stamp_ns is not None
                self.counters["held_for_sample"] += 1
                self._held = (arr, int(stamp_ns), self.mono_ns() + int(self.config.hold_s * 1e9))
                return True
            self._send_channels(self.profile.to_channels(arr), enable=True,
                                ref=self._ref_counter(stamp_ns))
        return True

    def set_epoch(self, epoch_ns: int) -> None:
        """A trial's epoch (its ``prepare``/``start``): in stamp_mode "mcu" the stamps of the
        next samples are ``epoch_ns + MCU time``.

        A new epoch begins a new stamp space, so the samples of the previous one are
        forgotten (the last sample, stamp -> counter, a command held for one of them): a
        lockstep trial that runs faster than real time ends with stamps past the next
        trial's epoch, and against that last sample the next trial's first command (stamped
        ``epoch_ns``, reaching the bridge before sample 0's frames under ``feedback: truth``)
        did not look ahead and went out at once with the previous trial's last counter. The
        MCU waited for its own counter and the trial faulted at its first step. Call it
        before the trial's first sample can come: the node does on 'prepare' (lockstep: the
        manager sends 'start', after which the board sends sample 0, only once the bridge is
        ready) or on 'start' (real time, whose 'prepare' has no epoch: sample 0 is 200 ms
        later). The same epoch again (a repeated 'prepare', then 'start') changes nothing."""
        with self._tx_lock:  # one step against command()'s _ahead / hold, on another thread
            if epoch_ns == self.config.epoch_ns:
                return
            self.config = replace(self.config, epoch_ns=int(epoch_ns))
            if self.config.stamp_mode != "mcu":
                return  # host stamps do not depend on the epoch: the samples stay valid
            self._sample = None
            self._stamp_to_counter.clear()
            self._late = None
            if self._held is not None:  # for a sample of the old epoch: never sent now
                self._held = None
                self.counters["held_dropped"] += 1

    def _zero_instead(self, stamp_ns: int | None) -> None:
        """A refused command: zero now, and an older command still held for its sample
        never goes out after it (it would drive the motors again)."""
        with self._tx_lock:
            self._late = None
            if self._held is not None:
                self._held = None
                self.counters["held_superseded"] += 1
            self._send_zero(self._ref_counter(stamp_ns))
            self._last_cmd_ns = self.mono_ns()  # the zero is a command: no deadman on top

    def _send_channels(self, ch: np.ndarray, *, enable: bool, ref: int) -> None:
        with self._tx_lock:  # one Seq per pair, and the pair's halves back to back
            self._send_pair(ch, enable, ref)

    def _send_pair(self, ch: np.ndarray, enable: bool, ref: int) -> None:
        seq = self._seq
        self._seq = (self._seq + 1) & 0xFF
        common = {"Seq": seq, "Mode": self._mode, "Enable": int(enable), "RefCounter": ref}
        if self._mode == P.MODE_DUTY:
            d = self.profile.volts_to_duty(ch)
            a = {**common, "DutyCh1": float(d[0]), "DutyCh2": float(d[1])}
            b = {**common, "DutyCh3": float(d[2]), "DutyCh4": float(d[3])}
        else:
            a = {**common, "VoltageCh1": float(ch[0]), "VoltageCh2": float(ch[1])}
            b = {**common, "VoltageCh3": float(ch[2]), "VoltageCh4": float(ch[3])}
        fa = self.protocol.encode(P.MOTOR_CMD_A, a)
        fb = self.protocol.encode(P.MOTOR_CMD_B, b)
        self._send(fa)
        self._send(fb)

    def _send_zero(self, ref: int | None = None) -> None:
        self.last_command = np.zeros(4)
        self._send_channels(np.zeros(4), enable=False,
                            ref=self._last_counter if ref is None else ref)
        self.counters["zero_commands"] += 1

    def _send(self, frame: Frame) -> bool:
        with self._tx_lock:
            if not self.link_up:
                self.counters["tx_while_down"] += 1
                return False
            try:
                self.backend.send(frame)
                return True
            except BackendError as exc:
                self._link_failed(exc)
                return False

    # ============================================================================ receive
    def receive(self, timeout: float | None) -> list[Reading]:
        """Wait up to ``timeout`` [s] for one frame from the MCU and turn it into readings."""
        if not self.link_up:
            time.sleep(min(timeout or 0.0, 0.01))
            return []
        try:
            frame = self.backend.recv(timeout)
        except BackendError as exc:
            self._link_failed(exc)
            return []
        if frame is None:
            return []
        try:
            return self.handle_frame(frame)
        except Exception as exc:  # noqa: BLE001 -- one frame must not end the I/O loop (and
            # with it the deadman): counted, kept in last_error, the loop goes on
            self.counters["handler_errors"] += 1
            self.last_error = f"frame {frame.arbitration_id:#x}: {type(exc).__name__}: {exc}"
            return []

    def handle_frame(self, frame: Frame) -> list[Reading]:
        """Decode one MCU frame; a malformed one is dropped and counted, never raised."""
        try:
            name, sig = self.protocol.decode(frame)
        except ProtocolError as exc:
            self.counters["decode_errors"] += 1
            self.last_error = f"decode: {exc}"
            return []
        self._last_rx_mono = self.mono_ns()
        rx_wall = int(frame.timestamp * 1e9) if frame.timestamp > 0 else self.wall_ns()
        if name == P.SAMPLE_TIME:
            return self._on_sample_time(sig, rx_wall)
        if name in P.ENCODER:
            return self._on_encoder(P.ENCODER.index(name), sig)
        if name == P.IMU:
            return self._on_imu(sig)
        if name == P.APPLIED:
            return self._on_applied(sig)
        if name == P.STATUS:
            return [self._on_status(sig, rx_wall)]
        if name == P.MCU_HEARTBEAT:
            self.mcu_state = self._state_name(sig)
            return []
        if name == P.VERSION:
            self.mcu_version = {k: int(v) for k, v in sig.items()}
            major = int(sig["ProtocolMajor"])
            self.protocol_mismatch = major != self.protocol.version[0]
            if self.protocol_mismatch:
                self.last_error = (f"MCU speaks protocol {major}.{int(sig['ProtocolMinor'])}, "
                                   f"the host {self.protocol.version[0]}.x: update one side")
            return []
        self.counters["unexpected_frames"] += 1  # a host frame (cannot pass the filter)
        return []

    def _state_name(self, sig: dict[str, Any]) -> str:
        """The MCU state's name; a value this host does not know (a newer firmware's) is
        named ``STATE_<n>`` and counted, not raised."""
        n = int(sig["State"])
        if 0 <= n < len(P.STATE_NAMES):
            return P.STATE_NAMES[n]
        self.counters["unknown_mcu_states"] += 1
        return f"STATE_{n}"

    def _on_sample_time(self, sig: dict[str, Any], rx_wall: int) -> list[Reading]:
        us = int(sig["TimeUs"])
        if self._mcu_us_last is None:
            self._mcu_us_total = us
        else:
            delta = (us - self._mcu_us_last) % _U32
            if delta >= _I32_HALF:  # went backwards: the MCU rebooted or restarted its clock
                self.counters["mcu_clock_resets"] += 1
                self._mcu_us_total = us
                self._offset_ns = None
                self._count_last = [None] * 4
            else:
                self._mcu_us_total += delta
        self._mcu_us_last = us
        mcu_ns = self._mcu_us_total * 1000
        if self.config.stamp_mode == "mcu":
            stamp = self.config.epoch_ns + mcu_ns
        else:
            off = rx_wall - mcu_ns
            if self._offset_ns is None:
                self._offset_ns = float(off)
            else:  # smallest delay wins; let the offset creep by the allowed drift
                creep = (mcu_ns - self._offset_mcu_ns) * self.config.drift_ppm * 1e-6
                self._offset_ns = min(self._offset_ns + max(creep, 0.0), float(off))
            self._offset_mcu_ns = mcu_ns
            stamp = mcu_ns + int(self._offset_ns)
        prev = self._sample
        if prev is not None and not prev.emitted:
            self.counters["incomplete_samples"] += 1
        counter = int(sig["Counter"])
        with self._tx_lock:  # one step with command()'s _ahead / hold: no command is held
            # for a sample that came in between the two
            self._sample = _Sample(counter, mcu_ns, stamp)
            self._last_counter = counter
            self._stamp_to_counter[stamp] = counter
            while len(self._stamp_to_counter) > 64:
                self._stamp_to_counter.popitem(last=False)
            held = self._held
            if held is not None and held[1] <= stamp:
                self._release_held("matched" if held[1] == stamp else "unmatched")
            late, self._late = self._late, (self._late if self._late is not None
                                            and self._late[1] > stamp else None)
            if late is not None and late[1] == stamp and not self.deadman_active \
                    and not self.protocol_mismatch:  # its sample came after hold_s:
                self.counters["held_resent"] += 1  # the board (lockstep) waits for this one
                self._send_channels(self.profile.to_channels(late[0]), enable=True, ref=counter)
        return []

    def _current(self, counter: int) -> _Sample | None:
        s = self._sample
        if s is None or s.counter != counter:
            self.counters["stray_frames"] += 1
            return None
        return s

    def _on_encoder(self, ch: int, sig: dict[str, Any]) -> list[Reading]:
        s = self._current(int(sig["Counter"]))
        if s is None:
            return []
        s.enc[ch] = sig
        if s.emitted or any(e is None for e in s.enc):
            return []
        s.emitted = True
        counts = np.zeros(4)
        speeds = np.zeros(4)
        faults_ch = [False] * 4
        for c, e in enumerate(s.enc):
            assert e is not None
            raw = int(e["Count"]) % _U32
            last = self._count_last[c]
            if last is None:
                self._count_total[c] = int(e["Count"])
            else:
                d = (raw - last) % _U32
                self._count_total[c] += d - _U32 if d >= _I32_HALF else d
            self._count_last[c] = raw
            counts[c] = self._count_total[c]
            speeds[c] = float(e["Speed"])
            faults_ch[c] = bool(e["EncoderFault"] or e["Overcurrent"] or e["DriverFault"])
        omega = self.profile.from_channels(speeds)
        ticks = np.rint(self.profile.from_channels(counts)).astype(np.int64)
        f = [faults_ch[w.channel - 1] for w in self.profile.wheels]
        return [EncoderReading(s.stamp_ns, s.counter, _t4(omega), _t4i(ticks),
                               (f[0], f[1], f[2], f[3]), s.mcu_ns)]

    def _on_imu(self, sig: dict[str, Any]) -> list[Reading]:
        s = self._current(int(sig["Counter"]))
        if s is None:
            return []
        gz, ax, ay = self.profile.imu_to_body(float(sig["GyroZ"]), float(sig["AccelX"]),
                                              float(sig["AccelY"]))
        return [ImuReading(s.stamp_ns, s.counter, gz, (ax, ay), bool(sig["ImuFault"]))]

    def _on_applied(self, sig: dict[str, Any]) -> list[Reading]:
        s = self._sample
        if s is None:
            self.counters["stray_frames"] += 1
            return []
        ch = np.array([float(sig[f"AppliedCh{i}"]) for i in range(1, 5)])
        u = self.profile.channels_to_logical_voltage(ch)
        return [AppliedReading(s.stamp_ns, s.counter, _t4(u), _t4(ch))]

    def _on_status(self, sig: dict[str, Any], rx_wall: int) -> StatusReading:
        faults = tuple(f for f in P.STATUS_FAULTS if int(sig[f]))
        state = self._state_name(sig)
        if faults != self.mcu_faults:
            for f in set(faults) - set(self.mcu_faults):
                self.counters[f"mcu_fault:{f}"] += 1
        self.mcu_faults = faults
        self.mcu_state = state
        return StatusReading(state, faults, float(sig["BusVoltage"]), int(sig["LastSeq"]),
                             float(sig["Temperature"]), rx_wall)

    # ======================================================================= maintenance
    def maintain(self) -> None:
        """Deadman, heartbeat, bus state and reopen; call every few ms from the I/O loop."""
        now = self.mono_ns()
        if not self.link_up:
            if self._reopen_at is not None and now >= self._reopen_at:
                self._try_reopen(now)
            return
        held = self._held
        if held is not None and now >= held[2]:
            with self._tx_lock:
                if self._held is held:
                    self._release_held("timeout")  # its sample did not come within hold_s
        dm_ns = int(self.config.deadman_s * 1e9)
        if (self._last_cmd_ns is not None and not self.deadman_active
                and now - self._last_cmd_ns >= dm_ns):
            with self._tx_lock:  # a command arriving meanwhile wins
                last = self._last_cmd_ns
                if not self.deadman_active and now - last >= dm_ns:
                    self.deadman_active = True
                    self._late = None  # zeroed: an old command must not drive them again
                    self.deadman_at_ns = now
                    self.counters["deadman_trips"] += 1
                    self.last_error = (f"deadman: no command for "
                                       f"{self.config.deadman_s * 1e3:.0f} ms, motors zeroed")
                    self._send_zero()
        if now >= self._next_hb_ns:
            self._next_hb_ns = now + int(self.config.heartbeat_s * 1e9)
            if self.deadman_active:
                self._send_zero()
            self._heartbeat(P.HOST_RUNNING)
            state = getattr(self.backend, "bus_state", None)
            if callable(state) and state() == "error":
                self.counters["bus_off"] += 1
                self._link_failed(BackendError("bus-off (python-can BusState.ERROR)"))

    def _heartbeat(self, host_state: int) -> None:
        f = self.protocol.encode(P.HOST_HEARTBEAT, {
            "Counter": self._hb_counter, "HostState": host_state,
            "ProtocolMajor": self.protocol.version[0], "ProtocolMinor": self.protocol.version[1],
            "RequestVersion": int(self.mcu_version is None),
            "ClearFaults": int(self._clear_faults_pending)})
        self._hb_counter = (self._hb_counter + 1) & 0xFF
        if self._send(f):
            self._clear_faults_pending = False

    def _link_failed(self, exc: Exception) -> None:
        with self._tx_lock:
            if not self.link_up:
                return
            self.link_up = False
            self._late = None
            if self._held is not None:  # never sent after the outage (it would be stale)
                self._held = None
                self.counters["held_dropped"] += 1
            self.counters["link_failures"] += 1
            self.last_error = f"link: {exc}"
            self._reopen_at = self.mono_ns() + int(self._backoff_s * 1e9)

    def _try_reopen(self, now: int) -> None:
        with self._tx_lock:
            try:
                self.backend.reopen()
            except BackendError as exc:
                self.counters["reopen_failures"] += 1
                self.last_error = f"reopen: {exc}"
                self._backoff_s = min(self._backoff_s * 2.0, self.config.reopen_backoff_s[1])
                self._reopen_at = now + int(self._backoff_s * 1e9)
                return
            self.link_up = True
            self._reopen_at = None
            self._backoff_s = self.config.reopen_backoff_s[0]
            self._clear_faults_pending = True
            self._sample = None
            self.counters["reopened"] += 1
        if self._last_cmd_ns is not None:  # the MCU may have tripped its watchdog meanwhile:
            self._send_zero()  # start from zero. Never driven: nothing to undo, and a lone
            # zero would latch the MCU ACTIVE and trip its watchdog (a fault that stays)

    def run_io(self, stop: threading.Event, on_readings: Callable[[list[Reading]], None],
               poll_s: float = 0.005) -> None:
        """The I/O loop: receive, hand readings over, maintain; until ``stop`` is set."""
        while not stop.is_set():
            readings = self.receive(poll_s)
            if readings:
                on_readings(readings)
            self.maintain()

    # ============================================================================ health
    @property
    def mcu_lost(self) -> bool:
        if self._last_rx_mono is None:
            return True
        return self.mono_ns() - self._last_rx_mono > self.config.mcu_timeout_s * 1e9

    def health(self) -> dict[str, Any]:
        return {"link_up": self.link_up, "deadman_active": self.deadman_active,
                "mcu_state": self.mcu_state, "mcu_faults": list(self.mcu_faults),
                "mcu_lost": self.mcu_lost, "protocol_mismatch": self.protocol_mismatch,
                "mcu_version": self.mcu_version, **dict(self.counters),
                "last_error": self.last_error, "transport": self.backend.health()}

    def error_counts(self) -> dict[str, int]:
        """Every error counter (bridge and transport), for the node's decode_errors."""
        keys = ("decode_errors", "stray_frames", "incomplete_samples", "rejected_nonfinite",
                "rejected_shape", "link_failures", "bus_off", "tx_while_down",
                "handler_errors", "unknown_mcu_states", "held_timeout", "held_unmatched")
        out = {k: self.counters[k] for k in keys if self.counters[k]}
        for k, v in self.backend.counters.items():
            if k not in ("tx", "rx", "filtered", "reopen") and v:
                out[f"transport:{k}"] = v
        return out

    # ========================================================================== shutdown
    def shutdown(self) -> None:
        """Zero the motors, say STOPPING, close the transport. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        try:
            if self.link_up:
                self._send_zero()
                self._heartbeat(P.HOST_STOPPING)
        finally:
            self.backend.shutdown()

    def __enter__(self) -> "Bridge":
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()
