"""The zenoh API of DESIGN §5 on loopback: a full dry run and malformed requests."""

from __future__ import annotations

import json
import time
from typing import Any

import pytest
import zenoh

from cell.service import RemoteError, Route, match_route


def _collect_state(client: Any, n: int, timeout_s: float) -> list[dict[str, Any]]:
    got: list[dict[str, Any]] = []
    sub = client.session.declare_subscriber(
        f"{client.prefix}/state", lambda s: got.append(json.loads(s.payload.to_bytes()))
    )
    deadline = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < deadline:
        time.sleep(0.05)
    sub.undeclare()
    return got


def test_full_dry_run_tie_then_dock_over_zenoh(make_service: Any) -> None:
    svc, client = make_service()
    assert client.alive()
    states = _collect_state(client, 3, 10.0)
    assert len(states) >= 3 and states[-1]["mode"] == "idle"
    assert len(states[-1]["joint_positions_rad"]) == 6 and states[-1]["base_pose"] is not None

    events: list[dict[str, Any]] = []
    # Subscribed before the submit: on the virtual clock the job may be perceiving before a
    # subscriber declared after the submit reaches the service (zenoh keeps one session's
    # declarations and queries in order).
    sub = client.session.declare_subscriber(
        f"{client.prefix}/events/jobs/**",
        lambda sample: events.append(json.loads(sample.payload.to_bytes())),
    )
    rec = client.submit({"kind": "tie"})
    assert rec["state"] == "queued" and rec["kind"] == "tie" and rec["reason"] is None
    final = client.follow(rec["job_id"], 60.0)
    sub.undeclare()
    assert final["state"] == "done", final["reason"]
    assert final["progress"]["done"] == final["progress"]["total"] >= 6
    tied = [i for i in final["results"]["intersections"] if i["tie"] == "ok"]
    assert len(tied) == final["progress"]["done"]
    for i in tied:
        assert len(i["base_T_tcp"]) == 4 and i["timings_s"]["tie_s"] > 0
    orders = [i["order"] for i in tied]
    # Each crossing once, along the S-path from whichever end the arm ties quicker
    # (`motion.sequence.choose_s_variant`).
    assert len(set(orders)) == len(orders)
    assert orders in (sorted(orders), sorted(orders, reverse=True))
    states_seen = [e["state"] for e in events if e["type"] == "state"]
    for s in ("perceiving", "planning", "tying"):
        assert s in states_seen
    assert sum(1 for e in events if e["type"] == "intersection") >= 1
    # The job record by id, and the list.
    assert client.job(rec["job_id"])["state"] == "done"
    assert [j["job_id"] for j in client.jobs()] == [rec["job_id"]]
    # The journal has every tie, written before its event.
    rows = svc.journal.ties(rec["job_id"])
    assert sorted(r.order for r in rows if r.status == "ok") == sorted(orders)

    # A dock job: the closed loop converges within the tolerances.
    d = client.follow(client.submit({"kind": "dock"})["job_id"], 60.0)
    assert d["state"] == "done", d["reason"]
    (res,) = d["results"]["docking"]
    assert res["ok"] and abs(res["heading_err_rad"]) <= 0.5 * 3.14159 / 180
    assert abs(res["distance_err_m"]) <= 0.010


def test_jobs_are_queued_one_at_a_time(make_service: Any) -> None:
    _svc, client = make_service()
    a = client.submit({"kind": "tie", "max_count": 2})
    b = client.submit({"kind": "tie", "max_count": 1})
    assert b["state"] == "queued"
    assert client.follow(a["job_id"], 60.0)["state"] == "done"
    fb = client.follow(b["job_id"], 60.0)
    assert fb["state"] == "done" and fb["progress"]["done"] == 1


BAD = [
    (b"\xff\xfe\x00garbage", "bad_payload"),
    (b"{not json", "bad_payload"),
    (json.dumps({"zones": 2}).encode(), "bad_job"),
    (json.dumps({"kind": "weld"}).encode(), "bad_job"),
    (json.dumps({"kind": "cage", "zones": "many"}).encode(), "bad_job"),
    (json.dumps({"kind": "tie", "max_count": [1]}).encode(), "bad_job"),
    (json.dumps(["kind", "tie"]).encode(), "bad_job"),
    (b"x" * (10 * 1024 * 1024), "payload_too_large"),
]


@pytest.mark.parametrize("payload, code", BAD, ids=[c for _, c in BAD])
def test_malformed_jobs_get_error_replies(make_service: Any, payload: bytes, code: str) -> None:
    _svc, client = make_service()
    with pytest.raises(RemoteError) as ei:
        client.request("api/jobs", payload)
    assert ei.value.code == code and ei.value.remote_message
    # The service is still there and still works.
    assert client.alive()
    assert client.jobs() == []
    assert client.state()["mode"] == "idle"


def test_raw_error_reply_has_the_error_payload(make_service: Any) -> None:
    _svc, client = make_service()
    replies = list(
        client.session.get(f"{client.prefix}/api/jobs", payload=b'{"kind": 1}', timeout=10)
    )
    assert len(replies) == 1 and replies[0].err is not None
    body = json.loads(replies[0].err.payload.to_bytes())
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}


def test_unknown_job_and_key(make_service: Any) -> None:
    _svc, client = make_service()
    for key in ("api/jobs/nope", "api/jobs/nope/cancel", "api/jobs/nope/other", "api/whatever"):
        with pytest.raises(RemoteError) as ei:
            client.request(key)
        assert ei.value.code == "not_found"
    assert client.request("api/state")["cell_id"] == client.prefix.split("/")[1]
    with pytest.raises(RemoteError) as ei:
        client.request("api/estop", json.dumps({"engage": "yes please"}))
    assert ei.value.code == "bad_payload"
    assert client.alive()


def test_service_listens_only_on_loopback(make_service: Any) -> None:
    svc, _client = make_service()
    assert all("127.0.0.1" in ep for ep in svc.config.zenoh.listen)
    # A peer with multicast scouting and no endpoint finds nothing.
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    s = zenoh.open(conf)
    try:
        replies = list(s.get("rebar/t/api/jobs", timeout=1.0))
        assert replies == []
    finally:
        s.close()


def test_route_table_matches_whole_keys_and_names_the_chunks() -> None:
    def jobs(data: Any) -> dict[str, Any]:
        return {"route": "jobs"}

    def job(data: Any, job_id: str) -> dict[str, Any]:
        return {"route": "job", "job_id": job_id}

    def cancel(data: Any, job_id: str) -> dict[str, Any]:
        return {"route": "cancel", "job_id": job_id}

    routes = (
        Route("api/jobs", jobs),
        Route("api/jobs/<job_id>", job),
        Route("api/jobs/<job_id>/cancel", cancel),
    )
    assert match_route(routes, "api/jobs") == (jobs, {})
    assert match_route(routes, "api/jobs/abc") == (job, {"job_id": "abc"})
    assert match_route(routes, "api/jobs/cancel") == (job, {"job_id": "cancel"})
    assert match_route(routes, "api/jobs/abc/cancel") == (cancel, {"job_id": "abc"})
    for key in ("", "api", "api/job", "api/jobs/abc/stop", "api/jobs/abc/cancel/x", "x/jobs"):
        assert match_route(routes, key) is None
