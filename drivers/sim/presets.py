"""Dataset presets that rebuild the papers' evaluation sets on synthetic scenes.

A preset is a list of `SceneGroup`s: one cage (or tabletop object) built from a fixed seed,
seen from several sampled camera poses. `--frames N` is the number of frames per group.

| preset     | groups                                  | what is drawn, from which range |
|------------|-----------------------------------------|---------------------------------|
| viewpoint  | 1 (paper 004 set 1)                     | vertical cage, 8 mm vertical / 10 mm horizontal bars, spacings alternating 100 and 200 mm, layer gap 0.15-0.3 m; camera distance 0.49-1.234 m, incidence -24.6 to +16.9 deg (about the cage's vertical axis), pitch +-5 deg, roll +-3 deg, aim point +-0.25 m x +-0.2 m on the front layer |
| diameter   | 3: diameter_6mm, _8mm, _10mm (paper 004 set 2) | 100x100 mm grid of 6, 8 or 10 mm bars; distance 0.45-0.55 m, incidence +-10 deg |
| occlusion  | 3: occlusion_10, _30, _50 (paper 004 set 3) | the viewpoint cage; a white board 0.15-0.35 m in front of the front layer covering 10, 30 or 50 % of the image width from a random side; distance 0.6-1.0 m, incidence +-15 deg |
| turntable  | 1 (paper 000 §4.1.1)                    | one 12 mm x 12 mm crossing on a 30x30 cm wooden board on a table; the camera orbits once over the N frames at 0.40-0.50 m and 45-60 deg elevation, as if the board turned |
| shapes     | 4: cube, pyramid, cylinder, cone (paper 000 Table 2) | each shape on the board, same orbit |
| random     | 1 group per frame (training data)       | any orientation (vertical, inclined 10-40 deg, horizontal), bars 6-16 mm (vertical and horizontal drawn apart), spacings 100-300 mm (mixed half the time), layer gap 0.1-0.4 m, board 0-50 % a third of the time, 0-3 clutter boxes; distance 0.4-1.5 m, incidence +-30 deg, roll +-180 deg |

Lighting (key direction and intensity, fill, ambient, sensor noise) is drawn per frame.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from drivers.sim.cage import CageSpec, LayerSpec
from drivers.sim.render import Lighting
from drivers.sim.scene import BoardSpec, SceneSpec, SimScene, build_scene, world_T_cage_for
from perception.frames import CameraIntrinsics
from rebar_common.se3 import Mat4, axis_angle, look_at, normalize

PRESETS = ("viewpoint", "diameter", "occlusion", "turntable", "shapes", "random")
SITE_PRESETS = ("viewpoint", "diameter", "occlusion", "random")


@dataclass(frozen=True)
class FrameSpec:
    world_T_cam: Mat4
    lighting: Lighting
    board: BoardSpec | None = None  # a board placed for this frame's camera


@dataclass(frozen=True)
class SceneGroup:
    scene_id: int
    group: str
    spec: SceneSpec
    cage_seed: int
    frames: tuple[FrameSpec, ...]


def site_camera(
    spec: SceneSpec,
    rng: np.random.Generator,
    distance_m: float,
    yaw_rad: float,
    pitch_rad: float,
    roll_rad: float,
    aim_offset_m: tuple[float, float],
) -> Mat4:
    """world_T_cam looking at a point of the front layer from `distance_m` along a view
    direction turned by yaw (about the cage y axis) and pitch (about the cage x axis) from
    the front normal, rolled about the optical axis."""
    world_T_cage = world_T_cage_for(spec)
    x_c, y_c, n = world_T_cage[:3, 0], world_T_cage[:3, 1], world_T_cage[:3, 2]
    target = world_T_cage[:3, 3] + aim_offset_m[0] * x_c + aim_offset_m[1] * y_c
    view = axis_angle(x_c, pitch_rad) @ axis_angle(y_c, yaw_rad) @ n
    position = target + distance_m * normalize(view)
    right = axis_angle(-normalize(view), roll_rad) @ x_c
    return look_at(position, target, right)


def orbit_camera(
    distance_m: float, elevation_rad: float, azimuth_rad: float, target_height_m: float = 0.02
) -> Mat4:
    """world_T_cam on a sphere around the board centre, image right along the orbit."""
    d = np.array(
        [
            np.cos(elevation_rad) * np.cos(azimuth_rad),
            np.cos(elevation_rad) * np.sin(azimuth_rad),
            np.sin(elevation_rad),
        ]
    )
    target = np.array([0.0, 0.0, target_height_m])
    right = np.array([-np.sin(azimuth_rad), np.cos(azimuth_rad), 0.0])
    return look_at(target + distance_m * d, target, right)


def _viewpoint_spec(rng: np.random.Generator) -> SceneSpec:
    front = LayerSpec(
        d_horizontal_m=0.010,
        d_vertical_m=0.008,
        spacing_horizontal_m=(0.1, 0.2),
        spacing_vertical_m=(0.1, 0.2),
    )
    back = LayerSpec(
        d_horizontal_m=0.010,
        d_vertical_m=0.008,
        spacing_horizontal_m=(0.2,),
        spacing_vertical_m=(0.2,),
    )
    cage = CageSpec(layer_gap_m=float(rng.uniform(0.15, 0.3)), front=front, back=back)
    return SceneSpec(cage=cage, wall_gap_m=float(rng.uniform(0.5, 1.5)))


def _site_frames(
    spec: SceneSpec,
    n: int,
    rng: np.random.Generator,
    dist: tuple[float, float],
    yaw_deg: tuple[float, float],
    pitch_deg: float = 5.0,
    roll_deg: float = 3.0,
    aim: tuple[float, float] = (0.25, 0.2),
    board: tuple[float, ...] | None = None,
) -> tuple[FrameSpec, ...]:
    out = []
    for _ in range(n):
        pose = site_camera(
            spec,
            rng,
            float(rng.uniform(*dist)),
            np.deg2rad(rng.uniform(*yaw_deg)),
            np.deg2rad(rng.uniform(-pitch_deg, pitch_deg)),
            np.deg2rad(rng.uniform(-roll_deg, roll_deg)),
            (float(rng.uniform(-aim[0], aim[0])), float(rng.uniform(-aim[1], aim[1]))),
        )
        b = None
        if board is not None:
            b = BoardSpec(
                coverage=board[0],
                gap_m=float(rng.uniform(0.15, 0.35)),
                side="left" if rng.random() < 0.5 else "right",
            )
        out.append(FrameSpec(pose, Lighting.random(rng), b))
    return tuple(out)


def _orbit_frames(n: int, rng: np.random.Generator) -> tuple[FrameSpec, ...]:
    phase = rng.uniform(0, 2 * np.pi)
    out = []
    for k in range(n):
        az = phase + 2 * np.pi * k / max(n, 1)
        el = np.deg2rad(52.5 + 7.5 * np.sin(2 * np.pi * k / max(n, 1) * 2))
        out.append(
            FrameSpec(orbit_camera(float(rng.uniform(0.40, 0.50)), el, az), Lighting.random(rng))
        )
    return tuple(out)


def _random_spec(rng: np.random.Generator) -> SceneSpec:
    def spacings() -> tuple[float, ...]:
        if rng.random() < 0.5:
            return (float(rng.uniform(0.1, 0.3)),)
        return (float(rng.uniform(0.1, 0.2)), float(rng.uniform(0.15, 0.3)))

    def layer() -> LayerSpec:
        return LayerSpec(
            d_horizontal_m=float(rng.choice([0.006, 0.008, 0.010, 0.012, 0.014, 0.016])),
            d_vertical_m=float(rng.choice([0.006, 0.008, 0.010, 0.012, 0.014, 0.016])),
            spacing_horizontal_m=spacings(),
            spacing_vertical_m=spacings(),
            front_bars="horizontal" if rng.random() < 0.7 else "vertical",
        )

    orientation = str(rng.choice(["vertical", "vertical", "inclined", "horizontal"]))
    cage = CageSpec(layer_gap_m=float(rng.uniform(0.1, 0.4)), front=layer(), back=layer())
    return SceneSpec(
        cage=cage,
        orientation=orientation,  # type: ignore[arg-type]
        inclination_rad=float(np.deg2rad(rng.uniform(10, 40)))
        if orientation == "inclined"
        else 0.0,
        cage_center_height_m=0.95 if orientation != "horizontal" else float(rng.uniform(0.3, 0.5)),
        wall_gap_m=float(rng.uniform(0.3, 1.5)),
        n_clutter=int(rng.integers(0, 4)),
        bar_material="rusty_steel" if rng.random() < 0.6 else "grey_steel",
        texture_seed=int(rng.integers(0, 1000)),
    )


def preset_groups(name: str, n_frames: int, rng: np.random.Generator) -> list[SceneGroup]:
    """The scene groups of a preset, every draw taken from `rng`."""
    if n_frames < 1:
        raise ValueError(f"frames={n_frames}: expected at least 1 frame per group")
    groups: list[SceneGroup] = []
    if name == "viewpoint":
        spec = _viewpoint_spec(rng)
        groups.append(
            SceneGroup(
                0,
                "viewpoint",
                spec,
                int(rng.integers(2**31)),
                _site_frames(spec, n_frames, rng, (0.49, 1.234), (-24.6, 16.9)),
            )
        )
    elif name == "diameter":
        for i, d in enumerate((0.006, 0.008, 0.010)):
            lay = LayerSpec(d, d, (0.1,), (0.1,))
            spec = SceneSpec(
                cage=CageSpec(
                    layer_gap_m=float(rng.uniform(0.15, 0.3)),
                    front=lay,
                    back=replace(lay, spacing_horizontal_m=(0.2,), spacing_vertical_m=(0.2,)),
                ),
                wall_gap_m=float(rng.uniform(0.5, 1.5)),
            )
            groups.append(
                SceneGroup(
                    i,
                    f"diameter_{round(d * 1000)}mm",
                    spec,
                    int(rng.integers(2**31)),
                    _site_frames(spec, n_frames, rng, (0.45, 0.55), (-10.0, 10.0), aim=(0.15, 0.1)),
                )
            )
    elif name == "occlusion":
        spec = _viewpoint_spec(rng)
        cage_seed = int(rng.integers(2**31))
        for i, cov in enumerate((0.1, 0.3, 0.5)):
            groups.append(
                SceneGroup(
                    i,
                    f"occlusion_{round(cov * 100)}",
                    spec,
                    cage_seed,
                    _site_frames(spec, n_frames, rng, (0.6, 1.0), (-15.0, 15.0), board=(cov,)),
                )
            )
    elif name == "turntable":
        spec = SceneSpec(kind="tabletop", tabletop_object="intersection", tabletop_bar_d_m=0.012)
        groups.append(SceneGroup(0, "intersection", spec, 0, _orbit_frames(n_frames, rng)))
    elif name == "shapes":
        for i, shape in enumerate(("cube", "pyramid", "cylinder", "cone")):
            spec = SceneSpec(kind="tabletop", tabletop_object=shape)
            groups.append(SceneGroup(i, shape, spec, 0, _orbit_frames(n_frames, rng)))
    elif name == "random":
        for i in range(n_frames):
            spec = _random_spec(rng)
            board = (float(rng.uniform(0.1, 0.5)),) if rng.random() < 1 / 3 else None
            frames = _site_frames(
                spec,
                1,
                rng,
                (0.4, 1.5),
                (-30.0, 30.0),
                pitch_deg=10.0,
                roll_deg=180.0,
                aim=(0.4, 0.3),
                board=board,
            )
            groups.append(SceneGroup(i, "random", spec, int(rng.integers(2**31)), frames))
    else:
        raise ValueError(f"unknown preset {name!r}: expected one of {', '.join(PRESETS)}")
    return groups


class GroupScenes:
    """The scene to render each frame of a group with: built once, or per frame when the
    frame places a board for its own camera."""

    def __init__(self, group: SceneGroup, intrinsics: CameraIntrinsics) -> None:
        self.group = group
        self.intrinsics = intrinsics
        self._shared: SimScene | None = None

    def scene_for(self, frame: FrameSpec) -> SimScene:
        if frame.board is not None:
            spec = replace(self.group.spec, board=frame.board)
            return build_scene(
                spec,
                np.random.default_rng(self.group.cage_seed),
                frame.world_T_cam,
                self.intrinsics,
            )
        if self._shared is None:
            self._shared = build_scene(self.group.spec, np.random.default_rng(self.group.cage_seed))
        return self._shared
