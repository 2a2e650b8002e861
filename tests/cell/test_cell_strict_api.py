"""The API is as strict as its published JSON Schemas (issue 18 items 2, 9, 10, 12).

Over the real zenoh API against a loopback service: booleans are JSON booleans and integers
JSON integers (no "no", "0", 0 or "2"), error texts name the field and carry no library
URL, the job queue is bounded, oversize payloads are refused before they are read, deep
nesting is a `bad_payload`, and `shutting_down` is a JSON error reply. Plus the published
`job_spec` schema as a client's validator sees it, and the zenoh config a cell.toml with a
zenoh `config_file` gives.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

import jsonschema
import pytest
import zenoh

from cell.config import load_config
from cell.service import RemoteError, free_tcp_endpoint

pytestmark = pytest.mark.timeout(120)

DOCS = Path(__file__).resolve().parents[2] / "docs" / "schemas"
ZENOH_DIR = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"

#: What a lenient parser read as "release" / "engage".
RELEASE_LIKE: list[Any] = ["no", "off", "false", "0", "n", 0, 0.0]
ENGAGE_LIKE: list[Any] = ["yes", "true", "on", 1, 1.0]


def _refused(client: Any, key: str, payload: Any) -> RemoteError:
    with pytest.raises(RemoteError) as ei:
        client.request(key, json.dumps(payload))
    return ei.value


def _clean(message: str) -> None:
    assert "pydantic" not in message and "http" not in message, message


def test_estop_engage_must_be_a_json_boolean(make_service: Any) -> None:
    _svc, client = make_service()
    assert client.estop(True)["estop"] is True
    for value in RELEASE_LIKE:
        err = _refused(client, "api/estop", {"engage": value})
        assert err.code == "bad_payload", (value, err)
        assert f"engage: expected a JSON boolean, got {json.dumps(value)}" in err.remote_message
        _clean(err.remote_message)
        assert client.request("api/state")["estop"] is True, f"{value!r} released the e-stop"
    assert client.estop(False)["estop"] is False
    for value in ENGAGE_LIKE:
        err = _refused(client, "api/estop", {"engage": value})
        assert err.code == "bad_payload", (value, err)
        assert client.request("api/state")["estop"] is False, f"{value!r} engaged the e-stop"
    for epoch in ("1", True, 1.0, [1]):
        err = _refused(client, "api/estop", {"engage": False, "epoch": epoch})
        assert err.code == "bad_payload" and "epoch: expected a JSON integer" in err.remote_message
    err = _refused(client, "api/estop", {"engage": False, "force": True})
    assert err.code == "bad_payload" and "force: unknown field" in err.remote_message


@pytest.mark.parametrize(
    "spec, field, expected",
    [
        ({"kind": "tie", "max_count": "2"}, "max_count", "a JSON integer"),
        ({"kind": "tie", "max_count": True}, "max_count", "a JSON integer"),
        ({"kind": "tie", "max_count": 2.0}, "max_count", "a JSON integer"),
        ({"kind": "cage", "zones": "2"}, "zones", "a JSON integer"),
        ({"kind": "dock", "max_iterations": "8"}, "max_iterations", "a JSON integer"),
        ({"kind": "dock", "standoff_m": "1.0"}, "standoff_m", "a JSON number"),
        ({"kind": "dock", "standoff_m": False}, "standoff_m", "a JSON number"),
        ({"kind": "cage", "zone_width_m": "0.45"}, "zone_width_m", "a JSON number"),
    ],
)
def test_job_specs_take_no_coercion(
    make_service: Any, spec: dict[str, Any], field: str, expected: str
) -> None:
    _svc, client = make_service()
    err = _refused(client, "api/jobs", spec)
    assert err.code == "bad_job", err
    assert f"{field}: expected {expected}, got {json.dumps(spec[field])}" in err.remote_message
    _clean(err.remote_message)
    assert client.jobs() == []


def test_bad_kind_names_the_kinds_without_urls(make_service: Any) -> None:
    _svc, client = make_service()
    err = _refused(client, "api/jobs", {"kind": "nope"})
    assert err.code == "bad_job" and '"nope"' in err.remote_message
    for kind in ("dock", "tie", "cage"):
        assert kind in err.remote_message
    _clean(err.remote_message)


def test_the_queue_is_bounded(make_service: Any) -> None:
    svc, client = make_service(jobs={"max_queued": 2})
    hold, held = threading.Event(), threading.Event()

    def on_phase(job_id: str, phase: str) -> None:  # the runner thread waits here
        if phase == "perceiving" and not held.is_set():
            held.set()
            assert hold.wait(60.0)

    svc.runner.on_phase = on_phase
    first = client.submit({"kind": "tie", "max_count": 1})
    try:
        assert held.wait(60.0)
        queued = [client.submit({"kind": "tie", "max_count": 1}) for _ in range(2)]
        err = _refused(client, "api/jobs", {"kind": "tie"})
        assert err.code == "queue_full" and "max_queued" in err.remote_message
        assert len(client.jobs()) == 3
        # A slot freed is a slot to take.
        client.cancel(queued[0]["job_id"])
        client.submit({"kind": "tie", "max_count": 1})
        assert _refused(client, "api/jobs", {"kind": "tie"}).code == "queue_full"
    finally:
        hold.set()
    assert client.follow(first["job_id"], 60.0)["state"] == "done"


def test_finished_jobs_are_not_kept_forever(make_service: Any) -> None:
    svc, client = make_service(jobs={"keep_finished": 2})
    ids = []
    for _ in range(4):
        rec = client.submit({"kind": "dock", "max_iterations": 1})
        client.follow(rec["job_id"], 60.0)
        ids.append(rec["job_id"])
    client.submit({"kind": "dock", "max_iterations": 1})  # the check runs on submit
    kept = {j["job_id"] for j in client.jobs()}
    assert ids[0] not in kept and ids[1] not in kept, kept
    assert ids[2] in kept and ids[3] in kept
    in_journal = {j["job_id"] for j in svc.journal.jobs()}
    assert ids[0] not in in_journal and ids[1] not in in_journal


class _Huge:
    """A query payload of 64 MB that must never be read (`to_bytes` copies it)."""

    reads = 0

    def __len__(self) -> int:
        return 64 * 1024 * 1024

    def to_bytes(self) -> bytes:
        type(self).reads += 1
        raise AssertionError("the oversize payload was read")


def test_oversize_payload_never_reaches_the_decode_path(make_service: Any) -> None:
    from cell.service import PayloadTooLarge

    svc, client = make_service()
    _Huge.reads = 0
    with pytest.raises(PayloadTooLarge) as ei:
        svc._handle(f"{svc.prefix}/api/jobs", _Huge())
    assert _Huge.reads == 0 and "67108864 bytes" in str(ei.value)
    # Over zenoh: the error reply, and the service is fine.
    with pytest.raises(RemoteError) as re:
        client.request("api/jobs", b" " * (svc.max_payload + 1))
    assert re.value.code == "payload_too_large"
    assert client.jobs() == []


@pytest.mark.parametrize(
    "payload",
    [
        "[" * 100_000 + "]" * 100_000,  # RecursionError in json.loads before the fix
        '{"kind": "tie", "x": ' + "[" * 40 + "]" * 40 + "}",
        '{"a": ' * 33 + "1" + "}" * 33,
    ],
    ids=["100000", "40", "33-objects"],
)
def test_deep_nesting_is_a_bad_payload(make_service: Any, payload: str) -> None:
    _svc, client = make_service()
    with pytest.raises(RemoteError) as ei:
        client.request("api/jobs", payload)
    assert ei.value.code == "bad_payload", ei.value
    assert "nested deeper than 32" in ei.value.remote_message
    # Brackets inside strings are text, not nesting; depth 32 itself is fine to parse.
    err = _refused(client, "api/jobs", {"kind": "tie", "order_method": "[" * 100})
    assert err.code == "bad_job"
    assert _refused(client, "api/jobs", {"kind": "tie", "x": json.loads("[" * 30 + "]" * 30)})
    assert client.alive()


def test_shutting_down_is_a_json_error_reply(make_service: Any) -> None:
    svc, client = make_service()
    svc._pool.shutdown(wait=True)  # what close() does before the queryable is undeclared
    replies = list(client.session.get(f"{client.prefix}/api/jobs", timeout=10.0))
    assert len(replies) == 1 and replies[0].err is not None
    err = replies[0].err
    assert str(err.encoding).startswith("application/json"), err.encoding
    body = json.loads(err.payload.to_bytes())
    assert body["error"]["code"] == "shutting_down" and body["error"]["message"]


# -- the published job_spec schema, as a client validates with it -----------------------------


def _schema(name: str) -> dict[str, Any]:
    return dict(json.loads((DOCS / f"{name}.schema.json").read_text()))


def test_job_spec_schema_is_a_oneof_over_the_kinds() -> None:
    schema = _schema("job_spec")
    jsonschema.Draft202012Validator.check_schema(schema)
    assert len(schema["oneOf"]) == 4
    zone = {
        "kind": "zone",
        "site_id": "s",
        "zone_id": "c/z0",
        "epoch": 1,
        "centre_y_m": 0.0,
        "width_m": 0.8,
    }
    for good in ({"kind": "tie"}, {"kind": "dock"}, {"kind": "cage", "zones": 2}, zone):
        jsonschema.validate(good, schema)
    for bad in (
        {"kind": "tie", "max_count": "2"},
        {"kind": "nope"},
        {},
        {"kind": "tie", "colour": "red"},
        {"kind": "dock", "standoff_m": True},
    ):
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(bad, schema)


def test_every_exported_schema_is_valid_and_the_estop_request_is_strict() -> None:
    for p in DOCS.glob("*.schema.json"):
        jsonschema.Draft202012Validator.check_schema(json.loads(p.read_text()))
    schema = _schema("estop_request")
    jsonschema.validate({"engage": False, "epoch": 3}, schema)
    for bad in ({"engage": "no"}, {"engage": 0}, {"engage": True, "epoch": "1"}):
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(bad, schema)


# -- zenoh config: cell.toml's listen/connect/scouting win over a zenoh config_file ----------


def _zenoh_file(tmp_path: Path, listen: str) -> Path:
    p = tmp_path / "z.json5"
    text = {
        "mode": "peer",
        "listen": {"endpoints": [listen]},
        "connect": {"endpoints": ["tcp/127.0.0.1:1"]},
        "scouting": {"multicast": {"enabled": True}, "gossip": {"enabled": True}},
    }
    p.write_text(json.dumps(text))  # JSON is JSON5
    return p


def _endpoints(conf: zenoh.Config, key: str) -> Any:
    return json.loads(conf.get_json(key))


def test_cell_toml_endpoints_and_scouting_win_over_the_zenoh_file(tmp_path: Path) -> None:
    from cell.cli.service import effective_config
    from cell.service import cell_session_config

    zfile = _zenoh_file(tmp_path, "tcp/0.0.0.0:7447")
    mine = free_tcp_endpoint()
    toml = tmp_path / "cell.toml"
    toml.write_text(
        f'cell_id = "t"\njournal_path = "{tmp_path / "j.sqlite"}"\n[zenoh]\n'
        f'config_file = "{zfile}"\nlisten = ["{mine}"]\nmulticast_scouting = false\n'
    )
    # As `rebar-cell serve --config cell.toml` builds it.
    cfg = effective_config(toml, None, None, None)
    assert cfg.zenoh.listen == [mine]
    conf = cell_session_config(cfg.zenoh)
    assert _endpoints(conf, "listen/endpoints") == [mine]
    assert _endpoints(conf, "connect/endpoints") == []
    assert _endpoints(conf, "scouting/multicast/enabled") is False
    assert _endpoints(conf, "scouting/gossip/enabled") is False
    # Without listen in cell.toml the cell's default (loopback) applies, not the file's.
    default = load_config(None).zenoh
    conf = cell_session_config(default.model_copy(update={"config_file": zfile}))
    assert _endpoints(conf, "listen/endpoints") == list(default.listen)


def test_shipped_zenoh_files_listen_nowhere_wide_and_scout_nowhere() -> None:
    for p in sorted(ZENOH_DIR.glob("*.json5")):
        conf = zenoh.Config.from_file(str(p))
        listen = conf.get_json("listen/endpoints")
        assert "0.0.0.0" not in listen and "[::]" not in listen, (p.name, listen)
        assert _endpoints(conf, "scouting/multicast/enabled") is False, p.name
        assert _endpoints(conf, "scouting/gossip/enabled") is False, p.name


def test_journal_prune_keeps_unfinished_jobs_and_the_head(tmp_path: Path) -> None:
    from cell.journal import Journal
    from cell.schemas import JobRecord, JobState

    path = tmp_path / "j.sqlite"
    j = Journal(path)

    def put(jid: str, state: JobState, t: float) -> None:
        rec = JobRecord(
            job_id=jid, kind="tie", spec={"kind": "tie"}, state=state, created_s=t, updated_s=t
        )
        j.put_job(rec.model_dump(mode="json"))

    put("run", JobState.TYING, 0.0)
    j.tie_started("run", 0, 0, (0.1, 0.2, 0.3))
    for i in range(5):
        put(f"f{i}", JobState.DONE, 10.0 + i)
        j.tie_started(f"f{i}", 0, 0, (0.0, 0.0, 0.0))
        j.tie_finished(f"f{i}", 0, 0, "ok", {})
        put(f"f{i}", JobState.DONE, 10.0 + i)
        j.set_value(f"zone/f{i}/0", {"x": 1})
    assert sorted(j.prune_finished(2)) == ["f0", "f1", "f2"]
    assert {r["job_id"] for r in j.jobs()} == {"run", "f3", "f4"}
    assert j.ties("f0") == [] and j.get_value("zone/f0/0") is None
    assert len(j.ties("run")) == 1 and j.get_value("zone/f3/0") == {"x": 1}
    j.close()
    # Reopened: nothing looks lost or corrupt, the unfinished job is still there to resume.
    j = Journal(path)
    try:
        assert j.journal_faults == []
        assert {r["job_id"] for r in j.jobs()} == {"run", "f3", "f4"}
        assert j.prune_finished(0) == ["f3"]  # f4's row holds the journal's last write
    finally:
        j.close()


def test_service_start_up_drops_finished_jobs_beyond_the_kept(make_service: Any) -> None:
    svc, client = make_service(jobs={"keep_finished": 1})
    for _ in range(3):
        client.follow(client.submit({"kind": "dock", "max_iterations": 1})["job_id"], 60.0)
    path, cfg = svc.journal.path, svc.config
    client.close()
    svc.close()
    from cell.service import CellService

    again = CellService(cfg)  # not started: what it loaded
    try:
        assert len(again.runner.list()) == 1
        assert len(again.journal.jobs()) == 1
    finally:
        again.close()
    assert path.exists()


def test_every_reply_code_and_api_key_is_documented() -> None:
    import re

    import cell.jobs.runner as runner
    import cell.schemas as schemas
    import cell.service as service
    from cell.jobs.states import IllegalTransition
    from rebar_common.errors import CellError, JobError

    doc = (Path(__file__).resolve().parents[2] / "docs" / "service.md").read_text()
    table = doc[doc.index("| code | when |") :]
    documented = set(re.findall(r"^\| `([a-z_]+)` \|", table, flags=re.M))
    raised = {JobError.code, IllegalTransition.code}
    for mod in (runner, schemas, service):
        for obj in vars(mod).values():
            if (
                isinstance(obj, type)
                and issubclass(obj, CellError)
                and obj.__module__ == mod.__name__
            ):
                raised.add(obj.code)
    raised -= {service.ServiceError.code, service.RemoteError.code}  # the client's own
    src = (Path(service.__file__)).read_text()
    raised |= set(re.findall(r'_reply_err\(\s*query,\s*"([a-z_]+)"', src))
    assert raised - documented == set(), f"undocumented reply codes: {raised - documented}"
    for key in (
        "api/jobs",
        "api/jobs/<job_id>",
        "api/jobs/<job_id>/cancel",
        "api/estop",
        "api/state",
    ):
        assert f"| `{key}` |" in doc, key
