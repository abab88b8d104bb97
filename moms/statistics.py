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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg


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
