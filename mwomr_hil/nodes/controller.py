"""The controller node: state in (``state/estimate``, or ``truth/pose`` with ``feedback:
truth``), command out (``cmd/wheels``), plus the reference it tracked (``ref/pose``) and its
internals (``diag/controller``).

Each input at stamp ``t_k`` gives one controller step at ``t = (stamp - epoch) / 1e9`` with the
reference ``trajectory.sample(t)`` -- the same scalar calls, on the same floats, as the
in-process runner -- and the command carries the input's stamp (the twin in lockstep waits for
exactly that stamp). A controller that raises or returns a
non-finite or wrongly shaped ``u``, ``s`` or ``k_hat`` ends the trial as faulted with the
reason (and publishes nothing for that step), like the in-process runner.

Speed: the inputs are handled in the Zenoh callback (``DIRECT``); the command goes out first,
the reference and diagnostics after it, back to back (``Node.batch``). Only the feedback the
trials use is subscribed to. In real time, an input that arrives queued behind another (less
than half a period after it) and more than ``STALE_PERIODS`` control periods later than the
fastest input of the trial is skipped (a deadline miss): after a hiccup of the machine the
backlog drains at once instead of every later command being late too, while a lasting change
of the latency (or a clock offset between hosts) never stops the commands.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

import numpy as np
import zenoh

from ..control.base import ControlOutput, Controller
from ..experiment.runner import _bad
from ..experiment.spec import TrialSpec
from ..msgs import keys
from ..msgs.codec import ns_to_time, time_to_ns
from ..msgs.types import ControllerDiag, PoseEstimate, ReferencePose, TruePose, WheelCommand
from ..trajectory.base import RefSample
from .convert import WORLD, pose3, xytheta
from .trial_node import TrialNode


_F64 = np.dtype(np.float64)


def _floats(v: Any) -> list[float]:
    """A controller output field as a list of floats (``tolist`` alone for a float64
    array, what the controllers return)."""
    if type(v) is np.ndarray and v.dtype == _F64:
        return v.tolist()  # type: ignore[no-any-return]
    return np.asarray(v, dtype=float).tolist()  # type: ignore[no-any-return]


class ControllerNode(TrialNode):
    """Trajectory + controller (``mwomr_hil.control.make_controller``)."""

    NAME = "controller"
    SUBSCRIBES: ClassVar[dict[str, str]] = {**TrialNode.SUBSCRIBES,
                                            keys.ESTIMATE: "on_estimate", keys.TRUTH: "on_truth"}
    PUBLISHES = (keys.CMD, keys.REF, keys.DIAG)
    PEERS = ("twin", "estimator")
    #: the hot path, handled in the Zenoh callback (runtime.Node.DIRECT)
    DIRECT = frozenset({keys.ESTIMATE, keys.TRUTH})
    #: real time: a queued input this many control periods later than the fastest is skipped
    STALE_PERIODS = 2

    def __init__(self, session: zenoh.Session, trials: dict[str, TrialSpec], robot: str,
                 **kw: Any) -> None:
        # subscribe only to the feedback the trials use: with feedback: estimate, Zenoh would
        # deliver truth/pose (the twin's biggest message) every step for nothing
        used = {t.feedback for t in trials.values()}
        if used:
            self.SUBSCRIBES = {k: v for k, v in type(self).SUBSCRIBES.items()
                               if (k != keys.TRUTH or "truth" in used)
                               and (k != keys.ESTIMATE or used - {"truth"})}
        super().__init__(session, trials, robot, **kw)
        self.controller: Controller | None = None
        self._last_arrival = 0
        self._realtime = False
        self._min_lag: int | None = None  # [ns] smallest arrival - stamp of the trial
        #: real time: inputs of the last trial skipped as stale (also in deadline_misses)
        self.stale_skipped = 0

    def status_counters(self) -> dict[str, int]:
        """The trial node's, and ``stale_skipped``: the last trial's inputs skipped as more
        than STALE_PERIODS late (real time; each is a step without a command)."""
        return {**super().status_counters(), "stale_skipped": self.stale_skipped}

    def prepare_trial(self, trial: TrialSpec) -> None:
        from ..control import make_controller
        if trial.feedback not in ("estimate", "truth"):
            raise ValueError(f"feedback = {trial.feedback!r}: choose 'estimate' or 'truth'")
        self.period_ns = trial.control_period_ns
        self.controller = make_controller(trial.controller, trial.controller_robot,
                                          control_period_s=self.period_ns / 1e9)
        self.controller.reset()
        self.feedback = trial.feedback
        self.reference = trial.trajectory.sample
        self._last_arrival = 0
        self._realtime = trial.mode == "realtime"
        self._min_lag = None
        self.stale_skipped = 0

    def stop_trial(self, reason: str) -> None:
        self.controller = None

    # ------------------------------------------------------------------------------ inputs
    def on_estimate(self, msg: PoseEstimate, arrival_ns: int) -> None:
        if self.feedback_is("estimate"):
            self._control(msg, arrival_ns)

    def on_truth(self, msg: TruePose, arrival_ns: int) -> None:
        if self.feedback_is("truth"):
            self._control(msg, arrival_ns)

    def feedback_is(self, which: str) -> bool:
        return self.active and self.controller is not None and self.feedback == which

    # ------------------------------------------------------------------------------- step
    def _control(self, msg: PoseEstimate | TruePose, arrival_ns: int) -> None:
        if not self.epoch_ns:  # real time, before 'start' reached us: no trial time yet
            self.warn_once("no-epoch", "input before the trial's start (epoch) arrived: ignored")
            return
        self.begin_if_ready()
        stamp_ns = time_to_ns(msg.timestamp)
        rel = stamp_ns - self.epoch_ns
        if self._realtime:
            gap = arrival_ns - self._last_arrival if self._last_arrival else self.period_ns
            if gap > 1.5 * self.period_ns:
                self.deadline_misses += 1  # the input came later than 1.5 periods after the last
            self._last_arrival = arrival_ns
            # lag relative to the fastest input of the trial, so that a constant clock offset
            # between hosts does not count
            lag = arrival_ns - stamp_ns
            if self._min_lag is None or lag < self._min_lag:
                self._min_lag = lag
            if gap < self.period_ns // 2 \
                    and lag - self._min_lag > self.STALE_PERIODS * self.period_ns:
                self.deadline_misses += 1
                self.stale_skipped += 1
                self.warn_once("stale", f"real time: skipping queued inputs more than "
                                        f"{self.STALE_PERIODS} control periods late (counted "
                                        "in deadline_misses)")
                return
        t = rel / 1e9
        ref = self.reference(t)
        pose = np.array(xytheta(msg))
        vel = np.array(msg.velocity)
        c0 = time.perf_counter_ns()
        try:
            out = self.controller.step(t, pose, vel, ref)  # type: ignore[union-attr]
        except Exception as exc:
            self.fault(f"controller raised at t = {t:.6g} s: {type(exc).__name__}: {exc}")
            return
        compute = time.perf_counter_ns() - c0
        reason = _bad("u", out.u, 4) or _bad("s", out.s, 3) or _bad("k_hat", out.k_hat, 3)
        if reason:
            self.fault(f"controller returned bad output at t = {t:.6g} s: {reason}")
            return
        stamp = ns_to_time(stamp_ns)
        self.out[keys.CMD].put(WheelCommand(timestamp=stamp, seq=0, u=_floats(out.u)))
        with self.batch():  # nobody waits for these: back to back, after the command
            self._publish_diag(stamp, ref, out, compute)
        self.step = rel // self.period_ns

    def _publish_diag(self, stamp: Any, ref: RefSample, out: ControlOutput, compute: int) -> None:
        x, y, th = _floats(ref.p)
        self.out[keys.REF].put(ReferencePose(
            timestamp=stamp, frame_id=WORLD, pose=pose3(x, y, th), seq=0, theta=th,
            velocity=_floats(ref.v), acceleration=_floats(ref.a)))
        self.out[keys.DIAG].put(ControllerDiag(
            timestamp=stamp, seq=0, controller=self.controller.name,  # type: ignore[union-attr]
            s=_floats(out.s), k_hat=_floats(out.k_hat),
            phase=[int(p) for p in np.asarray(out.phase).tolist()],
            u_eq=_floats(out.u_eq), u_bf=_floats(out.u_bf), e=_floats(out.e),
            edot=_floats(out.edot),
            saturated=[bool(b) for b in np.asarray(out.saturated).tolist()],
            feedback=self.feedback, events=list(out.events), compute_ns=compute))
