"""`rebar-cell camera publish` end to end on loopback zenoh: CLI publisher -> ZenohCamera."""

from __future__ import annotations

import json
import threading

import typer
from tests_drivers_helpers import free_tcp_endpoint, wait_until
from typer.testing import CliRunner

from cell.cli import camera as camera_cli
from drivers.zenoh_camera import ZenohCamera, ZenohCameraConfig


def _app() -> typer.Typer:
    app = typer.Typer()
    camera_cli.register(app)
    return app


def test_publish_sim_frames_to_a_subscriber() -> None:
    ep = free_tcp_endpoint()
    cam = ZenohCamera(ZenohCameraConfig(cell_id="c1", name="front", listen=(ep,)))
    with cam:
        result: dict[str, object] = {}

        def run() -> None:
            out = CliRunner().invoke(
                _app(),
                [
                    "camera", "publish", "--source", "sim", "--cell-id", "c1", "--name", "front",
                    "--connect", ep, "--rate-hz", "40", "--frames", "30",
                ],
            )  # fmt: skip
            result["code"] = out.exit_code
            result["stdout"] = out.stdout

        t = threading.Thread(target=run)
        t.start()
        assert wait_until(lambda: cam.stats().received > 0, 10.0)
        frame = cam.read(max_age_s=0.5, timeout_s=2.0)
        t.join(timeout=20.0)
        assert not t.is_alive()
    assert result["code"] == 0, result
    summary = json.loads(str(result["stdout"]).strip().splitlines()[-1])
    assert summary["key"] == "rebar/c1/camera/front/rgbd"
    assert summary["frames"] == 30
    assert frame.shape == tuple(summary["shape"])
    assert cam.stats().dropped == 0


def test_publish_registered_on_the_top_level_app() -> None:
    from cell import cli

    out = CliRunner().invoke(cli.app, ["camera", "publish", "--help"])
    assert out.exit_code == 0
    assert "--rate-hz" in out.stdout


def test_sdk_source_without_the_extra_names_it() -> None:
    import importlib.util

    if importlib.util.find_spec("pyk4a") is not None:
        return  # the cameras extra is installed here
    out = CliRunner().invoke(_app(), ["camera", "publish", "--source", "kinect", "--frames", "1"])
    assert out.exit_code == 2
    assert "rebar-cell[cameras]" in out.stderr
