"""Repeats over seeds (``seeds:``, mwomr_hil.experiment.repeats): the statistics against hand
calculations and tables, the YAML expansion and its errors, and the report in process and
over Zenoh."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mwomr_hil.experiment.config import ConfigError, load_experiment, parse_experiment
from mwomr_hil.experiment.repeats import paired, repeats_report, summary, t975

YAML = """\
name: seeds
trajectory: {{type: circle, radius_m: 0.5, period_s: 20}}
controllers: [csmc, nftsmc]
duration_s: {duration}
{seeds}
plant:
  type: twin
  disturbances:
    - {{type: random, bound: 0.05, hold_s: 0.2{dseed}}}
estimator: {{type: ekf}}
"""


def _yaml(seeds: str = "seeds: [1, 2, 3]", duration: float = 3, dseed: str = "") -> str:
    return YAML.format(seeds=seeds, duration=duration, dseed=dseed)


# ------------------------------------------------------------------------------ statistics
def test_t_quantiles_match_the_tables() -> None:
    """Student t, 97.5 %: NIST/SEMATECH e-Handbook 1.3.6.7.2 (df 1, 10, 30: 12.706, 2.228,
    2.042; df 40, 100: 2.021, 1.984, these two from the expansion beyond the table)."""
    assert t975(1) == 12.706 and t975(10) == 2.228 and t975(30) == 2.042
    assert t975(40) == pytest.approx(2.021, abs=2e-3)
    assert t975(100) == pytest.approx(1.984, abs=1e-3)
    assert t975(31) == pytest.approx(2.0395, abs=2e-4)  # table value, df 31
    with pytest.raises(ValueError):
        t975(0)


def test_summary_by_hand() -> None:
    """[1, 2, 3, 4]: mean 2.5, s = sqrt(5/3) = 1.290994, 95 % interval 2.5 +- 3.182 s / 2
    = 2.5 +- 2.053972."""
    s = summary([1.0, 2.0, 3.0, 4.0])
    assert s["n"] == 4 and s["mean"] == 2.5 and s["min"] == 1.0 and s["max"] == 4.0
    assert s["std"] == pytest.approx(math.sqrt(5 / 3), rel=1e-12)
    assert s["ci95"] == pytest.approx([2.5 - 3.182 * math.sqrt(5 / 3) / 2,
                                       2.5 + 3.182 * math.sqrt(5 / 3) / 2], rel=1e-12)
    assert summary([2.0]) == {"n": 1, "mean": 2.0, "std": None, "min": 2.0, "max": 2.0,
                              "ci95": None}
    assert summary([])["n"] == 0


def _entry(group: str, seed: int, x: float) -> dict:
    m = {a: {"rmse": x, "maxe": 2 * x} for a in ("x", "y", "theta")}
    return {"repeat_group": group, "seed": seed, "metrics": m, "faulted": None}


def test_paired_differences_use_matching_seeds_only() -> None:
    """a: x RMSE 1, 2, 3 at seeds 1, 2, 3; b: 1.5, 1.5, 3.5 at seeds 1, 2, 4 (seed 4 has no
    partner): differences +0.5 (seed 1), -0.5 (seed 2): mean 0, b smaller once."""
    a = [_entry("a", s, v) for s, v in ((1, 1.0), (2, 2.0), (3, 3.0))]
    b = [_entry("b", s, v) for s, v in ((1, 1.5), (2, 1.5), (4, 3.5))]
    p = paired(a, b)
    assert p["seeds"] == [1, 2]
    r = p["metrics"]["x"]["rmse"]
    assert r["n"] == 2 and r["mean"] == pytest.approx(0.0, abs=1e-15)
    assert r["b_smaller"] == 1
    rep = repeats_report(a + b + [{**_entry("c", 1, 9.0), "faulted": "stalled"}])
    assert rep is not None and list(rep["groups"]) == ["a", "b", "c"]
    assert rep["groups"]["c"]["faulted"] == 1  # its only repeat faulted: kept, n = 0
    assert rep["groups"]["c"]["metrics"]["x"]["rmse"]["n"] == 0
    # every repeat of the first controller faulted: it stays the baseline (review finding:
    # the baseline silently became the next controller)
    allf = [{**e, "faulted": "x"} for e in a] + b
    assert repeats_report(allf)["baseline"] == "a"
    assert rep["groups"]["a"]["metrics"]["x"]["rmse"]["mean"] == 2.0
    assert repeats_report([{"repeat_group": None, "metrics": {}}]) is None


# ---------------------------------------------------------------------------- the YAML
def test_seeds_expand_every_controller() -> None:
    exp = parse_experiment(_yaml(), "s.yaml")
    assert [t.name for t in exp.trials] == ["csmc-s1", "csmc-s2", "csmc-s3",
                                            "nftsmc-s1", "nftsmc-s2", "nftsmc-s3"]
    assert [t.plant.seed for t in exp.trials] == [1, 2, 3, 1, 2, 3]
    assert {t.repeat_group for t in exp.trials} == {"csmc", "nftsmc"}
    assert all(t.repeat_group is None for t in parse_experiment(_yaml(""), "s.yaml").trials)


def test_duplicate_seed_and_bad_seed_name_their_line() -> None:
    with pytest.raises(ConfigError) as exc:
        parse_experiment(_yaml("seeds: [1, 2,\n        1]"), "s.yaml")
    assert "s.yaml:6:9: seeds[2]: duplicate seed 1 (also seeds[0])" in str(exc.value)
    with pytest.raises(ConfigError) as exc:
        parse_experiment(_yaml("seeds: [1, -2]"), "s.yaml")
    assert "s.yaml:5:" in str(exc.value) and "seeds[1]" in str(exc.value)


def test_a_fixed_random_disturbance_seed_is_warned_about() -> None:
    exp = parse_experiment(_yaml(dseed=", seed: 3"), "s.yaml")
    assert any("same in every repeat" in w for w in exp.warnings)
    assert not any("same in every repeat" in w for w in parse_experiment(_yaml(), "s").warnings)


# --------------------------------------------------------------------------- end to end
def test_report_over_seeds_in_process(tmp_path: Path) -> None:
    """The seed changes the sensor noise and the random disturbance: the repeats differ
    (std > 0), report.json has each group's statistics over 3 seeds and the paired
    comparison, report.md the section."""
    p = tmp_path / "s.yaml"
    p.write_text(_yaml())
    r = subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "run", str(p), "--inprocess",
                        "--no-figures", "--out", str(tmp_path / "out")], capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    g = rep["repeats"]["groups"]
    assert list(g) == ["csmc", "nftsmc"] and g["csmc"]["seeds"] == [1, 2, 3]
    x = g["csmc"]["metrics"]["x"]["rmse"]
    vals = [t["metrics"]["x"]["rmse"] for t in rep["trials"] if t["repeat_group"] == "csmc"]
    assert x["n"] == 3 and x["mean"] == pytest.approx(float(np.mean(vals)), rel=1e-12)
    assert x["std"] > 0
    assert rep["repeats"]["baseline"] == "csmc"
    assert rep["repeats"]["paired"]["nftsmc"]["metrics"]["x"]["rmse"]["n"] == 3
    md = (tmp_path / "out" / "report.md").read_text()
    assert "## Repeats over seeds" in md and "| csmc | 3 |" in md and "csmc s2" in md


def test_report_from_mcaps_keeps_the_experiment_order(tmp_path: Path) -> None:
    """`mwomr-hil report` of a seeds run's MCAP files given in another order (a shell glob
    sorts bfanftsmc before csmc): the trials are put back in the experiment's order, so the
    baseline of the paired differences is still its first controller (review finding: the
    baseline followed the file order and every difference flipped sign)."""
    p = tmp_path / "s.yaml"
    p.write_text(_yaml("seeds: [1, 2]", duration=1).replace("[csmc, nftsmc]", "[nftsmc, csmc]")
                 + f"robot_id: order{abs(hash(str(tmp_path))) % 10 ** 6}\n"
                 + "description: two seeds, reversed\n")
    r = subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "run", str(p), "--no-figures",
                        "--out", str(tmp_path / "run")], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    mcaps = sorted(str(m) for m in (tmp_path / "run").glob("*.mcap"))  # csmc-* first
    assert Path(mcaps[0]).name.startswith("csmc")
    r = subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "report", *mcaps, "--out",
                        str(tmp_path / "rep"), "--no-figures"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    a = json.loads((tmp_path / "run" / "report.json").read_text())["repeats"]
    b = json.loads((tmp_path / "rep" / "report.json").read_text())["repeats"]
    assert b["baseline"] == a["baseline"] == "nftsmc"
    assert b == a
    # the experiment's description comes back from the MCAP too (it used to be dropped)
    assert json.loads((tmp_path / "rep" / "report.json").read_text())["description"] == \
        "two seeds, reversed"


def test_repeats_run_over_zenoh_like_in_process(tmp_path: Path) -> None:
    """The repeats are ordinary trials for the nodes (repeat_group passes through the trial
    JSON): lockstep over Zenoh gives the in-process floats for each seed."""
    from mwomr_hil.experiment.manager import run_experiment_distributed
    from mwomr_hil.experiment.runner import run_trial_inprocess
    p = tmp_path / "s.yaml"
    p.write_text(_yaml("seeds: [4, 5]", duration=1).replace("[csmc, nftsmc]", "[csmc]")
                 + f"robot_id: seeds{abs(hash(str(tmp_path))) % 10 ** 6}\n")
    exp = load_experiment(p)
    results, _ = run_experiment_distributed(exp, tmp_path / "dist", progress_bar=False)
    assert [r.faulted for r in results] == [None, None]
    for trial, res in zip(exp.trials, results):
        assert np.array_equal(run_trial_inprocess(trial).truth, res.truth), trial.name
    assert not np.array_equal(results[0].truth, results[1].truth)  # the seeds differ
