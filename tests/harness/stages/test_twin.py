"""Tests of the closed-loop stage's linear twin, paired differences and stationary start.

Oracles:
* The twin (``harness.sim.closed_loop.LinearTwin``) fed block by block equals an
  independent recursion of the same discrete loop (``scipy.signal.dlsim`` of
  ``plan.loop``) on the same noise, from the same initial state, to 1e-12.
* MuJoCo started from ``plan.physical_state`` of a loop state begins where the twin
  begins: y_0 and u_0 agree to rounding (so the modal -> [q; q'] transform is the
  one of ``lqg.to_modal_coordinates``), and the two stay within the truss's
  nonlinearity (~1 % sample by sample at the paper's W) for the first 0.3 s.
* Stationary start: over 100 seeded replicas the mean of the first batch (7 s, the
  default plan's) of |y|^2 and |u|^2 is within 3 standard errors (of the replica
  mean) of the analytic sampled-loop value; from rest the same mean is far below
  it (the negative control: the test can see a transient).
* Paired difference: 100 seeded replicas of the twin against a perturbed linear loop
  (stiffness x (1 + 1e-4): ~1-2 % sample-by-sample difference, like MuJoCo's), each
  sized by the stage's automatic rule (10 slowest time constants in 30 batches). The
  stand-in is linear, so its difference |y_a|^2 - |y_b|^2 has exact statistics too (the
  two loops stacked, weight diag(I, -I)): the replicas' spread of the differences and of
  the plain twin estimate match their exact variances, the raw batch-means SE^2 its exact
  expectation, and the stage's corrected ``difference_se`` the spread within the exact
  error of its correction. The truss is 1 % damped here so that a replica is 9 s (tau =
  0.9 s) instead of the default case's 70 s (tau = 7 s): the length rule is in units of tau.

Statistical tolerances. With R replicas of a Gaussian difference, the sample variance
s^2 of the R differences satisfies (R - 1) s^2 / sigma^2 ~ chi^2(R - 1); the test
requires s^2 / sigma^2 inside the two-sided 99.9 % chi-square interval
[chi2(0.0005, R-1), chi2(0.9995, R-1)] / (R - 1) ([0.61, 1.48] for R = 100), sigma^2
exact; against the corrected SE^2 the interval is widened by the exact ratio of the
twin's batch-means kappa to the stand-in difference's (``harness.stages.closed_loop``).
mean(SE^2) over the replicas is compared with its expectation within 3 of its own
standard error (the replicas' spread of SE^2 over sqrt(R)).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.linalg
import scipy.signal
import scipy.stats

from harness.config import config_from_dict, parse_case, rng_for
from harness.sim import closed_loop as sim
from harness.stages import closed_loop as stage
from harness.stages.closed_loop_pair import BatchStats
from harness.stages.closed_loop_rows import batch_kappa
from harness.stages.identify import IdentifiedModel
from harness.stages.plant import plant as plant_stage
from moms import lqg, mass_stiffness, statistics
from moms.types import StateSpace
from conftest import exact_modes

pytestmark = [pytest.mark.numerics, pytest.mark.mujoco]

CASE = "MOMS:12:collocated"
#: Replicas of the paired-difference test and of the start tests.
N_REPLICAS_DIFFERENCE = 100
N_REPLICAS_START = 100
#: Two-sided probability outside the accepted chi-square interval.
CHI2_ALPHA = 1e-3
#: Relative stiffness perturbation of the stand-in for MuJoCo in the paired-difference test.
STIFFNESS_PERTURBATION = 1e-4
#: Damping of the fast truss of the paired-difference test (tau = 0.9 s instead of 7 s).
FAST_ZETA = 0.01
#: MuJoCo vs twin over the first ticks: the geometric nonlinearity is ~1 % rms of y (measured
#: 1.1 % over 20 s at the paper's W); 3 % leaves room for a short window's fluctuation.
NONLINEAR_RMS_FRACTION = 0.03
MUJOCO_TICKS = 300
#: The short first window of the stationary-start test, ticks (0.5 s).
SHORT_WINDOW_TICKS = 500


def make_case(overrides: dict):
    """(config, plant result, plan) for CASE on the exact modes (what a perfect identification gives)."""
    cfg = config_from_dict(overrides)
    p = plant_stage(cfg)
    modes = exact_modes(p.truth)
    model = IdentifiedModel(modes=modes, msv=None, moms=mass_stiffness.build_moms(modes))
    truth_modal = lqg.to_modal_coordinates(p.truth.second_order.state_space())
    plan = stage.plan_case(parse_case(CASE), model, p, cfg.closed_loop, cfg.control, truth_modal=truth_modal)
    assert isinstance(plan, stage.CasePlan)
    return cfg, p, plan


@pytest.fixture(scope="module")
def default_case():
    return make_case({"seed": 4711})


@pytest.fixture(scope="module")
def fast_case():
    return make_case({"seed": 4712, "physics": {"zeta": FAST_ZETA}, "closed_loop": {"target_rel_se": 0.2}})


def noise_source(plan: stage.CasePlan, rng: np.random.Generator) -> sim.NoiseSource:
    w = plan.design.continuous.weights
    n_z = len(plan.feedback_rows)
    return sim.NoiseSource(W=w.w_intensity * np.eye(3), V=w.v_intensity * np.eye(n_z), dt_s=plan.period_s, rng=rng)


def twin_run(loop: StateSpace, s0: np.ndarray | None, noise: sim.NoiseSource, n_ticks: int, *,
             block_ticks: int = sim.DEFAULT_BLOCK_TICKS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(y, u, e) of a LinearTwin run of ``n_ticks`` in blocks of ``block_ticks``."""
    twin = sim.LinearTwin(loop, n_y=6, s0=s0)
    ys, us, es = [], [], []
    for start in range(0, n_ticks, block_ticks):
        w, v = noise.draw(min(block_ticks, n_ticks - start))
        y, u = twin.step(w, v)
        ys.append(y)
        us.append(u)
        es.append(np.hstack([w, v]))
    return np.vstack(ys), np.vstack(us), np.vstack(es)


def test_twin_equals_an_independent_recursion(default_case):
    """Twin outputs = dlsim of plan.loop on the same e_k = [w_k; v_k] from the same s0, to 1e-12 of
    max |output|; block sizes (37, 100, 63, ...) do not matter; from rest too."""
    _, _, plan = default_case
    rng = np.random.default_rng(1)
    for s0 in (plan.initial_state(rng), None):
        noise = noise_source(plan, np.random.default_rng(2))
        twin = sim.LinearTwin(plan.loop, n_y=6, s0=s0)
        outs, es = [], []
        for n in (37, 100, 63, 100, 100, 1, 99, 500):
            w, v = noise.draw(n)
            outs.append(np.hstack(twin.step(w, v)))
            es.append(np.hstack([w, v]))
        got, e = np.vstack(outs), np.vstack(es)
        x0 = np.zeros(plan.loop.n_states) if s0 is None else s0
        loop = plan.loop
        _, want, states = scipy.signal.dlsim((loop.a, loop.b, loop.c, loop.d, plan.period_s), e, x0=x0)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.abs(want).max())
        next_state = loop.a @ states[-1] + loop.b @ e[-1]
        np.testing.assert_allclose(twin.state, next_state, rtol=0, atol=1e-12 * np.abs(states).max())


def test_mujoco_starts_where_the_twin_starts(default_case):
    """MuJoCo from plan.physical_state(s0): y_0, u_0 and xi_0 equal the twin's (rounding: 1e-12),
    and over 0.3 s the two differ by no more than the truss's nonlinearity."""
    _, p, plan = default_case
    s0 = plan.initial_state(np.random.default_rng(3))
    q0, v0, xi0 = plan.physical_state(s0)
    noise = noise_source(plan, np.random.default_rng(4))
    twin = sim.LinearTwin(plan.loop, n_y=6, s0=s0)
    blocks, twin_out = [], []

    def on_block(b):
        blocks.append(b)
        twin_out.append(twin.step(b.w, b.v))

    sim.simulate(p.mujoco_plant, plan.controller, noise, n_ticks=MUJOCO_TICKS, on_block=on_block, q0=q0, v0=v0, xi0=xi0)
    y, u = np.vstack([b.y for b in blocks]), np.vstack([b.u for b in blocks])
    y_t, u_t = np.vstack([o[0] for o in twin_out]), np.vstack([o[1] for o in twin_out])
    np.testing.assert_array_equal(blocks[0].xhat[0], xi0)
    np.testing.assert_allclose(blocks[0].q[0], q0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(y[0], y_t[0], rtol=0, atol=1e-12 * np.abs(y[0]).max())
    np.testing.assert_allclose(u[0], u_t[0], rtol=0, atol=1e-12 * np.abs(u[0]).max())
    rms = np.sqrt(np.mean(y_t**2))
    assert np.sqrt(np.mean((y - y_t) ** 2)) < NONLINEAR_RMS_FRACTION * rms
    assert np.sqrt(np.mean((u - u_t) ** 2)) < NONLINEAR_RMS_FRACTION * np.sqrt(np.mean(u_t**2))


def first_window_means(plan: stage.CasePlan, *, stationary: bool, n_ticks: int) -> np.ndarray:
    """(N_REPLICAS_START, 2 windows, 2): mean |y|^2 and |u|^2 over the first SHORT_WINDOW_TICKS and the
    first ``n_ticks`` of each replica."""
    out = []
    for r in range(N_REPLICAS_START):
        rng = np.random.default_rng([5, r])
        s0 = statistics.stationary_draw(plan.sampled.X, rng) if stationary else None
        y, u, _ = twin_run(plan.loop, s0, noise_source(plan, rng), n_ticks)
        sq = np.c_[np.sum(y**2, axis=1), np.sum(u**2, axis=1)]
        out.append([sq[:SHORT_WINDOW_TICKS].mean(axis=0), sq.mean(axis=0)])
    return np.array(out)


def test_stationary_start_has_no_transient_bias(default_case):
    """The first 0.5 s and the first batch of the default plan (7 s): from the stationary draw their
    means over 100 replicas are within 3 SE of (b) for sigma_y and sigma_u. Control: from rest the
    same means are more than 3 SE below (b) (sigma_u's transient is short: its 7 s mean is not)."""
    cfg, _, plan = default_case
    n_first = plan.n_ticks // cfg.closed_loop.n_batches
    assert plan.burn_ticks == 0 and plan.start == stage.START_STATIONARY
    analytic = np.array([plan.sampled.sigma_y, plan.sampled.sigma_u])
    for stationary in (True, False):
        m = first_window_means(plan, stationary=stationary, n_ticks=n_first)
        z = (m.mean(axis=0) - analytic) / (m.std(axis=0, ddof=1) / np.sqrt(len(m)))  # (window, quantity)
        if stationary:
            assert np.all(np.abs(z) <= 3), z
        else:
            assert np.all(z[0] < -3) and z[1, 0] < -3, z


def perturbed_loop(p, plan: stage.CasePlan) -> tuple[StateSpace, lqg.SampledLoopCovariance]:
    """The case's loop around the truth with K x (1 + STIFFNESS_PERTURBATION), in the twin's coordinates."""
    so = p.truth.second_order
    ss = dataclasses.replace(so, K=so.K * (1 + STIFFNESS_PERTURBATION)).state_space()
    t = plan.modal_to_physical
    t_inv = np.linalg.inv(t)
    truth = StateSpace(a=t_inv @ ss.a @ t, b=t_inv @ ss.b, c=ss.c @ t, d=ss.d)
    return lqg.assemble_sampled_loop(truth, plan.design), lqg.evaluate_sampled_loop(truth, plan.design)


def stand_in_difference(plan: stage.CasePlan, loop2: StateSpace) -> list[statistics.TraceEstimatorVariance]:
    """Exact statistics of the stand-in's paired difference |y_a|^2 - |y_b|^2 (then |u_a|^2 - |u_b|^2):
    the two loops stacked on the same e_k, weight S = diag(I, -I) (``trace_estimator_variance``)."""
    loop = plan.loop
    w = plan.design.continuous.weights
    e = np.diag(np.r_[np.full(3, w.w_intensity), np.full(len(plan.feedback_rows), w.v_intensity)]) / plan.period_s
    phi, gamma = scipy.linalg.block_diag(loop2.a, loop.a), np.vstack([loop2.b, loop.b])
    out = []
    for sl in (slice(0, 6), slice(6, None)):
        k = loop.c[sl].shape[0]
        out.append(statistics.trace_estimator_variance(
            phi, gamma, scipy.linalg.block_diag(loop2.c[sl], loop.c[sl]), np.vstack([loop2.d[sl], loop.d[sl]]), e,
            weight=np.diag(np.r_[np.ones(k), -np.ones(k)])))
    return out


def stationary_pair_replicas(plan: stage.CasePlan, loop2: StateSpace, n_replicas: int, n_b: int,
                             batch: int) -> tuple[np.ndarray, np.ndarray]:
    """(replicas, batch, 2) batch means of |y|^2, |u|^2 of the stand-in (a) and the twin (b), the pair
    started from a draw of its *joint* stationary distribution (so the difference is stationary from
    tick 0), all replicas stepped at once (vectorized over replicas)."""
    loop = plan.loop
    w = plan.design.continuous.weights
    n_z = len(plan.feedback_rows)
    e_cov = np.diag(np.r_[np.full(3, w.w_intensity), np.full(n_z, w.v_intensity)]) / plan.period_s
    phi, gamma = scipy.linalg.block_diag(loop2.a, loop.a), np.vstack([loop2.b, loop.b])
    x = scipy.linalg.solve_discrete_lyapunov(phi, gamma @ e_cov @ gamma.T)
    rng = np.random.default_rng(8)
    s = np.array([statistics.stationary_draw(x, rng) for _ in range(n_replicas)])  # (R, 2 n_s)
    n_s = loop.a.shape[0]
    le = np.sqrt(np.diag(e_cov))
    out = np.zeros((2, n_replicas, n_b, 2))
    for k in range(n_b * batch):
        e = rng.standard_normal((n_replicas, le.size)) * le
        for i, lp in enumerate((loop2, loop)):
            si = s[:, i * n_s:(i + 1) * n_s]
            o = si @ lp.c.T + e @ lp.d.T
            out[i, :, k // batch] += np.c_[np.sum(o[:, :6] ** 2, axis=1), np.sum(o[:, 6:] ** 2, axis=1)]
        s = np.hstack([s[:, :n_s] @ loop2.a.T + e @ loop2.b.T, s[:, n_s:] @ loop.a.T + e @ loop.b.T])
    return out[0] / batch, out[1] / batch


def test_difference_statistics_are_exact_for_a_stationary_linear_pair(fast_case):
    """The formulas behind the stage's SEs, on a case where they are exact: 100 replicas of the stand-in
    and the twin from their joint stationary distribution, 30 batches of the fast plan's length: the
    replicas' spread of the twin's plain estimate and of the difference match the exact finite-length
    variances (chi-square 99.9 %), and the mean raw batch-means SE^2 of the difference its exact
    expectation ``batch_means_variance`` (3 SE of the mean over the replicas)."""
    cfg, p, plan = fast_case
    n_b = cfg.closed_loop.n_batches
    batch = plan.n_ticks // n_b
    loop2, _ = perturbed_loop(p, plan)
    exact_d = stand_in_difference(plan, loop2)
    a, b = stationary_pair_replicas(plan, loop2, N_REPLICAS_DIFFERENCE, n_b, batch)
    d = a - b
    r, n = N_REPLICAS_DIFFERENCE, n_b * batch
    lo, hi = scipy.stats.chi2.ppf([CHI2_ALPHA / 2, 1 - CHI2_ALPHA / 2], r - 1) / (r - 1)
    for series, preds in ((b, (plan.predicted_y, plan.predicted_u)), (d, exact_d)):
        ratio = series.mean(axis=1).var(axis=0, ddof=1) / np.array([q.variance_of_mean(n) for q in preds])
        assert np.all((lo <= ratio) & (ratio <= hi)), ratio
    se2 = d.var(axis=1, ddof=1) / n_b  # (R, 2)
    want = np.array([q.batch_means_variance(n_b, batch) for q in exact_d])
    assert np.all(np.abs(se2.mean(axis=0) - want) <= 3 * se2.std(axis=0, ddof=1) / np.sqrt(r)), (se2.mean(0), want)


def test_difference_se_agrees_with_replica_spread(fast_case):
    """The stage's situation: 100 replicas of (perturbed loop - twin) on the same noise from the *same*
    stationary draw of the twin (as MuJoCo and the twin start), each the stage's automatic length in the
    stage's batches (``BatchStats``, then the stage's correction raw / sqrt(kappa of the twin's own
    series)): the corrected ``difference_se`` matches the replicas' spread of the differences within
    the chi-square interval widened by the exact mismatch of the twin's kappa and the stand-in
    difference's (computed, not measured); the plain twin estimate's spread matches
    ``predicted_std_error`` (chi-square); the differences' mean is the analytic difference of the
    two loops' sigma (3 SE). The difference starts at 0 here, so its first tau is quieter than the
    stationary formula (measured spread / stationary variance: 0.82 for sigma_y): the corrected SE
    sees the same quiet batches."""
    cfg, p, plan = fast_case
    n_b = cfg.closed_loop.n_batches
    batch = plan.n_ticks // n_b
    assert n_b >= 30
    assert plan.n_ticks * plan.period_s >= stage.MIN_RUN_TIME_CONSTANTS * plan.slowest_time_constant_s - n_b * plan.period_s
    loop2, samp2 = perturbed_loop(p, plan)
    exact_d = stand_in_difference(plan, loop2)
    twin_pred = (plan.predicted_y, plan.predicted_u)
    kappa_twin = np.array([batch_kappa(q, n_b, batch) for q in twin_pred])
    kappa_diff = np.array([batch_kappa(q, n_b, batch) for q in exact_d])
    diff, se, plain = [], [], []
    for r in range(N_REPLICAS_DIFFERENCE):
        rng = np.random.default_rng([6, r])
        s0 = plan.initial_state(rng)
        noise = noise_source(plan, rng)
        a, b = sim.LinearTwin(loop2, n_y=6, s0=s0), sim.LinearTwin(plan.loop, n_y=6, s0=s0)
        stats = BatchStats(n_b, batch, 6, 3)
        for k in range(0, plan.n_ticks, sim.DEFAULT_BLOCK_TICKS):
            w, v = noise.draw(min(sim.DEFAULT_BLOCK_TICKS, plan.n_ticks - k))
            stats.add(np.zeros(len(w)), *a.step(w, v), *b.step(w, v))
        est = stats.estimates()
        diff.append(est.difference[:2])
        se.append(est.difference_std_error[:2])
        plain.append(est.mean_b[:2])
    diff, se, plain = np.array(diff), np.array(se), np.array(plain)
    r = N_REPLICAS_DIFFERENCE
    lo, hi = scipy.stats.chi2.ppf([CHI2_ALPHA / 2, 1 - CHI2_ALPHA / 2], r - 1) / (r - 1)
    v_plain = np.array([q.finite_standard_error(n_b * batch) ** 2 for q in twin_pred])
    assert np.all((lo <= plain.var(axis=0, ddof=1) / v_plain) & (plain.var(axis=0, ddof=1) / v_plain <= hi))
    ratio = diff.var(axis=0, ddof=1) / (se**2 / kappa_twin).mean(axis=0)
    mismatch = kappa_twin / kappa_diff  # what the correction gets wrong for this stand-in, exactly
    assert np.all((lo * np.minimum(mismatch, 1) <= ratio) & (ratio <= hi * np.maximum(mismatch, 1))), (
        ratio, mismatch, lo, hi)
    assert np.all(np.abs(mismatch - 1) < 0.3), mismatch  # the correction is close for a MuJoCo-like difference
    # the perturbation is resolved: differences are far larger than rounding, far smaller than the averages
    assert np.all(np.abs(diff).mean(axis=0) > 1e-6 * np.array([plan.sampled.sigma_y, plan.sampled.sigma_u]))
    analytic = np.array([samp2.sigma_y - plan.sampled.sigma_y, samp2.sigma_u - plan.sampled.sigma_u])
    z = (diff.mean(axis=0) - analytic) / (diff.std(axis=0, ddof=1) / np.sqrt(r))
    assert np.all(np.abs(z) <= 3), z


def test_length_and_burn_in_rules(default_case):
    """Automatic length: >= 10 slowest time constants (the default cases: tau = 7 s) in 30 batches;
    stationary start: no burn-in unless burn_in_s is set; from rest: >= 3 tau."""
    cfg, p, plan = default_case
    cl = cfg.closed_loop
    tau = plan.slowest_time_constant_s
    assert cl.start == stage.START_STATIONARY and cl.duration_s == 0 and cl.n_batches == 30
    assert plan.n_ticks % cl.n_batches == 0
    assert plan.n_ticks * plan.period_s >= stage.MIN_RUN_TIME_CONSTANTS * tau - cl.n_batches * plan.period_s
    assert plan.n_ticks >= max(plan.predicted_y.samples_for(cl.target_rel_se),
                               plan.predicted_u.samples_for(cl.target_rel_se)) - cl.n_batches
    assert plan.burn_ticks == 0
    model = IdentifiedModel(modes=exact_modes(p.truth), msv=None, moms=mass_stiffness.build_moms(exact_modes(p.truth)))
    truth_modal = lqg.to_modal_coordinates(p.truth.second_order.state_space())
    for start, burn_in_s, want in (("stationary", 0.5, 500), ("rest", 0.5, round(stage.BURN_IN_TIME_CONSTANTS * tau
                                                                                  / plan.period_s))):
        c = dataclasses.replace(cl, start=start, burn_in_s=burn_in_s)
        other = stage.plan_case(parse_case(CASE), model, p, c, cfg.control, truth_modal=truth_modal)
        assert other.burn_ticks == want
    np.testing.assert_array_equal(other.initial_state(None), np.zeros(plan.loop.n_states))  # rest: no draw


def test_run_case_pairs_mujoco_and_twin(default_case):
    """A 1 s stationary run_case: the recorded first block starts at the draw of the case's
    initial-state stream, the rows' estimates are (b) + difference, the traces end at the rows'
    values, and the twin costs a small part of the wall time."""
    cfg, p, plan = default_case
    plan = dataclasses.replace(plan, n_ticks=1000)
    cl = dataclasses.replace(cfg.closed_loop, n_batches=5)
    stream = f"closed-loop/{plan.case.name}"
    blocks = []
    res = stage.run_case(plan, p, cl, rng=rng_for(cfg, stream),
                         initial_rng=rng_for(cfg, f"{stream}/{stage.INITIAL_STATE_STREAM}"), sink=blocks.append)
    s0 = plan.initial_state(rng_for(cfg, f"{stream}/{stage.INITIAL_STATE_STREAM}"))
    q0, _, xi0 = plan.physical_state(s0)
    np.testing.assert_array_equal(blocks[0].xhat[0], xi0)
    np.testing.assert_allclose(blocks[0].q[0], q0, rtol=0, atol=1e-15)
    assert res.start == "stationary" and res.burn_in_s == 0
    for row in res.rows:
        assert row.estimate == pytest.approx(row.analytic_sampled + row.difference, rel=1e-12)
        assert row.estimate_se == row.difference_se
    sy, su = res.rows[0], res.rows[1]
    assert res.trace_sigma_y[-1] == pytest.approx(sy.simulated, rel=1e-12)
    assert res.trace_twin_sigma_u[-1] == pytest.approx(su.twin_simulated, rel=1e-12)
    assert res.trace_estimate_sigma_y[-1] == pytest.approx(sy.estimate, rel=1e-9)
    assert 0 < res.twin_wall_s < 0.25 * res.wall_s
    assert res.summary().simulated.finding == res.finding


# --------------------------------------------------------------------------- one-tick delay (closed_loop.delay_ticks)


@pytest.mark.mujoco
@pytest.mark.parametrize("aware", [False, True], ids=["delay-free design", "delay-aware design"])
def test_mujoco_loop_with_the_delay_agrees_with_its_analysis(aware):
    """``closed_loop.delay_ticks = 1`` in the in-process MuJoCo loop (1 %-damped truss: tau ~1 s, the
    automatic length ~10 s): both pass criteria of the stage hold, as for the zero-delay loop, and
    the twin carries the delay (its state has the held force; MuJoCo - twin is within 3 SE)."""
    cfg, p, plan = make_case({"seed": 4713, "physics": {"zeta": 0.01},
                              "closed_loop": {"target_rel_se": 0.2, "delay_ticks": 1, "delay_aware_design": aware}})
    assert plan.delay_ticks == 1 and plan.controller.a.shape[0] == plan.design.controller.n_states + 3
    stream = f"closed-loop/{plan.case.name}"
    res = stage.run_case(plan, p, cfg.closed_loop, rng=rng_for(cfg, stream),
                         initial_rng=rng_for(cfg, f"{stream}/{stage.INITIAL_STATE_STREAM}"))
    for row in res.rows[:2]:
        assert row.within_3se and row.within_3se_difference, row
