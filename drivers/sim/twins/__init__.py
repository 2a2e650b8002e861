"""Simulated twins of the arm, mobile base, tying tool and RGB-D camera.

All of them live in one `SimWorld` and run on its clock, so with `time_scale=0` a whole
job runs as fast as the CPU allows and stays deterministic for a given seed. They honour
the same contracts as the real drivers (limits, timeouts, typed errors), and each has
`inject_*` hooks for fault tests.

One module per twin (`arm`, `base`, `tool`, `camera`), the base's unicycle kinematics in
`base_model` (the base controller's pty emulator uses it too) and the connect/close
lifecycle they share in `lifecycle`. The names below are re-exported so that
`from drivers.sim.twins import SimArm` keeps working.
"""

from drivers.sim.twins.arm import SimArm, SimArmConfig
from drivers.sim.twins.base import SimBase, SimBaseConfig
from drivers.sim.twins.base_model import UnicycleModel, UnicycleNoise
from drivers.sim.twins.camera import RenderFn, SimCamera, SimCameraConfig, wall_render_fn
from drivers.sim.twins.lifecycle import SimLink
from drivers.sim.twins.tool import SimTool, SimToolConfig

__all__ = [
    "RenderFn",
    "SimArm",
    "SimArmConfig",
    "SimBase",
    "SimBaseConfig",
    "SimCamera",
    "SimCameraConfig",
    "SimLink",
    "SimTool",
    "SimToolConfig",
    "UnicycleModel",
    "UnicycleNoise",
    "wall_render_fn",
]
