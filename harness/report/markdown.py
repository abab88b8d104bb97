"""report.md: every number of the run beside the paper's, from the stage results."""

from __future__ import annotations

import numpy as np

from harness.config import Config
from harness.report.claims import (claims_markdown, paper_distance_markdown, table1_comparison_markdown,
                                   table2_comparison_markdown)
from harness.report.stage_figures import TRUTH_RATIO_FIGURE
from harness.stages.closed_loop import (BURN_IN_TIME_CONSTANTS, CHECKS, MIN_RUN_TIME_CONSTANTS, ClosedLoopResult,
                                       check_text)
from harness.stages.verdicts import FAMILY_ALPHA
from harness.stages.control import ControlResult
from harness.stages.paper import paper_distance
from harness.stages.identify import IdentifyResult, kbar_error_text


def identify_markdown(res: IdentifyResult) -> str:
    """The identification paragraph (Figs. 3-5, Table 2's full-order row) and the per-mode decision table."""
    s = res.summary()
    sel = res.selection
    c = sel.criteria
    text = (f"||Kbar|| converges (within 0.1 % of the highest order's) from order {s.kbar_converged_order} on "
            f"(figures/order_convergence.png, cf. Fig. 3). "
            f"ERA order {s.order} (Hankel {s.hankel_block_rows} x {s.hankel_block_cols} blocks): "
            f"{sel.n_modes} ERA modes, of which the physical-mode criterion (moms.selection: EMAC >= "
            f"{c.emac_coherent:g} or MSV >= {c.msv_weak:g}, MPC >= {c.mpc_min:g}, complexity <= {c.complexity_max:g}, "
            f"0 < zeta < {c.zeta_max:g}, f >= {c.rigid_max_hz:g} Hz, found in >= {100 * c.persistence_min:.0f} % of "
            f"the nearby orders of the sweep, mass-normalizable) kept {s.n_modes_identified} and dropped {s.n_modes_dropped}; "
            f"{s.n_rejected_poles} poles rejected ({'; '.join(s.rejected) or 'none'}). "
            f"Scored against the truth (simulated data only; the criterion does not see it): "
            f"{len(s.spurious_kept)} kept modes are spurious (> 0.5 % from every truth mode"
            f"{': ' + ', '.join(s.spurious_kept) if s.spurious_kept else ''}); "
            f"truth modes not identified: {list(s.missed_truth_modes) or 'none'}.\n"
            f"Frequency error max {s.max_abs_freq_err_percent:.4f} % (median {s.median_abs_freq_err_percent:.5f} %); "
            f"damping-ratio error max {s.max_abs_zeta_err:.2e} (median {s.median_abs_zeta_err:.1e}); "
            f"identified Kbar vs truth Guyan Kbar: {kbar_error_text(s.Kbar_rel_err_percent)} (spectral norm).\n"
            f"Static completeness of the full identified model (Eq. 29): {s.static_completeness_percent_norm_difference:.4f} % "
            f"(difference of norms, the paper's measure; paper: 0.0499 %), {s.static_completeness_percent_error_norm:.4f} % "
            f"(norm of difference). Per-mode table: modes.csv. Figures: order_convergence.png (Fig. 3), "
            f"stabilization.png, Khat.png (Fig. 4), Mhat.png (Fig. 5), frf_identified.png.\n")
    rigid_f = s.rigid_body_pole_freq_hz
    if rigid_f:
        text += (f"Free-free: {len(rigid_f)} ERA poles below {c.rigid_max_hz:g} Hz (max {max(rigid_f):.2g} Hz) form the "
                 f"rigid-body cluster (moms.rigid); their summed residue, split through the driving points, gives "
                 f"{res.moms.n_rigid} mass-normalized rigid-body modes (omega = 0; any rotation within the rigid "
                 f"subspace is an equally valid basis), which MOMS treats by Eq. 15. Static completeness with "
                 f"rigid-body modes is that of the elastic receptance (the rigid-body inertia phi_r phi_r^T / s^2 has "
                 f"no static value): sum over the elastic modes of phi_y phi_u^T / omega^2, here and in Table 2.\n")
    return text + "\n" + modes_table_markdown(res)


def modes_table_markdown(res: IdentifyResult) -> str:
    """Every ERA mode and rejected pole: frequency, the truth mode it matches, kept or the reasons it was dropped.

    Parameters
    ----------
    res : the identify stage's result.

    Returns
    -------
    A Markdown table (one row per ERA mode, then per rejected pole).
    """
    sel, em, real = res.selection, res.score.era_match, res.realization
    share = res.score.energy_share
    lines = ["| ERA mode | f, Hz | zeta | truth mode (share of energy) | f error | kept | persistence | EMAC | MPC | "
             "complexity | MSV | reason dropped |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for i in range(sel.n_modes):
        j = em.truth_index[i]
        truth = "none (spurious)" if em.is_spurious[i] else f"{j + 1} ({share[j]:.1e})"
        lines.append(f"| {i + 1} | {sel.freq_hz[i]:.3f} | {sel.zeta[i]:.2e} | {truth} | {100 * em.freq_err[i]:+.3f} % | "
                     f"{'yes' if sel.kept[i] else 'no'} | {sel.persistence[i]:.2f} | {sel.emac[i]:.3f} | "
                     f"{sel.mpc[i]:.3f} | {sel.complexity[i]:.3f} | {sel.msv[i]:.3f} | {sel.reasons[i]} |")
    for p in real.rejected:
        lines.append(f"| pole | {abs(p.lambda_c) / (2 * np.pi):.3f} | | | | no | | | | | | {p.reason} |")
    return "\n".join(lines) + "\n"


def closed_loop_markdown(res: ClosedLoopResult, cfg: Config) -> str:
    """The closed-loop section: per case (a), (b), MuJoCo (c) ± SE, its twin (d), (c) - (d) ± SE, the estimate."""
    cl = cfg.closed_loop
    md = ["| case | quantity | (a) continuous | (b) sampled | (c) MuJoCo ± SE | predicted SE | "
          "(c) within 3 SE of (b) | (d) twin | (c) - (d) ± SE | within 3 SE | estimate (b) + (c) - (d) ± SE | "
          "SE / estimate |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    findings, timing = [], []
    for case, c in zip(cl.cases, res.cases):
        if not c.rows:
            md.append(f"| {case} | {c.status} | | | | | | | | | | |")
            continue
        for r in c.rows[:2]:
            md.append(f"| {case} | {r.quantity} | {r.analytic_continuous:.5g} | {r.analytic_sampled:.5g} | "
                      f"{r.simulated:.5g} ± {r.std_error:.2g} | {r.predicted_std_error:.2g} | "
                      f"{'yes' if r.within_3se else 'NO'} | {r.twin_simulated:.5g} | "
                      f"{r.difference:+.2g} ± {r.difference_se:.2g} | {'yes' if r.within_3se_difference else 'NO'} | "
                      + (f"{r.estimate:.6g} ± {r.estimate_se:.2g} | {100 * r.estimate_se / r.estimate:.3f} % |"
                         if not r.estimate_note else f"{r.estimate_note} | |"))
        timing.append(f"{case}: {c.simulated_s:g} s simulated ({c.start} start, burn-in {c.burn_in_s:g} s) in "
                      f"{c.wall_s:.1f} s wall, of which the twin {c.twin_wall_s:.2f} s")
        if c.finding:
            findings.append(f"- {case}: {c.finding}")
        findings.append(f"- {case}: {c.cause_text or 'MuJoCo vs twin: cause: not significant'}")
    if cl.start == "stationary":
        start = f"from a draw of the loop's stationary distribution (burn-in {cl.burn_in_s:g} s)"
    else:
        start = (f"from rest after a burn-in of at least {cl.burn_in_s:g} s and {BURN_IN_TIME_CONSTANTS:g} slowest "
                 "closed-loop time constants")
    length = (f"{cl.duration_s:g} s per case" if cl.duration_s > 0 else
              f"long enough for a predicted relative standard error of MuJoCo's own averages of "
              f"{100 * cl.target_rel_se:g} % and at least {MIN_RUN_TIME_CONSTANTS:g} slowest closed-loop time "
              f"constants (at most {cl.max_duration_s:g} s)")
    design = ("current estimator" if not cl.delay_ticks else
              "delay-aware design: LQR gain on the one-step prediction" if cl.delay_aware_design else
              "current estimator designed without the delay")
    delay = ("" if not cl.delay_ticks else
             f" with a computational delay of {cl.delay_ticks} tick: u computed from z_k is applied at tick k + 1, "
             "and (b) and the twin (d) include the delay (moms.delay)")
    text = (f"Sampled-data LQG ({design}, T_c = "
            f"{1e3 / cl.controller_rate_hz:g} ms) of each ROM closed around the MuJoCo truss{delay}, "
            f"rho = {cl.rho:g}, simulated {length}, {start}; standard errors by batch means over "
            f"{cl.n_batches} batches (for (c) - (d) corrected by the exact batch-means bias of the twin's own "
            "series), and the predicted SE: the exact one of the twin's average. (a) is the paper's continuous "
            "Eq. 38; (b) the discrete Lyapunov solution of "
            "the loop as implemented; (c) MuJoCo; (d) the exact linear sampled loop (b) describes, driven by the same "
            "noise from the same initial state. (c) - (d) is batch-paired, so the noise the two share cancels; the "
            "estimate (b) + (c) - (d) is MuJoCo's value with the standard error of the difference only. Pass: "
            "(c) within 3 SE of (b), SE = predicted SE + SE of (c) - (d) (a bound on SE(c) by Minkowski's "
            "inequality), and (c) - (d) within 3 of its SE (legacy columns, no family correction: the verdicts "
            "are in the table above).\n\n" + "\n".join(md) + "\n")
    if timing:
        text += "\n" + "; ".join(timing) + ".\n"
        text += "\nMuJoCo vs its twin, and the cause of a significant difference (rerun at other noise " \
                "intensities):\n\n" + "\n".join(findings) + "\n"
    return verdicts_markdown(res) + "\n" + text


def verdicts_markdown(res: ClosedLoopResult) -> str:
    """The verdict of every check of sigma_y and sigma_u per case, with its power (``harness.stages.verdicts``).

    Parameters
    ----------
    res : the closed-loop stage's result.
    """
    md = [f"**Closed-loop verdict: {res.verdict.upper()}** (family-wise false-alarm rate "
          f"{100 * FAMILY_ALPHA:g} % over all rows and checks of the run: Holm within each case at "
          f"{100 * FAMILY_ALPHA:g} % / cases). Each check's \"detects\" is the relative error in the quantity it "
          "detects with 95 % probability: \"passed\" means no error above it, nothing finer. plain: MuJoCo vs "
          "the sampled analysis; paired: MuJoCo vs its linear twin on the same noise (blind to what they "
          "share); long twin: the twin alone, long, vs the analysis (blind to MuJoCo's plant); trajectory: "
          "sample-by-sample MuJoCo - twin NRMS vs its limit. Every row's verdicts are in "
          "closed_loop/covariance.csv.", "",
          "| case | quantity | verdict | " + " | ".join(CHECKS) + " |", "|---|---|---|" + "---|" * len(CHECKS)]
    for c in res.cases:
        if not c.rows:
            md.append(f"| {c.name} | {c.status} | not simulated |" + " |" * len(CHECKS))
            continue
        for r in c.rows[:2]:
            md.append(f"| {c.name} | {r.quantity} | {r.verdict} | " + " | ".join(check_text(r, k) for k in CHECKS)
                      + " |")
        failed = [x for x in c.failed_checks() if x.split(":")[0] not in ("sigma_y", "sigma_u")]
        if failed:
            md.append(f"| {c.name} | channels | failed | {', '.join(failed)} |" + " |" * (len(CHECKS) - 1))
    return "\n".join(md) + "\n"


def _verdict_line(res: ClosedLoopResult | None) -> str:
    """The closed-loop verdict for the top of report.md (empty before the closed loop ran)."""
    if res is None:
        return ""
    failed = "; ".join(f"{c.name}: {', '.join(c.failed_checks())}" for c in res.cases if c.failed_checks())
    return (f"\n**Closed-loop verdict: {res.verdict}**" + (f" ({failed})" if failed else "")
            + " (details: Closed loop in MuJoCo).\n")


def report_markdown(cfg: Config, identified: IdentifyResult, control: ControlResult,
                    closed_loop: ClosedLoopResult | None = None) -> str:
    """report.md: Tables 1-2 and the paper's statements with this run's numbers, figures, closed loop.

    Parameters
    ----------
    cfg : the run configuration.
    identified : the identify stage's result.
    control : the control stage's result.
    closed_loop : the closed-loop stage's result, if it ran.
    """
    ctl = cfg.control
    figs = "\n".join(f"![{fb} N_C={n_c}](figures/lqg_{fb}_nc{n_c}.png)" for fb in ctl.feedback_sets
                     for n_c in ctl.rom_sizes)
    text = f"""# Run report
{_verdict_line(closed_loop)}
Seed {cfg.seed}. Every number below was computed in this run; the paper's values are quoted for comparison.

## Identification

{identify_markdown(identified)}

## Table 1: modal controllability measures (normalized to 1)

Beside the paper's (mode: normalized measure; its truss, whose Fig. 2 is not in its text); this run's whole
table (up to N_C = {ctl.table1_n_c}) is table1.md / table1.csv:

{table1_comparison_markdown(control.table1)}

## Table 2: error in ROM static completeness (Eq. 29)

{table2_comparison_markdown(control.table2)}
{paper_distance_markdown(paper_distance(control.table1, control.table2))}
## The paper's statements

{claims_markdown(control.claims)}
## LQG trade-off curves (Figs. 6-11)

sigma_y = tr Y vs sigma_u = tr U (Eqs. 38-40) of each ROM-based LQG controller closed around the full-order truth,
rho from {ctl.rho_min:g} to {ctl.rho_max:g} ({ctl.n_rho} values, log-spaced; sigma_y saturates at both ends). Dashed:
full-order designs on the identified model and on the truth.

{figs}

Where the methods differ: sigma_y(ROM) / sigma_y(full-order design on the truth) at matched sigma_u, against sigma_u
(each curve interpolated in log-log on the common sigma_u range, as the claims compare curves; 1 is the full-order
design, above 1 the ROM's controller lets more output through for the same control effort):

![sigma_y ratio to the full truth]({TRUTH_RATIO_FIGURE})

ROM frequency responses against the truth: {", ".join(f"figures/rom_frf_nc{n}.png" for n in ctl.rom_sizes)}.
"""
    if closed_loop is not None:
        text += "\n## Closed loop in MuJoCo\n\n" + closed_loop_markdown(closed_loop, cfg)
    return text
