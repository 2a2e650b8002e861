from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

# The suite runs with --import-mode=importlib, which does not put test folders on sys.path;
# the shared layout lives in a module with a name no other folder uses.
sys.path.insert(0, str(Path(__file__).resolve().parent))
from tests_motion_layout import CAGE_X_M

from motion.ik import IKSolver
from motion.model import RobotModel
from rebar_common.se3 import make_T, translation

# A ready pose of the UR10e facing +x of the base (elbow up, tool level).
Q_READY = np.array([np.pi, -2.0, -1.9, -2.4, -np.pi / 2, 0.0])


@pytest.fixture(scope="session")
def ur10e() -> RobotModel:
    return RobotModel.ur("ur10e")


@pytest.fixture(scope="session")
def ur10e_mounted() -> RobotModel:
    return RobotModel.ur("ur10e", base_T_arm=translation(-0.15, 0.0, 0.75))


@pytest.fixture(scope="session")
def ik10(ur10e: RobotModel) -> IKSolver:
    return IKSolver(ur10e)


@pytest.fixture
def q_ready() -> np.ndarray:
    return Q_READY.copy()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def _ur5_urdf() -> Path:
    import pinocchio

    root = Path(pinocchio.__file__).resolve()
    for parent in root.parents:
        cand = parent / "share" / "example-robot-data" / "robots" / "ur_description" / "urdf"
        if (cand / "ur5_robot.urdf").is_file():
            return cand / "ur5_robot.urdf"
    pytest.skip("example-robot-data's ur5_robot.urdf not found")


@pytest.fixture(scope="session")
def ur5_urdf_path() -> Path:
    return _ur5_urdf()


@pytest.fixture(scope="module")
def setup(ur10e_mounted: RobotModel) -> tuple[RobotModel, IKSolver, np.ndarray]:
    """The mounted UR10e, its IK, and a home pose 0.35 m in front of the layer (tool +x)."""
    robot = ur10e_mounted
    ik = IKSolver(robot)
    R_tool = np.stack([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]], axis=1)
    q_home = ik.solve_or_raise(make_T(R_tool, (CAGE_X_M - 0.35, 0.0, 0.95)), Q_READY).q_rad
    return robot, ik, q_home
