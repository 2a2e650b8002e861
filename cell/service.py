"""The cell service over zenoh, exactly the API of DESIGN §5, under `rebar/<cell_id>/`.

| key                          | kind              | payload                                      |
|------------------------------|-------------------|----------------------------------------------|
| `api/jobs`                   | queryable         | job spec JSON -> job record; none -> list     |
| `api/jobs/<job_id>`          | queryable         | -> job record                                |
| `api/jobs/<job_id>/cancel`   | queryable         | -> job record after cancel                   |
| `api/estop`                  | queryable         | `{"engage": bool, "epoch"}` -> cell state    |
| `api/state`                  | queryable         | -> cell state                                |
| `estop`                      | subscriber        | any put engages the e-stop                   |
| `events/jobs/<job_id>`       | publisher         | `JobEvent`                                   |
| `state`                      | publisher (10 Hz) | `CellState`                                  |
| `alive`                      | liveliness token  | present while the service runs               |
| `api/lease`                  | queryable         | `LeaseRequest` -> `LeaseStatus` (site cells)  |
| `api/site`                   | queryable         | -> `CellSiteInfo` (site cells)               |

A cell with `site.site_id` set is one robot of a site (`cell.site`, docs/site.md): it takes
zone leases from its site's coordinator and runs `zone` jobs under them.

Queries on `api/**` are dispatched by the route table `CellService._routes` (key pattern ->
handler; a `<name>` chunk matches one key chunk and is passed to the handler as `name`); a
key that matches no route is `not_found`. Every request is validated (size cap, UTF-8,
JSON, nesting depth, pydantic in strict mode); a bad one gets `reply_err` with
`{"error": {"code", "message"}}` (JSON, encoding application/json) and the service keeps
running. The size cap is checked on the payload's length before a byte of it is copied or
decoded. Handlers run on a small thread pool, never on zenoh's own threads,
so a slow request cannot stall the session. `CellClient` is the matching client (CLI, demo,
tests).

Over 500 lines on purpose: the service and its client speak the same keys, payload rules and
error codes; kept together so one cannot drift from the other.
"""

from __future__ import annotations

import json
import logging
import re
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
from cell.config import CellConfig, ZenohConfig
from cell.jobs import JobRunner, ZoneOutcome
from cell.journal import Journal
from cell.schemas import (
    TERMINAL_STATES,
    ErrorReply,
    JobList,
    JobRecord,
    parse_estop_request,
)
from cell.site.link import SiteLink
from perception.frames import CameraIntrinsics
from rebar_common.errors import CellError, InputError, JobError

log = logging.getLogger(__name__)

JSON = zenoh.Encoding.APPLICATION_JSON
#: An e-stop request is a few bytes; a larger one is not looked at on the fast path.
ESTOP_PAYLOAD_MAX = 4096
#: The deepest nesting of arrays and objects a request may have (a job spec needs 1).
MAX_JSON_DEPTH = 32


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
    #: Validates a payload (when there is one) before the handler sees it; raises a
    #: `CellError` naming the field.
    check: Callable[[Any], object] | None = None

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


def find_route(routes: Sequence[Route], rel_key: str) -> tuple[Route, dict[str, str]] | None:
    """The first route that matches `rel_key` (the key below the cell's prefix) and its
    `<name>` values, or None."""
    parts = rel_key.split("/")
    for route in routes:
        params = route.match(parts)
        if params is not None:
            return route, params
    return None


def match_route(routes: Sequence[Route], rel_key: str) -> tuple[Handler, dict[str, str]] | None:
    """The handler of the first route that matches `rel_key` and its `<name>` values."""
    found = find_route(routes, rel_key)
    return None if found is None else (found[0].handler, found[1])


def json_depth(raw: bytes) -> int:
    """How deeply arrays and objects nest in the JSON text `raw` (brackets inside strings
    do not count), without parsing it: no recursion, linear time."""
    if b"[" not in raw and b"{" not in raw:
        return 0
    text = _JSON_STRING.sub(b'""', raw)
    brackets = np.frombuffer(text.translate(None, _NOT_BRACKETS), dtype=np.uint8)
    if brackets.size == 0:
        return 0
    steps = np.where((brackets == ord("[")) | (brackets == ord("{")), 1, -1)
    return int(np.cumsum(steps).max())


_JSON_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"', re.DOTALL)
_NOT_BRACKETS = bytes(b for b in range(256) if b not in b"[]{}")


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def undeclare_all(declarations: Sequence[Any]) -> None:
    """Undeclare each zenoh declaration (queryable, subscriber, publisher, token) in turn;
    one that fails (its session already gone) does not keep the others declared."""
    for d in declarations:
        try:
            d.undeclare()
        except Exception:
            pass


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """A `tcp/<host>:<port>` endpoint on a port that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port = s.getsockname()[1]
    return f"tcp/{host}:{port}"


def session_config(
    mode: str,
    listen: list[str] | None,
    connect: list[str] | None,
    multicast_scouting: bool = False,
    config_file: Path | None = None,
) -> zenoh.Config:
    """A zenoh config that listens and connects only where told, gossip and multicast
    scouting off unless asked. A zenoh config file (TLS, ACL) is the starting point when
    given; `mode`, the endpoints and the scouting settings are applied over it (logged
    where they change the file's). `listen`/`connect` None keeps the file's own (a client
    with its own file); without a file None is no endpoint."""
    conf = zenoh.Config.from_file(str(config_file)) if config_file is not None else zenoh.Config()
    settings: list[tuple[str, Any]] = [
        ("mode", mode),
        ("scouting/multicast/enabled", multicast_scouting),
        ("scouting/gossip/enabled", False),
    ]
    if listen is not None or config_file is None:
        settings.append(("listen/endpoints", list(listen or [])))
    if connect is not None or config_file is None:
        settings.append(("connect/endpoints", list(connect or [])))
    for key, value in settings:
        if config_file is not None:
            try:
                had = json.loads(conf.get_json(key))
            except Exception:  # not set in the file (zenoh's default)
                had = None
            if had != value:
                log.warning(
                    "zenoh config %s: %s = %s overridden by the cell config: %s",
                    config_file,
                    key,
                    json.dumps(had),
                    json.dumps(value),
                )
        conf.insert_json5(key, json.dumps(value))
    return conf


def cell_session_config(z: ZenohConfig) -> zenoh.Config:
    """The service's zenoh config: cell.toml's `[zenoh]` mode, listen, connect and
    multicast scouting always win over its `config_file` (defaults included: a cell that
    does not say where it listens listens on loopback); gossip scouting is off."""
    return session_config(
        z.mode, list(z.listen), list(z.connect), z.multicast_scouting, z.config_file
    )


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
        # Finished jobs beyond jobs.keep_finished are not loaded (nor kept in the journal).
        self.journal.prune_finished(config.jobs.keep_finished)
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
        #: The live Foxglove view (`[live]`), while the service runs with it on.
        self.live: Any = None
        self.runner = JobRunner(cell, self.journal, publish=self._put, on_zone=on_zone)
        self.site: SiteLink | None = None
        if config.site.site_id is not None:
            self.site = SiteLink(config.cell_id, config.site, self.journal, self._ask)
            self.runner.site = self.site
        #: The API (DESIGN §5): key pattern below the cell's prefix -> handler.
        self._routes: tuple[Route, ...] = (
            Route("api/jobs", self._jobs),
            Route("api/jobs/<job_id>", self._job_record),
            Route("api/jobs/<job_id>/cancel", self._job_cancel),
            Route("api/estop", self._estop, check=parse_estop_request),
            Route("api/state", self._state),
            Route("api/lease", self._lease),
            Route("api/site", self._site),
        )

    # -- lifecycle -----------------------------------------------------------------------

    def start(self) -> CellService:
        conf = self._zconf or cell_session_config(self.config.zenoh)
        self.cell.connect()
        self._session = zenoh.open(conf)
        s = self._session
        self._decls.append(s.declare_queryable(f"{self.prefix}/api/**", self._on_query))
        self._decls.append(s.declare_subscriber(f"{self.prefix}/estop", self._on_estop_put))
        self._decls.append(s.liveliness().declare_token(f"{self.prefix}/alive"))
        for note in self.journal.notes:
            log.warning("%s", note)
        if self.config.live.enabled:
            self._start_live()
        self.runner.start()
        self._state_thread = threading.Thread(target=self._state_loop, name="state", daemon=True)
        self._state_thread.start()
        log.info("cell service %r up", self.config.cell_id)
        return self

    def _start_live(self) -> None:
        """The live view, and the runner's hooks chained to it (after any already set)."""
        from cell.report.live import LiveView

        lc = self.config.live
        self.live = live = LiveView(self.cell, lc.host, lc.port).start()
        on_zone, on_base = self.runner.on_zone, self.runner.on_base_motion

        def zone_hook(job_id: str, out: ZoneOutcome) -> None:
            if on_zone is not None:
                on_zone(job_id, out)
            live.on_zone(job_id, out)

        def base_hook(t_s: float) -> None:
            if on_base is not None:
                on_base(t_s)
            live.on_base_motion(t_s)

        self.runner.on_zone, self.runner.on_base_motion = zone_hook, base_hook

    def close(self) -> None:
        self._stop.set()
        if self.site is not None:
            self.site.stopping.set()
        self.runner.shutdown()
        if self._state_thread is not None:
            self._state_thread.join(2.0)
        if self.live is not None:
            self.live.close()
            self.live = None
        self._pool.shutdown(wait=True, cancel_futures=True)
        self._estop_pool.shutdown(wait=True, cancel_futures=True)
        undeclare_all(list(reversed(self._decls)))
        self._decls.clear()
        with self._pub_lock:
            undeclare_all(list(self._publishers.values()))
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
        live = self.live
        if live is not None:
            live.publish(suffix, payload)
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
            return parse_estop_request(json.loads(payload.to_bytes())).engage
        except (ValueError, RecursionError, CellError):
            return False  # not a valid engage: the normal path answers bad_payload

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
        except RuntimeError:  # shutting down: the pools are closed, the queryable not yet
            try:
                self._reply_err(query, "shutting_down", "the cell service is stopping")
            finally:
                query.drop()  # type: ignore[no-untyped-call]  # zenoh's stub is untyped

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
        # The cap first, on the length alone: an oversize payload is never copied out of
        # zenoh's buffer (`to_bytes`), decoded or parsed.
        size = len(payload)
        if size > self.max_payload:
            raise PayloadTooLarge(
                f"payload of {size} bytes exceeds the limit of {self.max_payload} bytes "
                "(zenoh.max_payload_bytes)"
            )
        raw = payload.to_bytes()
        if not raw.strip():
            return None
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as err:
            raise BadPayload(f"payload is not UTF-8 text: {err}") from None
        depth = json_depth(raw)
        if depth > MAX_JSON_DEPTH:
            raise BadPayload(
                f"payload nests arrays/objects {depth} deep, nested deeper than "
                f"{MAX_JSON_DEPTH} is refused"
            )
        try:
            return json.loads(text, parse_constant=_no_constant)
        except (ValueError, RecursionError) as err:  # JSONDecodeError is a ValueError
            raise BadPayload(f"payload is not JSON: {err}") from None

    def _handle(self, key: str, payload: zenoh.ZBytes | None) -> dict[str, Any]:
        if any(c in key for c in "*$?"):
            raise BadPayload(f"wildcard queries are not served: {key!r}")
        rel = key[len(self.prefix) + 1 :] if key.startswith(self.prefix + "/") else ""
        data = self._payload(payload)
        found = find_route(self._routes, rel)
        if found is None:
            raise NotFound(f"no such API key {key!r}")
        route, params = found
        if route.check is not None and data is not None:
            route.check(data)
        return route.handler(data, **params)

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
        req = parse_estop_request(data)
        return self.runner.set_estop(req.engage, req.epoch).model_dump(mode="json")

    def _state(self, data: Any) -> dict[str, Any]:
        return self.runner.cell_state().model_dump(mode="json")

    def _lease(self, data: Any) -> dict[str, Any]:
        if self.site is None:
            raise NotFound("this cell is not part of a site (site.site_id is not set)")
        return self.site.lease_api(data)

    def _site(self, data: Any) -> dict[str, Any]:
        if self.site is None:
            raise NotFound("this cell is not part of a site (site.site_id is not set)")
        return self.site.info()

    def _ask(self, key: str, payload: str, timeout_s: float) -> dict[str, Any]:
        """One query of another party on the session (the site's ledger)."""
        s = self._session
        if s is None:
            raise ServiceError("the cell service is not running")
        return ask(s, key, payload, timeout_s)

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


def ask(
    session: zenoh.Session, key: str, payload: bytes | str | None, timeout_s: float
) -> dict[str, Any]:
    """One query, the first reply: its body, or `RemoteError` for an error reply;
    `ServiceError` when nothing answers within `timeout_s`."""
    kwargs: dict[str, Any] = {"timeout": timeout_s}
    if payload is not None:
        kwargs["payload"] = payload
    t0_s = time.monotonic()
    for reply in session.get(key, **kwargs):
        if reply.ok is not None:
            return dict(json.loads(reply.ok.payload.to_bytes()))
        err = reply.err
        if err is None:  # a reply is either ok or an error; never both missing
            raise ServiceError(f"an empty reply from {key}")
        raw = err.payload.to_bytes()
        try:
            body = json.loads(raw)["error"]
            raise RemoteError(str(body["code"]), str(body["message"]))
        except (ValueError, KeyError, TypeError):
            raise RemoteError("error", raw.decode("utf-8", "replace")) from None
    if time.monotonic() - t0_s < 0.5 * timeout_s:
        # zenoh ends a query at once where no queryable matches the key.
        raise ServiceError(
            f"nothing answers at {key} (no service declared there, or not reachable yet)"
        )
    raise ServiceError(
        f"no answer from {key} within {timeout_s} s (is the service running and reachable?)"
    )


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
        return ask(self.session, f"{self.prefix}/{suffix}", payload, self.timeout_s)

    def submit(self, spec: dict[str, Any]) -> dict[str, Any]:
        return self.request("api/jobs", json.dumps(spec))

    def jobs(self) -> list[dict[str, Any]]:
        return list(self.request("api/jobs")["jobs"])

    def job(self, job_id: str) -> dict[str, Any]:
        return self.request(f"api/jobs/{job_id}")

    def cancel(self, job_id: str) -> dict[str, Any]:
        return self.request(f"api/jobs/{job_id}/cancel", b"")

    def estop(self, engage: bool, epoch: int | None = None) -> dict[str, Any]:
        """Engage, or release the engagement `epoch` (None: the one the cell reports now,
        read first, so a press that lands after that read is never released by this)."""
        if engage:
            return self.request("api/estop", json.dumps({"engage": True}))
        if epoch is None:
            epoch = int(self.state()["estop_epoch"])
        return self.request("api/estop", json.dumps({"engage": False, "epoch": epoch}))

    def state(self) -> dict[str, Any]:
        return self.request("api/state")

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
