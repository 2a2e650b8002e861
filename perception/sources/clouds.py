"""Organized point clouds (PCD, PLY) as RGB-D frames.

An organized cloud stores one point per pixel, row by row (a ToF or structured-light camera
writes them; invalid pixels are NaN or z = 0). The depth image is the points' z; the colour
comes from the cloud's colours (a depth shading when it has none). Intrinsics are given
(`camera`: a BOP-style camera JSON) or fitted from the points by least squares:
u = fx x/z + cx and v = fy y/z + cy over the valid pixels, with the reprojection residual
reported (`info["reprojection_rms_px"]`, `reprojection_max_px`).

Units: metres or millimetres, from `units`, else from the median valid z (0.05-20: m;
50-20000: mm); anything else is refused as unknown units.

PCD: `WIDTH` x `HEIGHT` from the header (HEIGHT > 1 means organized). PLY has no standard
layout field: `comment width W` / `comment height H` (or `obj_info`) lines in its header
give it (`write_organized_ply` writes them).
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from perception.bop import camera_from_record, read_camera_file
from perception.frames import CameraIntrinsics, ImageShape, RGBDFrame
from perception.sources.base import SourceBase, SourceError, SourceFrame, grey_from_depth

Units = Literal["m", "mm"]
#: Median valid z (in the file's units) that reads as metres / as millimetres.
METRES_RANGE = (0.05, 20.0)
MILLIMETRES_RANGE = (50.0, 20000.0)
#: Fitted intrinsics with a larger RMS reprojection residual than this are refused: the
#: cloud is not a pinhole camera's (undistorted, organized) view.
MAX_FIT_RMS_PX = 2.0


def _read_header(path: Path, limit: int = 65536) -> list[str]:
    try:
        with open(path, "rb") as f:
            head = f.read(limit)
    except OSError as err:
        raise SourceError(f"point cloud {str(path)!r} could not be read: {err}") from None
    lines = []
    for raw in head.split(b"\n"):
        line = raw.decode("ascii", errors="replace").strip()
        lines.append(line)
        if line.startswith("DATA") or line == "end_header":
            return lines
    raise SourceError(f"point cloud {str(path)!r}: no complete header in its first {limit} bytes")


def cloud_layout(path: Path) -> ImageShape | None:
    """(height, width) of an organized cloud from its header; None when it is not organized."""
    lines = _read_header(path)
    if path.suffix.lower() == ".pcd":
        kv = {
            ln.split()[0].upper(): ln.split()[1:] for ln in lines if ln and not ln.startswith("#")
        }
        try:
            w, h = int(kv["WIDTH"][0]), int(kv["HEIGHT"][0])
        except (KeyError, IndexError, ValueError):
            raise SourceError(f"PCD {str(path)!r}: header has no WIDTH/HEIGHT") from None
        return ImageShape(h, w) if h > 1 and w > 1 else None
    dims: dict[str, int] = {}
    for ln in lines:
        m = re.match(r"^(?:comment|obj_info)\s+(width|height)\s*[=:]?\s*(\d+)", ln, re.IGNORECASE)
        if m:
            dims[m.group(1).lower()] = int(m.group(2))
    if "width" in dims and "height" in dims and dims["width"] > 1 and dims["height"] > 1:
        return ImageShape(dims["height"], dims["width"])
    return None


def detect_units(z: npt.NDArray[np.floating], path: Path) -> Units:
    """m or mm from the median valid z; a `SourceError` when neither fits."""
    ok = np.isfinite(z) & (z > 0)
    if not ok.any():
        raise SourceError(f"point cloud {str(path)!r} has no valid point (every z is 0 or NaN)")
    med = float(np.median(z[ok]))
    if METRES_RANGE[0] <= med <= METRES_RANGE[1]:
        return "m"
    if MILLIMETRES_RANGE[0] <= med <= MILLIMETRES_RANGE[1]:
        return "mm"
    raise SourceError(
        f"point cloud {str(path)!r}: median z is {med:g}, which is neither metres "
        f"({METRES_RANGE[0]:g}-{METRES_RANGE[1]:g}) nor millimetres "
        f"({MILLIMETRES_RANGE[0]:g}-{MILLIMETRES_RANGE[1]:g}): unknown units (set --units m|mm)"
    )


def fit_intrinsics(
    points: npt.NDArray[np.float64], shape: ImageShape
) -> tuple[CameraIntrinsics, float, float]:
    """Pinhole intrinsics of an organized cloud (points (H*W, 3), row-major, any units) by
    least squares, and the RMS and max reprojection residuals (px)."""
    h, w = shape
    z = points[:, 2]
    ok = np.isfinite(points).all(axis=1) & (z > 0)
    if ok.sum() < 16:
        raise SourceError("too few valid points to fit intrinsics (need 16)")
    v, u = np.divmod(np.flatnonzero(ok), w)
    a = points[ok, 0] / z[ok]
    b = points[ok, 1] / z[ok]
    if np.ptp(a) <= 0 or np.ptp(b) <= 0:
        raise SourceError("the valid points span no area: cannot fit intrinsics")
    (fx, cx), *_ = np.linalg.lstsq(np.stack([a, np.ones_like(a)], 1), u.astype(float), rcond=None)
    (fy, cy), *_ = np.linalg.lstsq(np.stack([b, np.ones_like(b)], 1), v.astype(float), rcond=None)
    res = np.hypot(fx * a + cx - u, fy * b + cy - v)
    intr = CameraIntrinsics(float(fx), float(fy), float(cx), float(cy), int(w), int(h))
    return intr, float(np.sqrt(np.mean(res**2))), float(res.max())


class CloudSource(SourceBase):
    """One organized PCD or PLY cloud as one RGB-D frame."""

    kind = "cloud"

    def __init__(self, path: Path, units: Units | None = None, camera: Path | None = None) -> None:
        super().__init__(path)
        if not self.path.is_file():
            raise SourceError(f"missing point cloud {str(self.path)!r}")
        if units not in (None, "m", "mm"):
            raise SourceError(f"--units {units!r}: expected m or mm")
        self.units = units
        self.camera = camera
        shape = cloud_layout(self.path)
        if shape is None:
            raise SourceError(
                f"point cloud {str(self.path)!r} is not organized (no image layout: PCD "
                "HEIGHT is 1, or a PLY without 'comment width/height' lines); perception "
                "needs one point per pixel"
            )
        self.shape = shape
        self._info: dict[str, Any] = {}

    def info(self) -> dict[str, Any]:
        return {**super().info(), **self._info}

    def _read(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64] | None]:
        import open3d as o3d

        try:
            pc = o3d.io.read_point_cloud(
                str(self.path),  # type: ignore[arg-type]
                remove_nan_points=False,
                remove_infinite_points=False,
            )
        except Exception as err:  # Open3D raises RuntimeError on some malformed files
            raise SourceError(f"point cloud {str(self.path)!r} could not be read: {err}") from None
        pts = np.asarray(pc.points, dtype=np.float64)
        h, w = self.shape
        if len(pts) != h * w:
            raise SourceError(
                f"point cloud {str(self.path)!r} has {len(pts)} points but its header says "
                f"{w}x{h} = {w * h} (truncated or not organized)"
            )
        cols = np.asarray(pc.colors, dtype=np.float64) if pc.has_colors() else None
        return pts, cols

    def __iter__(self) -> Iterator[SourceFrame]:
        pts, cols = self._read()
        h, w = self.shape
        units = self.units or detect_units(pts[:, 2], self.path)
        scale = 1.0 if units == "m" else 1e-3
        warnings: list[str] = []
        info: dict[str, Any] = {"units": units, "units_from": "flag" if self.units else "range"}
        if self.camera is not None:
            record, source = read_camera_file(Path(self.camera))
            intr, _ = camera_from_record(record, self.shape, source)
            info["intrinsics_from"] = str(self.camera)
        else:
            try:
                intr, rms, mx = fit_intrinsics(pts, self.shape)
            except SourceError as err:
                raise SourceError(f"point cloud {str(self.path)!r}: {err}") from None
            info.update(
                intrinsics_from="fit",
                reprojection_rms_px=round(rms, 4),
                reprojection_max_px=round(mx, 4),
            )
            if rms > MAX_FIT_RMS_PX:
                raise SourceError(
                    f"point cloud {str(self.path)!r}: pinhole intrinsics fitted from the points "
                    f"leave {rms:.2f} px RMS (over {MAX_FIT_RMS_PX} px): not an undistorted "
                    "organized camera cloud; give --camera with its cam_K"
                )
        info["intrinsics"] = {"fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy}
        z = pts[:, 2].reshape(h, w) * scale
        depth = np.where(np.isfinite(z) & (z > 0), z, 0.0).astype(np.float32)
        if cols is not None and len(cols) == h * w:
            c = np.nan_to_num(cols.reshape(h, w, 3), nan=0.0)
            color = np.clip(np.round(c * 255.0), 0, 255).astype(np.uint8)
        else:
            color = grey_from_depth(depth)
            warnings.append(f"{self.path}: the cloud has no colours; using a depth shading")
        try:
            frame = RGBDFrame(color, depth, intr, stamp_s=0.0, frame_id=self.path.stem)
        except Exception as err:
            raise SourceError(f"point cloud {str(self.path)!r}: {err}") from None
        self._intrinsics = intr
        self._info = info
        yield SourceFrame(frame, 0, 0, 0, warnings, dict(info))


def _ply_header(n: int, shape: ImageShape, colours: bool) -> bytes:
    lines = [
        "ply",
        "format binary_little_endian 1.0",
        f"comment width {shape.width}",
        f"comment height {shape.height}",
        f"element vertex {n}",
        "property float x",
        "property float y",
        "property float z",
    ]
    if colours:
        lines += ["property uchar red", "property uchar green", "property uchar blue"]
    return ("\n".join([*lines, "end_header"]) + "\n").encode("ascii")


def organized_points(frame: RGBDFrame, scale: float = 1.0) -> npt.NDArray[np.float32]:
    """(H*W, 3) points of a frame, row-major, NaN where the depth is invalid, times `scale`."""
    d = frame.intrinsics.ray_directions() * frame.depth_m[:, :, None]
    d[~frame.valid] = np.nan
    return (d.reshape(-1, 3) * np.float32(scale)).astype(np.float32)


def write_organized_pcd(path: Path, frame: RGBDFrame, units: Units = "m") -> None:
    """An organized binary PCD (x y z rgb, WIDTH x HEIGHT) of a frame."""
    h, w = frame.shape
    pts = organized_points(frame, 1.0 if units == "m" else 1000.0)
    c = frame.color.reshape(-1, 3).astype(np.uint32)
    rgb = ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).astype(np.uint32)
    rec = np.empty(h * w, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4")])
    rec["x"], rec["y"], rec["z"], rec["rgb"] = pts[:, 0], pts[:, 1], pts[:, 2], rgb
    head = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z rgb\n"
        f"SIZE 4 4 4 4\nTYPE F F F U\nCOUNT 1 1 1 1\nWIDTH {w}\nHEIGHT {h}\n"
        f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {w * h}\nDATA binary\n"
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(head.encode("ascii") + rec.tobytes())


def write_organized_ply(path: Path, frame: RGBDFrame, units: Units = "m") -> None:
    """A binary PLY of a frame's points, row-major, with `comment width/height` lines."""
    h, w = frame.shape
    pts = organized_points(frame, 1.0 if units == "m" else 1000.0)
    rec = np.empty(
        h * w,
        dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")],
    )
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    c = frame.color.reshape(-1, 3)
    rec["r"], rec["g"], rec["b"] = c[:, 0], c[:, 1], c[:, 2]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(_ply_header(h * w, frame.shape, True) + rec.tobytes())
