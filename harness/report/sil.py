"""report.md of a SIL run: the case's rows (analysis with the delay vs the external controller) and its timing."""

from __future__ import annotations

from typing import Any

from harness.stages.closed_loop import CaseResult

#: What the real-time figures mean on a shared machine (the same sentence as the README's).
SHARED_MACHINE_NOTE = (
    "Real-time figures measure this machine as it was during the run: on a shared or loaded machine the "
    "operating system runs other work between the plant's ticks, so round-trip tails and misses are "
    "mostly scheduling, not the controller; the controller's own compute_ns separates the two.")


def sil_markdown(info: Any, case: CaseResult) -> str:
    """The SIL run's report: mode, delay, client, timing, and the covariance rows of the case.

    Parameters
    ----------
    info : the session, a ``harness.sil.run.SilSummary`` (mode, delay_ticks, client, timing statistics;
        not imported here: ``harness.sil`` imports this module).
    case : the case's result (its rows compare the external controller's loop with the analysis of the
        exported design, with the delay).
    """
    t = info.timing
    lines = [f"# Software in the loop: {case.name}", "",
             f"Mode **{info.mode}**, computational delay **{info.delay_ticks}** tick(s), controller "
             f"`{info.client or ''}`, {t.ticks} ticks in {t.wall_s:.3g} s wall (real-time factor "
             f"{t.realtime_factor:.3g}).", "",
             "| mode | delay (ticks) | ticks | misses | round trip p50 / p99 / max (µs) | compute p50 / p99 / max (µs) |",
             "|---|---|---|---|---|---|",
             f"| {info.mode} | {info.delay_ticks} | {t.ticks} | {t.misses} | "
             f"{t.round_trip_p50_us:.1f} / {t.round_trip_p99_us:.1f} / {t.round_trip_max_us:.1f} | "
             f"{t.compute_p50_us:.2f} / {t.compute_p99_us:.2f} / {t.compute_max_us:.2f} |", "",
             "Covariances: (b) the sampled-data analysis of the exported design *with* the delay, (c) this run's "
             "time average, the estimate (b) + [MuJoCo - twin] ± its SE, the criterion |(c) - (b)| <= 3 SE.", "",
             "| quantity | (a) continuous | (b) sampled, with delay | (c) simulated | estimate ± SE | within 3 SE |",
             "|---|---|---|---|---|---|"]
    for r in case.rows[:2]:
        lines.append(f"| {r.quantity} | {r.analytic_continuous:.6g} | {r.analytic_sampled:.6g} | {r.simulated:.6g} | "
                     f"{r.estimate:.6g} ± {r.estimate_se:.2g} | {'yes' if r.within_3se else 'NO'} |")
    if info.mode == "realtime":
        lines += ["", SHARED_MACHINE_NOTE]
    return "\n".join(lines) + "\n"
