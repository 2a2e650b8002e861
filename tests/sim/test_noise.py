"""The depth noise model does what its parameters say."""

import numpy as np
import pytest

from drivers.sim.noise import NO_NOISE, DepthNoise, apply_depth_noise

SHAPE = (300, 400)


def _flat(z: float = 1.0, metal: bool = False, width_px: float = 100.0, cos: float = 1.0):
    return (
        np.full(SHAPE, z, np.float32),
        np.full(SHAPE, metal),
        np.full(SHAPE, width_px, np.float32),
        np.full(SHAPE, cos, np.float32),
    )


@pytest.mark.parametrize("z", [0.5, 1.0, 2.0])
@pytest.mark.parametrize("metal", [False, True])
def test_axial_sigma_follows_sigma0_plus_k_z2(z, metal, rng):
    noise = DepthNoise(thin_max_p=0.0, metal_dropout_p=0.0, graze_max_p=0.0, speckle_p=0.0)
    depth, m, w, c = _flat(z, metal)
    out = apply_depth_noise(depth, m, w, c, noise, rng)
    scale = noise.metal_sigma_scale if metal else noise.matte_sigma_scale
    expected = scale * noise.sigma_m(z)
    err = out[out > 0] - z
    assert abs(err.mean()) < 3 * expected / np.sqrt(err.size) + 1e-6
    assert err.std() == pytest.approx(expected, rel=0.03)


def test_thin_bars_drop_out_and_wide_bars_keep_depth(rng):
    noise = DepthNoise(graze_max_p=0.0, speckle_p=0.0, metal_dropout_p=0.0)
    rates = {}
    for w in (1.0, 3.0, 10.0):
        out = apply_depth_noise(*_flat(1.0, True, w), noise, rng)
        rates[w] = float((out == 0).mean())
    assert rates[1.0] > 0.8
    # At the threshold width, half of thin_max_p by the sigmoid.
    assert rates[3.0] == pytest.approx(noise.thin_max_p / 2, abs=0.05)
    assert rates[10.0] < 0.01
    # Matte surfaces never get the thin-structure dropouts.
    out = apply_depth_noise(*_flat(1.0, False, 1.0), noise, rng)
    assert (out == 0).mean() < 0.001


def test_metal_base_dropout_rate(rng):
    noise = DepthNoise(graze_max_p=0.0, speckle_p=0.0, thin_max_p=0.0, metal_dropout_p=0.1)
    out = apply_depth_noise(*_flat(1.0, True, 50.0), noise, rng)
    assert (out == 0).mean() == pytest.approx(0.1, abs=0.02)


def test_grazing_angles_drop_out(rng):
    noise = DepthNoise(thin_max_p=0.0, metal_dropout_p=0.0, speckle_p=0.0)
    head_on = apply_depth_noise(*_flat(1.0, False, 100.0, 1.0), noise, rng)
    grazing = apply_depth_noise(*_flat(1.0, False, 100.0, 0.02), noise, rng)
    assert (head_on == 0).mean() < 0.001
    g = (noise.graze_cos0 - 0.02) / noise.graze_cos0
    assert (grazing == 0).mean() == pytest.approx(noise.graze_max_p * g * g, abs=0.05)


def test_dropouts_are_spatially_clustered(rng):
    noise = DepthNoise(graze_max_p=0.0, speckle_p=0.0, metal_dropout_p=0.0)
    out = apply_depth_noise(*_flat(1.0, True, 3.0), noise, rng)
    holes = out == 0
    p = holes.mean()
    both = (holes[:, 1:] & holes[:, :-1]).mean()
    assert both > 1.2 * p * p  # neighbours are holes together more often than by chance


def test_speckle_rate(rng):
    noise = DepthNoise(thin_max_p=0.0, metal_dropout_p=0.0, graze_max_p=0.0, speckle_p=0.01)
    out = apply_depth_noise(*_flat(1.0), noise, rng)
    assert (out == 0).mean() == pytest.approx(0.01, rel=0.2)


def test_flying_pixels_and_multipath_at_edges(rng):
    depth = np.full(SHAPE, 2.0, np.float32)
    depth[:, :200] = 1.0  # a near surface on the left, far wall on the right
    metal = np.zeros(SHAPE, bool)
    metal[:, :200] = True
    noise = DepthNoise(
        sigma0_m=0.0,
        k_per_m=0.0,
        thin_max_p=0.0,
        metal_dropout_p=0.0,
        graze_max_p=0.0,
        speckle_p=0.0,
    )
    out = apply_depth_noise(
        depth, metal, np.full(SHAPE, 50.0, np.float32), np.ones(SHAPE, np.float32), noise, rng
    )
    edge_col = out[:, 199]
    flying = (edge_col > 1.01) & (edge_col < 2.0)
    assert flying.mean() == pytest.approx(noise.fly_p, abs=0.1)
    # Multipath pushes steel next to the edge back by up to multipath_bias_m, never forward.
    near = out[:, 197:199]
    assert (near >= 1.0).all() and (near <= 1.0 + noise.multipath_bias_m + 1e-6).all()
    assert (out[:, :150] == 1.0).all()  # away from edges nothing changes


def test_range_limits_and_no_noise_identity(rng):
    depth = np.array([[0.1, 1.0, 9.0, 0.0]], np.float32)
    out = apply_depth_noise(
        depth,
        np.zeros_like(depth, bool),
        np.ones_like(depth) * 99,
        np.ones_like(depth),
        DepthNoise(sigma0_m=0, k_per_m=0, speckle_p=0, fly_p=0),
        rng,
    )
    np.testing.assert_array_equal(out, [[0.0, 1.0, 0.0, 0.0]])
    d = rng.uniform(0.3, 3.0, SHAPE).astype(np.float32)
    np.testing.assert_array_equal(
        apply_depth_noise(
            d,
            np.ones(SHAPE, bool),
            np.ones(SHAPE, np.float32),
            np.ones(SHAPE, np.float32) * 0.01,
            NO_NOISE,
            rng,
        ),
        d,
    )


def _tof_only(**kw):
    from dataclasses import asdict

    from drivers.sim.noise import ToFDepthNoise

    return ToFDepthNoise(**{**asdict(NO_NOISE), **kw})


def test_tof_amplitude_noise_grows_as_amplitude_falls(rng):
    noise = _tof_only(amp_sigma_m=0.002, amp_ref=0.5)
    depth, m, w, c = _flat(1.0)
    for a, expected in ((0.5, 0.002), (0.125, 0.004)):
        out = apply_depth_noise(depth, m, w, c, noise, rng, np.full(SHAPE, a, np.float32))
        assert (out - 1.0).std() == pytest.approx(expected, rel=0.05)


def test_tof_low_amplitude_is_invalid(rng):
    noise = _tof_only(amp_min=0.01)
    depth, m, w, c = _flat(1.0)
    amp = np.full(SHAPE, 0.5, np.float32)
    amp[:, :100] = 0.001
    out = apply_depth_noise(depth, m, w, c, noise, rng, amp)
    assert not out[:, :100].any() and out[:, 100:].all()
    with pytest.raises(ValueError):
        apply_depth_noise(depth, m, w, c, noise, rng)


def test_tof_multipath_pushes_concave_corners_back(rng):
    # A V-shaped trough (an inside corner) along the image columns: deepest in the middle.
    noise = _tof_only(concave_gain=0.5, concave_window_px=4.0, concave_max_m=0.012)
    x = np.arange(SHAPE[1], dtype=np.float32)
    z = 1.0 + 0.0005 * (200.0 - np.abs(x - 200.0))
    depth = np.tile(z, (SHAPE[0], 1)).astype(np.float32)
    _, m, w, c = _flat(1.0)
    out = apply_depth_noise(depth, m, w, c, noise, rng, np.full(SHAPE, 0.5, np.float32))
    bias = out - depth
    assert bias[:, 200].mean() > 0.0005  # the corner line is pushed back
    assert np.abs(bias[:, 50]).max() < 1e-6  # the flat sides are not
