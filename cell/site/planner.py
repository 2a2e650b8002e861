"""Where the zones go: geometry checks, reach, separation and the choice of each cell's
next zone. Pure functions of the coordinator's state; no I/O, no clock.

The cells drive along one line in front of the cages (the site frame's y): a robot cannot
pass another. So a job's zones are split into one contiguous block per cell (ordered as the
cells stand), sized by the cells' measured speed (seconds of the cell's clock per zone;
equal until measured), each walked in the same direction so the cells keep their distance.
A cell with nothing left in its block takes, within its corridor (between its neighbours),
a zone nobody owns any more (its cell dropped out and its lease ran out) or the nearest
pending zone of a neighbour whose remaining work, at its speed, outlasts this one zone at
this cell's speed. Every choice keeps `min_separation_m` between the stretch the cell
sweeps (from where it stands to the far end of the zone) and what every other cell at work
occupies (its zone and its way there); an idle cell is an obstacle the sweep may not enter.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

from cell.site.schemas import CageGeometry
from rebar_common.errors import InputError


class OverlappingZones(InputError):
    code = "overlapping_zones"


class UnreachableZone(InputError):
    code = "unreachable_zone"


class UnknownZone(InputError):
    code = "unknown_zone"


class DuplicateCellId(InputError):
    code = "duplicate_cell_id"


@dataclass(frozen=True)
class Zone:
    key: str  # <cage_id>/<zone_id>
    y0_m: float
    y1_m: float

    @property
    def centre_y_m(self) -> float:
        return 0.5 * (self.y0_m + self.y1_m)


@dataclass
class CellPlace:
    """What the planner knows of a cell."""

    cell_id: str
    y_m: float
    reach_y_m: tuple[float, float]
    #: What it occupies along the cage now: its zone and the way there, or where it stands.
    occupied: tuple[float, float] = (0.0, 0.0)
    busy: bool = False
    #: Measured seconds of its clock per zone; None: not measured yet.
    s_per_zone: float | None = None
    block: list[str] = field(default_factory=list)


def gap_m(a: tuple[float, float], b: tuple[float, float]) -> float:
    """The distance between two intervals along the cage (0 when they touch or overlap)."""
    return max(0.0, max(a[0], b[0]) - min(a[1], b[1]))


def hull(y_m: float, zone: Zone) -> tuple[float, float]:
    return (min(y_m, zone.y0_m), max(y_m, zone.y1_m))


def idle_occupied(y_m: float) -> tuple[float, float]:
    """A robot that has not worked yet occupies where it stands (a robot's footprint is
    narrower than a zone, so its neighbour may work the next zone); one that has, the zone
    it finished."""
    return (y_m, y_m)


def check_cages(cages: Sequence[CageGeometry]) -> None:
    """Ids unique; within a cage no two zones overlap (`OverlappingZones` names them)."""
    seen: set[str] = set()
    for cage in cages:
        if cage.cage_id in seen:
            raise OverlappingZones(f"cage {cage.cage_id!r} given twice")
        seen.add(cage.cage_id)
        check_zones([Zone(f"{cage.cage_id}/{z.zone_id}", z.y0_m, z.y1_m) for z in cage.zones])


def check_zones(zones: Sequence[Zone]) -> None:
    """No zone key twice, no two zones overlapping (by more than a millimetre)."""
    keys = [z.key for z in zones]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise OverlappingZones(f"zone {dup[0]!r} given twice")
    ordered = sorted(zones, key=lambda z: z.y0_m)
    for a, b in itertools.pairwise(ordered):
        if b.y0_m < a.y1_m - 1e-3:
            raise OverlappingZones(
                f"zones {a.key!r} [{a.y0_m:.3f}, {a.y1_m:.3f}] m and {b.key!r} "
                f"[{b.y0_m:.3f}, {b.y1_m:.3f}] m overlap by {a.y1_m - b.y0_m:.3f} m"
            )


def reachable(zone: Zone, cell: CellPlace) -> bool:
    lo, hi = cell.reach_y_m
    return lo - 1e-6 <= zone.y0_m and zone.y1_m <= hi + 1e-6


def check_reach(zones: Iterable[Zone], cells: Sequence[CellPlace]) -> None:
    """Every zone within some cell's reach (`UnreachableZone` names the first that is not)."""
    for z in zones:
        if not any(reachable(z, c) for c in cells):
            known = ", ".join(
                f"{c.cell_id} [{c.reach_y_m[0]:g}, {c.reach_y_m[1]:g}]" for c in cells
            )
            raise UnreachableZone(
                f"zone {z.key!r} [{z.y0_m:.3f}, {z.y1_m:.3f}] m: no cell reaches it "
                f"(cells and their reach along the cage: {known or 'none discovered'})"
            )


def plan_blocks(zones: Sequence[Zone], cells: Sequence[CellPlace]) -> dict[str, list[str]]:
    """One contiguous block of zones per cell, in the order the cells stand along the cage,
    sized by speed (the reciprocal of `s_per_zone`; cells not measured yet count as the
    mean of those measured, or all alike). Each block is listed in the walking order: from
    the cage's low end up (all cells walk the same way, so they keep their distance)."""
    if not cells:
        return {}
    ordered = sorted(zones, key=lambda z: z.y0_m)
    people = sorted(cells, key=lambda c: c.y_m)
    measured = [c.s_per_zone for c in people if c.s_per_zone]
    mean = sum(measured) / len(measured) if measured else 1.0
    speed = [1.0 / (c.s_per_zone or mean) for c in people]
    total = sum(speed)
    blocks: dict[str, list[str]] = {}
    start, acc = 0, 0.0
    for k, c in enumerate(people):
        acc += speed[k]
        end = len(ordered) if k == len(people) - 1 else round(len(ordered) * acc / total)
        blocks[c.cell_id] = [z.key for z in ordered[start:end]]
        start = end
    return blocks


def separated(
    sweep: tuple[float, float], others: Iterable[CellPlace], min_separation_m: float
) -> bool:
    """`min_separation_m` from every cell at work; an idle cell is only an obstacle: the
    sweep may touch where it stands but not reach into it (else two idle cells either side
    of the last zones would each wait for the other)."""
    return all(
        gap_m(sweep, o.occupied) >= (min_separation_m if o.busy else 0.0) - 1e-9
        and not _inside(sweep, o.occupied)
        for o in others
    )


def _inside(a: tuple[float, float], b: tuple[float, float]) -> bool:
    """Whether the intervals overlap by more than a millimetre."""
    return min(a[1], b[1]) - max(a[0], b[0]) > 1e-3


def next_zone(
    cell: CellPlace,
    pending: Mapping[str, Zone],
    others: Sequence[CellPlace],
    min_separation_m: float,
    owners: Mapping[str, str | None],
) -> str | None:
    """The zone `cell` should take now, or None (nothing it may take keeps the distance).

    `pending`: the zones nobody holds; `others`: every other cell present on the line (a
    dropped cell whose lease still runs included); `owners`: zone -> the present cell whose
    block it is in (None: orphaned, its cell gone)."""
    left = max((o.y_m for o in others if o.y_m < cell.y_m), default=float("-inf"))
    right = min((o.y_m for o in others if o.y_m > cell.y_m), default=float("inf"))
    by_cell = {o.cell_id: o for o in others}

    def allowed(z: Zone) -> bool:
        return (
            reachable(z, cell)
            and left < z.centre_y_m < right
            and separated(hull(cell.y_m, z), others, min_separation_m)
        )

    # 1. The cell's own block, in walking order.
    for key in cell.block:
        z = pending.get(key)
        if z is not None and allowed(z):
            return key
    # 2. Orphans: nearest first.
    orphans = [z for k, z in pending.items() if owners.get(k) is None and k not in cell.block]
    for z in sorted(orphans, key=lambda z: abs(z.centre_y_m - cell.y_m)):
        if allowed(z):
            return z.key
    # 3. A neighbour's pending zone when it has more left than this cell takes for one.
    mine = cell.s_per_zone or 1.0
    for z in sorted(pending.values(), key=lambda z: abs(z.centre_y_m - cell.y_m)):
        owner = owners.get(z.key)
        if owner is None or owner == cell.cell_id or owner not in by_cell:
            continue
        o = by_cell[owner]
        left_of_owner = sum(1 for k in o.block if k in pending) * (o.s_per_zone or 1.0)
        if left_of_owner > mine and allowed(z):
            return z.key
    return None
