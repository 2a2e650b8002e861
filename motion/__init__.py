"""Motion: robot models, IK, tool targets, Ruckig trajectories and tying plans.

Imports no other project package except the leaf `rebar_common` (DESIGN §2)."""
