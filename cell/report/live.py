"""`LiveView`: the running cell in Foxglove, over foxglove-sdk's WebSocket server.

Off by default; on with cell.toml's `[live] enabled = true` or `rebar-cell serve --live`
(docs/service.md). The server speaks the Foxglove WebSocket protocol
(`foxglove.websocket.v1`) on `[live] host`:`port` (loopback unless configured). It
carries:

- every channel of `job.mcap` (`cell/report/mcap.py`), logged by a `McapRecording` without
  a file on the live view's own foxglove `Context`: the same code, the same messages;
- `/cell/state` (JSON, `CellState` schema): the service's 10 Hz state publication;
- `/cell/events` (JSON, `JobEvent` schema): every job event.

The URDF, the static frames and the simulated site are logged once at start; a viewer
that subscribes to `/robot_description`, `/tf` or `/scene` later gets them again (the
WebSocket protocol has no latched messages). Never raises into the service: a live view
problem is logged.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from typing import Any

from cell.assembly import Cell
from cell.jobs import ZoneOutcome
from cell.report.mcap import McapRecording

log = logging.getLogger(__name__)

STATE_TOPIC = "/cell/state"
EVENTS_TOPIC = "/cell/events"
#: Channels whose messages a late subscriber needs again.
STATIC_TOPICS = ("/robot_description", "/tf", "/scene")


def _schema(model: Any) -> dict[str, Any]:
    out: dict[str, Any] = model.model_json_schema()
    return out


class LiveView:
    """The live Foxglove view of one cell: a WebSocket server and its channels."""

    def __init__(self, cell: Cell, host: str = "127.0.0.1", port: int = 8765) -> None:
        self.cell = cell
        self.host = host
        self.requested_port = port
        self._server: Any = None
        self._rec: McapRecording | None = None
        self._ch: dict[str, Any] = {}
        self._relog_lock = threading.Lock()

    @property
    def port(self) -> int:
        """The port it listens on (the real one when started with port 0)."""
        return int(self._server.port) if self._server is not None else self.requested_port

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def start(self) -> LiveView:
        import foxglove

        from cell.schemas import CellState, JobEvent

        ctx = foxglove.Context()
        self._ch = {
            "state": foxglove.Channel(
                STATE_TOPIC, schema=_schema(CellState), message_encoding="json", context=ctx
            ),
            "events": foxglove.Channel(
                EVENTS_TOPIC, schema=_schema(JobEvent), message_encoding="json", context=ctx
            ),
        }
        view = self

        class _Listener(foxglove.ServerListener):  # type: ignore[misc,name-defined]
            def on_subscribe(self, client: Any, channel: Any) -> None:
                if channel.topic in STATIC_TOPICS:
                    # Not on the server's thread: logging from its callback could block it.
                    threading.Thread(target=view._relog_static, daemon=True).start()

        self._server = foxglove.start_server(
            name=f"rebar-cell {self.cell.config.cell_id}",
            host=self.host,
            port=self.requested_port,
            context=ctx,
            server_listener=_Listener(),
        )
        self._rec = McapRecording(None, self.cell, context=ctx)
        log.info("live view on %s", self.url)
        return self

    def _relog_static(self) -> None:
        with self._relog_lock:
            time.sleep(0.05)  # let the subscription settle before the message goes out
            rec = self._rec
            if rec is not None:
                try:
                    rec.log_static()
                except Exception as err:
                    log.warning("live view: static frames: %s", err)

    # -- the service's hooks -------------------------------------------------------------

    def on_zone(self, job_id: str, out: ZoneOutcome) -> None:
        rec = self._rec
        if rec is None:
            return
        try:
            world = self.cell.world
            rec.log_zone(out, world.world_T_base if world is not None else None)
        except Exception as err:
            log.warning("live view: zone %d: %s", out.zone, err)

    def on_base_motion(self, t_s: float) -> None:
        rec = self._rec
        if rec is None:
            return
        try:
            rec.log_base_pose(t_s)
        except Exception as err:
            log.debug("live view: base pose: %s", err)

    def publish(self, suffix: str, payload: dict[str, Any]) -> None:
        """What the service puts on zenoh below its prefix: `state` to `/cell/state`,
        `events/jobs/<id>` to `/cell/events`; the rest is not shown."""
        if suffix == "state":
            ch = self._ch.get("state")
        elif suffix.startswith("events/"):
            ch = self._ch.get("events")
        else:
            return
        if ch is None:
            return
        try:
            ch.log(json.dumps(payload).encode())
        except Exception as err:
            log.debug("live view: %s: %s", suffix, err)

    def close(self) -> None:
        rec, self._rec = self._rec, None
        if rec is not None:
            rec.close()
        server, self._server = self._server, None
        if server is not None:
            try:
                server.stop()
            except Exception as err:
                log.debug("live view stop: %s", err)
        self._ch = {}
