"""Planning a closed-loop case (``harness.stages.closed_loop``): the loop as it runs, its predictions, its length.

``size_case`` turns a stable sampled-data design into a ``CasePlan``: the discrete closed loop at
the ticks (``moms.lqg.assemble_sampled_loop``), the exact variance of the twin's time averages
(``moms.statistics.trace_estimator_variance``), the simulated length and the burn-in. The
stage's module docstring says what these sizes serve.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass

import numpy as np

from harness.config import Case, ClosedLoopConfig
from harness.sim import closed_loop as sim
from harness.stages.plant import PlantResult
from moms import lqg, statistics
from moms.delay import delayed_controller
from moms.lqg import ClosedLoopCovariance, FeedbackSet, SampledLoopCovariance, SampledLqgDesign
from moms.statistics import TraceEstimatorVariance
from moms.types import StateSpace

#: Burn-in of a start from rest: at least this many slowest closed-loop time constants (see ``size_case``).
BURN_IN_TIME_CONSTANTS = 3.0
#: Automatic length: at least this many slowest closed-loop time constants tau (then ``n_batches``
#: batches of it). |y|^2 and the MuJoCo - twin difference carry the envelope of the slowest (0.1 %-damped,
#: nearly uncontrolled) mode, correlated over ~tau / 2, so batches shorter than a few tau are correlated
#: and their raw batch-means variance is low: exactly, for the twin's sigma_y on the default case (tau =
#: 7 s, ``TraceEstimatorVariance.batch_means_variance``), by a factor kappa = 0.90 at 10 batches of 1 tau,
#: 0.71 at 30 of tau / 3, 0.95 only at batches of 2 tau. ``difference_se`` is therefore the raw
#: batch-means SE divided by sqrt(kappa) of the twin's own series (``closed_loop_rows``), and 10 tau in 30
#: batches (29 degrees of freedom: the SE itself uncertain by ~13 %, against 24 % with 10) keeps the
#: default run's length and size.
MIN_RUN_TIME_CONSTANTS = 10.0
#: Initial states (``ClosedLoopConfig.start``).
START_STATIONARY = "stationary"
START_REST = "rest"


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


#: A sink factory: given a plan, a context manager yielding the per-block callback.
SinkFactory = Callable[[CasePlan], AbstractContextManager[Callable[[sim.LoopBlock], None]]]


def size_case(case: Case, plant: PlantResult, cfg: ClosedLoopConfig, *, method_label: str, rom: StateSpace,
              feedback: FeedbackSet, design: SampledLqgDesign, run_as: SampledLqgDesign,
              continuous: ClosedLoopCovariance, sampled: SampledLoopCovariance,
              truth_modal: StateSpace) -> CasePlan:
    """The plan of a stable case: its loop, the exact predictions, the simulated length and burn-in.

    Length: ``cfg.duration_s`` if > 0, else the longer of (i) the predicted standard
    error of MuJoCo's own time averages (``moms.statistics.trace_estimator_variance``
    of the loop) reaching ``cfg.target_rel_se`` for sigma_y and sigma_u and (ii)
    ``MIN_RUN_TIME_CONSTANTS`` slowest closed-loop time constants, capped at
    ``cfg.max_duration_s``, in ``cfg.n_batches`` equal batches. The combined estimate's error (the
    MuJoCo - twin difference) has no analytic prediction; it is a small fraction of
    (i) (``harness.stages.closed_loop``). Burn-in: ``cfg.burn_in_s`` from a stationary start; from
    rest, at least ``BURN_IN_TIME_CONSTANTS`` slowest closed-loop time constants.

    Parameters
    ----------
    case : the case.
    plant : sizes of the truss.
    cfg : closed-loop settings (rho, controller rate, lengths, batches, start, delay).
    method_label : the ROM method's label (as in Table 2).
    rom : the continuous ROM the controller was designed on.
    feedback : the case's feedback set.
    design : the sampled-data LQG design (without the delay).
    run_as : the design as the loop runs it (with the delay, ``moms.delay.with_delay``).
    continuous, sampled : the analytic covariances (a) and (b) of ``design`` and ``run_as``; ``sampled`` stable.
    truth_modal : the continuous truth in modal coordinates (``moms.lqg.to_modal_coordinates``, checked).
    """
    period = 1.0 / cfg.controller_rate_hz
    loop = lqg.assemble_sampled_loop(truth_modal, run_as)
    w = design.continuous.weights
    n_u, n_z = plant.truss.B_force.shape[1], len(feedback.rows)
    e = np.diag(np.r_[np.full(n_u, w.w_intensity), np.full(n_z, w.v_intensity)]) / period  # Eq. (35)
    n_y = plant.truss.C_vel.shape[0]
    pred = {q: statistics.trace_estimator_variance(loop.a, loop.b, loop.c[sl], loop.d[sl], e)
            for q, sl in (("sigma_y", slice(0, n_y)), ("sigma_u", slice(n_y, None)))}
    per_channel = tuple(statistics.trace_estimator_variance(loop.a, loop.b, loop.c[[i]], loop.d[[i]], e)
                        for i in range(loop.c.shape[0]))   # y rows, then u rows
    tau = -1.0 / sampled.max_real_pole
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
    return CasePlan(case=case, method_label=method_label, n_c=rom.n_states, rho=cfg.rho, period_s=period,
                    rom=rom, design=design, feedback_rows=tuple(feedback.rows), continuous=continuous, sampled=sampled,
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
