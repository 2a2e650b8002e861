"""The cell's one typed configuration, loaded from TOML.

No file means the fully simulated cell (every driver `sim`, loopback-only zenoh). Every
key is documented in `deploy/cell.example.toml`. A bad file raises `ConfigError` naming
the key, the value and what was expected.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field, ValidationError, field_validator, model_validator

from cell.sim_site import (
    SiteDescription,
    front_layer_near_x_m,
    read_site_toml,
    site_start_pose,
)
from cell.toml_files import StrictModel as _Strict
from cell.toml_files import format_validation_error, read_toml
from perception.camera_presets import CAMERA_PRESETS
from perception.frames import CameraIntrinsics
from rebar_common.errors import ConfigError

Matrix4 = list[list[float]]


def _identity() -> Matrix4:
    return np.eye(4).tolist()


def _check_rigid(name: str, value: Matrix4) -> Matrix4:
    m = np.asarray(value, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 matrix, got shape {m.shape}")
    if not np.isfinite(m).all():
        raise ValueError(f"{name} holds NaN or infinite values")
    r = m[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or not np.isclose(
        np.linalg.det(r), 1.0, atol=1e-6
    ):
        raise ValueError(f"{name} rotation part is not a proper rotation (R R^T = I, det R = 1)")
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{name} last row must be [0, 0, 0, 1]")
    return value


class IntrinsicsConfig(_Strict):
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float = Field(ge=0)
    cy: float = Field(ge=0)
    width: int = Field(gt=0)
    height: int = Field(gt=0)


class CameraConfig(_Strict):
    """The perception camera: which intrinsics, where it is mounted, and its extrinsic."""

    preset: str = "d435"
    intrinsics: IntrinsicsConfig | None = None
    mount: Literal["base", "tool"] = "tool"
    # Pose of the camera in its mount frame: the flange for `tool`, the base for `base`.
    mount_T_cam: Matrix4 = Field(
        default_factory=lambda: [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, -0.08],
            [0.0, 0.0, 1.0, 0.05],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )

    @field_validator("preset")
    @classmethod
    def _known_preset(cls, v: str) -> str:
        if v not in CAMERA_PRESETS:
            raise ValueError(
                f"unknown camera preset {v!r}, expected one of {sorted(CAMERA_PRESETS)}"
            )
        return v

    @field_validator("mount_T_cam")
    @classmethod
    def _rigid(cls, v: Matrix4) -> Matrix4:
        return _check_rigid("mount_T_cam", v)

    def camera_intrinsics(self) -> CameraIntrinsics:
        if self.intrinsics is not None:
            return CameraIntrinsics(**self.intrinsics.model_dump())
        return CAMERA_PRESETS[self.preset]


class FootprintConfig(_Strict):
    """The mobile base's chassis as a box around its turning centre (base frame)."""

    front_m: float = Field(default=0.45, ge=0, le=5.0)
    rear_m: float = Field(default=0.45, ge=0, le=5.0)
    half_width_m: float = Field(default=0.32, ge=0, le=5.0)
    height_m: float = Field(default=0.40, ge=0, le=5.0)


class RobotConfig(_Strict):
    """The arm model: a built-in UR model name or a URDF path, and the tool centre point."""

    model: Literal["ur10e", "ur5e", "ur12e", "ur7e"] = "ur10e"
    urdf: Path | None = None
    tcp_offset_m: float = Field(default=0.25, gt=0, le=1.0, description="TCP along flange z")
    base_T_arm: Matrix4 = Field(default_factory=_identity)
    tool_radius_m: float = Field(
        default=0.06,
        ge=0,
        le=0.5,
        description="radius of the tying tool's body from the flange to the TCP",
    )
    footprint: FootprintConfig = Field(default_factory=lambda: FootprintConfig())
    base_clearance_m: float = Field(
        default=0.05,
        ge=0,
        le=1.0,
        description="least clearance of any robot part to the cage while the base moves",
    )
    arm_clearance_m: float = Field(
        default=0.02,
        ge=0,
        le=0.5,
        description="least clearance of the arm to the bars' front in its plans (the tool "
        "alone reaches into the layer to tie)",
    )

    @field_validator("base_T_arm")
    @classmethod
    def _rigid(cls, v: Matrix4) -> Matrix4:
        return _check_rigid("base_T_arm", v)


class SurveyConfig(_Strict):
    """Where the arm perceives from (the survey pose), in the base frame when docked.

    Without `q_rad` the pose is solved by IK: the TCP level at `height_m` above the base
    frame's origin, `tcp_distance_m` in front of the cage's front layer (so at x =
    `docking.standoff_m - tcp_distance_m`), the tool pointing +x and the camera upright."""

    tcp_distance_m: float = Field(
        default=0.40, gt=0.0, le=3.0, description="TCP to the front layer when docked (m)"
    )
    height_m: float = Field(
        default=0.72, ge=-1.0, le=3.0, description="TCP height above the base frame (m)"
    )
    q_rad: list[float] | None = Field(
        default=None, description="explicit survey joints (rad); overrides the IK target"
    )

    @field_validator("q_rad")
    @classmethod
    def _six_finite(cls, v: list[float] | None) -> list[float] | None:
        if v is not None and (len(v) != 6 or not all(math.isfinite(x) for x in v)):
            raise ValueError(f"expected 6 finite joint angles in rad, got {v!r}")
        return v


class DockingConfig(_Strict):
    """The docking target of `dock` and `cage` jobs whose spec has no `standoff_m`."""

    standoff_m: float = Field(
        default=1.00,
        gt=0.2,
        le=3.0,
        description="base origin to the cage's front layer when docked (m)",
    )


class DriverSpec(_Strict):
    """Which driver runs a device role (`sim` or a real one) and its parameters."""

    type: str = "sim"
    params: dict[str, Any] = Field(default_factory=dict)


class DriversConfig(_Strict):
    arm: DriverSpec = Field(default_factory=DriverSpec)
    base: DriverSpec = Field(default_factory=DriverSpec)
    tool: DriverSpec = Field(default_factory=DriverSpec)
    camera: DriverSpec = Field(default_factory=DriverSpec)


class ZenohConfig(_Strict):
    """The cell's zenoh session. `listen`, `connect` and `multicast_scouting` always apply,
    also over a `config_file` (which brings TLS, access control and the rest)."""

    mode: Literal["peer", "client", "router"] = "peer"
    listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:0"])
    connect: list[str] = Field(default_factory=list)
    multicast_scouting: bool = False
    config_file: Path | None = None
    max_payload_bytes: int = Field(default=1_000_000, gt=0)

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        for ep in v:
            proto, sep, addr = ep.partition("/")
            if (
                not sep
                or proto not in {"tcp", "udp", "tls", "quic", "unixsock-stream", "ws"}
                or not addr
            ):
                raise ValueError(f"zenoh endpoint {ep!r} is not like 'tcp/127.0.0.1:7447'")
        return v


class PerceptionConfig(_Strict):
    layer_method: Literal["histogram", "semantic"] = "semantic"
    # "default": whichever the shipped model card's bench measurement chose (docs/detector.md).
    detector: Literal["default", "grid", "onnx"] = "default"
    model_path: Path | None = None
    order_method: Literal["plane", "pixel"] = "plane"
    row_threshold_px: float = Field(default=50.0, gt=0)
    mask_block_px: int = Field(default=21, gt=1)
    mask_c: float = 5.0

    @field_validator("mask_block_px")
    @classmethod
    def _odd(cls, v: int) -> int:
        if v % 2 == 0:
            raise ValueError(f"mask_block_px must be odd (OpenCV adaptive threshold), got {v}")
        return v


class SimConfig(_Strict):
    """The simulated world used by `sim` drivers."""

    seed: int = 0
    preset: str = "viewpoint"
    time_scale: float = Field(
        default=0.0, ge=0, description="0 = as fast as possible, 1 = real time"
    )
    #: The simulated base's true start pose in the world (x_m, y_m, yaw_rad); None: in
    #: front of the cage's middle (`cell.assembly.START_OFFSET`). A site bench places each
    #: cell in front of its first zone (the sim world is the site frame there).
    start_pose: tuple[float, float, float] | None = None
    #: The simulated cage's width (m); None: `cell.assembly.SIM_CAGE_WIDTH_M` (a site's
    #: own width when there is a site).
    cage_width_m: float | None = Field(default=None, gt=0.3, le=100.0)
    #: The simulated site (`cell.sim_site`, deploy/sites/README.md): the cage, its
    #: surroundings, the robot's start and the camera model; None: the built-in cage.
    site: SiteDescription | None = None
    #: A site description in its own TOML file, read into `site` (relative paths from the
    #: working directory, or from the config file's directory when loaded from one).
    site_file: Path | None = None

    @model_validator(mode="before")
    @classmethod
    def _read_site_file(cls, data: Any) -> Any:
        # A config dumped and validated again (command-line overrides) carries the site
        # read from the file already: only a site not yet read is read.
        if not isinstance(data, dict) or data.get("site_file") is None or data.get("site"):
            return data
        return {**data, "site": read_site_toml(data["site_file"])}


class SiteCellConfig(_Strict):
    """The cell as one robot of a site (`cell.site`, docs/site.md): which site's
    coordinator may lease it zones, where it starts in the site frame and how far along the
    cage it can drive. Without `site_id` the cell takes no zone leases."""

    site_id: str | None = Field(default=None, pattern=r"^[A-Za-z0-9_\-]+$")
    #: The base's start pose in the site frame: x_m, y_m (along the cage), yaw_rad.
    site_T_base_start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: The span along the cage (site frame y, m) the base can drive to: [low, high].
    reach_y_m: tuple[float, float] = (-1e3, 1e3)
    #: How long a lease must still run, at least, for the cell to start a tie (s, wall): a
    #: tie started is finished before the lease can have run out.
    lease_guard_s: float = Field(default=3.0, ge=0.0, le=600.0)
    #: How long the cell waits for the site's ledger to acknowledge a tie record (s).
    ledger_timeout_s: float = Field(default=1.0, gt=0.0, le=60.0)

    @model_validator(mode="after")
    def _reach_ordered(self) -> SiteCellConfig:
        lo, hi = self.reach_y_m
        if not lo <= hi:
            raise ValueError(f"site.reach_y_m [{lo}, {hi}]: low above high")
        return self


class JobsConfig(_Strict):
    """Bounds on what the job runner holds."""

    max_queued: int = Field(
        default=32, ge=1, le=10_000, description="queued jobs (not the running one) at most"
    )
    keep_finished: int = Field(
        default=200,
        ge=1,
        le=100_000,
        description="finished jobs kept (in memory and in the journal); older ones are dropped",
    )


class LiveConfig(_Strict):
    """The live Foxglove view of `serve` (foxglove-sdk WebSocket server, docs/service.md)."""

    enabled: bool = False
    #: Loopback unless configured: the view carries camera frames and the cell's state.
    host: str = "127.0.0.1"
    #: 0 picks a free port (tests).
    port: int = Field(default=8765, ge=0, le=65535)


class CellConfig(_Strict):
    cell_id: str = Field(default="sim", pattern=r"^[A-Za-z0-9_\-]+$")
    camera: CameraConfig = Field(default_factory=CameraConfig)
    robot: RobotConfig = Field(default_factory=RobotConfig)
    drivers: DriversConfig = Field(default_factory=DriversConfig)
    zenoh: ZenohConfig = Field(default_factory=ZenohConfig)
    perception: PerceptionConfig = Field(default_factory=PerceptionConfig)
    docking: DockingConfig = Field(default_factory=DockingConfig)
    survey: SurveyConfig = Field(default_factory=SurveyConfig)
    sim: SimConfig = Field(default_factory=SimConfig)
    jobs: JobsConfig = Field(default_factory=JobsConfig)
    live: LiveConfig = Field(default_factory=LiveConfig)
    site: SiteCellConfig = Field(default_factory=SiteCellConfig)
    journal_path: Path = Path("runs/journal.sqlite")

    @model_validator(mode="after")
    def _intrinsics_consistent(self) -> CellConfig:
        if self.camera.intrinsics is not None:
            i = self.camera.intrinsics
            if i.cx > i.width or i.cy > i.height:
                raise ValueError("camera.intrinsics principal point lies outside the image")
        return self

    @model_validator(mode="after")
    def _site_outside_robot(self) -> CellConfig:
        site = self.sim.site
        if site is None:
            return self
        x_m = site_start_pose(site, self.docking.standoff_m, self.survey.height_m)[0]
        front_x = x_m + self.robot.footprint.front_m
        near_x = front_layer_near_x_m(site)
        if front_x >= near_x:
            key = "sim.site.robot.x_m" if site.robot.x_m is not None else "docking.standoff_m"
            raise ValueError(
                f"{key}: the robot starting at x = {x_m:.3f} m, its front "
                f"({self.robot.footprint.front_m} m ahead of it, x = {front_x:.3f} m) reaches "
                f"the cage, whose front layer comes to x = {near_x:.3f} m (a cage inside the "
                "robot)"
            )
        return self

    @property
    def is_fully_simulated(self) -> bool:
        d = self.drivers
        return all(spec.type == "sim" for spec in (d.arm, d.base, d.tool, d.camera))


def config_from_dict(data: dict[str, Any], source: str = "<dict>") -> CellConfig:
    try:
        return CellConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(
            format_validation_error(f"invalid config {source}", err, "deploy/cell.example.toml")
        ) from None


def load_config(path: str | Path | None = None) -> CellConfig:
    """Load the cell config from a TOML file; None gives the fully simulated cell."""
    if path is None:
        return CellConfig()
    p = Path(path)
    data = read_toml(p, "config file")
    sim = data.get("sim")
    if isinstance(sim, dict) and sim.get("site_file") is not None and sim.get("site") is not None:
        raise ConfigError(
            f"invalid config {str(p)!r}: sim.site_file and [sim.site]: give the site one way"
        )
    if isinstance(sim, dict) and isinstance(sim.get("site_file"), str):
        site_file = Path(sim["site_file"])
        if not site_file.is_absolute():
            # Beside the config, as a deployment keeps them.
            data["sim"] = {**sim, "site_file": str(p.parent / site_file)}
    return config_from_dict(data, source=repr(str(p)))
