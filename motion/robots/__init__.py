"""Robot descriptions: generated UR e-series URDFs (and the same text shipped as files)."""

from __future__ import annotations

from pathlib import Path

from motion.errors import RobotModelError
from motion.robots.ur import UR_SPECS, URSpec, ur_spec, ur_urdf

ROBOTS_DIR = Path(__file__).resolve().parent
SHIPPED = ("ur5e", "ur10e")


def urdf_path(name: str) -> Path:
    """Path of a shipped URDF (default tcp 0.25 m on the flange, camera on the flange)."""
    p = ROBOTS_DIR / f"{name.lower()}.urdf"
    if not p.is_file():
        raise RobotModelError(f"no shipped URDF for {name!r}; shipped: {list(SHIPPED)}")
    return p


def write_shipped(directory: Path = ROBOTS_DIR) -> list[Path]:
    """Regenerate the shipped .urdf files from the DH parameters."""
    out = []
    for name in SHIPPED:
        p = directory / f"{name}.urdf"
        p.write_text(ur_urdf(name))
        out.append(p)
    return out


__all__ = [
    "ROBOTS_DIR",
    "SHIPPED",
    "UR_SPECS",
    "URSpec",
    "ur_spec",
    "ur_urdf",
    "urdf_path",
    "write_shipped",
]
