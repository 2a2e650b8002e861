"""`rebar-cell camera ...`: run a camera node that publishes RGB-D frames over zenoh.

`rebar-cell camera publish --source sim|realsense|kinect` reads frames from a local camera
and publishes them on `rebar/<cell_id>/camera/<name>/rgbd`, so the camera can sit on its own
computer and the cell reads it with the `zenoh` camera driver.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from enum import StrEnum
from typing import Annotated

import typer

from drivers import registry
from drivers.errors import CameraError, MissingExtraError
from drivers.interfaces import RGBDCamera
from drivers.protocol.rgbd_codec import ColorEncoding, DepthEncoding
from drivers.zenoh_camera import ZenohCameraPublisher, make_zenoh_config
from perception.camera_presets import CAMERA_PRESETS
from perception.frames import RGBDFrame


class Source(StrEnum):
    sim = "sim"
    realsense = "realsense"
    kinect = "kinect"


class ColorChoice(StrEnum):
    jpeg = "jpeg"
    raw = "raw"


class DepthChoice(StrEnum):
    png = "png"
    raw = "raw"


# The sim camera sits 0.5 m up on the base, looking forward (camera z = base x).
_BASE_T_CAM = (
    (0.0, 0.0, 1.0, 0.0),
    (-1.0, 0.0, 0.0, 0.0),
    (0.0, -1.0, 0.0, 0.5),
    (0.0, 0.0, 0.0, 1.0),
)


def _open_source(source: Source) -> tuple[RGBDCamera, Callable[[RGBDFrame], float]]:
    """The camera, and how old a frame from it is now (each source stamps on its own clock)."""
    if source is Source.sim:
        import numpy as np

        from drivers.sim.clock import SimClock
        from drivers.sim.render import scene_render_fn
        from drivers.sim.scene import SceneSpec, build_scene
        from drivers.sim.twins import SimCamera, SimCameraConfig
        from drivers.sim.world import SimWorld

        world = SimWorld(clock=SimClock(time_scale=1.0))
        intrinsics = CAMERA_PRESETS["d435"].scaled(0.5)
        # The default simulated site: the cage 1.5 m ahead of the base camera.
        scene = build_scene(SceneSpec(), np.random.default_rng(0))
        cam = SimCamera(
            SimCameraConfig(name="sim", mount="base", mount_T_cam=_BASE_T_CAM),
            world,
            render_fn=scene_render_fn(scene, intrinsics, np.random.default_rng(1)),
            intrinsics=intrinsics,
        )
        return cam, lambda f: world.clock.now_s() - f.stamp_s
    cam = registry.create("camera", source.value)
    return cam, lambda f: time.monotonic() - f.stamp_s


def publish(
    source: Annotated[Source, typer.Option(help="Where frames come from.")] = Source.sim,
    cell_id: Annotated[str, typer.Option("--cell-id", help="Cell id in the key.")] = "sim",
    name: Annotated[str, typer.Option(help="Camera name in the key.")] = "camera",
    connect: Annotated[
        list[str] | None, typer.Option(help="zenoh endpoint to connect to (repeatable).")
    ] = None,
    listen: Annotated[
        list[str] | None, typer.Option(help="zenoh endpoint to listen on (repeatable).")
    ] = None,
    rate_hz: Annotated[float, typer.Option("--rate-hz", min=0.1, max=120.0)] = 10.0,
    frames: Annotated[int, typer.Option(min=0, help="Frames to publish; 0 = until Ctrl-C.")] = 0,
    color: Annotated[ColorChoice, typer.Option(help="Colour encoding.")] = ColorChoice.jpeg,
    depth: Annotated[DepthChoice, typer.Option(help="Depth encoding.")] = DepthChoice.png,
    max_age_s: Annotated[float, typer.Option("--max-age-s", help="Skip older frames.")] = 0.5,
) -> None:
    """Publish RGB-D frames from a local camera over zenoh; prints a JSON summary."""
    try:
        cam, age_of = _open_source(source)
    except MissingExtraError as err:
        # Printed plainly: rich markup would swallow the "[cameras]" of the pip command. And
        # SystemExit, not typer.Exit: cli.main runs the app with standalone_mode=False, where
        # click turns typer.Exit into a return value that main does not pass on.
        typer.echo(f"error ({err.code}): {err}", err=True)
        raise SystemExit(2) from None
    conf = make_zenoh_config("peer", tuple(connect or ()), tuple(listen or ()), False)
    period_s = 1.0 / rate_hz
    sent = skipped = 0
    t0 = time.monotonic()
    with (
        cam,
        ZenohCameraPublisher(
            cell_id,
            name,
            config=conf,
            color_encoding=ColorEncoding.JPEG if color is ColorChoice.jpeg else ColorEncoding.RAW,
            depth_encoding=DepthEncoding.PNG if depth is DepthChoice.png else DepthEncoding.RAW,
        ) as pub,
    ):
        next_s = time.monotonic()
        try:
            while frames == 0 or sent < frames:
                try:
                    frame = cam.read(max_age_s=max_age_s, timeout_s=max(1.0, 2 * period_s))
                except CameraError as err:
                    skipped += 1
                    typer.echo(f"skipped a frame: {err}", err=True)
                else:
                    pub.publish(frame, age_s=max(0.0, age_of(frame)))
                    sent += 1
                next_s += period_s
                delay = next_s - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                else:
                    next_s = time.monotonic()  # fell behind: do not try to catch up in a burst
        except KeyboardInterrupt:
            pass
        elapsed = time.monotonic() - t0
        summary = {
            "key": pub.key,
            "source": source.value,
            "frames": sent,
            "skipped": skipped,
            "bytes": pub.bytes_sent,
            "elapsed_s": round(elapsed, 3),
            "rate_hz": round(sent / elapsed, 3) if elapsed > 0 else 0.0,
            "camera": cam.stats().__dict__,
            "shape": list(cam.intrinsics.shape),
        }
    typer.echo(json.dumps(summary))


def register(app: typer.Typer) -> None:
    camera_app = typer.Typer(
        help="Camera nodes: publish RGB-D frames over zenoh.", no_args_is_help=True
    )
    camera_app.command("publish")(publish)
    app.add_typer(camera_app, name="camera")
