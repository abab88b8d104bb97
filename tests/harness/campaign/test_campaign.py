"""Campaigns (harness.campaign): cell = harness run, external scheduler, resume, worker kill, failing cell.

Cells are tiny (1.5 s impulse records, a 100 x 600 Hankel matrix, orders 68..70, 3 rho values,
MOMS and BR, collocated feedback): ~20 s each here. ``impulse.noise_rms_fraction = 1.0`` passes
validation but makes CBSI refuse the identified model at run time (negative driving-point
residues), which is the failing cell.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("distributed")

from harness.campaign import aggregate, execute, spec, state  # noqa: E402
from harness.cancel import CancelToken  # noqa: E402
from harness.io.artifacts import load_result  # noqa: E402
from harness.io.rundir import read_manifest  # noqa: E402
from harness.progress import Reporter  # noqa: E402
from harness.run import run_experiment  # noqa: E402

pytestmark = [pytest.mark.mujoco, pytest.mark.slow]

TINY_BASE = {
    "impulse.duration_s": 1.5,
    "identification.hankel_block_rows": 100,
    "identification.hankel_block_cols": 600,
    "identification.order_sweep_min": 68,
    "identification.order_sweep_max": 70,
    "control.n_rho": 3,
    "control.methods": ["MOMS", "BR"],
    "control.feedback_sets": ["collocated"],
    # Table 1 up to N_C = 50 needs 25 identified modes: the 5 % cells keep 34, the 100 % cells ~16 (the physical-mode
    # criterion drops the rest), so those cells fail in the identify stage, which is what the failing-cell tests need
    "control.table1_n_c": 50,
}
STAGES = ["plant", "impulse", "identify", "control"]
#: Columns that differ between two runs of the same cells (timings and where they ran).
VOLATILE = ("wall_s",)
QUIET = Reporter(lambda line: None)


def _toml_value(v: object) -> str:
    return json.dumps(v)  # lists of strings and numbers are valid TOML in JSON syntax


def campaign_toml(seeds: int, noise: list[float], base: dict = TINY_BASE) -> str:
    lines = ["[campaign]", f"seeds = {seeds}", f"stages = {_toml_value(STAGES)}", "[campaign.grid]",
             f'"impulse.noise_rms_fraction" = {_toml_value(noise)}', "[base]"]
    lines += [f"{k} = {_toml_value(v)}" for k, v in base.items()]
    return "\n".join(lines) + "\n"


def campaign(seeds: int, noise: list[float]) -> spec.Campaign:
    import tomllib

    return spec.parse_campaign(tomllib.loads(campaign_toml(seeds, noise)), source="test")


def read_csv(path: Path) -> list[dict]:
    with open(path) as f:
        rows = list(csv.DictReader(f))
    return sorted(({k: v for k, v in r.items() if k not in VOLATILE} for r in rows), key=lambda r: r["cell_id"])


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """An uninterrupted campaign: 2 seeds x noise {5 %, 100 %} (the 100 % cells fail), 2 workers."""
    out = tmp_path_factory.mktemp("ref") / "camp"
    res = execute.run_campaign(campaign(2, [0.05, 1.0]), out, workers=2, progress=QUIET)
    assert not res.cancelled
    return out


def test_seeds_are_derived_deterministically():
    s = spec.derive_seeds(20261213, 5)
    assert s == spec.derive_seeds(20261213, 5)
    assert s[:3] == spec.derive_seeds(20261213, 3)  # a longer campaign extends, never reshuffles
    assert len(set(s)) == 5 and all(0 <= x < 2**63 for x in s)
    camp = campaign(3, [0.05])
    assert [c.seed for c in camp.cells] == list(spec.derive_seeds(20261213, 3))
    assert all(c.config.workers == 1 and c.config.closed_loop.rerun == "none" for c in camp.cells)


def test_bad_campaign_is_refused_before_work():
    import tomllib

    with pytest.raises(spec.CampaignError, match="impulse.noise_rms_fraction"):
        spec.parse_campaign(tomllib.loads(campaign_toml(1, [0.05, 2.0])))
    with pytest.raises(spec.CampaignError, match="unknown key"):
        spec.parse_campaign({"campaign": {"seeds": 1, "sedes": 2}})
    with pytest.raises(spec.CampaignError, match="non-empty list"):
        spec.parse_campaign({"campaign": {"seeds": 1, "grid": {"impulse.noise_rms_fraction": 0.05}}})


def test_default_campaign_parses():
    camp = spec.load_campaign(None)
    noise = {c.config.impulse.noise_rms_fraction for c in camp.cells}
    assert noise == {0.01, 0.02, 0.05, 0.10}
    assert sum(c.config.impulse.noise_rms_fraction == 0.05 for c in camp.cells) >= 20
    assert sum("closed_loop" in c.config.stages for c in camp.cells) == 3


def test_cell_equals_harness_run(reference, tmp_path):
    """One cell is number for number what run_experiment of the same configuration gives."""
    camp = campaign(2, [0.05, 1.0])
    cell = next(c for c in camp.cells if c.config.impulse.noise_rms_fraction == 0.05 and c.seed_index == 1)
    direct = run_experiment(cell.config, out=tmp_path / "run", progress=QUIET)
    cell_dir = reference / state.CELLS / cell.cell_id
    assert (cell_dir / "lqg.csv").read_text() == (direct / "lqg.csv").read_text()
    assert (cell_dir / "config.toml").read_text() == (direct / "config.toml").read_text()
    a, b = np.load(cell_dir / "modal.npz"), np.load(direct / "modal.npz")
    assert set(a.files) == set(b.files)
    for k in a.files:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert read_manifest(cell_dir)["summary"] == read_manifest(direct)["summary"]


#: Every claim of the table has its evidence: three feedback sets, MT-MSM for Eq. 27, 10 curves x 3 rho per set.
CLAIMS_BASE = {**TINY_BASE, "control.methods": ["MOMS", "BR", "MT-MSM"],
               "control.feedback_sets": ["collocated", "noncollocated", "hybrid"]}


def _claim_rows(markdown: str, header: str) -> dict[str, str]:
    """statement -> verdict of the claims table that follows ``header`` in a Markdown file."""
    lines = markdown[markdown.index(header):].splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("| paper's statement"))
    out = {}
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        cols = [c.strip() for c in line.strip("|").split(" | ")]
        out[cols[0]] = cols[-1].strip("* |")
    return out


def test_run_and_one_seed_campaign_agree_claim_by_claim(tmp_path):
    """The claims of a run's report.md and of a one-seed campaign's summary.md: same statements, same verdicts."""
    import tomllib

    camp = spec.parse_campaign(tomllib.loads(campaign_toml(1, [0.05], CLAIMS_BASE)), source="test")
    (cell,) = camp.cells
    assert cell.config.control.feedback_sets == ("collocated", "noncollocated", "hybrid")
    out = tmp_path / "camp"
    o = execute.run_cell(cell.cell_id, cell.config, str(out / state.CELLS / cell.cell_id),
                         str(out / state.LOGS / f"{cell.cell_id}.log"))
    assert o.status == state.COMPLETE, o.error
    aggregate.aggregate(out, camp)
    run_dir = out / state.CELLS / cell.cell_id
    run = _claim_rows((run_dir / "report.md").read_text(), "| paper's statement")
    camp_v = _claim_rows((out / state.SUMMARY_MD).read_text(), "### The paper's claims across seeds")
    assert len(run) == 9, run  # 2 static; per N_C (24, 12): BR (no MT-MSV configured), Eq. 27, hybrid; robustness
    assert any("robust" in k for k in run) and any("Eq. 27" in k for k in run) and any("Hybrid" in k for k in run)
    assert camp_v == run
    # and the typed results say the same as the files
    stored = {c.statement: c.verdict for c in load_result(run_dir, "control").claims}
    assert stored == run


def test_failing_cell_is_recorded_and_others_complete(reference):
    doc = json.loads((reference / state.CAMPAIGN_JSON).read_text())
    by_noise = {}
    for cid, c in doc["cells"].items():
        by_noise.setdefault(c["values"]["impulse.noise_rms_fraction"], []).append(c)
    assert all(c["status"] == "complete" and c["error"] is None for c in by_noise[0.05])
    assert all(c["status"] == "failed" and "ERA modes kept" in c["error"] for c in by_noise[1.0])
    rows = read_csv(reference / state.CELLS_CSV)
    assert [r["status"] for r in rows].count("failed") == 2
    # the figures are read from each cell's typed results: the same numbers as its manifest's summary
    assert "poles_rejected" in rows[0] and "modes_spurious" not in rows[0]
    for r in (r for r in rows if r["status"] == "complete"):
        ident = read_manifest(reference / state.CELLS / r["cell_id"])["summary"]["identify"]
        assert r["poles_rejected"] == str(ident["n_rejected_poles"]) and r["modes_kept"] == str(ident["n_modes_identified"])
        for col, key in (("Kbar_rel_err_percent", "Kbar_rel_err_percent"),
                         ("max_abs_freq_err_percent", "max_abs_freq_err_percent"),
                         ("static_completeness_percent", "static_completeness_percent_error_norm")):
            assert r[col] == repr(float(ident[key])), col
    summary = (reference / state.SUMMARY_MD).read_text()
    assert "Cells not complete" in summary and "The paper's claims across seeds" in summary
    assert (reference / state.FIGURES / "table2_vs_noise.png").is_file()


def test_resume_skips_complete_cells(reference, tmp_path):
    """Cancel after the first finished cell; the second invocation recomputes no complete cell.

    One seed of the reference's grid (its first seed's two cells, one completing and one failing): the
    same cell ids, seeds and rows as there, at half the cost."""
    out = tmp_path / "camp"
    camp = campaign(1, [0.05, 1.0])
    token = CancelToken()
    first = []

    def on_outcome(o):
        if o.status == "complete" and not first:
            first.append(o.cell_id)
            token.cancel()

    res1 = execute.run_campaign(camp, out, workers=2, cancel=token, progress=QUIET, on_outcome=on_outcome)
    assert res1.cancelled
    done1 = {c.cell_id: (out / state.CELLS / c.cell_id / "manifest.json").stat().st_mtime_ns
             for c in camp.cells if (read_manifest(out / state.CELLS / c.cell_id) or {}).get("status") == "complete"}
    assert first[0] in done1 and len(done1) < len(camp.cells)
    res2 = execute.run_campaign(camp, out, workers=2, progress=QUIET)
    assert not res2.cancelled
    assert set(res2.skipped) == set(done1) and not set(res2.ran) & set(done1)
    for cid, mtime in done1.items():
        assert (out / state.CELLS / cid / "manifest.json").stat().st_mtime_ns == mtime
    mine = {c.cell_id for c in camp.cells}
    assert read_csv(out / state.CELLS_CSV) == [r for r in read_csv(reference / state.CELLS_CSV) if r["cell_id"] in mine]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def dask_cluster(tmp_path_factory):
    """A real ``dask scheduler`` and two ``dask worker`` processes (one thread each) on 127.0.0.1."""
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    logs = tmp_path_factory.mktemp("dask")
    dask_cli = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    procs = [subprocess.Popen([*dask_cli, "--host", "127.0.0.1", "--port", str(port), "--dashboard-address", ":0",
                               "--no-show"], stdout=open(logs / "scheduler.log", "w"), stderr=subprocess.STDOUT,
                              start_new_session=True)]
    for k in range(2):
        procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", addr, "--nthreads", "1",
                                       "--nworkers", "1", "--host", "127.0.0.1", "--no-dashboard",
                                       "--name", f"w{k}"], stdout=open(logs / f"worker{k}.log", "w"),
                                      stderr=subprocess.STDOUT, start_new_session=True))
    from distributed import Client

    client = Client(addr, timeout="30s")
    client.wait_for_workers(2, timeout=60)
    client.close()
    yield addr
    for p in reversed(procs):
        os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)


def test_external_scheduler(dask_cluster, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text(campaign_toml(2, [0.05]))
    out = tmp_path / "camp"
    r = subprocess.run([sys.executable, "-m", "harness", "campaign", "--config", str(cfg), "--out", str(out),
                        "--scheduler", dask_cluster], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "scheduler " + dask_cluster in r.stdout
    doc = json.loads((out / state.CAMPAIGN_JSON).read_text())
    assert [c["status"] for c in doc["cells"].values()] == ["complete", "complete"]
    assert len({c["pid"] for c in doc["cells"].values()}) == 2  # the two workers ran one each
    assert len(read_csv(out / state.CELLS_CSV)) == 2


def test_killed_worker_cell_is_retried(dask_cluster, tmp_path):
    """SIGKILL the worker process running a cell: Dask reschedules it and it completes."""
    cfg = tmp_path / "c.toml"
    cfg.write_text(campaign_toml(1, [0.05]))
    out = tmp_path / "camp"
    proc = subprocess.Popen([sys.executable, "-m", "harness", "campaign", "--config", str(cfg), "--out", str(out),
                             "--scheduler", dask_cluster], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    cell = campaign(1, [0.05]).cells[0]
    killed = None
    deadline = time.monotonic() + 120
    while killed is None and time.monotonic() < deadline and proc.poll() is None:
        m = read_manifest(out / state.CELLS / cell.cell_id)
        if m is not None and m["status"] == "running" and "impulse" in m["stages_done"]:
            killed = m["pid"]
            os.kill(killed, signal.SIGKILL)
        time.sleep(0.1)
    stdout, _ = proc.communicate(timeout=300)
    assert killed is not None, stdout
    assert proc.returncode == 0, stdout
    m = read_manifest(out / state.CELLS / cell.cell_id)
    assert m["status"] == "complete" and m["pid"] != killed
