"""The free sections of an experiment YAML -- ``estimator``, ``plant.bridge``,
``plant.sensors`` -- are checked when the file is loaded (``mwomr-hil check`` / ``run``), by
their consumers' own validators, and every problem names ``file:line:col: key.path`` of the
key it is about (architecture.md section 7; the project rule "a bad YAML names file, key and
line"). Before, an unknown estimator type, options of the passthrough estimator and anything
under ``plant.bridge`` only failed once the trial ran, and errors inside the EKF's or the
sensors' sections carried the line of the section, not of the key.

Expected positions are computed from the YAML text itself (:func:`at`: the 1-based line and
column where the offending key or value starts, as PyYAML's marks give them).
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from mwomr_hil.bridge.settings import SettingsError, from_plant, plant_bridge_errors
from mwomr_hil.experiment.config import ConfigError, parse_experiment

REPO = Path(__file__).resolve().parents[1]

HEAD = """\
name: t
trajectory: {type: lemniscate}
controllers: [csmc]
"""


def errors_of(body: str) -> tuple[str, list[str]]:
    text = HEAD + textwrap.dedent(body)
    with pytest.raises(ConfigError) as ei:
        parse_experiment(text, "x.yaml")
    return text, ei.value.errors


def at(text: str, needle: str, after: str = "") -> str:
    """``x.yaml:LINE:COL`` of the first ``needle`` (after the first ``after``) in ``text``."""
    start = text.index(after) if after else 0
    i = text.index(needle, start)
    line = text.count("\n", 0, i) + 1
    col = i - (text.rfind("\n", 0, i) + 1) + 1
    return f"x.yaml:{line}:{col}"


def lines(errs: list[str]) -> list[int]:
    return [int(e.split(":")[1]) for e in errs]


# ------------------------------------------------------------------------------- estimator
def test_unknown_estimator_type_names_the_registry() -> None:
    text, errs = errors_of("""\
        estimator:
          type: kalman
        """)
    # choices: mwomr_hil.nodes.placeholder.ESTIMATORS, sorted
    assert errs == [f"{at(text, 'kalman')}: estimator.type: unknown value 'kalman'; "
                    f"choose one of ekf, odometry, passthrough"]
    assert at(text, "kalman").startswith("x.yaml:5:")


def test_misspelt_estimator_type_gets_a_suggestion() -> None:
    text, errs = errors_of("estimator: {type: passthru}\n")
    assert errs == [f"{at(text, 'passthru')}: estimator.type: unknown value 'passthru' "
                    f"(did you mean 'passthrough'?); choose one of ekf, odometry, passthrough"]


def test_passthrough_takes_no_options_each_at_its_line() -> None:
    text, errs = errors_of("""\
        feedback: estimate
        estimator:
          type: passthrough
          gain: 2
          history_s: 0.3
        """)
    what = "unknown key; the passthrough estimator takes no options (only 'type')"
    assert errs == [f"{at(text, k)}: estimator.{k}: {what}" for k in ("gain", "history_s")]
    assert lines(errs) == [7, 8]


def test_ekf_option_typo_carries_the_line_of_the_key_not_of_the_section() -> None:
    # EstimatorConfig.from_config validates (mwomr_hil.estimation.estimator); the load adds
    # the line: of the key for an unknown key, of the value for a bad value
    text, errs = errors_of("""\
        estimator:
          type: ekf
          histroy_s: 0.3
          lidar:
            localizer: {max_iterations: 20,
                        gate_mni: 0.03}
          odom: {enabled: 3}
        """)
    assert errs == [
        f"{at(text, 'histroy_s')}: estimator.histroy_s: unknown key (did you mean 'history_s'?)",
        f"{at(text, 'gate_mni')}: estimator.lidar.localizer.gate_mni: unknown key (did you "
        f"mean 'gate_min'?)",
        f"{at(text, '3}', after='enabled')}: estimator.odom.enabled: expected true or false, "
        f"got 3"]
    # lines 6, 9 (a continuation line of a flow mapping two levels down), 10; before: all
    # three at 5:3, where the estimator mapping starts
    assert lines(errs) == [6, 9, 10]


def test_estimator_not_in_the_check_table_is_built_once(monkeypatch: pytest.MonkeyPatch) -> None:
    # a registered estimator without an entry in ESTIMATOR_CHECKS: its constructor decides
    from mwomr_hil.nodes import placeholder

    class Picky:
        def __init__(self, robot: object, config: dict) -> None:
            if "gain" not in config:
                raise ValueError("estimator picky needs 'gain'")

    monkeypatch.setitem(placeholder.ESTIMATORS, "picky", Picky)
    text, errs = errors_of("estimator: {type: picky}\n")
    assert errs == ["x.yaml:4:12: estimator: estimator picky needs 'gain'"]
    parse_experiment(HEAD + "estimator: {type: picky, gain: 1}\n", "x.yaml")


# ------------------------------------------------------------------------------- plant.bridge
def test_plant_bridge_unknown_keys_at_their_lines() -> None:
    text, errs = errors_of("""\
        plant:
          type: twin
          via: can
          bridge:
            deadman: 0.1
            serial: {port: /tmp/mcu.pty, baud: 9600}
        """)
    allowed = "can, can_log, can_record, deadman_s, profile, serial, stamps, watchdog_s"
    assert errs == [
        f"{at(text, 'deadman')}: plant.bridge.deadman: unknown key (did you mean "
        f"'deadman_s'?); allowed: {allowed}",
        f"{at(text, 'baud')}: plant.bridge.serial.baud: unknown key (did you mean "
        f"'baudrate'?); allowed: baudrate, port"]
    assert lines(errs) == [8, 9]


def test_plant_bridge_bad_values_at_their_lines() -> None:
    text, errs = errors_of("""\
        plant:
          via: serial
          bridge:
            stamps: mc
            deadman_s: -0.1
            serial:
              baudrate: 9.5
            can: {interface: socketcann, port: 70000}
            can_log: run.xyz
            profile: paper_robott
        """)
    p = "plant.bridge"
    expect = {
        f"{at(text, 'mc', after='stamps')}: {p}.stamps: expected host or mcu, got 'mc'",
        f"{at(text, '-0.1')}: {p}.deadman_s: expected a finite number > 0, got -0.1",
        f"{at(text, '9.5')}: {p}.serial.baudrate: expected an integer > 0, got 9.5",
        f"{at(text, '70000')}: {p}.can.port: expected an integer 1..65535, got 70000",
    }
    assert expect <= set(errs), errs
    by_key = {e.split(": ")[1]: e for e in errs}
    assert by_key[f"{p}.can.interface"].startswith(
        f"{at(text, 'socketcann')}: {p}.can.interface: python-can has no interface "
        f"'socketcann' (did you mean 'socketcan'?); choose one of ")
    assert by_key[f"{p}.can_log"].startswith(
        f"{at(text, 'run.xyz')}: {p}.can_log: python-can cannot write 'run.xyz'")
    assert by_key[f"{p}.profile"].startswith(
        f"{at(text, 'paper_robott')}: {p}.profile: driver profile 'paper_robott' not found")
    assert "available: ['flipped_rollers', 'mirrored_motors', 'paper_robot']" in \
        by_key[f"{p}.profile"]
    assert len(errs) == 7, errs
    assert at(text, "mc", after="stamps").startswith("x.yaml:7:")


def test_plant_bridge_is_checked_with_via_direct_too() -> None:
    # a typo is a typo even while the bridge is switched off
    text, errs = errors_of("plant: {via: direct, bridge: {watchdog: 0.2}}\n")
    assert errs == [f"{at(text, 'watchdog')}: plant.bridge.watchdog: unknown key (did you mean "
                    f"'watchdog_s'?); allowed: can, can_log, can_record, deadman_s, profile, "
                    f"serial, stamps, watchdog_s"]


def test_full_bridge_section_loads_and_is_what_the_run_uses() -> None:
    exp = parse_experiment(HEAD + textwrap.dedent("""\
        plant:
          via: can
          bridge:
            profile: mirrored_motors
            deadman_s: 0.05
            watchdog_s: 0.3
            stamps: host
            can: {interface: udp_multicast, channel: 239.74.163.2, port: 43113,
                  bitrate: 500000, receive_own_messages: false}
            serial: {port: /tmp/mcu.pty, baudrate: 115200}
            can_log: run.asc.gz
        """), "x.yaml")
    s = from_plant(exp.trials[0].plant.via, exp.trials[0].plant.bridge)
    assert (s.profile, s.deadman_s, s.watchdog_s, s.stamps) == ("mirrored_motors", 0.05, 0.3,
                                                                "host")
    assert s.can == {"interface": "udp_multicast", "channel": "239.74.163.2", "port": 43113,
                     "bitrate": 500000, "receive_own_messages": False}
    assert (s.serial_port, s.baudrate, s.can_log) == ("/tmp/mcu.pty", 115200, "run.asc.gz")


@pytest.mark.parametrize("bridge", [
    {"deadman": 1}, {"serial": {"baud": 1}}, {"can": 3}, {"serial": "a"}, {"stamps": "x"},
    {"deadman_s": 0}, {"watchdog_s": float("nan")}, {"serial": {"baudrate": "fast"}},
    {"deadman_s": True},
])
def test_what_from_plant_rejects_the_load_time_check_rejects(bridge: dict) -> None:
    # from_plant is what the run calls; the load-time check must never let through what it
    # rejects (config.py also calls from_plant after a clean check, as a backstop)
    with pytest.raises(SettingsError):
        from_plant("can", bridge)
    assert plant_bridge_errors(bridge)


# ------------------------------------------------------------------------------- plant.sensors
def test_sensor_errors_at_the_line_of_the_key() -> None:
    text, errs = errors_of("""\
        plant:
          sensors:
            lidar:
              beam: 30
            encoders: {counts_per_rev: -3}
            map: {walls: {type: rectangl}}
        """)
    assert f"{at(text, 'beam')}: plant.sensors.lidar.beam: unknown key (did you mean " \
           f"'beams'?)" in errs
    assert f"{at(text, '-3')}: plant.sensors.encoders.counts_per_rev: must be >= 1" in errs
    # before: all three at 6:5, where the plant.sensors mapping starts
    assert lines(errs) == [7, 8, 9]
    # the EKF (the default estimator) reads the same map: its error is reported once (it
    # was reported twice before)
    wall = [e for e in errs if "plant.sensors.map.walls.type" in e]
    assert wall == [f"{at(text, 'rectangl')}: plant.sensors.map.walls.type: 'rectangl' is not "
                    f"one of rectangle, polygon"], errs
    assert len(errs) == 3, errs


def test_duplicate_key_and_recursive_alias_inside_a_free_section() -> None:
    text, errs = errors_of("""\
        plant:
          sensors:
            imu: {rate_hz: 100, rate_hz: 200}
        estimator: &e
          type: ekf
          lidar: [*e]
        """)
    assert f"{at(text, 'rate_hz', after='100')}: plant.sensors.imu.rate_hz: duplicate key " \
           f"(first given at line 6)" in errs
    assert any(e.startswith(f"{at(text, '&e')}: estimator: cannot read mapping") for e in errs)
    assert len(errs) == 2, errs


# ------------------------------------------------------------------------------- all at once
def test_every_section_and_the_schema_errors_come_together_in_line_order() -> None:
    text, errs = errors_of("""\
        duration_s: -1
        plant:
          bridge: {stamp: mcu}
          sensors: {imu: {rate: 100}}
        estimator: {type: kalman}
        """)
    assert [e.split(": ")[1] for e in errs] == ["duration_s", "plant.bridge.stamp",
                                                "plant.sensors.imu.rate", "estimator.type"]
    assert [e.split(": ")[0] for e in errs] == [at(text, "-1"), at(text, "stamp"),
                                                at(text, "rate"), at(text, "kalman")]


def test_check_command_exits_2_with_the_lines(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    text = HEAD + textwrap.dedent("""\
        plant:
          via: can
          bridge:
            deadman: 0.1
        estimator:
          type: passthrough
          gain: 2
        """)
    bad.write_text(text)
    p = subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "check", str(bad)], cwd=REPO,
                       capture_output=True, text=True, timeout=300)  # guards a hang only
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert f"{bad}:7:5: plant.bridge.deadman: unknown key (did you mean 'deadman_s'?)" \
        in p.stderr
    assert f"{bad}:10:3: estimator.gain: unknown key; the passthrough estimator takes no " \
           f"options" in p.stderr
    assert f"{bad}: INVALID (2 problems)" in p.stderr and "Traceback" not in p.stderr


def test_timeouts_stall_s_is_settable() -> None:
    """docs/architecture.md: a trial faults when nothing progresses for timeouts.stall_s
    (default 10 s, nodes.trials.TIMEOUTS); the YAML accepts it and the manager reads it."""
    from mwomr_hil.experiment.config import parse_experiment
    from mwomr_hil.nodes.trials import timeout
    y = ("name: st\ntrajectory: {type: circle, radius_m: 0.5, period_s: 20}\n"
         "controllers: [csmc]\nduration_s: 2\ntimeouts: {stall_s: 3}\n")
    (t,) = parse_experiment(y, "st.yaml").trials
    assert timeout(t, "stall_s") == 3.0
    (t,) = parse_experiment(y.replace("timeouts: {stall_s: 3}\n", ""), "st.yaml").trials
    assert timeout(t, "stall_s") == 10.0


def test_exponent_numbers_are_numbers_in_the_free_sections_too() -> None:
    # YAML 1.1 (PyYAML) reads 1e-4 and 6e0 (no dot) as strings; the schema accepted them but
    # the sensor and estimator sections said "expected a number, got '1e-4'" (a reviewer's
    # report) although 1e-4 is accel_bias_walk's own default. YAML 1.2 reads them as floats.
    exp = parse_experiment(HEAD + textwrap.dedent("""\
        robot: {Km: 8e-1}
        plant:
          sensors:
            imu: {accel_bias_walk: 2e-4, gyro_noise_density: 1.0e-3}
        estimator: {type: ekf, odom: {consistency_gate: 6e0}}
        """), "x.yaml")
    tr = exp.trials[0]
    assert tr.plant.sensors["imu"] == {"accel_bias_walk": 2e-4, "gyro_noise_density": 1e-3}
    assert tr.estimator["odom"]["consistency_gate"] == 6.0
    assert isinstance(tr.estimator["odom"]["consistency_gate"], float)
    # still strings: a quoted number, and words; ints stay ints
    from mwomr_hil.yaml12 import safe_load
    assert safe_load("a: '1e-4'\nb: 12\nc: 1e\nd: -2E+3\ne: .5e1") == \
        {"a": "1e-4", "b": 12, "c": "1e", "d": -2000.0, "e": 5.0}


def test_a_truncated_key_is_suggested_by_its_prefix() -> None:
    # difflib alone proposed 'gyro_lsb' for 'gyro_nois' (shorter, so a higher ratio)
    text, errs = errors_of("""\
        plant:
          sensors:
            imu: {gyro_nois: 1e-3}
        """)
    assert errs == [f"{at(text, 'gyro_nois')}: plant.sensors.imu.gyro_nois: unknown key "
                    f"(did you mean 'gyro_noise_density'?)"]
    from mwomr_hil.hints import closest
    assert closest("perod_s", ["period_s", "size_m"]) == "period_s"  # difflib, as before
    assert closest("gy", ["gyro_lsb", "gyro_noise_density"]) is None  # too short to tell
    assert closest("gyro", ["gyro_lsb", "gyro_noise_density"]) in ("gyro_lsb",
                                                                   "gyro_noise_density")


@pytest.mark.parametrize("depth", [3000, 20000])
def test_absurdly_deep_nesting_is_a_config_error_not_a_traceback(depth: int) -> None:
    # before: RecursionError out of PyYAML's composer (20000) or the schema's checks (3000)
    text = HEAD + "description: " + "[" * depth + "]" * depth + "\n"
    with pytest.raises(ConfigError) as ei:
        parse_experiment(text, "x.yaml")
    assert ei.value.errors == ["x.yaml: nested too deeply to read (lists or mappings inside "
                               "each other thousands of levels deep); an experiment needs a "
                               "few levels at most"]


def test_a_self_intersecting_polygon_is_not_taken_for_a_degenerate_one() -> None:
    # a bow-tie's signed (shoelace) area is 0, yet its edges are a real obstacle (a review)
    exp = parse_experiment(HEAD + "plant: {sensors: {map: {obstacles: [{type: polygon, "
                           "points: [[0, 0], [1, 1], [1, 0], [0, 1]]}]}}}\n", "x.yaml")
    assert exp.trials


def test_a_number_where_a_name_goes_says_to_quote_it() -> None:
    # 6e3 is a number in YAML 1.2 (mwomr_hil.yaml12), so `name: 6e3` is one too
    text = HEAD.replace("name: t", "name: 6e3")
    with pytest.raises(ConfigError) as ei:
        parse_experiment(text, "x.yaml")
    assert "name: expected a string, got a number ('6e3') (to use it as a name, quote it: " \
           "'6e3')" in ei.value.errors[0], ei.value.errors


@pytest.mark.parametrize("points", [[[0, 0], [0, 0], [0, 0]], [[0, 0], [1, 1], [2, 2]]])
def test_a_polygon_without_area_is_refused(points: list) -> None:
    # before: accepted, and the walls of a room that encloses nothing were ray-cast
    for section in ("walls: {type: polygon, points: %s}" % points,
                    "obstacles: [{type: polygon, points: %s}]" % points):
        text, errs = errors_of(f"""\
            plant:
              sensors:
                map: {{{section}}}
            """)
        key = "walls" if section.startswith("walls") else "obstacles[0]"
        assert [e.split(": ", 1)[1] for e in errs] == [
            f"plant.sensors.map.{key}.points: the polygon encloses no area (its corners are "
            f"repeated or on one line): give >= 3 corners that are not collinear"], errs


def test_a_reference_outside_the_room_or_through_an_obstacle_is_warned_about() -> None:
    # the circle (radius 0.5 m about the origin, starting at (0.5, 0)) against a room at
    # x, y in [5, 6] (so every sample is outside) and a 0.3 m box centred on the start
    # point: the path is inside the box while |y| < 0.15 near x = 0.5, i.e. for
    # asin(0.15 / 0.5) / pi = 9.7 % of each turn, i.e. "10%"
    exp = parse_experiment(HEAD.replace("{type: lemniscate}", "{type: circle, radius_m: 0.5, "
                                        "period_s: 20}") + textwrap.dedent("""\
        duration_s: 20
        plant:
          sensors:
            map:
              walls: {type: rectangle, x_min: 5, x_max: 6, y_min: 5, y_max: 6}
              obstacles: [{type: box, center: [0.5, 0], size: [0.3, 0.3]}]
        """), "x.yaml")
    mw = [w for w in exp.warnings if "plant.sensors.map" in w]
    assert len(mw) == 3, exp.warnings
    assert "outside the room's walls (plant.sensors.map.walls) for 100% of the trial, first " \
           "at t = 0.00 s, (x, y) = (0.50, 0.00) m" in mw[1]
    assert "inside an obstacle (plant.sensors.map.obstacles) for 10% of the trial" in mw[2]
    assert mw[0].startswith("trajectory: the robot starts at (x, y) = (0.50, 0.00) m")
    # the default room holds the default lemniscate: no such warning; nor with ideal sensors
    assert not [w for w in parse_experiment(HEAD, "x.yaml").warnings if "map" in w]
    ideal = parse_experiment(HEAD + "estimator: {type: passthrough}\nplant: {sensors: {map: "
                             "{walls: {type: rectangle, x_min: 5, x_max: 6, y_min: 5, "
                             "y_max: 6}}}}\n", "x.yaml")
    assert not [w for w in ideal.warnings if "map" in w]


def test_faults_that_cannot_act_are_refused() -> None:
    # a supply sag to 9 V under a 7 V actuator limit changed nothing (faults.py takes the
    # min) yet the report listed it; a delay of 1e300 s overflowed int(round(delay * 1e9))
    # when the trial ran (OverflowError, exit 1) though `check` had passed it
    text, errs = errors_of("""\
        duration_s: 5
        plant:
          u_max: 7
          faults:
            - {type: supply_sag, u_max: 9, start_s: 1}
            - {type: command_delay, delay_s: 1e300, start_s: 1}
            - {type: supply_sag, u_max: 6.5, start_s: 1}
        """)
    assert errs == [
        f"{at(text, '9, start_s')}: plant.faults[0].u_max: 9 V is not below the actuator limit "
        f"(u_max = 7 V): the sag would change nothing; give a value < 7",
        f"{at(text, '1e300')}: plant.faults[1].delay_s: 1e+300 s is not shorter than the trial "
        f"(duration_s = 5): no command would arrive; give a shorter delay"]


@pytest.mark.parametrize("body, message", [
    # each was accepted by check and then failed inside the trial (exit 1): OverflowError in
    # the estimator at 0.001 Hz, NaN from the twin's state with 1e308 N m or a 1e308 gain
    ("control_rate_hz: 0.001\nphysics_rate_hz: 1\n",
     "control_rate_hz: must be >= 1 [Hz], got 0.001"),
    ("physics_rate_hz: 2e6\n", "physics_rate_hz: must be <= 1e+06 [Hz], got 2e+06"),
    ("plant: {disturbances: [{type: constant, value: 1e308}]}\n",
     "plant.disturbances[0].value: must be <= 1000 [N m], got 1e+308"),
    ("plant: {faults: [{type: motor_gain, factor: 1e308, start_s: 1}]}\n",
     "plant.faults[0].factor: must be <= 10, got 1e+308"),
    # 1e12 s (31700 years) at 1 kHz ran, growing its per-step lists until stopped
    # accepted by the schema, then refused by every runner (the trial faulted)
    ("plant: {type: hardware}\n", "plant.type: unknown value 'hardware'; choose one of twin"),
    ("duration_s: 1e12\n", "duration_s: duration_s (1e+12 s) at physics_rate_hz (1000 Hz) is "
                           "1e+15 physics steps, more than 1e+09 (~12 days at 1 kHz): shorten "
                           "the trial"),
])
def test_values_no_trial_can_run_are_refused_at_load(body: str, message: str) -> None:
    text, errs = errors_of(body)
    assert [e.split(": ", 1)[1] for e in errs] == [message], errs
