"""The covariance rows of a simulated closed-loop case (``harness.stages.closed_loop``): estimates and checks.

Each row is one quantity (sigma_y, sigma_u, then each sensor's and actuator's variance): the
analytic values (a) and (b), MuJoCo's average (c), the twin's (d), their paired difference
with its batch-means SE corrected by the exact kappa of the twin's own series, the combined
estimate, the long twin, and the verdicts of ``harness.stages.verdicts`` with their power.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from harness.stages import verdicts as checks
from harness.stages.closed_loop_pair import BatchStats, LongTwinCheck
from harness.stages.closed_loop_plan import CasePlan
from moms import statistics
from moms.statistics import TraceEstimatorVariance
from moms.verdicts import FAILED

#: The batch-means bias correction is uncertain where it is large: below this kappa the finding says so.
#: (On the linear stand-in of MuJoCo, K x (1 + 1e-4), the exact kappa of the difference series is within
#: 12 % of the twin's at 30 batches of tau / 3: 0.63 vs 0.71 (sigma_y), 1.05 vs 0.97 (sigma_u).)
MIN_BATCH_KAPPA = 0.5
#: Pass criterion: simulated within this many standard errors of the sampled analytic value.
N_SE = 3.0
#: Why an estimate is withheld (``CovarianceRow.estimate_note``).
ESTIMATE_WITHHELD = ("withheld: the twin's long run failed its check against the analytic value (the control "
                     "variate (b) + (c) - (d) would carry the twin's error)")
#: The checks of every row (``harness.stages.verdicts``).
CHECKS = checks.CHECKS


@dataclass(frozen=True)
class CovarianceRow:
    """One row of ``closed_loop/covariance.csv``: a quantity of a case, analytic and simulated.

    ``quantity`` is ``sigma_y``, ``sigma_u`` (traces, (m/s)^2 and N^2) or a sensor / actuator
    name (its variance). ``predicted_std_error`` (the exact SE of the twin's average over the
    measured ticks, module docstring) is given for every row (a channel's with S = e_i e_i^T).
    ``simulated`` ± ``std_error`` is MuJoCo's time average (c); ``twin_simulated`` the
    linear twin's (d) over the same ticks and noise; ``difference`` ± ``difference_se``
    their paired difference (c) - (d) (batch means of the per-batch differences);
    ``estimate`` = ``analytic_sampled`` + ``difference`` ± ``estimate_se`` (=
    ``difference_se``) the combined estimate of MuJoCo's value. ``std_error`` is the raw batch-means
    SE of (c), reported only. ``within_3se`` is |(c) - (b)| <= 3 ``criterion_std_error`` (=
    ``predicted_std_error`` + ``difference_se``),
    ``within_3se_difference`` |difference| <= 3 ``difference_se`` (legacy, no family correction).
    ``long_twin`` ± ``long_twin_se`` is the long run of the twin alone (exact SE). ``verdict_<check>``
    is ``"passed"`` or ``"failed"`` for the checks ``plain``, ``paired``, ``long_twin``,
    ``trajectory`` (``harness.stages.verdicts``), ``detectable_<check>`` the relative error in the
    quantity that check detects with 95 % probability (the trajectory check's: its NRMS limit),
    ``p_<check>`` the p-values, ``verdict`` the row's (failed if any check failed).
    ``trajectory_nrms`` is the sample-by-sample normalized RMS of MuJoCo - twin. ``estimate_note`` says
    why ``estimate`` is withheld (NaN), else ``""``.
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
    twin_simulated: float
    difference: float
    difference_se: float
    estimate: float
    estimate_se: float
    within_3se_difference: bool
    long_twin: float = np.nan
    long_twin_se: float = np.nan
    trajectory_nrms: float = np.nan
    verdict: str = ""
    verdict_plain: str = ""
    detectable_plain: float = np.nan
    verdict_paired: str = ""
    detectable_paired: float = np.nan
    verdict_long_twin: str = ""
    detectable_long_twin: float = np.nan
    verdict_trajectory: str = ""
    detectable_trajectory: float = np.nan
    p_plain: float = np.nan
    p_paired: float = np.nan
    p_long_twin: float = np.nan
    estimate_note: str = ""

    @property
    def criterion_std_error(self) -> float:
        """The SE of the plain criterion: ``predicted_std_error`` + ``difference_se`` (module docstring)."""
        if self.predicted_std_error is None:
            return self.std_error
        return self.predicted_std_error + self.difference_se


COVARIANCE_COLUMNS = ("method", "n_c", "feedback", "rho", "quantity", "analytic_continuous", "analytic_sampled",
                      "simulated", "std_error", "within_3se", "predicted_std_error", "twin_simulated", "difference",
                      "difference_se", "estimate", "estimate_se", "within_3se_difference", "long_twin",
                      "long_twin_se", "trajectory_nrms", "verdict", "verdict_plain", "detectable_plain",
                      "verdict_paired", "detectable_paired", "verdict_long_twin", "detectable_long_twin",
                      "verdict_trajectory", "detectable_trajectory", "p_plain", "p_paired", "p_long_twin",
                      "estimate_note")


def quantities(plan: CasePlan, truss) -> list[tuple[str, float, float, TraceEstimatorVariance]]:
    """(name, (a), (b), exact prediction) of every row: sigma_y, sigma_u, each sensor, each actuator.

    Parameters
    ----------
    plan : the planned case (its analytic covariances and predictions).
    truss : the truss (``harness.sim.truss.Truss``: sensor and actuator names).
    """
    cont, samp = plan.continuous, plan.sampled
    quantities = [("sigma_y", cont.sigma_y, samp.sigma_y, plan.predicted_y),
                  ("sigma_u", cont.sigma_u, samp.sigma_u, plan.predicted_u)]
    n_y = len(truss.sensor_names)
    quantities += [(ch, float(cont.y_var[i]), float(samp.y_var[i]), plan.predicted_channels[i])
                   for i, ch in enumerate(truss.sensor_names)]
    quantities += [(ch, float(cont.u_var[i]), float(samp.u_var[i]), plan.predicted_channels[n_y + i])
                   for i, ch in enumerate(truss.actuator_names)]
    return quantities


def batch_kappas(plan: CasePlan, truss, stats: BatchStats) -> list[float]:
    """``batch_kappa`` of every row's quantity for the pair's batches (row order).

    Parameters
    ----------
    plan : the planned case (the exact predictions).
    truss : the truss (row names).
    stats : the pair's batch sums (complete batches, ticks per batch).
    """
    nb, bt = stats.complete_batches, stats.batch_ticks
    return [batch_kappa(p, nb, bt) for *_, p in quantities(plan, truss)]


def covariance_rows(plan: CasePlan, truss, stats: BatchStats, est: statistics.PairedBatchMeans, *,
                    long: LongTwinCheck, kappa: list[float], alpha: float) -> tuple[CovarianceRow, ...]:
    """Every row of a simulated case: the estimates, the combined estimate and the checks.

    Parameters
    ----------
    plan : the planned case.
    truss : the truss (row names).
    stats : the pair's batch sums.
    est : ``stats.estimates()``.
    long : the long twin's values and SEs.
    kappa : ``batch_kappas`` of the rows: the raw batch-means SE of each difference is divided by its sqrt.
    alpha : the case's family-wise false-alarm level (Holm over the rows).
    """
    label = dict(method=plan.method_label, n_c=plan.n_c, feedback=plan.case.feedback, rho=plan.rho)
    qs = quantities(plan, truss)
    nb, bt = stats.complete_batches, stats.batch_ticks
    # every quantity (sigma_y, sigma_u and each channel) has its exact prediction and batch-means bias kappa
    pred = np.array([p.finite_standard_error(nb * bt) for *_, p in qs])
    diff_se = est.difference_std_error / np.sqrt(kappa)  # batch-means bias removed (harness.stages.closed_loop)
    analytic = np.array([b for _, _, b, _ in qs])
    nrms = stats.trajectory_nrms()
    chk = checks.check_case(analytic=analytic, simulated=est.mean_a, predicted_se=pred,
                            difference=est.difference, difference_se=diff_se, long_twin=long.value,
                            long_twin_se=long.se, nrms=nrms, n_batches=nb, alpha=alpha)
    rows = []
    for i, (q, a_val, b_val, p) in enumerate(qs):
        sim_v, se = float(est.mean_a[i]), float(est.std_error_a[i])
        diff, dse = float(est.difference[i]), float(diff_se[i])
        per_check = {}
        for k in CHECKS:
            per_check[f"verdict_{k}"] = str(chk.verdict[k][i])
            per_check[f"detectable_{k}"] = float(chk.detectable[k][i])
        for k in checks.STATISTICAL_CHECKS:
            per_check[f"p_{k}"] = float(chk.p[k][i])
        twin_ok = per_check["verdict_long_twin"] != FAILED
        rows.append(CovarianceRow(**label, quantity=q, analytic_continuous=a_val, analytic_sampled=b_val,
                                  simulated=sim_v, std_error=se,
                                  within_3se=bool(abs(sim_v - b_val) <= N_SE * (pred[i] + dse)),
                                  predicted_std_error=float(pred[i]), twin_simulated=float(est.mean_b[i]),
                                  difference=diff, difference_se=dse,
                                  estimate=b_val + diff if twin_ok else np.nan, estimate_se=dse,
                                  within_3se_difference=bool(abs(diff) <= N_SE * dse),
                                  long_twin=float(long.value[i]), long_twin_se=float(long.se[i]),
                                  trajectory_nrms=float(nrms[i]),
                                  verdict=checks.overall([per_check[f"verdict_{k}"] for k in CHECKS]),
                                  estimate_note="" if twin_ok else ESTIMATE_WITHHELD, **per_check))
    return tuple(rows)


def batch_kappa(pred: TraceEstimatorVariance, n_batches: int, batch_ticks: int) -> float:
    """Expected raw batch-means variance over the true variance of a stationary average (exact).

    Parameters
    ----------
    pred : the quantity's ``TraceEstimatorVariance`` (the twin's series).
    n_batches : complete batches (>= 2).
    batch_ticks : ticks per batch.

    Returns
    -------
    kappa = E[SE_BM^2] / Var(mean) (``TraceEstimatorVariance.batch_means_variance``), > 0.
    """
    kappa = pred.batch_means_variance(n_batches, batch_ticks) / pred.variance_of_mean(n_batches * batch_ticks)
    if not kappa > 0:
        raise ValueError(f"batch-means kappa = {kappa!r} for {n_batches} batches of {batch_ticks} ticks: must be > 0")
    return float(kappa)


def finding(rows: list[CovarianceRow], *, kappa: list[float], batch_s: float) -> str:
    """The significant MuJoCo - twin differences of sigma_y / sigma_u as a sentence, else ``""``.

    Batches so short (a fixed short ``duration_s``) that the batch-means bias correction is
    large (kappa < ``MIN_BATCH_KAPPA``) leave the standard error uncertain; the sentence then says so.

    Parameters
    ----------
    rows : the sigma_y and sigma_u rows.
    kappa : their batch-means kappa.
    batch_s : the batch length, s.
    """
    parts = [f"{r.quantity} MuJoCo - twin = {100 * r.difference / r.analytic_sampled:+.3g} % of (b) "
             f"(± {100 * r.difference_se / r.analytic_sampled:.2g} %, {abs(r.difference) / r.difference_se:.1f} SE)"
             for r in rows if r.verdict_paired == FAILED]
    if not parts:
        return ""
    text = ("MuJoCo differs significantly from its linear twin: " + "; ".join(parts) + ". "
            "The combined estimate includes it; (b) does not.")
    if min(kappa) < MIN_BATCH_KAPPA:
        text += (f" Caution: batches of {batch_s:.3g} s are so short against the loop's correlation time that raw "
                 f"batch means would see only {100 * min(kappa):.0f} % of the variance; the standard error is "
                 "corrected for that but uncertain, and the difference may not be significant (use the automatic "
                 "length, duration_s = 0).")
    return text


def check_text(row: CovarianceRow, check: str) -> str:
    """``"<check> passed (detects >= x %)"`` / ``"<check> FAILED (...)"`` for one row.

    Parameters
    ----------
    row : a covariance row with verdicts.
    check : one of ``CHECKS``.
    """
    v = getattr(row, f"verdict_{check}")
    size = getattr(row, f"detectable_{check}")
    power = (f"NRMS {row.trajectory_nrms:.2g} vs limit {size:.2g}" if check == "trajectory"
             else f"detects >= {100 * size:.2g} %")
    return f"{check} {'FAILED' if v == FAILED else v} ({power})"
