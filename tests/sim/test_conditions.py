"""The robustness conditions' frames by name and seed (`drivers.sim.conditions`)."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.sim.conditions import (
    condition_frame,
    condition_rng,
    draw_condition,
    render_condition,
)


def test_a_condition_frame_is_the_frame_its_set_renders() -> None:
    """`condition_frame` gives frame k of the seed's 2-frame draw, as rendering the whole
    set does (the frames before it draw from the same generator)."""
    rng = condition_rng("roll_any", 3)
    cs = draw_condition("roll_any", 2, rng)
    rendered = list(render_condition(cs, rng))
    for k in (0, 1):
        got_cs, _, sim = condition_frame("roll_any", 3, k)
        assert got_cs.camera == cs.camera
        np.testing.assert_array_equal(sim.rgbd.depth_m, rendered[k][1].rgbd.depth_m)
    assert not np.array_equal(rendered[0][1].rgbd.depth_m, rendered[1][1].rgbd.depth_m)


def test_bad_condition_frames_are_named() -> None:
    with pytest.raises(IndexError, match="frame index 2 outside the 2 frames"):
        condition_frame("roll_any", 3, 2)
    with pytest.raises(KeyError, match="unknown condition 'no_such'"):
        condition_frame("no_such", 3, 0)
