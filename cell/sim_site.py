"""The site description: the simulated world a dry run works in (docs: deploy/sites/README.md).

A site description says what the simulated cell meets on a site: the cage (kind, size,
orientation, layers, spacings, diameters, ribs, imperfections), its surroundings (wall,
clutter, a board in view, lighting), where the robot starts, the camera model, and the
job a dry run submits with what it is expected to end in. It is a `[sim.site]` table of
the cell config, or its own TOML file (`[sim] site_file = "..."`, `rebar-cell demo --site
FILE`, the shipped matrix under `deploy/sites/`).

It is not the fleet's `[site]` table (`cell.config.SiteCellConfig`: which coordinator
leases the cell zones): that one says which site the cell works for, this one what the
simulated world looks like.

Without a site description the simulated cell is the built-in one (`cell.assembly`): a
vertical two-layer cage 3.0 x 1.2 m, 10/8 mm bars at 150 mm, 1.5 m ahead, a wall behind.

The world frame (the simulated cell's): z up, the robot's start facing +x, the cage's
front layer centred on y = 0, `cage.distance_m` ahead (a slab: its centre).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationError, field_validator, model_validator

from cell.toml_files import StrictModel as _Strict
from cell.toml_files import format_validation_error, read_toml
from rebar_common.errors import ConfigError

#: Where the shipped sites live (one TOML file per site, named after it).
SHIPPED_SITES_DIR = Path(__file__).resolve().parent.parent / "deploy" / "sites"

#: Camera models of a site: the intrinsics preset, the depth-noise model and the colour
#: the frames carry (depth-only cameras give a grey amplitude image).
CameraModel = Literal["d435", "kinect_nfov", "tof_512x424", "tof_640x576"]
TOF_MODELS = ("tof_512x424", "tof_640x576")


class LayerSite(_Strict):
    """One bar layer. Spacings are centre to centre; a list repeats cyclically (a mixed
    grid such as [0.1, 0.2])."""

    d_horizontal_m: float = Field(default=0.010, ge=0.004, le=0.05)
    d_vertical_m: float = Field(default=0.008, ge=0.004, le=0.05)
    spacing_horizontal_m: list[float] = Field(default_factory=lambda: [0.15], min_length=1)
    spacing_vertical_m: list[float] = Field(default_factory=lambda: [0.15], min_length=1)
    #: Which bar set lies on top (toward the robot).
    front_bars: Literal["horizontal", "vertical"] = "horizontal"

    @field_validator("spacing_horizontal_m", "spacing_vertical_m")
    @classmethod
    def _spacings(cls, v: list[float]) -> list[float]:
        for s in v:
            if not (math.isfinite(s) and 0.04 <= s <= 1.0):
                raise ValueError(f"spacing {s!r} m: expected 0.04 to 1.0 m between bar centres")
        return v

    @model_validator(mode="after")
    def _bars_apart(self) -> LayerSite:
        d = max(self.d_horizontal_m, self.d_vertical_m)
        s = min(*self.spacing_horizontal_m, *self.spacing_vertical_m)
        if s < 3.0 * d:
            raise ValueError(
                f"a spacing of {s} m with {d * 1e3:.0f} mm bars leaves under two bar "
                "diameters between them: no tying tool fits"
            )
        return self


class RibsSite(_Strict):
    """Ribbed (deformed) bars; `height_frac` 0 is a plain bar."""

    height_frac: float = Field(default=0.0, ge=0.0, le=0.15, description="rib height / d")
    pitch_frac: float = Field(default=0.65, gt=0.2, le=2.0, description="rib spacing / d")
    #: 0: transverse ring ribs; 1 or 2: helical ribs with that many starts.
    starts: int = Field(default=0, ge=0, le=2)


class ImperfectionsSite(_Strict):
    """How far the built cage is off its drawing."""

    jitter_m: float = Field(default=0.005, ge=0.0, le=0.05, description="bar placement")
    bow_m: float = Field(default=0.005, ge=0.0, le=0.1, description="bar bow at mid-span")
    tilt_deg: float = Field(default=0.3, ge=0.0, le=5.0, description="bar tilt in the layer")
    overhang_m: float = Field(default=0.05, ge=0.0, le=0.5, description="bar ends beyond")
    #: A step across the cage (two panels lapped at different depths): the part beyond
    #: `step_x_m` (image right) lies `step_m` farther back. 0: none.
    step_m: float = Field(default=0.0, ge=-0.5, le=0.5)
    step_x_m: float = Field(default=0.0, ge=-50.0, le=50.0)


class CageSite(_Strict):
    kind: Literal["grid", "single_mesh", "cylinder"] = "grid"
    width_m: float = Field(default=3.0, gt=0.3, le=100.0, description="along the cage")
    height_m: float = Field(default=1.2, gt=0.3, le=10.0, description="up the layer")
    orientation: Literal["vertical", "inclined", "horizontal"] = "vertical"
    #: An inclined cage's top leans away from the robot by this angle from vertical.
    inclination_deg: float = Field(default=0.0, ge=0.0, lt=90.0)
    #: The front layer's distance ahead of the world origin (x, m); a slab: its centre.
    distance_m: float = Field(default=1.5, gt=0.3, le=20.0)
    centre_height_m: float = Field(default=0.70, ge=0.0, le=5.0)
    #: Front to back layer, between their mid-planes (grid cages only).
    layer_gap_m: float = Field(default=0.2, ge=0.03, le=1.5)
    #: A column cage's radius to its front layer's mid-surface (kind "cylinder").
    cylinder_radius_m: float | None = Field(default=None, ge=0.15, le=5.0)
    front: LayerSite = Field(default_factory=LayerSite)
    #: None: the front layer's bars.
    back: LayerSite | None = None
    ribs: RibsSite = Field(default_factory=RibsSite)
    imperfections: ImperfectionsSite = Field(default_factory=ImperfectionsSite)

    @model_validator(mode="after")
    def _consistent(self) -> CageSite:
        if self.orientation == "inclined" and self.inclination_deg <= 0.0:
            raise ValueError("inclination_deg: an inclined cage needs an angle above 0")
        if self.orientation != "inclined" and self.inclination_deg != 0.0:
            raise ValueError(
                f"inclination_deg = {self.inclination_deg}: only an inclined cage has one "
                f"(orientation is {self.orientation!r})"
            )
        if self.kind == "cylinder":
            if self.cylinder_radius_m is None:
                raise ValueError("cylinder_radius_m: a cylinder cage needs its radius")
            if self.orientation != "vertical":
                raise ValueError(
                    f"orientation = {self.orientation!r}: a column cage stands vertical"
                )
        elif self.cylinder_radius_m is not None:
            raise ValueError(
                f"cylinder_radius_m: only a cylinder cage has one (kind {self.kind!r})"
            )
        if self.kind != "grid" and self.back is not None:
            raise ValueError(f"back: a {self.kind} cage has one layer only")
        return self


class BoardSite(_Strict):
    """A formwork board parallel to the cage, in front of it, over one side of the view."""

    coverage: float = Field(default=0.3, gt=0.0, lt=1.0, description="of the image width")
    gap_m: float = Field(default=0.25, ge=0.05, le=1.0, description="in front of the layer")
    side: Literal["left", "right"] = "left"


class LightingSite(_Strict):
    key_dir: tuple[float, float, float] = (-0.4, 0.3, 0.85)
    key_intensity: float = Field(default=0.8, ge=0.0, le=2.0)
    fill_intensity: float = Field(default=0.35, ge=0.0, le=2.0)
    ambient: float = Field(default=0.25, ge=0.0, le=1.0)
    rgb_noise_sigma: float = Field(default=2.0, ge=0.0, le=20.0, description="8-bit levels")

    @field_validator("key_dir")
    @classmethod
    def _direction(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(math.isfinite(x) for x in v) or math.hypot(*v) < 1e-6:
            raise ValueError(f"key_dir {list(v)}: expected a nonzero direction")
        return v


class SurroundingsSite(_Strict):
    wall: bool = True
    #: The back layer (a single mesh: the layer; a column: its far side) to the wall (m).
    wall_gap_m: float = Field(default=0.8, ge=0.05, le=20.0)
    #: Boxes on the ground between the robot and the cage.
    clutter: int = Field(default=0, ge=0, le=20)
    board: BoardSite | None = None
    lighting: LightingSite = Field(default_factory=LightingSite)


class RobotStartSite(_Strict):
    """The robot's true start pose in the world; unset values: the docking pose in front
    of the cage's middle, offset by `cell.assembly.START_OFFSET` (docking has work)."""

    x_m: float | None = Field(default=None, ge=-20.0, le=20.0)
    y_m: float | None = Field(default=None, ge=-50.0, le=50.0)
    yaw_deg: float | None = Field(default=None, ge=-45.0, le=45.0)


class CameraSite(_Strict):
    """The simulated camera: None keeps the cell config's camera (`[camera]`) and the
    stereo depth model; a model sets the intrinsics, the depth noise and the colour."""

    model: CameraModel | None = None


class JobSite(_Strict):
    """The cage job a dry run of the site submits."""

    zones: int = Field(default=2, ge=1, le=20)
    direction: Literal["left", "right"] = "right"
    #: The docking stand-off of the job (level, at the survey height); None: the cell's.
    standoff_m: float | None = Field(default=None, gt=0.2, le=3.0)
    #: Crossings in view the planner cannot tie from the stand: "fail" the job (the
    #: default) or "skip" them, reported (`cell.schemas.CageJobSpec.unreachable`).
    unreachable: Literal["fail", "skip"] = "fail"

    def spec(self) -> dict[str, Any]:
        """The cage job's spec (`cell.schemas.CageJobSpec`)."""
        out: dict[str, Any] = {"kind": "cage", "zones": self.zones, "direction": self.direction}
        if self.standoff_m is not None:
            out["standoff_m"] = self.standoff_m
        if self.unreachable != "fail":
            out["unreachable"] = self.unreachable
        return out


class ExpectSite(_Strict):
    """What a dry run of the site is expected to end in (`bench jobs` checks it)."""

    state: Literal["done", "failed"] = "done"
    #: For "failed": a phrase the job's reason must hold.
    reason: str | None = Field(default=None, min_length=3)
    #: Why (for the docs and the bench's table).
    why: str = ""

    @model_validator(mode="after")
    def _reason_iff_failed(self) -> ExpectSite:
        if self.state == "failed" and self.reason is None:
            raise ValueError("reason: an expected failure names the phrase its reason holds")
        if self.state == "done" and self.reason is not None:
            raise ValueError("reason: only an expected failure has one")
        return self


class SiteDescription(_Strict):
    name: str = Field(default="custom", pattern=r"^[A-Za-z0-9_\-]+$")
    description: str = ""
    cage: CageSite = Field(default_factory=CageSite)
    surroundings: SurroundingsSite = Field(default_factory=SurroundingsSite)
    robot: RobotStartSite = Field(default_factory=RobotStartSite)
    camera: CameraSite = Field(default_factory=CameraSite)
    job: JobSite = Field(default_factory=JobSite)
    expect: ExpectSite = Field(default_factory=ExpectSite)


def site_from_dict(data: dict[str, Any], source: str = "<dict>") -> SiteDescription:
    try:
        return SiteDescription.model_validate(data)
    except ValidationError as err:
        raise ConfigError(
            format_validation_error(
                f"invalid site description {source}", err, "deploy/sites/README.md"
            )
        ) from None


def read_site_toml(path: str | Path) -> dict[str, Any]:
    """The raw table of a site file (ConfigError when missing or not TOML)."""
    return read_toml(path, "site file")


def load_site(path: str | Path) -> SiteDescription:
    """A site description from its own TOML file; errors name the file and the key."""
    return site_from_dict(read_site_toml(path), source=repr(str(path)))


def shipped_sites() -> dict[str, Path]:
    """The shipped matrix: site name -> file, in name order."""
    return {p.stem: p for p in sorted(SHIPPED_SITES_DIR.glob("*.toml"))}


def resolve_sites(selection: str) -> list[Path]:
    """`all`, or a comma-separated list of shipped site names or site files."""
    shipped = shipped_sites()
    if selection.strip() == "all":
        return list(shipped.values())
    out: list[Path] = []
    for item in (s.strip() for s in selection.split(",")):
        if not item:
            continue
        if item in shipped:
            out.append(shipped[item])
        elif item.endswith(".toml"):
            out.append(Path(item))
        else:
            raise ConfigError(
                f"--sites: unknown site {item!r}: expected 'all', a site file (.toml) or one "
                f"of {', '.join(shipped)}"
            )
    if not out:
        raise ConfigError(f"--sites {selection!r}: no site named")
    return out


def scene_spec(site: SiteDescription) -> Any:
    """The simulator's scene (`drivers.sim.scene.SceneSpec`) of a site."""
    from drivers.sim.cage import CageSpec, LayerSpec
    from drivers.sim.scene import BoardSpec, SceneSpec

    c = site.cage

    def layer(lay: LayerSite) -> LayerSpec:
        return LayerSpec(
            d_horizontal_m=lay.d_horizontal_m,
            d_vertical_m=lay.d_vertical_m,
            spacing_horizontal_m=tuple(lay.spacing_horizontal_m),
            spacing_vertical_m=tuple(lay.spacing_vertical_m),
            front_bars=lay.front_bars,
        )

    im = c.imperfections
    cage = CageSpec(
        width_m=c.width_m,
        height_m=c.height_m,
        layer_gap_m=c.layer_gap_m,
        front=layer(c.front),
        back=layer(c.back if c.back is not None else c.front),
        jitter_m=im.jitter_m,
        bow_m=im.bow_m,
        tilt_rad=math.radians(im.tilt_deg),
        overhang_m=im.overhang_m,
        single_layer=c.kind != "grid",
        rib_height_frac=c.ribs.height_frac,
        rib_pitch_frac=c.ribs.pitch_frac,
        rib_starts=c.ribs.starts,
        cylinder_radius_m=c.cylinder_radius_m,
        step_m=im.step_m,
        step_x_m=im.step_x_m,
    )
    sur = site.surroundings
    wall_gap = sur.wall_gap_m
    if c.cylinder_radius_m is not None:
        # Behind the column's far side, not its front.
        wall_gap += 2.0 * c.cylinder_radius_m
    board = None
    if sur.board is not None:
        board = BoardSpec(coverage=sur.board.coverage, gap_m=sur.board.gap_m, side=sur.board.side)
    return SceneSpec(
        cage=cage,
        orientation=c.orientation,
        inclination_rad=math.radians(c.inclination_deg),
        cage_center_height_m=c.centre_height_m,
        cage_distance_m=c.distance_m,
        wall_gap_m=wall_gap,
        wall=sur.wall,
        board=board,
        n_clutter=sur.clutter,
    )


def lighting(site: SiteDescription) -> Any:
    """The renderer's lighting (`drivers.sim.render.Lighting`) of a site."""
    from drivers.sim.render import Lighting

    li = site.surroundings.lighting
    return Lighting(
        key_dir_w=li.key_dir,
        key_intensity=li.key_intensity,
        fill_intensity=li.fill_intensity,
        ambient=li.ambient,
        rgb_noise_sigma=li.rgb_noise_sigma,
    )


def depth_noise_and_colour(site: SiteDescription) -> tuple[Any, str]:
    """The camera model's depth noise (`drivers.sim.noise`) and colour mode."""
    from drivers.sim.noise import TOF_NOISE, DepthNoise

    if site.camera.model in TOF_MODELS:
        return TOF_NOISE, "amplitude"
    return DepthNoise(), "rgb"


def front_layer_near_x_m(site: SiteDescription) -> float:
    """The least world x of the cage's front layer (its corners; a slab's near edge)."""
    c = site.cage
    h = c.height_m / 2.0
    if c.orientation == "horizontal":
        return c.distance_m - h
    if c.orientation == "inclined":
        # The top leans away: the bottom edge is the nearest.
        return c.distance_m - h * math.sin(math.radians(c.inclination_deg))
    return c.distance_m


#: Where the simulated robot starts by default: (dx toward the cage, dy, yaw) from the
#: docking pose in front of the cage's middle, so docking has work to do but the first
#: zone is within reach (`cell.assembly` re-exports it).
START_OFFSET = (-0.035, 0.02, math.radians(2.5))


def front_layer_x_at_m(site: SiteDescription, height_m: float) -> float:
    """The world x of the cage's front layer at `height_m` above the ground, straight
    ahead (an inclined layer lies farther the higher up; a slab: its centre's x)."""
    c = site.cage
    if c.orientation == "inclined":
        return c.distance_m + (height_m - c.centre_height_m) * math.tan(
            math.radians(c.inclination_deg)
        )
    return c.distance_m


def site_start_pose(
    site: SiteDescription, standoff_m: float, survey_height_m: float
) -> tuple[float, float, float]:
    """The robot's true start pose (x_m, y_m, yaw_rad): the site's, or where it sets
    none the docking pose (`standoff_m` level to the front layer at the survey height, as
    `cell.jobs.dock` docks) offset by START_OFFSET."""
    dx, dy, yaw = START_OFFSET
    r = site.robot
    x_dock = front_layer_x_at_m(site, survey_height_m) - standoff_m
    return (
        r.x_m if r.x_m is not None else x_dock + dx,
        r.y_m if r.y_m is not None else dy,
        math.radians(r.yaw_deg) if r.yaw_deg is not None else yaw,
    )
