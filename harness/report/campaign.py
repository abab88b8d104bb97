"""A campaign's ``summary.md`` and its figures, from the cells' typed results (``harness.campaign.aggregate``).

The report takes what aggregation read (each cell's ``CellData``: its configuration, status and
typed results; its ``cells.csv`` row) and computes nothing but means and intervals over seeds
(``harness.stages.claims.t_interval``) and the claims across seeds
(``harness.stages.claims.claim_statistics``, the declarations a run's report evaluates).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from harness.report import geometry
from harness.stages.claims import CONFIDENCE, MIN_SEEDS, ClaimData, ClaimStat, claim_statistics, curve, t_interval
from moms.methods import Method

#: Fraction of seeds that must cover a sigma_u point for the trade-off band to be drawn there.
BAND_MIN_COVERAGE = 0.5
#: Points of the sigma_u grid of the trade-off bands.
BAND_POINTS = 80
#: The claims x setting figure under ``figures/``.
MATRIX_FIGURE = "claims_matrix.png"
#: Cell status of a finished cell (the manifest's ``status``).
COMPLETE = "complete"
#: The identification figures of the summary: (label, its ``IdentificationFigures`` field).
IDENTIFICATION_COLUMNS: tuple[tuple[str, Callable[[object], float]], ...] = (
    ("max abs freq err, %", lambda f: f.max_abs_freq_err_percent),
    ("Kbar error, %", lambda f: f.kbar_rel_err_percent),
    ("static completeness, %", lambda f: f.static_completeness_percent_error_norm))


@dataclass(frozen=True, eq=False)
class CampaignSetting:
    """One grid point of a campaign: its name, its complete cells (one per seed) and all its ``cells.csv`` rows."""

    name: str
    cells: list
    rows: list
    label: str = ""

    def __post_init__(self) -> None:
        if not self.label:
            object.__setattr__(self, "label", self.name)


def slug(text: str) -> str:
    """``text`` with every non-alphanumeric character replaced by ``_`` (file and column names).

    Parameters
    ----------
    text : e.g. a method label, ``"Balanced Reduction"`` -> ``"Balanced_Reduction"``.
    """
    return "".join(ch if ch.isalnum() else "_" for ch in text).strip("_")


def _fmt_num(x: float, digits: int = 4) -> str:
    return "n/a" if not np.isfinite(x) else f"{x:.{digits}g}"


def _t2_key(r) -> tuple[str, int | None]:
    return (r.model, None if r.model == Method.FULL.label else r.n_c)


def _half_width(m: tuple[float, float, float]) -> float:
    return (m[2] - m[1]) / 2


def _mean_ci(m: tuple[float, float, float]) -> str:
    """``mean ± half-width``; ``n/a`` alone where no seed has a value (e.g. K̄ of a free-free truss whose
    inputs only move it rigidly, zero by construction)."""
    return "n/a" if not np.isfinite(m[0]) else f"{_fmt_num(m[0])} ± {_fmt_num(_half_width(m), 2)}"


def claims_table(stats: Sequence[ClaimStat]) -> str:
    """Markdown table of claim statistics: statistic, N, mean, 95 % CI, fraction of seeds holding, verdict.

    Parameters
    ----------
    stats : the claims of one setting.
    """
    lines = ["| paper's statement | statistic | N | mean | 95 % CI | holds in | verdict |",
             "|---|---|---|---|---|---|---|"]
    for s in stats:
        m, lo, hi = s.interval
        if s.instance.spec.log_ratio:
            m, lo, hi = (10**x if np.isfinite(x) else math.nan for x in (m, lo, hi))
        lines.append(f"| {s.instance.statement} | {s.instance.statistic} | {s.n} | {_fmt_num(m)} | "
                     f"[{_fmt_num(lo)}, {_fmt_num(hi)}] | {100 * s.fraction_holding:.0f} % | **{s.verdict}** |")
    return "\n".join(lines) + "\n"


def verdict_counts(rows: Sequence[Mapping]) -> str:
    """The closed-loop validation verdicts of the cells, counted (a sentence for summary.md).

    Parameters
    ----------
    rows : the ``cells.csv`` rows.
    """
    v = [str(r["verdict"]) for r in rows if r.get("verdict") not in (None, "")]
    if not v:
        return "Closed-loop validation: no cell has a verdict (no closed loop ran).\n"
    failed = [str(r["cell_id"]) for r in rows if r.get("verdict") == "failed"]
    return (f"Closed-loop validation: {v.count('passed')} cells passed every check, {len(failed)} failed"
            + (f" ({', '.join(failed)}; see `failed_checks` in cells.csv)" if failed else "")
            + f", {len(rows) - len(v)} without a verdict.\n")


def summary_markdown(fig_dir: Path, *, source: str, datas: Sequence, rows: Sequence[Mapping],
                     settings: Sequence[CampaignSetting], efforts: Mapping[str, float],
                     matrix: geometry.ClaimsMatrix | None = None, geometries: Mapping[str, str] | None = None) -> str:
    """``summary.md``: cell counts, the claims x setting matrix and the distance to the paper (more than one setting),
    Table 2 and identification errors per noise level, per setting LQG and ratio bands and the claims.

    Parameters
    ----------
    fig_dir : where the figures go (``figures/`` beside ``summary.md``).
    source : where the campaign came from. datas : every cell's ``CellData``. rows : their ``cells.csv`` rows.
    settings : the complete cells by grid point.
    efforts : the LQG effort levels of ``cells.csv`` (fractions of the common log10 sigma_u range).
    matrix : ``geometry.claims_matrix(settings)`` (computed here if ``None``).
    geometries : ``[[campaign.geometry]]`` name -> description.
    """
    counts: dict[str, int] = {}
    for r in rows:
        counts[str(r["status"])] = counts.get(str(r["status"]), 0) + 1
    done = [d for d in datas if d.status == COMPLETE]
    walls = [float(r["wall_s"]) for r in rows if r.get("wall_s") not in (None, "") and r["status"] == COMPLETE]
    out = ["# Campaign summary\n",
           f"Campaign: {source}; {len(rows)} cells: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))
           + (f"; median cell wall time {np.median(walls):.0f} s" if walls else "") + ".\n",
           verdict_counts(rows),
           f"Intervals are {100 * CONFIDENCE:g} % Student-t intervals of the mean over seeds (ratios: of the mean "
           "log10 ratio, shown as ratios). Verdict: the CI entirely on the claim's side -> **reproduced**; entirely on "
           "the other side -> **not reproduced**; otherwise **inconclusive** at this N; with fewer than "
           f"{MIN_SEEDS} seeds there is no interval and one seed's verdict is its run's. "
           f"LQG efforts: points at {', '.join(f'{k} {v:.3g}' for k, v in efforts.items())} of each "
           "cell's common log10 sigma_u range (`cells.csv`); the claims, their statistics and thresholds are "
           "`harness.stages.claims.CLAIMS`, which each run's report.md evaluates too.\n"]
    failed = [r for r in rows if r["status"] not in (COMPLETE,)]
    if failed:
        out.append("## Cells not complete\n")
        out.append("| cell | status | error |\n|---|---|---|")
        out += [f"| {r['cell_id']} | {r['status']} | {r.get('error') or ''} |" for r in failed]
        out.append("")
    if not done:
        out.append("No complete cell yet.\n")
        return "\n".join(out)
    fig_dir.mkdir(parents=True, exist_ok=True)
    out += geometry.geometry_descriptions(geometries or {})
    if len(settings) > 1:
        out += _across_settings(fig_dir, settings, geometry.claims_matrix(settings) if matrix is None else matrix)
    by_noise: dict[float, list] = {}
    for d in done:
        by_noise.setdefault(float(d.cell.config.impulse.noise_rms_fraction), []).append(d)
    if len(settings) > 1:
        out.append("The next two sections pool every setting at each noise level (per setting: the distance section "
                   "above and each setting's section below).\n")
    out += _table2_section(fig_dir, done, by_noise)
    out += _identification_section(fig_dir, by_noise)
    for s in settings:
        out += _setting_section(fig_dir, s)
    return "\n".join(out) + "\n"


def _across_settings(fig_dir: Path, settings: Sequence[CampaignSetting], matrix: geometry.ClaimsMatrix) -> list[str]:
    out: list[str] = []
    if matrix.claims:
        geometry.plot_matrix(fig_dir / MATRIX_FIGURE, matrix)
        out += geometry.matrix_markdown(matrix, figure=f"figures/{MATRIX_FIGURE}")
    return out + geometry.distance_markdown(settings, geometry.setting_distances(settings))


def _table2_section(fig_dir: Path, done: Sequence, by_noise: Mapping[float, list]) -> list[str]:
    noises = sorted(by_noise)
    out = ["## Table 2 (static completeness error, %, error norm): mean ± 95 % CI half-width (N) per noise level\n"]
    models: list[tuple[str, int | None]] = []
    for d in done:
        models += [_t2_key(r) for r in d.table2 if _t2_key(r) not in models]
    if not models:
        return out
    out.append("| model | N_C | " + " | ".join(f"noise {100 * n:g} %" for n in noises) + " |")
    out.append("|---|---|" + "---|" * len(noises))
    for model, n_c in models:
        cells_txt = []
        for n in noises:
            v = [r.percent_error_norm for d in by_noise[n] for r in d.table2 if _t2_key(r) == (model, n_c)]
            m = t_interval(v)
            cells_txt.append(f"{_mean_ci(m)} ({len(v)})")
        out.append(f"| {model} | {'identified order' if n_c is None else n_c} | " + " | ".join(cells_txt) + " |")
    out.append("")
    _plot_table2(fig_dir / "table2_vs_noise.png", by_noise, models)
    out.append("![Table 2 vs noise](figures/table2_vs_noise.png)\n")
    return out


def _identification_section(fig_dir: Path, by_noise: Mapping[float, list]) -> list[str]:
    out = ["## Identification errors against noise level\n",
           "| noise | N | modes kept | modes missed | " + " | ".join(k[0] for k in IDENTIFICATION_COLUMNS) + " |",
           "|---|---|---|---|" + "---|" * len(IDENTIFICATION_COLUMNS)]
    for n in sorted(by_noise):
        ids = [d.identification for d in by_noise[n] if d.identification is not None]
        txt = []
        for _, field in IDENTIFICATION_COLUMNS:
            m = t_interval([field(i) for i in ids])
            txt.append(_mean_ci(m))
        kept = np.mean([i.n_modes_identified for i in ids]) if ids else math.nan
        missed = np.mean([len(i.missed_truth_modes) for i in ids]) if ids else math.nan
        out.append(f"| {100 * n:g} % | {len(ids)} | {kept:.2f} | {missed:.2f} | " + " | ".join(txt) + " |")
    out.append("")
    _plot_identification(fig_dir / "identification_vs_noise.png", by_noise)
    out.append("![identification errors vs noise](figures/identification_vs_noise.png)\n")
    return out


def _setting_section(fig_dir: Path, s: CampaignSetting) -> list[str]:
    out = [f"## {s.name} ({len(s.cells)} seeds)\n"]
    with_ctl = [d for d in s.cells if d.sweep]
    if with_ctl:
        ctl = with_ctl[0].cell.config.control
        for fb in ctl.feedback_sets:
            for n_c in ctl.rom_sizes:
                fname = f"lqg_bands_{slug(s.name)}_{fb}_nc{n_c}.png"
                if _plot_bands(fig_dir / fname, with_ctl, n_c=n_c, feedback=fb, title=f"{s.name}: {fb}, N_C = {n_c}"):
                    out.append(f"![LQG bands {fb} N_C {n_c}](figures/{fname})\n")
        if (ratio := geometry.truth_ratio_figure(fig_dir, s, with_ctl)) is not None:
            out.append(f"![sigma_y ratio to the full truth](figures/{ratio})\n")
        out.append("### The paper's claims across seeds\n")
        runs = [ClaimData(sweep=d.control.sweep, table2=d.control.table2, sizes=d.control.rom_sizes) for d in with_ctl]
        out.append(claims_table(claim_statistics(runs)))
    z = [(r, c) for r in s.rows for c in r if c.startswith("cl_") and r.get(c) is not None]
    if z:
        out.append("### Closed loop: z = (simulated - analytic sampled) / standard error\n")
        out.append("| cell | case | z |\n|---|---|---|")
        out += [f"| {r['cell_id']} | {c.removeprefix('cl_')} | {float(r[c]):+.2f} |" for r, c in z]
        out.append("")
    return out


def _plt():
    import matplotlib  # lazy: start-up time (only the summary draws)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: as above

    return plt


def _plot_table2(path: Path, by_noise: Mapping[float, list], models: Sequence[tuple[str, int | None]]) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    noises = sorted(by_noise)
    for model, n_c in models:
        ms, hws = [], []
        for n in noises:
            m, lo, hi = t_interval([r.percent_error_norm for d in by_noise[n] for r in d.table2
                                    if _t2_key(r) == (model, n_c)])
            ms.append(m)
            hws.append((hi - lo) / 2 if np.isfinite(hi) else 0.0)
        ax.errorbar([100 * n for n in noises], ms, yerr=hws, marker="o", capsize=3, label=f"{model} {'' if n_c is None else n_c}")
    ax.set_xlabel("impulse noise, % rms")
    ax.set_ylabel("static completeness error, % (mean ± 95 % CI)")
    ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_identification(path: Path, by_noise: Mapping[float, list]) -> None:
    plt = _plt()
    keys = IDENTIFICATION_COLUMNS
    fig, axs = plt.subplots(1, len(keys), figsize=(4 * len(keys), 3.6))
    noises = sorted(by_noise)
    for ax, (label, field) in zip(axs, keys, strict=True):
        per_noise = [[field(d.identification) for d in by_noise[n] if d.identification is not None] for n in noises]
        for n, v in zip(noises, per_noise, strict=True):
            ax.plot([100 * n] * len(v), v, ".", color="0.6")
        ms = [t_interval(v) for v in per_noise]
        ax.errorbar([100 * n for n in noises], [m[0] for m in ms],
                    yerr=[(m[2] - m[1]) / 2 if np.isfinite(m[2]) else 0.0 for m in ms], marker="o", capsize=3)
        ax.set_xlabel("impulse noise, % rms")
        ax.set_title(label, fontsize=9)
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_bands(path: Path, datas: Sequence, *, n_c: int, feedback: str, title: str) -> bool:
    """Median and 5-95 % band across seeds of each method's sigma_y(sigma_u), on a common log sigma_u grid."""
    ctl = datas[0].cell.config.control
    labels = [Method.from_config(m).label for m in ctl.methods]
    curves = {m: [curve(d.sweep, m, n_c, feedback) for d in datas] for m in labels}
    all_u = [u for cs in curves.values() for u, _ in cs if len(u) >= 2]
    if not all_u:
        return False
    g = np.logspace(np.log10(min(u[0] for u in all_u)), np.log10(max(u[-1] for u in all_u)), BAND_POINTS)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for m, cs in curves.items():
        ys = np.full((len(cs), len(g)), np.nan)
        for i, (u, y) in enumerate(cs):
            if len(u) < 2:
                continue
            inside = (g >= u[0]) & (g <= u[-1])
            ys[i, inside] = 10 ** np.interp(np.log10(g[inside]), np.log10(u), np.log10(y))
        ok = np.isfinite(ys).mean(axis=0) >= BAND_MIN_COVERAGE
        if not ok.any():
            continue
        q = np.nanpercentile(ys[:, ok], [5, 50, 95], axis=0)
        line, = ax.loglog(g[ok], q[1], label=f"{m} (median, {len(cs)} seeds)")
        ax.fill_between(g[ok], q[0], q[2], color=line.get_color(), alpha=0.25)
    ax.set_xlabel("sigma_u, N^2")
    ax.set_ylabel("sigma_y, (m/s)^2 (median, 5-95 %)")
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True

