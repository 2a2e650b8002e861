"""Camera intrinsics, RGB-D frames and back-projection.

Conventions (DESIGN §3): camera frame is OpenCV (x right, y down, z forward); depth is
float32 metres along the optical axis; an invalid depth pixel is 0.0 or NaN (consumer
sensors report 0). Shapes are always named `(height, width)`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from rebar_common.errors import FrameError

#: A valid median depth above this (in "metres") almost surely means millimetres were passed.
MAX_PLAUSIBLE_MEDIAN_DEPTH_M = 20.0


class ImageShape(NamedTuple):
    """Image size, always in (height, width) order."""

    height: int
    width: int


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels for an image of `height` x `width` pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise FrameError(f"intrinsics {name}={value!r}: expected a finite number")
        if self.fx <= 0 or self.fy <= 0:
            raise FrameError(
                f"intrinsics fx={self.fx}, fy={self.fy}: expected positive focal lengths"
            )
        for name in ("width", "height"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value <= 0:
                raise FrameError(f"intrinsics {name}={value!r}: expected a positive integer")
        if not (0.0 <= self.cx <= self.width and 0.0 <= self.cy <= self.height):
            raise FrameError(
                f"intrinsics principal point ({self.cx}, {self.cy}) lies outside the "
                f"{self.width}x{self.height} image"
            )

    @property
    def shape(self) -> ImageShape:
        return ImageShape(height=int(self.height), width=int(self.width))

    @property
    def K(self) -> npt.NDArray[np.float64]:
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @classmethod
    def from_K(cls, K: npt.ArrayLike, shape: ImageShape) -> CameraIntrinsics:
        """Build from a 3x3 camera matrix (or its 9 row-major values, as BOP's `cam_K`)."""
        k = np.asarray(K, dtype=np.float64)
        if k.size != 9:
            raise FrameError(f"camera matrix K has {k.size} values: expected 9 (3x3)")
        k = k.reshape(3, 3)
        if not np.allclose(k[2], [0.0, 0.0, 1.0]) or k[0, 1] != 0.0 or k[1, 0] != 0.0:
            raise FrameError(
                f"camera matrix K={k.tolist()}: expected [[fx,0,cx],[0,fy,cy],[0,0,1]]"
            )
        return cls(
            fx=float(k[0, 0]),
            fy=float(k[1, 1]),
            cx=float(k[0, 2]),
            cy=float(k[1, 2]),
            width=int(shape.width),
            height=int(shape.height),
        )

    def scaled(self, factor: float) -> CameraIntrinsics:
        """Intrinsics of the same camera at `factor` times the resolution."""
        return CameraIntrinsics(
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=self.cx * factor,
            cy=self.cy * factor,
            width=round(self.width * factor),
            height=round(self.height * factor),
        )

    def project(self, points_cam: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Project (N, 3) camera-frame points to (N, 2) pixel coordinates (u, v)."""
        p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx * p[:, 0] / z + self.cx
            v = self.fy * p[:, 1] / z + self.cy
        return np.stack([u, v], axis=1)

    def ray_directions(self) -> npt.NDArray[np.float32]:
        """Per-pixel ray directions (height, width, 3) with z = 1.

        OpenCV convention: pixel (u, v) has its centre at integer coordinates (u, v).
        """
        u = np.arange(self.width, dtype=np.float32)
        v = np.arange(self.height, dtype=np.float32)
        uu, vv = np.meshgrid(u, v)
        d = np.empty((self.height, self.width, 3), dtype=np.float32)
        d[..., 0] = (uu - self.cx) / self.fx
        d[..., 1] = (vv - self.cy) / self.fy
        d[..., 2] = 1.0
        return d


def valid_depth_mask(depth_m: npt.NDArray[np.floating]) -> npt.NDArray[np.bool_]:
    """Pixels with a usable depth: finite and positive."""
    with np.errstate(invalid="ignore"):
        return np.asarray(np.isfinite(depth_m) & (depth_m > 0.0), dtype=bool)


@dataclass(frozen=True)
class RGBDFrame:
    """One colour image with depth aligned to it.

    color: (height, width, 3) uint8 RGB. depth_m: (height, width) float32 metres, invalid
    pixels 0 or NaN. stamp_s: capture time in seconds (sensor or sim clock).
    """

    color: npt.NDArray[np.uint8]
    depth_m: npt.NDArray[np.float32]
    intrinsics: CameraIntrinsics
    stamp_s: float = 0.0
    frame_id: str = "camera"
    valid: npt.NDArray[np.bool_] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.intrinsics, CameraIntrinsics):
            raise FrameError(
                f"intrinsics: expected CameraIntrinsics, got {type(self.intrinsics).__name__}"
            )
        color, depth = self.color, self.depth_m
        if not isinstance(color, np.ndarray):
            raise FrameError(f"color: expected a numpy array, got {type(color).__name__}")
        if not isinstance(depth, np.ndarray):
            raise FrameError(f"depth_m: expected a numpy array, got {type(depth).__name__}")
        if depth.size == 0:
            raise FrameError(f"depth_m is empty (shape {depth.shape})")
        if color.size == 0:
            raise FrameError(f"color is empty (shape {color.shape})")
        if color.ndim != 3 or color.shape[2] != 3:
            raise FrameError(f"color has shape {color.shape}: expected (height, width, 3)")
        if color.dtype != np.uint8:
            raise FrameError(f"color has dtype {color.dtype}: expected uint8")
        if depth.ndim != 2:
            raise FrameError(f"depth_m has shape {depth.shape}: expected (height, width)")
        if depth.dtype != np.float32:
            raise FrameError(
                f"depth_m has dtype {depth.dtype}: expected float32 metres "
                "(convert uint16 millimetres with depth_from_mm)"
            )
        color_shape = ImageShape(*color.shape[:2])
        depth_shape = ImageShape(*depth.shape)
        if color_shape != depth_shape:
            raise FrameError(
                f"color is {color_shape} but depth_m is {depth_shape} (height, width): "
                "depth must be aligned to colour"
            )
        if self.intrinsics.shape != depth_shape:
            raise FrameError(
                f"intrinsics are for {self.intrinsics.shape} but the images are {depth_shape} "
                "(height, width)"
            )
        valid = valid_depth_mask(depth)
        if valid.any():
            # A strided sample is enough to tell metres from millimetres, at a fraction of
            # the cost of a full median on a megapixel frame.
            sample = depth[valid][::16]
            median = float(np.median(sample if sample.size else depth[valid]))
            if median > MAX_PLAUSIBLE_MEDIAN_DEPTH_M:
                raise FrameError(
                    f"depth_m median is {median:.1f}: this looks like millimetres, expected metres "
                    "(divide by 1000 or use depth_from_mm)"
                )
        object.__setattr__(self, "valid", valid)

    @property
    def shape(self) -> ImageShape:
        return ImageShape(*self.depth_m.shape)

    @property
    def valid_fraction(self) -> float:
        return float(self.valid.mean())

    def points(
        self, mask: npt.NDArray[np.bool_] | None = None
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.intp]]:
        """Back-project valid (and masked) pixels; see `backproject`."""
        return backproject(self.depth_m, self.intrinsics, mask)


def depth_from_mm(depth_raw: npt.ArrayLike, depth_scale_mm: float = 1.0) -> npt.NDArray[np.float32]:
    """Raw sensor/PNG depth units to float32 metres: metres = raw * depth_scale_mm / 1000."""
    raw = np.asarray(depth_raw)
    if depth_scale_mm <= 0 or not math.isfinite(depth_scale_mm):
        raise FrameError(f"depth_scale_mm={depth_scale_mm}: expected a positive number")
    return (raw.astype(np.float32) * np.float32(depth_scale_mm / 1000.0)).astype(np.float32)


def depth_to_mm_uint16(
    depth_m: npt.NDArray[np.floating], depth_scale_mm: float = 1.0
) -> npt.NDArray[np.uint16]:
    """Float metres to uint16 raw units (0 = invalid; values past the range become invalid)."""
    valid = valid_depth_mask(depth_m)
    raw = np.zeros(depth_m.shape, dtype=np.float64)
    raw[valid] = np.round(depth_m[valid].astype(np.float64) * 1000.0 / depth_scale_mm)
    raw[raw > np.iinfo(np.uint16).max] = 0
    return raw.astype(np.uint16)


def backproject(
    depth_m: npt.NDArray[np.floating],
    intrinsics: CameraIntrinsics,
    mask: npt.NDArray[np.bool_] | None = None,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.intp]]:
    """Camera-frame points (N, 3) of the valid pixels, and their flat pixel indices (N,).

    The indices map points back to pixels (`np.unravel_index(idx, shape)`), which is how
    the tying-layer image is retrieved from a point-cloud segmentation.
    """
    shape = ImageShape(*depth_m.shape)
    if intrinsics.shape != shape:
        raise FrameError(
            f"intrinsics are for {intrinsics.shape} but depth is {shape} (height, width)"
        )
    valid = valid_depth_mask(depth_m)
    if mask is not None:
        if mask.shape != depth_m.shape:
            raise FrameError(f"mask has shape {mask.shape}: expected {tuple(shape)}")
        valid &= mask.astype(bool)
    idx = np.flatnonzero(valid)
    v, u = np.divmod(idx, shape.width)
    z = depth_m.reshape(-1)[idx].astype(np.float64)
    x = (u - intrinsics.cx) / intrinsics.fx * z
    y = (v - intrinsics.cy) / intrinsics.fy * z
    return np.stack([x, y, z], axis=1), idx
