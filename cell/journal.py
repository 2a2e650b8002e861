"""The job journal: SQLite (stdlib, WAL) of jobs and per-intersection outcomes.

Write-ahead rule: the service writes the journal before it publishes the matching event,
and marks an intersection `started` before it triggers the tool, so a crash at any point
leaves the journal at or ahead of what anyone was told. On restart the job that was running
is resumed (see `cell.jobs`): it re-perceives and matches the intersections already tied (or
started: the tool may have fired) by position, and never ties them again.

A journal that cannot be opened, fails `PRAGMA integrity_check` or lacks the expected
tables is renamed to `<name>.corrupt-<UTC stamp>` (with its -wal/-shm files) and a new one
is started; a missing one is started fresh. Both are reported in `Journal.notes` and logged,
never silently deleted.
"""

from __future__ import annotations

import json
import logging
import sqlite3
import threading
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
_TABLES = {"jobs", "ties", "kv"}

_DDL = """
CREATE TABLE IF NOT EXISTS jobs (
    job_id TEXT PRIMARY KEY,
    seq INTEGER NOT NULL,
    kind TEXT NOT NULL,
    state TEXT NOT NULL,
    record TEXT NOT NULL,
    updated_s REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS ties (
    job_id TEXT NOT NULL,
    zone INTEGER NOT NULL,
    ord INTEGER NOT NULL,
    x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL,
    status TEXT NOT NULL,
    result TEXT NOT NULL,
    PRIMARY KEY (job_id, zone, ord)
);
CREATE TABLE IF NOT EXISTS kv (key TEXT PRIMARY KEY, value TEXT NOT NULL);
"""


@dataclass(frozen=True)
class TieRow:
    job_id: str
    zone: int
    order: int
    position_base_m: tuple[float, float, float]
    status: str  # "started", then the tie result ("ok", "jam", ...)
    result: dict[str, Any]


class Journal:
    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self.notes: list[str] = []
        self._lock = threading.RLock()
        self._conn = self._open()

    # -- opening -------------------------------------------------------------------------

    def _set_aside(self, why: str) -> None:
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S%fZ")
        moved = self.path.with_name(f"{self.path.name}.corrupt-{stamp}")
        self.path.rename(moved)
        for suffix in ("-wal", "-shm"):
            side = self.path.with_name(self.path.name + suffix)
            if side.exists():
                side.rename(moved.with_name(moved.name + suffix))
        note = f"journal {self.path} is unusable ({why}): set aside as {moved}, starting a new one"
        log.error(note)
        self.notes.append(note)

    def _connect(self) -> sqlite3.Connection:
        conn = sqlite3.connect(self.path, check_same_thread=False, timeout=5.0)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=FULL")
        return conn

    def _open(self) -> sqlite3.Connection:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if not self.path.exists():
            note = f"no journal at {self.path}: starting a new one"
            log.info(note)
            self.notes.append(note)
        else:
            why = self._check_existing()
            if why is not None:
                self._set_aside(why)
        conn = self._connect()
        with conn:
            conn.executescript(_DDL)
            conn.execute(
                "INSERT OR IGNORE INTO kv(key, value) VALUES ('schema_version', ?)",
                (str(SCHEMA_VERSION),),
            )
        return conn

    def _check_existing(self) -> str | None:
        try:
            conn = sqlite3.connect(self.path, timeout=5.0)
            try:
                ok = conn.execute("PRAGMA integrity_check").fetchone()
                if ok is None or ok[0] != "ok":
                    return f"integrity check failed: {ok}"
                names = {
                    r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")
                }
                if not _TABLES <= names:
                    return f"missing tables {sorted(_TABLES - names)}"
                row = conn.execute("SELECT value FROM kv WHERE key='schema_version'").fetchone()
                if row is None or int(row[0]) != SCHEMA_VERSION:
                    return f"schema version {row and row[0]!r}, expected {SCHEMA_VERSION}"
            finally:
                conn.close()
        except (sqlite3.DatabaseError, ValueError) as err:
            return f"{type(err).__name__}: {err}"
        return None

    def close(self) -> None:
        with self._lock:
            try:
                self._conn.close()
            except sqlite3.Error:
                pass

    # -- jobs ----------------------------------------------------------------------------

    def next_seq(self) -> int:
        with self._lock:
            row = self._conn.execute("SELECT COALESCE(MAX(seq), 0) FROM jobs").fetchone()
            return int(row[0]) + 1

    def put_job(self, record: dict[str, Any], seq: int | None = None) -> None:
        with self._lock, self._conn:
            if seq is None:
                row = self._conn.execute(
                    "SELECT seq FROM jobs WHERE job_id=?", (record["job_id"],)
                ).fetchone()
                seq = int(row[0]) if row else self.next_seq()
            self._conn.execute(
                "INSERT INTO jobs(job_id, seq, kind, state, record, updated_s) "
                "VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT(job_id) DO UPDATE SET "
                "state=excluded.state, record=excluded.record, updated_s=excluded.updated_s",
                (
                    record["job_id"],
                    seq,
                    record["kind"],
                    record["state"],
                    json.dumps(record),
                    float(record.get("updated_s", 0.0)),
                ),
            )

    def jobs(self) -> list[dict[str, Any]]:
        with self._lock:
            rows = self._conn.execute("SELECT record FROM jobs ORDER BY seq").fetchall()
        return [json.loads(r[0]) for r in rows]

    # -- ties ----------------------------------------------------------------------------

    def tie_started(
        self, job_id: str, zone: int, order: int, position_base_m: tuple[float, float, float]
    ) -> None:
        """Before the tool fires: from now on this intersection counts as possibly tied."""
        x, y, z = (float(v) for v in position_base_m)
        with self._lock, self._conn:
            self._conn.execute(
                "INSERT OR REPLACE INTO ties(job_id, zone, ord, x, y, z, status, result) "
                "VALUES (?, ?, ?, ?, ?, ?, 'started', '{}')",
                (job_id, zone, order, x, y, z),
            )

    def tie_finished(
        self, job_id: str, zone: int, order: int, status: str, result: dict[str, Any]
    ) -> None:
        with self._lock, self._conn:
            self._conn.execute(
                "UPDATE ties SET status=?, result=? WHERE job_id=? AND zone=? AND ord=?",
                (status, json.dumps(result), job_id, zone, order),
            )

    def ties(self, job_id: str, zone: int | None = None) -> list[TieRow]:
        q = "SELECT job_id, zone, ord, x, y, z, status, result FROM ties WHERE job_id=?"
        args: tuple[Any, ...] = (job_id,)
        if zone is not None:
            q += " AND zone=?"
            args = (job_id, zone)
        with self._lock:
            rows = self._conn.execute(q + " ORDER BY zone, ord", args).fetchall()
        return [
            TieRow(r[0], int(r[1]), int(r[2]), (r[3], r[4], r[5]), r[6], json.loads(r[7]))
            for r in rows
        ]

    # -- key/value (the simulated world's state, so a restarted sim stands where it was) --

    def set_value(self, key: str, value: Any) -> None:
        with self._lock, self._conn:
            self._conn.execute(
                "INSERT OR REPLACE INTO kv(key, value) VALUES (?, ?)", (key, json.dumps(value))
            )

    def get_value(self, key: str) -> Any:
        with self._lock:
            row = self._conn.execute("SELECT value FROM kv WHERE key=?", (key,)).fetchone()
        return None if row is None else json.loads(row[0])
