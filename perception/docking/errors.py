"""Typed errors of docking perception: malformed input versus no plane in valid input."""

from __future__ import annotations

from rebar_common.errors import InputError, PerceptionError


class DockingInputError(InputError):
    """An input to docking perception (keypoints, extrinsic, detections) is malformed."""

    code = "bad_docking_input"


class SCRansacParamsError(DockingInputError):
    """An `SCRansacParams` field is out of range; `field` names it."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


class DockingError(PerceptionError):
    """Docking perception could not find a plane in valid input (too few usable keypoints,
    all collinear, every candidate pruned)."""

    code = "docking_failed"
