"""The long run of the linear twin alone: independent chains of the sampled loop, seen every r-th tick.

The sampled-data analytic covariance (b) is checked against a simulation of the very loop it
describes (``moms.lqg.assemble_sampled_loop``), long enough for an exact standard error of a
fraction of a percent. The loop s_{k+1} = Phi s_k + Gamma e_k, [y; u]_k = H s_k + J e_k is
simulated exactly at every r-th tick (r = ``stride``): with e_k drawn at the observed tick,

    s_{k+r} = Phi^r s_k + Phi^(r-1) Gamma e_k + nu_k,   nu_k ~ N(0, Q_r),
    Q_r = sum_{i=0}^{r-2} Phi^i Gamma E Gamma^T Phi^iT   (the noise of the r - 1 unobserved ticks),

summed term by term (no Lyapunov solver: independent of how (b) is computed). The |y|^2 of the
loop are correlated over seconds (the 0.1 %-damped modes), so every 10th millisecond tick carries
nearly all the information of every tick at a tenth of the cost. Seen every r-th tick the chain is
itself a stationary linear Gaussian process, Phi' = Phi^r, Gamma' = [Phi^(r-1) Gamma, Q_r^(1/2)],
H' = H, J' = [J, 0], E' = blkdiag(E, I) (``strided_process``), so the average over m independent
chains of L observed ticks has the exact variance Var_L / m, Var_L of ``moms.statistics``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from harness.cancel import CancelToken
from moms.types import StateSpace

#: Observed ticks per block of the chains' recursion.
LONG_TWIN_BLOCK_TICKS = 200


@dataclass(frozen=True, eq=False)
class StridedProcess:
    """The loop seen every r-th tick: s'_{j+1} = phi s'_j + gamma e'_j, out_j = h s'_j + j e'_j, Cov e' = e.

    Attributes
    ----------
    phi : (n_s, n_s); gamma : (n_s, n_e + n_s); h : (n_out, n_s); j : (n_out, n_e + n_s);
    e : (n_e + n_s, n_e + n_s) noise covariance per observed tick; stride : r, ticks.
    """

    phi: np.ndarray
    gamma: np.ndarray
    h: np.ndarray
    j: np.ndarray
    e: np.ndarray
    stride: int


def strided_process(loop: StateSpace, e_cov: np.ndarray, *, stride: int) -> StridedProcess:
    """The exact r-tick form of a discrete loop driven by white noise of covariance ``e_cov`` per tick.

    Parameters
    ----------
    loop : discrete loop, a (n_s, n_s), b (n_s, n_e), c (n_out, n_s), d (n_out, n_e).
    e_cov : (n_e, n_e) covariance of e_k per tick (W / T_c, V / T_c blocks).
    stride : r >= 1, ticks between observations.

    Returns
    -------
    StridedProcess
    """
    if stride < 1:
        raise ValueError(f"stride = {stride!r}: must be >= 1")
    phi, gam = loop.a, loop.b
    n_s, n_e = gam.shape
    q_tick = gam @ e_cov @ gam.T
    q = np.zeros((n_s, n_s))
    p = np.eye(n_s)
    for _ in range(stride - 1):  # Q_r = sum_{i < r-1} Phi^i Q Phi^iT
        q += p @ q_tick @ p.T
        p = phi @ p
    # p = Phi^(r-1)
    lam, vec = np.linalg.eigh(0.5 * (q + q.T))
    root = vec * np.sqrt(np.clip(lam, 0.0, None))
    return StridedProcess(phi=phi @ p, gamma=np.hstack([p @ gam, root]), h=loop.c,
                          j=np.hstack([loop.d, np.zeros((loop.c.shape[0], n_s))]),
                          e=scipy.linalg.block_diag(e_cov, np.eye(n_s)), stride=stride)


@dataclass(frozen=True, eq=False)
class LongTwinRun:
    """Sums of squares of the long twin's outputs at the observed ticks.

    Attributes
    ----------
    n_chains : independent chains m; n_ticks : observed ticks per chain L (after the burn-in);
    stride : ticks between observations r; burn_ticks : observed ticks of burn-in per chain.
    mean_square : (n_out,) average of each output's square over the observed ticks and chains
        (y rows, then u), (m/s)^2 and N^2.
    chain_mean_square : (m, n_out) the same per chain.
    """

    n_chains: int
    n_ticks: int
    stride: int
    burn_ticks: int
    mean_square: np.ndarray
    chain_mean_square: np.ndarray


def run_long_twin(process: StridedProcess, s0: np.ndarray, rng: np.random.Generator, *, n_ticks: int,
                  burn_ticks: int = 0, cancel: CancelToken | None = None) -> LongTwinRun:
    """Step m independent chains of a strided loop; average the squared outputs.

    Parameters
    ----------
    process : from ``strided_process``.
    s0 : (m, n_s) initial states of the chains.
    rng : source of every chain's noise (standard normals, coloured by the Cholesky factor of ``process.e``).
    n_ticks : observed ticks per chain that are averaged, >= 1.
    burn_ticks : observed ticks per chain run before them and not averaged.
    cancel : checked between blocks.

    Returns
    -------
    LongTwinRun
    """
    s = np.array(s0, dtype=float)
    if s.ndim != 2 or s.shape[1] != process.phi.shape[0]:
        raise ValueError(f"s0 has shape {s.shape}: must be (n_chains, {process.phi.shape[0]})")
    m = s.shape[0]
    lam, vec = np.linalg.eigh(process.e)
    root_t = (vec * np.sqrt(np.clip(lam, 0.0, None))).T  # e = z @ root_t, z standard normal
    phi_t, gamma_t, h_t, j_t = process.phi.T, process.gamma.T, process.h.T, process.j.T
    sums = np.zeros((m, process.h.shape[0]))
    done, total = 0, burn_ticks + n_ticks
    while done < total:
        if cancel is not None:
            cancel.check()
        n = min(LONG_TWIN_BLOCK_TICKS, total - done, burn_ticks - done if done < burn_ticks else total - done)
        e = rng.standard_normal((n, m, root_t.shape[0])) @ root_t
        drive = e @ gamma_t
        states = np.empty((n, m, s.shape[1]))
        for k in range(n):
            states[k] = s
            s = s @ phi_t + drive[k]
        if done >= burn_ticks:
            out = states @ h_t + e @ j_t
            sums += np.einsum("kmo,kmo->mo", out, out)
        done += n
    chain = sums / n_ticks
    return LongTwinRun(n_chains=m, n_ticks=n_ticks, stride=process.stride, burn_ticks=burn_ticks,
                       mean_square=chain.mean(axis=0), chain_mean_square=chain)
