"""Leaf package shared by every rebar-cell package: the exception hierarchy.

It imports nothing from the project, so `perception` and `motion` can use it and still
import no other project package (DESIGN §2).
"""

from rebar_common.errors import CellError

__all__ = ["CellError"]
