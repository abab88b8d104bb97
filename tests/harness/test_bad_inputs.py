"""Every expected error of every command: one line on stderr, exit 2, no traceback, nothing created or deleted.

Each row of ``CASES`` is (id, command line, setup). The setup makes the files the case
needs in a fresh directory, which is also the working directory, so that a default
``recordings/`` would be created there. The test snapshots the whole tree (paths,
bytes, modification times) after the setup and requires it unchanged after the command.
The ``simulate`` rows start from one small identified run made once per module.
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path

import pytest

from harness import cli
from conftest import IDENTIFY_TOML

pytestmark = pytest.mark.mujoco

#: A small run that finished 'identify' (plant, 2 s impulse tests, ERA order 70): ~8 s.


def toml(text: str | bytes) -> Callable[[Path], list[str]]:
    """Setup: write ``bad.toml``; the case's argv may use it."""
    def setup(d: Path) -> list[str]:
        (d / "bad.toml").write_bytes(text if isinstance(text, bytes) else text.encode())
        return []
    return setup


def run_with(text: str, *extra: str) -> tuple[list[str], Callable[[Path], list[str]]]:
    return ["run", "--config", "bad.toml", "--out", "out", *extra], toml(text)


def a_run(d: Path) -> list[str]:
    """Setup: a finished plant-only run at ``d/old``."""
    with contextlib.redirect_stdout(io.StringIO()):
        assert cli.main(["run", "--stages", "plant", "--out", str(d / "old")]) == 0
    return []


def with_foreign(d: Path) -> list[str]:
    (d / "old").mkdir()
    (d / "old" / "ch1.tex").write_text("x")
    return []


def foreign_in_run(d: Path) -> list[str]:
    a_run(d)
    (d / "old" / "notes.txt").write_text("mine")
    return []


def symlink_to_run(d: Path) -> list[str]:
    a_run(d)
    (d / "link").symlink_to(d / "old")
    return []


def readonly_empty(d: Path) -> list[str]:
    """Setup: an empty directory nobody may write to: mode 0500, and immutable for root (who ignores modes)."""
    (d / "ro").mkdir()
    (d / "ro").chmod(0o500)
    return ["immutable:ro"] if os.geteuid() == 0 else []


def cwd_is_run(d: Path) -> list[str]:
    a_run(d)
    return ["chdir:old"]


def home_is_run(d: Path) -> list[str]:
    a_run(d)
    return ["home:old"]


def no_models_dir(d: Path) -> list[str]:
    return []


CASES: list[tuple[str, list[str], Callable[[Path], list[str]] | None]] = [
    # --- harness run: configuration, all refused before any work
    ("rom_sizes empty", *run_with("[control]\nrom_sizes = []\n")),
    ("hankel rows too few", *run_with("[identification]\nhankel_block_rows = 5\n[impulse]\nduration_s = 1.0\n")),
    ("noise 1e300", *run_with("[impulse]\nnoise_rms_fraction = 1e300\n")),
    ("noise negative", *run_with("[impulse]\nnoise_rms_fraction = -0.1\n")),
    ("seed above 2**63", *run_with("seed = 9223372036854775808\n")),
    ("seed negative", *run_with("seed = -1\n")),
    ("zeta zero", *run_with("[physics]\nzeta = 0.0\n")),
    ("timestep not dividing", *run_with("[physics]\ntimestep_s = 3e-4\n")),
    ("order odd", *run_with("[identification]\norder = 71\n")),
    ("case N_C above order", *run_with('[closed_loop]\ncases = ["MOMS:100:collocated"]\n')),
    ("case MOMS too small", *run_with('[closed_loop]\ncases = ["MOMS:6:collocated"]\n')),
    ("case syntax", *run_with('[closed_loop]\ncases = ["MOMS-24"]\n')),
    ("empty noncollocated", *run_with('[truss]\nextra_sensors = []\n')),
    ("free-free, no input reaches x", *run_with('stages = ["plant", "impulse", "identify"]\n[truss]\nfixed_nodes = []\n')),
    ("free-free closed loop", *run_with('[truss]\nfixed_nodes = []\nactuators = ["t9_z", "b6_z", "t3_z", "b9_x"]\n'
                                        'extra_sensors = ["t0_x", "t7_z", "b4_z"]\n')),
    ("free-free residue refit", *run_with('stages = ["plant", "impulse", "identify"]\n[truss]\nfixed_nodes = []\n'
                                          'actuators = ["t9_z", "b6_z", "t3_z", "b9_x"]\n'
                                          'extra_sensors = ["t0_x", "t7_z", "b4_z"]\n[identification]\n'
                                          'residue_refit = true\n')),
    ("refit not a bool", *run_with("[identification]\nresidue_refit = 1\n")),
    ("duration inf", *run_with("[closed_loop]\nduration_s = inf\n")),
    ("duration huge", *run_with("[closed_loop]\nduration_s = 1e12\n")),
    ("rho nan", *run_with("[closed_loop]\nrho = nan\n")),
    ("weight zero", *run_with("[control]\nr_weight = 0.0\n")),
    ("unknown key", *run_with("[impulse]\nnoise = 0.1\n")),
    ("wrong type", *run_with('[impulse]\nduration_s = "long"\n')),
    ("not TOML", *run_with("[impulse\n")),
    ("not UTF-8", ["run", "--config", "bad.toml", "--out", "out"], toml(b"seed = 1 # \xff\xfe\n")),
    ("config is a directory", ["run", "--config", ".", "--out", "out"], None),
    ("config missing", ["run", "--config", "nope.toml", "--out", "out"], None),
    ("config unreadable", ["run", "--config", "/proc/self/mem", "--out", "out"], None),
    ("stages empty", ["run", "--stages", "", "--out", "out"], None),
    ("stages not a prefix", ["run", "--stages", "impulse", "--out", "out"], None),
    ("stages unknown", ["run", "--stages", "plant,fly", "--out", "out"], None),
    ("spawn without display", ["run", "--config", "bad.toml", "--out", "out"], toml('[closed_loop]\nrerun = "spawn"\n')),
    # --- harness run: the output directory
    ("out is a file", ["run", "--stages", "plant", "--out", "bad.toml"], toml("seed = 1\n")),
    ("out holds a run, no force", ["run", "--stages", "plant", "--out", "old"], a_run),
    ("force on a non-run", ["run", "--stages", "plant", "--out", "old", "--force"], with_foreign),
    ("force on a run with a foreign file", ["run", "--stages", "plant", "--out", "old", "--force"], foreign_in_run),
    ("force on a symlink", ["run", "--stages", "plant", "--out", "link", "--force"], symlink_to_run),
    ("force on the cwd", ["run", "--stages", "plant", "--out", ".", "--force"], cwd_is_run),
    ("force on a parent of the cwd", ["run", "--stages", "plant", "--out", "..", "--force"], cwd_is_run),
    ("force on home", ["run", "--stages", "plant", "--out", "old", "--force"], home_is_run),
    ("force on /", ["run", "--stages", "plant", "--out", "/", "--force"], None),
    ("out cannot be created", ["run", "--stages", "plant", "--out", "/proc/harness-out"], None),
    ("out read-only", ["run", "--stages", "plant", "--out", "ro"], readonly_empty),
    # --- generate-models outside the repository
    ("generate-models outside the repo", ["generate-models"], no_models_dir),
    ("generate-models --check outside", ["generate-models", "--check"], no_models_dir),
    # --- replay
    ("replay missing file", ["replay", "nope.mcap", "--save", "x.rrd"], None),
    ("replay not an MCAP", ["replay", "bad.toml", "--save", "x.rrd"], toml("seed = 1\n")),
    ("replay without a mode", ["replay", "bad.toml"], toml("seed = 1\n")),
    ("recover missing file", ["recover", "nope.partial.mcap", "out.mcap"], None),
    ("recover not an MCAP", ["recover", "bad.toml", "out.mcap"], toml("seed = 1\n")),
]
SIMULATE_CASES = [
    ("case N_C above the identified order", ["--case", "MOMS:100:collocated"]),
    ("case unknown method", ["--case", "LQR:24:collocated"]),
    ("case feedback unknown", ["--case", "MOMS:24:sideways"]),
    ("rho inf", ["--rho", "inf"]),
    ("rho negative", ["--rho", "-1"]),
    ("duration inf", ["--duration-s", "inf"]),
    ("duration negative", ["--duration-s", "-5"]),
    ("rerun spawn without display", ["--rerun", "spawn"]),
]


def tree(d: Path) -> dict[str, tuple[bytes, int] | str]:
    out: dict[str, tuple[bytes, int] | str] = {}
    for p in sorted(d.rglob("*")):
        rel = str(p.relative_to(d))
        if p.is_symlink():
            out[rel] = "-> " + os.readlink(p)
        elif p.is_dir():
            out[rel] = "dir"
        else:
            out[rel] = (p.read_bytes(), p.stat().st_mtime_ns)
    return out


def run_cli(argv: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = cli.main(argv)
    return rc, err.getvalue()


def check_one_line(rc: int, err: str) -> None:
    lines = err.splitlines()
    assert rc == cli.EXIT_USAGE, err
    assert len(lines) == 1 and lines[0].startswith("harness: error: "), err
    assert "Traceback" not in err


@pytest.mark.parametrize("argv,setup", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_and_touches_nothing(argv, setup, tmp_path, monkeypatch, request):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_SOCKET", raising=False)
    monkeypatch.chdir(tmp_path)
    for step in (setup(tmp_path) if setup else []):
        kind, _, where = step.partition(":")
        if kind == "chdir":
            monkeypatch.chdir(tmp_path / where)
        elif kind == "home":
            monkeypatch.setenv("HOME", str(tmp_path / where))
        elif kind == "immutable":
            target = tmp_path / where
            if subprocess.run(["chattr", "+i", str(target)], capture_output=True).returncode != 0:
                pytest.skip("running as root and chattr +i is not supported here: no directory is read-only to root")
            request.addfinalizer(lambda t=target: subprocess.run(["chattr", "-i", str(t)], check=True))
    before = tree(tmp_path)
    rc, err = run_cli(argv)
    check_one_line(rc, err)
    assert tree(tmp_path) == before, "the command created, changed or deleted something"


def test_force_on_root_names_the_reason(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc, err = run_cli(["run", "--stages", "plant", "--out", "/", "--force"])
    check_one_line(rc, err)
    assert "filesystem root" in err or "parents" in err


@pytest.fixture(scope="module")
def identified(tmp_path_factory):
    d = tmp_path_factory.mktemp("identified")
    (d / "id.toml").write_text(IDENTIFY_TOML)
    with contextlib.redirect_stdout(io.StringIO()):
        assert cli.main(["run", "--config", str(d / "id.toml"), "--out", str(d / "run")]) == 0
    return d / "run"


@pytest.mark.parametrize("extra", [c[1] for c in SIMULATE_CASES], ids=[c[0] for c in SIMULATE_CASES])
def test_bad_simulate_input(extra, identified, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    before = tree(identified)
    rc, err = run_cli(["simulate", "--run", str(identified), *extra])
    check_one_line(rc, err)
    assert tree(identified) == before


@pytest.mark.parametrize("damage", ["garbage", "truncated", "wrong result"])
def test_simulate_from_a_corrupt_run(damage, identified, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(identified, run)
    target = run / "results" / "identify.npz"
    if damage == "garbage":
        target.write_bytes(b"not an npz")
    elif damage == "truncated":
        target.write_bytes(target.read_bytes()[:1000])
    else:
        shutil.copy(run / "markov.npz", target)
    before = tree(tmp_path)
    rc, err = run_cli(["simulate", "--run", str(run)])
    check_one_line(rc, err)
    assert "identify.npz" in err
    assert tree(tmp_path) == before


def test_simulate_from_a_non_run(tmp_path):
    (tmp_path / "x").mkdir()
    rc, err = run_cli(["simulate", "--run", str(tmp_path / "x")])
    check_one_line(rc, err)

