"""Stage 5, closed loop: each case's sampled-data LQG against the MuJoCo truss, with statistics.

Per case (ROM method, N_C, feedback set, rho):

(a) analytic, continuous: the paper's Eqs. 36-40 for the continuous compensator;
(b) analytic, sampled: the loop actually run (ZOH truth at T_c, discrete controller,
    sampled noises), discrete Lyapunov (``moms.lqg.evaluate_sampled_loop``);
(c) simulated: MuJoCo truss + discrete controller, sigma_y and sigma_u from the
    tick samples after the burn-in, with a batch-means standard error.

Pass criterion per case: |(c) - (b)| <= 3 standard errors. The gap (a) - (b) is
the sampling effect (held disturbance, discrete controller), O(T_c^2).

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
from harness.progress import Reporter
from harness.sim import closed_loop as sim
from harness.stages.control import rom
from harness.stages.identify import IdentifiedModel
from harness.stages.plant import PlantResult
from moms import lqg, reduction, statistics
from moms.lqg import ClosedLoopCovariance, SampledLoopCovariance, SampledLqgDesign
from moms.statistics import TraceEstimatorVariance
from moms.types import StateSpace

#: Burn-in of at least this many slowest closed-loop time constants (see ``plan_case``).
BURN_IN_TIME_CONSTANTS = 3.0
#: Pass criterion: simulated within this many standard errors of the sampled analytic value.
N_SE = 3.0
SIMULATED = "simulated"
DESIGN_FAILED = "design_failed"
UNSTABLE = "unstable"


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
    predicted_y, predicted_u : predicted variance of the sigma_y / sigma_u time averages.
    n_ticks, burn_ticks : measured and burn-in ticks.
    slowest_time_constant_s : -1 / max Re(pole) of the sampled loop, s.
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
    n_ticks: int
    burn_ticks: int
    slowest_time_constant_s: float

    @property
    def controller(self) -> sim.DiscreteController:
        """The discrete controller as the MuJoCo loop runs it."""
        c = self.design.controller
        return sim.DiscreteController(a=c.a, b=c.b, c=c.c, d=c.d, dt_s=self.period_s,
                                      feedback_rows=np.array(self.feedback_rows))


@dataclass(frozen=True)
class CovarianceRow:
    """One row of ``closed_loop/covariance.csv``: a quantity of a case, analytic and simulated.

    ``quantity`` is ``sigma_y``, ``sigma_u`` (traces, (m/s)^2 and N^2) or a sensor / actuator
    name (its variance). ``predicted_std_error`` is ``None`` for the per-channel rows.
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


COVARIANCE_COLUMNS = ("method", "n_c", "feedback", "rho", "quantity", "analytic_continuous", "analytic_sampled",
                      "simulated", "std_error", "within_3se", "predicted_std_error")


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
    simulated_s, burn_in_s : measured and burn-in simulated time, s.
    slowest_time_constant_s : of the sampled loop, s.
    wall_s, ticks_per_s : wall time of the simulation and its speed.
    batch_lag1_corr : lag-1 correlation of the sigma_y batch means (near 0: batches long enough).
    trace_t_s, trace_sigma_y, trace_sigma_u : running estimates after each block (figure).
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
    simulated_s: float
    burn_in_s: float
    slowest_time_constant_s: float
    wall_s: float
    ticks_per_s: float
    batch_lag1_corr: float
    trace_t_s: np.ndarray
    trace_sigma_y: np.ndarray
    trace_sigma_u: np.ndarray

    def summary(self) -> dict[str, object]:
        """JSON-able key figures (manifest)."""
        label = dict(method=self.method_label, n_c=self.n_c, feedback=self.feedback, rho=self.rho)
        if self.status == DESIGN_FAILED:
            return {**label, "status": self.status, "failure": self.failure}
        if self.status == UNSTABLE:
            return {**label, "status": self.status, "spectral_radius": self.spectral_radius}
        sy, su = self.rows[0], self.rows[1]
        keys = ("analytic_continuous", "analytic_sampled", "simulated", "std_error")
        return {**label, "status": self.status, "wall_s": self.wall_s, "ticks_per_s": self.ticks_per_s,
                "sigma_y": {k: getattr(sy, k) for k in keys}, "sigma_u": {k: getattr(su, k) for k in keys},
                "rel_se_sigma_y": sy.std_error / sy.simulated, "rel_se_sigma_u": su.std_error / su.simulated,
                "predicted_rel_se_sigma_y": sy.predicted_std_error / sy.analytic_sampled,
                "predicted_rel_se_sigma_u": su.predicted_std_error / su.analytic_sampled,
                "simulated_s": self.simulated_s, "burn_in_s": self.burn_in_s,
                "slowest_time_constant_s": self.slowest_time_constant_s,
                "within_3se": bool(sy.within_3se and su.within_3se), "batch_lag1_corr": self.batch_lag1_corr}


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


class BatchStats:
    """Per-channel sums of squares in equal batches after the burn-in (batch means).

    Parameters
    ----------
    n_batches : number of batches; batch_ticks : ticks per batch.
    n_y, n_u : numbers of sensors and actuators.
    """

    def __init__(self, n_batches: int, batch_ticks: int, n_y: int, n_u: int) -> None:
        self.n_batches, self.batch_ticks = n_batches, batch_ticks
        self.sum_y = np.zeros((n_batches, n_y))
        self.sum_u = np.zeros((n_batches, n_u))
        self.count = 0
        self.trace_t: list[float] = []
        self.trace_sy: list[float] = []
        self.trace_su: list[float] = []

    def add(self, t: np.ndarray, y: np.ndarray, u: np.ndarray) -> None:
        """Add the ticks of one block: t (n,) s, y (n, n_y) m/s, u (n, n_u) N.

        Squares of y and u are summed per channel into the batch of each tick
        (``batch_ticks`` ticks per batch, counted from the first added tick), and the
        running sigma_y, sigma_u estimates at ``t[-1]`` are appended to the traces.

        Parameters
        ----------
        t : (n,) array
            Tick times of the block, s; only ``t[-1]`` is kept (``trace_t``).
        y : (n, n_y) array
            All velocity sensors at the ticks, m/s.
        u : (n, n_u) array
            Actuator forces at the ticks, N.
        """
        idx = (self.count + np.arange(len(t))) // self.batch_ticks
        np.add.at(self.sum_y, idx, y**2)
        np.add.at(self.sum_u, idx, u**2)
        self.count += len(t)
        self.trace_t.append(float(t[-1]))
        self.trace_sy.append(float(self.sum_y.sum() / self.count))
        self.trace_su.append(float(self.sum_u.sum() / self.count))

    @property
    def complete_batches(self) -> int:
        return self.count // self.batch_ticks

    def estimates(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per quantity: (estimate, standard error) from the complete batches."""
        nb = self.complete_batches
        by = self.sum_y[:nb] / self.batch_ticks
        bu = self.sum_u[:nb] / self.batch_ticks
        out = {}
        for name, b in (("sigma_y", by.sum(axis=1)), ("sigma_u", bu.sum(axis=1))):
            out[name] = (b.mean(), b.std(ddof=1) / np.sqrt(nb))
        out["y_var"] = (by.mean(axis=0), by.std(axis=0, ddof=1) / np.sqrt(nb))
        out["u_var"] = (bu.mean(axis=0), bu.std(axis=0, ddof=1) / np.sqrt(nb))
        # lag-1 correlation of the batch means of sigma_y: near 0 if batches are long enough
        b = by.sum(axis=1) - by.sum(axis=1).mean()
        out["batch_lag1_corr"] = (np.array(float(b[1:] @ b[:-1] / (b @ b))) if nb > 2 else np.array(np.nan),
                                  np.array(np.nan))
        return out


#: A sink factory: given a plan, a context manager yielding the per-block callback.
SinkFactory = Callable[[CasePlan], AbstractContextManager[Callable[[sim.LoopBlock], None]]]


def plan_case(case: Case, model: IdentifiedModel, plant: PlantResult, cfg: ClosedLoopConfig,
              control_cfg: ControlConfig, *, truth_modal: StateSpace) -> CasePlan | CaseResult:
    """Design and analyse a case and choose its length; a ``CaseResult`` if it cannot be simulated.

    Parameters
    ----------
    case : the case.
    model : the identified model (the ROM is built from it).
    plant : feedback sets and sizes of the truss.
    cfg : closed-loop settings (rho, controller rate, lengths, batches).
    control_cfg : weights and intensities (Eqs. 33, 35) and the MT-MSM ordering.
    truth_modal : the continuous truth in modal coordinates (accurate Lyapunov solutions).
    """
    period = 1.0 / cfg.controller_rate_hz
    r = rom(model, case.method, case.n_c, msm_equation=control_cfg.msm_equation)
    fb = plant.feedback_set(case.feedback)
    design = lqg.design_sampled_lqg(r.system, feedback=fb, rho=cfg.rho, period_s=period, weights=control_cfg.weights)
    label = dict(name=case.name, method_label=reduction.METHOD_LABELS[case.method], n_c=r.system.n_states,
                 feedback=case.feedback, rho=cfg.rho)
    if not design.ok:
        return _not_simulated(label, DESIGN_FAILED, failure=design.failure, spectral_radius=np.nan)
    cont = lqg.evaluate_closed_loop(truth_modal, design.continuous)
    samp = lqg.evaluate_sampled_loop(truth_modal, design)
    if not samp.stable:
        return _not_simulated(label, UNSTABLE, failure="", spectral_radius=samp.spectral_radius)
    loop = lqg.assemble_sampled_loop(truth_modal, design)
    w = design.continuous.weights
    n_u, n_z = plant.truss.B_force.shape[1], len(fb.rows)
    e = np.diag(np.r_[np.full(n_u, w.w_intensity), np.full(n_z, w.v_intensity)]) / period
    n_y = plant.truss.C_vel.shape[0]
    pred = {q: statistics.trace_estimator_variance(loop.a, loop.b, loop.c[sl], loop.d[sl], e)
            for q, sl in (("sigma_y", slice(0, n_y)), ("sigma_u", slice(n_y, None)))}
    if cfg.duration_s > 0:
        n_req = int(round(cfg.duration_s / period))
    else:
        n_req = min(max(p.samples_for(cfg.target_rel_se) for p in pred.values()),
                    int(round(cfg.max_duration_s / period)))
    n_ticks = max(n_req // cfg.n_batches, 1) * cfg.n_batches
    # The loop starts at rest: its covariance approaches the stationary one as exp(-2 t / tau) for the
    # slowest closed-loop pole. BURN_IN_TIME_CONSTANTS tau leaves a deficit of e^-6 = 0.25 %, i.e. a bias
    # of the time average below 0.25 % * (tau / 2) / T, negligible against the standard error.
    tau = -1.0 / samp.max_real_pole
    burn = int(round(max(cfg.burn_in_s, BURN_IN_TIME_CONSTANTS * tau) / period))
    return CasePlan(case=case, method_label=label["method_label"], n_c=label["n_c"], rho=cfg.rho, period_s=period,
                    rom=r.system, design=design, feedback_rows=tuple(fb.rows), continuous=cont, sampled=samp,
                    loop=loop, predicted_y=pred["sigma_y"], predicted_u=pred["sigma_u"], n_ticks=n_ticks,
                    burn_ticks=burn, slowest_time_constant_s=tau)


def _not_simulated(label: dict, status: str, *, failure: str, spectral_radius: float) -> CaseResult:
    empty = np.zeros(0)
    return CaseResult(**label, status=status, failure=failure, spectral_radius=float(spectral_radius), rows=(),
                      simulated_s=0.0, burn_in_s=0.0, slowest_time_constant_s=np.nan, wall_s=0.0, ticks_per_s=0.0,
                      batch_lag1_corr=np.nan, trace_t_s=empty, trace_sigma_y=empty, trace_sigma_u=empty)


def run_case(plan: CasePlan, plant: PlantResult, cfg: ClosedLoopConfig, *, rng: np.random.Generator,
             sink: Callable[[sim.LoopBlock], None] | None = None, cancel: CancelToken | None = None,
             progress: Reporter | None = None) -> CaseResult:
    """Simulate a planned case against the MuJoCo truss and estimate its covariances.

    Parameters
    ----------
    plan : from ``plan_case``.
    plant : the MuJoCo plant.
    cfg : closed-loop settings (number of batches).
    rng : Generator of the process and sensor noise (w first, then v, tick by tick).
    sink : called with every block (burn-in included), e.g. the MCAP/Rerun recorder.
    cancel : checked between blocks.
    progress : counts the burn-in, then the measured simulated seconds (bar or lines with ETA).
    """
    period, truss = plan.period_s, plant.truss
    w = plan.design.continuous.weights
    n_u, n_z = truss.B_force.shape[1], len(plan.feedback_rows)
    noise = sim.NoiseSource(W=w.w_intensity * np.eye(n_u), V=w.v_intensity * np.eye(n_z), dt_s=period, rng=rng)
    stats = BatchStats(cfg.n_batches, plan.n_ticks // cfg.n_batches, truss.C_vel.shape[0], n_u)
    t0 = time.perf_counter()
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
        if not b.burn_in:
            stats.add(b.t_s, b.y, b.u)

    with counters:
        sim.simulate(plant.plant, plan.controller, noise, n_ticks=plan.n_ticks, burn_in_ticks=plan.burn_ticks,
                     on_block=on_block, progress=tick_progress, cancel=cancel)
    wall = time.perf_counter() - t0
    return _case_result(plan, truss, stats, wall)


def _case_result(plan: CasePlan, truss, stats: BatchStats, wall: float) -> CaseResult:
    est = stats.estimates()
    cont, samp = plan.continuous, plan.sampled
    label = dict(method=plan.method_label, n_c=plan.n_c, feedback=plan.case.feedback, rho=plan.rho)
    rows = []
    for q, a_val, b_val, p in (("sigma_y", cont.sigma_y, samp.sigma_y, plan.predicted_y),
                               ("sigma_u", cont.sigma_u, samp.sigma_u, plan.predicted_u)):
        sim_v, se = est[q]
        rows.append(CovarianceRow(**label, quantity=q, analytic_continuous=a_val, analytic_sampled=b_val,
                                  simulated=float(sim_v), std_error=float(se),
                                  within_3se=bool(abs(sim_v - b_val) <= N_SE * se),
                                  predicted_std_error=p.standard_error(stats.count)))
    for q, chan, a_arr, b_arr in (("y_var", truss.sensor_names, cont.y_var, samp.y_var),
                                  ("u_var", truss.actuator_names, cont.u_var, samp.u_var)):
        sim_v, se = est[q]
        for i, ch in enumerate(chan):
            rows.append(CovarianceRow(**label, quantity=ch, analytic_continuous=float(a_arr[i]),
                                      analytic_sampled=float(b_arr[i]), simulated=float(sim_v[i]),
                                      std_error=float(se[i]), within_3se=bool(abs(sim_v[i] - b_arr[i]) <= N_SE * se[i]),
                                      predicted_std_error=None))
    period = plan.period_s
    return CaseResult(name=plan.case.name, method_label=plan.method_label, n_c=plan.n_c, feedback=plan.case.feedback,
                      rho=plan.rho, status=SIMULATED, failure="", spectral_radius=plan.sampled.spectral_radius,
                      rows=tuple(rows), simulated_s=plan.n_ticks * period, burn_in_s=plan.burn_ticks * period,
                      slowest_time_constant_s=plan.slowest_time_constant_s, wall_s=wall,
                      ticks_per_s=(plan.n_ticks + plan.burn_ticks) / wall,
                      batch_lag1_corr=float(est["batch_lag1_corr"][0]), trace_t_s=np.array(stats.trace_t),
                      trace_sigma_y=np.array(stats.trace_sy), trace_sigma_u=np.array(stats.trace_su))


@contextlib.contextmanager
def _no_sink(plan: CasePlan) -> Iterator[None]:
    yield None


def closed_loop(model: IdentifiedModel, plant: PlantResult, cfg: ClosedLoopConfig, control_cfg: ControlConfig,
                *, rngs: Callable[[str], np.random.Generator], sinks: SinkFactory | None = None,
                on_case: Callable[[CaseResult], None] | None = None, cancel: CancelToken | None = None,
                progress: Reporter | None = None) -> ClosedLoopResult:
    """Every configured case: plan, simulate (with a sink per simulated case), estimate.

    Parameters
    ----------
    model : the identified model (ROMs are built from it).
    plant : the MuJoCo plant and its truth.
    cfg : closed-loop settings; the cases are ``cfg.cases``.
    control_cfg : weights and intensities and the MT-MSM ordering.
    rngs : Generator by stream name; case ``c`` draws from ``rngs(f"closed-loop/{c.name}")``.
    sinks : per simulated case, a context manager yielding its block callback (recording).
    on_case : called with each case's result as soon as it is done (incremental artifacts).
    cancel : checked between blocks and cases.
    progress : progress counters and one-line results.
    """
    truth_modal = lqg.to_modal_coordinates(plant.truth.second_order.state_space())
    results = []
    for text in cfg.cases:
        case = parse_case(text)
        plan = plan_case(case, model, plant, cfg, control_cfg, truth_modal=truth_modal)
        if isinstance(plan, CaseResult):
            if progress:
                why = plan.failure if plan.status == DESIGN_FAILED else f"spectral radius {plan.spectral_radius:.6f}"
                progress.line(f"{case.name}: {plan.status} ({why}); not simulated")
            res = plan
        else:
            with (sinks or _no_sink)(plan) as sink:
                res = run_case(plan, plant, cfg, rng=rngs(f"closed-loop/{case.name}"), sink=sink, cancel=cancel,
                               progress=progress)
            if progress:
                sy, su = res.rows[0], res.rows[1]
                progress.line(f"{case.name}: sigma_y sim {sy.simulated:.5g} ± {sy.std_error:.2g} vs sampled "
                         f"{sy.analytic_sampled:.5g} (continuous {sy.analytic_continuous:.5g}); sigma_u sim "
                         f"{su.simulated:.5g} ± {su.std_error:.2g} vs {su.analytic_sampled:.5g}; predicted SE "
                         f"{sy.predicted_std_error:.2g} / {su.predicted_std_error:.2g}; "
                         f"{res.simulated_s:.0f} s simulated in {res.wall_s:.1f} s wall")
        results.append(res)
        if on_case is not None:
            on_case(res)
        if cancel is not None:
            cancel.check()
    return ClosedLoopResult(cases=tuple(results))
