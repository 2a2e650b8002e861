"""A site on loopback with real simulated cells (issue 21): a router session, the
coordinator, cell services as peers; a small cage tied by two cells, and a cell killed
mid-zone (a separate process, SIGKILL) whose zone another cell finishes without tying
anything twice. Double ties are counted on the simulated tools' true positions."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from cell.config import config_from_dict
from cell.service import CellService, ServiceError, ask, free_tcp_endpoint, session_config
from cell.site.bench import REPO, _toml, cell_config, zone_layout
from cell.site.coordinator import SiteCoordinator
from cell.site.figures import count_double_ties
from cell.site.schemas import site_config_from_dict

pytestmark = pytest.mark.timeout(180)

W = 0.852


def _wait(pred: Callable[[], bool], what: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


class LoopSite:
    def __init__(self, tmp: Path, zones: int, ttl_s: float = 2.0) -> None:
        self.tmp = tmp
        self.ep = free_tcp_endpoint()
        self.router = zenoh.open(session_config("router", [self.ep], []))
        self.layout = zone_layout(zones, W)
        self.cage_w = zones * W + 0.7
        cfg = {
            "site_id": "bench",
            "journal_path": str(tmp / "site.sqlite"),
            "min_separation_m": 0.0,
            "lease_ttl_s": ttl_s,
            "period_s": 0.05,
            "zenoh": {"mode": "client", "connect": [self.ep]},
            "cages": [{"cage_id": "cage", "zones": [
                {"zone_id": z.key.split("/")[1], "y0_m": z.y0_m, "y1_m": z.y1_m} for z in self.layout]}],
        }  # fmt: skip
        self.coordinator = SiteCoordinator(site_config_from_dict(cfg)).start()
        self.client = zenoh.open(session_config("client", [], [self.ep]))
        self.services: list[CellService] = []
        self.procs: list[subprocess.Popen[bytes]] = []
        _wait(self._answers, "the coordinator's API through the router", 10.0)

    def _answers(self) -> bool:
        # A query sent before the coordinator's queryable reaches the router matches
        # nothing and returns at once with no reply.
        try:
            self.ask("api/state")
            return True
        except ServiceError:
            return False

    def cell_data(self, cell_id: str, zone: int) -> dict[str, Any]:
        y = self.layout[zone].centre_y_m
        return cell_config(
            cell_id, "bench", y, self.cage_w, 3, self.tmp / f"{cell_id}.sqlite", self.ep
        )

    def cell(self, cell_id: str, zone: int) -> CellService:
        svc = CellService(config_from_dict(self.cell_data(cell_id, zone))).start()
        self.services.append(svc)
        return svc

    def cell_process(self, cell_id: str, zone: int) -> subprocess.Popen[bytes]:
        path = self.tmp / f"{cell_id}.toml"
        path.write_text(_toml(self.cell_data(cell_id, zone)))
        env = dict(os.environ, PYTHONPATH=str(REPO), OPENBLAS_NUM_THREADS="1")
        with open(self.tmp / f"{cell_id}.log", "ab") as log:
            p = subprocess.Popen(
                [sys.executable, "-m", "cell.cli", "serve", "--config", str(path)],
                cwd=str(REPO), env=env, stdout=log, stderr=subprocess.STDOUT,
            )  # fmt: skip
        self.procs.append(p)
        return p

    def ask(self, suffix: str, payload: Any = None) -> dict[str, Any]:
        body = None if payload is None else json.dumps(payload)
        return ask(self.client, f"rebar/site/bench/{suffix}", body, 5.0)

    def known(self, n: int, timeout_s: float = 60.0) -> None:
        _wait(
            lambda: (
                sum(
                    1
                    for c in self.ask("api/state")["cells"]
                    if c["alive"] and c["site_y_m"] is not None
                )
                >= n
            ),
            f"{n} cells on the site",
            timeout_s,
        )

    def close(self) -> None:
        self.coordinator.close()
        for svc in self.services:
            svc.close()
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
        self.client.close()
        self.router.close()


@pytest.fixture
def loop_site(tmp_path: Path) -> Iterator[Callable[..., LoopSite]]:
    made: list[LoopSite] = []

    def make(zones: int, **kw: Any) -> LoopSite:
        s = LoopSite(tmp_path, zones, **kw)
        made.append(s)
        return s

    yield make
    for s in made:
        s.close()


def test_two_cells_tie_a_small_cage_once_each_crossing(loop_site: Callable[..., LoopSite]) -> None:
    site = loop_site(3)
    a, b = site.cell("a", 0), site.cell("b", 2)
    site.known(2)
    job = site.ask("api/jobs", {"cages": ["cage"]})
    assert [z["planned_cell"] for z in job["zones"]] == ["a", "a", "b"]
    _wait(lambda: site.ask(f"api/jobs/{job['job_id']}")["state"] != "running", "the job", 120.0)
    rec = site.ask(f"api/jobs/{job['job_id']}")
    assert rec["state"] == "done", rec
    ties = site.ask("api/ties")["ties"]
    ok = [t for t in ties if t["status"] == "ok"]
    assert len(ok) == sum(z["tied"] for z in rec["zones"]) > 30
    assert count_double_ties(ties) == 0 and all(t["truth_site_m"] for t in ok)
    assert all(t["epoch"] == 1 for t in ties) and rec["reassignments"] == 0
    # Every zone job ran under its lease and ended with it released.
    for svc in (a, b):
        zone_jobs = [j for j in svc.runner.list() if j.kind == "zone"]
        assert zone_jobs and all(j.state == "done" for j in zone_jobs)
        assert all(len(j.results.clock_span_s) == 2 for j in zone_jobs)
        assert svc.site is not None
        for j in zone_jobs:
            assert svc.site.leases.status(j.spec["zone_id"])[1] == 0.0


def test_a_cell_killed_mid_zone_is_taken_over_without_tying_twice(
    loop_site: Callable[..., LoopSite],
) -> None:
    site = loop_site(2, ttl_s=2.0)
    victim = site.cell_process("a", 0)
    b = site.cell("b", 1)
    site.known(2, timeout_s=90.0)
    job = site.ask("api/jobs", {"cages": ["cage"]})
    ledger = site.coordinator.journal

    def a_tied() -> bool:
        return any(r.cell_id == "a" and r.status == "ok" for r in ledger.ties("cage/z00"))

    _wait(a_tied, "a tie of cell a in its zone", 90.0)
    victim.send_signal(signal.SIGKILL)
    victim.wait(10)
    _wait(lambda: site.ask(f"api/jobs/{job['job_id']}")["state"] != "running", "the job", 120.0)
    rec = site.ask(f"api/jobs/{job['job_id']}")
    assert rec["state"] == "done", rec
    z0 = next(z for z in rec["zones"] if z["zone_key"] == "cage/z00")
    assert z0["history"] == ["a"] and z0["cell_id"] == "b" and z0["epoch"] == 2
    assert rec["reassignments"] == 1
    ties = site.ask("api/ties")["ties"]
    by_a = [t for t in ties if t["zone_key"] == "cage/z00" and t["cell_id"] == "a"]
    by_b = [t for t in ties if t["zone_key"] == "cage/z00" and t["cell_id"] == "b"]
    assert by_a and by_b and {t["epoch"] for t in by_a} == {1} and {t["epoch"] for t in by_b} == {2}
    assert count_double_ties(ties) == 0
    # b's takeover job left out everything the ledger showed of a, started ones included.
    take = next(j for j in b.runner.list() if j.kind == "zone" and j.spec["zone_id"] == "cage/z00")
    assert len(take.spec["prior"]) >= len(by_a)
    assert sum(1 for i in take.results.intersections if i.tie == "ok") >= len(by_a)


def test_a_router_restart_holds_the_cells_and_they_resume(
    loop_site: Callable[..., LoopSite],
) -> None:
    """The router goes away mid-job and comes back on the same endpoint within the lease:
    the cells finish the tie under way, hold before the next (the ledger is out of reach),
    and go on; nothing is reassigned, nothing tied twice."""
    site = loop_site(3, ttl_s=15.0)
    site.cell("a", 0)
    site.cell("b", 2)
    site.known(2)
    job = site.ask("api/jobs", {"cages": ["cage"]})
    ledger = site.coordinator.journal
    _wait(lambda: sum(1 for r in ledger.ties() if r.status == "ok") >= 3, "three ties", 90.0)
    site.router.close()
    n_down = sum(1 for r in ledger.ties() if r.status == "started")
    time.sleep(1.5)
    # No tie starts while the site's ledger is out of reach: at most the one under way.
    assert sum(1 for r in ledger.ties() if r.status == "started") <= n_down + 2
    site.router = zenoh.open(session_config("router", [site.ep], []))

    def ended() -> bool:
        try:  # the sessions reconnect to the router in their own time
            return site.ask(f"api/jobs/{job['job_id']}")["state"] != "running"
        except ServiceError:
            return False

    _wait(ended, "the job", 120.0)
    rec = site.ask(f"api/jobs/{job['job_id']}")
    assert rec["state"] == "done" and rec["reassignments"] == 0, rec
    ties = site.ask("api/ties")["ties"]
    assert count_double_ties(ties) == 0
    assert all(t["status"] != "started" for t in ties)  # every result delivered after all
