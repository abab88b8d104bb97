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
the analysis does not know of them (tests/test_faults.py).

Computational delay. With ``delay_ticks = 1`` (config) u computed from z_k is applied at tick
k + 1: the loop runs the controller followed by a one-tick delay (``moms.delay``), and (b), the
predicted SEs and the twin (d) are those of that loop, so both criteria keep their meaning and
precision. ``delay_aware_design`` replaces the controller by the one designed for the delay.
An external controller (``harness.sil``) takes the place of the in-process one through
``run_case(..., external=)``; everything else is unchanged.

The stage computes only. What the loop produces block by block goes to a *sink*
that the caller injects (``harness.io.recording`` writes MCAP and Rerun from it);
without one nothing is recorded, so the same function runs in a worker process.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from dataclasses import dataclass

import numpy as np

from harness.cancel import CancelToken
from harness.config import Case, ClosedLoopConfig, ControlConfig, parse_case
from harness.parallel import JobContext, process_map
from harness.progress import Reporter
from harness.sim import closed_loop as sim
from harness.sim import faults as sim_faults
from harness.sim import long_twin as sim_long_twin
from harness.sim.faults import NO_FAULTS, LoopFaults
from harness.stages import verdicts as checks
from harness.stages.closed_loop_summary import (CaseSummary, DetectableSummary, LongTwinSummary, QuantitySummary,
                                               SimulatedCaseSummary)
from harness.stages.control import rom
from harness.stages.identify import IdentifiedModel
from harness.stages.plant import PlantResult
from moms import lqg, reduction, statistics
from moms.delay import delay_aware_design, delayed_controller, with_delay
from moms.lqg import ClosedLoopCovariance, SampledLoopCovariance, SampledLqgDesign
from moms.statistics import TraceEstimatorVariance
from moms.types import StateSpace
from moms.verdicts import FAILED, NOT_SIGNIFICANT

#: Burn-in of a start from rest: at least this many slowest closed-loop time constants (see ``plan_case``).
BURN_IN_TIME_CONSTANTS = 3.0
#: Automatic length: at least this many slowest closed-loop time constants tau (then ``n_batches``
#: batches of it). |y|^2 and the MuJoCo - twin difference carry the envelope of the slowest (0.1 %-damped,
#: nearly uncontrolled) mode, correlated over ~tau / 2, so batches shorter than a few tau are correlated
#: and their raw batch-means variance is low: exactly, for the twin's sigma_y on the default case (tau =
#: 7 s, ``TraceEstimatorVariance.batch_means_variance``), by a factor kappa = 0.90 at 10 batches of 1 tau,
#: 0.71 at 30 of tau / 3, 0.95 only at batches of 2 tau. ``difference_se`` is therefore the raw
#: batch-means SE divided by sqrt(kappa) of the twin's own series (``_case_result``), and 10 tau in 30
#: batches (29 degrees of freedom: the SE itself uncertain by ~13 %, against 24 % with 10) keeps the
#: default run's length and size.
MIN_RUN_TIME_CONSTANTS = 10.0
#: The batch-means bias correction is uncertain where it is large: below this kappa the finding says so.
#: (On the linear stand-in of MuJoCo, K x (1 + 1e-4), the exact kappa of the difference series is within
#: 12 % of the twin's at 30 batches of tau / 3: 0.63 vs 0.71 (sigma_y), 1.05 vs 0.97 (sigma_u).)
MIN_BATCH_KAPPA = 0.5
#: Pass criterion: simulated within this many standard errors of the sampled analytic value.
N_SE = 3.0
SIMULATED = "simulated"
DESIGN_FAILED = "design_failed"
UNSTABLE = "unstable"
#: Initial states (``ClosedLoopConfig.start``).
START_STATIONARY = "stationary"
START_REST = "rest"
#: Suffix of the case's named random stream of the stationary initial state.
INITIAL_STATE_STREAM = "initial-state"
#: Suffix of the case's named random stream of the long twin (``harness.sim.long_twin``).
LONG_TWIN_STREAM = "long-twin"
#: The long twin observes every this many ticks (20 ms at 1 kHz): |y|^2 is correlated over seconds, so
#: the information lost is small (on MOMS:24:collocated 4.06e6 ticks for 0.5 % at stride 1, 2.13e5
#: observations at 20: 1.05x the 2.03e5 of a pure thinning), at 1/20 of the cost.
LONG_TWIN_STRIDE_TICKS = 20
#: Independent chains of the long twin, stepped as one matrix (a wider product amortizes Python's per-tick cost).
LONG_TWIN_CHAINS = 32


@dataclass(frozen=True, eq=False)
class CasePlan:
    """A designed, analysed and sized case, ready to simulate.

    Attributes
    ----------
    case : the case (method, N_C, feedback).
    method_label : the ROM method's label (as in Table 2).
    n_c : ROM states; rho : Eq. 32 parameter; period_s : controller period T_c, s.
    rom : the continuous ROM the controller was designed on.
    design : the sampled-data LQG design (its weights and intensities are the loop's).
    feedback_rows : (n_z,) sensor rows fed back.
    continuous, sampled : analytic covariances (a) and (b).
    loop : the discrete closed loop at the ticks (``moms.lqg.assemble_sampled_loop``).
    predicted_y, predicted_u : variance of the twin's sigma_y / sigma_u time averages (exact).
    predicted_channels : the same for each channel's variance (S = e_i e_i^T), sensors then
        actuators, in the order of the covariance rows.
    n_ticks, burn_ticks : measured and burn-in ticks.
    slowest_time_constant_s : -1 / max Re(pole) of the sampled loop, s.
    start : ``"stationary"`` or ``"rest"`` (module docstring).
    modal_to_physical : (n, n) T with [q; q'] = T x for the truth state x of ``loop``
        (the transform of ``moms.lqg.to_modal_coordinates``).
    delay_ticks : computational delay, ticks (0 or 1): ``design.controller`` computes u_k from z_k, and
        the loop applies it ``delay_ticks`` later; ``sampled``, ``loop`` and ``controller`` include the
        delay (``moms.delay``), ``design`` does not (it is what an external controller runs).
    """

    case: Case
    method_label: str
    n_c: int
    rho: float
    period_s: float
    rom: StateSpace
    design: SampledLqgDesign
    feedback_rows: tuple[int, ...]
    continuous: ClosedLoopCovariance
    sampled: SampledLoopCovariance
    loop: StateSpace
    predicted_y: TraceEstimatorVariance
    predicted_u: TraceEstimatorVariance
    predicted_channels: tuple[TraceEstimatorVariance, ...]
    n_ticks: int
    burn_ticks: int
    slowest_time_constant_s: float
    start: str
    modal_to_physical: np.ndarray
    delay_ticks: int = 0

    @property
    def controller(self) -> sim.DiscreteController:
        """The discrete controller as the MuJoCo loop runs it (followed by the delay, if any)."""
        c = delayed_controller(self.design.controller, ticks=self.delay_ticks)
        return sim.DiscreteController(a=c.a, b=c.b, c=c.c, d=c.d, dt_s=self.period_s,
                                      feedback_rows=np.array(self.feedback_rows))

    def initial_state(self, rng: np.random.Generator | None) -> np.ndarray:
        """The loop's state [x(0); xi_0] at tick 0 (``loop`` coordinates).

        Parameters
        ----------
        rng : draws N(0, X) (``moms.statistics.stationary_draw``) for a stationary start;
            unused (may be None) for a start from rest.

        Returns
        -------
        (n + n_c,) array: zeros from rest, else the draw.
        """
        if self.start == START_REST:
            return np.zeros(self.loop.n_states)
        if rng is None:
            raise ValueError("start = 'stationary' needs a Generator for the initial state")
        return statistics.stationary_draw(self.sampled.X, rng)

    def physical_state(self, s0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """MuJoCo's initial conditions of a loop state.

        Parameters
        ----------
        s0 : (n + n_c,) loop state [x; xi] (x in the truth's modal coordinates).

        Returns
        -------
        q0 : (n_dof,) displacements, m; v0 : (n_dof,) velocities, m/s; xi0 : (n_c,) controller state.
        """
        n = self.modal_to_physical.shape[0]
        x = self.modal_to_physical @ s0[:n]
        return x[:n // 2], x[n // 2:], s0[n:]


@dataclass(frozen=True)
class CovarianceRow:
    """One row of ``closed_loop/covariance.csv``: a quantity of a case, analytic and simulated.

    ``quantity`` is ``sigma_y``, ``sigma_u`` (traces, (m/s)^2 and N^2) or a sensor / actuator
    name (its variance). ``predicted_std_error`` (the exact SE of the twin's average over the
    measured ticks, module docstring) is given for every row (a channel's with S = e_i e_i^T).
    ``simulated`` ± ``std_error`` is MuJoCo's time average (c); ``twin_simulated`` the
    linear twin's (d) over the same ticks and noise; ``difference`` ± ``difference_se``
    their paired difference (c) - (d) (batch means of the per-batch differences);
    ``estimate`` = ``analytic_sampled`` + ``difference`` ± ``estimate_se`` (=
    ``difference_se``) the combined estimate of MuJoCo's value. ``std_error`` is the raw batch-means
    SE of (c), reported only. ``within_3se`` is |(c) - (b)| <= 3 ``criterion_std_error`` (=
    ``predicted_std_error`` + ``difference_se``),
    ``within_3se_difference`` |difference| <= 3 ``difference_se`` (legacy, no family correction).
    ``long_twin`` ± ``long_twin_se`` is the long run of the twin alone (exact SE). ``verdict_<check>``
    is ``"passed"`` or ``"failed"`` for the checks ``plain``, ``paired``, ``long_twin``,
    ``trajectory`` (``harness.stages.verdicts``), ``detectable_<check>`` the relative error in the
    quantity that check detects with 95 % probability (the trajectory check's: its NRMS limit),
    ``p_<check>`` the p-values, ``verdict`` the row's (failed if any check failed).
    ``trajectory_nrms`` is the sample-by-sample normalized RMS of MuJoCo - twin. ``estimate_note`` says
    why ``estimate`` is withheld (NaN), else ``""``.
    """

    method: str
    n_c: int
    feedback: str
    rho: float
    quantity: str
    analytic_continuous: float
    analytic_sampled: float
    simulated: float
    std_error: float
    within_3se: bool
    predicted_std_error: float | None
    twin_simulated: float
    difference: float
    difference_se: float
    estimate: float
    estimate_se: float
    within_3se_difference: bool
    long_twin: float = np.nan
    long_twin_se: float = np.nan
    trajectory_nrms: float = np.nan
    verdict: str = ""
    verdict_plain: str = ""
    detectable_plain: float = np.nan
    verdict_paired: str = ""
    detectable_paired: float = np.nan
    verdict_long_twin: str = ""
    detectable_long_twin: float = np.nan
    verdict_trajectory: str = ""
    detectable_trajectory: float = np.nan
    p_plain: float = np.nan
    p_paired: float = np.nan
    p_long_twin: float = np.nan
    estimate_note: str = ""

    @property
    def criterion_std_error(self) -> float:
        """The SE of the plain criterion: ``predicted_std_error`` + ``difference_se`` (module docstring)."""
        if self.predicted_std_error is None:
            return self.std_error
        return self.predicted_std_error + self.difference_se


COVARIANCE_COLUMNS = ("method", "n_c", "feedback", "rho", "quantity", "analytic_continuous", "analytic_sampled",
                      "simulated", "std_error", "within_3se", "predicted_std_error", "twin_simulated", "difference",
                      "difference_se", "estimate", "estimate_se", "within_3se_difference", "long_twin",
                      "long_twin_se", "trajectory_nrms", "verdict", "verdict_plain", "detectable_plain",
                      "verdict_paired", "detectable_paired", "verdict_long_twin", "detectable_long_twin",
                      "verdict_trajectory", "detectable_trajectory", "p_plain", "p_paired", "p_long_twin",
                      "estimate_note")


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


#: Why an estimate is withheld (``CovarianceRow.estimate_note``).
ESTIMATE_WITHHELD = ("withheld: the twin's long run failed its check against the analytic value (the control "
                     "variate (b) + (c) - (d) would carry the twin's error)")
#: The checks of every row (``harness.stages.verdicts``).
CHECKS = checks.CHECKS
#: Sources of the paired batch sums (``BatchStats``): MuJoCo, then the linear twin.
SOURCES = ("mujoco", "twin")


class BatchStats:
    """Per-channel sums of squares of MuJoCo and of the twin in equal batches after the burn-in.

    Parameters
    ----------
    n_batches : number of batches; batch_ticks : ticks per batch.
    n_y, n_u : numbers of sensors and actuators.
    """

    def __init__(self, n_batches: int, batch_ticks: int, n_y: int, n_u: int) -> None:
        self.n_batches, self.batch_ticks, self.n_y = n_batches, batch_ticks, n_y
        # [source, batch, channel]: channels are the sensors, then the actuators
        self.sums = np.zeros((len(SOURCES), n_batches, n_y + n_u))
        self.count = 0
        self.trace_t: list[float] = []
        self.trace: list[np.ndarray] = []  # per block: (source, {sigma_y, sigma_u}) running means
        # sample by sample over the batches: sum (MuJoCo - twin)^2 and sum twin^2 per channel
        self.diff_sq = np.zeros(n_y + n_u)
        self.twin_sq = np.zeros(n_y + n_u)

    def add(self, t: np.ndarray, y: np.ndarray, u: np.ndarray, y_twin: np.ndarray, u_twin: np.ndarray) -> None:
        """Add the ticks of one block, MuJoCo's and the twin's.

        Squares of y and u are summed per channel into the batch of each tick
        (``batch_ticks`` ticks per batch, counted from the first added tick; ticks
        past the last batch are dropped), and the running sigma_y, sigma_u
        estimates of both at ``t[-1]`` are appended to the traces.

        Parameters
        ----------
        t : (n,) array
            Tick times of the block, s; only ``t[-1]`` is kept (``trace_t``).
        y, y_twin : (n, n_y) arrays
            All velocity sensors at the ticks, m/s (MuJoCo, twin).
        u, u_twin : (n, n_u) arrays
            Actuator forces at the ticks, N (MuJoCo, twin).
        """
        idx = (self.count + np.arange(len(t))) // self.batch_ticks
        keep = idx < self.n_batches
        for i, (yy, uu) in enumerate(((y, u), (y_twin, u_twin))):
            np.add.at(self.sums[i], idx[keep], np.hstack([yy, uu])[keep] ** 2)
        twin = np.hstack([y_twin, u_twin])[keep]
        self.diff_sq += ((np.hstack([y, u])[keep] - twin) ** 2).sum(axis=0)
        self.twin_sq += (twin ** 2).sum(axis=0)
        self.count += len(t)
        self.trace_t.append(float(t[-1]))
        n = min(self.count, self.n_batches * self.batch_ticks)
        tot = self.sums.sum(axis=1)
        self.trace.append(np.stack([tot[:, :self.n_y].sum(axis=1), tot[:, self.n_y:].sum(axis=1)], axis=1) / n)

    @property
    def complete_batches(self) -> int:
        return min(self.count // self.batch_ticks, self.n_batches)

    def trajectory_nrms(self) -> np.ndarray:
        """(2 + n_y + n_u,) sample-by-sample sqrt(sum (MuJoCo - twin)^2 / sum twin^2): all sensors, all
        actuators, then each channel (the order of ``estimates``)."""
        n = self.n_y
        d, t = self.diff_sq, self.twin_sq
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.sqrt(np.r_[d[:n].sum() / t[:n].sum(), d[n:].sum() / t[n:].sum(), d / t])

    def estimates(self) -> statistics.PairedBatchMeans:
        """Paired batch means of MuJoCo (a) and the twin (b) over the complete batches.

        Returns
        -------
        moms.statistics.PairedBatchMeans
            (2 + n_y + n_u,) arrays: sigma_y ((m/s)^2), sigma_u (N^2), then each sensor's
            and actuator's variance.
        """
        nb = self.complete_batches
        means = self.sums[:, :nb] / self.batch_ticks
        sy = means[:, :, :self.n_y].sum(axis=2, keepdims=True)
        su = means[:, :, self.n_y:].sum(axis=2, keepdims=True)
        q = np.concatenate([sy, su, means], axis=2)
        return statistics.paired_batch_means(q[0], q[1])


#: A sink factory: given a plan, a context manager yielding the per-block callback.
SinkFactory = Callable[[CasePlan], AbstractContextManager[Callable[[sim.LoopBlock], None]]]


def plan_case(case: Case, model: IdentifiedModel, plant: PlantResult, cfg: ClosedLoopConfig,
              control_cfg: ControlConfig, *, truth_modal: StateSpace) -> CasePlan | CaseResult:
    """Design and analyse a case and choose its length; a ``CaseResult`` if it cannot be simulated.

    Length: ``cfg.duration_s`` if > 0, else the longer of (i) the predicted standard
    error of MuJoCo's own time averages (``moms.statistics.trace_estimator_variance``
    of the loop) reaching ``cfg.target_rel_se`` for sigma_y and sigma_u and (ii)
    ``MIN_RUN_TIME_CONSTANTS`` slowest closed-loop time constants, capped at
    ``cfg.max_duration_s``, in ``cfg.n_batches`` equal batches. The combined estimate's error (the
    MuJoCo - twin difference) has no analytic prediction; it is a small fraction of
    (i) (module docstring). Burn-in: ``cfg.burn_in_s`` from a stationary start; from
    rest, at least ``BURN_IN_TIME_CONSTANTS`` slowest closed-loop time constants.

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
    loop = lqg.assemble_sampled_loop(truth_modal, run_as)
    w = design.continuous.weights
    n_u, n_z = plant.truss.B_force.shape[1], len(fb.rows)
    e = np.diag(np.r_[np.full(n_u, w.w_intensity), np.full(n_z, w.v_intensity)]) / period  # Eq. (35)
    n_y = plant.truss.C_vel.shape[0]
    pred = {q: statistics.trace_estimator_variance(loop.a, loop.b, loop.c[sl], loop.d[sl], e)
            for q, sl in (("sigma_y", slice(0, n_y)), ("sigma_u", slice(n_y, None)))}
    per_channel = tuple(statistics.trace_estimator_variance(loop.a, loop.b, loop.c[[i]], loop.d[[i]], e)
                        for i in range(loop.c.shape[0]))   # y rows, then u rows
    tau = -1.0 / samp.max_real_pole
    if cfg.duration_s > 0:
        n_req = int(round(cfg.duration_s / period))
    else:
        n_batch_floor = int(np.ceil(MIN_RUN_TIME_CONSTANTS * tau / period))
        n_req = min(max(*(p.samples_for(cfg.target_rel_se) for p in pred.values()), n_batch_floor),
                    int(round(cfg.max_duration_s / period)))
    n_ticks = max(n_req // cfg.n_batches, 1) * cfg.n_batches
    if cfg.start == START_REST:
        # From rest the covariance approaches the stationary one as exp(-2 t / tau) for the slowest
        # closed-loop pole. BURN_IN_TIME_CONSTANTS tau leaves a deficit of e^-6 = 0.25 %, i.e. a bias
        # of the time average below 0.25 % * (tau / 2) / T, negligible against the standard error.
        burn = int(round(max(cfg.burn_in_s, BURN_IN_TIME_CONSTANTS * tau) / period))
    else:
        burn = int(round(cfg.burn_in_s / period))  # stationary from tick 0: only an explicit burn-in
    return CasePlan(case=case, method_label=label["method_label"], n_c=label["n_c"], rho=cfg.rho, period_s=period,
                    rom=r.system, design=design, feedback_rows=tuple(fb.rows), continuous=cont, sampled=samp,
                    loop=loop, predicted_y=pred["sigma_y"], predicted_u=pred["sigma_u"],
                    predicted_channels=per_channel, n_ticks=n_ticks,
                    burn_ticks=burn, slowest_time_constant_s=tau, start=cfg.start,
                    modal_to_physical=_modal_to_physical(plant, truth_modal), delay_ticks=cfg.delay_ticks)


def _modal_to_physical(plant: PlantResult, truth_modal: StateSpace) -> np.ndarray:
    """T with [q; q'] = T x_modal: the transform ``lqg.to_modal_coordinates`` applies to the truth.

    ``moms.lqg`` keeps the transform private; it is recomputed here (deterministic) and
    checked against ``truth_modal``, so a truth in other coordinates is refused rather
    than started from a wrong physical state.
    """
    truth = plant.truth.second_order.state_space()
    t, t_inv = lqg._modal_transform(truth.a)
    scale = max(np.abs(truth_modal.b).max(), np.abs(truth_modal.c).max())
    err = max(np.abs(t_inv @ truth.b - truth_modal.b).max(), np.abs(truth.c @ t - truth_modal.c).max())
    if not err <= 1e-9 * scale:
        raise ValueError(f"truth_modal differs from lqg.to_modal_coordinates(plant truth) by {err:.3g} "
                         f"(scale {scale:.3g}): pass that model")
    return t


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
    pair = _simulate_pair(plan, plant, cfg, rng=rng, initial_rng=initial_rng, scale=1.0, faults=faults,
                          truth_modal=truth_modal, sink=sink, cancel=cancel, progress=progress, external=external)
    long = _long_twin(plan, cfg, rng=long_rng, faults=faults, truth_modal=truth_modal, cancel=cancel)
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
    scales, batches = [1.0], [_batch_differences(pair.stats, k) / row.analytic_sampled]
    for s in checks.CAUSE_INTENSITY_SCALES:
        if progress is not None:
            progress.line(f"{plan.case.name}: cause diagnosis: rerunning MuJoCo and twin at intensity x{s:g}")
        again = _simulate_pair(plan, plant, cfg, rng=copy.deepcopy(reruns[0]), initial_rng=copy.deepcopy(reruns[1]),
                               scale=s, faults=faults, truth_modal=truth_modal, sink=None, cancel=cancel, progress=None)
        scales.append(s)
        batches.append(_batch_differences(again.stats, k) / (s * row.analytic_sampled))
    *_, pred = _quantities(plan, plant.truss)[k]
    kappa = batch_kappa(pred, pair.stats.complete_batches, pair.stats.batch_ticks)
    cause = checks.attribute_cause(row.quantity, np.array(scales), np.column_stack(batches),
                                   se_scale=1.0 / np.sqrt(kappa))
    return dataclasses.replace(res, cause=cause.cause, cause_text=cause.text(), cause_exponent=cause.exponent,
                               cause_ci_low=cause.ci_low, cause_ci_high=cause.ci_high)


@dataclass(frozen=True, eq=False)
class _PairRun:
    stats: BatchStats
    wall_s: float
    twin_wall_s: float


def _noise_cov(plan: CasePlan, *, scale: float, faults: LoopFaults) -> tuple[np.ndarray, np.ndarray]:
    """(W, V) intensities of the simulated loop, N^2 s and (m/s)^2 s: the design's x ``scale``, V x the fault."""
    w = plan.design.continuous.weights
    n_u, n_z = plan.design.continuous.G.shape[0], len(plan.feedback_rows)
    return (scale * w.w_intensity * np.eye(n_u),
            scale * faults.sensor_noise_scale ** 2 * w.v_intensity * np.eye(n_z))


def _simulated_loop(plan: CasePlan, faults: LoopFaults, truth_modal: StateSpace | None) -> tuple[
        StateSpace, sim.DiscreteController]:
    """The linear loop the twins run and the controller MuJoCo runs: ``plan``'s, or with the controller faults.

    ``truth_modal`` (the continuous truth in modal coordinates) is needed when the twins run a faulted controller.
    """
    if not faults.controller:
        return plan.loop, plan.controller
    design = sim_faults.faulty_design(plan.design, faults)
    c = design.controller
    ctrl = sim.DiscreteController(a=c.a, b=c.b, c=c.c, d=c.d, dt_s=plan.period_s,
                                  feedback_rows=np.array(design.continuous.feedback_rows))
    if not faults.twin_controller:
        return plan.loop, ctrl
    return lqg.assemble_sampled_loop(truth_modal, design), ctrl


def _simulate_pair(plan: CasePlan, plant: PlantResult, cfg: ClosedLoopConfig, *, rng: np.random.Generator,
                   initial_rng: np.random.Generator | None, scale: float, faults: LoopFaults,
                   truth_modal: StateSpace | None, sink: Callable[[sim.LoopBlock], None] | None,
                   cancel: CancelToken | None, progress: Reporter | None,
                   external: sim.ExternalController | None = None) -> _PairRun:
    """MuJoCo and its twin on the same noise (intensities x ``scale``) from the same (scaled) initial state."""
    period, truss = plan.period_s, plant.truss
    n_u, n_y = truss.B_force.shape[1], truss.C_vel.shape[0]
    big_w, big_v = _noise_cov(plan, scale=scale, faults=faults)
    noise = sim.NoiseSource(W=big_w, V=big_v, dt_s=period, rng=rng)
    loop, controller = _simulated_loop(plan, faults, truth_modal)
    s0 = np.sqrt(scale) * plan.initial_state(initial_rng)
    q0, v0, xi0 = plan.physical_state(s0)
    # a late-update controller's extra states start at 0
    xi0 = np.r_[xi0, np.zeros(controller.a.shape[0] - xi0.size)]
    twin = sim.LinearTwin(loop, n_y=n_y, s0=np.r_[s0, np.zeros(loop.n_states - s0.size)])
    stats = BatchStats(cfg.n_batches, plan.n_ticks // cfg.n_batches, n_y, n_u)
    t0 = time.perf_counter()
    twin_wall = [0.0]
    name, burn = plan.case.name, plan.burn_ticks
    counters = contextlib.ExitStack()
    phase: dict[str, Callable[[int], None] | None] = {"burn": None, "measured": None}

    def tick_progress(done: int, total: int) -> None:
        if progress is None:
            return
        if done <= burn and burn:
            if phase["burn"] is None:
                phase["burn"] = counters.enter_context(progress.counter(f"{name} burn-in", burn * period,
                                                                        unit="s simulated", scale=period))
            phase["burn"](done)
            return
        if phase["measured"] is None:
            counters.close()  # the burn-in counter's last line
            phase["measured"] = counters.enter_context(progress.counter(
                f"{name} measured", plan.n_ticks * period, unit="s simulated", scale=period))
        phase["measured"](done - burn)

    def on_block(b: sim.LoopBlock) -> None:
        if sink is not None:
            sink(b)
        tw = time.perf_counter()
        y_twin, u_twin = twin.step(b.w, b.v)  # the same noise, burn-in included: the loops stay paired
        if not b.burn_in:
            stats.add(b.t_s, b.y, b.u, y_twin, u_twin)
        twin_wall[0] += time.perf_counter() - tw

    with counters:
        sim.simulate(sim_faults.faulty_plant(plant.plant, faults), controller, noise, n_ticks=plan.n_ticks,
                     burn_in_ticks=plan.burn_ticks, on_block=on_block, progress=tick_progress, cancel=cancel,
                     q0=q0, v0=v0, xi0=xi0, sensor_gain=sim_faults.sensor_gain(n_y, faults),
                     actuator_cubic_per_n2=faults.actuator_cubic_per_n2, external=external)
    return _PairRun(stats=stats, wall_s=time.perf_counter() - t0, twin_wall_s=twin_wall[0])


def _quantities(plan: CasePlan, truss) -> list[tuple[str, float, float, TraceEstimatorVariance]]:
    """(name, (a), (b), exact prediction) of every row: sigma_y, sigma_u, each sensor, each actuator."""
    cont, samp = plan.continuous, plan.sampled
    quantities = [("sigma_y", cont.sigma_y, samp.sigma_y, plan.predicted_y),
                  ("sigma_u", cont.sigma_u, samp.sigma_u, plan.predicted_u)]
    n_y = len(truss.sensor_names)
    quantities += [(ch, float(cont.y_var[i]), float(samp.y_var[i]), plan.predicted_channels[i])
                   for i, ch in enumerate(truss.sensor_names)]
    quantities += [(ch, float(cont.u_var[i]), float(samp.u_var[i]), plan.predicted_channels[n_y + i])
                   for i, ch in enumerate(truss.actuator_names)]
    return quantities


def _batch_differences(stats: BatchStats, i: int) -> np.ndarray:
    """(n_batches,) per-batch MuJoCo - twin of row ``i`` (sigma_y: 0, sigma_u: 1, then each channel)."""
    nb = stats.complete_batches
    means = stats.sums[:, :nb] / stats.batch_ticks
    part = (slice(0, stats.n_y), slice(stats.n_y, None))[i] if i < 2 else slice(i - 2, i - 1)
    return means[0, :, part].sum(axis=1) - means[1, :, part].sum(axis=1)


@dataclass(frozen=True, eq=False)
class LongTwinCheck:
    """The long twin's value and exact SE for every row, and its size.

    Attributes
    ----------
    value, se : (n_q,) in row order (sigma_y, sigma_u, channels), units of the rows.
    chains, observed_ticks, stride_ticks : the run's size; wall_s : its wall time, s.
    """

    value: np.ndarray
    se: np.ndarray
    chains: int
    observed_ticks: int
    stride_ticks: int
    wall_s: float


def _long_twin(plan: CasePlan, cfg: ClosedLoopConfig, *, rng: np.random.Generator, faults: LoopFaults,
               truth_modal: StateSpace | None, cancel: CancelToken | None) -> LongTwinCheck:
    """The long run of the twin alone, sized for an exact SE <= ``cfg.long_twin_rel_se`` of sigma_y and sigma_u.

    The SE and the length come from the *analysed* loop (``plan.loop``, the design's noise): the
    check must not know of a fault; the chains run the loop as simulated (``_simulated_loop``).
    Each chain starts from a draw of N(0, X) of the analysed loop and is burnt in for
    ``BURN_IN_TIME_CONSTANTS`` tau (a loop with other states starts off its stationary state).
    """
    t0 = time.perf_counter()
    period, stride, m = plan.period_s, LONG_TWIN_STRIDE_TICKS, LONG_TWIN_CHAINS
    n_y = plan.loop.c.shape[0] - plan.design.continuous.G.shape[0]
    nominal_w, nominal_v = _noise_cov(plan, scale=1.0, faults=NO_FAULTS)
    big_w, big_v = _noise_cov(plan, scale=1.0, faults=faults)
    nominal = sim_long_twin.strided_process(plan.loop, _tick_cov(nominal_w, nominal_v, period), stride=stride)
    rows = [slice(0, n_y), slice(n_y, None)] + [[i] for i in range(plan.loop.c.shape[0])]
    pred = [statistics.trace_estimator_variance(nominal.phi, nominal.gamma, nominal.h[r], nominal.j[r], nominal.e)
            for r in rows]
    target = cfg.long_twin_rel_se
    n_obs = int(np.ceil(max(p.samples_for(target) for p in pred[:2]) / m))
    while any(np.sqrt(p.variance_of_mean(n_obs) / m) > target * p.mean for p in pred[:2]):
        n_obs = int(np.ceil(1.2 * n_obs))  # the asymptotic size is an upper bound as a rule; make sure
    loop, _ = _simulated_loop(plan, faults, truth_modal)
    run_proc = sim_long_twin.strided_process(loop, _tick_cov(big_w, big_v, period), stride=stride)
    s0 = np.array([statistics.stationary_draw(plan.sampled.X, rng) for _ in range(m)])
    s0 = np.hstack([s0, np.zeros((m, loop.n_states - s0.shape[1]))])
    burn = int(np.ceil(BURN_IN_TIME_CONSTANTS * plan.slowest_time_constant_s / (period * stride)))
    run = sim_long_twin.run_long_twin(run_proc, s0, rng, n_ticks=n_obs, burn_ticks=burn, cancel=cancel)
    ms = run.mean_square
    value = np.r_[ms[:n_y].sum(), ms[n_y:].sum(), ms]
    se = np.array([np.sqrt(p.variance_of_mean(n_obs) / m) for p in pred])
    return LongTwinCheck(value=value, se=se, chains=m, observed_ticks=n_obs, stride_ticks=stride,
                         wall_s=time.perf_counter() - t0)


def _tick_cov(big_w: np.ndarray, big_v: np.ndarray, period_s: float) -> np.ndarray:
    """Covariance of [w_k; v_k] per tick: blkdiag(W, V) / T_c (Eq. 35, as ``NoiseSource`` draws them)."""
    n_u = big_w.shape[0]
    e = np.zeros((n_u + big_v.shape[0],) * 2)
    e[:n_u, :n_u], e[n_u:, n_u:] = big_w, big_v
    return e / period_s  # Eq. (35)


def _case_result(plan: CasePlan, truss, stats: BatchStats, wall: float, twin_wall: float, *, long: LongTwinCheck,
                 alpha: float) -> CaseResult:
    est = stats.estimates()
    samp = plan.sampled
    label = dict(method=plan.method_label, n_c=plan.n_c, feedback=plan.case.feedback, rho=plan.rho)
    quantities = _quantities(plan, truss)
    nb, bt = stats.complete_batches, stats.batch_ticks
    # every quantity (sigma_y, sigma_u and each channel) has its exact prediction and batch-means bias kappa
    kappa = [batch_kappa(p, nb, bt) for *_, p in quantities]
    pred = np.array([p.finite_standard_error(nb * bt) for *_, p in quantities])
    diff_se = est.difference_std_error / np.sqrt(kappa)  # batch-means bias removed (module docstring)
    analytic = np.array([b for _, _, b, _ in quantities])
    nrms = stats.trajectory_nrms()
    chk = checks.check_case(analytic=analytic, simulated=est.mean_a, predicted_se=pred,
                            difference=est.difference, difference_se=diff_se, long_twin=long.value,
                            long_twin_se=long.se, nrms=nrms, n_batches=nb, alpha=alpha)
    rows = []
    for i, (q, a_val, b_val, p) in enumerate(quantities):
        sim_v, se = float(est.mean_a[i]), float(est.std_error_a[i])
        diff, dse = float(est.difference[i]), float(diff_se[i])
        per_check = {}
        for k in CHECKS:
            per_check[f"verdict_{k}"] = str(chk.verdict[k][i])
            per_check[f"detectable_{k}"] = float(chk.detectable[k][i])
        for k in checks.STATISTICAL_CHECKS:
            per_check[f"p_{k}"] = float(chk.p[k][i])
        twin_ok = per_check["verdict_long_twin"] != FAILED
        rows.append(CovarianceRow(**label, quantity=q, analytic_continuous=a_val, analytic_sampled=b_val,
                                  simulated=sim_v, std_error=se,
                                  within_3se=bool(abs(sim_v - b_val) <= N_SE * (pred[i] + dse)),
                                  predicted_std_error=float(pred[i]), twin_simulated=float(est.mean_b[i]),
                                  difference=diff, difference_se=dse,
                                  estimate=b_val + diff if twin_ok else np.nan, estimate_se=dse,
                                  within_3se_difference=bool(abs(diff) <= N_SE * dse),
                                  long_twin=float(long.value[i]), long_twin_se=float(long.se[i]),
                                  trajectory_nrms=float(nrms[i]),
                                  verdict=checks.overall([per_check[f"verdict_{k}"] for k in CHECKS]),
                                  estimate_note="" if twin_ok else ESTIMATE_WITHHELD, **per_check))
    trace = np.array(stats.trace)  # (n_blocks, source, quantity)
    period = plan.period_s
    return CaseResult(name=plan.case.name, method_label=plan.method_label, n_c=plan.n_c, feedback=plan.case.feedback,
                      rho=plan.rho, status=SIMULATED, failure="", spectral_radius=plan.sampled.spectral_radius,
                      rows=tuple(rows), start=plan.start, simulated_s=plan.n_ticks * period,
                      burn_in_s=plan.burn_ticks * period, slowest_time_constant_s=plan.slowest_time_constant_s,
                      wall_s=wall, ticks_per_s=(plan.n_ticks + plan.burn_ticks) / wall, twin_wall_s=twin_wall,
                      batch_lag1_corr=float(est.lag1_corr_a[0]),
                      batch_lag1_corr_difference=float(est.lag1_corr_difference[0]),
                      batch_kappa_sigma_y=kappa[0], batch_kappa_sigma_u=kappa[1],
                      finding=_finding(rows[:2], kappa=kappa[:2], batch_s=stats.batch_ticks * period),
                      trace_t_s=np.array(stats.trace_t), trace_sigma_y=trace[:, 0, 0], trace_sigma_u=trace[:, 0, 1],
                      trace_twin_sigma_y=trace[:, 1, 0], trace_twin_sigma_u=trace[:, 1, 1],
                      trace_estimate_sigma_y=samp.sigma_y + trace[:, 0, 0] - trace[:, 1, 0],
                      trace_estimate_sigma_u=samp.sigma_u + trace[:, 0, 1] - trace[:, 1, 1],
                      verdict=checks.overall([r.verdict for r in rows]), long_twin_chains=long.chains,
                      long_twin_observed_ticks=long.observed_ticks, long_twin_stride_ticks=long.stride_ticks,
                      long_twin_wall_s=long.wall_s)


def batch_kappa(pred: TraceEstimatorVariance, n_batches: int, batch_ticks: int) -> float:
    """Expected raw batch-means variance over the true variance of a stationary average (exact).

    Parameters
    ----------
    pred : the quantity's ``TraceEstimatorVariance`` (the twin's series).
    n_batches : complete batches (>= 2).
    batch_ticks : ticks per batch.

    Returns
    -------
    kappa = E[SE_BM^2] / Var(mean) (``TraceEstimatorVariance.batch_means_variance``), > 0.
    """
    kappa = pred.batch_means_variance(n_batches, batch_ticks) / pred.variance_of_mean(n_batches * batch_ticks)
    if not kappa > 0:
        raise ValueError(f"batch-means kappa = {kappa!r} for {n_batches} batches of {batch_ticks} ticks: must be > 0")
    return float(kappa)


def _finding(rows: list[CovarianceRow], *, kappa: list[float], batch_s: float) -> str:
    """The significant MuJoCo - twin differences of sigma_y / sigma_u as a sentence, else ``""``.

    Batches so short (a fixed short ``duration_s``) that the batch-means bias correction is
    large (kappa < ``MIN_BATCH_KAPPA``) leave the standard error uncertain; the sentence then says so.
    """
    parts = [f"{r.quantity} MuJoCo - twin = {100 * r.difference / r.analytic_sampled:+.3g} % of (b) "
             f"(± {100 * r.difference_se / r.analytic_sampled:.2g} %, {abs(r.difference) / r.difference_se:.1f} SE)"
             for r in rows if r.verdict_paired == FAILED]
    if not parts:
        return ""
    text = ("MuJoCo differs significantly from its linear twin: " + "; ".join(parts) + ". "
            "The combined estimate includes it; (b) does not.")
    if min(kappa) < MIN_BATCH_KAPPA:
        text += (f" Caution: batches of {batch_s:.3g} s are so short against the loop's correlation time that raw "
                 f"batch means would see only {100 * min(kappa):.0f} % of the variance; the standard error is "
                 "corrected for that but uncertain, and the difference may not be significant (use the automatic "
                 "length, duration_s = 0).")
    return text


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
    sinks : the sink factory (picklable, e.g. ``harness.io.recording.CaseSinks``), or None.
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


def check_text(row: CovarianceRow, check: str) -> str:
    """``"<check> passed (detects >= x %)"`` / ``"<check> FAILED (...)"`` for one row.

    Parameters
    ----------
    row : a covariance row with verdicts.
    check : one of ``CHECKS``.
    """
    v = getattr(row, f"verdict_{check}")
    size = getattr(row, f"detectable_{check}")
    power = (f"NRMS {row.trajectory_nrms:.2g} vs limit {size:.2g}" if check == "trajectory"
             else f"detects >= {100 * size:.2g} %")
    return f"{check} {'FAILED' if v == FAILED else v} ({power})"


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
    results: list[CaseResult | None] = []
    jobs: list[CaseJob] = []
    where: list[int] = []
    for text in cfg.cases:
        case = parse_case(text)
        plan = plan_case(case, model, plant, cfg, control_cfg, truth_modal=truth_modal)
        if isinstance(plan, CaseResult):
            if progress:
                why = plan.failure if plan.status == DESIGN_FAILED else f"spectral radius {plan.spectral_radius:.6f}"
                progress.line(f"{case.name}: {plan.status} ({why}); not simulated")
            results.append(plan)
            continue
        stream = f"closed-loop/{case.name}"
        where.append(len(results))
        results.append(None)
        jobs.append(CaseJob(plan=plan, plant=plant, cfg=cfg, rng=rngs(stream),
                            initial_rng=rngs(f"{stream}/{INITIAL_STATE_STREAM}"), sinks=sinks,
                            long_rng=rngs(f"{stream}/{LONG_TWIN_STREAM}"), faults=faults))
    # Bonferroni over the cases, Holm within each: the run's family-wise false-alarm rate <= FAMILY_ALPHA
    jobs = [dataclasses.replace(j, alpha=checks.FAMILY_ALPHA / len(jobs)) for j in jobs]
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
        say = progress.line if progress is not None else (lambda text: None)
        if workers > 1 and len(jobs) > 1 and progress is not None:
            progress.line(f"{len(jobs)} cases on {min(workers, len(jobs))} worker processes")
        if workers > 1 and len(jobs) > 1:
            process_map(run_case_job, jobs, workers=workers, cancel=cancel, on_result=on_result, on_message=say)
        else:  # here, with this process's progress (bars on a terminal)
            for k, job in enumerate(jobs):
                with (job.sinks or _no_sink)(job.plan) as sink:
                    res = run_case(job.plan, job.plant, job.cfg, rng=job.rng, initial_rng=job.initial_rng,
                                   sink=sink, cancel=cancel, progress=progress, long_rng=job.long_rng,
                                   faults=job.faults, alpha=job.alpha)
                on_result(k, res)
                if cancel is not None:
                    cancel.check()
    return ClosedLoopResult(cases=tuple(results))
