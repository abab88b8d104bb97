"""harness.sim.impulse: MuJoCo impulse tests vs the exact ZOH discretization; rollout vs the stepwise
reference; noise statistics."""

from __future__ import annotations

import numpy as np
import pytest

from harness.sim.impulse import add_noise, simulate_impulses
from moms.discretize import discretize_zoh, markov_parameters
from oracles import simulate_impulses_stepwise

pytestmark = pytest.mark.numerics

#: Per-channel rms error of MuJoCo (RK4, h = 1e-4 s, damping evaluated at every stage) vs the
#: exact ZOH Markov parameters, as a fraction of the channel rms. RK4's phase error per unit
#: time is (omega h)^4 / 120 * omega: 1.1e-5 * 1820 rad/s at the top mode, which has decayed by
#: e after 1/(zeta omega) = 0.55 s, so its accumulated phase error is ~0.01 rad; weighted by the
#: top modes' share of the velocity response that gives ~9e-4 (measured). The issue's target is 0.1 %.
ZOH_RTOL = 1e-3
SAMPLE_RATE_HZ = 1000.0
#: The rollout path against the stepwise reference: the issue asks for 1e-12 relative (max abs
#: difference over the max abs response); the two compute the same mj_step sequence from the same
#: states, so they are checked bitwise as well (see the harness.sim.impulse docstring).
STEPWISE_RTOL = 1e-12
#: A short record for the path comparisons (0.3 s: 301 samples, 3001 steps per input, ~0.3 s of
#: stepwise wall time for 3 inputs), cut into chunks of 13 samples (130 steps). On 2 threads the
#: calls pair the inputs (0, 1), (2, 0), (1, 2), ...: 22 restarts per input, and near the end a
#: call of 11 steps (input 0's last, 11 = 3001 - 2990) leaves input 2 between two sample times
#: (step 2871), so reading from a misaligned start is exercised too.
SHORT_S = 0.3
SHORT_CHUNK = 13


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


@pytest.fixture(scope="module")
def stepwise(plant):
    return simulate_impulses_stepwise(plant, sample_rate_hz=SAMPLE_RATE_HZ, duration_s=SHORT_S)


@pytest.mark.mujoco
def test_rollout_equals_the_stepwise_reference(plant, stepwise):
    assert stepwise.shape == (301, 6, 3) and np.abs(stepwise).max(axis=0).min() > 0  # a response on every channel
    done = []
    got = simulate_impulses(plant, sample_rate_hz=SAMPLE_RATE_HZ, duration_s=SHORT_S, threads=2,
                            chunk_samples=SHORT_CHUNK, progress=done.append)
    assert len(done) > 30 and np.all(np.diff(done) > 0) and done[-1] == 3 * 301  # samples read, all inputs
    rel = np.abs(got - stepwise).max() / np.abs(stepwise).max()
    assert rel <= STEPWISE_RTOL, f"rollout vs stepwise: {rel:.2e} relative"
    np.testing.assert_array_equal(got, stepwise)


@pytest.mark.mujoco
def test_rollout_does_not_depend_on_the_thread_count_or_chunks(plant, stepwise):
    # 1 thread: the rollouts run one after another on the calling thread; 2: two pool threads, the three
    # inputs taking turns (two of them in the first call, the third after); 3: one thread each (more threads
    # than this machine's 2 cores), the whole record in one call
    for threads in (1, 2, 3):
        got = simulate_impulses(plant, sample_rate_hz=SAMPLE_RATE_HZ, duration_s=SHORT_S, threads=threads,
                                chunk_samples=10_000)
        np.testing.assert_array_equal(got, stepwise, err_msg=f"threads = {threads}")


@pytest.mark.mujoco
def test_rollout_at_another_sample_rate_equals_the_stepwise_reference(plant):
    # 250 Hz: 40 physics steps per sample; chunks of 4 samples
    ref = simulate_impulses_stepwise(plant, sample_rate_hz=250.0, duration_s=0.1)
    got = simulate_impulses(plant, sample_rate_hz=250.0, duration_s=0.1, threads=2, chunk_samples=4)
    assert ref.shape == (26, 6, 3)
    np.testing.assert_array_equal(got, ref)


@pytest.mark.mujoco
def test_an_unstable_integration_is_an_error(truss, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warning to MUJOCO_LOG.TXT in the working directory
    # RK4 is stable for omega h < 2.83; the top mode's omega = 1820 rad/s at h = 5 ms gives 9.1: the
    # response grows until MuJoCo warns (huge qacc) and resets, and rollout stops stepping
    from harness.sim.plant import load_plant
    from harness.sim.truss import to_mjcf

    coarse = load_plant(to_mjcf(truss), truss, zeta=1e-3, timestep_s=5e-3)
    with pytest.raises(RuntimeError, match="MuJoCo stopped stepping between t = 0 s and 1 s"):
        simulate_impulses(coarse, sample_rate_hz=200.0, duration_s=2.0, chunk_samples=200)


@pytest.mark.mujoco
@pytest.mark.parametrize("simulate", [simulate_impulses, simulate_impulses_stepwise])
def test_bad_sample_rate_is_rejected(plant, simulate):
    with pytest.raises(ValueError, match="integer"):
        simulate(plant, sample_rate_hz=1500.0, duration_s=0.1)


@pytest.mark.mujoco
@pytest.mark.parametrize("knobs", [{"threads": 0}, {"chunk_samples": 0}])
def test_bad_threads_or_chunk_is_rejected(plant, knobs):
    with pytest.raises(ValueError, match=">= 1"):
        simulate_impulses(plant, sample_rate_hz=SAMPLE_RATE_HZ, duration_s=0.01, **knobs)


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
