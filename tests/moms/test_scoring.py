"""``moms.scoring.match_modes``: identified modes against a known truth.

Oracles: the exact modes score zero; a permutation, a sign flip, known perturbations and
dropped or split modes give the errors and pairings written down here by hand.
"""

from __future__ import annotations

import numpy as np
import pytest

from harness.sim.truss import TrussSpec, build_truss, normal_modes
from moms.scoring import ModeMatch, found_truth_modes, match_frequencies, match_modes, modal_energy_share
from moms.types import NormalModes

pytestmark = pytest.mark.numerics

ZETA = 1e-3


@pytest.fixture(scope="module")
def truth():
    t = build_truss(TrussSpec())
    omega, phi = normal_modes(t.M, t.K)
    zeta = np.full(omega.size, ZETA)
    return omega, zeta, t.C_vel @ phi, t.B_force.T @ phi


def modes_of(omega, zeta, phi_s, phi_u) -> NormalModes:
    return NormalModes(omega_rad_s=omega, zeta=zeta, phi_sensors=phi_s, phi_inputs=phi_u,
                       Xi=np.diag(2 * zeta * omega), collocated=np.arange(phi_u.shape[0]),
                       complexity=np.zeros(omega.size))


def score(modes, truth) -> ModeMatch:
    omega, zeta, phi_s, _ = truth
    return match_modes(modes, omega_true_rad_s=omega, zeta_true=zeta, phi_sensors_true=phi_s)


def test_exact_modes_score_zero(truth):
    m = score(modes_of(*truth), truth)
    n = truth[0].size
    assert m.n_modes == n and m.missed == ()
    np.testing.assert_array_equal(m.truth_index, np.arange(n))
    np.testing.assert_array_equal(m.freq_err, np.zeros(n))
    np.testing.assert_array_equal(m.zeta_err, np.zeros(n))
    np.testing.assert_array_equal(m.shape_err, np.zeros(n))


def test_permuted_and_sign_flipped_modes_pair_back(truth):
    omega, zeta, phi_s, phi_u = truth
    rng = np.random.default_rng(11)
    perm = rng.permutation(omega.size)
    sign = np.where(rng.random(omega.size) < 0.5, -1.0, 1.0)
    m = score(modes_of(omega[perm], zeta[perm], phi_s[:, perm] * sign, phi_u[:, perm] * sign), truth)
    np.testing.assert_array_equal(m.truth_index, perm)
    assert m.missed == ()
    np.testing.assert_array_equal(m.shape_err, np.zeros(omega.size))  # the sign is undone exactly
    np.testing.assert_array_equal(m.freq_err, np.zeros(omega.size))


def test_known_perturbations_give_known_errors(truth):
    """f scaled by (1 + e_i), zeta shifted by d_i, shape plus a component orthogonal to it."""
    omega, zeta, phi_s, phi_u = truth
    n = omega.size
    rng = np.random.default_rng(5)
    # |ln(1 + e_i)| below 0.4 of the log-gap to the nearest neighbour (the closest truss pair is
    # 0.06 % apart): each perturbed mode stays nearest to its own truth mode.
    gap = np.diff(np.log(omega))
    e = 0.4 * np.minimum(np.r_[np.inf, gap], np.r_[gap, np.inf]) * rng.uniform(-1, 1, n)
    d = 1e-4 * rng.uniform(-1, 1, n)
    noise = rng.standard_normal(phi_s.shape)
    ortho = noise - phi_s * (np.sum(noise * phi_s, axis=0) / np.sum(phi_s**2, axis=0))
    eps = 0.02 * rng.uniform(0.1, 1, n)
    pert = phi_s + eps * ortho * np.linalg.norm(phi_s, axis=0) / np.linalg.norm(ortho, axis=0)
    m = score(modes_of(omega * (1 + e), zeta + d, -pert, phi_u), truth)
    np.testing.assert_array_equal(m.truth_index, np.arange(n))
    np.testing.assert_allclose(m.freq_err, e, rtol=1e-9, atol=1e-15)  # (f(1+e) - f)/f, rounding only
    np.testing.assert_allclose(m.zeta_err, d, rtol=1e-9, atol=1e-15)
    # ||phi + eps |phi| u - phi|| / |phi| = eps for a unit vector u orthogonal to phi; sign undone
    np.testing.assert_allclose(m.shape_err, eps, rtol=1e-9)


def test_missed_and_split_modes(truth):
    omega, zeta, phi_s, phi_u = truth
    # identified: truth modes 0, 2, 2 (split: a second copy 0.5 % higher, where mode 3 is 22 % higher), 5;
    # truth modes 1, 3, 4, 6.. missed
    idx = np.array([0, 2, 2, 5])
    om = omega[idx] * np.array([1.0, 1.0, 1.005, 1.0])
    m = score(modes_of(om, zeta[idx], phi_s[:, idx], phi_u[:, idx]), truth)
    np.testing.assert_array_equal(m.truth_index, idx)
    assert m.missed == (1, 3, 4) + tuple(range(6, omega.size))
    assert all(isinstance(i, int) for i in m.missed)
    np.testing.assert_allclose(m.freq_err, [0, 0, 0.005, 0], atol=1e-14)
    # nearest in *relative* frequency: just below the geometric mean of modes 0 and 1 pairs with
    # mode 0, just above with mode 1 (the arithmetic midpoint would pair with mode 0 either way)
    mid = np.sqrt(omega[0] * omega[1])
    for w, expect in ((mid * (1 - 1e-9), 0), (mid * (1 + 1e-9), 1)):
        near = score(modes_of(np.array([w]), zeta[:1], phi_s[:, :1], phi_u[:, :1]), truth)
        assert near.truth_index.tolist() == [expect]


def test_bad_shapes_raise_value_error(truth):
    omega, zeta, phi_s, phi_u = truth
    modes = modes_of(*truth)
    with pytest.raises(ValueError, match="zeta_true"):
        match_modes(modes, omega_true_rad_s=omega, zeta_true=zeta[:-1], phi_sensors_true=phi_s)
    with pytest.raises(ValueError, match="phi_sensors_true"):
        match_modes(modes, omega_true_rad_s=omega, zeta_true=zeta, phi_sensors_true=phi_s[:3])


def test_modal_energy_share_equals_the_sum_over_the_zoh_markov_parameters(truth):
    # Oracle: each mode's exact ZOH Markov parameters (moms.discretize), squared and summed.
    from moms.discretize import discretize_zoh, markov_parameters
    from moms.types import StateSpace

    omega, zeta, phi_s, phi_u = truth
    dt, n_t = 1e-3, 3000
    energy = []
    for i in (0, 10, 35):
        a = np.array([[0.0, 1.0], [-omega[i] ** 2, -2 * zeta[i] * omega[i]]])
        b = np.vstack([np.zeros((1, phi_u.shape[0])), phi_u[:, i][None]])
        c = np.hstack([np.zeros((phi_s.shape[0], 1)), phi_s[:, i][:, None]])
        y = markov_parameters(discretize_zoh(StateSpace(a=a, b=b, c=c, d=np.zeros((c.shape[0], b.shape[1]))), dt), n_t)
        energy.append(np.sum(y**2))
    share = modal_energy_share(omega, zeta, phi_s, phi_u, n_t=n_t, dt_s=dt)
    assert share.sum() == pytest.approx(1.0, rel=1e-12)
    e = np.array(energy)
    sub = share[[0, 10, 35]]
    np.testing.assert_allclose(sub / sub.sum(), e / e.sum(), rtol=1e-9)


def test_match_frequencies_flags_far_and_duplicate_modes():
    ft = np.array([10.0, 20.0, 30.0])
    m = match_frequencies(np.array([10.001, 10.02, 20.2, 29.99, 45.0]), truth_freq_hz=ft)
    np.testing.assert_array_equal(m.truth_index, [0, 0, 1, 2, 2])
    # 20.2 is 1 % off (> 0.5 %); 10.02 is the second mode on truth mode 1 (the farther); 45 matches nothing
    np.testing.assert_array_equal(m.is_spurious, [False, True, True, False, True])
    # (f - f_t) / f_t cancels: the decimal inputs carry eps |f| of rounding, so the relative error of a
    # 1e-4 difference is up to 2 eps f / |f - f_t| = 4.4e-12 (IEEE arithmetic, the same on every machine)
    np.testing.assert_allclose(m.freq_err, [1e-4, 2e-3, 1e-2, -1 / 3000, 0.5], rtol=1e-11)
    np.testing.assert_array_equal(found_truth_modes(np.array([10.001, 29.99]), truth_freq_hz=ft), [True, False, True])
    # a mode between two close truth modes pairs with the free one (nearest is taken)
    close = match_frequencies(np.array([100.0, 100.02]), truth_freq_hz=np.array([99.8, 100.05]))
    np.testing.assert_array_equal(close.truth_index, [0, 1])  # 100.0's nearest (100.05) went to 100.02
    np.testing.assert_array_equal(close.is_spurious, [False, False])
    np.testing.assert_allclose(close.freq_err, [0.2 / 99.8, -0.03 / 100.05], rtol=1e-9)
    assert match_frequencies(np.zeros(0), truth_freq_hz=ft).truth_index.shape == (0,)
