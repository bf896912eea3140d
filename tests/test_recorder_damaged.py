"""Recordings that are cut, lack a channel or hold an undecodable message (recorder.py,
``read_trial``, ``mwomr-hil report``): every file here is a real recording of the CI smoke
trial, made by ``mwomr-hil run`` over Zenoh (the real Recorder), then cut with real byte cuts
or rewritten record by record with the mcap Writer."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.records import Metadata
from mcap.stream_reader import StreamReader

from nodes_support import robot_id

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "experiments" / "ci_smoke.yaml"
DURATION_S = 8.0  # 800 steps at 100 Hz: several 1 MiB chunks (about 290 steps each)
STEPS = 800


def cli(*args: str) -> subprocess.CompletedProcess[str]:
    # the timeout only guards against a hang; no test asserts on time
    return subprocess.run([sys.executable, "-m", "mwomr_hil.cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=300)


def layout(path: Path) -> list[tuple[str, int, int, str]]:
    """The file's top-level records in order: (type, start offset, end offset, name)."""
    out = []
    with open(path, "rb") as fh:
        start = fh.tell()
        for rec in StreamReader(fh, emit_chunks=True).records:
            end = fh.tell()
            if start == 0:
                start = 8  # the magic, read with the first record
            out.append((type(rec).__name__, start, end,
                        rec.name if isinstance(rec, Metadata) else ""))
            start = end
    return out


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real 8 s recording of the smoke trial's csmc (its gates pass)."""
    d = tmp_path_factory.mktemp("rec")
    exp = d / "smoke.yaml"
    exp.write_text(SMOKE.read_text() + f"robot_id: {robot_id()}\n")
    p = cli("run", str(exp), "--only", "csmc", "--duration", str(DURATION_S),
            "--out", str(d / "run"), "--no-figures")
    assert p.returncode == 0, p.stderr
    rep = json.loads((d / "run" / "report.json").read_text())["trials"][0]
    assert (rep["samples"], rep["passed"]) == (STEPS, True)
    return d / "run" / "csmc.mcap"


def test_outcome_is_written_after_the_last_data_chunk(recording: Path) -> None:
    recs = layout(recording)
    kinds = [k for k, *_ in recs]
    assert kinds.count("Chunk") >= 2  # else the cuts below do not test "up to the last chunk"
    outcome = next(i for i, (k, _, _, name) in enumerate(recs) if name == "mwomr.outcome")
    last_chunk = max(i for i, k in enumerate(kinds) if k == "Chunk")
    # after the last chunk (and its message indexes), nothing but DataEnd, summary, footer
    assert outcome > last_chunk
    assert set(kinds[last_chunk + 1:outcome]) <= {"MessageIndex"}
    assert kinds[outcome + 1] == "DataEnd" and kinds[-1] == "Footer"
