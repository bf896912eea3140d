"""The lemniscate with the twin behind the bridge (issue 5, "Verified by").

``mwomr-hil run`` with ``plant: {type: twin, via: can}`` (python-can udp_multicast between the
emulated MCU and the bridge, separate processes) and ``via: serial`` (a pseudo-terminal pair),
against the same trial with ``via: direct``: same YAML otherwise, lockstep. The tracking
metrics must agree within 10 % (the issue's bound); the differences come from the protocol's
quantisation (commands at 1 mV, wheel speeds at 0.01 rad/s, gyro at 0.2 mrad/s). The full
60 s, four-controller comparison is in docs/bridge.md.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader
from nodes_support import fifo_allowed

ROOT = Path(__file__).resolve().parents[1]


def _run(tmp_path: Path, via: str, mode: str = "lockstep", duration: float = 4.0,
         estimator: dict | None = None, slack: bool = False, feedback: str = "",
         rt_priority: int = 0) -> dict:
    exp = yaml.safe_load((ROOT / "experiments" / "paper_lemniscate.yaml").read_text())
    exp["name"] = f"lemniscate-{via}"
    exp["plant"]["via"] = via
    exp["mode"] = mode
    if feedback:
        exp["feedback"] = feedback
    if slack:  # real time on a shared machine: watchdogs far beyond any scheduling hiccup
        exp["plant"]["bridge"] = {"deadman_s": 1.0, "watchdog_s": 2.0}
        exp["timeouts"] = {"deadman_s": 1.0}
    tag = f"{via}-{mode}" + (f"-{feedback}" if feedback else "")
    if estimator is not None:
        exp["estimator"] = estimator
        tag += "-" + estimator["type"]
    cfg = tmp_path / f"{tag}.yaml"
    cfg.write_text(yaml.safe_dump(exp))
    out = tmp_path / tag
    p = subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "run", str(cfg), "--out",
                        str(out), "--only", "bfanftsmc", "--duration", str(duration)]
                       + (["--rt-priority", str(rt_priority)] if rt_priority else []),
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    report = json.loads((out / "report.json").read_text())
    (trial,) = report["trials"]
    assert trial.get("faulted") in (None, ""), trial["faulted"]
    return trial


def test_lemniscate_behind_the_bridge_matches_the_direct_twin(tmp_path: Path) -> None:
    direct = _run(tmp_path, "direct")
    for via in ("can", "serial"):
        t = _run(tmp_path, via)
        assert t["samples"] == direct["samples"] == 400  # 4 s at 100 Hz, every step ran
        for axis in ("x", "y", "theta"):
            for m in ("rmse", "maxe"):
                a, b = direct["metrics"][axis][m], t["metrics"][axis][m]
                print(f"{via} {axis} {m}: direct {a:.6g}, behind the bridge {b:.6g} "
                      f"({(b / a - 1) * 100:+.3f} %)")
                assert b == pytest.approx(a, rel=0.10)  # issue 5: within 10 %
        # the sensors on the log came through the bridge (its status is on the log): encoder
        # ticks, the MCU's counts of the sensor models (the default EKF pipeline, issue 4)
        with open(t["mcap"], "rb") as fh:
            topics = {ch.topic: ch for _, ch, _ in make_reader(fh).iter_messages()}
        assert "mwomr/mwomr0/status/bridge" in topics
        with open(t["mcap"], "rb") as fh:
            enc = next(json.loads(m.data) for _, ch, m in make_reader(fh).iter_messages(
                topics=["mwomr/mwomr0/sensors/encoders"]))
        assert enc["ticks"] is not None and len(enc["ticks"]) == 4


@pytest.mark.parametrize("via", ["can", "serial"])
def test_truth_feedback_behind_the_bridge_runs_every_step(tmp_path: Path, via: str) -> None:
    """feedback: truth behind the emulated board, lockstep: the MCU emulator publishes the
    sample's truth before its frames, so the controller's command for step k can reach the
    bridge before the bridge has sample k; the bridge holds it for that sample (it used to
    send step k - 1's counter, the MCU waited for k and the trial faulted within 2-13 steps).
    Against the direct twin within the issue's 10 %."""
    t = _run(tmp_path, via, duration=2.0, feedback="truth")
    direct = _run(tmp_path, "direct", duration=2.0, feedback="truth")
    assert t["samples"] == direct["samples"] == 200  # every step ran
    for axis in ("x", "y", "theta"):
        a, b = direct["metrics"][axis]["rmse"], t["metrics"][axis]["rmse"]
        assert b == pytest.approx(a, rel=0.10), (axis, a, b)  # issue 5: within 10 %


def test_realtime_trial_behind_the_bridge_runs_every_step(tmp_path: Path) -> None:
    """Real time: the emulated MCU samples on the wall clock (epoch + k Ts), the bridge
    forwards, the controller answers; no deadman, no watchdog, every step applied. The
    watchdogs are set to 1-2 s here (defaults 80 / 200 ms): what is tested is the real-time
    pipeline, not this shared machine's latency (with the defaults a load of ~4 tripped the
    MCU's 200 ms watchdog; latency is measured by bench/bench_bridge.py). Where the machine
    allows SCHED_FIFO the processes run under it (``--rt-priority 10``): a real-time trial
    skips the steps whose command is late, and with the default scheduling other work on
    the machine made it skip up to 58 of 200 (two busy loops beside it; one seen in a full
    test run), which is the machine, not the pipeline. Even under SCHED_FIFO 1-4 of 200 steps
    were missing in some hours (old and new code alike; the controller's deadline misses up
    to 32): so every step must be applied or skipped by the controller's stale-input rule (its
    ``stale_skipped`` counter), none lost."""
    t = _run(tmp_path, "can", mode="realtime", duration=2.0, slack=True,
             rt_priority=10 if fifo_allowed() else 0)
    with open(t["mcap"], "rb") as fh:
        status = [(ch.topic, json.loads(m.data)) for _, ch, m in make_reader(fh).iter_messages(
            topics=["mwomr/mwomr0/status/bridge", "mwomr/mwomr0/status/controller"])]
    # every step applied, but those whose input the controller skipped by design (queued
    # more than STALE_PERIODS late: the machine's hiccups, even under SCHED_FIFO on these
    # shared cores; 1-4 of 200 in a loaded hour): none lost in the pipeline
    skipped = [st for topic, st in status if topic.endswith("/controller")][-1]["counters"][
        "stale_skipped"]
    assert t["samples"] + skipped == 200, (t["samples"], skipped)
    running = [st for topic, st in status if topic.endswith("/bridge")
               and st["state"] == "running"]
    assert running and running[-1]["deadline_misses"] == 0  # no deadman trip while running


def test_ekf_on_the_sensor_models_behind_the_bridge(tmp_path: Path) -> None:
    """The EKF (issue 4) on the seeded sensor models: the emulated MCU puts the models'
    encoder ticks/speeds and IMU on the bus, the lidar goes over Zenoh, the bridge marks each
    step complete with ``clock``. Lockstep, every step runs, metrics within 10 %."""
    ekf = {"type": "ekf"}
    direct = _run(tmp_path, "direct", duration=3.0, estimator=ekf)
    t = _run(tmp_path, "can", duration=3.0, estimator=ekf)
    assert t["samples"] == direct["samples"] == 300
    for axis in ("x", "y", "theta"):
        for m in ("rmse", "maxe"):
            a, b = direct["metrics"][axis][m], t["metrics"][axis][m]
            print(f"ekf can {axis} {m}: direct {a:.6g}, behind the bridge {b:.6g} "
                  f"({(b / a - 1) * 100:+.3f} %)")
            assert b == pytest.approx(a, rel=0.10)


@pytest.mark.parametrize("via", ["can", "serial"])
def test_two_trials_back_to_back_behind_the_bridge(tmp_path: Path, via: str) -> None:
    """experiments/ci_smoke.yaml behind the bridge (feedback: truth, lockstep, two
    controllers: two trials in one run, on one twin, one bridge and one bus), 1 s each: both
    trials run every step. The second trial used to fault at its first step in 3 of 20 runs
    of 2 s trials on either bus ('no command answering sample 200'): lockstep runs faster
    than real time, the first trial's last stamps were past the second trial's epoch, and
    the bridge sent a first command that beat its sample's frames with the first trial's
    last counter (Bridge.set_epoch now forgets the old trial's samples). This test is the
    real run; it hits that race only sometimes, so the deterministic regression test is
    tests/test_bridge_core.py::test_next_trials_first_command_ahead_of_its_sample_is_held_for_it.
    """
    exp = yaml.safe_load((ROOT / "experiments" / "ci_smoke.yaml").read_text())
    exp["name"] = f"two-trials-{via}"
    exp["plant"]["via"] = via
    exp["duration_s"] = 1.0
    exp.pop("pass", None)  # gates from 1 s on: not what is tested here
    assert len(exp["controllers"]) == 2 and exp["feedback"] == "truth"
    cfg = tmp_path / f"{via}.yaml"
    cfg.write_text(yaml.safe_dump(exp))
    out = tmp_path / via
    p = subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "run", str(cfg), "--out",
                        str(out), "--no-figures"],
                       capture_output=True, text=True, timeout=300)  # liveness bound
    report = json.loads((out / "report.json").read_text())
    got = [(t["name"], t["samples"], t["faulted"]) for t in report["trials"]]
    assert got == [("csmc", 100, None), ("bfanftsmc", 100, None)], \
        (got, p.stdout[-2000:], p.stderr[-2000:])
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    # between the trials the commands stop and the bridge's deadman zeroes the motors, as it
    # should: not an error, not a deadline miss (it logged an ERROR and counted one at every
    # trial boundary, which misled a review into blaming it for a fault)
    with open(out / "bfanftsmc.mcap", "rb") as fh:
        msgs = [(ch.topic, json.loads(m.data)) for _, ch, m in make_reader(fh).iter_messages(
            topics=["mwomr/mwomr0/status/bridge", "mwomr/mwomr0/log"])]
    status = [m for topic, m in msgs if topic.endswith("/status/bridge")]
    assert status and status[-1]["deadline_misses"] == 0, status[-1]
    logs = [m for topic, m in msgs if topic.endswith("/log") and m["name"] == "bridge"]
    deadman = [m for m in logs if "deadman" in m["message"]]  # if recorded (it may fall
    # between the two trials' recordings)
    assert all(m["level"] == 2 and "no trial running" in m["message"]
               for m in deadman), deadman  # 2: foxglove.Log INFO
