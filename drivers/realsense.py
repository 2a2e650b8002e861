"""Intel RealSense (D4xx) RGB-D camera over pyrealsense2, depth aligned to colour.

pyrealsense2 belongs to the `cameras` extra and is imported only when the driver is built,
so this module imports (and its pure helpers are tested) without the SDK. The device-free
logic (intrinsics conversion, depth units, frame assembly) is in plain functions.

Frames are stamped with the host's monotonic clock on arrival, so `read(max_age_s)` ages
are meaningful to the process that reads them; the sensor's own timestamp domain varies
with the firmware's global-time setting.
"""

from __future__ import annotations

import importlib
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
    MissingExtraError,
    NoFrame,
    NotConnected,
    StaleFrame,
)
from drivers.interfaces import CameraStats, RGBDCamera
from perception.frames import CameraIntrinsics, RGBDFrame, depth_from_mm
from rebar_common.errors import FrameError

log = logging.getLogger(__name__)


def import_sdk(module: str, driver: str) -> Any:
    """Import an optional camera SDK, or raise the error that names the extra to install."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingExtraError(driver, module, "cameras") from None


@dataclass(frozen=True)
class RealSenseConfig:
    #: Device serial number; empty = the first device found.
    serial: str = ""
    width: int = 1280
    height: int = 720
    fps: int = 30
    timeout_s: float = 1.0
    #: The depth's minimum range (m) to tell perception; None = computed on connect from
    #: the device's baseline and depth focal length (`stereo_min_range_m`). Set it where
    #: the disparity shift is changed in advanced mode.
    min_range_m: float | None = None


#: Disparities a D4xx searches (px, at zero disparity shift): nearer than the depth where a
#: point's disparity exceeds it, the camera measures nothing.
D4XX_DISPARITY_SEARCH_PX = 126


def stereo_min_range_m(depth_fx_px: float, baseline_m: float, disparity_shift_px: int = 0) -> float:
    """A stereo camera's minimum range: the depth of the largest disparity it searches,
    focal length x baseline / (search range + shift) (Intel's MinZ; about 0.28 m for a D435
    at 1280 x 720, shorter at lower resolutions, in proportion)."""
    if not (depth_fx_px > 0 and baseline_m > 0 and disparity_shift_px >= 0):
        raise FrameError(
            f"stereo minimum range: focal length {depth_fx_px!r} px, baseline {baseline_m!r} m "
            f"and disparity shift {disparity_shift_px!r} px must be positive (the shift >= 0)"
        )
    return float(depth_fx_px * baseline_m / (D4XX_DISPARITY_SEARCH_PX + disparity_shift_px))


def device_min_range_m(rs: Any, sensor: Any, depth_fx_px: float) -> float | None:
    """A connected D4xx's minimum range from its depth sensor's stereo baseline option
    (mm) and the depth stream's focal length, or None (logged) where the firmware does not
    report a baseline. `rs` is the pyrealsense2 module."""
    option = getattr(getattr(rs, "option", None), "stereo_baseline", None)
    if option is None or not sensor.supports(option):
        log.warning(
            "RealSense: no stereo baseline reported; perception is not told the minimum "
            "range (set min_range_m in the camera config)"
        )
        return None
    baseline_m = abs(float(sensor.get_option(option))) / 1000.0
    return stereo_min_range_m(depth_fx_px, baseline_m)


def intrinsics_from_rs(rs_intrinsics: Any) -> CameraIntrinsics:
    """CameraIntrinsics from an `rs.intrinsics` (fields width, height, ppx, ppy, fx, fy)."""
    try:
        k = CameraIntrinsics(
            fx=float(rs_intrinsics.fx),
            fy=float(rs_intrinsics.fy),
            cx=float(rs_intrinsics.ppx),
            cy=float(rs_intrinsics.ppy),
            width=int(rs_intrinsics.width),
            height=int(rs_intrinsics.height),
        )
    except AttributeError as err:
        raise FrameError(f"RealSense intrinsics lack a field: {err}") from None
    coeffs = [float(c) for c in getattr(rs_intrinsics, "coeffs", [])]
    if any(abs(c) > 1e-9 for c in coeffs):
        # The aligned colour stream is near pinhole; perception assumes pinhole, so say so.
        log.warning("RealSense colour distortion %s ignored (pinhole model)", coeffs)
    return k


def depth_scale_mm_from_rs(depth_scale_m: float) -> float:
    """RealSense reports metres per depth unit (0.001 on D4xx by default); ours is mm/unit."""
    if not (depth_scale_m > 0 and np.isfinite(depth_scale_m)):
        raise FrameError(f"RealSense depth scale {depth_scale_m!r} m/unit: expected > 0")
    return float(depth_scale_m) * 1000.0


def assemble_frame(
    color_rgb: npt.NDArray[np.uint8],
    depth_raw: npt.NDArray[np.uint16],
    depth_scale_mm: float,
    intrinsics: CameraIntrinsics,
    stamp_s: float,
    frame_id: str = "camera",
    min_range_m: float | None = None,
) -> RGBDFrame:
    """An RGBDFrame from aligned SDK arrays: RGB8 colour and raw uint16 depth units."""
    color = np.asarray(color_rgb)
    depth = np.asarray(depth_raw)
    if depth.dtype != np.uint16:
        raise FrameError(f"raw depth has dtype {depth.dtype}: expected uint16 sensor units")
    return RGBDFrame(
        color=np.ascontiguousarray(color),
        depth_m=depth_from_mm(depth, depth_scale_mm),
        intrinsics=intrinsics,
        stamp_s=stamp_s,
        frame_id=frame_id,
        min_range_m=min_range_m,
    )


class RealSenseCamera(RGBDCamera):
    def __init__(self, config: RealSenseConfig) -> None:
        r = config.min_range_m
        if r is not None and not (np.isfinite(r) and r >= 0.0):
            raise DriverConfigError(
                f"RealSenseConfig.min_range_m={r!r}: expected metres >= 0, or none (from the device)"
            )
        self.config = config
        self._rs = import_sdk("pyrealsense2", "realsense")
        self._pipeline: Any = None
        self._align: Any = None
        self._intrinsics: CameraIntrinsics | None = None
        self._depth_scale_mm = 1.0
        self._min_range_m: float | None = None
        self._last_number: int | None = None
        self._stats = CameraStats()

    def connect(self) -> None:
        rs = self._rs
        c = self.config
        cfg = rs.config()
        if c.serial:
            cfg.enable_device(c.serial)
        cfg.enable_stream(rs.stream.depth, c.width, c.height, rs.format.z16, c.fps)
        cfg.enable_stream(rs.stream.color, c.width, c.height, rs.format.rgb8, c.fps)
        pipeline = rs.pipeline()
        try:
            profile = pipeline.start(cfg)
        except RuntimeError as err:
            raise ConnectionLost(
                f"RealSense {c.serial or '(first)'}: cannot start: {err}"
            ) from None
        sensor = profile.get_device().first_depth_sensor()
        self._depth_scale_mm = depth_scale_mm_from_rs(sensor.get_depth_scale())
        color_profile = profile.get_stream(rs.stream.color).as_video_stream_profile()
        self._intrinsics = intrinsics_from_rs(color_profile.get_intrinsics())
        self._min_range_m = c.min_range_m
        if self._min_range_m is None:
            depth_profile = profile.get_stream(rs.stream.depth).as_video_stream_profile()
            self._min_range_m = device_min_range_m(
                rs, sensor, float(depth_profile.get_intrinsics().fx)
            )
        self._align = rs.align(rs.stream.color)
        self._pipeline = pipeline

    @property
    def min_range_m(self) -> float | None:
        """The depth's minimum range (m) its frames carry; None before connect or where
        not known."""
        return self._min_range_m

    def close(self) -> None:
        pipeline, self._pipeline = self._pipeline, None
        if pipeline is not None:
            try:
                pipeline.stop()
            except RuntimeError as err:
                log.debug("RealSense stop: %s", err)

    @property
    def is_connected(self) -> bool:
        return self._pipeline is not None

    @property
    def intrinsics(self) -> CameraIntrinsics:
        if self._intrinsics is None:
            raise NotConnected("RealSense: intrinsics are known after connect()")
        return self._intrinsics

    def read(self, max_age_s: float, timeout_s: float | None = None) -> RGBDFrame:
        if self._pipeline is None:
            raise NotConnected("RealSense: not connected (call connect() first)")
        timeout = self.config.timeout_s if timeout_s is None else timeout_s
        ok, frames = self._pipeline.try_wait_for_frames(int(timeout * 1000))
        if not ok:
            raise NoFrame(f"RealSense: no frameset within {timeout:.3g} s")
        stamp_s = time.monotonic()
        aligned = self._align.process(frames)
        depth, color = aligned.get_depth_frame(), aligned.get_color_frame()
        if not depth or not color:
            raise NoFrame("RealSense: frameset without depth or colour")
        number = int(color.get_frame_number())
        if self._last_number is not None and number > self._last_number + 1:
            self._stats.dropped += number - self._last_number - 1
        self._last_number = number
        self._stats.received += 1
        try:
            frame = assemble_frame(
                np.asanyarray(color.get_data()),
                np.asanyarray(depth.get_data()),
                self._depth_scale_mm,
                self.intrinsics,
                stamp_s,
                min_range_m=self._min_range_m,
            )
        except FrameError as err:
            self._stats.decode_errors += 1
            raise CameraError(f"RealSense frame is invalid: {err}") from None
        age_s = time.monotonic() - frame.stamp_s
        if age_s > max_age_s:
            self._stats.stale_reads += 1
            raise StaleFrame(f"RealSense frame is {age_s:.3f} s old", age_s=age_s)
        return frame

    def stats(self) -> CameraStats:
        s = self._stats
        return CameraStats(s.received, s.dropped, s.late, s.decode_errors, s.stale_reads)
