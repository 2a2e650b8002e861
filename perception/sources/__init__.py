"""One frame-source layer: every recording and dataset kind as `FrameSource`s of RGB-D frames.

| kind      | path                                                    | reader                     |
|-----------|---------------------------------------------------------|----------------------------|
| `bop`     | BOP dataset root, split folder or scene folder          | `files.BopSource`          |
| `png`     | colour image (+ `depth`, `camera`), or a folder with    | `files.PngPairSource`      |
|           | `rgb/`, `depth/` and `camera.json`                      |                            |
| `cloud`   | organized `.pcd` / `.ply` (m or mm; intrinsics fitted)  | `clouds.CloudSource`       |
| `rosbag`  | ROS 2 bag: folder with `metadata.yaml`, `.db3`, `.mcap` | `rosbag.RosBagSource`      |
|           | of ROS 2 messages                                       |                            |
| `mcap`    | MCAP of foxglove protobuf messages (our `job.mcap`)     | `foxglove_mcap.FoxgloveMcapSource` |
| `realsense` | RealSense recording: SDK 2.59 `.db3`, older `.bag`    | `realsense.RealSenseSource` |
|           | (pyrealsense2 playback, the `cameras` extra)            |                            |

`open_source(path, **options)` detects the kind from the path (`kind=` forces one) and
passes the options its reader takes; an option the kind does not take is an error. The
readers import only numpy, OpenCV, Open3D, `mcap`, `protobuf`, `rosbags` (and, lazily,
pyrealsense2 from the optional `cameras` extra) besides
`perception` itself, so they sit in perception (DESIGN §2: perception imports only
`rebar_common`); the cell's recording-specific knowledge (which channel holds the recorded
perception results) stays in `cell`.
"""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Any

from perception.sources.base import FrameSource, SourceError, SourceFrame

KINDS = ("bop", "png", "cloud", "rosbag", "mcap", "realsense")

__all__ = ["KINDS", "FrameSource", "SourceError", "SourceFrame", "detect_kind", "open_source"]


def detect_kind(path: Path) -> str:
    """The source kind of `path` (see the table); a `SourceError` naming it otherwise."""
    from perception.sources.files import bop_layout

    p = Path(path)
    if not p.exists():
        raise SourceError(f"source {str(p)!r} does not exist")
    suffix = p.suffix.lower()
    if p.is_dir():
        if (p / "metadata.yaml").is_file():
            return "rosbag"
        if bop_layout(p) is not None:
            return "bop"
        if (p / "rgb").is_dir() and (p / "depth").is_dir():
            return "png"
        raise SourceError(
            f"source folder {str(p)!r} is neither a ROS 2 bag (metadata.yaml), a BOP dataset "
            "(test/ or scene folders with scene_camera.json) nor PNG pairs (rgb/ and depth/)"
        )
    if suffix in (".pcd", ".ply"):
        return "cloud"
    if suffix == ".db3":
        from perception.sources.realsense import is_realsense_db3

        return "realsense" if is_realsense_db3(p) else "rosbag"
    if suffix == ".mcap":
        from perception.sources.foxglove_mcap import is_foxglove_mcap

        return "mcap" if is_foxglove_mcap(p) else "rosbag"
    if suffix in (".png", ".jpg", ".jpeg"):
        return "png"
    if suffix == ".bag":
        from perception.sources.realsense import (
            MissingExtraSourceError,
            is_realsense_bag,
            sdk_available,
        )

        if is_realsense_bag(p):
            if not sdk_available():
                raise MissingExtraSourceError(p)
            return "realsense"
        raise SourceError(
            f"source {str(p)!r}: ROS 1 .bag recordings are not supported (convert with "
            "`rosbags-convert` to a ROS 2 bag); a RealSense .bag plays with pyrealsense2"
        )
    raise SourceError(
        f"source {str(p)!r}: unknown kind (expected a BOP folder, PNG pairs, .pcd/.ply, a ROS "
        "2 bag folder/.db3/.mcap, a foxglove .mcap, or a RealSense .db3/.bag)"
    )


def _reader(kind: str) -> Any:
    if kind == "bop":
        from perception.sources.files import BopSource

        return BopSource
    if kind == "png":
        from perception.sources.files import PngPairSource

        return PngPairSource
    if kind == "cloud":
        from perception.sources.clouds import CloudSource

        return CloudSource
    if kind == "rosbag":
        from perception.sources.rosbag import RosBagSource

        return RosBagSource
    if kind == "mcap":
        from perception.sources.foxglove_mcap import FoxgloveMcapSource

        return FoxgloveMcapSource
    if kind == "realsense":
        from perception.sources.realsense import RealSenseSource

        return RealSenseSource
    raise SourceError(f"source kind {kind!r}: expected one of {', '.join(KINDS)}")


def open_source(path: str | Path, kind: str | None = None, **options: Any) -> FrameSource:
    """The frame source at `path`. Options left None are dropped; an option its kind does
    not take is a `SourceError` (e.g. `units` for a ROS bag)."""
    p = Path(path)
    kind = kind or detect_kind(p)
    cls = _reader(kind)
    params = inspect.signature(cls.__init__).parameters
    opts = {k: v for k, v in options.items() if v is not None}
    bad = sorted(k for k in opts if k not in params)
    if bad:
        raise SourceError(
            f"source {str(p)!r} ({kind}): option{'s' if len(bad) > 1 else ''} "
            f"{', '.join(bad)} do{'' if len(bad) > 1 else 'es'} not apply to this kind"
        )
    src: FrameSource = cls(p, **opts)
    return src
