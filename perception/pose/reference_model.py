"""A model-free object model fused from posed reference views (paper 003 §3.2), its files,
and the closest-point index the reference estimator refines against.

A new kind of object (a ribbed bar crossing, unequal diameters, tie wire already on, a
coupler) is taught from K views with known `cam_T_obj` (a calibration board, or confident
estimates of the CAD-based estimator) instead of a CAD model: `ReferenceModel.from_views`
fuses them (`perception.pose.fusion`), removes isolated voxels by neighbour distance and
records the views. When views come with the plane the object rests on (a board, the tying
layer), the mean of their normals in the object frame is the model's
`support_normal_obj` (not in paper 003; the reference estimator's support prior).

It is stored scale-normalised as the paper does (O_N in [-1, 1]: centre of the
axis-aligned box and half its largest side), with centre and scale in the card to undo
it. On disk: a binary PLY (x, y, z normalised, normals, colour) and a JSON card beside it
(views used with their poses, point counts and planes, extent, diameter, normalisation,
support normal, symmetries when given at teach time). A corrupt or inconsistent PLY or
card raises `ReferenceModelError`, naming the file.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from perception.planes import Plane
from perception.pose.core import (
    F64,
    ReferenceInputError,
    ReferenceModelError,
    even_subset,
    voxel_lookup,
)
from perception.pose.fusion import FusionConfig, ReferenceView, carve, view_cloud, voxel_average
from rebar_common.se3 import check_pose

CARD_FORMAT = "rebar-cell reference model"
CARD_VERSION = 1


def _diameter(p: F64) -> float:
    pts = p if len(p) <= 2000 else p[np.linspace(0, len(p) - 1, 2000).astype(np.int64)]
    best = 0.0
    for s in range(0, len(pts), 512):
        d = np.linalg.norm(pts[s : s + 512, None, :] - pts[None, :, :], axis=2)
        best = max(best, float(d.max()))
    return best


def _symmetries(syms: Any, what: str) -> F64 | None:
    if syms is None:
        return None
    s = np.asarray(syms, dtype=np.float64)
    if s.size == 0:
        return None
    if s.ndim != 3 or s.shape[1:] != (4, 4) or not np.isfinite(s).all():
        raise ReferenceInputError(f"{what}: expected (k, 4, 4) finite transforms")
    if not np.allclose(s[0], np.eye(4)):
        raise ReferenceInputError(f"{what}: the symmetry list must start with the identity")
    return s


@dataclass
class ReferenceModel:
    """A model-free object model fused from posed reference views (object frame, metres).

    points_m, normals (n, 3) float64, colors (n, 3) uint8; views: per reference view its
    `source`, `cam_T_obj` and how many points it gave; symmetries (k, 4, 4) object-frame
    transforms with the identity first, or None when not given at teach time.
    """

    name: str
    points_m: F64
    normals: F64
    colors: npt.NDArray[np.uint8]
    views: list[dict[str, Any]]
    voxel_m: float
    symmetries: F64 | None = None
    symmetries_continuous: tuple[dict[str, list[float]], ...] = ()
    support_normal_obj: F64 | None = None
    diameter_m: float = field(init=False)

    def __post_init__(self) -> None:
        p = np.asarray(self.points_m, dtype=np.float64)
        n = np.asarray(self.normals, dtype=np.float64)
        c = np.asarray(self.colors)
        if p.ndim != 2 or p.shape[1] != 3 or len(p) < 10 or not np.isfinite(p).all():
            raise ReferenceInputError(
                f"reference model {self.name!r}: points have shape {p.shape}, expected "
                "(n >= 10, 3) finite"
            )
        if n.shape != p.shape or c.shape != p.shape:
            raise ReferenceInputError(
                f"reference model {self.name!r}: normals {n.shape} and colours {c.shape} "
                f"must match the points {p.shape}"
            )
        self.points_m, self.normals = p, n
        self.colors = c.astype(np.uint8)
        self.symmetries = _symmetries(self.symmetries, f"reference model {self.name!r} symmetries")
        if self.support_normal_obj is not None:
            sn = np.asarray(self.support_normal_obj, dtype=np.float64).reshape(-1)
            if sn.shape != (3,) or not np.isfinite(sn).all() or np.linalg.norm(sn) < 1e-9:
                raise ReferenceInputError(
                    f"reference model {self.name!r}: support normal {sn.tolist()} is not a "
                    "finite non-zero 3-vector"
                )
            self.support_normal_obj = sn / np.linalg.norm(sn)
        self.diameter_m = _diameter(p)

    # -- building ------------------------------------------------------------------------
    @classmethod
    def from_views(
        cls,
        views: Sequence[ReferenceView],
        config: FusionConfig | None = None,
        name: str = "object",
        symmetries: Any = None,
        symmetries_continuous: Sequence[dict[str, list[float]]] = (),
    ) -> ReferenceModel:
        """Fuse posed views into the object frame (eq. 5-6), carve, filter, downsample."""
        cfg = config if config is not None else FusionConfig()
        if isinstance(views, ReferenceView) or not isinstance(views, Sequence):
            raise ReferenceInputError("views: expected a sequence of ReferenceView")
        if len(views) == 0:
            raise ReferenceInputError("views: no reference views given (need at least 1)")
        clouds = [view_cloud(v, i, cfg) for i, v in enumerate(views)]
        pts = np.concatenate([c.obj_points for c in clouds])
        nrm = np.concatenate([c.obj_normals for c in clouds])
        col = np.concatenate([c.colors for c in clouds])
        owner = np.concatenate([np.full(len(c.obj_points), i) for i, c in enumerate(clouds)])
        keep = carve(pts, owner, views, cfg.carve_tol_m) if len(views) > 1 else None
        if keep is not None:
            pts, nrm, col, owner = pts[keep], nrm[keep], col[keep], owner[keep]
        # Voxel first (cheap neighbour search afterwards), then drop isolated voxels.
        p, n, c = voxel_average(pts, nrm, col, cfg.voxel_m, cfg.normal_bins)
        if len(p) > cfg.outlier_neighbours + 1:
            d, _ = cKDTree(p).query(p, k=cfg.outlier_neighbours + 1)
            mean_d = d[:, 1:].mean(axis=1)
            ok = mean_d <= mean_d.mean() + cfg.outlier_std_ratio * mean_d.std()
            p, n, c = p[ok], n[ok], c[ok]
        if len(p) < 10:
            raise ReferenceInputError(
                f"views: only {len(p)} points survive fusion; are the poses consistent?"
            )
        records: list[dict[str, Any]] = []
        support: list[F64] = []
        for i, (v, cl) in enumerate(zip(views, clouds, strict=True)):
            rec: dict[str, Any] = {
                "source": v.source or f"view {i}",
                "cam_T_obj": np.asarray(v.cam_T_obj, dtype=np.float64).tolist(),
                "n_points": int(len(cl.obj_points)),
                "n_kept": int((owner == i).sum()),
            }
            if v.plane is not None:
                if not isinstance(v.plane, Plane):
                    raise ReferenceInputError(
                        f"views[{i}].plane: expected a Plane, got {type(v.plane).__name__}"
                    )
                # The plane normal in the object frame: obj_R_cam n.
                n_obj = np.asarray(v.cam_T_obj)[:3, :3].T @ np.asarray(v.plane.n, dtype=float)
                support.append(n_obj)
                rec["plane"] = {"n": [float(x) for x in v.plane.n], "d": float(v.plane.d)}
            records.append(rec)
        support_n = None
        if support:
            mean_n = np.mean(support, axis=0)
            support_n = mean_n / max(float(np.linalg.norm(mean_n)), 1e-12)
        return cls(
            name=name,
            points_m=p,
            normals=n,
            colors=c,
            views=records,
            voxel_m=cfg.voxel_m,
            symmetries=symmetries,
            symmetries_continuous=tuple(dict(s) for s in symmetries_continuous),
            support_normal_obj=support_n,
        )

    # -- scale normalisation (paper 003 §3.2: O_N in [-1, 1]) ---------------------------
    @property
    def center_m(self) -> F64:
        """Centre of the axis-aligned box of the points (object frame, metres)."""
        return np.asarray(0.5 * (self.points_m.min(axis=0) + self.points_m.max(axis=0)))

    @property
    def scale_m(self) -> float:
        """Half the largest side of the box: points_m = center_m + scale_m * normalised."""
        return float(max(0.5 * self.extent_m.max(), 1e-9))

    @property
    def extent_m(self) -> F64:
        return np.asarray(self.points_m.max(axis=0) - self.points_m.min(axis=0))

    def normalise(self, points_m: npt.ArrayLike) -> F64:
        """Object-frame metres -> the normalised frame of O_N."""
        return (np.asarray(points_m, dtype=np.float64) - self.center_m) / self.scale_m

    def denormalise(self, points_n: npt.ArrayLike) -> F64:
        """The normalised frame of O_N -> object-frame metres."""
        return np.asarray(points_n, dtype=np.float64) * self.scale_m + self.center_m

    # -- files ---------------------------------------------------------------------------
    def card(self, ply_name: str = "model.ply") -> dict[str, Any]:
        c = self.center_m
        return {
            "format": CARD_FORMAT,
            "version": CARD_VERSION,
            "name": self.name,
            "ply": ply_name,
            "n_points": int(len(self.points_m)),
            "voxel_m": self.voxel_m,
            "normalisation": {
                "center_m": [float(x) for x in c],
                "scale_m": self.scale_m,
                "note": "PLY x, y, z are normalised: metres = center_m + scale_m * xyz",
            },
            "extent_m": [float(x) for x in self.extent_m],
            "diameter_m": self.diameter_m,
            "views": self.views,
            "symmetries": None if self.symmetries is None else self.symmetries.tolist(),
            "symmetries_continuous": [dict(s) for s in self.symmetries_continuous],
            "support_normal_obj": None
            if self.support_normal_obj is None
            else [float(x) for x in self.support_normal_obj],
        }

    def save(self, ply_path: str | Path) -> tuple[Path, Path]:
        """Write the PLY (normalised points, normals, colour) and its JSON card beside it
        (same name, `.json`); returns both paths."""
        ply = Path(ply_path)
        if ply.suffix.lower() != ".ply":
            raise ReferenceInputError(f"out {str(ply)!r}: expected a .ply path")
        ply.parent.mkdir(parents=True, exist_ok=True)
        rec = np.empty(len(self.points_m), dtype=_PLY_DTYPE)
        xyz = self.normalise(self.points_m).astype(np.float32)
        for i, k in enumerate("xyz"):
            rec[k] = xyz[:, i]
            rec["n" + k] = self.normals[:, i].astype(np.float32)
        for i, k in enumerate(("red", "green", "blue")):
            rec[k] = self.colors[:, i]
        header = "\n".join(
            [
                "ply",
                "format binary_little_endian 1.0",
                f"comment {CARD_FORMAT} {self.name}; normalised, see the JSON card",
                f"element vertex {len(rec)}",
                *[f"property float {k}" for k in ("x", "y", "z", "nx", "ny", "nz")],
                *[f"property uchar {k}" for k in ("red", "green", "blue")],
                "end_header",
            ]
        )
        ply.write_bytes(header.encode("ascii") + b"\n" + rec.tobytes())
        card_path = ply.with_suffix(".json")
        card_path.write_text(json.dumps(self.card(ply.name), indent=1) + "\n", encoding="utf-8")
        return ply, card_path

    @classmethod
    def load(cls, ply_path: str | Path) -> ReferenceModel:
        """Read a model written by `save` (the PLY and the card beside it)."""
        ply = Path(ply_path)
        card_path = ply.with_suffix(".json")
        for p in (ply, card_path):
            if not p.is_file():
                raise ReferenceModelError(f"missing reference model file {str(p)!r}")
        try:
            card = json.loads(card_path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ReferenceModelError(f"card {str(card_path)!r} is not valid JSON: {err}") from None
        if not isinstance(card, dict) or card.get("format") != CARD_FORMAT:
            raise ReferenceModelError(f"card {str(card_path)!r} is not a {CARD_FORMAT!r} card")
        try:
            norm = card["normalisation"]
            center = np.asarray(norm["center_m"], dtype=np.float64).reshape(3)
            scale = float(norm["scale_m"])
            n_points = int(card["n_points"])
            voxel = float(card["voxel_m"])
            views = list(card["views"])
            for i, v in enumerate(views):
                check_pose(
                    v["cam_T_obj"], f"views[{i}].cam_T_obj", error=ReferenceInputError, tol=1e-4
                )
            name = str(card.get("name", ply.stem))
        except (KeyError, TypeError, ValueError) as err:
            raise ReferenceModelError(
                f"card {str(card_path)!r} is malformed ({type(err).__name__}: {err})"
            ) from None
        if not (np.isfinite(center).all() and np.isfinite(scale) and scale > 0.0):
            raise ReferenceModelError(f"card {str(card_path)!r}: bad normalisation {norm!r}")
        rec = _read_ply(ply)
        if len(rec) != n_points:
            raise ReferenceModelError(
                f"PLY {str(ply)!r} holds {len(rec)} points, its card says {n_points}"
            )
        xyz = np.stack([rec[k] for k in "xyz"], axis=1).astype(np.float64)
        nrm = np.stack([rec["n" + k] for k in "xyz"], axis=1).astype(np.float64)
        col = np.stack([rec[k] for k in ("red", "green", "blue")], axis=1).astype(np.uint8)
        if not (np.isfinite(xyz).all() and np.isfinite(nrm).all()):
            raise ReferenceModelError(f"PLY {str(ply)!r} holds non-finite values")
        try:
            return cls(
                name=name,
                points_m=xyz * scale + center,
                normals=nrm,
                colors=col,
                views=views,
                voxel_m=voxel,
                symmetries=card.get("symmetries"),
                symmetries_continuous=tuple(card.get("symmetries_continuous") or ()),
                support_normal_obj=card.get("support_normal_obj"),
            )
        except (ReferenceInputError, ValueError) as err:
            raise ReferenceModelError(f"reference model {str(ply)!r}: {err}") from None


_PLY_DTYPE = np.dtype(
    [(k, "<f4") for k in ("x", "y", "z", "nx", "ny", "nz")]
    + [(k, "u1") for k in ("red", "green", "blue")]
)


def _read_ply(path: Path) -> npt.NDArray[Any]:
    """The vertex records of a PLY in exactly the layout `ReferenceModel.save` writes."""
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise ReferenceModelError(f"PLY {str(path)!r}: no PLY header")
    lines = [ln.strip() for ln in data[:end].decode("ascii", "replace").splitlines()]
    lines = [ln for ln in lines if ln and not ln.startswith("comment")]
    if "format binary_little_endian 1.0" not in lines:
        raise ReferenceModelError(f"PLY {str(path)!r}: expected binary_little_endian 1.0")
    try:
        n = int(next(ln.split()[2] for ln in lines if ln.startswith("element vertex")))
    except (StopIteration, ValueError, IndexError):
        raise ReferenceModelError(f"PLY {str(path)!r}: no vertex count in the header") from None
    props = [tuple(ln.split()[1:3]) for ln in lines if ln.startswith("property")]
    expected = [("float", k) for k in ("x", "y", "z", "nx", "ny", "nz")] + [
        ("uchar", k) for k in ("red", "green", "blue")
    ]
    if props != expected:
        raise ReferenceModelError(f"PLY {str(path)!r}: vertex properties {props} are not ours")
    body = data[end + len(b"end_header\n") :]
    if len(body) != n * _PLY_DTYPE.itemsize:
        raise ReferenceModelError(
            f"PLY {str(path)!r}: {len(body)} data bytes for {n} vertices "
            f"(expected {n * _PLY_DTYPE.itemsize}): truncated or corrupt"
        )
    return np.frombuffer(body, dtype=_PLY_DTYPE)


class PointIndex:
    """The `SurfaceIndex` contract (as `ModelIndex`) for a point model: a voxel field of
    each voxel centre's nearest model point and its normal (one gather per
    correspondence), and surface samples with normals. The voxel grows for large objects
    so the field stays under `max_voxels` cells (64 MB of table at the default)."""

    def __init__(
        self,
        model: ReferenceModel,
        voxel_m: float = 0.0015,
        pad_m: float = 0.015,
        max_voxels: int = 1_500_000,
    ) -> None:
        self.model = model
        lo = model.points_m.min(axis=0) - pad_m
        hi = model.points_m.max(axis=0) + pad_m
        voxel_m = max(voxel_m, float(np.cbrt(np.prod(hi - lo) / max_voxels)))
        dims = np.maximum(np.ceil((hi - lo) / voxel_m).astype(np.int64), 2)
        axes = [lo[i] + voxel_m * (np.arange(dims[i]) + 0.5) for i in range(3)]
        centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        _, nearest = cKDTree(model.points_m).query(centres, k=1)
        self.origin = lo
        self.voxel_m = float(voxel_m)
        self.dims = dims
        self.table = np.ascontiguousarray(
            np.concatenate([model.points_m[nearest], model.normals[nearest]], axis=1)
        )
        pick = even_subset(np.arange(len(model.points_m), dtype=np.float64), 2000).astype(int)
        self.samples = model.points_m[pick]
        self.sample_normals = model.normals[pick]

    def lookup(self, q: F64) -> tuple[F64, F64]:
        """Nearest model points and their normals for object-frame points (..., 3)."""
        return voxel_lookup(self.table, self.origin, self.voxel_m, self.dims, q)
