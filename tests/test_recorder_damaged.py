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
from mcap.records import Channel, Chunk, Message, Metadata
from mcap.stream_reader import StreamReader, breakup_chunk

from mwomr_hil.experiment.recorder import read_trial
from mwomr_hil.msgs import keys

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


# ------------------------------------------------------------------------ cut files
#: the keys a feedback-truth trial publishes once per step, all needed for one sample
PER_STEP = (keys.CMD, keys.TRUTH, keys.REF, keys.DIAG, keys.APPLIED)


def steps_before(path: Path, cut: int) -> int:
    """Control steps whose five per-step messages all lie in the chunks that end by byte
    ``cut``: the stamps common to the five keys, taken from the MCAP messages' publish_time
    (the recorder's copy of each message's timestamp), without decoding a payload."""
    topics: dict[int, str] = {}
    stamps: dict[str, set[int]] = {}
    with open(path, "rb") as fh:
        for rec in StreamReader(fh, emit_chunks=True).records:
            if fh.tell() > cut:
                break
            if isinstance(rec, Chunk):
                for r in breakup_chunk(rec):
                    if isinstance(r, Channel):
                        topics[r.id] = r.topic
                    elif isinstance(r, Message):
                        stamps.setdefault(topics[r.channel_id], set()).add(r.publish_time)
    sets = [next((v for t, v in stamps.items() if t.endswith("/" + k)), set())
            for k in PER_STEP]
    return len(set.intersection(*sets))


def cut_copy(src: Path, dst: Path, size: int) -> Path:
    dst.write_bytes(src.read_bytes()[:size])
    return dst


def record(recs: list[tuple[str, int, int, str]], kind: str, which: int = -1,
           name: str = "") -> tuple[int, int]:
    """(start, end) of the ``which``-th record of type ``kind`` (and ``name``)."""
    found = [(a, b) for k, a, b, n in recs if k == kind and (not name or n == name)]
    return found[which]


def test_a_cut_inside_the_last_chunk_is_an_incomplete_trial_of_the_earlier_chunks(
        recording: Path, tmp_path: Path) -> None:
    """What a killed recording leaves (the file ends inside a chunk: no outcome, no footer):
    read up to the last complete chunk, faulted with where the file ends and how many steps
    were recovered (docs/architecture.md section 5)."""
    recs = layout(recording)
    start, end = record(recs, "Chunk", -1)
    cut = cut_copy(recording, tmp_path / "cut.mcap", (start + end) // 2)
    expected = steps_before(recording, start)
    assert 0 < expected < STEPS  # the earlier chunks hold some steps, not all
    meta, res = read_trial(cut)
    assert meta["complete"] is False and meta["outcome"] is None
    assert res.samples == expected
    assert res.faulted == (
        "recording incomplete: the file has no outcome record and no proper end (the "
        "recording was killed, or the file was cut): its last complete record ends at byte "
        f"{start} of {(start + end) // 2}, the {(start + end) // 2 - start} bytes after it are "
        f"a cut record; read up to its last complete chunk: {expected} of the trial's "
        f"{STEPS} steps recovered")
    # the steps recovered are the file's first ones, unchanged
    _, full = read_trial(recording)
    assert full.samples == STEPS and full.faulted is None
    assert (res.truth == full.truth[:expected]).all() and (res.u == full.u[:expected]).all()
    # a cut exactly where that chunk starts (a recording killed right after a timer flush)
    at = cut_copy(recording, tmp_path / "at.mcap", start)
    _, res2 = read_trial(at)
    assert res2.samples == expected
    assert res2.faulted is not None and (
        f"it ends at byte {start}, after a complete record, without the MCAP footer; read up "
        f"to its last complete chunk: {expected} of the trial's {STEPS} steps") in res2.faulted


@pytest.mark.parametrize("where", ["after the outcome", "in the summary"])
def test_a_cut_after_the_outcome_is_never_a_pass(recording: Path, tmp_path: Path,
                                                 where: str) -> None:
    """Every step is in the file and the outcome says the trial ran clean, but the file has
    no footer: reported as faulted (exit 1), with a warning naming the file, not as passed."""
    recs = layout(recording)
    if where == "after the outcome":
        size = record(recs, "Metadata", name="mwomr.outcome")[1]
    else:
        size = record(recs, "Statistics")[1] + 3  # a few bytes into the record after it
    cut = cut_copy(recording, tmp_path / "cut.mcap", size)
    meta, res = read_trial(cut)
    assert meta["complete"] is False and meta["outcome"]["faulted"] == ""
    assert res.samples == STEPS
    assert res.faulted is not None
    assert res.faulted.startswith("recording truncated: the file was cut after its outcome "
                                  "record")
    assert res.faulted.endswith(f"{STEPS} of the trial's {STEPS} steps recovered")
    p = cli("report", str(cut), "--out", str(tmp_path / "r"), "--no-figures")
    assert p.returncode == 1, p.stderr
    assert f"mwomr-hil report: warning: {cut}: recording truncated" in p.stderr
    assert "Traceback" not in p.stderr
    rep = json.loads((tmp_path / "r" / "report.json").read_text())["trials"][0]
    assert (rep["samples"], rep["passed"], rep["faulted"]) == (STEPS, False, res.faulted)
    assert rep["gates_reasons"] == [f"trial faulted: {res.faulted}"]  # the gates hold
    assert f"- **csmc**: {res.faulted}" in (tmp_path / "r" / "report.md").read_text()


def test_a_trial_whose_only_complete_chunk_is_cut_reports_0_steps_and_why(
        recording: Path, tmp_path: Path) -> None:
    start, end = record(layout(recording), "Chunk", 0)
    cut = cut_copy(recording, tmp_path / "cut.mcap", (start + end) // 2)
    p = cli("report", str(cut), "--out", str(tmp_path / "r"), "--no-figures")
    assert p.returncode == 1, p.stderr
    rep = json.loads((tmp_path / "r" / "report.json").read_text())["trials"][0]
    assert (rep["samples"], rep["passed"]) == (0, False)
    assert rep["faulted"].startswith("recording incomplete: the file has no outcome record "
                                     "and no proper end")
    assert rep["faulted"].endswith(f"0 of the trial's {STEPS} steps recovered")
    assert f"warning: {cut}: recording incomplete" in p.stderr
