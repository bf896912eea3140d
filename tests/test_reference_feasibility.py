"""What a reference asks of the actuators (model.feedforward_u, Eq. 19 inverted) and the
`mwomr-hil check` warning when it is beyond u_max."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mwomr_hil.experiment.config import load_experiment, parse_experiment
from mwomr_hil.model import PAPER, A_matrix, feedforward_u, g

ROOT = Path(__file__).resolve().parents[1]


def test_straight_line_by_hand() -> None:
    """0.2 m/s along x at theta = 0, no acceleration: each wheel turns at v/R = 6.667 rad/s
    (Eq. 1 inverted: x_b = (R/4)(-w1 + w2 - w3 + w4)), and holding that speed against the
    viscous friction needs b0 w / Km = 0.09 x 6.667 / 0.81 = 0.7407 V, signs (-, +, -, +)."""
    u = feedforward_u(np.array([0.0]), np.array([[0.2, 0.0, 0.0]]), np.zeros((1, 3)))
    v = 0.09 * (0.2 / 0.03) / 0.81
    np.testing.assert_allclose(u[0], [-v, v, -v, v], rtol=1e-12)


def test_it_reproduces_the_reference_acceleration() -> None:
    """g(phi) u = Pddot - A Pdot (Eq. 19 without disturbance) for random states: g g+ = I3."""
    rng = np.random.default_rng(0)
    th, pd, pdd = rng.uniform(-3, 3, 20), rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    u = feedforward_u(th, pd, pdd)
    for i in range(20):
        lhs = g(th[i] + math.pi / 4, PAPER) @ u[i]
        np.testing.assert_allclose(lhs, pdd[i] - A_matrix(pd[i, 2], PAPER) @ pd[i],
                                   rtol=1e-10, atol=1e-12)


YAML = """name: fast
trajectory: {{type: circle, radius_m: 1.0, period_s: {period}}}
controllers: [csmc]
duration_s: 6
"""


def test_check_warns_when_the_reference_needs_more_than_u_max() -> None:
    """A 1 m circle in 3 s: 2.1 m/s, wheel speeds ~100 rad/s: ~27 V against u_max 7 V."""
    w = [x for x in parse_experiment(YAML.format(period=3), "f.yaml").warnings
         if x.startswith("trajectory:")]
    assert len(w) == 1 and "beyond u_max = 7 V: it cannot be tracked" in w[0]
    assert "V on wheel" in w[0] and "at t =" in w[0]
    assert not [x for x in parse_experiment(YAML.format(period=40), "f.yaml").warnings
                if x.startswith("trajectory:")]


@pytest.mark.parametrize("name", ["paper_lemniscate", "paper_circle_saturation",
                                  "waypoints_square", "fault_injection"])
def test_shipped_references_are_feasible(name: str) -> None:
    exp = load_experiment(ROOT / "experiments" / f"{name}.yaml")
    assert not [x for x in exp.warnings if x.startswith("trajectory:")]
