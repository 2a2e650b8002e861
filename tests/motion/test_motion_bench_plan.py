from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from cell.bench.plan import order_nearest, order_s, order_z, run_bench


def test_bench_plan_cli_writes_json(tmp_path: Path) -> None:
    # A bench group of its own, so the test does not depend on the other bench modules.
    import typer

    from cell.bench.plan import register

    app = typer.Typer()
    bench = typer.Typer()
    app.add_typer(bench, name="bench")
    register(bench)
    out = tmp_path / "plan.json"
    res = CliRunner().invoke(
        app, ["bench", "plan", "--zones", "1", "--seed", "3", "--json", str(out)]
    )
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    assert {
        "zones",
        "seed",
        "ik",
        "plan_ms_median",
        "intersections_per_zone_mean",
        "duration_s",
        "limits_violations",
    } <= data.keys()
    assert set(data["ik"]) >= {
        "success_rate",
        "ms_median",
        "roundtrip_pos_err_max_m",
        "roundtrip_rot_err_max_rad",
    }
    assert set(data["duration_s"]) == {"s_order", "z_order", "nearest_neighbour"}
    assert data["zones"] == 1 and data["seed"] == 3
    assert data["limits_violations"] == 0
    assert data["ik"]["roundtrip_pos_err_max_m"] <= 1e-6
    assert data["duration_s"]["s_order"] < data["duration_s"]["z_order"]


def test_bench_is_listed_in_the_cli() -> None:
    from cell.cli import BENCH_MODULES

    assert "cell.bench.plan" in BENCH_MODULES


def test_bench_is_seeded() -> None:
    a = run_bench(1, 5)
    b = run_bench(1, 5)
    assert a["duration_s"] == b["duration_s"]
    assert a["intersections_per_zone_mean"] == b["intersections_per_zone_mean"]


class _Ix:
    def __init__(self, row: int, col: int) -> None:
        import numpy as np

        self.row, self.col = row, col
        self.cage_T_obj = np.eye(4)
        self.cage_T_obj[:3, 3] = (0.15 * col, -0.15 * row, 0.0)


def test_orderings() -> None:
    zone = [_Ix(r, c) for r in range(3) for c in range(3)]
    rc = lambda seq: [(i.row, i.col) for i in seq]  # noqa: E731
    assert rc(order_s(zone)) == [
        (0, 0),
        (0, 1),
        (0, 2),
        (1, 2),
        (1, 1),
        (1, 0),
        (2, 0),
        (2, 1),
        (2, 2),
    ]
    assert rc(order_z(zone)) == [(r, c) for r in range(3) for c in range(3)]
    nn = rc(order_nearest(zone))
    assert nn[0] == (0, 0) and len(set(nn)) == 9
