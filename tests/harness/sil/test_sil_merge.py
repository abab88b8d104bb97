"""The source run's covariance.csv, report.md and delay figure with its SIL runs (``harness.sil.merge``), no MuJoCo.

Oracles: the in-process lines come back character for character (not one digit re-formatted);
merging twice gives the same files; a covariance.csv of an unknown form and the report's text
outside the SIL section are never changed; only complete SIL runs are merged; the figure's
points are the in-process estimate where there is one, else the newest SIL run's.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from harness.config import Config
from harness.io.artifacts import COVARIANCE_CSV
from harness.sil import merge
from harness.stages.closed_loop import COVARIANCE_COLUMNS

HEADER = ",".join(COVARIANCE_COLUMNS)
SIL_DIR, SIL_JSON = "sil", "sil.json"


def row(quantity: str, estimate: str, *, method: str = "MOMS", sampled: str = "0.229476445146612") -> str:
    """A covariance line with awkward number texts (a repr with 17 digits, an exponent)."""
    cells = {c: "1.0000000000000002e-05" for c in COVARIANCE_COLUMNS}
    cells.update(method=method, n_c="12", feedback="collocated", rho="0.1", quantity=quantity, estimate=estimate,
                 analytic_sampled=sampled, estimate_se="0.00019", simulated="0.2249825776625300")
    return ",".join(cells[c] for c in COVARIANCE_COLUMNS)


OWN = [row("sigma_y", "0.22943"), row("sigma_u", "24.29")]


def sil_run(source: Path, name: str, *, status: str = "complete", delay: int = 0, estimate: str = "0.25") -> None:
    d = source / SIL_DIR / name
    (d / "closed_loop").mkdir(parents=True)
    (d / "manifest.json").write_text(json.dumps({"status": status}))
    timing = {"misses": 2, "round_trip_p50_us": 40.5, "round_trip_p99_us": 90.25, "round_trip_max_us": 1000.0}
    (d / SIL_JSON).write_text(json.dumps({"mode": "realtime", "delay_ticks": delay, "case": "MOMS_nc12_collocated",
                                          "client": "c", "timing": timing}))
    (d / COVARIANCE_CSV).write_text("\n".join([HEADER, row("sigma_y", estimate), row("sigma_u", "24.3")]) + "\n")


def merged(source: Path, analytic=lambda case, d: 0.2 + 0.01 * d) -> bool:
    return merge.merge_into_source(source, Config(), sil_dir=SIL_DIR, sil_json=SIL_JSON, analytic=analytic)


@pytest.fixture()
def source(tmp_path):
    (tmp_path / "closed_loop").mkdir()
    (tmp_path / "figures").mkdir()
    (tmp_path / COVARIANCE_CSV).write_text("\n".join([HEADER, *OWN]) + "\n")
    (tmp_path / "report.md").write_text("# Run report\n\nThe user's text, kept.\n")
    sil_run(tmp_path, "20260101-000000", delay=1, estimate="0.31")
    sil_run(tmp_path, "20260101-000001", status="failed")
    return tmp_path


def test_in_process_rows_verbatim_and_sil_rows_beside_them(source):
    assert merged(source)
    lines = (source / COVARIANCE_CSV).read_text().splitlines()
    assert lines[0] == ",".join(merge.MERGED_COLUMNS)
    assert [ln.rsplit(",", len(merge.SIL_EXTRA_COLUMNS))[0] for ln in lines[1:3]] == OWN  # character for character
    assert all(ln.endswith(",in_process,0,,,,,,") for ln in lines[1:3])
    assert lines[3:] == [f"{r},realtime,1,c,2,40.5,90.25,1000.0,sil/20260101-000000" for r in
                         (row("sigma_y", "0.31"), row("sigma_u", "24.3"))]  # the failed run is not merged
    first = (source / COVARIANCE_CSV).read_text(), (source / "report.md").read_text()
    assert merged(source)  # idempotent: the rows are rebuilt from the SIL runs, not appended again
    assert ((source / COVARIANCE_CSV).read_text(), (source / "report.md").read_text()) == first


def test_report_section_replaced_and_the_rest_kept(source):
    assert merged(source)
    report = (source / "report.md").read_text()
    assert report.startswith("# Run report\n\nThe user's text, kept.\n")
    section = report[report.index(merge.REPORT_BEGIN):report.index(merge.REPORT_END)]
    assert "| MOMS:12:collocated | in_process | 0 | 0.229476 |" in section
    assert "| MOMS:12:collocated | realtime | 1 | 0.229476 |" in section and "40.5 / 90.2 / 1000.0" in section
    (source / "report.md").write_text(report + "A later note of the user.\n")
    sil_run(source, "20260101-000002", estimate="0.27")
    assert merged(source)
    again = (source / "report.md").read_text()
    assert again.count(merge.REPORT_BEGIN) == 1 and again.endswith("A later note of the user.\n")
    assert "sil/20260101-000002" in again


def test_an_unknown_covariance_csv_is_left_alone(source):
    (source / COVARIANCE_CSV).write_text("my,own,columns\n1,2,3\n")
    assert not merged(source)
    assert (source / COVARIANCE_CSV).read_text() == "my,own,columns\n1,2,3\n"
    assert (source / "report.md").read_text() == "# Run report\n\nThe user's text, kept.\n"


def test_delay_figure_points(source):
    sil_run(source, "20260101-000003", delay=0, estimate="0.26")
    sil_run(source, "20260101-000004", delay=1, estimate="0.33")
    assert merged(source)
    assert (source / merge.DELAY_PNG).stat().st_size > 0
    rows = merge.rows_of((source / COVARIANCE_CSV).read_text())
    sy, est, se = merge.delay_grid(["MOMS:12:collocated"], rows, lambda case, d: 0.2 + 0.01 * d)
    np.testing.assert_array_equal(sy, [[0.2, 0.2 + 0.01]])
    # delay 0: the in-process estimate, not the SIL run's 0.26; delay 1: the newest SIL run's
    np.testing.assert_array_equal(est, [[0.22943, 0.33]])
    np.testing.assert_array_equal(se, [[0.00019, 0.00019]])


def test_a_case_that_cannot_run_at_a_delay_has_no_analytic_point(source):
    rows = merge.rows_of(merge.merged_covariance_csv(OWN, 0, []))
    sy, est, _ = merge.delay_grid(["MOMS:12:collocated"], rows, lambda case, d: math.nan if d else 0.2)
    assert sy[0, 0] == 0.2 and np.isnan(sy[0, 1]) and np.isnan(est[0, 1])
