"""The job's MCAP recording (foxglove-sdk), for Foxglove or any MCAP reader.

| topic                  | schema             | what                                         |
|------------------------|--------------------|----------------------------------------------|
| `/robot_description`   | std_msgs/msg/String| the arm's URDF (JSON `{"data": urdf}`), once:|
|                        | (JSON)             | Foxglove's 3D panel draws the arm from it    |
|                        |                    | and `/arm/joint_states`                      |
| `/camera/rgb`          | RawImage rgb8      | the frame the zone was perceived from        |
| `/camera/depth`        | RawImage 32FC1     | its depth (m)                                |
| `/camera/calibration`  | CameraCalibration  | pinhole intrinsics                           |
| `/camera/points`       | PointCloud         | the depth back-projected (every 4th pixel)   |
| `/perception/result`   | JSON               | what perception produced from that frame,    |
|                        | (PerceptionRecord) | with the parameters and detector it ran with |
|                        |                    | (`rebar-cell replay` re-runs and compares)   |
| `/tf`                  | FrameTransforms    | world->base, base->flange, flange->tcp,      |
|                        |                    | flange->camera (or base->camera), and        |
|                        |                    | world->zone<k>/ix<n> targets; along the plan |
| `/arm/joint_states`    | JointStates        | the planned joint trajectory (25 Hz)         |
| `/plan`                | JSON (TyingPlan)   | segment timing, tied and skipped             |
| `/tf` (base moves)     | FrameTransforms    | world->base (sim) or odom->base (real base)  |
|                        |                    | at 10 Hz while the base drives               |
| `/scene`               | SceneUpdate        | the simulated site as triangle meshes (sim)  |

Targets are logged in the fixed frame (`world` in the sim, `odom` on a real base), so they
stay on their crossings when the base moves on to the next zone.

Log times: a real cell logs real UTC (its monotonic clock plus the UTC offset taken when
the recording opens); the sim logs its clock from `SIM_EPOCH_S`, 2024-01-01T00:00:00Z, so a
dry run's timeline starts at a fixed, recognisable date instead of 1970. foxglove is
imported when a recording is opened.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import threading
import time
import types
import typing
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cell.assembly import Cell
from cell.jobs import ZoneOutcome
from cell.report.summary import skipped_json
from motion.plan import TyingPlan
from perception.frames import RGBDFrame

F64 = npt.NDArray[np.float64]

#: The sim's log times are its clock plus this: 2024-01-01T00:00:00Z (Unix seconds).
SIM_EPOCH_S = 1_704_067_200.0
#: The channel of what perception produced per recorded frame (`rebar-cell replay`).
PERCEPTION_TOPIC = "/perception/result"
#: At most one base pose per this while the base moves.
BASE_POSE_PERIOD_S = 0.1
#: The planned joint trajectory is logged at about this period.
JOINTS_PERIOD_S = 0.04
_GREY = (0.6, 0.6, 0.6, 1.0)
_MESH_COLOURS = {
    "bar_front": (0.72, 0.36, 0.18, 1.0),
    "bar_back": (0.45, 0.25, 0.15, 1.0),
    "ground": (0.5, 0.5, 0.48, 1.0),
    "wall": (0.75, 0.73, 0.7, 0.6),
    "board": (0.95, 0.95, 0.92, 1.0),
    "box": (0.3, 0.45, 0.7, 1.0),
}


#: JSON Schema of `/plan` messages: every field named, so a plot or table panel lists them.
PLAN_SCHEMA: dict[str, Any] = {
    "title": "TyingPlan",
    "type": "object",
    "properties": {
        "zone": {"type": "integer", "description": "work zone index"},
        "tied": {
            "type": "array",
            "items": {"type": "integer"},
            "description": "perception orders of the intersections the plan ties, in order",
        },
        "skipped": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "intersection": {"type": "integer"},
                    "reason": {"type": "string"},
                },
                "required": ["intersection", "reason"],
            },
        },
        "segments": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "kind": {"enum": ["transit", "approach", "tie", "retract"]},
                    "intersection": {"type": ["integer", "null"]},
                    "start_s": {"type": "number", "description": "from the plan start"},
                    "duration_s": {"type": "number"},
                },
                "required": ["kind", "intersection", "start_s", "duration_s"],
            },
        },
    },
    "required": ["zone", "tied", "skipped", "segments"],
}

#: JSON Schema of `/perception/result` messages (one per perceived zone frame).
PERCEPTION_SCHEMA: dict[str, Any] = {
    "title": "PerceptionRecord",
    "type": "object",
    "properties": {
        "zone": {"type": "integer"},
        "frame_stamp_ns": {
            "type": "integer",
            "description": "log time of the /camera/* messages of the frame",
        },
        "config": {
            "type": "object",
            "description": "PerceptionParams, detector and pose stage the result came from",
            "properties": {
                "params": {"type": "object"},
                "detector": {"type": "object"},
                "pose_stage": {"type": ["string", "null"]},
            },
        },
        "base_T_cam": {"type": ["array", "null"], "description": "4x4, rows"},
        "min_range_m": {
            "type": ["number", "null"],
            "description": "the frame's depth minimum range (RGBDFrame.min_range_m), m",
        },
        "result": {
            "type": "object",
            "description": "PerceptionResult.to_json(): plane, ordered intersections "
            "(order, box_xywh, score, center_px, cam_T_obj, pose), timings, diagnostics",
        },
    },
    "required": ["zone", "frame_stamp_ns", "config", "result"],
}

#: std_msgs/msg/String as JSON: the schema name Foxglove's 3D panel takes a URDF from on
#: a `/robot_description` topic.
ROBOT_DESCRIPTION_SCHEMA: dict[str, Any] = {
    "title": "std_msgs/msg/String",
    "type": "object",
    "properties": {"data": {"type": "string", "description": "URDF XML"}},
    "required": ["data"],
}


def robot_description(cell: Cell) -> str | None:
    """The arm's URDF for a viewer: the cell's UR model with each collision shape also as a
    visual, and without the URDF's `camera` link (the recording's `/tf` places the camera
    from the calibrated mount). None when the model is not a generated UR model."""
    from motion.robots.ur import ur_urdf

    robot = cell.robot
    text = getattr(robot, "urdf_text", None)
    if text is None:
        if robot.ur_type is None:
            return None
        rc = cell.config.robot
        text = ur_urdf(
            robot.ur_type,
            flange_T_tcp=robot.flange_T_tcp,
            base_T_arm=np.asarray(rc.base_T_arm, dtype=np.float64),
        )
    text = re.sub(
        r'\s*<joint name="camera_joint".*?</joint>\s*<link name="camera"\s*/>', "", text, flags=re.S
    )
    return re.sub(
        r"(\s*)<collision>(.*?)</collision>",
        lambda m: f"{m.group(1)}<visual>{m.group(2)}</visual>{m.group(0)}",
        text,
        flags=re.S,
    )


def _jsonable(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _from_jsonable(cls: Any, data: Any) -> Any:
    """A dataclass `cls` from `_jsonable` output (nested dataclasses, tuples restored)."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data or not f.init:
            continue
        v, hint = data[f.name], hints.get(f.name)
        origin = typing.get_origin(hint)
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        target = hint if dataclasses.is_dataclass(hint) else None
        if target is None and origin in (typing.Union, types.UnionType):
            target = next((a for a in args if dataclasses.is_dataclass(a)), None)
        if target is not None and isinstance(v, dict):
            v = _from_jsonable(target, v)
        elif isinstance(v, list) and (origin is tuple or isinstance(f.default, tuple)):
            v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        kwargs[f.name] = v
    return cls(**kwargs)


def perception_config(pipe: Any) -> dict[str, Any]:
    """How a `Perception` front end is configured, as JSON (`perception_from_config` inverts
    it): its `PerceptionParams`, detector (name, ONNX model path, parameters) and pose stage."""
    det = pipe.detector
    detector: dict[str, Any] = {"name": getattr(det, "name", type(det).__name__)}
    if getattr(det, "model_path", None) is not None:
        detector["model_path"] = str(det.model_path)
    if dataclasses.is_dataclass(getattr(det, "params", None)):
        detector["params"] = _jsonable(det.params)
    stage = pipe.pose_stage
    return {
        "params": _jsonable(pipe.params),
        "detector": detector,
        "pose_stage": None if stage is None else type(stage).__name__,
    }


def perception_from_config(config: dict[str, Any]) -> Any:
    """The `Perception` front end a recorded `perception_config` describes."""
    from perception.detect import GridDetector, OnnxDetector, OnnxParams
    from perception.grid_detector import GridParams
    from perception.pipeline import Perception, PerceptionParams
    from perception.pose.stages import FuzzyPoseStage

    params = _from_jsonable(PerceptionParams, config.get("params", {}))
    d = config.get("detector", {})
    det: Any
    if d.get("name") == "onnx":
        p = d.get("params")
        det = OnnxDetector(d["model_path"], _from_jsonable(OnnxParams, p) if p else None)
    else:
        p = d.get("params")
        det = GridDetector(_from_jsonable(GridParams, p) if p else None)
    stage = FuzzyPoseStage() if config.get("pose_stage") is not None else None
    return Perception(params, det, stage)


def _quat(R: F64) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return float(x), float(y), float(z), float(w)


def _ts(t_s: float) -> Any:
    from foxglove.messages import Timestamp

    sec = int(math.floor(t_s))
    return Timestamp(sec, int(round((t_s - sec) * 1e9)) % 1_000_000_000)


def _tf(parent: str, child: str, T: F64, t_s: float) -> Any:
    from foxglove.messages import FrameTransform, Quaternion, Vector3

    x, y, z, w = _quat(T[:3, :3])
    return FrameTransform(
        timestamp=_ts(t_s),
        parent_frame_id=parent,
        child_frame_id=child,
        translation=Vector3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
        rotation=Quaternion(x=x, y=y, z=z, w=w),
    )


class McapRecording:
    """`job.mcap` of one job: the site at the start, each zone's frame, poses and plan,
    and the base's path. Thread-safe; after `close` every call is a no-op."""

    def __init__(self, path: Path | None, cell: Cell, context: Any = None) -> None:
        """`path`: the MCAP file (None: no file). `context`: the foxglove `Context` whose
        channels it logs to (default a new one); every sink of that context (this MCAP
        writer, the live view's WebSocket server) gets the same messages."""
        import foxglove
        from foxglove.channels import (
            CameraCalibrationChannel,
            FrameTransformsChannel,
            JointStatesChannel,
            PointCloudChannel,
            RawImageChannel,
            SceneUpdateChannel,
        )

        self.cell = cell
        #: Cell clock -> log time (s): the sim epoch, or the UTC offset of the monotonic clock.
        self.t_base_s = SIM_EPOCH_S if cell.world is not None else time.time() - float(cell.now_s())
        self.base_poses_recorded = 0
        self._last_base_t_s = -math.inf
        self._lock = threading.Lock()
        self._ctx = context if context is not None else foxglove.Context()
        self._open = True
        self._writer: Any = (
            None
            if path is None
            else foxglove.open_mcap(str(path), allow_overwrite=True, context=self._ctx)
        )
        c = self._ctx
        self._ch: dict[str, Any] = {
            "rgb": RawImageChannel("/camera/rgb", context=c),
            "depth": RawImageChannel("/camera/depth", context=c),
            "calib": CameraCalibrationChannel("/camera/calibration", context=c),
            "points": PointCloudChannel("/camera/points", context=c),
            "tf": FrameTransformsChannel("/tf", context=c),
            "joints": JointStatesChannel("/arm/joint_states", context=c),
            "plan": foxglove.Channel(
                "/plan", schema=PLAN_SCHEMA, message_encoding="json", context=c
            ),
            "perception": foxglove.Channel(
                PERCEPTION_TOPIC,
                schema=PERCEPTION_SCHEMA,
                message_encoding="json",
                context=c,
            ),
            "robot": foxglove.Channel(
                "/robot_description",
                schema=foxglove.Schema(
                    name="std_msgs/msg/String",
                    encoding="jsonschema",
                    data=json.dumps(ROBOT_DESCRIPTION_SCHEMA).encode(),
                ),
                message_encoding="json",
                context=c,
            ),
            "scene": SceneUpdateChannel("/scene", context=c),
        }
        self.log_static()

    @property
    def context(self) -> Any:
        """The foxglove `Context` the channels belong to."""
        return self._ctx

    def log_static(self) -> None:
        """The URDF, the static frames and the simulated site, stamped now (at open, and
        again for a live viewer that subscribes later)."""
        cell = self.cell
        t_now = float(cell.now_s()) + self.t_base_s
        with self._lock:
            if not self._open:
                return
            self._log_robot(t_now)
            if cell.world is not None and getattr(cell.world, "scene", None) is not None:
                self._log_scene(cell.world.scene, t_now)

    def _log_robot(self, t_s: float) -> None:
        """The URDF on `/robot_description` and the static flange->tcp (and camera) frames."""
        from foxglove.messages import FrameTransforms

        urdf = robot_description(self.cell)
        ns = int(t_s * 1e9)
        if urdf is not None:
            self._ch["robot"].log(json.dumps({"data": urdf}).encode(), log_time=ns)
        self._ch["tf"].log(FrameTransforms(transforms=self._static_tfs(t_s)), log_time=ns)

    def _static_tfs(self, t_s: float) -> list[Any]:
        cell = self.cell
        tfs = [_tf("flange", "tcp", np.asarray(cell.robot.flange_T_tcp), t_s)]
        parent = "flange" if cell.mount == "tool" else "base"
        tfs.append(_tf(parent, "camera", np.asarray(cell.mount_T_cam), t_s))
        return tfs

    def close(self) -> None:
        with self._lock:
            self._open = False
            if self._writer is not None:
                self._writer.close()
                self._writer = None

    # -- the base's path -----------------------------------------------------------------

    def log_base_pose(self, t_s: float) -> None:
        """The base pose at cell time `t_s`, at most every `BASE_POSE_PERIOD_S`: world->base
        in the sim, odom->base on a real base. Raises what reading the pose raises."""
        if not self._open or t_s - self._last_base_t_s < BASE_POSE_PERIOD_S:
            return
        self._last_base_t_s = t_s
        self.base_poses_recorded += 1
        from foxglove.messages import FrameTransforms

        t = t_s + self.t_base_s
        world = self.cell.world
        if world is not None:
            tf = _tf("world", "base", world.world_T_base, t)
        else:
            tf = _tf("odom", "base", self.cell.base.odometry().odom_T_base, t)
        with self._lock:
            self._ch["tf"].log(FrameTransforms(transforms=[tf]), log_time=int(t * 1e9))

    # -- a zone ----------------------------------------------------------------------------

    def log_zone(self, out: ZoneOutcome, world_T_base: F64 | None) -> None:
        """The zone's frame (images, calibration, points), its transforms and its plan, all
        stamped with the frame's time."""
        with self._lock:
            if not self._open or out.frame is None:
                return
            t0 = float(out.frame.stamp_s) + self.t_base_s
            self._log_frame(out.frame, t0)
            self._log_perception(out, t0)
            self._log_transforms(out, world_T_base, t0)
            if out.plan is not None and out.plan.segments:
                self._log_plan(out.zone, out.plan, t0)

    def _log_frame(self, frame: RGBDFrame, t0: float) -> None:
        from foxglove.messages import (
            CameraCalibration,
            PackedElementField,
            PackedElementFieldNumericType,
            PointCloud,
            RawImage,
        )

        ns = int(t0 * 1e9)
        ts = _ts(t0)
        h, w = frame.depth_m.shape
        ch = self._ch
        ch["rgb"].log(
            RawImage(
                timestamp=ts,
                frame_id="camera",
                width=w,
                height=h,
                encoding="rgb8",
                step=3 * w,
                data=np.ascontiguousarray(frame.color).tobytes(),
            ),
            log_time=ns,
        )
        ch["depth"].log(
            RawImage(
                timestamp=ts,
                frame_id="camera",
                width=w,
                height=h,
                encoding="32FC1",
                step=4 * w,
                data=np.ascontiguousarray(frame.depth_m, dtype=np.float32).tobytes(),
            ),
            log_time=ns,
        )
        K = frame.intrinsics
        ch["calib"].log(
            CameraCalibration(
                timestamp=ts,
                frame_id="camera",
                width=w,
                height=h,
                distortion_model="plumb_bob",
                D=[0.0] * 5,
                K=[K.fx, 0.0, K.cx, 0.0, K.fy, K.cy, 0.0, 0.0, 1.0],
                R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                P=[K.fx, 0.0, K.cx, 0.0, 0.0, K.fy, K.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
            ),
            log_time=ns,
        )
        v, u = np.mgrid[0:h:4, 0:w:4]
        z = frame.depth_m[::4, ::4]
        ok = np.isfinite(z) & (z > 0)
        pts = np.stack(
            [(u[ok] - K.cx) / K.fx * z[ok], (v[ok] - K.cy) / K.fy * z[ok], z[ok]], axis=1
        ).astype(np.float32)
        F32 = PackedElementFieldNumericType.Float32
        ch["points"].log(
            PointCloud(
                timestamp=ts,
                frame_id="camera",
                point_stride=12,
                fields=[
                    PackedElementField(name=n, offset=4 * i, type=F32) for i, n in enumerate("xyz")
                ],
                data=pts.tobytes(),
            ),
            log_time=ns,
        )

    def _log_transforms(self, out: ZoneOutcome, world_T_base: F64 | None, t0: float) -> None:
        """world->base, base->flange at the capture, the camera mount and tcp, and the tie
        targets in the fixed frame (world, or odom on a real base), where they stay put
        when the base moves on."""
        from foxglove.messages import FrameTransforms

        cell = self.cell
        tfs = []
        fixed, fixed_T_base = "base", np.eye(4)
        if world_T_base is not None:
            fixed, fixed_T_base = "world", np.asarray(world_T_base, dtype=np.float64)
        else:
            try:
                odom_T_base = cell.base.odometry().odom_T_base
                fixed, fixed_T_base = "odom", np.asarray(odom_T_base, dtype=np.float64)
            except Exception:  # no odometry: the targets in the base frame, as a last resort
                pass
        if fixed != "base":
            tfs.append(_tf(fixed, "base", fixed_T_base, t0))
        q = out.q_capture
        if q is not None:
            tfs.append(_tf("base", "flange", cell.robot.base_T_flange(q), t0))
        tfs += self._static_tfs(t0)
        if out.base_T_cam is not None and out.perception is not None:
            for it in out.perception.intersections:
                if it.cam_T_obj is not None:
                    tfs.append(
                        _tf(
                            fixed,
                            f"zone{out.zone}/ix{it.order}",
                            fixed_T_base @ out.base_T_cam @ it.cam_T_obj,
                            t0,
                        )
                    )
        self._ch["tf"].log(FrameTransforms(transforms=tfs), log_time=int(t0 * 1e9))

    def _log_perception(self, out: ZoneOutcome, t0: float) -> None:
        """What perception produced from the zone's frame, and how it was configured."""
        if out.perception is None or out.frame is None:
            return
        rec = {
            "zone": out.zone,
            "frame_stamp_ns": int(t0 * 1e9),
            "config": perception_config(self.cell.perception),
            "base_T_cam": None if out.base_T_cam is None else np.asarray(out.base_T_cam).tolist(),
            # Not in the camera messages, and perception sizes the bars in front by it.
            "min_range_m": out.frame.min_range_m,
            "result": out.perception.to_json(),
        }
        self._ch["perception"].log(json.dumps(rec).encode(), log_time=int(t0 * 1e9))

    def _log_plan(self, zone: int, plan: TyingPlan, t0: float) -> None:
        """The plan's timing as JSON, then the joint trajectory and the flange along it."""
        from foxglove.messages import FrameTransforms, JointState, JointStates

        robot = self.cell.robot
        self._ch["plan"].log(
            json.dumps(
                {
                    "zone": zone,
                    "tied": list(plan.tied),
                    "skipped": skipped_json(plan.skipped),
                    "segments": plan.timing(),
                }
            ).encode(),
            log_time=int(t0 * 1e9),
        )
        traj = plan.trajectory()
        every = max(1, int(round(JOINTS_PERIOD_S / traj.period_s)))
        names = list(robot.joint_names)
        times = traj.times_s()
        for k in range(0, traj.n_samples, every):
            tk = t0 + float(times[k])
            qk = traj.q_rad[k]
            self._ch["joints"].log(
                JointStates(
                    timestamp=_ts(tk),
                    joints=[
                        JointState(name=n, position=float(p))
                        for n, p in zip(names, qk, strict=True)
                    ],
                ),
                log_time=int(tk * 1e9),
            )
            self._ch["tf"].log(
                FrameTransforms(transforms=[_tf("base", "flange", robot.base_T_flange(qk), tk)]),
                log_time=int(tk * 1e9),
            )

    # -- the site ----------------------------------------------------------------------------

    def _log_scene(self, scene: Any, t_s: float) -> None:
        """The simulated site, one entity per kind of mesh, in the world frame."""
        from foxglove.messages import (
            Color,
            Point3,
            SceneEntity,
            SceneUpdate,
            TriangleListPrimitive,
        )

        groups: dict[str, list[Any]] = {}
        for m in scene.meshes:
            key = f"{m.kind}_{m.layer}" if m.layer else str(m.kind)
            groups.setdefault(key, []).append(m)
        entities = []
        for key, meshes in sorted(groups.items()):
            r, g, b, a = _MESH_COLOURS.get(key.split("_")[0] if "bar" not in key else key, _GREY)
            prims = []
            for m in meshes:
                v = np.asarray(m.vertices_w, dtype=np.float64)
                prims.append(
                    TriangleListPrimitive(
                        points=[Point3(x=float(x), y=float(y), z=float(z)) for x, y, z in v],
                        color=Color(r=r, g=g, b=b, a=a),
                        indices=[int(i) for i in np.asarray(m.triangles).reshape(-1)],
                    )
                )
            entities.append(
                SceneEntity(timestamp=_ts(t_s), frame_id="world", id=key, triangles=prims)
            )
        self._ch["scene"].log(SceneUpdate(entities=entities), log_time=int(t_s * 1e9))
