"""The claims x setting matrix and the per-setting distance (harness.report.geometry) on synthetic settings.

Each setting's column must be exactly ``claim_statistics`` of its seeds (the one claim table), the lists of
settings per verdict must partition the settings with a reading, and the CSV must carry every (claim, setting).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest

from harness.report import geometry
from harness.report.campaign import CampaignSetting
from harness.stages import claims as cl
from harness.stages import paper
from moms.lqg import SweepRow
from moms.methods import Method
from moms.reduction import Table2Row

SIZES = (24,)
N_RHO = 41


def _rows(method: str, feedback: str, *, scale: float = 1.0, n_unstable: int = 0) -> list[SweepRow]:
    """A curve sigma_y = scale / sqrt(sigma_u) over 4 decades of sigma_u, its first n_unstable designs unstable."""
    su = np.logspace(-2, 2, N_RHO)
    return [SweepRow(method=method, n_c=SIZES[0], feedback=feedback, rho=float(k), sigma_y=scale / math.sqrt(u),
                     sigma_u=float(u), stable=k >= n_unstable, max_real_pole=-1.0,
                     status="stable" if k >= n_unstable else "unstable", riccati_residual=0.0, lyapunov_residual=0.0)
            for k, u in enumerate(su)]


def _sweep(*, noncollocated_unstable: int, msm27_scale: float = 1.0) -> tuple[SweepRow, ...]:
    rows = []
    for fb in ("collocated", "noncollocated", "hybrid"):
        rows += _rows(Method.MOMS.label, fb, n_unstable=noncollocated_unstable if fb == "noncollocated" else 0)
        rows += _rows(Method.BR.label, fb, scale=0.98)
        rows += _rows(cl.MSM_EQ27, fb, scale=msm27_scale)
    return tuple(rows)


def _table2() -> tuple[Table2Row, ...]:
    return (Table2Row(Method.FULL.label, 70, 0.1, 0.1), Table2Row(Method.MOMS.label, 24, 0.1, 0.1),
            Table2Row(Method.BR.label, 24, 0.1, 0.15))


@dataclass
class FakeCell:
    """What the matrix reads of a cell: its control result (sweep, Table 1-2, ROM sizes)."""

    control: SimpleNamespace

    @property
    def sweep(self):
        return self.control.sweep

    @property
    def table2(self):
        return self.control.table2


def _cell(unstable: int, msm27: float = 1.0) -> FakeCell:
    return FakeCell(SimpleNamespace(sweep=_sweep(noncollocated_unstable=unstable, msm27_scale=msm27),
                                    table2=_table2(), rom_sizes=SIZES, table1=paper.PAPER_TABLE1))


def _settings() -> list[CampaignSetting]:
    return [CampaignSetting(name="geometry = a", label="a", cells=[_cell(u) for u in (24, 25, 27)], rows=[]),
            CampaignSetting(name="geometry = b", label="b", cells=[_cell(u, 1.05) for u in (0, 1, 2)], rows=[]),
            CampaignSetting(name="geometry = c", label="c", cells=[_cell(u) for u in (2, 20, 40)], rows=[])]


def test_matrix_is_claim_statistics_per_setting():
    ss = _settings()
    m = geometry.claims_matrix(ss)
    assert m.settings == ("a", "b", "c")
    for s in ss:
        direct = cl.claim_statistics([cl.ClaimData(d.sweep, d.table2, SIZES) for d in s.cells])
        for st in direct:
            got = m.stats[(st.instance.statement, s.label)]
            assert got.values == st.values and got.verdict == st.verdict
    robust = next(c for c in m.claims if "robust" in c)
    v = m.verdicts(robust)
    assert v == {cl.REPRODUCED: ["a"], cl.NOT_REPRODUCED: ["b"], cl.INCONCLUSIVE: ["c"]}
    msm = next(c for c in m.claims if "Eq. 27" in c)
    assert m.verdicts(msm)[cl.REPRODUCED] == ["b"]  # MT-MSM 5 % worse than MOMS in b only
    for c in m.claims:  # each claim's lists partition the settings that have a reading
        assert sorted(sum(m.verdicts(c).values(), [])) == sorted(s for s in m.settings if (c, s) in m.stats)


def test_matrix_csv_and_markdown():
    m = geometry.claims_matrix(_settings())
    rows = list(csv.DictReader(io.StringIO(geometry.matrix_csv(m))))
    assert len(rows) == len(m.stats) and set(rows[0]) == set(geometry.MATRIX_COLUMNS)
    r = next(x for x in rows if "robust" in x["claim"] and x["setting"] == "a")
    assert r["verdict"] == cl.REPRODUCED and int(r["n_seeds"]) == 3
    assert float(r["ci_lower"]) > cl.MUCH_LESS_ROBUST
    md = "\n".join(geometry.matrix_markdown(m, figure=None))
    assert "reproduced: a; not reproduced: b; inconclusive: c" in md


def test_distance_per_setting_orders_closest_first():
    ss = _settings()
    far = [dataclasses.replace(r, msv_measure=r.msv_measure / 10) for r in paper.PAPER_TABLE1]
    for d in ss[0].cells:
        d.control.table1 = far
    dists = geometry.setting_distances(ss)
    assert [x.label for x in dists][-1] == "a"
    assert dists[-1].interval("table1_measures_dex")[0] == pytest.approx((15 / 42) ** 0.5)
    md = "\n".join(geometry.distance_markdown(ss, dists))
    assert "**Closest: b**" in md or "**Closest: c**" in md
