"""Real time over Zenoh at 1 kHz: sensor-stamp -> command-arrival latency, deadline misses and
recorder completeness, against bare zenoh-python baselines paced at the same rate, measured
in the same run (prints; no asserts).

    .venv/bin/python bench/bench_realtime.py [--rate 1000] [--duration 60]

* **real time**: the YAML's BFANFTSMC trial (paper lemniscate, the estimator it names) at
  ``--rate`` Hz control (physics at the same rate), ``mode: realtime``, three node processes +
  the manager recording every key. Latency = arrival of the command at the twin minus the
  stamp of the sensor sample it was computed from (``cmd/applied.cmd_latency_ns``), p50 / p99;
  deadline misses of the twin (late steps, a step whose previous command has not arrived) and
  of the controller (late inputs, stale inputs skipped), as a fraction of the steps; the CPU
  per step of each process against the 2 cores' budget; the recorder: messages per key against
  what each publisher says it sent, and sequence gaps. Issue 3 targets: p99 < 2 ms, misses
  < 0.1 % over 60 s, nothing dropped.
* **baselines** (``bench_lockstep.py``), one round every control period: the bare 3-hop ring
  with the sizes of the messages the hops wait for, and the same-traffic ring (the trial's four
  processes and messages per step, no computation); round time p50 / p99, the floor of the
  latency above; the rounds longer than one period are the deadline misses the bare traffic
  would have with no computation at all (a floor of the misses' target).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_lockstep import (add_rt_priority_argument, apply_rt_priority,  # noqa: E402
                            cpu_line, distributed, hop_sizes, ping_chain, traffic_ring,
                            traffic_spec)

from mwomr_hil.experiment.config import load_experiment  # noqa: E402
from mwomr_hil.experiment.recorder import decode_channel, read_trial  # noqa: E402
from mwomr_hil.msgs import keys  # noqa: E402


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def over(rounds: list[float], period: float) -> str:
    """The rounds longer than one period [s]: with no computation at all, the fraction of steps
    whose command would miss the twin's next step (its deadline-miss rule)."""
    n = sum(1 for r in rounds if r > period)
    return f"over one period {n} of {len(rounds)} ({100.0 * n / max(len(rounds), 1):.2f} %)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=1000.0, help="control rate [Hz]")
    ap.add_argument("--duration", type=float, default=60.0, help="trial length [s]")
    ap.add_argument("--rounds", type=int, default=5000, help="baseline pings")
    ap.add_argument("--yaml", default=str(ROOT / "experiments" / "paper_lemniscate.yaml"))
    ap.add_argument("--compose", action="append", default=[], metavar="A+B",
                    help="run these nodes in one process (e.g. estimator+controller)")
    add_rt_priority_argument(ap)
    args = ap.parse_args()
    apply_rt_priority(args.rt_priority)

    period = 1.0 / args.rate
    exp = load_experiment(args.yaml)
    trial = next(t for t in exp.trials if t.controller.name == "bfanftsmc")
    trial = dataclasses.replace(trial, duration_s=args.duration, mode="realtime",
                                control_rate_hz=args.rate, physics_rate_hz=args.rate,
                                robot_id="benchrealtime")
    exp = dataclasses.replace(exp, trials=(trial,))
    with tempfile.TemporaryDirectory() as d:
        res, cpu, path = distributed(exp, trial, Path(d), tuple(args.compose))
        meta, _ = read_trial(path)
        applied = decode_channel(path, keys.APPLIED)
        counts = meta["counts"]
        rec = meta["recorder"] or {}
        nodes = json.loads(meta["outcome"]["nodes_json"])
        spec = traffic_spec(path, trial)
    base = ping_chain(args.rounds, period, hop_sizes(spec))
    traffic, _ = traffic_ring(args.rounds, spec, period)

    lat = [a.cmd_latency_ns / 1e6 for a in applied if a.cmd_latency_ns >= 0]
    steps = len(applied)
    print(f"real time at {args.rate:g} Hz for {args.duration:g} s"
          f"{' (composed: ' + ', '.join(args.compose) + ')' if args.compose else ''}: "
          f"{steps} twin steps, "
          f"{res.samples} controller samples, faulted: {res.faulted}")
    print(f"bare 3-hop ring paced at {args.rate:g} Hz: p50 {statistics.median(base) * 1e3:.3f} ms,"
          f" p99 {pct(base, 0.99) * 1e3:.3f} ms, {over(base, period)}")
    print(f"same-traffic ring paced at {args.rate:g} Hz: p50 "
          f"{statistics.median(traffic) * 1e3:.3f} ms, p99 {pct(traffic, 0.99) * 1e3:.3f} ms, "
          f"{over(traffic, period)}")
    print(f"CPU per step: {cpu_line([{k: v / max(steps, 1) for k, v in cpu.items()}])} "
          f"(2 cores: {2e6 / args.rate:.0f} us per step)")
    if lat:
        print(f"sensor stamp -> command at the twin: p50 {statistics.median(lat):.3f} ms, "
              f"p99 {pct(lat, 0.99):.3f} ms, max {max(lat):.3f} ms (target p99 < 2 ms); "
              f"ratio p50 to the ping chain {statistics.median(lat) / 1e3 / statistics.median(base):.2f}x")
    for n in ("twin", "controller", "estimator"):
        miss = nodes.get(n, {}).get("deadline_misses", 0)
        print(f"deadline misses {n:10s}: {miss} ({100.0 * miss / max(steps, 1):.3f} % of steps; "
              "target < 0.1 %)")
    print(f"commands never applied (no command for a step): "
          f"{sum(1 for a in applied if a.cmd_seq < 0)}")
    sent = {}
    for n in nodes.values():
        sent.update(n.get("msgs_out", {}))
    short = {k: (counts.get(k, 0), v) for k, v in sent.items()
             if not k.startswith("status/") and k != keys.LOG and
             rec.get("last_seq", {}).get(k, -1) + 1 < v}
    print(f"recorder: {sum(counts.values())} messages on {len(counts)} keys, seq gaps "
          f"{rec.get('seq_gaps') or 'none'}, decode errors {rec.get('decode_errors') or 'none'}, "
          f"keys short of what was sent: {short or 'none'}")


if __name__ == "__main__":
    main()
