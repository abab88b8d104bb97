"""Stage 5, closed loop: each case's sampled-data LQG against the MuJoCo truss, with statistics.

Per case (ROM method, N_C, feedback set, rho):

(a) analytic, continuous: the paper's Eqs. 36-40 for the continuous compensator;
(b) analytic, sampled: the loop actually run (ZOH truth at T_c, discrete controller,
    sampled noises), discrete Lyapunov (``moms.lqg.evaluate_sampled_loop``);
(c) simulated: MuJoCo truss + discrete controller, sigma_y and sigma_u from the
    tick samples after the burn-in, with an analytic and a batch-means standard error;
(d) twin: the exact sampled-data linear loop (b) simulates (``plan.loop``: ZOH truth +
    the same discrete controller), driven by the *identical* w_k, v_k that MuJoCo gets
    (each block's, so no second random stream) from the identical initial state.

The twin removes the noise that (c) and (d) share: the paired difference
(c) - (d), batch by batch, measures only what MuJoCo adds to the linear truth (its
geometric nonlinearity and integration error), and

    estimate = (b) + [(c) - (d)],   SE(estimate) = SE((c) - (d))

is an unbiased estimate of MuJoCo's value whose standard error is ~1/200 of
(c)'s for sigma_y and ~1/700 for sigma_u on the default truss at the paper's noise
level (measured: spread over 50 seeded MuJoCo replicas of 20 s, MOMS:24:collocated):
control variates with the analytic mean of the twin (``moms.statistics``).

Start. ``start = "stationary"`` draws both loops' initial state [x(0); xi_0] from
the stationary distribution N(0, X) of the sampled loop (X from
``moms.lqg.evaluate_sampled_loop``, in the modal coordinates of the truth; mapped
to MuJoCo's [q; q'] with the same similarity transform), from the case's named
stream ``closed-loop/<case>/initial-state``. The samples are then stationary from
tick 0 and no burn-in is needed (``burn_in_s``, default 0, still applies if set).
X is the *linear* loop's covariance: MuJoCo's own stationary state differs by the
nonlinearity (~1 %), and the MuJoCo - twin difference builds up from 0 at tick 0
over ~tau; both transients bias the averages by ~(tau / 2) / T of effects that are
themselves ~1e-2 (plain) and ~1e-4 (difference) of sigma, far below the standard errors.
``start = "rest"`` starts at rest with a burn-in of at least
``BURN_IN_TIME_CONSTANTS`` slowest closed-loop time constants.

Standard errors. SE(c) of the pass criterion is *analytic*: the twin's time average (d) has
the exact finite-length standard error of a stationary Gaussian process's sample variance
(``moms.statistics.TraceEstimatorVariance.finite_standard_error`` of ``plan.loop``, column
``predicted_std_error``), and (c) = (d) + [(c) - (d)] has, by Minkowski's inequality,
|SE(c) - SE(d)| <= SE((c) - (d)), so SE(c) <= ``predicted_std_error`` + ``difference_se``, the
SE the criterion uses (``CovarianceRow.criterion_std_error``). The raw batch-means SE of (c),
``std_error``, is reported beside it (its expectation is below the truth for batches of less than
a few tau, and with few batches it is itself uncertain: chi-square with n_batches - 1 degrees of
freedom). ``difference_se`` has no analytic prediction (what MuJoCo adds is nonlinear): it is the
batch-means SE of the per-batch differences divided by sqrt(kappa), kappa the exact ratio of the
expected batch-means variance to the true variance for the twin's own series of the same quantity
(``CaseResult.batch_kappa_sigma_y`` / ``_sigma_u`` for the traces). The per-channel rows (one
sensor's or actuator's variance, S = e_i e_i^T) are treated alike: their own exact predicted SE
and their own kappa.

Checks and verdicts (``harness.stages.verdicts``): per row, (c) vs (b) with SE
``predicted_std_error`` + ``difference_se`` ("plain"), (c) vs (d) ("paired"), the long run of the
twin alone vs (b) at an exact SE <= ``long_twin_rel_se`` ("long_twin", ``harness.sim.long_twin``),
and the sample-by-sample MuJoCo - twin NRMS ("trajectory"); Holm over the rows at 1 % family-wise
for the run, each with its detectable error. The legacy ``within_3se`` columns (3 SE, no family
correction) stay for reference. The combined estimate is reported only where the twin passed its
long-run check. A significant MuJoCo - twin difference of sigma_y or sigma_u is diagnosed by rerunning
the pair at other noise intensities (``verdicts.attribute_cause``). The gap (a) - (b) is the sampling
effect (held disturbance, discrete controller), O(T_c^2).

Faults (``harness.sim.faults.LoopFaults``, keyword-only ``faults``) are injected where they live;
the analysis does not know of them (tests/harness/sim/test_faults.py).

Computational delay. With ``delay_ticks = 1`` (config) u computed from z_k is applied at tick
k + 1: the loop runs the controller followed by a one-tick delay (``moms.delay``), and (b), the
predicted SEs and the twin (d) are those of that loop, so both criteria keep their meaning and
precision. ``delay_aware_design`` replaces the controller by the one designed for the delay.
An external controller (``harness.sil``) takes the place of the in-process one through
``run_case(..., external=)``; everything else is unchanged.

The stage computes only. What the loop produces block by block goes to a *sink*
that the caller injects (``harness.io.stage_recordings`` writes MCAP and Rerun from it);
without one nothing is recorded, so the same function runs in a worker process.

Modules: this one runs the cases and holds their results; ``closed_loop_plan`` plans a case
(``CasePlan``, its length), ``closed_loop_pair`` simulates MuJoCo and its twin and the long twin,
``closed_loop_rows`` turns the sums into the covariance rows and their checks.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from harness.cancel import CancelToken
from harness.config import Case, ClosedLoopConfig, ControlConfig, parse_case
from harness.parallel import JobContext, process_map
from harness.progress import Reporter
from harness.sim import closed_loop as sim
from harness.sim.faults import NO_FAULTS, LoopFaults
from harness.stages import closed_loop_pair as pair_mod
from harness.stages import closed_loop_rows as rows_mod
from harness.stages import verdicts as checks
from harness.stages.closed_loop_pair import BatchStats, LongTwinCheck
from harness.stages.closed_loop_plan import (BURN_IN_TIME_CONSTANTS, MIN_RUN_TIME_CONSTANTS, START_REST,
                                             START_STATIONARY, CasePlan, SinkFactory, size_case)
from harness.stages.closed_loop_rows import COVARIANCE_COLUMNS, CovarianceRow, check_text
from harness.stages.closed_loop_summary import (CaseSummary, DetectableSummary, LongTwinSummary, QuantitySummary,
                                               SimulatedCaseSummary)
from harness.stages.control import rom
from harness.stages.identify import IdentifiedModel
from harness.stages.plant import PlantResult
from moms import lqg, reduction
from moms.delay import delay_aware_design, with_delay
from moms.types import StateSpace
from moms.verdicts import FAILED, NOT_SIGNIFICANT

#: The stage's public names, with those of its parts that callers reach through it.
__all__ = ["BURN_IN_TIME_CONSTANTS", "CHECKS", "COVARIANCE_COLUMNS", "DESIGN_FAILED", "INITIAL_STATE_STREAM",
           "LONG_TWIN_STREAM", "MIN_RUN_TIME_CONSTANTS", "SIMULATED", "START_REST", "START_STATIONARY", "UNSTABLE",
           "CaseJob", "CasePlan", "CaseResult", "ClosedLoopResult", "CovarianceRow", "SinkFactory", "check_text",
           "closed_loop", "plan_case", "run_case", "run_case_job"]

SIMULATED = "simulated"
DESIGN_FAILED = "design_failed"
UNSTABLE = "unstable"
#: Suffix of the case's named random stream of the stationary initial state.
INITIAL_STATE_STREAM = "initial-state"
#: Suffix of the case's named random stream of the long twin (``harness.sim.long_twin``).
LONG_TWIN_STREAM = "long-twin"


@dataclass(frozen=True, eq=False)
class CaseResult:
    """Outcome of one case.

    Attributes
    ----------
    name : ``Case.name``; method_label, n_c, feedback, rho : as in the rows.
    status : ``"simulated"``, ``"design_failed"`` or ``"unstable"`` (not simulated).
    failure : the design failure message, else ``""``.
    spectral_radius : of the sampled loop (NaN if the design failed).
    rows : covariance rows (sigma_y, sigma_u, then per sensor and actuator); empty unless simulated.
    start : initial state, ``"stationary"`` or ``"rest"`` (``""`` if not simulated).
    simulated_s, burn_in_s : measured and burn-in simulated time, s.
    slowest_time_constant_s : of the sampled loop, s.
    wall_s, ticks_per_s : wall time of the simulation (MuJoCo and twin) and its speed.
    twin_wall_s : the part of ``wall_s`` spent in the linear twin, s.
    batch_lag1_corr : lag-1 correlation of the sigma_y batch means (near 0: batches long enough).
    batch_lag1_corr_difference : the same for the sigma_y MuJoCo - twin differences.
    batch_kappa_sigma_y, batch_kappa_sigma_u : exact expected raw batch-means variance over the true
        variance of the twin's sigma_y / sigma_u average for these batches (1: unbiased); the
        ``difference_se`` of sigma_y / sigma_u is the raw one over sqrt(kappa).
    finding : a significant MuJoCo - twin difference of sigma_y or sigma_u (size), else ``""``.
    trace_t_s : (n_blocks,) end time of each measured block, s.
    trace_sigma_y, trace_sigma_u : (n_blocks,) running MuJoCo estimates after each block.
    trace_twin_sigma_y, trace_twin_sigma_u : (n_blocks,) running twin estimates.
    trace_estimate_sigma_y, trace_estimate_sigma_u : (n_blocks,) running combined estimates,
        (b) + running MuJoCo - running twin.
    verdict : ``"passed"`` / ``"failed"`` over the rows (``""`` if not simulated: no check ran).
    long_twin_chains, long_twin_observed_ticks, long_twin_stride_ticks, long_twin_wall_s : the long
        twin's chains, observed ticks per chain, ticks between observations and wall time, s.
    cause : the diagnosed cause of a significant MuJoCo - twin difference (``harness.stages.verdicts``),
        ``"not significant"`` if there is none; cause_text : its line; cause_exponent, cause_ci_low,
        cause_ci_high : the fitted exponent in W and its 99 % interval (NaN if not fitted).
    """

    name: str
    method_label: str
    n_c: int
    feedback: str
    rho: float
    status: str
    failure: str
    spectral_radius: float
    rows: tuple[CovarianceRow, ...]
    start: str
    simulated_s: float
    burn_in_s: float
    slowest_time_constant_s: float
    wall_s: float
    ticks_per_s: float
    twin_wall_s: float
    batch_lag1_corr: float
    batch_lag1_corr_difference: float
    batch_kappa_sigma_y: float
    batch_kappa_sigma_u: float
    finding: str
    trace_t_s: np.ndarray
    trace_sigma_y: np.ndarray
    trace_sigma_u: np.ndarray
    trace_twin_sigma_y: np.ndarray
    trace_twin_sigma_u: np.ndarray
    trace_estimate_sigma_y: np.ndarray
    trace_estimate_sigma_u: np.ndarray
    verdict: str = ""
    long_twin_chains: int = 0
    long_twin_observed_ticks: int = 0
    long_twin_stride_ticks: int = 0
    long_twin_wall_s: float = 0.0
    cause: str = NOT_SIGNIFICANT
    cause_text: str = ""
    cause_exponent: float = np.nan
    cause_ci_low: float = np.nan
    cause_ci_high: float = np.nan

    def summary(self) -> CaseSummary:
        """Key figures (manifest)."""
        label = dict(method=self.method_label, n_c=self.n_c, feedback=self.feedback, rho=self.rho)
        if self.status == DESIGN_FAILED:
            return CaseSummary(**label, status=self.status, failure=self.failure)
        if self.status == UNSTABLE:
            return CaseSummary(**label, status=self.status, spectral_radius=self.spectral_radius)
        sy, su = self.rows[0], self.rows[1]
        keys = [f.name for f in dataclasses.fields(QuantitySummary)]
        simulated = SimulatedCaseSummary(
            start=self.start, wall_s=self.wall_s, twin_wall_s=self.twin_wall_s, ticks_per_s=self.ticks_per_s,
            sigma_y=QuantitySummary(**{k: getattr(sy, k) for k in keys}),
            sigma_u=QuantitySummary(**{k: getattr(su, k) for k in keys}),
            rel_se_sigma_y=sy.std_error / sy.simulated, rel_se_sigma_u=su.std_error / su.simulated,
            rel_se_estimate_sigma_y=sy.estimate_se / sy.estimate, rel_se_estimate_sigma_u=su.estimate_se / su.estimate,
            predicted_rel_se_sigma_y=sy.predicted_std_error / sy.analytic_sampled,
            predicted_rel_se_sigma_u=su.predicted_std_error / su.analytic_sampled,
            simulated_s=self.simulated_s, burn_in_s=self.burn_in_s,
            slowest_time_constant_s=self.slowest_time_constant_s,
            within_3se=bool(sy.within_3se and su.within_3se),
            within_3se_difference=bool(sy.within_3se_difference and su.within_3se_difference),
            finding=self.finding, batch_lag1_corr=self.batch_lag1_corr,
            batch_lag1_corr_difference=self.batch_lag1_corr_difference,
            batch_kappa_sigma_y=self.batch_kappa_sigma_y, batch_kappa_sigma_u=self.batch_kappa_sigma_u,
            std_error_over_predicted_sigma_y=sy.std_error / sy.predicted_std_error,
            std_error_over_predicted_sigma_u=su.std_error / su.predicted_std_error,
            verdict=self.verdict, failed_checks=tuple(self.failed_checks()),
            detectable=tuple(DetectableSummary(quantity=r.quantity, **{k: getattr(r, f"detectable_{k}") for k in CHECKS})
                             for r in self.rows[:2]),
            long_twin=LongTwinSummary(chains=self.long_twin_chains, observed_ticks=self.long_twin_observed_ticks,
                                      stride_ticks=self.long_twin_stride_ticks, wall_s=self.long_twin_wall_s,
                                      rel_se_sigma_y=sy.long_twin_se / sy.analytic_sampled,
                                      rel_se_sigma_u=su.long_twin_se / su.analytic_sampled),
            cause=self.cause, cause_text=self.cause_text, cause_exponent=self.cause_exponent,
            cause_ci=(self.cause_ci_low, self.cause_ci_high))
        return CaseSummary(**label, status=self.status, simulated=simulated)

    def failed_checks(self) -> list[str]:
        """``"<quantity>:<check>"`` of every failed check, in row order."""
        return [f"{r.quantity}:{k}" for r in self.rows for k in CHECKS if getattr(r, f"verdict_{k}") == FAILED]


@dataclass(frozen=True, eq=False)
class ClosedLoopResult:
    """All closed-loop cases of a run, in the configured order."""

    cases: tuple[CaseResult, ...]

    @property
    def verdict(self) -> str:
        """``"failed"`` if a check of a simulated case failed, else ``"passed"``."""
        return checks.overall([c.verdict for c in self.cases])

    @property
    def rows(self) -> tuple[CovarianceRow, ...]:
        """Every covariance row, case after case."""
        return tuple(r for c in self.cases for r in c.rows)

    def summary(self) -> tuple[CaseSummary, ...]:
        """Key figures of every case (manifest)."""
        return tuple(c.summary() for c in self.cases)


#: The checks of every row (``harness.stages.verdicts``).
CHECKS = checks.CHECKS


def plan_case(case: Case, model: IdentifiedModel, plant: PlantResult, cfg: ClosedLoopConfig,
              control_cfg: ControlConfig, *, truth_modal: StateSpace) -> CasePlan | CaseResult:
    """Design and analyse a case and choose its length; a ``CaseResult`` if it cannot be simulated.

    The length and the burn-in are ``harness.stages.closed_loop_plan.size_case``'s.

    Parameters
    ----------
    case : the case.
    model : the identified model (the ROM is built from it).
    plant : feedback sets and sizes of the truss.
    cfg : closed-loop settings (rho, controller rate, lengths, batches, start).
    control_cfg : weights and intensities (Eqs. 33, 35) and the MT-MSM ordering.
    truth_modal : the continuous truth in modal coordinates (accurate Lyapunov solutions),
        ``moms.lqg.to_modal_coordinates`` of the plant's truth (checked).
    """
    period = 1.0 / cfg.controller_rate_hz
    r = rom(model, case.method, case.n_c, msm_equation=control_cfg.msm_equation)
    fb = plant.feedback_set(case.feedback)
    design = lqg.design_sampled_lqg(r.system, feedback=fb, rho=cfg.rho, period_s=period, weights=control_cfg.weights)
    label = dict(name=case.name, method_label=reduction.METHOD_LABELS[case.method], n_c=r.system.n_states,
                 feedback=case.feedback, rho=cfg.rho)
    if not design.ok:
        return _not_simulated(label, DESIGN_FAILED, failure=design.failure, spectral_radius=np.nan)
    if cfg.delay_aware_design:
        design = delay_aware_design(design)
    run_as = with_delay(design, ticks=cfg.delay_ticks)  # the loop as it runs: the analysis follows it
    cont = lqg.evaluate_closed_loop(truth_modal, design.continuous)
    samp = lqg.evaluate_sampled_loop(truth_modal, run_as)
    if not samp.stable:
        return _not_simulated(label, UNSTABLE, failure="", spectral_radius=samp.spectral_radius)
    return size_case(case, plant, cfg, method_label=label["method_label"], rom=r.system, feedback=fb, design=design,
                     run_as=run_as, continuous=cont, sampled=samp, truth_modal=truth_modal)


def _not_simulated(label: dict, status: str, *, failure: str, spectral_radius: float) -> CaseResult:
    empty = np.zeros(0)
    return CaseResult(**label, status=status, failure=failure, spectral_radius=float(spectral_radius), rows=(),
                      start="", simulated_s=0.0, burn_in_s=0.0, slowest_time_constant_s=np.nan, wall_s=0.0,
                      ticks_per_s=0.0, twin_wall_s=0.0, batch_lag1_corr=np.nan, batch_lag1_corr_difference=np.nan,
                      batch_kappa_sigma_y=np.nan, batch_kappa_sigma_u=np.nan, finding="", trace_t_s=empty, trace_sigma_y=empty, trace_sigma_u=empty, trace_twin_sigma_y=empty,
                      trace_twin_sigma_u=empty, trace_estimate_sigma_y=empty, trace_estimate_sigma_u=empty)


def run_case(plan: CasePlan, plant: PlantResult, cfg: ClosedLoopConfig, *, rng: np.random.Generator,
             initial_rng: np.random.Generator | None = None, sink: Callable[[sim.LoopBlock], None] | None = None,
             cancel: CancelToken | None = None, progress: Reporter | None = None,
             long_rng: np.random.Generator | None = None, faults: LoopFaults = NO_FAULTS,
             alpha: float = checks.FAMILY_ALPHA, diagnose: bool = True,
             external: sim.ExternalController | None = None) -> CaseResult:
    """Simulate a planned case against the MuJoCo truss and its linear twin; estimate and check the covariances.

    Parameters
    ----------
    plan : from ``plan_case``.
    plant : the MuJoCo plant.
    cfg : closed-loop settings (number of batches, long-twin SE target).
    rng : Generator of the process and sensor noise (w first, then v, tick by tick);
        the twin gets the same draws.
    initial_rng : Generator of the stationary initial state (needed if ``plan.start`` is
        ``"stationary"``); MuJoCo and the twin start from the same draw.
    sink : called with every block (burn-in included), e.g. the MCAP/Rerun recorder.
    cancel : checked between blocks.
    progress : counts the burn-in, then the measured simulated seconds (bar or lines with ETA).
    long_rng : Generator of the long twin (``harness.sim.long_twin``); default a child of ``rng``'s seed.
    faults : injected faults (``harness.sim.faults``; tests); the analysis does not know of them.
    alpha : this case's family-wise false-alarm level (``closed_loop`` gives FAMILY_ALPHA / cases).
    diagnose : rerun the pair at other intensities when it differs significantly (``verdicts.attribute_cause``);
        off, a significant difference keeps ``cause = "not significant"`` and ``cause_text`` says it was not run.
    external : an external controller (``harness.sil``) computing u in place of ``plan.controller``;
        the twin still runs ``plan.loop`` (the exported design), so the rows compare the external
        program with the analysis of the design it was given. The cause diagnosis, which reruns the
        pair, is not run for it (the external program is one session).
    """
    reruns = (copy.deepcopy(rng), copy.deepcopy(initial_rng))  # the cause diagnosis reuses the seeds
    if long_rng is None:  # a child of rng's seed that does not depend on earlier spawns (spawn() counts them)
        seq = rng.bit_generator.seed_seq
        long_rng = np.random.default_rng(np.random.SeedSequence(seq.entropy, spawn_key=(*seq.spawn_key, 0)))
    truth_modal = None
    if faults.twin_controller:
        truth_modal = lqg.to_modal_coordinates(plant.truth.second_order.state_space())
    pair = pair_mod.simulate_pair(plan, plant, cfg, rng=rng, initial_rng=initial_rng, scale=1.0, faults=faults,
                                  truth_modal=truth_modal, sink=sink, cancel=cancel, progress=progress,
                                  external=external)
    long = pair_mod.long_twin_check(plan, cfg, rng=long_rng, faults=faults, truth_modal=truth_modal, cancel=cancel)
    res = _case_result(plan, plant.truss, pair.stats, pair.wall_s, pair.twin_wall_s, long=long, alpha=alpha)
    failed = [i for i, r in enumerate(res.rows) if r.verdict_paired == FAILED]
    if not failed:
        return res
    if not diagnose or external is not None:
        why = "an external controller is one session" if external is not None else "off"
        return dataclasses.replace(res, cause_text=f"MuJoCo differs significantly from its twin; cause diagnosis "
                                                   f"not run ({why})")
    # diagnose the most significant difference (sigma_y, sigma_u or a channel) by its scaling with the intensity
    k = max(failed, key=lambda i: abs(res.rows[i].difference / res.rows[i].difference_se))
    row = res.rows[k]
    scales, batches = [1.0], [pair_mod.batch_differences(pair.stats, k) / row.analytic_sampled]
    for s in checks.CAUSE_INTENSITY_SCALES:
        if progress is not None:
            progress.line(f"{plan.case.name}: cause diagnosis: rerunning MuJoCo and twin at intensity x{s:g}")
        again = pair_mod.simulate_pair(plan, plant, cfg, rng=copy.deepcopy(reruns[0]),
                                       initial_rng=copy.deepcopy(reruns[1]), scale=s, faults=faults,
                                       truth_modal=truth_modal, sink=None, cancel=cancel, progress=None)
        scales.append(s)
        batches.append(pair_mod.batch_differences(again.stats, k) / (s * row.analytic_sampled))
    *_, pred = rows_mod.quantities(plan, plant.truss)[k]
    kappa = rows_mod.batch_kappa(pred, pair.stats.complete_batches, pair.stats.batch_ticks)
    cause = checks.attribute_cause(row.quantity, np.array(scales), np.column_stack(batches),
                                   se_scale=1.0 / np.sqrt(kappa))
    return dataclasses.replace(res, cause=cause.cause, cause_text=cause.text(), cause_exponent=cause.exponent,
                               cause_ci_low=cause.ci_low, cause_ci_high=cause.ci_high)


def _case_result(plan: CasePlan, truss, stats: BatchStats, wall: float, twin_wall: float, *, long: LongTwinCheck,
                 alpha: float) -> CaseResult:
    est = stats.estimates()
    samp = plan.sampled
    kappa = rows_mod.batch_kappas(plan, truss, stats)
    rows = rows_mod.covariance_rows(plan, truss, stats, est, long=long, kappa=kappa, alpha=alpha)
    trace = np.array(stats.trace)  # (n_blocks, source, quantity)
    period = plan.period_s
    return CaseResult(name=plan.case.name, method_label=plan.method_label, n_c=plan.n_c, feedback=plan.case.feedback,
                      rho=plan.rho, status=SIMULATED, failure="", spectral_radius=plan.sampled.spectral_radius,
                      rows=rows, start=plan.start, simulated_s=plan.n_ticks * period,
                      burn_in_s=plan.burn_ticks * period, slowest_time_constant_s=plan.slowest_time_constant_s,
                      wall_s=wall, ticks_per_s=(plan.n_ticks + plan.burn_ticks) / wall, twin_wall_s=twin_wall,
                      batch_lag1_corr=float(est.lag1_corr_a[0]),
                      batch_lag1_corr_difference=float(est.lag1_corr_difference[0]),
                      batch_kappa_sigma_y=kappa[0], batch_kappa_sigma_u=kappa[1],
                      finding=rows_mod.finding(rows[:2], kappa=kappa[:2], batch_s=stats.batch_ticks * period),
                      trace_t_s=np.array(stats.trace_t), trace_sigma_y=trace[:, 0, 0], trace_sigma_u=trace[:, 0, 1],
                      trace_twin_sigma_y=trace[:, 1, 0], trace_twin_sigma_u=trace[:, 1, 1],
                      trace_estimate_sigma_y=samp.sigma_y + trace[:, 0, 0] - trace[:, 1, 0],
                      trace_estimate_sigma_u=samp.sigma_u + trace[:, 0, 1] - trace[:, 1, 1],
                      verdict=checks.overall([r.verdict for r in rows]), long_twin_chains=long.chains,
                      long_twin_observed_ticks=long.observed_ticks, long_twin_stride_ticks=long.stride_ticks,
                      long_twin_wall_s=long.wall_s)


@contextlib.contextmanager
def _no_sink(plan: CasePlan) -> Iterator[None]:
    yield None


@dataclass(frozen=True, eq=False)
class CaseJob:
    """One planned case to simulate, complete (picklable: a worker process runs it).

    Attributes
    ----------
    plan : the planned case; plant : the MuJoCo plant; cfg : closed-loop settings.
    rng, initial_rng, long_rng : the case's noise, initial-state and long-twin Generators (``closed_loop``).
    sinks : the sink factory (picklable, e.g. ``harness.io.stage_recordings.CaseSinks``), or None.
    faults : injected faults (tests); alpha : the case's family-wise false-alarm level.
    """

    plan: CasePlan
    plant: PlantResult
    cfg: ClosedLoopConfig
    rng: np.random.Generator
    initial_rng: np.random.Generator
    sinks: SinkFactory | None
    long_rng: np.random.Generator | None = None
    faults: LoopFaults = NO_FAULTS
    alpha: float = checks.FAMILY_ALPHA


def run_case_job(job: CaseJob, context: JobContext) -> CaseResult:
    """``run_case`` of a job, with its sink; progress lines go to ``context.send`` (``harness.parallel``).

    Parameters
    ----------
    job : the case and everything it needs.
    context : the job's message channel and cancellation token.
    """
    progress = Reporter(write=context.send)
    with (job.sinks or _no_sink)(job.plan) as sink:
        return run_case(job.plan, job.plant, job.cfg, rng=job.rng, initial_rng=job.initial_rng, sink=sink,
                        cancel=context.cancel, progress=progress, long_rng=job.long_rng, faults=job.faults,
                        alpha=job.alpha)


def _report_case(progress: Reporter, name: str, res: CaseResult) -> None:
    sy, su = res.rows[0], res.rows[1]
    progress.line(f"{name}: sigma_y MuJoCo {sy.simulated:.5g} ± {sy.criterion_std_error:.2g}, twin "
                  f"{sy.twin_simulated:.5g}, difference {sy.difference:+.2g} ± {sy.difference_se:.2g}, "
                  f"estimate {sy.estimate:.5g} ± {sy.estimate_se:.2g} vs sampled "
                  f"{sy.analytic_sampled:.5g} (continuous {sy.analytic_continuous:.5g}); sigma_u MuJoCo "
                  f"{su.simulated:.5g} ± {su.criterion_std_error:.2g}, estimate {su.estimate:.5g} ± "
                  f"{su.estimate_se:.2g} vs {su.analytic_sampled:.5g}; {res.simulated_s:g} s simulated ({res.start} "
                  f"start) in {res.wall_s:.1f} s wall (twin {res.twin_wall_s:.2f} s)")
    if res.finding:
        progress.line(f"{name}: finding: {res.finding}")
    if res.cause_text:
        progress.line(f"{name}: {res.cause_text}")
    for r in res.rows[:2]:
        progress.line(f"{name}: {r.quantity} checks: " + "; ".join(check_text(r, k) for k in CHECKS))
    progress.line(f"{name}: verdict {res.verdict}" + (f" ({', '.join(res.failed_checks())})"
                                                     if res.verdict == FAILED else ""))


def closed_loop(model: IdentifiedModel, plant: PlantResult, cfg: ClosedLoopConfig, control_cfg: ControlConfig,
                *, rngs: Callable[[str], np.random.Generator], sinks: SinkFactory | None = None,
                on_case: Callable[[CaseResult], None] | None = None, cancel: CancelToken | None = None,
                progress: Reporter | None = None, workers: int = 1, faults: LoopFaults = NO_FAULTS) -> ClosedLoopResult:
    """Every configured case: plan, simulate (with a sink per simulated case), estimate, check.

    Each simulated case's checks are one family at level ``FAMILY_ALPHA`` / (simulated cases)
    (``harness.stages.verdicts``); its long twin draws from ``rngs(f"closed-loop/{c.name}/long-twin")``.

    Parameters
    ----------
    model : the identified model (ROMs are built from it).
    plant : the MuJoCo plant and its truth.
    cfg : closed-loop settings; the cases are ``cfg.cases``.
    control_cfg : weights and intensities and the MT-MSM ordering.
    rngs : Generator by stream name; case ``c`` draws its noise from
        ``rngs(f"closed-loop/{c.name}")`` and its stationary initial state from
        ``rngs(f"closed-loop/{c.name}/initial-state")``.
    sinks : per simulated case, a context manager yielding its block callback (recording);
        picklable if ``workers > 1`` (each worker opens the sinks of its cases).
    on_case : called with each case's result, in the configured order, as soon as it and
        every case before it are done (incremental artifacts).
    cancel : checked between blocks and cases (in workers too).
    progress : progress counters and one-line results (from workers: their lines).
    workers : processes for the simulated cases (``harness.parallel.process_map``; the
        cases are independent). ``<= 1`` runs them here, one after the other. The
        results do not depend on it (each case's noise and start come from its own streams).
    faults : faults injected into every simulated case (``harness.sim.faults``; the fault tests).
    """
    truth_modal = lqg.to_modal_coordinates(plant.truth.second_order.state_space())
    planned = [_plan_job(parse_case(text), model, plant, cfg, control_cfg, truth_modal=truth_modal, rngs=rngs,
                         sinks=sinks, faults=faults, progress=progress) for text in cfg.cases]
    where = [i for i, p in enumerate(planned) if isinstance(p, CaseJob)]
    results: list[CaseResult | None] = [None if isinstance(p, CaseJob) else p for p in planned]
    # Bonferroni over the cases, Holm within each: the run's family-wise false-alarm rate <= FAMILY_ALPHA
    jobs = [dataclasses.replace(planned[i], alpha=checks.FAMILY_ALPHA / len(where)) for i in where]
    reported = [0]

    def flush_done() -> None:  # on_case in the configured order, as far as every case is done
        while reported[0] < len(results) and results[reported[0]] is not None:
            if on_case is not None:
                on_case(results[reported[0]])
            reported[0] += 1

    def on_result(k: int, res: CaseResult) -> None:
        results[where[k]] = res
        if progress:
            _report_case(progress, jobs[k].plan.case.name, res)
        flush_done()

    flush_done()
    if jobs:
        _run_jobs(jobs, workers=workers, cancel=cancel, progress=progress, on_result=on_result)
    return ClosedLoopResult(cases=tuple(results))


def _plan_job(case: Case, model: IdentifiedModel, plant: PlantResult, cfg: ClosedLoopConfig,
              control_cfg: ControlConfig, *, truth_modal: StateSpace, rngs: Callable[[str], np.random.Generator],
              sinks: SinkFactory | None, faults: LoopFaults, progress: Reporter | None) -> CaseJob | CaseResult:
    """A case's job (its family level set by ``closed_loop``), or its result if it cannot be simulated."""
    plan = plan_case(case, model, plant, cfg, control_cfg, truth_modal=truth_modal)
    if isinstance(plan, CaseResult):
        if progress:
            why = plan.failure if plan.status == DESIGN_FAILED else f"spectral radius {plan.spectral_radius:.6f}"
            progress.line(f"{case.name}: {plan.status} ({why}); not simulated")
        return plan
    stream = f"closed-loop/{case.name}"
    return CaseJob(plan=plan, plant=plant, cfg=cfg, rng=rngs(stream),
                   initial_rng=rngs(f"{stream}/{INITIAL_STATE_STREAM}"), sinks=sinks,
                   long_rng=rngs(f"{stream}/{LONG_TWIN_STREAM}"), faults=faults)


def _run_jobs(jobs: list[CaseJob], *, workers: int, cancel: CancelToken | None, progress: Reporter | None,
              on_result: Callable[[int, CaseResult], None]) -> None:
    """Every job, on worker processes or here one after the other; ``on_result(k, result)`` as each ends."""
    say = progress.line if progress is not None else (lambda text: None)
    if workers > 1 and len(jobs) > 1 and progress is not None:
        progress.line(f"{len(jobs)} cases on {min(workers, len(jobs))} worker processes")
    if workers > 1 and len(jobs) > 1:
        process_map(run_case_job, jobs, workers=workers, cancel=cancel, on_result=on_result, on_message=say)
        return
    for k, job in enumerate(jobs):  # here, with this process's progress (bars on a terminal)
        with (job.sinks or _no_sink)(job.plan) as sink:
            res = run_case(job.plan, job.plant, job.cfg, rng=job.rng, initial_rng=job.initial_rng,
                           sink=sink, cancel=cancel, progress=progress, long_rng=job.long_rng,
                           faults=job.faults, alpha=job.alpha)
        on_result(k, res)
        if cancel is not None:
            cancel.check()
