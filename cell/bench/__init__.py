"""`rebar-cell bench ...`: seeded benchmarks of the real pipeline, JSON out.

Each module here exposes `register(app: typer.Typer) -> None` adding its sub-command;
`cell.cli` (`cell/cli/__init__.py`) lists the modules in `BENCH_MODULES`.
"""
