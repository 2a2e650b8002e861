"""Fixtures of the cell-service tests: a loopback-only simulated service and its client.

The service listens on tcp/127.0.0.1:<free port> in peer mode with multicast and gossip
scouting off; the client is a separate zenoh session connecting to it. Half-resolution
camera intrinsics keep rendering cheap without changing the behaviour.

No test here orders events by sleeping or asserts on the wall clock: `JobWatch` waits on
the runner's hooks (`on_event`: every job event, `on_phase`: every job state and docking
sub-state as it starts), stillness is checked over sim time, and `poll_until` waits for a
condition of a service in another process (its journal); every wait is bounded and the
tests carry `pytest.mark.timeout` bounds.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from cell.config import CellConfig, config_from_dict
from cell.service import CellClient, CellService, free_tcp_endpoint

HALF_INTRINSICS = {"fx": 455.0, "fy": 455.0, "cx": 320.0, "cy": 180.0, "width": 640, "height": 360}


def loopback_config(tmp: Path, time_scale: float = 0.0, **extra: Any) -> CellConfig:
    data: dict[str, Any] = {
        "cell_id": "t",
        "camera": {"intrinsics": HALF_INTRINSICS},
        "zenoh": {"listen": [free_tcp_endpoint()]},
        "sim": {"time_scale": time_scale},
        "journal_path": str(tmp / "journal.sqlite"),
    }
    data.update(extra)
    return config_from_dict(data)


@pytest.fixture
def make_service(tmp_path: Path) -> Iterator[Callable[..., tuple[CellService, CellClient]]]:
    made: list[tuple[CellService, CellClient]] = []

    def make(time_scale: float = 0.0, **extra: Any) -> tuple[CellService, CellClient]:
        cfg = loopback_config(tmp_path, time_scale, **extra)
        svc = CellService(cfg).start()
        client = CellClient(cfg.cell_id, list(cfg.zenoh.listen), timeout_s=10.0)
        made.append((svc, client))
        assert client.wait_alive(10.0), "service did not come up"
        return svc, client

    yield make
    for svc, client in made:
        client.close()
        svc.close()


class JobWatch:
    """Records a runner's job events and phases through its hooks, and waits on them."""

    def __init__(self, runner: Any) -> None:
        self._cv = threading.Condition()
        self.events: list[dict[str, Any]] = []
        self.phases: list[tuple[str, str]] = []
        runner.on_event = self._on_event
        runner.on_phase = self._on_phase

    def _on_event(self, ev: dict[str, Any]) -> None:
        with self._cv:
            self.events.append(ev)
            self._cv.notify_all()

    def _on_phase(self, job_id: str, phase: str) -> None:
        with self._cv:
            self.phases.append((job_id, phase))
            self._cv.notify_all()

    def wait_for(self, pred: Callable[[], bool], what: str, timeout_s: float = 60.0) -> None:
        with self._cv:
            if not self._cv.wait_for(pred, timeout_s):
                raise AssertionError(f"timed out waiting for {what}")

    def ties(self, job_id: str, tie: str = "ok") -> int:
        return sum(
            1
            for ev in self.events
            if ev["job_id"] == job_id
            and ev["type"] == "intersection"
            and ev["intersection"]["tie"] == tie
        )

    def wait_ties(self, job_id: str, n: int, timeout_s: float = 60.0) -> None:
        """Until `n` intersections of the job were reported tied (journalled before)."""
        self.wait_for(lambda: self.ties(job_id) >= n, f"{n} tie(s) of job {job_id}", timeout_s)

    def phases_of(self, job_id: str) -> list[str]:
        with self._cv:
            return [p for j, p in self.phases if j == job_id]

    def wait_phase(self, job_id: str, phase: str, timeout_s: float = 60.0) -> None:
        self.wait_for(lambda: (job_id, phase) in self.phases, f"job {job_id} in {phase}", timeout_s)


def poll_until(pred: Callable[[], bool], what: str, timeout_s: float = 60.0) -> None:
    """For a service in another process: poll `pred` until it holds (bounded)."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


@pytest.fixture
def job_watch() -> Callable[[Any], JobWatch]:
    return JobWatch


@pytest.fixture
def cell_helpers() -> SimpleNamespace:
    """`poll_until` for tests (conftest is not importable as a module)."""
    return SimpleNamespace(poll_until=poll_until)
