"""Frames and intrinsics: validation errors name the input; back-projection inverts projection."""

import numpy as np
import pytest

from perception.camera_presets import camera_preset
from perception.frames import (
    CameraIntrinsics,
    ImageShape,
    RGBDFrame,
    backproject,
    depth_from_mm,
    depth_to_mm_uint16,
)
from rebar_common.errors import CellError, FrameError

INTR = CameraIntrinsics(fx=500.0, fy=510.0, cx=320.0, cy=240.0, width=640, height=480)


def _frame(
    depth: np.ndarray, color: np.ndarray | None = None, intr: CameraIntrinsics = INTR
) -> RGBDFrame:
    if color is None:
        color = (
            np.zeros((*depth.shape[:2], 3), dtype=np.uint8)
            if depth.ndim >= 2
            else np.zeros((0, 0, 3), np.uint8)
        )
    return RGBDFrame(color=color, depth_m=depth, intrinsics=intr)


def test_intrinsics_validate_values():
    with pytest.raises(FrameError, match="fx"):
        CameraIntrinsics(fx=-1.0, fy=1.0, cx=1.0, cy=1.0, width=10, height=10)
    with pytest.raises(FrameError, match="fx=nan"):
        CameraIntrinsics(fx=float("nan"), fy=1.0, cx=1.0, cy=1.0, width=10, height=10)
    with pytest.raises(FrameError, match="principal point"):
        CameraIntrinsics(fx=1.0, fy=1.0, cx=50.0, cy=1.0, width=10, height=10)
    with pytest.raises(FrameError, match="width"):
        CameraIntrinsics(fx=1.0, fy=1.0, cx=1.0, cy=1.0, width=0, height=10)


def test_intrinsics_from_K_roundtrip_and_errors():
    k = INTR.K
    again = CameraIntrinsics.from_K(k.reshape(-1).tolist(), ImageShape(height=480, width=640))
    assert again == INTR
    with pytest.raises(FrameError, match="9"):
        CameraIntrinsics.from_K([1, 2, 3], ImageShape(480, 640))
    bad = k.copy()
    bad[2, 2] = 2.0
    with pytest.raises(FrameError, match="K="):
        CameraIntrinsics.from_K(bad, ImageShape(480, 640))


def test_frame_errors_are_typed_and_named():
    good = np.ones((480, 640), dtype=np.float32)
    with pytest.raises(FrameError, match="empty"):
        _frame(np.zeros((0, 0), dtype=np.float32))
    with pytest.raises(FrameError, match="dtype"):
        _frame(good.astype(np.float64))
    with pytest.raises(FrameError, match="millimetres"):
        _frame(good * 850.0)
    with pytest.raises(FrameError, match="aligned"):
        _frame(good, color=np.zeros((240, 320, 3), dtype=np.uint8))
    with pytest.raises(FrameError, match="intrinsics are for"):
        _frame(np.ones((240, 320), np.float32), intr=INTR)
    with pytest.raises(FrameError, match="color has dtype"):
        _frame(good, color=np.zeros((480, 640, 3), dtype=np.float32))
    with pytest.raises(FrameError, match=r"\(height, width, 3\)"):
        _frame(good, color=np.zeros((480, 640), dtype=np.uint8))
    for bad in (-0.1, float("nan"), float("inf"), "0.5", True):
        with pytest.raises(FrameError, match="min_range_m"):
            RGBDFrame(np.zeros((480, 640, 3), np.uint8), good, INTR, min_range_m=bad)
    assert RGBDFrame(np.zeros((480, 640, 3), np.uint8), good, INTR, min_range_m=0.5).min_range_m
    # Every frame error is a CellError and a ValueError, so the service catches one type.
    assert issubclass(FrameError, CellError) and issubclass(FrameError, ValueError)


def test_all_nan_depth_is_a_valid_frame_with_no_valid_pixels():
    f = _frame(np.full((480, 640), np.nan, dtype=np.float32))
    assert f.valid_fraction == 0.0
    pts, idx = f.points()
    assert pts.shape == (0, 3) and idx.shape == (0,)


def test_backprojection_inverts_projection(rng):
    intr = camera_preset("d435")
    depth = rng.uniform(0.4, 2.0, size=(intr.height, intr.width)).astype(np.float32)
    depth[::7, ::5] = 0.0
    pts, idx = backproject(depth, intr)
    assert len(pts) == int((depth > 0).sum())
    uv = intr.project(pts)
    v, u = np.divmod(idx, intr.width)
    np.testing.assert_allclose(uv[:, 0], u, atol=1e-6)
    np.testing.assert_allclose(uv[:, 1], v, atol=1e-6)
    np.testing.assert_allclose(pts[:, 2], depth.reshape(-1)[idx], rtol=1e-6)


def test_depth_unit_conversions():
    mm = np.array([[0, 1000, 65535]], dtype=np.uint16)
    m = depth_from_mm(mm, 0.1)
    np.testing.assert_allclose(m, [[0.0, 0.1, 6.5535]], rtol=1e-6)
    back = depth_to_mm_uint16(m, 0.1)
    np.testing.assert_array_equal(back, mm)
    # Out of range becomes invalid rather than wrapping around.
    assert depth_to_mm_uint16(np.array([[7.0]], np.float32), 0.1)[0, 0] == 0
    with pytest.raises(FrameError):
        depth_from_mm(mm, 0.0)
