"""Lockstep over Zenoh: steps per second and real-time factor, against bare zenoh-python
baselines measured in the same run (prints; no asserts).

    .venv/bin/python bench/bench_lockstep.py [--duration 20] [--rounds 3000] [--repeats 2]
                                             [--yaml experiments/paper_lemniscate.yaml]

* **lockstep**: the YAML's BFANFTSMC trial (paper lemniscate: 100 Hz control, 1 kHz physics,
  the estimator the YAML names), three node processes + the manager recording every message
  to MCAP, ``--duration`` seconds of simulated time. Per step [us] from the recorder's receive
  times of the first and last ``clock`` message; CPU per step of every process.
* **3-hop ring** (the issue's baseline): three bare zenoh-python processes A -> B -> C -> A,
  the hops of one lockstep step (twin -> estimator -> controller -> twin), each hop carrying
  the size of the message that hop waits for in the trial just run (the estimator's last
  input, the estimate, the command; sizes from its MCAP); the same transport as the nodes
  (peer mode on a full mesh of Unix sockets, as the manager's, callbacks in Zenoh's network thread with a kept thread
  state, ``mwomr_hil.nodes.runtime.pin_thread_state``), A starting the next round from its
  callback as the twin does. Per round [us].
* **same-traffic ring**: the same four processes as the lockstep run (twin, estimator,
  controller, recorder) and the same messages per step, with the sizes, order and fan-out of
  the trial (every key the twin publishes, each subscriber subscribed to what its node
  subscribes to, a recorder receiving every key as the recorder does: a Zenoh FIFO drained
  every 2 ms), but no computation, no decoding and no MCAP: what zenoh-python alone costs for
  this traffic on this machine. Per round [us].
* **in-process**: the same trial in one process (``run_trial_inprocess``): the compute a step
  costs without any messaging.

Printed: steps/s, real-time factor (simulated / wall; issue 3 target >= 20x at 100 Hz), the
ratios lockstep step / 3-hop ring (target <= 1.5x) and / same-traffic ring, the CPU per step,
and two floors: the 3-hop ring (or the same-traffic ring) plus the in-process computation,
what a step would take if the framework cost nothing beyond bare zenoh-python (the stages of
a lockstep step wait for each other, so their computation adds to the hops).
Baselines and trials alternate ``--repeats`` times, so that all see the same machine load.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from collections import Counter
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mwomr_hil.estimation.pluggable import estimator_type  # noqa: E402
from mwomr_hil.experiment.config import load_experiment  # noqa: E402
from mwomr_hil.experiment.manager import (NODE_NAMES, ManagerNode, managed_nodes,  # noqa: E402
                                          run_trial_distributed)
from mwomr_hil.experiment.runner import run_trial_inprocess  # noqa: E402
from mwomr_hil.experiment.spec import TrialSpec  # noqa: E402
from mwomr_hil.msgs import keys  # noqa: E402
from mwomr_hil.nodes.estimator import INPUTS, EstimatorNode  # noqa: E402
from mwomr_hil.nodes.runtime import (loopback_mesh, recorder_rt_priority,  # noqa: E402
                                     unix_socket_dir)

#: the estimator inputs after which it publishes the step's estimate (nodes.placeholder's
#: pass-through: pose and wheel speeds; the EKF plug-in: encoders and IMU); others: the clock
TRIGGER = {"passthrough": (keys.ENCODERS, keys.POSE_SENSOR), "ekf": (keys.ENCODERS, keys.IMU),
           "odometry": (keys.ENCODERS, keys.IMU)}  # what completes a step for the estimator
TWIN_KEYS = (keys.ENCODERS, keys.IMU, keys.POSE_SENSOR, keys.LIDAR, keys.CLOCK, keys.APPLIED,
             keys.TRUTH, keys.TF)
#: published by the twin after the clock, back to back (nodes.twin)
TWIN_BATCHED = (keys.APPLIED, keys.TRUTH, keys.TF)

_COMMON = textwrap.dedent("""
    import json, os, sys, threading, time, zenoh
    from mwomr_hil.nodes.runtime import pin_thread_state, set_realtime_priority
    if int(os.environ.get("MWOMR_BENCH_FIFO", "0")):  # --rt-priority, as the nodes get it
        set_realtime_priority(int(os.environ["MWOMR_BENCH_FIFO"]))

    def session(me, mesh):  # mesh: {name: [listen, connect]} (nodes.runtime.loopback_mesh)
        c = zenoh.Config()
        c.insert_json5("mode", '"peer"')
        c.insert_json5("listen/endpoints", json.dumps(mesh[me][0]))
        c.insert_json5("connect/endpoints", json.dumps(mesh[me][1]))
        c.insert_json5("scouting/multicast/enabled", "false")
        return zenoh.open(c)

    def direct(f):  # as the nodes do (nodes.runtime): network thread, kept thread state
        def g(sample):
            pin_thread_state()
            f(sample)
        return zenoh.handlers.Callback(g, indirect=False)

    def wait_peers(s, prefix, n):
        while len([r for r in s.liveliness().get(prefix + "/alive/*", timeout=1) if r.ok]) < n:
            time.sleep(0.05)

    def relay_until_done(s, prefix, first):
        end = time.monotonic() + 60
        alive = lambda: bool([r for r in s.liveliness().get(prefix + "/alive/" + first,
                                                              timeout=1) if r.ok])
        while not alive() and time.monotonic() < end:  # the driver starts last
            time.sleep(0.1)
        while alive():
            time.sleep(0.2)

    def drive(step, done, rounds, period, warmup=20):
        # step(): publish one round; done: Event-like, set by the callback at each round's end.
        # period 0: back to back, each round started from the callback (as the twin does);
        # else paced by this thread every period [s] (as the real-time twin does)
        lat = []
        state = {"t": 0.0, "n": -warmup}
        ev = threading.Event()
        def on_end():
            t = time.perf_counter()
            if state["n"] >= 0:
                lat.append(t - state["t"])
            state["n"] += 1
            if period == 0 and state["n"] < rounds:
                state["t"] = time.perf_counter()
                step()
            elif state["n"] >= rounds:
                ev.set()
        done.append(on_end)
        for _ in range(warmup if period else 1):  # past zenoh's first-ms drops
            state["t"] = time.perf_counter()
            step()
            time.sleep(0.05)
        give_up = time.monotonic() + 300
        while not period and not ev.wait(0.5) and time.monotonic() < give_up:
            if state["n"] < 0:  # a round lost at the start (zenoh's first ms): start another
                state["t"] = time.perf_counter()
                step()
        if period:
            nxt = time.perf_counter()
            while state["n"] < rounds:
                nxt += period
                while time.perf_counter() < nxt:
                    time.sleep(max(0.0, nxt - time.perf_counter() - 5e-5))
                state["t"] = time.perf_counter()
                step()
        ev.wait(max(0.0, give_up - time.monotonic()))
        return lat
""")

RING = _COMMON + textwrap.dedent("""
    role, mesh, rounds = sys.argv[1], json.loads(sys.argv[2]), int(sys.argv[3])
    period, sizes = float(sys.argv[4]), json.loads(sys.argv[5])  # [s]; bytes A->B, B->C, C->A
    nxt = {"a": "b", "b": "c", "c": "a"}[role]
    pay = b"x" * sizes[{"a": 0, "b": 1, "c": 2}[role]]
    with session(role, mesh) as s:
        pub = s.declare_publisher(f"ring/{nxt}", congestion_control=zenoh.CongestionControl.BLOCK)
        tok = s.liveliness().declare_token(f"ring/alive/{role}")
        if role != "a":
            sub = s.declare_subscriber(f"ring/{role}", direct(lambda x: pub.put(pay)))
            relay_until_done(s, "ring", "a")
        else:
            done = []
            sub = s.declare_subscriber("ring/a", direct(lambda x: done[0]()))
            wait_peers(s, "ring", 3)
            print(json.dumps(drive(lambda: pub.put(pay), done, rounds, period)))
""")

TRAFFIC = _COMMON + textwrap.dedent("""
    role, mesh, rounds = sys.argv[1], json.loads(sys.argv[2]), int(sys.argv[3])
    spec, period = json.loads(sys.argv[4]), float(sys.argv[5])  # period [s], 0: back to back
    P = "traffic/"
    with session(role, mesh) as s:
        pubs = {}
        def pub(k):
            pubs[k] = s.declare_publisher(P + k, congestion_control=zenoh.CongestionControl.BLOCK)
        pay = {k: b"x" * n for k, n in spec["sizes"].items()}
        tok = s.liveliness().declare_token(P + "alive/" + role)
        subs = []
        if role == "est":
            out = spec["est_out"]
            pub(out)
            need, got = set(spec["est_trigger"]), set()
            def on(x):
                k = str(x.key_expr)[len(P):]
                x.payload.to_bytes()
                if k in need:
                    got.add(k)
                    if got == need:
                        got.clear()
                        pubs[out].put(pay[out])
            for k in spec["est_inputs"]:
                subs.append(s.declare_subscriber(P + k, direct(on)))
            relay_until_done(s, "traffic", "twin")
        elif role == "ctrl":
            outs = spec["ctrl_out"]
            for k in outs:
                pub(k)
            def on(x):
                x.payload.to_bytes()
                for k in outs:
                    pubs[k].put(pay[k])
            for k in spec["ctrl_inputs"]:
                subs.append(s.declare_subscriber(P + k, direct(on)))
            relay_until_done(s, "traffic", "twin")
        elif role == "rec":  # as the recorder: a Zenoh FIFO drained every 2 ms
            sub = s.declare_subscriber(P + "**", zenoh.handlers.FifoChannel(1 << 18))
            h, n = sub.handler, [0]
            stop = threading.Event()
            def drain():
                while not stop.is_set():
                    while (x := h.try_recv()) is not None:
                        x.payload.to_bytes(); str(x.key_expr); time.time_ns(); n[0] += 1
                    stop.wait(0.002)
            th = threading.Thread(target=drain, daemon=True)
            th.start()
            relay_until_done(s, "traffic", "twin")
            stop.set(); th.join()
        else:
            for k, _ in spec["twin"]:
                pub(k)
            cmd = spec["ctrl_out"][0]
            done, k_step = [], [0]
            def step():
                k_step[0] += 1
                for k, every in spec["twin"]:
                    if k in spec["twin_batched"]:
                        continue
                    if k_step[0] % every == 0:
                        pubs[k].put(pay[k])
                for k in spec["twin_batched"]:
                    pubs[k].put(pay[k])
            subs.append(s.declare_subscriber(P + cmd, direct(lambda x: done[0]())))
            wait_peers(s, "traffic", 4)
            time.sleep(0.3)
            print(json.dumps(drive(step, done, rounds, period)))
""")


def _run_group(script: str, roles: list[str], driver: str, args: list[str]
               ) -> tuple[list[float], dict[str, float]]:
    """Start the roles (the driver last; a full mesh of Unix sockets, each role connecting to
    the ones before it), return its round times [s] and each process's CPU time [s] (user +
    system, all threads)."""
    with unix_socket_dir() as sockets:
        mesh = json.dumps({r: [list(o.listen), list(o.connect)]
                           for r, o in loopback_mesh(roles, socket_dir=sockets).items()})
        def env(role: str) -> dict[str, str]:  # --rt-priority: the recorder one below
            prio = recorder_rt_priority(RT_PRIORITY) if role == "rec" else RT_PRIORITY
            return dict(os.environ, PYTHONPATH=str(ROOT), MWOMR_BENCH_FIFO=str(prio))
        procs = {r: subprocess.Popen([sys.executable, "-c", script, r, mesh, *args],
                                     stdout=subprocess.DEVNULL, env=env(r))
                 for r in roles if r != driver}
        drv = subprocess.Popen([sys.executable, "-c", script, driver, mesh, *args],
                               stdout=subprocess.PIPE, text=True, env=env(driver))
        procs[driver] = drv
        cpu: dict[str, float] = {}
        codes: dict[str, int] = {}
        try:
            assert drv.stdout is not None
            out = drv.stdout.read()  # until the driver exits
        finally:
            end = time.monotonic() + 20  # the relays stop when the driver's token goes away
            for r, p in procs.items():
                while True:
                    pid, status, ru = os.wait4(p.pid, os.WNOHANG)
                    if pid:
                        break
                    if time.monotonic() > end:
                        p.kill()
                    time.sleep(0.05)
                p.returncode = codes[r] = os.waitstatus_to_exitcode(status)
                cpu[r] = ru.ru_utime + ru.ru_stime
    if codes[driver] != 0:
        raise SystemExit(f"{driver} of the baseline failed (exit {codes[driver]})")
    return json.loads(out), cpu


def ping_chain(rounds: int, period_s: float = 0.0,
               sizes: tuple[int, int, int] = (200, 200, 200)) -> list[float]:
    """Round times [s] of the bare three-process ring (A -> B -> C -> A; ``sizes`` [B] of the
    three hops; pings every ``period_s``, 0: each round started when the last ends)."""
    lat, _ = _run_group(RING, ["b", "c", "a"], "a",
                        [str(rounds), str(period_s), json.dumps(list(sizes))])
    return lat


def traffic_ring(rounds: int, spec: dict[str, Any], period_s: float = 0.0
                 ) -> tuple[list[float], dict[str, float]]:
    """Round times [s] and CPU [s] per process of the same-traffic bare ring (``spec`` from
    :func:`traffic_spec`; a round every ``period_s``, 0: each started when the last ends)."""
    return _run_group(TRAFFIC, ["rec", "est", "ctrl", "twin"], "twin",
                      [str(rounds), json.dumps(spec), str(period_s)])


def hop_sizes(spec: dict[str, Any]) -> tuple[int, int, int]:
    """[B] the messages the three hops of a step wait for: the estimator's last input, the
    estimate, the command."""
    sz = spec["sizes"]
    return (max(sz[k] for k in spec["est_trigger"]) if spec["est_trigger"] else 200,
            sz.get(keys.ESTIMATE, 200), sz.get(keys.CMD, 200))


def _file_order(path: Path, robot: str, limit: int = 2000) -> list[tuple[str, int]]:
    """(key suffix, payload size) of the first ``limit`` messages, in file order."""
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader
    prefix = keys.Keys(robot).prefix + "/"
    topics: dict[int, str] = {}
    out: list[tuple[str, int]] = []
    with open(path, "rb") as fh:
        for rec in StreamReader(fh).records:
            if isinstance(rec, Channel):
                topics[rec.id] = rec.topic[len(prefix):]
            elif isinstance(rec, Message):
                out.append((topics[rec.channel_id], len(rec.data)))
                if len(out) >= limit:
                    break
    return out


def traffic_spec(path: Path, trial: TrialSpec) -> dict[str, Any]:
    """The per-step traffic of a recorded lockstep trial: the twin's keys in publish order
    with their period in steps, the sizes (median payload per key), who subscribes to what."""
    order = _file_order(path, trial.robot_id)
    sizes: dict[str, list[int]] = {}
    first: dict[str, int] = {}
    counts: Counter[str] = Counter()
    for i, (k, n) in enumerate(order):
        sizes.setdefault(k, []).append(n)
        first.setdefault(k, i)
        counts[k] += 1
    steps = max(counts[keys.CLOCK], 1)
    twin = sorted((k for k in TWIN_KEYS if counts[k]), key=lambda k: first[k])
    kind = estimator_type(trial.estimator)
    est_inputs = sorted(INPUTS.get(kind, set(EstimatorNode.SUBSCRIBES) - {keys.TRIAL_CONTROL}))
    trigger = [k for k in TRIGGER.get(kind, (keys.CLOCK,)) if counts[k]]
    ctrl_in = keys.TRUTH if trial.feedback == "truth" else keys.ESTIMATE
    return {
        "twin": [(k, max(1, round(steps / counts[k]))) for k in twin],
        "twin_batched": [k for k in TWIN_BATCHED if counts[k]],
        "est_inputs": [k for k in est_inputs if counts[k]], "est_trigger": trigger,
        "est_out": keys.ESTIMATE, "ctrl_inputs": [ctrl_in],
        "ctrl_out": [keys.CMD, keys.REF, keys.DIAG],
        "sizes": {k: int(statistics.median(v)) for k, v in sizes.items()},
    }


def cpu_line(d: list[dict[str, float]]) -> str:
    """Median CPU [us] per process and in total, of per-step CPU [s] dicts."""
    names = sorted(d[0])
    return ", ".join(f"{k} {statistics.median(x[k] for x in d) * 1e6:.0f}" for k in names) \
        + f"; total {statistics.median(sum(x.values()) for x in d) * 1e6:.0f} us"


def _cpu_s(pid: int) -> float:
    """CPU time [s] of a process (user + system, all threads)."""
    tot = 0
    for t in os.listdir(f"/proc/{pid}/task"):
        try:
            f = open(f"/proc/{pid}/task/{t}/stat").read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        tot += int(f[11]) + int(f[12])
    return tot / os.sysconf("SC_CLK_TCK")


#: ``--rt-priority`` of this bench run (:func:`apply_rt_priority`): the node processes get it
RT_PRIORITY = 0


def add_rt_priority_argument(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--rt-priority", type=int, default=0, metavar="N",
                    help="every process under SCHED_FIFO as `mwomr-hil run --rt-priority N` "
                         "runs them (nodes at N, this process, the manager, at N-1), the "
                         "baseline rings alike (their recorder at N-1), so ratios stay fair")


def apply_rt_priority(priority: int) -> None:
    """``--rt-priority N`` as ``mwomr-hil run`` gives it: the node processes and the baseline
    rings' processes at N, this process (the manager, its recorder) and the same-traffic
    ring's recorder one below (``recorder_rt_priority``); prints it."""
    global RT_PRIORITY
    from mwomr_hil.nodes.runtime import scheduling, set_realtime_priority
    RT_PRIORITY = priority
    if priority:
        set_realtime_priority(recorder_rt_priority(priority))
        print(f"scheduling: nodes and ring processes fifo:{priority}, this process (the "
              f"manager) and the rings' recorder {scheduling()}")
    else:
        print(f"scheduling: {scheduling()} (every process)")


def distributed(exp: Any, trial: TrialSpec, work: Path, compose: tuple[str, ...] = ()
                ) -> tuple[Any, dict[str, float], Path]:
    """Run one trial over Zenoh (three node processes, or fewer with ``compose``, + this
    process as the manager): (result, CPU [s] per process from 'start' to the end of the
    recording, MCAP path)."""
    exp = dataclasses.replace(exp, trials=(trial,))
    path = work / f"{trial.mode}.mcap"
    with managed_nodes(exp, trial.robot_id, work / "nodes", compose,
                       rt_priority=RT_PRIORITY) as (procs, zmgr):
        with zmgr.open() as session, ManagerNode(session, trial.robot_id) as mgr:
            missing = mgr.wait_alive(NODE_NAMES, 60)
            if missing:
                raise SystemExit(f"nodes not alive: {missing}")
            pids = {n: p.pid for n, p in procs.procs.items()}
            c0: dict[str, float] = {}
            send = mgr.send

            def send_and_mark(command: str, *a: Any, **kw: Any) -> None:
                if command == "start":  # CPU from here (not the trial's preparation)
                    c0.update({n: _cpu_s(p) for n, p in pids.items()})
                    c0["manager"] = time.process_time()
                send(command, *a, **kw)
            mgr.send = send_and_mark  # type: ignore[method-assign]
            import mwomr_hil.experiment.recorder as recorder
            read, cpu = recorder.read_trial, {}

            def read_after_cpu(p: Any) -> Any:  # CPU up to the end of the recording
                cpu.update({n: _cpu_s(q) - c0[n] for n, q in pids.items()})
                cpu["manager"] = time.process_time() - c0["manager"]
                return read(p)
            recorder.read_trial = read_after_cpu
            try:
                res = run_trial_distributed(mgr, exp, trial, path)
            finally:
                recorder.read_trial = read
    return res, cpu, path


def handler_line(d: list[dict[str, dict[str, dict[str, int]]]], steps: int) -> str:
    """Median wall time [us] per step in each node's handlers, by key, over runs (each run's
    ``TrialResult.meta["handlers"]``: the recorder's status deltas over the trial)."""
    out = []
    for node in sorted({n for x in d for n in x}):
        ks = sorted({k for x in d for k in x.get(node, {})})
        med = {k: statistics.median(x.get(node, {}).get(k, {}).get("ns", 0) for x in d)
               for k in ks}
        parts = [f"{k} {med[k] / steps / 1e3:.0f}" for k in ks
                 if med[k] / steps >= 500]  # >= 0.5 us a step
        if parts:
            out.append(f"{node}: {', '.join(parts)}")
    return "; ".join(out) + " us"


def lockstep(exp: Any, trial: TrialSpec, work: Path, compose: tuple[str, ...] = ()
             ) -> tuple[float, int, dict, dict[str, float], Path, dict[str, Any]]:
    """(per-step wall [s], steps, latency stats, CPU [s] per process, MCAP path, messages
    and handler time per node and key) of one lockstep trial over Zenoh."""
    res, cpu, path = distributed(exp, trial, work, compose)
    if res.faulted:
        raise SystemExit(f"lockstep trial faulted: {res.faulted}")
    from mwomr_hil.experiment.recorder import _scan
    msgs, _, _, _ = _scan(path)
    clock = [t for t, _ in msgs[keys.Keys(trial.robot_id).key(keys.CLOCK)]]
    per_step = (clock[-1] - clock[0]) / 1e9 / (len(clock) - 1)
    return (per_step, res.samples, res.meta.get("cmd_latency_ns") or {}, cpu, path,
            res.meta.get("handlers") or {})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds [s]")
    ap.add_argument("--rounds", type=int, default=3000, help="baseline rounds")
    ap.add_argument("--repeats", type=int, default=2, help="alternate baselines / lockstep")
    ap.add_argument("--yaml", default=str(ROOT / "experiments" / "paper_lemniscate.yaml"))
    ap.add_argument("--controller", default="bfanftsmc")
    ap.add_argument("--compose", action="append", default=[], metavar="A+B",
                    help="also run the trial with these nodes in one process (e.g. "
                         "estimator+controller), interleaved with the separate processes")
    add_rt_priority_argument(ap)
    args = ap.parse_args()
    apply_rt_priority(args.rt_priority)

    exp = load_experiment(args.yaml)
    trial = next(t for t in exp.trials if t.controller.name == args.controller)
    trial = dataclasses.replace(trial, duration_s=args.duration, robot_id="benchlockstep")
    t0 = time.perf_counter()
    run_trial_inprocess(trial)
    inproc = (time.perf_counter() - t0) / trial.n_steps
    ts = trial.control_period_ns / 1e9

    ring, traffic, steps, cpus, tcpus, csteps, ccpus = [], [], [], [], [], [], []
    handlers: list[dict[str, Any]] = []
    latency: dict = {}
    n = 0
    for _ in range(args.repeats):  # interleaved, so that all see the same machine load
        with tempfile.TemporaryDirectory() as d:
            per_step, n, latency, cpu, path, hnd = lockstep(exp, trial, Path(d))
            spec = traffic_spec(path, trial)
        handlers.append(hnd)
        if args.compose:
            with tempfile.TemporaryDirectory() as d:
                c_step, cn, c_lat, c_cpu, _, _ = lockstep(exp, trial, Path(d),
                                                         tuple(args.compose))
            csteps.append(c_step)
            ccpus.append({k: v / cn for k, v in c_cpu.items()})
        steps.append(per_step)
        cpus.append({k: v / n for k, v in cpu.items()})
        sizes = hop_sizes(spec)
        ring.append(statistics.fmean(ping_chain(args.rounds, 0.0, sizes)))
        lat, tcpu = traffic_ring(args.rounds, spec)
        traffic.append(statistics.fmean(lat))
        tcpus.append({k: v / (args.rounds + 20) for k, v in tcpu.items()})
    step, r3, rt = (statistics.median(v) for v in (steps, ring, traffic))


    print(f"machine: {sys.platform}, python {sys.version.split()[0]}, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"trial: {trial.name}, estimator {estimator_type(trial.estimator)}, feedback "
          f"{trial.feedback}, {1 / ts:g} Hz control; per step the twin publishes "
          f"{', '.join(k for k, _ in spec['twin'])}")
    print(f"3-hop ring (bytes {sizes}):  mean {r3 * 1e6:7.1f} us per round "
          f"(runs {', '.join(f'{x * 1e6:.0f}' for x in ring)})")
    print(f"same-traffic ring (4 procs): mean {rt * 1e6:7.1f} us per round "
          f"(runs {', '.join(f'{x * 1e6:.0f}' for x in traffic)}); CPU per round: "
          f"{cpu_line(tcpus)} (incl. start-up)")
    print(f"in-process step (compute):   {inproc * 1e6:7.1f} us")
    print(f"lockstep step over Zenoh:    {step * 1e6:7.1f} us  ({n} steps x {args.repeats}; "
          f"runs {', '.join(f'{s * 1e6:.0f}' for s in steps)} us); CPU per step: "
          f"{cpu_line(cpus)}")
    print(f"  in the nodes' handlers per step (wall, by input key): {handler_line(handlers, n)}")
    print(f"  steps/s {1 / step:8.0f}   real-time factor {ts / step:6.1f}x at "
          f"{1 / ts:g} Hz (target >= 20x)")
    print(f"  step / 3-hop ring              {step / r3:5.2f}x (target <= 1.5x)")
    print(f"  step / same-traffic ring       {step / rt:5.2f}x")
    print(f"  (step - in-process) / ring     {(step - inproc) / r3:5.2f}x (messaging overhead)")
    # lower bounds of the step with no overhead at all: the step's computation is sequential
    # (twin, estimator, controller wait for each other) and so are its three hops
    print(f"  floor, ring + in-process       {(r3 + inproc) / r3:5.2f}x the ring, "
          f"{ts / (r3 + inproc):5.1f}x real time (the bare hops + the computation)")
    print(f"  floor, same traffic + in-proc. {(rt + inproc) / r3:5.2f}x the ring, "
          f"{ts / (rt + inproc):5.1f}x real time (+ the trial's other messages)")
    if latency:
        print(f"  sensors published -> command at the twin: p50 {latency['p50'] / 1e3:.0f} us, "
              f"p99 {latency['p99'] / 1e3:.0f} us")
    if csteps:
        cs = statistics.median(csteps)
        print(f"lockstep step, composed {'; '.join(args.compose)}: {cs * 1e6:7.1f} us  (runs "
              f"{', '.join(f'{x * 1e6:.0f}' for x in csteps)} us); CPU per step: "
              f"{cpu_line(ccpus)}")
        print(f"  real-time factor {ts / cs:6.1f}x; / 3-hop ring {cs / r3:5.2f}x; "
              f"/ separate processes {cs / step:5.2f}x")


if __name__ == "__main__":
    main()
