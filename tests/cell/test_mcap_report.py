"""The demo's `job.mcap`, read back: topics, schemas, frames, times, robot description."""

import json

import numpy as np
import pytest
from mcap.reader import make_reader

from cell.demo import run_demo
from cell.report.mcap import (
    PERCEPTION_TOPIC,
    SIM_EPOCH_S,
    perception_config,
    perception_from_config,
)
from perception.sources import open_source
from perception.sources.foxglove_mcap import protobuf_decoder

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def job_mcap(tmp_path_factory):
    out, _summary = run_demo(tmp_path_factory.mktemp("demo"), seed=3, show_progress=False)
    return out / "job.mcap"


def _read(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        msgs = list(reader.iter_messages(log_time_order=True))
    return summary, msgs


def test_topics_schemas_and_times(job_mcap):
    summary, msgs = _read(job_mcap)
    schema_of = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    want = {
        "/robot_description": "std_msgs/msg/String",
        "/camera/rgb": "foxglove.RawImage",
        "/camera/depth": "foxglove.RawImage",
        "/camera/calibration": "foxglove.CameraCalibration",
        "/camera/points": "foxglove.PointCloud",
        "/tf": "foxglove.FrameTransforms",
        "/arm/joint_states": "foxglove.JointStates",
        "/plan": "TyingPlan",
        PERCEPTION_TOPIC: "PerceptionRecord",
        "/scene": "foxglove.SceneUpdate",
    }
    for topic, name in want.items():
        assert schema_of[topic].name == name, topic
    plan_schema = json.loads(schema_of["/plan"].data)
    assert set(plan_schema["properties"]) == {"zone", "tied", "skipped", "segments"}
    assert set(plan_schema["properties"]["segments"]["items"]["properties"]) == {
        "kind",
        "intersection",
        "start_s",
        "duration_s",
    }
    # The sim's timeline starts at its documented epoch, not in 1970.
    assert summary.statistics.message_start_time >= int(SIM_EPOCH_S * 1e9)
    assert summary.statistics.message_start_time < int((SIM_EPOCH_S + 3600) * 1e9)
    # Every message decodes with its schema; JSON ones carry the named fields.
    decoders = {}
    for sc, ch, m in msgs:
        if sc.encoding == "protobuf":
            dec = decoders.setdefault(sc.name, protobuf_decoder(sc))
            dec(m.data)
        else:
            data = json.loads(m.data)
            if ch.topic == "/plan":
                assert set(data) == {"zone", "tied", "skipped", "segments"}


def test_frames_tcp_targets_in_world_and_robot_description(job_mcap):
    _summary, msgs = _read(job_mcap)
    parents: dict[str, set[str]] = {}
    targets: dict[str, np.ndarray] = {}
    dec = None
    urdf = None
    for sc, ch, m in msgs:
        if ch.topic == "/robot_description":
            urdf = json.loads(m.data)["data"]
        if ch.topic != "/tf":
            continue
        dec = dec or protobuf_decoder(sc)
        for t in dec(m.data).transforms:
            parents.setdefault(t.child_frame_id, set()).add(t.parent_frame_id)
            if t.child_frame_id.startswith("zone"):
                targets[t.child_frame_id] = np.array(
                    [t.translation.x, t.translation.y, t.translation.z]
                )
    assert parents["base"] == {"world"} and parents["tcp"] == {"flange"}
    assert parents["flange"] == {"base"} and parents["camera"] == {"flange"}
    zone_frames = [f for f in parents if f.startswith("zone")]
    assert {f.split("/")[0] for f in zone_frames} == {"zone0", "zone1"}
    assert all(parents[f] == {"world"} for f in zone_frames)
    # In the world frame a crossing seen from both zones (at the seam) lands on the same
    # point, and zone 1 adds crossings beyond zone 0's. (Hung off the moving base, the
    # seam crossing was drawn a base shift, 0.45 m, apart.)
    z0 = np.array([targets[f] for f in zone_frames if f.startswith("zone0")])
    z1 = np.array([targets[f] for f in zone_frames if f.startswith("zone1")])
    dist = np.linalg.norm(z0[:, None] - z1[None], axis=2)
    assert dist.min() < 0.01
    assert dist.min(axis=0).max() > 0.1
    # The URDF: visuals for the 3D panel, the joints /arm/joint_states names, no camera link.
    assert urdf is not None and "<visual>" in urdf and 'link name="camera"' not in urdf
    assert 'link name="tcp"' in urdf
    names = None
    for sc, ch, m in msgs:
        if ch.topic == "/arm/joint_states":
            names = [j.name for j in protobuf_decoder(sc)(m.data).joints]
            break
    assert names and all(f'joint name="{n}"' in urdf for n in names)


def test_frames_read_back_as_a_source_and_config_round_trips(job_mcap):
    src = open_source(job_mcap)
    assert src.kind == "mcap"
    frames = list(src)
    assert len(frames) == 2
    assert frames[0].frame.shape == (720, 1280) and frames[0].frame.valid_fraction > 0.5
    _summary, msgs = _read(job_mcap)
    recs = [json.loads(m.data) for _s, c, m in msgs if c.topic == PERCEPTION_TOPIC]
    assert [r["zone"] for r in recs] == [0, 1]
    assert all(r["result"]["intersections"] for r in recs)
    pipe = perception_from_config(recs[0]["config"])
    assert perception_config(pipe) == recs[0]["config"]
