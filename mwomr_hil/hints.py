"""'Did you mean ...?' for a misspelt key or name (pure, stdlib only): one rule for every
validator (the experiment schema, the sensor and estimator sections, the bridge settings)."""

from __future__ import annotations

import difflib
from typing import Any, Iterable

__all__ = ["closest", "did_you_mean"]


def closest(word: Any, choices: Iterable[Any]) -> str | None:
    """The choice ``word`` most likely meant, or None.

    A word that is the start of exactly one choice is taken to be a truncation of it
    (``gyro_nois`` -> ``gyro_noise_density``; difflib's ratio prefers the short ``gyro_lsb``
    there); otherwise difflib's closest match above a similarity ratio of 0.6."""
    w = str(word)
    names = sorted({str(c) for c in choices})
    starts = [c for c in names if len(w) >= 3 and c.startswith(w) and c != w]
    if len(starts) == 1:
        return starts[0]
    close = difflib.get_close_matches(w, names, n=1, cutoff=0.6)
    return close[0] if close else None


def did_you_mean(word: Any, choices: Iterable[Any]) -> str:
    """``" (did you mean 'x'?)"``, or ``""`` if nothing is close."""
    c = closest(word, choices)
    return f" (did you mean {c!r}?)" if c is not None else ""
