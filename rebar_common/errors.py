"""The rebar-cell exception hierarchy, rooted in one `CellError`.

Every error that the project raises on purpose is a `CellError`, so the service can catch
one type at its edge, turn it into an error reply and keep running. Each class carries a
short machine-readable `code` used in API error payloads (`{"error": {"code", "message"}}`).
Subsystems subclass the family bases below in their own modules.
"""

from __future__ import annotations


class CellError(Exception):
    """Root of every error rebar-cell raises on purpose."""

    code: str = "cell_error"


class ConfigError(CellError, ValueError):
    """A configuration file or value is malformed; the message names the key and value."""

    code = "bad_config"


class InputError(CellError, ValueError):
    """An input (array, file, message) has the wrong shape, dtype, units or content."""

    code = "bad_input"


class FrameError(InputError):
    """An RGB-D frame or camera intrinsics are inconsistent or invalid."""

    code = "bad_frame"


class DatasetError(CellError):
    """A dataset on disk is missing files or holds malformed records."""

    code = "bad_dataset"


class PerceptionError(CellError):
    """Perception could not produce a result for a valid input."""

    code = "perception_failed"


class MotionError(CellError):
    """Robot model, IK, target or trajectory failure."""

    code = "motion_failed"


class DriverError(CellError):
    """A device driver failed: connection, timeout, fault or limit."""

    code = "driver_failed"


class JobError(CellError):
    """A job spec or job transition is invalid."""

    code = "bad_job"
