"""The live Foxglove view of `serve` ([live], `--live`), checked with a real WebSocket client
speaking the Foxglove WebSocket protocol (`foxglove.websocket.v1`, named
`foxglove.sdk.v1` by foxglove-sdk 0.30): serverInfo, advertise,
subscribe, binary message data decoded with the advertised schemas (JSON and protobuf)."""

from __future__ import annotations

import base64
import json
import struct
import time
from typing import Any

import jsonschema
import pytest

from cell.cli.service import with_live
from cell.config import CellConfig

websockets_sync = pytest.importorskip("websockets.sync.client")

#: foxglove-sdk 0.30's server speaks the protocol as `foxglove.sdk.v1` (the same messages
#: as `foxglove.websocket.v1`, which older servers and Foxglove clients name); offer both.
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
#: Every channel of job.mcap (cell/report/mcap.py) plus the cell's state and events.
TOPICS = {
    "/camera/rgb",
    "/camera/depth",
    "/camera/calibration",
    "/camera/points",
    "/tf",
    "/arm/joint_states",
    "/plan",
    "/perception/result",
    "/robot_description",
    "/scene",
    "/cell/state",
    "/cell/events",
}


def _protobuf_decoder(name: str, schema_b64: str) -> Any:
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64))
    pool = descriptor_pool.DescriptorPool()
    todo = list(fds.file)
    while todo:  # dependencies first
        left = [fd for fd in todo if not _try_add(pool, fd)]
        assert len(left) < len(todo), "unresolved protobuf imports"
        todo = left
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name)).FromString


def _try_add(pool: Any, fd: Any) -> bool:
    try:
        pool.Add(fd)
    except TypeError:
        return False
    return True


def _recv_json(ws: Any, deadline: float) -> dict[str, Any] | None:
    """The next text message (JSON), skipping binary ones; None past the deadline."""
    while time.monotonic() < deadline:
        try:
            msg = ws.recv(timeout=max(0.01, deadline - time.monotonic()))
        except TimeoutError:
            return None
        if isinstance(msg, str):
            return dict(json.loads(msg))
    return None


@pytest.mark.timeout(90)
def test_live_view_speaks_the_foxglove_websocket_protocol(make_service: Any) -> None:
    svc, _client = make_service(live={"enabled": True, "port": 0})
    assert svc.live is not None and svc.live.host == "127.0.0.1"
    with websockets_sync.connect(
        svc.live.url, subprotocols=SUBPROTOCOLS, open_timeout=10, max_size=None
    ) as ws:
        assert ws.subprotocol in SUBPROTOCOLS
        deadline = time.monotonic() + 20.0
        info = _recv_json(ws, deadline)
        assert info is not None and info["op"] == "serverInfo", info
        channels: dict[str, dict[str, Any]] = {}
        while not TOPICS <= set(channels):
            msg = _recv_json(ws, deadline)
            assert msg is not None, f"advertised only {sorted(channels)}"
            if msg["op"] == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
        state_ch, tf_ch = channels["/cell/state"], channels["/tf"]
        assert state_ch["encoding"] == "json"
        assert tf_ch["encoding"] == "protobuf" and tf_ch["schemaName"] == "foxglove.FrameTransforms"
        ws.send(
            json.dumps(
                {
                    "op": "subscribe",
                    "subscriptions": [
                        {"id": 1, "channelId": state_ch["id"]},
                        {"id": 2, "channelId": tf_ch["id"]},
                    ],
                }
            )
        )
        decode_tf = _protobuf_decoder(tf_ch["schemaName"], tf_ch["schema"])
        state_schema = json.loads(state_ch["schema"])
        state: dict[str, Any] | None = None
        frames: set[tuple[str, str]] = set()
        while state is None or ("flange", "tcp") not in frames:
            assert time.monotonic() < deadline, (state, frames)
            try:
                msg = ws.recv(timeout=max(0.01, deadline - time.monotonic()))
            except TimeoutError:
                continue
            if isinstance(msg, str):
                continue
            assert msg[0] == 0x01  # message data
            sub_id, _log_time_ns = struct.unpack_from("<IQ", msg, 1)
            payload = msg[1 + 4 + 8 :]
            if sub_id == 1:
                state = json.loads(payload)
                jsonschema.validate(state, state_schema)
            elif sub_id == 2:
                # The static frames are logged again when a viewer subscribes to /tf.
                for tf in decode_tf(payload).transforms:
                    frames.add((tf.parent_frame_id, tf.child_frame_id))
        assert state["cell_id"] == "t" and state["mode"] == "idle"


@pytest.mark.timeout(60)
def test_live_view_is_off_by_default_and_closes(make_service: Any) -> None:
    svc, _client = make_service()
    assert svc.live is None
    svc2, _ = make_service(live={"enabled": True, "port": 0})
    live = svc2.live
    url = live.url
    svc2.close()
    assert svc2.live is None
    with pytest.raises(OSError):
        websockets_sync.connect(url, subprotocols=SUBPROTOCOLS, open_timeout=2)


def test_live_flag_and_port_override_the_config() -> None:
    cfg = CellConfig()
    assert cfg.live.enabled is False and cfg.live.host == "127.0.0.1" and cfg.live.port == 8765
    on = with_live(cfg, True, 9001)
    assert on.live.enabled and on.live.port == 9001 and on.live.host == "127.0.0.1"
    assert with_live(cfg, False, 9001).live.enabled is False
