"""An RGB-D camera on another computer, over zenoh, and the publisher that feeds it.

The camera node publishes each frame (encoded by `drivers.protocol.rgbd_codec`) on
`rebar/<cell_id>/camera/<name>/rgbd`. `ZenohCamera` keeps only the newest payload and
decodes it when `read()` asks, so a slow consumer never queues stale frames and never pays
for frames it skips.

Frame age without synchronised clocks: the publisher writes how old the frame was when it
sent it (`age_s`); the subscriber adds the time since arrival on its own monotonic clock.
Network transit is not included (sub-millisecond on the cell's LAN). Frames missing from the
publisher's sequence are counted as dropped, and frames already older than
`max_latency_s` on arrival as late.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass
from typing import Any, Literal

import zenoh

from drivers.errors import DriverConfigError, NoFrame, NotConnected, StaleFrame
from drivers.interfaces import CameraStats, RGBDCamera
from drivers.protocol.rgbd_codec import (
    CodecError,
    ColorEncoding,
    DepthEncoding,
    FrameHeader,
    decode_header,
    decode_rgbd,
    encode_rgbd,
)
from perception.frames import CameraIntrinsics, RGBDFrame

log = logging.getLogger(__name__)


def camera_key(cell_id: str, name: str) -> str:
    for label, value in (("cell_id", cell_id), ("name", name)):
        if not value or any(c in value for c in "/*$?#"):
            raise DriverConfigError(f"camera {label}={value!r}: expected a plain key chunk")
    return f"rebar/{cell_id}/camera/{name}/rgbd"


def make_zenoh_config(
    mode: str = "peer",
    connect: tuple[str, ...] = (),
    listen: tuple[str, ...] = (),
    multicast_scouting: bool = False,
) -> zenoh.Config:
    """A zenoh session config that listens and connects only where it is told to."""
    if mode not in ("peer", "client", "router"):
        raise DriverConfigError(f"zenoh mode {mode!r}: expected peer, client or router")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return conf


@dataclass(frozen=True)
class ZenohCameraConfig:
    cell_id: str = "sim"
    name: str = "camera"
    mode: Literal["peer", "client", "router"] = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ("tcp/127.0.0.1:0",)
    multicast_scouting: bool = False
    #: A frame already older than this on arrival counts as late.
    max_latency_s: float = 0.2
    #: Default wait in `read()` and for the first frame's intrinsics.
    timeout_s: float = 2.0


@dataclass
class _Slot:
    payload: bytes
    header: FrameHeader
    received_s: float  # local monotonic
    frame: RGBDFrame | None = None


class ZenohCamera(RGBDCamera):
    def __init__(self, config: ZenohCameraConfig, session: zenoh.Session | None = None) -> None:
        self.config = config
        self.key = camera_key(config.cell_id, config.name)
        self._external_session = session
        self._session: zenoh.Session | None = None
        self._subscriber: Any = None
        self._cond = threading.Condition()
        self._slot: _Slot | None = None
        self._last_seq: int | None = None
        self._stats = CameraStats()
        self._intrinsics: CameraIntrinsics | None = None

    # -- lifecycle -----------------------------------------------------------------------

    def connect(self) -> None:
        if self._session is not None:
            return
        c = self.config
        if self._external_session is not None:
            self._session = self._external_session
        else:
            self._session = zenoh.open(
                make_zenoh_config(c.mode, c.connect, c.listen, c.multicast_scouting)
            )
        self._subscriber = self._session.declare_subscriber(self.key, self._on_sample)

    def close(self) -> None:
        sub, self._subscriber = self._subscriber, None
        session, self._session = self._session, None
        try:
            if sub is not None:
                sub.undeclare()
            if session is not None and session is not self._external_session:
                session.close()  # type: ignore[no-untyped-call]
        except Exception as err:
            log.debug("zenoh camera close: %s", err)

    @property
    def is_connected(self) -> bool:
        return self._session is not None

    # -- arrival (zenoh thread) ----------------------------------------------------------

    def _on_sample(self, sample: zenoh.Sample) -> None:
        received_s = time.monotonic()
        payload = sample.payload.to_bytes()
        try:
            header = decode_header(payload)
        except CodecError as err:
            with self._cond:
                self._stats.decode_errors += 1
            log.warning("zenoh camera %s: bad payload: %s", self.key, err)
            return
        with self._cond:
            st = self._stats
            st.received += 1
            if self._last_seq is not None:
                gap = header.seq - self._last_seq - 1
                if gap > 0:
                    st.dropped += gap
                elif gap < -1:
                    log.info("zenoh camera %s: publisher restarted (seq %d)", self.key, header.seq)
            self._last_seq = header.seq
            if header.age_s > self.config.max_latency_s:
                st.late += 1
            self._slot = _Slot(payload, header, received_s)
            self._cond.notify_all()

    # -- reading -------------------------------------------------------------------------

    def _age_s(self, slot: _Slot, now_s: float) -> float:
        return slot.header.age_s + (now_s - slot.received_s)

    def read(self, max_age_s: float, timeout_s: float | None = None) -> RGBDFrame:
        if self._session is None:
            raise NotConnected(f"zenoh camera {self.key}: not connected (call connect() first)")
        timeout = self.config.timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                slot = self._slot
                now = time.monotonic()
                if slot is not None and self._age_s(slot, now) <= max_age_s:
                    break
                if now >= deadline:
                    if slot is None:
                        raise NoFrame(f"zenoh camera {self.key}: no frame within {timeout:.3g} s")
                    self._stats.stale_reads += 1
                    age = self._age_s(slot, now)
                    raise StaleFrame(
                        f"zenoh camera {self.key}: newest frame is {age:.3f} s old "
                        f"(max_age_s={max_age_s})",
                        age_s=age,
                    )
                self._cond.wait(deadline - now)
        if slot.frame is None:
            try:
                _, slot.frame = decode_rgbd(slot.payload)
            except CodecError:
                with self._cond:
                    self._stats.decode_errors += 1
                    if self._slot is slot:
                        self._slot = None
                raise
            self._intrinsics = slot.frame.intrinsics
        return slot.frame

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """Known from the first frame; waits up to the config timeout for it."""
        if self._intrinsics is None:
            # `read` records the intrinsics of the frame it decodes; that frame carries them.
            return self.read(max_age_s=float("inf")).intrinsics
        return self._intrinsics

    def stats(self) -> CameraStats:
        with self._cond:
            s = self._stats
            return CameraStats(s.received, s.dropped, s.late, s.decode_errors, s.stale_reads)


class ZenohCameraPublisher:
    """The camera node's side: encodes frames and puts them on the camera's key."""

    def __init__(
        self,
        cell_id: str,
        name: str,
        session: zenoh.Session | None = None,
        config: zenoh.Config | None = None,
        color_encoding: ColorEncoding = ColorEncoding.JPEG,
        depth_encoding: DepthEncoding = DepthEncoding.PNG,
        depth_scale_mm: float = 1.0,
        jpeg_quality: int = 90,
    ) -> None:
        self.key = camera_key(cell_id, name)
        self._own_session = session is None
        self._session = (
            session if session is not None else zenoh.open(config or make_zenoh_config())
        )
        # Camera frames are a stream where only the newest matters: drop rather than block.
        self._publisher = self._session.declare_publisher(
            self.key, congestion_control=zenoh.CongestionControl.DROP
        )
        self.color_encoding = color_encoding
        self.depth_encoding = depth_encoding
        self.depth_scale_mm = depth_scale_mm
        self.jpeg_quality = jpeg_quality
        self.seq = 0
        self.bytes_sent = 0

    def publish(self, frame: RGBDFrame, age_s: float = 0.0) -> int:
        """Encode and send `frame`, `age_s` old now; returns the payload size in bytes."""
        payload = encode_rgbd(
            frame,
            self.seq,
            age_s=age_s,
            color_encoding=self.color_encoding,
            depth_encoding=self.depth_encoding,
            depth_scale_mm=self.depth_scale_mm,
            jpeg_quality=self.jpeg_quality,
        )
        self._publisher.put(payload)
        self.seq += 1
        self.bytes_sent += len(payload)
        return len(payload)

    def close(self) -> None:
        try:
            self._publisher.undeclare()  # type: ignore[no-untyped-call]
            if self._own_session:
                self._session.close()  # type: ignore[no-untyped-call]
        except Exception as err:
            log.debug("zenoh publisher close: %s", err)

    def __enter__(self) -> ZenohCameraPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
