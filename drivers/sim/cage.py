"""The rebar cage model: two layers of crossing bars with construction imperfections.

Cage frame C: x along the horizontal bars, y along the vertical bars, z the front normal
(toward the side the robot works from); origin at the cage centre on the front layer's
mid-plane (the plane of its crossing points). The back layer's mid-plane is at
z = -layer_gap_m. Within a layer the `front_bars` set lies on top of the other (toward +z).

Imperfections follow site tolerances: spacing jitter (uniform, up to `jitter_m`), bow (a
half-sine sag of up to `bow_m` along each bar, in a random direction across the bar) and a
small per-bar tilt in the layer plane.

Options for the robustness conditions (`drivers.sim.conditions`), all off by default so the
presets' cages are unchanged: `single_layer` (one mesh, both bar directions touching in the
front layer, no back layer) and ribbed bars (`rib_height_frac` > 0: the tube radius
modulated by transverse or helical ribs, `drivers.sim.scene.ribbed_tube_mesh`; the bar
axes and the ground truth stay those of the nominal bar).

A stepped cage (`step_m` set) is the flat cage with the part beyond a line along its
vertical bars moved back by the step (`CageStep`): both layers, the horizontal bars
cranked between two vertical bars, the crossings' frames unchanged (both parts are flat).

A cylindrical cage (`cylinder_radius_m` set: a pile or column cage) is the flat cage built
as above and wrapped about an axis along cage y (`CylinderWrap`): the horizontal bars become
closed hoops of the front layer's radius plus their height, the vertical bars the
longitudinal bars, evenly spaced round the circumference; a crossing's pose is turned with
the surface, so its z is the local outward normal. At the cage origin the wrapped and the
flat cage agree (position and frame), so cameras aimed at the origin see the cage as before.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import numpy.typing as npt

from rebar_common.se3 import Mat4, make_T, normalize

Orientation = Literal["horizontal", "vertical"]


@dataclass(frozen=True)
class LayerSpec:
    """One bar layer: bar diameters, spacings and which bar set lies on top."""

    d_horizontal_m: float = 0.010
    d_vertical_m: float = 0.008
    # Centre-to-centre spacing of the horizontal bars (along y) and vertical bars (along x).
    # A list is repeated cyclically, which builds mixed grids such as [0.1, 0.2].
    spacing_horizontal_m: tuple[float, ...] = (0.15,)
    spacing_vertical_m: tuple[float, ...] = (0.15,)
    front_bars: Orientation = "horizontal"


@dataclass(frozen=True)
class CageSpec:
    width_m: float = 2.0
    height_m: float = 1.6
    layer_gap_m: float = 0.2
    front: LayerSpec = field(default_factory=LayerSpec)
    back: LayerSpec = field(default_factory=LayerSpec)
    jitter_m: float = 0.005
    bow_m: float = 0.005
    tilt_rad: float = np.deg2rad(0.3)
    overhang_m: float = 0.05
    single_layer: bool = False  # no back layer: one mesh of both bar directions
    rib_height_frac: float = 0.0  # rib height over the bar diameter (0: smooth bars)
    rib_pitch_frac: float = 0.65  # rib spacing along the bar over the bar diameter
    rib_starts: int = 0  # 0: transverse ring ribs; 1 or 2: helical ribs with that many starts
    #: Radius of the front layer's mid-surface (m) for a cylindrical cage; None: flat.
    #: `width_m` is then ignored (the hoops are closed) and `overhang_m` applies to the
    #: longitudinal bars only.
    cylinder_radius_m: float | None = None
    #: A step across a flat cage (a wall cage changing thickness, two cage panels lapped at
    #: different depths): the part beyond the step (cage x > the step) lies `step_m`
    #: farther back, both layers, its horizontal bars cranked over `step_ramp_m`. The step
    #: lies midway between the two front-layer vertical bars nearest `step_x_m`, so every
    #: crossing is on one of the two flat parts. 0: no step.
    step_m: float = 0.0
    step_x_m: float = 0.0
    step_ramp_m: float = 0.06


@dataclass(frozen=True)
class CylinderWrap:
    """The map from the flat cage frame to a cylinder of radius `radius_m` about the axis
    x = 0, z = -radius_m (parallel to cage y): flat x is arc length, flat z the height
    above the radius (outward)."""

    radius_m: float

    def to_curved(self, p_flat: npt.ArrayLike) -> npt.NDArray[np.float64]:
        p = np.asarray(p_flat, dtype=np.float64)
        phi = p[..., 0] / self.radius_m
        r = self.radius_m + p[..., 2]
        return np.stack([r * np.sin(phi), p[..., 1], r * np.cos(phi) - self.radius_m], axis=-1)

    def to_flat(self, p_curved: npt.ArrayLike) -> npt.NDArray[np.float64]:
        p = np.asarray(p_curved, dtype=np.float64)
        w = p[..., 2] + self.radius_m
        phi = np.arctan2(p[..., 0], w)
        r = np.hypot(p[..., 0], w)
        return np.stack([self.radius_m * phi, p[..., 1], r - self.radius_m], axis=-1)

    def rotation_at(self, x_flat_m: float) -> npt.NDArray[np.float64]:
        """The wrap's rotation at flat x (about cage y): flat directions to curved ones."""
        phi = x_flat_m / self.radius_m
        c, s = np.cos(phi), np.sin(phi)
        return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@dataclass(frozen=True)
class CageStep:
    """A step across a flat cage: points at cage x beyond `x_m + ramp_m / 2` lie `depth_m`
    farther back (cage -z), those before `x_m - ramp_m / 2` stay; between, a smooth crank."""

    x_m: float
    depth_m: float
    ramp_m: float

    @staticmethod
    def between_bars(spec: CageSpec, verticals: list[Bar]) -> CageStep:
        """The step of `spec` midway between the two front-layer vertical bars nearest its
        `step_x_m`, its crank shorter than their gap less two bar diameters."""
        xs = np.sort([float(np.median(b.axis_points_c[:, 0])) for b in verticals])
        if len(xs) < 2:
            raise ValueError("a stepped cage needs two vertical bars in its front layer")
        k = int(np.clip(np.searchsorted(xs, spec.step_x_m), 1, len(xs) - 1))
        gap = float(xs[k] - xs[k - 1])
        d = max(b.diameter_m for b in verticals)
        ramp = min(spec.step_ramp_m, max(gap - 4.0 * d, 0.2 * gap))
        return CageStep(0.5 * float(xs[k - 1] + xs[k]), float(spec.step_m), ramp)

    def offset_m(self, x_m: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """The cage z offset (<= 0 for a step back) at cage x."""
        t = np.clip((np.asarray(x_m, dtype=np.float64) - self.x_m) / self.ramp_m + 0.5, 0.0, 1.0)
        return np.asarray(-self.depth_m * t * t * (3.0 - 2.0 * t), dtype=np.float64)

    def apply(self, points_c: npt.ArrayLike) -> npt.NDArray[np.float64]:
        p = np.array(points_c, dtype=np.float64)
        p[..., 2] += self.offset_m(p[..., 0])
        return p


@dataclass(frozen=True)
class Bar:
    """A bar as a polyline of axis points in the cage frame, with its diameter."""

    bar_id: int
    layer: Literal["front", "back"]
    orientation: Orientation
    diameter_m: float
    axis_points_c: npt.NDArray[np.float64]  # (n, 3)

    def point_at(self, s: float) -> npt.NDArray[np.float64]:
        """Axis point at the coordinate `s` along the bar (x for horizontal, y for vertical)."""
        k = 0 if self.orientation == "horizontal" else 1
        pts = self.axis_points_c
        return np.array([np.interp(s, pts[:, k], pts[:, j]) for j in range(3)])

    def tangent_at(self, s: float) -> npt.NDArray[np.float64]:
        ds = 1e-3
        return normalize(self.point_at(s + ds) - self.point_at(s - ds))


@dataclass(frozen=True)
class Intersection:
    """A front-layer crossing: its pose in the cage frame and the two bars."""

    index: int
    row: int  # index of the horizontal bar (rows counted from the top of the cage)
    col: int  # index of the vertical bar (columns counted from the left, cage -x)
    cage_T_obj: Mat4
    d_x_m: float  # diameter of the bar along object x (the horizontal bar)
    d_y_m: float
    x_front: bool
    bar_ids: tuple[int, int]


@dataclass(frozen=True)
class Cage:
    spec: CageSpec
    bars: tuple[Bar, ...]
    intersections: tuple[Intersection, ...]
    #: Set for a cylindrical cage: the bars' `axis_points_c` and the crossings' poses are
    #: wrapped; `wrap.to_flat` gives the flat cage back (the renderer's normals use it).
    wrap: CylinderWrap | None = None
    #: Set for a stepped cage: the bars' `axis_points_c` and the crossings' origins are
    #: stepped (`CageStep.apply`).
    step: CageStep | None = None

    def bars_in(self, layer: str) -> list[Bar]:
        return [b for b in self.bars if b.layer == layer]

    @property
    def front_plane_c(self) -> tuple[npt.NDArray[np.float64], float]:
        """Front-layer mid-plane in the cage frame as (n, d) with n.p + d = 0."""
        return np.array([0.0, 0.0, 1.0]), 0.0

    @property
    def back_plane_c(self) -> tuple[npt.NDArray[np.float64], float]:
        return np.array([0.0, 0.0, 1.0]), float(self.spec.layer_gap_m)


def _positions(
    extent_m: float, spacings: tuple[float, ...], rng: np.random.Generator, jitter_m: float
) -> npt.NDArray[np.float64]:
    """Bar positions across [-extent/2, extent/2], centred, with cyclic spacings and jitter."""
    pos = [0.0]
    i = 0
    while pos[-1] < extent_m:
        pos.append(pos[-1] + spacings[i % len(spacings)])
        i += 1
    p = np.asarray(pos[:-1]) if pos[-2] <= extent_m else np.asarray(pos[:-2])
    p = p - (p[0] + p[-1]) / 2.0
    return np.asarray(p + rng.uniform(-jitter_m, jitter_m, size=p.shape), dtype=np.float64)


def _bar_axis(
    orientation: Orientation,
    offset_m: float,
    z_m: float,
    length_m: float,
    spec: CageSpec,
    rng: np.random.Generator,
    n: int = 41,
) -> npt.NDArray[np.float64]:
    s = np.linspace(-length_m / 2.0, length_m / 2.0, n)
    tilt = rng.uniform(-spec.tilt_rad, spec.tilt_rad)
    bow = rng.uniform(0.0, spec.bow_m)
    bow_dir = rng.uniform(0.0, 2 * np.pi)
    sag = bow * np.sin(np.pi * (s - s[0]) / (s[-1] - s[0]))
    across = offset_m + s * np.tan(tilt) + sag * np.cos(bow_dir)
    out_of_plane = z_m + sag * np.sin(bow_dir)
    if orientation == "horizontal":
        return np.stack([s, across, out_of_plane], axis=1)
    return np.stack([across, s, out_of_plane], axis=1)


def build_cage(spec: CageSpec, rng: np.random.Generator) -> Cage:
    """Sample one cage (bar positions and imperfections) from `spec`."""
    bars: list[Bar] = []
    per_layer: dict[str, tuple[list[Bar], list[Bar]]] = {}
    layers: tuple[tuple[Literal["front", "back"], LayerSpec, float], ...] = (
        ("front", spec.front, 0.0),
        ("back", spec.back, -spec.layer_gap_m),
    )
    if spec.single_layer:
        layers = layers[:1]
    wrap = None if spec.cylinder_radius_m is None else CylinderWrap(spec.cylinder_radius_m)
    # Hoops need many axis samples to be round; every bar gets the same count (the
    # renderer's bar table is one array).
    n_axis = 41 if wrap is None else max(41, int(np.ceil(2 * np.pi * wrap.radius_m / 0.01)) + 1)
    if spec.step_m and wrap is None:
        # A crank a few cm long needs samples a cm apart along the horizontal bars.
        n_axis = max(n_axis, int(np.ceil((spec.width_m + 2 * spec.overhang_m) / 0.01)) + 1)
    for layer, lspec, z_mid in layers:
        h_front = lspec.front_bars == "horizontal"
        sep = (lspec.d_horizontal_m + lspec.d_vertical_m) / 2.0  # axis separation within the layer
        z_h = z_mid + (sep / 2.0 if h_front else -sep / 2.0)
        z_v = z_mid + (-sep / 2.0 if h_front else sep / 2.0)
        ys = _positions(spec.height_m, lspec.spacing_horizontal_m, rng, spec.jitter_m)[::-1]
        if wrap is None:
            xs = _positions(spec.width_m, lspec.spacing_vertical_m, rng, spec.jitter_m)
            hoop_len = spec.width_m + 2 * spec.overhang_m
        else:
            # Longitudinal bars evenly round the layer's own circumference.
            circ = 2 * np.pi * (wrap.radius_m + z_mid)
            n_long = max(3, int(round(circ / lspec.spacing_vertical_m[0])))
            pitch = 2 * np.pi * wrap.radius_m / n_long  # in flat x (arc at the front radius)
            xs = np.asarray(
                (np.arange(n_long) - (n_long - 1) / 2.0) * pitch
                + rng.uniform(-spec.jitter_m, spec.jitter_m, size=n_long),
                dtype=np.float64,
            )
            hoop_len = 2 * np.pi * wrap.radius_m
        hs = [
            Bar(
                len(bars) + i,
                layer,
                "horizontal",
                lspec.d_horizontal_m,
                _bar_axis("horizontal", y, z_h, hoop_len, spec, rng, n_axis),
            )
            for i, y in enumerate(ys)
        ]
        bars += hs
        vs = [
            Bar(
                len(bars) + i,
                layer,
                "vertical",
                lspec.d_vertical_m,
                _bar_axis(
                    "vertical", x, z_v, spec.height_m + 2 * spec.overhang_m, spec, rng, n_axis
                ),
            )
            for i, x in enumerate(xs)
        ]
        bars += vs
        per_layer[layer] = (hs, vs)

    intersections: list[Intersection] = []
    hs, vs = per_layer["front"]
    x_front = spec.front.front_bars == "horizontal"
    for r, hb in enumerate(hs):
        for c, vb in enumerate(vs):
            intersections.append(_crossing(len(intersections), r, c, hb, vb, x_front))
    if wrap is None and spec.step_m:
        step = CageStep.between_bars(spec, vs)
        bars = [replace(b, axis_points_c=step.apply(b.axis_points_c)) for b in bars]
        intersections = [
            replace(ix, cage_T_obj=make_T(ix.cage_T_obj[:3, :3], step.apply(ix.cage_T_obj[:3, 3])))
            for ix in intersections
        ]
        return Cage(spec, tuple(bars), tuple(intersections), step=step)
    if wrap is None:
        return Cage(spec=spec, bars=tuple(bars), intersections=tuple(intersections))
    bars = [replace(b, axis_points_c=wrap.to_curved(b.axis_points_c)) for b in bars]
    intersections = [
        replace(ix, cage_T_obj=_wrapped_pose(wrap, ix.cage_T_obj)) for ix in intersections
    ]
    return Cage(spec, tuple(bars), tuple(intersections), wrap)


def _wrapped_pose(wrap: CylinderWrap, cage_T_obj: Mat4) -> Mat4:
    """A flat crossing pose on the cylinder: its origin wrapped, its frame turned with the
    surface (z stays the outward normal)."""
    p = cage_T_obj[:3, 3]
    return make_T(wrap.rotation_at(float(p[0])) @ cage_T_obj[:3, :3], wrap.to_curved(p))


def _crossing(index: int, row: int, col: int, hb: Bar, vb: Bar, x_front: bool) -> Intersection:
    # Fixed-point iteration for where the bars cross in the layer plane, then the common
    # perpendicular of the two local tangent lines gives the origin and the z axis.
    x = float(vb.axis_points_c[len(vb.axis_points_c) // 2, 0])
    y = float(hb.axis_points_c[len(hb.axis_points_c) // 2, 1])
    for _ in range(4):
        y = float(hb.point_at(x)[1])
        x = float(vb.point_at(y)[0])
    ph, th = hb.point_at(x), hb.tangent_at(x)
    pv, tv = vb.point_at(y), vb.tangent_at(y)
    n = np.cross(th, tv)
    n = normalize(n if n[2] > 0 else -n)
    # Closest points of the two tangent lines.
    w0 = ph - pv
    a, b, c = th @ th, th @ tv, tv @ tv
    d, e = th @ w0, tv @ w0
    den = a * c - b * b
    sh = (b * e - c * d) / den
    sv = (a * e - b * d) / den
    origin = 0.5 * ((ph + sh * th) + (pv + sv * tv))
    x_axis = normalize(th - (th @ n) * n)
    y_axis = np.cross(n, x_axis)
    T = make_T(np.stack([x_axis, y_axis, n], axis=1), origin)
    return Intersection(
        index=index,
        row=row,
        col=col,
        cage_T_obj=T,
        d_x_m=hb.diameter_m,
        d_y_m=vb.diameter_m,
        x_front=x_front,
        bar_ids=(hb.bar_id, vb.bar_id),
    )
