"""The job's MCAP recording (foxglove-sdk), for Foxglove or any MCAP reader.

| topic                 | schema            | what                                        |
|-----------------------|-------------------|---------------------------------------------|
| `/camera/rgb`         | RawImage rgb8     | the frame the zone was perceived from       |
| `/camera/depth`       | RawImage 32FC1    | its depth (m)                               |
| `/camera/calibration` | CameraCalibration | pinhole intrinsics                          |
| `/camera/points`      | PointCloud        | the depth back-projected (every 4th pixel)  |
| `/tf`                 | FrameTransforms   | world->base, base->flange, flange->camera,  |
|                       |                   | base->tie targets; along the plan           |
| `/arm/joint_states`   | JointStates       | the planned joint trajectory (25 Hz)        |
| `/plan`               | JSON              | segment timing, tied and skipped            |
| `/tf` (base moves)    | FrameTransforms   | world->base (sim) or odom->base (real base) |
|                       |                   | at 10 Hz while the base drives              |
| `/scene`              | SceneUpdate       | the simulated site as triangle meshes (sim) |

Log times are the cell's clock plus 1 s (MCAP log times must be positive; the sim clock
starts at 0). foxglove is imported when a recording is opened.
"""

from __future__ import annotations

import json
import math
import threading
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

#: Log times and stamps are the cell's clock plus this (MCAP log times must be positive).
T_OFFSET_S = 1.0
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

    def __init__(self, path: Path, cell: Cell) -> None:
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
        self.base_poses_recorded = 0
        self._last_base_t_s = -math.inf
        self._lock = threading.Lock()
        self._ctx = foxglove.Context()
        self._writer: Any = foxglove.open_mcap(str(path), allow_overwrite=True, context=self._ctx)
        c = self._ctx
        self._ch: dict[str, Any] = {
            "rgb": RawImageChannel("/camera/rgb", context=c),
            "depth": RawImageChannel("/camera/depth", context=c),
            "calib": CameraCalibrationChannel("/camera/calibration", context=c),
            "points": PointCloudChannel("/camera/points", context=c),
            "tf": FrameTransformsChannel("/tf", context=c),
            "joints": JointStatesChannel("/arm/joint_states", context=c),
            "plan": foxglove.Channel(
                "/plan",
                schema={"type": "object", "title": "TyingPlan"},
                message_encoding="json",
                context=c,
            ),
            "scene": SceneUpdateChannel("/scene", context=c),
        }
        if cell.world is not None and getattr(cell.world, "scene", None) is not None:
            self._log_scene(cell.world.scene, float(cell.now_s()) + T_OFFSET_S)

    def close(self) -> None:
        with self._lock:
            if self._writer is not None:
                self._writer.close()
                self._writer = None

    # -- the base's path -----------------------------------------------------------------

    def log_base_pose(self, t_s: float) -> None:
        """The base pose at cell time `t_s`, at most every `BASE_POSE_PERIOD_S`: world->base
        in the sim, odom->base on a real base. Raises what reading the pose raises."""
        if self._writer is None or t_s - self._last_base_t_s < BASE_POSE_PERIOD_S:
            return
        self._last_base_t_s = t_s
        self.base_poses_recorded += 1
        from foxglove.messages import FrameTransforms

        t = t_s + T_OFFSET_S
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
            if self._writer is None or out.frame is None:
                return
            t0 = float(out.frame.stamp_s) + T_OFFSET_S
            self._log_frame(out.frame, t0)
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
        """world->base, base->flange at the capture, the camera mount, base->tie targets."""
        from foxglove.messages import FrameTransforms

        cell = self.cell
        tfs = []
        if world_T_base is not None:
            tfs.append(_tf("world", "base", world_T_base, t0))
        q = out.q_capture
        if q is not None:
            tfs.append(_tf("base", "flange", cell.robot.base_T_flange(q), t0))
            if cell.mount == "tool":
                tfs.append(_tf("flange", "camera", cell.mount_T_cam, t0))
        if cell.mount == "base":
            tfs.append(_tf("base", "camera", cell.mount_T_cam, t0))
        if out.base_T_cam is not None and out.perception is not None:
            for it in out.perception.intersections:
                if it.cam_T_obj is not None:
                    tfs.append(
                        _tf(
                            "base",
                            f"zone{out.zone}/ix{it.order}",
                            out.base_T_cam @ it.cam_T_obj,
                            t0,
                        )
                    )
        self._ch["tf"].log(FrameTransforms(transforms=tfs), log_time=int(t0 * 1e9))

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
