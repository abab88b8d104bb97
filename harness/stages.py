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
    with record.McapRecorder(ctx.path("impulse.mcap"), library="moms-harness impulse",
                             metadata={"run": meta, "versions": _versions()},
                             geometry=record.geometry_of(truss)) as rec:
        rec.add_attachment("config.toml", (ctx.run_dir / "config.toml").read_bytes(), "application/toml")
        for j, a in enumerate(truss.actuator_names):
            rec.add_signal_block(f"/impulse/{a}/y_noisy", t, Yn[:, :, j], names=list(truss.sensor_names), unit="m/s")
            rec.add_signal_block(f"/impulse/{a}/y_clean", t, Y[:, :, j], names=list(truss.sensor_names), unit="m/s")


def _versions() -> dict[str, str]:
    from harness.experiment import versions  # noqa: PLC0415
    return versions()


def stage_identify(ctx: RunContext) -> None:
    raise NotImplementedError("identify stage is being built")


def stage_control(ctx: RunContext) -> None:
    raise NotImplementedError("control stage is being built")


def stage_closed_loop(ctx: RunContext) -> None:
    raise NotImplementedError("closed_loop stage is being built")
