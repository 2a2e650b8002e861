"""RealSenseCamera and KinectCamera driven end to end by fake SDK modules (no device, no SDK).

The fakes mimic only the calls the drivers make, so these tests pin the drivers' use of the
SDKs: stream setup, alignment, units, frame numbering, timeouts and typed errors.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from types import ModuleType, SimpleNamespace
from typing import Any, ClassVar

import numpy as np
import pytest

from drivers import registry
from drivers.errors import ConnectionLost, DriverConfigError, NoFrame, NotConnected
from drivers.kinect import KinectCamera, KinectConfig
from drivers.realsense import RealSenseCamera, RealSenseConfig

H, W = 6, 8


# ---------------------------------------------------------------------------------------------
# pyrealsense2
# ---------------------------------------------------------------------------------------------


class _RsFrame:
    def __init__(self, data: np.ndarray, number: int) -> None:
        self._data, self._number = data, number

    def get_data(self) -> np.ndarray:
        return self._data

    def get_frame_number(self) -> int:
        return self._number

    def __bool__(self) -> bool:
        return True


class _RsPipeline:
    numbers: ClassVar[list[int]] = []
    fail_start = False

    def start(self, cfg: Any) -> Any:
        if _RsPipeline.fail_start:
            raise RuntimeError("No device connected")
        self.cfg = cfg
        intr = SimpleNamespace(
            width=W, height=H, ppx=4.0, ppy=3.0, fx=10.0, fy=10.0, coeffs=[0.0] * 5
        )
        # A D435's 50 mm baseline, reported in mm as librealsense's stereo_baseline.
        sensor = SimpleNamespace(
            get_depth_scale=lambda: 0.001,
            supports=lambda option: option == "stereo_baseline",
            get_option=lambda option: 50.0,
        )
        device = SimpleNamespace(first_depth_sensor=lambda: sensor)
        stream_profile = SimpleNamespace(
            as_video_stream_profile=lambda: SimpleNamespace(get_intrinsics=lambda: intr)
        )
        return SimpleNamespace(get_device=lambda: device, get_stream=lambda s: stream_profile)

    def try_wait_for_frames(self, timeout_ms: int) -> tuple[bool, Any]:
        if not _RsPipeline.numbers:
            return False, None
        n = _RsPipeline.numbers.pop(0)
        depth = _RsFrame(np.full((H, W), 2000, np.uint16), n)
        color = _RsFrame(np.zeros((H, W, 3), np.uint8), n)
        return True, SimpleNamespace(get_depth_frame=lambda: depth, get_color_frame=lambda: color)

    def stop(self) -> None:
        pass


class _RsConfig:
    def __init__(self) -> None:
        self.streams: list[tuple[Any, ...]] = []

    def enable_device(self, serial: str) -> None:
        self.serial = serial

    def enable_stream(self, *args: Any) -> None:
        self.streams.append(args)


@pytest.fixture
def fake_rs(monkeypatch: pytest.MonkeyPatch) -> Iterator[ModuleType]:
    rs = ModuleType("pyrealsense2")
    rs.stream = SimpleNamespace(depth="depth", color="color")  # type: ignore[attr-defined]
    rs.format = SimpleNamespace(z16="z16", rgb8="rgb8")  # type: ignore[attr-defined]
    rs.option = SimpleNamespace(stereo_baseline="stereo_baseline")  # type: ignore[attr-defined]
    rs.pipeline = _RsPipeline  # type: ignore[attr-defined]
    rs.config = _RsConfig  # type: ignore[attr-defined]
    rs.align = lambda stream: SimpleNamespace(process=lambda frames: frames)  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)
    _RsPipeline.numbers = []
    _RsPipeline.fail_start = False
    yield rs


def test_realsense_reads_aligned_frames_and_counts_drops(fake_rs: ModuleType) -> None:
    cam = RealSenseCamera(RealSenseConfig(width=W, height=H))
    with pytest.raises(NotConnected):
        cam.read(max_age_s=1.0)
    with cam:
        assert cam.intrinsics.shape == (H, W)
        _RsPipeline.numbers = [10, 11, 14]
        frames = [cam.read(max_age_s=1.0) for _ in range(3)]
        assert frames[0].depth_m[0, 0] == pytest.approx(2.0)
        # MinZ from the depth stream's focal length (10 px) and the 50 mm baseline.
        assert frames[0].min_range_m == pytest.approx(10.0 * 0.050 / 126)
        assert cam.stats().received == 3 and cam.stats().dropped == 2
        with pytest.raises(NoFrame):
            cam.read(max_age_s=1.0, timeout_s=0.01)


def test_realsense_minimum_range_from_the_config_or_not_known(
    fake_rs: ModuleType, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A configured range wins (a changed disparity shift); firmware without a baseline
    option leaves it not known (perception then sizes the bars in front as a D435's)."""
    _RsPipeline.numbers = [1, 2]
    with RealSenseCamera(RealSenseConfig(width=W, height=H, min_range_m=0.2)) as cam:
        assert cam.read(max_age_s=1.0).min_range_m == 0.2
    with pytest.raises(DriverConfigError, match=r"min_range_m=-0\.1"):
        RealSenseCamera(RealSenseConfig(min_range_m=-0.1))
    with pytest.raises(DriverConfigError, match="min_range_m='x': expected float"):
        registry.make_config(RealSenseConfig, {"min_range_m": "x"})
    assert registry.make_config(RealSenseConfig, {"min_range_m": None}).min_range_m is None
    assert registry.make_config(RealSenseConfig, {"min_range_m": 1}).min_range_m == 1.0
    monkeypatch.setattr(fake_rs, "option", SimpleNamespace())
    with RealSenseCamera(RealSenseConfig(width=W, height=H)) as cam:
        assert cam.min_range_m is None and cam.read(max_age_s=1.0).min_range_m is None


def test_realsense_without_a_device(fake_rs: ModuleType) -> None:
    _RsPipeline.fail_start = True
    with pytest.raises(ConnectionLost, match="cannot start"):
        RealSenseCamera(RealSenseConfig()).connect()


# ---------------------------------------------------------------------------------------------
# pyk4a
# ---------------------------------------------------------------------------------------------


class _K4AException(Exception):
    pass


class _K4ATimeout(_K4AException):
    pass


class _PyK4A:
    stamps_us: ClassVar[list[int]] = []

    def __init__(self, config: Any, device_id: int = 0) -> None:
        self.config = config
        self.calibration = SimpleNamespace(
            get_camera_matrix=lambda kind: np.array([[10.0, 0, 4.0], [0, 10.0, 3.0], [0, 0, 1]])
        )

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass

    def get_capture(self, timeout: int) -> Any:
        if not _PyK4A.stamps_us:
            raise _K4ATimeout("timeout")
        bgra = np.zeros((H, W, 4), np.uint8)
        bgra[..., 2] = 200  # red
        return SimpleNamespace(
            color=bgra,
            transformed_depth=np.full((H, W), 900, np.uint16),
            color_timestamp_usec=_PyK4A.stamps_us.pop(0),
        )


@pytest.fixture
def fake_k4a(monkeypatch: pytest.MonkeyPatch) -> Iterator[ModuleType]:
    k = ModuleType("pyk4a")
    names = SimpleNamespace(RES_720P="720p", NFOV_UNBINNED="nfov", FPS_30=30, COLOR_BGRA32="bgra")
    k.ColorResolution = k.DepthMode = k.FPS = k.ImageFormat = names  # type: ignore[attr-defined]
    k.CalibrationType = SimpleNamespace(COLOR="color")  # type: ignore[attr-defined]
    k.Config = lambda **kw: kw  # type: ignore[attr-defined]
    k.PyK4A = _PyK4A  # type: ignore[attr-defined]
    k.K4AException = _K4AException  # type: ignore[attr-defined]
    k.K4ATimeoutException = _K4ATimeout  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "pyk4a", k)
    yield k


def test_kinect_reads_frames_and_counts_drops(fake_k4a: ModuleType) -> None:
    period_us = 1_000_000 // 30
    _PyK4A.stamps_us = [0, period_us, 2 * period_us, 5 * period_us]
    with KinectCamera(KinectConfig()) as cam:  # connect consumes one capture for the size
        assert cam.intrinsics.shape == (H, W)
        frames = [cam.read(max_age_s=1.0) for _ in range(3)]
        assert frames[0].color[0, 0].tolist() == [200, 0, 0]
        assert frames[0].depth_m[0, 0] == pytest.approx(0.9)
        assert frames[0].min_range_m == 0.5  # NFOV_UNBINNED
        assert cam.stats().dropped == 2
        with pytest.raises(NoFrame):
            cam.read(max_age_s=1.0, timeout_s=0.01)
