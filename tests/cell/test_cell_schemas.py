"""Job specs, records and the exported JSON Schemas."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cell.schemas import (
    CageJobSpec,
    DockSpec,
    ErrorReply,
    TieSpec,
    export_schemas,
    parse_job_spec,
    schema_texts,
)
from rebar_common.errors import JobError

DOCS = Path(__file__).resolve().parents[2] / "docs" / "schemas"


def test_committed_schemas_match_the_models() -> None:
    texts = schema_texts()
    for name, text in texts.items():
        path = DOCS / name
        assert path.is_file(), f"{path} missing: run `python -m cell.schemas`"
        assert path.read_text(encoding="utf-8") == text, (
            f"{name} is stale: run python -m cell.schemas"
        )
    assert sorted(p.name for p in DOCS.glob("*.schema.json")) == sorted(texts)


def test_export_writes_every_schema(tmp_path: Path) -> None:
    written = export_schemas(tmp_path)
    assert len(written) == len(schema_texts())
    for p in written:
        json.loads(p.read_text())


def test_minimal_specs_are_valid() -> None:
    assert isinstance(parse_job_spec({"kind": "dock"}), DockSpec)
    assert isinstance(parse_job_spec({"kind": "tie"}), TieSpec)
    cage = parse_job_spec('{"kind": "cage", "zones": 2}')
    assert isinstance(cage, CageJobSpec) and cage.zones == 2


@pytest.mark.parametrize(
    "spec, fragment",
    [
        ({}, "kind"),
        ({"kind": "weld"}, "weld"),
        ({"kind": "cage", "zones": "two"}, "zones"),
        ({"kind": "cage", "zones": 0}, "zones"),
        ({"kind": "tie", "max_count": -1}, "max_count"),
        ({"kind": "dock", "standoff_m": float("nan")}, "standoff_m"),
        ({"kind": "tie", "colour": "red"}, "colour"),
        ([1, 2], "root"),
    ],
)
def test_bad_specs_name_the_field(spec: object, fragment: str) -> None:
    with pytest.raises(JobError) as ei:
        parse_job_spec(spec)
    assert fragment in str(ei.value)


def test_error_payload_shape() -> None:
    body = ErrorReply.of("bad_job", "nope").model_dump()
    assert body == {"error": {"code": "bad_job", "message": "nope"}}


@pytest.mark.parametrize(
    "spec, fragment",
    [
        ({"kind": "tie", "max_count": "2"}, 'max_count: expected a JSON integer, got "2"'),
        ({"kind": "tie", "max_count": True}, "max_count: expected a JSON integer, got true"),
        ({"kind": "tie", "max_count": 2.0}, "max_count: expected a JSON integer, got 2.0"),
        ({"kind": "dock", "standoff_m": "1"}, 'standoff_m: expected a JSON number, got "1"'),
        ({"kind": "nope"}, "kind: expected one of 'dock', 'tie', 'cage', 'zone', got \"nope\""),
        ({}, "kind: required field missing"),
    ],
)
def test_specs_are_strict_and_errors_are_worded_without_urls(spec: object, fragment: str) -> None:
    with pytest.raises(JobError) as ei:
        parse_job_spec(spec)
    assert fragment in str(ei.value) and "http" not in str(ei.value)


def test_a_json_integer_is_a_number() -> None:
    spec = parse_job_spec(
        '{"kind": "dock", "standoff_m": 1, "distance_tol_m": 0}'.replace("0}", "0.01}")
    )
    assert isinstance(spec, DockSpec) and spec.standoff_m == 1.0
    assert parse_job_spec({"kind": "cage", "zone_width_m": 1}).zone_width_m == 1.0  # type: ignore[union-attr]


def test_estop_request_is_strict() -> None:
    from cell.schemas import parse_estop_request
    from rebar_common.errors import InputError

    assert parse_estop_request({"engage": False, "epoch": 2}).epoch == 2
    for bad in ({"engage": "no"}, {"engage": 0}, {"engage": True, "epoch": "1"}, {}):
        with pytest.raises(InputError) as ei:
            parse_estop_request(bad)
        assert ei.value.code == "bad_payload" and "http" not in str(ei.value)
