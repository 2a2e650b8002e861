"""The frame-source interface: what every recording reader yields.

A `FrameSource` iterates `SourceFrame`s in recorded order; each holds an `RGBDFrame`
(colour, depth in metres, the source's intrinsics, the recorded stamp) plus where it came
from. Every problem with the input is a `SourceError` naming the file and what is wrong.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol, TypeVar, runtime_checkable

import numpy as np
import numpy.typing as npt

from perception.bop import FrameFileError
from perception.frames import CameraIntrinsics, RGBDFrame

T = TypeVar("T")


class SourceError(FrameFileError):
    """A recording or frame file cannot be read as RGB-D frames: missing, truncated, of an
    unknown kind, without a depth stream, inconsistent (sizes, units, layout). The message
    names the file (and topic or field) and the problem."""

    code = "bad_source"


@dataclass(frozen=True)
class SourceFrame:
    """One frame of a source. `scene_id`/`im_id`: BOP ids (0 and the frame index for
    sources without scenes). `info`: per-frame facts of the source (e.g. the reprojection
    residual of fitted intrinsics, the topics a bag frame came from)."""

    frame: RGBDFrame
    index: int
    scene_id: int = 0
    im_id: int = 0
    warnings: list[str] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class FrameSource(Protocol):
    """Frames from a recording or dataset, in recorded order.

    `kind`: one of `perception.sources.KINDS`. `path`: what was opened. `intrinsics`: the
    source's camera (None until known for sources that carry it per frame). `info()`: what
    the source found (kind, topics, frame count, units, ...), JSON-serialisable.
    """

    kind: str
    path: Path

    @property
    def intrinsics(self) -> CameraIntrinsics | None: ...

    def __iter__(self) -> Iterator[SourceFrame]: ...

    def info(self) -> dict[str, Any]: ...

    def close(self) -> None: ...


class SourceBase:
    """Context-manager plumbing shared by the sources."""

    kind = "?"

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._intrinsics: CameraIntrinsics | None = None

    @property
    def intrinsics(self) -> CameraIntrinsics | None:
        return self._intrinsics

    def info(self) -> dict[str, Any]:
        return {"kind": self.kind, "path": str(self.path)}

    def close(self) -> None:
        return None

    def __enter__(self) -> SourceBase:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __iter__(self) -> Iterator[SourceFrame]:  # pragma: no cover - every source overrides
        raise NotImplementedError


def nearest_within(
    items: Iterable[T], t: float, tol: float, stamp: Callable[[T], float]
) -> T | None:
    """The item whose `stamp` is nearest `t`, or None when none is within `tol` (the pairing
    of depth and colour frames every recording source does)."""
    best = min(items, key=lambda it: abs(stamp(it) - t), default=None)
    if best is None or abs(stamp(best) - t) > tol:
        return None
    return best


def grey_from_depth(depth_m: npt.NDArray[np.float32]) -> npt.NDArray[np.uint8]:
    """A stand-in colour image for a depth-only source: nearer is brighter, invalid black
    (the geometric detector and the layer segmentation use depth; the colour only shows)."""
    d = np.asarray(depth_m, dtype=np.float32)
    ok = np.isfinite(d) & (d > 0)
    out = np.zeros(d.shape, dtype=np.uint8)
    if ok.any():
        lo, hi = np.percentile(d[ok], [1.0, 99.0])
        span = max(float(hi - lo), 1e-6)
        out[ok] = np.clip(255.0 * (1.0 - (d[ok] - lo) / span), 0, 255).astype(np.uint8)
    return np.repeat(out[:, :, None], 3, axis=2)


def check_registered(
    color_shape: tuple[int, ...], depth_shape: tuple[int, ...], what_color: str, what_depth: str
) -> None:
    """Depth must be registered to colour (same pixel grid): a clear error otherwise."""
    if tuple(color_shape[:2]) != tuple(depth_shape[:2]):
        ch, cw = color_shape[:2]
        dh, dw = depth_shape[:2]
        raise SourceError(
            f"colour {what_color} is {cw}x{ch} but depth {what_depth} is {dw}x{dh} (width x "
            "height) and no registration is given: record depth aligned to colour (e.g. "
            "RealSense aligned_depth_to_color), or choose a matching depth/colour stream"
        )
