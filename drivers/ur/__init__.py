"""Universal Robots arm over ur_rtde (RTDEControlInterface + RTDEReceiveInterface).

Connecting safely. ur_rtde's constructors block without limit against a host that accepts
the TCP connection and then says nothing, and they hold the GIL while they connect, so a
worker *thread* with a join timeout would not help: the waiting thread could not run either.
Two layers bound it:

1. `precheck`: with plain Python sockets and one deadline, the dashboard server must send
   its welcome line and RTDE must answer a protocol-version request, before any ur_rtde
   object is built. A silent, slow or closed host fails here.
2. `URArm` keeps the ur_rtde objects (`URLink`) in a spawned worker process and bounds every
   call from outside: a worker that does not answer in time is killed (`DeviceTimeout`), one
   that dies raises `ConnectionLost`. This also covers what the pre-check cannot: a host
   that hangs after passing it, ur_rtde's own silent reconnects (which hold the GIL), and
   the library crashing the process (SIGSEGV, seen here in its background reconnect after a
   lost link). The servo loop runs inside the worker, so there is one IPC hop per
   trajectory, not per 2 ms sample.

The streaming loop and the care around blocking library calls: `drivers.ur.link`.

The dashboard (recovery from a protective stop) is spoken by a small Python line client with
socket timeouts rather than ur_rtde's DashboardClient, so that it stays bounded too.

Modules: `constants` (ports, RTDE mode tables; shared with the emulator `drivers.sim.ursim`),
`config` (`URArmConfig`), `precheck` (bounded pre-check), `dashboard` (`DashboardLink`),
`link` (`URLink`, the ur_rtde objects in-process), `worker` (the worker process), `arm`
(`URArm`, the driver the registry builds as `ur_rtde`).
"""

from __future__ import annotations

from drivers.ur.arm import URArm
from drivers.ur.config import URArmConfig
from drivers.ur.constants import (
    ROBOT_MODE_RUNNING,
    ROBOT_MODES,
    SAFETY_MODE_NORMAL,
    SAFETY_MODE_PROTECTIVE_STOP,
    SAFETY_MODE_REDUCED,
    SAFETY_MODES,
    UR_DASHBOARD_PORT,
    UR_RTDE_PORT,
)
from drivers.ur.dashboard import DashboardLink
from drivers.ur.link import RECEIVE_VARIABLES, URLink
from drivers.ur.precheck import precheck

__all__ = [
    "RECEIVE_VARIABLES",
    "ROBOT_MODES",
    "ROBOT_MODE_RUNNING",
    "SAFETY_MODES",
    "SAFETY_MODE_NORMAL",
    "SAFETY_MODE_PROTECTIVE_STOP",
    "SAFETY_MODE_REDUCED",
    "UR_DASHBOARD_PORT",
    "UR_RTDE_PORT",
    "DashboardLink",
    "URArm",
    "URArmConfig",
    "URLink",
    "precheck",
]
