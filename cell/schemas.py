"""Every message of the cell's zenoh API as a pydantic model (DESIGN §5).

Job specs (`DockSpec`, `TieSpec`, `CageJobSpec`, discriminated by `kind`; every field but
`kind` has a default; `parse_job_spec` validates one), job records (`JobRecord`, `JobList`),
job events (`JobEvent`), the cell state (`CellState`), the e-stop request (`EstopRequest`)
and the error payload (`ErrorReply`). `TERMINAL_STATES` are the job states a job never
leaves.

What clients send (`_Request`: the job specs, the e-stop request) is validated in pydantic's
strict mode, exactly as the published JSON Schemas say: a boolean is a JSON boolean (never
`"no"`, `0` or `"false"`), an integer a JSON integer (never `"2"`, `2.0` or `true`), a number
a JSON number (an integer such as `1` is a number). `describe_errors` words pydantic's
errors as `field: expected ..., got <JSON>` (no library URLs).

`EXPORTED` names the JSON Schema files: `docs/schemas/<name>.schema.json` (`job_spec` is
the `oneOf` of the three specs discriminated by `kind`, what a client validates a spec
against). `python -m cell.schemas` regenerates them with `export_schemas`;
`tests/cell/test_cell_schemas.py` checks that the committed files match these models.
"""

from __future__ import annotations

import json
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from rebar_common.errors import InputError, JobError

Matrix4 = list[list[float]]


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid")


class _Request(_Msg):
    """A message a client sends: validated strictly (JSON types as the schema says)."""

    model_config = ConfigDict(extra="forbid", strict=True)


# ------------------------------------------------------------------------------------------
# Job specs


class DockSpec(_Request):
    """Servo the base to `standoff_m` in front of the cage's front layer, facing it."""

    kind: Literal["dock"]
    standoff_m: float | None = Field(
        default=None, gt=0.2, le=3.0, description="base origin to the layer; null = cell default"
    )
    heading_tol_rad: float = Field(default=0.5 * 3.141592653589793 / 180.0, gt=0, le=0.2)
    distance_tol_m: float = Field(default=0.010, gt=0, le=0.2)
    max_iterations: int = Field(default=8, ge=1, le=50)


class TieSpec(_Request):
    """Tie the intersections of the zone in front of the robot."""

    kind: Literal["tie"]
    max_count: int | None = Field(default=None, ge=1, le=1000, description="tie at most this many")
    order_method: Literal["plane", "pixel"] = "plane"


class CageJobSpec(_Request):
    """Dock + tie for `zones` work zones, moving the base along the cage between them."""

    kind: Literal["cage"]
    zones: int = Field(default=1, ge=1, le=50)
    zone_width_m: float | None = Field(
        default=None,
        gt=0.05,
        le=3.0,
        description="zone width along the cage (m); default: from the arm's reach and the "
        "camera's view (cell.jobs.zones)",
    )
    direction: Literal["left", "right"] = "right"
    standoff_m: float | None = Field(default=None, gt=0.2, le=3.0)
    heading_tol_rad: float = Field(default=0.5 * 3.141592653589793 / 180.0, gt=0, le=0.2)
    distance_tol_m: float = Field(default=0.010, gt=0, le=0.2)
    max_iterations: int = Field(default=8, ge=1, le=50)
    max_count: int | None = Field(default=None, ge=1, le=1000, description="per zone")
    order_method: Literal["plane", "pixel"] = "plane"
    #: A crossing of a zone's band the planner cannot tie from the docked base (out of
    #: reach, at a joint limit or singularity, or colliding): "fail" stops the job before
    #: the zone's first tie with what is out of reach; "skip" reports it skipped and ties
    #: the rest.
    unreachable: Literal["fail", "skip"] = "fail"
    #: The inclination (deg, top leaning away) of the layer the survey pose faces; None:
    #: read from the first docking capture (`cell.jobs.dock`), then kept here for a
    #: resumed job.
    survey_tilt_deg: float | None = Field(default=None, ge=-85.0, le=85.0)


class PriorTie(_Request):
    """A crossing of a site zone that a cell already tied or started (the site's ledger):
    never tied again. `position_m`: y along the cage in the site frame, x and z in the
    frame of the base docked in front of the zone (`ZoneJobSpec`)."""

    position_m: list[float] = Field(min_length=3, max_length=3)
    status: Literal["started", "ok", "jam", "no_wire", "timeout", "fault", "aborted"]


class ZoneJobSpec(_Request):
    """One zone of a site's cage, under a lease of the site's coordinator (`cell.site`):
    drive along the cage to face the zone, dock, tie its band; the lease (`site_id`,
    `zone_id`, `epoch`) is checked before every tie and the job stops when it is not held."""

    kind: Literal["zone"]
    site_id: str = Field(pattern=r"^[A-Za-z0-9_\-]+$")
    zone_id: str = Field(min_length=1, max_length=200)
    epoch: int = Field(ge=1)
    #: The zone's centre along the cage (site frame y, m) and its width (m).
    centre_y_m: float = Field(ge=-1e4, le=1e4)
    width_m: float = Field(gt=0.05, le=3.0)
    #: The band is widened by this on each side so that a column on a zone's edge is in
    #: one of the two zones; what the neighbour tied is in `prior` and left out.
    seam_m: float = Field(default=0.05, ge=0.0, le=0.5)
    prior: list[PriorTie] = Field(default_factory=list, max_length=5000)
    standoff_m: float | None = Field(default=None, gt=0.2, le=3.0)
    heading_tol_rad: float = Field(default=0.5 * 3.141592653589793 / 180.0, gt=0, le=0.2)
    distance_tol_m: float = Field(default=0.010, gt=0, le=0.2)
    max_iterations: int = Field(default=8, ge=1, le=50)
    max_count: int | None = Field(default=None, ge=1, le=1000)
    order_method: Literal["plane", "pixel"] = "plane"


JobSpec = Annotated[DockSpec | TieSpec | CageJobSpec | ZoneJobSpec, Field(discriminator="kind")]
_SPEC_ADAPTER: TypeAdapter[DockSpec | TieSpec | CageJobSpec | ZoneJobSpec] = TypeAdapter(JobSpec)


def parse_job_spec(data: Any) -> DockSpec | TieSpec | CageJobSpec | ZoneJobSpec:
    """Validate a job spec (a dict or JSON text), strictly; a bad one raises `JobError`
    naming the field and what was wrong."""
    try:
        if isinstance(data, (str, bytes, bytearray)):
            return _SPEC_ADAPTER.validate_json(data)
        return _SPEC_ADAPTER.validate_python(data)
    except ValidationError as err:
        raise JobError("invalid job spec: " + describe_errors(err, tagged=True)) from None


def parse_estop_request(data: Any) -> EstopRequest:
    """Validate an e-stop request (a dict), strictly; a bad one raises `InputError`
    (`bad_payload`) naming the field."""
    try:
        return EstopRequest.model_validate(data)
    except ValidationError as err:
        raise BadRequest(
            'e-stop request (expected {"engage": true|false, "epoch": int|null}): '
            + describe_errors(err)
        ) from None


class BadRequest(InputError):
    """A request payload that is not what its schema says."""

    code = "bad_payload"


#: pydantic error type -> what was expected, in JSON's words.
_EXPECTED = {
    "bool_type": "expected a JSON boolean",
    "bool_parsing": "expected a JSON boolean",
    "int_type": "expected a JSON integer",
    "int_parsing": "expected a JSON integer",
    "int_from_float": "expected a JSON integer",
    "float_type": "expected a JSON number",
    "float_parsing": "expected a JSON number",
    "string_type": "expected a JSON string",
    "model_type": "expected a JSON object",
    "model_attributes_type": "expected a JSON object",
    "dict_type": "expected a JSON object",
    "list_type": "expected a JSON array",
    "extra_forbidden": "unknown field",
    "missing": "required field missing",
    "union_tag_not_found": "required field missing (one of 'dock', 'tie', 'cage', 'zone')",
}


def _shown(value: Any) -> str:
    try:
        text = json.dumps(value, allow_nan=True)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def describe_errors(err: ValidationError, *, tagged: bool = False, limit: int = 5) -> str:
    """pydantic's errors as `loc: what was expected, got <the value as JSON>`, joined by
    `; ` (at most `limit`). `tagged`: the first location element is the union's tag (the
    spec's `kind`), left out."""
    parts = []
    errors = err.errors(include_url=False)
    for e in errors[:limit]:
        loc = list(e["loc"])
        if tagged and loc and e["type"] not in ("union_tag_invalid", "union_tag_not_found"):
            loc = loc[1:]
        where = ".".join(str(p) for p in loc) or "<root>"
        kind = e["type"]
        if kind == "literal_error":
            what = f"expected {e.get('ctx', {}).get('expected', 'one of the listed values')}"
        elif kind == "union_tag_invalid":
            where = "kind"
            what = (
                f"expected one of {e.get('ctx', {}).get('expected_tags', 'dock, tie, cage, zone')}"
            )
        elif kind == "union_tag_not_found":
            where = "kind"
            what = _EXPECTED[kind]
        else:
            what = _EXPECTED.get(kind) or e["msg"][:1].lower() + e["msg"][1:]
        if kind in ("missing", "union_tag_not_found"):
            parts.append(f"{where}: {what}")
        elif kind == "union_tag_invalid":
            parts.append(f"{where}: {what}, got {_shown(e.get('ctx', {}).get('tag'))}")
        else:
            parts.append(f"{where}: {what}, got {_shown(e.get('input'))}")
    if len(errors) > limit:
        parts.append(f"... and {len(errors) - limit} more")
    return "; ".join(parts)


# ------------------------------------------------------------------------------------------
# Jobs


class JobState(StrEnum):
    QUEUED = "queued"
    DOCKING = "docking"
    PERCEIVING = "perceiving"
    PLANNING = "planning"
    TYING = "tying"
    MOVING = "moving"
    DONE = "done"
    FAILED = "failed"
    CANCELLED = "cancelled"


TERMINAL_STATES = frozenset({JobState.DONE, JobState.FAILED, JobState.CANCELLED})


class Progress(_Msg):
    done: int = 0
    total: int = 0


class IntersectionResult(_Msg):
    """One intersection of a zone: where it was, how the tie went and how long it took."""

    zone: int
    order: int
    base_T_tcp: Matrix4 | None = None
    position_base_m: list[float]
    tie: Literal[
        "ok", "jam", "no_wire", "timeout", "fault", "aborted", "skipped", "unknown", "pending"
    ]
    message: str = ""
    timings_s: dict[str, float] = Field(default_factory=dict)


class DockingResult(_Msg):
    zone: int
    ok: bool
    iterations: int
    heading_err_rad: float | None = None
    distance_err_m: float | None = None
    lateral_offset_m: float | None = None
    reason: str | None = None


class JobResults(_Msg):
    docking: list[DockingResult] = Field(default_factory=list)
    intersections: list[IntersectionResult] = Field(default_factory=list)
    zones_done: int = 0
    #: Crossings a cage zone saw at its seam that the zone before had tied already
    #: (matched through odometry), left out so nothing is tied twice.
    tied_in_other_zone: int = 0
    #: A zone job: its start and end on the cell's clock (the sim clock in simulation, s),
    #: what a site measures the cell's speed by.
    clock_span_s: list[float] = Field(default_factory=list)


class JobRecord(_Msg):
    job_id: str
    kind: Literal["dock", "tie", "cage", "zone"]
    spec: dict[str, Any]
    state: JobState
    reason: str | None = None
    progress: Progress = Field(default_factory=Progress)
    results: JobResults = Field(default_factory=JobResults)
    zone: int = 0
    created_s: float
    updated_s: float


class JobList(_Msg):
    jobs: list[JobRecord]


class JobEvent(_Msg):
    """Published on `events/jobs/<job_id>`: a state change or one intersection's result."""

    job_id: str
    seq: int
    type: Literal["state", "intersection", "docking"]
    state: JobState
    reason: str | None = None
    progress: Progress
    intersection: IntersectionResult | None = None
    docking: DockingResult | None = None
    stamp_s: float


# ------------------------------------------------------------------------------------------
# Cell state, e-stop, errors


class CellMode(StrEnum):
    IDLE = "idle"
    BUSY = "busy"
    ESTOP = "estop"
    FAULT = "fault"


class BasePose(_Msg):
    x_m: float
    y_m: float
    yaw_rad: float


class CellState(_Msg):
    cell_id: str
    mode: CellMode
    estop: bool
    #: Counts e-stop engagements; a release may name the one it means (`EstopRequest.epoch`).
    estop_epoch: int = 0
    job_id: str | None = None
    job_state: JobState | None = None
    queued: int = 0
    joint_positions_rad: list[float] = Field(default_factory=list)
    #: Measured joint velocities: whether the arm is really at rest after a stop.
    joint_velocities_rad_s: list[float] = Field(default_factory=list)
    base_pose: BasePose | None = None
    faults: list[str] = Field(default_factory=list)
    stamp_s: float


class EstopRequest(_Request):
    engage: bool
    #: For a release: the `estop_epoch` of the cell state the operator acted on. The release
    #: is refused when the e-stop was engaged again since (engage always wins).
    epoch: int | None = None


class ErrorBody(_Msg):
    code: str
    message: str


class ErrorReply(_Msg):
    error: ErrorBody

    @staticmethod
    def of(code: str, message: str) -> ErrorReply:
        return ErrorReply(error=ErrorBody(code=code, message=message))


EXPORTED: dict[str, type[BaseModel] | TypeAdapter[Any]] = {
    "job_spec": _SPEC_ADAPTER,
    "dock_spec": DockSpec,
    "tie_spec": TieSpec,
    "cage_spec": CageJobSpec,
    "zone_spec": ZoneJobSpec,
    "job_record": JobRecord,
    "job_list": JobList,
    "job_event": JobEvent,
    "cell_state": CellState,
    "estop_request": EstopRequest,
    "error_reply": ErrorReply,
}


def _json_schema(model: type[BaseModel] | TypeAdapter[Any]) -> dict[str, Any]:
    if isinstance(model, TypeAdapter):
        schema = dict(model.json_schema())
        schema.update(
            title="JobSpec",
            description="A job spec: one of DockSpec, TieSpec, CageJobSpec, ZoneJobSpec, "
            "chosen by `kind`.",
        )
        return schema
    return model.model_json_schema()


def schema_texts() -> dict[str, str]:
    """File name -> JSON Schema text of every exported message."""
    return {
        f"{name}.schema.json": json.dumps(_json_schema(model), indent=2, sort_keys=True) + "\n"
        for name, model in EXPORTED.items()
    }


def export_schemas(out_dir: Path) -> list[Path]:
    return write_texts(schema_texts(), out_dir)


def write_texts(texts: dict[str, str], out_dir: Path) -> list[Path]:
    """Write each file name -> text of `texts` into `out_dir` (made if missing)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in texts.items():
        p = out_dir / name
        p.write_text(text, encoding="utf-8")
        written.append(p)
    return written


if __name__ == "__main__":  # python -m cell.schemas  -> regenerates docs/schemas/
    for p in export_schemas(Path(__file__).resolve().parent.parent / "docs" / "schemas"):
        print(p)
