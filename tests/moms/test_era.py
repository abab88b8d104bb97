"""ERA (moms.era) against the exact modes of the hand-assembled truss, a dense SVD, and python-control.

Truth: ``harness.sim.truss`` (pure numpy) M, K with 0.1 % modal damping, velocity outputs,
discretized with ``moms.discretize`` (unit-sample ZOH pulse, 10 s at 1 kHz). No MuJoCo.
"""

from __future__ import annotations

import control
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import ZETA, hand_state_space
from harness.sim.truss import normal_modes
from moms.era import (
    auto_order,
    block_hankel,
    continuous_subset,
    era,
    era_orders,
    factor_hankel,
    hankel_size,
    realize,
    signal_order,
    stabilization_diagram,
)
from moms.discretize import discretize_zoh, markov_parameters
from moms.types import StateSpace

pytestmark = pytest.mark.numerics

DT_S = 1e-3
N_T = 10_001
NOISE_FRACTION = 0.05
NOISE_SEED = 20_240_601


def add_noise(y: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """5 % rms per channel on every sample: the convention of ``harness.sim.impulse.add_noise``."""
    rms = np.sqrt(np.mean(y**2, axis=0))
    return y + fraction * rms * rng.standard_normal(y.shape)


@pytest.fixture(scope="module")
def exact(truss):
    """Truth modes and the noise-free Markov parameters of the truss."""
    omega, phi = normal_modes(truss.M, truss.K)
    a, b, c = hand_state_space(truss)
    ss = StateSpace(a=a, b=b, c=c, d=np.zeros((c.shape[0], b.shape[1])))
    markov = markov_parameters(discretize_zoh(ss, DT_S), N_T)
    return dict(omega=omega, phi_y=truss.C_vel @ phi, phi_u=truss.B_force.T @ phi, ss=ss, markov=markov)


@pytest.fixture(scope="module")
def clean_72(exact):
    return era(exact["markov"], DT_S, order=72)


@pytest.fixture(scope="module")
def noisy_markov(exact):
    return add_noise(exact["markov"], NOISE_FRACTION, np.random.default_rng(NOISE_SEED))


def residues(modes) -> np.ndarray:
    """G_i = R_i (lambda - conj lambda)/lambda = phi_y phi_u^T for velocity outputs, (N, n_y, n_u)."""
    lam = modes.lambda_c
    return np.einsum("pi,ir->ipr", modes.c_modal, modes.b_modal) * ((lam - lam.conj()) / lam)[:, None, None]


def test_noise_free_recovers_all_36_modes(exact, clean_72):
    m = clean_72.modes
    assert m.n_modes == 36 and clean_72.rejected == ()
    # Noise-free data of an exactly order-72 system: ERA is exact up to rounding in the
    # Markov simulation and the SVD (kappa * eps ~ 1e-12); the issue asks <= 1e-6.
    np.testing.assert_allclose(m.omega_rad_s, exact["omega"], rtol=1e-6)
    np.testing.assert_allclose(m.zeta, ZETA, rtol=0, atol=1e-4)
    # damping to far better than asked: the ZOH conversion ln(z)/dt is exact
    np.testing.assert_allclose(m.zeta, ZETA, rtol=1e-8)
    # Mode shapes at the sensors: complex c_i scaled to its largest entry vs C_vel phi_i.
    ref = exact["phi_y"]
    k = np.argmax(np.abs(ref), axis=0)
    idx = np.arange(36)
    shape_id = m.c_modal / m.c_modal[k, idx]
    shape_true = ref / ref[k, idx]
    err = np.linalg.norm(shape_id - shape_true, axis=0) / np.linalg.norm(shape_true, axis=0)
    assert err.max() <= 1e-6
    # Residues carry the B scaling (ZOH -> continuous): phi_y phi_u^T of the truth.
    g_true = np.einsum("pi,ri->ipr", exact["phi_y"], exact["phi_u"])
    g_err = np.linalg.norm(residues(m) - g_true, axis=(1, 2)) / np.linalg.norm(g_true, axis=(1, 2))
    assert g_err.max() <= 1e-6
    # indicators of exact modes: EMAC and MPC equal 1 up to rounding (real, time-consistent)
    np.testing.assert_allclose(m.emac, 1.0, atol=1e-6)
    np.testing.assert_allclose(m.mpc, 1.0, atol=1e-9)


def test_noise_free_msv_matches_truth_modal_model(exact, clean_72):
    # Juang eq. 5.50 evaluated independently on the truth's discrete modal model:
    # MSV_i = sqrt(|C psi_i| |psi^-1_i B_d| sum_{k<beta} |z_i|^k), normalized to max 1
    # (invariant to the eigenvector scaling, so the same for any exact realization).
    ss_d = discretize_zoh(exact["ss"], DT_S)
    z, psi = np.linalg.eig(ss_d.a)
    pos = np.flatnonzero(z.imag > 0)
    pos = pos[np.argsort(np.abs(np.log(z[pos])))]
    b_m = np.linalg.solve(psi, ss_d.b)[pos]
    c_m = ss_d.c @ psi[:, pos]
    beta = clean_72.n_block_cols
    geo = np.sum(np.abs(z[pos])[:, None] ** np.arange(beta)[None, :], axis=1)
    msv = np.sqrt(np.linalg.norm(c_m, axis=0) * geo * np.linalg.norm(b_m, axis=1))
    np.testing.assert_allclose(clean_72.modes.msv, msv / msv.max(), rtol=1e-8)  # measured ~1e-12


def test_noise_free_static_gains_match_truth(exact, clean_72):
    ss_t, ss_c, ss_d = exact["ss"], clean_72.continuous, clean_72.discrete
    # Exact identity of the ZOH conversion B_c = (A_d - I)^-1 A_c B_d: continuous DC gain
    # = discrete DC gain C (I - A_d)^-1 B_d + D, to rounding relative to the residue sizes.
    dc_c = ss_c.d - ss_c.c @ np.linalg.solve(ss_c.a, ss_c.b)
    dc_d = ss_d.d + ss_d.c @ np.linalg.solve(np.eye(ss_d.n_states) - ss_d.a, ss_d.b)
    dc_t = ss_t.d - ss_t.c @ np.linalg.solve(ss_t.a, ss_t.b)  # velocity outputs: 0 (cantilever)
    # scale of the cancelling modal terms sum_i |phi_y phi_u^T| / omega_i, m/s per N*s... per N
    scale = np.sum(np.abs(np.einsum("pi,ri->ipr", exact["phi_y"], exact["phi_u"])) / exact["omega"][:, None, None],
                   axis=0).max()
    np.testing.assert_allclose(dc_c, dc_d, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(dc_c, dc_t, rtol=0, atol=1e-9 * scale)
    # Static displacement receptance -C_v A^-2 B (m/N) is sensitive to the B scaling and
    # nonzero: identified vs truth to 1e-8 (measured 1e-13).
    rec_t = -ss_t.c @ np.linalg.solve(ss_t.a, np.linalg.solve(ss_t.a, ss_t.b))
    rec_c = -ss_c.c @ np.linalg.solve(ss_c.a, np.linalg.solve(ss_c.a, ss_c.b))
    np.testing.assert_allclose(rec_c, rec_t, rtol=0, atol=1e-8 * np.abs(rec_t).max())


def test_continuous_model_reproduces_markov_parameters(exact, clean_72):
    # Rediscretizing the continuous modal model with ZOH must give the data back.
    ss_d = discretize_zoh(clean_72.continuous, DT_S)
    y = markov_parameters(ss_d, 500)
    np.testing.assert_allclose(y, exact["markov"][:500], rtol=0, atol=1e-9 * np.abs(exact["markov"]).max())


@pytest.mark.parametrize("shape", [(100, 300), (100, 150)])  # row-Gram branch, dual (column-Gram) branch
@pytest.mark.parametrize("data", ["clean", "noisy"])
def test_gram_and_krylov_match_dense_svd(exact, noisy_markov, shape, data):
    y = exact["markov"] if data == "clean" else noisy_markov
    order = 72 if data == "clean" else 70
    ref = factor_hankel(y, DT_S, max_order=order, n_block_rows=shape[0], n_block_cols=shape[1], method="dense")
    # the dense path's SVD input is the explicit Hankel matrix of the definition
    h0 = block_hankel(y, *shape)
    np.testing.assert_allclose(h0[6:12, 3:6], y[3], rtol=0, atol=0)  # block (1, 1) = Y_{1+1+1}
    np.testing.assert_allclose(ref.hankel_sv[:order], np.linalg.svd(h0, compute_uv=False)[:order], rtol=1e-12)
    r_ref = realize(ref, order).modes
    for method, tol in (("gram", 1e-9), ("krylov", 1e-6)):
        fac = factor_hankel(y, DT_S, max_order=order, n_block_rows=shape[0], n_block_cols=shape[1], method=method)
        # gram: the pass back through H(0) restores SVD accuracy (measured 1e-14); krylov:
        # 3 Krylov blocks leave ~1e-7 in the noise-floor directions (measured 1e-7 here)
        np.testing.assert_allclose(fac.hankel_sv[:order], ref.hankel_sv[:order], rtol=tol)
        r = realize(fac, order).modes
        assert r.n_modes == r_ref.n_modes
        np.testing.assert_allclose(r.freq_hz, r_ref.freq_hz, rtol=tol)
        # |dzeta| <= |d lambda| / |lambda|: the frequency tolerance bounds the damping error
        np.testing.assert_allclose(r.zeta, r_ref.zeta, rtol=0, atol=tol)


def test_matches_python_control_eigensys_realization(exact, noisy_markov):
    # Independent implementation of the same algorithm (dense SVD); same Hankel size.
    alpha, beta, order = 60, 120, 70
    ours = era(noisy_markov, DT_S, order=order, n_block_rows=alpha, n_block_cols=beta)
    sysd, sv = control.eigensys_realization(noisy_markov.transpose(1, 2, 0), order, m=alpha, n=beta)
    np.testing.assert_allclose(ours.hankel_sv[:order], sv[:order], rtol=1e-10)
    z = np.linalg.eigvals(sysd.A)
    z = z[(z.imag > 0) & (np.abs(z) < 1)]
    f_pc = np.sort(np.abs(np.log(z) / DT_S)) / (2 * np.pi)
    np.testing.assert_allclose(ours.modes.freq_hz, f_pc, rtol=1e-9)
    # same transfer function: Markov parameters of the two discrete models agree
    ss_pc = StateSpace(a=sysd.A, b=sysd.B, c=sysd.C, d=sysd.D, dt_s=DT_S)
    np.testing.assert_allclose(markov_parameters(ours.discrete, 300), markov_parameters(ss_pc, 300),
                               rtol=0, atol=1e-9 * np.abs(noisy_markov).max())


def test_five_percent_noise_order_70(exact, noisy_markov):
    r = era(noisy_markov, DT_S, order=70)
    m = r.modes
    w = exact["omega"]
    nearest = np.argmin(np.abs(m.omega_rad_s[:, None] - w[None, :]), axis=1)
    rel = m.omega_rad_s / w[nearest] - 1
    dzeta = m.zeta - ZETA
    missed = sorted(set(range(36)) - set(nearest.tolist()))
    print(f"\n5 % noise, order 70: {m.n_modes} modes, rejected {len(r.rejected)}, missed truth modes {missed} "
          f"({[round(w[i] / 2 / np.pi, 2) for i in missed]} Hz)")
    for i in range(m.n_modes):
        print(f"  mode {nearest[i] + 1:2d} {m.freq_hz[i]:8.3f} Hz  df/f = {100 * rel[i]:+.4f} %  "
              f"zeta = {m.zeta[i]:.5f} (dzeta {dzeta[i]:+.1e})  MSV {m.msv[i]:.3f} EMAC {m.emac[i]:.3f} "
              f"MPC {m.mpc[i]:.3f}")
    # All 35 identified modes are distinct physical modes (no spurious pole at order 70).
    assert m.n_modes == 35 and len(set(nearest.tolist())) == 35
    # 0.1 %: the target. Measured max 0.042 % over 4 seeds (weak modes with
    # ||phi_y phi_u^T|| < 0.02 kg^-1 at 5 % noise); median 7e-4 %.
    assert np.abs(rel).max() < 1e-3
    # The one missed mode is the truth mode with the smallest residue ||phi_y phi_u^T||
    # (263.4 Hz: phi_u ~ 0.02, i.e. nearly a node at all three actuators), the mode whose
    # Hankel contribution is lowest: the seed also found 35 of 36 modes at order 70.
    size = np.linalg.norm(np.einsum("pi,ri->ipr", exact["phi_y"], exact["phi_u"]), axis=(1, 2))
    assert missed == [int(np.argmin(size))]


def test_rejects_unstable_and_real_poles():
    # Discrete modal model: two stable pairs, one unstable pair, one real stable pole.
    rng = np.random.default_rng(7)
    poles = [(0.98, 0.3), (0.95, 1.1), (1.01, 0.7)]
    blocks = [rho * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]) for rho, th in poles]
    a = np.zeros((7, 7))
    for i, blk in enumerate(blocks):
        a[2 * i:2 * i + 2, 2 * i:2 * i + 2] = blk
    a[6, 6] = 0.6
    ss = StateSpace(a=a, b=rng.standard_normal((7, 2)), c=rng.standard_normal((3, 7)), d=np.zeros((3, 2)),
                    dt_s=DT_S)
    y = markov_parameters(ss, 120)
    r = era(y, DT_S, order=7, n_block_rows=30, n_block_cols=40)
    reasons = sorted(p.reason.split(":")[0] for p in r.rejected)
    assert reasons == ["non-oscillatory", "unstable"]
    unstable = next(p for p in r.rejected if p.reason.startswith("unstable"))
    real = next(p for p in r.rejected if p.reason.startswith("non-oscillatory"))
    # noise-free: the rejected poles are the true ones (to rounding, amplified by 1.01^120)
    assert abs(unstable.z - 1.01 * np.exp(0.7j)) < 1e-8 and abs(real.z - 0.6) < 1e-8
    # the modal model keeps exactly the two stable pairs
    np.testing.assert_allclose(np.sort(np.angle(r.modes.z)), [0.3, 1.1], rtol=1e-9)
    assert r.continuous.n_states == 4 and r.discrete.n_states == 7


def test_order_sweep_reuses_one_factorization(exact, noisy_markov):
    orders = (40, 60, 70)
    sweep = era_orders(noisy_markov, DT_S, orders=orders)
    fac = factor_hankel(noisy_markov, DT_S, max_order=70)
    for o, r in zip(orders, sweep):
        # the same as a separate ERA at that order (only the SVD truncation changes)
        single = realize(fac, o)
        assert r.order == o and r.modes.n_modes == single.modes.n_modes
        np.testing.assert_allclose(r.modes.freq_hz, single.modes.freq_hz, rtol=1e-12)
        np.testing.assert_allclose(r.discrete.a, single.discrete.a, rtol=0, atol=1e-12)
    # a separately factored, higher max_order: same leading singular triplets, same model
    other = era(noisy_markov, DT_S, order=60, n_block_rows=sweep[1].n_block_rows,
                n_block_cols=sweep[1].n_block_cols)
    np.testing.assert_allclose(other.modes.freq_hz, sweep[1].modes.freq_hz, rtol=1e-9)


def test_stabilization_diagram_stable_poles_are_physical(exact, noisy_markov):
    orders = (64, 66, 68, 70)
    diag = stabilization_diagram(era_orders(noisy_markov, DT_S, orders=orders))
    assert diag.orders.tolist() == list(orders)
    first = diag.order == orders[0]
    assert not diag.stable[first].any()  # nothing to compare with at the first order
    assert np.array_equal(diag.stable, diag.freq_stable & diag.damping_stable & diag.shape_stable)
    w_hz = exact["omega"] / (2 * np.pi)
    stable_f = diag.freq_hz[diag.stable]
    # Every pole stable in frequency (1 %), damping (5 %) and shape (MAC 0.98) is a truth
    # mode to within 0.1 % (the noisy-data frequency tolerance above).
    dist = np.min(np.abs(stable_f[:, None] / w_hz[None, :] - 1), axis=1)
    assert dist.max() < 1e-3
    # and most of the 35 modes at order 70 are stable against order 68
    assert np.sum(diag.stable[diag.order == 70]) >= 30


@pytest.mark.parametrize("kwargs, match", [
    (dict(order=0), r"order = 0: must be an integer >= 1"),
    (dict(order=2.5), r"order = 2.5: must be an integer >= 1"),
    (dict(order=80, n_block_rows=10, n_block_cols=100), r"order 80 exceeds the Hankel rank bound"),
    (dict(order=70, n_block_rows=5000, n_block_cols=5001), r"alpha \+ beta <= n_t - 1 = 10000"),
    (dict(order=70, method="svds"), r"method = 'svds'"),
])
def test_bad_arguments_raise(exact, kwargs, match):
    with pytest.raises(ValueError, match=match):
        era(exact["markov"], DT_S, **kwargs)


def test_order_beyond_numerical_rank_raises(exact):
    # noise-free data of a 72-state system: H(0) has rank 72, order 74 would be noise
    fac = factor_hankel(exact["markov"], DT_S, max_order=74, n_block_rows=60, n_block_cols=120)
    assert fac.numerical_rank == 72
    with pytest.raises(ValueError, match=r"order = 74: must be an integer in \[1, 72\]"):
        realize(fac, 74)


def test_bad_dt_raises(exact):
    with pytest.raises(ValueError, match=r"dt_s = -0.001: must be > 0"):
        era(exact["markov"], -1e-3, order=10)


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1), n_y=st.integers(1, 4), n_u=st.integers(1, 3))
def test_similarity_invariance(seed, n_y, n_u):
    """Markov parameters (and so ERA) are invariant under x -> T x: same frequencies, = eig(A)."""
    rng = np.random.default_rng(seed)
    n_modes = 3
    rho = rng.uniform(0.9, 0.99, n_modes)
    theta = np.sort(rng.uniform(0.2, 2.8, n_modes))
    theta[1:] = np.maximum(theta[1:], theta[:-1] + 0.05)  # distinct poles
    a = np.zeros((2 * n_modes, 2 * n_modes))
    for i in range(n_modes):
        a[2 * i:2 * i + 2, 2 * i:2 * i + 2] = rho[i] * np.array(
            [[np.cos(theta[i]), -np.sin(theta[i])], [np.sin(theta[i]), np.cos(theta[i])]])
    b = rng.standard_normal((2 * n_modes, n_u))
    c = rng.standard_normal((n_y, 2 * n_modes))
    q1, _ = np.linalg.qr(rng.standard_normal((2 * n_modes, 2 * n_modes)))
    q2, _ = np.linalg.qr(rng.standard_normal((2 * n_modes, 2 * n_modes)))
    t = q1 @ np.diag(rng.uniform(0.5, 2.0, 2 * n_modes)) @ q2  # cond(T) <= 4
    d = rng.standard_normal((n_y, n_u))
    ss1 = StateSpace(a=a, b=b, c=c, d=d, dt_s=0.01)
    ss2 = StateSpace(a=np.linalg.solve(t, a @ t), b=np.linalg.solve(t, b), c=c @ t, d=d, dt_s=0.01)
    y1, y2 = markov_parameters(ss1, 200), markov_parameters(ss2, 200)
    np.testing.assert_allclose(y2, y1, rtol=0, atol=1e-11 * np.abs(y1).max())
    f1 = era(y1, 0.01, order=2 * n_modes, n_block_rows=40, n_block_cols=60).modes
    f2 = era(y2, 0.01, order=2 * n_modes, n_block_rows=40, n_block_cols=60).modes
    # random B, C make every mode controllable/observable; rounding of 1e-11 in Y maps to
    # ~1e-9 in the poles for these well-separated (>= 0.05 rad) lightly damped pairs
    np.testing.assert_allclose(f2.freq_hz, f1.freq_hz, rtol=1e-8)
    np.testing.assert_allclose(f2.zeta, f1.zeta, rtol=1e-6)
    np.testing.assert_allclose(np.sort(np.angle(f1.z)), theta, rtol=1e-8)
    np.testing.assert_allclose(np.abs(f1.z)[np.argsort(np.angle(f1.z))], rho, rtol=1e-8)


def test_continuous_subset_of_all_modes_is_the_continuous_model(clean_72):
    sub = continuous_subset(clean_72, np.arange(clean_72.modes.n_modes))
    for f in ("a", "b", "c", "d"):
        np.testing.assert_array_equal(getattr(sub, f), getattr(clean_72.continuous, f))
    two = continuous_subset(clean_72, [3, 7])
    np.testing.assert_allclose(np.sort(np.abs(np.linalg.eigvals(two.a))),
                               np.repeat(clean_72.modes.omega_rad_s[[3, 7]], 2), rtol=1e-12)
    with pytest.raises(ValueError, match=r"must be ascending, distinct"):
        continuous_subset(clean_72, [7, 3])


def test_signal_order_counts_values_above_the_noise_floor():
    # 40 signal values decaying from 1 to 1e-2 over a flat-ish noise bulk near 1e-3
    rng = np.random.default_rng(3)
    s = np.sort(np.concatenate([np.logspace(0, -2, 40), 1e-3 * (1 + 0.2 * rng.random(160))]))[::-1]
    assert signal_order(s) == 40
    assert auto_order(s) == 48                                    # ceil(1.2 x 40 / 2) x 2
    assert auto_order(s, margin=1.0) == 40


def test_signal_order_on_noisy_truss_data(noisy_markov):
    # 5 % noise: the 36-mode truss shows about 33 modes above the floor (the top ones sink into it)
    fac = factor_hankel(noisy_markov, DT_S, max_order=380, n_block_rows=200, n_block_cols=2000)
    n = signal_order(fac.hankel_sv)
    assert 60 <= n <= 72, n
    assert hankel_size(noisy_markov.shape) == (fac.n_block_rows, fac.n_block_cols)
