"""Surface materials of the simulated site: albedo, texture and specular response.

Steel bars are the hard case for an RGB-D camera (thin, specular, rusty or mill-scale grey);
walls, ground and boards are matte and well textured for stereo, so they get dense depth.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True)
class Material:
    name: str
    albedo_rgb: tuple[float, float, float]
    texture_amplitude: float  # relative albedo variation of the procedural texture
    texture_scale_m: float  # feature size of the texture
    specular: float  # Blinn-Phong specular strength
    shininess: float
    metal: bool  # thin reflective steel: noisier depth, multipath, dropouts


MATERIALS: dict[str, Material] = {
    "rusty_steel": Material("rusty_steel", (0.42, 0.24, 0.13), 0.35, 0.004, 0.18, 12.0, True),
    "grey_steel": Material("grey_steel", (0.40, 0.41, 0.43), 0.15, 0.006, 0.65, 45.0, True),
    "concrete": Material("concrete", (0.56, 0.55, 0.52), 0.25, 0.01, 0.03, 4.0, False),
    "ground": Material("ground", (0.40, 0.37, 0.33), 0.35, 0.02, 0.02, 4.0, False),
    "wood": Material("wood", (0.62, 0.45, 0.28), 0.25, 0.003, 0.05, 8.0, False),
    "white_board": Material("white_board", (0.90, 0.90, 0.88), 0.04, 0.02, 0.10, 20.0, False),
    "box": Material("box", (0.55, 0.45, 0.30), 0.15, 0.02, 0.05, 6.0, False),
    "plastic": Material("plastic", (0.20, 0.45, 0.75), 0.05, 0.02, 0.30, 30.0, False),
    # Occluders of the robustness conditions (appended: the ids above stay as they were).
    "steel_plate": Material("steel_plate", (0.45, 0.46, 0.47), 0.08, 0.01, 0.55, 35.0, True),
    "pvc": Material("pvc", (0.62, 0.62, 0.64), 0.03, 0.02, 0.35, 25.0, False),
    "tool_jaw": Material("tool_jaw", (0.12, 0.12, 0.13), 0.05, 0.005, 0.40, 30.0, False),
}

MATERIAL_IDS: dict[str, int] = {name: i for i, name in enumerate(MATERIALS)}


_TEXTURE_CACHE: dict[int, npt.NDArray[np.float32]] = {}
_TEXTURE_SIZE = 256
# Two fixed directions, not aligned with any scene axis, that map 3-D points to texture
# coordinates: every surface orientation but a measure-zero set gets a 2-D pattern.
_TEX_U = np.array([0.8017, 0.2673, 0.5345], dtype=np.float32)
_TEX_V = np.array([-0.3333, 0.9309, 0.1491], dtype=np.float32)


def _texture(seed: int) -> npt.NDArray[np.float32]:
    if seed not in _TEXTURE_CACHE:
        rng = np.random.default_rng(seed)
        _TEXTURE_CACHE[seed] = rng.uniform(-1.0, 1.0, (_TEXTURE_SIZE, _TEXTURE_SIZE)).astype(
            np.float32
        )
    return _TEXTURE_CACHE[seed]


_TEX_UV = np.stack([_TEX_U, _TEX_V], axis=1)  # (3, 2)


def surface_texture(
    points_m: npt.NDArray[np.floating[Any]], scale_m: npt.NDArray[np.floating[Any]], seed: int
) -> npt.NDArray[np.float32]:
    """Procedural texture in [-1, 1] that sticks to the surface: a fine and a coarse octave
    of a seeded random table indexed by the world position quantised at `scale_m`.

    Fixed to world positions, so stereo and the detector see the same pattern from every view.
    """
    table = _texture(seed)
    mask = _TEXTURE_SIZE - 1
    ab = (points_m @ _TEX_UV) / scale_m[:, None]
    fine_ij = np.floor(ab).astype(np.int32) & mask
    coarse_ij = np.floor(ab * np.float32(0.25)).astype(np.int32) & mask
    fine = table[fine_ij[:, 0], fine_ij[:, 1]]
    coarse = table[coarse_ij[:, 0], coarse_ij[:, 1]]
    return np.asarray(0.6 * fine + 0.4 * coarse, dtype=np.float32)
