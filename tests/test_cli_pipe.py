"""`mwomr-hil check X | head -c 5`: when the reader of stdout has gone away the command ends
without a traceback (exit 141 = 128 + SIGPIPE, as a shell reports a command killed by it)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_closed_stdout_ends_quietly() -> None:
    r, w = os.pipe()
    os.close(r)  # the reader is gone before the first write: every write fails with EPIPE
    try:
        p = subprocess.run([sys.executable, "-m", "mwomr_hil.cli", "check",
                            str(ROOT / "experiments" / "paper_lemniscate.yaml")],
                           stdout=w, stderr=subprocess.PIPE, timeout=120)
    finally:
        os.close(w)
    err = p.stderr.decode()
    assert "Traceback" not in err and "BrokenPipeError" not in err, err
    assert p.returncode == 141
