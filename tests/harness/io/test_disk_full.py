"""A full disk is one line (issue 19, item 4), on a real small file system.

A 1.4 MB tmpfs (mounted here when the tests run as root; skipped otherwise) fills inside
``impulse.mcap`` of a tiny run (the plant's files and ``markov.npz`` fit, the MCAP does not);
an already-full one refuses the run before anything is left behind. Where mounting is not
possible, the file size limit (``RLIMIT_FSIZE``, in a child process) makes the same kind of
write fail, and that case always runs.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from harness import cli
from harness.io.rundir import read_manifest

pytestmark = [pytest.mark.mujoco]

TINY = "[impulse]\nduration_s = 1.5\n"
STAGES = "plant,impulse"
#: Size of the small file system: the plant stage (~0.1 MB) and markov.npz (0.65 MB) and the
#: impulse figure (0.45 MB) fit, the 0.44 MB impulse.mcap does not.
TMPFS_KB = 1400
LINE = re.compile(r"^harness: error: (no space left on device|file size limit reached) while writing (\S+); "
                  r"the run is incomplete, \d+\.\d MB free$")


@pytest.fixture
def small_fs(tmp_path):
    """A ``TMPFS_KB`` tmpfs at ``tmp_path/fs`` (skip where it cannot be mounted)."""
    mnt = tmp_path / f"fs-{uuid.uuid4().hex[:8]}"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={TMPFS_KB}k", "tmpfs", str(mnt)], capture_output=True,
                       text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip()}); the RLIMIT_FSIZE test covers it")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


def run_cli(argv: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = cli.main(argv)
    return rc, err.getvalue()


def one_line(rc: int, err: str) -> re.Match:
    assert rc == cli.EXIT_USAGE, err
    lines = err.splitlines()
    assert len(lines) == 1, err
    m = LINE.match(lines[0])
    assert m, lines[0]
    return m


def test_disk_fills_inside_an_mcap(small_fs, tmp_path):
    """The issue: the manifest stayed at `running` with no error, and the user saw chained tracebacks."""
    (tmp_path / "c.toml").write_text(TINY)
    out = small_fs / "r"
    rc, err = run_cli(["run", "--config", str(tmp_path / "c.toml"), "--stages", STAGES, "--out", str(out)])
    m = one_line(rc, err)
    assert m.group(1) == "no space left on device" and m.group(2).endswith("impulse.partial.mcap"), err
    man = read_manifest(out)
    assert man["status"] == "failed" and "no space left on device" in man["error"]
    assert man["stages_done"] == ["plant"] and man["stages_missing"] == ["impulse"]
    assert not (out / ".reserve").exists()


def test_already_full_disk_leaves_nothing_behind(small_fs, tmp_path):
    """The issue: an empty directory with a 0-byte .lock was left and blocked the next run ("not empty")."""
    (tmp_path / "c.toml").write_text(TINY)
    fill = small_fs / "fill"
    with open(fill, "wb") as f, contextlib.suppress(OSError):
        while True:
            f.write(bytes(64 * 1024))
    out = small_fs / "r"
    rc, err = run_cli(["run", "--config", str(tmp_path / "c.toml"), "--stages", "plant", "--out", str(out)])
    one_line(rc, err)
    assert not out.exists()
    fill.unlink()
    rc, err = run_cli(["run", "--config", str(tmp_path / "c.toml"), "--stages", "plant", "--out", str(out)])
    assert rc == 0, err
    assert read_manifest(out)["status"] == "complete"


def _limit_file_size() -> None:
    resource.setrlimit(resource.RLIMIT_FSIZE, (60 * 1024, 60 * 1024))
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write then fails with EFBIG instead of killing the process


def test_file_size_limit_is_one_line(tmp_path):
    """RLIMIT_FSIZE (works without mounting): the plant's truth.npz (91 kB) exceeds the 60 kB limit."""
    (tmp_path / "c.toml").write_text(TINY)
    out = tmp_path / "r"
    r = subprocess.run([sys.executable, "-m", "harness", "run", "--config", str(tmp_path / "c.toml"), "--stages",
                        "plant", "--out", str(out)], capture_output=True, text=True, cwd=tmp_path, timeout=300,
                       preexec_fn=_limit_file_size)
    m = one_line(r.returncode, r.stderr)
    assert m.group(1) == "file size limit reached" and m.group(2).endswith("truth.npz"), r.stderr
    man = json.loads((out / "manifest.json").read_text())
    assert man["status"] == "failed" and man["stages_missing"] == ["plant"]
    assert not [p for p in out.rglob("*") if ".partial" in p.name]
