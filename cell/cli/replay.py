"""`rebar-cell replay RECORDING`: re-run perception on every recorded frame and compare.

For a job's `job.mcap` (or any MCAP with a `/perception/result` channel) each recorded
result is paired with its frame (same log time), perception is rebuilt from the recorded
configuration (`cell.report.mcap.perception_from_config`) and re-run, and the result is
compared: intersections matched one to one by image centre (Hungarian assignment), a
match counting when its centre is within `--tol-px` and its position within `--tol-mm`;
plus the plane angle and the rotation between matched poses. Exit 1 when any recorded
intersection is unmatched, so it can fail a regression. A recording without recorded
results (a ROS bag, a cloud) is only re-perceived (`intersections_recorded` = 0).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.console import Console

console = Console()

#: A recorded result and a frame pair when their stamps are this close.
PAIR_TOL_NS = 20_000_000


def register(app: typer.Typer) -> None:
    app.command("replay")(replay)


def recorded_results(path: Path, topic: str) -> list[dict[str, Any]]:
    """The JSON messages of `topic` in an MCAP, in log-time order ([] when it has none)."""
    from mcap.reader import make_reader

    from perception.sources import SourceError

    if path.suffix.lower() != ".mcap" or not path.is_file():
        return []
    out = []
    try:
        with open(path, "rb") as f:
            for _s, _c, m in make_reader(f).iter_messages(topics=[topic], log_time_order=True):
                out.append(json.loads(m.data))
    except Exception as err:
        raise SourceError(
            f"MCAP {str(path)!r}: topic {topic!r} could not be read ({type(err).__name__}: {err})"
        ) from None
    return out


def _rot_deg(Ra: Any, Rb: Any) -> float:
    c = (np.trace(np.asarray(Ra).T @ np.asarray(Rb)) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(c, -1.0, 1.0))))


def compare(
    recorded: dict[str, Any], now: dict[str, Any], tol_px: float, tol_mm: float
) -> dict[str, Any]:
    """Recorded vs re-run `PerceptionResult.to_json()`s: matches and the largest deltas."""
    from scipy.optimize import linear_sum_assignment

    rec, new = recorded.get("intersections", []), now.get("intersections", [])
    rows: list[dict[str, Any]] = []
    if rec and new:
        a = np.array([i["center_px"] for i in rec], dtype=np.float64)
        b = np.array([i["center_px"] for i in new], dtype=np.float64)
        cost = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
        ri, ci = linear_sum_assignment(cost)
        for r, c in zip(ri, ci, strict=True):
            row: dict[str, Any] = {
                "order": rec[r]["order"],
                "order_now": new[c]["order"],
                "center_px_delta": float(cost[r, c]),
                "position_mm_delta": None,
                "rotation_deg_delta": None,
            }
            Ta, Tb = rec[r].get("cam_T_obj"), new[c].get("cam_T_obj")
            if Ta is not None and Tb is not None:
                Ta, Tb = np.asarray(Ta), np.asarray(Tb)
                row["position_mm_delta"] = float(np.linalg.norm(Ta[:3, 3] - Tb[:3, 3]) * 1e3)
                row["rotation_deg_delta"] = _rot_deg(Ta[:3, :3], Tb[:3, :3])
            elif (Ta is None) != (Tb is None):
                row["position_mm_delta"] = math.inf  # a pose recorded but not re-estimated
            row["matched"] = row["center_px_delta"] <= tol_px and (
                row["position_mm_delta"] is None or row["position_mm_delta"] <= tol_mm
            )
            rows.append(row)
    plane_deg = None
    pa, pb = recorded.get("plane"), now.get("plane")
    if pa and pb:
        na, nb = np.asarray(pa["n"], dtype=np.float64), np.asarray(pb["n"], dtype=np.float64)
        c = float(np.dot(na, nb) / (np.linalg.norm(na) * np.linalg.norm(nb)))
        plane_deg = math.degrees(math.acos(min(1.0, max(-1.0, c))))

    def top(key: str) -> float | None:
        vals = [r[key] for r in rows if r[key] is not None]
        return max(vals) if vals else None

    return {
        "intersections_recorded": len(rec),
        "intersections_now": len(new),
        "intersections_matched": sum(1 for r in rows if r["matched"]),
        "max_center_px_delta": top("center_px_delta"),
        "max_position_mm_delta": top("position_mm_delta"),
        "max_rotation_deg_delta": top("rotation_deg_delta"),
        "plane_angle_deg": plane_deg,
        "matches": rows,
    }


def _max(vals: list[float | None]) -> float | None:
    v = [x for x in vals if x is not None]
    return max(v) if v else None


def run_replay(
    recording: Path,
    tol_px: float = 1.0,
    tol_mm: float = 1.0,
    topic: str = "/perception/result",
    **source_options: Any,
) -> dict[str, Any]:
    """The replay report of a recording (see the module docstring)."""
    from cell.report.mcap import perception_from_config
    from perception.sources import SourceError, open_source

    records = recorded_results(recording, topic)
    frames_out: list[dict[str, Any]] = []
    pipes: dict[str, Any] = {}
    with_source = open_source(recording, **source_options)
    try:
        pending = list(records)
        for sf in with_source:
            frame = sf.frame
            t_ns = int(sf.info.get("stamp_ns", round(frame.stamp_s * 1e9)))
            rec = None
            if pending:
                best = min(pending, key=lambda r: abs(int(r["frame_stamp_ns"]) - t_ns))
                if abs(int(best["frame_stamp_ns"]) - t_ns) <= PAIR_TOL_NS:
                    rec = best
                    pending.remove(best)
            if rec is None:
                if records:
                    continue  # a frame no result was recorded for
                key = "default"
                if key not in pipes:
                    from perception.detect import default_detector
                    from perception.pipeline import Perception

                    pipes[key] = Perception.with_poses(None, default_detector())
                result = pipes[key].run(frame).to_json()
                frames_out.append(
                    {
                        "index": sf.index,
                        "stamp_s": frame.stamp_s,
                        "intersections_now": len(result["intersections"]),
                        "intersections_recorded": 0,
                        "intersections_matched": 0,
                    }
                )
                continue
            key = json.dumps(rec["config"], sort_keys=True)
            if key not in pipes:
                pipes[key] = perception_from_config(rec["config"])
            if rec.get("min_range_m") is not None:
                frame = dataclasses.replace(frame, min_range_m=rec["min_range_m"])
            now = pipes[key].run(frame).to_json()
            cmp = compare(rec["result"], now, tol_px, tol_mm)
            frames_out.append(
                {"index": sf.index, "zone": rec.get("zone"), "stamp_s": frame.stamp_s, **cmp}
            )
        if pending:
            raise SourceError(
                f"{str(recording)!r}: {len(pending)} recorded results on {topic!r} have no "
                "frame with their stamp (frames missing from the recording?)"
            )
    finally:
        with_source.close()
    n_rec = sum(f["intersections_recorded"] for f in frames_out)
    n_match = sum(f["intersections_matched"] for f in frames_out)
    return {
        "recording": str(recording),
        "source": with_source.info(),
        "frames": len(frames_out),
        "results_recorded": len(records),
        "intersections_recorded": n_rec,
        "intersections_matched": n_match,
        "max_center_px_delta": _max([f.get("max_center_px_delta") for f in frames_out]),
        "max_position_mm_delta": _max([f.get("max_position_mm_delta") for f in frames_out]),
        "max_rotation_deg_delta": _max([f.get("max_rotation_deg_delta") for f in frames_out]),
        "max_plane_angle_deg": _max([f.get("plane_angle_deg") for f in frames_out]),
        "tol_px": tol_px,
        "tol_mm": tol_mm,
        "ok": n_match == n_rec,
        "per_frame": frames_out,
    }


def replay(
    recording: Annotated[Path, typer.Argument(help="job.mcap, ROS 2 bag, cloud, dataset ...")],
    json_out: Annotated[Path | None, typer.Option("--json", help="write the report here")] = None,
    tol_px: Annotated[float, typer.Option("--tol-px", help="centre tolerance (px)")] = 1.0,
    tol_mm: Annotated[float, typer.Option("--tol-mm", help="position tolerance (mm)")] = 1.0,
    depth_topic: Annotated[str | None, typer.Option(help="depth image topic")] = None,
    color_topic: Annotated[str | None, typer.Option(help="colour image topic")] = None,
    info_topic: Annotated[str | None, typer.Option(help="intrinsics topic")] = None,
) -> None:
    """Re-run perception on a recording's frames; compare with what it recorded (exit 1 on
    any recorded intersection not matched within the tolerances)."""
    report = run_replay(
        recording,
        tol_px,
        tol_mm,
        depth_topic=depth_topic,
        color_topic=color_topic,
        info_topic=info_topic,
    )
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(report, indent=1, default=str) + "\n")

    def fmt(v: float | None) -> str:
        return "-" if v is None else f"{v:.3g}"

    console.print(
        f"{report['frames']} frames: {report['intersections_matched']}/"
        f"{report['intersections_recorded']} recorded intersections matched "
        f"(max {fmt(report['max_center_px_delta'])} px, "
        f"{fmt(report['max_position_mm_delta'])} mm, "
        f"{fmt(report['max_rotation_deg_delta'])} deg; plane "
        f"{fmt(report['max_plane_angle_deg'])} deg)",
        markup=False,
    )
    if not report["ok"]:
        raise typer.Exit(1)
