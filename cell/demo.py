"""Placeholder until the simulator lands (this session)."""

import typer


def register(app: typer.Typer) -> None:
    return None
