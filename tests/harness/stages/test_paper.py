"""The distance to the paper's Tables 1-2 (harness.stages.paper) on synthetic tables: the paper's own tables are at
distance 0, and each part moves by exactly what it states (a decade of measures or Table 2 is 1, every mode ranked
differently is 1)."""

from __future__ import annotations

import dataclasses
import math

import pytest

from harness.stages import paper
from moms.reduction import Table2Row


def _paper_table2(factor: float = 1.0) -> list[Table2Row]:
    return [Table2Row(model, n_c, factor * v, 99.0) for (model, n_c), v in paper.PAPER_TABLE2.items()]


def test_the_papers_tables_are_at_distance_zero():
    d = paper.paper_distance(paper.PAPER_TABLE1, _paper_table2())
    assert d.total == 0.0 and d.n_table1 == 3 * 15 - 3 and d.n_table2 == 9


def test_each_part_is_what_it_states():
    ten = [dataclasses.replace(r, msv_measure=r.msv_measure / 10, msm_measure=r.msm_measure / 10,
                               moms_measure=None if r.moms_measure is None else r.moms_measure / 10)
           for r in paper.PAPER_TABLE1]
    d = paper.paper_distance(ten, _paper_table2(100.0))
    assert d.table1_measures_dex == pytest.approx(1.0) and d.table2_dex == pytest.approx(2.0)
    assert d.table1_order_mismatch == 0.0 and d.total == pytest.approx(3.0)
    shifted = [dataclasses.replace(r, msm_mode=r.msm_mode + 100) for r in paper.PAPER_TABLE1]
    assert paper.paper_distance(shifted, _paper_table2()).table1_order_mismatch == pytest.approx(15 / 42)


def test_partial_tables_and_floors():
    d = paper.paper_distance(paper.PAPER_TABLE1[:4], [Table2Row("MT-MSV", 24, 0.0, 0.0), Table2Row("MOMS", 36, 1, 1)])
    assert d.n_table1 == 3 * 4 - 3 and d.n_table2 == 1  # MOMS 36 is not in the paper's table
    assert d.table2_dex == pytest.approx(abs(-3 - math.log10(1.8439)))  # a zero reads as FLOOR_PCT
    empty = paper.paper_distance((), ())
    assert empty.n_table1 == empty.n_table2 == 0 and math.isnan(empty.total)
