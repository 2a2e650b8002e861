"""`rebar-cell bench jobs`: whole cage jobs over a matrix of simulated sites.

For each site (`cell.sim_site`, the shipped matrix in `deploy/sites/`) it starts the cell
service on a loopback port with every driver simulated in that site's world, submits the
site's cage job from a zenoh client and follows it to its end, as `rebar-cell demo
--site` does. The job is then scored against the simulator's truth, never against what the
cell believes:

- `visible`: true front-layer crossings inside the job's bands (the zones' width along the
  cage from the first zone's stand, less `BAND_EDGE_TOL_M` at the two outer ends where
  docking error decides which side a crossing falls) that a zone's capture saw (rendered
  ground truth: at least `MIN_VISIBLE_FRACTION` of the crossing unoccluded and
  `MIN_IN_IMAGE_FRACTION` of it inside the image, its centre in the inner `VIEW_FRACTION`
  of the image);
- `reachable`: of those, the ones the cell's own planner (`motion.plan.plan_tying`: IK,
  joint limits, the collision model) plans on their own from the survey pose at the true
  base pose of the zone whose band holds them (near a seam, or where that zone did not
  see them: of any zone that did), against the true cage front; `tied_over_reachable`
  is the share of them that were tied;
- `double_ties`: true crossings tied more than once; `false_ties`: ties nowhere near a
  true crossing (`MATCH_TOL_M`);
- `min_clearance_m`: the least clearance of the robot to the true cage front over every
  plan (`bench cycle`'s measure; a column's: to its true cylinder), against the configured
  clearance the planner keeps (`robot.arm_clearance_m`; base moves keep
  `robot.base_clearance_m`, which the job's own sweep check enforces);
- `docking`: per zone the job's own residuals and the true ones (the base's heading to the
  true layer, and its distance to the layer at the survey height less the stand-off);
- `ties_per_hour`: tied over the job's time on the sim clock (first docking to the end).

A site is `expected` when its job ends as its description says (`expect.state`, and for
a failure the phrase its reason holds), and `ok` when it is expected and, if done, meets
the targets (tied / reachable >= 0.99, no double tie, clearance >= the configured one).
"""

from __future__ import annotations

import dataclasses
import json
import math
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import numpy.typing as npt
import typer
from rich.console import Console
from rich.table import Table

from rebar_common.errors import InputError

F64 = npt.NDArray[np.float64]

#: A tie is matched to the nearest true crossing within this (m).
MATCH_TOL_M = 0.03
#: Crossings this close to the outer ends of the job's bands are left out of the scores.
BAND_EDGE_TOL_M = 0.04
#: A crossing counts as seen when this share of its silhouette is unoccluded in view...
MIN_VISIBLE_FRACTION = 0.5
#: ... and this share of it lies inside the image (one the image edge cuts is not whole
#: in view, and perception poses only whole ones).
MIN_IN_IMAGE_FRACTION = 0.9
#: Target of `tied / reachable` on every site that is done.
MIN_TIED_OVER_REACHABLE = 0.99


class _Hooks:
    """The runner's hooks: each zone's plan and capture (with the true base pose then),
    and the job's phases on the sim clock."""

    def __init__(self, cell: Any) -> None:
        self.cell = cell
        self.zones: dict[int, dict[str, Any]] = {}
        self.phases: list[tuple[str, float]] = []
        self._lock = threading.Lock()

    def on_zone(self, _job_id: str, out: Any) -> None:
        with self._lock:
            self.zones[out.zone] = {
                "plan": out.plan,
                "q_capture": out.q_capture,
                "base_T_cam": out.base_T_cam,
                "world_T_base": self.cell.world.world_T_base.copy(),
            }

    def on_phase(self, _job_id: str, phase: str) -> None:
        with self._lock:
            self.phases.append((phase, float(self.cell.now_s())))


def _reachable(cell: Any, base_T_obj: F64, base_T_world: F64, q_survey: F64, checker: Any) -> bool:
    """The cell's own planner, with the cell's plan options and collision model, plans
    this one true crossing from the job's survey pose against the true cage front,
    placed as the tie step places the perceived one (`tie.cage_planes`)."""
    from cell.jobs.tie import cage_planes, plan_options
    from motion.plan import plan_tying

    n_w, p_w = cell.world.scene.planes_world()["front"]
    n_b = base_T_world[:3, :3] @ n_w
    p_b = base_T_world[:3, :3] @ p_w + base_T_world[:3, 3]
    cage, transit = cage_planes(p_b, n_b)
    plan = plan_tying(
        cell.robot,
        [base_T_obj],
        q_survey,
        cage=cage,
        transit_cage=transit,
        options=dataclasses.replace(plan_options(cell), return_to_start=False),
        ik=cell.ik,
        checker=checker,
        rng=np.random.default_rng(0),
    )
    return len(plan.tied) == 1


def _facing(world_T_obj: F64, world_T_base: F64) -> F64:
    """The crossing's pose with its z toward the base (the tool approaches along -z)."""
    T = world_T_obj.copy()
    to_base = world_T_base[:3, 3] - T[:3, 3]
    if T[:3, 2] @ to_base < 0.0:
        T[:3, 1] *= -1.0
        T[:3, 2] *= -1.0
    return T


def score_job(cell: Any, hooks: _Hooks, rec: dict[str, Any], zone_width_m: float) -> dict[str, Any]:
    """Truth scores of a finished job (see the module docstring)."""
    from cell.bench.cycle import _clearance
    from cell.jobs.zones import VIEW_FRACTION
    from drivers.sim.render import render

    world, scene = cell.world, cell.world.scene
    results = rec.get("results") or {}
    zones = sorted(hooks.zones)
    direction = (rec.get("spec") or {}).get("direction", "right")
    sign = -1.0 if direction == "right" else 1.0
    targets = list(scene.targets)
    p_w = np.array([t.world_T_obj[:3, 3] for t in targets]) if targets else np.zeros((0, 3))
    visible = np.zeros(len(targets), dtype=bool)
    reachable = np.zeros(len(targets), dtype=bool)
    in_band = np.zeros(len(targets), dtype=bool)
    # The zone whose band holds each crossing, and whether it lies near a band's inner
    # edge (there the job may tie it from either neighbour).
    owner = np.zeros(len(targets), dtype=int)
    near_edge = np.zeros(len(targets), dtype=bool)
    n_zones = int((rec.get("spec") or {}).get("zones", 1))
    if zones:
        w_T_b0 = hooks.zones[zones[0]]["world_T_base"]
        lat = w_T_b0[:3, 1]  # the base's left, along the cage once docked
        s = (p_w - w_T_b0[:3, 3]) @ lat
        # Zone k's band is centred k zone widths along the cage from zone 0's stand.
        centres = [sign * zone_width_m * k for k in range(n_zones)]
        lo = min(centres) - 0.5 * zone_width_m + BAND_EDGE_TOL_M
        hi = max(centres) + 0.5 * zone_width_m - BAND_EDGE_TOL_M
        in_band = (s > lo) & (s < hi)
        c = np.asarray(centres)
        owner = np.argmin(np.abs(s[:, None] - c[None, :]), axis=1)
        inner = (c[1:] + c[:-1]) / 2.0
        if len(inner):
            near_edge = np.min(np.abs(s[:, None] - inner[None, :]), axis=1) < BAND_EDGE_TOL_M
    seen_by: dict[int, list[int]] = {}
    rng = np.random.default_rng(0)
    intr = cell.intrinsics
    for z in zones:
        info = hooks.zones[z]
        w_T_b = info["world_T_base"]
        w_T_c = w_T_b @ info["base_T_cam"]
        frame = render(scene, w_T_c, intr, rng, with_gt=True)
        u_lo = (1.0 - VIEW_FRACTION) / 2.0 * intr.width
        u_hi = intr.width - u_lo
        v_lo = (1.0 - VIEW_FRACTION) / 2.0 * intr.height
        v_hi = intr.height - v_lo
        for gt in frame.targets:
            k = gt.target_index
            u, v = gt.center_px
            seen = (
                gt.px_count_all > 0
                and gt.px_count_in_image >= MIN_IN_IMAGE_FRACTION * gt.px_count_all
                and gt.px_count_visib >= MIN_VISIBLE_FRACTION * gt.px_count_all
                and u_lo <= u <= u_hi
                and v_lo <= v <= v_hi
            )
            if seen and in_band[k]:
                visible[k] = True
                seen_by.setdefault(k, []).append(z)
    from motion.collision import CollisionChecker

    checker = CollisionChecker(cell.robot, cage_margin_m=cell.config.robot.arm_clearance_m)
    for k, by in seen_by.items():
        # Reachable from the stand of the zone that ties it: its own band's, unless that
        # zone did not see it or it lies near the seam (then any zone that saw it).
        own = int(owner[k])
        for z in [own] if own in by and not near_edge[k] else by:
            info = hooks.zones[z]
            w_T_b = info["world_T_base"]
            b_T_w = np.linalg.inv(w_T_b)
            T = b_T_w @ _facing(targets[k].world_T_obj, w_T_b)
            if _reachable(cell, T, b_T_w, info["q_capture"], checker):
                reachable[k] = True
                break
    # Ties in the world: the zone's true base pose at its capture (the base stands still
    # while it ties) and the tie's position in that base frame.
    tie_count = np.zeros(len(targets), dtype=int)
    false_ties = 0
    tied_total = 0
    for r in results.get("intersections", []):
        if r["tie"] != "ok" or r["zone"] not in hooks.zones:
            continue
        tied_total += 1
        w_T_b = hooks.zones[r["zone"]]["world_T_base"]
        p = w_T_b[:3, :3] @ np.asarray(r["position_base_m"]) + w_T_b[:3, 3]
        if len(targets) == 0:
            false_ties += 1
            continue
        d = np.linalg.norm(p_w - p, axis=1)
        k = int(np.argmin(d))
        if d[k] <= MATCH_TOL_M:
            tie_count[k] += 1
        else:
            false_ties += 1
    n_reach = int(reachable.sum())
    tied_reach = int(((tie_count > 0) & reachable).sum())
    plans = {
        z: (hooks.zones[z]["plan"], 0.0, hooks.zones[z]["world_T_base"])
        for z in zones
        if hooks.zones[z]["plan"] is not None
    }
    if not plans:
        clearance = math.inf
    elif _column_axis_w(scene) is not None:
        clearance = _column_clearance(cell, plans)
    else:
        clearance = _clearance(cell.robot, world, plans)
    t_phase = [t for name, t in hooks.phases]
    job_s = (t_phase[-1] - t_phase[0]) if len(t_phase) >= 2 else 0.0
    return {
        "tied": tied_total,
        "visible": int(visible.sum()),
        "reachable": n_reach,
        "tied_reachable": tied_reach,
        "tied_over_reachable": tied_reach / n_reach if n_reach else None,
        "double_ties": int((tie_count > 1).sum()),
        "false_ties": false_ties,
        "skipped": sum(1 for r in results.get("intersections", []) if r["tie"] == "skipped"),
        "min_clearance_m": clearance if math.isfinite(clearance) else None,
        "docking": _docking(cell, hooks, results),
        "ties_per_hour": 3600.0 * tied_total / job_s if job_s > 0 else 0.0,
        "job_sim_s": job_s,
    }


def _column_axis_w(scene: Any) -> tuple[F64, F64, float] | None:
    """A column cage's axis in the world (a point, the unit direction) and its radius to
    the front layer's mid-surface; None for a flat cage."""
    wrap = scene.cage.wrap if scene.cage is not None else None
    if wrap is None:
        return None
    w_T_cage = scene.world_T_cage
    centre = w_T_cage[:3, :3] @ np.array([0.0, 0.0, -wrap.radius_m]) + w_T_cage[:3, 3]
    return centre, w_T_cage[:3, 1], float(wrap.radius_m)


def _column_clearance(cell: Any, plans: dict[int, tuple[Any, float, F64]]) -> float:
    """`bench cycle`'s clearance measure against a column cage's true front surface (the
    cylinder through its front bars' fronts), not a plane: the tool reaching round the
    curve comes behind the tangent plane at the front, never into the column."""
    from cell.bench.cycle import FRONT_BAR_M, PartClearance, plans_clearance_m

    column = _column_axis_w(cell.world.scene)
    assert column is not None
    centre_w, axis_w, radius = column
    radius += FRONT_BAR_M
    t = np.linspace(0.0, 1.0, 7)[None, :, None]  # points along each capsule

    def cylinder(w_T_b: F64) -> PartClearance:
        a_b = w_T_b[:3, :3].T @ axis_w
        c_b = w_T_b[:3, :3].T @ (centre_w - w_T_b[:3, 3])

        def clear(a_m: F64, b_m: F64, radius_m: F64) -> float:
            rel = a_m[:, None, :] + t * (b_m - a_m)[:, None, :] - c_b
            radial = np.linalg.norm(rel - (rel @ a_b)[..., None] * a_b, axis=2)
            return float(np.min(radial.min(axis=1) - radius - radius_m))

        return clear

    return plans_clearance_m(cell.robot, plans, cylinder)


def _docking(cell: Any, hooks: _Hooks, results: dict[str, Any]) -> list[dict[str, Any]]:
    """Per zone: the job's own residuals and the true ones at the zone's capture."""
    from cell.jobs.zones import survey_height_m

    n_w, p_w = cell.world.scene.planes_world()["front"]
    tcp_h = survey_height_m(cell)
    column = _column_axis_w(cell.world.scene)
    out = []
    for d in results.get("docking", []):
        row: dict[str, Any] = {
            "zone": d["zone"],
            "ok": d["ok"],
            "iterations": d["iterations"],
            "heading_err_deg": math.degrees(d["heading_err_rad"])
            if d.get("heading_err_rad") is not None
            else None,
            "distance_err_m": d.get("distance_err_m"),
        }
        z = hooks.zones.get(d["zone"])
        if z is not None and column is not None:
            # A column: the base faces its axis, its front the stand-off away.
            w_T_b = z["world_T_base"]
            centre_w, _axis, radius = column
            to = centre_w - w_T_b[:3, 3]
            fwd = w_T_b[:3, 0]
            row["true_heading_err_deg"] = math.degrees(
                math.atan2(float(fwd[0] * to[1] - fwd[1] * to[0]), float(fwd[:2] @ to[:2]))
            )
            row["true_distance_m"] = float(np.hypot(to[0], to[1])) - radius
        elif z is not None:
            w_T_b = z["world_T_base"]
            fwd = w_T_b[:3, 0]
            into = -np.array([n_w[0], n_w[1], 0.0])
            if np.linalg.norm(into) > 1e-6:
                into /= np.linalg.norm(into)
                row["true_heading_err_deg"] = math.degrees(
                    math.atan2(float(np.cross(fwd, into)[2]), float(fwd @ into))
                )
                # Along the base's forward axis at the survey height, to the true layer.
                o = w_T_b[:3, 3] + np.array([0.0, 0.0, tcp_h])
                denom = float(fwd @ n_w)
                if abs(denom) > 1e-6:
                    row["true_distance_m"] = float((p_w - o) @ n_w / denom)
        out.append(row)
    return out


def run_site(path: Path, seed: int, timeout_s: float = 420.0) -> dict[str, Any]:
    """One site's cage job through the service on loopback, scored (module docstring)."""
    from cell.assembly import camera_intrinsics
    from cell.config import config_from_dict
    from cell.service import CellClient, CellService, free_tcp_endpoint
    from cell.sim_site import load_site

    site = load_site(path)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench-jobs-") as tmp:
        endpoint = free_tcp_endpoint()
        cfg = config_from_dict(
            {
                "cell_id": "benchjobs",
                "zenoh": {"listen": [endpoint]},
                "sim": {"seed": seed, "time_scale": 0.0, "site": site.model_dump()},
                "journal_path": str(Path(tmp) / "journal.sqlite"),
            },
            source=f"of site {site.name!r}",
        )
        service = CellService(cfg, intrinsics=camera_intrinsics(cfg))
        cell = service.cell
        hooks = _Hooks(cell)
        service.runner.on_zone = hooks.on_zone
        service.runner.on_phase = hooks.on_phase
        service.start()
        try:
            with CellClient(cfg.cell_id, [endpoint], timeout_s=15.0) as client:
                if not client.wait_alive(10.0):
                    raise RuntimeError(f"site {site.name}: the service did not come up")
                rec = client.submit(site.job.spec())
                rec = client.follow(rec["job_id"], timeout_s)
        finally:
            service.close()
        # The job sizes its zones from the grid its first docking saw (`runner._zone_width`)
        # and keeps the width in its spec; a job that failed before has none, and no zone.
        width = (rec.get("spec") or {}).get("zone_width_m")
        scores = score_job(cell, hooks, rec, float(width or 0.0))
    state = str(rec["state"])
    reason = rec.get("reason")
    exp = site.expect
    expected = state == exp.state and (
        exp.reason is None or (reason is not None and exp.reason in reason)
    )
    meets = True
    if state == "done":
        ratio = scores["tied_over_reachable"]
        clear = scores["min_clearance_m"]
        meets = (
            (ratio is None or ratio >= MIN_TIED_OVER_REACHABLE)
            and scores["double_ties"] == 0
            and scores["false_ties"] == 0
            and (clear is None or clear >= cfg.robot.arm_clearance_m)
        )
    return {
        "site": site.name,
        "file": str(path),
        "seed": seed,
        "zones": site.job.zones,
        "zone_width_m": width,
        "state": state,
        "reason": reason,
        "expected_state": exp.state,
        "expected_reason": exp.reason,
        "expected": expected,
        "ok": expected and meets,
        **scores,
        "configured_clearance_m": cfg.robot.arm_clearance_m,
        "wall_s": time.perf_counter() - t0,
    }


def worst_of(rows: list[dict[str, Any]]) -> dict[str, Any]:
    done = [r for r in rows if r["state"] == "done"]
    ratios = [r["tied_over_reachable"] for r in done if r["tied_over_reachable"] is not None]
    clear = [r["min_clearance_m"] for r in done if r["min_clearance_m"] is not None]
    dock = [
        abs(d[k])
        for r in done
        for d in r["docking"]
        for k in ("true_heading_err_deg",)
        if d.get(k) is not None
    ]
    dist = [
        abs(d["distance_err_m"])
        for r in done
        for d in r["docking"]
        if d.get("distance_err_m") is not None
    ]
    return {
        "all_ok": all(r["ok"] for r in rows),
        "all_expected": all(r["expected"] for r in rows),
        "done": len(done),
        "failed_as_expected": sum(1 for r in rows if r["state"] != "done" and r["expected"]),
        "tied_over_reachable": min(ratios) if ratios else None,
        "double_ties": max((r["double_ties"] for r in rows), default=0),
        "false_ties": max((r["false_ties"] for r in rows), default=0),
        "min_clearance_m": min(clear) if clear else None,
        "docking_true_heading_err_deg": max(dock) if dock else None,
        "docking_distance_err_m": max(dist) if dist else None,
        "ties_per_hour": min((r["ties_per_hour"] for r in done), default=None),
        "median_ties_per_hour": statistics.median([r["ties_per_hour"] for r in done])
        if done
        else None,
    }


def run_jobs(selection: str, seed: int) -> dict[str, Any]:
    from cell.sim_site import resolve_sites

    t0 = time.perf_counter()
    rows = [run_site(p, seed) for p in resolve_sites(selection)]
    return {
        "seed": seed,
        "sites": rows,
        "worst": worst_of(rows),
        "targets": {
            "tied_over_reachable": MIN_TIED_OVER_REACHABLE,
            "double_ties": 0,
            "min_clearance_m": "configured_clearance_m",
        },
        "wall_s": time.perf_counter() - t0,
    }


def _print_table(res: dict[str, Any], console: Console) -> None:
    t = Table(title=f"bench jobs, seed {res['seed']} (sim clock)")
    for col in (
        "site",
        "state",
        "tied",
        "reach",
        "vis",
        "tied/reach",
        "2x",
        "clear m",
        "dock deg/mm",
        "ties/h",
        "ok",
    ):
        t.add_column(col)
    for r in res["sites"]:
        dk = r["docking"]
        hd = max((abs(d.get("true_heading_err_deg") or 0.0) for d in dk), default=0.0)
        dm = max((abs(d.get("distance_err_m") or 0.0) for d in dk), default=0.0)
        ratio = r["tied_over_reachable"]
        clear = r["min_clearance_m"]
        t.add_row(
            r["site"],
            r["state"] + ("" if r["state"] == "done" else f" ({(r['reason'] or '')[:48]})"),
            str(r["tied"]),
            str(r["reachable"]),
            str(r["visible"]),
            "-" if ratio is None else f"{ratio:.3f}",
            str(r["double_ties"]),
            "-" if clear is None else f"{clear:.3f}",
            f"{hd:.2f}/{dm * 1e3:.1f}" if dk else "-",
            f"{r['ties_per_hour']:.0f}",
            "yes" if r["ok"] else "NO",
        )
    console.print(t)
    console.print(f"all ok: {res['worst']['all_ok']}, wall {res['wall_s']:.0f} s")


def register(app: typer.Typer) -> None:
    @app.command("jobs")
    def jobs_cmd(
        sites: Annotated[
            str,
            typer.Option("--sites", help="'all', or site names / site files, comma-separated."),
        ] = "all",
        seed: Annotated[int, typer.Option("--seed", help="Seed of the simulated cells.")] = 0,
        json_out: Annotated[
            Path | None, typer.Option("--json", help="Write the figures here.")
        ] = None,
    ) -> None:
        """Whole cage jobs over a matrix of simulated sites, scored against the truth."""
        if seed < 0:
            raise InputError(f"--seed {seed}: expected a non-negative seed")
        res = run_jobs(sites, seed)
        if json_out is not None:
            json_out.parent.mkdir(parents=True, exist_ok=True)
            json_out.write_text(json.dumps(res, indent=2) + "\n")
        _print_table(res, Console(width=max(Console().width, 150)))
        if not res["worst"]["all_ok"]:
            raise typer.Exit(1)
