"""Tests of ``harness.sim.closed_loop``: the MuJoCo loop against independent linear computations.

Oracles:
* Wiring (deterministic): with the same noise sequences, the MuJoCo loop equals
  the same loop on an exact linear model of what MuJoCo integrates (the RK4
  one-step map of the truth, composed over the 10 physics steps of a tick), to
  the size of the bars' geometric nonlinearity; and it equals the loop on the
  ZOH-discretized truth (``oracles.simulate_linear``) to the a-priori RK4 truncation
  error. The controller equations, the no-delay timing (u_0 uses z_0) and the
  recorded noise are checked sample by sample.
* Statistics: simulated sigma_y, sigma_u within 3 predicted standard errors
  (``moms.statistics``) of the discrete Lyapunov values
  (``moms.lqg.evaluate_sampled_loop``), with the start-from-rest bias computed
  in closed form and shown to be negligible.

Amplitude and nonlinearity. The tendon bars are linear springs along the
*current* bar direction, so the elastic force deviates from K q by a relative
O(|q| / L) (bar rotation by q_t / L, second-order stretch q_t^2 / (2 L)). At the
paper's noise level (W = 1 N^2 s) the truss moves ~2 cm (1 m bars) and this
gives ~1 % sample-by-sample deviation from the linear loop, ~10x the RK4
error. The wiring tests therefore scale both noises by AMPLITUDE_SCALE = 1e-3
(W -> 1e-6 W, V -> 1e-6 V), which scales every linear signal by 1e-3: the
displacements drop to ~2e-5 m, the nonlinearity to ~1e-5 relative, and the
integrator error (which is relative, amplitude-independent) is left exposed.
The statistical test runs at the paper's level, where the nonlinearity is far
below its standard error.
"""

from __future__ import annotations

import os
import signal
import time

import mujoco
import numpy as np
import pytest
import scipy.linalg

from harness.cancel import Cancelled, signals_cancel
from harness.sim import closed_loop
from moms import lqg, mass_stiffness, reduction, statistics
from moms.discretize import discretize_zoh
from moms.types import SecondOrderModel
from conftest import PAPER_WEIGHTS, TRUSS_FEEDBACK, exact_modes
from oracles import simulate_linear

pytestmark = [pytest.mark.numerics, pytest.mark.mujoco]

PERIOD_S = 1e-3
#: Wiring run: 250 burn-in ticks (not a multiple of the 100-tick block: the split
#: block must not change the noise sequences) + 2750 ticks = 3 s.
WIRING_BURN_IN = 250
WIRING_TICKS = 2750
WIRING_SEED = 8_675_309
#: Noise amplitude of the wiring runs (see the module docstring).
AMPLITUDE_SCALE = 1e-3
#: |generalized force error| <= NONLINEAR_FACTOR * max|q| / L_min relative: the bar
#: rotation and second-order stretch are both O(|q| / L) with O(1) coefficient
#: (measured ~0.4 x max|q| / L_min on y, at both 1e-3 and full amplitude, i.e. the
#: deviation is linear in amplitude as the O(|q| / L) argument says).
NONLINEAR_FACTOR = 2.0



def controller_of(design: lqg.SampledLqgDesign) -> closed_loop.DiscreteController:
    k = design.controller
    return closed_loop.DiscreteController(a=k.a, b=k.b, c=k.c, d=k.d, dt_s=design.period_s,
                                          feedback_rows=np.array(design.continuous.feedback_rows))


def noise_source(n_z: int, seed: int, scale: float = 1.0) -> closed_loop.NoiseSource:
    return closed_loop.NoiseSource(W=scale**2 * PAPER_WEIGHTS.w_intensity * np.eye(3),
                                   V=scale**2 * PAPER_WEIGHTS.v_intensity * np.eye(n_z),
                                   dt_s=PERIOD_S, rng=np.random.default_rng(seed))


def rk4_tick_map(a: np.ndarray, b: np.ndarray, h: float, n_sub: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact one-tick map of classical RK4 on x' = a x + b u with u held: n_sub steps of

    x <- R(h a) x + h P(h a) b u,  R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24,  P(z) = 1 + z/2 + z^2/6 + z^3/24
    (RK4's stages with a constant input). This is what MuJoCo's RK4 does on the
    linear truss (the damping callback runs at every stage), independent of any
    matrix exponential.
    """
    eye = np.eye(a.shape[0])
    z = h * a
    z2 = z @ z
    z3 = z2 @ z
    r = eye + z + z2 / 2 + z3 / 6 + z3 @ z / 24
    p = h * (eye + z / 2 + z2 / 6 + z3 / 24) @ b
    a_t, b_t = eye, np.zeros_like(b)
    for _ in range(n_sub):
        a_t, b_t = r @ a_t, r @ b_t + p
    return a_t, b_t


def concat(blocks, field):
    return np.concatenate([getattr(b, field) for b in blocks])


def rel_rms(x, ref):
    return float(np.sqrt(np.mean((x - ref) ** 2)) / np.sqrt(np.mean(ref**2)))


def rel_max(x, ref):
    return float(np.max(np.abs(x - ref)) / np.max(np.abs(ref)))


@pytest.fixture(scope="module")
def models(truth):
    truth_ss = SecondOrderModel(M=truth.M, D=truth.D, K=truth.K, B=truth.B_force, C_vel=truth.C_vel).state_space()
    modes = exact_modes(truth)
    return {"truth_ss": truth_ss, "truth_modal": lqg.to_modal_coordinates(truth_ss), "modes": modes,
            "moms": mass_stiffness.build_moms(modes), "zoh": discretize_zoh(truth_ss, PERIOD_S)}


@pytest.fixture(scope="module")
def wiring_design(models):
    """MOMS N_C = 12, collocated, rho = 0.1 (the stage's default rho): D_k != 0, so u_k depends on z_k."""
    design = lqg.design_sampled_lqg(reduction.moms_rom(models["moms"], 12).system,
                                    feedback=TRUSS_FEEDBACK["collocated"], rho=0.1, period_s=PERIOD_S,
                                    weights=PAPER_WEIGHTS)
    assert design.ok
    return design


@pytest.fixture(scope="module")
def wiring_run(plant, wiring_design):
    """The MuJoCo loop at 1e-3 of the paper's noise amplitude, 3 s, blocks as handed to on_block."""
    blocks = []
    ctrl = controller_of(wiring_design)
    done = closed_loop.simulate(plant, ctrl, noise_source(3, WIRING_SEED, AMPLITUDE_SCALE), n_ticks=WIRING_TICKS,
                                burn_in_ticks=WIRING_BURN_IN, on_block=blocks.append)
    assert done == WIRING_BURN_IN + WIRING_TICKS
    assert mujoco.get_mjcb_passive() is None  # the damping callback is removed after the run
    fields = ("t_s", "u", "w", "v", "z", "y", "xhat", "q")
    return {"blocks": blocks, "ctrl": ctrl, **{f: concat(blocks, f) for f in fields}}


@pytest.fixture(scope="module")
def linear_refs(plant, models, wiring_run):
    """The same loop, same noise draws, on the ZOH truth and on the RK4 tick map of the truth."""
    ss = models["truth_ss"]
    n_sub = round(PERIOD_S / plant.timestep_s)
    n = WIRING_BURN_IN + WIRING_TICKS
    zoh = models["zoh"]
    a_rk, b_rk = rk4_tick_map(ss.a, ss.b, plant.timestep_s, n_sub)
    ctrl = wiring_run["ctrl"]
    return {"zoh": simulate_linear(zoh.a, zoh.b, zoh.c, ctrl, noise_source(3, WIRING_SEED, AMPLITUDE_SCALE),
                                               n_ticks=n),
            "rk4": simulate_linear(a_rk, b_rk, zoh.c, ctrl, noise_source(3, WIRING_SEED, AMPLITUDE_SCALE),
                                               n_ticks=n)}


def nonlinear_tolerance(plant, q: np.ndarray) -> float:
    truss = plant.truss
    length = np.linalg.norm(truss.node_xy[truss.bars[:, 1]] - truss.node_xy[truss.bars[:, 0]], axis=1)
    return NONLINEAR_FACTOR * float(np.max(np.abs(q))) / float(length.min())


# --------------------------------------------------------------------------- wiring


def test_ticks_blocks_and_burn_in_flags(wiring_run):
    """t_k = k T_c; blocks of <= 100 ticks never straddle the burn-in boundary, which they flag."""
    t = wiring_run["t_s"]
    np.testing.assert_allclose(t, np.arange(WIRING_BURN_IN + WIRING_TICKS) * PERIOD_S, rtol=0, atol=1e-12)
    start = 0
    for b in wiring_run["blocks"]:
        n = len(b.t_s)
        assert 1 <= n <= closed_loop.DEFAULT_BLOCK_TICKS
        assert b.burn_in == (start < WIRING_BURN_IN)
        assert start >= WIRING_BURN_IN or start + n <= WIRING_BURN_IN
        start += n


def test_first_tick_uses_z0_without_delay(wiring_run):
    """From rest, y_0 = 0 and xi_0 = 0, so z_0 = v_0 and u_0 = D_k z_0 != 0.

    A one-sample-delay controller would give u_0 = 0; equality here is to rounding
    (the same matrix-vector product; rtol 1e-14).
    """
    ctrl = wiring_run["ctrl"]
    z0, u0 = wiring_run["z"][0], wiring_run["u"][0]
    assert np.all(wiring_run["y"][0] == 0) and np.all(wiring_run["xhat"][0] == 0)
    np.testing.assert_array_equal(z0, wiring_run["v"][0])
    np.testing.assert_allclose(u0, ctrl.d @ z0, rtol=1e-14)
    # u_0 is not ~0 (a delayed controller's): |D z_0| is a sizable fraction of |D| |z_0| (0.84 measured)
    assert np.linalg.norm(u0) > 0.1 * np.linalg.norm(ctrl.d, 2) * np.linalg.norm(z0)


def test_controller_equations_every_tick(wiring_run):
    """z_k = y_k[rows] + v_k, u_k = C xi_k + D z_k, xi_{k+1} = A xi_k + B z_k at every recorded tick.

    Tolerance: rounding of small matrix products, 1e-12 of each signal's scale.
    """
    r = wiring_run
    ctrl = r["ctrl"]
    np.testing.assert_allclose(r["z"], r["y"][:, ctrl.feedback_rows] + r["v"], rtol=0,
                               atol=1e-12 * np.abs(r["z"]).max())
    np.testing.assert_allclose(r["u"], r["xhat"] @ ctrl.c.T + r["z"] @ ctrl.d.T, rtol=0,
                               atol=1e-12 * np.abs(r["u"]).max())
    np.testing.assert_allclose(r["xhat"][1:], r["xhat"][:-1] @ ctrl.a.T + r["z"][:-1] @ ctrl.b.T, rtol=0,
                               atol=1e-12 * np.abs(r["xhat"]).max())


def test_recorded_noise_equals_source_draws(wiring_run):
    """w, v are the draws of the seeded source: row k of one standard-normal stream of width
    n_u + n_z, scaled by sqrt(W / T_c) and sqrt(V / T_c) (Eq. 35 sampled), whatever the
    blocking (here split at the 250-tick burn-in). Rounding only (rtol 1e-14)."""
    n = WIRING_BURN_IN + WIRING_TICKS
    e = np.random.default_rng(WIRING_SEED).standard_normal((n, 6))
    sw = AMPLITUDE_SCALE * np.sqrt(PAPER_WEIGHTS.w_intensity / PERIOD_S)
    sv = AMPLITUDE_SCALE * np.sqrt(PAPER_WEIGHTS.v_intensity / PERIOD_S)
    np.testing.assert_allclose(wiring_run["w"], sw * e[:, :3], rtol=1e-14)
    np.testing.assert_allclose(wiring_run["v"], sv * e[:, 3:], rtol=1e-14)


def test_mujoco_loop_equals_rk4_linear_loop(plant, wiring_run, linear_refs):
    """MuJoCo = the linear loop on the RK4 tick map of the truth, to the geometric nonlinearity.

    Both integrate the same equations with the same method, so what is left is
    the O(|q| / L) nonlinearity of the tendons: tolerance NONLINEAR_FACTOR *
    max|q| / L_min (~4e-5 here, max|q| ~ 2e-5 m, L_min = 1 m), on the rms and on
    the max error of y and u. A wiring error (delay, wrong sensor rows, noise
    not applied, wrong sign) would give O(1).
    """
    tol = nonlinear_tolerance(plant, wiring_run["q"])
    assert tol < 1e-4  # the scaled run really is in the linear regime
    ref = linear_refs["rk4"]
    for key in ("y", "u", "z"):
        assert rel_rms(wiring_run[key], ref[key]) <= tol, key
        assert rel_max(wiring_run[key], ref[key]) <= tol, key
    np.testing.assert_array_equal(wiring_run["w"], ref["w"])
    np.testing.assert_array_equal(wiring_run["v"], ref["v"])


def test_mujoco_loop_matches_zoh_linear_loop(plant, truth, wiring_run, linear_refs):
    """MuJoCo vs ``simulate_linear`` on the ZOH truth: within the a-priori RK4 error.

    RK4's phase error per step is (omega h)^5 / 120 (its amplitude error
    (omega h)^6 / 144 is smaller). A mode's stationary response carries noise
    of rms age 1 / (sqrt(2) zeta omega), i.e. 1 / (sqrt(2) zeta omega h) steps,
    so its relative error is (omega h)^4 / (120 sqrt(2) zeta) and the relative
    error of any output is at most that of the top mode (lower modes have
    smaller omega h). Top mode 290 Hz, omega h = 0.18, zeta = 1e-3:
    TOL_RK4 = (omega_max h)^4 / (120 zeta) = 9e-3 (sqrt(2) dropped: margin, and
    the 3 s run is 5 top-mode memories long, so it is near stationary). The
    exact RK4 tick map gives 7e-4 on y (the top mode carries little of y); that
    must be below the bound too, and MuJoCo within it plus the nonlinearity.
    (Unscaled, W = 1, the same comparison measured 9e-3 rms / 1.3e-2 max on y,
    dominated by the ~1 % nonlinearity of the module docstring.)
    """
    h = plant.timestep_s
    zeta = float(np.min(truth.zeta[truth.zeta > 0]))
    tol_rk4 = (truth.omega_rad_s.max() * h) ** 4 / (120 * zeta)
    tol = tol_rk4 + nonlinear_tolerance(plant, wiring_run["q"])
    zoh, rk4 = linear_refs["zoh"], linear_refs["rk4"]
    for key in ("y", "u"):
        assert rel_rms(rk4[key], zoh[key]) <= tol_rk4, key
        assert rel_max(rk4[key], zoh[key]) <= tol_rk4, key
        assert rel_rms(wiring_run[key], zoh[key]) <= tol, key
        assert rel_max(wiring_run[key], zoh[key]) <= tol, key
    # the ZOH loop is not trivially close: the integrator error is resolved (> rounding)
    assert rel_rms(rk4["y"], zoh["y"]) > 1e-6


def test_keyboard_interrupt_mid_block_hands_over_only_whole_blocks(plant, wiring_design, wiring_run):
    """A KeyboardInterrupt from outside ``signals_cancel`` (here SIGALRM raising it, ~0.35 s into the 3 s
    run) lands mid-block: it propagates, the block in progress is dropped, and every block handed over
    before is whole and equal to the uninterrupted run's (deterministic: same seed, same code path;
    rtol 1e-12). The damping callback is removed."""

    def alarm(signum, frame):
        raise KeyboardInterrupt("test alarm")

    ref_lengths = [len(b.t_s) for b in wiring_run["blocks"]]
    blocks = []
    old = signal.signal(signal.SIGALRM, alarm)
    try:
        signal.setitimer(signal.ITIMER_REAL, 0.35)
        with pytest.raises(KeyboardInterrupt, match="test alarm"):
            closed_loop.simulate(plant, controller_of(wiring_design),
                                 noise_source(3, WIRING_SEED, AMPLITUDE_SCALE), n_ticks=WIRING_TICKS,
                                 burn_in_ticks=WIRING_BURN_IN, on_block=blocks.append)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    assert mujoco.get_mjcb_passive() is None
    assert 0 < len(blocks) < len(ref_lengths)
    assert [len(b.t_s) for b in blocks] == ref_lengths[:len(blocks)]
    m = sum(len(b.t_s) for b in blocks)
    for key in ("t_s", "u", "w", "v", "y", "xhat", "q"):
        np.testing.assert_allclose(concat(blocks, key), wiring_run[key][:m], rtol=1e-12, atol=0, err_msg=key)


def test_real_sigint_inside_on_block_stops_the_loop_after_that_block(plant, wiring_design):
    """A real SIGINT arriving while on_block runs (sent by on_block itself, on the 3rd block, between its
    two "writes"), inside ``signals_cancel``: nothing is raised there, so the block reaches both writes (a
    recorder is never left with the block on some topics only); the loop then raises Cancelled before the
    4th block; the handler is restored when the block is left."""
    first, second = [], []

    def on_block(b):
        first.append(len(b.t_s))
        if len(first) == 3:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)  # a raising handler would raise here (next bytecode, main thread)
        second.append(len(b.t_s))

    # known handler: pytest may have been started with SIGINT ignored, which signals_cancel respects
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(Cancelled, match="SIGINT"), signals_cancel() as token:
            closed_loop.simulate(plant, controller_of(wiring_design), noise_source(3, 1, AMPLITUDE_SCALE),
                                 n_ticks=1000, block_ticks=100, on_block=on_block, cancel=token)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handler restored
    finally:
        signal.signal(signal.SIGINT, old)
    assert first == second == [100, 100, 100]
    assert mujoco.get_mjcb_passive() is None


# --------------------------------------------------------------------------- statistics


def transient_shortfall(phi: np.ndarray, x_inf: np.ndarray, h: np.ndarray, burn_in: int, n: int) -> float:
    """E[stationary S] - E[S_N] for a loop started at rest, averaged over ticks burn_in .. burn_in + n - 1.

    From rest X_k = X - phi^k X phi^kT, so the shortfall is
    (1/n) tr(h phi^B (Y - phi^n Y phi^nT) phi^BT h^T) with Y = phi Y phi^T + X (closed form).
    """
    y = scipy.linalg.solve_discrete_lyapunov(phi, x_inf)
    pn = np.linalg.matrix_power(phi, n)
    pb = np.linalg.matrix_power(phi, burn_in)
    s = pb @ (y - pn @ y @ pn.T) @ pb.T
    return float(np.trace(h @ s @ h.T)) / n


def loop_predictions(models, design):
    """Sampled-loop Lyapunov covariances, predicted SE objects and the pieces for the transient."""
    loop = lqg.assemble_sampled_loop(models["truth_modal"], design)
    samp = lqg.evaluate_sampled_loop(models["truth_modal"], design)
    n_z = len(design.continuous.feedback_rows)
    e = np.diag(np.r_[np.full(3, PAPER_WEIGHTS.w_intensity), np.full(n_z, PAPER_WEIGHTS.v_intensity)]) / PERIOD_S
    pred = {"sigma_y": statistics.trace_estimator_variance(loop.a, loop.b, loop.c[:6], loop.d[:6], e),
            "sigma_u": statistics.trace_estimator_variance(loop.a, loop.b, loop.c[6:], loop.d[6:], e)}
    x_inf = scipy.linalg.solve_discrete_lyapunov(loop.a, loop.b @ e @ loop.b.T)
    return loop, samp, pred, x_inf


def check_within_3se(models, design, y, u, burn_in):
    """|S_N - analytic| <= 3 predicted SE for sigma_y and sigma_u; the start-from-rest bias < 0.3 SE."""
    loop, samp, pred, x_inf = loop_predictions(models, design)
    n = y.shape[0] - burn_in
    out = {}
    for q, data, rows, analytic in (("sigma_y", y, slice(0, 6), samp.sigma_y), ("sigma_u", u, slice(6, None),
                                                                                 samp.sigma_u)):
        se = pred[q].standard_error(n)
        bias = transient_shortfall(loop.a, x_inf, loop.c[rows], burn_in, n)
        assert 0 <= bias <= 0.3 * se, (q, bias, se)  # burn-in long enough: bias negligible vs 3 SE
        sim = float(np.mean(np.sum(data[burn_in:] ** 2, axis=1)))
        assert abs(sim - analytic) <= 3 * se, (q, sim, analytic, se)
        out[q] = (sim, analytic, se)
    return out


def test_linear_loop_statistics_match_sampled_lyapunov(models, wiring_design):
    """``simulate_linear`` (ZOH truth, the stage's design, W = 1) over 200 s: within 3 predicted SE.

    The predicted SE (``moms.statistics``, asymptotic in N) is used rather than
    batch means: the loop's slowest pole has |lambda| = 0.99986 (time constant
    7 s), and batches shorter than a few correlation times are positively
    correlated, so the spread of batch means underestimates the error of their
    average (the lag-sum terms between batches are dropped). For finite N the
    exact variance carries Bartlett weights 1 - l/N < 1, so the asymptotic SE is
    conservative. Rel. SE here ~2.4 % (sigma_y), 1.2 % (sigma_u).
    """
    burn, n = 2000, 200_000
    zoh = models["zoh"]
    out = simulate_linear(zoh.a, zoh.b, zoh.c, controller_of(wiring_design), noise_source(3, 4242),
                                      n_ticks=burn + n)
    res = check_within_3se(models, wiring_design, out["y"], out["u"], burn)
    assert res["sigma_y"][2] / res["sigma_y"][1] < 0.03  # the test has power: 3 SE < 9 % of sigma_y


def test_mujoco_loop_statistics_match_sampled_lyapunov(plant, models):
    """MuJoCo at the paper's noise level (W = 1, V = 0.01), 8 s after a 1 s burn-in: within 3 predicted SE.

    Design with a short correlation time so a short run has power: MOMS N_C = 12,
    hybrid feedback, rho = 1e-3 (heavily damped; correlation_samples ~150 for
    sigma_y, ~1 for sigma_u, which is dominated by the white D_k v_k). Predicted
    rel. SE ~8 % on sigma_y; the ~1 % geometric nonlinearity is far below it.
    """
    design = lqg.design_sampled_lqg(reduction.moms_rom(models["moms"], 12).system, feedback=TRUSS_FEEDBACK["hybrid"],
                                    rho=1e-3, period_s=PERIOD_S, weights=PAPER_WEIGHTS)
    assert design.ok
    burn, n = 1000, 8000
    blocks = []
    closed_loop.simulate(plant, controller_of(design), noise_source(6, 777), n_ticks=n, burn_in_ticks=burn,
                         on_block=blocks.append)
    res = check_within_3se(models, design, concat(blocks, "y"), concat(blocks, "u"), burn)
    assert res["sigma_y"][2] / res["sigma_y"][1] < 0.1  # 3 SE < 30 % of sigma_y
