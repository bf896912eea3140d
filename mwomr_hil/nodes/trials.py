"""Trial bookkeeping shared by the nodes, the manager and the recorder (no Zenoh).

* :func:`trial_to_dict` / :func:`trial_digest`: a trial's canonical JSON and its sha256. The
  manager sends the digest with ``prepare``; a node started elsewhere with another copy of the
  YAML refuses a trial whose digest differs (both sides must run the same configuration).
* :func:`load_trials`: the trials a node serves, from ``--config`` (and ``--trial``).
* :func:`timeout`: ``trial.timeouts`` with the documented defaults.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from typing import Any

import numpy as np

from ..experiment.spec import ExperimentSpec, TrialSpec

#: defaults of ``timeouts:`` [s]
TIMEOUTS = {
    "lockstep_s": 2.0,  # lockstep: longest wait for the command of one step
    "deadman_s": 0.1,  # real time: no command for this long -> motors zeroed, trial faulted
    "startup_s": 20.0,  # nodes alive and ready
    "stall_s": 10.0,  # manager: no progress of the twin for this long -> faulted
}


def timeout(trial: TrialSpec, name: str) -> float:
    """``trial.timeouts[name]`` or its default (:data:`TIMEOUTS`) [s]."""
    v = trial.timeouts.get(name) if trial.timeouts else None
    return float(TIMEOUTS[name] if v is None else v)


def _jsonable(v: Any) -> Any:
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        d = {f.name: _jsonable(getattr(v, f.name)) for f in dataclasses.fields(v)}
        kind = getattr(v, "kind", None)
        if isinstance(kind, str):  # a trajectory: keep its type
            d["type"] = kind
        return d
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v


def trial_to_dict(trial: TrialSpec) -> dict[str, Any]:
    """The trial as a JSON-able dict (every field of :class:`TrialSpec`, recursively)."""
    return _jsonable(trial)


def trial_json(trial: TrialSpec) -> str:
    return json.dumps(trial_to_dict(trial), sort_keys=True, separators=(",", ":"),
                      default=repr)


def trial_digest(trial: TrialSpec) -> str:
    """sha256 of the trial's canonical JSON."""
    return hashlib.sha256(trial_json(trial).encode()).hexdigest()


def load_trials(config: str | os.PathLike[str], trial: str | None = None,
                robot: str | None = None) -> tuple[ExperimentSpec, dict[str, TrialSpec], str]:
    """Load ``config`` and pick the trials a node serves.

    Returns ``(experiment, {name: trial}, robot_id)``. With ``trial`` only that trial; the robot
    id is ``robot`` or the trials' common ``robot_id``.

    Raises
    ------
    ValueError
        unknown trial name, or trials on several robot ids without ``robot``.
    """
    from ..experiment.config import load_experiment
    exp = load_experiment(config)
    trials = {t.name: t for t in exp.trials}
    if trial is not None:
        if trial not in trials:
            raise ValueError(f"--trial {trial!r}: {config} has no such trial; its trials are "
                             f"{', '.join(sorted(trials))}")
        trials = {trial: trials[trial]}
    if robot is None:
        ids = sorted({t.robot_id for t in trials.values()})
        if len(ids) != 1:
            raise ValueError(f"{config}: the trials use several robot ids ({', '.join(ids)}); "
                             "pass --robot ID or --trial NAME")
        robot = ids[0]
    else:
        trials = {n: t for n, t in trials.items() if t.robot_id == robot}
        if not trials:
            raise ValueError(f"--robot {robot!r}: no trial of {config} runs on that robot id")
    return exp, trials, robot


def load_trials_json(path: str | os.PathLike[str], robot: str | None = None
                     ) -> tuple[dict[str, TrialSpec], str]:
    """The trials the manager wrote for its managed nodes (a JSON list of
    :func:`trial_to_dict`); returns ``({name: trial}, robot_id)``."""
    with open(path, encoding="utf-8") as fh:
        items = json.load(fh)
    trials = {t.name: t for t in (trial_from_dict(d) for d in items)}
    ids = sorted({t.robot_id for t in trials.values()})
    if robot is None:
        if len(ids) != 1:
            raise ValueError(f"{path}: trials on robot ids {ids}; pass --robot ID")
        robot = ids[0]
    return {n: t for n, t in trials.items() if t.robot_id == robot}, robot


def actuator_limit(trial: TrialSpec) -> float:
    """The twin's actuator limit u_max [V] (``plant.u_max`` or the robot's)."""
    return float(trial.robot.u_max if trial.plant.u_max is None else trial.plant.u_max)


def _tuples(v: Any) -> Any:
    if isinstance(v, list):
        return tuple(_tuples(x) for x in v)
    if isinstance(v, dict):
        return {k: _tuples(x) for k, x in v.items()}
    return v


def trial_from_dict(d: dict[str, Any]) -> TrialSpec:
    """Inverse of :func:`trial_to_dict` (``trial_digest`` of the result is unchanged).

    Raises ValueError naming the field when ``d`` is not a recorded trial.
    """
    from ..experiment.spec import ControllerSpec, Gates, MetricWindow, PlantSpec
    from ..model.params import RobotParams
    from ..trajectory.base import make_trajectory
    try:
        d = dict(d)
        c = dict(d.pop("controller"))
        ctrl = ControllerSpec(name=c["name"], params=_tuples(c["params"]),
                              options=_tuples(c["options"]), label=c["label"])
        traj = dict(d.pop("trajectory"))
        kind = traj.pop("type")
        heading = traj.pop("heading", None)
        trajectory = make_trajectory(kind, heading=heading, **traj)
        robot = RobotParams(**d.pop("robot"))
        plant_d = d.pop("plant")
        plant = PlantSpec(**{k: (tuple(_tuples(x) for x in v) if k in ("disturbances", "faults")
                                 else tuple(v) if isinstance(v, list) else v)
                             for k, v in plant_d.items()})
        windows = tuple(MetricWindow(**w) for w in d.pop("windows"))
        g = d.pop("gates")
        gates = None if g is None else Gates(**g)
        warnings = tuple(d.pop("warnings", ()))
        return TrialSpec(controller=ctrl, trajectory=trajectory, robot=robot, plant=plant,
                         windows=windows, gates=gates, warnings=warnings, **d)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"not a recorded trial description: {type(exc).__name__}: {exc}") \
            from exc
