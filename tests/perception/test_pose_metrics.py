"""Pose metrics against a literal copy of the BOP toolkit's formulas on random poses."""

import math

import numpy as np
import pytest
from scipy import spatial
from scipy.spatial.transform import Rotation

from perception.metrics import add, adds, recall_at, rotation_error_deg, translation_error_m
from perception.models import cube_model, intersection_model
from rebar_common.errors import InputError

# --- bop_toolkit_lib/pose_error.py, literally (misc.transform_pts_Rt inlined) -------------


def _transform_pts_Rt(pts, R, t):
    assert pts.shape[1] == 3
    pts_t = R.dot(pts.T) + t.reshape((3, 1))
    return pts_t.T


def bop_add(R_est, t_est, R_gt, t_gt, pts):
    pts_est = _transform_pts_Rt(pts, R_est, t_est)
    pts_gt = _transform_pts_Rt(pts, R_gt, t_gt)
    e = np.linalg.norm(pts_est - pts_gt, axis=1).mean()
    return e


def bop_adi(R_est, t_est, R_gt, t_gt, pts):
    pts_est = _transform_pts_Rt(pts, R_est, t_est)
    pts_gt = _transform_pts_Rt(pts, R_gt, t_gt)
    nn_index = spatial.cKDTree(pts_est)
    nn_dists, _ = nn_index.query(pts_gt, k=1)
    e = nn_dists.mean()
    return e


def bop_re(R_est, R_gt):
    assert R_est.shape == R_gt.shape == (3, 3)
    error_cos = float(0.5 * (np.trace(R_est.dot(np.linalg.inv(R_gt))) - 1.0))
    error_cos = min(1.0, max(-1.0, error_cos))
    error = math.acos(error_cos)
    error = 180.0 * error / np.pi
    return error


def bop_te(t_est, t_gt):
    assert t_est.size == t_gt.size == 3
    error = np.linalg.norm(t_gt - t_est)
    return error


# -----------------------------------------------------------------------------------------


def _pose(rng: np.random.Generator, spread_m: float = 0.5) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-spread_m, spread_m, 3) + np.array([0.0, 0.0, 1.0])
    return T


@pytest.mark.parametrize("perturb", [None, 0.01, 0.2])
def test_metrics_match_bop_toolkit_on_random_poses(rng, perturb):
    pts = intersection_model(0.012, 0.010).sample_points(500, rng)
    for _ in range(25):
        gt = _pose(rng)
        if perturb is None:
            est = _pose(rng)
        else:  # near the truth, where ADD-S and the threshold matter
            est = gt.copy()
            est[:3, :3] = Rotation.from_rotvec(rng.normal(0, perturb, 3)).as_matrix() @ gt[:3, :3]
            est[:3, 3] += rng.normal(0, perturb * 0.05, 3)
        Re, te, Rg, tg = est[:3, :3], est[:3, 3], gt[:3, :3], gt[:3, 3]
        assert add(est, gt, pts) == pytest.approx(bop_add(Re, te, Rg, tg, pts), rel=1e-12)
        # Eq. 16 queries from the estimate to the truth; BOP's adi the other way round, so
        # the literal formula with the two poses swapped is eq. 16 exactly.
        assert adds(est, gt, pts) == pytest.approx(bop_adi(Rg, tg, Re, te, pts), rel=1e-12)
        assert rotation_error_deg(Re, Rg) == pytest.approx(bop_re(Re, Rg), abs=1e-9)
        assert translation_error_m(te, tg) == pytest.approx(bop_te(te, tg), rel=1e-12)
        assert translation_error_m(est, gt) == pytest.approx(bop_te(te, tg), rel=1e-12)
        # ADD-S never exceeds ADD (the nearest point is at most the corresponding one).
        assert adds(est, gt, pts) <= add(est, gt, pts) + 1e-12


def test_adds_ignores_symmetries_add_does_not(rng):
    model = cube_model()
    pts = model.sample_points(3000, rng)
    gt = _pose(rng)
    for S in model.symmetries[1:]:
        est = gt @ S
        assert adds(est, gt, pts) < 1.5e-3  # sampling density, not pose error
        assert add(est, gt, pts) > 0.1 * model.diameter_m
    assert add(gt, gt, pts) == 0.0
    assert rotation_error_deg(gt, gt) == pytest.approx(0.0, abs=1e-6)


def test_recall_at_threshold():
    d = 0.05
    errs = [0.0, 0.004, 0.005, 0.0051, 0.1]
    assert recall_at(errs, d) == pytest.approx(3 / 5)
    assert recall_at(errs, d, fraction=1.0) == pytest.approx(4 / 5)
    assert recall_at([], d) == 0.0
    with pytest.raises(InputError, match="diameter"):
        recall_at(errs, 0.0)


def test_bad_metric_inputs_raise_typed_errors(rng):
    pts = rng.normal(size=(10, 3))
    with pytest.raises(InputError, match="cam_T_est"):
        add(np.eye(3), np.eye(4), pts)
    with pytest.raises(InputError, match="model points"):
        adds(np.eye(4), np.eye(4), pts[:, :2])
    with pytest.raises(InputError, match="3-vectors"):
        translation_error_m(np.zeros(2), np.zeros(3))


def _bar_observation(step_px: int, observed_cols: tuple[int, ...]):  # type: ignore[no-untyped-def]
    """A vertical bar on a 12 x 12 scoring grid: observed at 0.50 m in `observed_cols`, the
    background 0.9 m behind elsewhere; the mask is the observed bar."""
    from perception.pose.core import Observation

    rows = cols = 12
    depth = np.full((rows, cols), 1.4)
    depth[:, list(observed_cols)] = 0.5
    mask = np.zeros((rows, cols), dtype=bool)
    mask[:, list(observed_cols)] = True
    return Observation(
        points=np.zeros((0, 3)),
        t0=np.zeros(3),
        ray=np.array([0.0, 0.0, 1.0]),
        pix_rays=np.zeros((rows * cols, 3), dtype=np.float32),
        pix_depth=depth.ravel(),
        pix_mask=mask.ravel(),
        grid_step_px=step_px,
        grid_shape=(rows, cols),
    )


def test_the_gate_forgives_a_rendered_bars_edge_pixels_beside_the_observed_bar() -> None:
    """Where the scoring cells are pixels, a bar rendered wider than it is seen (a ToF's
    mixed pixels at its edges: two pixels seen) scores as a fit: the rendered pixels beside
    those the observation meets are its edge, and the render's own silhouette is forgiven
    as before. A render beside no observed bar, and coarser cells (two pixels: a cell beside
    the bar is two pixels off it), still score as misfits."""
    from perception.pose.core import score_gate

    rendered = np.full((12, 12), np.inf)
    rendered[:, 3:9] = 0.5
    z_ren = rendered.ravel()[None]
    fine = score_gate(_bar_observation(1, (5, 6)), z_ren, 0.005, 1.0)[0]
    assert fine == pytest.approx(1.0)  # every observed pixel met, nothing held against it
    coarse = score_gate(_bar_observation(2, (5, 6)), z_ren, 0.005, 1.0)[0]
    assert coarse < 0.3
    off = np.full((12, 12), np.inf)
    off[:, 0:4] = 0.5  # the bar rendered beside the observed one: nothing met
    assert score_gate(_bar_observation(1, (8, 9)), off.ravel()[None], 0.005, 1.0)[0] < 0.0
