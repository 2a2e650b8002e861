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

    def rays(self, pixels_uv: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Ray directions (N, 3) with z = 1 through pixels (N, 2) (u, v); `ray_directions`
        for every pixel."""
        c = np.asarray(pixels_uv, dtype=np.float64).reshape(-1, 2)
        return np.column_stack(
            [(c[:, 0] - self.cx) / self.fx, (c[:, 1] - self.cy) / self.fy, np.ones(len(c))]
        )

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
    min_range_m: the depth sensor's minimum range (m), nearer than which it measures
    nothing; None where the source does not say (a recording, a frame from a file).
    """

    color: npt.NDArray[np.uint8]
    depth_m: npt.NDArray[np.float32]
    intrinsics: CameraIntrinsics
    stamp_s: float = 0.0
    frame_id: str = "camera"
    min_range_m: float | None = None
    valid: npt.NDArray[np.bool_] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.intrinsics, CameraIntrinsics):
            raise FrameError(
                f"intrinsics: expected CameraIntrinsics, got {type(self.intrinsics).__name__}"
            )
        r = self.min_range_m
        if r is not None and (
            isinstance(r, bool) or not isinstance(r, (int, float)) or not math.isfinite(r) or r < 0
        ):
            raise FrameError(f"min_range_m={r!r}: expected a finite number of metres >= 0, or None")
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


# --- Depth-scale plausibility (a warning, not an error) -------------------------------------


@dataclass(frozen=True)
class DepthPlausibility:
    """What a correctly scaled depth image of the cell looks like.

    `sensor_min_m`..`sensor_max_m`: the range consumer RGB-D sensors report (D435, Azure
    Kinect, Zivid report 0 outside theirs), so at most 5 % of the valid pixels may be
    nearer than `sensor_min_m` and at most `max_outside_fraction` outside the range;
    `near_max_m`: the nearest content of a cell frame (its 5th-percentile depth) is never
    farther than this, since the cell perceives the cage from at most ~2 m (survey) and
    ties at ~0.5 m. `saturated_fraction`: more raw
    pixels than this at the 16-bit maximum means the scale overflows.
    """

    sensor_min_m: float = 0.15
    sensor_max_m: float = 8.0
    near_max_m: float = 3.0
    max_outside_fraction: float = 0.2
    saturated_fraction: float = 0.9

    def plausible(self, p5_m: float, median_m: float, outside: float) -> bool:
        return (
            self.sensor_min_m <= median_m <= self.sensor_max_m
            and self.sensor_min_m <= p5_m <= self.near_max_m
            and outside <= self.max_outside_fraction
        )


_FACTORS = (10.0, 0.1, 100.0, 0.01, 1000.0, 0.001)


def _depth_stats(
    d: npt.NDArray[np.float64], check: DepthPlausibility
) -> tuple[float, float, float]:
    p5, median = (float(x) for x in np.percentile(d, [5.0, 50.0]))
    outside = float(np.mean((d < check.sensor_min_m) | (d > check.sensor_max_m)))
    return p5, median, outside


def depth_plausibility_warnings(
    depth_raw: npt.NDArray[np.integer],
    depth_scale_mm: float,
    source: str = "depth",
    check: DepthPlausibility | None = None,
) -> list[str]:
    """Warnings (not errors) when a raw depth image read with `depth_scale_mm` does not look
    like a cell frame: saturated, or off by a power of ten (the likely factor is named).

    A frame with no valid depth gives none: the pipeline reports that as a diagnostic.
    """
    check = check or DepthPlausibility()
    raw = np.asarray(depth_raw)
    out: list[str] = []
    if raw.size == 0:
        return out
    top = np.iinfo(raw.dtype).max if np.issubdtype(raw.dtype, np.integer) else None
    if top is not None:
        sat = float(np.mean(raw == top))
        if sat > check.saturated_fraction:
            out.append(
                f"{source}: {100 * sat:.0f}% of the depth pixels are saturated ({top}): "
                "the sensor's depth unit is too fine for 16 bits at this range, or the image "
                "is not a depth image"
            )
    flat = raw.reshape(-1)
    valid = flat[(flat > 0) & (flat != top)] if top is not None else flat[flat > 0]
    if valid.size == 0:
        return out
    sample = valid[:: max(1, valid.size // 100_000)].astype(np.float64) * (depth_scale_mm / 1000.0)
    p5, median, outside = _depth_stats(sample, check)
    if check.plausible(p5, median, outside):
        return out
    where = (
        f"{source}: depth read with depth_scale={depth_scale_mm:g} mm/unit has median "
        f"{median:.3g} m, nearest content {p5:.3g} m, {100 * outside:.0f}% of valid pixels "
        f"outside the sensor range {check.sensor_min_m:g}-{check.sensor_max_m:g} m"
    )
    for f in _FACTORS:
        if check.plausible(*_depth_stats(sample * f, check)):
            big = f < 1.0
            n = round(1.0 / f) if big else round(f)
            out.append(
                f"{where}: depth_scale looks {n}x too {'large' if big else 'small'} "
                f"(depth_scale={depth_scale_mm * f:g} would fit)"
            )
            return out
    out.append(f"{where}: no power-of-ten factor explains it; check depth_scale and the image")
    return out


# --- Camera records (BOP scene_camera style) -----------------------------------------------


def _is_number(x: object) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def parse_cam_k(value: object) -> npt.NDArray[np.float64]:
    """A BOP `cam_K` (9 row-major numbers, or a 3x3 nested list) as a 3x3 array.

    Raises FrameError saying what is wrong (the caller adds the file and record)."""
    if isinstance(value, list) and len(value) == 3 and all(isinstance(r, list) for r in value):
        flat: list[object] = [x for r in value for x in r]
        if any(len(r) != 3 for r in value):
            raise FrameError(f"cam_K={value!r}: expected 9 numbers or a 3x3 list")
    elif isinstance(value, list):
        flat = list(value)
    else:
        raise FrameError(
            f"cam_K is {type(value).__name__} {value!r}: expected a list of 9 numbers "
            "(row-major 3x3)"
        )
    if len(flat) != 9:
        raise FrameError(f"cam_K has {len(flat)} values: expected 9 (3x3, row-major)")
    bad = [x for x in flat if not _is_number(x)]
    if bad:
        raise FrameError(f"cam_K holds {bad[0]!r}: expected 9 finite numbers")
    return np.asarray(flat, dtype=np.float64).reshape(3, 3)


def parse_depth_scale(record: dict[str, object]) -> float:
    """A BOP `depth_scale` (mm per raw unit): required, a finite positive number."""
    if "depth_scale" not in record:
        raise FrameError(
            "depth_scale is missing: a BOP camera record must give it (mm per depth unit; "
            "e.g. 1.0 for millimetre PNGs, 0.1 for this project's simulator)"
        )
    value = record["depth_scale"]
    if not _is_number(value):
        raise FrameError(f"depth_scale={value!r}: expected a finite number (mm per depth unit)")
    if float(value) <= 0.0:  # type: ignore[arg-type]
        raise FrameError(f"depth_scale={value!r}: expected a positive number (mm per depth unit)")
    return float(value)  # type: ignore[arg-type]
