"""The report's PNGs of a zone: the perception overlay with each pose's axes, and the
planned joint trajectories (drawn with OpenCV; matplotlib is not a dependency).

The perception overlay itself is `cell.overlays.perception_overlay` (shared with
`rebar-cell perceive`); the report draws longer pose axes over it.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from cell.jobs import ZoneOutcome
from cell.overlays import draw_axes, perception_overlay
from motion.plan import TyingPlan
from perception.bop import write_png
from perception.frames import RGBDFrame
from perception.pipeline import PerceptionResult

F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]

#: Joint colours of the plan plot (RGB), in joint order, repeating.
_COLOURS = [
    (230, 25, 75),
    (60, 180, 75),
    (0, 130, 200),
    (245, 130, 48),
    (145, 30, 180),
    (70, 240, 240),
]
#: Length of the pose axes drawn over the perception overlay.
AXES_M = 0.04


def overlay_path(out_dir: Path, zone: int) -> Path:
    return out_dir / f"overlay_zone{zone}.png"


def plan_path(out_dir: Path, zone: int) -> Path:
    return out_dir / f"plan_zone{zone}.png"


def zone_overlay(frame: RGBDFrame, perception: PerceptionResult) -> U8:
    """The perception overlay of the zone's frame with every estimated pose's axes."""
    img = perception_overlay(frame, perception)
    for it in perception.intersections:
        if it.cam_T_obj is not None:
            draw_axes(img, frame.intrinsics, it.cam_T_obj, AXES_M)
    return img


def write_zone_images(out_dir: Path, out: ZoneOutcome, joint_names: tuple[str, ...]) -> None:
    """`overlay_zone<k>.png` (when the zone was perceived) and `plan_zone<k>.png` (when it
    was planned)."""
    if out.frame is not None and out.perception is not None:
        write_png(overlay_path(out_dir, out.zone), zone_overlay(out.frame, out.perception))
    if out.plan is not None:
        write_png(plan_path(out_dir, out.zone), plan_image(out.plan, joint_names))


def plan_image(
    plan: TyingPlan, joint_names: tuple[str, ...], width: int = 1200, height: int = 700
) -> U8:
    """Joint positions over time, one colour per joint, tie dwells shaded (RGB)."""
    img = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 70, 220, 40, 60
    pw, ph = width - left - right, height - top - bottom
    cv2.rectangle(img, (left, top), (left + pw, top + ph), (0, 0, 0), 1)
    if not plan.segments:
        cv2.putText(
            img, "empty plan", (left + 20, top + 40), cv2.FONT_HERSHEY_SIMPLEX, 1.0, (0, 0, 0), 2
        )
        return img
    traj = plan.trajectory()
    t = traj.times_s()
    q = traj.q_rad
    t_max = max(float(t[-1]), 1e-6)
    q_min, q_max = float(q.min()) - 0.1, float(q.max()) + 0.1

    def px(tt: F64, qq: F64) -> npt.NDArray[np.int32]:
        x = left + tt / t_max * pw
        y = top + (q_max - qq) / (q_max - q_min) * ph
        return np.stack([x, y], axis=1).astype(np.int32)

    for s in plan.segments:
        if s.kind == "tie":
            x0 = int(left + s.start_s / t_max * pw)
            x1 = int(left + s.end_s / t_max * pw)
            cv2.rectangle(img, (x0, top + 1), (max(x1, x0 + 1), top + ph - 1), (225, 235, 255), -1)
    step = max(1, len(t) // 2000)
    for j in range(q.shape[1]):
        pts = px(t[::step], q[::step, j])
        cv2.polylines(
            img, [pts.reshape(-1, 1, 2)], False, _COLOURS[j % len(_COLOURS)], 2, cv2.LINE_AA
        )
        name = joint_names[j] if j < len(joint_names) else f"q{j}"
        cv2.putText(
            img,
            name,
            (left + pw + 12, top + 24 + 24 * j),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.55,
            _COLOURS[j % len(_COLOURS)],
            2,
            cv2.LINE_AA,
        )
    for k in range(6):
        v = q_min + (q_max - q_min) * k / 5
        y = int(top + (q_max - v) / (q_max - q_min) * ph)
        cv2.putText(
            img, f"{v:.1f}", (8, y + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA
        )
        x = int(left + pw * k / 5)
        cv2.putText(
            img,
            f"{t_max * k / 5:.0f}s",
            (x - 10, top + ph + 22),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.45,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    cv2.putText(
        img,
        f"joint positions (rad) vs time: {len(plan.tied)} ties, {len(plan.skipped)} skipped, {t_max:.1f} s (ties shaded)",
        (left, 26),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.6,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    return img
