"""The paper's Tables 1-2 (values from its text) and the distance of a run's Tables 1-2 to them.

The paper's 36-DOF truss (its Fig. 2) is not in its text, so a run on another truss can only be
*near* the paper's tables. ``paper_distance`` states how near, in three parts that add up to one
number (``PaperDistance.total``):

* Table 1 measures: the rms over every Table 1 cell both have (rows 1..15 of MOMS, MT-MSV,
  MT-MSM; MOMS's rows of the retained physical DOF are N/A in both) of
  ``abs(log10 measure(run) - log10 measure(paper))``, in decades. The normalized measures span
  3 decades (MT-MSM 1 .. 0.0042), so a log distance weighs the fall-off, which is what the
  geometry changes (the issue: the default truss's MT-MSM measures fall 1, 0.038, 0.0083, ...).
* Table 1 orderings: the fraction of those cells whose mode number differs from the paper's
  (0: every ordering the paper's, 1: none). Mode numbers count modes by ascending frequency, so
  this compares which modes each criterion ranks k-th.
* Table 2: the rms over its 9 rows of ``abs(log10 err(run) / err(paper))``, in decades, with the
  paper's measure (Eq. 29, the percentage difference of the receptance norms; its absolute value,
  floored at ``FLOOR_PCT``; the measures at ``FLOOR_MEASURE``).

A decade of rms error and an ordering that is everywhere different count alike (1 each).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from moms.methods import Method
from moms.reduction import Table1Row, Table2Row

#: Order of the full model in the paper's Table 2.
PAPER_FULL_ORDER = 70
#: The paper's Table 2 (percent error in static completeness), by (model label, N_C).
PAPER_TABLE2 = {(Method.FULL.label, PAPER_FULL_ORDER): 0.0499, (Method.MOMS.label, 24): 0.0499,
                (Method.MOMS.label, 12): 0.0499, (Method.MT_MSV.label, 24): 1.8439, (Method.MT_MSV.label, 12): 2.7921,
                (Method.BR.label, 24): 2.2376, (Method.BR.label, 12): 4.2887, (Method.MT_MSM.label, 24): 1.6722,
                (Method.MT_MSM.label, 12): 3.0317}
#: The paper's Table 1: (ROM DOF, MOMS residual mode, measure, MT-MSV mode, measure, MT-MSM mode, measure); N/A = None.
PAPER_TABLE1: tuple[Table1Row, ...] = tuple(Table1Row(*r) for r in (
    (1, None, None, 1, 1.0000, 1, 1.0000), (2, None, None, 2, 0.8514, 2, 0.1512),
    (3, None, None, 3, 0.5379, 3, 0.0774), (4, 1, 1.0000, 7, 0.5116, 14, 0.0372),
    (5, 4, 0.7410, 4, 0.4607, 7, 0.0183), (6, 3, 0.4497, 18, 0.4423, 6, 0.0146),
    (7, 2, 0.4384, 12, 0.3501, 5, 0.0071), (8, 6, 0.3269, 11, 0.3437, 12, 0.0068),
    (9, 7, 0.1080, 5, 0.3301, 13, 0.0062), (10, 8, 0.0441, 16, 0.3280, 11, 0.0060),
    (11, 10, 0.0367, 26, 0.3257, 18, 0.0053), (12, 14, 0.0321, 20, 0.3246, 9, 0.0049),
    (13, 12, 0.0305, 8, 0.3086, 16, 0.0046), (14, 9, 0.0253, 13, 0.2959, 20, 0.0043),
    (15, 18, 0.0206, 17, 0.2863, 10, 0.0042)))
#: Smallest Table 2 value taken before log10, %: a zero reads as this, 1.7 decades below the paper's smallest (0.0499 %).
FLOOR_PCT = 1e-3
#: Smallest normalized Table 1 measure taken before log10: 2.6 decades below the paper's smallest (0.0042).
FLOOR_MEASURE = 1e-5
#: The Table 1 columns compared: (name, mode field, measure field) of ``Table1Row``.
TABLE1_COLUMNS = (("MOMS", "moms_residual_mode", "moms_measure"), ("MT-MSV", "msv_mode", "msv_measure"),
                  ("MT-MSM", "msm_mode", "msm_measure"))


@dataclass(frozen=True)
class PaperDistance:
    """How far a run's Tables 1-2 are from the paper's (module docstring).

    Attributes
    ----------
    table1_measures_dex : rms log10 difference of the normalized Table 1 measures, decades.
    table1_order_mismatch : fraction of Table 1 cells with another mode number than the paper's, 0..1.
    table2_dex : rms log10 ratio of Table 2 (difference of norms, %) to the paper's, decades.
    n_table1 : Table 1 cells compared. n_table2 : Table 2 rows compared.
    """

    table1_measures_dex: float
    table1_order_mismatch: float
    table2_dex: float
    n_table1: int
    n_table2: int

    @property
    def total(self) -> float:
        """The distance: Table 1 measures (dex) + Table 1 orderings (fraction) + Table 2 (dex)."""
        return self.table1_measures_dex + self.table1_order_mismatch + self.table2_dex


def _log(x: float, floor: float) -> float:
    return math.log10(max(abs(x), floor))


def _rms(d: Sequence[float]) -> float:
    return float(np.sqrt(np.mean(np.square(d)))) if d else math.nan


def table2_key(r: Table2Row) -> tuple[str, int]:
    """The key of a Table 2 row in ``PAPER_TABLE2`` (the full model by the paper's order, whatever ours is)."""
    return (r.model, PAPER_FULL_ORDER if r.model == Method.FULL.label else r.n_c)


def paper_distance(table1: Sequence[Table1Row], table2: Sequence[Table2Row]) -> PaperDistance:
    """The distance of a run's Tables 1-2 to the paper's.

    Parameters
    ----------
    table1 : the run's Table 1 rows (``moms.reduction.table1_rows``; rows beyond the paper's 15 are ignored).
    table2 : the run's Table 2 rows (``moms.reduction.table2_rows``; rows the paper lacks are ignored).

    Returns
    -------
    ``PaperDistance`` (NaN parts where nothing could be compared).
    """
    d1, mismatch = [], []
    for ours, paper in zip(table1, PAPER_TABLE1, strict=False):
        for _, mode, measure in TABLE1_COLUMNS:
            a, b = getattr(ours, measure), getattr(paper, measure)
            if a is None or b is None:
                continue
            d1.append(_log(a, FLOOR_MEASURE) - _log(b, FLOOR_MEASURE))
            mismatch.append(getattr(ours, mode) != getattr(paper, mode))
    d2 = [_log(r.percent_norm_difference, FLOOR_PCT) - _log(PAPER_TABLE2[table2_key(r)], FLOOR_PCT)
          for r in table2 if table2_key(r) in PAPER_TABLE2]
    return PaperDistance(table1_measures_dex=_rms(d1),
                         table1_order_mismatch=float(np.mean(mismatch)) if mismatch else math.nan,
                         table2_dex=_rms(d2), n_table1=len(d1), n_table2=len(d2))
