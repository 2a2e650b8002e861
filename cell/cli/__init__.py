"""The `rebar-cell` command line.

One module per command group, each exposing `register(app)` for its group:

| module              | commands                                         |
|---------------------|--------------------------------------------------|
| `cell.demo`         | `demo`                                           |
| `cell.cli.camera`   | `camera publish`                                 |
| `cell.cli.perceive` | `perceive`                                       |
| `cell.cli.replay`   | `replay`                                         |
| `cell.cli.service`  | `serve`, `submit`, `status`, `estop`             |
| `cell.cli.train`    | `train-detector`, `detector-card`                |
| `cell.cli.teach`    | `teach`                                          |
| `cell.cli.sim`      | `sim generate`, `sim view`                       |
| `cell.cli.ursim`    | `sim ursim`                                      |
| `cell.cli.site`     | `site serve`, `site router`, `site submit`, `site status` |
| `cell.bench.*`      | `bench sim`, `plan`, `cycle`, `detect`, `docking`, `pose`, `robustness`, `jobs` |
| `cell.site.bench`   | `bench site`                                     |

`main` is the console script (`rebar-cell = "cell.cli:main"`); `python -m cell.cli` runs
the same.
"""

from __future__ import annotations

import os

# Perception runs many small matrix products (RANSAC scoring, SC-RANSAC); a multi-threaded
# BLAS spins on them and doubles CPU time on a 2-core machine. One thread unless the
# operator says otherwise; must be set before numpy is first imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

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
SIM_MODULES = ["cell.cli.sim", "cell.cli.ursim"]
BENCH_MODULES: list[str] = [
    "cell.bench.sim",
    "cell.bench.plan",
    "cell.bench.cycle",
    "cell.bench.detect",
    "cell.bench.docking",
    "cell.bench.pose",
    "cell.bench.robustness",
    "cell.bench.jobs",
    "cell.site.bench",
]
TOP_MODULES = [
    "cell.demo",
    "cell.cli.camera",
    "cell.cli.perceive",
    "cell.cli.replay",
    "cell.cli.service",
    "cell.cli.train",
    "cell.cli.teach",
    "cell.cli.site",
]


def _register() -> None:
    groups: tuple[tuple[typer.Typer, list[str]], ...] = (
        (sim_app, SIM_MODULES),
        (bench_app, BENCH_MODULES),
        (app, TOP_MODULES),
    )
    for group, names in groups:
        for name in names:
            importlib.import_module(name).register(group)


_register()


def main() -> None:
    """Entry point: a CellError becomes one clear line on stderr and exit code 2."""
    from rich.markup import escape

    try:
        # standalone_mode=False hands exceptions to us; `typer.Exit(code)` comes back as
        # the return value.
        rc = app(standalone_mode=False)
    except CellError as err:
        err_console.print(f"[bold red]error[/] ({err.code}): {escape(str(err))}")
        sys.exit(2)
    except Exception as e:
        # Usage errors and aborts of the click that typer ships (vendored in newer typer,
        # so matched by what they do rather than by class).
        if hasattr(e, "show") and hasattr(e, "exit_code"):
            e.show()
            sys.exit(int(e.exit_code))
        if type(e).__name__ == "Abort":
            sys.exit(130)
        raise
    sys.exit(rc if isinstance(rc, int) else 0)
