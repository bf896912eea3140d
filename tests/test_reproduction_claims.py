"""The headline findings of docs/reproduction.md, pinned (paper's claims: spec section 7).

Each test runs the shipped experiment files in-process, with the controller fed the *true*
pose and velocity (the doc isolates the controllers; ``feedback`` is forced to ``truth`` so
that the estimator's issue cannot move these numbers). The trials are the doc's, at full
length: in-process they take about 0.4 s each.

Measured values (scripts/reproduce.sh, tables.md) are quoted next to every tolerance; the
tolerances are wide enough for a change of CPU or numpy (last-bit differences move the paper
variant's sampled limit cycle a little: spec 8.2) and narrow enough to catch a change of the
finding.
"""

from __future__ import annotations

import dataclasses
import math
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from mwomr_hil.experiment.config import load_experiment
from mwomr_hil.experiment.metrics import compute_metrics
from mwomr_hil.experiment.result import TrialResult
from mwomr_hil.experiment.runner import run_trial_inprocess
from mwomr_hil.experiment.spec import ControllerSpec, TrialSpec
from mwomr_hil.model.params import PAPER

EXPERIMENTS = Path(__file__).resolve().parent.parent / "experiments"
CASE1 = "paper_lemniscate.yaml"
CASE1_FIXES = "paper_lemniscate_fixes.yaml"
CASE2 = "paper_circle_saturation.yaml"
EPS = np.array([0.015, 0.015, 0.07])  # spec 5.4 [m, m, rad]
DEG = 180.0 / math.pi


def _trial(file: str, name: str) -> TrialSpec:
    exp = load_experiment(EXPERIMENTS / file)
    for t in exp.trials:
        if t.name == name:
            return dataclasses.replace(t, feedback="truth")
    raise KeyError(f"{file}: no trial {name!r}; has {[t.name for t in exp.trials]}")


@lru_cache(maxsize=None)
def run(file: str, name: str) -> tuple[TrialResult, dict]:
    trial = _trial(file, name)
    r = run_trial_inprocess(trial)
    assert r.faulted is None, r.faulted
    assert r.meta["feedback"] == "truth"
    return r, compute_metrics(r, trial)


def steady(m: dict, axis: str, kind: str = "rmse") -> float:
    return m["windows"]["steady"][axis][kind]


def tv(u: np.ndarray, t: np.ndarray) -> float:
    """Total variation per second summed over the wheels [V/s], as metrics.u_stats."""
    return float(np.abs(np.diff(u, axis=0)).sum() / (t[-1] - t[0]))


# ----------------------------------------------------------------------- claim 1 (Case 1)
def test_case1_paper_bfanftsmc_never_finishes_reaching_in_x_y():
    """Spec 8.6: with rho = 0.3 the phase-1 gain grows by about rho |s| per second, so k_hat_y
    is still < 1 at t = 60 s (measured 0.975) and |s_y| never falls to eps/2: phase 1 lasts
    the whole trial on x and y (phase 2 on theta from t = 0: |s_theta(0)| < eps/2)."""
    r, m = run(CASE1, "bfanftsmc")
    assert list(r.phase[-1]) == [1, 1, 2]
    assert r.k_hat[-1, 1] < 1.2  # measured 0.975
    assert np.all(np.abs(r.s[:, 1]) > EPS[1] / 2)  # min measured 0.034 > 0.0075
    # the 2-eps band (30 mm) in y is entered only at t = 13.1 s and the error is still
    # ~17 mm at the end: not the smallest steady error (CSMC 0.07 mm, NTSMC 0.04 mm)
    assert m["band"]["y"] is not None and m["band"]["y"] > 10.0
    assert abs(r.error()[-1, 1]) > 0.010  # measured 17.2 mm
    assert steady(m, "y") > 0.010  # measured 22.2 mm
    for base in ("csmc", "ntsmc"):
        assert steady(run(CASE1, base)[1], "y") < 1e-3  # measured 0.07 / 0.04 mm


def test_case1_peak_errors_bfanftsmc_not_smallest():
    """Peaks come from the start at rest (reference already at 0.22 m/s): the NFTSM surface
    (23) with u_eq (27) gives smaller peaks than CSMC/NTSMC (our gains), but BFANFTSMC's peak
    is not below NFTSMC's, which shares that surface (Y MAXE measured 32.35 vs 29.55 mm;
    CSMC 68.5, NTSMC 52.3)."""
    bf = run(CASE1, "bfanftsmc")[1]["y"]["maxe"]
    nf = run(CASE1, "nftsmc")[1]["y"]["maxe"]
    cs = run(CASE1, "csmc")[1]["y"]["maxe"]
    nt = run(CASE1, "ntsmc")[1]["y"]["maxe"]
    assert bf < 0.7 * min(cs, nt)
    assert bf > nf + 0.001


# ----------------------------------------------------------------------- claim 2 (Case 1)
def test_case1_chattering_holds_only_with_linear_zone():
    """Spec 8.2: the paper variant's TV(u) is the sampled limit cycle of sig(edot)^(1/3) in
    u_eq (measured 321.6 V/s, more than CSMC's 271.1; TV(u_bf) 0.03 V/s); the linear zone
    removes it (1.0 V/s), the only change between the two trials."""
    r, m = run(CASE1, "bfanftsmc")
    r_lz, m_lz = run(CASE1_FIXES, "bfanftsmc+lz")
    cs = run(CASE1, "csmc")[1]["u"]["tv"]
    assert r_lz.meta["controller"]["enabled_fixes"] == ["linear_zone"]
    assert m["u"]["tv"] > cs  # the paper variant chatters more than CSMC
    assert tv(r.u_bf, r.t) < 0.01 * m["u"]["tv"]  # not the switching term
    assert tv(r.u_eq, r.t) > 0.95 * m["u"]["tv"]  # the equivalent control
    assert m_lz["u"]["tv"] < 0.02 * cs  # measured 1.0 / 271.1 = 0.004
    assert m["u"]["tv"] > 100 * m_lz["u"]["tv"]  # measured 320x
    # same tracking within 3.5 mm (steady Y RMSE measured 22.2 vs 19.2 mm)
    assert abs(steady(m, "y") - steady(m_lz, "y")) < 0.0035


# ----------------------------------------------------------------------- spec 8.6, ours
def test_ours_reaching_speed_grows_about_like_k_cubed():
    """Ours (not the paper's): NFTSMC with a fixed K on Case 1. Reaching speed over the
    25 -> 15 mm stretch of |e_y|: measured 0.62 mm/s at K = 1.5 and 3.40 mm/s at K = 3, a
    ratio of 5.5. The continuous law of spec 8.6, |edot| ~ [(R/(4 J0)) K/(c(1+N))]^3, predicts
    8 (0.51 and 4.11 mm/s); a linear law 2. K = 1.5 sits near the sampled-loop scale, where
    the limit cycle of spec 8.2 speeds it up above the cubic law, hence < 8."""
    base = _trial(CASE1, "nftsmc")
    speeds = {}
    for k in (1.5, 3.0):
        trial = dataclasses.replace(
            base, name=f"K{k}", controller=ControllerSpec("nftsmc", params={"K": [k, k, 2.0]}))
        r = run_trial_inprocess(trial)
        ey = np.abs(r.error()[:, 1])

        def entered(bound: float) -> float:
            last = np.flatnonzero(ey >= bound)[-1]
            assert last < len(ey) - 1, f"K = {k}: |e_y| still >= {bound} at the end"
            return float(r.t[last + 1])

        speeds[k] = 0.010 / (entered(0.015) - entered(0.025))  # [m/s]
    g, c = PAPER.R / (4 * PAPER.J0), 3 / 5  # R/(4 J0); c = q/(beta p), beta = 1
    one_n = 1 + 5 * 1.4 * 0.020 ** 0.4  # 1 + N at |e| = 20 mm, Eq. (25)
    cubic = {k: (g * k / (c * one_n)) ** 3 for k in speeds}
    assert 4.0 < speeds[3.0] / speeds[1.5] < 10.0
    assert 0.5 < speeds[3.0] / cubic[3.0] < 1.2  # measured 0.83
    assert speeds[1.5] < 1.5e-3  # K of order 1: reaching ~1 mm/s or slower


# ----------------------------------------------------------------------- claim 3 (Case 2)
def test_case2_mbf_stays_inside_the_limit_by_losing_the_trajectory():
    """BFANFTSMC saturates (measured max |u| = 7 V on 1.7 % of (sample, wheel) pairs); the
    MBF cap keeps |u| below 7 V (6.62 V) but with k_bar = (0.45, 0.4, 0.3) against a
    disturbance bound |D| = (10, 10, 52.6) (Assumption 1 violated) the robot is pushed off
    the circle and its heading turns by 143 deg (BF: 1.55 mm, 1.76 deg)."""
    rb, mb = run(CASE2, "bfanftsmc")
    rm, mm = run(CASE2, "mbfanftsmc")
    assert mb["u"]["max_abs"] == pytest.approx(7.0, abs=1e-9)
    assert mb["u"]["saturated_fraction"] > 0.005
    assert mm["u"]["max_abs"] < 7.0 and mm["u"]["saturated_fraction"] == 0.0
    assert mb["x"]["maxe"] < 0.005 and mb["theta"]["maxe"] * DEG < 2.5
    assert mm["x"]["maxe"] > 0.100 and mm["theta"]["maxe"] * DEG > 90.0
    assert mm["band"]["theta"] is None  # never back inside 2 eps = 8 deg
    d = np.array(rm.meta["disturbance_D_bound"])
    np.testing.assert_allclose(d, [10.0, 10.0, 10.0 / PAPER.LW], rtol=1e-9)
    # The cap bounds the switching term: |u_bf,k| <= (1/(4 Km)) (sqrt2 (kb1 + kb2) + (L+W) kb3)
    # = 0.389 V per wheel (Eq. 6 rows, Eqs. 29-30); measured 0.28 V.
    kb = np.array([0.45, 0.4, 0.3])
    bound = (math.sqrt(2) * (kb[0] + kb[1]) + PAPER.LW * kb[2]) / (4 * PAPER.Km)
    assert np.abs(rm.u_bf).max() <= bound + 1e-12


def test_case2_bf_steady_error_is_the_barrier_bound():
    """Eq. (53): in phase 2 |s_i| settles where f_b(s) = |D_i|, eta = eps |D|/(1+|D|). On theta
    the peak lumped |D3| is ~53-56, so max |s3| must sit just under eps3 = 0.07: measured
    0.0688 (eta(52.6) = 0.0687). The error is set by eps and D, not driven to zero."""
    r, _ = run(CASE2, "bfanftsmc")
    s3 = np.abs(r.s[:, 2]).max()
    eta = EPS[2] * 52.63 / (1 + 52.63)
    assert 0.97 * eta < s3 < EPS[2]
    assert list(np.unique(r.phase[:, 2])) == [2]  # barrier phase throughout
