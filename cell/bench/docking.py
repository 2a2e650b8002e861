"""Paper 004 docking benchmark, per frame: SC-RANSAC on semantic keypoints against the five
dense-cloud RANSAC baselines (Table 1-3), scored against the ground-truth front plane.

`run_docking_methods` does one frame given its detections; `summarise` folds many frames
into the per-method entries of the `rebar-cell bench docking` JSON (issue 4). `bench_docking`
is the CLI: frames from the simulator presets, detections from the perception front end
(semantic layer + GridDetector), every method on the same frames.

Errors are in the camera frame: the angle between the estimated and the true normal, and
|d_est - d_gt| (both planes oriented toward the camera, DESIGN §3). A method succeeds on a
frame when the angle is <= 5 deg and the distance error <= 30 mm.
"""

from __future__ import annotations

import copy
import math
import statistics
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import numpy.typing as npt
import typer

from perception.detection_types import Detection
from perception.docking.errors import DockingError
from perception.docking.keypoints import keypoints
from perception.docking.sc_ransac import (
    DEFAULT_THRESHOLD_M,
    SCRansacParams,
    SCRansacResult,
    sc_ransac,
    sc_ransac_reference,
)
from perception.frames import RGBDFrame
from perception.plane_fitting import BASELINES, PlaneFitError, downsample
from perception.planes import Plane
from rebar_common.errors import CellError

SUCCESS_ANGLE_DEG = 5.0
SUCCESS_DISTANCE_MM = 30.0
#: Method names in the order of paper 004 Table 1.
METHODS = ("sc_ransac", "ransac", "mlesac", "magsac_pp", "lo_ransac", "napsac")


def as_plane(plane: Plane | tuple[npt.ArrayLike, float]) -> Plane:
    """A Plane, or the simulator's `planes_cam[...]` (n, d) pair, as a Plane."""
    if isinstance(plane, Plane):
        return Plane.make(plane.n, plane.d)
    n, d = plane
    return Plane.make(n, float(d))


def plane_errors(est: Plane, gt: Plane) -> dict[str, Any]:
    angle_deg = math.degrees(est.angle_to(gt))
    dist_mm = abs(est.d - gt.d) * 1000.0
    return {
        "angle_err_deg": angle_deg,
        "dist_err_mm": dist_mm,
        "success": angle_deg <= SUCCESS_ANGLE_DEG and dist_mm <= SUCCESS_DISTANCE_MM,
    }


def _failed(reason: str, ms: float) -> dict[str, Any]:
    return {
        "ok": False,
        "reason": reason,
        "success": False,
        "angle_err_deg": None,
        "dist_err_mm": None,
        "ms": ms,
    }


def detections_from_targets(
    targets: Sequence[Any],
    fx: float,
    bar_diameter_m: float,
    box_bar_diameters: float = 6.0,
    min_visib_fract: float = 0.5,
) -> list[Detection]:
    """Ground-truth detections from simulator targets (`SimFrame.targets`): a square box of
    `box_bar_diameters` bar diameters around each visible crossing's `center_px`. For tests
    and for benchmarking the docking stage without the detector."""
    out = []
    for tg in targets:
        if tg.visib_fract < min_visib_fract:
            continue
        z = float(tg.cam_T_obj[2, 3])
        if z <= 0:
            continue
        half = 0.5 * box_bar_diameters * bar_diameter_m * fx / z
        u, v = tg.center_px
        out.append(Detection((u - half, v - half, 2 * half, 2 * half), 1.0, (float(u), float(v))))
    return out


def run_docking_methods(
    frame: RGBDFrame,
    detections: list[Detection],
    bar_diameter_m: float,
    gt_plane: Plane | tuple[npt.ArrayLike, float],
    rng: np.random.Generator,
    threshold_m: float = DEFAULT_THRESHOLD_M,
    voxel_m: float | None = 0.01,
    max_points: int | None = 20000,
    max_depth_m: float | None = None,
    run_reference: bool = True,
    methods: Sequence[str] = METHODS,
    sc_params: SCRansacParams | None = None,
) -> dict[str, Any]:
    """Every method on one frame, scored against `gt_plane` (camera frame).

    SC-RANSAC runs on the keypoints of `detections` (paper 004 §2.1.3), fast and, with
    `run_reference`, the reference loop too (both timed; whether they selected the same
    inlier set is reported). The baselines run on the frame's whole valid depth cloud
    (optionally cut at `max_depth_m`), downsampled once with `voxel_m` and `max_points`
    (`perception.plane_fitting.downsample`), all with the same threshold delta. Each method
    gets its own generator spawned from `rng`, so adding or dropping a method leaves the
    others' draws alone. `sc_params`: SC-RANSAC's other tunables (default: the paper's);
    its delta is replaced by `threshold_m`, the one threshold of every method.

    Returns {"n_detections", "n_keypoints", "keypoints_ms", "cloud": {...},
    "methods": {name: {"ok", "success", "angle_err_deg", "dist_err_mm", "ms", ...}},
    "sc_ransac_reference": {... "same_selection"} or None, "speedup_vs_reference"}.
    """
    gt = as_plane(gt_plane)
    params = replace(sc_params or SCRansacParams(), threshold_m=threshold_m)
    unknown = [m for m in methods if m != "sc_ransac" and m not in BASELINES]
    if unknown:
        raise ValueError(f"unknown methods {unknown}: expected some of {list(METHODS)}")
    streams = dict(zip(METHODS, rng.spawn(len(METHODS)), strict=True))
    out: dict[str, Any] = {"n_detections": len(detections)}
    results: dict[str, dict[str, Any]] = {}

    t0 = time.perf_counter()
    kps = keypoints(frame, detections, bar_diameter_m)
    out["keypoints_ms"] = (time.perf_counter() - t0) * 1e3
    out["n_keypoints"] = len(kps)
    out["dropped_detections"] = len(kps.dropped)
    fast: SCRansacResult | None = None
    ref: SCRansacResult | None = None
    out["sc_ransac_reference"] = None
    out["speedup_vs_reference"] = None
    if "sc_ransac" in methods:
        # The reference replays the fast run's generator state, so in the sampled mode (more
        # keypoints than the exhaustive limit) both score exactly the same triples.
        ref_rng = copy.deepcopy(streams["sc_ransac"])
        t0 = time.perf_counter()
        try:
            fast = sc_ransac(kps.points, frame.intrinsics, params, rng=streams["sc_ransac"])
            ms = (time.perf_counter() - t0) * 1e3
            results["sc_ransac"] = {
                "ok": True,
                "ms": ms,
                **plane_errors(fast.plane, gt),
                "n_inliers": int(fast.inliers.sum()),
                "s_cop": fast.s_cop,
                "s_ort": fast.s_ort,
                "s_cov": fast.s_cov,
                "mode": fast.diagnostics["mode"],
            }
        except DockingError as e:
            results["sc_ransac"] = _failed(str(e), (time.perf_counter() - t0) * 1e3)
        if run_reference:
            t0 = time.perf_counter()
            try:
                ref = sc_ransac_reference(kps.points, frame.intrinsics, params, rng=ref_rng)
                ms_ref = (time.perf_counter() - t0) * 1e3
                same = fast is not None and bool(
                    fast.hypothesis_index == ref.hypothesis_index
                    and np.array_equal(fast.inliers, ref.inliers)
                )
                out["sc_ransac_reference"] = {
                    "ok": True,
                    "ms": ms_ref,
                    **plane_errors(ref.plane, gt),
                    "same_selection": same,
                }
                if fast is not None and results["sc_ransac"]["ms"] > 0:
                    out["speedup_vs_reference"] = ms_ref / results["sc_ransac"]["ms"]
            except DockingError as e:
                failed = _failed(str(e), (time.perf_counter() - t0) * 1e3)
                # Both failing on the same frame is the same (non-)selection.
                failed["same_selection"] = fast is None
                out["sc_ransac_reference"] = failed

    baselines = [m for m in methods if m in BASELINES]
    if baselines:
        t0 = time.perf_counter()
        cloud, _ = frame.points()
        n_raw = len(cloud)
        if max_depth_m is not None:
            cloud = cloud[cloud[:, 2] <= max_depth_m]
        cloud = downsample(cloud, voxel_m=voxel_m, max_points=max_points)
        out["cloud"] = {
            "n_points_raw": n_raw,
            "n_points": len(cloud),
            "voxel_m": voxel_m,
            "max_points": max_points,
            "max_depth_m": max_depth_m,
            "downsample_ms": (time.perf_counter() - t0) * 1e3,
        }
        for name in baselines:
            t0 = time.perf_counter()
            try:
                fit = BASELINES[name](cloud, threshold_m, streams[name])
                results[name] = {
                    "ok": True,
                    "ms": (time.perf_counter() - t0) * 1e3,
                    **plane_errors(fit.plane, gt),
                    "n_inliers": int(fit.inliers.sum()),
                    "iterations": fit.iterations,
                }
            except (PlaneFitError, CellError) as e:
                results[name] = _failed(str(e), (time.perf_counter() - t0) * 1e3)
    out["methods"] = results
    return out


def summarise(frames: Sequence[dict[str, Any]], methods: Sequence[str] = METHODS) -> dict[str, Any]:
    """Per-method entries over frames of `run_docking_methods`: success_rate, mean and std
    of the errors on the method's successes, median time; plus the reference comparison
    (same-selection rate over the frames where it ran, and total reference time over total
    fast time)."""
    out: dict[str, Any] = {}
    for name in methods:
        rows = [f["methods"][name] for f in frames if name in f.get("methods", {})]
        ok = [r for r in rows if r["success"]]
        ang = [r["angle_err_deg"] for r in ok]
        dist = [r["dist_err_mm"] for r in ok]
        out[name] = {
            "success_rate": len(ok) / len(rows) if rows else None,
            "angle_err_deg_mean": statistics.fmean(ang) if ang else None,
            "angle_err_deg_std": statistics.pstdev(ang) if ang else None,
            "dist_err_mm_mean": statistics.fmean(dist) if dist else None,
            "dist_err_mm_std": statistics.pstdev(dist) if dist else None,
            "ms_median": statistics.median([r["ms"] for r in rows]) if rows else None,
            "frames": len(rows),
        }
    refs = [(f, f["sc_ransac_reference"]) for f in frames if f.get("sc_ransac_reference")]
    if refs:
        fast_ms = sum(f["methods"]["sc_ransac"]["ms"] for f, _ in refs)
        ref_ms = sum(r["ms"] for _, r in refs)
        out["sc_ransac_speedup_vs_reference"] = ref_ms / fast_ms if fast_ms > 0 else None
        out["sc_ransac_same_selection_rate"] = sum(
            bool(r["same_selection"]) for _, r in refs
        ) / len(refs)
    else:
        out["sc_ransac_speedup_vs_reference"] = None
        out["sc_ransac_same_selection_rate"] = None
    return out


def synthetic_keypoints(
    rng: np.random.Generator, n: int, z_m: float = 1.0
) -> npt.NDArray[np.float64]:
    """About `n` keypoints like a docking frame's: ~80 % on a tilted front-layer grid
    (1.5 mm noise), the rest on a back layer 0.2 m behind, shuffled."""
    n_front = max(3, round(0.8 * n))
    cols = max(2, round(math.sqrt(n_front * 4 / 3)))
    rows = max(2, math.ceil(n_front / cols))
    gx = (np.arange(cols) - (cols - 1) / 2) * 0.15
    gy = (np.arange(rows) - (rows - 1) / 2) * 0.15
    yaw = float(rng.uniform(-0.3, 0.3))
    u = np.array([math.cos(yaw), 0.0, -math.sin(yaw)])
    front = np.array([[0.0, 0.0, z_m] + a * u + [0.0, b, 0.0] for a in gx for b in gy])[:n_front]
    back = np.column_stack(
        [
            rng.uniform(-0.5, 0.5, n - n_front),
            rng.uniform(-0.35, 0.35, n - n_front),
            np.full(n - n_front, z_m + 0.2),
        ]
    )
    pts = np.vstack([front, back]) + rng.normal(0.0, 0.0015, (n, 3))
    return pts[rng.permutation(n)]


def sc_ransac_timing(
    ns: Sequence[int] = (20, 40, 60),
    repeats: int = 15,
    reference_repeats: int = 1,
    seed: int = 0,
    camera: str = "d435",
    sc_params: SCRansacParams | None = None,
) -> dict[str, Any]:
    """Median wall time of `sc_ransac` and `sc_ransac_reference` on synthetic keypoint sets
    of each size (the speed target of issue 4), and whether they selected the same plane."""
    from perception.camera_presets import camera_preset

    intr = camera_preset(camera)
    rng = np.random.default_rng(seed)
    out: dict[str, Any] = {"seed": seed, "camera": camera, "sizes": {}}
    for n in ns:
        pts = synthetic_keypoints(rng, n)
        fast_ms, ref_ms = [], []
        params = sc_params or SCRansacParams()
        for _ in range(repeats):
            t0 = time.perf_counter()
            fast = sc_ransac(pts, intr, params, rng=np.random.default_rng(seed))
            fast_ms.append((time.perf_counter() - t0) * 1e3)
        for _ in range(reference_repeats):
            t0 = time.perf_counter()
            ref = sc_ransac_reference(pts, intr, params, rng=np.random.default_rng(seed))
            ref_ms.append((time.perf_counter() - t0) * 1e3)
        f, r = statistics.median(fast_ms), statistics.median(ref_ms)
        out["sizes"][str(n)] = {
            "fast_ms_median": f,
            "fast_ms_min": min(fast_ms),
            "reference_ms_median": r,
            "speedup": r / f,
            "same_selection": bool(
                fast.hypothesis_index == ref.hypothesis_index
                and np.array_equal(fast.inliers, ref.inliers)
            ),
            "n_hypotheses": fast.diagnostics["n_hypotheses"],
            "n_distinct_sets": fast.diagnostics["n_distinct_sets"],
        }
    return out


# -- the CLI ------------------------------------------------------------------------------

#: SC-RANSAC settings of the bench and the service: every triple up to 30 keypoints, above
#: that 3000 distinct triples drawn from the generator. Exhaustive C(60, 3) = 34220 triples
#: cost ~65 ms here; the sampled mode picked the exhaustive inlier set in 30 of 30 seeded
#: trials and meets the 10 ms budget.
PRODUCTION_SC_PARAMS = SCRansacParams(max_exhaustive_n=30, max_hypotheses=3000)
PRESET_GROUPS = {
    "viewpoint": ("viewpoint",),
    "diameter": ("diameter",),
    "occlusion": ("occlusion",),
    "all": ("viewpoint", "diameter", "occlusion"),
}


def register(app: Any) -> None:
    app.command("docking")(bench_docking)


def run_docking_bench(
    preset: str,
    frames: int,
    seed: int,
    baseline_max_depth_m: float | None = 1.5,
    reference_every: int = 1,
    exhaustive: bool = False,
    camera: str = "d435",
) -> dict[str, Any]:
    """The paper 004 protocol on simulated frames; see the module docstring."""
    from cell.bench.detect import _frames
    from perception.pipeline import Perception

    if preset not in PRESET_GROUPS:
        raise ValueError(f"--preset {preset!r}: expected one of {', '.join(PRESET_GROUPS)}")
    rng = np.random.default_rng(seed)
    pipe = Perception()
    sc_params = SCRansacParams() if exhaustive else PRODUCTION_SC_PARAMS
    per_group: dict[str, list[dict[str, Any]]] = {}
    all_frames: list[dict[str, Any]] = []
    k = 0
    for name in PRESET_GROUPS[preset]:
        for group, _, sim in _frames(name, frames, seed, camera):
            result = pipe.run(sim.rgbd)
            dets = [i.detection for i in result.intersections]
            bar_d = result.bar_diameter_m or 0.01
            n, d = sim.planes_cam["front"]
            if not dets:
                row = {
                    "n_detections": 0,
                    "methods": {m: _failed("no detections", 0.0) for m in METHODS},
                    "sc_ransac_reference": None,
                }
            else:
                row = run_docking_methods(
                    sim.rgbd,
                    dets,
                    bar_d,
                    (n, d),
                    rng,
                    max_depth_m=baseline_max_depth_m,
                    run_reference=(k % reference_every == 0),
                    sc_params=sc_params,
                )
            per_group.setdefault(group, []).append(row)
            all_frames.append(row)
            k += 1
    presets = {
        g: {m: v for m, v in summarise(rows).items() if m in METHODS}
        for g, rows in per_group.items()
    }
    overall = summarise(all_frames)
    n_kp = [f.get("n_keypoints", 0) for f in all_frames]
    return {
        "frames_per_preset": frames,
        "seed": seed,
        "success_criterion": {"angle_deg": SUCCESS_ANGLE_DEG, "distance_mm": SUCCESS_DISTANCE_MM},
        "presets": presets,
        "sc_ransac_speedup_vs_reference": overall["sc_ransac_speedup_vs_reference"],
        "sc_ransac_same_selection_rate": overall["sc_ransac_same_selection_rate"],
        "sc_ransac_settings": {
            "max_exhaustive_n": sc_params.max_exhaustive_n,
            "max_hypotheses": sc_params.max_hypotheses,
        },
        "keypoints_per_frame": {"median": float(np.median(n_kp)), "max": int(max(n_kp))},
        "baseline_cloud": {
            "max_depth_m": baseline_max_depth_m,
            "voxel_m": 0.01,
            "max_points": 20000,
        },
        # The scenes hold fewer keypoints than the 60 of the speed target: docking-like
        # synthetic sets of 20, 40 and 60 keypoints are timed with the same settings too.
        "sc_ransac_timing_synthetic": sc_ransac_timing(
            (20, 40, 60), repeats=9, seed=seed, camera=camera, sc_params=sc_params
        ),
    }


def bench_docking(
    preset: Annotated[str, typer.Option(help="viewpoint | diameter | occlusion | all")] = "all",
    frames: Annotated[int, typer.Option(min=1, help="frames per scene group")] = 5,
    seed: Annotated[int, typer.Option()] = 0,
    baseline_max_depth_m: Annotated[
        float, typer.Option(help="passthrough cut of the baselines' cloud (0: none)")
    ] = 1.5,
    reference_every: Annotated[
        int, typer.Option(min=1, help="run the reference loop on every k-th frame")
    ] = 1,
    exhaustive: Annotated[
        bool, typer.Option(help="all C(n,3) triples up to 60 keypoints (paper-literal)")
    ] = False,
    json_out: Annotated[
        Path | None, typer.Option("--json", help="write the JSON result here")
    ] = None,
) -> None:
    """Docking plane: SC-RANSAC on semantic keypoints vs five dense-cloud baselines."""
    import json

    from rich.console import Console
    from rich.table import Table

    result = run_docking_bench(
        preset,
        frames,
        seed,
        baseline_max_depth_m if baseline_max_depth_m > 0 else None,
        max(1, reference_every),
        exhaustive,
    )
    table = Table(
        title=f"bench docking (paper 004 Tables 1-3 layout), {frames} frames per set, seed {seed}"
    )
    for col in ("set", "method", "success", "angle err deg", "dist err mm", "ms"):
        table.add_column(col, justify="right")

    def fmt(m: Any, s: Any, digits: int = 2) -> str:
        return "-" if m is None else f"{m:.{digits}f} +- {s:.{digits}f}"

    for group, methods in result["presets"].items():
        for name, v in methods.items():
            table.add_row(
                group,
                name,
                "-" if v["success_rate"] is None else f"{100 * v['success_rate']:.0f} %",
                fmt(v["angle_err_deg_mean"], v["angle_err_deg_std"]),
                fmt(v["dist_err_mm_mean"], v["dist_err_mm_std"], 1),
                "-" if v["ms_median"] is None else f"{v['ms_median']:.1f}",
            )
    Console().print(table)
    text = json.dumps(result, indent=1)
    if json_out is not None:
        path = Path(json_out)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n")
    else:
        print(text)
