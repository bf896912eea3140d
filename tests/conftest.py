"""Fixtures shared by the tests that start processes (helpers: nodes_support.py)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from nodes_support import Procs


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels() -> None:
    """The EKF's compiled kernels in numba's cache before any test starts a node process
    (a fresh checkout compiles them once, about 8 s; each process then loads them)."""
    from mwomr_hil.estimation import _kernels
    _kernels.warm_up()


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    """Subprocesses of one test (logs in ``tmp_path``), all killed at its end, pass or fail."""
    p = Procs(tmp_path)
    try:
        yield p
    finally:
        p.kill_all()
