"""RGBDCamera contract: run against SimCamera and against ZenohCamera (loopback zenoh)."""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest
from tests_drivers_helpers import (
    CameraHarness,
    free_tcp_endpoint,
    look_forward_T,
    synthetic_frame,
    wait_until,
)

from drivers.errors import NoFrame, NotConnected, StaleFrame
from drivers.sim.twins import SimCamera, SimCameraConfig
from drivers.sim.world import SimWorld
from drivers.zenoh_camera import (
    ZenohCamera,
    ZenohCameraConfig,
    ZenohCameraPublisher,
    make_zenoh_config,
)
from perception.frames import RGBDFrame


def _fake_render(world_T_cam: np.ndarray, stamp_s: float) -> RGBDFrame:
    return synthetic_frame(stamp_s=stamp_s)


def _sim_harness(world: SimWorld) -> CameraHarness:
    cam = SimCamera(
        SimCameraConfig(mount="base", mount_T_cam=tuple(map(tuple, look_forward_T()))),
        world,
        render_fn=_fake_render,
    )

    def stall(dt_s: float) -> None:
        cam.inject_freeze(True)
        world.clock.advance_s(dt_s)

    def feed() -> None:
        cam.inject_freeze(False)

    return CameraHarness(cam, feed, stall, "sim")


@pytest.fixture(params=["sim", "zenoh"])
def camera(request: pytest.FixtureRequest, world: SimWorld) -> Iterator[CameraHarness]:
    if request.param == "sim":
        h = _sim_harness(world)
        yield h
        h.driver.close()
        return
    ep = free_tcp_endpoint()
    cam = ZenohCamera(ZenohCameraConfig(cell_id="test", name="front", listen=(ep,)))
    pubs: list[ZenohCameraPublisher] = []

    def feed() -> None:
        if not pubs:
            pubs.append(
                ZenohCameraPublisher("test", "front", config=make_zenoh_config(connect=(ep,)))
            )
        n = cam.stats().received
        # The first puts may go out before the sessions have met: repeat, bounded.
        for _ in range(200):
            pubs[0].publish(synthetic_frame(stamp_s=time.monotonic()), age_s=0.001)
            if wait_until(lambda: cam.stats().received > n, 0.02):
                return
        raise AssertionError("zenoh frame never arrived on loopback")

    # The zenoh camera ages frames on its own monotonic clock: stalling it takes wall time
    # (this sleep lets a frame grow old; it orders no events).
    yield CameraHarness(cam, feed, time.sleep, "zenoh")
    cam.close()
    for p in pubs:
        p.close()


def test_read_before_connect_is_refused(camera: CameraHarness) -> None:
    with pytest.raises(NotConnected):
        camera.driver.read(max_age_s=1.0, timeout_s=0.05)


def test_fresh_frame(camera: CameraHarness) -> None:
    with camera.driver as cam:
        camera.feed()
        frame = cam.read(max_age_s=0.5, timeout_s=1.0)
        assert isinstance(frame, RGBDFrame)
        assert frame.intrinsics == cam.intrinsics
        assert frame.shape == cam.intrinsics.shape
        assert cam.stats().received >= 1


@pytest.mark.timeout(20)
def test_stale_frame_is_a_typed_error(camera: CameraHarness) -> None:
    with camera.driver as cam:
        camera.feed()
        cam.read(max_age_s=0.5, timeout_s=1.0)
        camera.stall(0.3)
        with pytest.raises(StaleFrame) as info:
            cam.read(max_age_s=0.1, timeout_s=0.1)
        assert info.value.age_s > 0.1
        assert cam.stats().stale_reads == 1
        # A new frame makes the camera fresh again.
        camera.feed()
        cam.read(max_age_s=0.5, timeout_s=1.0)


def test_close_is_idempotent(camera: CameraHarness) -> None:
    camera.driver.connect()
    camera.driver.close()
    camera.driver.close()
    assert not camera.driver.is_connected


def test_sim_camera_without_frames(world: SimWorld) -> None:
    h = _sim_harness(world)
    cam = h.driver
    assert isinstance(cam, SimCamera)
    with cam:
        cam.inject_no_frames()
        with pytest.raises(NoFrame):
            cam.read(max_age_s=1.0, timeout_s=0.2)


@pytest.mark.timeout(20)
def test_zenoh_camera_without_publisher_times_out() -> None:
    cam = ZenohCamera(ZenohCameraConfig(listen=(free_tcp_endpoint(),)))
    with cam:
        with pytest.raises(NoFrame):
            cam.read(max_age_s=1.0, timeout_s=0.2)


def test_zenoh_counts_dropped_late_and_corrupt_frames() -> None:
    import zenoh

    ep = free_tcp_endpoint()
    cam = ZenohCamera(ZenohCameraConfig(cell_id="t", name="c", listen=(ep,), max_latency_s=0.1))
    with cam:
        session = zenoh.open(make_zenoh_config(connect=(ep,)))
        try:
            pub = ZenohCameraPublisher("t", "c", session=session)
            for _ in range(200):  # until the sessions have met (bounded)
                pub.publish(synthetic_frame())
                if wait_until(lambda: cam.stats().received > 0, 0.02):
                    break
            n = cam.stats().received
            pub.seq += 5  # five frames lost on the way
            pub.publish(synthetic_frame(), age_s=0.5)  # and this one was already late
            assert wait_until(lambda: cam.stats().received > n, 2.0)
            session.put(pub.key, b"not a frame")
            assert wait_until(lambda: cam.stats().decode_errors == 1, 2.0)
            st = cam.stats()
            assert st.dropped == 5 and st.late == 1
            # The late frame is the newest: it is stale for a tight max age.
            with pytest.raises(StaleFrame):
                cam.read(max_age_s=0.2, timeout_s=0.05)
            assert cam.read(max_age_s=2.0).shape == synthetic_frame().shape
            pub.close()
        finally:
            session.close()  # type: ignore[no-untyped-call]
