"""report.json contract (architecture.md section 8), report.md tables in mm / deg, figures,
exit status. Uses hand-built TrialResults whose metrics are computed by hand below."""

from __future__ import annotations

import json
import math
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from mwomr_hil.experiment.config import parse_experiment
from mwomr_hil.experiment.report import PAPER_TABLES, build_report, exit_status, fmt_axis
from mwomr_hil.experiment.result import TrialResult

#: architecture.md section 8, as a JSON Schema (extra keys allowed)
AXIS = {"type": "object", "required": ["rmse", "maxe"],
        "properties": {"rmse": {"type": ["number", "null"]},
                       "maxe": {"type": ["number", "null"]}}}
CONTRACT = {
    "type": "object",
    "required": ["experiment", "trials"],
    "properties": {
        "experiment": {"type": "string"},
        "trials": {"type": "array", "items": {
            "type": "object",
            "required": ["name", "controller", "trajectory", "samples", "duration_s",
                         "metrics", "passed", "mcap"],
            "properties": {
                "name": {"type": "string"}, "controller": {"type": "string"},
                "trajectory": {"type": "string"}, "samples": {"type": "integer"},
                "duration_s": {"type": "number"},
                "metrics": {"type": "object", "required": ["x", "y", "theta", "u"],
                            "properties": {
                                "x": AXIS, "y": AXIS, "theta": AXIS,
                                "u": {"type": "object",
                                      "required": ["max_abs", "tv", "saturated_fraction"]}}},
                "passed": {"type": ["boolean", "null"]},
                "mcap": {"type": ["string", "null"]},
            }}},
    },
}

YAML = """\
name: fake
paper_table: {table}
trajectory: {{type: hold}}
controllers: [csmc, bfanftsmc]
control_rate_hz: 100
duration_s: 0.04
windows: [{{name: late, start_s: 0.02}}]
{gates}
"""


def fake_result(name: str, controller: str, faulted: str | None = None) -> TrialResult:
    """N = 4 samples, Ts = 0.01 s, reference at rest at the origin.

    Errors (truth - ref): x = [1, -2, 3, 0] mm, y = 10 mm throughout,
    theta = [0.01, -0.02, 0, 0] rad (the last two written as 2 pi away: wrapped to 0).
    """
    t = np.arange(4) * 0.01
    truth = np.zeros((4, 3))
    truth[:, 0] = [0.001, -0.002, 0.003, 0.0]
    truth[:, 1] = 0.010
    truth[:, 2] = [0.01, -0.02, 2 * math.pi, -2 * math.pi]
    u = np.zeros((4, 4))
    u[:, 3] = [1.0, -1.0, 7.0, 7.0]
    u_cmd = u.copy()
    u_cmd[2, 3] = 9.0  # commands 9 V and 7 V: 2 of the 16 (sample, wheel) pairs at |u| >= 7 V
    z3 = np.zeros((4, 3))
    return TrialResult(name=name, controller=controller, t=t, truth=truth, ref=z3.copy(),
                       ref_v=z3.copy(), est=truth.copy(), u_cmd=u_cmd, u=u, s=z3.copy(),
                       k_hat=np.ones((4, 3)), phase=np.ones((4, 3), dtype=int), u_max=7.0,
                       faulted=faulted)


def make(tmp_path: Path, table: str = "2", gates: str = "", faulted: bool = False,
         figures: bool = False) -> tuple[dict, str, list[TrialResult]]:
    exp = parse_experiment(YAML.format(table=table, gates=gates), "fake.yaml")
    results = [fake_result("csmc", "csmc"),
               fake_result("bfanftsmc", "bfanftsmc", "controller raised" if faulted else None)]
    rep = build_report(exp, list(exp.trials), results, tmp_path, ["a.mcap", None],
                       figures=figures)
    return rep, (tmp_path / "report.md").read_text(), results


def test_report_json_matches_the_contract(tmp_path: Path) -> None:
    rep, _, _ = make(tmp_path)
    on_disk = json.loads((tmp_path / "report.json").read_text())
    assert on_disk == rep
    jsonschema.validate(on_disk, CONTRACT)
    t0 = on_disk["trials"][0]
    assert (t0["name"], t0["controller"], t0["trajectory"]) == ("csmc", "csmc", "hold")
    assert t0["samples"] == 4 and t0["duration_s"] == pytest.approx(0.04)
    assert t0["mcap"] == "a.mcap" and on_disk["trials"][1]["mcap"] is None
    assert t0["passed"] is None  # no gates


def test_metrics_in_si_units(tmp_path: Path) -> None:
    rep, _, _ = make(tmp_path)
    m = rep["trials"][0]["metrics"]
    # x: RMSE = sqrt((1 + 4 + 9 + 0) / 4) mm = sqrt(3.5) mm; MAXE = 3 mm
    assert m["x"]["rmse"] == pytest.approx(math.sqrt(3.5) * 1e-3, rel=1e-12)
    assert m["x"]["maxe"] == pytest.approx(3e-3, rel=1e-12)
    assert m["y"]["rmse"] == pytest.approx(0.010, rel=1e-12)
    # theta: errors wrap to [0.01, -0.02, 0, 0]: RMSE = sqrt(5e-4 / 4) rad
    assert m["theta"]["rmse"] == pytest.approx(math.sqrt(1.25e-4), abs=1e-12)
    assert m["theta"]["maxe"] == pytest.approx(0.02, abs=1e-12)
    # u: max |u| = 7 V; saturated (|u_cmd| >= u_max): 2 commands of 16 -> 1/8
    assert m["u"]["max_abs"] == pytest.approx(7.0)
    assert m["u"]["saturated_fraction"] == pytest.approx(2 / 16)
    # window 'late' (t >= 0.02): x errors [3, 0] mm -> RMSE sqrt(4.5) mm, lifted to the trial
    late = rep["trials"][0]["windows"]["late"]
    assert late["x"]["rmse"] == pytest.approx(math.sqrt(4.5) * 1e-3, rel=1e-12)


def test_markdown_table_in_mm_and_degrees(tmp_path: Path) -> None:
    _, md, _ = make(tmp_path)
    assert "| trial | X RMSE [mm] | X MAXE [mm] | Y RMSE [mm] | Y MAXE [mm] | θ RMSE [deg] | " \
           "θ MAXE [deg] | N |" in md
    # hand computed: x RMSE sqrt(3.5) = 1.8708 mm, MAXE 3 mm; y 10 mm, 10 mm;
    # theta RMSE sqrt(1.25e-4) rad = 0.0111803 rad * 180/pi = 0.64059 deg,
    # MAXE 0.02 rad = 1.14592 deg
    assert "| csmc | 1.87 | 3.00 | 10.00 | 10.00 | 0.641 | 1.146 | 4 |" in md
    assert "RMSE = sqrt(mean(e^2)) over the N samples, MAXE = max|e|" in md
    assert "N = 4 samples" in md


def test_markdown_has_the_papers_numbers_and_unit_caveat(tmp_path: Path) -> None:
    _, md, _ = make(tmp_path, table="2")
    # spec section 7, Table 2, CSMC: X 83.3443 / 19.5, Y 29.8249 / 27.5, theta 10.6019 / 4.22
    assert "| *paper: CSMC* | 83.3443 † | 19.5 | 29.8249 † | 27.5 | 10.6019 † | 4.22 | — |" in md
    assert "| *paper: BFANFTSMC* | 64.3143 † | 11.3 |" in md
    assert "spec section 6.2" in md and "RMSE column has no clear unit" in md
    _, md3, _ = make(tmp_path / "t3", table="3")
    assert "| *paper: BFANFTSMC* | 43.3134 † | 17.5 | 116.699 † | 18.9 |" in md3
    assert "paper: CSMC" not in md3  # Table 3 has no CSMC row
    assert set(PAPER_TABLES[3]["rows"]) == {"bfanftsmc", "mbfanftsmc"}


def test_markdown_states_configuration_parameters_and_warnings(tmp_path: Path) -> None:
    _, md, _ = make(tmp_path)
    assert "## Configuration" in md and "control rate 100 Hz, physics rate 1000 Hz" in md
    assert "trajectory: **hold**" in md
    assert "disturbance torques [N m] on the wheels (Eq. 10): none" in md
    # resolved parameters: the paper's (spec 5.4) for bfanftsmc, baseline defaults for csmc
    assert "rho = [0.3, 0.3, 0.0001]" in md and "eps = [0.015, 0.015, 0.07]" in md
    assert "none (paper variant)" in md
    # the checker's warning about the paper's p/q < a/b violation (spec 6.1)
    assert "p/q = 5/3" in md and "a/b = 7/5" in md
    # per-wheel voltages: wheel 4 reached 7 V; its command was at/over u_max in 2 of 4 samples
    assert "| csmc | u4 | 7.000 |" in md
    assert "| 50.0 |" in md


def test_gates_and_exit_status(tmp_path: Path) -> None:
    # MAXE x = 3 mm: a 5 mm bound passes, a 2 mm bound fails
    rep, md, res = make(tmp_path / "ok", gates="pass: {maxe: {x: 0.005}}")
    assert [t["passed"] for t in rep["trials"]] == [True, True]
    assert exit_status(res, rep) == 0
    assert "| csmc | PASS |" in md and "MAXE X < 5.00 mm" in md
    rep, md, res = make(tmp_path / "fail", gates="pass: {maxe: {x: 0.002}}")
    assert [t["passed"] for t in rep["trials"]] == [False, False]
    assert rep["trials"][0]["gates_reasons"] and exit_status(res, rep) == 1
    assert "| csmc | FAIL |" in md


def test_faulted_trial_fails_the_run(tmp_path: Path) -> None:
    rep, md, res = make(tmp_path, faulted=True)
    assert rep["trials"][1]["faulted"] == "controller raised"
    assert rep["trials"][1]["passed"] is None  # no gates, but ...
    assert exit_status(res, rep) == 1  # ... a fault is a failure
    assert "## Faults" in md and "controller raised" in md
    # its row in the tracking table says so (its errors are over the samples before the
    # fault, or what a cut file held); the healthy trial's row does not
    label = rep["trials"][1]["label"]
    rows = [ln for ln in md.splitlines() if ln.startswith("| ") and "|" in ln[2:]]
    assert any(ln.startswith(f"| {label} (FAULTED: see Faults) |") for ln in rows), rows
    assert not any("FAULTED" in ln for ln in rows if ln.startswith(
        f"| {rep['trials'][0]['label']} "))


def test_empty_result_gives_null_metrics(tmp_path: Path) -> None:
    exp = parse_experiment(YAML.format(table="2", gates=""), "fake.yaml")
    r = fake_result("csmc", "csmc", faulted="could not start")
    for f in ("t",):
        setattr(r, f, r.t[:0])
    for f in ("truth", "ref", "ref_v", "est", "s", "k_hat", "phase", "u", "u_cmd"):
        setattr(r, f, getattr(r, f)[:0])
    rep = build_report(exp, [exp.trials[0]], [r], tmp_path, figures=True)
    jsonschema.validate(rep, CONTRACT)
    assert rep["trials"][0]["metrics"]["x"] == {"rmse": None, "maxe": None}
    assert exit_status([r], rep) == 1


def test_figures_are_pngs_and_embedded(tmp_path: Path) -> None:
    rep, md, _ = make(tmp_path, figures=True)
    assert rep["figures"] == ["xy.png", "errors.png", "inputs.png", "gains.png"]
    for f in rep["figures"]:
        assert (tmp_path / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"]({f})" in md


def test_fmt_axis() -> None:
    # 0.0123456 m = 12.35 mm; pi/180 rad = 1 deg; None and NaN are a dash
    assert fmt_axis(0.0123456, "x") == "12.35"
    assert fmt_axis(math.pi / 180, "theta") == "1.000"
    assert fmt_axis(None, "y") == "—" and fmt_axis(float("nan"), "y") == "—"


def test_where_the_step_goes_per_node_and_key(tmp_path: Path) -> None:
    """A distributed trial's handler times (meta["handlers"], from the nodes' status deltas)
    in report.json per step and per message, and in report.md: 4 samples; the twin spent
    400 us in 4 cmd messages -> 100 us a step and a message; the estimator 2 ms in 2 scans
    -> 500 us a step, 1000 us a message; an in-process trial (no meta) has none."""
    exp = parse_experiment(YAML.format(table="2", gates=""), "fake.yaml")
    a, b = fake_result("csmc", "csmc"), fake_result("bfanftsmc", "bfanftsmc")
    a.meta["handlers"] = {"twin": {"cmd/wheels": {"messages": 4, "ns": 400_000}},
                          "estimator": {"sensors/lidar": {"messages": 2, "ns": 2_000_000}}}
    rep = build_report(exp, list(exp.trials), [a, b], tmp_path, [None, None], figures=False)
    h = rep["trials"][0]["node_handlers"]
    assert h["twin"]["cmd/wheels"] == pytest.approx(
        {"messages": 4, "us_per_step": 100.0, "us_per_message": 100.0})
    assert h["estimator"]["sensors/lidar"] == pytest.approx(
        {"messages": 2, "us_per_step": 500.0, "us_per_message": 1000.0})
    assert rep["trials"][1]["node_handlers"] == {}
    md = (tmp_path / "report.md").read_text()
    assert "## Where the step goes" in md
    assert "| csmc | estimator | sensors/lidar 500 |" in md
    assert "| csmc | twin | cmd/wheels 100 |" in md
