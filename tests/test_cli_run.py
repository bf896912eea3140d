"""The real ``mwomr-hil run / check / report`` commands, as subprocesses.

Exit codes per architecture.md section 8: 0 ran and gates hold, 1 gate failed or fault,
2 bad configuration (message on stderr, no traceback).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "experiments" / "ci_smoke.yaml"


def cli(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess[str]:
    # the timeout only guards against a hang; no test asserts on time
    return subprocess.run([sys.executable, "-m", "mwomr_hil.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=300)


def test_misspelt_key_exits_2_naming_key_and_line(tmp_path: Path) -> None:
    bad = tmp_path / "typo.yaml"
    bad.write_text(SMOKE.read_text().replace("  period_s: 40", "  perod_s: 40"))
    line = next(i for i, ln in enumerate(bad.read_text().splitlines(), 1) if "perod_s" in ln)
    for command in ("run", "check"):
        p = cli(command, str(bad), *(["--out", str(tmp_path / "o"), "--inprocess"]
                                     if command == "run" else []))
        assert p.returncode == 2, p.stderr
        assert f"{bad}:{line}:3: trajectory.perod_s: unknown key" in p.stderr
        assert "did you mean 'period_s'?" in p.stderr
        assert "Traceback" not in p.stderr
    assert not (tmp_path / "o" / "report.json").exists()


def test_wrong_type_and_out_of_range_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(SMOKE.read_text().replace("duration_s: 5", "duration_s: five")
                   .replace("physics_rate_hz: 1000", "physics_rate_hz: 150"))
    p = cli("run", str(bad), "--out", str(tmp_path / "o"), "--inprocess")
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "duration_s: expected a number, got a string ('five')" in p.stderr
    assert "physics_rate_hz (150 Hz) must be an integer multiple of control_rate_hz" in p.stderr


def test_check_shipped_experiments_prints_parameter_warnings() -> None:
    files = sorted(str(p) for p in (REPO / "experiments").glob("*.yaml"))
    p = cli("check", *files)
    assert p.returncode == 0, p.stderr
    assert p.stdout.count(": OK: ") == len(files)
    assert "warning: bfanftsmc: p/q = 5/3" in p.stdout  # spec section 6.1
    assert cli("check", "--strict", str(SMOKE)).returncode == 1  # that warning, strict


def test_run_smoke_inprocess_writes_the_report(tmp_path: Path) -> None:
    out = tmp_path / "run"
    p = cli("run", str(SMOKE), "--out", str(out), "--inprocess", "--jobs", "1")
    assert p.returncode == 0, p.stderr
    assert f"report: {out / 'report.md'}" in p.stdout
    # progress: one line per finished trial on stderr
    assert "[1/2] csmc: 500 samples" in p.stderr and "[2/2] bfanftsmc: 500 samples" in p.stderr
    rep = json.loads((out / "report.json").read_text())
    assert rep["experiment"] == "ci-smoke"
    assert [(t["name"], t["samples"], t["passed"]) for t in rep["trials"]] == [
        ("csmc", 500, True), ("bfanftsmc", 500, True)]
    for f in ("report.md", "xy.png", "errors.png", "inputs.png", "gains.png"):
        assert (out / f).stat().st_size > 0


def test_only_and_duration_and_a_failed_gate(tmp_path: Path) -> None:
    strict = tmp_path / "strict.yaml"
    # a 1 nm RMSE bound on x cannot hold: the gate fails and the run exits 1
    strict.write_text(SMOKE.read_text().replace("rmse: {x: 0.005,", "rmse: {x: 0.000000001,"))
    out = tmp_path / "run"
    p = cli("run", str(strict), "--out", str(out), "--inprocess", "--only", "csmc",
            "--duration", "2", "--no-figures")
    assert p.returncode == 1, p.stderr
    rep = json.loads((out / "report.json").read_text())
    assert [(t["name"], t["samples"], t["passed"]) for t in rep["trials"]] == [
        ("csmc", 200, False)]  # 2 s at 100 Hz
    reasons = rep["trials"][0]["gates_reasons"]
    # in the units of report.md (mm, deg), not SI: the bound of 1e-9 m is 1e-06 mm
    assert [r for r in reasons if r.startswith("rmse x = ")] == [
        r for r in reasons if r.endswith(" mm > 1e-06 mm (t >= 1 s)")], reasons
    assert any(r.startswith("rmse x = ") for r in reasons)
    # and the console says why, not only "FAILED"
    assert f"  csmc: FAILED ({'; '.join(reasons)})" in p.stderr


def test_unknown_only_exits_2_listing_trials(tmp_path: Path) -> None:
    p = cli("run", str(SMOKE), "--out", str(tmp_path), "--inprocess", "--only", "pid")
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "--only pid: no such trial" in p.stderr and "trials: csmc, bfanftsmc" in p.stderr


def test_report_command_errors_clearly(tmp_path: Path) -> None:
    p = cli("report", str(tmp_path / "missing.mcap"), "--out", str(tmp_path / "o"))
    assert p.returncode == 2 and "Traceback" not in p.stderr
    # either the MCAP reader is not built yet, or it is and the file does not exist
    assert ("read_trial is not available" in p.stderr
            or "missing.mcap: no such file" in p.stderr), p.stderr


def test_duration_leaves_out_what_starts_after_the_new_end(tmp_path: Path) -> None:
    # a fault at 3-4 s: valid for the file's 5 s. With --duration 2.5 it could never act,
    # yet the report listed it with an empty window (a reviewer's report); now it is left
    # out with a note. A gate that starts after the new end is still an error (no verdict).
    exp = tmp_path / "fault.yaml"
    text = SMOKE.read_text().replace("\n  u_max: 7\n", "\n  u_max: 7\n  faults: [{type: "
                                     "motor_gain, factor: 0.5, start_s: 3, end_s: 4}]\n")
    exp.write_text(text)
    assert cli("check", str(exp)).returncode == 0
    p = cli("run", str(exp), "--out", str(tmp_path / "o"), "--inprocess", "--duration", "2.5",
            "--no-figures", "--only", "csmc")
    assert p.returncode == 0, p.stderr
    assert ("warning: --duration 2.5: plant.faults[0] (motor_gain; never acts, no window) "
            "starts at 3 s, at or after the new end: left out of this run") in p.stderr
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    assert not any(w.startswith("fault1") for w in rep["trials"][0]["windows"]), rep
    assert any("left out of this run" in w for w in rep["warnings"])
    md = (tmp_path / "o" / "report.md").read_text()
    assert "(starts after the end of this run: never acts)" in md
    p = cli("run", str(exp), "--out", str(tmp_path / "o2"), "--inprocess", "--duration", "1")
    assert p.returncode == 2, p.stderr
    assert "pass.after_s: after_s (1 s) must be before the end of the trial (duration_s = 1)" \
        in p.stderr and "(checked with --duration 1 s in place of the file's duration_s)" \
        in p.stderr


def test_an_unwritable_report_is_found_before_the_trials_run(tmp_path: Path) -> None:
    # before: the trials ran, then build_report died with IsADirectoryError (exit 1, "a gate
    # failed"), and the in-process results were lost
    out = tmp_path / "o"
    (out / "report.json").mkdir(parents=True)
    p = cli("run", str(SMOKE), "--out", str(out), "--inprocess", "--jobs", "1")
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip() == (f"mwomr-hil run: --out {out}: {out}/report.json exists and is "
                                "not a regular file (a directory?): the report cannot be "
                                "written there; remove it or give another --out")


def test_realtime_with_inprocess_is_refused(tmp_path: Path) -> None:
    # the in-process runner has one clock: it ran a realtime trial in lockstep, silently,
    # and the report still said "mode realtime"
    exp = tmp_path / "rt.yaml"
    exp.write_text(SMOKE.read_text().replace("mode: lockstep", "mode: realtime"))
    assert cli("check", str(exp)).returncode == 0
    p = cli("run", str(exp), "--out", str(tmp_path / "o"), "--inprocess")
    assert p.returncode == 2, p.stderr
    assert "mode: realtime (trials " in p.stderr and "Drop --inprocess, or set mode: lockstep" \
        in p.stderr
    assert not (tmp_path / "o" / "report.json").exists()
