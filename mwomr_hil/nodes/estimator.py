"""The estimator node: sensor messages in, ``state/estimate`` out.

The algorithm is a pluggable, pure :class:`~mwomr_hil.nodes.placeholder.Estimator` chosen by
``estimator: {type: NAME}`` in the trial YAML (registry
:data:`~mwomr_hil.nodes.placeholder.ESTIMATORS`: ``ekf``, ``odometry``, ``passthrough``). The
node converts each message to a sample, calls ``estimator.update(sample)`` and publishes what
it returns, stamped with its samples' stamp.

Issue 4: an estimator with ``end_of_step(t_ns)`` (the EKF, ``estimator: {type: ekf}``, and the
dead reckoning, ``{type: odometry}``) also publishes when the twin's ``clock`` message for a
step arrives (after the step's sensor messages, from the same publisher) if ``update`` did not
return the step's estimate: any sensor sample may be missing, so the samples alone cannot
tell that a step is complete. The in-process runner calls ``end_of_step`` after the step's
samples, in the same order.

Health: the estimator drops and counts what makes no sense to it (a scan with no bearing
span, 1e308 rad/s wheel speeds, an out-of-order sample: its ``health()``, e.g.
``lidar.invalid.geometry``); ``status/estimator`` carries those counters, each integer one
as ``algo.<key>`` (:data:`HEALTH_PREFIX`), beside the node's own. They count over the last
prepared trial (the algorithm is built anew, from zero, by each ``prepare``) and stay in the
status after it ends, so the trial's final status (what the recorder keeps) has them; a key
appears at its first count. Messages that do not decode are counted in ``decode_errors``.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, ClassVar

import numpy as np
import zenoh

from ..estimation.pluggable import estimator_type, warm_kernels_for
from ..experiment.spec import TrialSpec
from ..msgs import keys
from ..msgs.codec import time_to_ns
from .convert import estimate_to_message, message_to_sample
from .placeholder import Estimator, make_estimator
from .trial_node import TrialNode

#: prefix of the estimator algorithm's health counters in ``status/estimator``
HEALTH_PREFIX = "algo."


def health_counters(algo: Any) -> dict[str, int]:
    """``algo.health()``'s integer counters as status counters (``algo.<key>``); values that
    are not integers (the EKF's last scan fit, a rate) are left out; {} without ``health``."""
    health = getattr(algo, "health", None)
    if health is None:
        return {}
    return {HEALTH_PREFIX + str(k): int(v) for k, v in health().items()
            if isinstance(v, (int, np.integer)) and not isinstance(v, bool)}


#: the input keys an estimator type reads (any other type: every sensor key and the clock).
#: The node subscribes to the union over its trials, so that Zenoh does not deliver (and the
#: node does not decode) messages nobody reads: for the pass-through, 2 of 5 per step.
INPUTS: dict[str, frozenset[str]] = {
    "passthrough": frozenset({keys.ENCODERS, keys.POSE_SENSOR}),
    # dead reckoning: no lidar; the IMU only for heading: gyro (see inputs())
    "odometry": frozenset({keys.ENCODERS, keys.IMU, keys.CLOCK}),
}


def inputs(trial: TrialSpec, every: Iterable[str]) -> frozenset[str]:
    """The input keys ``trial``'s estimator reads (:data:`INPUTS`; ``every`` for a type not
    in it)."""
    est = dict(trial.estimator or {})
    kind = estimator_type(est)
    need = INPUTS.get(kind)
    if need is None:
        return frozenset(every)
    if kind == "odometry" and est.get("heading", "gyro") == "wheels":
        need = need - {keys.IMU}
    return need


class EstimatorNode(TrialNode):
    """Runs one :class:`Estimator` per trial."""

    NAME = "estimator"
    SUBSCRIBES: ClassVar[dict[str, str]] = {
        **TrialNode.SUBSCRIBES,
        keys.ENCODERS: "on_sensor", keys.IMU: "on_sensor", keys.POSE_SENSOR: "on_sensor",
        keys.LIDAR: "on_sensor", keys.CLOCK: "on_clock",
    }
    PUBLISHES = (keys.ESTIMATE,)
    PEERS = ("twin", "controller")
    #: the hot path, handled in the Zenoh callback (runtime.Node.DIRECT)
    DIRECT = frozenset({keys.ENCODERS, keys.IMU, keys.POSE_SENSOR, keys.LIDAR, keys.CLOCK})

    def __init__(self, session: zenoh.Session, trials: dict[str, TrialSpec], robot: str,
                 **kw: Any) -> None:
        every = type(self).SUBSCRIBES
        if trials:
            need: set[str] = set(TrialNode.SUBSCRIBES)
            for t in trials.values():
                need |= inputs(t, every)
            self.SUBSCRIBES = {k: v for k, v in every.items() if k in need}
        # the EKF's compiled kernels, before this node announces itself, if a trial runs
        # the EKF: a first start compiles them into numba's cache (seconds), later ones
        # load them (~0.5 s with numba's import); a trial's prepare must not wait for either
        warm_kernels_for(trials.values())
        super().__init__(session, trials, robot, **kw)
        self.algo: Estimator | None = None
        #: the last prepared trial's algorithm, kept after the trial for its health counters
        self._health_of: Any = None

    def prepare_trial(self, trial: TrialSpec) -> None:
        self._health_of = None
        self.algo = make_estimator(trial.estimator, trial.robot, trial=trial)
        self.algo.reset()
        self._health_of = self.algo

    def stop_trial(self, reason: str) -> None:
        self.algo = None

    def status_counters(self) -> dict[str, int]:
        """The node's counters and its algorithm's health (``algo.<key>``, see the module
        docstring)."""
        return {**super().status_counters(), **health_counters(self._health_of)}

    def on_sensor(self, msg: Any, arrival_ns: int) -> None:
        if not self.active or self.algo is None:
            return
        self.begin_if_ready()
        sample = message_to_sample(msg, self.epoch_ns)
        if sample is None:
            return
        est = self.algo.update(sample)
        if est is not None:
            self.out[keys.ESTIMATE].put(estimate_to_message(est, self.epoch_ns, self.algo.name))
            self.step = est.t_ns // self.spec.control_period_ns if self.spec else -1

    def on_clock(self, msg: Any, arrival_ns: int) -> None:
        """End of a step's sensor data: an ``end_of_step`` estimator publishes its estimate."""
        end = getattr(self.algo, "end_of_step", None)
        if not self.active or end is None:
            return
        self.begin_if_ready()
        t_ns = time_to_ns(msg.timestamp) - self.epoch_ns
        est = end(t_ns)
        if est is not None:
            self.out[keys.ESTIMATE].put(estimate_to_message(est, self.epoch_ns, self.algo.name))
            self.step = est.t_ns // self.spec.control_period_ns if self.spec else -1
        after = getattr(self.algo, "after_step", None)
        if after is not None:  # deferred work (the EKF's scan fits), off the step's path
            after()
