"""MuJoCo and its linear twin on one noise (``harness.stages.closed_loop``): batch sums, the pair, the long twin.

``simulate_pair`` runs the MuJoCo loop and the exact sampled-data linear loop it stands for
(``CasePlan.loop``) on the identical w_k, v_k from the identical initial state, summing both
into ``BatchStats``; ``long_twin_check`` runs the twin alone, long enough for an exact
standard error of ``ClosedLoopConfig.long_twin_rel_se`` (``harness.sim.long_twin``).
Faults (``harness.sim.faults``) enter here, where they live; the analysis does not know of them.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from harness.cancel import CancelToken
from harness.config import ClosedLoopConfig
from harness.progress import Reporter
from harness.sim import closed_loop as sim
from harness.sim import faults as sim_faults
from harness.sim import long_twin as sim_long_twin
from harness.sim.faults import NO_FAULTS, LoopFaults
from harness.stages.closed_loop_plan import BURN_IN_TIME_CONSTANTS, CasePlan
from harness.stages.plant import PlantResult
from moms import lqg, statistics
from moms.types import StateSpace

#: The long twin observes every this many ticks (20 ms at 1 kHz): |y|^2 is correlated over seconds, so
#: the information lost is small (on MOMS:24:collocated 4.06e6 ticks for 0.5 % at stride 1, 2.13e5
#: observations at 20: 1.05x the 2.03e5 of a pure thinning), at 1/20 of the cost.
LONG_TWIN_STRIDE_TICKS = 20
#: Independent chains of the long twin, stepped as one matrix (a wider product amortizes Python's per-tick cost).
LONG_TWIN_CHAINS = 32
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


@dataclass(frozen=True, eq=False)
class PairRun:
    """One run of MuJoCo and its twin: the batch sums, the wall time and the twin's part of it, s."""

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


def simulate_pair(plan: CasePlan, plant: PlantResult, cfg: ClosedLoopConfig, *, rng: np.random.Generator,
                  initial_rng: np.random.Generator | None, scale: float, faults: LoopFaults,
                  truth_modal: StateSpace | None, sink: Callable[[sim.LoopBlock], None] | None,
                  cancel: CancelToken | None, progress: Reporter | None,
                  external: sim.ExternalController | None = None) -> PairRun:
    """MuJoCo and its twin on the same noise (intensities x ``scale``) from the same (scaled) initial state.

    Parameters
    ----------
    plan : the planned case.
    plant : the MuJoCo plant.
    cfg : closed-loop settings (number of batches).
    rng : Generator of w and v (the twin gets the same draws).
    initial_rng : Generator of the stationary initial state (None from rest).
    scale : factor on both noise intensities; the initial state is scaled by its square root.
    faults : injected faults (``harness.sim.faults``).
    truth_modal : the continuous truth in modal coordinates (needed when the twin runs a faulted controller).
    sink : called with every block (burn-in included), or None.
    cancel : checked between blocks.
    progress : counts the burn-in, then the measured simulated seconds.
    external : an external controller computing u in place of the plan's (``harness.sil``).
    """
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
        sim.simulate(sim_faults.faulty_plant(plant.mujoco_plant, faults), controller, noise, n_ticks=plan.n_ticks,
                    burn_in_ticks=plan.burn_ticks, on_block=on_block, progress=tick_progress, cancel=cancel,
                    q0=q0, v0=v0, xi0=xi0, sensor_gain=sim_faults.sensor_gain(n_y, faults),
                    actuator_cubic_per_n2=faults.actuator_cubic_per_n2, external=external)
    return PairRun(stats=stats, wall_s=time.perf_counter() - t0, twin_wall_s=twin_wall[0])


def batch_differences(stats: BatchStats, i: int) -> np.ndarray:
    """(n_batches,) per-batch MuJoCo - twin of row ``i`` (sigma_y: 0, sigma_u: 1, then each channel).

    Parameters
    ----------
    stats : the pair's batch sums.
    i : the row (quantity) index.
    """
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


def long_twin_check(plan: CasePlan, cfg: ClosedLoopConfig, *, rng: np.random.Generator, faults: LoopFaults,
                    truth_modal: StateSpace | None, cancel: CancelToken | None) -> LongTwinCheck:
    """The long run of the twin alone, sized for an exact SE <= ``cfg.long_twin_rel_se`` of sigma_y and sigma_u.

    The SE and the length come from the *analysed* loop (``plan.loop``, the design's noise): the
    check must not know of a fault; the chains run the loop as simulated (``_simulated_loop``).
    Each chain starts from a draw of N(0, X) of the analysed loop and is burnt in for
    ``BURN_IN_TIME_CONSTANTS`` tau (a loop with other states starts off its stationary state).

    Parameters
    ----------
    plan : the planned case.
    cfg : closed-loop settings (``long_twin_rel_se``).
    rng : Generator of the chains' initial states and noise.
    faults : injected faults (the chains run the loop as simulated).
    truth_modal : the continuous truth in modal coordinates (a faulted twin controller).
    cancel : checked while the chains run.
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
