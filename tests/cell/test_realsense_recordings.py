"""RealSense recordings through `perception.sources`: recordings the tests write with the
SDK's own `software_device` + `recorder` (pyrealsense2, the `cameras` extra; those tests
skip without it), played back through `open_source`; detection and the missing-extra error
need no SDK."""

import sqlite3
import sys

import numpy as np
import pytest

from perception.frames import CameraIntrinsics, RGBDFrame
from perception.sources import SourceError, detect_kind, open_source
from perception.sources.realsense import MissingExtraSourceError, sdk_available
from perception.sources.rosbag import write_ros2_bag

pytestmark = pytest.mark.timeout(60)
needs_sdk = pytest.mark.skipif(not sdk_available(), reason="pyrealsense2 (cameras extra)")

H, W = 48, 64
K = CameraIntrinsics(fx=60.0, fy=61.0, cx=31.5, cy=23.0, width=W, height=H)


def _content(n=4, h=H, w=W):
    depth, colour = [], []
    v, u = np.mgrid[0:h, 0:w]
    for k in range(n):
        d = (800 + 2 * u + v + 10 * k).astype(np.uint16)
        d[0, :5] = 0  # invalid pixels
        depth.append(d)
        colour.append(np.random.default_rng(k).integers(0, 255, (h, w, 3), dtype=np.uint8))
    return depth, colour


def _fake_realsense_db3(path):
    """The SDK's topic table without frames: enough for detection."""
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE topics (id INTEGER PRIMARY KEY, name TEXT, type TEXT)")
    for i, name in enumerate(["/file_version", "/device_0/sensor_0/Depth_0/info"]):
        con.execute("INSERT INTO topics VALUES (?, ?, ?)", (i, name, "std_msgs/msg/String"))
    con.commit()
    con.close()
    return path


@pytest.fixture
def no_sdk(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # import raises ImportError


# -- without the SDK ---------------------------------------------------------------------------


def test_db3_kind_is_told_by_its_topics(tmp_path):
    d, c = _content(1)
    frame = RGBDFrame(c[0], (d[0] * 1e-3).astype(np.float32), K, stamp_s=1.0)
    bag = write_ros2_bag(tmp_path / "ros", [frame], storage="sqlite3")
    db3 = next(bag.glob("*.db3")) if bag.is_dir() else bag
    assert detect_kind(db3) == "rosbag"
    assert detect_kind(_fake_realsense_db3(tmp_path / "rs.db3")) == "realsense"


def test_missing_sdk_is_a_typed_error_naming_the_extra(tmp_path, no_sdk):
    rec = _fake_realsense_db3(tmp_path / "rs.db3")
    with pytest.raises(MissingExtraSourceError, match=r"pyrealsense2.*rebar-cell\[cameras\]") as e:
        open_source(rec)
    assert e.value.code == "missing_extra" and isinstance(e.value, SourceError)
    bag = tmp_path / "old.bag"
    bag.write_bytes(b"#ROSBAG V2.0\n" + b"\0" * 64 + b"/file_version/device_0/sensor_0")
    with pytest.raises(MissingExtraSourceError, match="cameras"):
        open_source(bag)


def test_a_ros1_bag_that_is_not_realsense_keeps_the_hint(tmp_path):
    bag = tmp_path / "ros1.bag"
    bag.write_bytes(b"#ROSBAG V2.0\n" + b"\0" * 64 + b"/camera/depth/image_raw")
    with pytest.raises(SourceError, match="rosbags-convert"):
        open_source(bag)


# -- recorded with the SDK ---------------------------------------------------------------------


@needs_sdk
def test_recording_plays_back_the_recorded_frames(tmp_path):
    from perception.sources.realsense import write_realsense_recording

    depth, colour = _content(4)
    stamps = [10.0 + 0.1 * k for k in range(4)]
    rec = write_realsense_recording(tmp_path / "rec.db3", depth, colour, K, stamps_s=stamps)
    assert detect_kind(rec) == "realsense"
    with open_source(rec) as src:
        frames = list(src)
        info = src.info()
    assert len(frames) == 4
    assert info["frames"] == 4 and info["unpaired_depth"] == 0 and info["registered"]
    scale = info["depth_scale_m"]
    assert scale == pytest.approx(0.001)
    for k, sf in enumerate(frames):
        f = sf.frame
        assert f.intrinsics == K
        np.testing.assert_array_equal(f.color, colour[k])
        np.testing.assert_allclose(f.depth_m, depth[k] * scale, atol=0.5 * scale * 1e-3)
        assert f.stamp_s == pytest.approx(stamps[k], abs=1e-6)
        assert sf.info["depth_frame_number"] == k and sf.info["dt_ms"] == 0.0
    assert src.intrinsics == K
    # Iterating again plays it again.
    with open_source(rec) as src:
        assert sum(1 for _ in src) == 4


@needs_sdk
def test_depth_is_aligned_to_a_larger_colour_stream(tmp_path):
    from perception.sources.realsense import write_realsense_recording

    kc = CameraIntrinsics(fx=120.0, fy=122.0, cx=63.5, cy=47.0, width=2 * W, height=2 * H)
    depth = [np.full((H, W), 1000, np.uint16) for _ in range(2)]
    colour = [np.full((2 * H, 2 * W, 3), 40 * k, np.uint8) for k in range(2)]
    rec = write_realsense_recording(
        tmp_path / "rec.db3",
        depth,
        colour,
        K,
        color_intrinsics=kc,
        depth_to_color_translation_m=(0.015, 0.0, 0.0),
    )
    with open_source(rec) as src:
        frames = list(src)
        assert not src.info()["registered"]
    assert len(frames) == 2
    for k, sf in enumerate(frames):
        f = sf.frame
        assert f.intrinsics == kc and f.depth_m.shape == (2 * H, 2 * W)
        valid = f.depth_m > 0
        assert valid.mean() > 0.9  # a 15 mm baseline at 1 m shifts by ~2 px
        np.testing.assert_allclose(f.depth_m[valid], 1.0, atol=1e-6)
        assert (f.color == 40 * k).all()


@needs_sdk
def test_a_truncated_recording_is_a_source_error(tmp_path):
    from perception.sources.realsense import write_realsense_recording

    depth, colour = _content(3)
    rec = write_realsense_recording(tmp_path / "rec.db3", depth, colour, K)
    cut = tmp_path / "cut.db3"
    cut.write_bytes(rec.read_bytes()[:20000])
    assert detect_kind(cut) == "realsense"
    with pytest.raises(SourceError, match=r"cut\.db3.*truncated, corrupt"):
        list(open_source(cut))
