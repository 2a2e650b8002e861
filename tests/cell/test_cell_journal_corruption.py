"""A corrupt journal never crashes the service and never gets anything tied twice.

- garbage inside a row (SQLite's integrity check passes): the row is quarantined with its
  raw bytes, the fault is in the cell state, and its job is failed `journal_corrupt`;
- a file SQLite cannot use: set aside (renamed, kept), a fresh journal, a fault;
- garbage in the -wal after a crash (SQLite drops the frames from the first bad one on):
  the chain head / witness detect the lost commits, the job is failed, nothing re-runs;
- a `done` job whose row reverts to an older `tying` row never runs again;
- `rebar-cell serve` on a corrupted journal serves (no traceback exit, no crash loop).

No sleeps order anything: the runner is inspected after it loaded the journal (its queue is
what it would run), the subprocess is waited on through its liveliness token.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import sqlite3
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from cell.assembly import build_cell
from cell.config import config_from_dict
from cell.jobs import JobRunner
from cell.journal import Journal
from cell.schemas import JobRecord, JobState
from cell.service import CellClient, free_tcp_endpoint

REPO = Path(__file__).resolve().parents[2]
HALF = {"fx": 455.0, "fy": 455.0, "cx": 320.0, "cy": 180.0, "width": 640, "height": 360}

POSITIONS = [(0.9, -0.15, 0.5), (0.9, 0.0, 0.5), (0.9, 0.15, 0.5)]


def _record(job_id: str, state: JobState, done: int = 0, **kw: Any) -> dict[str, Any]:
    rec = JobRecord(
        job_id=job_id,
        kind="tie",
        spec={"kind": "tie", "max_count": None, "order_method": "plane"},
        state=state,
        created_s=1.0,
        updated_s=2.0 + done,
        **kw,
    )
    rec.progress.done = done
    rec.progress.total = len(POSITIONS)
    return rec.model_dump(mode="json")


def _write_job(j: Journal, job_id: str, *, finish: bool = True) -> None:
    """A tie job as the runner journals it: tying, three ties, then (optionally) done."""
    j.put_job(_record(job_id, JobState.QUEUED))
    j.put_job(_record(job_id, JobState.TYING))
    for k, pos in enumerate(POSITIONS):
        j.tie_started(job_id, 0, k, pos)
        j.tie_finished(job_id, 0, k, "ok", {"base_T_tcp": None, "message": "", "timings_s": {}})
        j.put_job(_record(job_id, JobState.TYING, done=k + 1))
    if finish:
        j.put_job(_record(job_id, JobState.DONE, done=len(POSITIONS)))


@pytest.fixture
def cell() -> Iterator[Any]:
    c = build_cell(config_from_dict({"camera": {"intrinsics": HALF}}))
    c.connect()
    yield c
    c.close()


def _runner(cell: Any, path: Path) -> JobRunner:
    """What the service does at start-up: open the journal, load it into a runner."""
    return JobRunner(cell, Journal(path))


def _journal_faults(r: JobRunner) -> list[str]:
    return [f for f in r.cell_state().faults if "journal" in f]


def _quarantined(path: Path) -> list[tuple[Any, ...]]:
    conn = sqlite3.connect(path)
    conn.text_factory = bytes
    try:
        return conn.execute("SELECT tbl, row_key, raw, reason FROM quarantine").fetchall()
    finally:
        conn.close()


def _tie_count(path: Path, job_id: str) -> int:
    conn = sqlite3.connect(path)
    try:
        return int(
            conn.execute("SELECT COUNT(*) FROM ties WHERE job_id=?", (job_id,)).fetchone()[0]
        )
    finally:
        conn.close()


def _assert_not_resumed(r: JobRunner, job_id: str) -> None:
    rec = r.get(job_id)
    assert rec.state == JobState.FAILED, rec
    assert rec.reason is not None and rec.reason.startswith("journal_corrupt: "), rec.reason
    # The queue is what the runner's loop would run: the job is not in it.
    assert job_id not in r._queue
    assert job_id not in r._resumed


# -- garbage inside a row ------------------------------------------------------------------

GARBAGE = {
    "invalid_utf8": b"\xff\xfe\x00garbage\x80\x81{",
    "not_json": b'{"job_id": "j1", "kind": "tie", "sta\x00te": tyi',
    # Valid JSON that fails the JobRecord schema.
    "bad_record": json.dumps({"job_id": "j1", "kind": "tie", "state": "tying"}).encode(),
}


@pytest.mark.timeout(120)
@pytest.mark.parametrize("what", sorted(GARBAGE))
def test_garbage_in_a_job_row_is_quarantined_and_its_job_failed(
    tmp_path: Path, cell: Any, what: str
) -> None:
    p = tmp_path / "j.sqlite"
    j = Journal(p)
    _write_job(j, "j1", finish=False)
    j.put_job(_record("j2", JobState.QUEUED))
    j.close()
    conn = sqlite3.connect(p)
    with conn:
        conn.execute("UPDATE jobs SET record=CAST(? AS TEXT) WHERE job_id='j1'", (GARBAGE[what],))
    assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    conn.close()

    r = _runner(cell, p)  # no exception: the service would start
    try:
        _assert_not_resumed(r, "j1")
        # The other job is untouched and would run.
        assert r.get("j2").state == JobState.QUEUED and "j2" in r._queue
        faults = _journal_faults(r)
        assert faults and any("j1" in f for f in faults), r.cell_state().faults
        q = [row for row in _quarantined(p) if row[0] == b"jobs"]
        assert len(q) == 1 and q[0][1] == b"j1"
        assert q[0][2] == GARBAGE[what]  # the raw content is kept, byte for byte
        assert _tie_count(p, "j1") == 3  # its ties are kept too
    finally:
        r.journal.close()
    # Started again: the fault was dealt with (quarantined, job failed), nothing crashes.
    r2 = _runner(cell, p)
    try:
        assert r2.get("j1").state == JobState.FAILED
        assert "j1" not in r2._queue
    finally:
        r2.journal.close()


@pytest.mark.timeout(120)
def test_a_job_row_edited_in_place_fails_its_checksum(tmp_path: Path, cell: Any) -> None:
    """Valid JSON of a valid record, but not what was written: the row hash catches it."""
    p = tmp_path / "j.sqlite"
    j = Journal(p)
    _write_job(j, "j1")
    j.close()
    conn = sqlite3.connect(p)
    with conn:
        (raw,) = conn.execute("SELECT record FROM jobs WHERE job_id='j1'").fetchone()
        edited = json.loads(raw) | {"state": "tying"}
        conn.execute(
            "UPDATE jobs SET state='tying', record=? WHERE job_id='j1'", (json.dumps(edited),)
        )
    conn.close()
    r = _runner(cell, p)
    try:
        _assert_not_resumed(r, "j1")
        assert _journal_faults(r)
        assert [row[1] for row in _quarantined(p)] == [b"j1"]
    finally:
        r.journal.close()


@pytest.mark.timeout(120)
def test_garbage_in_a_tie_row_fails_its_job(tmp_path: Path, cell: Any) -> None:
    p = tmp_path / "j.sqlite"
    j = Journal(p)
    _write_job(j, "j1", finish=False)
    j.close()
    conn = sqlite3.connect(p)
    with conn:
        conn.execute(
            "UPDATE ties SET result=CAST(? AS TEXT) WHERE job_id='j1' AND ord=1", (b"\xff{\x00",)
        )
    conn.close()
    r = _runner(cell, p)
    try:
        _assert_not_resumed(r, "j1")
        assert any("j1" in f for f in _journal_faults(r))
        q = [row for row in _quarantined(p) if row[0] == b"ties"]
        assert len(q) == 1 and q[0][2] == b"\xff{\x00"
    finally:
        r.journal.close()


# -- a file SQLite cannot use ----------------------------------------------------------------


@pytest.mark.timeout(120)
@pytest.mark.parametrize("how", ["truncated", "garbage_header"])
def test_unusable_file_is_set_aside_fresh_journal_and_fault(
    tmp_path: Path, cell: Any, how: str
) -> None:
    p = tmp_path / "j.sqlite"
    j = Journal(p)
    _write_job(j, "j1", finish=False)
    for k in range(40):  # enough pages that a truncation cuts into the tables
        j.set_value(f"pad/{k}", "x" * 2000)
    j.close()
    data = p.read_bytes()
    if how == "truncated":
        p.write_bytes(data[: len(data) // 3])
    else:
        p.write_bytes(b"\x00garbage!" * 20 + data[180:])
    original = p.read_bytes()

    r = _runner(cell, p)
    try:
        aside = [f for f in tmp_path.glob("j.sqlite.corrupt-*") if not f.name.endswith("-wal")]
        aside = [f for f in aside if not f.name.endswith(("-shm", "-head"))]
        assert len(aside) == 1 and aside[0].read_bytes() == original  # kept as it was
        assert r.list() == []  # a fresh journal: nothing resumed, nothing tied blind
        faults = _journal_faults(r)
        assert faults and any("set aside" in f for f in faults), r.cell_state().faults
        assert r.journal.journal_faults == faults
    finally:
        r.journal.close()


# -- garbage in the -wal after a crash ------------------------------------------------------


def _crash_copy(src: Path, dst_dir: Path) -> Path:
    """The journal's files as a SIGKILL leaves them: copied while the writer is open, so
    the -wal has not been checkpointed into the database."""
    dst_dir.mkdir()
    for f in src.parent.glob(src.name + "*"):
        shutil.copy2(f, dst_dir / f.name)
    assert (dst_dir / (src.name + "-wal")).stat().st_size > 0
    return dst_dir / src.name


def _corrupt_wal_tail(db: Path, frames: int, seed: int = 0) -> int:
    wal = db.with_name(db.name + "-wal")
    data = bytearray(wal.read_bytes())
    page = int.from_bytes(data[8:12], "big")
    size = 24 + page
    n = (len(data) - 32) // size
    assert n > frames
    rnd = random.Random(seed)
    for k in range(n - frames, n):
        off = 32 + k * size + 24  # the page content of the frame
        data[off : off + page] = rnd.randbytes(page)
    wal.write_bytes(bytes(data))
    return n


def _peek_state(db: Path, job_id: str, tmp: Path) -> str | None:
    """What plain SQLite recovers from the files (on a copy: closing checkpoints)."""
    peek = tmp / "peek"
    peek.mkdir()
    for f in db.parent.glob(db.name + "*"):
        shutil.copy2(f, peek / f.name)
    conn = sqlite3.connect(peek / db.name)
    try:
        row = conn.execute("SELECT state FROM jobs WHERE job_id=?", (job_id,)).fetchone()
    finally:
        conn.close()
    return None if row is None else str(row[0])


@pytest.mark.timeout(120)
@pytest.mark.parametrize("frames", [1, 2, 3, 5, 8])
def test_garbage_in_the_wal_tail_is_detected_or_harmless(
    tmp_path: Path, cell: Any, frames: int
) -> None:
    j = Journal(tmp_path / "live" / "j.sqlite")
    _write_job(j, "j1")
    copy = _crash_copy(j.path, tmp_path / "crash")
    j.close()
    _corrupt_wal_tail(copy, frames, seed=frames)
    seen = _peek_state(copy, "j1", tmp_path)
    r = _runner(cell, copy)
    try:
        rec = r.get("j1") if seen is not None else None
        if rec is not None and rec.state == JobState.DONE:
            assert seen == "done"  # intact: the lost frames did not touch the job
        elif rec is not None:
            _assert_not_resumed(r, "j1")
            assert _journal_faults(r)
        # Whatever SQLite dropped: nothing is queued to run, nothing will be tied.
        assert not r._queue
    finally:
        r.journal.close()


@pytest.mark.timeout(120)
def test_lost_wal_frames_revert_a_done_job_and_are_detected(tmp_path: Path, cell: Any) -> None:
    """The tester's case: the done job went back to `tying`; it must not tie again."""
    j = Journal(tmp_path / "live" / "j.sqlite")
    _write_job(j, "j1")
    copy = _crash_copy(j.path, tmp_path / "crash")
    j.close()
    # Lose the last commits, up to and including the `done` (found by trying: the count
    # of frames per commit depends on the pages each write touches).
    for frames in range(1, 20):
        trial = tmp_path / f"trial{frames}"
        shutil.copytree(copy.parent, trial)
        _corrupt_wal_tail(trial / copy.name, frames)
        peek_dir = tmp_path / f"peek{frames}"
        peek_dir.mkdir()
        if _peek_state(trial / copy.name, "j1", peek_dir) == "tying":
            break
    else:
        pytest.fail("corrupting the -wal tail never reverted the job")
    r = _runner(cell, trial / copy.name)
    try:
        _assert_not_resumed(r, "j1")
        faults = _journal_faults(r)
        assert faults, r.cell_state().faults
        # The files as found are kept for inspection (the -wal with its garbage).
        kept = list(trial.glob("j.sqlite.corrupt-*-wal"))
        assert len(kept) == 1
    finally:
        r.journal.close()


# -- a done job whose row reverts -----------------------------------------------------------


@pytest.mark.timeout(120)
def test_done_job_whose_row_reverts_to_tying_never_runs_again(tmp_path: Path, cell: Any) -> None:
    """An older version of the job row (a page from before the last commits) over a newer
    set of tie rows: the job row looks older than its ties."""
    p = tmp_path / "j.sqlite"
    j = Journal(p)
    j.put_job(_record("j1", JobState.QUEUED))
    j.put_job(_record("j1", JobState.TYING))
    j.tie_started("j1", 0, 0, POSITIONS[0])
    j.tie_finished("j1", 0, 0, "ok", {"base_T_tcp": None, "message": "", "timings_s": {}})
    j.put_job(_record("j1", JobState.TYING, done=1))
    conn = sqlite3.connect(p)
    old = conn.execute("SELECT * FROM jobs WHERE job_id='j1'").fetchone()
    conn.close()
    for k, pos in enumerate(POSITIONS[1:], start=1):
        j.tie_started("j1", 0, k, pos)
        j.tie_finished("j1", 0, k, "ok", {"base_T_tcp": None, "message": "", "timings_s": {}})
        j.put_job(_record("j1", JobState.TYING, done=k + 1))
    j.put_job(_record("j1", JobState.DONE, done=3))
    j.close()
    conn = sqlite3.connect(p)
    with conn:
        marks = ",".join("?" * len(old))
        conn.execute(f"INSERT OR REPLACE INTO jobs VALUES ({marks})", old)
    conn.close()

    r = _runner(cell, p)
    try:
        _assert_not_resumed(r, "j1")
        assert _journal_faults(r)
        assert _tie_count(p, "j1") == 3
    finally:
        r.journal.close()


# -- old journals ----------------------------------------------------------------------------

_V1_DDL = """
CREATE TABLE jobs (job_id TEXT PRIMARY KEY, seq INTEGER NOT NULL, kind TEXT NOT NULL,
    state TEXT NOT NULL, record TEXT NOT NULL, updated_s REAL NOT NULL);
CREATE TABLE ties (job_id TEXT NOT NULL, zone INTEGER NOT NULL, ord INTEGER NOT NULL,
    x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL, status TEXT NOT NULL,
    result TEXT NOT NULL, PRIMARY KEY (job_id, zone, ord));
CREATE TABLE kv (key TEXT PRIMARY KEY, value TEXT NOT NULL);
INSERT INTO kv VALUES ('schema_version', '1');
"""


@pytest.mark.timeout(120)
def test_pre_checksum_journal_loads_migrates_and_resumes(tmp_path: Path, cell: Any) -> None:
    p = tmp_path / "j.sqlite"
    conn = sqlite3.connect(p)
    conn.execute("PRAGMA journal_mode=WAL")
    conn.executescript(_V1_DDL)
    rec = _record("old", JobState.TYING, done=1)
    with conn:
        conn.execute(
            "INSERT INTO jobs VALUES ('old', 1, 'tie', 'tying', ?, 2.0)", (json.dumps(rec),)
        )
        conn.execute(
            "INSERT INTO ties VALUES ('old', 0, 0, 0.9, 0.0, 0.5, 'ok', ?)",
            (json.dumps({"message": ""}),),
        )
        conn.execute("INSERT INTO kv VALUES ('sim_state', ?)", (json.dumps({"x_m": 0.0}),))
    conn.close()

    r = _runner(cell, p)
    try:
        assert r.journal.journal_faults == []
        assert r.get("old").state == JobState.TYING and "old" in r._resumed  # resumed
        assert [row.status for row in r.journal.ties("old")] == ["ok"]
        # New writes of the migrated journal are chained; it reopens clean.
        r.journal.tie_started("old", 0, 1, POSITIONS[2])
        r.journal.tie_finished("old", 0, 1, "ok", {"message": ""})
        r.journal.put_job(_record("old", JobState.TYING, done=2))
    finally:
        r.journal.close()
    j2 = Journal(p)
    try:
        assert j2.journal_faults == []
        assert [row.status for row in j2.ties("old")] == ["ok", "ok"]
        assert j2.get_value("sim_state") == {"x_m": 0.0}
    finally:
        j2.close()


# -- the service on a corrupted journal --------------------------------------------------------


@pytest.mark.timeout(180)
def test_serve_on_a_corrupted_journal_serves_with_the_fault_in_state(tmp_path: Path) -> None:
    db = tmp_path / "journal.sqlite"
    j = Journal(db)
    _write_job(j, "j1", finish=False)
    j.close()
    conn = sqlite3.connect(db)
    with conn:
        conn.execute("UPDATE jobs SET record=CAST(? AS TEXT) WHERE job_id='j1'", (b"\xff\x00{",))
        conn.execute("UPDATE kv SET value=CAST(? AS TEXT) WHERE key='sim_state'", (b"\xfe",))
    conn.close()
    endpoint = free_tcp_endpoint()
    cfg = tmp_path / "cell.toml"
    cfg.write_text(
        f"""
cell_id = "corrupt"
journal_path = "{db}"
[camera.intrinsics]
fx = 455.0
fy = 455.0
cx = 320.0
cy = 180.0
width = 640
height = 360
[zenoh]
listen = ["{endpoint}"]
""",
        encoding="utf-8",
    )
    log = tmp_path / "serve.log"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cell.cli", "serve", "--config", str(cfg)],
        cwd=REPO,
        stdout=log.open("ab"),
        stderr=subprocess.STDOUT,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    client = CellClient("corrupt", [endpoint], timeout_s=10.0)
    try:
        assert client.wait_alive(60.0), (proc.poll(), log.read_text())
        state = client.state()
        assert any("journal" in f and "j1" in f for f in state["faults"]), state
        rec = client.job("j1")
        assert rec["state"] == "failed" and rec["reason"].startswith("journal_corrupt: "), rec
        assert proc.poll() is None
    finally:
        client.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(15.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5.0)
    assert proc.returncode == 0, log.read_text()[-3000:]
    assert "Traceback" not in log.read_text()
