"""Markdown of the seed's Tables 1-2: ``table1.md``, ``table2.md`` and the tables of ``report.md``.

The rows come from ``moms.reduction.table1_rows`` / ``table2_rows``; this module only
formats them and never recomputes a number. Their CSV (the data) is
``harness.io.artifacts``' (``table_to_csv``, ``write_control``).
"""

from __future__ import annotations

from typing import Sequence

from harness.io.rundir import RunDir, write_text
from harness.stages.control import ControlResult
from moms.reduction import Table1Row, Table2Row

#: Decimals printed in the Markdown tables (the seed prints 4).
TABLE_DIGITS = 4
#: Text for "not applicable" cells (Table 1: MOMS rows of the physical DOF).
NOT_APPLICABLE = "N/A"


def _cell_text(value: object, digits: int) -> str:
    if value is None:
        return NOT_APPLICABLE
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def table_to_markdown(rows: Sequence[Table1Row] | Sequence[Table2Row], *, digits: int = TABLE_DIGITS) -> str:
    """Markdown text of table rows (``Table1Row`` or ``Table2Row``); ``None`` prints as N/A.

    Parameters
    ----------
    rows : sequence of Table1Row or Table2Row
        Non-empty, all of one type; the columns and headers are the type's ``COLUMNS``.
    digits : int
        Decimals printed for floats, >= 0 (the seed prints 4).

    Returns
    -------
    str
        A header line, a separator line and one line per row, each ending in a newline.
    """
    if not rows:
        raise ValueError("rows is empty: nothing to format")
    if not isinstance(digits, int) or digits < 0:
        raise ValueError(f"digits = {digits!r}: must be an integer >= 0")
    cols = type(rows[0]).COLUMNS
    lines = ["| " + " | ".join(h for _, h in cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for row in rows:
        lines.append("| " + " | ".join(_cell_text(getattr(row, f), digits) for f, _ in cols) + " |")
    return "\n".join(lines) + "\n"


def write_tables_markdown(run: RunDir, res: ControlResult) -> None:
    """``table1.md`` and ``table2.md`` of a run (beside the CSV that ``harness.io.artifacts.write_control`` writes).

    Parameters
    ----------
    run : harness.io.rundir.RunDir
        The run directory written into.
    res : harness.stages.control.ControlResult
        The control stage's result: its Table 1 and Table 2 rows.
    """
    for name, rows in (("table1", res.table1), ("table2", res.table2)):
        write_text(run.path(f"{name}.md"), table_to_markdown(rows))
