"""`rebar-cell sim ...`: generate simulated BOP datasets and look at them."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import Progress

console = Console()


def register(app: typer.Typer) -> None:
    app.command("generate")(generate)
    app.command("view")(view)


def generate(
    preset: Annotated[
        str, typer.Option(help="viewpoint | diameter | occlusion | turntable | shapes | random")
    ],
    out: Annotated[Path, typer.Option(help="output dataset directory (BOP layout)")],
    frames: Annotated[int, typer.Option(min=1, help="frames per scene group")] = 5,
    seed: Annotated[int, typer.Option(help="random seed; same seed, same bytes")] = 0,
    camera: Annotated[str, typer.Option(help="d435 | kinect_nfov")] = "d435",
) -> None:
    """Render a preset into a BOP dataset."""
    from drivers.sim.dataset import generate_dataset
    from drivers.sim.presets import PRESETS
    from perception.camera_presets import CAMERA_PRESETS
    from rebar_common.errors import InputError

    if preset not in PRESETS:
        raise InputError(f"--preset {preset!r}: expected one of {', '.join(PRESETS)}")
    if camera not in CAMERA_PRESETS:
        raise InputError(f"--camera {camera!r}: expected one of {', '.join(CAMERA_PRESETS)}")
    with Progress(console=console, transient=True) as bar:
        task = bar.add_task(f"rendering {preset}", total=None)
        report = generate_dataset(
            preset,
            frames,
            seed,
            out,
            camera=camera,
            progress=lambda done, total: bar.update(task, completed=done, total=total),
        )
    console.print_json(json.dumps(report.__dict__))


def view(
    dataset: Annotated[Path, typer.Argument(help="dataset directory (BOP layout)")],
    out: Annotated[Path, typer.Option(help="contact sheet PNG to write")] = Path("sheet.png"),
    max_images: Annotated[int, typer.Option(min=1, help="images on the sheet")] = 6,
) -> None:
    """Write a contact sheet: colour with GT overlays, depth, instance ids."""
    from cell.overlays import contact_sheet

    n = contact_sheet(dataset, out, max_images)
    console.print(f"wrote {out} ({n} images)")
