"""ROS 2 bags (`.db3` or `.mcap`, a bag folder or a bare storage file) as RGB-D frames,
read with `rosbags` (no ROS install needed).

Streams: `sensor_msgs/msg/Image` (depth 16UC1/mono16 in mm, 32FC1 in m; colour rgb8, bgr8,
rgba8, bgra8, mono8) or `sensor_msgs/msg/CompressedImage` (jpeg/png colour;
`compressedDepth` png depth), and `sensor_msgs/msg/CameraInfo` for the intrinsics. Topics
are chosen by the caller or found by type: the depth image topic (a name with
`aligned_depth_to_color`, then `depth`, else the first image topic whose encoding is a depth
encoding), the colour image topic (a name with `color`/`rgb`/`image`, not depth), and the
CameraInfo beside the depth topic (same namespace), else beside the colour topic, else the
only one. Each depth image is paired with the colour image nearest in stamp, within
`max_dt_s`; a depth image without one is skipped and counted (`info()["unpaired_depth"]`).
Without a colour topic the colour is a depth shading.

`write_ros2_bag` writes such a bag (tests and the speed measurement use it).
"""

from __future__ import annotations

import collections
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from perception.frames import CameraIntrinsics, RGBDFrame, depth_from_mm
from perception.sources.base import (
    SourceBase,
    SourceError,
    SourceFrame,
    check_registered,
    grey_from_depth,
    nearest_within,
)

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
IMAGE_TYPES = (IMAGE, COMPRESSED)
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
_BPP = {
    "rgb8": 3,
    "bgr8": 3,
    "rgba8": 4,
    "bgra8": 4,
    "mono8": 1,
    "16UC1": 2,
    "mono16": 2,
    "32FC1": 4,
}


def _stamp_s(msg: Any) -> float:
    st = msg.header.stamp
    return float(st.sec) + 1e-9 * float(st.nanosec)


def _namespace(topic: str) -> str:
    return topic.rsplit("/", 1)[0]


def decode_image(msg: Any, where: str) -> npt.NDArray[Any]:
    """A `sensor_msgs/Image` as an array: (H, W, 3) uint8 RGB for colour, (H, W) float32 m
    for depth."""
    enc = str(msg.encoding)
    if enc not in _BPP:
        raise SourceError(f"{where}: image encoding {enc!r} is not supported ({', '.join(_BPP)})")
    h, w, step, bpp = int(msg.height), int(msg.width), int(msg.step), _BPP[enc]
    data = np.asarray(msg.data, dtype=np.uint8)
    if h <= 0 or w <= 0 or step < w * bpp or data.size < step * h:
        raise SourceError(
            f"{where}: {enc} image {w}x{h} with step {step} has {data.size} bytes "
            f"(expected {step * h}): truncated or malformed"
        )
    rows = data[: step * h].reshape(h, step)[:, : w * bpp]
    if enc in ("16UC1", "mono16", "32FC1"):
        dt = (
            np.dtype(">u2" if bpp == 2 else ">f4")
            if msg.is_bigendian
            else np.dtype("<u2" if bpp == 2 else "<f4")
        )
        arr = np.ascontiguousarray(rows).view(dt).reshape(h, w)
        if bpp == 2:
            return depth_from_mm(arr.astype(np.uint16))
        d = arr.astype(np.float32)
        return np.where(np.isfinite(d), d, np.float32(0.0)).astype(np.float32)
    px = rows.reshape(h, w, bpp)
    if enc == "mono8":
        return np.repeat(px, 3, axis=2)
    if enc.startswith("bgr"):
        return np.ascontiguousarray(px[:, :, 2::-1])
    return np.ascontiguousarray(px[:, :, :3])


def decode_compressed(msg: Any, where: str, depth: bool) -> npt.NDArray[Any]:
    """A `sensor_msgs/CompressedImage`: colour (jpeg/png) or `compressedDepth` png depth."""
    import cv2

    buf = np.asarray(msg.data, dtype=np.uint8)
    fmt = str(msg.format)
    if depth and "compressedDepth" in fmt:
        start = bytes(buf[:64]).find(b"\x89PNG")  # the 12-byte compressedDepth header first
        if start < 0:
            raise SourceError(f"{where}: compressedDepth image {fmt!r} without a PNG payload")
        buf = buf[start:]
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SourceError(f"{where}: compressed image ({fmt!r}) could not be decoded")
    if depth:
        if img.ndim != 2:
            raise SourceError(f"{where}: compressed depth ({fmt!r}) decoded to {img.shape}")
        if img.dtype == np.uint16:
            return depth_from_mm(img)
        return np.asarray(img, dtype=np.float32)
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2).astype(np.uint8)
    return np.ascontiguousarray(img[:, :, 2::-1]).astype(np.uint8)


def _bag_path(path: Path) -> Path:
    """The path rosbags opens: the bag folder when a storage file sits in one."""
    if path.is_file() and (path.parent / "metadata.yaml").is_file():
        return path.parent
    return path


class RosBagSource(SourceBase):
    """RGB-D frames from a ROS 2 bag (see the module docstring)."""

    kind = "rosbag"

    def __init__(
        self,
        path: Path,
        depth_topic: str | None = None,
        color_topic: str | None = None,
        info_topic: str | None = None,
        max_dt_s: float = 0.02,
    ) -> None:
        super().__init__(path)
        try:
            from rosbags.highlevel import AnyReader
            from rosbags.typesys import Stores, get_typestore
        except ImportError:  # pragma: no cover - a dependency
            raise SourceError(
                "reading ROS 2 bags needs the rosbags package (pip install rosbags)"
            ) from None
        if not self.path.exists():
            raise SourceError(f"missing ROS 2 bag {str(self.path)!r}")
        self.max_dt_s = float(max_dt_s)
        self.unpaired_depth = 0
        self._reader: Any = None
        try:
            self._reader = AnyReader(
                [_bag_path(self.path)], default_typestore=get_typestore(Stores.ROS2_HUMBLE)
            )
            self._reader.open()
            conns = list(self._reader.connections)
        except SourceError:
            raise
        except Exception as err:
            self.close()
            raise SourceError(
                f"ROS 2 bag {str(self.path)!r} could not be opened ({type(err).__name__}: "
                f"{err}): truncated, corrupt or not a bag"
            ) from None
        self._by_topic: dict[str, list[Any]] = {}
        for c in conns:
            self._by_topic.setdefault(c.topic, []).append(c)
        self.topics = {t: cs[0].msgtype for t, cs in self._by_topic.items()}
        try:
            self.depth_topic = self._pick_depth(depth_topic)
            self.color_topic = self._pick_color(color_topic)
            self.info_topic = self._pick_info(info_topic)
            self._intrinsics = self._read_intrinsics()
        except Exception:
            self.close()
            raise

    # -- topic choice --------------------------------------------------------------------

    def _need(self, topic: str, types: Sequence[str], what: str) -> str:
        if topic not in self.topics:
            raise SourceError(
                f"ROS 2 bag {str(self.path)!r} has no topic {topic!r} ({what}); it has: "
                + ", ".join(f"{t} [{m}]" for t, m in sorted(self.topics.items()))
            )
        if self.topics[topic] not in types:
            raise SourceError(
                f"ROS 2 bag {str(self.path)!r}: topic {topic!r} ({what}) is "
                f"{self.topics[topic]}, expected {' or '.join(types)}"
            )
        return topic

    def _first(self, topic: str) -> Any:
        for conn, _t, raw in self._reader.messages(connections=self._by_topic[topic]):
            return self._reader.deserialize(raw, conn.msgtype)
        return None

    def _is_depth(self, topic: str) -> bool:
        if self.topics[topic] == COMPRESSED:
            msg = self._first(topic)
            return msg is not None and ("compressedDepth" in str(msg.format) or "depth" in topic)
        msg = self._first(topic)
        return msg is not None and str(msg.encoding) in DEPTH_ENCODINGS

    def _pick_depth(self, topic: str | None) -> str:
        if topic is not None:
            return self._need(topic, IMAGE_TYPES, "--depth-topic")
        images = sorted(t for t, m in self.topics.items() if m in IMAGE_TYPES)
        for key in ("aligned_depth_to_color", "depth"):
            named = [t for t in images if key in t and self._is_depth(t)]
            if named:
                return named[0]
        typed = [t for t in images if self._is_depth(t)]
        if typed:
            return typed[0]
        raise SourceError(
            f"ROS 2 bag {str(self.path)!r} has no depth image topic (sensor_msgs/Image with "
            f"{'/'.join(DEPTH_ENCODINGS)}, or a compressedDepth CompressedImage); topics: "
            + (", ".join(f"{t} [{m}]" for t, m in sorted(self.topics.items())) or "none")
            + " (choose one with --depth-topic)"
        )

    def _pick_color(self, topic: str | None) -> str | None:
        if topic is not None:
            return self._need(topic, IMAGE_TYPES, "--color-topic")
        images = sorted(
            t
            for t, m in self.topics.items()
            if m in IMAGE_TYPES and t != self.depth_topic and "depth" not in t
        )
        images = [t for t in images if not self._is_depth(t)]
        for key in ("color", "rgb", "image"):
            named = [t for t in images if key in t]
            if named:
                return named[0]
        return images[0] if images else None

    def _pick_info(self, topic: str | None) -> str:
        if topic is not None:
            return self._need(topic, (CAMERA_INFO,), "--info-topic")
        infos = sorted(t for t, m in self.topics.items() if m == CAMERA_INFO)
        for near in (self.depth_topic, self.color_topic):
            if near is None:
                continue
            ns = _namespace(near)
            for t in infos:
                if _namespace(t) == ns:
                    return t
        if len(infos) == 1:
            return infos[0]
        raise SourceError(
            f"ROS 2 bag {str(self.path)!r}: "
            + (
                "no sensor_msgs/msg/CameraInfo topic (the intrinsics)"
                if not infos
                else f"several CameraInfo topics ({', '.join(infos)}), none beside the depth topic"
            )
            + "; choose one with --info-topic"
        )

    def _read_intrinsics(self) -> CameraIntrinsics:
        msg = self._first(self.info_topic)
        where = f"ROS 2 bag {str(self.path)!r} topic {self.info_topic!r}"
        if msg is None:
            raise SourceError(f"{where}: no CameraInfo message")
        k = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
        try:
            from perception.frames import ImageShape

            return CameraIntrinsics.from_K(k, ImageShape(int(msg.height), int(msg.width)))
        except Exception as err:
            raise SourceError(f"{where}: {err}") from None

    # -- frames --------------------------------------------------------------------------

    def info(self) -> dict[str, Any]:
        return {
            **super().info(),
            "depth_topic": self.depth_topic,
            "color_topic": self.color_topic,
            "info_topic": self.info_topic,
            "topics": self.topics,
            "unpaired_depth": self.unpaired_depth,
        }

    def close(self) -> None:
        if self._reader is not None:
            try:
                self._reader.close()
            except Exception:  # closing a half-open reader
                pass
            self._reader = None

    def _decode(self, topic: str, msg: Any, depth: bool) -> npt.NDArray[Any]:
        where = f"ROS 2 bag {str(self.path)!r} topic {topic!r}"
        if self.topics[topic] == COMPRESSED:
            return decode_compressed(msg, where, depth)
        arr = decode_image(msg, where)
        if depth != (arr.ndim == 2):
            raise SourceError(
                f"{where}: encoding {msg.encoding!r} is {'colour' if depth else 'depth'}, "
                f"expected {'depth' if depth else 'colour'}"
            )
        return arr

    def _make(self, k: int, depth_msg: Any, color_msg: Any) -> SourceFrame:
        depth = self._decode(self.depth_topic, depth_msg, True)
        intr = self._intrinsics
        assert intr is not None
        if color_msg is not None and self.color_topic is not None:
            color = self._decode(self.color_topic, color_msg, False)
            check_registered(
                color.shape,
                depth.shape,
                f"{self.color_topic!r} of {str(self.path)!r}",
                repr(self.depth_topic),
            )
            warnings: list[str] = []
        else:
            color = grey_from_depth(depth)
            warnings = [f"{self.path}: no colour topic; using a depth shading"]
        if intr.shape != depth.shape:
            raise SourceError(
                f"ROS 2 bag {str(self.path)!r}: CameraInfo {self.info_topic!r} is for "
                f"{intr.width}x{intr.height} but depth {self.depth_topic!r} is "
                f"{depth.shape[1]}x{depth.shape[0]}"
            )
        stamp = _stamp_s(depth_msg)
        try:
            frame = RGBDFrame(color, depth, intr, stamp_s=stamp, frame_id=depth_msg.header.frame_id)
        except Exception as err:
            raise SourceError(f"ROS 2 bag {str(self.path)!r} frame {k}: {err}") from None
        return SourceFrame(frame, k, 0, k, warnings, {"stamp_s": stamp})

    def __iter__(self) -> Iterator[SourceFrame]:
        if self._reader is None:
            raise SourceError(f"ROS 2 bag {str(self.path)!r} is closed")
        topics = [self.depth_topic] + ([self.color_topic] if self.color_topic else [])
        conns = [c for t in topics for c in self._by_topic[t]]
        colours: collections.deque[tuple[float, Any]] = collections.deque(maxlen=16)
        pending: collections.deque[tuple[float, Any]] = collections.deque()
        k = 0
        self.unpaired_depth = 0

        def paired(stamp: float, dmsg: Any) -> SourceFrame | None:
            best = nearest_within(colours, stamp, self.max_dt_s, lambda c: c[0])
            if best is None:
                self.unpaired_depth += 1
                return None
            return self._make(k, dmsg, best[1])

        try:
            for conn, _t, raw in self._reader.messages(connections=conns):
                msg = self._reader.deserialize(raw, conn.msgtype)
                if conn.topic == self.depth_topic:
                    pending.append((_stamp_s(msg), msg))
                else:
                    colours.append((_stamp_s(msg), msg))
                if self.color_topic is None:
                    while pending:
                        yield self._make(k, pending.popleft()[1], None)
                        k += 1
                    continue
                # A depth image is decided once a colour image at or after its stamp (or
                # past the pairing window) has arrived: later ones are only farther away.
                while pending and colours and colours[-1][0] >= pending[0][0]:
                    frame = paired(*pending.popleft())
                    if frame is not None:
                        yield frame
                        k += 1
            while pending:
                frame = paired(*pending.popleft())
                if frame is not None:
                    yield frame
                    k += 1
        except SourceError:
            raise
        except Exception as err:
            raise SourceError(
                f"ROS 2 bag {str(self.path)!r} could not be read after {k} frames "
                f"({type(err).__name__}: {err}): truncated or corrupt"
            ) from None


# -- writing (tests, speed measurement, export) ------------------------------------------


def write_ros2_bag(
    path: Path,
    frames: Sequence[RGBDFrame],
    *,
    storage: str = "mcap",
    depth_encoding: str = "16UC1",
    color_encoding: str | None = "rgb8",
    compressed_color: bool = False,
    depth_topic: str = "/camera/depth/image_raw",
    color_topic: str = "/camera/color/image_raw",
    info_topic: str | None = "/camera/depth/camera_info",
    color_frames: Sequence[npt.NDArray[np.uint8]] | None = None,
) -> Path:
    """A ROS 2 bag folder at `path` with the frames' depth (16UC1 mm or 32FC1 m), colour
    (`color_encoding` raw, or JPEG `compressed_color`; None: none) and CameraInfo, stamped
    with each frame's `stamp_s`. `storage`: mcap or sqlite3. `color_frames` overrides the
    colour images (e.g. of another size). Returns `path`."""
    import cv2
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    Image, Compressed, Info = T[IMAGE], T[COMPRESSED], T[CAMERA_INFO]
    Roi = T["sensor_msgs/msg/RegionOfInterest"]
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        c_depth = w.add_connection(depth_topic, IMAGE, typestore=ts)
        c_info = w.add_connection(info_topic, CAMERA_INFO, typestore=ts) if info_topic else None
        c_color = None
        if color_encoding is not None:
            c_color = w.add_connection(
                color_topic + ("/compressed" if compressed_color else ""),
                COMPRESSED if compressed_color else IMAGE,
                typestore=ts,
            )
        for k, f in enumerate(frames):
            sec = int(np.floor(f.stamp_s))
            ns = int(round((f.stamp_s - sec) * 1e9))
            t_ns = sec * 1_000_000_000 + ns
            hdr = Header(stamp=Time(sec=sec, nanosec=ns), frame_id="camera_depth_optical_frame")
            h, wd = f.shape
            if depth_encoding == "16UC1":
                raw = np.round(np.nan_to_num(f.depth_m) * 1000.0).clip(0, 65535).astype("<u2")
                step = 2 * wd
            else:
                raw = np.nan_to_num(f.depth_m).astype("<f4")
                step = 4 * wd
            img = Image(
                header=hdr,
                height=h,
                width=wd,
                encoding=depth_encoding,
                is_bigendian=0,
                step=step,
                data=np.frombuffer(raw.tobytes(), dtype=np.uint8),
            )
            if c_info is not None and k == 0:
                K = f.intrinsics
                info = Info(
                    header=hdr,
                    height=h,
                    width=wd,
                    distortion_model="plumb_bob",
                    d=np.zeros(5),
                    k=np.asarray(K.K, dtype=np.float64).reshape(-1),
                    r=np.eye(3).reshape(-1),
                    p=np.array([K.fx, 0, K.cx, 0, 0, K.fy, K.cy, 0, 0, 0, 1, 0], dtype=np.float64),
                    binning_x=0,
                    binning_y=0,
                    roi=Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
                )
                w.write(c_info, t_ns, ts.serialize_cdr(info, CAMERA_INFO))
            w.write(c_depth, t_ns, ts.serialize_cdr(img, IMAGE))
            if c_color is not None:
                col = f.color if color_frames is None else color_frames[k]
                if compressed_color:
                    _ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(col[:, :, ::-1]))
                    msg = Compressed(
                        header=hdr,
                        format="rgb8; jpeg compressed bgr8",
                        data=np.asarray(buf, dtype=np.uint8).reshape(-1),
                    )
                    w.write(c_color, t_ns, ts.serialize_cdr(msg, COMPRESSED))
                else:
                    enc = str(color_encoding)
                    px = {"rgb8": col, "bgr8": col[:, :, ::-1], "mono8": col[:, :, :1]}[enc]
                    px = np.ascontiguousarray(px)
                    ch, cw = px.shape[:2]
                    msg = Image(
                        header=hdr,
                        height=ch,
                        width=cw,
                        encoding=enc,
                        is_bigendian=0,
                        step=cw * px.shape[2],
                        data=px.reshape(-1),
                    )
                    w.write(c_color, t_ns, ts.serialize_cdr(msg, IMAGE))
    return Path(path)
