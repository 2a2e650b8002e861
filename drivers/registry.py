"""Config names (`"sim"`, `"serial"`, `"realsense"`, ...) to driver classes, per device role.

Entries are import paths resolved on first use, so naming a driver whose optional SDK is not
installed costs nothing until it is actually chosen. Other modules add their drivers with
`register(role, name, "pkg.module:ClassName", "pkg.module:ConfigClass")` (the UR arm driver
registers itself this way). Each driver class takes its typed config dataclass as its first
argument; `make_config` builds that dataclass from the `params` table of the cell config.
"""

from __future__ import annotations

import dataclasses
import importlib
import types
import typing
from dataclasses import dataclass
from typing import Any

from drivers.errors import DriverConfigError

ROLES = ("arm", "base", "tool", "camera")


@dataclass(frozen=True)
class DriverEntry:
    role: str
    name: str
    driver_path: str
    config_path: str

    def driver_class(self) -> type[Any]:
        return _resolve(self.driver_path)

    def config_class(self) -> type[Any]:
        return _resolve(self.config_path)


_REGISTRY: dict[tuple[str, str], DriverEntry] = {}


def _resolve(path: str) -> type[Any]:
    module_name, _, attr = path.partition(":")
    # ImportError (a missing SDK) is left to the driver module, which raises MissingExtraError
    # at construction; the driver modules themselves import without their SDK.
    module = importlib.import_module(module_name)
    obj = getattr(module, attr)
    if not isinstance(obj, type):
        raise DriverConfigError(f"registry entry {path!r} is not a class")
    return obj


def register(role: str, name: str, driver_path: str, config_path: str) -> None:
    """Add (or replace) the driver called `name` for `role`."""
    if role not in ROLES:
        raise DriverConfigError(f"driver role {role!r}: expected one of {ROLES}")
    _REGISTRY[(role, name)] = DriverEntry(role, name, driver_path, config_path)


def names(role: str) -> list[str]:
    """The driver names registered for `role`, sorted."""
    return sorted(n for (r, n) in _REGISTRY if r == role)


def lookup(role: str, name: str) -> DriverEntry:
    try:
        return _REGISTRY[(role, name)]
    except KeyError:
        if role not in ROLES:
            raise DriverConfigError(f"driver role {role!r}: expected one of {ROLES}") from None
        raise DriverConfigError(
            f"unknown {role} driver {name!r}: expected one of {names(role)}"
        ) from None


def make_config(config_class: type[Any], params: dict[str, Any]) -> Any:
    """Build a config dataclass from a plain mapping; unknown keys and bad types are errors.

    Lists become tuples (TOML has no tuples), nested dataclass fields take a mapping.
    """
    if not dataclasses.is_dataclass(config_class):
        raise DriverConfigError(f"{config_class.__name__} is not a config dataclass")
    fields = {f.name: f for f in dataclasses.fields(config_class)}
    unknown = sorted(set(params) - set(fields))
    if unknown:
        raise DriverConfigError(
            f"{config_class.__name__}: unknown key(s) {unknown}; expected some of {sorted(fields)}"
        )
    hints = typing.get_type_hints(config_class)
    values: dict[str, Any] = {}
    for key, raw in params.items():
        values[key] = _coerce(config_class.__name__, key, hints[key], raw)
    try:
        return config_class(**values)
    except (TypeError, ValueError) as err:
        raise DriverConfigError(f"{config_class.__name__}: {err}") from None


def _coerce(owner: str, key: str, hint: Any, raw: Any) -> Any:
    origin = typing.get_origin(hint)
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        if isinstance(raw, hint):
            return raw
        if not isinstance(raw, dict):
            raise DriverConfigError(f"{owner}.{key}={raw!r}: expected a table")
        return make_config(hint, raw)
    if origin is tuple and isinstance(raw, list):
        return _tuples(raw)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if raw is None and type(None) in args:
            return None
        # An optional value (`float | None`) is checked as the one type it may be.
        others = [a for a in args if a is not type(None)]
        return _coerce(owner, key, others[0], raw) if len(others) == 1 else raw
    if hint is float and isinstance(raw, int) and not isinstance(raw, bool):
        return float(raw)
    if isinstance(hint, type) and hint in (int, float, str, bool) and not isinstance(raw, hint):
        raise DriverConfigError(f"{owner}.{key}={raw!r}: expected {hint.__name__}")
    return raw


def _tuples(value: Any) -> Any:
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


def create(role: str, name: str, params: dict[str, Any] | None = None, **deps: Any) -> Any:
    """Instantiate the `name` driver for `role` with a config built from `params`.

    `deps` are passed through as keyword arguments (a sim driver's `world`, a camera's
    render function).
    """
    entry = lookup(role, name)
    config = make_config(entry.config_class(), params or {})
    return entry.driver_class()(config, **deps)


# Built-in drivers.
register("arm", "sim", "drivers.sim.twins.arm:SimArm", "drivers.sim.twins.arm:SimArmConfig")
register("arm", "ur_rtde", "drivers.ur:URArm", "drivers.ur:URArmConfig")
register("base", "sim", "drivers.sim.twins.base:SimBase", "drivers.sim.twins.base:SimBaseConfig")
register("tool", "sim", "drivers.sim.twins.tool:SimTool", "drivers.sim.twins.tool:SimToolConfig")
register(
    "camera",
    "sim",
    "drivers.sim.twins.camera:SimCamera",
    "drivers.sim.twins.camera:SimCameraConfig",
)
register("base", "serial", "drivers.chassis:SerialBase", "drivers.chassis:SerialBaseConfig")
register("tool", "serial", "drivers.tool:SerialTool", "drivers.tool:SerialToolConfig")
register(
    "camera", "realsense", "drivers.realsense:RealSenseCamera", "drivers.realsense:RealSenseConfig"
)
register("camera", "kinect", "drivers.kinect:KinectCamera", "drivers.kinect:KinectConfig")
register(
    "camera", "zenoh", "drivers.zenoh_camera:ZenohCamera", "drivers.zenoh_camera:ZenohCameraConfig"
)
