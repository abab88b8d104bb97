"""Tests of the long twin (``harness.sim.long_twin``): the strided recursion and its exact standard error.

Oracles:
* The r-tick process has the same stationary state covariance as the tick loop (it is the same
  process seen every r-th tick): X of Phi' = Phi^r, Gamma' E' Gamma'^T equals X of Phi, Gamma E Gamma^T,
  to 1e-10 relative (two discrete Lyapunov solutions); its outputs' variances equal the tick loop's.
* With stride 1 the chains are the tick recursion itself: one chain fed the noise a ``LinearTwin``
  gets gives its outputs (the same noise draws: e = z @ root, checked to 1e-12).
* The spread of 400 independent chains' averages matches the exact variance Var_L of
  ``moms.statistics`` for the strided process: (m - 1) s^2 / Var_L inside the two-sided 99.9 %
  chi-square interval for m - 1 degrees of freedom, and the mean within 4 exact SE of tr R_0.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.stats

from harness.sim.long_twin import run_long_twin, strided_process
from moms import statistics
from moms.types import StateSpace


def random_loop(rng: np.random.Generator, n: int = 6, n_e: int = 3, n_out: int = 4) -> StateSpace:
    """A Schur-stable discrete loop with slow, lightly damped poles (radius 0.9-0.99)."""
    q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    a = q @ np.diag(rng.uniform(0.9, 0.99, n)) @ q.T
    return StateSpace(a=a, b=rng.standard_normal((n, n_e)), c=rng.standard_normal((n_out, n)),
                      d=0.3 * rng.standard_normal((n_out, n_e)), dt_s=1e-3)


@pytest.mark.parametrize("stride", [1, 5, 20])
def test_strided_process_has_the_tick_loops_stationary_covariance(stride):
    rng = np.random.default_rng(stride)
    loop = random_loop(rng)
    e = np.diag(rng.uniform(0.5, 2.0, 3))
    proc = strided_process(loop, e, stride=stride)
    x_tick = scipy.linalg.solve_discrete_lyapunov(loop.a, loop.b @ e @ loop.b.T)
    x_r = scipy.linalg.solve_discrete_lyapunov(proc.phi, proc.gamma @ proc.e @ proc.gamma.T)
    np.testing.assert_allclose(x_r, x_tick, rtol=0, atol=1e-10 * np.abs(x_tick).max())
    r0_tick = loop.c @ x_tick @ loop.c.T + loop.d @ e @ loop.d.T
    r0_r = proc.h @ x_r @ proc.h.T + proc.j @ proc.e @ proc.j.T
    np.testing.assert_allclose(np.diag(r0_r), np.diag(r0_tick), rtol=1e-10)


def test_stride_one_is_the_tick_recursion():
    rng = np.random.default_rng(3)
    loop = random_loop(rng)
    e = np.diag([1.0, 2.0, 0.5])
    proc = strided_process(loop, e, stride=1)
    s0 = rng.standard_normal((1, 6))
    n = 50
    res = run_long_twin(proc, s0, np.random.default_rng(9), n_ticks=n)
    # the same draws, by hand: z (n, 1, n_e + n_s) standard normals coloured by the root of proc.e
    lam, vec = np.linalg.eigh(proc.e)
    ek = np.random.default_rng(9).standard_normal((n, 1, proc.e.shape[0])) @ (vec * np.sqrt(np.clip(lam, 0, None))).T
    s, sq = s0[0].copy(), np.zeros(4)
    for k in range(n):
        out = proc.h @ s + proc.j @ ek[k, 0]
        sq += out ** 2
        s = proc.phi @ s + proc.gamma @ ek[k, 0]
    np.testing.assert_allclose(res.mean_square, sq / n, rtol=1e-12)


def test_chain_spread_matches_the_exact_variance():
    rng = np.random.default_rng(11)
    loop = random_loop(rng)
    e = np.eye(3)
    proc = strided_process(loop, e, stride=5)
    pred = statistics.trace_estimator_variance(proc.phi, proc.gamma, proc.h, proc.j, proc.e)
    x = scipy.linalg.solve_discrete_lyapunov(proc.phi, proc.gamma @ proc.e @ proc.gamma.T)
    m, n = 400, 200
    s0 = np.array([statistics.stationary_draw(x, rng) for _ in range(m)])
    res = run_long_twin(proc, s0, rng, n_ticks=n)
    per_chain = res.chain_mean_square.sum(axis=1)
    var = pred.variance_of_mean(n)
    ratio = per_chain.var(ddof=1) / var
    lo, hi = scipy.stats.chi2(m - 1).ppf([0.0005, 0.9995]) / (m - 1)
    assert lo <= ratio <= hi
    assert abs(per_chain.mean() - pred.mean) <= 4 * np.sqrt(var / m)
