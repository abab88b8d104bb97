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
#: Eigenvalues of a covariance within this many ulps of the largest, per dimension, are rounding
#: and drawn as zero (``stationary_draw``): LAPACK's symmetric eigensolvers have a backward error
#: of O(n eps ||cov||) (Anderson et al., *LAPACK Users' Guide*, 3rd ed., Sec. 4.7), so such an
#: eigenvalue's sign and size are set by the BLAS kernel's summation order, not by ``cov``.
EIGENVALUE_ROUNDING_ULPS = 8.0

@dataclass(frozen=True, eq=False)
class TraceEstimatorVariance:
    """Variance of the time average of q_k = s_k^T S s_k (|s_k|^2 for S = I), asymptotic and exact.

    Attributes
    ----------
    mean : tr R_0, the estimated quantity.
    variance_per_sample : lim N Var(S_N) (units of mean squared).
    correlation_samples : variance_per_sample / lag0: the number of
        samples per effectively independent one (1 for white s_k).
    lag0 : c_0 = Var(q_k) = 2 tr(S R_0 S R_0) (2 ||R_0||_F^2 for S = I; units of mean squared).
    phi : (n, n) transition matrix; weight : (n, n) W = H^T S H; tail : (n, n) P = sum_{j>=0}
        Phi^j G S G^T Phi^jT; tail_weighted : (n, n) sum_{j>=0} j Phi^j G S G^T Phi^jT.
        With them the lag covariances c_m = Cov(q_0, q_m) = 2 tr(W Phi^(m-1) G S G^T
        Phi^(m-1)T) (m >= 1) are summed in closed form (``variance_of_mean``).
    """

    mean: float
    variance_per_sample: float
    correlation_samples: float
    lag0: float
    phi: np.ndarray
    weight: np.ndarray
    tail: np.ndarray
    tail_weighted: np.ndarray

    def standard_error(self, n_samples: int) -> float:
        """Standard error of S_N for N consecutive samples, asymptotic in N.

        Parameters
        ----------
        n_samples : int
            N, number of consecutive samples averaged, >= 1.

        Returns
        -------
        float
            sqrt(variance_per_sample / N), units of ``mean``; above the exact
            ``finite_standard_error`` by a relative O(correlation_samples / N).
        """
        return float(np.sqrt(self.variance_per_sample / n_samples))

    def variance_of_mean(self, n_samples: int) -> float:
        """Exact Var(S_N) of the average of N consecutive samples of a stationary process.

        Var(S_N) = (1/N) [c_0 + 2 sum_{m=1}^{N-1} (1 - m/N) c_m] (the pairs of samples at
        lag m, Bartlett weights), with F1 = sum_{m=1}^{N-1} c_m and F2 = sum_{m=1}^{N-1} m c_m
        in closed form: with L = N - 1, Phi^L = A and P, P_1 = ``tail``, ``tail_weighted``,

            F1 = 2 tr(W (P - A P A^T)),
            F2 = F1 + 2 tr(W (P_1 - A (P_1 + L P) A^T)),

        (the sums over j >= L of Phi^j Q Phi^jT and j Phi^j Q Phi^jT, shifted by L), W = ``weight``.

        Parameters
        ----------
        n_samples : int
            N >= 1.

        Returns
        -------
        float
            Var(S_N), units of ``mean`` squared.
        """
        n = int(n_samples)
        if n < 1:
            raise ValueError(f"n_samples = {n_samples!r}: must be >= 1")
        a = np.linalg.matrix_power(self.phi, n - 1)
        p, p1, w = self.tail, self.tail_weighted, self.weight
        f1 = 2.0 * float(np.sum(w * (p - a @ p @ a.T)))  # tr(W X) = sum(W * X) for symmetric W
        f2 = f1 + 2.0 * float(np.sum(w * (p1 - a @ (p1 + (n - 1) * p) @ a.T)))
        return (self.lag0 + 2.0 * f1 - 2.0 * f2 / n) / n

    def finite_standard_error(self, n_samples: int) -> float:
        """Exact standard error of S_N for N consecutive stationary samples.

        Parameters
        ----------
        n_samples : int
            N >= 1.

        Returns
        -------
        float
            sqrt(``variance_of_mean(N)``), units of ``mean``.
        """
        return float(np.sqrt(self.variance_of_mean(n_samples)))

    def batch_means_variance(self, n_batches: int, batch_samples: int) -> float:
        """Expected squared batch-means standard error of S_N, N = n_batches x batch_samples.

        With n batch means a_i over B consecutive samples each, E[s^2] of the a_i is
        (n / (n - 1)) (Var(a_i) - Var(mean a)), so the batch-means estimate s^2 / n of
        Var(S_N) has the expectation (V(B) - V(n B)) / (n - 1), V = ``variance_of_mean``:
        below the truth V(n B) when neighbouring batches are correlated (batches not
        long against the correlation time). Its ratio to V(n B) is the batch-means
        bias of a series with this correlation.

        Parameters
        ----------
        n_batches : int
            n >= 2.
        batch_samples : int
            B >= 1.

        Returns
        -------
        float
            E[SE_BM^2], units of ``mean`` squared.
        """
        if n_batches < 2 or batch_samples < 1:
            raise ValueError(f"n_batches = {n_batches!r}, batch_samples = {batch_samples!r}: need >= 2 and >= 1")
        return (self.variance_of_mean(batch_samples) - self.variance_of_mean(n_batches * batch_samples)) / (
            n_batches - 1)

    def samples_for(self, rel_se: float) -> int:
        """Samples needed for a relative standard error of the mean.

        Parameters
        ----------
        rel_se : float
            Target standard error relative to ``mean``, > 0.

        Returns
        -------
        int
            Smallest N with standard_error(N) <= rel_se * mean (asymptotic, so the
            exact error at that N is at most this).
        """
        if not rel_se > 0:
            raise ValueError(f"rel_se = {rel_se!r}: must be > 0")
        return int(np.ceil(self.variance_per_sample / (rel_se * self.mean) ** 2))


def trace_estimator_variance(phi: np.ndarray, gamma: np.ndarray, h: np.ndarray, j: np.ndarray,
                             e: np.ndarray, *, weight: np.ndarray | None = None) -> TraceEstimatorVariance:
    """Variance of the time average of q_k = s_k^T S s_k for a stationary linear Gaussian process.

    With R_m = E[s_{k+m} s_k^T] (R_0 = H X H^T + J E J^T, R_m = H Phi^(m-1) G for m >= 1,
    G = Phi X H^T + Gamma E J^T), Isserlis' theorem gives for a symmetric S

        c_m = Cov(q_0, q_m) = 2 tr(S R_m S R_m^T),
        sum_{m >= 1} c_m = 2 tr(H^T S H P),   P = Phi P Phi^T + G S G^T,

    so lim N Var(S_N) = c_0 + 2 sum_{m >= 1} c_m = 2 tr(S R_0 S R_0) + 4 tr(H^T S H P).
    S = I is the trace estimate |s_k|^2 (sigma_y, sigma_u); S = e_i e_i^T one channel's
    variance; an indefinite S = diag(I, -I) over two stacked outputs the difference of two
    paired estimates (a linear stand-in for MuJoCo - twin). The exact variance for a
    finite N is ``TraceEstimatorVariance.variance_of_mean``.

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
    weight : (n_s, n_s) array, optional
        Symmetric S of q_k = s_k^T S s_k; default the identity.

    Returns
    -------
    TraceEstimatorVariance
        Mean tr(S R_0) (units of q_k) and the variance of S_N (units of q_k squared).
    """
    if not np.max(np.abs(np.linalg.eigvals(phi))) < 1:
        raise ValueError("phi is not Schur stable: the process has no stationary covariance")
    sw = np.eye(h.shape[0]) if weight is None else np.asarray(weight, dtype=float)
    if sw.shape != (h.shape[0], h.shape[0]) or not np.allclose(sw, sw.T, rtol=0, atol=0):
        raise ValueError(f"weight has shape {sw.shape}: must be a symmetric ({h.shape[0]}, {h.shape[0]}) array")
    q = gamma @ e @ gamma.T
    x = scipy.linalg.solve_discrete_lyapunov(phi, 0.5 * (q + q.T))
    r0 = h @ x @ h.T + j @ e @ j.T
    g = phi @ x @ h.T + gamma @ e @ j.T
    gg = g @ sw @ g.T
    gg = 0.5 * (gg + gg.T)
    p = scipy.linalg.solve_discrete_lyapunov(phi, gg)
    p = 0.5 * (p + p.T)
    # sum_j j Phi^j Q Phi^jT = sum_i Phi^i (P - Q) Phi^iT: the pairs (i, l >= 1) with i + l = j
    p1 = scipy.linalg.solve_discrete_lyapunov(phi, p - gg)
    p1 = 0.5 * (p1 + p1.T)
    w = h.T @ sw @ h
    w = 0.5 * (w + w.T)
    lag0 = 2.0 * float(np.trace(sw @ r0 @ sw @ r0))
    var = lag0 + 4.0 * float(np.sum(w * p))
    return TraceEstimatorVariance(mean=float(np.trace(sw @ r0)), variance_per_sample=var,
                                  correlation_samples=var / lag0, lag0=lag0, phi=phi, weight=w, tail=p,
                                  tail_weighted=p1)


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
    Eigenvalues at the eigensolver's rounding level (at most
    ``EIGENVALUE_ROUNDING_ULPS`` n eps times the largest) are zero as well: their square
    root (~1e-7 of the largest standard deviation) would otherwise put kernel-dependent
    variance into the null space of a singular ``cov``, so a draw is orthogonal to that
    null space to rounding (~n eps of its norm) on every machine.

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
    floor = EIGENVALUE_ROUNDING_ULPS * lam.size * np.finfo(float).eps * top
    return vec @ (np.sqrt(np.where(lam > floor, lam, 0.0)) * rng.standard_normal(lam.size))
