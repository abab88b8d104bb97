"""The one-tick computational delay (``moms.delay``): analysis, simulation, the delay-aware design.

Oracles:
* Independent construction: the delayed loop built the other way round, by augmenting the *plant*
  with the held input (state [x; h; xi], written out here from the timing definition), solved with
  python-control's ``dlyap`` (SLICOT), gives the covariances of
  ``evaluate_sampled_loop(with_delay(design))`` to 1e-9 (two Lyapunov solvers on a loop of spectral
  radius 0.998: each is accurate to ~1e-12 relative; 1e-9 leaves room for the conditioning).
* Long linear simulation: the hand-built delayed and undelayed loops stepped on the same noise
  for ``N_TICKS`` ticks after a burn-in; sigma_y, sigma_u of the delayed loop within 3 exact
  standard errors (``moms.statistics``, finite-length) of the analysis, and the paired difference
  delayed - undelayed within 3 exact SE of its analytic value, whose SE is small enough that the
  undelayed analysis would be rejected for sigma_u (``test_paired_check_can_see_the_delay``).
* The delay-aware design: its gain is the limit of the LQR of the plant augmented with the held
  input as the weight on the new input goes to 0 (error proportional to that weight, measured
  ~1e-6 at eps = 1e-6); with the delay its applied feedthrough is exactly 0; and its sampled cost
  with the delay is below the delay-free design's run with the delay, for every rho tried.
"""

from __future__ import annotations

import control as ct
import numpy as np
import pytest
import scipy.linalg

from conftest import PAPER_WEIGHTS, hand_state_space
from harness.sim.truss import TrussSpec, build_truss
from moms import delay, lqg, statistics
from moms.discretize import discretize_zoh
from moms.types import StateSpace

#: A small, 1 %-damped truss: slowest closed-loop time constant 0.42 s, so 200 s is ~480 of them.
SMALL = TrussSpec(n_bays=3, actuators=(("t3", "z"), ("b2", "z")), extra_sensors=(("b3", "x"), ("t2", "z")))
ZETA = 0.01
PERIOD_S = 1e-3
#: Aggressive enough that the delay matters: with the delay sigma_u is 0.26 % higher, 26 paired SE at
#: N_TICKS (sigma_y 0.51 %, but only 2.2 paired SE: its check has less power).
RHO = 0.01
N_TICKS = 200_000
BURN_TICKS = 5_000  # 12 slowest time constants: the start's bias is e^-24 of the variance
SEED = 20261220


@pytest.fixture(scope="module")
def small():
    t = build_truss(SMALL)
    a, b, c = hand_state_space(t, zeta=ZETA)
    truth = lqg.to_modal_coordinates(StateSpace(a=a, b=b, c=c, d=np.zeros((c.shape[0], b.shape[1]))))
    fb = lqg.feedback_sets(t.collocated_rows, c.shape[0])["collocated"]
    design = lqg.design_sampled_lqg(truth, feedback=fb, rho=RHO, period_s=PERIOD_S, weights=PAPER_WEIGHTS)
    assert design.ok
    return truth, design


def plant_augmented_loop(truth: StateSpace, design, *, delayed: bool) -> StateSpace:
    """The loop from the timing definition: x+ = Ad x + Bd (h + w), h+ = u(z), xi+ = Ak xi + Bk z.

    Outputs [y; applied u]; without the delay the applied u is C_k xi + D_k z (no h state).
    """
    td = discretize_zoh(truth, design.period_s)
    m = td.c[list(design.continuous.feedback_rows)]
    k = design.controller
    n, n_c, n_u, n_y, n_z = td.n_states, k.n_states, td.n_inputs, td.n_outputs, m.shape[0]
    zero = np.zeros
    if not delayed:  # u = C_k xi + D_k (M x + v)
        a = np.block([[td.a + td.b @ k.d @ m, td.b @ k.c], [k.b @ m, k.a]])
        b = np.block([[td.b, td.b @ k.d], [zero((n_c, n_u)), k.b]])
        c = np.block([[td.c, zero((n_y, n_c))], [k.d @ m, k.c]])
        d = np.block([[zero((n_y, n_u + n_z))], [zero((n_u, n_u)), k.d]])
        return StateSpace(a=a, b=b, c=c, d=d, dt_s=design.period_s)
    a = np.block([[td.a, td.b, zero((n, n_c))],                 # x+ = Ad x + Bd h (+ Bd w)
                  [k.d @ m, zero((n_u, n_u)), k.c],             # h+ = C_k xi + D_k (M x + v)
                  [k.b @ m, zero((n_c, n_u)), k.a]])            # xi+ = A_k xi + B_k (M x + v)
    b = np.block([[td.b, zero((n, n_z))], [zero((n_u, n_u)), k.d], [zero((n_c, n_u)), k.b]])
    c = np.block([[td.c, zero((n_y, n_u + n_c))], [zero((n_u, n)), np.eye(n_u), zero((n_u, n_c))]])
    return StateSpace(a=a, b=b, c=c, d=zero((n_y + n_u, n_u + n_z)), dt_s=design.period_s)


def noise_cov(design) -> np.ndarray:
    w = design.continuous.weights
    n_u, n_z = design.rom_d.n_inputs, len(design.continuous.feedback_rows)
    return scipy.linalg.block_diag(w.w_intensity * np.eye(n_u), w.v_intensity * np.eye(n_z)) / design.period_s


def test_delayed_controller_shapes_and_ticks(small):
    _, design = small
    k = design.controller
    assert delay.delayed_controller(k, ticks=0) is k and delay.with_delay(design, ticks=0) is design
    kd = delay.delayed_controller(k, ticks=1)
    n_c, n_u = k.n_states, k.c.shape[0]
    assert kd.a.shape == (n_c + n_u, n_c + n_u) and not kd.d.any()
    np.testing.assert_array_equal(kd.c, np.hstack([np.zeros((n_u, n_c)), np.eye(n_u)]))
    for bad in (2, -1, 1.0, True):
        with pytest.raises(ValueError, match="delay ticks"):
            delay.delayed_controller(k, ticks=bad)


@pytest.mark.parametrize("aware", [False, True], ids=["delay-free design", "delay-aware design"])
def test_delayed_covariance_equals_the_plant_augmented_construction(small, aware):
    truth, design = small
    design = delay.delay_aware_design(design) if aware else design
    ev = lqg.evaluate_sampled_loop(truth, delay.with_delay(design, ticks=1))
    loop = plant_augmented_loop(truth, design, delayed=True)
    e = noise_cov(design)
    q = loop.b @ e @ loop.b.T
    x = ct.dlyap(loop.a, 0.5 * (q + q.T))
    cov = loop.c @ x @ loop.c.T + loop.d @ e @ loop.d.T
    n_y = truth.n_outputs
    np.testing.assert_allclose(ev.Y, cov[:n_y, :n_y], rtol=1e-9, atol=1e-9 * np.abs(ev.Y).max())
    np.testing.assert_allclose(ev.U, cov[n_y:, n_y:], rtol=1e-9, atol=1e-9 * np.abs(ev.U).max())
    assert ev.sigma_y == pytest.approx(np.trace(cov[:n_y, :n_y]), rel=1e-9)


def paired_prediction(loop_1: StateSpace, loop_0: StateSpace, e: np.ndarray, rows: slice,
                      weight_sign: float) -> statistics.TraceEstimatorVariance:
    """The exact statistics of |s1|^2 + sign |s0|^2 for two loops driven by the same noise."""
    phi = scipy.linalg.block_diag(loop_1.a, loop_0.a)
    gamma = np.vstack([loop_1.b, loop_0.b])
    h = scipy.linalg.block_diag(loop_1.c[rows], loop_0.c[rows])
    j = np.vstack([loop_1.d[rows], loop_0.d[rows]])
    n = loop_1.c[rows].shape[0]
    weight = np.diag(np.r_[np.ones(n), np.full(n, weight_sign)])
    return statistics.trace_estimator_variance(phi, gamma, h, j, e, weight=weight)


@pytest.fixture(scope="module")
def long_run(small):
    """(sigma averages of the delayed and undelayed hand-built loops on the same noise, loops, e)."""
    truth, design = small
    loops = [plant_augmented_loop(truth, design, delayed=d) for d in (True, False)]
    e = noise_cov(design)
    phi = scipy.linalg.block_diag(*(lp.a for lp in loops))
    gamma = np.vstack([lp.b for lp in loops])
    rng = np.random.default_rng(SEED)
    drive = (rng.standard_normal((BURN_TICKS + N_TICKS, e.shape[0])) @ np.linalg.cholesky(e).T)
    forced = drive @ gamma.T
    s = np.zeros(phi.shape[0])
    states = np.empty((N_TICKS, s.size))
    for k in range(BURN_TICKS + N_TICKS):
        if k >= BURN_TICKS:
            states[k - BURN_TICKS] = s
        s = phi @ s + forced[k]
    n1 = loops[0].a.shape[0]
    ev = drive[BURN_TICKS:]
    outs = [states[:, :n1] @ loops[0].c.T + ev @ loops[0].d.T, states[:, n1:] @ loops[1].c.T + ev @ loops[1].d.T]
    return outs, loops, e


@pytest.mark.parametrize("quantity", ["sigma_y", "sigma_u"])
def test_long_simulation_with_the_delay_agrees_with_the_analysis(small, long_run, quantity):
    truth, design = small
    (out_1, out_0), (loop_1, loop_0), e = long_run
    n_y = truth.n_outputs
    rows = slice(0, n_y) if quantity == "sigma_y" else slice(n_y, None)
    analytic_1 = getattr(lqg.evaluate_sampled_loop(truth, delay.with_delay(design, ticks=1)), quantity)
    analytic_0 = getattr(lqg.evaluate_sampled_loop(truth, design), quantity)
    sim_1 = float((out_1[:, rows] ** 2).sum(axis=1).mean())
    sim_0 = float((out_0[:, rows] ** 2).sum(axis=1).mean())
    se_1 = statistics.trace_estimator_variance(loop_1.a, loop_1.b, loop_1.c[rows], loop_1.d[rows], e
                                               ).finite_standard_error(N_TICKS)
    assert abs(sim_1 - analytic_1) <= 3 * se_1, f"{quantity}: {sim_1} vs {analytic_1} ± {se_1}"
    diff_se = paired_prediction(loop_1, loop_0, e, rows, -1.0).finite_standard_error(N_TICKS)
    assert abs((sim_1 - sim_0) - (analytic_1 - analytic_0)) <= 3 * diff_se


@pytest.mark.parametrize("quantity", ["sigma_u"])
def test_paired_check_can_see_the_delay(small, long_run, quantity):
    """Power: the paired check would reject the delay-free analysis of sigma_u (by more than 6 SE).

    (For sigma_y the delay's effect is 2.2 paired SE here: that check would detect an analysis error
    of 3 SE = 0.7 % of the delay's effect on sigma_y only; the plain check 3 SE = 9.6 % of sigma_y.)"""
    truth, design = small
    (_, _), (loop_1, loop_0), e = long_run
    n_y = truth.n_outputs
    rows = slice(0, n_y) if quantity == "sigma_y" else slice(n_y, None)
    delta = (getattr(lqg.evaluate_sampled_loop(truth, delay.with_delay(design, ticks=1)), quantity)
             - getattr(lqg.evaluate_sampled_loop(truth, design), quantity))
    diff_se = paired_prediction(loop_1, loop_0, e, rows, -1.0).finite_standard_error(N_TICKS)
    assert abs(delta) > 6 * diff_se, f"{quantity}: delay effect {delta:.3g}, paired SE {diff_se:.3g}"


def test_delay_aware_gain_is_the_augmented_lqr_limit(small):
    _, design = small
    rd, s = design.rom_d, design.cost_weights_d
    n, n_u = rd.n_states, rd.n_inputs
    a_aug = np.block([[rd.a, rd.b], [np.zeros((n_u, n + n_u))]])
    b_aug = np.vstack([np.zeros((n, n_u)), np.eye(n_u)])
    target = design.G_d @ np.hstack([rd.a, rd.b])  # u_k = G_d x_hat_{k+1|k}
    for eps in (1e-6, 1e-9):
        k_aug, _, _ = ct.dlqr(a_aug, b_aug, s, eps * s[n:, n:])
        assert np.abs(-k_aug - target).max() <= 10 * eps * np.abs(target).max()
    aware = delay.delay_aware_design(design)
    np.testing.assert_allclose(aware.controller.c, target @ scipy.linalg.block_diag(
        np.eye(n) - design.filter_gain @ rd.c[list(design.continuous.feedback_rows)], np.eye(n_u)), rtol=1e-12,
        atol=1e-12 * np.abs(target).max())


@pytest.mark.parametrize("rho", [0.01, 0.1, 1.0])
def test_delay_aware_design_beats_the_delay_free_one_with_the_delay(small, rho):
    truth, _ = small
    fb = lqg.FeedbackSet(name="collocated", rows=(0, 1))
    base = lqg.design_sampled_lqg(truth, feedback=fb, rho=rho, period_s=PERIOD_S, weights=PAPER_WEIGHTS)
    aware = delay.delay_aware_design(base)
    w = PAPER_WEIGHTS

    def cost(design) -> float:
        ev = lqg.evaluate_sampled_loop(truth, delay.with_delay(design, ticks=1))
        return w.q_weight * ev.sigma_y + rho**2 * w.r_weight * ev.sigma_u

    assert cost(aware) < cost(base)
    assert not delay.with_delay(aware, ticks=1).controller.d.any()  # prediction estimator: D = 0


@pytest.mark.parametrize("overrides, words", [({"delay_ticks": 2}, "must be 0 or 1"),
                                              ({"delay_aware_design": True}, "needs closed_loop.delay_ticks = 1")])
def test_delay_config_is_checked(overrides, words):
    from harness.config import ConfigError, config_from_dict

    with pytest.raises(ConfigError, match=words):
        config_from_dict({"closed_loop": overrides})
