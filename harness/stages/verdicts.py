"""The closed-loop checks of a case: their verdicts, their power, and the cause of a MuJoCo - twin difference.

Four checks per covariance row (sigma_y, sigma_u, each sensor's and actuator's variance):

plain       MuJoCo (c) vs the sampled analytic value (b), SE = predicted SE + min(difference SE,
            predicted SE) (Minkowski, ``harness.stages.closed_loop``); normal reference. The cap: under
            "no error" the difference SE is ~1/200 of the predicted one; a difference SE above it means
            MuJoCo and its twin are not paired (below), and must not widen this check's SE.
paired      MuJoCo (c) vs its twin (d) on the same noise, SE of the batch-means difference
            (corrected by the exact kappa); Student t with n_batches - 1 degrees of freedom.
            Sees what MuJoCo adds to the linear loop (plant, integration), not what they share.
            Also failed (p = 0) when the difference SE exceeds the twin's own predicted SE: for two
            series of equal spread that means a correlation below 1/2, i.e. the twin does not describe
            MuJoCo (a diverging or different plant), whatever the means say.
long_twin   the long run of the twin alone (``harness.sim.long_twin``) vs (b), exact SE:
            sees what the twin and MuJoCo share (noise scaling, the controller as run) and
            the covariance formula itself. Together with ``paired`` it makes (c) vs (b) precise.
trajectory  normalized RMS of MuJoCo - twin sample by sample, sqrt(sum |y_M - y_T|^2 / sum |y_T|^2),
            against ``TRAJECTORY_NRMS_LIMIT``: sees faults that barely move a covariance.

False alarms. The three statistical checks of all rows of a case form one family; Holm's
step-down at level alpha / n_cases per case (``moms.verdicts.holm_reject``) keeps the run's
family-wise false-alarm rate <= ``FAMILY_ALPHA`` (1 %) by Bonferroni over the cases.

Power. Each check's ``detectable`` is the relative error it detects with probability 95 % at
the strictest threshold of its family (``moms.verdicts.detectable_error``).

Trajectory limit. MuJoCo differs from its twin sample by sample by its integration error
(RK4 at h = 1e-4 s against the exact ZOH: 0.08 % rms of y, amplitude-independent) and by the bars'
geometric nonlinearity (an O(|q| / L) relative force error: 1.1 % rms of y at the paper's W on
MOMS:24:collocated, measured; per channel at most 1.9 %, on v_b9_x over the default run's three cases, and
0.1 % for the actuators). A limit of 20 %, 10x the largest measured channel, leaves the noise level room for a
factor ~100 in W (the nonlinear part grows as sqrt(W)) and still sees any fault that moves the trajectory by 20 %:
a sign error (NRMS 2 on its channel), a gain, stiffness or damping error of a few %. It is a bound,
not a test statistic: its false-alarm rate is not a probability but the margin above.

Cause of a significant MuJoCo - twin difference (``attribute_cause``). By a perturbation argument,
with f(q) = K q + f_2(q, q) + f_3(q, q, q) the response is y = y_1 + y_2 + y_3 + ..., y_i of order
W^(i/2) in the noise intensity W; E[y_1 y_2] is a third moment of a Gaussian, zero, so
E|y|^2 - E|y_1|^2 = E|y_2|^2 + 2 E[y_1 y_3] + ... = O(W^2): the *relative* difference of a variance
grows as W^1 (``PREDICTED_EXPONENT_NONLINEAR``). An integration or linear model error scales the
response with it: relative difference W^0. The pair is rerun at ``CAUSE_INTENSITY_SCALES`` x (W, V),
same seeds, r(s) = a + b s is fitted batch by batch (the runs share their noise, so their difference
across s is measured far more precisely than each), and the local exponent b / (a + b) at s = 1
is reported with its 99 % interval; the cause is named when the interval lies on one side of 1/2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from moms import verdicts
from moms.verdicts import FAILED, NOT_SIGNIFICANT, PASSED

#: Family-wise false-alarm rate of a run's closed-loop checks.
FAMILY_ALPHA = 0.01
#: Sample-by-sample MuJoCo - twin normalized RMS above which the trajectory check fails (module docstring).
TRAJECTORY_NRMS_LIMIT = 0.2
#: Statistical checks per row, in family order.
STATISTICAL_CHECKS = ("plain", "paired", "long_twin")
#: Every check of a row, in column order.
CHECKS = STATISTICAL_CHECKS + ("trajectory",)
#: Intensity factors of the cause diagnosis (both noises), besides 1.
CAUSE_INTENSITY_SCALES = (0.25, 4.0)
#: Exponent of the relative variance difference in W: a nonlinearity (1), a linear or integration error (0).
PREDICTED_EXPONENT_NONLINEAR = 1.0
PREDICTED_EXPONENT_LINEAR = 0.0
#: The exponent that separates the two causes (``attribute_cause``).
CAUSE_BOUNDARY = 0.5 * (PREDICTED_EXPONENT_NONLINEAR + PREDICTED_EXPONENT_LINEAR)
#: Confidence level of the exponent's interval.
CAUSE_LEVEL = 0.99
CAUSE_AMPLITUDE = "amplitude (grows with W as a nonlinearity does: the bars' geometric one or another)"
CAUSE_NOT_AMPLITUDE = "not amplitude (constant in W: a linear model or integration error)"
CAUSE_UNEXPLAINED = "unexplained"


@dataclass(frozen=True, eq=False)
class CaseChecks:
    """Verdicts of one case's rows, (n_q,) arrays in row order.

    Attributes
    ----------
    p : {check: (n_q,) p-values} of the statistical checks.
    verdict : {check: (n_q,) "passed" / "failed"}, the trajectory check included.
    detectable : {check: (n_q,) relative error detected with 95 % probability}; the trajectory
        check's is its limit (an NRMS).
    """

    p: dict[str, np.ndarray]
    verdict: dict[str, np.ndarray]
    detectable: dict[str, np.ndarray]


def check_case(*, analytic: np.ndarray, simulated: np.ndarray, predicted_se: np.ndarray, difference: np.ndarray,
               difference_se: np.ndarray, long_twin: np.ndarray, long_twin_se: np.ndarray, nrms: np.ndarray,
               n_batches: int, alpha: float) -> CaseChecks:
    """The four checks of a case's rows and their power.

    Parameters
    ----------
    analytic : (n_q,) sampled analytic values (b).
    simulated : (n_q,) MuJoCo's time averages (c).
    predicted_se : (n_q,) exact SE of the twin's average over the measured ticks.
    difference, difference_se : (n_q,) MuJoCo - twin and its SE.
    long_twin, long_twin_se : (n_q,) the long twin's averages and their exact SE.
    nrms : (n_q,) sample-by-sample normalized RMS of MuJoCo - twin.
    n_batches : batches of the difference (its t reference has n_batches - 1 degrees of freedom).
    alpha : the case's family-wise level (``FAMILY_ALPHA`` / number of cases).

    Returns
    -------
    CaseChecks
    """
    dof = {"plain": None, "paired": float(n_batches - 1), "long_twin": None}
    plain_se = predicted_se + np.minimum(difference_se, predicted_se)
    with np.errstate(invalid="ignore", divide="ignore"):
        z = {"plain": (simulated - analytic) / plain_se, "paired": difference / difference_se,
             "long_twin": (long_twin - analytic) / long_twin_se}
    p = {k: verdicts.two_sided_p(z[k], dof=dof[k]) for k in STATISTICAL_CHECKS}
    p["paired"] = np.where(difference_se <= predicted_se, p["paired"], 0.0)  # not paired (docstring)
    m = analytic.size * len(STATISTICAL_CHECKS)
    reject = verdicts.holm_reject(np.concatenate([p[k] for k in STATISTICAL_CHECKS]), alpha=alpha)
    reject = reject.reshape(len(STATISTICAL_CHECKS), analytic.size)
    verdict = {k: np.where(reject[i], FAILED, PASSED) for i, k in enumerate(STATISTICAL_CHECKS)}
    verdict["trajectory"] = np.where(np.asarray(nrms) <= TRAJECTORY_NRMS_LIMIT, PASSED, FAILED)  # NaN fails
    ses = {"plain": plain_se, "paired": difference_se, "long_twin": long_twin_se}
    detectable = {k: verdicts.detectable_error(ses[k], analytic, crit=verdicts.critical_value(alpha=alpha, m=m,
                                                                                              dof=dof[k]), dof=dof[k])
                  for k in STATISTICAL_CHECKS}
    detectable["trajectory"] = np.full(analytic.size, TRAJECTORY_NRMS_LIMIT)
    return CaseChecks(p=p, verdict=verdict, detectable=detectable)


def overall(verdict_list: list[str]) -> str:
    """"failed" if any verdict failed, else "passed".

    Parameters
    ----------
    verdict_list : verdict strings.
    """
    return FAILED if FAILED in verdict_list else PASSED


@dataclass(frozen=True, eq=False)
class CauseDiagnosis:
    """Why MuJoCo and its twin differ: the relative difference's scaling with the noise intensity.

    Attributes
    ----------
    cause : ``NOT_SIGNIFICANT`` (no significant difference, nothing rerun), ``CAUSE_AMPLITUDE``,
        ``CAUSE_NOT_AMPLITUDE`` or ``CAUSE_UNEXPLAINED``.
    quantity : the row diagnosed (the most significant MuJoCo - twin difference), or "".
    scales : (k,) intensity factors s (1 first); rel_difference : (k,) (c - d) / (b) at each s.
    exponent, ci_low, ci_high : the local exponent of the difference in W and its ``CAUSE_LEVEL``
        interval (``moms.verdicts.fit_amplitude_scaling``; NaN if not fitted).
    """

    cause: str
    quantity: str
    scales: np.ndarray
    rel_difference: np.ndarray
    exponent: float
    ci_low: float
    ci_high: float

    def text(self) -> str:
        """One line for the report."""
        if self.cause == NOT_SIGNIFICANT:
            return "MuJoCo vs twin: no significant difference; cause: not significant"
        pts = ", ".join(f"x{s:g}: {100 * d:+.3g} %" for s, d in zip(self.scales, self.rel_difference))
        return (f"{self.quantity} MuJoCo - twin relative to (b) at intensity {pts}; exponent in W "
                f"{self.exponent:.3f} [{self.ci_low:.3f}, {self.ci_high:.3f}] ({100 * CAUSE_LEVEL:g} %, predicted: "
                f"{PREDICTED_EXPONENT_NONLINEAR:g} for a nonlinearity, {PREDICTED_EXPONENT_LINEAR:g} for a linear "
                f"or integration error); cause: {self.cause}")


NO_DIAGNOSIS = CauseDiagnosis(cause=NOT_SIGNIFICANT, quantity="", scales=np.zeros(0), rel_difference=np.zeros(0),
                              exponent=np.nan, ci_low=np.nan, ci_high=np.nan)


def attribute_cause(quantity: str, scales: np.ndarray, batches: np.ndarray, *, se_scale: float = 1.0) -> CauseDiagnosis:
    """Name the cause the scaling supports: amplitude (exponent 1), not amplitude (0), else unexplained.

    A cause is named only when the whole 99 % interval is on its side of ``CAUSE_BOUNDARY``
    (halfway between the two predictions): the predictions hold at leading order, and higher
    orders (W^2 in a variance, measured: an exponent of 1.04 for an artificial cubic force at a 5 %
    effect) move the exponent by a few hundredths, so "contains exactly 1" would be too strict; an
    interval across the boundary (both parts present, or too uncertain) is "unexplained".

    Parameters
    ----------
    quantity : the diagnosed row.
    scales : (k,) intensity factors (1 first).
    batches : (n, k) relative MuJoCo - twin difference of each batch at each s (the runs share seeds).
    se_scale : factor on the batch-means SEs (1 / sqrt(kappa)).
    """
    fit = verdicts.fit_amplitude_scaling(scales, batches, se_scale=se_scale, level=CAUSE_LEVEL)
    cause = CAUSE_UNEXPLAINED
    if fit.ci_low > CAUSE_BOUNDARY:
        cause = CAUSE_AMPLITUDE
    elif fit.ci_high < CAUSE_BOUNDARY:
        cause = CAUSE_NOT_AMPLITUDE
    return CauseDiagnosis(cause=cause, quantity=quantity, scales=np.asarray(scales, dtype=float),
                          rel_difference=np.asarray(batches, dtype=float).mean(axis=0), exponent=fit.exponent,
                          ci_low=fit.ci_low, ci_high=fit.ci_high)
