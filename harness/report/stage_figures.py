"""The figures of each stage in the run directory, drawn from its result (nothing is recomputed but frequency
responses, ``moms.frequency_response``) with ``harness.report.charts``."""

from __future__ import annotations

import numpy as np

from harness.config import Config
from harness.io.rundir import RunDir
from harness.report import charts
from harness.stages.claims import log_ratio_curve
from harness.stages.closed_loop import SIMULATED, ClosedLoopResult
from harness.stages.control import FULL_IDENTIFIED, FULL_TRUTH, ControlResult
from harness.stages.identify import IdentifyResult
from harness.stages.impulse import ImpulseResult
from harness.stages.plant import PlantResult
from moms import reduction
from moms.frequency_response import freq_response

#: Paper figure numbers of the sigma_y vs sigma_u plots, by (feedback, large/small ROM).
PAPER_FIGS = {("collocated", 0): "Fig. 6", ("collocated", 1): "Fig. 7", ("noncollocated", 0): "Fig. 8",
              ("noncollocated", 1): "Fig. 9", ("hybrid", 0): "Fig. 10", ("hybrid", 1): "Fig. 11"}
#: The run's figure of sigma_y(ROM) / sigma_y(full truth) at matched sigma_u (issue 21).
TRUTH_RATIO_FIGURE = "figures/lqg_ratio_to_truth.png"
#: Frequency grid of the frequency-response overlays, rad/s (0.5 to 400 Hz).
FRF_GRID = np.logspace(np.log10(2 * np.pi * 0.5), np.log10(2 * np.pi * 400), 1500)


def plot_plant(run: RunDir, plant: PlantResult) -> None:
    """figures/truss.png."""
    charts.draw_truss(plant.truss, run.path("figures/truss.png"))


def plot_impulse(run: RunDir, impulse: ImpulseResult) -> None:
    """figures/impulse.png."""
    charts.plot_impulse_responses(impulse.t_s, impulse.Y_clean, impulse.Y_noisy, impulse.sensor_names,
                                  impulse.actuator_names, run.path("figures/impulse.png"))


def plot_identify(run: RunDir, res: IdentifyResult, plant: PlantResult, impulse: ImpulseResult) -> None:
    """Figs. 3-5 (order convergence, Khat, Mhat), the stabilization diagram, identified vs truth FRFs."""
    st, truss = res.study, plant.truss
    charts.plot_order_convergence(st.orders, st.kbar_norm, res.score.kbar_true_norm, res.realization.order,
                                  run.path("figures/order_convergence.png"))
    d = st.stabilization
    charts.plot_stabilization(list(d.orders), [d.freq_hz[d.order == o] for o in d.orders],
                              [d.stable[d.order == o] for o in d.orders], plant.truth.omega_rad_s / (2 * np.pi),
                              run.path("figures/stabilization.png"))
    n_u = truss.B_force.shape[1]
    charts.plot_matrix(res.moms.Khat, "Identified minimum-order stiffness $\\hat K$ (cf. paper Fig. 4)",
                       run.path("figures/Khat.png"), n_physical=n_u)
    charts.plot_matrix(res.moms.Mhat, "Identified minimum-order mass $\\hat M$ (cf. paper Fig. 5)",
                       run.path("figures/Mhat.png"), n_physical=n_u)
    truth_ss = plant.truth.second_order.state_space()
    ident = reduction.full_order_model(res.modes).system
    g_t = freq_response(truth_ss.a, truth_ss.b, truth_ss.c, FRF_GRID)
    g_i = freq_response(ident.a, ident.b, ident.c, FRF_GRID)
    n_ch = truss.C_vel.shape[0] * n_u
    charts.plot_frf_overlay(FRF_GRID, {"identified (ERA+CBSI)": g_i}, g_t, truss.sensor_names, truss.actuator_names,
                            run.path("figures/frf_identified.png"),
                            title=f"Identified ({100 * impulse.noise_rms_fraction:g} % noise) vs truth frequency "
                                  f"responses, {n_ch} channels")


def overlay_channels(plant: PlantResult) -> list[tuple[int, int]]:
    """(output row, input) of the ROM overlays: the first collocated pair and up to two noncollocated ones."""
    n_u = plant.truss.B_force.shape[1]
    col = plant.feedback_set("collocated").rows
    nc = plant.feedback_set("noncollocated").rows
    out = [(col[0], 0)]
    if nc:
        out += [(nc[1 % len(nc)], 0), (nc[0], 1 % n_u)]
    return list(dict.fromkeys(out))


def truth_ratio_panels(sweeps, *, feedback_sets, sizes, methods) -> list:
    """The panels of ``charts.plot_truth_ratio``: per (feedback set, N_C), each method's log10 ratio curve per sweep.

    Parameters
    ----------
    sweeps : the LQG sweep rows of each run (one per seed). feedback_sets, sizes : the panels.
    methods : ROM method labels (as in the rows).
    """
    return [(f"{fb}, N_C = {n_c}",
             {m: [log_ratio_curve(rows, m, FULL_TRUTH, n_c_a=n_c, n_c_b=None, feedback=fb) for rows in sweeps]
              for m in methods})
            for fb in feedback_sets for n_c in sizes]


def plot_control(run: RunDir, res: ControlResult, plant: PlantResult, cfg: Config) -> None:
    """Figs. 6-11 (sigma_y vs sigma_u per feedback set and ROM size) and ROM frequency responses."""
    ctl, truss = cfg.control, plant.truss
    refs = [r for r in res.sweep if r.method in (FULL_IDENTIFIED, FULL_TRUTH)]
    roms = [r for r in res.sweep if r.method not in (FULL_IDENTIFIED, FULL_TRUTH)]
    for fb in ctl.feedback_sets:
        for i, n_c in enumerate(res.rom_sizes):
            charts.plot_lqg_tradeoff(roms, feedback=fb, n_c=n_c, references=refs,
                                     path=run.path(f"figures/lqg_{fb}_nc{n_c}.png"),
                                     paper_fig=PAPER_FIGS.get((fb, i), ""))
    charts.plot_truth_ratio(truth_ratio_panels([res.sweep], feedback_sets=ctl.feedback_sets, sizes=res.rom_sizes,
                                               methods=[m for m in dict.fromkeys(r.method for r in roms)]),
                            run.path(TRUTH_RATIO_FIGURE), n_cols=len(res.rom_sizes),
                            title="sigma_y(ROM) / sigma_y(full-order design on the truth) at matched sigma_u")
    truth_ss = plant.truth.second_order.state_space()
    g_truth = freq_response(truth_ss.a, truth_ss.b, truth_ss.c, FRF_GRID)
    channels = overlay_channels(plant)
    row0 = channels[0][0]
    for n_c in res.rom_sizes:
        curves = {r.label: freq_response(r.system.a, r.system.b, r.system.c, FRF_GRID)
                  for r in res.roms if r.n_c == n_c}
        charts.plot_frf_overlay(FRF_GRID, curves, g_truth, truss.sensor_names, truss.actuator_names,
                                run.path(f"figures/rom_frf_nc{n_c}.png"), channels=channels,
                                title=f"ROMs (N_C = {n_c}) vs truth: collocated {truss.sensor_names[row0]}/"
                                      f"{truss.actuator_names[0]} and noncollocated channels")


def plot_closed_loop(run: RunDir, res: ClosedLoopResult) -> None:
    """closed_loop/<case>_covariance.png: running MuJoCo, twin and combined estimates against the analytic values."""
    for c in res.cases:
        if c.status == SIMULATED:
            charts.plot_running_covariance(c.trace_t_s, c.trace_sigma_y, c.trace_sigma_u, c.rows[0], c.rows[1],
                                           run.path(f"closed_loop/{c.name}_covariance.png"), title=c.name,
                                           twin_sy=c.trace_twin_sigma_y, twin_su=c.trace_twin_sigma_u,
                                           estimate_sy=c.trace_estimate_sigma_y,
                                           estimate_su=c.trace_estimate_sigma_u)
