"""Verdicts of validation checks: p-values, Holm's step-down over a family, power, amplitude-scaling fits.

A check compares an estimate with a reference, ``z = (estimate - reference) / SE``. Over a family of
m checks (the rows of a run) the false alarms are controlled family-wise with Holm's step-down
procedure: sort the two-sided p-values p_(1) <= ... <= p_(m); reject H_(1) .. H_(k-1) where k is the
first index with p_(k) > alpha / (m - k + 1). Its family-wise error rate is <= alpha for any
dependence between the checks (Holm 1979), so an unmodified run passes with probability >= 1 - alpha.

Power. The strictest threshold a check meets in Holm's procedure is the Bonferroni one,
|z| > c = Phi^-1(1 - alpha / (2 m)); an error of size (c + Phi^-1(power)) SE is detected with at
least probability ``power`` (one-sided tail beyond c; the other tail only adds). That size, over the
reference, is the check's *detectable relative error* (``detectable_error``): a "passed" means
"no error above it", nothing finer.

Amplitude scaling. A relative difference measured at noise-intensity factors s (same seeds) is
fitted by ``fit_amplitude_scaling`` as r(s) = a + b s, batch by batch (the runs share their noise),
and summarized by its local exponent p = b / (a + b) at s = 1 with a t interval: 0 for a difference
constant in W, 1 for one that grows as W.

References
----------
S. Holm, "A simple sequentially rejective multiple test procedure", Scand. J. Statist. 6 (1979) 65-70.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.stats

#: Verdict strings (one source: covariance.csv, the manifest, report.md and the campaign read them).
PASSED = "passed"
FAILED = "failed"
NOT_SIGNIFICANT = "not significant"
#: Probability with which an error of the detectable size is detected (``detectable_error``).
DETECTION_POWER = 0.95


def two_sided_p(z: np.ndarray, *, dof: float | None = None) -> np.ndarray:
    """Two-sided p-values of standardized differences.

    Parameters
    ----------
    z : (m,) array
        (estimate - reference) / SE; NaN or inf (a diverged simulation) give p = 0.
    dof : float, optional
        Degrees of freedom of a Student t reference (an SE from batch means); default normal.

    Returns
    -------
    (m,) array
        P(|Z| >= |z|).
    """
    z = np.abs(np.asarray(z, dtype=float))
    dist = scipy.stats.norm if dof is None else scipy.stats.t(dof)
    p = 2.0 * dist.sf(z)
    return np.where(np.isfinite(z), p, 0.0)


def holm_reject(p: np.ndarray, *, alpha: float) -> np.ndarray:
    """Holm's step-down procedure at family-wise level alpha.

    Parameters
    ----------
    p : (m,) array
        p-values of the family.
    alpha : float
        Family-wise error rate, 0 < alpha < 1.

    Returns
    -------
    (m,) bool array
        True where the hypothesis "no error" is rejected (the check failed).
    """
    if not 0 < alpha < 1:
        raise ValueError(f"alpha = {alpha!r}: must be in (0, 1)")
    p = np.asarray(p, dtype=float)
    m = p.size
    order = np.argsort(p, kind="stable")
    reject = np.zeros(m, dtype=bool)
    for k, i in enumerate(order):
        if not p[i] <= alpha / (m - k):
            break
        reject[i] = True
    return reject


def critical_value(*, alpha: float, m: int, dof: float | None = None) -> float:
    """The strictest |z| threshold of Holm's procedure over m checks (Bonferroni's, alpha / m two-sided).

    Parameters
    ----------
    alpha : float
        Family-wise error rate.
    m : int
        Checks in the family, >= 1.
    dof : float, optional
        Student t degrees of freedom; default normal.

    Returns
    -------
    float
        c with P(|Z| > c) = alpha / m.
    """
    if m < 1:
        raise ValueError(f"m = {m!r}: must be >= 1")
    dist = scipy.stats.norm if dof is None else scipy.stats.t(dof)
    return float(dist.isf(alpha / (2.0 * m)))


def detectable_error(se: np.ndarray, reference: np.ndarray, *, crit: float, dof: float | None = None,
                     power: float = DETECTION_POWER) -> np.ndarray:
    """Smallest relative error a check detects with probability ``power`` at threshold ``crit``.

    Parameters
    ----------
    se : (m,) array
        Standard errors of the checked differences, in the reference's units.
    reference : (m,) array
        The values the errors are relative to (nonzero).
    crit : float
        |z| threshold (``critical_value``).
    dof : float, optional
        Student t degrees of freedom of the SE; default normal.
    power : float
        Detection probability, in (0.5, 1).

    Returns
    -------
    (m,) array
        (crit + q_power) SE / |reference|, dimensionless.
    """
    dist = scipy.stats.norm if dof is None else scipy.stats.t(dof)
    return (crit + float(dist.ppf(power))) * np.asarray(se, dtype=float) / np.abs(np.asarray(reference, dtype=float))


@dataclass(frozen=True, eq=False)
class ScalingFit:
    """Fit of r(s) = a + b s to relative differences measured at intensity factors s, batch-paired.

    The local exponent of |r| in s at s = 1 is p = d ln r / d ln s = b / (a + b): 0 for a difference
    constant in s, 1 for one proportional to it (the two parts a perturbation argument separates).

    Attributes
    ----------
    intercept, slope : a and b (units of r) and their standard errors ``intercept_se``, ``slope_se``.
    exponent : p = b / (a + b); exponent_se : its delta-method SE.
    ci_low, ci_high : p -/+ t_{(1 + level) / 2, n - 1} exponent_se.
    level : confidence level of the interval.
    """

    intercept: float
    intercept_se: float
    slope: float
    slope_se: float
    exponent: float
    exponent_se: float
    ci_low: float
    ci_high: float
    level: float

    def contains(self, p: float) -> bool:
        """Whether exponent ``p`` is inside the confidence interval.

        Parameters
        ----------
        p : float
            A predicted exponent.
        """
        return bool(self.ci_low <= p <= self.ci_high)


def fit_amplitude_scaling(scales: np.ndarray, batches: np.ndarray, *, se_scale: float = 1.0,
                          level: float = 0.99) -> ScalingFit:
    """Batch-paired least squares of r(s) = a + b s and the local exponent b / (a + b) with its interval.

    The runs at the different s share their noise (same seeds), so their errors are strongly
    correlated: each batch i gets its own least-squares (a_i, b_i) over the scales, and the means
    over the n batches have the batch-means covariance (Law 2015, Sec. 11.2: common random numbers).

    Parameters
    ----------
    scales : (k,) array
        Intensity factors s > 0, k >= 2, not all equal.
    batches : (n, k) array
        Relative difference of each batch at each s, n >= 3.
    se_scale : float
        Factor on the batch-means standard errors (1 / sqrt(kappa) for batches shorter than the
        correlation time).
    level : float
        Confidence level of the interval.

    Returns
    -------
    ScalingFit
    """
    s = np.asarray(scales, dtype=float)
    r = np.asarray(batches, dtype=float)
    if r.ndim != 2 or r.shape[1] != s.size or r.shape[0] < 3 or s.size < 2 or np.ptp(s) == 0 or np.any(s <= 0):
        raise ValueError(f"scales {s.shape}, batches {r.shape}: need (n >= 3, k >= 2) batches, distinct s > 0")
    design = np.column_stack([np.ones_like(s), s])
    coef = np.linalg.lstsq(design, r.T, rcond=None)[0].T  # (n, 2): a_i, b_i
    n = coef.shape[0]
    mean = coef.mean(axis=0)
    cov = np.cov(coef.T, ddof=1) / n * se_scale ** 2
    a, b = mean
    grad = np.array([-b, a]) / (a + b) ** 2  # d(b / (a + b)) / d(a, b)
    p_se = float(np.sqrt(max(grad @ cov @ grad, 0.0)))
    p = float(b / (a + b))
    half = float(scipy.stats.t(n - 1).ppf(0.5 + level / 2)) * p_se
    return ScalingFit(intercept=float(a), intercept_se=float(np.sqrt(cov[0, 0])), slope=float(b),
                      slope_se=float(np.sqrt(cov[1, 1])), exponent=p, exponent_se=p_se, ci_low=p - half,
                      ci_high=p + half, level=level)
