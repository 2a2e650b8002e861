"""The service SIGKILLed mid-job and restarted resumes the job without tying twice.

The service runs in another process, so the tests wait on its journal (`poll_until`):
for ties journalled `ok`, and for the move between zones to have journalled progress
within its first leg, never on sleeps.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cell.schemas import TERMINAL_STATES
from cell.service import CellClient, free_tcp_endpoint

REPO = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.timeout(300)


def _write_config(tmp: Path, endpoint: str) -> Path:
    p = tmp / "cell.toml"
    p.write_text(
        f"""
cell_id = "kill"
journal_path = "{tmp / "journal.sqlite"}"
[camera.intrinsics]
fx = 455.0
fy = 455.0
cx = 320.0
cy = 180.0
width = 640
height = 360
[zenoh]
listen = ["{endpoint}"]
[sim]
time_scale = 10.0
""",
        encoding="utf-8",
    )
    return p


def _start(cfg: Path, log: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "cell.cli", "serve", "--config", str(cfg)],
        cwd=REPO,
        stdout=log.open("ab"),
        stderr=subprocess.STDOUT,
        env=env,
    )


def _kv(db: Path, key: str) -> Any:
    conn = sqlite3.connect(db)
    try:
        row = conn.execute("SELECT value FROM kv WHERE key=?", (key,)).fetchone()
    finally:
        conn.close()
    return None if row is None else json.loads(row[0])


def _ties(db: Path, job_id: str) -> list[tuple[int, int, float, float, float, str, str]]:
    conn = sqlite3.connect(db)
    try:
        return conn.execute(
            "SELECT zone, ord, x, y, z, status, result FROM ties WHERE job_id=? ORDER BY ord",
            (job_id,),
        ).fetchall()
    finally:
        conn.close()


def test_sigkill_mid_job_then_restart_resumes_without_tying_twice(
    tmp_path: Path, cell_helpers: Any
) -> None:
    endpoint = free_tcp_endpoint()
    cfg = _write_config(tmp_path, endpoint)
    log = tmp_path / "serve.log"
    proc = _start(cfg, log)
    proc2: subprocess.Popen[bytes] | None = None
    client = CellClient("kill", [endpoint], timeout_s=10.0)
    try:
        assert client.wait_alive(60.0), log.read_text()
        job = client.submit({"kind": "tie"})
        job_id = job["job_id"]

        def two_tied() -> bool:
            rec = client.job(job_id)
            assert rec["state"] not in TERMINAL_STATES, rec
            return bool(rec["progress"]["done"] >= 2)

        cell_helpers.poll_until(two_tied, "two ties")
        proc.send_signal(signal.SIGKILL)
        proc.wait(10.0)
        before = _ties(tmp_path / "journal.sqlite", job_id)
        tied_before = {r[1]: r for r in before if r[5] == "ok"}
        assert len(tied_before) >= 2

        proc2 = _start(cfg, log)
        assert client.wait_alive(60.0), log.read_text()
        final: dict[str, Any] = client.follow(job_id, 90.0)
        assert final["state"] == "done", (final["reason"], log.read_text()[-3000:])

        after = _ties(tmp_path / "journal.sqlite", job_id)
        # Every journalled tie is a different intersection (by position)...
        pos = np.array([[r[2], r[3], r[4]] for r in after])
        d = np.linalg.norm(pos[:, None] - pos[None], axis=2) + np.eye(len(pos))
        assert d.min() > 0.04
        # ...the ones tied before the kill were not tied again (their rows are untouched)...
        for order, row in tied_before.items():
            assert next(r for r in after if r[1] == order) == row
        # ...and the record lists each intersection once, everything tied.
        ix = final["results"]["intersections"]
        keys = [(i["zone"], i["order"]) for i in ix]
        assert len(keys) == len(set(keys))
        done = [i for i in ix if i["tie"] in ("ok", "unknown")]
        assert final["progress"]["done"] == len(done) == final["progress"]["total"]
        assert len(done) > len(tied_before)
        assert "resuming" in log.read_text()
        assert json.loads(json.dumps(final))
    finally:
        client.close()
        for p in (proc, proc2):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(10.0)
                except subprocess.TimeoutExpired:
                    p.kill()


def test_sigkill_while_moving_between_zones_finishes_the_same_move(
    tmp_path: Path, cell_helpers: Any
) -> None:
    endpoint = free_tcp_endpoint()
    cfg = _write_config(tmp_path, endpoint)
    log = tmp_path / "serve.log"
    proc = _start(cfg, log)
    proc2: subprocess.Popen[bytes] | None = None
    client = CellClient("kill", [endpoint], timeout_s=10.0)
    try:
        assert client.wait_alive(60.0), log.read_text()
        # 0.45 m zones: the move between them is long enough to be killed in.
        job_id = client.submit({"kind": "cage", "zones": 2, "max_count": 2, "zone_width_m": 0.45})[
            "job_id"
        ]
        db = tmp_path / "journal.sqlite"

        def into_the_move() -> bool:
            # The move journals its progress every control period: kill it once the
            # base is under way (part of the first quarter turn done, or further).
            move = _kv(db, f"move/{job_id}")
            return isinstance(move, dict) and (move["leg"] >= 1 or abs(move["done"]) > 0.05)

        cell_helpers.poll_until(into_the_move, "the base to be turning toward zone 1")
        proc.send_signal(signal.SIGKILL)
        proc.wait(10.0)
        conn = sqlite3.connect(tmp_path / "journal.sqlite")
        (move,) = conn.execute("SELECT value FROM kv WHERE key=?", (f"move/{job_id}",)).fetchone()
        zone0_before = conn.execute(
            "SELECT COUNT(*) FROM ties WHERE job_id=? AND zone=0 AND status='ok'", (job_id,)
        ).fetchone()[0]
        conn.close()
        assert json.loads(move)["zone"] == 0
        assert zone0_before >= 1
        proc2 = _start(cfg, log)
        assert client.wait_alive(60.0), log.read_text()
        final = client.follow(job_id, 90.0)
        assert final["state"] == "done", (final["reason"], log.read_text()[-3000:])
        assert "finishing the move" in log.read_text()
        ok = [i for i in final["results"]["intersections"] if i["tie"] == "ok"]
        zones = [i["zone"] for i in ok]
        # Zone 0 keeps exactly what it tied before the kill (how many depends on what the
        # planner could reach from where docking ended); zone 1 ties its max_count.
        assert zones.count(0) == zone0_before and zones.count(1) == 2
        positions = [(*(round(v, 3) for v in i["position_base_m"]), i["zone"]) for i in ok]
        assert len(set(positions)) == len(positions), "an intersection was tied twice"
        conn = sqlite3.connect(tmp_path / "journal.sqlite")
        (st,) = conn.execute("SELECT value FROM kv WHERE key='sim_state'").fetchone()
        conn.close()
        # One zone width (0.45 m) to the right of the start (y = +0.02 m), not more.
        assert abs(json.loads(st)["y_m"] - (0.02 - 0.45)) < 0.02
    finally:
        client.close()
        for p in (proc, proc2):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(10.0)
                except subprocess.TimeoutExpired:
                    p.kill()
