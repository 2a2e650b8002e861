"""Site descriptions (`cell.sim_site`): the shipped matrix loads, every bad value gets a
typed error naming its key, a site builds the simulated world it describes, and the
built-in cage is unchanged without one."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cell.assembly import CAGE_DISTANCE_M, build_cell, camera_intrinsics
from cell.config import config_from_dict, load_config
from cell.sim_site import (
    load_site,
    resolve_sites,
    scene_spec,
    shipped_sites,
    site_from_dict,
    site_start_pose,
)
from perception.camera_presets import camera_preset
from rebar_common.errors import ConfigError

pytestmark = pytest.mark.timeout(120)


def test_the_shipped_matrix_holds_every_kind_the_bench_needs() -> None:
    sites = {name: load_site(p) for name, p in shipped_sites().items()}
    assert len(sites) >= 8
    cages = [s.cage for s in sites.values()]
    assert any(c.orientation == "vertical" and c.kind == "grid" for c in cages)
    assert {round(c.inclination_deg) for c in cages if c.orientation == "inclined"} >= {30, 60}
    assert any(c.orientation == "horizontal" for c in cages)
    assert any(c.kind == "single_mesh" for c in cages)
    assert any(c.kind == "cylinder" for c in cages)
    assert any(c.front.spacing_vertical_m == [0.2] and c.front.d_vertical_m == 0.025 for c in cages)
    assert any(c.front.d_horizontal_m == 0.006 for c in cages)
    # Every expected failure names the phrase of its reason and why (the docs list them).
    for s in sites.values():
        if s.expect.state == "failed":
            assert s.expect.reason and s.expect.why
    docs = (Path(__file__).resolve().parents[2] / "deploy" / "sites" / "README.md").read_text()
    for name in sites:
        assert f"`{name}`" in docs, f"deploy/sites/README.md does not list {name}"


@pytest.mark.parametrize(
    ("data", "key", "shown"),
    [
        ({"cage": {"front": {"spacing_horizontal_m": [-0.15]}}}, "cage.front.spacing_horizontal_m", "-0.15"),
        ({"cage": {"kind": "hexagonal"}}, "cage.kind", "'hexagonal'"),
        ({"cage": {"width_m": -3.0}}, "cage.width_m", "-3.0"),
        ({"cage": {"kind": "cylinder"}}, "cage", "cylinder_radius_m"),
        ({"cage": {"orientation": "inclined"}}, "cage", "inclination_deg"),
        ({"cage": {"inclination_deg": 20.0}}, "cage", "only an inclined cage"),
        ({"cage": {"front": {"d_vertical_m": 0.05, "spacing_vertical_m": [0.1]}}}, "cage.front", "no tying tool fits"),
        ({"surroundings": {"clutter": -1}}, "surroundings.clutter", "-1"),
        ({"surroundings": {"lighting": {"key_dir": [0, 0, 0]}}}, "surroundings.lighting.key_dir", "nonzero"),
        ({"camera": {"model": "kinect_v9"}}, "camera.model", "'kinect_v9'"),
        ({"expect": {"state": "failed"}}, "expect", "reason"),
        ({"cage": {"colour": "red"}}, "cage.colour", "unknown key"),
    ],
)  # fmt: skip
def test_a_bad_value_is_a_typed_error_naming_its_key(
    data: dict[str, Any], key: str, shown: str
) -> None:
    with pytest.raises(ConfigError) as err:
        site_from_dict(data, source="'t.toml'")
    msg = str(err.value)
    assert "'t.toml'" in msg and f"  {key} = " in msg and shown in msg, msg


def test_a_cage_inside_the_robot_is_refused_naming_the_start() -> None:
    site = {"cage": {"distance_m": 1.0}, "robot": {"x_m": 0.8}}
    with pytest.raises(ConfigError) as err:
        config_from_dict({"sim": {"site": site}})
    msg = str(err.value)
    assert "sim.site.robot.x_m" in msg and "a cage inside the robot" in msg, msg
    # A stand-off that puts the default start on the cage is named as such.
    with pytest.raises(ConfigError, match=r"docking\.standoff_m"):
        config_from_dict(
            {"sim": {"site": {"cage": {"distance_m": 0.6}}}, "docking": {"standoff_m": 0.3}}
        )


def test_site_files_missing_or_not_toml_are_typed_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        load_site(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[cage\nkind = 'grid'\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_site(bad)
    with pytest.raises(ConfigError, match="unknown site 'atlantis'"):
        resolve_sites("vertical,atlantis")
    assert [p.stem for p in resolve_sites("column, slab")] == ["column", "slab"]


def test_a_cell_config_reads_its_site_file_beside_it(tmp_path: Path) -> None:
    (tmp_path / "deck.toml").write_text(
        'name = "deck"\n[cage]\norientation = "inclined"\ninclination_deg = 20.0\n'
    )
    cfg_path = tmp_path / "cell.toml"
    cfg_path.write_text('[sim]\nsite_file = "deck.toml"\n')
    cfg = load_config(cfg_path)
    assert cfg.sim.site is not None and cfg.sim.site.name == "deck"
    assert cfg.sim.site.cage.inclination_deg == 20.0
    # `serve`'s config, with its command-line overrides applied (validated again).
    from cell.cli.service import effective_config

    served = effective_config(cfg_path, "deck_cell", ["tcp/127.0.0.1:7447"], None)
    assert served.sim.site == cfg.sim.site and served.cell_id == "deck_cell"
    (tmp_path / "both.toml").write_text('[sim]\nsite_file = "deck.toml"\n[sim.site]\nname = "x"\n')
    with pytest.raises(ConfigError, match="give the site one way"):
        load_config(tmp_path / "both.toml")
    (tmp_path / "broken.toml").write_text('[cage]\nkind = "hexagonal"\n')
    (tmp_path / "cell2.toml").write_text('[sim]\nsite_file = "broken.toml"\n')
    with pytest.raises(ConfigError, match=r"sim\.site\.cage\.kind"):
        load_config(tmp_path / "cell2.toml")


def test_a_site_builds_the_world_it_describes() -> None:
    site = site_from_dict(
        {
            "cage": {
                "orientation": "inclined",
                "inclination_deg": 30.0,
                "distance_m": 1.8,
                "kind": "single_mesh",
            },
            "surroundings": {"wall": False, "clutter": 2},
            "robot": {"x_m": 0.5, "y_m": 0.1, "yaw_deg": 3.0},
            "camera": {"model": "tof_512x424"},
        }
    )
    spec = scene_spec(site)
    assert spec.cage.single_layer and spec.cage_distance_m == 1.8 and not spec.wall
    cfg = config_from_dict({"sim": {"site": site.model_dump()}})
    assert camera_intrinsics(cfg) == camera_preset("tof_512x424")
    cell = build_cell(cfg)
    world = cell.world
    n_w, p_w = world.scene.planes_world()["front"]
    assert p_w[0] == pytest.approx(1.8)
    # The normal faces the robot and 30 deg up (the top leans away).
    assert math.degrees(math.asin(float(n_w[2]))) == pytest.approx(30.0, abs=0.01)
    assert "back" not in world.scene.planes_world()
    kinds = [m.kind for m in world.scene.meshes]
    assert "wall" not in kinds and kinds.count("box") == 2
    np.testing.assert_allclose(world.world_T_base[:3, 3], [0.5, 0.1, 0.0])
    assert site_start_pose(site, 1.0, 0.72) == pytest.approx((0.5, 0.1, math.radians(3.0)))


def test_without_a_site_the_cell_keeps_its_built_in_cage() -> None:
    cell = build_cell(config_from_dict({}))
    spec = cell.world.scene.spec
    assert spec.cage.width_m == 3.0 and spec.cage.height_m == 1.2 and spec.wall
    assert spec.orientation == "vertical" and not spec.cage.single_layer
    _n, p_w = cell.world.scene.planes_world()["front"]
    np.testing.assert_allclose(p_w, [CAGE_DISTANCE_M, 0.0, 0.70])
