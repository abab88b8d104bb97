"""Tests of the closed-loop stage (``harness.stages.closed_loop``, recorded by ``harness.io.stage_recordings``) and of interrupting it.

Oracles:
* covariance.csv: its numbers are recomputed independently from the MCAP
  record (MCAP is the record): time averages of |y|^2, |u|^2 after the burn-in,
  batch means, the 3-SE criterion as an equation; the analytic columns from an
  independent design and evaluation of the same case; the twin columns from an
  independent recursion of the loop (``scipy.signal.dlsim`` of
  ``lqg.assemble_sampled_loop`` of that design) driven by the recorded w and v
  from rest (the fixture starts from rest, so the initial state is known), the
  paired differences and the combined estimate as equations.
* MCAP: ``rerun mcap check`` (an independent reader), message counts per
  channel from the MCAP summary against counts derived from the tick grid (one
  SignalBlock per <= 100 ticks per signal topic, the 30 Hz frame grid).
* Rerun: ``rerun rrd verify``; rows per entity from ``rerun.chunk.RrdReader``
  against the tick and frame grids; a replay from the MCAP alone gives the same
  entities and row counts as the live .rrd.
* An unstable case (a 2-state ROM with noncollocated feedback at rho = 1e-3:
  spectral radius 1.000023, growth rate 0.023 1/s, in the sampled and the
  continuous analysis alike) is reported unstable and not simulated.
* Interrupt: a real ``harness simulate`` subprocess gets SIGINT mid-run; it exits
  130, its manifest says incomplete, and the MCAP and .rrd are finalized and hold
  the data simulated up to the signal.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import scipy.signal
from mcap.reader import make_reader

from harness.io import artifacts
from harness.io.viewer import rerun_binary
from harness.io import stage_recordings as io_recording
from harness.io.rundir import RunDir
from harness.stages import closed_loop as closed_loop_stage
from harness.stages.identify import IdentifiedModel
from harness.stages.plant import plant as plant_stage
from harness.io import mcap_schema, view
from harness.io.mcap_reader import read_recording
from harness.config import config_from_dict, to_toml
from harness.config import rng_for
from harness.parallel import default_workers
from harness.progress import Reporter
from harness.sim import closed_loop as sim_loop
from moms import lqg, mass_stiffness, reduction, statistics
from conftest import PAPER_WEIGHTS, TRUSS_FEEDBACK, exact_modes, rrd_rows

pytestmark = [pytest.mark.numerics, pytest.mark.mujoco]

#: The harness's own lookup (bundled with rerun-sdk, a dependency): found without an activated venv.
RERUN = rerun_binary()
PERIOD_S = 1e-3
BLOCK_TICKS = sim_loop.DEFAULT_BLOCK_TICKS
FRAME_RATE_HZ = mcap_schema.DEFAULT_FRAME_RATE_HZ
COV_RATE_HZ = view.DEFAULT_COVARIANCE_RATE_HZ
#: Stage settings: start from rest with a burn-in of 0.45 s, not a multiple of the 0.5 s block,
#: so the burn-in boundary splits a block (the counts below must account for it). (From a
#: stationary start there is no burn-in by default: tests/harness/stages/test_twin.py.)
RHO = 1e-3
BURN_IN_S = 0.45
DURATION_S = 2.0
N_BATCHES = 10
STABLE_CASE = "MOMS:12:hybrid"
UNSTABLE_CASE = "MT-MSM:2:noncollocated"
SIGNAL_TOPICS = (mcap_schema.TOPIC_Y, mcap_schema.TOPIC_U, mcap_schema.TOPIC_W, mcap_schema.TOPIC_V, mcap_schema.TOPIC_Z, mcap_schema.TOPIC_XHAT)
#: Small identification run for ``harness simulate`` (plant, 4 s impulse tests, ERA):
#: ~13 s. The Hankel size is explicit because the automatic one needs a longer record.
IDENTIFY_TOML = """\
stages = ["plant", "impulse", "identify"]
[impulse]
duration_s = 4.0
[identification]
hankel_block_rows = 200
hankel_block_cols = 1000
order_sweep_min = 66
order_sweep_max = 70
"""
#: Seconds to wait for the subprocesses (generous: this 2-core machine is shared).
SUBPROCESS_TIMEOUT_S = 180.0



def frame_indices(t_s: np.ndarray, rate_hz: float) -> np.ndarray:
    """Independent oracle of the decimation: the first sample at or after each k / rate."""
    ticks = np.arange(0, int(np.floor(t_s[-1] * rate_hz + 1e-9)) + 1) / rate_hz
    return np.unique(np.searchsorted(t_s, ticks - 1e-12, side="left"))


def block_starts(burn_in: int, n: int) -> list[tuple[int, int]]:
    """(start, length) of the blocks: <= 100 ticks, split at the burn-in boundary."""
    out = []
    for a, b in ((0, burn_in), (burn_in, burn_in + n)):
        out += [(s, min(BLOCK_TICKS, b - s)) for s in range(a, b, BLOCK_TICKS)]
    return out


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([RERUN, *args], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "RERUN_ANALYTICS": "0"})


@pytest.fixture(scope="session")
def rerun_cli():
    subprocess.run([RERUN, "analytics", "disable"], capture_output=True, timeout=60)
    return RERUN


# --------------------------------------------------------------------------- run_cases in process


@pytest.fixture(scope="module")
def stage_run(tmp_path_factory):
    """run_cases on one stable and one unstable case, built like ``harness simulate`` builds its context."""
    out = tmp_path_factory.mktemp("closed_loop_stage")
    cfg = config_from_dict({"seed": 31337, "closed_loop": {
        "cases": [STABLE_CASE, UNSTABLE_CASE], "rho": RHO, "duration_s": DURATION_S, "burn_in_s": BURN_IN_S,
        "start": "rest", "n_batches": N_BATCHES, "rerun": "save"}})
    log: list[str] = []
    (out / "config.toml").write_text(to_toml(cfg))
    p = plant_stage(cfg)
    truss, truth = p.truss, p.truth
    modes = exact_modes(truth)
    # msv = None: only MOMS and MT-MSM cases here; an MT-MSV case would fail loudly
    model = IdentifiedModel(modes=modes, msv=None, moms=mass_stiffness.build_moms(modes))
    result = closed_loop_stage.closed_loop(
        model, p, cfg.closed_loop, cfg.control, rngs=lambda s: rng_for(cfg, s),
        sinks=io_recording.case_sinks(RunDir(out), truss, seed=cfg.seed, rerun=cfg.closed_loop.rerun),
        progress=Reporter(log.append))
    artifacts.write_closed_loop(RunDir(out), result)
    truth_ss = truth.second_order.state_space()
    rom = reduction.moms_rom(model.moms, 12).system
    design = lqg.design_sampled_lqg(rom, feedback=TRUSS_FEEDBACK["hybrid"], rho=RHO, period_s=PERIOD_S,
                                    weights=PAPER_WEIGHTS)
    with open(out / "closed_loop" / "covariance.csv", newline="") as f:
        reader = csv.DictReader(f)
        header, rows = reader.fieldnames, list(reader)
    name = "MOMS_nc12_hybrid"
    recording = read_recording(out / "closed_loop" / f"{name}.mcap")
    # from rest the stage extends the burn-in to 3 slowest closed-loop time constants when that is longer
    burn_s = float(recording.metadata["case"]["burn_in_s"])
    tau = -1.0 / lqg.evaluate_sampled_loop(lqg.to_modal_coordinates(truth_ss), design).max_real_pole
    assert burn_s == pytest.approx(max(BURN_IN_S, closed_loop_stage.BURN_IN_TIME_CONSTANTS * tau), abs=PERIOD_S)
    return {"dir": out, "result": result, "model": model, "log": log, "truss": truss, "truth_ss": truth_ss, "design": design,
            "header": header, "rows": rows, "mcap": out / "closed_loop" / f"{name}.mcap",
            "rrd": out / "closed_loop" / f"{name}.rrd",
            "recording": recording, "burn": round(burn_s / PERIOD_S), "n": round(DURATION_S / PERIOD_S)}


def test_covariance_csv_columns_and_rows(stage_run):
    """Exactly the documented columns; 2 trace rows + one per sensor and actuator for the simulated
    case; none for the unstable one."""
    assert tuple(stage_run["header"]) == ("method", "n_c", "feedback", "rho", "quantity", "analytic_continuous",
                                          "analytic_sampled", "simulated", "std_error", "within_3se",
                                          "predicted_std_error", "twin_simulated", "difference", "difference_se",
                                          "estimate", "estimate_se", "within_3se_difference", "long_twin",
                                          "long_twin_se", "trajectory_nrms", "verdict", "verdict_plain",
                                          "detectable_plain", "verdict_paired", "detectable_paired",
                                          "verdict_long_twin", "detectable_long_twin", "verdict_trajectory",
                                          "detectable_trajectory", "p_plain", "p_paired", "p_long_twin",
                                          "estimate_note")
    truss = stage_run["truss"]
    rows = stage_run["rows"]
    assert [r["quantity"] for r in rows] == ["sigma_y", "sigma_u", *truss.sensor_names, *truss.actuator_names]
    assert {(r["method"], r["n_c"], r["feedback"], float(r["rho"])) for r in rows} == {
        (reduction.METHOD_LABELS["MOMS"], "12", "hybrid", RHO)}


def test_unstable_case_reported_not_simulated(stage_run):
    """The 2-state noncollocated design destabilizes the truth: status unstable, spectral radius > 1,
    no recording. Independent check: the continuous loop (Eq. 38's A_C) is unstable too."""
    summary = {s.method: s for s in stage_run["result"].summary()}
    bad = summary[reduction.METHOD_LABELS["MT-MSM"]]
    assert bad.status == "unstable" and bad.spectral_radius > 1 and bad.simulated is None
    assert summary[reduction.METHOD_LABELS["MOMS"]].status == "simulated"
    assert not list((stage_run["dir"] / "closed_loop").glob("MT-MSM_nc2_*"))
    modes = stage_run["model"].modes
    design = lqg.design_sampled_lqg(reduction.mt_msm_rom(modes, 2).system, feedback=TRUSS_FEEDBACK["noncollocated"],
                                    rho=RHO, period_s=PERIOD_S, weights=PAPER_WEIGHTS)
    cont = lqg.evaluate_closed_loop(lqg.to_modal_coordinates(stage_run["truth_ss"]), design.continuous)
    assert cont.status == lqg.UNSTABLE and cont.max_real_pole > 0
    # the growth rates agree: ln(radius) / T_c vs max Re(pole), 1 % (O(T_c) sampling effect)
    assert math.log(bad.spectral_radius) / PERIOD_S == pytest.approx(cont.max_real_pole, rel=0.01)


def test_csv_numbers_recomputed_from_mcap(stage_run):
    """simulated / std_error / within_3se from the MCAP's y and u alone; analytic columns from an
    independent design + evaluation; predicted SE from moms.statistics; the twin columns from an
    independent recursion of the sampled loop on the recorded w, v (from rest, burn-in included),
    the differences, estimates and their 3-SE flags as equations.

    Tolerances: 1e-12 relative for sums of the same samples in another order;
    analytic values are the same deterministic computation (1e-12); the twin's
    samples come from another implementation of the same recursion (dlsim: other
    operation order), whose rounding stays ~1e-15 relative per tick in a stable loop
    (1e-9 on the sums; the differences are computed from two sums of nearly equal
    size, so they get 1e-9 of the sum, not of themselves).
    """
    rec = stage_run["recording"]
    burn, n = stage_run["burn"], stage_run["n"]
    rows = {r["quantity"]: r for r in stage_run["rows"]}
    truth_m = lqg.to_modal_coordinates(stage_run["truth_ss"])
    design = stage_run["design"]
    cont = lqg.evaluate_closed_loop(truth_m, design.continuous)
    samp = lqg.evaluate_sampled_loop(truth_m, design)
    loop = lqg.assemble_sampled_loop(truth_m, design)
    e = np.diag(np.r_[np.full(3, PAPER_WEIGHTS.w_intensity), np.full(6, PAPER_WEIGHTS.v_intensity)]) / PERIOD_S
    per_batch = n // N_BATCHES
    noise = np.hstack([rec.signals[mcap_schema.TOPIC_W].values, rec.signals[mcap_schema.TOPIC_V].values])
    _, twin_out, _ = scipy.signal.dlsim((loop.a, loop.b, loop.c, loop.d, PERIOD_S), noise)
    twin_out = twin_out[burn:]
    names = stage_run["truss"].sensor_names[0], stage_run["truss"].actuator_names[0]
    quantities = (("sigma_y", mcap_schema.TOPIC_Y, cont.sigma_y, samp.sigma_y, slice(0, 6), slice(None)),
                  ("sigma_u", mcap_schema.TOPIC_U, cont.sigma_u, samp.sigma_u, slice(6, None), slice(None)),
                  # one sensor's and one actuator's variance: the same columns, with S = e_i e_i^T
                  (names[0], mcap_schema.TOPIC_Y, cont.y_var[0], samp.y_var[0], slice(0, 1), slice(0, 1)),
                  (names[1], mcap_schema.TOPIC_U, cont.u_var[0], samp.u_var[0], slice(6, 7), slice(0, 1)))
    for q, topic, analytic_c, analytic_s, sl, cols in quantities:
        x = rec.signals[topic].values[burn:, cols]
        assert x.shape[0] == n
        sq = np.sum(x**2, axis=1)
        batches = sq.reshape(N_BATCHES, per_batch).mean(axis=1)
        r = rows[q]
        np.testing.assert_allclose(float(r["simulated"]), sq.mean(), rtol=1e-12)
        np.testing.assert_allclose(float(r["std_error"]), batches.std(ddof=1) / np.sqrt(N_BATCHES), rtol=1e-10)
        np.testing.assert_allclose(float(r["analytic_sampled"]), analytic_s, rtol=1e-12)
        np.testing.assert_allclose(float(r["analytic_continuous"]), analytic_c, rtol=1e-12)
        pred = statistics.trace_estimator_variance(loop.a, loop.b, loop.c[sl], loop.d[sl], e)
        np.testing.assert_allclose(float(r["predicted_std_error"]), pred.finite_standard_error(n), rtol=1e-10)
        assert float(r["predicted_std_error"]) < pred.standard_error(n)  # the finite-length correction
        # the batch-means bias of the twin's series for these batches: (V(B) - V(nB)) / ((n - 1) V(nB))
        kappa = (pred.variance_of_mean(per_batch) - pred.variance_of_mean(n)) / (
            (N_BATCHES - 1) * pred.variance_of_mean(n))
        # twin: the same loop on the recorded noise
        sq_twin = np.sum(twin_out[:, sl] ** 2, axis=1)
        np.testing.assert_allclose(float(r["twin_simulated"]), sq_twin.mean(), rtol=1e-9)
        d_batches = batches - sq_twin.reshape(N_BATCHES, per_batch).mean(axis=1)
        np.testing.assert_allclose(float(r["difference"]), d_batches.mean(), rtol=0, atol=1e-9 * sq.mean())
        np.testing.assert_allclose(float(r["difference_se"]),
                                   d_batches.std(ddof=1) / np.sqrt(N_BATCHES) / np.sqrt(kappa),
                                   rtol=1e-6, atol=1e-9 * sq.mean())
        assert (r["within_3se"] == "True") == (abs(float(r["simulated"]) - float(r["analytic_sampled"]))
                                               <= 3 * (float(r["predicted_std_error"]) + float(r["difference_se"])))
        assert float(r["estimate"]) == pytest.approx(float(r["analytic_sampled"]) + float(r["difference"]),
                                                     rel=1e-12)
        assert float(r["estimate_se"]) == float(r["difference_se"])
        assert (r["within_3se_difference"] == "True") == (abs(float(r["difference"]))
                                                          <= 3 * float(r["difference_se"]))
        # the paired difference is far more precise than either average (same noise, nearly linear truss)
        assert float(r["difference_se"]) < 0.1 * float(r["std_error"])
    truss = stage_run["truss"]
    for i, ch in enumerate(truss.sensor_names):
        np.testing.assert_allclose(float(rows[ch]["simulated"]),
                                   np.mean(rec.signals[mcap_schema.TOPIC_Y].values[burn:, i] ** 2), rtol=1e-12)
        np.testing.assert_allclose(float(rows[ch]["analytic_sampled"]), samp.y_var[i], rtol=1e-12)
        np.testing.assert_allclose(float(rows[ch]["twin_simulated"]), np.mean(twin_out[:, i] ** 2), rtol=1e-9)


def test_mcap_structure_and_message_counts(stage_run, rerun_cli):
    """``rerun mcap check`` passes; per-channel counts from the MCAP summary equal the tick-grid counts."""
    out = run_cli("mcap", "check", str(stage_run["mcap"]))
    assert out.returncode == 0, out.stdout + out.stderr
    burn, n = stage_run["burn"], stage_run["n"]
    blocks = block_starts(burn, n)
    assert len(blocks) == math.ceil(burn / BLOCK_TICKS) + math.ceil(n / BLOCK_TICKS)
    t = np.arange(burn + n) * PERIOD_S
    frames = frame_indices(t, FRAME_RATE_HZ)
    blocks_with_frames = sum(np.any((frames >= s) & (frames < s + m)) for s, m in blocks)
    with open(stage_run["mcap"], "rb") as f:
        summary = make_reader(f).get_summary()
    counts = {summary.channels[cid].topic: c for cid, c in summary.statistics.channel_message_counts.items()}
    expected = {topic: len(blocks) for topic in SIGNAL_TOPICS}
    expected.update({mcap_schema.TOPIC_GEOMETRY: 1, mcap_schema.TOPIC_FRAMES_Q: blocks_with_frames,
                     mcap_schema.TOPIC_NODES: len(frames), mcap_schema.TOPIC_SCENE: len(frames)})
    assert counts == expected
    rec = stage_run["recording"]
    for topic in SIGNAL_TOPICS:
        np.testing.assert_allclose(rec.signals[topic].t_s, t, rtol=0, atol=1e-12)
        assert rec.signals[topic].n_blocks == len(blocks)
    np.testing.assert_allclose(rec.frames.t_s, t[frames], rtol=0, atol=1e-12)
    assert rec.frames.frame_rate_hz == FRAME_RATE_HZ
    assert rec.metadata["case"]["method"] == "MOMS" and float(rec.metadata["case"]["rho"]) == RHO
    assert float(rec.metadata["analytic"]["sigma_y_sampled"]) == float(stage_run["rows"][0]["analytic_sampled"])
    assert view.VIEW_METADATA in rec.metadata
    assert rec.attachments["config.toml"] == (stage_run["dir"] / "config.toml").read_bytes()


def test_recorded_controller_is_the_design(stage_run):
    """The controller.npz attachment holds the matrices of the case's design (same deterministic
    computation: rtol 1e-12) and its period."""
    with np.load(io.BytesIO(stage_run["recording"].attachments["controller.npz"])) as f:
        k = stage_run["design"].controller
        for key, mat in (("A", k.a), ("B", k.b), ("C", k.c), ("D", k.d)):
            np.testing.assert_allclose(f[key], mat, rtol=1e-12, atol=1e-12 * np.abs(mat).max())
        assert float(f["dt_s"]) == PERIOD_S
        np.testing.assert_array_equal(f["feedback_rows"], TRUSS_FEEDBACK["hybrid"].rows)


def test_rrd_verifies_and_replay_matches_live(stage_run, rerun_cli, tmp_path):
    """The live .rrd passes ``rerun rrd verify``; rows per entity equal the grids (every tick for the
    signals, 30 Hz frames for the truss, 100 Hz for the running RMS); a replay of the MCAP alone
    has the same entities and row counts."""
    live = stage_run["rrd"]
    assert run_cli("rrd", "verify", str(live)).returncode == 0
    rows = rrd_rows(live)
    burn, n = stage_run["burn"], stage_run["n"]
    t = np.arange(burn + n) * PERIOD_S
    n_frames = len(frame_indices(t, FRAME_RATE_HZ))
    n_cov = len(frame_indices(t, COV_RATE_HZ))
    expected = {**{(topic, False): burn + n for topic in SIGNAL_TOPICS},
                (view.ENTITY_BARS, False): n_frames, (view.ENTITY_NODES, False): n_frames,
                (view.ENTITY_FORCES, False): n_frames,
                (view.covariance_entity(mcap_schema.TOPIC_Y), False): n_cov,
                (view.covariance_entity(mcap_schema.TOPIC_U), False): n_cov}
    assert {k: rows.get(k) for k in expected} == expected
    replayed = tmp_path / "replay.rrd"
    view.replay(stage_run["mcap"], mode="save", rrd_path=replayed, recording_id=stage_run["mcap"].stem)
    assert run_cli("rrd", "verify", str(replayed)).returncode == 0
    assert rrd_rows(replayed) == rows


# --------------------------------------------------------------------------- interrupt (real subprocess)


@pytest.fixture(scope="module")
def identified_run(tmp_path_factory):
    """A run directory that finished 'identify' (``harness run`` with a small config, ~13 s)."""
    base = tmp_path_factory.mktemp("identified")
    (base / "small.toml").write_text(IDENTIFY_TOML)
    run = base / "run"
    out = subprocess.run([sys.executable, "-m", "harness", "run", "--config", str(base / "small.toml"), "--out",
                          str(run)], capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT_S)
    assert out.returncode == 0, out.stderr[-2000:]
    assert (run / "modal.npz").is_file()
    return run


def _pump(stream, q: queue.Queue) -> None:
    for line in iter(stream.readline, ""):
        q.put(line)
    q.put(None)


def _start_simulate(run: Path, *args: str) -> tuple[subprocess.Popen, queue.Queue]:
    """``harness simulate --run RUN ARGS`` as a child process, its stdout lines pumped into a queue.

    SIG_DFL in the child: a shell's background job inherits SIGINT ignored, and Python keeps it so.
    """
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "RERUN_ANALYTICS": "0"}
    proc = subprocess.Popen([sys.executable, "-m", "harness", "simulate", "--run", str(run), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=_pump, args=(proc.stdout, lines), daemon=True).start()
    return proc, lines


def _interrupt(proc: subprocess.Popen) -> int:
    """SIGINT to ``proc``; its exit code."""
    proc.send_signal(signal.SIGINT)
    return proc.wait(timeout=SUBPROCESS_TIMEOUT_S)


def _reap(proc: subprocess.Popen) -> None:
    """Kill and wait for ``proc`` if it still runs (a test that failed before its interrupt)."""
    if proc.poll() is None:
        proc.kill()
        proc.wait()


@pytest.mark.slow
def test_sigint_finalizes_recording_and_manifest(identified_run, rerun_cli):
    """SIGINT during ``harness simulate``: exit 130, manifest incomplete, MCAP and .rrd finalized with
    every tick simulated up to the signal (at least as far as the last progress line reported)."""
    proc, lines = _start_simulate(identified_run, "--case", "MOMS:12:collocated", "--duration-s", "60",
                                  "--rerun", "save")
    progress = re.compile(r"MOMS_nc12_collocated measured: ([0-9.]+)/([0-9.]+) s simulated")
    deadline = time.monotonic() + SUBPROCESS_TIMEOUT_S
    reported_s, mcap, growing, size0 = None, None, None, None
    try:
        while time.monotonic() < deadline:
            try:
                line = lines.get(timeout=0.2)
            except queue.Empty:
                line = ""
            assert line is not None, f"harness simulate ended early: {proc.stderr.read()[-2000:]}"
            if m := progress.search(line):
                reported_s = float(m.group(1))
            # while recording, only the partial name exists (renamed when the file is finished)
            found = list(identified_run.glob("simulations/*/closed_loop/MOMS_nc12_collocated.partial.mcap"))
            if found and size0 is None:
                growing, size0 = found[0], found[0].stat().st_size
                mcap = growing.with_name("MOMS_nc12_collocated.mcap")
                assert not mcap.exists()
            if reported_s and size0 is not None and growing.stat().st_size > size0:
                break
        else:
            pytest.fail("no progress line / growing MCAP before the timeout")
        rc = _interrupt(proc)
    finally:
        _reap(proc)
    stderr = proc.stderr.read()
    assert rc == 130, stderr[-2000:]
    assert "harness: interrupted" in stderr
    assert mcap.is_file() and not growing.exists()  # finished and renamed on the interrupt
    sim_dir = mcap.parent.parent
    manifest = json.loads((sim_dir / "manifest.json").read_text())
    assert manifest["status"] == "incomplete" and manifest["error"] == "interrupted"
    assert not (sim_dir / "closed_loop" / "covariance.csv").exists()  # the case did not finish
    check = run_cli("mcap", "check", str(mcap))
    assert check.returncode == 0, check.stdout + check.stderr
    rec = read_recording(mcap)
    t = rec.signals[mcap_schema.TOPIC_Y].t_s
    np.testing.assert_allclose(t, np.arange(t.size) * PERIOD_S, rtol=0, atol=1e-9)  # contiguous from 0
    for topic in SIGNAL_TOPICS:
        np.testing.assert_array_equal(rec.signals[topic].t_s, t)
    assert reported_s - PERIOD_S <= t[-1] < 62.0  # everything reported before the signal; stopped early
    np.testing.assert_allclose(rec.frames.t_s, t[frame_indices(t, FRAME_RATE_HZ)], rtol=0, atol=1e-9)
    assert view.VIEW_METADATA in rec.metadata  # the finally block ran
    assert run_cli("rrd", "verify", str(mcap.with_suffix(".rrd"))).returncode == 0


# --------------------------------------------------------------------------- parallel cases

#: Two stable cases of the parallel test, and their (short) simulated time, s.
PARALLEL_CASES = ["MOMS:12:collocated", "MOMS:8:collocated"]
PARALLEL_DURATION_S = 0.6


def _run_cases(out: Path, workers: int) -> tuple[closed_loop_stage.ClosedLoopResult, list[str], list[str]]:
    cfg = config_from_dict({"seed": 2718, "closed_loop": {"cases": PARALLEL_CASES, "duration_s": PARALLEL_DURATION_S,
                                                          "n_batches": 3, "rerun": "none"}})
    out.mkdir()
    (out / "config.toml").write_text(to_toml(cfg))
    p = plant_stage(cfg)
    modes = exact_modes(p.truth)
    model = IdentifiedModel(modes=modes, msv=None, moms=mass_stiffness.build_moms(modes))
    log: list[str] = []
    order: list[str] = []
    res = closed_loop_stage.closed_loop(
        model, p, cfg.closed_loop, cfg.control, rngs=lambda s: rng_for(cfg, s),
        sinks=io_recording.case_sinks(RunDir(out), p.truss, seed=cfg.seed, rerun="none"),
        on_case=lambda c: order.append(c.name), progress=Reporter(log.append), workers=workers)
    return res, log, order


def test_parallel_cases_equal_serial_bitwise(tmp_path):
    """Two cases on two worker processes: every covariance row and every recorded signal sample is
    bitwise the one of the serial run (each case's noise and start come from its own named streams);
    each case writes its own MCAP; on_case sees the configured order; the workers' progress lines and
    the per-case result lines reach the parent's reporter."""
    serial, _, _ = _run_cases(tmp_path / "serial", 1)
    parallel, log, order = _run_cases(tmp_path / "parallel", 2)
    assert order == [c.name for c in serial.cases]
    for a, b in zip(serial.cases, parallel.cases):
        assert a.status == b.status == closed_loop_stage.SIMULATED
        assert a.rows == b.rows  # frozen dataclasses of floats: bitwise-equal fields
        np.testing.assert_array_equal(a.trace_estimate_sigma_y, b.trace_estimate_sigma_y)
        ra = read_recording(tmp_path / "serial" / "closed_loop" / f"{a.name}.mcap")
        rb = read_recording(tmp_path / "parallel" / "closed_loop" / f"{b.name}.mcap")
        for topic in io_recording.SIGNAL_TOPICS:
            np.testing.assert_array_equal(ra.signals[topic].values, rb.signals[topic].values)
    assert any("worker processes" in line for line in log)
    for c in parallel.cases:
        assert any(line.startswith(f"{c.name}: sigma_y MuJoCo") for line in log)
        assert any(line.startswith(f"{c.name} measured") for line in log)


@pytest.mark.slow
def test_sigint_with_cases_in_workers_finalizes_every_recording(identified_run):
    """SIGINT to ``harness simulate`` while two cases run on two worker processes: exit 130, manifest
    incomplete, and both cases' MCAPs finished under their final names (no partial file left), each
    readable with its summary (workers ignore the signal; the parent's token reaches their loops)."""
    names = ("MOMS_nc12_collocated", "MOMS_nc8_collocated")
    proc, lines = _start_simulate(identified_run, "--case", "MOMS:12:collocated", "--case", "MOMS:8:collocated",
                                  "--duration-s", "60", "--rerun", "none")
    seen: set[str] = set()
    log: list[str] = []
    deadline = time.monotonic() + SUBPROCESS_TIMEOUT_S
    try:
        while time.monotonic() < deadline and len(seen) < 2:
            try:
                line = lines.get(timeout=0.2)
            except queue.Empty:
                continue
            assert line is not None, f"harness simulate ended early: {proc.stderr.read()[-2000:]}"
            log.append(line)
            seen |= {n for n in names if f"{n} measured:" in line}
        assert len(seen) == 2, "no progress lines of both cases before the timeout"
        if default_workers() >= 2:  # the run's workers = 0: one per core
            assert any("2 cases on 2 worker processes" in x for x in log), log
        rc = _interrupt(proc)
    finally:
        _reap(proc)
    stderr = proc.stderr.read()
    assert rc == 130, stderr[-2000:]
    sim_dir = max(identified_run.glob("simulations/*/"), key=lambda p: p.stat().st_mtime)
    manifest = json.loads((sim_dir / "manifest.json").read_text())
    assert manifest["status"] == "incomplete" and manifest["error"] == "interrupted"
    assert not list((sim_dir / "closed_loop").glob("*.partial.*"))
    for n in names:
        rec = read_recording(sim_dir / "closed_loop" / f"{n}.mcap")
        assert 0 < rec.signals[mcap_schema.TOPIC_Y].t_s[-1] < 60
