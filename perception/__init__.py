"""Perception core: frames, tying-layer segmentation, detection, ordering, masks,
docking plane estimation and 6-DoF intersection poses. Pure numpy/open3d/opencv; imports
no other project package except the leaf `rebar_common`."""
