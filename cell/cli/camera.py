"""`rebar-cell camera ...`: run a camera node that publishes RGB-D frames over zenoh.

`rebar-cell camera publish --source sim|realsense|kinect` reads frames from a local camera
and publishes them on `rebar/<cell_id>/camera/<name>/rgbd`, so the camera can sit on its own
computer and the cell reads it with the `zenoh` camera driver.

`--source FILE` plays a recording instead (any kind `perception.sources.open_source` reads:
BOP, PNG pairs, PCD/PLY, ROS 2 bag, our `job.mcap`) at its recorded rate (the frames'
stamps, sped up by `--rate`; `--loop` starts again at the end), so `serve` can run a dry-run
job on recorded frames with simulated arm, base and tool (docs/recordings.md).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from enum import StrEnum
from typing import Annotated, Any

import typer
import zenoh

from drivers import registry
from drivers.errors import CameraError, MissingExtraError
from drivers.interfaces import RGBDCamera
from drivers.protocol.rgbd_codec import ColorEncoding, DepthEncoding
from drivers.zenoh_camera import ZenohCameraPublisher, make_zenoh_config
from perception.camera_presets import CAMERA_PRESETS
from perception.frames import RGBDFrame


class Source(StrEnum):
    """The live cameras; any other `--source` is a recording's path."""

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


#: Recorded frame stamps that do not advance (a single frame, a PNG folder without times)
#: are played at `--rate-hz`; a gap longer than this (s, before `--rate`) is cut to it.
MAX_GAP_S = 5.0


def _recorded_delays(stamps: list[float], rate: float, fallback_period_s: float) -> list[float]:
    """Seconds from the first frame to each frame's publication: the stamps' differences
    divided by `rate` (0: no waiting); a step that does not advance takes one fallback
    period, a gap over `MAX_GAP_S` is cut to it."""
    out, t = [], 0.0
    for k, s in enumerate(stamps):
        if k > 0:
            step = s - stamps[k - 1]
            if not (step > 0) or step != step:
                step = fallback_period_s * (rate if rate > 0 else 0.0)
            step = min(step, MAX_GAP_S)
            t += step / rate if rate > 0 else 0.0
        out.append(t)
    return out


def _play_recording(
    path: str,
    pub: ZenohCameraPublisher,
    rate: float,
    loop: bool,
    frames: int,
    rate_hz: float,
    hold_hz: float,
    options: dict[str, Any],
) -> dict[str, Any]:
    """Publish the recording's frames at their recorded times; returns the summary part.
    Each frame is restamped with the publisher's monotonic clock when it is sent (a loop
    must not go back in time) and keeps its recorded `frame_id`. With `hold_hz` > 0 the
    newest frame is sent again at that rate until the next is due (a camera looking at a
    still scene), so a cell reading with a short `max_age_s` finds a fresh frame even when
    the recording is sparse."""
    import dataclasses

    from perception.sources import open_source

    src = open_source(path, **options)
    try:
        info = src.info()
        recorded = [sf.frame for sf in src]
    finally:
        src.close()
    if not recorded:
        raise CameraError(f"recording {path!r} holds no frames")
    delays = _recorded_delays([f.stamp_s for f in recorded], rate, 1.0 / rate_hz)
    period_s = delays[-1] + (delays[-1] / (len(delays) - 1) if len(delays) > 1 else 1.0 / rate_hz)
    sent = resent = loops = 0
    t0 = time.monotonic()
    try:
        while True:
            for k, frame in enumerate(recorded):
                if frames and sent >= frames:
                    return {"frames": sent, "resent": resent, "loops": loops, "recording": info}
                due = t0 + loops * period_s + delays[k]
                # Across a loop's wrap the frame held is the last one of the pass before.
                last = recorded[k - 1] if k > 0 else (recorded[-1] if loops > 0 else None)
                while True:
                    delay = due - time.monotonic()
                    if delay <= 0:
                        break
                    if hold_hz > 0 and last is not None and delay > 1.0 / hold_hz:
                        time.sleep(1.0 / hold_hz)
                        now = time.monotonic()
                        pub.publish(dataclasses.replace(last, stamp_s=now), age_s=0.0)
                        resent += 1
                    else:
                        time.sleep(delay)
                pub.publish(dataclasses.replace(frame, stamp_s=time.monotonic()), age_s=0.0)
                sent += 1
            loops += 1
            if not loop:
                break
    except KeyboardInterrupt:
        pass
    return {"frames": sent, "resent": resent, "loops": loops, "recording": info}


def publish(
    source: Annotated[
        str,
        typer.Option(help="sim, realsense, kinect, or a recording's path (docs/recordings.md)."),
    ] = "sim",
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
    rate: Annotated[
        float,
        typer.Option(min=0.0, help="Recording: speed-up of its recorded rate (0: no waiting)."),
    ] = 1.0,
    loop: Annotated[
        bool, typer.Option("--loop", help="Recording: start again at its end.")
    ] = False,
    hold_hz: Annotated[
        float,
        typer.Option(
            "--hold-hz",
            min=0.0,
            help="Recording: re-send the newest frame at this rate until the next (0: off).",
        ),
    ] = 0.0,
    depth_topic: Annotated[str | None, typer.Option(help="Recording (bag, MCAP).")] = None,
    color_topic: Annotated[str | None, typer.Option(help="Recording (bag, MCAP).")] = None,
    units: Annotated[str | None, typer.Option(help="Recording (PCD/PLY): m or mm.")] = None,
) -> None:
    """Publish RGB-D frames from a local camera or a recording over zenoh; prints a JSON
    summary."""
    conf = make_zenoh_config("peer", tuple(connect or ()), tuple(listen or ()), False)
    cenc = ColorEncoding.JPEG if color is ColorChoice.jpeg else ColorEncoding.RAW
    denc = DepthEncoding.PNG if depth is DepthChoice.png else DepthEncoding.RAW
    if source not in {s.value for s in Source}:
        _publish_recording(
            source, cell_id, name, conf, cenc, denc, rate, loop, frames, rate_hz, hold_hz,
            {"depth_topic": depth_topic, "color_topic": color_topic, "units": units},
        )  # fmt: skip
        return
    try:
        cam, age_of = _open_source(Source(source))
    except MissingExtraError as err:
        # Printed plainly: rich markup would swallow the "[cameras]" of the pip command. And
        # SystemExit, not typer.Exit: cli.main runs the app with standalone_mode=False, where
        # click turns typer.Exit into a return value that main does not pass on.
        typer.echo(f"error ({err.code}): {err}", err=True)
        raise SystemExit(2) from None
    period_s = 1.0 / rate_hz
    sent = skipped = 0
    t0 = time.monotonic()
    with (
        cam,
        ZenohCameraPublisher(
            cell_id,
            name,
            config=conf,
            color_encoding=cenc,
            depth_encoding=denc,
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
            "source": source,
            "frames": sent,
            "skipped": skipped,
            "bytes": pub.bytes_sent,
            "elapsed_s": round(elapsed, 3),
            "rate_hz": round(sent / elapsed, 3) if elapsed > 0 else 0.0,
            "camera": cam.stats().__dict__,
            "shape": list(cam.intrinsics.shape),
        }
    typer.echo(json.dumps(summary))


def _publish_recording(
    path: str,
    cell_id: str,
    name: str,
    conf: zenoh.Config,
    cenc: ColorEncoding,
    denc: DepthEncoding,
    rate: float,
    loop: bool,
    frames: int,
    rate_hz: float,
    hold_hz: float,
    options: dict[str, Any],
) -> None:
    from pathlib import Path

    from perception.sources import SourceError

    if not Path(path).exists():
        typer.echo(
            f"error (bad_source): --source {path!r} is neither sim, realsense, kinect nor an "
            "existing recording",
            err=True,
        )
        raise SystemExit(2)
    t0 = time.monotonic()
    try:
        with ZenohCameraPublisher(
            cell_id, name, config=conf, color_encoding=cenc, depth_encoding=denc
        ) as pub:
            played = _play_recording(path, pub, rate, loop, frames, rate_hz, hold_hz, options)
            key, nbytes = pub.key, pub.bytes_sent
    except (SourceError, CameraError) as err:
        typer.echo(f"error ({err.code}): {err}", err=True)
        raise SystemExit(2) from None
    elapsed = time.monotonic() - t0
    n_sent = int(played["frames"])
    summary = {
        "key": key,
        "source": path,
        **played,
        "bytes": nbytes,
        "elapsed_s": round(elapsed, 3),
        "rate_hz": round(n_sent / elapsed, 3) if elapsed > 0 else 0.0,
    }
    typer.echo(json.dumps(summary))


def register(app: typer.Typer) -> None:
    camera_app = typer.Typer(
        help="Camera nodes: publish RGB-D frames over zenoh.", no_args_is_help=True
    )
    camera_app.command("publish")(publish)
    app.add_typer(camera_app, name="camera")
