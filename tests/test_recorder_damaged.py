"""Recordings that are cut, lack a channel or hold an undecodable message (recorder.py,
``read_trial``, ``mwomr-hil report``): every file here is a real recording of the CI smoke
trial, made by ``mwomr-hil run`` over Zenoh (the real Recorder), then cut with real byte cuts
or rewritten record by record with the mcap Writer."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from mwomr_hil.experiment.config import load_experiment
from mwomr_hil.experiment.manager import ManagerNode, run_trial_distributed
from mwomr_hil.experiment.recorder import RecorderError, decode_channel, read_trial
from mwomr_hil.msgs import keys

from nodes_support import endpoint, isolated, robot_id, write_experiment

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


# ------------------------------------------------------ rewritten files (mcap Writer)
def rewrite(src: Path, dst: Path, drop: str | None = None,
            edit: Callable[[str, int, bytes], bytes] | None = None) -> Path:
    """Copy a recording record by record with the mcap Writer, in its order (attachments,
    metadata, messages with their schemas and channels, the outcome after the last message):
    every message but those of the channel ending in ``drop``, each one's data through
    ``edit(topic, index on its channel, data)``."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    new_sid: dict[int, int] = {}
    new_cid: dict[int, int] = {}
    index: dict[int, int] = {}
    with open(src, "rb") as fi, open(dst, "wb") as fo:
        w = Writer(fo, compression=CompressionType.ZSTD)
        for rec in StreamReader(fi).records:
            if isinstance(rec, Header):
                w.start(profile=rec.profile, library=rec.library)
            elif isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                ch = channels[rec.channel_id]
                if drop is not None and ch.topic.endswith("/" + drop):
                    continue
                if rec.channel_id not in new_cid:
                    sc = schemas[ch.schema_id]
                    if sc.id not in new_sid:
                        new_sid[sc.id] = w.register_schema(sc.name, sc.encoding, sc.data)
                    new_cid[ch.id] = w.register_channel(ch.topic, ch.message_encoding,
                                                        new_sid[sc.id], dict(ch.metadata))
                i = index[ch.id] = index.get(ch.id, -1) + 1
                data = edit(ch.topic, i, rec.data) if edit else rec.data
                w.add_message(new_cid[ch.id], log_time=rec.log_time, data=data,
                              publish_time=rec.publish_time, sequence=rec.sequence)
            elif isinstance(rec, Attachment):
                w.flush()
                w.add_attachment(rec.log_time, rec.create_time, rec.name, rec.media_type,
                                 rec.data)
            elif isinstance(rec, Metadata):
                w.flush()  # after the messages before it, as the recorder writes it
                w.add_metadata(rec.name, dict(rec.metadata))
        w.finish()
    return dst


@pytest.mark.parametrize("key", [keys.REF, keys.TRUTH, keys.DIAG, keys.CMD, keys.APPLIED])
def test_a_finished_trial_missing_a_channel_is_an_error_naming_key_and_file(
        recording: Path, tmp_path: Path, key: str) -> None:
    robot = read_trial(recording)[0]["trial"].robot_id
    bad = rewrite(recording, tmp_path / "bad.mcap", drop=key)
    before = bad.read_bytes()
    with pytest.raises(RecorderError) as err:
        read_trial(bad)
    assert str(err.value).startswith(f"no messages on mwomr/{robot}/{key} in {bad}: the "
                                     "trial ran to the end")
    p = cli("report", str(bad), "--out", str(tmp_path / "r"), "--no-figures")
    assert p.returncode == 2, (p.returncode, p.stderr)
    assert f"no messages on mwomr/{robot}/{key} in {bad}" in p.stderr
    assert "Traceback" not in p.stderr
    assert not (tmp_path / "r" / "report.json").exists()  # no report that looks like one
    assert bad.read_bytes() == before  # the input is left as it was


def test_the_copy_itself_reads_as_the_original(recording: Path, tmp_path: Path) -> None:
    """The rewriter of the tests above changes only what it is told to: its full copy reads
    exactly as the recording (else an error above could come from the copy)."""
    meta, res = read_trial(rewrite(recording, tmp_path / "copy.mcap"))
    meta0, res0 = read_trial(recording)
    assert meta["complete"] and res.faulted is None and meta["counts"] == meta0["counts"]
    assert (res.t == res0.t).all() and (res.truth == res0.truth).all()
    assert (res.u == res0.u).all() and meta["dropped"] == {}


def test_an_undecodable_message_is_dropped_counted_and_named(recording: Path,
                                                             tmp_path: Path) -> None:
    """cmd/wheels message 100 (step 100) gets a field its type does not have: the message
    is dropped and counted, the other 799 steps are used, and the warning names the channel
    and the message's log time."""
    def garbage(topic: str, i: int, data: bytes) -> bytes:
        if topic.endswith("/" + keys.CMD) and i == 100:
            return data[:-1] + b',"garbage":1}'
        return data
    bad = rewrite(recording, tmp_path / "bad.mcap", edit=garbage)
    with open(bad, "rb") as fh:
        log_time = [m.log_time for _, c, m in make_reader(fh).iter_messages()
                    if c.topic.endswith("/" + keys.CMD)]
    meta, res = read_trial(bad)
    _, full = read_trial(recording)
    robot = meta["trial"].robot_id
    assert res.samples == STEPS - 1
    # ... and the trial is not taken for a whole one: a clean lockstep trial has every step
    assert res.faulted == (f"recording incomplete: {STEPS - 1} of the trial's {STEPS} steps "
                           "are in the file (the trial ran to the end, so messages were lost "
                           "or removed: see the recorder's seq_gaps and dropped messages)")
    np.testing.assert_array_equal(res.t, np.delete(full.t, 100))  # step 100 is left out
    np.testing.assert_array_equal(res.u, np.delete(full.u, 100, axis=0))
    dropped = {keys.CMD: {"topic": f"mwomr/{robot}/{keys.CMD}", "count": 1,
                          "log_time_ns": log_time[100],
                          "error": "Object contains unknown field `garbage`"}}
    assert meta["dropped"] == res.meta["dropped_messages"] == dropped
    # decode_channel, which returns every message of a key, refuses instead, as precisely
    with pytest.raises(RecorderError) as err:
        decode_channel(bad, keys.CMD)
    assert str(err.value) == (f"{bad}: undecodable message on mwomr/{robot}/{keys.CMD} at log "
                              f"time {log_time[100]} ns: Object contains unknown field "
                              "`garbage`")
    p = cli("report", str(bad), "--out", str(tmp_path / "r"), "--no-figures")
    assert p.returncode == 1, p.stderr  # reported, as a faulted trial
    text = (f"1 undecodable message dropped: mwomr/{robot}/{keys.CMD}: 1 (the first at log "
            f"time {log_time[100]} ns: Object contains unknown field `garbage`)")
    assert f"mwomr-hil report: warning: {bad}: {text}" in p.stderr
    rep = json.loads((tmp_path / "r" / "report.json").read_text())["trials"][0]
    assert rep["samples"] == STEPS - 1 and rep["dropped_messages"] == dropped
    assert f"- csmc: `{bad}`; {text}" in (tmp_path / "r" / "report.md").read_text()


def test_a_live_trial_that_faults_at_its_start_is_a_fault_not_a_file_error(
        tmp_path: Path) -> None:
    """No node answers 'prepare': the manager records the trial's metadata and its outcome
    (faulted) and nothing that the steps publish; read back, that is the trial's fault with 0
    samples, not a missing-channel error of the file."""
    robot = robot_id()
    cfg = write_experiment(tmp_path / "exp.yaml", robot=robot, startup_s=1.0)
    exp = load_experiment(cfg)
    path = tmp_path / "t.mcap"
    with isolated(listen=endpoint()).open() as s, ManagerNode(s, robot) as mgr:
        res = run_trial_distributed(mgr, exp, exp.trials[0], path)
    assert res.samples == 0
    assert res.faulted is not None and res.faulted.startswith(
        "nodes not ready within timeouts.startup_s = 1 s")
    meta, again = read_trial(path)
    assert meta["complete"] and again.faulted == res.faulted and again.samples == 0
    assert keys.CMD not in meta["counts"] and keys.TRUTH not in meta["counts"]
    p = cli("report", str(path), "--out", str(tmp_path / "r"), "--no-figures")
    assert p.returncode == 1, p.stderr
    assert json.loads((tmp_path / "r" / "report.json").read_text())["trials"][0][
        "faulted"] == res.faulted
