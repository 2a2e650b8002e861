"""MCAP files of foxglove protobuf messages (our `job.mcap`) as RGB-D frames.

Reads `foxglove.RawImage` topics (depth: 32FC1 m or 16UC1 mm; colour: rgb8, bgr8, rgba8,
bgra8, mono8) and `foxglove.CameraCalibration`, decoding each message with the protobuf
schema the file carries (no generated code). Topics: `--depth-topic` / `--color-topic` /
`--info-topic`, else found by schema and encoding (our recorder's `/camera/depth`,
`/camera/rgb`, `/camera/calibration`). A depth image is paired with the colour image and the
calibration of the same timestamp (within `max_dt_s`).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from perception.frames import CameraIntrinsics, ImageShape, RGBDFrame, depth_from_mm
from perception.sources.base import (
    SourceBase,
    SourceError,
    SourceFrame,
    check_registered,
    grey_from_depth,
    nearest_within,
)

RAW_IMAGE = "foxglove.RawImage"
CALIBRATION = "foxglove.CameraCalibration"
_BPP = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "16UC1": 2, "32FC1": 4}


def protobuf_decoder(schema: Any) -> Any:
    """A function bytes -> message for an MCAP protobuf schema (a FileDescriptorSet)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    todo = list(fds.file)
    while todo:  # dependencies first, whatever order the set lists them in
        left = []
        for fd in todo:
            try:
                pool.Add(fd)
            except TypeError:
                left.append(fd)
        if len(left) == len(todo):
            raise SourceError(f"protobuf schema {schema.name!r}: unresolved imports")
        todo = left
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
    return cls.FromString


def is_foxglove_mcap(path: Path) -> bool:
    """Whether an MCAP file holds protobuf (foxglove) messages rather than ROS 2 ones."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:
        return False
    if summary is None:
        return False
    return any(s.encoding == "protobuf" for s in summary.schemas.values())


def _image(msg: Any, where: str) -> npt.NDArray[Any]:
    enc = msg.encoding
    if enc not in _BPP:
        raise SourceError(f"{where}: RawImage encoding {enc!r} is not supported")
    h, w, step, bpp = int(msg.height), int(msg.width), int(msg.step), _BPP[enc]
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if h <= 0 or w <= 0 or step < w * bpp or data.size < step * h:
        raise SourceError(f"{where}: {enc} image {w}x{h} has {data.size} bytes: truncated")
    rows = data[: step * h].reshape(h, step)[:, : w * bpp]
    if enc == "16UC1":
        return depth_from_mm(np.ascontiguousarray(rows).view("<u2").reshape(h, w))
    if enc == "32FC1":
        d = np.ascontiguousarray(rows).view("<f4").reshape(h, w)
        return np.where(np.isfinite(d), d, np.float32(0.0)).astype(np.float32)
    px = rows.reshape(h, w, bpp)
    if enc == "mono8":
        return np.repeat(px, 3, axis=2)
    if enc.startswith("bgr"):
        return np.ascontiguousarray(px[:, :, 2::-1])
    return np.ascontiguousarray(px[:, :, :3])


def _ts_ns(msg: Any) -> int:
    return int(msg.timestamp.seconds) * 1_000_000_000 + int(msg.timestamp.nanos)


class FoxgloveMcapSource(SourceBase):
    """RGB-D frames from an MCAP of foxglove messages (see the module docstring)."""

    kind = "mcap"

    def __init__(
        self,
        path: Path,
        depth_topic: str | None = None,
        color_topic: str | None = None,
        info_topic: str | None = None,
        max_dt_s: float = 0.02,
    ) -> None:
        super().__init__(path)
        from mcap.reader import make_reader

        if not self.path.is_file():
            raise SourceError(f"missing MCAP file {str(self.path)!r}")
        self.max_dt_ns = int(max_dt_s * 1e9)
        try:
            with open(self.path, "rb") as f:
                summary = make_reader(f).get_summary()
        except Exception as err:
            raise SourceError(
                f"MCAP {str(self.path)!r} could not be read ({type(err).__name__}: {err}): "
                "truncated or corrupt"
            ) from None
        if summary is None:
            raise SourceError(f"MCAP {str(self.path)!r} has no summary: truncated?")
        self._schemas = summary.schemas
        self.topics: dict[str, str] = {}
        self._schema_of: dict[str, Any] = {}
        for ch in summary.channels.values():
            sc = summary.schemas.get(ch.schema_id)
            self.topics[ch.topic] = sc.name if sc else ""
            if sc is not None:
                self._schema_of[ch.topic] = sc
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
        self.frame_count = 0
        raw = sorted(t for t, s in self.topics.items() if s == RAW_IMAGE)
        self.depth_topic = self._pick(depth_topic, raw, "depth", RAW_IMAGE, "--depth-topic")
        rest = [t for t in raw if t != self.depth_topic]
        self.color_topic = self._pick(color_topic, rest, "color", RAW_IMAGE, "--color-topic", True)
        cal = sorted(t for t, s in self.topics.items() if s == CALIBRATION)
        self.info_topic = self._pick(info_topic, cal, "calib", CALIBRATION, "--info-topic")
        for cid, ch in summary.channels.items():
            if ch.topic == self.depth_topic:
                self.frame_count = int(counts.get(cid, 0))

    def _pick(
        self,
        given: str | None,
        cands: list[str],
        key: str,
        schema: str,
        flag: str,
        optional: bool = False,
    ) -> Any:
        if given is not None:
            if self.topics.get(given) != schema:
                raise SourceError(
                    f"MCAP {str(self.path)!r}: {flag} {given!r} is not a {schema} topic; "
                    f"{schema} topics: {', '.join(cands) or 'none'}"
                )
            return given
        named = [t for t in cands if key in t or (key == "color" and "rgb" in t)]
        if named:
            return named[0]
        if key == "color" and cands:
            return cands[0]
        if optional:
            return None
        raise SourceError(
            f"MCAP {str(self.path)!r} has no {key} topic ({schema}); topics: "
            + ", ".join(f"{t} [{s}]" for t, s in sorted(self.topics.items()))
            + f" (choose one with {flag})"
        )

    def info(self) -> dict[str, Any]:
        return {
            **super().info(),
            "depth_topic": self.depth_topic,
            "color_topic": self.color_topic,
            "info_topic": self.info_topic,
            "frames": self.frame_count,
        }

    def __iter__(self) -> Iterator[SourceFrame]:
        from mcap.reader import make_reader

        topics = [t for t in (self.depth_topic, self.color_topic, self.info_topic) if t]
        dec = {t: protobuf_decoder(self._schema_of[t]) for t in topics}
        colours: dict[int, Any] = {}
        calib: dict[int, Any] = {}
        depths: list[tuple[int, Any]] = []
        k = 0
        try:
            with open(self.path, "rb") as f:
                for _sc, ch, m in make_reader(f).iter_messages(topics=topics, log_time_order=True):
                    msg = dec[ch.topic](m.data)
                    t = _ts_ns(msg)
                    if ch.topic == self.depth_topic:
                        depths.append((t, msg))
                    elif ch.topic == self.color_topic:
                        colours[t] = msg
                    else:
                        calib[t] = msg
                    # Resolve depth images whose colour and calibration have arrived.
                    while depths:
                        td, dmsg = depths[0]
                        cm = self._near(colours, td) if self.color_topic else True
                        km = self._near(calib, td)
                        if cm is None or km is None:
                            break
                        depths.pop(0)
                        yield self._make(k, td, dmsg, None if cm is True else cm, km)
                        k += 1
                        colours = {tt: v for tt, v in colours.items() if tt > td - self.max_dt_ns}
        except SourceError:
            raise
        except Exception as err:
            raise SourceError(
                f"MCAP {str(self.path)!r} could not be read after {k} frames "
                f"({type(err).__name__}: {err}): truncated or corrupt"
            ) from None
        if depths:
            raise SourceError(
                f"MCAP {str(self.path)!r}: {len(depths)} depth images on {self.depth_topic!r} "
                f"have no {'colour image or ' if self.color_topic else ''}calibration within "
                f"{self.max_dt_ns / 1e6:g} ms"
            )

    def _near(self, msgs: dict[int, Any], t: int) -> Any:
        best = nearest_within(msgs, t, self.max_dt_ns, float)
        return None if best is None else msgs[best]

    def _make(self, k: int, t_ns: int, dmsg: Any, cmsg: Any, kmsg: Any) -> SourceFrame:
        where = f"MCAP {str(self.path)!r}"
        depth = _image(dmsg, f"{where} topic {self.depth_topic!r}")
        K = list(kmsg.K)
        try:
            intr = CameraIntrinsics.from_K(K, ImageShape(int(kmsg.height), int(kmsg.width)))
        except Exception as err:
            raise SourceError(f"{where} topic {self.info_topic!r}: {err}") from None
        warnings: list[str] = []
        if cmsg is not None:
            color = _image(cmsg, f"{where} topic {self.color_topic!r}")
            check_registered(
                color.shape, depth.shape, repr(self.color_topic), repr(self.depth_topic)
            )
        else:
            color = grey_from_depth(depth)
            warnings.append(f"{self.path}: no colour topic; using a depth shading")
        self._intrinsics = intr
        try:
            frame = RGBDFrame(color, depth, intr, stamp_s=t_ns / 1e9, frame_id=dmsg.frame_id)
        except Exception as err:
            raise SourceError(f"{where} frame {k}: {err}") from None
        return SourceFrame(frame, k, 0, k, warnings, {"stamp_ns": t_ns})
