"""`rebar-cell teach`: build a model-free reference model (paper 003) from K posed views of
an object in a BOP dataset, for objects without a CAD model (docs/reference_model.md).

The K views are the dataset's instances of the object (visible fraction at least
`--min-visib`) whose viewing directions in the object frame are farthest apart (greedy
farthest-point order from the first one), so a few views cover the object well. Each view
brings its ground-truth `cam_T_obj` (in a real cell: from a calibration board or confident
CAD-based estimates), its visible mask and, when the dataset has one, the `front` plane the
object rests on (`scene_planes.json`). Writes the PLY and its JSON card beside it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import numpy.typing as npt
import typer
from rich.console import Console

console = Console()


def register(app: typer.Typer) -> None:
    app.command("teach")(teach)


def spread_order(directions: npt.NDArray[np.float64], k: int) -> list[int]:
    """Indices of `k` unit directions chosen greedily farthest apart, the first one first."""
    chosen = [0]
    best = directions @ directions[0]  # cosine to the nearest chosen direction
    while len(chosen) < k:
        i = int(np.argmin(best))
        chosen.append(i)
        best = np.maximum(best, directions @ directions[i])
    return chosen


def select_views(
    dataset: Any, obj_id: int, k: int, min_visib: float
) -> list[tuple[int, int, int, npt.NDArray[np.float64]]]:
    """(scene_id, im_id, gt_index, cam_T_obj) of `k` well-spread views of `obj_id`."""
    from perception.bop import pose_from_bop
    from rebar_common.errors import DatasetError, InputError

    cands: list[tuple[int, int, int, npt.NDArray[np.float64]]] = []
    for sid in dataset.scene_ids():
        _, gt, gti, _ = dataset._scene(sid)
        for key in sorted(gt, key=int):
            infos = gti.get(key, [])
            for gi, rec in enumerate(gt[key]):
                if int(rec.get("obj_id", -1)) != obj_id:
                    continue
                info = infos[gi] if gi < len(infos) else {}
                if float(info.get("visib_fract", 1.0)) < min_visib:
                    continue
                cands.append((sid, int(key), gi, pose_from_bop(rec)))
    if not cands:
        raise DatasetError(
            f"dataset {str(dataset.root)!r} has no view of obj_id={obj_id} with visible "
            f"fraction >= {min_visib}"
        )
    if k > len(cands):
        raise InputError(
            f"--views {k}: dataset {str(dataset.root)!r} has only {len(cands)} usable views "
            f"of obj_id={obj_id}"
        )
    # Viewing direction in the object frame: from the object toward the camera.
    dirs = np.stack([-(T[:3, :3].T @ T[:3, 3]) for *_, T in cands])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return [cands[i] for i in spread_order(dirs, k)]


def teach(
    dataset: Annotated[Path, typer.Option(help="BOP dataset directory (e.g. from sim generate)")],
    views: Annotated[int, typer.Option(min=1, help="reference views K to fuse")],
    out: Annotated[Path, typer.Option(help="PLY to write; the JSON card goes beside it")],
    obj_id: Annotated[
        int | None, typer.Option(help="object id (default: the dataset's only or first one)")
    ] = None,
    symmetries: Annotated[
        bool,
        typer.Option(help="copy the dataset's symmetries (models_info.json) into the card"),
    ] = False,
    min_visib: Annotated[
        float, typer.Option(min=0.0, max=1.0, help="least visible fraction of a view")
    ] = 0.5,
    voxel_mm: Annotated[float, typer.Option(min=0.2, max=50.0, help="model voxel (mm)")] = 1.5,
) -> None:
    """Build a reference model (PLY + card) from K posed views of a BOP dataset."""
    from perception.bop import BopDataset
    from perception.pose import FusionConfig, ReferenceModel, ReferenceView
    from rebar_common.errors import DatasetError, InputError

    if out.suffix.lower() != ".ply":
        raise InputError(f"--out {str(out)!r}: expected a .ply path")
    ds = BopDataset(dataset)
    info = ds.models_info()
    if obj_id is None:
        if not info:
            raise DatasetError(f"dataset {str(dataset)!r} lists no models in models_info.json")
        obj_id = min(info)
    if obj_id not in info:
        raise DatasetError(
            f"dataset {str(dataset)!r} has no obj_id={obj_id} (models: {sorted(info)})"
        )
    chosen = select_views(ds, obj_id, views, min_visib)
    ref_views = []
    for sid, iid, gi, cam_T_obj in chosen:
        img = ds.image(sid, iid)
        mask = ds.mask_visib(sid, iid, gi)
        if mask.shape != tuple(img.frame.shape):
            raise DatasetError(
                f"scene {sid} image {iid}: mask {mask.shape} does not match the frame "
                f"{tuple(img.frame.shape)}"
            )
        ref_views.append(
            ReferenceView(
                img.frame,
                mask,
                cam_T_obj,
                f"scene {sid} image {iid} gt {gi}",
                img.planes.get("front"),
            )
        )
    syms = None
    syms_cont: tuple[dict[str, list[float]], ...] = ()
    name = str(info[obj_id].get("name", f"obj_{obj_id:06d}"))
    if symmetries:
        cad = ds.model(obj_id)  # only its symmetry lists are used
        syms, syms_cont = cad.symmetries, cad.symmetries_continuous
    model = ReferenceModel.from_views(
        ref_views,
        FusionConfig(voxel_m=voxel_mm / 1000.0),
        name=name,
        symmetries=syms,
        symmetries_continuous=syms_cont,
    )
    ply, card = model.save(out)
    console.print_json(
        json.dumps(
            {
                "ply": str(ply),
                "card": str(card),
                "obj_id": obj_id,
                "views": [v.source for v in ref_views],
                "n_points": int(len(model.points_m)),
                "extent_m": [round(float(x), 5) for x in model.extent_m],
                "diameter_m": round(model.diameter_m, 5),
                "symmetries": 0 if model.symmetries is None else int(len(model.symmetries)),
            }
        )
    )
