"""Dynamics, spec section 4, Eqs. (10)-(21)."""

from __future__ import annotations

import math

import numpy as np

from .kinematics import h, h_pinv
from .params import PAPER, RobotParams


def A_matrix(thetadot: float, p: RobotParams = PAPER) -> np.ndarray:
    """Eq. (17): the drift matrix A(thetadot) of ``Pddot = A Pdot + g u - (R/(4 J0)) h d``."""
    a = -p.b0 / p.J0
    return np.array([[a, -thetadot, 0.0], [thetadot, a, 0.0], [0.0, 0.0, a]])


def g(phi: float, p: RobotParams = PAPER) -> np.ndarray:
    """Eq. (18): input matrix ``g(phi) = (Km R / (4 J0)) h(phi)``."""
    return (p.Km * p.R / (4.0 * p.J0)) * h(phi, p)


def g_pinv(phi: float, p: RobotParams = PAPER) -> np.ndarray:
    """``g+(phi) = (4 J0 / (Km R)) h+(phi)``."""
    return (4.0 * p.J0 / (p.Km * p.R)) * h_pinv(phi, p)


def D_from_d(phi: float, d: np.ndarray, p: RobotParams = PAPER) -> np.ndarray:
    """Eq. (20): lumped disturbance in the global frame, ``D = h(phi) d``."""
    return h(phi, p) @ np.asarray(d, dtype=float)


def pose_accel(theta: float, pdot: np.ndarray, u: np.ndarray, d: np.ndarray,
               p: RobotParams = PAPER) -> np.ndarray:
    """Eq. (19): ``Pddot = A Pdot + g(phi) u - (R/(4 J0)) h(phi) d`` with the nominal J0, b0."""
    phi = theta + math.pi / 4.0
    pdot = np.asarray(pdot, dtype=float)
    return (A_matrix(float(pdot[2]), p) @ pdot + g(phi, p) @ np.asarray(u, dtype=float)
            - (p.R / (4.0 * p.J0)) * D_from_d(phi, d, p))


def wheel_accel(omega: np.ndarray, u: np.ndarray, J: np.ndarray | float, b: np.ndarray | float,
                delta: np.ndarray | float, Km: np.ndarray | float) -> np.ndarray:
    """Eq. (10) per wheel: ``J omegadot + b omega + delta = Km u``."""
    return (np.multiply(Km, u) - np.multiply(b, omega) - delta) / J


def feedforward_u(theta: np.ndarray, pdot: np.ndarray, pddot: np.ndarray,
                  p: RobotParams = PAPER) -> np.ndarray:
    """Eq. (19) inverted without disturbance: the wheel voltages ``u = g+(phi) (Pddot - A
    Pdot)``, ``phi = theta + pi/4``, that make the nominal model follow a reference exactly.
    ``theta`` (N,), ``pdot`` and ``pddot`` (N, 3) -> (N, 4) [V]. What a reference asks of the
    actuators before any disturbance or error: beyond ``u_max`` it cannot be followed."""
    theta = np.asarray(theta, dtype=float).reshape(-1)
    pdot = np.asarray(pdot, dtype=float).reshape(-1, 3)
    pddot = np.asarray(pddot, dtype=float).reshape(-1, 3)
    out = np.empty((theta.shape[0], 4))
    for i in range(theta.shape[0]):
        out[i] = g_pinv(float(theta[i]) + np.pi / 4.0, p) @ (
            pddot[i] - A_matrix(float(pdot[i, 2]), p) @ pdot[i])
    return out
