"""The SQLite job journal: round trips, and corrupt or missing files set aside, not lost."""

from __future__ import annotations

import sqlite3
from pathlib import Path

from cell.journal import Journal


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
    j.put_job({"job_id": "a", "kind": "tie", "state": "queued", "updated_s": 1.0})
    j.put_job({"job_id": "b", "kind": "dock", "state": "queued", "updated_s": 2.0})
    j.put_job({"job_id": "a", "kind": "tie", "state": "tying", "updated_s": 3.0})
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
    assert rows[1].position_base_m == (0.9, 0.25, 0.5)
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
