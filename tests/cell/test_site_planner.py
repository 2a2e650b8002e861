"""Zone assignment (issue 21): geometry checks, reach, blocks by speed, separation."""

from __future__ import annotations

import pytest

from cell.site.planner import (
    CellPlace,
    OverlappingZones,
    UnreachableZone,
    Zone,
    check_cages,
    check_reach,
    check_zones,
    gap_m,
    idle_occupied,
    next_zone,
    plan_blocks,
)
from cell.site.schemas import CageGeometry

pytestmark = pytest.mark.timeout(10)

W = 0.85


def zones(n: int) -> list[Zone]:
    return [Zone(f"c/z{k:02d}", k * W, (k + 1) * W) for k in range(n)]


def place(cid: str, y: float, **kw: object) -> CellPlace:
    return CellPlace(cid, y, (-100.0, 100.0), occupied=idle_occupied(y), **kw)  # type: ignore[arg-type]


def test_overlapping_zones_are_refused_naming_both() -> None:
    with pytest.raises(OverlappingZones, match=r"'c/a' \[0.000, 1.000\] m and 'c/b' \[0.900"):
        check_zones([Zone("c/a", 0.0, 1.0), Zone("c/b", 0.9, 2.0)])
    with pytest.raises(OverlappingZones, match="given twice"):
        check_zones([Zone("c/a", 0.0, 1.0), Zone("c/a", 3.0, 4.0)])
    cage = CageGeometry.model_validate(
        {"cage_id": "c", "zones": [{"zone_id": "a", "y0_m": 0.0, "y1_m": 1.0},
                                   {"zone_id": "b", "y0_m": 0.5, "y1_m": 1.5}]}
    )  # fmt: skip
    with pytest.raises(OverlappingZones):
        check_cages([cage])
    check_zones(zones(4))  # touching zones do not overlap


def test_a_zone_no_cell_reaches_is_refused() -> None:
    a = CellPlace("a", 0.0, (-1.0, 3.0))
    check_reach(zones(3), [a])
    with pytest.raises(UnreachableZone, match=r"zone 'c/z03' \[2.550, 3.400\] m: no cell reaches"):
        check_reach(zones(4), [a])
    with pytest.raises(UnreachableZone, match="none discovered"):
        check_reach(zones(1), [])


def test_blocks_are_contiguous_ordered_and_sized_by_measured_speed() -> None:
    cells = [place("c", 9.0), place("a", 0.0), place("b", 4.0)]
    blocks = plan_blocks(zones(12), cells)
    assert blocks == {
        "a": [f"c/z{k:02d}" for k in range(0, 4)],
        "b": [f"c/z{k:02d}" for k in range(4, 8)],
        "c": [f"c/z{k:02d}" for k in range(8, 12)],
    }
    # a is twice as fast as b and c (half the seconds per zone): it gets twice the zones.
    fast = [
        place("a", 0.0, s_per_zone=50.0),
        place("b", 4.0, s_per_zone=100.0),
        place("c", 9.0, s_per_zone=100.0),
    ]
    sizes = {k: len(v) for k, v in plan_blocks(zones(12), fast).items()}
    assert sizes == {"a": 6, "b": 3, "c": 3}


def test_next_zone_keeps_the_separation_and_the_corridor() -> None:
    zs = {z.key: z for z in zones(6)}
    a = place("a", zs["c/z00"].centre_y_m, block=["c/z00", "c/z01", "c/z02"])
    b = place("b", zs["c/z03"].centre_y_m, block=["c/z03", "c/z04", "c/z05"])
    # b works in z03: a may not take z02 (touching), but z01 is one zone width away.
    b.occupied, b.busy = (zs["c/z03"].y0_m, zs["c/z03"].y1_m), True
    owners = {k: ("a" if k < "c/z03" else "b") for k in zs}
    pending = {k: z for k, z in zs.items() if k not in ("c/z00", "c/z03")}
    assert next_zone(a, pending, [b], 1.0, owners) is None  # z01 is 0.85 m from z03
    assert next_zone(a, pending, [b], 0.8, owners) == "c/z01"
    assert gap_m((zs["c/z01"].y0_m, zs["c/z01"].y1_m), b.occupied) == pytest.approx(W)


def test_orphans_of_a_dropped_cell_go_to_a_cell_in_whose_corridor_they_lie() -> None:
    zs = {z.key: z for z in zones(6)}
    a = place("a", zs["c/z00"].centre_y_m, block=["c/z00", "c/z01"])
    c = place("c", zs["c/z05"].centre_y_m, block=["c/z04", "c/z05"])
    c.occupied, c.busy = (zs["c/z05"].y0_m, zs["c/z05"].y1_m), True
    # b (z02-z03) is gone: its zones are orphans. a's own block is done.
    owners = {"c/z02": None, "c/z03": None, "c/z04": "c", "c/z05": "c"}
    pending = {k: zs[k] for k in ("c/z02", "c/z03", "c/z04")}
    assert next_zone(a, pending, [c], 1.0, owners) == "c/z02"
    # c may not reach past a (the corridor): a robot never passes another.
    c2 = place("c", zs["c/z05"].centre_y_m, block=[])
    a2 = place("a", zs["c/z03"].centre_y_m)
    assert next_zone(c2, {"c/z01": zs["c/z01"]}, [a2], 0.0, {"c/z01": None}) is None


def test_an_idle_cell_steals_from_a_slower_neighbour_only_when_it_pays() -> None:
    zs = {z.key: z for z in zones(8)}
    a = place("a", zs["c/z03"].centre_y_m, s_per_zone=50.0, block=[])
    b = place(
        "b", zs["c/z07"].centre_y_m, s_per_zone=100.0, block=["c/z04", "c/z05", "c/z06", "c/z07"]
    )
    b.occupied, b.busy = (zs["c/z07"].y0_m, zs["c/z07"].y1_m), True
    owners = {k: "b" for k in ("c/z04", "c/z05", "c/z06", "c/z07")}
    pending = {k: zs[k] for k in ("c/z04", "c/z05")}
    assert next_zone(a, pending, [b], 0.5, owners) == "c/z04"
    b_fast = place("b", zs["c/z07"].centre_y_m, s_per_zone=10.0, block=b.block)
    b_fast.occupied = b.occupied
    one = {"c/z04": zs["c/z04"]}
    assert next_zone(a, one, [b_fast], 0.5, owners) is None  # b does it sooner itself


def test_idle_cells_on_both_sides_of_the_last_zones_do_not_wait_for_each_other() -> None:
    """Two idle cells with the last two zones between them closer than the separation:
    one takes its zone (the other is idle: an obstacle, not at work)."""
    zs = {z.key: z for z in zones(8)}
    a = place("a", zs["c/z04"].centre_y_m)
    a.occupied = (zs["c/z04"].y0_m, zs["c/z04"].y1_m)
    c = place("c", zs["c/z07"].centre_y_m)
    c.occupied = (zs["c/z07"].y0_m, zs["c/z07"].y1_m)
    pending = {k: zs[k] for k in ("c/z05", "c/z06")}
    owners: dict[str, str | None] = {"c/z05": None, "c/z06": None}
    assert next_zone(a, pending, [c], 1.5, owners) == "c/z05"
    # ... and while a works in z05, c waits (z06 touches z05).
    a.busy, a.occupied = True, (zs["c/z05"].y0_m, zs["c/z05"].y1_m)
    assert next_zone(c, {"c/z06": zs["c/z06"]}, [a], 1.5, owners) is None
    a.busy = False
    assert next_zone(c, {"c/z06": zs["c/z06"]}, [a], 1.5, owners) == "c/z06"
