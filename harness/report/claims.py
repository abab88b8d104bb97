"""The paper's claims and Table 2 as Markdown (report.md); the claims are evaluated in ``harness.stages.claims``."""

from __future__ import annotations

from collections.abc import Sequence

from harness.stages.claims import Claim
from moms.methods import Method
from moms.reduction import Table2Row

#: Order of the full model in the paper's Table 2.
PAPER_FULL_ORDER = 70
#: The paper's Table 2 (percent error in static completeness), by (model label, N_C).
PAPER_TABLE2 = {(Method.FULL.label, PAPER_FULL_ORDER): 0.0499, (Method.MOMS.label, 24): 0.0499,
                (Method.MOMS.label, 12): 0.0499, (Method.MT_MSV.label, 24): 1.8439, (Method.MT_MSV.label, 12): 2.7921,
                (Method.BR.label, 24): 2.2376, (Method.BR.label, 12): 4.2887, (Method.MT_MSM.label, 24): 1.6722,
                (Method.MT_MSM.label, 12): 3.0317}


def claims_markdown(items: Sequence[Claim]) -> str:
    """Markdown table of the claims.

    Parameters
    ----------
    items : the run's claims (``harness.stages.claims.claims``).
    """
    lines = ["| paper's statement | this run | verdict |", "|---|---|---|"]
    lines += [f"| {c.statement} | {c.numbers} | **{c.verdict}** |" for c in items]
    return "\n".join(lines) + "\n"


def table2_comparison_markdown(table2: Sequence[Table2Row]) -> str:
    """Markdown table of Table 2 beside the paper's values.

    Parameters
    ----------
    table2 : this run's Table 2 rows.
    """
    lines = ["| model | N_C | this run: difference of norms, % | this run: norm of difference, % | paper, % |",
             "|---|---|---|---|---|"]
    for r in table2:
        key = (r.model, PAPER_FULL_ORDER if r.model == Method.FULL.label else r.n_c)
        paper = PAPER_TABLE2.get(key)
        lines.append(f"| {r.model} | {r.n_c} | {r.percent_norm_difference:.4f} | {r.percent_error_norm:.4f} | "
                     f"{'' if paper is None else f'{paper:.4f}'} |")
    return "\n".join(lines) + "\n"
