"""Statistical error of time-averaged covariance estimates from a simulated stationary loop.

For a stationary Gaussian discrete-time process x_{k+1} = Phi x_k + Gamma e_k,
s_k = H x_k + J e_k, e_k white with covariance E, the sample estimate
S_N = (1/N) sum_k |s_k|^2 of tr E[s s^T] has, for N much longer than the
correlation time (Isserlis' theorem: Cov(s_0i^2, s_lj^2) = 2 R_l[i, j]^2),

    N Var(S_N) -> 2 ||R_0||_F^2 + 4 sum_{l >= 1} ||R_l||_F^2,
    R_0 = H X H^T + J E J^T,   R_l = H Phi^(l-1) (Phi X H^T + Gamma E J^T)  (l >= 1),

with X the stationary state covariance. The sum is a discrete Lyapunov
solution: sum_{l >= 1} ||R_l||_F^2 = tr(H P H^T), P = Phi P Phi^T + G G^T,
G = Phi X H^T + Gamma E J^T. This predicts the standard error of a simulated
sigma_y or sigma_u before the simulation runs, so the run length can be
chosen for a target error, and the batch-means error of the simulation can be
checked against it.

Paired estimates. When a second, *linear* simulation (the "twin") is driven by the
same noise as the simulated plant, the per-batch difference of the two time
averages has a far smaller variance than either (the noise-driven fluctuation is
common to both and cancels). With a known analytic value m_b for the linear loop,

    estimate = m_b + (mean_a - mean_b),   SE(estimate) = SE(mean_a - mean_b),

an unbiased estimate of the plant's value whose error is only the part the two
simulations do not share (control variates with coefficient 1).
``paired_batch_means`` gives the three batch-means estimates.

References
----------
A. M. Law, *Simulation Modeling and Analysis*, 5th ed., McGraw-Hill 2015: batch
means (Sec. 9.5.3) and common random numbers / paired differences (Sec. 11.2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

#: Relative size of a negative eigenvalue that ``stationary_draw`` treats as rounding (of the
#: largest one); a Lyapunov solution in modal coordinates is accurate to ~1e-11 (``moms.lqg``).
INDEFINITE_TOLERANCE = 1e-8

@dataclass(frozen=True, eq=False)
class TraceEstimatorVariance:
    """Asymptotic variance of the time average of |s_k|^2.

    Attributes
    ----------
    mean : tr R_0, the estimated quantity.
    variance_per_sample : lim N Var(S_N) (units of mean squared).
    correlation_samples : variance_per_sample / (2 ||R_0||_F^2): the number of
        samples per effectively independent one (1 for white s_k).
    """

    mean: float
    variance_per_sample: float
    correlation_samples: float

    def standard_error(self, n_samples: int) -> float:
        """Standard error of S_N for N consecutive samples (asymptotic in N).

        Parameters
        ----------
        n_samples : int
            N, number of consecutive samples averaged, >= 1.

        Returns
        -------
        float
            sqrt(variance_per_sample / N), units of ``mean``.
        """
        return float(np.sqrt(self.variance_per_sample / n_samples))

    def samples_for(self, rel_se: float) -> int:
        """Samples needed for a relative standard error of the mean.

        Parameters
        ----------
        rel_se : float
            Target standard error relative to ``mean``, > 0.

        Returns
        -------
        int
            Smallest N with standard_error(N) <= rel_se * mean.
        """
        if not rel_se > 0:
            raise ValueError(f"rel_se = {rel_se!r}: must be > 0")
        return int(np.ceil(self.variance_per_sample / (rel_se * self.mean) ** 2))


def trace_estimator_variance(phi: np.ndarray, gamma: np.ndarray, h: np.ndarray, j: np.ndarray,
                             e: np.ndarray) -> TraceEstimatorVariance:
    """Variance of the time-averaged trace estimate of a stationary linear Gaussian process.

    Parameters
    ----------
    phi : (n, n) array
        Schur-stable transition matrix Phi.
    gamma : (n, n_e) array
        Noise input matrix Gamma.
    h : (n_s, n) array
        Output matrix H of s_k = H x_k + J e_k.
    j : (n_s, n_e) array
        Noise feedthrough J of s_k.
    e : (n_e, n_e) array
        Covariance E of the white noise e_k, per sample.

    Returns
    -------
    TraceEstimatorVariance
        Mean tr R_0 (units of |s_k|^2) and the asymptotic variance of S_N (units of |s_k|^4).
    """
    if not np.max(np.abs(np.linalg.eigvals(phi))) < 1:
        raise ValueError("phi is not Schur stable: the process has no stationary covariance")
    q = gamma @ e @ gamma.T
    x = scipy.linalg.solve_discrete_lyapunov(phi, 0.5 * (q + q.T))
    r0 = h @ x @ h.T + j @ e @ j.T
    g = phi @ x @ h.T + gamma @ e @ j.T
    p = scipy.linalg.solve_discrete_lyapunov(phi, g @ g.T)
    tail = float(np.trace(h @ p @ h.T))
    r0_sq = float(np.sum(r0**2))
    var = 2.0 * r0_sq + 4.0 * tail
    return TraceEstimatorVariance(mean=float(np.trace(r0)), variance_per_sample=var,
                                  correlation_samples=var / (2.0 * r0_sq))


@dataclass(frozen=True, eq=False)
class PairedBatchMeans:
    """Batch-means estimates of two paired series' means and of their difference.

    Every attribute is an (n_q,) array, one entry per estimated quantity, in the
    units of the batch means.

    Attributes
    ----------
    mean_a, std_error_a : mean of series a over the batches and its standard error.
    mean_b, std_error_b : the same for series b.
    difference, difference_std_error : mean of the per-batch differences a - b and
        its standard error (the batch means of a and b are paired batch by batch).
    lag1_corr_a, lag1_corr_difference : lag-1 correlation of the batch means of a and
        of the differences (near 0: batches long against the correlation time; NaN
        with fewer than 3 batches).
    """

    mean_a: np.ndarray
    std_error_a: np.ndarray
    mean_b: np.ndarray
    std_error_b: np.ndarray
    difference: np.ndarray
    difference_std_error: np.ndarray
    lag1_corr_a: np.ndarray
    lag1_corr_difference: np.ndarray


def paired_batch_means(batches_a: np.ndarray, batches_b: np.ndarray) -> PairedBatchMeans:
    """Means, standard errors and paired differences from equal-length batch means.

    With n_b batch means a_i of series a and b_i of series b (the same ticks), the
    estimates are the averages over i and the standard errors std(ddof=1) / sqrt(n_b)
    of a_i, b_i and d_i = a_i - b_i (Law 2015, Secs. 9.5.3 and 11.2). They are
    valid when the batches are long compared with the correlation time of the
    series (then the batch means are nearly independent: check the lag-1 correlations).

    Parameters
    ----------
    batches_a : (n_b, n_q) array
        Batch means of series a, n_b >= 2, one column per quantity.
    batches_b : (n_b, n_q) array
        Batch means of series b over the same batches.

    Returns
    -------
    PairedBatchMeans
        (n_q,) arrays in the units of the batch means.
    """
    a = np.atleast_2d(np.asarray(batches_a, dtype=float))
    b = np.atleast_2d(np.asarray(batches_b, dtype=float))
    if a.shape != b.shape or a.ndim != 2 or a.shape[0] < 2:
        raise ValueError(f"batches_a {a.shape} and batches_b {b.shape}: need equal (n_b, n_q) shapes, n_b >= 2")
    n_b = a.shape[0]
    d = a - b

    def se(x):
        return x.std(axis=0, ddof=1) / np.sqrt(n_b)

    def lag1(x):
        if n_b < 3:
            return np.full(x.shape[1], np.nan)
        c = x - x.mean(axis=0)
        den = np.sum(c * c, axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(den > 0, np.sum(c[1:] * c[:-1], axis=0) / den, np.nan)

    return PairedBatchMeans(mean_a=a.mean(axis=0), std_error_a=se(a), mean_b=b.mean(axis=0), std_error_b=se(b),
                            difference=d.mean(axis=0), difference_std_error=se(d), lag1_corr_a=lag1(a),
                            lag1_corr_difference=lag1(d))


def stationary_draw(cov: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One draw of N(0, cov) for a symmetric positive semidefinite covariance.

    The square root is from the eigendecomposition, with eigenvalues below zero
    (rounding of a Lyapunov solution, relative ~1e-12) set to zero, so a singular
    or slightly indefinite ``cov`` is accepted; a clearly indefinite one is refused.

    Parameters
    ----------
    cov : (n, n) array
        Covariance, e.g. the stationary state covariance X of a stable loop.
    rng : numpy.random.Generator
        Source of the n standard normal numbers.

    Returns
    -------
    (n,) array
        The draw, in the units of sqrt(cov).
    """
    cov = np.asarray(cov, dtype=float)
    if cov.ndim != 2 or cov.shape[0] != cov.shape[1] or not np.all(np.isfinite(cov)):
        raise ValueError(f"cov has shape {cov.shape}: must be a finite square matrix")
    lam, vec = np.linalg.eigh(0.5 * (cov + cov.T))
    top = max(float(lam[-1]), 0.0)
    if lam[0] < -INDEFINITE_TOLERANCE * top:
        raise ValueError(f"cov has eigenvalue {lam[0]:.3g} < -{INDEFINITE_TOLERANCE:g} x {top:.3g}: not a covariance")
    return vec @ (np.sqrt(np.clip(lam, 0.0, None)) * rng.standard_normal(lam.size))
