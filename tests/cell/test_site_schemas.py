"""The site API's JSON Schemas in docs/schemas/site/ match the models (issue 21)."""

from __future__ import annotations

import json

import pytest

from cell.site.schemas import (
    SCHEMA_DIR,
    BadSiteRequest,
    LeaseRequest,
    SiteJobSpec,
    parse_request,
    schema_texts,
    site_config_from_dict,
)
from rebar_common.errors import ConfigError

pytestmark = pytest.mark.timeout(10)


def test_committed_site_schemas_match_the_models() -> None:
    texts = schema_texts()
    for name, text in texts.items():
        path = SCHEMA_DIR / name
        assert path.is_file(), f"{path} missing: run `python -m cell.site.schemas`"
        assert path.read_text(encoding="utf-8") == text, f"{name} is stale"
    assert sorted(p.name for p in SCHEMA_DIR.glob("*.schema.json")) == sorted(texts)
    for text in texts.values():
        json.loads(text)


def test_site_requests_are_strict_and_errors_name_the_field() -> None:
    with pytest.raises(BadSiteRequest, match=r"epoch: expected a JSON integer, got \"2\""):
        parse_request(
            LeaseRequest, {"site_id": "s", "zone_id": "z", "epoch": "2", "action": "renew"}, "lease"
        )
    with pytest.raises(BadSiteRequest, match="action"):
        parse_request(
            LeaseRequest, {"site_id": "s", "zone_id": "z", "epoch": 2, "action": "steal"}, "lease"
        )
    with pytest.raises(BadSiteRequest, match="unknown field"):
        parse_request(SiteJobSpec, {"cages": ["c"], "priority": 1}, "site job")


def test_a_site_config_with_overlapping_zones_is_refused() -> None:
    zones = [{"zone_id": "a", "y0_m": 0.0, "y1_m": 1.0}, {"zone_id": "b", "y0_m": 0.9, "y1_m": 2.0}]
    with pytest.raises(ConfigError, match="overlap"):
        site_config_from_dict({"cages": [{"cage_id": "c", "zones": zones}]})
    with pytest.raises(ConfigError, match="lease_ttl_s"):
        site_config_from_dict({"lease_ttl_s": 0})
