"""Speed of the estimator: the scan fit and the per-step cost, against baselines run here.

In-process parts are timed in **CPU time of this process** (``time.process_time``) and each
reported as the *minimum* over ``--repeats`` runs: this machine is shared (other sessions'
tests run on the same two cores), and the CPU time of the fastest run is what the code costs;
wall time and medians measure the neighbours as much as the code.

* **scan fit** -- :meth:`LidarLocalizer.fit` on the default 360-beam scans of a lemniscate
  trial, with the prior the EKF gives in the loop (truth + about 1 mm / 1 mrad) and a cold
  prior (5 cm / 5 deg off). Baseline: one ray-cast of the same 360 beams
  (``Lidar.true_ranges``, what the twin does to make the scan). Target (issue 4): <= 5 ms.
* **estimator per control step** -- a recorded sensor stream (encoders 100 Hz, IMU 100 Hz,
  lidar 10 Hz, from the twin on a lemniscate) replayed into a fresh :class:`EkfPlugin` (and,
  for comparison, the odometry estimator's dead reckoning) in the nodes' order: the step's
  samples (``update``; it returns the estimate once the step's encoder and IMU samples are
  in), ``end_of_step``, ``after_step``. Split into what is on the
  step's path (odometry + gyro, one fused update, and the estimate) and what comes after the
  estimate is out (the scan fits). Baselines: the in-process lockstep step without any
  estimator (twin + controller + reference, the runner's loop with truth feedback), and the
  twin-side sensor simulation.
* ``--distributed``: the distributed lockstep step itself, over Zenoh with the node processes
  (``run_experiment_distributed``, one machine): the mean interval between the twin's
  ``clock`` messages in the MCAP, for the same trial with ``feedback: truth``, the
  pass-through estimator (ideal sensors), the odometry estimator (dead reckoning, on the
  sensor models: encoders, IMU, 10 Hz scans, as the EKF) and the EKF, interleaved,
  ``--repeats`` each; median and minimum. Two ratios (issue 4 target: the estimator adds
  <= 10 % to the lockstep step): EKF vs odometry, the same sensor stream from the twin on
  both sides (what the EKF node adds: its filter, the lidar fits, reading the IMU and scan
  messages it needs), and EKF vs pass-through (ideal sensors: what estimation with the
  sensor models adds, the twin's sensor simulation and the extra messages included).

* ``--cold``: each sample's cost in the estimator, EKF and odometry, with the caches warm
  (samples back to back) and cold (an 8 MB array written between samples, as the other
  processes of a lockstep run do to an estimator node between two messages). Inside a node
  the EKF's code ran at 3-4x its in-process time; the cold figures are what predicts that
  (docs/performance.md 5f), and they show what a change buys there without the noise of a
  distributed run.

Usage: ``.venv/bin/python bench/bench_estimation.py [--repeats 5] [--duration 60]
[--distributed] [--dist-duration 20] [--cold]``.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from types import SimpleNamespace
from typing import Any, Callable

import numpy as np

from mwomr_hil.control import make_controller
from mwomr_hil.estimation.lidar_loc import LidarLocalizer
from mwomr_hil.estimation.odometry import OdometryEstimator
from mwomr_hil.estimation.pluggable import EkfPlugin
from mwomr_hil.experiment.spec import ControllerSpec, PlantSpec, TrialSpec
from mwomr_hil.plant.sensors import SensorSuite
from mwomr_hil.plant.twin import Twin
from mwomr_hil.trajectory import make_trajectory

cpu = time.process_time


def trial(duration_s: float) -> TrialSpec:
    traj = make_trajectory("lemniscate", heading={"amplitude": 0.3},
                           start_offset=[0.01, -0.01, 0.0])
    return TrialSpec(name="bench", controller=ControllerSpec("bfanftsmc"), trajectory=traj,
                     plant=PlantSpec(seed=1), duration_s=duration_s, estimator={"type": "ekf"})


def loop_truth(tr: TrialSpec, suite: SensorSuite | None) -> tuple[float, list, list]:
    """The runner's loop with truth feedback; optionally sampling the sensors too.
    Returns (CPU s, recorded sensor outputs, true poses)."""
    twin = Twin(tr.robot, pose0=tr.trajectory.start_pose())
    ctrl = make_controller(tr.controller, tr.robot, tr.control_period_ns / 1e9)
    ctrl.reset()
    if suite is not None:
        suite.reset(0)
    ts = tr.control_period_ns
    rec, poses = [], []
    t0 = cpu()
    for k in range(tr.n_steps):
        tk = k * ts
        if suite is not None:
            rec.append(suite.observe(twin))
            poses.append(twin.pose_tuple())
        pose, vel = np.array(twin.pose_tuple()), np.array(twin.velocity_tuple())
        out = ctrl.step(tk * 1e-9, pose, vel, tr.trajectory.sample(tk * 1e-9))
        twin.step(out.u, ts)
    return cpu() - t0, rec, poses


def samples(rec: list) -> list[list[Any]]:
    """The recorded sensor outputs as the nodes' samples, per step."""
    steps = []
    for out in rec:
        s: list[Any] = []
        if out.encoders is not None:
            e = out.encoders
            s.append(SimpleNamespace(t_ns=e.t_ns, omega=tuple(e.omega.tolist()),
                                     ticks=tuple(int(c) for c in e.counts)))
        if out.imu is not None:
            s.append(SimpleNamespace(t_ns=out.imu.t_ns, gyro_z=out.imu.gyro_z,
                                     accel=tuple(out.imu.accel.tolist())))
        if out.lidar is not None:
            s.append(out.lidar)
        steps.append(s)
    return steps


def replay(tr: TrialSpec, steps: list[list[Any]], cls: Any = EkfPlugin) -> tuple[float, float]:
    """Feed a recorded stream to a fresh estimator plug-in (``cls.from_trial``: the EKF, or
    the odometry estimator) in the nodes' order (``update`` per sample, ``end_of_step``,
    ``after_step``); CPU [s] until the step's estimate is out (from the ``update`` that
    returns it, or ``end_of_step``), and after it (the EKF's scan fits)."""
    est = cls.from_trial(tr)
    after = getattr(est, "after_step", lambda: None)
    period = tr.control_period_ns
    on_path = deferred = 0.0
    for k, step in enumerate(steps):
        t0 = cpu()
        t_est = None
        for s in step:
            if est.update(s) is not None:
                t_est = cpu()
        if est.end_of_step(k * period) is not None:
            t_est = cpu()
        after()
        t1 = cpu()
        assert t_est is not None
        on_path += t_est - t0
        deferred += t1 - t_est
    h = est.health()
    if cls is EkfPlugin:
        assert h.get("pose.accepted", 0) > 0.95 * h.get("lidar.received", 1), h
    return on_path, deferred


def per_sample(tr: TrialSpec, steps: list[list[Any]], cls: Any, cold: bool,
               repeats: int) -> dict[str, float]:
    """Wall time [us] per control step that each kind of sample (encoders, IMU, scan) and
    the end of the step take in a fresh estimator (``cls.from_trial``), fed in the nodes'
    order; with ``cold``, an 8 MB array is written before each sample (evicting the caches,
    as the other processes do between an estimator node's messages). Minimum over
    ``repeats`` runs."""
    pc = time.perf_counter_ns
    buf = np.zeros(1 << 20)
    period = tr.control_period_ns
    best: dict[str, float] = {}
    for _ in range(repeats):
        est = cls.from_trial(tr)
        after = getattr(est, "after_step", lambda: None)
        acc = {"encoders": 0, "imu": 0, "lidar": 0, "end of step": 0}
        for k, step in enumerate(steps):
            for s in step:
                key = "lidar" if hasattr(s, "ranges") else "imu" if hasattr(s, "gyro_z") \
                    else "encoders"
                if cold:
                    buf[::16] += 1.0
                t0 = pc()
                est.update(s)
                acc[key] += pc() - t0
            if cold:
                buf[::16] += 1.0
            t0 = pc()
            est.end_of_step(k * period)
            after()
            acc["end of step"] += pc() - t0
        for key, v in acc.items():
            us = v / len(steps) / 1e3
            best[key] = min(best.get(key, math.inf), us)
    return best


def min_time(fn: Callable[[], Any], n: int) -> float:
    ts = []
    for _ in range(n):
        t0 = cpu()
        fn()
        ts.append(cpu() - t0)
    return min(ts)


DIST_YAML = """\
name: bench-{kind}
trajectory: {{type: lemniscate, size_m: 1.0, period_s: 40, heading: {{amplitude: 0.3}},
             start_offset: [0.01, -0.01, 0.0]}}
controllers: [bfanftsmc]
duration_s: {duration}
mode: lockstep
feedback: {feedback}
plant: {{type: twin, seed: 1}}
estimator: {estimator}
robot_id: bench{kind}{pid}
"""


def distributed_step_us(kind: str, duration: float, tmp: str,
                        compose: tuple[str, ...] = (), rt_priority: int = 0) -> float:
    """Mean wall interval [us] between the ``clock`` messages of a lockstep run (as the
    recorder received them)."""
    import os
    from pathlib import Path

    from mwomr_hil.experiment.config import load_experiment
    from mwomr_hil.experiment.manager import run_experiment_distributed
    from mwomr_hil.experiment.recorder import _scan

    fb, est = {"truth": ("truth", "{type: passthrough}"),
               "passthrough": ("estimate", "{type: passthrough}"),
               "odometry": ("estimate", "{type: odometry}"),
               "ekf": ("estimate", "{type: ekf}")}[kind]
    path = Path(tmp) / f"{kind}.yaml"
    path.write_text(DIST_YAML.format(kind=kind, duration=duration, feedback=fb, estimator=est,
                                     pid=os.getpid()))
    exp = load_experiment(path)
    from mwomr_hil.nodes.runtime import ZenohOptions
    (res,), (mcap,) = run_experiment_distributed(exp, Path(tmp) / kind, progress_bar=False,
                                                 compose=compose,
                                                 zenoh=ZenohOptions(rt_priority=rt_priority))
    assert res.faulted is None, res.faulted
    msgs = _scan(Path(mcap))[0]
    clock = [lt for k, v in msgs.items() if k.endswith("/clock") for lt, _ in v]
    c = np.sort(np.array(clock, dtype=np.int64))
    return float(c[-1] - c[0]) / (len(c) - 1) / 1e3  # mean: the recorder receives in bursts


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--duration", type=float, default=60.0, help="trial length [s]")
    ap.add_argument("--distributed", action="store_true",
                    help="also measure the lockstep step over Zenoh (node processes)")
    ap.add_argument("--dist-duration", type=float, default=20.0,
                    help="trial length of each distributed run [s]")
    ap.add_argument("--compose", action="append", default=[], metavar="A+B",
                    help="distributed runs with these nodes in one process "
                         "(e.g. estimator+controller)")
    ap.add_argument("--rt-priority", type=int, default=0, metavar="N",
                    help="distributed runs with every process under SCHED_FIFO at priority N "
                         "(`mwomr-hil run --rt-priority N`)")
    ap.add_argument("--cold", action="store_true",
                    help="also time each sample in the estimators with the caches cold")
    args = ap.parse_args()
    tr = trial(args.duration)
    n = tr.n_steps

    # ---- record a sensor stream (and time the sensor simulation)
    suite = SensorSuite.from_config({}, seed=1)
    _, rec, poses = loop_truth(tr, suite)
    cpu_truth = min(loop_truth(tr, None)[0] for _ in range(args.repeats))
    cpu_with = min(loop_truth(tr, SensorSuite.from_config({}, seed=1))[0]
                   for _ in range(args.repeats))
    step_truth = cpu_truth / n
    step_sensors = max(cpu_with - cpu_truth, 0.0) / n

    # ---- scan fits
    scans = [(o.lidar, np.array(p)) for o, p in zip(rec, poses) if o.lidar is not None]
    loc = LidarLocalizer(suite.room)
    lid = suite.lidar
    rng = np.random.default_rng(0)
    warm = [p + rng.normal(0, [0.001, 0.001, 0.001]) for _, p in scans]
    cold = [p + np.array([0.05, -0.05, math.radians(5)]) for _, p in scans]

    def fits(priors: list) -> None:
        for (s, _), pr in zip(scans, priors):
            loc.fit(s, pr)

    def casts() -> None:
        for _, p in scans:
            lid.true_ranges(p)

    m = len(scans)
    t_cast = min_time(casts, args.repeats) / m
    t_warm = min_time(lambda: fits(warm), args.repeats) / m
    t_cold = min_time(lambda: fits(cold), args.repeats) / m
    errs = np.array([loc.fit(s, pr).pose - p for (s, p), pr in zip(scans, warm)])

    # ---- estimator per step
    steps = samples(rec)
    runs = [replay(tr, steps) for _ in range(args.repeats)]
    step_path = min(r[0] for r in runs) / n
    step_def = min(r[1] for r in runs) / n
    step_odo = min(replay(tr, steps, OdometryEstimator)[0] for _ in range(args.repeats)) / n

    us = 1e6
    print(f"estimator bench: {args.duration:g} s lemniscate, {n} control steps, {m} scans of "
          f"{scans[0][0].ranges.shape[0]} beams; CPU time, min of {args.repeats}")
    print(f"scan fit (warm prior)     {t_warm * 1e3:7.3f} ms   = {t_warm / t_cast:6.1f} x one "
          f"ray-cast of the scan ({t_cast * us:.1f} us)   [target <= 5 ms]")
    print(f"scan fit (cold prior)     {t_cold * 1e3:7.3f} ms   = {t_cold / t_cast:6.1f} x one "
          f"ray-cast")
    print(f"  fit error vs truth: max |x|,|y| {np.abs(errs[:, :2]).max() * 1e3:.2f} mm, "
          f"max |theta| {math.degrees(np.abs(errs[:, 2]).max()):.3f} deg")
    print(f"lockstep step, in-process, no estimator   {step_truth * us:7.1f} us "
          "(twin + controller + reference)")
    print(f"sensor simulation (twin side)             {step_sensors * us:7.1f} us/step "
          f"= {step_sensors / step_truth:5.2f} x the step")
    print(f"estimator on the step's path              {step_path * us:7.1f} us/step "
          f"= {step_path / step_truth:5.2f} x the in-process step (odometry + gyro fused, "
          "the estimate)")
    print(f"estimator after the estimate (scan fits)  {step_def * us:7.1f} us/step "
          f"= {step_def / step_truth:5.2f} x   (every 10th step: {step_def * 10 * 1e3:.3f} ms)")
    print(f"estimator total                           {(step_path + step_def) * us:7.1f} "
          f"us/step = {(step_path + step_def) / step_truth:5.2f} x the in-process step")
    print(f"odometry estimator (dead reckoning)       {step_odo * us:7.1f} us/step "
          f"= {step_odo / step_truth:5.2f} x   (same stream; the EKF's total is "
          f"{(step_path + step_def) / step_odo:.1f} x it)")
    if args.cold:
        short = steps[:min(len(steps), 3000)]
        print(f"per sample, wall time per control step [us], min of {args.repeats} "
              f"({len(short)} steps): warm (back to back) / cold (8 MB written before each)")
        for name, cls in (("EKF", EkfPlugin), ("odometry", OdometryEstimator)):
            warm = per_sample(tr, short, cls, False, args.repeats)
            cold = per_sample(tr, short, cls, True, args.repeats)
            print(f"  {name:9s} " + ", ".join(f"{k} {warm[k]:.1f} / {cold[k]:.1f}"
                                              for k in warm))
    if args.distributed:
        import tempfile
        with tempfile.TemporaryDirectory() as tmp:
            dsteps: dict[str, list[float]] = {"truth": [], "passthrough": [], "odometry": [],
                                              "ekf": []}
            for _ in range(args.repeats):  # interleaved, so machine load hits all alike
                for kind in dsteps:
                    dsteps[kind].append(distributed_step_us(kind, args.dist_duration, tmp,
                                                            tuple(args.compose),
                                                            args.rt_priority))
        med = {k: statistics.median(v) for k, v in dsteps.items()}
        low = {k: min(v) for k, v in dsteps.items()}
        allruns = ", ".join(f"{k} " + "/".join(f"{x:.0f}" for x in v) for k, v in dsteps.items())
        print(f"distributed lockstep step over Zenoh{' (composed: ' + ', '.join(args.compose) + ')' if args.compose else ''} (mean clock interval, "
              f"{args.dist_duration:g} s trial, {args.repeats} interleaved runs each; "
              f"runs [us]: {allruns})")
        for k, what in (("truth", "feedback truth (pass-through node idle)"),
                        ("passthrough", "pass-through estimator, ideal sensors"),
                        ("odometry", "odometry estimator, sensor models + scans"),
                        ("ekf", "EKF, sensor models + 10 Hz scans")):
            print(f"  {what:42s} median {med[k]:6.0f} us, min {low[k]:6.0f} us")
        for base, what in (("odometry", "what the estimator node adds (same sensor stream)"),
                           ("passthrough", "what estimation with sensor models adds "
                                           "(ideal sensors)")):
            # paired: each round's EKF run against the same round's baseline run, minutes
            # apart at most (this machine's speed drifts by tens of per cent over minutes)
            pairs = sorted(e / b - 1 for e, b in zip(dsteps["ekf"], dsteps[base]))
            print(f"  EKF vs {base}: median {med['ekf'] / med[base] - 1:+.1%}, min "
                  f"{low['ekf'] / low[base] - 1:+.1%}; paired by round: median "
                  f"{statistics.median(pairs):+.1%} (range {pairs[0]:+.1%} .. {pairs[-1]:+.1%})"
                  f"   {what}   [target <= +10 %]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
