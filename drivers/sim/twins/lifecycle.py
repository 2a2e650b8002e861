"""The link lifecycle every simulated device shares: connect, close and a cable to pull.

`SimLink` holds two flags: `connected` (between `connect()` and `close()`) and `lost` (the
cable was pulled: `inject_disconnect()`, cleared by the next `connect()`). A command checks
them with `_check_link()`, which raises `NotConnected` before `connect()` or after
`close()`, and `ConnectionLost` once the cable is out.

The twins also get the context manager (`with twin:` connects, and closes on the way out)
from `drivers.interfaces.Device`, so this mix-in does not repeat it; list it first in the
bases (`class SimArm(SimLink, ArmDriver)`) so its methods fill `Device`'s abstract ones.
The pty emulators (`drivers.sim.serial_devices.PtyDevice`) are no `Device`: they extend
`connect()`/`close()` with their firmware thread and add their own context manager.
"""

from __future__ import annotations

from typing import ClassVar

from drivers.errors import ConnectionLost, NotConnected


class SimLink:
    """connect/close, `is_connected` and the typed link checks of a simulated device."""

    #: How the device names itself in errors ("sim arm", "sim tool", ...).
    link_name: ClassVar[str] = "sim device"

    # Class-level defaults: a device is unconnected until `connect()`, with its cable in.
    _connected: bool = False
    _lost: bool = False

    def connect(self) -> None:
        self._connected = True
        self._lost = False

    def close(self) -> None:
        """Idempotent and never raises (a subclass that stops the device first extends it)."""
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected and not self._lost

    def inject_disconnect(self) -> None:
        """Pull the cable: every command after this raises `ConnectionLost`."""
        self._lost = True

    def _check_link(self) -> None:
        if not self._connected:
            raise NotConnected(f"{self.link_name}: not connected (call connect() first)")
        if self._lost:
            raise ConnectionLost(f"{self.link_name}: link lost")
