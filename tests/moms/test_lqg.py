"""Tests of ``moms.lqg``: Riccati and Lyapunov equations, independent covariance oracles, sampled data.

Oracles used (each assertion is an equation or an independent computation):
* CARE/DARE residuals and gain formulas recomputed here from the returned matrices.
* Eq. 38 against a quadrature of int_0^inf expm(A t) Q expm(A^T t) dt by
  Gauss-Legendre on [0, h] and interval doubling (no Lyapunov solver).
* Full-order LQG (ROM = truth): separation principle, cov(x) = P + cov(x_hat).
* LQG optimality: sigma_y nondecreasing, sigma_u nonincreasing in rho at full order.
* Sampled loop: a long seeded simulation of the discrete loop (explicit Kalman
  predict/update, not the assembled matrices), within 3 standard errors.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import PAPER_RHO_MAX, PAPER_RHO_MIN, PAPER_WEIGHTS, TRUSS_FEEDBACK
from harness.sim.truss import build_truss, modal_damping_matrix, normal_modes
from moms import lqg
from moms.types import StateSpace

pytestmark = pytest.mark.numerics

TRUSS_ZETA = 1e-3  # the paper's 0.1 % modal damping

# Small test structure: a fixed-free chain of unit masses, springs CHAIN_K N/m,
# 5 % modal damping (omega = 4.45, 12.5, 18.0 rad/s), forces at DOF 0 and 2,
# velocity sensors at all 3 DOF, feedback from DOF 0 and 2 (collocated).
CHAIN_K = 100.0
CHAIN_ZETA = 0.05
CHAIN_INPUTS = (0, 2)
CHAIN_FEEDBACK = lqg.FeedbackSet("chain collocated", (0, 2))
W = PAPER_WEIGHTS


def _chain(n_dof: int = 3):
    k = np.zeros((n_dof, n_dof))
    k[0, 0] = CHAIN_K
    for i in range(n_dof - 1):
        k[np.ix_([i, i + 1], [i, i + 1])] += CHAIN_K * np.array([[1.0, -1.0], [-1.0, 1.0]])
    lam, phi = np.linalg.eigh(k)
    omega = np.sqrt(lam)
    bf = np.zeros((n_dof, len(CHAIN_INPUTS)))
    bf[list(CHAIN_INPUTS), range(len(CHAIN_INPUTS))] = 1.0
    d = phi @ np.diag(2 * CHAIN_ZETA * omega) @ phi.T
    a = np.block([[np.zeros((n_dof, n_dof)), np.eye(n_dof)], [-k, -d]])
    truth = StateSpace(a=a, b=np.vstack([np.zeros_like(bf), bf]), c=np.hstack([np.zeros((n_dof, n_dof)), np.eye(n_dof)]),
                       d=np.zeros((n_dof, bf.shape[1])))
    return truth, _modal_rom(omega, phi, bf, np.eye(n_dof), CHAIN_ZETA)


def _modal_rom(omega, phi, b_force, c_vel, zeta):
    """Energy-scaled modal model [omega eta; eta'] of the given (mass-normalized) modes."""
    def rom(n_modes: int) -> StateSpace:
        w, p = omega[:n_modes], phi[:, :n_modes]
        a = np.block([[np.zeros((n_modes, n_modes)), np.diag(w)], [-np.diag(w), -np.diag(2 * zeta * w)]])
        return StateSpace(a=a, b=np.vstack([np.zeros((n_modes, b_force.shape[1])), p.T @ b_force]),
                          c=np.hstack([np.zeros((c_vel.shape[0], n_modes)), c_vel @ p]),
                          d=np.zeros((c_vel.shape[0], b_force.shape[1])))
    return rom


@pytest.fixture(scope="module")
def chain():
    return _chain()


@pytest.fixture(scope="module")
def truss_models():
    """Physical truth [q; q'] of the 36-DOF truss, its exact modal form, and a modal-ROM builder."""
    t = build_truss()
    omega, phi = normal_modes(t.M, t.K)
    zeta = np.full(omega.size, TRUSS_ZETA)
    d = modal_damping_matrix(t.M, phi, omega, zeta)
    n = t.n_dof
    minv = np.linalg.inv(t.M)
    a = np.block([[np.zeros((n, n)), np.eye(n)], [-minv @ t.K, -minv @ d]])
    truth = StateSpace(a=a, b=np.vstack([np.zeros_like(t.B_force), minv @ t.B_force]),
                       c=np.hstack([np.zeros_like(t.C_vel), t.C_vel]), d=np.zeros((6, 3)))
    rom = _modal_rom(omega, phi, t.B_force, t.C_vel, TRUSS_ZETA)
    return truth, rom(n), rom


def _rel(a, b) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(b))


def _care_res(a, b, q, r, s) -> float:
    """||a^T s + s a - s b r^-1 b^T s + q|| relative to its largest term."""
    terms = [a.T @ s, s @ a, -s @ b @ np.linalg.solve(r, b.T @ s), q]
    return float(np.linalg.norm(sum(terms)) / max(np.linalg.norm(t) for t in terms))


def _gramian_by_quadrature(a: np.ndarray, q: np.ndarray) -> np.ndarray:
    """int_0^inf expm(a t) q expm(a^T t) dt without a Lyapunov solver.

    X(h) by 12-point Gauss-Legendre on [0, h] with ||a|| h = 0.1 (error ~ 0.1^24),
    then X(2t) = X(t) + E(t) X(t) E(t)^T, E(2t) = E(t)^2 until ||E|| < 1e-18.
    """
    h = 0.1 / np.linalg.norm(a, 2)
    nodes, weights = np.polynomial.legendre.leggauss(12)
    x = np.zeros_like(q)
    for s, w in zip(0.5 * h * (nodes + 1), 0.5 * h * weights):
        e = scipy.linalg.expm(a * s)
        x += w * e @ q @ e.T
    e = scipy.linalg.expm(a * h)
    while np.linalg.norm(e, 2) > 1e-18:
        x = x + e @ x @ e.T
        e = e @ e
    return x


# --------------------------------------------------------------------------- design


_CARE_CASES = ([("mt24", fb, rho) for fb in lqg.FEEDBACK_NAMES for rho in (1e-3, 1.0, 1e3)]
               + [("full_physical", "collocated", 1e-3), ("full_physical", "noncollocated", 1.0),
                  ("full_physical", "hybrid", 1e3)])


@pytest.mark.parametrize("which, feedback, rho", _CARE_CASES)
def test_care_residuals_and_gain_formulas(truss_models, which, feedback, rho):
    truth, _, rom_of = truss_models
    rom = rom_of(12) if which == "mt24" else truth
    des = lqg.design_lqg(rom, feedback=TRUSS_FEEDBACK[feedback], rho=rho, weights=W)
    assert des.ok, des.failure
    assert des.feedback == feedback and des.weights == W
    rows = list(TRUSS_FEEDBACK[feedback].rows)
    a, b, c = rom.a, rom.b, rom.c
    m = c[rows]
    r_eff = rho**2 * W.r_weight * np.eye(3)
    v = W.v_intensity * np.eye(len(rows))
    s, p = des.regulator_riccati, des.estimator_riccati
    # Backward-stable CARE solvers leave residuals ~ eps * cond; observed <= 1e-9 (physical
    # coordinates carry the cond(T) ~ 3e6 of the modal transform), so 1e-7 has margin.
    assert _care_res(a, b, W.q_weight * c.T @ c, r_eff, s) < 1e-7  # Eqs. 32-33
    assert _care_res(a.T, m.T, b @ b.T * W.w_intensity, v, p) < 1e-7  # Eqs. 34-35
    assert des.regulator_residual < 1e-7 and des.estimator_residual < 1e-7
    # G = -R^-1 B^T S (paper's u = G x), K = P M^T V^-1; same rounding budget.
    assert _rel(des.G, -np.linalg.solve(r_eff, b.T @ s)) < 1e-6
    assert _rel(des.K_est, p @ m.T @ np.linalg.inv(v)) < 1e-6
    assert np.linalg.eigvals(a + b @ des.G).real.max() < 0
    assert np.linalg.eigvals(a - des.K_est @ m).real.max() < 0


def test_unstabilizable_rom_is_recorded_not_raised(chain):
    truth, rom_of = chain
    good = rom_of(2)
    # An unstable mode that no input reaches: no stabilizing CARE solution exists.
    a = scipy.linalg.block_diag(good.a, [[1.0]])
    bad = StateSpace(a=a, b=np.vstack([good.b, np.zeros((1, 2))]), c=np.hstack([good.c, np.ones((3, 1))]),
                     d=good.d)
    des = lqg.design_lqg(bad, feedback=CHAIN_FEEDBACK, rho=1.0, weights=W)
    assert not des.ok and des.failure
    assert np.all(np.isnan(des.G)) and des.regulator_residual == np.inf
    cov = lqg.evaluate_closed_loop(truth, des)
    assert cov.status == lqg.DESIGN_FAILED and not cov.stable
    assert cov.sigma_y == np.inf and cov.sigma_u == np.inf
    rows = lqg.sweep_rho(bad, truth, method="broken", feedback=CHAIN_FEEDBACK, rhos=[1e-2, 1.0, 1e2], weights=W)
    assert [r.status for r in rows] == [lqg.DESIGN_FAILED] * 3
    assert all(r.sigma_y == np.inf and r.sigma_u == np.inf for r in rows)
    sd = lqg.design_sampled_lqg(bad, feedback=CHAIN_FEEDBACK, rho=1.0, period_s=0.01, weights=W)
    assert not sd.ok
    assert lqg.evaluate_sampled_loop(truth, sd).status == lqg.DESIGN_FAILED


@pytest.mark.parametrize("kwargs, match", [
    (dict(feedback=CHAIN_FEEDBACK, rho=0.0), "rho"),
    (dict(feedback=CHAIN_FEEDBACK, rho=np.inf), "rho"),
    (dict(feedback=lqg.FeedbackSet("too far", (0, 3)), rho=1.0), "rows"),
    (dict(feedback=lqg.FeedbackSet("empty", ()), rho=1.0), "no rows"),
])
def test_bad_knobs_raise_value_error(chain, kwargs, match):
    _, rom_of = chain
    with pytest.raises(ValueError, match=match):
        lqg.design_lqg(rom_of(2), weights=W, **kwargs)
    with pytest.raises(ValueError, match=match):
        lqg.design_sampled_lqg(rom_of(2), weights=W, period_s=0.01, **kwargs)


def test_feedback_must_be_a_feedback_set(chain):
    _, rom_of = chain
    for bad in ("collocated", (0, 2)):
        with pytest.raises(TypeError, match="FeedbackSet"):
            lqg.design_lqg(rom_of(2), feedback=bad, rho=1.0, weights=W)


@pytest.mark.parametrize("field", ["q_weight", "r_weight", "w_intensity", "v_intensity"])
@pytest.mark.parametrize("value", [0.0, -1.0, np.inf, np.nan])
def test_weights_must_be_finite_and_positive(field, value):
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(W, **{field: value})


@pytest.mark.parametrize("rows, match", [((0, 0), "distinct"), ((-1,), "row -1"), ((0.5,), "row 0.5")])
def test_bad_feedback_set_raises_value_error(rows, match):
    with pytest.raises(ValueError, match=match):
        lqg.FeedbackSet("bad", rows)


def test_feedback_sets_of_the_default_truss():
    sets = lqg.feedback_sets((0, 1, 2), 6)
    assert tuple(sets) == lqg.FEEDBACK_NAMES
    assert {k: v.rows for k, v in sets.items()} == {
        "collocated": (0, 1, 2), "noncollocated": (3, 4, 5), "hybrid": (0, 1, 2, 3, 4, 5)}
    assert all(sets[k].name == k for k in sets)
    # no noncollocated sensor: an empty set is returned, and refused by the designs
    only = lqg.feedback_sets([2, 0, 1], 3)
    assert only["noncollocated"].rows == () and only["hybrid"].rows == (2, 0, 1)


@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_feedback_sets_partition_the_outputs(data):
    n_y = data.draw(st.integers(1, 12), label="n_y")
    coll = data.draw(st.lists(st.integers(0, n_y - 1), unique=True, max_size=n_y), label="collocated")
    sets = lqg.feedback_sets(coll, n_y)
    c, nc, h = (sets[k].rows for k in lqg.FEEDBACK_NAMES)
    assert c == tuple(coll)  # actuator order kept
    assert list(nc) == sorted(nc) and not set(c) & set(nc)  # ascending, disjoint
    assert sorted(c + nc) == list(range(n_y))  # together: every output exactly once
    assert h == c + nc


@pytest.mark.parametrize("collocated, n_y, match", [
    ((0, 6), 6, "collocated row 6"), ((-1,), 6, "collocated row -1"), ((1, 1), 6, "listed twice"),
    ((0.0,), 6, "collocated row 0.0"), ((0,), 0, "n_y = 0"), ((0,), 2.0, "n_y = 2.0"),
])
def test_feedback_sets_validate_the_layout(collocated, n_y, match):
    with pytest.raises(ValueError, match=match):
        lqg.feedback_sets(collocated, n_y)


def test_bad_models_raise_value_error(chain):
    truth, rom_of = chain
    rom = rom_of(2)
    fb = lqg.FeedbackSet("first", (0,))
    with pytest.raises(ValueError, match="d has"):
        lqg.design_lqg(dataclasses.replace(rom, d=np.ones((3, 2))), feedback=fb, rho=1.0, weights=W)
    with pytest.raises(ValueError, match="dt_s"):
        lqg.design_lqg(dataclasses.replace(rom, dt_s=0.01), feedback=fb, rho=1.0, weights=W)
    with pytest.raises(ValueError, match="period_s"):
        lqg.design_sampled_lqg(rom, feedback=fb, rho=1.0, period_s=0.0, weights=W)
    wide = StateSpace(a=rom.a, b=np.hstack([rom.b, rom.b]), c=rom.c, d=np.zeros((3, 4)))
    with pytest.raises(ValueError, match="inputs"):
        lqg.evaluate_closed_loop(truth, lqg.design_lqg(wide, feedback=fb, rho=1.0, weights=W))


# --------------------------------------------------------------------------- Eqs. 36-40


def test_closed_loop_covariance_matches_quadrature(chain):
    truth, rom_of = chain
    des = lqg.design_lqg(rom_of(2), feedback=CHAIN_FEEDBACK, rho=1.0, weights=W)  # 4-state ROM vs 6-state truth
    cov = lqg.evaluate_closed_loop(truth, des)
    assert cov.stable
    loop = lqg.assemble_closed_loop(truth, des)
    # Eq. 37 assembled independently here.
    rows = list(CHAIN_FEEDBACK.rows)
    g, k, m = des.G, des.K_est, truth.c[rows]
    a_c = np.block([[truth.a, truth.b @ g], [k @ m, des.rom.a + des.rom.b @ g - k @ des.rom.c[rows]]])
    np.testing.assert_array_equal(loop.a, a_c)
    b_c = scipy.linalg.block_diag(truth.b, k)
    w_c = scipy.linalg.block_diag(W.w_intensity * np.eye(2), W.v_intensity * np.eye(2))
    x = _gramian_by_quadrature(a_c, b_c @ w_c @ b_c.T)
    y = truth.c @ x[:6, :6] @ truth.c.T  # Eq. 39
    u = g @ x[6:, 6:] @ g.T
    # Quadrature error ~1e-20, doubling roundoff ~ n_doublings * eps * cond ~ 1e-12:
    # 1e-9 relative is a safe bound for both.
    np.testing.assert_allclose(cov.Y, y, rtol=1e-9, atol=1e-9 * np.abs(y).max())
    np.testing.assert_allclose(cov.U, u, rtol=1e-9, atol=1e-9 * np.abs(u).max())
    assert cov.sigma_y == pytest.approx(np.trace(y), rel=1e-9)  # Eq. 40
    assert cov.sigma_u == pytest.approx(np.trace(u), rel=1e-9)
    np.testing.assert_allclose(cov.y_var, np.diag(y), rtol=1e-9)
    assert cov.lyapunov_residual < 1e-13
    assert cov.max_real_pole == pytest.approx(np.linalg.eigvals(a_c).real.max(), rel=1e-9)


@pytest.mark.parametrize("feedback", ["collocated", "hybrid"])
@pytest.mark.parametrize("rho", [1e-2, 1.0, 1e2])
def test_full_order_design_obeys_separation_principle(truss_models, feedback, rho):
    """ROM = truth (72 states): cov(x) = P + cov(x_hat), (A + B G) X_hat + X_hat (A + B G)^T + K V K^T = 0."""
    _, truth_modal, _ = truss_models
    des = lqg.design_lqg(truth_modal, feedback=TRUSS_FEEDBACK[feedback], rho=rho, weights=W)
    cov = lqg.evaluate_closed_loop(truth_modal, des)
    rows = list(TRUSS_FEEDBACK[feedback].rows)
    a, b, c = truth_modal.a, truth_modal.b, truth_modal.c
    v = W.v_intensity * np.eye(len(rows))
    p = scipy.linalg.solve_continuous_are(a.T, c[rows].T, W.w_intensity * b @ b.T, v)  # scipy, not slycot
    k = p @ c[rows].T / W.v_intensity
    x_hat = scipy.linalg.solve_continuous_lyapunov(a + b @ des.G, -k @ v @ k.T)
    # Two solvers (slycot vs scipy) on an equation with cond ~ 1/(2 zeta omega_1) ~ 3e1..1e4:
    # agreement to 1e-7 relative is the solvers' accuracy; a wrong block of Eq. 37 is O(1).
    assert cov.sigma_y == pytest.approx(np.trace(c @ (p + x_hat) @ c.T), rel=1e-7)
    assert cov.sigma_u == pytest.approx(np.trace(des.G @ x_hat @ des.G.T), rel=1e-7)


def test_destabilizing_gain_is_detected(chain):
    truth, rom_of = chain
    des = lqg.design_lqg(rom_of(2), feedback=CHAIN_FEEDBACK, rho=0.1, weights=W)
    flipped = dataclasses.replace(des, G=-des.G)  # positive feedback
    expected = np.linalg.eigvals(lqg.assemble_closed_loop(truth, flipped).a).real.max()
    assert expected > 0  # the construction really is unstable
    cov = lqg.evaluate_closed_loop(truth, flipped)
    assert cov.status == lqg.UNSTABLE and not cov.stable
    assert cov.max_real_pole == pytest.approx(expected, rel=1e-9)
    assert cov.sigma_y == np.inf and cov.sigma_u == np.inf
    assert not np.any(np.isnan(cov.Y)) and not np.any(np.isnan(cov.U))
    sd = lqg.design_sampled_lqg(rom_of(2), feedback=CHAIN_FEEDBACK, rho=0.1, period_s=0.01, weights=W)
    k = sd.controller
    bad = dataclasses.replace(sd, controller=dataclasses.replace(k, c=-k.c, d=-k.d))
    radius = np.abs(np.linalg.eigvals(lqg.assemble_sampled_loop(truth, bad).a)).max()
    assert radius > 1
    scov = lqg.evaluate_sampled_loop(truth, bad)
    assert scov.status == lqg.UNSTABLE and scov.sigma_y == np.inf and scov.sigma_u == np.inf
    assert scov.spectral_radius == pytest.approx(radius, rel=1e-9)
    assert scov.max_real_pole == pytest.approx(np.log(radius) / 0.01, rel=1e-9)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), rho=st.floats(1e-2, 1e2))
def test_covariances_are_invariant_to_rom_and_truth_coordinates(chain, seed, rho):
    """The LQG compensator's I/O map, hence Y and U, do not depend on the state basis."""
    truth, rom_of = chain
    rom = rom_of(2)
    rng = np.random.default_rng(seed)

    def random_basis(n):  # cond <= 10
        q1, _ = np.linalg.qr(rng.standard_normal((n, n)))
        q2, _ = np.linalg.qr(rng.standard_normal((n, n)))
        return q1 @ np.diag(np.logspace(0, 1, n)) @ q2

    t_r, t_t = random_basis(4), random_basis(6)
    rom2 = StateSpace(a=np.linalg.solve(t_r, rom.a @ t_r), b=np.linalg.solve(t_r, rom.b), c=rom.c @ t_r, d=rom.d)
    truth2 = StateSpace(a=np.linalg.solve(t_t, truth.a @ t_t), b=np.linalg.solve(t_t, truth.b), c=truth.c @ t_t,
                        d=truth.d)
    ref = lqg.evaluate_closed_loop(truth, lqg.design_lqg(rom, feedback=CHAIN_FEEDBACK, rho=rho, weights=W))
    new = lqg.evaluate_closed_loop(truth2, lqg.design_lqg(rom2, feedback=CHAIN_FEEDBACK, rho=rho, weights=W))
    # cond(T) <= 10 amplifies the ~1e-14 solver error to <= 1e-12; 1e-9 is generous.
    np.testing.assert_allclose(new.Y, ref.Y, rtol=1e-9, atol=1e-9 * np.abs(ref.Y).max())
    np.testing.assert_allclose(new.U, ref.U, rtol=1e-9, atol=1e-9 * np.abs(ref.U).max())


# --------------------------------------------------------------------------- rho sweep


def test_full_order_sweep_is_pareto_monotone_and_saturates_on_default_range(truss_models):
    """Full-order LQG minimizes Q sigma_y + rho^2 R sigma_u over *all* controllers, so for
    rho_1 < rho_2 optimality of each design gives sigma_y(rho_1) <= sigma_y(rho_2) and
    sigma_u(rho_1) >= sigma_u(rho_2). The paper's (default) rho range must reach both saturations."""
    truth, truth_modal, _ = truss_models
    rhos = np.array([PAPER_RHO_MIN / 10, PAPER_RHO_MIN, 1.0, 1e2, PAPER_RHO_MAX, PAPER_RHO_MAX * 10])
    rows = lqg.sweep_rho(truth_modal, truth, method="full", feedback=TRUSS_FEEDBACK["collocated"], rhos=rhos,
                         weights=W)
    assert all(r.stable and r.method == "full" and r.n_c == 72 and r.feedback == "collocated" for r in rows)
    assert [r.rho for r in rows] == list(rhos)
    sy = np.array([r.sigma_y for r in rows])
    su = np.array([r.sigma_u for r in rows])
    # Monotone up to the ~1e-9 relative accuracy of the two solvers.
    assert np.all(np.diff(sy) >= -1e-8 * sy[1:])
    assert np.all(np.diff(su) <= 1e-8 * su[:-1])
    # Open-loop sigma_y = tr C X C^T with A X + X A^T + B W B^T = 0 (G -> 0 as rho -> inf).
    x_ol = scipy.linalg.solve_continuous_lyapunov(truth_modal.a, -truth_modal.b @ truth_modal.b.T)
    sy_open = np.trace(truth_modal.c @ x_ol @ truth_modal.c.T)
    # Saturation, as claimed (lqg module docstring) at the paper's rho range: within 0.1 % of the asymptotes.
    assert abs(sy[-2] / sy_open - 1) < 1e-3
    assert abs(sy[1] / sy[0] - 1) < 1e-3  # one more decade down changes sigma_y by < 0.1 %
    assert sy[-1] <= sy_open * (1 + 1e-8)


def test_sweep_rows_equal_direct_design_and_evaluation(chain):
    truth, rom_of = chain
    rom = rom_of(2)
    rows = lqg.sweep_rho(rom, truth, method="MT", feedback=CHAIN_FEEDBACK, rhos=[0.1, 10.0], weights=W)
    for row, rho in zip(rows, [0.1, 10.0]):
        des = lqg.design_lqg(rom, feedback=CHAIN_FEEDBACK, rho=rho, weights=W)
        cov = lqg.evaluate_closed_loop(truth, des)
        assert (row.method, row.n_c, row.feedback, row.rho) == ("MT", 4, CHAIN_FEEDBACK.name, rho)
        # the sweep evaluates in modal truth coordinates: same Y, U to solver accuracy
        assert row.sigma_y == pytest.approx(cov.sigma_y, rel=1e-9)
        assert row.sigma_u == pytest.approx(cov.sigma_u, rel=1e-9)
        assert row.max_real_pole == pytest.approx(cov.max_real_pole, rel=1e-9)
    with pytest.raises(ValueError, match="rhos"):
        lqg.sweep_rho(rom, truth, method="MT", feedback=CHAIN_FEEDBACK, rhos=[], weights=W)


# --------------------------------------------------------------------------- sampled data


def test_sampled_cost_matches_quadrature(chain):
    _, rom_of = chain
    rom = rom_of(2)
    q_x, r, period = rom.c.T @ rom.c, 0.3 * np.eye(2), 0.05
    s, phi = lqg.sampled_cost(rom.a, rom.b, q_x, r, period)
    n = rom.n_states
    nodes, weights = np.polynomial.legendre.leggauss(20)  # exact to degree 39; ||A|| T ~ 0.9
    ref = np.zeros_like(s)
    big = np.zeros((n + 2, n + 2))
    big[:n, :n], big[:n, n:] = rom.a, rom.b
    for t, w in zip(0.5 * period * (nodes + 1), 0.5 * period * weights):
        e = scipy.linalg.expm(big * t)[:n]  # x(t) = [Phi(t), Gamma(t)] [x_k; u_k]
        ref += w * (e.T @ q_x @ e)
    ref[n:, n:] += r * period
    np.testing.assert_allclose(s, ref, rtol=1e-12, atol=1e-14 * np.abs(ref).max())
    np.testing.assert_allclose(phi, scipy.linalg.expm(big * period), rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("rho", [1e-2, 1.0, 1e2])
def test_sampled_design_solves_the_discrete_riccati_equations(truss_models, rho):
    """Gains re-derived with scipy's DARE (independent of slycot) on the ZOH MT-24 ROM at 1 ms."""
    _, _, rom_of = truss_models
    rom, period = rom_of(12), 1e-3
    sd = lqg.design_sampled_lqg(rom, feedback=TRUSS_FEEDBACK["collocated"], rho=rho, period_s=period, weights=W)
    assert sd.ok, sd.failure
    assert sd.regulator_residual < 1e-8 and sd.estimator_residual < 1e-8
    a_d, b_d = sd.rom_d.a, sd.rom_d.b
    s_cost = sd.cost_weights_d
    q_d, n_d, r_d = s_cost[:24, :24], s_cost[:24, 24:], s_cost[24:, 24:]
    s = scipy.linalg.solve_discrete_are(a_d, b_d, q_d, r_d, s=n_d)
    g_ref = -np.linalg.solve(r_d + b_d.T @ s @ b_d, b_d.T @ s @ a_d + n_d.T)
    m = rom.c[[0, 1, 2]]
    v_d = W.v_intensity / period * np.eye(3)
    p = scipy.linalg.solve_discrete_are(a_d.T, m.T, b_d @ b_d.T * W.w_intensity / period, v_d)
    mf_ref = p @ m.T @ np.linalg.inv(m @ p @ m.T + v_d)
    # Different DARE algorithms agree to ~1e-9 here (cond of the DARE ~ 1/(1-|lambda|) ~ 1e4).
    assert _rel(sd.G_d, g_ref) < 1e-6
    assert _rel(sd.filter_gain, mf_ref) < 1e-6
    assert _rel(sd.predictor_gain, a_d @ mf_ref) < 1e-6
    # Controller matrices follow from the predict/update recursion (module docstring).
    a_cl = a_d + b_d @ sd.G_d
    i_mm = np.eye(24) - sd.filter_gain @ m
    np.testing.assert_allclose(sd.controller.a, a_cl @ i_mm, atol=1e-12 * np.abs(a_cl).max())
    np.testing.assert_allclose(sd.controller.d, sd.G_d @ sd.filter_gain, rtol=1e-12)


def test_sampled_loop_converges_to_continuous_loop(chain):
    """As T_c -> 0: G_d -> G, M_f / T_c -> K, and the tick covariances -> Eq. 38's."""
    truth, rom_of = chain
    rom = rom_of(2)
    cont = lqg.evaluate_closed_loop(truth, lqg.design_lqg(rom, feedback=CHAIN_FEEDBACK, rho=1.0, weights=W))
    periods = [1e-2, 1e-3, 1e-4]  # omega_max T = 0.18 .. 1.8e-3
    gap_y, gap_u, gap_g, gap_k = [], [], [], []
    for period in periods:
        sd = lqg.design_sampled_lqg(rom, feedback=CHAIN_FEEDBACK, rho=1.0, period_s=period, weights=W)
        cov = lqg.evaluate_sampled_loop(truth, sd)
        gap_y.append(abs(cov.sigma_y / cont.sigma_y - 1))
        gap_u.append(abs(cov.sigma_u / cont.sigma_u - 1))
        gap_g.append(_rel(sd.G_d, sd.continuous.G))
        gap_k.append(_rel(sd.filter_gain / period, sd.continuous.K_est))
    # Gains: at least first order (the O(T) offset of a sampled gain).
    assert np.all(np.diff(np.log10(gap_g)) < -0.9) and np.all(np.diff(np.log10(gap_k)) < -0.9)
    # Covariances: measured second order (gap 3.8e-4 / 7.2e-4 at 10 ms for y / u, x100 per decade);
    # assert order >= 1.5 and the 0.1 ms gap below 1e-6.
    assert np.all(np.diff(np.log10(gap_y)) < -1.5) and np.all(np.diff(np.log10(gap_u)) < -1.5)
    assert gap_y[-1] < 1e-6 and gap_u[-1] < 1e-6


def test_sampled_covariance_matches_seeded_simulation(chain):
    """Simulate exactly the implemented discrete loop, with an explicit Kalman predict/update.

    T_c = 0.1 s gives omega_max T_c = 1.8 (as the truss top mode at 1 ms), where the sampled
    covariance differs from the continuous one by several percent, so the test can tell them apart.
    R independent replicas after a burn-in of 30 slowest closed-loop time constants are independent
    batches; standard error = std(batch means) / sqrt(R).
    """
    truth, rom_of = chain
    rom, period, rho = rom_of(2), 0.1, 1.0
    sd = lqg.design_sampled_lqg(rom, feedback=CHAIN_FEEDBACK, rho=rho, period_s=period, weights=W)
    cov = lqg.evaluate_sampled_loop(truth, sd)
    cont = lqg.evaluate_closed_loop(truth, sd.continuous)
    assert cov.stable
    # Truth ZOH at T_c computed here, not by moms.discretize.
    n, nu = truth.n_states, truth.n_inputs
    blk = np.zeros((n + nu, n + nu))
    blk[:n, :n], blk[:n, n:] = truth.a, truth.b
    e = scipy.linalg.expm(blk * period)
    a_t, b_t = e[:n, :n], e[:n, n:]
    rows = list(CHAIN_FEEDBACK.rows)
    m, m_r = truth.c[rows], rom.c[rows]
    a_d, b_d, g_d, m_f = sd.rom_d.a, sd.rom_d.b, sd.G_d, sd.filter_gain
    n_rep, n_burn, n_keep = 200, int(30 / (-cov.max_real_pole * period)), 4000
    rng = np.random.default_rng(20240611)
    sw, sv = np.sqrt(W.w_intensity / period), np.sqrt(W.v_intensity / period)
    x = np.zeros((n, n_rep))
    xi = np.zeros((rom.n_states, n_rep))  # x_hat_{k|k-1}
    acc_y = np.zeros(n_rep)
    acc_u = np.zeros(n_rep)
    for k in range(n_burn + n_keep):
        z = m @ x + sv * rng.standard_normal((len(rows), n_rep))
        x_post = xi + m_f @ (z - m_r @ xi)  # measurement update
        u = g_d @ x_post
        if k >= n_burn:
            acc_y += np.sum((truth.c @ x) ** 2, axis=0)
            acc_u += np.sum(u**2, axis=0)
        w = sw * rng.standard_normal((nu, n_rep))
        x = a_t @ x + b_t @ (u + w)  # u_k + w_k held over [t_k, t_k + T_c)
        xi = a_d @ x_post + b_d @ u  # time update
    for acc, analytic, continuous in ((acc_y, cov.sigma_y, cont.sigma_y), (acc_u, cov.sigma_u, cont.sigma_u)):
        means = acc / n_keep
        se = means.std(ddof=1) / np.sqrt(n_rep)
        assert abs(means.mean() - analytic) < 3 * se
        assert abs(continuous - analytic) > 5 * se  # the test resolves the sampling effect


@pytest.mark.parametrize("q_weight, w_intensity", [(0.3, 1.0), (0.25, 0.7), (1 / 3, 3.1)])
def test_weights_that_are_not_powers_of_two_design_on_every_kernel(truss_models, q_weight, w_intensity):
    """q C^T C and B W B^T formed in floating point are symmetric to the bit only when the weight is a
    power of two and the BLAS kernel's summation order happens to be symmetric (OpenBLAS's Nehalem
    kernel is not); python-control refuses a weight asymmetric by more than eps, so the design
    symmetrizes them (``moms.lqg._symmetric``); before, these designs raised "Q must be a symmetric
    matrix" on every kernel. Continuous and sampled designs, both Riccati equations, checked by their
    residuals (the bounds of the tests above)."""
    _, _, rom_of = truss_models
    base = rom_of(12)
    # sensors read in mm/s and forces in mN: Q and B W B^T entries of order 1e6, where one ulp is above eps
    rom = StateSpace(a=base.a, b=1e3 * base.b, c=1e3 * base.c, d=base.d)
    w = lqg.LqgWeights(q_weight=q_weight, r_weight=0.01, w_intensity=w_intensity, v_intensity=0.01)
    des = lqg.design_lqg(rom, feedback=TRUSS_FEEDBACK["collocated"], rho=1.0, weights=w)
    assert des.ok, des.failure
    assert des.regulator_residual < 1e-7 and des.estimator_residual < 1e-7
    sd = lqg.design_sampled_lqg(rom, feedback=TRUSS_FEEDBACK["collocated"], rho=1.0, period_s=1e-3, weights=w)
    assert sd.ok, sd.failure
    assert sd.regulator_residual < 1e-8 and sd.estimator_residual < 1e-8
