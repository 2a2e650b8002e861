"""The SQLite job journal: round trips, and corrupt or missing files set aside, not lost."""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import Any

from cell.journal import Journal


def _rec(job_id: str, kind: str, state: str, updated_s: float) -> dict[str, Any]:
    return {
        "job_id": job_id,
        "kind": kind,
        "spec": {"kind": kind},
        "state": state,
        "created_s": 0.0,
        "updated_s": updated_s,
    }


def test_missing_journal_is_reported_and_created(tmp_path: Path) -> None:
    j = Journal(tmp_path / "sub" / "j.sqlite")
    assert any("no journal" in n for n in j.notes)
    assert (tmp_path / "sub" / "j.sqlite").is_file()
    mode = sqlite3.connect(tmp_path / "sub" / "j.sqlite").execute("PRAGMA journal_mode").fetchone()
    assert mode[0] == "wal"
    j.close()


def test_jobs_and_ties_round_trip(tmp_path: Path) -> None:
    p = tmp_path / "j.sqlite"
    j = Journal(p)
    j.put_job(_rec("a", "tie", "queued", 1.0))
    j.put_job(_rec("b", "dock", "queued", 2.0))
    j.put_job(_rec("a", "tie", "tying", 3.0))
    j.tie_started("a", 0, 3, (0.9, 0.1, 0.5))
    j.tie_started("a", 0, 4, (0.9, 0.25, 0.5))
    j.tie_finished("a", 0, 3, "ok", {"message": ""})
    j.set_value("sim_state", {"x_m": 1.0})
    j.close()
    j2 = Journal(p)
    assert not j2.notes
    assert [r["job_id"] for r in j2.jobs()] == ["a", "b"]
    assert j2.jobs()[0]["state"] == "tying"
    rows = j2.ties("a")
    assert [(r.order, r.status) for r in rows] == [(3, "ok"), (4, "started")]
    assert rows[1].position_m == (0.9, 0.25, 0.5)
    assert j2.get_value("sim_state") == {"x_m": 1.0}
    j2.close()


def test_corrupt_journal_is_set_aside_not_deleted(tmp_path: Path) -> None:
    p = tmp_path / "j.sqlite"
    p.write_bytes(b"this is not an sqlite database" * 100)
    j = Journal(p)
    assert any("set aside" in n for n in j.notes)
    aside = list(tmp_path.glob("j.sqlite.corrupt-*"))
    assert len(aside) == 1
    assert aside[0].read_bytes().startswith(b"this is not")
    assert j.jobs() == []
    j.close()


def test_foreign_database_is_set_aside(tmp_path: Path) -> None:
    p = tmp_path / "j.sqlite"
    conn = sqlite3.connect(p)
    conn.execute("CREATE TABLE other (x)")
    conn.commit()
    conn.close()
    j = Journal(p)
    assert any("missing tables" in n for n in j.notes)
    assert len(list(tmp_path.glob("j.sqlite.corrupt-*"))) == 1
    j.close()


def test_rows_are_chained_and_a_clean_reopen_has_no_faults(tmp_path: Path) -> None:
    p = tmp_path / "j.sqlite"
    j = Journal(p)
    j.put_job(_rec("a", "tie", "tying", 1.0))
    j.tie_started("a", 0, 0, (0.9, 0.1, 0.5))
    j.tie_finished("a", 0, 0, "ok", {"message": ""})
    j.tie_started("a", 0, 1, (0.9, 0.25, 0.5))
    j.close()
    conn = sqlite3.connect(p)
    ties = conn.execute("SELECT ord, n, prev, h FROM ties ORDER BY n").fetchall()
    (ties_n, ties_h) = conn.execute("SELECT ties_n, ties_h FROM jobs").fetchone()
    conn.close()
    # Three tie writes: the last row is the head, chained on the one before.
    assert [(o, n) for o, n, _, _ in ties] == [(0, 2), (1, 3)]
    assert ties[1][2] == ties[0][3] and (ties_n, ties_h) == (3, ties[1][3])
    assert (tmp_path / "j.sqlite-head").is_file()
    j2 = Journal(p)
    assert j2.journal_faults == [] and not j2.notes
    assert [r.status for r in j2.ties("a")] == ["ok", "started"]
    j2.close()


def test_a_journal_older_than_its_witness_fails_its_unfinished_jobs(tmp_path: Path) -> None:
    """A backup restored over the journal (its witness kept): older than what was done."""
    p = tmp_path / "j.sqlite"
    j = Journal(p)
    j.put_job(_rec("a", "tie", "tying", 1.0))
    j.close()
    backup = p.read_bytes()
    j = Journal(p)
    j.tie_started("a", 0, 0, (0.9, 0.1, 0.5))
    j.close()
    p.write_bytes(backup)
    j2 = Journal(p)
    (rec,) = j2.jobs()
    assert rec["state"] == "failed" and rec["reason"].startswith("journal_corrupt: ")
    assert any("lost" in f for f in j2.journal_faults)
    assert len(list(tmp_path.glob("j.sqlite.corrupt-*"))) >= 1  # the files as found
    j2.close()
