"""`perception.sources`: every frame-source kind on files the tests write, and bad input."""

import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from perception.frames import CameraIntrinsics, RGBDFrame, depth_to_mm_uint16
from perception.sources import SourceError, detect_kind, open_source
from perception.sources.clouds import write_organized_pcd, write_organized_ply
from perception.sources.rosbag import write_ros2_bag

pytestmark = pytest.mark.timeout(60)

H, W = 48, 64
K = CameraIntrinsics(fx=60.0, fy=61.0, cx=31.5, cy=23.0, width=W, height=H)


def _frame(k=0, h=H, w=W, intr=K):
    rng = np.random.default_rng(k)
    color = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    v, u = np.mgrid[0:h, 0:w]
    depth = (0.8 + 0.002 * u + 0.001 * v + 0.01 * k).astype(np.float32)
    depth[0, :5] = 0.0  # invalid pixels
    depth = np.round(depth * 1000) / 1000  # exact in mm
    return RGBDFrame(color, depth.astype(np.float32), intr, stamp_s=10.0 + 0.1 * k)


def _camera_json(path, intr=K):
    path.write_text(json.dumps({"cam_K": intr.K.reshape(-1).tolist(), "depth_scale": 1.0}))
    return path


def _write_pair(d, name, f):
    d.joinpath("rgb").mkdir(parents=True, exist_ok=True)
    d.joinpath("depth").mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(d / "rgb" / f"{name}.png"), f.color[:, :, ::-1])
    cv2.imwrite(str(d / "depth" / f"{name}.png"), depth_to_mm_uint16(f.depth_m))


def _frames_of(path, **opts):
    with open_source(path, **opts) as src:
        return src, list(src)


# -- BOP and PNG pairs -----------------------------------------------------------------------


def test_bop_root_split_and_scene_folder_give_the_same_frames(tmp_path):
    root = tmp_path / "ds"
    scene = root / "test" / "000003"
    frames = [_frame(k) for k in range(2)]
    for k, f in enumerate(frames):
        _write_pair(scene, f"{k:06d}", f)
    rec = {"cam_K": K.K.reshape(-1).tolist(), "depth_scale": 1.0}
    (scene / "scene_camera.json").write_text(json.dumps({"0": rec, "1": rec}))
    for path in (root, root / "test", scene):
        assert detect_kind(path) == "bop"
        _, got = _frames_of(path)
        assert [(g.scene_id, g.im_id) for g in got] == [(3, 0), (3, 1)]
        for g, f in zip(got, frames, strict=True):
            assert np.array_equal(g.frame.color, f.color)
            assert np.allclose(g.frame.depth_m, f.depth_m, atol=1e-6)
            assert g.frame.intrinsics == K


def test_png_pairs_folder_and_single_pair(tmp_path):
    frames = [_frame(k) for k in range(3)]
    for k, f in enumerate(frames):
        _write_pair(tmp_path / "pairs", f"f{k}", f)
    _camera_json(tmp_path / "pairs" / "camera.json")
    assert detect_kind(tmp_path / "pairs") == "png"
    _, got = _frames_of(tmp_path / "pairs")
    assert len(got) == 3 and np.array_equal(got[2].frame.color, frames[2].color)
    one = tmp_path / "pairs" / "rgb" / "f1.png"
    _, got = _frames_of(
        one,
        depth=tmp_path / "pairs" / "depth" / "f1.png",
        camera=tmp_path / "pairs" / "camera.json",
    )
    assert len(got) == 1 and np.allclose(got[0].frame.depth_m, frames[1].depth_m, atol=1e-6)


# -- organized clouds ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("writer", "suffix"), [(write_organized_pcd, ".pcd"), (write_organized_ply, ".ply")]
)
@pytest.mark.parametrize("units", ["m", "mm"])
def test_organized_cloud_units_detected_and_intrinsics_fitted(tmp_path, writer, suffix, units):
    f = _frame()
    path = tmp_path / f"cloud{suffix}"
    writer(path, f, units)
    assert detect_kind(path) == "cloud"
    _, (g,) = _frames_of(path)
    assert g.info["units"] == units and g.info["units_from"] == "range"
    assert g.info["reprojection_rms_px"] < 0.01
    fit = g.frame.intrinsics
    assert abs(fit.fx - K.fx) < 0.05 and abs(fit.cy - K.cy) < 0.05
    assert np.allclose(g.frame.depth_m, f.depth_m, atol=1e-5)
    assert np.array_equal(g.frame.valid, f.valid)
    assert np.array_equal(g.frame.color, f.color)
    # Given units and given intrinsics are taken as they are.
    _, (g2,) = _frames_of(path, units=units, camera=_camera_json(tmp_path / "cam.json"))
    assert g2.frame.intrinsics == K and g2.info["units_from"] == "flag"


def test_cloud_not_organized_and_unknown_units_are_refused(tmp_path):
    import open3d as o3d

    pts = np.random.default_rng(0).random((100, 3)) + np.array([0, 0, 1.0])
    flat = tmp_path / "flat.pcd"
    o3d.io.write_point_cloud(str(flat), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)))
    with pytest.raises(SourceError, match=r"flat\.pcd.*not organized"):
        open_source(flat)
    f = _frame()
    odd = tmp_path / "odd.pcd"
    write_organized_pcd(odd, RGBDFrame(f.color, f.depth_m * 1e-2, K))  # ~8 mm "in metres"
    with pytest.raises(SourceError, match=r"odd\.pcd.*unknown units"):
        list(open_source(odd))
    _, (g,) = _frames_of(odd, units="m")  # a flag settles it
    assert g.info["units"] == "m"
    cut = tmp_path / "cut.pcd"
    cut.write_bytes(odd.read_bytes()[:-500])
    with pytest.raises(SourceError, match=r"cut\.pcd"):
        list(open_source(cut))


# -- ROS 2 bags --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("storage", "depth_enc", "color_enc", "compressed"),
    [
        ("mcap", "16UC1", "rgb8", False),
        ("sqlite3", "32FC1", "bgr8", False),
        ("mcap", "16UC1", "mono8", False),
        ("sqlite3", "16UC1", "rgb8", True),
    ],
)
def test_ros2_bag_streams_found_by_type(tmp_path, storage, depth_enc, color_enc, compressed):
    frames = [_frame(k) for k in range(3)]
    if compressed:  # JPEG keeps a smooth image: reddish, so a channel swap shows
        red = np.zeros((H, W, 3), np.uint8)
        red[..., 0], red[..., 2] = 200, np.linspace(0, 60, W, dtype=np.uint8)
        frames = [RGBDFrame(red, f.depth_m, K, stamp_s=f.stamp_s) for f in frames]
    bag = write_ros2_bag(
        tmp_path / "bag",
        frames,
        storage=storage,
        depth_encoding=depth_enc,
        color_encoding=color_enc,
        compressed_color=compressed,
    )
    storage_file = next(p for p in bag.iterdir() if p.suffix in (".mcap", ".db3"))
    for path in (bag, storage_file):
        assert detect_kind(path) == "rosbag"
        src, got = _frames_of(path)
        info = src.info()
        assert info["depth_topic"] == "/camera/depth/image_raw"
        assert info["info_topic"] == "/camera/depth/camera_info"
        assert len(got) == 3 and got[1].frame.intrinsics == K
        for g, f in zip(got, frames, strict=True):
            assert g.frame.stamp_s == pytest.approx(f.stamp_s)
            assert np.allclose(g.frame.depth_m, f.depth_m, atol=1e-6)
            if color_enc == "mono8":
                assert np.array_equal(g.frame.color[:, :, 1], f.color[:, :, 0])
            elif compressed:
                assert np.abs(g.frame.color.astype(int) - f.color).mean() < 4  # JPEG
            else:
                assert np.array_equal(g.frame.color, f.color)


def test_ros2_bag_topics_by_flag_and_bad_bags(tmp_path):
    frames = [_frame(k) for k in range(2)]
    bag = write_ros2_bag(
        tmp_path / "bag",
        frames,
        depth_topic="/tof/range",
        color_topic="/cam/picture",
        info_topic="/tof/info",
    )
    src, got = _frames_of(bag, depth_topic="/tof/range", color_topic="/cam/picture")
    assert len(got) == 2 and src.info()["info_topic"] == "/tof/info"
    with pytest.raises(SourceError, match=r"no topic '/nope'"):
        open_source(bag, depth_topic="/nope")
    # A bag with no depth topic: colour only.
    no_depth = tmp_path / "nodepth"
    from rosbags.rosbag2 import Writer  # a bag with colour and info only
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    Img = ts.types["sensor_msgs/msg/Image"]
    hdr = ts.types["std_msgs/msg/Header"](
        stamp=ts.types["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="c"
    )
    with Writer(no_depth, version=9) as w:
        c = w.add_connection("/camera/color/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        msg = Img(
            header=hdr,
            height=H,
            width=W,
            encoding="rgb8",
            is_bigendian=0,
            step=3 * W,
            data=frames[0].color.reshape(-1),
        )
        w.write(c, 1, ts.serialize_cdr(msg, "sensor_msgs/msg/Image"))
    with pytest.raises(SourceError, match=r"nodepth.*no depth image topic"):
        open_source(no_depth)
    # Depth and colour of different sizes, no registration.
    big = [np.zeros((2 * H, 2 * W, 3), np.uint8)] * 2
    sizes = write_ros2_bag(tmp_path / "sizes", frames, color_frames=big)
    with pytest.raises(SourceError, match=r"128x96 but depth .* 64x48.*no registration"):
        list(open_source(sizes))
    # A truncated bag (the storage file cut in half, no metadata.yaml to lean on).
    mcap_file = next(bag.glob("*.mcap"))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(mcap_file.read_bytes()[: mcap_file.stat().st_size // 2])
    with pytest.raises(SourceError, match=r"cut\.mcap.*(truncated|corrupt)"):
        list(open_source(cut, kind="rosbag"))


def test_unknown_and_missing_paths(tmp_path):
    with pytest.raises(SourceError, match="does not exist"):
        open_source(tmp_path / "nope.pcd")
    (tmp_path / "x.txt").write_text("hi")
    with pytest.raises(SourceError, match="unknown kind"):
        open_source(tmp_path / "x.txt")
    f = _frame()
    write_organized_pcd(tmp_path / "c.pcd", f)
    with pytest.raises(SourceError, match="depth_topic do"):
        open_source(tmp_path / "c.pcd", depth_topic="/d")


# -- perceive --source -------------------------------------------------------------------------


def test_perceive_source_on_a_cloud_reports_the_fit(tmp_path):
    from cell.cli import app

    write_organized_pcd(tmp_path / "c.pcd", _frame(), "mm")
    out = tmp_path / "out.json"
    res = CliRunner().invoke(
        app,
        [
            "perceive",
            "--source",
            str(tmp_path / "c.pcd"),
            "--out",
            str(out),
            "--detector",
            "grid",
            "--no-pose",
        ],
    )
    assert res.exit_code == 0, res.output
    (rec,) = json.loads(out.read_text())
    assert rec["source"]["units"] == "mm" and rec["source"]["reprojection_rms_px"] < 0.01
    res = CliRunner().invoke(
        app,
        [
            "perceive",
            "--source",
            str(tmp_path / "c.pcd"),
            "--dataset",
            str(tmp_path),
            "--out",
            str(out),
        ],
    )
    assert res.exit_code != 0
