"""The plant twin node: applies wheel commands to the virtual robot, publishes its sensors and
the ground truth (architecture.md sections 1 and 4).

Lockstep (``mode: lockstep``): the twin owns simulation time. Step k (``t_k = k Ts``)::

    publish sensors(t_k), clock(k), then cmd/applied(t_{k-1}), truth(t_k), tf
    wait for cmd/wheels stamped t_k           (none within timeouts.lockstep_s: faulted)
    twin.step(u, Ts)                          (actuator limit, ZOH, RK4 to t_{k+1})

The step is event driven: the command's Zenoh callback (``DIRECT``) integrates and publishes
the next step at once, with no handoff to the node thread, which only watches the timeout.
What nobody waits for (cmd/applied, truth, tf) goes last, back to back (``Node.batch``). The
last step's ``cmd/applied`` is published at the end.

Real time (``mode: realtime``): step k runs at wall time ``epoch + k Ts``; the twin applies the
last command it took (zero-order hold) and, when none has been taken for
``timeouts.deadman_s`` (default 100 ms), zeroes the motors, reports it (``cmd/applied`` with
``deadman: true``, a log error) and ends the trial as faulted. A step that starts more than one
period late, or finds that the command of the previous step has not arrived, counts as a
deadline miss.

A command can only answer a step the twin has published: its stamp is the stamp of the
sensors, clock or truth of a step (the estimate's, the controller's input's), so it is never
later than the twin's latest published step. One stamped later (a clock error, a forged or
corrupted message) is dropped and counted (``cmd_future_stamp`` in ``status/twin``), logged
once per trial, and the held command stays: otherwise, in real time, it would displace every
later command (each older than it) until the deadman tripped, and in lockstep it would be
ignored silently. A command older than the awaited step (lockstep) or than the held command
(real time) is dropped and counted as ``cmd_stale``. Both counts are over the node's life,
like ``decode_errors``; a deadman or lockstep-timeout fault names the commands dropped since
the last one taken.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

import zenoh

from ..experiment.spec import TrialSpec
from ..msgs import keys
from ..msgs.codec import ns_to_time, time_to_ns
from ..msgs.types import (AppliedCommand, Clock, FrameTransform, Quaternion, TruePose, Vector3,
                          WheelCommand)
from .convert import BASE, WORLD, pose3, sample_to_message, truth_messages
from .placeholder import make_sensors
from .runtime import now_ns
from .trial_node import TrialNode
from .trials import timeout

_ZERO4 = (0.0, 0.0, 0.0, 0.0)


class TwinNode(TrialNode):
    """Virtual plant (``mwomr_hil.plant.twin.Twin``) behind the Zenoh interface."""

    NAME = "twin"
    SUBSCRIBES: ClassVar[dict[str, str]] = {**TrialNode.SUBSCRIBES, keys.CMD: "on_command"}
    PUBLISHES = (keys.ENCODERS, keys.IMU, keys.POSE_SENSOR, keys.LIDAR, keys.TRUTH, keys.TF,
                 keys.CLOCK, keys.APPLIED)
    PEERS = ("estimator", "controller")
    DIRECT = frozenset({keys.CMD})

    def __init__(self, session: zenoh.Session, trials: dict[str, TrialSpec], robot: str,
                 **kw: Any) -> None:
        super().__init__(session, trials, robot, **kw)
        self.twin: Any = None
        self.sensors: Any = None
        self._cmd: tuple[WheelCommand, int] | None = None  # (command, arrival ns)
        self._applied: AppliedCommand | None = None  # of the last step, not yet published
        self._k = 0
        # lockstep: the stamp of the awaited command [ns] (None: none awaited), when the
        # step's sensors went out (wall clock [ns]) and the step's deadline (monotonic [ns])
        self._await: int | None = None
        self._sent_wall = 0
        self._deadline = 0
        #: [ns] stamp of the latest step this trial published (None: none yet): no command
        #: can answer a later one
        self._published_ns: int | None = None
        #: commands dropped over the node's life (status counters, see the module docstring)
        self.cmd_future_stamp = 0
        self.cmd_stale = 0
        #: commands dropped since the last one taken (future-stamped, stale), for the deadman
        self._dropped_since = [0, 0]

    # ----------------------------------------------------------------------------- trial
    def prepare_trial(self, trial: TrialSpec) -> None:
        from ..experiment.runner import build_twin
        if trial.mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode = {trial.mode!r}: choose 'lockstep' or 'realtime'")
        self.twin = build_twin(trial)
        self.sensors = make_sensors(trial)
        self.fault_source = (self.twin, self.sensors)
        self.sensors.reset(self.twin)
        self.period_ns = trial.control_period_ns
        self.n_steps = trial.n_steps
        self.lockstep_ns = int(timeout(trial, "lockstep_s") * 1e9)
        self.deadman_ns = int(timeout(trial, "deadman_s") * 1e9)
        self._cmd = None
        self._applied = None
        self._k = 0
        self._await = None
        # the dropped-command warnings: once per trial, a trial run again included
        self._logged_kinds -= {f"cmd-future:{trial.name}", f"cmd-stale:{trial.name}"}

    def start_trial(self) -> None:
        assert self.spec is not None
        if self.spec.mode == "realtime" and not self.epoch_ns:
            self.epoch_ns = now_ns()
        self._cmd = None
        self._published_ns = None
        self._dropped_since = [0, 0]
        # the deadman counts from step 0 (in real time the epoch is a little ahead of start)
        self._start_wall = max(now_ns(), self.epoch_ns)
        self.note(f"trial {self.trial!r}: {self.spec.mode}, {self.n_steps} steps of "
                  f"{self.period_ns} ns")
        if self.spec.mode == "lockstep":
            self._lockstep_next()

    def stop_trial(self, reason: str) -> None:
        self.twin = None
        self._await = None

    # ------------------------------------------------------------------------------ inputs
    def status_counters(self) -> dict[str, int]:
        """The fault counters, and the commands dropped (see the module docstring)."""
        return {**super().status_counters(), "cmd_future_stamp": self.cmd_future_stamp,
                "cmd_stale": self.cmd_stale}

    def on_command(self, msg: WheelCommand, arrival_ns: int) -> None:
        if self.state != "running":
            return
        stamp = time_to_ns(msg.timestamp)
        latest = self._published_ns
        if latest is None or stamp > latest:  # answers no step published yet
            self._drop_future(msg, stamp, latest)
            return
        stamp_ns = self._await
        if stamp_ns is not None:  # lockstep: the command of this step ends it
            if stamp == stamp_ns:
                self._await = None
                self._dropped_since = [0, 0]
                self._apply(stamp_ns, msg.u, msg.seq, arrival_ns - self._sent_wall)
                self._lockstep_next()
            else:  # older than the awaited step (a later one is later than the latest)
                self._drop_stale(msg, stamp, stamp_ns, "the awaited step")
            return
        cur = self._cmd
        if cur is None or stamp >= time_to_ns(cur[0].timestamp):
            self._cmd = (msg, arrival_ns)
            self._dropped_since = [0, 0]
        else:
            self._drop_stale(msg, stamp, time_to_ns(cur[0].timestamp), "the held command")

    def _drop_future(self, msg: WheelCommand, stamp: int, latest: int | None) -> None:
        self.cmd_future_stamp += 1
        self._dropped_since[0] += 1
        when = (f"{(stamp - latest) / 1e9:.6g} s after the latest step published (t = "
                f"{(latest - self.epoch_ns) / 1e9:.6g} s)" if latest is not None
                else "before the trial's first step was published")
        self.warn_once(f"cmd-future:{self.trial}", (
            f"trial {self.trial!r}: dropped cmd/wheels seq {msg.seq} stamped {stamp} ns, "
            f"{when}: a command answers a published step, so it cannot be stamped later; "
            "the held command stays (counted in status/twin counters cmd_future_stamp; "
            "logged once per trial)"))

    def _dropped_note(self) -> str:
        """For a deadman or lockstep fault: the commands that came since the last one taken,
        but were dropped ('' none)."""
        future, stale = self._dropped_since
        if not future and not stale:
            return ""
        lockstep = self.spec is not None and self.spec.mode == "lockstep"
        return (f"; {future + stale} dropped since the last command taken: {future} stamped "
                f"after the latest step published (cmd_future_stamp), {stale} older than the "
                f"{'awaited step' if lockstep else 'held command'} (cmd_stale)")

    def _drop_stale(self, msg: WheelCommand, stamp: int, ref: int, what: str) -> None:
        self.cmd_stale += 1
        self._dropped_since[1] += 1
        self.warn_once(f"cmd-stale:{self.trial}", (
            f"trial {self.trial!r}: dropped cmd/wheels seq {msg.seq} stamped {stamp} ns, "
            f"{(ref - stamp) / 1e9:.6g} s older than {what} (counted in status/twin "
            "counters cmd_stale; logged once per trial)"))

    # -------------------------------------------------------------------------------- loop
    def run(self) -> int:
        self.open()
        while not self.stopping:
            if self.state == "running" and self.twin is not None and self.spec is not None \
                    and self.spec.mode == "realtime":
                if self._k >= self.n_steps:
                    with self._dispatch:
                        self._flush_applied()
                        self.set_state("done")
                else:
                    self._realtime_step()
            elif self._await is not None:
                self._lockstep_watch()
            else:
                self.spin_once(0.2)
        return 0

    def publish_sensors(self, epoch_ns: int) -> None:
        """The twin's sensor publishing, in one place (the estimation issue's sensor models
        replace ``self.sensors``): every sample the sensor model has at this step, each
        published as soon as it is produced."""
        for sample in self.sensors.observe(self.twin):
            suffix, msg = sample_to_message(sample, epoch_ns)
            self.out[suffix].put(msg)  # type: ignore[arg-type]

    def _publish_state(self, stamp_ns: int) -> None:
        truth, tf = truth_messages(stamp_ns, self.twin)
        self.out[keys.TRUTH].put(truth)
        self.out[keys.TF].put(tf)

    def _apply(self, stamp_ns: int, u: Any, cmd_seq: int, latency_ns: int,
               deadman: bool = False, since_ns: int = -1) -> None:
        """Integrate step k with ``u`` held; ``cmd/applied`` of step k is published after the
        next step's sensors (off the control loop's critical path), or at the end."""
        self.twin.step(u, self.period_ns)
        self._applied = AppliedCommand(
            timestamp=ns_to_time(stamp_ns), seq=0, u=list(self.twin.last_applied_u_tuple()),
            cmd_seq=cmd_seq, cmd_latency_ns=latency_ns, deadman=deadman, since_cmd_ns=since_ns)
        self.step = self._k
        self._k += 1

    def _flush_applied(self) -> None:
        if self._applied is not None:
            self.out[keys.APPLIED].put(self._applied)
            self._applied = None

    def _publish_step(self, stamp_ns: int, mode: str) -> None:
        """Step k's messages: the sensors (each as soon as it is produced), the clock (the
        step's sensor data is complete: the EKF publishes on it, issue 4), then, back to back,
        what only the recorder reads (cmd/applied of step k-1, truth, tf)."""
        self._published_ns = stamp_ns  # first: a command for it may arrive at once
        self.publish_sensors(self.epoch_ns)
        self.out[keys.CLOCK].put(Clock(timestamp=ns_to_time(stamp_ns), seq=0, step=self._k,
                                       steps=self.n_steps, period_ns=self.period_ns,
                                       mode=mode))  # type: ignore[arg-type]
        with self.batch():
            self._flush_applied()
            self._publish_state(stamp_ns)

    def _lockstep_next(self) -> None:
        """(Dispatch lock held) the trial is done, or step k's messages go out and its command
        is awaited."""
        if self._k >= self.n_steps:
            self._flush_applied()
            self.set_state("done")
            return
        stamp_ns = self.epoch_ns + self.twin.t_ns
        self._await = stamp_ns
        self._sent_wall = now_ns()
        self._deadline = time.monotonic_ns() + self.lockstep_ns
        self._publish_step(stamp_ns, "lockstep")

    def _lockstep_watch(self) -> None:
        """(Node thread) handle queued messages; fault when the awaited command is late."""
        left = self._deadline - time.monotonic_ns()
        if left > 0:
            self.spin_once(min(left / 1e9, 0.2))
            return
        with self._dispatch:
            if self._await is None or self.state != "running" \
                    or time.monotonic_ns() < self._deadline:
                return
            self._await = None
            self.deadline_misses += 1
            self.fault(f"lockstep: no cmd/wheels stamped for step {self._k} (t = "
                       f"{self.twin.t_ns / 1e9:.6g} s) within {self.lockstep_ns / 1e9:g} s "
                       f"(timeouts.lockstep_s){self._dropped_note()}")

    def _realtime_step(self) -> None:
        stamp_ns = self.epoch_ns + self.twin.t_ns  # scheduled wall time of step k
        while True:
            left = stamp_ns - now_ns()
            if left <= 0 or self.state != "running" or self.stopping:
                break
            self.spin_once(left / 1e9)
        with self._dispatch:  # on_command runs in the Zenoh thread
            if self.state == "running" and not self.stopping and self.twin is not None:
                self._realtime_publish_apply(stamp_ns)

    def _realtime_publish_apply(self, stamp_ns: int) -> None:
        k = self._k
        now = now_ns()
        if now - stamp_ns > self.period_ns:
            self.deadline_misses += 1  # overrun: this step started more than a period late
        self._publish_step(stamp_ns, "realtime")
        cmd = self._cmd
        if k > 0 and (cmd is None or time_to_ns(cmd[0].timestamp) < stamp_ns - self.period_ns):
            self.deadline_misses += 1  # the command of step k-1 has not arrived
        since = now - (cmd[1] if cmd is not None else self._start_wall)
        if since > self.deadman_ns:
            self._apply(stamp_ns, _ZERO4, -1, -1, deadman=True,
                        since_ns=since if cmd is not None else -1)
            self._flush_applied()
            what = (f"last command (seq {cmd[0].seq}) arrived {since / 1e6:.1f} ms ago"
                    if cmd is not None else f"no command in the first {since / 1e6:.1f} ms")
            what += self._dropped_note()
            self.fault(f"deadman: {what} (timeouts.deadman_s = {self.deadman_ns / 1e9:g} s); "
                       f"motors zeroed at t = {(stamp_ns - self.epoch_ns) / 1e9:.6g} s")
            return
        if cmd is None:
            self._apply(stamp_ns, _ZERO4, -1, -1, since_ns=-1)
        else:
            msg, arrival = cmd
            self._apply(stamp_ns, msg.u, msg.seq, arrival - time_to_ns(msg.timestamp),
                        since_ns=since)
