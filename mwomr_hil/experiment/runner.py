"""In-process closed loop: twin + controller in one Python process, no Zenoh (fast sweeps).

One trial (:func:`run_trial_inprocess`), per control step k (sample k of ``TrialResult``)::

    t_k = k Ts                                  (integer ns)
    pose, vel = feedback.measure(twin, t_k)     (what the controller sees: truth or estimate)
    ref = trajectory.sample(t_k)
    out = controller.step(t_k, pose, vel, ref)
    twin.step(out.u, Ts)                        (actuator limit + zero-order hold + RK4)

A controller that raises, or returns a wrongly shaped or non-finite u, s or k_hat, ends its
trial as *faulted* with the reason; the samples before the fault are kept. An experiment's
trials run in parallel across cores (:func:`run_experiment_inprocess`), results in trial order.
The same trial run twice gives identical floats.
"""

from __future__ import annotations

import math
import os
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from typing import Any, Protocol

import numpy as np

from ..control.base import Controller
from ..estimation.pluggable import warm_kernels_for
from ..model.params import RobotParams
from ..plant.disturbance import Disturbance
from ..plant.twin import TrueParams, Twin
from ..trajectory.base import RefSample
from .result import TrialResult
from .spec import ControllerSpec, ExperimentSpec, TrialSpec

#: ``factory(spec, robot, control_period_s=Ts) -> Controller``; default
#: :func:`mwomr_hil.control.make_controller`. Must be a module-level function to run in a
#: process pool.
ControllerFactory = Callable[..., Controller]

#: keep at most this many distinct controller event messages in ``TrialResult.events``
_MAX_EVENT_KINDS = 50


# ----------------------------------------------------------------------------- feedback hook
class Feedback(Protocol):
    """What the controller sees: maps the twin's state to (pose, velocity) at t_ns.

    The estimation work plugs in here (sensor models + EKF); ``name`` goes into the report.
    """

    name: str

    def reset(self, twin: Twin) -> None: ...

    def measure(self, twin: Twin, t_ns: int) -> tuple[np.ndarray, np.ndarray]: ...


class TruthFeedback:
    """The controller gets the true pose and the true global velocity (Eq. 7)."""

    def __init__(self, name: str = "truth") -> None:
        self.name = name

    def reset(self, twin: Twin) -> None:
        pass

    def measure(self, twin: Twin, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        return np.array(twin.pose_tuple()), np.array(twin.velocity_tuple())


def make_feedback(trial: TrialSpec) -> Feedback:
    """The feedback path for ``trial.feedback``.

    ``"truth"``: true state. ``"estimate"``: the twin's sensors through the estimator, the
    same classes the twin and estimator nodes run (:class:`mwomr_hil.nodes.placeholder.
    EstimatorFeedback`: the sensor models or ideal sensors, and the trial's estimator, by
    default the EKF), so that the lockstep run over Zenoh gives the same floats.
    """
    if trial.feedback == "truth":
        return TruthFeedback()
    if trial.feedback == "estimate":
        from ..nodes.placeholder import EstimatorFeedback
        return EstimatorFeedback(trial)
    raise ValueError(f"trial {trial.name!r}: feedback = {trial.feedback!r}; choose 'estimate' "
                     f"or 'truth'")


# ----------------------------------------------------------------------------- one trial
def _default_factory(spec: ControllerSpec, robot: RobotParams,
                     control_period_s: float = 0.01) -> Controller:
    from ..control import make_controller
    return make_controller(spec, robot, control_period_s=control_period_s)


def build_twin(trial: TrialSpec) -> Twin:
    """The twin for a trial: true parameters, disturbances and the motor / command-link faults
    from ``trial.plant``, starting at ``trajectory.start_pose()`` with ``plant.initial_omega``."""
    plant = trial.plant
    if plant.type != "twin":
        raise ValueError(f"trial {trial.name!r}: plant.type = {plant.type!r}; the in-process "
                         f"runner needs plant.type = 'twin'")
    from ..plant.faults import parse_faults
    return Twin(trial.robot, TrueParams.from_spec(trial.robot, plant),
                Disturbance.from_spec(plant), physics_rate_hz=trial.physics_rate_hz,
                u_max=plant.u_max, pose0=trial.trajectory.start_pose(),
                omega0=plant.initial_omega, faults=parse_faults(plant.faults))


def _empty(n: int, m: int) -> np.ndarray:
    return np.zeros((n, m))


def _bad(name: str, v: Any, n: int) -> str | None:
    """A reason if controller output field ``v`` is not ``n`` finite numbers, else None."""
    if type(v) is np.ndarray and v.shape == (n,):  # fast path: no numpy reductions
        vals = v.tolist()
    else:
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            return f"{name} = {v!r} is not numeric"
        if a.shape != (n,):
            return f"{name} has shape {a.shape}, expected ({n},)"
        vals = a.tolist()
    try:
        if all(map(math.isfinite, vals)):
            return None
    except TypeError:
        return f"{name} = {vals!r} is not numeric"
    return f"{name} = {vals} is not finite"


def run_trial_inprocess(trial: TrialSpec, *, controller_factory: ControllerFactory | None = None,
                        feedback: Feedback | None = None) -> TrialResult:
    """Run one closed-loop trial in this process and return its time series.

    Parameters
    ----------
    trial
        The trial (controller, trajectory, plant, rates, duration).
    controller_factory
        ``factory(spec, robot, control_period_s=Ts) -> Controller``; default
        :func:`mwomr_hil.control.make_controller`.
    feedback
        What the controller sees (default :func:`make_feedback`).

    Returns
    -------
    TrialResult
        ``u`` the applied (limited) voltages, ``u_cmd`` the raw controller output. A faulted
        trial has ``faulted`` set and only the samples before the fault.
    """
    wall0 = time.perf_counter()
    ts_ns = trial.control_period_ns
    if ts_ns <= 0:
        raise ValueError(f"trial {trial.name!r}: control_rate_hz = {trial.control_rate_hz!r} "
                         f"gives a control period of {ts_ns} ns")
    ts = ts_ns / 1e9  # [s]
    n = trial.n_steps
    twin = build_twin(trial)
    fb = feedback if feedback is not None else make_feedback(trial)
    fb.reset(twin)
    factory = controller_factory or _default_factory

    # The reference is sampled one step at a time, exactly as the controller node does: a
    # vectorised numpy sin may differ from the scalar one in the last bit on some CPUs (SIMD
    # kernels), and the distributed lockstep run must give the same floats as this runner.
    sample = trial.trajectory.sample

    truth_l: list[tuple[float, ...]] = []
    truth_v_l: list[tuple[float, ...]] = []
    omega_l: list[tuple[float, ...]] = []
    est_l: list[np.ndarray] = []
    ref_l: list[np.ndarray] = []
    ref_v_l: list[np.ndarray] = []
    est_v_l: list[np.ndarray] = []
    ucmd_l: list[np.ndarray] = []
    u_l: list[tuple[float, ...]] = []
    s_l: list[np.ndarray] = []
    k_l: list[np.ndarray] = []
    ph_l: list[np.ndarray] = []
    ueq_l: list[np.ndarray] = []
    ubf_l: list[np.ndarray] = []
    events: list[str] = []
    event_counts: Counter[str] = Counter()
    faulted: str | None = None
    meta: dict[str, Any] = {}

    try:
        controller = factory(trial.controller, trial.controller_robot, control_period_s=ts)
        controller.reset()
    except Exception as exc:  # a bad controller must not take the experiment down
        controller = None
        faulted = f"controller {trial.controller.name!r} could not be built: " \
                  f"{type(exc).__name__}: {exc}"
        n = 0

    for k in range(n):
        t_ns = k * ts_ns
        tk = t_ns / 1e9
        try:
            pose, vel = fb.measure(twin, t_ns)
        except Exception as exc:  # sensors/estimator: end the trial, keep what was recorded
            faulted = f"feedback ({fb.name}) raised at t = {tk:.6g} s (step {k}): " \
                      f"{type(exc).__name__}: {exc}"
            break
        ref = sample(tk)
        try:
            out = controller.step(tk, pose, vel, ref)  # type: ignore[union-attr]
        except Exception as exc:
            faulted = f"controller raised at t = {tk:.6g} s (step {k}): " \
                      f"{type(exc).__name__}: {exc}"
            break
        reason = _bad("u", out.u, 4) or _bad("s", out.s, 3) or _bad("k_hat", out.k_hat, 3)
        if reason:
            faulted = f"controller returned bad output at t = {tk:.6g} s (step {k}): {reason}"
            break
        ref_l.append(ref.p)
        ref_v_l.append(ref.v)
        truth_l.append(twin.pose_tuple())
        truth_v_l.append(twin.velocity_tuple())
        omega_l.append(twin.omega_tuple())
        est_l.append(pose)
        est_v_l.append(vel)
        u_cmd = np.asarray(out.u, dtype=float)
        ucmd_l.append(u_cmd)
        s_l.append(out.s)
        k_l.append(out.k_hat)
        ph_l.append(out.phase)
        ueq_l.append(out.u_eq)
        ubf_l.append(out.u_bf)
        if out.events:
            for ev in out.events:
                if ev not in event_counts and len(event_counts) < _MAX_EVENT_KINDS:
                    events.append(f"t = {tk:.6g} s: {ev}")
                event_counts[ev] += 1
        twin.step(u_cmd, ts_ns)
        u_l.append(twin.last_applied_u_tuple())

    m = len(truth_l)

    def arr(rows: list, width: int, dtype: Any = float) -> np.ndarray:
        return np.array(rows, dtype=dtype).reshape(m, width) if m else np.zeros((0, width),
                                                                                 dtype=dtype)

    if controller is not None:
        try:
            meta["controller"] = controller.describe()
        except Exception as exc:  # diagnostics only
            meta["controller"] = {"name": trial.controller.name, "describe_error": repr(exc)}
    else:
        meta["controller"] = {"name": trial.controller.name}
    meta.update({
        "runner": "inprocess",
        "controller_label": trial.controller.display,
        "trajectory": trial.trajectory.describe(),
        "robot": trial.robot.to_dict(),
        "plant": twin.describe(),
        "disturbance_D_bound": twin.disturbance.D_bound(trial.robot).tolist(),
        "control_rate_hz": trial.control_rate_hz,
        "control_period_ns": ts_ns,
        "physics_rate_hz": trial.physics_rate_hz,
        "duration_s": trial.duration_s,
        "feedback": fb.name,
        "theta": "continuous (not wrapped); the error e3 is wrapped to (-pi, pi]",
        "actuator": {"clipped_elements": twin.n_clipped,
                     "rejected_nonfinite_elements": twin.n_rejected},
        "event_counts": dict(event_counts),
        "wall_s": time.perf_counter() - wall0,
    })
    from ..plant.faults import fault_counters
    fc = fault_counters(twin, getattr(fb, "sensors", None))
    if fc:  # what the injected faults did (the twin node reports the same in its status)
        meta["fault_counters"] = fc
    return TrialResult(
        name=trial.name, controller=trial.controller.display, t=(np.arange(m, dtype=np.int64) * ts_ns) / 1e9,
        truth=arr(truth_l, 3), ref=arr(ref_l, 3), ref_v=arr(ref_v_l, 3), est=arr(est_l, 3),
        u_cmd=arr(ucmd_l, 4), u=arr(u_l, 4), s=arr(s_l, 3), k_hat=arr(k_l, 3),
        phase=arr(ph_l, 3, dtype=int), u_max=twin.u_max, meta=meta, faulted=faulted,
        events=events, truth_v=arr(truth_v_l, 3), est_v=arr(est_v_l, 3), omega=arr(omega_l, 4),
        u_eq=arr(ueq_l, 4), u_bf=arr(ubf_l, 4))


def faulted_result(trial: TrialSpec, reason: str) -> TrialResult:
    """An empty, faulted result (a trial that could not run at all)."""
    z3, z4 = _empty(0, 3), _empty(0, 4)
    return TrialResult(name=trial.name, controller=trial.controller.display, t=np.zeros(0),
                       truth=z3, ref=z3.copy(), ref_v=z3.copy(), est=z3.copy(), u_cmd=z4,
                       u=z4.copy(), s=z3.copy(), k_hat=z3.copy(),
                       phase=np.zeros((0, 3), dtype=int),
                       u_max=float(trial.plant.u_max or trial.robot.u_max),
                       meta={"runner": "inprocess"}, faulted=reason)


def _run_guarded(trial: TrialSpec, factory: ControllerFactory | None) -> TrialResult:
    try:
        return run_trial_inprocess(trial, controller_factory=factory)
    except Exception as exc:  # e.g. a plant spec the twin rejects
        return faulted_result(trial, f"trial could not run: {type(exc).__name__}: {exc}")


def run_experiment_inprocess(exp: ExperimentSpec, jobs: int | None = None, *,
                             controller_factory: ControllerFactory | None = None
                             ) -> list[TrialResult]:
    """Run every trial of ``exp`` in-process, in parallel across cores.

    Parameters
    ----------
    exp
        The experiment.
    jobs
        Worker processes; None: ``min(cpu count, number of trials)``; 1: serially in this
        process.
    controller_factory
        As for :func:`run_trial_inprocess` (module-level function, picklable).

    Returns
    -------
    list of TrialResult
        In trial order. A trial that fails (or whose worker dies) is a faulted result; this
        function does not raise for a trial's failure.
    """
    trials = list(exp.trials)
    if jobs is None:
        jobs = min(os.cpu_count() or 1, max(len(trials), 1))
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs = {jobs!r}: expected an integer >= 1 (or None for all cores)")
    if jobs == 1 or len(trials) <= 1:
        return [_run_guarded(t, controller_factory) for t in trials]
    results: list[TrialResult] = []
    warm_kernels_for(trials)  # once here, not in every worker (they inherit or load them)
    with ProcessPoolExecutor(max_workers=min(jobs, len(trials))) as pool:
        futures = [pool.submit(_run_guarded, t, controller_factory) for t in trials]
        for trial, fut in zip(trials, futures):
            try:
                results.append(fut.result())
            except Exception as exc:  # worker died (BrokenProcessPool), unpicklable result...
                results.append(faulted_result(
                    trial, f"worker process failed: {type(exc).__name__}: {exc}"))
    return results


__all__ = ["ControllerFactory", "Feedback", "TruthFeedback", "build_twin", "faulted_result",
           "make_feedback", "run_experiment_inprocess", "run_trial_inprocess"]
