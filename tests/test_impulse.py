"""harness.sim.impulse: MuJoCo impulse tests vs the exact ZOH discretization; noise statistics."""

from __future__ import annotations

import numpy as np
import pytest

from harness.sim.impulse import add_noise, simulate_impulses
from moms.sampling import discretize_zoh, markov_parameters

#: Per-channel rms error of MuJoCo (RK4, h = 1e-4 s, damping evaluated at every stage) vs the
#: exact ZOH Markov parameters, as a fraction of the channel rms. RK4's phase error per unit
#: time is (omega h)^4 / 120 * omega: 1.1e-5 * 1820 rad/s at the top mode, which has decayed by
#: e after 1/(zeta omega) = 0.55 s, so its accumulated phase error is ~0.01 rad; weighted by the
#: top modes' share of the velocity response that gives ~9e-4 (measured). The issue's target is 0.1 %.
ZOH_RTOL = 1e-3
SAMPLE_RATE_HZ = 1000.0


@pytest.fixture(scope="module")
def clean(plant):
    return simulate_impulses(plant, sample_rate_hz=SAMPLE_RATE_HZ, duration_s=3.0)


@pytest.mark.mujoco
def test_mujoco_impulse_matches_exact_zoh(clean, truth):
    exact = markov_parameters(discretize_zoh(truth.second_order.state_space(), 1 / SAMPLE_RATE_HZ), clean.shape[0])
    np.testing.assert_array_equal(clean[0], 0.0)  # Y_0 = D = 0: velocity does not jump under a force
    err = np.sqrt(np.mean((clean - exact) ** 2, axis=0)) / np.sqrt(np.mean(exact**2, axis=0))
    assert err.max() < ZOH_RTOL, f"max per-channel rms error {err.max():.2e}"


@pytest.mark.mujoco
def test_impulse_response_reciprocity(clean):
    # Maxwell-Betti: collocated block of the Markov parameters is symmetric (Y_ij = Y_ji), up to the
    # integrator error (same bound as above, relative to the channel rms)
    coll = clean[:, :3, :]
    asym = np.abs(coll - coll.transpose(0, 2, 1)).max()
    assert asym < ZOH_RTOL * np.abs(coll).max()


@pytest.mark.mujoco
def test_bad_sample_rate_is_rejected(plant):
    with pytest.raises(ValueError, match="integer"):
        simulate_impulses(plant, sample_rate_hz=1500.0, duration_s=0.1)


def _fake_clean(rng):
    t = np.arange(4001) * 1e-3
    return np.stack([np.sin(2 * np.pi * f * t)[:, None] * np.exp(-t[:, None]) * np.ones(3)
                     for f in (3.0, 17.0, 40.0, 55.0, 80.0, 123.0)], axis=1) * rng.uniform(0.5, 2, (6, 3))


def test_noise_is_5_percent_rms_per_channel():
    rng = np.random.default_rng(1)
    y = _fake_clean(rng)
    noisy, noise_rms = add_noise(y, fraction=0.05, rng=np.random.default_rng(7))
    sample = np.sqrt(np.mean((noisy - y) ** 2, axis=0)) / np.sqrt(np.mean(y**2, axis=0))
    # sample rms of 4001 Gaussian draws: relative standard error 1/sqrt(2 n) = 1.1 %; 5 sigma = 5.6 %
    np.testing.assert_allclose(sample, 0.05, rtol=0.056)
    np.testing.assert_allclose(noise_rms, 0.05 * np.sqrt(np.mean(y**2, axis=0)))


def test_same_seed_same_noise_different_seed_different_noise():
    y = _fake_clean(np.random.default_rng(1))
    a, _ = add_noise(y, fraction=0.05, rng=np.random.default_rng(3))
    b, _ = add_noise(y, fraction=0.05, rng=np.random.default_rng(3))
    c, _ = add_noise(y, fraction=0.05, rng=np.random.default_rng(4))
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 0


def test_negative_noise_is_rejected():
    with pytest.raises(ValueError, match=">= 0"):
        add_noise(np.ones((3, 2, 1)), fraction=-0.1, rng=np.random.default_rng(0))
