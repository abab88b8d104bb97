"""``[[campaign.geometry]]`` (harness.campaign.spec): a list of named run-config overrides crossed with the seeds.

Parsing only (no MuJoCo run): every cell's configuration is validated by ``config_from_dict``, so
these take about a second each. Bad input is one ``CampaignError`` naming the value (the CLI prints
it and exits 2, tests/harness/test_bad_inputs.py's convention).
"""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from harness.campaign import spec

ROOT = Path(__file__).resolve().parents[3]
GEOMETRY_CAMPAIGN = ROOT / "models" / "geometry_campaign.toml"

TWO = """
[campaign]
seeds = 2
stages = ["plant", "impulse", "identify", "control"]
[[campaign.geometry]]
name = "a"
[[campaign.geometry]]
name = "b"
description = "x-braced"
truss.pattern = "x-braced"
[base]
control.n_rho = 5
"""


def parse(text: str) -> spec.Campaign:
    return spec.parse_campaign(tomllib.loads(text), source="test")


def test_geometries_cross_the_seeds():
    camp = parse(TWO)
    assert [c.cell_id for c in camp.cells] == ["geometry=a-s000", "geometry=a-s001", "geometry=b-s000",
                                               "geometry=b-s001"]
    assert camp.grid_keys == ("geometry",)
    pat = {c.cell_id: c.config.truss.pattern for c in camp.cells}
    assert pat["geometry=a-s000"] == "diagonal" and pat["geometry=b-s001"] == "x-braced"
    assert all(c.config.control.n_rho == 5 for c in camp.cells)  # [base] still applies under the overrides
    assert camp.cells[0].seed == camp.cells[2].seed  # seed index k is one seed in every geometry


def test_group_geometries_subset_extends_cells():
    camp = parse(TWO.replace("[base]", '[[campaign.group]]\nname = "cl"\nseeds = 1\ngeometries = ["b"]\n'
                             'stages = ["plant", "impulse", "identify", "control", "closed_loop"]\n[base]'))
    assert len(camp.cells) == 4  # the closed-loop group's cell is b's seed 0, run with the longer stage list
    stages = {c.cell_id: c.config.stages for c in camp.cells}
    assert "closed_loop" in stages["geometry=b-s000"] and "closed_loop" not in stages["geometry=a-s000"]


def test_geometry_with_a_grid():
    camp = parse(TWO.replace("[[campaign.geometry]]\nname = \"a\"",
                             "[campaign.grid]\n\"impulse.noise_rms_fraction\" = [0.02, 0.05]\n"
                             "[[campaign.geometry]]\nname = \"a\"", 1))
    assert len(camp.cells) == 8
    assert camp.grid_keys == ("geometry", "impulse.noise_rms_fraction")
    assert camp.cells[0].cell_id == "geometry=a-noise_rms_fraction=0.02-s000"


@pytest.mark.parametrize(("edit", "message"), [
    (("name = \"b\"", "name = \"a\""), "'a' is listed more than once"),
    (("name = \"b\"", "name = \"b/c\""), "name = 'b/c'"),
    (("name = \"b\"", "name = 3"), "name = 3"),
    (("truss.pattern = \"x-braced\"", "truss.pattern = \"zigzag\""), "zigzag"),
    (("truss.pattern = \"x-braced\"", "truss.bayz = 3"), "bayz"),
    (("truss.pattern = \"x-braced\"", "seed = 3"), "geometry 'b': key 'seed'"),
    (("truss.pattern = \"x-braced\"", "stages = [\"plant\"]"), "key 'stages'"),
    (("description = \"x-braced\"", "description = 1"), "description = 1"),
    (("truss.pattern = \"x-braced\"", "truss.pattern = \"diagonal\""), "same run configuration as 'a'"),
    (("[base]", "[campaign.grid]\n\"truss.pattern\" = [\"diagonal\"]\n[base]"), "also a grid axis"),
    (("[base]", "[[campaign.group]]\nname = \"g\"\ngeometries = [\"c\"]\n[base]"), "'c' is not a"),
    (("[base]", "[[campaign.group]]\nname = \"g\"\ngeometries = []\n[base]"), "geometries = \\[\\]"),
])
def test_bad_geometry_is_one_error_naming_the_value(edit, message):
    with pytest.raises(spec.CampaignError, match=message):
        parse(TWO.replace(*edit, 1))


def test_geometry_must_be_an_array_of_tables():
    with pytest.raises(spec.CampaignError, match="array of tables"):
        spec.parse_campaign({"campaign": {"seeds": 1, "geometry": {"name": "a"}}})


def test_cli_bad_geometry_exits_2(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text(TWO.replace("truss.pattern = \"x-braced\"", "truss.pattern = \"zigzag\"", 1))
    r = subprocess.run([sys.executable, "-m", "harness", "campaign", "--config", str(p), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "zigzag" in r.stderr


def test_shipped_geometry_campaign():
    camp = spec.load_campaign(GEOMETRY_CAMPAIGN)
    assert len(camp.geometries) >= 12
    cells = {}
    for c in camp.cells:
        cells.setdefault(dict(c.values)["geometry"], []).append(c)
    assert len(cells) == len(camp.geometries) and all(len(v) >= 5 for v in cells.values())
    configs = [v[0].config for v in cells.values()]
    assert {c.truss.pattern for c in configs} == {"diagonal", "alternating", "x-braced"}
    assert len({c.truss.fixed_nodes for c in configs}) >= 2 and len({c.truss.n_bays for c in configs}) >= 3
    assert all(len(c.truss.actuators) == 3 and len(c.truss.extra_sensors) == 3 for c in configs)
    assert all(c.impulse.noise_rms_fraction == 0.05 and "control" in c.stages for c in configs)


def test_paper_like_is_one_of_the_campaigns_geometries():
    """models/paper_like.toml is a valid run config whose truss is that of one geometry of the shipped campaign."""
    from harness.config import load_config

    cfg = load_config(ROOT / "models" / "paper_like.toml")
    camp = spec.load_campaign(GEOMETRY_CAMPAIGN)
    assert "control" in cfg.stages
    assert any(c.config.truss == cfg.truss and c.config.identification.order == cfg.identification.order
               for c in camp.cells)
