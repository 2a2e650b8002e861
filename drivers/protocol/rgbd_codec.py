"""Compact binary encoding of one RGB-D frame for zenoh (layout in docs/protocols.md).

    header (little-endian, struct "<4sBBBBIdffddddHHBIIf", 77 bytes)
      magic b"RGBD", version, colour encoding, depth encoding, flags (0),
      seq (publisher frame counter), stamp_s (capture time, publisher clock),
      age_s (capture -> publish on the publisher), depth_scale_mm (one raw depth unit),
      fx, fy, cx, cy, height, width, frame_id length, colour length, depth length,
      min_range_m (the depth sensor's minimum range; NaN = not known)
    frame_id (UTF-8), colour bytes, depth bytes

Version 1 headers (73 bytes, without min_range_m) still decode, with the range not known.

Colour is RGB8 raw or JPEG; depth is uint16 raw (little-endian) or 16-bit PNG, in units of
`depth_scale_mm` (0 = invalid), so metres = raw * depth_scale_mm / 1000. Decoding never
trusts a length: every size is checked against the header before any buffer is touched.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from drivers.errors import ProtocolError
from perception.frames import CameraIntrinsics, RGBDFrame, depth_from_mm, depth_to_mm_uint16
from rebar_common.errors import FrameError

MAGIC = b"RGBD"
VERSION = 2
HEADER = struct.Struct("<4sBBBBIdffddddHHBIIf")
#: The header of version 1 publishers: the same fields without min_range_m.
HEADER_V1 = struct.Struct("<4sBBBBIdffddddHHBII")
_HEADERS = {1: HEADER_V1, VERSION: HEADER}
#: Frames bigger than this are refused on decode (a corrupt header must not allocate GiBs).
MAX_PIXELS = 4096 * 4096


class ColorEncoding(enum.IntEnum):
    RAW = 0
    JPEG = 1


class DepthEncoding(enum.IntEnum):
    RAW = 0
    PNG = 1


class CodecError(ProtocolError):
    """An encoded RGB-D frame is malformed; the message says which field."""

    code = "bad_rgbd_payload"


@dataclass(frozen=True)
class FrameHeader:
    version: int
    color_encoding: ColorEncoding
    depth_encoding: DepthEncoding
    seq: int
    stamp_s: float
    age_s: float
    depth_scale_mm: float
    fx: float
    fy: float
    cx: float
    cy: float
    height: int
    width: int
    frame_id: str
    color_len: int
    depth_len: int
    min_range_m: float | None = None

    @property
    def header_size(self) -> int:
        return _HEADERS[self.version].size

    @property
    def size(self) -> int:
        return self.header_size + len(self.frame_id.encode()) + self.color_len + self.depth_len


def encode_rgbd(
    frame: RGBDFrame,
    seq: int,
    age_s: float = 0.0,
    color_encoding: ColorEncoding = ColorEncoding.JPEG,
    depth_encoding: DepthEncoding = DepthEncoding.PNG,
    depth_scale_mm: float = 1.0,
    jpeg_quality: int = 90,
) -> bytes:
    if not (depth_scale_mm > 0 and math.isfinite(depth_scale_mm)):
        raise CodecError(f"depth_scale_mm={depth_scale_mm}: expected a positive number")
    h, w = frame.shape
    if color_encoding is ColorEncoding.JPEG:
        bgr = cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR)
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if not ok:
            raise CodecError("JPEG encoding failed")
        color_bytes = buf.tobytes()
    else:
        color_bytes = np.ascontiguousarray(frame.color).tobytes()
    raw = depth_to_mm_uint16(frame.depth_m, depth_scale_mm)
    if depth_encoding is DepthEncoding.PNG:
        ok, buf = cv2.imencode(".png", raw)
        if not ok:
            raise CodecError("PNG encoding failed")
        depth_bytes = buf.tobytes()
    else:
        depth_bytes = raw.astype("<u2").tobytes()
    frame_id = frame.frame_id.encode()[:255]
    k = frame.intrinsics
    header = HEADER.pack(
        MAGIC,
        VERSION,
        int(color_encoding),
        int(depth_encoding),
        0,
        seq & 0xFFFFFFFF,
        float(frame.stamp_s),
        float(age_s),
        float(depth_scale_mm),
        k.fx,
        k.fy,
        k.cx,
        k.cy,
        h,
        w,
        len(frame_id),
        len(color_bytes),
        len(depth_bytes),
        math.nan if frame.min_range_m is None else float(frame.min_range_m),
    )
    return header + frame_id + color_bytes + depth_bytes


def decode_header(data: bytes) -> FrameHeader:
    """Parse and check the header only (cheap: used to count drops on arrival)."""
    if len(data) < HEADER_V1.size:
        raise CodecError(f"{len(data)} bytes: the header alone is {HEADER_V1.size} or more")
    if data[:4] != MAGIC:
        raise CodecError(f"magic {bytes(data[:4])!r}: expected {MAGIC!r}")
    version = data[4]
    fmt = _HEADERS.get(version)
    if fmt is None:
        raise CodecError(f"version {version}: this decoder reads versions {sorted(_HEADERS)}")
    if len(data) < fmt.size:
        raise CodecError(f"{len(data)} bytes: a version {version} header alone is {fmt.size}")
    fields = fmt.unpack_from(data)
    (_magic, _version, cenc, denc, _flags, seq, stamp_s, age_s, scale, fx, fy, cx, cy, h, w,
     id_len, color_len, depth_len) = fields[:18]  # fmt: skip
    min_range_m: float | None = None
    if version >= 2 and not math.isnan(fields[18]):
        min_range_m = float(fields[18])
        if not (math.isfinite(min_range_m) and min_range_m >= 0.0):
            raise CodecError(f"min_range_m={min_range_m}: expected metres >= 0 or NaN")
    try:
        color_encoding = ColorEncoding(cenc)
        depth_encoding = DepthEncoding(denc)
    except ValueError:
        raise CodecError(f"encodings colour={cenc} depth={denc}: unknown") from None
    if h == 0 or w == 0 or h * w > MAX_PIXELS:
        raise CodecError(f"image size {h}x{w} (height x width): expected 1..{MAX_PIXELS} pixels")
    for name, value in (("stamp_s", stamp_s), ("age_s", age_s), ("depth_scale_mm", scale)):
        if not math.isfinite(value):
            raise CodecError(f"{name}={value}: expected a finite number")
    if scale <= 0:
        raise CodecError(f"depth_scale_mm={scale}: expected a positive number")
    end = fmt.size + id_len + color_len + depth_len
    if len(data) != end:
        raise CodecError(f"{len(data)} bytes: the header announces {end}")
    try:
        frame_id = data[fmt.size : fmt.size + id_len].decode()
    except UnicodeDecodeError:
        raise CodecError("frame_id is not UTF-8") from None
    return FrameHeader(
        version, color_encoding, depth_encoding, seq, stamp_s, age_s, scale, fx, fy, cx, cy,
        h, w, frame_id, color_len, depth_len, min_range_m,
    )  # fmt: skip


def decode_rgbd(data: bytes) -> tuple[FrameHeader, RGBDFrame]:
    """Decode a whole frame; every failure is a `CodecError`."""
    hdr = decode_header(data)
    shape = (hdr.height, hdr.width)
    start = hdr.header_size + len(hdr.frame_id.encode())
    color_buf = data[start : start + hdr.color_len]
    depth_buf = data[start + hdr.color_len :]
    color: npt.NDArray[np.uint8]
    if hdr.color_encoding is ColorEncoding.JPEG:
        img = cv2.imdecode(np.frombuffer(color_buf, np.uint8), cv2.IMREAD_COLOR)
        if img is None or img.shape != (*shape, 3):
            raise CodecError(f"colour JPEG does not decode to {shape} (height, width) RGB")
        color = np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), dtype=np.uint8)
    else:
        if len(color_buf) != hdr.height * hdr.width * 3:
            raise CodecError(f"raw colour of {len(color_buf)} bytes: expected {shape} x 3")
        color = np.frombuffer(color_buf, np.uint8).reshape(*shape, 3).copy()
    raw: npt.NDArray[np.uint16]
    if hdr.depth_encoding is DepthEncoding.PNG:
        img = cv2.imdecode(np.frombuffer(depth_buf, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None or img.dtype != np.uint16 or img.shape != shape:
            raise CodecError(f"depth PNG does not decode to a {shape} (height, width) uint16")
        raw = np.asarray(img, dtype=np.uint16)
    else:
        if len(depth_buf) != hdr.height * hdr.width * 2:
            raise CodecError(f"raw depth of {len(depth_buf)} bytes: expected {shape} x 2")
        raw = np.frombuffer(depth_buf, "<u2").reshape(shape).astype(np.uint16)
    try:
        intrinsics = CameraIntrinsics(hdr.fx, hdr.fy, hdr.cx, hdr.cy, hdr.width, hdr.height)
        frame = RGBDFrame(
            color=color,
            depth_m=depth_from_mm(raw, hdr.depth_scale_mm),
            intrinsics=intrinsics,
            stamp_s=hdr.stamp_s,
            frame_id=hdr.frame_id or "camera",
            min_range_m=hdr.min_range_m,
        )
    except FrameError as err:
        raise CodecError(f"decoded frame is invalid: {err}") from None
    return hdr, frame
