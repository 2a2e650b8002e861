"""The job report: per-zone overlays and plan plots, and an MCAP recording (foxglove-sdk).

`JobRecorder` is handed to the service as its `on_zone` hook: at each zone it keeps the
frame, the perception result and the plan, and logs to `job.mcap`:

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

`plan_image` draws the joint trajectories with OpenCV (matplotlib is not a dependency).
"""

from __future__ import annotations

import json
import math
import threading
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from cell.jobs import ZoneOutcome
from cell.overlays import draw_axes, perception_overlay
from cell.sim_cell import Cell
from perception.bop import write_png

F64 = npt.NDArray[np.float64]
_GREY = (0.6, 0.6, 0.6, 1.0)
_MESH_COLOURS = {
    "bar_front": (0.72, 0.36, 0.18, 1.0),
    "bar_back": (0.45, 0.25, 0.15, 1.0),
    "ground": (0.5, 0.5, 0.48, 1.0),
    "wall": (0.75, 0.73, 0.7, 0.6),
    "board": (0.95, 0.95, 0.92, 1.0),
    "box": (0.3, 0.45, 0.7, 1.0),
}
_COLOURS = [
    (230, 25, 75),
    (60, 180, 75),
    (0, 130, 200),
    (245, 130, 48),
    (145, 30, 180),
    (70, 240, 240),
]


def plan_image(
    plan: Any, joint_names: tuple[str, ...], width: int = 1200, height: int = 700
) -> npt.NDArray[np.uint8]:
    """Joint positions over time, one colour per joint, tie dwells shaded (RGB)."""
    img = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 70, 220, 40, 60
    pw, ph = width - left - right, height - top - bottom
    cv2.rectangle(img, (left, top), (left + pw, top + ph), (0, 0, 0), 1)
    if not plan.segments:
        cv2.putText(
            img, "empty plan", (left + 20, top + 40), cv2.FONT_HERSHEY_SIMPLEX, 1.0, (0, 0, 0), 2
        )
        return img
    traj = plan.trajectory()
    t = traj.times_s()
    q = traj.q_rad
    t_max = max(float(t[-1]), 1e-6)
    q_min, q_max = float(q.min()) - 0.1, float(q.max()) + 0.1

    def px(tt: F64, qq: F64) -> npt.NDArray[np.int32]:
        x = left + tt / t_max * pw
        y = top + (q_max - qq) / (q_max - q_min) * ph
        return np.stack([x, y], axis=1).astype(np.int32)

    for s in plan.segments:
        if s.kind == "tie":
            x0 = int(left + s.start_s / t_max * pw)
            x1 = int(left + s.end_s / t_max * pw)
            cv2.rectangle(img, (x0, top + 1), (max(x1, x0 + 1), top + ph - 1), (225, 235, 255), -1)
    step = max(1, len(t) // 2000)
    for j in range(q.shape[1]):
        pts = px(t[::step], q[::step, j])
        cv2.polylines(
            img, [pts.reshape(-1, 1, 2)], False, _COLOURS[j % len(_COLOURS)], 2, cv2.LINE_AA
        )
        name = joint_names[j] if j < len(joint_names) else f"q{j}"
        cv2.putText(
            img,
            name,
            (left + pw + 12, top + 24 + 24 * j),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.55,
            _COLOURS[j % len(_COLOURS)],
            2,
            cv2.LINE_AA,
        )
    for k in range(6):
        v = q_min + (q_max - q_min) * k / 5
        y = int(top + (q_max - v) / (q_max - q_min) * ph)
        cv2.putText(
            img, f"{v:.1f}", (8, y + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA
        )
        x = int(left + pw * k / 5)
        cv2.putText(
            img,
            f"{t_max * k / 5:.0f}s",
            (x - 10, top + ph + 22),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.45,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    cv2.putText(
        img,
        f"joint positions (rad) vs time: {len(plan.tied)} ties, {len(plan.skipped)} skipped, {t_max:.1f} s (ties shaded)",
        (left, 26),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.6,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    return img


def _quat(R: F64) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return float(x), float(y), float(z), float(w)


class JobRecorder:
    """Collects the zones of one job for the report and records them to MCAP."""

    def __init__(self, out_dir: Path, cell: Cell, mcap: bool = True) -> None:
        self.out_dir = out_dir
        self.cell = cell
        self.zones: dict[int, dict[str, Any]] = {}
        self._lock = threading.Lock()
        self._writer: Any = None
        self._ch: dict[str, Any] = {}
        self.errors: list[str] = []
        self._last_base_t_s = -math.inf
        self.base_poses_recorded = 0
        if mcap:
            self._open_mcap(out_dir / "job.mcap")

    # -- MCAP ----------------------------------------------------------------------------

    def _open_mcap(self, path: Path) -> None:
        import foxglove
        from foxglove.channels import (
            CameraCalibrationChannel,
            FrameTransformsChannel,
            JointStatesChannel,
            PointCloudChannel,
            RawImageChannel,
            SceneUpdateChannel,
        )

        self._ctx = foxglove.Context()
        self._writer = foxglove.open_mcap(str(path), allow_overwrite=True, context=self._ctx)
        c = self._ctx
        self._ch = {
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
        if self.cell.world is not None and getattr(self.cell.world, "scene", None) is not None:
            self._log_scene(self.cell.world.scene, float(self.cell.now_s()) + 1.0)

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
                SceneEntity(timestamp=self._ts(t_s), frame_id="world", id=key, triangles=prims)
            )
        self._ch["scene"].log(SceneUpdate(entities=entities), log_time=int(t_s * 1e9))

    def on_base_motion(self, t_s: float) -> None:
        """Called by the job runner every control period while the base moves; logs the
        base pose at most every 0.1 s. Never raises."""
        if self._writer is None or t_s - self._last_base_t_s < 0.1:
            return
        self._last_base_t_s = t_s
        self.base_poses_recorded += 1
        from foxglove.messages import FrameTransforms

        try:
            world = self.cell.world
            if world is not None:
                tf = self._tf("world", "base", world.world_T_base, t_s + 1.0)
            else:
                tf = self._tf("odom", "base", self.cell.base.odometry().odom_T_base, t_s + 1.0)
            with self._lock:
                self._ch["tf"].log(
                    FrameTransforms(transforms=[tf]), log_time=int((t_s + 1.0) * 1e9)
                )
        except Exception as err:  # a report problem must not stop the base
            self.errors.append(f"base motion: {type(err).__name__}: {err}")

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    @staticmethod
    def _ts(t_s: float) -> Any:
        from foxglove.messages import Timestamp

        sec = int(math.floor(t_s))
        return Timestamp(sec, int(round((t_s - sec) * 1e9)) % 1_000_000_000)

    def _tf(self, parent: str, child: str, T: F64, t_s: float) -> Any:
        from foxglove.messages import FrameTransform, Quaternion, Vector3

        x, y, z, w = _quat(T[:3, :3])
        return FrameTransform(
            timestamp=self._ts(t_s),
            parent_frame_id=parent,
            child_frame_id=child,
            translation=Vector3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            rotation=Quaternion(x=x, y=y, z=z, w=w),
        )

    def _record(self, out: ZoneOutcome, world_T_base: F64 | None) -> None:
        from foxglove.messages import (
            CameraCalibration,
            FrameTransforms,
            JointState,
            JointStates,
            PackedElementField,
            PackedElementFieldNumericType,
            PointCloud,
            RawImage,
        )

        frame = out.frame
        t0 = float(frame.stamp_s) + 1.0  # MCAP log times must be positive: offset sim time
        ns = int(t0 * 1e9)
        ts = self._ts(t0)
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
        robot = self.cell.robot
        tfs = []
        if world_T_base is not None:
            tfs.append(self._tf("world", "base", world_T_base, t0))
        q = out.q_capture
        if q is not None:
            tfs.append(self._tf("base", "flange", robot.base_T_flange(q), t0))
            if self.cell.mount == "tool":
                tfs.append(self._tf("flange", "camera", self.cell.mount_T_cam, t0))
        if self.cell.mount == "base":
            tfs.append(self._tf("base", "camera", self.cell.mount_T_cam, t0))
        if out.base_T_cam is not None and out.perception is not None:
            for it in out.perception.intersections:
                if it.cam_T_obj is not None:
                    tfs.append(
                        self._tf(
                            "base",
                            f"zone{out.zone}/ix{it.order}",
                            out.base_T_cam @ it.cam_T_obj,
                            t0,
                        )
                    )
        ch["tf"].log(FrameTransforms(transforms=tfs), log_time=ns)
        plan = out.plan
        if plan is not None and plan.segments:
            ch["plan"].log(
                json.dumps(
                    {
                        "zone": out.zone,
                        "tied": list(plan.tied),
                        "skipped": [
                            {"intersection": s.intersection, "reason": s.reason}
                            for s in plan.skipped
                        ],
                        "segments": plan.timing(),
                    }
                ).encode(),
                log_time=ns,
            )
            traj = plan.trajectory()
            every = max(1, int(round(0.04 / traj.period_s)))
            names = list(robot.joint_names)
            times = traj.times_s()
            for k in range(0, traj.n_samples, every):
                tk = t0 + float(times[k])
                qk = traj.q_rad[k]
                ch["joints"].log(
                    JointStates(
                        timestamp=self._ts(tk),
                        joints=[
                            JointState(name=n, position=float(p))
                            for n, p in zip(names, qk, strict=True)
                        ],
                    ),
                    log_time=int(tk * 1e9),
                )
                ch["tf"].log(
                    FrameTransforms(
                        transforms=[self._tf("base", "flange", robot.base_T_flange(qk), tk)]
                    ),
                    log_time=int(tk * 1e9),
                )

    # -- the service hook ----------------------------------------------------------------

    def on_zone(self, job_id: str, out: ZoneOutcome) -> None:
        """Called by the job runner after planning each zone; never raises."""
        try:
            world = self.cell.world
            world_T_base = world.world_T_base if world is not None else None
            with self._lock:
                if out.frame is not None and out.perception is not None:
                    img = perception_overlay(out.frame, out.perception)
                    for it in out.perception.intersections:
                        if it.cam_T_obj is not None:
                            draw_axes(img, out.frame.intrinsics, it.cam_T_obj, 0.04)
                    write_png(self.out_dir / f"overlay_zone{out.zone}.png", img)
                if out.plan is not None:
                    write_png(
                        self.out_dir / f"plan_zone{out.zone}.png",
                        plan_image(out.plan, self.cell.robot.joint_names),
                    )
                self.zones[out.zone] = {
                    "job_id": job_id,
                    "perception": out.perception.to_json() if out.perception is not None else None,
                    "plan": None
                    if out.plan is None
                    else {
                        "duration_s": out.plan.duration_s,
                        "tied": list(out.plan.tied),
                        "skipped": [
                            {"intersection": s.intersection, "reason": s.reason}
                            for s in out.plan.skipped
                        ],
                        "by_kind_s": out.plan.duration_by_kind(),
                    },
                    "world_T_base": None if world_T_base is None else world_T_base.tolist(),
                }
                if self._writer is not None and out.frame is not None:
                    self._record(out, world_T_base)
        except Exception as err:  # a report problem must not fail the job
            import logging

            logging.getLogger(__name__).exception("report: zone %d", out.zone)
            self.errors.append(f"zone {out.zone}: {type(err).__name__}: {err}")
