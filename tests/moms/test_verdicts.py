"""Tests of ``moms.verdicts`` (pure statistics) and of ``harness.stages.verdicts.check_case`` on arrays.

Oracles:
* Holm's procedure against its definition written out by brute force (every step's
  comparison p_(k) <= alpha / (m - k + 1)) over random p-values (hypothesis), and its
  family-wise error rate on independent null p-values by simulation:
  5,000 families of 33 uniform p-values at alpha = 1 %, the rate within 4 binomial SE of <= 1 % (Holm is exact for
  independent nulls only in the Bonferroni limit, so the rate is below alpha, not equal).
* ``detectable_error``: an error of that size gives |z| above the threshold with probability 95 %
  (normal quantiles, the definition).
* ``fit_amplitude_scaling`` recovers the local exponent b / (a + b) of r = a + b s exactly from
  noise-free batches (p = 1, 0, 0.5), and its 99 % interval covers the true exponent in >= 97 % of
  1,000 noisy replicas (delta method: approximate; 99 % nominal minus 4 binomial SE at N = 1000 is 0.977).
* ``attribute_cause`` names amplitude for r ~ s, not amplitude for r constant, and unexplained
  when the interval contains both 0 and 1.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats
from hypothesis import given, settings
from hypothesis import strategies as st

from moms import verdicts

ALPHA = 0.01


def holm_brute(p: np.ndarray, alpha: float) -> np.ndarray:
    """Holm written out: sort, find the first k with p_(k) > alpha / (m - k), reject those before it."""
    m = len(p)
    order = sorted(range(m), key=lambda i: (p[i], i))
    reject = np.zeros(m, dtype=bool)
    for k, i in enumerate(order):
        if p[i] > alpha / (m - k):
            return reject
        reject[i] = True
    return reject


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(min_value=0.0, max_value=1.0), min_size=1, max_size=40),
       st.sampled_from([0.001, 0.01, 0.05]))
def test_holm_matches_its_definition(p, alpha):
    p = np.array(p)
    np.testing.assert_array_equal(verdicts.holm_reject(p, alpha=alpha), holm_brute(p, alpha))


def test_holm_family_wise_rate_on_null_families():
    rng = np.random.default_rng(18)
    n_fam, m = 5_000, 33
    any_reject = np.array([verdicts.holm_reject(rng.uniform(size=m), alpha=ALPHA).any() for _ in range(n_fam)])
    rate = any_reject.mean()
    assert rate <= ALPHA + 4 * np.sqrt(ALPHA * (1 - ALPHA) / n_fam)


def test_holm_rejects_a_clear_error_and_refuses_bad_alpha():
    p = np.r_[1e-9, np.full(10, 0.5)]
    assert verdicts.holm_reject(p, alpha=ALPHA).tolist() == [True] + [False] * 10
    with pytest.raises(ValueError, match="alpha"):
        verdicts.holm_reject(p, alpha=0.0)


def test_two_sided_p_and_critical_value_agree():
    c = verdicts.critical_value(alpha=ALPHA, m=33)
    assert verdicts.two_sided_p(np.array([c]))[0] == pytest.approx(ALPHA / 33, rel=1e-9)
    ct = verdicts.critical_value(alpha=ALPHA, m=33, dof=29)
    assert verdicts.two_sided_p(np.array([ct]), dof=29)[0] == pytest.approx(ALPHA / 33, rel=1e-9)
    assert ct > c  # a t reference is wider
    assert verdicts.two_sided_p(np.array([np.nan, np.inf])).tolist() == [0.0, 0.0]  # a diverged run fails


def test_detectable_error_is_detected_with_95_percent():
    se, ref = 0.02, 4.0
    c = verdicts.critical_value(alpha=ALPHA, m=33)
    d = verdicts.detectable_error(np.array([se]), np.array([ref]), crit=c)[0]
    z_mean = d * ref / se
    prob = scipy.stats.norm.sf(c - z_mean) + scipy.stats.norm.cdf(-c - z_mean)
    assert prob == pytest.approx(verdicts.DETECTION_POWER, abs=1e-6)


SCALES = np.array([1.0, 0.25, 4.0])


@pytest.mark.parametrize("a, b, p_true", [(0.0, 3e-3, 1.0), (3e-3, 0.0, 0.0), (1e-3, 1e-3, 0.5)])
def test_fit_recovers_a_noise_free_scaling(a, b, p_true):
    batches = np.tile(a + b * SCALES, (30, 1)) * (1 + 1e-6 * np.arange(30))[:, None]
    fit = verdicts.fit_amplitude_scaling(SCALES, batches)
    assert fit.exponent == pytest.approx(p_true, abs=1e-4)
    assert fit.exponent_se < 1e-4


def test_fit_interval_covers_the_true_exponent():
    """Batches with a common noise across the scales (same seeds) plus a small independent part."""
    rng = np.random.default_rng(7)
    covered, n = 0, 1000
    for _ in range(n):
        common = 1e-3 * rng.standard_normal((30, 1))  # r(1) then significant at ~5 SE, as when diagnosed
        own = 2e-4 * rng.standard_normal((30, 3)) * np.sqrt(SCALES)
        batches = 1e-3 * SCALES + common + own
        covered += verdicts.fit_amplitude_scaling(SCALES, batches, level=0.99).contains(1.0)
    assert covered / n >= 0.97


def test_attribute_cause_names_only_what_the_data_support():
    from harness.stages import verdicts as checks

    rng = np.random.default_rng(3)
    common = 1e-2 * rng.standard_normal((30, 1))  # shared by the scales: cancels in the fit
    noise = 1e-5 * rng.standard_normal((30, 3))
    grows = 2e-3 * SCALES + common * 0 + noise
    assert checks.attribute_cause("sigma_y", SCALES, grows).cause == checks.CAUSE_AMPLITUDE
    const = 2e-3 + common * 1e-2 + noise
    assert checks.attribute_cause("sigma_y", SCALES, const).cause == checks.CAUSE_NOT_AMPLITUDE
    # too uncertain to tell 0 from 1
    vague = 2e-3 * SCALES + 1e-2 * rng.standard_normal((30, 3))
    assert checks.attribute_cause("sigma_y", SCALES, vague).cause == checks.CAUSE_UNEXPLAINED


def test_check_case_verdicts_on_arrays():
    from harness.stages import verdicts as checks

    b = np.array([1.0, 2.0])
    ok = dict(analytic=b, simulated=b.copy(), predicted_se=0.1 * b, difference=np.zeros(2),
              difference_se=1e-3 * b, long_twin=b.copy(), long_twin_se=5e-3 * b, nrms=np.full(2, 0.01),
              n_batches=30, alpha=ALPHA)
    res = checks.check_case(**ok)
    assert all(v == "passed" for k in checks.CHECKS for v in res.verdict[k])
    bad = checks.check_case(**{**ok, "long_twin": b * 1.05, "nrms": np.array([0.01, 0.5])})
    assert bad.verdict["long_twin"].tolist() == ["failed", "failed"]
    assert bad.verdict["trajectory"].tolist() == ["passed", "failed"]
    assert bad.verdict["plain"].tolist() == ["passed", "passed"]
    # a difference SE above the twin's own SE: not paired, the paired check fails whatever the mean
    unpaired = checks.check_case(**{**ok, "difference_se": 0.2 * b})
    assert unpaired.verdict["paired"].tolist() == ["failed", "failed"]
    np.testing.assert_allclose(res.detectable["long_twin"], (verdicts.critical_value(alpha=ALPHA, m=6)
                                                             + scipy.stats.norm.ppf(0.95)) * 5e-3)
