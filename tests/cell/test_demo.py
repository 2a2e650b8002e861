"""`rebar-cell demo` runs the service and a 2-zone cage job over zenoh and writes its report."""

import json
import struct

import numpy as np
from typer.testing import CliRunner

from cell.cli import app


def _mcap_topics(data: bytes) -> dict[str, int]:
    """Topic -> message count, from the MCAP records (magic, then opcode u8 + length u64)."""
    pos, channels, counts = 8, {}, {}
    while pos + 9 <= len(data):
        op, n = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        body = data[pos + 9 : pos + 9 + n]
        if op == 0x04:  # Channel: id u16, schema id u16, topic (u32 length + bytes)
            (tlen,) = struct.unpack_from("<I", body, 4)
            channels[struct.unpack_from("<H", body)[0]] = body[8 : 8 + tlen].decode()
        elif op == 0x05:  # Message: channel id u16 ...
            topic = channels[struct.unpack_from("<H", body)[0]]
            counts[topic] = counts.get(topic, 0) + 1
        elif op == 0x06:  # Chunk: records inside are compressed; count the chunk itself
            counts["<chunks>"] = counts.get("<chunks>", 0) + 1
        pos += 9 + n
    return {**{t: counts.get(t, 0) for t in channels.values()}, **counts}


def test_demo_runs_a_cage_job_and_writes_the_report(tmp_path):
    res = CliRunner().invoke(app, ["demo", "--out-dir", str(tmp_path), "--seed", "3"])
    assert res.exit_code == 0, res.output
    assert "report written to" in res.output
    (run,) = list(tmp_path.iterdir())
    summary = json.loads((run / "summary.json").read_text())
    job = summary["job"]
    assert job["kind"] == "cage" and job["state"] == "done" and job["reason"] is None
    assert job["progress"]["done"] == job["progress"]["total"] > 0
    assert summary["endpoint"].startswith("tcp/127.0.0.1:")
    assert len(summary["zones"]) == 2
    for z in summary["zones"]:
        k = z["zone"]
        d = z["docking"]
        assert d["ok"] and abs(d["heading_err_rad"]) <= np.deg2rad(0.5)
        assert abs(d["distance_err_m"]) <= 0.010
        tied = [i for i in z["intersections"] if i["tie"] == "ok"]
        assert len(tied) >= 5 and z["tied"] == len(tied)
        for i in tied:
            T = np.array(i["base_T_tcp"])
            assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
            assert i["timings_s"]["tie_s"] > 0 and "approach_s" in i["timings_s"]
        orders = [i["order"] for i in z["intersections"]]
        assert orders == sorted(orders)
        assert (run / f"overlay_zone{k}.png").stat().st_size > 10_000
        assert (run / f"plan_zone{k}.png").stat().st_size > 5_000
        assert z["plan"]["duration_s"] > 0
    # The two zones are different parts of the cage: the base moved along it.
    b0 = np.array(summary["zones"][0]["world_T_base_at_perception"])
    b1 = np.array(summary["zones"][1]["world_T_base_at_perception"])
    assert np.linalg.norm(b1[:3, 3] - b0[:3, 3]) > 0.3
    # The start pose was off the docking pose (offset and turned).
    s = np.array(summary["start_world_T_base"])
    assert abs(np.arctan2(s[1, 0], s[0, 0])) > np.deg2rad(1.0)
    mcap = run / "job.mcap"
    assert mcap.read_bytes()[:8] == b"\x89MCAP0\r\n" and mcap.stat().st_size > 100_000
    topics = _mcap_topics(mcap.read_bytes())
    for t in (
        "/camera/rgb",
        "/camera/depth",
        "/camera/points",
        "/tf",
        "/arm/joint_states",
        "/plan",
        "/scene",
    ):
        assert t in topics, topics
    # The base's path between the zones (quarter turns and a 0.45 m drive at 10 Hz).
    assert summary["base_poses_recorded"] > 20
    assert not summary["report_errors"]


def test_bench_sim_writes_json(tmp_path):
    out = tmp_path / "b.json"
    res = CliRunner().invoke(app, ["bench", "sim", "--frames", "2", "--json", str(out)])
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    assert data["render_ms_median"] > 0 and data["image"] == {"height": 720, "width": 1280}
