"""The RGB-D camera twin: renders the scene from the true pose of its mount, at its frame
period, with latency, freezes and dropped frames to inject; and a stand-in renderer."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from drivers.errors import DriverConfigError, NoFrame, NotConnected, StaleFrame
from drivers.interfaces import CameraStats, RGBDCamera
from drivers.sim.twins.lifecycle import SimLink
from drivers.sim.world import FlangePoseFn, SimWorld
from perception.frames import CameraIntrinsics, RGBDFrame

FloatArray = npt.NDArray[np.float64]
#: Renders the scene: (world_T_cam 4x4, stamp_s) -> RGBDFrame.
RenderFn = Callable[[FloatArray, float], RGBDFrame]

_IDENTITY = ((1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0))


@dataclass(frozen=True)
class SimCameraConfig:
    name: str = "camera"
    #: What the camera is fixed to: the mobile base, or the arm flange (eye-in-hand).
    mount: Literal["base", "flange"] = "flange"
    #: Camera pose in the mount frame (base_T_cam or flange_T_cam).
    mount_T_cam: tuple[tuple[float, ...], ...] = _IDENTITY
    frame_period_s: float = 1.0 / 30.0
    #: Capture-to-delivery latency: a frame delivered at t was captured at t - latency_s.
    latency_s: float = 0.0
    timeout_s: float = 1.0


class SimCamera(SimLink, RGBDCamera):
    """Renders the scene from the current true pose of its mount.

    Frames exist at multiples of `frame_period_s`; reading twice within one period returns
    the same frame. The mount pose is sampled at read time (the twin keeps no pose history).
    """

    link_name = "sim camera"

    def __init__(
        self,
        config: SimCameraConfig,
        world: SimWorld,
        render_fn: RenderFn,
        flange_pose_fn: FlangePoseFn | None = None,
        intrinsics: CameraIntrinsics | None = None,
    ) -> None:
        mount_T_cam = np.asarray(config.mount_T_cam, dtype=np.float64)
        if mount_T_cam.shape != (4, 4) or not np.isfinite(mount_T_cam).all():
            raise DriverConfigError("SimCameraConfig.mount_T_cam: expected a 4x4 pose")
        if config.mount not in ("base", "flange"):
            raise DriverConfigError(f"SimCameraConfig.mount={config.mount!r}: base or flange")
        if not config.frame_period_s > 0:
            raise DriverConfigError("SimCameraConfig.frame_period_s must be positive")
        self.config = config
        self.world = world
        self.mount_T_cam = mount_T_cam
        self._render_fn = render_fn
        self._flange_pose_fn = flange_pose_fn
        self._intrinsics = intrinsics
        self._frozen = False
        self._dropped = False
        self._last: RGBDFrame | None = None
        self._stats = CameraStats()

    def inject_freeze(self, frozen: bool = True) -> None:
        """Stop producing new frames; the last one goes stale."""
        self._frozen = frozen

    def inject_no_frames(self, dropped: bool = True) -> None:
        """Produce no frames at all."""
        self._dropped = dropped

    def world_T_cam(self) -> FloatArray:
        self.world.sync()
        if self.config.mount == "base":
            world_T_mount = self.world.world_T_base
        else:
            q = self.world.arm_state.q_rad
            if self._flange_pose_fn is not None:
                world_T_mount = self.world.world_T_base @ self._flange_pose_fn(q)
            else:
                world_T_mount = self.world.world_T_flange()
        return np.asarray(world_T_mount @ self.mount_T_cam, dtype=np.float64)

    def connect(self) -> None:
        super().connect()
        if self._intrinsics is None:
            self._intrinsics = self._render(self.world.clock.now_s()).intrinsics

    @property
    def intrinsics(self) -> CameraIntrinsics:
        if self._intrinsics is None:
            raise NotConnected("sim camera: intrinsics are known after connect()")
        return self._intrinsics

    def _render(self, stamp_s: float) -> RGBDFrame:
        frame = self._render_fn(self.world_T_cam(), stamp_s)
        if not isinstance(frame, RGBDFrame):
            raise DriverConfigError(
                f"sim camera render function returned {type(frame).__name__}, not RGBDFrame"
            )
        self._stats.received += 1
        return frame

    def _latest(self, now_s: float) -> RGBDFrame | None:
        if self._dropped:
            return None
        if self._frozen:
            return self._last
        period = self.config.frame_period_s
        capture_s = math.floor((now_s - self.config.latency_s) / period + 1e-9) * period
        if self._last is None or abs(self._last.stamp_s - capture_s) > 1e-9:
            self._last = self._render(capture_s)
        return self._last

    def read(self, max_age_s: float, timeout_s: float | None = None) -> RGBDFrame:
        self._check_link()
        clock = self.world.clock
        timeout = self.config.timeout_s if timeout_s is None else timeout_s
        deadline_s = clock.now_s() + timeout
        wall_deadline = time.monotonic() + clock.wall_timeout_s(timeout) + 0.1
        frame: RGBDFrame | None = None
        while True:
            now_s = clock.now_s()
            frame = self._latest(now_s)
            if frame is not None and now_s - frame.stamp_s <= max_age_s:
                return frame
            if now_s >= deadline_s or time.monotonic() > wall_deadline:
                break
            clock.sleep_s(min(self.config.frame_period_s, deadline_s - now_s))
        if frame is None:
            raise NoFrame(f"sim camera {self.config.name!r}: no frame within {timeout:.3g} s")
        self._stats.stale_reads += 1
        age_s = clock.now_s() - frame.stamp_s
        raise StaleFrame(
            f"sim camera {self.config.name!r}: newest frame is {age_s:.3f} s old "
            f"(max_age_s={max_age_s})",
            age_s=age_s,
        )

    def stats(self) -> CameraStats:
        return CameraStats(
            received=self._stats.received,
            dropped=self._stats.dropped,
            late=self._stats.late,
            decode_errors=self._stats.decode_errors,
            stale_reads=self._stats.stale_reads,
        )


def wall_render_fn(
    intrinsics: CameraIntrinsics, wall_x_m: float = 1.5, square_m: float = 0.1
) -> RenderFn:
    """A stand-in renderer: a checkered wall on the world plane x = `wall_x_m`.

    Enough geometry to close a loop (depth changes with the camera pose) without the scene
    renderer; pixels whose rays miss the wall get depth 0 (invalid).
    """
    rays_cam = intrinsics.ray_directions().reshape(-1, 3).astype(np.float64)

    def render(world_T_cam: FloatArray, stamp_s: float) -> RGBDFrame:
        R = world_T_cam[:3, :3]
        origin = world_T_cam[:3, 3]
        rays_world = rays_cam @ R.T
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (wall_x_m - origin[0]) / rays_world[:, 0]
        hit = np.isfinite(t) & (t > 0)
        depth = np.where(hit, t, 0.0).astype(np.float32)
        p = origin + rays_world * np.where(hit, t, 0.0)[:, None]
        checker = (np.floor(p[:, 1] / square_m) + np.floor(p[:, 2] / square_m)) % 2
        grey = np.where(hit, 80 + 120 * checker, 0).astype(np.uint8)
        shape = (intrinsics.height, intrinsics.width)
        color = np.repeat(grey.reshape(*shape, 1), 3, axis=2)
        return RGBDFrame(
            color=color,
            depth_m=depth.reshape(shape),
            intrinsics=intrinsics,
            stamp_s=stamp_s,
        )

    return render
