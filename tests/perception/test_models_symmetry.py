"""Object models: their symmetries really map the mesh onto itself; eq. 7 picks one pose."""

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from perception.models import (
    cone_model,
    cube_model,
    cylinder_model,
    intersection_model,
    pyramid_model,
)
from perception.symmetry import canonical_pose, orientation_score
from rebar_common.errors import InputError

MODELS = [
    intersection_model(0.010, 0.008),
    intersection_model(0.010, 0.010),
    cube_model(),
    pyramid_model(),
    cylinder_model(),
    cone_model(),
]


@pytest.mark.parametrize("model", MODELS, ids=lambda m: f"{m.name}-{len(m.symmetries)}")
def test_symmetries_map_surface_onto_itself(model, rng):
    pts = model.sample_points(4000, rng)
    tree = cKDTree(model.sample_points(40000, rng))
    spacing = np.median(tree.query(pts)[0])
    for S in model.symmetries:
        moved = pts @ S[:3, :3].T + S[:3, 3]
        d = tree.query(moved)[0]
        assert np.median(d) < 3 * spacing + 1e-4, f"{model.name}: a symmetry moves the surface"


def test_intersection_symmetry_count_depends_on_diameters():
    assert len(intersection_model(0.01, 0.008).symmetries) == 2
    assert len(intersection_model(0.012, 0.012).symmetries) == 4
    assert len(cube_model().symmetries) == 24


def test_intersection_geometry_front_bar_on_top():
    m = intersection_model(0.010, 0.008, x_front=True)
    # Front (x) bar axis at z = +(r_x + r_y)/2, so its top surface is at that plus r_x.
    h = (0.010 + 0.008) / 4
    assert m.vertices[:, 2].max() == pytest.approx(h + 0.005, abs=1e-9)
    assert m.vertices[:, 2].min() == pytest.approx(-h - 0.004, abs=1e-9)


def test_bad_model_inputs_raise_typed_errors():
    with pytest.raises(InputError, match="diameters"):
        intersection_model(0.0, 0.01)


def test_canonical_pose_maximises_eq7_and_is_stable(rng):
    model = intersection_model(0.01, 0.01)
    for _ in range(50):
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
        T[:3, 3] = np.array([0.0, 0.0, 1.0]) + rng.uniform(-0.2, 0.2, 3)
        canon, _ = canonical_pose(T, model.symmetries)
        scores = orientation_score(np.einsum("ij,kjl->kil", T[:3, :3], model.symmetries[:, :3, :3]))
        assert orientation_score(canon[:3, :3]) == pytest.approx(scores.max())
        # Any equivalent input gives the same canonical output: no flips.
        for S in model.symmetries:
            again, _ = canonical_pose(T @ S, model.symmetries)
            np.testing.assert_allclose(again, canon, atol=1e-9)


def test_canonical_pose_front_view_faces_camera():
    model = intersection_model(0.01, 0.01)
    T = np.eye(4)
    T[:3, :3] = np.diag([-1.0, 1.0, -1.0])  # x left, y down, z away: an "upside-down" guess
    T[2, 3] = 0.8
    canon, _ = canonical_pose(T, model.symmetries)
    # Canonical: x right, y up (image -y), z toward the camera.
    np.testing.assert_allclose(canon[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-12)
