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


@pytest.fixture(autouse=True)
def _collector_left_on() -> Iterator[None]:
    """No test leaves Python's garbage collector off: a node that ran a trial in the test's
    process must give it back (TrialNode.close, runtime.resume_gc)."""
    import gc
    yield
    if not gc.isenabled():
        gc.enable()
        pytest.fail("the garbage collector was left off (a node paused it for a trial and "
                    "was not closed, or its trial did not end)")
