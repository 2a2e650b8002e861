"""`rebar-cell bench plan`: IK and tying-plan figures on simulated work zones.

A UR10e stands on a column of the mobile base; the cage (from the simulator's cage model,
ground-truth intersections) stands in front of it with its front normal toward the robot
(-x of the base). Each zone is a fresh cage sample and a slightly jittered docking; the work
zone is the block of intersections around the arm's sweet spot. The intersections are seen by
a base camera (`cam_T_obj`) and turned into base-frame poses by `motion.targets`, then
ordered three ways on their row/column indices and planned.
"""

from __future__ import annotations

import json
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import numpy.typing as npt
import typer
from rich.console import Console

from cell.bench.table import print_checks
from drivers.sim.cage import Cage, CageSpec, Intersection, build_cage
from motion.collision import CagePlane, CollisionChecker
from motion.ik import IKSolver
from motion.model import RobotModel
from motion.plan import PlanOptions, TyingPlan, plan_tying
from motion.targets import BaseCamera, base_T_obj_from_camera, tool_targets
from motion.trajectory import limit_violations
from rebar_common.errors import InputError
from rebar_common.se3 import inv, make_T, pose_residual, rot_z, translation

Mat4 = npt.NDArray[np.float64]

ORDERS = ("s_order", "z_order", "nearest_neighbour")


@dataclass(frozen=True)
class CellLayout:
    """Where things stand in the base frame (REP-103: x forward, z up, origin on the floor)."""

    arm_x_m: float = -0.15  # arm base behind the base origin, on a column
    arm_height_m: float = 0.75
    cage_front_x_m: float = 0.90  # front layer mid-plane ahead of the base origin
    cage_centre_height_m: float = 0.95
    zone_rows: int = 5
    zone_cols: int = 6
    dock_jitter_m: float = 0.02
    dock_jitter_rad: float = float(np.deg2rad(1.0))


def base_T_cage(layout: CellLayout, rng: np.random.Generator) -> Mat4:
    """Cage pose: cage x = -base y, cage y = base z (up), cage z = -base x (toward the robot)."""
    R = np.stack([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]], axis=1)
    yaw = rng.uniform(-layout.dock_jitter_rad, layout.dock_jitter_rad)
    dx, dy = rng.uniform(-layout.dock_jitter_m, layout.dock_jitter_m, size=2)
    T = make_T(R, (layout.cage_front_x_m + dx, dy, layout.cage_centre_height_m))
    return make_T(rot_z(yaw), (0.0, 0.0, 0.0)) @ T


def work_zone(
    cage: Cage, base_T_cage_: Mat4, layout: CellLayout, arm_height_m: float
) -> list[Intersection]:
    """The block of zone_rows x zone_cols intersections centred in front of the shoulder."""
    rows = sorted({ix.row for ix in cage.intersections})
    cols = sorted({ix.col for ix in cage.intersections})
    by_rc = {(ix.row, ix.col): ix for ix in cage.intersections}

    def centre_offset(r0: int, c0: int) -> float:
        pts = [
            (base_T_cage_ @ by_rc[(r, c)].cage_T_obj)[:3, 3]
            for r in (r0, r0 + layout.zone_rows - 1)
            for c in (c0, c0 + layout.zone_cols - 1)
        ]
        centre = np.mean(pts, axis=0)
        return float(abs(centre[1]) + abs(centre[2] - arm_height_m))

    best = min(
        (
            (r0, c0)
            for r0 in rows[: len(rows) - layout.zone_rows + 1]
            for c0 in cols[: len(cols) - layout.zone_cols + 1]
        ),
        key=lambda rc: centre_offset(*rc),
    )
    r0, c0 = best
    return [
        by_rc[(r, c)]
        for r in range(r0, r0 + layout.zone_rows)
        for c in range(c0, c0 + layout.zone_cols)
    ]


def order_s(zone: list[Intersection]) -> list[Intersection]:
    """Boustrophedon: rows top to bottom, the direction along a row alternating."""
    rows = sorted({ix.row for ix in zone})
    out: list[Intersection] = []
    for k, r in enumerate(rows):
        row = sorted((ix for ix in zone if ix.row == r), key=lambda ix: ix.col)
        out += row if k % 2 == 0 else row[::-1]
    return out


def order_z(zone: list[Intersection]) -> list[Intersection]:
    """Every row in the same direction (a return move at the end of each row)."""
    return sorted(zone, key=lambda ix: (ix.row, ix.col))


def order_nearest(zone: list[Intersection]) -> list[Intersection]:
    """Greedy nearest neighbour in the cage plane, from the S-order's first intersection."""
    left = list(zone)
    cur = order_s(zone)[0]
    out = [cur]
    left.remove(cur)
    while left:
        p = cur.cage_T_obj[:3, 3]
        cur = min(left, key=lambda ix: float(np.linalg.norm(ix.cage_T_obj[:3, 3] - p)))
        out.append(cur)
        left.remove(cur)
    return out


ORDER_FUNCS = {"s_order": order_s, "z_order": order_z, "nearest_neighbour": order_nearest}


def home_q(robot: RobotModel, ik: IKSolver, layout: CellLayout) -> npt.NDArray[np.float64]:
    """Ready pose: tool level and pointing at the cage, 0.35 m in front of it, elbow up."""
    R = np.stack([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]], axis=1)
    target = make_T(R, (layout.cage_front_x_m - 0.35, 0.0, layout.arm_height_m + 0.2))
    # A nominal elbow-up, wrist-down posture of a UR facing +x; DLS from there keeps the branch.
    seed = np.array([np.pi, -2.0, -1.9, -2.4, -np.pi / 2, 0.0])
    return ik.solve_or_raise(target, seed, np.random.default_rng(0), name="home").q_rad


def run_bench(zones: int, seed: int, layout: CellLayout | None = None) -> dict[str, Any]:
    if zones < 1:
        raise InputError(f"--zones {zones}: expected at least 1")
    lay = layout or CellLayout()
    rng = np.random.default_rng(seed)
    robot = RobotModel.ur("ur10e", base_T_arm=translation(lay.arm_x_m, 0.0, lay.arm_height_m))
    ik = IKSolver(robot)
    checker = CollisionChecker(robot)
    q_home = home_q(robot, ik, lay)
    shoulder_z = float(robot.fk(q_home, "upper_arm_link")[2, 3])
    # A base camera on a mast, looking forward (OpenCV: z forward = base x, y down = -base z).
    R_cam = np.stack([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]], axis=1)
    camera = BaseCamera(make_T(R_cam, (0.05, 0.0, 1.25)))
    cam_T_base = inv(camera.base_T_cam)
    opts = PlanOptions()

    ik_ms: list[float] = []
    ik_ms_zone: list[float] = []
    ik_ok = 0
    ik_reachable = 0
    rt_pos: list[float] = []
    rt_rot: list[float] = []
    plan_ms: list[float] = []
    durations: dict[str, list[float]] = {k: [] for k in ORDERS}
    n_zone: list[int] = []
    n_tied: list[int] = []
    n_skipped = 0
    violations = 0
    collision_checks = 0
    skip_reasons: list[str] = []

    for _z in range(zones):
        cage = build_cage(CageSpec(), rng)
        b_T_c = base_T_cage(lay, rng)
        zone = work_zone(cage, b_T_c, lay, shoulder_z)
        n_zone.append(len(zone))
        base_T_objs = {
            ix.index: base_T_obj_from_camera(cam_T_base @ b_T_c @ ix.cage_T_obj, camera)
            for ix in zone
        }
        # IK figures on the zone's tool targets, each solved from the previous solution as the
        # planner does; reachable = an analytic solution inside the limits, off singularities.
        q_cur = q_home
        prev = robot.base_T_tcp(q_home)
        for ix in order_s(zone):
            tg = tool_targets(base_T_objs[ix.index], previous_base_T_tcp=prev)
            prev = tg.tie
            for T in (tg.approach, tg.tie):
                reachable = _reachable(robot, ik, T, q_cur)
                t0 = time.perf_counter()
                res = ik.solve(T, q_cur, rng)
                ik_ms.append((time.perf_counter() - t0) * 1e3)
                ik_ms_zone.append(ik_ms[-1])
                ik_reachable += reachable
                if res.converged:
                    ik_ok += reachable
                    q_cur = res.q_rad
                    p_err, r_err = pose_residual(robot.base_T_tcp(res.q_rad), T)
                    rt_pos.append(p_err)
                    rt_rot.append(r_err)
        # FK -> IK round trips over random configurations away from singularities.
        for _ in range(100):
            q = rng.uniform(robot.limits.lower_rad, robot.limits.upper_rad)
            if robot.manipulability(q) < 2.0 * ik.options.min_manipulability:
                continue
            T = robot.base_T_tcp(q)
            t0 = time.perf_counter()
            res = ik.solve(T, q_home, rng)
            ik_ms.append((time.perf_counter() - t0) * 1e3)
            ik_reachable += 1
            if res.converged:
                ik_ok += 1
                p_err, r_err = pose_residual(robot.base_T_tcp(res.q_rad), T)
                rt_pos.append(p_err)
                rt_rot.append(r_err)

        cage_plane = CagePlane.from_base_T_cage(b_T_c)
        for name in ORDERS:
            ordered = ORDER_FUNCS[name](zone)
            poses = [base_T_objs[ix.index] for ix in ordered]
            t0 = time.perf_counter()
            plan = plan_tying(
                robot, poses, q_home, cage=cage_plane, options=opts, ik=ik, checker=checker, rng=rng
            )
            plan_ms.append((time.perf_counter() - t0) * 1e3)
            durations[name].append(plan.duration_s)
            violations += plan.limits_violations + _recheck(plan, robot)
            collision_checks += plan.collision_checks
            if name == "s_order":
                n_tied.append(len(plan.tied))
                n_skipped += len(plan.skipped)
                skip_reasons += [s.reason for s in plan.skipped]

    return {
        "zones": zones,
        "seed": seed,
        "ik": {
            "success_rate": ik_ok / max(ik_reachable, 1),
            "ms_median": statistics.median(ik_ms),
            "roundtrip_pos_err_max_m": max(rt_pos),
            "roundtrip_rot_err_max_rad": max(rt_rot),
            "targets": ik_reachable,
            "ms_median_zone_targets": statistics.median(ik_ms_zone),
        },
        "plan_ms_median": statistics.median(plan_ms),
        "intersections_per_zone_mean": statistics.mean(n_zone),
        "duration_s": {k: statistics.mean(v) for k, v in durations.items()},
        "limits_violations": violations,
        "tied_per_zone_mean": statistics.mean(n_tied),
        "skipped_total": n_skipped,
        "skip_reasons": skip_reasons[:10],
        "collision_checks_total": collision_checks,
    }


def _reachable(robot: RobotModel, ik: IKSolver, base_T_tcp: Mat4, q_ref: Mat4) -> bool:
    """Ground truth for the success rate: an analytic solution inside the limits and away
    from singularities exists (every target counts when the analytic solver is missing)."""
    if not ik.has_analytic:
        return True
    lim = robot.limits
    for q in ik.analytic_solutions(base_T_tcp, q_ref):
        inside = bool(((q >= lim.lower_rad) & (q <= lim.upper_rad)).all())
        if inside and robot.manipulability(q) >= ik.options.min_manipulability:
            return True
    return False


def _recheck(plan: TyingPlan, robot: RobotModel) -> int:
    """Independent check of the whole sampled plan against the arm's own limits."""
    if not plan.segments:
        return 0
    return len(limit_violations(plan.trajectory(), robot.limits))


def _print_table(res: dict[str, Any], console: Console) -> None:
    ik = res["ik"]
    dur = res["duration_s"]
    rows = [
        ("IK success rate", f"{ik['success_rate']:.4f}", ">= 0.995", ik["success_rate"] >= 0.995),
        ("IK ms median", f"{ik['ms_median']:.3f}", "<= 1", ik["ms_median"] <= 1.0),
        (
            "FK/IK round trip pos max (m)",
            f"{ik['roundtrip_pos_err_max_m']:.2e}",
            "<= 1e-6",
            ik["roundtrip_pos_err_max_m"] <= 1e-6,
        ),
        (
            "FK/IK round trip rot max (rad)",
            f"{ik['roundtrip_rot_err_max_rad']:.2e}",
            "<= 1e-6",
            ik["roundtrip_rot_err_max_rad"] <= 1e-6,
        ),
        (
            "plan ms median",
            f"{res['plan_ms_median']:.1f}",
            "<= 150",
            float(res["plan_ms_median"]) <= 150.0,
        ),
        ("limits violations", str(res["limits_violations"]), "0", res["limits_violations"] == 0),
        (
            "duration S / Z / NN (s)",
            f"{dur['s_order']:.2f} / {dur['z_order']:.2f} / {dur['nearest_neighbour']:.2f}",
            "S < Z",
            dur["s_order"] < dur["z_order"],
        ),
        ("intersections per zone", f"{res['intersections_per_zone_mean']:.1f}", "~30", True),
        ("tied per zone (S-order)", f"{res['tied_per_zone_mean']:.1f}", "", True),
    ]
    print_checks(f"bench plan: {res['zones']} zone(s), seed {res['seed']}", rows, console)


def register(app: typer.Typer) -> None:
    @app.command("plan")
    def plan_cmd(
        zones: Annotated[int, typer.Option("--zones", help="Number of simulated work zones.")] = 3,
        seed: Annotated[int, typer.Option("--seed", help="Seed of every random choice.")] = 0,
        json_out: Annotated[
            Path | None, typer.Option("--json", help="Write the figures here.")
        ] = None,
    ) -> None:
        """IK speed/accuracy and tying-plan time/duration on simulated work zones."""
        res = run_bench(zones, seed)
        if json_out is not None:
            json_out.parent.mkdir(parents=True, exist_ok=True)
            json_out.write_text(json.dumps(res, indent=2) + "\n")
        _print_table(res, Console())
