"""`rebar-cell camera publish` end to end on loopback zenoh: CLI publisher -> ZenohCamera."""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import typer
import zenoh
from tests_drivers_helpers import free_tcp_endpoint, wait_until
from typer.testing import CliRunner

from cell.cli import camera as camera_cli
from drivers.protocol.rgbd_codec import decode_rgbd
from drivers.zenoh_camera import ZenohCamera, ZenohCameraConfig, make_zenoh_config
from perception.frames import CameraIntrinsics, RGBDFrame
from perception.sources.rosbag import write_ros2_bag


def _app() -> typer.Typer:
    app = typer.Typer()
    camera_cli.register(app)
    return app


def test_publish_sim_frames_to_a_subscriber() -> None:
    ep = free_tcp_endpoint()
    cam = ZenohCamera(ZenohCameraConfig(cell_id="c1", name="front", listen=(ep,)))
    with cam:
        result: dict[str, object] = {}

        def run() -> None:
            out = CliRunner().invoke(
                _app(),
                [
                    "camera", "publish", "--source", "sim", "--cell-id", "c1", "--name", "front",
                    "--connect", ep, "--rate-hz", "40", "--frames", "30",
                ],
            )  # fmt: skip
            result["code"] = out.exit_code
            result["stdout"] = out.stdout

        t = threading.Thread(target=run)
        t.start()
        assert wait_until(lambda: cam.stats().received > 0, 10.0)
        frame = cam.read(max_age_s=0.5, timeout_s=2.0)
        t.join(timeout=20.0)
        assert not t.is_alive()
    assert result["code"] == 0, result
    summary = json.loads(str(result["stdout"]).strip().splitlines()[-1])
    assert summary["key"] == "rebar/c1/camera/front/rgbd"
    assert summary["frames"] == 30
    assert frame.shape == tuple(summary["shape"])
    assert cam.stats().dropped == 0


def test_publish_registered_on_the_top_level_app() -> None:
    from cell import cli

    out = CliRunner().invoke(cli.app, ["camera", "publish", "--help"])
    assert out.exit_code == 0
    assert "--rate-hz" in out.stdout


def test_sdk_source_without_the_extra_names_it() -> None:
    import importlib.util

    if importlib.util.find_spec("pyk4a") is not None:
        return  # the cameras extra is installed here
    out = CliRunner().invoke(_app(), ["camera", "publish", "--source", "kinect", "--frames", "1"])
    assert out.exit_code == 2
    assert "rebar-cell[cameras]" in out.stderr


# -- a recording as the camera ------------------------------------------------------------


def _recorded_frames(n: int = 3) -> list[RGBDFrame]:
    h, w = 24, 32
    K = CameraIntrinsics(fx=30.0, fy=31.0, cx=15.5, cy=11.5, width=w, height=h)
    out = []
    for k in range(n):
        rng = np.random.default_rng(k)
        v, u = np.mgrid[0:h, 0:w]
        depth = np.round((0.8 + 0.002 * u + 0.001 * v + 0.01 * k) * 1000) / 1000  # exact mm
        color = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
        out.append(RGBDFrame(color, depth.astype(np.float32), K, stamp_s=10.0 + 0.1 * k))
    return out


def test_recorded_delays_follow_the_stamps() -> None:
    # 10 Hz recorded, twice as fast; a repeated stamp takes one fallback period of wall
    # time; a 19.9 s gap is cut to MAX_GAP_S before the speed-up.
    d = camera_cli._recorded_delays([10.0, 10.1, 10.1, 30.0], rate=2.0, fallback_period_s=0.1)
    assert d == pytest.approx([0.0, 0.05, 0.15, 0.15 + camera_cli.MAX_GAP_S / 2])
    assert camera_cli._recorded_delays([1.0, 2.0], rate=0.0, fallback_period_s=0.1) == [0.0, 0.0]


@pytest.mark.timeout(60)
def test_publish_a_recorded_bag_through_the_zenoh_camera(tmp_path: Path) -> None:
    """A ROS 2 bag the test writes, played by `camera publish --source BAG --loop` into the
    zenoh camera driver on loopback: every frame that arrives is the recorded frame of its
    sequence number (seq k is recorded frame k mod 3), byte for byte in colour."""
    recorded = _recorded_frames(3)
    bag = write_ros2_bag(tmp_path / "bag", recorded)
    ep = free_tcp_endpoint()
    session = zenoh.open(make_zenoh_config("peer", (), (ep,)))
    cam = ZenohCamera(ZenohCameraConfig(cell_id="c1", name="rec"), session=session)
    every = session.declare_subscriber(cam.key, zenoh.handlers.FifoChannel(1024))
    result: dict[str, object] = {}
    try:
        with cam:

            def run() -> None:
                out = CliRunner().invoke(
                    _app(),
                    [
                        "camera", "publish", "--source", str(bag), "--cell-id", "c1",
                        "--name", "rec", "--connect", ep, "--rate", "4", "--loop",
                        "--frames", "24", "--color", "raw", "--depth", "png",
                    ],
                )  # fmt: skip
                result["code"] = out.exit_code
                result["stdout"] = out.stdout
                result["stderr"] = out.stderr

            t = threading.Thread(target=run)
            t.start()
            assert wait_until(lambda: cam.stats().received > 0, 15.0)
            via_driver = cam.read(max_age_s=float("inf"), timeout_s=5.0)
            t.join(timeout=30.0)
            assert not t.is_alive()
        got = []
        while (sample := every.try_recv()) is not None:
            got.append(decode_rgbd(sample.payload.to_bytes()))
    finally:
        every.undeclare()  # type: ignore[no-untyped-call]  # zenoh stub
        session.close()  # type: ignore[no-untyped-call]
    assert result["code"] == 0, result
    summary = json.loads(str(result["stdout"]).strip().splitlines()[-1])
    assert summary["frames"] == 24 and summary["loops"] >= 7
    assert summary["recording"]["kind"] == "rosbag"
    assert len(got) >= 3
    for header, frame in got:
        want = recorded[header.seq % 3]
        assert np.array_equal(frame.color, want.color)
        assert np.allclose(frame.depth_m, want.depth_m, atol=1e-6)
        assert frame.intrinsics == want.intrinsics
    assert any(np.array_equal(via_driver.color, f.color) for f in recorded)


def test_publish_a_missing_recording_names_it(tmp_path: Path) -> None:
    out = CliRunner().invoke(
        _app(), ["camera", "publish", "--source", str(tmp_path / "nope.mcap"), "--frames", "1"]
    )
    assert out.exit_code == 2
    assert "nope.mcap" in out.stderr


def test_hold_covers_the_gap_when_a_loop_wraps(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A sparse recording (a job.mcap has one frame per zone) looped with --hold-hz: the
    cell reads frames at most 0.2 s old, so no gap between two sends may be longer than the
    hold period, the wrap from the last frame back to the first included (it was not)."""
    from types import SimpleNamespace

    import numpy as np

    from perception.frames import CameraIntrinsics, RGBDFrame

    intr = CameraIntrinsics(fx=100.0, fy=100.0, cx=16.0, cy=12.0, width=32, height=24)
    recorded = [
        RGBDFrame(
            color=np.zeros((24, 32, 3), np.uint8),
            depth_m=np.full((24, 32), 1.0, np.float32),
            intrinsics=intr,
            stamp_s=s,
        )
        for s in (0.0, 2.0)
    ]

    class FakeSource:
        def info(self) -> dict[str, Any]:
            return {"kind": "fake"}

        def __iter__(self) -> Any:
            return iter(SimpleNamespace(frame=f) for f in recorded)

        def close(self) -> None:
            pass

    clock = {"t": 0.0}
    fake_time = SimpleNamespace(
        monotonic=lambda: clock["t"],
        sleep=lambda s: clock.__setitem__("t", clock["t"] + max(0.0, s)),
    )
    monkeypatch.setattr(camera_cli, "time", fake_time)
    monkeypatch.setattr("perception.sources.open_source", lambda path, **kw: FakeSource())
    sent_at: list[float] = []
    pub = SimpleNamespace(publish=lambda frame, age_s: sent_at.append(clock["t"]))
    out = camera_cli._play_recording(
        str(tmp_path), pub, rate=1.0, loop=True, frames=6, rate_hz=10.0, hold_hz=10.0, options={}
    )
    assert out["frames"] == 6 and out["loops"] >= 2
    gaps = np.diff(sent_at)
    assert gaps.max() <= 0.1 + 1e-9, gaps.max()
