"""Per-intersection binary masks by adaptive mean thresholding (paper 000 §3.2.2, eq. 1).

T(x, y) = mean over the neighbourhood Omega of I - C (cv2.adaptiveThreshold, MEAN_C) on the
grey top-layer image inside the box; pixels above T are foreground. The background of the
top-layer image is already removed, so the result is AND-ed with the layer mask (a black
background would otherwise pass `0 > 0 - C`). The component under the crossing is kept.

Where the crossing's component holds fewer than `min_px` pixels, the mask is the layer
mask in the box instead: on a far or low-resolution view (a 512 x 424 ToF past 1.1 m) a
bar is a line one or two pixels wide, broken wherever an edge pixel flew off, and the
component under the centre is a speck of a few pixels, too few for the pose stage. The
layer mask (the bars' depth band) holds only the layer's own pixels, so within the box it
is the two bars.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from perception.detection_types import Detection


@dataclass(frozen=True)
class IntersectionMask:
    """A mask crop: `mask` covers image rows y0:y1 and columns x0:x1."""

    x0: int
    y0: int
    x1: int
    y1: int
    mask: npt.NDArray[np.bool_]

    @property
    def pixel_count(self) -> int:
        return int(self.mask.sum())

    def full(self, height: int, width: int) -> npt.NDArray[np.bool_]:
        m = np.zeros((height, width), dtype=bool)
        m[self.y0 : self.y1, self.x0 : self.x1] = self.mask
        return m


def intersection_masks(
    top_image: npt.NDArray[np.uint8],
    layer_mask: npt.NDArray[np.bool_],
    detections: list[Detection],
    block_px: int = 21,
    c: float = 5.0,
    min_px: int = 0,
) -> list[IntersectionMask]:
    """One mask per detection, in the same order. `top_image` may be the whole colour
    image: only its pixels in `layer_mask` are used (each box's crop is masked)."""
    h, w = layer_mask.shape
    pad = block_px // 2 + 1
    boxes = []
    for det in detections:
        x, y, bw, bh = det.box_xywh
        x0, y0 = max(0, int(np.floor(x))), max(0, int(np.floor(y)))
        x1, y1 = min(w, int(np.ceil(x + bw))), min(h, int(np.ceil(y + bh)))
        boxes.append((x0, y0, x1, y1))
    fg_region, (rx0, ry0) = _foreground(top_image, layer_mask, boxes, pad, block_px, c)
    out = []
    for det, (x0, y0, x1, y1) in zip(detections, boxes, strict=True):
        if x1 - x0 < 3 or y1 - y0 < 3:
            out.append(
                IntersectionMask(
                    x0,
                    y0,
                    max(x0, x1),
                    max(y0, y1),
                    np.zeros((max(0, y1 - y0), max(0, x1 - x0)), bool),
                )
            )
            continue
        fg = fg_region[y0 - ry0 : y1 - ry0, x0 - rx0 : x1 - rx0]
        u, v = det.center_px[0] - x0, det.center_px[1] - y0
        mask = _component_at(fg, u, v)
        if mask.sum() < min_px:
            # Not its component: a far bar's valid core is a broken line of single pixels.
            mask = np.array(layer_mask[y0:y1, x0:x1])
        out.append(IntersectionMask(x0, y0, x1, y1, mask))
    return out


def _foreground(
    top_image: npt.NDArray[np.uint8],
    layer_mask: npt.NDArray[np.bool_],
    boxes: list[tuple[int, int, int, int]],
    pad: int,
    block_px: int,
    c: float,
) -> tuple[npt.NDArray[np.bool_], tuple[int, int]]:
    """The layer's bright pixels (a mean adaptive threshold of the grey image, the pixels
    off the layer set to 0) over one region holding every box padded by `pad`, and the
    region's origin (x, y). Padded by more than half the threshold's block, a box's pixels
    have their whole neighbourhood in the region, so each reads as it would on its own
    padded crop; one threshold for all was a tenth of the time of one per crop."""
    h, w = layer_mask.shape
    kept = [(x0, y0, x1, y1) for x0, y0, x1, y1 in boxes if x1 - x0 >= 3 and y1 - y0 >= 3]
    if not kept:
        return np.zeros((0, 0), dtype=bool), (0, 0)
    rx0 = max(0, min(b[0] for b in kept) - pad)
    ry0 = max(0, min(b[1] for b in kept) - pad)
    rx1 = min(w, max(b[2] for b in kept) + pad)
    ry1 = min(h, max(b[3] for b in kept) + pad)
    on = layer_mask[ry0:ry1, rx0:rx1]
    grey = cv2.cvtColor(np.ascontiguousarray(top_image[ry0:ry1, rx0:rx1]), cv2.COLOR_RGB2GRAY)
    grey[~on] = 0
    binary = cv2.adaptiveThreshold(
        grey, 255, cv2.ADAPTIVE_THRESH_MEAN_C, cv2.THRESH_BINARY, block_px, c
    )
    return (binary > 0) & on, (rx0, ry0)


#: The crossing's component is the largest within this share of the box side of its
#: centre: the pixel under the centre may be a speck cut off by depth noise.
CENTRE_RADIUS_FRACTION = 0.1


def _component_at(fg: npt.NDArray[np.bool_], u: float, v: float) -> npt.NDArray[np.bool_]:
    if not fg.any():
        return fg
    _, labels, stats, _ = cv2.connectedComponentsWithStats(fg.astype(np.uint8), connectivity=8)
    r = max(2.0, CENTRE_RADIUS_FRACTION * max(fg.shape))
    # Only the pixels of the square about the centre can be within r of it.
    h, w = fg.shape
    r0, r1 = (min(max(k, 0), h) for k in (int(np.floor(v - r)), int(np.ceil(v + r)) + 1))
    c0, c1 = (min(max(k, 0), w) for k in (int(np.floor(u - r)), int(np.ceil(u + r)) + 1))
    ys, xs = np.arange(r0, r1)[:, None], np.arange(c0, c1)[None, :]
    window = np.asarray(labels[r0:r1, c0:c1], dtype=np.int32)
    near = window[((xs - u) ** 2 + (ys - v) ** 2 <= r * r) & (window > 0)]
    if near.size:
        found = np.unique(near)
        label = int(found[np.argmax(stats[found, cv2.CC_STAT_AREA])])
    else:  # the centre fell in a depth hole: take the component nearest to it
        yy, xx = np.nonzero(labels)
        k = int(np.argmin((xx - u) ** 2 + (yy - v) ** 2))
        label = int(labels[yy[k], xx[k]])
    return np.asarray(labels == label, dtype=bool)
