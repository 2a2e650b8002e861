"""Nominal pinhole intrinsics of the RGB-D cameras the cell is used with.

Values are typical factory calibrations, good enough for simulation and as defaults; a
real cell reads its intrinsics from the device or from its config.
"""

from __future__ import annotations

from perception.frames import CameraIntrinsics

CAMERA_PRESETS: dict[str, CameraIntrinsics] = {
    # Intel RealSense D435/D435i, depth aligned to the 1280x720 colour stream (HFOV ~69 deg).
    "d435": CameraIntrinsics(fx=910.0, fy=910.0, cx=640.0, cy=360.0, width=1280, height=720),
    # Azure Kinect DK, NFOV unbinned depth mode (640x576, ~75x65 deg).
    "kinect_nfov": CameraIntrinsics(fx=504.0, fy=504.0, cx=320.0, cy=288.0, width=640, height=576),
    # Time-of-flight, depth only (no colour stream registered to the depth):
    # Kinect v2 class, 512x424, ~70.6x60 deg.
    "tof_512x424": CameraIntrinsics(fx=365.0, fy=365.0, cx=256.0, cy=212.0, width=512, height=424),
    # Azure Kinect class NFOV unbinned, 640x576, ~75x65 deg (undistorted).
    "tof_640x576": CameraIntrinsics(fx=504.0, fy=504.0, cx=320.0, cy=288.0, width=640, height=576),
}

#: Presets of depth-only cameras: their frames carry a grey amplitude image or zeros.
DEPTH_ONLY_CAMERAS = frozenset({"tof_512x424", "tof_640x576"})


def camera_preset(name: str) -> CameraIntrinsics:
    """Intrinsics by preset name; KeyError lists the known names."""
    try:
        return CAMERA_PRESETS[name]
    except KeyError:
        raise KeyError(
            f"unknown camera preset {name!r}: expected one of {sorted(CAMERA_PRESETS)}"
        ) from None
