"""Identification away from the default: a covering matrix of trusses, layouts and noise levels.

Each point runs the identify stage (ERA order study, the physical-mode criterion of
``moms.selection``, CBSI, MOMS) on one seeded data set and checks, with the truth used only
to score:

* the identification completes;
* **no kept mode is more than 0.5 % in frequency from a truth mode** (and no two kept modes
  sit on one truth mode): ``moms.scoring.match_frequencies``;
* every truth mode whose share of the noise-free response energy
  (``moms.scoring.modal_energy_share``, the truth's modal decomposition of the noise-free
  Markov parameters) exceeds ``ENERGY_FACTOR`` x noise^2 is found by a kept mode within 0.5 %.
  The noise energy of the record is noise^2 times the signal energy, so the threshold says:
  a mode carrying at least five times the noise energy of the whole record must be found.
  Over the study (``benchmarks/study_identification.py``: 100 data sets, noise 1-20 %, five
  layouts; README) the strongest truth mode that ERA found but the criterion dropped had a
  share of ``STUDY_MAX_DROPPED_RATIO`` x noise^2 (one of four modes within 0.2 % of each other
  at 228 Hz in the 20-bay truss, at 5 %, which ERA mixes: complexity 0.49); ``ENERGY_FACTOR``
  is about twice that. (One stronger miss, 5.9 noise^2, was not in ERA's output at all: the 0.55 Hz first
  mode of the 20-bay diagonal truss at 20 % noise, 2.4 cycles in the 4.4 s Hankel window, a
  record-length limit rather than the criterion's.)

Data: the exact ZOH Markov parameters of the truth plus the impulse stage's seeded noise
(``harness.sim.impulse.add_noise``; MuJoCo's responses agree with them to <= 0.1 % rms), and
MuJoCo impulse responses for one point. The 6- to 12-bay points use the ``moms.era`` default
Hankel size (200 x 2000 blocks, a 2.2 s window) to stay lean; the default configuration, the
20-bay points and the 1-input / 2-sensor point use the configured 400 x 4000 (4.4 s): the 20-bay
truss's first mode, 0.55 Hz, came out 1.1 % off at 20 % noise with the 2.2 s window, and with
200 x 2 Hankel rows the automatic order cannot see the noise floor (``moms.era.signal_order``).

Coverage: noise 1, 5, 10, 20 %; 6, 9, 12, 20 bays; 1-4 actuators; 2-8 sensors; the three
bar patterns; cantilever (free-free: ``tests/harness/stages/test_free_free.py``).
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from harness.config import ConfigError, config_from_dict, rng_for
from harness.sim.impulse import add_noise
from harness.stages.identify import IdentificationError, identify, required_modes, sweep_orders
from harness.stages.impulse import ImpulseResult, impulse
from harness.stages.plant import plant
from moms.discretize import discretize_zoh, markov_parameters
from moms.scoring import found_truth_modes

pytestmark = pytest.mark.numerics

#: Largest energy share / noise^2 of a truth mode ERA found and the criterion dropped, over the study.
STUDY_MAX_DROPPED_RATIO = 2.3
#: A truth mode with a share of the response energy above ENERGY_FACTOR x noise^2 must be found.
ENERGY_FACTOR = 5.0
#: The moms.era default Hankel size, blocks (lean points).
LEAN_HANKEL = {"hankel_block_rows": 200, "hankel_block_cols": 2000}

#: id -> (truss section, noise fraction, seed, identification section, data source)
POINTS = {
    "9 bays diagonal 3 act 6 sensors 5 % (default)": ({}, 0.05, 20261213, {}, "exact"),
    "6 bays alternating 1 act 2 sensors 1 % (MuJoCo)": (
        {"n_bays": 6, "pattern": "alternating", "actuators": ["t6_z"], "extra_sensors": ["b4_x"]},
        0.01, 11, {"order": 0}, "mujoco"),
    "6 bays diagonal 4 act 5 sensors 1 %": (
        {"n_bays": 6, "actuators": ["t6_z", "b4_z", "t3_z", "b6_x"], "extra_sensors": ["t5_x"]},
        0.01, 17, {"order": 0, **LEAN_HANKEL}, "exact"),
    "9 bays x-braced 2 act 6 sensors 10 %": (
        {"pattern": "x-braced", "actuators": ["t9_z", "b6_z"], "extra_sensors": ["b9_x", "t7_z", "b4_z", "t5_x"]},
        0.10, 12, {**LEAN_HANKEL}, "exact"),
    "12 bays diagonal 3 act 6 sensors 10 %": (
        {"n_bays": 12, "actuators": ["t12_z", "b8_z", "t4_z"], "extra_sensors": ["b12_x", "t9_z", "b5_z"]},
        0.10, 13, {"order": 0, **LEAN_HANKEL}, "exact"),
    "12 bays x-braced 4 act 8 sensors 20 %": (
        {"n_bays": 12, "pattern": "x-braced", "actuators": ["t12_z", "b8_z", "t4_z", "b11_x"],
         "extra_sensors": ["b12_x", "t9_z", "b5_z", "t2_z"]}, 0.20, 14, {"order": 0, **LEAN_HANKEL}, "exact"),
    "20 bays diagonal 3 act 6 sensors 5 %": (
        {"n_bays": 20, "actuators": ["t20_z", "b13_z", "t6_z"], "extra_sensors": ["b20_x", "t15_z", "b9_z"]},
        0.05, 15, {"order": 0}, "exact"),
    "20 bays alternating 2 act 4 sensors 20 %": (
        {"n_bays": 20, "pattern": "alternating", "actuators": ["t20_z", "b13_z"], "extra_sensors": ["b20_x", "t10_z"]},
        0.20, 16, {"order": 0}, "exact"),
}


def exact_impulse(p, cfg) -> ImpulseResult:
    """The truth's exact ZOH Markov parameters plus the run's seeded measurement noise."""
    imp = cfg.impulse
    dt = 1.0 / imp.sample_rate_hz
    exact = markov_parameters(discretize_zoh(p.truth.second_order.state_space(), dt),
                              int(round(imp.duration_s * imp.sample_rate_hz)) + 1)
    y, rms = add_noise(exact, fraction=imp.noise_rms_fraction, rng=rng_for(cfg, "impulse-noise"))
    return ImpulseResult(dt_s=dt, Y_clean=exact, Y_noisy=y, Y_exact_zoh=exact, seed=cfg.seed,
                         noise_rms_fraction=imp.noise_rms_fraction, noise_rms=rms,
                         sensor_names=tuple(p.truss.sensor_names), actuator_names=tuple(p.truss.actuator_names))


@functools.lru_cache(maxsize=None)
def run_point(point: str):
    truss, noise, seed, ident, source = POINTS[point]
    cfg = config_from_dict({"seed": seed, "truss": truss, "impulse": {"noise_rms_fraction": noise},
                            "identification": ident}, stages=("plant", "impulse", "identify"))  # validated
    p = plant(cfg)
    imp = (impulse(p, cfg.impulse, rng=rng_for(cfg, "impulse-noise"), seed=seed) if source == "mujoco"
           else exact_impulse(p, cfg))
    return p, noise, identify(imp, p, cfg.identification)


def params():
    for point, (*_, source) in POINTS.items():
        marks = [pytest.mark.mujoco, pytest.mark.slow] if source == "mujoco" else []
        yield pytest.param(point, id=point, marks=marks)


@pytest.mark.parametrize("point", params())
def test_kept_modes_are_truth_modes_and_strong_modes_are_found(point):
    p, noise, res = run_point(point)
    sel, em = res.selection, res.score.era_match
    f_true = p.truth.omega_rad_s / (2 * np.pi)
    kept = sel.kept_index
    assert kept.size == res.modes.n_modes >= 1
    bad = [f"{sel.freq_hz[i]:.2f} Hz ({100 * em.freq_err[i]:+.2f} % from truth mode {em.truth_index[i] + 1})"
           for i in kept if em.is_spurious[i]]
    assert not bad, f"kept spurious modes: {bad}"
    assert np.abs(em.freq_err[kept]).max() <= 0.005
    share = res.score.energy_share
    strong = share > ENERGY_FACTOR * noise**2
    found = found_truth_modes(sel.freq_hz[kept], truth_freq_hz=f_true)
    missed = np.flatnonzero(strong & ~found)
    assert not missed.size, (f"truth modes {(missed + 1).tolist()} with energy shares "
                             f"{[f'{share[j]:.1e}' for j in missed]} > {ENERGY_FACTOR:g} x noise^2 = "
                             f"{ENERGY_FACTOR * noise**2:.1e} not found")
    # every dropped mode says why; the kept modes are what CBSI and MOMS got
    assert all(sel.reasons[i] for i in sel.dropped_index) and not any(sel.reasons[i] for i in kept)
    np.testing.assert_allclose(res.modes.omega_rad_s / (2 * np.pi), sel.freq_hz[kept], rtol=1e-12)


def test_default_configuration_finds_its_35_modes_and_no_spurious_one():
    p, _, res = run_point("9 bays diagonal 3 act 6 sensors 5 % (default)")
    em, sel = res.score.era_match, res.selection
    assert res.realization.order == 70
    assert res.modes.n_modes == 35
    assert not em.is_spurious[sel.kept_index].any()
    assert len(res.summary().missed_truth_modes) == 1


def test_too_few_modes_for_the_rom_sizes_is_one_clear_error():
    p, _, res = run_point("6 bays diagonal 4 act 5 sensors 1 %")
    cfg = config_from_dict({"seed": 17, "truss": POINTS["6 bays diagonal 4 act 5 sensors 1 %"][0],
                            "impulse": {"noise_rms_fraction": 0.01}, "identification": {"order": 0, **LEAN_HANKEL}},
                           stages=("plant", "impulse", "identify"))
    n = res.modes.n_modes
    with pytest.raises(IdentificationError, match=rf"{n} of {res.selection.n_modes} ERA modes kept .* need >= {n + 1} "
                                                  rf"modes"):
        identify(exact_impulse(p, cfg), p, cfg.identification, min_modes=n + 1)
    assert required_modes(cfg.control, 4) == 15  # table1_n_c = 30 states


@pytest.mark.parametrize("ident, match", [
    ({"order": 71}, r"identification.order = 71: must be 0 \(automatic.* or an even number >= 2 \(this truss has 36"),
    ({"order": -2}, r"identification.order = -2: must be 0"),
    ({"order_sweep_min": 80, "order_sweep_max": 60}, r"order_sweep_min/max/step = 80/60/2: need 2 <= min <= max"),
    ({"order": 70, "order_sweep_min": 70, "order_sweep_max": 70}, r"needs at least two orders"),
])
def test_bad_orders_are_config_errors(ident, match):
    with pytest.raises(ConfigError, match=match):  # config_from_dict validates
        config_from_dict({"identification": ident}, stages=("plant", "impulse", "identify"))


def test_automatic_sweep_is_the_papers_around_order_70():
    cfg = config_from_dict({}, stages=("plant", "impulse", "identify"))
    assert sweep_orders(cfg.identification) == list(range(40, 81, 2))
    assert sweep_orders(cfg.identification, 116) == list(range(86, 127, 2))
