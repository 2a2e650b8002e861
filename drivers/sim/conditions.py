"""Robustness conditions: scenes off the papers' presets, to measure perception away from
what it was tuned on (`rebar-cell bench robustness`, docs/simulator.md).

Each condition is a named recipe drawing its scenes, camera poses and lighting from the
`numpy.random.Generator` passed in, with its own camera preset, depth-noise model and
colour mode. Unless a condition says otherwise the cage is the `viewpoint` preset's (8 mm
vertical / 10 mm horizontal bars, spacings alternating 100 and 200 mm, two layers) seen
from 0.5-1.0 m, incidence +-20 deg, pitch +-5 deg, roll +-3 deg, with the D435 model.

| condition | what changes |
|---|---|
| tof_512x424 | ToF camera 512x424 (fx 365), `TOF_NOISE`, colour = grey amplitude; 0.55-1.5 m |
| tof_640x576 | ToF camera 640x576 (fx 504), `TOF_NOISE`, colour = zeros; 0.55-1.5 m |
| d435_near | 0.25-0.45 m (partly under the D435's 0.28 m minimum range) |
| d435_far | 1.3-2.0 m |
| roll_any | camera roll uniform in +-180 deg |
| roll_90 | camera roll +-90 deg (+-2) |
| inclined | cage inclined 30-60 deg from vertical (top leaning away) |
| tof_inclined | the inclined cage through the 512x424 ToF (grey amplitude) at 0.6-1.2 m, roll +-30 deg |
| bars_6mm | 6 mm bars both ways, 100 mm grid; 0.4-0.8 m |
| tof_6mm_near | the same cage with the 640x576 ToF (colour = zeros) at 0.4-0.7 m, its front layer often under the ToF's 0.5 m range |
| bars_20_32mm | 20, 25, 28 or 32 mm bars per direction, spacings 150-300 mm; 0.7-1.4 m |
| ribbed | 12-20 mm ribbed bars (ring or 1-2-start helical ribs, 6-10 % of d high) |
| bent | bars bowed 12-25 mm, tilted up to 1 deg |
| occ_plate | a steel plate 0.25-0.5 m wide, 0.1-0.3 m in front of the cage, partly in view |
| occ_jaw | a tool-jaw-like box (40-70 x 30-50 x 120-250 mm) reaching toward the cage |
| occ_pipe | a 40-110 mm PVC pipe across the view, 0.05-0.3 m in front of the cage |
| single_layer | one mesh only (both bar directions touching, no back layer), 150-200 mm grid |
| stepped | the cage steps 50-150 mm back or forward along a line between two vertical bars, 0-0.15 m beside the aim point (`CageSpec.step_m`) |
| cylinder | a pile / column cage: 12-20 mm hoops outside 16-25 mm longitudinal bars, radius 0.25-1.0 m, 120-200 mm pitch both ways; 0.5-1.1 m, small aim offsets |
| cylinder_tof | the same cage with the 512x424 ToF (grey amplitude) at 0.45-0.8 m, roll +-15 deg, a tool-jaw box in front |

A cylindrical cage's crossings on the far side face away from the camera and are not
ground truth (`drivers.sim.render`); the front layer is the hoop surface, not a plane.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace

import numpy as np

from drivers.sim.cage import CageSpec, LayerSpec
from drivers.sim.noise import TOF_NOISE, DepthNoise
from drivers.sim.presets import _viewpoint_spec, site_camera
from drivers.sim.render import Lighting, SimFrame, render
from drivers.sim.scene import OccluderSpec, SceneSpec, SimScene, build_scene
from perception.camera_presets import camera_preset
from perception.frames import CameraIntrinsics
from rebar_common.se3 import Mat4


@dataclass(frozen=True)
class ConditionFrame:
    spec: SceneSpec  # the group's spec, with this frame's occluders when it has any
    world_T_cam: Mat4
    lighting: Lighting


@dataclass(frozen=True)
class ConditionSet:
    """The frames of one condition for one seed: one cage, seen from several poses."""

    name: str
    camera: str
    noise: DepthNoise
    colour: str
    cage_seed: int
    frames: tuple[ConditionFrame, ...]


@dataclass(frozen=True)
class _View:
    dist: tuple[float, float] = (0.5, 1.0)
    yaw_deg: float = 20.0
    pitch_deg: float = 5.0
    roll_deg: tuple[float, float] = (-3.0, 3.0)  # uniform range
    roll_sign: bool = False  # the drawn roll with a random sign (roll_90)
    aim: tuple[float, float] = (0.25, 0.2)


def _views(spec: SceneSpec, n: int, rng: np.random.Generator, v: _View) -> list[Mat4]:
    out = []
    for _ in range(n):
        roll = float(rng.uniform(*v.roll_deg))
        if v.roll_sign and rng.random() < 0.5:
            roll = -roll
        out.append(
            site_camera(
                spec,
                rng,
                float(rng.uniform(*v.dist)),
                np.deg2rad(rng.uniform(-v.yaw_deg, v.yaw_deg)),
                np.deg2rad(rng.uniform(-v.pitch_deg, v.pitch_deg)),
                np.deg2rad(roll),
                (float(rng.uniform(-v.aim[0], v.aim[0])), float(rng.uniform(-v.aim[1], v.aim[1]))),
            )
        )
    return out


def _grid(d_h: float, d_v: float, sp_h: tuple[float, ...], sp_v: tuple[float, ...]) -> LayerSpec:
    return LayerSpec(
        d_horizontal_m=d_h, d_vertical_m=d_v, spacing_horizontal_m=sp_h, spacing_vertical_m=sp_v
    )


def _cage_spec(
    rng: np.random.Generator, front: LayerSpec, back: LayerSpec, **cage: object
) -> SceneSpec:
    c = CageSpec(layer_gap_m=float(rng.uniform(0.15, 0.3)), front=front, back=back, **cage)  # type: ignore[arg-type]
    return SceneSpec(cage=c, wall_gap_m=float(rng.uniform(0.5, 1.5)))


Drawer = Callable[[np.random.Generator], SceneSpec]


@dataclass(frozen=True)
class Condition:
    name: str
    camera: str = "d435"
    noise: DepthNoise = field(default_factory=DepthNoise)
    colour: str = "rgb"
    scene: Drawer = _viewpoint_spec
    view: _View = _View()
    # Per-frame occluders, drawn after the camera pose.
    occluders: Callable[[np.random.Generator], tuple[OccluderSpec, ...]] | None = None

    def draw(self, n_frames: int, rng: np.random.Generator) -> ConditionSet:
        """The condition's cage, camera poses, lighting and occluders, all from `rng`."""
        if n_frames < 1:
            raise ValueError(f"frames={n_frames}: expected at least 1 frame")
        spec = self.scene(rng)
        cage_seed = int(rng.integers(2**31))
        frames = []
        for pose in _views(spec, n_frames, rng, self.view):
            s = spec
            if self.occluders is not None:
                s = replace(spec, occluders=self.occluders(rng))
            frames.append(ConditionFrame(s, pose, Lighting.random(rng)))
        return ConditionSet(
            self.name, self.camera, self.noise, self.colour, cage_seed, tuple(frames)
        )


def _inclined(rng: np.random.Generator) -> SceneSpec:
    spec = _viewpoint_spec(rng)
    return replace(
        spec,
        orientation="inclined",
        inclination_rad=float(np.deg2rad(rng.uniform(30.0, 60.0))),
        cage_center_height_m=1.1,
    )


def _bars_6mm(rng: np.random.Generator) -> SceneSpec:
    lay = _grid(0.006, 0.006, (0.1,), (0.1,))
    return _cage_spec(rng, lay, _grid(0.006, 0.006, (0.2,), (0.2,)))


def _bars_thick(rng: np.random.Generator) -> SceneSpec:
    sizes = [0.020, 0.025, 0.028, 0.032]
    d_h, d_v = float(rng.choice(sizes)), float(rng.choice(sizes))
    sp = (float(rng.uniform(0.15, 0.3)),)
    sp2 = (float(rng.uniform(0.15, 0.3)),)
    front = _grid(d_h, d_v, sp, sp2)
    spec = _cage_spec(rng, front, _grid(d_h, d_v, (0.25,), (0.25,)))
    return replace(spec, cage=replace(spec.cage, layer_gap_m=float(rng.uniform(0.25, 0.4))))


def _ribbed(rng: np.random.Generator) -> SceneSpec:
    sizes = [0.012, 0.016, 0.020]
    d_h, d_v = float(rng.choice(sizes)), float(rng.choice(sizes))
    front = _grid(d_h, d_v, (0.15,), (0.15,))
    return _cage_spec(
        rng,
        front,
        _grid(d_h, d_v, (0.2,), (0.2,)),
        rib_height_frac=float(rng.uniform(0.06, 0.1)),
        rib_pitch_frac=float(rng.uniform(0.6, 0.8)),
        rib_starts=int(rng.integers(0, 3)),
    )


def _bent(rng: np.random.Generator) -> SceneSpec:
    spec = _viewpoint_spec(rng)
    cage = replace(
        spec.cage, bow_m=float(rng.uniform(0.012, 0.025)), tilt_rad=float(np.deg2rad(1.0))
    )
    return replace(spec, cage=cage)


def _stepped(rng: np.random.Generator) -> SceneSpec:
    spec = _viewpoint_spec(rng)
    depth = float(rng.uniform(0.05, 0.15)) * float(rng.choice([-1.0, 1.0]))
    cage = replace(spec.cage, step_m=depth, step_x_m=float(rng.uniform(-0.15, 0.15)))
    return replace(spec, cage=cage)


def _single_layer(rng: np.random.Generator) -> SceneSpec:
    sp_h, sp_v = (float(rng.uniform(0.15, 0.2)),), (float(rng.uniform(0.15, 0.2)),)
    lay = _grid(0.012, 0.012, sp_h, sp_v)
    spec = _cage_spec(rng, lay, lay, single_layer=True)
    return replace(spec, wall_gap_m=float(rng.uniform(0.3, 1.0)))


def _cylinder(rng: np.random.Generator) -> SceneSpec:
    radius = float(rng.uniform(0.25, 1.0))
    d_hoop = float(rng.choice([0.012, 0.016, 0.020]))
    d_long = float(rng.choice([0.016, 0.020, 0.025]))
    lay = _grid(d_hoop, d_long, (float(rng.uniform(0.12, 0.2)),), (float(rng.uniform(0.12, 0.2)),))
    spec = _cage_spec(rng, lay, lay, single_layer=True, cylinder_radius_m=radius)
    # The wall stands behind the far side of the cage.
    return replace(spec, wall_gap_m=2.0 * radius + float(rng.uniform(0.3, 1.0)))


def _plate(rng: np.random.Generator) -> tuple[OccluderSpec, ...]:
    w = float(rng.uniform(0.25, 0.5))
    return (
        OccluderSpec(
            "plate",
            u_frac=float(rng.uniform(0.0, 1.0)),
            v_frac=float(rng.uniform(0.1, 0.9)),
            gap_m=float(rng.uniform(0.1, 0.3)),
            size_m=(w, float(rng.uniform(0.2, 0.4)), 0.006),
            angle_rad=float(rng.uniform(-0.3, 0.3)),
            material="steel_plate",
        ),
    )


def _jaw(rng: np.random.Generator) -> tuple[OccluderSpec, ...]:
    return (
        OccluderSpec(
            "jaw",
            u_frac=float(rng.uniform(0.3, 0.7)),
            v_frac=float(rng.uniform(0.55, 0.9)),
            gap_m=float(rng.uniform(0.02, 0.1)),
            size_m=(
                float(rng.uniform(0.04, 0.07)),
                float(rng.uniform(0.03, 0.05)),
                float(rng.uniform(0.12, 0.25)),
            ),
            material="tool_jaw",
        ),
    )


def _pipe(rng: np.random.Generator) -> tuple[OccluderSpec, ...]:
    return (
        OccluderSpec(
            "pipe",
            u_frac=float(rng.uniform(0.2, 0.8)),
            v_frac=float(rng.uniform(0.2, 0.8)),
            gap_m=float(rng.uniform(0.05, 0.3)),
            size_m=(float(rng.uniform(0.04, 0.11)), 2.5, 0.0),
            angle_rad=float(rng.uniform(0.0, np.pi)),
            material="pvc",
        ),
    )


_TOF_VIEW = _View(dist=(0.55, 1.5))

CONDITIONS: dict[str, Condition] = {
    c.name: c
    for c in (
        Condition("tof_512x424", "tof_512x424", TOF_NOISE, "amplitude", view=_TOF_VIEW),
        Condition("tof_640x576", "tof_640x576", TOF_NOISE, "none", view=_TOF_VIEW),
        Condition("d435_near", view=_View(dist=(0.25, 0.45), yaw_deg=15.0, aim=(0.1, 0.1))),
        Condition("d435_far", view=_View(dist=(1.3, 2.0))),
        Condition("roll_any", view=_View(roll_deg=(-180.0, 180.0))),
        Condition("roll_90", view=_View(roll_deg=(88.0, 92.0), roll_sign=True)),
        Condition("inclined", scene=_inclined),
        # The inclined cage through the 512x424 ToF, rolled: at 1-1.4 m its 8-10 mm bars
        # are 2-4 px wide.
        Condition(
            "tof_inclined",
            "tof_512x424",
            TOF_NOISE,
            "amplitude",
            scene=_inclined,
            view=_View(dist=(0.6, 1.2), roll_deg=(-30.0, 30.0)),
        ),
        Condition("bars_6mm", scene=_bars_6mm, view=_View(dist=(0.4, 0.8), aim=(0.15, 0.1))),
        # 6 mm bars from 0.4-0.7 m on the 640 x 576 ToF: the front layer is often under its
        # 0.5 m range, 6-8 px bands with the back layer measured through them.
        Condition(
            "tof_6mm_near",
            "tof_640x576",
            TOF_NOISE,
            "none",
            scene=_bars_6mm,
            view=_View(dist=(0.4, 0.7), aim=(0.15, 0.1)),
        ),
        Condition("bars_20_32mm", scene=_bars_thick, view=_View(dist=(0.7, 1.4))),
        Condition("ribbed", scene=_ribbed, view=_View(dist=(0.45, 0.9))),
        Condition("bent", scene=_bent),
        Condition("occ_plate", occluders=_plate),
        Condition("occ_jaw", occluders=_jaw),
        Condition("occ_pipe", occluders=_pipe),
        Condition("single_layer", scene=_single_layer),
        Condition("stepped", scene=_stepped),
        Condition(
            "cylinder",
            scene=_cylinder,
            view=_View(dist=(0.5, 1.1), yaw_deg=15.0, aim=(0.03, 0.15)),
        ),
        Condition(
            "cylinder_tof",
            "tof_512x424",
            TOF_NOISE,
            "amplitude",
            scene=_cylinder,
            view=_View(dist=(0.45, 0.8), yaw_deg=10.0, roll_deg=(-15.0, 15.0), aim=(0.02, 0.1)),
            occluders=_jaw,
        ),
    )
}


def condition_rng(name: str, seed: int) -> np.random.Generator:
    """The generator of one condition and seed: independent of the other conditions, so a
    condition's frames do not change when conditions are added or left out."""
    return np.random.default_rng([seed, zlib.crc32(name.encode())])


def draw_condition(name: str, n_frames: int, rng: np.random.Generator) -> ConditionSet:
    try:
        cond = CONDITIONS[name]
    except KeyError:
        raise KeyError(
            f"unknown condition {name!r}: expected one of {', '.join(CONDITIONS)}"
        ) from None
    return cond.draw(n_frames, rng)


def condition_intrinsics(cs: ConditionSet, scale: float = 1.0) -> CameraIntrinsics:
    intr = camera_preset(cs.camera)
    return intr if scale == 1.0 else intr.scaled(scale)


def render_condition(
    cs: ConditionSet, rng: np.random.Generator, scale: float = 1.0
) -> Iterator[tuple[SimScene, SimFrame]]:
    """Render the frames of a condition set: (scene, frame with ground truth) per frame.
    The scene is built once, or per frame when the frame places occluders for its camera."""
    intr = condition_intrinsics(cs, scale)
    shared: SimScene | None = None
    for f in cs.frames:
        if f.spec.occluders or f.spec.board is not None:
            scene = build_scene(f.spec, np.random.default_rng(cs.cage_seed), f.world_T_cam, intr)
        else:
            if shared is None:
                shared = build_scene(f.spec, np.random.default_rng(cs.cage_seed))
            scene = shared
        sim = render(
            scene, f.world_T_cam, intr, rng, noise=cs.noise, lighting=f.lighting, colour=cs.colour
        )
        yield scene, sim


def condition_frame(
    name: str, seed: int, index: int, n_frames: int = 2
) -> tuple[ConditionSet, SimScene, SimFrame]:
    """Frame `index` of condition `name`'s seed drawn with `n_frames` (the bench and the
    scans draw 2; the draw differs with the count): its set, scene and frame. The frames
    before it are rendered too, since they draw from the same generator."""
    if not 0 <= index < n_frames:
        raise IndexError(f"frame index {index} outside the {n_frames} frames drawn")
    rng = condition_rng(name, seed)
    cs = draw_condition(name, n_frames, rng)
    for k, (scene, sim) in enumerate(render_condition(cs, rng)):
        if k == index:
            return cs, scene, sim
    raise AssertionError("render_condition yields one frame per frame drawn")
