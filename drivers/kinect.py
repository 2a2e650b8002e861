"""Azure Kinect DK RGB-D camera over pyk4a, depth transformed into the colour camera.

pyk4a belongs to the `cameras` extra and is imported only when the driver is built. Frames
are stamped with the host's monotonic clock on arrival (the device timestamps count from
the camera's start, not in any host clock).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from drivers.errors import (
    CameraError,
    ConnectionLost,
    DriverConfigError,
    NoFrame,
    NotConnected,
    StaleFrame,
)
from drivers.interfaces import CameraStats, RGBDCamera
from drivers.realsense import import_sdk
from perception.frames import CameraIntrinsics, ImageShape, RGBDFrame, depth_from_mm
from rebar_common.errors import FrameError

log = logging.getLogger(__name__)

#: Colour resolutions of the Azure Kinect, by their pyk4a `ColorResolution` names.
COLOR_RESOLUTIONS = {
    720: "RES_720P",
    1080: "RES_1080P",
    1440: "RES_1440P",
    1536: "RES_1536P",
    2160: "RES_2160P",
    3072: "RES_3072P",
}


#: The depth's minimum range (m) in each depth mode (the Azure Kinect's hardware
#: specification: 0.5 m in the narrow modes, 0.25 m in the wide ones).
DEPTH_MODE_MIN_RANGE_M = {
    "NFOV_2X2BINNED": 0.5,
    "NFOV_UNBINNED": 0.5,
    "WFOV_2X2BINNED": 0.25,
    "WFOV_UNBINNED": 0.25,
}


@dataclass(frozen=True)
class KinectConfig:
    device_id: int = 0
    color_height: int = 720
    depth_mode: str = "NFOV_UNBINNED"
    fps: int = 30
    timeout_s: float = 1.0


def intrinsics_from_k4a(camera_matrix: npt.ArrayLike, shape: ImageShape) -> CameraIntrinsics:
    """CameraIntrinsics from the 3x3 matrix of `calibration.get_camera_matrix(COLOR)`."""
    return CameraIntrinsics.from_K(camera_matrix, shape)


def assemble_frame(
    color_bgra: npt.NDArray[np.uint8],
    depth_mm: npt.NDArray[np.uint16],
    intrinsics: CameraIntrinsics,
    stamp_s: float,
    frame_id: str = "camera",
    min_range_m: float | None = None,
) -> RGBDFrame:
    """An RGBDFrame from a capture's BGRA colour and its colour-aligned depth in mm."""
    color = np.asarray(color_bgra)
    if color.ndim != 3 or color.shape[2] not in (3, 4):
        raise FrameError(f"Kinect colour has shape {color.shape}: expected (height, width, 4)")
    depth = np.asarray(depth_mm)
    if depth.dtype != np.uint16:
        raise FrameError(f"Kinect depth has dtype {depth.dtype}: expected uint16 millimetres")
    rgb = np.ascontiguousarray(color[:, :, 2::-1])  # BGR(A) -> RGB, alpha dropped
    return RGBDFrame(
        color=rgb,
        depth_m=depth_from_mm(depth, 1.0),
        intrinsics=intrinsics,
        stamp_s=stamp_s,
        frame_id=frame_id,
        min_range_m=min_range_m,
    )


class KinectCamera(RGBDCamera):
    def __init__(self, config: KinectConfig) -> None:
        if config.color_height not in COLOR_RESOLUTIONS:
            raise DriverConfigError(
                f"KinectConfig.color_height={config.color_height}: expected one of "
                f"{sorted(COLOR_RESOLUTIONS)}"
            )
        if config.depth_mode not in DEPTH_MODE_MIN_RANGE_M:
            raise DriverConfigError(
                f"KinectConfig.depth_mode={config.depth_mode!r}: expected one of "
                f"{sorted(DEPTH_MODE_MIN_RANGE_M)}"
            )
        self.config = config
        self._k4a_mod = import_sdk("pyk4a", "kinect")
        self._device: Any = None
        self._intrinsics: CameraIntrinsics | None = None
        self._last_stamp_us: int | None = None
        self._stats = CameraStats()

    def connect(self) -> None:
        k = self._k4a_mod
        c = self.config
        cfg = k.Config(
            color_resolution=getattr(k.ColorResolution, COLOR_RESOLUTIONS[c.color_height]),
            depth_mode=getattr(k.DepthMode, c.depth_mode),
            camera_fps=getattr(k.FPS, f"FPS_{c.fps}"),
            color_format=k.ImageFormat.COLOR_BGRA32,
            synchronized_images_only=True,
        )
        device = k.PyK4A(cfg, device_id=c.device_id)
        try:
            device.start()
        except k.K4AException as err:
            raise ConnectionLost(f"Azure Kinect {c.device_id}: cannot start: {err}") from None
        self._device = device
        capture = self._capture(c.timeout_s)
        h, w = capture.color.shape[:2]
        matrix = device.calibration.get_camera_matrix(k.CalibrationType.COLOR)
        self._intrinsics = intrinsics_from_k4a(matrix, ImageShape(h, w))

    def close(self) -> None:
        device, self._device = self._device, None
        if device is not None:
            try:
                device.stop()
            except Exception as err:
                log.debug("Azure Kinect stop: %s", err)

    @property
    def is_connected(self) -> bool:
        return self._device is not None

    @property
    def intrinsics(self) -> CameraIntrinsics:
        if self._intrinsics is None:
            raise NotConnected("Azure Kinect: intrinsics are known after connect()")
        return self._intrinsics

    def _capture(self, timeout_s: float) -> Any:
        k = self._k4a_mod
        try:
            return self._device.get_capture(timeout=int(timeout_s * 1000))
        except k.K4ATimeoutException:
            raise NoFrame(f"Azure Kinect: no capture within {timeout_s:.3g} s") from None
        except k.K4AException as err:
            raise ConnectionLost(f"Azure Kinect: capture failed: {err}") from None

    def read(self, max_age_s: float, timeout_s: float | None = None) -> RGBDFrame:
        if self._device is None:
            raise NotConnected("Azure Kinect: not connected (call connect() first)")
        capture = self._capture(self.config.timeout_s if timeout_s is None else timeout_s)
        stamp_s = time.monotonic()
        color, depth = capture.color, capture.transformed_depth
        if color is None or depth is None:
            raise NoFrame("Azure Kinect: capture without colour or depth")
        stamp_us = int(capture.color_timestamp_usec)
        period_us = 1e6 / self.config.fps
        if self._last_stamp_us is not None:
            missed = round((stamp_us - self._last_stamp_us) / period_us) - 1
            self._stats.dropped += max(0, missed)
        self._last_stamp_us = stamp_us
        self._stats.received += 1
        try:
            frame = assemble_frame(
                color,
                depth,
                self.intrinsics,
                stamp_s,
                min_range_m=DEPTH_MODE_MIN_RANGE_M[self.config.depth_mode],
            )
        except FrameError as err:
            self._stats.decode_errors += 1
            raise CameraError(f"Azure Kinect frame is invalid: {err}") from None
        age_s = time.monotonic() - frame.stamp_s
        if age_s > max_age_s:
            self._stats.stale_reads += 1
            raise StaleFrame(f"Azure Kinect frame is {age_s:.3f} s old", age_s=age_s)
        return frame

    def stats(self) -> CameraStats:
        s = self._stats
        return CameraStats(s.received, s.dropped, s.late, s.decode_errors, s.stale_reads)
