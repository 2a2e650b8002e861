"""`rebar-cell sim ursim`: run the UR controller emulator (drivers/sim/ursim/) in the foreground."""

from __future__ import annotations

from typing import Annotated

import typer


def register(app: typer.Typer) -> None:
    app.command("ursim")(ursim)


def ursim(
    host: Annotated[str, typer.Option(help="address to listen on (loopback by default)")] = (
        "127.0.0.1"
    ),
    rtde_port: Annotated[int, typer.Option(help="RTDE port (ur_rtde only uses 30004)")] = 30004,
    dashboard_port: Annotated[int, typer.Option(help="dashboard server port")] = 29999,
    script_port: Annotated[int, typer.Option(help="URScript port (ur_rtde uses 30003)")] = 30003,
    control_port: Annotated[
        int, typer.Option(help="JSON-lines control port for fault injection; 0 picks one")
    ] = 0,
    pstop_unlock_delay_s: Annotated[
        float, typer.Option(help="refuse 'unlock protective stop' this long after a stop")
    ] = 5.0,
    verbose: Annotated[bool, typer.Option(help="log every script and program change")] = False,
) -> None:
    """Emulate a UR e-Series controller that the real ur_rtde library connects to.

    ur_rtde 1.6.5 connects to fixed ports, so run one emulator per loopback address
    (e.g. --host 127.0.0.2) rather than on other ports. Prints one `URSIM_READY {json}` line
    with the ports once it listens; stops on Ctrl-C.
    """
    import logging
    import sys

    from drivers.sim.ursim import URSimConfig, print_ready, serve

    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        format="ursim %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    config = URSimConfig(
        host=host,
        rtde_port=rtde_port,
        dashboard_port=dashboard_port,
        script_port=script_port,
        control_port=control_port,
        pstop_unlock_delay_s=pstop_unlock_delay_s,
    )
    serve(config, print_ready)
