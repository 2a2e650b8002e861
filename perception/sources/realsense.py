"""RealSense recordings (SDK 2.59 `.db3`, older SDKs' ROS 1 `.bag`) played with pyrealsense2.

pyrealsense2 is the `cameras` extra: it is imported only when a recording is opened, and a
missing SDK is a `MissingExtraSourceError` naming the extra. Recognising a RealSense
recording needs no SDK (`is_realsense_db3`, `is_realsense_bag`), so `detect_kind` sends a
RealSense `.db3`/`.bag` here and a ROS 2 `.db3` to the rosbags reader.

Playback: the recording is loaded as a playback device, not in real time (every frame is
delivered; the SDK waits for the reader). The depth sensor's z16 stream and the colour
stream (rgb8, bgr8, rgba8, bgra8) are read; each depth frame is paired with the colour frame
nearest in timestamp within `max_dt_s` (default: half the depth stream's frame period),
unpaired depth frames are skipped and counted (`info()["unpaired_depth"]`). Depth is aligned
to colour with `rs.align` as the live driver does (`drivers/realsense.py`), unless the
recording is already registered (same intrinsics and identity depth-to-colour extrinsics,
where alignment is the identity). Depth units come from the depth sensor's scale, the
intrinsics from the colour stream profile, the stamps from the frames' timestamps (ms).
"""

from __future__ import annotations

import collections
import importlib
import queue
import sqlite3
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from perception.frames import CameraIntrinsics, RGBDFrame, depth_from_mm
from perception.sources.base import (
    SourceBase,
    SourceError,
    SourceFrame,
    check_registered,
    grey_from_depth,
    nearest_within,
)

EXTRA = "cameras"
_COLOUR_FORMATS = ("rgb8", "bgr8", "rgba8", "bgra8")
#: After the playback reports stopped, this long without a frame ends the recording.
_END_QUIET_S = 0.25


class MissingExtraSourceError(SourceError):
    """The recording needs an optional dependency group that is not installed."""

    code = "missing_extra"

    def __init__(self, path: Path, module: str = "pyrealsense2", extra: str = EXTRA) -> None:
        super().__init__(
            f"RealSense recording {str(path)!r} needs the Python module {module!r} (the SDK's "
            f"playback), which is not installed: install the extra with "
            f"`pip install 'rebar-cell[{extra}]'`"
        )
        self.module = module
        self.extra = extra


def sdk_available() -> bool:
    try:
        importlib.import_module("pyrealsense2")
    except ImportError:
        return False
    return True


def _import_sdk(path: Path) -> Any:
    try:
        return importlib.import_module("pyrealsense2")
    except ImportError:
        raise MissingExtraSourceError(path) from None


def is_realsense_db3(path: Path) -> bool:
    """A `.db3` written by the RealSense SDK (topics `/file_version` and `/device_<n>/...`),
    as opposed to a ROS 2 bag of sensor_msgs; False for anything not a readable sqlite3."""
    try:
        con = sqlite3.connect(f"file:{Path(path)}?mode=ro", uri=True)
        try:
            names = [str(r[0]) for r in con.execute("SELECT name FROM topics")]
        finally:
            con.close()
    except sqlite3.Error:
        # Truncated or corrupt: go by the SDK's topic names in the first pages, so the
        # RealSense reader reports the damage.
        try:
            with Path(path).open("rb") as fh:
                head = fh.read(1 << 20)
        except OSError:
            return False
        return head.startswith(b"SQLite format 3") and b"/device_0/sensor_" in head
    return "/file_version" in names and any(n.startswith("/device_") for n in names)


def is_realsense_bag(path: Path, window: int = 1 << 20) -> bool:
    """A ROS 1 bag written by the RealSense SDK: the `#ROSBAG V2.0` header and the SDK's
    `/file_version` or `/device_0/` topics in its first or last `window` bytes (chunks and
    the connection index name the topics)."""
    p = Path(path)
    try:
        size = p.stat().st_size
        with p.open("rb") as fh:
            head = fh.read(window)
            if not head.startswith(b"#ROSBAG V2.0"):
                return False
            tail = b""
            if size > window:
                fh.seek(max(window, size - window))
                tail = fh.read(window)
    except OSError:
        return False
    return any(b"/file_version" in b or b"/device_0/" in b for b in (head, tail))


def _intrinsics(rs_intr: Any) -> CameraIntrinsics:
    return CameraIntrinsics(
        fx=float(rs_intr.fx),
        fy=float(rs_intr.fy),
        cx=float(rs_intr.ppx),
        cy=float(rs_intr.ppy),
        width=int(rs_intr.width),
        height=int(rs_intr.height),
    )


def _fmt(profile: Any) -> str:
    return str(profile.format()).rsplit(".", 1)[-1]


class RealSenseSource(SourceBase):
    """The depth/colour frames of a RealSense recording (`.db3` or `.bag`), depth aligned to
    colour. `align=False` keeps depth on its own grid (only when the sizes agree)."""

    kind = "realsense"

    def __init__(
        self,
        path: Path,
        max_dt_s: float | None = None,
        align: bool = True,
        timeout_s: float = 10.0,
    ) -> None:
        super().__init__(path)
        if not self.path.is_file():
            raise SourceError(f"RealSense recording {str(self.path)!r} does not exist")
        self._rs = _import_sdk(self.path)
        self.max_dt_s = max_dt_s
        self.align = align
        self.timeout_s = timeout_s
        self._unpaired = 0
        self._frames = 0
        self._facts: dict[str, Any] = {}
        # Open once to check the recording and learn its streams (cheap: no frames read).
        dev, depth_sensor, depth_prof, colour_sensor, colour_prof = self._open()
        try:
            self._intrinsics = _intrinsics(
                colour_prof.as_video_stream_profile().get_intrinsics()
                if colour_prof is not None
                else depth_prof.as_video_stream_profile().get_intrinsics()
            )
        finally:
            del dev, depth_sensor, colour_sensor

    # -- opening ---------------------------------------------------------------------------

    def _open(self) -> tuple[Any, Any, Any, Any, Any]:
        rs = self._rs
        where = f"RealSense recording {str(self.path)!r}"
        try:
            dev = rs.context().load_device(str(self.path))
        except RuntimeError as err:
            raise SourceError(
                f"{where} could not be opened ({err}): truncated, corrupt or not a recording"
            ) from None
        depth_sensor: Any = None
        depth_prof: Any = None
        colour_sensor: Any = None
        colour_prof: Any = None
        streams: list[str] = []
        for s in dev.query_sensors():
            for p in s.get_stream_profiles():
                name = str(p.stream_type()).rsplit(".", 1)[-1]
                streams.append(f"{name} {_fmt(p)}")
                if name == "depth" and _fmt(p) == "z16" and depth_prof is None:
                    depth_sensor, depth_prof = s, p
                elif name == "color" and _fmt(p) in _COLOUR_FORMATS and colour_prof is None:
                    colour_sensor, colour_prof = s, p
        if depth_prof is None:
            raise SourceError(f"{where} has no z16 depth stream; streams: {', '.join(streams)}")
        try:
            scale_m = float(depth_sensor.as_depth_sensor().get_depth_scale())
        except RuntimeError as err:
            raise SourceError(f"{where}: the depth sensor has no depth scale ({err})") from None
        if not (scale_m > 0 and np.isfinite(scale_m)):
            raise SourceError(f"{where}: depth scale {scale_m!r} m/unit, expected > 0")
        fps = int(depth_prof.fps()) or 30
        self._facts = {
            "streams": streams,
            "depth_scale_m": scale_m,
            "depth_fps": fps,
            "color_format": None if colour_prof is None else _fmt(colour_prof),
        }
        self._depth_scale_m = scale_m
        self._registered = colour_prof is None or self._is_registered(depth_prof, colour_prof)
        self._facts["registered"] = self._registered
        return dev, depth_sensor, depth_prof, colour_sensor, colour_prof

    @staticmethod
    def _is_registered(depth_prof: Any, colour_prof: Any) -> bool:
        di = depth_prof.as_video_stream_profile().get_intrinsics()
        ci = colour_prof.as_video_stream_profile().get_intrinsics()
        same = (di.width, di.height) == (ci.width, ci.height) and np.allclose(
            [di.fx, di.fy, di.ppx, di.ppy], [ci.fx, ci.fy, ci.ppx, ci.ppy]
        )
        if not same:
            return False
        try:
            ext = depth_prof.get_extrinsics_to(colour_prof)
        except RuntimeError:
            return False
        return bool(
            np.allclose(np.asarray(ext.rotation), np.eye(3).reshape(-1), atol=1e-9)
            and np.allclose(np.asarray(ext.translation), 0.0, atol=1e-9)
        )

    def info(self) -> dict[str, Any]:
        return {
            **super().info(),
            **self._facts,
            "frames": self._frames,
            "unpaired_depth": self._unpaired,
        }

    # -- reading ---------------------------------------------------------------------------

    def __iter__(self) -> Iterator[SourceFrame]:
        rs = self._rs
        where = f"RealSense recording {str(self.path)!r}"
        dev, depth_sensor, depth_prof, colour_sensor, colour_prof = self._open()
        playback = dev.as_playback()
        playback.set_real_time(False)
        fps = self._facts["depth_fps"]
        max_dt_ms = 1e3 * (self.max_dt_s if self.max_dt_s is not None else 0.5 / fps)
        # Bounded: a blocked callback holds the (non-real-time) playback back.
        q: queue.Queue[Any] = queue.Queue(maxsize=4)
        stop = threading.Event()

        def callback(tag: str) -> Any:
            def put(f: Any) -> None:
                f.keep()
                while not stop.is_set():
                    try:
                        q.put((tag, f), timeout=0.1)
                        return
                    except queue.Full:
                        continue

            return put

        sensors = [(depth_sensor, depth_prof, "d")]
        if colour_prof is not None:
            sensors.append((colour_sensor, colour_prof, "c"))
        combine_out = rs.frame_queue(2, keep_frames=True)
        pair: list[Any] = []
        combiner = rs.processing_block(
            lambda f, src: src.frame_ready(src.allocate_composite_frame(pair))
        )
        combiner.start(combine_out)
        aligner = rs.align(rs.stream.color)
        started: list[Any] = []
        self._unpaired = 0
        self._frames = 0
        try:
            # Paused while the sensors start: the first one started would otherwise play
            # frames before the others listen.
            playback.pause()
            for s, p, tag in sensors:
                s.open(p)
                s.start(callback(tag))
                started.append(s)
            playback.resume()
            depths: collections.deque[Any] = collections.deque()
            colours: collections.deque[Any] = collections.deque()
            ended = False
            k = 0
            quiet_s = waited = 0.0
            while True:
                if not ended:
                    try:
                        item = q.get(timeout=0.05)
                    except queue.Empty:
                        # The reader stops before the sensors' dispatch threads have handed
                        # over their last frames: the end is "stopped" and quiet for a while.
                        stopped = str(playback.current_status()).endswith("stopped")
                        quiet_s = quiet_s + 0.05 if stopped else 0.0
                        if quiet_s >= _END_QUIET_S:
                            ended = True
                        elif not stopped and quiet_s == 0.0:
                            waited += 0.05
                            if waited > self.timeout_s:
                                raise SourceError(
                                    f"{where}: no frame for {self.timeout_s:g} s after "
                                    f"{self._frames} frames (playback stalled)"
                                ) from None
                        continue
                    quiet_s = waited = 0.0
                    tag, f = item
                    (depths if tag == "d" else colours).append(f)
                while depths:
                    d = depths[0]
                    t = float(d.get_timestamp())
                    if colour_prof is None:
                        depths.popleft()
                        yield self._frame(d, None, k, aligner, combiner, combine_out, pair)
                        k += 1
                        continue
                    later = [c for c in colours if float(c.get_timestamp()) >= t]
                    if not later and not ended:
                        break  # wait for a colour frame at or after this depth frame
                    depths.popleft()
                    best = nearest_within(colours, t, max_dt_ms, lambda c: float(c.get_timestamp()))
                    if best is None:
                        self._unpaired += 1
                        continue
                    # Older colour frames can no longer be the nearest to a later depth frame.
                    while colours and colours[0] is not best:
                        colours.popleft()
                    yield self._frame(d, best, k, aligner, combiner, combine_out, pair)
                    k += 1
                if ended and not depths:
                    break
        except RuntimeError as err:
            raise SourceError(
                f"{where} could not be read after {self._frames} frames ({err}): truncated "
                "or corrupt"
            ) from None
        finally:
            stop.set()
            for s in started:
                try:
                    s.stop()
                    s.close()
                except RuntimeError:
                    pass
            del dev

    def _frame(
        self,
        depth: Any,
        colour: Any,
        k: int,
        aligner: Any,
        combiner: Any,
        combine_out: Any,
        pair: list[Any],
    ) -> SourceFrame:
        if colour is not None and self.align and not self._registered:
            pair[:] = [depth, colour]
            combiner.invoke(depth)
            fs = combine_out.wait_for_frame(int(self.timeout_s * 1000)).as_frameset()
            aligned = aligner.process(fs)
            depth_f, colour_f = aligned.get_depth_frame(), aligned.get_color_frame()
            pair.clear()
        else:
            depth_f, colour_f = depth, colour
        depth_m = depth_from_mm(np.asanyarray(depth_f.get_data()), 1e3 * self._depth_scale_m)
        if colour_f is None:
            color = grey_from_depth(depth_m)
        else:
            img = np.asanyarray(colour_f.get_data())
            fmt = _fmt(colour_f.get_profile())
            if fmt.startswith("bgr"):
                img = img[:, :, 2::-1]
            color = np.ascontiguousarray(img[:, :, :3])
        if color.shape[:2] != depth_m.shape:
            check_registered(color.shape, depth_m.shape, "colour stream", "depth stream")
        if colour_f is not None:
            intr = _intrinsics(colour_f.get_profile().as_video_stream_profile().get_intrinsics())
        else:
            intr = _intrinsics(depth_f.get_profile().as_video_stream_profile().get_intrinsics())
        self._intrinsics = intr
        stamp_s = 1e-3 * float(depth.get_timestamp())
        frame = RGBDFrame(
            color=color,
            depth_m=np.ascontiguousarray(depth_m),
            intrinsics=intr,
            stamp_s=stamp_s,
            frame_id="camera_color_optical_frame",
        )
        self._frames += 1
        info: dict[str, Any] = {"depth_frame_number": int(depth.get_frame_number())}
        if colour is not None:
            info["color_frame_number"] = int(colour.get_frame_number())
            info["dt_ms"] = float(colour.get_timestamp()) - float(depth.get_timestamp())
        return SourceFrame(frame, k, 0, k, [], info)


def write_realsense_recording(
    path: Path,
    depth_raw: list[Any],
    color_rgb: list[Any],
    depth_intrinsics: CameraIntrinsics,
    color_intrinsics: CameraIntrinsics | None = None,
    depth_scale_m: float = 0.001,
    stamps_s: list[float] | None = None,
    fps: int = 30,
    depth_to_color_translation_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> Path:
    """Record frames through the SDK's own recorder (a `software_device` with a z16 depth
    and an rgb8 colour sensor): what SDK 2.59 writes as `.db3`. The tests and the speed
    measurement use it; needs pyrealsense2."""
    rs = _import_sdk(Path(path))
    color_intrinsics = color_intrinsics or depth_intrinsics

    def rs_intr(k: CameraIntrinsics) -> Any:
        i = rs.intrinsics()
        i.width, i.height = int(k.width), int(k.height)
        i.fx, i.fy, i.ppx, i.ppy = float(k.fx), float(k.fy), float(k.cx), float(k.cy)
        i.model = rs.distortion.none
        i.coeffs = [0.0] * 5
        return i

    def stream(kind: Any, uid: int, k: CameraIntrinsics, fmt: Any, bpp: int) -> Any:
        v = rs.video_stream()
        v.type, v.index, v.uid = kind, 0, uid
        v.width, v.height, v.fps, v.bpp, v.fmt = int(k.width), int(k.height), fps, bpp, fmt
        v.intrinsics = rs_intr(k)
        return v

    dev = rs.software_device()
    ds, cs = dev.add_sensor("Stereo Module"), dev.add_sensor("RGB Camera")
    dp = ds.add_video_stream(stream(rs.stream.depth, 0, depth_intrinsics, rs.format.z16, 2))
    cp = cs.add_video_stream(stream(rs.stream.color, 1, color_intrinsics, rs.format.rgb8, 3))
    ds.add_read_only_option(rs.option.depth_units, float(depth_scale_m))
    ext = rs.extrinsics()
    ext.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    ext.translation = [float(t) for t in depth_to_color_translation_m]
    dp.register_extrinsics_to(cp, ext)
    recorder = rs.recorder(str(path), dev)
    ds.open(dp)
    cs.open(cp)
    ds.start(lambda f: None)
    cs.start(lambda f: None)
    stamps = stamps_s if stamps_s is not None else [k / fps for k in range(len(depth_raw))]
    keep: list[Any] = []
    for k, (d, c) in enumerate(zip(depth_raw, color_rgb, strict=True)):
        for sensor, prof, arr, bpp in ((ds, dp, d, 2), (cs, cp, c, 3)):
            a = np.ascontiguousarray(arr)
            keep.append(a)
            f = rs.software_video_frame()
            f.pixels = a
            f.bpp = bpp
            f.stride = int(a.shape[1]) * bpp
            f.timestamp = 1e3 * float(stamps[k])
            f.domain = rs.timestamp_domain.hardware_clock
            f.frame_number = k
            f.profile = prof.as_video_stream_profile()
            if sensor is ds:
                f.depth_units = float(depth_scale_m)
            sensor.on_video_frame(f)
    ds.stop()
    cs.stop()
    ds.close()
    cs.close()
    del recorder
    return Path(path)
