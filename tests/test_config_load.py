"""Experiment YAML loading and strict validation (mwomr_hil.experiment.config).

Every error must name file:line:col and the dotted key (architecture.md section 7; the
project rule "bad input gets a clear, specific error").
"""

from __future__ import annotations

import re
import textwrap
from pathlib import Path

import pytest

from mwomr_hil.experiment.config import ConfigError, load_experiment, parse_experiment
from mwomr_hil.model.params import PAPER

REPO = Path(__file__).resolve().parents[1]
SHIPPED = sorted((REPO / "experiments").glob("*.yaml"))

MINIMAL = """\
name: t
trajectory: {type: lemniscate}
controllers: [csmc]
"""


def errors_of(text: str) -> list[str]:
    with pytest.raises(ConfigError) as ei:
        parse_experiment(textwrap.dedent(text), "x.yaml")
    return ei.value.errors


def one_error(text: str) -> str:
    errs = errors_of(text)
    assert len(errs) == 1, errs
    return errs[0]


# ------------------------------------------------------------------ shipped files
@pytest.mark.parametrize("path", SHIPPED, ids=[p.name for p in SHIPPED])
def test_every_shipped_experiment_loads(path: Path) -> None:
    exp = load_experiment(path)
    assert exp.trials and exp.name
    for t in exp.trials:
        # rates: physics an integer multiple of control (config rule)
        assert (t.physics_rate_hz / t.control_rate_hz).is_integer()
        assert t.duration_s > 0


def test_shipped_files_are_the_papers_cases() -> None:
    names = {p.name for p in SHIPPED}
    assert {"paper_lemniscate.yaml", "paper_circle_saturation.yaml", "ci_smoke.yaml"} <= names
    case1 = load_experiment(REPO / "experiments/paper_lemniscate.yaml")
    # spec section 7, Case 1: four controllers on a lemniscate, start off the trajectory
    assert [t.controller.name for t in case1.trials] == ["csmc", "ntsmc", "nftsmc",
                                                         "bfanftsmc"]
    assert case1.trials[0].trajectory.kind == "lemniscate"
    assert any(v != 0 for v in case1.trials[0].trajectory.start_offset)
    assert case1.trials[0].duration_s == 60
    case2 = load_experiment(REPO / "experiments/paper_circle_saturation.yaml")
    # Case 2: BFANFTSMC vs MBFANFTSMC on a circle, u_max = 7 V
    assert [t.controller.name for t in case2.trials] == ["bfanftsmc", "mbfanftsmc"]
    assert case2.trials[0].plant.u_max == 7.0
    smoke = load_experiment(REPO / "experiments/ci_smoke.yaml")
    assert smoke.trials[0].duration_s == 5 and len(smoke.trials) == 2
    assert smoke.trials[0].gates is not None


def test_paper_parameter_warning_is_reported() -> None:
    # spec section 6.1: the paper's p/q = 5/3 > a/b = 7/5 violates its own condition
    exp = load_experiment(REPO / "experiments/paper_lemniscate.yaml")
    bf = next(t for t in exp.trials if t.controller.name == "bfanftsmc")
    assert any("p/q" in w and "a/b" in w for w in bf.warnings)
    assert any(w.startswith("bfanftsmc:") for w in exp.warnings)


# ------------------------------------------------------------------ a full, valid file
def test_full_file_builds_every_field() -> None:
    exp = parse_experiment(textwrap.dedent("""\
        name: full
        description: all keys
        paper_table: 2
        robot: {params: paper, Km: 0.8}
        trajectory: {type: circle, radius_m: 0.4, period_s: 25, phase: 0.1, center: [1, 2],
                     heading: {offset: 0.2, amplitude: 0.1, omega: 0.5, phase: 0.3},
                     start_offset: [0.01, -0.02, 0.03]}
        controllers:
          - csmc
          - {name: bfanftsmc, params: {eps: [0.02, 0.02, 0.1], rho: 0.5},
             options: {linear_zone: true, barrier_kappa: 0.05}, label: "BF+fixes"}
        control_rate_hz: 50
        physics_rate_hz: 500
        duration_s: 12.5
        mode: realtime
        nodes: external
        feedback: truth
        plant: {type: twin, via: can, mismatch: {J_scale: 1.1, b_scale: [1, 1.1, 0.9, 1],
                Km_scale: 0.95}, u_max: 6, seed: 4, initial_omega: 1.5,
                disturbances: [{type: square, amplitude: [0.1, 0, 0, 0.1], frequency_hz: 1,
                                duty: 0.3, wheels: [1, 4]},
                               {type: random, bound: 0.01, hold_s: 0.2, seed: 9}],
                sensors: {imu: {gyro_noise_density: 0.01}}}
        estimator: {type: ekf, history_s: 0.3}
        windows: [{name: steady, start_s: 5, end_s: 12}]
        pass: {after_s: 2, maxe: {x: 0.03}, rmse: {theta: 0.1}}
        timeouts: {lockstep_s: 1.5, deadman_s: 0.2, startup_s: 10}
        robot_id: bot_7
        """), "full.yaml")
    assert exp.name == "full" and exp.description == "all keys" and exp.nodes == "external"
    assert exp.raw["paper_table"] == 2
    assert [t.name for t in exp.trials] == ["csmc", "BF+fixes"]
    t = exp.trials[1]
    assert t.robot == PAPER.with_(Km=0.8)
    tr = t.trajectory
    assert (tr.kind, tr.radius_m, tr.period_s, tr.phase, tr.center) == ("circle", 0.4, 25.0,
                                                                        0.1, (1.0, 2.0))
    assert (tr.heading.offset, tr.heading.amplitude, tr.heading.omega, tr.heading.phase) == \
        (0.2, 0.1, 0.5, 0.3)
    assert tr.start_offset == (0.01, -0.02, 0.03)
    c = t.controller
    assert (c.name, c.label) == ("bfanftsmc", "BF+fixes")
    assert c.params == {"eps": (0.02, 0.02, 0.1), "rho": 0.5}
    assert c.options == {"linear_zone": True, "barrier_kappa": 0.05}
    assert (t.control_rate_hz, t.physics_rate_hz, t.duration_s) == (50.0, 500.0, 12.5)
    assert (t.mode, t.feedback, t.robot_id) == ("realtime", "truth", "bot_7")
    p = t.plant
    assert (p.type, p.via, p.u_max, p.seed) == ("twin", "can", 6.0, 4)
    assert p.J_scale == (1.1,) * 4 and p.b_scale == (1.0, 1.1, 0.9, 1.0)
    assert p.Km_scale == (0.95,) * 4 and p.initial_omega == (1.5,) * 4
    assert p.disturbances[0] == {"type": "square", "amplitude": (0.1, 0.0, 0.0, 0.1),
                                 "frequency_hz": 1.0, "duty": 0.3, "wheels": (1, 4)}
    assert p.disturbances[1]["seed"] == 9 and p.sensors == {"imu": {"gyro_noise_density": 0.01}}
    assert t.estimator == {"type": "ekf", "history_s": 0.3}
    assert [(w.name, w.start_s, w.end_s) for w in t.windows] == [("steady", 5.0, 12.0)]
    assert t.gates is not None and t.gates.after_s == 2.0
    assert t.gates.maxe == {"x": 0.03} and t.gates.rmse == {"theta": 0.1}
    assert t.timeouts == {"lockstep_s": 1.5, "deadman_s": 0.2, "startup_s": 10.0}


def test_defaults_of_a_minimal_file() -> None:
    exp = parse_experiment(MINIMAL, "m.yaml")
    t = exp.trials[0]
    assert (t.control_rate_hz, t.physics_rate_hz, t.duration_s) == (100.0, 1000.0, 60.0)
    assert t.robot == PAPER and t.gates is None and t.windows[0].name == "whole"
    assert t.controller.params == {} and t.feedback == "estimate"


def test_exponent_written_1e_3_is_a_number() -> None:
    # YAML 1.1 reads 1e-3 (no dot) as a string; the loader accepts it as a number
    exp = parse_experiment(MINIMAL + "plant: {disturbances: [{type: constant, value: 1e-3}]}\n")
    assert exp.trials[0].plant.disturbances[0]["value"] == pytest.approx(1e-3)


# ------------------------------------------------------------------ unknown keys
def test_misspelt_key_names_line_column_and_suggestion() -> None:
    err = one_error("""\
        name: t
        controllers: [csmc]
        trajectory:
          type: lemniscate
          perod_s: 40
        """)
    # "perod_s" is on line 5, column 3 of the file
    assert err.startswith("x.yaml:5:3: trajectory.perod_s: unknown key")
    assert "did you mean 'period_s'?" in err


def test_unknown_top_level_key() -> None:
    err = one_error(MINIMAL + "control_rate: 100\n")
    assert err.startswith("x.yaml:4:1: control_rate: unknown key")
    assert "did you mean 'control_rate_hz'?" in err


def test_parameter_of_another_controller() -> None:
    err = one_error("""\
        name: t
        trajectory: {type: lemniscate}
        controllers:
          - {name: bfanftsmc, params: {K: 1}}
        """)
    assert "x.yaml:4:32: controllers[0].params.K: unknown key for bfanftsmc" in err
    assert "a parameter of csmc, ntsmc, nftsmc" in err


def test_disturbance_keys_depend_on_type() -> None:
    errs = errors_of(MINIMAL + textwrap.dedent("""\
        plant:
          disturbances:
            - {type: bump, amplitude: 1, start_s: 1, duration_s: 1, frequency_hz: 2}
            - {type: sinusoid, amplitude: 1}
            - {type: random, bound: 1, hold_s: 0.1, wheels: [1, 1]}
        """))
    assert any(e.startswith("x.yaml:6:61: plant.disturbances[0].frequency_hz: unknown key for "
                            "disturbance type 'bump'") for e in errs), errs
    assert any("plant.disturbances[1].frequency_hz: missing required key" in e for e in errs)
    assert any("plant.disturbances[2].wheels: wheel numbers must be distinct" in e
               for e in errs)
    assert len(errs) == 3


def test_duplicate_key() -> None:
    err = one_error(MINIMAL + "duration_s: 5\nduration_s: 6\n")
    assert err.startswith("x.yaml:5:1: duration_s: duplicate key (first given at line 4)")


# ------------------------------------------------------------------ wrong types
@pytest.mark.parametrize("line, key, expect", [
    ("duration_s: long", "duration_s", "expected a number, got a string ('long')"),
    ("control_rate_hz: [100]", "control_rate_hz", "expected a number, got a list"),
    ("mode: 3", "mode", "expected a string, got an integer ('3')"),
    ("plant: {seed: 1.5}", "plant.seed", "expected an integer, got 1.5"),
    ("estimator: 3", "estimator", "expected a mapping"),
    ("windows: {name: a}", "windows", "expected a list, got a mapping"),
    ("robot: {R: true}", "robot.R", "expected a number, got a boolean"),
])
def test_wrong_type(line: str, key: str, expect: str) -> None:
    err = one_error(MINIMAL + line + "\n")
    assert re.match(rf"x\.yaml:4:\d+: {re.escape(key)}: ", err), err
    assert expect in err


def test_wrong_vector_lengths_both_reported() -> None:
    errs = errors_of("""\
        name: t
        trajectory: {type: lemniscate, start_offset: [0.1, 0.2]}
        controllers: [{name: csmc, params: {K: [1, 2]}}]
        """)
    assert errs[0].startswith("x.yaml:2:46: trajectory.start_offset: expected a list of 3 "
                              "values")
    assert errs[1] == ("x.yaml:3:40: controllers[0].params.K: expected a list of 3 values per "
                       "axis (x, y, theta) (or one number for all), got 2")


# ------------------------------------------------------------------ out of range
@pytest.mark.parametrize("extra, key, expect", [
    ("control_rate_hz: 0", "control_rate_hz", "must be >= 1 [Hz], got 0"),
    ("duration_s: -1", "duration_s", "must be > 0 [s], got -1"),
    ("physics_rate_hz: 250", "physics_rate_hz",
     "physics_rate_hz (250 Hz) must be an integer multiple of control_rate_hz (100 Hz)"),
    ("robot: {J0: 0}", "robot.J0", "must be > 0 [kg m^2], got 0"),
    ("plant: {u_max: -7}", "plant.u_max", "must be > 0 [V], got -7"),
    ("duration_s: .inf", "duration_s", "must be finite"),
    ("pass: {after_s: 70, maxe: {x: 0.03}}", "pass.after_s",
     "after_s (70 s) must be before the end of the trial (duration_s = 60)"),
])
def test_out_of_range(extra: str, key: str, expect: str) -> None:
    err = one_error(MINIMAL + extra + "\n")
    assert f": {key}: " in err and expect in err, err
    assert err.startswith("x.yaml:4:")


def test_control_period_behind_the_bridge_must_be_whole_microseconds() -> None:
    # 300 Hz: 3333333 ns; the MCU clock counts us (mcu_emulator_node.prepare_trial refused it
    # only at run time). Direct twins take any rate.
    err = one_error(MINIMAL + "control_rate_hz: 300\nphysics_rate_hz: 900\nplant: {via: can}\n")
    assert err.startswith("x.yaml:4:18: control_rate_hz: ") and "3333333 ns" in err, err
    assert "not a whole number of microseconds" in err and "250" in err
    parse_experiment(MINIMAL + "control_rate_hz: 300\nphysics_rate_hz: 900\n", "x.yaml")
    parse_experiment(MINIMAL + "control_rate_hz: 250\nplant: {via: serial}\n", "x.yaml")


def test_bridge_deadman_must_outlast_the_command_hold() -> None:
    # review finding: check accepted deadman_s: 0.01, the bridge then refused it (hold_s =
    # 20 ms, bridge/core.py) and the trial faulted after startup_s naming no reason
    err = one_error(MINIMAL + "plant: {via: can, bridge: {deadman_s: 0.01}}\n")
    assert err.startswith("x.yaml:4:39: plant.bridge.deadman_s: 0.01 s must be longer than "
                          "the bridge's 20 ms command hold"), err
    parse_experiment(MINIMAL + "plant: {via: can, bridge: {deadman_s: 0.03}}\n", "x.yaml")


def test_unknown_trajectory_type_and_controller_name() -> None:
    errs = errors_of("""\
        name: t
        trajectory: {type: lemnisacte}
        controllers: [csmc, bfansftmc]
        """)
    assert errs[0].startswith("x.yaml:2:20: trajectory.type: unknown value 'lemnisacte' "
                              "(did you mean 'lemniscate'?)")
    assert errs[1].startswith("x.yaml:3:21: controllers[1]: unknown value 'bfansftmc' "
                              "(did you mean 'bfanftsmc'?); choose one of csmc, ntsmc, nftsmc, "
                              "bfanftsmc, mbfanftsmc")


def test_parameter_checker_errors_carry_the_controllers_line() -> None:
    # p = 4 is even: sig(.)^(p/q) needs odd p, q (spec 5.1); the controllers' checker says so
    err = one_error("""\
        name: t
        trajectory: {type: lemniscate}
        controllers:
          - csmc
          - {name: nftsmc, params: {p: 4}}
        """)
    assert err.startswith("x.yaml:5:5: controllers[1]: nftsmc: parameter p = 4 must be a "
                          "positive odd integer")


def test_all_errors_are_collected_in_line_order() -> None:
    errs = errors_of("""\
        name: t
        trajectory: {type: lemniscate, size_m: -1}
        controllers: [csmc]
        duration_s: 0
        mode: fast
        robot_id: "a/b"
        """)
    assert [e.split(":")[1] for e in errs] == ["2", "4", "5", "6"]


def test_duplicate_trial_names_need_a_label() -> None:
    err = one_error("""\
        name: t
        trajectory: {type: lemniscate}
        controllers: [csmc, {name: csmc, params: {K: 2}}]
        """)
    assert "controllers[1]: duplicate trial name 'csmc' (also controllers[0]): give one a " \
           "'label'" in err


# ------------------------------------------------------------------ not an experiment at all
def test_empty_file(tmp_path: Path) -> None:
    p = tmp_path / "e.yaml"
    p.write_text("# nothing\n")
    with pytest.raises(ConfigError, match=r"e\.yaml: the file is empty"):
        load_experiment(p)


def test_not_yaml(tmp_path: Path) -> None:
    p = tmp_path / "bad.yaml"
    p.write_text("name: t\ntrajectory: {type: [lemniscate\ncontrollers: [csmc]\n")
    with pytest.raises(ConfigError) as ei:
        load_experiment(p)
    assert re.match(rf"{re.escape(str(p))}:\d+:\d+: not valid YAML: ", str(ei.value))


def test_not_a_mapping_binary_and_missing(tmp_path: Path) -> None:
    p = tmp_path / "list.yaml"
    p.write_text("- a\n- b\n")
    with pytest.raises(ConfigError, match=r"list\.yaml:1:1: an experiment file must be a "
                                          r"mapping"):
        load_experiment(p)
    b = tmp_path / "bin.yaml"
    b.write_bytes(b"name: \xff\xfe\n")
    with pytest.raises(ConfigError, match=r"bin\.yaml: not a text \(UTF-8\) file"):
        load_experiment(b)
    with pytest.raises(ConfigError, match=r"nope\.yaml: cannot read: No such file"):
        load_experiment(tmp_path / "nope.yaml")


def test_missing_required_keys() -> None:
    errs = errors_of("description: hi\n")
    assert errs == ["x.yaml:1:1: name: missing required key",
                    "x.yaml:1:1: trajectory: missing required key",
                    "x.yaml:1:1: controllers: missing required key"]
