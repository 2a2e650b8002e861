"""Loopback pieces of the site tests: a router session, a coordinator, and fake cells that
answer the site's requests the way a cell service does (a liveliness token, api/site,
api/lease, api/jobs), recording what they were asked."""

from __future__ import annotations

import json
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from cell.service import free_tcp_endpoint, session_config
from cell.site.coordinator import SiteCoordinator
from cell.site.schemas import site_config_from_dict

W = 0.85


def cage(n: int, cage_id: str = "c") -> dict[str, Any]:
    return {
        "cage_id": cage_id,
        "zones": [{"zone_id": f"z{k}", "y0_m": k * W, "y1_m": (k + 1) * W} for k in range(n)],
    }


class FakeCell:
    """A cell as the coordinator sees it; `jobs_state` is what its zone jobs report."""

    def __init__(
        self,
        cell_id: str,
        connect: str,
        y_m: float,
        reach: tuple[float, float] = (-50.0, 50.0),
        site_id: str = "s",
    ) -> None:
        self.cell_id = cell_id
        self.instance = uuid.uuid4().hex
        self.y_m, self.reach, self.site_id = y_m, reach, site_id
        self.leases: list[dict[str, Any]] = []
        self.jobs: dict[str, dict[str, Any]] = {}
        self.jobs_state = "tying"
        #: Answer renewals with lease_not_held (a cell that lost its leases in a restart).
        self.refuse_renew = False
        self.lock = threading.Lock()
        self.session = zenoh.open(session_config("peer", [], [connect]))
        self._q = self.session.declare_queryable(f"rebar/{cell_id}/api/**", self._on_query)
        self.token = self.session.liveliness().declare_token(f"rebar/{cell_id}/alive")

    def _on_query(self, q: zenoh.Query) -> None:
        key = str(q.key_expr)
        body: Any
        with self.lock:
            if key.endswith("/api/site"):
                body = {"cell_id": self.cell_id, "instance": self.instance, "site_id": self.site_id,
                        "site_T_base_start": [0.4, self.y_m, 0.0], "site_y_m": self.y_m,
                        "reach_y_m": list(self.reach)}  # fmt: skip
            elif key.endswith("/api/lease"):
                req = json.loads(q.payload.to_bytes()) if q.payload else {}
                self.leases.append(req)
                if self.refuse_renew and req["action"] == "renew":
                    err = {"error": {"code": "lease_not_held", "message": "not held"}}
                    q.reply_err(json.dumps(err))
                    q.drop()
                    return
                body = {"cell_id": self.cell_id, "site_id": req["site_id"], "zone_id": req["zone_id"],
                        "epoch": req["epoch"], "held": True, "remaining_s": req["ttl_s"]}  # fmt: skip
            elif key.endswith("/api/jobs") and q.payload is not None:
                spec = json.loads(q.payload.to_bytes())
                jid = uuid.uuid4().hex[:12]
                self.jobs[jid] = spec
                body = {"job_id": jid, "kind": "zone", "state": "queued", "spec": spec}
            elif "/api/jobs/" in key:
                jid = key.rsplit("/", 1)[1]
                body = {"job_id": jid, "kind": "zone", "state": self.jobs_state, "spec": self.jobs.get(jid, {}),
                        "reason": None, "results": {"clock_span_s": [0.0, 60.0]}}  # fmt: skip
            else:
                body = {"jobs": []}
        q.reply(q.key_expr, json.dumps(body))
        q.drop()

    def drop(self) -> None:
        """The cell's liveliness goes (a killed process)."""
        self.token.undeclare()
        self._q.undeclare()

    def close(self) -> None:
        self.session.close()


class Site:
    def __init__(self, tmp: Path, **cfg: Any) -> None:
        self.endpoint = free_tcp_endpoint()
        self.router = zenoh.open(session_config("router", [self.endpoint], []))
        data = {"site_id": "s", "journal_path": str(tmp / "site.sqlite"), "lease_ttl_s": 1.0,
                "min_separation_m": 0.5, "period_s": 0.05, "request_timeout_s": 1.0,
                "zenoh": {"mode": "client", "connect": [self.endpoint]}, "cages": [cage(4)]}  # fmt: skip
        data.update(cfg)
        self.config = site_config_from_dict(data)
        self.coordinator: SiteCoordinator | None = None
        self.client = zenoh.open(session_config("client", [], [self.endpoint]))
        self.cells: list[FakeCell] = []

    def start_coordinator(self) -> SiteCoordinator:
        """The coordinator, once its API answers through the router. A query sent before
        its queryable has reached the router matches nothing and returns at once with no
        reply, which a test would read as a dead coordinator (a race a loaded CI machine
        loses)."""
        from cell.service import ServiceError

        self.coordinator = SiteCoordinator(self.config).start()
        deadline = time.monotonic() + 10.0
        while True:
            try:
                self.ask("api/state")
                return self.coordinator
            except ServiceError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.02)

    def cell(self, cell_id: str, y_m: float, **kw: Any) -> FakeCell:
        c = FakeCell(cell_id, self.endpoint, y_m, **kw)
        self.cells.append(c)
        return c

    def ask(self, suffix: str, payload: Any = None) -> dict[str, Any]:
        from cell.service import ask

        return ask(
            self.client,
            f"rebar/site/s/{suffix}",
            None if payload is None else json.dumps(payload),
            5.0,
        )

    def wait(self, pred: Callable[[], bool], what: str, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not pred():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {what}")
            time.sleep(0.02)

    def known(self, n: int) -> None:
        self.wait(
            lambda: (
                sum(1 for c in self.ask("api/state")["cells"] if c["site_y_m"] is not None) >= n
            ),
            f"{n} cells known",
        )

    def close(self) -> None:
        if self.coordinator is not None:
            self.coordinator.close()
        for c in self.cells:
            c.close()
        self.client.close()
        self.router.close()
