"""The metric / value / target / ok table the benches print."""

from __future__ import annotations

from collections.abc import Iterable

from rich.console import Console
from rich.table import Table

#: One row: metric name, value as printed, target as printed ("" for none), target met.
Row = tuple[str, str, str, bool]


def print_checks(title: str, rows: Iterable[Row], console: Console | None = None) -> None:
    table = Table(title=title)
    for col in ("metric", "value", "target", "ok"):
        table.add_column(col)
    for name, value, target, ok in rows:
        table.add_row(name, value, target, "[green]yes[/]" if ok else "[red]no[/]")
    (console or Console()).print(table)
