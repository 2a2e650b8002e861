"""The UR controller's interface constants: ports and the RTDE mode and status values.

Shared by the driver (`drivers.ur`) and the controller emulator (`drivers.sim.ursim`), so
both read the same tables (RTDE guide; ur_rtde's SafetyMode / RobotMode enums).
"""

from __future__ import annotations

#: ur_rtde 1.6.5 connects RTDE, the dashboard and the script port at these fixed numbers.
UR_RTDE_PORT = 30004
UR_DASHBOARD_PORT = 29999
UR_SCRIPT_PORT = 30003

# RTDE safety and robot modes (RTDE guide; ur_rtde's SafetyMode / RobotMode enums).
SAFETY_MODES = {
    1: "NORMAL",
    2: "REDUCED",
    3: "PROTECTIVE_STOP",
    4: "RECOVERY",
    5: "SAFEGUARD_STOP",
    6: "SYSTEM_EMERGENCY_STOP",
    7: "ROBOT_EMERGENCY_STOP",
    8: "VIOLATION",
    9: "FAULT",
    10: "VALIDATE_JOINT_ID",
    11: "UNDEFINED_SAFETY_MODE",
    12: "AUTOMATIC_MODE_SAFEGUARD_STOP",
    13: "SYSTEM_THREE_POSITION_ENABLING_STOP",
}
ROBOT_MODES = {
    -1: "NO_CONTROLLER",
    0: "DISCONNECTED",
    1: "CONFIRM_SAFETY",
    2: "BOOTING",
    3: "POWER_OFF",
    4: "POWER_ON",
    5: "IDLE",
    6: "BACKDRIVE",
    7: "RUNNING",
    8: "UPDATING_FIRMWARE",
}
SAFETY_MODE_NORMAL = 1
SAFETY_MODE_REDUCED = 2
SAFETY_MODE_PROTECTIVE_STOP = 3
ROBOT_MODE_RUNNING = 7

# Runtime states and status bits as the controller reports them over RTDE.
RUNTIME_STOPPED = 1
RUNTIME_PLAYING = 2
ROBOT_STATUS_POWER_ON = 1 << 0
ROBOT_STATUS_PROGRAM_RUNNING = 1 << 1
SAFETY_STATUS_NORMAL = 1 << 0
SAFETY_STATUS_PROTECTIVE_STOPPED = 1 << 2
