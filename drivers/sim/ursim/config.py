"""`URSimConfig`: the emulated controller's addresses, joint limits and identity."""

from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.ur.constants import UR_DASHBOARD_PORT, UR_RTDE_PORT, UR_SCRIPT_PORT

_UR10E_Q_MIN = (-2 * math.pi, -2 * math.pi, -math.pi, -2 * math.pi, -2 * math.pi, -2 * math.pi)
_UR10E_QD_MAX = (2 * math.pi / 3, 2 * math.pi / 3, math.pi, math.pi, math.pi, math.pi)


@dataclass(frozen=True)
class URSimConfig:
    host: str = "127.0.0.1"
    rtde_port: int = UR_RTDE_PORT
    dashboard_port: int = UR_DASHBOARD_PORT
    script_port: int = UR_SCRIPT_PORT
    #: Further ports that accept scripts like `script_port` (30001/30002 on a real controller).
    extra_script_ports: tuple[int, ...] = ()
    #: JSON-lines control port for tests; 0 picks a free port (reported on the ready line).
    control_port: int = 0
    #: Controller cycle; RTDE data packages go out at most this often.
    tick_s: float = 0.002
    q0_rad: tuple[float, ...] = (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)
    q_min_rad: tuple[float, ...] = _UR10E_Q_MIN
    q_max_rad: tuple[float, ...] = tuple(-v for v in _UR10E_Q_MIN)
    qd_max_rad_s: tuple[float, ...] = _UR10E_QD_MAX
    #: A real controller refuses to unlock a protective stop for 5 s after it happened.
    pstop_unlock_delay_s: float = 5.0
    controller_version: tuple[int, int, int, int] = (5, 11, 1, 108318)
    polyscope_version: str = "URSoftware 5.11.1.108318 (Mar 22 2021)"
    serial_number: str = "20205500001"
    robot_model: str = "UR10"
