"""harness.progress: flushed lines with rate and ETA in a log, a tqdm bar on a terminal."""

from __future__ import annotations

import io
import subprocess
import sys
import time

import pytest

from harness import progress
from harness.progress import Reporter


def test_lines_have_rate_and_eta(monkeypatch):
    lines: list[str] = []
    clock = iter([0.0, 6.0, 12.0, 13.0])  # start, two updates, the end
    monkeypatch.setattr(progress.time, "perf_counter", lambda: next(clock))
    r = Reporter(lines.append).indented("  ")
    with r.counter("case measured", 10.0, unit="s simulated", scale=0.001) as update:
        update(3000)  # 6 s wall: a line (LINE_EVERY_S = 5)
        update(6000)  # 12 s: another
    assert lines[0] == "  case measured: 3.0/10.0 s simulated (0.5/s, 6 s elapsed, ETA 14 s)"
    assert lines[1] == "  case measured: 6.0/10.0 s simulated (0.5/s, 12 s elapsed, ETA 8 s)"
    assert lines[-1].startswith("  case measured: 6.0/10.0") and len(lines) == 3  # final line at the end


def test_a_terminal_gets_a_bar():
    buf = io.StringIO()
    r = Reporter(stream=buf, bars=True)
    with r.counter("sweeps", 4, unit="sweeps") as update:
        for k in range(1, 5):
            update(k)
    out = buf.getvalue()
    assert "sweeps" in out and "4.0/4.0" in out and "100%" in out


def test_not_a_terminal_means_no_bar():
    assert Reporter(stream=io.StringIO())._bars is False


@pytest.mark.mujoco
def test_log_file_sees_lines_while_the_run_is_going(tmp_path):
    """stdout to a pipe, PYTHONUNBUFFERED unset: the first stage's lines arrive before the run ends."""
    (tmp_path / "c.toml").write_text("[impulse]\nduration_s = 10.0\n")
    env = {k: v for k, v in __import__("os").environ.items() if k != "PYTHONUNBUFFERED"}
    p = subprocess.Popen([sys.executable, "-m", "harness", "run", "--config", str(tmp_path / "c.toml"), "--stages",
                          "plant,impulse", "--out", str(tmp_path / "r")], stdout=subprocess.PIPE,
                         stderr=subprocess.DEVNULL, text=True, env=env)
    try:
        first = p.stdout.readline()
        t_first = time.monotonic()
        assert first.startswith("[plant] ...")
        assert p.poll() is None  # still running when the line arrived
        rest = p.stdout.read()
        assert p.wait(timeout=120) == 0
        assert time.monotonic() - t_first > 1.0  # the impulse stage took a while after the first line
        assert "[impulse] done" in rest
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
