"""The closed-loop stage's key figures, typed: per case (``CaseSummary``) and the run's verdict (``ChecksSummary``).

``harness.stages.closed_loop.CaseResult.summary`` fills a ``CaseSummary``; the manifest shows it
as JSON (``harness.jsonable``: the simulated case's figures ``INLINE``, beside the label, and
the detectable errors ``KEYED`` by quantity), ``results/summary.npz`` stores it
(``harness.io.artifacts.save_summary``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from harness.jsonable import INLINE, JSON_FORM, KEYED


@dataclass(frozen=True, eq=False)
class QuantitySummary:
    """sigma_y or sigma_u of a simulated case: (a) .. (d), the estimate and the long twin (``CovarianceRow``).

    Attributes
    ----------
    analytic_continuous, analytic_sampled : (a) and (b).
    simulated, std_error : (c) MuJoCo and its batch-means standard error.
    twin_simulated : (d) the linear twin.
    difference, difference_se : (c) - (d) and its standard error.
    estimate, estimate_se : (b) + (c) - (d) and its standard error (NaN where withheld).
    long_twin, long_twin_se : the long twin's value and its exact standard error.
    trajectory_nrms : sample-by-sample MuJoCo - twin NRMS.
    verdict : the row's verdict.
    """

    analytic_continuous: float
    analytic_sampled: float
    simulated: float
    std_error: float
    twin_simulated: float
    difference: float
    difference_se: float
    estimate: float
    estimate_se: float
    long_twin: float
    long_twin_se: float
    trajectory_nrms: float
    verdict: str


@dataclass(frozen=True, eq=False)
class DetectableSummary:
    """The relative error each check of a quantity detects with 95 % probability (``harness.stages.verdicts.CHECKS``).

    Attributes
    ----------
    quantity : ``"sigma_y"`` or ``"sigma_u"`` (the key in JSON).
    plain, paired, long_twin, trajectory : the check's detectable relative error.
    """

    quantity: str
    plain: float
    paired: float
    long_twin: float
    trajectory: float


@dataclass(frozen=True, eq=False)
class LongTwinSummary:
    """The long twin run of a case (``harness.sim.long_twin``).

    Attributes
    ----------
    chains, observed_ticks, stride_ticks : chains, observed ticks per chain, ticks between observations.
    wall_s : its wall time, s.
    rel_se_sigma_y, rel_se_sigma_u : its standard errors relative to (b).
    """

    chains: int
    observed_ticks: int
    stride_ticks: int
    wall_s: float
    rel_se_sigma_y: float
    rel_se_sigma_u: float


@dataclass(frozen=True, eq=False)
class SimulatedCaseSummary:
    """What a simulated case adds to its label (``CaseResult``'s fields and ratios of its two rows).

    Attributes
    ----------
    start : ``"stationary"`` or ``"rest"``.
    wall_s, twin_wall_s : wall time of the case and of its twin, s.
    ticks_per_s : controller ticks simulated per wall second.
    sigma_y, sigma_u : the two trace rows.
    rel_se_sigma_y, rel_se_sigma_u : ``std_error / simulated``.
    rel_se_estimate_sigma_y, rel_se_estimate_sigma_u : ``estimate_se / estimate``.
    predicted_rel_se_sigma_y, predicted_rel_se_sigma_u : ``predicted_std_error / analytic_sampled``.
    simulated_s, burn_in_s, slowest_time_constant_s : simulated length, burn-in and slowest
        closed-loop time constant, s.
    within_3se, within_3se_difference : both rows within 3 SE (legacy columns).
    finding : a significant MuJoCo - twin difference, else ``""``.
    batch_lag1_corr, batch_lag1_corr_difference : lag-1 correlation of the batch means (MuJoCo, difference).
    batch_kappa_sigma_y, batch_kappa_sigma_u : batch-means variance ratio of the twin's series.
    std_error_over_predicted_sigma_y, std_error_over_predicted_sigma_u : ``std_error / predicted_std_error``.
    verdict : ``"passed"`` / ``"failed"``.
    failed_checks : ``"<quantity>:<check>"`` of every failed check.
    detectable : per quantity, the detectable errors of its checks.
    long_twin : the long twin run.
    cause, cause_text : the diagnosed cause of a significant MuJoCo - twin difference and its line.
    cause_exponent : the fitted exponent in W (NaN if not fitted).
    cause_ci : its 99 % interval (low, high).
    """

    start: str
    wall_s: float
    twin_wall_s: float
    ticks_per_s: float
    sigma_y: QuantitySummary
    sigma_u: QuantitySummary
    rel_se_sigma_y: float
    rel_se_sigma_u: float
    rel_se_estimate_sigma_y: float
    rel_se_estimate_sigma_u: float
    predicted_rel_se_sigma_y: float
    predicted_rel_se_sigma_u: float
    simulated_s: float
    burn_in_s: float
    slowest_time_constant_s: float
    within_3se: bool
    within_3se_difference: bool
    finding: str
    batch_lag1_corr: float
    batch_lag1_corr_difference: float
    batch_kappa_sigma_y: float
    batch_kappa_sigma_u: float
    std_error_over_predicted_sigma_y: float
    std_error_over_predicted_sigma_u: float
    verdict: str
    failed_checks: tuple[str, ...]
    detectable: tuple[DetectableSummary, ...] = field(metadata={JSON_FORM: KEYED})
    long_twin: LongTwinSummary
    cause: str
    cause_text: str
    cause_exponent: float
    cause_ci: tuple[float, ...]

    def detectable_of(self, quantity: str) -> DetectableSummary:
        """The detectable errors of ``quantity`` (``"sigma_y"`` or ``"sigma_u"``; else ``ValueError``).

        Parameters
        ----------
        quantity : str
            A quantity of ``detectable``.

        Returns
        -------
        DetectableSummary
        """
        for d in self.detectable:
            if d.quantity == quantity:
                return d
        raise ValueError(f"quantity {quantity!r}: must be one of {', '.join(d.quantity for d in self.detectable)}")


@dataclass(frozen=True, eq=False)
class CaseSummary:
    """Key figures of one closed-loop case (an element of the manifest's ``summary.closed_loop``).

    Attributes
    ----------
    method, n_c, feedback, rho : the case (ROM method label, order, feedback set, rho).
    status : the case's status (simulated, design failed, unstable).
    failure : why the design failed; ``None`` otherwise.
    spectral_radius : of the unstable sampled loop; ``None`` otherwise.
    simulated : the figures of a simulated case (shown beside the label); ``None`` otherwise.
    """

    method: str
    n_c: int
    feedback: str
    rho: float
    status: str
    failure: str | None = None
    spectral_radius: float | None = None
    simulated: SimulatedCaseSummary | None = field(default=None, metadata={JSON_FORM: INLINE})


@dataclass(frozen=True, eq=False)
class ChecksSummary:
    """The run's validation verdict (the manifest's ``summary.checks``; the CLI's exit status reads it).

    Attributes
    ----------
    verdict : ``"passed"`` / ``"failed"`` over every check of the run.
    family_alpha : the family-wise false-alarm rate of the run's checks.
    failed : ``"<case>:<quantity>:<check>"`` of every failed check.
    """

    verdict: str
    family_alpha: float
    failed: tuple[str, ...]
