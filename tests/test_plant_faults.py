"""Injected faults (plant.faults, mwomr_hil.plant.faults): what each does to the twin and the
sensor models, the YAML errors, the report, and the same floats over Zenoh as in process.

Expected values come from the fault definitions in the module docstring of
mwomr_hil.plant.faults and from Eq. (10) of the spec (``J w' + b w + delta = Km u``)."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mwomr_hil.experiment.config import ConfigError, load_experiment, parse_experiment
from mwomr_hil.experiment.runner import run_trial_inprocess
from mwomr_hil.model import PAPER
from mwomr_hil.plant import TrueParams, Twin
from mwomr_hil.plant.faults import (ActuatorFaults, FaultError, SensorFaults, describe,
                                    parse_faults)
from mwomr_hil.plant.sensors import SensorSuite

TS = 10_000_000  # [ns] 100 Hz control step
U = (2.0, -1.0, 3.0, 0.5)  # [V] a command inside u_max = 7 V (Table 1)


def twin(*faults: dict, **kw) -> Twin:
    return Twin(PAPER, faults=parse_faults(list(faults)), **kw)


def run(tw: Twin, cmds: list[tuple[float, ...]]) -> list[tuple[float, ...]]:
    """Step once per command; the voltages the twin applied at each step."""
    out = []
    for u in cmds:
        tw.step(u, TS)
        out.append(tw.last_applied_u_tuple())
    return out


# ------------------------------------------------------------------------------- parsing
@pytest.mark.parametrize("raw, words", [
    ({"type": "melt", "start_s": 1}, ["plant.faults[0].type", "motor_gain"]),
    ({"type": "motor_gain", "start_s": 1}, ["plant.faults[0]", "needs ['factor']"]),
    ({"type": "motor_gain", "factor": 0.5}, ["needs ['start_s']"]),
    ({"type": "motor_gain", "factor": -1, "start_s": 0}, ["factor", ">= 0"]),
    ({"type": "motor_gain", "factor": 1, "start_s": 0, "wheels": [5]}, ["wheels", "1..4"]),
    ({"type": "supply_sag", "u_max": 3, "start_s": 2, "end_s": 1}, ["end_s", "> start_s"]),
    ({"type": "sensor_blackout", "sensor": "sonar", "start_s": 0}, ["sensor", "lidar"]),
    ({"type": "command_drop", "start_s": 0, "hold": 1}, ["unknown key(s) ['hold']"]),
])
def test_parse_rejects_bad_faults(raw: dict, words: list[str]) -> None:
    with pytest.raises(FaultError) as exc:
        parse_faults([raw])
    for w in words:
        assert w in str(exc.value)


def test_describe_names_each_fault_and_its_window() -> None:
    f = parse_faults([{"type": "motor_gain", "wheels": [2, 3], "factor": 0.5, "start_s": 20,
                       "end_s": 30}, {"type": "gyro_bias_step", "bias": 0.01, "start_s": 5}])
    assert describe(f) == ["fault1-motor_gain: wheels 2,3 torque x 0.5, 20-30 s",
                           "fault2-gyro_bias_step: gyro bias +0.01 rad/s, from 5 s"]
    assert f[0].wheels == (1, 2)  # 0-based


# ------------------------------------------------------------------------------- the twin
def test_no_faults_leaves_the_twin_bit_identical() -> None:
    a, b = Twin(PAPER), twin()
    for k in range(50):
        u = (math.sin(k), 2.0, -1.5, 0.1 * k)
        a.step(u, TS)
        b.step(u, TS)
    assert a.state.tolist() == b.state.tolist()


def test_motor_gain_equals_a_weaker_motor() -> None:
    """Eq. (10): a torque factor f on wheel 2 is the plant with Km_2 -> f Km_2 while active;
    the two differ only by the rounding of (Km/J) f against (f Km)/J: 1e-12 relative."""
    f = 0.3
    faulty = twin({"type": "motor_gain", "wheels": [2], "factor": f, "start_s": 0})
    weak = Twin(PAPER, TrueParams(J=(PAPER.J0,) * 4, b=(PAPER.b0,) * 4,
                                  Km=(PAPER.Km, f * PAPER.Km, PAPER.Km, PAPER.Km)))
    run(faulty, [U] * 100)
    run(weak, [U] * 100)
    np.testing.assert_allclose(faulty.state, weak.state, rtol=1e-12, atol=1e-15)
    assert faulty.last_applied_u_tuple() == U  # the driver's voltage is unchanged


def test_motor_gain_zero_is_a_dead_motor_only_inside_its_window() -> None:
    """factor 0 on every wheel from 0.1 s to 0.2 s: with u = 0 effective and no disturbance,
    Eq. (10) gives w(t) = w(t0) exp(-(b/J)(t - t0)) over the window (RK4 error ~1e-10)."""
    tw = twin({"type": "motor_gain", "factor": 0.0, "start_s": 0.1, "end_s": 0.2})
    run(tw, [U] * 10)
    w0 = tw.omega.copy()
    run(tw, [U] * 10)
    decay = math.exp(-(PAPER.b0 / PAPER.J0) * 0.1)
    np.testing.assert_allclose(tw.omega, w0 * decay, rtol=1e-8)
    run(tw, [U] * 10)  # after the window the motors drive again
    assert np.all(np.abs(tw.omega) > np.abs(w0 * decay))


def test_supply_sag_limits_then_restores() -> None:
    tw = twin({"type": "supply_sag", "u_max": 1.5, "start_s": 0.02, "end_s": 0.04})
    got = run(tw, [U] * 5)
    assert got[0] == got[1] == got[4] == U
    assert got[2] == got[3] == (1.5, -1.0, 1.5, 0.5)
    assert tw.n_clipped == 4  # two steps, two wheels above 1.5 V each


def test_command_drop_holds_for_the_deadman_then_zeroes() -> None:
    """Commands sent at 0.05 .. 0.25 s are lost; the board holds the last received (sent at
    0.04 s) for deadman_s = 0.1 s, i.e. while t - 0.04 <= 0.1, then applies 0 V."""
    tw = twin({"type": "command_drop", "start_s": 0.05, "end_s": 0.25, "deadman_s": 0.1})
    cmds = [(0.1 * k, 0.0, 0.0, 0.0) for k in range(30)]
    got = run(tw, cmds)
    assert [g[0] for g in got[:5]] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4], abs=1e-15)
    for k in range(5, 25):
        expect = 0.4 if (k - 4) * 0.01 <= 0.1 + 1e-12 else 0.0
        assert got[k][0] == pytest.approx(expect, abs=1e-15), k
    assert got[25][0] == pytest.approx(2.5, abs=1e-15)  # the link is back
    c = tw.faults.counters()
    assert c["commands_lost"] == 20 and c["watchdog_zero_steps"] == 10


def test_command_delay_applies_the_command_sent_delay_earlier() -> None:
    """delay 30 ms at 10 ms steps, window 0.1-0.2 s: command k is 0.1 k V. Steps 10-12:
    nothing due yet (the one sent at 0.10 s is due at 0.13 s), step 9's is held; steps 13-19:
    the command sent 3 steps earlier; from 0.2 s the current one again."""
    tw = twin({"type": "command_delay", "delay_s": 0.03, "start_s": 0.1, "end_s": 0.2})
    got = [g[0] for g in run(tw, [(0.1 * k, 0.0, 0.0, 0.0) for k in range(25)])]
    assert got[:10] == pytest.approx([0.1 * k for k in range(10)], abs=1e-15)
    assert got[10:13] == [pytest.approx(0.9, abs=1e-15)] * 3
    assert got[13:20] == pytest.approx([0.1 * (k - 3) for k in range(13, 20)], abs=1e-15)
    assert got[20:] == pytest.approx([0.1 * k for k in range(20, 25)], abs=1e-15)


def test_after_the_watchdog_zeroed_a_delay_brings_no_stale_command() -> None:
    """Drop 50-80 ms with a 20 ms watchdog inside a 30 ms delay (0-150 ms): the board is at
    0 V from 80 ms (the last command it got was sent at 10 ms and delivered at 40 ms) and
    stays there until the first command sent after the drop is due: sent at 80 ms, due at
    110 ms (review finding: the pre-drop command came back at 80 ms)."""
    tw = twin({"type": "command_drop", "start_s": 0.05, "end_s": 0.08, "deadman_s": 0.02},
              {"type": "command_delay", "delay_s": 0.03, "start_s": 0.0, "end_s": 0.15})
    got = [g[0] for g in run(tw, [(0.1 * k, 0.0, 0.0, 0.0) for k in range(16)])]
    assert got[7:11] == [0.0, 0.0, 0.0, 0.0]  # 70 .. 100 ms
    assert got[11] == pytest.approx(0.8, abs=1e-15)  # 110 ms: the command sent at 80 ms


def test_faults_parse_once_and_ignore_the_sensor_ones() -> None:
    af = ActuatorFaults(parse_faults([{"type": "gyro_bias_step", "bias": 1, "start_s": 0}]))
    assert not af


# ---------------------------------------------------------------------------- the sensors
def _samples(faults: list[dict], n: int = 60) -> list[dict[str, list]]:
    """Drive a twin with a constant command and sample the default sensor models each
    control step, through the sensor faults."""
    tw = Twin(PAPER)
    suite = SensorSuite.from_config({}, seed=1)
    suite.reset(0)
    sf = SensorFaults(parse_faults(faults))
    out = []
    for _ in range(n):
        step: dict[str, list] = {"encoders": [], "imu": [], "lidar": []}
        for s in suite.iter_observe(tw):
            kind = ("encoders" if hasattr(s, "counts") else "lidar" if hasattr(s, "ranges")
                    else "imu")
            s2 = sf.apply(kind, s) if sf else s
            if s2 is not None:
                step[kind].append(s2)
        out.append(step)
        tw.step(U, TS)
    return out


def test_encoder_stuck_freezes_counts_and_loses_them() -> None:
    ref = _samples([])
    st = _samples([{"type": "encoder_stuck", "wheels": [1], "start_s": 0.2, "end_s": 0.4}])
    c = lambda run, k: run[k]["encoders"][0].counts  # noqa: E731
    for k in range(20, 40):  # stuck: wheel 1 frozen at the last count before 0.2 s
        assert c(st, k)[0] == c(ref, 19)[0]
        assert st[k]["encoders"][0].omega[0] == 0.0
        assert list(c(st, k)[1:]) == list(c(ref, k)[1:])  # other wheels untouched
    lost = c(ref, 39)[0] - c(ref, 19)[0]
    assert lost > 0
    for k in range(40, 60):  # counting again, the lost counts stay lost
        assert c(st, k)[0] == c(ref, k)[0] - lost


def test_stuck_encoder_stays_stuck_through_a_blackout_and_reports_no_speed() -> None:
    """encoder_stuck 0.1-0.5 s with an encoder blackout 0.2-0.3 s inside it: the counts
    after the blackout are still the frozen ones (review finding: they jumped by what the
    wheel turned during the blackout), and every sample while stuck reports speed 0."""
    ref = _samples([])
    st = _samples([{"type": "encoder_stuck", "wheels": [1], "start_s": 0.1, "end_s": 0.5},
                   {"type": "sensor_blackout", "sensor": "encoders", "start_s": 0.2,
                    "end_s": 0.3}])
    frozen = ref[9]["encoders"][0].counts[0]
    for k in range(10, 50):
        if 20 <= k < 30:
            assert st[k]["encoders"] == []
            continue
        e = st[k]["encoders"][0]
        assert e.counts[0] == frozen and e.omega[0] == 0.0, k


def test_blackout_and_gyro_bias() -> None:
    ref = _samples([])
    bo = _samples([{"type": "sensor_blackout", "sensor": "lidar", "start_s": 0.0,
                    "end_s": 0.3},
                   {"type": "gyro_bias_step", "bias": 0.02, "start_s": 0.1}])
    n_ref = sum(len(s["lidar"]) for s in ref[:30])
    assert n_ref == 3 and sum(len(s["lidar"]) for s in bo[:30]) == 0  # 10 Hz scans gone
    assert sum(len(s["lidar"]) for s in bo[30:]) == sum(len(s["lidar"]) for s in ref[30:])
    for k in range(60):  # the same noise stream: exactly the bias apart (one float add)
        g, g0 = bo[k]["imu"][0].gyro_z, ref[k]["imu"][0].gyro_z
        assert g == (g0 + 0.02 if k >= 10 else g0)


# ------------------------------------------------------------------------------ the YAML
YAML = """\
name: faults
trajectory: {{type: circle, radius_m: 0.5, period_s: 20}}
controllers: [csmc]
duration_s: 4
plant:
  type: twin
  seed: 1
  faults:
{faults}
estimator: {estimator}
"""


def _yaml(faults: str, estimator: str = "{type: ekf}") -> str:
    return YAML.format(faults=faults, estimator=estimator)


@pytest.mark.parametrize("faults, estimator, line, words", [
    ("    - {type: melt, start_s: 1}", "{type: ekf}", 9, ["plant.faults[0].type", "melt"]),
    ("    - {type: motor_gain, factor: 0.5}", "{type: ekf}", 9, ["start_s"]),
    ("    - {type: command_delay, delay_s: 0.02, start_s: 5}", "{type: ekf}", 9,
     ["plant.faults[0].start_s", "after the end of the trial"]),
    ("    - {type: supply_sag, u_max: 2, start_s: 0}\n    - {type: encoder_stuck, start_s: 1}",
     "{type: passthrough}", 10, ["plant.faults[1].type", "EKF estimator"]),
    ("    - {type: motor_gain, factor: 0.5, start_s: 1, wheels: [0]}", "{type: ekf}", 9,
     ["plant.faults[0].wheels[0]"]),
    ("    - {type: supply_sag, u_max: 2,\n       start_s: 2, end_s: 1}", "{type: ekf}", 10,
     ["plant.faults[0].end_s: must be > start_s (2 s)"]),
    ("    - {type: supply_sag, u_max: 2, start_s: 1.0e+300}", "{type: ekf}", 9,
     ["plant.faults[0].start_s"]),
    ("    - {type: gyro_bias_step, bias: 0.1, start_s: 1}", "{type: ekf}\nfeedback: truth",
     9, ["plant.faults[0].type", "feedback: truth"]),
])
def test_yaml_errors_name_the_key_and_line(faults: str, estimator: str, line: int,
                                           words: list[str]) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_experiment(_yaml(faults, estimator), "f.yaml")
    text = str(exc.value)
    assert f"f.yaml:{line}:" in text, text
    for w in words:
        assert w in text, text


def test_each_fault_gets_a_metric_window_and_a_report_line(tmp_path: Path) -> None:
    p = tmp_path / "f.yaml"
    p.write_text(_yaml("    - {type: motor_gain, wheels: [3], factor: 0.2, start_s: 1, "
                       "end_s: 2}\n    - {type: gyro_bias_step, bias: 0.01, start_s: 3}"))
    exp = load_experiment(p)
    (t,) = exp.trials
    wins = {w.name: (w.start_s, w.end_s) for w in t.windows}
    assert wins["fault1-motor_gain"] == (1.0, 2.0)
    assert wins["fault2-gyro_bias_step"] == (3.0, None)
    r = subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "run", str(p), "--inprocess",
                        "--out", str(tmp_path / "out")], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    md = (tmp_path / "out" / "report.md").read_text()
    assert "fault1-motor_gain: wheels 3 torque x 0.2, 1-2 s" in md
    assert "| fault1-motor_gain |" in md


def test_a_dead_motor_costs_tracking_and_the_controller_recovers() -> None:
    """The circle with CSMC on truth feedback, wheel 1 dead (factor 0) from 3 s to 4 s.
    Measured (this test's first run): the healthy run's |e_x|, |e_y| stay below 0.08 mm
    after 3 s; with the fault they reach ~5 mm inside the window and are back below 0.2 mm
    from 5 s; |e_theta| peaks ~90 mrad and then decays. The bounds below sit between those
    numbers with a margin of 2-4x either way."""
    y = _yaml("").replace("duration_s: 4", "duration_s: 8").replace(
        "estimator: {type: ekf}", "feedback: truth")
    healthy = y.replace("  faults:\n\n", "")
    faulty = y.replace("  faults:\n", "  faults:\n    - {type: motor_gain, wheels: [1], "
                                      "factor: 0.0, start_s: 3, end_s: 4}")
    rf = run_trial_inprocess(parse_experiment(faulty, "f.yaml").trials[0])
    rh = run_trial_inprocess(parse_experiment(healthy, "h.yaml").trials[0])
    ef, eh = np.abs(rf.error()), np.abs(rh.error())
    t = rf.t

    def peak(e: np.ndarray, a: float, b: float) -> np.ndarray:
        return e[(t >= a) & (t < b)].max(axis=0)

    assert peak(eh, 3, 8)[:2].max() < 0.2e-3
    assert peak(ef, 3, 4)[:2].max() > 2e-3  # the fault shows
    assert peak(ef, 5, 8)[:2].max() < 0.5e-3  # x, y recovered
    assert peak(ef, 3, 5)[2] > 30e-3 > peak(eh, 3, 8)[2]
    assert peak(ef, 6, 8)[2] < peak(ef, 4, 5)[2]  # heading recovering


def test_faulted_trial_over_zenoh_equals_in_process(tmp_path: Path) -> None:
    """Lockstep over Zenoh (node processes) gives the in-process floats for a trial with
    every fault type (overlapping drop and delay): the faults are a function of trial time and of what
    passes through them, in the twin and the sensor models both runs share."""
    from mwomr_hil.experiment.manager import run_experiment_distributed
    p = tmp_path / "f.yaml"
    p.write_text(_yaml("    - {type: motor_gain, wheels: [2], factor: 0.4, start_s: 0.5, "
                       "end_s: 1.5}\n"
                       "    - {type: command_drop, start_s: 1.0, end_s: 1.3}\n"
                       "    - {type: command_delay, delay_s: 0.035, start_s: 1.2, end_s: 1.8}\n"
                       "    - {type: supply_sag, u_max: 1.0, start_s: 0.2, end_s: 0.6}\n"
                       "    - {type: gyro_bias_step, bias: 0.02, start_s: 0.7}\n"
                       "    - {type: sensor_blackout, sensor: lidar, start_s: 0.3, end_s: 0.9}\n"
                       "    - {type: encoder_stuck, wheels: [4], start_s: 1.6, end_s: 2.0}")
                 .replace("duration_s: 4", "duration_s: 2.5")
                 + f"robot_id: faults{abs(hash(str(tmp_path))) % 10 ** 6}\n")
    exp = load_experiment(p)
    (trial,) = exp.trials
    ref = run_trial_inprocess(trial)
    (res,), _ = run_experiment_distributed(exp, tmp_path / "dist", progress_bar=False)
    assert res.faulted is None, res.faulted
    for f in ("truth", "est", "u_cmd", "u"):
        a, b = getattr(ref, f), getattr(res, f)
        assert a.shape == b.shape, f
        assert np.array_equal(a, b), f
    # what the faults did: the twin node's final status = the in-process runner's meta.
    # By hand at 100 Hz: commands lost 1.0-1.3 s = 30 steps; supply sag 0.2-0.6 s = 40 steps;
    # the 10 Hz scans at 0.3 .. 0.8 s = 6 dropped; motor gain 0.5-1.5 s = 100 steps
    fc = ref.meta["fault_counters"]
    assert res.meta["fault_counters"] == fc
    assert (fc["fault.commands_lost"], fc["fault.supply_sag_steps"], fc["fault.lidar_dropped"],
            fc["fault.motor_gain_steps"]) == (30, 40, 6, 100)


def test_twin_behind_the_can_bridge_reports_fault_counters(tmp_path: Path) -> None:
    """plant.via: can (the twin behind the emulated motor board): the emulator node, named
    twin, reports what the faults did too. By hand: the board steps the twin once per physics
    step (1 kHz), so a 0.5 s supply sag is 500 steps; the 10 Hz scans at 0.3 .. 0.8 s are 6."""
    p = tmp_path / "vc.yaml"
    p.write_text(_yaml("    - {type: supply_sag, u_max: 2.0, start_s: 0.5, end_s: 1.0}\n"
                       "    - {type: sensor_blackout, sensor: lidar, start_s: 0.3, end_s: 0.9}")
                 .replace("duration_s: 4", "duration_s: 2").replace("  type: twin\n",
                                                                    "  type: twin\n  via: can\n")
                 + f"robot_id: vc{abs(hash(str(tmp_path))) % 10 ** 6}\n")
    r = subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "run", str(p), "--no-figures",
                        "--out", str(tmp_path / "out")], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    import json
    (t,) = json.loads((tmp_path / "out" / "report.json").read_text())["trials"]
    assert t["fault_counters"] == {"fault.supply_sag_steps": 500, "fault.lidar_dropped": 6}
