"""Every message of the cell's zenoh API as a pydantic model (DESIGN §5).

Job specs (`DockSpec`, `TieSpec`, `CageJobSpec`, discriminated by `kind`; every field but
`kind` has a default; `parse_job_spec` validates one), job records (`JobRecord`, `JobList`),
job events (`JobEvent`), the cell state (`CellState`), the e-stop request (`EstopRequest`)
and the error payload (`ErrorReply`). `TERMINAL_STATES` are the job states a job never
leaves.

`EXPORTED` names the JSON Schema files: `docs/schemas/<name>.schema.json` (`job_spec` is
the union of the three specs, through `JobSpecDoc`). `python -m cell.schemas` regenerates
them with `export_schemas`; `tests/cell/test_cell_schemas.py` checks that the committed
files match these models.
"""

from __future__ import annotations

import json
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from rebar_common.errors import JobError

Matrix4 = list[list[float]]


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid")


# ------------------------------------------------------------------------------------------
# Job specs


class DockSpec(_Msg):
    """Servo the base to `standoff_m` in front of the cage's front layer, facing it."""

    kind: Literal["dock"]
    standoff_m: float | None = Field(
        default=None, gt=0.2, le=3.0, description="base origin to the layer; null = cell default"
    )
    heading_tol_rad: float = Field(default=0.5 * 3.141592653589793 / 180.0, gt=0, le=0.2)
    distance_tol_m: float = Field(default=0.010, gt=0, le=0.2)
    max_iterations: int = Field(default=8, ge=1, le=50)


class TieSpec(_Msg):
    """Tie the intersections of the zone in front of the robot."""

    kind: Literal["tie"]
    max_count: int | None = Field(default=None, ge=1, le=1000, description="tie at most this many")
    order_method: Literal["plane", "pixel"] = "plane"


class CageJobSpec(_Msg):
    """Dock + tie for `zones` work zones, moving the base along the cage between them."""

    kind: Literal["cage"]
    zones: int = Field(default=1, ge=1, le=50)
    zone_width_m: float = Field(default=0.45, gt=0.05, le=3.0)
    direction: Literal["left", "right"] = "right"
    standoff_m: float | None = Field(default=None, gt=0.2, le=3.0)
    heading_tol_rad: float = Field(default=0.5 * 3.141592653589793 / 180.0, gt=0, le=0.2)
    distance_tol_m: float = Field(default=0.010, gt=0, le=0.2)
    max_iterations: int = Field(default=8, ge=1, le=50)
    max_count: int | None = Field(default=None, ge=1, le=1000, description="per zone")
    order_method: Literal["plane", "pixel"] = "plane"


JobSpec = Annotated[DockSpec | TieSpec | CageJobSpec, Field(discriminator="kind")]
_SPEC_ADAPTER: TypeAdapter[DockSpec | TieSpec | CageJobSpec] = TypeAdapter(JobSpec)


class JobSpecDoc(BaseModel):
    """Wrapper used only to export the job spec union as one schema."""

    spec: JobSpec


def parse_job_spec(data: Any) -> DockSpec | TieSpec | CageJobSpec:
    """Validate a job spec (a dict or JSON text); a bad one raises `JobError` naming the
    field and what was wrong."""
    try:
        if isinstance(data, (str, bytes, bytearray)):
            return _SPEC_ADAPTER.validate_json(data)
        return _SPEC_ADAPTER.validate_python(data)
    except ValidationError as err:
        raise JobError(format_validation_error(err)) from None


def format_validation_error(err: ValidationError) -> str:
    parts = []
    for e in err.errors()[:5]:
        loc = ".".join(str(p) for p in e["loc"]) or "<root>"
        shown = repr(e.get("input"))
        if len(shown) > 60:
            shown = shown[:57] + "..."
        parts.append(f"{loc}: {e['msg']} (got {shown})")
    return "invalid job spec: " + "; ".join(parts)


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


class JobRecord(_Msg):
    job_id: str
    kind: Literal["dock", "tie", "cage"]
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


class EstopRequest(_Msg):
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


EXPORTED: dict[str, type[BaseModel]] = {
    "job_spec": JobSpecDoc,
    "dock_spec": DockSpec,
    "tie_spec": TieSpec,
    "cage_spec": CageJobSpec,
    "job_record": JobRecord,
    "job_list": JobList,
    "job_event": JobEvent,
    "cell_state": CellState,
    "estop_request": EstopRequest,
    "error_reply": ErrorReply,
}


def schema_texts() -> dict[str, str]:
    """File name -> JSON Schema text of every exported message."""
    return {
        f"{name}.schema.json": json.dumps(model.model_json_schema(), indent=2, sort_keys=True)
        + "\n"
        for name, model in EXPORTED.items()
    }


def export_schemas(out_dir: Path) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in schema_texts().items():
        p = out_dir / name
        p.write_text(text, encoding="utf-8")
        written.append(p)
    return written


if __name__ == "__main__":  # python -m cell.schemas  -> regenerates docs/schemas/
    for p in export_schemas(Path(__file__).resolve().parent.parent / "docs" / "schemas"):
        print(p)
