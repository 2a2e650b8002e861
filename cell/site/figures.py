"""bench site's figures from a finished run (`cell.site.bench`): double ties on the
simulated tools' true positions, and the sim-clock schedule of the zones' measured
durations by the coordinator's own planner (`replay_schedule`; why: `cell.site.bench`)."""

from __future__ import annotations

from typing import Any

import numpy as np

from cell.site.planner import CellPlace, Zone, hull, idle_occupied, next_zone, plan_blocks

#: Two ties whose true tool positions are closer than this tied one crossing (bar spacings
#: are 0.1 m and more).
DOUBLE_TIE_M = 0.03


def count_double_ties(ties: list[dict[str, Any]]) -> int:
    """Ties (any result but never-finished) whose true position is within DOUBLE_TIE_M of
    an earlier one."""
    pts = [np.asarray(t["truth_site_m"], dtype=np.float64) for t in ties if t.get("truth_site_m")]
    doubles = 0
    for k, p in enumerate(pts):
        if any(float(np.linalg.norm(p - q)) < DOUBLE_TIE_M for q in pts[:k]):
            doubles += 1
    return doubles


def figures(
    rec: dict[str, Any],
    ties: list[dict[str, Any]],
    layout: list[Zone],
    starts: list[tuple[str, float]],
    min_separation_m: float,
    lease_ttl_s: float,
    killed: str | None,
) -> dict[str, Any]:
    ok = [t for t in ties if t["status"] == "ok"]
    zones = {z["zone_key"]: z for z in rec["zones"]}
    # Each zone's duration: the clock seconds of every zone job of it that ended.
    dur = {k: float(z["spent_s"]) for k, z in zones.items()}
    ties_of_zone = {
        k: sum(1 for t in ok if t["zone_key"] == k and t["cell_id"] == z["cell_id"])
        for k, z in zones.items()
    }
    kill = None
    if killed is not None:
        mine = [t for t in ties if t["cell_id"] == killed]
        last = max((t["clock_s"] for t in mine), default=0.0)
        done_before = [z for z in zones.values() if z["cell_id"] == killed and z["state"] == "done"]
        start = max((z["clock_span_s"][1] for z in done_before if z["clock_span_s"]), default=0.0)
        partial = [t for t in mine if t["clock_s"] > start and t["status"] == "ok"]
        kill = (killed, last - start, len(partial), len(done_before))
    sched = replay_schedule(layout, dur, ties_of_zone, starts, min_separation_m, lease_ttl_s, kill)
    makespan = sched["makespan_s"]
    per_cell = {
        cid: 3600.0 * n / makespan if makespan > 0 else 0.0 for cid, n in sched["ties"].items()
    }
    return {
        "state": rec["state"],
        "reason": rec.get("reason"),
        "tied": len(ok),
        "ties_per_hour": {"site": sum(per_cell.values()), "per_cell": per_cell},
        "utilisation": {
            cid: b / makespan if makespan > 0 else 0.0 for cid, b in sched["busy_s"].items()
        },
        "makespan_sim_s": makespan,
        "schedule": sched["order"],
        "live_assignment": {k: z["cell_id"] for k, z in zones.items()},
        "reassignments": int(rec.get("reassignments", 0)),
        "double_ties": count_double_ties(ties),
        "zones_lost": sum(1 for z in zones.values() if z["state"] != "done"),
        "unconfirmed_started": sum(1 for t in ties if t["status"] == "started"),
        "ties_by_cell_live": {cid: sum(1 for t in ok if t["cell_id"] == cid) for cid, _ in starts},
    }


def replay_schedule(
    layout: list[Zone],
    dur_s: dict[str, float],
    ties_of_zone: dict[str, int],
    starts: list[tuple[str, float]],
    min_separation_m: float,
    lease_ttl_s: float,
    kill: tuple[str, float, int, int] | None = None,
) -> dict[str, Any]:
    """The live run's zones scheduled in sim time by the coordinator's planner (see the
    module). `kill`: (cell, sim s it worked in its last zone before it was killed, ties it
    made there, zones it had finished before): in the replay it dies as far into the zone
    of that rank, and the zone comes free `lease_ttl_s` later."""
    places = {cid: CellPlace(cid, y, (-1e4, 1e4), occupied=idle_occupied(y)) for cid, y in starts}
    blocks = plan_blocks(layout, list(places.values()))
    owners: dict[str, str | None] = {k: cid for cid, keys in blocks.items() for k in keys}
    for cid, keys in blocks.items():
        places[cid].block = list(keys)
    pending = {z.key: z for z in layout}
    zone = {z.key: z for z in layout}
    free_at = {cid: 0.0 for cid in places}
    active: dict[str, tuple[str, float]] = {}  # cell -> (zone, ends)
    busy = {cid: 0.0 for cid in places}
    ties = {cid: 0 for cid in places}
    order: list[dict[str, Any]] = []
    killed_zone: tuple[str, float] | None = None  # zone, free again at
    t = 0.0
    for _ in range(10_000):
        # Finish what ends now.
        for cid, (key, end) in list(active.items()):
            if end <= t + 1e-9:
                del active[cid]
                free_at[cid] = end
                places[cid].occupied = (zone[key].y0_m, zone[key].y1_m)
                places[cid].busy = False
        if killed_zone is not None and killed_zone[1] <= t + 1e-9:
            kz = killed_zone[0]
            pending[kz] = zone[kz]
            killed_zone = None
            dead = kill[0] if kill else ""
            places.pop(dead, None)
            for k, o in owners.items():
                if o == dead:
                    owners[k] = None
        if not pending and not active and killed_zone is None:
            break
        for cid in sorted(places, key=lambda c: places[c].y_m):
            p = places[cid]
            if cid in active or (kill and cid == kill[0] and killed_zone is not None):
                continue
            others = [o for c, o in places.items() if c != cid]
            chosen = next_zone(p, pending, others, min_separation_m, owners)
            if chosen is None:
                continue
            z = pending.pop(chosen)
            took = dur_s.get(chosen, 0.0)
            started = sum(1 for o in order if o["cell"] == cid)
            if kill and cid == kill[0] and killed_zone is None and started == kill[3]:
                took = kill[1]
                killed_zone = (chosen, t + took + lease_ttl_s)
                ties[cid] += kill[2]
            else:
                ties[cid] += ties_of_zone.get(chosen, 0)
            busy[cid] += took
            p.occupied = hull(p.y_m, z)
            p.y_m, p.busy = z.centre_y_m, True
            active[cid] = (chosen, t + took)
            order.append({"zone": chosen, "cell": cid, "start_s": t, "end_s": t + took})
        nxt = [end for _k, end in active.values()]
        if killed_zone is not None:
            nxt.append(killed_zone[1])
        if not nxt:
            break
        t = min(nxt)
    makespan = max((o["end_s"] for o in order), default=0.0)
    return {"makespan_s": makespan, "busy_s": busy, "ties": ties, "order": order}
