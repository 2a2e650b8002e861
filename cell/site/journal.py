"""The coordinator's own journal (sqlite, WAL): site jobs with their zones, the newest
epoch of every zone, the cells' measured speeds, and the site's tie ledger.

Every change is committed before anything acts on it: the next epoch of a zone is written
before its grant is sent, a tie record before its acknowledgement. A restarted coordinator
reads the jobs back and goes on (`SiteCoordinator`), and never grants an epoch twice.
"""

from __future__ import annotations

import json
import sqlite3
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cell.site.schemas import SiteJobRecord, TieRecord

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (job_id TEXT PRIMARY KEY, body TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS epochs (zone_key TEXT PRIMARY KEY, epoch INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS kv (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS ties (
    zone_key TEXT NOT NULL, cell_id TEXT NOT NULL, job_id TEXT NOT NULL, ord INTEGER NOT NULL,
    epoch INTEGER NOT NULL, status TEXT NOT NULL, x REAL, y REAL, z REAL,
    clock_s REAL, truth TEXT, started_clock_s REAL,
    PRIMARY KEY (zone_key, cell_id, job_id, ord)
);
"""


@dataclass(frozen=True)
class LedgerRow:
    zone_key: str
    cell_id: str
    job_id: str
    order: int
    epoch: int
    status: str
    position_m: tuple[float, float, float]
    clock_s: float
    truth_site_m: list[float] | None
    started_clock_s: float


class SiteJournal:
    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._conn = sqlite3.connect(str(path), check_same_thread=False, isolation_level=None)
        self._conn.execute("PRAGMA journal_mode=WAL")
        self._conn.execute("PRAGMA synchronous=FULL")
        self._conn.executescript(_SCHEMA)
        self._lock = threading.Lock()

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    # -- jobs ------------------------------------------------------------------------------

    def put_job(self, rec: SiteJobRecord) -> None:
        with self._lock:
            self._conn.execute(
                "INSERT OR REPLACE INTO jobs VALUES (?, ?)", (rec.job_id, rec.model_dump_json())
            )

    def jobs(self) -> list[SiteJobRecord]:
        with self._lock:
            rows = self._conn.execute("SELECT body FROM jobs ORDER BY rowid").fetchall()
        return [SiteJobRecord.model_validate_json(r[0]) for r in rows]

    # -- epochs ----------------------------------------------------------------------------

    def next_epoch(self, zone_key: str) -> int:
        """The zone's next epoch, journalled before it is used."""
        with self._lock:
            row = self._conn.execute(
                "SELECT epoch FROM epochs WHERE zone_key=?", (zone_key,)
            ).fetchone()
            epoch = (int(row[0]) if row else 0) + 1
            self._conn.execute("INSERT OR REPLACE INTO epochs VALUES (?, ?)", (zone_key, epoch))
            return epoch

    def epoch(self, zone_key: str) -> int:
        with self._lock:
            row = self._conn.execute(
                "SELECT epoch FROM epochs WHERE zone_key=?", (zone_key,)
            ).fetchone()
        return int(row[0]) if row else 0

    # -- kv --------------------------------------------------------------------------------

    def put_value(self, key: str, value: Any) -> None:
        with self._lock:
            self._conn.execute("INSERT OR REPLACE INTO kv VALUES (?, ?)", (key, json.dumps(value)))

    def get_value(self, key: str, default: Any = None) -> Any:
        with self._lock:
            row = self._conn.execute("SELECT value FROM kv WHERE key=?", (key,)).fetchone()
        return default if row is None else json.loads(row[0])

    # -- the tie ledger --------------------------------------------------------------------

    def record_tie(self, zone_key: str, rec: TieRecord) -> None:
        """A `started` row, or its result (a result without a `started` row is journalled
        too: the record of the start may have been lost with the link)."""
        x, y, z = (float(v) for v in rec.position_m)
        truth = json.dumps(rec.truth_site_m) if rec.truth_site_m is not None else None
        with self._lock:
            old = self._conn.execute(
                "SELECT status, started_clock_s FROM ties WHERE zone_key=? AND cell_id=? AND "
                "job_id=? AND ord=?",
                (zone_key, rec.cell_id, rec.job_id, rec.order),
            ).fetchone()
            started = float(old[1]) if old else rec.cell_clock_s
            if old is not None and old[0] != "started" and rec.status == "started":
                return  # a repeated `started` never hides the result
            self._conn.execute(
                "INSERT OR REPLACE INTO ties VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    zone_key,
                    rec.cell_id,
                    rec.job_id,
                    rec.order,
                    rec.epoch,
                    rec.status,
                    x,
                    y,
                    z,
                    rec.cell_clock_s,
                    truth if truth is not None or old is None else self._truth(zone_key, rec),
                    started,
                ),
            )

    def _truth(self, zone_key: str, rec: TieRecord) -> str | None:
        row = self._conn.execute(
            "SELECT truth FROM ties WHERE zone_key=? AND cell_id=? AND job_id=? AND ord=?",
            (zone_key, rec.cell_id, rec.job_id, rec.order),
        ).fetchone()
        return None if row is None else row[0]

    def ties(self, zone_key: str | None = None) -> list[LedgerRow]:
        q = "SELECT * FROM ties"
        args: tuple[Any, ...] = ()
        if zone_key is not None:
            q += " WHERE zone_key=?"
            args = (zone_key,)
        with self._lock:
            rows = self._conn.execute(q + " ORDER BY rowid", args).fetchall()
        return [
            LedgerRow(
                r[0],
                r[1],
                r[2],
                int(r[3]),
                int(r[4]),
                r[5],
                (float(r[6]), float(r[7]), float(r[8])),
                float(r[9]),
                json.loads(r[10]) if r[10] else None,
                float(r[11]),
            )
            for r in rows
        ]
