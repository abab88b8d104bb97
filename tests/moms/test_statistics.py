"""Tests of ``moms.statistics``: the predicted variance of a time-averaged s_k^T S s_k.

Oracles (no Lyapunov solver shared with the code under test unless stated):
* closed forms: white s (Var(s^2) = 2 sigma^4 per component pair, Isserlis) and
  the scalar AR(1) process, whose lag sum is a geometric series;
* a brute-force sum over lags of the autocovariance R_l = E[s_{k+l} s_k^T],
  built by matrix powers;
* the empirical variance of S_N over many independent seeded simulations of a
  3-state discrete system, against the exact finite-N variance (lag sum with
  the Bartlett weights 1 - l/N), within 3 standard errors of a sample variance;
  the closed-form finite-N variance (``variance_of_mean``) against that lag sum
  (rounding), for S = I and indefinite S; the expected batch-means SE^2 of
  correlated batches against the mean over seeded replicas;
* similarity invariance (the statistics of s do not depend on the state basis);
* paired batch means: the explicit formulas; a constant offset between the two series
  is recovered exactly with zero standard error; over many seeded replicas of
  correlated Gaussian batch means, the mean squared standard error of the difference
  equals the exact variance of the paired mean (chi-square tolerance);
* the stationary draw: sample covariance of many draws against the covariance
  (Wishart standard errors), draws confined to the range of a singular covariance.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.stats

from moms.statistics import EIGENVALUE_ROUNDING_ULPS, paired_batch_means, stationary_draw, trace_estimator_variance

pytestmark = pytest.mark.numerics

#: Lags in the brute-force sums: the slowest pole used here has |lambda| = 0.9,
#: so the truncated tail is below 0.9^(2 * 2000) ~ 1e-183 of the first term.
N_LAGS = 2000


def random_system(seed: int, *, n: int = 3, n_e: int = 2, n_s: int = 2):
    """(phi, gamma, h, j, e): a stable oscillatory pole pair (|lambda| = 0.9) plus real poles
    in [-0.7, 0.9), in a random basis; random input/output maps; an SPD noise covariance."""
    rng = np.random.default_rng(seed)
    r, th = 0.9, 0.6
    blocks = [r * np.array([[np.cos(th), np.sin(th)], [-np.sin(th), np.cos(th)]])]
    blocks += [np.array([[x]]) for x in np.linspace(-0.7, 0.85, n - 2)]
    t = rng.standard_normal((n, n)) + 2 * np.eye(n)
    phi = np.linalg.solve(t, scipy.linalg.block_diag(*blocks) @ t)
    a = rng.standard_normal((n_e, n_e))
    return (phi, rng.standard_normal((n, n_e)), rng.standard_normal((n_s, n)), rng.standard_normal((n_s, n_e)),
            a @ a.T + 0.5 * np.eye(n_e))


def lag_covariances(phi, gamma, h, j, e, n_lags: int) -> np.ndarray:
    """R_0 .. R_{n_lags-1}, R_l = E[s_{k+l} s_k^T], from X = sum_m phi^m Q phi^mT by matrix powers."""
    q = gamma @ e @ gamma.T
    x, term = np.zeros_like(phi), q.copy()
    for _ in range(10 * N_LAGS):  # X by its series, until the terms underflow (|lambda| <= 0.9)
        x += term
        term = phi @ term @ phi.T
        if np.max(np.abs(term)) < 1e-300:
            break
    out = [h @ x @ h.T + j @ e @ j.T]
    g = phi @ x @ h.T + gamma @ e @ j.T
    p = g
    for _ in range(1, n_lags):
        out.append(h @ p)
        p = phi @ p
    return np.array(out)


def brute_force(phi, gamma, h, j, e, n_samples: int | None = None, weight=None) -> tuple[float, float]:
    """(tr S R_0, N Var(S_N)) of q = s^T S s by the lag sum, c_l = 2 tr(S R_l S R_l^T) (Isserlis);
    asymptotic if ``n_samples`` is None, else exact finite N."""
    r = lag_covariances(phi, gamma, h, j, e, N_LAGS if n_samples is None else min(n_samples, N_LAGS))
    s = np.eye(h.shape[0]) if weight is None else weight
    sq = np.einsum("ij,ljk,km,lim->l", s, r, s, r)  # tr(S R_l S R_l^T); ||R_l||_F^2 for S = I
    r = np.einsum("ij,ljk->lik", s, r)
    lags = np.arange(len(sq))
    weight = np.ones_like(sq) if n_samples is None else 1.0 - lags / n_samples  # Bartlett: pairs at lag l
    return float(np.trace(r[0])), float(2 * sq[0] + 4 * np.sum(weight[1:] * sq[1:]))


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_lyapunov_route_equals_lag_sum(seed):
    """The code's two discrete Lyapunov solves equal the explicit sum over lags.

    Tolerance 1e-10 relative: both are exact up to rounding (the lag sum is
    truncated at 1e-183 of its first term; the Lyapunov solves of 3x3 systems
    with |lambda| <= 0.9 are accurate to ~1e-13).
    """
    sysm = random_system(seed)
    mean, var = brute_force(*sysm)
    got = trace_estimator_variance(*sysm)
    np.testing.assert_allclose(got.mean, mean, rtol=1e-10)
    np.testing.assert_allclose(got.variance_per_sample, var, rtol=1e-10)
    r0 = lag_covariances(*sysm, 1)[0]
    np.testing.assert_allclose(got.correlation_samples, var / (2 * np.sum(r0**2)), rtol=1e-10)


@pytest.mark.parametrize("seed", [5, 6])
def test_similarity_invariance(seed):
    """x -> T x changes nothing observable: phi' = T^-1 phi T, gamma' = T^-1 gamma, h' = h T.

    Tolerance 1e-9 relative: rounding amplified by cond(T) ~ 1e2.
    """
    phi, gamma, h, j, e = random_system(seed)
    t = np.random.default_rng(seed + 100).standard_normal(phi.shape) + 3 * np.eye(phi.shape[0])
    a = trace_estimator_variance(phi, gamma, h, j, e)
    b = trace_estimator_variance(np.linalg.solve(t, phi @ t), np.linalg.solve(t, gamma), h @ t, j, e)
    for f in ("mean", "variance_per_sample", "correlation_samples"):
        np.testing.assert_allclose(getattr(b, f), getattr(a, f), rtol=1e-9)


def test_white_noise_has_one_sample_per_sample():
    """s_k = J e_k (h = 0): no lag correlation, so N Var = 2 ||J E J^T||_F^2 and correlation_samples = 1.

    For scalar s ~ N(0, sigma^2), Var(s^2) = 2 sigma^4 (Isserlis). Exact: the tail
    term is tr(0 P 0^T) = 0, so equality holds to rounding (rtol 1e-14).
    """
    phi, gamma, _, j, e = random_system(7)
    got = trace_estimator_variance(phi, gamma, np.zeros((2, 3)), j, e)
    r0 = j @ e @ j.T
    np.testing.assert_allclose(got.mean, np.trace(r0), rtol=1e-14)
    np.testing.assert_allclose(got.variance_per_sample, 2 * np.sum(r0**2), rtol=1e-14)
    assert got.correlation_samples == pytest.approx(1.0, rel=1e-14)
    sigma2 = 0.37
    scalar = trace_estimator_variance(np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)), np.ones((1, 1)),
                                      np.array([[sigma2]]))
    np.testing.assert_allclose(scalar.variance_per_sample, 2 * sigma2**2, rtol=1e-14)


@pytest.mark.parametrize("a", [-0.8, 0.3, 0.9, 0.99])
def test_ar1_closed_form(a):
    """x_{k+1} = a x_k + e_k, s = x, E = sigma^2: R_l = a^|l| X, X = sigma^2 / (1 - a^2), so

    N Var(S_N) -> 2 X^2 (1 + a^2) / (1 - a^2) and correlation_samples = (1 + a^2) / (1 - a^2).
    Closed form; tolerance 1e-11 relative (1/(1 - a^2) = 50 amplifies rounding at a = 0.99).
    """
    sigma2 = 2.5
    x = sigma2 / (1 - a**2)
    got = trace_estimator_variance(np.array([[a]]), np.ones((1, 1)), np.ones((1, 1)), np.zeros((1, 1)),
                                   np.array([[sigma2]]))
    np.testing.assert_allclose(got.mean, x, rtol=1e-11)
    np.testing.assert_allclose(got.variance_per_sample, 2 * x**2 * (1 + a**2) / (1 - a**2), rtol=1e-11)
    np.testing.assert_allclose(got.correlation_samples, (1 + a**2) / (1 - a**2), rtol=1e-11)


def test_monte_carlo_variance_of_time_average():
    """Empirical Var(S_N) over M independent stationary runs equals the prediction.

    Setup: the 3-state system of ``random_system(11)`` (correlation time ~10
    samples), M = 20000 runs of N = 1000 samples, each started in the stationary
    distribution x_0 ~ N(0, X) so no transient enters. The oracle is the exact
    finite-N variance (lag sum with Bartlett weights, ``brute_force``), which is
    below the asymptotic N Var by O(tau / N) ~ 1 %; the asymptotic prediction of
    the code must be within that correction of it.

    Tolerances: the sample variance of M values has relative standard error
    sqrt((2 + kappa) / (M - 1)), kappa the excess kurtosis of S_N. S_N is close
    to a chi-square with k = N / correlation_samples degrees of freedom (exact
    for white s), whose excess kurtosis is 12 / k; here k ~ 260, so the relative
    SE is ~1.0 %; we allow 3 of them. The mean of S_N has standard error
    sqrt(Var(S_N) / M); 3 of them.
    """
    phi, gamma, h, j, e = random_system(11)
    n_runs, n_samples = 20_000, 1000
    pred = trace_estimator_variance(phi, gamma, h, j, e)
    mean, var_finite = brute_force(phi, gamma, h, j, e, n_samples=n_samples)
    _, var_inf = brute_force(phi, gamma, h, j, e)
    rng = np.random.default_rng(20260101)
    x_cov = scipy.linalg.solve_discrete_lyapunov(phi, gamma @ e @ gamma.T)
    lx, le = np.linalg.cholesky(x_cov), np.linalg.cholesky(e)
    x = rng.standard_normal((n_runs, 3)) @ lx.T
    acc = np.zeros(n_runs)
    for _ in range(n_samples):
        ek = rng.standard_normal((n_runs, 2)) @ le.T
        s = x @ h.T + ek @ j.T
        acc += np.sum(s**2, axis=1)
        x = x @ phi.T + ek @ gamma.T
    s_n = acc / n_samples
    emp_var = np.var(s_n, ddof=1) * n_samples
    rel_se = np.sqrt((2 + 12 * pred.correlation_samples / n_samples) / (n_runs - 1))
    assert abs(emp_var / var_finite - 1) <= 3 * rel_se, (emp_var, var_finite)
    assert abs(s_n.mean() - mean) <= 3 * np.sqrt(var_finite / n_samples / n_runs)
    # finite-N correction: 0 < 1 - var_finite / var_inf < 5 tau_int / N (tau_int = correlation samples)
    assert 0 < 1 - var_finite / var_inf < 5 * pred.correlation_samples / n_samples
    np.testing.assert_allclose(pred.variance_per_sample, var_inf, rtol=1e-10)
    np.testing.assert_allclose(pred.variance_of_mean(n_samples), var_finite / n_samples, rtol=1e-10)


def random_symmetric(seed: int, n: int) -> np.ndarray:
    a = np.random.default_rng(seed).standard_normal((n, n))
    return a + a.T


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("n_samples", [1, 2, 7, 150, 1500])
def test_exact_finite_variance_equals_bartlett_lag_sum(seed, n_samples):
    """variance_of_mean(N) (closed form: Phi^(N-1) and two Stein equations) = the lag sum with the
    Bartlett weights 1 - l/N by matrix powers, to 1e-10, for S = I and an indefinite symmetric S."""
    sysm = random_system(seed, n=4, n_s=3)
    for weight in (None, random_symmetric(seed, 3)):
        pred = trace_estimator_variance(*sysm, weight=weight)
        mean, nvar = brute_force(*sysm, n_samples=n_samples, weight=weight)
        np.testing.assert_allclose(pred.mean, mean, rtol=1e-10)
        np.testing.assert_allclose(pred.variance_of_mean(n_samples), nvar / n_samples, rtol=1e-10)
        np.testing.assert_allclose(pred.variance_per_sample, brute_force(*sysm, weight=weight)[1], rtol=1e-10)
    assert pred.finite_standard_error(1500) < pred.standard_error(1500)  # positive correlations: below asymptotic


def test_batch_means_expectation_monte_carlo():
    """E[SE_BM^2] = (V(B) - V(nB)) / (n - 1): 4000 stationary runs of random_system(11) (correlation ~10
    samples) in n = 20 batches of B = 8: the mean raw batch-means SE^2 equals the formula within 3 of its
    standard error (the spread of the 4000 values over sqrt(4000)), and it is clearly below the true
    variance of the mean (batches of ~1 correlation time), which the replicas' spread of S_N matches
    (chi-square 99.9 %)."""
    phi, gamma, h, j, e = random_system(11)
    n_runs, n_b, b = 4000, 20, 8
    pred = trace_estimator_variance(phi, gamma, h, j, e)
    rng = np.random.default_rng(20260102)
    x_cov = scipy.linalg.solve_discrete_lyapunov(phi, gamma @ e @ gamma.T)
    x = rng.standard_normal((n_runs, 3)) @ np.linalg.cholesky(x_cov).T
    le = np.linalg.cholesky(e)
    q = np.empty((n_b * b, n_runs))
    for k in range(n_b * b):
        ek = rng.standard_normal((n_runs, 2)) @ le.T
        q[k] = np.sum((x @ h.T + ek @ j.T) ** 2, axis=1)
        x = x @ phi.T + ek @ gamma.T
    batches = q.reshape(n_b, b, n_runs).mean(axis=1)  # (n_b, runs)
    se2 = batches.var(axis=0, ddof=1) / n_b
    want = pred.batch_means_variance(n_b, b)
    assert abs(se2.mean() - want) <= 3 * se2.std(ddof=1) / np.sqrt(n_runs), (se2.mean(), want)
    v = pred.variance_of_mean(n_b * b)
    assert want < 0.8 * v
    lo, hi = scipy.stats.chi2.ppf([5e-4, 1 - 5e-4], n_runs - 1) / (n_runs - 1)
    # S_N is near-Gaussian here (~80 effective samples): the chi-square interval of a sample variance
    assert lo <= batches.mean(axis=0).var(ddof=1) / v <= hi
    with pytest.raises(ValueError, match="n_batches"):
        pred.batch_means_variance(1, 8)


def test_samples_for_is_consistent_with_standard_error():
    """n = samples_for(r) is the smallest n with standard_error(n) <= r * mean (exact inversion)."""
    pred = trace_estimator_variance(*random_system(12))
    for rel in (0.5, 0.1, 0.025, 0.003):
        n = pred.samples_for(rel)
        assert pred.standard_error(n) <= rel * pred.mean * (1 + 1e-12)
        assert n == 1 or pred.standard_error(n - 1) > rel * pred.mean
    assert pred.standard_error(400) == pytest.approx(pred.standard_error(100) / 2, rel=1e-15)  # 1/sqrt(N)


def test_invalid_inputs():
    phi, gamma, h, j, e = random_system(13)
    with pytest.raises(ValueError, match="rel_se"):
        trace_estimator_variance(phi, gamma, h, j, e).samples_for(0.0)
    with pytest.raises(ValueError, match="Schur stable"):
        trace_estimator_variance(np.array([[1.0]]), np.ones((1, 1)), np.ones((1, 1)), np.zeros((1, 1)), np.eye(1))
    with pytest.raises(ValueError, match="symmetric"):
        trace_estimator_variance(phi, gamma, h, j, e, weight=np.array([[1.0, 1.0], [0.0, 1.0]]))
    with pytest.raises(ValueError, match="n_samples"):
        trace_estimator_variance(phi, gamma, h, j, e).variance_of_mean(0)


def test_paired_batch_means_explicit_and_offset():
    """Means and SEs are the textbook batch-means formulas (rtol 1e-14); b = a - c gives difference c
    with standard error 0 to rounding; lag-1 correlations of an alternating sequence are negative."""
    rng = np.random.default_rng(21)
    a = rng.standard_normal((12, 3)) + np.array([1.0, 2.0, 3.0])
    offset = np.array([0.25, -1.5, 4.0])
    got = paired_batch_means(a, a - offset)
    np.testing.assert_allclose(got.mean_a, a.sum(axis=0) / 12, rtol=1e-14)
    np.testing.assert_allclose(got.std_error_a, np.sqrt(((a - a.mean(axis=0)) ** 2).sum(axis=0) / 11 / 12), rtol=1e-14)
    np.testing.assert_allclose(got.mean_b, (a - offset).mean(axis=0), rtol=1e-14)
    np.testing.assert_allclose(got.difference, offset, rtol=1e-14)
    np.testing.assert_allclose(got.difference_std_error, 0, atol=1e-14)
    alternating = np.array([[1.0], [-1.0]] * 6)
    assert paired_batch_means(alternating, 0 * alternating).lag1_corr_a[0] < -0.8
    assert np.isnan(paired_batch_means(a[:2], a[:2]).lag1_corr_a).all()
    with pytest.raises(ValueError, match="n_b >= 2"):
        paired_batch_means(a[:1], a[:1])
    with pytest.raises(ValueError, match="equal"):
        paired_batch_means(a, a[:, :2])


def test_paired_difference_se_is_unbiased():
    """Batch means a_i = x_i, b_i = 0.99 x_i + 0.1 z_i (x, z iid N(0, 1), 10 batches), 4000 replicas:
    the mean of SE(difference)^2 equals Var(a_i - b_i) / 10 = (0.01^2 + 0.1^2) / 10 exactly in
    expectation; M (n_b - 1) SE^2 / sigma^2 is chi-square with M (n_b - 1) degrees of freedom, and we
    accept its two-sided 99.9 % interval. The paired SE is ~10x below SE(a): the common part cancels."""
    rng = np.random.default_rng(22)
    m, n_b = 4000, 10
    x, z = rng.standard_normal((2, m, n_b, 1))
    se2 = np.array([paired_batch_means(x[i], 0.99 * x[i] + 0.1 * z[i]).difference_std_error[0] ** 2
                    for i in range(m)])
    var = (0.01**2 + 0.1**2) / n_b
    dof = m * (n_b - 1)
    lo, hi = scipy.stats.chi2.ppf([5e-4, 1 - 5e-4], dof) / dof
    assert lo <= se2.mean() / var <= hi
    se_a = paired_batch_means(x[0], x[0]).std_error_a[0]
    assert np.sqrt(se2[0]) < 0.3 * se_a


def test_stationary_draw_has_the_covariance():
    """50000 draws of a rank-3 4x4 covariance: each sample covariance entry within 4 of its standard
    error sqrt((C_ii C_jj + C_ij^2) / N) (Gaussian fourth moments); every draw orthogonal to the null
    vector (1e-12 of its norm); an indefinite matrix is refused.

    Orthogonality holds on every BLAS kernel because the null eigenvalue, which rounding makes
    +-1e-16 of the largest (its sign set by the kernel), is drawn as zero: the test checks that it
    is at least 10x below ``stationary_draw``'s rounding floor (8 n eps = 7e-15 of the largest), so
    the case is clearly on one side. What is left is the eigenvectors' rounding, ~n eps = 1e-15 of a
    draw's norm, 1000x below the bound (before the floor: 5e-9, decided by the kernel)."""
    rng = np.random.default_rng(23)
    f = rng.standard_normal((4, 3))
    cov = f @ f.T
    null = np.linalg.svd(f.T)[2][-1]
    lam = np.linalg.eigvalsh(cov)
    assert abs(lam[0]) <= 0.1 * EIGENVALUE_ROUNDING_ULPS * 4 * np.finfo(float).eps * lam[-1]
    n = 50_000
    draws = np.array([stationary_draw(cov, rng) for _ in range(n)])
    emp = draws.T @ draws / n
    se = np.sqrt((np.outer(np.diag(cov), np.diag(cov)) + cov**2) / n)
    assert np.all(np.abs(emp - cov) <= 4 * se)
    assert np.max(np.abs(draws @ null)) <= 1e-12 * np.max(np.linalg.norm(draws, axis=1))
    with pytest.raises(ValueError, match="not a covariance"):
        stationary_draw(np.diag([1.0, -0.1]), rng)
    with pytest.raises(ValueError, match="square"):
        stationary_draw(np.ones((2, 3)), rng)
