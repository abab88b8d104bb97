"""A campaign across settings (geometries): the claims x setting matrix, the distance to the paper, the ratio bands.

``summary.md`` of a campaign with more than one setting (grid point; with ``[[campaign.geometry]]``
one per geometry) gets, from ``harness.report.campaign``:

* the claims x setting matrix (``claims_matrix``): every claim of ``harness.stages.claims.CLAIMS``
  evaluated by ``claim_statistics`` on the seeds of each setting (the one claim table; no rule is
  restated here), its statistic, CI and verdict per setting, and per claim the settings where it
  is reproduced, not reproduced and inconclusive; as Markdown, ``claims_matrix.csv`` and a figure;
* the distance of each setting's Tables 1-2 to the paper's (``harness.stages.paper.paper_distance``
  per seed; mean and CI over seeds), its Table 2 and MT-MSM fall-off beside the paper's, the closest;
* per setting, sigma_y(ROM) / sigma_y(full truth) at matched sigma_u with bands across seeds
  (``harness.report.charts.plot_truth_ratio``).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from harness.stages.claims import (INCONCLUSIVE, NOT_REPRODUCED, REPRODUCED, ClaimData, ClaimStat, claim_statistics,
                                   t_interval)
from harness.stages.control import FULL_IDENTIFIED, FULL_TRUTH
from harness.stages.paper import PAPER_TABLE1, PAPER_TABLE2, PaperDistance, paper_distance, table2_key
from moms.methods import Method

#: Verdicts in the order the matrix lists them, with their mark in the compact table.
VERDICT_MARKS = {REPRODUCED: "R", NOT_REPRODUCED: "N", INCONCLUSIVE: "?"}
#: Colours of the verdicts in the matrix figure.
VERDICT_COLOURS = {REPRODUCED: "#4daf4a", NOT_REPRODUCED: "#e41a1c", INCONCLUSIVE: "#bbbbbb"}
#: Rows of the paper's Table 1 whose MT-MSM fall-off the summary shows per setting (ROM DOF 1..5).
MSM_FALLOFF_ROWS = 5
#: Columns of ``claims_matrix.csv``.
MATRIX_COLUMNS = ("claim", "statistic", "side", "threshold", "setting", "n_seeds", "mean", "ci_lower", "ci_upper",
                  "fraction_holding", "verdict")


@dataclass(frozen=True, eq=False)
class ClaimsMatrix:
    """Every claim at every setting.

    Attributes
    ----------
    claims : claim statements (with N_C and the compared method filled in), in report order.
    settings : setting labels (columns), in campaign order.
    stats : (statement, setting label) -> its ``ClaimStat`` (missing: no reading at that setting).
    """

    claims: tuple[str, ...]
    settings: tuple[str, ...]
    stats: dict[tuple[str, str], ClaimStat]

    def verdicts(self, claim: str) -> dict[str, list[str]]:
        """The settings of each verdict on ``claim`` (``VERDICT_MARKS`` order)."""
        out: dict[str, list[str]] = {v: [] for v in VERDICT_MARKS}
        for s in self.settings:
            if (st := self.stats.get((claim, s))) is not None:
                out[st.verdict].append(s)
        return out


def claims_matrix(settings: Sequence) -> ClaimsMatrix:
    """The claims x setting matrix, each cell ``claim_statistics`` over the seeds of one setting.

    Parameters
    ----------
    settings : ``harness.report.campaign.CampaignSetting`` (label, complete cells).
    """
    claims: list[str] = []
    labels: list[str] = []
    stats: dict[tuple[str, str], ClaimStat] = {}
    for s in settings:
        runs = [ClaimData(sweep=d.control.sweep, table2=d.control.table2, sizes=d.control.rom_sizes)
                for d in s.cells if d.sweep]
        if not runs:
            continue
        labels.append(s.label)
        for st in claim_statistics(runs):
            stmt = st.instance.statement
            if stmt not in claims:
                claims.append(stmt)
            stats[(stmt, s.label)] = st
    return ClaimsMatrix(claims=tuple(claims), settings=tuple(labels), stats=stats)


def shown_interval(st: ClaimStat) -> tuple[float, float, float]:
    """(mean, lower, upper) as the summary shows them: log10 ratios as ratios (10**x)."""
    m = st.interval
    if st.instance.spec.log_ratio:
        return tuple(10**x if np.isfinite(x) else math.nan for x in m)
    return m


def _g(x: float) -> str:
    return "n/a" if not np.isfinite(x) else f"{x:.3g}"


def matrix_csv(m: ClaimsMatrix) -> str:
    """``claims_matrix.csv``: one row per (claim, setting) with a reading (columns ``MATRIX_COLUMNS``).

    Parameters
    ----------
    m : the matrix. Ratios (log10 statistics) are written as ratios, their threshold too.
    """
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(MATRIX_COLUMNS)
    for c in m.claims:
        for s in m.settings:
            if (st := m.stats.get((c, s))) is None:
                continue
            spec = st.instance.spec
            mean, lo, hi = shown_interval(st)
            w.writerow([c, st.instance.statistic, spec.side, 10**spec.threshold if spec.log_ratio else spec.threshold,
                        s, st.n, repr(mean), repr(lo), repr(hi), repr(st.fraction_holding), st.verdict])
    return buf.getvalue()


def matrix_markdown(m: ClaimsMatrix, *, figure: str | None) -> list[str]:
    """The matrix section: a compact verdict table, per claim its settings by verdict, then every CI.

    Parameters
    ----------
    m : the matrix. figure : the matrix figure's path relative to summary.md (``None``: none drawn).
    """
    out = ["## The paper's claims x setting\n",
           "Each claim of `harness.stages.claims.CLAIMS` evaluated on the seeds of each setting (the same "
           "`claim_statistics` as every setting's own table below). Cell: verdict (R reproduced, N not reproduced, "
           "? inconclusive) and the mean statistic (ratios as ratios); every CI is in the per-claim tables below and in "
           "`claims_matrix.csv`.\n"]
    ids = {c: f"C{i + 1}" for i, c in enumerate(m.claims)}
    out.append("| claim | " + " | ".join(m.settings) + " | reproduced in |")
    out.append("|---|" + "---|" * len(m.settings) + "---|")
    for c in m.claims:
        cells = []
        for s in m.settings:
            st = m.stats.get((c, s))
            cells.append("" if st is None else f"{VERDICT_MARKS[st.verdict]} {_g(shown_interval(st)[0])}")
        n_rep = len(m.verdicts(c)[REPRODUCED])
        n_all = sum(1 for s in m.settings if (c, s) in m.stats)
        out.append(f"| {ids[c]}: {c} | " + " | ".join(cells) + f" | {n_rep} of {n_all} |")
    out.append("")
    if figure:
        out.append(f"![claims x setting]({figure})\n")
    out.append("### Each claim: where it is reproduced, not reproduced, inconclusive\n")
    for c in m.claims:
        v = m.verdicts(c)
        st0 = next(m.stats[(c, s)] for s in m.settings if (c, s) in m.stats)
        spec = st0.instance.spec
        thr = 10**spec.threshold if spec.log_ratio else spec.threshold
        out.append(f"**{ids[c]}. {c}.** Statistic: {st0.instance.statistic}; the claim puts it {spec.side} {thr:g}.  ")
        out.append("; ".join(f"{k}: {', '.join(v[k]) if v[k] else 'none'}" for k in VERDICT_MARKS) + ".\n")
        out.append("| setting | N | mean | 95 % CI | holds in | verdict |\n|---|---|---|---|---|---|")
        for s in m.settings:
            if (st := m.stats.get((c, s))) is None:
                continue
            mean, lo, hi = shown_interval(st)
            out.append(f"| {s} | {st.n} | {_g(mean)} | [{_g(lo)}, {_g(hi)}] | {100 * st.fraction_holding:.0f} % | "
                       f"{st.verdict} |")
        out.append("")
    return out


def plot_matrix(path: Path, m: ClaimsMatrix) -> None:
    """The matrix as a figure: one row per claim, one column per setting, coloured by verdict, the mean written in."""
    import matplotlib  # lazy: start-up time (only the summary draws)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: as above

    fig, ax = plt.subplots(figsize=(max(6.0, 2.6 + 0.85 * len(m.settings)), 1.2 + 0.36 * len(m.claims)))
    for i, c in enumerate(m.claims):
        for j, s in enumerate(m.settings):
            st = m.stats.get((c, s))
            colour = "white" if st is None else VERDICT_COLOURS[st.verdict]
            ax.add_patch(plt.Rectangle((j, i), 1, 1, facecolor=colour, edgecolor="white"))
            if st is not None:
                ax.text(j + 0.5, i + 0.5, _g(shown_interval(st)[0]), ha="center", va="center", fontsize=6)
    ax.set_xlim(0, len(m.settings))
    ax.set_ylim(len(m.claims), 0)
    ax.set_xticks(np.arange(len(m.settings)) + 0.5, m.settings, rotation=60, ha="right", fontsize=7)
    ax.set_yticks(np.arange(len(m.claims)) + 0.5, [f"C{i + 1}" for i in range(len(m.claims))], fontsize=7)
    handles = [plt.Rectangle((0, 0), 1, 1, color=col) for col in VERDICT_COLOURS.values()]
    ax.legend(handles, list(VERDICT_COLOURS), fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title("claims (rows: C1.. in summary.md) x setting: verdict, mean statistic", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --------------------------------------------------------------------------- distance to the paper


@dataclass(frozen=True, eq=False)
class SettingDistance:
    """The distance of one setting's Tables 1-2 to the paper's, per seed."""

    label: str
    per_seed: tuple[PaperDistance, ...]

    def interval(self, part: str = "total") -> tuple[float, float, float]:
        """(mean, lower, upper) over seeds of ``part`` (a ``PaperDistance`` field or ``total``)."""
        return t_interval([getattr(d, part) for d in self.per_seed])


def setting_distances(settings: Sequence) -> list[SettingDistance]:
    """Each setting's per-seed ``paper_distance``, closest first (by the mean total).

    Parameters
    ----------
    settings : ``CampaignSetting`` (label, complete cells).
    """
    out = [SettingDistance(s.label, tuple(paper_distance(d.control.table1, d.control.table2)
                                          for d in s.cells if d.control is not None and d.control.table1))
           for s in settings]
    out = [x for x in out if x.per_seed]
    return sorted(out, key=lambda x: x.interval()[0])


def _mean_t2(cells: Sequence, key: tuple[str, int]) -> float:
    v = [r.percent_norm_difference for d in cells for r in d.table2 if table2_key(r) == key]
    return float(np.mean(v)) if v else math.nan


def _median_msm(cells: Sequence, k: int) -> float:
    v = [d.control.table1[k].msm_measure for d in cells if d.control is not None and len(d.control.table1) > k]
    return float(np.median(v)) if v else math.nan


def distance_markdown(settings: Sequence, dists: Sequence[SettingDistance]) -> list[str]:
    """The distance section: per setting the distance (mean and CI over seeds), its parts, Table 2 and MT-MSM fall-off.

    Parameters
    ----------
    settings : ``CampaignSetting``. dists : ``setting_distances(settings)``.
    """
    if not dists:
        return []
    by_label = {s.label: s for s in settings}
    out = ["## Distance to the paper's Tables 1-2\n",
           "Per seed `harness.stages.paper.paper_distance`: Table 1 measures (rms abs log10 difference of the normalized "
           "measures, decades) + Table 1 orderings (fraction of cells ranking another mode than the paper's) + Table 2 "
           "(rms abs log10 ratio of the difference of norms, decades); mean and 95 % CI over seeds, closest first. "
           f"**Closest: {dists[0].label}** (distance {_g(dists[0].interval()[0])}).\n",
           "| setting | N | distance | 95 % CI | Table 1 measures | Table 1 orderings | Table 2 |",
           "|---|---|---|---|---|---|---|"]
    for x in dists:
        m = x.interval()
        parts = " | ".join(_g(x.interval(p)[0]) for p in ("table1_measures_dex", "table1_order_mismatch", "table2_dex"))
        out.append(f"| {x.label} | {len(x.per_seed)} | {_g(m[0])} | [{_g(m[1])}, {_g(m[2])}] | {parts} |")
    out.append("")
    keys = list(PAPER_TABLE2)
    names = [("full" if k[0] == Method.FULL.label else f"{k[0]} {k[1]}") for k in keys]
    out.append("Table 2 (difference of norms, %, mean over seeds) and the MT-MSM normalized measures of Table 1 rows "
               f"1-{MSM_FALLOFF_ROWS} (median over seeds), beside the paper's:\n")
    out.append("| setting | " + " | ".join(names) + " | MT-MSM fall-off |")
    out.append("|---|" + "---|" * (len(keys) + 1))
    falloff = ", ".join(f"{r.msm_measure:.3g}" for r in PAPER_TABLE1[:MSM_FALLOFF_ROWS])
    out.append("| **paper** | " + " | ".join(f"{PAPER_TABLE2[k]:.3g}" for k in keys) + f" | {falloff} |")
    for x in dists:
        cells = by_label[x.label].cells
        fo = ", ".join(_g(_median_msm(cells, k)) for k in range(MSM_FALLOFF_ROWS))
        out.append(f"| {x.label} | " + " | ".join(_g(_mean_t2(cells, k)) for k in keys) + f" | {fo} |")
    out.append("")
    return out


def truth_ratio_figure(fig_dir: Path, s, datas: Sequence) -> str | None:
    """Draw the setting's sigma_y(ROM) / sigma_y(full truth) bands across seeds; its name under ``figures/``.

    Parameters
    ----------
    fig_dir : the figures folder. s : the ``CampaignSetting``. datas : its cells with an LQG sweep.
    """
    from harness.report import charts, stage_figures  # lazy: matplotlib at import (only the summary draws)

    if not datas:
        return None
    ctl = datas[0].control
    methods = list(dict.fromkeys(r.method for r in ctl.sweep if r.method not in (FULL_IDENTIFIED, FULL_TRUTH)))
    fbs = list(dict.fromkeys(r.feedback for r in ctl.sweep))
    panels = stage_figures.truth_ratio_panels([d.sweep for d in datas], feedback_sets=fbs, sizes=ctl.rom_sizes,
                                              methods=methods)
    name = f"ratio_to_truth_{''.join(ch if ch.isalnum() else '_' for ch in s.label)}.png"
    charts.plot_truth_ratio(panels, fig_dir / name, n_cols=len(ctl.rom_sizes),
                            title=f"{s.label}: sigma_y(ROM) / sigma_y(full truth) at matched sigma_u, median and 5-95 % "
                                  f"across {len(datas)} seeds")
    return name


def geometry_descriptions(geometries: Mapping[str, str]) -> list[str]:
    """A table of the campaign's geometries and their descriptions (nothing without geometries)."""
    if not geometries:
        return []
    out = ["## Geometries\n", "| geometry | description |", "|---|---|"]
    out += [f"| {k} | {v} |" for k, v in geometries.items()]
    return out + [""]
