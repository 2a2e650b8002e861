"""`rebar-cell bench site --cells N --zones Z --seed S`: a site of N simulated cells on one
cage of Z zones, every part a separate process on loopback: a zenoh router (a Python
session in router mode), N cell services (peers, fully simulated, the sim world being the
site frame: every cell's world holds the same cage, seeded alike) and the coordinator (a
client). The bench submits one site job for the whole cage and follows it to its end.

- `--kill-cell K --at S`: SIGKILL cell K the first time, from S s (wall) after the submit,
  that it is in the middle of a zone (it has tied in the zone it holds); it stays dead.
- `--restart-coordinator-at S`: SIGKILL the coordinator S s after the submit, start it
  again on the same journal a second later.
- `--restart-router-at S`: SIGKILL the router, start it again on the same port 2 s later.

Figures on the sim clock. The cells run on virtual clocks (time only passes while a robot
works; `bench cycle`'s clock), which the live run's wall-clock schedule does not follow, so
the site's figures come from the zone durations the cells measured (each zone job's span
on its cell's clock, drive along the cage included) scheduled in sim time by the
coordinator's own planner (`planner.plan_blocks`, `planner.next_zone`, the same minimum
separation; a killed cell's zone comes free a lease ttl after it stopped): `ties_per_hour`
(site and per cell), `utilisation` (each cell's busy time over the site's makespan),
`makespan_sim_s`. From the live run: `reassignments`, `zones_lost` (zones not done),
`double_ties` (ties whose true tool position, from each cell's simulated tool, lies within
DOUBLE_TIE_M of an earlier tie), `unconfirmed_started` (ledger `started` rows without a
result: never tied again by anyone), the job's state and the wall time.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import typer

from cell.site.figures import figures
from cell.site.planner import CellPlace, Zone, plan_blocks
from cell.site.schemas import SEAM_CLEARANCE_M
from rebar_common.errors import InputError

CAGE_MARGIN_M = 0.35
#: The ur10e layout of `bench cycle`.
STANDOFF_M = 1.10
SURVEY_TCP_DISTANCE_M = 0.55
START_OFFSET = (-0.035, 0.02, math.radians(2.5))
CAGE_DISTANCE_M = 1.5
HALF = {"fx": 455.0, "fy": 455.0, "cx": 320.0, "cy": 180.0, "width": 640, "height": 360}
REPO = Path(__file__).resolve().parents[2]


def _toml(data: dict[str, Any], prefix: str = "") -> str:
    """A small TOML writer for the bench's configs (tables, scalars, lists of scalars and
    arrays of tables)."""
    plain, tables, arrays = [], [], []
    for k, v in data.items():
        if isinstance(v, dict):
            tables.append((k, v))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            arrays.append((k, v))
        else:
            plain.append(f"{k} = {json.dumps(v)}")
    out = "\n".join(plain) + ("\n" if plain else "")
    for k, v in tables:
        name = f"{prefix}{k}"
        out += f"\n[{name}]\n" + _toml(v, name + ".")
    for k, rows in arrays:
        name = f"{prefix}{k}"
        for row in rows:
            out += f"\n[[{name}]]\n" + _toml(row, name + ".")
    return out


@dataclass
class _Procs:
    work: Path
    env: dict[str, str]
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)

    def start(self, name: str, args: list[str]) -> None:
        # The child keeps its own descriptor of the log; the bench's is closed at once.
        with open(self.work / f"{name}.log", "ab") as log:
            self.procs[name] = subprocess.Popen(
                [sys.executable, "-m", "cell.cli", *args],
                cwd=str(REPO),
                env=self.env,
                stdout=log,
                stderr=subprocess.STDOUT,
            )

    def kill(self, name: str) -> None:
        p = self.procs.get(name)
        if p is not None and p.poll() is None:
            p.send_signal(signal.SIGKILL)
            p.wait(10)

    def stop_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 10
        for p in self.procs.values():
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)


def zone_layout(zones: int, width_m: float) -> list[Zone]:
    """`zones` zones of `width_m` side by side, centred on the site frame's y = 0."""
    return [
        Zone(f"cage/z{k:02d}", (k - (zones - 1) / 2) * width_m - width_m / 2,
             (k - (zones - 1) / 2) * width_m + width_m / 2)
        for k in range(zones)
    ]  # fmt: skip


def cell_config(
    cell_id: str, site_id: str, y_m: float, cage_w: float, seed: int, journal: Path, connect: str
) -> dict[str, Any]:
    dx, dy, yaw = START_OFFSET
    x = CAGE_DISTANCE_M - STANDOFF_M
    return {
        "cell_id": cell_id,
        "journal_path": str(journal),
        "camera": {"intrinsics": HALF},
        "zenoh": {"mode": "peer", "listen": [], "connect": [connect]},
        "sim": {
            "seed": seed,
            "time_scale": 0.0,
            "start_pose": [x + dx, y_m + dy, yaw],
            "cage_width_m": cage_w,
        },
        "docking": {"standoff_m": STANDOFF_M},
        "survey": {"tcp_distance_m": SURVEY_TCP_DISTANCE_M},
        "site": {
            "site_id": site_id,
            "site_T_base_start": [x, y_m, 0.0],
            "reach_y_m": [-cage_w / 2, cage_w / 2],
            "lease_guard_s": 0.5,
        },
    }


def _ask(
    session: Any, key: str, payload: str | None = None, timeout_s: float = 5.0
) -> dict[str, Any]:
    from cell.service import ask

    return ask(session, key, payload, timeout_s)


def run_site_bench(
    cells: int,
    zones: int,
    seed: int,
    *,
    kill_cell: int | None = None,
    kill_at_s: float = 0.0,
    restart_coordinator_at_s: float | None = None,
    restart_router_at_s: float | None = None,
    min_separation_m: float = 1.5,
    lease_ttl_s: float = 4.0,
    zone_width_m: float | None = None,
    timeout_s: float = 900.0,
    workdir: Path | None = None,
) -> dict[str, Any]:
    import zenoh

    from cell.service import ServiceError, free_tcp_endpoint, session_config

    if cells < 1 or zones < cells:
        raise InputError(f"--cells {cells} --zones {zones}: expected 1 <= cells <= zones")
    if kill_cell is not None and not 0 <= kill_cell < cells:
        raise InputError(f"--kill-cell {kill_cell}: expected 0..{cells - 1}")
    t_wall0 = time.perf_counter()
    width = zone_width_m if zone_width_m is not None else _natural_width(seed)
    layout = zone_layout(zones, width)
    cage_w = zones * width + 2 * CAGE_MARGIN_M
    site_id = "bench"
    own_tmp = None
    if workdir is None:
        own_tmp = tempfile.TemporaryDirectory(prefix="bench-site-")
        workdir = Path(own_tmp.name)
    workdir.mkdir(parents=True, exist_ok=True)
    # A bench starts from empty journals (a coordinator would resume an earlier run's job).
    for stale in [*workdir.glob("*.sqlite*"), *workdir.glob("*.log")]:
        stale.unlink()
    ep = free_tcp_endpoint()
    # Where each cell starts: in front of the first zone of its block.
    starts = plan_blocks(layout, [CellPlace(f"c{k}", float(k), (-1e3, 1e3)) for k in range(cells)])
    by_key = {z.key: z for z in layout}
    start_y = {cid: by_key[keys[0]].centre_y_m for cid, keys in starts.items()}
    env = dict(os.environ, PYTHONPATH=str(REPO), OPENBLAS_NUM_THREADS="1")
    procs = _Procs(workdir, env)
    site_cfg = {
        "site_id": site_id,
        "journal_path": str(workdir / "site.sqlite"),
        "min_separation_m": min_separation_m,
        "lease_ttl_s": lease_ttl_s,
        "zenoh": {"mode": "client", "connect": [ep]},
        "cages": [
            {
                "cage_id": "cage",
                "zones": [
                    {"zone_id": z.key.split("/")[1], "y0_m": z.y0_m, "y1_m": z.y1_m} for z in layout
                ],
            }
        ],
    }
    (workdir / "site.toml").write_text(_toml(site_cfg))
    for cid, y in start_y.items():
        cfg = cell_config(cid, site_id, y, cage_w, seed, workdir / f"{cid}.sqlite", ep)
        (workdir / f"{cid}.toml").write_text(_toml(cfg))
    events: list[dict[str, Any]] = []
    session = None

    def on_term(_sig: int, _frame: Any) -> None:
        raise SystemExit(143)  # the processes are stopped on the way out

    signal.signal(signal.SIGTERM, on_term)
    try:
        procs.start("router", ["site", "router", "--listen", ep])
        _wait_port(ep, 60.0)
        for cid in start_y:
            procs.start(cid, ["serve", "--config", str(workdir / f"{cid}.toml")])
        procs.start("coordinator", ["site", "serve", "--config", str(workdir / "site.toml")])
        session = zenoh.open(session_config("client", [], [ep]))
        prefix = f"rebar/site/{site_id}"
        deadline = time.monotonic() + 180
        while True:
            try:
                st = _ask(session, f"{prefix}/api/state", timeout_s=2.0)
                if sum(1 for c in st["cells"] if c["alive"] and c["site_y_m"] is not None) >= cells:
                    break
            except ServiceError:
                pass
            if time.monotonic() > deadline:
                raise InputError("bench site: the cells did not all come up within 180 s")
            time.sleep(0.3)
        job = _ask(session, f"{prefix}/api/jobs", json.dumps({"cages": ["cage"]}), 10.0)
        t_submit = time.monotonic()
        killed: str | None = None
        coordinator_restarted = router_restarted = False
        rec = job
        while time.monotonic() - t_submit < timeout_s:
            t = time.monotonic() - t_submit
            if kill_cell is not None and killed is None and t >= kill_at_s:
                cid = f"c{kill_cell}"
                if _mid_zone(session, prefix, rec, cid):
                    procs.kill(cid)
                    killed = cid
                    events.append({"t_s": t, "event": f"killed {cid}"})
            if _due(restart_coordinator_at_s, coordinator_restarted, t):
                _restart(
                    procs,
                    events,
                    t,
                    "coordinator",
                    1.0,
                    ["site", "serve", "--config", str(workdir / "site.toml")],
                )
                coordinator_restarted = True
            if _due(restart_router_at_s, router_restarted, t):
                _restart(procs, events, t, "router", 2.0, ["site", "router", "--listen", ep])
                _wait_port(ep, 60.0)
                router_restarted = True
            try:
                rec = _ask(session, f"{prefix}/api/jobs/{job['job_id']}", timeout_s=2.0)
            except ServiceError:
                time.sleep(0.5)
                continue
            if rec["state"] != "running":
                break
            time.sleep(0.5)
        wall_job_s = time.monotonic() - t_submit
        ties = _ask(session, f"{prefix}/api/ties", timeout_s=10.0)["ties"]
    finally:
        if session is not None:
            session.close()  # type: ignore[no-untyped-call]  # zenoh's stub is untyped
        procs.stop_all()
    # The separation the coordinator kept (its seam floor included).
    gap = max(min_separation_m, 2.0 * 0.05 + SEAM_CLEARANCE_M)
    res = figures(rec, ties, layout, list(start_y.items()), gap, lease_ttl_s, killed)
    res.update(
        cells=cells,
        zones=zones,
        seed=seed,
        zone_width_m=width,
        min_separation_m=min_separation_m,
        lease_ttl_s=lease_ttl_s,
        kill_cell=kill_cell,
        killed=killed,
        restart_coordinator_at_s=restart_coordinator_at_s,
        restart_router_at_s=restart_router_at_s,
        events=events,
        wall_job_s=wall_job_s,
        wall_s=time.perf_counter() - t_wall0,
        clock="sim",
    )
    if own_tmp is not None:
        own_tmp.cleanup()
    return res


def _due(at_s: float | None, done: bool, t_s: float) -> bool:
    """Whether a one-off fault scheduled `at_s` after the submit is due at `t_s`."""
    return at_s is not None and not done and t_s >= at_s


def _restart(
    procs: _Procs,
    events: list[dict[str, Any]],
    t_s: float,
    name: str,
    pause_s: float,
    argv: list[str],
) -> None:
    """Kill process `name`, log it, and start it again with `argv` after `pause_s`."""
    procs.kill(name)
    events.append({"t_s": t_s, "event": f"killed the {name}"})
    time.sleep(pause_s)
    procs.start(name, argv)


def _wait_port(endpoint: str, timeout_s: float) -> None:
    """Until something listens on the tcp endpoint (the router process is up)."""
    import socket

    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            s.settimeout(0.5)
            if s.connect_ex((host, int(port))) == 0:
                return
        time.sleep(0.1)
    raise InputError(f"bench site: nothing listens on {endpoint} after {timeout_s} s")


def _natural_width(seed: int) -> float:
    """The zone width a cage job of the bench's cell picks (reach and view)."""
    from cell.assembly import build_cell
    from cell.config import config_from_dict
    from cell.jobs.zones import zone_width_for

    cfg = config_from_dict(
        {
            "camera": {"intrinsics": HALF},
            "sim": {"seed": seed},
            "docking": {"standoff_m": STANDOFF_M},
            "survey": {"tcp_distance_m": SURVEY_TCP_DISTANCE_M},
        }
    )
    return float(zone_width_for(build_cell(cfg)))


def _mid_zone(session: Any, prefix: str, rec: dict[str, Any], cell_id: str) -> bool:
    """Whether the cell is tying in the zone it holds and has tied two crossings there."""
    held = [
        z["zone_key"]
        for z in rec.get("zones", [])
        if z["state"] == "assigned" and z["cell_id"] == cell_id
    ]
    if not held:
        return False
    try:
        ties = _ask(session, f"{prefix}/api/ties", timeout_s=2.0)["ties"]
        state = _ask(session, f"rebar/{cell_id}/api/state", timeout_s=2.0)
    except Exception:
        return False
    mine = [t for t in ties if t["zone_key"] == held[0] and t["cell_id"] == cell_id]
    return state.get("job_state") == "tying" and sum(t["status"] == "ok" for t in mine) >= 2


def register(app: typer.Typer) -> None:
    @app.command("site")
    def site_cmd(
        cells: Annotated[int, typer.Option("--cells", help="Simulated cells.")] = 3,
        zones: Annotated[int, typer.Option("--zones", help="Zones of the cage.")] = 12,
        seed: Annotated[int, typer.Option("--seed", help="Seed of the simulated cage.")] = 0,
        kill_cell: Annotated[
            int | None, typer.Option("--kill-cell", help="Kill this cell (0-based) mid-zone.")
        ] = None,
        at: Annotated[
            float, typer.Option("--at", help="... from this many s after the submit.")
        ] = 0.0,
        restart_coordinator_at: Annotated[
            float | None, typer.Option("--restart-coordinator-at", help="s after the submit")
        ] = None,
        restart_router_at: Annotated[
            float | None, typer.Option("--restart-router-at", help="s after the submit")
        ] = None,
        min_separation: Annotated[float, typer.Option("--min-separation", help="m")] = 1.5,
        lease_ttl: Annotated[float, typer.Option("--lease-ttl", help="s")] = 4.0,
        json_out: Annotated[
            Path | None, typer.Option("--json", help="Write the figures here.")
        ] = None,
        workdir: Annotated[
            Path | None, typer.Option("--workdir", help="Keep configs, journals and logs here.")
        ] = None,
    ) -> None:
        """Ties per hour of a site of N cells on one cage (sim clock), and failover."""
        res = run_site_bench(
            cells,
            zones,
            seed,
            kill_cell=kill_cell,
            kill_at_s=at,
            restart_coordinator_at_s=restart_coordinator_at,
            restart_router_at_s=restart_router_at,
            min_separation_m=min_separation,
            lease_ttl_s=lease_ttl,
            workdir=workdir,
        )
        text = json.dumps(res, indent=2)
        if json_out is not None:
            json_out.parent.mkdir(parents=True, exist_ok=True)
            json_out.write_text(text + "\n")
        summary = {
            k: res[k]
            for k in (
                "state",
                "tied",
                "ties_per_hour",
                "utilisation",
                "reassignments",
                "double_ties",
                "zones_lost",
                "makespan_sim_s",
                "wall_s",
            )
        }
        print(json.dumps(summary, indent=1))
