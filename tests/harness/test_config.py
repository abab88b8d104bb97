"""harness.config: defaults round-trip, strict checking of user TOML."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from harness.config import (ConfigError, check_rom_order, config_from_dict, load_config, parse_case, rng_for,
                            to_toml)
from moms.selection import PERSISTENCE_MIN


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
    ({"closed_loop": {"long_twin_rel_se": 0.0}}, "closed_loop.long_twin_rel_se"),
    ({"closed_loop": {"fail_on_check": "no"}}, "closed_loop.fail_on_check"),
    ({"stages": ["plant", "identify"]}, "prefix"),
    ({"seed": True}, "seed"),
    ({"impulse": {"duration_s": 2.0}}, "hankel_block_rows/cols"),
    ({"truss": {"fixed_nodes": []}}, "free-free"),
    ({"impulse": 3}, "table"),
    ({"identification": {"persistence_min": 1.5}}, r"identification.persistence_min = 1.5: must be in \[0, 1\]"),
    ({"identification": {"persistence_min": -0.1}}, "identification.persistence_min"),
    ({"closed_loop": {"cases": ["MOMS:6:collocated"]}}, r"MOMS: N_C = 6 must be even, >= 8 .*Eq. 24"),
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
    c = parse_case("BR:24:hybrid")
    assert (c.method, c.n_c, c.feedback, c.name) == ("BR", 24, "hybrid", "BR_nc24_hybrid")


@pytest.mark.parametrize("bad", ["BR:24", "XX:24:hybrid", "BR:x:hybrid", "BR:23:hybrid", "BR:24:other"])
def test_parse_case_refuses(bad):
    with pytest.raises(ConfigError, match="closed-loop case"):
        parse_case(bad)


def test_empty_feedback_set_refused_before_work():
    """No extra sensors: the noncollocated set is empty; asking for it is one ConfigError naming the key."""
    with pytest.raises(ConfigError, match="control.feedback_sets: 'noncollocated' is empty"):
        config_from_dict({"truss": {"extra_sensors": []}}, stages=("plant", "impulse", "identify", "control"))
    with pytest.raises(ConfigError, match="closed_loop.cases: 'MOMS:12:noncollocated'"):
        config_from_dict({"truss": {"extra_sensors": []}, "control": {"feedback_sets": ["collocated"]},
                          "closed_loop": {"cases": ["MOMS:12:noncollocated"]}})
    # collocated only: accepted
    cfg = config_from_dict({"truss": {"extra_sensors": []}, "control": {"feedback_sets": ["collocated"]},
                            "closed_loop": {"cases": ["MOMS:12:collocated"]}})
    assert cfg.control.feedback_sets == ("collocated",)


def test_weights_and_rho_grid_have_one_source():
    ctl = load_config(None).control
    w = ctl.weights
    assert (w.q_weight, w.r_weight, w.w_intensity, w.v_intensity) == (0.25, 0.01, 1.0, 0.01)  # the paper's (Eqs. 33, 35)
    np.testing.assert_allclose(ctl.rhos, np.logspace(-4, 4, 41), rtol=1e-15)
    with pytest.raises(ConfigError, match="control.v_intensity"):
        config_from_dict({"control": {"v_intensity": 0.0}})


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


@pytest.mark.parametrize(("n_c", "max_order", "ok"), [
    (8, 70, True), (70, 70, True), (8, 0, True), (6, 70, False), (9, 70, False), (72, 70, False), (1000, 0, True)])
def test_the_eq24_rule_of_a_moms_order(n_c, max_order, ok):
    """N_C even, >= 2 n_u + 2 (n_u = 3: 8), <= the model order unless that is 0 (automatic)."""
    if ok:
        check_rom_order("k", n_c, n_u=3, max_order=max_order, order_name="the order")
    else:
        with pytest.raises(ConfigError, match=f"k: N_C = {n_c} must be even, >= 8"):
            check_rom_order("k", n_c, n_u=3, max_order=max_order, order_name="the order")


def test_rom_sizes_and_moms_cases_follow_the_one_eq24_rule():
    """One actuator: N_C = 4 is the smallest MOMS order (2 x 1 + 2), for control.rom_sizes and the cases alike."""
    one = {"truss": {"actuators": ["t9_z"]}, "control": {"rom_sizes": [4], "table1_n_c": 4}}
    config_from_dict({**one, "closed_loop": {"cases": ["MOMS:4:collocated"]}})
    with pytest.raises(ConfigError, match=r"control.rom_sizes: N_C = 2 must be even, >= 4"):
        config_from_dict({**one, "control": {"rom_sizes": [2], "table1_n_c": 4}})
    with pytest.raises(ConfigError, match=r"MOMS:2:collocated'?: MOMS: N_C = 2 must be even, >= 4"):
        config_from_dict({**one, "closed_loop": {"cases": ["MOMS:2:collocated"]}})


def test_persistence_min_is_a_config_key():
    """The default keeps today's criterion (persistence reported, not a test); a set value round-trips
    (``tests/moms/test_selection.py`` checks that the identify stage applies it)."""
    assert config_from_dict({}).identification.persistence_min == PERSISTENCE_MIN == 0.0
    cfg = config_from_dict({"identification": {"persistence_min": 0.5}})
    assert cfg.identification.persistence_min == 0.5
    assert tomllib.loads(to_toml(cfg))["identification"]["persistence_min"] == 0.5
