"""harness.config: defaults round-trip, strict checking of user TOML."""

from __future__ import annotations

import tomllib

import pytest

from harness.config import ConfigError, config_from_dict, load_config, parse_case, rng_for, to_toml


def test_resolved_toml_round_trips_to_the_same_config():
    cfg = load_config(None)
    assert config_from_dict(tomllib.loads(to_toml(cfg))) == cfg


def test_override_a_subset(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("seed = 5\n[impulse]\nduration_s = 6.0\n")
    cfg = load_config(p)
    assert cfg.seed == 5 and cfg.impulse.duration_s == 6.0 and cfg.impulse.sample_rate_hz == 1000.0


@pytest.mark.parametrize(("data", "match"), [
    ({"bogus": 1}, "unknown key 'bogus'"),
    ({"impulse": {"bogus": 1}}, "unknown key 'impulse.bogus'"),
    ({"impulse": {"noise_rms_fraction": -0.05}}, "impulse.noise_rms_fraction"),
    ({"impulse": {"sample_rate_hz": 500.0}}, "twice the highest natural frequency"),
    ({"impulse": {"sample_rate_hz": 1500.0}}, "integer number of times"),
    ({"impulse": {"duration_s": "long"}}, "impulse.duration_s = 'long': must be a number"),
    ({"truss": {"extra_sensors": ["b0_z", "t7_z", "b4_z"]}}, "fixed"),
    ({"truss": {"actuators": ["t9"]}}, "<node>_<x|z>"),
    ({"truss": {"n_bays": 2.5}}, "truss.n_bays"),
    ({"physics": {"zeta": 1.5}}, "physics.zeta"),
    ({"physics": {"timestep_s": 0.01}}, "too large"),
    ({"control": {"rom_sizes": [7]}}, "control.rom_sizes"),
    ({"control": {"methods": ["POD"]}}, "control.methods"),
    ({"identification": {"order": 71}}, "identification.order"),
    ({"closed_loop": {"cases": ["MOMS:24"]}}, "closed-loop case"),
    ({"stages": ["plant", "identify"]}, "prefix"),
    ({"seed": True}, "seed"),
    ({"impulse": {"duration_s": 2.0}}, "hankel_block_rows/cols"),
    ({"truss": {"fixed_nodes": []}}, "free-free"),
    ({"impulse": 3}, "table"),
])
def test_bad_values_name_the_key(data, match):
    with pytest.raises(ConfigError, match=match):
        config_from_dict(data)


def test_missing_or_broken_file(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "none.toml")
    p = tmp_path / "bad.toml"
    p.write_text("seed = = 3")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(p)


def test_free_free_runs_plant_and_impulse():
    cfg = config_from_dict({"truss": {"fixed_nodes": []}}, stages=("plant", "impulse"))
    assert cfg.truss.fixed_nodes == ()


def test_parse_case():
    assert parse_case("BR:24:hybrid", rom_sizes=None) == ("BR", 24, "hybrid")


def test_rng_streams_are_independent_and_reproducible():
    cfg = load_config(None)
    a = rng_for(cfg, "impulse-noise").standard_normal(4)
    b = rng_for(cfg, "impulse-noise").standard_normal(4)
    c = rng_for(cfg, "closed-loop").standard_normal(4)
    assert (a == b).all() and not (a == c).any()
    # names sharing a long common prefix (the closed-loop cases) must still get independent streams
    d = rng_for(cfg, "closed-loop/MOMS_nc24_collocated").standard_normal(4)
    e = rng_for(cfg, "closed-loop/MOMS_nc12_collocated").standard_normal(4)
    assert not (d == e).any()
