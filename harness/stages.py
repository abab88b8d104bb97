"""The stages of ``harness run``; each reads earlier results from the context and writes its artifacts."""

from __future__ import annotations

import numpy as np

from harness import figures
from harness.experiment import RunContext, model_path, save_npz, write_text
from harness.impulse import add_noise, simulate_impulses
from harness.plant import linearize, load_plant
from moms.sampling import discretize_zoh, markov_parameters
from moms.types import StateSpace


def stage_plant(ctx: RunContext) -> None:
    """MuJoCo truss -> truth.npz (exact linear model), figures/truss.png, frequencies.csv."""
    cfg = ctx.cfg
    truss, mjcf = model_path(cfg)
    plant = load_plant(mjcf, truss, zeta=cfg.physics.zeta, timestep_s=cfg.physics.timestep_s,
                       integrator=cfg.physics.integrator)
    truth = linearize(plant)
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
    from harness import record  # noqa: PLC0415

    truss = ctx.results["truss"]
    meta = {"seed": str(ctx.cfg.seed), "dt_s": repr(float(t[1] - t[0])),
            "noise_rms_fraction": repr(ctx.cfg.impulse.noise_rms_fraction),
            "convention": "unit-sample ZOH force pulse, 1 N over [0, dt) on one input; outputs sampled at k dt"}
    with record.McapRecorder(ctx.path("impulse.mcap"), metadata={"run": meta, "versions": _versions()},
                             geometry=record.TrussGeometry.from_truss(truss)) as rec:
        rec.add_attachment("config.toml", (ctx.run_dir / "config.toml").read_bytes(), "application/toml")
        for j, a in enumerate(truss.actuator_names):
            for kind, data in (("y_noisy", Yn), ("y_clean", Y)):
                rec.add_signal_block(f"/impulse/{a}/{kind}", t, data[:, :, j], names=list(truss.sensor_names),
                                     units="m/s", timeline="impulse_time")


def _versions() -> dict[str, str]:
    from harness.experiment import versions  # noqa: PLC0415
    return versions()


def stage_identify(ctx: RunContext) -> None:
    raise NotImplementedError("identify stage is being built")


#: Paper figure numbers of the sigma_y vs sigma_u plots, by (feedback, large/small ROM).
PAPER_FIGS = {("collocated", 0): "Fig. 6", ("collocated", 1): "Fig. 7", ("noncollocated", 0): "Fig. 8",
              ("noncollocated", 1): "Fig. 9", ("hybrid", 0): "Fig. 10", ("hybrid", 1): "Fig. 11"}
#: Frequency grid of the ROM overlays, rad/s.
FRF_GRID = np.logspace(np.log10(2 * np.pi * 0.5), np.log10(2 * np.pi * 400), 1500)
LQG_COLUMNS = ("method", "n_c", "feedback", "rho", "sigma_y", "sigma_u", "stable", "max_real_pole", "status",
               "riccati_residual", "lyapunov_residual")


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
    from harness import report  # noqa: PLC0415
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
    _write_report(ctx, t1, t2d, items)


def _write_report(ctx: RunContext, t1, t2d, items) -> None:
    from harness import report  # noqa: PLC0415
    from moms import reduction  # noqa: PLC0415

    cfg = ctx.cfg.control
    ident = ctx.notes.get("identify", {})
    figs = "\n".join(f"![{fb} N_C={n_c}](figures/lqg_{fb}_nc{n_c}.png)" for fb in cfg.feedback_sets
                     for n_c in cfg.rom_sizes)
    text = f"""# Run report

Seed {ctx.cfg.seed}. Every number below was computed in this run; the paper's values are quoted for comparison.

## Identification

{ident.get("summary_md", "")}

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
    if "closed_loop_md" in ctx.notes:
        text += "\n## Closed loop in MuJoCo\n\n" + str(ctx.notes["closed_loop_md"])
    write_text(ctx.path("report.md"), text)


def stage_closed_loop(ctx: RunContext) -> None:
    raise NotImplementedError("closed_loop stage is being built")
