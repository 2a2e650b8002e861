"""Training data for the intersection detector: simulated top-layer images with boxes.

What the detector sees in the cell is `TopLayer.image` (the colour frame with everything
but one candidate plane's band blacked out), letterboxed to 640x640. So a sample is made
the same way: render a simulator frame, run the real plane search (`candidate_planes`,
`Cloud.layer`), and keep

- the positive: the top-layer image of the candidate plane that matches the ground-truth
  front layer (the real segmentation's masking artefacts), or of the ground-truth plane
  when the search missed it;
- negatives: the top-layer images of the other candidate planes that hold no cage bars
  (board, wall, ground, clutter): the semantic layer search runs the detector on them and
  must get (almost) nothing back.

Labels follow `rebar-cell bench detect`: a ground-truth crossing is a positive when the
bench counts it (visible fraction >= 0.5, centre at least max(12 px, 3.5 projected bar
diameters) inside the image); the other crossings in view are don't-care regions (no loss).
The box is a square of `box_bar_diameters` projected bar diameters (at least `min_box_px`),
the same convention as `GridDetector`.

Images are cached letterboxed (640 px input space) but only their content rows, as one
compressed `.npz` per rendered frame, so re-training does not re-render. Every random draw
comes from `np.random.default_rng([seed, STREAM_TAG, index])` (validation: index offset by
`VAL_INDEX_OFFSET`), disjoint from the bench's `default_rng(seed)` streams.

Over 500 lines on purpose: labels, negatives and augmentation must follow the bench's GT
conventions exactly, so they live beside each other.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import numpy.typing as npt

from rebar_common.errors import DatasetError, InputError

Split = Literal["train", "val"]
U8 = npt.NDArray[np.uint8]
F32 = npt.NDArray[np.float32]

#: Second word of every sample's seed sequence: keeps these streams apart from the bench's.
STREAM_TAG = 7919
#: Validation samples use indices from here, so they never share a stream with training.
VAL_INDEX_OFFSET = 1_000_000
#: Bumped whenever the rendered content or labels of a sample change (cache key).
DATA_VERSION = 1
INPUT_PX = 640
#: The viewing-ray channels assume the optical centre at the letterbox centre and a focal
#: length of 455 letterbox px (a D435-like 69 deg HFOV camera at 1280 px, letterboxed to
#: 640). The GT crossing (the 3-D origin between the two bars' axes) projects up to ~5 px
#: away from where the bars' images cross, by parallax that grows with the ray angle; a
#: translation-invariant network cannot know the ray angle, so it is given it.
RAY_CENTRE_PX = 320.0
RAY_FOCAL_PX = 455.0
#: Scene presets mixed into the set and their shares (all site presets of the simulator).
PRESET_MIX: tuple[tuple[str, float], ...] = (
    ("viewpoint", 0.25),
    ("diameter", 0.15),
    ("occlusion", 0.20),
    ("random", 0.40),
)


@dataclass(frozen=True)
class DataSpec:
    """What a cached data set is made of; its fields form the cache key."""

    seed: int = 0
    camera: str = "d435"
    box_bar_diameters: float = 6.0  # box side in projected bar diameters (as GridDetector)
    min_box_px: float = 16.0  # original-image pixels
    max_negatives: int = 2  # non-cage planes kept per frame
    widen_prob: float = 0.5  # share of frames whose scene and lighting ranges are widened
    version: int = DATA_VERSION

    def key(self) -> str:
        return (
            f"v{self.version}_seed{self.seed}_{self.camera}_box{self.box_bar_diameters:g}"
            f"_neg{self.max_negatives}_wide{self.widen_prob:g}"
        )


@dataclass
class Sample:
    """One rendered frame: the positive top-layer image, its labels and the negatives.

    Images hold only the content rows/columns of the 640x640 letterbox (the grey padding is
    implied by `pad_left`, `pad_top`); all box coordinates are in letterbox pixels.
    """

    image: U8  # (h, w, 3) RGB, letterboxed content of the front-layer top image
    boxes: F32  # (K, 3) cx, cy, side of the counted crossings, letterbox px
    ignore: F32  # (M, 3) cx, cy, radius of the don't-care crossings, letterbox px
    negatives: U8  # (Q, h, w, 3) top-layer images of non-cage planes
    pad_left: int
    pad_top: int
    scale: float  # original px -> letterbox px
    gt_px: F32  # (K, 2) counted centres, original px (bench matching)
    gt_radius_px: F32  # (K,) bench match radius, original px
    dc_px: F32  # (M, 2) don't-care centres, original px
    dc_radius_px: F32  # (M,) bench don't-care radius, original px
    meta: dict[str, Any] = field(default_factory=dict)

    def save(self, path: Path) -> None:
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(
            tmp,
            image=self.image,
            boxes=self.boxes,
            ignore=self.ignore,
            negatives=self.negatives,
            pad=np.array([self.pad_left, self.pad_top]),
            scale=np.array(self.scale),
            gt_px=self.gt_px,
            gt_radius_px=self.gt_radius_px,
            dc_px=self.dc_px,
            dc_radius_px=self.dc_radius_px,
            meta=np.array(json.dumps(self.meta)),
        )
        os.replace(tmp, path)  # atomic: an interrupted run never leaves a half file

    @staticmethod
    def load(path: Path) -> Sample:
        try:
            with np.load(path) as z:
                return Sample(
                    image=z["image"],
                    boxes=z["boxes"],
                    ignore=z["ignore"],
                    negatives=z["negatives"],
                    pad_left=int(z["pad"][0]),
                    pad_top=int(z["pad"][1]),
                    scale=float(z["scale"]),
                    gt_px=z["gt_px"],
                    gt_radius_px=z["gt_radius_px"],
                    dc_px=z["dc_px"],
                    dc_radius_px=z["dc_radius_px"],
                    meta=json.loads(str(z["meta"])),
                )
        except (OSError, KeyError, ValueError) as err:
            raise DatasetError(f"cached sample {str(path)!r} is unreadable: {err}") from None

    def letterboxed(self, image: U8 | None = None) -> U8:
        """The full 640x640 network input of `image` (default: the positive)."""
        img = self.image if image is None else image
        out = np.full((INPUT_PX, INPUT_PX, 3), 114, dtype=np.uint8)
        out[
            self.pad_top : self.pad_top + img.shape[0], self.pad_left : self.pad_left + img.shape[1]
        ] = img
        return out


def sample_rng(seed: int, index: int, split: Split) -> np.random.Generator:
    """The generator of one sample: its own stream, reproducible one sample at a time."""
    if index < 0:
        raise InputError(f"sample index {index}: expected >= 0")
    offset = VAL_INDEX_OFFSET if split == "val" else 0
    if split == "train" and index >= VAL_INDEX_OFFSET:
        raise InputError(f"training index {index} would reach the validation streams")
    return np.random.default_rng([seed, STREAM_TAG, offset + index])


def _widen_scene(spec: Any, rng: np.random.Generator) -> Any:
    """Wider ranges than the preset: bent and jittered bars, materials, clutter."""
    cage = replace(
        spec.cage,
        bow_m=float(rng.uniform(0.0, 0.025)),
        jitter_m=float(rng.uniform(0.0, 0.012)),
        tilt_rad=float(np.deg2rad(rng.uniform(0.0, 1.5))),
    )
    return replace(
        spec,
        cage=cage,
        n_clutter=int(rng.integers(0, 5)),
        bar_material="rusty_steel" if rng.random() < 0.5 else "grey_steel",
        texture_seed=int(rng.integers(0, 1000)),
    )


def _widen_lighting(lighting: Any, rng: np.random.Generator) -> Any:
    """Dimmer, brighter and noisier than `Lighting.random`."""
    return replace(
        lighting,
        key_intensity=float(rng.uniform(0.15, 1.3)),
        fill_intensity=float(rng.uniform(0.05, 0.7)),
        ambient=float(rng.uniform(0.08, 0.45)),
        rgb_noise_sigma=float(rng.uniform(0.5, 8.0)),
    )


def _plane_matches(plane: Any, n: npt.NDArray[np.float64], d: float) -> bool:
    from perception.planes import Plane

    gt = Plane.make(n, d)
    return bool(np.degrees(plane.angle_to(gt)) <= 2.0 and abs(plane.d - gt.d) <= 0.015)


def render_sample(spec: DataSpec, index: int, split: Split) -> Sample:
    """Render frame `index` of `split` and cut out its positive and negative images."""
    from drivers.sim.presets import GroupScenes, preset_groups
    from drivers.sim.render import render
    from perception.camera_presets import camera_preset
    from perception.detect import letterbox
    from perception.frames import ImageShape
    from perception.layers import Cloud, LayerParams, candidate_planes
    from perception.planes import Plane

    rng = sample_rng(spec.seed, index, split)
    names = [n for n, _ in PRESET_MIX]
    shares = np.array([s for _, s in PRESET_MIX])
    preset = str(rng.choice(names, p=shares / shares.sum()))
    try:
        intr = camera_preset(spec.camera)
    except KeyError as err:
        raise InputError(str(err)) from None
    groups = preset_groups(preset, 1, rng)
    group = groups[int(rng.integers(len(groups)))]
    widened = bool(rng.random() < spec.widen_prob)
    if widened:
        group = replace(
            group,
            spec=_widen_scene(group.spec, rng),
            frames=tuple(
                replace(f, lighting=_widen_lighting(f.lighting, rng)) for f in group.frames
            ),
        )
    fs = group.frames[0]
    scene = GroupScenes(group, intr).scene_for(fs)
    frame = render(scene, fs.world_T_cam, intr, rng, lighting=fs.lighting)

    params = LayerParams()
    cloud = Cloud(frame.rgbd, params.stride_px)
    n_front, d_front = frame.planes_cam["front"]
    n_back, d_back = frame.planes_cam.get("back", (n_front, -1.0))
    bar_layer = np.array([m.layer if m.kind == "bar" else "" for m in scene.meshes] + [""])
    ids = frame.instance_ids
    on_bar = bar_layer[np.where(ids >= 0, ids, len(scene.meshes))] != ""
    front_top = None
    negatives = []
    try:
        planes = candidate_planes(cloud, params, rng) if len(cloud.sub_points) >= 50 else []
    except InputError:  # degenerate depth (e.g. a board fills the view): no candidates
        planes = []
    for plane in planes:
        if front_top is None and _plane_matches(plane, n_front, d_front):
            top = cloud.layer(plane, params.band_m, "semantic")
            if len(top.points_cam) >= params.min_layer_points:
                front_top = top
            continue
        if _plane_matches(plane, n_back, d_back):
            continue  # the back layer has real crossings: neither positive nor negative
        top = cloud.layer(plane, params.band_m, "semantic")
        n_in = int(top.inlier_mask.sum())
        if n_in < params.min_layer_points:
            continue
        # A plane cutting through cage bars may hold real crossing fragments: not a negative.
        if (top.inlier_mask & on_bar).sum() > 0.01 * n_in:
            continue
        negatives.append(top.image)
    source = "segmentation"
    if front_top is None:
        source = "gt_plane"
        front_top = cloud.layer(Plane.make(n_front, d_front), params.band_m, "semantic")
    if len(negatives) > spec.max_negatives:
        keep = rng.choice(len(negatives), spec.max_negatives, replace=False)
        negatives = [negatives[i] for i in sorted(keep)]

    input_shape = ImageShape(INPUT_PX, INPUT_PX)
    boxed, lb = letterbox(front_top.image, input_shape)
    h = round(intr.height * lb.scale)
    w = round(intr.width * lb.scale)

    def content(img: U8) -> U8:
        return img[lb.pad_top : lb.pad_top + h, lb.pad_left : lb.pad_left + w].copy()

    neg = (
        np.stack([content(letterbox(img, input_shape)[0]) for img in negatives])
        if negatives
        else np.zeros((0, h, w, 3), np.uint8)
    )
    boxes, ignore, gt_px, gt_r, dc_px, dc_r = [], [], [], [], [], []
    for t in frame.targets:
        par = scene.targets[t.target_index].model.params
        bar_d = max(float(par.get("d_x_m", 0.0)), float(par.get("d_y_m", 0.0)))
        bar_px = intr.fx * bar_d / max(float(t.cam_T_obj[2, 3]), 1e-3)
        u, v = t.center_px
        radius = max(5.0, 0.5 * bar_px)
        margin = max(12.0, 3.5 * bar_px)
        counted = (
            t.visib_fract >= 0.5
            and margin <= u < intr.width - margin
            and margin <= v < intr.height - margin
        )
        lu, lv = u * lb.scale + lb.pad_left, v * lb.scale + lb.pad_top
        if counted:
            side = max(spec.min_box_px, spec.box_bar_diameters * bar_px) * lb.scale
            boxes.append((lu, lv, side))
            gt_px.append((u, v))
            gt_r.append(radius)
        else:
            dc_px.append((u, v))
            dc_r.append(2.0 * radius)
            if -margin <= u < intr.width + margin and -margin <= v < intr.height + margin:
                ignore.append((lu, lv, 2.0 * radius * lb.scale))

    def arr(rows: list[Any], cols: int) -> F32:
        return (
            np.asarray(rows, dtype=np.float32).reshape(-1, cols)
            if cols > 1
            else np.asarray(rows, dtype=np.float32).reshape(-1)
        )

    return Sample(
        image=content(boxed),
        boxes=arr(boxes, 3),
        ignore=arr(ignore, 3),
        negatives=neg,
        pad_left=lb.pad_left,
        pad_top=lb.pad_top,
        scale=lb.scale,
        gt_px=arr(gt_px, 2),
        gt_radius_px=arr(gt_r, 1),
        dc_px=arr(dc_px, 2),
        dc_radius_px=arr(dc_r, 1),
        meta={
            "split": split,
            "index": index,
            "preset": preset,
            "group": group.group,
            "widened": widened,
            "front_source": source,
            "negatives_found": len(negatives),
        },
    )


# --------------------------------------------------------------------------------------
# The on-disk cache


def default_cache_root() -> Path:
    return (
        Path(os.environ.get("REBAR_CELL_CACHE", Path.home() / ".cache" / "rebar-cell"))
        / "detector-data"
    )


def sample_path(cache_dir: Path, split: Split, index: int) -> Path:
    return cache_dir / f"{split}_{index:06d}.npz"


def _render_to_cache(args: tuple[dict[str, Any], str, int, str]) -> tuple[str, int, dict[str, Any]]:
    spec_d, split, index, cache_dir = args
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    sample = render_sample(DataSpec(**spec_d), index, split)  # type: ignore[arg-type]
    sample.save(sample_path(Path(cache_dir), split, index))  # type: ignore[arg-type]
    return split, index, sample.meta


def ensure_cached(
    spec: DataSpec,
    cache_dir: Path,
    n_train: int,
    n_val: int,
    workers: int = 2,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Render whatever of the set is not in `cache_dir` yet; returns a summary."""
    if n_train < 1 or n_val < 0:
        raise InputError(f"n_train={n_train}, n_val={n_val}: expected n_train >= 1, n_val >= 0")
    if workers < 1:
        raise InputError(f"workers={workers}: expected at least 1")
    cache_dir.mkdir(parents=True, exist_ok=True)
    spec_file = cache_dir / "spec.json"
    if spec_file.is_file() and json.loads(spec_file.read_text()) != asdict(spec):
        raise DatasetError(
            f"cache {str(cache_dir)!r} was made with another data spec; use another --cache"
        )
    spec_file.write_text(json.dumps(asdict(spec), indent=1) + "\n")
    todo: list[tuple[Split, int]] = [
        (split, i)
        for split, n in (("train", n_train), ("val", n_val))
        for i in range(n)
        if not sample_path(cache_dir, split, i).is_file()  # type: ignore[arg-type]
    ]
    t0 = time.perf_counter()
    jobs = [(asdict(spec), s, i, str(cache_dir)) for s, i in todo]
    done = 0
    if todo:
        if workers == 1:
            results: Iterator[Any] = map(_render_to_cache, jobs)
            for _ in results:
                done += 1
                _report(progress, done, len(todo), t0)
        else:
            import multiprocessing as mp

            # spawn: open3d and OpenMP state do not survive a fork well.
            with mp.get_context("spawn").Pool(workers) as pool:
                for _ in pool.imap_unordered(_render_to_cache, jobs, chunksize=4):
                    done += 1
                    _report(progress, done, len(todo), t0)
    return {
        "cache_dir": str(cache_dir),
        "rendered": len(todo),
        "render_s": time.perf_counter() - t0,
        "n_train": n_train,
        "n_val": n_val,
    }


def _report(progress: Callable[[str], None] | None, done: int, total: int, t0: float) -> None:
    if progress is not None and (done == total or done % 25 == 0):
        el = time.perf_counter() - t0
        progress(
            f"rendered {done}/{total} frames, {el:.0f} s, eta {el / done * (total - done):.0f} s"
        )


def load_split(cache_dir: Path, split: Split, n: int) -> list[Sample]:
    out = []
    for i in range(n):
        path = sample_path(cache_dir, split, i)
        if not path.is_file():
            raise DatasetError(f"cached sample {str(path)!r} is missing")
        out.append(Sample.load(path))
    return out


# --------------------------------------------------------------------------------------
# Augmentation (paper 000 §3.1.3: random scale, rotation, colour jitter, noise) and targets


@dataclass(frozen=True)
class AugmentParams:
    crop_px: int = 192
    scale_range: tuple[float, float] = (0.6, 1.6)  # log-uniform zoom about the crop centre
    full_rotation_prob: float = 0.3  # else within +-small_rotation_deg (site views are upright)
    small_rotation_deg: float = 12.0
    flip_prob: float = 0.5
    near_box_prob: float = 0.7  # crop centred near a crossing rather than anywhere
    gain_range: tuple[float, float] = (0.5, 1.6)
    channel_gain: float = 0.15
    gamma_range: tuple[float, float] = (0.7, 1.4)
    saturation_range: tuple[float, float] = (0.5, 1.5)
    noise_sigma_max: float = 8.0  # 8-bit levels
    blur_prob: float = 0.25
    cutout_prob: float = 0.3  # black rectangles: missing depth, foreign objects cut out
    jitter_prob: float = 0.9


@dataclass
class Crop:
    image: U8  # (S, S, 3)
    boxes: F32  # (K, 3) cx, cy, side in crop px
    ignore: F32  # (M, 3) cx, cy, radius in crop px
    # Where the letterbox's optical centre lands in the crop, and the focal length in crop
    # px: the viewing ray of every cell (see `ray_grid`).
    principal_px: tuple[float, float] = (RAY_CENTRE_PX, RAY_CENTRE_PX)
    focal_px: float = RAY_FOCAL_PX


def augment(
    sample: Sample,
    negative: int | None,
    rng: np.random.Generator,
    params: AugmentParams | None = None,
) -> Crop:
    """A random crop of the positive (negative=None) or of negative `negative`."""
    p = params or AugmentParams()
    src = sample.image if negative is None else sample.negatives[negative]
    boxes = sample.boxes if negative is None else np.zeros((0, 3), np.float32)
    ignore = sample.ignore if negative is None else np.zeros((0, 3), np.float32)
    s = p.crop_px
    scale = float(np.exp(rng.uniform(np.log(p.scale_range[0]), np.log(p.scale_range[1]))))
    if rng.random() < p.full_rotation_prob:
        angle = float(rng.uniform(-np.pi, np.pi))
    else:
        angle = float(np.deg2rad(rng.uniform(-p.small_rotation_deg, p.small_rotation_deg)))
    flip = rng.random() < p.flip_prob
    h, w = src.shape[:2]
    if len(boxes) and rng.random() < p.near_box_prob:
        c = boxes[int(rng.integers(len(boxes)))]
        half = 0.4 * s / scale
        centre = np.array([c[0] + rng.uniform(-half, half), c[1] + rng.uniform(-half, half)])
    else:
        centre = np.array([sample.pad_left + rng.uniform(0, w), sample.pad_top + rng.uniform(0, h)])
    # letterbox px -> crop px: translate the centre to the origin, flip, rotate+scale, re-centre
    ca, sa = np.cos(angle) * scale, np.sin(angle) * scale
    A = np.array([[ca, -sa], [sa, ca]]) @ np.diag([-1.0 if flip else 1.0, 1.0])
    t = np.array([s / 2, s / 2]) - A @ centre
    M_lb = np.hstack([A, t[:, None]])  # for letterbox coordinates (boxes)
    M_src = M_lb.copy()  # the cached image starts at (pad_left, pad_top)
    M_src[:, 2] = M_lb[:, 2] + A @ np.array([sample.pad_left, sample.pad_top])
    img = cv2.warpAffine(src, M_src, (s, s), flags=cv2.INTER_LINEAR, borderValue=(114, 114, 114))
    nonblack = ((src[:, :, 0] | src[:, :, 1] | src[:, :, 2]) > 0).astype(np.uint8)
    content = cv2.warpAffine(
        nonblack, M_src, (s, s), flags=cv2.INTER_NEAREST, borderValue=0
    ).astype(bool)

    def move(rows: F32, size_scale: float) -> F32:
        if len(rows) == 0:
            return np.zeros((0, 3), np.float32)
        xy = rows[:, :2] @ A.T + t
        return np.hstack([xy, rows[:, 2:3] * size_scale]).astype(np.float32)

    b, ig = move(boxes, scale), move(ignore, scale)
    cut = np.zeros((s, s), dtype=bool)
    if rng.random() < p.cutout_prob:
        for _ in range(int(rng.integers(1, 4))):
            cw, ch = rng.uniform(0.08, 0.4, size=2) * s
            x0, y0 = rng.uniform(-0.1 * s, s, size=2)
            cut[max(0, int(y0)) : max(0, int(y0 + ch)), max(0, int(x0)) : max(0, int(x0 + cw))] = (
                True
            )
        img[cut & content] = 0
        content &= ~cut
    img = _jitter(img, content, rng, p) if rng.random() < p.jitter_prob else img
    # Crossings whose arms the crop edge or a cutout hides are don't-care, not positives.
    keep = np.ones(len(b), dtype=bool)
    for k, (cx, cy, side) in enumerate(b):
        m = 0.5 * side
        if not (m <= cx < s - m and m <= cy < s - m):
            keep[k] = False
        elif cut.any():
            y0, y1 = int(max(0, cy - m)), int(min(s, cy + m + 1))
            x0, x1 = int(max(0, cx - m)), int(min(s, cx + m + 1))
            keep[k] = not cut[y0:y1, x0:x1].any()
    demoted = (
        np.hstack([b[~keep, :2], np.maximum(b[~keep, 2:3] * 0.5, 6.0)])
        if (~keep).any()
        else np.zeros((0, 3), np.float32)
    )
    principal = A @ np.array([RAY_CENTRE_PX, RAY_CENTRE_PX]) + t
    return Crop(
        img,
        b[keep],
        np.vstack([ig, demoted]).astype(np.float32),
        (float(principal[0]), float(principal[1])),
        RAY_FOCAL_PX * scale,
    )


def ray_grid(size_px: int, stride: int, principal_px: tuple[float, float], focal_px: float) -> F32:
    """(2, G, G) viewing-ray slopes (x/z, y/z) at the cell centres of a size_px crop, in the
    crop's own axes (rotation and flip of the augmentation included)."""
    g = size_px // stride
    c = (np.arange(g, dtype=np.float32) + 0.5) * stride
    rx = (c[None, :] - np.float32(principal_px[0])) / np.float32(focal_px)
    ry = (c[:, None] - np.float32(principal_px[1])) / np.float32(focal_px)
    return np.stack(np.broadcast_arrays(rx, ry)).astype(np.float32)


def _jitter(
    img: U8, content: npt.NDArray[np.bool_], rng: np.random.Generator, p: AugmentParams
) -> U8:
    """Colour jitter, gamma, blur and noise on the content pixels only: the blacked-out
    background stays exactly black and the letterbox padding exactly grey, as in the cell."""
    if not content.any():
        return img
    gamma = float(rng.uniform(*p.gamma_range))
    gain = float(rng.uniform(*p.gain_range)) * (
        1.0 + rng.uniform(-p.channel_gain, p.channel_gain, 3)
    )
    # Gamma and per-channel gain through one lookup table (uint8 in, float out).
    levels = np.arange(256, dtype=np.float64) / 255.0
    lut = (np.power(levels, gamma)[:, None] * gain[None, :]).astype(np.float32)  # (256, 3)
    g = np.stack([lut[img[:, :, c], c] for c in range(3)], axis=2)
    grey = g.mean(axis=2, keepdims=True)
    g = grey + np.float32(rng.uniform(*p.saturation_range)) * (g - grey)
    if rng.random() < p.blur_prob:
        g = cv2.GaussianBlur(g, (0, 0), float(rng.uniform(0.5, 1.3)))
    sigma = float(rng.uniform(0.0, p.noise_sigma_max)) / 255.0
    if sigma > 0:
        g += rng.standard_normal(g.shape, dtype=np.float32) * np.float32(sigma)
    out = img.copy()
    out[content] = np.clip(g[content] * 255.0 + 0.5, 1, 255).astype(np.uint8)
    return out


@dataclass(frozen=True)
class Targets:
    """Dense targets on the stride-`stride` output grid of one crop."""

    heat: F32  # (G, G) Gaussian peaks, exactly 1 on the cell holding a centre
    heat_weight: F32  # (G, G) 0 on don't-care regions
    offset: F32  # (2, G, G) centre minus cell origin, in cells (x, y)
    log_size: F32  # (G, G) log(side / stride)
    reg_weight: F32  # (G, G) where offset/size are trained


def encode_targets(crop: Crop, stride: int = 8, sigma_cells: float = 0.8) -> Targets:
    s = crop.image.shape[0]
    if s % stride:
        raise InputError(f"crop size {s} is not a multiple of the stride {stride}")
    g = s // stride
    heat = np.zeros((g, g), np.float32)
    weight = np.ones((g, g), np.float32)
    offset = np.zeros((2, g, g), np.float32)
    log_size = np.zeros((g, g), np.float32)
    reg = np.zeros((g, g), np.float32)
    centres = (np.arange(g, dtype=np.float32) + 0.5) * stride
    for cx, cy, r in crop.ignore:
        # Exactly the bench's don't-care radius: a crossing cut by the image border may be
        # reported within it, but a box pushed further inward is a false positive.
        rr = float(r)
        dist2 = (centres[None, :] - cx) ** 2 + (centres[:, None] - cy) ** 2
        weight[dist2 <= rr * rr] = 0.0
    gy, gx = np.meshgrid(
        np.arange(g, dtype=np.float32), np.arange(g, dtype=np.float32), indexing="ij"
    )
    for cx, cy, side in crop.boxes:
        u, v = cx / stride, cy / stride  # in cells
        j, i = int(np.floor(u)), int(np.floor(v))
        if not (0 <= i < g and 0 <= j < g):
            continue
        gauss = np.exp(-((gx + 0.5 - u) ** 2 + (gy + 0.5 - v) ** 2) / (2 * sigma_cells**2))
        heat = np.maximum(heat, gauss.astype(np.float32))
        heat[i, j] = 1.0
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                ii, jj = i + di, j + dj
                if 0 <= ii < g and 0 <= jj < g:
                    offset[0, ii, jj] = u - jj
                    offset[1, ii, jj] = v - ii
                    log_size[ii, jj] = np.log(max(float(side), 1.0) / stride)
                    reg[ii, jj] = 1.0 if (di, dj) == (0, 0) else 0.5
        weight[max(0, i - 1) : i + 2, max(0, j - 1) : j + 2] = 1.0
    return Targets(heat, weight, offset, log_size, reg)
