"""The job journal: SQLite (stdlib, WAL) of jobs and per-intersection outcomes.

Write-ahead rule: the service writes the journal before it publishes the matching event,
and marks an intersection `started` before it triggers the tool, so a crash at any point
leaves the journal at or ahead of what anyone was told. On restart the job that was running
is resumed (see `cell.jobs`): it re-perceives and matches the intersections already tied (or
started: the tool may have fired) by position in the job's cage frame, and never ties
them again.

Corruption never crashes the service and never gets anything tied twice:

- A file that cannot be opened, fails `PRAGMA integrity_check`, lacks the tables or has an
  unknown schema version is renamed to `<name>.corrupt-<UTC stamp>` (with its -wal, -shm and
  -head files) and a new journal is started: its jobs are not resumed. A missing one is
  started fresh.
- Every row is checked on load: it must decode, parse (JSON), validate (a job row is a
  `JobRecord` agreeing with its columns, a tie row has a known status and a JSON result)
  and match its checksum. A row that does not is moved to the `quarantine` table with its
  raw bytes (`raw`, `row_json`: every column) and the reason; nothing is deleted. Its job
  is failed with reason `journal_corrupt: ...` (a job row that is unreadable is replaced by
  a failed record), never resumed.
- Checksums: every job, tie and key/value row stores `h`, a hash over the canonical JSON of
  its columns. Job and tie rows also store `wn`, the journal's write number (one per job or
  tie write). Tie rows are chained per job: `n` is the job's tie-write count, `prev` the
  hash of the job's tie write before, and the job row keeps the head (`ties_n`, `ties_h`),
  updated in the same transaction. A job whose tie rows are ahead of its job row (an older
  job row: a `done` job back at `tying`) or whose chain ends before the head is failed.
- The journal's head (`kv` `journal_head`: the last write number and the hash written then)
  is also written, after each commit and fsynced, to the witness file `<name>-head`
  outside the database. SQLite's WAL recovery drops every frame from the first bad one on,
  which leaves a consistent *older* database that no in-database check can tell from the
  real one; the witness can: a head behind the witness (or, with the same number, another
  hash, or rows newer than the head) means committed writes were lost, and every unfinished
  job is failed rather than resumed from an older state. The files as found are copied to
  `<name>.corrupt-<stamp>` (and `-wal`) before anything is written.
- Journals from before the checksums (schema 1) are migrated in place (columns added);
  their rows are unchained but valid; new writes are chained.

Every problem is in `Journal.journal_faults` (the runner adds them to the cell state's
`faults`) and in `Journal.notes`, and logged.

Over 500 lines on purpose: every check that a row can be trusted (schema, checksums, the
chain, the head witness, quarantine) sits beside the code that writes it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shutil
import sqlite3
import threading
import time
import zlib
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, get_args

from pydantic import ValidationError

from cell.schemas import TERMINAL_STATES, IntersectionResult, JobRecord, JobState

log = logging.getLogger(__name__)

SCHEMA_VERSION = 2
_KNOWN_VERSIONS = {1, 2}
_TABLES = {"jobs", "ties", "kv"}
#: The hash a chain starts from.
GENESIS = "0" * 32
HEAD_KEY = "journal_head"
_TIE_STATUSES = frozenset({"started", *get_args(IntersectionResult.model_fields["tie"].annotation)})

_DDL = """
CREATE TABLE IF NOT EXISTS jobs (
    job_id TEXT PRIMARY KEY,
    seq INTEGER NOT NULL,
    kind TEXT NOT NULL,
    state TEXT NOT NULL,
    record TEXT NOT NULL,
    updated_s REAL NOT NULL,
    wn INTEGER, ties_n INTEGER, ties_h TEXT, h TEXT
);
CREATE TABLE IF NOT EXISTS ties (
    job_id TEXT NOT NULL,
    zone INTEGER NOT NULL,
    ord INTEGER NOT NULL,
    x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL,
    status TEXT NOT NULL,
    result TEXT NOT NULL,
    n INTEGER, prev TEXT, wn INTEGER, h TEXT,
    PRIMARY KEY (job_id, zone, ord)
);
CREATE TABLE IF NOT EXISTS kv (key TEXT PRIMARY KEY, value TEXT NOT NULL, h TEXT);
"""
_QUARANTINE_DDL = """
CREATE TABLE IF NOT EXISTS quarantine (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    stamp_s REAL NOT NULL,
    tbl TEXT NOT NULL,
    row_key BLOB,
    raw BLOB,
    row_json TEXT NOT NULL,
    reason TEXT NOT NULL
);
"""
#: Columns added by schema 2 (the checksums), per table.
_V2_COLUMNS = {
    "jobs": ("wn INTEGER", "ties_n INTEGER", "ties_h TEXT", "h TEXT"),
    "ties": ("n INTEGER", "prev TEXT", "wn INTEGER", "h TEXT"),
    "kv": ("h TEXT",),
}


def canonical(value: Any) -> str:
    """The canonical JSON text of a value (sorted keys, no spaces): what is stored and
    what is hashed."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=True)


def digest(*parts: Any) -> str:
    return hashlib.blake2b(canonical(list(parts)).encode(), digest_size=16).hexdigest()


def _job_hash(
    job_id: str, seq: int, kind: str, state: str, record: str, updated_s: float, wn: int
) -> str:
    return digest("job", job_id, seq, kind, state, record, float(updated_s), wn)


def _tie_hash(
    job_id: str,
    zone: int,
    order: int,
    xyz: tuple[float, float, float],
    status: str,
    result: str,
    n: int,
    prev: str,
    wn: int,
) -> str:
    return digest("tie", job_id, zone, order, *(float(v) for v in xyz), status, result, n, prev, wn)


def _kv_hash(key: str, value: str) -> str:
    return digest("kv", key, value)


class JournalCorrupt(Exception):
    """A journal row read while running does not parse (found on load, never at run time
    unless the file changes under the service)."""


@dataclass(frozen=True)
class TieRow:
    job_id: str
    zone: int
    order: int
    #: Where the crossing is, in the job's cage frame (`cell.jobs.registration`), metres.
    position_m: tuple[float, float, float]
    status: str  # "started", then the tie result ("ok", "jam", ...)
    result: dict[str, Any]


# -- the witness file ------------------------------------------------------------------------

_SLOT = 128


class _Witness:
    """`<journal>-head`: the journal's head (write number, hash) outside the database, in
    two alternating slots with a CRC each, so a torn write leaves the slot before."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fd: int | None = None

    def read(self) -> tuple[int, str] | None:
        try:
            data = self.path.read_bytes()
        except FileNotFoundError:
            return None
        best: tuple[int, str] | None = None
        for k in range(2):
            slot = data[k * _SLOT : (k + 1) * _SLOT].decode("ascii", "replace").split()
            if len(slot) != 4 or slot[0] != "RCJH1":
                continue
            body = f"{slot[0]} {slot[1]} {slot[2]}"
            if f"{zlib.crc32(body.encode()):08x}" != slot[3] or not slot[1].isdigit():
                continue
            n = int(slot[1])
            if best is None or n > best[0]:
                best = (n, slot[2])
        return best

    def write(self, n: int, h: str) -> None:
        if self._fd is None:
            self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        body = f"RCJH1 {n:020d} {h}"
        line = f"{body} {zlib.crc32(body.encode()):08x}".ljust(_SLOT - 1) + "\n"
        os.pwrite(self._fd, line.encode("ascii"), (n % 2) * _SLOT)
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


# -- the load-time check ---------------------------------------------------------------------


def _text(v: Any, what: str) -> str:
    if isinstance(v, bytes):
        try:
            return v.decode("utf-8")
        except UnicodeDecodeError as err:
            raise ValueError(f"{what} is not UTF-8 ({err.reason} at byte {err.start})") from None
    if isinstance(v, str):
        return v
    raise ValueError(f"{what} is {type(v).__name__}, expected text")


def _int(v: Any, what: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"{what} is {v!r}, expected an integer")
    return v


def _float(v: Any, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{what} is {v!r}, expected a finite number")
    return float(v)


def _row_json(cols: tuple[str, ...], row: tuple[Any, ...]) -> str:
    out: dict[str, Any] = {}
    for c, v in zip(cols, row, strict=True):
        if isinstance(v, bytes):
            try:
                out[c] = v.decode("utf-8")
            except UnicodeDecodeError:
                out[c] = {"hex": v.hex()}
        else:
            out[c] = v if not isinstance(v, float) or math.isfinite(v) else repr(v)
    return json.dumps(out, sort_keys=True)


def _short(err: Exception) -> str:
    if isinstance(err, ValidationError):
        text = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or '<root>'}: {e['msg']}"
            for e in err.errors()[:3]
        )
    else:
        text = " ".join(str(err).split())
    return text if len(text) <= 160 else text[:157] + "..."


@dataclass
class _Load:
    """What the load-time check found."""

    jobs: dict[str, dict[str, Any]] = field(default_factory=dict)  # job_id -> valid row
    suspect: dict[str, str] = field(default_factory=dict)  # job_id -> why
    lost: str | None = None  # commits lost: every unfinished job is suspect
    replace: dict[str, tuple[str, float]] = field(default_factory=dict)  # quarantined job rows


class Journal:
    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self.notes: list[str] = []
        self._faults: list[str] = []
        self._lock = threading.RLock()
        self._witness = _Witness(self._side("-head"))
        self._head: tuple[int, str] = (0, GENESIS)
        self._conn = self._open()

    # -- faults --------------------------------------------------------------------------

    @property
    def journal_faults(self) -> list[str]:
        """What is wrong with the journal (each a line for the cell state's `faults`)."""
        with self._lock:
            return list(self._faults)

    def clear_faults(self) -> None:
        """The operator has seen them (the quarantine table and set-aside files stay)."""
        with self._lock:
            self._faults.clear()

    def _fault(self, text: str) -> None:
        line = f"journal: {text}"
        log.error("%s", line)
        self._faults.append(line)
        self.notes.append(line)

    # -- opening -------------------------------------------------------------------------

    def _side(self, suffix: str, base: Path | None = None) -> Path:
        base = base or self.path
        return base.with_name(base.name + suffix)

    @staticmethod
    def _stamp() -> str:
        return datetime.now(UTC).strftime("%Y%m%dT%H%M%S%fZ")

    def _set_aside(self, why: str) -> None:
        moved = self.path.with_name(f"{self.path.name}.corrupt-{self._stamp()}")
        self.path.rename(moved)
        for suffix in ("-wal", "-shm", "-head"):
            side = self._side(suffix)
            if side.exists():
                side.rename(self._side(suffix, moved))
        self._fault(
            f"{self.path} is unusable ({why}): set aside as {moved}, started a new journal; "
            "the jobs it held are not resumed"
        )

    def _keep_copy(self, why: str) -> Path:
        """Copy the files as found (before anything is written) for inspection."""
        copy = self.path.with_name(f"{self.path.name}.corrupt-{self._stamp()}")
        shutil.copy2(self.path, copy)
        for suffix in ("-wal", "-head"):
            if self._side(suffix).exists():
                shutil.copy2(self._side(suffix), self._side(suffix, copy))
        log.error("journal: %s: the files as found are kept as %s", why, copy)
        return copy

    def _connect(self) -> sqlite3.Connection:
        conn = sqlite3.connect(self.path, check_same_thread=False, timeout=5.0)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=FULL")
        return conn

    def _open(self) -> sqlite3.Connection:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        lost: str | None = None
        if not self.path.exists():
            note = f"no journal at {self.path}: starting a new one"
            log.info(note)
            self.notes.append(note)
            self._retire_stale_witness()
        else:
            why, head = self._check_existing()
            if why is not None:
                self._set_aside(why)
                self._retire_stale_witness()
            else:
                lost = self._compare_witness(head)
                if lost is not None:
                    lost = f"{lost} (files as found kept as {self._keep_copy(lost).name})"
        conn = self._connect()
        with conn:
            conn.executescript(_DDL)
            self._migrate(conn)
            conn.execute(
                "INSERT OR IGNORE INTO kv(key, value) VALUES ('schema_version', ?)",
                (str(SCHEMA_VERSION),),
            )
        self._conn = conn
        self._load(lost)
        return conn

    def _retire_stale_witness(self) -> None:
        w = self._side("-head")
        if w.exists():
            w.rename(w.with_name(f"{w.name}.stale-{self._stamp()}"))

    def _check_existing(self) -> tuple[str | None, tuple[int, str] | None]:
        """(why the file is unusable or None, the journal head if it has one). Read-only:
        closing a read-write connection would checkpoint the -wal (and drop what SQLite
        could not read in it) before anyone saw it."""
        try:
            try:
                conn = sqlite3.connect(
                    self.path.resolve().as_uri() + "?mode=ro", uri=True, timeout=5.0
                )
                conn.execute("SELECT 1 FROM sqlite_master LIMIT 1").fetchall()
            except sqlite3.OperationalError as err:
                if "readonly" not in str(err) and "read-only" not in str(err):
                    raise
                conn = sqlite3.connect(self.path, timeout=5.0)  # a hot rollback journal
            conn.text_factory = bytes
            try:
                ok = conn.execute("PRAGMA integrity_check").fetchone()
                if ok is None or ok[0] != b"ok":
                    return f"integrity check failed: {ok}", None
                names = {
                    _text(r[0], "table name")
                    for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")
                }
                if not _TABLES <= names:
                    return f"missing tables {sorted(_TABLES - names)}", None
                row = conn.execute("SELECT value FROM kv WHERE key='schema_version'").fetchone()
                version = None if row is None else int(_text(row[0], "schema version"))
                if version not in _KNOWN_VERSIONS:
                    return f"schema version {version!r}, expected {SCHEMA_VERSION}", None
                row = conn.execute("SELECT value FROM kv WHERE key=?", (HEAD_KEY,)).fetchone()
                return None, (None if row is None else _parse_head(row[0]))
            finally:
                conn.close()
        except (sqlite3.DatabaseError, ValueError) as err:
            return f"{type(err).__name__}: {err}", None

    def _compare_witness(self, head: tuple[int, str] | None) -> str | None:
        """Why committed writes look lost, or None."""
        seen = self._witness.read()
        n = 0 if head is None else head[0]
        if seen is None:
            if n > 0:
                return f"no witness file {self._witness.path.name} for a journal at write {n}"
            return None
        if seen[0] > n:
            return f"committed writes lost: the witness is at write {seen[0]}, the journal at {n}"
        if seen[0] == n and head is not None and seen[1] != head[1]:
            return f"the journal's last write {n} differs from the witness's"
        if seen[0] < n - 1:
            log.warning("journal: the witness is at write %d, the journal at %d", seen[0], n)
        return None

    def _migrate(self, conn: sqlite3.Connection) -> None:
        """Schema 1 (no checksums) -> 2: add the columns; old rows stay unchained."""
        conn.executescript(_QUARANTINE_DDL)
        for table, cols in _V2_COLUMNS.items():
            have = {r[1] for r in conn.execute(f"PRAGMA table_info({table})")}
            for col in cols:
                if col.split()[0] not in have:
                    conn.execute(f"ALTER TABLE {table} ADD COLUMN {col}")
        row = conn.execute("SELECT value FROM kv WHERE key='schema_version'").fetchone()
        if row is not None and row[0] != str(SCHEMA_VERSION):
            log.warning(
                "journal: migrating %s from schema %s to %d", self.path, row[0], SCHEMA_VERSION
            )
            conn.execute("UPDATE kv SET value=? WHERE key='schema_version'", (str(SCHEMA_VERSION),))

    # -- the load-time check -------------------------------------------------------------

    def _load(self, lost: str | None) -> None:
        conn = self._conn
        found = _Load(lost=lost)
        conn.text_factory = bytes
        try:
            with conn:
                self._check_jobs(conn, found)
                ties = self._check_ties(conn, found)
                head = self._check_kv(conn, found)
        finally:
            conn.text_factory = str
        self._check_chains(found, ties)
        self._check_head(found, ties, head)
        if head is not None:
            self._head = head
        self._fail_suspects(found)

    def _quarantine(
        self,
        conn: sqlite3.Connection,
        table: str,
        cols: tuple[str, ...],
        row: tuple[Any, ...],
        key: Any,
        raw: Any,
        why: str,
    ) -> int:
        cur = conn.execute(
            "INSERT INTO quarantine(stamp_s, tbl, row_key, raw, row_json, reason) "
            "VALUES (?, ?, ?, ?, ?, ?)",
            (
                time.time(),
                table,
                key if isinstance(key, bytes) else str(key).encode(),
                raw if isinstance(raw, bytes) else str(raw).encode(),
                _row_json(cols, row),
                why,
            ),
        )
        conn.execute(f"DELETE FROM {table} WHERE rowid=?", (row[0],))
        return int(cur.lastrowid or 0)

    def _check_jobs(self, conn: sqlite3.Connection, found: _Load) -> None:
        cols: tuple[str, ...] = ("rowid", "job_id", "seq", "kind", "state", "record", "updated_s")
        cols += ("wn", "ties_n", "ties_h", "h")
        for row in conn.execute(f"SELECT {', '.join(cols)} FROM jobs").fetchall():
            _, jid_raw, seq, kind_raw, state_raw, record_raw, updated_s, wn, tn, th, h = row
            try:
                jid = _text(jid_raw, "job_id")
                kind, state = _text(kind_raw, "kind"), _text(state_raw, "state")
                record = _text(record_raw, "record")
                seq = _int(seq, "seq")
                updated_s = _float(updated_s, "updated_s")
                try:
                    data = json.loads(record)
                except json.JSONDecodeError as err:
                    raise ValueError(f"record is not JSON ({err})") from None
                rec = JobRecord.model_validate(data)
                if (rec.job_id, rec.kind, rec.state.value) != (jid, kind, state):
                    raise ValueError(
                        f"record says {rec.job_id}/{rec.kind}/{rec.state.value}, "
                        f"the row {jid}/{kind}/{state}"
                    )
                if h is not None:
                    if _text(h, "h") != _job_hash(
                        jid, seq, kind, state, record, updated_s, _int(wn, "wn")
                    ):
                        raise ValueError("checksum mismatch")
                    tn = _int(tn, "ties_n")
                    th = _text(th, "ties_h")
                elif wn is not None or tn is not None:
                    raise ValueError("checksum missing on a chained row")
            except Exception as err:  # pydantic's ValidationError included
                why = f"job row unreadable: {_short(err)}"
                qid = self._quarantine(conn, "jobs", cols, row, jid_raw, record_raw, why)
                try:
                    jid = _text(jid_raw, "job_id")
                except ValueError:
                    self._fault(
                        f"a job row with an unreadable job_id {jid_raw!r}: quarantined "
                        f"(#{qid}): {why}"
                    )
                    continue
                found.suspect.setdefault(jid, f"{why}; quarantined (#{qid})")
                try:
                    k = _text(kind_raw, "kind")
                    created = _float(updated_s, "updated_s")
                except ValueError:
                    k, created = "", 0.0
                if k in ("dock", "tie", "cage"):
                    found.replace[jid] = (k, created)
                continue
            found.jobs[jid] = {
                "rec": rec,
                "data": data,
                "seq": seq,
                "wn": None if h is None else _int(wn, "wn"),
                "h": None if h is None else _text(h, "h"),
                "ties_n": tn,
                "ties_h": th,
            }

    def _check_ties(self, conn: sqlite3.Connection, found: _Load) -> list[dict[str, Any]]:
        cols: tuple[str, ...] = (
            "rowid",
            "job_id",
            "zone",
            "ord",
            "x",
            "y",
            "z",
            "status",
            "result",
        )
        cols += ("n", "prev", "wn", "h")
        out: list[dict[str, Any]] = []
        for row in conn.execute(f"SELECT {', '.join(cols)} FROM ties").fetchall():
            _, jid_raw, zone, order, x, y, z, status_raw, result_raw, n, prev, wn, h = row
            try:
                jid = _text(jid_raw, "job_id")
                zone, order = _int(zone, "zone"), _int(order, "ord")
                xyz = (_float(x, "x"), _float(y, "y"), _float(z, "z"))
                status = _text(status_raw, "status")
                if status not in _TIE_STATUSES:
                    raise ValueError(f"status {status!r} is not a tie status")
                result = _text(result_raw, "result")
                try:
                    if not isinstance(json.loads(result), dict):
                        raise ValueError("result is not a JSON object")
                except json.JSONDecodeError as err:
                    raise ValueError(f"result is not JSON ({err})") from None
                entry: dict[str, Any] = {"job_id": jid, "n": None, "wn": None, "h": None}
                if h is not None:
                    n, wn = _int(n, "n"), _int(wn, "wn")
                    prev, h = _text(prev, "prev"), _text(h, "h")
                    if h != _tie_hash(jid, zone, order, xyz, status, result, n, prev, wn):
                        raise ValueError("checksum mismatch")
                    entry.update(n=n, wn=wn, h=h)
                elif n is not None or wn is not None:
                    raise ValueError("checksum missing on a chained row")
                out.append(entry)
            except Exception as err:
                why = f"tie row ({zone!r}, {order!r}) unreadable: {_short(err)}"
                qid = self._quarantine(conn, "ties", cols, row, jid_raw, result_raw, why)
                try:
                    jid = _text(jid_raw, "job_id")
                except ValueError:
                    self._fault(f"a tie row with an unreadable job_id: quarantined (#{qid})")
                    continue
                found.suspect.setdefault(jid, f"{why}; quarantined (#{qid})")
        return out

    def _check_kv(self, conn: sqlite3.Connection, found: _Load) -> tuple[int, str] | None:
        cols = ("rowid", "key", "value", "h")
        head: tuple[int, str] | None = None
        for row in conn.execute(f"SELECT {', '.join(cols)} FROM kv").fetchall():
            _, key_raw, value_raw, h = row
            key = None
            try:
                key = _text(key_raw, "key")
                value = _text(value_raw, "value")
                if key == "schema_version":
                    continue
                try:
                    json.loads(value)
                except json.JSONDecodeError as err:
                    raise ValueError(f"value is not JSON ({err})") from None
                if h is not None and _text(h, "h") != _kv_hash(key, value):
                    raise ValueError("checksum mismatch")
                if key == HEAD_KEY:
                    head = _parse_head(value)
            except Exception as err:
                why = f"key/value row {key or key_raw!r} unreadable: {_short(err)}"
                qid = self._quarantine(conn, "kv", cols, row, key_raw, value_raw, why)
                parts = (key or "").split("/")
                if len(parts) >= 2 and parts[0] in ("move", "zone"):
                    found.suspect.setdefault(parts[1], f"{why}; quarantined (#{qid})")
                elif key == HEAD_KEY:
                    found.lost = found.lost or f"{why}; quarantined (#{qid})"
                else:
                    self._fault(f"{why}: quarantined (#{qid})")
        return head

    def _check_chains(self, found: _Load, ties: list[dict[str, Any]]) -> None:
        """Each job's tie chain against the head in its job row."""
        by_job: dict[str, list[dict[str, Any]]] = {}
        for t in ties:
            if t["n"] is not None:
                by_job.setdefault(t["job_id"], []).append(t)
        for jid, job in found.jobs.items():
            chain = by_job.get(jid, [])
            have = max((t["n"] for t in chain), default=0)
            head_n = job["ties_n"] or 0
            if have > head_n:
                found.suspect.setdefault(
                    jid,
                    f"its tie rows are newer than its job row ({have} tie writes journalled, "
                    f"the job row counts {head_n}: the job row is an older one)",
                )
            elif head_n > 0 and not any(
                t["n"] == head_n and t["h"] == job["ties_h"] for t in chain
            ):
                found.suspect.setdefault(
                    jid, f"its tie chain ends before the {head_n} tie writes its job row counts"
                )

    def _check_head(
        self, found: _Load, ties: list[dict[str, Any]], head: tuple[int, str] | None
    ) -> None:
        """The journal's last write is there, and nothing is newer than it."""
        rows = [(j["wn"], j["h"]) for j in found.jobs.values() if j["wn"] is not None]
        rows += [(t["wn"], t["h"]) for t in ties if t["wn"] is not None]
        newest = max((wn for wn, _ in rows), default=0)
        if head is None:
            if newest > 0 and found.lost is None:
                found.lost = f"the journal head is missing with rows at write {newest}"
            return
        if newest > head[0]:
            found.lost = found.lost or f"rows at write {newest}, newer than the head {head[0]}"
        elif head[0] > 0 and (head[0], head[1]) not in rows:
            found.lost = found.lost or f"the row of the last write ({head[0]}) is not as written"

    def _fail_suspects(self, found: _Load) -> None:
        now = time.time()
        failed: list[str] = []
        for jid, job in found.jobs.items():
            rec: JobRecord = job["rec"]
            why = found.suspect.get(jid)
            if why is None and found.lost is not None and rec.state not in TERMINAL_STATES:
                why = found.lost
            if why is None:
                continue
            if rec.state in TERMINAL_STATES:
                self._fault(f"job {jid} ({rec.state.value}): {why}")
                continue
            data = dict(job["data"])
            data.update(state=JobState.FAILED.value, reason=f"journal_corrupt: {why}"[:500])
            data["updated_s"] = now
            self.put_job(data, seq=job["seq"])
            failed.append(jid)
            self._fault(f"job {jid} was {rec.state.value}, failed, not resumed: {why}")
        for jid, (kind, created) in found.replace.items():
            why = found.suspect[jid]
            rec = JobRecord(
                job_id=jid,
                kind=kind,  # type: ignore[arg-type]
                spec={"kind": kind},
                state=JobState.FAILED,
                reason=f"journal_corrupt: {why}"[:500],
                created_s=created,
                updated_s=now,
            )
            self.put_job(rec.model_dump(mode="json"))
            self._fault(f"job {jid}: {why}; failed, not resumed")
        if found.lost is not None and not failed:
            self._fault(f"{found.lost} (no unfinished job was affected)")

    # -- writing -------------------------------------------------------------------------

    def _advance(self, conn: sqlite3.Connection, h: str) -> int:
        """In the write's transaction: the journal head moves to this write."""
        wn = self._head[0] + 1
        value = canonical({"n": wn, "h": h})
        conn.execute(
            "INSERT OR REPLACE INTO kv(key, value, h) VALUES (?, ?, ?)",
            (HEAD_KEY, value, _kv_hash(HEAD_KEY, value)),
        )
        return wn

    def _committed(self, wn: int, h: str) -> None:
        """After the commit: the head in memory and in the witness file (fsynced)."""
        self._head = (wn, h)
        try:
            self._witness.write(wn, h)
        except OSError as err:
            self._fault(f"the witness file {self._witness.path} was not written: {err}")

    def close(self) -> None:
        with self._lock:
            try:
                self._conn.close()
            except sqlite3.Error:
                pass
            self._witness.close()

    # -- jobs ----------------------------------------------------------------------------

    def next_seq(self) -> int:
        with self._lock:
            row = self._conn.execute("SELECT COALESCE(MAX(seq), 0) FROM jobs").fetchone()
            return int(row[0]) + 1

    def put_job(self, record: dict[str, Any], seq: int | None = None) -> None:
        with self._lock:
            conn = self._conn
            with conn:
                job_id = str(record["job_id"])
                old = conn.execute(
                    "SELECT seq, ties_n, ties_h FROM jobs WHERE job_id=?", (job_id,)
                ).fetchone()
                if seq is None:
                    seq = int(old[0]) if old else self.next_seq()
                ties_n = int(old[1]) if old and old[1] is not None else 0
                ties_h = str(old[2]) if old and old[2] is not None else GENESIS
                kind, state = str(record["kind"]), str(record["state"])
                text = canonical(record)
                updated_s = float(record.get("updated_s", 0.0))
                wn = self._head[0] + 1
                h = _job_hash(job_id, seq, kind, state, text, updated_s, wn)
                conn.execute(
                    "INSERT INTO jobs(job_id, seq, kind, state, record, updated_s, "
                    "wn, ties_n, ties_h, h) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?) "
                    "ON CONFLICT(job_id) DO UPDATE SET seq=excluded.seq, kind=excluded.kind, "
                    "state=excluded.state, record=excluded.record, "
                    "updated_s=excluded.updated_s, wn=excluded.wn, ties_n=excluded.ties_n, "
                    "ties_h=excluded.ties_h, h=excluded.h",
                    (job_id, seq, kind, state, text, updated_s, wn, ties_n, ties_h, h),
                )
                self._advance(conn, h)
            self._committed(wn, h)

    def jobs(self) -> list[dict[str, Any]]:
        with self._lock:
            rows = self._conn.execute("SELECT job_id, record FROM jobs ORDER BY seq").fetchall()
        out = []
        for jid, text in rows:
            try:
                out.append(json.loads(text))
            except json.JSONDecodeError as err:  # checked on load: changed under the service
                log.error("journal: job row %s unreadable: %s", jid, err)
        return out

    def prune_finished(self, keep: int) -> list[str]:
        """Drop all but the `keep` most recently finished jobs (done, failed, cancelled):
        their job rows, tie rows and per-job key/value rows (`move/`, `zone/`, `cage/`).
        Unfinished jobs are never touched, nor the job whose row holds the journal's last
        write (the head the witness file checks). Returns the dropped job ids."""
        terminal = sorted(s.value for s in TERMINAL_STATES)
        with self._lock:
            conn = self._conn
            rows = conn.execute(
                f"SELECT job_id, wn FROM jobs WHERE state IN ({', '.join('?' * len(terminal))}) "
                "ORDER BY updated_s DESC, seq DESC",
                terminal,
            ).fetchall()
            head_wn = self._head[0]
            at_head = {r[0] for r in conn.execute("SELECT job_id FROM ties WHERE wn=?", (head_wn,))}
            drop = [
                str(jid) for jid, wn in rows[max(keep, 0) :] if wn != head_wn and jid not in at_head
            ]
            if not drop:
                return []
            with conn:
                for jid in drop:
                    conn.execute("DELETE FROM jobs WHERE job_id=?", (jid,))
                    conn.execute("DELETE FROM ties WHERE job_id=?", (jid,))
                    for prefix in ("move/", "zone/", "cage/"):
                        conn.execute(
                            "DELETE FROM kv WHERE key=? OR key LIKE ? ESCAPE '\\'",
                            (f"{prefix}{jid}", _like_prefix(f"{prefix}{jid}/")),
                        )
        log.info("journal: dropped %d finished job(s) beyond the %d kept", len(drop), keep)
        return drop

    # -- ties ----------------------------------------------------------------------------

    def _write_tie(
        self,
        job_id: str,
        zone: int,
        order: int,
        xyz: tuple[float, float, float],
        status: str,
        result: str,
    ) -> None:
        with self._lock:
            conn = self._conn
            with conn:
                job = conn.execute(
                    "SELECT ties_n, ties_h FROM jobs WHERE job_id=?", (job_id,)
                ).fetchone()
                if job is None:  # ties without a job row (tools, tests): chain on the rows
                    job = conn.execute(
                        "SELECT n, h FROM ties WHERE job_id=? AND n IS NOT NULL "
                        "ORDER BY n DESC LIMIT 1",
                        (job_id,),
                    ).fetchone()
                n = (int(job[0]) if job and job[0] is not None else 0) + 1
                prev = str(job[1]) if job and job[1] is not None else GENESIS
                wn = self._head[0] + 1
                h = _tie_hash(job_id, zone, order, xyz, status, result, n, prev, wn)
                conn.execute(
                    "INSERT OR REPLACE INTO ties(job_id, zone, ord, x, y, z, status, result, "
                    "n, prev, wn, h) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (job_id, zone, order, *xyz, status, result, n, prev, wn, h),
                )
                conn.execute("UPDATE jobs SET ties_n=?, ties_h=? WHERE job_id=?", (n, h, job_id))
                self._advance(conn, h)
            self._committed(wn, h)

    def tie_started(
        self, job_id: str, zone: int, order: int, position_m: tuple[float, float, float]
    ) -> None:
        """Before the tool fires: from now on this intersection counts as possibly tied."""
        x, y, z = (float(v) for v in position_m)
        self._write_tie(job_id, int(zone), int(order), (x, y, z), "started", "{}")

    def tie_finished(
        self, job_id: str, zone: int, order: int, status: str, result: dict[str, Any]
    ) -> None:
        with self._lock:
            row = self._conn.execute(
                "SELECT x, y, z FROM ties WHERE job_id=? AND zone=? AND ord=?",
                (job_id, zone, order),
            ).fetchone()
            if row is None:
                log.error("journal: tie %s/%d/%d finished but never started", job_id, zone, order)
                return
            xyz = (float(row[0]), float(row[1]), float(row[2]))
            self._write_tie(job_id, int(zone), int(order), xyz, str(status), canonical(result))

    def ties(self, job_id: str, zone: int | None = None) -> list[TieRow]:
        q = "SELECT job_id, zone, ord, x, y, z, status, result FROM ties WHERE job_id=?"
        args: tuple[Any, ...] = (job_id,)
        if zone is not None:
            q += " AND zone=?"
            args = (job_id, zone)
        with self._lock:
            rows = self._conn.execute(q + " ORDER BY zone, ord", args).fetchall()
        try:
            return [
                TieRow(r[0], int(r[1]), int(r[2]), (r[3], r[4], r[5]), r[6], json.loads(r[7]))
                for r in rows
            ]
        except json.JSONDecodeError as err:  # checked on load: changed under the service
            raise JournalCorrupt(f"journal_corrupt: a tie row of job {job_id}: {err}") from None

    # -- key/value (the simulated world's state, so a restarted sim stands where it was) --

    def set_value(self, key: str, value: Any) -> None:
        text = canonical(value)
        with self._lock, self._conn:
            self._conn.execute(
                "INSERT OR REPLACE INTO kv(key, value, h) VALUES (?, ?, ?)",
                (key, text, _kv_hash(key, text)),
            )

    def get_value(self, key: str) -> Any:
        with self._lock:
            row = self._conn.execute("SELECT value FROM kv WHERE key=?", (key,)).fetchone()
        if row is None:
            return None
        try:
            return json.loads(row[0])
        except json.JSONDecodeError as err:  # checked on load: changed under the service
            log.error("journal: key/value row %s unreadable: %s", key, err)
            return None


def _parse_head(raw: Any) -> tuple[int, str]:
    data = json.loads(_text(raw, "journal head"))
    if not isinstance(data, dict):
        raise ValueError(f"journal head is {data!r}")
    return _int(data.get("n"), "journal head n"), _text(data.get("h"), "journal head h")


def _like_prefix(text: str) -> str:
    """A LIKE pattern (ESCAPE '\\') matching keys that start with `text`."""
    return text.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_") + "%"
