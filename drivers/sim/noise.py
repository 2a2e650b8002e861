"""Depth noise of a consumer RGB-D camera, tuned to what it does on thin reflective bars.

Every effect is a named, documented parameter of `DepthNoise`; `apply_depth_noise` applies
them in this order to the ideal z-depth (see docs/simulator.md for the model and figures):

1. Axial noise: z += N(0, sigma(z)), sigma(z) = sigma0_m + k_per_m * z^2 (stereo depth error
   grows with z^2), times `metal_sigma_scale` on steel and `matte_sigma_scale` on matte
   surfaces (walls, boards and ground are textured and dense for stereo).
2. Thin-structure dropouts on steel: P = thin_max_p * sigmoid((thin_width_px - w) /
   thin_softness_px), w the projected bar diameter in pixels (fx * d / z); stereo matching
   fails on structures narrower than its correlation window.
   Steel also loses `metal_dropout_p` of its pixels anywhere (specular glints and rust
   speckle break stereo matching even on wide bars).
3. Grazing-angle dropouts: P = graze_max_p * clip((graze_cos0 - cos i) / graze_cos0, 0, 1)^2,
   i the angle between the surface normal and the ray, so bar silhouettes erode.
   Dropout decisions 2-3 use spatially correlated uniform noise (blur `dropout_corr_px`),
   because real holes come in blobs, not salt.
4. Multipath near bar edges: steel pixels within `multipath_edge_px` of a jump to a farther
   surface are pushed back by U(0.3, 1) * multipath_bias_m.
5. Flying pixels: at depth jumps larger than `fly_jump_m`, with probability `fly_p`, the
   nearer pixel takes a depth mixed between the two sides.
6. Speckle: isolated dropouts with probability `speckle_p` everywhere.
7. Range: depth outside [min_range_m, max_range_m] is invalid (0).

Time-of-flight sensors (`TOF_NOISE`) add, when their parameters are non-zero (all off by
default, and then no random draw is taken, so the stereo model's output is unchanged):

1b. Amplitude-dependent noise: z += N(0, amp_sigma_m * sqrt(amp_ref / a)), a the active-IR
   amplitude of the pixel (albedo * cos i / z^2, `amplitude` argument); pixels with
   a < amp_min are invalid (too little returned light).
4b. Multipath at concave corners: every pixel is pushed back by
   concave_gain * clip(z - mean_w(z), 0, concave_max_m), mean_w the mean ideal depth over a
   `concave_window_px` Gaussian window of the hit pixels (z above its neighbourhood: an
   inside corner, where light reaches the pixel over a second bounce).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt


@dataclass(frozen=True)
class DepthNoise:
    sigma0_m: float = 0.0008
    k_per_m: float = 0.0012
    metal_sigma_scale: float = 1.6
    matte_sigma_scale: float = 0.6
    thin_width_px: float = 3.0
    thin_softness_px: float = 0.7
    thin_max_p: float = 0.9
    metal_dropout_p: float = 0.06
    graze_cos0: float = 0.3
    graze_max_p: float = 0.85
    dropout_corr_px: float = 1.2
    multipath_edge_px: int = 2
    multipath_bias_m: float = 0.003
    fly_jump_m: float = 0.03
    fly_p: float = 0.35
    speckle_p: float = 0.002
    min_range_m: float = 0.28
    max_range_m: float = 6.0

    def sigma_m(self, z_m: float) -> float:
        """Axial standard deviation on a neutral surface at depth `z_m`."""
        return self.sigma0_m + self.k_per_m * z_m * z_m

    # Time-of-flight effects: off here, fields of `ToFDepthNoise` (a subclass, so the
    # fields a dataset records for the stereo model stay what they were).
    amp_sigma_m = 0.0
    amp_ref = 0.5
    amp_min = 0.0
    concave_gain = 0.0
    concave_window_px = 3.0
    concave_max_m = 0.01

    @property
    def needs_amplitude(self) -> bool:
        return self.amp_sigma_m > 0 or self.amp_min > 0


@dataclass(frozen=True)
class ToFDepthNoise(DepthNoise):
    """`DepthNoise` with the time-of-flight effects (module docstring, 1b and 4b)."""

    amp_sigma_m: float = 0.0
    amp_ref: float = 0.5
    amp_min: float = 0.0
    concave_gain: float = 0.0
    concave_window_px: float = 3.0
    concave_max_m: float = 0.01


#: An ideal sensor: no noise at all (for geometry tests and GT renders).
NO_NOISE = DepthNoise(
    sigma0_m=0.0,
    k_per_m=0.0,
    thin_max_p=0.0,
    metal_dropout_p=0.0,
    graze_max_p=0.0,
    multipath_bias_m=0.0,
    fly_p=0.0,
    speckle_p=0.0,
    min_range_m=0.0,
    max_range_m=1e9,
)


#: A continuous-wave time-of-flight camera (Azure Kinect / Kinect v2 class) on steel bars:
#: low axial noise that grows as the returned amplitude falls, no stereo thin-structure
#: losses (only mixed pixels on the narrowest bars), frequent flying pixels at depth edges,
#: multipath at concave corners, a 0.5 m minimum range. Lens distortion is left out (the
#: frames are as if undistorted).
TOF_NOISE = ToFDepthNoise(
    sigma0_m=0.0005,
    k_per_m=0.0,
    metal_sigma_scale=1.0,
    matte_sigma_scale=1.0,
    thin_width_px=1.2,
    thin_softness_px=0.4,
    thin_max_p=0.5,
    metal_dropout_p=0.02,
    graze_cos0=0.2,
    graze_max_p=0.7,
    multipath_bias_m=0.0,
    fly_jump_m=0.02,
    fly_p=0.7,
    speckle_p=0.001,
    min_range_m=0.5,
    max_range_m=4.5,
    amp_sigma_m=0.0015,
    amp_ref=0.5,
    amp_min=0.01,
    concave_gain=0.5,
    concave_window_px=4.0,
    concave_max_m=0.012,
)


def correlated_uniform(
    shape: tuple[int, int], corr_px: float, rng: np.random.Generator
) -> npt.NDArray[np.float32]:
    """Uniform(0, 1) noise with a spatial correlation length of about `corr_px` pixels."""
    g: npt.NDArray[np.float32] = rng.standard_normal(shape, dtype=np.float32)
    if corr_px > 0:
        g = np.asarray(cv2.GaussianBlur(g, (0, 0), corr_px), dtype=np.float32)
        g *= np.float32(1.0 / max(float(g.std()), 1e-6))
    # Normal CDF via erf; cv2 has no erf, math.erf is scalar: use a tanh approximation
    # (max error < 1e-3), plenty for sampling decisions.
    u = 0.5 * (1.0 + np.tanh(np.float32(0.7978845608) * (g + np.float32(0.044715) * g * g * g)))
    return np.asarray(u, dtype=np.float32)


def apply_depth_noise(
    depth_true_m: npt.NDArray[np.floating[Any]],
    metal: npt.NDArray[np.bool_],
    width_px: npt.NDArray[np.floating[Any]],
    cos_incidence: npt.NDArray[np.floating[Any]],
    noise: DepthNoise,
    rng: np.random.Generator,
    amplitude: npt.NDArray[np.floating[Any]] | None = None,
) -> npt.NDArray[np.float32]:
    """Noisy depth (0 = invalid) from the ideal z-depth (0 = no hit).

    metal: steel pixels; width_px: projected diameter of the bar under each steel pixel;
    cos_incidence: |cos| of the angle between surface normal and viewing ray; amplitude:
    active-IR amplitude per pixel, needed by the time-of-flight effects.
    """
    if noise.needs_amplitude and amplitude is None:
        raise ValueError("this DepthNoise has amplitude effects: pass `amplitude`")
    z = depth_true_m.astype(np.float32, copy=True)
    hit = z > 0
    shape = (z.shape[0], z.shape[1])
    n_px = shape[0] * shape[1]
    zf = z.reshape(-1)  # views: in-place edits write through to z
    hit_f = hit.reshape(-1)
    metal_f = metal.reshape(-1)
    # Work only on the pixels an effect can touch: random draws on the whole image
    # dominate the cost otherwise.
    hit_idx = np.flatnonzero(hit_f)
    zh = zf[hit_idx]
    if noise.sigma0_m > 0 or noise.k_per_m > 0:
        scale = np.where(
            metal_f[hit_idx],
            np.float32(noise.metal_sigma_scale),
            np.float32(noise.matte_sigma_scale),
        )
        sigma = (np.float32(noise.sigma0_m) + np.float32(noise.k_per_m) * zh * zh) * scale
        zf[hit_idx] = zh + sigma * rng.standard_normal(len(hit_idx), dtype=np.float32)

    dropped = np.zeros(n_px, dtype=bool)
    if noise.needs_amplitude and amplitude is not None:
        a = np.maximum(amplitude.reshape(-1)[hit_idx].astype(np.float32), np.float32(1e-6))
        if noise.amp_sigma_m > 0:
            s_amp = np.float32(noise.amp_sigma_m) * np.sqrt(np.float32(noise.amp_ref) / a)
            s_amp = np.minimum(s_amp, np.float32(0.05))
            zf[hit_idx] += s_amp * rng.standard_normal(len(hit_idx), dtype=np.float32)
        dropped[hit_idx[a < np.float32(noise.amp_min)]] = True
    if noise.thin_max_p > 0 or noise.metal_dropout_p > 0 or noise.graze_max_p > 0:
        p_drop = np.zeros(len(hit_idx), dtype=np.float32)
        if noise.thin_max_p > 0 or noise.metal_dropout_p > 0:
            w = width_px.reshape(-1)[hit_idx]
            expo = np.minimum(
                (w - np.float32(noise.thin_width_px)) / np.float32(noise.thin_softness_px),
                np.float32(60.0),
            )
            steel = np.float32(noise.thin_max_p) / (1.0 + np.exp(expo))
            steel = 1.0 - (1.0 - steel) * np.float32(1.0 - noise.metal_dropout_p)
            p_drop = np.where(metal_f[hit_idx], steel, p_drop)
        if noise.graze_max_p > 0:
            c = cos_incidence.reshape(-1)[hit_idx]
            g = np.clip((np.float32(noise.graze_cos0) - c) / np.float32(noise.graze_cos0), 0.0, 1.0)
            # float32 throughout (NEP 50); newer numpy stubs read the Python floats as float64.
            p_drop = np.asarray(
                1.0 - (1.0 - p_drop) * (1.0 - np.float32(noise.graze_max_p) * g * g),
                dtype=np.float32,
            )
        at_risk = p_drop > 1e-4
        idx = hit_idx[at_risk]
        u = correlated_uniform(shape, noise.dropout_corr_px, rng).reshape(-1)[idx]
        dropped[idx] = u < p_drop[at_risk]

    # Depth jumps to the neighbours (4-connected), on the ideal depth so noise does not
    # create edges; no-hit pixels count as far away.
    far = np.where(hit, depth_true_m, np.float32(1e3))
    pad = np.pad(far, 1, mode="edge")
    neigh_max = np.maximum(
        np.maximum(pad[:-2, 1:-1], pad[2:, 1:-1]), np.maximum(pad[1:-1, :-2], pad[1:-1, 2:])
    )
    jump_edge = ((neigh_max - far) > noise.fly_jump_m) & hit

    if noise.multipath_bias_m > 0 and noise.multipath_edge_px > 0:
        k = 2 * noise.multipath_edge_px + 1
        near_edge = (
            cv2.dilate(jump_edge.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
            & metal
            & hit
        )
        idx = np.flatnonzero(near_edge)
        zf[idx] += rng.uniform(0.3, 1.0, size=len(idx)).astype(np.float32) * np.float32(
            noise.multipath_bias_m
        )

    if noise.concave_gain > 0:
        zt = np.where(hit, depth_true_m, np.float32(0.0)).astype(np.float32)
        w = hit.astype(np.float32)
        sig = noise.concave_window_px
        mean = cv2.GaussianBlur(zt, (0, 0), sig) / np.maximum(
            cv2.GaussianBlur(w, (0, 0), sig), np.float32(1e-6)
        )
        excess = np.clip(zt - mean, 0.0, noise.concave_max_m) * hit
        # Not across depth jumps: there the excess is an occlusion edge, not a corner.
        excess[jump_edge | (np.abs(zt - mean) > noise.fly_jump_m)] = 0.0
        zf += np.float32(noise.concave_gain) * excess.reshape(-1).astype(np.float32)

    if noise.fly_p > 0:
        idx = np.flatnonzero(jump_edge)
        idx = idx[rng.random(len(idx)) < noise.fly_p]
        far_side = np.minimum(neigh_max.reshape(-1)[idx], np.float32(noise.max_range_m))
        zf[idx] += rng.random(len(idx), dtype=np.float32) * (far_side - zf[idx])

    if noise.speckle_p > 0:
        dropped[rng.integers(0, n_px, size=rng.binomial(n_px, noise.speckle_p))] = True
    zf[dropped | ~hit_f] = 0.0
    zf[(zf < noise.min_range_m) | (zf > noise.max_range_m)] = 0.0
    return z
