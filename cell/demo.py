"""`rebar-cell demo`: the whole cell as a dry run, through the real zenoh API.

It starts the cell service with every driver simulated (UR10e on the mobile base, an
eye-in-hand D435-like camera, the tying tool, a synthetic cage that stands offset and
turned from the docking pose), listening on a free loopback port only. A separate zenoh
client session submits a `cage` job for 2 zones and shows its live progress; the service
docks (closed loop on SC-RANSAC), perceives, plans and ties each zone and moves the base
along the cage between them. The report goes to `runs/<timestamp>/`:

- `summary.json`: per zone and per intersection the order, pose (`base_T_tcp`), tie result
  and timings; the docking residuals; the job record; wall time.
- `overlay_zone<k>.png`: detections, S-path and pose axes on the zone's frame.
- `plan_zone<k>.png`: the zone's joint trajectories.
- `job.mcap`: RGB and depth images, point cloud, transforms (world, base, flange, camera,
  targets) and the plan, recorded with foxglove-sdk (opens in Foxglove).
- `journal.sqlite`: the service's job journal.
"""

from __future__ import annotations

import json
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console

console = Console()


def register(app: typer.Typer) -> None:
    app.command("demo")(demo)


def run_demo(
    out_root: Path,
    seed: int,
    zones: int | None = None,
    half_resolution: bool = False,
    timeout_s: float = 240.0,
    show_progress: bool = True,
    site: Path | None = None,
) -> tuple[Path, dict[str, Any]]:
    """`site`: a site description file (`cell.sim_site`); None: the built-in cage.
    `zones`: None takes the site's `job.zones` (2 without a site)."""
    from cell.assembly import camera_intrinsics
    from cell.cli.service import follow_with_progress
    from cell.config import config_from_dict
    from cell.report import JobRecorder
    from cell.service import CellClient, CellService, free_tcp_endpoint
    from cell.sim_site import load_site

    t_start = time.perf_counter()
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    out = out_root / stamp
    k = 1
    while out.exists():
        k += 1
        out = out_root / f"{stamp}-{k}"
    # The site is read (and its errors raised) before anything is written.
    site_desc = load_site(site) if site is not None else None
    if zones is None:
        zones = site_desc.job.zones if site_desc is not None else 2
    job_spec = site_desc.job.spec() if site_desc is not None else {"kind": "cage"}
    job_spec["zones"] = zones
    out.mkdir(parents=True)
    endpoint = free_tcp_endpoint()
    sim: dict[str, Any] = {"seed": seed, "time_scale": 0.0}
    if site_desc is not None:
        sim["site"] = site_desc.model_dump()
    cfg = config_from_dict(
        {
            "cell_id": "demo",
            "zenoh": {"listen": [endpoint]},
            "sim": sim,
            "journal_path": str(out / "journal.sqlite"),
        },
        source="of the demo" + (f" with site {str(site)!r}" if site is not None else ""),
    )
    intr = camera_intrinsics(cfg)
    if half_resolution:
        intr = intr.scaled(0.5)
    service = CellService(cfg, intrinsics=intr)
    recorder = JobRecorder(out, service.cell)
    service.runner.on_zone = recorder.on_zone
    service.runner.on_base_motion = recorder.on_base_motion
    world = service.cell.world
    start_T = world.world_T_base.copy()
    service.start()
    try:
        with CellClient(cfg.cell_id, [endpoint], timeout_s=15.0) as client:
            if not client.wait_alive(10.0):
                raise RuntimeError("the demo service did not come up")
            t_job = time.perf_counter()
            rec = client.submit(job_spec)
            if show_progress:
                rec = follow_with_progress(client, rec, timeout_s)
            else:
                rec = client.follow(rec["job_id"], timeout_s)
            job_wall_s = time.perf_counter() - t_job
    finally:
        service.close()
        recorder.close()

    results = rec["results"]
    zones_out = []
    for z in range(zones):
        ix = [i for i in results["intersections"] if i["zone"] == z]
        dock = [d for d in results["docking"] if d["zone"] == z]
        zinfo = recorder.zones.get(z, {})
        zones_out.append(
            {
                "zone": z,
                "docking": dock[0] if dock else None,
                "intersections": sorted(ix, key=lambda i: i["order"]),
                "tied": sum(1 for i in ix if i["tie"] == "ok"),
                "skipped": sum(1 for i in ix if i["tie"] == "skipped"),
                "plan": zinfo.get("plan"),
                "perception_timings_ms": (zinfo.get("perception") or {}).get("timings_ms"),
                "world_T_base_at_perception": zinfo.get("world_T_base"),
                "overlay": f"overlay_zone{z}.png",
                "plan_plot": f"plan_zone{z}.png",
            }
        )
    summary: dict[str, Any] = {
        "seed": seed,
        "site": site_desc.name if site_desc is not None else None,
        "cell_id": cfg.cell_id,
        "endpoint": endpoint,
        "camera": {"height": intr.height, "width": intr.width, "mount": cfg.camera.mount},
        "start_world_T_base": start_T.tolist(),
        "job": {k: v for k, v in rec.items() if k != "results"},
        "zones": zones_out,
        "report_errors": recorder.errors,
        "base_poses_recorded": recorder.base_poses_recorded,
        "job_wall_s": job_wall_s,
        "wall_time_s": time.perf_counter() - t_start,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return out, summary


def demo(
    out_dir: Annotated[Path, typer.Option(help="where runs/<timestamp>/ goes")] = Path("runs"),
    seed: Annotated[int, typer.Option()] = 0,
    zones: Annotated[
        int | None, typer.Option(help="zones of the cage job (default: the site's, else 2)")
    ] = None,
    half_resolution: Annotated[
        bool, typer.Option("--half-resolution", help="render at half resolution (faster)")
    ] = False,
    site: Annotated[
        Path | None,
        typer.Option(
            "--site",
            help="a site description (TOML, deploy/sites/README.md); default: the built-in cage",
        ),
    ] = None,
) -> None:
    """Run the dry-run demo (service + client over zenoh, a 2-zone cage job) and report."""
    out, summary = run_demo(out_dir, seed, zones=zones, half_resolution=half_resolution, site=site)
    job = summary["job"]
    for z in summary["zones"]:
        d = z["docking"] or {}
        console.print(
            f"zone {z['zone']}: docked in {d.get('iterations', '?')} iteration(s) (heading "
            f"{(d.get('heading_err_rad') or 0) * 57.2958:.3f} deg, distance error "
            f"{(d.get('distance_err_m') or 0) * 1e3:.1f} mm); tied {z['tied']}, skipped {z['skipped']}"
        )
    console.print(
        f"[bold]rebar-cell demo[/]: cage job {job['job_id']} [bold]{job['state']}[/]"
        + (f" ({job['reason']})" if job.get("reason") else "")
        + f", {job['progress']['done']}/{job['progress']['total']} tied, in "
        f"{summary['wall_time_s']:.1f} s wall"
    )
    console.print(
        f"report written to [bold]{out}[/] (summary.json, overlay_zone*.png, plan_zone*.png, "
        "job.mcap)"
    )
    if job["state"] != "done":
        raise typer.Exit(1)
