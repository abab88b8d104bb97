"""The ``harness`` command: expected errors, never overwriting a run, model regeneration, interrupts.

The contract (harness/cli.py, README "Configuration"): an expected error prints ONE line
``harness: error: ...`` naming the offending key or path, exits with code 2, prints no
traceback and creates no run directory; an interrupted run exits 130 and leaves a manifest
with ``status: incomplete``. Most cases call ``harness.cli.main`` in-process (fast); one bad
config and the interrupt go through a real ``python -m harness`` subprocess.
"""

from __future__ import annotations

import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from harness import cli
from harness.config import STAGES
from harness.sim.truss import MODEL_FILES, TrussSpec, build_truss, normal_modes

REPO = Path(__file__).resolve().parents[2]
MODELS = REPO / "models"
#: Seconds to wait for a subprocess milestone before failing (startup + plant take ~3 s).
SUBPROCESS_TIMEOUT_S = 60.0


def f_max_hz() -> float:
    """Highest natural frequency of the default truss, from the hand-assembled M and K."""
    t = build_truss(TrussSpec())
    omega, _ = normal_modes(t.M, t.K)
    return float(omega.max() / (2 * np.pi))


#: (id, TOML text, text the one error line must contain: the key).
BAD_CONFIGS = [
    ("unknown-key", "[impulse]\nbogus = 1\n", "'impulse.bogus'"),
    ("unknown-top-level-key", "bogus = 1\n", "'bogus'"),
    ("wrong-type-number", '[impulse]\nduration_s = "long"\n', "impulse.duration_s"),
    ("wrong-type-integer", "[truss]\nn_bays = 2.5\n", "truss.n_bays"),
    ("wrong-type-table", "impulse = 3\n", "impulse"),
    ("negative-noise", "[impulse]\nnoise_rms_fraction = -0.05\n", "impulse.noise_rms_fraction"),
    ("below-nyquist", "[impulse]\nsample_rate_hz = 500.0\n", "impulse.sample_rate_hz"),
    ("sensor-on-fixed-node", '[truss]\nextra_sensors = ["b0_z", "t7_z", "b4_z"]\n', "truss.extra_sensors"),
    ("actuator-on-fixed-node", '[truss]\nactuators = ["t0_z", "b6_z", "t3_z"]\n', "truss.actuators"),
    # the default 400 x 4000-block Hankel matrix needs 4401 samples; 4 s at 1 kHz gives 4001
    ("hankel-longer-than-record", "[impulse]\nduration_s = 4.0\n", "identification.hankel_block_rows"),
    ("invalid-toml", "seed = = 3\n", "bad.toml"),
]


def assert_one_error_line(err: str, *needles: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("harness: error: "), lines[0]
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


@pytest.mark.parametrize(("toml", "key"), [c[1:] for c in BAD_CONFIGS], ids=[c[0] for c in BAD_CONFIGS])
def test_bad_config_is_one_line_exit_2_and_no_run_dir(tmp_path, capsys, toml, key):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(toml)
    out = tmp_path / "run"
    assert cli.main(["run", "--config", str(cfg), "--out", str(out)]) == cli.EXIT_USAGE
    captured = capsys.readouterr()
    assert_one_error_line(captured.err, key)
    assert captured.out == ""
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]


def test_missing_config_file(tmp_path, capsys):
    missing = tmp_path / "nowhere.toml"
    assert cli.main(["run", "--config", str(missing), "--out", str(tmp_path / "run")]) == cli.EXIT_USAGE
    assert_one_error_line(capsys.readouterr().err, str(missing))
    assert list(tmp_path.iterdir()) == []


def test_nyquist_error_states_the_highest_mode(tmp_path, capsys):
    # the line quotes the top natural frequency and twice it: check both against the hand truss
    cfg = tmp_path / "c.toml"
    cfg.write_text("[impulse]\nsample_rate_hz = 500.0\n")
    assert cli.main(["run", "--config", str(cfg), "--out", str(tmp_path / "run")]) == cli.EXIT_USAGE
    f = f_max_hz()
    assert 250.0 < f < 500.0  # so 500 Hz is below 2 f_max while above f_max
    assert_one_error_line(capsys.readouterr().err, f"({f:.1f} Hz)", f"> {2 * f:.1f} Hz")


@pytest.mark.parametrize("stages", ["plant,identify", "plant,bogus", "impulse", ""])
def test_bad_stages_option(tmp_path, capsys, stages):
    out = tmp_path / "run"
    assert cli.main(["run", "--stages", stages, "--out", str(out)]) == cli.EXIT_USAGE
    assert_one_error_line(capsys.readouterr().err, "stages")
    assert not out.exists()


def test_bad_config_without_out_creates_no_recordings_dir(tmp_path, capsys, monkeypatch):
    # default run directories go under ./recordings: a rejected config must not create it
    monkeypatch.chdir(tmp_path)
    (tmp_path / "bad.toml").write_text("[impulse]\nnoise_rms_fraction = -1.0\n")
    assert cli.main(["run", "--config", "bad.toml"]) == cli.EXIT_USAGE
    assert_one_error_line(capsys.readouterr().err, "impulse.noise_rms_fraction")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]


def test_out_is_an_existing_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_bytes(b"not a run")
    for out in (f, f / "sub"):
        assert cli.main(["run", "--stages", "plant", "--out", str(out)]) == cli.EXIT_USAGE
        assert_one_error_line(capsys.readouterr().err, str(out))
    assert f.read_bytes() == b"not a run"


def test_bad_config_in_a_subprocess(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[impulse]\nnoise_rms_fraction = -0.05\n")
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "harness", "run", "--config", str(cfg), "--out", str(out)],
                          capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT_S, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert_one_error_line(proc.stderr, "impulse.noise_rms_fraction")
    assert proc.stdout == ""
    assert not out.exists()


# --------------------------------------------------------------------------- never overwrite


def snapshot(d: Path) -> dict[str, tuple[bytes, int]]:
    return {str(p.relative_to(d)): (p.read_bytes(), p.stat().st_mtime_ns) for p in d.rglob("*") if p.is_file()}


@pytest.mark.mujoco
def test_never_overwrite_without_force(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["run", "--stages", "plant", "--out", str(out)]
    assert cli.main(args) == 0
    capsys.readouterr()
    before = snapshot(out)
    assert "manifest.json" in before and "truth.npz" in before
    assert cli.main(args) == cli.EXIT_USAGE
    captured = capsys.readouterr()
    assert_one_error_line(captured.err, str(out), "--force")
    assert snapshot(out) == before  # same bytes, same mtimes: nothing was rewritten
    # --force replaces a run of this harness; the old one is moved aside until the new one is complete
    assert cli.main([*args, "--force"]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == f"run complete: {out}"
    assert json.loads((out / "manifest.json").read_text())["status"] == "complete"
    assert (out / "truth.npz").stat().st_mtime_ns != before["truth.npz"][1]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # the replaced run is gone
    # a foreign file makes it not a pure run: --force refuses, touches nothing, the file survives
    (out / "ch1.tex").write_text("a thesis chapter")
    before = snapshot(out)
    assert cli.main([*args, "--force"]) == cli.EXIT_USAGE
    assert_one_error_line(capsys.readouterr().err, "ch1.tex", "nothing was touched")
    assert snapshot(out) == before


@pytest.mark.mujoco
def test_an_empty_out_dir_is_not_a_run(tmp_path, capsys):
    out = tmp_path / "empty"
    out.mkdir()
    assert cli.main(["run", "--stages", "plant", "--out", str(out)]) == 0
    assert json.loads((out / "manifest.json").read_text())["status"] == "complete"


# --------------------------------------------------------------------------- generate-models


def test_generate_models_check_passes_on_committed_models(capsys):
    assert cli.main(["generate-models", "--check", "--dir", str(MODELS)]) == 0
    assert capsys.readouterr().err == ""


def test_generate_models_check_fails_on_a_modified_copy(tmp_path, capsys):
    d = tmp_path / "models"
    shutil.copytree(MODELS, d)
    names = sorted(MODEL_FILES)
    assert len(names) >= 2
    changed, untouched = d / names[0], d / names[1]
    changed.write_text(changed.read_text() + "<!-- edited by hand -->\n")
    assert cli.main(["generate-models", "--check", "--dir", str(d)]) == 1
    line = capsys.readouterr().err.strip()
    assert len(line.splitlines()) == 1 and line.startswith("harness: error: out of date: ")
    assert str(changed) in line and str(untouched) not in line
    # a missing file is out of date too
    untouched.unlink()
    assert cli.main(["generate-models", "--check", "--dir", str(d)]) == 1
    assert str(untouched) in capsys.readouterr().err
    # regenerating restores the committed bytes, after which --check passes
    assert cli.main(["generate-models", "--dir", str(d)]) == 0
    for n in names:
        assert (d / n).read_bytes() == (MODELS / n).read_bytes(), n
    assert cli.main(["generate-models", "--check", "--dir", str(d)]) == 0


# --------------------------------------------------------------------------- interrupt


def _lines(stream, q: queue.Queue) -> None:
    for line in stream:
        q.put(line)
    q.put(None)


@pytest.mark.mujoco
def test_sigterm_during_impulse_stage(tmp_path):
    cfg = tmp_path / "long.toml"
    cfg.write_text("[impulse]\nduration_s = 30.0\n")  # ~45 s of simulation: SIGTERM lands inside it
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "harness", "run", "--config", str(cfg), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path)
    q: queue.Queue = queue.Queue()
    reader = threading.Thread(target=_lines, args=(proc.stdout, q), daemon=True)
    reader.start()
    seen: list[str] = []
    try:
        deadline = time.monotonic() + SUBPROCESS_TIMEOUT_S
        while not any(s.startswith("[impulse] ...") for s in seen):
            line = q.get(timeout=max(0.0, deadline - time.monotonic()))
            assert line is not None, f"harness exited before the impulse stage: {''.join(seen)}"
            seen.append(line)
        time.sleep(0.5)  # inside the simulation loop
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=SUBPROCESS_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(timeout=5)
    stderr = proc.stderr.read()
    proc.stderr.close()
    while not q.empty():
        line = q.get_nowait()
        if line is not None:
            seen.append(line)
    assert rc == cli.EXIT_INTERRUPTED, stderr
    assert "harness: interrupted" in stderr and "Traceback" not in stderr
    assert any(s.startswith(f"interrupted: {out} is incomplete") for s in seen), seen
    m = json.loads((out / "manifest.json").read_text())
    assert m["status"] == "incomplete"
    assert m["error"] == "interrupted"
    assert m["stages_done"] == ["plant"]
    assert m["stages_missing"] == list(STAGES[1:])
    assert not [p for p in out.rglob("*") if ".partial" in p.name]
    # the finished stage's artifacts are complete; the interrupted stage wrote none
    with np.load(out / "truth.npz") as t:
        assert t["M"].shape == (36, 36)
    assert not (out / "markov.npz").exists() and not (out / "impulse.mcap").exists()
    assert m["artifacts"] == sorted(str(p.relative_to(out)) for p in out.rglob("*")
                                    if p.is_file() and p.name not in ("manifest.json", ".lock", ".owned"))
