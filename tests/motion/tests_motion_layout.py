"""The tying-plan tests' layout: a vertical layer in front of the mounted UR10e
(`ur10e_mounted`), facing it. Cage frame in the base: x = -base y, y = base z (up),
z = -base x (toward the robot)."""

import numpy as np

R_CAGE = np.stack([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]], axis=1)
CAGE_X_M = 0.90
CAGE_Z_M = 0.95
