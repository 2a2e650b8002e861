"""`rebar-cell site serve | router | submit | status`: the site coordinator, a zenoh router
session, and a client of the site API (docs/site.md)."""

from __future__ import annotations

import json
import logging
import signal
import threading
from pathlib import Path
from types import FrameType
from typing import Annotated

import typer

site_app = typer.Typer(
    help="A site of several robots: coordinator and router.", no_args_is_help=True
)

ConnectOpt = Annotated[
    list[str] | None, typer.Option("--connect", help="zenoh endpoint to connect to (repeatable)")
]
ListenOpt = Annotated[
    list[str] | None, typer.Option("--listen", help="zenoh endpoint to listen on (repeatable)")
]


def register(app: typer.Typer) -> None:
    app.add_typer(site_app, name="site")


def _logging(verbose: bool) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    for noisy in ("cell.jobs", "motion", "perception"):
        logging.getLogger(noisy).setLevel(logging.WARNING)


@site_app.command("serve")
def serve(
    config: Annotated[Path, typer.Option("--config", help="site config (TOML)")],
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v")] = False,
) -> None:
    """Run the site coordinator until SIGINT/SIGTERM."""
    from cell.site.coordinator import SiteCoordinator
    from cell.site.schemas import load_site_config

    _logging(verbose)
    cfg = load_site_config(config)
    if connect or listen:
        z = cfg.zenoh.model_copy(
            update={"connect": connect or cfg.zenoh.connect, "listen": listen or cfg.zenoh.listen}
        )
        cfg = cfg.model_copy(update={"zenoh": z})
    stop = threading.Event()

    def on_signal(_sig: int, _frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    with SiteCoordinator(cfg):
        while not stop.wait(0.5):
            pass


@site_app.command("router")
def router(
    listen: ListenOpt = None,
    connect: ConnectOpt = None,
    zenoh_config: Annotated[
        Path | None, typer.Option("--zenoh-config", help="zenoh config file (TLS, ACL)")
    ] = None,
) -> None:
    """Run a zenoh router (a Python session in router mode) until SIGINT/SIGTERM."""
    from cell.site.router import run_router

    _logging(False)
    run_router(list(listen or []), list(connect or []), zenoh_config)


@site_app.command("submit")
def submit(
    site_id: Annotated[str, typer.Option("--site-id")],
    connect: ConnectOpt = None,
    cage: Annotated[list[str] | None, typer.Option("--cage", help="cage id (repeatable)")] = None,
    zone: Annotated[
        list[str] | None, typer.Option("--zone", help="<cage_id>/<zone_id> (repeatable)")
    ] = None,
) -> None:
    """Submit a site job; prints its record."""
    import zenoh

    from cell.service import ask, session_config

    s = zenoh.open(session_config("client", [], list(connect or ["tcp/127.0.0.1:7447"])))
    try:
        spec = {"cages": list(cage or []), "zones": list(zone or [])}
        rec = ask(s, f"rebar/site/{site_id}/api/jobs", json.dumps(spec), 10.0)
        print(json.dumps(rec, indent=1))
    finally:
        s.close()  # type: ignore[no-untyped-call]  # zenoh's stub is untyped


@site_app.command("status")
def status(site_id: Annotated[str, typer.Option("--site-id")], connect: ConnectOpt = None) -> None:
    """Print the site's state (cells, jobs running)."""
    import zenoh

    from cell.service import ask, session_config

    s = zenoh.open(session_config("client", [], list(connect or ["tcp/127.0.0.1:7447"])))
    try:
        print(json.dumps(ask(s, f"rebar/site/{site_id}/api/state", None, 10.0), indent=1))
    finally:
        s.close()  # type: ignore[no-untyped-call]  # zenoh's stub is untyped
