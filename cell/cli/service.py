"""`rebar-cell serve | submit | status | estop`: the service and its zenoh clients.

Every command takes `--config FILE`, `--cell-id ID`, `--listen EP` and `--connect EP`
(zenoh endpoints, repeatable) that override the config (DESIGN §5). A listen endpoint with
port 0 (the config default) means the default port 7447 on that host, so `serve` and the
clients meet without further options on one machine.
"""

from __future__ import annotations

import json
import logging
import signal
import sys
import threading
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from cell.config import CellConfig, load_config

console = Console()
DEFAULT_PORT = 7447

ConfigOpt = Annotated[Path | None, typer.Option("--config", help="cell config (TOML)")]
CellIdOpt = Annotated[str | None, typer.Option("--cell-id", help="overrides cell_id")]
ListenOpt = Annotated[
    list[str] | None, typer.Option("--listen", help="zenoh endpoint to listen on (repeatable)")
]
ConnectOpt = Annotated[
    list[str] | None, typer.Option("--connect", help="zenoh endpoint to connect to (repeatable)")
]


def resolve_port0(endpoints: list[str]) -> list[str]:
    out = []
    for ep in endpoints:
        if ep.startswith(("tcp/", "tls/", "udp/", "quic/")) and ep.rsplit(":", 1)[-1] == "0":
            ep = ep.rsplit(":", 1)[0] + f":{DEFAULT_PORT}"
        out.append(ep)
    return out


def effective_config(
    config: Path | None,
    cell_id: str | None,
    listen: list[str] | None,
    connect: list[str] | None,
) -> CellConfig:
    """The config with the command-line overrides applied (validated again)."""
    from cell.config import config_from_dict

    cfg = load_config(config)
    # The cell config's zenoh endpoints always apply, also over a zenoh config file (the
    # service logs what they override there); the command line overrides them.
    data = cfg.model_dump(mode="python", exclude_unset=True)
    if cell_id is not None:
        data["cell_id"] = cell_id
    z = data.setdefault("zenoh", {})
    z["listen"] = resolve_port0(list(listen) if listen else list(cfg.zenoh.listen))
    if connect:
        z["connect"] = list(connect)
    return config_from_dict(data, source="command line")


def client_endpoints(cfg: CellConfig, connect: list[str] | None) -> list[str]:
    if connect:
        return list(connect)
    return [ep.replace("0.0.0.0", "127.0.0.1") for ep in cfg.zenoh.listen]


def _client(cfg: CellConfig, connect: list[str] | None, timeout_s: float = 10.0) -> Any:
    from cell.service import CellClient, session_config

    z = cfg.zenoh
    if z.config_file is not None:
        # The client's own zenoh file (its certificate, the cell's endpoint) holds, unless
        # --connect overrides the endpoint.
        eps = list(connect) if connect else None
        conf = session_config(  # a client listens nowhere
            "client" if z.mode == "client" else "peer", [], eps, False, z.config_file
        )
        return CellClient(cfg.cell_id, eps or [], timeout_s=timeout_s, zenoh_config=conf)
    return CellClient(cfg.cell_id, client_endpoints(cfg, connect), timeout_s=timeout_s)


def serve(
    config: ConfigOpt = None,
    cell_id: CellIdOpt = None,
    listen: ListenOpt = None,
    connect: ConnectOpt = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v")] = False,
    live: Annotated[
        bool,
        typer.Option(
            "--live", help="Live Foxglove view (WebSocket), as live.enabled = true in cell.toml."
        ),
    ] = False,
    live_port: Annotated[
        int | None,
        typer.Option("--live-port", min=0, max=65535, help="Live view port (overrides live.port)."),
    ] = None,
) -> None:
    """Run the cell service until SIGINT/SIGTERM."""
    from cell.service import CellService

    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    cfg = effective_config(config, cell_id, listen, connect)
    if live or live_port is not None:
        cfg = with_live(cfg, live, live_port)
    svc = CellService(cfg)
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    svc.start()
    for note in svc.journal.notes:
        console.print(f"[yellow]journal:[/] {note}")
    console.print(
        f"[bold]rebar-cell[/] serving cell [bold]{cfg.cell_id}[/] on {', '.join(cfg.zenoh.listen)}"
        f" (journal {cfg.journal_path})"
    )
    if svc.live is not None:
        console.print(f"live Foxglove view on [bold]{svc.live.url}[/] (Open connection...)")
    try:
        while not stop.wait(0.5):
            pass
    finally:
        svc.close()


def with_live(cfg: CellConfig, enable: bool, port: int | None) -> CellConfig:
    """The config with `--live` (turns the live view on) and `--live-port` applied."""
    live = cfg.live.model_copy(
        update={"enabled": cfg.live.enabled or enable, **({} if port is None else {"port": port})}
    )
    return cfg.model_copy(update={"live": live})


def follow_with_progress(client: Any, job: dict[str, Any], timeout_s: float) -> dict[str, Any]:
    """Print the job's live progress with rich until it ends; returns the final record."""
    job_id = job["job_id"]
    with Progress(
        TextColumn("[bold]{task.fields[state]:<11}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.description}"),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    ) as prog:
        task = prog.add_task(f"job {job_id} ({job['kind']})", total=None, state=job["state"])

        def on_event(ev: dict[str, Any]) -> None:
            p = ev["progress"]
            desc = f"job {job_id} ({job['kind']})"
            if ev["type"] == "intersection" and ev.get("intersection"):
                ix = ev["intersection"]
                desc += f" zone {ix['zone']} #{ix['order']}: {ix['tie']}"
            elif ev["type"] == "docking" and ev.get("docking"):
                d = ev["docking"]
                desc += (
                    f" docked zone {d['zone']} in {d['iterations']} it"
                    if d["ok"]
                    else f" docking failed: {d['reason']}"
                )
            prog.update(
                task,
                completed=p["done"],
                total=p["total"] or None,
                state=ev["state"],
                description=desc,
            )

        rec: dict[str, Any] = client.follow(job_id, timeout_s, on_event=on_event)
        prog.update(
            task,
            completed=rec["progress"]["done"],
            total=rec["progress"]["total"] or None,
            state=rec["state"],
        )
    return rec


def submit(
    kind: Annotated[str, typer.Argument(help="dock, tie or cage")],
    zones: Annotated[int | None, typer.Option(help="cage: number of zones")] = None,
    zone_width: Annotated[float | None, typer.Option(help="cage: zone width (m)")] = None,
    direction: Annotated[str | None, typer.Option(help="cage: left or right")] = None,
    standoff: Annotated[float | None, typer.Option(help="dock/cage: stand-off (m)")] = None,
    max_count: Annotated[int | None, typer.Option(help="tie/cage: at most this many ties")] = None,
    order_method: Annotated[str | None, typer.Option(help="tie/cage: plane or pixel")] = None,
    spec_json: Annotated[
        str | None, typer.Option("--spec", help="extra spec fields as JSON")
    ] = None,
    timeout: Annotated[float, typer.Option(help="give up following after this (s)")] = 3600.0,
    no_wait: Annotated[bool, typer.Option("--no-wait", help="print the record and exit")] = False,
    config: ConfigOpt = None,
    cell_id: CellIdOpt = None,
    listen: ListenOpt = None,
    connect: ConnectOpt = None,
) -> None:
    """Submit a job and follow it to its end; exit code 0 only when it ends `done`."""
    from cell.service import RemoteError

    cfg = effective_config(config, cell_id, listen, None)
    spec: dict[str, Any] = {"kind": kind}
    for key, value in (
        ("zones", zones),
        ("zone_width_m", zone_width),
        ("direction", direction),
        ("standoff_m", standoff),
        ("max_count", max_count),
        ("order_method", order_method),
    ):
        if value is not None:
            spec[key] = value
    if spec_json:
        spec.update(json.loads(spec_json))
    with _client(cfg, connect) as client:
        try:
            rec = client.submit(spec)
        except RemoteError as err:
            console.print(f"[bold red]rejected[/] ({err.code}): {err.remote_message}")
            raise typer.Exit(1) from None
        console.print(f"submitted job [bold]{rec['job_id']}[/] ({kind})")
        if no_wait:
            console.print_json(json.dumps(rec))
            raise typer.Exit(0)
        rec = follow_with_progress(client, rec, timeout)
    colour = {"done": "green", "failed": "red", "cancelled": "yellow"}.get(rec["state"], "white")
    reason = f": {rec['reason']}" if rec.get("reason") else ""
    console.print(f"job {rec['job_id']} [bold {colour}]{rec['state']}[/]{reason}")
    raise typer.Exit(0 if rec["state"] == "done" else 1)


def status(
    config: ConfigOpt = None,
    cell_id: CellIdOpt = None,
    listen: ListenOpt = None,
    connect: ConnectOpt = None,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Print the cell state and its jobs."""
    cfg = effective_config(config, cell_id, listen, None)
    with _client(cfg, connect) as client:
        state = client.state()
        jobs = client.jobs()
    if as_json:
        print(json.dumps({"state": state, "jobs": jobs}, indent=1))
        return
    console.print(
        f"cell [bold]{state['cell_id']}[/]: mode [bold]{state['mode']}[/], e-stop "
        f"{'ON' if state['estop'] else 'off'}, job {state['job_id'] or '-'}"
        + (f", faults: {'; '.join(state['faults'])}" if state["faults"] else "")
    )
    table = Table(title="jobs")
    for col in ("job_id", "kind", "state", "progress", "reason"):
        table.add_column(col)
    for j in jobs:
        p = j["progress"]
        table.add_row(
            j["job_id"], j["kind"], j["state"], f"{p['done']}/{p['total']}", j["reason"] or ""
        )
    console.print(table)


def estop(
    action: Annotated[str, typer.Argument(help="on (engage) or off (release)")],
    config: ConfigOpt = None,
    cell_id: CellIdOpt = None,
    listen: ListenOpt = None,
    connect: ConnectOpt = None,
) -> None:
    """Engage or release the e-stop."""
    from cell.service import RemoteError

    if action not in ("on", "off"):
        console.print(f"[red]estop {action!r}: expected on or off")
        raise typer.Exit(2)
    cfg = effective_config(config, cell_id, listen, None)
    with _client(cfg, connect) as client:
        try:
            state = client.estop(action == "on")
        except RemoteError as err:
            console.print(f"[bold red]refused[/] ({err.code}): {err.remote_message}")
            raise typer.Exit(1) from None
    console.print(f"e-stop {'ENGAGED' if state['estop'] else 'released'}; mode {state['mode']}")


def register(app: typer.Typer) -> None:
    app.command("serve")(serve)
    app.command("submit")(submit)
    app.command("status")(status)
    app.command("estop")(estop)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(0)
