"""The paper's claims and Table 2 as Markdown (report.md); the claims are evaluated in ``harness.stages.claims``."""

from __future__ import annotations

from collections.abc import Sequence

from harness.stages.claims import Claim
from harness.stages.paper import PAPER_TABLE1, PAPER_TABLE2, TABLE1_COLUMNS, PaperDistance, table2_key
from moms.reduction import Table1Row, Table2Row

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
        paper = PAPER_TABLE2.get(table2_key(r))
        lines.append(f"| {r.model} | {r.n_c} | {r.percent_norm_difference:.4f} | {r.percent_error_norm:.4f} | "
                     f"{'' if paper is None else f'{paper:.4f}'} |")
    return "\n".join(lines) + "\n"


def _t1_cell(row: Table1Row | None, mode: str, measure: str) -> str:
    if row is None or getattr(row, measure) is None:
        return "N/A"
    return f"{getattr(row, mode)}: {getattr(row, measure):.4f}"


def table1_comparison_markdown(table1: Sequence[Table1Row]) -> str:
    """Markdown table of Table 1 (mode: normalized measure) beside the paper's, row by row up to its 15 rows.

    Parameters
    ----------
    table1 : this run's Table 1 rows.
    """
    head = " | ".join(f"{name} this run | {name} paper" for name, _, _ in TABLE1_COLUMNS)
    lines = [f"| ROM DOF | {head} |", "|---|" + "---|" * (2 * len(TABLE1_COLUMNS))]
    for k, paper in enumerate(PAPER_TABLE1):
        ours = table1[k] if k < len(table1) else None
        cells = " | ".join(f"{_t1_cell(ours, mode, meas)} | {_t1_cell(paper, mode, meas)}"
                           for _, mode, meas in TABLE1_COLUMNS)
        lines.append(f"| {paper.rom_dof} | {cells} |")
    return "\n".join(lines) + "\n"


def paper_distance_markdown(d: PaperDistance) -> str:
    """One paragraph: the distance of this run's Tables 1-2 to the paper's and its three parts.

    Parameters
    ----------
    d : ``harness.stages.paper.paper_distance`` of this run's tables.
    """
    return (f"**Distance to the paper's Tables 1-2: {d.total:.3f}** = Table 1 measures {d.table1_measures_dex:.3f} "
            f"(rms abs log10 difference over {d.n_table1} cells, decades) + Table 1 orderings "
            f"{d.table1_order_mismatch:.3f} (fraction of those cells ranking another mode than the paper's) + "
            f"Table 2 {d.table2_dex:.3f} (rms abs log10 ratio of the difference of norms over {d.n_table2} rows, "
            "decades); 0 would be the paper's tables (harness.stages.paper).\n")
