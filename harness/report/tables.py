"""Text of the seed's Tables 1-2 (Markdown for the report, CSV for the data): pure functions, no file I/O.

The rows come from ``moms.reduction.table1_rows`` / ``table2_rows``; this module only
formats them and never recomputes a number.
"""

from __future__ import annotations

import csv
import io
from dataclasses import fields
from typing import Sequence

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


def table_to_csv(rows: Sequence[Table1Row] | Sequence[Table2Row]) -> str:
    """CSV text of table rows: header = field names, floats at full precision (``repr``), ``None`` empty.

    Parameters
    ----------
    rows : sequence of Table1Row or Table2Row
        Non-empty, all of one type.

    Returns
    -------
    str
        CSV with ``"\\n"`` line endings; ``float(cell)`` gives back every float exactly.
    """
    if not rows:
        raise ValueError("rows is empty: nothing to format")
    names = [f.name for f in fields(rows[0])]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(names)
    for row in rows:
        w.writerow(["" if (v := getattr(row, n)) is None else (repr(v) if isinstance(v, float) else v)
                    for n in names])
    return buf.getvalue()
