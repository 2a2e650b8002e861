from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from motion.ik import IKSolver
from motion.model import RobotModel
from rebar_common.se3 import translation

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
