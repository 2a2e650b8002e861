"""The register protocol of ur_rtde's `rtde_control` URScript, as the emulator speaks it."""

from __future__ import annotations

# Script states on output_int_register_0 (ur_rtde's UR_CONTROLLER_* constants).
SCRIPT_EXECUTING = 0
SCRIPT_READY = 1
SCRIPT_DONE = 2

# Command ids of ur_rtde's control script that the interpreter implements.
CMD_NONE = 0
CMD_MOVEJ = 1
CMD_SPEEDJ = 9
CMD_SERVOJ = 11
CMD_SPEED_STOP = 15
CMD_SERVO_STOP = 16
CMD_SET_PAYLOAD = 17
CMD_GET_STEPTIME = 26
CMD_SET_TCP = 29
CMD_PROTECTIVE_STOP = 31
CMD_STOPL = 33
CMD_STOPJ = 34
CMD_SET_WATCHDOG = 35
CMD_IS_STEADY = 47
CMD_STOP_SCRIPT = 255
#: Commands the script handles without the done/clear handshake (ur_rtde streams them).
REALTIME_CMDS = frozenset({6, 9, 10, 11, 24, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71})
#: Commands that are acknowledged as done without any effect on the joints.
NOOP_CMDS = frozenset({CMD_SET_PAYLOAD, CMD_SET_TCP, CMD_SET_WATCHDOG})
