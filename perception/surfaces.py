"""Layer surfaces: the plane of a flat cage layer, or the cylinder of a pile / column cage.

A surface gives every camera-frame point in-surface coordinates (u, v) in metres and a
height h above the surface toward the camera, and back. The grid detector rasterises a
layer in (u, v), so bars that follow the surface (hoops round a cylinder) are straight
there; the S-order runs in (u, v); a crossing's pose takes the local tangent plane (z the
local normal toward the camera, DESIGN §3 locally).

- `PlaneSurface`: (u, v) on `Plane.basis()` (u along image x), h the signed distance.
- `CylinderSurface`: u along the hoops (arc length at the radius) and v along the axis, or
  the other way round, whichever is nearer image x; h = r - radius (outward).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
import numpy.typing as npt

from perception.planes import Plane

F64 = npt.NDArray[np.float64]


class Surface(Protocol):
    """What the grid detector, the S-order and the pose stage need of a layer surface."""

    def to_uvh(self, points: npt.ArrayLike) -> F64:
        """(N, 3) camera-frame points to (N, 3) rows (u, v, h)."""
        ...

    def from_uvh(self, uvh: npt.ArrayLike) -> F64:
        """(N, 3) rows (u, v, h) to camera-frame points."""
        ...

    def frame_at(self, uv: npt.ArrayLike) -> tuple[F64, F64, F64, F64]:
        """(point on the surface, u axis, v axis, normal toward the camera) at (u, v)."""
        ...

    def ray_intersection(self, rays: npt.ArrayLike) -> F64:
        """Where camera rays (N, 3) first meet the surface, (N, 3)."""
        ...

    def tangent_plane(self, point: npt.ArrayLike) -> Plane:
        """The tangent plane at the surface point nearest `point`."""
        ...


@dataclass(frozen=True)
class PlaneSurface:
    plane: Plane

    def __post_init__(self) -> None:
        u, v = self.plane.basis()
        object.__setattr__(self, "u_axis", u)
        object.__setattr__(self, "v_axis", v)
        object.__setattr__(self, "origin", -self.plane.d * self.plane.n)

    u_axis: F64 = None  # type: ignore[assignment]  # set in __post_init__
    v_axis: F64 = None  # type: ignore[assignment]
    origin: F64 = None  # type: ignore[assignment]

    def to_uvh(self, points: npt.ArrayLike) -> F64:
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        rel = p - self.origin
        return np.stack([rel @ self.u_axis, rel @ self.v_axis, self.plane.distance(p)], axis=1)

    def from_uvh(self, uvh: npt.ArrayLike) -> F64:
        q = np.asarray(uvh, dtype=np.float64).reshape(-1, 3)
        return np.asarray(
            self.origin
            + q[:, :1] * self.u_axis
            + q[:, 1:2] * self.v_axis
            + q[:, 2:3] * self.plane.n,
            dtype=np.float64,
        )

    def frame_at(self, uv: npt.ArrayLike) -> tuple[F64, F64, F64, F64]:
        x = np.asarray(uv, dtype=np.float64).reshape(2)
        p = self.origin + x[0] * self.u_axis + x[1] * self.v_axis
        return p, self.u_axis, self.v_axis, np.asarray(self.plane.n, dtype=np.float64)

    def ray_intersection(self, rays: npt.ArrayLike) -> F64:
        return self.plane.ray_intersection(rays)

    def tangent_plane(self, point: npt.ArrayLike) -> Plane:
        return self.plane


@dataclass(frozen=True)
class CylinderSurface:
    """A cylinder of `radius_m` about the line through `axis_point` along `axis` (unit),
    seen from outside. `e0` (unit, perpendicular to the axis) points from the axis toward
    the side the camera sees; angles phi about the axis are measured from it."""

    axis_point: F64
    axis: F64
    e0: F64
    radius_m: float
    u_along: Literal["hoop", "axis"] = "hoop"

    @property
    def e1(self) -> F64:
        return np.asarray(np.cross(self.axis, self.e0), dtype=np.float64)

    @staticmethod
    def facing_camera(
        axis_point: npt.ArrayLike, axis: npt.ArrayLike, radius_m: float
    ) -> CylinderSurface:
        """The cylinder with e0 toward the camera and u along whichever of the hoops or the
        axis is nearer image x."""
        a = np.asarray(axis, dtype=np.float64)
        a = a / np.linalg.norm(a)
        c = np.asarray(axis_point, dtype=np.float64)
        c = c - (c @ a) * a  # the axis point nearest the camera
        e0 = -c / max(float(np.linalg.norm(c)), 1e-9)
        e0 = e0 - (e0 @ a) * a
        e0 = e0 / np.linalg.norm(e0)
        hoop = np.cross(a, e0)  # the hoop tangent at phi = 0
        along: Literal["hoop", "axis"] = "hoop" if abs(hoop[0]) >= abs(a[0]) else "axis"
        # u runs toward image +x, like the plane's basis (the S-order reads rows that way).
        if (hoop[0] if along == "hoop" else a[0]) < 0:
            a = -a
        return CylinderSurface(c, a, e0, float(radius_m), along)

    def _phi_t_r(self, points: npt.ArrayLike) -> tuple[F64, F64, F64]:
        q = np.asarray(points, dtype=np.float64).reshape(-1, 3) - self.axis_point
        t = q @ self.axis
        w = q - t[:, None] * self.axis
        phi = np.arctan2(w @ self.e1, w @ self.e0)
        return phi, t, np.sqrt(np.einsum("ij,ij->i", w, w))

    def _uv(self, phi: F64, t: F64) -> tuple[F64, F64]:
        s = self.radius_m * phi
        return (s, t) if self.u_along == "hoop" else (t, -s)

    def _phi_t(self, u: F64, v: F64) -> tuple[F64, F64]:
        if self.u_along == "hoop":
            return u / self.radius_m, v
        return -v / self.radius_m, u

    def to_uvh(self, points: npt.ArrayLike) -> F64:
        phi, t, r = self._phi_t_r(points)
        u, v = self._uv(phi, t)
        return np.stack([u, v, r - self.radius_m], axis=1)

    def normal_at_phi(self, phi: F64) -> F64:
        return np.asarray(
            np.cos(phi)[:, None] * self.e0 + np.sin(phi)[:, None] * self.e1, dtype=np.float64
        )

    def from_uvh(self, uvh: npt.ArrayLike) -> F64:
        q = np.asarray(uvh, dtype=np.float64).reshape(-1, 3)
        phi, t = self._phi_t(q[:, 0], q[:, 1])
        n = self.normal_at_phi(phi)
        r = (self.radius_m + q[:, 2])[:, None]
        return np.asarray(self.axis_point + t[:, None] * self.axis + r * n, dtype=np.float64)

    def frame_at(self, uv: npt.ArrayLike) -> tuple[F64, F64, F64, F64]:
        x = np.asarray(uv, dtype=np.float64).reshape(1, 2)
        phi, t = self._phi_t(x[:, 0], x[:, 1])
        n = self.normal_at_phi(phi)[0]
        hoop = np.cross(self.axis, n)  # d(point)/d(s): the hoop tangent
        p = self.axis_point + t[0] * self.axis + self.radius_m * n
        if self.u_along == "hoop":
            return p, hoop, self.axis.copy(), n
        return p, self.axis.copy(), -hoop, n

    def ray_intersection(self, rays: npt.ArrayLike) -> F64:
        r = np.asarray(rays, dtype=np.float64).reshape(-1, 3)
        a = self.axis
        r_perp = r - np.outer(r @ a, a)
        c_perp = -self.axis_point + (self.axis_point @ a) * a
        A = np.einsum("ij,ij->i", r_perp, r_perp)
        B = r_perp @ c_perp
        C = float(c_perp @ c_perp) - self.radius_m**2
        disc = B * B - A * C
        with np.errstate(divide="ignore", invalid="ignore"):
            # The near root; a ray that misses (a crossing at the silhouette) takes its point
            # of closest approach to the cylinder.
            lam = np.where(disc >= 0, (-B - np.sqrt(np.maximum(disc, 0.0))) / A, -B / A)
        return np.asarray(r * lam[:, None], dtype=np.float64)

    def tangent_plane(self, point: npt.ArrayLike) -> Plane:
        phi, t, _ = self._phi_t_r(point)
        n = self.normal_at_phi(phi)[0]
        p0 = self.axis_point + t[0] * self.axis + self.radius_m * n
        return Plane.make(n, -float(n @ p0))

    def shifted(self, h_m: float) -> CylinderSurface:
        """The cylinder `h_m` farther out (the mid-surface of a layer from its visible one)."""
        return CylinderSurface(
            self.axis_point, self.axis, self.e0, self.radius_m + h_m, self.u_along
        )

    def to_json(self) -> dict[str, object]:
        return {
            "kind": "cylinder",
            "axis_point": [float(x) for x in self.axis_point],
            "axis": [float(x) for x in self.axis],
            "radius_m": float(self.radius_m),
        }
