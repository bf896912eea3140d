"""A node that runs trials on the manager's ``trial/control`` commands.

Protocol (manager -> nodes on ``trial/control``, nodes -> manager on ``status/<node>``)::

    prepare(trial, digest, epoch)  node: idle -> preparing -> ready
                                   (builds the trial; checks the digest of its own copy of the
                                   config; waits until its PEERS' liveliness tokens are seen)
    start(trial, epoch)            twin: ready -> running (begins stepping);
                                   others: ready -> running on start or on their first input
    (twin)                         running -> done when the last step is applied
    stop(trial)                    any -> idle, with a final status (its msgs_out counts are
                                   what the recorder must have seen)

Any node may go to ``faulted`` with a reason (the manager then ends the trial). A node serves
any trial of its config (or only ``--trial NAME``), one at a time.
"""

from __future__ import annotations

from typing import Any, ClassVar

import zenoh

from ..experiment.spec import TrialSpec
from ..msgs import keys
from ..msgs.types import TrialControl
from .runtime import LOG_ERROR, LOG_INFO, Node
from .trials import timeout, trial_digest


class TrialNode(Node):
    """Base of the twin, estimator and controller nodes."""

    SUBSCRIBES: ClassVar[dict[str, str]] = {keys.TRIAL_CONTROL: "on_trial_control"}
    #: nodes that must be alive before this one reports ready
    PEERS: ClassVar[tuple[str, ...]] = ()

    def __init__(self, session: zenoh.Session, trials: dict[str, TrialSpec], robot: str,
                 *, source: str = "", **kw: Any) -> None:
        self.trials = trials
        self.source = source
        self.spec: TrialSpec | None = None
        self.epoch_ns = 0
        self._digests = {name: trial_digest(t) for name, t in trials.items()}
        #: a plant node's (twin, sensor models) of the last prepared trial: what its injected
        #: faults did goes into the status counters, also after the trial (the report)
        self.fault_source: tuple[Any, Any] | None = None
        super().__init__(session, robot, **kw)

    def status_counters(self) -> dict[str, int]:
        """What the injected faults of the last trial did (``fault.*``; {} without)."""
        if self.fault_source is None:
            return {}
        from ..plant.faults import fault_counters
        return fault_counters(*self.fault_source)

    @property
    def active(self) -> bool:
        """Ready or running: inputs are processed."""
        return self.state in ("ready", "running")

    # ----------------------------------------------------------------------------- commands
    def on_trial_control(self, msg: TrialControl, arrival_ns: int) -> None:
        if msg.command == "prepare":
            self._prepare(msg)
        elif msg.command == "start":
            if msg.trial != self.trial or self.state != "ready":
                if msg.trial == self.trial and self.state == "running":
                    return
                self.fault(f"start for trial {msg.trial!r} while {self.state} "
                           f"(trial {self.trial!r}); expected prepare first")
                return
            if msg.epoch_ns:
                self.epoch_ns = msg.epoch_ns
            self.state = "running"
            self.start_trial()
            self.publish_status()
        elif msg.command == "stop":
            if msg.trial != self.trial:
                return
            if self.spec is not None:
                self.stop_trial(msg.reason)
            self.spec = None
            self.set_state("idle", self.reason if self.state == "faulted" else "")

    def _prepare(self, msg: TrialControl) -> None:
        if self.state != "idle" and msg.trial == self.trial:
            return  # a repeat (the manager repeats 'prepare' until all nodes are ready)
        self.trial = msg.trial
        self.step = -1
        trial = self.trials.get(msg.trial)
        if trial is None:
            self.fault(f"trial {msg.trial!r} is not one this node serves ("
                       f"{', '.join(sorted(self.trials)) or 'none'}; config {self.source!r})")
            return
        if msg.digest and msg.digest != self._digests[msg.trial]:
            self.fault(f"trial {msg.trial!r}: this node's config ({self.source!r}) differs from "
                       f"the manager's (digest {self._digests[msg.trial][:12]} vs "
                       f"{msg.digest[:12]}); start every node with the same YAML")
            return
        self.set_state("preparing")
        self.spec = trial
        self.epoch_ns = msg.epoch_ns
        try:
            self.prepare_trial(trial)
        except Exception as exc:  # bad parameters etc.: report, keep running
            self.spec = None
            self.fault(f"cannot prepare trial {trial.name!r}: {type(exc).__name__}: {exc}")
            return
        missing = self.wait_alive(self.PEERS, timeout(trial, "startup_s"))
        if missing:
            self.fault(f"peer node(s) not alive after {timeout(trial, 'startup_s'):g} s: "
                       f"{', '.join(missing)}")
            return
        self.set_state("ready")

    def fault(self, reason: str) -> None:
        """Go to ``faulted`` with ``reason`` (logged as an error and in the status)."""
        if self.state == "faulted":
            return
        self.log(LOG_ERROR, f"trial {self.trial!r} faulted: {reason}", _depth=2)
        self.set_state("faulted", reason)

    def begin_if_ready(self) -> None:
        """An input arrived before ``start`` reached this node: it is running."""
        if self.state == "ready":
            self.state = "running"
            self.publish_status()

    def note(self, text: str) -> None:
        self.log(LOG_INFO, text, _depth=2)

    # ------------------------------------------------------------------------ subclass hooks
    def prepare_trial(self, trial: TrialSpec) -> None:
        """Build what the trial needs (raise on bad configuration)."""

    def start_trial(self) -> None:
        """``start`` arrived (``self.epoch_ns`` is known)."""

    def stop_trial(self, reason: str) -> None:
        """``stop`` arrived: release the trial."""
