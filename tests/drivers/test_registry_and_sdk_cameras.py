"""Driver registry and the device-free logic of the RealSense and Azure Kinect drivers."""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
import pytest

from drivers import kinect, realsense, registry
from drivers.errors import DriverConfigError, MissingExtraError
from drivers.interfaces import BaseLimits
from drivers.sim.twins import SimBase, SimBaseConfig
from drivers.sim.world import SimWorld
from perception.frames import ImageShape
from rebar_common.errors import ConfigError, DriverError, FrameError

SDK_MISSING = importlib.util.find_spec("pyrealsense2") is None


def test_every_role_has_a_sim_driver() -> None:
    for role in registry.ROLES:
        assert "sim" in registry.names(role)
    assert {"serial"} <= set(registry.names("base")) & set(registry.names("tool"))
    assert {"realsense", "kinect", "zenoh"} <= set(registry.names("camera"))


def test_every_entry_resolves() -> None:
    for role in registry.ROLES:
        for name in registry.names(role):
            entry = registry.lookup(role, name)
            assert entry.driver_class().role == role
            assert entry.config_class()() is not None


def test_create_builds_a_typed_config(world: SimWorld) -> None:
    drv = registry.create(
        "base",
        "sim",
        {"watchdog_timeout_s": 1, "limits": {"v_max_mps": 0.2, "strict": True}},
        world=world,
    )
    assert isinstance(drv, SimBase)
    assert drv.config == SimBaseConfig(
        watchdog_timeout_s=1.0, limits=BaseLimits(v_max_mps=0.2, strict=True)
    )


def test_config_errors_name_the_key() -> None:
    with pytest.raises(DriverConfigError, match="unknown key"):
        registry.make_config(SimBaseConfig, {"watchdog": 1.0})
    with pytest.raises(DriverConfigError, match="watchdog_timeout_s"):
        registry.make_config(SimBaseConfig, {"watchdog_timeout_s": "fast"})
    with pytest.raises(ConfigError, match="unknown base driver"):
        registry.lookup("base", "teleport")
    with pytest.raises(ConfigError, match="role"):
        registry.lookup("gripper", "sim")


def test_third_party_registration() -> None:
    registry.register(
        "arm", "test_arm", "drivers.sim.twins:SimArm", "drivers.sim.twins:SimArmConfig"
    )
    assert "test_arm" in registry.names("arm")


@pytest.mark.skipif(not SDK_MISSING, reason="the cameras extra is installed")
@pytest.mark.parametrize("name", ["realsense", "kinect"])
def test_sdk_cameras_without_the_extra_name_it(name: str) -> None:
    with pytest.raises(MissingExtraError, match=r"rebar-cell\[cameras\]") as info:
        registry.create("camera", name)
    assert isinstance(info.value, DriverError)


# ---------------------------------------------------------------------------------------------
# RealSense, with SDK-like fakes
# ---------------------------------------------------------------------------------------------


@dataclass
class FakeRsIntrinsics:
    width: int = 640
    height: int = 480
    ppx: float = 321.5
    ppy: float = 239.0
    fx: float = 615.0
    fy: float = 616.0
    coeffs: list[float] = field(default_factory=lambda: [0.0] * 5)


def test_realsense_intrinsics_conversion() -> None:
    k = realsense.intrinsics_from_rs(FakeRsIntrinsics())
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (615.0, 616.0, 321.5, 239.0, 640, 480)
    with pytest.raises(FrameError):
        realsense.intrinsics_from_rs(SimpleNamespace(width=640))


def test_realsense_depth_units_and_frame_assembly() -> None:
    k = realsense.intrinsics_from_rs(FakeRsIntrinsics(width=8, height=6, ppx=4.0, ppy=3.0))
    scale_mm = realsense.depth_scale_mm_from_rs(0.001)
    assert scale_mm == pytest.approx(1.0)
    raw = np.full((6, 8), 1500, np.uint16)
    raw[0, 0] = 0
    frame = realsense.assemble_frame(np.zeros((6, 8, 3), np.uint8), raw, scale_mm, k, 3.0)
    assert frame.depth_m[1, 1] == pytest.approx(1.5)
    assert not frame.valid[0, 0]
    # A D405-style 0.1 mm unit.
    frame = realsense.assemble_frame(
        np.zeros((6, 8, 3), np.uint8), raw, realsense.depth_scale_mm_from_rs(0.0001), k, 3.0
    )
    assert frame.depth_m[1, 1] == pytest.approx(0.15)
    with pytest.raises(FrameError):
        realsense.depth_scale_mm_from_rs(0.0)
    with pytest.raises(FrameError, match="uint16"):
        realsense.assemble_frame(np.zeros((6, 8, 3), np.uint8), raw.astype(np.float32), 1.0, k, 0.0)
    with pytest.raises(FrameError):
        realsense.assemble_frame(np.zeros((5, 8, 3), np.uint8), raw, 1.0, k, 0.0)


def test_realsense_minimum_range_from_baseline_and_focal_length() -> None:
    """Intel's MinZ, focal length x baseline / 126 disparities: a D435 (50 mm) at 1280 x
    720 (depth fx ~ 640 px) 0.25 m, half that at 640 x 360; a disparity shift shortens it."""
    d435 = realsense.stereo_min_range_m(640.0, 0.050)
    assert d435 == pytest.approx(0.254, abs=0.001)
    assert realsense.stereo_min_range_m(320.0, 0.050) == pytest.approx(d435 / 2)
    assert realsense.stereo_min_range_m(640.0, 0.050, disparity_shift_px=50) < d435
    for bad in ((0.0, 0.05, 0), (640.0, -0.05, 0), (640.0, 0.05, -1)):
        with pytest.raises(FrameError, match="stereo minimum range"):
            realsense.stereo_min_range_m(*bad)

    class Sensor:
        def __init__(self, baseline_mm: float | None) -> None:
            self.baseline_mm = baseline_mm

        def supports(self, option: object) -> bool:
            return self.baseline_mm is not None

        def get_option(self, option: object) -> float:
            assert self.baseline_mm is not None
            return self.baseline_mm

    rs = SimpleNamespace(option=SimpleNamespace(stereo_baseline="stereo_baseline"))
    # librealsense reports the baseline as a signed distance (mm) on some firmware.
    assert realsense.device_min_range_m(rs, Sensor(-50.0), 640.0) == pytest.approx(d435)
    assert realsense.device_min_range_m(rs, Sensor(None), 640.0) is None
    old_sdk = SimpleNamespace(option=SimpleNamespace())
    assert realsense.device_min_range_m(old_sdk, Sensor(50.0), 640.0) is None
    k = realsense.intrinsics_from_rs(FakeRsIntrinsics(width=8, height=6, ppx=4.0, ppy=3.0))
    raw = np.full((6, 8), 1500, np.uint16)
    frame = realsense.assemble_frame(np.zeros((6, 8, 3), np.uint8), raw, 1.0, k, 0.0)
    assert frame.min_range_m is None
    frame = realsense.assemble_frame(
        np.zeros((6, 8, 3), np.uint8), raw, 1.0, k, 0.0, min_range_m=d435
    )
    assert frame.min_range_m == d435


# ---------------------------------------------------------------------------------------------
# Azure Kinect, with SDK-like fakes
# ---------------------------------------------------------------------------------------------


def test_kinect_intrinsics_from_the_camera_matrix() -> None:
    K = np.array([[605.0, 0.0, 638.0], [0.0, 604.0, 366.0], [0.0, 0.0, 1.0]])
    k = kinect.intrinsics_from_k4a(K, ImageShape(height=720, width=1280))
    assert (k.fx, k.cy, k.width, k.height) == (605.0, 366.0, 1280, 720)


def test_kinect_frame_assembly_converts_bgra_and_millimetres() -> None:
    K = np.array([[10.0, 0.0, 4.0], [0.0, 10.0, 3.0], [0.0, 0.0, 1.0]])
    k = kinect.intrinsics_from_k4a(K, ImageShape(6, 8))
    bgra = np.zeros((6, 8, 4), np.uint8)
    bgra[..., 0] = 255  # blue
    bgra[..., 3] = 128  # alpha
    depth = np.full((6, 8), 800, np.uint16)
    frame = kinect.assemble_frame(bgra, depth, k, 1.0)
    assert frame.color[0, 0].tolist() == [0, 0, 255]
    assert frame.depth_m[0, 0] == pytest.approx(0.8)
    with pytest.raises(FrameError):
        kinect.assemble_frame(bgra[..., 0], depth, k, 1.0)


def test_kinect_rejects_unknown_resolution() -> None:
    with pytest.raises(DriverConfigError):
        kinect.KinectCamera(kinect.KinectConfig(color_height=480))


def test_kinect_depth_modes_name_their_minimum_range() -> None:
    assert kinect.DEPTH_MODE_MIN_RANGE_M[kinect.KinectConfig().depth_mode] == 0.5
    assert kinect.DEPTH_MODE_MIN_RANGE_M["WFOV_2X2BINNED"] == 0.25
    with pytest.raises(DriverConfigError, match="depth_mode='NFOV'"):
        kinect.KinectCamera(kinect.KinectConfig(depth_mode="NFOV"))
    k = kinect.intrinsics_from_k4a(
        np.array([[600, 0, 4], [0, 600, 3], [0, 0, 1.0]]), ImageShape(6, 8)
    )
    bgra = np.zeros((6, 8, 4), np.uint8)
    frame = kinect.assemble_frame(bgra, np.full((6, 8), 800, np.uint16), k, 1.0, min_range_m=0.5)
    assert frame.min_range_m == 0.5
