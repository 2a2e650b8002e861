"""The `rebar-cell` command line.

Sub-command groups live in their own modules and register themselves here: simulator
commands (`sim ...`) in `cell.sim_cli`, benchmarks (`bench ...`) in `cell.bench.*`.
"""

from __future__ import annotations

import importlib
import sys

import typer
from rich.console import Console

from rebar_common.errors import CellError

app = typer.Typer(
    name="rebar-cell",
    help="Cell controller for a mobile rebar-tying robot.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
sim_app = typer.Typer(help="The synthetic rebar-cage RGB-D simulator.", no_args_is_help=True)
bench_app = typer.Typer(help="Seeded benchmarks; each writes JSON.", no_args_is_help=True)
app.add_typer(sim_app, name="sim")
app.add_typer(bench_app, name="bench")

err_console = Console(stderr=True)

# Modules that add commands; each exposes `register(app)` for its group.
SIM_MODULES = ["cell.sim_cli"]
BENCH_MODULES: list[str] = ["cell.bench.sim", "cell.bench.plan"]
TOP_MODULES = ["cell.demo", "cell.camera_cli"]


def _register() -> None:
    for group, names in ((sim_app, SIM_MODULES), (bench_app, BENCH_MODULES), (app, TOP_MODULES)):
        for name in names:
            importlib.import_module(name).register(group)


_register()


def main() -> None:
    """Entry point: CellErrors become one clear line on stderr and exit code 2."""
    try:
        app(standalone_mode=False)
    except CellError as err:
        err_console.print(f"[bold red]error[/] ({err.code}): {err}")
        sys.exit(2)
    except typer.Exit as e:
        sys.exit(e.exit_code)
    except Exception as e:  # click usage errors and aborts
        import click

        if isinstance(e, click.exceptions.ClickException):
            e.show()
            sys.exit(e.exit_code)
        if isinstance(e, click.exceptions.Abort):
            sys.exit(130)
        raise


if __name__ == "__main__":
    main()
