"""Aggregation of a campaign: every cell's typed results -> ``cells.csv``, and ``summary.md`` with its figures.

Each complete cell's results are loaded with ``harness.io.artifacts.load_result`` and read by
field (never from the manifest's JSON). ``cells.csv`` has one row per cell (``cell_row``);
``summary.md`` and its figures are written by ``harness.report.campaign``. The claims across
seeds are those of the run's report, evaluated by ``harness.stages.claims.claim_statistics``.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from harness.campaign.spec import Campaign, Cell, fmt_value
from harness.campaign.state import (CAMPAIGN_JSON, CELLS, CELLS_CSV, CLAIMS_MATRIX_CSV, COMPLETE, FIGURES, PENDING,
                                    SUMMARY_MD, read_json)
from harness.config import Config
from harness.io.artifacts import load_result
from harness.io.rundir import read_manifest, write_text
from harness.progress import Reporter
from harness.report.campaign import CampaignSetting, slug, summary_markdown
from harness.report.geometry import claims_matrix, matrix_csv
from harness.stages.claims import curve
from harness.stages.paper import paper_distance
from harness.stages.closed_loop import DESIGN_FAILED, UNSTABLE, ClosedLoopResult
from harness.stages.control import ControlResult
from harness.stages.identify import IdentifyResult
from moms.methods import Method

#: Effort levels of the LQG comparison: fractions of each cell's common log10 sigma_u range.
EFFORT_FRACTIONS = {"low": 1.0 / 6.0, "mid": 0.5, "high": 5.0 / 6.0}
#: The stages whose results aggregation loads.
LOADED_STAGES = ("identify", "control", "closed_loop")


@dataclass(frozen=True)
class IdentificationFigures:
    """A cell's identification figures, read from its ``IdentifyResult``.

    Attributes
    ----------
    n_modes_identified : modes CBSI kept. n_rejected_poles : ERA poles rejected (not modes).
    missed_truth_modes : 1-based elastic truth modes without a match.
    max_abs_freq_err_percent : largest |relative frequency error|, %.
    kbar_rel_err_percent : relative Kbar error, %.
    static_completeness_percent_error_norm, static_completeness_percent_norm_difference : of the
        full identified model (Eq. 29), %.
    """

    n_modes_identified: int
    n_rejected_poles: int
    missed_truth_modes: tuple[int, ...]
    max_abs_freq_err_percent: float
    kbar_rel_err_percent: float
    static_completeness_percent_error_norm: float
    static_completeness_percent_norm_difference: float

    @classmethod
    def of(cls, ident: IdentifyResult) -> IdentificationFigures:
        """The figures of one identify result.

        Parameters
        ----------
        ident : the cell's identify stage result.
        """
        m, sc = ident.score.match, ident.score.static_completeness
        n_rigid = 0 if ident.rigid is None else ident.rigid.modes.n_modes  # rigid-body truth modes come first
        return cls(n_modes_identified=int(ident.modes.n_modes), n_rejected_poles=len(ident.realization.rejected),
                   missed_truth_modes=tuple(int(i) + 1 for i in m.missed if i >= n_rigid),
                   max_abs_freq_err_percent=float(100 * np.abs(m.freq_err).max()),
                   kbar_rel_err_percent=float(100 * ident.score.kbar_rel_err),
                   static_completeness_percent_error_norm=float(sc.percent_error_norm),
                   static_completeness_percent_norm_difference=float(sc.percent_norm_difference))


@dataclass(frozen=True, eq=False)
class CellData:
    """What aggregation reads of one cell: its status and the typed results of its stages (``None`` if not run)."""

    cell: Cell
    status: str
    identification: IdentificationFigures | None = None
    control: ControlResult | None = None
    closed_loop: ClosedLoopResult | None = None

    @property
    def sweep(self) -> tuple:
        """The LQG sweep rows (empty without control)."""
        return () if self.control is None else self.control.sweep

    @property
    def table2(self) -> tuple:
        """The Table 2 rows (empty without control)."""
        return () if self.control is None else self.control.table2


def load_cell(root: Path, cell: Cell) -> CellData:
    """A cell's status and, if complete, its typed results.

    Parameters
    ----------
    root : the campaign directory. cell : the cell.
    """
    d = root / CELLS / cell.cell_id
    status = (read_manifest(d) or {}).get("status", PENDING)
    if status != COMPLETE:
        return CellData(cell=cell, status=status)
    res = {s: load_result(d, s) for s in LOADED_STAGES if s in cell.config.stages}
    ident = res.get("identify")
    return CellData(cell=cell, status=status, identification=None if ident is None else IdentificationFigures.of(ident),
                    control=res.get("control"), closed_loop=res.get("closed_loop"))


def lqg_at_effort(rows: Sequence, *, methods: Sequence[str], n_c: int, feedback: str) -> dict | None:
    """sigma_y of each method at three control efforts common to all of them.

    Each method's stable designs form a curve sigma_y(sigma_u) (``harness.stages.claims.curve``).
    The common range is [max of the curves' smallest sigma_u, min of their largest]; the efforts
    ``EFFORT_FRACTIONS`` (low 1/6, mid 1/2, high 5/6) are points at those fractions of that range
    in log10 sigma_u, and each curve is interpolated there linearly in log-log.

    Parameters
    ----------
    rows : the LQG sweep rows of one cell. methods : method labels (as in the rows).
    n_c : ROM order. feedback : feedback set name.

    Returns
    -------
    ``{"sigma_u": {level: N^2}, "sigma_y": {method: {level: (m/s)^2}}}``, or ``None`` without a common range.
    """
    curves = {m: curve(rows, m, n_c, feedback) for m in methods}
    if any(len(u) < 2 for u, _ in curves.values()):
        return None
    lo = max(np.log10(u[0]) for u, _ in curves.values())
    hi = min(np.log10(u[-1]) for u, _ in curves.values())
    if not hi > lo:
        return None
    at = {lvl: lo + f * (hi - lo) for lvl, f in EFFORT_FRACTIONS.items()}
    sy = {m: {lvl: float(10 ** np.interp(x, np.log10(u), np.log10(y))) for lvl, x in at.items()}
          for m, (u, y) in curves.items()}
    return {"sigma_u": {lvl: float(10**x) for lvl, x in at.items()}, "sigma_y": sy}


def cell_row(data: CellData, state: Mapping, camp: Campaign) -> dict[str, object]:
    """One ``cells.csv`` row: grid values, seed, status, wall time and the key figures of a cell.

    Columns: ``cell_id, group, <grid keys>, seed_index, seed, stages, status, wall_s, error``;
    identification ``modes_kept`` (identified modes), ``poles_rejected`` (ERA poles rejected),
    ``modes_missed`` (truth modes without a match), ``missed_truth_modes``,
    ``max_abs_freq_err_percent``, ``Kbar_rel_err_percent``, ``static_completeness_percent`` (error
    norm) and ``static_completeness_percent_norm_difference``; Table 2 as
    ``t2_<model>_<n_c>_pct`` (error norm, %); the distance to the paper's Tables 1-2 (``harness.stages.paper``)
    as ``paper_distance`` and its parts ``paper_distance_table1_measures`` / ``_table1_orderings`` / ``_table2``;
    LQG as ``lqg_<feedback>_nc<n_c>_sigma_u_<level>`` (N^2)
    and ``lqg_<feedback>_nc<n_c>_<method>_sigma_y_<level>`` ((m/s)^2), see ``lqg_at_effort``;
    closed loop as ``cl_<case>_z_sigma_y`` / ``_z_sigma_u``: (simulated - analytic sampled) / standard error,
    ``cl_<case>_verdict`` and the cell's closed-loop ``verdict`` ("passed" / "failed", ``harness.stages.verdicts``)
    with its ``failed_checks`` (``<case>:<row>:<check>`` joined by "+").

    Parameters
    ----------
    data : the cell's data. state : its entry of ``campaign.json`` (wall time, error). camp : the campaign.
    """
    c = data.cell
    values = dict(c.values)
    row: dict[str, object] = {"cell_id": c.cell_id, "group": c.group}
    for k in camp.grid_keys:
        row[k] = values[k] if k in values else _config_value(c.config, k)
    row.update(seed_index=c.seed_index, seed=c.seed, stages="+".join(c.config.stages), status=data.status,
               wall_s=state.get("wall_s"), error=state.get("error") if data.status != COMPLETE else None)
    if data.status != COMPLETE:
        return row
    if (ident := data.identification) is not None:
        row.update(modes_kept=ident.n_modes_identified, poles_rejected=ident.n_rejected_poles,
                   modes_missed=len(ident.missed_truth_modes),
                   missed_truth_modes=";".join(str(i) for i in ident.missed_truth_modes),
                   max_abs_freq_err_percent=ident.max_abs_freq_err_percent,
                   Kbar_rel_err_percent=ident.kbar_rel_err_percent,
                   static_completeness_percent=ident.static_completeness_percent_error_norm,
                   static_completeness_percent_norm_difference=ident.static_completeness_percent_norm_difference)
    for r in data.table2:
        row[f"t2_{slug(r.model)}{_t2_size(r)}_pct"] = r.percent_error_norm
    if data.control is not None and data.control.table1:
        pd = paper_distance(data.control.table1, data.control.table2)
        row.update(paper_distance=pd.total, paper_distance_table1_measures=pd.table1_measures_dex,
                   paper_distance_table1_orderings=pd.table1_order_mismatch, paper_distance_table2=pd.table2_dex)
    if data.sweep:
        row.update(_lqg_columns(data))
    if data.closed_loop is not None:
        row.update(_closed_loop_columns(data.closed_loop))
    return row


def _lqg_columns(data: CellData) -> dict[str, float]:
    ctl = data.cell.config.control
    labels = [Method.from_config(m).label for m in ctl.methods]
    out = {}
    for fb in ctl.feedback_sets:
        for n_c in ctl.rom_sizes:
            e = lqg_at_effort(data.sweep, methods=labels, n_c=n_c, feedback=fb)
            if e is None:
                continue
            for lvl in EFFORT_FRACTIONS:
                out[f"lqg_{fb}_nc{n_c}_sigma_u_{lvl}"] = e["sigma_u"][lvl]
            for m in labels:
                for lvl in EFFORT_FRACTIONS:
                    out[f"lqg_{fb}_nc{n_c}_{slug(m)}_sigma_y_{lvl}"] = e["sigma_y"][m][lvl]
    return out


def _closed_loop_columns(cl: ClosedLoopResult) -> dict[str, object]:
    out: dict[str, object] = {}
    for case in cl.cases:
        if case.status in (DESIGN_FAILED, UNSTABLE):  # no covariance rows
            continue
        name = f"cl_{slug(case.method_label)}_{case.n_c}_{case.feedback}"
        for key, r in (("sigma_y", case.rows[0]), ("sigma_u", case.rows[1])):
            out[f"{name}_z_{key}"] = float((r.simulated - r.analytic_sampled) / r.std_error)
        out[f"{name}_verdict"] = case.verdict
    out.update(verdict=cl.verdict, failed_checks="+".join(f"{c.name}:{x}" for c in cl.cases for x in c.failed_checks()))
    return out


def _t2_size(r) -> str:
    """Column suffix of a Table 2 row: its N_C, none for the full-order model (its order varies by cell)."""
    return "" if r.model == Method.FULL.label else f"_{r.n_c}"


def _config_value(cfg: Config, key: str) -> object:
    v: object = cfg
    for p in key.split("."):
        v = getattr(v, p)
    return list(v) if isinstance(v, tuple) else v


def _csv_text(rows: list[dict]) -> str:
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: _csv_cell(r.get(k)) for k in cols})
    return buf.getvalue()


def _csv_cell(v: object) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    if isinstance(v, list | tuple):
        return "+".join(fmt_value(x) for x in v)
    return str(v)


def settings(camp: Campaign, datas: Sequence[CellData], rows: Sequence[Mapping]) -> list[CampaignSetting]:
    """The complete cells grouped by their grid values (one setting: every seed of one grid point).

    Parameters
    ----------
    camp : the campaign. datas : every cell's data. rows : their ``cells.csv`` rows, in the same order.
    """
    keys = [tuple((k, fmt_value(r.get(k))) for k in camp.grid_keys) for r in rows]
    out: dict[tuple, CampaignSetting] = {}
    for d, key in zip(datas, keys, strict=True):  # in the order of each setting's first complete cell
        if d.status == COMPLETE:
            out.setdefault(key, CampaignSetting(name=", ".join(f"{k} = {v}" for k, v in key) or "all cells",
                                                cells=[], rows=[],
                                                label=", ".join(v for _, v in key) or "all cells")).cells.append(d)
    for r, key in zip(rows, keys, strict=True):
        if key in out:
            out[key].rows.append(r)
    return list(out.values())


def aggregate(root: Path, camp: Campaign, *, progress: Reporter | None = None) -> Path:
    """Write ``cells.csv``, ``summary.md`` and its figures from every cell's run directory.

    Parameters
    ----------
    root : the campaign directory. camp : the campaign.
    progress : gets one line.

    Returns
    -------
    The path of ``summary.md``.
    """
    datas = [load_cell(root, c) for c in camp.cells]
    state = read_json(root / CAMPAIGN_JSON).get("cells", {})
    rows = [cell_row(d, state.get(d.cell.cell_id, {}), camp) for d in datas]
    write_text(root / CELLS_CSV, _csv_text(rows))
    groups = settings(camp, datas, rows)
    matrix = claims_matrix(groups)
    write_text(root / CLAIMS_MATRIX_CSV, matrix_csv(matrix))
    path = root / SUMMARY_MD
    write_text(path, summary_markdown(root / FIGURES, source=camp.source, datas=datas, rows=rows, settings=groups,
                                      efforts=EFFORT_FRACTIONS, matrix=matrix,
                                      geometries={g.name: g.description for g in camp.geometries}))
    if progress is not None:
        progress.line(f"wrote {root / CELLS_CSV} ({len(rows)} cells) and {path}")
    return path
