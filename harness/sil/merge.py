"""The source run's view of its SIL runs: covariance.csv rows beside the in-process ones, report.md, figure.

After a SIL run completes, ``merge_into_source`` rewrites three files of the run it came from,
each as a whole (temporary file + rename: a reader sees the old file or the new one, never half):

* ``closed_loop/covariance.csv``: the in-process rows, each line kept verbatim (not one digit
  re-formatted), then one block of rows per complete SIL run (its own ``closed_loop/covariance.csv``
  lines, verbatim), all with the columns ``SIL_EXTRA_COLUMNS`` appended: mode (``in_process``,
  ``lockstep``, ``realtime``), delay ticks, client, misses, round-trip p50 / p99 / max (µs) and the
  SIL run's directory. The rows are rebuilt from the SIL runs' own files every time, so merging is
  idempotent; a file with a header of neither known form is left alone (never overwritten).
* ``report.md``: a section between ``REPORT_BEGIN`` and ``REPORT_END`` (replaced, or appended;
  the rest of the file is kept byte for byte) with sigma_y and sigma_u of every row pair.
* ``figures/sil_delay.png``: sigma_y against the delay (0, 1 tick) per case (ROM method and size):
  the sampled-data analysis at both delays (lines) and MuJoCo's combined estimate ± 3 SE where a
  run of that case and delay exists (points; the in-process run's, else the newest SIL run's).

A later ``harness run`` of the closed-loop stage rewrites ``covariance.csv`` and ``report.md``
without the SIL rows; the SIL runs keep theirs, and the next SIL run merges them back.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from harness.config import Config
from harness.io.artifacts import COVARIANCE_CSV
from harness.io.rundir import MANIFEST, write_text
from harness.report import charts
from harness.stages.closed_loop import COVARIANCE_COLUMNS

#: Columns appended to the source's covariance.csv rows (module docstring).
SIL_EXTRA_COLUMNS = ("mode", "delay_ticks", "client", "misses", "round_trip_p50_us", "round_trip_p99_us",
                     "round_trip_max_us", "sil_run")
MERGED_COLUMNS = (*COVARIANCE_COLUMNS, *SIL_EXTRA_COLUMNS)
#: Mode of the source's own (in-process) rows.
IN_PROCESS = "in_process"
REPORT = "report.md"
REPORT_BEGIN = "<!-- harness sil: begin (rewritten by every SIL run) -->"
REPORT_END = "<!-- harness sil: end -->"
DELAY_PNG = "figures/sil_delay.png"
#: The delays of the figure, ticks.
FIGURE_DELAYS = (0, 1)


@dataclass(frozen=True)
class SilRows:
    """One complete SIL run's covariance lines (verbatim) and the columns it adds to them."""

    run: str
    case: str
    delay_ticks: int
    lines: tuple[str, ...]
    extra: tuple[str, ...]


def _cell(x: object) -> str:
    return "" if x is None or (isinstance(x, float) and math.isnan(x)) else str(x)


def sil_runs(source: Path, sil_dir: str, sil_json: str) -> list[SilRows]:
    """The complete SIL runs under ``source / sil_dir``, oldest first (directory names are times).

    Parameters
    ----------
    source : the identified run.
    sil_dir : its SIL runs' folder (``harness.sil.run.SIL_DIR``).
    sil_json : the SIL run's summary file name (``harness.sil.run.SIL_JSON``).
    """
    out = []
    root = source / sil_dir
    for d in sorted(root.iterdir()) if root.is_dir() else ():
        try:
            status = json.loads((d / MANIFEST).read_text())["status"]
            info = json.loads((d / sil_json).read_text())
            text = (d / COVARIANCE_CSV).read_text()
        except (OSError, ValueError, KeyError):
            continue  # a run still going, failed before its files, or not a SIL run: nothing to merge
        lines = text.splitlines()
        if status != "complete" or not lines or lines[0] != ",".join(COVARIANCE_COLUMNS):
            continue
        t = info.get("timing", {})
        extra = (info["mode"], str(info["delay_ticks"]), info.get("client", ""), _cell(t.get("misses")),
                 *(_cell(t.get(k)) for k in ("round_trip_p50_us", "round_trip_p99_us", "round_trip_max_us")),
                 f"{sil_dir}/{d.name}")
        out.append(SilRows(run=f"{sil_dir}/{d.name}", case=info["case"], delay_ticks=int(info["delay_ticks"]),
                           lines=tuple(lines[1:]), extra=extra))
    return out


def in_process_lines(text: str) -> list[str] | None:
    """The source's own covariance lines, verbatim without any appended columns; None: unknown header.

    Parameters
    ----------
    text : the current ``closed_loop/covariance.csv`` ("" if there is none).
    """
    lines = text.splitlines()
    if not lines:
        return []
    if lines[0] == ",".join(COVARIANCE_COLUMNS):
        return lines[1:]
    if lines[0] == ",".join(MERGED_COLUMNS):
        n = len(SIL_EXTRA_COLUMNS)
        return [parts[0] for parts in (ln.rsplit(",", n) for ln in lines[1:]) if parts[1] == IN_PROCESS]
    return None


def merged_covariance_csv(own: Sequence[str], delay_ticks: int, runs: Sequence[SilRows]) -> str:
    """The source's covariance.csv: its own rows, then every SIL run's, with ``SIL_EXTRA_COLUMNS``.

    Parameters
    ----------
    own : the in-process lines (``in_process_lines``).
    delay_ticks : the source configuration's ``closed_loop.delay_ticks`` (its rows' delay).
    runs : the complete SIL runs (``sil_runs``).
    """
    mine = ",".join((IN_PROCESS, str(delay_ticks), *[""] * (len(SIL_EXTRA_COLUMNS) - 2)))
    lines = [",".join(MERGED_COLUMNS), *(f"{ln},{mine}" for ln in own)]
    for r in runs:
        lines += [f"{ln},{','.join(r.extra)}" for ln in r.lines]
    return "\n".join(lines) + "\n"


def rows_of(csv_text: str) -> list[dict[str, str]]:
    """The merged CSV's rows as column -> cell text.

    Parameters
    ----------
    csv_text : ``merged_covariance_csv``'s output.
    """
    lines = csv_text.splitlines()
    n = len(SIL_EXTRA_COLUMNS)
    out = []
    for ln in lines[1:]:
        head, *extra = ln.rsplit(",", n)
        out.append({**dict(zip(COVARIANCE_COLUMNS, head.split(","))), **dict(zip(SIL_EXTRA_COLUMNS, extra))})
    return out


def _num(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return math.nan


def report_section(rows: Sequence[dict[str, str]]) -> str:
    """report.md's SIL section: sigma_y and sigma_u of every case and run, in-process ones first.

    Parameters
    ----------
    rows : ``rows_of`` the merged covariance.csv.
    """
    lines = [REPORT_BEGIN, "## Software in the loop beside the in-process loop", "",
             "Per case and run: (b) the sampled-data analysis with the run's delay, (c) MuJoCo's time average, "
             "the combined estimate ± SE; for SIL runs the deadline misses and the round trip (µs). Rows: "
             "`closed_loop/covariance.csv`; figure: `figures/sil_delay.png`.", "",
             "| case | mode | delay | sigma_y (b) | sigma_y (c) | sigma_y estimate ± SE | sigma_u (b) | sigma_u (c) | "
             "misses | round trip p50 / p99 / max | run |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    keyed: dict[tuple[str, ...], dict[str, dict[str, str]]] = {}
    for r in rows:
        key = (r["method"], r["n_c"], r["feedback"], r["rho"], r["mode"], r["delay_ticks"], r["sil_run"])
        keyed.setdefault(key, {})[r["quantity"]] = r
    for (*_, mode, delay, run), q in keyed.items():
        y, u = q.get("sigma_y"), q.get("sigma_u")
        if y is None or u is None:
            continue
        rt = (f"{_num(y['round_trip_p50_us']):.1f} / {_num(y['round_trip_p99_us']):.1f} / "
              f"{_num(y['round_trip_max_us']):.1f}" if mode != IN_PROCESS else "")
        lines.append(f"| {case_text(y)} | {mode} | {delay} | {_num(y['analytic_sampled']):.6g} | "
                     f"{_num(y['simulated']):.6g} | {_num(y['estimate']):.6g} ± {_num(y['estimate_se']):.2g} | "
                     f"{_num(u['analytic_sampled']):.6g} | {_num(u['simulated']):.6g} | {y['misses']} | {rt} | "
                     f"{run or '(this run)'} |")
    return "\n".join([*lines, REPORT_END]) + "\n"


def with_section(report: str, section: str) -> str:
    """``report`` with its SIL section replaced by ``section`` (appended if it has none).

    Parameters
    ----------
    report : the current report.md ("" if none).
    section : ``report_section``'s output (markers included).
    """
    begin, end = report.find(REPORT_BEGIN), report.find(REPORT_END)
    if begin >= 0 and end > begin:
        return report[:begin] + section + report[end + len(REPORT_END):].removeprefix("\n")
    return report + ("\n" if report and not report.endswith("\n\n") else "") + section


def case_text(row: dict[str, str]) -> str:
    """``METHOD:N_C:FEEDBACK`` of a merged row (the ``--case`` that runs it).

    Parameters
    ----------
    row : a ``rows_of`` row.
    """
    return f"{row['method']}:{row['n_c']}:{row['feedback']}"


def delay_grid(cases: Sequence[str], rows: Sequence[dict[str, str]],
               analytic: Callable[[str, int], float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(analytic sigma_y, estimate, SE), each (n_cases, len(FIGURE_DELAYS)), for the delay figure.

    Parameters
    ----------
    cases : ``METHOD:N_C:FEEDBACK`` texts.
    rows : ``rows_of`` the merged covariance.csv (later rows of a case and delay win, in-process first).
    analytic : (case, delay ticks) -> the sampled-data sigma_y, (m/s)^2 (NaN: the case cannot run).
    """
    shape = (len(cases), len(FIGURE_DELAYS))
    sy, est, se = np.array([[analytic(c, d) for d in FIGURE_DELAYS] for c in cases]), np.full(shape, np.nan), \
        np.full(shape, np.nan)
    found: set[tuple[int, int]] = set()
    for r in rows:
        text = case_text(r)
        if r["quantity"] != "sigma_y" or text not in cases or int(r["delay_ticks"]) not in FIGURE_DELAYS:
            continue
        i, j = cases.index(text), FIGURE_DELAYS.index(int(r["delay_ticks"]))
        if (i, j) in found:
            continue  # the in-process run's estimate stands; of SIL runs, the newest
        est[i, j], se[i, j] = _num(r["estimate"]), _num(r["estimate_se"])
        if r["mode"] == IN_PROCESS:
            found.add((i, j))
    return sy, est, se


def merge_into_source(source: Path, cfg: Config, *, sil_dir: str, sil_json: str,
                      analytic: Callable[[str, int], float]) -> bool:
    """Rewrite the source's covariance.csv, report.md section and delay figure (module docstring).

    Parameters
    ----------
    source : the identified run.
    cfg : its configuration (``closed_loop.delay_ticks`` of its own rows, its cases for the figure).
    sil_dir : the SIL runs' folder in ``source`` (``harness.sil.run.SIL_DIR``).
    sil_json : a SIL run's summary file (``harness.sil.run.SIL_JSON``).
    analytic : (case, delay ticks) -> sampled-data sigma_y, (m/s)^2; NaN if the case cannot run.

    Returns
    -------
    False if covariance.csv has a header of neither known form (then nothing is written), else True.
    """
    path = source / COVARIANCE_CSV
    own = in_process_lines(path.read_text() if path.is_file() else "")
    if own is None:
        return False
    runs = sil_runs(source, sil_dir, sil_json)
    text = merged_covariance_csv(own, cfg.closed_loop.delay_ticks, runs)
    write_text(path, text)
    rows = rows_of(text)
    report = source / REPORT
    write_text(report, with_section(report.read_text() if report.is_file() else "", report_section(rows)))
    cases = list(dict.fromkeys(case_text(r) for r in rows))
    if cases:
        sy, est, se = delay_grid(cases, rows, analytic)
        charts.plot_delay_study(cases, sy, est, se, [f"{d} tick{'s' if d != 1 else ''}" for d in FIGURE_DELAYS],
                                 source / DELAY_PNG)
    return True
