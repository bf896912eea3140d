"""Symmetric 3x3 inverses in plain floats (pure).

The filter's innovation covariances and the scan fit's normal matrices are symmetric 3x3; a
numpy inverse or solve costs several microseconds of call overhead for nine numbers, so they
are inverted by the adjugate here, once, for every caller (ekf, lidar_loc)."""

from __future__ import annotations

import math


def adj3(a: float, b: float, c: float, e: float, f: float, i: float
         ) -> tuple[float, float, float, float, float, float, float] | None:
    """``(det, A, B, C, E, F, I)`` of the symmetric ``[[a, b, c], [b, e, f], [c, f, i]]``:
    its determinant and the adjugate's entries ``[[A, B, C], [B, E, F], [C, F, I]]``; None if
    the matrix is singular or not finite."""
    A, B, C = e * i - f * f, c * f - b * i, b * f - c * e
    det = a * A + b * B + c * C
    if not (det != 0.0 and math.isfinite(det)):
        return None
    return det, A, B, C, a * i - c * c, b * c - a * f, a * e - b * b


def inv_sym3(a: float, b: float, c: float, e: float, f: float, i: float
             ) -> list[list[float]] | None:
    """Inverse of the symmetric ``[[a, b, c], [b, e, f], [c, f, i]]`` as nested lists (the
    adjugate times 1/det); None if singular or not finite."""
    adj = adj3(a, b, c, e, f, i)
    if adj is None:
        return None
    det, A, B, C, E, F, I = adj  # noqa: E741
    r = 1.0 / det
    return [[A * r, B * r, C * r], [B * r, E * r, F * r], [C * r, F * r, I * r]]
