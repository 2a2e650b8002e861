"""The cell service over zenoh, exactly the API of DESIGN §5, under `rebar/<cell_id>/`.

| key                          | kind              | payload                                      |
|------------------------------|-------------------|----------------------------------------------|
| `api/jobs`                   | queryable         | job spec JSON -> job record; none -> list     |
| `api/jobs/<job_id>`          | queryable         | -> job record                                |
| `api/jobs/<job_id>/cancel`   | queryable         | -> job record after cancel                   |
| `api/estop`                  | queryable         | `{"engage": bool}` -> cell state; none: read |
| `api/state`                  | queryable         | -> cell state                                |
| `estop`                      | subscriber        | any put engages the e-stop                   |
| `events/jobs/<job_id>`       | publisher         | `JobEvent`                                   |
| `state`                      | publisher (10 Hz) | `CellState`                                  |
| `alive`                      | liveliness token  | present while the service runs               |

Queries on `api/**` are dispatched by the route table `CellService._routes` (key pattern ->
handler; a `<name>` chunk matches one key chunk and is passed to the handler as `name`); a
key that matches no route is `not_found`. Every request is validated (size cap, UTF-8,
JSON, pydantic); a bad one gets `reply_err` with `{"error": {"code", "message"}}` and the
service keeps running. Handlers run on a small thread pool, never on zenoh's own threads,
so a slow request cannot stall the session. `CellClient` is the matching client (CLI, demo,
tests).
"""

from __future__ import annotations

import json
import logging
import socket
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from cell.assembly import Cell, build_cell
from cell.config import CellConfig
from cell.jobs import JobRunner, ZoneOutcome
from cell.journal import Journal
from cell.schemas import TERMINAL_STATES, ErrorReply, EstopRequest, JobList, JobRecord
from perception.frames import CameraIntrinsics
from rebar_common.errors import CellError, InputError, JobError

log = logging.getLogger(__name__)

JSON = zenoh.Encoding.APPLICATION_JSON
#: An e-stop request is a few bytes; a larger one is not looked at on the fast path.
ESTOP_PAYLOAD_MAX = 4096


class ServiceError(CellError):
    code = "service_error"


class PayloadTooLarge(InputError):
    code = "payload_too_large"


class BadPayload(InputError):
    code = "bad_payload"


class NotFound(JobError):
    code = "not_found"


#: An API handler: the parsed query payload (None when there is none) and the key's
#: `<name>` chunks as keyword arguments -> the reply body.
Handler = Callable[..., dict[str, Any]]


@dataclass(frozen=True)
class Route:
    """One API key pattern under `rebar/<cell_id>/`, chunks separated by `/`; a chunk
    `<name>` matches any one chunk of the key and is handed to the handler as `name`."""

    pattern: str
    handler: Handler

    def match(self, parts: Sequence[str]) -> dict[str, str] | None:
        """The `<name>` values when the key's chunks `parts` match, else None."""
        chunks = self.pattern.split("/")
        if len(chunks) != len(parts):
            return None
        params: dict[str, str] = {}
        for chunk, part in zip(chunks, parts, strict=True):
            if chunk.startswith("<") and chunk.endswith(">"):
                params[chunk[1:-1]] = part
            elif chunk != part:
                return None
        return params


def match_route(routes: Sequence[Route], rel_key: str) -> tuple[Handler, dict[str, str]] | None:
    """The handler of the first route that matches `rel_key` (the key below the cell's
    prefix) and its `<name>` values, or None."""
    parts = rel_key.split("/")
    for route in routes:
        params = route.match(parts)
        if params is not None:
            return route.handler, params
    return None


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """A `tcp/<host>:<port>` endpoint on a port that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port = s.getsockname()[1]
    return f"tcp/{host}:{port}"


def session_config(
    mode: str,
    listen: list[str],
    connect: list[str],
    multicast_scouting: bool = False,
    config_file: Path | None = None,
) -> zenoh.Config:
    """A zenoh config that listens and connects only where told (gossip and multicast
    scouting off unless asked); a zenoh config file (TLS, ACL) is the starting point when
    given, and explicit endpoints override its own."""
    conf = zenoh.Config.from_file(str(config_file)) if config_file is not None else zenoh.Config()
    if config_file is None or mode:
        conf.insert_json5("mode", json.dumps(mode))
    if config_file is None:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
        conf.insert_json5("scouting/gossip/enabled", "false")
    if listen or config_file is None:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect or config_file is None:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return conf


def _restore_sim_state(journal: Journal) -> tuple[tuple[float, float, float], Any] | None:
    """Where the simulated robot stood when the service stopped, if a job was running."""
    unfinished = [j for j in journal.jobs() if j.get("state") not in TERMINAL_STATES]
    st = journal.get_value("sim_state")
    if not unfinished or not isinstance(st, dict):
        return None
    try:
        pose = (float(st["x_m"]), float(st["y_m"]), float(st["yaw_rad"]))
        q = np.asarray(st["q_rad"], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        return None
    return pose, q


class CellService:
    def __init__(
        self,
        config: CellConfig,
        *,
        cell: Cell | None = None,
        intrinsics: CameraIntrinsics | None = None,
        state_period_s: float = 0.1,
        on_zone: Callable[[str, ZoneOutcome], None] | None = None,
        zenoh_config: zenoh.Config | None = None,
    ) -> None:
        self.config = config
        self.prefix = f"rebar/{config.cell_id}"
        self.max_payload = config.zenoh.max_payload_bytes
        self.journal = Journal(config.journal_path)
        if cell is None:
            restored = _restore_sim_state(self.journal)
            cell = build_cell(
                config,
                intrinsics=intrinsics,
                start_pose=restored[0] if restored else None,
                q0_rad=restored[1] if restored else None,
            )
        self.cell = cell
        self.state_period_s = state_period_s
        self._zconf = zenoh_config
        self._pool = ThreadPoolExecutor(max_workers=4, thread_name_prefix="api")
        # E-stop requests never wait behind the shared workers: releases and state reads
        # of api/estop have this worker; every engage gets a thread of its own.
        self._estop_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="estop")
        self._session: zenoh.Session | None = None
        self._decls: list[Any] = []
        self._publishers: dict[str, Any] = {}
        self._pub_lock = threading.Lock()
        self._stop = threading.Event()
        self._state_thread: threading.Thread | None = None
        self.runner = JobRunner(cell, self.journal, publish=self._put, on_zone=on_zone)
        #: The API (DESIGN §5): key pattern below the cell's prefix -> handler.
        self._routes: tuple[Route, ...] = (
            Route("api/jobs", self._jobs),
            Route("api/jobs/<job_id>", self._job_record),
            Route("api/jobs/<job_id>/cancel", self._job_cancel),
            Route("api/estop", self._estop),
            Route("api/state", self._state),
        )

    # -- lifecycle -----------------------------------------------------------------------

    def start(self) -> CellService:
        z = self.config.zenoh
        # With a zenoh config file its own endpoints hold unless the cell config sets them.
        explicit = z.config_file is None or "listen" in z.model_fields_set
        listen = z.listen if explicit else []
        connect = z.connect if z.config_file is None or "connect" in z.model_fields_set else []
        conf = self._zconf or session_config(
            z.mode, listen, connect, z.multicast_scouting, z.config_file
        )
        self.cell.connect()
        self._session = zenoh.open(conf)
        s = self._session
        self._decls.append(s.declare_queryable(f"{self.prefix}/api/**", self._on_query))
        self._decls.append(s.declare_subscriber(f"{self.prefix}/estop", self._on_estop_put))
        self._decls.append(s.liveliness().declare_token(f"{self.prefix}/alive"))
        for note in self.journal.notes:
            log.warning("%s", note)
        self.runner.start()
        self._state_thread = threading.Thread(target=self._state_loop, name="state", daemon=True)
        self._state_thread.start()
        log.info("cell service %r up", self.config.cell_id)
        return self

    def close(self) -> None:
        self._stop.set()
        self.runner.shutdown()
        if self._state_thread is not None:
            self._state_thread.join(2.0)
        self._pool.shutdown(wait=True, cancel_futures=True)
        self._estop_pool.shutdown(wait=True, cancel_futures=True)
        for d in reversed(self._decls):
            try:
                d.undeclare()
            except Exception:
                pass
        self._decls.clear()
        with self._pub_lock:
            for p in self._publishers.values():
                try:
                    p.undeclare()
                except Exception:
                    pass
            self._publishers.clear()
        if self._session is not None:
            self._session.close()  # type: ignore[no-untyped-call]  # zenoh's stub is untyped
            self._session = None
        self.cell.close()
        self.journal.close()

    def __enter__(self) -> CellService:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def serve_forever(self) -> None:
        while not self._stop.wait(0.5):
            pass

    # -- publishing ----------------------------------------------------------------------

    def _put(self, suffix: str, payload: dict[str, Any]) -> None:
        s = self._session
        if s is None:
            return
        key = f"{self.prefix}/{suffix}"
        with self._pub_lock:
            pub = self._publishers.get(key)
            if pub is None:
                pub = s.declare_publisher(key, encoding=JSON)
                self._publishers[key] = pub
            pub.put(json.dumps(payload))
            # A job's last event: its publisher is not needed any more.
            if suffix.startswith("events/jobs/") and payload.get("state") in TERMINAL_STATES:
                self._publishers.pop(key).undeclare()

    def _state_loop(self) -> None:
        while not self._stop.wait(self.state_period_s):
            try:
                self._put("state", self.runner.cell_state().model_dump(mode="json"))
            except Exception as err:
                log.error("state publication failed: %s", err)

    # -- requests ------------------------------------------------------------------------

    def _on_estop_put(self, sample: zenoh.Sample) -> None:
        # The fast path: no parsing, nothing to validate; any put engages. The flag is set
        # here, on zenoh's thread; stopping the devices runs on a thread of its own.
        log.error("e-stop put on %s", sample.key_expr)
        self.runner.engage_estop()
        threading.Thread(target=self._stop_devices, name="estop-engage", daemon=True).start()

    def _stop_devices(self) -> None:
        try:
            self.runner.stop_for_estop()
        except Exception:  # never take the service down; the flag is already set
            log.exception("e-stop: stopping the devices failed")

    def _engage_and_answer(self, query: zenoh.Query) -> None:
        try:
            body = self.runner.stop_for_estop().model_dump(mode="json")
            query.reply(query.key_expr, json.dumps(body), encoding=JSON)
        except Exception as err:
            log.exception("e-stop engage reply failed")
            self._reply_err(query, "internal_error", f"{type(err).__name__}: {err}")
        finally:
            query.drop()  # type: ignore[no-untyped-call]  # zenoh's stub is untyped

    def _is_engage(self, query: zenoh.Query) -> bool:
        """An `api/estop` query whose (small) payload says engage: true."""
        payload = query.payload
        if payload is None or len(payload) > ESTOP_PAYLOAD_MAX:
            return False
        try:
            data = json.loads(payload.to_bytes())
        except (ValueError, RecursionError):
            return False
        return isinstance(data, dict) and data.get("engage") is True

    def _on_query(self, query: zenoh.Query) -> None:
        if str(query.key_expr) == f"{self.prefix}/api/estop":
            if self._is_engage(query):
                # Engage wins at once: the flag is set before anything can queue.
                self.runner.engage_estop()
                threading.Thread(
                    target=self._engage_and_answer, args=(query,), name="estop-engage", daemon=True
                ).start()
                return
            pool = self._estop_pool
        else:
            pool = self._pool
        try:
            pool.submit(self._answer, query)
        except RuntimeError:  # shutting down
            query.reply_err(
                json.dumps(ErrorReply.of("shutting_down", "service stopping").model_dump())
            )

    def _answer(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        try:
            body = self._handle(key, query.payload)
            query.reply(query.key_expr, json.dumps(body), encoding=JSON)
        except CellError as err:
            self._reply_err(query, err.code, str(err))
        except Exception as err:  # never take the service down
            log.exception("query %s failed", key)
            self._reply_err(query, "internal_error", f"{type(err).__name__}: {err}")
        finally:
            query.drop()  # type: ignore[no-untyped-call]  # zenoh's stub is untyped

    @staticmethod
    def _reply_err(query: zenoh.Query, code: str, message: str) -> None:
        try:
            query.reply_err(json.dumps(ErrorReply.of(code, message).model_dump()), encoding=JSON)
        except Exception as err:
            log.error("could not send an error reply: %s", err)

    def _payload(self, payload: zenoh.ZBytes | None) -> Any:
        if payload is None:
            return None
        raw = payload.to_bytes()
        if len(raw) > self.max_payload:
            raise PayloadTooLarge(
                f"payload of {len(raw)} bytes exceeds the limit of {self.max_payload} bytes"
            )
        if not raw.strip():
            return None
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as err:
            raise BadPayload(f"payload is not UTF-8 text: {err}") from None
        try:
            return json.loads(text)
        except json.JSONDecodeError as err:
            raise BadPayload(f"payload is not JSON: {err}") from None

    def _handle(self, key: str, payload: zenoh.ZBytes | None) -> dict[str, Any]:
        if any(c in key for c in "*$?"):
            raise BadPayload(f"wildcard queries are not served: {key!r}")
        rel = key[len(self.prefix) + 1 :] if key.startswith(self.prefix + "/") else ""
        data = self._payload(payload)
        found = match_route(self._routes, rel)
        if found is None:
            raise NotFound(f"no such API key {key!r}")
        handler, params = found
        return handler(data, **params)

    # -- the API handlers: (the parsed payload, the key's `<params>`) -> the reply ----------

    def _jobs(self, data: Any) -> dict[str, Any]:
        if data is None:
            return JobList(jobs=self.runner.list()).model_dump(mode="json")
        if not isinstance(data, dict):
            raise JobError(f"a job spec is a JSON object, got {type(data).__name__}")
        return self.runner.submit(data).model_dump(mode="json")

    def _job_record(self, data: Any, job_id: str) -> dict[str, Any]:
        return self._job(job_id).model_dump(mode="json")

    def _job_cancel(self, data: Any, job_id: str) -> dict[str, Any]:
        self._job(job_id)
        return self.runner.cancel(job_id).model_dump(mode="json")

    def _estop(self, data: Any) -> dict[str, Any]:
        if data is None:
            return self.runner.cell_state().model_dump(mode="json")
        try:
            req = EstopRequest.model_validate(data)
        except Exception as err:
            raise BadPayload(f'e-stop request: expected {{"engage": true|false}}: {err}') from None
        return self.runner.set_estop(req.engage, req.epoch).model_dump(mode="json")

    def _state(self, data: Any) -> dict[str, Any]:
        return self.runner.cell_state().model_dump(mode="json")

    def _job(self, job_id: str) -> JobRecord:
        try:
            return self.runner.get(job_id)
        except JobError:
            raise NotFound(f"no job {job_id!r}") from None


# ------------------------------------------------------------------------------------------
# Client


class RemoteError(CellError):
    """The service answered with an error payload."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.remote_message = message


class CellClient:
    """A zenoh client of the cell service (its own session)."""

    def __init__(
        self,
        cell_id: str,
        connect: list[str],
        *,
        mode: str = "peer",
        timeout_s: float = 10.0,
        zenoh_config: zenoh.Config | None = None,
    ) -> None:
        self.prefix = f"rebar/{cell_id}"
        self.timeout_s = timeout_s
        conf = zenoh_config or session_config(mode, [], connect)
        self.session = zenoh.open(conf)

    def close(self) -> None:
        self.session.close()  # type: ignore[no-untyped-call]  # zenoh's stub is untyped

    def __enter__(self) -> CellClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def request(self, suffix: str, payload: bytes | str | None = None) -> dict[str, Any]:
        """One query; the service's error reply becomes `RemoteError`; no answer within the
        timeout is `ServiceError`."""
        kwargs: dict[str, Any] = {"timeout": self.timeout_s}
        if payload is not None:
            kwargs["payload"] = payload
        replies = self.session.get(f"{self.prefix}/{suffix}", **kwargs)
        for reply in replies:
            if reply.ok is not None:
                return dict(json.loads(reply.ok.payload.to_bytes()))
            err = reply.err
            if err is None:  # a reply is either ok or an error; never both missing
                raise ServiceError(f"an empty reply from {self.prefix}/{suffix}")
            raw = err.payload.to_bytes()
            try:
                body = json.loads(raw)["error"]
                raise RemoteError(str(body["code"]), str(body["message"]))
            except (ValueError, KeyError, TypeError):
                raise RemoteError("error", raw.decode("utf-8", "replace")) from None
        raise ServiceError(
            f"no answer from {self.prefix}/{suffix} within {self.timeout_s} s (is the service "
            "running and reachable?)"
        )

    def submit(self, spec: dict[str, Any]) -> dict[str, Any]:
        return self.request("api/jobs", json.dumps(spec))

    def jobs(self) -> list[dict[str, Any]]:
        return list(self.request("api/jobs")["jobs"])

    def job(self, job_id: str) -> dict[str, Any]:
        return self.request(f"api/jobs/{job_id}")

    def cancel(self, job_id: str) -> dict[str, Any]:
        return self.request(f"api/jobs/{job_id}/cancel", b"")

    def estop(self, engage: bool) -> dict[str, Any]:
        return self.request("api/estop", json.dumps({"engage": engage}))

    def state(self) -> dict[str, Any]:
        return self.request("api/estop")

    def alive(self, timeout_s: float = 2.0) -> bool:
        replies = self.session.liveliness().get(f"{self.prefix}/alive", timeout=timeout_s)
        return any(r.ok is not None for r in replies)

    def wait_alive(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.alive(1.0):
                return True
            time.sleep(0.1)
        return False

    @contextmanager
    def events(self, job_id: str = "*") -> Iterator[Any]:
        """A FIFO of the job's events: `.recv()` blocks; use `try_recv()` for polling."""
        sub = self.session.declare_subscriber(
            f"{self.prefix}/events/jobs/{job_id}", zenoh.handlers.FifoChannel(1024)
        )
        try:
            yield sub
        finally:
            sub.undeclare()  # type: ignore[no-untyped-call]  # zenoh's stub is untyped

    def follow(
        self,
        job_id: str,
        timeout_s: float,
        on_event: Callable[[dict[str, Any]], None] | None = None,
        poll_s: float = 0.5,
    ) -> dict[str, Any]:
        """Wait for the job to end (events plus polling the record); bounded."""
        deadline = time.monotonic() + timeout_s
        with self.events(job_id) as sub:
            last_poll = 0.0
            while time.monotonic() < deadline:
                sample = sub.try_recv()
                if sample is not None:
                    ev = json.loads(sample.payload.to_bytes())
                    if on_event is not None:
                        on_event(ev)
                    if ev.get("state") in TERMINAL_STATES and ev["type"] == "state":
                        return self.job(job_id)
                    continue
                if time.monotonic() - last_poll > poll_s:
                    last_poll = time.monotonic()
                    rec = self.job(job_id)
                    if rec["state"] in TERMINAL_STATES:
                        return rec
                time.sleep(0.02)
        raise ServiceError(f"job {job_id} did not end within {timeout_s} s")
