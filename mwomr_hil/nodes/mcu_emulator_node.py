"""``mwomr-hil node mcu-emulator ...``: an emulated STM32 running the twin, on a real bus.

A thin process around :class:`mwomr_hil.bridge.mcu_emulator.McuEmulator`. It plays the device
side of ``drivers/``: CAN frames through the DBC (python-can, e.g. ``udp_multicast`` across
processes) or the same bytes in COBS/CRC packets on a pseudo-terminal it creates.

Two ways to run it:

* **standalone** (no ``--config``): a firmware loop in real time, on its own clock, driving a
  twin of the paper's robot at rest at the origin; what a bench test of the bridge needs.
  Every time the outputs go to zero it logs ``MCU outputs -> zero (cause=...)`` with the wall
  time and the time since the last latched command.
* **as the plant of a trial** with ``plant: {type: twin, via: can|serial}``: ``mwomr-hil
  node twin`` runs this node under the name ``twin`` (the twin, behind the bridge), builds the
  trial's twin and sensor models on ``prepare``, starts a bridge process of its own on the
  trial's ``plant.bridge`` settings, and runs the trial in lockstep or real time with the MCU
  clock on simulated time (the bridge stamps ``epoch + MCU time``: the same stamps the direct
  twin gives).

Wiring::

    subscribes  trial/control      prepare / start / stop (as the twin)
                status/bridge      a faulted bridge faults the trial
    publishes   truth/pose         TruePose (ground truth of the emulated robot)
                tf                 FrameTransform world -> base
                sensors/pose       the trial's pose sensor (not on the motor bus)
                sensors/lidar      the trial's lidar scans (not on the motor bus)
                (its bridge publishes sensors/encoders, sensors/imu, cmd/applied and the
                step's ``clock`` once the step's bus frames are in)
                status/<name>      NodeStatus: MCU state and faults in reason
    bus         MCU_* frames out, HOST_* frames in (drivers/mwomr_stm32.dbc)
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from typing import Any, ClassVar

import zenoh

from ..bridge.backend import DriverBackend, open_backend
from ..bridge.mcu_emulator import EmulatedRobot, LockstepTimeout, McuConfig, McuEmulator
from ..bridge.profiles import load_profile
from ..bridge.protocol import MCU, STATE_NAMES
from ..bridge.settings import (SettingsError, TransportSettings, _num, from_args,
                               plant_settings)
from ..experiment.spec import TrialSpec
from ..msgs import keys
from ..msgs.types import NodeStatus
from .convert import sample_to_message, truth_messages
from .device_cli import DEVICE_ERRORS, add_device_arguments, device_main
from .runtime import LOG_INFO, LOG_WARNING, NodeError, ZenohOptions, now_ns, run_node_process
from .trial_node import TrialNode
from .trials import timeout


def _wall_of(mono_ns: int) -> int:
    return time.time_ns() - (time.monotonic_ns() - mono_ns)


class McuEmulatorNode(TrialNode):
    """The emulated MCU process (see the module docstring)."""

    NAME = "mcu-emulator"
    SUBSCRIBES: ClassVar[dict[str, str]] = {**TrialNode.SUBSCRIBES,
                                            keys.status("bridge"): "on_bridge_status"}
    PUBLISHES = (keys.TRUTH, keys.TF, keys.POSE_SENSOR, keys.LIDAR)
    EXPRESS = frozenset({keys.TRUTH, keys.POSE_SENSOR})

    def __init__(self, session: zenoh.Session, trials: dict[str, TrialSpec], robot: str, *,
                 backend: DriverBackend, settings: TransportSettings,
                 sample_rate_hz: float = 100.0, bridge_cmd: list[str] | None = None,
                 **kw: Any) -> None:
        super().__init__(session, trials, robot, **kw)
        self.settings = settings
        self.profile = load_profile(settings.profile)
        self.PEERS = ("estimator", "controller", "bridge") if trials else ()  # type: ignore[misc]
        from ..model.params import PAPER
        from ..plant.twin import Twin
        period = int(round(1e9 / sample_rate_hz / 1000)) * 1000
        self.emu = McuEmulator(backend, self.profile, EmulatedRobot(Twin(PAPER)),
                               McuConfig(sample_period_ns=period,
                                         watchdog_s=settings.watchdog_s))
        self._fw_stop = threading.Event()
        self._trial_stop = threading.Event()
        self._job: tuple[TrialSpec, EmulatedRobot, McuConfig, int] | None = None
        self._job_lock = threading.Lock()
        self._fw: threading.Thread | None = None
        self._zero_seen = 0
        self._bridge_cmd = bridge_cmd
        self._bridge_proc: subprocess.Popen[bytes] | None = None
        #: why the firmware thread ended (None: running); every later trial faults on it
        self._fw_failed: str | None = None
        self._k = 0
        self._epoch_run = 0

    # ------------------------------------------------------------------------ lifecycle
    def open(self) -> "McuEmulatorNode":
        if self._bridge_cmd and self._bridge_proc is None:
            # its own session: a terminal's Ctrl-C reaches this process only, which then
            # stops the bridge in order (close: SIGINT, the bridge zeroes the motors first);
            # if this process dies, the bridge sees --parent-pid go
            self._bridge_proc = subprocess.Popen(self._bridge_cmd, stdin=subprocess.DEVNULL,
                                                 start_new_session=True)
        super().open()
        if self._fw is None:
            self._fw = threading.Thread(target=self._firmware, name="mcu-firmware", daemon=True)
            self._fw.start()
            b = self.emu.backend
            self.log(LOG_INFO, f"MCU emulator up: {b.name} {b.health()}, profile "
                               f"{self.profile.name}, watchdog {self.emu.config.watchdog_s * 1e3:g}"
                               f" ms, {'trials' if self.trials else 'standalone'}")
        return self

    def close(self) -> None:
        self._fw_stop.set()
        self._trial_stop.set()
        if self._fw is not None:
            self._fw.join(3.0)
        p = self._bridge_proc
        if p is not None and p.poll() is None:
            p.send_signal(signal.SIGINT)  # the bridge zeroes the motors first
            try:
                p.wait(5.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(2.0)
        self.emu.backend.shutdown()
        super().close()

    def _post(self, fn: Any) -> None:
        """Run ``fn()`` on the node thread (the runtime's inbox)."""
        self._inbox.put((lambda item, arrival: fn(), None, None, 0))

    # --------------------------------------------------------------------- trial hooks
    def prepare_trial(self, trial: TrialSpec) -> None:
        from ..experiment.runner import build_twin
        from .placeholder import make_sensors
        if self._fw_failed is not None:  # the firmware thread is gone: nothing would run
            raise RuntimeError(f"{self._fw_failed} (restart this node)")
        period = trial.control_period_ns
        if period % 1000:
            raise ValueError(f"control period {period} ns is not a whole number of "
                             "microseconds: the MCU clock counts us (choose a control rate "
                             "such as 100, 200, 250, 500 or 1000 Hz)")
        twin = build_twin(trial)
        sensors = make_sensors(trial)
        if hasattr(sensors, "reset"):
            try:
                sensors.reset(twin)
            except TypeError:
                sensors.reset(0)
        robot = EmulatedRobot(twin, sensors)
        self.fault_source = (twin, sensors)  # status counters (per physics step here)
        cfg = McuConfig(sample_period_ns=period, watchdog_s=self.settings.watchdog_s,
                        mode=trial.mode, clock="sim",
                        lockstep_timeout_s=timeout(trial, "lockstep_s"))
        self._pending = (trial, robot, cfg)

    def start_trial(self) -> None:
        trial, robot, cfg = self._pending
        epoch = self.epoch_ns or now_ns()
        self._trial_stop.clear()
        with self._job_lock:
            self._job = (trial, robot, cfg, epoch)
        self.note(f"trial {self.trial!r}: {trial.mode} behind the bridge ({self.settings.backend})"
                  f", {trial.n_steps} steps of {trial.control_period_ns} ns")

    def stop_trial(self, reason: str) -> None:
        self._trial_stop.set()

    def on_bridge_status(self, msg: NodeStatus, arrival_ns: int) -> None:
        if self.state == "running" and msg.state == "faulted":
            self.fault(f"bridge faulted: {msg.reason}")

    def on_alive(self, node: str, alive: bool) -> None:
        if node == "bridge" and not alive and self.state == "running":
            self.fault("the bridge process is gone (its liveliness token went away); the MCU "
                       "watchdog zeroes the motors")

    def publish_status(self) -> None:
        if self.state not in ("faulted",):
            e = self.emu
            faults = [f for f, v in e.flags.items() if v]
            self.reason = f"MCU {STATE_NAMES[e.state]}" + (f", faults {faults}" if faults else "")
        super().publish_status()

    # ------------------------------------------------------------------- firmware thread
    def _firmware(self) -> None:
        e = self.emu
        try:
            while not self._fw_stop.is_set():
                with self._job_lock:
                    job, self._job = self._job, None
                if job is not None:
                    self._run_trial(*job)
                elif not self.trials:
                    # standalone: a free-running MCU on its own clock
                    e.run_realtime(self._fw_stop, on_sample=self._standalone_sample)
                else:
                    e.poll(0.01)  # between trials: commands and heartbeats, no samples
                    e.check_watchdog()
                    e.send_housekeeping()
                    self._report_zero()
        except Exception as exc:
            self.logger.exception("MCU firmware loop failed")
            why = f"MCU emulator loop: {type(exc).__name__}: {exc}"  # `exc` ends with the block
            self._fw_failed = why  # no later trial can run either: prepare_trial says why
            self._post(lambda: self.fault(why))

    def _report_zero(self) -> None:
        e = self.emu
        while self._zero_seen < len(e.zero_events):
            mono, cause = e.zero_events[self._zero_seen][:2]
            self._zero_seen += 1
            since = (mono - e.last_drive_ns) / 1e6 if e.last_drive_ns else float("nan")
            text = (f"MCU outputs -> zero (cause={cause}) wall_ns={_wall_of(mono)} "
                    f"since_last_drive_command_ms={since:.1f}")
            self._post(lambda t=text, c=cause: self.log(
                LOG_WARNING if c == "watchdog" else LOG_INFO, t))
            if self.state == "running" and self.spec is not None \
                    and self.spec.mode == "realtime":
                why = ("its own watchdog: no command within "
                       f"{e.config.watchdog_s * 1e3:g} ms" if cause == "watchdog"
                       else "the bridge's deadman (commands stopped)")
                self._post(lambda w=why: self.fault(f"motors zeroed by {w}"))

    def _standalone_sample(self, e: McuEmulator) -> None:
        self._report_zero()
        if e.counters["samples"] % 10 == 0:
            self._publish_truth(now_ns(), e.robot)

    def _run_trial(self, trial: TrialSpec, robot: EmulatedRobot, cfg: McuConfig,
                   epoch: int) -> None:
        e = self.emu
        e.config = cfg
        e.robot = robot
        e.flags = {f: False for f in e.flags}
        e.on_measured = self._trial_world
        self._k = 0
        self._epoch_run = epoch
        n = trial.n_steps
        try:
            if cfg.mode == "lockstep":
                e.start_lockstep(self._trial_sample)
                for k in range(n):
                    if not e.lockstep_step(self._trial_stop, self._trial_sample,
                                           send_next=k < n - 1):
                        return
                    self.step = k
            else:
                start_mono = time.monotonic_ns() + (epoch - time.time_ns())
                e.run_realtime(self._trial_stop, self._trial_sample,
                               until_ns=n * cfg.sample_period_ns, start_mono_ns=start_mono)
                self._report_zero()
                if self._trial_stop.is_set():
                    return
                self.step = n - 1
        except LockstepTimeout as exc:
            why = f"lockstep: {exc}"  # bound now: Python unbinds `exc` when the block ends
            self._post(lambda: (setattr(self, "deadline_misses", self.deadline_misses + 1),
                                self.fault(why)))
            return
        finally:
            e.on_measured = None
        self._post(lambda: self.set_state("done") if self.state == "running" else None)

    def _trial_world(self, e: McuEmulator) -> None:
        """Sensors read for a sample: publish what does not travel on the motor bus (truth,
        tf, the pose sensor, lidar) *before* its frames go out, so that it reaches the
        estimator ahead of the bridge's ``clock`` for that step."""
        stamp = self._epoch_run + e.robot.t_ns
        self._publish_truth(stamp, e.robot)
        for smp in e.robot.world:
            try:
                suffix, msg = sample_to_message(smp, self._epoch_run)
            except TypeError:
                self.warn_once(f"no-msg:{type(smp).__name__}",
                               f"sensor sample {type(smp).__name__} has no message yet: dropped")
                continue
            self.out[suffix].put(msg)  # type: ignore[arg-type]

    def _trial_sample(self, e: McuEmulator) -> None:
        self._k += 1
        self._report_zero()

    def _publish_truth(self, stamp_ns: int, robot: EmulatedRobot) -> None:
        truth, tf = truth_messages(stamp_ns, robot.twin)
        self.out[keys.TRUTH].put(truth)
        self.out[keys.TF].put(tf)


# ------------------------------------------------------------------------------- process
def _is_path_endpoint(ep: str) -> bool:
    """``unixsock-stream/PATH`` (or ``unixpipe/PATH``): the address is a file path (which may
    hold ':' or look like an address), no host and no port."""
    return ep.partition("/")[0] in ("unixsock-stream", "unixpipe")


def _loopback(ep: str) -> str:
    """An endpoint this host listens on, as a local process dials it (a path as it is)."""
    if _is_path_endpoint(ep):
        return ep
    return ep.replace("/0.0.0.0:", "/127.0.0.1:", 1).replace("/[::]:", "/[::1]:", 1)


def _port(ep: str) -> str | None:
    """The port of ``proto/host:port[?metadata][#config]``; None for a path endpoint."""
    if _is_path_endpoint(ep):
        return None
    return ep.split("?", 1)[0].split("#", 1)[0].rpartition(":")[2]


def bridge_zenoh_options(zopts: ZenohOptions) -> ZenohOptions:
    """The Zenoh options of the bridge process a plant node starts (docs/bridge.md, "Behind
    the bridge on a secured network").

    A peer, multicast scouting off, that dials every endpoint this process listens on (a
    wildcard address as loopback; OS-chosen ports left out) or connects to, whether given on
    the command line or in the ``--zenoh-config`` file, and listens on an OS-chosen port
    (Zenoh's peer default; ``tls/`` under TLS), never on this process's own. It has this
    process's security: the same ``--zenoh-config`` file, TLS identity, ``--no-mtls`` and
    ``--acl``, and its ``--rt-priority``. The identity is the twin's: the access-control
    policy gives ``twin`` every key the bridge puts (sensors/**, cmd/applied, clock; status, log and sync are open), so the
    plant's host needs no ``bridge`` certificate (that one stays with the robot's bridge).

    Raises NodeError when there is nothing to dial (Zenoh's defaults: no endpoints, this
    process on an OS-chosen port): the bridge could never reach this process.
    """
    from ..security.zenoh_config import config_endpoints
    _, listen, connect, tls_on = config_endpoints(zopts.to_config())
    dial = [_loopback(ep) for ep in listen if _port(ep) != "0"] + connect
    if not dial:
        raise NodeError(
            "the twin behind the bridge (plant.via: can|serial) starts a bridge process that "
            "dials this process's endpoints, and there are none to dial (listening on "
            f"{', '.join(listen) or 'nothing'}: an OS-chosen port); pass --listen ENDPOINT "
            "(e.g. tcp/127.0.0.1:7447 or unixsock-stream/PATH) or --connect ENDPOINT, or a "
            "--zenoh-config file that sets them ('mwomr-hil run' does this for its nodes)")
    return ZenohOptions(mode="peer", connect=tuple(dict.fromkeys(dial)),
                        listen=(f"{'tls' if tls_on or zopts.secured else 'tcp'}/[::]:0",),
                        config_file=zopts.config_file, multicast_scouting=False,
                        tls_dir=zopts.tls_dir, tls_name=zopts.tls_name, mtls=zopts.mtls,
                        acl=zopts.acl, rt_priority=zopts.rt_priority)


def _bridge_command(settings: TransportSettings, zopts: ZenohOptions, robot: str,
                    trials_args: list[str]) -> list[str]:
    """The bridge process a plant node starts: same bus, stamps on the MCU (= trial) clock,
    the same trials (it publishes each step's ``clock``), joined to this process's Zenoh
    endpoints with its security options (:func:`bridge_zenoh_options`)."""
    return [sys.executable, "-m", "mwomr_hil.cli", "node", "bridge",
            *replace(settings, stamps="mcu").to_args(), *trials_args, "--robot", robot,
            "--parent-pid", str(os.getpid()), *bridge_zenoh_options(zopts).to_args()]


def run(settings: TransportSettings, zopts: ZenohOptions, robot: str, *,
        trials: dict[str, TrialSpec] | None = None, name: str | None = None,
        parent_pid: int | None = None, source: str = "", sample_rate_hz: float = 100.0,
        bridge_trials_args: list[str] | None = None) -> int:
    """Run the emulator; with ``bridge_trials_args`` (``--config F`` / ``--trials-json F``)
    also its own bridge process serving the same trials."""
    bridge_cmd = (None if bridge_trials_args is None  # its errors before the bus opens
                  else _bridge_command(settings, zopts, robot, bridge_trials_args))
    backend = open_backend(settings.backend, role=MCU, **settings.backend_kwargs(True))
    try:
        return run_node_process(lambda s: McuEmulatorNode(
            s, trials or {}, robot, backend=backend, settings=settings, name=name,
            parent_pid=parent_pid, source=source, sample_rate_hz=sample_rate_hz,
            bridge_cmd=bridge_cmd), zopts)
    finally:
        backend.shutdown()


def run_as_twin(args: argparse.Namespace, trials: dict[str, TrialSpec], robot: str,
                source: str) -> int:
    """``mwomr-hil node twin`` for trials with ``plant.via`` = can or serial: this emulator,
    named ``twin``, plus its own bridge process."""
    try:
        settings = plant_settings(trials)
        if settings is None:
            raise SettingsError("no trial runs behind the bridge (plant.via is direct)")
        # the bus options given on the command line override the trial's (each only when
        # given), then what a run must choose itself (a multicast port, a pty path)
        given = from_args(args, settings)
        settings = given.resolved_for_run()
        zopts = ZenohOptions.from_args(args)
        targs = (["--config", args.config] if getattr(args, "config", None)
                 else ["--trials-json", args.trials_json])
        if getattr(args, "trial", None):
            targs += ["--trial", args.trial]
        try:
            return run(settings, zopts, robot, trials=trials, name="twin",
                       parent_pid=getattr(args, "parent_pid", None), source=source,
                       bridge_trials_args=targs)
        finally:
            if settings.serial_port != given.serial_port:  # the pty's directory is ours
                shutil.rmtree(os.path.dirname(settings.serial_port), ignore_errors=True)
    except DEVICE_ERRORS as exc:
        print(f"mwomr-hil node twin (behind the bridge): {exc}", file=sys.stderr)
        return 2


add_arguments = add_device_arguments


def main(args: argparse.Namespace) -> int:
    """``mwomr-hil node mcu-emulator`` standalone: exit 0 on SIGINT/SIGTERM, 2 on bad options."""
    return device_main(args, "mcu-emulator", lambda settings, zopts: run(
        settings, zopts, args.robot or "mwomr0", name=getattr(args, "name", None),
        parent_pid=getattr(args, "parent_pid", None),
        sample_rate_hz=_num("--sample-rate-hz", getattr(args, "sample_rate_hz", 100.0))),
        serial_port_hint=" (where the emulator creates its pseudo-terminal)")


if __name__ == "__main__":  # pragma: no cover
    p = argparse.ArgumentParser(prog="python -m mwomr_hil.nodes.mcu_emulator_node")
    add_arguments(p)
    sys.exit(main(p.parse_args()))
