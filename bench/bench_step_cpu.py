"""CPU per control step of each piece of the twin's and the controller's per-step Python, one
piece at a time on recorded inputs (prints; no asserts).

    .venv/bin/python bench/bench_step_cpu.py [--yaml experiments/paper_lemniscate.yaml]
                                             [--controller bfanftsmc] [--repeats 5]

First runs the trial in-process once (``run_trial_inprocess``) and records, per step, the
twin's state the sensors read, the controller's inputs (stamp, pose, velocity) and its
command. Then times, over those recorded inputs (``time.process_time``, the minimum of
``--repeats`` runs: the machine is shared), each of:

* ``sensors``: ``SensorSuite.iter_observe`` (encoders, IMU, lidar scans) on a stand-in twin
  that returns the recorded state;
* ``sensors+samples``: the same through ``ModelSensors.observe`` (the samples the estimator
  and the twin node get);
* ``reference``: ``trajectory.sample(t)``;
* ``controller``: ``Controller.step`` (a fresh controller fed the recorded inputs);
* ``twin``: ``Twin.step`` with the recorded commands (RK4 at the physics rate);
* ``twin node``: the twin node's lockstep handler (``TwinNode.on_command``: integrate, then
  the next step's sensors, clock, cmd/applied, truth, tf built and encoded), publishers
  replaced by a no-op so that only the Python and msgspec work is counted, no Zenoh;
* ``controller node``: ``ControllerNode.on_estimate`` (decode done: the message is given;
  reference, controller step, checks, cmd/wheels, ref/pose, diag/controller encoded), the
  same no-op publishers.

Each line: microseconds of CPU per control step (min over the repeats, then every run).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mwomr_hil.experiment.config import load_experiment  # noqa: E402
from mwomr_hil.experiment.runner import build_twin, run_trial_inprocess  # noqa: E402


class _StateTwin:
    """What the sensor models read from a twin, replayed from a recording."""

    __slots__ = ("t_ns", "_p", "_v", "_w")

    def pose_tuple(self) -> tuple[float, float, float]:
        return self._p

    def velocity_tuple(self) -> tuple[float, float, float]:
        return self._v

    def omega_tuple(self) -> tuple[float, float, float, float]:
        return self._w


class _NoPub:
    """A publisher stand-in: the payload is encoded by ``Output.put``, then dropped."""

    def put(self, payload: bytes) -> None:
        pass

    def undeclare(self) -> None:
        pass


def record(trial: Any) -> dict[str, list]:
    """Run the trial once; return the per-step inputs of each piece."""
    from mwomr_hil.control import make_controller
    rec: dict[str, list] = {"state": [], "ctrl": [], "u": []}

    def factory(spec: Any, robot: Any, control_period_s: float = 0.01) -> Any:
        c = make_controller(spec, robot, control_period_s=control_period_s)
        step = c.step

        def rec_step(t: float, pose: Any, vel: Any, ref: Any) -> Any:
            out = step(t, pose, vel, ref)
            rec["ctrl"].append((t, pose.copy(), vel.copy()))
            rec["u"].append(out.u.copy())
            return out
        c.step = rec_step  # type: ignore[method-assign]
        return c

    from mwomr_hil.experiment import runner

    class _Rec:
        def __init__(self, fb: Any) -> None:
            self.fb, self.name = fb, fb.name
            self.sensors = getattr(fb, "sensors", None)

        def reset(self, twin: Any) -> None:
            self.fb.reset(twin)

        def measure(self, twin: Any, t_ns: int) -> Any:
            rec["state"].append((twin.t_ns, twin.pose_tuple(), twin.velocity_tuple(),
                                 twin.omega_tuple()))
            return self.fb.measure(twin, t_ns)

    run_trial_inprocess(trial, controller_factory=factory,
                        feedback=_Rec(runner.make_feedback(trial)))
    return rec


def _cpu(fn: Any, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        setup = fn()
        c0 = time.process_time()
        setup()
        out.append(time.process_time() - c0)
    return out


def bench_sensors(trial: Any, rec: dict[str, list], through_samples: bool) -> Any:
    from mwomr_hil.nodes.placeholder import ModelSensors
    states = rec["state"]

    def setup() -> Any:
        ms = ModelSensors(trial)
        stub = _StateTwin()
        stub.t_ns, stub._p, stub._v, stub._w = states[0]
        ms.reset(stub)
        observe = ms.observe if through_samples else ms.suite.iter_observe

        def run() -> None:
            for st in states:
                stub.t_ns, stub._p, stub._v, stub._w = st
                for _ in observe(stub):
                    pass
        return run
    return setup


def bench_reference(trial: Any, rec: dict[str, list]) -> Any:
    ts = [c[0] for c in rec["ctrl"]]
    sample = trial.trajectory.sample

    def setup() -> Any:
        def run() -> None:
            for t in ts:
                sample(t)
        return run
    return setup


def bench_controller(trial: Any, rec: dict[str, list]) -> Any:
    from mwomr_hil.control import make_controller
    ins = rec["ctrl"]
    refs = [trial.trajectory.sample(c[0]) for c in ins]

    def setup() -> Any:
        c = make_controller(trial.controller, trial.controller_robot,
                            control_period_s=trial.control_period_ns / 1e9)
        c.reset()
        step = c.step

        def run() -> None:
            for (t, p, v), ref in zip(ins, refs):
                step(t, p, v, ref)
        return run
    return setup


def bench_twin(trial: Any, rec: dict[str, list]) -> Any:
    us = rec["u"]
    ts_ns = trial.control_period_ns

    def setup() -> Any:
        tw = build_twin(trial)

        def run() -> None:
            for u in us:
                tw.step(u, ts_ns)
        return run
    return setup


_EPOCH = 1_700_000_000_000_000_000  # [ns] the trial's epoch in the node benches


def _node_bench(node_cls: Any, handler: str, msgs: list, trial: Any, session: Any,
                robot: str) -> Any:
    """(setup, node): a node of ``node_cls`` whose publishers only encode; each setup
    prepares the trial, sets the node running and returns a run that feeds ``msgs`` to
    its ``handler`` (as the Zenoh callback would, decoded)."""
    node = node_cls(session, {trial.name: trial}, robot)
    for o in node.out.values():
        o._pub.undeclare()
        o._pub = _NoPub()
    node.log = lambda *a, **k: None  # type: ignore[method-assign]

    def setup() -> Any:
        node.trial, node.spec, node.epoch_ns = trial.name, trial, _EPOCH
        node.prepare_trial(trial)
        node.state = "running"
        node.start_trial()  # the twin: step 0's messages
        fn = getattr(node, handler)

        def run() -> None:
            for m in msgs:
                fn(m, _EPOCH)
        return run
    return setup, node


def bench_twin_node(trial: Any, rec: dict[str, list], session: Any, robot: str) -> Any:
    from mwomr_hil.msgs.codec import ns_to_time
    from mwomr_hil.msgs.types import WheelCommand
    from mwomr_hil.nodes.twin import TwinNode
    ts_ns = trial.control_period_ns
    msgs = [WheelCommand(timestamp=ns_to_time(_EPOCH + k * ts_ns), seq=k, u=u.tolist())
            for k, u in enumerate(rec["u"])]
    return _node_bench(TwinNode, "on_command", msgs, trial, session, robot)


def bench_controller_node(trial: Any, rec: dict[str, list], session: Any, robot: str) -> Any:
    from mwomr_hil.msgs.codec import ns_to_time
    from mwomr_hil.msgs.types import PoseEstimate
    from mwomr_hil.nodes.controller import ControllerNode
    from mwomr_hil.nodes.convert import WORLD, pose3
    ts_ns = trial.control_period_ns
    msgs = []
    for k, (_t, p, v) in enumerate(rec["ctrl"]):
        x, y, th = (float(a) for a in p)
        msgs.append(PoseEstimate(timestamp=ns_to_time(_EPOCH + k * ts_ns), frame_id=WORLD,
                                 pose=pose3(x, y, th), seq=k, theta=th,
                                 velocity=[float(a) for a in v], covariance=None,
                                 estimator="ekf"))
    return _node_bench(ControllerNode, "on_estimate", msgs, trial, session, robot)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--yaml", default=str(ROOT / "experiments" / "paper_lemniscate.yaml"))
    ap.add_argument("--controller", default="bfanftsmc")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--only", default="", help="comma-separated names of the pieces to time")
    ns = ap.parse_args(argv)
    exp = load_experiment(ns.yaml)
    trial = next(t for t in exp.trials if t.controller.name == ns.controller)
    rec = record(trial)
    n = len(rec["ctrl"])
    print(f"{ns.yaml}: {trial.name}, {n} steps, {ns.repeats} repeats "
          f"[us of CPU per control step: min (all runs)]")
    pieces = {
        "sensors": lambda: bench_sensors(trial, rec, False),
        "sensors+samples": lambda: bench_sensors(trial, rec, True),
        "reference": lambda: bench_reference(trial, rec),
        "controller": lambda: bench_controller(trial, rec),
        "twin": lambda: bench_twin(trial, rec),
    }
    only = {s for s in ns.only.split(",") if s}
    for name, make in pieces.items():
        if only and name not in only:
            continue
        runs = _cpu(make(), ns.repeats)
        print(f"  {name:16s} {min(runs) / n * 1e6:7.2f}  "
              f"({', '.join(f'{r / n * 1e6:.2f}' for r in runs)})", flush=True)
    if only and not only & {"twin node", "controller node"}:
        return 0
    from mwomr_hil.nodes.runtime import ZenohOptions
    zopts = ZenohOptions(mode="peer", multicast_scouting=False)
    with zopts.open() as session:
        for name, make in (("twin node", bench_twin_node),
                           ("controller node", bench_controller_node)):
            if only and name not in only:
                continue
            setup, node = make(trial, rec, session, f"bench{id(rec) % 100000}")
            try:
                runs = _cpu(setup, ns.repeats)
            finally:
                node.close()
            print(f"  {name:16s} {min(runs) / n * 1e6:7.2f}  "
                  f"({', '.join(f'{r / n * 1e6:.2f}' for r in runs)})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
