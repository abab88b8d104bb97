"""The stages of ``harness run``; each reads earlier results from the context and writes its artifacts."""

from __future__ import annotations

import numpy as np

from harness.report import figures
from harness.experiment import RunContext, model_for, save_npz, versions, write_text
from harness.sim.impulse import add_noise, simulate_impulses
from harness.sim.plant import linearize, load_plant
from moms.sampling import discretize_zoh, markov_parameters
from moms.types import StateSpace

#: Paper figure numbers of the sigma_y vs sigma_u plots, by (feedback, large/small ROM).
PAPER_FIGS = {("collocated", 0): "Fig. 6", ("collocated", 1): "Fig. 7", ("noncollocated", 0): "Fig. 8",
              ("noncollocated", 1): "Fig. 9", ("hybrid", 0): "Fig. 10", ("hybrid", 1): "Fig. 11"}
#: Frequency grid of the ROM overlays, rad/s.
FRF_GRID = np.logspace(np.log10(2 * np.pi * 0.5), np.log10(2 * np.pi * 400), 1500)
#: ||Kbar|| is "converged" from the first order after which it stays within this of the last order's.
KBAR_CONVERGED_RTOL = 1e-3
LQG_COLUMNS = ("method", "n_c", "feedback", "rho", "sigma_y", "sigma_u", "stable", "max_real_pole", "status",
               "riccati_residual", "lyapunov_residual")


def build_plant(cfg):
    """(truss, mjcf, plant, truth) of a config: the MuJoCo model and its exact linear model."""
    truss, mjcf = model_for(cfg)
    plant = load_plant(mjcf, truss, zeta=cfg.physics.zeta, timestep_s=cfg.physics.timestep_s,
                       integrator=cfg.physics.integrator)
    return truss, mjcf, plant, linearize(plant)


def load_identified(ctx: RunContext, run_dir) -> None:
    """Put the identified modes of an earlier run (its modal.npz) into ``ctx.results``."""
    from moms import mass_stiffness  # noqa: PLC0415
    from moms.types import NormalModes  # noqa: PLC0415

    with np.load(run_dir / "modal.npz") as f:
        modes = NormalModes(omega_rad_s=f["omega_rad_s"], zeta=f["zeta"], phi_sensors=f["phi_sensors"],
                            phi_inputs=f["phi_inputs"], Xi=f["Xi"], collocated=f["collocated"],
                            complexity=f["complexity"])
        msv = f["msv"]
    ctx.results.update(modes=modes, msv=msv, moms=mass_stiffness.build_moms(modes))


def stage_plant(ctx: RunContext) -> None:
    """MuJoCo truss -> truth.npz (exact linear model), figures/truss.png, frequencies.csv."""
    truss, mjcf, plant, truth = build_plant(ctx.cfg)
    k_err = float(np.linalg.norm(truth.K - truss.K) / np.linalg.norm(truss.K))
    m_err = float(np.linalg.norm(truth.M - truss.M) / np.linalg.norm(truss.M))
    ctx.notes["plant"] = {"n_dof": truss.n_dof, "K_rel_err_vs_hand": k_err, "M_rel_err_vs_hand": m_err,
                          "f_min_hz": float(truth.omega_rad_s.min() / (2 * np.pi)),
                          "f_max_hz": float(truth.omega_rad_s.max() / (2 * np.pi))}
    ctx.log(f"  {truss.n_dof} DOF, {len(truss.bars)} bars; MuJoCo K vs hand assembly: rel. err {k_err:.1e}; "
            f"f = {truth.omega_rad_s.min() / (2 * np.pi):.2f} .. {truth.omega_rad_s.max() / (2 * np.pi):.1f} Hz")
    save_npz(ctx.path("truth.npz"), M=truth.M, K=truth.K, D=truth.D, B_force=truth.B_force, C_vel=truth.C_vel,
             node_xy=truss.node_xy, bars=truss.bars, dof_names=np.array(truss.dof_names),
             actuator_names=np.array(truss.actuator_names), sensor_names=np.array(truss.sensor_names),
             omega_rad_s=truth.omega_rad_s, Phi=truth.Phi, zeta=truth.zeta, mjcf=np.array(mjcf))
    lines = ["mode,f_hz,omega_rad_s,zeta"] + [f"{i + 1},{w / (2 * np.pi):.6f},{w:.6f},{z:.6g}"
                                             for i, (w, z) in enumerate(zip(truth.omega_rad_s, truth.zeta))]
    write_text(ctx.path("frequencies.csv"), "\n".join(lines) + "\n")
    write_text(ctx.path("model.xml"), mjcf)
    figures.draw_truss(truss, ctx.path("figures/truss.png"))
    ctx.results.update(truss=truss, plant=plant, truth=truth)


def stage_impulse(ctx: RunContext) -> None:
    """MuJoCo impulse tests -> markov.npz (clean and noisy), impulse.mcap, figures/impulse.png."""
    cfg = ctx.cfg.impulse
    plant, truth = ctx.results["plant"], ctx.results["truth"]
    Y = simulate_impulses(plant, sample_rate_hz=cfg.sample_rate_hz, duration_s=cfg.duration_s,
                          progress=lambda s: ctx.log("  " + s))
    dt = 1.0 / cfg.sample_rate_hz
    exact = markov_parameters(discretize_zoh(StateSpace(truth.a, truth.b, truth.c, np.zeros(
        (truth.C_vel.shape[0], truth.B_force.shape[1]))), dt), Y.shape[0])
    err = np.sqrt(np.mean((Y - exact) ** 2, axis=0)) / np.sqrt(np.mean(exact**2, axis=0))
    Yn, noise_rms = add_noise(Y, fraction=cfg.noise_rms_fraction, rng=ctx.rng("impulse-noise"))
    ctx.notes["impulse"] = {"n_t": Y.shape[0], "dt_s": dt, "mujoco_vs_exact_zoh_max_rel_rms_err": float(err.max()),
                            "mujoco_vs_exact_zoh_median_rel_rms_err": float(np.median(err))}
    ctx.log(f"  MuJoCo vs exact ZOH: max per-channel rms error {100 * err.max():.3f} % of channel rms")
    save_npz(ctx.path("markov.npz"), dt_s=dt, Y_clean=Y, Y_noisy=Yn, Y_exact_zoh=exact, seed=ctx.cfg.seed,
             noise_rms_fraction=cfg.noise_rms_fraction, noise_rms=noise_rms,
             sensor_names=np.array(plant.truss.sensor_names), actuator_names=np.array(plant.truss.actuator_names))
    t = np.arange(Y.shape[0]) * dt
    figures.plot_impulse(t, Y, Yn, plant.truss.sensor_names, plant.truss.actuator_names,
                         ctx.path("figures/impulse.png"))
    _record_impulse(ctx, t, Y, Yn)
    ctx.results.update(markov_clean=Y, markov_noisy=Yn, dt_s=dt)


def _record_impulse(ctx: RunContext, t: np.ndarray, Y: np.ndarray, Yn: np.ndarray) -> None:
    """impulse.mcap: per input j one signal channel of the 6 noisy and 6 clean outputs."""
    from harness.io import record  # noqa: PLC0415

    truss = ctx.results["truss"]
    meta = {"seed": str(ctx.cfg.seed), "dt_s": repr(float(t[1] - t[0])),
            "noise_rms_fraction": repr(ctx.cfg.impulse.noise_rms_fraction),
            "convention": "unit-sample ZOH force pulse, 1 N over [0, dt) on one input; outputs sampled at k dt"}
    with record.McapRecorder(ctx.path("impulse.mcap"), metadata={"run": meta, "versions": versions()},
                             geometry=record.TrussGeometry.from_truss(truss)) as rec:
        rec.add_attachment("config.toml", (ctx.run_dir / "config.toml").read_bytes(), "application/toml")
        for j, a in enumerate(truss.actuator_names):
            for kind, data in (("y_noisy", Yn), ("y_clean", Y)):
                rec.add_signal_block(f"/impulse/{a}/{kind}", t, data[:, :, j], names=list(truss.sensor_names),
                                     units="m/s", timeline="impulse_time")


def guyan_stiffness(K: np.ndarray, retained: np.ndarray) -> np.ndarray:
    """Kbar = K_mm - K_mi K_ii^-1 K_im (Eq. 7) at the retained DOF (the truth's reduced stiffness)."""
    keep = np.asarray(retained)
    other = np.setdiff1d(np.arange(K.shape[0]), keep)
    return K[np.ix_(keep, keep)] - K[np.ix_(keep, other)] @ np.linalg.solve(K[np.ix_(other, other)],
                                                                             K[np.ix_(other, keep)])


def _kbar_from_shapes(phi: np.ndarray, omega: np.ndarray) -> np.ndarray:
    return np.linalg.inv((phi / omega**2) @ phi.T)  # Eq. (13) for any DOF set with rows phi


def _match_modes(f_id: np.ndarray, f_true: np.ndarray) -> np.ndarray:
    """Index of the nearest truth mode (relative frequency distance) of each identified mode."""
    return np.argmin(np.abs(np.log(f_id[:, None] / f_true[None, :])), axis=1)


def stage_identify(ctx: RunContext) -> None:
    """ERA (order study, stabilization) -> CBSI normal modes -> MOMS; era/modal/moms.npz, Figs. 3-5."""
    from moms import cbsi as cbsi_mod  # noqa: PLC0415
    from moms import era as era_mod  # noqa: PLC0415
    from moms import mass_stiffness, ranking, reduction  # noqa: PLC0415

    cfg = ctx.cfg.identification
    truth, truss = ctx.results["truth"], ctx.results["truss"]
    Y, dt = ctx.results["markov_noisy"], ctx.results["dt_s"]
    n_u = truss.B_force.shape[1]
    collocated = np.arange(n_u)  # the truss lists each actuator's collocated sensor first
    blocks = dict(n_block_rows=cfg.hankel_block_rows or None, n_block_cols=cfg.hankel_block_cols or None)
    orders = list(range(cfg.order_sweep_min, cfg.order_sweep_max + 1, cfg.order_sweep_step))
    if cfg.order not in orders:
        orders = sorted(set(orders) | {cfg.order})
    reals = era_mod.era_orders(Y, dt, orders=orders, **blocks)
    kbar_true = guyan_stiffness(truth.K, truss.actuator_dof)
    kbar6_true = guyan_stiffness(truth.K, truss.sensor_dof)
    norms, norms6 = [], []
    for r in reals:
        md = cbsi_mod.cbsi(r.continuous, collocated=collocated)
        norms.append(np.linalg.norm(_kbar_from_shapes(md.phi_inputs, md.omega_rad_s), 2))
        norms6.append(np.linalg.norm(_kbar_from_shapes(md.phi_sensors, md.omega_rad_s), 2)
                      if md.n_modes >= len(truss.sensor_dof) else np.nan)
    ctx.log(f"  ERA order study: {len(orders)} orders {orders[0]}..{orders[-1]}, Hankel "
            f"{reals[0].n_block_rows} x {reals[0].n_block_cols} blocks")
    figures.plot_order_convergence(np.array(orders), np.array(norms), float(np.linalg.norm(kbar_true, 2)),
                                   cfg.order, ctx.path("figures/order_convergence.png"))
    diag = era_mod.stabilization_diagram(reals)
    figures.plot_stabilization(
        list(diag.orders), [diag.freq_hz[diag.order == o] for o in diag.orders],
        [diag.stable[diag.order == o] for o in diag.orders], truth.omega_rad_s / (2 * np.pi),
        ctx.path("figures/stabilization.png"))
    real = reals[orders.index(cfg.order)]
    modes = cbsi_mod.cbsi(real.continuous, collocated=collocated)
    mm = mass_stiffness.build_moms(modes)
    eim = ranking.effective_interface_mass(mm.Mc)
    msv = real.modes.msv

    # --- compare with the truth
    f_true = truth.omega_rad_s / (2 * np.pi)
    f_id = modes.omega_rad_s / (2 * np.pi)
    match = _match_modes(f_id, f_true)
    f_err = (f_id - f_true[match]) / f_true[match]
    zeta_err = modes.zeta - truth.zeta[match]
    phi_true = truth.C_vel @ truth.Phi[:, match]
    sign = np.sign(np.sum(phi_true * modes.phi_sensors, axis=0))
    shape_err = np.linalg.norm(modes.phi_sensors * sign - phi_true, axis=0) / np.linalg.norm(phi_true, axis=0)
    missed = sorted(set(range(len(f_true))) - set(match.tolist()))
    kbar_err = float(np.linalg.norm(mm.Kbar - kbar_true, 2) / np.linalg.norm(kbar_true, 2))
    truth_ss = reduction.truth_state_space(truth.M, truth.K, truth.D, truth.B_force, truth.C_vel)
    sc = reduction.static_completeness(reduction.full_order_model(modes).system, truth_ss)
    last = norms[-1]
    converged = next(o for k, o in enumerate(orders)
                     if all(abs(n / last - 1) < KBAR_CONVERGED_RTOL for n in norms[k:]))
    summary = {
        "order": cfg.order, "kbar_converged_order": converged, "n_modes_identified": modes.n_modes, "n_rejected_poles": len(real.rejected),
        "rejected": [f"{p.reason} (f = {abs(p.lambda_c) / (2 * np.pi):.2f} Hz)" for p in real.rejected],
        "missed_truth_modes": [int(i) + 1 for i in missed],
        "max_abs_freq_err_percent": float(100 * np.abs(f_err).max()),
        "median_abs_freq_err_percent": float(100 * np.median(np.abs(f_err))),
        "max_abs_zeta_err": float(np.abs(zeta_err).max()), "median_abs_zeta_err": float(np.median(np.abs(zeta_err))),
        "Kbar_rel_err_percent": 100 * kbar_err,
        "static_completeness_percent_norm_difference": sc.percent_norm_difference,
        "static_completeness_percent_error_norm": sc.percent_error_norm,
        "hankel_block_rows": real.n_block_rows, "hankel_block_cols": real.n_block_cols,
    }
    ctx.notes["identify"] = summary
    ctx.log(f"  order {cfg.order}: {modes.n_modes} modes (missed truth modes {summary['missed_truth_modes']}), "
            f"max |f err| {summary['max_abs_freq_err_percent']:.3f} %, Kbar err {100 * kbar_err:.3f} %, "
            f"static completeness {sc.percent_norm_difference:.4f} % / {sc.percent_error_norm:.4f} %")

    # --- artifacts
    save_npz(ctx.path("era.npz"), A_d=real.discrete.a, B_d=real.discrete.b, C_d=real.discrete.c, D_d=real.discrete.d,
             A_c=real.continuous.a, B_c=real.continuous.b, C_c=real.continuous.c, D_c=real.continuous.d,
             dt_s=dt, hankel_sv=real.hankel_sv, order=real.order, n_block_rows=real.n_block_rows,
             n_block_cols=real.n_block_cols, orders=np.array(orders), kbar_norm=np.array(norms),
             kbar6_norm=np.array(norms6), kbar_true_norm=np.linalg.norm(kbar_true, 2),
             kbar6_true_norm=np.linalg.norm(kbar6_true, 2),
             rejected_lambda_c=np.array([p.lambda_c for p in real.rejected], dtype=complex),
             rejected_reason=np.array([p.reason for p in real.rejected], dtype=str))
    save_npz(ctx.path("modal.npz"), omega_rad_s=modes.omega_rad_s, freq_hz=f_id, zeta=modes.zeta,
             phi_sensors=modes.phi_sensors, phi_inputs=modes.phi_inputs, Xi=modes.Xi, collocated=modes.collocated,
             complexity=modes.complexity, msv=msv, emac=real.modes.emac, mpc=real.modes.mpc,
             truth_mode=match + 1, freq_err=f_err, zeta_err=zeta_err, shape_err=shape_err,
             sensor_names=np.array(truss.sensor_names), actuator_names=np.array(truss.actuator_names))
    save_npz(ctx.path("moms.npz"), Kbar=mm.Kbar, Mbar=mm.Mbar, Dbar=mm.Dbar, Khat=mm.Khat, Mhat=mm.Mhat,
             Dhat=mm.Dhat, Mc=mm.Mc, Omega_xi=mm.Omega_xi, omega_xi_rad_s=mm.omega_xi_rad_s, Sigma=eim.measure,
             Sigma_order=eim.order, C_sensors_moms=mm.C_s, T=mm.Phi_moms, B_hat=mm.B_hat, Kbar_truth=kbar_true)
    write_text(ctx.path("modes.csv"), _modes_csv(modes, real, match, f_true, f_err, zeta_err, shape_err))
    figures.plot_matrix(mm.Khat, "Identified minimum-order stiffness $\\hat K$ (cf. paper Fig. 4)",
                        ctx.path("figures/Khat.png"), n_physical=n_u)
    figures.plot_matrix(mm.Mhat, "Identified minimum-order mass $\\hat M$ (cf. paper Fig. 5)",
                        ctx.path("figures/Mhat.png"), n_physical=n_u)
    ident = reduction.full_order_model(modes).system
    g_t = figures.freq_response(truth_ss.a, truth_ss.b, truth_ss.c, FRF_GRID)
    g_i = figures.freq_response(ident.a, ident.b, ident.c, FRF_GRID)
    figures.plot_frf_overlay(FRF_GRID, {"identified (ERA+CBSI)": g_i}, g_t, truss.sensor_names,
                             truss.actuator_names, ctx.path("figures/frf_identified.png"),
                             title="Identified (5 % noise) vs truth frequency responses, 18 channels")
    ctx.results.update(realization=real, modes=modes, moms=mm, msv=msv, identify_md=_identify_md(summary))


def _modes_csv(modes, real, match, f_true, f_err, zeta_err, shape_err) -> str:
    head = "mode,truth_mode,f_true_hz,f_id_hz,freq_err_percent,zeta_id,zeta_err,shape_err,msv,emac,mpc,complexity"
    rows = [f"{i + 1},{match[i] + 1},{f_true[match[i]]:.6f},{modes.omega_rad_s[i] / (2 * np.pi):.6f},"
            f"{100 * f_err[i]:.5f},{modes.zeta[i]:.6g},{zeta_err[i]:.3g},{shape_err[i]:.4g},{real.modes.msv[i]:.4f},"
            f"{real.modes.emac[i]:.4f},{real.modes.mpc[i]:.4f},{modes.complexity[i]:.3g}" for i in range(modes.n_modes)]
    return "\n".join([head, *rows]) + "\n"


def _identify_md(s: dict) -> str:
    return (f"||Kbar|| converges (within 0.1 % of the highest order's) from order {s['kbar_converged_order']} on "
            f"(figures/order_convergence.png, cf. Fig. 3). "
            f"ERA order {s['order']} (Hankel {s['hankel_block_rows']} x {s['hankel_block_cols']} blocks): "
            f"{s['n_modes_identified']} modes identified, {s['n_rejected_poles']} poles rejected "
            f"({'; '.join(s['rejected']) or 'none'}); truth modes not identified: {s['missed_truth_modes'] or 'none'}.\n"
            f"Frequency error max {s['max_abs_freq_err_percent']:.4f} % (median {s['median_abs_freq_err_percent']:.5f} %); "
            f"damping-ratio error max {s['max_abs_zeta_err']:.2e} (median {s['median_abs_zeta_err']:.1e}); "
            f"identified Kbar vs truth Guyan Kbar: {s['Kbar_rel_err_percent']:.3f} % (spectral norm).\n"
            f"Static completeness of the full identified model (Eq. 29): {s['static_completeness_percent_norm_difference']:.4f} % "
            f"(difference of norms, the paper's measure; paper: 0.0499 %), {s['static_completeness_percent_error_norm']:.4f} % "
            f"(norm of difference). Per-mode table: modes.csv. Figures: order_convergence.png (Fig. 3), "
            f"stabilization.png, Khat.png (Fig. 4), Mhat.png (Fig. 5), frf_identified.png.\n")


def _roms(ctx: RunContext, n_c: int) -> list:
    """The ROMs of the configured methods at order n_c, plus MT-MSM by Eq. 27 (for the paper's claim)."""
    from moms import reduction  # noqa: PLC0415

    cfg = ctx.cfg.control
    modes, msv, mm = ctx.results["modes"], ctx.results["msv"], ctx.results["moms"]
    out = []
    for method in cfg.methods:
        if method == "MOMS":
            out.append(("MOMS", reduction.moms_rom(mm, n_c)))
        elif method == "MT-MSV":
            out.append(("MT-MSV", reduction.mt_msv_rom(modes, n_c, msv=msv)))
        elif method == "BR":
            out.append(("Balanced Reduction", reduction.balanced_rom(modes, n_c)))
        elif method == "MT-MSM":
            out.append(("MT-MSM", reduction.mt_msm_rom(modes, n_c, equation=cfg.msm_equation)))
            other = 27 if cfg.msm_equation == 28 else 28
            out.append((f"MT-MSM (Eq. {other})", reduction.mt_msm_rom(modes, n_c, equation=other)))
    return out


def stage_control(ctx: RunContext) -> None:
    """ROMs, Tables 1-2, LQG rho sweeps against the truth (Figs. 6-11), lqg.csv, report.md."""
    from harness.report import claims as report  # noqa: PLC0415
    from moms import lqg, reduction  # noqa: PLC0415

    cfg = ctx.cfg.control
    truth = ctx.results["truth"]
    truss = ctx.results["truss"]
    modes, msv, mm = ctx.results["modes"], ctx.results["msv"], ctx.results["moms"]
    truth_ss = reduction.truth_state_space(truth.M, truth.K, truth.D, truth.B_force, truth.C_vel)
    t1 = reduction.table1_rows(mm, modes, msv=msv, msm_equation=cfg.msm_equation)
    t2 = reduction.table2_rows(modes, truth_ss, msv=msv, moms=mm, orders=cfg.rom_sizes,
                               msm_equation=cfg.msm_equation)
    for name, rows in (("table1", t1), ("table2", t2)):
        write_text(ctx.path(f"{name}.csv"), reduction.table_to_csv(rows))
        write_text(ctx.path(f"{name}.md"), reduction.table_to_markdown(rows))
    t2d = [dict(model=r.model, n_c=r.n_c, percent_norm_difference=r.percent_norm_difference,
                percent_error_norm=r.percent_error_norm) for r in t2]
    rhos = np.logspace(np.log10(cfg.rho_min), np.log10(cfg.rho_max), cfg.n_rho)
    full = reduction.full_order_model(modes)
    refs = [("full identified", full.system), ("full truth", truth_ss)]
    rows: list[dict] = []
    jobs = [(label, rom.system, n_c) for n_c in cfg.rom_sizes for label, rom in _roms(ctx, n_c)]
    jobs += [(label, ss, ss.n_states) for label, ss in refs]
    n_jobs = len(jobs) * len(cfg.feedback_sets)
    k = 0
    for label, ss, n_c in jobs:
        for fb in cfg.feedback_sets:
            for r in lqg.sweep_rho(ss, truth_ss, method=label, feedback=fb, rhos=rhos):
                rows.append({c: getattr(r, c) for c in LQG_COLUMNS})
            k += 1
            ctx.log(f"  LQG sweep {k}/{n_jobs}: {label}, N_C = {n_c}, {fb}, {len(rhos)} rho")
    lines = [",".join(LQG_COLUMNS)] + [",".join(str(r[c]) for c in LQG_COLUMNS) for r in rows]
    write_text(ctx.path("lqg.csv"), "\n".join(lines) + "\n")
    ref_rows = [r for r in rows if r["method"].startswith("full")]
    rom_rows = [r for r in rows if not r["method"].startswith("full")]
    for fb in cfg.feedback_sets:
        for i, n_c in enumerate(cfg.rom_sizes):
            figures.plot_lqg_tradeoff(rom_rows, feedback=fb, n_c=n_c, references=ref_rows,
                                      path=ctx.path(f"figures/lqg_{fb}_nc{n_c}.png"),
                                      paper_fig=PAPER_FIGS.get((fb, i), ""))
    g_truth = figures.freq_response(truth_ss.a, truth_ss.b, truth_ss.c, FRF_GRID)
    for n_c in cfg.rom_sizes:
        curves = {label: figures.freq_response(rom.system.a, rom.system.b, rom.system.c, FRF_GRID)
                  for label, rom in _roms(ctx, n_c)}
        figures.plot_frf_overlay(FRF_GRID, curves, g_truth, truss.sensor_names, truss.actuator_names,
                                 ctx.path(f"figures/rom_frf_nc{n_c}.png"), channels=[(0, 0), (4, 0), (3, 1)],
                                 title=f"ROMs (N_C = {n_c}) vs truth: collocated {truss.sensor_names[0]}/"
                                       f"{truss.actuator_names[0]} and noncollocated channels")
    items = report.claims(rows, t2d, sizes=cfg.rom_sizes)
    ctx.results.update(lqg_rows=rows, table2=t2d, claims=items, truth_ss=truth_ss)
    ctx.notes["control"] = {"n_designs": len(rows), "n_unstable": sum(not r["stable"] for r in rows),
                            "table2": t2d, "claims": [{"claim": a, "numbers": b, "verdict": c} for a, b, c in items]}
    ctx.results["report_args"] = (t1, t2d, items)
    write_report(ctx, t1, t2d, items)


def write_report(ctx: RunContext, t1, t2d, items) -> None:
    """report.md: Tables 1-2 and the paper's statements with this run's numbers, figures, closed loop."""
    from harness.report import claims as report  # noqa: PLC0415
    from moms import reduction  # noqa: PLC0415

    cfg = ctx.cfg.control
    figs = "\n".join(f"![{fb} N_C={n_c}](figures/lqg_{fb}_nc{n_c}.png)" for fb in cfg.feedback_sets
                     for n_c in cfg.rom_sizes)
    text = f"""# Run report

Seed {ctx.cfg.seed}. Every number below was computed in this run; the paper's values are quoted for comparison.

## Identification

{ctx.results.get("identify_md", "")}

## Table 1: modal controllability measures (normalized to 1)

{reduction.table_to_markdown(t1)}
The paper's Table 1 has MOMS 1.0000, 0.7410, 0.4497, ...; MT-MSV 1.0000, 0.8514, 0.5379, ...; MT-MSM 1.0000,
0.1512, 0.0774, ... (its truss; the orderings, not the values, are comparable).

## Table 2: error in ROM static completeness (Eq. 29)

{report.table2_comparison_markdown(t2d)}
## The paper's statements

{report.claims_markdown(items)}
## LQG trade-off curves (Figs. 6-11)

sigma_y = tr Y vs sigma_u = tr U (Eqs. 38-40) of each ROM-based LQG controller closed around the full-order truth,
rho from {cfg.rho_min:g} to {cfg.rho_max:g} ({cfg.n_rho} values, log-spaced; sigma_y saturates at both ends). Dashed:
full-order designs on the identified model and on the truth.

{figs}

ROM frequency responses against the truth: {", ".join(f"figures/rom_frf_nc{n}.png" for n in cfg.rom_sizes)}.
"""
    if "closed_loop_md" in ctx.results:
        text += "\n## Closed loop in MuJoCo\n\n" + str(ctx.results["closed_loop_md"])
    write_text(ctx.path("report.md"), text)


def stage_closed_loop(ctx: RunContext) -> None:
    """Each configured case: sampled-data LQG against the MuJoCo truss; MCAP (+ .rrd); covariance.csv."""
    from harness import closed_loop_stage  # noqa: PLC0415

    closed_loop_stage.run_cases(ctx, ctx.cfg.closed_loop.cases)
