"""A run killed outright (SIGKILL) in the middle of the closed loop leaves no truncated file under a final name.

A real ``harness run`` subprocess is killed once its closed-loop recording is growing.
Afterwards: every ``.npz`` loads, every final-named ``.mcap`` reads back with its summary,
``manifest.json`` parses and reads as ``interrupted`` (its writer is dead: the lock is
free), every figure decodes; the case being recorded exists only as ``.partial.mcap``
(and ``.partial.rrd``), and ``harness recover`` turns it into a valid MCAP holding every
message of its complete chunks.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from harness import cli
from harness.io import mcap_schema
from harness.io.mcap_reader import read_recording
from harness.io.rundir import INTERRUPTED, read_manifest

pytestmark = [pytest.mark.mujoco, pytest.mark.slow]

CONFIG = """\
[impulse]
duration_s = 2.0
[identification]
hankel_block_rows = 100
hankel_block_cols = 900
order_sweep_min = 68
order_sweep_max = 70
[control]
n_rho = 3
methods = ["MOMS"]
feedback_sets = ["collocated"]
[closed_loop]
cases = ["MOMS:12:collocated"]
duration_s = 60.0
burn_in_s = 0.5
rerun = "save"
"""
TIMEOUT_S = 240.0


def _pump(stream, q: queue.Queue) -> None:
    for line in iter(stream.readline, ""):
        q.put(line)
    q.put(None)


@pytest.fixture(scope="module")
def killed(tmp_path_factory):
    d = tmp_path_factory.mktemp("killed")
    (d / "cfg.toml").write_text(CONFIG)
    out = d / "run"
    proc = subprocess.Popen([sys.executable, "-m", "harness", "run", "--config", str(d / "cfg.toml"), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "RERUN_ANALYTICS": "0"})
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=_pump, args=(proc.stdout, lines), daemon=True).start()
    partial = out / "closed_loop" / "MOMS_nc12_collocated.partial.mcap"
    deadline, size0 = time.monotonic() + TIMEOUT_S, None
    try:
        while time.monotonic() < deadline:
            with contextlib.suppress(queue.Empty):
                assert lines.get(timeout=0.2) is not None, f"run ended early: {proc.stderr.read()[-2000:]}"
            if partial.is_file():
                size = partial.stat().st_size
                size0 = size if size0 is None else size0
                if size > size0 + 3 * mcap_schema.DEFAULT_CHUNK_SIZE_B // 4:  # a few chunks have been written
                    break
        else:
            pytest.fail("the closed-loop recording never grew")
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return {"out": out, "partial": partial, "rc": proc.returncode}


def test_killed_with_sigkill(killed):
    assert killed["rc"] == -signal.SIGKILL


def test_every_final_name_is_whole(killed):
    out = killed["out"]
    finals = [p for p in out.rglob("*") if p.is_file() and ".partial" not in p.name]
    assert finals
    for p in finals:
        if p.suffix == ".npz":
            with np.load(p, allow_pickle=False) as f:
                for k in f.files:
                    f[k]  # every member decompresses
        elif p.suffix == ".mcap":
            read_recording(p)  # summary and footer present, CRCs check
        elif p.suffix == ".json":
            json.loads(p.read_text())
        elif p.suffix == ".png":
            assert matplotlib.image.imread(p).size > 0
    assert (out / "impulse.mcap").is_file()
    assert not (out / "closed_loop" / "MOMS_nc12_collocated.mcap").exists()
    assert not (out / "closed_loop" / "MOMS_nc12_collocated.rrd").exists()
    assert (out / "closed_loop" / "MOMS_nc12_collocated.partial.rrd").exists()


def test_manifest_reads_as_interrupted(killed):
    raw = json.loads((killed["out"] / "manifest.json").read_text())
    assert raw["status"] == "running" and raw["stages_done"] == ["plant", "impulse", "identify", "control"]
    m = read_manifest(killed["out"])
    assert m["status"] == INTERRUPTED


def test_partial_mcap_is_recovered(killed, tmp_path, capsys):
    partial = killed["partial"]
    with pytest.raises(mcap_schema.RecordingError, match="harness recover"):
        read_recording(partial)
    out = tmp_path / "recovered.mcap"
    assert cli.main(["recover", str(partial), str(out)]) == 0
    report = capsys.readouterr().out
    rec = read_recording(out)
    y = rec.signals[mcap_schema.TOPIC_Y]
    assert y.t_s.size > 1000  # > 1 s of 1 kHz ticks (several 1 MiB chunks were written)
    np.testing.assert_allclose(np.diff(y.t_s), 1e-3, rtol=0, atol=1e-9)  # contiguous from the start
    assert y.t_s[0] == 0.0
    print(f"kill test: {partial.stat().st_size} bytes partial; recovered {y.t_s.size} ticks; {report.strip()}")


def test_a_killed_run_is_replaced_by_force(killed, tmp_path):
    """--force accepts a run whose writer died (the kernel released its lock)."""
    with contextlib.redirect_stdout(io.StringIO()):
        assert cli.main(["run", "--stages", "plant", "--out", str(killed["out"]), "--force"]) == 0
    assert read_manifest(killed["out"])["status"] == "complete"
