"""`rebar-cell submit | status | estop` against a loopback service."""

from __future__ import annotations

import json
from typing import Any

from typer.testing import CliRunner

from cell.cli import app


def _args(svc: Any) -> list[str]:
    return ["--cell-id", svc.config.cell_id, "--connect", svc.config.zenoh.listen[0]]


def test_submit_status_estop(make_service: Any) -> None:
    svc, _client = make_service()
    r = CliRunner()
    res = r.invoke(app, ["submit", "tie", "--max-count", "2", *_args(svc)])
    assert res.exit_code == 0, res.output
    assert "done" in res.output
    res = r.invoke(app, ["status", "--json", *_args(svc)])
    assert res.exit_code == 0, res.output
    data = json.loads(res.output)
    assert data["state"]["mode"] == "idle" and data["jobs"][0]["progress"]["done"] == 2
    res = r.invoke(app, ["estop", "on", *_args(svc)])
    assert res.exit_code == 0 and "ENGAGED" in res.output
    res = r.invoke(app, ["submit", "dock", *_args(svc)])
    assert res.exit_code == 1 and "estop_engaged" in res.output
    res = r.invoke(app, ["estop", "off", *_args(svc)])
    assert res.exit_code == 0 and "released" in res.output
    # A job that fails gives a non-zero exit code.
    res = r.invoke(app, ["submit", "dock", "--spec", '{"max_iterations": 1}', *_args(svc)])
    assert res.exit_code == 1 and "failed" in res.output
    res = r.invoke(app, ["submit", "cage", "--zones", "0", *_args(svc)])
    assert res.exit_code == 1 and "zones" in res.output


def test_client_without_a_service_fails_cleanly() -> None:
    from cell.service import free_tcp_endpoint

    res = CliRunner().invoke(app, ["status", "--connect", free_tcp_endpoint()])
    assert res.exit_code != 0
