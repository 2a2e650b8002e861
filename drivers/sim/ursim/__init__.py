"""Emulator of a Universal Robots e-Series controller, good enough for the real ur_rtde library.

Run it as its own process (`rebar-cell sim ursim` or `python -m drivers.sim.ursim`): ur_rtde
holds the GIL while its constructors connect, so an emulator thread in the same interpreter
as the client deadlocks.

It serves, on one host address:

- RTDE (default 30004): protocol v2 negotiation ('V'), controller version ('v'), output and
  input recipe setup ('O', 'I') with the real controller's variable types, start/pause
  ('S', 'P'), text messages ('M') and data packages ('U') at the recipe frequency (500 Hz max).
- the dashboard server (29999): the line protocol for the commands ur_rtde and `URArm` send.
- the script port (30003, plus any `extra_script_ports`): accepts the uploaded URScript; a
  program whose text defines `rtde_control` starts the register interpreter below.
- a control port (JSON lines, for tests): fault injection and state queries.

The register interpreter stands in for ur_rtde's `rtde_control` URScript: commands arrive in
`input_int_register_0` with arguments in `input_double_register_*`, and the script answers
on `output_int_register_0` (1 ready, 0 executing, 2 done; the client clears with command 0).
The joints follow the commands with simple kinematic models (see `JointSim`).

Modules: `rtde` (the RTDE wire format), `script` (the control script's register protocol),
`config` (`URSimConfig`), `joint_model` (`JointSim`), `controller` (`URControllerEmulator`:
servers, interpreter, faults, the tick), `process` (`serve`, `main`, `URSimProcess`,
`URSimControl`). The robot and safety mode values come from `drivers.ur.constants`, the
tables the driver reads them with.
"""

from __future__ import annotations

from drivers.sim.ursim.config import URSimConfig
from drivers.sim.ursim.controller import URControllerEmulator
from drivers.sim.ursim.joint_model import JointSim
from drivers.sim.ursim.process import URSimControl, URSimProcess, main, print_ready, serve
from drivers.sim.ursim.rtde import VARIABLE_TYPES, rtde_frame, variable_type

__all__ = [
    "VARIABLE_TYPES",
    "JointSim",
    "URControllerEmulator",
    "URSimConfig",
    "URSimControl",
    "URSimProcess",
    "main",
    "print_ready",
    "rtde_frame",
    "serve",
    "variable_type",
]
