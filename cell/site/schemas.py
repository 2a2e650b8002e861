"""Every message of the site API (`rebar/site/<site_id>/...`), of the cells' lease API
(`rebar/<cell_id>/api/lease`, `api/site`) and the coordinator's `site.toml`, as pydantic
models, with the cell API's conventions (`cell.schemas`): requests strict, errors as
`{"error": {"code", "message"}}`, JSON Schemas exported to `docs/schemas/site/`
(`python -m cell.site.schemas`; `tests/cell/test_site_schemas.py` checks them).

Frames: the site frame is the site's one fixed frame; a cage's zones are intervals along
its y axis (`y0_m` < `y1_m`, the cage's front facing the robots' docking line).
"""

from __future__ import annotations

import json
import tomllib
from enum import StrEnum
from pathlib import Path
from typing import Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from cell.schemas import describe_errors, write_texts
from rebar_common.errors import ConfigError, InputError

ID_PATTERN = r"^[A-Za-z0-9_\-]+$"
M = TypeVar("M", bound=BaseModel)


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid")


class _Request(_Msg):
    model_config = ConfigDict(extra="forbid", strict=True)


class BadSiteRequest(InputError):
    code = "bad_payload"


def parse_request(model: type[M], data: Any, what: str) -> M:
    """Validate a request (a dict) strictly; a bad one raises `BadSiteRequest` naming the
    field."""
    try:
        return model.model_validate(data)
    except ValidationError as err:
        raise BadSiteRequest(f"{what}: {describe_errors(err)}") from None


# ------------------------------------------------------------------------------------------
# Cages and zones (site frame)


class ZoneGeometry(_Request):
    """One zone: what one robot ties from one stand, an interval along the cage."""

    zone_id: str = Field(pattern=ID_PATTERN)
    y0_m: float = Field(ge=-1e4, le=1e4)
    y1_m: float = Field(ge=-1e4, le=1e4)

    @model_validator(mode="after")
    def _ordered(self) -> ZoneGeometry:
        if not self.y1_m - self.y0_m > 0.05:
            raise ValueError(f"zone {self.zone_id!r}: y1_m must exceed y0_m by 0.05 m at least")
        return self

    @property
    def centre_y_m(self) -> float:
        return 0.5 * (self.y0_m + self.y1_m)

    @property
    def width_m(self) -> float:
        return self.y1_m - self.y0_m


class CageGeometry(_Request):
    """A cage of the site: its zones along the site frame's y."""

    cage_id: str = Field(pattern=ID_PATTERN)
    zones: list[ZoneGeometry] = Field(min_length=1, max_length=500)


# ------------------------------------------------------------------------------------------
# The cell's side: its descriptor and its leases


class CellSiteInfo(_Msg):
    """`rebar/<cell_id>/api/site`: who answers for the cell id, and where it works."""

    cell_id: str
    #: A random id of this service process: two different ones for one cell id is a cell
    #: id claimed twice.
    instance: str
    site_id: str | None
    #: The base's start pose in the site frame: x_m, y_m, yaw_rad.
    site_T_base_start: list[float]
    #: Where the base stands now along the cage (site frame y), as the cell reckons it.
    site_y_m: float
    reach_y_m: list[float]


#: What a lease request does.
LeaseAction = Literal["grant", "renew", "release"]


class LeaseRequest(_Request):
    """`rebar/<cell_id>/api/lease`: the coordinator grants, renews or releases a zone."""

    site_id: str = Field(pattern=ID_PATTERN)
    zone_id: str = Field(min_length=1, max_length=200)
    epoch: int = Field(ge=1)
    action: LeaseAction
    #: How long the lease runs from the moment the cell receives it (s, the cell's clock).
    ttl_s: float = Field(default=10.0, gt=0.0, le=3600.0)


class LeaseStatus(_Msg):
    cell_id: str
    site_id: str
    zone_id: str
    epoch: int
    held: bool
    remaining_s: float


class TieRecord(_Request):
    """`rebar/site/<site_id>/api/ties`: a cell's tie, `started` before the tool fires and
    again with its result; the coordinator journals it (the site's tie ledger) and refuses
    a record under a stale epoch."""

    site_id: str = Field(pattern=ID_PATTERN)
    zone_id: str = Field(min_length=1, max_length=200)
    epoch: int = Field(ge=1)
    cell_id: str = Field(pattern=ID_PATTERN)
    job_id: str = Field(min_length=1, max_length=64)
    order: int = Field(ge=0)
    status: Literal["started", "ok", "jam", "no_wire", "timeout", "fault", "aborted"]
    #: y along the cage in the site frame; x, z in the frame of the base docked at the zone.
    position_m: list[float] = Field(min_length=3, max_length=3)
    #: The cell's clock at the record (the sim clock in simulation, s).
    cell_clock_s: float
    #: Simulation only: where the tool really was (sim world = site frame), for the
    #: bench's count of double ties; null on a real cell.
    truth_site_m: list[float] | None = None


class TieAck(_Msg):
    accepted: bool
    zone_id: str
    epoch: int


# ------------------------------------------------------------------------------------------
# Site jobs


class SiteJobSpec(_Request):
    """`rebar/site/<site_id>/api/jobs`: tie these cages or zones. `cages`: ids of the
    site's cages (site.toml), all their zones; `zones`: `<cage_id>/<zone_id>` of them;
    `new_cages`: cages given here (their zones must not overlap)."""

    cages: list[str] = Field(default_factory=list, max_length=100)
    zones: list[str] = Field(default_factory=list, max_length=1000)
    new_cages: list[CageGeometry] = Field(default_factory=list, max_length=20)
    max_count: int | None = Field(default=None, ge=1, le=1000, description="per zone")

    @model_validator(mode="after")
    def _something(self) -> SiteJobSpec:
        if not (self.cages or self.zones or self.new_cages):
            raise ValueError("a site job names at least one cage or zone")
        return self


class ZoneState(StrEnum):
    PENDING = "pending"
    ASSIGNED = "assigned"
    DONE = "done"
    FAILED = "failed"


class SiteJobState(StrEnum):
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"


class ZoneAssignment(_Msg):
    """One zone of a site job, as the coordinator journals it."""

    zone_key: str  # <cage_id>/<zone_id>
    y0_m: float
    y1_m: float
    state: ZoneState = ZoneState.PENDING
    #: The cell whose block the zone is in (`planner.plan_blocks`), by measured speed.
    planned_cell: str | None = None
    cell_id: str | None = None
    epoch: int = 0
    cell_job_id: str | None = None
    #: Cells that held the zone before (a lease that lapsed, a job that failed).
    history: list[str] = Field(default_factory=list)
    attempts: int = 0
    tied: int = 0
    reason: str | None = None
    #: The zone job's span on its cell's clock (sim s in simulation): [start, end].
    clock_span_s: list[float] = Field(default_factory=list)
    #: The clock seconds every zone job of the zone took that ended (failed ones too).
    spent_s: float = 0.0
    #: Earlier attempts taken back before their job ended: [cell_id, job_id], followed to
    #: their end for their clock time.
    open_attempts: list[list[str]] = Field(default_factory=list)
    assigned_s: float | None = None
    finished_s: float | None = None


class SiteJobRecord(_Msg):
    job_id: str
    spec: dict[str, Any]
    state: SiteJobState = SiteJobState.RUNNING
    reason: str | None = None
    zones: list[ZoneAssignment]
    reassignments: int = 0
    progress: dict[str, int] = Field(default_factory=lambda: {"done": 0, "total": 0})
    created_s: float
    updated_s: float


class SiteJobList(_Msg):
    jobs: list[SiteJobRecord]


class SiteCellView(_Msg):
    cell_id: str
    alive: bool
    conflict: bool = False
    site_y_m: float | None = None
    reach_y_m: list[float] = Field(default_factory=list)
    zone_key: str | None = None
    #: Measured: seconds of the cell's clock per tie (null until a zone was tied).
    s_per_tie: float | None = None


class SiteState(_Msg):
    """`rebar/site/<site_id>/state` (published) and `api/state`."""

    site_id: str
    cells: list[SiteCellView]
    jobs_running: int
    stamp_s: float


class SiteEvent(_Msg):
    """`rebar/site/<site_id>/events/jobs/<job_id>`: a zone changed hands or state."""

    job_id: str
    seq: int
    type: Literal["zone", "job", "cell"]
    zone: ZoneAssignment | None = None
    state: SiteJobState
    message: str = ""
    stamp_s: float


# ------------------------------------------------------------------------------------------
# site.toml


class SiteZenoh(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    mode: Literal["client", "peer"] = "client"
    connect: list[str] = Field(default_factory=list)
    listen: list[str] = Field(default_factory=list)
    config_file: Path | None = None


#: Between two zones' widened bands when they are worked at the same time (m).
SEAM_CLEARANCE_M = 0.02


class SiteConfig(BaseModel):
    """`site.toml` of `rebar-cell site serve` (every key in deploy/site.example.toml)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    site_id: str = Field(default="site", pattern=ID_PATTERN)
    journal_path: Path = Path("runs/site.sqlite")
    #: Two cells never work at the same time on zones closer than this along the cage (m).
    min_separation_m: float = Field(default=1.5, ge=0.0, le=100.0)
    #: A lease runs this long from each grant or renewal (s); renewed every third of it.
    lease_ttl_s: float = Field(default=10.0, gt=0.2, le=3600.0)
    #: Added to a lease's end before its zone goes to another cell: the cells' clocks may
    #: run this much slower than the coordinator's over one lease (fraction of the ttl).
    clock_drift: float = Field(default=0.01, ge=0.0, le=0.5)
    #: A zone job that fails this many times makes its zone (and the job) fail.
    max_attempts: int = Field(default=3, ge=1, le=100)
    #: Crossings within this of a zone's band (m) go to its cell as tied elsewhere.
    prior_margin_m: float = Field(default=0.25, ge=0.0, le=5.0)
    seam_m: float = Field(default=0.05, ge=0.0, le=0.5)
    period_s: float = Field(default=0.1, gt=0.0, le=5.0)
    request_timeout_s: float = Field(default=2.0, gt=0.0, le=60.0)
    cages: list[CageGeometry] = Field(default_factory=list)
    zenoh: SiteZenoh = Field(default_factory=SiteZenoh)

    @property
    def working_gap_m(self) -> float:
        """The least gap between two zones worked at the same time: `min_separation_m`,
        and never less than the two zones' widened bands need not to overlap (each reaches
        `seam_m` past its edge: a seam column in both, tied by both at once)."""
        return max(self.min_separation_m, 2.0 * self.seam_m + SEAM_CLEARANCE_M)


def site_config_from_dict(data: dict[str, Any], source: str = "<dict>") -> SiteConfig:
    from cell.site.planner import check_cages

    try:
        cfg = SiteConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(f"invalid site config {source}: {describe_errors(err)}") from None
    try:
        check_cages(cfg.cages)
    except InputError as err:
        raise ConfigError(f"invalid site config {source}: {err}") from None
    return cfg


def load_site_config(path: str | Path) -> SiteConfig:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"site config {str(p)!r} does not exist")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise ConfigError(f"site config {str(p)!r} is not valid TOML: {err}") from None
    return site_config_from_dict(data, repr(str(p)))


EXPORTED: dict[str, type[BaseModel]] = {
    "site_job_spec": SiteJobSpec,
    "site_job_record": SiteJobRecord,
    "site_job_list": SiteJobList,
    "site_state": SiteState,
    "site_event": SiteEvent,
    "site_lease_request": LeaseRequest,
    "site_lease_status": LeaseStatus,
    "site_tie_record": TieRecord,
    "site_tie_ack": TieAck,
    "site_cell_info": CellSiteInfo,
}


def schema_texts() -> dict[str, str]:
    return {
        f"{name}.schema.json": json.dumps(model.model_json_schema(), indent=2, sort_keys=True)
        + "\n"
        for name, model in EXPORTED.items()
    }


def export_schemas(out_dir: Path) -> list[Path]:
    return write_texts(schema_texts(), out_dir)


SCHEMA_DIR = Path(__file__).resolve().parents[2] / "docs" / "schemas" / "site"

if __name__ == "__main__":  # python -m cell.site.schemas -> docs/schemas/site/
    for p in export_schemas(SCHEMA_DIR):
        print(p)
