"""Live-robot checks of URArm; skipped unless run with `-m hardware` and REBAR_UR_HOST set.

The arm contract suite (test_arm_contract.py) also runs against the real controller via its
`ur_hardware` parameter. THE ARM MOVES (0.05-0.2 rad per joint from where it stands): clear
the cell, keep the e-stop at hand, and start from a pose with room around it.
"""

from __future__ import annotations

import numpy as np
import pytest
from tests_drivers_ur import hardware_arm

from motion.types import JointTrajectory

pytestmark = pytest.mark.hardware


def test_live_state_and_a_small_round_trip() -> None:
    with hardware_arm() as arm:
        assert arm.robot_mode() == "RUNNING" and arm.safety_mode() == "NORMAL"
        q0 = arm.joint_state().q_rad
        n, period_s = 251, 0.008
        s = 0.5 - 0.5 * np.cos(np.linspace(0.0, 2 * np.pi, n))  # out and back, at rest at both ends
        q = q0[None, :] + s[:, None] * 0.05
        qd = np.gradient(q, period_s, axis=0)
        res = arm.execute(JointTrajectory(q_rad=q, qd_rad_s=qd, period_s=period_s, label="live"))
        assert res.completed and res.n_sent == n
        assert np.abs(res.q_measured_rad - res.q_sent_rad).max() < 0.02
        np.testing.assert_allclose(arm.joint_state().q_rad, q0, atol=1e-3)
