"""`rebar-cell bench pose`: the paper-000 pose benchmark (Tables 1-2) on simulated frames.

Frames come from the simulator, rendered on the fly with a Generator seeded by `--seed`
(`turntable`: one 12 x 12 mm crossing on a board, the camera orbiting it once over the N
frames; `shapes`: the cube, pyramid, cylinder and cone on the same orbit). Per frame each
estimator gets:

- the mask: the ground-truth visible mask of the object. The detector and mask front end
  are benchmarked on their own (`bench detect`, `bench masks`), so this measures the pose
  stage alone, as paper 000 §4.1.1 does with annotated masks;
- the layer plane: a RANSAC + least-squares fit of the board-top depth points around the
  object (a ring of the image around the mask), never the ground-truth plane;
- the object model.

Metrics are against the ground-truth pose canonicalised among the model's symmetries by
eq. 7. The fuzzy estimator resolves its output by the same rule; the full search returns
whichever symmetric equivalent won, as FoundationPose does, and is scored as it comes.

A **flip** is a consecutive pair of frames k, k+1 of one orbit whose estimates differ by a
symmetry transform rather than by the true motion. With G the canonical ground truth and
S_i the model symmetries, each estimate E_k gets the label s_k = argmin_i ADD(E_k, G_k S_i)
when that ADD is at most 0.1 d (otherwise the estimate is wrong, not flipped, and has no
label). Since (G_{k+1} G_k^-1) E_k = G_{k+1} S_{s_k}, the pair differs by the true motion
exactly when s_k = s_{k+1}; it is a flip when both labels exist and S_{s_k}^-1 S_{s_k+1}
is not a turn about an axis of continuous symmetry (`ObjectModel.symmetries_continuous`).
Every angle about such an axis is an equally right answer, which eq. 7 resolves only to
the model's 10 deg discretisation, so a cone whose estimate sits 10 deg to one side of
the ground truth's grid angle in one frame and to the other in the next has not flipped;
a cylinder turned end for end has. For models with discrete symmetries only (the
intersection, cube, pyramid) every change of label is a flip.

An estimate without a pose (`cam_T_obj` None: too few depth points, a refinement that
diverged) counts as an error of infinity: a miss in every recall, left out of the ADD and
ADD-S means, no symmetry label. An estimate below the score threshold keeps its pose and is
scored as it comes.

Times are per object and estimate: `--clock wall` (default) is `PoseEstimate.ms`; `--clock
cpu` is this process's CPU time over the call, steadier on a machine shared with other
work. BLAS is held to one thread during the run (threadpoolctl, when installed), see
`_one_blas_thread`.

**`--mode reference`** (paper 003 Tables 1-2): the CAD-model fuzzy estimator beside the
model-free reference-model estimator (`perception.pose.reference_estimator`) built from k
posed reference views, for every k of `--refs` (default 1,2,4,8), on the same query frames
and masks.
The reference views are never query frames: they are rendered from their own stream,
`np.random.default_rng([seed, 3])`, of the same object and scene, with the camera on the
orbit's mean elevation (52.5 deg) at 0.40-0.50 m and azimuths phase + 360 deg * f_i, f_i the
van der Corput sequence (0, 1/2, 1/4, 3/4, 1/8, ...), so the first k views of the largest
set are evenly spread around the object and each smaller set is a prefix of each larger
one (1 view; 2 opposite; 4 at 90 deg; 8 at 45 deg). Each view comes with its ground-truth
`cam_T_obj` (what a calibration board would give), ground-truth visible mask and the board
plane fitted around the mask as for the queries (stream `[seed, 4]`), which gives the
model's support normal; the card carries the object's discrete symmetries, given at teach
time. Both estimators get the same query inputs: frame, mask and board plane. Per object and method
(`fuzzy`, `reference.<k>`) the JSON has the CAD-mode fields plus `auc_adds`, and
`adds_01d_pct` / `auc_adds` use ADD(-S) as paper 003 does: ADD-S for an object with
symmetries (all preset objects: the intersection, cube, pyramid, cylinder, cone), ADD for
one without (`objects.<obj>.adds_metric` says which). `auc_adds` is the area under the
ADD(-S) recall curve over thresholds [0, 0.1 d] divided by 0.1 d, in percent.

Over 500 lines on purpose: the CAD and reference modes share the frame scoring and the JSON
layout, which must stay one definition for the figures to be comparable.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import statistics
import time
from pathlib import Path
from typing import Annotated, Any

import cv2
import numpy as np
import numpy.typing as npt
import typer
from rich.console import Console
from rich.table import Table

console = Console()

METHODS = ("fuzzy", "full")
MODES = ("cad", "reference")
DEFAULT_REFS = (1, 2, 4, 8)
REF_ELEVATION_DEG = 52.5  # the turntable orbit's mean elevation (drivers.sim.presets)


def register(app: typer.Typer) -> None:
    app.command("pose")(bench_pose)


def board_plane(
    depth_m: npt.NDArray[np.float32],
    intrinsics: Any,
    mask: npt.NDArray[np.bool_],
    rng: np.random.Generator,
    threshold_m: float = 0.003,
) -> Any:
    """The plane the object stands on, from the depth around it: the pixels of the mask's
    box grown by its own size on every side, minus the mask dilated by a quarter of the box,
    fitted by RANSAC and refitted by least squares (n toward the camera)."""
    from perception.frames import backproject
    from perception.planes import ransac_plane

    ys, xs = np.nonzero(mask)
    h, w = mask.shape
    bh, bw = int(ys.max() - ys.min() + 1), int(xs.max() - xs.min() + 1)
    region = np.zeros_like(mask)
    region[
        max(0, int(ys.min()) - bh) : min(h, int(ys.max()) + bh + 1),
        max(0, int(xs.min()) - bw) : min(w, int(xs.max()) + bw + 1),
    ] = True
    k = max(3, (max(bh, bw) // 4) | 1)
    grown = cv2.dilate(mask.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
    pts, _ = backproject(depth_m, intrinsics, region & ~grown)
    plane, _ = ransac_plane(pts, threshold_m, rng, iterations=200)
    return plane


def _label(
    est: npt.NDArray[np.float64],
    gt: npt.NDArray[np.float64],
    syms: npt.NDArray[np.float64],
    pts: npt.NDArray[np.float64],
    limit_m: float,
) -> int | None:
    from perception.metrics import add

    errs = [add(est, gt @ S, pts) for S in syms]
    i = int(np.argmin(errs))
    return i if errs[i] <= limit_m else None


def _same_class(rel: npt.NDArray[np.float64], axes: list[npt.NDArray[np.float64]]) -> bool:
    """Is the object-frame transform `rel` the identity or a turn about one of `axes`?"""
    if np.allclose(rel, np.eye(4), atol=1e-6):
        return True
    return any(np.allclose(rel[:3, :3] @ a, a, atol=1e-6) for a in axes)


def count_flips(labels: list[int | None], model: Any) -> int:
    """Flips in a sequence of symmetry labels (see the module docstring)."""
    syms = np.asarray(model.symmetries, dtype=np.float64)
    axes = [
        np.asarray(c["axis"], dtype=np.float64) / np.linalg.norm(c["axis"])
        for c in model.symmetries_continuous
    ]
    flips = 0
    for a, b in itertools.pairwise(labels):
        if a is None or b is None or a == b:
            continue
        if not _same_class(np.linalg.inv(syms[a]) @ syms[b], axes):
            flips += 1
    return flips


def _finite_mean(errors: npt.NDArray[np.float64]) -> float:
    """Mean of the finite errors (those of estimates with a pose); NaN when there are none."""
    e = errors[np.isfinite(errors)]
    return float(e.mean()) if len(e) else float("nan")


def _check_args(preset: str, clock: str) -> None:
    if preset not in ("turntable", "shapes"):
        raise typer.BadParameter(f"preset {preset!r}: expected turntable or shapes")
    if clock not in ("wall", "cpu"):
        raise typer.BadParameter(f"clock {clock!r}: expected wall or cpu")


def _new_rows(methods: Any) -> dict[str, dict[str, list[Any]]]:
    return {m: {"add": [], "adds": [], "ms": [], "hyp": [], "labels": []} for m in methods}


def _score_frame(
    estimators: dict[str, Any],
    rows: dict[str, dict[str, list[Any]]],
    sim: Any,
    target: Any,
    model: Any,
    pts: npt.NDArray[np.float64],
    intr: Any,
    plane_rng: np.random.Generator,
    clock: str,
) -> None:
    """Run every estimator of `rows` on one frame (GT mask, the board plane fitted from
    depth) and append its errors, time, hypotheses and symmetry label."""
    from perception.metrics import add, adds
    from perception.symmetry import canonical_pose

    limit = 0.1 * model.diameter_m
    mask = target.mask_visib
    plane = board_plane(sim.rgbd.depth_m, intr, mask, plane_rng)
    gt, _ = canonical_pose(target.cam_T_obj, model.symmetries)
    for m, r in rows.items():
        cpu0 = time.process_time()
        est = estimators[m].estimate(sim.rgbd, mask, plane)
        cpu_ms = (time.process_time() - cpu0) * 1e3
        T = est.cam_T_obj
        r["add"].append(np.inf if T is None else add(T, gt, pts))
        r["adds"].append(np.inf if T is None else adds(T, gt, pts))
        r["ms"].append(est.ms if clock == "wall" else cpu_ms)
        r["hyp"].append(est.n_hypotheses)
        r["labels"].append(None if T is None else _label(T, gt, model.symmetries, pts, limit))


def run_pose_bench(
    preset: str,
    frames: int,
    seed: int,
    camera: str = "d435",
    scale: float = 1.0,
    clock: str = "wall",
    mode: str = "cad",
    refs: tuple[int, ...] = DEFAULT_REFS,
) -> dict[str, Any]:
    """Render the preset's frames, run both estimators on each, and gather the metrics.

    `clock`: "wall" reports each estimate's own wall time (`PoseEstimate.ms`); "cpu" the
    CPU time of this process over the call, which on a shared machine does not count the
    time other processes held the cores (the estimators are single-threaded by default).
    `mode`: "cad" (fuzzy vs full search) or "reference" (fuzzy vs reference models from
    each k in `refs` reference views; see the module docstring).
    """
    if mode not in MODES:
        raise typer.BadParameter(f"mode {mode!r}: expected cad or reference")
    if mode == "reference":
        return run_reference_bench(preset, frames, seed, refs, camera, scale, clock)
    from drivers.sim.presets import GroupScenes, preset_groups
    from drivers.sim.render import render
    from perception.camera_presets import camera_preset
    from perception.pose import FullSearchEstimator, FuzzyOrientedEstimator, ModelIndex

    _check_args(preset, clock)
    rng = np.random.default_rng(seed)
    # Separate streams, so the rendered frames match every other bench with this seed.
    plane_rng = np.random.default_rng([seed, 1])
    points_rng = np.random.default_rng([seed, 2])
    intr = camera_preset(camera)
    if scale != 1.0:
        intr = intr.scaled(scale)
    objects: dict[str, Any] = {}
    for group in preset_groups(preset, frames, rng):
        scenes = GroupScenes(group, intr)
        estimators: dict[str, Any] = {}
        rows = _new_rows(METHODS)
        model = None
        pts = np.zeros((0, 3))
        for fs in group.frames:
            scene = scenes.scene_for(fs)
            sim = render(scene, fs.world_T_cam, intr, rng, lighting=fs.lighting)
            if not sim.targets or sim.targets[0].px_count_valid < 30:
                for m in METHODS:
                    rows[m]["labels"].append(None)
                continue
            target = sim.targets[0]
            if model is None:
                model = scene.targets[target.target_index].model
                index = ModelIndex(model)
                estimators = {
                    "fuzzy": FuzzyOrientedEstimator(model, index=index),
                    "full": FullSearchEstimator(model, index=index),
                }
                pts = model.sample_points(2000, points_rng)
            _score_frame(estimators, rows, sim, target, model, pts, intr, plane_rng, clock)
        if model is None:
            continue
        limit = 0.1 * model.diameter_m
        entry: dict[str, Any] = {}
        for m in METHODS:
            r = rows[m]
            a, s = np.asarray(r["add"]), np.asarray(r["adds"])
            entry[m] = {
                "add_mean_m": _finite_mean(a),
                "adds_mean_m": _finite_mean(s),
                "add_01d_pct": float(100.0 * np.mean(a <= limit)),
                "adds_01d_pct": float(100.0 * np.mean(s <= limit)),
                "ms_median": float(statistics.median(r["ms"])),
                "hypotheses": int(round(statistics.median(r["hyp"]))),
                "flips": count_flips(r["labels"], model),
            }
        entry["speedup"] = entry["full"]["ms_median"] / max(entry["fuzzy"]["ms_median"], 1e-9)
        objects[group.group] = entry
    return {"preset": preset, "frames": frames, "seed": seed, "objects": objects}


def van_der_corput(n: int) -> npt.NDArray[np.float64]:
    """The first `n` terms of the base-2 van der Corput sequence: 0, 1/2, 1/4, 3/4, ..."""
    out = np.zeros(n)
    for i in range(n):
        k, f, x = i, 0.5, 0.0
        while k:
            x += f * (k & 1)
            k >>= 1
            f *= 0.5
        out[i] = x
    return out


def reference_cameras(n: int, rng: np.random.Generator) -> list[Any]:
    """`n` reference camera poses (world_T_cam) and lightings around the tabletop object,
    spread so that every prefix is evenly spaced (see the module docstring)."""
    from drivers.sim.presets import orbit_camera
    from drivers.sim.render import Lighting

    phase = float(rng.uniform(0.0, 2.0 * np.pi))
    el = np.deg2rad(REF_ELEVATION_DEG)
    out = []
    for f in van_der_corput(n):
        pose = orbit_camera(float(rng.uniform(0.40, 0.50)), el, phase + 2.0 * np.pi * f)
        out.append((pose, Lighting.random(rng)))
    return out


def auc_percent(errors_m: npt.ArrayLike, diameter_m: float, steps: int = 100) -> float:
    """Area under the recall curve over thresholds [0, 0.1 d], over 0.1 d, in percent."""
    e = np.asarray(errors_m, dtype=np.float64)
    if len(e) == 0:
        return 0.0
    thr = np.linspace(0.0, 0.1 * diameter_m, steps + 1)
    recall = (e[None, :] <= thr[:, None]).mean(axis=1)
    return float(100.0 * np.trapezoid(recall, thr) / (0.1 * diameter_m))


def run_reference_bench(
    preset: str,
    frames: int,
    seed: int,
    refs: tuple[int, ...] = DEFAULT_REFS,
    camera: str = "d435",
    scale: float = 1.0,
    clock: str = "wall",
) -> dict[str, Any]:
    """The fuzzy CAD-model estimator beside reference-model estimators built from k
    reference views for each k in `refs`, on the same query frames (module docstring)."""
    from drivers.sim.presets import GroupScenes, preset_groups
    from drivers.sim.render import render
    from perception.camera_presets import camera_preset
    from perception.pose import (
        FuzzyOrientedEstimator,
        ReferenceEstimator,
        ReferenceModel,
        ReferenceView,
    )

    _check_args(preset, clock)
    ks = tuple(sorted(set(int(k) for k in refs)))
    if not ks or ks[0] < 1:
        raise typer.BadParameter(f"refs {refs!r}: expected positive reference counts")
    rng = np.random.default_rng(seed)
    plane_rng = np.random.default_rng([seed, 1])
    points_rng = np.random.default_rng([seed, 2])
    ref_rng = np.random.default_rng([seed, 3])
    ref_plane_rng = np.random.default_rng([seed, 4])
    intr = camera_preset(camera)
    if scale != 1.0:
        intr = intr.scaled(scale)
    methods = ["fuzzy", *[f"reference.{k}" for k in ks]]
    objects: dict[str, Any] = {}
    for group in preset_groups(preset, frames, rng):
        scenes = GroupScenes(group, intr)
        # Reference views first, from their own stream: the queries' draws stay as in
        # the CAD mode, so both modes see the same query frames.
        ref_views = []
        for i, (world_T_cam, lighting) in enumerate(reference_cameras(max(ks), ref_rng)):
            sim = render(
                scenes.scene_for(group.frames[0]), world_T_cam, intr, ref_rng, lighting=lighting
            )
            if not sim.targets or sim.targets[0].px_count_valid < 30:
                continue
            tg = sim.targets[0]
            ref_plane = board_plane(sim.rgbd.depth_m, intr, tg.mask_visib, ref_plane_rng)
            ref_views.append(
                ReferenceView(sim.rgbd, tg.mask_visib, tg.cam_T_obj, f"ref {i}", ref_plane)
            )
        rows = _new_rows(methods)
        estimators: dict[str, Any] = {}
        model = None
        pts = np.zeros((0, 3))
        for fs in group.frames:
            scene = scenes.scene_for(fs)
            sim = render(scene, fs.world_T_cam, intr, rng, lighting=fs.lighting)
            if not sim.targets or sim.targets[0].px_count_valid < 30:
                for m in methods:
                    rows[m]["labels"].append(None)
                continue
            target = sim.targets[0]
            if model is None:
                model = scene.targets[target.target_index].model
                estimators = {"fuzzy": FuzzyOrientedEstimator(model)}
                for k in ks:
                    ref = ReferenceModel.from_views(
                        ref_views[:k], name=group.group, symmetries=model.symmetries
                    )
                    estimators[f"reference.{k}"] = ReferenceEstimator(ref)
                pts = model.sample_points(2000, points_rng)
            _score_frame(estimators, rows, sim, target, model, pts, intr, plane_rng, clock)
        if model is None:
            continue
        symmetric = len(model.symmetries) > 1 or bool(model.symmetries_continuous)
        limit = 0.1 * model.diameter_m
        entry: dict[str, Any] = {"adds_metric": "ADD-S" if symmetric else "ADD"}
        reference: dict[str, Any] = {}
        for m in methods:
            r = rows[m]
            a, s = np.asarray(r["add"]), np.asarray(r["adds"])
            e = s if symmetric else a  # ADD(-S), paper 003 §4.2
            stats = {
                "add_mean_m": _finite_mean(a),
                "adds_mean_m": _finite_mean(s),
                "add_01d_pct": float(100.0 * np.mean(a <= limit)),
                "adds_01d_pct": float(100.0 * np.mean(e <= limit)),
                "auc_adds": auc_percent(e, model.diameter_m),
                "ms_median": float(statistics.median(r["ms"])),
                "hypotheses": int(round(statistics.median(r["hyp"]))),
                "flips": count_flips(r["labels"], model),
            }
            if m == "fuzzy":
                entry["fuzzy"] = stats
            else:
                reference[m.split(".", 1)[1]] = stats
        entry["reference"] = reference
        entry["reference_views"] = len(ref_views)
        objects[group.group] = entry
    return {
        "preset": preset,
        "frames": frames,
        "seed": seed,
        "mode": "reference",
        "refs": list(ks),
        "objects": objects,
    }


def _print_reference_tables(result: dict[str, Any], clock: str = "wall") -> None:
    t = Table(
        title=f"Paper 003 Tables 1-2 layout: ADD(-S) recall at 0.1 d (%), AUC (%), "
        f"median ms ({clock} clock)"
    )
    for col in ("Object", "Method", "CAD model", "Refs", "ADD(-S)-0.1d", "AUC", "ms"):
        t.add_column(col, justify="left" if col in ("Object", "Method") else "right")
    for o, entry in result["objects"].items():
        rows = [("fuzzy", "yes", "-", entry["fuzzy"])]
        rows += [("reference", "no", k, e) for k, e in entry["reference"].items()]
        for i, (name, cad, k, e) in enumerate(rows):
            t.add_row(
                o if i == 0 else "",
                name,
                cad,
                k,
                f"{e['adds_01d_pct']:.1f}",
                f"{e['auc_adds']:.1f}",
                f"{e['ms_median']:.1f}",
            )
    console.print(t)


def _one_blas_thread() -> contextlib.AbstractContextManager[Any]:
    """Limit BLAS to one thread while benchmarking, when threadpoolctl is installed.

    The renderer's large matrix products wake OpenBLAS's worker threads, which then spin
    for about 0.1 s and take the second core from the estimate timed right after; the
    estimators' own products are too small to use them.
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return contextlib.nullcontext()
    limits: contextlib.AbstractContextManager[Any] = threadpool_limits(limits=1, user_api="blas")
    return limits


def _print_tables(result: dict[str, Any], clock: str = "wall") -> None:
    objects = result["objects"]
    names = {"fuzzy": "Ours", "full": "Full search"}
    if "intersection" in objects:
        t1 = Table(title="Table 1. Rebar intersection, recall (%)")
        t1.add_column("Method")
        t1.add_column("ADD-0.1d", justify="right")
        t1.add_column("ADD-S-0.1d", justify="right")
        for m in ("full", "fuzzy"):
            e = objects["intersection"][m]
            t1.add_row(names[m], f"{e['add_01d_pct']:.2f}", f"{e['adds_01d_pct']:.2f}")
        console.print(t1)
    shapes = [o for o in objects if o != "intersection"]
    if shapes:
        t2 = Table(
            title="Table 2. Symmetric objects (Ours: fuzzy-oriented; Full search: 252 hypotheses)"
        )
        for col in ("Object", "Method", "FPS", "ADD", "ADD-S", "ADD-0.1d", "ADD-S-0.1d"):
            t2.add_column(col, justify="left" if col in ("Object", "Method") else "right")
        for o in shapes:
            for i, m in enumerate(("full", "fuzzy")):
                e = objects[o][m]
                t2.add_row(
                    o.capitalize() if i == 0 else "",
                    names[m],
                    f"{1000.0 / max(e['ms_median'], 1e-9):.1f}",  # FPS of the pose stage
                    f"{e['add_mean_m']:.6f}",
                    f"{e['adds_mean_m']:.6f}",
                    f"{e['add_01d_pct']:.2f}",
                    f"{e['adds_01d_pct']:.2f}",
                )
        console.print(t2)
    t3 = Table(title=f"Speed ({clock} clock, median ms per object) and stability (flips)")
    for col in ("Object", "Method", "ms", "hypotheses", "flips", "speedup"):
        t3.add_column(col, justify="left" if col in ("Object", "Method") else "right")
    for o, entry in objects.items():
        for i, m in enumerate(("full", "fuzzy")):
            e = entry[m]
            t3.add_row(
                o if i == 0 else "",
                m,
                f"{e['ms_median']:.1f}",
                str(e["hypotheses"]),
                str(e["flips"]),
                f"{entry['speedup']:.1f}x" if m == "fuzzy" else "",
            )
    console.print(t3)


def bench_pose(
    preset: Annotated[str, typer.Option(help="turntable or shapes")] = "turntable",
    frames: Annotated[int, typer.Option(min=1, help="frames per object (one orbit)")] = 50,
    seed: Annotated[int, typer.Option()] = 0,
    camera: Annotated[str, typer.Option(help="camera preset")] = "d435",
    scale: Annotated[float, typer.Option(min=0.1, max=1.0, help="resolution factor")] = 1.0,
    clock: Annotated[
        str, typer.Option(help="wall, or cpu: process CPU time (steadier on a shared machine)")
    ] = "wall",
    json_out: Annotated[
        Path | None, typer.Option("--json", help="write the JSON result here")
    ] = None,
    mode: Annotated[
        str, typer.Option(help="cad: fuzzy vs full search; reference: fuzzy vs reference models")
    ] = "cad",
    refs: Annotated[
        str, typer.Option(help="reference-view counts for --mode reference, e.g. 1,2,4,8")
    ] = "1,2,4,8",
) -> None:
    """6-DoF pose: fuzzy-oriented vs full search (ADD, ADD-S, recall at 0.1 d, time,
    flips), or with --mode reference the fuzzy CAD-model estimator vs model-free reference
    models from k posed views (ADD(-S) recall at 0.1 d, AUC, time)."""
    try:
        ks = tuple(int(k) for k in refs.split(",") if k.strip())
    except ValueError:
        raise typer.BadParameter(f"--refs {refs!r}: expected comma-separated integers") from None
    if not ks or min(ks) < 1:
        raise typer.BadParameter(f"--refs {refs!r}: expected positive integers")
    with _one_blas_thread():
        result = run_pose_bench(preset, frames, seed, camera, scale, clock, mode, ks)
    if mode == "reference":
        _print_reference_tables(result, clock)
    else:
        _print_tables(result, clock)
    if json_out is not None:
        json_out.write_text(json.dumps(result, indent=2) + "\n")
        console.print(f"wrote {json_out}")
