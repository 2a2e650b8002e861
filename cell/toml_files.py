"""Reading the cell's TOML files (the cell config, site descriptions) and reporting what
is wrong in them: one error line per bad key (`key = value: what was expected`), as every
`ConfigError` from a file reads; `StrictModel` the base of their tables."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError

from rebar_common.errors import ConfigError


class StrictModel(BaseModel):
    """A table of a TOML file: unknown keys refused, values immutable once read."""

    model_config = ConfigDict(extra="forbid", frozen=True)


def read_toml(path: str | Path, what: str) -> dict[str, Any]:
    """The table of the TOML file `path` (`what`: "config file", "site file"); a missing
    file, one not UTF-8 or not TOML is a ConfigError naming it."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{what} {str(p)!r} does not exist")
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError as err:
        raise ConfigError(f"{what} {str(p)!r} is not UTF-8 text: {err}") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{what} {str(p)!r} is not valid TOML: {err}") from None


def format_validation_error(heading: str, err: ValidationError, keys_doc: str) -> str:
    """`heading` ("invalid config 'cell.toml'"), then one line per bad key; an unknown key
    points at `keys_doc`, where the valid ones are listed."""
    lines = [f"{heading}:"]
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"]) or "<root>"
        shown = repr(e.get("input"))
        if len(shown) > 80:
            shown = shown[:77] + "..."
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = f"unknown key (see {keys_doc} for the valid keys)"
        lines.append(f"  {key} = {shown}: {msg}")
    return "\n".join(lines)
