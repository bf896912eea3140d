"""``mwomr-hil node bridge --backend {can,serial} ...``: Zenoh <-> the STM32 motor controller.

A thin process around :class:`mwomr_hil.bridge.core.Bridge` (architecture.md section 6): it
subscribes to the wheel command and publishes the same sensor messages the twin publishes.

Wiring::

    subscribes  cmd/wheels        WheelCommand -> Bridge.command (clamp, NaN reject, profile)
                trial/control     epoch of the trial (stamps in --stamps mcu), state
    publishes   sensors/encoders  WheelEncoders  (MCU encoder frames, SI, logical wheels)
                sensors/imu       Imu            (MCU IMU frame, body frame)
                cmd/applied       AppliedCommand (what was sent to the MCU; deadman zeros)
                clock             Clock, with --config/--trials-json (the twin behind the
                                  bridge): after each complete sample of a prepared or running
                                  trial (the epoch is known from 'prepare'), as
                                  the twin marks the end of a step's sensor data
                status/bridge     NodeStatus: bus and MCU errors in decode_errors ("bus:..."),
                                  deadman trips in deadline_misses, MCU faults in reason
                bridge/can        CanFrames, with --can-record (plant.bridge.can_record): every
                                  CAN frame sent and received, in batches every 50 ms, at each
                                  trial control message, after a trial's last command and at
                                  shutdown (mwomr_hil.bridge.can_record)

Frames are received on an I/O thread (receive, publish, deadman, heartbeat, reopen); the
command handler runs on the node thread. On SIGINT/SIGTERM the bridge commands zero first.
"""

from __future__ import annotations

import argparse
import sys
import threading
from typing import Any, ClassVar

import zenoh

from ..bridge import core
from ..bridge.backend import open_backend
from ..bridge.can_record import CanFrameRecorder
from ..bridge.core import Bridge, BridgeConfig
from ..bridge.errors import BridgeError
from ..bridge.profiles import load_profile
from ..bridge.protocol import HOST
from ..bridge.settings import SettingsError, TransportSettings
from ..msgs import keys
from ..msgs.codec import ns_to_time, time_to_ns
from ..experiment.spec import TrialSpec
from ..msgs.types import (AppliedCommand, CanFrames, Clock, Imu, TrialControl, WheelCommand,
                          WheelEncoders)
from .device_cli import DEVICE_ERRORS, add_device_arguments, device_main
from .runtime import (LOG_ERROR, LOG_INFO, LOG_WARNING, Node, ZenohOptions, now_ns,
                      run_node_process)


class BridgeNode(Node):
    """The bridge process (see the module docstring)."""

    NAME = "bridge"
    SUBSCRIBES: ClassVar[dict[str, str]] = {keys.CMD: "on_command",
                                            keys.TRIAL_CONTROL: "on_trial_control"}
    PUBLISHES = (keys.ENCODERS, keys.IMU, keys.APPLIED, keys.CLOCK)
    EXPRESS = frozenset({keys.ENCODERS, keys.IMU, keys.APPLIED, keys.CLOCK})

    def __init__(self, session: zenoh.Session, robot: str, bridge: Bridge, *,
                 trials: dict[str, TrialSpec] | None = None,
                 can_record: CanFrameRecorder | None = None, **kw: Any) -> None:
        super().__init__(session, robot, **kw)
        self.bridge = bridge
        #: --can-record: the frames' recorder, publishing on bridge/can (not in PUBLISHES:
        #: declared only when on)
        self.can_record = can_record
        self._can: threading.Thread | None = None
        if can_record is not None:
            self.add_output(keys.BRIDGE_CAN)
            can_record.sink = self._put_can
        self.trials = trials or {}
        self._spec: TrialSpec | None = None
        self._applied_lock = threading.Lock()
        self._io_stop = threading.Event()
        self._io: threading.Thread | None = None
        self._last_cmd: tuple[int, int, int] | None = None  # (seq, stamp ns, arrival ns)
        #: why the bus I/O loop ended (None: running); every later trial faults on it
        self._io_failed: str | None = None
        self._deadman_seen = 0
        #: the span of the last trial's commands (from its first command after 'start' to
        #: its last step's clock, or 'stop'; monotonic ns on the bridge's clock, end None
        #: while open): a deadman trip in it is a fault (deadline_misses, an error); between
        #: trials, when the commands stop as they should, it is what the motors are meant to
        #: get (info; every trip is in the deadman_trips counter). A trip is judged by its
        #: own time, not by when the I/O loop notices it (the next trial's first command can
        #: come in between: a trip between trials was counted so, once in a CI run)
        self._trial_span: tuple[int, int | None] | None = None
        self._armed = False  # 'start' taken, the trial's first command not yet
        self._trial_trips = 0
        self._faults_seen: tuple[str, ...] = ()
        #: sample stamp -> wall time its encoder message was published (command latency)
        self._published: dict[int, int] = {}

    # ------------------------------------------------------------------------ lifecycle
    def open(self) -> "BridgeNode":
        super().open()
        if self._io is None:
            self._io = threading.Thread(target=self._io_loop, name="bridge-io", daemon=True)
            self._io.start()
            if self.can_record is not None:
                self._can = threading.Thread(target=self._can_loop, name="bridge-can",
                                             daemon=True)
                self._can.start()
            b = self.bridge
            self.log(LOG_INFO, f"bridge up: {b.backend.name} {b.backend.health()}, profile "
                               f"{b.profile.name} ({b.profile.source}), deadman "
                               f"{b.config.deadman_s * 1e3:g} ms, stamps {b.config.stamp_mode}")
        return self

    def close(self) -> None:
        self._io_stop.set()
        for t in (self._io, self._can):
            if t is not None:
                t.join(2.0)
        try:
            self.bridge.shutdown()  # zero first, then STOPPING, then close the bus
        except BridgeError as exc:
            self.logger.warning("bridge shutdown: %s", exc)
        if self.can_record is not None:
            self.can_record.close()  # the last frames (the zero, STOPPING), while Zenoh is up
        super().close()

    def _io_loop(self) -> None:
        try:
            self.bridge.run_io(self._io_stop, self._on_readings)
        except Exception as exc:  # never die silently: the node reports and stops
            self.logger.exception("bridge I/O loop failed")
            why = f"bridge I/O loop: {exc!r}"  # bound now: Python unbinds `exc` after the block
            self._io_failed = why  # every later trial faults on it too (no bus I/O any more)
            self._post(lambda _: self.set_state("faulted", why))

    def _can_loop(self) -> None:
        """Hand the recorded frames over every period (CanFrameRecorder.poll)."""
        rec = self.can_record
        assert rec is not None
        while not self._io_stop.wait(rec.period_ns / 4e9):
            try:
                rec.poll()
            except Exception:  # a closed session at shutdown: close() flushes the rest
                self.logger.exception("bridge: publishing CAN frames failed")

    def _put_can(self, batch: CanFrames) -> None:
        """The recorder's sink (called serialised, from one thread at a time)."""
        self.out[keys.BRIDGE_CAN].put(batch)

    def _flush_can(self) -> None:
        if self.can_record is not None:
            self.can_record.flush()

    def _post(self, fn: Any) -> None:
        """Run ``fn(None)`` on the node thread (the runtime's inbox)."""
        self._inbox.put((lambda item, arrival: fn(item), None, None, 0))

    # ----------------------------------------------------------------------- I/O thread
    def _on_readings(self, readings: list[core.Reading]) -> None:
        for r in readings:
            if isinstance(r, core.EncoderReading):
                self.out[keys.ENCODERS].put(WheelEncoders(
                    timestamp=ns_to_time(r.stamp_ns), seq=0, omega=list(r.omega),
                    ticks=list(r.ticks)))
                self._published[r.stamp_ns] = now_ns()
                if len(self._published) > 256:
                    self._published.pop(next(iter(self._published)))
            elif isinstance(r, core.ImuReading):
                self.out[keys.IMU].put(Imu(timestamp=ns_to_time(r.stamp_ns), seq=0,
                                           gyro_z=r.gyro_z, accel=list(r.accel)))
            elif isinstance(r, core.AppliedReading):  # the last frame of a sample
                self._clock(r.stamp_ns)
            elif isinstance(r, core.StatusReading) and r.faults != self._faults_seen:
                new = sorted(set(r.faults) - set(self._faults_seen))
                self._faults_seen = r.faults
                if new:
                    self._post(lambda _, n=new, s=r.state: self.log(
                        LOG_WARNING, f"MCU reports {', '.join(n)} (state {s})"))
        trips = self.bridge.counters["deadman_trips"]
        if trips != self._deadman_seen:
            self._deadman_seen = trips
            self._publish_applied(ns_to_time(now_ns()), (0.0, 0.0, 0.0, 0.0), deadman=True)
            span, at = self._trial_span, self.bridge.deadman_at_ns
            if span is not None and at is not None and span[0] <= at and (
                    span[1] is None or at < span[1]):
                self._trial_trips += 1
                self._post(lambda _: self.log(LOG_ERROR, self.bridge.last_error))
            else:
                self._post(lambda _: self.log(
                    LOG_INFO, f"{self.bridge.last_error} (no trial running: as expected)"))

    def _clock(self, stamp_ns: int) -> None:
        spec, epoch = self._spec, self.bridge.config.epoch_ns
        # "ready" too: the emulated board's first sample can come over the bus before this
        # node's thread has taken the manager's 'start' (lockstep: the epoch is 'prepare''s);
        # its clock was then lost and the trial had one step less (399 of 400, under load)
        if spec is None or self.state not in ("ready", "running") or not epoch \
                or stamp_ns < epoch:
            return
        period = spec.control_period_ns
        k = (stamp_ns - epoch) // period
        if k >= spec.n_steps - 1:  # the trial's last step: its commands end here
            self._end_span()
        if k < spec.n_steps:
            self.out[keys.CLOCK].put(Clock(timestamp=ns_to_time(stamp_ns), seq=0, step=int(k),
                                           steps=spec.n_steps, period_ns=period,
                                           mode=spec.mode))  # type: ignore[arg-type]

    def _publish_applied(self, stamp: Any, u: Any, deadman: bool = False) -> None:
        last = self._last_cmd
        now = now_ns()
        latency = -1
        if last is not None and not deadman:
            # command arrival minus the wall time the bridge published the sensor sample it
            # answers (what the twin reports); -1 when that sample is not known
            sent = self._published.get(last[1])
            latency = max(-1, last[2] - sent) if sent is not None else -1
        with self._applied_lock:
            self.out[keys.APPLIED].put(AppliedCommand(
                timestamp=stamp, seq=0, u=[float(v) for v in u],
                cmd_seq=last[0] if last and not deadman else -1, cmd_latency_ns=latency,
                deadman=deadman, since_cmd_ns=max(-1, now - last[2]) if last else -1))

    # ------------------------------------------------------------------------ node thread
    def on_command(self, msg: WheelCommand, arrival_ns: int) -> None:
        stamp = time_to_ns(msg.timestamp)
        self._last_cmd = (msg.seq, stamp, arrival_ns)
        if self._armed:  # the trial's first command: from here a deadman trip is a fault
            self._trial_span, self._armed = (self.bridge.mono_ns(), None), False
        self.bridge.command(msg.u, stamp_ns=stamp)
        if self.bridge.link_up:  # link down: nothing reached the MCU (counted tx_while_down)
            self._publish_applied(msg.timestamp, self.bridge.last_command)
        spec, epoch = self._spec, self.bridge.config.epoch_ns
        if (self.can_record is not None and spec is not None and epoch
                and (stamp - epoch) // spec.control_period_ns >= spec.n_steps - 1):
            self._flush_can()  # the trial's last command: its frames before the trial ends

    def on_trial_control(self, msg: TrialControl, arrival_ns: int) -> None:
        self._flush_can()  # a batch ends at each trial boundary (the MCAP of each trial)
        if msg.epoch_ns and msg.command in ("prepare", "start"):
            # before this node says ready (the manager sends 'start' only then, and only
            # after 'start' does the board send the trial's first sample): the previous
            # trial's samples are forgotten (Bridge.set_epoch), so the trial's first command
            # is held for its sample even when it comes before that sample's frames
            self.bridge.set_epoch(msg.epoch_ns)
        if msg.command == "prepare":
            self.trial = msg.trial
            self._spec = self.trials.get(msg.trial)
            self._ready_or_faulted("ready")
        elif msg.command == "start":  # (a bridge started after 'prepare' joins here)
            self.trial = msg.trial
            self._spec = self.trials.get(msg.trial)
            self._ready_or_faulted("running")
            self._armed = self.state == "running"
        elif msg.command == "stop" and msg.trial == self.trial:
            self._end_span()
            self._spec = None
            self.set_state("idle")

    def _end_span(self) -> None:
        """The trial's commands end (its last step, or 'stop'): later trips are not misses."""
        self._armed = False
        span = self._trial_span
        if span is not None and span[1] is None:
            self._trial_span = (span[0], self.bridge.mono_ns())

    def _ready_or_faulted(self, state: str) -> None:
        """``state``, unless the bus I/O has ended: then faulted with why, under the trial's
        name (the manager ends that trial on it; a repeated prepare cannot hide it)."""
        if self._io_failed is not None:
            self.set_state("faulted", self._io_failed)
        else:
            self.set_state(state)

    def status_counters(self) -> dict[str, int]:
        """Every deadman trip (``deadman_trips``; those while a trial ran are also the
        deadline misses), and with --can-record: frames recorded, batches published, frames
        dropped."""
        return {"deadman_trips": int(self.bridge.counters["deadman_trips"]),
                **(self.can_record.health() if self.can_record is not None else {})}

    def publish_status(self) -> None:
        b = self.bridge
        with self._err_lock:
            for k, v in b.error_counts().items():
                self.decode_errors[f"bus:{k}"] = v
        self.deadline_misses = self._trial_trips  # deadman trips while a trial ran
        if self.state != "faulted":
            parts = []
            if b.mcu_faults:
                parts.append(f"MCU faults: {', '.join(b.mcu_faults)}")
            if not b.link_up:
                parts.append(f"link down ({b.last_error})")
            elif b.mcu_lost:
                parts.append("no frames from the MCU")
            if b.protocol_mismatch:
                parts.append(b.last_error)
            self.reason = "; ".join(parts)
        super().publish_status()


# ------------------------------------------------------------------------------- process
def build_bridge(settings: TransportSettings) -> Bridge:
    """Open the backend and build the bridge core from settings (raises BridgeError)."""
    if settings.can_record and settings.backend != "can":
        raise SettingsError(f"--can-record records CAN frames; the {settings.backend} backend "
                            "has none: drop --can-record, or use --backend can")
    profile = load_profile(settings.profile)
    backend = open_backend(settings.backend, role=HOST, **settings.backend_kwargs())
    stamps = "mcu" if settings.stamps == "mcu" else "host"
    return Bridge(backend, profile, BridgeConfig(deadman_s=settings.deadman_s,
                                                 stamp_mode=stamps))


def attach_can_recorder(bridge: Bridge) -> CanFrameRecorder:
    """A :class:`CanFrameRecorder` fed by ``bridge``'s CAN backend (``--can-record``)."""
    backend = bridge.backend
    add = getattr(backend, "add_listener", None)
    if add is None:
        raise SettingsError(f"--can-record: the {backend.name} backend hands over no CAN "
                            "frames (use --backend can)")
    rec = CanFrameRecorder(str(getattr(backend, "channel_info", "")), bridge.protocol)
    add(rec)
    return rec


def run(settings: TransportSettings, zopts: ZenohOptions, robot: str = "mwomr0",
        name: str | None = None, parent_pid: int | None = None,
        trials: dict[str, TrialSpec] | None = None) -> int:
    bridge = build_bridge(settings)
    try:
        rec = attach_can_recorder(bridge) if settings.can_record else None
        return run_node_process(lambda s: BridgeNode(s, robot, bridge, name=name,
                                                     parent_pid=parent_pid, trials=trials,
                                                     can_record=rec),
                                zopts)
    finally:
        bridge.shutdown()


add_arguments = add_device_arguments


def main(args: argparse.Namespace) -> int:
    """``mwomr-hil node bridge``: exit 0 on SIGINT/SIGTERM, 2 on bad options."""
    def start(settings: TransportSettings, zopts: ZenohOptions) -> int:
        trials: dict[str, TrialSpec] = {}
        robot = args.robot or "mwomr0"
        if getattr(args, "config", None) or getattr(args, "trials_json", None):
            from .trials import load_trials, load_trials_json
            if getattr(args, "config", None):
                _, trials, robot = load_trials(args.config, getattr(args, "trial", None),
                                               args.robot)
            else:
                trials, robot = load_trials_json(args.trials_json, args.robot)
        return run(settings, zopts, robot, getattr(args, "name", None),
                   getattr(args, "parent_pid", None), trials)

    return device_main(args, "bridge", start, errors=(*DEVICE_ERRORS, OSError))


if __name__ == "__main__":  # pragma: no cover
    p = argparse.ArgumentParser(prog="python -m mwomr_hil.nodes.bridge_node")
    add_arguments(p)
    sys.exit(main(p.parse_args()))
