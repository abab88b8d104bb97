"""Cells of the campaign summary tables (harness.report.campaign): mean ± CI half-width, or n/a alone."""

from __future__ import annotations

import math

from harness.report import campaign as rc
from harness.stages.claims import t_interval


def test_a_quantity_no_seed_has_is_n_a_alone():
    """K̄ of a free-free truss driven only rigidly is NaN on every seed: one "n/a", not "n/a ± n/a"."""
    assert rc._mean_ci(t_interval([math.nan, math.nan])) == "n/a"
    assert rc._mean_ci(t_interval([])) == "n/a"


def test_one_seed_has_a_mean_and_no_interval():
    assert rc._mean_ci(t_interval([0.25, math.nan])) == "0.25 ± n/a"


def test_two_seeds_give_the_t_interval_half_width():
    m = t_interval([1.0, 3.0])  # mean 2, half-width t(0.975, 1) * sqrt(2) / sqrt(2) = 12.706
    assert rc._mean_ci(m) == "2 ± 13"
