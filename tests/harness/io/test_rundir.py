"""harness.io.rundir: one writer per run directory, a safe --force, manifests of dead writers.

The lock test uses two real ``harness`` processes: while A writes a run, B (with
``--force``) is refused with one line naming A's PID, and A's run completes unmixed.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
import time

import pytest

import harness.run as run_mod
from harness import cli
from harness.config import load_config
from harness.io import rundir
from harness.io.rundir import INTERRUPTED, RunDirError, RunLock, foreign_files, lock_is_held, read_manifest

TIMEOUT_S = 120.0


def plant_run(path) -> None:
    with contextlib.redirect_stdout(io.StringIO()):
        assert cli.main(["run", "--stages", "plant", "--out", str(path)]) == 0


def test_lock_is_exclusive_and_names_the_holder(tmp_path):
    a = RunLock(tmp_path)
    a.acquire()
    assert lock_is_held(tmp_path)
    b = RunLock(tmp_path)
    # flock is per open file description: a second open in this process conflicts too
    with pytest.raises(RunDirError, match=f"PID {os.getpid()}"):
        b.acquire()
    a.release()
    assert not lock_is_held(tmp_path)
    b.acquire()
    b.release()


def test_a_dead_writers_lock_does_not_block(tmp_path):
    code = ("import sys, time; from pathlib import Path; from harness.io.rundir import RunLock;"
            "RunLock(Path(sys.argv[1])).acquire(); print('locked', flush=True); time.sleep(60)")
    p = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "locked"
        assert lock_is_held(tmp_path)
        with pytest.raises(RunDirError, match=f"PID {p.pid}"):
            RunLock(tmp_path).acquire()
    finally:
        p.kill()
        p.wait()
    assert not lock_is_held(tmp_path)  # the kernel released it
    lk = RunLock(tmp_path)
    lk.acquire()
    lk.release()


@pytest.mark.mujoco
def test_second_writer_is_refused_while_the_first_writes(tmp_path):
    out = tmp_path / "X"
    (tmp_path / "a.toml").write_text("[impulse]\nduration_s = 10.0\n")
    a = subprocess.Popen([sys.executable, "-m", "harness", "run", "--config", str(tmp_path / "a.toml"), "--stages",
                          "plant,impulse", "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + TIMEOUT_S
        while not (lock_is_held(out) and (out / "manifest.json").is_file()):
            assert a.poll() is None and time.monotonic() < deadline, a.stderr.read()
            time.sleep(0.05)
        b = subprocess.run([sys.executable, "-m", "harness", "run", "--stages", "plant", "--out", str(out), "--force"],
                           capture_output=True, text=True, timeout=TIMEOUT_S)
        assert b.returncode == cli.EXIT_USAGE
        err = b.stderr.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("harness: error: ") and f"PID {a.pid}" in err[0], b.stderr
        assert a.wait(timeout=TIMEOUT_S) == 0, a.stderr.read()
    finally:
        if a.poll() is None:
            a.kill()
            a.wait()
    m = read_manifest(out)
    assert m["status"] == "complete" and m["stages_done"] == ["plant", "impulse"]
    assert "duration_s = 10.0" in (out / "config.toml").read_text()  # A's config, not B's
    assert (out / "markov.npz").is_file()


@pytest.mark.mujoco
def test_foreign_files_and_nested_simulations(tmp_path):
    run = tmp_path / "r"
    plant_run(run)
    assert foreign_files(run) == []
    (run / "figures" / "mine.png").write_bytes(b"x")
    assert foreign_files(run) == ["figures/mine.png"]
    (run / "figures" / "mine.png").unlink()
    (run / "truth.npz.partial.npz").write_bytes(b"half")  # a temporary of this harness
    assert foreign_files(run) == []
    nested = run / "simulations" / "t1"
    plant_run(nested)  # a nested run with its own manifest is accounted for by it
    assert foreign_files(run) == []
    (nested / "stray.txt").write_text("x")
    assert foreign_files(run) == ["simulations/t1/stray.txt"]


def test_no_manifest_means_every_file_is_foreign(tmp_path):
    (tmp_path / "a").write_text("x")
    (tmp_path / "manifest.json").write_text(json.dumps({"status": "complete"}))  # not ours: no format
    assert read_manifest(tmp_path) is None
    assert foreign_files(tmp_path) == ["a", "manifest.json"]


def test_running_manifest_without_a_live_writer_reads_interrupted(tmp_path):
    (tmp_path / "manifest.json").write_text(json.dumps({"format": rundir.MANIFEST_FORMAT, "status": "running"}))
    assert read_manifest(tmp_path)["status"] == INTERRUPTED
    lk = RunLock(tmp_path)
    lk.acquire()
    try:
        assert read_manifest(tmp_path)["status"] == "running"
    finally:
        lk.release()


@pytest.mark.mujoco
def test_force_keeps_the_old_run_when_the_new_one_fails(tmp_path, monkeypatch):
    """The old run is moved aside, not deleted, until the new one completes."""
    out = tmp_path / "r"
    plant_run(out)
    old_truth = (out / "truth.npz").read_bytes()
    def boom(*a, **k):
        raise RuntimeError("injected failure in the plant stage")

    monkeypatch.setattr(run_mod, "plant", boom)
    with contextlib.redirect_stdout(io.StringIO()), pytest.raises(RuntimeError, match="injected"):
        run_mod.run_experiment(load_config(None, stages=("plant",)), out=out, force=True)
    aside = [p for p in tmp_path.iterdir() if rundir.REPLACED_INFIX in p.name]
    assert len(aside) == 1 and (aside[0] / "truth.npz").read_bytes() == old_truth
    assert read_manifest(out)["status"] == "failed"
