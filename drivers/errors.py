"""Typed errors raised by the device drivers.

Every class is a `rebar_common.errors.DriverError` (so the service catches one family at its
edge), and errors caused by a bad caller input are also `InputError`s. Errors raised while a
command was under way carry what was actually done before the failure (`executed`), so the
caller never has to guess how far a trajectory or a tie got.
"""

from __future__ import annotations

from typing import Any

from rebar_common.errors import ConfigError, DriverError, InputError


class DriverConfigError(DriverError, ConfigError):
    """A driver config is malformed, or names a driver that does not exist."""

    code = "bad_driver_config"


class MissingExtraError(DriverError):
    """The driver needs an optional dependency group that is not installed."""

    code = "missing_extra"

    def __init__(self, driver: str, module: str, extra: str) -> None:
        super().__init__(
            f"driver {driver!r} needs the Python module {module!r}, which is not installed: "
            f"install the extra with `pip install 'rebar-cell[{extra}]'`"
        )
        self.driver = driver
        self.module = module
        self.extra = extra


class NotConnected(DriverError):
    """A command was issued before `connect()` or after `close()`."""

    code = "not_connected"


class ConnectionLost(DriverError):
    """The link to the device broke (cable pulled, port gone, peer closed)."""

    code = "connection_lost"

    def __init__(self, message: str, executed: Any = None) -> None:
        super().__init__(message)
        self.executed = executed


class DeviceTimeout(DriverError):
    """The device did not answer within the timeout, after the bounded retries."""

    code = "device_timeout"

    def __init__(self, message: str, executed: Any = None) -> None:
        super().__init__(message)
        self.executed = executed


class DeviceFault(DriverError):
    """The device reports a fault (its own fault flags or codes are in the message)."""

    code = "device_fault"

    def __init__(self, message: str, executed: Any = None) -> None:
        super().__init__(message)
        self.executed = executed


class ProtectiveStop(DeviceFault):
    """The arm entered a protective stop; motion stopped and must be cleared first."""

    code = "protective_stop"


class ProtocolError(DriverError, InputError):
    """Bytes on a link do not form a valid frame or message (see `drivers.protocol`)."""

    code = "protocol_error"


class LimitExceeded(DriverError, InputError):
    """A command lies outside the configured safety limits (or is not finite)."""

    code = "limit_exceeded"


class CameraError(DriverError):
    """Base of the camera errors."""

    code = "camera_failed"


class StaleFrame(CameraError):
    """The newest frame is older than the caller's `max_age_s`."""

    code = "stale_frame"

    def __init__(self, message: str, age_s: float) -> None:
        super().__init__(message)
        self.age_s = age_s


class NoFrame(CameraError):
    """No frame arrived within the timeout."""

    code = "no_frame"
