"""Compare this run's tables and curves with the paper's values and statements (report.md)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from moms.lqg import SweepRow
from moms.reduction import Table2Row

#: The paper's Table 2 (percent error in static completeness), by (model, N_C).
PAPER_TABLE2 = {("Full order", 70): 0.0499, ("MOMS", 24): 0.0499, ("MOMS", 12): 0.0499,
                ("MT-MSV", 24): 1.8439, ("MT-MSV", 12): 2.7921, ("Balanced Reduction", 24): 2.2376,
                ("Balanced Reduction", 12): 4.2887, ("MT-MSM", 24): 1.6722, ("MT-MSM", 12): 3.0317}
#: Fraction of the common sigma_u range (in log) counted as "high control effort".
HIGH_EFFORT_FRACTION = 1.0 / 3.0
#: Number of log-spaced sigma_u points on which curves are compared.
N_COMPARE = 60


@dataclass(frozen=True)
class Claim:
    """One of the paper's statements, this run's numbers for it, and the verdict."""

    statement: str
    numbers: str
    verdict: str


def curve(rows: Sequence[SweepRow], method: str, n_c: int | None, feedback: str) -> tuple[np.ndarray, np.ndarray]:
    """(sigma_u, sigma_y) of the stable designs of one curve, sorted by sigma_u."""
    rs = [r for r in rows if r.method == method and r.feedback == feedback and r.stable
          and (n_c is None or r.n_c == n_c)]
    su = np.array([r.sigma_u for r in rs])
    sy = np.array([r.sigma_y for r in rs])
    k = np.argsort(su)
    return su[k], sy[k]


def compare_curves(rows: Sequence[SweepRow], a: str, b: str, *, n_c: int, feedback: str) -> dict | None:
    """Mean log10 ratio sigma_y(a) / sigma_y(b) at equal sigma_u, overall and at high effort.

    Negative means ``a`` suppresses the output better (lower curve) for the same control effort.
    Curves are interpolated in log-log on their common sigma_u range; ``None`` if there is none.
    """
    ua, ya = curve(rows, a, n_c, feedback)
    ub, yb = curve(rows, b, n_c, feedback)
    if len(ua) < 2 or len(ub) < 2:
        return None
    lo, hi = max(ua[0], ub[0]), min(ua[-1], ub[-1])
    if not hi > lo:
        return None
    g = np.logspace(np.log10(lo), np.log10(hi), N_COMPARE)
    la = np.interp(np.log10(g), np.log10(ua), np.log10(ya))
    lb = np.interp(np.log10(g), np.log10(ub), np.log10(yb))
    d = la - lb
    high = np.log10(g) >= np.log10(hi) - HIGH_EFFORT_FRACTION * (np.log10(hi) - np.log10(lo))
    return {"mean_log_ratio": float(d.mean()), "high_effort_log_ratio": float(d[high].mean()),
            "low_mid_effort_log_ratio": float(d[~high].mean()), "sigma_u_range": (float(lo), float(hi))}


def _pct(lr: float) -> str:
    return f"{100 * (10**lr - 1):+.1f} %"


def claims(rows: Sequence[SweepRow], table2: Sequence[Table2Row], *, sizes: Sequence[int]) -> tuple[Claim, ...]:
    """The paper's qualitative claims with this run's numbers and verdicts.

    Parameters
    ----------
    rows : LQG sweep rows of every ROM and reference design.
    table2 : Table 2 rows (static completeness).
    sizes : ROM orders N_C compared.
    """
    out = []
    full = next(r for r in table2 if r.model == "Full order")
    moms_rows = [r for r in table2 if r.model == "MOMS"]
    dev = max(abs(r.percent_error_norm - full.percent_error_norm) for r in moms_rows)
    moms_txt = ", ".join(f"{r.percent_error_norm:.4f} %" for r in moms_rows)
    out.append(("MOMS static completeness equals the full-order identified model's (Table 2)",
                f"full {full.percent_error_norm:.4f} %, MOMS {moms_txt} (max difference {dev:.1e} percentage points)",
                "reproduced" if dev < 1e-6 else "not reproduced"))
    others = [r for r in table2 if r.model not in ("Full order", "MOMS")]
    worse = all(r.percent_error_norm >= full.percent_error_norm - 1e-9 for r in others)
    out.append(("The other ROMs have larger static-completeness errors than MOMS (Table 2)",
                ", ".join(f"{r.model} {r.n_c}: {r.percent_error_norm:.4f} %" for r in others),
                "reproduced" if worse else "not reproduced"))
    for n_c in sizes:
        for other in ("Balanced Reduction", "MT-MSV"):
            c = compare_curves(rows, "MOMS", other, n_c=n_c, feedback="collocated")
            if c is None:
                continue
            ok = c["low_mid_effort_log_ratio"] > 0 and c["high_effort_log_ratio"] < c["low_mid_effort_log_ratio"]
            out.append((f"Collocated, N_C = {n_c}: {other} outperforms MOMS except at high control effort (Figs. 6-7)",
                        f"sigma_y(MOMS)/sigma_y({other}) at equal sigma_u: low/mid effort {_pct(c['low_mid_effort_log_ratio'])}, "
                        f"high effort {_pct(c['high_effort_log_ratio'])}",
                        "reproduced" if ok else "not reproduced"))
        c = compare_curves(rows, "MOMS", "MT-MSM (Eq. 27)", n_c=n_c, feedback="collocated")
        if c is not None:
            out.append((f"Collocated, N_C = {n_c}: MOMS significantly outperforms MT-MSM ordered by Eq. 27",
                        f"sigma_y(MOMS)/sigma_y(MT-MSM Eq. 27) at equal sigma_u: mean {_pct(c['mean_log_ratio'])}",
                        "reproduced" if c["mean_log_ratio"] < -0.01 else "not reproduced"))
        gains = {}
        for fb in ("collocated", "hybrid"):
            cs = [compare_curves(rows, "MOMS", o, n_c=n_c, feedback=fb) for o in ("Balanced Reduction", "MT-MSV", "MT-MSM")]
            cs = [x["mean_log_ratio"] for x in cs if x is not None]
            if cs:
                gains[fb] = float(np.mean(cs))
        if len(gains) == 2:
            out.append((f"Hybrid, N_C = {n_c}: MOMS shows a more pronounced improvement over the others than collocated (Figs. 10-11)",
                        f"mean sigma_y(MOMS)/sigma_y(others): collocated {_pct(gains['collocated'])}, hybrid {_pct(gains['hybrid'])}",
                        "reproduced" if gains["hybrid"] < gains["collocated"] and gains["hybrid"] < 0 else "not reproduced"))
    swept = [fb for fb in ("collocated", "noncollocated", "hybrid") if any(r.feedback == fb for r in rows)]
    n_uns = {fb: sum(1 for r in rows if r.feedback == fb and not r.stable) for fb in swept}
    n_all = {fb: sum(1 for r in rows if r.feedback == fb) for fb in swept}
    if "collocated" in swept and "noncollocated" in swept:
        out.append(("Noncollocated feedback is much less robust (Figs. 8-9)",
                    ", ".join(f"{fb}: {n_uns[fb]}/{n_all[fb]} designs unstable on the truth" for fb in n_uns),
                    "reproduced" if n_uns["noncollocated"] > n_uns["collocated"] else "not reproduced"))
    return tuple(Claim(*c) for c in out)


def claims_markdown(items: Sequence[Claim]) -> str:
    """Markdown table of the claims."""
    lines = ["| paper's statement | this run | verdict |", "|---|---|---|"]
    lines += [f"| {c.statement} | {c.numbers} | **{c.verdict}** |" for c in items]
    return "\n".join(lines) + "\n"


def table2_comparison_markdown(table2: Sequence[Table2Row]) -> str:
    """Markdown table of Table 2 beside the paper's values."""
    lines = ["| model | N_C | this run: difference of norms, % | this run: norm of difference, % | paper, % |",
             "|---|---|---|---|---|"]
    for r in table2:
        key = (r.model, 70 if r.model == "Full order" else r.n_c)
        paper = PAPER_TABLE2.get(key)
        lines.append(f"| {r.model} | {r.n_c} | {r.percent_norm_difference:.4f} | {r.percent_error_norm:.4f} | "
                     f"{'' if paper is None else f'{paper:.4f}'} |")
    return "\n".join(lines) + "\n"
