"""The claim table (harness.stages.claims): one declaration, read by a run and across seeds alike.

Synthetic sweep and Table 2 rows (no MuJoCo): the thresholds the issue fixed (2 unstable designs of
410 are not "much less robust"; "significantly" is a 2.3 % margin), the composite statistics that
make one claim of each statement, and the agreement of a run's verdict with a one-seed campaign's.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from harness.stages import claims as cl
from moms.lqg import SweepRow
from moms.methods import Method
from moms.reduction import Table2Row

SIZES = (24,)
N_RHO = 41


def _rows(method: str, feedback: str, *, sigma_y_scale: float = 1.0, n_unstable: int = 0,
          high_scale: float | None = None) -> list[SweepRow]:
    """A curve sigma_y = scale / sqrt(sigma_u) over 4 decades of sigma_u; the top third scaled by high_scale."""
    su = np.logspace(-2, 2, N_RHO)
    out = []
    for k, u in enumerate(su):
        s = sigma_y_scale * (high_scale if high_scale is not None and k >= 2 * N_RHO // 3 else 1.0)
        stable = k >= n_unstable
        out.append(SweepRow(method=method, n_c=SIZES[0], feedback=feedback, rho=float(k), sigma_y=s / math.sqrt(u),
                            sigma_u=float(u), stable=stable, max_real_pole=-1.0,
                            status="stable" if stable else "unstable", riccati_residual=0.0, lyapunov_residual=0.0))
    return out


def _table2(*, moms_dev: float = 0.0, other_margin: float = 0.05) -> tuple[Table2Row, ...]:
    full = 0.1
    return (Table2Row(Method.FULL.label, 70, full, full),
            Table2Row(Method.MOMS.label, 24, full, full + moms_dev),
            Table2Row(Method.BR.label, 24, full, full + other_margin))


def _sweep(*, noncollocated_unstable: int, br_scale: float = 0.98, msm27_scale: float = 1.0) -> tuple[SweepRow, ...]:
    rows = []
    for fb in ("collocated", "noncollocated", "hybrid"):
        rows += _rows(Method.MOMS.label, fb, n_unstable=noncollocated_unstable if fb == "noncollocated" else 0)
        rows += _rows(Method.BR.label, fb, sigma_y_scale=br_scale, high_scale=1 / br_scale)
        rows += _rows(Method.MT_MSV.label, fb, sigma_y_scale=br_scale)
        rows += _rows(cl.MSM_EQ27, fb, sigma_y_scale=msm27_scale)
    return tuple(rows)


def _by_statement(items) -> dict[str, str]:
    return {c.statement: c.verdict for c in items}


def test_two_unstable_designs_of_410_are_not_much_less_robust():
    """The issue: 'much less robust' was reproduced on 2 unstable designs of 410."""
    n_all = len(_rows("x", "noncollocated")) * 4  # 4 curves per feedback set
    assert n_all == 164
    few = _by_statement(cl.claims(_sweep(noncollocated_unstable=2), _table2(), sizes=SIZES))
    many = _by_statement(cl.claims(_sweep(noncollocated_unstable=25), _table2(), sizes=SIZES))
    key = "Noncollocated feedback is much less robust (Figs. 8-9)"
    assert few[key] == cl.NOT_REPRODUCED  # 2/164 = 1.2 points
    assert many[key] == cl.REPRODUCED  # 25/164 = 15 points > 10
    spec = next(s for s in cl.CLAIMS if s.statement == key)
    assert not spec.holds(2 / 410) and spec.threshold == cl.MUCH_LESS_ROBUST


def test_significant_means_a_margin():
    """MOMS 1 % better than MT-MSM (Eq. 27) is not 'significantly' better; 5 % is."""
    key = "Collocated, N_C = 24: MOMS significantly outperforms MT-MSM ordered by Eq. 27"
    slight = _by_statement(cl.claims(_sweep(noncollocated_unstable=0, msm27_scale=1.01), _table2(), sizes=SIZES))
    clear = _by_statement(cl.claims(_sweep(noncollocated_unstable=0, msm27_scale=1.05), _table2(), sizes=SIZES))
    assert slight[key] == cl.NOT_REPRODUCED and clear[key] == cl.REPRODUCED


def test_except_at_high_effort_is_one_claim_of_both_parts():
    """BR 2 % better at low/mid effort and equal at high effort: reproduced; better everywhere: not."""
    key = "Collocated, N_C = 24: Balanced Reduction outperforms MOMS except at high control effort (Figs. 6-7)"
    v = _by_statement(cl.claims(_sweep(noncollocated_unstable=0), _table2(), sizes=SIZES))
    assert v[key] == cl.REPRODUCED
    # MT-MSV is 2 % better at every effort: the gap does not close
    assert v[key.replace("Balanced Reduction", "MT-MSV")] == cl.NOT_REPRODUCED
    assert sum("Balanced Reduction outperforms" in s for s in v) == 1


def test_static_completeness_thresholds():
    v = _by_statement(cl.claims(_sweep(noncollocated_unstable=0), _table2(moms_dev=1e-9), sizes=SIZES))
    w = _by_statement(cl.claims(_sweep(noncollocated_unstable=0), _table2(moms_dev=1e-4, other_margin=-0.01),
                                sizes=SIZES))
    eq = "MOMS static completeness equals the full-order identified model's (Table 2)"
    worse = "The other ROMs have larger static-completeness errors than MOMS (Table 2)"
    assert v[eq] == cl.REPRODUCED and v[worse] == cl.REPRODUCED
    assert w[eq] == cl.NOT_REPRODUCED and w[worse] == cl.NOT_REPRODUCED


@pytest.mark.parametrize("unstable", [0, 2, 25])
def test_one_seed_campaign_verdicts_are_the_runs(unstable):
    sweep, t2 = _sweep(noncollocated_unstable=unstable), _table2()
    run = cl.claims(sweep, t2, sizes=SIZES)
    stats = cl.claim_statistics([cl.ClaimData(sweep=sweep, table2=t2, sizes=SIZES)])
    assert [s.instance.statement for s in stats] == [c.statement for c in run]
    assert [s.verdict for s in stats] == [c.verdict for c in run]
    assert all(s.n == 1 and s.fraction_holding in (0.0, 1.0) for s in stats)


@pytest.mark.parametrize("spec", cl.CLAIMS, ids=lambda s: s.statement[:40])
@pytest.mark.parametrize("offset", [-1e-12, -1e-17, 0.0, 1e-17, 1e-12])
def test_a_tie_at_the_threshold_reproduces_no_claim_on_any_machine(spec, offset):
    """Round-off puts an exact-arithmetic tie on either side of the threshold by the CPU's summation order.

    Both sides of it are the same verdict: not reproduced (run and campaign); a value past the
    tie band on the claim's side holds. Without the band this fails for half the offsets.
    """
    towards = -1.0 if spec.side == cl.BELOW else 1.0
    value = spec.threshold + offset
    assert not spec.holds(value)
    assert spec.holds(spec.threshold + towards * 10 * cl.TIE_TOL)
    lo, hi = value - 1e-13, value + 1e-13  # seeds that all tie
    assert cl.interval_verdict(lo, hi, side=spec.side, threshold=spec.threshold) == cl.NOT_REPRODUCED
    past = spec.threshold + towards * 10 * cl.TIE_TOL
    assert cl.interval_verdict(past - 1e-13, past + 1e-13, side=spec.side, threshold=spec.threshold) == cl.REPRODUCED


def test_equal_gaps_are_a_tie_whatever_their_round_off():
    """The constant 2 % gap of MT-MSV: low/mid minus high effort is round-off (3e-18 on one CPU, <= 0 on
    another), so "the gap closes at high effort" is not reproduced, with the gap scaled by 1 +- 1e-15 too."""
    key = "Collocated, N_C = 24: MT-MSV outperforms MOMS except at high control effort (Figs. 6-7)"
    for scale in (0.98, 0.98 * (1 + 1e-15), 0.98 * (1 - 1e-15), 0.97, 0.99):
        v = _by_statement(cl.claims(_sweep(noncollocated_unstable=0, br_scale=scale), _table2(), sizes=SIZES))
        c = cl.compare_curves(_sweep(noncollocated_unstable=0, br_scale=scale), Method.MOMS.label,
                              Method.MT_MSV.label, n_c=SIZES[0], feedback="collocated")
        assert abs(c.low_mid_effort_log_ratio - c.high_effort_log_ratio) < 1e-15
        assert v[key] == cl.NOT_REPRODUCED, scale

def test_interval_verdicts():
    assert cl.interval_verdict(0.1, 0.2, side=cl.ABOVE, threshold=0.0) == cl.REPRODUCED
    assert cl.interval_verdict(-0.2, -0.1, side=cl.ABOVE, threshold=0.0) == cl.NOT_REPRODUCED
    assert cl.interval_verdict(-0.1, 0.1, side=cl.BELOW, threshold=0.0) == cl.INCONCLUSIVE
    assert cl.interval_verdict(math.nan, math.nan, side=cl.BELOW, threshold=0.0) == cl.INCONCLUSIVE
    # three seeds, all on the claim's side: an interval decides
    sweeps = [_sweep(noncollocated_unstable=n) for n in (24, 25, 27)]
    stats = cl.claim_statistics([cl.ClaimData(sweep=s, table2=_table2(), sizes=SIZES) for s in sweeps])
    robust = next(s for s in stats if "robust" in s.instance.statement)
    assert robust.n == 3 and robust.verdict == cl.REPRODUCED and robust.fraction_holding == 1.0


def test_without_evidence_no_verdict():
    """Curves of one stable design and feedback sets of a few designs give no reading, in a run and a campaign."""
    sweep = tuple(r for r in _sweep(noncollocated_unstable=0) if r.rho < 1)
    run = cl.claims(sweep, _table2(), sizes=SIZES)
    assert [c.statement for c in run] == [cl.CLAIMS[0].statement, cl.CLAIMS[1].statement]
    assert len(cl.claim_statistics([cl.ClaimData(sweep=sweep, table2=_table2(), sizes=SIZES)])) == 2
