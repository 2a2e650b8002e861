"""Fixtures of the cell-service tests: a loopback-only simulated service and its client.

The service listens on tcp/127.0.0.1:<free port> in peer mode with multicast and gossip
scouting off; the client is a separate zenoh session connecting to it. Half-resolution
camera intrinsics keep rendering cheap without changing the behaviour.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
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
