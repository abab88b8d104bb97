"""Deletion and overwrite, proven (issue 19, item 1), with real concurrent ``harness`` processes.

Each reproduction of the issue is a test here:

* ``harness run --out R --force`` while ``harness simulate --run R`` writes under ``R/simulations/``;
* ``--force`` over a run with another run nested at ``R/sub`` (live, and finished);
* ``harness campaign --out`` pointed at a run directory, at a directory with the user's own
  ``summary.md`` and ``cells.csv``, at a file;
* a campaign resuming an unfinished (SIGKILLed) cell whose directory also holds the user's ``notes.txt``.

The run every test starts from is a tiny one (1.5 s impulse records, a 100 x 600 Hankel matrix)
through ``identify``: ~9 s, built once per module and copied.
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from harness.campaign import execute, state
from harness import cli
from harness.config import load_config
from harness.io import ownership
from harness.io.rundir import REPLACED_INFIX, RunDirError, read_manifest
from harness.progress import Reporter
from harness.run import run_experiment

pytestmark = [pytest.mark.mujoco]

TINY = """
[impulse]
duration_s = 1.5
[identification]
hankel_block_rows = 100
hankel_block_cols = 600
order_sweep_min = 68
order_sweep_max = 70
"""
#: A run that stays busy in its impulse stage for tens of seconds (60 s records).
SLOW_IMPULSE = "[impulse]\nduration_s = 60.0\n"
#: Longest wait for a child process to reach a phase, s.
WAIT_S = 60.0


def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    """Every file under ``root`` with its size and mtime: "nothing was touched" compares two of these."""
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in root.rglob("*") if p.is_file()}


def run_cli(argv: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = cli.main(argv)
    return rc, err.getvalue()


def one_error_line(rc: int, err: str, *needles: str) -> None:
    lines = err.splitlines()
    assert rc == cli.EXIT_USAGE, err
    assert len(lines) == 1 and lines[0].startswith("harness: error: "), err
    for n in needles:
        assert n in lines[0], (n, lines[0])


def harness_proc(*args: str, cwd: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "harness", *args], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def wait_for(cond, proc: subprocess.Popen, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not cond():
        assert proc.poll() is None, f"{what}: the child exited early: {proc.communicate()}"
        assert time.monotonic() < deadline, f"{what}: not reached in {WAIT_S} s"
        time.sleep(0.05)


def stop(proc: subprocess.Popen) -> tuple[int, str, float]:
    """SIGTERM, then (exit code, stderr, seconds to exit)."""
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    try:
        _, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    return proc.returncode, err, time.monotonic() - t0


@pytest.fixture(scope="module")
def source_run(tmp_path_factory) -> Path:
    """A finished tiny run through ``identify`` (the source of ``harness simulate``)."""
    d = tmp_path_factory.mktemp("src")
    (d / "tiny.toml").write_text(TINY)
    with contextlib.redirect_stdout(io.StringIO()):
        assert cli.main(["run", "--config", str(d / "tiny.toml"), "--stages", "plant,impulse,identify",
                         "--out", str(d / "R")]) == 0
    return d / "R"


@pytest.fixture
def run_copy(source_run, tmp_path) -> Path:
    out = tmp_path / "R"
    shutil.copytree(source_run, out)
    (tmp_path / "tiny.toml").write_text(TINY)
    return out


def test_every_file_of_a_run_is_proven_its_own(run_copy):
    assert ownership.foreign_files(run_copy) == []
    assert {p.name for p in ownership.owned_files(run_copy)} >= {"manifest.json", ".owned", "config.toml", "era.npz"}
    (run_copy / "figures" / "mine.png").write_bytes(b"x")
    assert ownership.foreign_files(run_copy) == ["figures/mine.png"]


def test_force_refuses_a_live_simulate_under_simulations(run_copy):
    """The issue: a `harness simulate --run R` still writing lost its work to `harness run --out R --force`."""
    tmp = run_copy.parent
    sim = harness_proc("simulate", "--run", str(run_copy), "--case", "MOMS:24:collocated", "--duration-s", "600",
                       cwd=tmp)
    try:
        sims = run_copy / "simulations"
        wait_for(lambda: sims.is_dir() and any(ownership.lock_is_held(d) for d in sims.iterdir()), sim,
                 "simulate started")
        before = snapshot(run_copy)
        rc, err = run_cli(["run", "--config", str(tmp / "tiny.toml"), "--stages", "plant", "--out", str(run_copy),
                           "--force"])
        one_error_line(rc, err, "will not replace", "simulations", "nothing was touched")
        after = snapshot(run_copy)
        assert {k: v for k, v in after.items() if k in before and not k.startswith("simulations")} == \
               {k: v for k, v in before.items() if not k.startswith("simulations")}
        assert not any(REPLACED_INFIX in p.name for p in tmp.iterdir())
    finally:
        rc, err, dt = stop(sim)
    assert rc == cli.EXIT_INTERRUPTED, err
    assert "Traceback" not in err
    assert dt < 2.0, f"simulate took {dt:.2f} s to stop after SIGTERM"
    (nested,) = list((run_copy / "simulations").iterdir())
    assert read_manifest(nested)["status"] == "incomplete"


def test_force_refuses_a_live_nested_run(run_copy):
    """The issue: another run at R/sub was deleted without a word."""
    tmp = run_copy.parent
    (tmp / "slow.toml").write_text(SLOW_IMPULSE)
    sub = run_copy / "sub"
    child = harness_proc("run", "--config", str(tmp / "slow.toml"), "--stages", "plant,impulse", "--out", str(sub),
                         cwd=tmp)
    try:
        wait_for(lambda: ownership.lock_is_held(sub), child, "nested run started")
        before = snapshot(run_copy)
        rc, err = run_cli(["run", "--config", str(tmp / "tiny.toml"), "--stages", "plant", "--out", str(run_copy),
                           "--force"])
        one_error_line(rc, err, "will not replace", "sub", "nothing was touched")
        assert {k: v for k, v in snapshot(run_copy).items() if not k.startswith("sub")} == \
               {k: v for k, v in before.items() if not k.startswith("sub")}
    finally:
        rc, err, dt = stop(child)
    assert rc == cli.EXIT_INTERRUPTED, err
    assert read_manifest(sub)["status"] == "incomplete"
    # finished (dead) now, it is still another run: refused as well
    rc, err = run_cli(["run", "--config", str(tmp / "tiny.toml"), "--stages", "plant", "--out", str(run_copy),
                       "--force"])
    one_error_line(rc, err, "another run", "sub")
    assert (sub / "manifest.json").is_file()


def test_force_deletes_only_what_it_proves(run_copy):
    """A file that appears in the moved-aside run while the new one runs survives, with its directory."""
    tmp = run_copy.parent
    planted = []

    def line(text: str) -> None:
        if not planted:
            (aside,) = [p for p in tmp.iterdir() if REPLACED_INFIX in p.name]
            (aside / "figures" / "late.txt").write_text("the user's")
            planted.append(aside)

    cfg = load_config(tmp / "tiny.toml", stages=("plant",))
    run_experiment(cfg, out=run_copy, force=True, progress=Reporter(line))
    (aside,) = planted
    assert read_manifest(run_copy)["status"] == "complete"
    assert sorted(str(p.relative_to(aside)) for p in aside.rglob("*")) == ["figures", "figures/late.txt"]
    assert (aside / "figures" / "late.txt").read_text() == "the user's"


def test_campaign_out_must_be_new_empty_or_a_campaign(run_copy, tmp_path):
    """The issue: `campaign --out` wrote into a run directory and over the user's summary.md / cells.csv."""
    cfg = tmp_path / "camp.toml"
    cfg.write_text('[campaign]\nseeds = 1\nstages = ["plant"]\n')
    before = snapshot(run_copy)
    rc, err = run_cli(["campaign", "--config", str(cfg), "--out", str(run_copy), "--workers", "1"])
    one_error_line(rc, err, str(run_copy), "run directory")
    assert snapshot(run_copy) == before
    user = tmp_path / "mine"
    user.mkdir()
    (user / "summary.md").write_text("my summary\n")
    (user / "cells.csv").write_text("my,cells\n")
    before = snapshot(user)
    rc, err = run_cli(["campaign", "--config", str(cfg), "--out", str(user), "--workers", "1"])
    one_error_line(rc, err, str(user), "not a campaign")
    assert snapshot(user) == before
    f = tmp_path / "a_file"
    f.write_text("x")
    rc, err = run_cli(["campaign", "--config", str(cfg), "--out", str(f), "--workers", "1"])
    one_error_line(rc, err, "is an existing file")
    # a campaign directory with something of the user's at its top level is refused too
    camp = tmp_path / "camp"
    camp.mkdir()
    (camp / state.CAMPAIGN_JSON).write_text('{"format": "%s"}' % state.CAMPAIGN_FORMAT)
    (camp / "notes.txt").write_text("mine")
    rc, err = run_cli(["campaign", "--config", str(cfg), "--out", str(camp), "--workers", "1"])
    one_error_line(rc, err, "notes.txt")


def test_resume_keeps_the_users_file_in_an_unfinished_cell(tmp_path):
    """The issue: on resume the campaign deleted an unfinished cell's directory with a notes.txt it never wrote."""
    (tmp_path / "slow.toml").write_text(SLOW_IMPULSE)
    cell = tmp_path / "camp" / state.CELLS / "s000"
    child = harness_proc("run", "--config", str(tmp_path / "slow.toml"), "--stages", "plant,impulse", "--out",
                         str(cell), cwd=tmp_path)
    try:
        wait_for(lambda: (read_manifest(cell) or {}).get("stages_done") == ["plant"], child, "plant stage done")
        # a live cell is never cleared
        with pytest.raises(RunDirError, match="live harness process"):
            state.reset_cell_dir(cell)
    finally:
        child.kill()  # SIGKILL: the manifest stays at "running", the journal proves what it wrote
        child.communicate()
    assert read_manifest(cell)["status"] == "interrupted"
    assert ownership.foreign_files(cell) == []
    (cell / "notes.txt").write_text("the user's notes")
    cfg = load_config(None, stages=("plant",))
    o = execute.run_cell("s000", cfg, str(cell), str(tmp_path / "camp" / state.LOGS / "s000.log"))
    assert o.status == state.FAILED and "notes.txt" in o.error
    assert sorted(p.name for p in cell.iterdir()) == ["notes.txt"]
    assert (cell / "notes.txt").read_text() == "the user's notes"
    (cell / "notes.txt").unlink()
    o = execute.run_cell("s000", cfg, str(cell), str(tmp_path / "camp" / state.LOGS / "s000.log"))
    assert o.status == state.COMPLETE, o.error


def test_a_cell_killed_before_its_first_manifest_is_cleared_by_its_journal(tmp_path):
    """Only a journal with this harness's header proves anything: a user's `.owned` proves nothing."""
    from harness.io.rundir import RunDir, RunLock, write_text

    cell = tmp_path / "cells" / "s000"
    cell.mkdir(parents=True)
    run = RunDir(cell)
    lock = RunLock(cell)
    lock.acquire()
    write_text(run.path("config.toml"), "seed = 1\n")
    lock.release()  # as if killed here: config.toml, .owned, .lock and no manifest
    state.reset_cell_dir(cell)
    assert not cell.exists()
    cell.mkdir()
    (cell / ".owned").write_text("notes.txt\n")  # no header: not this harness's journal
    (cell / "notes.txt").write_text("the user's")
    with pytest.raises(RunDirError, match="notes.txt"):
        state.reset_cell_dir(cell)
    assert (cell / "notes.txt").read_text() == "the user's"
