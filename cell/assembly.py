"""The cell's hardware, assembled from the config: drivers per role, robot model, camera.

`build_cell(config)` returns a `Cell`: the four drivers (each `sim` or real, chosen per role
through `drivers.registry`), the UR model with its TCP, the camera extrinsic, the survey
pose the arm takes to perceive and the docking stand-off (both from the config's `survey`
and `docking` sections, so a real cell sets its own), and the perception front end. When any role is simulated a
`SimWorld` holds the truth: a synthetic cage (drivers.sim.scene) in front of the robot, the
true base pose (offset and turned from the docking pose, so docking has work to do), the
arm's joints and a clock that runs faster than real time.

Geometry of the default simulated cell (world: z up, robot at the origin facing +x):
the cage's front layer stands `CAGE_DISTANCE_M` ahead; the docking pose is
`docking.standoff_m` in front of it; the robot starts `START_OFFSET` away from that pose
but within reach of its first zone, so a bare `tie` job succeeds without docking. These
constants describe the simulated scene only: a real cell takes its stand-off and survey
pose from the config.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from cell.config import CellConfig, DockingConfig, SurveyConfig
from cell.sim_site import START_OFFSET, site_start_pose
from drivers import registry
from drivers.interfaces import ArmDriver, BaseDriver, RGBDCamera, TyingTool
from motion.ik import IKSolver
from motion.model import RobotModel
from perception.frames import CameraIntrinsics, RGBDFrame
from perception.pipeline import Perception, PerceptionParams, PoseStage
from perception.pose.stages import FuzzyPoseStage
from rebar_common.se3 import make_T, planar_T

F64 = npt.NDArray[np.float64]

#: World x of the cage's front layer in the simulated scene
#: (drivers.sim.scene.world_T_cage_for's default).
CAGE_DISTANCE_M = 1.5
#: The config's default stand-off (`docking.standoff_m`), kept for the sim's geometry.
DEFAULT_STANDOFF_M = DockingConfig().standoff_m
#: Width of the simulated cage (centred on the world's y = 0).
SIM_CAGE_WIDTH_M = 3.0
#: Height of the cage centre above the floor in the simulated scene.
CAGE_CENTRE_HEIGHT_M = 0.70
# START_OFFSET (the simulated robot's start from the docking pose) is defined with the
# site descriptions (`cell.sim_site`) and kept importable from here.
__all__ = ["START_OFFSET", "Cell", "build_cell", "make_perception", "survey_q"]


def survey_q(
    robot: RobotModel,
    ik: IKSolver,
    standoff_m: float,
    height_m: float,
    tcp_distance_m: float = SurveyConfig().tcp_distance_m,
    tilt_rad: float = 0.0,
) -> F64:
    """Arm pose to perceive from: the tool (and camera) pointing into the layer, the
    flange (and the camera on it) upright: x = base -y (image right), y down the layer;
    the TCP `tcp_distance_m` off the layer point `standoff_m` ahead, `height_m` up.

    `tilt_rad`: the layer's inclination (top leaning away from the base): its normal
    faces that far up, and the tool points as far down along it. 0 is a vertical layer,
    the tool level along base +x."""
    c, s = math.cos(tilt_rad), math.sin(tilt_rad)
    n = np.array([-c, 0.0, s])  # the layer's normal, toward the base
    z = -n
    x = np.array([0.0, -1.0, 0.0])
    R = np.stack([x, np.cross(z, x), z], axis=1)
    target = make_T(R, np.array([standoff_m, 0.0, height_m]) + tcp_distance_m * n)
    seed = np.array([np.pi, -2.0, -1.9, -2.4, -np.pi / 2, 0.0])
    sol = ik.solve_or_raise(target, seed, np.random.default_rng(0), name="survey")
    return np.asarray(sol.q_rad, dtype=np.float64)


def camera_intrinsics(config: CellConfig) -> CameraIntrinsics:
    """The camera's intrinsics: a simulated site's camera model where it names one, else
    the config's camera."""
    site = config.sim.site
    if site is not None and site.camera.model is not None and config.drivers.camera.type == "sim":
        from perception.camera_presets import camera_preset

        return camera_preset(site.camera.model)
    return config.camera.camera_intrinsics()


def make_perception(config: CellConfig, pose_stage: PoseStage | None = None) -> Perception:
    p = config.perception
    params = PerceptionParams(
        layer_method=p.layer_method,
        order_method=p.order_method,
        row_threshold_px=p.row_threshold_px,
        mask_block_px=p.mask_block_px,
        mask_c=p.mask_c,
        seed=config.sim.seed,
    )
    from perception.detect import SHIPPED_MODEL, GridDetector, OnnxDetector

    detector: Any
    if p.detector == "onnx":
        # Without a model_path the shipped model (perception/models/intersections.onnx).
        detector = OnnxDetector(p.model_path if p.model_path is not None else SHIPPED_MODEL)
    elif p.detector == "grid":
        detector = GridDetector()
    else:  # any other value: the bench-measured choice of the model card
        from perception.detect import default_detector

        detector = default_detector()
    pipe = Perception(params, detector)
    pipe.pose_stage = pose_stage if pose_stage is not None else FuzzyPoseStage()
    return pipe


def mounted_base_T_cam(robot: RobotModel, mount: str, mount_T_cam: F64, q_rad: F64) -> F64:
    """The camera in the base frame: fixed on the base (`mount` "base"), or on the flange
    at the arm's joints `q_rad` ("tool")."""
    if mount == "base":
        return mount_T_cam.copy()
    return np.asarray(robot.base_T_flange(q_rad) @ mount_T_cam, dtype=np.float64)


@dataclass
class Cell:
    config: CellConfig
    arm: ArmDriver
    base: BaseDriver
    tool: TyingTool
    camera: RGBDCamera
    robot: RobotModel
    ik: IKSolver
    perception: Perception
    intrinsics: CameraIntrinsics
    mount: str  # "tool" or "base"
    mount_T_cam: F64
    q_survey: F64
    standoff_m: float
    world: Any = None  # drivers.sim.world.SimWorld when any device is simulated
    #: The pose stage given to `build_cell` (None: the fuzzy stage of `make_perception`).
    pose_stage: PoseStage | None = None
    _perceptions: list[Perception] = field(default_factory=list, repr=False)

    def perception_for(self, params: PerceptionParams) -> Perception:
        """The perception front end with a job's own `params`: the shared one when they
        are its own, else one built for them (same detector, its own pose stage), kept
        for the next job. The shared front end's parameters are never changed."""
        if params == self.perception.params:
            return self.perception
        for pipe in self._perceptions:
            if pipe.params == params:
                return pipe
        pipe = Perception(params, self.perception.detector)
        pipe.pose_stage = self.pose_stage if self.pose_stage is not None else FuzzyPoseStage()
        self._perceptions.append(pipe)
        return pipe

    def base_T_cam(self, q_rad: F64) -> F64:
        return mounted_base_T_cam(self.robot, self.mount, self.mount_T_cam, q_rad)

    def connect(self) -> None:
        for dev in (self.arm, self.base, self.tool, self.camera):
            dev.connect()

    def close(self) -> None:
        for dev in (self.arm, self.base, self.tool, self.camera):
            dev.close()

    def sleep_s(self, duration_s: float) -> None:
        """Sleep on the cell's clock (the sim clock when there is one)."""
        if self.world is not None:
            self.world.clock.sleep_s(duration_s)
        else:
            import time

            time.sleep(duration_s)

    def now_s(self) -> float:
        if self.world is not None:
            return float(self.world.clock.now_s())
        import time

        return time.monotonic()


def build_cell(
    config: CellConfig,
    *,
    intrinsics: CameraIntrinsics | None = None,
    start_pose: tuple[float, float, float] | None = None,
    q0_rad: F64 | None = None,
    pose_stage: PoseStage | None = None,
    cage_width_m: float | None = None,
) -> Cell:
    """Build (not connect) the cell. `intrinsics` overrides the camera's (tests use half
    resolution); `start_pose` is the simulated base's true (x, y, yaw) in the world and
    `q0_rad` its arm's joints (a restarted service restores them from the journal);
    `cage_width_m` sizes the simulated cage (`SIM_CAGE_WIDTH_M` by default: a bench sizes
    it to the job)."""
    from drivers.sim.clock import SimClock
    from drivers.sim.world import SimWorld

    intr = intrinsics if intrinsics is not None else camera_intrinsics(config)
    base_T_arm = np.asarray(config.robot.base_T_arm, dtype=np.float64)
    robot = RobotModel.ur(
        config.robot.model, tcp_offset_m=config.robot.tcp_offset_m, base_T_arm=base_T_arm
    )
    ik = IKSolver(robot)
    standoff = config.docking.standoff_m
    sv = config.survey
    if sv.q_rad is not None:
        q_survey = np.asarray(sv.q_rad, dtype=np.float64)
    else:
        q_survey = survey_q(robot, ik, standoff, sv.height_m, sv.tcp_distance_m)
    mount_T_cam = np.asarray(config.camera.mount_T_cam, dtype=np.float64)
    d = config.drivers
    world = None
    if any(s.type == "sim" for s in (d.arm, d.base, d.tool, d.camera)):
        from drivers.sim.cage import CageSpec
        from drivers.sim.scene import SceneSpec, build_scene

        rng = np.random.default_rng(config.sim.seed)
        site = config.sim.site
        if start_pose is None:
            start_pose = config.sim.start_pose
        if site is not None:
            from cell.sim_site import scene_spec

            spec = scene_spec(site)
            width = cage_width_m or config.sim.cage_width_m
            if width is not None:
                spec = replace(spec, cage=replace(spec.cage, width_m=width))
            if start_pose is None:
                start_pose = site_start_pose(site, standoff, config.survey.height_m)
        else:
            spec = SceneSpec(
                cage=CageSpec(
                    width_m=cage_width_m or config.sim.cage_width_m or SIM_CAGE_WIDTH_M,
                    height_m=1.2,
                ),
                cage_center_height_m=CAGE_CENTRE_HEIGHT_M,
            )
        if start_pose is None:
            dx, dy, yaw = START_OFFSET
            start_pose = (CAGE_DISTANCE_M - standoff + dx, dy, yaw)
        world_T_base = planar_T(*start_pose)
        q0 = q_survey if q0_rad is None else np.asarray(q0_rad, dtype=np.float64)
        # A board is placed for the camera it stands in front of: the start's survey view.
        world_T_cam0 = world_T_base @ mounted_base_T_cam(
            robot, config.camera.mount, mount_T_cam, q0
        )
        scene = build_scene(spec, rng, world_T_cam_hint=world_T_cam0, intrinsics_hint=intr)
        world = SimWorld(
            clock=SimClock(time_scale=config.sim.time_scale),
            rng=np.random.default_rng(config.sim.seed + 1),
            scene=scene,
            world_T_base=world_T_base,
            q0_rad=tuple(q0),
            base_T_flange_fn=robot.base_T_flange,
        )

    def deps(role: str) -> dict[str, Any]:
        spec = getattr(d, role)
        if spec.type != "sim":
            return {}
        out: dict[str, Any] = {"world": world}
        if role == "camera":
            out["render_fn"] = _render_fn(world, intr, config)
            out["flange_pose_fn"] = robot.base_T_flange
            out["intrinsics"] = intr
        return out

    def params(role: str) -> dict[str, Any]:
        spec = getattr(d, role)
        p = dict(spec.params)
        if role == "arm" and spec.type == "sim" and "limits" not in p:
            # The twin refuses what the real arm would: the model's own joint limits.
            lim = robot.limits
            p["limits"] = {
                "q_min_rad": [float(v) for v in lim.lower_rad],
                "q_max_rad": [float(v) for v in lim.upper_rad],
                "qd_max_rad_s": [float(v) for v in lim.velocity_rad_s],
            }
        if role == "camera" and spec.type == "sim":
            p.setdefault("mount", "flange" if config.camera.mount == "tool" else "base")
            p.setdefault("mount_T_cam", config.camera.mount_T_cam)
        return p

    arm = registry.create("arm", d.arm.type, params("arm"), **deps("arm"))
    flange_fn: Callable[[F64], F64]
    if d.camera.type == "sim" and d.arm.type != "sim":
        # A simulated camera on a real arm renders from the real arm's measured joints.
        def real_flange(_q: F64) -> F64:
            return np.asarray(robot.base_T_flange(arm.joint_state().q_rad), dtype=np.float64)

        flange_fn = real_flange
    else:
        flange_fn = robot.base_T_flange
    base = registry.create("base", d.base.type, params("base"), **deps("base"))
    tool = registry.create("tool", d.tool.type, params("tool"), **deps("tool"))
    cam_deps = deps("camera")
    if "flange_pose_fn" in cam_deps:
        cam_deps["flange_pose_fn"] = flange_fn
    camera = registry.create("camera", d.camera.type, params("camera"), **cam_deps)
    return Cell(
        config=config,
        arm=arm,
        base=base,
        tool=tool,
        camera=camera,
        robot=robot,
        ik=ik,
        perception=make_perception(config, pose_stage),
        intrinsics=intr,
        mount=config.camera.mount,
        mount_T_cam=mount_T_cam,
        q_survey=q_survey,
        standoff_m=standoff,
        world=world,
        pose_stage=pose_stage,
    )


def _render_fn(world: Any, intr: CameraIntrinsics, config: CellConfig) -> Any:
    from drivers.sim.render import render

    rng = np.random.default_rng(config.sim.seed + 2)
    site = config.sim.site
    noise, lighting, colour = None, None, "rgb"
    if site is not None:
        from cell.sim_site import depth_noise_and_colour
        from cell.sim_site import lighting as site_lighting

        noise, colour = depth_noise_and_colour(site)
        lighting = site_lighting(site)

    def fn(world_T_cam: F64, stamp_s: float) -> RGBDFrame:
        return render(
            world.scene,
            world_T_cam,
            intr,
            rng,
            noise=noise,
            lighting=lighting,
            stamp_s=stamp_s,
            with_gt=False,
            colour=colour,
        ).rgbd

    return fn
