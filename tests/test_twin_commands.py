"""The twin node's command intake (mwomr_hil/nodes/twin.py, architecture.md section 3): a
command answers a step the twin published, so one stamped later than the twin's latest step
(or older than the awaited step / the held command) is dropped, counted in ``status/twin``
(``cmd_future_stamp``, ``cmd_stale``) and logged once per trial, and never displaces the held
command. A real twin node process on a real Zenoh session, driven by this test in the place
of the manager, the estimator and the controller: ``prepare``/``start`` on ``trial/control``
and one command per ``clock``."""

from __future__ import annotations

import contextlib
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import zenoh

from mwomr_hil.msgs import keys
from mwomr_hil.msgs.codec import decode, encode, ns_to_time, time_to_ns
from mwomr_hil.msgs.types import (AppliedCommand, Clock, Log, NodeStatus, TrialControl,
                                  WheelCommand)
from mwomr_hil.nodes.trials import load_trials, trial_digest

from nodes_support import Procs, Watcher, endpoint, isolated, log_of, robot_id, wait_until, \
    write_experiment

U = [0.2, -0.2, 0.2, -0.2]  # [V] the regular commands (well inside u_max = 7 V)
#: the reviewer's reproduction: an otherwise valid command stamped 1e10 s after the epoch of
#: the Unix clock (year 2286), at step 100
FUTURE_U = [0.5, 0.5, 0.5, 0.5]


def future_payload(seq: int) -> bytes:
    return (b'{"timestamp":{"sec":10000000000,"nsec":0},"seq":%d,"u":[0.5,0.5,0.5,0.5]}'
            % seq)


class Driver(Watcher):
    """The test's session: the twin's peers (liveliness tokens of the estimator and the
    controller), the manager's ``trial/control``, and a controller stand-in that answers every
    ``clock`` with what ``answer(step, stamp_ns)`` returns (payloads for ``cmd/wheels``).
    Collects ``status/twin``, ``log`` and ``cmd/applied``."""

    def __init__(self, session: zenoh.Session, robot: str,
                 answer: Callable[[int, int], list[bytes]]) -> None:
        super().__init__(session, robot)  # status (only the twin runs), log, liveliness
        self.session = session
        self.answer = answer
        self.applied: list[AppliedCommand] = []
        self._seq = 0
        self._cmd = session.declare_publisher(self.k.key(keys.CMD))
        self._ctl = session.declare_publisher(self.k.key(keys.TRIAL_CONTROL))
        self._tokens = [session.liveliness().declare_token(self.k.key(keys.alive(n)))
                        for n in ("estimator", "controller")]
        self._subs += [
            session.declare_subscriber(self.k.key(keys.APPLIED), self._on_applied),
            session.declare_subscriber(self.k.key(keys.CLOCK), self._on_clock),
        ]

    def _on_applied(self, s: zenoh.Sample) -> None:
        with self._lock:
            self.applied.append(decode(AppliedCommand, s.payload.to_bytes()))

    def _on_clock(self, s: zenoh.Sample) -> None:
        c = decode(Clock, s.payload.to_bytes())
        for payload in self.answer(c.step, time_to_ns(c.timestamp)):
            self._cmd.put(payload)

    def put_command(self, payload: bytes) -> None:
        self._cmd.put(payload)

    def control(self, command: str, trial: str, epoch_ns: int, digest: str = "") -> None:
        self._ctl.put(encode(TrialControl(timestamp=ns_to_time(time.time_ns()), seq=self._seq,
                                          command=command, trial=trial,  # type: ignore[arg-type]
                                          epoch_ns=epoch_ns, digest=digest)))
        self._seq += 1

    def run_trial(self, trial: object, epoch_ns: int, timeout_s: float,
                  running: Callable[[], None] = lambda: None) -> NodeStatus:
        """prepare (repeated until ready, as the manager does), start (repeated until running:
        the twin takes a repeat for what it is), ``running()``, then wait for done or
        faulted, and stop. Returns the status that ended the trial."""
        name, digest = trial.name, trial_digest(trial)  # type: ignore[attr-defined]

        def repeat_until(cmd: str, states: tuple[str, ...], what: str) -> None:
            def sent_or_in() -> bool:
                if self.state() in states:
                    return True
                self.control(cmd, name, epoch_ns, digest)
                return False
            wait_until(sent_or_in, 30, what, step_s=0.3)

        repeat_until("prepare", ("ready", "faulted"), "the twin ready")
        assert self.state() == "ready", self.last()
        repeat_until("start", ("running", "done", "faulted"), "the twin running")
        running()
        wait_until(lambda: self.state() in ("done", "faulted"), timeout_s, "the trial's end")
        end = self.last()
        assert end is not None
        self.control("stop", name, 0)
        wait_until(lambda: self.state() == "idle", 20, "the twin idle after stop")
        return end

    def close(self) -> None:
        for x in (*self._subs, *self._tokens, self._cmd, self._ctl):
            x.undeclare()


@contextlib.contextmanager
def driving(ep: str, robot: str, answer: Callable[[int, int], list[bytes]],
            p: subprocess.Popen[bytes]) -> Iterator[Driver]:
    """A :class:`Driver` on a session listening on ``ep``, once the twin process ``p`` is
    alive (its token seen, or it exited); closed at the end, even on failure."""
    with isolated(listen=ep).open() as s:
        d = Driver(s, robot, answer)
        try:
            wait_until(lambda: "twin" in d.alive or p.poll() is not None, 30, "the twin's token")
            yield d
        finally:
            d.close()


def command(stamp_ns: int, seq: int) -> bytes:
    return encode(WheelCommand(timestamp=ns_to_time(stamp_ns), seq=seq, u=list(U)))


#: [s] timeouts.deadman_s of these tests: 5x the default 0.1 s (the reviewer's), so that a
#: scheduling stall of this 2-core machine cannot trip it (one test run out of several
#: faulted at 0.1 s); the reproduction still fails on the old code with it (the future
#: command is held from step 100 on: the deadman trips at step ~150 of 200)
DEADMAN_S = 0.5


def start_twin(procs: Procs, tmp_path: Path, mode: str, duration: float,
               lockstep_s: float = 2.0) -> tuple[object, str, object, str]:
    """A twin node process connected to a fresh endpoint: (trial, robot, its process, the
    endpoint the test's session listens on)."""
    robot = robot_id()
    cfg = write_experiment(tmp_path / "exp.yaml", robot=robot, mode=mode, duration=duration,
                           deadman_s=DEADMAN_S, lockstep_s=lockstep_s)
    _, trials, _ = load_trials(cfg)
    ep = endpoint()
    p = procs.start_node("twin", cfg, isolated(connect=(ep,)))
    return next(iter(trials.values())), robot, p, ep


def warnings_about(d: Driver, counter: str) -> list[Log]:
    with d._lock:
        return [m for m in d.logs if counter in m.message and m.level == 3]


# --------------------------------------------------------------------------------- real time
def test_realtime_future_stamped_command_is_dropped_counted_and_keeps_the_held_one(
        tmp_path: Path, procs: Procs) -> None:
    """The reviewer's reproduction (defect 3). Before the fix: cmd_seq stayed 100 from step
    101 on, 0.5 V was held until the deadman (the reviewer's 0.1 s) and the trial faulted
    'deadman: last command (seq 100) arrived 109.2 ms ago' although a command came every
    10 ms."""
    trial, robot, p, ep = start_twin(procs, tmp_path, "realtime", 2.0)
    n = trial.n_steps  # type: ignore[attr-defined]
    period = trial.control_period_ns  # type: ignore[attr-defined]
    assert n == 200 and period == 10_000_000  # 2 s at 100 Hz

    def answer(step: int, stamp: int) -> list[bytes]:
        # instead of the step's command; the second (not logged: once per trial) after the
        # deadman would have tripped on the first before the fix (step 150)
        if step in (100, 170):
            return [future_payload(step)]
        if step == 120:  # then one stamped 5 periods earlier: older than the held one
            return [command(stamp, step), command(stamp - 5 * period, 1200)]
        return [command(stamp, step)]

    with driving(ep, robot, answer, p) as d:
        end = d.run_trial(trial, time.time_ns() + 500_000_000, 30)
    assert end.state == "done", (end, log_of(p))
    final = d.last()
    assert final is not None
    # at steps 100 and 170; the one stale at step 120 (the regular ones are in order)
    assert final.counters["cmd_future_stamp"] == 2, final.counters
    assert final.counters["cmd_stale"] == 1, final.counters
    assert final.msgs_in[keys.CMD] == n + 1  # every command was received (and handled)
    applied = sorted(d.applied, key=lambda a: a.seq)
    assert [a.seq for a in applied] == list(range(n))  # every step applied, none zeroed
    assert not any(a.deadman for a in applied)
    # the dropped ones were never applied nor held; the held (older) command stayed
    assert not any(a.cmd_seq in (100, 170, 1200) or a.u == FUTURE_U for a in applied)
    # after step 100 the commands of later steps were taken again (before the fix,
    # cmd_seq stayed 100): the held seq never goes back, and the last step carries a
    # command of the steps just before (within the deadman's 50 periods, as it never
    # tripped)
    seqs = [a.cmd_seq for a in applied]
    assert seqs == sorted(seqs)
    assert seqs[-1] >= n - 1 - round(DEADMAN_S * 1e9 / period), seqs[-20:]
    assert any(101 <= c < 170 for c in seqs) and any(c > 170 for c in seqs)
    warned = warnings_about(d, "cmd_future_stamp")
    assert len(warned) == 1, [m.message for m in warned]  # once per trial
    assert "seq 100 stamped 10000000000000000000 ns" in warned[0].message
    stale = warnings_about(d, "cmd_stale")
    assert len(stale) == 1 and "seq 1200" in stale[0].message
    assert "0.05 s older than the held command" in stale[0].message  # 5 periods
    assert procs.stop(p) == 0, log_of(p)


def test_realtime_command_before_the_first_step_is_dropped(tmp_path: Path,
                                                           procs: Procs) -> None:
    """Real time, started 2 s before its epoch: the twin runs but has published no step, so
    a command stamped even with step 0's own time answers nothing yet. Before the fix it was
    held from its arrival on and the deadman tripped at step 0 ('last command (seq 9999)
    arrived 1400 ms ago')."""
    trial, robot, p, ep = start_twin(procs, tmp_path, "realtime", 0.5)
    n = trial.n_steps  # type: ignore[attr-defined]
    with isolated(listen=ep).open() as s:
        d = Driver(s, robot, lambda step, stamp: [command(stamp, step)])
        try:
            wait_until(lambda: "twin" in d.alive or p.poll() is not None, 30, "the twin's token")
            epoch = time.time_ns() + 2_000_000_000

            def early() -> None:
                assert time.time_ns() < epoch - 500_000_000, "start took too long to test it"
                d.put_command(command(epoch, 9999))

            end = d.run_trial(trial, epoch, 30, running=early)
        finally:
            d.close()
        assert end.state == "done", (end, log_of(p))
        final = d.last()
        assert final is not None and final.counters["cmd_future_stamp"] == 1, final
        applied = sorted(d.applied, key=lambda a: a.seq)
        assert [a.seq for a in applied] == list(range(n))
        assert applied[0].cmd_seq == -1  # nothing held at step 0: the early one was dropped
        assert 9999 not in {a.cmd_seq for a in applied}
        warned = warnings_about(d, "cmd_future_stamp")
        assert len(warned) == 1 and "before the trial's first step" in warned[0].message
        assert procs.stop(p) == 0, log_of(p)


# ---------------------------------------------------------------------------------- lockstep
def test_lockstep_command_for_another_step_is_dropped_and_counted(tmp_path: Path,
                                                                  procs: Procs) -> None:
    """Lockstep: the twin waits for the command stamped with the awaited step. At step 50 a
    command stamped one period later (the next step, not published yet) and one stamped one
    period earlier (the step before, already applied) come first: both dropped and counted
    (before: ignored without a trace), then the step's own command ends the step. Each is
    logged once per trial: once more when the trial runs again."""
    trial, robot, p, ep = start_twin(procs, tmp_path, "lockstep", 1.0)
    n = trial.n_steps  # type: ignore[attr-defined]
    period = trial.control_period_ns  # type: ignore[attr-defined]

    def answer(step: int, stamp: int) -> list[bytes]:
        if step == 50:
            return [command(stamp + period, 5001), command(stamp - period, 5002),
                    command(stamp, step)]
        return [command(stamp, step)]

    with driving(ep, robot, answer, p) as d:
        for run in (1, 2):  # the same trial twice: the counts go on, the log again once
            with d._lock:
                d.applied.clear()
            end = d.run_trial(trial, time.time_ns(), 60)
            assert end.state == "done", (end, log_of(p))
            final = d.last()
            assert final is not None
            assert final.counters["cmd_future_stamp"] == run, final.counters
            assert final.counters["cmd_stale"] == run, final.counters
            applied = sorted(d.applied, key=lambda a: a.seq)
            # step k applied the command of step k, exactly (lockstep): the others never
            assert [a.cmd_seq for a in applied] == list(range(n))
            assert len(warnings_about(d, "cmd_future_stamp")) == run
            assert len(warnings_about(d, "cmd_stale")) == run
    assert procs.stop(p) == 0, log_of(p)


def test_realtime_deadman_names_the_commands_it_dropped(tmp_path: Path, procs: Procs) -> None:
    """Every command future-stamped from step 30 on (a controller stamping with a clock of
    its own, say): none can be taken, so the deadman trips, and its reason says that
    commands did arrive but were dropped, and why (not only 'last command ... ago')."""
    trial, robot, p, ep = start_twin(procs, tmp_path, "realtime", 1.0)  # 100 steps
    period = trial.control_period_ns  # type: ignore[attr-defined]

    def answer(step: int, stamp: int) -> list[bytes]:
        return [command(stamp + (period if step >= 30 else 0), step)]

    with driving(ep, robot, answer, p) as d:
        end = d.run_trial(trial, time.time_ns() + 500_000_000, 30)
    assert end.state == "faulted", (end, log_of(p))
    assert "deadman: last command (seq 29) arrived" in end.reason, end.reason
    m = end.reason.split("; ")[1]
    assert "stamped after the latest step published" in m, end.reason
    dropped = int(m.split(" dropped since the last command taken: ")[0])
    assert f"{dropped} stamped after" in m and "0 older than the held command" in m, \
        end.reason
    # one answer per step published: steps 30 up to the step that tripped, whose own
    # answer comes after the fault (the step holds the dispatch lock), so at most
    # trip - 30 were dropped
    trip = round(float(end.reason.rsplit("motors zeroed at t = ", 1)[1].split(" s")[0])
                 * 1e9 / period)
    assert 1 <= dropped <= trip - 30, end.reason
    final = d.last()
    assert final is not None and final.counters["cmd_future_stamp"] == dropped, final
    assert procs.stop(p) == 0, log_of(p)


def test_lockstep_timeout_names_the_commands_it_dropped(tmp_path: Path, procs: Procs) -> None:
    """Lockstep, step 20's only command stamped one period late (the next step's stamp): the
    twin keeps waiting for step 20's and faults after timeouts.lockstep_s, naming the command
    it dropped."""
    trial, robot, p, ep = start_twin(procs, tmp_path, "lockstep", 1.0, lockstep_s=1.0)
    period = trial.control_period_ns  # type: ignore[attr-defined]

    def answer(step: int, stamp: int) -> list[bytes]:
        return [command(stamp + (period if step == 20 else 0), step)]

    with driving(ep, robot, answer, p) as d:
        end = d.run_trial(trial, time.time_ns(), 30)
    assert end.state == "faulted", (end, log_of(p))
    assert end.reason.startswith("lockstep: no cmd/wheels stamped for step 20 "), end.reason
    assert end.reason.endswith(
        "(timeouts.lockstep_s); 1 dropped since the last command taken: 1 stamped after "
        "the latest step published (cmd_future_stamp), 0 older than the awaited step "
        "(cmd_stale)"), end.reason
    applied = sorted(d.applied, key=lambda a: a.seq)
    assert [a.cmd_seq for a in applied] == list(range(20))  # steps 0-19, then it waited
    assert procs.stop(p) == 0, log_of(p)
