"""The closed-loop stage: design, analytic covariances, MuJoCo simulation, record, view, statistics.

Per case (ROM method, N_C, feedback set, rho):

(a) analytic, continuous: the paper's Eqs. 36-40 for the continuous compensator;
(b) analytic, sampled: the loop actually run (ZOH truth at T_c, discrete controller,
    sampled noises), discrete Lyapunov (``moms.lqg.evaluate_sampled_loop``);
(c) simulated: MuJoCo truss + discrete controller, sigma_y and sigma_u from the
    tick samples after the burn-in, with a batch-means standard error.

Pass criterion per case: |(c) - (b)| <= 3 standard errors. The gap (a) - (b) is
the sampling effect (held disturbance, discrete controller), O(T_c^2).
"""

from __future__ import annotations

import io
import time
from dataclasses import dataclass

import numpy as np

from harness.io import record, view
from harness.report import figures
from harness.sim import closed_loop
from harness.config import parse_case
from harness.experiment import RunContext, versions, write_text
from moms import lqg, reduction, statistics

#: Burn-in of at least this many slowest closed-loop time constants (see ``run_case``).
BURN_IN_TIME_CONSTANTS = 3.0
#: Pass criterion: simulated within this many standard errors of the sampled analytic value.
N_SE = 3.0
COVARIANCE_COLUMNS = ("method", "n_c", "feedback", "rho", "quantity", "analytic_continuous", "analytic_sampled",
                      "simulated", "std_error", "within_3se", "predicted_std_error")
#: Method names in cases -> ROM labels of ``moms.reduction``.
CASE_METHODS = {"MOMS": reduction.METHOD_MOMS, "MT-MSV": reduction.METHOD_MT_MSV, "MT-MSM": reduction.METHOD_MT_MSM,
                "BR": reduction.METHOD_BR, "full": reduction.METHOD_FULL}


@dataclass
class BatchStats:
    """Accumulates per-channel sums of squares in equal batches after the burn-in."""

    n_batches: int
    batch_ticks: int
    n_y: int
    n_u: int

    def __post_init__(self) -> None:
        self.sum_y = np.zeros((self.n_batches, self.n_y))
        self.sum_u = np.zeros((self.n_batches, self.n_u))
        self.count = 0
        self.trace_t: list[float] = []
        self.trace_sy: list[float] = []
        self.trace_su: list[float] = []

    def add(self, t: np.ndarray, y: np.ndarray, u: np.ndarray) -> None:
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
        """Per quantity: (estimate, standard error) from the complete batches (batch means)."""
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


def build_rom(ctx: RunContext, method: str, n_c: int) -> reduction.ReducedModel:
    """The ROM of a closed-loop case from the identified model of this run."""
    modes, msv, mm = ctx.results["modes"], ctx.results["msv"], ctx.results["moms"]
    if method == "MOMS":
        return reduction.moms_rom(mm, n_c)
    if method == "MT-MSV":
        return reduction.mt_msv_rom(modes, n_c, msv=msv)
    if method == "MT-MSM":
        return reduction.mt_msm_rom(modes, n_c, equation=ctx.cfg.control.msm_equation)
    if method == "BR":
        return reduction.balanced_rom(modes, n_c)
    return reduction.full_order_model(modes)


def signal_names(truss, controller: closed_loop.DiscreteController) -> dict[str, tuple[list[str], str]]:
    """Recorded signal topics -> (column names, unit)."""
    z_names = [truss.sensor_names[i] for i in controller.feedback_rows]
    return {record.TOPIC_Y: (list(truss.sensor_names), "m/s"), record.TOPIC_U: (list(truss.actuator_names), "N"),
            record.TOPIC_W: ([f"w_{a[2:]}" for a in truss.actuator_names], "N"),
            record.TOPIC_V: ([f"noise_{s}" for s in z_names], "m/s"), record.TOPIC_Z: (z_names, "m/s"),
            record.TOPIC_XHAT: ([f"xi{i}" for i in range(controller.a.shape[0])], "1")}


def record_block(rec: record.McapRecorder, rv: view.RunView, b: closed_loop.LoopBlock,
                 names: dict[str, tuple[list[str], str]]) -> None:
    """One block of the loop into the MCAP record and the Rerun view (the same data to both)."""
    for topic, data in ((record.TOPIC_Y, b.y), (record.TOPIC_U, b.u), (record.TOPIC_W, b.w),
                        (record.TOPIC_V, b.v), (record.TOPIC_Z, b.z), (record.TOPIC_XHAT, b.xhat)):
        n, unit = names[topic]
        rec.add_signal_block(topic, b.t_s, data, names=n, units=unit)
        rv.log_signal(topic, b.t_s, data, names=n, units=unit)
    rec.add_truss_frames(b.t_s, b.q)
    rv.log_truss(b.t_s, b.q, u=b.u)


def _case_name(method: str, n_c: int, fb: str) -> str:
    return f"{method}_nc{n_c}_{fb}"


def run_cases(ctx: RunContext, cases: tuple[str, ...]) -> None:
    cfg = ctx.cfg.closed_loop
    truth = ctx.results["truth"]
    truth_ss = ctx.results.get("truth_ss") or reduction.truth_state_space(
        truth.M, truth.K, truth.D, truth.B_force, truth.C_vel)
    ctx.results["truth_modal"] = lqg.to_modal_coordinates(truth_ss)  # accurate Lyapunov solutions
    rows: list[dict] = []
    md = ["| case | quantity | (a) continuous | (b) sampled | (c) simulated ± SE (batch means) | predicted SE | "
          "within 3 SE |", "|---|---|---|---|---|---|---|"]
    summary = []
    for case in cases:
        method, n_c, fb = parse_case(case, rom_sizes=None)
        res = run_case(ctx, truth_ss, method=method, n_c=n_c, feedback=fb, rho=cfg.rho)
        rows += res["rows"]
        summary.append(res["summary"])
        for r in res["rows"]:
            if r["quantity"] in ("sigma_y", "sigma_u"):
                md.append(f"| {case} | {r['quantity']} | {r['analytic_continuous']:.5g} | {r['analytic_sampled']:.5g} | "
                          f"{r['simulated']:.5g} ± {r['std_error']:.2g} | {r['predicted_std_error']:.2g} | "
                          f"{'yes' if r['within_3se'] else 'NO'} |")
        write_covariance_csv(ctx.path("closed_loop/covariance.csv"), rows)
    ctx.notes["closed_loop"] = summary
    ctx.results["closed_loop_md"] = ("Sampled-data LQG (current estimator, T_c = "
                                   f"{1e3 / cfg.controller_rate_hz:g} ms) of each ROM closed around the MuJoCo truss, "
                                   f"rho = {cfg.rho:g}, simulated long enough for a predicted relative standard error of "
                                   f"{100 * cfg.target_rel_se:g} % (at most {cfg.max_duration_s:g} s) after a burn-in of "
                                   f"at least {cfg.burn_in_s:g} s and {BURN_IN_TIME_CONSTANTS:g} slowest closed-loop "
                                   "time constants; "
                                   f"standard errors by batch means over {cfg.n_batches} batches. (a) is the paper's "
                                   "continuous Eq. 38; (b) the discrete Lyapunov solution of the loop as implemented; "
                                   "(c) MuJoCo.\n\n" + "\n".join(md) + "\n")
    if "lqg_rows" in ctx.results:
        from harness.old_stages import write_report  # noqa: PLC0415  (cyclic at import time)
        write_report(ctx, *ctx.results["report_args"])


def write_covariance_csv(path, rows: list[dict]) -> None:
    lines = [",".join(COVARIANCE_COLUMNS)] + [",".join(str(r[c]) for c in COVARIANCE_COLUMNS) for r in rows]
    write_text(path, "\n".join(lines) + "\n")


def run_case(ctx: RunContext, truth_ss, *, method: str, n_c: int, feedback: str, rho: float) -> dict:
    """Design, analyse, simulate, record and view one case; returns covariance rows and a summary."""
    cfg = ctx.cfg.closed_loop
    plant, truss = ctx.results["plant"], ctx.results["truss"]
    period = 1.0 / cfg.controller_rate_hz
    name = _case_name(method, n_c, feedback)
    rom = build_rom(ctx, method, n_c)
    design = lqg.design_sampled_lqg(rom.system, feedback=feedback, rho=rho, period_s=period)
    label = dict(method=CASE_METHODS[method], n_c=rom.system.n_states, feedback=feedback, rho=rho)
    if not design.ok:
        ctx.log(f"  {name}: design failed ({design.failure}); not simulated")
        return {"rows": [], "summary": {**label, "status": "design_failed", "failure": design.failure}}
    truth_modal = ctx.results["truth_modal"]  # Lyapunov solutions ~1e-11 accurate there, ~1e-7 in [q; q']
    cont = lqg.evaluate_closed_loop(truth_modal, design.continuous)
    samp = lqg.evaluate_sampled_loop(truth_modal, design)
    if not samp.stable:
        ctx.log(f"  {name}: sampled loop unstable (spectral radius {samp.spectral_radius:.6f}); not simulated")
        return {"rows": [], "summary": {**label, "status": "unstable", "spectral_radius": samp.spectral_radius}}
    ctrl = design.controller
    controller = closed_loop.DiscreteController(a=ctrl.a, b=ctrl.b, c=ctrl.c, d=ctrl.d, dt_s=period,
                                                feedback_rows=np.array(design.continuous.feedback_rows))
    loop = lqg.assemble_sampled_loop(ctx.results["truth_modal"], design)
    e = np.diag(np.r_[np.full(loop.b.shape[1] - len(controller.feedback_rows), lqg.W_INTENSITY),
                      np.full(len(controller.feedback_rows), lqg.V_INTENSITY)]) / period
    n_y = truss.C_vel.shape[0]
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
    tau_slowest = -1.0 / samp.max_real_pole
    burn_s = max(cfg.burn_in_s, BURN_IN_TIME_CONSTANTS * tau_slowest)
    burn = int(round(burn_s / period))
    stats = BatchStats(cfg.n_batches, n_ticks // cfg.n_batches, truss.C_vel.shape[0], truss.B_force.shape[1])
    geometry = record.TrussGeometry.from_truss(truss)
    mcap_path = ctx.path(f"closed_loop/{name}.mcap")
    analytic_rms = {record.TOPIC_Y: float(np.sqrt(samp.sigma_y)), record.TOPIC_U: float(np.sqrt(samp.sigma_u))}
    topics = [record.TOPIC_Y, record.TOPIC_U, record.TOPIC_W, record.TOPIC_V, record.TOPIC_Z, record.TOPIC_XHAT]
    viewer = view.open_viewer(cfg.rerun, rrd_path=ctx.path(f"closed_loop/{name}.rrd") if cfg.rerun == "save" else None,
                              recording_id=name, blueprint=view.default_blueprint(geometry, topics))
    names = signal_names(truss, controller)
    meta = {"case": {"method": method, "n_c": str(rom.system.n_states), "feedback": feedback, "rho": repr(rho),
                     "controller_period_s": repr(period), "burn_in_s": repr(burn * period),
                     "duration_s": repr(n_ticks * period), "seed": str(ctx.cfg.seed),
                     "timing": "z_k read at t_k after mj_forward; u_k = C xi_k + D z_k applied with w_k over [t_k, t_k+T_c)"},
            "analytic": {"sigma_y_continuous": repr(cont.sigma_y), "sigma_u_continuous": repr(cont.sigma_u),
                         "sigma_y_sampled": repr(samp.sigma_y), "sigma_u_sampled": repr(samp.sigma_u)},
            "versions": versions()}
    buf = io.BytesIO()
    np.savez(buf, A=ctrl.a, B=ctrl.b, C=ctrl.c, D=ctrl.d, dt_s=period, feedback_rows=controller.feedback_rows,
             A_R=rom.system.a, B_R=rom.system.b, C_R=rom.system.c)
    noise = closed_loop.NoiseSource(W=lqg.W_INTENSITY * np.eye(truss.B_force.shape[1]),
                                    V=lqg.V_INTENSITY * np.eye(len(controller.feedback_rows)), dt_s=period,
                                    rng=ctx.rng(f"closed-loop/{name}"))
    t0 = time.perf_counter()
    last = [t0]

    def progress(done: int, total: int) -> None:
        now = time.perf_counter()
        if now - last[0] > 5 or done == total:
            last[0] = now
            ctx.log(f"  {name}: {done * period:.1f}/{total * period:.1f} s simulated ({done / (now - t0):.0f} ticks/s)")

    with record.McapRecorder(mcap_path, geometry=geometry, metadata=meta) as rec, \
            view.RunView(viewer.rec, geometry, analytic_rms=analytic_rms) as rv:
        rec.add_attachment("controller.npz", buf.getvalue(), "application/x-npz")
        rec.add_attachment("config.toml", (ctx.run_dir / "config.toml").read_bytes(), "application/toml")

        def on_block(b: closed_loop.LoopBlock) -> None:
            record_block(rec, rv, b, names)
            if not b.burn_in:
                stats.add(b.t_s, b.y, b.u)

        try:
            closed_loop.simulate(plant, controller, noise, n_ticks=n_ticks, burn_in_ticks=burn, on_block=on_block,
                                 progress=progress)
        finally:
            rv.flush()
            rec.add_metadata(view.VIEW_METADATA, rv.view_metadata())
            viewer.close()
    wall = time.perf_counter() - t0
    est = stats.estimates()
    rows = []
    for q, a_val, b_val in (("sigma_y", cont.sigma_y, samp.sigma_y), ("sigma_u", cont.sigma_u, samp.sigma_u)):
        sim, se = est[q]
        rows.append({**label, "quantity": q, "analytic_continuous": a_val, "analytic_sampled": b_val,
                     "simulated": float(sim), "std_error": float(se), "within_3se": bool(abs(sim - b_val) <= N_SE * se),
                     "predicted_std_error": pred[q].standard_error(stats.count)})
    for q, chan, a_arr, b_arr in (("y_var", truss.sensor_names, cont.y_var, samp.y_var),
                                  ("u_var", truss.actuator_names, cont.u_var, samp.u_var)):
        sim, se = est[q]
        for i, ch in enumerate(chan):
            rows.append({**label, "quantity": ch, "analytic_continuous": float(a_arr[i]),
                         "analytic_sampled": float(b_arr[i]), "simulated": float(sim[i]), "std_error": float(se[i]),
                         "within_3se": bool(abs(sim[i] - b_arr[i]) <= N_SE * se[i]), "predicted_std_error": ""})
    figures.plot_running_covariance(np.array(stats.trace_t), np.array(stats.trace_sy), np.array(stats.trace_su),
                                    rows[0], rows[1], ctx.path(f"closed_loop/{name}_covariance.png"), title=name)
    sy, su = rows[0], rows[1]
    ctx.log(f"  {name}: sigma_y sim {sy['simulated']:.5g} ± {sy['std_error']:.2g} vs sampled {sy['analytic_sampled']:.5g} "
            f"(continuous {sy['analytic_continuous']:.5g}); sigma_u sim {su['simulated']:.5g} ± {su['std_error']:.2g} vs "
            f"{su['analytic_sampled']:.5g}; predicted SE {sy['predicted_std_error']:.2g} / {su['predicted_std_error']:.2g}; "
            f"{n_ticks * period:.0f} s simulated in {wall:.1f} s wall")
    summary = {**label, "status": "simulated", "wall_s": wall, "ticks_per_s": (n_ticks + burn) / wall,
               "sigma_y": {k: sy[k] for k in ("analytic_continuous", "analytic_sampled", "simulated", "std_error")},
               "sigma_u": {k: su[k] for k in ("analytic_continuous", "analytic_sampled", "simulated", "std_error")},
               "rel_se_sigma_y": sy["std_error"] / sy["simulated"], "rel_se_sigma_u": su["std_error"] / su["simulated"],
               "predicted_rel_se_sigma_y": sy["predicted_std_error"] / sy["analytic_sampled"],
               "predicted_rel_se_sigma_u": su["predicted_std_error"] / su["analytic_sampled"],
               "simulated_s": n_ticks * period, "burn_in_s": burn * period, "slowest_time_constant_s": tau_slowest,
               "within_3se": bool(sy["within_3se"] and su["within_3se"]),
               "batch_lag1_corr": float(est["batch_lag1_corr"][0]), "mcap": str(mcap_path.relative_to(ctx.run_dir))}
    return {"rows": rows, "summary": summary}
