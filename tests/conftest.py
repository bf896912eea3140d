"""Fixtures shared by the tests that start processes (helpers: nodes_support.py)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from nodes_support import Procs


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    """Subprocesses of one test (logs in ``tmp_path``), all killed at its end, pass or fail."""
    p = Procs(tmp_path)
    try:
        yield p
    finally:
        p.kill_all()
