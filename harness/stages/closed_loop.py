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

Pass criteria per case: |(c) - (b)| <= 3 (``predicted_std_error`` + ``difference_se``), and
|(c) - (d)| <= 3 SE((c) - (d)).
A significant difference is reported as a finding (``CaseResult.finding``), not as
a failure: it is a property of the MuJoCo truss that the linear analysis omits. The
gap (a) - (b) is the sampling effect (held disturbance, discrete controller), O(T_c^2).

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
from harness.stages.control import rom
from harness.stages.identify import IdentifiedModel
from harness.stages.plant import PlantResult
from moms import lqg, reduction, statistics
from moms.delay import delay_aware_design, delayed_controller, with_delay
from moms.lqg import ClosedLoopCovariance, SampledLoopCovariance, SampledLqgDesign
from moms.statistics import TraceEstimatorVariance
from moms.types import StateSpace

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
#: Likely cause of a significant MuJoCo - twin difference, for the finding text.
#: Measured on MOMS:24:collocated: MuJoCo - twin is 1.1 % rms of y sample by sample at the paper's W
#: and 0.083 % with both noises scaled by 1e-2 (displacements 100x smaller), so ~0.08 % is the
#: amplitude-independent integration part (RK4 at h = 1e-4 s vs exact ZOH) and the rest the geometric one.
DIFFERENCE_CAUSE = ("likely the bars' geometric nonlinearity (MuJoCo's tendon forces act along the deformed bar "
                    "directions; the truth is their linearization at rest, an O(|q| / L) relative error that grows "
                    "with the noise level W: ~1 % of y sample by sample at the paper's W) rather than the RK4 "
                    "integration error (amplitude-independent, ~0.08 % of y sample by sample)")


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
    ``within_3se_difference`` |difference| <= 3 ``difference_se``.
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

    @property
    def criterion_std_error(self) -> float:
        """The SE of the plain criterion: ``predicted_std_error`` + ``difference_se`` (module docstring)."""
        if self.predicted_std_error is None:
            return self.std_error
        return self.predicted_std_error + self.difference_se


COVARIANCE_COLUMNS = ("method", "n_c", "feedback", "rho", "quantity", "analytic_continuous", "analytic_sampled",
                      "simulated", "std_error", "within_3se", "predicted_std_error", "twin_simulated", "difference",
                      "difference_se", "estimate", "estimate_se", "within_3se_difference")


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
    finding : a significant MuJoCo - twin difference of sigma_y or sigma_u (size, likely
        cause), else ``""``; a property of the plant, not a failure.
    trace_t_s : (n_blocks,) end time of each measured block, s.
    trace_sigma_y, trace_sigma_u : (n_blocks,) running MuJoCo estimates after each block.
    trace_twin_sigma_y, trace_twin_sigma_u : (n_blocks,) running twin estimates.
    trace_estimate_sigma_y, trace_estimate_sigma_u : (n_blocks,) running combined estimates,
        (b) + running MuJoCo - running twin.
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

    def summary(self) -> dict[str, object]:
        """JSON-able key figures (manifest)."""
        label = dict(method=self.method_label, n_c=self.n_c, feedback=self.feedback, rho=self.rho)
        if self.status == DESIGN_FAILED:
            return {**label, "status": self.status, "failure": self.failure}
        if self.status == UNSTABLE:
            return {**label, "status": self.status, "spectral_radius": self.spectral_radius}
        sy, su = self.rows[0], self.rows[1]
        keys = ("analytic_continuous", "analytic_sampled", "simulated", "std_error", "twin_simulated", "difference",
                "difference_se", "estimate", "estimate_se")
        return {**label, "status": self.status, "start": self.start, "wall_s": self.wall_s,
                "twin_wall_s": self.twin_wall_s, "ticks_per_s": self.ticks_per_s,
                "sigma_y": {k: getattr(sy, k) for k in keys}, "sigma_u": {k: getattr(su, k) for k in keys},
                "rel_se_sigma_y": sy.std_error / sy.simulated, "rel_se_sigma_u": su.std_error / su.simulated,
                "rel_se_estimate_sigma_y": sy.estimate_se / sy.estimate,
                "rel_se_estimate_sigma_u": su.estimate_se / su.estimate,
                "predicted_rel_se_sigma_y": sy.predicted_std_error / sy.analytic_sampled,
                "predicted_rel_se_sigma_u": su.predicted_std_error / su.analytic_sampled,
                "simulated_s": self.simulated_s, "burn_in_s": self.burn_in_s,
                "slowest_time_constant_s": self.slowest_time_constant_s,
                "within_3se": bool(sy.within_3se and su.within_3se),
                "within_3se_difference": bool(sy.within_3se_difference and su.within_3se_difference),
                "finding": self.finding, "batch_lag1_corr": self.batch_lag1_corr,
                "batch_lag1_corr_difference": self.batch_lag1_corr_difference,
                "batch_kappa_sigma_y": self.batch_kappa_sigma_y, "batch_kappa_sigma_u": self.batch_kappa_sigma_u,
                "std_error_over_predicted_sigma_y": sy.std_error / sy.predicted_std_error,
                "std_error_over_predicted_sigma_u": su.std_error / su.predicted_std_error}


@dataclass(frozen=True, eq=False)
class ClosedLoopResult:
    """All closed-loop cases of a run, in the configured order."""

    cases: tuple[CaseResult, ...]

    @property
    def rows(self) -> tuple[CovarianceRow, ...]:
        """Every covariance row, case after case."""
        return tuple(r for c in self.cases for r in c.rows)

    def summary(self) -> list[dict[str, object]]:
        """JSON-able key figures (manifest)."""
        return [c.summary() for c in self.cases]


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
        self.count += len(t)
        self.trace_t.append(float(t[-1]))
        n = min(self.count, self.n_batches * self.batch_ticks)
        tot = self.sums.sum(axis=1)
        self.trace.append(np.stack([tot[:, :self.n_y].sum(axis=1), tot[:, self.n_y:].sum(axis=1)], axis=1) / n)

    @property
    def complete_batches(self) -> int:
        return min(self.count // self.batch_ticks, self.n_batches)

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
             external: sim.ExternalController | None = None) -> CaseResult:
    """Simulate a planned case against the MuJoCo truss and its linear twin; estimate the covariances.

    Parameters
    ----------
    plan : from ``plan_case``.
    plant : the MuJoCo plant.
    cfg : closed-loop settings (number of batches).
    rng : Generator of the process and sensor noise (w first, then v, tick by tick);
        the twin gets the same draws.
    initial_rng : Generator of the stationary initial state (needed if ``plan.start`` is
        ``"stationary"``); MuJoCo and the twin start from the same draw.
    sink : called with every block (burn-in included), e.g. the MCAP/Rerun recorder.
    cancel : checked between blocks.
    progress : counts the burn-in, then the measured simulated seconds (bar or lines with ETA).
    external : an external controller (``harness.sil``) computing u in place of ``plan.controller``;
        the twin still runs ``plan.loop`` (the exported design), so the rows compare the external
        program with the analysis of the design it was given.
    """
    period, truss = plan.period_s, plant.truss
    w = plan.design.continuous.weights
    n_u, n_z = truss.B_force.shape[1], len(plan.feedback_rows)
    n_y = truss.C_vel.shape[0]
    noise = sim.NoiseSource(W=w.w_intensity * np.eye(n_u), V=w.v_intensity * np.eye(n_z), dt_s=period, rng=rng)
    s0 = plan.initial_state(initial_rng)
    q0, v0, xi0 = plan.physical_state(s0)
    twin = sim.LinearTwin(plan.loop, n_y=n_y, s0=s0)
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
        sim.simulate(plant.plant, plan.controller, noise, n_ticks=plan.n_ticks, burn_in_ticks=plan.burn_ticks,
                     on_block=on_block, progress=tick_progress, cancel=cancel, q0=q0, v0=v0, xi0=xi0,
                     external=external)
    wall = time.perf_counter() - t0
    return _case_result(plan, truss, stats, wall, twin_wall[0])


def _case_result(plan: CasePlan, truss, stats: BatchStats, wall: float, twin_wall: float) -> CaseResult:
    est = stats.estimates()
    cont, samp = plan.continuous, plan.sampled
    label = dict(method=plan.method_label, n_c=plan.n_c, feedback=plan.case.feedback, rho=plan.rho)
    quantities = [("sigma_y", cont.sigma_y, samp.sigma_y, plan.predicted_y),
                  ("sigma_u", cont.sigma_u, samp.sigma_u, plan.predicted_u)]
    n_y = len(truss.sensor_names)
    quantities += [(ch, float(cont.y_var[i]), float(samp.y_var[i]), plan.predicted_channels[i])
                   for i, ch in enumerate(truss.sensor_names)]
    quantities += [(ch, float(cont.u_var[i]), float(samp.u_var[i]), plan.predicted_channels[n_y + i])
                   for i, ch in enumerate(truss.actuator_names)]
    nb, bt = stats.complete_batches, stats.batch_ticks
    # every quantity (sigma_y, sigma_u and each channel) has its exact prediction and batch-means bias kappa
    kappa = [batch_kappa(p, nb, bt) for *_, p in quantities]
    rows = []
    for i, (q, a_val, b_val, p) in enumerate(quantities):
        sim_v, se = float(est.mean_a[i]), float(est.std_error_a[i])
        diff = float(est.difference[i])
        diff_se = float(est.difference_std_error[i]) / np.sqrt(kappa[i])  # batch-means bias removed (module docstring)
        pred = p.finite_standard_error(nb * bt)
        rows.append(CovarianceRow(**label, quantity=q, analytic_continuous=a_val, analytic_sampled=b_val,
                                  simulated=sim_v, std_error=se,
                                  within_3se=bool(abs(sim_v - b_val) <= N_SE * (pred + diff_se)),
                                  predicted_std_error=pred, twin_simulated=float(est.mean_b[i]), difference=diff,
                                  difference_se=diff_se, estimate=b_val + diff, estimate_se=diff_se,
                                  within_3se_difference=bool(abs(diff) <= N_SE * diff_se)))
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
                      trace_estimate_sigma_u=samp.sigma_u + trace[:, 0, 1] - trace[:, 1, 1])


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
             for r in rows if not r.within_3se_difference]
    if not parts:
        return ""
    text = ("MuJoCo differs significantly from its linear twin: " + "; ".join(parts) + f"; {DIFFERENCE_CAUSE}. "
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
    rng, initial_rng : the case's noise and initial-state Generators (``closed_loop``).
    sinks : the sink factory (picklable, e.g. ``harness.io.recording.CaseSinks``), or None.
    """

    plan: CasePlan
    plant: PlantResult
    cfg: ClosedLoopConfig
    rng: np.random.Generator
    initial_rng: np.random.Generator
    sinks: SinkFactory | None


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
                        cancel=context.cancel, progress=progress)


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


def closed_loop(model: IdentifiedModel, plant: PlantResult, cfg: ClosedLoopConfig, control_cfg: ControlConfig,
                *, rngs: Callable[[str], np.random.Generator], sinks: SinkFactory | None = None,
                on_case: Callable[[CaseResult], None] | None = None, cancel: CancelToken | None = None,
                progress: Reporter | None = None, workers: int = 1) -> ClosedLoopResult:
    """Every configured case: plan, simulate (with a sink per simulated case), estimate.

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
                            initial_rng=rngs(f"{stream}/{INITIAL_STATE_STREAM}"), sinks=sinks))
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
                                   sink=sink, cancel=cancel, progress=progress)
                on_result(k, res)
                if cancel is not None:
                    cancel.check()
    return ClosedLoopResult(cases=tuple(results))
