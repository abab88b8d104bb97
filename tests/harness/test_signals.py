"""Every signal honoured within a second (issue 19, item 3), in each long phase, with real processes.

Each test starts a real ``harness`` process, waits for the line that says it is inside the
phase, sends SIGTERM and asserts exit 130 within ``EXIT_WITHIN_S`` and whole files (every
npz and JSON file under a final name reads back; no temporary is left). The phases:
start-up (imports), a FIFO as the config (refused unopened), campaign parsing, cluster
start-up, the campaign's wait for its cells, a fine physics step in the impulse stage (the
rollout chunk is bounded in steps), a high ERA order in the identify stage (single LAPACK
calls of ~0.4 s, on an abandonable thread).
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from harness import cli
from harness.io.rundir import read_manifest

pytestmark = [pytest.mark.mujoco]

#: The issue's bound: exit 130 within 2 s of SIGTERM (the work itself checks at least every ~0.5 s).
EXIT_WITHIN_S = 2.0
#: Longest wait for a child to reach its phase, s.
REACH_S = 120.0


class Child:
    """A ``harness`` subprocess whose stdout lines are read on a thread."""

    def __init__(self, *args: str, cwd: Path) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen([sys.executable, "-m", "harness", *args], cwd=cwd, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, env=env)
        self.lines: queue.Queue = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line)
        self.lines.put(None)

    def wait_for(self, prefix: str) -> None:
        deadline = time.monotonic() + REACH_S
        while not any(s.lstrip().startswith(prefix) for s in self.seen):
            line = self.lines.get(timeout=max(0.01, deadline - time.monotonic()))
            assert line is not None, f"exited before {prefix!r}: {''.join(self.seen)}{self.proc.stderr.read()}"
            self.seen.append(line)

    def term(self) -> tuple[int, str, float]:
        """SIGTERM; (exit code, stderr, seconds to exit)."""
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait()
        dt = time.monotonic() - t0
        return rc, self.proc.stderr.read(), dt

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def assert_interrupted(rc: int, err: str, dt: float) -> None:
    assert rc == cli.EXIT_INTERRUPTED, err
    assert "Traceback" not in err, err
    assert dt < EXIT_WITHIN_S, f"exit took {dt:.2f} s after SIGTERM"


def assert_whole(root: Path) -> None:
    """Every file under a final name is whole; no temporary is left."""
    for p in root.rglob("*"):
        assert ".partial" not in p.name, p
        if p.suffix == ".npz":
            with np.load(p) as z:
                for k in z.files:
                    z[k]  # reading checks the zip member's CRC
        elif p.suffix == ".json":
            json.loads(p.read_text())


def test_signal_while_starting_exits_130_at_once(tmp_path):
    c = Child("run", "--stages", "plant", "--out", str(tmp_path / "r"), cwd=tmp_path)
    try:
        time.sleep(0.3)  # inside the imports
        rc, err, dt = c.term()
    finally:
        c.close()
    assert_interrupted(rc, err, dt)
    assert not (tmp_path / "r").exists()


def test_fifo_config_is_refused_without_opening_it(tmp_path, capsys):
    """The issue: `--config FIFO` blocked in open() for 613 s under `timeout 20`."""
    fifo = tmp_path / "cfg.toml"
    os.mkfifo(fifo)
    t0 = time.monotonic()
    for argv in (["run", "--config", str(fifo), "--out", str(tmp_path / "r")],
                 ["campaign", "--config", str(fifo), "--out", str(tmp_path / "c")]):
        assert cli.main(argv) == cli.EXIT_USAGE
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "FIFO" in err and str(fifo) in err, err
    assert time.monotonic() - t0 < 1.0
    with pytest.raises(OSError):  # ENXIO: no process has the FIFO open for reading
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
    assert not (tmp_path / "r").exists() and not (tmp_path / "c").exists()


def test_sigterm_in_a_fine_step_impulse_stage(tmp_path):
    """The issue: `physics.timestep_s = 1e-7` ignored SIGTERM for 214 s; the finest step allowed now is checked
    every CANCEL_CHECK_STEPS physics steps (1800 steps per sample here)."""
    _sigterm_run_in_stage(tmp_path, "[physics]\ntimestep_s = 5.555555555555556e-07\n[impulse]\nduration_s = 2.0\n"
                          "[identification]\nhankel_block_rows = 100\nhankel_block_cols = 600\n",
                          stage="impulse", done=["plant"])


def _sigterm_run_in_stage(tmp_path: Path, toml: str, *, stage: str, done: list[str]) -> None:
    """`harness run` of ``toml``, SIGTERM 0.5 s into ``stage``: exit 130 within the bound, whole files, ``done``."""
    (tmp_path / "c.toml").write_text(toml)
    out = tmp_path / "r"
    c = Child("run", "--config", str(tmp_path / "c.toml"), "--out", str(out), cwd=tmp_path)
    try:
        c.wait_for(f"[{stage}] ...")
        time.sleep(0.5)
        rc, err, dt = c.term()
    finally:
        c.close()
    assert_interrupted(rc, err, dt)
    m = read_manifest(out)
    assert m["status"] == "incomplete" and m["stages_done"] == done
    assert_whole(out)


def test_sigterm_in_a_high_order_identify_stage(tmp_path):
    """The issue: `identification.order = 2000` ignored SIGTERM for 30 s (now refused: > 600); at order 600 each
    realization is one ~0.4 s LAPACK call, and the stage runs on a thread the signal abandons."""
    _sigterm_run_in_stage(tmp_path, "[impulse]\nduration_s = 2.0\n[identification]\norder = 600\n"
                          "hankel_block_rows = 150\nhankel_block_cols = 250\n"
                          "order_sweep_min = 560\norder_sweep_max = 600\n", stage="identify", done=["plant", "impulse"])


CAMPAIGN = """
[campaign]
seeds = {seeds}
stages = ["plant", "impulse"]
[base]
impulse.duration_s = 60.0
"""


def test_sigterm_while_parsing_a_large_campaign(tmp_path):
    """The issue: `seeds = 10000000` grew to 2.6 GB while parsing, silently (now refused: > 10^4 cells); the
    largest campaign allowed validates its cells for seconds and looks at the token before each."""
    (tmp_path / "c.toml").write_text(CAMPAIGN.format(seeds=10_000))
    c = Child("campaign", "--config", str(tmp_path / "c.toml"), "--out", str(tmp_path / "camp"), "--workers", "1",
              cwd=tmp_path)
    try:
        c.wait_for("reading campaign")
        time.sleep(0.5)
        rc, err, dt = c.term()
    finally:
        c.close()
    assert_interrupted(rc, err, dt)
    assert not (tmp_path / "camp").exists()


@pytest.mark.parametrize("phase", ["cluster start-up", "waiting for cells"])
def test_sigterm_in_a_campaign(tmp_path, phase):
    pytest.importorskip("distributed")
    (tmp_path / "c.toml").write_text(CAMPAIGN.format(seeds=1))
    out = tmp_path / "camp"
    c = Child("campaign", "--config", str(tmp_path / "c.toml"), "--out", str(out), "--workers", "1", cwd=tmp_path)
    try:
        c.wait_for("dask: starting" if phase == "cluster start-up" else "dask: embedded")
        if phase == "waiting for cells":
            deadline = time.monotonic() + REACH_S
            while (read_manifest(out / "cells" / "s000") or {}).get("stages_done") != ["plant"]:
                assert time.monotonic() < deadline and c.proc.poll() is None
                time.sleep(0.05)
        rc, err, dt = c.term()
    finally:
        c.close()
    assert_interrupted(rc, err, dt)
    assert_whole(out)
    if phase == "waiting for cells":
        assert read_manifest(out / "cells" / "s000")["status"] == "interrupted"
