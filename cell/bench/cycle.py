"""`rebar-cell bench cycle`: throughput of a whole cage job, on the sim clock.

It runs a `cage` job of `--zones` zones through the service's own job runner on a fully
simulated cell (virtual clock: the figures are sim seconds, never CPU time), with the arm
twin refusing what the robot's joint limits refuse and the tool twin cycling for the
tool's configured time. The cage is sized to the job (the zones plus a margin at each
end) and the robot starts in front of its first zone.

It reports ties per hour end to end (first docking to done) and in a zone (the tying
state, which holds the moves from and back to the survey pose too), seconds per tie by
phase (transit, approach, tool, retract), seconds per zone by step (docking, perception,
planning, tying, base shift), CPU milliseconds of planning (the planning thread's own),
the joint-limit violations of everything the arm was sent (checked again here against the
model's limits), and the least clearance of the robot to the true cage front (the world's,
not the perceived one) over the transits, tool included, and over the lines for every
link but the tool (which reaches into the layer to tie).

Cell layout per robot (`LAYOUTS`): the UR10e stands on the base (the service's default
cell); the UR5e, with two thirds of the reach, stands on a 0.40 m column, docks 0.85 m from
the cage and perceives from 0.30 m.
"""

from __future__ import annotations

import json
import math
import statistics
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import numpy.typing as npt
import typer
from rich.console import Console

from cell.bench.table import print_checks
from motion.plan import REACHING_GEOMETRY
from rebar_common.errors import InputError

F64 = npt.NDArray[np.float64]

#: The cage reaches this far beyond the first and the last zone's band (m).
CAGE_MARGIN_M = 0.35
#: The robot's geometry that reaches into the layer to tie (the tool on the flange).
TOOL_GEOMETRY = REACHING_GEOMETRY[0]
#: The bars' front surface in front of the front layer's mid-plane (its thickest bar).
FRONT_BAR_M = 0.010


@dataclass(frozen=True)
class Layout:
    """Where the arm stands on the base and how far from the cage the base docks."""

    arm_height_m: float
    standoff_m: float
    survey_tcp_distance_m: float


LAYOUTS: dict[str, Layout] = {
    # A UR10e reaches 1.4 m along the layer from a 1.1 m stand-off; it surveys from 0.75 m
    # (camera to layer) so that its zones (0.85 m, view-limited) use most of that reach.
    # From 1.0 m and a 0.6 m survey depth the view limited its zones to 0.65 m, and the
    # base shifts cost a fifth of the job.
    "ur10e": Layout(arm_height_m=0.0, standoff_m=1.10, survey_tcp_distance_m=0.55),
    "ur5e": Layout(arm_height_m=0.40, standoff_m=0.85, survey_tcp_distance_m=0.30),
}


def cycle_config(
    robot: str, seed: int, tool_cycle_s: float, half_resolution: bool, journal: Path
) -> dict[str, Any]:
    lay = LAYOUTS[robot]
    base_T_arm = np.eye(4)
    base_T_arm[2, 3] = lay.arm_height_m
    cfg: dict[str, Any] = {
        "cell_id": "bench",
        "sim": {"seed": seed, "time_scale": 0.0},
        "robot": {"model": robot, "base_T_arm": base_T_arm.tolist()},
        "docking": {"standoff_m": lay.standoff_m},
        "survey": {"tcp_distance_m": lay.survey_tcp_distance_m},
        "drivers": {"tool": {"type": "sim", "params": {"cycle_time_s": tool_cycle_s}}},
        "journal_path": str(journal),
    }
    if half_resolution:
        cfg["camera"] = {
            "intrinsics": {
                "fx": 455.0,
                "fy": 455.0,
                "cx": 320.0,
                "cy": 180.0,
                "width": 640,
                "height": 360,
            }
        }
    return cfg


class _Recorder:
    """What the runner's hooks report: phases with sim time and the runner's CPU time,
    each zone's plan, and every trajectory the arm was sent."""

    def __init__(self, clock: Callable[[], float], world: Any) -> None:
        self._clock = clock
        self._world = world
        self.phases: list[tuple[str, float, float]] = []
        self.zones: dict[int, tuple[Any, float, F64]] = {}
        self.sent: list[Any] = []
        self._lock = threading.Lock()

    def on_phase(self, _job_id: str, phase: str) -> None:
        with self._lock:
            self.phases.append((phase, self._clock(), time.thread_time()))

    def on_zone(self, _job_id: str, out: Any) -> None:
        with self._lock:
            self.zones[out.zone] = (out.plan, out.plan_cpu_s, self._world.world_T_base.copy())

    def wrap_arm(self, arm: Any) -> None:
        execute = arm.execute

        def recorded(trajectory: Any, *args: Any, **kw: Any) -> Any:
            with self._lock:
                self.sent.append(trajectory)
            return execute(trajectory, *args, **kw)

        arm.execute = recorded


#: A robot part's clearance to a surface: (segment ends a_m, b_m (k, 3), radii (k,)) in
#: the base frame -> the least clearance over the k capsules (m).
PartClearance = Callable[[F64, F64, F64], float]


def plane_clearance(point_m: F64, normal: F64) -> PartClearance:
    """Capsules' clearance to a plane (positive: on the normal's side)."""

    def clear(a_m: F64, b_m: F64, radius_m: F64) -> float:
        d = np.minimum((a_m - point_m) @ normal, (b_m - point_m) @ normal)
        return float(np.min(d - radius_m))

    return clear


def plans_clearance_m(
    robot: Any,
    zones: dict[int, tuple[Any, float, F64]],
    surface: Callable[[F64], PartClearance],
) -> float:
    """The least clearance of the arm's collision capsules (`base_sweep.robot_parts`,
    without its added tool body) to a cage surface over the zones' plans (sampled every
    0.02 rad; the tool left out on the lines, where it reaches into the layer to tie).
    `surface(world_T_base)` gives the zone's clearance function in its base frame."""
    from motion.base_sweep import robot_parts
    from motion.collision import sample_indices

    best = math.inf
    for plan, _cpu, w_T_b in zones.values():
        if plan is None:
            continue
        clear = surface(w_T_b)
        for s in plan.segments:
            if s.kind == "tie":
                continue
            skip = () if s.kind == "transit" else (TOOL_GEOMETRY,)
            for q in s.trajectory.q_rad[sample_indices(s.trajectory.q_rad, 0.02)]:
                parts = robot_parts(robot, q)
                keep = [k for k, n in enumerate(parts.names) if n != "tool" and n not in skip]
                best = min(best, clear(parts.a_m[keep], parts.b_m[keep], parts.radius_m[keep]))
    return best


def _clearance(robot: Any, world: Any, zones: dict[int, tuple[Any, float, F64]]) -> float:
    """The least clearance to the true cage front over the zones' plans (see the module)."""
    n_w, p_w = world.scene.planes_world()["front"]

    def front(w_T_b: F64) -> PartClearance:
        b_T_w = np.linalg.inv(w_T_b)
        p_b = b_T_w[:3, :3] @ (p_w + FRONT_BAR_M * n_w) + b_T_w[:3, 3]
        return plane_clearance(p_b, b_T_w[:3, :3] @ n_w)

    return plans_clearance_m(robot, zones, front)


def _by_phase(
    phases: list[tuple[str, float, float]], t_end_s: float, cpu_end_s: float
) -> dict[str, list[tuple[float, float]]]:
    """Phase -> (sim s, CPU s) per occurrence; docking sub-states count as docking."""
    out: dict[str, list[tuple[float, float]]] = {}
    for k, (name, t0, c0) in enumerate(phases):
        if name == "done" or "/" in name:
            continue
        nxt = next((p for p in phases[k + 1 :] if "/" not in p[0]), None)
        t1, c1 = (t_end_s, cpu_end_s) if nxt is None else (nxt[1], nxt[2])
        out.setdefault(name, []).append((t1 - t0, c1 - c0))
    return out


def run_cycle(
    zones: int,
    seed: int,
    robot: str = "ur10e",
    tool_cycle_s: float = 1.2,
    zone_width_m: float | None = None,
    half_resolution: bool = False,
    timeout_s: float = 900.0,
) -> dict[str, Any]:
    from cell.assembly import START_OFFSET, build_cell
    from cell.config import config_from_dict
    from cell.jobs import JobRunner
    from cell.jobs.zones import zone_width_for
    from cell.journal import Journal
    from motion.trajectory import limit_violations

    if zones < 1:
        raise InputError(f"--zones {zones}: expected at least 1")
    if robot not in LAYOUTS:
        raise InputError(f"--robot {robot!r}: expected one of {sorted(LAYOUTS)}")
    if not (math.isfinite(tool_cycle_s) and tool_cycle_s > 0.0):
        raise InputError(f"--tool-cycle {tool_cycle_s}: expected a positive time (s)")
    t_wall0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench-cycle-") as tmp:
        journal_path = Path(tmp) / "journal.sqlite"
        cfg = config_from_dict(
            cycle_config(robot, seed, tool_cycle_s, half_resolution, journal_path)
        )
        # The zone width the job will use decides the cage's width and where the robot
        # starts: in front of the first zone, the cage ending a margin beyond the last.
        probe = build_cell(cfg)
        width = zone_width_m if zone_width_m is not None else zone_width_for(probe)
        dx, dy, yaw = START_OFFSET
        cage_w = zones * width + 2 * CAGE_MARGIN_M
        start = (1.5 - probe.standoff_m + dx, (zones - 1) * width / 2 + dy, yaw)
        cell = build_cell(cfg, start_pose=start, cage_width_m=cage_w)
        cell.connect()
        rec_ = _Recorder(cell.now_s, cell.world)
        rec_.wrap_arm(cell.arm)
        journal = Journal(journal_path)
        runner = JobRunner(cell, journal, on_zone=rec_.on_zone)
        runner.on_phase = rec_.on_phase
        runner.start()
        try:
            spec: dict[str, Any] = {"kind": "cage", "zones": zones}
            if zone_width_m is not None:
                spec["zone_width_m"] = zone_width_m
            job = runner.wait(runner.submit(spec).job_id, timeout_s)
        finally:
            runner.shutdown()
            cell.close()
            journal.close()
    t_end = rec_.phases[-1][1] if rec_.phases else 0.0
    t0 = rec_.phases[0][1] if rec_.phases else 0.0
    phases = _by_phase(rec_.phases, t_end, rec_.phases[-1][2] if rec_.phases else 0.0)
    ties = [i for i in job.results.intersections if i.tie == "ok"]
    n = len(ties)

    def per_tie(key: str) -> float:
        return statistics.fmean(i.timings_s.get(key, 0.0) for i in ties) if ties else 0.0

    def per_zone(name: str, cpu: bool = False) -> float:
        rows = phases.get(name, [])
        return sum(r[1 if cpu else 0] for r in rows) / zones

    tying_s = sum(r[0] for r in phases.get("tying", []))
    job_s = t_end - t0
    violations = sum(len(limit_violations(t, cell.robot.limits)) for t in rec_.sent)
    plan_cpu = [cpu for _plan, cpu, _T in rec_.zones.values()]
    by_phase = {
        "transit": per_tie("transit_s"),
        "approach": per_tie("approach_s"),
        "tool": per_tie("tie_s"),
        "retract": per_tie("retract_s"),
    }
    return {
        "robot": robot,
        "zones": zones,
        "seed": seed,
        "tool_cycle_s": tool_cycle_s,
        "zone_width_m": width,
        "zone_width_given": zone_width_m is not None,
        "cage_width_m": cage_w,
        "state": str(job.state.value),
        "reason": job.reason,
        "tied": n,
        "total": job.progress.total,
        "skipped": sum(1 for i in job.results.intersections if i.tie == "skipped"),
        "ties_per_hour": {
            "end_to_end": 3600.0 * n / job_s if job_s > 0 else 0.0,
            "in_zone": 3600.0 * n / tying_s if tying_s > 0 else 0.0,
        },
        "seconds_per_tie": {**by_phase, "sum": sum(by_phase.values())},
        "seconds_per_zone": {
            "docking": per_zone("docking"),
            "perception": per_zone("perceiving"),
            "planning": per_zone("planning"),
            "tying": per_zone("tying"),
            "base_shift": sum(r[0] for r in phases.get("moving", [])) / max(zones - 1, 1),
        },
        "planning_cpu_ms": {
            "per_tie": 1e3 * sum(plan_cpu) / max(n, 1),
            "per_zone_mean": 1e3 * statistics.fmean(plan_cpu) if plan_cpu else 0.0,
            "per_zone_max": 1e3 * max(plan_cpu, default=0.0),
        },
        "perception_cpu_ms_per_zone": 1e3 * per_zone("perceiving", cpu=True),
        "limits_violations": violations,
        "trajectories_sent": len(rec_.sent),
        "min_clearance_m": _clearance(cell.robot, cell.world, rec_.zones),
        "job_sim_s": job_s,
        "wall_s": time.perf_counter() - t_wall0,
    }


def _print_table(res: dict[str, Any], console: Console) -> None:
    tph, tie, zone = res["ties_per_hour"], res["seconds_per_tie"], res["seconds_per_zone"]
    cpu = res["planning_cpu_ms"]
    ur10e = res["robot"] == "ur10e"
    rows = [
        ("job", f"{res['state']} {res['tied']}/{res['total']} tied", "all tied", res["state"] == "done" and res["tied"] == res["total"]),
        ("ties/h in zone", f"{tph['in_zone']:.0f}", ">= 1100" if ur10e else "", tph["in_zone"] >= 1100 or not ur10e),
        ("ties/h end to end", f"{tph['end_to_end']:.0f}", ">= 900" if ur10e else "", tph["end_to_end"] >= 900 or not ur10e),
        ("s/tie transit, approach, tool, retract", " / ".join(f"{tie[k]:.2f}" for k in ("transit", "approach", "tool", "retract")), "", True),
        ("s/zone docking, perception, base shift", " / ".join(f"{zone[k]:.2f}" for k in ("docking", "perception", "base_shift")), "", True),
        ("planning CPU ms per zone (max)", f"{cpu['per_zone_max']:.0f}", "<= 150", cpu["per_zone_max"] <= 150.0),
        ("planning CPU ms per tie", f"{cpu['per_tie']:.1f}", "", True),
        ("limits violations", str(res["limits_violations"]), "0", res["limits_violations"] == 0),
        ("min clearance to the cage (m)", f"{res['min_clearance_m']:.3f}", "> 0", res["min_clearance_m"] > 0.0),
        ("zone width (m)", f"{res['zone_width_m']:.3f}" + ("" if res["zone_width_given"] else " (from reach and view)"), "", True),
    ]  # fmt: skip
    title = (
        f"bench cycle: {res['robot']}, {res['zones']} zone(s), seed {res['seed']}, "
        f"tool {res['tool_cycle_s']:.2f} s (sim clock)"
    )
    print_checks(title, rows, console)


def register(app: typer.Typer) -> None:
    @app.command("cycle")
    def cycle_cmd(
        zones: Annotated[int, typer.Option("--zones", help="Zones of the cage job.")] = 4,
        seed: Annotated[int, typer.Option("--seed", help="Seed of the simulated cell.")] = 0,
        robot: Annotated[str, typer.Option("--robot", help="ur10e or ur5e.")] = "ur10e",
        tool_cycle: Annotated[
            float, typer.Option("--tool-cycle", help="The tying tool's cycle time (s).")
        ] = 1.2,
        zone_width: Annotated[
            float | None,
            typer.Option("--zone-width", help="Zone width (m); default: from reach and view."),
        ] = None,
        half_resolution: Annotated[
            bool, typer.Option("--half-resolution", help="Render at 640x360 (faster).")
        ] = False,
        json_out: Annotated[
            Path | None, typer.Option("--json", help="Write the figures here.")
        ] = None,
    ) -> None:
        """Ties per hour of a whole cage job in the sim (sim clock), by phase."""
        res = run_cycle(zones, seed, robot, tool_cycle, zone_width, half_resolution)
        if json_out is not None:
            json_out.parent.mkdir(parents=True, exist_ok=True)
            json_out.write_text(json.dumps(res, indent=2) + "\n")
        _print_table(res, Console())
