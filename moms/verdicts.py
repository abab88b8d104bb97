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

Amplitude scaling. A difference that a perturbation argument predicts to scale as W^p with the
noise intensity W is fitted by ``fit_scaling_exponent``: weighted least squares of d(s) = A s^p over
the intensity factors s (A linear for fixed p, p profiled on a grid), with the profile-likelihood
confidence interval {p : chi^2(p) - chi^2_min <= chi2_1(level)}.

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
#: Grid of the profiled exponent p in ``fit_scaling_exponent`` (step 0.005 over [-3, 3]).
EXPONENT_GRID = np.linspace(-3.0, 3.0, 1201)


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
    """Fit of d(s) = A s^p to differences measured at intensity factors s.

    Attributes
    ----------
    exponent : p at the chi-square minimum.
    ci_low, ci_high : the profile-likelihood interval of p at ``level`` (clipped to the grid:
        an end on the grid's edge means "unbounded that way").
    amplitude : A at the minimum (units of d).
    chi2_min : the minimum weighted residual sum of squares (1 degree of freedom with 3 points).
    level : confidence level of the interval.
    """

    exponent: float
    ci_low: float
    ci_high: float
    amplitude: float
    chi2_min: float
    level: float

    def contains(self, p: float) -> bool:
        """Whether exponent ``p`` is inside the confidence interval.

        Parameters
        ----------
        p : float
            A predicted exponent.
        """
        return bool(self.ci_low <= p <= self.ci_high)


def fit_scaling_exponent(scales: np.ndarray, d: np.ndarray, se: np.ndarray, *, level: float = 0.99) -> ScalingFit:
    """Weighted least-squares fit of d(s) = A s^p, p profiled, with its profile-likelihood interval.

    For fixed p the model is linear in A: A(p) = sum(w f d) / sum(w f^2), f = s^p, w = 1 / se^2,
    chi^2(p) = sum w (d - A f)^2. The interval is {p : chi^2(p) <= chi^2_min + chi2_1^-1(level)}.

    Parameters
    ----------
    scales : (k,) array
        Intensity factors s > 0 (k >= 2).
    d : (k,) array
        Measured differences at each s (e.g. relative MuJoCo - twin differences).
    se : (k,) array
        Their standard errors, > 0.
    level : float
        Confidence level of the interval.

    Returns
    -------
    ScalingFit
    """
    s, d, se = (np.asarray(x, dtype=float) for x in (scales, d, se))
    if s.shape != d.shape or s.shape != se.shape or s.size < 2 or np.any(s <= 0) or np.any(~(se > 0)):
        raise ValueError(f"scales {s.shape}, d {d.shape}, se {se.shape}: need equal shapes, >= 2 points, s > 0, se > 0")
    w = 1.0 / se ** 2
    f = s[None, :] ** EXPONENT_GRID[:, None]  # (n_grid, k)
    amp = (f * w * d).sum(axis=1) / (f * f * w).sum(axis=1)
    chi2 = ((d - amp[:, None] * f) ** 2 * w).sum(axis=1)
    i = int(np.argmin(chi2))
    inside = EXPONENT_GRID[chi2 <= chi2[i] + float(scipy.stats.chi2(1).ppf(level))]
    return ScalingFit(exponent=float(EXPONENT_GRID[i]), ci_low=float(inside.min()), ci_high=float(inside.max()),
                      amplitude=float(amp[i]), chi2_min=float(chi2[i]), level=level)
