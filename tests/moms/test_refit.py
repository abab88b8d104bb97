"""Residue refit (moms.refit) against exact synthetic modal data, ERA, and least-squares theory.

Truth: modal sums Y_k = sum_i 2 Re(R_i z_i^(k-1)) (+ real poles) built here directly, and the
hand-assembled truss (``harness.sim.truss``, pure numpy) discretized with ``moms.discretize``
(unit-sample ZOH pulse). No MuJoCo.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import hand_state_space
from moms import era as era_mod
from moms.refit import design_matrix, modal_state_space, pole_powers, refit_realization, refit_residues
from moms.discretize import discretize_zoh, markov_parameters
from moms.types import StateSpace

pytestmark = pytest.mark.numerics

DT_S = 1e-3
#: Relative tolerance of exact recovery: the design matrix of these systems has a condition
#: number below 1e3 (checked in the test), so residues come back to ~1e3 eps ~ 1e-13; 1e-9 is slack.
EXACT_RTOL = 1e-9


def modal_markov(z, residues, n_t, d=None):
    """Y_0 = d, Y_k = sum over complex z of 2 Re(R z^(k-1)) plus sum over real z of R z^(k-1)."""
    zk = pole_powers(z, n_t - 1)
    y = np.zeros((n_t,) + residues.shape[1:])
    for i, zi in enumerate(z):
        term = zk[:, i][:, None, None] * residues[i][None]
        y[1:] += term.real if zi.imag == 0 else 2 * term.real
    if d is not None:
        y[0] = d
    return y


def random_system(rng, n_modes, n_y, n_u, *, zeta_max=0.02, n_real=0):
    """Lightly damped modes at well-separated frequencies (one per 40 Hz band), rank-one residues."""
    f = 40.0 * np.arange(n_modes) + rng.uniform(2.0, 35.0, n_modes)
    zeta = rng.uniform(1e-4, zeta_max, n_modes)
    w = 2 * np.pi * f
    lam = -zeta * w + 1j * w * np.sqrt(1 - zeta**2)
    c = rng.standard_normal((n_y, n_modes)) + 1j * rng.standard_normal((n_y, n_modes))
    b = rng.standard_normal((n_modes, n_u)) + 1j * rng.standard_normal((n_modes, n_u))
    z = np.exp(lam * DT_S)
    if n_real:
        z = np.concatenate([z, np.linspace(1.0, 0.99, n_real).astype(complex)])
        c = np.hstack([c, rng.standard_normal((n_y, n_real))])
        b = np.vstack([b, rng.standard_normal((n_real, n_u))])
    return z, np.einsum("pi,ir->ipr", c, b)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), n_modes=st.integers(1, 5), n_y=st.integers(1, 4), n_u=st.integers(1, 3),
       n_real=st.integers(0, 2), method=st.sampled_from(["als", "projection"]))
def test_exact_recovery_of_rank_one_residues(seed, n_modes, n_y, n_u, n_real, method):
    """Noise-free modal data: the fit returns the residues and a continuous model with the same pulses."""
    rng = np.random.default_rng(seed)
    z, res = random_system(rng, n_modes, n_y, n_u, n_real=n_real)
    d = rng.standard_normal((n_y, n_u))
    y = modal_markov(z, res, 2001, d)
    fit = refit_residues(z, y, DT_S, method=method)
    assert fit.condition < 1e3
    scale = np.abs(res).max()
    np.testing.assert_allclose(fit.residues_full, res, rtol=0, atol=EXACT_RTOL * scale)
    # rank-one split: discrete residue c_i b_d,i with b_d = b_c (z - 1) / lambda (-> b_c dt at z = 1)
    zoh = np.where(z == 1, DT_S, (z - 1) / np.where(z == 1, 1, np.log(z) / DT_S))
    np.testing.assert_allclose(fit.residues * zoh[:, None, None], res, rtol=0, atol=EXACT_RTOL * scale)
    y_cont = markov_parameters(discretize_zoh(fit.continuous, DT_S), y.shape[0])
    np.testing.assert_allclose(y_cont, y, rtol=0, atol=EXACT_RTOL * np.abs(y).max())
    assert fit.continuous.n_states == 2 * n_modes + n_real
    assert fit.n_samples == 2000 and fit.n_pole_iterations == 0


def test_real_block_convention_is_eras():
    """modal_state_space on complex modes is moms.era's real 2x2-block model, bit for bit."""
    rng = np.random.default_rng(7)
    lam = -rng.uniform(0.1, 1, 4) + 1j * rng.uniform(10, 100, 4)
    b = rng.standard_normal((4, 3)) + 1j * rng.standard_normal((4, 3))
    c = rng.standard_normal((5, 4)) + 1j * rng.standard_normal((5, 4))
    d = rng.standard_normal((5, 3))
    ours, theirs = modal_state_space(lam, b, c, d), era_mod._real_modal_model(lam, b, c, d)
    for k in ("a", "b", "c", "d"):
        np.testing.assert_array_equal(getattr(ours, k), getattr(theirs, k))


@pytest.fixture(scope="module")
def truss_markov(truss):
    a, b, c = hand_state_space(truss)
    ss = StateSpace(a=a, b=b, c=c, d=np.zeros((c.shape[0], b.shape[1])))
    return markov_parameters(discretize_zoh(ss, DT_S), 4001)   # 4 s: enough for a 200 x 2000 Hankel matrix


def test_agrees_with_era_on_noise_free_truss(truss_markov):
    """At ERA's poles on exact data the refit residues are ERA's (both exact) and so is CBSI's input."""
    real = era_mod.era(truss_markov, DT_S, order=72, n_block_rows=200, n_block_cols=2000)
    ref, fit = refit_realization(real, truss_markov)
    r_era = np.einsum("pi,ir->ipr", real.modes.c_modal, real.modes.b_modal)
    # ERA's own residues are exact to ~1e-9 here (test_era); the refit matches them to that level
    err = np.abs(fit.residues - r_era).max(axis=(1, 2)) / np.abs(r_era).max(axis=(1, 2))
    assert err.max() < 1e-6, err.max()
    np.testing.assert_array_equal(ref.modes.z, real.modes.z)
    np.testing.assert_array_equal(ref.discrete.a, real.discrete.a)
    assert fit.weighted_misfit < 1e-2       # relative to the 1e-9 rms noise floor of exact data
    y_ref = markov_parameters(discretize_zoh(ref.continuous, DT_S), 2001)
    np.testing.assert_allclose(y_ref, truss_markov[:2001], rtol=0, atol=1e-8 * np.abs(truss_markov).max())
    # exact poles are the least-squares optimum already: the refinement leaves them (ERA's are exact to ~1e-12)
    _, fit_p = refit_realization(real, truss_markov, refine_poles=True)
    assert np.abs(np.log(fit_p.z / real.modes.z)).max() < 1e-10 * np.abs(np.log(real.modes.z)).max()


def test_least_squares_optimality_and_misfit_order():
    """Full fit: residual orthogonal to every design column. ALS <= projection <= ERA-free bound."""
    rng = np.random.default_rng(11)
    z, res = random_system(rng, 3, 3, 2, zeta_max=0.005)
    y = modal_markov(z, res, 3001)
    y = y + 0.05 * np.sqrt(np.mean(y**2, axis=0)) * rng.standard_normal(y.shape)
    proj = refit_residues(z, y, DT_S, method="projection")
    als = refit_residues(z, y, DT_S, method="als")
    x = design_matrix(z, 3000)
    theta = np.concatenate([[r.real, r.imag] for r in proj.residues_full.reshape(3, -1)])
    resid = y[1:].reshape(3000, -1) - x @ theta
    gram = x.T @ resid / (np.linalg.norm(x, axis=0)[:, None] * np.linalg.norm(resid, axis=0)[None, :])
    assert np.abs(gram).max() < 1e-10          # cosines of residual vs columns; float64 QR gives ~1e-14
    # ALS minimizes the weighted misfit over rank-one residues, starting from the projection
    assert als.weighted_misfit <= proj.weighted_misfit * (1 + 1e-12)
    assert als.n_sweeps >= 1
    # with known poles and the true noise model the weighted misfit is chi^2 / dof ~ 1 +- 0.01
    assert abs(als.weighted_misfit - 1) < 0.05


def test_unbiased_with_gauss_markov_covariance_at_true_poles():
    """Full fit at the true poles: mean over noise draws = truth, covariance sigma^2 (X^T X)^-1.

    Statistical tolerance: with M draws, the standardized mean errors of the P parameters of
    one channel sum to chi^2(P) in squares; asserted below its 0.999 quantile (a correct
    estimator fails one time in 1000). The per-parameter sample variances over the
    Gauss-Markov ones are chi^2(M-1)/(M-1): asserted inside the two-sided 0.999 interval
    for the mean over parameters, a Bonferroni-free check of the scale.
    """
    rng = np.random.default_rng(20_261_216)
    z, res = random_system(rng, 3, 2, 1, zeta_max=0.005)
    n_t, n_draws, sigma = 1501, 300, 1e-3
    y0 = modal_markov(z, res, n_t)
    est = np.array([refit_residues(z, y0 + sigma * rng.standard_normal(y0.shape), DT_S,
                                   method="projection").residues_full[:, 0, 0] for _ in range(n_draws)])
    x = design_matrix(z, n_t - 1)
    cov = sigma**2 * np.linalg.inv(x.T @ x)
    err = np.empty((n_draws, 2 * z.size))                    # design order: Re R_0, Im R_0, Re R_1, ...
    err[:, 0::2], err[:, 1::2] = est.real - res[:, 0, 0].real, est.imag - res[:, 0, 0].imag
    p = err.shape[1]
    mean = err.mean(axis=0)
    chi2 = mean @ np.linalg.solve(cov / n_draws, mean)
    assert chi2 < scipy.stats.chi2.ppf(0.999, p), chi2
    ratio = np.mean(err.var(axis=0, ddof=1) / np.diag(cov))
    lo, hi = scipy.stats.chi2.ppf([0.0005, 0.9995], p * (n_draws - 1)) / (p * (n_draws - 1))
    assert lo * 0.9 < ratio < hi * 1.1, ratio   # 10 %: the P parameters are correlated, not independent


def test_whole_record_refit_beats_era_on_noisy_data():
    """At 5 % noise, poles + residues fitted to the whole record have a smaller mode-1 error than ERA's.

    A lightly damped slow mode (2.5 Hz, zeta 0.1 %: 64 s time constant) and two faster ones; ERA sees
    1.2 s of the 3 s record. Over 12 draws the mean squared relative error of mode 1's residue
    must drop by at least 2x (measured: ~5-10x; the factor leaves room for draw-to-draw scatter).
    """
    rng = np.random.default_rng(5)
    z, res = random_system(rng, 3, 3, 2, zeta_max=0.003)
    z[0] = np.exp((-0.001 * 2.5 * 2 * np.pi + 1j * 2.5 * 2 * np.pi) * DT_S)
    lam = np.log(z) / DT_S
    y0 = modal_markov(z, res, 3001)
    rms = np.sqrt(np.mean(y0**2, axis=0))
    e_era, e_fit = [], []
    for _ in range(12):
        y = y0 + 0.05 * rms * rng.standard_normal(y0.shape)
        real = era_mod.era(y, DT_S, order=6, n_block_rows=200, n_block_cols=1000)
        i = int(np.argmin(np.abs(real.modes.z - z[0])))
        r_era = np.outer(real.modes.c_modal[:, i], real.modes.b_modal[i]) * (z[0] - 1) / lam[0]
        ref, fit = refit_realization(real, y, refine_poles=True)
        r_fit = np.outer(fit.c_modal[:, i], fit.b_modal[i]) * (fit.z[i] - 1) / fit.lambda_c[i]
        scale = np.linalg.norm(res[0])
        e_era.append((np.linalg.norm(r_era - res[0]) / scale) ** 2)
        e_fit.append((np.linalg.norm(r_fit - res[0]) / scale) ** 2)
        assert fit.n_pole_iterations >= 1
    assert np.mean(e_fit) < 0.5 * np.mean(e_era), (np.mean(e_fit), np.mean(e_era))


def test_bad_inputs():
    """Poles and methods outside the valid set are refused with the value in the message."""
    y = np.zeros((100, 1, 1))
    with pytest.raises(ValueError, match="method"):
        refit_residues(np.array([0.9 + 0.1j]), y, DT_S, method="svd")
    with pytest.raises(ValueError, match="poles"):
        refit_residues(np.array([1.1 + 0.1j]), y, DT_S)
    with pytest.raises(ValueError, match="poles"):
        refit_residues(np.array([0.9 - 0.1j]), y, DT_S)
    with pytest.raises(ValueError, match="poles"):
        refit_residues(np.array([-0.5 + 0j]), y, DT_S)
    with pytest.raises(ValueError, match="n_samples"):
        refit_residues(np.array([0.9 + 0.1j]), y, DT_S, n_samples=100)


@pytest.mark.mujoco  # harness.stages.identify imports the MuJoCo plant module; no simulation runs
def test_identify_stage_refit_path_on_noise_free_truss(truss, truss_markov):
    """``identification.residue_refit``: the identify stage's selection + refit + CBSI gives the ERA modes on exact data."""
    from harness.stages.identify import select_and_normalize  # lazy: pulls in MuJoCo

    reals = era_mod.era_orders(truss_markov, DT_S, orders=[70, 72], n_block_rows=200, n_block_cols=2000)
    coll = np.array(truss.collocated_rows)
    sel0, m0 = select_and_normalize(reals[1], reals, coll, rigid_body_expected=False)
    sel1, m1 = select_and_normalize(reals[1], reals, coll, rigid_body_expected=False, refit_markov=truss_markov)
    np.testing.assert_array_equal(sel0.kept_index, sel1.kept_index)
    assert m1.n_modes == m0.n_modes == 36
    np.testing.assert_allclose(m1.omega_rad_s, m0.omega_rad_s, rtol=1e-10)
    np.testing.assert_allclose(m1.phi_inputs, m0.phi_inputs, rtol=0, atol=1e-6 * np.abs(m0.phi_inputs).max())
